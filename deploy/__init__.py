"""Launching visflock: the ``flock`` command line (:mod:`deploy.cli`; each subpackage's
``commands.py`` registers its commands) and what the commands run, by concern:

- ``run/``: ``flock run``, the whole emulated rig on one host (supervisor, administrator and
  camera processes, run folder, log, report, video, replay);
- ``fleet/``: fleets over Bluetooth hosts (the fleet file and its plan, host agents, remote
  control, the fleet administrator, its vision, a fleet on this one machine);
- ``campaign/``: the closed loop over a gain grid, compared with the simulator;
- ``calibrate/``: measuring the rig (delay, yaw offsets);
- ``stress/``: fault scenarios, fuzzing, soak runs;
- ``bench/``: benchmarks (vision, loop latency and scale, the emulated rig per stage);
- ``processes.py`` (child processes with deadlines) and ``keys.py`` (CURVE keys), which run
  and fleet both use.
"""

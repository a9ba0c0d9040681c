"""Launching visflock: the ``flock`` command line (:mod:`deploy.cli`; each subpackage's
``commands.py`` registers its commands) and what the commands run, by concern:

- ``run/``: ``flock run``, the whole emulated rig on one host (supervisor, administrator and
  camera processes), and the run folder every run writes, emulated or on a fleet (log,
  report, outputs, video, replay);
- ``fleet/``: fleets over Bluetooth hosts (the fleet file and its plan, host agents, remote
  control, the fleet administrator, its vision, its recording into a run folder, ``flock run
  --fleet``'s supervisor, a fleet on this one machine);
- ``campaign/``: the closed loop over a gain grid, compared with the simulator;
- ``calibrate/``: measuring the rig (the loop's delay, yaw offsets, the LEDs' colours as the
  camera sees them, the camera's lens and the arena's plane);
- ``stress/``: fault scenarios, fuzzing, soak runs;
- ``bench/``: benchmarks (vision, loop latency and scale, the emulated rig per stage);
- ``processes.py`` (child processes with deadlines) and ``keys.py`` (CURVE keys), which run
  and fleet both use; ``warm.py`` (``flock warm``: every kernel compiled at install).
"""

"""Launching visflock: the ``flock`` command line (:mod:`deploy.cli`; each subpackage's
``commands.py`` registers its commands) and what the commands run, by concern:

- ``run/``: ``flock run``, the whole emulated rig on one host (supervisor, administrator and
  camera processes), and the run folder every run writes, emulated or on a fleet (log,
  report, outputs, video, replay);
- ``fleet/``: fleets over Bluetooth hosts (the fleet file and its plan, host agents, remote
  control, the fleet administrator, its vision, its recording into a run folder, its
  workers' logs into ``run.log`` (``workerlogs.py``), ``flock run --fleet``'s supervisor, a
  fleet on this one machine); the recorded frames' format and reader are
  :mod:`administrator.recording`'s;
- ``campaign/``: the closed loop over a gain grid, compared with the simulator (on the
  emulated rig, an emulated fleet's or a fleet's robots);
- ``calibrate/``: measuring the rig (the loop's delay, yaw offsets, the LEDs' colours as the
  camera sees them, each into a run folder; the camera's lens and the arena's plane);
- ``stress/``: fault scenarios, fuzzing, soak runs;
- ``bench/``: benchmarks (vision, loop latency and scale, the emulated rig per stage);
- ``processes.py`` (child processes with deadlines) and ``keys.py`` (CURVE keys), which run
  and fleet both use; ``warm.py`` (``flock warm``: every kernel compiled at install);
  ``examples/``: configuration files (``fleet-emulated.toml``: the emulated rig written as a
  fleet).
"""

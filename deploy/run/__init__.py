"""``flock run``: the whole emulated rig on one host (supervisor, administrator and camera processes, run folder, log, report, replay)."""

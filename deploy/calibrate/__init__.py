"""``flock calibrate``: measuring the rig (the loop's delay, the robots' yaw offsets)."""

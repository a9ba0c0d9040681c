"""``flock campaign``: the closed loop over a gain grid, on the emulated rig or a fleet, compared with the simulator."""

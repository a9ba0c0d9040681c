"""Launching visflock: the ``flock`` command line, local process orchestration, and fleets
spread over Bluetooth hosts (planning, keys, host agents, service units)."""

"""Fleets over Bluetooth hosts: the fleet file and its plan, host agents, remote control, the fleet administrator, a fleet on one machine."""

"""The administrator: frames in, every robot's panorama out, workers supervised.

- :mod:`administrator.loop`: the data and control planes (publisher, control server, hub).
"""

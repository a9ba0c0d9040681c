"""pyrobot: one worker process per robot (the paper's PyRobot.py).

- :mod:`pyrobot.worker`: the loop: panoramas in, one drive command out, stop rules.
- :mod:`pyrobot.controller`: the model step (the shared core) and heading integration, pure.
- :mod:`pyrobot.rules`: the stop rules, sequence filter and clock offset, pure.
- :mod:`pyrobot.link`: the robot link on spherov2 (BLE or TCP relay), latest-wins mailbox.
- :mod:`pyrobot.bus`: the worker's ZeroMQ sockets.
"""

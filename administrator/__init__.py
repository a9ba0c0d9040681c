"""The administrator: frames in, every robot's identity, pose and panorama out, workers
supervised (the paper's ``administrator.py``).

- :mod:`administrator.frames`: the frame type and the source protocol.
- :mod:`administrator.sources`: simulated feed, OpenCV video/camera, replay, Daheng, GenTL.
- :mod:`administrator.vision`: detection, LED segmentation, identity, heading.
- :mod:`administrator.kernels`: their compiled inner loops, one module per stage.
- :mod:`administrator.tracking`: identities across frames, contacts, lost and found.
- :mod:`administrator.calibration`: pixel to arena coordinates.
- :mod:`administrator.pipeline`: all of it for one frame, with the panoramas.
- :mod:`administrator.frame_loop`: the frame loop with deadlines and counted drops.
- :mod:`administrator.hub`: the data and control planes to the workers (publisher, control
  server, :class:`~administrator.hub.LoopHub`; a frame's panoramas are a
  :class:`~administrator.hub.PanoramaFrame`, the camera's frame is
  :class:`~administrator.frames.Frame`).
- :mod:`administrator.truth`: the closed loop driven by poses (true poses, or vision's).

Importing the package imports nothing heavy; OpenCV, numba and vendor SDKs load on first use.
"""

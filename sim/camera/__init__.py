"""The simulated overhead camera: robots rendered from their poses as the paper's camera sees them.

- :mod:`sim.camera.config`: sensor, exposure, optics, the robots' look, the floor.
- :mod:`sim.camera.render`: the renderer (poses to raw Bayer RG10 frames).

Heavy imports (OpenCV) happen inside the functions that need them.
"""

"""Simulation: the visual model run fast for phase diagrams, and the simulated world and camera.

- :mod:`sim.config`: run settings and initial conditions.
- :mod:`sim.reference`: the one-run loop over the model core's public API (the oracle).
- :mod:`sim.batch`: the vectorised simulator (runs x agents, compiled), same semantics.
"""

"""The visual flocking model as pure functions: panoramas in, heading rate out.

- :mod:`shared.model.params`: the frozen parameter set, its named interpretations and variants.
- :mod:`shared.model.kernels`: the scalar kernels (geometry, matching, closed-form integrals),
  written in the subset of Python that numba compiles, so the worker, the administrator and the
  vectorised simulator run the very same code (see :mod:`shared.compile`).
- :mod:`shared.model.core`: the array-level API the worker and the reference loop call.
"""

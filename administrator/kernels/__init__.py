"""Compiled inner loops of the administrator's vision and tracking, one module per stage.

Plain Python functions over numpy arrays and scalars, compiled with numba through
:func:`shared.compile.compiled`, the same machinery as the model's kernels; each module lists
its kernels in ``KERNELS``, and a module may call the kernels of the modules before it:

1. :mod:`~administrator.kernels.labels`: union-find labelling of a thresholded image;
2. :mod:`~administrator.kernels.detect`: the coarse pass, its blobs and the crop boxes;
3. :mod:`~administrator.kernels.crops`: demosaicing the crops;
4. :mod:`~administrator.kernels.segment`: white and coloured components in each crop;
5. :mod:`~administrator.kernels.assemble`: components into robots, and their identities;
6. :mod:`~administrator.kernels.track`: assignment and tracking (compiled on its own).

Nothing here touches the whole frame: the coarse pass reads one Bayer quad every ``stride``
pixels, and only the crops round candidate robots are demosaiced and segmented.
"""

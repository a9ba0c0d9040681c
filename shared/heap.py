"""Keep the cyclic garbage collector out of a control loop's latency.

A process that imported numpy, pyzmq, spherov2 (and numba) holds a few hundred thousand
objects; a full collection walks them all and stalls the loop for milliseconds at a time it
does not choose. Everything alive once a process is set up lives as long as the process, so
it is moved out of the collector's sight (``gc.freeze``); the loop's own short-lived objects
are still collected as usual.
"""

from __future__ import annotations

import gc


def settle_heap(collect: bool = True) -> int:
    """Collect once, then freeze every surviving object out of future collections.

    Call at the end of a long-running process's set-up, before its loop starts. A process
    watched for silence (a fleet worker) collects early, before anything counts its pauses,
    and at the end only freezes what set-up added (``collect=False``: no walk of the heap,
    microseconds; the little garbage set-up left is frozen with it). Returns the number of
    objects frozen."""
    if collect:
        gc.collect()
    gc.freeze()
    return gc.get_freeze_count()

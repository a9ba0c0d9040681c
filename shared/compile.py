"""Compile the scalar kernel modules with numba, on demand.

The kernels in :mod:`shared.model.kernels` (and the simulator's batch kernels) are ordinary
Python functions that call each other through their module's globals. :func:`compiled` clones
each function into a private namespace in which every kernel name is bound to its compiled
version, so numba sees compiled callees; the plain module stays untouched for pure-Python use.

Compiled code is cached on disk under a directory keyed by a hash of every kernel source
involved, because numba's own cache does not notice when a callee in another file changes.
Nothing is imported or compiled until :func:`compiled` is first called.

numba compiles a kernel at its first call with new argument types, and only when its disk
cache misses; :func:`compiled` installs a listener on numba's compile events that shows that
as one progress line (``compiling step_batch (first run only)  12 s``, see
:mod:`shared.progress`) and records each top-level compile's wall time in
:data:`COMPILE_TIMES_S`. A cache hit shows nothing.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import inspect
import os
import threading
import time
import types
from pathlib import Path

from shared.progress import activity

# Every kernel is compiled with these options. ``_nrt=False`` turns numba's reference
# counting off: the kernels never allocate, and without it every array view made in a loop
# (``rise[b, i]``) and every array passed to an inlined helper paid two atomic operations,
# 28 % of the simulator's time (measured with perf, 2026-12-15). A kernel that allocates
# fails to compile, which is the point.
JIT_OPTIONS = {"cache": True, "nogil": True, "error_model": "numpy", "_nrt": False}


# Wall time of each top-level compile in this process, by kernel name, s (a kernel compiled
# for two argument types appears twice, summed).
COMPILE_TIMES_S: dict[str, float] = {}


class _CompileDisplay:
    """numba ``numba:compile`` listener: one progress line per outermost compile (its callees,
    compiled inside it, name the current step), timed into :data:`COMPILE_TIMES_S`."""

    def __init__(self) -> None:
        self._local = threading.local()

    def on_start(self, event) -> None:
        stack = self._local.__dict__.setdefault("stack", [])
        name = event.data["dispatcher"].py_func.__name__
        if not stack:
            line = activity(f"compiling {name} (first run only, cached after)")
            stack.append((name, time.perf_counter(), line, line.__enter__()))
        else:
            stack[0][3].set_postfix_str(name)
            stack.append((name, 0.0, None, None))

    def on_end(self, event) -> None:
        stack = self._local.__dict__.get("stack")
        if not stack:
            return
        name, start, line, _ = stack.pop()
        if line is not None:
            COMPILE_TIMES_S[name] = COMPILE_TIMES_S.get(name, 0.0) + time.perf_counter() - start
            line.__exit__(None, None, None)


@functools.cache
def _install_display() -> None:
    from numba.core import event

    display = _CompileDisplay()

    class Listener(event.Listener):
        def on_start(self, ev) -> None:
            display.on_start(ev)

        def on_end(self, ev) -> None:
            display.on_end(ev)

    event.register("numba:compile", Listener())


def _cache_dir(module_names: tuple[str, ...]) -> Path:
    digest = hashlib.sha256(repr(sorted(JIT_OPTIONS.items())).encode())
    for name in module_names:
        digest.update(inspect.getsource(importlib.import_module(name)).encode())
    return cache_root() / "numba" / digest.hexdigest()[:16]


def cache_root() -> Path:
    """Where compiled kernels are kept: ``$VISFLOCK_CACHE``, else ``~/.cache/visflock``. Every
    process and command on the machine shares it (children inherit the variable)."""
    return Path(os.environ.get("VISFLOCK_CACHE", Path.home() / ".cache" / "visflock"))


@functools.cache
def compiled(*module_names: str) -> types.SimpleNamespace:
    """Compiled kernels of the given modules (each lists its kernels in ``KERNELS``).

    Later modules may call kernels of earlier ones by name (``from a import f`` in the
    source). Kernels a module lists in ``INLINE`` are inlined into their compiled callers.
    Returns a namespace holding every compiled kernel by name.
    """
    if not module_names:
        module_names = ("shared.model.kernels",)
    import numba

    _install_display()
    cache_dir = _cache_dir(module_names)
    cache_dir.mkdir(parents=True, exist_ok=True)
    previous = numba.config.CACHE_DIR
    numba.config.CACHE_DIR = str(cache_dir)
    try:
        namespace: dict[str, object] = {}
        compiled_kernels: dict[str, object] = {}
        for module_name in module_names:
            module = importlib.import_module(module_name)
            namespace.update({k: v for k, v in vars(module).items() if not k.startswith("__")})
            namespace.update(compiled_kernels)
            for name in module.KERNELS:
                fn = getattr(module, name)
                clone = types.FunctionType(fn.__code__, namespace, fn.__name__, fn.__defaults__, fn.__closure__)
                clone.__qualname__ = fn.__qualname__
                clone.__module__ = fn.__module__
                clone.__doc__ = fn.__doc__
                # Numba does not inline calls between compiled functions by itself; without
                # this the per-call overhead of the small kernels doubles the step's cost.
                inline = "always" if name in getattr(module, "INLINE", ()) else "never"
                jitted = numba.njit(inline=inline, **JIT_OPTIONS)(clone)
                namespace[name] = jitted
                compiled_kernels[name] = jitted
    finally:
        numba.config.CACHE_DIR = previous
    return types.SimpleNamespace(**compiled_kernels)

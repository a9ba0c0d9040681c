"""Compiled inner loop of the simulated camera's sensor: one pass over the frame.

Compiled with numba through :func:`shared.compile.compiled` (``compiled("sim.camera.kernels")``).
The numpy version of the same steps walked the 1920x1200 frame eight times (gain
non-uniformity, electrons, clip, noise sigma, noise, back to DN, round, clip) and cost more
than rendering the robots; fused, each pixel is read once and written once.
"""

from __future__ import annotations

import math

import numpy as np

KERNELS = ("sensor_raw",)


def sensor_raw(signal: np.ndarray, scale: float, prnu: np.ndarray, has_prnu: bool, normals: np.ndarray,
               noise_scale: float, e_per_dn: float, full_well_e: float, read_noise_e2: float, black_dn: float,
               top: int, hot_y: np.ndarray, hot_x: np.ndarray, hot_dn: np.ndarray, out: np.ndarray) -> None:
    """Raw values of one frame into ``out`` ``(H, W)`` uint16.

    Per pixel: mean signal ``signal * scale`` (DN above black), times the pixel's gain
    (``prnu`` when ``has_prnu``), in electrons clipped to the full well, plus shot and read
    noise ``sqrt(electrons + read_noise_e2) * noise_scale * normals`` (standard normals; the
    Gaussian approximation of Poisson), back to DN, plus the black level, plus the dark
    signal of the hot pixels ``(hot_y, hot_x, hot_dn)``, rounded half to even, clipped to
    ``[0, top]``.
    """
    h, w = signal.shape
    noisy = noise_scale > 0.0
    for i in range(h):
        for j in range(w):
            s = signal[i, j] * scale
            if has_prnu:
                s *= prnu[i, j]
            e = s * e_per_dn
            if e < 0.0:
                e = 0.0
            elif e > full_well_e:
                e = full_well_e
            if noisy:
                e += math.sqrt(e + read_noise_e2) * noise_scale * normals[i, j]
            v = np.rint(e / e_per_dn + black_dn)
            if v < 0.0:
                v = 0.0
            elif v > top:
                v = top
            out[i, j] = np.uint16(v)
    for k in range(hot_y.shape[0]):
        i, j = hot_y[k], hot_x[k]
        s = signal[i, j] * scale
        if has_prnu:
            s *= prnu[i, j]
        e = min(max(s * e_per_dn, 0.0), full_well_e)
        if noisy:
            e += math.sqrt(e + read_noise_e2) * noise_scale * normals[i, j]
        v = np.rint(e / e_per_dn + black_dn + hot_dn[k])
        out[i, j] = np.uint16(min(max(v, 0.0), top))

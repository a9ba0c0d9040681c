"""Compiled inner loops of the simulated camera: the sensor's pass over the frame and each
robot's internal lights.

Compiled with numba through :func:`shared.compile.compiled` (``compiled("sim.camera.kernels")``).
The numpy version of the sensor walked the 1920x1200 frame eight times (gain
non-uniformity, electrons, clip, noise sigma, noise, back to DN, round, clip) and cost more
than rendering the robots; fused, each pixel is read once and written once. The internal
lights are a supersampled grid of a few tens of thousands of points per robot, where numpy
paid for a dozen temporary arrays.
"""

from __future__ import annotations

import math

import numpy as np

KERNELS = ("sensor_raw", "internal_emission", "shell_light", "add_patch")

MATRIX_SIZE = 8  # dots per side of the BOLT's LED matrix


def sensor_raw(
    signal: np.ndarray,
    scale: float,
    prnu: np.ndarray,
    has_prnu: bool,
    codes: np.ndarray,
    quantiles: np.ndarray,
    noise_scale: float,
    e_per_dn: float,
    full_well_e: float,
    read_noise_e2: float,
    black_dn: float,
    top: int,
    hot_y: np.ndarray,
    hot_x: np.ndarray,
    hot_dn: np.ndarray,
    out: np.ndarray,
) -> None:
    """Raw values of one frame into ``out`` ``(H, W)`` uint16.

    Per pixel: mean signal ``signal * scale`` (DN above black), times the pixel's gain
    (``prnu`` when ``has_prnu``), in electrons clipped to the full well, plus shot and read
    noise ``sqrt(electrons + read_noise_e2) * noise_scale * z`` (the Gaussian approximation
    of Poisson), back to DN, plus the black level, plus the dark signal of the hot pixels
    ``(hot_y, hot_x, hot_dn)``, rounded half to even, clipped to ``[0, top]``. ``z`` is a
    standard normal: ``quantiles[codes[i, j]]``, a uniform 16-bit code ``(H, W)`` uint16
    through the normal's quantile table ``(65536,)`` float32 (see ``normal_quantiles``).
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
                e += math.sqrt(e + read_noise_e2) * noise_scale * quantiles[codes[i, j]]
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
            e += math.sqrt(e + read_noise_e2) * noise_scale * quantiles[codes[i, j]]
        v = np.rint(e / e_per_dn + black_dn + hot_dn[k])
        out[i, j] = np.uint16(min(max(v, 0.0), top))


def internal_emission(
    x0: int,
    y0: int,
    ss: int,
    cx: float,
    cy: float,
    ux: float,
    uy: float,
    led_r2: float,
    leds: np.ndarray,
    pitch: float,
    half_fill: float,
    matrix: np.ndarray,
    dot_scale: np.ndarray,
    out: np.ndarray,
) -> None:
    """A robot's sharp internal emission, area-averaged per pixel, into ``out`` ``(h, w, 3)``
    float32 DN (zeroed here) for the pixels ``x0 .. x0 + w - 1``, ``y0 .. y0 + h - 1``.

    Each pixel is sampled on an ``ss x ss`` grid. The lights' frame: centre ``(cx, cy)`` px,
    heading unit vector ``(ux, uy)``; a point's ``along`` and ``across`` coordinates in px.
    ``leds`` ``(2, 5)``: per LED ``(along, across, r, g, b)``, its centre and its colour in DN;
    an LED is a disc of squared radius ``led_r2`` px^2. The matrix: ``MATRIX_SIZE`` dots per
    side at ``pitch`` px, row 0 at the front edge (``along = +side/2``), column 0 at
    ``across = -side/2``; a dot lights ``half_fill`` of its pitch on each side of its centre
    per axis, in the colour ``matrix[row, col] * dot_scale`` (``(8, 8, 3)`` fractions of
    white times ``(3,)`` DN).
    """
    h, w = out.shape[0], out.shape[1]
    inv = np.float32(1.0 / (ss * ss))
    half_side = MATRIX_SIZE / 2.0
    for i in range(h):
        for j in range(w):
            acc0 = np.float32(0.0)
            acc1 = np.float32(0.0)
            acc2 = np.float32(0.0)
            for si in range(ss):
                dy = y0 - 0.5 + (i * ss + si + 0.5) / ss - cy
                for sj in range(ss):
                    dx = x0 - 0.5 + (j * ss + sj + 0.5) / ss - cx
                    along = dx * ux + dy * uy
                    across = -dx * uy + dy * ux
                    for q in range(leds.shape[0]):
                        da = along - leds[q, 0]
                        dc = across - leds[q, 1]
                        if da * da + dc * dc < led_r2:
                            acc0 += leds[q, 2]
                            acc1 += leds[q, 3]
                            acc2 += leds[q, 4]
                    ry = half_side - along / pitch
                    rx = across / pitch + half_side
                    row = math.floor(ry)
                    col = math.floor(rx)
                    if (
                        row >= 0
                        and row < MATRIX_SIZE
                        and abs(ry - row - 0.5) < half_fill
                        and col >= 0
                        and col < MATRIX_SIZE
                        and abs(rx - col - 0.5) < half_fill
                    ):
                        r_ = int(row)
                        c_ = int(col)
                        acc0 += matrix[r_, c_, 0] * dot_scale[0]
                        acc1 += matrix[r_, c_, 1] * dot_scale[1]
                        acc2 += matrix[r_, c_, 2] * dot_scale[2]
            out[i, j, 0] = acc0 * inv
            out[i, j, 1] = acc1 * inv
            out[i, j, 2] = acc2 * inv


def shell_light(
    x0: int,
    y0: int,
    shell_cx: float,
    shell_cy: float,
    shell_r: float,
    floor: np.ndarray,
    shell_ambient_dn: float,
    wx0: int,
    wx1: int,
    wy0: int,
    wy1: int,
    glow_lambda: float,
    own: np.ndarray,
    own_weight: float,
    neighbours: np.ndarray,
    neighbour_weight: float,
    specular: np.ndarray,
    spill_lambda: float,
    spill_weight: float,
    patch: np.ndarray,
) -> None:
    """Add a robot's shell and the light around it to ``patch`` ``(size, size, 3)`` float32 DN,
    whose pixel ``[i, j]`` is the image's ``(x0 + j, y0 + i)``.

    The shell (centre ``(shell_cx, shell_cy)``, radius ``shell_r`` px, antialiased over one
    pixel) replaces the floor (``floor`` ``(size, size)``, its grey level under the patch) by
    its ambient look ``shell_ambient_dn``, plus, on the window ``[wy0, wy1) x [wx0, wx1)``
    of the patch, the glow of light sources ``(x, y, r, g, b)`` (``own`` ``(K, 5)`` and
    ``neighbours`` ``(M, 5)``, positions px and powers DN px^2) with the exponential kernel
    ``weight * exp(-d / glow_lambda)`` (the weights include the kernel's normalisation; a
    weight of 0 skips the sources), and a highlight ``specular`` ``(4,)`` = ``(x, y, sigma
    px, DN)`` (``DN <= 0``: none). Outside the shell, the own sources spill onto the floor
    with ``spill_weight * exp(-d / spill_lambda)`` (``spill_weight <= 0``: none).
    """
    size_y, size_x = patch.shape[0], patch.shape[1]
    spec_on = specular[3] > 0.0
    for i in range(size_y):
        y = y0 + i
        for j in range(size_x):
            x = x0 + j
            ddx = x - shell_cx
            ddy = y - shell_cy
            cover = min(max(shell_r + 0.5 - math.sqrt(ddx * ddx + ddy * ddy), 0.0), 1.0)
            base = cover * (shell_ambient_dn - floor[i, j])
            g0 = 0.0
            g1 = 0.0
            g2 = 0.0
            if cover > 0.0 and wy0 <= i < wy1 and wx0 <= j < wx1:
                if own_weight > 0.0:
                    for q in range(own.shape[0]):
                        k = own_weight * math.exp(-math.sqrt((x - own[q, 0]) ** 2 + (y - own[q, 1]) ** 2) / glow_lambda)
                        g0 += k * own[q, 2]
                        g1 += k * own[q, 3]
                        g2 += k * own[q, 4]
                if neighbour_weight > 0.0:
                    for q in range(neighbours.shape[0]):
                        k = neighbour_weight * math.exp(
                            -math.sqrt((x - neighbours[q, 0]) ** 2 + (y - neighbours[q, 1]) ** 2) / glow_lambda
                        )
                        g0 += k * neighbours[q, 2]
                        g1 += k * neighbours[q, 3]
                        g2 += k * neighbours[q, 4]
                if spec_on:
                    sx = x - specular[0]
                    sy = y - specular[1]
                    hl = specular[3] * math.exp(-0.5 * (sx * sx + sy * sy) / (specular[2] * specular[2]))
                    g0 += hl
                    g1 += hl
                    g2 += hl
                g0 *= cover
                g1 *= cover
                g2 *= cover
            if spill_weight > 0.0 and cover < 1.0:
                out = 1.0 - cover
                for q in range(own.shape[0]):
                    k = (
                        out
                        * spill_weight
                        * math.exp(-math.sqrt((x - own[q, 0]) ** 2 + (y - own[q, 1]) ** 2) / spill_lambda)
                    )
                    g0 += k * own[q, 2]
                    g1 += k * own[q, 3]
                    g2 += k * own[q, 4]
            patch[i, j, 0] += base + g0
            patch[i, j, 1] += base + g1
            patch[i, j, 2] += base + g2


def add_patch(
    signal: np.ndarray, patch: np.ndarray, x0: int, y0: int, response: np.ndarray, vignetting_a: float
) -> None:
    """Add a robot's light ``patch`` ``(size, size, 3)`` DN, its pixel ``[i, j]`` at the image's
    ``(x0 + j, y0 + i)``, to the mosaic's mean signal ``signal`` ``(H, W)``, through each
    site's colour filter (RGGB: ``response`` ``(3, 3)``, filter by emitter) and the lens's
    vignetting ``(1 + a rho^2)^-2`` (``rho`` the distance to the image's centre over the
    half-diagonal); the part of the patch outside the image is dropped."""
    h, w = signal.shape
    size_y, size_x = patch.shape[0], patch.shape[1]
    cx = (w - 1) / 2.0
    cy = (h - 1) / 2.0
    inv_d2 = 1.0 / (cx * cx + cy * cy)
    for i in range(max(0, -y0), min(size_y, h - y0)):
        y = y0 + i
        for j in range(max(0, -x0), min(size_x, w - x0)):
            x = x0 + j
            f = (y % 2) + (x % 2)  # RGGB: 0 red, 1 green, 2 blue
            rho2 = ((x - cx) ** 2 + (y - cy) ** 2) * inv_d2
            v = 1.0 + vignetting_a * rho2
            lit = response[f, 0] * patch[i, j, 0] + response[f, 1] * patch[i, j, 1] + response[f, 2] * patch[i, j, 2]
            signal[y, x] += lit / (v * v)

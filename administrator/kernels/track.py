"""Assignment and tracking: detections to identities, frame to frame.

:func:`track_step` is one frame of :class:`administrator.tracking.Tracker`; its arguments are
grouped in named tuples (numba compiles them as tuples: every field a float or an array), so a
field is read by name, never by position.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

KERNELS = (
    "assign",
    "tracker_params",
    "_wrap",
    "_reads_flipped",
    "track_step",
)
INLINE = ("tracker_params",)


class TrackerParams(NamedTuple):
    """:class:`administrator.config.TrackerConfig` as the kernel reads it (every field a float)."""

    sigma_px: float
    accel_px_s2: float
    gate_px: float
    max_speed_px_s: float
    colour_weight: float
    unassigned_cost: float
    reacquire_cost: float
    reacquire_confidence: float
    lost_after_s: float
    velocity_gain: float
    identity_memory: float
    confidence_tau_s: float
    contact_px: float  # two robots closer than this (centre to centre) are in contact
    max_turn_rad_s: float
    heading_tolerance_rad: float
    orientation_settle: float
    settle_speed_px_s: float
    settle_frames: float


def tracker_params(a):
    """The :class:`TrackerParams` held in a float64 array ``a`` (its fields in order): how
    :func:`track_step` takes them, because numba types a tuple argument field by field on every
    call (1.8 us for these 13, 0.2 us for the array)."""
    return TrackerParams(
        a[0],
        a[1],
        a[2],
        a[3],
        a[4],
        a[5],
        a[6],
        a[7],
        a[8],
        a[9],
        a[10],
        a[11],
        a[12],
        a[13],
        a[14],
        a[15],
        a[16],
        a[17],
    )


class Tracks(NamedTuple):
    """Every identity's state (``N`` rows), updated in place: ``pos`` ``(N, 2)`` px and
    ``vel`` ``(N, 2)`` px/s, ``heading`` ``(N,)`` rad, ``t_seen`` ``(N,)`` s, ``status``
    ``(N,)`` int64 (0 unseen, 1 tracked, 2 coasting, 3 lost), ``evidence`` ``(N,)`` the
    remembered identity probability, ``quality`` ``(N,)`` the last detection's; front and
    back: ``settled`` ``(N,)`` 1 when the heading's orientation is settled, ``travel`` ``(N,)``
    frames of travel backwards (> 0) or forwards (< 0) in a row, ``flips`` ``(N,)`` readings
    turned back by the turn bound, ``unsettled`` ``(N,)`` readings a quarter turn or more off
    that neither the turn bound nor the frame could settle (reported, taken as read)."""

    pos: np.ndarray
    vel: np.ndarray
    heading: np.ndarray
    t_seen: np.ndarray
    status: np.ndarray
    evidence: np.ndarray
    quality: np.ndarray
    settled: np.ndarray
    travel: np.ndarray
    flips: np.ndarray
    unsettled: np.ndarray


class Detected(NamedTuple):
    """One frame's detections (``D`` rows): ``xy`` ``(D, 2)`` px, ``heading`` ``(D,)`` rad,
    ``loglik`` ``(D, N)`` log p(colours | identity), ``quality`` ``(D,)`` in [0, 1];
    ``loglik_flipped`` ``(D, N)`` the same with front and back swapped, ``orientation``
    ``(D,)`` the half matrix's contrast in [0, 1] (:func:`administrator.kernels.assemble.orient_robots`)."""

    xy: np.ndarray
    heading: np.ndarray
    loglik: np.ndarray
    quality: np.ndarray
    loglik_flipped: np.ndarray
    orientation: np.ndarray


class AssignScratch(NamedTuple):
    """:func:`assign`'s arrays for up to ``C`` detections and ``N`` identities: ``cost``
    ``(C, N + C)``, ``row_of_col`` ``(N + C,)`` int64, ``u`` ``(C + 1,)``, ``v``, ``minv``
    ``(N + C + 1,)`` float, ``p``, ``way``, ``used`` ``(N + C + 1,)`` int64."""

    cost: np.ndarray
    row_of_col: np.ndarray
    u: np.ndarray
    v: np.ndarray
    p: np.ndarray
    way: np.ndarray
    minv: np.ndarray
    used: np.ndarray


class StepOutput(NamedTuple):
    """What :func:`track_step` writes: ``assigned`` ``(N,)`` int64 detection or -1, ``event``
    ``(N,)`` int64 1 found / 2 lost / 0, ``xy`` ``(N, 2)`` the pose to report, ``confidence``
    ``(N,)`` in [0, 1], ``pairs`` ``(>= N (N - 1) / 2, 2)`` int64 track indices in contact."""

    assigned: np.ndarray
    event: np.ndarray
    xy: np.ndarray
    confidence: np.ndarray
    pairs: np.ndarray


def assign(cost, row_of_col, u, v, p, way, minv, used):
    """Minimum-cost assignment of every row of ``cost`` (``n <= m``) to a distinct column.

    The shortest-augmenting-path Hungarian algorithm with potentials, O(n^2 m). Scratch arrays
    have length ``m + 1`` (``u``: ``n + 1``); ``row_of_col[j]`` receives the row given column
    ``j`` or -1. Returns the total cost.
    """
    n, m = cost.shape
    for i in range(n + 1):
        u[i] = 0.0
    for j in range(m + 1):
        v[j] = 0.0
        p[j] = 0
        way[j] = 0
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        for j in range(m + 1):
            minv[j] = np.inf
            used[j] = 0
        while True:
            used[j0] = 1
            i0 = p[j0]
            delta = np.inf
            j1 = 0
            for j in range(1, m + 1):
                if used[j] == 0:
                    cur = cost[i0 - 1, j - 1] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = j0
                    if minv[j] < delta:
                        delta = minv[j]
                        j1 = j
            for j in range(m + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    total = 0.0
    for j in range(1, m + 1):
        row_of_col[j - 1] = p[j] - 1
        if p[j] > 0:
            total += cost[p[j] - 1, j - 1]
    return total


def _wrap(a):
    """``a`` (rad) in ``[-pi, pi)``."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


def _reads_flipped(heading_track, heading_det, dt, bound_rate, tolerance):
    """Whether a reading ``heading_det`` is the track's robot turned round: more than a
    quarter turn from ``heading_track`` when the robot can have turned less in ``dt``."""
    if not math.isfinite(heading_track):
        return False
    if bound_rate * dt + tolerance >= 0.5 * math.pi:
        return False
    return abs(_wrap(heading_det - heading_track)) > 0.5 * math.pi


def track_step(t, tracks, det, d, params_array, scratch, out):
    """One tracker step for ``N`` identities and ``d`` detections at time ``t`` (s) (see
    :class:`administrator.tracking.Tracker` for the model): updates ``tracks`` (a
    :class:`Tracks`) in place from ``det`` (a :class:`Detected`, its first ``d`` rows) under
    the parameters in ``params_array`` (see :func:`tracker_params`). ``scratch`` (an :class:`AssignScratch`, ``cost``
    ``(>= d, >= N + d)``) is reused between frames. Writes ``out`` (a :class:`StepOutput`);
    returns the number of rows of ``out.pairs`` filled.
    """
    params = tracker_params(params_array)
    pos = tracks.pos
    vel = tracks.vel
    heading = tracks.heading
    t_seen = tracks.t_seen
    status = tracks.status
    evidence = tracks.evidence
    quality = tracks.quality
    det_xy = det.xy
    det_heading = det.heading
    det_ll = det.loglik
    det_quality = det.quality
    det_llx = det.loglik_flipped
    det_orient = det.orientation
    settled = tracks.settled
    travel = tracks.travel
    flips = tracks.flips
    unsettled = tracks.unsettled
    turn_rate = params.max_turn_rad_s
    turn_tol = params.heading_tolerance_rad
    settle_c = params.orientation_settle
    settle_v = params.settle_speed_px_s
    settle_n = params.settle_frames
    cost = scratch.cost
    row_of_col = scratch.row_of_col
    u = scratch.u
    v = scratch.v
    p = scratch.p
    way = scratch.way
    minv = scratch.minv
    used = scratch.used
    assigned = out.assigned
    event = out.event
    xy_out = out.xy
    conf_out = out.confidence
    pairs = out.pairs
    sigma_px = params.sigma_px
    accel = params.accel_px_s2
    gate_px = params.gate_px
    max_speed = params.max_speed_px_s
    colour_w = params.colour_weight
    unassigned = params.unassigned_cost
    reacq_cost = params.reacquire_cost
    reacq_conf = params.reacquire_confidence
    lost_after = params.lost_after_s
    vel_gain = params.velocity_gain
    memory = params.identity_memory
    tau = params.confidence_tau_s
    contact_d = params.contact_px
    n = pos.shape[0]
    big = 1e9
    # predictions for robots seen recently (status 1 tracked, 2 coasting)
    for i in range(n):
        assigned[i] = -1
        event[i] = 0
    m = n + d
    if d > 0:
        sub = cost[:d, :m]
        for j in range(d):
            top = -1e300
            for i in range(n):
                if det_ll[j, i] > top:
                    top = det_ll[j, i]
            for c in range(m):
                sub[j, c] = big
            sub[j, n + j] = unassigned
            for i in range(n):
                dt = t - t_seen[i]
                active = (status[i] == 1 or status[i] == 2) and dt <= lost_after
                colour = colour_w * (top - det_ll[j, i])
                if active and _reads_flipped(heading[i], det_heading[j], dt, turn_rate, turn_tol):
                    colour = colour_w * max(0.0, top - det_llx[j, i])
                if active:
                    px = pos[i, 0] + vel[i, 0] * dt
                    py = pos[i, 1] + vel[i, 1] * dt
                    dist = math.hypot(det_xy[j, 0] - px, det_xy[j, 1] - py)
                    if dist <= gate_px + max_speed * dt:
                        sigma = sigma_px + 0.5 * accel * dt * dt
                        sub[j, i] = dist * dist / (2.0 * sigma * sigma) + colour
                elif math.exp(det_ll[j, i]) >= reacq_conf:
                    sub[j, i] = reacq_cost + colour
        assign(sub, row_of_col[:m], u[: d + 1], v[: m + 1], p[: m + 1], way[: m + 1], minv[: m + 1], used[: m + 1])
        for i in range(n):
            j = row_of_col[i]
            if j >= 0 and sub[j, i] < big:
                assigned[i] = j
    for i in range(n):
        dt = t - t_seen[i]
        active = (status[i] == 1 or status[i] == 2) and dt <= lost_after
        j = assigned[i]
        if j >= 0:
            if active and dt > 0:
                vel[i, 0] += vel_gain * ((det_xy[j, 0] - pos[i, 0]) / dt - vel[i, 0])
                vel[i, 1] += vel_gain * ((det_xy[j, 1] - pos[i, 1]) / dt - vel[i, 1])
            elif not active:
                vel[i, 0] = 0.0
                vel[i, 1] = 0.0
                event[i] = 1
            hd = det_heading[j]
            contrast = det_orient[j]
            pr = math.exp(det_ll[j, i])
            if not active or not math.isfinite(heading[i]):
                settled[i] = 1.0 if contrast >= settle_c else 0.0
                travel[i] = 0.0
            elif abs(_wrap(hd - heading[i])) > 0.5 * math.pi:
                if _reads_flipped(heading[i], hd, dt, turn_rate, turn_tol):
                    if settled[i] > 0.0 or contrast < settle_c:
                        # the robot cannot have turned round: this frame's front is its back
                        hd = _wrap(hd + math.pi)
                        pr = math.exp(det_llx[j, i])
                        flips[i] += 1.0
                    else:
                        settled[i] = 1.0  # a clear frame corrects an orientation never settled
                        travel[i] = 0.0
                elif contrast < settle_c:
                    unsettled[i] += 1.0  # long unseen, an unclear frame: reported, taken as read
                    settled[i] = 0.0
                    travel[i] = 0.0
            elif contrast >= settle_c:
                settled[i] = 1.0
            if status[i] == 0 or status[i] == 3:
                evidence[i] = pr
            else:
                evidence[i] = memory * evidence[i] + (1.0 - memory) * pr
            pos[i, 0] = det_xy[j, 0]
            pos[i, 1] = det_xy[j, 1]
            heading[i] = hd
            if settle_v > 0.0 and active:
                # BOLTs drive forwards: steady travel settles which end is the front
                speed = math.hypot(vel[i, 0], vel[i, 1])
                if speed >= settle_v:
                    off = abs(_wrap(math.atan2(vel[i, 1], vel[i, 0]) - hd))
                    if off > 0.75 * math.pi:
                        travel[i] = max(travel[i], 0.0) + 1.0
                    elif off < 0.25 * math.pi:
                        travel[i] = min(travel[i], 0.0) - 1.0
                    if travel[i] >= settle_n and settled[i] == 0.0:
                        heading[i] = _wrap(hd + math.pi)
                        flips[i] += 1.0
                        settled[i] = 1.0
                        travel[i] = 0.0
                    elif travel[i] <= -settle_n:
                        settled[i] = 1.0
            t_seen[i] = t
            quality[i] = det_quality[j]
            status[i] = 1
            xy_out[i, 0] = pos[i, 0]
            xy_out[i, 1] = pos[i, 1]
            conf_out[i] = evidence[i] * quality[i]
        elif status[i] == 0:
            xy_out[i, 0] = pos[i, 0]
            xy_out[i, 1] = pos[i, 1]
            conf_out[i] = 0.0
        elif active:
            status[i] = 2
            xy_out[i, 0] = pos[i, 0] + vel[i, 0] * dt
            xy_out[i, 1] = pos[i, 1] + vel[i, 1] * dt
            conf_out[i] = evidence[i] * quality[i] * math.exp(-dt / tau)
        else:
            if status[i] != 3:
                event[i] = 2
            status[i] = 3
            xy_out[i, 0] = pos[i, 0]
            xy_out[i, 1] = pos[i, 1]
            conf_out[i] = 0.0
        conf_out[i] = min(1.0, max(0.0, conf_out[i]))
    n_pairs = 0
    for a in range(n):
        if status[a] != 1 and status[a] != 2:
            continue
        for b in range(a + 1, n):
            if status[b] != 1 and status[b] != 2:
                continue
            if math.hypot(xy_out[a, 0] - xy_out[b, 0], xy_out[a, 1] - xy_out[b, 1]) < contact_d:
                pairs[n_pairs, 0] = a
                pairs[n_pairs, 1] = b
                n_pairs += 1
    return n_pairs

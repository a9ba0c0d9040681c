"""Find, place, orient and identify robots in one frame.

1. *Detect* (coarse): one Bayer quad every ``coarse_stride`` pixels, R + G + B above the black
   level, thresholded and labelled; nearby blobs merge into candidates (a robot's lights and
   its glowing shell are one candidate, and so are touching robots); each candidate becomes a
   full-resolution crop. Nothing else reads the whole frame.
2. *Demosaic*: bilinear, crops only, black level off, white balance on, 10-bit DN.
3. *Identify*: each crop splits into white pixels (the back half matrix) and coloured pixels
   (the LEDs); components are grouped into robots (white half, back LED just behind it, front
   LED ahead, on one line); the centre is the midpoint of the two LED centroids (chroma
   weighted, sub-pixel), the heading the back-to-front vector; each LED's hue gives a
   likelihood over the palette's colours, and the pair a likelihood over identities.

Image conventions: ``x_px`` column, ``y_px`` row, pixel centres at integers; heading
``atan2(dy, dx)`` in the image (y down).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from administrator.config import AdminConfig
from administrator.frames import Frame
from administrator.kernels.assemble import (
    ORIENT_ACROSS,
    ORIENT_ALONG,
    R_CROP,
    R_HEADING,
    R_ORIENT,
    R_SCORE,
    R_SINGLE,
    R_X,
    R_Y,
    ROBOT_COLUMNS,
)
from administrator.kernels.labels import COARSE_COLUMNS
from administrator.kernels.segment import STAT_COLUMNS
from shared.compile import compiled
from shared.errors import ConfigError, InputError
from shared.palette import ColourModel

# the stages' kernel modules in calling order (a module calls the kernels of those before it)
KERNEL_MODULES = (
    "administrator.kernels.labels",
    "administrator.kernels.detect",
    "administrator.kernels.crops",
    "administrator.kernels.segment",
    "administrator.kernels.assemble",
)


def kernels():
    """Vision's kernels, compiled (on the first call; cached on disk, keyed by their sources)."""
    return compiled(*KERNEL_MODULES)


def hue_deg(rgb: np.ndarray) -> np.ndarray:
    """``(..., 3)`` R, G, B to hue in degrees ``[0, 360)`` (NaN where there is no chroma)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    mx = np.maximum(np.maximum(r, g), b)
    mn = np.minimum(np.minimum(r, g), b)
    c = mx - mn
    safe = np.where(c > 0, c, 1.0)
    h = np.where(mx == r, ((g - b) / safe) % 6.0, np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0))
    return np.where(c > 0, (60.0 * h) % 360.0, np.nan)


@dataclass(eq=False)
class Detections:
    """Robots found in one frame (``D`` of them), before tracking.

    ``xy_px`` ``(D, 2)``, ``heading_rad`` ``(D,)`` (image convention); ``identity_loglik``
    ``(D, N)`` log p(colours | identity k) for the ``N`` identities in play, normalised so that
    each row's log-sum-exp is 0 (a posterior under a flat prior); ``identity``, ``identity_confidence``
    its argmax and max; ``quality`` ``(D,)`` in [0, 1] (how well the lights fit a robot);
    ``single`` ``(D,)`` only one LED was found; ``front_hue_deg``, ``back_hue_deg`` (NaN if
    missing); ``candidate`` ``(D,)`` the coarse candidate (crop) each came from;
    ``n_candidates`` how many crops there were; ``dropped`` why the frame was not processed;
    ``chroma`` ``(D, 2, 2)`` the front and back LEDs' rg chromaticity (NaN if missing), what a
    measured colour model (:class:`shared.palette.ColourModel`) describes; ``orientation``
    ``(D,)`` in [0, 1], how clearly the half matrix says which end is the back (its white light
    behind against ahead: near 0, a highlight or a fragment the frame cannot settle);
    ``identity_loglik_flipped`` ``(D, N)`` as ``identity_loglik`` for each robot turned round
    (``None``: as ``identity_loglik`` with front and back unknown to have been misread).
    """

    xy_px: np.ndarray
    heading_rad: np.ndarray
    identity_loglik: np.ndarray
    identity: np.ndarray
    identity_confidence: np.ndarray
    quality: np.ndarray
    single: np.ndarray
    front_hue_deg: np.ndarray
    back_hue_deg: np.ndarray
    candidate: np.ndarray
    n_candidates: int = 0
    dropped: str | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    chroma: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    orientation: np.ndarray = field(default_factory=lambda: np.zeros(0))
    identity_loglik_flipped: np.ndarray | None = None

    @classmethod
    def empty(cls, n_ids: int, dropped: str | None = None) -> Detections:
        z = np.zeros(0)
        return cls(
            np.zeros((0, 2)),
            z,
            np.zeros((0, n_ids)),
            np.zeros(0, np.int64),
            z,
            z,
            np.zeros(0, bool),
            z,
            z,
            np.zeros(0, np.int64),
            0,
            dropped,
        )

    def __len__(self) -> int:
        return int(self.xy_px.shape[0])


class Vision:
    """Per-frame detection for one configuration; holds the scratch buffers between frames."""

    def __init__(self, cfg: AdminConfig | None = None) -> None:
        self.cfg = cfg or AdminConfig()
        v = self.cfg.vision
        pal = self.cfg.palette
        self.ids = np.arange(pal.robots)
        idx = np.array([pal.indices(k) for k in range(pal.robots)]).reshape(-1, 2)
        self.front_index = np.ascontiguousarray(idx[:, 0])
        self.back_index = np.ascontiguousarray(idx[:, 1])
        hues = v.measured_hues_deg or pal.hues_deg
        if len(hues) != len(pal.colours):
            raise InputError(f"vision.measured_hues_deg: {len(hues)} hues for {len(pal.colours)} palette colours")
        self.hues = np.asarray(hues, dtype=np.float64)
        self.colour_model = load_colour_model(v.colour_model) if v.colour_model else None
        # (N, 2, 5): identity k's front and back LED as the camera sees them (measured model)
        self.id_model = (
            None if self.colour_model is None else np.asarray(self.colour_model.identity_table(pal), np.float64)
        )
        self.radius = v.robot_radius_px
        self._k = None
        self._shape: tuple[int, int] | None = None
        self._floor: tuple[float, float] | None = None
        self._frames_since_floor = 0
        # the last frame's coarse image is due for a floor estimate (refresh_background)
        self._floor_due = False
        self.max_comps = 4096
        self.max_robots = max(4 * pal.robots + 16, 64)

    # ------------------------------------------------------------ buffers
    def _buffers(self, shape: tuple[int, int]) -> None:
        if self._shape == shape:
            return
        v = self.cfg.vision
        s = v.coarse_stride
        hc, wc = (shape[0] - 2) // s + 1, (shape[1] - 2) // s + 1
        self.coarse = np.zeros((hc, wc), np.float32)
        self.parent = np.zeros(self.max_comps, np.int64)
        self.prov = np.zeros((self.max_comps, COARSE_COLUMNS))
        self.cstats = np.zeros((self.max_comps, COARSE_COLUMNS))
        self.prev_row = np.zeros(wc, np.int64)
        self.cur_row = np.zeros(wc, np.int64)
        self.peak = np.zeros(1, np.int64)  # the OR of the raw values the coarse pass read
        self.boxes = np.zeros((v.max_candidates, 4), np.int64)
        side = int(math.ceil(v.max_crop_r * self.radius + 2 * (v.crop_margin_r * self.radius + s + 2))) + 4
        self.max_crop_px = side * side
        # room for every candidate of a busy frame; more pixels than this is a cluttered frame
        self.buf = np.zeros((max(500_000, 4 * self.max_crop_px), 5), np.float32)  # R, G, B, min, max
        self.tops = np.zeros((v.max_candidates, 2))
        self.offsets = np.zeros(v.max_candidates, np.int64)
        self.kind_map = np.zeros(self.max_crop_px * 2, np.float32)
        self.hue_map = np.zeros(self.max_crop_px * 2, np.float32)
        self.labels = np.zeros(self.max_crop_px * 2, np.int64)
        self.stack = np.zeros((self.max_crop_px * 2, 3), np.int64)
        self.members = np.zeros((self.max_crop_px * 2, 3), np.int64)
        self.comps = np.zeros((self.max_comps, STAT_COLUMNS))
        self.cand = np.zeros((4096, 4))
        self.used = np.zeros(self.max_comps, np.int64)
        self.robots = np.zeros((self.max_robots, ROBOT_COLUMNS))
        self.orient_scratch = np.zeros(ORIENT_ALONG * ORIENT_ACROSS)
        self.wb = np.asarray(v.white_balance, np.float64)
        self._shape = shape
        self._floor = None
        self._floor_due = False

    @property
    def kernels(self):
        if self._k is None:
            self._k = kernels()
        return self._k

    # ------------------------------------------------------------ stages
    def detect(self, frame: Frame) -> Detections:
        """Robots in ``frame`` (validated by the caller with ``frame_problem``)."""
        k = self.kernels
        v = self.cfg.vision
        img = frame.image
        if not img.flags.c_contiguous:
            img = np.ascontiguousarray(img)
        self._buffers(img.shape[:2])
        n_ids = self.ids.shape[0]
        fmt = frame.pixel_format
        times: dict[str, float] = {}
        t0 = time.perf_counter()
        stride = v.coarse_stride
        if fmt == "BayerRG10":
            scale, black, top = 1.0, v.black_level_dn, 1023
        elif fmt == "BayerRG8":
            scale, black, top = 1023.0 / 255.0, v.black_level_dn * 255.0 / 1023.0, 255
        else:  # BGR8: the camera's own conversion has already removed the black level
            scale, black, top = 1023.0 / 255.0, 0.0, 255
        bayer = fmt.startswith("Bayer")
        if self._floor_due:
            self.refresh_background()  # nobody did after the last frame: now, from its coarse image
        if self._floor is None:
            # the first frame: the floor's level sets the threshold: sample, estimate, then label
            if bayer:
                k.coarse_mosaic(img, stride, black, scale, self.coarse, self.peak)
            else:
                k.coarse_colour(img, stride, scale, self.coarse, self.peak)
            if int(self.peak[0]) > top:
                return self._dropped(n_ids, "corrupt", times, t0)
            self._estimate_floor()
            n = k.label_coarse(
                self.coarse, self._threshold(), self.parent, self.prov, self.cstats, self.prev_row, self.cur_row
            )
        else:
            # the last estimate stands: sample and label in one pass
            args = (
                stride,
                black,
                scale,
                self._threshold(),
                self.coarse,
                self.parent,
                self.prov,
                self.cstats,
                self.prev_row,
                self.cur_row,
                self.peak,
            )
            n = k.detect_mosaic(img, *args) if bayer else k.detect_colour(img, stride, *args[2:])
            if int(self.peak[0]) > top:
                return self._dropped(n_ids, "corrupt", times, t0)
            # A new estimate from this frame's coarse image (the same samples) is due; it waits
            # for refresh_background, after the frame's panoramas are out: made here it cost
            # 0.3-1 ms every background_every frames, 3 % of frames, all in the latency's p99.
            self._floor_due = self._frames_since_floor + 1 >= v.background_every
        self._frames_since_floor += 1
        floor = self._floor[0]
        if n < 0:
            return self._dropped(n_ids, "cluttered", times, t0)
        r = self.radius
        margin = v.crop_margin_r * r + stride
        # blobs whose crops would overlap go into one crop, so no light is seen by two crops
        gap = max(v.cluster_gap_r * r, 2.0 * margin + 4.0)
        nb = k.cluster_boxes(
            self.cstats,
            n,
            stride,
            v.coarse_min_count,
            gap,
            margin,
            v.max_crop_r * r,
            img.shape[0],
            img.shape[1],
            self.parent,
            self.boxes,
        )
        t1 = time.perf_counter()
        times["detect"] = t1 - t0
        if bayer:
            npx = k.demosaic_crops(img, self.boxes, nb, black, self.wb, scale, top, self.buf, self.offsets, self.tops)
        else:
            npx = k.colour_crops(img, self.boxes, nb, black, self.wb, scale, top, self.buf, self.offsets, self.tops)
        if npx == -2:
            return self._dropped(n_ids, "corrupt", times, t0)
        if npx < 0:
            return self._dropped(n_ids, "cluttered", times, t0)
        t2 = time.perf_counter()
        times["demosaic"] = t2 - t1
        m = k.segment_crops(
            self.buf,
            self.offsets,
            self.tops,
            self.boxes,
            nb,
            floor / 2.0,
            v.white_dn,
            v.white_rel,
            v.chroma_dn,
            v.chroma_rel,
            v.saturation,
            v.clip_dn,
            v.min_component_px,
            v.hue_join_deg,
            v.split_r * r,
            self.kind_map,
            self.hue_map,
            self.labels,
            self.stack,
            self.members,
            self.comps,
        )
        if m < 0:
            return self._dropped(n_ids, "cluttered", times, t0)
        nr = k.assemble_robots(
            self.comps,
            m,
            nb,
            r,
            v.led_offset_r,
            v.matrix_side_r,
            v.min_white_px,
            v.min_led_px,
            self.cand,
            self.used,
            self.robots,
        )
        k.orient_robots(
            self.robots, nr, self.buf, self.offsets, self.boxes, v.matrix_side_r * r, floor / 2.0, self.orient_scratch
        )
        det = self._identify(self.robots[:nr], self.comps, nb)
        times["identify"] = time.perf_counter() - t2
        det.timings_s = times
        return det

    def refresh_background(self) -> None:
        """Work a frame leaves that can wait until its panoramas are out: the floor's level
        from that frame's coarse image, when due (every ``background_every`` frames; it sets the
        detection threshold from the next frame on). Call between frames; :meth:`detect` does
        it itself first if nobody did."""
        if self._floor_due:
            self._floor_due = False
            self._estimate_floor()

    def _threshold(self) -> float:
        floor, noise = self._floor
        v = self.cfg.vision
        return floor + max(v.coarse_threshold_dn, v.coarse_sigmas * noise)

    def _estimate_floor(self) -> None:
        """The floor's coarse level and noise (median and scaled MAD of every 4th coarse pixel
        each way): robots cover a few per cent of the image, so the median is the floor."""
        sample = self.coarse[::4, ::4].ravel()
        med = float(np.median(sample))
        mad = float(np.median(np.abs(sample - med)))
        self._floor = (med, 1.4826 * mad)
        self._frames_since_floor = 0

    def _dropped(self, n_ids: int, reason: str, times: dict[str, float], t0: float) -> Detections:
        det = Detections.empty(n_ids, reason)
        times["detect"] = time.perf_counter() - t0
        det.timings_s = times
        return det

    def _identify(self, robots: np.ndarray, comps: np.ndarray, nb: int) -> Detections:
        v = self.cfg.vision
        n_ids = self.ids.shape[0]
        nr = robots.shape[0]
        if nr == 0:
            det = Detections.empty(n_ids)
            det.n_candidates = nb
            return det
        c = self.hues.shape[0]
        keep = np.zeros(nr, np.int64)
        ll = np.zeros((nr, n_ids))
        hues = np.zeros((nr, 2))
        best = np.zeros(nr, np.int64)
        conf = np.zeros(nr)
        chroma = np.zeros((nr, 2, 2))
        llx = np.zeros((nr, n_ids))
        if self.id_model is None:
            d = self.kernels.identify_robots(
                robots,
                nr,
                comps,
                self.radius,
                self.hues,
                v.hue_sigma_deg,
                v.hue_outlier,
                self.front_index,
                self.back_index,
                keep,
                np.zeros(c),
                np.zeros(c),
                ll,
                llx,
                hues,
                chroma,
                best,
                conf,
            )
        else:
            d = self.kernels.identify_measured(
                robots, nr, comps, self.radius, self.id_model, v.hue_outlier, keep, ll, llx, hues, chroma, best, conf
            )
        robots = robots[keep.astype(bool)]
        ll, llx, hues, best, conf, chroma = ll[:d], llx[:d], hues[:d], best[:d], conf[:d], chroma[:d]
        hues[hues < 0] = np.nan
        chroma[chroma < 0] = np.nan
        single = robots[:, R_SINGLE] > 0
        quality = np.clip(1.0 - robots[:, R_SCORE], 0.0, 1.0) * np.where(single, 0.5, 1.0)
        xy = robots[:, R_X : R_Y + 1].copy()
        heading = robots[:, R_HEADING].copy()
        # parallax: the lights are above the floor, so they image too far from the optical
        # axis; their ground point is the same ray scaled back to the floor
        pp = np.asarray(v.principal_point_px)
        xy = pp + (xy - pp) * ((v.camera_height_m - v.light_height_m) / v.camera_height_m)
        off = v.centre_offset_r * self.radius
        if off:
            xy[:, 0] += off * np.cos(heading)
            xy[:, 1] += off * np.sin(heading)
        return Detections(
            xy,
            heading,
            ll,
            self.ids[best],
            conf,
            quality,
            single,
            hues[:, 0],
            hues[:, 1],
            robots[:, R_CROP].astype(np.int64),
            nb,
            chroma=chroma,
            orientation=robots[:, R_ORIENT].copy(),
            identity_loglik_flipped=llx,
        )


def load_colour_model(path: str | Path) -> ColourModel:
    """The measured colour model in the JSON file ``path`` (``flock calibrate colours``);
    ``ConfigError`` naming the file when it cannot be read or is not one."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"vision.colour_model = {str(p)!r}: cannot read it ({exc})") from None
    try:
        return ColourModel.from_json(data)
    except ConfigError as exc:
        raise ConfigError(f"vision.colour_model = {str(p)!r}: {exc}") from None


def measure_hues(detections: list[Detections], cfg: AdminConfig, min_confidence: float = 0.9) -> list[float | None]:
    """The hue the camera sees for each palette colour (``vision.measured_hues_deg``), from
    detections of robots identified with at least ``min_confidence``: per colour, the circular
    mean of the hues of the LEDs showing it. ``None`` for a colour no confident LED showed.

    Run it on a few frames of the real rig (robots still, lights on) when its filters and LEDs
    shift hues far enough to cost confidence; with the defaults it is a check, not a necessity.
    """
    pal = cfg.palette
    sums = np.zeros((len(pal.colours), 2))
    for det in detections:
        for j in range(len(det)):
            if det.identity_confidence[j] < min_confidence:
                continue
            f, b = pal.indices(int(det.identity[j]))
            for colour, hue in ((f, det.front_hue_deg[j]), (b, det.back_hue_deg[j])):
                if np.isfinite(hue):
                    sums[colour] += (math.cos(math.radians(hue)), math.sin(math.radians(hue)))
    out: list[float | None] = []
    for _c, s in enumerate(sums):
        if not s.any():
            out.append(None)
        else:
            out.append(round(math.degrees(math.atan2(s[1], s[0])) % 360.0, 2))
    return out


def contact_pairs(xy_px: np.ndarray, radius_px: float, margin_px: float) -> list[tuple[int, int]]:
    """Index pairs of robots whose centres are closer than two radii plus ``margin_px``."""
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    if xy.shape[0] < 2:
        return []
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    i, j = np.nonzero(np.triu(d < 2.0 * radius_px + margin_px, k=1))
    return list(zip(i.tolist(), j.tolist()))


__all__ = ["Detections", "Vision", "contact_pairs", "hue_deg", "load_colour_model", "measure_hues"]

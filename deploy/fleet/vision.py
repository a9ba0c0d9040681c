"""The fleet administrator on a camera: frames -> vision -> every robot's panorama.

``flock loop admin FLEET --source SPEC`` runs the paper's administrator for a fleet: a frame
source (:mod:`administrator.sources`), the vision pipeline (:class:`administrator.pipeline.
Administrator`: detection, identities from the LED patterns, tracking, calibration,
panoramas), and the fleet's data and control planes. Only the frame source differs between
the lab and its emulation:

- ``daheng`` (gxipy), ``harvesters`` (any GenTL camera; ``camera.gentl_producer``),
  ``camera:INDEX`` (an OpenCV camera), ``video:PATH`` (a recorded video), ``replay:DIR``
  (a run folder's ``camera/`` recording, paced to its timestamps);
- ``world``: the emulated world's snapshots (``--world-poses``) drawn by the simulated camera
  (:class:`sim.camera.feed.WorldCamera`: each BOLT as its LEDs and matrix were last set by its
  worker through spherov2), so the whole real-rig path runs with emulators at both hardware
  boundaries.

Vision's settings come from ``--vision FILE`` (its ``[admin]`` table; defaults otherwise); the
fleet decides what must agree with it: the palette (the fleet's, every identity its robots
use in play), the robots' radius, the anchor (the fleet's ``arena.anchor_m`` when the model
uses an anchor, at the model's ``anchor_radius_a``). A robot is published under its fleet id
(vision knows it by its pattern's index).

The time a frame counts as captured is when it reached this process (a camera's exposure and
transfer come before it, and are the camera's).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from administrator import sources
from administrator.calibration import Calibration
from administrator.config import load_admin_config
from administrator.frames import Frame, FrameSource
from administrator.hub import PanoramaFrame
from administrator.recording import RecordedFrames
from administrator.truth import StepResult
from shared.errors import ConfigError, DeadlineError, InputError
from sim.camera.config import RenderConfig
from sim.camera.feed import CameraPlacement, WorldCamera
from sim.camera.render import Renderer
from sim.world.client import PoseSubscriber

NS = 1_000_000_000
SOURCES = ("world", "daheng", "harvesters", "camera:INDEX", "video:PATH", "replay:DIR")


def rig_admin_config(fleet, path: str | Path | None = None):
    """The vision configuration (``[admin]`` of ``path``, or the defaults) made to agree with
    the fleet: palette, robot radius, anchor."""
    return fleet_admin_config(fleet, load_admin_config(path))


def fleet_admin_config(fleet, cfg):
    """``cfg`` (an :class:`administrator.config.AdminConfig`) made to agree with the fleet:
    the palette (the fleet's colours, every identity its robots use), the robots' radius, the
    anchor (``arena.anchor_m`` at the model's ``anchor_radius_a`` when the model has one)."""
    identities = fleet.identity_indices
    palette = dataclasses.replace(
        fleet.palette.config, robots=max(identities) + 1 if identities else 1, matrix_level=cfg.palette.matrix_level
    )
    model = fleet.loop.model
    radius = fleet.arena.radius_m
    anchor_px = None
    if model.anchor:
        anchor_px = tuple(float(v) for v in Calibration(cfg.calibration).arena_to_px([fleet.arena.anchor_m])[0])
    pano = dataclasses.replace(
        cfg.panorama, robot_radius_m=radius, anchor_px=anchor_px, anchor_radius_m=model.anchor_radius_a * radius
    )
    return dataclasses.replace(cfg, palette=palette, panorama=pano)


class WorldFeed(FrameSource):
    """Frames of the emulated world drawn by the simulated camera (``camera``: a
    :class:`sim.camera.feed.WorldCamera`): the newest snapshot the world published
    (``poses``: a ``PoseSubscriber``), rendered on each read; snapshots published while the
    previous frame was drawn are skipped, as a camera's would be by a slow reader."""

    name = "world"

    def __init__(self, poses, camera) -> None:
        self.poses, self.camera = poses, camera
        self.last_snapshot = None  # the world's snapshot of the newest frame (its true poses)
        self._last = -1
        self._count = 0

    def read(self, timeout_s: float | None = None) -> Frame:
        deadline = time.monotonic() + (1.0 if timeout_s is None else timeout_s)
        snap = None
        while snap is None or snap.frame == self._last:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeadlineError("world feed: no new snapshot")
            snap = self.poses.recv(remaining)
            received = time.monotonic()
        self._last = snap.frame
        self.last_snapshot = snap
        raw = self.camera.render(snap)
        self._count += 1
        # received_monotonic: when the snapshot arrived, before it was drawn (the world's clock
        # against this host's, for whoever times commands against frames)
        return Frame(
            raw,
            snap.scene_ns / NS,
            self._count - 1,
            "BayerRG10",
            {"source": self.name, "world_frame": int(snap.frame), "received_monotonic": received},
        )

    def close(self) -> None:
        self.camera.close()


def open_source(spec: str, cfg, fleet, world_poses: str | None = None, seed: int = 0) -> FrameSource:
    """The frame source ``spec`` (one of :data:`SOURCES`) with vision's camera settings."""
    kind, _, arg = spec.partition(":")
    if kind == "world":
        if not world_poses:
            raise InputError("--source world: needs --world-poses (the world's snapshots)")

        c = cfg.calibration
        placement = CameraPlacement(metres_per_px=c.metres_per_px, origin_px=tuple(c.origin_px), y_up=c.y_up)
        render = RenderConfig()
        if render.sensor.width_px != cfg.camera.width_px or render.sensor.height_px != cfg.camera.height_px:
            raise ConfigError(
                f"admin.camera: {cfg.camera.width_px}x{cfg.camera.height_px}, but the simulated camera "
                f"draws {render.sensor.width_px}x{render.sensor.height_px}"
            )
        identities = fleet.identity_indices
        camera = WorldCamera(
            Renderer(render, cfg.palette), placement, identities, np.random.default_rng([seed, 0xCA3E])
        )
        return WorldFeed(PoseSubscriber(world_poses), camera)
    if kind == "daheng":
        return sources.DahengSource(cfg.camera)
    if kind == "harvesters":
        return sources.HarvestersSource(cfg.camera)
    if kind == "camera":
        try:
            return sources.VideoSource(int(arg), cfg.camera.read_timeout_s, cfg.camera.max_timeouts)
        except ValueError:
            raise InputError(f"--source {spec!r}: camera:INDEX needs a number") from None
    if kind == "video" and arg:
        return sources.VideoSource(Path(arg), cfg.camera.read_timeout_s, cfg.camera.max_timeouts)
    if kind == "replay" and arg:
        return RecordedFrames(Path(arg), pace=True)  # either layout: raw chunks or PNGs
    raise InputError(f"--source {spec!r}: expected one of {', '.join(SOURCES)}")


class VisionLoop:
    """The administrator's loop on a frame source: ``step`` reads one frame, runs vision and
    publishes every seen fleet robot's panorama (the role :class:`administrator.truth.ClosedLoop`
    plays on the world's true poses; same :class:`~administrator.truth.StepResult`).

    ``identities[i]``: the palette index of fleet robot ``robots[i]``."""

    def __init__(self, hub, source: FrameSource, vision, robots: list[int], identities: list[int]) -> None:
        self.hub, self.source, self.vision = hub, source, vision
        self.robots = list(robots)
        self.by_identity = dict(zip(identities, self.robots))
        self.last = None  # the newest vision result
        self.last_frame: Frame | None = None  # the newest raw frame (a run folder records it)
        self.times_ns: dict[str, int] = {}  # the newest step's capture, vision, publish (monotonic ns)

    def step_realtime(self, timeout_s: float = 1.0):
        self.hub.service(0.0)
        try:
            frame = self.source.read(timeout_s)
        except DeadlineError:
            return None
        t_capture = time.monotonic_ns()
        res = self.vision.process(frame)
        t_vision = time.monotonic_ns()
        self.last = res
        ids, headings, pans = [], [], []
        for identity, pan in sorted(res.panoramas.items()):
            robot = self.by_identity.get(int(identity))
            if robot is None:
                continue
            ids.append(robot)
            headings.append(float(res.heading_m[identity]))
            pans.append(pan)
        loop_frame = PanoramaFrame(t_capture, int(round(frame.capture_time_s * NS)), ids, headings, pans)
        seq = self.hub.publish_frame(loop_frame)
        self.last_frame = frame
        self.times_ns = {"capture": t_capture, "vision": t_vision, "publish": time.monotonic_ns()}
        self.vision.between_frames()
        self.hub.service(0.0)
        return StepResult(seq, res, stage_ns={"vision": t_vision - t_capture}, frame=loop_frame)

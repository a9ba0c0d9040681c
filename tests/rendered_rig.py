"""A calibration rig without processes, shared by the colour tests: still robots drawn by the
simulated camera with the lights their links were last told to show, seen by the real
administrator (the rig protocol of :mod:`deploy.calibrate.rigs`), on a made-up 42 Hz clock."""

from __future__ import annotations

import dataclasses

import numpy as np

from administrator.config import AdminConfig
from administrator.frames import Frame
from administrator.pipeline import Administrator
from sim.camera.render import Lights, Renderer

FRAME_RATE_HZ = 42


class RenderedRig:
    """``poses``: :class:`sim.camera.render.RobotPose` of the still robots; ``seed`` the
    camera noise's. ``shown`` keeps every set of patterns the calibration asked for."""

    def __init__(self, renderer: Renderer, admin: AdminConfig, poses, seed: int = 0) -> None:
        self.renderer, self.poses = renderer, poses
        self.robots = len(poses)
        self.identities = [p.id for p in poses]
        self.vision = Administrator(admin)
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.shown = []
        self.patterns = [None] * self.robots

    def show(self, patterns) -> None:
        self.patterns = list(patterns)
        self.shown.append(self.patterns)

    def now(self) -> float:
        return self.t

    def check(self) -> None:
        pass

    def frame(self):
        poses = []
        for p, pat in zip(self.poses, self.patterns):
            m = np.zeros((8, 8, 3), np.uint8)
            x1, y1, x2, y2 = pat.matrix_region
            m[y1 : y2 + 1, x1 : x2 + 1] = pat.matrix_level
            poses.append(dataclasses.replace(p, lights=Lights(pat.front, pat.back, m)))
        raw = self.renderer.render_raw(poses, self.rng)
        self.t += 1 / FRAME_RATE_HZ
        return self.t, self.vision.process(Frame(raw, self.t, round(self.t * FRAME_RATE_HZ))), None

"""What a calibration drives and watches: a rig of robots whose links live in their own process
(:mod:`deploy.calibrate.links`) and whose frames go through the administrator's vision, on the
emulated rig (:class:`EmulatedRig`: world, simulated camera) or on a fleet's own robots on one
host (:class:`FleetRig`: its adapters, its camera). :mod:`deploy.calibrate.delay` and
:mod:`deploy.calibrate.yaw` measure on either.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing
import tempfile
import time
from pathlib import Path

import numpy as np

from administrator.frames import Frame
from administrator.pipeline import Administrator
from deploy.calibrate.links import drive_links
from deploy.fleet.plan import plan
from deploy.fleet.vision import open_source, rig_admin_config
from deploy.processes import flock_argv, spawn, stop
from pyrobot.link import LinkConfig
from shared.bolt import identity_pattern
from shared.errors import ConfigError, DeadlineError
from sim.camera.feed import WorldCamera, snapshot_poses
from sim.camera.render import Renderer, RobotPose
from sim.world.client import WorldClient

NS = 1_000_000_000


class _Rig:
    """What a calibration drives and watches (a context manager): ``robots`` robots, their
    links in their own process (:func:`deploy.calibrate.links.drive_links`: spherov2's client behind the latest-wins
    mailbox, every target handed over each frame period as a worker would), frames through the
    administrator's vision. ``frame()`` -> ``(t_s, result, true headings or None)``;
    ``heading(result, k)``, ``position(result, k)``: robot ``k`` as vision saw it;
    ``send((k, heading[, speed]))``; ``check()`` raises when the link process died;
    ``truth_yaw_rad()``: the robots' true yaw offsets where they are known (emulation);
    ``show(patterns)``: the robots show other lights. ``record``: a
    :class:`deploy.calibrate.record.RigRecorder` writing the calibration's run folder (every
    frame and target), or ``None``."""

    what = "calibration"
    robots = 0
    identities: list[int] = []
    record = None
    log_index: list[int] = []  # robot k's row in the run folder's log

    def _start_record(self, yaw_offset_rad, command_interval_s: float, processes: list[dict], world_state=None) -> None:
        if self.record is not None:
            processes = [*processes, {"role": "links", "pid": self._driver.pid, "robot": None}]
            self.record.start(int(time.time() * 1000), yaw_offset_rad, command_interval_s, processes, world_state)

    def _start_links(self, es, links: list, targets: list[int], period_s: float) -> None:
        self._spawn_links(es, links, targets, period_s)
        self._await_links("did not connect within 60 s")

    def _spawn_links(self, es, links: list, targets: list[int], period_s: float) -> None:
        """Start the link process (it connects the robots meanwhile: :meth:`_await_links`)."""
        self._links, self._period_s = list(links), period_s
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe()
        self._driver = ctx.Process(
            target=drive_links, args=(child_conn, links, [int(x) for x in targets], period_s), daemon=True
        )
        self._driver.start()
        es.callback(self._stop_driver)

    def show(self, patterns: list) -> None:
        """Robot ``k`` shows ``patterns[k]`` (an :class:`~shared.bolt.IdentityPattern`) on its
        live link, and on any reconnect (each robot's target heading stays). Returns once every
        robot has acknowledged its lights."""
        if len(patterns) != len(self._links):
            raise ConfigError(f"{self.what}: {len(patterns)} patterns for {len(self._links)} robots")
        if list(patterns) == [link.identity for link in self._links]:
            return  # shown already
        self.check()
        self._links = [dataclasses.replace(link, identity=p) for link, p in zip(self._links, patterns)]
        self._conn.send({"show": list(patterns)})
        self._await_links("did not show their new lights within 60 s")

    def _await_links(self, late: str) -> None:
        """The link process's answer that every link is connected (raises with ``late``, or
        with the process's error)."""
        if not self._conn.poll(60):
            raise DeadlineError(f"{self.what}: the robot links {late}")
        hello = self._conn.recv()
        if "error" in hello:
            raise DeadlineError(f"{self.what}: {hello['error']}")

    def now(self) -> float:
        """The frames' clock now (seconds): frame times and this are comparable."""
        raise NotImplementedError  # each rig has its own clock

    def heading(self, res, k: int) -> float:
        i = self.identities[k]
        return float(res.heading_m[i]) if res.state is not None and i < len(res.heading_m) else math.nan

    def position(self, res, k: int):
        return res.xy_m[self.identities[k]]

    def truth_yaw_rad(self) -> list[float] | None:
        return None

    def send(self, target: tuple) -> None:
        self._conn.send(target)
        if self.record is not None:
            self.record.command(self.log_index[target[0]], target[1], target[2] if len(target) > 2 else None)

    def check(self) -> None:
        if not self._driver.is_alive():
            raise DeadlineError(f"{self.what}: the link process exited")

    def _stop_driver(self) -> None:
        try:
            self._conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._driver.join(15)
        if self._driver.is_alive():
            self._driver.terminate()

    def __exit__(self, *exc: object) -> None:
        self._es.close()


class EmulatedRig(_Rig):
    """A calibration's emulated rig: a realtime world of ``cfg``'s robots behind spherov2's
    TCP relay, the simulated camera drawing it, vision. ``targets``: each robot's first BOLT
    heading; ``patterns``: what each robot shows first (default its identity pattern). Also
    ``world`` (a :class:`~sim.world.client.WorldClient`), for the truth."""

    def __init__(self, cfg, targets: list[int], seed: int, what: str, patterns: list | None = None) -> None:
        self.cfg, self.targets, self.seed, self.what = cfg, [int(x) for x in targets], seed, what
        self.patterns = patterns
        self.robots = cfg.run.robots
        self.identities = list(range(self.robots))
        self.log_index = list(range(self.robots))

    def __enter__(self) -> EmulatedRig:
        cfg = self.cfg
        self._es = es = contextlib.ExitStack()
        try:
            d = es.enter_context(tempfile.TemporaryDirectory(prefix="visflock-rig-"))
            path = Path(d) / "config.toml"
            path.write_text(cfg.to_toml(), encoding="utf-8")
            world_proc = spawn(flock_argv("world", "--config", str(path)), ready=True, timeout_s=60)
            es.callback(stop, world_proc, 5)
            info = world_proc.info
            links = [
                LinkConfig(
                    transport="tcp",
                    name=info["names"][r],
                    tcp_host=info["tcp_host"],
                    tcp_port=info["tcp_port"],
                    bt_adapter=f"rig-{info['tcp_port']}",
                    identity=identity_pattern(r, cfg.admin.palette) if self.patterns is None else self.patterns[r],
                )
                for r in range(self.robots)
            ]
            self._spawn_links(es, links, self.targets, cfg.run.frame_period_s)
            self.world = es.enter_context(WorldClient(info["control"], timeout_s=10))
            renderer = Renderer(cfg.render, cfg.admin.palette)
            self.camera = es.enter_context(
                WorldCamera(renderer, cfg.placement, list(range(self.robots)), np.random.default_rng([self.seed, 0xCA]))
            )
            self.vision = Administrator(cfg.admin)
            # while the links connect in their process: the camera's and vision's kernels
            # load (or compile), which the first frame would otherwise wait for (seconds)
            warm_up(cfg, renderer, self.world.snapshot())
            self._await_links("did not connect within 60 s")
            self._start_record(
                self.truth_yaw_rad(),
                cfg.worker.link.command_interval_s,
                [{"role": "world", "pid": world_proc.pid, "robot": None}],
                self.world.state,
            )
        except BaseException:
            es.close()
            raise
        return self

    def frame(self):
        snap = self.world.snapshot()
        t = snap.scene_ns / NS
        t_capture = time.monotonic_ns()
        frame = Frame(self.camera.render(snap), t, int(snap.frame), "BayerRG10")
        t_vision0 = time.monotonic_ns()
        res = self.vision.process(frame)
        if self.record is not None:
            times = {"capture": t_capture, "vision0": t_vision0, "vision": time.monotonic_ns()}
            self.record.frame(frame, res, snap, times)
        return t, res, snap.headings

    def now(self) -> float:
        return self.world.snapshot().scene_ns / NS

    def truth_yaw_rad(self) -> list[float]:
        return list(self.world.state()["yaw_offset_rad"])


def warm_up(cfg, renderer: Renderer, snap) -> None:
    """Render ``snap`` (the robots where they stand, showing the palette's patterns) twice
    and see it with a vision of ``cfg.admin`` that is then discarded: the renderer's and
    vision's kernels are loaded, and neither the rig's camera noise nor its tracker is
    touched."""
    poses = [
        RobotPose(p.id, p.x_px, p.y_px, p.heading_rad)
        for p in snapshot_poses(snap, list(range(len(snap.positions))), cfg.placement)
    ]
    rng, warm = np.random.default_rng(0), Administrator(cfg.admin)
    for k in range(2):
        warm.process(Frame(renderer.render_raw(poses, rng), k * cfg.run.frame_period_s, k, "BayerRG10"))


class FleetRig(_Rig):
    """A calibration on a fleet's own robots from one of its hosts: the robots the fleet's
    plan puts on ``host`` (default the administrator's), linked from this process through
    their adapters (bleak, or the adapter's relay), seen through ``source``
    (:func:`deploy.fleet.vision.open_source`) and vision (:func:`deploy.fleet.vision.rig_admin_config`).
    ``fleet_indices``: which of the fleet's robots (positions in the file) these are."""

    def __init__(
        self,
        fleet,
        source: str,
        vision_path=None,
        world_poses: str | None = None,
        host: str = "",
        seed: int = 0,
        what: str = "calibration",
        targets: list[int] | None = None,
    ) -> None:
        self.fleet, self.source_spec, self.vision_path, self.world_poses = fleet, source, vision_path, world_poses
        self.host = host or fleet.administrator.host
        self.seed, self.what = seed, what
        self.placements = plan(fleet).on_host(self.host)
        if not self.placements:
            raise ConfigError(f"host {self.host!r}: the fleet's plan puts no robot there (choose one with --host)")
        self.robots = len(self.placements)
        self.fleet_indices = [p.index for p in self.placements]
        self.identities = [fleet.identity_index(i) for i in self.fleet_indices]
        self.log_index = list(self.fleet_indices)  # the log has every robot of the fleet, in its order
        self.targets = [0] * self.robots if targets is None else [int(x) for x in targets]

    def __enter__(self) -> FleetRig:
        self._es = es = contextlib.ExitStack()
        try:
            cfg = rig_admin_config(self.fleet, self.vision_path)
            links = [self.fleet.link_config(p.index, p.adapter, p.relay, self.host) for p in self.placements]
            self._start_links(es, links, self.targets, self.fleet.loop.frame_period_s)
            self.source = es.enter_context(
                open_source(self.source_spec, cfg, self.fleet, self.world_poses, seed=self.seed)
            )
            self.vision = Administrator(cfg)
            command_interval_s = self.fleet.link_config(self.fleet_indices[0], "x", "").command_interval_s
            self._start_record(None, command_interval_s, [])
        except BaseException:
            es.close()
            raise
        return self

    def frame(self):
        frame = self.source.read(1.0)
        t_capture = time.monotonic_ns()
        # the frames' clock against this host's: a live camera stamps this host's monotonic
        # clock (offset about 0); a recording or the emulated world has its own
        received = frame.meta.get("received_monotonic", time.monotonic())
        self._offset = frame.capture_time_s - received
        t_vision0 = time.monotonic_ns()
        res = self.vision.process(frame)
        if self.record is not None:
            # the emulated world's snapshot the frame was drawn from: its true poses (--source world)
            snap = getattr(self.source, "last_snapshot", None)
            times = {"capture": t_capture, "vision0": t_vision0, "vision": time.monotonic_ns()}
            self.record.frame(frame, res, snap, times)
        return frame.capture_time_s, res, None

    def now(self) -> float:
        return time.monotonic() + self._offset

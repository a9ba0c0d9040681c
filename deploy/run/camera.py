"""The emulated rig's overhead camera: a process that renders world snapshots to raw frames.

On the paper's rig the camera is a device: exposing and transferring a frame costs the
administrator's computer nothing. Here the simulated camera (:mod:`sim.camera`) takes tens of
milliseconds of CPU per 1920x1200 frame, so it runs in its own process (``flock run-camera``,
started by ``flock run``): the administrator's process stays light, and the scheduler does not
hold the administrator back for the camera's work while it publishes panoramas (with every
process in its own session, Linux shares the CPU between sessions, so a process that renders
is the one a waking worker preempts).

Protocol, one ZeroMQ PAIR over loopback (the administrator connects), every message a
msgpack header frame and, for frames, the raw image as a second frame:

- ``{"op": "render", "snap": <world snapshot, sim.world.protocol wire form>}`` ->
  ``{"frame", "scene_ns", "render_ns", "done_ns", "shape"}`` + ``(H, W)`` uint16 little-endian
  bytes: the snapshot drawn with every robot's recorded lights, noise from the run's seeded
  generator (frame by frame, a frame ahead on a thread), so lockstep runs are deterministic;
- ``{"op": "warm", "snap": ...}`` -> the same, drawing the palette's patterns instead of the
  recorded lights and with noise from a separate generator: frames that make vision compile
  every kernel before the run, without touching the run's noise;
- ``{"op": "stop"}`` -> ``{"stopped": true}`` and exit.

Anything else (or a malformed snapshot) is answered ``{"error": ...}``. The process prints
``{"event": "ready", "endpoint": ...}`` once it has rendered a first frame (its compiled
sensor kernel is loaded), and exits on ``stop``, SIGTERM or SIGINT.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zmq

from deploy.run.config import read_run_config
from shared.errors import DeadlineError, HardwareError
from shared.lifetime import stand_in_priority
from sim.camera.feed import WorldCamera, snapshot_poses
from sim.camera.render import Renderer, RobotPose
from sim.world.protocol import WorldSnapshot

MAX_REQUEST = 4 * 1024 * 1024

log = logging.getLogger(__name__)


def serve(folder: Path, endpoint: str = "tcp://127.0.0.1:*") -> int:
    """Run the camera of the run in ``folder`` until told to stop."""
    cfg = read_run_config(folder / "config.toml")
    r = cfg.run
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    stand_in_priority(r.camera_nice, r.camera_idle)  # before the noise thread starts: it inherits
    renderer = Renderer(cfg.render, cfg.admin.palette)
    ids = list(range(r.robots))
    warm_rng = np.random.default_rng([r.seed, 0x3A4])
    ctx = zmq.Context()
    try:
        with (
            WorldCamera(renderer, cfg.placement, ids, np.random.default_rng([r.seed, 0xCA])) as camera,
            ctx.socket(zmq.PAIR) as sock,
        ):
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST)
            sock.bind(endpoint)
            # load (or compile) the sensor kernel before saying ready
            t_warm = time.monotonic()
            renderer.render_raw([], np.random.default_rng(0))
            log.info(
                "renderer ready after %.1f s (%d robots, %dx%d px); serving at %s",
                time.monotonic() - t_warm,
                r.robots,
                cfg.render.sensor.width_px,
                cfg.render.sensor.height_px,
                sock.getsockopt_string(zmq.LAST_ENDPOINT),
            )
            print(json.dumps({"event": "ready", "endpoint": sock.getsockopt_string(zmq.LAST_ENDPOINT)}), flush=True)
            while not stop.is_set():
                if not sock.poll(100, zmq.POLLIN):
                    continue
                try:
                    req = msgpack.unpackb(sock.recv(zmq.NOBLOCK), raw=False)
                    op = req.get("op") if isinstance(req, dict) else None
                    if op == "stop":
                        log.info("asked to stop")
                        # the administrator closes its end right after asking: an answer it
                        # cannot take must not keep this process waiting for the SIGTERM
                        with contextlib.suppress(zmq.Again):
                            sock.send(msgpack.packb({"stopped": True}), zmq.NOBLOCK)
                        break
                    if op not in ("render", "warm"):
                        raise ValueError(f"unknown op {op!r:.40}")
                    snap = WorldSnapshot.from_wire(req.get("snap"))
                    t0 = time.monotonic_ns()
                    if op == "render":
                        raw = camera.render(snap)
                    else:
                        poses = [
                            RobotPose(p.id, p.x_px, p.y_px, p.heading_rad)
                            for p in snapshot_poses(snap, ids, cfg.placement)
                        ]
                        raw = renderer.render_raw(poses, warm_rng)
                    t1 = time.monotonic_ns()
                    head = {
                        "frame": snap.frame,
                        "scene_ns": snap.scene_ns,
                        "render_ns": t0,
                        "done_ns": t1,
                        "shape": list(raw.shape),
                    }
                    sock.send_multipart(
                        [msgpack.packb(head), np.ascontiguousarray(raw, "<u2").data], zmq.NOBLOCK, copy=False
                    )
                except zmq.Again:
                    continue  # the administrator is gone: nothing to answer
                except Exception as exc:  # a bad request is answered, never acted on
                    log.warning("refused a request: %s: %s", type(exc).__name__, exc)
                    try:
                        sock.send(msgpack.packb({"error": f"{type(exc).__name__}: {exc}"[:500]}), zmq.NOBLOCK)
                    except zmq.Again:
                        pass
    finally:
        ctx.term()
    return 0


class CameraClient:
    """The administrator's end of the camera's PAIR socket. ``render(snap, serve)`` asks
    for one frame and waits for it, calling ``serve()`` (the control plane) between short
    polls, with a deadline."""

    def __init__(self, ctx, endpoint: str, timeout_s: float = 30.0) -> None:
        self.zmq = zmq
        self.sock = ctx.socket(zmq.PAIR)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.MAXMSGSIZE, 64 * 1024 * 1024)
        self.sock.connect(endpoint)
        self.timeout_s = timeout_s

    def request(self, op: str, snap, serve=None) -> tuple[np.ndarray, dict, int]:
        """``(raw (H, W) uint16, header, delivered_ns)``: the frame and when it was in this
        process's memory (the capture time a camera driver would report)."""
        zmq = self.zmq
        self.sock.send(msgpack.packb({"op": op, "snap": snap.to_wire()}, use_bin_type=True))
        deadline = time.monotonic() + self.timeout_s
        while True:
            if self.sock.poll(2, zmq.POLLIN):
                frames = self.sock.recv_multipart(zmq.NOBLOCK, copy=False)
                delivered = time.monotonic_ns()
                head = msgpack.unpackb(frames[0].bytes, raw=False)
                if "error" in head:
                    raise HardwareError(f"camera: {head['error']}")
                h, w = head["shape"]
                raw = np.frombuffer(frames[1].buffer, dtype="<u2").reshape(h, w)
                return raw, head, delivered
            if time.monotonic() >= deadline:
                raise DeadlineError(f"camera: no frame within {self.timeout_s:g} s")
            if serve is not None:
                serve()

    def stop(self) -> None:
        try:
            self.sock.send(msgpack.packb({"op": "stop"}), self.zmq.NOBLOCK)
        except self.zmq.ZMQError:
            pass

    def close(self) -> None:
        self.sock.close(0)

    def __enter__(self) -> CameraClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main_camera(folder: Path) -> int:
    """``flock run-camera``."""
    try:
        return serve(folder)
    except Exception as exc:
        print(json.dumps({"event": "error", "error": f"{type(exc).__name__}: {exc}"}), flush=True)
        log.exception("flock run-camera: %s: %s", type(exc).__name__, exc)
        return 2

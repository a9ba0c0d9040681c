"""The world process: N emulated BOLTs behind spherov2's TCP adapter protocol, their motion,
and a clock that free-runs or advances only when told.

One asyncio loop on one thread runs everything, so physics, command arrival and snapshots
never race:

- a TCP server speaking spherov2's TCP relay protocol (``spherov2/adapter/tcp_server.py``):
  ``SCAN``, ``FIND``, ``INIT`` (connect to an address), ``SET_CALLBACK`` (notifications of a
  characteristic), ``WRITE``, ``END``; answers ``OK``/``ERROR`` with the request's sequence
  byte and ``ON_DATA`` notifications carrying the BOLT's response packets in <= 20-byte
  pieces, as BLE notifications would. spherov2's ``get_tcp_adapter`` client connects to it
  unchanged; one TCP connection is one BLE link as BlueZ holds it for the process that opened
  it. A client that ends it (``END``, what spherov2's ``close`` sends: bleak's
  ``disconnect``) drops the link and its BOLT stops. A client that vanishes without ``END``
  (killed) leaves the link **held**, as BlueZ does for a crashed process: the BOLT stays
  connected and keeps its last command, does not advertise (absent from ``SCAN``, ``FIND``
  finds nothing, ``INIT`` is refused) until the control request ``disconnect`` (BlueZ's
  ``org.bluez.Device1.Disconnect``) drops it; the ``drop`` fault (radio loss) drops a link,
  live or held;
- a ZeroMQ ROUTER for control requests (:mod:`sim.world.protocol`) and a PUB of snapshots;
- the clock: ``realtime`` advances physics to the wall clock every ``physics_dt_s`` and
  publishes every frame; ``lockstep`` stands still until a ``step`` request, then advances
  exactly the requested frames. Commands that arrive while it stands still take effect at the
  current world time plus the actuation latency, so a loop that waits for every robot's
  acknowledgement before stepping is deterministic.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import signal
import struct
import time
from collections.abc import Callable

import numpy as np
import zmq
import zmq.asyncio

from shared.bolt import byte_to_speed
from shared.errors import ProtocolError
from sim.config import InitialConditions
from sim.world import protocol as W
from sim.world.bolt import FLAG_BACKWARD, DriveCommand, EmulatedBolt
from sim.world.config import WorldConfig
from sim.world.physics import Bodies, advance, wrap

log = logging.getLogger(__name__)

# spherov2's TCP relay protocol (spherov2/adapter/tcp_consts.py)
OP_SCAN, OP_INIT, OP_SET_CALLBACK, OP_WRITE, OP_FIND, OP_END = 0x00, 0x01, 0x02, 0x03, 0x04, 0xFF
RESP_OK, RESP_ON_DATA, RESP_ERROR = b"\x00", b"\x01", b"\xff"
API_UUID = "00010002-574f-4f20-5370-6865726f2121"  # BOLT API characteristic (write + notify)
UNLOCK_UUID = "00020005-574f-4f20-5370-6865726f2121"  # the unlock handshake characteristic
NOTIFY_CHUNK = 20


class World:
    """The simulated world of ``cfg`` (see the module docstring). Use :meth:`serve`."""

    def __init__(self, cfg: WorldConfig) -> None:
        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        a = cfg.radius_m
        init = InitialConditions(
            disc_radius_a=cfg.init_disc_radius_m / a, min_separation_a=cfg.init_min_separation_m / a
        )
        self._init = init
        pos_a, headings = init.sample(cfg.robots, rng)
        self.bodies = Bodies(pos_a * a, wrap(headings), np.zeros(cfg.robots))
        if cfg.yaw_offsets == "random":
            self.yaw_offset = rng.uniform(-math.pi, math.pi, cfg.robots)
        else:
            self.yaw_offset = np.zeros(cfg.robots)
        dyn = cfg.dynamics
        self.bolts = [
            EmulatedBolt(
                i,
                cfg.name(i),
                cfg.address(i),
                int(dyn.actuation_latency_s * 1e9),
                int(dyn.min_command_interval_s * 1e9),
                dyn.require_unlock,
                dyn.power,
            )
            for i in range(cfg.robots)
        ]
        for i, bolt in enumerate(self.bolts):
            # A robot at rest holds the heading it has: its BOLT-frame heading now.
            bolt.drive = DriveCommand(self._bolt_heading(i), 0, 0, 0)
        self.by_address = {b.address: b for b in self.bolts}
        # robot index -> the writer of the TCP connection that holds its link now
        self._writers: dict[int, asyncio.StreamWriter] = {}
        # robots whose client vanished without ending its link (BlueZ keeps such links)
        self.held: set[int] = set()
        self.by_name = {b.name: b for b in self.bolts}
        self.scene_ns = 0
        self.frame = 0
        self.frame_ns = int(round(cfg.frame_period_s * 1e9))
        self.dt_ns = int(round(cfg.physics_dt_s * 1e9))
        self._frame_contacts = 0
        self._frame_walls = 0
        self.total_contacts = 0
        self._t0_wall = time.monotonic_ns()
        self._stop: asyncio.Event | None = None
        self.info: dict = {}

    # -- physics ------------------------------------------------------------------------------

    def place(self, seed: object) -> dict:
        """Put every robot somewhere new, at rest, as a person repositioning the robots between
        two experiments would: positions and headings drawn as at the start (the initial disc),
        from ``seed``; each BOLT holds its new heading (its yaw offset is its own and stays:
        its gyro follows the robot as it is turned). Commands still on their way are dropped."""
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise ValueError(f"place: seed must be an integer >= 0, got {seed!r:.20}")
        a = self.cfg.radius_m
        pos_a, headings = self._init.sample(self.cfg.robots, np.random.default_rng([self.cfg.seed, seed, 0x91ACE]))
        self.bodies.pos[:] = pos_a * a
        self.bodies.heading[:] = wrap(headings)
        self.bodies.speed[:] = 0.0
        for i, bolt in enumerate(self.bolts):
            bolt.hold(self._bolt_heading(i), self.scene_ns)
        return {"placed": self.cfg.robots, "positions_m": self.bodies.pos.tolist()}

    def _bolt_heading(self, i: int) -> int:
        return int(round(math.degrees(self.yaw_offset[i] - self.bodies.heading[i]))) % 360

    def now_ns(self) -> int:
        """World time at which a command arriving now takes its place."""
        if self.cfg.clock == "realtime":
            return max(self.scene_ns, time.monotonic_ns() - self._t0_wall)
        return self.scene_ns

    def _physics_step(self) -> None:
        n = self.cfg.robots
        dyn = self.cfg.dynamics
        target_h = np.empty(n)
        target_v = np.empty(n)
        for i, bolt in enumerate(self.bolts):
            while bolt.yaw_resets and bolt.yaw_resets[0] <= self.scene_ns:
                bolt.yaw_resets.popleft()
                # reset_yaw: the direction the robot faces now becomes its BOLT heading 0.
                self.yaw_offset[i] = self.bodies.heading[i]
                bolt.drive = DriveCommand(0, bolt.drive.speed, bolt.drive.flags, bolt.drive.received_ns)
            cmd = bolt.apply_due(self.scene_ns)
            target_h[i] = self.yaw_offset[i] - math.radians(cmd.heading_deg)
            v = byte_to_speed(cmd.speed, dyn.max_speed_m_s)
            target_v[i] = -v if cmd.flags & FLAG_BACKWARD else v
        pairs, walls = advance(
            self.bodies,
            target_h,
            target_v,
            self.cfg.physics_dt_s,
            math.radians(dyn.slew_rate_deg_s),
            dyn.speed_tau_s,
            self.cfg.radius_m,
            self.cfg.arena_half_m,
        )
        self._frame_contacts += pairs
        self._frame_walls += walls
        self.total_contacts += pairs
        self.scene_ns += self.dt_ns

    def advance_frames(self, frames: int) -> None:
        for _ in range(frames):
            for _ in range(self.cfg.substeps):
                self._physics_step()
            self.frame += 1

    def snapshot(self) -> W.WorldSnapshot:
        b = self.bodies
        snap = W.WorldSnapshot(
            self.frame,
            self.scene_ns,
            time.monotonic_ns(),
            b.pos.copy(),
            b.heading.copy(),
            b.speed.copy(),
            np.array([x.front for x in self.bolts], dtype=np.uint8).reshape(-1, 3),
            np.array([x.back for x in self.bolts], dtype=np.uint8).reshape(-1, 3),
            np.stack([x.matrix for x in self.bolts]).astype(np.uint8),
            self._frame_contacts,
            self._frame_walls,
        )
        return snap

    def state(self) -> dict:
        return {
            "frame": self.frame,
            "scene_ns": self.scene_ns,
            "total_contacts": self.total_contacts,
            "yaw_offset_rad": self.yaw_offset.tolist(),
            "held": sorted(self.held),
            "robots": [b.state() for b in self.bolts],
        }

    def drop_link(self, index: int) -> str:
        """The link of robot ``index`` goes down now, whoever holds it (a live client's
        connection is closed; a dead client's held link is released); its BOLT stops as a BOLT
        does when its link drops. Returns what the link was: ``connected``, ``held`` or ``idle``."""
        bolt = self.bolts[index]
        writer = self._writers.pop(index, None)
        was = "held" if index in self.held else "connected" if writer is not None else "idle"
        self.held.discard(index)
        if was != "idle":
            log.info("%s (robot %d): link dropped (it was %s)", bolt.name, index, was)
            bolt.link_down(self.now_ns(), self.cfg.dynamics.stop_on_disconnect)
        if writer is not None:
            writer.close()
        return was

    def _robot_arg(self, op: str, args: dict) -> int:
        """The robot an op names by ``robot`` (index), ``address`` or ``name`` (what BlueZ knows)."""
        if "name" in args and "address" not in args:
            bolt = self.by_name.get(args["name"]) if isinstance(args["name"], str) else None
            if bolt is None:
                raise ValueError(f"{op}: no device named {args['name']!r:.40}")
            return bolt.index
        if "address" in args:
            bolt = self.by_address.get(args["address"]) if isinstance(args["address"], str) else None
            if bolt is None:
                raise ValueError(f"{op}: no device with address {args['address']!r:.40}")
            return bolt.index
        robot = args.get("robot")
        if isinstance(robot, bool) or not isinstance(robot, int) or not 0 <= robot < len(self.bolts):
            raise ValueError(f"{op}: robot must be 0..{len(self.bolts) - 1}, got {robot!r:.20}")
        return robot

    # -- serving ------------------------------------------------------------------------------

    async def serve(self, on_ready: Callable[[dict], None]) -> None:
        """Bind everything, call ``on_ready(info)``, serve until a ``shutdown`` request."""
        self._stop = asyncio.Event()
        ctx = zmq.asyncio.Context()
        control = ctx.socket(zmq.ROUTER)
        poses = ctx.socket(zmq.PUB)
        for s in (control, poses):
            s.setsockopt(zmq.LINGER, 0)
        poses.setsockopt(zmq.SNDHWM, 16)
        control.bind(self.cfg.control)
        poses.bind(self.cfg.poses)
        self._poses = poses
        server = await asyncio.start_server(self._serve_link, self.cfg.tcp_host, self.cfg.tcp_port)
        port = server.sockets[0].getsockname()[1]
        self.info = {
            "event": "ready",
            "pid": os.getpid(),
            "clock": self.cfg.clock,
            "robots": self.cfg.robots,
            "names": [b.name for b in self.bolts],
            "addresses": [b.address for b in self.bolts],
            "tcp_host": self.cfg.tcp_host,
            "tcp_port": port,
            "control": control.getsockopt_string(zmq.LAST_ENDPOINT),
            "poses": poses.getsockopt_string(zmq.LAST_ENDPOINT),
            "frame_period_s": self.cfg.frame_period_s,
            "radius_m": self.cfg.radius_m,
            "arena_half_m": self.cfg.arena_half_m,
            "max_speed_m_s": self.cfg.dynamics.max_speed_m_s,
        }
        self._t0_wall = time.monotonic_ns()
        tasks = [asyncio.ensure_future(self._control_loop(control))]
        if self.cfg.clock == "realtime":
            tasks.append(asyncio.ensure_future(self._ticker()))
        log.info(
            "serving %d robots on the %s clock: spherov2 at %s:%d, control %s",
            self.cfg.robots,
            self.cfg.clock,
            self.cfg.tcp_host,
            port,
            self.info["control"],
        )
        on_ready(self.info)
        try:
            await self._stop.wait()
        finally:
            log.info("shutting down: every robot stops")
            for t in tasks:
                t.cancel()
            server.close()
            self._writers.clear()  # a link closed below is down already
            self.held.clear()
            for bolt in self.bolts:  # shutting down: every robot stops
                bolt.link_down(self.scene_ns, True)
            control.close(0)
            poses.close(0)
            ctx.term()

    def request_stop(self) -> None:
        if self._stop is not None:
            self._stop.set()

    async def _publish(self) -> None:
        try:
            await self._poses.send(W.encode_poses(self.snapshot()), zmq.NOBLOCK)
        except zmq.Again:
            pass
        self._frame_contacts = self._frame_walls = 0

    async def _ticker(self) -> None:
        """Realtime: physics follows the wall clock; a snapshot at every frame boundary."""
        steps_per_frame = self.cfg.substeps
        while True:
            target = time.monotonic_ns() - self._t0_wall
            published = False
            while self.scene_ns + self.dt_ns <= target:
                self._physics_step()
                if (self.scene_ns // self.dt_ns) % steps_per_frame == 0:
                    self.frame += 1
                    published = True
            if published:
                await self._publish()
            wait = (self.scene_ns + self.dt_ns - (time.monotonic_ns() - self._t0_wall)) / 1e9
            await asyncio.sleep(max(0.0, wait))

    async def _control_loop(self, sock) -> None:
        while True:
            frames = await sock.recv_multipart()
            if len(frames) < 2:
                continue
            ident, payload = frames[0], frames[-1]
            try:
                op, rid, args = W.decode_request(payload)
            except ProtocolError:
                continue
            try:
                result = await self._handle(op, args)
                reply = W.encode_reply(rid, True, result)
            except (ProtocolError, ValueError) as exc:
                reply = W.encode_reply(rid, False, str(exc))
            try:
                await sock.send_multipart([ident, reply], zmq.NOBLOCK)
            except zmq.ZMQError:
                pass
            if op == "shutdown":
                self._stop.set()

    async def _handle(self, op: str, args: dict) -> object:
        if op == "info":
            return self.info
        if op == "snapshot":
            return self.snapshot().to_wire()
        if op == "state":
            return self.state()
        if op == "shutdown":
            return {"frames": self.frame}
        if op == "fault":
            robot, mode = args.get("robot"), args.get("mode")
            if isinstance(robot, bool) or not isinstance(robot, int) or not 0 <= robot < len(self.bolts):
                raise ValueError(f"fault: robot must be 0..{len(self.bolts) - 1}, got {robot!r:.20}")
            if mode not in ("drop", "mute", "ok", "sleep"):
                raise ValueError(f"fault: mode must be drop, mute, ok or sleep, got {mode!r:.20}")
            bolt = self.bolts[robot]
            if mode == "drop":  # radio loss: the link drops, held by a dead client or not
                self.drop_link(robot)
            elif mode == "sleep":  # as after its idle time; did-sleep goes out with its next answer
                bolt.fall_asleep(self.now_ns())
            else:
                bolt.muted = mode == "mute"
            return {"robot": robot, "mode": mode, "connected": bolt.connected}
        if op == "disconnect":
            robot = self._robot_arg("disconnect", args)
            was = self.drop_link(robot)
            return {"robot": robot, "address": self.bolts[robot].address, "was": was, "connected": False}
        if op == "place":
            return self.place(args.get("seed"))
        if op == "step":
            if self.cfg.clock != "lockstep":
                raise ValueError("step: the world runs on the realtime clock")
            frames = args.get("frames", 1)
            if isinstance(frames, bool) or not isinstance(frames, int) or not 1 <= frames <= 100000:
                raise ValueError(f"step: frames must be an integer 1..100000, got {frames!r:.20}")
            self.advance_frames(frames)
            snap = self.snapshot()
            await self._publish()
            return snap.to_wire()
        raise ValueError(f"unknown op {op}")

    # -- spherov2's TCP relay protocol --------------------------------------------------------

    async def _serve_link(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        bolt: EmulatedBolt | None = None
        notify = False
        ended = False  # the client ended the link itself (END, or it broke the protocol)

        def send_error(message: str, seq: int | None) -> None:
            err = message.encode("utf-8")[:0xFFFF]
            writer.write(RESP_ERROR + struct.pack("!H", len(err)) + err + (b"" if seq is None else bytes([seq])))

        def notify_packets(packets: list[bytes]) -> None:
            if writer.is_closing() or not notify:
                return
            uuid = API_UUID.encode("ascii")
            for pkt in packets:
                for i in range(0, len(pkt), NOTIFY_CHUNK):
                    piece = pkt[i : i + NOTIFY_CHUNK]
                    writer.write(RESP_ON_DATA + struct.pack("!H", len(uuid)) + uuid + bytes([len(piece)]) + piece)

        try:
            while True:
                op = (await reader.readexactly(1))[0]
                if op == OP_END:
                    ended = True
                    break
                if op == OP_SCAN:
                    await reader.readexactly(4)  # scan timeout: the emulated robots answer at once
                    # a connected BOLT does not advertise: a scan sees only free ones
                    free = [b for b in self.bolts if not b.connected]
                    out = RESP_OK + struct.pack("!H", len(free))
                    for b in free:
                        name, addr = b.name.encode(), b.address.encode("ascii")
                        out += struct.pack("!H", len(name)) + name + struct.pack("!H", len(addr)) + addr
                    writer.write(out)
                elif op == OP_FIND:
                    size = struct.unpack("!H", await reader.readexactly(2))[0]
                    name = (await reader.readexactly(size)).decode("utf-8", "replace")
                    await reader.readexactly(4)
                    b = self.by_name.get(name)
                    if b is None or b.connected:
                        writer.write(RESP_ERROR + b"\x00\x00")
                    else:
                        n, a = b.name.encode(), b.address.encode("ascii")
                        writer.write(RESP_OK + struct.pack("!H", len(n)) + n + struct.pack("!H", len(a)) + a)
                elif op in (OP_INIT, OP_SET_CALLBACK, OP_WRITE):
                    head = await reader.readexactly(3)
                    seq, size = head[0], struct.unpack("!H", head[1:])[0]
                    arg = (await reader.readexactly(size)).decode("ascii", "replace")
                    payload = b""
                    if op == OP_WRITE:
                        psize = struct.unpack("!H", await reader.readexactly(2))[0]
                        payload = await reader.readexactly(psize)
                    if op == OP_INIT:
                        target = self.by_address.get(arg)
                        if target is None:
                            send_error(f"no device with address {arg}", seq)
                        elif target.connected or bolt is not None:
                            send_error(f"{arg}: already connected", seq)
                        else:
                            bolt = target
                            log.info("%s (robot %d): link up", bolt.name, bolt.index)
                            bolt.link_up()
                            self._writers[bolt.index] = writer
                            writer.write(RESP_OK + bytes([seq]))
                        await writer.drain()
                        continue
                    if bolt is None:
                        send_error("not connected", seq)
                        await writer.drain()
                        continue
                    if op == OP_SET_CALLBACK:
                        if arg.lower() == API_UUID:
                            notify = True
                        writer.write(RESP_OK + bytes([seq]))
                    else:
                        uuid = arg.lower()
                        if uuid == UNLOCK_UUID:
                            bolt.write_handshake(payload)
                            writer.write(RESP_OK + bytes([seq]))
                        elif uuid == API_UUID:
                            responses = bolt.write_api(payload, self.now_ns())
                            writer.write(RESP_OK + bytes([seq]))
                            delay = self.cfg.dynamics.ack_latency_s if self.cfg.clock == "realtime" else 0.0
                            if delay > 0:
                                asyncio.get_running_loop().call_later(delay, notify_packets, responses)
                            else:
                                notify_packets(responses)
                        else:
                            send_error(f"unknown characteristic {arg}", seq)
                else:
                    ended = True
                    break  # not spherov2's protocol: drop the connection
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass
        finally:
            if bolt is not None and self._writers.get(bolt.index) is writer:
                if ended:
                    self.drop_link(bolt.index)
                else:
                    # The client vanished without ending its link (killed): BlueZ keeps such a
                    # link up, so the BOLT stays connected with its last command.
                    log.warning(
                        "%s (robot %d): its client vanished; the link is held, its last command goes on",
                        bolt.name,
                        bolt.index,
                    )
                    del self._writers[bolt.index]
                    self.held.add(bolt.index)
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, OSError):
                pass


def run_world(cfg: WorldConfig, on_ready: Callable[[dict], None]) -> int:
    """Run the world until a ``shutdown`` request or SIGINT/SIGTERM; returns an exit status."""
    world = World(cfg)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, world.request_stop)
        try:
            await world.serve(on_ready)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    asyncio.run(main())
    return 0

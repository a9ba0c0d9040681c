"""``flock fuzz``: every message decoder and the fleet loader under hypothesis-generated input.

Targets: the data plane (:func:`shared.wire.decode_panorama`), the control plane
(:func:`shared.wire.decode_control`, every kind), the world's requests, replies and pose
messages (:mod:`sim.world.protocol`), the topic gate's subscription parser, and the fleet
loader (:func:`deploy.fleet.plan.parse_fleet`). Inputs: random bytes, random msgpack structures,
and valid messages (or the shipped 40-robot fleet file) with bytes flipped, cut, inserted or
values replaced. Every case must end in a valid value or the target's own rejection
(``ProtocolError``/``ConfigError``, counted); anything else is a crash and is reported.

No robot motion: every data-plane and control-plane case is also handed to a real worker
(:class:`pyrobot.worker.Worker`) whose robot link is spherov2's client connected to one
emulated BOLT in a world process, configured for a run but never granted an enable lease.
The BOLT's own record must show no moving drive command at the end (unless a fuzzed enable
lease was accepted, which is then reported).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import msgpack
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from administrator.auth import topic_robot
from deploy.fleet.plan import parse_fleet
from deploy.processes import flock_argv, spawn, stop
from pyrobot.bus import ControlClient
from pyrobot.link import LinkConfig, SpheroLink
from pyrobot.worker import Worker, WorkerConfig
from shared.errors import ConfigError, InputError, ProtocolError
from shared.loop_settings import LoopSettings
from shared.panorama import compute_panoramas
from shared.wire import (
    Bye,
    Config,
    ConfigAck,
    Enable,
    FrameAck,
    Heartbeat,
    Hello,
    HostStatus,
    PanoramaMsg,
    Stop,
    StopAck,
    Telemetry,
    decode_control,
    decode_panorama,
    encode_control,
    encode_panorama,
)
from sim.world import protocol as W
from sim.world.client import WorldClient

FLEET_40 = Path(__file__).resolve().parents[1] / "examples" / "fleet-40.toml"


def _examples():
    pans = compute_panoramas([[0, 0], [3, 0], [0, 4], [-5, 1]], [0.0, 1.0, 2.0, 3.0], anchor=(0.0, 0.0))
    data = [encode_panorama(PanoramaMsg(0, 7, s, 10 + s, 20 + s, 0.5, pans[s % 4])) for s in range(4)]
    control = [
        encode_control(m)
        for m in (
            Hello(0, 1234, "h", 99, 5),
            Config(7, LoopSettings(), 11),
            ConfigAck(0, 7, 99),
            FrameAck(0, 7, 12, 100, 110, 120, 130, 359, 18, 0, "ok"),
            Heartbeat(0, 7, 555, 1, "stale"),
            Telemetry(0, 7, {"received": 10}, "up"),
            Stop(7, "end"),
            StopAck(0, 7, True),
            Enable(8, 4, 1000, 400_000_000),
            Bye(0, "shutdown"),
            HostStatus("h1", 77, {"3": 0}, {"3": 1}),
        )
    ]
    return data, control


_msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**64), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=40),
    lambda inner: st.lists(inner, max_size=12) | st.dictionaries(st.text(max_size=8), inner, max_size=6),
    max_leaves=30,
)


def _packed(v) -> bytes:
    try:
        return msgpack.packb(v, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return b"\xc1"


@st.composite
def mutated(draw, bases: list[bytes]) -> bytes:
    b = bytearray(draw(st.sampled_from(bases)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.integers(0, 3))
        if not b:
            b.extend(draw(st.binary(min_size=1, max_size=4)))
            continue
        i = draw(st.integers(0, len(b) - 1))
        if op == 0:
            b[i] = draw(st.integers(0, 255))
        elif op == 1:
            del b[i : i + draw(st.integers(1, 8))]
        elif op == 2:
            b[i:i] = draw(st.binary(min_size=1, max_size=8))
        else:
            b[i] ^= 1 << draw(st.integers(0, 7))
    return bytes(b)


def _inputs(bases: list[bytes]):
    return st.one_of(
        st.binary(max_size=300),
        mutated(bases),
        _msgpack_values.map(_packed),
        _msgpack_values.map(lambda v: b"pano/0/" + _packed(v)),
    )


@st.composite
def fleet_texts(draw) -> str:
    lines = FLEET_40.read_text(encoding="utf-8").splitlines()
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.integers(0, 3))
        if op == 0:
            del lines[i]
        elif op == 1 and "=" in lines[i]:
            key = lines[i].split("=", 1)[0]
            value = draw(
                st.sampled_from(
                    [
                        "-1",
                        "0",
                        "8",
                        "1e309",
                        '"x"',
                        "true",
                        "[]",
                        "{}",
                        '"hci0"',
                        "99999",
                        '"tcp://h:0"',
                        "3.5",
                        '""',
                        "[[1,2,3]]",
                        '"SB-0000"',
                    ]
                )
            )
            lines[i] = f"{key}= {value}"
        elif op == 2:
            lines.insert(
                i,
                draw(
                    st.sampled_from(
                        [
                            "bogus = 1",
                            '[[robots]]\nname = "SB-2940"',
                            "[[hosts]]",
                            'name = "dup"',
                            "[limits]\nper_adapter = 1",
                        ]
                    )
                ),
            )
        else:
            lines[i] = lines[i][: draw(st.integers(0, len(lines[i])))]
    return "\n".join(lines)


class Counter:
    def __init__(self) -> None:
        self.cases = self.accepted = self.rejected = 0
        self.crashes: list[str] = []

    def run(self, fn, arg, rejections: tuple) -> object | None:
        self.cases += 1
        try:
            out = fn(arg)
        except rejections:
            self.rejected += 1
            return None
        except Exception as exc:  # the point of fuzzing: anything else is a crash
            if len(self.crashes) < 20:
                self.crashes.append(f"{type(exc).__name__}: {exc} on {arg!r:.120}")
            return None
        self.accepted += 1
        return out

    def as_dict(self) -> dict:
        return {
            "cases": self.cases,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "crashes": len(self.crashes),
            "crash_examples": self.crashes,
        }


def _hyp(n: int, seed: int):
    return settings(
        max_examples=n, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck)
    )


def fuzz(cases: int, seed: int = 0, worker_sink=None) -> dict:
    """Run about ``cases`` cases split over the targets; ``worker_sink(kind, bytes)`` receives
    every data/control case as well (the no-motion check)."""
    data, control = _examples()
    world_bases = [W.encode_request("state", 1, None), W.encode_request("fault", 2, {"robot": 0, "mode": "drop"})]
    targets = {
        "panorama": (lambda b: decode_panorama(b), data, (ProtocolError,), "data"),
        "control": (lambda b: decode_control(b), control, (ProtocolError,), "control"),
        "world_request": (W.decode_request, world_bases, (ProtocolError,), None),
        "world_reply": (W.decode_reply, world_bases, (ProtocolError,), None),
        "world_poses": (W.decode_poses, world_bases, (ProtocolError,), None),
        "subscription": (
            lambda b: (
                topic_robot(b)
                if topic_robot(b) is not None
                else (_ for _ in ()).throw(ProtocolError("not a robot topic"))
            ),
            [b"pano/3/", b"pano/12/"],
            (ProtocolError,),
            None,
        ),
    }
    weights = {
        "panorama": 0.25,
        "control": 0.25,
        "world_request": 0.08,
        "world_reply": 0.08,
        "world_poses": 0.08,
        "subscription": 0.08,
        "fleet": 0.18,
    }
    report: dict = {}
    t0 = time.monotonic()
    for name, (fn, bases, rej, sink_kind) in targets.items():
        c = Counter()
        n = max(10, int(cases * weights[name]))

        @_hyp(n, seed)
        @given(_inputs(bases))
        def case(b: bytes) -> None:
            c.run(fn, b, rej)  # noqa: B023 (called in this iteration only)
            if worker_sink is not None and sink_kind is not None:  # noqa: B023
                worker_sink(sink_kind, b)  # noqa: B023

        case()
        report[name] = c.as_dict()
    c = Counter()

    @_hyp(max(10, int(cases * weights["fleet"])), seed)
    @given(fleet_texts())
    def fleet_case(text: str) -> None:
        c.run(lambda t: parse_fleet(t, base="/nonexistent"), text, (ConfigError, InputError))

    fleet_case()
    report["fleet"] = c.as_dict()
    report["seconds"] = round(time.monotonic() - t0, 1)
    report["total_cases"] = sum(v["cases"] for v in report.values() if isinstance(v, dict))
    report["total_crashes"] = sum(v["crashes"] for v in report.values() if isinstance(v, dict))
    return report


class WorkerSink:
    """A real worker on a real emulated BOLT, fed every fuzz case (see the module docstring)."""

    def __init__(self, world_info: dict, lock_dir: str) -> None:
        os.environ["VISFLOCK_LOCK_DIR"] = lock_dir
        self.ctx = zmq.Context()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        self.router.bind("inproc://fuzz-control")
        link_cfg = LinkConfig(
            transport="tcp",
            name=world_info["names"][0],
            tcp_host=world_info["tcp_host"],
            tcp_port=world_info["tcp_port"],
            bt_adapter="fuzz",
        )
        self.link = SpheroLink(link_cfg)
        self.link.connect(timeout_s=30)
        self.worker = Worker(
            WorkerConfig(robot=0, control="inproc://fuzz-control", link=link_cfg, yaw_offset_deg=0.0), link=self.link
        )
        self.ctl = ControlClient(self.ctx, "inproc://fuzz-control", 0, self.worker.cfg.sockets)
        # Configured for epoch 7 (the fuzz bases' epoch), never enabled by us.
        self.worker._on_control(encode_control(Config(7, LoopSettings(), time.monotonic_ns())), self.ctl)
        self.enabled_by_fuzz = 0

    def __call__(self, kind: str, b: bytes) -> None:
        w = self.worker
        if kind == "data":
            w._on_panorama(b, self.ctl)
        else:
            before = w.gate._lease_until_ns
            w._on_control(b, self.ctl)
            if w.gate._lease_until_ns != before:
                self.enabled_by_fuzz += 1
        w._enforce(w.clock())
        while True:  # drain what the worker said (acks, stop acks) so nothing piles up
            try:
                self.router.recv_multipart(zmq.NOBLOCK)
            except Exception:
                break

    def close(self) -> None:
        self.link.close()
        self.ctl.close()
        self.router.close(0)
        self.ctx.term()


def main(args) -> int:
    with tempfile.TemporaryDirectory(prefix="visflock-fuzz-") as d:
        world = spawn(flock_argv("world", "--robots", "1", "--clock", "realtime"), ready=True)
        try:
            sink = WorkerSink(world.info, d)
            try:
                report = fuzz(args.cases, args.seed, sink)
                counts = sink.worker.counts
            finally:
                sink.close()
            with WorldClient(world.info["control"]) as wc:
                bolt = wc.state()["robots"][0]
                wc.shutdown()
        finally:
            stop(world, 5)
    moving = [e for e in bolt["events"] if e[0] == "go"]
    report["robot"] = {
        "drive_commands": bolt["counts"]["drives"],
        "moving_commands": len(moving),
        "enable_leases_from_fuzz": sink.enabled_by_fuzz,
        "worker_counts": counts,
    }
    ok = report["total_crashes"] == 0 and (not moving or sink.enabled_by_fuzz > 0)
    report["ok"] = ok
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"fuzz: {report['total_cases']} cases in {report['seconds']} s, {report['total_crashes']} crashes")
        for k, v in report.items():
            if isinstance(v, dict) and "cases" in v:
                print(
                    f"  {k:<14} {v['cases']:>7} cases  {v['accepted']:>6} valid  {v['rejected']:>7} rejected  "
                    f"{v['crashes']} crashes"
                )
        r = report["robot"]
        print(
            f"  robot: {r['moving_commands']} moving drive commands, {r['drive_commands']} drive commands in all "
            f"(stops), worker dropped {counts['invalid_dropped']} data / {counts['control_invalid']} control"
        )
    return 0 if ok else 1

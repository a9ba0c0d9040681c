"""The administrator's control plane attacked from a separate process that speaks raw pyzmq and
msgpack (no project code builds its messages): every kind a worker or host may send, with
random field values and routing ids, including a health report from ``host-x`` (which once
ended ``flock run``) and HELLOs claiming a robot with the pid of a process the administrator
did not start. Everything downstream of the ROUTER runs on what arrives: ``flock run``'s
event handling (:class:`deploy.run.admin.LiveAdmin`), the fleet administrator's event lines
(:func:`deploy.fleet.admin.emit_events`), the live view's health table. Nothing may raise, nothing
may be killed, and the real workers' state machine must still work afterwards.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import zmq

from administrator.hub import LoopHub, kill_if_local
from administrator.live import health_table
from deploy.fleet.admin import emit_events
from deploy.run.admin import LiveAdmin
from deploy.run.config import read_run_config
from deploy.run.log import RunLog, read_log
from shared.loop_settings import LoopSettings
from shared.wire import WIRE_VERSION, ConfigAck, Hello, SocketSettings, encode_control, routing_id

SOCK = SocketSettings(data_linger_ms=0, control_linger_ms=0)

# The attacker: raw pyzmq + msgpack, its own random values (seeded), kinds 0..15 (the
# worker's kinds and others), field counts right and wrong, routing ids its own choice.
ATTACKER = r"""
import sys, msgpack, zmq, numpy as np
endpoint, version, decoy, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
rng = np.random.default_rng(17)
ctx = zmq.Context()
ids = [b"host-x", b"host-cam", b"robot-0", b"robot-1", b"robot-3", b"", b"\x00\xff", b"host-" + b"y" * 60]
socks = {}
for rid in ids:
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 2000)
    s.setsockopt(zmq.SNDHWM, 100000)
    if rid:
        s.setsockopt(zmq.ROUTING_ID, rid)
    s.connect(endpoint)
    socks[rid] = s
def value():
    k = rng.integers(0, 9)
    return [lambda: int(rng.integers(0, 2**31)), lambda: int(rng.integers(-2**63, 2**63 - 1, dtype=np.int64)),
            lambda: 2**64 - 1, lambda: float(rng.normal()) * 1e12, lambda: "x" * int(rng.integers(0, 300)),
            lambda: {"0": int(rng.integers(0, 5)), "1": -1}, lambda: [1, 2], lambda: None,
            lambda: bytes(rng.integers(0, 256, 8, dtype=np.uint8))][k]()
# the message that once ended flock run, a HELLO claiming robot 0 with the decoy's pid, then noise
socks[b"host-x"].send(msgpack.packb([version, 12, "x", 1, {"0": 0}, {"0": 0}]))
socks[b"host-cam"].send(msgpack.packb([version, 12, "cam", 1, {"0": 0}, {"0": 1}]))
socks[b"robot-3"].send(msgpack.packb([version, 2, 3, decoy, "here", 99, 1]))
socks[b"robot-0"].send(msgpack.packb([version, 2, 0, decoy, sys.argv[5], 12345, 1]))
for i in range(count):
    rid = ids[int(rng.integers(0, len(ids)))]
    kind = int(rng.integers(0, 16))
    n = int(rng.integers(0, 9))
    fields = [value() for _ in range(n)]
    if rng.random() < 0.5 and n:  # plausible robot and host fields, so more get past decoding
        fields[0] = int(rng.integers(0, 4)) if kind != 12 else rid[5:].decode("latin-1")
    body = [version if rng.random() < 0.9 else int(rng.integers(0, 5)), kind, *fields]
    frames = [msgpack.packb(body, use_bin_type=bool(rng.integers(0, 2)))]
    if rng.random() < 0.05:
        frames.append(b"extra")
    if rng.random() < 0.02:
        frames = [bytes(rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8))]
    socks[rid].send_multipart(frames)
for s in socks.values():
    s.close()
ctx.term()
print("sent", flush=True)
"""


def test_any_message_from_an_outside_process_ends_nothing_and_kills_nothing(tmp_path, capsys) -> None:
    decoy = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        settings = LoopSettings(clock="realtime", frame_period_s=0.05)
        cfg = read_run_config(None, {"robots": 2, "clock": "realtime"})
        admin = LiveAdmin(cfg, tmp_path, "", "", emit=lambda d: None)
        with LoopHub(settings, sockets=SOCK, robots=[0, 1]) as hub:  # plain, any host: the widest door
            admin.hub = hub
            admin.log = RunLog(tmp_path / "log.bin")
            import socket

            attacker = subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    ATTACKER,
                    hub.endpoints["control"],
                    str(WIRE_VERSION),
                    str(decoy.pid),
                    "3000",
                    socket.gethostname(),
                ],
                stdout=subprocess.PIPE,
                text=True,
            )
            lost = []
            deadline = time.monotonic() + 60
            while attacker.poll() is None or hub.control.sock.poll(0):
                assert time.monotonic() < deadline, "the attacker did not finish within 60 s"
                events = hub.service(0.02)
                lost += [e for e in events if e.kind == "lost"]
                emit_events(hub)  # the fleet administrator's consumer ...
                hub.events.extend(events)
                admin._events()  # ... flock run's ...
                health_table(hub.control, [0, 1, 3], {})  # ... and the live view's
            assert attacker.stdout.read().strip() == "sent" and attacker.wait(5) == 0
            # what was decoded was judged; what was not was counted
            assert hub.control.invalid > 100
            assert "x" in hub.control.hosts  # a plain hub taking any host: the report was read
            lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
            assert any(d["event"] == "host-up" and d["host"] == "x" for d in lines)
            # the claimed pid is never signalled: not one this test started as a worker
            for e in lost:
                assert not kill_if_local(e, started=set())
            assert decoy.poll() is None
            # a real worker still joins afterwards
            real = zmq.Context.instance().socket(zmq.DEALER)
            real.setsockopt(zmq.LINGER, 0)
            real.setsockopt(zmq.ROUTING_ID, routing_id(1))
            real.connect(hub.endpoints["control"])
            try:
                real.send(encode_control(Hello(1, os.getpid(), "me", 424242, time.monotonic_ns())))
                deadline = time.monotonic() + 10
                while 1 not in hub.control.ready():
                    assert time.monotonic() < deadline
                    hub.service(0.05)
                    if real.poll(0):
                        real.recv()
                        real.send(encode_control(ConfigAck(1, hub.epoch, 424242)))
            finally:
                real.close(0)
            admin.log.close()
        kinds = {r.get("kind") for r in read_log(tmp_path / "log.bin") if r["k"] == "event"}
        assert "host-up" in kinds
    finally:
        decoy.kill()
        decoy.wait(5)

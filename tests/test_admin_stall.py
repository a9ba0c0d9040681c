"""``flock run`` as a real process tree: its administrator is frozen (SIGSTOP) for 2 s and then
resumed (SIGCONT). The robots stop during the freeze by their workers' own rules (timed by
``flock faults``' sigstop-admin); afterwards the administrator must not blame the workers for
its own silence: no worker is marked lost or killed, and every robot drives again within 3 s
of SIGCONT, without anyone's help (a worker that reconnected during the freeze included: see
``ControlServer._rebind``).

A second run is attacked from an outside process while it runs: a plaintext health report
from ``host-x`` (which once ended the administrator with an AttributeError) and a plaintext
HELLO claiming robot 0 with the pid of a process the run did not start. The run completes
(its planes are CURVE with this run's keys: the attacker gets no handshake) and the decoy
lives. The two runs overlap (the ``attacked_started`` fixture).
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.run.log import acks_of, read_log
from shared.wire import STATE_DRIVING, WIRE_VERSION

from runhelp import FlockRun, alive, write_config
from scenehelp import wait_scene

pytestmark = [pytest.mark.rig, pytest.mark.alone]

# realtime on a shared machine, and frozen on purpose: the frame rate is not what these
# tests judge (exit 0 must not depend on the machine's speed), the rest of the health is
RUN = dict(
    robots=3,
    clock="realtime",
    seed=5,
    record_every=0,
    video_every=0,
    progress_s=0.5,
    health={"min_rate_fraction": 0.0, "max_skipped_fraction": 1.0},
)


def pids(run: FlockRun, role: str) -> dict:
    return {p["robot"]: p["pid"] for p in run.processes() if p["role"] == role}


@pytest.fixture(scope="module")
def attacked_started(request, tmp_path_factory):
    """The attacked run (:func:`attacked_run`), started on a thread when the freeze test starts,
    if its own test is selected: both wait on realtime runs of their own, so they overlap. The
    future of its result (``None`` when not selected)."""
    if not any(
        item.name == "test_a_run_takes_no_orders_from_a_process_it_did_not_start" for item in request.session.items
    ):
        yield None
        return
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        yield pool.submit(attacked_run, tmp_path_factory.mktemp("attacked"))


def test_a_frozen_administrator_does_not_kill_its_fleet_and_the_robots_drive_again(tmp_path, attacked_started) -> None:
    out = tmp_path / "out"
    # 8 s of scene time: 1.5 s to 2 s before the freeze (the robots drive from about 1 s), 2 s
    # frozen, then 4 s for the robots to drive again (3 s allowed) and the run to end on its
    # own. Scene seconds, not frames: a loaded machine's administrator skips frames.
    run = FlockRun(out, write_config(tmp_path / "run.toml", duration_s=8.0, **RUN), tmp_path)
    try:
        t_freeze = wait_scene(run, 1.5, 240)
        admin = pids(run, "administrator")[None]
        workers = pids(run, "worker")
        os.kill(admin, signal.SIGSTOP)
        try:
            time.sleep(2.0)  # the fault itself: a 2 s freeze, not a wait for anything
        finally:
            os.kill(admin, signal.SIGCONT)
        t_cont = time.monotonic_ns()
        wait_scene(run, t_freeze + 2.0 + 1.5, 60)  # the world's clock went on through the freeze
        assert all(alive(pid) for pid in workers.values()), "a worker died after the administrator's freeze"
        code = run.wait(120)
    finally:
        run.kill()
    assert code == 0, "\n".join(run.lines[-20:])
    records = read_log(out / "log.bin")
    events = [(r["kind"], r["robot"]) for r in records if r["k"] == "event"]
    assert not [e for e in events if e[0] in ("lost", "killed")], events
    summary = json.loads((out / "summary.json").read_text())
    assert all(c == 0 for c in summary["exit_codes"].values()), summary["exit_codes"]
    acks = [a for r in records if r["k"] == "frame" for a in acks_of(r)]
    resumed = {}
    for a in acks:
        if a.queued_ns > t_cont and a.state == STATE_DRIVING and a.speed > 0 and a.robot not in resumed:
            resumed[a.robot] = (a.queued_ns - t_cont) / 1e9
    assert set(resumed) == {0, 1, 2}, resumed
    assert max(resumed.values()) < 3.0, resumed


ATTACK = r"""
import faulthandler, sys, msgpack, zmq
faulthandler.dump_traceback_later(20, exit=True)  # a hang shows where, within subprocess.run's 30 s
endpoint, version, decoy, host = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
ctx = zmq.Context()
for rid, body in ((b"host-x", [version, 12, "x", 1, {"0": 0}, {"0": 0}]),
                  (b"robot-0", [version, 2, 0, decoy, host, 777, 1])):
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 1000)
    # a DEALER with no connection to queue on blocks in send (a CURVE server refuses this
    # plain client's handshake and drops the connection): give up instead of waiting for ever
    s.setsockopt(zmq.SNDTIMEO, 1000)
    s.setsockopt(zmq.ROUTING_ID, rid)
    s.connect(endpoint)
    for _ in range(20):
        try:
            s.send(msgpack.packb(body))
        except zmq.Again:
            break
    s.close()
ctx.term()
"""


def attacked_run(tmp_path: Path) -> None:
    """The second run of the module's docstring, with its checks (on a thread: see
    :func:`attacked_started`)."""
    # An environment of its own for every process started on this thread: with env=None the
    # child (vfork) execs the shared environ, which the main thread's fixtures change meanwhile
    # (monkeypatch.setenv reallocates it), and exec failed with EFAULT.
    env = dict(os.environ)
    decoy = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"], env=env)
    out = tmp_path / "out"
    # 6 s: the orders arrive at frame 20, and the run ends on its own seconds after them
    run = FlockRun(out, write_config(tmp_path / "run.toml", duration_s=6.0, **RUN), tmp_path)
    try:
        run.wait_frame(20, 240)
        argv = next(p["argv"] for p in run.processes() if p["role"] == "worker")
        control = argv[argv.index("--control") + 1]
        attack = subprocess.run(
            [sys.executable, "-c", ATTACK, control, str(WIRE_VERSION), str(decoy.pid), socket.gethostname()],
            capture_output=True,
            text=True,
            timeout=30,
            env=env,
        )
        assert attack.returncode == 0, attack.stderr
        code = run.wait(120)
        assert decoy.poll() is None, "the run killed a process it did not start"
    finally:
        run.kill()
        decoy.kill()
        decoy.wait(5)
    assert code == 0, "\n".join(run.lines[-20:])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["all_stopped"]


def test_a_run_takes_no_orders_from_a_process_it_did_not_start(attacked_started) -> None:
    attacked_started.result()  # its checks are in attacked_run: a failed one raises here

"""``flock run`` attacked from outside: ``tests/adversary.py`` (a separate process that imports
only pyzmq, msgpack and the standard library) sends thousands of messages at every endpoint a
local process can find (the workers' command lines in ``/proc`` name the administrator's
control and data endpoints and the world's link port; ``live.json`` the live view): every
control message kind in valid, boundary, wrong-type, huge, negative, NaN, truncated and
extra-field forms, from routing ids such as ``host-x`` and ``robot-<id>``, HELLOs claiming the
pid of a process the run did not start, odd subscriptions, spherov2 TCP garbage, malformed
HTTP, and ZMTP garbage at every port the run's processes listen on (found in /proc). Then: no process of the run ended or was killed, the claimed pid lives, every target
still answers, the run reaches its end (exit 0, stop reason "done") with its robots still
acting on frames after the attack, and no robot moved on an unacceptable frame (every moving
acknowledgement in the run log is of a frame the administrator published, fresh on receipt).

CI sends 5 000 messages; the benchmark (``--runslow``) sends 10^5. The fleet's own loop (the
lab: ``flock loop admin`` under CURVE, host agents, the world) gets the same attack, as an
outsider and with a host's key.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.fleet.lab import Lab
from deploy.run.log import read_log
from shared.loop_settings import LoopSettings
from shared.wire import STATE_DRIVING

from runhelp import FlockRun, alive, write_config
from scenehelp import wait_scene

pytestmark = [pytest.mark.rig, pytest.mark.alone]

ADVERSARY = Path(__file__).resolve().parent / "adversary.py"


def _endpoints(run: FlockRun) -> dict:
    """What any local process can read: the workers' and the administrator's argv
    (``/proc/<pid>/cmdline``), live.json."""
    procs = run.processes()

    def argv(role: str) -> list[str]:
        pid = next(p for p in procs if p["role"] == role)["pid"]
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")

    w = argv("worker")
    ep = {
        "control": w[w.index("--control") + 1],
        "data": w[w.index("--data") + 1],
        "world_tcp": w[w.index("--link") + 1].removeprefix("tcp://"),
    }
    a = argv("administrator")
    if "--keys" in a:
        ep["keys"] = Path(a[a.index("--keys") + 1])
    if "--world-control" in a:
        ep["world_control"] = a[a.index("--world-control") + 1]
    live = run.out / "live.json"
    if live.exists():
        ep["http"] = json.loads(live.read_text(encoding="utf-8"))["url"].rstrip("/")
    return ep


def _listening(pids: list[int]) -> list[str]:
    """``127.0.0.1:port`` of every TCP port the processes ``pids`` listen on (from /proc, as
    any local process can read it)."""
    inodes: dict[str, int] = {}
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        local, state, inode = f[1], f[3], f[9]
        addr, port = local.split(":")
        if state == "0A" and addr in ("0100007F", "00000000"):  # LISTEN on loopback or any
            inodes[inode] = int(port, 16)
    ports = set()
    for pid in pids:
        try:
            fds = list(Path(f"/proc/{pid}/fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:[") and target[8:-1] in inodes:
                ports.add(inodes[target[8:-1]])
    return [f"127.0.0.1:{p}" for p in sorted(ports)]


def _attack(tmp_path: Path, count: int, duration_s: float, rate: float) -> dict:
    """Two attacks on one run: an outsider without keys (``count`` messages), then a process
    holding robot 0's key (``count // 2``), when the run has per-run keys."""
    robots = 3
    locks = tmp_path / "locks"
    locks.mkdir()
    run = FlockRun(
        tmp_path / "out",
        write_config(
            tmp_path / "run.toml",
            robots=robots,
            duration_s=duration_s,
            clock="realtime",
            seed=1,
            record_every=0,
            video_every=0,
            progress_s=0.5,
            # a realtime run on a shared machine: its frame rate is
            # not what this test judges (exit 0 must not depend on it)
            health={"min_rate_fraction": 0.0, "max_skipped_fraction": 1.0},
        ),
        locks,
    )
    bystander = subprocess.Popen(["sleep", "600"])
    reports = {}
    try:
        wait_scene(run, 1.0, 600)  # seconds, not frames: a loaded machine's administrator skips frames
        before = {(p["role"], p["robot"]): p["pid"] for p in run.processes()}
        ep = _endpoints(run)
        base = [
            sys.executable,
            str(ADVERSARY),
            "--control",
            ep["control"],
            "--data",
            ep["data"],
            "--world-tcp",
            ep["world_tcp"],
            "--robots",
            str(robots),
            "--host",
            "x",
            "--host",
            "vm",
            "--claim-pid",
            str(bystander.pid),
            "--claim-pid",
            str(before[("worker", 0)]),
            "--seconds",
            str(duration_s * 0.4),
            "--rate",
            str(rate),
        ]
        if "http" in ep:
            base += ["--http", ep["http"]]
        if "world_control" in ep:
            base += ["--world-control", ep["world_control"]]
        raw = _listening([p["pid"] for p in run.processes()])
        assert len(raw) >= 5, raw  # world control, poses, link; camera; control, data; live view
        for a in raw:
            base += ["--raw", a]
        phases = [("outsider", count, [])]
        if "keys" in ep:
            phases.append(
                (
                    "robot-0 key",
                    count // 2,
                    [
                        "--server-key",
                        str(ep["keys"] / "admin.key"),
                        "--client-secret",
                        str(ep["keys"] / "robot-0.key_secret"),
                    ],
                )
            )
        for i, (name, n, extra) in enumerate(phases):
            adv = subprocess.run(
                base + ["--count", str(n), "--seed", str(i), *extra],
                capture_output=True,
                text=True,
                timeout=duration_s + 60,
            )
            assert adv.returncode == 0, adv.stderr[-3000:]
            reports[name] = (n, json.loads(adv.stdout))
        attack_end_ns = time.monotonic_ns()
        still = {k: alive(pid) for k, pid in before.items()}
        bystander_alive = bystander.poll() is None
        code = run.wait(duration_s + 120)
    finally:
        bystander.kill()
        bystander.wait(5)
        run.kill()
    summary = json.loads((run.out / "summary.json").read_text(encoding="utf-8"))
    # the adversary's own account, beside the run it attacked (read it for the benchmark's figures)
    (tmp_path / "adversary.json").write_text(json.dumps(reports, indent=1), encoding="utf-8")
    return {
        "reports": reports,
        "before": before,
        "still": still,
        "bystander": bystander_alive,
        "code": code,
        "summary": summary,
        "lines": run.lines,
        "attack_end_ns": attack_end_ns,
        "out": run.out,
    }


def _check(r: dict) -> None:
    s = r["summary"]
    assert s["stop_reason"] == "done" and r["code"] == 0, (r["code"], s["stop_reason"], r["lines"][-15:])
    for name, (n, rep) in r["reports"].items():
        # all its messages, or (paced at --rate, within --seconds, while the run lasts) most of
        # them on a machine too loaded to keep the pace: the attack ran its course, not cut short
        assert rep["steps"] == n or (rep["finished"] == "time" and rep["steps"] >= 0.8 * n), (name, rep)
        assert all(rep["probe"].values()), (name, rep["probe"])  # every target still accepts connections
        if name != "outsider":  # with a key of the run, the messages reach the handlers
            assert rep["targets"]["control"]["sent"] > n // 4, (name, rep)
    assert r["bystander"], "a HELLO claiming its pid got a process killed that the run did not start"
    assert all(r["still"].values()), r["still"]  # no process of the run ended
    assert not [e for e in s["events"] if e["kind"] in ("lost", "exited", "hung") or e.get("killed")], s["events"]
    assert s["exit_codes"] == {k: 0 for k in s["exit_codes"]}, s["exit_codes"]
    # acting after the attack, and never on an unacceptable frame
    budget_ns = int(LoopSettings().stale_budget_s * 1e9)
    published: dict[int, set[int]] = {}
    moving_after = 0
    bad = []
    for rec in read_log(r["out"] / "log.bin"):
        if rec["k"] != "frame":
            continue
        for robot in rec.get("published") or []:
            published.setdefault(robot, set()).add(rec["seq"])
        for robot, seq, capture_ns, recv_ns, _q, _d, _h, speed, state, _reason in rec.get("acks") or []:
            if speed > 0 and state == STATE_DRIVING:
                if seq not in published.get(robot, ()) or recv_ns - capture_ns > budget_ns:
                    bad.append((robot, seq, recv_ns - capture_ns))
                if rec["t"]["publish"] > r["attack_end_ns"] + 1_000_000_000:
                    moving_after += 1
    assert not bad, bad[:10]
    assert moving_after > 0, "no robot drove after the attack"


def test_an_outside_process_cannot_end_wedge_or_steer_a_run(tmp_path) -> None:
    # 7 500 messages at 2 500 a second: 3 s of attack in a 4 s window of a 10 s run (from scene
    # time 1 s; on a loaded machine the two attacks and their start-ups took 6 s, so an 8 s run
    # left no second after them to show the robots still act on frames)
    r = _attack(tmp_path, count=5000, duration_s=10.0, rate=2500.0)
    _check(r)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # a 150 s run after its start, then the checks
def test_a_hundred_thousand_messages_from_outside(tmp_path) -> None:
    r = _attack(tmp_path, count=100_000, duration_s=150.0, rate=2500.0)
    _check(r)


def test_the_fleet_administrator_and_agents_survive_an_outside_process(tmp_path) -> None:
    """The fleet's loop (``flock loop admin``, CURVE, host agents, the world) on loopback: an
    outsider, then a process holding host h1's key, each with the routing ids and host names of
    the fleet. No process ends, no worker is lost or restarted, nothing acts on a stale frame,
    and every robot still drives afterwards."""
    with Lab(tmp_path / "lab", hosts=2, robots_per_host=2, netns=False) as lab:
        lab.wait_driving(timeout_s=90)
        ready = lab.events_of("admin", "ready")[-1]
        t0 = time.monotonic_ns()
        bystander = subprocess.Popen(["sleep", "600"])
        try:
            base = [
                sys.executable,
                str(ADVERSARY),
                "--control",
                ready["control"],
                "--data",
                ready["data"],
                "--world-control",
                lab.world_control,
                "--world-tcp",
                f"127.0.0.1:{lab.ports['relay']}",
                "--robots",
                str(lab.n),
                "--epoch",
                str(ready["epoch"]),
                "--claim-pid",
                str(bystander.pid),
                "--count",
                "3000",
                "--seconds",
                "30",
                "--rate",
                "2500",
            ]
            for h in lab.host_names:
                base += ["--host", h]
            keys = lab.workdir / "keys"
            for i, extra in enumerate(
                ([], ["--server-key", str(keys / "admin.key"), "--client-secret", str(keys / "host-h1.key_secret")])
            ):
                p = subprocess.Popen(base + ["--seed", str(i), *extra], stdout=subprocess.PIPE, text=True)
                lab.wait(lambda: p.poll() is not None, 60, "the adversary")  # noqa: B023   # the lab's events keep flowing
                assert p.returncode == 0
                rep = json.loads(p.stdout.read())
                assert rep["steps"] == 3000 and all(rep["probe"].values()), rep
            lab.wait_driving(timeout_s=30)
            assert bystander.poll() is None, "a HELLO claiming its pid got a process killed"
        finally:
            bystander.kill()
            bystander.wait(5)
        assert all(not p.exits for p in lab.procs.values()), {n: p.exits for n, p in lab.procs.items()}
        assert not lab.events_of("agent-*", "started", t0), lab.events_of("agent-*", "started", t0)
        assert not lab.events_of("admin", "lost", t0), lab.events_of("admin", "lost", t0)
        t_end = time.monotonic_ns()
        lab.wait(lambda: lab.events_of("admin", "stats", t_end), 5, "a stats line after the attack")
        stats = lab.events_of("admin", "stats")[-1]
        assert stats["stale_acted"] == 0, stats
        assert set(stats["hosts"]) == set(lab.host_names), stats["hosts"]  # no host "x" made up

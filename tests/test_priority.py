"""SCHED_FIFO for the loop's processes (shared.priority) and its configuration."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from shared.errors import ConfigError, HardwareError
from shared.priority import check_fifo

from clihelp import flock

pytestmark = pytest.mark.rig

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling API")


def fifo_permitted() -> bool:
    try:
        check_fifo(1, "probe")
        return True
    except HardwareError:
        return False


def test_priority_out_of_range_names_the_key():
    for bad in (0, 100, -3):
        with pytest.raises(ConfigError, match=r"run\.loop_fifo_priority = "):
            check_fifo(bad, "run.loop_fifo_priority")


@linux_only
def test_not_permitted_is_a_hardware_error_naming_the_key_and_the_fix(monkeypatch):
    def refuse(pid, policy, param):
        if policy == os.SCHED_FIFO:
            raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(HardwareError, match=r"run\.loop_fifo_priority = 7: .*ulimit -r 7.*= 0"):
        check_fifo(7, "run.loop_fifo_priority")


@linux_only
def test_check_leaves_the_callers_policy_alone():
    before = os.sched_getscheduler(0)
    try:
        check_fifo(5, "probe")
    except HardwareError:
        pass
    assert os.sched_getscheduler(0) == before


def test_settings_range_checked():
    from deploy.run.config import RunSettings
    from pyrobot.worker import WorkerConfig

    with pytest.raises(ConfigError, match="run.loop_fifo_priority"):
        RunSettings(loop_fifo_priority=100)
    with pytest.raises(ConfigError, match="worker.fifo_priority"):
        WorkerConfig(fifo_priority=-1)


def test_the_run_gives_its_priority_to_every_worker():
    import dataclasses

    from deploy.run.config import RunConfig, RunSettings, resolve
    from deploy.run.supervisor import Supervisor

    cfg = resolve(RunConfig(run=RunSettings(robots=2, loop_fifo_priority=12)))
    sup = Supervisor(cfg, "/nonexistent-run-folder", lambda _t: None)
    assert [sup._worker_config(r).fifo_priority for r in range(2)] == [12, 12]
    plain = resolve(dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, loop_fifo_priority=0)))
    assert Supervisor(plain, "/nonexistent-run-folder", lambda _t: None)._worker_config(0).fifo_priority == 0


def fifo_child(code: str) -> dict:
    """Run ``code`` in a child Python (so this process's scheduling stays as it was) and
    return the JSON it prints; skips where FIFO is not permitted."""
    if not fifo_permitted():
        pytest.skip("SCHED_FIFO not permitted for this user (root, CAP_SYS_NICE or ulimit -r)")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=root,
        env={**os.environ, "PYTHONPATH": root},
    )
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


CHILD = textwrap.dedent("""
    import json, os, threading
    from shared.priority import background_thread, enter_fifo

    ready, done = threading.Event(), threading.Event()
    def bulk():
        background_thread()
        ready.set(); done.wait(10)
    def plain():
        ready2.set(); done.wait(10)
    ready2 = threading.Event()
    threads = [threading.Thread(target=bulk), threading.Thread(target=plain)]
    for t in threads: t.start()
    ready.wait(10); ready2.wait(10)
    moved = enter_fifo(3)
    later = {}
    def child():
        later["policy"] = os.sched_getscheduler(0)
    t = threading.Thread(target=child); t.start(); t.join()
    out = {"moved": moved, "main": os.sched_getscheduler(0), "later": later["policy"],
           "bulk": os.sched_getscheduler(threads[0].native_id), "plain": os.sched_getscheduler(threads[1].native_id),
           "FIFO": os.SCHED_FIFO, "OTHER": os.SCHED_OTHER}
    done.set()
    for t in threads: t.join()
    print(json.dumps(out))
""")


@linux_only
def test_enter_fifo_moves_every_thread_but_the_background_ones():
    out = fifo_child(CHILD)
    fifo, other = out["FIFO"], out["OTHER"]
    assert (out["main"], out["plain"], out["later"], out["bulk"]) == (fifo, fifo, fifo, other)
    assert out["moved"] >= 2


def test_flock_run_takes_the_priority_from_its_flag(tmp_path):
    res = flock("run", "--loop-fifo", "200", "--out", str(tmp_path / "r"))
    assert res.returncode != 0 and "run.loop_fifo_priority = 200" in res.stderr
    assert not (tmp_path / "r").exists()  # refused before anything started
    from deploy.run.config import read_run_config

    assert read_run_config(None, {"loop_fifo_priority": 7, "robots": None}).run.loop_fifo_priority == 7


URGENCY_CHILD = textwrap.dedent("""
    import json, os, threading
    from shared.priority import FrameUrgency, enter_fifo
    enter_fifo(5)
    other = {}
    go, done = threading.Event(), threading.Event()
    def sibling():
        go.wait(10); other["p"] = os.sched_getparam(0).sched_priority; done.set()
    t = threading.Thread(target=sibling); t.start()
    u = FrameUrgency(5)
    seen = []
    u.yielding(); seen.append(os.sched_getparam(0).sched_priority)
    go.set(); done.wait(10)
    u.urgent(); seen.append(os.sched_getparam(0).sched_priority)
    u.yielding(); u.yielding(); seen.append(os.sched_getparam(0).sched_priority)
    floor = FrameUrgency(1)
    floor.yielding(); floor_seen = os.sched_getparam(0).sched_priority
    t.join()
    print(json.dumps({"seen": seen, "sibling": other["p"], "policy": os.sched_getscheduler(0) == os.SCHED_FIFO,
                      "floor": [floor.high, floor.low, floor_seen]}))
""")


@linux_only
def test_frame_urgency_moves_only_the_calling_thread_one_level_down_and_back():
    out = fifo_child(URGENCY_CHILD)
    assert out["seen"] == [4, 5, 4] and out["policy"]
    assert out["sibling"] == 5  # the other threads (ZeroMQ's I/O thread, in a run) stay where they were
    assert out["floor"][:2] == [1, 1]  # priority 1 has no level below it


def test_frame_urgency_range():
    from shared.priority import FrameUrgency

    for bad in (0, 100):
        with pytest.raises(ConfigError, match="SCHED_FIFO priority"):
            FrameUrgency(bad)


def thread_priorities(pid: int) -> dict[int, tuple[str, int, int]]:
    """``tid -> (comm, policy, priority)`` for every thread of ``pid``."""
    out: dict[int, tuple[str, int, int]] = {}
    for name in os.listdir(f"/proc/{pid}/task"):
        tid = int(name)
        try:
            with open(f"/proc/{pid}/task/{tid}/comm", encoding="utf-8") as fh:
                comm = fh.read().strip()
            out[tid] = (comm, os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
        except (FileNotFoundError, ProcessLookupError):
            continue
    return out


@linux_only
def test_a_fifo_run_puts_the_workers_at_its_priority_and_the_administrator_one_below_between_frames(tmp_path):
    """``[run] loop_fifo_priority = 5``, end to end: every worker thread at 5 (once connected)
    but the loop's, at 4 or 5; the administrator's I/O thread at 5, its loop thread at 4 while
    it waits for frames and answers (5 only from capture to publishing); the world under
    SCHED_IDLE (``world_idle``, once the workers are ready); the run completes and every
    robot stops."""
    if not fifo_permitted():
        pytest.skip("SCHED_FIFO not permitted for this user (root, CAP_SYS_NICE or ulimit -r)")
    from runhelp import FlockRun, write_config

    out = tmp_path / "out"
    # 2 s: the checks need frame 40 (1 s) and take a fraction of a second after it; the rest
    # shows the run completes under the policies
    run = FlockRun(
        out,
        write_config(
            tmp_path / "run.toml",
            robots=2,
            duration_s=2.0,
            clock="lockstep",
            record_every=0,
            video_every=0,
            progress_s=0.3,
            loop_fifo_priority=5,
            world_idle=True,
        ),
        tmp_path,
    )
    fifo = os.SCHED_FIFO
    try:
        run.wait_frame(40, 180)
        procs = {(p["role"], p["robot"]): p["pid"] for p in run.processes()}
        for robot in (0, 1):
            pid = procs[("worker", robot)]
            threads = thread_priorities(pid)
            # the loop thread (tid = pid) waits at 5 and drops to 4 once a frame's command is in
            assert threads.pop(pid)[1:] in {(fifo, 4), (fifo, 5)}
            assert threads and all(t[1:] == (fifo, 5) for t in threads.values()), threads
        # the world (the emulated BOLTs) went under SCHED_IDLE once the workers were ready
        world = thread_priorities(procs[("world", None)])
        assert world and all(t[1] == os.SCHED_IDLE for t in world.values()), world
        admin = procs[("administrator", None)]
        assert [t[1:] for t in thread_priorities(admin).values() if t[0] == "ZMQbg/IO/0"] == [(fifo, 5)]
        main_levels = set()
        for _ in range(200):
            main_levels.add((os.sched_getscheduler(admin), os.sched_getparam(admin).sched_priority))
            if (fifo, 4) in main_levels:
                break
        assert (fifo, 4) in main_levels and main_levels <= {(fifo, 4), (fifo, 5)}, main_levels
        assert run.wait(120) == 0, run.lines[-10:]
    finally:
        run.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["all_stopped"]


@linux_only
def test_fifo_on_a_single_cpu_is_refused_naming_the_key(monkeypatch):
    """One CPU under FIFO livelocked a worker (measured): refused before anything starts."""
    from shared.priority import enter_fifo

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    with pytest.raises(HardwareError, match=r"run\.loop_fifo_priority = 4: .*at least 2 CPUs.*= 0"):
        check_fifo(4, "run.loop_fifo_priority")
    with pytest.raises(HardwareError, match="at least 2 CPUs"):
        enter_fifo(4)

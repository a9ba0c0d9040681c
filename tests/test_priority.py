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
    from deploy.runconfig import RunSettings
    from pyrobot.worker import WorkerConfig

    with pytest.raises(ConfigError, match="run.loop_fifo_priority"):
        RunSettings(loop_fifo_priority=100)
    with pytest.raises(ConfigError, match="worker.fifo_priority"):
        WorkerConfig(fifo_priority=-1)


def test_the_run_gives_its_priority_to_every_worker():
    import dataclasses

    from deploy.run import Supervisor
    from deploy.runconfig import RunConfig, RunSettings, resolve

    cfg = resolve(RunConfig(run=RunSettings(robots=2, loop_fifo_priority=12)))
    sup = Supervisor(cfg, "/nonexistent-run-folder", lambda _t: None)
    assert [sup._worker_config(r).fifo_priority for r in range(2)] == [12, 12]
    plain = resolve(dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, loop_fifo_priority=0)))
    assert Supervisor(plain, "/nonexistent-run-folder", lambda _t: None)._worker_config(0).fifo_priority == 0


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
    if not fifo_permitted():
        pytest.skip("SCHED_FIFO not permitted for this user (root, CAP_SYS_NICE or ulimit -r)")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    # in a child: the test process's own scheduling stays as it was
    res = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60, cwd=root,
                         env={**os.environ, "PYTHONPATH": root})
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    fifo, other = out["FIFO"], out["OTHER"]
    assert (out["main"], out["plain"], out["later"], out["bulk"]) == (fifo, fifo, fifo, other)
    assert out["moved"] >= 2


def test_flock_run_takes_the_priority_from_its_flag(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--loop-fifo", "200", "--out", str(tmp_path / "r")],
                         capture_output=True, text=True, timeout=120, cwd=root)
    assert res.returncode != 0 and "run.loop_fifo_priority = 200" in res.stderr
    assert not (tmp_path / "r").exists()  # refused before anything started
    from deploy.runconfig import read_run_config

    assert read_run_config(None, {"loop_fifo_priority": 7, "robots": None}).run.loop_fifo_priority == 7

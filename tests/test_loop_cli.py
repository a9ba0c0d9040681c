"""``flock worker`` and ``flock world`` on the command line: errors name the key, and a worker
asked to stop while it is still connecting exits at once."""

from __future__ import annotations

import os
import signal
import subprocess
import time

from deploy.processes import ROOT, flock_argv

from clihelp import flock
from loophelp import wait_for


def test_worker_config_errors_name_the_key(tmp_path) -> None:
    bad = tmp_path / "w.toml"
    bad.write_text("[worker]\nrobot = 1\n[worker.link]\nack_timeout_s = -1.0\n")
    r = flock("worker", "--config", str(bad))
    assert r.returncode == 2 and "link.ack_timeout_s" in r.stderr
    bad.write_text("[worker]\nrobto = 1\n")
    r = flock("worker", "--config", str(bad))
    assert r.returncode == 2 and "robto" in r.stderr
    r = flock("worker", "--link", "udp://x")
    assert r.returncode == 2 and "--link" in r.stderr


def test_world_rejects_bad_settings() -> None:
    r = flock("world", "--robots", "0")
    assert r.returncode == 2 and "robots" in r.stderr
    r = flock("world", "--frame-period", "0.0123")
    assert r.returncode == 2 and "physics_dt_s" in r.stderr


def test_sigterm_while_connecting_exits_promptly(tmp_path) -> None:
    # Nothing listens on port 1: the link keeps retrying with backoff until told to stop.
    env = {**os.environ, "VISFLOCK_LOCK_DIR": str(tmp_path)}
    p = subprocess.Popen(
        flock_argv("worker", "--robot", "0", "--link", "tcp://127.0.0.1:1", "--bt-adapter", "cli-test"),
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        # The adapter lock file appears when the link starts connecting.
        wait_for(
            lambda: (tmp_path / "visflock-bt-cli-test.lock").exists() or p.poll() is not None,
            20,
            "the worker to start connecting",
        )
        assert p.poll() is None
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        assert p.wait(5) == 0
        assert time.monotonic() - t0 < 2.0
    finally:
        if p.poll() is None:
            p.kill()
        p.stderr.close()

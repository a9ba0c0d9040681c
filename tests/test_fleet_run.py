"""``flock run --fleet``: a run on a fleet writes the emulated run's folder.

On this machine: the emulated world (its BOLTs behind spherov2's TCP protocol) is the fleet's
robots, one host agent on loopback (the local runner) starts a worker per robot that reaches
its BOLT through spherov2 and the adapter's relay, and the fleet's camera is the world drawn
by the simulated camera (``--source world``). The run folder holds the files ``flock run``
writes on the emulated rig, ``flock replay`` runs on its recorded frames, and a SIGKILLed
administrator leaves a log that reads to its last complete record (the administrator alone;
with ``--runslow`` also mid-run under ``flock run --fleet``, whose supervisor then completes
the folder).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomli_w

from deploy.fleet.plan import load_fleet
from deploy.fleet.run import run_fleet_copy
from deploy.processes import free_port
from deploy.run.config import read_run_config
from deploy.run.log import LogReader
from deploy.run.report import load_run, write_outputs
from shared.wire import STATE_DRIVING

from clihelp import flock
from loophelp import wait_for, world_process

pytestmark = pytest.mark.rig

ROOT = Path(__file__).resolve().parents[1]

# what `flock run` writes on the emulated rig with the live view, the recorder and the video
# on (flock run --robots 2 --duration 0.5 with this RUN_TOML, listed)
EMULATED_FOLDER = {
    "README.md",
    "camera",
    "config.toml",
    "live.json",
    "log.bin",
    "metrics.png",
    "processes.json",
    "run.log",
    "summary.json",
    "timeseries.csv",
    "timeseries.parquet",
    "trajectories.parquet",
    "trajectories.png",
    "video.avi",
    "workers",
}

# the software camera draws about 20 frames a second here: a 0.1 s frame period keeps up
LOOP = {"frame_period_s": 0.1, "heartbeat_ivl_s": 0.1, "liveness": 8, "calibration_min_s": 1.0, "telemetry_ivl_s": 0.2}
RUN_TOML = "[run]\nrecord_every = 4\nvideo_every = 1\nprogress_s = 0.5\nready_timeout_s = 60\n"


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """The world (2 BOLTs, realtime, 0.1 s frames), a fleet of them on one local host whose
    adapter is the world's relay, its keys."""
    tmp = tmp_path_factory.mktemp("fleetrun")
    wctl, wposes = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    with world_process(2, "realtime", "--frame-period", "0.1", "--control", wctl, "--poses", wposes) as (
        _,
        info,
        world,
    ):
        doc = {
            "name": "lab",
            "administrator": {
                "host": "a",
                "address": "127.0.0.1",
                "control_port": free_port(),
                "data_port": free_port(),
            },
            # a worker starved of the shared 2 cores for 250 ms is not hung (the watchdog's own
            # tests are the fault scenarios'): killed, its link held by the world, it would be lost
            "agent": {"health_ivl_s": 0.2, "watchdog_s": 3.0},
            "loop": LOOP,
            "hosts": [
                {
                    "name": "a",
                    "address": "127.0.0.1",
                    "runner": "local",
                    "state_dir": str(tmp / "st-a"),
                    "adapters": [{"name": "emu0", "relay": f"tcp://{info['tcp_host']}:{info['tcp_port']}"}],
                    "python": f"env PYTHONPATH={ROOT} {sys.executable}",
                }
            ],
        }
        fleet = tmp / "fleet.toml"
        fleet.write_text(
            tomli_w.dumps(doc) + "".join(f'\n[[robots]]\nname = "{n}"\n' for n in info["names"]), encoding="utf-8"
        )
        assert flock("deploy", "keys", str(fleet)).returncode == 0
        yield {"tmp": tmp, "fleet": fleet, "wctl": wctl, "wposes": wposes, "world": world}


def run_argv(lab, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "deploy.cli",
        "run",
        "--world-poses",
        lab["wposes"],
        "--world-control",
        lab["wctl"],
        "--out",
        str(out),
        *extra,
    ]


def test_a_fleet_run_writes_the_emulated_runs_folder_and_replays(lab) -> None:
    """``[run] fleet`` and ``source`` in the run's TOML (as ``--fleet``/``--source`` would):
    the folder has every file of an emulated run (and the fleet's copy), the summary says
    what exists only on one rig, the workers drove from vision's panoramas, every robot
    stopped, and ``flock replay`` agrees with the live poses."""
    tmp = lab["tmp"]
    config = tmp / "run.toml"
    config.write_text(RUN_TOML + f'duration_s = 2\nfleet = "{lab["fleet"].name}"\nsource = "world"\n')
    out = tmp / "run"
    # as a child, like deploy up: the host agents it starts must not be this process's children
    r = subprocess.run(
        run_argv(lab, out, "--config", str(config)), cwd=ROOT, capture_output=True, text=True, timeout=180
    )
    assert r.returncode in (0, 3), r.stdout[-2000:] + r.stderr[-2000:]
    names = {p.name for p in out.iterdir()}
    assert names == EMULATED_FOLDER | {"fleet.toml"}, names ^ (EMULATED_FOLDER | {"fleet.toml"})
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["all_stopped"], summary["end_reason"]
    assert summary["rig"]["kind"] == "fleet" and summary["rig"]["source"] == "world"
    assert summary["rig"]["true_poses"] and summary["rig"]["only_on_the_emulated_rig"] == []
    assert summary["health"]["robots_lost"] == [] and summary["outputs"]["recorder"]["done"] >= 3
    disk = summary["disk"]  # what the recording costs, and what it dropped rather than wait
    assert disk["camera_bytes"] > 0 and disk["camera_mb_per_minute"] > 0 and disk["recorder_frames"] >= 3
    assert disk["recorder_dropped"] + disk["recorder_frames"] == len(range(0, summary["frames"], 4))
    assert [h["host"] for h in summary["hosts"]] == ["a"]
    # every worker's own records are in run.log, named by robot and host, as on the emulated rig
    text = (out / "run.log").read_text()
    assert " administrator INFO deploy.fleet.admin: every worker ready: 2 robots" in text  # and the administrator's
    workers = {line.split(" ")[1] for line in text.splitlines() if " pyrobot.worker: " in line}
    assert workers == {"worker-00@a", "worker-01@a"}, workers
    assert (
        summary["worker_logs"]["errors"] == {} and summary["worker_logs"]["workers"]["worker-01@a"]["copied_lines"] > 0
    )
    roles = [(p["role"], p["host"], p["robot"]) for p in json.loads((out / "processes.json").read_text())]
    assert ("host-agent", "a", None) in roles and {x for x in roles if x[0] == "worker"} == {
        ("worker", "a", 0),
        ("worker", "a", 1),
    }
    run = load_run(out)
    assert run.n == 2 and len(run.frames) >= 15 and run.tail_bytes == 0
    driving = {a.robot for a in run.acks.values() if a.state == STATE_DRIVING and a.queued_ns}
    assert driving == {0, 1}  # each worker drove from the panoramas vision made
    assert summary["vision_accuracy"]["position_error_mm"]["p50"] < 5.0
    assert all(x["speed"] == 0 for x in summary["world_after_workers"])
    # the folder's config reads back to the fleet run that ran
    back = flock("replay", str(out), "--json")
    assert back.returncode == 0, back.stderr
    report = json.loads(back.stdout)
    assert report["frames"] >= 3 and report["robot_frames_both"] >= 4 and report["agreement"] > 0.9, report


def test_a_killed_fleet_administrator_leaves_a_log_read_to_its_last_frame(lab) -> None:
    """The fleet's administrator alone (``flock loop admin FLEET --source world --out DIR`` on
    a folder prepared as ``flock run --fleet`` prepares it), SIGKILLed while it logs frames:
    the log reads to its last complete record, a frame, and the folder is completed from it."""
    tmp = lab["tmp"]
    out = tmp / "admin-only"
    out.mkdir()
    cfg = read_run_config(None, {"fleet": str(lab["fleet"]), "source": "world", "record_every": 4})
    run_fleet_copy(load_fleet(lab["fleet"]), out / "fleet.toml", cfg)
    ran = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, fleet="fleet.toml"))
    (out / "config.toml").write_text(ran.to_toml(), encoding="utf-8")
    argv = ["loop", "admin", str(out / "fleet.toml"), "--source", "world", "--world-poses", lab["wposes"]]
    admin = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *argv, "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        # no workers: it logs every frame while it waits for them to be ready
        wait_for(lambda: frames_logged(out) >= 10, 60, "ten frames logged", poll_s=0.05)
        admin.send_signal(signal.SIGKILL)
        assert admin.wait(10) == -signal.SIGKILL
    finally:
        if admin.poll() is None:
            admin.kill()
            admin.wait(10)
    reader = LogReader(out / "log.bin")
    records = list(reader)
    frames = [x for x in records if x["k"] == "frame"]
    assert records[0]["k"] == "start" and records[-1]["k"] == "frame" and len(frames) >= 10
    assert [x["frame"] for x in frames] == list(range(len(frames)))
    assert reader.tail_bytes < 64 * 1024  # at most the record being written when it died
    summary = write_outputs(out, cfg, {})
    assert not summary["complete"] and summary["frames"] == len(frames) and summary["log"]["records"] == len(records)
    assert (out / "trajectories.parquet").exists() and (out / "camera" / "frames.csv").exists()


def frames_logged(folder: Path) -> int:
    try:
        return sum(1 for x in LogReader(folder / "log.bin") if x.get("k") == "frame")
    except Exception:  # not there yet
        return 0


@pytest.mark.slow
def test_a_killed_administrator_mid_run_and_the_supervisor_completes_the_folder(lab) -> None:
    """``flock run --fleet --source world``: SIGKILL its administrator mid-run; the log reads
    to its last complete record (a frame: nothing after it, no end record), the supervisor
    stops the robots (``deploy down``) and completes the folder from the log."""
    tmp = lab["tmp"]
    config = tmp / "kill.toml"
    config.write_text(RUN_TOML + "duration_s = 60\n")
    out = tmp / "killed"
    proc = subprocess.Popen(
        run_argv(lab, out, "--fleet", str(lab["fleet"]), "--source", "world", "--config", str(config)),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:

        def admin_pid():
            try:
                rows = json.loads((out / "processes.json").read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                return None
            return next((p["pid"] for p in rows if p["role"] == "administrator"), None)

        pid = wait_for(admin_pid, 90, "the administrator in processes.json", poll_s=0.1)
        wait_for(lambda: frames_logged(out) >= 10, 60, "ten frames logged", poll_s=0.1)
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.communicate(timeout=60)
    assert proc.returncode == 1, stdout[-2000:] + stderr[-2000:]
    reader = LogReader(out / "log.bin")
    records = list(reader)
    assert records[0]["k"] == "start" and records[-1]["k"] in ("frame", "event")
    assert not any(x["k"] in ("stop", "end") for x in records)
    frames = [x for x in records if x["k"] == "frame"]
    assert len(frames) >= 10 and [x["frame"] for x in frames] == list(range(len(frames)))
    assert reader.tail_bytes < 64 * 1024  # at most the record being written when it died
    summary = json.loads((out / "summary.json").read_text())
    assert not summary["complete"] and summary["stop_reason"] == "administrator exited"
    assert summary["frames"] == len(frames) and (out / "trajectories.parquet").exists()
    # deploy down: every worker stopped its robot
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(b["drive"]["speed"] for b in lab["world"].state()["robots"]):
        time.sleep(0.1)
    assert all(b["drive"]["speed"] == 0 for b in lab["world"].state()["robots"])

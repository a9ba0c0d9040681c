"""``flock deploy up|status|down`` for real: host agents started through the local runner and
through OpenSSH to an sshd on loopback (skipped where no sshd is installed), an administrator
started by ``up`` on its host, the world's robots driving, then everything stopped. Plus the
systemd units and the host agent's sd_notify."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomli_w

from deploy.processes import free_port

from clihelp import flock, flock_child
from loophelp import wait_for, world_process

pytestmark = [pytest.mark.rig, pytest.mark.alone]

ROOT = Path(__file__).resolve().parents[1]
SSHD = shutil.which("sshd") or ("/usr/sbin/sshd" if os.path.exists("/usr/sbin/sshd") else None)


def fleet_file(
    tmp: Path, info: dict, hosts: list[dict], wctl: str, wposes: str, admin_extra: tuple = (), loop: dict | None = None
) -> Path:
    cport, dport = free_port(), free_port()
    relay = f"tcp://{info['tcp_host']}:{info['tcp_port']}"
    doc = {
        "name": "remote",
        "administrator": {
            "host": hosts[0]["name"],
            "address": "127.0.0.1",
            "control_port": cport,
            "data_port": dport,
            "command": [
                "loop",
                "admin",
                "{fleet}",
                "--world-control",
                wctl,
                "--world-poses",
                wposes,
                "--keys",
                "{keys}",
                *admin_extra,
            ],
        },
        "limits": {"camera_host": 5},
        # A worker starved of the shared 2 cores for 250 ms is not hung (the watchdog's own tests
        # are the fault scenarios'): killed, its link held by the world standing in for a relay,
        # it would be lost to the run (seen once: a starting worker killed 288 ms silent).
        "agent": {"health_ivl_s": 0.2, "watchdog_s": 3.0},
        "hosts": [
            {**h, "adapters": [{"name": "emu0", "relay": relay}], "python": f"env PYTHONPATH={ROOT} {sys.executable}"}
            for h in hosts
        ],
        "robots": [{"name": n, "host": hosts[i % len(hosts)]["name"]} for i, n in enumerate(info["names"])],
    }
    if loop:
        doc["loop"] = loop
    robots = doc.pop("robots")
    p = tmp / "fleet.toml"
    # robots as [[robots]] tables, as a lab writes them (a yaw offset can be written into them)
    p.write_text(
        tomli_w.dumps(doc) + "".join(f'\n[[robots]]\nname = "{r["name"]}"\nhost = "{r["host"]}"\n' for r in robots),
        encoding="utf-8",
    )
    r = flock("deploy", "keys", str(p))
    assert r.returncode == 0, r.stderr
    return p


def up_status_down(fleet: Path, world, n: int, before_down=None) -> None:
    # up and down as a shell runs them: a process whose host agents outlive it
    r = flock_child("deploy", "up", str(fleet), "--json", timeout_s=120)
    try:
        assert r.returncode == 0, r.stdout + r.stderr
        started = json.loads(r.stdout)
        assert all("error" not in h for h in started), started

        def all_running():
            s = flock("deploy", "status", str(fleet), "--json")
            hosts = json.loads(s.stdout)
            return s.returncode == 0 and all(
                h["alive"] and h["workers"] and all(w["state"] == "running" for w in h["workers"]) for h in hosts
            )

        wait_for(all_running, 90, "every host's workers running", poll_s=0.5)
        # the administrator that `up` started drives the world's robots through those workers
        wait_for(
            lambda: all(r["drive"]["speed"] > 0 for r in world.state()["robots"][:n]),
            60,
            "every robot driving",
            poll_s=0.2,
        )
        if before_down is not None:
            before_down()
    finally:
        down = flock_child("deploy", "down", str(fleet), "--json", timeout_s=120)
    assert down.returncode == 0, down.stdout + down.stderr
    wait_for(
        lambda: all(r["drive"]["speed"] == 0 for r in world.state()["robots"][:n]),
        20,
        "every robot stopped after down",
        poll_s=0.2,
    )
    s = flock("deploy", "status", str(fleet), "--json")
    assert s.returncode == 1 and not any(h["alive"] for h in json.loads(s.stdout))


@pytest.fixture(scope="module")
def vision_deploy(tmp_path_factory) -> dict:
    """The real rig's path with emulators at both hardware boundaries, shared by the two tests
    below (one deploy: its start-up costs more than their checks): ``deploy up`` starts the
    host agents of hosts a (robots 0 and 2, and the administrator) and b (robot 1) through the
    local runner, and an administrator on a frame source (``--source world``: the emulated
    world drawn by the simulated camera, each BOLT as its worker lit it through spherov2), so
    every robot drives only once vision has found it by its LED pattern and its worker has
    measured its yaw from what the camera saw; ``down`` stops them all, and the administrator
    writes the yaw offsets the workers measured into the lab's fleet file (``--write-yaw``).
    Returns the folder and the world's true yaw offsets (rad)."""
    tmp_path = tmp_path_factory.mktemp("deploy")
    wctl, wposes = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    master = tmp_path / "fleet.toml"
    with world_process(3, "realtime", "--control", wctl, "--poses", wposes) as (_, info, world):
        hosts = [
            {"name": h, "address": "127.0.0.1", "runner": "local", "state_dir": str(tmp_path / f"st-{h}")}
            for h in ("a", "b")
        ]
        # the software camera draws about 10 frames a second here: the budgets follow the frame rate
        loop = {
            "frame_period_s": 0.1,
            "heartbeat_ivl_s": 0.1,
            "liveness": 8,
            "calibration_min_s": 1.0,
            "telemetry_ivl_s": 0.2,
        }
        fleet = fleet_file(tmp_path, info, hosts, wctl, wposes, ("--source", "world", "--write-yaw", str(master)), loop)
        assert fleet == master

        def yaw_known() -> bool:  # every worker has told the administrator its robot's yaw offset
            log = tmp_path / "st-a" / "logs" / "admin.log"
            lines = log.read_text().splitlines() if log.exists() else []
            ready = [e for e in map(json.loads, (x for x in lines if x.startswith("{"))) if e.get("event") == "ready"]
            if not ready:
                return False
            port = int(ready[-1]["live"].rsplit(":", 1)[1].strip("/"))
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            try:
                conn.request("GET", "/state.json", headers={"Host": f"127.0.0.1:{port}"})
                rows = json.loads(conn.getresponse().read()).get("health", {}).get("robots", [])
            finally:
                conn.close()
            return len(rows) == 3 and all(r["yaw_deg"] is not None for r in rows)

        up_status_down(
            fleet, world, 3, before_down=lambda: wait_for(yaw_known, 30, "every yaw offset reported", poll_s=0.2)
        )
        truth = world.state()["yaw_offset_rad"]
    return {"tmp": tmp_path, "fleet": master, "truth": truth}


def test_deploy_up_status_down_local(vision_deploy) -> None:
    """Up, status and down through the local runner on two hosts (:func:`vision_deploy`)."""
    tmp_path = vision_deploy["tmp"]
    # only the keys a host needs went to it: b has no administrator secret, no other robot's
    keys_b = sorted(p.name for p in (tmp_path / "st-b" / "keys").iterdir())
    assert keys_b == ["admin.key", "host-b.key_secret", "robot-1.key_secret"]
    assert oct((tmp_path / "st-b" / "keys" / "robot-1.key_secret").stat().st_mode & 0o777) == "0o600"


def test_deploy_with_vision_in_the_loop(vision_deploy) -> None:
    """The administrator ``up`` started on the world's camera (:func:`vision_deploy`) wrote the
    yaw offsets its workers measured into the fleet file, and nothing in its log failed."""
    import math

    from deploy.fleet.plan import load_fleet

    log = (vision_deploy["tmp"] / "st-a" / "logs").glob("admin*")
    text = "".join(p.read_text(errors="replace") for p in log)
    assert "Traceback" not in text, text[-2000:]
    written = [r.yaw_offset_deg for r in load_fleet(vision_deploy["fleet"]).robots]
    truth = vision_deploy["truth"]
    for got, want in zip(written, truth, strict=True):
        # measured by the workers from the LED heading vision saw while each robot held still
        assert abs(math.remainder(math.radians(got) - want, 2 * math.pi)) < math.radians(5), (written, truth)


@pytest.fixture
def sshd(tmp_path):
    if SSHD is None or os.geteuid() != 0:
        pytest.skip("no sshd on this machine (apt-get install openssh-server) or not root")
    d = tmp_path / "sshd"
    d.mkdir()
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / "host")], check=True)
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / "client")], check=True)
    (d / "authorized_keys").write_text((d / "client.pub").read_text())
    port = free_port()
    (d / "config").write_text(
        f"Port {port}\nListenAddress 127.0.0.1\nHostKey {d}/host\nPidFile {d}/pid\n"
        f"AuthorizedKeysFile {d}/authorized_keys\nPermitRootLogin prohibit-password\n"
        "PasswordAuthentication no\nKbdInteractiveAuthentication no\nUsePAM no\nStrictModes no\n"
    )
    Path("/run/sshd").mkdir(exist_ok=True)
    proc = subprocess.Popen([SSHD, "-D", "-e", "-f", str(d / "config")], stderr=subprocess.PIPE)
    try:
        opts = ["-i", str(d / "client"), "-o", "StrictHostKeyChecking=no", "-o", f"UserKnownHostsFile={d}/known"]
        wait_for(
            lambda: (
                subprocess.run(
                    ["ssh", "-o", "BatchMode=yes", "-p", str(port), *opts, "root@127.0.0.1", "true"],
                    capture_output=True,
                    timeout=10,
                ).returncode
                == 0
            ),
            15,
            "sshd up",
            poll_s=0.2,
        )
        yield port, opts
    finally:
        proc.terminate()
        proc.wait(5)


def test_deploy_over_ssh(tmp_path, sshd) -> None:
    port, opts = sshd
    wctl, wposes = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    with world_process(2, "realtime", "--control", wctl, "--poses", wposes) as (_, info, world):
        hosts = [
            {
                "name": "s",
                "address": "127.0.0.1",
                "runner": "ssh",
                "ssh_user": "root",
                "ssh_port": port,
                "ssh_options": opts,
                "state_dir": str(tmp_path / "st-s"),
            }
        ]
        fleet = fleet_file(tmp_path, info, hosts, wctl, wposes)
        up_status_down(fleet, world, 2)


def test_ssh_failure_is_reported_per_host(tmp_path) -> None:
    from deploy.fleet.plan import parse_fleet
    from deploy.fleet.remote import fleet_op

    text = (
        f'[administrator]\nhost = "x"\naddress = "127.0.0.1"\n[[hosts]]\nname = "x"\naddress = "127.0.0.1"\n'
        f"ssh_port = {free_port()}\n"
    )
    p = tmp_path / "f.toml"
    p.write_text(text)
    out = fleet_op(parse_fleet(text), p, "status")
    assert "ssh failed" in out[0]["error"]


def test_units_render_and_agent_notifies_systemd(tmp_path) -> None:
    text = (
        '[administrator]\nhost = "x"\naddress = "127.0.0.1"\ncommand = ["loop", "admin", "{fleet}"]\n'
        '[security]\nmode = "plain"\n'
        f'[[hosts]]\nname = "x"\naddress = "127.0.0.1"\npython = "{sys.executable}"\n'
        f'state_dir = "{tmp_path}/st"\n'
    )
    (tmp_path / "f.toml").write_text(text)
    r = flock("deploy", "units", str(tmp_path / "f.toml"), "--host", "x", "--out", str(tmp_path / "units"))
    assert r.returncode == 0, r.stderr
    host_unit = (tmp_path / "units" / "visflock-host@.service").read_text()
    assert f"ExecStart={sys.executable} -m deploy.cli host {tmp_path}/st/fleet.toml --name %i" in host_unit
    assert "Restart=on-failure" in host_unit and "WatchdogSec=" in host_unit and "Type=notify" in host_unit
    admin_unit = (tmp_path / "units" / "visflock-admin.service").read_text()
    assert f"loop admin {tmp_path}/st/fleet.toml" in admin_unit and "{" not in admin_unit
    # The agent's sd_notify, to a datagram socket standing where systemd's would be.
    sock_path = str(tmp_path / "notify")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(sock_path)
    s.settimeout(30)
    env = {**os.environ, "NOTIFY_SOCKET": sock_path, "PYTHONPATH": str(ROOT)}
    agent = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "host",
            str(tmp_path / "f.toml"),
            "--name",
            "x",
            "--state-dir",
            str(tmp_path / "st"),
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
    )
    try:
        got = set()
        deadline = time.monotonic() + 30
        while not {"READY=1", "WATCHDOG=1"} <= got and time.monotonic() < deadline:
            got.add(s.recv(256).decode())
        assert {"READY=1", "WATCHDOG=1"} <= got
        r = flock(
            "host", str(tmp_path / "f.toml"), "--name", "x", "--state-dir", str(tmp_path / "st"), "--stop", "--json"
        )
        assert r.returncode == 0 and json.loads(r.stdout)["stopped"]
        assert agent.wait(10) == 0
        s.settimeout(5)
        while s.recv(256).decode() != "STOPPING=1":  # raises TimeoutError if it never came
            pass
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait(5)
        s.close()


def test_a_fleet_campaign_with_vision_in_the_loop(tmp_path) -> None:
    """``flock campaign --fleet``: host agents started once, the administrator run per
    (point, repeat) on the world drawn by the simulated camera, the world repositioning the
    robots between runs, each run's phase from the poses vision saw; the diagrams compared
    with the simulator's; the agents stopped at the end, every robot still."""
    wctl, wposes = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "campaign"
    with world_process(3, "realtime", "--control", wctl, "--poses", wposes) as (_, info, world):
        hosts = [{"name": "a", "address": "127.0.0.1", "runner": "local", "state_dir": str(tmp_path / "st-a")}]
        loop = {"frame_period_s": 0.1, "heartbeat_ivl_s": 0.1, "liveness": 8, "calibration_min_s": 1.0}
        fleet = fleet_file(tmp_path, info, hosts, wctl, wposes, (), loop)
        start = world.snapshot().positions.copy()
        # as a child, like up: the host agents it starts must not be this process's children
        r = flock_child(
            "campaign",
            "--fleet",
            str(fleet),
            "--source",
            "world",
            "--world-control",
            wctl,
            "--world-poses",
            wposes,
            "--k-att",
            "0.25",
            "--k-par",
            "0.04",
            "--repeats",
            "2",
            # 3 s a run: at 10 frames a second or more, past the 20 frames checked below, and
            # what is judged (folders, repositioning, a phase, the comparison) needs no longer
            "--duration",
            "3",
            "--sim-repeats",
            "2",
            "--out",
            str(out),
            "--json",
        )
        assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-3000:]
        report = json.loads(r.stdout.strip().splitlines()[-1])
        assert {"mse", "phase_agreement"} <= report.keys() and report["runs"] == 2
        assert 0.0 <= report["mse"] <= 100.0 and report["phase_agreement"] in (0.0, 1.0)
        for rep in range(2):
            s = json.loads((out / "runs" / f"00_00_r{rep}" / "summary.json").read_text())
            assert s["all_stopped"] and s["stop_acked"] == [0, 1, 2] and s["frames"] >= 20
            assert s["phase"] in ("swarming", "schooling", "milling", "bistable")
        state = world.state()
        assert all(b["drive"]["speed"] == 0 for b in state["robots"])
        assert not (world.snapshot().positions == start).all()  # they moved (and were repositioned)
    s = flock("deploy", "status", str(fleet), "--json")
    assert s.returncode == 1 and not any(h["alive"] for h in json.loads(s.stdout))
    assert (out / "comparison.png").stat().st_size > 10_000


def test_calibrations_on_a_fleets_own_robots(tmp_path) -> None:
    """``flock calibrate delay|yaw --fleet FLEET --source SPEC``: the fleet's robots on one
    host, linked through that host's adapter (here its relay to the emulated world), seen
    through the frame source (here the world drawn by the simulated camera) and vision: the
    delay comes out as the world's configured one (host a's two robots, the administrator's
    host by default), the yaw offset as the world's (host b's one robot, ``--host b``), and
    the offset is written into the fleet file at that robot's row, the other rows left alone."""
    import math

    from deploy.fleet.plan import load_fleet

    latency = 0.3  # the world's actuation latency; the rig adds half a command interval on average
    world_cfg = tmp_path / "world.toml"
    world_cfg.write_text(
        f"[world]\nclock = 'realtime'\nrobots = 3\ninit_disc_radius_m = 0.8\n"
        f"[world.dynamics]\nactuation_latency_s = {latency}\n",
        encoding="utf-8",
    )
    wctl, wposes = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    with world_process(3, "realtime", "--config", str(world_cfg), "--control", wctl, "--poses", wposes) as (
        _,
        info,
        world,
    ):
        # robots 0 and 2 on host a, robot 1 on host b: the yaw legs are driven one robot at a
        # time, so one robot there measures the fleet path (and its row in the file) in half the time
        hosts = [
            {"name": h, "address": "127.0.0.1", "runner": "local", "state_dir": str(tmp_path / f"st-{h}")}
            for h in ("a", "b")
        ]
        fleet = fleet_file(tmp_path, info, hosts, wctl, wposes)
        # as children, like up: the robots' workers they start must not be this process's children
        r = flock_child(
            "calibrate",
            "delay",
            "--fleet",
            str(fleet),
            "--source",
            "world",
            "--world-poses",
            wposes,
            "--steps",
            "4",
            # 1.5 s: the world's 0.3 s latency and a turn fit with room (measured median within
            # 0.045 s of the truth, as with 2.5 s)
            "--period",
            "1.5",
            "--json",
        )
        assert r.returncode == 0, r.stderr[-3000:]
        delay = json.loads(r.stdout)
        assert delay["host"] == "a" and delay["overall"]["n"] >= 6
        assert abs(delay["overall"]["median_s"] - (latency + 0.0375)) < 0.08, delay["overall"]
        # shorter legs than the default: the world's delay is half the default's 0.6 s, so 0.9 s
        # of settling covers it and a half turn (offsets within 0.01 degrees, as with the default)
        r = flock_child(
            "calibrate",
            "yaw",
            "--fleet",
            str(fleet),
            "--source",
            "world",
            "--world-poses",
            wposes,
            "--leg",
            "1.8",
            "--settle",
            "0.9",
            "--host",
            "b",
            "--json",
        )
        assert r.returncode == 0, r.stderr[-3000:]
        yaw = json.loads(r.stdout)
        truth = world.state()["yaw_offset_rad"]
    assert yaw["host"] == "b" and yaw["written"]["robots"] == [1]
    robots = load_fleet(fleet).robots
    assert robots[0].yaw_offset_deg is None and robots[2].yaw_offset_deg is None  # host a's rows untouched
    assert abs(math.remainder(math.radians(robots[1].yaw_offset_deg) - truth[1], 2 * math.pi)) < math.radians(1.0)

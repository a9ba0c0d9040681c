"""A fleet on this one machine: the simulated world, the administrator and one host agent per
fleet host, each in its own network namespace where the machine allows, for the fault
scenarios, the soak and the scale benchmark.

Topology (network namespaces, made and removed here; addresses are the namespaces' own and
reach nothing outside them):

```
 root namespace                    admin namespace "<p>a" (the camera host)       host namespace "<p>h<k>"
 world (emulated BOLTs)            administrator + the camera host's agent          host agent + workers
 radio bridge 198.19.X.1 ◀──veth── radio 198.19.X.2                                radio 198.19.X.(10+k) ──▶ radio bridge
                                   lab bridge 198.18.0.1 ◀────────veth─────────── lab 198.18.0.(10+k)
```

The "radio" stands in for Bluetooth: each host reaches its robots (the world's spherov2 relay)
over it; the "lab network" joins the hosts to the administrator. Cutting a host's lab link
partitions it from the administrator while its robots stay connected, as on a real lab
network. Without namespaces (``netns=False``) everything is on 127.0.0.1 and a partition
cannot be made.

The lab supervises the administrator and the world the way systemd would with
``Restart=on-failure`` (``restart_s`` later, same ports), so scenarios that kill them
recover without a person; the host agents supervise their workers themselves. Every child
prints JSON lines (``at_ns`` on the host's monotonic clock, shared by all namespaces); the lab
collects them all.

The host agents are told the robots are the world's (``flock host --world-control``): the
world keeps a killed worker's link up as BlueZ does, and the agent releases it through the
world's ``disconnect`` (what it does with ``org.bluez.Device1.Disconnect`` on a real host).

With ``tap=True`` the last host's workers reach the administrator's data plane through a
**data tap** (:func:`tap_main`, its own process, in the administrator's namespace): a TCP
forwarder that, on the lab's command, cuts that host's data connections and hands their
reconnections to an **impostor** publisher holding the administrator's own keys (the lab
generated them), which sends chosen frames (oversized, future-stamped, ...) to one robot and
nothing to the others, until the lab heals the tap (connections cut again, reconnections go
to the administrator). That is how the fault scenarios put a bad frame on a worker's data
plane without changing the administrator: a process with the administrator's key and its
address is the strongest sender a worker can meet.

With ``relay=True`` the last robot reaches its BOLT through the project's own relay
(``flock relay --world``: bleak's real front end over the world's radio, in that host's
namespace) on the last host's second adapter ``hci1``.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import tomli_w
import zmq

from deploy.fleet.plan import PaletteSpec, load_fleet, plan
from deploy.keys import make_keys
from deploy.processes import Child, flock_argv, free_port, spawn, stop
from shared.curve import load_secret
from shared.errors import DeadlineError, HardwareError
from shared.palette import colours_needed, evenly_spaced
from sim.world.client import WorldClient

NS = 1_000_000_000


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if check and p.returncode != 0:
        raise HardwareError(f"ip {' '.join(args)}: {p.stderr.strip()}")
    return p


def netns_available() -> bool:
    """Whether this machine lets us make network namespaces joined by veth pairs."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    name = f"vfprobe{os.getpid()}"
    try:
        _ip("netns", "add", name)
        try:
            _ip("link", "add", f"vfp{os.getpid()}", "type", "veth", "peer", "name", "vfq0", "netns", name)
            _ip("link", "del", f"vfp{os.getpid()}", check=False)
            return True
        finally:
            _ip("netns", "del", name, check=False)
    except (HardwareError, OSError, subprocess.TimeoutExpired):
        return False


class Net:
    """Addresses and namespaces of the lab (see the module docstring)."""

    def __init__(self, hosts: list[str], camera: str, netns: bool) -> None:
        self.hosts, self.camera, self.netns = hosts, camera, netns
        self.tag = f"vf{os.getpid() % 100000}"
        self._made: list[str] = []
        self._links: list[str] = []
        if not netns:
            self.lab_addr = self.radio_addr = "127.0.0.1"
            self.ns = {h: None for h in hosts}
            return
        x = 1 + os.getpid() % 250
        self.radio_addr = f"198.19.{x}.1"
        self.lab_addr = "198.18.0.1"
        self.ns = {h: (f"{self.tag}a" if h == camera else f"{self.tag}h{i}") for i, h in enumerate(hosts)}
        try:
            self._build(x)
        except BaseException:
            self.close()
            raise

    def _build(self, x: int) -> None:
        radio_br = f"{self.tag}r"
        _ip("link", "add", radio_br, "type", "bridge")
        self._links.append(radio_br)
        _ip("addr", "add", f"{self.radio_addr}/24", "dev", radio_br)
        _ip("link", "set", radio_br, "up")
        admin_ns = self.ns[self.camera]
        for i, h in enumerate(self.hosts):
            ns = self.ns[h]
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            # radio: a veth from the host namespace to the root namespace's bridge
            outer = f"{self.tag}b{i}"
            _ip("link", "add", outer, "type", "veth", "peer", "name", "radio", "netns", ns)
            _ip("link", "set", outer, "master", radio_br)
            _ip("link", "set", outer, "up")
            addr = "2" if h == self.camera else str(10 + i)
            _ip("-n", ns, "addr", "add", f"198.19.{x}.{addr}/24", "dev", "radio")
            _ip("-n", ns, "link", "set", "radio", "up")
        _ip("-n", admin_ns, "link", "add", "labbr", "type", "bridge")
        _ip("-n", admin_ns, "addr", "add", f"{self.lab_addr}/24", "dev", "labbr")
        _ip("-n", admin_ns, "link", "set", "labbr", "up")
        for i, h in enumerate(self.hosts):
            if h == self.camera:
                continue
            ns = self.ns[h]
            _ip("-n", admin_ns, "link", "add", f"lab{i}", "type", "veth", "peer", "name", "lab", "netns", ns)
            _ip("-n", admin_ns, "link", "set", f"lab{i}", "master", "labbr")
            _ip("-n", admin_ns, "link", "set", f"lab{i}", "up")
            _ip("-n", ns, "addr", "add", f"198.18.0.{10 + i}/24", "dev", "lab")
            _ip("-n", ns, "link", "set", "lab", "up")

    def prefix(self, host: str | None) -> list[str]:
        ns = self.ns.get(host) if host else None
        return ["ip", "netns", "exec", ns] if ns else []

    def partition(self, host: str, cut: bool) -> None:
        """Cut (or heal) ``host``'s lab link: the administrator and it no longer hear each other."""
        if not self.netns:
            raise HardwareError("a partition needs network namespaces")
        _ip("-n", self.ns[host], "link", "set", "lab", "down" if cut else "up")

    def close(self) -> None:
        for ns in reversed(self._made):
            _ip("netns", "del", ns, check=False)
        for link in self._links:
            _ip("link", "del", link, check=False)
        self._made, self._links = [], []


@dataclass
class Proc:
    """A supervised child: its argv, the child, its collected JSON events."""

    name: str
    argv: list[str]
    child: Child | None = None
    restart_s: float | None = None  # None: not restarted by the lab
    restart_at: float | None = None
    exits: list[tuple[int, int | None]] = field(default_factory=list)  # (at_ns, status)
    starts: list[int] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.child.pid if self.child else 0


class Lab:
    """See the module docstring. ``hosts``: number of fleet hosts (the first is the camera
    host ``cam``); ``robots_per_host``: robots pinned to each host; ``loop``/``agent``/``link``:
    overrides of the fleet's tables."""

    def __init__(
        self,
        workdir: str | Path,
        hosts: int = 2,
        robots_per_host: int = 2,
        netns: bool | None = None,
        frame_period_s: float = 0.025,
        loop: dict | None = None,
        agent: dict | None = None,
        link: dict | None = None,
        model: dict | None = None,
        curve: bool = True,
        seed: int = 0,
        restart_s: float = 0.5,
        per_host: list[int] | None = None,
        tap: bool = False,
        world_power: dict | None = None,
        release_via_world: bool = True,
        relay: bool = False,
    ) -> None:
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.host_names = ["cam"] + [f"h{i}" for i in range(1, hosts)]
        self.per_host = per_host or [robots_per_host] * hosts
        self.n = sum(self.per_host)
        self.netns = netns_available() if netns is None else netns
        self.frame_period_s = frame_period_s
        self.loop_over = {"liveness": 3, **(loop or {})}
        self.agent_over = {
            "watchdog_s": 0.25,
            "restart_initial_s": 0.2,
            "restart_max_s": 2.0,
            "stable_s": 5.0,
            "health_ivl_s": 0.25,
            **(agent or {}),
        }
        self.link_over = {
            "ack_timeout_s": 0.15,
            "max_ack_timeouts": 3,
            "backoff_initial_s": 0.1,
            "backoff_max_s": 1.0,
            **(link or {}),
        }
        self.model_over = model or {}
        self.curve, self.seed, self.restart_s = curve, seed, restart_s
        self.tap, self.world_power, self.release_via_world = tap, dict(world_power or {}), release_via_world
        self.tapped_host = self.host_names[-1] if tap else None
        # relay: the last robot of the last host reaches its BOLT through the project's relay
        # (flock relay, on bleak's front end over the world's radio) on that host's second
        # adapter "hci1", as a robot behind a relay on a Bluetooth host would
        self.relay_host = self.host_names[-1] if relay else None
        self.relay_robot = self.n - 1 if relay else None
        self._tap_cmd = None
        self.q: queue.Queue = queue.Queue()
        self.events: list[tuple[str, dict]] = []
        self.procs: dict[str, Proc] = {}
        self.net: Net | None = None
        self._threads: list[threading.Thread] = []

    # -- setup --------------------------------------------------------------------------------

    def __enter__(self) -> Lab:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, timeout_s: float = 120.0) -> None:
        self.net = Net(self.host_names, "cam", self.netns)
        ra = self.net.radio_addr
        self.ports = {
            "relay": free_port(),
            "wctl": free_port(),
            "wposes": free_port(),
            "control": free_port(),
            "data": free_port(),
            "tap": free_port(),
            "own_relay": free_port(),
        }
        world_cfg = self.workdir / "world.toml"
        # The start disc grows with the flock (the world's default holds about a dozen).
        disc_m = 0.035 * max(6.0, 3.0 * self.n**0.5)
        text = f'[world]\ntcp_host = "{ra}"\ninit_disc_radius_m = {disc_m:.4f}\n'
        if self.world_power:
            text += "[world.dynamics.power]\n" + "".join(f"{k} = {v!r}\n" for k, v in self.world_power.items())
        world_cfg.write_text(text, encoding="utf-8")
        self.world_control = f"tcp://{ra}:{self.ports['wctl']}"
        self.world_poses = f"tcp://{ra}:{self.ports['wposes']}"
        world_argv = flock_argv(
            "world",
            "--robots",
            str(self.n),
            "--clock",
            "realtime",
            "--frame-period",
            str(self.frame_period_s),
            "--seed",
            str(self.seed),
            "--tcp-port",
            str(self.ports["relay"]),
            "--control",
            self.world_control,
            "--poses",
            self.world_poses,
            "--config",
            str(world_cfg),
        )
        self._launch("world", world_argv, restart=True, timeout_s=60)
        self.world = WorldClient(self.world_control, timeout_s=10)
        st = self.world.state()
        info = self.world.info()
        self.names = info["names"]
        self.yaw_deg = [round(float(v) * 180.0 / 3.141592653589793, 6) for v in st["yaw_offset_rad"]]
        self.fleet_path = self.workdir / "fleet.toml"
        self.fleet_path.write_text(self.fleet_text(), encoding="utf-8")

        self.fleet = load_fleet(self.fleet_path)
        self.plan = plan(self.fleet)
        if self.curve:
            make_keys(self.fleet)
        admin_argv = self.net.prefix("cam") + flock_argv(
            "loop",
            "admin",
            str(self.fleet_path),
            "--world-control",
            self.world_control,
            "--world-poses",
            self.world_poses,
            "--stats-s",
            "0.5",
        )
        self._launch("admin", admin_argv, restart=True, timeout_s=60)
        if self.tapped_host is not None:
            self._start_tap()
        if self.relay_host is not None:
            argv = self.net.prefix(self.relay_host) + flock_argv(
                "relay",
                "--adapter",
                "hci1",
                "--port",
                str(self.ports["own_relay"]),
                "--bind",
                "127.0.0.1",
                "--world",
                f"{ra}:{self.ports['relay']}",
                "--world-control",
                self.world_control,
            )
            self._launch("relay", argv, restart=False, timeout_s=60)
        for h in self.host_names:
            fleet_path = self.fleet_path
            if h == self.tapped_host:
                fleet_path = self.workdir / f"fleet-{h}.toml"
                fleet_path.write_text(self.fleet_text(data_port=self.ports["tap"]), encoding="utf-8")
            argv = self.net.prefix(h) + flock_argv(
                "host", str(fleet_path), "--name", h, "--state-dir", str(self.workdir / "state" / h)
            )
            if self.release_via_world:
                argv += ["--world-control", self.world_control]
            self._launch(f"agent-{h}", argv, restart=False, timeout_s=60)

    def _start_tap(self) -> None:
        self._tap_ipc = f"ipc://{self.workdir / 'tap.ipc'}"
        addr = self.net.lab_addr
        argv = self.net.prefix("cam") + [
            sys.executable,
            "-c",
            "import sys; from deploy.fleet.lab import tap_main; sys.exit(tap_main(sys.argv[1:]))",
            "--listen",
            f"{addr}:{self.ports['tap']}",
            "--upstream",
            f"{addr}:{self.ports['data']}",
            "--commands",
            self._tap_ipc,
        ]
        if self.curve:
            argv += ["--server-secret", str(self.workdir / "keys" / "admin.key_secret")]
        self._launch("tap", argv, restart=False, timeout_s=30)
        self._tap_ctx = zmq.Context()
        self._tap_cmd = self._tap_ctx.socket(zmq.PUSH)
        self._tap_cmd.setsockopt(zmq.LINGER, 0)
        self._tap_cmd.connect(self._tap_ipc)

    def tap_inject(self, robot: int, frames: list[bytes], stamp_offset_ns: int | None = None) -> None:
        """Cut the tapped host's data connections; their reconnections meet the impostor, which
        sends ``frames`` (whole ZeroMQ messages, topic included) once to ``robot``'s subscription
        and nothing else. ``stamp_offset_ns``: the impostor stamps each panorama's capture and
        scene times with its clock at sending plus this (else the frames go as given). Events:
        ``tap`` ``cut``, then ``injected``."""
        if self._tap_cmd is None:
            raise HardwareError("the lab was started without tap=True")
        self._tap_cmd.send_json(
            {
                "op": "inject",
                "robot_topic": f"pano/{robot}/",
                "frames": [f.hex() for f in frames],
                "stamp_offset_ns": stamp_offset_ns,
            }
        )

    def tap_heal(self) -> None:
        """Cut the impostor's connections; reconnections go to the administrator again."""
        if self._tap_cmd is None:
            raise HardwareError("the lab was started without tap=True")
        self._tap_cmd.send_json({"op": "heal"})

    def epoch(self) -> int:
        """The running administrator's epoch (from its newest ready line)."""
        return self.events_of("admin", "ready")[-1]["epoch"]

    def seq_estimate(self) -> int:
        """About the sequence number the administrator publishes now: frames counted in its
        newest stats line plus the frame periods since (one number per frame)."""
        stats = [e for e in self.events_of("admin", "stats")]
        ready = self.events_of("admin", "ready")[-1]
        stats = [e for e in stats if e["at_ns"] >= ready["at_ns"]]
        if not stats:
            return 1 + int((time.monotonic_ns() - ready["at_ns"]) / 1e9 / self.frame_period_s)
        last = stats[-1]
        return last["frames"] + int((time.monotonic_ns() - last["at_ns"]) / 1e9 / self.frame_period_s)

    def fleet_text(self, data_port: int | None = None) -> str:
        """The lab's fleet file; ``data_port``: the one the workers connect to (a tap's)."""
        hosts = []
        for h in self.host_names:
            adapters = [{"name": "emu0", "relay": f"tcp://{self.net.radio_addr}:{self.ports['relay']}"}]
            if h == self.relay_host:
                adapters.append({"name": "hci1", "relay": f"tcp://127.0.0.1:{self.ports['own_relay']}"})
            hosts.append(
                {
                    "name": h,
                    "address": "127.0.0.1",
                    "runner": "local",
                    "python": sys.executable,
                    "state_dir": str(self.workdir / "state" / h),
                    "adapters": adapters,
                }
            )
        robots = []
        i = 0
        for h, k in zip(self.host_names, self.per_host):
            for _ in range(k):
                robots.append({"name": self.names[i], "id": i, "yaw_offset_deg": self.yaw_deg[i], "host": h})
                if i == self.relay_robot:
                    robots[-1]["adapter"] = "hci1"
                i += 1
        limits = {"per_adapter": 7, "camera_host": max(self.per_host[0], 0)}
        loop = {"clock": "realtime", "frame_period_s": self.frame_period_s, **self.loop_over}
        if self.model_over:
            loop["model"] = dict(self.model_over)
        doc = {
            "name": "lab",
            "administrator": {
                "host": "cam",
                "address": self.net.lab_addr,
                "control_port": self.ports["control"],
                "data_port": self.ports["data"] if data_port is None else data_port,
            },
            "security": {"mode": "curve" if self.curve else "plain", "keys": "keys"},
            "limits": limits,
            "agent": self.agent_over,
            "link": self.link_over,
            "loop": loop,
            "hosts": hosts,
            "robots": robots,
        }
        # More robots than the default palette names: evenly spaced hues, as many as needed.
        if self.n > PaletteSpec().size:
            pal = evenly_spaced(colours_needed(self.n), self.n)
            doc["palette"] = {"colours": [list(c) for c in pal.colours]}
        return tomli_w.dumps(doc)

    def _launch(self, name: str, argv: list[str], restart: bool, timeout_s: float) -> None:
        p = self.procs.get(name) or Proc(name, argv, restart_s=self.restart_s if restart else None)
        self.procs[name] = p
        log = open(self.workdir / f"{name}.log", "ab")
        try:
            p.child = spawn(argv, ready=True, timeout_s=timeout_s, stderr=log)
        finally:
            log.close()
        p.starts.append(time.monotonic_ns())
        self.q.put((name, dict(p.child.info)))
        t = threading.Thread(target=self._read, args=(name, p.child), daemon=True, name=f"lab-{name}")
        t.start()
        self._threads.append(t)

    def _read(self, name: str, child: Child) -> None:
        try:
            for line in child.popen.stdout:
                try:
                    ev = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(ev, dict):
                    self.q.put((name, ev))
        except (ValueError, OSError):
            pass  # the pipe was closed by stop()

    # -- running ------------------------------------------------------------------------------

    def pump(self, timeout_s: float = 0.0) -> None:
        """Collect events; restart the supervised children that died (systemd's job)."""
        try:
            item = self.q.get(timeout=timeout_s) if timeout_s > 0 else self.q.get_nowait()
            self.events.append(item)
            while True:
                self.events.append(self.q.get_nowait())
        except queue.Empty:
            pass
        now = time.monotonic()
        for p in self.procs.values():
            if p.child is not None and not p.child.alive():
                p.exits.append((time.monotonic_ns(), p.child.popen.returncode))
                stop(p.child, 1.0)
                p.child = None
                if p.restart_s is not None:
                    p.restart_at = now + p.restart_s
            if p.child is None and p.restart_at is not None and now >= p.restart_at:
                p.restart_at = None
                self._launch(p.name, p.argv, restart=True, timeout_s=60)

    def wait(self, condition, timeout_s: float, what: str, poll_s: float = 0.02):
        """Pump events until ``condition()`` holds. The condition (which may ask the world for
        its state, a large answer with many robots) runs every ``poll_s``; times come from
        the events themselves, not from when they were polled."""
        deadline = time.monotonic() + timeout_s
        next_check = 0.0
        while True:
            self.pump(0.005)
            if time.monotonic() < next_check:
                continue
            next_check = time.monotonic() + poll_s
            v = condition()
            if v:
                return v
            if time.monotonic() >= deadline:
                raise DeadlineError(f"lab: {what} not within {timeout_s:g} s")

    def events_of(self, source: str | None = None, kind: str | None = None, since_ns: int = 0) -> list[dict]:
        return [
            e
            for s, e in self.events
            if (source is None or s == source or (source.endswith("*") and s.startswith(source[:-1])))
            and (kind is None or e.get("event") == kind)
            and e.get("at_ns", 0) >= since_ns
        ]

    def world_state(self) -> dict | None:
        try:
            return self.world.request("state", timeout_s=0.3)  # type: ignore[return-value]
        except Exception:  # a dead or restarting world: nothing to observe now
            return None

    def driving(self) -> set[int]:
        """Robots whose emulated BOLT has a moving command in effect and whose worker reports
        driving to the administrator."""
        st = self.world_state()
        if st is None:
            return set()
        last: dict[int, dict] = {}
        for e in self.events_of("admin", "worker"):
            last[e["robot"]] = e
        return {
            i
            for i, r in enumerate(st["robots"])
            if r["drive"]["speed"] > 0 and r["connected"] and last.get(i, {}).get("worker_state") == 0
        }

    def wait_driving(self, robots=None, timeout_s: float = 60.0) -> None:
        want = set(range(self.n)) if robots is None else set(robots)

        def reported() -> set[int]:
            last: dict[int, int] = {}
            for e in self.events_of("admin", "worker"):
                last[e["robot"]] = e["worker_state"]
            return {r for r, s in last.items() if s == 0}

        # The administrator's events first (cheap); the world's state (large with many
        # robots, and answered by the world's one loop) only when they all say driving.
        self.wait(
            lambda: want <= reported() and want <= self.driving(),
            timeout_s,
            f"robots {sorted(want)} driving",
            poll_s=0.25 if self.n > 8 else 0.02,
        )

    def worker_pid(self, robot: int) -> int:
        started = [e for s, e in self.events if e.get("event") == "started" and e.get("robot") == robot]
        return started[-1]["pid"] if started else 0

    def host_of(self, robot: int) -> str:
        return next(p.host for p in self.plan.placements if p.robot == robot)

    def kill(self, name: str, sig: int) -> int:
        p = self.procs[name]
        pid = p.pid
        os.kill(pid, sig)
        return pid

    def close(self) -> None:
        for name in sorted(self.procs, key=lambda n: (not n.startswith("agent"), n)):
            p = self.procs[name]
            p.restart_s = None
            if p.child is not None:
                stop(p.child, 10.0)
        if self._tap_cmd is not None:
            self._tap_cmd.close(0)
            self._tap_ctx.term()
            self._tap_cmd = None
        if hasattr(self, "world"):
            self.world.close()
        if self.net is not None:
            self.net.close()


# ---------------------------------------------------------------------------------------------
# The data tap (a process of its own: see the module docstring)


def tap_main(argv: list[str]) -> int:
    """``--listen H:P --upstream H:P --commands ipc://... [--server-secret FILE]``: forward TCP
    connections from ``--listen`` to ``--upstream`` (the administrator's XPUB); commands (JSON
    on a PULL socket): ``inject`` (cut every connection; reconnections go to the impostor XPUB,
    which sends the given frames once to the given topic's subscriber), ``heal`` (cut again;
    reconnections go upstream). Prints JSON lines: ``ready``, ``cut``, ``injected``, ``healed``."""
    p = argparse.ArgumentParser(prog="lab-tap")
    p.add_argument("--listen", required=True)
    p.add_argument("--upstream", required=True)
    p.add_argument("--commands", required=True)
    p.add_argument("--server-secret", default=None)
    a = p.parse_args(argv)

    def hp(text: str) -> tuple[str, int]:
        h, _, port = text.rpartition(":")
        return h, int(port)

    def say(event: str, **fields) -> None:
        print(json.dumps({"event": event, "at_ns": time.monotonic_ns(), **fields}), flush=True)

    ctx = zmq.Context()
    cmd = ctx.socket(zmq.PULL)
    cmd.setsockopt(zmq.LINGER, 0)
    cmd.bind(a.commands)
    imp = ctx.socket(zmq.XPUB)
    imp.setsockopt(zmq.LINGER, 0)
    imp.setsockopt(zmq.XPUB_VERBOSE, 1)
    if a.server_secret:
        _public, secret = load_secret(a.server_secret)
        imp.setsockopt(zmq.CURVE_SERVER, 1)
        imp.setsockopt(zmq.CURVE_SECRETKEY, secret)
    imp.bind("tcp://127.0.0.1:*")
    imp_addr = ("127.0.0.1", int(imp.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1]))
    upstream = hp(a.upstream)
    lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    lsock.bind(hp(a.listen))
    lsock.listen(128)
    peers: dict[socket.socket, socket.socket] = {}
    mode = "forward"
    pending: tuple[bytes, list[bytes]] | None = None
    stamp: int | None = None

    def cut_all() -> None:
        for s_ in list(peers):
            s_.close()
        peers.clear()

    say("ready", pid=os.getpid(), impostor=imp_addr[1])
    try:
        while True:
            poller = zmq.Poller()
            poller.register(lsock, zmq.POLLIN)
            poller.register(cmd, zmq.POLLIN)
            poller.register(imp, zmq.POLLIN)
            for s_ in peers:
                poller.register(s_, zmq.POLLIN)
            ready = dict(poller.poll(200))
            if cmd in ready:
                c = cmd.recv_json()
                if c.get("op") == "inject":
                    mode = "impostor"
                    pending = (b"\x01" + c["robot_topic"].encode(), [bytes.fromhex(f) for f in c["frames"]])
                    stamp = c.get("stamp_offset_ns")
                    cut_all()
                    say("cut", topic=c["robot_topic"])
                elif c.get("op") == "heal":
                    mode, pending = "forward", None
                    cut_all()
                    say("healed")
                elif c.get("op") == "stop":
                    break
            if imp in ready:
                while imp.poll(0, zmq.POLLIN):
                    sub = imp.recv()
                    if pending is not None and sub == pending[0]:
                        for f in pending[1]:
                            imp.send(f if stamp is None else _restamp(f, time.monotonic_ns() + stamp), zmq.NOBLOCK)
                        say("injected", topic=pending[0][1:].decode(), sizes=[len(f) for f in pending[1]])
                        pending = None
            if lsock.fileno() in ready or lsock in ready:
                down, _ = lsock.accept()
                try:
                    up = socket.create_connection(upstream if mode == "forward" else imp_addr, timeout=0.5)
                except OSError:
                    down.close()
                else:
                    for s_ in (down, up):
                        s_.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                        s_.settimeout(1.0)
                    peers[down], peers[up] = up, down
            for s_ in list(peers):
                if s_ not in ready and s_.fileno() not in ready:
                    continue
                other = peers.get(s_)
                if other is None:
                    continue
                try:
                    data = s_.recv(65536)
                    if data:
                        other.sendall(data)
                except OSError:
                    data = b""
                if not data:  # one side ended: so does the other (what a direct link would show)
                    for x in (s_, other):
                        peers.pop(x, None)
                        x.close()
    finally:
        cut_all()
        lsock.close()
        cmd.close(0)
        imp.close(0)
        ctx.term()
    return 0


def _restamp(frame: bytes, capture_ns: int) -> bytes:
    """A panorama message with its capture and scene stamps (payload fields 5 and 6) replaced."""
    end = frame.index(b"/", 5) + 1
    obj = msgpack.unpackb(frame[end:], raw=False)
    obj[5] = obj[6] = max(0, capture_ns)
    return frame[:end] + msgpack.packb(obj, use_bin_type=True)

"""The host agent (``flock host FLEET --name HOST``): runs one host's workers and keeps them up.

- **Placement**: the fleet's plan says which robots run here and on which adapter.
- **Connects one at a time per adapter**: on each adapter the agent starts the next worker
  only when the previous one has connected its robot (its first "running" watchdog byte) or
  has failed; the worker's own adapter lock (:class:`pyrobot.link.AdapterLock`) makes the
  same guarantee for reconnects, which the agent does not see.
- **Watchdog**: each worker gets the write end of a pipe (``--watchdog-fd``) and writes one
  byte per loop pass (``.`` while connecting, ``+`` once its loop runs). A worker whose pipe
  stays silent for ``agent.watchdog_s`` is hung (its ZMTP heartbeats may still pass): the
  agent SIGKILLs it.
- **Robots released at the Bluetooth stack**: BlueZ does not disconnect a dead process's
  devices, so a killed worker's BOLT stays connected, rolling on its last command and not
  advertising (its next worker cannot find it). Whenever a worker has exited or been killed,
  and once for every robot when the agent starts (a previous agent's worker may hold it), the
  agent disconnects the robot through a :class:`pyrobot.bluez.RobotDisconnect` (BlueZ over
  D-Bus for robots on this host's adapters; the emulated world's ``disconnect`` with
  ``--world-control``) in a background thread, bounded by ``agent.disconnect_timeout_s``; a
  BOLT whose link drops stops. The robot's next worker starts only after that (or after the
  attempt failed: the failure is an event, the worker then tries as usual). Robots behind a
  relay are the relay's to release (``flock relay`` drops a link whose client is gone).
- **Restarts** with exponential backoff (``restart_initial_s`` doubling to ``restart_max_s``,
  reset after ``stable_s`` of running); a worker that exits is restarted whatever its status.
- **Health**: a ``HostStatus`` to the administrator every ``health_ivl_s`` (a DEALER with
  routing id and, under CURVE, key ``host-<name>``), a status file in the state directory
  (``flock host ... --status`` and ``flock deploy status`` read it), one JSON line per event
  on stdout (``at_ns`` on the host's monotonic clock), and ``sd_notify`` READY/WATCHDOG when
  systemd runs it (``NOTIFY_SOCKET``).
- **Exit** (SIGTERM/SIGINT): SIGTERM to every worker (each stops its robot, says goodbye),
  SIGKILL after ``agent.stop_timeout_s``.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import zmq

from deploy.fleet.plan import Fleet, Placement, plan
from deploy.keys import client_security, host_key, robot_key
from pyrobot.bluez import BluezDisconnect, Robot
from pyrobot.bus import ControlClient
from shared.config import dump_toml, to_mapping
from shared.errors import ConfigError
from shared.logs import LEVEL_ENV
from shared.wire import (
    HOST_BACKOFF,
    HOST_RUNNING,
    HOST_STARTING,
    HOST_STOPPED,
    HostStatus,
    SocketSettings,
    host_routing_id,
)

NS = 1_000_000_000
ROOT = Path(__file__).resolve().parents[2]


def sd_notify(message: str) -> bool:
    """Tell systemd ``message`` (``READY=1``, ``WATCHDOG=1``, ...) when it supervises us."""
    path = os.environ.get("NOTIFY_SOCKET")
    if not path:
        return False
    addr = "\0" + path[1:] if path.startswith("@") else path
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.sendto(message.encode(), addr)
        return True
    except OSError:
        return False


def emit(event: str, **fields) -> None:
    """One JSON line on stdout (a supervisor or the fault harness reads them)."""
    print(json.dumps({"event": event, "at_ns": time.monotonic_ns(), **fields}), flush=True)


@dataclass
class Slot:
    """One robot's worker as the agent runs it."""

    place: Placement
    config_path: Path
    log_path: Path
    state: int = HOST_BACKOFF
    proc: subprocess.Popen | None = None
    wd_fd: int | None = None
    started_ns: int = 0
    fed_ns: int = 0  # last watchdog byte (0: none yet)
    connected: bool = False  # a "+" arrived: the worker's loop runs, its robot is connected
    restarts: int = 0
    failures: int = 0  # consecutive short runs, for the backoff
    next_start_ns: int = 0
    kills: int = 0
    exits: list = field(default_factory=list)
    releasing: Future | None = None  # the BlueZ-level disconnect of its robot, under way
    release_started_ns: int = 0


def worker_config(fleet: Fleet, place: Placement, keys_dir: Path) -> dict:
    """The ``[worker]`` table of one robot's worker on this host."""
    r = fleet.robots[place.index]
    link = fleet.link_config(place.index, place.adapter, place.relay, place.host)
    sec = client_security(fleet, robot_key(place.robot), keys_dir)
    data = {
        "robot": place.robot,
        "control": fleet.administrator.control,
        "data": fleet.administrator.data,
        "link": to_mapping(link),
        "security": to_mapping(sec),
    }
    if r.yaw_offset_deg is not None:
        data["yaw_offset_deg"] = r.yaw_offset_deg
    if fleet.agent.worker_fifo_priority:
        data["fifo_priority"] = fleet.agent.worker_fifo_priority
    return {"worker": data}


class HostAgent:
    """See the module docstring. ``state_dir``: status file, worker configurations and logs
    (keys are read from ``keys_dir``, default the fleet's)."""

    def __init__(
        self,
        fleet: Fleet,
        name: str,
        state_dir: str | Path,
        keys_dir: str | Path | None = None,
        python: str = sys.executable,
        disconnect=None,
    ) -> None:
        """``disconnect``: a :class:`pyrobot.bluez.RobotDisconnect` for every robot of this
        host; default: BlueZ over D-Bus for robots on this host's own adapters, none for
        relayed ones."""
        self.fleet = fleet
        self.host = fleet.host(name)
        self.name = name
        self.state_dir = Path(state_dir)
        self.keys_dir = Path(keys_dir) if keys_dir is not None else fleet.keys_dir
        self.python = python
        self.cfg = fleet.agent
        self.places = plan(fleet).on_host(name)
        self.status_path = status_path(self.state_dir, name)
        (self.state_dir / "workers").mkdir(parents=True, exist_ok=True)
        (self.state_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.slots: list[Slot] = []
        for p in self.places:
            cfg_path = self.state_dir / "workers" / f"robot-{p.robot}.toml"
            cfg_path.write_text(dump_toml(worker_config(fleet, p, self.keys_dir)), encoding="utf-8")
            self.slots.append(Slot(p, cfg_path, self.state_dir / "logs" / f"robot-{p.robot}.log"))
        self._sel = selectors.DefaultSelector()
        self._stop = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        # given: it releases every robot of this host; default: BlueZ for this host's own adapters
        self._disconnect, self._disconnect_relayed = disconnect, disconnect is not None
        if disconnect is None and any(not p.relay for p in self.places):
            self._disconnect = BluezDisconnect()
        self._pool: ThreadPoolExecutor | None = None

    # -- robots at the Bluetooth stack ---------------------------------------------------------

    def _release(self, slot: Slot, now: int) -> None:
        """Disconnect ``slot``'s robot at the Bluetooth stack (background, bounded)."""
        if self._disconnect is None or (slot.place.relay and not self._disconnect_relayed) or slot.releasing:
            return

        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="release")
        robot = Robot(slot.place.name, self.fleet.robots[slot.place.index].address, slot.place.adapter)
        slot.releasing = self._pool.submit(self._disconnect.disconnect, robot, self.cfg.disconnect_timeout_s)
        slot.release_started_ns = now

    def _released(self, slot: Slot, now: int) -> bool:
        """Whether ``slot``'s robot may be connected again (no disconnect under way)."""
        f = slot.releasing
        if f is None:
            return True
        if not f.done():
            return False
        slot.releasing = None
        ms = round((now - slot.release_started_ns) / 1e6, 1)
        try:
            emit("released", host=self.name, robot=slot.place.robot, was=f.result(), ms=ms)
        except Exception as exc:  # noqa: BLE001 (any failure is reported; the worker tries anyway)
            emit("release-failed", host=self.name, robot=slot.place.robot, error=str(exc)[:200], ms=ms)
        return True

    # -- signals ------------------------------------------------------------------------------

    def request_stop(self, *_: object) -> None:
        self._stop = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    # -- workers ------------------------------------------------------------------------------

    def _argv(self, slot: Slot, fd: int) -> list[str]:
        return [self.python, "-m", "deploy.cli", "worker", "--config", str(slot.config_path), "--watchdog-fd", str(fd)]

    def _start(self, slot: Slot, now: int) -> None:
        r, w = os.pipe()
        os.set_blocking(r, False)
        os.set_blocking(w, False)  # the worker must never block on a full watchdog pipe
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        env.pop("NOTIFY_SOCKET", None)  # systemd's watchdog is the agent's, not the workers'
        # info records, as the emulated rig's workers log: a run copies them into its run.log
        # (deploy.fleet.workerlogs); a handful per worker and run, not per frame
        env.setdefault(LEVEL_ENV, "INFO")
        try:
            with open(slot.log_path, "ab") as log:
                slot.proc = subprocess.Popen(
                    self._argv(slot, w),
                    cwd=ROOT,
                    env=env,
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=log,
                    pass_fds=(w,),
                )
        except OSError as exc:
            os.close(r)
            os.close(w)
            emit("start-failed", host=self.name, robot=slot.place.robot, error=str(exc))
            self._backoff(slot, now)
            return
        finally:
            if slot.proc is not None:
                os.close(w)
        slot.wd_fd = r
        self._sel.register(r, selectors.EVENT_READ, slot)
        slot.state, slot.started_ns, slot.fed_ns, slot.connected = HOST_STARTING, now, 0, False
        emit("started", host=self.name, robot=slot.place.robot, pid=slot.proc.pid, adapter=slot.place.adapter)

    def _backoff(self, slot: Slot, now: int) -> None:
        c = self.cfg
        delay = min(c.restart_max_s, c.restart_initial_s * (2 ** max(0, slot.failures - 1)))
        slot.state = HOST_BACKOFF
        slot.next_start_ns = now + int(delay * NS)

    def _reap(self, slot: Slot, now: int, why: str) -> None:
        """The worker exited (or was killed): close its watchdog, schedule the restart."""
        code = slot.proc.wait() if slot.proc is not None else None
        if slot.wd_fd is not None:
            self._sel.unregister(slot.wd_fd)
            os.close(slot.wd_fd)
            slot.wd_fd = None
        ran_s = (now - slot.started_ns) / NS
        slot.failures = 0 if ran_s >= self.cfg.stable_s else slot.failures + 1
        slot.proc = None
        slot.exits.append(code)
        del slot.exits[:-8]
        emit("exited", host=self.name, robot=slot.place.robot, status=code, why=why, ran_s=round(ran_s, 3))
        if self._stop:
            slot.state = HOST_STOPPED
            self._release(slot, now)  # stopped by SIGKILL after the stop timeout: it may hold it
            return
        slot.restarts += 1
        self._backoff(slot, now)
        self._release(slot, now)

    def _kill(self, slot: Slot, now: int, why: str) -> None:
        if slot.proc is not None and slot.proc.poll() is None:
            try:
                slot.proc.kill()
            except ProcessLookupError:
                pass
        slot.kills += 1
        emit(
            "killed",
            host=self.name,
            robot=slot.place.robot,
            why=why,
            silent_ms=round((now - (slot.fed_ns or slot.started_ns)) / 1e6, 1),
        )
        slot.proc.wait(5.0) if slot.proc is not None else None
        self._reap(slot, now, why)

    def _feed(self, slot: Slot, now: int) -> None:
        try:
            data = os.read(slot.wd_fd, 4096)
        except BlockingIOError:
            return
        if not data:  # EOF: the worker closed it (exited); reaped below
            return
        slot.fed_ns = now
        if not slot.connected and b"+" in data:
            slot.connected = True
            slot.state = HOST_RUNNING
            emit(
                "running",
                host=self.name,
                robot=slot.place.robot,
                pid=slot.proc.pid if slot.proc else 0,
                start_ms=round((now - slot.started_ns) / 1e6, 1),
            )

    def _tick(self, now: int) -> None:
        c = self.cfg
        wd_ns, start_ns = int(c.watchdog_s * NS), int(c.start_timeout_s * NS)
        for slot in self.slots:
            if slot.proc is not None and slot.proc.poll() is not None:
                self._reap(slot, now, "exit")
                continue
            if slot.proc is not None:
                if slot.fed_ns and now - slot.fed_ns > wd_ns:
                    self._kill(slot, now, "watchdog")
                elif not slot.fed_ns and now - slot.started_ns > start_ns:
                    self._kill(slot, now, "start-timeout")
        if self._stop:
            return
        # One connecting worker per adapter at a time (Bluetooth controllers fail otherwise).
        busy = {s.place.adapter for s in self.slots if s.state == HOST_STARTING}
        for slot in self.slots:
            if (
                slot.state == HOST_BACKOFF
                and now >= slot.next_start_ns
                and slot.place.adapter not in busy
                and self._released(slot, now)
            ):
                self._start(slot, now)
                busy.add(slot.place.adapter)

    # -- health -------------------------------------------------------------------------------

    def status(self) -> dict:
        return {
            "host": self.name,
            "pid": os.getpid(),
            "fleet": self.fleet.name,
            "at_wall": time.time(),
            "workers": [
                {
                    "robot": s.place.robot,
                    "name": s.place.name,
                    "adapter": s.place.adapter,
                    "state": STATE_NAMES[s.state],
                    "pid": s.proc.pid if s.proc else 0,
                    "restarts": s.restarts,
                    "kills": s.kills,
                    "exits": s.exits,
                }
                for s in self.slots
            ],
        }

    def _write_status(self) -> None:
        tmp = self.status_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.status(), indent=1), encoding="utf-8")
        os.replace(tmp, self.status_path)

    def _health_socket(self, ctx):
        sec = client_security(self.fleet, host_key(self.name), self.keys_dir)

        # A ControlClient speaks the control plane's framing; robot 0 is only a placeholder
        # for its constructor's validation, the routing id is the agent's own.
        return ControlClient(
            ctx, self.fleet.administrator.control, 0, SocketSettings(), sec, identity=host_routing_id(self.name)
        )

    def _report(self, health) -> None:
        states = {str(s.place.robot): s.state for s in self.slots}
        restarts = {str(s.place.robot): s.restarts for s in self.slots}
        health.send(HostStatus(self.name[:64], time.monotonic_ns(), states, restarts))

    # -- main ---------------------------------------------------------------------------------

    def run(self) -> int:
        ctx = zmq.Context()
        try:
            with self._health_socket(ctx) as health:
                emit(
                    "ready",
                    host=self.name,
                    pid=os.getpid(),
                    robots=[s.place.robot for s in self.slots],
                    adapters=sorted({s.place.adapter for s in self.slots}),
                )
                sd_notify("READY=1")
                start_ns = time.monotonic_ns()
                for slot in self.slots:  # a previous agent's worker may still hold its robot
                    self._release(slot, start_ns)
                next_health = next_status = 0
                while True:
                    now = time.monotonic_ns()
                    self._tick(now)
                    if self._stop:
                        break
                    if now >= next_health:
                        self._report(health)
                        sd_notify("WATCHDOG=1")
                        next_health = now + int(self.cfg.health_ivl_s * NS)
                    if now >= next_status:
                        self._write_status()
                        next_status = now + NS // 2
                    for key, _ in self._sel.select(0.01):
                        if key.data is None:
                            try:
                                os.read(self._wake_r, 4096)
                            except BlockingIOError:
                                pass
                        else:
                            self._feed(key.data, time.monotonic_ns())
                self._shutdown_workers()
                self._wait_released()
                self._report(health)
                self._write_status()
            return 0
        finally:
            for slot in self.slots:  # never leave a worker behind, whatever happened above
                if slot.proc is not None and slot.proc.poll() is None:
                    slot.proc.kill()
                    slot.proc.wait(5.0)
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
            ctx.term()
            self._sel.close()
            os.close(self._wake_r)
            os.close(self._wake_w)

    def _shutdown_workers(self) -> None:
        sd_notify("STOPPING=1")
        for s in self.slots:
            if s.proc is not None and s.proc.poll() is None:
                s.proc.terminate()
        deadline = time.monotonic() + self.cfg.stop_timeout_s
        for s in self.slots:
            if s.proc is None:
                continue
            try:
                s.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                s.proc.kill()
                s.proc.wait(5.0)
            self._reap(s, time.monotonic_ns(), "stop")
        for s in self.slots:
            s.state = HOST_STOPPED

    def _wait_released(self) -> None:
        """Bounded: every disconnect under way has its own deadline; this one is a backstop."""
        deadline = time.monotonic() + self.cfg.disconnect_timeout_s + 1.0
        for s in self.slots:
            while not self._released(s, time.monotonic_ns()) and time.monotonic() < deadline:
                time.sleep(0.01)


STATE_NAMES = {HOST_RUNNING: "running", HOST_STARTING: "starting", HOST_BACKOFF: "backoff", HOST_STOPPED: "stopped"}


def status_path(state_dir: str | Path, name: str) -> Path:
    return Path(state_dir) / f"host-{name}.status.json"


def read_status(state_dir: str | Path, name: str) -> dict:
    """The agent's newest status file, with ``alive``: whether its process still exists."""
    p = status_path(state_dir, name)
    try:
        st = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {"host": name, "alive": False, "workers": [], "note": f"no status file {p}"}
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{p}: unreadable status ({exc})") from None
    st["alive"] = _alive(int(st.get("pid", 0)))
    st["age_s"] = round(time.time() - float(st.get("at_wall", 0)), 1)
    return st


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def stop_agent(state_dir: str | Path, name: str, timeout_s: float = 15.0) -> dict:
    """SIGTERM the running agent of ``name`` and wait (deadline) for it to exit."""
    st = read_status(state_dir, name)
    pid = int(st.get("pid", 0))
    if not st["alive"]:
        return {"host": name, "stopped": False, "note": "not running"}
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while _alive(pid):
        if time.monotonic() >= deadline:
            os.kill(pid, signal.SIGKILL)
            return {"host": name, "stopped": True, "note": f"killed after {timeout_s:g} s"}
        time.sleep(0.05)
    return {"host": name, "stopped": True, "pid": pid}

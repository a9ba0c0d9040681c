"""``flock run``: the whole emulated rig on this host, one process per part, and a run folder.

Processes (all started by this supervisor, each in its own session so that a Ctrl-C in the
terminal reaches only the supervisor, which then stops everything in order; each also gets
SIGTERM from the kernel if the supervisor itself dies, so nothing outlives it):

1. the world (``flock world``): N emulated BOLTs behind spherov2's TCP protocol;
2. the camera (``flock run-camera``, :mod:`deploy.run.camera`): the simulated overhead camera,
   rendering world snapshots to raw frames;
3. the administrator (``flock run-admin``, :mod:`deploy.run.admin`): vision, tracking,
   panoramas, publishing, the run log, the video and the recorded frames;
4. N workers (``flock worker``): the model, spherov2's BOLT client, the stop rules.

The first three start together (the administrator is told the world's and the camera's
endpoints on its stdin once they are ready); the workers start once the administrator's
sockets are bound, while it warms vision up.

The administrator's two planes are CURVE servers even on loopback, with keys made for this
run only (:func:`deploy.keys.make_run_keys`: a 0700 directory, 0600 secrets, removed at the
end): it takes orders only from the workers this supervisor started, never from another
local process. A worker the administrator finds hung is killed by this supervisor, which
kills only its own child of that robot (the administrator asks with a ``kill`` line naming
the robot); no pid from any message is ever signalled. A worker that died (killed or not)
leaves its robot's link up, as BlueZ does for a dead client: the supervisor releases that
robot at the world's emulated Bluetooth stack, so it stops.

Shutdown (the end of the run, Ctrl-C, SIGTERM, or a failure), every step with a deadline:
the administrator sends every robot STOP and waits for the acknowledgements, lets the stops
take effect, logs the final state and exits; then the workers get SIGTERM (each stops its
robot again, says goodbye, closes its link); then the world is asked for its final state and
shut down (the camera is stopped before it); whatever is still alive after its deadline is
killed. Stopping the robots always
comes before stopping any process.

Afterwards the run folder is completed from the log (:mod:`deploy.run.report`): metric time
series, ``summary.json`` (with the run's ``health``), plots, ``README.md``.

Logs: every child logs to its stderr in :mod:`shared.logs`' line format, under the name and
at the level this supervisor gives it in its environment; a thread per child reads those
lines into the run folder's ``run.log`` (a line that is not a record, a traceback say, becomes
a ``STDERR`` record of that process), where this process's own records and progress lines go
too. A child's warnings and errors are shown on the terminal as well.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from deploy.keys import make_run_keys, remove_run_keys, run_client_security
from deploy.processes import ROOT, Child, flock_argv
from deploy.run.config import RunConfig
from deploy.run.log import TEXT_LOG_NAME, TextLog, TextLogHandler, child_line
from deploy.run.report import README_NAME, health_line, write_outputs
from shared.bolt import identity_pattern
from shared.config import dump_toml, to_mapping
from shared.errors import DeadlineError, HardwareError, InputError
from shared.lifetime import child_environment
from shared.logs import LEVEL_ENV, NO_CONSOLE, PROCESS_ENV, levels, set_levels
from shared.priority import check_fifo
from sim.world.client import WorldClient

# flock run's exit statuses (2, a configuration error, is deploy.cli's): see run_command
EXIT_OK, EXIT_FAILED, EXIT_DEGRADED, EXIT_STOPPED = 0, 1, 3, 130

log = logging.getLogger(__name__)


def idle_process(pid: int) -> int:
    """Every thread of process ``pid`` under SCHED_IDLE (threads it starts later inherit it);
    returns how many moved. Lowering a child's policy needs no privilege."""
    moved = 0
    for name in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setscheduler(int(name), os.SCHED_IDLE, os.sched_param(0))
            moved += 1
        except ProcessLookupError:
            continue  # that thread ended meanwhile
    return moved


class Proc:
    """A child process of the run: its stdout read line by line on a thread (JSON lines
    become dicts on :attr:`lines`), its stderr likewise, each line given to ``on_stderr``
    (the run's ``run.log``); ``name`` is the process's name in the log, ``log_level`` the
    level it logs at."""

    def __init__(
        self,
        role: str,
        argv: list[str],
        name: str,
        on_stderr: Callable[[str, str], None],
        robot: int | None = None,
        read_stdout: bool = False,
        nice: int = 0,
        idle: bool = False,
        log_level: int = logging.INFO,
        write_stdin: bool = False,
    ) -> None:
        """``write_stdin``: the child reads what it is told later (:meth:`tell`) on its stdin."""
        self.role, self.argv, self.robot, self.name = role, argv, robot, name

        env = dict(os.environ)
        # SIGTERM when the supervisor dies, and the stand-in's priority: the child sets both
        # itself at its start (shared.lifetime), since code between fork and exec is unsafe
        # in a parent with threads
        env.update(child_environment(os.getpid(), nice, idle))
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        env[PROCESS_ENV], env[LEVEL_ENV] = name, logging.getLevelName(log_level)
        popen = subprocess.Popen(
            argv,
            cwd=ROOT,
            env=env,
            stdin=subprocess.PIPE if write_stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE if read_stdout else subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        self.child = Child(popen, None)
        self.lines: queue.Queue = queue.Queue()
        self._on_stderr = on_stderr
        # a child blocks once its stderr pipe is full: read it from the start, whatever it says
        self._err_reader = threading.Thread(target=self._read_stderr, name=f"{name}-stderr", daemon=True)
        self._err_reader.start()
        self._reader = None
        if read_stdout:
            self._reader = threading.Thread(target=self._read, name=f"{role}-stdout", daemon=True)
            self._reader.start()

    @property
    def pid(self) -> int:
        return self.child.pid

    def alive(self) -> bool:
        return self.child.alive()

    def _read_stderr(self) -> None:
        for raw in self.child.popen.stderr:
            try:
                self._on_stderr(self.name, raw.decode("utf-8", "replace").rstrip("\r\n"))
            except Exception:  # the log must not stop the reading: the child would block
                continue

    def _read(self) -> None:
        for line in self.child.popen.stdout:
            try:
                item = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            if isinstance(item, dict):
                self.lines.put(item)
        self.lines.put({"event": "eof"})

    def tell(self, item: dict) -> None:
        """One JSON line to the child's stdin, then its end (``write_stdin`` children); a child
        that already ended is found by :meth:`wait_event`."""
        stdin = self.child.popen.stdin
        try:
            stdin.write(json.dumps(item).encode("utf-8") + b"\n")
            stdin.close()
        except (BrokenPipeError, ValueError):
            pass

    def wait_event(self, kind: str, timeout_s: float, cancelled: Callable[[], bool] = lambda: False) -> dict:
        """The next line whose ``event`` is ``kind``; DeadlineError after ``timeout_s``,
        HardwareError if the process ends or reports an error first."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or cancelled():
                raise DeadlineError(f"{self.role}: no {kind!r} within {timeout_s:g} s")
            try:
                item = self.lines.get(timeout=min(0.1, remaining))
            except queue.Empty:
                continue
            if item.get("event") == kind:
                return item
            if item.get("event") in ("eof", "error"):
                raise HardwareError(
                    f"{self.role} ended before {kind!r}: {item.get('error', 'exited')} "
                    f"(see {TEXT_LOG_NAME}, process {self.name})"
                )

    def terminate(self, timeout_s: float, grace_s: float = 0.0) -> int:
        """Wait ``grace_s`` for the process to end by itself (it was asked to), then SIGTERM,
        wait ``timeout_s``, then SIGKILL: the exit status."""
        popen = self.child.popen
        if grace_s > 0:
            try:
                popen.wait(grace_s)
            except subprocess.TimeoutExpired:
                pass
        if popen.poll() is None:
            try:
                popen.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        try:
            code = popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            popen.kill()
            code = popen.wait(5.0)
        if self._reader is not None:
            self._reader.join(2.0)  # the pipe is at its end once the process is gone
        if popen.stdout is not None and (self._reader is None or not self._reader.is_alive()):
            popen.stdout.close()
        self._err_reader.join(2.0)
        if not self._err_reader.is_alive():
            popen.stderr.close()
        return code

    def describe(self) -> dict:
        return {
            "role": self.role,
            "pid": self.pid,
            "host": socket.gethostname(),
            "robot": self.robot,
            "argv": self.argv,
        }


class Supervisor:
    """Starts, watches and stops one run's processes (see the module docstring).

    ``out``: the run folder (must not hold a previous run); ``say``: where the terminal's
    text goes (one line per call): progress lines always, other notes at ``console_level``
    and above (a child's at WARNING at least); ``log_level``: the level of ``run.log``, this
    process's and every child's."""

    def __init__(
        self,
        cfg: RunConfig,
        out: Path,
        say: Callable[[str], None] = print,
        console_level: int = logging.INFO,
        log_level: int = logging.INFO,
    ) -> None:
        self.cfg, self.out, self.say = cfg, Path(out), say
        self.console_level, self.log_level = console_level, log_level
        self.text_log: TextLog | None = None
        self._stop = threading.Event()
        self.stop_reason = ""
        self.procs: list[Proc] = []
        self.world: Proc | None = None
        self.camera: Proc | None = None
        self.admin: Proc | None = None
        self.workers: dict[int, Proc] = {}
        self.world_final: dict | None = None
        self.exit_codes: dict[str, int] = {}
        self.events: list[dict] = []
        self.keys_dir: Path | None = None
        self._released: set[int] = set()  # robots whose dead worker's link was released

    def request_stop(self, reason: str) -> None:
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    # -- the terminal and run.log ----------------------------------------------------------

    def _note(self, level: int, text: str) -> None:
        """A note of this process: in run.log, and on the terminal at ``console_level``."""
        log.log(level, text, extra=NO_CONSOLE)
        if level >= self.console_level:
            self.say(text)

    def _progress_line(self, text: str) -> None:
        """A progress line: always on the terminal, in run.log at INFO."""
        log.info(text, extra=NO_CONSOLE)
        self.say(text)

    def _child_line(self, name: str, line: str) -> None:
        """One line of child ``name``'s stderr, into run.log; its warnings to the terminal."""
        child_line(self.text_log, self.say, self.console_level, name, line)

    # -- start --------------------------------------------------------------------------------

    def _prepare(self) -> Path:
        if self.cfg.run.loop_fifo_priority:
            check_fifo(self.cfg.run.loop_fifo_priority, "run.loop_fifo_priority")
        if self.out.exists() and any(self.out.iterdir()):
            raise InputError(f"--out {self.out}: not empty (a run folder holds one run)")
        (self.out / "workers").mkdir(parents=True, exist_ok=True)
        self._open_log()
        path = self.out / "config.toml"
        try:
            path.write_text(self.cfg.to_toml(), encoding="utf-8")
        except BaseException:
            self._close_log()
            raise
        return path

    def _open_log(self) -> None:
        """run.log, with this process's records (from any module) in it until :meth:`_close_log`."""
        self.text_log = TextLog(self.out / TEXT_LOG_NAME)
        self._log_handler = TextLogHandler(self.text_log, "supervisor", self.log_level)
        root = logging.getLogger()
        self._levels = levels()
        set_levels(min(logging.getLogger("deploy").getEffectiveLevel(), self.log_level))
        root.addHandler(self._log_handler)
        log.info(
            "flock run: %d robots, %s clock, %g s of scene time, frame period %g s; folder %s",
            self.cfg.run.robots,
            self.cfg.run.clock,
            self.cfg.run.duration_s,
            self.cfg.run.frame_period_s,
            self.out,
            extra=NO_CONSOLE,
        )

    def _close_log(self) -> None:
        if self.text_log is None:
            return
        root = logging.getLogger()
        root.removeHandler(self._log_handler)
        set_levels(self._levels)
        self.text_log.close()
        self.text_log = None  # a child's line after this is dropped, not said to a closed terminal

    def _start(self, config: Path) -> None:
        cfg = self.cfg
        # world_idle takes effect once every worker is ready (_watch): at SCHED_IDLE from the
        # start, the world got no CPU while ten workers imported and compiled, its BOLTs
        # answered nobody, and workers gave up connecting (3 of 30 benchmark runs, measured)
        self.world = self._spawn(
            "world", flock_argv("world", "--config", str(config)), read_stdout=True, nice=cfg.run.world_nice
        )
        # the camera draws the snapshots the administrator sends it and needs nothing of the
        # world's: both start together (each takes a second or so to import and warm up)
        self.camera = self._spawn("camera", flock_argv("run-camera", str(self.out)), read_stdout=True)
        # the administrator imports meanwhile, and is told both endpoints on its stdin
        self.keys_dir = make_run_keys(list(range(cfg.run.robots)))
        self.admin = self._spawn(
            "administrator",
            flock_argv("run-admin", str(self.out), "--endpoints-on-stdin", "--keys", str(self.keys_dir)),
            read_stdout=True,
            write_stdin=True,
        )
        info = self.world.wait_event("ready", 60, self._stop.is_set)
        self.world_info = info
        camera = self.camera.wait_event("ready", 600, self._stop.is_set)
        self.admin.tell({"world_control": info["control"], "camera": camera["endpoint"]})
        # The administrator's sockets are bound before it warms vision up: the workers start
        # then, and connect their robots meanwhile (their HELLOs wait in the sockets).
        endpoints = self.admin.wait_event("warming", 120, self._stop.is_set)
        self._note(logging.INFO, "administrator: compiling vision's kernels (cached after the first run), warming up")
        self._note(
            logging.INFO,
            f"world pid {self.world.pid}, administrator pid {self.admin.pid}; starting {cfg.run.robots} workers",
        )
        self._start_workers(info, endpoints)
        # a deadline, not an estimate: the first run on a new machine compiles everything
        self.admin.wait_event("ready", 900, self._stop.is_set)
        live = self.out / "live.json"
        if live.exists():
            self._note(logging.INFO, f"live view: {json.loads(live.read_text(encoding='utf-8'))['url']}")

    def _start_workers(self, info: dict, endpoints: dict) -> None:
        """One worker per robot, on the world's robots (``info``, the world's ready line) and
        the administrator's sockets (``endpoints``: ``control``, ``data``)."""
        cfg = self.cfg
        link = f"tcp://{info['tcp_host']}:{info['tcp_port']}"
        for r in range(cfg.run.robots):
            if self._stop.is_set():
                return
            wcfg = self._worker_config(r)
            path = self.out / "workers" / f"robot-{r:02d}.toml"
            path.write_text(dump_toml({"worker": to_mapping(wcfg)}), encoding="utf-8")
            argv = flock_argv(
                "worker",
                "--config",
                str(path),
                "--robot",
                str(r),
                "--control",
                endpoints["control"],
                "--data",
                endpoints["data"],
                "--link",
                link,
                "--name",
                info["names"][r],
                "--bt-adapter",
                f"world-{info['tcp_port']}",
            )
            self.workers[r] = self._spawn(f"worker-{r:02d}", argv, robot=r, role="worker")
        self._write_processes()

    def _worker_config(self, robot: int):
        """The template ``[worker]`` with this robot's identity pattern from the run's palette
        (the palette vision identifies it by)."""
        w = self.cfg.worker
        ident = identity_pattern(robot, self.cfg.admin.palette)
        # the template's matrix region stays (which half faces back depends on the robot)
        identity = dataclasses.replace(
            w.link.identity, front=ident.front, back=ident.back, matrix_level=ident.matrix_level
        )
        security = run_client_security(self.keys_dir, robot) if self.keys_dir is not None else w.security
        return dataclasses.replace(
            w,
            robot=robot,
            link=dataclasses.replace(w.link, identity=identity),
            fifo_priority=self.cfg.run.loop_fifo_priority or w.fifo_priority,
            security=security,
        )

    def _spawn(
        self,
        name: str,
        argv: list[str],
        robot: int | None = None,
        role: str | None = None,
        read_stdout: bool = False,
        nice: int = 0,
        idle: bool = False,
        write_stdin: bool = False,
    ) -> Proc:
        proc = Proc(
            role or name, argv, name, self._child_line, robot, read_stdout, nice, idle, self.log_level, write_stdin
        )
        self.procs.append(proc)
        self._note(logging.DEBUG, f"started {name}: pid {proc.pid}")
        return proc

    def _write_processes(self) -> None:
        rows = [
            {"role": "supervisor", "pid": os.getpid(), "host": socket.gethostname(), "robot": None, "argv": sys.argv}
        ] + [p.describe() for p in self.procs]
        tmp = self.out / "processes.json.tmp"
        tmp.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
        tmp.replace(self.out / "processes.json")

    # -- watch --------------------------------------------------------------------------------

    def _watch(self) -> None:
        while not self._stop.is_set():
            try:
                item = self.admin.lines.get(timeout=0.2)
            except queue.Empty:
                item = None
            self._release_dead_workers()
            if item is None:
                for proc, what in ((self.admin, "administrator"), (self.camera, "camera"), (self.world, "world")):
                    if proc is not None and not proc.alive():
                        self.request_stop(f"{what} exited")
                continue
            kind = item.get("event")
            if kind == "progress":
                self._progress_line(
                    f"frame {item['frame'] + 1:>6}  t {item['scene_s']:6.1f}/{item['duration_s']:g} s  "
                    f"P {item['P']:.2f}  M {item['M']:.2f}  O {item['O']:.2f}  {item['fps']:5.1f} fps  "
                    f"drops: stale {item['stale_dropped']} invalid {item['invalid_dropped']} "
                    f"vision {item['vision_dropped']}"
                    + (f" skipped {item['skipped']}" if item["skipped"] else "")
                    + (f"  inactive {item['inactive']}" if item["inactive"] else "")
                )
            elif kind == "started":
                if self.cfg.run.world_idle and self.world is not None and self.world.alive():
                    idle_process(self.world.pid)
            elif kind in ("lost", "returned", "bye"):
                self.events.append(item)
                self._note(
                    logging.INFO if kind == "bye" else logging.WARNING, f"worker of robot {item['robot']}: {kind}"
                )
            elif kind == "kill":
                self.events.append({**item, "killed": self._kill_worker(item.get("robot"))})
            elif kind == "flapping":
                self.events.append(item)
                self._note(logging.WARNING, f"worker of robot {item.get('robot')} flapping: {item.get('detail')}")
            elif kind == "error":
                self._note(logging.ERROR, f"administrator error: {item.get('error')}")
                self.request_stop("administrator error")
            elif kind in ("end", "eof"):
                self.request_stop(self.stop_reason or item.get("reason") or "done")

    def _release_dead_workers(self) -> None:
        """A worker that died (killed, crashed) leaves its link up, as BlueZ does for a dead
        client, and its BOLT keeps its last command: release the robot at the (emulated)
        Bluetooth stack, once per death, so it stops."""
        for robot, w in self.workers.items():
            if robot in self._released or w.alive():
                continue
            self._released.add(robot)

            try:
                with WorldClient(self.world_info["control"], timeout_s=2.0) as wc:
                    was = wc.disconnect(robot=robot, timeout_s=2.0).get("was")
                self.events.append({"event": "released", "robot": robot, "was": was})
                self._note(logging.WARNING, f"worker of robot {robot} exited; its robot released ({was})")
            except Exception as exc:  # the world is gone or busy: recorded, the run goes on
                self.events.append({"event": "released", "robot": robot, "error": str(exc)})
                self._note(logging.ERROR, f"worker of robot {robot} exited; releasing its robot failed: {exc}")

    def _kill_worker(self, robot) -> bool:
        """SIGKILL this supervisor's own worker process of ``robot`` (the administrator found
        it hung); whether one was killed. Only a child started here can be named."""
        w = self.workers.get(robot) if isinstance(robot, int) and not isinstance(robot, bool) else None
        if w is None or not w.alive():
            return False
        w.child.popen.kill()
        try:
            w.child.popen.wait(2.0)
        except subprocess.TimeoutExpired:  # released once it is reaped (_watch)
            return True
        self._note(logging.WARNING, f"worker of robot {robot}: hung, killed (pid {w.pid})")
        self._release_dead_workers()
        return True

    # -- stop ---------------------------------------------------------------------------------

    def _shutdown(self) -> None:
        """Robots first, then processes; every step bounded."""
        r = self.cfg.run
        if self.admin is not None:
            if self.admin.alive():
                os.kill(self.admin.pid, signal.SIGTERM)  # it stops every robot, then exits
            # it was just asked: give it its own shutdown's time before a second signal
            self.exit_codes["administrator"] = self.admin.terminate(2.0, grace_s=r.stop_timeout_s + 20.0)
            self._note(logging.DEBUG, f"administrator exited: {self.exit_codes['administrator']}")
        for w in self.workers.values():
            if w.alive():
                try:
                    os.kill(w.pid, signal.SIGTERM)  # each stops its robot and says goodbye
                except ProcessLookupError:
                    pass
        for robot, w in self.workers.items():
            self.exit_codes[f"worker-{robot:02d}"] = w.terminate(2.0, grace_s=r.stop_timeout_s)
            self._note(logging.DEBUG, f"worker of robot {robot} exited: {self.exit_codes[f'worker-{robot:02d}']}")
        if self.camera is not None:
            self.exit_codes["camera"] = self.camera.terminate(2.0, grace_s=5.0)  # the administrator told it to stop
            self._note(logging.DEBUG, f"camera exited: {self.exit_codes['camera']}")
        if self.world is not None:
            asked = False
            if self.world.alive():
                self.world_final = self._world_final()
                asked = "error" not in (self.world_final or {"error": ""})
            self.exit_codes["world"] = self.world.terminate(r.stop_timeout_s, grace_s=5.0 if asked else 0.0)
            self._note(logging.DEBUG, f"world exited: {self.exit_codes['world']}")
        for p in self.procs:  # belt and braces: nothing outlives the run
            if p.alive():
                p.terminate(1.0)
        if self.keys_dir is not None:  # every process that read them has ended
            remove_run_keys(self.keys_dir)

    def _world_final(self) -> dict | None:
        """The world's state after every worker left (their links dropped: every BOLT
        stopped), then ask it to shut down."""
        try:
            with WorldClient(self.world_info["control"], timeout_s=5) as wc:
                state = wc.state()
                wc.shutdown(timeout_s=5)
                return state
        except Exception as exc:  # a world that does not answer is killed by terminate()
            return {"error": str(exc)}

    # -- all ----------------------------------------------------------------------------------

    def run(self) -> dict:
        """Run, stop, complete the folder; returns the summary."""
        config = self._prepare()
        t0 = time.monotonic()
        try:
            try:
                self._start(config)
                if not self._stop.is_set():
                    self._watch()
            except (DeadlineError, HardwareError) as exc:
                if not self._stop.is_set():
                    self.request_stop(f"error: {exc}")
                    self._note(logging.ERROR, f"flock run: {exc}")
        finally:
            try:
                if self.procs and not (self.out / "processes.json").exists():
                    self._write_processes()
                self._shutdown()
            except BaseException:
                log.exception("shutdown failed", extra=NO_CONSOLE)
                self._close_log()
                raise
        try:
            wall = time.monotonic() - t0
            log.info(
                "stopped (%s) after %.1f s; exit codes %s", self.stop_reason, wall, self.exit_codes, extra=NO_CONSOLE
            )
            extra = {
                "stop_reason": self.stop_reason,
                "wall_s": wall,
                "exit_codes": self.exit_codes,
                "world_after_workers": _robots_brief(self.world_final),
            }
            summary = write_outputs(self.out, self.cfg, extra)
            health = summary.get("health") or {}
            for reason in health.get("degraded", []):
                log.warning("degraded: %s", reason, extra=NO_CONSOLE)
            log.info(health_line(health), extra=NO_CONSOLE)
            return summary
        finally:
            self._close_log()


def _robots_brief(state: dict | None) -> list | dict | None:
    if not state or "robots" not in state:
        return state
    return [
        {
            "connected": x["connected"],
            "speed": x["drive"]["speed"],
            "last_received_speed": None if x["last_received"] is None else x["last_received"]["speed"],
        }
        for x in state["robots"]
    ]


def run_command(cfg: RunConfig, out: Path, verbosity: int = 0) -> int:
    """``flock run``: SIGINT/SIGTERM stop the run cleanly; the summary's main figures and the
    run's health are printed at the end, then the folder and its main files. ``verbosity``
    (``flock -v``: 1, ``-q``: -1): the terminal's notes from debug (1) to warnings (-1),
    run.log's records from debug (1) or info. Exit status: :func:`exit_status`."""

    def say(text: str) -> None:
        print(text, flush=True)

    console = logging.DEBUG if verbosity > 0 else logging.INFO if verbosity == 0 else logging.WARNING
    sup = Supervisor(cfg, out, say, console_level=console, log_level=logging.DEBUG if verbosity > 0 else logging.INFO)
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda s, _f: sup.request_stop(signal.Signals(s).name))
    try:
        summary = sup.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    lat = summary.get("latency_ms", {})
    delay = summary.get("effective_delay", {})
    print(
        f"{summary.get('phase')}: P {summary.get('P', float('nan')):.3f}  M {summary.get('M', float('nan')):.3f}  "
        f"O {summary.get('O', float('nan')):.3f}  collisions {summary.get('collisions', float('nan')):.3f}  "
        f"frames {summary.get('frames')}  latency p50 {lat.get('p50', float('nan')):.2f} ms "
        f"p99 {lat.get('p99', float('nan')):.2f} ms  effective delay {delay.get('measured_s', float('nan')):.3f} s"
    )
    print(health_line(summary.get("health")))
    code = exit_status(summary, sup.stop_reason)
    main = [
        n
        for n in (
            "summary.json",
            TEXT_LOG_NAME,
            "trajectories.parquet",
            "timeseries.csv",
            "metrics.png",
            "video.avi",
            "video.mp4",
            README_NAME,
        )
        if (Path(out) / n).exists()
    ]
    print(
        f"run folder: {out}  (stopped: {summary.get('stop_reason')}; exit {code}): {', '.join(main)}"
        + (f" ({README_NAME} says what each file is)" if README_NAME in main else "")
    )
    return code


def exit_status(summary: dict, stop_reason: str) -> int:
    """``flock run``'s exit status for ``summary`` (``flock run --help`` lists them):
    :data:`EXIT_OK` when the run completed, every robot was confirmed stopped and its health
    is ok; :data:`EXIT_DEGRADED` when the same holds but the run is degraded (``health``
    ``degraded``); :data:`EXIT_STOPPED` when a SIGINT/SIGTERM or the live page's stop-all
    ended it early with every robot stopped; :data:`EXIT_FAILED` otherwise (a part failed,
    or a robot was not confirmed stopped). 2 is a configuration error (:mod:`deploy.cli`)."""
    if not summary.get("all_stopped"):
        return EXIT_FAILED
    if summary.get("complete"):
        return EXIT_DEGRADED if (summary.get("health") or {}).get("degraded") else EXIT_OK
    # an operator's stop (Ctrl-C, SIGTERM, the live page's stop-all) is not a failure
    return EXIT_STOPPED if stop_reason in ("SIGINT", "SIGTERM") or stop_reason.startswith("stop-all") else EXIT_FAILED

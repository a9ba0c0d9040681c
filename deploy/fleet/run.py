"""``flock run --fleet FLEET --source SPEC``: one run on a fleet's robots, into the run folder
``flock run`` writes on the emulated rig.

Run it on the fleet's administrator host (the camera machine). Steps, each with a deadline:

1. the folder: ``run.log`` (this process's records, the administrator's and every worker's,
   copied from its host as they are written: :mod:`deploy.fleet.workerlogs`), the run's copy
   of the fleet (``fleet.toml``: no administrator command, absolute key paths, the run's gains)
   and ``config.toml`` (``[run] fleet = "fleet.toml"``: ``flock run --config`` and ``flock
   replay`` read it back);
2. the host agents (``deploy up`` of that copy: each starts its robots' workers);
3. the administrator (``flock loop admin fleet.toml --source SPEC --out DIR``,
   :mod:`deploy.fleet.admin` with :mod:`deploy.fleet.record`): vision, panoramas, the log, the
   recorded frames, the video; the run's ``duration_s`` counts from the moment every worker is
   ready; it stops every robot (STOP, acknowledged) before it exits. ``processes.json`` lists
   it, this process, every host agent and worker (host, pid, robot);
4. at the end, Ctrl-C, SIGTERM or a failure: the administrator is asked to stop (SIGTERM),
   then ``deploy down`` (every worker stops its robot), then the folder is completed from the
   log (:func:`deploy.run.report.write_outputs`: summary with the run's health and what exists
   only on one rig, tables, figures, ``README.md``).

A SIGKILLed administrator leaves a log that reads to its last complete record (one
``os.write`` per record); the folder is completed from it all the same (``complete`` false).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from deploy.fleet.host import worker_config
from deploy.fleet.plan import Fleet, dump_fleet, load_fleet, plan
from deploy.fleet.remote import fleet_op
from deploy.fleet.workerlogs import WorkerLogs
from deploy.processes import flock_argv
from deploy.run.config import RunConfig
from deploy.run.log import TEXT_LOG_NAME, TextLog, TextLogHandler, child_line
from deploy.run.report import README_NAME, health_line, write_outputs
from deploy.run.supervisor import EXIT_FAILED, Proc, exit_status
from shared.config import dump_toml
from shared.errors import DeadlineError, HardwareError, InputError
from shared.logs import NO_CONSOLE, levels, set_levels
from sim.world.client import WorldClient

FLEET_NAME = "fleet.toml"
CONFIG_NAME = "config.toml"

log = logging.getLogger(__name__)


def run_fleet_copy(fleet: Fleet, path: Path, cfg: RunConfig) -> Path:
    """The run's fleet at ``path``: no administrator command (the run starts its own),
    absolute key paths (it lives in the run folder), the run's gains and live view (``cfg.live``:
    the run's ``[live]``, or the fleet's with its token file's path made absolute)."""
    copy = dataclasses.replace(
        fleet,
        administrator=dataclasses.replace(fleet.administrator, command=()),
        security=dataclasses.replace(fleet.security, keys=str(fleet.keys_dir.resolve())),
        live=cfg.live,
        loop=cfg.loop,
    )
    path.write_text(dump_fleet(copy), encoding="utf-8")
    return path


def write_worker_configs(fleet: Fleet, folder: Path) -> None:
    """``folder/robot-NN.toml`` (``NN``: the robot's place in the fleet file): the ``[worker]``
    table its host agent starts it with (:func:`deploy.fleet.host.worker_config`, keys in
    the host's state directory)."""
    folder.mkdir(parents=True, exist_ok=True)
    for place in plan(fleet).placements:
        keys = Path(fleet.host(place.host).state_dir) / "keys"
        (folder / f"robot-{place.index:02d}.toml").write_text(
            dump_toml(worker_config(fleet, place, keys)), encoding="utf-8"
        )


class FleetSupervisor:
    """One run on a fleet (see the module docstring). ``cfg``: the run's configuration
    resolved on the fleet (:func:`deploy.run.config.resolve_fleet`); ``fleet``: the lab's
    fleet (:class:`deploy.fleet.plan.Fleet`); ``world_control``/``world_poses``: an emulated world's endpoints
    (``source = "world"``), or ``None``."""

    def __init__(
        self,
        cfg: RunConfig,
        out: Path,
        fleet: Fleet,
        world_control: str | None = None,
        world_poses: str | None = None,
        say=print,
        console_level: int = logging.INFO,
        log_level: int = logging.INFO,
        start_agents: bool = True,
        extra: dict | None = None,
    ) -> None:
        """``start_agents``: ``deploy up`` before the run and ``down`` after it (a campaign
        whose agents run across its runs says False); ``extra``: keys added to the summary."""
        self.start_agents, self.extra = start_agents, dict(extra or {})
        self.stop_acked: list[int] | None = None  # fleet ids that acknowledged the final STOP
        self.cfg, self.out, self.fleet = cfg, Path(out), fleet
        self.world_control, self.world_poses = world_control, world_poses
        self.say, self.console_level, self.log_level = say, console_level, log_level
        self.text_log: TextLog | None = None
        self._stop = threading.Event()
        self.stop_reason = ""
        self.admin: Proc | None = None
        self.hosts: list[dict] = []  # the agents' status while the run went on
        self.exit_codes: dict[str, int] = {}
        self.events: list[dict] = []
        self.started: list[dict] = []
        self.worker_logs: WorkerLogs | None = None  # the workers' lines into run.log
        self.worker_log_report: dict | None = None

    def request_stop(self, reason: str) -> None:
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    def _note(self, level: int, text: str) -> None:
        log.log(level, text, extra=NO_CONSOLE)
        if level >= self.console_level:
            self.say(text)

    def _child_line(self, name: str, line: str) -> None:
        child_line(self.text_log, self.say, self.console_level, name, line)

    # -- the folder -----------------------------------------------------------------------

    def _prepare(self) -> Path:
        if self.out.exists() and any(self.out.iterdir()):
            raise InputError(f"--out {self.out}: not empty (a run folder holds one run)")
        self.out.mkdir(parents=True, exist_ok=True)
        self.text_log = TextLog(self.out / TEXT_LOG_NAME)
        self._handler = TextLogHandler(self.text_log, "supervisor", self.log_level)
        self._levels = levels()
        set_levels(min(logging.getLogger("deploy").getEffectiveLevel(), self.log_level))
        logging.getLogger().addHandler(self._handler)
        r = self.cfg.run
        log.info(
            "flock run --fleet (fleet %s): %d robots, source %s, %g s from every worker ready; folder %s",
            self.fleet.name,
            r.robots,
            r.source,
            r.duration_s,
            self.out,
            extra=NO_CONSOLE,
        )
        fleet_file = run_fleet_copy(self.fleet, self.out / FLEET_NAME, self.cfg)
        write_worker_configs(load_fleet(fleet_file), self.out / "workers")
        cfg = dataclasses.replace(self.cfg, run=dataclasses.replace(self.cfg.run, fleet=FLEET_NAME))
        (self.out / CONFIG_NAME).write_text(cfg.to_toml(), encoding="utf-8")
        return fleet_file

    def _close_log(self) -> None:
        if self.text_log is None:
            return
        logging.getLogger().removeHandler(self._handler)
        set_levels(self._levels)
        self.text_log.close()
        self.text_log = None

    # -- start, watch, stop ---------------------------------------------------------------

    def _start(self, fleet_file: Path) -> None:
        fleet = load_fleet(fleet_file)
        self.worker_logs = WorkerLogs(fleet, self._child_line)
        self.worker_logs.mark()  # before any worker of this run writes a line
        self.worker_logs.start()
        if self.start_agents:
            self.started = fleet_op(fleet, fleet_file, "up")
            bad = [h for h in self.started if "error" in h]
            if bad:
                raise HardwareError(f"deploy up: host {bad[0]['host']}: {bad[0]['error']}")
            self._note(logging.INFO, f"host agents up: {', '.join(h['host'] for h in self.started)}")
        argv = flock_argv("loop", "admin", str(fleet_file), "--source", self.cfg.run.source, "--out", str(self.out))
        if self.world_control:
            argv += ["--world-control", self.world_control]
        if self.world_poses:
            argv += ["--world-poses", self.world_poses]
        self.admin = Proc(
            "administrator", argv, "administrator", self._child_line, read_stdout=True, log_level=self.log_level
        )
        self._note(logging.DEBUG, f"started the administrator: pid {self.admin.pid}")
        ready = self.admin.wait_event("ready", 600, self._stop.is_set)
        if ready.get("live"):
            self._write_live(ready["live"])
        self.hosts = fleet_op(fleet, fleet_file, "status")
        self._write_processes()

    def _write_live(self, url: str) -> None:
        tmp = self.out / "live.json.tmp"
        tmp.write_text(json.dumps({"url": url, "pid": self.admin.pid}) + "\n", encoding="utf-8")
        tmp.replace(self.out / "live.json")
        self._note(logging.INFO, f"live view: {url}")

    def _write_processes(self) -> None:
        rows = [
            {"role": "supervisor", "pid": os.getpid(), "host": socket.gethostname(), "robot": None, "argv": sys.argv}
        ]
        if self.admin is not None:
            rows.append(self.admin.describe())
        index = {rid: i for i, rid in enumerate(load_fleet(self.out / FLEET_NAME).robot_ids)}
        for h in self.hosts:
            rows.append({"role": "host-agent", "pid": h.get("pid"), "host": h.get("host"), "robot": None})
            for w in h.get("workers", []):
                rows.append(
                    {
                        "role": "worker",
                        "pid": w.get("pid"),
                        "host": h.get("host"),
                        "robot": index.get(w.get("robot")),  # the log's robot (fleet order)
                        "robot_id": w.get("robot"),
                        "adapter": w.get("adapter"),
                        "name": w.get("name"),
                    }
                )
        tmp = self.out / "processes.json.tmp"
        tmp.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
        tmp.replace(self.out / "processes.json")

    def _watch(self) -> None:
        while not self._stop.is_set():
            try:
                item = self.admin.lines.get(timeout=0.2)
            except queue.Empty:
                if not self.admin.alive():
                    self.request_stop("administrator exited")
                continue
            kind = item.get("event")
            if kind == "progress":
                self.say(
                    f"frame {item['frame'] + 1:>6}  t {item['scene_s']:6.1f}/{item['duration_s']:g} s"
                    + ("" if item.get("ready") else " (workers not all ready)")
                    + f"  P {item['P']:.2f}  M {item['M']:.2f}  O {item['O']:.2f}  {item['fps']:5.1f} fps  "
                    f"seen {item['seen']}  drops: stale {item['stale_dropped']} invalid {item['invalid_dropped']} "
                    f"vision {item['vision_dropped']}" + (f" skipped {item['skipped']}" if item["skipped"] else "")
                )
            elif kind in ("lost", "returned", "bye", "flapping", "host-lost", "host-up"):
                self.events.append(item)
                self._note(logging.WARNING if kind != "bye" else logging.INFO, f"{kind}: {json.dumps(item)}")
            elif kind == "stopped":
                self.stop_acked = sorted(item.get("acked", []))
            elif kind == "end":
                self.request_stop(self.stop_reason or item.get("reason") or "done")
            elif kind == "eof":
                self.request_stop("administrator exited")

    def _shutdown(self, fleet_file: Path | None) -> None:
        if self.admin is not None:
            if self.admin.alive():
                os.kill(self.admin.pid, signal.SIGTERM)  # it stops every robot, then exits
            self.exit_codes["administrator"] = self.admin.terminate(2.0, grace_s=self.cfg.run.stop_timeout_s + 30.0)
            while True:  # what it said after the watch ended: which robots acknowledged STOP
                try:
                    item = self.admin.lines.get_nowait()
                except queue.Empty:
                    break
                if item.get("event") == "stopped":
                    self.stop_acked = sorted(item.get("acked", []))
        if fleet_file is not None and self.start_agents and self.started:
            down = fleet_op(load_fleet(fleet_file), fleet_file, "down")
            for h in down:
                if "error" in h:
                    self._note(logging.ERROR, f"deploy down: host {h['host']}: {h['error']}")
        if self.worker_logs is not None:  # after down: the workers' last lines (their robots stopped)
            self.worker_log_report = self.worker_logs.stop()
            for host, why in self.worker_log_report["errors"].items():
                self._note(logging.WARNING, f"host {host}: its workers' lines are not in run.log ({why})")

    def _world_after(self) -> list | dict | None:
        """An emulated world's BOLTs once every worker left: each one's speed."""
        if not self.world_control:
            return None
        try:
            with WorldClient(self.world_control, timeout_s=5) as wc:
                state = wc.state()
        except Exception as exc:  # recorded; the summary then relies on the STOP acknowledgements
            return {"error": str(exc)}
        n = self.cfg.run.robots
        return [
            {
                "connected": x["connected"],
                "speed": x["drive"]["speed"],
                "last_received_speed": None if x["last_received"] is None else x["last_received"]["speed"],
            }
            for x in state["robots"][:n]
        ]

    def run(self) -> dict:
        fleet_file = None
        t0 = time.monotonic()
        try:
            fleet_file = self._prepare()
            try:
                self._start(fleet_file)
                if not self._stop.is_set():
                    self._watch()
            except (DeadlineError, HardwareError) as exc:
                self.request_stop(f"error: {exc}")
                self._note(logging.ERROR, f"flock run --fleet: {exc}")
            finally:
                try:
                    self._shutdown(fleet_file)
                    if self.admin is not None or self.hosts:
                        self._write_processes()
                except BaseException:
                    log.exception("shutdown failed", extra=NO_CONSOLE)
                    raise
            wall = time.monotonic() - t0
            extra = {
                "stop_reason": self.stop_reason,
                "wall_s": wall,
                "exit_codes": self.exit_codes,
                "hosts": [
                    {"host": h.get("host"), "pid": h.get("pid"), "workers": len(h.get("workers", []))}
                    for h in self.hosts
                ],
                "world_after_workers": self._world_after(),
                "fleet_events": self.events,
                "stop_acked": self.stop_acked,
                "worker_logs": self.worker_log_report,
                **self.extra,
            }
            summary = write_outputs(self.out, self.cfg, extra)
            log.info(health_line(summary.get("health")), extra=NO_CONSOLE)
            return summary
        finally:
            self._close_log()


def run_fleet_command(
    cfg: RunConfig,
    out: Path,
    fleet: Fleet,
    world_control: str | None = None,
    world_poses: str | None = None,
    verbosity: int = 0,
) -> int:
    """``flock run --fleet``: as ``flock run`` (the same exit statuses, the same last lines)."""

    def say(text: str) -> None:
        print(text, flush=True)

    console = logging.DEBUG if verbosity > 0 else logging.INFO if verbosity == 0 else logging.WARNING
    sup = FleetSupervisor(
        cfg,
        out,
        fleet,
        world_control,
        world_poses,
        say,
        console_level=console,
        log_level=logging.DEBUG if verbosity > 0 else logging.INFO,
    )
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda s, _f: sup.request_stop(signal.Signals(s).name))
    try:
        summary = sup.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(
        f"{summary.get('phase')}: P {summary.get('P', float('nan')):.3f}  M {summary.get('M', float('nan')):.3f}  "
        f"O {summary.get('O', float('nan')):.3f}  frames {summary.get('frames')}  "
        f"latency p50 {summary.get('latency_ms', {}).get('p50', float('nan')):.2f} ms"
    )
    print(health_line(summary.get("health")))
    code = exit_status(summary, sup.stop_reason) if summary else EXIT_FAILED
    print(
        f"run folder: {out}  (stopped: {summary.get('stop_reason')}; exit {code}; {README_NAME} says what each file is)"
    )
    return code

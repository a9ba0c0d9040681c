"""A calibration's run folder: ``flock calibrate delay|yaw --out DIR`` (``colours
--run-folder DIR``) writes the files a run
writes on the same rig, plus the calibration's report, so that a calibration on the emulated
rig (``--sim``) and one on a fleet's robots (``--fleet FLEET --source SPEC``) compare file
by file.

The writers are the run's (:mod:`deploy.run.log`, :mod:`deploy.run.outputs`, the frame
records of :mod:`deploy.fleet.record`): ``log.bin`` (a start record naming the rig and the
calibration, one frame record per frame vision saw: seen poses, true poses where the world
tells them, no panoramas; an event record ``command`` per target handed to a robot link, with
``heading_deg`` and ``speed``; the end record), ``camera/`` (every ``record_every``-th raw
frame, for ``flock replay``), ``video.avi``, ``run.log``, ``config.toml`` (and on a fleet its
copy, ``fleet.toml``), ``processes.json``; once the calibration ends, ``summary.json``, the
tables and figures and ``README.md`` (:func:`deploy.run.report.write_outputs`) and
``calibration.json``, the calibration's report. Robot ``i`` of the log is the fleet's robot
``i`` (its place in the fleet file; the robots of other hosts are seen, never commanded), or
the emulated rig's robot ``i``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import socket
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from administrator.calibration import Calibration
from administrator.config import files_beside
from administrator.frames import Frame
from deploy.fleet.record import VIDEO_NAME, seen_in_order, truth_of
from deploy.fleet.run import FLEET_NAME, run_fleet_copy
from deploy.run.config import RunConfig, load_run_config, resolve_fleet
from deploy.run.log import (
    FRAMES_DIR,
    LOG_NAME,
    TEXT_LOG_NAME,
    RunLog,
    TextLog,
    TextLogHandler,
    event_record,
    frame_record,
    start_record,
    state_record,
)
from deploy.run.outputs import Recording, VideoOutput
from deploy.run.report import write_outputs
from shared.config import read_toml
from shared.errors import InputError
from shared.logs import NO_CONSOLE, levels, set_levels

CALIBRATION_NAME = "calibration.json"
CONFIG_NAME = "config.toml"
PROCESSES_NAME = "processes.json"

log = logging.getLogger(__name__)


def fleet_rig_config(fleet, source: str, vision_path: str | Path | None = None) -> RunConfig:
    """The run configuration of a calibration on ``fleet``'s robots with frames from
    ``source``: what ``flock run --fleet`` resolves (the fleet's robots, loop, palette and
    camera placement), vision's ``[admin]`` from ``vision_path`` when given."""
    data: dict = {}
    if vision_path is not None:
        vision = Path(vision_path)
        data["admin"] = files_beside(read_toml(vision, "vision file").get("admin", {}), vision.parent)
    return resolve_fleet(load_run_config({**data, "run": {"source": source, "fleet": FLEET_NAME}}), fleet)


def emulated_recorder(out: str | Path, cfg: RunConfig, what: str) -> RigRecorder:
    """The run folder ``out`` of a calibration on the emulated rig of ``cfg``."""
    return RigRecorder(
        out, cfg, what, {"rig": "emulated"}, list(range(cfg.run.robots)), Calibration(cfg.admin.calibration)
    )


def fleet_recorder(out: str | Path, fleet, source: str, vision_path, what: str, host: str) -> RigRecorder:
    """The run folder ``out`` of a calibration on ``fleet``'s robots of ``host``, seen through
    ``source``: every robot of the fleet in the log (those of other hosts seen, not driven)."""
    cfg = fleet_rig_config(fleet, source, vision_path)
    rig = {
        "rig": "fleet",
        "fleet": fleet.name,
        "source": source,
        "host": host or fleet.administrator.host,
        "robot_ids": list(fleet.robot_ids),
        "names": [x.name for x in fleet.robots],
        "identities": list(fleet.identity_indices),
    }
    return RigRecorder(out, cfg, what, rig, list(fleet.identity_indices), Calibration(cfg.admin.calibration), fleet)


class RigRecorder:
    """Writes one calibration's run folder ``folder`` (see the module docstring), a context
    manager around the calibration: ``cfg`` the run configuration of its rig (recording and
    video settings, placement, vision); ``what`` the calibration (``delay``, ``yaw``); ``rig``
    what the start record says of the rig (``rig``: ``emulated`` or ``fleet``, and names);
    ``identities``: vision's identity of each log robot; ``calibration``: vision's, for the
    video's overlays; ``fleet``: a fleet rig's fleet (its copy is written beside
    ``config.toml``), or ``None``.

    The rig calls :meth:`start` once its links are up, :meth:`frame` per frame and
    :meth:`command` per target; the calibration calls :meth:`finish` with its report. Leaving
    without :meth:`finish` (an error) still ends the log and completes the folder."""

    def __init__(
        self,
        folder: str | Path,
        cfg: RunConfig,
        what: str,
        rig: dict,
        identities: list[int],
        calibration,
        fleet=None,
    ) -> None:
        self.folder, self.cfg, self.what = Path(folder), cfg, what
        self.rig = {**rig, "calibration": what}
        self.identities = list(identities)
        self.n = len(self.identities)
        self.calibration, self.fleet = calibration, fleet
        self.counts: Counter = Counter()
        self.frames = 0
        self.reason = ""
        self.processes: list[dict] = []
        self._last_number: int | None = None
        self._started = self._finished = False
        self._world_state = None  # callable: the emulated world's state answer at the end

    def __enter__(self) -> RigRecorder:
        if self.folder.exists() and any(self.folder.iterdir()):
            raise InputError(f"--out {self.folder}: not empty (a run folder holds one run)")
        self.folder.mkdir(parents=True, exist_ok=True)
        self._es = es = contextlib.ExitStack()
        try:
            if self.fleet is not None:
                run_fleet_copy(self.fleet, self.folder / FLEET_NAME, self.cfg)
            (self.folder / CONFIG_NAME).write_text(self._config_toml(), encoding="utf-8")
            text_log = es.enter_context(TextLog(self.folder / TEXT_LOG_NAME))
            handler = TextLogHandler(text_log, f"calibrate-{self.what}", logging.INFO)
            es.callback(set_levels, levels())
            set_levels(min(logging.getLogger("deploy").getEffectiveLevel(), logging.INFO))
            logging.getLogger().addHandler(handler)
            es.callback(logging.getLogger().removeHandler, handler)
            log.info(
                "flock calibrate %s on the %s rig: %d robots in the log; folder %s",
                self.what,
                self.rig.get("rig"),
                self.n,
                self.folder,
                extra=NO_CONSOLE,
            )
            self.log = es.enter_context(RunLog(self.folder / LOG_NAME))
            r = self.cfg.run
            # realtime: a frame the recorder or the codec cannot take at once is counted, not waited for
            self.recorder = (
                Recording(es, self.folder / FRAMES_DIR, r.record_every, 0.0, layout=r.record_format)
                if r.record_every
                else None
            )
            self.video = (
                VideoOutput(es, self.folder / VIDEO_NAME, self.cfg, self.calibration) if r.video_every else None
            )
        except BaseException:
            es.close()
            raise
        return self

    def _config_toml(self) -> str:
        cfg = self.cfg
        if self.fleet is not None:  # read back through the fleet's copy, as a fleet run's folder
            cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, fleet=FLEET_NAME))
        return cfg.to_toml()

    def start(
        self,
        epoch: int,
        yaw_offset_rad: list[float] | None,
        command_interval_s: float,
        processes: list[dict],
        world_state=None,
    ) -> None:
        """The start record, once the rig's links are up: ``yaw_offset_rad`` the true yaw
        offsets where the world tells them; ``processes``: the rig's processes besides this
        one (role, pid, ...: ``processes.json``); ``world_state``: a callable giving the
        emulated world's ``state`` answer, for the BOLTs' final state."""
        c = self.cfg.admin.calibration
        yaw = list(yaw_offset_rad) if yaw_offset_rad is not None else [float("nan")] * self.n
        self.log.write(
            start_record(
                epoch,
                self.n,
                "realtime",
                self.cfg.run.frame_period_s,
                self.rig,
                yaw[: self.n],
                float("nan"),
                command_interval_s,
                {"metres_per_px": c.metres_per_px, "origin_px": list(c.origin_px), "y_up": c.y_up},
            )
        )
        self._world_state = world_state
        log.info("the rig is up: %s", json.dumps(processes), extra=NO_CONSOLE)
        me = {"role": "calibration", "pid": os.getpid(), "host": socket.gethostname(), "robot": None, "argv": sys.argv}
        self.processes = [me, *processes]
        tmp = self.folder / (PROCESSES_NAME + ".tmp")
        tmp.write_text(json.dumps(self.processes, indent=2) + "\n", encoding="utf-8")
        tmp.replace(self.folder / PROCESSES_NAME)
        self._started = True

    def frame(self, raw: Frame, res, snapshot, times_ns: dict[str, int]) -> None:
        """Log one frame vision saw: ``raw`` the camera's frame, ``res`` vision's result,
        ``snapshot`` the world's snapshot it was drawn from (or ``None``: a real camera);
        ``times_ns``: ``capture``, ``vision0``, ``vision`` (monotonic ns)."""
        if not self._started:
            return
        k = self.frames
        number = int(raw.meta.get("world_frame", raw.frame_id) if snapshot is None else snapshot.frame)
        if self._last_number is not None and number > self._last_number + 1:
            self.counts["skipped"] += number - self._last_number - 1  # frames the rig was too slow for
        self._last_number = number
        scene_ns = int(snapshot.scene_ns) if snapshot is not None else int(round(raw.capture_time_s * 1e9))
        truth = truth_of(snapshot, self.n, number, scene_ns, times_ns.get("capture", 0))
        seen = seen_in_order(res, self.identities)
        if res.dropped is not None:
            self.counts["vision_dropped"] += 1
        rec = frame_record(k, k, truth, times_ns, seen, [], [], None, None, self.n)
        rec["acks"] = []
        self.log.write(rec)
        if self.recorder is not None:
            self.recorder.offer(k, raw.image, scene_ns, raw.pixel_format)
        if self.video is not None:
            self.video.offer(k, raw.image, res, truth.positions, scene_ns, [], [], None, None)
        self.frames += 1

    def command(self, robot: int, heading_deg: int, speed: int | None = None) -> None:
        """Log robot ``robot`` (the log's index) was handed ``heading_deg`` (BOLT degrees) and
        ``speed`` (the BOLT's byte, ``None``: unchanged)."""
        if self._started:
            self.log.write(
                event_record("command", robot, time.monotonic_ns(), None, heading_deg=int(heading_deg), speed=speed)
            )

    def finish(self, report: dict | None, reason: str = "done") -> dict:
        """End the log, close the writers, complete the folder and write ``calibration.json``
        (``report``; ``None`` when the calibration failed). Returns ``summary.json``'s content."""
        if self._finished:
            return {}
        self._finished = True
        self.reason = reason
        final: dict = {}
        if self._world_state is not None:
            try:
                final = self._world_state()
                self.log.write(state_record(time.monotonic_ns(), final))
            except Exception as exc:  # the world is gone: nothing to record
                final = {"error": str(exc)}
        outputs = {
            name: part.thread.report(30.0)
            for name, part in (("recorder", self.recorder), ("video", self.video))
            if part is not None
        }
        self.log.write(
            {
                "k": "end",
                "at_ns": time.monotonic_ns(),
                "reason": reason,
                "counts": dict(self.counts),
                "workers": {},
                "robots_final": [
                    {k: x.get(k) for k in ("connected", "drive", "last_received", "front", "back", "counts")}
                    for x in final.get("robots", [])[: self.n]
                ],
                "world_frame": final.get("frame"),
                "total_contacts": final.get("total_contacts"),
                "outputs": outputs,
            }
        )
        log.info(
            "ended (%s): %d frames logged, counts %s, outputs %s",
            reason,
            self.frames,
            json.dumps(dict(self.counts)),
            json.dumps(outputs),
            extra=NO_CONSOLE,
        )
        self._es.close()
        if report is not None:  # before the folder's README is written, which lists it
            tmp = self.folder / (CALIBRATION_NAME + ".tmp")
            tmp.write_text(json.dumps(report, indent=1, default=_json_default) + "\n", encoding="utf-8")
            tmp.replace(self.folder / CALIBRATION_NAME)
        summary = {}
        if self._started:
            summary = write_outputs(self.folder, self.cfg, {"calibration": self.what, "stop_reason": reason})
        return summary

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._finished:
            self.finish(None, f"error: {exc}" if exc is not None else "done")


def _json_default(obj: object) -> object:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")

"""A fleet run's folder as its administrator writes it: the emulated run's log, recorded
frames and video, fed from the fleet's vision loop.

``flock loop admin FLEET --source SPEC --out DIR`` (what ``flock run --fleet`` starts) writes
into ``DIR`` what ``flock run``'s administrator writes on the emulated rig, with the same
writers: the crash-safe run log (:mod:`deploy.run.log`: one ``os.write`` per record, so a
SIGKILL tears at most the record being written), every ``record_every``-th raw frame for
``flock replay`` and every ``video_every``-th as a video frame with the overlays
(:mod:`deploy.run.outputs`: bounded queues to background threads, a frame that does not fit
at once is counted as skipped, never waited for, so capture is never held up). The supervisor
completes the folder from the log afterwards (:func:`deploy.run.report.write_outputs`).

The log is in the fleet's robot order: row ``i`` of every array is fleet robot ``i`` (its
``[[robots]]`` entry; its id and identity pattern are in the start record), and the workers'
answers and events name robots by that index. What only an emulated world knows is logged
where it is known and NaN where it is not: true poses come from the world's snapshot a frame
was drawn from (``source = "world"``), true yaw offsets and the BOLTs' final state from the
world's control endpoint (``--world-control``); a real camera gives neither.
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from administrator.frames import Frame
from administrator.truth import StepResult
from deploy.run.config import RunConfig
from deploy.run.log import (
    FRAMES_DIR,
    LOG_NAME,
    RunLog,
    end_record,
    event_record,
    frame_record,
    ready_record,
    start_record,
    state_record,
    stop_record,
    world_error_record,
)
from deploy.run.outputs import Recording, VideoOutput
from shared.metrics import milling, polarization
from shared.wire import FrameAck
from sim.world.client import WorldClient

VIDEO_NAME = "video.avi"
RIG_FLEET = "fleet"


@dataclass(frozen=True, eq=False)
class Truth:
    """What the log keeps of the world at one frame (the fields of
    :class:`sim.world.protocol.WorldSnapshot` that :func:`deploy.run.log.frame_record`
    reads): the world's own when the frame was drawn from it, NaN poses for a real camera."""

    frame: int
    scene_ns: int
    wall_ns: int
    positions: np.ndarray
    headings: np.ndarray
    speeds: np.ndarray
    contacts: int = 0
    wall_contacts: int = 0


class _Track(NamedTuple):
    xy_px: np.ndarray
    heading_rad: np.ndarray
    status: np.ndarray
    confidence: np.ndarray


class _Seen(NamedTuple):
    """Vision's result in the fleet's robot order (what :func:`frame_record` reads)."""

    state: _Track | None
    xy_m: np.ndarray
    heading_m: np.ndarray
    timings_s: dict
    dropped: str | None


def unknown_truth(n: int, number: int, scene_ns: int, wall_ns: int) -> Truth:
    """A real camera's frame: no true poses."""
    nan = np.full(n, np.nan)
    return Truth(number, scene_ns, wall_ns, np.full((n, 2), np.nan), nan, nan.copy())


def truth_of(snapshot, n: int, number: int, scene_ns: int, capture_ns: int) -> Truth:
    """What the log keeps of the world's ``snapshot`` (a
    :class:`sim.world.protocol.WorldSnapshot`, its first ``n`` robots) at frame ``number``, or
    of a real camera's frame (``snapshot`` ``None``: NaN poses)."""
    if snapshot is None:
        return unknown_truth(n, number, scene_ns, capture_ns)
    return Truth(
        number,
        scene_ns,
        snapshot.wall_ns,
        np.asarray(snapshot.positions)[:n],
        np.asarray(snapshot.headings)[:n],
        np.asarray(snapshot.speeds)[:n],
        int(snapshot.contacts),
        int(snapshot.wall_contacts),
    )


def seen_in_order(res, identities: list[int]) -> _Seen:
    """Vision's result ``res`` in the log's robot order: row ``i`` is identity ``identities[i]``."""
    st = res.state
    return _Seen(
        None
        if st is None
        else _Track(st.xy_px[identities], st.heading_rad[identities], st.status[identities], st.confidence[identities]),
        res.xy_m[identities],
        res.heading_m[identities],
        res.timings_s,
        res.dropped,
    )


def frame_figures(k: int, seen: _Seen, pans: list) -> dict:
    """The progress figures of log frame ``k``: P and M of vision's poses, O of the panoramas
    sent, the robots seen."""
    ok = np.isfinite(seen.heading_m) & np.isfinite(seen.xy_m).all(axis=1)
    cov = [float(np.clip((p.edges[:, 1] - p.edges[:, 0]).sum() / (2 * np.pi), 0, 1)) for p in pans]
    return {
        "frame": k,
        "P": float(polarization(seen.heading_m[ok])) if ok.sum() else float("nan"),
        "M": float(milling(seen.xy_m[ok], seen.heading_m[ok])) if ok.sum() > 1 else float("nan"),
        "O": float(np.mean(cov)) if cov else 0.0,
        "seen": int(ok.sum()),
    }


class FleetRecorder:
    """Writes a fleet run's log, recorded frames and video into ``folder`` (see the module
    docstring). ``cfg``: the run's configuration (``folder/config.toml``), ``fleet``: its
    fleet, ``source``: the frame source's spec, ``world_control``: an emulated world's control
    endpoint, or ``None``. Opened on ``es``: the log and the background writers close with it
    (each thread finished, bounded, before its file)."""

    def __init__(
        self,
        es: contextlib.ExitStack,
        folder: Path,
        cfg: RunConfig,
        fleet,
        source: str,
        calibration,
        world_control: str | None = None,
    ) -> None:
        self.folder, self.cfg, self.fleet, self.source = Path(folder), cfg, fleet, source
        self.world_control = world_control
        self.ids = list(fleet.robot_ids)
        self.index = {rid: i for i, rid in enumerate(self.ids)}
        self.identities = list(fleet.identity_indices)
        self.n = len(self.ids)
        self.counts: Counter = Counter()
        self.frames = 0
        self._acks: list[FrameAck] = []
        self._last_number: int | None = None
        self.log = es.enter_context(RunLog(self.folder / LOG_NAME))
        r = cfg.run
        # realtime: a frame the recorder or the codec cannot take at once is counted, not waited for
        self.recorder = (
            Recording(es, self.folder / FRAMES_DIR, r.record_every, 0.0, layout=r.record_format)
            if r.record_every
            else None
        )
        self.video = VideoOutput(es, self.folder / VIDEO_NAME, cfg, calibration) if r.video_every else None

    # -- what the loop hands over ---------------------------------------------------------

    def on_ack(self, ack: FrameAck) -> None:
        self._acks.append(ack)

    def _ack_rows(self) -> list[list]:
        acks, self._acks = self._acks, []
        return [
            [
                self.index.get(a.robot, -1),
                a.seq,
                a.capture_ns,
                a.recv_ns,
                a.queued_ns,
                a.delivered_ns,
                a.heading_deg,
                a.speed,
                a.state,
                a.reason,
            ]
            for a in acks
            if a.robot in self.index
        ]

    def _world(self, op: str) -> dict:
        with WorldClient(self.world_control, timeout_s=3.0) as world:
            return world.request(op, timeout_s=3.0)

    def start(self, epoch: int) -> None:
        """The start record: the fleet's robots (ids, names, identity patterns), the source,
        the camera's placement; the true yaw offsets where an emulated world tells them."""
        yaw = [float("nan")] * self.n
        if self.world_control:
            yaw = list(self._world("state")["yaw_offset_rad"])[: self.n]
        c = self.cfg.admin.calibration
        rig = {
            "rig": RIG_FLEET,
            "fleet": self.fleet.name,
            "source": self.source,
            "robot_ids": self.ids,
            "names": [x.name for x in self.fleet.robots],
            "identities": self.identities,
            "world_control": self.world_control,
        }
        self.log.write(
            start_record(
                epoch,
                self.n,
                "realtime",
                self.cfg.run.frame_period_s,
                rig,
                yaw,
                float("nan"),
                self.fleet.link_config(0, "hci0", "").command_interval_s,
                {"metres_per_px": c.metres_per_px, "origin_px": list(c.origin_px), "y_up": c.y_up},
            )
        )

    def ready(self, robots: list[int]) -> None:
        self.log.write(ready_record(sorted(self.index[r] for r in robots if r in self.index)))

    def event(self, ev) -> None:
        """One control-plane event (:class:`administrator.hub` ``hub.events``' item)."""
        rec = event_record(ev.kind, self.index.get(ev.robot), ev.at_ns, ev.pid)
        if ev.worker is None:
            rec["host"] = ev.host
        elif ev.worker.host:
            rec["host"] = ev.worker.host
        if ev.kind == "flapping":
            rec["detail"] = ev.detail
        self.log.write(rec)

    def frame(self, step: StepResult, raw: Frame, truth: Truth | None, times_ns: dict[str, int], anchor_m=None) -> dict:
        """Log frame ``step`` (vision's result and what was published), offer its raw frame to
        the recorder and the video; ``truth``: the world's snapshot it was drawn from, or
        ``None`` (a real camera); ``times_ns``: the frame record's ``t`` (``snap``, ``render``,
        ``capture``, ``vision0``, ``vision``, ``publish``, monotonic ns). Returns the progress
        figures of the frame (P, M and O from vision's poses and the panoramas sent)."""
        res, published_frame = step.snapshot, step.frame
        k = self.frames
        number = int(raw.meta.get("world_frame", raw.frame_id))
        if self._last_number is not None and number > self._last_number + 1:
            self.counts["skipped"] += number - self._last_number - 1  # frames the loop was too slow for
        self._last_number = number
        times = dict(times_ns)
        scene_ns = int(published_frame.scene_ns)
        truth = truth_of(truth, self.n, number, scene_ns, times.get("capture", 0))
        seen = seen_in_order(res, self.identities)
        if res.dropped is not None:
            self.counts["vision_dropped"] += 1
        published = [self.index[r] for r in published_frame.robots]
        pans = list(published_frame.panoramas)
        rec = frame_record(step.seq, k, truth, times, seen, published, pans, anchor_m, None, self.n)
        rec["acks"] = self._ack_rows()
        self.log.write(rec)
        if self.recorder is not None:
            self.recorder.offer(k, raw.image, scene_ns, raw.pixel_format)
        if self.video is not None:
            self.video.offer(k, raw.image, res, truth.positions, scene_ns, published, pans, None, anchor_m)
        self.frames += 1
        return frame_figures(k, seen, pans)

    def stop(self, at_ns: int, reason: str, acked: list[int]) -> None:
        """Every robot was sent STOP at ``at_ns``; ``acked``: the fleet ids that acknowledged."""
        if self.world_control:
            try:
                self.log.write(state_record(time.monotonic_ns(), self._world("state")))
            except Exception as exc:  # the world is gone: nothing to record
                self.log.write(world_error_record(str(exc)))
        self.log.write(stop_record(at_ns, reason, sorted(self.index[r] for r in acked), self._ack_rows()))

    def end(self, reason: str, hub, vision_stats) -> None:
        """The last record, once the background writers finished (bounded): why the run
        ended, the counts, every worker's state, the BOLTs' final state where an emulated
        world tells it."""
        final: dict = {}
        if self.world_control:
            try:
                final = self._world("state")
            except Exception as exc:
                final = {"error": str(exc)}
        outputs = {
            name: part.thread.report(30.0)
            for name, part in (("recorder", self.recorder), ("video", self.video))
            if part is not None
        }
        record = end_record(reason, self.counts, hub, final, vision_stats, outputs)
        # the log is in fleet order: workers by index, as every other record
        record["workers"] = {str(self.index[int(k)]): v for k, v in record["workers"].items() if int(k) in self.index}
        record["robots_final"] = record["robots_final"][: self.n]
        self.log.write(record)

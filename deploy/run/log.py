"""The run log: an append-only file of records that survives a crash of the process writing it.

Format: a sequence of records, each

    length   u32 little-endian   (bytes of the payload)
    crc32    u32 little-endian   (zlib.crc32 of the payload)
    payload  msgpack             (a map with at least "k", the record's kind)

Every record is written with one ``os.write`` on a file opened ``O_APPEND``, straight to the
operating system (no user-space buffer that a crash would lose), so when the writing process
dies, even by SIGKILL, everything it wrote is in the file and at most the record being
written is incomplete. The kernel's page cache still holds it; ``fsync`` (:meth:`RunLog.sync`,
on close) protects against losing the machine, not the process.

:func:`read_log` yields the complete records and stops at the first one that is incomplete or
fails its checksum; :class:`LogReader` reports how many bytes it left (``tail_bytes``), so a
torn last record is tolerated and visible, never mistaken for data.

What the records of ``flock run``'s administrator hold is built here too (``start_record``,
``frame_record``, ``event_record``, ``state_record``, ``stop_record``, ``end_record``), so the
writer and every reader meet in one place; a frame's and the stop's worker answers are rows
of :class:`Ack` fields, read back as :class:`Ack` with :func:`acks_of`.

The run's text log, ``run.log`` (:class:`TextLog`), is another file: every process's log
records as :mod:`shared.logs` lines, each line one ``os.write`` on an ``O_APPEND`` file, so
lines written from several threads never mix and a crash loses none that were written.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import msgpack
import numpy as np

from shared.errors import InputError
from shared.logs import STDERR_LEVEL, LineFormatter, format_line, parse_line
from shared.wire import FrameAck

# a run folder's layout: the log, the recorded camera frames (what `flock replay` reads)
LOG_NAME = "log.bin"
FRAMES_DIR = "camera"
TEXT_LOG_NAME = "run.log"

HEADER = struct.Struct("<II")
MAX_RECORD = 64 * 1024 * 1024  # a frame record is a few kB; anything this big is corruption


def encode_record(record: dict[str, Any]) -> bytes:
    """One record's bytes: header and msgpack payload (numpy arrays must be converted first)."""
    payload = msgpack.packb(record, use_bin_type=True)
    if len(payload) > MAX_RECORD:
        raise InputError(f"run log: record of {len(payload)} bytes exceeds {MAX_RECORD}")
    return HEADER.pack(len(payload), zlib.crc32(payload)) + payload


class RunLog:
    """Appends records to ``path`` (created if missing, appended to otherwise)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self.records = 0
        self.bytes = 0

    def write(self, record: dict[str, Any]) -> None:
        """Write one record: one system call, so a crash tears at most this record."""
        if self._fd is None:
            raise InputError(f"run log {self.path}: closed")
        data = encode_record(record)
        view = memoryview(data)
        while view:  # a regular file takes it all at once; a short write continues the record
            done = os.write(self._fd, view)
            view = view[done:]
        self.records += 1
        self.bytes += len(data)

    def sync(self) -> None:
        if self._fd is not None:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LogReader:
    """Iterates the complete records of a run log. After iteration, ``records`` is how many
    were read, ``tail_bytes`` how many bytes after the last good record were left (0 for a
    log closed cleanly; a few for a record torn by a crash) and ``tail_reason`` why."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no run log")
        self.records = 0
        self.tail_bytes = 0
        self.tail_reason = ""

    def __iter__(self) -> Iterator[dict[str, Any]]:
        data = self.path.read_bytes()
        pos, end = 0, len(data)
        while pos < end:
            if end - pos < HEADER.size:
                self._tail(end - pos, "incomplete header")
                return
            length, crc = HEADER.unpack_from(data, pos)
            if length > MAX_RECORD:
                self._tail(end - pos, "impossible length")
                return
            start = pos + HEADER.size
            if start + length > end:
                self._tail(end - pos, "incomplete payload")
                return
            payload = data[start : start + length]
            if zlib.crc32(payload) != crc:
                self._tail(end - pos, "checksum mismatch")
                return
            try:
                record = msgpack.unpackb(payload, raw=False, strict_map_key=False)
            except Exception:  # a payload that passed its checksum but is not msgpack: corrupt
                self._tail(end - pos, "undecodable payload")
                return
            pos = start + length
            self.records += 1
            yield record

    def _tail(self, size: int, reason: str) -> None:
        self.tail_bytes, self.tail_reason = size, reason


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """Every complete record of the log at ``path``, in order."""
    return list(LogReader(path))


# -- what flock run's administrator writes -------------------------------------------------


class Ack(NamedTuple):
    """One worker's answer to one frame, as a ``frame`` or ``stop`` record keeps it (on disk
    a row of these ten fields in this order, under ``"acks"``). Times are nanoseconds on the
    host's monotonic clock (in a run every process shares it); 0 where the step was not
    reached."""

    robot: int
    seq: int  # the frame answered (its record's ``seq``)
    capture_ns: int  # when the frame was captured (the administrator's clock)
    recv_ns: int  # the worker received the panorama
    queued_ns: int  # the drive command handed to the robot link (0: none, e.g. a dropped frame)
    delivered_ns: int  # the robot acknowledged it (0: not waited for)
    heading_deg: int  # the BOLT command: heading in the robot's own frame, whole degrees 0..359
    speed: int  # the BOLT command: speed 0..255
    state: int  # the worker's ``shared.wire.STATE_*`` code
    reason: str  # the stop rule that holds, or ``"ok"``


def ack_row(ack: FrameAck) -> list:
    """The run log's row of one worker answer (the fields of :class:`Ack`)."""
    return [
        ack.robot,
        ack.seq,
        ack.capture_ns,
        ack.recv_ns,
        ack.queued_ns,
        ack.delivered_ns,
        ack.heading_deg,
        ack.speed,
        ack.state,
        ack.reason,
    ]


def acks_of(record: dict[str, Any]) -> list[Ack]:
    """The worker answers of a ``frame`` or ``stop`` record (none for other kinds)."""
    rows = record.get("acks") or []
    out = []
    for row in rows:
        if len(row) != len(Ack._fields):
            raise InputError(
                f"run log: an answer of {len(row)} fields in a {record.get('k')!r} record, not {len(Ack._fields)}"
            )
        out.append(Ack(*row))
    return out


def f8(a: np.ndarray) -> bytes:
    """Little-endian float64 bytes of an array (how arrays travel in the run log)."""
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def start_record(
    epoch: int,
    robots: int,
    clock: str,
    frame_period_s: float,
    world: dict,
    yaw_offset_rad: list,
    actuation_latency_s: float,
    command_interval_s: float,
    placement: dict,
) -> dict:
    """The first record: what the run is (``world``: the world's ``info``; ``yaw_offset_rad``
    ``(N,)`` every BOLT's true yaw offset; ``placement``: the camera's ``metres_per_px``,
    ``origin_px``, ``y_up``)."""
    return {
        "k": "start",
        "wall_ns": time.monotonic_ns(),
        "epoch": epoch,
        "robots": robots,
        "clock": clock,
        "frame_period_s": frame_period_s,
        "world": world,
        "yaw_offset_rad": yaw_offset_rad,
        "actuation_latency_s": actuation_latency_s,
        "command_interval_s": command_interval_s,
        "placement": placement,
    }


def ready_record(robots: list[int]) -> dict:
    """Every worker is configured: ``robots`` the ready ones."""
    return {"k": "ready", "wall_ns": time.monotonic_ns(), "robots": robots}


def frame_record(
    seq: int,
    frame_index: int,
    snap,
    times_ns: dict[str, int],
    res,
    published: list[int],
    pans: list,
    anchor_m: tuple[float, float] | None,
    virtual_m: np.ndarray | None,
    n: int,
) -> dict:
    """One frame: ``snap`` the world's snapshot (true poses, ``(N, 2)`` m, ``(N,)`` rad and
    m/s), ``res`` vision's result (seen poses, tracker state, stage timings), ``published``
    the robots sent a panorama and ``pans`` theirs (edges ``(K, 2)`` rad, anchor ``(2,)`` or
    ``None``), ``anchor_m`` a moving anchor this frame, ``virtual_m`` ``(M, 2)`` the virtual
    agents; ``times_ns``: ``snap``, ``render``, ``capture``, ``vision0``, ``vision``,
    ``publish`` (monotonic ns). The clock adds ``t.acks`` (and in lockstep ``t.step``),
    ``missing`` (lockstep: robots that did not answer) and ``acks`` (rows of :class:`Ack`)."""
    state = res.state
    seen_px = state.xy_px if state is not None else np.full((n, 2), np.nan)
    seen_h_px = state.heading_rad if state is not None else np.full(n, np.nan)
    status = state.status if state is not None else np.zeros(n, np.int64)
    conf = state.confidence if state is not None else np.zeros(n)
    return {
        "k": "frame",
        "seq": seq,
        "frame": frame_index,
        "world_frame": snap.frame,
        "scene_ns": snap.scene_ns,
        "t": dict(times_ns),
        "vision_s": {k: float(v) for k, v in res.timings_s.items()},
        "dropped": res.dropped,
        "true_xy": f8(snap.positions),
        "true_h": f8(snap.headings),
        "speed": f8(snap.speeds),
        "contacts": snap.contacts,
        "wall_contacts": snap.wall_contacts,
        "seen_xy": f8(res.xy_m),
        "seen_h": f8(res.heading_m),
        "seen_px": f8(seen_px),
        "seen_h_px": f8(seen_h_px),
        "status": np.asarray(status, np.uint8).tobytes(),
        "confidence": f8(conf),
        "published": published,
        "pano": [f8(p.edges) for p in pans],
        "anchor": [None if p.anchor is None else [float(p.anchor[0]), float(p.anchor[1])] for p in pans],
        "anchor_m": None if anchor_m is None else [float(anchor_m[0]), float(anchor_m[1])],
        "virtual_xy": None if virtual_m is None else f8(virtual_m),
    }


def event_record(kind: str, robot: int | None, at_ns: int, pid: int | None, **extra: Any) -> dict:
    """A control-plane event (``lost``, ``returned``, ``joined``, ``bye``, ``flapping`` with
    ``detail``, ``killed`` with ``killed``; a host agent's with ``host``)."""
    return {"k": "event", "kind": kind, "robot": robot, "at_ns": at_ns, "pid": pid, **extra}


def world_error_record(error: str) -> dict:
    """The world did not answer at the end (it is gone): what it said."""
    return {"k": "event", "kind": "world-error", "error": error}


def state_record(asked_ns: int, world_state: dict) -> dict:
    """What every BOLT decoded last, before the stops (``world_state``: the world's
    ``state`` answer)."""
    return {
        "k": "state",
        "asked_ns": asked_ns,
        "at_ns": time.monotonic_ns(),
        "robots": [
            {k: x.get(k) for k in ("connected", "drive", "last_received", "front", "back", "matrix", "counts")}
            for x in world_state["robots"]
        ],
        "yaw_offset_rad": world_state["yaw_offset_rad"],
    }


def stop_record(at_ns: int, reason: str, acked: list[int], acks: list[list]) -> dict:
    """Every robot was sent STOP at ``at_ns``: which acknowledged it, and the answers that
    came meanwhile (rows of :class:`Ack`)."""
    return {"k": "stop", "at_ns": at_ns, "reason": reason, "acked": acked, "acks": acks}


def end_record(reason: str, counts: dict, hub, final: dict, vision_stats, outputs: dict) -> dict:
    """The last record: why the run ended, the loop's ``counts``, every worker's state and
    counters, the BOLTs' final state (``final``: the world's ``state`` answer, or
    ``{"error": ...}``), the control plane's and publisher's counters, vision's
    (``vision_stats``), the background outputs' (``outputs``)."""
    control = hub.control
    workers = {
        str(rb): {
            "state": w.state,
            "pid": w.pid,
            "lost_count": w.lost_count,
            "stop_acked": w.stop_acked,
            "counters": dict(w.telemetry.counters) if w.telemetry is not None else {},
        }
        for rb, w in control.workers.items()
    }
    robots_final = [
        {k: x.get(k) for k in ("connected", "drive", "last_received", "front", "back", "counts")}
        for x in final.get("robots", [])
    ]
    return {
        "k": "end",
        "at_ns": time.monotonic_ns(),
        "reason": reason,
        "counts": dict(counts),
        "workers": workers,
        "robots_final": robots_final,
        "world_frame": final.get("frame"),
        "total_contacts": final.get("total_contacts"),
        "control": {
            "invalid": control.invalid,
            "refused": control.refused,
            "send_failures": control.send_failures,
            "unauthorised": control.unauthorised,
            "stalls": control.stalls,
            "rebinds": control.rebinds,
            "silence_ms": control.silence_ns / 1e6,
            "longest_gap_ms": control.longest_gap_ns / 1e6,
        },
        "publisher": {"sent": hub.publisher.sent, "dropped": hub.publisher.dropped},
        "vision": {
            "frames": vision_stats.frames,
            "processed": vision_stats.processed,
            "drops": dict(vision_stats.drops),
            "heading_flips": dict(vision_stats.heading_flips),
        },
        "outputs": outputs,
    }


class TextLog:
    """Appends whole lines to ``path`` (``run.log``), from any thread; after :meth:`close`
    a line is dropped (a child's last words after the run's end)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)
        self._lock = threading.Lock()
        self.lines = 0

    def write(self, text: str) -> None:
        """``text``: one or more lines (a newline ends each; one is added if missing)."""
        data = (text if text.endswith("\n") else text + "\n").encode("utf-8", "replace")
        with self._lock:
            if self._fd is None:
                return
            os.write(self._fd, data)
            self.lines += data.count(b"\n")

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> TextLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def child_line(text_log: TextLog | None, say, console_level: int, name: str, line: str) -> None:
    """One line of child ``name``'s stderr: into ``run.log`` (``text_log``; a line that is not a
    log record goes in as that child's ``stderr`` record), and its warnings and worse, at or
    above ``console_level``, to the terminal through ``say``."""
    if text_log is None:
        return
    rec = parse_line(line)
    if rec is None:
        if line.strip():
            text_log.write(format_line(name, STDERR_LEVEL, "stderr", line))
        return
    text_log.write(line)
    level = logging.getLevelName(rec["level"])
    if isinstance(level, int) and level >= max(logging.WARNING, console_level):
        say(f"{name}: {rec['level'].lower()}: {rec['message']}")


class TextLogHandler(logging.Handler):
    """This process's log records into a :class:`TextLog`, as lines of process ``process``."""

    def __init__(self, log: TextLog, process: str, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.log = log
        self.setFormatter(LineFormatter(process))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.log.write(self.format(record))
        except Exception:  # logging must never take the run down
            self.handleError(record)

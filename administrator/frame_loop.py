"""The administrator's frame loop: read with a deadline, process, hand the result on.

Nothing a source or a frame does ends the loop by surprise: a read that times out is counted
(``timeouts``) and the loop goes on until the source itself gives up (``HardwareError`` after
its consecutive-timeout limit, re-raised with the loop's counts); a frame vision rejects is a
counted drop; the end of a finite source ends the loop normally.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from administrator.frames import EndOfStream, FrameSource
from administrator.pipeline import Administrator, FrameResult
from shared.errors import DeadlineError, HardwareError


@dataclass
class LoopStats:
    frames: int = 0
    processed: int = 0
    timeouts: int = 0
    drops: Counter = field(default_factory=Counter)
    ended: str = ""


def run_loop(
    source: FrameSource,
    admin: Administrator,
    on_result: Callable[[FrameResult], None] | None = None,
    max_frames: int | None = None,
    read_timeout_s: float | None = None,
    stop: threading.Event | None = None,
) -> LoopStats:
    """Process frames from ``source`` until it ends, ``max_frames`` are read, or ``stop`` is
    set. ``on_result`` gets every result, dropped frames included (``result.dropped``)."""
    stats = LoopStats()
    while True:
        if stop is not None and stop.is_set():
            stats.ended = "stopped"
            break
        if max_frames is not None and stats.frames >= max_frames:
            stats.ended = "max_frames"
            break
        try:
            frame = source.read(read_timeout_s)
        except DeadlineError:
            stats.timeouts += 1
            continue
        except EndOfStream:
            stats.ended = "end_of_stream"
            break
        except HardwareError as exc:
            raise HardwareError(f"{exc} (after {stats.frames} frames, {stats.timeouts} timeouts)") from exc
        stats.frames += 1
        result = admin.process(frame)
        if result.dropped is not None:
            stats.drops[result.dropped] += 1
        else:
            stats.processed += 1
        if on_result is not None:
            on_result(result)  # publishes the panoramas
        admin.between_frames()
    return stats

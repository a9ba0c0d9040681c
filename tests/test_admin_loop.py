"""The frame loop survives timeouts and bad frames, and stops clearly when the camera is gone."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from administrator.frame_loop import run_loop
from administrator.frames import EndOfStream, Frame, FrameSource
from administrator.pipeline import Administrator
from shared.errors import DeadlineError, HardwareError


class Scripted(FrameSource):
    """Plays a script: a Frame, None (a corrupted delivery), or an exception to raise."""

    def __init__(self, script):
        self.script = list(script)

    def read(self, timeout_s=None):
        if not self.script:
            raise EndOfStream("done")
        item = self.script.pop(0)
        if isinstance(item, Exception):
            raise item
        return item


def good(k):
    return Frame(np.full((1200, 1920), 40, np.uint16), k * 0.006, k)


def test_timeouts_and_bad_frames_are_counted_and_the_loop_goes_on():
    script = [
        good(0),
        DeadlineError("late"),
        DeadlineError("late"),
        None,
        Frame(np.zeros((5, 5), np.uint16), 0.02, 3),
        good(4),
    ]
    results = []
    stats = run_loop(Scripted(script), Administrator(), results.append)
    assert stats.ended == "end_of_stream"
    assert stats.timeouts == 2 and stats.frames == 4 and stats.processed == 2
    assert dict(stats.drops) == {"empty": 1, "wrong_size": 1}
    assert [r.dropped for r in results] == [None, "empty", "wrong_size", None]


def test_a_camera_that_stops_ends_the_loop_with_a_clear_error():
    script = [good(0), DeadlineError("late"), HardwareError("camera 0 stopped delivering frames")]
    with pytest.raises(HardwareError, match=r"stopped delivering frames \(after 1 frames, 1 timeouts\)"):
        run_loop(Scripted(script), Administrator())


def test_stop_and_max_frames():
    stop = threading.Event()
    stop.set()
    assert run_loop(Scripted([good(0)]), Administrator(), stop=stop).ended == "stopped"
    stats = run_loop(Scripted([good(k) for k in range(5)]), Administrator(), max_frames=2)
    assert stats.ended == "max_frames" and stats.frames == 2

"""What every frame source gives: a :class:`Frame`, through one protocol.

``read(timeout_s)`` returns the next frame or raises: :class:`~shared.errors.DeadlineError`
when none arrives within the deadline (a camera that stops delivering), :class:`EndOfStream`
when a finite source (a file, a recording) is exhausted, :class:`~shared.errors.HardwareError`
when a device is missing or has failed. Sources are context managers; ``close()`` is
idempotent. No wait in a source is unbounded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.errors import InputError, VisflockError

PIXEL_FORMATS = ("BayerRG10", "BayerRG8", "BGR8")


class EndOfStream(VisflockError):
    """A finite source (video file, recording) has no more frames."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One image and when it was taken.

    ``image``: ``(H, W)`` uint16 for ``BayerRG10`` (values 0..1023, RGGB mosaic), ``(H, W)``
    uint8 for ``BayerRG8``, ``(H, W, 3)`` uint8 B, G, R for ``BGR8``. ``capture_time_s``:
    seconds on the source's clock (monotonic for live sources, the recorded time for a replay,
    the simulated time for the simulated feed). ``frame_id``: increasing per source (gaps mean
    frames the source lost). ``meta``: source-specific extras (device timestamp, file name).
    """

    image: np.ndarray
    capture_time_s: float
    frame_id: int
    pixel_format: str = "BayerRG10"
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.pixel_format not in PIXEL_FORMATS:
            raise InputError(f"frame.pixel_format = {self.pixel_format!r}: must be one of {', '.join(PIXEL_FORMATS)}")
        if not math.isfinite(self.capture_time_s):
            raise InputError(f"frame.capture_time_s = {self.capture_time_s!r}: must be finite")


def frame_problem(frame: object, shape: tuple[int, int] | None) -> str | None:
    """Why ``frame`` cannot be processed (``"empty"``, ``"wrong_type"``, ``"wrong_size"``), or
    ``None`` when it can. ``shape``: the expected ``(H, W)``, or ``None`` for any size. Cheap:
    values are checked later, on the pixels vision reads."""
    if frame is None or not isinstance(frame, Frame):
        return "empty"
    img = frame.image
    if not isinstance(img, np.ndarray) or img.size == 0:
        return "empty"
    fmt = frame.pixel_format
    if fmt == "BayerRG10" and (img.dtype != np.uint16 or img.ndim != 2):
        return "wrong_type"
    if fmt == "BayerRG8" and (img.dtype != np.uint8 or img.ndim != 2):
        return "wrong_type"
    if fmt == "BGR8" and (img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3):
        return "wrong_type"
    if fmt.startswith("Bayer") and (img.shape[0] % 2 or img.shape[1] % 2):
        return "wrong_size"
    if img.shape[0] < 8 or img.shape[1] < 8:
        return "wrong_size"
    if shape is not None and tuple(img.shape[:2]) != tuple(shape):
        return "wrong_size"
    return None


class FrameSource:
    """Base of every source: context management and the ``read`` contract."""

    name = "source"

    def read(self, timeout_s: float | None = None) -> Frame:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self):
        """Frames until the source ends (``EndOfStream`` stops the iteration)."""
        while True:
            try:
                yield self.read()
            except EndOfStream:
                return

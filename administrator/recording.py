"""A run's recorded camera frames (``camera/`` of a run folder): raw ``.npy`` chunks and the
index that names them, written by :class:`ChunkRecorder`; :class:`RecordedFrames` reads them,
and the PNG layout of older runs (:class:`administrator.sources.FrameRecorder`), as a frame
source (``replay:DIR``, ``flock replay``).

A frame costs a copy into the page cache (a 1920x1200 RG10 frame about 7 ms of one core,
against about 45 ms to encode it as PNG), so a camera's full rate can be recorded; a chunk is
an ordinary ``.npy`` array, ``(frames, H, W)`` or ``(frames, H, W, 3)``, that opens in one line
(``numpy.load(path, mmap_mode="r")``), and one frame is ``RecordedFrames(RUN)[i].image``.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from administrator.frames import EndOfStream, Frame, FrameSource
from shared.errors import DeadlineError, HardwareError, InputError

# camera/ in the chunked layout: frames.csv names each frame's chunk and its slot in it
INDEX_NAME = "frames.csv"
RUN_FRAMES_DIR = "camera"  # a run folder's recording (deploy.run.log.FRAMES_DIR)
CHUNKS_DIR = "chunks"
INDEX_FIELDS = ["frame_id", "capture_time_s", "pixel_format", "file", "slot"]
CHUNK_BYTES = 256 * 2**20  # about 55 RG10 frames of 1920x1200: files a tool can hold, few of them
NPY_HEADER_BYTES = 128  # fixed, so the header is rewritten in place when a chunk closes short
_NPY_MAGIC = b"\x93NUMPY\x01\x00"


def npy_header(dtype: np.dtype, shape: tuple[int, ...]) -> bytes:
    """A ``.npy`` (format 1.0) header of exactly :data:`NPY_HEADER_BYTES` bytes for a C-ordered
    array of ``dtype`` and ``shape``."""
    text = repr({"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": shape})
    room = NPY_HEADER_BYTES - len(_NPY_MAGIC) - 2
    if len(text) + 1 > room:
        raise InputError(f"recording: a frame of shape {shape[1:]} does not fit a {NPY_HEADER_BYTES}-byte header")
    body = (text + " " * (room - len(text) - 1) + "\n").encode("latin1")
    return _NPY_MAGIC + room.to_bytes(2, "little") + body


def read_npy_header(path: Path) -> tuple[np.dtype, tuple[int, ...], int]:
    """``(dtype, shape, data offset in bytes)`` of the ``.npy`` file at ``path``."""
    with path.open("rb") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise InputError(f"{path}: .npy version {version} not read here")
        if fortran:
            raise InputError(f"{path}: a Fortran-ordered array is not a recording's chunk")
        return dtype, tuple(shape), fh.tell()


class ChunkRecorder:
    """Writes frames raw into ``folder`` for :class:`RecordedFrames`.

    ``folder/chunks/NNNNNN.npy``: consecutive frames of one shape, dtype and pixel format, a
    ``(K, H, W[, 3])`` array of at most ``chunk_bytes`` (a new chunk when the format changes
    or the chunk is full); ``folder/frames.csv``: one row per frame (id, capture time, pixel
    format, chunk, slot), written and flushed after the frame's bytes, so a crash loses at
    most the frame being written. A chunk is created at its full size (sparse: unwritten
    slots are zeros and take no disk) with a header saying so, so it opens even after a
    crash; closing it shortens the file and its header to the frames written."""

    def __init__(self, folder: str | Path, chunk_bytes: int = CHUNK_BYTES) -> None:
        if chunk_bytes < 1:
            raise InputError(f"chunk_bytes = {chunk_bytes}: must be >= 1")
        self.folder = Path(folder)
        (self.folder / CHUNKS_DIR).mkdir(parents=True, exist_ok=True)
        self.chunk_bytes = chunk_bytes
        self._fh = (self.folder / INDEX_NAME).open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(INDEX_FIELDS)
        self._fh.flush()
        self.count = 0
        self.bytes = 0
        self.chunks = 0
        self._fd: int | None = None
        self._key: tuple | None = None  # (shape, dtype, pixel format) of the open chunk
        self._slots = self._used = self._frame_bytes = 0
        self._name = ""

    def _open_chunk(self, image: np.ndarray, key: tuple) -> None:
        self._close_chunk()
        self._frame_bytes = image.nbytes
        self._slots = max(1, self.chunk_bytes // max(1, image.nbytes))
        self._name = f"{CHUNKS_DIR}/{self.chunks:06d}.npy"
        fd = os.open(self.folder / self._name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._fd, self._key, self._used = fd, key, 0
        self.chunks += 1
        self._pwrite(npy_header(image.dtype, (self._slots, *image.shape)), 0)
        os.ftruncate(fd, NPY_HEADER_BYTES + self._slots * self._frame_bytes)

    def _pwrite(self, data, offset: int) -> None:
        view = memoryview(data).cast("B")
        while view.nbytes:
            n = os.pwrite(self._fd, view, offset)
            if n <= 0:
                raise HardwareError(f"recording {self.folder / self._name}: the disk took no bytes")
            view, offset = view[n:], offset + n

    def _close_chunk(self) -> None:
        if self._fd is None:
            return
        try:
            if self._used < self._slots:  # closed short: the file and its header say what was written
                self._pwrite(npy_header(np.dtype(self._key[1]), (self._used, *self._key[0])), 0)
                os.ftruncate(self._fd, NPY_HEADER_BYTES + self._used * self._frame_bytes)
        finally:
            os.close(self._fd)
            self._fd = None

    def write(self, frame: Frame) -> None:
        """Append ``frame`` (its image as :class:`administrator.frames.Frame` says)."""
        image = np.ascontiguousarray(frame.image)
        key = (image.shape, image.dtype.str, frame.pixel_format)
        if self._fd is None or key != self._key or self._used >= self._slots:
            self._open_chunk(image, key)
        self._pwrite(image, NPY_HEADER_BYTES + self._used * self._frame_bytes)
        self._csv.writerow([frame.frame_id, repr(frame.capture_time_s), frame.pixel_format, self._name, self._used])
        self._fh.flush()
        self._used += 1
        self.count += 1
        self.bytes += image.nbytes

    def close(self) -> None:
        try:
            self._close_chunk()
        finally:
            if not self._fh.closed:
                self._fh.close()

    def __enter__(self) -> ChunkRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


PNG_FIELDS = INDEX_FIELDS[:4]  # the PNG layout's frames.csv: no slot, ``file`` is the frame's PNG


class RecordedFrames(FrameSource):
    """A run's recorded frames in order, with their capture times and ids, in either layout
    (see the module docstring). ``folder``: the run folder or its ``camera/``.

    ``len()`` and ``[i]`` (a :class:`~administrator.frames.Frame`, the ``i``-th recorded) read
    any frame: ``RecordedFrames("runs/run-x")[0].image``; ``read``/iteration give them in
    order, at their original rate with ``pace`` (on ``clock``: a read that would wait past its
    deadline raises ``DeadlineError``). A frame whose file or slot is missing or unreadable
    (a crash while it was written) is an empty frame, which the pipeline counts as a drop."""

    name = "replay"

    def __init__(
        self,
        folder: str | Path,
        pace: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        folder = Path(folder)
        if (folder / RUN_FRAMES_DIR / INDEX_NAME).is_file():
            folder = folder / RUN_FRAMES_DIR
        index = folder / INDEX_NAME
        if not index.is_file():
            raise HardwareError(f"replay {folder}: no {INDEX_NAME} (no recorded frames: record_every = 0?)")
        self.folder = folder
        with index.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames not in (INDEX_FIELDS, PNG_FIELDS):
                raise InputError(
                    f"replay {index}: expected columns {INDEX_FIELDS} or {PNG_FIELDS}, got {reader.fieldnames}"
                )
            self.chunked = reader.fieldnames == INDEX_FIELDS
            self.rows: list[tuple[int, float, str, str, int]] = []
            for n, row in enumerate(reader, start=2):
                try:
                    slot = int(row["slot"]) if self.chunked else -1
                    self.rows.append(
                        (int(row["frame_id"]), float(row["capture_time_s"]), row["pixel_format"], row["file"], slot)
                    )
                except (TypeError, ValueError):
                    raise InputError(f"replay {index}, line {n}: malformed row {row!r}") from None
        self.pace, self.clock, self.sleep = pace, clock, sleep
        self.pos = 0
        self._start: tuple[float, float] | None = None
        self._chunk: tuple[str, np.ndarray | None] = ("", None)  # the open chunk, memory-mapped

    @property
    def frame_ids(self) -> list[int]:
        return [r[0] for r in self.rows]

    def __len__(self) -> int:
        return len(self.rows)

    def _image(self, name: str, slot: int) -> np.ndarray:
        if not self.chunked:
            import cv2

            img = cv2.imread(str(self.folder / name), cv2.IMREAD_UNCHANGED)
            return np.zeros((0, 0), np.uint16) if img is None else img
        if self._chunk[0] != name:
            path = self.folder / name
            try:
                dtype, shape, offset = read_npy_header(path)
                slots = min(
                    shape[0], max(0, (path.stat().st_size - offset) // max(1, dtype.itemsize * math.prod(shape[1:])))
                )
                data = np.memmap(path, dtype, "r", offset, (slots, *shape[1:])) if slots else None
            except (OSError, ValueError, InputError):
                data = None
            self._chunk = (name, data)
        data = self._chunk[1]
        if data is None or not 0 <= slot < data.shape[0]:
            return np.zeros((0, 0), np.uint16)
        return np.array(data[slot])

    def __getitem__(self, i: int) -> Frame:
        fid, t, fmt, name, slot = self.rows[i]
        return Frame(self._image(name, slot), t, fid, fmt, {"source": str(self.folder / name), "slot": slot})

    def read(self, timeout_s: float | None = None) -> Frame:
        if self.pos >= len(self.rows):
            raise EndOfStream(f"replay {self.folder}: end after {len(self.rows)} frames")
        t = self.rows[self.pos][1]
        if self.pace:
            if self._start is None:
                self._start = (self.clock(), t)
            wait = self._start[0] + (t - self._start[1]) - self.clock()
            if timeout_s is not None and wait > timeout_s:
                self.sleep(timeout_s)
                raise DeadlineError(f"replay: next frame due in {wait:.3g} s, past the deadline")
            if wait > 0:
                self.sleep(wait)
        self.pos += 1
        return self[self.pos - 1]

    def close(self) -> None:
        self._chunk = ("", None)

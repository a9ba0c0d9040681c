"""The run's recorder (deploy/run/outputs.py, administrator/recording.py): every frame kept raw
in ``.npy`` chunks, fast enough for a camera's rate, drops counted and the loop never held up;
``flock replay`` (deploy/run/replay.py) and the ``replay:DIR`` source read the chunked layout
and the PNG one of older run folders."""

from __future__ import annotations

import contextlib
import csv
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from administrator.frames import Frame
from administrator.recording import NPY_HEADER_BYTES, ChunkRecorder, RecordedFrames
from administrator.sources import FrameRecorder
from deploy.fleet.vision import open_source
from deploy.run.outputs import Background, Recording
from deploy.run.replay import replay
from shared.errors import InputError

from clihelp import flock

ROOT = Path(__file__).resolve().parents[1]


def frames_of(rng: np.random.Generator) -> list[Frame]:
    """Frames in every pixel format, the format changing mid-recording."""
    rg10 = [rng.integers(0, 1024, (24, 32), dtype=np.uint16) for _ in range(5)]
    mono = [rng.integers(0, 256, (24, 32), dtype=np.uint8) for _ in range(2)]
    bgr = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(3)]
    images = [(x, "BayerRG10") for x in rg10[:3]] + [(x, "BayerRG8") for x in mono]
    images += [(x, "BGR8") for x in bgr] + [(x, "BayerRG10") for x in rg10[3:]]
    return [Frame(img, 0.025 * k, 3 * k, fmt) for k, (img, fmt) in enumerate(images)]


def test_chunks_round_trip_every_format_and_open_in_one_line(tmp_path):
    frames = frames_of(np.random.default_rng(0))
    with ChunkRecorder(tmp_path, chunk_bytes=2 * 24 * 32 * 2) as rec:  # two RG10 frames a chunk
        for f in frames:
            rec.write(f)
    rows = list(csv.DictReader((tmp_path / "frames.csv").open()))
    assert [int(r["frame_id"]) for r in rows] == [f.frame_id for f in frames]
    # a new chunk when one is full or the format changes: RG10 2 + 1, mono 2 (4 fit), BGR 1 + 1 + 1, RG10 2
    chunks = sorted((tmp_path / "chunks").glob("*.npy"))
    assert len(chunks) == 7 and rec.chunks == 7 and rec.count == len(frames)
    got = RecordedFrames(tmp_path)
    assert got.chunked and len(got) == len(frames) and got.frame_ids == [f.frame_id for f in frames]
    for f, g in zip(frames, got, strict=True):
        assert g.pixel_format == f.pixel_format and g.capture_time_s == f.capture_time_s
        assert g.image.dtype == f.image.dtype and np.array_equal(g.image, f.image)
    # one line with numpy alone; a chunk closed short is exactly its frames
    first = np.load(chunks[0], mmap_mode="r")
    assert first.shape == (2, 24, 32) and np.array_equal(first[1], frames[1].image)
    last = np.load(chunks[1])
    assert last.shape == (1, 24, 32) and chunks[1].stat().st_size == NPY_HEADER_BYTES + 24 * 32 * 2
    assert np.load(chunks[2]).shape == (2, 24, 32) and np.load(chunks[3]).shape == (1, 24, 32, 3)


def test_a_crash_leaves_every_written_frame_readable(tmp_path):
    """Killed before closing: the index has the frames whose bytes were written, the open
    chunk still opens (created at its full size), the frame being written is not listed."""
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 1024, (16, 16), dtype=np.uint16) for _ in range(3)]
    rec = ChunkRecorder(tmp_path, chunk_bytes=10 * 16 * 16 * 2)
    for k, img in enumerate(images):
        rec.write(Frame(img, k * 0.1, k))
    # no close: what a SIGKILL leaves (every row is flushed with its frame)
    got = RecordedFrames(tmp_path)
    assert len(got) == 3 and all(np.array_equal(g.image, img) for g, img in zip(got, images, strict=True))
    assert np.load(tmp_path / "chunks" / "000000.npy", mmap_mode="r").shape == (10, 16, 16)
    # an index row whose chunk is gone, or beyond its file: an empty frame (a drop), not an error
    with (tmp_path / "frames.csv").open("a", newline="") as fh:
        csv.writer(fh).writerows([[9, "0.9", "BayerRG10", "chunks/000099.npy", 0]])
    assert RecordedFrames(tmp_path)[3].image.size == 0
    rec.close()
    with (tmp_path / "frames.csv").open("a", newline="") as fh:
        csv.writer(fh).writerows([[10, "1.0", "BayerRG10", "chunks/000000.npy", 5]])
    assert RecordedFrames(tmp_path)[4].image.size == 0 and RecordedFrames(tmp_path)[2].image.size == 256


def test_the_png_layout_of_older_runs_reads_the_same(tmp_path):
    frames = frames_of(np.random.default_rng(2))
    with FrameRecorder(tmp_path / "png") as old, ChunkRecorder(tmp_path / "raw") as new:
        for f in frames:
            old.write(f)
            new.write(f)
    a, b = RecordedFrames(tmp_path / "png"), RecordedFrames(tmp_path / "raw")
    assert not a.chunked and b.chunked and len(a) == len(b) == len(frames)
    for x, y in zip(a, b, strict=True):
        assert (x.frame_id, x.capture_time_s, x.pixel_format) == (y.frame_id, y.capture_time_s, y.pixel_format)
        assert np.array_equal(x.image, y.image)


@pytest.mark.rig  # against the wall clock: one at a time
def test_an_offer_never_waits_and_every_frame_is_written_or_counted():
    """A writer stuck on the disk: the loop's offers return at once, the queue's overflow is
    counted as skipped, and once the disk comes back what was queued is written."""
    gate = threading.Event()
    written = []
    bg = Background("test", lambda item: (gate.wait(10), written.append(item)), size=4)
    took = []
    for k in range(50):
        t0 = time.perf_counter()
        bg.offer(k, 0.0)
        took.append(time.perf_counter() - t0)
    assert max(took) < 0.05 and bg.skipped >= 45  # at most the queue and the job in hand
    gate.set()
    report = bg.report(10.0)
    assert report["finished"] and report["done"] + report["skipped"] == 50 and len(written) == report["done"]
    assert written == sorted(written) and report["busy_s"] > 0


@pytest.mark.rig  # against the wall clock: one at a time
def test_the_recorder_keeps_up_with_a_camera_rate(tmp_path):
    """Every frame offered at 100 frames/s for 0.5 s (640x480 RG10, a tenth of a full frame's
    bytes) is written: none dropped, each in the index, the offers immediate."""
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 1024, (480, 640), dtype=np.uint16) for _ in range(4)]
    took = []
    with contextlib.ExitStack() as es:
        rec = Recording(es, tmp_path, 1, 0.0)
        t0 = time.monotonic()
        for k in range(50):
            delay = t0 + k / 100 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            a = time.perf_counter()
            rec.offer(k, images[k % 4].copy(), k * 10_000_000)
            took.append(time.perf_counter() - a)
        report = rec.thread.report(10.0)
    assert report["skipped"] == 0 and report["done"] == 50, report
    assert float(np.median(took)) < 0.005
    got = RecordedFrames(tmp_path)
    assert got.frame_ids == list(range(50)) and np.array_equal(got[49].image, images[1])


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory) -> Path:
    """A short emulated ``flock run`` recording every frame (lockstep, 2 robots)."""
    tmp = tmp_path_factory.mktemp("recorder")
    config = tmp / "run.toml"
    config.write_text("[run]\nrecord_every = 1\nvideo_every = 0\n")
    out = tmp / "run"
    with pytest.MonkeyPatch.context() as mp:  # adapter locks of our own (the autouse one is per test)
        mp.setenv("VISFLOCK_LOCK_DIR", str(tmp_path_factory.mktemp("locks")))
        res = flock("run", "--robots", "2", "--duration", "0.25", "--config", str(config), "--out", str(out))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return out


def test_flock_replay_reads_the_new_layout_and_an_older_runs_pngs(run_folder, tmp_path):
    """The run's chunks replay; the same frames as PNGs (the layout before) replay to the
    same report."""
    rows = list(csv.DictReader((run_folder / "camera" / "frames.csv").open()))
    assert rows and all(r["file"].startswith("chunks/") for r in rows)
    new = replay(run_folder)
    assert new["frames"] == len(rows) and new["frames_not_in_log"] == 0 and new["agreement"] > 0.9, new
    old = tmp_path / "old"
    shutil.copytree(run_folder, old, ignore=shutil.ignore_patterns("camera"))
    with FrameRecorder(old / "camera") as rec:
        for f in RecordedFrames(run_folder):
            rec.write(f)
    assert not RecordedFrames(old).chunked
    again = replay(old)
    assert again == new
    res = flock("replay", str(old))
    assert res.returncode == 0, res.stderr


def test_the_replay_source_reads_either_layout(tmp_path):
    """``--source replay:DIR`` (a fleet's administrator, a calibration) on a run's ``camera/``."""
    frames = frames_of(np.random.default_rng(4))[:3]
    with FrameRecorder(tmp_path / "png") as old, ChunkRecorder(tmp_path / "raw") as new:
        for f in frames:
            old.write(f)
            new.write(f)
    for layout in ("png", "raw"):
        with open_source(f"replay:{tmp_path / layout}", None, None) as src:
            got = list(src)
        assert [g.frame_id for g in got] == [f.frame_id for f in frames]
        assert all(np.array_equal(g.image, f.image) for g, f in zip(got, frames, strict=True))


def test_a_realtime_recorder_yields_the_cores_to_the_loop(tmp_path):
    """Realtime (never waiting): the writer runs 10 steps nicer than the loop, so a short
    machine drops frames (counted) rather than making the loop late; lockstep waits for it,
    which then runs at the loop's own priority."""
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    with contextlib.ExitStack() as es:
        realtime, lockstep = Recording(es, tmp_path / "a", 1, 0.0), Recording(es, tmp_path / "b", 1, 2.0)
        realtime.offer(0, np.zeros((4, 4), np.uint16), 0)
        lockstep.offer(0, np.zeros((4, 4), np.uint16), 0)
        deadline = time.monotonic() + 5
        while (realtime.thread.done, lockstep.thread.done) != (1, 1) and time.monotonic() < deadline:
            time.sleep(0.01)
        tids = [r.thread._thread.native_id for r in (realtime, lockstep)]
        assert [os.getpriority(os.PRIO_PROCESS, t) for t in tids] == [min(19, mine + 10), mine]


def test_the_png_layout_stays_available(tmp_path):
    """``layout = "png"``: a quarter of the disk for slow strides, read back the same."""
    frames = frames_of(np.random.default_rng(5))[:4]
    with contextlib.ExitStack() as es:
        rec = Recording(es, tmp_path, 1, 2.0, layout="png")
        for f in frames:
            rec.offer(f.frame_id, f.image, int(f.capture_time_s * 1e9), f.pixel_format)
    got = RecordedFrames(tmp_path)
    assert not got.chunked and all(np.array_equal(g.image, f.image) for g, f in zip(got, frames, strict=True))
    with pytest.raises(InputError, match="layout"), contextlib.ExitStack() as es:
        Recording(es, tmp_path / "x", 1, 0.0, layout="tiff")

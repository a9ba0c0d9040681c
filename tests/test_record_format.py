"""``[run] record_format``: a run keeps its recorded frames raw (``camera/chunks/*.npy``, the
default) or as PNGs; ``flock replay`` reads either; a bad value is named by its key; the
summary's disk figure counts the blocks on disk (a crashed run's sparse last chunk is not its
full size)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from administrator.recording import CHUNKS_DIR, INDEX_NAME, RecordedFrames
from deploy.run.config import read_run_config
from deploy.run.replay import replay
from deploy.run.report import disk_use
from shared.errors import ConfigError

from clihelp import flock_child
from runhelp import write_config


def test_the_format_is_a_checked_key(tmp_path: Path) -> None:
    assert read_run_config(None).run.record_format == "raw"
    assert read_run_config(None, {"record_format": "png"}).run.record_format == "png"
    with pytest.raises(ConfigError, match="run.record_format"):
        read_run_config(write_config(tmp_path / "c.toml", record_format="tiff"))


def test_disk_use_counts_the_blocks_a_sparse_chunk_holds(tmp_path: Path) -> None:
    chunks = tmp_path / "camera" / CHUNKS_DIR
    chunks.mkdir(parents=True)
    with open(chunks / "000000.npy", "wb") as fh:
        fh.write(b"\x01" * 4096)
        fh.truncate(200 * 2**20)  # created at its full size; a crash left one frame written
    run = SimpleNamespace(frames=[{"t": {"capture": 0}}, {"t": {"capture": 60_000_000_000}}], end={})
    disk = disk_use(tmp_path, run)
    assert 4096 <= disk["camera_bytes"] < 2**20 and disk["minutes"] == 1.0
    assert disk["camera_bytes"] == os.stat(chunks / "000000.npy").st_blocks * 512


@pytest.mark.rig
@pytest.mark.parametrize("fmt", ["raw", "png"])
def test_both_formats_record_and_replay(tmp_path: Path, fmt: str) -> None:
    config = write_config(
        tmp_path / "run.toml",
        robots=2,
        duration_s=1.0,
        record_every=5,
        video_every=0,
        record_format=fmt,
        health={"min_tracked_fraction": 0.0},
        live={"enabled": False},
    )
    out = tmp_path / "run"
    proc = flock_child("run", "--config", str(config), "--out", str(out), timeout_s=300)
    assert proc.returncode in (0, 3), proc.stdout[-2000:] + proc.stderr[-2000:]
    camera = out / "camera"
    pngs, npys = sorted(camera.glob("frames/*.png")), sorted((camera / CHUNKS_DIR).glob("*.npy"))
    assert (len(npys) > 0, len(pngs) > 0) == ((fmt == "raw"), (fmt == "png"))
    frames = RecordedFrames(out)
    assert len(frames) == 8 and frames.chunked == (fmt == "raw")  # frames 0, 5, ..., 35 of 40
    assert frames[0].image.shape == (1200, 1920) and frames[0].image.dtype == np.uint16
    assert (camera / INDEX_NAME).is_file()
    result = replay(out)
    assert result["frames"] == 8 and result["frames_not_in_log"] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["disk"]["recorder_frames"] == 8 and summary["disk"]["camera_bytes"] > 0

"""The run folder's figures from a log: the effective-delay estimator on constructed data, the
collision rule, and the command line's configuration errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deploy.run.log import Ack
from deploy.run.report import RunData, collision_agents_m, effective_delay
from shared.wire import STATE_DRIVING, STATE_STOPPED


def synthetic_run(
    delay_s: float,
    frame_s: float = 0.025,
    frames: int = 800,
    n: int = 3,
    rng: np.random.Generator | None = None,
    skip: int = 1,
) -> RunData:
    """Robots whose true heading is the commanded one ``delay_s`` later, commanded headings
    turning at varying rates (whole degrees, as a BOLT takes them); ``skip``: keep every
    ``skip``-th frame (a realtime run skips frames)."""
    rng = rng or np.random.default_rng(0)
    t = np.arange(frames) * frame_s
    yaw = rng.uniform(-math.pi, math.pi, n)
    rates = rng.uniform(0.3, 2.0, n)
    wobble = rng.uniform(0.5, 1.5, n)

    def commanded(tt: float) -> np.ndarray:  # (N,) world headings, rad
        return rates * tt + wobble * math.sin(0.7 * tt)

    desired = np.array([commanded(x) for x in t])  # (F, N)
    bolt_deg = np.round(np.degrees(yaw - desired)) % 360  # what the workers sent
    true_h = np.array([commanded(max(0.0, x - delay_s)) for x in t])
    keep = np.arange(0, frames, skip)
    seq = np.arange(1, frames + 1)[keep]
    acks = {}
    for i in keep:
        for r in range(n):
            state = STATE_DRIVING if t[i] > 0.5 else STATE_STOPPED  # nothing before the start
            acks[(r, int(i + 1))] = Ack(r, int(i + 1), 0, 0, 1, 1, int(bolt_deg[i, r]), 18, state, "ok")
    f = len(keep)
    return RunData(
        {"yaw_offset_rad": yaw.tolist(), "robots": n},
        [],
        (t[keep] * 1e9).astype(np.int64),
        seq,
        np.zeros((f, n, 2)),
        np.angle(np.exp(1j * true_h[keep])),
        np.zeros((f, n, 2)),
        np.zeros((f, n)),
        np.zeros((f, n, 2)),
        np.ones((f, n), np.uint8),
        np.zeros((f, n)),
        acks,
    )


@pytest.mark.parametrize("delay_s", [0.3, 0.6, 0.61, 0.9])
def test_the_delay_estimator_finds_a_known_delay(delay_s):
    got = effective_delay(synthetic_run(delay_s), 0.025)
    assert got["measured_s"] == pytest.approx(delay_s, abs=0.008)
    assert got["median_error_deg_at_best"] < 1.0  # the whole-degree rounding


def test_the_delay_estimator_works_on_skipped_frames():
    got = effective_delay(synthetic_run(0.6, skip=3), 0.025)
    assert got["measured_s"] == pytest.approx(0.6, abs=0.015)


@pytest.mark.parametrize("delay_s", [0.35, 0.6])
def test_a_slowly_turning_flock_gives_the_centre_of_the_plateau(delay_s):
    # Less than a degree per frame: the robot follows the whole-degree command exactly, so
    # every lag within a few frames of the truth scores the same median error (zero).
    run = synthetic_run(delay_s)
    t = (run.scene_ns - run.scene_ns[0]) / 1e9
    yaw = np.asarray(run.start["yaw_offset_rad"])
    rate = np.radians(8.0)  # rad/s: 0.2 degree per frame
    bolt = np.round(np.degrees(yaw[None, :] - rate * t[:, None])) % 360
    follow = yaw[None, :] - np.radians(bolt)
    lagged = np.array([follow[max(0, i - round(delay_s / 0.025))] for i in range(t.size)])
    run.true_h[:] = np.angle(np.exp(1j * lagged))
    for (r, seq), a in run.acks.items():
        run.acks[(r, seq)] = a._replace(heading_deg=int(bolt[seq - 1, r]))
    got = effective_delay(run, 0.025)
    assert got["measured_s"] == pytest.approx(delay_s, abs=0.03)


def test_no_turning_no_measurement():
    run = synthetic_run(0.6)
    run.true_h[:] = 0.0
    for key, a in run.acks.items():
        run.acks[key] = a._replace(heading_deg=int(round(math.degrees(run.start["yaw_offset_rad"][key[0]]))) % 360)
    got = effective_delay(run, 0.025)
    # every lag fits equally well (up to rounding): the estimate is whatever lag is first
    # best, and the error there is the rounding only; the caller sees the flat curve
    curve = [e for e in got["median_error_by_lag_deg"] if e is not None]
    assert max(curve) - min(curve) < 1.0


def test_touching_emulated_robots_count_as_a_collision():
    a = 0.035
    pos = np.array([[0.0, 0.0], [2 * a, 0.0], [0.5, 0.5]])  # the first two exactly touching
    assert collision_agents_m(pos) == 2
    pos[1, 0] = 2 * a + 0.002  # 2 mm apart: not touching
    assert collision_agents_m(pos) == 0


def test_flock_run_configuration_errors_are_one_line(tmp_path, capsys):
    from deploy.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\nrobots = 40\n")
    assert main(["run", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "run.robots = 40" in capsys.readouterr().err
    bad.write_text("[world.dynamics]\nslew_rate_deg_s = -4\n")
    assert main(["run", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "world.dynamics.slew_rate_deg_s" in capsys.readouterr().err
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "log.bin").write_bytes(b"")
    assert main(["run", "--out", str(tmp_path / "used")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()

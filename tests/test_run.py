"""``flock run`` end to end on real processes over loopback: world, administrator (simulated
camera, vision, tracking, panoramas), workers (spherov2 client), emulated BOLTs.

One lockstep run of three robots is shared by several tests: after ~60 frames (the workers
drive from about frame 40 on) worker 1 is killed (SIGKILL), the run goes on ~100 frames, then
the run's process group gets SIGINT (Ctrl-C). A second run has its administrator killed with
SIGKILL (the run log must survive it); it is the guard-dog scene's run made to last longer,
so the scene's complete run also shows that a lockstep run is its seed's. Every run of the
module starts at once (the ``started`` fixture).
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import os
import signal
import tomllib
from pathlib import Path

import numpy as np
import pytest

from deploy.run.log import LogReader, acks_of, read_log
from shared.bolt import identity_pattern
from shared.palette import PaletteConfig
from shared.wire import STATE_DRIVING

from runhelp import FlockRun, alive, write_config

pytestmark = pytest.mark.rig

RUN = dict(robots=3, duration_s=60.0, clock="lockstep", seed=3, record_every=6, video_every=4, progress_s=0.3)
KILLED = 1
KILL_AT, CARRY_ON = 60, 100  # frames before the kill, and at least after it
GUARD = {"motion": "guard", "circle_radius_a": 12.0, "circle_period_tu": 20.0, "guard_speed_u": 3.0}
GUARD_RUN = dict(robots=2, seed=6, anchor=GUARD)  # the guard-dog scene, also the killed run's


def run_interrupted(base: Path) -> dict:
    """The shared run: kill worker 1 at frame ~60, carry on ~100 frames, then Ctrl-C."""
    out = base / "out"
    run = FlockRun(out, write_config(base / "run.toml", **RUN), base)
    try:
        run.wait_frame(KILL_AT, 120)
        procs = {(p["role"], p["robot"]): p for p in run.processes()}
        victim = procs[("worker", KILLED)]["pid"]
        os.kill(victim, signal.SIGKILL)
        killed_at = run.frame
        run.wait_line(lambda line: f"robot {KILLED}: lost" in line, 30, "the administrator to notice the killed worker")
        run.wait_frame(killed_at + CARRY_ON, 60)
        run.ctrl_c()
        code = run.wait(90)
    finally:
        run.kill()
    return {"out": out, "code": code, "lines": run.lines, "procs": procs, "victim": victim}


@pytest.fixture(scope="module")
def started(request, tmp_path_factory):
    """The module's runs (``interrupted``, ``killed``, ``scenes``: five ``flock run`` process
    trees), each group driven on its own thread, all started at once when the first test needs
    one of them: lockstep waits for every answer, so load changes no run, and one run's
    start-up, which costs more than its seconds of frames, overlaps the others'. Only the
    groups the selected tests use are started. ``name ->`` the group's future."""
    groups = {"interrupted": run_interrupted, "killed": run_killed, "scenes": run_scenes}
    wanted = {n for item in request.session.items if item.module is request.module for n in item.fixturenames}
    with concurrent.futures.ThreadPoolExecutor(len(groups)) as pool:
        yield {
            name: pool.submit(body, tmp_path_factory.mktemp(name.replace("_", "-")))
            for name, body in groups.items()
            if name in wanted
        }


@pytest.fixture(scope="module")
def interrupted(started) -> dict:
    return started["interrupted"].result()


@pytest.fixture(scope="module")
def records(interrupted):
    return read_log(interrupted["out"] / "log.bin")


@pytest.fixture(scope="module")
def summary(interrupted):
    return json.loads((interrupted["out"] / "summary.json").read_text())


def frames_of(records):
    return [r for r in records if r["k"] == "frame"]


def test_ctrl_c_stops_every_robot_and_leaves_no_process(interrupted, records, summary):
    assert interrupted["code"] == 130, interrupted["lines"][-10:]
    for (role, robot), p in interrupted["procs"].items():
        assert not alive(p["pid"]), (role, robot)
    assert summary["stop_reason"] == "SIGINT" and not summary["complete"]
    # robots first: the administrator's STOP was acknowledged by both live workers while their
    # links were still up, and both emulated BOLTs decoded a stop as their last command
    stop = next(r for r in records if r["k"] == "stop")
    assert set(stop["acked"]) == {0, 2}
    final = {x["robot"]: x for x in summary["robots_final"]}
    for r in (0, 2):
        assert final[r]["connected"] and final[r]["last_commanded_speed"] == 0 and final[r]["speed_in_effect"] == 0
    assert not final[KILLED]["connected"] and final[KILLED]["speed_in_effect"] == 0
    assert summary["all_stopped"]
    # and after the workers exited, every BOLT was disconnected and still
    assert all(not x["connected"] and x["speed"] == 0 for x in summary["world_after_workers"])
    assert all(code == 0 for name, code in summary["exit_codes"].items() if name != f"worker-{KILLED:02d}")


def test_a_killed_worker_is_noticed_its_robot_stops_the_others_carry_on(records):
    lost = [r for r in records if r["k"] == "event" and r["kind"] == "lost"]
    assert [r["robot"] for r in lost] == [KILLED]
    frames = frames_of(records)
    t_lost = lost[0]["at_ns"]
    after = [f for f in frames if f["t"]["render"] > t_lost]
    assert len(after) >= 80
    # its panoramas stop; the others' keep coming and are acted on with commands to drive
    assert all(KILLED not in f["published"] for f in after)
    for r in (0, 2):
        driving = [
            a
            for f in after
            for a in acks_of(f)
            if a.robot == r and a.state == STATE_DRIVING and a.queued_ns and a.speed > 0
        ]
        assert len(driving) >= 20, r
    # the robot stopped: its link dropped with its worker, the emulated BOLT stopped at once
    # (its speed decays with the BOLT's 0.25 s speed lag); the others still roll
    speeds = np.array([np.frombuffer(f["speed"], "<f8") for f in after])
    assert speeds[-1, KILLED] < 0.01 and speeds[40:, KILLED].max() < 0.05
    assert speeds[-1, [0, 2]].min() > 0.1
    state = next(r for r in records if r["k"] == "state")["robots"]
    assert not state[KILLED]["connected"] and state[KILLED]["drive"]["speed"] == 0


def test_the_emulator_decoded_what_spherov2_sent_for_every_worker(interrupted, records):
    from deploy.run.report import load_run

    acks = load_run(interrupted["out"]).acks  # every answer, also those that came with the stop
    snapshot = next(r for r in records if r["k"] == "state")
    state = snapshot["robots"]
    pal = PaletteConfig(robots=3)
    for r in range(3):
        ident = identity_pattern(r, pal)
        assert tuple(state[r]["front"]) == ident.front == pal.pattern(r).front_rgb
        assert tuple(state[r]["back"]) == ident.back == pal.pattern(r).back_rgb
        assert state[r]["matrix"] == [[list(c) for c in row] for row in ident.matrix()]
        assert state[r]["counts"]["bad_packets"] == 0 and state[r]["counts"]["interval_violations"] == 0
        if r == KILLED:
            continue
        # lockstep: a worker answers after its BOLT acknowledged the command; the newest one
        # acknowledged before the world was asked is the one the BOLT must show
        sent = sorted(
            (a for (robot, _), a in acks.items() if robot == r and a.queued_ns and a.delivered_ns), key=lambda a: a.seq
        )
        last = [a for a in sent if a.delivered_ns <= snapshot["asked_ns"]][-1]
        assert state[r]["last_received"]["heading_deg"] == last.heading_deg
        assert state[r]["last_received"]["speed"] == last.speed == 18  # 0.14 m/s at 2 m/s per 255


def test_the_run_folder(interrupted, summary):
    out = interrupted["out"]
    cfg = tomllib.loads((out / "config.toml").read_text())
    assert cfg["run"]["robots"] == 3 and cfg["world"]["robots"] == 3 and cfg["loop"]["clock"] == "lockstep"
    assert cfg["world"]["dynamics"]["actuation_latency_s"] == pytest.approx(0.6 - 0.075 / 2)
    roles = sorted(
        (p["role"], p["robot"] if p["robot"] is not None else -1)
        for p in json.loads((out / "processes.json").read_text())
    )
    assert roles == [
        ("administrator", -1),
        ("camera", -1),
        ("supervisor", -1),
        ("worker", 0),
        ("worker", 1),
        ("worker", 2),
        ("world", -1),
    ]
    for p in json.loads((out / "processes.json").read_text()):
        assert p["pid"] > 0 and p["host"]
    for key in ("phase", "P", "M", "O", "collisions", "frames", "stale_dropped", "invalid_dropped"):
        assert key in summary, key
    assert summary["phase"] in ("schooling", "milling", "swarming", "bistable")
    assert 0 <= summary["P"] <= 1 and 0 <= summary["M"] <= 1 and 0 <= summary["O"] <= 1
    assert summary["frames"] >= KILL_AT + CARRY_ON and summary["invalid_dropped"] == 0
    lat = summary["latency_ms"]
    assert 0 < lat["p50"] <= lat["p99"] < 1000
    # the emulated rig's delay: configured as the paper's 600 ms, measured from the run
    delay = summary["effective_delay"]
    assert delay["configured_s"] == 0.6 and abs(delay["measured_s"] - 0.6) < 0.06, delay
    assert summary["log"]["tail_bytes"] == 0
    rows = (out / "timeseries.csv").read_text().splitlines()
    assert rows[0].split(",")[:6] == ["frame", "t_s", "t_tu", "P", "M", "O"] and len(rows) == summary["frames"] + 1
    import cv2

    for png in ("metrics.png", "trajectories.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 200, png
    video = cv2.VideoCapture(str(out / "video.avi"))
    n = 0
    while True:
        ok, frame = video.read()
        if not ok:
            break
        n += 1
        assert frame.shape == (600, 960, 3)
    video.release()
    assert n == summary["outputs"]["video"]["done"] >= summary["frames"] // RUN["video_every"] - 1
    recorded = (out / "camera" / "frames.csv").read_text().splitlines()
    assert len(recorded) - 1 == summary["outputs"]["recorder"]["done"] >= summary["frames"] // RUN["record_every"] - 1


def test_replay_agrees_with_the_live_poses(interrupted):
    from deploy.run.replay import replay

    report = replay(interrupted["out"])
    assert report["frames"] >= 20
    assert report["robot_frames_both"] >= 0.95 * report["robot_frames_live"]
    assert report["agreement"] >= 0.95, report
    assert report["position_difference_px"]["p50"] < 0.05
    assert report["error_vs_truth_mm"]["replay"]["p50"] < 2.0  # vision is right, not only repeatable


def run_killed(base: Path) -> dict:
    """The guard-dog scene's lockstep run (``GUARD_RUN``, as ``scenes`` runs it) set to last
    60 s, its administrator killed (SIGKILL) after frame 60."""
    run = FlockRun(
        base / "killed",
        write_config(
            base / "killed.toml",
            **GUARD_RUN,
            duration_s=60.0,
            clock="lockstep",
            record_every=0,
            video_every=0,
            progress_s=0.3,
        ),
        base,
    )
    try:
        run.wait_frame(60, 120)
        procs = run.processes()
        admin = next(p["pid"] for p in procs if p["role"] == "administrator")
        os.kill(admin, signal.SIGKILL)
        code = run.wait(60)
    finally:
        run.kill()
    return {"out": base / "killed", "code": code, "procs": procs}


@pytest.fixture(scope="module")
def killed(started) -> dict:
    return started["killed"].result()


def test_the_log_survives_a_kill_of_the_administrator(killed):
    out = killed["out"]
    assert killed["code"] == 1
    for p in killed["procs"]:
        assert not alive(p["pid"]), p
    reader = LogReader(out / "log.bin")
    recs = list(reader)
    frames = [r for r in recs if r["k"] == "frame"]
    assert recs[0]["k"] == "start" and len(frames) >= 59
    assert [f["frame"] for f in frames] == list(range(len(frames)))  # nothing lost before the tail
    biggest = max(len(json.dumps(f, default=lambda b: "x" * len(b))) for f in frames)
    assert reader.tail_bytes < 2 * biggest  # at most the record being written, torn
    summary = json.loads((out / "summary.json").read_text())
    assert not summary["complete"] and summary["frames"] == len(frames)
    assert summary["all_stopped"]  # the workers stopped their robots when told to exit


def test_lockstep_runs_are_deterministic_for_a_seed(scenes, killed):
    """Same seed, same run: positions bit for bit (a shorter run, here one whose administrator
    was killed, is a prefix of a longer: the guard-dog scene's 3 s, whose anchor moves by what
    vision saw)."""
    a = [f["true_xy"] for f in scenes["guard"]]
    b = [f["true_xy"] for f in frames_of(read_log(killed["out"] / "log.bin"))]
    n = min(len(a), len(b))
    assert len(a) == 120 and n >= 59
    assert a[:n] == b[:n]
    moved = np.frombuffer(a[-1], "<f8") - np.frombuffer(a[0], "<f8")
    assert np.hypot(*moved.reshape(-1, 2).T).min() > 0.05  # they drove (after calibrating)
    assert math.isfinite(moved.sum())


def lockstep_frames(tmp_path, runs: dict[str, dict]) -> dict[str, list[dict]]:
    """Run ``flock run`` in lockstep for each ``name -> settings`` (``[run]`` keys, or tables
    as dicts), all at once, with no recording or video; ``name ->`` the frame records of its
    log."""
    started = {}
    try:
        for name, settings in runs.items():
            cfg = write_config(tmp_path / f"{name}.toml", clock="lockstep", record_every=0, video_every=0, **settings)
            started[name] = FlockRun(tmp_path / name, cfg, tmp_path)
        for run in started.values():
            assert run.wait(240) == 0, run.lines[-10:]
    finally:
        for run in started.values():
            run.kill()
    return {name: frames_of(read_log(tmp_path / name / "log.bin")) for name in runs}


def run_scenes(base: Path) -> dict[str, list[dict]]:
    """The frames of three lockstep runs, for four tests: a moving anchor with 30 virtual
    agents (neither changes what the other's test checks: the anchor's channel is occluded by
    no disc, and the anchor is no disc among the edges), a guard dog, the anchor seen as an
    individual."""
    return lockstep_frames(
        base,
        {
            "anchor-virtual": dict(
                robots=2,
                duration_s=2.0,
                seed=5,
                virtual={"agents": 30, "disc_radius_a": 20.0},
                anchor={"motion": "circle", "circle_radius_a": 10.0, "circle_period_tu": 20.0},
            ),
            "guard": dict(duration_s=3.0, **GUARD_RUN),
            "individual": dict(robots=2, duration_s=1.5, seed=4, anchor={"seen_as": "individual"}),
        },
    )


@pytest.fixture(scope="module")
def scenes(started) -> dict[str, list[dict]]:
    return started["scenes"].result()


def test_a_moving_anchor_is_what_the_workers_see(scenes):
    """``[anchor] motion = "circle"``: the administrator moves the anchor round its configured
    place (10 a, one turn per 20 time units) and every published panorama's anchor points at
    it from the robot's seen pose."""
    from shared.bolt import RADIUS_M, TIME_UNIT_S

    frames = scenes["anchor-virtual"]
    assert len(frames) == 80
    base = np.array(frames[0]["anchor_m"]) - np.array([10 * RADIUS_M, 0.0])  # starts on the +x side
    checked = 0
    for f in frames:
        t_tu = f["scene_ns"] / 1e9 / TIME_UNIT_S
        angle = 2 * math.pi * t_tu / 20.0
        want = base + 10 * RADIUS_M * np.array([math.cos(angle), math.sin(angle)])
        assert np.allclose(f["anchor_m"], want, atol=1e-9), (t_tu, f["anchor_m"], want)
        xy = np.frombuffer(f["seen_xy"], "<f8").reshape(-1, 2)
        h = np.frombuffer(f["seen_h"], "<f8")
        for k, robot in enumerate(f["published"]):
            rise, fall = f["anchor"][k]
            bearing = math.atan2(want[1] - xy[robot, 1], want[0] - xy[robot, 0]) - h[robot]
            centre = 0.5 * (rise + fall)
            assert abs(math.remainder(centre - bearing, 2 * math.pi)) < 1e-6
            checked += 1
    assert checked > 100
    # 2 s = 8 time units: the anchor went 0.4 of a turn round its place
    turned = math.atan2(*(np.array(frames[-1]["anchor_m"]) - base)[::-1])
    assert turned == pytest.approx(2 * math.pi * frames[-1]["scene_ns"] / 1e9 / TIME_UNIT_S / 20.0, abs=1e-6)


def test_a_guard_dog_patrols_around_the_flock_the_camera_sees(scenes):
    """``[anchor] motion = "guard"``: every frame the administrator moves the anchor by the
    simulator's rule (``sim.kernels.guard_dog_step``) around the flock vision saw in the
    frame before, never faster than its speed; the workers' panoramas point at it."""
    from shared.bolt import RADIUS_M, TIME_UNIT_S
    from sim.config import AnchorScene
    from sim.kernels import guard_dog_step

    frames = scenes["guard"]
    assert len(frames) == 120
    guard = AnchorScene(**GUARD).guard(0.025 / TIME_UNIT_S, 1.0)
    base = frames[0]["anchor_m"]
    dog, prev, steps = None, None, []
    for f in frames:
        want = np.array(base)
        if prev is not None:
            first = dog is None
            dog = np.zeros(2) if first else dog
            guard_dog_step(dog, prev[:, 0], prev[:, 1], len(prev), f["scene_ns"] / 1e9 / TIME_UNIT_S, first, guard)
            want = dog * RADIUS_M
        assert np.allclose(f["anchor_m"], want, atol=1e-12), (f["frame"], f["anchor_m"], want)
        xy = np.frombuffer(f["seen_xy"], "<f8").reshape(-1, 2)
        h = np.frombuffer(f["seen_h"], "<f8")
        for k, robot in enumerate(f["published"]):
            rise, fall = f["anchor"][k]
            bearing = math.atan2(want[1] - xy[robot, 1], want[0] - xy[robot, 0]) - h[robot]
            assert abs(math.remainder(0.5 * (rise + fall) - bearing, 2 * math.pi)) < 1e-6
        seen = xy[np.isfinite(xy).all(axis=1)]
        if len(seen):
            prev = seen / RADIUS_M
        steps.append(want)
    hops = np.hypot(*np.diff(np.array(steps[2:]), axis=0).T)
    assert hops.max() <= guard[3] * RADIUS_M + 1e-12  # 3 U at most
    centre = prev.mean(axis=0) * RADIUS_M
    assert np.hypot(*(np.array(frames[-1]["anchor_m"]) - centre)) < 14 * RADIUS_M  # about 12 a from the flock


def test_the_anchor_seen_as_an_individual_is_a_disc_among_the_neighbours(scenes, tmp_path):
    """``[anchor] seen_as = "individual"``: no anchor channel in any published panorama, and
    every panorama is the one of the seen robots with the anchor as one more robot-sized disc
    (occluding and occluded); the workers' model has no anchor term."""
    from deploy.run.config import read_run_config
    from shared.panorama import compute_panoramas

    cfg_path = write_config(tmp_path / "c.toml", robots=3, anchor={"seen_as": "individual"})
    assert read_run_config(cfg_path).loop.model.anchor is False
    frames = scenes["individual"]
    checked = 0
    for f in frames[::3]:
        assert all(a is None for a in f["anchor"])
        if not f["published"]:
            continue
        xy = np.frombuffer(f["seen_xy"], "<f8").reshape(-1, 2)[f["published"]]
        h = np.frombuffer(f["seen_h"], "<f8")[f["published"]]
        want = compute_panoramas(xy, h, radius=0.035, extra_positions=np.array([[0.0, 0.0]]))
        for k in range(len(f["published"])):
            got = np.frombuffer(f["pano"][k], "<f8").reshape(-1, 2)
            assert got.shape == want[k].edges.shape and np.allclose(got, want[k].edges, atol=1e-9)
            checked += 1
    assert checked >= 20


def test_virtual_agents_are_in_the_robots_panoramas(scenes):
    """``[virtual] agents = 30``: simulated individuals step with the robots (mixed reality);
    every published panorama is exactly the one of the seen robots among the virtual agents
    of that frame, and the virtual agents move (they run the loop's model)."""
    from shared.panorama import compute_panoramas

    frames = scenes["anchor-virtual"]
    assert len(frames) == 80
    checked = 0
    for f in frames[::4]:
        virtual = np.frombuffer(f["virtual_xy"], "<f8").reshape(-1, 2)
        assert virtual.shape == (30, 2) and np.all(np.isfinite(virtual))
        if not f["published"]:
            continue
        xy = np.frombuffer(f["seen_xy"], "<f8").reshape(-1, 2)[f["published"]]
        h = np.frombuffer(f["seen_h"], "<f8")[f["published"]]
        want = compute_panoramas(xy, h, radius=0.035, extra_positions=virtual)
        for k in range(len(f["published"])):
            got = np.frombuffer(f["pano"][k], "<f8").reshape(-1, 2)
            assert got.shape == want[k].edges.shape and np.allclose(got, want[k].edges, atol=1e-9)
            checked += 1
    assert checked >= 20
    first = np.frombuffer(frames[0]["virtual_xy"], "<f8").reshape(-1, 2)
    last = np.frombuffer(frames[-1]["virtual_xy"], "<f8").reshape(-1, 2)
    moved = np.hypot(*(last - first).T)
    path = 79 * 0.1 * 0.035  # 79 steps of 0.1 time units at U = a per time unit, in metres
    assert moved.max() <= path + 1e-9 and np.median(moved) > 0.5 * path


@pytest.mark.parametrize(
    "name",
    sorted(
        p.name
        for p in (Path(__file__).resolve().parents[1] / "deploy" / "examples").glob("*.toml")
        if not p.name.startswith(("fleet", "world"))
    ),
)
def test_every_example_run_configuration_loads(name):
    """The run configurations the docs point to load and resolve (unknown keys would raise)."""
    from deploy.run.config import read_run_config

    cfg = read_run_config(Path(__file__).resolve().parents[1] / "deploy" / "examples" / name)
    assert cfg.run.robots == 10

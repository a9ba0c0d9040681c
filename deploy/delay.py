"""``flock calibrate delay --sim``: the loop's perception-to-action delay, measured as the paper
measured it (median 600 ms, so tau = 2.4): the time between a commanded heading change and
the change the camera sees.

On the emulated rig (``--sim``): a realtime world of emulated BOLTs behind spherov2's TCP
relay, driven through the real robot link (:class:`pyrobot.link.SpheroLink`: spherov2's BOLT
client and the latest-wins mailbox), seen through the simulated camera and the
administrator's vision. Every robot holds still (speed 0) and is commanded a series of
heading steps (random sign, 60 to 150 degrees, one step every ``period_s``). The links live in
their own process (as a worker's do: in the camera's process the renderer would hold the GIL
and delay spherov2's sender), which hands every robot's current target to its link once per
frame period of the loop (25 ms), as a worker does, so a step meets the mailbox at a random
phase of spherov2's 75 ms command interval, exactly as in the loop; a new target is handed
over at once.

Per step the delay is ``onset - commanded``: ``commanded`` is the world's scene time when the
step was handed to the link; ``onset`` is where a straight line through the seen heading during
the turn (between 15 % and 85 % of the step, where the BOLT slews at its constant rate) crosses
the heading before the step. Fitting the slew rather than thresholding the first frame that
moved keeps the estimate independent of the frame rate the renderer allows (about 10 frames
per second on a 2-core machine) and of the vision's heading noise (about 1 degree).

The result: every step's delay, per robot and overall (median, p10, p90), against the
configured delay of the emulated rig. On real robots the same measurement needs the camera and
the fleet (``--fleet``, not built: see docs/campaign.md).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import tempfile
import time
from pathlib import Path
from typing import Any

from shared.errors import ConfigError, DeadlineError, InputError

NS = 1_000_000_000


def onset_time(t_s, seen_rad, t_cmd_s: float, start_rad: float, step_rad: float) -> float | None:
    """Where the turn toward ``start + step`` began, from samples ``(t_s, seen_rad)`` after
    ``t_cmd_s``: a least-squares line through the samples between 15 % and 85 % of the step,
    extrapolated back to the start heading. ``None`` if fewer than two samples lie in the turn."""
    import numpy as np

    t = np.asarray(t_s, dtype=float)
    moved = np.angle(np.exp(1j * (np.asarray(seen_rad, dtype=float) - start_rad))) / step_rad  # 0 -> 1
    keep = (t >= t_cmd_s) & (moved > 0.15) & (moved < 0.85)
    if keep.sum() < 2:
        return None
    slope, intercept = np.polyfit(t[keep], moved[keep], 1)
    if slope <= 0:
        return None
    return float(-intercept / slope)


class EmulatedRig:
    """A calibration's emulated rig (a context manager): a realtime world of ``cfg``'s robots,
    their links in their own process (:func:`_driver`, spherov2's client behind the latest-wins
    mailbox, every target handed over each frame period as a worker would), the simulated
    camera and the administrator's vision. ``targets``: each robot's first BOLT heading.
    Inside: ``world`` (a :class:`~sim.world.client.WorldClient`), ``camera`` (a
    :class:`~sim.camera.feed.WorldCamera`), ``vision`` (an
    :class:`~administrator.pipeline.Administrator`), ``send((robot, heading[, speed]))``
    and ``check()`` (raises when the link process died)."""

    def __init__(self, cfg, targets: list[int], seed: int, what: str) -> None:
        self.cfg, self.targets, self.seed, self.what = cfg, [int(x) for x in targets], seed, what

    def __enter__(self) -> "EmulatedRig":
        import contextlib

        import numpy as np

        from administrator.pipeline import Administrator
        from deploy.local import flock_argv, spawn, stop
        from shared.bolt import identity_pattern
        from sim.camera.feed import WorldCamera
        from sim.camera.render import Renderer
        from sim.world.client import WorldClient

        cfg = self.cfg
        robots = cfg.run.robots
        self._es = es = contextlib.ExitStack()
        try:
            d = es.enter_context(tempfile.TemporaryDirectory(prefix="visflock-rig-"))
            path = Path(d) / "config.toml"
            path.write_text(cfg.to_toml(), encoding="utf-8")
            world_proc = spawn(flock_argv("world", "--config", str(path)), ready=True, timeout_s=60)
            es.callback(stop, world_proc, 5)
            ctx = multiprocessing.get_context("spawn")
            self._conn, child_conn = ctx.Pipe()
            info = world_proc.info
            identities = [identity_pattern(r, cfg.admin.palette) for r in range(robots)]
            self._driver = ctx.Process(target=_driver, args=(child_conn, info, robots, identities, self.targets,
                                                             cfg.run.frame_period_s), daemon=True)
            self._driver.start()
            es.callback(self._stop_driver)
            if not self._conn.poll(60):
                raise DeadlineError(f"{self.what}: the robot links did not connect within 60 s")
            hello = self._conn.recv()
            if "error" in hello:
                raise DeadlineError(f"{self.what}: {hello['error']}")
            self.world = es.enter_context(WorldClient(info["control"], timeout_s=10))
            self.camera = es.enter_context(WorldCamera(Renderer(cfg.render, cfg.admin.palette), cfg.placement,
                                                       list(range(robots)), np.random.default_rng([self.seed, 0xCA])))
            self.vision = Administrator(cfg.admin)
        except BaseException:
            es.close()
            raise
        return self

    def send(self, target: tuple) -> None:
        self._conn.send(target)

    def check(self) -> None:
        if not self._driver.is_alive():
            raise DeadlineError(f"{self.what}: the link process exited")

    def _stop_driver(self) -> None:
        try:
            self._conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._driver.join(15)
        if self._driver.is_alive():
            self._driver.terminate()

    def __exit__(self, *exc: object) -> None:
        self._es.close()


def measure_delay_sim(robots: int = 3, steps: int = 12, delay_s: float = 0.6, period_s: float = 2.0,
                      seed: int = 0, timeout_s: float = 600.0, progress=None) -> dict[str, Any]:
    """Heading steps on ``robots`` emulated BOLTs whose rig delay is ``delay_s``; ``steps``
    per robot. Returns the report (see the module docstring)."""
    import numpy as np

    from administrator.frames import Frame
    from deploy.runconfig import read_run_config

    if robots < 1 or steps < 1:
        raise InputError(f"--robots {robots} / --steps {steps}: both must be >= 1")
    if not 0.1 <= period_s <= 60:
        raise InputError(f"--period {period_s!r}: must be in [0.1, 60] seconds")
    cfg = read_run_config(None, {"robots": robots, "delay_s": delay_s, "clock": "realtime", "seed": seed})
    rng = np.random.default_rng([seed, 0xDE1A])
    target = rng.integers(0, 360, robots)
    with EmulatedRig(cfg, list(target), seed, "delay measurement") as rig:
        world, camera, admin = rig.world, rig.camera, rig.vision
        # Robot r steps at phase r / robots of the period, so the steps do not coincide.
        t_first = None
        next_step = np.zeros(robots)
        done = np.zeros(robots, dtype=int)
        trials: list[dict] = []
        open_trials: dict[int, dict] = {}
        deadline = time.monotonic() + timeout_s
        while done.min() < steps or open_trials:
            if time.monotonic() > deadline:
                raise DeadlineError(f"delay measurement: not finished within {timeout_s:g} s")
            rig.check()
            snap = world.snapshot()
            t = snap.scene_ns / NS
            res = admin.process(Frame(camera.render(snap), t, int(snap.frame), "BayerRG10"))
            if t_first is None:
                t_first = t + 1.5  # let every robot reach its first target
                next_step = t_first + period_s * np.arange(robots) / robots
            for r in range(robots):
                seen = float(res.heading_m[r]) if res.state is not None and r < len(res.heading_m) else math.nan
                tr = open_trials.get(r)
                if tr is not None and math.isfinite(seen):
                    tr["t"].append(t)
                    tr["seen"].append(seen)
                    tr["truth"].append(float(snap.headings[r]))
                    if t - tr["t_cmd"] > period_s * 0.9:
                        onset = onset_time(tr["t"], tr["seen"], tr["t_cmd"], tr["start"], tr["step"])
                        truth = onset_time(tr["t"], tr["truth"], tr["t_cmd"], tr["truth_start"], tr["step"])
                        trials.append({"robot": r, "step_deg": round(math.degrees(-tr["step"]), 1),
                                       "delay_s": None if onset is None else onset - tr["t_cmd"],
                                       "true_pose_delay_s": None if truth is None else truth - tr["t_cmd"]})
                        del open_trials[r]
                if tr is None and done[r] < steps and t >= next_step[r] and math.isfinite(seen):
                    step_deg = int(rng.integers(60, 151)) * (1 if rng.random() < 0.5 else -1)
                    target[r] = (target[r] + step_deg) % 360
                    t_cmd = world.snapshot().scene_ns / NS  # scene time when handed over
                    rig.send((r, int(target[r])))
                    # BOLT headings are clockwise: a step of +d degrees turns the world heading by -d
                    open_trials[r] = {"t_cmd": t_cmd, "start": seen, "step": -math.radians(step_deg),
                                      "truth_start": float(snap.headings[r]), "t": [], "seen": [], "truth": []}
                    done[r] += 1
                    next_step[r] += period_s
            if progress:
                progress(len(trials), robots * steps)
    return _report(trials, cfg, robots, steps)


def _driver(conn, info: dict, robots: int, identities, targets: list[int], period_s: float) -> None:
    """The link process: connect every robot (one at a time, as on one adapter), then hand
    each robot's target to its link every ``period_s`` and a new target at once; a target
    is ``(robot, heading)`` (speed 0) or ``(robot, heading, speed byte)``. ``None`` stops
    every robot and closes the links."""
    from pyrobot.link import LinkConfig, SpheroLink

    links = []
    speeds = [0] * robots
    try:
        for r in range(robots):
            link = SpheroLink(LinkConfig(transport="tcp", name=info["names"][r], tcp_host=info["tcp_host"],
                                         tcp_port=info["tcp_port"], bt_adapter=f"delay-{info['tcp_port']}",
                                         identity=identities[r]))
            link.connect(timeout_s=30)
            links.append(link)
        conn.send({"ready": True})
        next_tick = time.monotonic()
        while True:
            if conn.poll(max(0.0, next_tick - time.monotonic())):
                msg = conn.recv()
                if msg is None:
                    break
                r, heading, *speed = msg
                targets[r] = heading
                speeds[r] = speed[0] if speed else 0
                links[r].drive(heading, speeds[r])
                continue
            for r, link in enumerate(links):
                link.drive(targets[r], speeds[r])
            next_tick += period_s
    except Exception as exc:  # reported to the measuring process, which stops
        try:
            conn.send({"error": f"{type(exc).__name__}: {exc}"})
        except OSError:
            pass
    finally:
        for link in links:
            link.close()


def _report(trials: list[dict], cfg, robots: int, steps: int) -> dict[str, Any]:
    import numpy as np

    def stats(values: list[float]) -> dict[str, Any]:
        if not values:
            return {"n": 0}
        v = np.asarray(values)
        return {"n": int(v.size), "median_s": float(np.median(v)), "p10_s": float(np.percentile(v, 10)),
                "p90_s": float(np.percentile(v, 90)), "min_s": float(v.min()), "max_s": float(v.max())}

    ok = [t["delay_s"] for t in trials if t["delay_s"] is not None]
    per_robot = {str(r): stats([t["delay_s"] for t in trials if t["robot"] == r and t["delay_s"] is not None])
                 for r in range(robots)}
    return {"method": "heading steps at speed 0; onset from a line through the seen slew (15-85 % of the step)",
            "configured_delay_s": cfg.run.delay_s, "command_interval_s": cfg.worker.link.command_interval_s,
            "actuation_latency_s": cfg.world.dynamics.actuation_latency_s,
            "steps": len(trials), "unmeasured": sum(t["delay_s"] is None for t in trials),
            "overall": stats(ok), "per_robot": per_robot, "tau_tu": None if not ok else float(np.median(ok)) / 0.25,
            "trials": trials}


def delay_command(args) -> int:
    """``flock calibrate delay``."""
    from tqdm import tqdm

    if not args.sim:
        raise ConfigError("flock calibrate delay: only --sim (the emulated rig) is available in this version")
    with tqdm(total=args.robots * args.steps, unit="step", desc="delay", dynamic_ncols=True) as bar:
        def progress(done: int, total: int) -> None:
            bar.n = done
            bar.refresh()

        report = measure_delay_sim(args.robots, args.steps, args.delay, args.period, args.seed, progress=progress)
    if args.json:
        print(json.dumps(report))
        return 0
    o = report["overall"]
    if o["n"] == 0:
        print("no step measured")
        return 1
    print(f"delay over {o['n']} steps: median {1000 * o['median_s']:.0f} ms (p10 {1000 * o['p10_s']:.0f}, "
          f"p90 {1000 * o['p90_s']:.0f}); configured {1000 * report['configured_delay_s']:.0f} ms; "
          f"tau = {report['tau_tu']:.2f} a/U")
    for r, s in report["per_robot"].items():
        if s["n"]:
            print(f"  robot {r}: median {1000 * s['median_s']:.0f} ms over {s['n']} steps")
    return 0


def register(sub) -> None:
    from deploy.yaw import register as register_yaw

    p = sub.add_parser("calibrate", help="measure the rig: the loop's delay, the robots' yaw offsets")
    csub = p.add_subparsers(dest="calibrate_command", required=True)
    register_yaw(csub)
    d = csub.add_parser("delay", help="heading steps seen by the camera: the delay's distribution (sets tau)")
    d.add_argument("--sim", action="store_true", help="on the emulated rig (world, simulated camera, vision)")
    d.add_argument("--robots", type=int, default=3, help="robots measured at once (default 3)")
    d.add_argument("--steps", type=int, default=12, help="heading steps per robot (default 12)")
    d.add_argument("--period", type=float, default=2.0, help="seconds between a robot's steps (default 2)")
    d.add_argument("--delay", type=float, default=0.6, help="the emulated rig's configured delay, s (default 0.6)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--json", action="store_true")
    d.set_defaults(handler=delay_command)

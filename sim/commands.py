"""``flock sim ...``: simulated runs of the visual model."""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING

from shared.errors import InputError

if TYPE_CHECKING:
    from sim.sweep import SweepSpec


def _finite(text: str) -> float:
    """An argparse ``type``: ``text`` as a finite float (``ArgumentTypeError`` otherwise)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _model_overrides(pairs: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` pairs (``--set att_distance_power=1``) parsed as TOML values (a value
    that is not TOML stays a string)."""
    out: dict[str, object] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise InputError(f"--set {pair!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value
    return out


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by every command that builds model parameters."""
    from shared.model.params import DEFAULT_INTERPRETATION, INTERPRETATIONS, VARIANTS

    p.add_argument(
        "--variant",
        default="supplemented",
        choices=VARIANTS,
        help="which of the paper's panels (default: supplemented)",
    )
    p.add_argument(
        "--interpretation",
        default=DEFAULT_INTERPRETATION,
        choices=sorted(INTERPRETATIONS),
        help=f"reading of the paper's equations (default: {DEFAULT_INTERPRETATION})",
    )
    p.add_argument("--tau", type=_finite, default=None, help="delay tau in a/U (supplemented: 2.4)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any model parameter (see docs/explanations/model.md), repeatable",
    )


def build_params(args: argparse.Namespace, k_att: float | None = None, k_par: float | None = None):
    from shared.model.params import interpretation, with_variant

    params = interpretation(args.interpretation)
    params = with_variant(params, args.variant, delay_tu=args.tau)
    gains = {}
    if k_att is not None:
        gains["k_att"] = k_att
    if k_par is not None:
        gains["k_par"] = k_par
    return params.replace(**gains, **_model_overrides(args.overrides))


def register(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("sim", help="simulate the visual model")
    ssub = sim.add_subparsers(dest="sim_command", required=True, metavar="SUBCOMMAND")

    p = ssub.add_parser("run", help="one simulation, written to a run folder")
    p.add_argument("--k-att", type=_finite, required=True, help="attraction gain")
    p.add_argument("--k-par", type=_finite, required=True, help="alignment gain")
    p.add_argument("--time", type=_finite, default=5000.0, help="duration in a/U (default 5000)")
    p.add_argument(
        "--window", type=_finite, default=None, help="averaging window at the end, a/U (default min(1000, time / 2))"
    )
    p.add_argument("--dt", type=_finite, default=0.1, help="time step in a/U (default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the run's generator")
    p.add_argument("--robots", type=int, default=10, help="number of agents N (default 10)")
    add_model_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="run folder to write (new or empty)")
    p.add_argument("--force", action="store_true", help="write into a folder that holds an earlier result")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(handler=_run)
    register_sweep(ssub)

    st = ssub.add_parser("study", help="all four panels of one reading, scored against the paper's claims")
    st.add_argument("--k-att", default="0.02:0.3:8", help="LO:HI:N (default 0.02:0.3:8)")
    st.add_argument("--k-par", default="0.02:0.3:8", help="LO:HI:N (default 0.02:0.3:8)")
    st.add_argument("--repeats", type=int, default=3, help="runs per grid point (default 3)")
    st.add_argument("--time", type=_finite, default=2000.0, help="duration of grid runs (default 2000)")
    st.add_argument("--window", type=_finite, default=1000.0, help="averaging window (default 1000)")
    st.add_argument("--ref-repeats", type=int, default=10, help="seeds at each reference point (default 10)")
    st.add_argument("--ref-time", type=_finite, default=5000.0, help="duration at the reference points (default 5000)")
    st.add_argument("--dt", type=_finite, default=0.1, help="time step (default 0.1)")
    st.add_argument("--seed", type=int, default=0, help="experiment seed")
    st.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    st.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="run on a Dask cluster")
    add_model_arguments(st)
    st.add_argument("--out", type=Path, required=True, help="study folder (reused to resume)")
    st.add_argument("--json", action="store_true", help="print the claims as JSON")
    st.set_defaults(handler=_study, robots=10, preset=None)

    se = ssub.add_parser(
        "search", help="evolutionary search over readings of the model (see docs/explanations/reproduction.md)"
    )
    se.add_argument("--generations", type=int, default=20, help="generations to add (default 20)")
    se.add_argument("--seeds", type=int, default=3, help="runs per target point (default 3)")
    se.add_argument("--time", type=_finite, default=2000.0, help="duration of each run (default 2000)")
    se.add_argument("--seed", type=int, default=0, help="the search's own generator seed")
    se.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    se.add_argument("--out", type=Path, required=True, help="JSON-lines file (appended; a restart continues)")
    se.set_defaults(handler=_search)

    ds = ssub.add_parser("delay-scan", help="one point's switching between milling and schooling against the delay tau")
    ds.add_argument("--k-att", type=_finite, default=0.20, help="attraction gain (default 0.20: the bistable point)")
    ds.add_argument("--k-par", type=_finite, default=0.25, help="alignment gain (default 0.25)")
    ds.add_argument(
        "--taus", default="0,0.6,1.2,1.8,2.4,3.0", help="delays in a/U, comma-separated (default 0,0.6,1.2,1.8,2.4,3.0)"
    )
    ds.add_argument("--repeats", type=int, default=10, help="runs per delay (default 10)")
    ds.add_argument("--time", type=_finite, default=5000.0, help="duration in a/U (default 5000)")
    ds.add_argument("--window", type=_finite, default=1000.0, help="averaging window at the end (default 1000)")
    ds.add_argument("--dt", type=_finite, default=0.1, help="time step in a/U (default 0.1)")
    ds.add_argument("--robots", type=int, default=10, help="agents per run (default 10)")
    ds.add_argument("--seed", type=int, default=0, help="experiment seed (run r uses (seed, r) at every delay)")
    ds.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    add_model_arguments(ds)
    ds.add_argument("--out", type=Path, required=True, help="folder to write (new or empty)")
    ds.add_argument("--force", action="store_true", help="write into a folder that holds an earlier result")
    ds.add_argument("--json", action="store_true", help="print the per-delay summary as JSON")
    ds.set_defaults(handler=_delay_scan)

    b = ssub.add_parser("bench", help="simulator throughput (agent-steps/s) and the paper preset's projected time")
    b.add_argument("--quick", action="store_true", help="shorter runs (a smoke test, noisier figures)")
    b.add_argument("--json", action="store_true", help="print the figures as JSON")
    b.set_defaults(handler=_bench)

    w = ssub.add_parser(
        "warm", help="compile the simulator's kernels into the shared disk cache (make does it at install)"
    )
    w.set_defaults(handler=_warm)
    from sim.camera.commands import register_render

    register_render(ssub)
    register_scenes(ssub)
    register_anchor(ssub)


def _run(args: argparse.Namespace) -> int:
    from shared.errors import ConfigError
    from shared.folders import claim_folder
    from sim.config import SimConfig
    from sim.run import run_to_folder

    if args.time <= 0:
        raise InputError(f"--time {args.time:g}: must be > 0")
    if args.dt <= 0:
        raise InputError(f"--dt {args.dt:g}: must be > 0")
    if args.robots < 1:
        raise InputError(f"--robots {args.robots}: must be >= 1")
    window = args.window if args.window is not None else min(1000.0, args.time / 2)
    if window <= 0 or window > args.time:
        raise InputError(f"--window {window:g}: must be > 0 and at most --time {args.time:g}")
    params = build_params(args, args.k_att, args.k_par)
    sample = max(args.dt, round(1.0 / args.dt) * args.dt) if args.dt < 1 else args.dt
    try:
        cfg = SimConfig(
            n_agents=args.robots, dt_tu=args.dt, duration_tu=args.time, window_tu=window, sample_every_tu=sample
        )
        params.delay_steps(args.dt)
    except ConfigError as exc:
        raise InputError(
            str(exc)
            .replace("duration_tu", "--time")
            .replace("window_tu", "--window")
            .replace("dt_tu", "--dt")
            .replace("delay_tu", "--tau")
        ) from None
    labels = {"variant": args.variant, "interpretation": args.interpretation}
    claim_folder(args.out, args.force)
    summary = run_to_folder(params, cfg, args.seed, args.out, labels)
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{summary['phase']}: P={summary['P']:.3f} M={summary['M']:.3f} O={summary['O']:.3f} "
            f"collisions={summary['collisions']:.1%}  -> {args.out}"
        )
    return 0


PRESETS = {
    "quick": dict(k_att="0:0.3:11", k_par="0:0.3:11", repeats=3, time=2000.0, window=500.0),
    "paper": dict(k_att="0:0.3:31", k_par="0:0.3:31", repeats=10, time=5000.0, window=1000.0),
}
SWEEP_DEFAULTS = dict(k_att="0:0.3:16", k_par="0:0.3:16", repeats=10, time=5000.0, window=1000.0)


def register_sweep(ssub: argparse._SubParsersAction) -> None:
    p = ssub.add_parser("sweep", help="phase diagram over the (k_att, k_par) plane, resumable")
    p.add_argument("--k-att", default=None, help="LO:HI:N (default 0:0.3:16)")
    p.add_argument("--k-par", default=None, help="LO:HI:N (default 0:0.3:16)")
    p.add_argument("--repeats", type=int, default=None, help="runs per point (default 10)")
    p.add_argument("--time", type=_finite, default=None, help="duration in a/U (default 5000)")
    p.add_argument("--window", type=_finite, default=None, help="averaging window at the end (default 1000)")
    p.add_argument("--dt", type=_finite, default=0.1, help="time step in a/U (default 0.1)")
    p.add_argument("--robots", type=int, default=10, help="agents per run (default 10)")
    p.add_argument("--seed", type=int, default=0, help="experiment seed (repeat r uses (seed, r))")
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="quick: 11x11, 3 repeats, T=2000; paper: 31x31, 10 repeats, T=5000, last 1000",
    )
    p.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="run on a Dask cluster")
    add_model_arguments(p)
    variant = p._option_string_actions["--variant"]
    variant.choices = (*variant.choices, "all")
    variant.help = "which of the paper's panels, or all four (default: supplemented)"
    p.add_argument("--out", type=Path, required=True, help="sweep folder (reused to resume)")
    p.add_argument("--json", action="store_true", help="print a summary as JSON")
    p.set_defaults(handler=_sweep)


def sweep_specs(args: argparse.Namespace) -> list[tuple[str, SweepSpec]]:
    """The sweep(s) the arguments ask for: one per variant."""
    from shared.errors import ConfigError
    from shared.model.params import VARIANTS
    from sim.config import SimConfig
    from sim.sweep import SweepSpec, parse_axis

    chosen = dict(SWEEP_DEFAULTS)
    if args.preset:
        chosen.update(PRESETS[args.preset])
    for key in chosen:
        value = getattr(args, key)
        if value is not None:
            chosen[key] = value
    if chosen["time"] <= 0:
        raise InputError(f"--time {chosen['time']:g}: must be > 0")
    if not 0 < chosen["window"] <= chosen["time"]:
        raise InputError(f"--window {chosen['window']:g}: must be > 0 and at most --time {chosen['time']:g}")
    if chosen["repeats"] < 1:
        raise InputError(f"--repeats {chosen['repeats']}: must be >= 1")
    if args.robots < 1:
        raise InputError(f"--robots {args.robots}: must be >= 1")
    if args.dt <= 0:
        raise InputError(f"--dt {args.dt:g}: must be > 0")
    k_att = parse_axis("--k-att", chosen["k_att"])
    k_par = parse_axis("--k-par", chosen["k_par"])
    sample = max(args.dt, round(1.0 / args.dt) * args.dt) if args.dt < 1 else args.dt
    variants = VARIANTS if args.variant == "all" else (args.variant,)
    specs = []
    for variant in variants:
        sub = argparse.Namespace(**{**vars(args), "variant": variant})
        params = build_params(sub)
        try:
            cfg = SimConfig(
                n_agents=args.robots,
                dt_tu=args.dt,
                duration_tu=chosen["time"],
                window_tu=chosen["window"],
                sample_every_tu=sample,
            )
            params.delay_steps(args.dt)
        except ConfigError as exc:
            raise InputError(
                str(exc)
                .replace("duration_tu", "--time")
                .replace("window_tu", "--window")
                .replace("dt_tu", "--dt")
                .replace("delay_tu", "--tau")
            ) from None
        labels = {"variant": variant, "interpretation": args.interpretation, "overrides": list(args.overrides)}
        specs.append((variant, SweepSpec(k_att, k_par, chosen["repeats"], args.seed, params, cfg, labels)))
    return specs


def _sweep(args: argparse.Namespace) -> int:
    import pyarrow as pa

    from shared.progress import bar, set_done
    from sim.report import write_sweep_outputs, write_variants_figure
    from sim.sweep import run_sweep, runs_table, write_table

    specs = sweep_specs(args)
    total_steps = sum(s.agent_steps for _, s in specs)
    print(
        f"{len(specs)} sweep(s), {sum(len(s.points()) for _, s in specs)} points, {total_steps:.3g} agent-steps",
        file=sys.stderr,
    )
    results = []
    for variant, spec in specs:
        out = args.out / variant if len(specs) > 1 else args.out
        with bar(len(spec.points()), variant, unit="point") as line:
            arrays = run_sweep(
                spec,
                out,
                workers=args.workers,
                scheduler=args.scheduler,
                progress=lambda done, total: set_done(line, done),
            )
        summary = write_sweep_outputs(out, spec, arrays, workers=args.workers)
        results.append((variant, spec, arrays, summary))
    if len(results) > 1:
        write_variants_figure(args.out / "phase_diagrams.png", [(v, a) for v, _, a, _ in results])
        # every panel's runs in one table beside the panels' folders (the variant column tells them apart)
        table = pa.concat_tables([runs_table(s, a) for _, s, a, _ in results])
        write_table(
            args.out,
            table.replace_schema_metadata({"sweeps_json": json.dumps([s.to_json() for _, s, _, _ in results])}),
        )
    report = {v: s for v, _, _, s in results}
    if args.json:
        print(json.dumps(report if len(report) > 1 else next(iter(report.values()))))
    else:
        for variant, summary in report.items():
            print("\n".join(sweep_result_lines(variant, summary)))
    return 0


def sweep_result_lines(variant: str, summary: dict) -> list[str]:
    """What ``flock sim sweep`` says at the end of one variant, each line readable alone:
    where the results are, then per reference point of the paper its gains, how its runs
    ended and how many ended in the phase the paper reports there. ``summary``: the sweep's
    summary.json (:func:`sim.report.write_sweep_outputs`)."""
    grid = summary["grid"]
    lines = [
        f"{variant}: {len(grid['k_att'])} x {len(grid['k_par'])} points, {grid['repeats']} runs each;"
        f" phase diagram, figures and tables in {summary['folder']}"
    ]
    for name, ref in summary["reference_points"].items():
        ended = ", ".join(f"{phase} in {n}" for phase, n in ref["counts"].items() if n)
        agree = f"{ref['agreement']} of {ref['runs']} agree"
        verdict = "as the paper reports" if ref["agreement"] == ref["runs"] else f"the paper reports {name} ({agree})"
        lines.append(
            f"{variant}: reference point {name} (k_att {ref['k_att']:g}, k_par {ref['k_par']:g}): "
            f"{ended} of {ref['runs']} runs; {verdict}"
        )
    return lines


def _warm(args: argparse.Namespace) -> int:
    from shared.compile import COMPILE_TIMES_S, cache_root
    from sim.run import warm_kernels

    seconds = warm_kernels()
    what = f"compiled in {seconds:.0f} s" if COMPILE_TIMES_S else "already compiled"
    print(f"simulator kernels {what} (cache {cache_root()})", file=sys.stderr)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from shared.progress import bar, set_done
    from sim.bench import run_bench

    with bar(None, "benchmarking", unit="step") as line:

        def progress(done: int, total: int, step: str) -> None:
            line.total = total
            line.set_postfix_str(step, refresh=False)
            set_done(line, done)

        figures = run_bench(quick=args.quick, progress=progress)
    if args.json:
        print(json.dumps(figures))
        return 0
    print("agent-steps/s   vectorised   one-run loop   ratio")
    for n, rate in figures["agent_steps_per_s"].items():
        loop = figures["loop_agent_steps_per_s"][n]
        print(f"N = {n:>4}      {rate:11.3g}   {loop:12.3g}   {rate / loop:6.0f}x")
    print(f"N = 10 on all {figures['cores']} cores: {figures['agent_steps_per_s_all_cores']['10']:.3g} agent-steps/s")
    print(
        f"--preset paper ({figures['paper_preset_agent_steps']:.2g} agent-steps): projected "
        f"{figures['paper_preset_projected_s'] / 60:.0f} min; peak RSS {figures['peak_rss_mb']:.0f} MB"
    )
    mr = figures["mixed_reality_per_frame"]
    print(
        f"mixed reality, {mr['virtual']} virtual agents + {mr['robots']} robots, one core: {mr['total_ms']:.2f} ms "
        f"per frame (step {mr['virtual_step_ms']:.2f}, robots' panoramas {mr['robot_panoramas_ms']:.2f}; "
        f"camera period {mr['camera_period_ms']:.2f} ms)"
    )
    return 0


def _study(args: argparse.Namespace) -> int:
    from shared.progress import bar, set_done
    from sim.config import SimConfig
    from sim.report import reference_runs
    from sim.reproduction import claims_markdown, summarise_reference_runs, write_study, write_study_tables
    from sim.sweep import REFERENCE_POINTS, SweepSpec, run_sweep

    if args.ref_repeats < 1:
        raise InputError(f"--ref-repeats {args.ref_repeats}: must be >= 1")
    if args.ref_time <= 0 or args.ref_time < args.window:
        raise InputError(f"--ref-time {args.ref_time:g}: must be > 0 and at least --window {args.window:g}")
    specs = sweep_specs(argparse.Namespace(**{**vars(args), "variant": "all"}))
    panels = {}
    for variant, spec in specs:
        with bar(len(spec.points()), variant, unit="point") as line:
            panels[variant] = run_sweep(
                spec,
                args.out / variant,
                workers=args.workers,
                scheduler=args.scheduler,
                progress=lambda done, total: set_done(line, done),
            )
    supp = dict(specs)["supplemented"]
    ref_spec = SweepSpec(
        supp.k_att,
        supp.k_par,
        args.ref_repeats,
        args.seed,
        supp.params,
        SimConfig(
            n_agents=supp.sim.n_agents,
            dt_tu=supp.sim.dt_tu,
            duration_tu=args.ref_time,
            window_tu=args.window,
            sample_every_tu=supp.sim.sample_every_tu,
        ),
        supp.labels,
    )

    def measure_refs(spec: SweepSpec, desc: str) -> dict:
        refs = {}
        with bar(len(REFERENCE_POINTS), desc, unit="point") as line:
            for name in REFERENCE_POINTS:
                runs, _ = reference_runs(spec, name, record=False)
                refs[name] = summarise_reference_runs(runs)
                line.update(1)
        return refs

    refs = measure_refs(ref_spec, "reference points")
    # The time step must not matter: the same points, the same seeds, dt halved.
    half = SweepSpec(
        ref_spec.k_att,
        ref_spec.k_par,
        ref_spec.repeats,
        ref_spec.seed,
        ref_spec.params,
        SimConfig(
            n_agents=ref_spec.sim.n_agents,
            dt_tu=ref_spec.sim.dt_tu / 2,
            duration_tu=ref_spec.sim.duration_tu,
            window_tu=ref_spec.sim.window_tu,
            sample_every_tu=ref_spec.sim.sample_every_tu,
        ),
        ref_spec.labels,
    )
    refs_half_dt = measure_refs(half, f"reference points, dt = {half.sim.dt_tu:g}")
    label = f"{args.interpretation} {' '.join(args.overrides)}".strip()
    report = write_study(args.out, label, panels, refs, refs_half_dt)
    write_study_tables(
        args.out,
        [variant for variant, _ in specs],
        {ref_spec.sim.dt_tu: refs, half.sim.dt_tu: refs_half_dt},
        args.seed,
        {"interpretation": args.interpretation, "overrides": " ".join(args.overrides)},
    )
    if args.json:
        print(json.dumps(report))
    else:
        print(claims_markdown(report["claims"]))
    return 0


def _delay_scan(args: argparse.Namespace) -> int:
    import os

    from shared.errors import ConfigError
    from shared.folders import claim_folder
    from shared.progress import bar, set_done
    from sim.config import SimConfig
    from sim.delayscan import delay_scan, summarise, write_outputs

    try:
        taus = [float(v) for v in args.taus.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"--taus {args.taus!r}: expected comma-separated numbers") from None
    if args.repeats < 1:
        raise InputError(f"--repeats {args.repeats}: must be >= 1")
    if args.robots < 1:
        raise InputError(f"--robots {args.robots}: must be >= 1")
    sample = max(args.dt, round(1.0 / args.dt) * args.dt) if args.dt < 1 else args.dt
    params = build_params(args, args.k_att, args.k_par)
    try:
        cfg = SimConfig(
            n_agents=args.robots, dt_tu=args.dt, duration_tu=args.time, window_tu=args.window, sample_every_tu=sample
        )
    except ConfigError as exc:
        raise InputError(
            str(exc).replace("duration_tu", "--time").replace("window_tu", "--window").replace("dt_tu", "--dt")
        ) from None
    try:
        for tau in taus:
            params.replace(delay_tu=tau).delay_steps(args.dt)
    except ConfigError as exc:
        raise InputError(f"--taus: {exc}".replace("delay_tu", "tau")) from None
    claim_folder(args.out, args.force)
    workers = args.workers or os.cpu_count() or 1
    with bar(len(taus), "delays", unit="tau") as line:
        table = delay_scan(
            params,
            cfg,
            args.seed,
            args.repeats,
            taus,
            workers=min(workers, len(taus)),
            progress=lambda k: set_done(line, k),
        )
    summary = summarise(table)
    title = (
        f"{args.variant} ({args.interpretation}) at k_att {args.k_att:g}, k_par {args.k_par:g}: "
        f"{args.repeats} runs of {args.time:g} a/U per delay"
    )
    write_outputs(args.out, table, summary, title)
    if args.json:
        print(json.dumps(summary))
    else:
        for s in summary.values():
            counts = ", ".join(f"{p} {n}" for p, n in s["counts"].items())
            across = "bistable across runs" if s["bistable_across_runs"] else "not bistable across runs"
            print(
                f"tau {s['tau']:g}: {counts}; {across}; schooling {s['schooling_fraction']:.0%}, "
                f"milling {s['milling_fraction']:.0%} of the window; "
                f"{s['switches_per_1000_tu']:.2f} switches per 1000 a/U ({s['runs_that_switched']} of {s['runs']} runs switched); "
                f"collisions {s['collisions_whole_run']:.1%} of the run"
            )
        print(f"table, summary and figure in {args.out}", file=sys.stderr)
    return 0


def _search(args: argparse.Namespace) -> int:
    from shared.progress import bar, set_done
    from sim.search import run_search

    if args.generations < 1 or args.seeds < 1 or args.time <= 0:
        raise InputError("--generations, --seeds and --time must be positive")

    with bar(None, "search", unit="candidate") as line:

        def progress(done: int, total: int, best: dict) -> None:
            line.total = total
            line.set_postfix_str(f"best score {best['score']:.3f}", refresh=False)
            set_done(line, done)

        rows = run_search(args.out, args.generations, args.seed, args.time, args.seeds, args.workers, progress=progress)
    best = max(rows, key=lambda r: r["score"])
    print(json.dumps({"candidates": len(rows), "best": best}))
    return 0


def _scenes(args: argparse.Namespace) -> int:
    from shared.folders import claim_folder
    from shared.progress import bar
    from sim.scenes import run_scenes, scenes

    overrides = _model_overrides(args.overrides)
    claim_folder(args.out, args.force)
    names = [s.name for s in scenes(args.time)] if not args.only else args.only.split(",")
    with bar(len(names), "scenes", unit="scene") as line:

        def progress(name: str) -> None:
            line.set_postfix_str(name, refresh=False)
            line.update(1)

        report = run_scenes(
            args.k_att,
            args.k_par,
            args.seeds,
            args.time,
            args.robots,
            args.out,
            args.only.split(",") if args.only else None,
            args.seed,
            progress=progress,
            overrides=overrides,
        )
    if args.json:
        print(json.dumps(report))
        return 0
    for name, r in report["scenes"].items():
        phases = ", ".join(f"{k} {v}" for k, v in r["phases"].items())
        print(
            f"{name:11s} {phases:32s} P {r['P']:.2f}  M {r['M']:.2f}  O {r['O']:.2f}  collisions {r['collisions']:5.1%}"
            f"  flock-anchor {r['anchor_distance_a']:6.1f} a"
        )
    print(f"figures and scenes.json in {args.out}")
    return 0


def register_scenes(ssub: argparse._SubParsersAction) -> None:
    p = ssub.add_parser("scenes", help="the paper's future-work scenes (moving anchors, guard dog, extensions)")
    p.add_argument("--k-att", type=_finite, default=0.07, help="attraction gain (default 0.07)")
    p.add_argument("--k-par", type=_finite, default=0.16, help="alignment gain (default 0.16)")
    p.add_argument("--seeds", type=int, default=10, help="runs per scene (default 10)")
    p.add_argument("--time", type=_finite, default=1200.0, help="duration of each run, a/U (default 1200)")
    p.add_argument("--robots", type=int, default=10, help="agents N (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", default=None, help="comma-separated scene names (default: all)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a model parameter in every scene (see docs/explanations/model.md), repeatable",
    )
    p.add_argument("--out", type=Path, required=True, help="folder for the figures and scenes.json (new or empty)")
    p.add_argument("--force", action="store_true", help="write into a folder that holds an earlier result")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_scenes)


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"{name} {text!r}: expected comma-separated numbers") from None


def _anchor(args: argparse.Namespace) -> int:
    from shared.folders import claim_folder
    from shared.progress import bar
    from sim.anchorstudy import ROBOT_RUN_TU, run_anchor_study

    radii = _floats(args.radii, "--radii")
    taus = _floats(args.taus, "--taus")
    lone_time = ROBOT_RUN_TU if args.lone_time is None else args.lone_time
    claim_folder(args.out, args.force)
    total = 1 + len(radii) * len(taus) + (3 * len(radii) if args.efference else 0)
    with bar(total, "anchor", unit="step") as line:

        def progress(name: str) -> None:
            line.set_postfix_str(name, refresh=False)
            line.update(1)

        report = run_anchor_study(
            args.out,
            radii,
            taus,
            args.seeds,
            args.ref_time,
            lone_time,
            _model_overrides(args.overrides),
            progress,
            args.efference,
        )
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"a lone agent, {report['lone_time_tu']:g} a/U from within 2 a of the anchor: farthest distance (a)")
    print("  anchor   tau  noise   median    p90    max   beyond the arena")
    for x in report["lone_agent"]:
        print(
            f"  {x['anchor_radius_a']:6g} {x['tau']:5g} {x['k_noise']:6g} {x['reach_median_a']:8.1f} "
            f"{x['reach_p90_a']:6.1f} {x['reach_max_a']:6.1f}   {x['beyond_arena']:.0%}"
        )
    print("its orbit, started 5 % outside: radial half range over the first and second half of 300 a/U")
    for x in report["orbit"]:
        print(
            f"  anchor {x['anchor_radius_a']:g} a, tau {x['tau']:g}: orbit {x['orbit_radius_a']:.1f} a, "
            f"{x['amplitude_first_a']:.2f} -> {x['amplitude_second_a']:.2f} a, closest {x['closest_a']:.1f} a"
        )
    print(f"the flock ({report['seeds']} seeds, {report['ref_time_tu']:g} a/U)")
    for x in report["reference_points"]:
        phases = ", ".join(f"{k} {v}" for k, v in x["phases"].items())
        print(f"  anchor {x['anchor_radius_a']:g} a, tau {x['tau']:g}, {x['point']:9s} point: {phases}")
    for x in report["perfect_mill"]:
        phases = ", ".join(f"{k} {v}" for k, v in x["phases"].items())
        print(f"  anchor {x['anchor_radius_a']:g} a, tau {x['tau']:g}, from a perfect mill: {phases}")
    for x in report.get("efference", []):
        phases = ", ".join(f"{k} {v}" for k, v in x["phases"].items())
        print(
            f"  anchor {x['anchor_radius_a']:g} a, tau {x['tau']:g} with an efference copy, {x['point']:9s} point: "
            f"{phases}"
        )
    print(f"anchor.json and anchor.png in {args.out}")
    return 0


def register_anchor(ssub: argparse._SubParsersAction) -> None:
    p = ssub.add_parser("anchor", help="the anchor alone and with the delay (lone agent, orbit, flock)")
    p.add_argument("--radii", default="1,2,4,8", help="anchor disc radii in a, comma-separated (default 1,2,4,8)")
    p.add_argument("--taus", default="0,0.6,1.2,2.4", help="delays in a/U, comma-separated (default 0,0.6,1.2,2.4)")
    p.add_argument("--seeds", type=int, default=10, help="flock runs per case (default 10; lone agent: at least 20)")
    p.add_argument("--ref-time", type=_finite, default=5000.0, help="flock run length, a/U (default 5000)")
    # the default, ROBOT_RUN_TU, is read by the handler: importing the study here would load
    # the simulator on every `flock --help`
    p.add_argument(
        "--lone-time", type=_finite, default=None, help="lone agent run length, a/U (default 960: the paper's 240 s)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a model parameter everywhere (see docs/explanations/model.md), repeatable",
    )
    p.add_argument(
        "--efference",
        action="store_true",
        help="also the reference points with the delayed scene in the current body frame (delay_frame = current)",
    )
    p.add_argument("--out", type=Path, required=True, help="folder for anchor.json and anchor.png (new or empty)")
    p.add_argument("--force", action="store_true", help="write into a folder that holds an earlier result")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_anchor)

"""``flock campaign --sim``: the paper's robot experiments over a gain grid on the emulated rig,
and their comparison with the simulator.

The paper ran five 240-second experiments per gain point, built the robots' phase diagram and
compared it with the simulated one (image MSE 2.48 %). A campaign does the same on the emulated
rig (``--sim``: world, simulated camera, vision, workers, spherov2, emulated BOLTs): one
``flock run`` per (point, repeat), each in its own run folder under ``runs/``, then the
experimental and the simulated phase diagrams and their comparison (:mod:`deploy.campaign.grid`).

Resumable: a run folder with a complete summary is kept; an incomplete one (the campaign was
killed during it) is cleared and run again. Between runs the emulated robots are repositioned
by starting the next run's world from its seed: repeat ``r`` uses seed ``seed + r`` at every
point (the same start positions across the grid, as in a sweep).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from deploy.campaign.grid import CampaignSpec, compare, complete_summary, prepare_folder, run_config
from deploy.run.supervisor import Supervisor
from shared.errors import InputError


def run_campaign(
    spec: CampaignSpec,
    out: Path,
    progress: Callable[[int, int, str], None] | None = None,
    stop: Callable[[], bool] = lambda: False,
) -> dict[str, Any]:
    """Run every missing run of ``spec`` in ``out``, then build and compare the diagrams.

    ``progress(done, total, text)`` after every run; ``stop()`` is asked between runs (a
    campaign stopped there resumes with the same command). Returns the comparison (see the
    module docstring), also written to ``out/comparison.json``.
    """
    out = Path(out)
    prepare_folder(out, spec)
    runs = spec.runs()
    summaries: dict[tuple[int, int, int], dict] = {}
    failed: list[str] = []
    for n, (i, j, r) in enumerate(runs):
        folder = out / "runs" / spec.run_name(i, j, r)
        summary = complete_summary(folder)
        if summary is None:
            if stop():
                break
            if folder.exists():
                shutil.rmtree(folder)  # killed during this run: run it again from the start
            cfg = run_config(spec, i, j, r)
            log = out / "runs" / f"{spec.run_name(i, j, r)}.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            with open(log, "w", encoding="utf-8") as fh:

                def say(text: str) -> None:
                    fh.write(text + "\n")
                    fh.flush()

                say(f"repositioning: the world starts the robots from seed {cfg.run.seed}")
                summary = Supervisor(cfg, folder, say).run()
            if not (summary.get("complete") and summary.get("all_stopped")):
                failed.append(spec.run_name(i, j, r))
                summary = None
        if summary is not None:
            summaries[(i, j, r)] = summary
        if progress:
            text = "" if summary is None else f"{summary.get('phase')} at ({spec.k_att[i]:g}, {spec.k_par[j]:g})"
            progress(n + 1, len(runs), text)
    if len(summaries) < len(runs):
        missing = len(runs) - len(summaries)
        raise InputError(
            f"{missing} of {len(runs)} runs are not complete"
            + (f" (failed: {', '.join(failed)}; logs in {out / 'runs'})" if failed else "")
            + "; run the same command again to continue"
        )
    return compare(out, spec, summaries)

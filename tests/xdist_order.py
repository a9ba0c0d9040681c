"""The order in which ``make test``'s computing pass hands modules to pytest-xdist's workers:
the long ones first (longest-processing-time-first), so that none of them starts last and runs
alone on one core while the other core has nothing left to do.

Loaded by the computing pass with ``-p tests.xdist_order --no-loadscope-reorder`` (``tests/passes.py``).
Under ``--dist loadfile`` a module is one unit of work, handed out in collection order once
``--no-loadscope-reorder`` is given; xdist's default order, by number of tests, puts a long
module of one or two tests (``test_run_vs_sim``: two ``flock run`` of 400 frames, about 50 s)
at the very end. :data:`LONGEST_FIRST` are the computing pass's longest modules, by wall time measured in
the pass; every other module follows them, the one with more tests first (xdist's default).
A module renamed or gone from the list only loses its place, nothing else.
"""

from __future__ import annotations

from collections import Counter

import pytest

# by wall time in the computing pass (2 cores, other work beside it), longest first: from about 50 s
# (test_run_vs_sim; test_worker_stateful about 65 s when its examples run) down to about 10 s;
# the first two start at once, one on each worker
LONGEST_FIRST = (
    "test_run_vs_sim.py",
    "test_worker_stateful.py",
    "test_sim_agreement.py",
    "test_sweep.py",
    "test_export.py",
    "test_warm.py",
    "test_lens_calibration.py",
    "test_sweep_table.py",
    "test_colour_foreign.py",
    "test_reproduction.py",
    "test_fleet_schema.py",
)


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Reorders ``items`` in place, each module's tests kept together and in their order (a
    stable sort on a key shared by a module's tests)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    tests = Counter(str(item.path) for item in items)

    def key(item: pytest.Item) -> tuple[int, int, str]:
        if item.path.name in rank:
            return rank[item.path.name], 0, ""
        return len(rank), -tests[str(item.path)], str(item.path)

    items.sort(key=key)

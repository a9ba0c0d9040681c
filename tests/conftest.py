"""Test configuration: fixtures every test shares, and --runslow, which runs the long
reproductions that CI runs only in reduced form.

``make test`` runs the suite in two passes side by side (``tests/passes.py``): the ``rig`` tests
one at a time, and beside them every other test under pytest-xdist on every core (``--dist
loadfile``: a module's tests and its module fixtures stay in one process) under SCHED_IDLE, on
the CPU time the rigs leave. A module marks itself ``pytestmark = pytest.mark.rig`` when it
drives processes against the wall clock (an emulated rig in real time, a fleet, a timed link):
their deadlines and measured delays hold on a loaded 2-core machine, not beside another rig.
The computing pass hands its longest modules out first (``tests/xdist_order.py``).

A process started from a thread other than the test's gets ``env=`` explicitly: with
``env=None`` CPython's vfork child execs the shared ``environ``, which fixtures on the main
thread change meanwhile (``monkeypatch.setenv``), and exec then fails with EFAULT.

The checkout under test comes first on ``sys.path`` through ``pythonpath`` in pyproject's
``[tool.pytest.ini_options]``, not from here.
"""

from __future__ import annotations

import pytest

# fixtures that live with their helpers: bus_address (a private D-Bus daemon) in bluezhelp
pytest_plugins = ["bluezhelp"]


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow (make test-full)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def lock_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch):
    """Adapter lock files (``VISFLOCK_LOCK_DIR``) of the test's links and workers, and of every
    process it starts, go to a directory of its own, so a test never contends with a real
    rig's workers or with another test for ``/tmp/visflock-bt-*.lock``. Every test, not only
    those known to open a link: one missed would share ``/tmp``. Returns the directory."""
    path = tmp_path_factory.mktemp("locks")
    monkeypatch.setenv("VISFLOCK_LOCK_DIR", str(path))
    return path

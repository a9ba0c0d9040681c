"""Test configuration: fixtures every test shares, and --runslow, which runs the long
reproductions that CI runs only in reduced form.

``make test`` runs the suite in two passes side by side (``tests/passes.py``): the ``rig`` tests
one at a time, and beside them every other test under pytest-xdist on every core (``--dist
loadfile``: a module's tests and its module fixtures stay in one process) under SCHED_IDLE, on
the CPU time the rigs leave. A module marks itself ``pytestmark = pytest.mark.rig`` when it
drives processes against the wall clock (an emulated rig in real time, a fleet, a timed link):
their deadlines and measured delays hold on a loaded 2-core machine, not beside another rig.
A rig module whose deadlines sit at the edge of what a loaded machine gives (an attack on a
run, a frozen administrator, a fleet's watchdogs, a delay calibration's frames) marks itself
``alone`` as well: it runs last in the rig pass, once the computing pass has ended
(``VISFLOCK_COMPUTING_PASS_PID``), since even an idle-policy neighbour costs a rig some 10 %
(the rig pass takes 30-40 s longer beside it).
The computing pass hands its longest modules out first (``tests/xdist_order.py``).

A process started from a thread other than the test's gets ``env=`` explicitly: with
``env=None`` CPython's vfork child execs the shared ``environ``, which fixtures on the main
thread change meanwhile (``monkeypatch.setenv``), and exec then fails with EFAULT.

The checkout under test comes first on ``sys.path`` through ``pythonpath`` in pyproject's
``[tool.pytest.ini_options]``, not from here.
"""

from __future__ import annotations

import os
import time

import pytest

from tests.passes import BESIDE_ENV

from runhelp import alive

# the computing pass takes 2 to 4 minutes; a test marked alone waits no longer than this for it
ALONE_WAIT_S = 600.0

# fixtures that live with their helpers: bus_address (a private D-Bus daemon) in bluezhelp
pytest_plugins = ["bluezhelp"]


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # the tests that want the machine to themselves last, so that they rarely wait (below)
    items[:] = [i for i in items if "alone" not in i.keywords] + [i for i in items if "alone" in i.keywords]
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow (make test-full)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def pytest_runtest_setup(item: pytest.Item) -> None:
    """A test marked ``alone`` starts once the computing pass beside the rig pass has ended."""
    pid = os.environ.get(BESIDE_ENV)
    if pid and "alone" in item.keywords:
        wait_until_ended(int(pid), ALONE_WAIT_S)


def wait_until_ended(pid: int, timeout_s: float) -> bool:
    """Whether process ``pid`` (not ours: polled) ended, or is a zombie, within ``timeout_s``;
    past it the test runs anyway, beside it, rather than the suite hang."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive(pid):
            return True
        time.sleep(0.2)
    return False


@pytest.fixture(autouse=True)
def lock_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch):
    """Adapter lock files (``VISFLOCK_LOCK_DIR``) of the test's links and workers, and of every
    process it starts, go to a directory of its own, so a test never contends with a real
    rig's workers or with another test for ``/tmp/visflock-bt-*.lock``. Every test, not only
    those known to open a link: one missed would share ``/tmp``. Returns the directory."""
    path = tmp_path_factory.mktemp("locks")
    monkeypatch.setenv("VISFLOCK_LOCK_DIR", str(path))
    return path

"""Helpers for the closed-loop tests: real processes on loopback, random ports, deadlines.

Nothing here sleeps to "let things connect": every wait polls a condition with a deadline.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

from deploy.processes import Child, flock_argv, spawn, stop
from sim.world.client import WorldClient


def wait_for(
    condition: Callable[[], object],
    timeout_s: float,
    what: str,
    poll_s: float = 0.01,
    between: Callable[[], object] | None = None,
):
    """Poll ``condition`` until truthy (returned) or raise AssertionError after ``timeout_s``.
    ``between`` runs between polls (e.g. serving the administrator's control plane)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        if between is not None:
            between()
        else:
            time.sleep(poll_s)


@contextlib.contextmanager
def world_process(robots: int, clock: str, *extra: str) -> Iterator[tuple[Child, dict, WorldClient]]:
    child = spawn(flock_argv("world", "--robots", str(robots), "--clock", clock, *extra), ready=True, timeout_s=30)
    client = WorldClient(child.info["control"], timeout_s=10)
    try:
        yield child, child.info, client
    finally:
        try:
            if child.alive():
                client.shutdown(timeout_s=2)
        except Exception:
            pass
        client.close()
        stop(child, 5)


def worker_argv(robot: int, hub_endpoints: dict, info: dict, *extra: str) -> list[str]:
    return flock_argv(
        "worker",
        "--robot",
        str(robot),
        "--control",
        hub_endpoints["control"],
        "--data",
        hub_endpoints["data"],
        "--link",
        f"tcp://{info['tcp_host']}:{info['tcp_port']}",
        "--name",
        info["names"][robot],
        "--bt-adapter",
        f"world-{info['tcp_port']}",
        *extra,
    )


@contextlib.contextmanager
def worker_processes(robots, hub_endpoints: dict, info: dict, *extra: str) -> Iterator[dict[int, Child]]:
    children = {r: spawn(worker_argv(r, hub_endpoints, info, *extra)) for r in robots}
    try:
        yield children
    finally:
        for c in children.values():
            stop(c, 5)


def robot_state(world: WorldClient, robot: int) -> dict:
    return world.state()["robots"][robot]

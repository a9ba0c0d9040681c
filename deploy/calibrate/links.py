"""A calibration's link process: every robot's :class:`~pyrobot.link.SpheroLink` (spherov2's
client behind the latest-wins mailbox) driven from targets sent over a pipe, as a worker
drives its robot. Its own module, light to import: the process is spawned, and imports this
module (not the rig's vision and renderer) to run :func:`drive_links`.
"""

from __future__ import annotations

import threading
import time

from pyrobot.link import SpheroLink
from shared.errors import DeadlineError

# a link's new lights: three packets, acknowledged within a second on a BOLT; a link that is
# reconnecting meanwhile shows them on connect, which has its own 30 s
SHOW_TIMEOUT_S = 35.0


def drive_links(conn, link_configs: list, targets: list[int], period_s: float) -> None:
    """The link process: connect every robot (``link_configs``: each one's
    :class:`~pyrobot.link.LinkConfig`, one at a time, as on one adapter), then hand each
    robot's target to its link every ``period_s`` and a new target at once; a target is
    ``(robot, heading)`` (speed 0) or ``(robot, heading, speed byte)``. ``{"show":
    patterns}``: every link shows ``patterns[k]`` on its live connection (and on any
    reconnect), each target heading kept at speed 0, and answers ``{"ready": True}`` once
    every robot has acknowledged its lights, as the first connect does. ``None`` stops every
    robot and closes the links."""
    links: list[SpheroLink] = []
    speeds = [0] * len(link_configs)
    try:
        _connect(links, link_configs)
        conn.send({"ready": True})
        next_tick = time.monotonic()
        while True:
            if conn.poll(max(0.0, next_tick - time.monotonic())):
                msg = conn.recv()
                if msg is None:
                    break
                if isinstance(msg, dict):
                    # new lights on the live links: a reconnect per change would cost a scan
                    # and a connect per robot, one robot at a time, a dozen times a calibration
                    speeds = [0] * len(links)
                    for r, link in enumerate(links):
                        link.drive(targets[r], 0)
                    _show(links, msg["show"])
                    conn.send({"ready": True})
                    next_tick = time.monotonic() + period_s
                    continue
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
        _close(links)


def _connect(links: list, link_configs: list) -> None:
    """Connect a link per configuration into ``links``, one at a time (as on one adapter)."""
    for cfg in link_configs:
        link = SpheroLink(cfg)
        links.append(link)  # closed by the caller even when its connect fails
        link.connect(timeout_s=30)


def _show(links: list, patterns: list) -> None:
    """Every link of ``links`` shows its pattern of ``patterns``, all at once; raises once one
    robot has not acknowledged its lights within ``SHOW_TIMEOUT_S``."""
    calls = [lambda r=r: links[r].show_identity(patterns[r], SHOW_TIMEOUT_S) for r in range(len(links))]
    shown = _at_once(calls, SHOW_TIMEOUT_S + 1.0)
    late = [link.config.name for link, ok in zip(links, shown) if not ok]
    if late:
        raise DeadlineError(f"robots {late}: new lights not acknowledged within {SHOW_TIMEOUT_S:g} s")


def _close(links: list) -> None:
    """Stop and disconnect every link of ``links`` at once (each waits for its robot to
    acknowledge the stop), and empty it."""
    # close's own two bounded waits
    _at_once(
        [link.close for link in links], max((2 * link.config.close_timeout_s + 1.0 for link in links), default=0.0)
    )
    links.clear()


def _at_once(calls: list, timeout_s: float) -> list:
    """Run every call of ``calls`` in a thread of its own and return their results, ``None``
    for a call still running after ``timeout_s`` (its thread is a daemon, left behind)."""
    results = [None] * len(calls)

    def one(k: int) -> None:
        results[k] = calls[k]()

    threads = [threading.Thread(target=one, args=(k,), daemon=True) for k in range(len(calls))]
    for t in threads:
        t.start()
    deadline = time.monotonic() + timeout_s
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
    return results

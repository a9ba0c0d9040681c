"""A calibration's link process: every robot's :class:`~pyrobot.link.SpheroLink` (spherov2's
client behind the latest-wins mailbox) driven from targets sent over a pipe, as a worker
drives its robot. Its own module, light to import: the process is spawned, and imports this
module (not the rig's vision and renderer) to run :func:`drive_links`.
"""

from __future__ import annotations

import time

from pyrobot.link import SpheroLink


def drive_links(conn, link_configs: list, targets: list[int], period_s: float) -> None:
    """The link process: connect every robot (``link_configs``: each one's
    :class:`~pyrobot.link.LinkConfig`, one at a time, as on one adapter), then hand each
    robot's target to its link every ``period_s`` and a new target at once; a target is
    ``(robot, heading)`` (speed 0) or ``(robot, heading, speed byte)``. ``None`` stops every
    robot and closes the links."""
    links = []
    speeds = [0] * len(link_configs)
    try:
        for cfg in link_configs:
            link = SpheroLink(cfg)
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

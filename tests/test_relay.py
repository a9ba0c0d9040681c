"""The project's relay (``flock relay``, :mod:`pyrobot.relay`), issue 17 defect 8.

Through code the project did not write on both sides: the clients are spherov2's own
``TCPAdapter`` and BOLT toy (inside the project's robot link), the relay drives bleak's real
``BleakClient``/``BleakScanner`` front end, with only the platform backend replaced by
emulated BOLTs (:mod:`sim.world.bleak_backend`). Checked: connect and drive, a client that
leaves (cleanly, or killed with SIGKILL) gets its robot stopped and disconnected, several
robots on one adapter, connects serialised on the adapter, the robot's side dropping the link,
bleak's disconnect failing (BlueZ-level release), the link limit.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from bleak.exc import BleakError

from pyrobot.bluez import Robot
from pyrobot.link import LinkConfig, SpheroLink
from pyrobot.relay import Relay, RelayConfig
from shared.errors import ConfigError, DeadlineError
from sim.world.bleak_backend import EmulatedRadio
from sim.world.bolt import EmulatedBolt

from clihelp import flock
from loophelp import wait_for

pytestmark = [
    pytest.mark.rig,
    pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning"),
]  # spherov2's sender thread dies with its link

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ADAPTER = "hci3"


def bolts(n: int) -> list[EmulatedBolt]:
    return [EmulatedBolt(i, f"SB-R{i:03d}", f"EE:00:00:00:00:{i:02X}", 0, 0) for i in range(n)]


class RadioRelease:
    """BlueZ-level disconnect on the emulated radio (what ``Device1.Disconnect`` does: the
    link drops from the stack's side whoever holds it)."""

    def __init__(self, radio: EmulatedRadio) -> None:
        self.radio, self.calls = radio, []

    def disconnect(self, robot: Robot, timeout_s: float) -> str:
        self.calls.append(robot)
        self.radio.drop(robot.address)
        return "connected"


class RunningRelay:
    """A relay on its own event loop thread, in front of ``radio``."""

    def __init__(self, radio: EmulatedRadio, tmp_path, release=None, **cfg) -> None:
        self.radio = radio
        self.relay = Relay(
            RelayConfig(**{"adapter": ADAPTER, "port": 0, **cfg}),
            *radio.backends,
            release=release,
            lock_dir=str(tmp_path),
        )
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self) -> RunningRelay:
        self.thread.start()
        self.port = asyncio.run_coroutine_threadsafe(self.relay.start(), self.loop).result(10)
        return self

    def __exit__(self, *exc) -> None:
        asyncio.run_coroutine_threadsafe(self.relay.close(), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()

    def link(self, robot: int, client_lock: str = "relay-client", **kw) -> SpheroLink:
        return SpheroLink(
            LinkConfig(
                transport="tcp",
                name=f"SB-R{robot:03d}",
                tcp_host="127.0.0.1",
                tcp_port=self.port,
                bt_adapter=client_lock,
                **kw,
            )
        )

    def bolt(self, robot: int) -> dict:
        """A consistent view of one emulated BOLT."""
        with self.radio.lock:
            b = self.radio.bolts[f"EE:00:00:00:00:{robot:02X}"]
            last = b.last_received
            return {
                "connected": b.connected,
                "speed": None if last is None else last.speed,
                "heading": None if last is None else last.heading_deg,
                "counts": dict(b.counts),
                "events": list(b.events),
            }


def test_connect_drive_and_a_clean_close_stops_and_disconnects(tmp_path) -> None:
    radio = EmulatedRadio(bolts(2))
    with RunningRelay(radio, tmp_path) as r:
        with r.link(0) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(90, 50), 10)
            b = r.bolt(0)
            assert b["connected"] and (b["heading"], b["speed"]) == (90, 50)
            assert b["counts"]["bad_packets"] == 0 and b["counts"]["led_commands"] >= 1
            assert r.relay.links() == {"EE:00:00:00:00:00": "SB-R000"}
        # spherov2's close sent END: the relay stopped the robot and dropped its link
        wait_for(lambda: not r.bolt(0)["connected"], 10, "the robot disconnected")
        assert r.bolt(0)["speed"] == 0 and r.relay.links() == {}
        # every scan ran on the relay's adapter; the connect used the device the scan found
        assert radio.scan_adapters and set(radio.scan_adapters) == {ADAPTER}
        assert radio.connects and all(not scanned for _, _, scanned in radio.connects)
        assert r.relay.counts["stops"] >= 1 and r.relay.counts["disconnects"] == 1


CLIENT = os.path.join(ROOT, "tests", "link_client.py")  # a robot link in a process of its own


def test_a_client_killed_with_sigkill_gets_its_robot_stopped_and_disconnected(tmp_path) -> None:
    radio = EmulatedRadio(bolts(2))
    with RunningRelay(radio, tmp_path) as r:
        env = dict(os.environ, PYTHONPATH=ROOT)
        p = subprocess.Popen(
            [sys.executable, CLIENT, "127.0.0.1", str(r.port), "SB-R001", "180", "70", "relay-client-proc"],
            stdout=subprocess.PIPE,
            env=env,
            cwd=ROOT,
            text=True,
        )
        try:
            assert p.stdout.readline().strip() == "driving"
            assert r.bolt(1)["speed"] == 70 and r.bolt(1)["connected"]
            t0 = time.monotonic()
            os.kill(p.pid, signal.SIGKILL)
        finally:
            p.kill()
            p.wait(5)
            p.stdout.close()
        wait_for(lambda: not r.bolt(1)["connected"], 10, "the dead client's robot to be disconnected")
        took = time.monotonic() - t0
        b = r.bolt(1)
        assert b["speed"] == 0  # a stop was written before the link went
        assert [e[0] for e in b["events"]][-2:] == ["stop", "down"]
        assert took < 5.0 and r.relay.links() == {}
        # and the robot advertises again: a new client connects it by name and drives
        with r.link(1) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(10, 20), 10)


def test_two_robots_on_one_adapter_connect_one_at_a_time(tmp_path) -> None:
    # Each connect takes 0.3 s on the radio. The two clients take different client-side locks,
    # so only the relay can keep their connects apart.
    radio = EmulatedRadio(bolts(2), connect_delay_s=0.3)
    with RunningRelay(radio, tmp_path) as r:
        links = [r.link(0, "client-a"), r.link(1, "client-b")]
        errors: list[BaseException] = []

        def connect(link: SpheroLink) -> None:
            try:
                link.connect(timeout_s=30)
            except BaseException as exc:  # noqa: BLE001 (reported by the main thread)
                errors.append(exc)

        threads = [threading.Thread(target=connect, args=(link,)) for link in links]
        try:
            for t in threads:
                t.start()
            for t in threads:
                t.join(40)
            assert not errors, errors
            ups = sorted(next(at for kind, at in r.bolt(i)["events"] if kind == "up") for i in (0, 1))
            assert (ups[1] - ups[0]) / 1e9 >= 0.25, ups  # the second connect began after the first
            tickets = [link.drive(45 * (i + 1), 30 + i) for i, link in enumerate(links)]
            assert all(link.wait_delivered(t, 10) for link, t in zip(links, tickets))
            assert [r.bolt(i)["speed"] for i in (0, 1)] == [30, 31]
            assert len(r.relay.links()) == 2
        finally:
            for link in links:
                link.close()
        wait_for(lambda: r.relay.links() == {}, 10, "both links released")
        assert not r.bolt(0)["connected"] and not r.bolt(1)["connected"]


def test_the_robots_side_dropping_the_link_fails_the_clients_requests_and_it_reconnects(tmp_path) -> None:
    radio = EmulatedRadio(bolts(1))
    with RunningRelay(radio, tmp_path) as r:
        with r.link(0, backoff_initial_s=0.05) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(5, 40), 10)
            radio.drop("EE:00:00:00:00:00")
            wait_for(lambda: link.wait_delivered(link.drive(6, 40), 0.1), 15, "a command after the drop")
            assert link.stats().connects == 2 and r.relay.counts["dropped"] == 1
            assert r.bolt(0)["connected"] and r.bolt(0)["heading"] == 6


def test_a_refused_write_fails_the_link_at_once_not_after_acknowledgement_timeouts(tmp_path) -> None:
    # spherov2's sender thread ends on the relay's ERROR answer; the commands after it used to
    # sit in its queue until max_ack_timeouts acknowledgements had timed out (kill-world of
    # flock faults: 3 x 0.15 s before the robot behind the relay even tried to reconnect)
    radio = EmulatedRadio(bolts(1))
    with RunningRelay(radio, tmp_path) as r:
        # generous acknowledgement timeouts: none may pass on a loaded machine, and waiting
        # them out (3 x 5 s) would take longer than the deadline below
        with r.link(0, backoff_initial_s=0.05, ack_timeout_s=5.0, max_ack_timeouts=3) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(5, 40), 10)
            radio.drop("EE:00:00:00:00:00")
            wait_for(lambda: link.wait_delivered(link.drive(6, 40), 0.1), 10, "a command after the drop")
            s = link.stats()
            assert s.connects == 2 and s.errors >= 1 and s.ack_timeouts == 0, s
            assert r.bolt(0)["connected"] and r.bolt(0)["heading"] == 6


def test_a_restarted_relay_is_used_at_once_not_after_the_grown_backoff(tmp_path) -> None:
    from deploy.processes import free_port

    port = free_port()
    radio = EmulatedRadio(bolts(1))
    link = SpheroLink(
        LinkConfig(
            transport="tcp",
            name="SB-R000",
            tcp_host="127.0.0.1",
            tcp_port=port,
            bt_adapter="relay-client",
            backoff_initial_s=0.05,
            backoff_max_s=60.0,
        )
    )
    with link:
        with pytest.raises(DeadlineError):
            link.connect(timeout_s=0.01)  # starts the link; it keeps trying on its own
        # 8 refused attempts: the backoff after the 8th is 0.05 * 2**7 = 6.4 s
        wait_for(lambda: link.stats().errors >= 8, 30, "8 refused connects")
        with RunningRelay(radio, tmp_path, port=port):
            back = time.monotonic()
            link.connect(timeout_s=30)
            took_s = time.monotonic() - back
            assert link.wait_delivered(link.drive(7, 30), 10)
            link.close()  # before the relay: it would reconnect to a relay that closes
    assert took_s < 4.0, took_s  # the relay was probed while refusing; connected when it accepted


def test_the_backoff_counts_from_the_start_of_a_slow_failed_attempt(tmp_path) -> None:
    # A find that waited out its scan has waited already: a robot that advertises again just
    # after it is tried backoff - scan later, not a whole backoff later.
    radio = EmulatedRadio(bolts(1))
    with RunningRelay(radio, tmp_path) as r:
        with r.link(0, client_lock="relay-holder") as holder:  # holds the robot: it does not advertise
            holder.connect(timeout_s=20)
            link = r.link(0, scan_timeout_s=3.5, backoff_initial_s=4.0, backoff_max_s=4.0)
            with link:
                with pytest.raises(DeadlineError):
                    link.connect(timeout_s=0.01)  # starts the link; it keeps trying on its own
                wait_for(lambda: link.stats().errors >= 1, 20, "a find that found nothing")
                failed = time.monotonic()
                holder.close()
                link.connect(timeout_s=20)
                took_s = time.monotonic() - failed
                assert link.wait_delivered(link.drive(8, 30), 10)
    assert took_s < 3.0, took_s  # 4.0 s backoff - 3.5 s scan, then the find and connect; not 4 s + that


def test_when_bleak_cannot_disconnect_the_robot_is_released_at_the_stack(tmp_path) -> None:
    radio = EmulatedRadio(bolts(1))
    release = RadioRelease(radio)
    with RunningRelay(radio, tmp_path, release=release) as r:
        radio.disconnect_error = BleakError("org.bluez.Error.Failed")
        radio.disconnect_keeps_link = True  # bleak: "the device itself may still be connected"
        with r.link(0) as link:
            link.connect(timeout_s=20)
            assert link.wait_delivered(link.drive(5, 40), 10)
        # the relay counts the release once the stack's call has returned, after the robot let go
        wait_for(
            lambda: not r.bolt(0)["connected"] and r.relay.counts["released"] + r.relay.counts["release_errors"],
            10,
            "the robot released",
        )
        assert [x.address for x in release.calls] == ["EE:00:00:00:00:00"]
        assert release.calls[0].adapter == ADAPTER and r.relay.counts["released"] == 1
        assert r.bolt(0)["speed"] == 0


def test_the_link_limit_refuses_one_more_robot(tmp_path) -> None:
    radio = EmulatedRadio(bolts(2))
    with RunningRelay(radio, tmp_path, max_links=1) as r:
        with r.link(0) as first:
            first.connect(timeout_s=20)
            with r.link(1, backoff_initial_s=0.05, backoff_max_s=0.1) as second:
                with pytest.raises(DeadlineError, match="robots connected already"):
                    second.connect(timeout_s=1.5)
            assert r.relay.counts["refused"] >= 1 and not r.bolt(1)["connected"]
            assert first.wait_delivered(first.drive(1, 1), 10)


def test_connections_beyond_the_limit_are_closed_and_garbage_ends_only_its_own(tmp_path) -> None:
    import socket

    radio = EmulatedRadio(bolts(1))
    with RunningRelay(radio, tmp_path, max_clients=2) as r:
        with r.link(0) as link:
            link.connect(timeout_s=20)  # one connection held by the link
            with (
                socket.create_connection(("127.0.0.1", r.port), timeout=5) as idle,
                socket.create_connection(("127.0.0.1", r.port), timeout=5) as extra,
            ):
                assert extra.recv(1) == b""  # over the limit: closed at once
                idle.sendall(b"\x7fnot spherov2")  # not the protocol: that connection ends
                assert idle.recv(1) == b""
            assert link.wait_delivered(link.drive(3, 3), 10)  # the robot's link is untouched
            assert r.bolt(0)["connected"]


def test_config_names_the_key() -> None:
    with pytest.raises(ConfigError, match="relay.adapter"):
        RelayConfig(adapter="relay-host:hci0")
    with pytest.raises(ConfigError, match="relay.max_links"):
        RelayConfig(max_links=0)


def test_flock_relay_serves_and_stops_on_sigterm() -> None:
    env = dict(os.environ, PYTHONPATH=ROOT)
    p = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "relay", "--adapter", "hci9", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=ROOT,
        text=True,
    )
    try:
        ready = json.loads(p.stdout.readline())
        assert ready["event"] == "ready" and ready["adapter"] == "hci9" and ready["port"] > 0
        p.send_signal(signal.SIGTERM)
        assert p.wait(15) == 0
        assert json.loads(p.stdout.readline())["event"] == "stopped"
    finally:
        p.kill()
        p.wait(5)
        p.stdout.close()
        p.stderr.close()
    bad = flock("relay", "--adapter", "usb0", "--port", "0")
    assert bad.returncode == 2 and "relay.adapter" in bad.stderr

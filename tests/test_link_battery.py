"""A robot whose battery is critical is held (stop rule "battery"), and the battery reaches the
administrator in the worker's telemetry: the real Worker's handlers on the data-plane bench
(test_worker_data_plane.Bench), its link reporting what pyrobot.link reads from a BOLT."""

from __future__ import annotations

from test_worker_data_plane import MS, Bench, RecordingLink

from shared.wire import FrameAck, Telemetry


class BatteryLink(RecordingLink):
    """The bench's recording link, with the battery state a SpheroLink reports (19/23)."""

    battery = ("ok", 3.9)

    def stats(self):
        state, volts = self.battery
        return super().stats()._replace(battery_state=state, battery_v=volts)


def test_a_critical_battery_holds_the_robot_and_shows_in_telemetry() -> None:
    with Bench() as bench:
        bench.link = bench.worker.link = BatteryLink(bench.clock)
        bench.go(3)
        assert bench.acted() == 3 and bench.link.moving
        tele = bench.worker._telemetry()
        assert isinstance(tele, Telemetry)
        assert tele.counters["battery_mv"] == 3900 and tele.counters["battery_state"] == 1
        bench.link.battery = ("critical", 3.35)
        bench.advance(5 * MS)
        assert not bench.link.moving  # stopped at the next wake-up, no frame needed
        bench.sink.sent.clear()
        bench.heartbeat()
        bench.enable()
        bench.frame()
        assert bench.acted() == 3 and not bench.link.moving
        (ack,) = [m for m in bench.sink.sent if isinstance(m, FrameAck)]
        assert ack.reason == "battery" and ack.speed == 0
        assert bench.worker._telemetry().counters["battery_state"] == 3


def test_the_live_view_shows_each_robot_s_battery() -> None:
    from types import SimpleNamespace

    from administrator.hub import WorkerRecord
    from administrator.live import health_table

    with Bench() as bench:
        bench.link = bench.worker.link = BatteryLink(bench.clock)
        bench.link.battery = ("low", 3.55)
        low = bench.worker._telemetry()
    records = {
        0: WorkerRecord(0, b"w0", 11, "h", 1, state="ready", telemetry=low),
        1: WorkerRecord(1, b"w1", 12, "h", 1, state="ready"),
    }
    # the control server's two tables, as health_table reads them
    rows = health_table(SimpleNamespace(workers=records, hosts={}), [0, 1, 2], {})["robots"]
    assert (rows[0]["battery_v"], rows[0]["battery"]) == (3.55, "low")
    assert rows[1]["battery_v"] is None and rows[2]["battery_v"] is None

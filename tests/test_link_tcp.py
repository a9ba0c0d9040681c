"""spherov2's own TCPAdapter (the client of a relay) with its unbounded waits bounded: a relay
that closes the connection, or never answers, fails the request in flight instead of hanging the
toy's sender thread (and with it the link's teardown) for ever."""

from __future__ import annotations

import socket
import threading

from spherov2.adapter.tcp_adapter import get_tcp_adapter
from spherov2.adapter.tcp_consts import RequestOp, ResponseOp

from pyrobot.link import tcp_adapter_class


def _read_exact(conn: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = conn.recv(n - len(data))
        if not chunk:
            raise EOFError
        data += chunk
    return data


class Relay:
    """A relay that answers INIT, then meets the first WRITE with ``on_write``: ``close``
    (drops the connection, as a relay whose robot link dropped may) or ``silence``."""

    def __init__(self, on_write: str) -> None:
        self.on_write = on_write
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(10)
        self.port = self.server.getsockname()[1]
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.server.accept()
        conn.settimeout(10)
        try:
            op, seq = _read_exact(conn, 2)
            assert bytes([op]) == RequestOp.INIT
            _read_exact(conn, int.from_bytes(_read_exact(conn, 2), "big"))
            conn.sendall(ResponseOp.OK + bytes([seq]))
            op, seq = _read_exact(conn, 2)
            assert bytes([op]) == RequestOp.WRITE
            _read_exact(conn, int.from_bytes(_read_exact(conn, 2), "big"))
            _read_exact(conn, int.from_bytes(_read_exact(conn, 2), "big"))
            if self.on_write == "silence":
                self.done.wait(10)
        finally:
            conn.close()
            self.server.close()


def _write_in_thread(adapter) -> tuple[threading.Thread, list]:
    outcome: list = []

    def write() -> None:
        try:
            adapter.write("00010002-574f-4f20-5370-6865726f2121", b"\x8d\x0a")
            outcome.append(None)
        except BaseException as exc:
            outcome.append(exc)

    t = threading.Thread(target=write, daemon=True)
    t.start()
    return t, outcome


def test_a_relay_that_closes_fails_the_request_in_flight() -> None:
    relay = Relay("close")
    adapter = tcp_adapter_class("127.0.0.1", relay.port, 60.0)("AA:BB:CC:DD:EE:FF")
    t, outcome = _write_in_thread(adapter)
    t.join(10)
    assert not t.is_alive(), "the write still waits after the relay closed"
    assert isinstance(outcome[0], ConnectionError)
    try:
        adapter.close()  # joins the receiver thread, which ended with the connection
    except OSError:
        pass  # END may not be sendable on a closed connection


def test_a_relay_that_never_answers_times_out() -> None:
    relay = Relay("silence")
    adapter = tcp_adapter_class("127.0.0.1", relay.port, 0.5)("AA:BB:CC:DD:EE:FF")
    try:
        t, outcome = _write_in_thread(adapter)
        t.join(10)
        assert not t.is_alive()
        assert isinstance(outcome[0], TimeoutError)
    finally:
        relay.done.set()
        try:
            adapter.close()
        except OSError:
            pass


def test_the_pitfall_is_real_in_spherov2s_own_adapter() -> None:
    """If this starts failing, spherov2 fixed it and tcp_adapter_class may go."""
    relay = Relay("close")
    adapter = get_tcp_adapter("127.0.0.1", relay.port)("AA:BB:CC:DD:EE:FF")
    t, outcome = _write_in_thread(adapter)
    relay.thread.join(10)
    t.join(1.0)
    assert t.is_alive() and not outcome  # waits for ever (a daemon thread here)

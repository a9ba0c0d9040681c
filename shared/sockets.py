"""Reading a ZeroMQ socket without blocking and without paying for an empty read.

An empty ``recv(NOBLOCK)`` raises ``zmq.Again``, and building that exception was a tenth of
a worker's CPU per frame (py-spy, 2026-12-15); so the socket is asked first. The option and
flag are plain ints: ``zmq.EVENTS`` and ``zmq.POLLIN`` are enums, and ``int & PollEvent``
builds a Flag member through the enum machinery on every call (``Flag.__and__`` was 7.8 % of
a worker's Python time under SCHED_FIFO, 2.2 % after, ``py-spy --gil``, 2026-12-15; pyzmq's
own option lookup in ``getsockopt`` remains).
"""

from __future__ import annotations

import zmq

_EVENTS = int(zmq.EVENTS)
_POLLIN = int(zmq.POLLIN)


def readable(sock: zmq.Socket) -> bool:
    """Whether a whole message waits on ``sock``."""
    return bool(sock.getsockopt(_EVENTS) & _POLLIN)


def recv_ready(sock: zmq.Socket) -> bytes | None:
    """The next message (one frame) if one is queued, else ``None``, without blocking."""
    if not readable(sock):
        return None
    try:
        return sock.recv(zmq.NOBLOCK)
    except zmq.Again:
        return None

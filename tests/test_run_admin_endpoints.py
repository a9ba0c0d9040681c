"""``flock run-admin --endpoints-on-stdin``: the administrator imports while the world and the
camera start, then reads their endpoints as one JSON line on its stdin. What the supervisor
writes is taken; anything else, an end of stream (the supervisor gave up) or silence past the
deadline ends it with a clear error instead of a wait for ever."""

from __future__ import annotations

import os

import pytest

from deploy.run.admin import read_endpoints
from shared.errors import DeadlineError, InputError


def stream_of(data: bytes | None):
    """The read end of a pipe that holds ``data`` (closed after it; ``None``: left open, silent)."""
    r, w = os.pipe()
    if data is not None:
        os.write(w, data)
        os.close(w)
    return os.fdopen(r, "rb"), w


def test_the_supervisors_line_is_taken() -> None:
    stream, _ = stream_of(b'{"world_control": "tcp://127.0.0.1:1", "camera": "tcp://127.0.0.1:2"}\n')
    with stream:
        assert read_endpoints(stream, 5.0) == {"world_control": "tcp://127.0.0.1:1", "camera": "tcp://127.0.0.1:2"}


@pytest.mark.parametrize(
    "data",
    [b"", b"not json\n", b"[1, 2]\n", b'{"world_control": "tcp://a:1"}\n', b'{"world_control": 1, "camera": "x"}\n'],
)
def test_anything_else_is_refused(data: bytes) -> None:
    stream, _ = stream_of(data)
    with stream, pytest.raises(InputError, match="run-admin"):
        read_endpoints(stream, 5.0)


def test_silence_ends_at_the_deadline() -> None:
    stream, w = stream_of(None)
    try:
        with stream, pytest.raises(DeadlineError, match="no endpoints"):
            read_endpoints(stream, 0.05)
    finally:
        os.close(w)

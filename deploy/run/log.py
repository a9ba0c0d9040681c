"""The run log: an append-only file of records that survives a crash of the process writing it.

Format: a sequence of records, each

    length   u32 little-endian   (bytes of the payload)
    crc32    u32 little-endian   (zlib.crc32 of the payload)
    payload  msgpack             (a map with at least "k", the record's kind)

Every record is written with one ``os.write`` on a file opened ``O_APPEND``, straight to the
operating system (no user-space buffer that a crash would lose), so when the writing process
dies, even by SIGKILL, everything it wrote is in the file and at most the record being
written is incomplete. The kernel's page cache still holds it; ``fsync`` (:meth:`RunLog.sync`,
on close) protects against losing the machine, not the process.

:func:`read_log` yields the complete records and stops at the first one that is incomplete or
fails its checksum; :class:`LogReader` reports how many bytes it left (``tail_bytes``), so a
torn last record is tolerated and visible, never mistaken for data.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any, Iterator

import msgpack

from shared.errors import InputError

HEADER = struct.Struct("<II")
MAX_RECORD = 64 * 1024 * 1024  # a frame record is a few kB; anything this big is corruption


def encode_record(record: dict[str, Any]) -> bytes:
    """One record's bytes: header and msgpack payload (numpy arrays must be converted first)."""
    payload = msgpack.packb(record, use_bin_type=True)
    if len(payload) > MAX_RECORD:
        raise InputError(f"run log: record of {len(payload)} bytes exceeds {MAX_RECORD}")
    return HEADER.pack(len(payload), zlib.crc32(payload)) + payload


class RunLog:
    """Appends records to ``path`` (created if missing, appended to otherwise)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self.records = 0
        self.bytes = 0

    def write(self, record: dict[str, Any]) -> None:
        """Write one record: one system call, so a crash tears at most this record."""
        if self._fd is None:
            raise InputError(f"run log {self.path}: closed")
        data = encode_record(record)
        view = memoryview(data)
        while view:  # a regular file takes it all at once; a short write continues the record
            done = os.write(self._fd, view)
            view = view[done:]
        self.records += 1
        self.bytes += len(data)

    def sync(self) -> None:
        if self._fd is not None:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LogReader:
    """Iterates the complete records of a run log. After iteration, ``records`` is how many
    were read, ``tail_bytes`` how many bytes after the last good record were left (0 for a
    log closed cleanly; a few for a record torn by a crash) and ``tail_reason`` why."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no run log")
        self.records = 0
        self.tail_bytes = 0
        self.tail_reason = ""

    def __iter__(self) -> Iterator[dict[str, Any]]:
        data = self.path.read_bytes()
        pos, end = 0, len(data)
        while pos < end:
            if end - pos < HEADER.size:
                self._tail(end - pos, "incomplete header")
                return
            length, crc = HEADER.unpack_from(data, pos)
            if length > MAX_RECORD:
                self._tail(end - pos, "impossible length")
                return
            start = pos + HEADER.size
            if start + length > end:
                self._tail(end - pos, "incomplete payload")
                return
            payload = data[start:start + length]
            if zlib.crc32(payload) != crc:
                self._tail(end - pos, "checksum mismatch")
                return
            try:
                record = msgpack.unpackb(payload, raw=False, strict_map_key=False)
            except Exception:  # a payload that passed its checksum but is not msgpack: corrupt
                self._tail(end - pos, "undecodable payload")
                return
            pos = start + length
            self.records += 1
            yield record

    def _tail(self, size: int, reason: str) -> None:
        self.tail_bytes, self.tail_reason = size, reason


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """Every complete record of the log at ``path``, in order."""
    return list(LogReader(path))

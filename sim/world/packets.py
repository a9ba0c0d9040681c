"""Sphero API v2 packets, written from the protocol description (not from spherov2's code), so
that the emulated BOLT checks spherov2's encoder instead of mirroring it.

On the wire: ``SOP flags [tid] [sid] did cid seq [err] data... chk EOP`` where

- ``SOP = 0x8D``, ``EOP = 0xD8``; inside a packet ``0xAB`` escapes: ``AB 23`` -> ``AB``,
  ``AB 05`` -> ``8D``, ``AB 50`` -> ``D8``;
- ``flags``: bit 0 is-response, 1 requests-response, 2 requests-only-error-response,
  3 is-activity, 4 has-target-id, 5 has-source-id;
- ``tid``/``sid``: target and source ids (nibbles: port, processor; 0x11 primary, 0x12
  secondary), present when their flag is set;
- ``err``: only in responses;
- ``chk = 0xFF - (sum of the unescaped bytes from flags to the end of data) & 0xFF``.
"""

from __future__ import annotations

from dataclasses import dataclass

SOP, EOP, ESC = 0x8D, 0xD8, 0xAB
_UNESCAPE = {0x23: ESC, 0x05: SOP, 0x50: EOP}
_ESCAPE = {ESC: 0x23, SOP: 0x05, EOP: 0x50}

FLAG_IS_RESPONSE = 0x01
FLAG_REQUESTS_RESPONSE = 0x02
FLAG_REQUESTS_ERROR_ONLY = 0x04
FLAG_IS_ACTIVITY = 0x08
FLAG_HAS_TARGET = 0x10
FLAG_HAS_SOURCE = 0x20

ERR_SUCCESS = 0x00
ERR_BAD_DID = 0x01
ERR_BAD_CID = 0x02
ERR_BAD_DATA_LENGTH = 0x05
ERR_BAD_PARAMETER = 0x07
ERR_BAD_TARGET = 0x09
ERR_TARGET_UNAVAILABLE = 0x0A  # spherov2: target_unavailable (asleep, or not ready just after a wake)

MAX_PACKET = 512  # escaped bytes; the BOLT's largest commands are far smaller


class PacketError(ValueError):
    """A malformed packet (framing, escape, checksum, length)."""


@dataclass(frozen=True)
class ApiPacket:
    flags: int
    did: int
    cid: int
    seq: int
    tid: int | None = None
    sid: int | None = None
    err: int | None = None
    data: bytes = b""

    @property
    def wants_response(self) -> bool:
        return bool(self.flags & FLAG_REQUESTS_RESPONSE)

    @property
    def wants_error_only(self) -> bool:
        return bool(self.flags & FLAG_REQUESTS_ERROR_ONLY)


def checksum(body: bytes) -> int:
    return 0xFF - (sum(body) & 0xFF)


def decode(raw: bytes) -> ApiPacket:
    """One packet from its escaped bytes, ``SOP`` to ``EOP`` inclusive."""
    if len(raw) < 2 or raw[0] != SOP or raw[-1] != EOP:
        raise PacketError("missing start or end of packet")
    body = bytearray()
    it = iter(raw[1:-1])
    for b in it:
        if b == ESC:
            nxt = next(it, None)
            if nxt not in _UNESCAPE:
                raise PacketError(f"bad escape sequence AB {nxt!r}")
            b = _UNESCAPE[nxt]
        elif b in (SOP, EOP):
            raise PacketError("unescaped start/end byte inside a packet")
        body.append(b)
    if len(body) < 5:
        raise PacketError(f"packet too short ({len(body)} bytes)")
    *content, chk = body
    if checksum(bytes(content)) != chk:
        raise PacketError("bad checksum")
    flags = content[0]
    i = 1
    tid = sid = err = None
    if flags & FLAG_HAS_TARGET:
        tid = content[i]
        i += 1
    if flags & FLAG_HAS_SOURCE:
        sid = content[i]
        i += 1
    if len(content) < i + 3:
        raise PacketError("packet too short for its header")
    did, cid, seq = content[i], content[i + 1], content[i + 2]
    i += 3
    if flags & FLAG_IS_RESPONSE:
        if len(content) < i + 1:
            raise PacketError("response without an error byte")
        err = content[i]
        i += 1
    return ApiPacket(flags, did, cid, seq, tid, sid, err, bytes(content[i:]))


def encode(pkt: ApiPacket) -> bytes:
    body = bytearray([pkt.flags])
    if pkt.flags & FLAG_HAS_TARGET:
        body.append(pkt.tid or 0)
    if pkt.flags & FLAG_HAS_SOURCE:
        body.append(pkt.sid or 0)
    body += bytes([pkt.did, pkt.cid, pkt.seq])
    if pkt.flags & FLAG_IS_RESPONSE:
        body.append(pkt.err or 0)
    body += pkt.data
    body.append(checksum(bytes(body)))
    out = bytearray([SOP])
    for b in body:
        if b in _ESCAPE:
            out += bytes([ESC, _ESCAPE[b]])
        else:
            out.append(b)
    out.append(EOP)
    return bytes(out)


def response_to(req: ApiPacket, err: int = ERR_SUCCESS, data: bytes = b"") -> ApiPacket:
    """The response to ``req``: same device, command and sequence; ids swapped."""
    flags = FLAG_IS_RESPONSE
    if req.flags & FLAG_HAS_TARGET:
        flags |= FLAG_HAS_SOURCE
    if req.flags & FLAG_HAS_SOURCE:
        flags |= FLAG_HAS_TARGET
    return ApiPacket(flags, req.did, req.cid, req.seq, tid=req.sid, sid=req.tid, err=err, data=data)


class Collector:
    """Reassembles packets from a byte stream split anywhere (BLE writes of <= 20 bytes).

    ``feed`` returns the packets completed by ``data``, and a :class:`PacketError` in place of
    each malformed one; bytes outside ``SOP..EOP`` are skipped and counted in ``garbage``.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._inside = False
        self.garbage = 0

    def feed(self, data: bytes) -> list[ApiPacket | PacketError]:
        out: list[ApiPacket | PacketError] = []
        for b in data:
            if not self._inside:
                if b == SOP:
                    self._inside = True
                    self._buf = bytearray([b])
                else:
                    self.garbage += 1
                continue
            if b == SOP:  # a new start inside a packet: the previous one was cut short
                out.append(PacketError("packet cut short by a new start byte"))
                self._buf = bytearray([b])
                continue
            self._buf.append(b)
            if b == EOP:
                self._inside = False
                try:
                    out.append(decode(bytes(self._buf)))
                except PacketError as exc:
                    out.append(exc)
            elif len(self._buf) > MAX_PACKET:
                out.append(PacketError("packet longer than the limit"))
                self._inside = False
        return out

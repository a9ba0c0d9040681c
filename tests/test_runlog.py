"""The run log: records survive as written, a torn last record is tolerated and reported."""

from __future__ import annotations

import os

import pytest

from deploy.run.log import HEADER, Ack, LogReader, RunLog, ack_row, acks_of, encode_record, read_log, stop_record
from shared.errors import InputError
from shared.wire import STATE_DRIVING, FrameAck


def write(path, records):
    with RunLog(path) as log:
        for r in records:
            log.write(r)


def test_records_round_trip_and_appends_continue_a_log(tmp_path):
    path = tmp_path / "log.bin"
    write(path, [{"k": "start", "n": 1}, {"k": "frame", "blob": b"\x00\x01" * 100, "xs": [1.5, None]}])
    write(path, [{"k": "end", "reason": "done"}])
    reader = LogReader(path)
    got = list(reader)
    assert [r["k"] for r in got] == ["start", "frame", "end"]
    assert got[1]["blob"] == b"\x00\x01" * 100 and got[1]["xs"] == [1.5, None]
    assert reader.tail_bytes == 0 and reader.records == 3


def test_every_truncation_of_the_last_record_loses_only_that_record(tmp_path):
    path = tmp_path / "log.bin"
    first = [{"k": "frame", "seq": i, "data": bytes(range(i % 50))} for i in range(5)]
    write(path, first)
    whole = path.read_bytes()
    last = encode_record({"k": "frame", "seq": 5, "data": b"x" * 300})
    for cut in range(1, len(last)):  # a crash in the middle of the last write, at every byte
        path.write_bytes(whole + last[:cut])
        reader = LogReader(path)
        assert [r["seq"] for r in reader] == [0, 1, 2, 3, 4]
        assert reader.tail_bytes == cut
        assert reader.tail_reason in ("incomplete header", "incomplete payload")
    path.write_bytes(whole + last)
    assert [r["seq"] for r in read_log(path)] == [0, 1, 2, 3, 4, 5]


def test_a_corrupted_record_ends_the_reading_there_and_is_reported(tmp_path):
    path = tmp_path / "log.bin"
    write(path, [{"k": "a"}, {"k": "b"}, {"k": "c"}])
    data = bytearray(path.read_bytes())
    b_payload = len(encode_record({"k": "a"})) + HEADER.size  # first byte of record "b"'s payload
    data[b_payload] ^= 0xFF
    path.write_bytes(bytes(data))
    reader = LogReader(path)
    assert [r["k"] for r in reader] == ["a"]
    assert reader.tail_reason == "checksum mismatch" and reader.tail_bytes == len(data) - len(encode_record({"k": "a"}))


def test_an_impossible_length_is_not_trusted(tmp_path):
    path = tmp_path / "log.bin"
    write(path, [{"k": "a"}])
    with open(path, "ab") as fh:
        fh.write(HEADER.pack(2**31, 0) + b"junk")
    reader = LogReader(path)
    assert [r["k"] for r in reader] == ["a"] and reader.tail_reason == "impossible length"


def test_writes_go_straight_to_the_file(tmp_path):
    # No user-space buffer: another reader sees a record as soon as write() returned, so a
    # process killed right after loses nothing it wrote.
    path = tmp_path / "log.bin"
    log = RunLog(path)
    try:
        log.write({"k": "frame", "seq": 1})
        assert [r["seq"] for r in read_log(path)] == [1]
        assert os.path.getsize(path) == log.bytes
    finally:
        log.close()
    with pytest.raises(InputError):
        log.write({"k": "late"})


def test_missing_log_is_an_input_error(tmp_path):
    with pytest.raises(InputError):
        LogReader(tmp_path / "nope.bin")


def test_worker_answers_are_rows_on_disk_and_named_when_read(tmp_path):
    path = tmp_path / "log.bin"
    ack = FrameAck(
        robot=2,
        epoch=7,
        seq=41,
        capture_ns=1_000,
        recv_ns=2_000,
        queued_ns=3_000,
        delivered_ns=0,
        heading_deg=270,
        speed=18,
        state=STATE_DRIVING,
        reason="ok",
    )
    write(
        path, [{"k": "frame", "seq": 41, "acks": [ack_row(ack)]}, stop_record(5_000, "done", [2], []), {"k": "start"}]
    )
    frame, stop, start = read_log(path)
    # the file keeps the row of ten fields (old run folders read the same); no epoch
    assert frame["acks"] == [[2, 41, 1_000, 2_000, 3_000, 0, 270, 18, STATE_DRIVING, "ok"]]
    (got,) = acks_of(frame)
    assert got == Ack(2, 41, 1_000, 2_000, 3_000, 0, 270, 18, STATE_DRIVING, "ok")
    assert (got.robot, got.seq, got.queued_ns - got.capture_ns, got.heading_deg, got.reason) == (
        2,
        41,
        2_000,
        270,
        "ok",
    )
    assert acks_of(stop) == [] and acks_of(start) == []


def test_an_answer_row_of_the_wrong_length_is_an_input_error():
    with pytest.raises(InputError, match="9 fields"):
        acks_of({"k": "frame", "acks": [[2, 41, 1_000, 2_000, 3_000, 0, 270, 18, 0]]})

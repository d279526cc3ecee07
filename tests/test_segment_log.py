"""Segment log: records come back in order across segments; damage (flipped byte, torn tail, deleted segment,
undecodable record) costs only the damaged record and is reported; old segments pruned."""

from __future__ import annotations

import logging
import re
import tempfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.framing import Record
from replay.segment_log import FRAMES, RECORD, SegmentLog


def noise(i: int, n: int) -> bytes:
    """Incompressible bytes, so segment sizes are predictable."""
    return np.random.default_rng(i).bytes(n)


def records(log: SegmentLog) -> list[bytes]:
    return [item for kind, item in log.replay() if kind == "record"]


def test_records_survive_reopen_and_segment_rolls(tmp_path):
    log = SegmentLog(tmp_path, segment_bytes=2048)
    log.start({"n": 0})
    data = [noise(i, 700) for i in range(10)]
    for i, d in enumerate(data):
        log.append(d)
        if log.needs_roll:
            log.start({"n": i})
    log.close()
    assert len(log.segments()) > 2
    again = SegmentLog(tmp_path, segment_bytes=2048)
    items = list(again.replay())
    assert [i for k, i in items if k == "record"] == data
    assert items[0] == ("header", {"n": 0})


def _log_of(tmp_path, payloads, segment_bytes=64 * 1024 * 1024) -> SegmentLog:
    log = SegmentLog(tmp_path, segment_bytes=segment_bytes)
    log.start({"n": 0})
    for p in payloads:
        log.append(p)
        if log.needs_roll:
            log.start({})
    log.close()
    return log


def test_torn_tail_is_skipped_with_warning_and_never_cut(tmp_path, caplog):
    log = _log_of(tmp_path, [b"record %d" % i * 100 for i in range(5)])
    path = log.segments()[-1]
    size = path.stat().st_size
    with path.open("r+b") as f:
        f.truncate(size - 7)  # a crash in the middle of the last frame
    with caplog.at_level(logging.WARNING):
        again = SegmentLog(tmp_path)
        got = records(again)
    assert got == [b"record %d" % i * 100 for i in range(4)]
    assert (
        again.cut == 1 and "torn tail" in caplog.text and f"at byte {again.damage[0].offset}" in caplog.text
    )
    assert path.stat().st_size == size - 7  # the file is left as it was
    again.start({})
    again.append(b"after restart")
    again.close()
    assert records(SegmentLog(tmp_path))[-1] == b"after restart"


@pytest.mark.parametrize("where", ["payload", "head", "magic"])
def test_flipped_byte_loses_only_its_record(tmp_path, caplog, where):
    data = [bytes([65 + i]) * 50 + noise(i, 30) for i in range(6)]
    log = _log_of(tmp_path, data)
    path = log.segments()[-1]
    raw = bytearray(path.read_bytes())
    third = [m.start() for m in re.finditer(b"SEGF", bytes(raw))][3]  # header frame, then records 0, 1, 2
    raw[third + {"payload": 20, "head": 6, "magic": 1}[where]] ^= 0xFF
    path.write_bytes(bytes(raw))
    with caplog.at_level(logging.WARNING):
        again = SegmentLog(tmp_path)
        got = records(again)
    assert got == data[:2] + data[3:]
    assert len(again.damage) == 1 and again.damage[0].offset == third
    assert f"at byte {third}" in caplog.text and "resynchronised" in caplog.text
    aside = path.with_name(path.name + ".corrupt")
    assert aside.read_bytes() == bytes(raw)  # the damaged bytes are kept, not cut
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        clean = SegmentLog(tmp_path)
        assert records(clean) == data[:2] + data[3:] and clean.damage == [] and caplog.text == ""


def test_deleted_segment_is_reported_by_name(tmp_path, caplog):
    data = [noise(i, 700) for i in range(12)]
    log = _log_of(tmp_path, data, segment_bytes=2048)
    segs = log.segments()
    assert len(segs) >= 4
    gone = segs[1]
    gone.unlink()
    with caplog.at_level(logging.WARNING):
        again = SegmentLog(tmp_path, segment_bytes=2048)
        got = records(again)
    assert again.missing == [gone.name] and gone.name in caplog.text and "missing" in caplog.text
    lost = len(data) - len(got)
    first = next(i for i, (g, d) in enumerate(zip(got, data, strict=False)) if g != d)
    assert 0 < lost <= 3 and got == data[:first] + data[first + lost :]  # only the deleted segment's records


def test_record_that_does_not_inflate_is_skipped(tmp_path, caplog):
    import zstandard

    streamed = zstandard.ZstdCompressor().compressobj()
    frame = streamed.compress(b"x" * 100) + streamed.flush()  # no content size in its header
    log = _log_of(tmp_path, [b"good 1", frame, b"good 2"])
    with caplog.at_level(logging.WARNING):
        got = records(SegmentLog(tmp_path))
    assert got == [b"good 1", b"good 2"] and "does not decode" in caplog.text
    assert log.segments()


def test_prune_keeps_the_newest_records(tmp_path):
    log = SegmentLog(tmp_path, segment_bytes=1024)
    log.start({})
    for i in range(20):
        log.append(noise(i, 600))
        if log.needs_roll:
            log.start({})
    removed = log.prune(keep=5)
    log.close()
    kept = records(SegmentLog(tmp_path))
    assert removed and len(kept) >= 5 and kept[-5:] == [noise(i, 600) for i in range(15, 20)]


def test_a_pre_schema_log_still_replays():
    from test_dataset import pre_schema_transitions

    from common.wire import WireSpec, decode_transition

    log = SegmentLog(Path(__file__).parent / "data" / "pre_schema_log")
    items = list(log.replay())
    assert items[0] == ("header", {"delivery": {}, "inserted": [0, 0], "time": 0.0}) and log.damage == []
    msgs = [decode_transition(item, WireSpec()) for kind, item in items[1:]]
    trs = pre_schema_transitions()
    assert [m.seq for m in msgs] == list(range(6))
    assert all(np.array_equal(m.transition.action, tr.action) for m, tr in zip(msgs, trs, strict=True))
    assert all(
        np.allclose(m.transition.next_obs.heightmap, tr.next_obs.heightmap, atol=1e-4)
        for m, tr in zip(msgs, trs, strict=True)
    )


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 1 << 16), st.integers(1, 255)), min_size=1, max_size=6))
def test_fuzz_damage_costs_only_the_damaged_records(flips):
    """Any set of flipped bytes: replay never raises, yields only real records, and keeps every record whose
    frame no flip touched."""
    data = [noise(i, 40 + 7 * i) for i in range(8)]
    with tempfile.TemporaryDirectory() as tmp:
        log = _log_of(Path(tmp), data)
        path = log.segments()[0]
        raw = bytearray(path.read_bytes())
        starts = [m.start() for m in re.finditer(b"SEGF", bytes(raw))][1:]  # the records' frames
        spans = list(zip(starts, [*starts[1:], len(raw)], strict=True))
        hit = set()
        for pos, xor in flips:
            pos %= len(raw)
            raw[pos] ^= xor
            hit |= {i for i, (a, b) in enumerate(spans) if a <= pos < b}
        path.write_bytes(bytes(raw))
        got = records(SegmentLog(tmp))
    assert set(got) <= set(data)
    assert [d for i, d in enumerate(data) if i not in hit] == [d for d in got if data.index(d) not in hit]


def test_a_flipped_frame_type_fails_the_checksum(tmp_path):
    """Hypothesis found it: flipping the header frame's type byte (0 → 1) made the header pass as a record,
    because the checksum covered only the payload. It covers the type byte too now."""
    data = [noise(i, 40) for i in range(3)]
    path = _log_of(tmp_path, data).segments()[0]
    raw = bytearray(path.read_bytes())
    raw[4] ^= 1  # the first frame's type byte
    path.write_bytes(bytes(raw))
    log = SegmentLog(tmp_path)
    got = records(log)
    assert got == data and len(log.damage) == 1, (got, log.damage)


def test_frames_written_before_the_type_was_checksummed_still_read(tmp_path):
    """A typed frame carrying the old crc32(payload) is accepted (logs written by earlier builds)."""
    payload = b"an old record"
    old = FRAMES.head.pack(FRAMES.magic, RECORD, len(payload), zlib.crc32(payload)) + payload
    found = FRAMES.parse(memoryview(old), 0)
    assert isinstance(found, Record) and found.payload == payload and found.kind == RECORD
    assert FRAMES.parse(memoryview(FRAMES.pack(payload, RECORD)), 0).payload == payload

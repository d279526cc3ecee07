"""Segment log: records come back in order across segments, torn tails are cut, old segments pruned."""

from __future__ import annotations

import logging

import numpy as np

from replay.segment_log import SegmentLog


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


def test_torn_tail_is_cut_with_warning(tmp_path, caplog):
    log = SegmentLog(tmp_path)
    log.start({})
    for i in range(5):
        log.append(b"record %d" % i * 100)
    log.close()
    path = log.segments()[-1]
    size = path.stat().st_size
    with path.open("r+b") as f:
        f.truncate(size - 7)  # a crash in the middle of the last frame
    with caplog.at_level(logging.WARNING):
        again = SegmentLog(tmp_path)
        got = records(again)
    assert got == [b"record %d" % i * 100 for i in range(4)]
    assert again.cut == 1 and "cutting the tail" in caplog.text
    assert path.stat().st_size < size - 7
    again.start({})
    again.append(b"after restart")
    again.close()
    assert records(SegmentLog(tmp_path))[-1] == b"after restart"


def test_corrupt_frame_ends_its_segment(tmp_path):
    log = SegmentLog(tmp_path)
    log.start({})
    for i in range(3):
        log.append(bytes([65 + i]) * 50)
    log.close()
    path = log.segments()[-1]
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF  # flip a byte inside the last record
    path.write_bytes(bytes(raw))
    assert records(SegmentLog(tmp_path)) == [b"A" * 50, b"B" * 50]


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

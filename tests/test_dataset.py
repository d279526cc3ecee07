"""The expert dataset file: round trip, float16 rule, damage detection and resume after a torn write."""

from __future__ import annotations

import struct
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import random_batch

from common.dataset import (
    FLOAT16_TOLERANCE,
    DatasetError,
    DatasetWriter,
    iter_dataset,
    make_header,
    read_dataset,
    scan_dataset,
)
from common.transition import TransitionBatch


def _header(action_space: str = "xyt") -> dict:
    return make_header("2s", action_space, {"env": {"task": "2s"}}, {"program": "test"})


def _write(path: Path, batches: list[TransitionBatch], action_space: str = "xyt") -> None:
    with DatasetWriter(path, _header(action_space)) as w:
        for k, b in enumerate(batches):
            w.append(b, meta={"episodes": 1, "next_episode": k + 1})


@pytest.mark.parametrize("action_space", ["xyt", "6dof"])
def test_round_trip_keeps_values_and_counts(tmp_path: Path, action_space: str) -> None:
    rng = np.random.default_rng(0)
    batches = [random_batch(rng, 5, action_space), random_batch(rng, 3, action_space)]
    path = tmp_path / "d.expert"
    _write(path, batches, action_space)
    header, got = read_dataset(path)
    want = TransitionBatch.concatenate(batches)
    assert header["task"] == "2s" and header["action_space"] == action_space
    assert header["counts"] == {"transitions": 8, "chunks": 2, "episodes": 2, "episodes_tried": 2}
    assert sorted(got.names) == sorted(want.names)
    for name in want.names:
        a, b = got.arrays[name], want.arrays[name]
        assert a.dtype == b.dtype and a.shape == b.shape, name
        if a.dtype == np.float32:
            assert np.max(np.abs(a - b)) < FLOAT16_TOLERANCE, name
        else:
            assert np.array_equal(a, b), name
    streamed = [b for _, b in iter_dataset(path)]
    assert [len(b) for b in streamed] == [5, 3]


def test_float16_only_within_tolerance(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    low, high = random_batch(rng, 4, top=0.12), random_batch(rng, 4, top=0.3)
    # float16 values in [0.25, 0.3] m are 0.24 mm apart, so some round by > 0.1 mm: float32, kept exactly.
    high.heightmap[:] = rng.uniform(0.25, 0.3, high.heightmap.shape).astype(np.float32)
    _write(tmp_path / "low", [low])
    _write(tmp_path / "high", [high])
    _, got_low = read_dataset(tmp_path / "low")
    _, got_high = read_dataset(tmp_path / "high")
    assert 0 < np.max(np.abs(got_low.heightmap - low.heightmap)) < FLOAT16_TOLERANCE  # stored as float16
    assert np.array_equal(got_high.heightmap, high.heightmap)  # stored as float32
    assert (tmp_path / "low").stat().st_size < (tmp_path / "high").stat().st_size


def test_bad_magic_and_version_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "d.expert"
    _write(path, [random_batch(np.random.default_rng(2), 2)])
    raw = bytearray(path.read_bytes())
    bad = tmp_path / "bad_magic.expert"
    bad.write_bytes(b"NOTADATA" + raw[8:])
    with pytest.raises(DatasetError, match=r"bad_magic\.expert.*bad magic"):
        read_dataset(bad)
    raw[8:12] = struct.pack("<I", 99)
    bad = tmp_path / "bad_version.expert"
    bad.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"bad_version\.expert.*version 99"):
        read_dataset(bad)
    with pytest.raises(DatasetError, match="does not exist"):
        read_dataset(tmp_path / "missing.expert")


def test_truncated_and_corrupt_chunks_are_reported(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    path = tmp_path / "d.expert"
    _write(path, [random_batch(rng, 2), random_batch(rng, 2)])
    scan = scan_dataset(path)
    second = scan.chunks[1].offset
    raw = path.read_bytes()
    torn = tmp_path / "torn.expert"
    torn.write_bytes(raw[: second + 30])
    with pytest.raises(DatasetError, match=rf"torn\.expert.*truncated chunk 1 at byte {second}"):
        read_dataset(torn)
    corrupt = bytearray(raw)
    corrupt[second + 40] ^= 0xFF
    bad = tmp_path / "corrupt.expert"
    bad.write_bytes(bytes(corrupt))
    with pytest.raises(
        DatasetError, match=rf"corrupt\.expert.*checksum mismatch in chunk 1 at byte {second}"
    ):
        read_dataset(bad)


def test_append_rejects_wrong_shapes(tmp_path: Path) -> None:
    batch = random_batch(np.random.default_rng(4), 2, "xyt")
    with DatasetWriter(tmp_path / "d.expert", _header("6dof")) as w:
        with pytest.raises(DatasetError, match=r"d\.expert.*wrong shape for 'in_hand'"):
            w.append(batch)


def test_resume_truncates_the_torn_tail_and_appends(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    batches = [random_batch(rng, 3) for _ in range(3)]
    path = tmp_path / "d.expert"
    _write(path, batches)
    third = scan_dataset(path).chunks[2].offset
    with open(path, "r+b") as f:  # an interrupted third append
        f.truncate(third + 100)
    scan = scan_dataset(path)
    assert len(scan.chunks) == 2 and scan.torn is not None and "chunk 2" in scan.torn
    with DatasetWriter(path, _header(), resume=True) as w:
        assert w.rows == 6 and w.chunks[-1].meta["next_episode"] == 2
        w.append(batches[2], meta={"episodes": 1, "next_episode": 3})
    _write(tmp_path / "straight.expert", batches)
    assert path.read_bytes() == (tmp_path / "straight.expert").read_bytes()


def test_resume_refuses_a_different_header(tmp_path: Path) -> None:
    path = tmp_path / "d.expert"
    _write(path, [random_batch(np.random.default_rng(6), 2)])
    other = make_header("4s", "xyt", {"env": {"task": "4s"}}, {})
    with pytest.raises(DatasetError, match=r"cannot resume .*d\.expert"):
        DatasetWriter(path, other, resume=True)
    # a config that differs in one physics key names that key and both values
    grip = make_header("2s", "xyt", {"env": {"task": "2s", "grip_force": 40.0}}, {"program": "test"})
    with pytest.raises(DatasetError, match=r"config\.env\.grip_force \(file None, run 40\.0\)"):
        DatasetWriter(path, grip, resume=True)


DATA = Path(__file__).parent / "data"


def pre_schema_transitions() -> list:
    """The transitions in tests/data/pre_schema.* (written by the code before common/schema.py existed)."""
    from common.transition import Observation, Transition

    def obs(i: int, holding: bool) -> Observation:
        hm = np.zeros((90, 90), np.float32)
        hm[10 + i : 20 + i, 30:40] = 0.025 * (i + 1)
        ih = np.zeros((1, 24, 24), np.float32)
        ih[0, 5:9, 5:9] = 0.01 * i
        return Observation(hm, ih, holding)

    frames = [obs(i, bool(i % 2)) for i in range(7)]
    return [
        Transition(frames[i], np.array([i, 2 * i, i % 8]), float(i == 5), i == 5, frames[i + 1], 6 - i, True)
        for i in range(6)
    ]


def test_a_pre_schema_dataset_still_loads_and_the_format_is_unchanged(tmp_path: Path) -> None:
    trs = pre_schema_transitions()
    header, got = read_dataset(DATA / "pre_schema.expert")
    want = TransitionBatch.stack(trs)
    assert header["counts"]["transitions"] == 6 and header["creation"] == {"program": "fixture"}
    for name in want.names:
        assert np.allclose(got.arrays[name], want.arrays[name], atol=FLOAT16_TOLERANCE), name
    path = tmp_path / "again.expert"
    with DatasetWriter(path, make_header("2s", "xyt", {"env": {"task": "2s"}}, {"program": "fixture"})) as w:
        w.append(TransitionBatch.stack(trs[:3]), meta={"episodes": 0, "next_episode": 0})
        w.append(TransitionBatch.stack(trs[3:]), meta={"episodes": 1, "next_episode": 1})
    assert _layout(path) == _layout(DATA / "pre_schema.expert")  # same header, keys, dtypes, shapes, bytes


def _layout(path: Path) -> list:
    """A file's header bytes and its chunks' decoded maps (the order of keys inside a map is free)."""
    from common import compression
    from common.dataset import CHUNKS, PREAMBLE
    from common.framing import scan_records

    raw = path.read_bytes()
    with path.open("rb") as f:
        _, start = PREAMBLE.read(f, path)
    chunks = [
        msgpack.unpackb(compression.decompress(r.payload, 1 << 30)) for r in scan_records(raw, start, CHUNKS)
    ]
    return [raw[:start], *chunks]

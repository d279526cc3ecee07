"""Hostile transitions: every known attack is refused by the decoder with its reason, and through a real
replay process it is counted, crashes nothing, reaches no table or batch, and survives a restart; the
decoders raise only WireError on fuzzed bytes (hypothesis)."""

from __future__ import annotations

import io
import time

import msgpack
import numpy as np
import pytest
import yaml
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_replay_service import SPEC, Replay, check_batch, finish, start_publishers, synthetic

from common import wire
from common.flow import decode_flow
from common.transport import DataPublisher
from common.wire import WireError, decode_transition, encode_transition
from replay.admission import Admission

META = dict(actor="rogue", incarnation=1, episode=0, t=0, seq=0)


def _valid(seq: int = 0, **meta) -> bytes:
    return encode_transition(synthetic(0, seq), **(META | {"seq": seq} | meta))


def _edited(edit, data: bytes | None = None) -> bytes:
    msg = msgpack.unpackb(data or _valid(), raw=False)
    edit(msg)
    return msgpack.packb(msg, use_bin_type=True)


def _heights(value: float) -> bytes:
    def edit(msg):
        msg["obs"]["heightmap"] = wire.pack_array(np.full(SPEC.heightmap_shape, value, np.float32))

    return _edited(edit)


def _bomb(size: int = 1 << 30) -> bytes:
    """A 32 KB zstd frame that declares and inflates to ``size`` bytes of zeros."""
    buf = io.BytesIO()
    with zstandard.ZstdCompressor(level=1).stream_writer(buf, size=size, closefd=False) as w:
        chunk = bytes(1 << 20)
        for _ in range(size >> 20):
            w.write(chunk)
    return buf.getvalue()


def _stream_frame(data: bytes) -> bytes:
    """``data`` as a zstd stream frame: valid zstd, but with no content size in its header."""
    c = zstandard.ZstdCompressor(level=1).compressobj()
    return c.compress(data) + c.flush()


ATTACKS = {
    "reward 1e30": (lambda: _edited(lambda m: m.update(reward=1e30)), "field 'reward' = 1e+30 is outside"),
    "reward 0.5": (lambda: _edited(lambda m: m.update(reward=0.5)), "a whole number in [0.0, 1.0]"),
    "heights 1e6": (lambda: _heights(1e6), "field 'obs.heightmap' = 1000000.0 is outside"),
    "heights -1": (lambda: _heights(-1.0), "field 'obs.heightmap' = -1.0 is outside"),
    "20 MB extra field": (lambda: _edited(lambda m: m.update(junk=bytes(20 << 20))), "exceeds the"),
    "small extra field": (lambda: _edited(lambda m: m.update(junk=1)), "unknown field(s) 'junk'"),
    "extra obs field": (lambda: _edited(lambda m: m["obs"].update(junk=1)), "unknown field(s) 'obs.junk'"),
    "zstd bomb": (_bomb, "declares 1073741824 bytes, more than"),
    "seq 2^63+5": (
        lambda: _edited(lambda m: m.update(seq=2**63 + 5)),
        "field 'seq' = 9223372036854775813 exceeds",
    ),
    "incarnation 2^60": (lambda: _edited(lambda m: m.update(incarnation=2**60)), "field 'incarnation'"),
    "episode 2^54": (lambda: _edited(lambda m: m.update(episode=2**54)), "field 'episode'"),
    "step_left 10^6": (lambda: _edited(lambda m: m.update(step_left=10**6)), "field 'step_left' = 1000000"),
    "zstd stream frame": (lambda: _stream_frame(_valid()), "without a content size"),
    "trailing zstd frame": (lambda: wire.compression.compress(_valid()) * 2, "unused data"),
}


@pytest.mark.parametrize("case", list(ATTACKS))
def test_known_attacks_are_refused_by_the_decoder_with_a_reason(case):
    make, reason = ATTACKS[case]
    with pytest.raises(WireError) as err:
        decode_transition(make(), SPEC, keep_half=True)
    assert reason in str(err.value), str(err.value)


def test_valid_messages_still_decode_compressed_or_not():
    assert decode_transition(_valid(7), SPEC).seq == 7
    packed = encode_transition(synthetic(0, 7), compress=True, **META)
    assert decode_transition(packed, SPEC).transition.reward == 0.0


def test_admission_refuses_a_sender_over_its_rates_and_refills():
    now = [0.0]
    adm = Admission(messages_per_s=10, bytes_per_s=1000, burst_seconds=1.0, clock=lambda: now[0])
    assert [adm.admit("a", 10) for _ in range(10)] == [None] * 10
    assert "sender_messages_per_s" in adm.admit("a", 10)
    assert adm.admit("b", 10) is None  # another sender has its own buckets
    now[0] = 0.5  # half a second refills 5 messages and 500 bytes
    assert [adm.admit("a", 10) for _ in range(5)] == [None] * 5 and adm.admit("a", 10) is not None
    now[0] = 10.0
    assert "sender_bytes_per_s" in adm.admit("a", 5000)
    unlimited = Admission(0, 0, 1.0)
    assert all(unlimited.admit("x", 10**9) is None for _ in range(10000))


# -- fuzzing: random and mutated bytes raise WireError only ----------------------------------------------
DECODERS = [
    lambda d: decode_transition(d, SPEC, keep_half=True),
    lambda d: wire.decode_sample_reply(d, SPEC),
    wire.decode_ack,
    wire.decode_weights,
    wire.decode_sample_request,
    wire.decode_stats,
    wire.decode_control,
    wire.peek_kind,
    decode_flow,
]
SEEDS = [
    _valid(3),
    encode_transition(synthetic(0, 3), compress=True, **META),
    wire.encode_ack("a", 1, [1, 2, 3]),
    wire.encode_weights(1, 2, "x", {"w": np.ones((2, 3), np.float32)}),
    wire.encode_sample_request(32, "selfplay"),
    wire.encode_control("stop"),
]
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _only_wire_errors(data: bytes) -> None:
    for decode in DECODERS:
        try:
            decode(data)
        except WireError:
            pass


@FUZZ
@given(st.binary(max_size=512))
def test_fuzz_random_bytes(data):
    _only_wire_errors(data)


@FUZZ
@given(st.sampled_from(SEEDS), st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), max_size=8))
def test_fuzz_flipped_bytes(seed, flips):
    data = bytearray(seed)
    for pos, value in flips:
        data[pos % len(data)] = value
    _only_wire_errors(bytes(data))
    _only_wire_errors(bytes(data[: flips[0][0] % len(data)]) if flips else bytes(data))


_LEAVES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**64), 2**64 - 1),
    st.floats(),
    st.text(max_size=8),
    st.binary(max_size=64),
)
_VALUES = st.recursive(
    _LEAVES,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=12,
)


@FUZZ
@given(st.sampled_from(SEEDS), st.data())
def test_fuzz_structured_mutations(seed, data):
    """Replace one field (at any depth of the map) by an arbitrary msgpack value."""
    msg = msgpack.unpackb(
        wire.compression.decompress(seed, 1 << 24) if wire.is_compressed(seed) else seed, raw=False
    )
    node = msg
    while True:
        key = data.draw(st.sampled_from(sorted(node)))
        if isinstance(node[key], dict) and node[key] and data.draw(st.booleans()):
            node = node[key]
            continue
        node[key] = data.draw(_VALUES)
        break
    try:
        packed = msgpack.packb(msg, use_bin_type=True)
    except (OverflowError, ValueError):
        return
    _only_wire_errors(packed)


# -- through a real replay process --------------------------------------------------------------------------
@pytest.fixture
def limited_replay(tmp_path):
    r = Replay(tmp_path)
    cfg = yaml.safe_load(r.config.read_text())
    cfg["replay"] |= {"sender_messages_per_s": 50, "sender_burst_seconds": 1.0}
    r.config.write_text(yaml.safe_dump(cfg))
    r.start()
    yield r
    r.close()


def _wait_rejected(replay: Replay, total: int) -> dict:
    deadline = time.monotonic() + 30
    while sum((stats := replay.stats())["rejected"].values()) < total:
        assert time.monotonic() < deadline, stats
    return stats


@pytest.mark.slow
def test_attacks_through_the_replay_are_counted_and_never_stored(limited_replay):
    replay = limited_replay
    procs, out = start_publishers(replay, [20], faults=(0.0, 0.0))
    assert finish(procs, out)[0][1]
    rogue = DataPublisher(replay.session, replay.keys.transitions("rogue"))
    for make, _ in ATTACKS.values():
        rogue.put(make())
        time.sleep(0.05)  # within the rogue's own rate limit
    stats = _wait_rejected(replay, len(ATTACKS))
    assert stats["rejected"] == {"malformed": len(ATTACKS)}, stats
    assert stats["sizes"]["selfplay"] == 20 and replay.proc.poll() is None
    text = replay.log.read_text()
    assert "from 'rogue'" in text and "declares 1073741824 bytes" in text and "Traceback" not in text
    flood = DataPublisher(replay.session, replay.keys.transitions("flooder"))
    for seq in range(300):  # 300 at once against 50/s with a 1 s burst
        flood.put(_valid(seq, actor="flooder"))
    stats = replay.stats()
    deadline = time.monotonic() + 20

    # each flood message is stored, rate-limited, or deferred as over the flooder's fair share (when the
    # replay heard actor0 long enough before the flood to count it as an established sender)
    def refused(stats: dict) -> int:
        return stats["rejected"].get("rate_limited", 0) + stats["rejected"].get("over_fair_share", 0)

    while refused(stats) + stats["sizes"]["selfplay"] - 20 < 300:
        assert time.monotonic() < deadline, stats
        stats = replay.stats()
    assert refused(stats) >= 200 and stats["sizes"]["selfplay"] - 20 <= 100
    check_batch(replay, {0: 300})  # sampled rows are real, in-bounds transitions
    replay.stop()
    replay.start()  # the log holds no refused message, so restore works and keeps every stored transition
    assert replay.stats()["sizes"]["selfplay"] == stats["sizes"]["selfplay"]

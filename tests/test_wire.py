"""Wire format: round trips of every message kind and rejection of each kind of malformed input."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common.config import load_config
from common.transition import Observation, Transition, TransitionBatch
from common.wire import (
    FLOAT16_TOLERANCE,
    Retry,
    WireError,
    WireSpec,
    decode_ack,
    decode_batch,
    decode_control,
    decode_sample_reply,
    decode_sample_request,
    decode_stats,
    decode_transition,
    decode_weights,
    encode_ack,
    encode_batch,
    encode_control,
    encode_retry,
    encode_sample_request,
    encode_stats,
    encode_transition,
    encode_weights,
    is_compressed,
    pack_image,
)

XYT = WireSpec.from_config(load_config(None))
SIXDOF = WireSpec.from_config(load_config(None, ["env.action_space=6dof"]))


def make_transition(spec: WireSpec, rng: np.random.Generator, expert: bool = False) -> Transition:
    def obs(holding: bool) -> Observation:
        hm = rng.uniform(0.0, 0.2, spec.heightmap_shape).astype(np.float32)
        return Observation(hm, rng.uniform(0.0, 0.2, spec.in_hand_shape).astype(np.float32), holding)

    action = np.array([rng.integers(0, n) for n in spec.action_sizes], dtype=np.int64)
    return Transition(obs(False), action, 1.0, True, obs(True), 3, expert)


def encode(tr: Transition, **kw) -> bytes:
    meta = dict(actor="a1", incarnation=2, episode=5, t=1, seq=7, policy_version=4) | kw
    return encode_transition(tr, **meta)


def raw_transition(spec: WireSpec = XYT) -> dict:
    return msgpack.unpackb(encode(make_transition(spec, np.random.default_rng(0))), raw=False)


def test_spec_from_config_follows_action_space():
    assert XYT.action_sizes == (90, 90, 8) and XYT.in_hand_shape == (1, 24, 24)
    assert SIXDOF.action_sizes == (90, 90, 8, 16, 7, 7) and SIXDOF.in_hand_shape == (3, 24, 24)


@pytest.mark.parametrize("spec", [XYT, SIXDOF], ids=["xyt", "6dof"])
@pytest.mark.parametrize("compress", [False, True])
def test_transition_round_trip(spec, compress):
    tr = make_transition(spec, np.random.default_rng(1), expert=True)
    data = encode(tr, compress=compress)
    assert is_compressed(data) == compress
    msg = decode_transition(data, spec)
    assert (msg.actor, msg.incarnation, msg.episode, msg.t, msg.seq, msg.policy_version) == (
        "a1",
        2,
        5,
        1,
        7,
        4,
    )
    out = msg.transition
    assert out.obs.heightmap.dtype == np.float32
    assert np.abs(out.obs.heightmap - tr.obs.heightmap).max() < FLOAT16_TOLERANCE
    assert np.abs(out.next_obs.in_hand - tr.next_obs.in_hand).max() < FLOAT16_TOLERANCE
    assert np.array_equal(out.action, tr.action) and out.action.dtype == np.int64
    assert (out.reward, out.done, out.step_left, out.expert) == (1.0, True, 3, True)
    assert (out.obs.holding, out.next_obs.holding) == (False, True)


def test_float16_used_only_within_tolerance():
    low = np.linspace(0.0, 0.25, 8100, dtype=np.float32).reshape(90, 90)
    assert pack_image(low)[0] == "<f2"
    assert np.abs(np.frombuffer(pack_image(low)[2], np.float16).astype(np.float32) - low.ravel()).max() < 1e-4
    high = np.linspace(0.25, 0.5, 8100, dtype=np.float32).reshape(90, 90)  # float16 spacing 2.4e-4 here
    packed = pack_image(high)
    assert packed[0] == "<f4" and np.array_equal(np.frombuffer(packed[2], np.float32), high.ravel())


def test_compressed_transition_is_much_smaller():
    tr = make_transition(XYT, np.random.default_rng(2))
    tr.obs.heightmap[:] = 0.0
    tr.obs.heightmap[40:50, 40:50] = 0.03
    tr.next_obs.heightmap[:] = tr.obs.heightmap
    assert len(encode(tr, compress=True)) * 10 < len(encode(tr))


def _mutated(mutate) -> bytes:
    msg = raw_transition()
    mutate(msg)
    return msgpack.packb(msg, use_bin_type=True)


def _set_array(msg, path, dtype, shape, data):
    node = msg
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = [dtype, shape, data]


NAN_HM = np.full((90, 90), np.nan, np.float32).tobytes()
INF_REWARD = float("inf")
BAD_CASES = {
    "not msgpack": (lambda: b"\xc1\xff garbage", "not a msgpack message"),
    "not a map": (lambda: msgpack.packb([1, 2, 3]), "must be a msgpack map"),
    "wrong version": (lambda: _mutated(lambda m: m.update(v=99)), "schema version 99"),
    "wrong kind": (lambda: _mutated(lambda m: m.update(kind="weights")), "field 'kind'"),
    "missing field": (lambda: _mutated(lambda m: m.pop("reward")), "field 'reward' is missing"),
    "wrong type": (lambda: _mutated(lambda m: m.update(done=1)), "field 'done'"),
    "bad actor id": (lambda: _mutated(lambda m: m.update(actor="a/b")), "field 'actor'"),
    "negative seq": (lambda: _mutated(lambda m: m.update(seq=-1)), "field 'seq' = -1"),
    "wrong dtype": (
        lambda: _mutated(lambda m: _set_array(m, ("obs", "heightmap"), "<f8", [90, 90], bytes(90 * 90 * 8))),
        "field 'obs.heightmap': dtype '<f8'",
    ),
    "big endian": (
        lambda: _mutated(lambda m: _set_array(m, ("obs", "heightmap"), ">f4", [90, 90], bytes(90 * 90 * 4))),
        "dtype '>f4'",
    ),
    "wrong shape": (
        lambda: _mutated(lambda m: _set_array(m, ("obs", "heightmap"), "<f4", [64, 64], bytes(64 * 64 * 4))),
        "shape [64, 64] does not match the run's [90, 90]",
    ),
    "short buffer": (
        lambda: _mutated(lambda m: _set_array(m, ("next_obs", "in_hand"), "<f4", [1, 24, 24], bytes(10))),
        "10 bytes for shape",
    ),
    "nan heightmap": (
        lambda: _mutated(lambda m: _set_array(m, ("obs", "heightmap"), "<f4", [90, 90], NAN_HM)),
        "NaN or infinite",
    ),
    "inf reward": (
        lambda: _mutated(lambda m: m.update(reward=INF_REWARD)),
        "field 'reward' = inf is not finite",
    ),
    "index out of range": (
        lambda: _mutated(
            lambda m: _set_array(m, ("action",), "<i8", [3], np.array([3, 4, 8], np.int64).tobytes())
        ),
        "field 'action[2]' = 8 is out of range [0, 8)",
    ),
    "negative index": (
        lambda: _mutated(
            lambda m: _set_array(m, ("action",), "<i8", [3], np.array([-1, 4, 2], np.int64).tobytes())
        ),
        "field 'action[0]' = -1",
    ),
    "wrong action length": (
        lambda: _mutated(lambda m: _set_array(m, ("action",), "<i8", [6], np.zeros(6, np.int64).tobytes())),
        "field 'action': shape [6]",
    ),
    "corrupt zstd": (lambda: b"\x28\xb5\x2f\xfd" + b"\x00" * 20, "compressed message refused: zstd frame"),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_malformed_transition_rejected_with_reason(case):
    make, reason = BAD_CASES[case]
    with pytest.raises(WireError, match=None) as err:
        decode_transition(make(), XYT)
    assert reason in str(err.value), str(err.value)


def test_6dof_message_rejected_by_xyt_run():
    data = encode(make_transition(SIXDOF, np.random.default_rng(3)))
    with pytest.raises(WireError, match="in_hand"):
        decode_transition(data, XYT)


def test_ack_round_trip_and_rejection():
    ack = decode_ack(encode_ack("7", 3, [1, 2, 5]))
    assert (ack.actor, ack.incarnation, ack.seqs.tolist()) == ("7", 3, [1, 2, 5])
    with pytest.raises(WireError, match="kind"):
        decode_ack(encode_control("stop"))


def _batch(spec: WireSpec, n: int) -> TransitionBatch:
    rng = np.random.default_rng(4)
    return TransitionBatch.stack([make_transition(spec, rng) for _ in range(n)])


def test_batch_round_trip_and_sample_reply():
    batch = _batch(SIXDOF, 5)
    data = encode_batch(
        batch,
        ids=np.arange(5),
        table=np.array([0, 0, 1, 1, 1]),
        policy_version=np.full(5, 9),
        phase="selfplay",
    )
    out = decode_sample_reply(data, SIXDOF)
    assert (
        out.phase == "selfplay"
        and out.ids.tolist() == [0, 1, 2, 3, 4]
        and out.table.tolist() == [0, 0, 1, 1, 1]
    )
    assert np.abs(out.batch.next_heightmap - batch.next_heightmap).max() < FLOAT16_TOLERANCE
    assert np.array_equal(out.batch.action, batch.action) and out.batch.heightmap.dtype == np.float32
    with pytest.raises(WireError, match="field 'in_hand': shape"):
        decode_batch(data, XYT)
    retry = decode_sample_reply(encode_retry("rate limited", 0.05), XYT)
    assert isinstance(retry, Retry) and retry.reason == "rate limited"


def test_sample_request_validation():
    req = decode_sample_request(encode_sample_request(32, "pretrain"))
    assert (req.batch_size, req.phase) == (32, "pretrain")
    with pytest.raises(WireError, match="phase"):
        decode_sample_request(encode_sample_request(32, "eval"))
    with pytest.raises(WireError, match="batch_size"):
        decode_sample_request(encode_sample_request(0, "selfplay"))


def test_weights_round_trip_and_checksum():
    tensors = {
        "q1.w": np.random.default_rng(5).normal(size=(4, 3)).astype(np.float32),
        "q1.b": np.zeros(4, np.float32),
    }
    w = decode_weights(encode_weights(3, 300, "abc123", tensors, compress=True))
    assert (w.version, w.step, w.arch) == (3, 300, "abc123")
    assert all(np.array_equal(w.tensors[k], v) for k, v in tensors.items())
    msg = msgpack.unpackb(encode_weights(3, 300, "abc123", tensors), raw=False)
    msg["tensors"]["q1.b"][2] = np.ones(4, np.float32).tobytes()
    with pytest.raises(WireError, match="checksum"):
        decode_weights(msgpack.packb(msg, use_bin_type=True))


def test_stats_and_control():
    s = decode_stats(encode_stats("replay", 0, {"sizes": {"expert": 3}}))
    assert (s.role, s.ident, s.data) == ("replay", "0", {"sizes": {"expert": 3}})
    assert decode_control(encode_control("pause", "actor")).command == "pause"
    with pytest.raises(ValueError, match="control command"):
        encode_control("explode")


def test_outbox_resends_with_backoff_and_forgets_acked():
    from actor.outbox import Outbox

    box = Outbox(capacity=3, resend_seconds=1.0)
    for seq in range(3):
        box.add(seq, b"p%d" % seq, now=0.0)
    assert box.full and box.due(0.5) == []
    with pytest.raises(ValueError, match="full"):
        box.add(3, b"p3", now=0.0)
    assert box.ack([1, 7]) == 1 and box.pending() == [0, 2]
    assert [s for s, _ in box.due(1.0)] == [0, 2]
    assert box.due(2.5) == [] and [s for s, _ in box.due(3.0)] == [0, 2]  # second resend after 2 s
    assert box.resent == 4


def test_outbox_timeout_follows_the_ack_round_trip():
    from actor.outbox import Outbox

    box = Outbox(capacity=8, resend_seconds=1.0)
    for seq in range(4):
        box.add(seq, b"p", now=0.0)
    box.ack([0], now=3.0)  # a slow replay: 3 s round trip → timeout 12 s
    assert box.timeout == 12.0 and box.due(11.0) == []
    assert [s for s, _ in box.due(12.0)] == [1, 2, 3]
    box.ack([1], now=12.5)  # resent: not timed (Karn's rule)
    assert box.timeout == 12.0

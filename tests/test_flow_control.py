"""The two-sided rate limiter (Reverb's SampleToInsertRatio) and the ``flow`` hold/go signal.

Unit part: the limiter's bounds, its no-deadlock guarantee over every reachable state of a small model, the
wait accounting, and the flow message codec. Zenoh part: a real FlowPublisher → FlowGate round trip on
loopback (hold blocks, go releases, a hold nobody refreshes lapses).
"""

import threading
import time

import pytest

from common.config import TransportConfig
from common.flow import HOLD_TTL, FlowGate, FlowPublisher, decode_flow, encode_flow
from common.keys import Keys
from common.transport import open_session
from common.wire import WireError
from replay.ratelimit import GO, HOLD, RateLimiter, SampleToInsertRatio


def test_limits_are_validated_with_the_key_named():
    with pytest.raises(ValueError, match="min_size"):
        SampleToInsertRatio(6.4, 0.5, 0)
    with pytest.raises(ValueError, match="samples_per_insert"):
        SampleToInsertRatio(0.0, 0.5, 32)
    with pytest.raises(ValueError, match="spi_error"):
        SampleToInsertRatio(6.4, float("nan"), 32)
    lim = SampleToInsertRatio(6.4, 0.5, 32)
    assert (lim.lower, lim.hold_at, lim.upper) == pytest.approx((5.9, 6.15, 6.9))
    assert SampleToInsertRatio(1.0, 2.0, 32).lower == 0.0  # band reaches 0: actors are never held


def test_learner_waits_above_the_band_and_actors_below_it():
    lim = RateLimiter(min_size=32, samples_per_insert=6.4, error=0.5, max_batch=32)
    assert "min_size" in lim.check(32, "selfplay", size=10)
    assert lim.check(32, "pretrain", size=100) is None  # pretraining: only min_size
    assert "samples per insert" in lim.check(32, "selfplay", size=100)  # no self-play inserts yet
    assert lim.flow(size=100) == GO
    lim.insert(4)  # 4 inserts, 0 samples: a batch of 32 would exceed 6.9 · 4, so the learner could not
    assert lim.flow(size=100) == GO  # sample yet: holding the actors now would stall both sides
    lim.insert(1)  # 5 inserts: 32 <= 34.5, the learner may sample, the actors wait for it
    assert lim.flow(size=100) == HOLD
    assert lim.flow(size=10) == GO  # below min_size the replay must fill, whatever the ratio
    assert lim.check(32, "selfplay", size=100) is None  # held actors ⇒ the learner may sample
    lim.sampled(32, "selfplay")
    assert lim.flow(size=100) == GO
    assert RateLimiter(32, 6.4, 0.5, limit_actors=False).flow(size=100) == GO


@pytest.mark.parametrize("spi,error,batch", [(6.4, 0.5, 32), (6.4, 0.0, 32), (1.0, 0.25, 7), (20.0, 5.0, 64)])
def test_no_state_holds_both_sides(spi, error, batch):
    """Run both sides greedily from every start; whenever one side is refused the other may proceed."""
    lim = RateLimiter(min_size=1, samples_per_insert=spi, error=error, max_batch=batch)
    for step in range(20_000):
        can_sample = lim.check(batch, "selfplay", size=10**6) is None
        can_insert = lim.flow(size=10**6) == GO
        assert can_sample or can_insert, f"deadlock at inserts {lim.inserts}, samples {lim.samples}"
        if can_insert and (step % 3 or not can_sample):
            lim.insert()
        else:
            lim.sampled(batch, "selfplay")
    assert spi - error - batch / lim.inserts <= lim.ratio <= spi + error  # in the band, up to one batch


def test_waits_are_accounted_from_the_callers_clock():
    lim = RateLimiter(min_size=1, samples_per_insert=6.4, error=0.5, max_batch=32)
    lim.check(32, "selfplay", size=100, now=10.0)  # refused
    lim.check(32, "selfplay", size=100, now=11.0)  # still refused: one interval
    assert lim.waits(12.0)[0] == pytest.approx(2.0)
    lim.insert(10)
    assert lim.check(32, "selfplay", size=100, now=12.5) is None
    assert lim.learner_wait_s == pytest.approx(2.5)
    lim.insert(100)
    assert lim.flow(size=100, now=20.0) == HOLD
    lim.sampled(700, "selfplay")
    assert lim.flow(size=100, now=23.0) == GO
    assert lim.actor_hold_s == pytest.approx(3.0)


def test_restore_starts_on_target_and_measured_excludes_it():
    lim = RateLimiter(32, 6.4, 0.5)
    lim.restore(1000)
    assert lim.ratio == pytest.approx(6.4) and lim.measured == 0.0
    assert lim.flow(size=2000) == GO
    lim.insert(10)
    lim.sampled(60, "selfplay")
    assert lim.measured == pytest.approx(6.0)


def test_flow_codec_validates():
    f = decode_flow(encode_flow("hold", 10, 50, 5.0))
    assert (f.state, f.inserts, f.samples, f.ratio) == ("hold", 10, 50, 5.0)
    with pytest.raises(ValueError, match="flow state"):
        encode_flow("stop", 0, 0, 0.0)
    import msgpack

    from common.wire import VERSION

    bad = {"v": VERSION, "kind": "flow", "state": "wait", "inserts": 1, "samples": 1, "ratio": 1.0}
    with pytest.raises(WireError, match="'state'"):
        decode_flow(msgpack.packb(bad))
    with pytest.raises(WireError, match="inserts"):
        decode_flow(msgpack.packb(bad | {"state": "go", "inserts": True}))
    with pytest.raises(WireError, match="msgpack"):
        decode_flow(b"\xc1garbage")
    with pytest.raises(WireError, match="exceeds"):
        decode_flow(b"x" * 5000)


@pytest.fixture
def zenoh_pair(port):
    """Two real Zenoh sessions on loopback: the first listens, the second connects to it."""
    a = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    b = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    yield a, b
    b.close()
    a.close()


def test_gate_holds_until_go_over_zenoh(zenoh_pair):
    pub_session, sub_session = zenoh_pair
    keys = Keys("flowtest")
    gate = FlowGate(sub_session, keys, "0")
    pub = FlowPublisher(pub_session, keys)
    try:
        pub._pub.wait_matched(5.0)
        deadline = time.monotonic() + 10.0
        while gate.held() is None and time.monotonic() < deadline:
            pub.update(HOLD, 100, 10, 0.1, now=time.monotonic())  # re-put once a second, as the replay does
            time.sleep(0.01)
        assert gate.held() is not None
        stop = threading.Event()

        def release() -> None:  # after 0.5 s: go, refreshed as the replay refreshes it
            time.sleep(0.5)
            while not stop.is_set():
                pub.update(GO, 100, 700, 7.0, now=time.monotonic())
                time.sleep(0.01)

        releaser = threading.Thread(target=release)
        releaser.start()
        waited = gate.wait(stop)
        stop.set()
        releaser.join()
        assert 0.4 < waited < HOLD_TTL - 1.0 and gate.held() is None and gate.holds == 1
        while gate.held() is None and time.monotonic() < deadline + 10.0:
            pub.update(HOLD, 200, 10, 0.05, now=time.monotonic())
            time.sleep(0.01)
        assert gate.held() is not None
        gate._since -= HOLD_TTL + 1.0  # nobody refreshed the hold for longer than the TTL
        assert gate.held() is None
    finally:
        pub.close()
        gate.close()

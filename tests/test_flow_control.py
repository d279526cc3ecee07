"""The two-sided rate limiter (Reverb's SampleToInsertRatio) and the ``flow`` hold/go signal.

Unit part: the limiter's bounds, its no-deadlock guarantee over every reachable state of a small model, the
wait accounting, and the flow message codec. Zenoh part: a real FlowPublisher → FlowGate round trip on
loopback (hold blocks, go releases, a hold nobody refreshes lapses), then the real replay service
(``asrse3 replay``) with real outboxes: a slow learner holds the actors inside the band, a slow actor makes
the learner wait, and every acknowledged transition is logged exactly once while actors are held.
"""

import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import episode, free_port, start_cli

from actor.outbox import TransitionSender
from common.config import TransportConfig, load_config
from common.flow import GO, HOLD, HOLD_TTL, FlowGate, FlowPublisher, decode_flow, encode_flow
from common.keys import Keys
from common.transport import DataPublisher, QueueSubscriber, open_session
from common.wire import (
    BatchMessage,
    Retry,
    WireError,
    WireSpec,
    decode_stats,
    decode_transition,
    encode_control,
)
from learner.batches import request_batch
from replay.ratelimit import RateLimiter, SampleToInsertRatio
from replay.segment_log import SegmentLog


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


def test_steps_in_flight_are_counted_before_they_arrive():
    lim = RateLimiter(min_size=1, samples_per_insert=6.4, error=0.5, max_batch=32)
    lim.insert(100)
    lim.sampled(616, "selfplay")  # 6.16 per insert: above hold_at 6.15, so go ...
    assert lim.flow(size=200) == GO
    assert lim.flow(size=200, pending=2) == HOLD  # ... unless two actors' steps in flight would undercut it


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


# -- the replay service holding real senders back --------------------------------------------------------
class ReplayProcess:
    """``asrse3 replay`` as a subprocess listening on loopback, and a test session connected to it."""

    def __init__(self, tmp: Path) -> None:
        self.port = free_port()
        self.run = f"flow{self.port}"
        self.keys = Keys(self.run)
        self.storage = tmp / "replay"
        self.config = tmp / "run.yaml"
        cfg = {
            "run": {"name": self.run, "out_dir": str(tmp / "runs")},
            "transport": {"listen": [f"tcp/127.0.0.1:{self.port}"]},
            "learner": {"batch_size": BATCH},
            "replay": {"storage_dir": str(self.storage), "min_size": 1, "selfplay_capacity": 100_000},
        }
        self.config.write_text(yaml.safe_dump(cfg))
        self.cfg = load_config(self.config)
        self.log = tmp / "replay.log"
        self.proc = start_cli(
            "replay", "--config", str(self.config), stdout=self.log.open("a"), stderr=subprocess.STDOUT
        )
        self.session = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{self.port}"]))
        self.stats_sub = QueueSubscriber(self.session, self.keys.stats("replay", 0))
        deadline = time.monotonic() + 60
        alive = self.keys.alive("replay", 0)
        while not any(r.ok is not None for r in self.session.liveliness().get(alive, timeout=0.5)):
            assert self.proc.poll() is None and time.monotonic() < deadline, self.log.read_text()
            time.sleep(0.2)

    def stats(self) -> dict:
        """The replay's next stats message."""
        self.stats_sub.drain(1000)
        item = self.stats_sub.get(timeout=10.0)
        assert item is not None, "no stats from the replay"
        return decode_stats(item[1]).data

    def stop_and_count(self) -> list[tuple[str, int, int]]:
        """Stop the replay cleanly; the (actor, incarnation, seq) of every self-play record it logged."""
        DataPublisher(self.session, self.keys.control).put(encode_control("stop", "replay"))
        assert self.proc.wait(timeout=30) == 0, self.log.read_text()
        spec = WireSpec.from_config(self.cfg)
        return [
            (m.actor, m.incarnation, m.seq)
            for m in (
                decode_transition(item, spec)
                for kind, item in SegmentLog(self.storage / "selfplay").replay()
                if kind == "record"
            )
        ]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.session.close()


BATCH = 32


def actor_loop(replay: ReplayProcess, name: str, stop: threading.Event, delay: float, out: dict) -> None:
    """A self-play actor without an env: one transition per 'step', each step only while the flow says go."""
    steps = episode(np.random.default_rng(0), 5)
    sender = TransitionSender(replay.session, replay.keys, name, 0, outbox_size=64, resend_seconds=0.5)
    gate = FlowGate(replay.session, replay.keys, name)
    sent = 0
    while not stop.is_set():
        gate.wait(stop)
        if stop.is_set():
            break
        sender.send(steps[sent % 5], episode=sent // 5, t=sent % 5)
        sent += 1
        time.sleep(delay)
    out[name] = {
        "sent": sent,
        "flushed": sender.flush(30.0),
        "held_s": gate.held_s,
        "acked": sender.outbox.acked,
    }
    sender.close()
    gate.close()


def learner_loop(replay: ReplayProcess, stop: threading.Event, delay: float, out: dict) -> None:
    """A learner that samples self-play batches, ``delay`` seconds of 'training' per batch."""
    spec = WireSpec.from_config(replay.cfg)
    batches = retries = 0
    while not stop.is_set():
        reply = request_batch(replay.session, replay.keys, spec, BATCH, "selfplay", 5.0)
        if isinstance(reply, BatchMessage):
            batches += 1
            time.sleep(delay)
        else:
            retries += 1
            time.sleep(reply.after if isinstance(reply, Retry) else 0.05)
    out["learner"] = {"batches": batches, "retries": retries}


def run_sides(replay: ReplayProcess, actors: int, actor_delay: float, learner_delay: float, seconds: float):
    out: dict = {}
    stop_actors, stop_learner = threading.Event(), threading.Event()
    threads = [
        threading.Thread(target=actor_loop, args=(replay, f"a{i}", stop_actors, actor_delay, out))
        for i in range(actors)
    ]
    learner = threading.Thread(target=learner_loop, args=(replay, stop_learner, learner_delay, out))
    for t in [*threads, learner]:
        t.start()
    time.sleep(seconds)
    stop_actors.set()
    for t in threads:
        t.join(timeout=60)
    stop_learner.set()
    learner.join(timeout=60)
    time.sleep(1.5)  # one more stats period, after the last insert and sample
    return out, replay.stats()


@pytest.fixture
def replay_process(tmp_path):
    r = ReplayProcess(tmp_path)
    yield r
    r.close()


def test_slow_learner_holds_actors_inside_the_band_and_loses_nothing(replay_process):
    # actors as fast as a quick simulator (100 steps/s each), a learner at 10 batches/s: the learner is slow
    out, stats = run_sides(replay_process, actors=2, actor_delay=0.01, learner_delay=0.1, seconds=8.0)
    lower, upper = 6.4 - 0.5, 6.4 + 0.5
    assert lower <= stats["samples_per_insert"] <= upper, stats
    assert stats["actor_hold_s"] > 2.0 and all(out[a]["held_s"] > 2.0 for a in ("a0", "a1")), (stats, out)
    # nothing lost or duplicated while held: every acknowledged transition is logged exactly once
    ids = replay_process.stop_and_count()
    assert all(out[a]["flushed"] for a in ("a0", "a1"))
    assert (
        len(ids)
        == len(set(ids))
        == sum(out[a]["sent"] for a in ("a0", "a1"))
        == sum(out[a]["acked"] for a in ("a0", "a1"))
    )
    assert stats["inserted"]["selfplay"] == len(ids)


def test_slow_actor_makes_the_learner_wait(replay_process):
    out, stats = run_sides(replay_process, actors=1, actor_delay=0.05, learner_delay=0.0, seconds=6.0)
    assert stats["learner_wait_s"] > 2.0 and out["learner"]["retries"] > 10, (stats, out)
    # the actor is (almost) never held: only for the moment between an insert and the learner's next batch,
    # a few ms each (how many depends on this machine's speed), so bound it against the run and the learner's wait
    held = max(out["a0"]["held_s"], stats["actor_hold_s"])
    assert held < 0.2 * 6.0 and held < 0.25 * stats["learner_wait_s"], (stats, out)
    assert stats["samples_per_insert"] <= 6.4 + 0.5
    ids = replay_process.stop_and_count()
    assert len(ids) == len(set(ids)) == out["a0"]["sent"]

"""The actor process over real Zenoh on loopback: a real ``asrse3 actor`` subprocess and pybullet env.

- random policy into the real replay service: increasing seqs, episode stats, liveliness, ``control``
  pause / resume / stop, every transition in the table exactly once;
- learned policy: refuses foreign weights, waits for ``weights/latest``, takes a broadcast, tags transitions
  with the policy version, resends after a dropped ack, logs Rerun frames, flushes and exits on SIGTERM;
- expert policy with an episode budget: reversed deconstructions arrive as expert transitions, exit 0;
- no replay and a full outbox: SIGTERM still ends the actor, which reports what was never acknowledged.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
import yaml
from conftest import free_port

from common.config import TransportConfig, load_config
from common.keys import Keys
from common.rundir import RunDir
from common.statkeys import ActorStat
from common.transport import DataPublisher, QueueQueryable, QueueSubscriber, open_session
from common.wire import (
    WireSpec,
    decode_stats,
    decode_transition,
    encode_ack,
    encode_control,
    encode_weights,
)
from learner.agent import Agent

TINY = {"model": {"width": 0.125}, "learner": {"device": "cpu"}, "env": {"task": "2s"}}


def wait_for(cond, timeout: float, what: str, proc: subprocess.Popen | None = None, log: Path | None = None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            break
        time.sleep(0.05)
    detail = log.read_text() if log is not None and log.exists() else ""
    raise AssertionError(f"timed out waiting for {what}\n{detail}")


class Harness:
    """A test-side Zenoh session the actor connects to, a run config, and the actor subprocess."""

    def __init__(self, tmp: Path, extra: dict) -> None:
        self.port = free_port()
        self.run = f"a{self.port}"
        self.keys = Keys(self.run)
        self.tmp = tmp
        data = {
            **TINY,
            "run": {"name": self.run, "seed": 1, "out_dir": str(tmp / "runs")},
            "transport": {"connect": [f"tcp/127.0.0.1:{self.port}"], "shared_memory": False},
            # actor mechanics only: no replay-side flow control here (tests/test_flow_control.py covers it)
            "replay": {"storage_dir": str(tmp / "replay"), "min_size": 1, "limit_actors": False},
        }
        for section, values in extra.items():
            data[section] = {**data.get(section, {}), **values}
        self.config_path = tmp / "run.yaml"
        self.config_path.write_text(yaml.safe_dump(data))
        self.cfg = load_config(self.config_path)
        self.session = open_session(
            TransportConfig(listen=[f"tcp/127.0.0.1:{self.port}"], shared_memory=False)
        )
        self.stats = QueueSubscriber(self.session, self.keys.stats("actor", "0"))
        self.replay_stats = QueueSubscriber(self.session, self.keys.stats("replay", 0))
        self.log = tmp / "actor.log"
        self.proc: subprocess.Popen | None = None
        self.replay: subprocess.Popen | None = None

    def start_replay(self) -> None:
        """The real replay service (``asrse3 replay``), up once its liveliness token is visible."""
        cmd = [sys.executable, "-m", "common.cli", "replay", "--config", str(self.config_path)]
        log = self.tmp / "replay.log"
        self.replay = subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT)

        def up() -> bool:
            replies = self.session.liveliness().get(self.keys.alive("replay", 0), timeout=0.5)
            return any(r.ok is not None for r in replies)

        wait_for(up, 60, "the replay service", self.replay, log)

    def replay_sizes(self, want: int) -> dict:
        """The replay's table sizes once its stats report ``want`` inserted transitions in all."""
        last: dict = {}

        def reached() -> bool:
            while (item := self.replay_stats.get(timeout=0.05)) is not None:
                last.update(decode_stats(item[1]).data)
            return bool(last) and sum(last["inserted"].values()) >= want

        wait_for(reached, 20, f"{want} transitions in the replay", self.replay, self.tmp / "replay.log")
        return last

    def stop_replay(self) -> None:
        DataPublisher(self.session, self.keys.control).put(encode_control("stop", "replay"))
        assert self.replay.wait(timeout=30) == 0, (self.tmp / "replay.log").read_text()

    def start_actor(self, policy: str) -> None:
        cmd = [sys.executable, "-m", "common.cli", "actor", "--config", str(self.config_path), "--id", "0"]
        cmd += ["--incarnation", "2", "--run-dir", str(self.tmp), "--policy", policy]
        self.proc = subprocess.Popen(cmd, stdout=self.log.open("w"), stderr=subprocess.STDOUT)

    def alive(self) -> bool:
        replies = self.session.liveliness().get(self.keys.alive("actor", "0"), timeout=0.5)
        return any(r.ok is not None for r in replies)

    def episodes(self, n: int, timeout: float) -> list[dict]:
        """The next ``n`` episode results on ``stats/actor/0`` (other stats, e.g. while waiting, skipped)."""
        out: list[dict] = []

        def more() -> bool:
            while (item := self.stats.get(timeout=0.05)) is not None:
                data = decode_stats(item[1]).data
                if ActorStat.SUCCESS in data:
                    out.append(data)
            return len(out) >= n

        wait_for(more, timeout, f"{n} episode stats", self.proc, self.log)
        return out

    def wait_exit(self, timeout: float = 30.0) -> dict:
        code = self.proc.wait(timeout=timeout)
        assert code == 0, self.log.read_text()
        return json.loads(RunDir(self.tmp).actor_summary("0", 2).read_text())

    def close(self) -> None:
        for proc in (self.proc, self.replay):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        self.stats.close()
        self.replay_stats.close()
        self.session.close()


@pytest.fixture
def harness_factory(tmp_path):
    made: list[Harness] = []

    def make(extra: dict | None = None) -> Harness:
        made.append(Harness(tmp_path, extra or {}))
        return made[-1]

    yield make
    for h in made:
        h.close()


def test_random_actor_into_real_replay_pauses_and_stops_on_control(harness_factory):
    h = harness_factory({"actor": {"episodes": 0}})
    seen: list[tuple[int, int, int, int]] = []
    spec = WireSpec.from_config(h.cfg)

    def tap(sample) -> None:
        m = decode_transition(sample.payload.to_bytes(), spec)
        seen.append((m.seq, m.episode, m.t, m.incarnation))

    sub = h.session.declare_subscriber(h.keys.transitions("0"), tap)
    try:
        h.start_replay()
        h.start_actor("random")
        stats = h.episodes(2, timeout=60)
        assert h.alive()
        for k, ep in enumerate(stats[:2]):
            assert ep["episode"] == k and ep["task"] == "2s" and ep["policy"] == "random"
            assert 1 <= ep["length"] <= 10 and ep["reward"] == float(ep["success"])
            assert ep["success"] == (ep["invalid_reason"] is None)
        control = DataPublisher(h.session, h.keys.control)
        control.put(encode_control("pause", "actor/0"))
        time.sleep(0.5)  # the step in progress finishes
        paused_at = len(seen)
        time.sleep(1.0)
        assert len(seen) == paused_at and h.proc.poll() is None
        control.put(encode_control("resume", "*"))
        wait_for(lambda: len(seen) > paused_at, 20, "steps after resume", h.proc, h.log)
        control.put(encode_control("stop", "actor"))
        summary = h.wait_exit()
        wait_for(lambda: not h.alive(), 10, "the liveliness token to vanish")
        replay = h.replay_sizes(summary["steps"])
        h.stop_replay()
    finally:
        sub.undeclare()
    assert summary["flushed"] and summary["unacked"] == 0 and summary["episodes"] >= 2
    assert summary["outcome"] == "stopped"
    # exactly once in the table, in order on the wire, tagged with the incarnation
    assert replay["sizes"]["selfplay"] == replay["inserted"]["selfplay"] == summary["steps"]
    order = list(dict.fromkeys(seen))  # first arrivals (a resend may repeat one)
    assert [s[0] for s in order] == list(range(summary["steps"]))
    assert all(inc == 2 for *_, inc in order)
    assert [(e, t) for _, e, t, _ in order if e == 0] == [(0, t) for t in range(stats[0]["length"])]


def _serve_latest(h: Harness, answers: list[bytes]) -> tuple[QueueQueryable, threading.Thread]:
    """Answer ``weights/latest`` queries with ``answers``, one each, in order (on a thread)."""
    latest = QueueQueryable(h.session, h.keys.weights_latest)

    def serve() -> None:
        while answers:
            q = latest.get(timeout=0.1)
            if q is not None:
                QueueQueryable.reply(q, answers.pop(0))

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    return latest, server


def _replay_dropping_the_first_ack(h: Harness) -> tuple[object, list[tuple[int, int]]]:
    """A test replay that acks every transition but the first arrival of seq 0 (so the actor must resend
    it); returns its subscriber and the (seq, policy_version) of every arrival."""
    received: list[tuple[int, int]] = []
    dropped = threading.Event()

    def on_transition(sample) -> None:
        msg = decode_transition(sample.payload.to_bytes(), WireSpec.from_config(h.cfg))
        received.append((msg.seq, msg.policy_version))
        if msg.seq == 0 and not dropped.is_set():
            dropped.set()
            return
        h.session.put(h.keys.acks("0"), encode_ack("0", msg.incarnation, [msg.seq]))

    return h.session.declare_subscriber(h.keys.transitions("0"), on_transition), received


def test_learned_actor_weights_resend_viz_and_sigterm(harness_factory, tmp_path):
    rrd = tmp_path / "viz.rrd"
    h = harness_factory(
        {"actor": {"resend_seconds": 0.3}, "viz": {"enabled": True, "save": str(rrd), "every": 1}}
    )
    torch.manual_seed(0)
    agent = Agent(h.cfg)
    foreign = Agent(load_config(None, ["model.width=0.25", "learner.device=cpu"]))
    answers = [
        encode_weights(1, 10, foreign.arch, foreign.weights()),
        encode_weights(1, 10, agent.arch, agent.weights()),
    ]
    latest, server = _serve_latest(h, answers)
    sub, received = _replay_dropping_the_first_ack(h)
    try:
        h.start_actor("learned")
        first = h.episodes(1, timeout=90)[0]
        assert first["policy_version"] == 1 and first["policy"] == "learned"
        server.join(timeout=5)
        assert not answers, "the actor never asked weights/latest a second time"
        weights_pub = DataPublisher(h.session, h.keys.weights)
        assert weights_pub.wait_matched(10)
        weights_pub.put(encode_weights(2, 20, agent.arch, agent.weights()))
        wait_for(
            lambda: any(v == 2 for _, v in received), 60, "a transition made with weights v2", h.proc, h.log
        )
        wait_for(lambda: [s for s, _ in received].count(0) >= 2, 10, "the resend of seq 0", h.proc, h.log)
        h.proc.send_signal(signal.SIGTERM)
        summary = h.wait_exit()
    finally:
        sub.undeclare()
        latest.close()
    assert summary["bad_weights"] == 1 and summary["policy_version"] == 2 and summary["outcome"] == "stopped"
    assert summary["flushed"] and summary["unacked"] == 0 and summary["resent"] >= 1
    # a resend carries the version that chose the action; it may arrive after newer transitions (at-least-once:
    # seq 0 is resent resend_seconds after its send, when a fast first episode may already have taken v2)
    version_of: dict[int, int] = {}
    assert all(version_of.setdefault(s, v) == v for s, v in received), received
    assert list(version_of) == list(range(summary["steps"]))  # first arrivals in seq order, none missing
    versions = list(version_of.values())
    assert versions == sorted(versions) and set(versions) == {1, 2}  # never back to older weights
    assert "refused a weights message" in h.log.read_text()
    frames = rrd.with_name("viz.actor-0.rrd")
    assert frames.stat().st_size > 10_000


def test_expert_actor_sends_reversed_episodes_and_exits_after_budget(harness_factory):
    h = harness_factory({"actor": {"episodes": 2}})
    h.start_replay()
    h.start_actor("expert")
    stats = h.episodes(2, timeout=90)
    summary = h.wait_exit(timeout=30)
    expert = sum(e["length"] for e in stats if e["success"])
    replay = h.replay_sizes(expert)
    h.stop_replay()
    assert summary["episodes"] == 2 and summary["flushed"] and summary["outcome"] == "finished"
    assert summary["successes"] >= 1 and all(e["policy"] == "expert" for e in stats)
    assert replay["sizes"] == {"expert": expert, "selfplay": 0}


def test_sigterm_with_full_outbox_and_no_replay_exits_unflushed(harness_factory):
    h = harness_factory({"actor": {"outbox_size": 2, "resend_seconds": 5.0}})
    received: list[int] = []
    sub = h.session.declare_subscriber(
        h.keys.transitions("0"),
        lambda s: received.append(decode_transition(s.payload.to_bytes(), WireSpec.from_config(h.cfg)).seq),
    )
    try:
        h.start_actor("random")
        wait_for(lambda: len(received) >= 2, 60, "two transitions", h.proc, h.log)
        time.sleep(1.5)  # longer than the actor's send poll, so it reports the full outbox
        assert sorted(set(received)) == [0, 1]  # the outbox is full: nothing more goes out without acks
        h.proc.send_signal(signal.SIGTERM)
        summary = h.wait_exit(timeout=30)
    finally:
        sub.undeclare()
    assert not summary["flushed"] and summary["unacked"] == 2 and summary["steps"] == 2
    assert summary["outcome"] == "stopped"
    assert "outbox full" in h.log.read_text()


def test_actor_replay_learner_loop_then_eval_of_the_learners_checkpoint(harness_factory):
    """The actor's part of the end-to-end run: real replay and learner processes, weights that improve while
    the actor acts, and a greedy evaluation of the checkpoint the learner leaves."""
    from actor.evaluate import evaluate

    h = harness_factory(
        {
            "actor": {"episodes": 0},
            "learner": {"pretrain_steps": 0, "weights_every": 2, "batch_size": 8, "threads": 1},
            "replay": {"min_size": 8},
        }
    )
    learner_dir = h.tmp / "learner"
    cmd = [sys.executable, "-m", "common.cli", "learner", "--config", str(h.config_path)]
    learner_log = h.tmp / "learner.log"
    learner = subprocess.Popen(
        [*cmd, "--run-dir", str(learner_dir)], stdout=learner_log.open("w"), stderr=subprocess.STDOUT
    )
    try:
        h.start_replay()
        h.start_actor("learned")
        versions: list[int] = []

        def improved() -> bool:
            versions.extend(e["policy_version"] for e in h.episodes(1, timeout=60))
            return versions[-1] >= 3

        wait_for(improved, 120, "episodes with weights version >= 3", learner, learner_log)
        DataPublisher(h.session, h.keys.control).put(encode_control("stop", "*"))
        summary = h.wait_exit()
        assert learner.wait(timeout=60) == 0, learner_log.read_text()
        assert h.replay.wait(timeout=30) == 0
    finally:
        if learner.poll() is None:
            learner.kill()
            learner.wait()
    assert versions == sorted(versions) and versions[0] >= 1
    assert summary["flushed"] and summary["policy_version"] >= 3
    result = evaluate(None, RunDir(learner_dir).checkpoint, episodes=2, seed=1)
    assert result["step"] >= 4 and result["episodes"] == 2
    assert 0.0 <= result["ci95"][0] <= result["success_rate"] <= result["ci95"][1] <= 1.0

"""The vanilla-DQN ε schedule follows the run's self-play episodes (actor/schedule.py), across restarts.

Real replay and actor services in this process over Zenoh on loopback, a real 2s env: a first actor
incarnation plays 2 episodes of a 4-episode schedule (ε 0.5 → 0), the replay records them durably and stops;
a restarted replay restores the records, and a restarted actor starts at ε = 0.5·(1 − 2/4) = 0.25 — not at
0.5, where a per-actor counter would put it.
"""

from __future__ import annotations

import threading

import pytest
import torch
from conftest import free_port

from actor.service import ActorService
from common.config import TransportConfig, load_config
from common.keys import Keys
from common.rundir import RunDir
from common.statkeys import ActorStat
from common.transport import QueueQueryable, QueueSubscriber, open_session
from common.wire import decode_stats, encode_weights
from learner.agent import Agent
from replay.service import ReplayService

pytestmark = pytest.mark.usefixtures("keep_torch_threads")


def _serve_weights(session, keys: Keys, message: bytes, stop: threading.Event) -> threading.Thread:
    """Answer every ``weights/latest`` query with ``message`` (self-play weights), like the learner."""
    latest = QueueQueryable(session, keys.weights_latest)

    def serve() -> None:
        while not stop.is_set():
            q = latest.get(timeout=0.05)
            if q is not None:
                QueueQueryable.reply(q, message)
        latest.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return thread


def _play(cfg, run_dir: RunDir, incarnation: int, session, stats: QueueSubscriber) -> list[float]:
    """A replay and one actor incarnation (actor.episodes of them) in threads; the ε of each episode."""
    replay = ReplayService(cfg, session=session, run_dir=run_dir)
    runner = threading.Thread(target=replay.run, daemon=True)
    runner.start()
    try:
        ActorService(cfg, 0, incarnation, "learned", run_dir=run_dir, session=session).run()
    finally:
        replay.stop.request()
        runner.join(timeout=30)
    eps = []
    while (item := stats.get(timeout=0.2)) is not None:
        data = decode_stats(item[1]).data
        if ActorStat.SUCCESS in data and data[ActorStat.INCARNATION] == incarnation:
            eps.append(float(data["epsilon"]))
    return eps


def test_epsilon_continues_from_the_runs_episode_count_after_a_restart(tmp_path):
    port = free_port()
    cfg = load_config(
        None,
        [
            "model.width=0.125",
            "learner.device=cpu",
            f"run.name=eps{port}",
            f"run.out_dir={tmp_path}",
            "actor.epsilon_start=0.5",
            "actor.epsilon_end=0.0",
            "actor.epsilon_episodes=4",
            "actor.episodes=2",
            "actor.count=1",
            "replay.limit_actors=false",
            "transport.shared_memory=false",
        ],
    )
    run_dir = RunDir.for_config(cfg).create()
    session = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    keys, done = Keys(cfg.run.name), threading.Event()
    stats = QueueSubscriber(session, keys.stats("actor", "0"))
    torch.manual_seed(0)
    agent = Agent(cfg)
    server = _serve_weights(session, keys, encode_weights(1, 0, agent.arch, agent.weights()), done)
    try:
        first = _play(cfg, run_dir, 0, session, stats)
        second = _play(cfg, run_dir, 1, session, stats)
    finally:
        done.set()
        server.join(timeout=5)
        stats.close()
        session.close()
    assert first[0] == pytest.approx(0.5)
    assert len(first) == len(second) == 2
    assert second[0] == pytest.approx(0.25)  # 2 recorded run episodes of 4: the schedule went on
    assert second[1] <= 0.125 + 1e-9

"""The actor process (docs/design.md §7): one env, a CPU policy, transitions out through the outbox, stats out.

    service = ActorService(cfg, actor_id=3, incarnation=0, policy="learned")
    summary = service.run()        # until actor.episodes, SIGTERM/SIGINT, or a ``control`` stop

- ``learned`` waits for weights (asks ``weights/latest`` until the learner answers) before the first step,
  then takes the newest broadcast on ``weights`` between env steps: the subscription is a RingChannel(1),
  so the zenoh callback never blocks and stale versions are simply overwritten. ε follows
  ``actor.policy.epsilon_at``. ``random`` acts with the ε-random branch only (no networks, no weights);
  ``expert`` runs deconstruction episodes and sends their reversal (``expert`` = true).
- Every transition goes through ``common.outbox.TransitionSender`` (sequence numbers, resend until the
  replay acks on ``acks/<actor>``) tagged with policy version, actor id, incarnation, episode and step t.
  ``step_left`` of a self-play transition is the episode budget left after it (cap − steps taken).
- After each episode a stats message on ``stats/actor/<id>``: success, length, task, reward,
  invalid_reason (``"step cap"`` when the budget ran out), policy_version, epsilon and throughput; for
  ``expert`` episodes success means a valid demonstration was sent, and length is its transition count.
- Presence: the liveliness token ``alive/actor/<id>``. Rerun frames via ``common.viz`` every ``viz.every``
  steps for the first ``viz.actors`` actors.
- On stop the outbox is flushed (waits up to ``flush_seconds`` for acks) before the session closes.

Env and ε seeds derive from (run.seed, actor id, incarnation): a restarted actor explores new episodes.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from actor.policy import POLICIES, ActorPolicy, ArchitectureMismatch, epsilon_at
from common.actions import grid_from_config
from common.config import Config
from common.keys import Keys
from common.outbox import TransitionSender
from common.transition import Observation, Transition
from common.transport import (
    DataPublisher,
    LatestSubscriber,
    QueueSubscriber,
    declare_alive,
    open_session,
    query_once,
)
from common.viz import Viz
from common.wire import WireError, decode_control, encode_stats
from learner.agent import random_actions

log = logging.getLogger("asrse3.actor")

FLUSH_SECONDS = 10.0
WEIGHTS_QUERY_TIMEOUT = 2.0
WAIT_LOG_SECONDS = 10.0
STEP_CAP = "step cap"
SEND_POLL_SECONDS = 1.0


def actor_seeds(run_seed: int, actor_id: int, incarnation: int) -> tuple[int, np.random.Generator]:
    """The env seed and the ε / random-policy generator of one actor incarnation."""
    ss = np.random.SeedSequence([run_seed, actor_id, incarnation])
    env_seq, act_seq = ss.spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(act_seq)


class ActorService:
    """One actor process; ``run`` blocks until it stops and returns a summary dict."""

    def __init__(
        self,
        cfg: Config,
        actor_id: int,
        incarnation: int = 0,
        policy: str = "learned",
        *,
        run_dir: str | Path | None = None,
        flush_seconds: float = FLUSH_SECONDS,
    ) -> None:
        if policy not in POLICIES:
            raise ValueError(f"actor policy must be one of {', '.join(POLICIES)}, got {policy!r}")
        if actor_id < 0 or incarnation < 0:
            raise ValueError(f"actor id ({actor_id}) and incarnation ({incarnation}) must be >= 0")
        self.cfg, self.id, self.incarnation, self.mode = cfg, int(actor_id), int(incarnation), policy
        self.name = str(self.id)
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.flush_seconds = flush_seconds
        self.keys = Keys(cfg.run.name)
        self.stop = threading.Event()
        self.paused = False
        self.counters = {"episodes": 0, "successes": 0, "steps": 0, "bad_weights": 0, "bad_control": 0}
        self.grid = grid_from_config(cfg.env)
        self.policy = ActorPolicy(cfg) if policy == "learned" else None

    # -- control ------------------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT stop the loop after the current env step (main thread only)."""
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self.stop.set())

    def _handle_control(self, control: QueueSubscriber) -> None:
        for _, data in control.drain(16):
            try:
                msg = decode_control(data)
            except WireError as exc:
                self.counters["bad_control"] += 1
                log.warning("actor %s: dropped a bad control message: %s", self.name, exc)
                continue
            if msg.target not in ("*", "actor", f"actor/{self.name}"):
                continue
            log.info("actor %s: control %s", self.name, msg.command)
            if msg.command == "stop":
                self.stop.set()
            else:
                self.paused = msg.command == "pause"

    def _wait_while_paused(self, control: QueueSubscriber) -> None:
        while self.paused and not self.stop.is_set():
            self.stop.wait(0.1)
            self._handle_control(control)

    # -- weights ------------------------------------------------------------------------------------
    def _apply(self, data: bytes) -> bool:
        try:
            applied = self.policy.apply(data)
        except (WireError, ArchitectureMismatch) as exc:
            self.counters["bad_weights"] += 1
            log.error("actor %s: refused a weights message: %s", self.name, exc)
            return False
        if applied:
            log.debug(
                "actor %s: weights version %d (learner step %d)",
                self.name,
                self.policy.version,
                self.policy.step,
            )
        return applied

    def _wait_for_weights(self, session: Any, weights: LatestSubscriber, control: QueueSubscriber) -> None:
        start = last_log = time.monotonic()
        while not self.policy.has_weights and not self.stop.is_set():
            self._handle_control(control)
            data = weights.take() or query_once(
                session, self.keys.weights_latest, None, WEIGHTS_QUERY_TIMEOUT
            )
            if data is not None:
                self._apply(data)
                if self.policy.has_weights:
                    break
            self.stop.wait(0.2)
            if time.monotonic() - last_log >= WAIT_LOG_SECONDS:
                last_log = time.monotonic()
                log.info("actor %s: waiting for weights for %.0f s", self.name, last_log - start)

    # -- acting -------------------------------------------------------------------------------------
    def _choose(
        self, obs: Observation, episode: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, Any, float]:
        if self.policy is None:
            hm = np.asarray(obs.heightmap, np.float32)[None]
            return random_actions(hm, self.grid, rng, self.cfg.agent.explore_min_height)[0], None, 1.0
        eps = epsilon_at(self.cfg, episode)
        result = self.policy.act(obs, eps, rng)
        return result.actions[0], result, eps

    def _send(self, sender: TransitionSender, tr: Transition, episode: int, t: int, version: int) -> bool:
        """Hand a transition to the outbox, waiting while it is full (the replay is behind or gone) but
        not past a stop; False when the stop came first and the transition was not sent."""
        while True:
            try:
                sender.send(tr, episode=episode, t=t, policy_version=version, timeout=SEND_POLL_SECONDS)
                return True
            except TimeoutError:
                if self.stop.is_set():
                    return False
                log.warning(
                    "actor %s: outbox full (%d unacknowledged), waiting for the replay",
                    self.name,
                    sender.unacked,
                )

    def _log_frame(self, viz: Viz, obs: Observation, action: np.ndarray, result: Any) -> None:
        step = self.counters["steps"]
        if result is None or not viz.wants_frame(step):
            return
        levels = {f"q{i + 2}": q[0] for i, q in enumerate(result.q_values[1:])}
        q1 = result.q_values[0][0]
        viz.log_actor_step(step, obs.heightmap, obs.in_hand, q1, (int(action[0]), int(action[1])), levels)

    def _selfplay_episode(
        self,
        env: Any,
        episode: int,
        rng: np.random.Generator,
        sender: TransitionSender,
        viz: Viz,
        weights: LatestSubscriber | None,
        control: QueueSubscriber,
    ) -> dict[str, Any] | None:
        """One construction episode; None when a stop interrupted it before its end."""
        obs = env.reset()
        done, t, reward, info, eps = False, 0, 0.0, {}, 0.0
        version = 0
        while not done:
            self._handle_control(control)
            self._wait_while_paused(control)
            if self.stop.is_set():
                return None
            if weights is not None and (data := weights.take()) is not None:
                self._apply(data)
            version = self.policy.version if self.policy is not None else 0
            action, result, eps = self._choose(obs, episode, rng)
            next_obs, reward, done, info = env.step(action)
            tr = Transition(obs, action, reward, done, next_obs, env.max_steps - env.steps, False)
            if not self._send(sender, tr, episode, t, version):
                return None
            self._log_frame(viz, obs, action, result)
            self.counters["steps"] += 1
            obs, t = next_obs, t + 1
        invalid = info.get("invalid_reason") or (None if info.get("success") else STEP_CAP)
        return {
            "success": bool(info.get("success")),
            "length": t,
            "reward": float(reward),
            "invalid_reason": invalid,
            "policy_version": version,
            "epsilon": eps,
        }

    def _expert_episode(self, env: Any, episode: int, sender: TransitionSender) -> dict[str, Any] | None:
        """One deconstruction episode; its reversal is sent when it is valid (§6 of docs/environment.md).
        None when a stop interrupted the sending."""
        from actor.env.expert import deconstruct, reverse

        decon = deconstruct(env, self.cfg.expert)
        self.counters["steps"] += len(decon.steps)
        if decon.invalid is not None:
            return {
                "success": False,
                "length": len(decon.steps),
                "reward": 0.0,
                "invalid_reason": decon.invalid,
                "policy_version": 0,
                "epsilon": 0.0,
            }
        transitions = reverse(decon)
        for t, tr in enumerate(transitions):
            if not self._send(sender, tr, episode, t, 0):
                return None
        return {
            "success": True,
            "length": len(transitions),
            "reward": 1.0,
            "invalid_reason": None,
            "policy_version": 0,
            "epsilon": 0.0,
        }

    # -- main loop ----------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Act until the episode budget is spent or a stop arrives; returns the summary (also logged)."""
        from actor.env.env import make

        cfg = self.cfg
        env_seed, rng = actor_seeds(cfg.run.seed, self.id, self.incarnation)
        env = make(cfg.env.task, cfg.env.action_space, seed=env_seed, config=cfg.env)
        session = open_session(cfg.transport)
        token = declare_alive(session, self.keys, "actor", self.name)
        control = QueueSubscriber(session, self.keys.control)
        stats = DataPublisher(session, self.keys.stats("actor", self.name), block=False)
        weights = LatestSubscriber(session, self.keys.weights) if self.policy is not None else None
        viz = Viz(cfg.viz, cfg.run.name, "actor", self.id)
        sender = TransitionSender(
            session,
            self.keys,
            self.name,
            self.incarnation,
            outbox_size=cfg.actor.outbox_size,
            resend_seconds=cfg.actor.resend_seconds,
            compress=cfg.transport.zstd,
        )
        start = time.monotonic()
        flushed = True
        try:
            if self.policy is not None:
                self._wait_for_weights(session, weights, control)
            acting_start = time.monotonic()
            episode = 0
            while not self.stop.is_set() and (cfg.actor.episodes <= 0 or episode < cfg.actor.episodes):
                t0, steps0 = time.monotonic(), self.counters["steps"]
                if self.mode == "expert":
                    result = self._expert_episode(env, episode, sender)
                else:
                    result = self._selfplay_episode(env, episode, rng, sender, viz, weights, control)
                if result is None:
                    break
                self.counters["episodes"] += 1
                self.counters["successes"] += int(result["success"])
                seconds = time.monotonic() - t0
                result |= {
                    "episode": episode,
                    "task": cfg.env.task,
                    "incarnation": self.incarnation,
                    "policy": self.mode,
                    "steps_per_s": (self.counters["steps"] - steps0) / max(seconds, 1e-9),
                    "unacked": sender.unacked,
                }
                stats.put(encode_stats("actor", self.name, result))
                episode += 1
            acting_s = time.monotonic() - acting_start
        finally:
            if sender.unacked:
                flushed = sender.flush(self.flush_seconds)
            unacked = sender.unacked
            sender.close()
            viz.close()
            stats.close()
            control.close()
            if weights is not None:
                weights.close()
            token.undeclare()
            session.close()
            env.close()
        summary = {
            "actor": self.name,
            "incarnation": self.incarnation,
            "policy": self.mode,
            "task": cfg.env.task,
            **self.counters,
            "policy_version": self.policy.version if self.policy is not None else 0,
            "steps_per_s": self.counters["steps"] / max(acting_s, 1e-9),
            "seconds": time.monotonic() - start,
            "flushed": flushed,
            "unacked": unacked,
            "resent": sender.outbox.resent,
        }
        if not flushed:
            log.warning("actor %s: %d transitions were never acknowledged", self.name, unacked)
        if self.run_dir is not None:
            out = self.run_dir / "actors" / f"actor-{self.name}.{self.incarnation}.json"
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(summary, indent=1))
        return summary

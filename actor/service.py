"""The actor process (docs/design.md §7): one env, a policy, transitions out through the outbox, stats out.

    with ActorService(cfg, actor_id=3, incarnation=0, policy="learned") as service:
        summary = service.run()    # until actor.episodes, SIGTERM/SIGINT, or a ``control`` stop

In the actor, *policy* means how actions are chosen, one of ``POLICIES``:

- ``learned``: the greedy chain (ε-greedy) of ``actor.policy.LearnedPolicy`` on the newest weights. The
  ``WeightsClient`` waits for ``selfplay``-phase weights (asks ``weights/latest`` until the learner answers;
  while the learner is still pretraining it logs that and publishes ``waiting: pretrain`` stats) before the
  first step, then takes the newest broadcast on ``weights`` between env steps: the subscription is a
  RingChannel(1), so the zenoh callback never blocks and stale versions are simply overwritten. ε follows
  ``actor.policy.epsilon_at`` at the run's self-play episode count (``actor.schedule.RunEpisodes``: the
  replay's, so a restarted actor continues the schedule; read before the first episode when ε varies).
  With ``actor.inference: remote`` the actor holds no networks and no weights: ``actor.remote.RemotePolicy``
  asks an inference server for each greedy action (ε stays here); when no server answers after the
  retries the episode is dropped (counted in ``dropped``), never finished with a guessed action.
- ``random``: the ε-random branch only (no networks, no weights).
- ``expert``: deconstruction episodes, whose reversal is sent (``expert`` = true).

Every transition goes through ``actor.outbox.TransitionSender`` (sequence numbers, resend until the replay
acks on ``acks/<actor>``) tagged with policy version, actor id, incarnation, episode and step t; the last one
of a self-play episode carries its ``EpisodeOutcome``, from which the replay writes the durable episode
record. With ``replay.limit_actors`` a self-play actor takes no env step while the replay's ``flow`` says
hold (``common.flow.FlowGate``; its outbox keeps resending meanwhile, so nothing is lost).
``step_left`` of a self-play transition is the episode budget left after it (cap − steps taken). After each
episode an ``EpisodeResult`` goes out on ``stats/actor/<id>`` (``common.statkeys.ActorStat``): success,
length, task, reward, invalid_reason (``"step cap"`` when the budget ran out), policy_version, epsilon and
throughput; for ``expert`` episodes success means a valid demonstration was sent, and length is its
transition count. Presence: the liveliness token ``alive/actor/<id>``. Rerun frames via ``common.viz``: every step of
every ``viz.every``-th episode of the first ``viz.actors`` actors. On stop the outbox is flushed (waits up to
``flush_seconds`` for acks) before the session closes; the summary (with the run ``outcome``) is left in the
run folder (``RunDir.actor_summary``).

Env and ε seeds derive from (run.seed, actor id, incarnation): a restarted actor explores new episodes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from actor.outbox import TransitionSender
from actor.policy import POLICIES, LearnedPolicy, epsilon_at
from actor.remote import InferenceUnavailable, RemotePolicy
from actor.schedule import RunEpisodes
from actor.weights import WeightsClient
from common.actions import grid_from_config
from common.config import Config, ConfigError
from common.errors import UsageError
from common.flow import FlowGate
from common.rundir import RunDir
from common.runtime import RoleRuntime, Service, Stop
from common.statkeys import ActorStat
from common.transition import Observation, Transition
from common.viz import Viz
from common.wire import EpisodeOutcome
from learner.agent import ActResult, random_actions

if TYPE_CHECKING:
    from actor.env.env import BlockEnv

log = logging.getLogger(__name__)

FLUSH_SECONDS = 10.0
WAIT_LOG_SECONDS = 10.0
STEP_CAP = "step cap"
SEND_POLL_SECONDS = 1.0


def actor_seeds(run_seed: int, actor_id: int, incarnation: int) -> tuple[int, np.random.Generator]:
    """The env seed and the ε / random-policy generator of one actor incarnation."""
    ss = np.random.SeedSequence([run_seed, actor_id, incarnation])
    env_seq, act_seq = ss.spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(act_seq)


def make_env(cfg: Config, seed: int) -> BlockEnv:
    """The actor's env; an unknown task is a ``ConfigError`` naming ``env.task``."""
    from actor.env.env import make

    try:
        return make(cfg.env.task, cfg.env.action_space, seed=seed, config=cfg.env)
    except ValueError as exc:
        raise ConfigError(f"config key 'env.task': {exc}") from exc


@dataclass
class EpisodeResult:
    """What one finished episode reports (the ``stats/actor/<id>`` message, with the actor's tags)."""

    success: bool
    length: int
    reward: float
    invalid_reason: str | None
    policy_version: int = 0
    epsilon: float = 0.0

    def stats(self, **tags: Any) -> dict[str, Any]:
        return dataclasses.asdict(self) | tags


DROPPED = EpisodeResult(False, 0, 0.0, "dropped: no inference reply")  # sentinel: an episode given up


class ActorService(Service):
    """One actor process: its env, policy, outbox and runtime, opened in the constructor (a failure there
    closes what was opened) and closed when ``run`` returns."""

    def __init__(
        self,
        cfg: Config,
        actor_id: int,
        incarnation: int = 0,
        policy: str = "learned",
        *,
        run_dir: RunDir | str | Path | None = None,
        flush_seconds: float = FLUSH_SECONDS,
        stop: Stop | None = None,
        session: zenoh.Session | None = None,
    ) -> None:
        if policy not in POLICIES:
            raise UsageError(f"actor policy must be one of {', '.join(POLICIES)}, got {policy!r}")
        if actor_id < 0 or incarnation < 0:
            raise UsageError(f"actor id ({actor_id}) and incarnation ({incarnation}) must be >= 0")
        self.cfg, self.id, self.incarnation, self.policy = cfg, int(actor_id), int(incarnation), policy
        self.name = str(self.id)
        self.run_dir = RunDir(run_dir) if isinstance(run_dir, str | Path) else run_dir
        self.flush_seconds = flush_seconds
        self.steps = self.episodes = self.successes = 0
        self.grid = grid_from_config(cfg.env)
        env_seed, self.rng = actor_seeds(cfg.run.seed, self.id, self.incarnation)
        remote = policy == "learned" and cfg.actor.inference == "remote"  # no networks, no weights here
        learned = LearnedPolicy(cfg) if policy == "learned" and not remote else None
        self.dropped = 0  # episodes given up because no inference server answered (docs/inference.md)
        self.runtime = RoleRuntime(cfg, "actor", self.name, stop=stop, session=session)
        rt = self.runtime
        with rt.guard():
            self.env = rt.enter(make_env(cfg, env_seed))
            self.weights = (
                rt.enter(WeightsClient(rt.session, rt.keys, learned, rt.stop, self.name)) if learned else None
            )
            self.remote = rt.enter(RemotePolicy(rt.session, cfg, self.name)) if remote else None
            # ε follows the run's self-play episodes (the replay's count), so a restart continues the schedule
            scheduled = policy == "learned" and cfg.actor.epsilon_start != cfg.actor.epsilon_end
            self.run_episodes = rt.enter(RunEpisodes(rt.session, rt.keys, self.name)) if scheduled else None
            self.viz = rt.enter(Viz(cfg.viz, cfg.run.name, "actor", self.id, grid=self.grid))
            held_back = policy != "expert" and cfg.replay.limit_actors  # expert data is never rate limited
            self.gate = rt.enter(FlowGate(rt.session, rt.keys, self.name)) if held_back else None
            rt.announce()
            self.sender = rt.enter(
                TransitionSender(
                    rt.session,
                    rt.keys,
                    self.name,
                    self.incarnation,
                    outbox_size=cfg.actor.outbox_size,
                    resend_seconds=cfg.actor.resend_seconds,
                    compress=cfg.transport.zstd,
                )
            )

    @property
    def version(self) -> int:
        """The weights version the learned policy acts with (0 for random and expert)."""
        if self.remote is not None:
            return self.remote.version
        return self.weights.version if self.weights is not None else 0

    # -- acting -------------------------------------------------------------------------------------
    def _choose(self, obs: Observation, episode: int) -> tuple[np.ndarray, ActResult | None, float, int]:
        """Action, Q-values (when there are any to log), ε and the policy version that chose the action."""
        if self.remote is not None:
            eps = self._epsilon()
            step = self.remote.act(obs, eps, self.rng, self.stop, q_values=self.viz.wants_episode(episode))
            return step.action, step.result(), eps, step.policy_version
        if self.weights is None:
            hm = np.asarray(obs.heightmap, np.float32)[None]
            action = random_actions(hm, self.grid, self.rng, self.cfg.agent, np.array([obs.holding]))[0]
            return action, None, 1.0, 0
        eps = self._epsilon()
        result = self.weights.learned.act(obs, eps, self.rng)
        return result.actions[0], result, eps, self.version

    def _epsilon(self) -> float:
        """ε of the next step: ``actor.epsilon_*`` at the run's self-play episode count."""
        run_episode = self.run_episodes.current() if self.run_episodes is not None else 0
        return epsilon_at(self.cfg, run_episode)

    def _send(
        self, tr: Transition, episode: int, t: int, version: int, outcome: EpisodeOutcome | None = None
    ) -> bool:
        """Hand a transition to the outbox, waiting while it is full (the replay is behind or gone) but
        not past a stop; False when the stop came first and the transition was not sent."""
        while True:
            try:
                self.sender.send(
                    tr,
                    episode=episode,
                    t=t,
                    policy_version=version,
                    timeout=SEND_POLL_SECONDS,
                    outcome=outcome,
                )
                return True
            except TimeoutError:
                if self.stop.is_set():
                    return False
                log.warning(
                    "actor %s: outbox full (%d unacknowledged), waiting for the replay",
                    self.name,
                    self.sender.unacked,
                )

    def _log_frame(
        self, obs: Observation, action: np.ndarray, result: ActResult | None, episode: int
    ) -> None:
        if result is None or not result.q_values or not self.viz.wants_episode(episode):
            return
        self.viz.log_step(obs.heightmap, obs.in_hand, [q[0] for q in result.q_values], action)

    def _selfplay_episode(self, episode: int) -> EpisodeResult | None:
        """One construction episode; None when a stop interrupted it before its end."""
        env, control = self.env, self.runtime.control
        obs = env.reset()
        done, t, reward, info, eps, version = False, 0, 0.0, {}, 0.0, 0
        while not done:
            control.wait_while_paused()
            if self.gate is not None:
                self.gate.wait(self.stop)  # the replay's rate limiter: no env step until it says go
            if self.stop.is_set():
                return None
            if self.weights is not None:
                self.weights.update()
            try:
                action, result, eps, version = self._choose(obs, episode)
            except InferenceUnavailable as exc:
                if self.stop.is_set():
                    return None
                self.dropped += 1  # never a guessed action: the episode ends here, unreported
                log.warning("actor %s: episode %d dropped: %s", self.name, episode, exc)
                return DROPPED
            next_obs, reward, done, info = env.step(action)
            tr = Transition(obs, action, reward, done, next_obs, env.max_steps - env.steps, False)
            if not self._send(tr, episode, t, version, self._outcome(info) if done else None):
                return None
            self._log_frame(obs, action, result, episode)
            self.steps += 1
            obs, t = next_obs, t + 1
        invalid = info.get("invalid_reason") or (None if info.get("success") else STEP_CAP)
        return EpisodeResult(bool(info.get("success")), t, float(reward), invalid, version, eps)

    def _outcome(self, info: dict[str, Any]) -> EpisodeOutcome:
        """What the episode's durable record says about its end (``info`` of its last env step)."""
        success = bool(info.get("success"))
        reason = "" if success else str(info.get("invalid_reason") or STEP_CAP)
        step = self.weights.learned.step if self.weights is not None else 0
        return EpisodeOutcome(success, reason, step)

    def _expert_episode(self, episode: int) -> EpisodeResult | None:
        """One deconstruction episode; its reversal is sent when it is valid (§6 of docs/environment.md).
        None when a stop interrupted the sending."""
        from actor.env.expert import deconstruct, reverse

        decon = deconstruct(self.env, self.cfg.expert)
        self.steps += len(decon.steps)
        if decon.invalid is not None:
            return EpisodeResult(False, len(decon.steps), 0.0, decon.invalid)
        transitions = reverse(decon)
        for t, tr in enumerate(transitions):
            if not self._send(tr, episode, t, 0):
                return None
        return EpisodeResult(True, len(transitions), 1.0, None)

    def run_episode(self, episode: int) -> EpisodeResult | None:
        """One episode of this actor's policy, its stats published; None when a stop cut it short."""
        t0, steps0 = time.monotonic(), self.steps
        result = self._expert_episode(episode) if self.policy == "expert" else self._selfplay_episode(episode)
        if result is None or result is DROPPED:
            return result
        self.episodes += 1
        if self.run_episodes is not None:
            self.run_episodes.finished()
        self.successes += int(result.success)
        tags = {
            ActorStat.EPISODE: episode,
            ActorStat.TASK: self.cfg.env.task,
            ActorStat.INCARNATION: self.incarnation,
            ActorStat.POLICY: self.policy,
            ActorStat.STEPS_PER_S: (self.steps - steps0) / max(time.monotonic() - t0, 1e-9),
            ActorStat.UNACKED: self.sender.unacked,
            ActorStat.HELD_S: self.gate.held_s if self.gate is not None else 0.0,
        }
        self.runtime.publish_stats(result.stats(**tags))
        self.viz.log_episode(result.success, result.length)
        return result

    # -- main loop ----------------------------------------------------------------------------------
    def _budget_left(self, episode: int) -> bool:
        return self.cfg.actor.episodes <= 0 or episode < self.cfg.actor.episodes

    def run(self) -> dict[str, Any]:
        """Act until the episode budget is spent or a stop arrives; returns the summary (also left in the
        run folder). Closes the actor's resources."""
        start = time.monotonic()
        with self:
            if self.weights is not None:
                self.weights.update(wait=True, report=self.runtime.publish_stats)
            if self.run_episodes is not None:
                self.run_episodes.wait(self.stop)
            acting_start, episode = time.monotonic(), 0
            while not self.stop.is_set() and self._budget_left(episode):
                if self.run_episode(episode) is None:
                    break
                episode += 1
            acting_s = time.monotonic() - acting_start
            flushed = self.sender.unacked == 0 or self.sender.flush(self.flush_seconds)
            unacked = self.sender.unacked
        summary = self._summary(not self._budget_left(episode), flushed, unacked, start, acting_s)
        if not flushed:
            log.warning("actor %s: %d transitions were never acknowledged", self.name, unacked)
        if self.run_dir is not None:
            out = self.run_dir.actor_summary(self.name, self.incarnation)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(summary, indent=1))
        return summary

    def _summary(self, finished: bool, flushed: bool, unacked: int, start: float, acting_s: float) -> dict:
        return {
            "actor": self.name,
            "incarnation": self.incarnation,
            "outcome": self.runtime.outcome(finished),
            "policy": self.policy,
            "task": self.cfg.env.task,
            "episodes": self.episodes,
            "successes": self.successes,
            "steps": self.steps,
            "bad_weights": self.weights.refused if self.weights is not None else 0,
            "bad_control": self.runtime.control.bad,
            "dropped": self.dropped,
            "policy_version": self.version,
            "steps_per_s": self.steps / max(acting_s, 1e-9),
            "seconds": time.monotonic() - start,
            "flushed": flushed,
            "unacked": unacked,
            "resent": self.sender.outbox.resent,
            "held_s": self.gate.held_s if self.gate is not None else 0.0,
        }

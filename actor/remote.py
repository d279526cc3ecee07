"""A remote-mode actor's policy (``actor.inference: remote``): every greedy action comes from an inference server.

    remote = RemotePolicy(session, cfg, actor="3")
    step = remote.act(obs, epsilon, rng, stop)     # RemoteStep: action, policy_version, q_values, explored
    remote.close()

- No networks and no weights in the actor: it only knows the servers alive (liveliness tokens
  ``alive/inference/<id>``, watched with history, so servers that start later or die are seen at once).
- Server choice: the actor's own crc32 picks one of the live servers (actors spread over them); a server
  whose reply was lost or late is avoided for ``AVOID_SECONDS`` and the request goes to the next one.
- A lost or slow reply (no answer within ``inference.timeout_s``) is retried up to ``inference.retries``
  times; then ``InferenceUnavailable`` is raised and the actor drops the episode — never a wrong action.
  ``no_weights`` replies and "no server alive" are waits, not failures (the run is still starting):
  they are retried every ``WAIT_SECONDS`` until a stop, or until ``start_timeout`` when one is given.
- ε stays here and draws the same random numbers in the same order as the local ``QActing.act`` (one
  uniform for the ε test, then the random action); an explored step asks no server and records the last
  policy version seen.
"""

from __future__ import annotations

import logging
import threading
import time
import zlib
from dataclasses import dataclass

import numpy as np
import zenoh

from common.act_wire import ActReply, ErrorReply, decode_act_reply, encode_act_request
from common.actions import grid_from_config
from common.config import Config
from common.keys import Keys, check_chunk
from common.transition import Observation
from common.transport import query_once
from common.wire import WireError, WireSpec
from learner.agent import ActResult, random_actions

log = logging.getLogger(__name__)

AVOID_SECONDS = 5.0
WAIT_SECONDS = 0.2
WAIT_LOG_SECONDS = 10.0


class InferenceUnavailable(RuntimeError):
    """No inference server answered in time after every retry: the caller drops the episode."""


@dataclass
class RemoteStep:
    """One chosen action: grid indices, the policy version behind it, Q-values when asked, ε-random flag."""

    action: np.ndarray
    policy_version: int
    q_values: list[np.ndarray] | None
    explored: bool
    server: str | None

    def result(self) -> ActResult | None:
        """The step as the local chain's ``ActResult`` (a batch of one) when Q-values came with it (Rerun)."""
        if self.q_values is None:
            return None
        return ActResult(self.action[None], [q[None] for q in self.q_values], np.array([self.explored]))


class ServerSet:
    """The inference servers alive right now, from their liveliness tokens (callback only edits a set)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._alive: set[str] = set()
        self._avoid: dict[str, float] = {}
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_of("inference"), self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        ident = Keys.last_chunk(str(sample.key_expr))
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(ident)
            else:
                self._alive.discard(ident)

    @property
    def alive(self) -> list[str]:
        with self._lock:
            return sorted(self._alive)

    def avoid(self, server: str) -> None:
        with self._lock:
            self._avoid[server] = time.monotonic() + AVOID_SECONDS

    def pick(self, actor: str, exclude: set[str]) -> str | None:
        """The actor's server among the live ones not excluded, preferring those not recently failed."""
        now = time.monotonic()
        with self._lock:
            live = sorted(self._alive - exclude)
            fresh = [s for s in live if self._avoid.get(s, 0.0) <= now]
        choices = fresh or live
        if not choices:
            return None
        return choices[zlib.crc32(actor.encode()) % len(choices)]

    def close(self) -> None:
        self._sub.undeclare()


class RemotePolicy:
    """ε-greedy acting through inference servers; ``version`` is the newest policy version seen."""

    def __init__(
        self, session: zenoh.Session, cfg: Config, actor: str, *, start_timeout: float | None = None
    ) -> None:
        self.session, self.cfg = session, cfg
        self.actor = check_chunk(actor, "actor id")
        self.keys = Keys(cfg.run.name)
        self.spec = WireSpec.from_config(cfg)
        self.grid = grid_from_config(cfg.env)
        self.servers = ServerSet(session, self.keys)
        self.start_timeout = start_timeout
        self.version = 0
        self.counters = {"requests": 0, "retries": 0, "failovers": 0, "unavailable": 0}
        self._request = 0
        self._last_log = time.monotonic()

    def act(
        self,
        obs: Observation,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
        stop: threading.Event | None = None,
        q_values: bool = False,
    ) -> RemoteStep:
        """The action for ``obs``: ε-random with probability ε (no server asked), else the server's greedy
        action. Raises ``InferenceUnavailable`` when no server answered after the retries."""
        random = None
        if epsilon > 0.0:
            if rng is None:
                raise ValueError("act: epsilon > 0 needs an rng (numpy Generator)")
            explored = bool(rng.random(1)[0] < epsilon)
            hm = np.asarray(obs.heightmap, np.float32)[None]
            random = random_actions(hm, self.grid, rng, self.cfg.agent, np.array([obs.holding]))[0]
            if explored:
                return RemoteStep(random, self.version, None, True, None)
        reply = self._ask(obs, q_values, stop or threading.Event())
        self.version = max(self.version, reply.policy_version)
        return RemoteStep(reply.action, reply.policy_version, reply.q_values, False, reply.server)

    def _ask(self, obs: Observation, q_values: bool, stop: threading.Event) -> ActReply:
        self._request += 1
        payload = encode_act_request(self.actor, self._request, obs, q_values)
        timeout = self.cfg.inference.timeout_s
        failures, tried = 0, set()
        since = time.monotonic()
        while not stop.is_set():
            server = self.servers.pick(self.actor, tried)
            if server is None and tried:  # every live server failed this request: start over with all
                tried = set()
                continue
            if server is None:
                self._wait("no inference server is alive", since, stop)
                continue
            self.counters["requests"] += 1
            reply = self._decode(query_once(self.session, self.keys.act(server), payload, timeout), server)
            if isinstance(reply, ActReply):
                return reply
            if reply == "wait":
                self._wait("the inference servers have no weights yet", since, stop)
                continue
            failures += 1
            tried.add(server)
            self.servers.avoid(server)
            if failures > self.cfg.inference.retries:
                self.counters["unavailable"] += 1
                raise InferenceUnavailable(
                    f"actor {self.actor}: no inference server answered request {self._request} after "
                    f"{failures} tries of {timeout:g} s (servers alive: {self.servers.alive or 'none'})"
                )
            self.counters["retries"] += 1
            self.counters["failovers"] += int(bool(set(self.servers.alive) - tried))
            stop.wait(WAIT_SECONDS)  # a query sent before the route to a new server exists fails at once
        raise InferenceUnavailable(f"actor {self.actor}: stopped while waiting for an inference reply")

    def _decode(self, data: bytes | None, server: str) -> ActReply | str:
        """The reply, "wait" (no weights yet), or "failed" (lost, late, refused or corrupt)."""
        if data is None:
            log.warning("actor %s: inference server %s did not answer in time", self.actor, server)
            return "failed"
        try:
            reply = decode_act_reply(data, self.spec)
        except WireError as exc:
            log.error("actor %s: bad reply from inference server %s: %s", self.actor, server, exc)
            return "failed"
        if isinstance(reply, ErrorReply):
            if reply.code == "no_weights":
                return "wait"
            log.error("actor %s: inference server %s refused: %s", self.actor, server, reply.reason)
            return "failed"
        if reply.request != self._request:
            log.error("actor %s: reply to request %d, expected %d", self.actor, reply.request, self._request)
            return "failed"
        return reply

    def _wait(self, why: str, since: float, stop: threading.Event) -> None:
        """Wait a little for the run to get ready; ``InferenceUnavailable`` past ``start_timeout``."""
        now = time.monotonic()
        if self.start_timeout is not None and now - since > self.start_timeout:
            raise InferenceUnavailable(f"actor {self.actor}: {why} after {self.start_timeout:g} s")
        if now - self._last_log >= WAIT_LOG_SECONDS:
            self._last_log = now
            log.info("actor %s: waiting %.0f s: %s", self.actor, now - since, why)
        stop.wait(WAIT_SECONDS)

    def close(self) -> None:
        self.servers.close()

"""How an actor gets weights: ``WeightsClient`` (Acme's variable client) and ``WeightsGate``, which weights it
takes (docs/security.md): only its own run's, never far ahead of the learner.

Every weights message carries the learner's run identity ``<run name>:<id>`` (``learner.versions``).

- Weights that name another run are refused (weights without an identity, from tools and tests, pass this
  check; the pinning below still applies to them).
- The identity is pinned with the first weights taken. A broadcast with another identity, or with a version
  more than ``MAX_AHEAD`` above the newest version the learner itself confirmed, is not applied: the actor
  asks the learner (``weights/latest``) instead and applies its answer (``confirm``).
- Only answers to ``weights/latest`` move the confirmed version, so a forged broadcast cannot ratchet it;
  an answer below the version held means the held weights were not the learner's: they are replaced.
  An answer with a new identity (the learner restarted in a new run folder) is applied whatever its version.

In the secure profile only the learner may publish ``weights`` or answer ``weights/latest``; in the open
profile these rules bound what one forged message can do (at most ``MAX_AHEAD`` versions of lock-out).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from actor.policy import ArchitectureMismatch, LearnedPolicy
from common.keys import Keys
from common.runtime import Stop
from common.statkeys import ActorStat
from common.transport import LatestSubscriber, query_once
from common.wire import Weights, WireError, decode_weights

log = logging.getLogger(__name__)

MAX_AHEAD = 16  # versions a broadcast may run ahead of the learner's confirmed version
CONFIRM_SECONDS = 2.0  # at most one confirmation query per this many seconds (a forged flood costs little)
APPLY, CONFIRM, REFUSE = "apply", "confirm", "refuse"
WEIGHTS_QUERY_TIMEOUT = 2.0
WAIT_LOG_SECONDS = 10.0


@dataclass
class WeightsGate:
    """The decision for each weights message an actor receives (see the module docstring)."""

    run_name: str
    max_ahead: int = MAX_AHEAD
    identity: str | None = None  # pinned run identity
    confirmed: int = 0  # newest version the learner's weights/latest answered
    refused: dict[str, int] = field(default_factory=dict)

    def _other_run(self, weights: Weights) -> bool:
        """The weights name another run (weights without an identity, from tools and tests, name none)."""
        return bool(weights.run) and weights.run.rsplit(":", 1)[0] != self.run_name

    def _refuse(self, why: str) -> str:
        self.refused[why] = self.refused.get(why, 0) + 1
        return REFUSE

    def check(self, data: bytes, held: int, answer: bool) -> tuple[str, bool, Weights]:
        """Decode ``data`` (``WireError`` when it is bad) and decide: (verdict, force, weights); ``answer``: it
        is the learner's answer to ``weights/latest``, else a broadcast; ``held``: the version held now."""
        weights = decode_weights(data)
        if answer:
            verdict, force = self.answer(weights, held)
            return verdict, force, weights
        return self.broadcast(weights), False, weights

    def broadcast(self, weights: Weights) -> str:
        """APPLY, CONFIRM (ask ``weights/latest`` first) or REFUSE for a message that came on ``weights``."""
        if self._other_run(weights):
            return self._refuse("other_run")
        if self.identity is not None and weights.run != self.identity:
            return CONFIRM
        if weights.version > self.confirmed + self.max_ahead:
            return CONFIRM
        self.identity = weights.run
        return APPLY

    def answer(self, weights: Weights, held: int) -> tuple[str, bool]:
        """(APPLY or REFUSE, force) for the learner's ``weights/latest`` answer; ``force``: apply it even if its
        version is not above ``held`` (the held weights are not the learner's, or the learner's run changed)."""
        if self._other_run(weights):
            return self._refuse("other_run"), False
        new_identity = weights.run != self.identity
        self.identity, self.confirmed = weights.run, weights.version
        return APPLY, new_identity or weights.version < held


class WeightsClient:
    """The learned policy's view of the learner's weights (Acme's variable client): ``update`` applies the
    newest broadcast; ``update(wait=True)`` first asks ``weights/latest`` until weights are held or a stop."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, learned: LearnedPolicy, stop: Stop, name: str
    ) -> None:
        self.session, self.keys, self.learned, self.stop, self.name = session, keys, learned, stop, name
        self.refused = 0
        self.gate = WeightsGate(keys.run)  # only this run's weights, never far ahead (below)
        self._next_confirm = 0.0
        self._sub = LatestSubscriber(session, keys.weights)

    def _apply(self, data: bytes, answer: bool = False) -> bool:
        """Apply a weights message the gate lets through; ``answer``: the learner's ``weights/latest`` reply."""
        try:
            verdict, force, weights = self.gate.check(data, self.learned.version, answer)
            if verdict == CONFIRM:
                return self._confirm()
            applied = verdict == APPLY and self.learned.apply_weights(weights, force=force)
        except (WireError, ArchitectureMismatch) as exc:
            self.refused += 1
            log.error("actor %s: refused a weights message: %s", self.name, exc)
            return False
        if verdict == REFUSE:
            self.refused += 1
            log.warning(
                "actor %s: refused weights of run %r (this run: %r)", self.name, weights.run, self.keys.run
            )
        if applied:
            log.debug(
                "actor %s: weights v%d (learner step %d)", self.name, self.learned.version, self.learned.step
            )
        return applied

    def _confirm(self) -> bool:
        """A broadcast far ahead or from another run identity: apply the learner's own ``weights/latest``
        answer instead (at most one query per ``CONFIRM_SECONDS``)."""
        now = time.monotonic()
        if now < self._next_confirm:
            return False
        self._next_confirm = now + CONFIRM_SECONDS
        data = query_once(self.session, self.keys.weights_latest, None, WEIGHTS_QUERY_TIMEOUT)
        return data is not None and self._apply(data, answer=True)

    def update(self, wait: bool = False, report: Callable[[dict[str, Any]], None] | None = None) -> bool:
        """Apply the newest broadcast if one came; True when the weights changed. ``wait``: first wait for
        self-play weights, calling ``report`` with the waiting stats every ``WAIT_LOG_SECONDS``."""
        if wait:
            self._wait(report)
        data = self._sub.take()
        return data is not None and self._apply(data)

    @property
    def ready(self) -> bool:
        """Weights of the learner's self-play phase are held: self-play may start."""
        return self.learned.has_weights and self.learned.phase == "selfplay"

    def _wait(self, report: Callable[[dict[str, Any]], None] | None) -> None:
        start, last_log = time.monotonic(), -float("inf")
        while not self.ready and not self.stop.is_set():
            data = self._sub.take() or query_once(
                self.session, self.keys.weights_latest, None, WEIGHTS_QUERY_TIMEOUT
            )
            if data is not None and self._apply(data) and self.ready:
                return
            if time.monotonic() - last_log >= WAIT_LOG_SECONDS:
                last_log = time.monotonic()
                self._log_wait(last_log - start, report)
            self.stop.wait(0.2)

    def _log_wait(self, waited: float, report: Callable[[dict[str, Any]], None] | None) -> None:
        learned = self.learned
        if learned.has_weights:
            log.info(
                "actor %s: the learner is pretraining (step %d); self-play starts with its first self-play "
                "weights (waited %.0f s)",
                self.name,
                learned.step,
                waited,
            )
        else:
            log.info("actor %s: waiting for weights for %.0f s", self.name, waited)
        if report is not None:
            report(
                {
                    ActorStat.WAITING: "pretrain" if learned.has_weights else "weights",
                    ActorStat.LEARNER_STEP: learned.step,
                }
            )

    @property
    def version(self) -> int:
        return self.learned.version

    def close(self) -> None:
        self._sub.close()

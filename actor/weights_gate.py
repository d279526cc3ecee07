"""Which weights an actor takes (docs/security.md): only its own run's, never far ahead of the learner.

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

from dataclasses import dataclass, field

from common.wire import Weights, decode_weights

MAX_AHEAD = 16  # versions a broadcast may run ahead of the learner's confirmed version
CONFIRM_SECONDS = 2.0  # at most one confirmation query per this many seconds (a forged flood costs little)
APPLY, CONFIRM, REFUSE = "apply", "confirm", "refuse"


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

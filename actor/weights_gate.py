"""Which weights an actor takes (docs/security.md): only its own run's, never far ahead of the learner.

Every weights message carries the learner's run identity ``<run name>:<id>`` (``learner.versions``).

- Weights of another run name are refused.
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

from common.wire import Weights

MAX_AHEAD = 16  # versions a broadcast may run ahead of the learner's confirmed version
APPLY, CONFIRM, REFUSE = "apply", "confirm", "refuse"


@dataclass
class WeightsGate:
    """The decision for each weights message an actor receives (see the module docstring)."""

    run_name: str
    max_ahead: int = MAX_AHEAD
    identity: str | None = None  # pinned run identity
    confirmed: int = 0  # newest version the learner's weights/latest answered
    refused: dict[str, int] = field(default_factory=dict)

    def _refuse(self, why: str) -> str:
        self.refused[why] = self.refused.get(why, 0) + 1
        return REFUSE

    def broadcast(self, weights: Weights) -> str:
        """APPLY, CONFIRM (ask ``weights/latest`` first) or REFUSE for a message that came on ``weights``."""
        name = weights.run.rsplit(":", 1)[0]
        if name != self.run_name:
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
        name = weights.run.rsplit(":", 1)[0]
        if name != self.run_name:
            return self._refuse("other_run"), False
        new_identity = weights.run != self.identity
        self.identity, self.confirmed = weights.run, weights.version
        return APPLY, new_identity or weights.version < held

"""What the replay believes of a sender beyond its message's format: an actor credential is worth an actor.

The router (secure profile) lets actor ``<id>`` put only ``transitions/<id>``, and the replay drops a message
whose ``actor`` field is not its key's; these checks bound what such an actor can claim *inside* its own
messages (issue 23, docs/security.md's threat table):

- **expert rows**: ``expert: true`` goes into the expert table, which is never evicted and which the learner
  imitates, so it is taken only from the actor ids in ``replay.expert_actors`` (comma-separated, ``*`` any
  id; ``auto``: any id in the open profile, where nothing tells one sender from another, none in the secure
  profile). The replay's own ``--expert`` dataset is loaded directly, not through these checks.
- **incarnations**: ``--incarnation auto`` is the Unix time in ms (``common.identity``), so an incarnation
  more than ``INCARNATION_AHEAD_MS`` ahead of the replay's clock is refused: one message with 2^53 would
  otherwise make every later incarnation of that id stale, for good.
- **policy versions**: at most ``VERSION_SLACK`` above the newest version the learner reported on
  ``stats/learner/0`` (the actors' weights gate allows the same lead). Until the replay has heard the
  learner, or while the learner's last report may lag its weights (up to ``LAG_VERSIONS`` ahead), a
  transition above that is deferred (not acknowledged: its actor resends it); further ahead it is refused.
  So a forged version can reach neither the tables nor ``episodes.csv`` nor the learner's policy lag.
- **fair share**: a self-play sender that inserted more than ``FAIR_FACTOR`` times the median of the other
  established self-play senders (heard for at least ``FAIR_WINDOW_S`` and within ``SEEN_S``; so a sender
  alone, or beside actors that just started, is never capped), and more than ``FAIR_FLOOR``, in the last
  ``FAIR_WINDOW_S`` seconds gets its next new transition deferred. Otherwise one flooding actor would run the inserts far ahead of the samples
  and the rate limiter would hold every honest actor until the learner had sampled the flood
  ``samples_per_insert`` times over; deferred, the flood never counts and the honest actors keep stepping.

A refusal (expert, incarnation, version above the learner's) is final for the sender process: its ack says
why and it exits. A deferral (fair share, version not yet verifiable) is just not acknowledged.
"""

from __future__ import annotations

import statistics
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from common.wire import TransitionMessage
from replay.admission import MAX_SENDERS

INCARNATION_AHEAD_MS = 10 * 60 * 1000  # clock skew an incarnation may show over the replay's clock
VERSION_SLACK = 16  # policy versions a transition may be ahead of the learner's newest report
# The learner reports its version once a second, and a small net may publish more than VERSION_SLACK weights
# in that second: a transition up to this far ahead is deferred (resent until the report catches up), not refused.
LAG_VERSIONS = 4096
FAIR_WINDOW_S = 5.0  # seconds over which each self-play sender's inserts are counted
FAIR_FACTOR = 2.0  # a sender may insert this many times the median of the others
FAIR_FLOOR = 32  # ... and always this many per window
SEEN_S = 60.0  # a sender heard this recently counts as one of "the others", even while held


@dataclass(frozen=True)
class Verdict:
    """Why a transition is not stored: ``reason`` (the rejected-count key), ``detail`` (one line), and
    ``final`` (the sender process is refused and told; else only deferred, not acknowledged)."""

    reason: str
    detail: str
    final: bool


def expert_ids(setting: str, secure: bool) -> frozenset[str] | None:
    """The actor ids ``replay.expert_actors`` allows expert rows from; None means any id."""
    value = setting.strip()
    if value == "auto":
        return frozenset() if secure else None
    if value == "*":
        return None
    return frozenset(part.strip() for part in value.split(",") if part.strip())


class SenderChecks:
    """The checks of the module docstring; ``verdict`` before classification, ``fair_share`` on new rows."""

    def __init__(
        self,
        expert_actors: frozenset[str] | None,
        wall_ms: Callable[[], float] = lambda: time.time() * 1000,
    ) -> None:
        self.expert_actors = expert_actors
        self.wall_ms = wall_ms
        self.learner_version: int | None = None  # newest version the learner reported
        self._inserts: dict[str, deque[float]] = {}  # self-play sender -> times of its recent inserts
        self._seen: dict[str, float] = {}  # self-play sender -> monotonic time it was last heard
        self._first: dict[str, float] = {}  # self-play sender -> when it was first heard (of this stay)

    def learner_reported(self, version: int) -> None:
        """The learner's stats named ``version`` as its newest published weights."""
        self.learner_version = max(self.learner_version or 0, int(version))

    def verdict(self, msg: TransitionMessage) -> Verdict | None:
        """None when ``msg``'s claims are within what the service issued, else why not."""
        if msg.transition.expert and self.expert_actors is not None and msg.actor not in self.expert_actors:
            return Verdict(
                "expert_not_allowed",
                f"actor '{msg.actor}' may not send expert rows (replay.expert_actors lists "
                f"{sorted(self.expert_actors) or 'no id'}); run expert actors under a listed id",
                True,
            )
        ahead = msg.incarnation - self.wall_ms()
        if ahead > INCARNATION_AHEAD_MS:
            return Verdict(
                "incarnation_ahead",
                f"incarnation {msg.incarnation} is {ahead / 3.6e6:.1f} h ahead of the replay's clock (at most "
                f"{INCARNATION_AHEAD_MS // 60000} min); use --incarnation auto or check this host's clock",
                True,
            )
        return self._version_verdict(msg.policy_version)

    def _version_verdict(self, version: int) -> Verdict | None:
        newest = self.learner_version
        if version <= (newest or 0) + VERSION_SLACK:
            return None
        if newest is None:
            detail = f"policy_version {version} before the replay heard the learner's newest version"
            return Verdict("policy_version_unverified", detail, False)
        if version <= newest + LAG_VERSIONS:
            detail = f"policy_version {version} is above the learner's last report {newest} + {VERSION_SLACK}"
            return Verdict("policy_version_unverified", f"{detail}: deferred until a newer report", False)
        return Verdict(
            "policy_version_ahead",
            f"policy_version {version} is above the learner's newest version {newest} + {LAG_VERSIONS}",
            True,
        )

    def fair_share(self, sender: str, now: float) -> Verdict | None:
        """Count one new self-play insert of ``sender`` at monotonic ``now``, or defer it (module docstring)."""
        if sender not in self._seen and len(self._seen) >= MAX_SENDERS:  # made-up names cannot grow it
            oldest = min(self._seen, key=self._seen.__getitem__)
            self._forget(oldest)
        self._seen[sender] = now
        self._first.setdefault(sender, now)
        for name, seen in list(self._seen.items()):
            if now - seen > SEEN_S:
                self._forget(name)
        own = self._recent(sender, now)
        others = [
            len(self._recent(name, now))
            for name, first in self._first.items()
            if name != sender and now - first >= FAIR_WINDOW_S
        ]
        if others:
            cap = max(FAIR_FLOOR, FAIR_FACTOR * statistics.median(others))
            if len(own) >= cap:
                return Verdict(
                    "over_fair_share",
                    f"actor '{sender}' inserted {len(own)} transitions in {FAIR_WINDOW_S:g} s, over its share "
                    f"{cap:g} ({len(others)} other actor(s)); resend later",
                    False,
                )
        own.append(now)
        return None

    def _forget(self, sender: str) -> None:
        for table in (self._seen, self._first, self._inserts):
            table.pop(sender, None)

    def _recent(self, sender: str, now: float) -> deque[float]:
        times = self._inserts.setdefault(sender, deque())
        while times and now - times[0] > FAIR_WINDOW_S:
            times.popleft()
        return times

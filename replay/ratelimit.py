"""Two-sided samples-per-insert rate limiting (Reverb's ``SampleToInsertRatio``, docs/design.md §5 and §11).

``inserts`` counts self-play transitions, ``samples`` counts the rows of every self-play-phase batch (expert
and self-play rows alike). The reference update ratio is 1 batch of 32 per 5 env steps = 6.4 samples per
insert; ``SampleToInsertRatio`` keeps the measured ratio inside ``[spi − error, spi + error]``:

- the learner: a batch of n is served only when the tables hold ``min_size`` transitions and
  ``samples + n <= (spi + error) · inserts`` (in pretraining only ``min_size`` applies: the expert data is
  fixed, and pretraining batches are not counted);
- the actors (``replay.limit_actors``): they are told to *hold* while ``samples < hold_at · (inserts +
  pending)`` with ``hold_at = spi − error / 2`` and the learner is free to sample, and *go* again once the
  learner has caught up. Inserts themselves are never refused: an actor in the middle of an env step when
  the hold starts still sends that step's transition, so ``pending`` (the number of actors inserting
  lately: one step each in flight) is counted in advance, and the gate closes halfway into the lower half
  of the band — what is in flight cannot carry a run's ratio below ``spi − error``.

Neither side can wait for the other forever: actors are held only while ``samples + max_batch <=
(spi + error) · inserts`` (the learner may sample) and never while the tables are below ``min_size`` (the
replay must fill; pretraining never holds them either, as its batches do not count). With ``spi <= error``
the lower bound is 0 and actors are never held.

After a restart the counters start from ``samples = spi · inserts`` (on target), so restored data hands
neither side a burst of credit. ``measured`` is the ratio over this process's own self-play counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.config import ReplayConfig
from common.flow import GO, HOLD


@dataclass(frozen=True)
class SampleToInsertRatio:
    """The validated limits: target ratio, allowed error (in samples per insert), min_size, largest batch."""

    samples_per_insert: float
    error: float
    min_size: int
    max_batch: int = 32
    limit_actors: bool = True

    def __post_init__(self) -> None:
        if self.min_size < 1:
            raise ValueError(f"replay.min_size must be >= 1, got {self.min_size}")
        if not (math.isfinite(self.samples_per_insert) and self.samples_per_insert > 0):
            raise ValueError(f"replay.samples_per_insert must be > 0, got {self.samples_per_insert}")
        if not (math.isfinite(self.error) and self.error >= 0):
            raise ValueError(f"replay.spi_error must be >= 0, got {self.error}")
        if self.max_batch < 1:
            raise ValueError(f"the largest sample batch must be >= 1, got {self.max_batch}")

    @property
    def upper(self) -> float:
        """Most samples per insert the learner may reach."""
        return self.samples_per_insert + self.error

    @property
    def lower(self) -> float:
        """Fewest samples per insert before actors are held (0: never held)."""
        return max(self.samples_per_insert - self.error, 0.0)

    @property
    def hold_at(self) -> float:
        """Actors are held below this ratio: halfway into the lower half of the band."""
        return self.samples_per_insert - self.error / 2.0


class RateLimiter:
    """The counters and waits of one replay process under a ``SampleToInsertRatio``.

    Times are ``time.monotonic()`` seconds passed in by the caller (the service), so the limiter is pure.
    """

    def __init__(
        self,
        min_size: int,
        samples_per_insert: float,
        error: float,
        max_batch: int = 32,
        limit_actors: bool = True,
    ) -> None:
        self.limits = SampleToInsertRatio(samples_per_insert, error, min_size, max_batch, limit_actors)
        self.inserts = 0
        self.samples = 0
        self.refused = 0
        self.learner_wait_s = 0.0  # time the learner spent refused by the ratio (not by min_size)
        self.actor_hold_s = 0.0  # time the actors were told to hold
        self._base = (0, 0)  # (inserts, samples) at restore: ``measured`` excludes them
        self._refused_since: float | None = None
        self._held_since: float | None = None
        self._largest = max_batch  # the largest batch asked for so far: holds leave room for it

    @classmethod
    def from_config(cls, rc: ReplayConfig, batch_size: int) -> RateLimiter:
        """The limiter of ``replay.*`` for a learner asking batches of ``batch_size``."""
        return cls(rc.min_size, rc.samples_per_insert, rc.spi_error, batch_size, rc.limit_actors)

    def restore(self, inserts: int) -> None:
        self.inserts = inserts
        self.samples = int(self.limits.samples_per_insert * inserts)
        self._base = (self.inserts, self.samples)

    def insert(self, n: int = 1) -> None:
        self.inserts += n

    def check(self, n: int, phase: str, size: int, now: float = 0.0) -> str | None:
        """None if a batch of ``n`` may be sampled now, else the reason to retry later."""
        self._largest = max(self._largest, n)
        lim = self.limits
        if size < lim.min_size:
            return f"replay holds {size} transitions, fewer than min_size {lim.min_size}"
        if phase == "selfplay" and self.samples + n > lim.upper * self.inserts:
            self.refused += 1
            if self._refused_since is None:
                self._refused_since = now
            return (
                f"samples per insert would exceed {lim.upper:.2f} "
                f"({self.samples} samples, {self.inserts} self-play inserts)"
            )
        self._end_refusal(now)
        return None

    def _end_refusal(self, now: float) -> None:
        if self._refused_since is not None:
            self.learner_wait_s += max(now - self._refused_since, 0.0)
            self._refused_since = None

    def sampled(self, n: int, phase: str) -> None:
        if phase == "selfplay":
            self.samples += n

    def flow(self, size: int, now: float = 0.0, pending: int = 0) -> str:
        """``hold`` while the actors are ahead of the learner (and the learner may sample), else ``go``;
        ``pending``: transitions expected before a hold can take effect (one per active actor)."""
        lim = self.limits
        held = (
            lim.limit_actors
            and lim.lower > 0
            and size >= lim.min_size
            and self.samples < lim.hold_at * (self.inserts + pending)
            and self.samples + self._largest <= lim.upper * self.inserts
        )
        if held and self._held_since is None:
            self._held_since = now
        elif not held and self._held_since is not None:
            self.actor_hold_s += max(now - self._held_since, 0.0)
            self._held_since = None
        return HOLD if held else GO

    def waits(self, now: float) -> tuple[float, float]:
        """(learner waited, actors held) in seconds so far, the current interval included."""
        learner = self.learner_wait_s + (
            now - self._refused_since if self._refused_since is not None else 0.0
        )
        actors = self.actor_hold_s + (now - self._held_since if self._held_since is not None else 0.0)
        return learner, actors

    @property
    def ratio(self) -> float:
        """Samples per insert of the counters (restored ones included)."""
        return self.samples / self.inserts if self.inserts else 0.0

    @property
    def measured(self) -> float:
        """Samples per insert measured by this process (since its start or restore)."""
        inserts = self.inserts - self._base[0]
        return (self.samples - self._base[1]) / inserts if inserts > 0 else 0.0

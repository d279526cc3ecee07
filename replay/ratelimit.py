"""Samples-per-insert rate limiting (Reverb's idea, docs/design.md §5): it slows the learner, never the actors.

In the self-play phase a sample request of n transitions is served only when the tables hold ``min_size``
transitions and ``samples + n <= (samples_per_insert + error) · inserts``, where ``inserts`` counts
self-play transitions and ``samples`` counts every sampled row (expert and self-play). The reference
update ratio is 1 batch of 32 per 5 env steps = 6.4. Otherwise the learner is told to retry later; actor
inserts are never refused. In pretraining only ``min_size`` applies (the expert data is fixed).

After a restart the limiter starts from ``samples = samples_per_insert · inserts`` (on target), so restored
data does not hand the learner a burst of credit.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class RateLimiter:
    min_size: int
    samples_per_insert: float
    error: float
    inserts: int = 0
    samples: int = 0
    refused: int = 0

    def __post_init__(self) -> None:
        if self.min_size < 1:
            raise ValueError(f"replay.min_size must be >= 1, got {self.min_size}")
        if self.samples_per_insert <= 0 or self.error < 0:
            raise ValueError(
                f"replay.samples_per_insert must be > 0 and replay.spi_error >= 0, "
                f"got {self.samples_per_insert} and {self.error}"
            )

    def restore(self, inserts: int) -> None:
        self.inserts = inserts
        self.samples = int(self.samples_per_insert * inserts)

    def insert(self, n: int = 1) -> None:
        self.inserts += n

    def check(self, n: int, phase: str, size: int) -> str | None:
        """None if a batch of ``n`` may be sampled now, else the reason to retry later."""
        if size < self.min_size:
            return f"replay holds {size} transitions, fewer than min_size {self.min_size}"
        if phase == "selfplay" and self.samples + n > (self.samples_per_insert + self.error) * self.inserts:
            return (
                f"samples per insert would exceed {self.samples_per_insert + self.error:.2f} "
                f"({self.samples} samples, {self.inserts} self-play inserts)"
            )
        return None

    def sampled(self, n: int, phase: str) -> None:
        if phase == "selfplay":
            self.samples += n

    @property
    def ratio(self) -> float:
        return self.samples / self.inserts if self.inserts else 0.0

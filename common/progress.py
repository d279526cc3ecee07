"""One progress line for long work (expert generation, pretraining, training): rate, ETA and custom fields."""

from __future__ import annotations

import sys
import time
from typing import TextIO


def format_seconds(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s" if m else f"{s}s"


class Progress:
    """Prints ``label done/total unit  rate unit/s  ETA  extra`` at most every ``interval`` seconds.

    On a terminal the line is redrawn in place; in a log file each update is its own line. Work measured in
    seconds (a time budget) shows no rate: a clock always runs at 1 s/s, so the fields carry the rates.
    """

    def __init__(
        self, label: str, total: int, unit: str = "it", interval: float = 2.0, stream: TextIO | None = None
    ) -> None:
        self.label, self.total, self.unit, self.interval = label, total, unit, interval
        self.stream = stream or sys.stderr
        self.start = time.monotonic()
        self._last_print = 0.0
        self._start_done = None

    def update(self, done: int, force: bool = False, **fields: object) -> None:
        now = time.monotonic()
        if self._start_done is None:
            self._start_done = done
        if not force and now - self._last_print < self.interval:
            return
        self._last_print = now
        elapsed = max(now - self.start, 1e-9)
        rate = (done - self._start_done) / elapsed
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        extra = "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items())
        rate_text = "" if self.unit == "s" else f"{rate:.2f} {self.unit}/s  "
        line = (
            f"{self.label} {done}/{self.total} {self.unit}  {rate_text}"
            f"ETA {format_seconds(eta)}  elapsed {format_seconds(elapsed)}  {extra}".rstrip()
        )
        tty = getattr(self.stream, "isatty", lambda: False)()
        self.stream.write(("\r\x1b[K" + line) if tty else line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if getattr(self.stream, "isatty", lambda: False)():
            self.stream.write("\n")
            self.stream.flush()


MEASURE_STEPS = 10  # pretraining steps the learner's rate is measured over before the budget check


def phase_text(phase: str, step: int, pretrain_steps: int, steps_per_s: float) -> str:
    """The learner's phase with its own ETA: ``pretrain 122/300, self-play in ≈ 4m00s`` while pretraining
    (``?`` until a rate is known), else the phase as it is (``selfplay``; ``-`` before the first stats)."""
    if phase != "pretrain":
        return phase
    eta = (pretrain_steps - step) / steps_per_s if steps_per_s > 0 else float("inf")
    return f"pretrain {step}/{pretrain_steps}, self-play in ≈ {format_seconds(eta)}"


class PretrainClock:
    """The learner's pretraining rate as this run measures it: steps per second since the first pretraining
    step heard (startup excluded), ``measured`` once ``MEASURE_STEPS`` steps were seen."""

    def __init__(self, measure_steps: int = MEASURE_STEPS) -> None:
        self.measure_steps = measure_steps
        self.first: tuple[float, int] | None = None
        self.rate = 0.0
        self.steps_seen = 0

    @property
    def measured(self) -> bool:
        return self.steps_seen >= self.measure_steps and self.rate > 0

    def update(self, phase: str, step: int, now: float | None = None) -> None:
        """One learner stats message's phase and step (seen at ``now``, monotonic seconds)."""
        if phase != "pretrain":
            return
        now = time.monotonic() if now is None else now
        if self.first is None:
            self.first = (now, step)
            return
        t0, s0 = self.first
        self.steps_seen = step - s0
        if now > t0 and self.steps_seen > 0:
            self.rate = self.steps_seen / (now - t0)

    def seconds_left(self, step: int, pretrain_steps: int) -> float:
        """Seconds of pretraining left at the measured rate (inf before a rate)."""
        return (pretrain_steps - step) / self.rate if self.rate > 0 else float("inf")

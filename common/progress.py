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

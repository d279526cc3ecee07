"""Warnings about refused input, bounded: a flood of hostile messages must not flood the log.

``RefusalLog.warn(reason, msg, *args, sender=...)`` logs the first ``first`` refusals of each reason one line
each, then only counts them; a summary line with the counts by reason (and the busiest senders, when the
refusals name them) follows once ``period`` seconds have passed since the last one — written by the next
refusal or by ``flush()`` (call it on the owner's stats cadence, and ``flush(force=True)`` at exit).
Zenoh callbacks may call it from several threads at once.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

TOP_SENDERS = 3  # senders named in a summary line
MAX_SENDERS = 256  # distinct senders counted between summaries (sender names are the sender's choice)


class RefusalLog:
    """Rate-limited warnings for refused messages (see the module docstring)."""

    def __init__(
        self,
        logger: logging.Logger,
        what: str,
        first: int = 10,
        period: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.logger, self.what, self.first = logger, what, first
        self.period, self.clock = period, clock
        self.logged: Counter[str] = Counter()  # refusals logged one by one, by reason
        self.quiet: Counter[str] = Counter()  # refusals counted since the last summary, by reason
        self.quiet_senders: Counter[str] = Counter()
        self._last_summary = clock()
        self._lock = threading.Lock()

    def warn(self, reason: str, msg: str, *args: object, sender: str = "") -> None:
        """One refusal: a warning line while this reason has had fewer than ``first``, else a count."""
        with self._lock:
            if self.logged[reason] < self.first:
                self.logged[reason] += 1
                suffix = (
                    " (further ones are counted, not logged)" if self.logged[reason] == self.first else ""
                )
                self.logger.warning(msg + suffix, *args)
                return
            self.quiet[reason] += 1
            if sender and (sender in self.quiet_senders or len(self.quiet_senders) < MAX_SENDERS):
                self.quiet_senders[sender] += 1
            self._summarise(force=False)

    def flush(self, force: bool = False) -> None:
        """The summary line of the refusals counted but not logged, when ``period`` has passed (or ``force``)."""
        with self._lock:
            self._summarise(force)

    def _summarise(self, force: bool) -> None:
        now = self.clock()
        if not self.quiet or not (force or now - self._last_summary >= self.period):
            return
        self._last_summary = now
        reasons = ", ".join(f"{reason} {n}" for reason, n in self.quiet.most_common())
        senders = ", ".join(f"'{s}' {n}" for s, n in self.quiet_senders.most_common(TOP_SENDERS))
        self.logger.warning(
            "%s: %d more not logged one by one since the last summary: %s%s",
            self.what,
            sum(self.quiet.values()),
            reasons,
            f" (busiest senders: {senders})" if senders else "",
        )
        self.quiet.clear()
        self.quiet_senders.clear()

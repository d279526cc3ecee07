"""Per-sender admission at the replay: token buckets on messages/s and bytes/s, checked before decoding.

One hostile or broken sender must not be able to starve the others or make the replay decode without bound,
so every transition message is first charged to its sender (the last chunk of its key) in two token
buckets, refilled at ``replay.sender_messages_per_s`` and ``replay.sender_bytes_per_s`` up to
``replay.sender_burst_seconds`` worth of each. A message that finds either bucket short is refused with the
reason (the service counts it under ``rejected["rate_limited"]`` and does not acknowledge it, so a
well-behaved actor just resends it later: nothing acknowledged is lost). A rate of 0 means no limit.

At most ``MAX_SENDERS`` senders are tracked; past that the one idle longest is forgotten (its next message
starts with a full bucket), so made-up sender names cannot grow the table without bound.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

MAX_SENDERS = 4096


@dataclass
class _Bucket:
    messages: float
    nbytes: float
    last: float


class Admission:
    """Token buckets per sender (see the module docstring); ``admit`` is called once per message."""

    def __init__(
        self,
        messages_per_s: float,
        bytes_per_s: float,
        burst_seconds: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if messages_per_s < 0 or bytes_per_s < 0 or burst_seconds <= 0:
            raise ValueError(
                "replay.sender_messages_per_s and replay.sender_bytes_per_s must be >= 0 and "
                f"replay.sender_burst_seconds > 0, got {messages_per_s}, {bytes_per_s}, {burst_seconds}"
            )
        self.rates = (float(messages_per_s), float(bytes_per_s))
        self.caps = (max(1.0, messages_per_s * burst_seconds), bytes_per_s * burst_seconds)
        self.clock = clock
        self._buckets: OrderedDict[str, _Bucket] = OrderedDict()

    def _bucket(self, sender: str, now: float) -> _Bucket:
        bucket = self._buckets.pop(sender, None)
        if bucket is None:
            bucket = _Bucket(self.caps[0], self.caps[1], now)
            if len(self._buckets) >= MAX_SENDERS:
                self._buckets.popitem(last=False)
        self._buckets[sender] = bucket  # most recently seen last
        dt = max(0.0, now - bucket.last)
        bucket.messages = min(self.caps[0], bucket.messages + dt * self.rates[0])
        bucket.nbytes = min(self.caps[1], bucket.nbytes + dt * self.rates[1])
        bucket.last = now
        return bucket

    def admit(self, sender: str, nbytes: int) -> str | None:
        """None when ``sender`` may send a message of ``nbytes`` now (the buckets are charged), else why not."""
        bucket = self._bucket(sender, self.clock())
        msg_rate, byte_rate = self.rates
        if msg_rate > 0 and bucket.messages < 1.0:
            return f"sender '{sender}' is over replay.sender_messages_per_s = {msg_rate:g}"
        if byte_rate > 0 and bucket.nbytes < nbytes:
            return f"sender '{sender}' is over replay.sender_bytes_per_s = {byte_rate:g} ({nbytes} bytes)"
        bucket.messages -= 1.0 if msg_rate > 0 else 0.0
        bucket.nbytes -= nbytes if byte_rate > 0 else 0
        return None

    @property
    def senders(self) -> int:
        return len(self._buckets)

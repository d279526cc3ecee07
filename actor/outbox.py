"""Actor-side delivery: a bounded outbox of unacknowledged transitions, resent until the replay acks them.

docs/design.md §5: at-least-once on the wire, exactly-once in the table. The replay appends an accepted transition
to its durable log before it acks it and ignores duplicates of (actor, incarnation, seq), so resending is
always safe.

``Outbox`` is the pure bookkeeping (no I/O, testable alone). ``TransitionSender`` wires it to Zenoh for one
actor process::

    sender = TransitionSender(session, keys, actor="3", incarnation=k, outbox_size=cfg.actor.outbox_size,
                              resend_seconds=cfg.actor.resend_seconds)
    seq = sender.send(transition, episode=e, t=t, policy_version=v)   # blocks only while the outbox is full
    sender.flush(timeout=10.0)                                        # before exit: wait for all acks
    sender.close()

The incarnation must change every time the actor process (re)starts (the supervisor passes a new one), so
the replay can drop the dead incarnation's partial episode. Each sender draws a random ``boot`` that rides
every transition: a process started with an incarnation not newer than the last one the replay has seen
for its id is refused by the replay (an ack with ``refused``), and ``send`` / ``flush`` then raise
``IncarnationRefused`` with the replay's one-line reason, instead of having its transitions acknowledged as
duplicates and not stored.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import OrderedDict

import zenoh

from common.errors import Asrse3Error, UsageError
from common.keys import Keys
from common.transition import Transition
from common.transport import DataPublisher, Faults
from common.wire import EpisodeOutcome, WireError, decode_ack, encode_transition


class Outbox:
    """Unacknowledged payloads by sequence number, oldest first, with their last send time.

    A payload is resent one timeout after it was sent, then with exponential backoff (×2 per resend, up to
    ×16). The timeout is ``resend_seconds`` or four times the smoothed ack round trip, whichever is longer
    (TCP's retransmission timer, with Karn's rule: only first sends are timed): when the replay is merely
    slow, resending would only deepen its queue."""

    def __init__(self, capacity: int, resend_seconds: float) -> None:
        if capacity < 1:
            raise UsageError(f"actor.outbox_size must be >= 1, got {capacity}")
        if resend_seconds <= 0:
            raise UsageError(f"actor.resend_seconds must be > 0, got {resend_seconds}")
        self.capacity = capacity
        self.resend_seconds = resend_seconds
        self._items: OrderedDict[int, tuple[bytes, float, int]] = OrderedDict()  # payload, sent, resends
        self.resent = 0
        self.acked = 0
        self.srtt = 0.0

    def __len__(self) -> int:
        return len(self._items)

    @property
    def full(self) -> bool:
        return len(self._items) >= self.capacity

    def add(self, seq: int, payload: bytes, now: float) -> None:
        if self.full:
            raise ValueError(f"outbox is full ({self.capacity} unacknowledged transitions)")
        self._items[seq] = (payload, now, 0)

    def ack(self, seqs: list[int], now: float | None = None) -> int:
        """Forget the acknowledged sequence numbers (timing their round trip when ``now`` is given); returns
        how many were pending."""
        n = 0
        for s in seqs:
            item = self._items.pop(int(s), None)
            if item is None:
                continue
            n += 1
            if now is not None and item[2] == 0:
                rtt = now - item[1]
                self.srtt = rtt if self.srtt == 0.0 else 0.875 * self.srtt + 0.125 * rtt
        self.acked += n
        return n

    @property
    def timeout(self) -> float:
        return max(self.resend_seconds, 4.0 * self.srtt)

    def due(self, now: float) -> list[tuple[int, bytes]]:
        """Payloads whose resend time has come; their send time is reset to ``now``."""
        out = []
        for seq, (payload, sent, resends) in self._items.items():
            if now - sent >= self.timeout * 2 ** min(resends, 4):
                out.append((seq, payload, resends))
        for seq, payload, resends in out:
            self._items[seq] = (payload, now, resends + 1)
        self.resent += len(out)
        return [(seq, payload) for seq, payload, _ in out]

    def pending(self) -> list[int]:
        return list(self._items)


class IncarnationRefused(Asrse3Error):
    """The replay refused this sender process: its incarnation is not newer than the last one seen."""


class TransitionSender:
    """Publishes one actor's transitions with sequence numbers, tracks acks, resends on a timer thread."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        actor: str,
        incarnation: int,
        *,
        outbox_size: int = 1024,
        resend_seconds: float = 2.0,
        compress: bool = False,
        match_timeout: float = 10.0,
        faults: Faults | None = None,
    ) -> None:
        self.actor = actor
        self.incarnation = int(incarnation)
        self.boot = secrets.randbits(52)  # this process, told apart from another with the same incarnation
        self.refused = ""  # the replay's reason, once it refused this process
        self.compress = compress
        self.outbox = Outbox(outbox_size, resend_seconds)
        self.next_seq = 0
        self.bad_acks = 0
        self._cond = threading.Condition()
        self._closed = False
        self._pub = DataPublisher(session, keys.transitions(actor), faults=faults)
        self._acks = session.declare_subscriber(keys.acks(actor), self._on_ack)
        self._pub.wait_matched(match_timeout)
        self._timer = threading.Thread(target=self._resend_loop, name=f"resend-{actor}", daemon=True)
        self._timer.start()

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = decode_ack(sample.payload.to_bytes())
        except WireError:
            self.bad_acks += 1
            return
        if ack.actor != self.actor or ack.incarnation != self.incarnation:
            return
        if ack.boot is not None and ack.boot != self.boot:
            return  # another process given the same incarnation (the replay refuses one of them)
        if ack.refused:
            with self._cond:
                self.refused = ack.refused
                self._cond.notify_all()
            return
        with self._cond:
            self.outbox.ack(ack.seqs.tolist(), time.monotonic())
            self._cond.notify_all()

    def _resend_loop(self) -> None:
        period = self.outbox.resend_seconds / 4.0
        while True:
            with self._cond:
                if self._cond.wait_for(lambda: self._closed, timeout=period):
                    return
                due = [] if self.refused else self.outbox.due(time.monotonic())
            for _, payload in due:
                self._pub.put(payload)

    def send(
        self,
        tr: Transition,
        *,
        episode: int,
        t: int,
        policy_version: int = 0,
        timeout: float | None = None,
        outcome: EpisodeOutcome | None = None,
    ) -> int:
        """Publish one transition; waits while the outbox is full (the replay is behind). Returns its seq.

        ``outcome`` rides the episode's last transition to the replay, which records the episode durably
        when it stores that transition (so the record is as reliable as the data). Call it from one thread
        (the actor loop). ``IncarnationRefused`` once the replay refused this process."""
        with self._cond:
            if not self._cond.wait_for(lambda: self.refused or not self.outbox.full, timeout=timeout):
                raise TimeoutError(
                    f"actor {self.actor}: outbox full for {timeout} s, no acks from the replay"
                )
            self._check_refused()
            seq = self.next_seq
            self.next_seq += 1
        payload = encode_transition(
            tr,
            actor=self.actor,
            incarnation=self.incarnation,
            episode=episode,
            t=t,
            seq=seq,
            policy_version=policy_version,
            compress=self.compress,
            outcome=outcome,
            boot=self.boot,
        )
        with self._cond:
            self.outbox.add(seq, payload, time.monotonic())
        self._pub.put(payload)
        return seq

    @property
    def unacked(self) -> int:
        with self._cond:
            return len(self.outbox)

    def _check_refused(self) -> None:
        if self.refused:
            raise IncarnationRefused(f"actor {self.actor}: {self.refused}")

    def flush(self, timeout: float) -> bool:
        """Wait until every sent transition is acknowledged (True) or ``timeout`` passes (False);
        ``IncarnationRefused`` once the replay refused this process."""
        with self._cond:
            done = self._cond.wait_for(lambda: self.refused or len(self.outbox) == 0, timeout=timeout)
            self._check_refused()
            return bool(done)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._timer.join()
        self._acks.undeclare()
        self._pub.close()

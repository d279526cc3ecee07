"""Per-actor delivery state: which (incarnation, seq) were accepted, so duplicates are ignored (docs/design.md §5).

Actors number their transitions 0, 1, 2, ... per incarnation and resend until acknowledged. For each actor
the replay keeps its newest incarnation, the ``boot`` of the process that sent it (a random number each
sender process draws, so a process restarted with the same ``--incarnation`` is told apart from a resend),
the count ``contiguous`` of sequence numbers accepted without a gap and the accepted ones above it. A message
of an older incarnation is stale (that process is dead); one of the newest incarnation from another process
is ``REUSED`` (its seqs restart below what was seen, so they would pass for duplicates); both are refused,
never acknowledged. A newer incarnation starts the actor afresh.

Only the newest incarnation's state is kept, whatever order messages are accepted in: ``accept`` of an
older incarnation changes nothing, so restoring the logs (expert table first, then self-play) rebuilds the
state that ingest had, and ``merge`` of header snapshots is order-free too.

``begin`` / ``rollback`` / ``commit`` bracket one ingest round: the replay acknowledges a round only once its
records are durable, and a round whose write failed (disk full) is undone so its resends are new again.

The accepted seqs above ``contiguous`` are kept only within ``window`` (default ``WINDOW``) of the newest:
an actor has at most ``actor.outbox_size`` transitions unacknowledged, so a seq that far behind the newest
was acknowledged long ago, and a gap that wide (a replay whose state was lost, or a sender skipping ahead)
would otherwise grow the set, and every segment header's snapshot of it, without bound. When the gap
reaches ``window``, ``contiguous`` moves up to half a window behind the newest seq.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

NEW, DUPLICATE, STALE, NEW_INCARNATION = "new", "duplicate", "stale", "new_incarnation"
REUSED = "reused_incarnation"
WINDOW = 1 << 16  # far above any actor.outbox_size in use (1024 by default)


@dataclass
class _Actor:
    incarnation: int
    contiguous: int = 0
    extra: set[int] = field(default_factory=set)
    boot: int | None = None  # None: a sender that does not say (an older build, or a restored old log)

    def copy(self) -> _Actor:
        return _Actor(self.incarnation, self.contiguous, set(self.extra), self.boot)


class Delivery:
    """The delivery state of every actor id (module docstring)."""

    def __init__(self, window: int = WINDOW) -> None:
        if window < 2:
            raise ValueError(f"delivery window must be >= 2, got {window}")
        self.window = window
        self.actors: dict[str, _Actor] = {}
        self._undo: dict[str, _Actor | None] | None = None  # actor -> its state before the open round

    def classify(self, actor: str, incarnation: int, seq: int, boot: int | None = None) -> str:
        """NEW, DUPLICATE, NEW_INCARNATION, or STALE / REUSED (refused: see the module docstring)."""
        st = self.actors.get(actor)
        if st is None or incarnation > st.incarnation:
            return NEW_INCARNATION
        if incarnation < st.incarnation:
            return STALE
        if boot != st.boot:
            return REUSED
        return DUPLICATE if seq < st.contiguous or seq in st.extra else NEW

    def last_incarnation(self, actor: str) -> int | None:
        """The newest incarnation accepted from ``actor`` (None if none)."""
        st = self.actors.get(actor)
        return None if st is None else st.incarnation

    def accept(self, actor: str, incarnation: int, seq: int, boot: int | None = None) -> None:
        """Record an accepted message; one of an older incarnation than the newest changes nothing."""
        st = self.actors.get(actor)
        if st is not None and incarnation < st.incarnation:
            return
        if self._undo is not None and actor not in self._undo:
            self._undo[actor] = None if st is None else st.copy()
        if st is None or incarnation > st.incarnation:
            st = self.actors[actor] = _Actor(incarnation, boot=boot)
        st.extra.add(seq)
        if seq - st.contiguous >= self.window:
            st.contiguous = seq - self.window // 2
            st.extra = {s for s in st.extra if s >= st.contiguous}
        while st.contiguous in st.extra:
            st.extra.discard(st.contiguous)
            st.contiguous += 1

    def begin(self) -> None:
        """Open a round: what ``accept`` changes until ``commit`` can be undone by ``rollback``."""
        self._undo = {}

    def commit(self) -> None:
        self._undo = None

    def rollback(self) -> None:
        """Undo every ``accept`` since ``begin`` (the round's records did not become durable)."""
        for actor, st in (self._undo or {}).items():
            if st is None:
                self.actors.pop(actor, None)
            else:
                self.actors[actor] = st
        self._undo = None

    def snapshot(self) -> dict[str, Any]:
        """The state as a log header holds it: actor -> [incarnation, contiguous, extra seqs, boot]."""
        if self._undo is not None:
            raise RuntimeError("Delivery.snapshot inside an open round (it would hold seqs not yet durable)")
        return {a: [s.incarnation, s.contiguous, sorted(s.extra), s.boot] for a, s in self.actors.items()}

    def merge(self, snapshot: dict[str, Any]) -> None:
        """Fold in a snapshot (from a log header): newer incarnations win, the same one is united (a header
        of an older build has no boot)."""
        for actor, (incarnation, contiguous, extra, *boot) in snapshot.items():
            st = self.actors.get(actor)
            if st is None or incarnation > st.incarnation:
                self.actors[actor] = _Actor(incarnation, contiguous, set(extra), boot[0] if boot else None)
            elif incarnation == st.incarnation:
                st.extra |= set(extra)
                st.contiguous = max(st.contiguous, contiguous)
                st.extra = {s for s in st.extra if s >= st.contiguous}
                while st.contiguous in st.extra:
                    st.extra.discard(st.contiguous)
                    st.contiguous += 1

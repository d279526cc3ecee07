"""Per-actor delivery state: which (incarnation, seq) were accepted, so duplicates are ignored (docs/design.md §5).

Actors number their transitions 0, 1, 2, ... per incarnation and resend until acknowledged. For each actor
the replay keeps its newest incarnation, the count ``contiguous`` of sequence numbers accepted without a gap
and the accepted ones above it. A message of an older incarnation is stale (that process is dead); one of a
newer incarnation starts the actor afresh.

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
WINDOW = 1 << 16  # far above any actor.outbox_size in use (1024 by default)


@dataclass
class _Actor:
    incarnation: int
    contiguous: int = 0
    extra: set[int] = field(default_factory=set)


class Delivery:
    def __init__(self, window: int = WINDOW) -> None:
        if window < 2:
            raise ValueError(f"delivery window must be >= 2, got {window}")
        self.window = window
        self.actors: dict[str, _Actor] = {}

    def classify(self, actor: str, incarnation: int, seq: int) -> str:
        st = self.actors.get(actor)
        if st is None or incarnation > st.incarnation:
            return NEW_INCARNATION
        if incarnation < st.incarnation:
            return STALE
        return DUPLICATE if seq < st.contiguous or seq in st.extra else NEW

    def accept(self, actor: str, incarnation: int, seq: int) -> None:
        """Record an accepted message (after ``classify`` said NEW or NEW_INCARNATION)."""
        st = self.actors.get(actor)
        if st is None or incarnation > st.incarnation:
            st = self.actors[actor] = _Actor(incarnation)
        st.extra.add(seq)
        if seq - st.contiguous >= self.window:
            st.contiguous = seq - self.window // 2
            st.extra = {s for s in st.extra if s >= st.contiguous}
        while st.contiguous in st.extra:
            st.extra.discard(st.contiguous)
            st.contiguous += 1

    def snapshot(self) -> dict[str, Any]:
        return {a: [s.incarnation, s.contiguous, sorted(s.extra)] for a, s in self.actors.items()}

    def merge(self, snapshot: dict[str, Any]) -> None:
        """Fold in a snapshot (from a log header): newer incarnations win, the same one is united."""
        for actor, (incarnation, contiguous, extra) in snapshot.items():
            st = self.actors.get(actor)
            if st is None or incarnation > st.incarnation:
                self.actors[actor] = _Actor(incarnation, contiguous, set(extra))
            elif incarnation == st.incarnation:
                st.extra |= set(extra)
                st.contiguous = max(st.contiguous, contiguous)
                st.extra = {s for s in st.extra if s >= st.contiguous}
                while st.contiguous in st.extra:
                    st.extra.discard(st.contiguous)
                    st.contiguous += 1

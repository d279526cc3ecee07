"""Per-actor delivery state: which (incarnation, seq) were accepted, so duplicates are ignored (docs/design.md §5).

Actors number their transitions 0, 1, 2, ... per incarnation and resend until acknowledged. For each actor
the replay keeps its newest incarnation, the count ``contiguous`` of sequence numbers accepted without a gap
and the accepted ones above it. A message of an older incarnation is stale (that process is dead); one of a
newer incarnation starts the actor afresh.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

NEW, DUPLICATE, STALE, NEW_INCARNATION = "new", "duplicate", "stale", "new_incarnation"


@dataclass
class _Actor:
    incarnation: int
    contiguous: int = 0
    extra: set[int] = field(default_factory=set)


class Delivery:
    def __init__(self) -> None:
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

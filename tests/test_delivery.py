"""Delivery state: exactly-once classification, and bounded memory whatever seqs a sender skips to."""

from __future__ import annotations

from replay.delivery import DUPLICATE, NEW, NEW_INCARNATION, STALE, Delivery


def test_out_of_order_seqs_are_new_once_then_duplicates():
    d = Delivery(window=64)
    assert d.classify("a", 1, 0) == NEW_INCARNATION
    for seq in (0, 2, 3, 1, 5):
        assert d.classify("a", 1, seq) in (NEW, NEW_INCARNATION)
        d.accept("a", 1, seq)
    assert [d.classify("a", 1, s) for s in range(7)] == [DUPLICATE] * 4 + [NEW, DUPLICATE, NEW]
    assert d.snapshot() == {"a": [1, 4, [5], None]} and d.classify("a", 0, 9) == STALE


def test_a_far_jump_keeps_the_state_bounded():
    d = Delivery(window=64)
    d.accept("a", 1, 0)
    for seq in range(10_000, 20_000, 3):  # a replay that lost its state, or a sender skipping ahead
        d.accept("a", 1, seq)
    incarnation, contiguous, extra, _ = d.snapshot()["a"]
    assert len(extra) <= 64 and 19_999 - contiguous < 64  # 19_999 is the newest
    assert d.classify("a", 1, 19_999) == DUPLICATE and d.classify("a", 1, 19_998) == NEW
    assert d.classify("a", 1, 5) == DUPLICATE  # far behind the newest: acknowledged long ago

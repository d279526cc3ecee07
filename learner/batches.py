"""Batch sources for the learner, each prefetched by a background thread (docs/design.md §5, §6).

- ``ExpertBatches``: uniform, with-replacement batches from an expert dataset held in memory. Batch ``k``
  depends only on (seed, k) (a counter-based stream), so a resumed run draws exactly the batches the
  uninterrupted run would have drawn, however far the prefetcher had run ahead when it stopped.
- ``ReplayBatches``: batches from the replay's ``sample`` queryable over Zenoh; batch ``k`` is asked for in
  the ``pretrain`` phase (expert only) while ``k < pretrain_steps``, in ``selfplay`` after. When the replay
  answers *retry* (not enough data yet, or its samples-per-insert limiter), the thread waits as told.
- ``Prefetcher``: runs ``produce(k)`` for k = start, start+1, … on one thread into a bounded queue; ``get``
  hands the batches out in order.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np

from common.dataset import iter_dataset, scan_dataset
from common.keys import Keys
from common.transition import TransitionBatch
from common.transport import request_batch
from common.wire import BatchMessage, Retry, WireError, WireSpec

log = logging.getLogger(__name__)

T = TypeVar("T")
_IMAGES = ("heightmap", "in_hand", "next_heightmap", "next_in_hand")


class Prefetcher(Generic[T]):
    """``produce(k)`` for k = start, start+1, … on a daemon thread, at most ``depth`` items ahead.

    ``produce`` may return None to mean "nothing this time, ask again for the same k" after checking the
    stop flag (used while the replay is not ready). An exception in ``produce`` is re-raised by ``get``.
    """

    def __init__(self, produce: Callable[[int], T | None], start: int, depth: int, name: str) -> None:
        if depth < 1:
            raise ValueError(f"prefetch depth must be >= 1, got {depth}")
        self._produce = produce
        self._queue: queue.Queue[tuple[int, T | BaseException]] = queue.Queue(depth)
        self.stop_event = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(start,), name=name, daemon=True)
        self._thread.start()

    def _put(self, item: tuple[int, T | BaseException]) -> bool:
        while not self.stop_event.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, k: int) -> None:
        while not self.stop_event.is_set():
            try:
                item = self._produce(k)
            except BaseException as exc:  # handed to the consumer, which re-raises it
                self._put((k, exc))
                return
            if item is None:
                continue
            if not self._put((k, item)):
                return
            k += 1

    def get(self, timeout: float | None = None) -> tuple[int, T] | None:
        """The next (k, item) in order, or None when none arrived within ``timeout`` seconds."""
        try:
            k, item = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        if isinstance(item, BaseException):
            raise item
        return k, item

    def close(self) -> None:
        self.stop_event.set()
        self._thread.join(timeout=10.0)


def _compact(batch: TransitionBatch) -> TransitionBatch:
    """Keep image arrays as float16 where that is exact (the dataset stores them so), halving memory."""
    out = {}
    for f in fields(TransitionBatch):
        arr = getattr(batch, f.name)
        if f.name in _IMAGES:
            half = arr.astype(np.float16)
            if np.array_equal(half.astype(np.float32), arr):
                arr = half
        out[f.name] = arr
    return TransitionBatch(**out)


def load_expert(path: str | Path) -> tuple[dict, TransitionBatch]:
    """Read an expert dataset chunk by chunk into one memory-lean batch (images float16 when exact)."""
    header, parts = scan_dataset(path).header, []
    for _, chunk in iter_dataset(path):
        parts.append(_compact(chunk))
    if not parts:
        raise ValueError(f"expert dataset '{path}' holds no transitions")
    return header, TransitionBatch.concatenate(parts)


def gather(data: TransitionBatch, idx: np.ndarray) -> TransitionBatch:
    """Rows ``idx`` of ``data`` with images as float32 (the learner's input dtype)."""
    rows = data.index(idx)
    for name in _IMAGES:
        setattr(rows, name, getattr(rows, name).astype(np.float32))
    return rows


class ExpertBatches:
    """Deterministic uniform batches from an in-memory dataset: ``batch(k)`` depends only on (seed, k)."""

    def __init__(self, data: TransitionBatch, batch_size: int, seed: int) -> None:
        if len(data) == 0:
            raise ValueError("expert batches need a non-empty dataset")
        if batch_size < 1:
            raise ValueError(f"learner.batch_size must be >= 1, got {batch_size}")
        self.data, self.batch_size, self.seed = data, batch_size, seed

    def indices(self, k: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, k])
        return rng.integers(0, len(self.data), size=self.batch_size)

    def batch(self, k: int) -> TransitionBatch:
        return gather(self.data, self.indices(k))

    def prefetch(self, start: int, depth: int) -> Prefetcher[TransitionBatch]:
        return Prefetcher(self.batch, start, depth, "expert-batches")


class ReplayBatches:
    """Batches from the replay service; counts replies that had to wait (``retries``) or timed out."""

    def __init__(
        self,
        session,  # noqa: ANN001 - zenoh.Session
        keys: Keys,
        spec: WireSpec,
        batch_size: int,
        pretrain_steps: int,
        timeout: float = 5.0,
    ) -> None:
        self.session, self.keys, self.spec = session, keys, spec
        self.batch_size, self.pretrain_steps, self.timeout = batch_size, pretrain_steps, timeout
        self.retries = 0
        self.timeouts = 0
        self.bad_replies = 0
        self.last_retry = ""
        self._stop: threading.Event | None = None

    def phase(self, k: int) -> str:
        return "pretrain" if k < self.pretrain_steps else "selfplay"

    def _wait(self, seconds: float) -> None:
        if self._stop is not None:
            self._stop.wait(seconds)
        else:
            time.sleep(seconds)

    def batch(self, k: int) -> BatchMessage | None:
        """One attempt at batch ``k``; None (after waiting as the replay asked) when there is none yet."""
        try:
            reply = request_batch(
                self.session, self.keys, self.spec, self.batch_size, self.phase(k), self.timeout
            )
        except WireError as exc:
            self.bad_replies += 1
            log.warning("dropping a bad sample reply from the replay: %s", exc)
            self._wait(0.1)
            return None
        if reply is None:
            self.timeouts += 1
            if self.timeouts == 1 or self.timeouts % 10 == 0:
                log.info("no reply from the replay's sample queryable yet (%d timeouts)", self.timeouts)
            self._wait(0.1)
            return None
        if isinstance(reply, Retry):
            self.retries += 1
            self.last_retry = reply.reason
            self._wait(max(reply.after, 0.001))
            return None
        return reply

    def prefetch(self, start: int, depth: int) -> Prefetcher[BatchMessage]:
        prefetcher = Prefetcher(self.batch, start, depth, "replay-batches")
        self._stop = prefetcher.stop_event
        return prefetcher

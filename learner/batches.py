"""Batch sources for the learner, each prefetched by a background thread (docs/design.md §5, §6).

- ``ExpertBatches``: uniform, with-replacement batches from an expert dataset held in memory. Batch ``k``
  depends only on (seed, k) (a counter-based stream), so a resumed run draws exactly the batches the
  uninterrupted run would have drawn, however far the prefetcher had run ahead when it stopped.
- ``ReplayBatches``: batches from the replay's ``sample`` queryable over Zenoh; batch ``k`` is asked for in
  the ``pretrain`` phase (expert only) while ``k < pretrain_steps``, in ``selfplay`` after. When the replay
  answers *retry* (not enough data yet, or its samples-per-insert limiter), the thread waits as told.
- ``Prefetcher``: runs ``produce(k)`` for k = start, start+1, … on one thread into a bounded queue; ``get``
  hands the batches out in order.
- ``request_batch``: one ask of the replay's ``sample`` queryable: a ``wire.BatchMessage``, a ``wire.Retry``
  (replay not ready, rate limited) or None (no reply).
- ``batch_arrays``: a batch checked against the run's schema (names, shapes) and cast to its dtypes
  (float32 images): the arrays the learner turns into its input tensors.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np

from common.dataset import header_spec, iter_dataset, scan_dataset
from common.keys import Keys
from common.schema import TransitionSchema, half_if_close
from common.transition import TransitionBatch
from common.transport import query_once
from common.wire import BatchMessage, Retry, WireError, WireSpec, decode_sample_reply, encode_sample_request

log = logging.getLogger(__name__)

T = TypeVar("T")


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


def _compact(batch: TransitionBatch, schema: TransitionSchema) -> TransitionBatch:
    """Images under the float16 policy (``half_if_close``: exactly what the dataset stored), halving memory."""
    images = {n for n in schema.batch_names if schema.field(n).image}
    return TransitionBatch(**{n: half_if_close(a) if n in images else a for n, a in batch.arrays.items()})


def load_expert(path: str | Path) -> tuple[dict, TransitionBatch]:
    """Read an expert dataset chunk by chunk into one memory-lean batch (images float16 where the file had)."""
    header, parts = scan_dataset(path).header, []
    schema = header_spec(header).schema
    for _, chunk in iter_dataset(path):
        parts.append(_compact(chunk, schema))
    if not parts:
        raise ValueError(f"expert dataset '{path}' holds no transitions")
    return header, TransitionBatch.concatenate(parts)


def gather(data: TransitionBatch, idx: np.ndarray) -> TransitionBatch:
    """Rows ``idx`` of ``data`` with float16 images back in float32 (the learner's input dtype)."""
    rows = data.index(idx)
    return TransitionBatch(
        **{n: a.astype(np.float32) if a.dtype == np.float16 else a for n, a in rows.arrays.items()}
    )


def batch_arrays(batch: TransitionBatch, schema: TransitionSchema) -> dict[str, np.ndarray]:
    """The schema's arrays of ``batch`` in its dtypes (float32 images), by batch name; ``ValueError`` naming
    ``batch.<name>`` when one is missing or misshapen. Values are not checked again here, on the training
    thread: every source checks the schema's bounds where data enters (the wire decoder for replay batches,
    the dataset reader for expert data)."""
    rows = len(batch)
    for name in schema.batch_names:
        if name not in batch.arrays:
            raise ValueError(f"batch.{name} is missing")
        want = schema.batch_shape(name, rows)
        if np.shape(batch.arrays[name]) != want:
            raise ValueError(f"batch.{name}: shape {np.shape(batch.arrays[name])}, expected {want}")
    return schema.cast(batch.arrays)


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


def request_batch(
    session: Any, keys: Keys, spec: WireSpec, batch_size: int, phase: str, timeout: float = 5.0
) -> BatchMessage | Retry | None:
    """Ask the replay for one batch; None when the replay did not answer within ``timeout``."""
    data = query_once(session, keys.sample, encode_sample_request(batch_size, phase), timeout)
    return None if data is None else decode_sample_reply(data, spec)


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

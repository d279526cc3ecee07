"""The replay service: ingest transitions over Zenoh, persist them, acknowledge them, serve sampled batches.

Keys (``common.keys.Keys``): subscribes ``transitions/*``, publishes ``acks/<actor>``, answers the
``sample`` queryable, publishes ``stats/replay/0`` every ``STATS_SECONDS``, holds the liveliness token
``alive/replay/0`` and stops on a ``control`` message ``stop``.

Threads, none of which blocks a Zenoh callback (callbacks only enqueue):
- ingest: drains the transition queue in rounds; each message is validated (``wire.decode_transition``
  against the run's ``WireSpec``), checked against the delivery state (duplicates are re-acked, not stored;
  stale incarnations are refused), appended to the segment log of its table, inserted; at the end of a round
  the logs are fsync'ed and then every accepted or duplicate seq is acknowledged. A bad message is dropped
  with one log line naming its sender and the reason, and counted in ``rejected`` by reason.
- sampler: answers sample requests (``wire.encode_sample_request(batch_size, phase)``) with a batch
  (``wire.decode_sample_reply`` → ``BatchMessage``) pre-packed after the previous reply, or with a
  ``Retry(reason, after)`` while the tables are below ``min_size`` or the rate limiter holds the learner back.
- stats: sizes, totals, insert / sample rates, rejected counts by reason, samples per insert.

Restart: the tables are rebuilt from the segment logs (``<storage>/expert``, never pruned, and
``<storage>/selfplay``, pruned to ``selfplay_capacity`` records) after the expert dataset, so every
acknowledged transition is back exactly once: a record is logged only when its (actor, incarnation, seq) is
new, so records are unique and restore inserts them all; the delivery state is the segment headers'
snapshots plus those records, and the insert counters come back with them. Rejected counts restart at 0.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.config import Config
from common.dataset import iter_dataset, scan_dataset
from common.keys import Keys
from common.transport import QueueQueryable, QueueSubscriber, declare_alive
from common.wire import (
    WireError,
    WireSpec,
    decode_control,
    decode_sample_request,
    decode_transition,
    encode_ack,
    encode_batch,
    encode_retry,
    encode_stats,
)
from replay.delivery import DUPLICATE, NEW_INCARNATION, STALE, Delivery
from replay.ratelimit import RateLimiter
from replay.segment_log import SegmentLog
from replay.storage import EXPERT, SELFPLAY, TABLE_NAMES, ReplayStorage

log = logging.getLogger(__name__)

STATS_SECONDS = 1.0
INGEST_ROUND = 256  # messages per ingest round (one fsync and one ack per actor per round)
RETRY_AFTER = 0.05  # seconds a refused learner is asked to wait


def storage_dir(cfg: Config) -> Path:
    return Path(cfg.replay.storage_dir or Path(cfg.run.out_dir) / cfg.run.name / "replay")


def check_dataset_header(header: dict[str, Any], spec: WireSpec, path: str) -> None:
    """Refuse an expert dataset recorded for another action space or image size."""
    want = {
        "action_space": spec.action_space,
        "heightmap_size": spec.heightmap_size,
        "in_hand_channels": spec.in_hand_channels,
    }
    for key, value in want.items():
        if key in header and header[key] != value:
            raise ValueError(f"expert dataset '{path}': {key} is {header[key]!r}, this run needs {value!r}")


class ReplayService:
    """One replay process's state and threads; ``run()`` blocks until ``stop`` is set."""

    def __init__(self, cfg: Config, session: zenoh.Session, expert_path: str = "", seed: int = 0) -> None:
        self.cfg = cfg
        self.session = session
        self.keys = Keys(cfg.run.name)
        self.spec = WireSpec.from_config(cfg)
        rc = cfg.replay
        expert_path = expert_path or rc.expert_path
        scan = scan_dataset(expert_path) if expert_path else None
        self.storage = ReplayStorage(
            self.spec,
            rc.selfplay_capacity,
            rc.expert_fraction,
            expert_capacity=max(1024, scan.rows if scan else 0),
        )
        self.limiter = RateLimiter(rc.min_size, rc.samples_per_insert, rc.spi_error)
        self.delivery = Delivery()
        self.rng = np.random.default_rng(seed)
        self.stop = threading.Event()
        self.rejected: Counter[str] = Counter()
        self.duplicates = 0
        self.inserted = [0, 0]
        self.samples_served = 0
        self.retries = 0
        self.failure: BaseException | None = None
        root = storage_dir(cfg)
        self.logs = (
            SegmentLog(root / "expert", rc.segment_bytes),
            SegmentLog(root / "selfplay", rc.segment_bytes),
        )
        if scan is not None:
            check_dataset_header(scan.header, self.spec, expert_path)
            n = self.storage.add_expert_batches(batch for _, batch in iter_dataset(expert_path))
            log.info("replay: loaded %d expert transitions from %s", n, expert_path)
        self._restore()
        for lg in self.logs:
            lg.start(self._header())

    # -- restore ----------------------------------------------------------------------------------------
    def _header(self) -> dict[str, Any]:
        return {"delivery": self.delivery.snapshot(), "inserted": list(self.inserted), "time": time.time()}

    def _restore(self) -> None:
        t0 = time.monotonic()
        for code, lg in enumerate(self.logs):
            first = True
            for kind, item in lg.replay():
                if kind == "header":
                    self.delivery.merge(item.get("delivery", {}))
                    if first:
                        self.inserted[code] = int(item.get("inserted", [0, 0])[code])
                        first = False
                    continue
                try:
                    msg = decode_transition(item, self.spec, keep_half=True)
                except WireError as exc:
                    log.warning("replay log %s: skipping an undecodable record: %s", lg.dir, exc)
                    continue
                self._store(msg, item, persist=False)  # records are unique: each was logged once, when new
        self.limiter.restore(self.inserted[SELFPLAY])
        restored = self.storage.sizes()
        if any(lg.records for lg in self.logs):
            log.info(
                "replay: restored %s from %s in %.1f s (inserted so far: %s)",
                restored,
                storage_dir(self.cfg),
                time.monotonic() - t0,
                dict(zip(TABLE_NAMES, self.inserted, strict=True)),
            )

    # -- ingest -----------------------------------------------------------------------------------------
    def _reject(self, sender: str, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        log.warning("replay: dropped a transition from '%s': %s", sender, detail)

    def _store(self, msg: Any, raw: bytes, persist: bool) -> None:
        """Persist (when ingesting) and insert one accepted transition, and record it as delivered."""
        if self.delivery.classify(msg.actor, msg.incarnation, msg.seq) == NEW_INCARNATION:
            self.storage.end_streams(msg.actor, msg.incarnation)
        code = EXPERT if msg.transition.expert else SELFPLAY
        if persist:
            self.logs[code].append(raw)
        self.storage.add(
            msg.transition,
            actor=msg.actor,
            incarnation=msg.incarnation,
            episode=msg.episode,
            t=msg.t,
            policy_version=msg.policy_version,
        )
        self.delivery.accept(msg.actor, msg.incarnation, msg.seq)
        self.inserted[code] += 1
        if code == SELFPLAY:
            self.limiter.insert()

    def ingest(self, items: list[tuple[str, bytes]]) -> dict[tuple[str, int], list[int]]:
        """One ingest round: returns the seqs to acknowledge per (actor, incarnation), logs synced."""
        acks: dict[tuple[str, int], list[int]] = defaultdict(list)
        for key, data in items:
            sender = Keys.last_chunk(key)
            try:
                msg = decode_transition(data, self.spec, keep_half=True)
            except WireError as exc:
                self._reject(sender, "malformed", str(exc))
                continue
            if msg.actor != sender:
                self._reject(
                    sender, "actor_mismatch", f"field 'actor' is {msg.actor!r} but the key names {sender!r}"
                )
                continue
            status = self.delivery.classify(msg.actor, msg.incarnation, msg.seq)
            if status == STALE:
                self._reject(
                    sender, "stale_incarnation", f"incarnation {msg.incarnation} is older than the current"
                )
                continue
            if status == DUPLICATE:
                self.duplicates += 1
            else:
                self._store(msg, data, persist=True)
            acks[(msg.actor, msg.incarnation)].append(msg.seq)
        for lg in self.logs:
            lg.sync()
            if lg.needs_roll:
                lg.start(self._header())
        self.logs[SELFPLAY].prune(self.storage.selfplay.capacity)
        return acks

    def _ingest_loop(self, sub: QueueSubscriber) -> None:
        while not self.stop.is_set():
            first = sub.get(timeout=0.1)
            if first is None:
                continue
            acks = self.ingest([first, *sub.drain(INGEST_ROUND - 1)])
            for (actor, incarnation), seqs in acks.items():
                self.session.put(self.keys.acks(actor), encode_ack(actor, incarnation, seqs))

    # -- sampling ---------------------------------------------------------------------------------------
    def build_batch(self, batch_size: int, phase: str) -> bytes | None:
        sampled = self.storage.sample(batch_size, phase, self.rng)
        if sampled is None:
            return None
        return encode_batch(
            sampled.batch,
            ids=sampled.ids,
            table=sampled.table,
            policy_version=sampled.policy_version,
            phase=phase,
            meta={"sizes": self.storage.sizes()},
            compress=self.cfg.transport.zstd,
        )

    def answer(
        self, payload: bytes, prepacked: dict[tuple[int, str], bytes]
    ) -> tuple[bytes, tuple[int, str] | None]:
        """The reply to one sample request, and the (size, phase) to pre-pack next (None after a retry)."""
        try:
            req = decode_sample_request(payload)
        except WireError as exc:
            self.rejected["bad_sample_request"] += 1
            log.warning("replay: bad sample request: %s", exc)
            return encode_retry(f"bad sample request: {exc}", 1.0), None
        sizes = self.storage.sizes()
        size = sizes["expert"] if req.phase == "pretrain" else sizes["expert"] + sizes["selfplay"]
        reason = self.limiter.check(req.batch_size, req.phase, size)
        ident = (req.batch_size, req.phase)
        reply = None if reason else prepacked.pop(ident, None) or self.build_batch(*ident)
        if reply is None:
            self.retries += 1
            return encode_retry(reason or "no transitions to sample", RETRY_AFTER), None
        self.limiter.sampled(req.batch_size, req.phase)
        self.samples_served += req.batch_size
        return reply, ident

    def _sample_loop(self, queryable: QueueQueryable) -> None:
        prepacked: dict[tuple[int, str], bytes] = {}
        while not self.stop.is_set():
            query = queryable.get(timeout=0.1)
            if query is None:
                continue
            reply, ident = self.answer(QueueQueryable.payload(query), prepacked)
            QueueQueryable.reply(query, reply)
            if ident is not None:
                batch = self.build_batch(*ident)
                if batch is not None:
                    prepacked[ident] = batch

    # -- stats / control --------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        return {
            "sizes": self.storage.sizes(),
            "inserted": dict(zip(TABLE_NAMES, self.inserted, strict=True)),
            "samples": self.samples_served,
            "retries": self.retries,
            "duplicates": self.duplicates,
            "rejected": dict(self.rejected),
            "samples_per_insert": self.limiter.ratio,
            "frames": {t.name: t.frames_live for t in self.storage.tables},
            "log_records": [lg.records for lg in self.logs],
        }

    def _stats_loop(self) -> None:
        key = self.keys.stats("replay", 0)
        last, last_t = (sum(self.inserted), self.samples_served), time.monotonic()
        while not self.stop.wait(STATS_SECONDS):
            now = time.monotonic()
            data = self.stats()
            dt = max(now - last_t, 1e-9)
            data["insert_rate"] = (sum(self.inserted) - last[0]) / dt
            data["sample_rate"] = (self.samples_served - last[1]) / dt
            last, last_t = (sum(self.inserted), self.samples_served), now
            self.session.put(
                key, encode_stats("replay", 0, data), congestion_control=zenoh.CongestionControl.DROP
            )

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            control = decode_control(sample.payload.to_bytes())
        except WireError as exc:
            log.warning("replay: ignored a bad control message: %s", exc)
            return
        if control.command == "stop" and control.target in ("*", "replay"):
            log.info("replay: stop requested")
            self.stop.set()

    # -- lifetime ---------------------------------------------------------------------------------------
    def _guarded(self, loop: Any, *args: Any) -> None:
        """Run a service loop; a bug in one stops the whole service instead of leaving it half alive."""
        try:
            loop(*args)
        except BaseException as exc:
            log.exception("replay: %s failed; stopping", threading.current_thread().name)
            self.failure = exc
            self.stop.set()

    def run(self) -> None:
        """Declare the Zenoh entities, run the threads until ``stop`` is set, then close the logs."""
        sub = QueueSubscriber(self.session, self.keys.transitions_all)
        queryable = QueueQueryable(self.session, self.keys.sample)
        control = self.session.declare_subscriber(self.keys.control, self._on_control)
        token = declare_alive(self.session, self.keys, "replay", 0)
        threads = [
            threading.Thread(target=self._guarded, args=(self._ingest_loop, sub), name="replay-ingest"),
            threading.Thread(target=self._guarded, args=(self._sample_loop, queryable), name="replay-sample"),
            threading.Thread(target=self._guarded, args=(self._stats_loop,), name="replay-stats"),
        ]
        for t in threads:
            t.start()
        log.info("replay: serving run '%s' (sizes %s)", self.cfg.run.name, self.storage.sizes())
        while not self.stop.wait(0.5):
            pass
        for t in threads:
            t.join()
        token.undeclare()
        control.undeclare()
        queryable.close()
        sub.close()
        for lg in self.logs:
            lg.close()
        if self.failure is not None:
            raise RuntimeError("replay: a service thread failed") from self.failure

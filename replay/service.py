"""The replay service: ingest transitions over Zenoh, persist them, acknowledge them, serve sampled batches.

Keys (``common.keys.Keys``): subscribes ``transitions/*``, publishes ``acks/<actor>``, answers the
``sample`` queryable, publishes ``stats/replay/0`` every ``STATS_SECONDS`` (``common.statkeys.ReplayStat``),
holds the liveliness token ``alive/replay/0`` and stops on SIGTERM/SIGINT or a ``control`` message ``stop``
(``common.runtime``). Everything is opened in the constructor on the runtime's ``ExitStack`` (a failure there
closes what was opened) and closed when ``run`` returns.

Threads, none of which blocks a Zenoh callback (callbacks only enqueue):
- ingest: drains the transition queue in rounds; each message is validated (``wire.decode_transition``
  against the run's ``WireSpec``), checked against the delivery state (duplicates are re-acked, not stored;
  an incarnation older than the last one seen for its id, or the same one from another sender process, is
  refused: an ack with ``refused`` tells that process why, naming the last one, and it exits), appended to
  the segment log of its table; at the end of a round the logs are fsync'ed, then the round's new
  transitions are inserted and every accepted or duplicate seq is acknowledged. A round whose write fails
  (disk full) is undone and acknowledges nothing: the replay stays up, says so once in its log and in its
  stats (``storage_error``), and the next round (the actors resend what was not acknowledged) tries again,
  so it resumes by itself once there is space. A bad message is dropped
  with one log line naming its sender and the reason (the first ones of each reason; then a summary line of
  the counts every few seconds, ``common.loglimit``), and counted in ``rejected`` by reason.
- sampler: answers sample requests (``wire.encode_sample_request(batch_size, phase)``) with a batch
  (``wire.decode_sample_reply`` → ``BatchMessage``) pre-packed after the previous reply, or with a
  ``Retry(reason, after)`` while the tables are below ``min_size`` or the rate limiter holds the learner back.
- flow: after every ingest round and every answer the two-sided rate limiter (``replay.ratelimit``) decides
  whether the self-play actors must hold; ``common.flow.FlowPublisher`` puts hold / go on ``flow`` when that
  changes and refreshes it with the stats.
- stats: sizes, totals, insert / sample rates, rejected counts by reason, the measured samples per insert
  with its band, how long the learner was refused and the actors held, the episode records written, the
  segment-log damage found at restore (stretches skipped, torn tails, missing segment files, per table).

Episode records: the last transition of a self-play episode carries its ``EpisodeOutcome``; when that
transition is first stored, its row goes to ``RunDir.episodes`` (``common.episodes.EpisodeLog``) — written
before the segment-log record and fsync'ed before the ack, so an acknowledged episode is always recorded,
and skipped when its (actor, incarnation, episode) is already there, so a resend never records it twice.

Restart: the tables are rebuilt from the segment logs (``<storage>/expert``, never pruned, and
``<storage>/selfplay``, pruned to ``selfplay_capacity`` records) after the expert dataset, so every
acknowledged transition is back exactly once: a record is logged only when its (actor, incarnation, seq) is
new, so records are unique and restore inserts them all; the delivery state is the segment headers'
snapshots plus those records, each actor's newest incarnation only (``replay.delivery``: the expert log is
read before the self-play one, so an older incarnation's rows must not advance a newer one's state), and
the insert counters come back with them. Rejected counts restart at 0. One replay per storage folder: a
second one refuses to start (``replay.lock``).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from common.config import Config
from common.dataset import DatasetError, iter_dataset, scan_dataset
from common.episodes import EpisodeLog, EpisodeRecord
from common.flow import FlowPublisher
from common.keys import Keys
from common.loglimit import RefusalLog
from common.rundir import RunDir
from common.runtime import RoleRuntime, RunOutcome, Service, Stop
from common.statkeys import LearnerStat, ReplayStat
from common.transport import LatestSubscriber, QueueQueryable, QueueSubscriber
from common.wire import (
    TransitionMessage,
    WireError,
    WireSpec,
    decode_sample_request,
    decode_stats,
    decode_transition,
    encode_ack,
    encode_batch,
    encode_retry,
)
from replay.admission import Admission
from replay.delivery import DUPLICATE, NEW_INCARNATION, REUSED, STALE, Delivery
from replay.lock import StorageLock
from replay.ratelimit import RateLimiter
from replay.segment_log import SegmentLog
from replay.senders import SenderChecks, expert_ids
from replay.storage import EXPERT, SELFPLAY, TABLE_NAMES, ReplayStorage

log = logging.getLogger(__name__)

STATS_SECONDS = 1.0
INGEST_ROUND = 256  # messages per ingest round (one fsync and one ack per actor per round)
RETRY_AFTER = 0.05  # seconds a refused learner is asked to wait
STALE_REASON = "stale_incarnation"  # the rejected-count reason of a STALE transition
ACTIVE_SECONDS = 5.0  # an actor that inserted this recently may have one env step in flight (flow control)
FINAL_DRAIN_SECONDS = 2.0  # longest the ingest goes on after a stop, while transitions still arrive


def check_dataset_header(header: dict[str, Any], spec: WireSpec, path: str, task: str) -> None:
    """Refuse an expert dataset recorded for another task, action space or image size."""
    want = {
        "task": task,
        "action_space": spec.action_space,
        "heightmap_size": spec.heightmap_size,
        "in_hand_channels": spec.in_hand_channels,
    }
    for key, value in want.items():
        if key in header and header[key] != value:
            raise DatasetError(f"expert dataset '{path}': {key} is {header[key]!r}, this run needs {value!r}")


@dataclass
class Round:
    """What one ingest round answers: seqs to acknowledge per sender process (actor, incarnation, boot),
    and the refused sender processes -> the reason they are told."""

    acks: dict[tuple[str, int, int | None], list[int]] = field(default_factory=dict)
    refused: dict[tuple[str, int, int | None], str] = field(default_factory=dict)


def _oserror(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno or 0, "")
    return f"{exc.strerror or exc}{f' ({name})' if name else ''}"


class ReplayService(Service):
    """One replay process's state and threads; ``run()`` blocks until stopped and returns a summary."""

    def __init__(
        self,
        cfg: Config,
        session: zenoh.Session | None = None,
        expert_path: str = "",
        seed: int = 0,
        *,
        run_dir: RunDir | None = None,
        stop: Stop | None = None,
    ) -> None:
        self.cfg = cfg
        self.spec = WireSpec.from_config(cfg)
        run_dir = run_dir or RunDir.for_config(cfg)
        self.storage_dir = run_dir.replay_storage(cfg)
        rc = cfg.replay
        expert_path = expert_path or rc.expert_path
        scan = scan_dataset(expert_path) if expert_path else None
        if scan is not None:
            check_dataset_header(scan.header, self.spec, expert_path, cfg.env.task)
        self.storage = ReplayStorage(
            self.spec,
            rc.selfplay_capacity,
            rc.expert_fraction,
            expert_capacity=max(1024, scan.rows if scan else 0),
            stalled_priority=rc.stalled_priority,
        )
        self.limiter = RateLimiter.from_config(rc, cfg.learner.batch_size)
        self._flow_lock = threading.Lock()
        self._last_insert: dict[str, float] = {}  # self-play actor -> monotonic time of its last insert
        self.admission = Admission(rc.sender_messages_per_s, rc.sender_bytes_per_s, rc.sender_burst_seconds)
        self.senders = SenderChecks(expert_ids(rc.expert_actors, cfg.transport.security.enabled))
        self.delivery = Delivery()
        self.rng = np.random.default_rng(seed)
        self.rejected: Counter[str] = Counter()
        self.refusals = RefusalLog(log, "replay: dropped transitions")
        self.duplicates = 0
        self.inserted = [0, 0]
        self.samples_served = 0
        self.retries = 0
        self.storage_error = ""  # why the last round's write failed; "" once writes succeed
        self.write_failures = 0
        self.failure: BaseException | None = None
        with contextlib.ExitStack() as files:
            files.enter_context(contextlib.closing(StorageLock(self.storage_dir)))
            self.logs = tuple(
                files.enter_context(contextlib.closing(SegmentLog(self.storage_dir / name, rc.segment_bytes)))
                for name in TABLE_NAMES
            )
            self.episodes = files.enter_context(contextlib.closing(EpisodeLog(run_dir.episodes)))
            if scan is not None:
                batches = (batch for _, batch in iter_dataset(expert_path, self.spec))
                n = self.storage.add_expert_batches(batches)
                log.info("loaded %d expert transitions from %s", n, expert_path)
            self._restore()
            self._open_logs()
            self._open_runtime(cfg, session, stop, files.pop_all())

    def _open_runtime(
        self, cfg: Config, session: zenoh.Session | None, stop: Stop | None, files: contextlib.ExitStack
    ) -> None:
        """The Zenoh side; the segment logs (``files``) close with it, and with it if it fails."""
        try:
            self.runtime = RoleRuntime(cfg, "replay", 0, stop=stop, session=session)
        except BaseException:
            files.close()
            raise
        rt = self.runtime
        rt.stack.enter_context(files)
        self.session, self.keys = rt.session, rt.keys
        with rt.guard():
            self.transitions = rt.enter(QueueSubscriber(rt.session, rt.keys.transitions_all))
            self.learner_stats = rt.enter(LatestSubscriber(rt.session, rt.keys.stats("learner", 0)))
            self.queryable = rt.enter(QueueQueryable(rt.session, rt.keys.sample))
            self.flow = rt.enter(FlowPublisher(rt.session, rt.keys))
            rt.announce()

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
                # records are unique (each was logged once, when new): every one is inserted, and an older
                # incarnation's leaves the newer one's delivery state as it is (Delivery.accept)
                new = self.delivery.classify(msg.actor, msg.incarnation, msg.seq, msg.boot) == NEW_INCARNATION
                self._insert(msg, new, live=False)
                # a stored row's version was issued by the learner: a continued run's actors, on the resumed
                # learner's next versions, are not deferred until its first stats reach this replay
                self.senders.learner_reported(msg.policy_version)
        for actor in list(self.delivery.actors):  # rows of older incarnations restored after newer ones
            self.storage.end_streams(actor, self.delivery.last_incarnation(actor))
        self.limiter.restore(self.inserted[SELFPLAY])
        restored = self.storage.sizes()
        if any(lg.records for lg in self.logs):
            log.info(
                "replay: restored %s from %s in %.1f s (inserted so far: %s)",
                restored,
                self.storage_dir,
                time.monotonic() - t0,
                dict(zip(TABLE_NAMES, self.inserted, strict=True)),
            )

    def _open_logs(self) -> bool:
        """Start a segment in every log that has none open (at start, and after a failed write); False if
        the storage folder does not take it (the failure is noted as a failed write)."""
        return all(self._start_segment(lg) for lg in self.logs if not lg.is_open)

    def _start_segment(self, lg: SegmentLog) -> bool:
        """Start a segment in ``lg`` with a durable header; False (nothing left of it) if that fails."""
        try:
            lg.start(self._header())
            lg.sync()
        except OSError as exc:
            lg.abort()
            self._write_failed(exc)
            return False
        return True

    # -- ingest -----------------------------------------------------------------------------------------
    def _reject(self, sender: str, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self.refusals.warn(
            reason, "replay: dropped a transition from '%s': %s", sender, detail, sender=sender
        )

    def _refuse(self, msg: TransitionMessage, status: str, refused: dict) -> None:
        """Drop a transition of an incarnation that is not the newest of its id (or is it, from another
        process), and note the refusal its sender process is sent."""
        last = self.delivery.last_incarnation(msg.actor)
        other = ", from another process" if status == REUSED else ""
        detail = (
            f"incarnation {msg.incarnation} is not newer than the last one seen for this id ({last}{other}); "
            "start the actor with a larger --incarnation or with --incarnation auto"
        )
        self._reject(msg.actor, STALE_REASON if status == STALE else status, detail)
        refused[(msg.actor, msg.incarnation, msg.boot)] = f"the replay refused it: {detail}"

    def _insert(self, msg: TransitionMessage, new_incarnation: bool, live: bool) -> None:
        """Insert one durable transition into its table and record it as delivered."""
        if new_incarnation:
            self.storage.end_streams(msg.actor, msg.incarnation)
        code = EXPERT if msg.transition.expert else SELFPLAY
        self.storage.add(
            msg.transition,
            actor=msg.actor,
            incarnation=msg.incarnation,
            episode=msg.episode,
            t=msg.t,
            policy_version=msg.policy_version,
        )
        self.delivery.accept(msg.actor, msg.incarnation, msg.seq, msg.boot)
        self.inserted[code] += 1
        if code == SELFPLAY:
            self.limiter.insert()
            if live:
                self._last_insert[msg.actor] = time.monotonic()

    def _record_episode(self, msg: TransitionMessage) -> None:
        """The durable row of the self-play episode that ``msg`` (its last transition) ends."""
        out = msg.outcome
        record = EpisodeRecord(
            actor=msg.actor,
            incarnation=msg.incarnation,
            episode=msg.episode,
            policy_version=msg.policy_version,
            learner_step=out.learner_step,
            reward=float(msg.transition.reward),
            length=msg.t + 1,
            success=out.success,
            invalid_reason=out.invalid_reason,
            time=time.time(),
        )
        self.episodes.append([record])
        self.episodes.flush()  # to the OS before the segment-log record: a crash cannot keep one without the other

    def _update_flow(self) -> None:
        """Tell the actors to hold or go, as the rate limiter says now (from the ingest and sample threads)."""
        sizes = self.storage.sizes()
        with self._flow_lock:
            now = time.monotonic()
            active = sum(now - t < ACTIVE_SECONDS for t in list(self._last_insert.values()))
            state = self.limiter.flow(sizes["expert"] + sizes["selfplay"], now, pending=active)
            lim = self.limiter
            self.flow.update(state, lim.inserts, lim.samples, lim.ratio, now)

    def _vetted(self, msg: TransitionMessage, refused: dict) -> bool:
        """False when ``msg`` claims more than its sender was issued (``replay.senders``): counted, logged,
        and, when the verdict is final, its sender process is refused; a new self-play row is also charged
        to its sender's fair share."""
        self._poll_learner()
        verdict = self.senders.verdict(msg)
        duplicate = self.delivery.classify(msg.actor, msg.incarnation, msg.seq, msg.boot) == DUPLICATE
        if verdict is None and not duplicate and not msg.transition.expert:
            verdict = self.senders.fair_share(msg.actor, time.monotonic())
        if verdict is None:
            return True
        self._reject(msg.actor, verdict.reason, verdict.detail)
        if verdict.final:
            refused[(msg.actor, msg.incarnation, msg.boot)] = f"the replay refused it: {verdict.detail}"
        return False

    def _poll_learner(self) -> None:
        """Take the learner's newest reported weights version (its stats), the bound of policy versions."""
        data = self.learner_stats.take()
        if data is None:
            return
        try:
            st = decode_stats(data)
        except WireError:
            return
        version = st.data.get(LearnerStat.VERSION)
        whole = isinstance(version, int) and not isinstance(version, bool)
        if st.role == "learner" and whole and version >= 0:
            self.senders.learner_reported(version)

    def _classify_round(self, items: list[tuple[str, bytes]], new: list, acks: dict, refused: dict) -> None:
        """Validate and classify one round's messages: the new ones go to ``new`` (accepted tentatively),
        the seqs to acknowledge to ``acks``, the refused sender processes to ``refused``."""
        for key, data in items:
            sender = Keys.last_chunk(key)
            refusal = self.admission.admit(sender, len(data))
            if refusal:
                self._reject(sender, "rate_limited", refusal)
                continue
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
            if not self._vetted(msg, refused):
                continue
            status = self.delivery.classify(msg.actor, msg.incarnation, msg.seq, msg.boot)
            if status in (STALE, REUSED):
                self._refuse(msg, status, refused)
                continue
            if status == DUPLICATE:
                self.duplicates += 1
            else:
                self.delivery.accept(msg.actor, msg.incarnation, msg.seq, msg.boot)
                new.append((msg, data, status == NEW_INCARNATION))
            acks[(msg.actor, msg.incarnation, msg.boot)].append(msg.seq)

    def _persist(self, new: list[tuple[TransitionMessage, bytes, bool]]) -> bool:
        """Append the round's new transitions (and episode records) and fsync; False (and every log cut
        back to its last durable byte) if the storage folder refused a write."""
        try:
            for msg, raw, _ in new:
                code = EXPERT if msg.transition.expert else SELFPLAY
                if code == SELFPLAY and msg.outcome is not None:
                    self._record_episode(msg)
                self.logs[code].append(raw)
            self.episodes.sync()
            for lg in self.logs:
                lg.sync()
        except OSError as exc:
            for lg in self.logs:
                lg.abort()
            self._write_failed(exc)
            return False
        return True

    def _write_failed(self, exc: OSError) -> None:
        reason = _oserror(exc)
        if not self.storage_error:
            log.error(
                "replay: cannot write to %s: %s; acknowledging nothing until a write succeeds (the actors "
                "keep their transitions and resend them), retried with every ingest round",
                self.storage_dir,
                reason,
            )
        self.storage_error = reason
        self.write_failures += 1

    def ingest(self, items: list[tuple[str, bytes]]) -> Round:
        """One ingest round: the seqs to acknowledge (all durable: logs synced) and the refusals to send.
        A round whose write fails is undone and acknowledges nothing (module docstring)."""
        acks: dict[tuple[str, int, int | None], list[int]] = defaultdict(list)
        refused: dict[tuple[str, int, int | None], str] = {}
        new: list[tuple[TransitionMessage, bytes, bool]] = []
        opened = self._open_logs()
        self.delivery.begin()
        self._classify_round(items, new, acks, refused)
        if not (opened and self._persist(new)):
            self.delivery.rollback()
            return Round({}, refused)
        self.delivery.commit()
        if self.storage_error:
            log.warning("replay: %s takes writes again; acknowledging again", self.storage_dir)
            self.storage_error = ""
        for msg, _, new_incarnation in new:
            self._insert(msg, new_incarnation, live=True)
        for lg in self.logs:  # a roll that fails: this round is durable already, the next one starts it
            if lg.needs_roll:
                self._start_segment(lg)
        self.logs[SELFPLAY].prune(self.storage.selfplay.capacity)
        return Round(dict(acks), refused)

    def _ingest_round(self, first: tuple[str, bytes], sub: QueueSubscriber) -> None:
        answer = self.ingest([first, *sub.drain(INGEST_ROUND - 1)])
        for (actor, incarnation, boot), seqs in answer.acks.items():
            self.session.put(self.keys.acks(actor), encode_ack(actor, incarnation, seqs, boot=boot))
        for (actor, incarnation, boot), reason in answer.refused.items():
            self.session.put(self.keys.acks(actor), encode_ack(actor, incarnation, [], reason, boot))
        self._update_flow()

    def _ingest_loop(self, sub: QueueSubscriber) -> None:
        while not self.stop.is_set():
            first = sub.get(timeout=0.1)
            if first is not None:
                self._ingest_round(first, sub)
        # Stopping: what is already on its way is still stored and acknowledged (for at most FINAL_DRAIN
        # seconds), so actors stopped at the same moment can flush their outboxes instead of resending later.
        deadline = time.monotonic() + FINAL_DRAIN_SECONDS
        while time.monotonic() < deadline and (first := sub.get(timeout=0.5)) is not None:
            self._ingest_round(first, sub)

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
            self.refusals.warn("bad_sample_request", "replay: bad sample request: %s", exc)
            return encode_retry(f"bad sample request: {exc}", 1.0), None
        sizes = self.storage.sizes()
        size = sizes["expert"] if req.phase == "pretrain" else sizes["expert"] + sizes["selfplay"]
        reason = self.limiter.check(req.batch_size, req.phase, size, time.monotonic())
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
            self._update_flow()
            if ident is not None:
                batch = self.build_batch(*ident)
                if batch is not None:
                    prepacked[ident] = batch

    # -- stats / control --------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        learner_wait, actor_hold = self.limiter.waits(time.monotonic())
        return {
            ReplayStat.SIZES: self.storage.sizes(),
            ReplayStat.INSERTED: dict(zip(TABLE_NAMES, self.inserted, strict=True)),
            ReplayStat.SAMPLES: self.samples_served,
            ReplayStat.RETRIES: self.retries,
            ReplayStat.DUPLICATES: self.duplicates,
            ReplayStat.REJECTED: dict(self.rejected),
            ReplayStat.SAMPLES_PER_INSERT: self.limiter.measured,
            ReplayStat.SPI_BAND: [self.limiter.limits.lower, self.limiter.limits.upper],
            ReplayStat.LEARNER_WAIT_S: learner_wait,
            ReplayStat.ACTOR_HOLD_S: actor_hold,
            ReplayStat.FLOW: self.flow.state,
            ReplayStat.EPISODES: len(self.episodes),
            ReplayStat.FRAMES: {t.name: t.frames_live for t in self.storage.tables},
            ReplayStat.STALLED_SHARE: self.storage.stalled_share(),
            ReplayStat.LOG_RECORDS: [lg.records for lg in self.logs],
            ReplayStat.LOG_DAMAGE: self._per_log(lambda lg: len(lg.damage)),
            ReplayStat.LOG_TORN: self._per_log(lambda lg: lg.cut),
            ReplayStat.LOG_MISSING: self._per_log(lambda lg: len(lg.missing)),
            ReplayStat.STORAGE_ERROR: self.storage_error,
            ReplayStat.WRITE_FAILURES: self.write_failures,
        }

    def _per_log(self, count: Callable[[SegmentLog], int]) -> dict[str, int]:
        return {name: count(lg) for name, lg in zip(TABLE_NAMES, self.logs, strict=True)}

    def _stats_loop(self) -> None:
        last, last_t = (sum(self.inserted), self.samples_served), time.monotonic()
        while not self.stop.wait(STATS_SECONDS):
            now = time.monotonic()
            data = self.stats()
            dt = max(now - last_t, 1e-9)
            data[ReplayStat.INSERT_RATE] = (sum(self.inserted) - last[0]) / dt
            data[ReplayStat.SAMPLE_RATE] = (self.samples_served - last[1]) / dt
            last, last_t = (sum(self.inserted), self.samples_served), now
            self.runtime.publish_stats(data)
            self._update_flow()  # also the refresh of an unchanged state
            self.refusals.flush()

    # -- lifetime ---------------------------------------------------------------------------------------
    def _guarded(self, loop: Callable[..., None], *args: Any) -> None:
        """Run a service loop; a bug in one stops the whole service instead of leaving it half alive."""
        try:
            loop(*args)
        except BaseException as exc:
            log.exception("%s failed; stopping", threading.current_thread().name)
            self.failure = exc
            self.stop.request(RunOutcome.FAILED, f"{threading.current_thread().name} failed")

    def run(self) -> dict[str, Any]:
        """Run the ingest, sample and stats threads until stopped, close everything; the summary (stats and
        ``outcome``). A failed thread is re-raised after the teardown."""
        threads = [
            threading.Thread(
                target=self._guarded, args=(self._ingest_loop, self.transitions), name="replay-ingest"
            ),
            threading.Thread(
                target=self._guarded, args=(self._sample_loop, self.queryable), name="replay-sample"
            ),
            threading.Thread(target=self._guarded, args=(self._stats_loop,), name="replay-stats"),
        ]
        with self:
            for t in threads:
                t.start()
            log.info("serving run '%s' (sizes %s)", self.cfg.run.name, self.storage.sizes())
            while not self.stop.wait(0.5):
                pass
            for t in threads:
                t.join()
        self.refusals.flush(force=True)
        if self.failure is not None:
            raise RuntimeError("replay: a service thread failed") from self.failure
        return {"outcome": self.runtime.outcome(finished=False), **self.stats()}

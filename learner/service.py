"""The learner service (docs/design.md §6): train on batches sampled by the replay, publish weights, checkpoint.

One loop in the main thread: take the next prefetched batch (``ReplayBatches``: ``pretrain`` phase for the
first ``learner.pretrain_steps`` steps, ``selfplay`` after; a *retry* reply from the replay's rate limiter
makes the prefetch thread wait, so the learner slows instead of oversampling), ``Agent.update``, and

- every ``learner.weights_every`` steps (the target update happens at the same steps with the default
  config), and at the step pretraining ends, snapshot the online weights and hand them to the weights
  thread, which encodes the wire ``weights`` message (version, step, arch, phase, tensors, checksum),
  publishes it on ``weights`` and keeps it to answer ``weights/latest``; versions only ever grow,
  across restarts too (``learner.versions``). Actors play only with ``selfplay``-phase weights, so self-play starts with the
  first snapshot after pretraining (logged as "first self-play weights: version V at step S");
- every ``learner.checkpoint_seconds`` write ``<run dir>/learner.ckpt`` atomically (also at the step pretraining
  ends and at the end);
- every ``STATS_SECONDS`` publish ``stats/learner/0``: loss terms, TD error, steps/s, samples/s, policy lag
  (newest published version − the policy version of the self-play rows in the batch), replay retries;
- log the loss terms and TD error to Rerun (``common.viz``; asynchronous, so it does not slow the loop);
- before every step, choose torch's thread count (``learner.optim``, ``learner.threads`` 0): every core in
  pretraining and while the replay's ``flow`` holds the actors, the cores the actors leave while they play.

Each step is ``learner.training.Trainer.train_step`` (the one pretraining uses); the cadences (stats,
checkpoint, weights) are ``common.runtime.Periodic`` timers declared once, in the constructor. It holds the
liveliness token ``alive/learner/0`` and stops on SIGINT/SIGTERM (``common.runtime``), on a ``control``
message ``stop`` (target ``*``, ``learner`` or ``learner/0``), or after ``learner.total_steps`` when that is
positive (outcome ``finished``); ``pause`` / ``resume`` control messages hold and release training (weights
stay served).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from common.actions import grid_from_config
from common.config import Config
from common.flow import FlowGate
from common.keys import Keys
from common.rundir import RunDir
from common.runtime import Periodic, RoleRuntime, Service, Stop
from common.statkeys import LearnerStat
from common.transport import DataPublisher, QueueQueryable
from common.viz import Viz
from common.wire import SELFPLAY_TABLE, BatchMessage, WireSpec, encode_weights
from learner.algorithms import make_agent
from learner.batches import Prefetcher, ReplayBatches
from learner.checkpoint import load_checkpoint, refuse_unreadable, restore_rng, save_checkpoint
from learner.optim import apply_threads
from learner.probe import Probe
from learner.training import Trainer, configure_torch
from learner.versions import VersionCounter, run_identity

log = logging.getLogger(__name__)

STATS_SECONDS = 1.0


class WeightsServer:
    """Thread that encodes and publishes weight snapshots and answers ``weights/latest`` with the newest."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, arch: str, compress: bool, bf16: bool = False
    ) -> None:
        self.arch, self.compress, self.bf16 = arch, compress, bf16  # bf16: half-size tensors (wire.pack_bf16)
        self.run = ""  # the learner's run identity the messages carry (set by the service)
        self._pub = DataPublisher(session, keys.weights, block=True)
        self._queryable = QueueQueryable(session, keys.weights_latest)
        self._pending: tuple[int, int, str, dict[str, np.ndarray]] | None = None
        self._waiting: list[zenoh.Query] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.latest: bytes | None = None
        self.latest_version = 0
        self.published = 0
        self.served = 0
        self._thread = threading.Thread(target=self._run, name="learner-weights", daemon=True)
        self._thread.start()

    def submit(self, version: int, step: int, phase: str, tensors: dict[str, np.ndarray]) -> None:
        """Queue a snapshot taken in ``phase``; a snapshot not yet encoded is replaced by the newer one."""
        with self._lock:
            self._pending = (version, step, phase, tensors)

    def _encode_pending(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return
        version, step, phase, tensors = pending
        data = encode_weights(
            version, step, self.arch, tensors, self.compress, phase, bf16=self.bf16, run=self.run
        )
        self._pub.put(data)
        self.latest, self.latest_version = data, version
        self.published += 1
        for query in self._waiting:
            QueueQueryable.reply(query, data)
            self.served += 1
        self._waiting.clear()

    def _answer(self, query: zenoh.Query) -> None:
        if self.latest is None:
            self._waiting.append(query)  # answered as soon as the first weights are encoded
            return
        QueueQueryable.reply(query, self.latest)
        self.served += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            self._encode_pending()
            query = self._queryable.get(timeout=0.02)
            if query is not None:
                self._answer(query)
        self._encode_pending()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30.0)
        self._queryable.close()
        self._pub.close()


class LearnerService(Service):
    """The learner process: agent, weights server and runtime, opened in the constructor (a failure there
    closes what was opened); ``run()`` trains until stopped, closes everything and returns a summary."""

    def __init__(
        self,
        cfg: Config,
        run_dir: RunDir | str | Path,
        resume: str | Path | None = None,
        session: zenoh.Session | None = None,
        stop: Stop | None = None,
    ) -> None:
        configure_torch(cfg)
        self.threads = torch.get_num_threads()  # set again before every step (``apply_threads``)
        self.cfg, lc = cfg, cfg.learner
        self.run_dir = (run_dir if isinstance(run_dir, RunDir) else RunDir(run_dir)).create()
        self.checkpoint_path = self.run_dir.checkpoint
        refuse_unreadable(self.checkpoint_path, resume)  # never overwrite a checkpoint that cannot be read
        self.spec = WireSpec.from_config(cfg)
        self.agent = make_agent(cfg)
        self.version = 0
        self.published_phase = ""  # phase of the last weights published by this process
        self.trainer = Trainer(self.agent, self.checkpoint, lc.checkpoint_seconds)
        if resume:
            self._resume(resume)
        # versions continue above every version this run folder ever published (learner.versions)
        self.versions = VersionCounter(self.run_dir.root, floor=self.version)
        self.version = self.versions.value
        self.policy_lag = 0.0
        self.runtime = RoleRuntime(cfg, "learner", 0, stop=stop, session=session)
        rt = self.runtime
        with rt.guard():
            self.viz = rt.enter(Viz(cfg.viz, cfg.run.name, "learner", grid=grid_from_config(cfg.env)))
            self.probe = Probe(cfg, self.agent, self.viz)  # a fixed expert state's Q-maps in Rerun
            self.source = ReplayBatches(
                rt.session, rt.keys, self.spec, lc.batch_size, lc.pretrain_steps, timeout=5.0
            )
            # actors run the chain in the learner's autocast: bf16 weights suffice when that is bf16
            bf16 = self.agent.amp is torch.bfloat16
            self.weights = rt.enter(
                WeightsServer(rt.session, rt.keys, self.agent.arch, cfg.transport.zstd, bf16)
            )
            self.weights.run = run_identity(self.run_dir.root, cfg.run.name)
            # the replay's hold/go to the actors: held actors leave their cores to the learner
            self.flow = rt.enter(FlowGate(rt.session, rt.keys, "learner"))
            rt.announce()
        self.stats_timer = Periodic(STATS_SECONDS)
        self.stats_phase = ""  # the phase of the last stats: a new phase is published at once
        self.weights_timer = Periodic(lc.weights_every, clock=lambda: self.agent.step)

    def _resume(self, path: str | Path) -> None:
        ckpt = load_checkpoint(path, self.cfg, self.agent.device)
        self.agent.load_state_dict(ckpt.agent)
        restore_rng(ckpt.rng)
        self.version = int(ckpt.counters.get("version", 0))
        self.trainer.samples = int(ckpt.counters.get("samples", 0))
        log.info("resumed from %s at step %d, weights version %d", path, self.agent.step, self.version)

    @property
    def phase(self) -> str:
        return "pretrain" if self.agent.step < self.cfg.learner.pretrain_steps else "selfplay"

    @property
    def paused(self) -> bool:
        return self.runtime.control.paused

    def _counters(self) -> dict[str, Any]:
        return {
            "step": self.agent.step,
            "version": self.version,
            "samples": self.trainer.samples,
            "phase": self.phase,
        }

    def checkpoint(self) -> Path:
        return save_checkpoint(self.checkpoint_path, self.cfg, self.agent.state_dict(), self._counters())

    def _publish_weights(self) -> None:
        self.version = self.versions.next()  # persisted first: never reused, even after a crash
        phase = self.phase
        if phase == "selfplay" and self.published_phase != "selfplay":
            log.info("first self-play weights: version %d at step %d", self.version, self.agent.step)
        self.published_phase = phase
        self.weights.submit(self.version, self.agent.step, phase, self.agent.weights())

    def _track(self, reply: BatchMessage) -> None:
        selfplay = reply.table == SELFPLAY_TABLE
        if selfplay.any():
            self.policy_lag = float(self.version - reply.policy_version[selfplay].mean())

    def _stats(self, steps_per_s: float) -> dict[str, Any]:
        source, weights = self.source, self.weights
        data: dict[str, Any] = {k: float(v) for k, v in self.trainer.metrics.items()}
        return data | {
            LearnerStat.STEP: self.agent.step,
            LearnerStat.VERSION: self.version,
            LearnerStat.PHASE: self.phase,
            LearnerStat.PRETRAIN_STEPS: self.cfg.learner.pretrain_steps,
            LearnerStat.PAUSED: self.paused,
            LearnerStat.STEPS_PER_S: steps_per_s,
            LearnerStat.SAMPLES_PER_S: steps_per_s * self.cfg.learner.batch_size,
            LearnerStat.POLICY_LAG: self.policy_lag,
            LearnerStat.REPLAY_RETRIES: source.retries,
            LearnerStat.REPLAY_LAST_RETRY: source.last_retry,
            LearnerStat.REPLAY_TIMEOUTS: source.timeouts,
            LearnerStat.WEIGHTS_PUBLISHED: weights.published,
            LearnerStat.WEIGHTS_SERVED: weights.served,
        }

    def _log_viz(self) -> None:
        m = self.trainer.metrics
        values = {f"learner/loss/{k.removeprefix('loss_')}": v for k, v in m.items() if k.startswith("loss_")}
        values["learner/loss/total"] = m["loss"]
        if "td_error" in m:
            values["learner/td_error"] = m["td_error"]
        self.viz.log_curves(values, self.agent.step)

    def _finished(self) -> bool:
        total = self.cfg.learner.total_steps
        return total > 0 and self.agent.step >= total

    def _publish_stats(self, window: list[float]) -> None:
        """Stats with the step rate since the last stats (``window``: [step, time], updated in place)."""
        now = time.monotonic()
        steps_per_s = (self.agent.step - window[0]) / max(now - window[1], 1e-9)
        self.runtime.publish_stats(self._stats(steps_per_s))
        self.stats_phase = self.phase
        window[:] = [self.agent.step, now]

    def apply_threads(self) -> int:
        """Set torch's threads for the next step (``learner.optim.learner_threads``): the actors play only in
        the self-play phase and while the replay's rate limiter does not hold them; returns the count."""
        busy = self.phase == "selfplay" and self.flow.held() is None
        self.threads = apply_threads(self.cfg, actors_busy=busy)
        return self.threads

    def _step(self, prefetcher: Prefetcher[BatchMessage]) -> None:
        """One train step on the next prefetched batch, and the weights publish when it is due."""
        item = prefetcher.get(timeout=0.1)
        if item is None:
            return
        _, reply = item
        self.apply_threads()
        self.trainer.train_step(reply.batch)
        self._track(reply)
        self._log_viz()
        self.probe(self.agent.step, reply)
        due = self.weights_timer.due()
        if self.agent.step == self.cfg.learner.pretrain_steps:
            self.checkpoint()  # the pretrained nets, for the supervisor's greedy evaluation after pretraining
        if due or self.agent.step == self.cfg.learner.pretrain_steps:  # self-play starts without waiting
            self._publish_weights()

    def run(self) -> dict[str, Any]:
        """Train until stopped or ``learner.total_steps``; a final checkpoint, everything closed; summary."""
        lc, rt = self.cfg.learner, self.runtime
        start_step, t0 = self.agent.step, time.monotonic()
        window = [float(start_step), t0]
        log.info(
            "run '%s' from step %d (%s), run dir %s",
            self.cfg.run.name,
            start_step,
            self.phase,
            self.run_dir.root,
        )
        with self:
            rt.stack.callback(self.checkpoint)  # the final checkpoint, after the prefetcher stopped
            prefetcher = rt.enter(self.source.prefetch(self.agent.step, max(lc.prefetch, 2)))
            self._publish_weights()
            while not (self.stop.is_set() or self._finished()):
                if self.stats_timer.due() or self.phase != self.stats_phase:
                    self._publish_stats(window)
                if self.paused:
                    self.stop.wait(0.1)
                    continue
                self._step(prefetcher)
        elapsed, steps = time.monotonic() - t0, self.agent.step - start_step
        log.info(
            "stopped at step %d after %d steps; checkpoint %s", self.agent.step, steps, self.checkpoint_path
        )
        return {
            "outcome": rt.outcome(self._finished()),
            "checkpoint": str(self.checkpoint_path),
            "step": self.agent.step,
            "steps_run": steps,
            "version": self.version,
            "samples": self.trainer.samples,
            "seconds": elapsed,
            "steps_per_s": steps / elapsed if elapsed > 0 else 0.0,
            "replay_retries": self.source.retries,
            "weights_published": self.weights.published,
        }

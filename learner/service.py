"""The learner service (docs/design.md §6): train on batches sampled by the replay, publish weights, checkpoint.

One loop in the main thread: take the next prefetched batch (``ReplayBatches``: ``pretrain`` phase for the
first ``learner.pretrain_steps`` steps, ``selfplay`` after; a *retry* reply from the replay's rate limiter
makes the prefetch thread wait, so the learner slows instead of oversampling), ``Agent.update``, and

- every ``learner.weights_every`` steps (the target update happens at the same steps with the default
  config) snapshot the online weights and hand them to the weights thread, which encodes the wire
  ``weights`` message (version, step, arch, tensors, checksum), publishes it on ``weights`` and keeps it to
  answer ``weights/latest``; versions start at the checkpoint's + 1 and only ever grow;
- every ``learner.checkpoint_seconds`` write ``<run dir>/learner.ckpt`` atomically (and at the end);
- every ``STATS_SECONDS`` publish ``stats/learner/0``: loss terms, TD error, steps/s, samples/s, policy lag
  (newest published version − the policy version of the self-play rows in the batch), replay retries;
- log the loss terms and TD error to Rerun (``common.viz``; asynchronous, so it does not slow the loop).

It holds the liveliness token ``alive/learner/0`` and stops on SIGINT/SIGTERM (the CLI sets ``stop``), on a
``control`` message ``stop`` (target ``*`` or ``learner``), or after ``learner.total_steps`` when that is
positive; ``pause`` / ``resume`` control messages hold and release training (weights stay served).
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

from common.config import Config
from common.keys import Keys
from common.transport import DataPublisher, QueueQueryable, QueueSubscriber, declare_alive, open_session
from common.viz import Viz
from common.wire import (
    SELFPLAY_TABLE,
    BatchMessage,
    WireError,
    WireSpec,
    decode_control,
    encode_stats,
    encode_weights,
)
from learner.agent import Agent
from learner.batches import ReplayBatches
from learner.checkpoint import load_checkpoint, restore_rng, save_checkpoint
from learner.pretrain import configure_torch

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "learner.ckpt"
STATS_SECONDS = 1.0


def snapshot_weights(agent: Agent) -> dict[str, np.ndarray]:
    """Private fp32, C-contiguous CPU copies of the online networks' tensors (safe to encode on a thread
    while training goes on)."""
    return {
        k: v.detach().to("cpu", torch.float32).clone(memory_format=torch.contiguous_format).numpy()
        for k, v in agent.nets.state_dict().items()
    }


class WeightsServer:
    """Thread that encodes and publishes weight snapshots and answers ``weights/latest`` with the newest."""

    def __init__(self, session: zenoh.Session, keys: Keys, arch: str, compress: bool) -> None:
        self.arch, self.compress = arch, compress
        self._pub = DataPublisher(session, keys.weights, block=True)
        self._queryable = QueueQueryable(session, keys.weights_latest)
        self._pending: tuple[int, int, dict[str, np.ndarray]] | None = None
        self._waiting: list[zenoh.Query] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.latest: bytes | None = None
        self.latest_version = 0
        self.published = 0
        self.served = 0
        self._thread = threading.Thread(target=self._run, name="learner-weights", daemon=True)
        self._thread.start()

    def submit(self, version: int, step: int, tensors: dict[str, np.ndarray]) -> None:
        """Queue a snapshot; a snapshot not yet encoded is replaced by the newer one."""
        with self._lock:
            self._pending = (version, step, tensors)

    def _encode_pending(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return
        version, step, tensors = pending
        data = encode_weights(version, step, self.arch, tensors, compress=self.compress)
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


class LearnerService:
    """The learner process's state; ``run(stop)`` trains until stopped and returns a summary."""

    def __init__(
        self,
        cfg: Config,
        run_dir: str | Path,
        resume: str | Path | None = None,
        session: zenoh.Session | None = None,
    ) -> None:
        configure_torch(cfg)
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.checkpoint_path = self.run_dir / CHECKPOINT_NAME
        self.keys = Keys(cfg.run.name)
        self.spec = WireSpec.from_config(cfg)
        self.agent = Agent(cfg)
        self.version = 0
        self.samples = 0
        if resume:
            ckpt = load_checkpoint(resume, cfg, self.agent.device)
            self.agent.load_state_dict(ckpt.agent)
            restore_rng(ckpt.rng)
            self.version = int(ckpt.counters.get("version", 0))
            self.samples = int(ckpt.counters.get("samples", 0))
            log.info("resumed from %s at step %d, weights version %d", resume, self.agent.step, self.version)
        self._own_session = session is None
        self.session = session or open_session(cfg.transport)
        self.stop = threading.Event()
        self.paused = False
        self.viz = Viz(
            cfg.viz, cfg.run.name, "learner", level_names=[f"q{i + 1}" for i in range(self._levels)]
        )
        self.metrics: dict[str, float] = {}
        self.policy_lag = 0.0

    @property
    def _levels(self) -> int:
        return len(self.agent.nets.spec.levels)

    @property
    def phase(self) -> str:
        return "pretrain" if self.agent.step < self.cfg.learner.pretrain_steps else "selfplay"

    def _counters(self) -> dict[str, Any]:
        return {
            "step": self.agent.step,
            "version": self.version,
            "samples": self.samples,
            "phase": self.phase,
        }

    def checkpoint(self) -> Path:
        return save_checkpoint(self.checkpoint_path, self.cfg, self.agent.state_dict(), self._counters())

    def _publish_weights(self, weights: WeightsServer) -> None:
        self.version += 1
        weights.submit(self.version, self.agent.step, snapshot_weights(self.agent))

    def _on_control(self, payload: bytes) -> None:
        try:
            control = decode_control(payload)
        except WireError as exc:
            log.warning("ignored a bad control message: %s", exc)
            return
        if control.target not in ("*", "learner"):
            return
        if control.command == "stop":
            log.info("stop requested over control")
            self.stop.set()
        else:
            self.paused = control.command == "pause"

    def _track(self, reply: BatchMessage) -> None:
        selfplay = reply.table == SELFPLAY_TABLE
        if selfplay.any():
            self.policy_lag = float(self.version - reply.policy_version[selfplay].mean())

    def _stats(self, source: ReplayBatches, rate: tuple[float, float], weights: WeightsServer) -> dict:
        data: dict[str, Any] = {k: float(v) for k, v in self.metrics.items()}
        data |= {
            "step": self.agent.step,
            "version": self.version,
            "phase": self.phase,
            "paused": self.paused,
            "steps_per_s": rate[0],
            "samples_per_s": rate[1],
            "policy_lag": self.policy_lag,
            "replay_retries": source.retries,
            "replay_last_retry": source.last_retry,
            "replay_timeouts": source.timeouts,
            "weights_published": weights.published,
            "weights_served": weights.served,
        }
        return data

    def _log_viz(self) -> None:
        m = self.metrics
        values = {f"learner/loss/{k.removeprefix('loss_')}": v for k, v in m.items() if k.startswith("loss_")}
        values["learner/loss/total"] = m["loss"]
        if "td_error" in m:
            values["learner/td_error"] = m["td_error"]
        self.viz.log_scalars("learner_step", self.agent.step, values)

    def _done(self) -> bool:
        total = self.cfg.learner.total_steps
        return self.stop.is_set() or (total > 0 and self.agent.step >= total)

    def run(self, stop: threading.Event | None = None) -> dict[str, Any]:
        """Train until ``stop`` (or the service's own stop) is set; write a final checkpoint; summary."""
        if stop is not None:
            self.stop = stop
        lc = self.cfg.learner
        source = ReplayBatches(
            self.session, self.keys, self.spec, lc.batch_size, lc.pretrain_steps, timeout=5.0
        )
        weights = WeightsServer(self.session, self.keys, self.agent.arch, self.cfg.transport.zstd)
        control = QueueSubscriber(self.session, self.keys.control)
        stats_pub = DataPublisher(self.session, self.keys.stats("learner", 0), block=False)
        token = declare_alive(self.session, self.keys, "learner", 0)
        prefetcher = source.prefetch(self.agent.step, max(lc.prefetch, 2))
        self._publish_weights(weights)
        t0 = last_ckpt = last_stats = time.monotonic()
        start_step, window = self.agent.step, (self.agent.step, time.monotonic())
        log.info(
            "learner: run '%s' from step %d (%s), run dir %s",
            self.cfg.run.name,
            start_step,
            self.phase,
            self.run_dir,
        )
        try:
            while not self._done():
                for _, payload in control.drain(16):
                    self._on_control(payload)
                now = time.monotonic()
                if now - last_stats >= STATS_SECONDS:
                    dt = max(now - window[1], 1e-9)
                    steps_per_s = (self.agent.step - window[0]) / dt
                    rate = (steps_per_s, steps_per_s * lc.batch_size)
                    stats_pub.put(encode_stats("learner", 0, self._stats(source, rate, weights)))
                    window, last_stats = (self.agent.step, now), now
                if now - last_ckpt >= lc.checkpoint_seconds:
                    self.checkpoint()
                    last_ckpt = now
                if self.paused:
                    self.stop.wait(0.1)
                    continue
                item = prefetcher.get(timeout=0.1)
                if item is None:
                    continue
                _, reply = item
                self.metrics = self.agent.update(reply.batch)
                self.samples += len(reply.batch)
                self._track(reply)
                self._log_viz()
                if self.agent.step % lc.weights_every == 0:
                    self._publish_weights(weights)
        finally:
            prefetcher.close()
            path = self.checkpoint()
            weights.close()
            token.undeclare()
            stats_pub.close()
            control.close()
            self.viz.close()
            if self._own_session:
                self.session.close()
        elapsed = time.monotonic() - t0
        steps = self.agent.step - start_step
        log.info("learner: stopped at step %d after %d steps; checkpoint %s", self.agent.step, steps, path)
        return {
            "checkpoint": str(path),
            "step": self.agent.step,
            "steps_run": steps,
            "version": self.version,
            "samples": self.samples,
            "seconds": elapsed,
            "steps_per_s": steps / elapsed if elapsed > 0 else 0.0,
            "replay_retries": source.retries,
            "weights_published": weights.published,
        }

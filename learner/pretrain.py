"""In-process pretraining on an expert dataset (``asrse3 pretrain``; docs/method.md §5).

Expert-only batches drawn uniformly (``ExpertBatches``: batch k depends only on (run.seed, k)), one
``Agent.update`` per batch, a progress line, atomic checkpoints every ``learner.checkpoint_seconds`` and at
the end. Resuming from the checkpoint restores the networks, targets, optimisers, step counter and torch RNG,
and the batch stream continues at the saved step, so N straight steps and N/2 + resume + N/2 end with
identical parameters.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from common.config import Config
from common.dataset import DatasetError
from common.errors import UsageError
from common.progress import Progress
from common.transition import TransitionBatch
from learner.agent import Agent
from learner.algorithms import make_agent
from learner.batches import ExpertBatches, Prefetcher, load_expert
from learner.checkpoint import CheckpointError, load_checkpoint, restore_rng, save_checkpoint
from learner.training import Trainer, configure_torch

PROGRESS_TERMS = ("loss", "td_error")


def _progress_fields(metrics: dict[str, float]) -> dict[str, float]:
    out = {k: metrics[k] for k in PROGRESS_TERMS if k in metrics}
    out |= {k.replace("loss_", ""): v for k, v in metrics.items() if k.startswith("loss_")}
    return out


def _resume(agent: Agent, out: Path, cfg: Config, expert: str | Path, rows: int) -> None:
    ckpt = load_checkpoint(out, cfg, agent.device)
    if ckpt.extra.get("expert_rows") not in (None, rows):
        raise CheckpointError(
            f"checkpoint '{out}' was trained on {ckpt.extra['expert_rows']} expert transitions, "
            f"'{expert}' holds {rows}: resuming would not continue the same run"
        )
    agent.load_state_dict(ckpt.agent)
    restore_rng(ckpt.rng)


def _load_dataset(cfg: Config, expert: str | Path) -> tuple[dict[str, Any], TransitionBatch]:
    header, data = load_expert(expert)
    if header["action_space"] != cfg.env.action_space:
        raise DatasetError(
            f"expert dataset '{expert}' is for action space {header['action_space']!r}, "
            f"the config says env.action_space={cfg.env.action_space!r}"
        )
    return header, data


def _train(
    trainer: Trainer,
    prefetcher: Prefetcher[TransitionBatch],
    steps: int,
    stop: threading.Event,
    bar: Progress | None,
) -> None:
    """Train on the prefetched batches up to ``steps`` (or a stop); batch k must come for agent step k."""
    agent = trainer.agent
    try:
        while agent.step < steps and not stop.is_set():
            item = prefetcher.get(timeout=0.5)
            if item is None:
                continue
            k, batch = item
            assert k == agent.step, (k, agent.step)
            metrics = trainer.train_step(batch)
            if bar is not None:
                bar.update(agent.step, **_progress_fields(metrics))
    finally:
        prefetcher.close()


def pretrain(
    cfg: Config,
    expert: str | Path,
    steps: int,
    out: str | Path,
    resume: bool = False,
    stop: threading.Event | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train ``steps`` gradient steps in total (counting those already in a resumed checkpoint) and write
    the checkpoint ``out``. Returns a summary (steps, steps/s, last metrics, interrupted)."""
    if steps < 0:
        raise UsageError(f"--steps must be >= 0, got {steps}")
    configure_torch(cfg)
    header, data = _load_dataset(cfg, expert)
    agent, out = make_agent(cfg), Path(out)
    dataset_id = {"expert_rows": len(data), "expert_task": header["task"]}
    if resume:
        _resume(agent, out, cfg, expert, len(data))
    start, t0 = agent.step, time.monotonic()

    def checkpoint() -> None:
        save_checkpoint(out, cfg, agent.state_dict(), {"step": agent.step, "phase": "pretrain"}, dataset_id)

    trainer = Trainer(agent, checkpoint, cfg.learner.checkpoint_seconds)
    bar = Progress("pretrain", steps, "steps") if progress else None
    batches = ExpertBatches(data, cfg.learner.batch_size, cfg.run.seed)
    prefetcher = batches.prefetch(start, max(cfg.learner.prefetch, 1))
    _train(trainer, prefetcher, steps, stop or threading.Event(), bar)
    checkpoint()
    elapsed, done = time.monotonic() - t0, agent.step - start
    if bar is not None:
        bar.update(agent.step, force=True, **_progress_fields(trainer.metrics))
        bar.close()
    return {
        "checkpoint": str(out),
        "step": agent.step,
        "steps_run": done,
        "seconds": elapsed,
        "steps_per_s": done / elapsed if elapsed > 0 else 0.0,
        "expert_transitions": len(data),
        "metrics": trainer.metrics,
        "interrupted": agent.step < steps,
    }

"""The one training step that pretraining (``learner.pretrain``) and the learner service share.

    trainer = Trainer(agent, checkpoint=save, checkpoint_seconds=cfg.learner.checkpoint_seconds)
    metrics = trainer.train_step(batch)   # Agent.update, the sample count, a checkpoint when one is due

What differs between the two (where batches come from, what else happens after a step) stays with the caller.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from common.config import Config
from common.runtime import Periodic
from common.transition import TransitionBatch
from learner.agent import Agent
from learner.optim import apply_threads


def configure_torch(cfg: Config) -> None:
    """Thread count (``learner.optim.learner_threads``: every core before self-play starts) and the torch
    seed (``run.seed``), so initial weights repeat."""
    apply_threads(cfg, actors_busy=False)
    torch.manual_seed(cfg.run.seed)


class Trainer:
    """``train_step``: one ``Agent.update`` on a batch, counted, with the periodic checkpoint."""

    def __init__(self, agent: Agent, checkpoint: Callable[[], Any], checkpoint_seconds: float) -> None:
        self.agent = agent
        self.checkpoint = checkpoint
        self.checkpoint_timer = Periodic(checkpoint_seconds)
        self.samples = 0
        self.metrics: dict[str, float] = {}

    @property
    def step(self) -> int:
        return self.agent.step

    def train_step(self, batch: TransitionBatch) -> dict[str, float]:
        """Update the agent on ``batch``; returns its metrics (loss terms, TD error)."""
        self.metrics = self.agent.update(batch)
        self.samples += len(batch)
        if self.checkpoint_timer.due():
            self.checkpoint()
        return self.metrics

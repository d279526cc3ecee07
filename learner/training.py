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
from learner.augment import Augmenter
from learner.lr_decay import set_decayed_lr
from learner.optim import apply_threads


def configure_torch(cfg: Config) -> None:
    """Thread count (``learner.optim.learner_threads``: every core before self-play starts) and the torch
    seed (``run.seed``), so initial weights repeat."""
    apply_threads(cfg, actors_busy=False)
    torch.manual_seed(cfg.run.seed)


class Trainer:
    """``train_step``: one ``Agent.update`` on a batch, counted, with the periodic checkpoint; the batch path of
    every sampled row (expert and self-play, pretraining and the service), so the augmentation
    (``learner.augment``) and the lr schedule (``learner.lr_decay``) act here."""

    def __init__(self, agent: Agent, checkpoint: Callable[[], Any], checkpoint_seconds: float) -> None:
        self.agent = agent
        self.checkpoint = checkpoint
        self.checkpoint_timer = Periodic(checkpoint_seconds)
        self.augmenter = Augmenter(agent.cfg)
        self.samples = 0
        self.metrics: dict[str, float] = {}

    @property
    def step(self) -> int:
        return self.agent.step

    def train_step(self, batch: TransitionBatch) -> dict[str, float]:
        """Update the agent on ``batch``; returns its metrics (loss terms, TD error, the lr it used)."""
        lr = set_decayed_lr(self.agent.optimizers, self.agent.step, self.agent.cfg.learner)
        self.metrics = self.agent.update(self.augmenter.augment(batch, self.agent.step))
        self.metrics["lr"] = lr
        self.samples += len(batch)
        if self.checkpoint_timer.due():
            self.checkpoint()
        return self.metrics

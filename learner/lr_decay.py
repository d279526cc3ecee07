"""Learning-rate decay over a run's updates (``learner.lr_decay``, ``lr_decay_steps``, ``lr_floor``).

The lr of update ``step`` is ``learner.lr`` × ``lr_factor(step, …)``: a pure function of the agent's step
counter, which checkpoints keep, so a resumed run follows exactly the schedule the uninterrupted run would
have followed (no scheduler state to save). ``Trainer.train_step`` sets it before every update.

    lr = set_decayed_lr(agent.optimizers, agent.step, cfg.learner)
"""

from __future__ import annotations

import math

import torch

from common.config import ConfigError, LearnerConfig

LR_DECAYS = ("none", "cosine", "step")
STEP_DROPS = 4  # "step": the lr drops by one constant factor at each quarter of the decay


def lr_factor(step: int, decay: str, steps: int, floor: float) -> float:
    """The fraction of ``learner.lr`` at update ``step``: 1 throughout for ``none``; ``cosine`` from 1 down to
    ``floor`` over ``steps`` updates (half a cosine); ``step`` by one constant factor at each quarter of
    ``steps``, reaching ``floor`` at ``steps``; ``floor`` after ``steps`` for both."""
    if decay == "none":
        return 1.0
    if steps < 1:
        raise ConfigError(f"learner.lr_decay {decay} needs a decay length >= 1 update, got {steps}")
    done = min(max(step, 0) / steps, 1.0)
    if decay == "cosine":
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * done))
    if decay == "step":
        return floor ** (math.floor(STEP_DROPS * done) / STEP_DROPS)
    raise ConfigError(f"config key 'learner.lr_decay': {decay!r} is not one of {', '.join(LR_DECAYS)}")


def decay_steps(lc: LearnerConfig) -> int:
    """The updates the decay spans: ``learner.lr_decay_steps``, or ``learner.total_steps`` when that is 0."""
    return lc.lr_decay_steps or lc.total_steps


def set_decayed_lr(optimizers: list[torch.optim.Optimizer], step: int, lc: LearnerConfig) -> float:
    """Set every optimizer's lr for update ``step`` (``learner.lr`` × ``lr_factor``) and return it."""
    lr = lc.lr * lr_factor(step, lc.lr_decay, decay_steps(lc), lc.lr_floor)
    for opt in optimizers:
        for group in opt.param_groups:
            group["lr"] = lr
    return lr

"""``learner.lr_decay`` (learner/lr_decay.py): every optimizer's lr follows the schedule step by step, through
the real ``Trainer``, and a run resumed from a checkpoint file continues it where it stopped."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import random_batch, tiny_config

from common.config import ConfigError
from learner.agent import Agent
from learner.checkpoint import load_checkpoint, save_checkpoint
from learner.lr_decay import lr_factor
from learner.training import Trainer

pytestmark = pytest.mark.usefixtures("keep_torch_threads")

LR, STEPS, FLOOR = 1e-3, 8, 0.1


def test_schedules_run_from_one_to_the_floor():
    cos = [lr_factor(s, "cosine", STEPS, FLOOR) for s in range(STEPS + 3)]
    assert cos[0] == 1.0 and cos[STEPS // 2] == pytest.approx((1 + FLOOR) / 2)
    assert cos[STEPS:] == [pytest.approx(FLOOR)] * 3 and all(np.diff(cos) <= 1e-12)
    step = [lr_factor(s, "step", STEPS, FLOOR) for s in range(STEPS + 1)]
    assert (
        step[:2] == [1.0, 1.0] and step[2] == pytest.approx(FLOOR**0.25) and step[-1] == pytest.approx(FLOOR)
    )
    assert len(set(step)) == 5  # four drops
    assert lr_factor(10**6, "none", STEPS, FLOOR) == 1.0


def test_decay_keys_are_checked():
    with pytest.raises(ConfigError, match="lr_decay_steps"):
        tiny_config("learner.lr_decay=cosine")
    with pytest.raises(ConfigError, match="learner.lr_decay"):
        tiny_config("learner.lr_decay=linear", "learner.lr_decay_steps=5")
    with pytest.raises(ConfigError, match="lr_floor"):
        tiny_config("learner.lr_decay=cosine", "learner.lr_decay_steps=5", "learner.lr_floor=0")
    assert tiny_config("learner.lr_decay=step", "learner.total_steps=50").learner.lr_decay == "step"


def _run(trainer: Trainer, steps: range, rng: np.random.Generator) -> list[float]:
    """Train on ``steps``; the lr every optimizer held for each update (checked equal across optimizers)."""
    seen = []
    for _ in steps:
        metrics = trainer.train_step(random_batch(rng, 4))
        lrs = {g["lr"] for opt in trainer.agent.optimizers for g in opt.param_groups}
        assert lrs == {metrics["lr"]}
        seen.append(metrics["lr"])
    return seen


@pytest.mark.parametrize("decay", ["cosine", "step"])
def test_the_optimizers_follow_the_schedule_across_a_resume(tmp_path, decay):
    cfg = tiny_config(
        f"learner.lr={LR}",
        f"learner.lr_decay={decay}",
        f"learner.lr_decay_steps={STEPS}",
        f"learner.lr_floor={FLOOR}",
    )
    expect = [LR * lr_factor(s, decay, STEPS, FLOOR) for s in range(STEPS + 2)]
    first = Trainer(Agent(cfg), checkpoint=lambda: None, checkpoint_seconds=1e9)
    seen = _run(first, range(5), np.random.default_rng(0))
    path = save_checkpoint(tmp_path / "ckpt", cfg, first.agent.state_dict(), {"step": first.agent.step})
    resumed_agent = Agent(cfg)
    resumed_agent.load_state_dict(load_checkpoint(path, cfg).agent)
    resumed = Trainer(resumed_agent, checkpoint=lambda: None, checkpoint_seconds=1e9)
    seen += _run(resumed, range(5, STEPS + 2), np.random.default_rng(1))
    assert seen == pytest.approx(expect, rel=1e-12)
    assert not math.isclose(seen[0], seen[STEPS - 1])  # the lr did move


def test_without_decay_the_lr_stays():
    trainer = Trainer(Agent(tiny_config(f"learner.lr={LR}")), checkpoint=lambda: None, checkpoint_seconds=1e9)
    assert _run(trainer, range(3), np.random.default_rng(2)) == [LR] * 3

"""The TD targets skip the target networks on ``done`` rows (their target is the reward alone) and stay the
targets of the full pass: r + γ·(1 − done)·max Q̄(s') with the target chain run on every row."""

import numpy as np
import pytest
import torch
from conftest import tiny_config
from test_agent import make_batch

from learner.agent import Agent, greedy_chain, mask_q, select_head
from learner.losses import bootstrap


def _full_pass_targets(agent: Agent, t: dict[str, torch.Tensor]) -> torch.Tensor:
    """The last level's target as it was computed before: the target nets on every row of s'."""
    gamma = agent.cfg.agent.gamma
    if agent.cfg.agent.target == "nstep":
        _, qs = greedy_chain(agent.target, agent.encoder, t["next_hm"], t["next_ih"], t["next_g"])
        value = qs[-1].float().amax(dim=1)
    else:
        q1, _ = agent.target.q1(t["next_hm"], t["next_ih"])
        value = mask_q(select_head(q1, t["next_g"]).float(), None).amax(dim=1)
    return bootstrap(t["reward"], t["done"], value, gamma)


@pytest.mark.parametrize("target", ["nstep", "1step"])
@pytest.mark.parametrize("space", ["xyt", "6dof"])
def test_targets_equal_the_full_pass_with_the_target_nets_on_live_rows_only(target, space):
    torch.manual_seed(0)
    agent = Agent(
        tiny_config("learner.precision=fp32", f"agent.target={target}", f"env.action_space={space}")
    )
    batch = make_batch(agent.cfg, 6, np.random.default_rng(3))
    batch.done[:] = [True, False, True, False, False, True]
    rows = []
    agent.target.nets[0].register_forward_hook(lambda _m, args, _o: rows.append(args[0].shape[0]))
    t = agent._batch_tensors(batch)
    with torch.no_grad():
        targets = agent._targets(t)
        rows_fast = list(rows)
        reference = _full_pass_targets(agent, t)
    assert rows_fast[-1] == 3  # q1 of s' ran on the three rows that bootstrap
    torch.testing.assert_close(targets[-1], reference, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(targets[-1][batch.done], t["reward"][batch.done])


def test_a_batch_of_terminal_rows_never_runs_the_target_nets():
    torch.manual_seed(0)
    agent = Agent(tiny_config("learner.precision=fp32"))
    batch = make_batch(agent.cfg, 4, np.random.default_rng(1))
    batch.done[:] = True
    calls = []
    agent.target.nets[0].register_forward_hook(lambda *_: calls.append(1))
    metrics = agent.update(batch)
    assert not calls and np.isfinite(metrics["loss"])
    assert metrics["target/q1"] == pytest.approx(float(batch.reward.mean()), abs=1e-6)

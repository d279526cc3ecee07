"""Losses and targets of learner.losses on small hand-computed examples."""

import math

import pytest
import torch

from common.config import load_config
from learner.losses import (
    adet_cross_entropy,
    bc_cross_entropy,
    bootstrap,
    huber_td,
    imitation_loss,
    imitation_weight,
    large_margin,
    one_step_targets,
    strict_large_margin,
)


def t(x, dtype=torch.float32):
    return torch.tensor(x, dtype=dtype)


EXPERT0 = t([0], torch.int64)
YES = t([True], torch.bool)


def test_slm_paper_mean_over_violating_set():
    q = t([[1.0, 0.95, 0.5, 0.92]])
    # A = {1, 3} (Q > 1.0 − 0.1, a_e excluded): (0.05 + 0.02) / 2
    assert strict_large_margin(q, EXPERT0, YES).item() == pytest.approx(0.035, abs=1e-6)


def test_slm_empty_set_is_zero():
    q = t([[1.0, 0.5, 0.2]])
    assert strict_large_margin(q, EXPERT0, YES).item() == 0.0


def test_slm_ties_are_penalised_and_expert_excluded():
    q = t([[0.5, 0.5, 0.5]])
    assert strict_large_margin(q, t([1], torch.int64), YES).item() == pytest.approx(0.1, abs=1e-6)


def test_slm_boundary_is_strict():
    q = t([[1.0, 0.875]])  # exactly Q(a_e) − l (binary-exact), so not in A
    assert strict_large_margin(q, EXPERT0, YES, margin=0.125).item() == 0.0


def test_slm_non_expert_samples_contribute_nothing():
    q = t([[1.0, 0.95, 0.5, 0.92], [0.0, 5.0, 5.0, 5.0]])
    a = t([0, 0], torch.int64)
    assert strict_large_margin(q, a, t([True, False], torch.bool)).item() == pytest.approx(0.035, abs=1e-6)
    assert strict_large_margin(q, a, t([False, False], torch.bool)).item() == 0.0


def test_slm_reference_variant_includes_expert_and_averages_over_batch():
    q = t([[1.0, 0.95, 0.5, 0.92], [0.0, 5.0, 5.0, 5.0]])
    a = t([0, 0], torch.int64)
    # A = {0, 1, 3}: (0.1 + 0.05 + 0.02) / 3, then / 2 samples
    got = strict_large_margin(q, a, t([True, False], torch.bool), variant="reference")
    assert got.item() == pytest.approx(0.17 / 3 / 2, abs=1e-6)
    with pytest.raises(ValueError, match="variant"):
        strict_large_margin(q, a, YES.repeat(2), variant="nope")


def test_slm_gradient_signs():
    q = t([[1.0, 0.95, 0.5, 0.92]]).requires_grad_()
    strict_large_margin(q, EXPERT0, YES).backward()
    assert q.grad.tolist()[0] == pytest.approx([-1.0, 0.5, 0.0, 0.5])


def test_large_margin_values_and_gradient():
    q = t([[1.0, 0.95, 0.5]]).requires_grad_()
    loss = large_margin(q, EXPERT0, YES)
    assert loss.item() == pytest.approx(0.05, abs=1e-6)
    loss.backward()
    assert q.grad.tolist()[0] == pytest.approx([-1.0, 1.0, 0.0])
    # expert already ahead by more than the margin: max is Q(a_e) itself
    assert large_margin(t([[1.0, 0.5]]), EXPERT0, YES).item() == 0.0
    q2 = t([[1.0, 0.95, 0.5], [0.0, 9.0, 0.0]])
    assert large_margin(q2, t([0, 0], torch.int64), t([True, False], torch.bool)).item() == pytest.approx(
        0.05, abs=1e-6
    )


def test_adet_cross_entropy():
    assert adet_cross_entropy(t([[0.0, 0.0, 0.0, 0.0]]), EXPERT0, YES).item() == pytest.approx(
        math.log(4), abs=1e-6
    )
    got = adet_cross_entropy(t([[1.0, 0.0]]), EXPERT0, YES, beta=10.0).item()
    assert got == pytest.approx(math.log1p(math.exp(-10.0)), abs=1e-7)
    q = t([[1.0, 0.0], [0.0, 3.0]])
    mixed = adet_cross_entropy(q, t([0, 0], torch.int64), t([True, False], torch.bool), beta=1.0).item()
    assert mixed == pytest.approx(math.log1p(math.exp(-1.0)), rel=1e-5)
    assert adet_cross_entropy(q, t([0, 0], torch.int64), t([False, False], torch.bool)).item() == 0.0


def test_bc_cross_entropy_ignores_selfplay_rows():
    """BC clones demonstrations only: self-play rows (the agent's own actions) neither add to the loss nor
    get a gradient, and a batch without expert rows contributes 0."""
    q = t([[0.0, 0.0], [3.0, -3.0], [-5.0, 5.0]]).requires_grad_(True)
    action, expert = t([0, 1, 0], torch.int64), t([True, False, False], torch.bool)
    loss = bc_cross_entropy(q, action, expert)
    assert loss.item() == pytest.approx(math.log(2), abs=1e-6)  # the expert row alone: uniform over 2
    loss.backward()
    assert q.grad[1:].abs().sum().item() == 0.0 and q.grad[0].abs().sum().item() > 0
    other = bc_cross_entropy(q.detach(), t([0, 0, 1], torch.int64), expert)  # self-play actions changed
    assert other.item() == pytest.approx(loss.item())
    assert bc_cross_entropy(q.detach(), action, t([False, False, False], torch.bool)).item() == 0.0


def test_huber_td():
    assert huber_td(t([0.0]), t([2.0])).item() == pytest.approx(1.5)
    assert huber_td(t([0.0, 0.0]), t([0.5, -3.0])).item() == pytest.approx((0.125 + 2.5) / 2)


def test_bootstrap_done_masks_the_next_value():
    y = bootstrap(t([0.0, 1.0, 0.0]), t([False, True, True], torch.bool), t([2.0, 7.0, 7.0]), 0.9)
    assert y.tolist() == pytest.approx([1.8, 1.0, 0.0])


def test_one_step_targets():
    ys = one_step_targets([t([0.3]), t([0.4])], t([1.0]), t([False], torch.bool), t([0.5]), 0.9)
    assert [y.item() for y in ys] == pytest.approx([0.3, 0.4, 1.45])


def test_losses_are_fp32_on_bf16_input():
    q = t([[1.0, 0.95, 0.5, 0.92]]).bfloat16()
    for fn in (strict_large_margin, large_margin, adet_cross_entropy, bc_cross_entropy):
        assert fn(q, EXPERT0, YES).dtype == torch.float32


def test_imitation_factory_follows_config():
    cfg = load_config(None, ["agent.algorithm=adet"])
    q = t([[1.0, 0.0]])
    assert imitation_loss(cfg.agent, 1)(q, EXPERT0, YES).item() == pytest.approx(
        math.log1p(math.exp(-10.0)), abs=1e-7
    )
    assert imitation_loss(cfg.agent, 2)(q, EXPERT0, YES).item() == pytest.approx(
        math.log1p(math.exp(-1.0)), rel=1e-5
    )
    assert imitation_weight(cfg.agent) == 0.01
    cfg = load_config(None, ["agent.algorithm=sdqfd", "agent.margin_variant=reference"])
    q = t([[1.0, 0.95]])
    assert imitation_loss(cfg.agent, 1)(q, EXPERT0, YES).item() == pytest.approx((0.1 + 0.05) / 2, abs=1e-6)
    assert imitation_weight(cfg.agent) == 0.1
    dqn = load_config(None, ["agent.algorithm=dqn"])
    assert imitation_loss(dqn.agent, 1) is None and imitation_weight(dqn.agent) == 0.0
    assert imitation_weight(load_config(None, ["agent.algorithm=bc"]).agent) == 1.0

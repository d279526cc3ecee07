"""TD targets and losses of docs/method.md §3, vectorised over the batch (no per-sample loops).

Shapes: q (B, N) is one level's Q vector of the selected head (q1: the H·W pixels; FCN: all 8·H·W values),
expert_action (B,) int64, is_expert (B,) bool. Margin and ADET terms count expert samples only; a batch
without expert samples contributes 0. All losses return fp32 scalars.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
import torch.nn.functional as F

from common.config import AgentConfig

ImitationLoss = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def _expert_q(q: torch.Tensor, expert_action: torch.Tensor) -> torch.Tensor:
    return q.gather(1, expert_action.long()[:, None])


def _expert_mean(per_sample: torch.Tensor, is_expert: torch.Tensor) -> torch.Tensor:
    w = is_expert.to(per_sample.dtype)
    return (per_sample * w).sum() / w.sum().clamp(min=1.0)


def _margins(q: torch.Tensor, expert_action: torch.Tensor, margin: float) -> torch.Tensor:
    """l(a_e, a): ``margin`` everywhere except 0 at the expert action, (B, N)."""
    m = torch.full_like(q, margin)
    return m.scatter(1, expert_action.long()[:, None], 0.0)


def strict_large_margin(
    q: torch.Tensor,
    expert_action: torch.Tensor,
    is_expert: torch.Tensor,
    margin: float = 0.1,
    variant: str = "paper",
) -> torch.Tensor:
    """SDQfD's strict large-margin loss, Wang, Kohler & Platt (CoRL 2020) Eq. 1.

    A = {a : Q(a) > Q(a_e) − l(a_e, a)}; L_SLM = mean over a ∈ A of [Q(a) + l(a_e, a) − Q(a_e)], 0 when A is
    empty. ``paper``: l(a_e, a_e) = 0 (so a_e ∉ A), averaged over expert samples. ``reference`` (the released
    code): a_e ∈ A with margin l, averaged over the whole batch (non-expert samples count as 0).
    """
    q = q.float()
    qe = _expert_q(q, expert_action)
    if variant == "paper":
        lm = _margins(q, expert_action, margin)
        in_a = q > qe - lm
    elif variant == "reference":
        lm = torch.full_like(q, margin)
        in_a = (q > qe - lm).scatter(1, expert_action.long()[:, None], True)
    else:
        raise ValueError(f"margin variant must be 'paper' or 'reference', got {variant!r}")
    inside = in_a.to(q.dtype)
    count = inside.sum(dim=1)
    per_sample = ((q + lm - qe) * inside).sum(dim=1) / count.clamp(min=1.0)
    if variant == "paper":
        return _expert_mean(per_sample, is_expert)
    return (per_sample * is_expert.to(q.dtype)).sum() / q.shape[0]


def large_margin(
    q: torch.Tensor, expert_action: torch.Tensor, is_expert: torch.Tensor, margin: float = 0.1
) -> torch.Tensor:
    """DQfD's large-margin loss, Hester et al. (AAAI 2018) Eq. 2, as restated in Wang et al. (CoRL 2020) §4.3:
    max_a [Q(a) + l(a_e, a)] − Q(a_e), averaged over expert samples."""
    q = q.float()
    per_sample = (q + _margins(q, expert_action, margin)).amax(dim=1) - _expert_q(q, expert_action)[:, 0]
    return _expert_mean(per_sample, is_expert)


def adet_cross_entropy(
    q: torch.Tensor, expert_action: torch.Tensor, is_expert: torch.Tensor, beta: float = 10.0
) -> torch.Tensor:
    """ADET's supervised term, Lakshminarayanan, Ozair & Bengio (2016) "Reinforcement learning with few expert
    demonstrations", as used in Wang et al. (CoRL 2020) §4.3 / appendix E: the cross entropy
    −log softmax(β·Q)(a_e), averaged over expert samples."""
    per_sample = F.cross_entropy(beta * q.float(), expert_action.long(), reduction="none")
    return _expert_mean(per_sample, is_expert)


def bc_cross_entropy(q: torch.Tensor, expert_action: torch.Tensor, is_expert: torch.Tensor) -> torch.Tensor:
    """Behaviour cloning (the BC baseline of Wang et al., CoRL 2020, appendix E): cross entropy of softmax(Q)
    against the demonstrated action, averaged over expert samples only (self-play rows in a mixed batch hold
    the agent's own actions, which BC must not clone; a batch without expert rows contributes 0)."""
    return _expert_mean(F.cross_entropy(q.float(), expert_action.long(), reduction="none"), is_expert)


def huber_td(prediction: torch.Tensor, target: torch.Tensor, delta: float = 1.0) -> torch.Tensor:
    """One level's TD loss (paper appendix E, Algorithm 1): Huber between Q at the stored action and its
    target, batch mean."""
    return F.huber_loss(prediction.float(), target.float(), delta=delta)


def bootstrap(
    reward: torch.Tensor, done: torch.Tensor, next_value: torch.Tensor, gamma: float
) -> torch.Tensor:
    """r + γ·(1 − done)·V(s'): the n-step target of every level (docs/method.md §3), and the 1-step target of the
    last level (paper appendix C, Eqs. 6 and 7) with V(s') = max_a Q̄1(s', a)."""
    return reward.float() + gamma * (1.0 - done.float()) * next_value.float()


def one_step_targets(
    next_level_max: list[torch.Tensor],
    reward: torch.Tensor,
    done: torch.Tensor,
    q1_next_max: torch.Tensor,
    gamma: float,
) -> list[torch.Tensor]:
    """1-step targets of the augmented MDP (paper appendix C, Eqs. 2–6): y_i = max Q̄_{i+1}(s, a_1..a_i) for
    i < n (reward 0, discount 1 inside the chain) and y_n = r + γ·(1 − done)·max Q̄1(s')."""
    return [m.float() for m in next_level_max] + [bootstrap(reward, done, q1_next_max, gamma)]


def imitation_loss(agent_cfg: AgentConfig, level: int) -> ImitationLoss | None:
    """The configured imitation term of one level (1-based) for ``agent.algorithm``; None for DQN.

    ADET uses β = ``adet_beta_q1`` on q1 (and the FCN) and ``adet_beta_rest`` on q2..q5."""
    algo = agent_cfg.algorithm
    if algo == "sdqfd":
        return functools.partial(
            strict_large_margin, margin=agent_cfg.margin, variant=agent_cfg.margin_variant
        )
    if algo == "dqfd":
        return functools.partial(large_margin, margin=agent_cfg.margin)
    if algo == "adet":
        beta = agent_cfg.adet_beta_q1 if level == 1 else agent_cfg.adet_beta_rest
        return functools.partial(adet_cross_entropy, beta=beta)
    if algo == "bc":
        return bc_cross_entropy
    if algo == "dqn":
        return None
    raise ValueError(f"agent.algorithm {algo!r} is not one of sdqfd, dqfd, adet, dqn, bc")


def imitation_weight(agent_cfg: AgentConfig) -> float:
    """w in L = L_TD + w·Σ_i L_margin,i: margin_weight (SDQfD, DQfD), adet_weight (ADET), 1 (BC), 0 (DQN)."""
    return {
        "sdqfd": agent_cfg.margin_weight,
        "dqfd": agent_cfg.margin_weight,
        "adet": agent_cfg.adet_weight,
    }.get(agent_cfg.algorithm, 1.0 if agent_cfg.algorithm == "bc" else 0.0)

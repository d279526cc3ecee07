"""learner.agent: greedy chain vs brute force, exploration, hand-built targets, updates, state round trips."""

import copy

import numpy as np
import pytest
import torch
from conftest import block_scene, tiny_config

from common import geometry as G
from common.actions import grid_from_config
from common.transition import Observation, TransitionBatch
from learner.agent import Agent, QActing, evaluate_chain, greedy_chain, select_head


def make_cfg(*overrides):
    return tiny_config("learner.precision=fp32", *overrides)


def scene(rng, b):
    return block_scene(rng, b, blocks=1, noise=0.005)


def make_batch(cfg, b, rng, expert=None):
    grid = grid_from_config(cfg.env)
    c = 1 if cfg.env.action_space == "xyt" else 3
    hm = scene(rng, b)
    return TransitionBatch(
        heightmap=hm,
        in_hand=rng.random((b, c, 24, 24)).astype(np.float32),
        holding=rng.random(b) < 0.5,
        action=np.stack([rng.integers(0, n, b) for n in grid.sizes], axis=1),
        reward=(rng.random(b) < 0.5).astype(np.float32),
        done=rng.random(b) < 0.3,
        next_heightmap=scene(rng, b),
        next_in_hand=rng.random((b, c, 24, 24)).astype(np.float32),
        next_holding=rng.random(b) < 0.5,
        step_left=np.full(b, 5, dtype=np.int64),
        expert=np.ones(b, bool) if expert is None else expert,
    )


def obs_of(batch):
    return Observation(batch.heightmap, batch.in_hand, batch.holding)


@pytest.mark.parametrize("space", ["xyt", "6dof"])
def test_greedy_chain_is_argmax_at_every_level_vs_numpy_brute_force(space):
    """Each level's choice maximises that level's Q, evaluated independently with the numpy encoders."""
    torch.manual_seed(0)
    cfg = make_cfg(f"env.action_space={space}")
    policy = QActing(cfg)
    rng = np.random.default_rng(0)
    batch = make_batch(cfg, 4, rng)
    batch.holding[:] = [False, True, False, True]
    res = policy.act(obs_of(batch))
    nets, grid = policy.nets, policy.grid
    hm, ih = torch.from_numpy(batch.heightmap), torch.from_numpy(batch.in_hand)
    a = res.actions
    with torch.no_grad():
        q1, e = nets.q1(hm, ih)
        q1 = q1.numpy()
        for i in range(4):
            pixel_q = q1[i, int(batch.holding[i])]
            assert a[i, 0] * 90 + a[i, 1] == pixel_q.argmax()
            np.testing.assert_allclose(res.q_values[0][i].ravel(), pixel_q, atol=1e-6)
        scale = cfg.model.xyt_crop_scale if space == "xyt" else 300.0
        ih_scale = cfg.model.xyt_crop_scale if space == "xyt" else 1.0
        zero = np.zeros(4)
        th = grid.thetas[a[:, 2]]
        images = {2: G.crop(batch.heightmap, a[:, 0], a[:, 1])[:, None] * scale}
        if space == "6dof":
            z, ph = grid.zs[a[:, 3]], grid.phis[a[:, 4]]
            images[3] = G.rotated_crop(batch.heightmap, a[:, 0], a[:, 1], th)[:, None] * scale
            images[4] = G.projection(batch.heightmap, a[:, 0], a[:, 1], z, th, zero, zero, grid.resolution)
            images[5] = G.projection(batch.heightmap, a[:, 0], a[:, 1], z, th, ph, zero, grid.resolution)
        for level, img in images.items():
            x = torch.cat([torch.from_numpy(img.astype(np.float32)), ih * ih_scale], dim=1)
            q = nets.head(level, x, e).numpy()
            for i in range(4):
                values = q[i, int(batch.holding[i])]
                assert a[i, level] == values.argmax(), (level, i)
                np.testing.assert_allclose(res.q_values[level - 1][i], values, atol=1e-5)
    assert not res.explored.any()


def test_fcn_act_decodes_theta_major_index():
    torch.manual_seed(0)
    cfg = make_cfg("model.architecture=fcn")
    policy = QActing(cfg)
    batch = make_batch(cfg, 2, np.random.default_rng(1))
    res = policy.act(obs_of(batch))
    assert res.q_values[0].shape == (2, 8, 90, 90)
    for i in range(2):
        k, px, py = np.unravel_index(res.q_values[0][i].argmax(), (8, 90, 90))
        assert tuple(res.actions[i]) == (px, py, k)


def test_epsilon_exploration():
    torch.manual_seed(0)
    cfg = make_cfg("env.action_space=6dof")
    policy = QActing(cfg)
    rng = np.random.default_rng(2)
    batch = make_batch(cfg, 24, rng)
    res = policy.act(obs_of(batch), epsilon=1.0, rng=rng)
    assert res.explored.all()
    heights = batch.heightmap[np.arange(24), res.actions[:, 0], res.actions[:, 1]]
    assert (heights > cfg.agent.explore_min_height).all()
    assert len({tuple(r) for r in res.actions[:, 2:]}) > 16  # the other indices vary
    flat = Observation(np.zeros((24, 90, 90), np.float32), batch.in_hand, batch.holding)
    res = policy.act(flat, epsilon=1.0, rng=rng)
    assert (
        len(np.unique(res.actions[:, 0] * 90 + res.actions[:, 1])) > 20
    )  # any pixel when nothing stands out
    greedy = policy.act(obs_of(batch))
    half = policy.act(obs_of(batch), epsilon=0.5, rng=rng)
    assert 4 < half.explored.sum() < 20
    assert np.array_equal(half.actions[~half.explored, :2], greedy.actions[~half.explored, :2])
    with pytest.raises(ValueError, match="rng"):
        policy.act(obs_of(batch), epsilon=0.1)


def _constant_outputs(nets, q1_bias, head_biases):
    """Make every network output a constant per head: zero the output layers' weights, set their biases."""
    with torch.no_grad():
        nets.nets[0].heads.layer.weight.zero_()
        nets.nets[0].heads.layer.bias.copy_(torch.tensor(q1_bias))
        for head, bias in zip(nets.nets[1:], head_biases, strict=True):
            head.out.layer.weight.zero_()
            head.out.layer.bias.copy_(torch.tensor(bias))


def hand_batch(cfg):
    rng = np.random.default_rng(3)
    batch = make_batch(cfg, 3, rng)
    batch.reward[:] = [0.0, 1.0, 0.0]
    batch.done[:] = [False, True, False]
    batch.next_holding[:] = [False, False, True]
    batch.holding[:] = [True, False, False]
    return batch


def test_nstep_target_on_hand_built_batch():
    cfg = make_cfg()
    agent = Agent(cfg)
    pick = [0.1, 0.5, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0]
    place = [0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9, 0.0]
    _constant_outputs(agent.target, [0.2, 0.7], [pick + place])
    t = agent._batch_tensors(hand_batch(cfg))
    ys = agent._targets(t)
    # r + 0.9·(1 − done)·max q̄2 of the head chosen by g': [0 + 0.9·0.5, 1 (done), 0 + 0.9·0.9]
    for y in ys:
        assert y.tolist() == pytest.approx([0.45, 1.0, 0.81], abs=1e-6)


def test_one_step_targets_on_hand_built_batch():
    cfg = make_cfg("agent.target=1step")
    agent = Agent(cfg)
    pick = [0.1, 0.5, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0]
    place = [0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9, 0.0]
    _constant_outputs(agent.target, [0.2, 0.7], [pick + place])
    ys = agent._targets(agent._batch_tensors(hand_batch(cfg)))
    # y1 = max q̄2(s, a1) with s's g = [1, 0, 0]; y2 = r + 0.9·(1 − done)·max q̄1(s') with g' = [0, 0, 1]
    assert ys[0].tolist() == pytest.approx([0.9, 0.5, 0.5], abs=1e-6)
    assert ys[1].tolist() == pytest.approx([0.18, 1.0, 0.63], abs=1e-6)


def test_six_dof_nstep_target_uses_last_level():
    cfg = make_cfg("env.action_space=6dof")
    agent = Agent(cfg)
    heads = [[0.0] * 16, [0.0] * 32, [0.0] * 14, [0.4] * 7 + [0.6] * 7]
    _constant_outputs(agent.target, [0.2, 0.7], heads)
    ys = agent._targets(agent._batch_tensors(hand_batch(cfg)))
    assert len(ys) == 5
    assert ys[4].tolist() == pytest.approx([0.36, 1.0, 0.54], abs=1e-6)


ALGOS = ["sdqfd", "dqfd", "adet", "dqn", "bc"]
COMBOS = [("asrse3", "xyt"), ("asrse3", "6dof"), ("fcn", "xyt")]


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("arch,space", COMBOS)
def test_update_metrics_for_every_algorithm(arch, space, algo):
    torch.manual_seed(0)
    cfg = make_cfg(f"model.architecture={arch}", f"env.action_space={space}", f"agent.algorithm={algo}")
    agent = Agent(cfg)
    batch = make_batch(cfg, 2, np.random.default_rng(4), expert=np.array([True, False]))
    before = [p.detach().clone() for p in agent.nets.parameters()]
    m = agent.update(batch)
    n_levels = 1 if arch == "fcn" else (2 if space == "xyt" else 5)
    assert all(np.isfinite(v) for v in m.values())
    assert m["step"] == 1.0 and m["expert_fraction"] == 0.5
    for i in range(1, n_levels + 1):
        assert (f"loss_td/q{i}" in m) == (algo != "bc")
        assert (f"loss_{algo}/q{i}" in m) == (algo != "dqn")
    assert f"q_pred/q{n_levels + 1}" not in m
    changed = [not torch.equal(a, b) for a, b in zip(before, agent.nets.parameters(), strict=True)]
    assert sum(changed) > len(changed) // 2
    res = agent.act(obs_of(batch))
    assert res.actions.shape == (2, 3 if space == "xyt" else 6)
    assert len(res.q_values) == n_levels


@pytest.mark.parametrize("algo", ALGOS)
def test_fcn_update_computes_unread_maps_nowhere_and_matches_the_full_pass(algo):
    """The FCN's loss runs the U-Net on every θ copy only for rows an imitation term reads (expert rows; none
    for DQN) and on the stored θ's copy elsewhere: same loss, Q statistics and updated weights (fp32) as
    running all eight copies of every row."""
    torch.manual_seed(0)
    cfg = make_cfg("model.architecture=fcn", f"agent.algorithm={algo}", "learner.precision=fp32")
    fast = Agent(cfg)
    full = copy.deepcopy(fast)
    full.fcn_partial_maps = False
    batch = make_batch(cfg, 3, np.random.default_rng(7), expert=np.array([True, False, False]))
    batch.action[:, 2] = [1, 4, 7]  # three different θ maps
    passes = {"fast": 0, "full": 0}  # rows through each online U-Net (the target nets are other modules)

    def count_rows(name: str):
        def hook(_module, args, _out) -> None:
            passes[name] += args[0].shape[0]

        return hook

    for name, agent in {"fast": fast, "full": full}.items():
        agent.nets.nets[0].unet.register_forward_hook(count_rows(name))
    m_fast, m_full = fast.update(batch), full.update(batch)
    assert passes["full"] == 3 * 8
    assert passes["fast"] == (3 if algo == "dqn" else 8 + 2)  # the expert row × 8 θ under an imitation term
    assert m_fast.keys() == m_full.keys()
    for key in m_full:
        if key != "q_max/q1":  # over the computed maps only (the stored θ's, on non-expert rows)
            assert m_fast[key] == pytest.approx(m_full[key], rel=1e-4, abs=1e-6), key
    for a, b in zip(fast.nets.parameters(), full.nets.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert Agent(make_cfg(f"agent.algorithm={algo}")).fcn_partial_maps is False  # ASRSE3: one q1 pass anyway


def test_update_reduces_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    cfg = make_cfg("learner.lr=0.001", "learner.target_update=1000")
    agent = Agent(cfg)
    batch = make_batch(cfg, 4, np.random.default_rng(5))
    first = agent.update(batch)["loss"]
    for _ in range(10):
        last = agent.update(batch)["loss"]
    assert last < 0.75 * first


def test_target_hard_copy_every_target_update_steps():
    torch.manual_seed(0)
    cfg = make_cfg("learner.target_update=2", "learner.lr=0.001")
    agent = Agent(cfg)
    batch = make_batch(cfg, 2, np.random.default_rng(6))
    w = lambda nets: nets.nets[1].out.layer.weight.detach().clone()  # noqa: E731
    initial = w(agent.target)
    assert torch.equal(initial, w(agent.nets))
    agent.update(batch)
    assert torch.equal(w(agent.target), initial) and not torch.equal(w(agent.nets), initial)
    agent.update(batch)
    assert torch.equal(w(agent.target), w(agent.nets))


def test_gradients_are_clamped_elementwise():
    torch.manual_seed(0)
    cfg = make_cfg("learner.grad_clamp=0.000001", "agent.algorithm=bc")
    agent = Agent(cfg)
    agent.update(make_batch(cfg, 2, np.random.default_rng(7)))
    grads = torch.cat([p.grad.flatten() for p in agent.nets.parameters() if p.grad is not None])
    assert grads.abs().max().item() <= 1e-6 and grads.abs().max().item() > 0


def test_state_dict_round_trip_continues_identically():
    torch.manual_seed(0)
    cfg = make_cfg("env.action_space=6dof", "learner.target_update=3")
    a = Agent(cfg)
    rng = np.random.default_rng(8)
    batches = [make_batch(cfg, 2, rng) for _ in range(4)]
    a.update(batches[0])
    a.update(batches[1])
    torch.manual_seed(123)
    b = Agent(cfg)
    b.load_state_dict(a.state_dict())
    assert b.step == 2
    for batch in batches[2:]:
        assert a.update(batch) == b.update(batch)
    for pa, pb in zip(a.state_dict()["target"].values(), b.state_dict()["target"].values(), strict=True):
        assert torch.equal(pa, pb)
    other = Agent(make_cfg("env.action_space=xyt"))
    with pytest.raises(ValueError, match="arch"):
        other.load_state_dict(a.state_dict())


def test_weights_round_trip_and_arch_refusal():
    torch.manual_seed(0)
    cfg = make_cfg()
    agent = Agent(cfg)
    agent.update(make_batch(cfg, 2, np.random.default_rng(9)))
    weights = agent.weights()
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in weights.values())
    policy = QActing(cfg, precision="bf16")  # the actor's CPU path: bf16 autocast, channels-last
    policy.load_weights(weights, arch=agent.arch)
    batch = make_batch(cfg, 3, np.random.default_rng(10))
    res = policy.act(obs_of(batch))
    assert res.q_values[0].dtype == np.float32
    np.testing.assert_allclose(res.q_values[0], agent.act(obs_of(batch)).q_values[0], atol=0.05)
    with pytest.raises(ValueError, match="arch"):
        policy.load_weights(weights, arch="0" * 16)
    bad = dict(weights)
    bad.pop(next(iter(bad)))
    with pytest.raises(ValueError, match="missing"):
        policy.load_weights(bad)


def test_bf16_update_keeps_losses_fp32_and_finite():
    torch.manual_seed(0)
    cfg = tiny_config("learner.precision=bf16")
    agent = Agent(cfg)
    batch = make_batch(cfg, 4, np.random.default_rng(11))
    assert agent.nets.channels_last
    with torch.autocast("cpu", dtype=torch.bfloat16):
        t = agent._batch_tensors(batch)
        qs = evaluate_chain(agent.nets, agent.encoder, t["hm"], t["ih"], t["g"], t["action"])
    assert all(q.dtype == torch.float32 for q in qs)
    m = agent.update(batch)
    assert np.isfinite(m["loss"]) and m["loss"] > 0


def test_bad_batch_is_rejected_with_field_name():
    cfg = make_cfg()
    agent = Agent(cfg)
    batch = make_batch(cfg, 2, np.random.default_rng(12))
    batch.action = batch.action[:, :2]
    with pytest.raises(ValueError, match="batch.action"):
        agent.update(batch)
    batch = make_batch(cfg, 2, np.random.default_rng(12))
    batch.next_in_hand = np.zeros((2, 3, 24, 24), np.float32)
    with pytest.raises(ValueError, match="batch.next_in_hand"):
        agent.update(batch)


def test_select_head_and_greedy_agree_with_evaluate():
    torch.manual_seed(0)
    cfg = make_cfg("env.action_space=6dof")
    policy = QActing(cfg)
    batch = make_batch(cfg, 3, np.random.default_rng(13))
    hm, ih, g = (torch.from_numpy(x) for x in (batch.heightmap, batch.in_hand, batch.holding))
    with torch.no_grad():
        action, qs = greedy_chain(policy.nets, policy.encoder, hm, ih, g)
        again = evaluate_chain(policy.nets, policy.encoder, hm, ih, g, action)
    for a, b in zip(qs, again, strict=True):
        torch.testing.assert_close(a, b)
    q = torch.arange(12.0).view(2, 2, 3)
    assert select_head(q, torch.tensor([True, False])).tolist() == [[3.0, 4.0, 5.0], [6.0, 7.0, 8.0]]

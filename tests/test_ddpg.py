"""The DDPG baseline (learner/ddpg.py): network shapes (the paper's ResNet-34 and the compact variant), the
continuous ↔ grid scaling, the config refusals, the snapped and masked target action, and a run through the
service. Whether DDPG learns one real 2s place offline is bench/ddpg_places.py (about 5 minutes)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import ROOT, run_cli, tiny_config

from actor.env.env import make
from actor.policy import LearnedPolicy
from common.actions import grid_from_config
from common.config import ConfigError, load_config
from common.episodes import read_episodes
from common.masks import action_mask, object_pixels
from common.transition import Transition, TransitionBatch
from learner.agent import random_actions
from learner.algorithms import arch_hash, make_agent
from learner.ddpg import BasicBlock, DDPGActing, DDPGAgent, DDPGNets, snap_to_mask, to_grid, to_unit
from learner.networks import parameter_count

pytestmark = pytest.mark.usefixtures("keep_torch_threads")


def _ddpg(*overrides: str):
    return tiny_config("agent.algorithm=ddpg", *overrides)


def test_paper_networks_are_resnet34_actor_and_critic_with_pick_and_place_heads():
    cfg = load_config(None, ["agent.algorithm=ddpg", "model.size=paper", "learner.device=cpu"])
    nets = DDPGNets(cfg)
    for net in (nets.actor, nets.critic):
        blocks = [m for m in net.scene.stages if isinstance(m, BasicBlock)]
        assert len(blocks) == 16  # 3 + 4 + 6 + 3: ResNet-34's basic blocks (+ the stem = 33 conv layers + FC)
        assert [blocks[i].conv2.out_channels for i in (0, 3, 7, 13)] == [64, 128, 256, 512]
        assert net.scene.features == 512 * 3 * 3 and net.hand.features == 64 * 9
        assert 21.2e6 < parameter_count(net.scene) < 21.4e6  # torchvision's resnet34 convs: 21.28 M
    assert nets.actor.fc[-1].out_features == 6  # two 3-vectors (x, y, θ): pick and place
    assert nets.critic.fc[-1].out_features == 2 and nets.critic.action[0].in_features == 3


def test_compact_shapes_head_selection_and_range():
    cfg = _ddpg("model.width=0.25")
    torch.manual_seed(0)
    nets = DDPGNets(cfg)
    b = 5
    hm = torch.rand(b, 90, 90) * 0.05
    ih = torch.rand(b, 1, 24, 24) * 0.03
    g = torch.tensor([0, 1, 0, 1, 1])
    a = nets.actor(hm, ih, g)
    assert a.shape == (b, 3) and bool((a.abs() <= 1).all())
    both = torch.tanh(nets.actor.fc(torch.cat([nets.actor.scene(hm), nets.actor.hand(ih)], 1))).view(b, 2, 3)
    torch.testing.assert_close(a, both[torch.arange(b), g])  # g selects the pick or place vector
    q = nets.critic(hm, ih, g, a)
    assert q.shape == (b,)
    assert not torch.allclose(q, nets.critic(hm, ih, 1 - g, a))


def test_scaling_to_the_workspace_and_the_mask():
    grid = make_config_grid()
    idx = np.array([[0, 0, 0], [89, 89, 7], [45, 10, 3]])
    unit = to_unit(torch.from_numpy(idx), grid).numpy()
    assert unit.min() >= -1 and unit.max() <= 1
    np.testing.assert_array_equal(to_grid(unit, grid), idx)
    np.testing.assert_array_equal(to_grid(np.array([[-5.0, 5.0, 0.0]]), grid), [[0, 89, 4]])
    fine = grid_from_config(load_config(ROOT / "deploy/configs/dqn-ddpg.yaml").env)
    assert fine.theta_bins == 180  # the preset's 1° θ: the paper's continuous θ, as fine as x and y
    assert to_grid(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), fine)[:, 2].tolist() == [
        0,
        90,
        179,
    ]
    idx = np.array([[3, 4, 0], [5, 6, 37], [7, 8, 179]])
    np.testing.assert_array_equal(to_grid(to_unit(torch.from_numpy(idx), fine).numpy(), fine), idx)
    allowed = np.zeros((1, 90, 90), bool)
    allowed[0, 60:63, 20:22] = True
    assert tuple(snap_to_mask(np.array([[0, 0, 2]]), allowed)[0]) == (60, 20, 2)
    assert tuple(snap_to_mask(np.array([[61, 21, 5]]), allowed)[0]) == (61, 21, 5)


def make_config_grid():
    return grid_from_config(_ddpg().env)


def test_ddpg_is_refused_outside_xyt_and_with_fcn():
    for bad in ("env.action_space=6dof", "model.architecture=fcn"):
        with pytest.raises(ConfigError, match="ddpg is the x-y-θ baseline"):
            load_config(None, ["agent.algorithm=ddpg", bad])


def test_dispatch_weights_and_actor_policy():
    cfg = _ddpg("agent.action_mask=objects")
    agent = make_agent(cfg)
    assert isinstance(agent, DDPGAgent) and arch_hash(cfg) == agent.arch != arch_hash(tiny_config())
    actor = LearnedPolicy(cfg, threads=None)
    assert isinstance(actor.chain, DDPGActing)
    actor.load_state(agent.weights(), version=1)
    env = make("2s", "xyt", seed=0)
    try:
        obs = env.reset()
    finally:
        env.close()
    res = actor.act(obs)
    assert object_pixels(obs.heightmap[None], 0.01, 4)[0][res.actions[0, 0], res.actions[0, 1]]
    noisy = actor.act(obs, 0.0, np.random.default_rng(0))
    assert noisy.actions.shape == (1, 3) and not noisy.explored.any()
    with pytest.raises(ValueError, match="do not fit"):
        actor.chain.load_weights({"actor.nope": np.zeros(1)})


def _real_2s_batch(cfg, episodes: int = 3) -> TransitionBatch:
    """Transitions of a few real 2s episodes, masked random picks and places executed in pybullet."""
    env, rng, rows = make("2s", "xyt", seed=7), np.random.default_rng(7), []
    try:
        for _ in range(episodes):
            obs, done, steps = env.reset(), False, 0
            while not done and steps < 4:
                holding = np.array([obs.holding])
                action = random_actions(obs.heightmap[None], env.grid, rng, cfg.agent, holding)[0]
                nxt, reward, done, _ = env.step(action)
                rows.append(Transition(obs, action, reward, done, nxt, 0, False))
                obs, steps = nxt, steps + 1
    finally:
        env.close()
    return TransitionBatch.stack(rows)


def test_the_target_critic_is_read_at_grid_valid_mask_allowed_actions():
    """μ̄(s') is snapped as an executed action is: every action the target critic sees in an update is a pixel
    centre and a θ bin (to_unit of to_grid gives it back) inside the s' row's mask. The target actor is pushed
    into the (0, 0) corner, off every 2s mask, so an unsnapped target action fails both checks."""
    cfg = _ddpg("agent.action_mask=objects", "learner.precision=fp32")
    torch.manual_seed(0)
    agent, batch = DDPGAgent(cfg), _real_2s_batch(cfg)
    assert batch.holding.any() and not batch.holding.all()  # picks and places, both mask reaches
    with torch.no_grad():
        agent.target.actor.fc[-1].bias.fill_(-3.0)
    seen = []
    hook = agent.target.critic.register_forward_hook(lambda _m, args, _out: seen.append(args[3].clone()))
    try:
        agent.update(batch)
    finally:
        hook.remove()
    (action,) = seen
    grid = agent.grid
    indices = to_grid(action.numpy(), grid)
    torch.testing.assert_close(to_unit(torch.from_numpy(indices), grid), action)
    allowed = action_mask(batch.next_heightmap, cfg.agent, batch.next_holding)
    assert allowed[np.arange(len(indices)), indices[:, 0], indices[:, 1]].all()
    assert not allowed[:, 0, 0].any()  # the corner the unsnapped action would have been read at


@pytest.mark.slow
def test_ddpg_trains_through_the_service_and_its_checkpoint_evaluates(tmp_path):
    """`asrse3 train` with the DDPG preset (replay, learner, an actor as processes; no demonstrations): the
    learner trains, newer actor weights reach the actor, episodes are recorded, and `asrse3 eval` runs the
    checkpoint."""
    run_dir = tmp_path / "run"
    sets = ["model.size=compact", "model.width=0.125", "learner.device=cpu", "learner.batch_size=8"]
    sets += ["learner.weights_every=2", "replay.min_size=8", "actor.epsilon_episodes=20", "run.name=ci-ddpg"]
    args = [
        "--config",
        str(ROOT / "deploy/configs/dqn-ddpg.yaml"),
        "--run-dir",
        str(run_dir),
        "--actors",
        "1",
    ]
    args += ["--episodes", "6", "--minutes", "2", "--json", *[a for s in sets for a in ("--set", s)]]
    done = run_cli("train", *args, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["episodes"] > 0 and summary["exit_codes"]["learner"] == [0]
    rows = read_episodes(run_dir / "episodes.csv")
    assert len(rows["episode"]) > 0 and rows["learner_step"].max() > 0
    assert rows["policy_version"].max() > rows["policy_version"].min(), "the actor never got newer weights"
    ev = run_cli(
        "eval", "--checkpoint", str(run_dir / "learner.ckpt"), "--episodes", "2", "--json", timeout=200
    )
    assert ev.returncode == 0, ev.stderr[-2000:]
    assert json.loads(ev.stdout.strip().splitlines()[-1])["episodes"] == 2

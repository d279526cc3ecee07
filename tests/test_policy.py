"""The actor's CPU policy: weights messages (arch hash, checksum, versions), greedy chain, ε schedule."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import tiny_config

from actor.policy import ArchitectureMismatch, LearnedPolicy, epsilon_at
from common.config import load_config
from common.transition import Observation
from common.wire import WireError, encode_weights
from learner.agent import Agent

pytestmark = pytest.mark.usefixtures("keep_torch_threads")


def _obs(seed: int, holding: bool = False, channels: int = 1) -> Observation:
    rng = np.random.default_rng(seed)
    hm = np.zeros((90, 90), np.float32)
    for _ in range(3):
        i, j = rng.integers(10, 80, 2)
        hm[i - 4 : i + 4, j - 4 : j + 4] = rng.uniform(0.02, 0.05)
    in_hand = (
        rng.uniform(0, 0.03, (channels, 24, 24)).astype(np.float32)
        if holding
        else np.zeros((channels, 24, 24), np.float32)
    )
    return Observation(hm, in_hand, holding)


def _message(agent: Agent, version: int = 1) -> bytes:
    return encode_weights(version, agent.step, agent.arch, agent.weights())


def test_policy_sets_one_torch_thread():
    LearnedPolicy(tiny_config())
    assert torch.get_num_threads() == 1


def test_apply_weights_then_act_equals_agent_greedy_chain():
    cfg = tiny_config()
    torch.manual_seed(1)
    agent = Agent(cfg)
    torch.manual_seed(2)
    policy = LearnedPolicy(cfg, threads=None)
    assert not policy.has_weights
    assert policy.apply(_message(agent, version=3))
    assert policy.version == 3 and policy.has_weights
    for seed, holding in [(0, False), (1, True), (2, False)]:
        obs = _obs(seed, holding)
        mine, theirs = policy.act(obs), agent.act(obs)
        np.testing.assert_array_equal(mine.actions, theirs.actions)
        q1 = mine.q_values[0][0]
        assert q1.shape == (90, 90)
        assert tuple(mine.actions[0, :2]) == np.unravel_index(q1.argmax(), q1.shape)
        assert mine.actions[0, 2] == mine.q_values[1][0].argmax()
        assert not mine.explored.any()


def test_6dof_chain_has_six_fields_and_matches_agent():
    cfg = tiny_config("env.action_space=6dof")
    agent = Agent(cfg)
    policy = LearnedPolicy(cfg, threads=None)
    policy.apply(_message(agent))
    obs = _obs(4, holding=True, channels=3)
    mine = policy.act(obs)
    assert mine.actions.shape == (1, 6)
    assert [q.shape[1] for q in mine.q_values[1:]] == [8, 16, 7, 7]
    np.testing.assert_array_equal(mine.actions, agent.act(obs).actions)


def test_refuses_weights_of_another_architecture():
    cfg = tiny_config()
    other = Agent(load_config(None, ["model.width=0.25", "learner.device=cpu"]))
    policy = LearnedPolicy(cfg, threads=None)
    before = {k: v.clone() for k, v in policy.chain.nets.state_dict().items()}
    with pytest.raises(ArchitectureMismatch, match="architecture"):
        policy.apply(_message(other))
    # a message that claims our hash but carries the other net's tensors is refused by shape
    with pytest.raises(ArchitectureMismatch):
        policy.apply(encode_weights(1, 0, policy.arch, other.weights()))
    assert policy.version == 0
    after = policy.chain.nets.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_refuses_bad_checksum():
    cfg = tiny_config()
    agent = Agent(cfg)
    data = bytearray(_message(agent))
    # flip one byte deep inside the tensor data (msgpack framing sits at the front)
    data[len(data) // 2] ^= 0xFF
    policy = LearnedPolicy(cfg, threads=None)
    with pytest.raises(WireError, match="checksum"):
        policy.apply(bytes(data))
    assert policy.version == 0


def test_older_or_equal_version_is_skipped():
    cfg = tiny_config()
    torch.manual_seed(0)
    new, old = Agent(cfg), Agent(cfg)
    policy = LearnedPolicy(cfg, threads=None)
    assert policy.apply(_message(new, version=5))
    assert not policy.apply(_message(old, version=4))
    assert not policy.apply(_message(old, version=5))
    assert policy.version == 5
    key = next(iter(new.weights()))
    np.testing.assert_array_equal(policy.chain.nets.state_dict()[key].numpy(), new.weights()[key])


def test_epsilon_random_actions_are_seeded_and_marked():
    cfg = tiny_config()
    policy = LearnedPolicy(cfg, threads=None)
    obs = _obs(7)
    a = policy.act(obs, epsilon=1.0, rng=np.random.default_rng(3))
    b = policy.act(obs, epsilon=1.0, rng=np.random.default_rng(3))
    assert a.explored.all()
    np.testing.assert_array_equal(a.actions, b.actions)
    # ε-random pixels lie on objects (heights above agent.explore_min_height)
    assert obs.heightmap[a.actions[0, 0], a.actions[0, 1]] > cfg.agent.explore_min_height


def test_epsilon_schedule_is_linear_over_run_episodes():
    cfg = load_config(
        None,
        ["actor.epsilon_start=0.5", "actor.epsilon_end=0.0", "actor.epsilon_episodes=100", "actor.count=2"],
    )
    assert epsilon_at(cfg, 0) == 0.5
    assert epsilon_at(cfg, 50) == pytest.approx(0.25)  # run episodes: actor.count does not scale them
    assert epsilon_at(cfg, 100) == 0.0
    assert epsilon_at(cfg, 1000) == 0.0
    assert epsilon_at(load_config(None, ["actor.epsilon_episodes=0", "actor.epsilon_end=0.1"]), 3) == 0.1


def test_weights_are_a_private_snapshot_not_views_of_the_live_parameters():
    agent = Agent(tiny_config())
    snapshot = agent.weights()
    live = agent.nets.state_dict()
    assert set(snapshot) == set(live)
    for key, array in snapshot.items():
        assert array.dtype == np.float32 and array.flags.c_contiguous
        assert not np.shares_memory(array, live[key].numpy())
    key = next(k for k, v in live.items() if v.is_floating_point())
    before = snapshot[key].copy()
    with torch.no_grad():
        live[key].add_(1.0)  # training goes on after the snapshot
    np.testing.assert_array_equal(snapshot[key], before)

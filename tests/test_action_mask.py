"""``agent.action_mask: objects`` (common/masks.py): every greedy and ε-random action, PICK and PLACE, lands
where the gripper is above an object, on real scenes of the simulator (2s, 4s, h2)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from conftest import tiny_config

from actor.env.env import make
from common.masks import object_pixels
from common.transition import Observation
from learner.agent import QActing, mask_q, random_actions

pytestmark = pytest.mark.usefixtures("keep_torch_threads")


def _scenes(task: str, n: int, seed: int) -> list[Observation]:
    """``n`` start scenes of ``task`` and, after a PICK on an object, the scene holding it (PLACE states)."""
    env = make(task, "xyt", seed=seed)
    rng = np.random.default_rng(seed)
    out: list[Observation] = []
    try:
        for _ in range(n):
            obs = env.reset()
            out.append(obs)
            picks = random_actions(obs.heightmap[None], env.grid, rng, tiny_config().agent)
            held, _, done, _ = env.step(picks[0])
            if held.holding and not done:
                out.append(held)
    finally:
        env.close()
    return out


def _window_max(hm: np.ndarray, px: int, py: int, w: int = 4) -> float:
    return float(hm[max(px - w, 0) : px + w, max(py - w, 0) : py + w].max())


def test_object_pixels_window_matches_a_direct_scan():
    rng = np.random.default_rng(0)
    hm = np.zeros((3, 30, 30), np.float32)
    hm[0, 5, 7] = 0.03
    hm[1, 0, 29] = 0.05
    hm[1, 20:23, 10:12] = 0.02
    for w in (0, 1, 4):
        mask = object_pixels(hm, 0.01, w)
        assert mask[2].all()  # nothing stands out: every pixel is allowed
        for b in (0, 1):
            for i, j in rng.integers(0, 30, (60, 2)):
                expect = hm[b, i, j] > 0.01 if w == 0 else _window_max(hm[b], i, j, w) > 0.01
                assert mask[b, i, j] == expect, (b, i, j, w)
    with pytest.raises(ValueError, match="shape"):
        object_pixels(hm[0], 0.01, 4)
    frozen = np.frombuffer(hm.tobytes(), np.float32).reshape(hm.shape)  # read-only, as a decoded message
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch warns on a non-writable array it is handed
        np.testing.assert_array_equal(object_pixels(frozen, 0.01, 4), object_pixels(hm, 0.01, 4))


def test_a_tensor_batch_is_masked_as_a_tensor_with_the_same_pixels():
    """The learner masks its (float16-stored) batches where they are, without a round trip through numpy."""
    rng = np.random.default_rng(1)
    hm = (rng.random((8, 90, 90)) < 0.002).astype(np.float32) * 0.03
    hm[3] = 0.0
    for w in (0, 1, 4):
        expect = object_pixels(hm, 0.01, w)
        got = object_pixels(torch.from_numpy(hm).half(), 0.01, w)
        assert isinstance(got, torch.Tensor) and got.dtype == torch.bool
        np.testing.assert_array_equal(got.numpy(), expect)


@pytest.mark.parametrize("architecture", ["asrse3", "fcn"])
def test_masked_greedy_and_random_actions_land_above_objects(architecture):
    cfg = tiny_config("agent.action_mask=objects", f"model.architecture={architecture}")
    obs = [o for task, seed in (("2s", 1), ("4s", 2), ("h2", 3)) for o in _scenes(task, 2, seed)]
    assert any(o.holding for o in obs) and not all(o.holding for o in obs)  # PICK and PLACE states
    rng = np.random.default_rng(4)
    off = 0
    for init in range(4):  # several random networks: each masked one must obey, some unmasked one must not
        torch.manual_seed(init)
        policy = QActing(cfg)
        free = QActing(tiny_config(f"model.architecture={architecture}"))
        free.nets.load_state_dict(policy.nets.state_dict())
        greedy, unmasked = policy.act(obs).actions, free.act(obs).actions
        explored = policy.act(obs, epsilon=1.0, rng=rng)
        assert explored.explored.all()
        for i, o in enumerate(obs):
            for a in (greedy[i], explored.actions[i]):
                assert _window_max(o.heightmap, a[0], a[1]) > cfg.agent.explore_min_height, (init, i, a)
            off += _window_max(o.heightmap, unmasked[i, 0], unmasked[i, 1]) <= cfg.agent.explore_min_height
    assert off > 0  # the same networks without the mask do choose empty floor: the mask is what holds


def test_masked_targets_ignore_floor_pixels():
    """The bootstrap max over s' ranges over the allowed actions only: a huge Q on the floor does not count."""
    cfg = tiny_config("agent.action_mask=objects", "agent.target=1step")
    policy = QActing(cfg)
    obs = _scenes("2s", 1, 5)[0]
    mask = policy._mask(obs.heightmap[None])
    assert mask is not None and 0 < int(mask.sum()) < 90 * 90
    q = torch.zeros(1, 90 * 90)
    floor = int((~mask.reshape(-1)).nonzero()[0])
    q[0, floor] = 100.0
    assert float(mask_q(q, mask).amax()) == 0.0
    assert float(mask_q(q, None).amax()) == 100.0

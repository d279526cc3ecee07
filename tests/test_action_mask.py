"""``agent.action_mask: objects`` (common/masks.py): every greedy and ε-random action, PICK and PLACE, lands
where the gripper (a PICK) or the held object (a PLACE, the widest heuristic-z window) meets an object, on real
scenes of the simulator (2s, 4s, h2); every action of 50 real expert episodes of 2s, 4s, h2 and h4 passes it,
while it still clears most of the workspace."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from conftest import mask_scenes, tiny_config

from actor.env import expert
from actor.env.env import make
from actor.expert_gen import run_episode
from common.config import EnvConfig, ExpertConfig
from common.geometry import PICK_WINDOW, PLACE_WINDOWS
from common.masks import PLACE_REACH, action_mask, object_pixels
from common.transition import Observation
from learner.agent import QActing, mask_q

pytestmark = pytest.mark.usefixtures("keep_torch_threads")
EXPERT_EPISODES = 50  # valid expert episodes per task


def _window_max(hm: np.ndarray, px: int, py: int, w: int = 4) -> float:
    return float(hm[max(px - w, 0) : px + w, max(py - w, 0) : py + w].max())


def _reach(o: Observation) -> int:
    return PLACE_REACH if o.holding else PICK_WINDOW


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
    windows = np.array([18, 0, 4])  # one window per row, in one call: what a batch of picks and places needs
    mixed = object_pixels(hm, 0.01, windows)
    for b, w in enumerate(windows):
        np.testing.assert_array_equal(mixed[b], object_pixels(hm[b : b + 1], 0.01, int(w))[0])
    for i, j in rng.integers(0, 30, (60, 2)):
        assert mixed[0, i, j] == (_window_max(hm[0], i, j, 18) > 0.01), (i, j)
    with pytest.raises(ValueError, match=">= 0"):
        object_pixels(hm, 0.01, np.array([4, -1, 4]))
    with pytest.raises(ValueError, match="one per row"):
        object_pixels(hm, 0.01, np.array([4, 4]))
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
    holding = rng.random(8) < 0.5
    cfg = tiny_config("agent.action_mask=objects").agent
    expect = action_mask(hm, cfg, holding)
    got = action_mask(torch.from_numpy(hm).half(), cfg, torch.from_numpy(holding))
    np.testing.assert_array_equal(got.numpy(), expect)
    for b in range(8):  # each row with its own reach: the place rows' wider window, the pick rows' 4 px
        np.testing.assert_array_equal(
            expect[b], object_pixels(hm[b : b + 1], 0.01, 18 if holding[b] else 4)[0]
        )
    with pytest.raises(ValueError, match="holding flag"):
        action_mask(hm, cfg)


@pytest.mark.parametrize("architecture", ["asrse3", "fcn"])
def test_masked_greedy_and_random_actions_land_above_objects(architecture):
    cfg = tiny_config("agent.action_mask=objects", f"model.architecture={architecture}")
    obs = [o for task, seed in (("2s", 1), ("4s", 2), ("h2", 3)) for o in mask_scenes(task, 2, seed)]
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
                assert _window_max(o.heightmap, a[0], a[1], _reach(o)) > cfg.agent.explore_min_height, (
                    init,
                    i,
                    a,
                )
            free_top = _window_max(o.heightmap, unmasked[i, 0], unmasked[i, 1], _reach(o))
            off += free_top <= cfg.agent.explore_min_height
    assert off > 0  # the same networks without the mask do choose empty floor: the mask is what holds


def test_masked_targets_ignore_floor_pixels():
    """The bootstrap max over s' ranges over the allowed actions only: a huge Q on the floor does not count."""
    cfg = tiny_config("agent.action_mask=objects", "agent.target=1step")
    policy = QActing(cfg)
    obs = mask_scenes("2s", 1, 5)[0]
    mask = policy._mask(obs.heightmap[None], np.array([obs.holding]))
    assert mask is not None and 0 < int(mask.sum()) < 90 * 90
    q = torch.zeros(1, 90 * 90)
    floor = int((~mask.reshape(-1)).nonzero()[0])
    q[0, floor] = 100.0
    assert float(mask_q(q, mask).amax()) == 0.0
    assert float(mask_q(q, None).amax()) == 100.0


def test_the_place_reach_is_the_widest_window_the_simulator_reads_for_a_held_object():
    """One definition (common.geometry): the simulator's place heuristic widens to it for a held brick."""
    env = make("h4", "xyt", seed=0)
    try:
        env.reset()
        env.step(expert.pick_action(env, next(i for i, o in enumerate(env.objects) if o.kind == "brick")))
        assert env.holding is not None and env.holding.kind == "brick"
        hm = np.zeros((90, 90), np.float32)
        hm[45, 45 + PLACE_REACH - 1] = 0.03  # at the edge of the brick's window around (45, 45)
        assert env.heuristic_z(hm, 45, 45, "place") == pytest.approx(0.03 + env.cfg.place_z_offset)
        assert env.heuristic_z(hm, 45, 45 - 1, "place") == pytest.approx(env.cfg.place_z_offset)
    finally:
        env.close()
    assert PLACE_REACH == max(PLACE_WINDOWS.values()) > PICK_WINDOW


@pytest.fixture(scope="module")
def expert_data() -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(heightmaps, holding, actions) of the states of ``EXPERT_EPISODES`` valid episodes of the project's
    deconstruction expert per task (real pybullet, actor.expert_gen's per-episode function)."""
    out = {}
    for task in ("2s", "4s", "h2", "h4"):
        batches = []
        for episode in range(2 * EXPERT_EPISODES):
            if len(batches) == EXPERT_EPISODES:
                break
            batch = run_episode(task, EnvConfig(task=task), ExpertConfig(), 7, episode).batch
            batches += [batch] if batch is not None else []
        assert len(batches) == EXPERT_EPISODES, f"{task}: {len(batches)} valid expert episodes"
        out[task] = tuple(
            np.concatenate([getattr(b, f) for b in batches]) for f in ("heightmap", "holding", "action")
        )
    return out


@pytest.mark.slow
@pytest.mark.parametrize("task", ["2s", "4s", "h2", "h4"])
def test_every_expert_action_passes_the_mask_which_still_clears_most_pixels(task, expert_data):
    """Every PICK and PLACE of the expert is allowed; the pick-only 4 px window (the former rule for both)
    forbids some of h2's and h4's places (the roof over the gap, the second base cube beside the first).
    Prints the fraction of the workspace the mask clears, picks and places apart."""
    hm, holding, action = expert_data[task]
    agent = tiny_config("agent.action_mask=objects").agent
    allowed = action_mask(hm, agent, holding)
    passed = allowed[np.arange(len(hm)), action[:, 0], action[:, 1]]
    old = object_pixels(hm, agent.explore_min_height, agent.mask_window)[
        np.arange(len(hm)), action[:, 0], action[:, 1]
    ]
    cleared = {
        kind: 1.0 - float(allowed[rows].mean()) for kind, rows in (("picks", ~holding), ("places", holding))
    }
    print(
        f"\n{task}: {int(passed[~holding].sum())}/{int((~holding).sum())} expert picks and "
        f"{int(passed[holding].sum())}/{int(holding.sum())} places pass (4 px window on places: "
        f"{int(old[holding].sum())}/{int(holding.sum())}); the mask clears {cleared['picks']:.1%} of the "
        f"pixels on picks, {cleared['places']:.1%} on places"
    )
    assert passed.all(), f"{task}: expert actions outside the mask at rows {np.nonzero(~passed)[0].tolist()}"
    assert old[~holding].all()  # picks keep the former rule
    if task in ("h2", "h4"):
        assert not old[holding].all()  # what the wider place reach is for
    assert cleared["picks"] > 0.7 and cleared["places"] > (0.5 if task != "h4" else 0.3), cleared

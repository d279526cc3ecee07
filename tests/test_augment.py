"""``learner.augment`` (learner/augment.py): quarter turns of sampled x-y-θ rows, checked against a per-row
reference and, in real pybullet, against the simulator: the turned action in the turned world gives the
turned outcome exactly for the turns the augmentation allows, and not for the ones it leaves out."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import random_batch, run_cli, tiny_config

from actor.env.env import BlockEnv, make
from common.config import ConfigError
from common.geometry import euler_zyx, quaternion_from_matrix
from common.transition import Observation, TransitionBatch
from learner.agent import Agent
from learner.augment import Augmenter, allowed_turns, augment_batch, turns_for
from learner.training import Trainer

pytestmark = pytest.mark.usefixtures("keep_torch_threads")

BINS, N = 8, 90
CENTRE = (0.5, 0.0)  # the default workspace's centre (x 0.35..0.65, y -0.15..0.15)
CUBES = [(0.45, -0.06, np.pi / 8), (0.56, 0.05, 0.7)]  # x, y, yaw of the 2s cubes: pick the first, stack
EXACT, CHANGED = 1e-4, 0.01  # m: heightmaps and in-hand images agree within EXACT or differ by > CHANGED


def _reference_turn(hm: np.ndarray, a: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """One row turned the slow way: ``np.rot90`` of its image and the pixel moved k times."""
    px, py = int(a[0]), int(a[1])
    for _ in range(k):
        px, py = N - 1 - py, px
    return np.rot90(hm, k), np.array([px, py, (a[2] + k * BINS // 2) % BINS])


def test_a_batch_turns_like_each_row_alone_and_four_turns_are_none():
    rng = np.random.default_rng(0)
    batch = random_batch(rng, 16)
    batch.arrays["action"] = np.stack(
        [rng.integers(0, N, 16), rng.integers(0, N, 16), rng.integers(0, 8, 16)], 1
    )
    k = rng.integers(0, 4, 16)
    out = augment_batch(batch, k, BINS)
    for i in range(16):
        hm, a = _reference_turn(batch.heightmap[i], batch.action[i], int(k[i]))
        np.testing.assert_array_equal(out.heightmap[i], hm)
        np.testing.assert_array_equal(out.next_heightmap[i], np.rot90(batch.next_heightmap[i], k[i]))
        np.testing.assert_array_equal(out.action[i], a)
    for name in (
        "in_hand",
        "next_in_hand",
        "holding",
        "next_holding",
        "reward",
        "done",
        "step_left",
        "expert",
    ):
        np.testing.assert_array_equal(out.arrays[name], batch.arrays[name])
    back = augment_batch(out, (4 - k) % 4, BINS)
    for name in ("heightmap", "next_heightmap", "action"):
        np.testing.assert_array_equal(back.arrays[name], batch.arrays[name])


def test_allowed_turns_keep_the_theta_wrap_even_and_places_unturned():
    theta = np.array([0, 3, 4, 7, 2, 6, 5])
    holding = np.array([False, False, False, False, False, True, True])
    after = np.array([True, True, True, True, False, False, False])  # row 4: a failed pick
    batch = TransitionBatch(
        action=np.stack([theta * 0, theta * 0, theta], 1), holding=holding, next_holding=after
    )
    strict = allowed_turns(batch, BINS)
    expect = [
        [1, 1, 0, 0],
        [1, 1, 0, 0],
        [1, 0, 0, 1],
        [1, 0, 0, 1],
        [1, 1, 1, 1],
        [1, 0, 0, 0],
        [1, 0, 0, 0],
    ]
    np.testing.assert_array_equal(strict, np.array(expect, bool))
    places = allowed_turns(batch, BINS, places=True)
    np.testing.assert_array_equal(places[5:], np.array([[1, 0, 0, 1], [1, 0, 0, 1]], bool))
    draws = np.stack([turns_for(batch, BINS, np.random.default_rng(s)) for s in range(400)])
    assert strict[np.arange(7), draws].all()
    assert 0.4 < (draws[:, 0] == 1).mean() < 0.6 and 0.15 < (draws[:, 4] == 2).mean() < 0.35


@pytest.mark.parametrize(
    "override, match",
    [("env.action_space=6dof", "xyt only"), ("env.theta_bins=7", "even env.theta_bins")],
)
def test_configs_where_a_turn_is_not_exact_are_refused(override, match):
    with pytest.raises(ConfigError, match=match):
        tiny_config("learner.augment=c4", override)
    assert tiny_config("learner.augment=c4_places", "model.architecture=fcn").learner.augment == "c4_places"


def _scene(k: int) -> tuple[BlockEnv, Observation]:
    """The 2s world with ``CUBES``, turned by k quarter turns about the workspace centre, settled."""
    env = make("2s", "xyt", seed=0)
    env.reset()
    _, grasp, _, _ = env.snapshot()
    cx, cy = CENTRE
    bodies = []
    for (x, y, yaw), obj in zip(CUBES, env.objects, strict=True):
        for _ in range(k):
            x, y, yaw = cx - (y - cy), cy + (x - cx), yaw + np.pi / 2
        pose = ((x, y, obj.half_extents[2] + 1e-4), quaternion_from_matrix(euler_zyx(yaw)))
        bodies.append((pose, ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))))
    env.restore((tuple(bodies), grasp, 0, None))
    env.world.settle(bodies=[o.body for o in env.objects])
    obs = Observation(env.heightmap(), np.zeros((1, 24, 24), np.float32), False)
    env.restore(env.snapshot()[:3] + (obs,))
    return env, obs


def _row(obs: Observation, action: np.ndarray, step: tuple) -> TransitionBatch:
    nxt, reward, done, _ = step
    return TransitionBatch(
        heightmap=obs.heightmap[None],
        in_hand=obs.in_hand[None],
        holding=np.array([obs.holding]),
        action=np.asarray(action)[None],
        reward=np.array([reward], np.float32),
        done=np.array([done]),
        next_heightmap=nxt.heightmap[None],
        next_in_hand=nxt.in_hand[None],
        next_holding=np.array([nxt.holding]),
        step_left=np.array([1]),
        expert=np.array([True]),
    )


def _gap(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max())


@pytest.mark.parametrize("pick_theta", [1, 5])  # both grasp the cube (yaw π/8); they wrap under other turns
def test_turned_rows_are_what_the_simulator_does_in_the_turned_world(pick_theta):
    env, obs = _scene(0)
    px, py = env.grid.xy_to_pixel(*CUBES[0][:2])
    qx, qy = env.grid.xy_to_pixel(*CUBES[1][:2])
    pick, place = (
        np.array([px + 2, py + 1, pick_theta]),
        np.array([qx, qy, 3]),
    )  # off-centre: an asymmetric hand
    first = env.step(pick)
    second = env.step(place)
    env.close()
    assert first[0].holding and second[3]["success"]
    pick_row, place_row = _row(obs, pick, first), _row(first[0], place, second)
    for k in (1, 2, 3):
        turned_pick, turned_place = (
            augment_batch(pick_row, np.array([k]), BINS),
            augment_batch(place_row, [k], BINS),
        )
        world, start = _scene(k)
        assert _gap(start.heightmap, turned_pick.heightmap[0]) < EXACT  # the world turns with its heightmap
        held, _, _, _ = world.step(turned_pick.action[0])
        assert held.holding and _gap(held.heightmap, turned_pick.next_heightmap[0]) < EXACT
        hand = _gap(held.in_hand, turned_pick.next_in_hand[0])
        pick_ok = bool(allowed_turns(pick_row, BINS)[0, k])
        assert (hand < EXACT) if pick_ok else (hand > CHANGED), (k, hand)  # exact exactly where allowed
        assert not allowed_turns(place_row, BINS)[0, k]  # c4 leaves PLACE rows unturned
        placed, _, _, info = world.step(turned_place.action[0])
        world.close()
        place_ok = bool(allowed_turns(place_row, BINS, places=True)[0, k])
        after = _gap(placed.heightmap, turned_place.next_heightmap[0])
        if pick_ok and place_ok:  # the held object as the in-hand image shows it: the turned outcome
            assert after < EXACT and info["success"], (k, after)
        elif pick_ok:  # this place turn wraps θ oddly: the cube lands elsewhere, c4_places does not use it
            assert after > CHANGED, (k, after)


def test_the_trainer_updates_on_the_turned_batch():
    """Trainer.train_step with c4 takes the same step as an update on Augmenter's turned batch."""
    cfg = tiny_config("learner.augment=c4")
    batch = random_batch(np.random.default_rng(3), 8)
    torch.manual_seed(0)
    trainer = Trainer(Agent(cfg), checkpoint=lambda: None, checkpoint_seconds=1e9)
    torch.manual_seed(0)
    direct, plain = Agent(cfg), Agent(cfg)
    plain.load_state_dict(direct.state_dict())
    turned = Augmenter(cfg).augment(batch, 0)
    assert not np.array_equal(turned.heightmap, batch.heightmap)
    trainer.train_step(batch)
    direct.update(turned)
    plain.update(batch)
    mine, same, other = (a.nets.state_dict() for a in (trainer.agent, direct, plain))
    assert all(torch.equal(mine[n], same[n]) for n in mine)
    assert not all(torch.equal(mine[n], other[n]) for n in mine)


def test_pretraining_with_c4_runs_end_to_end(expert_file, tmp_path):
    out = tmp_path / "c4.ckpt"
    sets = ["model.width=0.125", "learner.device=cpu", "learner.augment=c4", "learner.batch_size=8"]
    args = ["--expert", str(expert_file), "--steps", "30", "--out", str(out)]
    done = run_cli("pretrain", *args, *[x for s in sets for x in ("--set", s)], timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert out.is_file()

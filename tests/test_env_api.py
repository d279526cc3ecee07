"""BlockEnv / make: the interface of docs/environment.md §7, input validation, determinism, a scripted stack."""

from __future__ import annotations

import numpy as np
import pytest

from actor.env import TASK_NAMES, BlockEnv, make, tasks
from actor.env.objects import grasp_yaw
from common.actions import Pose
from common.transition import Observation


@pytest.fixture
def env():
    e = make("4s", seed=3)
    yield e
    e.close()


def _pick_action(env: BlockEnv, i: int) -> np.ndarray:
    pos = env.object_poses()[i][0]
    return env.grid.from_pose(Pose(pos[0], pos[1], 0.0, grasp_yaw(env.world.client, env.objects[i])))


def _place_on_action(env: BlockEnv, i: int) -> np.ndarray:
    pos = env.object_poses()[i][0]
    return env.grid.from_pose(Pose(pos[0], pos[1], 0.0, 0.0))


def test_task_names_cover_the_suite():
    assert {"2s", "4s", "h4", "imdis", "ramp-h3"} <= set(TASK_NAMES) and len(TASK_NAMES) == 18


def test_make_rejects_bad_arguments():
    with pytest.raises(ValueError, match="task"):
        make("5s")
    with pytest.raises(ValueError, match="no_such_option"):
        make("2s", no_such_option=1)
    with pytest.raises(ValueError, match="action_space"):
        make("2s", action_space="xyz")


def test_reset_observation(env):
    obs = env.reset()
    assert obs.heightmap.shape == (90, 90) and obs.heightmap.dtype == np.float32
    assert obs.in_hand.shape == (1, 24, 24) and not obs.in_hand.any() and obs.holding is False
    assert len(env.objects) == 4 and env.steps == 0 and env.holding is None
    assert obs.heightmap.max() == pytest.approx(0.03, abs=0.002)


def test_step_rejects_malformed_actions(env):
    env.reset()
    with pytest.raises(ValueError, match="px"):
        env.step([90, 0, 0])
    with pytest.raises(ValueError, match="theta"):
        env.step([10, 10, 8])
    with pytest.raises(ValueError, match="3 indices"):
        env.step([10, 10])
    with pytest.raises(ValueError, match="integer"):
        env.step([10.5, 10, 0])
    with pytest.raises(ValueError, match="primitive"):
        env.step([10, 10, 0], primitive="push")
    assert env.steps == 0


def test_scripted_stack_of_four(env):
    """The reference expert's construction: pick each loose cube at its yaw, place it on the base."""
    obs = env.reset()
    done, info, order = False, {}, [1, 2, 3]
    while not done:
        if env.holding is None:
            action = _pick_action(env, order[0])
        else:
            action = _place_on_action(env, 0)
            order.pop(0)
        before = obs.heightmap
        obs, reward, done, info = env.step(action)
        assert info["sim_steps"] > 0 and set(info["timing"]) == {"physics_s", "render_s", "python_s"}
        if info["primitive"] == "pick":
            assert info["grasped"] and obs.holding and obs.in_hand.any()
            np.testing.assert_array_equal(obs.in_hand, env.in_hand_image(before, action))
        else:
            assert not obs.holding and not obs.in_hand.any()
    assert info["success"] and reward == 1.0 and env.steps == 6 and info["invalid_reason"] is None
    assert obs.heightmap.max() == pytest.approx(0.12, abs=0.004)


def test_wrong_primitive_is_a_costly_no_op(env):
    obs = env.reset()
    obs2, reward, done, info = env.step(_pick_action(env, 1), primitive="place")
    assert info["sim_steps"] == 0 and env.steps == 1 and env.holding is None and not done
    np.testing.assert_array_equal(obs.heightmap, obs2.heightmap)
    env.step(_pick_action(env, 1))
    assert env.holding is env.objects[1]
    held = env.holding
    _, _, _, info = env.step(_pick_action(env, 2), primitive="pick")
    assert info["sim_steps"] == 0 and env.steps == 3 and env.holding is held


def test_step_cap_ends_episode():
    e = make("2s", seed=0, max_steps=2)
    e.reset()
    empty = e.grid.from_pose(Pose(0.36, 0.14, 0.0))  # a corner: nothing to grasp
    assert not e.step(empty)[2]
    _, reward, done, info = e.step(empty)
    assert done and reward == 0.0 and not info["success"]
    e.close()


def test_same_seed_same_observations():
    runs = []
    for _ in range(2):
        e = make("h3", seed=11)
        obs = [e.reset()]
        for i in (2, 0):
            obs.append(e.step(_pick_action(e, i) if e.holding is None else _place_on_action(e, i))[0])
        runs.append(obs)
        e.close()
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a.heightmap, b.heightmap)
        np.testing.assert_array_equal(a.in_hand, b.in_hand)
        assert a.holding == b.holding
    other = make("h3", seed=12)
    assert not np.array_equal(other.reset().heightmap, runs[0][0].heightmap)
    other.close()


@pytest.mark.parametrize("task", ["h3", "ramp-h2"])
def test_restart_equals_a_fresh_env(task):
    def run(e: BlockEnv) -> list[Observation]:
        obs = [e.reset()]
        for i in (2, 0):
            obs.append(e.step(_pick_action(e, i) if e.holding is None else _place_on_action(e, i))[0])
        return obs

    fresh = make(task, seed=11)
    want = run(fresh)
    fresh.close()
    reused = make(task, seed=5)
    run(reused)  # some history, then a restart must forget it
    reused.restart(11)
    for a, b in zip(want, run(reused), strict=True):
        np.testing.assert_array_equal(a.heightmap, b.heightmap)
        np.testing.assert_array_equal(a.in_hand, b.in_hand)
    reused.close()


def test_reset_goal_is_a_success_state():
    e = make("h4", seed=0)
    obs = e.reset_goal()
    assert obs.heightmap.max() == pytest.approx(0.12, abs=0.01)  # cubes, brick, cubes, roof
    assert tasks.is_success(e.world, e.spec, e.objects)
    e.close()


def test_heuristic_z(env):
    env.reset()
    pos = env.object_poses()[0][0]
    px, py = (int(v) for v in env.grid.xy_to_pixel(pos[0], pos[1]))
    hm = env.heightmap()
    assert env.heuristic_z(hm, px, py, "pick") == pytest.approx(0.015, abs=0.001)
    assert env.heuristic_z(hm, px, py, "place") == pytest.approx(0.045, abs=0.001)
    assert env.heuristic_z(np.zeros((90, 90), np.float32), px, py, "pick") == pytest.approx(0.01)


def test_six_dof_step_and_in_hand():
    e = make("2s", action_space="6dof", seed=1)
    obs = e.reset()
    assert obs.in_hand.shape == (3, 24, 24)
    pos = e.object_poses()[0][0]
    theta = grasp_yaw(e.world.client, e.objects[0])
    action = e.grid.from_pose(Pose(pos[0], pos[1], 0.02, theta, 0.0, 0.0))
    with pytest.raises(ValueError, match="6 indices"):
        e.step(action[:3])
    obs, _, _, info = e.step(action)
    assert info["grasped"] and obs.in_hand.shape == (3, 24, 24) and obs.in_hand.max() > 0
    e.close()


def test_perlin_noise_option():
    e = make("2s", seed=0, perlin_noise=0.005)
    clean = e.world.heightmap()
    noisy = e.heightmap()
    diff = noisy - clean
    assert 0 < np.abs(diff).max() <= 0.005 * 1.5 and diff.std() > 1e-4
    e.close()


def test_render_writes_scene_and_heightmap_png(tmp_path):
    from PIL import Image

    from actor.env.render import main

    out = tmp_path / "scene.png"
    assert main(["--task", "h2", "--seed", "0", "--out", str(out), "--goal"]) == 0
    with Image.open(out) as img:
        assert img.width > 2 * img.height > 600  # two panels side by side


def test_snapshot_restore_takes_an_action_back(env):
    """A tried pick or place is undone: poses, the grasp, the step count and the observation come back,
    and the restored episode goes on (the held cube is placed and released)."""
    obs = env.reset()
    snap = env.snapshot()
    poses = env.object_poses()
    env.step(_pick_action(env, 1))
    assert env.holding is env.objects[1]
    env.restore(snap)
    assert env.holding is None and env.steps == 0
    for (pos, quat), (pos0, quat0) in zip(env.object_poses(), poses, strict=True):
        np.testing.assert_allclose(pos, pos0, atol=1e-9)
        np.testing.assert_allclose(quat, quat0, atol=1e-9)
    obs2, _, _, info = env.step(_pick_action(env, 1))
    assert info["grasped"] and env.steps == 1
    held = env.snapshot()
    env.step(_place_on_action(env, 0))
    assert env.holding is None
    env.restore(held)
    assert env.holding is env.objects[1] and env.steps == 1
    _, _, _, info = env.step(_place_on_action(env, 0))
    assert not info["grasped"] and env.holding is None
    assert env.objects[1].body != env.objects[0].body and obs.heightmap.shape == obs2.heightmap.shape

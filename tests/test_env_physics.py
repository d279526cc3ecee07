"""The pybullet world, objects and gripper: heightmap values and orientation, grasping, toppling."""

from __future__ import annotations

import os

import numpy as np
import pybullet as p
import pytest

from actor.env.gripper import Gripper
from actor.env.objects import MESH_IDS, grasp_yaw, mesh_path, object_pose, spawn_object
from actor.env.world import World
from common.actions import ActionGrid, Pose
from common.config import EnvConfig
from common.geometry import euler_zyx, quaternion_from_matrix

UPRIGHT = (0.0, 0.0, 0.0, 1.0)


@pytest.fixture
def world():
    w = World(EnvConfig())
    yield w
    w.close()


def _spawn(world: World, kind: str, x: float, y: float, yaw: float = 0.0, **params):
    """An object resting (almost) on the floor; its half height depends on params, so spawn it twice."""
    rng, quat = np.random.default_rng(0), quaternion_from_matrix(euler_zyx(yaw))
    obj = spawn_object(world.client, kind, (x, y, 1.0), quat, rng, world.cfg, **params)
    p.resetBasePositionAndOrientation(
        obj.body, (x, y, obj.half_extents[2] + 1e-4), quat, physicsClientId=world.client
    )
    return obj


def test_random_meshes_exist():
    assert all(os.path.isfile(mesh_path(m)) for m in MESH_IDS)


def test_cube_top_reads_three_centimetres(world):
    cube = _spawn(world, "cube", 0.5, 0.0)
    world.settle(240)
    hm = world.heightmap()
    assert hm.shape == (90, 90) and hm.dtype == np.float32
    px, py = ActionGrid().xy_to_pixel(0.5, 0.0)
    top = hm[px - 3 : px + 4, py - 3 : py + 4]
    assert np.all(np.abs(top - 0.030) <= 0.001), top
    assert abs(float(hm[5, 5])) < 1e-4  # bare floor
    assert object_pose(world.client, cube)[0][2] == pytest.approx(0.015, abs=0.001)


def test_heightmap_orientation_matches_pixel_to_xy(world):
    """rows = x, columns = y, pixel centres: the cube occupies exactly the pixels whose centres it covers."""
    x, y = 0.4017, 0.1017  # edges half a pixel away from any pixel centre
    _spawn(world, "cube", x, y)
    world.settle(240)
    hm = world.heightmap()
    grid = ActionGrid()
    xs, ys = grid.pixel_to_xy(np.arange(90)[:, None], np.arange(90)[None, :])
    inside = (np.abs(xs - x) < 0.015) & (np.abs(ys - y) < 0.015)
    assert inside.sum() == 81
    np.testing.assert_array_equal(hm > 0.02, inside)
    rows, cols = np.nonzero(hm > 0.02)
    assert rows.mean() < 45 < cols.mean()  # low x → top rows; high y → right columns


def test_brick_and_roof_footprints(world):
    brick = _spawn(world, "brick", 0.45, -0.05)  # long axis = world y
    roof = _spawn(world, "roof", 0.55, 0.05, yaw=np.pi / 2)  # base along world x
    world.settle(240)
    hm = world.heightmap()
    grid = ActionGrid()
    rows, cols = np.nonzero(hm[:, :45] > 0.02)
    assert np.ptp(cols) + 1 == pytest.approx(27, abs=1) and np.ptp(rows) + 1 == pytest.approx(9, abs=1)
    px, py = grid.xy_to_pixel(0.55, 0.05)
    assert hm[px, py] == pytest.approx(0.03, abs=0.002)  # ridge
    assert hm[px - 10, py] < 0.012  # the slope near the eave
    assert grasp_yaw(world.client, brick) == pytest.approx(np.pi / 2, abs=1e-3)
    assert grasp_yaw(world.client, roof) == pytest.approx(0.0, abs=1e-3) or grasp_yaw(
        world.client, roof
    ) == pytest.approx(np.pi, abs=1e-3)


def test_random_shape_height_parameter(world):
    shape = _spawn(world, "random", 0.5, 0.0, mesh_id=27, height=0.03)
    assert 2 * shape.half_extents[2] == pytest.approx(0.03, abs=1e-6)
    world.settle(240)
    assert world.heightmap().max() == pytest.approx(0.03, abs=0.003)


def test_spawn_rejects_bad_params(world):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="kind"):
        spawn_object(world.client, "sphere", (0.5, 0, 0.1), UPRIGHT, rng, world.cfg)
    with pytest.raises(ValueError, match="mesh_id"):
        spawn_object(world.client, "random", (0.5, 0, 0.1), UPRIGHT, rng, world.cfg, mesh_id=3)
    with pytest.raises(ValueError, match="params"):
        spawn_object(world.client, "cube", (0.5, 0, 0.1), UPRIGHT, rng, world.cfg, size=(1, 1, 1))


def test_grasp_lifts_block_and_place_stacks_it(world):
    gripper = Gripper(world, world.cfg)
    a = _spawn(world, "cube", 0.45, 0.0, yaw=0.3)
    b = _spawn(world, "cube", 0.55, 0.05)
    world.settle(240)
    theta = grasp_yaw(world.client, a)
    held, steps = gripper.pick(Pose(0.45, 0.0, 0.015, theta), [a, b])
    assert held is a and gripper.holding is a and steps > 0
    assert object_pose(world.client, a)[0][2] > 0.1  # carried away with the gripper
    steps = gripper.place(Pose(0.55, 0.05, 0.045 + 0.001, 0.0))
    world.settle()
    assert gripper.holding is None and steps > 0
    pa, pb = object_pose(world.client, a)[0], object_pose(world.client, b)[0]
    assert pa[2] == pytest.approx(0.045, abs=0.002)
    assert np.hypot(*(pa - pb)[:2]) < 0.005


def test_failed_grasps(world):
    gripper = Gripper(world, world.cfg)
    brick = _spawn(world, "brick", 0.5, 0.0)  # long axis = world y, longer than the open jaws
    world.settle(240)
    assert gripper.pick(Pose(0.4, 0.1, 0.01, 0.0), [brick])[0] is None  # empty floor
    assert gripper.pick(Pose(0.5, 0.0, 0.015, 0.0), [brick])[0] is None  # jaws across the long side
    assert gripper.pick(Pose(0.5, 0.0, 0.015, grasp_yaw(world.client, brick)), [brick])[0] is brick


def test_misaligned_place_topples(world):
    gripper = Gripper(world, world.cfg)
    a = _spawn(world, "cube", 0.45, 0.0)
    b = _spawn(world, "cube", 0.55, 0.0)
    world.settle(240)
    assert gripper.pick(Pose(0.45, 0.0, 0.015, 0.0), [a, b])[0] is a
    gripper.place(Pose(0.55, 0.022, 0.046, 0.0))  # 2.2 cm off: the centre of mass overhangs the edge
    world.settle(480)
    assert object_pose(world.client, a)[0][2] < 0.03  # fell off


def test_squeezing_two_stacked_objects_holds_the_upper_one(world):
    gripper = Gripper(world, world.cfg)
    lower = _spawn(world, "cube", 0.5, 0.0)
    rng, size = np.random.default_rng(0), (0.03, 0.03, 0.012)
    upper = spawn_object(world.client, "random_brick", (0.5, 0.0, 0.0365), UPRIGHT, rng, world.cfg, size=size)
    world.settle(240)
    # top − 1.5 cm puts the finger tips 3 mm below the lower cube's top: the jaws squeeze both.
    held, _ = gripper.pick(Pose(0.5, 0.0, 0.042 - 0.015, 0.0), [lower, upper])
    assert held is upper


@pytest.mark.parametrize(("task", "space", "seeds"), [("ramp-4h1", "6dof", 15), ("imh2", "xyt", 20)])
def test_the_experts_centre_grasps_hold_on_the_ramp_and_the_roof(task, space, seeds):
    """Each object's centre grasp (``expert.pick_action``) in scattered construction scenes holds that object.
    At 5 N per finger one finger stalled against the object before the other touched it, and 14 of 120
    ramp-4h1 and 8 of 90 imh2 grasps closed on nothing (bench/grasp_reliability.py); at 40 N none did."""
    from actor.env.env import make
    from actor.env.expert import pick_action

    cfg = EnvConfig(task=task, action_space=space)
    held = tried = 0
    for seed in range(seeds):
        env = make(task, space, seed=1000 + seed, config=cfg)
        try:
            env.reset()
            for i, obj in enumerate(env.objects):
                snap = env.snapshot()
                env.step(pick_action(env, i))
                held += env.holding is not None and env.holding.body == obj.body
                tried += 1
                env.restore(snap)
        finally:
            env.close()
    assert tried - held <= 2, f"{tried - held} of {tried} centre grasps on {task} held nothing"

"""Tasks: specs, object sampling, scatter, goal structures and the success/validity predicates, all checked
on real pybullet scenes (hand-built positives and negatives for every task, docs/environment.md §3–§6.1)."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from actor.env import tasks
from actor.env.objects import spawn_object
from actor.env.predicates import Scene, centre_pose, reset_centre_pose
from actor.env.ramp import STRIP, Ramp, add_ramp, ramp_of, sample_ramp
from actor.env.world import World
from common.config import EnvConfig
from common.geometry import euler_zyx, quaternion_from_matrix

CFG = EnvConfig()
X0, Y0 = 0.5, 0.0
CUBE = 0.03
GAP = 0.065  # base centre distance of h2/h3/h4
GAP_IM = 0.082


@pytest.fixture(scope="module")
def world():
    w = World(CFG)
    yield w
    w.close()


def build(world: World, items: list, settle: bool = True, ramp: Ramp | None = None) -> list:
    """Spawn ``(kind, (x, y, z_bottom), rotation[, params])`` items, bottoms 0.5 mm above z_bottom; rotation
    is a yaw or a 3×3 matrix. Settles unless told not to."""
    world.remove_all_objects()
    if ramp is not None:
        add_ramp(world, ramp)
    rng = np.random.default_rng(0)
    objs = []
    for kind, (x, y, zb), rot, *params in items:
        obj = spawn_object(
            world.client, kind, (10.0 + len(objs), 0, 1), (0, 0, 0, 1), rng, CFG, **(params or [{}])[0]
        )
        r = euler_zyx(rot) if np.isscalar(rot) else np.asarray(rot)
        pos = np.array([x, y, zb + obj.half_extents[2] + 0.0005])
        reset_centre_pose(world.client, obj.body, pos, np.asarray(quaternion_from_matrix(r)))
        objs.append(obj)
    if settle:
        world.settle(240)
    return objs


def success(world: World, task: str, objs: list) -> bool:
    return tasks.is_success(world, tasks.TASKS[task], objs)


def cube_stack(n: int, top_offset: float = 0.0, x: float = X0) -> list:
    return [("cube", (x + (top_offset if i == n - 1 else 0.0), Y0, i * CUBE), 0.0) for i in range(n)]


LONG = -np.pi / 2  # yaw laying a brick's or roof's long axis (body y) along world x
BASES = [("cube", (X0 - GAP / 2, Y0, 0.0), 0.0), ("cube", (X0 + GAP / 2, Y0, 0.0), 0.0)]
FAR = (0.6, 0.1, 0.0)


def shapes(height: float, z: float = 0.0, gap: float = GAP_IM, mesh: int = 2) -> list:
    return [("random", (X0 + s * gap / 2, Y0, z), 0.0, {"mesh_id": mesh, "height": height}) for s in (-1, 1)]


# -- specs and sampling ----------------------------------------------------------------------------------


def test_task_table():
    flat = ["2s", "4s", "4h1", "5h1", "h2", "h3", "h4", "imdis", "imran", "imh2", "imh3"]
    ramps = ["ramp-4s", "ramp-4h1", "ramp-h2", "ramp-h3", "ramp-h4", "ramp-imh2", "ramp-imh3"]
    assert list(tasks.TASK_NAMES) == flat + ramps
    for name, spec in tasks.TASKS.items():
        assert spec.max_steps == (20 if spec.structure == "h4" else 10)
        assert spec.ramp == name.startswith("ramp-")
        big = [k in tasks.BIG_KINDS for k in spec.objects]
        assert big == sorted(big, reverse=True), "big objects come first"
    assert tasks.TASKS["ramp-h3"].objects == tasks.TASKS["h3"].objects == ("roof", "brick", "cube", "cube")
    assert tasks.TASKS["5h1"].objects.count("cube") == 4 and tasks.TASKS["imdis"].objects.count("random") == 4
    with pytest.raises(ValueError, match="unknown task 'h5'"):
        tasks.get_task("h5")


def test_sample_objects_ranges_and_determinism():
    rng = np.random.default_rng(1)
    z_scales = [
        params["z_scale"]
        for _ in range(200)
        for kind, params in tasks.sample_objects(tasks.TASKS["imdis"], rng)
        if kind == "random"
    ]
    assert set(z_scales) == {1.0, 2.0} and 0.2 < np.mean(np.array(z_scales) == 2.0) < 0.3
    for _ in range(20):
        heights = [p_["height"] for _, p_ in tasks.sample_objects(tasks.TASKS["imran"], rng)[1:]]
        assert np.allclose([heights[0] + heights[1], heights[2] + heights[3]], 0.045)
        assert all(0.015 <= h <= 0.03 for h in heights)
        objs = tasks.sample_objects(tasks.TASKS["imh3"], rng)
        assert [k for k, _ in objs] == ["roof", "random_brick", "random", "random"]
        length, width, height = objs[1][1]["size"]
        assert 0.075 <= length <= 0.105 and 0.025 <= width <= 0.035 and 0.02 <= height <= 0.035
        assert all(0.03 <= params["height"] <= 0.033 for _, params in objs[2:])
    a = tasks.sample_objects(tasks.TASKS["imdis"], np.random.default_rng(5))
    assert a == tasks.sample_objects(tasks.TASKS["imdis"], np.random.default_rng(5))


# -- hand-built scenes: one positive and at least one negative per task ---------------------------------

SCENES = {
    "2s": [(cube_stack(2), True), (BASES, False), (cube_stack(2, top_offset=0.02), False)],
    "4s": [
        (cube_stack(4, top_offset=0.01), True),
        (cube_stack(4, top_offset=0.02), False),  # the 2 cm example of the brief (unsettled: it would fall)
        (cube_stack(3) + [("cube", FAR, 0.0)], False),
    ],
    "4h1": [
        (cube_stack(3) + [("triangle", (X0, Y0, 3 * CUBE), 0.3)], True),
        (cube_stack(3) + [("triangle", (X0, Y0, 3 * CUBE), euler_zyx(0.0, 0.0, np.pi / 2))], False),  # tipped
        (cube_stack(3) + [("triangle", FAR, 0.0)], False),
    ],
    "5h1": [
        (cube_stack(4) + [("triangle", (X0, Y0, 4 * CUBE), 0.0)], True),
        (cube_stack(3) + [("cube", FAR, 0.0), ("triangle", (X0, Y0, 3 * CUBE), 0.0)], False),
    ],
    "h2": [
        (BASES + [("roof", (X0, Y0, CUBE), LONG)], True),
        ([BASES[0], ("cube", FAR, 0.0), ("roof", (X0 - GAP / 2, Y0, CUBE), LONG)], False),  # roof on one cube
        (cube_stack(2) + [("roof", (X0, Y0, 2 * CUBE), LONG)], False),  # bases not separate
    ],
    "h3": [
        (BASES + [("brick", (X0, Y0, CUBE), LONG), ("roof", (X0, Y0, 2 * CUBE), LONG)], True),
        (BASES + [("brick", (X0, Y0, CUBE), LONG), ("roof", (X0 + 0.035, Y0, 2 * CUBE), LONG)], False),  # off
        (BASES + [("brick", (X0, Y0, CUBE), LONG), ("roof", (0.6, 0.08, 0.0), 0.0)], False),
    ],
    "h4": [
        (
            BASES
            + [("brick", (X0, Y0, CUBE), LONG)]
            + [("cube", (x, y, 2 * CUBE), 0.0) for _, (x, y, _), _ in BASES]
            + [("roof", (X0, Y0, 3 * CUBE), LONG)],
            True,
        ),
        (
            BASES
            + [("brick", (X0, Y0, CUBE), LONG), ("roof", (X0, Y0, 2 * CUBE), LONG)]
            + [("cube", (0.6, y, 0.0), 0.0) for y in (-0.1, 0.1)],
            False,
        ),
    ],
    "imdis": [
        (shapes(2 * 0.0143) + [("roof", (X0, Y0, 2 * 0.0143), LONG)], True),
        (shapes(0.0143) + [("roof", (X0, Y0, 0.0143), LONG)], False),  # roof too low on two short shapes
    ],
    "imran": [
        (shapes(0.025) + shapes(0.02, z=0.025) + [("roof", (X0, Y0, 0.045), LONG)], True),
        # Each base only one shape high: the roof sits on top of both but below 5.4 cm.
        (
            shapes(0.025)
            + [("random", (0.6, y, 0.0), 0.0, {"mesh_id": 2, "height": 0.02}) for y in (-0.1, 0.1)]
            + [("roof", (X0, Y0, 0.025), LONG)],
            False,
        ),
    ],
    "imh2": [
        (shapes(0.031) + [("roof", (X0, Y0, 0.031), LONG)], True),
        (shapes(0.031) + [("roof", (0.6, 0.08, 0.0), 0.0)], False),
    ],
    "imh3": [
        (
            shapes(0.031)
            + [("random_brick", (X0, Y0, 0.031), LONG, {"size": (0.1, 0.03, 0.025)})]
            + [("roof", (X0, Y0, 0.056), LONG)],
            True,
        ),
        (
            shapes(0.031)
            + [("random_brick", (0.6, 0.1, 0.0), 0.0, {"size": (0.1, 0.03, 0.025)})]
            + [("roof", (X0, Y0, 0.031), LONG)],
            False,
        ),
    ],
}


@pytest.mark.parametrize(
    ("task", "index"), [(t, i) for t, cases in SCENES.items() for i in range(len(cases))]
)
def test_hand_built_scene(world, task, index):
    items, expected = SCENES[task][index]
    settle = not (task in ("2s", "4s") and not expected)  # the offset stacks would topple when settled
    objs = build(world, items, settle=settle)
    assert success(world, task, objs) is expected


def test_tipped_triangle_and_roof_are_invalid(world):
    objs = build(world, SCENES["4h1"][1][0])
    assert tasks.invalid_reason(world, tasks.TASKS["4h1"], objs) == "triangle tipped over"
    objs = build(world, BASES + [("roof", (X0, Y0, CUBE), euler_zyx(LONG, 0.0, np.pi))], settle=False)
    assert tasks.invalid_reason(world, tasks.TASKS["h2"], objs) == "roof tipped over"
    assert not success(world, "h2", objs)  # upside down on both cubes is no house
    objs = build(world, SCENES["h2"][0][0])
    assert tasks.invalid_reason(world, tasks.TASKS["h2"], objs) is None


def test_leaving_the_workspace_is_invalid_unless_held(world):
    objs = build(world, [("cube", (0.5, 0.0, 0.0), 0.0), ("cube", (0.68, 0.0, 0.0), 0.0)])
    assert tasks.invalid_reason(world, tasks.TASKS["2s"], objs) == "cube left the workspace"
    assert tasks.invalid_reason(world, tasks.TASKS["2s"], objs, held=objs[1]) is None


def test_stack_predicate_rejects_a_floating_gap(world):
    # A cube hovering 5 mm above another touches nothing: no stack.
    objs = build(world, [("cube", (X0, Y0, 0.0), 0.0), ("cube", (X0, Y0, CUBE + 0.005), 0.0)], settle=False)
    assert not success(world, "2s", objs)


# -- ramp -------------------------------------------------------------------------------------------------


def test_ramp_geometry_matches_the_boards(world):
    rng = np.random.default_rng(3)
    for _ in range(3):
        ramp = sample_ramp(rng, CFG)
        assert 0.02 <= min(ramp.inner) and max(ramp.inner) <= 0.10 and max(ramp.slope) <= np.deg2rad(30)
        world.remove_all_objects()
        added = add_ramp(world, ramp)
        recovered = ramp_of(world)
        assert np.allclose(recovered.inner, ramp.inner) and np.allclose(recovered.slope, ramp.slope)
        assert np.allclose(recovered.height, ramp.height)
        assert np.isclose(np.cos(2 * (recovered.yaw - ramp.yaw)), 1.0)  # yaw is defined modulo π
        assert recovered.bodies == added.bodies
        xy = rng.uniform([0.35, -0.15], [0.65, 0.15], size=(300, 2))
        z, normal = ramp.surface(xy)
        hits = p.rayTestBatch(
            [[x, y, 1.0] for x, y in xy], [[x, y, -1.0] for x, y in xy], physicsClientId=world.client
        )
        hit_z = np.array([h[3][2] for h in hits])
        hit_n = np.array([h[4] for h in hits])
        _, across = ramp.across(xy)
        away = np.minimum(np.abs(across - ramp.inner[0]), np.abs(across + ramp.inner[1])) > 0.002  # off edges
        assert np.abs(hit_z - z)[away].max() < 1e-3
        assert np.abs(hit_n - normal)[away].max() < 1e-3
        assert np.all(ramp.on_strip(xy) == (ramp.region(xy) == STRIP))


def test_flat_world_has_no_ramp(world):
    world.remove_all_objects()
    assert ramp_of(world) is None


def test_roof_lying_on_a_board_is_not_tipped(world):
    ramp = Ramp(
        0.0, (0.04, 0.04), (np.deg2rad(25), np.deg2rad(25)), (0.0, 0.0), (X0, Y0), CFG.ramp_board_size
    )
    q = np.array([X0, 0.1])
    z, normal = ramp.surface(q)
    objs = build(world, [("roof", (*q, z), ramp.frame(0) @ euler_zyx(0.4))], settle=False, ramp=ramp)
    reset_centre_pose(
        world.client,
        objs[0].body,
        np.array([*q, z]) + 0.016 * normal,
        np.asarray(quaternion_from_matrix(ramp.frame(0) @ euler_zyx(0.4))),
    )
    world.settle(240)
    assert tasks.invalid_reason(world, tasks.TASKS["ramp-h2"], objs) is None
    # The same 25° tilt on the flat floor is a tipped roof.
    objs = build(world, [("roof", (X0, Y0, 0.02), ramp.frame(0))], settle=False)
    assert tasks.invalid_reason(world, tasks.TASKS["h2"], objs) == "roof tipped over"


# -- goal structures and scatter, every task --------------------------------------------------------------


def _xy(world: World, objs: list) -> np.ndarray:
    return np.array([centre_pose(world.client, o.body)[0][:2] for o in objs])


@pytest.mark.parametrize("task", tasks.TASK_NAMES)
def test_build_goal_succeeds_and_scatter_does_not(world, task):
    spec = tasks.TASKS[task]
    for seed in range(2):
        rng = np.random.default_rng(seed)
        objs = tasks.build_goal(world, spec, rng, CFG)
        assert [o.kind for o in objs] == list(spec.objects)
        assert tasks.is_success(world, spec, objs), f"{task} goal, seed {seed}"
        assert tasks.invalid_reason(world, spec, objs) is None
        if spec.ramp:
            ramp = ramp_of(world)
            bases = [o for o in objs if o.kind in ("cube", "random")]
            assert ramp.on_strip(_xy(world, bases)).all(), "ramp goal bases stand on the strip"

        objs = tasks.scatter(world, spec, rng, CFG)
        assert [o.kind for o in objs] == list(spec.objects)
        assert not tasks.is_success(world, spec, objs)
        assert tasks.invalid_reason(world, spec, objs) is None
        xy = _xy(world, objs)
        big = np.array([o.kind in tasks.BIG_KINDS for o in objs])
        need = np.where(big[:, None] | big[None], CFG.scatter_min_distance_big, CFG.scatter_min_distance)
        dist = np.linalg.norm(xy[:, None] - xy[None], axis=2)
        off = ~np.eye(len(objs), dtype=bool)
        # Dropped objects barely move on the floor; on the slopes they settle, random shapes also roll.
        slack = 0.002 if not spec.ramp and "random" not in spec.objects else 0.035
        assert np.all(dist[off] >= need[off] - slack), f"{task} scatter distances, seed {seed}"


@pytest.mark.parametrize("task", ["imh3", "ramp-h4"])
def test_same_seed_same_scene(task):
    def poses(w: World, objs: list) -> np.ndarray:
        return np.concatenate([np.concatenate(centre_pose(w.client, o.body)) for o in objs])

    runs = []
    for _ in range(2):
        w = World(CFG)
        try:
            rng = np.random.default_rng(7)
            goal = poses(w, tasks.build_goal(w, tasks.TASKS[task], rng, CFG))
            runs.append(np.concatenate([goal, poses(w, tasks.scatter(w, tasks.TASKS[task], rng, CFG))]))
        finally:
            w.close()
    assert np.array_equal(runs[0], runs[1])


@pytest.mark.parametrize("task", ["imdis", "imran"])
def test_low_roof_fails_only_on_height(world, task):
    """The negative improvise scenes do have the roof on top of two shapes: only its height fails them."""
    objs = build(world, SCENES[task][1][0])
    sc = Scene(world.client, objs, [world.plane])
    roof, a, b = objs[-1], objs[0], objs[1]
    assert sc.on_top(roof, a) and sc.on_top(roof, b) and sc.upright(roof)
    assert not success(world, task, objs)


@pytest.mark.parametrize("task", ["imran", "imdis"])
def test_goal_bases_stand_without_the_roof(world, task):
    """Stacked random-shape bases are built so that they stand alone: lifting the roof off leaves them."""
    spec = tasks.TASKS[task]
    for seed in range(3):
        objs = tasks.build_goal(world, spec, np.random.default_rng(seed), CFG)
        if not tasks.is_success(world, spec, objs):
            continue  # reset_goal would draw again
        bases = [o for o in objs if o.kind == "random"]
        before = _xy(world, bases)
        reset_centre_pose(
            world.client, objs[0].body, np.array([2.0, 2.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0])
        )
        world.settle(240, bodies=[o.body for o in bases])
        assert np.abs(_xy(world, bases) - before).max() < 0.005, f"{task} seed {seed}"

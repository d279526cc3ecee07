"""The block-construction tasks (docs/environment.md §3–§6.1): objects, initial scatter, goal structures, success.

Each task names its objects (big ones first: the scatter places them first), its step cap, whether it uses the
ramp workspace, and the flat task whose success rule and goal structure it shares (``structure``: a ramp task
builds the same structure as its flat twin, only on the strip between the boards).

- ``scatter``: a construction episode's start: objects spread over the workspace (on a ramp task on the
  boards, lying flat on the slope, or on the strip), dropped from ``drop_height`` and settled.
- ``build_goal``: a deconstruction episode's start: the goal structure at a random floor pose (on the strip
  for ramp tasks), settled. Physics may spoil it; the caller checks ``is_success`` and retries.
- ``is_success`` / ``invalid_reason``: the checks after each settled step.

Everything draws from the caller's ``numpy.random.Generator`` in a fixed order, so a seed fixes an episode.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from actor.env.objects import MESH_IDS, RANDOM_BRICK_HIGH, RANDOM_BRICK_LOW, SimObject, spawn_object
from actor.env.predicates import UPRIGHT_MAX_TILT, Scene, centre_pose, reset_centre_pose
from actor.env.ramp import STRIP, Ramp, add_ramp, ramp_of, sample_ramp
from actor.env.world import World
from common.config import EnvConfig
from common.geometry import euler_zyx, quaternion_from_matrix

BIG_KINDS = frozenset({"brick", "roof", "random_brick"})
LONG_KINDS = BIG_KINDS  # long axis = body y
# Shape heights of the improvise tasks (docs/environment.md §4, the paper's appendix).
IMDIS_TALL_PROBABILITY = 0.25  # z_scale 2 (else 1)
IMDIS_TALL_MIN_HEIGHT = 0.0215  # between the ≈1.43 cm (z_scale 1) and ≈2.86 cm (z_scale 2) shapes
IMRAN_BASE_HEIGHT = 0.045  # each base pair: heights s and 0.045 − s
IMRAN_LOW_HEIGHT = (0.015, 0.03)  # s ~ U(1.5, 3) cm
IMH_HEIGHT = (0.03, 0.033)
# Success thresholds on the roof centre's height and tilt (docs/environment.md §4).
IMDIS_ROOF_MIN_Z = 0.042
IMRAN_ROOF_MIN_Z = 0.054
IMRAN_ROOF_MAX_TILT = np.deg2rad(9.0)
# Vertical clearance between the levels of a spawned goal structure, so nothing starts interpenetrating.
LEVEL_GAP = 0.001
PLACEMENT_CANDIDATES = 256
# Goal columns of stacked random shapes: tries, and how far (x-y) a shape may slide while they settle.
STABLE_STACK_TRIES = 6
STABLE_STACK_SLIDE = 0.002
PLACEMENT_TRIES = 50
PARK = np.array([10.0, 0.0, 1.0])  # where objects wait between spawning and placement


@dataclass(frozen=True)
class TaskSpec:
    """One task: its objects (kinds, big first), step cap, workspace, and the structure it builds."""

    name: str
    objects: tuple[str, ...]
    max_steps: int
    ramp: bool
    structure: str


_FLAT_OBJECTS = {
    "2s": ("cube",) * 2,
    "4s": ("cube",) * 4,
    "4h1": ("triangle",) + ("cube",) * 3,
    "5h1": ("triangle",) + ("cube",) * 4,
    "h2": ("roof", "cube", "cube"),
    "h3": ("roof", "brick", "cube", "cube"),
    "h4": ("roof", "brick") + ("cube",) * 4,
    "imdis": ("roof",) + ("random",) * 4,
    "imran": ("roof",) + ("random",) * 4,
    "imh2": ("roof", "random", "random"),
    "imh3": ("roof", "random_brick", "random", "random"),
}
_RAMP_TASKS = ("4s", "4h1", "h2", "h3", "h4", "imh2", "imh3")

TASKS: dict[str, TaskSpec] = {
    name: TaskSpec(name, objs, 20 if name == "h4" else 10, False, name)
    for name, objs in _FLAT_OBJECTS.items()
}
TASKS.update(
    {
        f"ramp-{name}": TaskSpec(f"ramp-{name}", TASKS[name].objects, TASKS[name].max_steps, True, name)
        for name in _RAMP_TASKS
    }
)
TASK_NAMES = tuple(TASKS)


def get_task(name: str) -> TaskSpec:
    """The spec of task ``name``; ValueError naming the known tasks otherwise."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r} (known: {', '.join(TASK_NAMES)})")
    return TASKS[name]


class NoRoomError(RuntimeError):
    """No placement satisfying the distance rules was found."""


# -- objects ----------------------------------------------------------------------------------------------


def sample_objects(spec: TaskSpec, rng: np.random.Generator) -> list[tuple[str, dict]]:
    """Kinds and per-episode ``spawn_object`` params of the task's objects, in ``spec.objects`` order."""
    n_random = spec.objects.count("random")
    mesh_ids = rng.choice(MESH_IDS, size=n_random)
    if spec.structure == "imdis":
        shape = [{"z_scale": 2.0 if tall else 1.0} for tall in rng.random(n_random) < IMDIS_TALL_PROBABILITY]
    elif spec.structure == "imran":
        low = rng.uniform(*IMRAN_LOW_HEIGHT, size=n_random // 2)
        shape = [{"height": float(h)} for s in low for h in (s, IMRAN_BASE_HEIGHT - s)]
    else:
        shape = [{"height": float(h)} for h in rng.uniform(*IMH_HEIGHT, size=n_random)]
    out: list[tuple[str, dict]] = []
    k = 0
    for kind in spec.objects:
        if kind == "random":
            out.append((kind, {"mesh_id": int(mesh_ids[k]), **shape[k]}))
            k += 1
        elif kind == "random_brick":
            out.append(
                (kind, {"size": tuple(float(v) for v in rng.uniform(RANDOM_BRICK_LOW, RANDOM_BRICK_HIGH))})
            )
        else:
            out.append((kind, {}))
    return out


def _spawn(world: World, spec: TaskSpec, rng: np.random.Generator, cfg: EnvConfig) -> list[SimObject]:
    """The task's objects, parked far outside the workspace until they are placed."""
    objs = []
    for i, (kind, params) in enumerate(sample_objects(spec, rng)):
        park = PARK + np.array([0.5 * i, 0.0, 0.0])
        objs.append(spawn_object(world.client, kind, park, (0.0, 0.0, 0.0, 1.0), rng, cfg, **params))
    return objs


def _quat(r: np.ndarray) -> np.ndarray:
    return np.asarray(quaternion_from_matrix(r))


def _put(world: World, obj: SimObject, xy: np.ndarray, z_bottom: float, yaw: float) -> float:
    """Place ``obj`` upright with its bottom ``LEVEL_GAP`` above ``z_bottom``; returns its top height."""
    hz = obj.half_extents[2]
    pos = np.array([xy[0], xy[1], z_bottom + LEVEL_GAP + hz])
    reset_centre_pose(world.client, obj.body, pos, _quat(euler_zyx(yaw)))
    return z_bottom + LEVEL_GAP + 2 * hz


# -- placement --------------------------------------------------------------------------------------------


def _footprint(obj: SimObject) -> float:
    return float(np.hypot(obj.half_extents[0], obj.half_extents[1]))


def _sample_positions(
    rng: np.random.Generator,
    objs: Sequence[SimObject],
    cfg: EnvConfig,
    fits: Callable[[np.ndarray, SimObject], np.ndarray] | None = None,
    taken: Sequence[tuple[np.ndarray, bool]] = (),
) -> np.ndarray:
    """x-y positions for ``objs`` (in order), uniform within the padded workspace, at least the minimum
    pairwise distance from each other and from ``taken`` (xy, big) (docs/environment.md §3); (n, 2)."""
    placed_xy = [np.asarray(xy, dtype=float) for xy, _ in taken]
    placed_big = [big for _, big in taken]
    lo_ws = np.array([cfg.workspace_x[0], cfg.workspace_y[0]])
    hi_ws = np.array([cfg.workspace_x[1], cfg.workspace_y[1]])
    out = np.empty((len(objs), 2))
    for i, obj in enumerate(objs):
        big = obj.kind in BIG_KINDS
        pad = cfg.scatter_padding_big if big else cfg.scatter_padding
        cand = rng.uniform(lo_ws + pad, hi_ws - pad, size=(PLACEMENT_CANDIDATES, 2))
        ok = np.ones(len(cand), dtype=bool) if fits is None else fits(cand, obj)
        if placed_xy:
            dist = np.linalg.norm(cand[:, None, :] - np.asarray(placed_xy)[None], axis=2)
            need = np.where(
                big | np.asarray(placed_big), cfg.scatter_min_distance_big, cfg.scatter_min_distance
            )
            ok &= np.all(dist >= need[None], axis=1)
        if not ok.any():
            raise NoRoomError(f"no room for object {i} ({obj.kind})")
        out[i] = cand[np.argmax(ok)]
        placed_xy.append(out[i])
        placed_big.append(big)
    return out


def _retry_positions(rng: np.random.Generator, objs: Sequence[SimObject], cfg: EnvConfig, **kw) -> np.ndarray:
    for _ in range(PLACEMENT_TRIES - 1):
        try:
            return _sample_positions(rng, objs, cfg, **kw)
        except NoRoomError:
            pass
    return _sample_positions(rng, objs, cfg, **kw)


def _start_episode(
    world: World, spec: TaskSpec, rng: np.random.Generator, cfg: EnvConfig
) -> tuple[Ramp | None, list[SimObject]]:
    """Clear the world, add this episode's boards for a ramp task, and spawn the task's objects."""
    world.remove_all_objects()
    ramp = add_ramp(world, sample_ramp(rng, cfg)) if spec.ramp else None
    return ramp, _spawn(world, spec, rng, cfg)


def _fits_on(ramp: Ramp) -> Callable[[np.ndarray, SimObject], np.ndarray]:
    return lambda xy, obj: ramp.fits(xy, _footprint(obj))


def _scatter_positions(
    world: World, spec: TaskSpec, rng: np.random.Generator, cfg: EnvConfig
) -> tuple[Ramp | None, list[SimObject], np.ndarray]:
    """Objects and their scatter positions; on a ramp task every object must lie wholly on the strip or on
    one board, and a ramp that leaves no room is redrawn."""
    for attempt in range(PLACEMENT_TRIES):
        ramp, objs = _start_episode(world, spec, rng, cfg)
        if ramp is None:
            return ramp, objs, _retry_positions(rng, objs, cfg)
        try:
            return ramp, objs, _sample_positions(rng, objs, cfg, fits=_fits_on(ramp))
        except NoRoomError:
            if attempt == PLACEMENT_TRIES - 1:
                raise
    raise AssertionError("unreachable")


def scatter(world: World, spec: TaskSpec, rng: np.random.Generator, cfg: EnvConfig) -> list[SimObject]:
    """A construction episode's initial scene (docs/environment.md §3, §5), settled; objects in spec order.

    On the floor objects drop from ``drop_height``; on a board they are set down flat on the slope just
    above it (LEVEL_GAP), since a 2 cm drop makes the prisms tumble down slopes steeper than 20°. A scene
    that settles invalid (a random shape rolled off a board out of the workspace) is drawn again.
    """
    for _ in range(PLACEMENT_TRIES):
        ramp, objs, xy = _scatter_positions(world, spec, rng, cfg)
        yaws = rng.uniform(0.0, 2 * np.pi, size=len(objs))
        for obj, q, yaw in zip(objs, xy, yaws, strict=True):
            side = STRIP if ramp is None else int(ramp.region(q))
            if side in (0, 1):
                z, normal = ramp.surface(q)
                r = ramp.frame(side) @ euler_zyx(yaw)
                pos = np.array([q[0], q[1], z]) + (obj.half_extents[2] + LEVEL_GAP) * normal
            else:
                r = euler_zyx(yaw)
                pos = np.array([q[0], q[1], obj.half_extents[2] + cfg.drop_height])
            reset_centre_pose(world.client, obj.body, pos, _quat(r))
        world.settle(cfg.reset_settle_steps)
        if invalid_reason(world, spec, objs) is None:
            return objs
    raise NoRoomError(f"task {spec.name!r}: no valid scatter in {PLACEMENT_TRIES} draws")


# -- goal structures --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Pair:
    """Two columns, stacked bottom to top, at the two base positions."""

    left: tuple[SimObject, ...]
    right: tuple[SimObject, ...]


@dataclass(frozen=True)
class _Span:
    """One object centred over both columns, resting on the higher one."""

    obj: SimObject


def _half_span(layers: Sequence[_Pair | _Span], gap: float) -> float:
    """Radius (x-y) of a structure's footprint around its centre."""
    reach = [
        (0.5 * gap if isinstance(layer, _Pair) else 0.0) + max(o.half_extents[:2])
        for layer in layers
        for o in ((*layer.left, *layer.right) if isinstance(layer, _Pair) else (layer.obj,))
    ]
    return max(reach)


def _base_frame(
    rng: np.random.Generator, cfg: EnvConfig, ramp: Ramp | None, half_span: float
) -> tuple[np.ndarray, float]:
    """Centre (x-y) and yaw of a structure's base line, its footprint ``goal_border_margin`` inside the
    workspace; on a ramp along the middle of the strip, so the bases stand on the flat floor."""
    pad = half_span + cfg.goal_border_margin
    lo = np.array([cfg.workspace_x[0], cfg.workspace_y[0]]) + pad
    hi = np.array([cfg.workspace_x[1], cfg.workspace_y[1]]) - pad
    if ramp is None:
        return rng.uniform(lo, hi), float(rng.uniform(0.0, np.pi))
    t = rng.uniform(-0.5 * cfg.ramp_board_size[0], 0.5 * cfg.ramp_board_size[0], size=PLACEMENT_CANDIDATES)
    centre = np.asarray(ramp.centre) + t[:, None] * ramp.u[:2] + ramp.strip_centre_offset() * ramp.n[:2]
    ok = np.all((centre >= lo) & (centre <= hi), axis=1)
    if not ok.any():
        raise NoRoomError("no structure position on the strip inside the workspace")
    return centre[np.argmax(ok)], ramp.yaw


def _build(
    world: World,
    layers: Sequence[_Pair | _Span],
    centre: np.ndarray,
    yaw: float,
    gap: float,
    tops: Sequence[float] = (0.0, 0.0),
) -> list[float]:
    """Spawn the layers bottom-up: pair columns at centre ± gap/2 along the yaw direction, from the column
    heights ``tops``. Returns the column tops."""
    u = np.array([np.cos(yaw), np.sin(yaw)])
    feet = (centre - 0.5 * gap * u, centre + 0.5 * gap * u)
    tops = list(tops)
    for layer in layers:
        if isinstance(layer, _Pair):
            for k, column in enumerate((layer.left, layer.right)):
                for obj in column:
                    tops[k] = _put(world, obj, feet[k], tops[k], _object_yaw(obj, yaw))
        else:
            top = _put(world, layer.obj, centre, max(tops), _object_yaw(layer.obj, yaw))
            tops = [top, top]
    return tops


def _stable_columns(
    world: World,
    pair: _Pair,
    centre: np.ndarray,
    yaw: float,
    gap: float,
    rng: np.random.Generator,
    cfg: EnvConfig,
) -> list[float]:
    """Put a pair layer whose columns stack random shapes and settle it alone, so that it stands without
    what goes on top: a construction has to build it that way, and a deconstruction that lifts the roof
    off must leave it standing. A column whose upper shape slides off is put again, upside order first,
    then with its upper shapes turned to random yaws. Returns the column tops."""
    u = np.array([np.cos(yaw), np.sin(yaw)])
    feet = (centre - 0.5 * gap * u, centre + 0.5 * gap * u)
    columns = [list(pair.left), list(pair.right)]
    tops = [0.0, 0.0]
    pending = [0, 1]
    for attempt in range(STABLE_STACK_TRIES):
        for k in pending:
            if attempt % 2 == 1:
                columns[k].reverse()
            turn = 0.0 if attempt < 2 else float(rng.uniform(0.0, 2 * np.pi))
            tops[k] = 0.0
            for j, obj in enumerate(columns[k]):
                tops[k] = _put(world, obj, feet[k], tops[k], _object_yaw(obj, yaw) + (turn if j else 0.0))
        moving = [o for k in pending for o in columns[k]]
        put = np.array([centre_pose(world.client, o.body)[0] for o in moving])
        steps = world.settle(cfg.reset_settle_steps, bodies=[o.body for o in moving])
        slide = np.abs(np.array([centre_pose(world.client, o.body)[0] for o in moving]) - put)[:, :2].max(
            axis=1
        )
        slid = {o.body for o, s in zip(moving, slide, strict=True) if s >= STABLE_STACK_SLIDE}
        pending = [
            k for k in pending if steps >= cfg.reset_settle_steps or slid & {o.body for o in columns[k]}
        ]
        if not pending:
            break
    return tops


def _object_yaw(obj: SimObject, yaw: float) -> float:
    """Yaw that lays a long object's body y axis along the base line."""
    return yaw - 0.5 * np.pi if obj.kind in LONG_KINDS else yaw


def _split(objs: Sequence[SimObject]) -> dict[str, list[SimObject]]:
    out: dict[str, list[SimObject]] = {}
    for o in objs:
        out.setdefault(o.kind, []).append(o)
    return out


def _imdis_bases(shapes: Sequence[SimObject]) -> tuple[_Pair, list[SimObject]]:
    """Two bases of equal height from the drawn shapes (one tall, or two short stacked); the rest left over.

    Always possible with four shapes: ≥ 2 tall; 1 tall and 3 short; or 4 short.
    """
    talls = [o for o in shapes if 2 * o.half_extents[2] >= IMDIS_TALL_MIN_HEIGHT]
    shorts = [o for o in shapes if o not in talls]
    if len(talls) >= 2:
        return _Pair((talls[0],), (talls[1],)), talls[2:] + shorts
    if len(talls) == 1:
        return _Pair((talls[0],), (shorts[0], shorts[1])), shorts[2:]
    return _Pair((shorts[0], shorts[1]), (shorts[2], shorts[3])), []


def _layers(spec: TaskSpec, objs: Sequence[SimObject]) -> tuple[list[_Pair | _Span], list[SimObject]]:
    """The goal structure of ``spec`` as layers, and the objects it leaves on the floor."""
    k = _split(objs)
    s = spec.structure
    if s in ("2s", "4s", "4h1", "5h1"):
        column = tuple(k["cube"] + k.get("triangle", []))
        return [_Pair(column, ())], []
    if s == "h2":
        return [_Pair((k["cube"][0],), (k["cube"][1],)), _Span(k["roof"][0])], []
    if s == "h3":
        return [_Pair((k["cube"][0],), (k["cube"][1],)), _Span(k["brick"][0]), _Span(k["roof"][0])], []
    if s == "h4":
        c = k["cube"]
        return [
            _Pair((c[0],), (c[1],)),
            _Span(k["brick"][0]),
            _Pair((c[2],), (c[3],)),
            _Span(k["roof"][0]),
        ], []
    if s == "imh2":
        return [_Pair((k["random"][0],), (k["random"][1],)), _Span(k["roof"][0])], []
    if s == "imh3":
        r = k["random"]
        return [_Pair((r[0],), (r[1],)), _Span(k["random_brick"][0]), _Span(k["roof"][0])], []
    if s == "imran":
        r = k["random"]
        pairs = [sorted(r[i : i + 2], key=lambda o: -o.half_extents[2]) for i in (0, 2)]
        return [_Pair(tuple(pairs[0]), tuple(pairs[1])), _Span(k["roof"][0])], []
    if s == "imdis":
        bases, rest = _imdis_bases(k["random"])
        return [bases, _Span(k["roof"][0])], rest
    raise ValueError(f"task {spec.name!r}: no goal structure for {s!r}")


def build_goal(world: World, spec: TaskSpec, rng: np.random.Generator, cfg: EnvConfig) -> list[SimObject]:
    """A deconstruction episode's start (docs/environment.md §6.1): the goal structure at a random floor pose
    (on the strip between the boards for ramp tasks), settled; objects in spec order. Physics can spoil the
    structure: the caller checks ``is_success`` and retries with fresh randomness."""
    ramp, objs = _start_episode(world, spec, rng, cfg)
    layers, rest = _layers(spec, objs)
    single = isinstance(layers[0], _Pair) and not layers[0].right
    gap_range = cfg.goal_base_gap_im if spec.structure.startswith("im") else cfg.goal_base_gap
    gap = 0.0 if single else float(rng.uniform(*gap_range))
    centre, yaw = _base_frame(rng, cfg, ramp, _half_span(layers, gap))
    if isinstance(layers[0], _Pair) and any(
        len(col) > 1 and col[1].kind == "random" for col in (layers[0].left, layers[0].right)
    ):
        tops = _stable_columns(world, layers[0], centre, yaw, gap, rng, cfg)
        _build(world, layers[1:], centre, yaw, gap, tops)
    else:
        _build(world, layers, centre, yaw, gap)
    if rest:
        taken = [(centre + s * 0.5 * gap * np.array([np.cos(yaw), np.sin(yaw)]), False) for s in (-1, 1)]
        taken.append((centre, True))
        xy = _retry_positions(rng, rest, cfg, taken=taken)
        for obj, q, yaw_i in zip(rest, xy, rng.uniform(0.0, 2 * np.pi, size=len(rest)), strict=True):
            _put(world, obj, q, 0.0, float(yaw_i))
    world.settle(cfg.reset_settle_steps)
    return objs


# -- success and validity ---------------------------------------------------------------------------------


def _scene(world: World, objects: Sequence[SimObject]) -> Scene:
    return Scene(world.client, objects, [world.plane, *world.static_bodies])


def _separate_bases(sc: Scene, a: SimObject, b: SimObject) -> bool:
    return sc.on_ground(a) and sc.on_ground(b) and not sc.touching(a, b)


def _stack_ok(sc: Scene, k: dict[str, list[SimObject]]) -> bool:
    cubes, top = k["cube"], k.get("triangle", [])
    if not sc.is_stack(cubes + top):
        return False
    if not top:
        return True
    return sc.pos(top[0])[2] > max(sc.pos(c)[2] for c in cubes) and sc.upright(top[0])


def _h2_ok(sc: Scene, k: dict[str, list[SimObject]], base: str = "cube") -> bool:
    (a, b), roof = k[base], k["roof"][0]
    return _separate_bases(sc, a, b) and sc.on_top(roof, a) and sc.on_top(roof, b) and sc.upright(roof)


def _h3_ok(sc: Scene, k: dict[str, list[SimObject]], base: str = "cube", brick: str = "brick") -> bool:
    (a, b), br, roof = k[base], k[brick][0], k["roof"][0]
    return (
        _separate_bases(sc, a, b)
        and sc.on_top(br, a)
        and sc.on_top(br, b)
        and sc.on_top(roof, br)
        and sc.between(br, a, b)
        and sc.between(roof, a, b)
        and sc.upright(roof)
    )


def _h4_ok(sc: Scene, k: dict[str, list[SimObject]]) -> bool:
    cubes, br, roof = k["cube"], k["brick"][0], k["roof"][0]
    low = [c for c in cubes if sc.on_ground(c)]
    if len(low) != 2:
        return False
    high = [c for c in cubes if c not in low]
    return (
        all(sc.on_top(br, c) for c in low)
        and all(sc.on_top(c, br) for c in high)
        and all(sc.on_top(roof, c) for c in high)
        and sc.between(br, *low)
        and sc.between(br, *high)
        and sc.between(roof, *high)
        and sc.upright(roof)
    )


def _roof_on_two(sc: Scene, k: dict[str, list[SimObject]], min_z: float, max_tilt: float) -> bool:
    roof = k["roof"][0]
    if sc.pos(roof)[2] < min_z or not sc.upright(roof, max_tilt):
        return False
    return any(sc.on_top(roof, a) and sc.on_top(roof, b) for a, b in combinations(k["random"], 2))


_SUCCESS: dict[str, Callable[[Scene, dict[str, list[SimObject]]], bool]] = {
    "2s": _stack_ok,
    "4s": _stack_ok,
    "4h1": _stack_ok,
    "5h1": _stack_ok,
    "h2": _h2_ok,
    "h3": _h3_ok,
    "h4": _h4_ok,
    "imdis": lambda sc, k: _roof_on_two(sc, k, IMDIS_ROOF_MIN_Z, UPRIGHT_MAX_TILT),
    "imran": lambda sc, k: _roof_on_two(sc, k, IMRAN_ROOF_MIN_Z, IMRAN_ROOF_MAX_TILT),
    "imh2": lambda sc, k: _h2_ok(sc, k, base="random"),
    "imh3": lambda sc, k: _h3_ok(sc, k, base="random", brick="random_brick"),
}


def is_success(world: World, spec: TaskSpec, objects: Sequence[SimObject]) -> bool:
    """Whether the settled scene shows the task's goal structure (docs/environment.md §4).

    Roofs and triangles must also be upright, so a tipped roof leaning on the bases never counts.
    """
    return bool(_SUCCESS[spec.structure](_scene(world, objects), _split(objects)))


def invalid_reason(
    world: World, spec: TaskSpec, objects: Sequence[SimObject], held: SimObject | None = None
) -> str | None:
    """Why the episode must end now, or None: an object's centre left the workspace (x-y), or a roof or
    triangle tipped over (not upright, nor within 20° of a ramp board's normal). ``held`` is skipped."""
    cfg = world.cfg
    ramp = ramp_of(world) if spec.ramp else None
    boards = [] if ramp is None else [ramp.frame(side)[:, 2] for side in (0, 1)]
    sc = _scene(world, [o for o in objects if o is not held])
    for obj in objects:
        if obj is held:
            continue
        x, y, _ = sc.pos(obj)
        if not (
            cfg.workspace_x[0] <= x <= cfg.workspace_x[1] and cfg.workspace_y[0] <= y <= cfg.workspace_y[1]
        ):
            return f"{obj.kind} left the workspace"
        if obj.kind in ("roof", "triangle") and not sc.upright(obj):
            if all(sc.tilt_from(obj, n) >= UPRIGHT_MAX_TILT for n in boards):
                return f"{obj.kind} tipped over"
    return None

"""Expert demonstrations by deconstruction (docs/environment.md §6): take the goal apart, then play it backwards.

No construction planner per task: the env builds the task's goal structure, a generic policy removes the
highest free object and puts it on free floor until the scene is scattered, and the episode reversed is a
construction episode ending in the goal. Every expert pose is snapped to the action grid and executed with
``env.step``, so each stored action is exactly one the agent can choose. All randomness comes from
``env.rng``.

Reversal (§6.5): deconstruction step j (D_j → D_{j+1}, action a_j) becomes the construction transition
(s = D_{j+1}, a = a_j, s' = D_j, r = 1 iff j = 0, done iff j = 0); a deconstruction PICK at a pose is a
construction PLACE there and vice versa. In-hand images follow the construction episode: the state before
a deconstruction PLACE is, in construction, the state after a PICK at the place pose, so its in-hand image
is ``env.in_hand_image(post-place heightmap, place action)``; states without a held object get zeros.
``step_left`` counts the construction steps that remain after the transition (0 on the goal-reaching one),
so an expert transition's return is γ^step_left.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pybullet as p

from actor.env.gripper import TOP_DOWN
from actor.env.objects import grasp_yaw
from actor.env.ramp import STRIP
from common.actions import Pose
from common.config import ExpertConfig
from common.transition import Observation, Transition, TransitionBatch


@dataclass
class DeconstructionStep:
    """One executed expert step: D_j, a_j, D_{j+1}, and the in-hand image recorded for reversal."""

    obs: Observation
    action: np.ndarray
    primitive: str  # "pick" or "place"
    next_obs: Observation
    recorded_in_hand: np.ndarray
    info: dict[str, Any]


@dataclass
class Deconstruction:
    """A whole deconstruction episode; ``invalid`` says why it cannot be used (None when it can)."""

    steps: list[DeconstructionStep] = field(default_factory=list)
    invalid: str | None = None


def _positions(env: Any) -> np.ndarray:
    return np.array([pos for pos, _ in env.object_poses()], dtype=np.float64).reshape(-1, 3)


def _pairwise_xy(pos: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d


SEPARATION_MARGIN = 0.002  # m, the tightest placement clearance exceeds the done separation by this
RAMP_FIT_MARGIN = 0.003  # m, a placed footprint's margin to the strip's and boards' edges
TOUCHING = "placed object touches another"  # fails a try, not the episode
PICK_SHIFT = 2  # px, how far x-y-θ pick candidates move from the object's centre
PICK_TIP_CLEARANCE = 0.003  # m, finger tips above the bottom of an object that rests on another
PICK_MIN_DEPTH = 0.008  # m, finger tips below the top of the object


def separated(pos: np.ndarray, distance: float) -> bool:
    """Whether every pair of objects is at least ``distance`` apart in x-y (the scattered end state)."""
    return len(pos) < 2 or bool(_pairwise_xy(pos).min() >= distance)


def tilt_for_normal(normal: np.ndarray, theta: float) -> tuple[float, float]:
    """(φ, ψ) that point the gripper's approach axis along −normal at yaw θ (R·e_z = normal)."""
    c, s = np.cos(theta), np.sin(theta)
    m = np.array([c * normal[0] + s * normal[1], -s * normal[0] + c * normal[1], normal[2]])  # Rz(−θ)·n
    psi = float(np.arcsin(np.clip(-m[1], -1.0, 1.0)))
    phi = float(np.arctan2(m[0], m[2]))
    return phi, psi


def pick_target(env: Any, cfg: ExpertConfig) -> int:
    """Index of the object to remove next: the highest one still in the structure with nothing above it.

    "In the structure" = closer than ``cfg.separation`` to some other object (objects already put on free
    floor are not picked again); "above" = higher centre within ``cfg.above_xy`` in both x and y.
    """
    pos = _positions(env)
    in_structure = _pairwise_xy(pos).min(axis=1) < cfg.separation
    d = np.abs(pos[:, None, :2] - pos[None, :, :2])
    above = (d[..., 0] < cfg.above_xy) & (d[..., 1] < cfg.above_xy) & (pos[None, :, 2] > pos[:, None, 2])
    free = in_structure & ~above.any(axis=1)
    candidates = free if free.any() else in_structure
    z = np.where(candidates, pos[:, 2], -np.inf)
    return int(np.argmax(z))


def square(obj: Any) -> bool:
    """Whether the object's footprint is a square (a cube): a grasp turned a quarter is the same grasp."""
    hx, hy = obj.half_extents[:2]
    return abs(hx - hy) < 1e-6


def canonical_theta(env: Any, action: np.ndarray) -> np.ndarray:
    """An x-y-θ action with its θ bin folded into the first half turn's bins, [0, π/2) (even bin counts)."""
    bins = env.grid.sizes[2]
    if bins % 2:
        return action
    out = np.array(action, copy=True)
    out[2] %= bins // 2
    return out


def pick_action(env: Any, target: int, canonical: bool = False) -> np.ndarray:
    """Grid action that grasps object ``target`` at its centre, jaws across its narrow side; with
    ``canonical`` (``expert.canonical_theta``, x-y-θ) a square object's θ bin is folded into [0, π/2).

    6-DOF: the gripper is tilted to the object's up axis and its tool point goes ``pick_z_offset`` below
    the object's top along that axis, as the x-y-θ heuristic does straight down; on a slope the heightmap
    window's maximum is the object's upper edge, which would put the grasp too high.
    """
    client = env.world.client
    obj = env.objects[target]
    pos, quat = env.object_poses()[target]
    theta = grasp_yaw(client, obj)
    if env.grid.action_space == "xyt":
        action = env.grid.from_pose(Pose(float(pos[0]), float(pos[1]), 0.0, theta))
        return canonical_theta(env, action) if canonical and square(obj) else action
    up = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)[:, 2]
    up = up if up[2] > 0 else -up
    tool = pos + (obj.half_extents[2] - env.cfg.pick_z_offset) * up
    phi, psi = tilt_for_normal(up, theta)
    return env.grid.from_pose(Pose(float(tool[0]), float(tool[1]), float(tool[2]), theta, phi, psi))


def _pick_depth_penalty(env: Any, target: int, z: np.ndarray) -> np.ndarray:
    """How far heuristic grasp heights ``z`` (x-y-θ) lie outside the band that grips ``target`` alone:
    the finger tips at least ``PICK_TIP_CLEARANCE`` above its bottom (clear of what it rests on) and at
    least ``PICK_MIN_DEPTH`` below its top (enough pad contact)."""
    lo, hi = p.getAABB(env.objects[target].body, physicsClientId=env.world.client)
    floor = lo[2] < PICK_TIP_CLEARANCE  # on the floor nothing lies under the tips
    low = 0.0 if floor else lo[2] + PICK_TIP_CLEARANCE
    high = hi[2] - PICK_MIN_DEPTH
    return np.maximum(low - z, 0.0) + np.maximum(z - high, 0.0)


def pick_candidates(
    env: Any, target: int, count: int, heightmap: np.ndarray, canonical: bool = False
) -> list[np.ndarray]:
    """Up to ``count`` grid actions to grasp ``target``: ``pick_action`` first, then its grid neighbours
    (``heightmap``: the current observation's, which decides the x-y-θ heights).

    x-y-θ: pixels within ``PICK_SHIFT`` px and θ ± one bin, ranked by how well the heuristic height grips
    the target alone (``_pick_depth_penalty``), then by their distance from the first. 6-DOF: neighbouring
    z bins first (the 6.7 mm grid often puts the tips on a support or too high), then θ, φ, ψ.
    """
    first = pick_action(env, target, canonical)
    sizes = np.asarray(env.grid.sizes)
    if env.grid.action_space == "xyt":
        r = np.arange(-PICK_SHIFT, PICK_SHIFT + 1)
        d = np.array(np.meshgrid(r, r, [0, 1, -1], indexing="ij")).reshape(3, -1).T
        cand = first[None] + d
        cand[:, 2] %= sizes[2]
        cand = cand[np.all((cand[:, :2] >= 0) & (cand[:, :2] < sizes[:2]), axis=1)]
        z = np.array([env.heuristic_z(heightmap, int(a[0]), int(a[1]), "pick") for a in cand])
        dist = np.abs(cand[:, :2] - first[:2]).sum(axis=1) + 2 * (cand[:, 2] != first[2])
        order = np.lexsort((dist, np.round(_pick_depth_penalty(env, target, z), 3)))
        ranked = [first] + [cand[k] for k in order if not np.array_equal(cand[k], first)]
        if canonical and square(env.objects[target]):  # the neighbours' θ folded too, each action once
            folded = {tuple(canonical_theta(env, a)): None for a in ranked}
            ranked = [np.array(a) for a in folded]
        return ranked[:count]
    steps = [(3, 1), (3, -1), (2, 1), (2, -1), (4, 1), (4, -1), (5, 1), (5, -1), (3, 2), (3, -2)]
    out = [first]
    for f, delta in steps:
        a = first.copy()
        a[f] += delta
        if f == 2:
            a[2] %= sizes[2]
        if 0 <= a[f] < sizes[f]:
            out.append(a)
    return out[:count]


def _packable(near: np.ndarray, alive: np.ndarray, limit: int) -> int:
    """How many of the ``alive`` spots a greedy packing fills (up to ``limit``), ``near`` = too close."""
    alive, count = alive.copy(), 0
    while count < limit and alive.any():
        idx = np.nonzero(alive)[0]
        k = idx[np.argmin(near[np.ix_(idx, idx)].sum(axis=1))]
        alive &= ~near[k]
        count += 1
    return count


def _roomy_spot(near: np.ndarray, need: int, tries: int) -> int:
    """The first free spot (in random order) after which ``need`` more objects still fit.

    Random sequential placement jams before 5–6 objects fit the free floor (h4, 5h1); checking that the
    rest still fits keeps placements random while avoiding that. Falls back to the spot that leaves the
    most free floor when none of the first ``tries`` does.
    """
    for k in range(min(tries, len(near))):
        if _packable(near, ~near[k], need) >= need:
            return k
    return int(np.argmax((~near).sum(axis=1)))


def _held_corners(env: Any) -> np.ndarray:
    """(8, 2) x-y offsets from the tool point of the held object's box corners, gripper at θ = φ = ψ = 0
    (at yaw θ they turn by θ about the tool point)."""
    obj, rel, _ = env.gripper.grasp_state()
    r_rel = np.asarray(p.getMatrixFromQuaternion(rel[1])).reshape(3, 3)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
    corners = TOP_DOWN @ (np.asarray(rel[0])[:, None] + r_rel @ (signs * obj.half_extents).T)
    return corners[:2].T


def _ramp_spots(env: Any, cfg: ExpertConfig, lo: np.ndarray, hi: np.ndarray) -> tuple:
    """Candidate tool points and grid yaws for a ramp task, with whether the held object's footprint at that
    yaw (``RAMP_FIT_MARGIN`` wider) lies wholly on the strip or on one board, and inside the workspace
    (``cfg.place_border_min``). Oriented footprints let a long object lie along a narrow strip or board."""
    ramp = env.ramp
    n = cfg.place_tries
    xy = env.rng.uniform(lo + cfg.place_border_min, hi - cfg.place_border_min, size=(n, 2))
    theta = env.grid.thetas[env.rng.integers(0, len(env.grid.thetas), size=n)]
    corners = _held_corners(env)
    grow = RAMP_FIT_MARGIN * np.sign(corners - corners.mean(axis=0))
    c, s = np.cos(theta), np.sin(theta)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)
    pts = xy[:, None, :] + np.einsum("nij,kj->nki", rot, corners + grow)  # (n, 8, 2)
    region = ramp.region(pts.reshape(-1, 2)).reshape(n, -1)
    fits = np.all(region == region[:, :1], axis=1) & np.isin(region[:, 0], (STRIP, 0, 1))
    inside = np.all((pts >= lo + cfg.place_border_min) & (pts <= hi - cfg.place_border_min), axis=(1, 2))
    return xy, theta, fits & inside


def place_action(env: Any, cfg: ExpertConfig, held: int, hang: float) -> np.ndarray | None:
    """Grid action that puts the held object on free floor, or None when no free spot was found.

    Free floor: ``cfg.place_border`` inside the workspace, ``cfg.place_clearance`` from every other object,
    and for a ramp task the footprint at the drawn yaw wholly on the strip or on one board
    (``_ramp_spots``); on a board the gripper is tilted to the board plane (6-DOF only). A crowded floor
    (h4, 5h1, the narrow strips and boards of ramp tasks) relaxes first the clearance to
    ``cfg.place_clearance_min``, then the border to the object's own footprint plus
    ``cfg.place_border_min`` (the whole object stays in view), then the clearance to just over the done
    separation. ``hang`` = how far below the gripper point the held object's bottom hangs (6-DOF z).
    """
    e = env.cfg
    pos = np.delete(_positions(env), held, axis=0)
    radius = max(env.objects[held].half_extents[:2])
    lo = np.array([e.workspace_x[0], e.workspace_y[0]])
    hi = np.array([e.workspace_x[1], e.workspace_y[1]])
    ramp = env.ramp
    if ramp is None:
        tight = min(cfg.place_border, radius + cfg.place_border_min)
        xy = env.rng.uniform(lo + tight, hi - tight, size=(cfg.place_tries, 2))
        fits, thetas = np.ones(len(xy), dtype=bool), None
    else:
        tight = 0.0  # the footprint test keeps the whole object inside
        xy, thetas, fits = _ramp_spots(env, cfg, lo, hi)
    border = np.minimum(xy - lo, hi - xy).min(axis=1)
    gap = np.linalg.norm(xy[:, None, :] - pos[None, :, :2], axis=-1).min(axis=1) if len(pos) else np.inf
    tiers = (
        (cfg.place_border, cfg.place_clearance),
        (cfg.place_border, cfg.place_clearance_min),
        (tight, cfg.place_clearance_min),
        (tight, cfg.separation + SEPARATION_MARGIN),
    )
    for min_border, clearance in tiers:
        ok = fits & (gap >= clearance) & (border >= min_border)
        if ok.any():
            break
    else:
        return None
    free = xy[ok]
    near = np.linalg.norm(free[:, None] - free[None], axis=-1) < cfg.place_clearance
    need = max(int((_pairwise_xy(pos).min(axis=1) < cfg.separation).sum()) - 1, 0)  # objects still to move
    k = _roomy_spot(near, need, cfg.place_lookahead)
    x, y = float(free[k, 0]), float(free[k, 1])
    theta = float(env.rng.uniform(0.0, np.pi)) if thetas is None else float(thetas[ok][k])
    if env.grid.action_space == "xyt":
        action = env.grid.from_pose(Pose(x, y, 0.0, theta))
        # a square object placed at θ and θ + π/2 ends up the same: the canonical label is the first
        return canonical_theta(env, action) if cfg.canonical_theta and square(env.objects[held]) else action
    height, normal = (0.0, np.array([0.0, 0.0, 1.0])) if ramp is None else ramp.surface(free[k])
    phi, psi = tilt_for_normal(normal, theta)
    # Too low a z is harmless: the descent stops on contact.
    z = float(height) + hang * float(normal[2]) + cfg.place_drop
    return env.grid.from_pose(Pose(x, y, z, theta, phi, psi))


def _verdict(
    env: Any, cfg: ExpertConfig, primitive: str, target: int, before: np.ndarray, info: dict
) -> str | None:
    """Why a step invalidates the episode (§6.3), or None: the env reports an invalid state, an object other
    than the handled one moved more than ``cfg.move_tolerance``, or g did not toggle (a pick that does not
    hold the target, a place that does not release it)."""
    moved = np.linalg.norm(_positions(env) - before, axis=1) > cfg.move_tolerance
    if info.get("invalid_reason"):
        return f"env: {info['invalid_reason']}"
    if moved.sum() > 1 or (moved.any() and not moved[target]):
        return f"{primitive} moved {int(moved.sum())} objects"
    if primitive == "pick" and (env.holding is None or env.holding.body != env.objects[target].body):
        return "pick did not grasp the target"
    if primitive == "place" and env.holding is not None:
        return "place did not release the object"
    return None


def _touches_others(env: Any, target: int) -> bool:
    """Whether the object just placed touches another object (it should stand alone on free floor)."""
    client, body = env.world.client, env.objects[target].body
    others = {o.body for k, o in enumerate(env.objects) if k != target}
    return any(pt[2] in others for pt in p.getContactPoints(bodyA=body, physicsClientId=client))


def _attempt(
    env: Any, cfg: ExpertConfig, primitive: str, target: int, before: np.ndarray, action: np.ndarray
) -> tuple[Observation, bool, dict, str | None]:
    """Execute one expert action; returns the observation, done, info and the verdict of the try (a place
    whose object ends up touching another fails the try, though the episode rules allow it)."""
    next_obs, _, done, info = env.step(action)
    verdict = _verdict(env, cfg, primitive, target, before, info)
    if verdict is None and primitive == "place" and _touches_others(env, target):
        verdict = TOUCHING
    return next_obs, done, info, verdict


def deconstruct(env: Any, cfg: ExpertConfig) -> Deconstruction:
    """Run one deconstruction episode from ``env.reset_goal()`` and check it against §6.3–6.4.

    Each step tries up to ``cfg.action_tries`` candidate actions (``env.snapshot`` / ``env.restore`` take a
    failed try back): pick candidates are grid neighbours of the centre grasp (``pick_candidates``), place
    candidates fresh free-floor spots, where a place whose object ends up touching another also counts as
    failed. Only the step that is kept is recorded; the last try is kept whatever happens, so the episode
    rules still decide validity.
    """
    obs = env.reset_goal()
    n = len(env.objects)
    episode = Deconstruction()
    zeros = np.zeros_like(obs.in_hand)
    target, hang = -1, 0.0
    while True:
        before = _positions(env)
        if env.holding is None:
            primitive = "pick"
            target = pick_target(env, cfg)
            picks = pick_candidates(env, target, cfg.action_tries, obs.heightmap, cfg.canonical_theta)
            candidates = iter(picks)
            bottom = p.getAABB(env.objects[target].body, physicsClientId=env.world.client)[0][2]
        else:
            primitive = "place"
            candidates = (place_action(env, cfg, target, hang) for _ in range(cfg.action_tries))
        kept = _kept_try(env, cfg, primitive, target, before, candidates)
        if kept is None:
            episode.invalid = "no free floor to place on"
            return episode
        action, next_obs, done, info, verdict = kept
        if primitive == "pick" and env.grid.action_space == "6dof":
            hang = float(env.grid.zs[action[3]]) - bottom
        recorded = env.in_hand_image(next_obs.heightmap, action) if primitive == "place" else zeros
        episode.steps.append(DeconstructionStep(obs, action, primitive, next_obs, recorded, info))
        obs = next_obs
        episode.invalid = verdict
        if episode.invalid is None:
            if (
                env.holding is None
                and len(episode.steps) >= 2 * (n - 1)
                and separated(_positions(env), cfg.separation)
            ):
                break
            if done:
                episode.invalid = "step cap before the scene was scattered"
        if episode.invalid:
            return episode
    episode.invalid = _shape_verdict(episode.steps, n)
    return episode


def _kept_try(
    env: Any, cfg: ExpertConfig, primitive: str, target: int, before: np.ndarray, candidates: Iterator
) -> tuple[np.ndarray, Observation, bool, dict, str | None] | None:
    """Try ``candidates`` in turn until one passes (``_attempt``), taking each failed try back with
    ``env.restore``; returns the action kept with its observation, done, info and verdict, or None when there
    is no candidate at all. The last try is kept whatever happens."""
    action = next(candidates)
    if action is None:
        return None
    for tries_left in range(cfg.action_tries - 1, -1, -1):
        snap = env.snapshot()
        next_obs, done, info, verdict = _attempt(env, cfg, primitive, target, before, action)
        if verdict is None or tries_left == 0:
            break
        env.restore(snap)
        retry = next(candidates, None)  # drawn after the restore: a place candidate needs the held object
        if retry is None:  # nothing else to try: take the last try again
            next_obs, done, info, verdict = _attempt(env, cfg, primitive, target, before, action)
            break
        action = retry
    if verdict == TOUCHING:
        verdict = None  # the last try: allowed by the episode rules
    return action, next_obs, done, info, verdict


def _shape_verdict(steps: list[DeconstructionStep], n: int) -> str | None:
    """Why a finished deconstruction of ``n`` objects has the wrong shape (§6.4), or None: its length must be
    within [2(n − 2), 2n] and picks and places must alternate."""
    t = len(steps)
    if not 2 * (n - 2) <= t <= 2 * n:
        return f"length {t} outside [{2 * (n - 2)}, {2 * n}]"
    if not all(s.primitive == ("pick" if j % 2 == 0 else "place") for j, s in enumerate(steps)):
        return "pick and place do not alternate"
    return None


def reverse(episode: Deconstruction) -> list[Transition]:
    """The construction transitions of a valid deconstruction episode, in construction order (§6.5)."""
    steps = episode.steps
    zeros = np.zeros_like(steps[0].recorded_in_hand)
    # in_hand[i]: construction in-hand image of D_i (what a construction PICK that led to D_i saw).
    in_hand = [s.recorded_in_hand if s.primitive == "place" else zeros for s in steps] + [zeros]
    states = [s.obs for s in steps] + [steps[-1].next_obs]
    obs = [Observation(st.heightmap, h, st.holding) for st, h in zip(states, in_hand, strict=True)]
    return [
        Transition(
            obs=obs[j + 1],
            action=steps[j].action,
            reward=1.0 if j == 0 else 0.0,
            done=j == 0,
            next_obs=obs[j],
            step_left=j,
            expert=True,
        )
        for j in range(len(steps) - 1, -1, -1)
    ]


def expert_episode(env: Any, cfg: ExpertConfig) -> tuple[TransitionBatch | None, Deconstruction]:
    """One deconstruction episode and, when it is valid, its reversal as a batch (construction order)."""
    episode = deconstruct(env, cfg)
    if episode.invalid is not None:
        return None, episode
    return TransitionBatch.stack(reverse(episode)), episode

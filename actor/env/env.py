"""``BlockEnv``: one block-construction task in its own pybullet world, stepped with grid actions.

An action is a vector of grid indices (``common.actions.ActionGrid``); the gripper state g decides the
primitive (g = 0 → PICK, g = 1 → PLACE). In x-y-θ the height is the heuristic of docs/environment.md §2; in
6-DOF it comes from the grid with φ and ψ. After each primitive the scene settles, the task decides success
or invalidity, and the heightmap is rendered once for the observation.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pybullet as p
from numpy.typing import ArrayLike

from actor.env import tasks
from actor.env.gripper import Gripper
from actor.env.noise import perlin
from actor.env.objects import SimObject, object_pose
from actor.env.ramp import Ramp, ramp_of
from actor.env.world import World
from common import geometry
from common.actions import Pose, grid_from_config
from common.config import EnvConfig
from common.transition import Observation, in_hand_channels

PRIMITIVES = ("pick", "place")
NOISE_CELLS = 6


class BlockEnv:
    """One task's environment; see the module docstring and docs/environment.md §7 for the interface."""

    def __init__(self, spec: tasks.TaskSpec, cfg: EnvConfig, seed: int) -> None:
        self.spec, self.cfg = spec, cfg
        self.grid = grid_from_config(cfg)
        self.rng = np.random.default_rng(seed)
        self.world = World(cfg)
        self.gripper = Gripper(self.world, cfg)
        self.objects: list[SimObject] = []
        self.steps = 0
        self.max_steps = cfg.max_steps or spec.max_steps
        self._channels = in_hand_channels(cfg.action_space)
        self._obs: Observation | None = None

    def restart(self, seed: int) -> None:
        """Become the env ``make`` would return for ``seed``, reusing this pybullet client: the world is
        rebuilt from scratch (``World.rebuild``) and the generator reseeded, so what follows is identical,
        bit for bit, to a fresh env's, whatever this env did before."""
        self.world.rebuild()
        self.gripper = Gripper(self.world, self.cfg)
        self.rng = np.random.default_rng(seed)
        self.objects = []
        self.steps = 0
        self._obs = None

    @property
    def holding(self) -> SimObject | None:
        return self.gripper.holding

    @property
    def ramp(self) -> Ramp | None:
        return ramp_of(self.world) if self.spec.ramp else None

    # -- episodes -----------------------------------------------------------------------------------
    def _empty_hand(self) -> np.ndarray:
        return np.zeros((self._channels, 24, 24), dtype=np.float32)

    def _start(self) -> None:
        self.gripper.drop()
        self.steps = 0

    def _observe(self, in_hand: np.ndarray) -> Observation:
        self._obs = Observation(self.heightmap(), in_hand, self.holding is not None)
        return self._obs

    def reset(self) -> Observation:
        """A construction episode: the task's objects scattered and settled."""
        self._start()
        self.objects = tasks.scatter(self.world, self.spec, self.rng, self.cfg)
        return self._observe(self._empty_hand())

    def reset_goal(self, max_tries: int = 50) -> Observation:
        """A deconstruction episode: the goal structure, settled, for which ``is_success`` holds (fresh
        randomness on each try)."""
        for _ in range(max_tries):
            self._start()
            self.objects = tasks.build_goal(self.world, self.spec, self.rng, self.cfg)
            if tasks.is_success(self.world, self.spec, self.objects):
                return self._observe(self._empty_hand())
        raise RuntimeError(f"task {self.spec.name}: no stable goal structure in {max_tries} tries")

    # -- trying actions -----------------------------------------------------------------------------
    def snapshot(self) -> tuple:
        """The state between two steps (object poses and velocities, the grasp, step count, observation),
        for ``restore``: lets a caller (the expert) try an action and take it back."""
        c = self.world.client
        bodies = tuple(
            (
                p.getBasePositionAndOrientation(o.body, physicsClientId=c),
                p.getBaseVelocity(o.body, physicsClientId=c),
            )
            for o in self.objects
        )
        return bodies, self.gripper.grasp_state(), self.steps, self._obs

    def restore(self, snap: tuple) -> None:
        """Return to a ``snapshot`` of this episode (kinematic resets; the simulation continues from there)."""
        bodies, grasp, self.steps, self._obs = snap
        c = self.world.client
        for o, ((pos, quat), (lin, ang)) in zip(self.objects, bodies, strict=True):
            p.resetBasePositionAndOrientation(o.body, pos, quat, physicsClientId=c)
            p.resetBaseVelocity(o.body, lin, ang, physicsClientId=c)
        self.gripper.restore_grasp(grasp)

    # -- stepping -----------------------------------------------------------------------------------
    def step(self, action: ArrayLike, primitive: str | None = None) -> tuple[Observation, float, bool, dict]:
        """Execute one action (grid indices). ``primitive`` defaults to the one g selects; naming the other
        one makes the step a no-op that still counts against the step budget."""
        if self._obs is None:
            raise RuntimeError("step() before reset()")
        a = self.grid.validate(action)
        expected = "place" if self.holding is not None else "pick"
        primitive = expected if primitive is None else primitive
        if primitive not in PRIMITIVES:
            raise ValueError(f"primitive must be one of {PRIMITIVES}, got {primitive!r}")
        start = time.perf_counter()
        before = self._obs
        pose = self.action_pose(before.heightmap, a, primitive)
        in_hand = before.in_hand
        sim_start = self.world.sim_steps
        physics_start = time.perf_counter()
        if primitive == expected == "pick":
            obj, _ = self.gripper.pick(pose, self.objects)
            if obj is not None:
                in_hand = self.in_hand_image(before.heightmap, a)
        elif primitive == expected == "place":
            self.gripper.place(pose)
            in_hand = self._empty_hand()
        if primitive == expected:
            self.world.settle(bodies=[o.body for o in self.objects if o is not self.holding])
        physics_s = time.perf_counter() - physics_start
        render_start = time.perf_counter()
        obs = self._observe(in_hand)
        render_s = time.perf_counter() - render_start
        self.steps += 1
        success = tasks.is_success(self.world, self.spec, self.objects)
        invalid = None if success else tasks.invalid_reason(self.world, self.spec, self.objects, self.holding)
        done = success or invalid is not None or self.steps >= self.max_steps
        info = {
            "success": success,
            "invalid_reason": invalid,
            "sim_steps": self.world.sim_steps - sim_start,
            "primitive": primitive,
            "grasped": self.holding is not None,
            "pose": pose,
            "timing": {"physics_s": physics_s, "render_s": render_s},
        }
        info["timing"]["python_s"] = time.perf_counter() - start - physics_s - render_s
        return obs, float(success), done, info

    def action_pose(self, heightmap: np.ndarray, action: np.ndarray, primitive: str) -> Pose:
        """The gripper pose of a validated action: heuristic z in x-y-θ, grid z in 6-DOF."""
        if self.grid.action_space == "6dof":
            return self.grid.to_pose(action)
        return self.grid.to_pose(
            action, self.heuristic_z(heightmap, int(action[0]), int(action[1]), primitive)
        )

    # -- observations -------------------------------------------------------------------------------
    def heightmap(self) -> np.ndarray:
        """(90, 90) float32 heights above the floor, plus Perlin noise when ``perlin_noise`` > 0."""
        hm = self.world.heightmap()
        if self.cfg.perlin_noise > 0:
            hm = hm + self.cfg.perlin_noise * perlin(hm.shape[0], NOISE_CELLS, self.rng)
        return hm

    def in_hand_image(self, heightmap: np.ndarray, action: ArrayLike) -> np.ndarray:
        """(C, 24, 24) image of what a PICK at ``action`` grasps, from ``heightmap``: the θ-rotated crop in
        x-y-θ, the voxel projections at the full pose in 6-DOF (common.geometry)."""
        a = self.grid.validate(action)
        theta = float(self.grid.thetas[a[2]])
        if self.grid.action_space == "xyt":
            return geometry.rotated_crop(heightmap, a[0], a[1], theta)[0][None].astype(np.float32)
        z, phi, psi = float(self.grid.zs[a[3]]), float(self.grid.phis[a[4]]), float(self.grid.psis[a[5]])
        proj = geometry.projection(heightmap, a[0], a[1], z, theta, phi, psi, self.grid.resolution)
        return proj[0].astype(np.float32)

    def heuristic_z(self, heightmap: np.ndarray, px: int, py: int, primitive: str) -> float:
        """``common.geometry.heuristic_z``, with the window widened when placing a held brick or roof
        (``common.geometry.heuristic_window``)."""
        half = geometry.heuristic_window(primitive, self.holding.kind if self.holding is not None else None)
        return geometry.heuristic_z(heightmap, px, py, primitive, self.cfg, half)

    def object_poses(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(centre, xyzw quaternion) of every object, in ``objects`` order."""
        return [object_pose(self.world.client, o) for o in self.objects]

    def close(self) -> None:
        self.world.close()


def make(
    task: str, action_space: str = "xyt", seed: int = 0, config: EnvConfig | None = None, **options
) -> BlockEnv:
    """A ``BlockEnv`` for ``task``; ``options`` override ``config`` (default EnvConfig()) fields by name."""
    spec = tasks.get_task(task)
    base = config if config is not None else EnvConfig()
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ValueError(f"make: unknown env option(s) {unknown} (known: {', '.join(sorted(names))})")
    cfg = dataclasses.replace(base, task=task, action_space=action_space, **options)
    if cfg.action_space not in ("xyt", "6dof"):
        raise ValueError(f"make: action_space must be 'xyt' or '6dof', got {cfg.action_space!r}")
    return BlockEnv(spec, cfg, seed)

"""Judge one action by its outcome in the simulator: restore an expert state, execute, compare the structure.

Label agreement (is the greedy action the expert's?) counts as wrong every action that is as good as the
expert's: a cube grasped 90° away, another of the interchangeable cubes, another point of the ring around a
first base cube. This module judges by outcome instead::

    probes = expert_probes(cfg.env, cfg.expert, seeds=[11, 12], max_states=40)
    verdict = judge(probes[3], action)            # action: grid indices, as the agent chooses them
    verdict.right, verdict.primitive, verdict.reason

A *probe* is one construction state of an expert episode kept live: the episode's env, the exact pybullet
state there (``BlockEnv.snapshot``, taken while the deconstruction expert ran), the observation the agent
sees (the dataset's, in-hand image included), the expert's action and the structure of every later state of
the expert's construction. ``judge`` restores the state, executes the action with ``env.step`` and calls it
right when the scene it leads to is the goal, or has the same structure (``Structure``) as the expert's next
state or as any later one: the expert's remaining plan then still finishes within the expert's own step
count (``step_left``), so the action kept the schedule or got ahead of it. A move that changes nothing, an
empty grasp, a toppled structure or an invalid state is wrong.

The structure of a scene is what the success predicates of every task are built from
(``actor.env.predicates``): per object its kind and size, whether it is held, touches the floor, is upright (roofs and triangles),
which objects it rests on, and which other floor objects stand closer than the expert's done separation (a
pair of bases that a span can bridge). Two scenes are equivalent when a relabelling of interchangeable
objects (same kind and size) maps one's relations onto the other's, so equivalent actions count as right
without listing the symmetries. Exact floor positions are not compared: a cube moved from one free spot to
another is no progress and no loss, and counts as right exactly when the expert's next state has that
cube on free floor too.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from itertools import permutations, product
from typing import Any

import numpy as np

from actor.env.predicates import Scene
from common.config import EnvConfig, ExpertConfig
from common.transition import Observation

SIZE_DECIMALS = 3  # objects whose half extents agree to the millimetre are interchangeable
UPRIGHT_KINDS = ("roof", "triangle")  # the kinds whose tilt the success predicates check


@dataclass(frozen=True)
class Structure:
    """The relations of one settled scene (see the module docstring); compare with ``equivalent``.

    ``labels[i]``: (kind, half extents in mm, held, on floor, upright) of object i; ``on``: pairs (i, j) with
    i resting on j; ``near``: pairs i < j of floor objects, not held, closer than the separation (x-y)."""

    labels: tuple[tuple, ...]
    on: frozenset[tuple[int, int]]
    near: frozenset[tuple[int, int]]

    def stacked(self) -> frozenset[int]:
        """Objects resting on another object."""
        return frozenset(i for i, _ in self.on)


def structure(env: Any, separation: float) -> Structure:
    """The ``Structure`` of ``env``'s current scene (a ``BlockEnv``); ``separation``: the expert's
    ``ExpertConfig.separation``, the x-y distance under which two floor objects count as one base."""
    world, objects = env.world, env.objects
    held = env.holding
    sc = Scene(world.client, objects, [world.plane, *world.static_bodies])
    n = len(objects)
    ground = [o is not held and sc.on_ground(o) for o in objects]
    labels = tuple(
        (
            o.kind,
            tuple(np.round(o.half_extents, SIZE_DECIMALS).tolist()),
            o is held,
            ground[i],
            o.kind not in UPRIGHT_KINDS or o is held or sc.upright(o),
        )
        for i, o in enumerate(objects)
    )
    on = frozenset(
        (i, j)
        for i, j in product(range(n), range(n))
        if i != j and objects[i] is not held and sc.on_top(objects[i], objects[j])
    )
    near = frozenset(
        (i, j)
        for i in range(n)
        for j in range(i + 1, n)
        if ground[i]
        and ground[j]
        and np.linalg.norm(sc.pos(objects[i])[:2] - sc.pos(objects[j])[:2]) < separation
    )
    return Structure(labels, on, near)


def _relabellings(labels: Sequence[tuple]) -> Iterable[dict[int, int]]:
    """Every permutation of object indices that maps each object to one with the same kind and size."""
    groups: dict[tuple, list[int]] = {}
    for i, label in enumerate(labels):
        groups.setdefault(label[:2], []).append(i)
    members = list(groups.values())
    for choice in product(*(permutations(g) for g in members)):
        yield {
            src: dst
            for g, perm in zip(members, choice, strict=True)
            for src, dst in zip(g, perm, strict=True)
        }


def equivalent(a: Structure, b: Structure) -> bool:
    """Whether some relabelling of interchangeable objects maps ``a``'s relations exactly onto ``b``'s (the
    same objects in both: one episode)."""
    if len(a.labels) != len(b.labels) or sorted(a.labels) != sorted(b.labels):
        return False
    for m in _relabellings(a.labels):
        if all(a.labels[i] == b.labels[m[i]] for i in m) and {(m[i], m[j]) for i, j in a.on} == b.on:
            if {tuple(sorted((m[i], m[j]))) for i, j in a.near} == b.near:
                return True
    return False


@dataclass
class Probe:
    """One live construction state of an expert episode (see the module docstring)."""

    env: Any
    snapshot: tuple
    obs: Observation
    action: np.ndarray
    step_left: int
    targets: list[Structure]  # the expert's next state's structure and every later one's
    start: Structure  # before a place: the structure before the pick that took the object; else this state's
    separation: float
    episode_seed: int

    @property
    def primitive(self) -> str:
        return "place" if self.obs.holding else "pick"


@dataclass(frozen=True)
class Verdict:
    """The outcome of one judged action: right or not, the primitive, and why (``REASONS``)."""

    right: bool
    primitive: str
    reason: str


REASONS = ("goal", "on schedule", "ahead", "invalid", "empty grasp", "no change", "behind")


def judge(probe: Probe, action: np.ndarray) -> Verdict:
    """Restore ``probe``'s state, execute ``action`` (grid indices) and judge the outcome (module docstring).

    Reasons: ``goal`` (success), ``on schedule`` (the expert's next structure), ``ahead`` (a later one),
    ``invalid`` (the env ended the episode), ``empty grasp``, ``no change`` (a place that restores the
    structure from before the pick, ``Probe.start``) and ``behind`` (anything else). The probe's state is restored again afterwards."""
    env = probe.env
    bodies, grasp, _, _ = probe.snapshot
    env.restore((bodies, grasp, 0, probe.obs))
    _, _, _, info = env.step(action)
    after = structure(env, probe.separation)
    env.restore((bodies, grasp, 0, probe.obs))
    primitive = probe.primitive
    if info["success"]:
        return Verdict(True, primitive, "goal")
    if info["invalid_reason"]:
        return Verdict(False, primitive, "invalid")
    for k, target in enumerate(probe.targets):
        if equivalent(after, target):
            return Verdict(True, primitive, "on schedule" if k == 0 else "ahead")
    if primitive == "pick" and not info["grasped"]:
        return Verdict(False, primitive, "empty grasp")
    return Verdict(False, primitive, "no change" if equivalent(after, probe.start) else "behind")


class _Recorder:
    """A ``BlockEnv`` seen by the deconstruction expert, recording the snapshot after every step it keeps: a
    step the expert takes back with ``restore`` is dropped again. The structures are read afterwards
    (``structures``): reading one runs pybullet's collision detection, whose contact cache changes later
    physics, so reading them during the episode made it differ from the one ``asrse3 expert`` wrote."""

    def __init__(self, env: Any, separation: float) -> None:
        self._env, self._separation = env, separation
        self.kept: list[tuple] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset_goal(self) -> Observation:
        obs = self._env.reset_goal()
        self.kept.append(self._env.snapshot())
        return obs

    def step(self, action: np.ndarray) -> tuple:
        out = self._env.step(action)
        self.kept.append(self._env.snapshot())
        return out

    def restore(self, snap: tuple) -> None:
        self._env.restore(snap)
        self.kept.pop()

    def structures(self) -> list[Structure]:
        """The structure of every kept state, in order (each snapshot restored in turn)."""
        out = []
        for snap in self.kept:
            self._env.restore(snap)
            out.append(structure(self._env, self._separation))
        return out


def episode_probes(env_cfg: EnvConfig, expert_cfg: ExpertConfig, seed: int) -> list[Probe]:
    """The construction states of the expert episode an env seeded with ``seed`` gives (the episode
    ``asrse3 expert`` writes for that env seed), in construction order; [] when the episode is invalid.
    The probes share one live env: close it with ``close_probes``."""
    from actor.env.env import make
    from actor.env.expert import expert_episode

    env = make(env_cfg.task, env_cfg.action_space, seed=seed, config=env_cfg)
    rec = _Recorder(env, expert_cfg.separation)
    batch, _ = expert_episode(rec, expert_cfg)
    if batch is None:
        env.close()
        return []
    # kept[i] is deconstruction state D_i; construction row r has step_left j, state D_{j+1}, next D_j.
    snaps, structures = rec.kept, rec.structures()
    probes = []
    for r in range(len(batch.step_left)):
        j = int(batch.step_left[r])
        obs = Observation(batch.heightmap[r], batch.in_hand[r], bool(batch.holding[r]))
        start = structures[min(j + 2, len(structures) - 1)] if obs.holding else structures[j + 1]
        probes.append(
            Probe(
                env,
                snaps[j + 1],
                obs,
                batch.action[r],
                j,
                structures[j::-1],
                start,
                expert_cfg.separation,
                seed,
            )
        )
    return probes


def expert_probes(
    env_cfg: EnvConfig, expert_cfg: ExpertConfig, seeds: Iterable[int], max_states: int
) -> list[Probe]:
    """Probes of the expert episodes of env seeds ``seeds`` (in order, invalid episodes skipped) until there
    are ``max_states``; one live env per episode (``close_probes``)."""
    out: list[Probe] = []
    for seed in seeds:
        if len(out) >= max_states:
            break
        out += episode_probes(env_cfg, expert_cfg, int(seed))
    for extra in out[max_states:]:
        if all(extra.env is not kept.env for kept in out[:max_states]):
            extra.env.close()
    return out[:max_states]


def close_probes(probes: Iterable[Probe]) -> None:
    """Close the envs of ``probes`` (each once)."""
    for env in {id(pr.env): pr.env for pr in probes}.values():
        env.close()


def score(probes: Sequence[Probe], actions: np.ndarray) -> dict[str, Any]:
    """Judge ``actions[i]`` at ``probes[i]``: the share judged right over all probes, over picks and over
    places (None where there are none), and the count of each ``REASONS`` entry."""
    verdicts = [judge(pr, a) for pr, a in zip(probes, actions, strict=True)]
    out: dict[str, Any] = {}
    for name in ("all", "pick", "place"):
        part = [v.right for v in verdicts if name in ("all", v.primitive)]
        out[name] = round(float(np.mean(part)), 3) if part else None
    out["reasons"] = {r: sum(v.reason == r for v in verdicts) for r in REASONS}
    return out

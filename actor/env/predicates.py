"""Spatial relations between settled objects: touching, on top of, upright, in between (docs/environment.md §4).

The success checks of every task are compositions of these relations. One ``Scene`` reads all poses and
contacts once (after a collision-detection pass), so all relations of one check see the same state.
The thresholds below are part of the task definitions, not tunables: changing them changes the tasks.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Protocol

import numpy as np
import pybullet as p

# Contact points with a signed distance above this do not count as touching (metres).
TOUCH_DISTANCE = 0.002
# "A on top of B": touching and A's centre at least this far above B's.
ON_TOP_MIN_DZ = 0.015
# "Upright": |roll| and |pitch| below this.
UPRIGHT_MAX_TILT = np.deg2rad(20.0)
# Stacks: |dx| and |dy| between consecutive cubes at most this.
STACK_XY_TOLERANCE = 0.015
# "Between": an upper level's centre within this distance (x-y) of the midpoint of the two supports.
IN_BETWEEN_TOLERANCE = 0.03


class Body(Protocol):
    """Anything with a pybullet body id (``objects.SimObject``)."""

    body: int


def centre_pose(client: int, body: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounding-box centre (the body frame origin) and quaternion of a body.

    pybullet reports and resets the centre of mass, which for the prisms lies below the box centre.
    """
    com, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    offset = p.getDynamicsInfo(body, -1, physicsClientId=client)[3]
    r = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    return np.asarray(com) - r @ np.asarray(offset), np.asarray(quat, dtype=float)


def reset_centre_pose(client: int, body: int, pos: np.ndarray, quat: np.ndarray) -> None:
    """Put a body's bounding-box centre at ``pos`` with orientation ``quat``, at rest."""
    offset = p.getDynamicsInfo(body, -1, physicsClientId=client)[3]
    r = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    com = np.asarray(pos, dtype=float) + r @ np.asarray(offset)
    p.resetBasePositionAndOrientation(body, com.tolist(), list(quat), physicsClientId=client)
    p.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=client)


class Scene:
    """Poses and contacts of the given objects, read once.

    ``ground`` are the static bodies objects can rest on (the floor plane, ramp boards); touching one of
    them counts as touching the floor.
    """

    def __init__(self, client: int, objects: Sequence[Body], ground: Iterable[int]) -> None:
        self.client = client
        self.ground = frozenset(ground)
        self._pos: dict[int, np.ndarray] = {}
        self._quat: dict[int, np.ndarray] = {}
        for obj in objects:
            self._pos[obj.body], self._quat[obj.body] = centre_pose(client, obj.body)
        p.performCollisionDetection(physicsClientId=client)
        self._contacts: set[tuple[int, int]] = set()
        for point in p.getContactPoints(physicsClientId=client):
            if point[8] <= TOUCH_DISTANCE:
                a, b = point[1], point[2]
                self._contacts.add((min(a, b), max(a, b)))

    def pos(self, obj: Body) -> np.ndarray:
        return self._pos[obj.body]

    def quat(self, obj: Body) -> np.ndarray:
        return self._quat[obj.body]

    def touching(self, a: Body, b: Body) -> bool:
        x, y = a.body, b.body
        return (min(x, y), max(x, y)) in self._contacts

    def on_ground(self, a: Body) -> bool:
        """Whether ``a`` touches the floor or a ramp board."""
        return any((min(a.body, g), max(a.body, g)) in self._contacts for g in self.ground)

    def on_top(self, a: Body, b: Body) -> bool:
        """``a`` rests on ``b``: touching, with a's centre at least ON_TOP_MIN_DZ above b's."""
        return self.pos(a)[2] - self.pos(b)[2] >= ON_TOP_MIN_DZ and self.touching(a, b)

    def upright(self, a: Body, max_tilt: float = UPRIGHT_MAX_TILT) -> bool:
        """|roll| and |pitch| of ``a`` (pybullet Euler angles) below ``max_tilt``."""
        roll, pitch, _ = p.getEulerFromQuaternion(self.quat(a))
        return abs(roll) < max_tilt and abs(pitch) < max_tilt

    def tilt_from(self, a: Body, normal: np.ndarray) -> float:
        """Angle between a's body z axis and ``normal`` (radians)."""
        z_axis = np.asarray(p.getMatrixFromQuaternion(self.quat(a))).reshape(3, 3)[:, 2]
        return float(np.arccos(np.clip(z_axis @ normal / np.linalg.norm(normal), -1.0, 1.0)))

    def xy_offset(self, a: Body, b: Body) -> np.ndarray:
        """|dx|, |dy| between the centres of ``a`` and ``b``."""
        return np.abs(self.pos(a)[:2] - self.pos(b)[:2])

    def between(self, a: Body, b: Body, c: Body, tol: float = IN_BETWEEN_TOLERANCE) -> bool:
        """a's centre within ``tol`` (x-y) of the midpoint of b's and c's centres."""
        mid = 0.5 * (self.pos(b)[:2] + self.pos(c)[:2])
        return float(np.linalg.norm(self.pos(a)[:2] - mid)) <= tol

    def stacked(self, a: Body, b: Body) -> bool:
        """``a`` sits on ``b`` as a stack level: on top, not on the ground, |dx|, |dy| within tolerance."""
        return (
            self.on_top(a, b)
            and not self.on_ground(a)
            and bool(np.all(self.xy_offset(a, b) <= STACK_XY_TOLERANCE))
        )

    def is_stack(self, objects: Sequence[Body]) -> bool:
        """Whether ``objects`` form one stack, ordered by height, each level ``stacked`` on the one below."""
        ordered = sorted(objects, key=lambda o: self.pos(o)[2])
        return all(self.stacked(upper, lower) for lower, upper in zip(ordered, ordered[1:], strict=False))

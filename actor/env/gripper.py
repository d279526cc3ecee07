"""A free-floating parallel-jaw gripper and the PICK / PLACE primitives of docs/environment.md §2.

Frame: the gripper's origin is its tool point (between the finger pads, ``FINGER_TIP`` above the tips);
its z axis is the approach direction and its y axis the closing direction of the jaws. For an action pose
(x, y, z, θ, φ, ψ), world_R_gripper = Rz(θ)·Ry(φ)·Rx(ψ) · diag(1, −1, −1): straight down at φ = ψ = 0,
with the jaws closing along world y at θ = 0 (``objects.grasp_yaw`` gives the θ for an object).

The palm is a dynamic multibody held by a fixed constraint to the world whose target is moved each step, so
simulated motions have real velocities and contacts; free-space moves (to the pre-pose, away) are kinematic
resets. Each finger is a prismatic link driven by a velocity motor with bounded force. A grasp counts when
both fingers touch the same object with contact normals along the closing axis; the object is then
attached by a fixed constraint, so it moves rigidly with the gripper until a PLACE opens the jaws.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
from numpy.typing import ArrayLike

from actor.env.objects import SimObject
from actor.env.world import World
from common.actions import Pose
from common.config import EnvConfig
from common.geometry import euler_zyx, quaternion_from_matrix

FINGER_HALF = (0.01, 0.005, 0.025)  # width (gripper x), thickness (y, the closing axis), length (z)
FINGER_TIP = 0.0  # m, finger tips below the tool point (the reference: tool point = tips)
PALM_HALF = (0.012, 0.06, 0.01)
PALM_MASS, FINGER_MASS = 0.5, 0.05
PARK = (0.5, 1.5, 0.5)  # far outside the workspace and both cameras
STALL_FRACTION = 0.1  # closing ends when both fingers move slower than this fraction of finger_speed
RELEASE_CLEARANCE = 0.008  # m each finger opens on release, before the gripper is pulled away
NORMAL_ALIGNMENT = 0.7  # |contact normal · closing axis| for a finger contact to count as a grip
TOP_DOWN = np.diag([1.0, -1.0, -1.0])


def gripper_rotation(pose: Pose) -> np.ndarray:
    """world_R_gripper of an action pose."""
    return euler_zyx(pose.theta, pose.phi, pose.psi) @ TOP_DOWN


def _ease_out(n: int) -> np.ndarray:
    """Fractions of a path for n steps, decelerating to rest at the end (so contacts happen slowly)."""
    t = np.arange(1, n + 1) / n
    return 1.0 - (1.0 - t) ** 2


def _ease_in(n: int) -> np.ndarray:
    """Fractions of a path for n steps, accelerating from rest (so a lift leaves its support gently)."""
    t = np.arange(1, n + 1) / n
    return t**2


class Gripper:
    """The gripper of one world; ``holding`` is the attached object, if any."""

    def __init__(self, world: World, cfg: EnvConfig) -> None:
        self.world, self.cfg = world, cfg
        c = self.client = world.client
        palm = p.createCollisionShape(
            p.GEOM_BOX,
            halfExtents=PALM_HALF,
            collisionFramePosition=[0, 0, -self._palm_z()],
            physicsClientId=c,
        )
        finger = p.createCollisionShape(p.GEOM_BOX, halfExtents=FINGER_HALF, physicsClientId=c)
        finger_z = FINGER_TIP - FINGER_HALF[2]
        self.body = p.createMultiBody(
            baseMass=PALM_MASS,
            baseCollisionShapeIndex=palm,
            basePosition=PARK,
            linkMasses=[FINGER_MASS, FINGER_MASS],
            linkCollisionShapeIndices=[finger, finger],
            linkVisualShapeIndices=[-1, -1],
            linkPositions=[[0, FINGER_HALF[1], finger_z], [0, -FINGER_HALF[1], finger_z]],
            linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
            linkParentIndices=[0, 0],
            linkJointTypes=[p.JOINT_PRISMATIC] * 2,
            linkJointAxis=[[0, 1, 0], [0, -1, 0]],
            physicsClientId=c,
        )
        world.keep(self.body)
        p.changeDynamics(self.body, -1, lateralFriction=cfg.friction, physicsClientId=c)
        for link in (0, 1):
            p.changeDynamics(
                self.body, link, lateralFriction=cfg.friction, jointLowerLimit=0.0,
                jointUpperLimit=cfg.gripper_open_width / 2, physicsClientId=c,
            )  # fmt: skip
        for link in (-1, 0, 1):
            p.changeVisualShape(self.body, link, rgbaColor=(0.35, 0.35, 0.38, 1.0), physicsClientId=c)
        # Couple the fingers (q0 = q1) so they close symmetrically and centre what they grip.
        gear = p.createConstraint(
            self.body, 0, self.body, 1, p.JOINT_GEAR, [0, 1, 0], [0, 0, 0], [0, 0, 0], physicsClientId=c
        )
        p.changeConstraint(gear, gearRatio=-1, maxForce=cfg.gripper_max_force, physicsClientId=c)
        self._anchor = p.createConstraint(
            self.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], PARK, physicsClientId=c
        )
        self.holding: SimObject | None = None
        self._grasp: int | None = None
        self._held_rel: tuple | None = None
        self.park()

    @staticmethod
    def _palm_z() -> float:
        return FINGER_HALF[2] * 2 - FINGER_TIP + PALM_HALF[2]

    # -- low-level motions --------------------------------------------------------------------------
    def _set_target(self, pos: ArrayLike, quat: ArrayLike) -> None:
        p.changeConstraint(
            self._anchor,
            jointChildPivot=list(pos),
            jointChildFrameOrientation=list(quat),
            maxForce=self.cfg.gripper_max_force,
            physicsClientId=self.client,
        )

    def _set_fingers(self, velocity: float) -> None:
        p.setJointMotorControlArray(
            self.body,
            [0, 1],
            p.VELOCITY_CONTROL,
            targetVelocities=[velocity, velocity],
            forces=[self.cfg.grip_force] * 2,
            physicsClientId=self.client,
        )

    def _finger_positions(self) -> np.ndarray:
        states = p.getJointStates(self.body, [0, 1], physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def teleport(self, pos: ArrayLike, quat: ArrayLike) -> None:
        """Kinematic free-space move; a held object keeps its pose relative to the gripper."""
        c = self.client
        p.resetBasePositionAndOrientation(self.body, list(pos), list(quat), physicsClientId=c)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._set_target(pos, quat)
        if self.holding is not None:
            opos, oquat = p.multiplyTransforms(pos, quat, *self._held_rel)
            p.resetBasePositionAndOrientation(self.holding.body, opos, oquat, physicsClientId=c)
            p.resetBaseVelocity(self.holding.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)

    def open_instantly(self) -> None:
        for j in (0, 1):
            p.resetJointState(self.body, j, self.cfg.gripper_open_width / 2, 0.0, physicsClientId=self.client)
        self._set_fingers(0.0)

    def park(self) -> None:
        """Move out of the workspace (kinematic), jaws open unless holding."""
        if self.holding is None:
            self.open_instantly()
        self.teleport(PARK, (0.0, 0.0, 0.0, 1.0))

    def _contacts(self, exclude: set[int]) -> bool:
        """Whether the gripper or the held object touches any body outside ``exclude``."""
        c = self.client
        bodies = [self.body] + ([self.holding.body] if self.holding is not None else [])
        skip = exclude | set(bodies)
        return any(pt[2] not in skip for b in bodies for pt in p.getContactPoints(bodyA=b, physicsClientId=c))

    def _move(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        quat: ArrayLike,
        steps: int,
        stop_on_contact: bool,
        lift: bool = False,
    ) -> int:
        """Simulated straight move of the tool point, decelerating to the goal (accelerating from the
        start for a ``lift``); returns the steps taken (early on contact)."""
        for n, s in enumerate(_ease_in(steps) if lift else _ease_out(steps), start=1):
            self._set_target(start + s * (goal - start), quat)
            self.world.step()
            if stop_on_contact and self._contacts(set()):
                pos, _ = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
                self._set_target(pos, quat)
                return n
        return steps

    def _gripped_object(self, objects: list[SimObject], axis: np.ndarray) -> SimObject | None:
        """The object both fingers touch with normals along the closing axis, if any; when the jaws
        squeeze two (a short shape on another), the one whose grip contacts are highest: it is the one
        between the pads, the other only touches the finger tips."""
        heights: list[dict[int, list[float]]] = []
        for link in (0, 1):
            pts = p.getContactPoints(bodyA=self.body, linkIndexA=link, physicsClientId=self.client)
            found: dict[int, list[float]] = {}
            for pt in pts:
                if abs(float(np.dot(pt[7], axis))) >= NORMAL_ALIGNMENT:
                    found.setdefault(pt[2], []).append(pt[5][2])
            heights.append(found)
        both = {b: np.mean(heights[0][b] + heights[1][b]) for b in heights[0].keys() & heights[1].keys()}
        gripped = [o for o in objects if o.body in both]
        return max(gripped, key=lambda o: both[o.body]) if gripped else None

    # -- primitives ---------------------------------------------------------------------------------
    def pick(self, pose: Pose, objects: list[SimObject]) -> tuple[SimObject | None, int]:
        """Open, reset to the pre-pose, approach (stop on contact), close, and lift if something is gripped.
        Returns the grasped object (now held) or None, and the simulation steps taken."""
        cfg, c = self.cfg, self.client
        rot = gripper_rotation(pose)
        quat = quaternion_from_matrix(rot)
        goal = np.array([pose.x, pose.y, pose.z])
        pre = goal - cfg.approach_distance * rot[:, 2]
        self.open_instantly()
        self.teleport(pre, quat)
        steps = self._move(pre, goal, quat, cfg.approach_steps, stop_on_contact=True)
        self._set_fingers(-cfg.finger_speed)
        for _ in range(cfg.close_steps):
            self.world.step()
            steps += 1
            qdot = np.array([s[1] for s in p.getJointStates(self.body, [0, 1], physicsClientId=c)])
            if np.all(np.abs(qdot) < STALL_FRACTION * cfg.finger_speed):
                break
        obj = self._gripped_object(objects, rot[:, 1])
        if obj is None:
            self.park()
            return None, steps
        gpos, gquat = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        opos, oquat = p.getBasePositionAndOrientation(obj.body, physicsClientId=c)
        inv = p.invertTransform(gpos, gquat)
        self._held_rel = p.multiplyTransforms(*inv, opos, oquat)
        self._grasp = p.createConstraint(
            self.body, -1, obj.body, -1, p.JOINT_FIXED, [0, 0, 0], self._held_rel[0], [0, 0, 0],
            self._held_rel[1], physicsClientId=c,
        )  # fmt: skip
        p.changeConstraint(self._grasp, maxForce=cfg.gripper_max_force, physicsClientId=c)
        self.holding = obj
        steps += self._move(np.asarray(gpos), pre, quat, cfg.lift_steps, stop_on_contact=False, lift=True)
        self.park()
        return obj, steps

    def place(self, pose: Pose) -> int:
        """With the held object: reset to the pre-pose, descend until contact, open, release, retreat.
        Returns the simulation steps taken (0 when nothing is held)."""
        if self.holding is None:
            return 0
        cfg, c = self.cfg, self.client
        rot = gripper_rotation(pose)
        quat = quaternion_from_matrix(rot)
        goal = np.array([pose.x, pose.y, pose.z])
        pre = goal - cfg.approach_distance * rot[:, 2]
        self.teleport(pre, quat)
        steps = self._move(pre, goal, quat, cfg.approach_steps, stop_on_contact=True)
        # Release: the jaws spring open instantly (kinematic), so the squeeze's contact penetration cannot
        # kick the object sideways as a simulated opening does.
        p.removeConstraint(self._grasp, physicsClientId=c)
        self._grasp, self.holding, self._held_rel = None, None, None
        q = np.minimum(self._finger_positions() + RELEASE_CLEARANCE, cfg.gripper_open_width / 2)
        for j in (0, 1):
            p.resetJointState(self.body, j, float(q[j]), 0.0, physicsClientId=c)
        self._set_fingers(0.0)
        self.park()
        return steps

    def grasp_state(self) -> tuple:
        """What is held, its pose relative to the gripper and the finger joint states (``restore_grasp``)."""
        joints = p.getJointStates(self.body, [0, 1], physicsClientId=self.client)
        return self.holding, self._held_rel, tuple((s[0], s[1]) for s in joints)

    def restore_grasp(self, state: tuple) -> None:
        """Return to a ``grasp_state``, parked: the same fingers, and nothing held or the same object at
        the same relative pose, attached again by a new fixed constraint. Undoes a tried action."""
        self.drop()
        obj, rel, joints = state
        c = self.client
        for j, (q, qdot) in enumerate(joints):
            p.resetJointState(self.body, j, q, qdot, physicsClientId=c)
        if obj is None:
            return
        self._grasp = p.createConstraint(
            self.body, -1, obj.body, -1, p.JOINT_FIXED, [0, 0, 0], rel[0], [0, 0, 0], rel[1],
            physicsClientId=c,
        )  # fmt: skip
        p.changeConstraint(self._grasp, maxForce=self.cfg.gripper_max_force, physicsClientId=c)
        self.holding, self._held_rel = obj, rel
        self._set_fingers(-self.cfg.finger_speed)  # as after a pick: the jaws keep squeezing
        self.teleport(PARK, (0.0, 0.0, 0.0, 1.0))

    def drop(self) -> None:
        """Forget a held object without simulating (episode reset); the caller removes the bodies."""
        if self._grasp is not None:
            p.removeConstraint(self._grasp, physicsClientId=self.client)
        self._grasp, self.holding, self._held_rel = None, None, None
        self.park()

"""The pybullet world of docs/environment.md §1: floor, physics settings, adaptive settling and the cameras.

One ``World`` owns one DIRECT client. The heightmap is an orthographic top-down depth render by the CPU
tiny renderer, linearised as dist = P[14] / (2d − 1 + P[10]) (the renderer stores depth perspective-style
even for an orthographic matrix) and returned as height above the floor with rows = x and columns = y:
pixel (i, j) covers the square centred at x = x_min + (i + 0.5)·res, y = y_min + (j + 0.5)·res, the
convention of ``common.actions``.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
from numpy.typing import ArrayLike

from common.config import EnvConfig

# Error reduction of joint constraints (not contacts): 1 lets the gripper's moving anchor track its
# target exactly instead of lagging ~2 cm behind a fast move.
CONSTRAINT_ERP = 1.0
# The tiny renderer maps depth D to 2d − 1 = P[14]/D − P[10], which stays in [−1, 1] only for D ≥ 1 m,
# so the camera looks from 1.5 m with the near plane at 1 m (heights up to 0.5 m) and far below the floor.
CAMERA_HEIGHT = 1.5
CAMERA_NEAR = 1.0
CAMERA_FAR = 1.6


def orthographic_matrix(half_x: float, half_y: float, near: float, far: float) -> list[float]:
    """OpenGL glOrtho matrix, column-major as pybullet expects."""
    m = np.zeros((4, 4))
    m[0, 0] = 1.0 / half_x
    m[1, 1] = 1.0 / half_y
    m[2, 2] = -2.0 / (far - near)
    m[2, 3] = -(far + near) / (far - near)
    m[3, 3] = 1.0
    return m.T.reshape(-1).tolist()


class World:
    """Floor, gravity, time step, solver iterations and a counter of every simulation step taken."""

    def __init__(self, cfg: EnvConfig) -> None:
        self.cfg = cfg
        self.client = p.connect(p.DIRECT)
        self._build()

    def _build(self) -> None:
        """Physics settings, the floor and the cameras of an empty simulation."""
        cfg, c = self.cfg, self.client
        p.setGravity(0.0, 0.0, cfg.gravity, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step,
            numSolverIterations=cfg.solver_iterations,
            erp=CONSTRAINT_ERP,
            physicsClientId=c,
        )
        plane_shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.plane = p.createMultiBody(0.0, plane_shape, physicsClientId=c)
        p.changeDynamics(
            self.plane,
            -1,
            lateralFriction=cfg.friction,
            restitution=0.0,
            contactStiffness=cfg.floor_stiffness,
            contactDamping=cfg.floor_damping,
            physicsClientId=c,
        )
        p.changeVisualShape(self.plane, -1, rgbaColor=(0.82, 0.82, 0.8, 1.0), physicsClientId=c)
        self.sim_steps = 0
        self._persistent: set[int] = {self.plane}
        self.static_bodies: list[int] = []
        self._setup_heightmap_camera()

    def rebuild(self) -> None:
        """Empty the simulation (``resetSimulation``) and set the world up again in the same client.

        The result does not depend on what ran before: it is the state of a freshly connected World,
        about 20 ms cheaper than a new client. Bodies of the caller (the gripper) must be created again.
        """
        p.resetSimulation(physicsClientId=self.client)
        self._build()

    # -- bodies -------------------------------------------------------------------------------------
    def keep(self, body: int) -> None:
        """Mark a body (the gripper) as part of the world: never removed, never waited for when settling."""
        self._persistent.add(body)

    def add_static_box(
        self,
        half_extents: ArrayLike,
        pos: ArrayLike,
        quat: ArrayLike = (0.0, 0.0, 0.0, 1.0),
        friction: float | None = None,
        color: ArrayLike | None = None,
    ) -> int:
        """A fixed box (ramp board); removed with the objects by ``remove_all_objects``."""
        c = self.client
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=c)
        body = p.createMultiBody(
            0.0, shape, basePosition=list(pos), baseOrientation=list(quat), physicsClientId=c
        )
        p.changeDynamics(
            body, -1, lateralFriction=self.cfg.friction if friction is None else friction, physicsClientId=c
        )
        p.changeVisualShape(body, -1, rgbaColor=color or (0.55, 0.45, 0.35, 1.0), physicsClientId=c)
        self.static_bodies.append(body)
        return body

    def dynamic_bodies(self) -> list[int]:
        """Every body that is neither part of the world (floor, gripper) nor a static box."""
        skip = self._persistent | set(self.static_bodies)
        ids = (
            p.getBodyUniqueId(i, physicsClientId=self.client)
            for i in range(p.getNumBodies(physicsClientId=self.client))
        )
        return [b for b in ids if b not in skip]

    def remove_all_objects(self) -> None:
        """Remove every object and static box, keeping the floor and the gripper."""
        for body in self.dynamic_bodies() + self.static_bodies:
            p.removeBody(body, physicsClientId=self.client)
        self.static_bodies = []

    # -- simulation ---------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
        self.sim_steps += n

    def at_rest(self, bodies: list[int]) -> bool:
        lin2, ang2 = self.cfg.settle_linear**2, self.cfg.settle_angular**2
        for b in bodies:
            v, w = p.getBaseVelocity(b, physicsClientId=self.client)
            if (
                v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > lin2
                or w[0] * w[0] + w[1] * w[1] + w[2] * w[2] > ang2
            ):
                return False
        return True

    def settle(self, max_steps: int | None = None, bodies: list[int] | None = None) -> int:
        """Step until every body (default: all dynamic ones) has been at rest for two consecutive steps
        (linear < settle_linear, angular < settle_angular) or ``max_steps`` (default settle_max_steps);
        returns the number of steps taken."""
        cap = self.cfg.settle_max_steps if max_steps is None else max_steps
        bodies = self.dynamic_bodies() if bodies is None else bodies
        calm = 0
        for n in range(1, cap + 1):
            self.step()
            calm = calm + 1 if self.at_rest(bodies) else 0
            if calm >= 2:
                return n
        return cap

    # -- cameras ------------------------------------------------------------------------------------
    def _setup_heightmap_camera(self) -> None:
        cfg = self.cfg
        cx, cy = (cfg.workspace_x[0] + cfg.workspace_x[1]) / 2, (cfg.workspace_y[0] + cfg.workspace_y[1]) / 2
        self._cam_z = CAMERA_HEIGHT
        # The tiny renderer samples each pixel at a corner, half a pixel off the centre (+x on rows, −y on
        # columns); shifting the camera by half a pixel puts the samples on the centres of common.actions.
        res = (cfg.workspace_x[1] - cfg.workspace_x[0]) / cfg.heightmap_size
        cx, cy = cx - res / 2, cy + res / 2
        # Up = −x puts x on the image rows (top = x_min) and +y on the columns (left = y_min).
        self._hm_view = p.computeViewMatrix(
            [cx, cy, self._cam_z], [cx, cy, 0.0], [-1.0, 0.0, 0.0], physicsClientId=self.client
        )
        half_x = (cfg.workspace_x[1] - cfg.workspace_x[0]) / 2
        half_y = (cfg.workspace_y[1] - cfg.workspace_y[0]) / 2
        # Image width spans columns (y), height spans rows (x).
        self._hm_proj = orthographic_matrix(half_y, half_x, CAMERA_NEAR, CAMERA_FAR)

    def heightmap(self) -> np.ndarray:
        """(size, size) float32 heights above the floor, rows = x, columns = y; the floor reads 0."""
        n = self.cfg.heightmap_size
        _, _, _, depth, _ = p.getCameraImage(
            n,
            n,
            self._hm_view,
            self._hm_proj,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        d = np.asarray(depth, dtype=np.float64).reshape(n, n)
        proj = self._hm_proj
        dist = proj[14] / (2.0 * d - 1.0 + proj[10])
        return np.maximum(self._cam_z - dist, 0.0).astype(np.float32)

    def render_rgb(self, width: int = 640, height: int = 480) -> np.ndarray:
        """(height, width, 3) uint8 perspective view from beyond x_max, looking back at the workspace, so
        +y runs to the right and x grows towards the viewer, as in a displayed heightmap."""
        cfg = self.cfg
        cx, cy = (cfg.workspace_x[0] + cfg.workspace_x[1]) / 2, (cfg.workspace_y[0] + cfg.workspace_y[1]) / 2
        eye = [cfg.workspace_x[1] + 0.28, cy, 0.3]
        view = p.computeViewMatrix(eye, [cx, cy, 0.02], [0.0, 0.0, 1.0], physicsClientId=self.client)
        proj = p.computeProjectionMatrixFOV(40.0, width / height, 0.05, 3.0, physicsClientId=self.client)
        _, _, rgba, _, _ = p.getCameraImage(
            width,
            height,
            view,
            proj,
            renderer=p.ER_TINY_RENDERER,
            lightDirection=[-0.4, -0.3, 1.0],
            shadow=1,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    def close(self) -> None:
        if self.client >= 0:
            p.disconnect(physicsClientId=self.client)
            self.client = -1

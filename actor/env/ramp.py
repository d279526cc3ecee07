"""The ramp workspace (docs/environment.md §5): two static parallel boards rising outward from a flat strip.

Frame: the strip's centre line passes through the workspace centre along u = (cos yaw, sin yaw); n = (−sin
yaw, cos yaw) points across it. Board 0 lies on the +n side, board 1 on the −n side. Each board's inner
(lower) edge runs along u at ``inner[i]`` from the centre line and ``height[i]`` above the floor; its top
surface rises outward with slope ``slope[i]``. The flat strip is the floor between the two inner edges.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pybullet as p

from actor.env.world import World
from common.config import EnvConfig
from common.geometry import quaternion_from_matrix

STRIP = -1  # region code: the floor between the boards
OUTSIDE = -2  # region code: the floor beyond a board's outer edge


@dataclass(frozen=True)
class Ramp:
    """One episode's board parameters (radians, metres) and, once added, their body ids."""

    yaw: float
    inner: tuple[float, float]
    slope: tuple[float, float]
    height: tuple[float, float]
    centre: tuple[float, float]
    size: tuple[float, float, float]  # along the strip, up the slope, thickness
    bodies: tuple[int, ...] = ()

    @property
    def u(self) -> np.ndarray:
        return np.array([np.cos(self.yaw), np.sin(self.yaw), 0.0])

    @property
    def n(self) -> np.ndarray:
        return np.array([-np.sin(self.yaw), np.cos(self.yaw), 0.0])

    def frame(self, side: int) -> np.ndarray:
        """Rotation of board ``side``: columns = its body x (along the strip), y (up the slope), z (normal)."""
        sign = 1.0 if side == 0 else -1.0
        out = sign * self.n
        a = self.slope[side]
        t = np.cos(a) * out + np.array([0.0, 0.0, np.sin(a)])
        m = -np.sin(a) * out + np.array([0.0, 0.0, np.cos(a)])
        return np.stack([sign * self.u, t, m], axis=1)

    def board_pose(self, side: int) -> tuple[np.ndarray, np.ndarray]:
        """Centre and (x, y, z, w) quaternion of board ``side``'s box."""
        r = self.frame(side)
        sign = 1.0 if side == 0 else -1.0
        edge = np.array([*self.centre, 0.0]) + sign * self.inner[side] * self.n
        edge[2] = self.height[side]
        centre = edge + 0.5 * self.size[1] * r[:, 1] - 0.5 * self.size[2] * r[:, 2]
        return centre, np.asarray(quaternion_from_matrix(r))

    def across(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(along u, along n) coordinates of points ``xy`` (..., 2) relative to the workspace centre."""
        d = np.asarray(xy, dtype=float) - np.asarray(self.centre)
        return d @ self.u[:2], d @ self.n[:2]

    def region(self, xy: np.ndarray) -> np.ndarray:
        """Per point: 0 or 1 (on that board), STRIP, or OUTSIDE (floor beyond the boards)."""
        along, acr = self.across(xy)
        out = np.full(np.shape(acr), STRIP, dtype=int)
        for side, sign in ((0, 1.0), (1, -1.0)):
            w = sign * acr - self.inner[side]
            run = self.size[1] * np.cos(self.slope[side])
            on = (w >= 0.0) & (w <= run) & (np.abs(along) <= 0.5 * self.size[0])
            out = np.where(on, side, np.where(w > run, OUTSIDE, out))
        return out

    def surface(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Height (...) and unit normal (..., 3) of the support (board top or floor) under points ``xy``."""
        _, acr = self.across(xy)
        reg = self.region(xy)
        z = np.zeros(np.shape(acr))
        normal = np.zeros(np.shape(acr) + (3,))
        normal[..., 2] = 1.0
        for side, sign in ((0, 1.0), (1, -1.0)):
            on = reg == side
            w = sign * acr - self.inner[side]
            z = np.where(on, self.height[side] + w * np.tan(self.slope[side]), z)
            normal = np.where(on[..., None], self.frame(side)[:, 2], normal)
        return z, normal

    def on_strip(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points lie on the flat strip at least ``margin`` from both inner edges."""
        _, acr = self.across(xy)
        return (acr < self.inner[0] - margin) & (acr > -self.inner[1] + margin)

    def fits(self, xy: np.ndarray, radius: float | np.ndarray) -> np.ndarray:
        """Whether a footprint of ``radius`` (x-y) centred at ``xy`` lies wholly on the strip or on one board."""
        along, acr = self.across(xy)
        ok = self.on_strip(xy, radius)
        for side, sign in ((0, 1.0), (1, -1.0)):
            w = sign * acr - self.inner[side]
            run = self.size[1] * np.cos(self.slope[side])
            ok |= (w >= radius) & (w <= run - radius) & (np.abs(along) <= 0.5 * self.size[0] - radius)
        return ok

    def strip_centre_offset(self) -> float:
        """Offset along n of the strip's midline from the workspace centre."""
        return 0.5 * (self.inner[0] - self.inner[1])


def sample_ramp(rng: np.random.Generator, cfg: EnvConfig) -> Ramp:
    """Draw one episode's board parameters (docs/environment.md §5)."""
    lo, hi = np.deg2rad(cfg.ramp_slope_deg[0]), np.deg2rad(cfg.ramp_slope_deg[1])
    inner = rng.uniform(*cfg.ramp_inner_offset, size=2)
    slope = rng.uniform(lo, hi, size=2)
    height = rng.uniform(*cfg.ramp_height, size=2)
    return Ramp(
        yaw=float(rng.uniform(0.0, np.pi)),
        inner=(float(inner[0]), float(inner[1])),
        slope=(float(slope[0]), float(slope[1])),
        height=(float(height[0]), float(height[1])),
        centre=(0.5 * sum(cfg.workspace_x), 0.5 * sum(cfg.workspace_y)),
        size=cfg.ramp_board_size,
    )


def add_ramp(world: World, ramp: Ramp) -> Ramp:
    """Create the two static boards through ``world``; returns the ramp with their body ids."""
    half = tuple(0.5 * v for v in ramp.size)
    bodies = tuple(world.add_static_box(half, *ramp.board_pose(side)) for side in (0, 1))
    return replace(ramp, bodies=bodies)


def ramp_of(world: World) -> Ramp | None:
    """The ramp whose boards are ``world``'s two static boxes, recovered from their poses; None on a flat world.

    Lets the success checks and the expert read the board geometry without any state beside the world.
    """
    if len(world.static_bodies) != 2:
        return None
    cfg = world.cfg
    centre = np.array([0.5 * sum(cfg.workspace_x), 0.5 * sum(cfg.workspace_y)])
    boards = []
    for body in world.static_bodies:
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=world.client)
        r = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        edge = (
            np.asarray(pos) - 0.5 * cfg.ramp_board_size[1] * r[:, 1] + 0.5 * cfg.ramp_board_size[2] * r[:, 2]
        )
        boards.append((body, r, edge))
    yaw = float(np.mod(np.arctan2(boards[0][1][1, 0], boards[0][1][0, 0]), np.pi))
    n = np.array([-np.sin(yaw), np.cos(yaw)])
    boards.sort(key=lambda b: -float((b[2][:2] - centre) @ n))
    inner = tuple(abs(float((b[2][:2] - centre) @ n)) for b in boards)
    slope = tuple(float(np.arctan2(b[1][2, 1], np.hypot(b[1][0, 1], b[1][1, 1]))) for b in boards)
    height = tuple(float(b[2][2]) for b in boards)
    return Ramp(
        yaw,
        inner,
        slope,
        height,
        (float(centre[0]), float(centre[1])),
        cfg.ramp_board_size,
        tuple(b[0] for b in boards),
    )

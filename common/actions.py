"""The discrete action grids of docs/method.md §1 and the index <-> pose mapping, for both action spaces.

An action is a vector of grid indices: (px, py, θ) in ``xyt`` and (px, py, θ, z, φ, ψ) in ``6dof``. The
primitive is not part of it: the gripper state g decides PICK (g = 0) or PLACE (g = 1). Pixel (i, j) maps to
its centre, x = x_min + (i + 0.5)·res (rows = x, columns = y), one convention everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from common.config import EnvConfig

ACTION_SPACES = ("xyt", "6dof")
MAX_THETA_BINS = 360  # 0.5°: finer than any pose the gripper can tell apart
FIELDS = {"xyt": ("px", "py", "theta"), "6dof": ("px", "py", "theta", "z", "phi", "psi")}


@dataclass(frozen=True)
class Pose:
    """A gripper pose in the world: position (m) and ZYX Euler angles (rad), R = Rz(θ)·Ry(φ)·Rx(ψ)."""

    x: float
    y: float
    z: float
    theta: float = 0.0
    phi: float = 0.0
    psi: float = 0.0


@dataclass(frozen=True)
class ActionGrid:
    """Grids of one action space over one workspace; ``levels`` are the partial-action sizes q1..q5 choose."""

    action_space: str = "xyt"
    size: int = 90
    x_min: float = 0.35
    y_min: float = -0.15
    workspace: float = 0.3
    theta_bins: int = 8

    def __post_init__(self) -> None:
        if self.action_space not in ACTION_SPACES:
            raise ValueError(f"action_space must be one of {ACTION_SPACES}, got {self.action_space!r}")
        if not 2 <= self.theta_bins <= MAX_THETA_BINS:
            raise ValueError(f"theta_bins must lie in [2, {MAX_THETA_BINS}], got {self.theta_bins}")

    @property
    def resolution(self) -> float:
        return self.workspace / self.size

    @property
    def thetas(self) -> np.ndarray:
        """θ of each bin: k·π/n for k < n (θ and θ + π are the same parallel-jaw pose)."""
        return np.arange(self.theta_bins) * (np.pi / self.theta_bins)

    @property
    def zs(self) -> np.ndarray:
        return np.linspace(0.02, 0.12, 16)

    @property
    def phis(self) -> np.ndarray:
        return np.linspace(-np.pi / 6.0, np.pi / 6.0, 7)

    @property
    def psis(self) -> np.ndarray:
        return np.linspace(-np.pi / 6.0, np.pi / 6.0, 7)

    @property
    def fields(self) -> tuple[str, ...]:
        return FIELDS[self.action_space]

    @property
    def sizes(self) -> tuple[int, ...]:
        """Number of values of each action field, in the order of ``fields``."""
        base = (self.size, self.size, self.theta_bins)
        return base if self.action_space == "xyt" else base + (16, 7, 7)

    @property
    def levels(self) -> tuple[int, ...]:
        """Sizes of the partial actions a1..a_n (a1 = the flattened pixel)."""
        return (self.size * self.size,) + self.sizes[2:]

    # -- pixels -------------------------------------------------------------------------------------
    def pixel_to_xy(self, px: np.ndarray | int, py: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        res = self.resolution
        return (self.x_min + (np.asarray(px) + 0.5) * res, self.y_min + (np.asarray(py) + 0.5) * res)

    def xy_to_pixel(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Nearest pixel centre, clipped into the image."""
        res = self.resolution
        px = np.clip(np.floor((np.asarray(x) - self.x_min) / res), 0, self.size - 1).astype(np.int64)
        py = np.clip(np.floor((np.asarray(y) - self.y_min) / res), 0, self.size - 1).astype(np.int64)
        return px, py

    # -- angles and heights -------------------------------------------------------------------------
    def snap_theta(self, theta: np.ndarray | float) -> np.ndarray:
        """Nearest θ bin, circular with period π (θ and θ+π are the same parallel-jaw grasp)."""
        step = np.pi / self.theta_bins
        return (np.round(np.mod(np.asarray(theta), np.pi) / step).astype(np.int64)) % self.theta_bins

    @staticmethod
    def _nearest(values: np.ndarray, v: np.ndarray | float) -> np.ndarray:
        v = np.asarray(v, dtype=np.float64)
        return np.abs(v[..., None] - values).argmin(axis=-1).astype(np.int64)

    def snap_z(self, z: np.ndarray | float) -> np.ndarray:
        return self._nearest(self.zs, z)

    def snap_phi(self, phi: np.ndarray | float) -> np.ndarray:
        return self._nearest(self.phis, phi)

    def snap_psi(self, psi: np.ndarray | float) -> np.ndarray:
        return self._nearest(self.psis, psi)

    # -- whole actions ------------------------------------------------------------------------------
    def validate(self, action: np.ndarray | list | tuple) -> np.ndarray:
        """Return the action as int64 indices, or raise ValueError naming the field that is wrong."""
        try:
            arr = np.asarray(action)
        except Exception as exc:  # ragged or non-numeric input
            raise ValueError(f"action must be a sequence of {len(self.fields)} integers: {exc}") from exc
        if arr.ndim != 1 or arr.shape[0] != len(self.fields):
            raise ValueError(
                f"action must have {len(self.fields)} indices {self.fields} for action space "
                f"'{self.action_space}', got shape {arr.shape}"
            )
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise ValueError(f"action must hold integers, got dtype {arr.dtype}")
        for name, value, n in zip(self.fields, arr, self.sizes, strict=True):
            if not np.isfinite(value) or value != np.floor(value):
                raise ValueError(f"action field '{name}' must be an integer index, got {value!r}")
            if not 0 <= value < n:
                raise ValueError(f"action field '{name}' = {int(value)} is out of range [0, {n})")
        return arr.astype(np.int64)

    def to_pose(self, action: np.ndarray | list | tuple, z: float | None = None) -> Pose:
        """The pose of a validated action; ``z`` is required (heuristic) in ``xyt``, ignored in ``6dof``."""
        a = self.validate(action)
        x, y = self.pixel_to_xy(a[0], a[1])
        theta = float(self.thetas[a[2]])
        if self.action_space == "xyt":
            if z is None:
                raise ValueError("xyt actions need a heuristic z")
            return Pose(float(x), float(y), float(z), theta)
        return Pose(
            float(x), float(y), float(self.zs[a[3]]), theta, float(self.phis[a[4]]), float(self.psis[a[5]])
        )

    def from_pose(self, pose: Pose) -> np.ndarray:
        """Snap a pose onto the grid (θ circularly); the inverse of ``to_pose`` on grid poses."""
        px, py = self.xy_to_pixel(pose.x, pose.y)
        idx = [int(px), int(py), int(self.snap_theta(pose.theta))]
        if self.action_space == "6dof":
            idx += [int(self.snap_z(pose.z)), int(self.snap_phi(pose.phi)), int(self.snap_psi(pose.psi))]
        return np.asarray(idx, dtype=np.int64)

    def flat_pixel(self, px: np.ndarray | int, py: np.ndarray | int) -> np.ndarray:
        return np.asarray(px) * self.size + np.asarray(py)

    def unflat_pixel(self, flat: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        flat = np.asarray(flat)
        return flat // self.size, flat % self.size


def grid_from_config(env_cfg: EnvConfig) -> ActionGrid:
    """The action grid a run uses, derived from its ``env`` config section."""
    return ActionGrid(
        action_space=env_cfg.action_space,
        size=env_cfg.heightmap_size,
        x_min=env_cfg.workspace_x[0],
        y_min=env_cfg.workspace_y[0],
        workspace=env_cfg.workspace_x[1] - env_cfg.workspace_x[0],
        theta_bins=env_cfg.theta_bins,
    )

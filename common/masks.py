"""The action mask of the paper's DQN comparison (Section 5.1): actions only above an existing object.

"We disallow all pick and place actions that do not move the gripper above an existing object in the
scene." A pixel is *above an object* when the heuristic-z window around it (the window the x-y-θ z heuristic
reads, rows px−w..px+w−1 and the same columns; ``agent.mask_window`` = w) holds a heightmap value higher
than ``agent.explore_min_height`` above the floor, so the gripper would meet that object rather than the
floor. With w = 0 the pixel itself must be on the object (what ε-random actions use without the mask).

    allowed = object_pixels(heightmap, min_height=0.01, window=4)   # (B, S, S) bool

A scene without any such pixel allows every pixel (an empty mask would leave no action at all).
"""

from __future__ import annotations

import numpy as np

from common.config import AgentConfig

MASKS = ("none", "objects")


def object_pixels(heightmap: np.ndarray, min_height: float, window: int = 0) -> np.ndarray:
    """(B, S, S) heights → (B, S, S) bool: pixels whose window holds a height above ``min_height``."""
    hm = np.asarray(heightmap)
    if hm.ndim != 3:
        raise ValueError(f"heightmap must have shape (B, S, S), got {hm.shape}")
    if window < 0:
        raise ValueError(f"mask window must be >= 0, got {window}")
    occupied = hm > min_height
    if window > 0:
        occupied = _window_any(occupied, window)
    empty = ~occupied.reshape(occupied.shape[0], -1).any(axis=1)
    occupied[empty] = True
    return occupied


def _window_any(occupied: np.ndarray, w: int) -> np.ndarray:
    """Whether any cell of rows i−w..i+w−1, columns j−w..j+w−1 (clipped to the image) is set: a box sum over
    an integral image, every pixel at once."""
    b, s, _ = occupied.shape
    integral = np.zeros((b, s + 1, s + 1), np.int32)
    integral[:, 1:, 1:] = occupied.astype(np.int32).cumsum(axis=1).cumsum(axis=2)
    lo = np.clip(np.arange(s) - w, 0, s)
    hi = np.clip(np.arange(s) + w, 0, s)
    box = (
        integral[:, hi[:, None], hi[None, :]]
        - integral[:, lo[:, None], hi[None, :]]
        - integral[:, hi[:, None], lo[None, :]]
        + integral[:, lo[:, None], lo[None, :]]
    )
    return box > 0


def action_mask(heightmap: np.ndarray, agent: AgentConfig) -> np.ndarray | None:
    """The greedy chain's pixel mask under ``agent.action_mask`` (None: no mask), (B, S, S) bool."""
    if agent.action_mask == "none":
        return None
    return object_pixels(heightmap, agent.explore_min_height, agent.mask_window)


def explore_pixels(heightmap: np.ndarray, agent: AgentConfig) -> np.ndarray:
    """The pixels ε-random actions draw from: the action mask when one is set, else on-object pixels."""
    window = agent.mask_window if agent.action_mask == "objects" else 0
    return object_pixels(heightmap, agent.explore_min_height, window)

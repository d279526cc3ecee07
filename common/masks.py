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
import torch
import torch.nn.functional as F

from common.config import AgentConfig

MASKS = ("none", "objects")

Heights = np.ndarray | torch.Tensor


def object_pixels(heightmap: Heights, min_height: float, window: int = 0) -> Heights:
    """(B, S, S) heights → (B, S, S) bool: pixels whose window holds a height above ``min_height``. A numpy
    array gives a numpy array; a tensor gives a tensor on its device, so a learner on a GPU masks its
    batches where they are."""
    if window < 0:
        raise ValueError(f"mask window must be >= 0, got {window}")
    is_numpy = not isinstance(heightmap, torch.Tensor)
    if heightmap.ndim != 3:
        raise ValueError(f"heightmap must have shape (B, S, S), got {tuple(heightmap.shape)}")
    # a numpy comparison makes a fresh array, so a read-only input (a decoded message) needs no copy
    occupied = torch.from_numpy(heightmap > min_height) if is_numpy else heightmap > min_height
    if window > 0:
        occupied = _window_any(occupied, window)
    empty = ~occupied.flatten(1).any(dim=1)
    occupied = occupied | empty[:, None, None]
    return occupied.numpy() if is_numpy else occupied


def _window_any(occupied: torch.Tensor, w: int) -> torch.Tensor:
    """Whether any cell of rows i−w..i+w−1, columns j−w..j+w−1 (clipped to the image) is set: a box sum as
    two 1-D convolutions over zero padding, every pixel at once (CPU: 4.7 ms a batch of 32, 1 ms over numpy)."""
    x = F.pad(occupied[:, None].to(torch.float32), (w, w - 1, w, w - 1))
    ones = torch.ones(2 * w, dtype=x.dtype, device=x.device)
    x = F.conv2d(F.conv2d(x, ones.view(1, 1, -1, 1)), ones.view(1, 1, 1, -1))
    return x[:, 0] > 0.5


def action_mask(heightmap: Heights, agent: AgentConfig) -> Heights | None:
    """The greedy chain's pixel mask under ``agent.action_mask`` (None: no mask), (B, S, S) bool."""
    if agent.action_mask == "none":
        return None
    return object_pixels(heightmap, agent.explore_min_height, agent.mask_window)


def explore_pixels(heightmap: np.ndarray, agent: AgentConfig) -> np.ndarray:
    """The pixels ε-random actions draw from: the action mask when one is set, else on-object pixels."""
    window = agent.mask_window if agent.action_mask == "objects" else 0
    return object_pixels(heightmap, agent.explore_min_height, window)

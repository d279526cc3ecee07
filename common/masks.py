"""The action mask of the paper's DQN comparison (Section 5.1): actions only above an existing object.

"We disallow all pick and place actions that do not move the gripper above an existing object in the
scene." A pixel is allowed when a window around it (rows px−w..px+w−1 and the same columns) holds a
heightmap value higher than ``agent.explore_min_height`` above the floor. The half-width w is the reach of
what the gripper brings down there, from the x-y-θ z heuristic's own windows (``common.geometry``):

- PICK (empty gripper): w = ``agent.mask_window`` (4 = ``PICK_WINDOW``), so the fingers meet an object.
- PLACE (holding): w = ``PLACE_REACH`` (18), the widest window the simulator reads for a held object (a
  brick; a roof reads 13): the held object, centred there, would overlap or touch an object. The state
  (I, H, g) does not say which object is held, so every place gets the widest reach. It is also what the
  bridged tasks need beside an object: h2/h4's second base cube goes on the floor 0.063–0.066 m (centre to
  centre) from the first, up to 17 px from its nearest pixel; a roof or brick over the gap is 4–6 px from
  the nearer cube, so a 4 px window misses most of those too (tests/test_action_mask.py checks every expert
  action).

With w = 0 the pixel itself must be on the object (what ε-random actions use without the mask).

    allowed = object_pixels(heightmap, min_height=0.01, window=4)        # (B, S, S) bool, one window
    allowed = action_mask(heightmap, agent, holding)                     # per row: pick or place reach

A scene without any such pixel allows every pixel (an empty mask would leave no action at all). Cleared
on the expert states of 50 episodes per task (tests/test_action_mask.py prints it): picks 93 % (2s), 89 %
(4s), 88 % (h2), 79 % (h4) of the workspace; places 76 %, 57 %, 57 %, 35 % (with w = 4 on places: 97 %,
93 %, 92 %, 84 %, but 19 of 100 h2 and 169 of 250 h4 expert places forbidden).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from common.config import AgentConfig
from common.geometry import PICK_WINDOW, PLACE_WINDOWS

MASKS = ("none", "objects", "picks")  # picks: the objects mask on PICKs only, PLACEs unmasked

Heights = np.ndarray | torch.Tensor
PLACE_REACH = max(PICK_WINDOW, *PLACE_WINDOWS.values())  # px, the widest heuristic-z window of a held object


def object_pixels(heightmap: Heights, min_height: float, window: int | Heights = 0) -> Heights:
    """(B, S, S) heights → (B, S, S) bool: pixels whose window holds a height above ``min_height``;
    ``window`` is one half-width for every row or (B,) half-widths, one per row. A numpy array gives a
    numpy array; a tensor gives a tensor on its device, so a learner on a GPU masks its batches where they
    are."""
    is_numpy = not isinstance(heightmap, torch.Tensor)
    if heightmap.ndim != 3:
        raise ValueError(f"heightmap must have shape (B, S, S), got {tuple(heightmap.shape)}")
    # a numpy comparison makes a fresh array, so a read-only input (a decoded message) needs no copy
    occupied = torch.from_numpy(heightmap > min_height) if is_numpy else heightmap > min_height
    half = window if isinstance(window, torch.Tensor) else torch.as_tensor(np.asarray(window, np.int64))
    if half.ndim > 1 or half.numel() not in (1, occupied.shape[0]):
        raise ValueError(
            f"mask window must be one int or one per row ({occupied.shape[0]}), got {tuple(half.shape)}"
        )
    if half.device.type == "cpu" and bool((half < 0).any()):  # (a device tensor is built from checked config)
        raise ValueError(f"mask window must be >= 0, got {half.tolist()}")
    occupied = _window_any(occupied, half.to(occupied.device, torch.int64).expand(occupied.shape[0]))
    empty = ~occupied.flatten(1).any(dim=1)
    occupied = occupied | empty[:, None, None]
    return occupied.numpy() if is_numpy else occupied


def _window_any(occupied: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Whether any cell of rows i−w..i+w−1, columns j−w..j+w−1 (clipped to the image; w = 0: the cell
    itself) is set, w = ``half`` of the row: a box count as a running sum down the rows read at each row's
    window ends, then the same along the columns, every row and pixel at once whatever its window (pick and
    place rows of one batch need no per-row loop). CPU, one thread, a batch of 32 with mixed windows:
    2.7 ms (min of 100) against 3.7 ms for the former two-convolution box with one 4 px window for all rows
    (14.8 ms with 18 px), interleaved in one run on 2 shared, loaded cores (medians 11 / 14 / 38 ms)."""
    b, h, w = occupied.shape
    lo, hi = half[:, None], half.clamp(min=1)[:, None]  # w = 0: [i, i + 1)
    x = F.pad(occupied.to(torch.int32), (0, 0, 1, 0)).cumsum(1, dtype=torch.int32)  # (B, H + 1, W)
    r = torch.arange(h, device=occupied.device)[None]
    r0, r1 = (
        (r - lo).clamp(0, h)[:, :, None].expand(b, h, w),
        (r + hi).clamp(0, h)[:, :, None].expand(b, h, w),
    )
    x = F.pad(x.gather(1, r1) - x.gather(1, r0), (1, 0)).cumsum(2, dtype=torch.int32)  # (B, H, W + 1)
    c = torch.arange(w, device=occupied.device)[None]
    c0, c1 = (
        (c - lo).clamp(0, w)[:, None, :].expand(b, h, w),
        (c + hi).clamp(0, w)[:, None, :].expand(b, h, w),
    )
    return (x.gather(2, c1) - x.gather(2, c0)) > 0


def reach(holding: Heights, agent: AgentConfig) -> Heights:
    """(B,) mask half-widths: ``agent.mask_window`` for a PICK row, ``PLACE_REACH`` for a holding (PLACE) row."""
    if isinstance(holding, torch.Tensor):
        return torch.where(holding.bool(), PLACE_REACH, agent.mask_window)
    return np.where(np.asarray(holding, dtype=bool), PLACE_REACH, agent.mask_window)


def action_mask(heightmap: Heights, agent: AgentConfig, holding: Heights | None = None) -> Heights | None:
    """The greedy chain's pixel mask under ``agent.action_mask`` (None: no mask), (B, S, S) bool; ``holding``
    (B,) bool, the gripper state of each row, is what ``objects`` (pick or place reach) and ``picks`` need."""
    if agent.action_mask == "none":
        return None
    if agent.action_mask == "objects":
        return object_pixels(heightmap, agent.explore_min_height, reach(_held(holding, "objects"), agent))
    allowed = object_pixels(heightmap, agent.explore_min_height, agent.mask_window)
    return picks_only(allowed, holding)


def picks_only(allowed: Heights, holding: Heights | None) -> Heights:
    """``picks``: the object mask on the rows whose gripper is empty (PICKs); a holding row (a PLACE) allows
    every pixel (SDQfD's expert picks are all above an object, its places are not)."""
    holding = _held(holding, "picks")
    if isinstance(allowed, torch.Tensor):
        return allowed | torch.as_tensor(holding, dtype=torch.bool, device=allowed.device)[:, None, None]
    return allowed | np.asarray(holding, dtype=bool)[:, None, None]


def _held(holding: Heights | None, mask: str) -> Heights:
    """``holding``, which the ``mask`` rule needs: a missing one is an error naming the call to fix."""
    if holding is None:
        raise ValueError(
            f"agent.action_mask={mask} needs each row's holding flag (action_mask(..., holding))"
        )
    return holding


def explore_pixels(
    heightmap: np.ndarray, agent: AgentConfig, holding: np.ndarray | None = None
) -> np.ndarray:
    """The pixels ε-random actions draw from: the ``objects`` mask (pick or place reach by ``holding``) when it
    is set, else on-object pixels."""
    if agent.action_mask == "objects":
        return object_pixels(heightmap, agent.explore_min_height, reach(_held(holding, "objects"), agent))
    return object_pixels(heightmap, agent.explore_min_height, 0)

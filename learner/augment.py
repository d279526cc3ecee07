"""Exact C4 rotation augmentation of sampled x-y-θ transitions (``learner.augment: c4 | c4_places``).

Turning the whole world by k quarter turns about the workspace centre turns the heightmap by ``np.rot90(hm,
k)`` (rows = x, columns = y, pixel centres about the image centre: pixel (i, j) goes to (n−1−j, i) per
turn), the action pixel with it, and the gripper yaw by k·π/2: θ bin b becomes (b + k·n/2) mod n, n the θ
bins over [0, π). The task, its success and the objects' spawn distribution do not change under the turn.

The in-hand image (``common.geometry.rotated_crop`` at the pick's θ bin) is the crop in the gripper frame,
so it is unchanged by the turn *unless* the turned θ wraps past π an odd number of times: the crop is then
taken at θ − π, its offsets −12..11 run the other way, and the image is the old one turned by 180° and
shifted by one pixel, with one row and one column that were never recorded. So a PICK row is turned only by
the k whose wrap count is even for its own θ bin: k ∈ {0, 1} for b < n/2, {0, 3} for b ≥ n/2 (a failed
pick, holding nothing after, keeps every k). Every such turned row is a transition the simulator produces
in the turned world (tests/test_augment.py executes them in pybullet).

A PLACE row's in-hand image came from an earlier pick whose θ bin the row does not record, so whether that
pick's turn wrapped evenly is unknown: ``c4`` leaves PLACE rows unturned. ``c4_places`` also turns them, by
the k that wrap the place's own bin evenly, keeping the image: the place then acts on the held object as
the image shows it, exactly as the simulator would (the gripper carries it rigidly), but when the unseen
pick wrapped oddly the image's surroundings (neighbours inside the 24-pixel crop) are those of the 180°
turned crop, a state the simulator does not produce.

Not exact: the heuristic-z window (rows px−4..px+3) and the mask window are one pixel off-centre, so a
turned action reads a window shifted by one pixel along one or both axes; z differs only where a height
edge lies on that row or column.

    batch = augment_batch(batch, turns_for(batch, bins, rng), bins)
"""

from __future__ import annotations

import numpy as np

from common.config import Config
from common.transition import TransitionBatch

TURNED = ("heightmap", "next_heightmap")  # what a turn rotates; in-hand images and flags stay


def allowed_turns(batch: TransitionBatch, bins: int, places: bool = False) -> np.ndarray:
    """(B, 4) bool: the quarter turns k that leave row i exact (see the module docstring); PLACE rows (holding)
    only k = 0 unless ``places``."""
    b = np.asarray(batch.action)[:, 2]
    wraps = (b[:, None] + np.arange(4)[None, :] * (bins // 2)) // bins
    holding = np.asarray(batch.holding, bool)
    empty = ~(holding | np.asarray(batch.next_holding, bool))
    ok = (wraps % 2 == 0) | empty[:, None]
    if not places:
        ok[holding, 1:] = False
    return ok


def turns_for(
    batch: TransitionBatch, bins: int, rng: np.random.Generator, places: bool = False
) -> np.ndarray:
    """(B,) int: a turn per row drawn uniformly among its ``allowed_turns``."""
    ok = allowed_turns(batch, bins, places)
    ranks = rng.random(ok.shape) * ok  # the allowed turn with the largest uniform draw: uniform among them
    return ranks.argmax(axis=1)


def turn_pixels(px: np.ndarray, py: np.ndarray, k: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels after k quarter turns of the image, as ``np.rot90(hm, k)`` moves them: (i, j) → (n−1−j, i)."""
    px, py = np.asarray(px).copy(), np.asarray(py).copy()
    for step in range(1, 4):
        turn = k >= step
        px[turn], py[turn] = size - 1 - py[turn], px[turn]
    return px, py


def augment_batch(batch: TransitionBatch, k: np.ndarray, bins: int) -> TransitionBatch:
    """``batch`` with row i's world turned by k[i] quarter turns: heightmaps by ``np.rot90``, the action's
    pixel with them, its θ bin by k·bins/2; one rot90 per group of rows with the same k."""
    arrays = dict(batch.arrays)
    k = np.asarray(k, dtype=np.int64)
    for name in TURNED:
        hm = arrays[name].copy()
        for turn in range(1, 4):
            rows = np.flatnonzero(k == turn)
            if len(rows):
                hm[rows] = np.rot90(hm[rows], turn, axes=(1, 2))
        arrays[name] = hm
    action = np.asarray(arrays["action"]).copy()
    action[:, 0], action[:, 1] = turn_pixels(action[:, 0], action[:, 1], k, arrays["heightmap"].shape[-1])
    action[:, 2] = (action[:, 2] + k * (bins // 2)) % bins
    arrays["action"] = action
    return TransitionBatch(**arrays)


class Augmenter:
    """The batch path's augmentation: ``augment(batch, step)`` turns rows with a stream that depends only on
    (seed, step), so a resumed run augments exactly as the uninterrupted one would have."""

    def __init__(self, cfg: Config) -> None:
        self.enabled = cfg.learner.augment != "none"
        self.places = cfg.learner.augment == "c4_places"
        self.bins, self.seed = cfg.env.theta_bins, cfg.run.seed

    def augment(self, batch: TransitionBatch, step: int) -> TransitionBatch:
        """``batch`` with each row turned by a random exact quarter turn (unchanged with ``none``)."""
        if not self.enabled:
            return batch
        rng = np.random.default_rng([self.seed, step, 4])
        return augment_batch(batch, turns_for(batch, self.bins, rng, self.places), self.bins)

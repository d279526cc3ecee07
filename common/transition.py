"""The observation, transition and batch types every role exchanges (env → dataset/wire → replay → learner)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass
class Observation:
    """State s = (I, H, g): heightmap (90, 90) f32 metres, in-hand image (C, 24, 24) f32, holding flag."""

    heightmap: np.ndarray
    in_hand: np.ndarray
    holding: bool


@dataclass
class Transition:
    """One step of the original MDP. ``action`` holds grid indices (3 in xyt, 6 in 6dof)."""

    obs: Observation
    action: np.ndarray
    reward: float
    done: bool
    next_obs: Observation
    step_left: int
    expert: bool


@dataclass
class TransitionBatch:
    """A batch of transitions as stacked arrays (the learner's input; the replay's and dataset's layout)."""

    heightmap: np.ndarray  # (B, 90, 90) float32
    in_hand: np.ndarray  # (B, C, 24, 24) float32
    holding: np.ndarray  # (B,) bool
    action: np.ndarray  # (B, n) int64
    reward: np.ndarray  # (B,) float32
    done: np.ndarray  # (B,) bool
    next_heightmap: np.ndarray
    next_in_hand: np.ndarray
    next_holding: np.ndarray
    step_left: np.ndarray  # (B,) int64
    expert: np.ndarray  # (B,) bool

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def index(self, idx: np.ndarray | slice) -> TransitionBatch:
        return TransitionBatch(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def concatenate(batches: list[TransitionBatch]) -> TransitionBatch:
        return TransitionBatch(
            **{f.name: np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(TransitionBatch)}
        )

    @staticmethod
    def stack(transitions: list[Transition]) -> TransitionBatch:
        return TransitionBatch(
            heightmap=np.stack([t.obs.heightmap for t in transitions]).astype(np.float32),
            in_hand=np.stack([t.obs.in_hand for t in transitions]).astype(np.float32),
            holding=np.array([t.obs.holding for t in transitions], dtype=bool),
            action=np.stack([np.asarray(t.action, dtype=np.int64) for t in transitions]),
            reward=np.array([t.reward for t in transitions], dtype=np.float32),
            done=np.array([t.done for t in transitions], dtype=bool),
            next_heightmap=np.stack([t.next_obs.heightmap for t in transitions]).astype(np.float32),
            next_in_hand=np.stack([t.next_obs.in_hand for t in transitions]).astype(np.float32),
            next_holding=np.array([t.next_obs.holding for t in transitions], dtype=bool),
            step_left=np.array([t.step_left for t in transitions], dtype=np.int64),
            expert=np.array([t.expert for t in transitions], dtype=bool),
        )


def in_hand_channels(action_space: str) -> int:
    """C of the in-hand image: 1 (rotated crop) in xyt, 3 (projections) in 6dof."""
    return 1 if action_space == "xyt" else 3

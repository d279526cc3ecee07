"""The observation, transition and batch types every role exchanges (env → dataset/wire → replay → learner).

Their fields are the run's ``TransitionSchema`` (common.schema): ``Observation`` and ``Transition`` name the
built-in ones as attributes and keep any field a schema adds in ``extra``; ``TransitionBatch`` holds one
array per batch name (``heightmap`` … ``next_heightmap`` …), whatever the schema lists.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.schema import TransitionSchema, default_schema, in_hand_channels, value

__all__ = ["Observation", "Transition", "TransitionBatch", "in_hand_channels", "observation", "transition"]


@dataclass
class Observation:
    """State s = (I, H, g): heightmap (90, 90) f32 metres, in-hand image (C, 24, 24) f32, holding flag."""

    heightmap: np.ndarray
    in_hand: np.ndarray
    holding: bool
    extra: dict[str, Any] = field(default_factory=dict)  # frame fields a schema adds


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
    extra: dict[str, Any] = field(default_factory=dict)  # row fields a schema adds


def observation(values: dict[str, Any]) -> Observation:
    """An ``Observation`` of frame-field ``values`` by name: its attributes, and the rest in ``extra``."""
    names = ("heightmap", "in_hand", "holding")
    extra = {k: v for k, v in values.items() if k not in names}
    return Observation(values["heightmap"], values["in_hand"], bool(values["holding"]), extra)


def transition(obs: Observation, next_obs: Observation, values: dict[str, Any]) -> Transition:
    """A ``Transition`` of row-field ``values`` by name: its attributes, and the rest in ``extra``."""
    names = ("action", "reward", "done", "step_left", "expert")
    extra = {k: v for k, v in values.items() if k not in names}
    return Transition(obs, next_obs=next_obs, extra=extra, **{k: values[k] for k in names})


class TransitionBatch:
    """A batch of transitions as one array per batch name (the learner's input; the replay's and dataset's
    layout): ``batch.heightmap`` is (B, 90, 90), ``batch.action`` (B, n), ``batch.reward`` (B,), …"""

    __slots__ = ("arrays",)

    def __init__(self, **arrays: np.ndarray) -> None:
        if not arrays:
            raise ValueError("a TransitionBatch needs at least one array")
        object.__setattr__(self, "arrays", dict(arrays))

    def __getattr__(self, name: str) -> np.ndarray:
        if name == "arrays":
            raise AttributeError(name)
        try:
            return self.arrays[name]
        except KeyError:
            raise AttributeError(
                f"TransitionBatch has no array '{name}' (it has {sorted(self.arrays)})"
            ) from None

    def __setattr__(self, name: str, arr: np.ndarray) -> None:
        self.arrays[name] = arr

    def __getstate__(self) -> dict[str, np.ndarray]:
        return self.arrays

    def __setstate__(self, arrays: dict[str, np.ndarray]) -> None:
        """Unpickling (expert workers send batches to their parent) must bypass ``__setattr__``."""
        object.__setattr__(self, "arrays", arrays)

    def __len__(self) -> int:
        return int(next(iter(self.arrays.values())).shape[0])

    def __iter__(self) -> Iterator[str]:
        return iter(self.arrays)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.arrays)

    def index(self, idx: np.ndarray | slice) -> TransitionBatch:
        return TransitionBatch(**{name: arr[idx] for name, arr in self.arrays.items()})

    @staticmethod
    def concatenate(batches: Sequence[TransitionBatch]) -> TransitionBatch:
        names = batches[0].names
        return TransitionBatch(**{n: np.concatenate([b.arrays[n] for b in batches]) for n in names})

    @staticmethod
    def stack(transitions: Sequence[Transition], schema: TransitionSchema | None = None) -> TransitionBatch:
        """The batch of ``transitions`` in the schema's dtypes (default: the built-in fields)."""
        schema = schema or default_schema()
        arrays = {}
        for f in schema.frame_fields:
            arrays[f.name] = np.stack([value(t.obs, f.name) for t in transitions]).astype(f.dtype)
            arrays[f"next_{f.name}"] = np.stack([value(t.next_obs, f.name) for t in transitions]).astype(
                f.dtype
            )
        for f in schema.row_fields:
            arrays[f.name] = np.stack([np.asarray(value(t, f.name)) for t in transitions]).astype(f.dtype)
        return TransitionBatch(**{n: arrays[n] for n in schema.batch_names})

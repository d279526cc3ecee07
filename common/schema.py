"""The transition schema: one field table from which every layout of a transition is derived.

A run's ``WireSpec`` (action space, image sizes, action grid and value bounds, all from the config) gives its
``TransitionSchema`` (``spec.schema``): an ordered table of ``Field`` entries (name, dtype, per-row shape,
observation frame or not, float16-eligible image or not, inclusive value bounds). The wire encoder and
decoder (``common.wire``), the expert dataset reader and writer (``common.dataset``), the replay's
preallocated tables with their gather and nbytes (``replay.storage``) and the learner's batch tensors
(``learner.batches``) all walk this table, as Acme derives Reverb table signatures from the environment
spec. Adding a field to the transition is one entry in ``_base_fields`` (or, for an experiment,
``WireSpec(extra_fields=...)``) plus the code that produces its value.

Frame fields (heightmap, in_hand, holding) belong to an observation: a batch holds them twice, as ``name``
and ``next_name``, and the replay stores each frame once. Row fields (action, reward, done, step_left,
expert) appear once per transition. A field that is not an attribute of ``Observation`` / ``Transition``
lives in their ``extra`` dict.

Float16 policy (the one rule, used by the wire, the dataset and the learner's in-memory expert copy,
``half_if_close``): an image is sent or stored as float16 when every value converts to a finite float16
within ``FLOAT16_TOLERANCE`` (0.1 mm for heights, exact for the 6-DOF voxel counts), else as float32; a
non-finite value never takes the float16 path (and the bounds refuse it anyway). Images read back as float32
unless the caller asks to keep float16. The replay's tables store images as float16 unconditionally: the
bounds keep heights within [-0.05, 1.0] m, where float16 is finite and within 0.5 mm.

Counters that identify data (sequence numbers, incarnations, episodes, step indices, policy versions) lie in
``[0, MAX_COUNTER]`` (2^53): exact as float64 and JSON numbers, and far from int64 overflow.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.actions import grid_from_config

FLOAT16_TOLERANCE = (
    1e-4  # metres: the largest round-trip error allowed when sending/storing images as float16
)
MAX_COUNTER = 2**53
IN_HAND_SIZE = 24
HEIGHT_MARGIN = 0.05  # metres below the floor a noisy heightmap may read
HEIGHT_CEILING = 1.0  # metres: no scene is taller; the camera looks down from below this
LONGEST_EPISODE = 20  # the longest task cap (h4); ``env.max_steps`` raises it
_INT_WIRE = ("<i8", "<i4", "<i2", "|i1", "<u2", "|u1")


def in_hand_channels(action_space: str) -> int:
    """C of the in-hand image: 1 (rotated crop) in xyt, 3 (projections) in 6dof."""
    return 1 if action_space == "xyt" else 3


def half_if_close(arr: np.ndarray) -> np.ndarray:
    """``arr`` as float16 when that is finite and within ``FLOAT16_TOLERANCE`` everywhere, else as float32."""
    arr = np.asarray(arr)
    if arr.dtype == np.float16:
        return arr
    arr = arr.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore", over="ignore"):
        half = arr.astype(np.float16)
        if arr.size == 0:
            return half
        # NaN input or a float16 overflow (inf) makes the error NaN or inf, which fails the comparison.
        close = float(np.abs(half.astype(np.float32) - arr).max()) < FLOAT16_TOLERANCE
    return half if close else arr


@dataclass(frozen=True)
class Field:
    """One transition field. ``shape`` is per row; ``low``/``high`` are inclusive bounds (``high`` may be a
    tuple, one bound per last-axis entry); ``integral`` further restricts floats to whole numbers;
    ``store`` is the replay table's dtype when narrower than ``dtype`` (images are stored float16)."""

    name: str
    dtype: str
    shape: tuple[int, ...] = ()
    frame: bool = False
    image: bool = False
    low: float | None = None
    high: float | tuple[float, ...] | None = None
    integral: bool = False
    store: str | None = None

    @functools.cached_property
    def batch_names(self) -> tuple[str, ...]:
        """The names this field has in a batch: ``name``, and ``next_name`` for a frame field."""
        return (self.name, f"next_{self.name}") if self.frame else (self.name,)

    @property
    def store_dtype(self) -> np.dtype:
        return np.dtype("float16" if self.image else self.store or self.dtype)

    @functools.cached_property
    def wire_dtypes(self) -> tuple[str, ...]:
        """The array dtypes accepted for this field on the wire and on disk."""
        dt = np.dtype(self.dtype)
        if self.image:
            return ("<f4", "<f2")
        return _INT_WIRE if dt.kind == "i" else (dt.newbyteorder("<").str,)

    def problem(self, arr: np.ndarray, label: str = "") -> str | None:
        """Why ``arr`` (rows of this field, any leading shape) is not finite or breaks the bounds, or None.

        The common case costs one min and one max (float16 is widened first: numpy reduces float16 slowly);
        NaN fails the min/max test too, so finiteness is checked only off that path."""
        label = label or self.name
        arr = np.asarray(arr)
        if arr.size == 0 or (arr.dtype.kind not in "fc" and self.low is None):
            return None
        ceiling = self._half_ceiling
        if arr.dtype == np.float16 and ceiling is not None and int(arr.view(np.uint16).max()) <= ceiling:
            return None  # every value is a non-negative float16 no larger than the bound (NaN/inf are larger)
        a = arr.astype(np.float32) if arr.dtype == np.float16 else arr
        high = self._high
        if high is not None and high.ndim == 0 and not self.integral:
            if self.low <= a.min() and a.max() <= high:
                return None
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            return f"field '{label}': holds NaN or infinite values"
        if high is None:
            return None
        return self._out_of_bounds(a, high, label)

    @functools.cached_property
    def _high(self) -> np.ndarray | None:
        return None if self.high is None else np.asarray(self.high)

    @functools.cached_property
    def _half_ceiling(self) -> int | None:
        """The bit pattern of the largest float16 within ``high``, when ``low`` <= 0 lets every non-negative
        value pass (then a float16 array passes iff its largest uint16 view is at most this), else None."""
        if (
            self.low is None
            or self.low > 0
            or np.ndim(self.high)
            or self.integral
            or not 0 <= self.high < 65504
        ):
            return None
        h = np.float16(self.high)
        if float(h) > self.high:
            h = np.nextafter(h, np.float16(-np.inf))
        return int(np.asarray(h).view(np.uint16))

    def _out_of_bounds(self, a: np.ndarray, high: np.ndarray, label: str) -> str | None:
        bad = (a < self.low) | (a > high)
        if self.integral:
            bad |= a != np.round(a)
        if not bad.any():
            return None
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        value = a[where].item()
        col = f"[{where[-1]}]" if high.ndim else ""
        top = (high[where[-1]] if high.ndim else high).item()
        if np.dtype(self.dtype).kind == "i":
            return f"field '{label}{col}' = {value} is out of range [{self.low}, {top + 1})"
        kind = "a whole number in " if self.integral else ""
        return f"field '{label}{col}' = {value} is outside {kind}[{self.low}, {top}]"


class TransitionSchema:
    """The ordered field table of one run (see the module docstring); built by ``WireSpec.schema``."""

    def __init__(self, fields: Iterable[Field]) -> None:
        self.fields = tuple(fields)
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"transition schema: duplicate field names in {names}")
        self.frame_fields = tuple(f for f in self.fields if f.frame)
        self.row_fields = tuple(f for f in self.fields if not f.frame)
        self._by_batch_name = {n: f for f in self.fields for n in f.batch_names}
        self.batch_names = tuple(self._by_batch_name)

    def field(self, batch_name: str) -> Field:
        """The field behind a batch name (``next_heightmap`` → heightmap)."""
        return self._by_batch_name[batch_name]

    def batch_shape(self, batch_name: str, rows: int) -> tuple[int, ...]:
        return (rows, *self.field(batch_name).shape)

    @functools.cached_property
    def row_bytes(self) -> int:
        """Bytes of one transition at full (float32/int64) width, every frame field counted twice."""
        return sum(math.prod(f.shape) * np.dtype(f.dtype).itemsize * len(f.batch_names) for f in self.fields)

    def empty(self, rows: int) -> dict[str, np.ndarray]:
        """Zero arrays for ``rows`` transitions, by batch name, in the batch dtypes."""
        return {n: np.zeros(self.batch_shape(n, rows), self.field(n).dtype) for n in self.batch_names}

    def cast(self, arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The schema's arrays of ``arrays`` in their batch dtypes (float32 images), without copies if they are."""
        return {n: np.asarray(arrays[n]).astype(self.field(n).dtype, copy=False) for n in self.batch_names}

    def problem(self, arrays: Mapping[str, np.ndarray], rows: int | None = None) -> str | None:
        """Why ``arrays`` (a batch by name) does not fit the schema (missing or unknown names, shapes, bounds),
        or None. ``rows`` defaults to the length of the ``action`` array."""
        missing = [n for n in self.batch_names if n not in arrays]
        if missing:
            return f"missing arrays {missing}"
        unknown = sorted(set(arrays) - set(self.batch_names))
        if unknown:
            return f"unknown arrays {unknown}"
        if rows is None:
            first = np.asarray(arrays[self.batch_names[0]])
            rows = int(first.shape[0]) if first.ndim else -1
        for name in self.batch_names:
            problem = self.array_problem(name, np.asarray(arrays[name]), rows)
            if problem:
                return problem
        return None

    def array_problem(self, name: str, arr: np.ndarray, rows: int) -> str | None:
        """Why batch array ``name`` (``rows`` rows) has the wrong shape or breaks its bounds, or None."""
        want = self.batch_shape(name, rows)
        if tuple(arr.shape) != want:
            return f"wrong shape for '{name}': {tuple(arr.shape)}, expected {want}"
        return self.field(name).problem(arr, name)


def value(obj: Any, name: str) -> Any:
    """Field ``name`` of an ``Observation`` or ``Transition``: its attribute, or its ``extra`` entry."""
    extra = getattr(obj, "extra", None) or {}
    if name in extra:
        return extra[name]
    try:
        return getattr(obj, name)
    except AttributeError:
        raise ValueError(
            f"{type(obj).__name__} lacks field '{name}' (neither an attribute nor in extra)"
        ) from None


@dataclass(frozen=True)
class WireSpec:
    """What a run's transitions look like: image sizes, action index ranges and value bounds (its schema)."""

    action_space: str = "xyt"
    heightmap_size: int = 90
    in_hand_channels: int = 1
    action_sizes: tuple[int, ...] = (90, 90, 8)
    in_hand_size: int = IN_HAND_SIZE
    height_range: tuple[float, float] = (-HEIGHT_MARGIN, HEIGHT_CEILING)
    max_step_left: int = LONGEST_EPISODE
    extra_fields: tuple[Field, ...] = ()

    @classmethod
    def from_config(cls, cfg: Any) -> WireSpec:
        """The spec of a run ``Config``: its ``env`` section decides shapes and bounds (Perlin noise widens
        the height range by its amplitude, ``env.max_steps`` raises the step budget)."""
        env = cfg.env
        grid = grid_from_config(env)
        return cls(
            action_space=grid.action_space,
            heightmap_size=grid.size,
            in_hand_channels=in_hand_channels(grid.action_space),
            action_sizes=tuple(grid.sizes),
            **env_bounds(env.perlin_noise, env.max_steps, env.workspace_z[1]),
        )

    @property
    def heightmap_shape(self) -> tuple[int, int]:
        return (self.heightmap_size, self.heightmap_size)

    @property
    def in_hand_shape(self) -> tuple[int, int, int]:
        return (self.in_hand_channels, self.in_hand_size, self.in_hand_size)

    @functools.cached_property
    def schema(self) -> TransitionSchema:
        return TransitionSchema(_base_fields(self) + self.extra_fields)


def env_bounds(perlin_noise: float, max_steps: int, workspace_top: float = HEIGHT_CEILING) -> dict[str, Any]:
    """``height_range`` and ``max_step_left`` of an env config: Perlin noise widens the height range by its
    amplitude, ``max_steps`` (0: the tasks' own caps) raises the step budget."""
    noise = float(perlin_noise)
    return {
        "height_range": (-HEIGHT_MARGIN - noise, max(HEIGHT_CEILING, float(workspace_top)) + noise),
        "max_step_left": max(LONGEST_EPISODE, int(max_steps)),
    }


@functools.cache
def default_schema() -> TransitionSchema:
    """The built-in fields at the default sizes: what encoders use when no run schema is given (encoding
    needs only the names, kinds and dtypes, which every run shares)."""
    return WireSpec().schema


def _base_fields(spec: WireSpec) -> tuple[Field, ...]:
    """The transition of docs/design.md §4: state (I, H, g), action, reward, done, next state, budget, flag."""
    low, high = spec.height_range
    hand_high = high if spec.action_space == "xyt" else float(spec.in_hand_size)  # 6-DOF: voxel counts
    hand_low = low if spec.action_space == "xyt" else 0.0
    return (
        Field("heightmap", "float32", spec.heightmap_shape, frame=True, image=True, low=low, high=high),
        Field("in_hand", "float32", spec.in_hand_shape, frame=True, image=True, low=hand_low, high=hand_high),
        Field("holding", "bool", frame=True),
        Field(
            "action",
            "int64",
            (len(spec.action_sizes),),
            low=0,
            high=tuple(s - 1 for s in spec.action_sizes),
            store="int16",
        ),
        Field("reward", "float32", low=0.0, high=1.0, integral=True),
        Field("done", "bool"),
        Field("step_left", "int64", low=0, high=spec.max_step_left, store="int32"),
        Field("expert", "bool"),
    )

"""The wire format every role speaks (docs/design.md §4): msgpack maps, arrays as ``[dtype, shape, raw bytes]``.

Every message is a msgpack map (``use_bin_type=True``) with ``v`` (``VERSION``) and ``kind``; optionally the
whole map is zstd level 1 compressed (``compress=True``), which decoders detect by the zstd frame magic.
Arrays travel as ``[dtype.str, shape, bytes]``, C-contiguous little-endian. Heightmaps and in-hand images
travel as float16 when the round trip stays within ``FLOAT16_TOLERANCE`` (0.1 mm), else as float32; they
always decode to float32.

Kinds and their encoders / decoders (decoders take a ``WireSpec`` where shapes depend on the run):

- ``transition``: ``encode_transition(tr, actor=, incarnation=, episode=, t=, seq=, policy_version=)`` /
  ``decode_transition(data, spec) -> TransitionMessage``.
- ``ack``: ``encode_ack(actor, incarnation, seqs)`` / ``decode_ack(data) -> Ack``.
- ``sample_request``: ``encode_sample_request(batch_size, phase)`` / ``decode_sample_request(data)``;
  phase is ``"pretrain"`` (expert table only) or ``"selfplay"`` (mixed by expert_fraction).
- ``batch``: ``encode_batch(batch, ids=, table=, policy_version=, phase=)`` / ``decode_batch(data, spec)``;
  the reply to a sample request. ``retry``: ``encode_retry(reason, after)`` / ``decode_retry`` is the reply
  when the replay cannot serve yet (min_size, rate limiter); ``decode_sample_reply`` returns either.
- ``weights``: ``encode_weights(version, step, arch, tensors)`` / ``decode_weights(data) -> Weights``
  with a crc32 ``checksum`` over the tensor bytes in name order.
- ``stats``: ``encode_stats(role, ident, data)`` / ``decode_stats``; ``control``: ``encode_control(command)``
  / ``decode_control`` with command ``stop``, ``pause`` or ``resume``.

Decoding validates everything (kind, version, field types, dtypes, shapes, finite values, index ranges) and
raises ``WireError`` (a ValueError) whose message names the field and the problem.
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import zstandard

from common.actions import grid_from_config
from common.errors import Asrse3Error
from common.keys import check_chunk
from common.transition import Observation, Transition, TransitionBatch, in_hand_channels

VERSION = 1
FLOAT16_TOLERANCE = 1e-4  # metres
IN_HAND_SIZE = 24
MAX_MESSAGE_BYTES = 1 << 31  # a decompressed message larger than this is refused
MAX_BATCH = 4096
PHASES = ("pretrain", "selfplay")
CONTROL_COMMANDS = ("stop", "pause", "resume")
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_FLOATS = {"<f4": np.float32, "<f2": np.float16}
_IMAGE_DTYPES = ("<f4", "<f2")
_INT_DTYPES = ("<i8", "<i4", "<i2", "|i1", "<u2", "|u1")
_TENSOR_DTYPES = ("<f4", "<f2", "<f8", "<i8", "<i4", "|b1", "|u1")


class WireError(Asrse3Error, ValueError):
    """A message that does not decode or does not match the run's spec; the message says why."""


@dataclass(frozen=True)
class WireSpec:
    """What a run's messages must look like: heightmap size, in-hand channels, action index ranges."""

    action_space: str = "xyt"
    heightmap_size: int = 90
    in_hand_channels: int = 1
    action_sizes: tuple[int, ...] = (90, 90, 8)
    in_hand_size: int = IN_HAND_SIZE

    @classmethod
    def from_config(cls, cfg: Any) -> WireSpec:
        """The spec of a run ``Config`` (its ``env`` section decides everything)."""
        grid = grid_from_config(cfg.env)
        return cls(
            action_space=grid.action_space,
            heightmap_size=grid.size,
            in_hand_channels=in_hand_channels(grid.action_space),
            action_sizes=tuple(grid.sizes),
        )

    @property
    def heightmap_shape(self) -> tuple[int, int]:
        return (self.heightmap_size, self.heightmap_size)

    @property
    def in_hand_shape(self) -> tuple[int, int, int]:
        return (self.in_hand_channels, self.in_hand_size, self.in_hand_size)


# -- framing ----------------------------------------------------------------------------------------------
def _pack(msg: dict[str, Any], compress: bool) -> bytes:
    data = msgpack.packb(msg, use_bin_type=True)
    return zstandard.ZstdCompressor(level=1).compress(data) if compress else data


def is_compressed(data: bytes) -> bool:
    return bytes(data[:4]) == _ZSTD_MAGIC


def _unpack(data: bytes | bytearray | memoryview, kind: str | tuple[str, ...]) -> dict[str, Any]:
    data = bytes(data)
    if is_compressed(data):
        try:
            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=MAX_MESSAGE_BYTES)
        except zstandard.ZstdError as exc:
            raise WireError(f"corrupt zstd frame: {exc}") from exc
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError(f"not a msgpack message: {type(exc).__name__}: {exc}") from exc
    if not isinstance(msg, dict):
        raise WireError(f"message must be a msgpack map, got {type(msg).__name__}")
    if msg.get("v") != VERSION:
        raise WireError(f"field 'v': schema version {msg.get('v')!r}, this build speaks {VERSION}")
    kinds = (kind,) if isinstance(kind, str) else kind
    if msg.get("kind") not in kinds:
        raise WireError(f"field 'kind': expected {' or '.join(kinds)}, got {msg.get('kind')!r}")
    return msg


def peek_kind(data: bytes) -> str:
    """The ``kind`` of a message without validating its body (for routing by kind)."""
    return _unpack(
        data, ("transition", "ack", "sample_request", "batch", "retry", "weights", "stats", "control")
    )["kind"]


# -- field checks -----------------------------------------------------------------------------------------
def _get(msg: dict[str, Any], name: str, types: type | tuple[type, ...], where: str = "") -> Any:
    label = f"{where}{name}"
    if name not in msg:
        raise WireError(f"field '{label}' is missing")
    value = msg[name]
    ok_types = types if isinstance(types, tuple) else (types,)
    if isinstance(value, bool) and bool not in ok_types:
        raise WireError(f"field '{label}': expected {ok_types[0].__name__}, got bool")
    if not isinstance(value, ok_types):
        raise WireError(f"field '{label}': expected {ok_types[0].__name__}, got {type(value).__name__}")
    return value


def _int(msg: dict[str, Any], name: str, lo: int = 0, where: str = "") -> int:
    value = _get(msg, name, int, where)
    if value < lo:
        raise WireError(f"field '{where}{name}' = {value} must be >= {lo}")
    return value


def _float(msg: dict[str, Any], name: str, where: str = "") -> float:
    value = float(_get(msg, name, (float, int), where))
    if not math.isfinite(value):
        raise WireError(f"field '{where}{name}' = {value} is not finite")
    return value


def _chunk_field(msg: dict[str, Any], name: str) -> str:
    value = _get(msg, name, str)
    try:
        return check_chunk(value, f"field '{name}'")
    except ValueError as exc:
        raise WireError(str(exc)) from exc


# -- arrays -----------------------------------------------------------------------------------------------
def pack_array(arr: np.ndarray) -> list[Any]:
    """``[dtype, shape, raw bytes]`` of ``arr`` as C-contiguous little-endian."""
    arr = np.asarray(arr)
    if arr.dtype.byteorder == ">" or (arr.dtype.byteorder == "=" and not np.little_endian):
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    arr = np.ascontiguousarray(arr)
    return [arr.dtype.str, list(arr.shape), arr.tobytes()]


def pack_image(arr: np.ndarray, half: bool = True) -> list[Any]:
    """Pack a height image, as float16 when that loses less than ``FLOAT16_TOLERANCE``."""
    arr = np.asarray(arr)
    if arr.dtype == np.float16:
        return pack_array(arr)
    arr = arr.astype(np.float32, copy=False)
    if half:
        h = arr.astype(np.float16)
        with np.errstate(invalid="ignore", over="ignore"):
            err = np.abs(h.astype(np.float32) - arr)
        if arr.size == 0 or float(err.max()) < FLOAT16_TOLERANCE:
            return pack_array(h)
    return pack_array(arr)


def unpack_array(
    item: Any,
    name: str,
    dtypes: tuple[str, ...],
    shape: tuple[int | None, ...] | None = None,
    finite: bool = True,
) -> np.ndarray:
    """Decode ``[dtype, shape, bytes]``; ``shape`` entries of None match any length."""
    if not isinstance(item, (list, tuple)) or len(item) != 3:
        raise WireError(f"field '{name}': an array must be [dtype, shape, bytes]")
    dtype, dims, raw = item
    if not isinstance(dtype, str) or dtype not in dtypes:
        raise WireError(f"field '{name}': dtype {dtype!r} is not one of {', '.join(dtypes)}")
    if not isinstance(dims, (list, tuple)) or not all(
        isinstance(d, int) and not isinstance(d, bool) for d in dims
    ):
        raise WireError(f"field '{name}': shape must be a list of integers, got {dims!r}")
    if any(d < 0 for d in dims):
        raise WireError(f"field '{name}': negative dimension in shape {list(dims)}")
    if shape is not None and (
        len(dims) != len(shape) or any(s is not None and s != d for s, d in zip(shape, dims, strict=False))
    ):
        want = ["*" if s is None else s for s in shape]
        raise WireError(f"field '{name}': shape {list(dims)} does not match the run's {want}")
    if not isinstance(raw, (bytes, bytearray)):
        raise WireError(f"field '{name}': array data must be bytes")
    dt = np.dtype(dtype)
    count = math.prod(dims)
    if len(raw) != count * dt.itemsize:
        raise WireError(f"field '{name}': {len(raw)} bytes for shape {list(dims)} of {dtype}")
    arr = np.frombuffer(raw, dtype=dt).reshape(dims)
    if finite and dt.kind == "f" and not np.isfinite(arr).all():
        raise WireError(f"field '{name}': holds NaN or infinite values")
    return arr


def _image(item: Any, name: str, shape: tuple[int, ...], keep_half: bool = False) -> np.ndarray:
    arr = unpack_array(item, name, _IMAGE_DTYPES, shape)
    return arr if keep_half and arr.dtype == np.float16 else arr.astype(np.float32)


def _action(item: Any, name: str, sizes: tuple[int, ...], batch: int | None = None) -> np.ndarray:
    shape: tuple[int | None, ...] = (len(sizes),) if batch is None else (batch, len(sizes))
    arr = unpack_array(item, name, _INT_DTYPES, shape).astype(np.int64)
    bad = (arr < 0) | (arr >= np.asarray(sizes, dtype=np.int64))
    if bad.any():
        col = int(np.nonzero(bad)[-1][0])
        value = int(arr.reshape(-1, len(sizes))[bad.reshape(-1, len(sizes)).any(axis=1)][0, col])
        raise WireError(f"field '{name}[{col}]' = {value} is out of range [0, {sizes[col]})")
    return arr


# -- transition -------------------------------------------------------------------------------------------
@dataclass
class TransitionMessage:
    """A decoded transition with its delivery and provenance fields."""

    transition: Transition
    actor: str
    incarnation: int
    episode: int
    t: int
    seq: int
    policy_version: int


def _pack_obs(obs: Observation, half: bool) -> dict[str, Any]:
    return {
        "heightmap": pack_image(obs.heightmap, half),
        "in_hand": pack_image(obs.in_hand, half),
        "holding": bool(obs.holding),
    }


def encode_transition(
    tr: Transition,
    *,
    actor: str,
    incarnation: int,
    episode: int,
    t: int,
    seq: int,
    policy_version: int = 0,
    half: bool = True,
    compress: bool = False,
) -> bytes:
    msg = {
        "v": VERSION,
        "kind": "transition",
        "actor": check_chunk(actor, "actor id"),
        "incarnation": int(incarnation),
        "episode": int(episode),
        "t": int(t),
        "seq": int(seq),
        "policy_version": int(policy_version),
        "obs": _pack_obs(tr.obs, half),
        "action": pack_array(np.asarray(tr.action, dtype=np.int64)),
        "reward": float(tr.reward),
        "done": bool(tr.done),
        "next_obs": _pack_obs(tr.next_obs, half),
        "step_left": int(tr.step_left),
        "expert": bool(tr.expert),
    }
    return _pack(msg, compress)


def _unpack_obs(msg: dict[str, Any], name: str, spec: WireSpec, keep_half: bool) -> Observation:
    obs = _get(msg, name, dict)
    return Observation(
        heightmap=_image(obs.get("heightmap"), f"{name}.heightmap", spec.heightmap_shape, keep_half),
        in_hand=_image(obs.get("in_hand"), f"{name}.in_hand", spec.in_hand_shape, keep_half),
        holding=_get(obs, "holding", bool, f"{name}."),
    )


def decode_transition(data: bytes, spec: WireSpec, keep_half: bool = False) -> TransitionMessage:
    """Decode and validate; images are float32 unless ``keep_half`` leaves float16 ones as read-only float16
    (the replay stores float16 anyway and skips two conversions per image)."""
    msg = _unpack(data, "transition")
    tr = Transition(
        obs=_unpack_obs(msg, "obs", spec, keep_half),
        action=_action(msg.get("action"), "action", spec.action_sizes),
        reward=_float(msg, "reward"),
        done=_get(msg, "done", bool),
        next_obs=_unpack_obs(msg, "next_obs", spec, keep_half),
        step_left=_int(msg, "step_left"),
        expert=_get(msg, "expert", bool),
    )
    return TransitionMessage(
        transition=tr,
        actor=_chunk_field(msg, "actor"),
        incarnation=_int(msg, "incarnation"),
        episode=_int(msg, "episode"),
        t=_int(msg, "t"),
        seq=_int(msg, "seq"),
        policy_version=_int(msg, "policy_version"),
    )


# -- ack --------------------------------------------------------------------------------------------------
@dataclass
class Ack:
    actor: str
    incarnation: int
    seqs: np.ndarray  # int64


def encode_ack(actor: str, incarnation: int, seqs: np.ndarray | list[int]) -> bytes:
    msg = {
        "v": VERSION,
        "kind": "ack",
        "actor": check_chunk(actor, "actor id"),
        "incarnation": int(incarnation),
        "seqs": pack_array(np.asarray(seqs, dtype=np.int64).reshape(-1)),
    }
    return _pack(msg, False)


def decode_ack(data: bytes) -> Ack:
    msg = _unpack(data, "ack")
    seqs = unpack_array(msg.get("seqs"), "seqs", ("<i8",), (None,))
    if (seqs < 0).any():
        raise WireError("field 'seqs': sequence numbers must be >= 0")
    return Ack(_chunk_field(msg, "actor"), _int(msg, "incarnation"), seqs.copy())


# -- sample request / batch / retry -----------------------------------------------------------------------
@dataclass
class SampleRequest:
    batch_size: int
    phase: str


def encode_sample_request(batch_size: int, phase: str) -> bytes:
    return _pack(
        {"v": VERSION, "kind": "sample_request", "batch_size": int(batch_size), "phase": phase}, False
    )


def decode_sample_request(data: bytes) -> SampleRequest:
    msg = _unpack(data, "sample_request")
    size = _int(msg, "batch_size", lo=1)
    if size > MAX_BATCH:
        raise WireError(f"field 'batch_size' = {size} exceeds {MAX_BATCH}")
    phase = _get(msg, "phase", str)
    if phase not in PHASES:
        raise WireError(f"field 'phase': {phase!r} is not one of {', '.join(PHASES)}")
    return SampleRequest(size, phase)


@dataclass
class BatchMessage:
    """A sampled batch: ``ids`` are insert numbers within ``table`` (0 = expert, 1 = self-play)."""

    batch: TransitionBatch
    ids: np.ndarray
    table: np.ndarray
    policy_version: np.ndarray
    phase: str
    meta: dict[str, Any] = field(default_factory=dict)


_BATCH_IMAGES = ("heightmap", "in_hand", "next_heightmap", "next_in_hand")
_BATCH_FLAGS = ("holding", "done", "next_holding", "expert")


def encode_batch(
    batch: TransitionBatch,
    *,
    ids: np.ndarray,
    table: np.ndarray,
    policy_version: np.ndarray,
    phase: str,
    meta: dict[str, Any] | None = None,
    compress: bool = False,
) -> bytes:
    arrays = {name: pack_image(getattr(batch, name)) for name in _BATCH_IMAGES}
    arrays |= {name: pack_array(np.asarray(getattr(batch, name), dtype=bool)) for name in _BATCH_FLAGS}
    arrays |= {
        "action": pack_array(np.asarray(batch.action, dtype=np.int64)),
        "reward": pack_array(np.asarray(batch.reward, dtype=np.float32)),
        "step_left": pack_array(np.asarray(batch.step_left, dtype=np.int64)),
        "ids": pack_array(np.asarray(ids, dtype=np.int64)),
        "table": pack_array(np.asarray(table, dtype=np.uint8)),
        "policy_version": pack_array(np.asarray(policy_version, dtype=np.int64)),
    }
    msg = {
        "v": VERSION,
        "kind": "batch",
        "phase": phase,
        "n": len(batch),
        "arrays": arrays,
        "meta": meta or {},
    }
    return _pack(msg, compress)


def decode_batch(data: bytes, spec: WireSpec) -> BatchMessage:
    return _decode_batch_map(_unpack(data, "batch"), spec)


def _decode_batch_map(msg: dict[str, Any], spec: WireSpec) -> BatchMessage:
    n = _int(msg, "n", lo=1)
    phase = _get(msg, "phase", str)
    if phase not in PHASES:
        raise WireError(f"field 'phase': {phase!r} is not one of {', '.join(PHASES)}")
    arrays = _get(msg, "arrays", dict)
    hm = (n, *spec.heightmap_shape)
    ih = (n, *spec.in_hand_shape)
    batch = TransitionBatch(
        heightmap=_image(arrays.get("heightmap"), "heightmap", hm),
        in_hand=_image(arrays.get("in_hand"), "in_hand", ih),
        holding=unpack_array(arrays.get("holding"), "holding", ("|b1",), (n,)).copy(),
        action=_action(arrays.get("action"), "action", spec.action_sizes, batch=n),
        reward=unpack_array(arrays.get("reward"), "reward", ("<f4",), (n,)).copy(),
        done=unpack_array(arrays.get("done"), "done", ("|b1",), (n,)).copy(),
        next_heightmap=_image(arrays.get("next_heightmap"), "next_heightmap", hm),
        next_in_hand=_image(arrays.get("next_in_hand"), "next_in_hand", ih),
        next_holding=unpack_array(arrays.get("next_holding"), "next_holding", ("|b1",), (n,)).copy(),
        step_left=unpack_array(arrays.get("step_left"), "step_left", ("<i8",), (n,)).copy(),
        expert=unpack_array(arrays.get("expert"), "expert", ("|b1",), (n,)).copy(),
    )
    return BatchMessage(
        batch=batch,
        ids=unpack_array(arrays.get("ids"), "ids", ("<i8",), (n,)).copy(),
        table=unpack_array(arrays.get("table"), "table", ("|u1",), (n,)).copy(),
        policy_version=unpack_array(arrays.get("policy_version"), "policy_version", ("<i8",), (n,)).copy(),
        phase=phase,
        meta=_get(msg, "meta", dict),
    )


@dataclass
class Retry:
    """The replay cannot serve a batch now (``reason``); ask again after ``after`` seconds."""

    reason: str
    after: float


def encode_retry(reason: str, after: float) -> bytes:
    return _pack({"v": VERSION, "kind": "retry", "reason": reason, "after": float(after)}, False)


def decode_retry(data: bytes) -> Retry:
    return _retry_map(_unpack(data, "retry"))


def _retry_map(msg: dict[str, Any]) -> Retry:
    return Retry(_get(msg, "reason", str), max(0.0, _float(msg, "after")))


def decode_sample_reply(data: bytes, spec: WireSpec) -> BatchMessage | Retry:
    """The reply to a sample request: a batch, or a retry-later notice."""
    msg = _unpack(data, ("batch", "retry"))
    return _decode_batch_map(msg, spec) if msg["kind"] == "batch" else _retry_map(msg)


# -- weights ----------------------------------------------------------------------------------------------
@dataclass
class Weights:
    version: int
    step: int
    arch: str
    tensors: dict[str, np.ndarray]
    checksum: int


def _packed_checksum(packed: dict[str, list[Any]]) -> int:
    crc = 0
    for name in sorted(packed):
        crc = zlib.crc32(name.encode(), crc)
        crc = zlib.crc32(packed[name][2], crc)
    return crc


def tensors_checksum(tensors: dict[str, np.ndarray]) -> int:
    """crc32 over the tensor names and raw little-endian bytes, in name order."""
    return _packed_checksum({name: pack_array(t) for name, t in tensors.items()})


def encode_weights(
    version: int, step: int, arch: str, tensors: dict[str, np.ndarray], compress: bool = False
) -> bytes:
    packed = {name: pack_array(t) for name, t in tensors.items()}
    msg = {
        "v": VERSION,
        "kind": "weights",
        "version": int(version),
        "step": int(step),
        "arch": str(arch),
        "tensors": packed,
        "checksum": _packed_checksum(packed),
    }
    return _pack(msg, compress)


def decode_weights(data: bytes) -> Weights:
    msg = _unpack(data, "weights")
    raw = _get(msg, "tensors", dict)
    tensors = {}
    for name, item in raw.items():
        if not isinstance(name, str):
            raise WireError("field 'tensors': tensor names must be strings")
        tensors[name] = unpack_array(item, f"tensors.{name}", _TENSOR_DTYPES)
    checksum = _int(msg, "checksum")
    actual = _packed_checksum(raw)
    if actual != checksum:
        raise WireError(f"field 'checksum': {checksum} does not match the tensors' crc32 {actual}")
    return Weights(_int(msg, "version"), _int(msg, "step"), _get(msg, "arch", str), tensors, checksum)


# -- stats / control --------------------------------------------------------------------------------------
@dataclass
class Stats:
    role: str
    ident: str
    time: float
    data: dict[str, Any]


def encode_stats(role: str, ident: str | int, data: dict[str, Any]) -> bytes:
    msg = {"v": VERSION, "kind": "stats", "role": role, "id": str(ident), "time": time.time(), "data": data}
    return _pack(msg, False)


def decode_stats(data: bytes) -> Stats:
    msg = _unpack(data, "stats")
    return Stats(
        _chunk_field(msg, "role"), _chunk_field(msg, "id"), _float(msg, "time"), _get(msg, "data", dict)
    )


@dataclass
class Control:
    command: str
    target: str


def encode_control(command: str, target: str = "*") -> bytes:
    if command not in CONTROL_COMMANDS:
        raise ValueError(f"control command must be one of {CONTROL_COMMANDS}, got {command!r}")
    return _pack({"v": VERSION, "kind": "control", "command": command, "target": target}, False)


def decode_control(data: bytes) -> Control:
    msg = _unpack(data, "control")
    command = _get(msg, "command", str)
    if command not in CONTROL_COMMANDS:
        raise WireError(f"field 'command': {command!r} is not one of {', '.join(CONTROL_COMMANDS)}")
    return Control(command, _get(msg, "target", str))

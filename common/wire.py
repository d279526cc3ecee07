"""The wire format every role speaks (docs/design.md §4): msgpack maps, arrays as ``[dtype, shape, raw bytes]``.

Every message is a msgpack map (``use_bin_type=True``) with ``v`` (``VERSION``) and ``kind``; optionally the
whole map is zstd level 1 compressed (``compress=True``, ``common.compression``: one frame that declares its
size), which decoders detect by the zstd frame magic. Arrays travel as ``[dtype.str, shape, bytes]``,
C-contiguous little-endian (``pack_array`` / ``unpack_array``, public for other message modules). Heightmaps
and in-hand images follow the one float16 policy (``common.schema.half_if_close``); they decode to float32.

The transition and batch layouts come from the run's ``TransitionSchema`` (``spec.schema``): each field's
wire dtypes, per-row shape and value bounds. Kinds and their encoders / decoders:

- ``transition``: ``encode_transition(tr, actor=, incarnation=, episode=, t=, seq=, policy_version=)`` /
  ``decode_transition(data, spec) -> TransitionMessage``; frame fields inside ``obs`` / ``next_obs``, row
  fields at the top level, scalars as msgpack scalars. The last transition of a self-play episode may
  carry ``outcome`` (``EpisodeOutcome``: success, invalid reason, learner step), from which the replay
  writes the episode's durable record when it first stores that transition. ``boot`` (optional) is a
  random number the sending process drew, so the replay tells a process restarted with the same
  incarnation from a resend.
- ``ack``: ``encode_ack(actor, incarnation, seqs, refused, boot)`` / ``decode_ack(data) -> Ack``; ``boot``
  (optional) names the sender process it is for; with ``refused`` (a reason) it refuses that process
  instead: it must stop (its incarnation is not newer than the last one the replay has seen for its id).
- ``sample_request``: ``encode_sample_request(batch_size, phase)`` / ``decode_sample_request(data)``;
  phase is ``"pretrain"`` (expert table only) or ``"selfplay"`` (mixed by expert_fraction).
- ``batch``: ``encode_batch(batch, ids=, table=, policy_version=, phase=)`` / ``decode_batch(data, spec)``;
  the reply to a sample request; ``table`` holds ``EXPERT_TABLE`` / ``SELFPLAY_TABLE`` per row. ``retry``:
  ``encode_retry(reason, after)`` / ``decode_retry`` is the reply when the replay cannot serve yet;
  ``decode_sample_reply`` returns either.
- ``weights``: ``encode_weights(version, step, arch, tensors, phase=, run=)`` / ``decode_weights(data) -> Weights``
  with a crc32 ``checksum`` over the tensor bytes in name order; ``phase`` is the learner's phase when it
  took the snapshot (``pretrain`` / ``selfplay``): actors play self-play only with ``selfplay`` weights.
  ``bf16=True`` sends float32 tensors as bfloat16 (array dtype tag ``bf16``: half the bytes; decoded to
  float32 exactly), which the learner uses when the chain runs in bf16 autocast.
- ``stats``: ``encode_stats(role, ident, data)`` / ``decode_stats``; ``control``: ``encode_control(command)``
  / ``decode_control`` with command ``stop``, ``pause`` or ``resume``.

Decoding treats every message as hostile and validates everything before anything is allocated or stored:
the raw and inflated size (``MAX_MESSAGE_BYTES``; 1 MiB for the small kinds, ``MAX_BYTES``; a transition's
own bound ``transition_max_bytes(spec)``), the zstd
framing and declared size, kind, version, the exact set of keys (``KEYS``: an unknown field is refused,
never carried along), field types, dtypes, shapes, finite values, the schema's bounds (heights, reward in
{0, 1}, action indices, step budget) and counters within ``[0, MAX_COUNTER]`` (2^53). Any problem raises
``WireError`` whose message names the field; no other exception type escapes a decoder. A new message
field is added to its encoder, its decoder and its entry in ``KEYS``.
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from common import compression
from common.compression import CompressionError, is_compressed
from common.errors import Asrse3Error
from common.keys import check_chunk
from common.schema import (
    FLOAT16_TOLERANCE,
    IN_HAND_SIZE,
    MAX_COUNTER,
    Field,
    TransitionSchema,
    WireSpec,
    default_schema,
)
from common.schema import half_if_close as _half_if_close
from common.schema import value as _value
from common.transition import Observation, Transition, TransitionBatch, observation, transition

__all__ = ["FLOAT16_TOLERANCE", "IN_HAND_SIZE", "WireSpec", "is_compressed"]

VERSION = 1
MAX_MESSAGE_BYTES = 1 << 30  # no message of any kind, compressed or inflated, may be larger
MAX_BATCH = 4096
PHASES = ("pretrain", "selfplay")
CONTROL_COMMANDS = ("stop", "pause", "resume")
EXPERT_TABLE, SELFPLAY_TABLE = 0, 1  # BatchMessage.table codes (the replay's two tables)
TABLE_NAMES = ("expert", "selfplay")  # by table code
_ENVELOPE = ("v", "kind")
_TRANSITION_IDS = ("actor", "incarnation", "episode", "t", "seq", "policy_version")
_OUTCOME_KEYS = ("success", "invalid_reason", "learner_step")
MAX_REASON_CHARS = 200
_BATCH_EXTRA = ("ids", "table", "policy_version")
KEYS: dict[str, tuple[str, ...]] = {  # the top-level keys of each kind (transition: see _transition_keys)
    "ack": ("actor", "incarnation", "seqs", "refused", "boot"),
    "sample_request": ("batch_size", "phase"),
    "batch": ("phase", "n", "arrays", "meta"),
    "retry": ("reason", "after"),
    "weights": ("version", "step", "arch", "phase", "run", "tensors", "checksum"),
    "stats": ("role", "id", "time", "data"),
    "control": ("command", "target"),
}
_TENSOR_DTYPES = ("<f4", "<f2", "<f8", "<i8", "<i4", "|b1", "|u1")
_SMALL = 1 << 20  # acks, requests, retries, stats and control messages are a few KB
MAX_BYTES = {"ack": _SMALL, "sample_request": _SMALL, "retry": _SMALL, "stats": _SMALL, "control": _SMALL}


class WireError(Asrse3Error, ValueError):
    """A message that does not decode or does not match the run's spec; the message says why."""


def transition_max_bytes(spec: WireSpec) -> int:
    """The largest a valid transition message of ``spec`` can be (full-width arrays plus envelope slack)."""
    return spec.schema.row_bytes + 64 * 1024


# -- framing ----------------------------------------------------------------------------------------------
def _pack(msg: dict[str, Any], compressed: bool) -> bytes:
    data = msgpack.packb(msg, use_bin_type=True)
    return compression.compress(data, level=1) if compressed else data


def unpack_message(
    data: bytes | bytearray | memoryview, kind: str | tuple[str, ...], max_bytes: int = MAX_MESSAGE_BYTES
) -> dict[str, Any]:
    """The msgpack map of a message of ``kind`` (one kind or several) and schema ``VERSION``, at most
    ``max_bytes`` (before and after decompression, zstd framing as ``common.compression`` writes it);
    ``WireError`` says what is wrong. Public for every message module (``common.flow``, ``common.act_wire``),
    which then check their own bodies."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"a message must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise WireError(f"message of {len(data)} bytes exceeds the {max_bytes}-byte limit")
    if is_compressed(data):
        try:
            data = compression.decompress(data, max_bytes)
        except CompressionError as exc:
            raise WireError(f"compressed message refused: {exc}") from exc
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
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


def _only(msg: dict[str, Any], allowed: tuple[str, ...], where: str = "") -> None:
    """Refuse keys the format does not define (a hostile sender could otherwise smuggle data into storage)."""
    unknown = [k for k in msg if k not in allowed]
    if unknown:
        names = ", ".join(repr(f"{where}{k}") for k in unknown[:5])
        raise WireError(f"unknown field(s) {names}: this build defines only {', '.join(allowed)}")


def _unpack_kind(data: bytes, kind: str) -> dict[str, Any]:
    msg = unpack_message(data, kind, MAX_BYTES.get(kind, MAX_MESSAGE_BYTES))
    _only(msg, _ENVELOPE + KEYS[kind])
    return msg


def peek_kind(data: bytes) -> str:
    """The ``kind`` of a message without validating its body (for routing by kind)."""
    return unpack_message(data, ("transition", *KEYS))["kind"]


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


def _int(msg: dict[str, Any], name: str, lo: int = 0, where: str = "", hi: int = MAX_COUNTER) -> int:
    value = _get(msg, name, int, where)
    if value < lo:
        raise WireError(f"field '{where}{name}' = {value} must be >= {lo}")
    if value > hi:
        raise WireError(f"field '{where}{name}' = {value} exceeds {hi}")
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
    """``[dtype, shape, raw bytes]`` of ``arr`` as C-contiguous little-endian (any message's array field)."""
    arr = np.asarray(arr)
    if arr.dtype.byteorder == ">" or (arr.dtype.byteorder == "=" and not np.little_endian):
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    arr = np.ascontiguousarray(arr)
    return [arr.dtype.str, list(arr.shape), arr.tobytes()]


def pack_image(arr: np.ndarray, half: bool = True) -> list[Any]:
    """Pack an image under the float16 policy (``common.schema.half_if_close``); ``half=False`` keeps f32."""
    arr = np.asarray(arr)
    if arr.dtype == np.float16:
        return pack_array(arr)
    return pack_array(_half_if_close(arr) if half else arr.astype(np.float32, copy=False))


def unpack_array(
    item: Any,
    name: str,
    dtypes: tuple[str, ...],
    shape: tuple[int | None, ...] | None = None,
    finite: bool = True,
) -> np.ndarray:
    """Decode ``[dtype, shape, bytes]`` (read-only, no copy) or raise ``WireError`` naming ``name``;
    ``shape`` entries of None match any length; ``finite`` refuses NaN and infinities in float arrays."""
    if not isinstance(item, (list, tuple)) or len(item) != 3:
        raise WireError(f"field '{name}': an array must be [dtype, shape, bytes]")
    dtype, dims, raw = item
    if not isinstance(dtype, str) or dtype not in dtypes:
        raise WireError(f"field '{name}': dtype {dtype!r} is not one of {', '.join(dtypes)}")
    if (
        not isinstance(dims, (list, tuple))
        or len(dims) > 8
        or not all(isinstance(d, int) and not isinstance(d, bool) for d in dims)
    ):
        raise WireError(f"field '{name}': shape must be a list of at most 8 integers, got {dims!r}")
    if any(d < 0 or d > MAX_MESSAGE_BYTES for d in dims):
        raise WireError(f"field '{name}': dimension out of range in shape {list(dims)}")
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
    try:
        arr = np.frombuffer(raw, dtype=dt).reshape(dims)
    except ValueError as exc:
        raise WireError(f"field '{name}': shape {list(dims)} does not fit its data ({exc})") from exc
    if finite and dt.kind == "f" and not np.isfinite(arr).all():
        raise WireError(f"field '{name}': holds NaN or infinite values")
    return arr


def _checked(f: Field, arr: np.ndarray, label: str) -> np.ndarray:
    problem = f.problem(arr, label)
    if problem:
        raise WireError(problem)
    return arr


def _field_array(f: Field, item: Any, label: str, rows: int | None, keep_half: bool = False) -> np.ndarray:
    """A validated array field (``rows`` leading rows, or one row when None) in the schema's dtype."""
    shape = f.shape if rows is None else (rows, *f.shape)
    arr = _checked(f, unpack_array(item, label, f.wire_dtypes, shape, finite=False), label)  # f checks finite
    if f.image and keep_half and arr.dtype == np.float16:
        return arr
    return np.array(arr, dtype=f.dtype)


def _encode_value(f: Field, v: Any, half: bool) -> Any:
    """One row's field as it travels: a msgpack scalar for scalar fields, else an array."""
    if not f.shape:
        kind = np.dtype(f.dtype).kind
        return bool(v) if kind == "b" else int(v) if kind in "iu" else float(v)
    return pack_image(v, half) if f.image else pack_array(np.asarray(v, dtype=f.dtype))


def _encode_rows(f: Field, arr: np.ndarray) -> list[Any]:
    return pack_image(arr) if f.image else pack_array(np.asarray(arr, dtype=f.dtype))


def _decode_value(f: Field, msg: dict[str, Any], where: str, keep_half: bool) -> Any:
    if f.shape:
        return _field_array(f, msg.get(f.name), f"{where}{f.name}", None, keep_half)
    kind = np.dtype(f.dtype).kind
    if kind == "b":
        return _get(msg, f.name, bool, where)
    v = _get(msg, f.name, int, where) if kind in "iu" else _float(msg, f.name, where)
    if kind in "iu" and not -MAX_COUNTER <= v <= MAX_COUNTER:
        raise WireError(f"field '{where}{f.name}' = {v} exceeds {MAX_COUNTER} in magnitude")
    if f.low is not None and not (f.low <= v <= f.high and (not f.integral or v == round(v))):
        _checked(f, np.asarray(v), f"{where}{f.name}")  # raises, naming the bound
    return v


# -- transition -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeOutcome:
    """How a self-play episode ended, carried by its last transition: ``invalid_reason`` is "" on success,
    else a short printable line (at most ``MAX_REASON_CHARS``); ``learner_step`` is the step of the weights
    that played it."""

    success: bool
    invalid_reason: str
    learner_step: int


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
    outcome: EpisodeOutcome | None = None
    boot: int | None = None


def _pack_obs(obs: Observation, schema: TransitionSchema, half: bool) -> dict[str, Any]:
    return {f.name: _encode_value(f, _value(obs, f.name), half) for f in schema.frame_fields}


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
    schema: TransitionSchema | None = None,
    outcome: EpisodeOutcome | None = None,
    boot: int | None = None,
) -> bytes:
    """The ``transition`` message of ``tr`` (fields of ``schema``, default the built-in ones); ``outcome``
    only on the last transition of an episode; ``boot`` identifies the sending process."""
    schema = schema or default_schema()
    msg: dict[str, Any] = {
        "v": VERSION,
        "kind": "transition",
        "actor": check_chunk(actor, "actor id"),
        "incarnation": int(incarnation),
        "episode": int(episode),
        "t": int(t),
        "seq": int(seq),
        "policy_version": int(policy_version),
        "obs": _pack_obs(tr.obs, schema, half),
        "next_obs": _pack_obs(tr.next_obs, schema, half),
    }
    msg |= {f.name: _encode_value(f, _value(tr, f.name), half) for f in schema.row_fields}
    if boot is not None:
        msg["boot"] = int(boot)
    if outcome is not None:
        if not tr.done:
            raise ValueError("an episode outcome belongs on the episode's last transition (done = True)")
        msg["outcome"] = {
            "success": bool(outcome.success),
            "invalid_reason": str(outcome.invalid_reason),
            "learner_step": int(outcome.learner_step),
        }
    return _pack(msg, compress)


def _transition_keys(schema: TransitionSchema) -> tuple[str, ...]:
    rows = tuple(f.name for f in schema.row_fields)
    return _ENVELOPE + _TRANSITION_IDS + ("obs", "next_obs", "outcome", "boot") + rows


def _outcome(msg: dict[str, Any], done: bool) -> EpisodeOutcome | None:
    if "outcome" not in msg:
        return None
    if not done:
        raise WireError("field 'outcome': only the last transition of an episode (done) carries one")
    out = _get(msg, "outcome", dict)
    _only(out, _OUTCOME_KEYS, "outcome.")
    reason = _get(out, "invalid_reason", str, "outcome.")
    if len(reason) > MAX_REASON_CHARS or not reason.isprintable():
        raise WireError(
            f"field 'outcome.invalid_reason': not a printable line of <= {MAX_REASON_CHARS} chars"
        )
    return EpisodeOutcome(
        _get(out, "success", bool, "outcome."), reason, _int(out, "learner_step", where="outcome.")
    )


def _unpack_obs(msg: dict[str, Any], name: str, schema: TransitionSchema, keep_half: bool) -> Observation:
    obs = _get(msg, name, dict)
    _only(obs, tuple(f.name for f in schema.frame_fields), f"{name}.")
    return observation({f.name: _decode_value(f, obs, f"{name}.", keep_half) for f in schema.frame_fields})


def decode_transition(data: bytes, spec: WireSpec, keep_half: bool = False) -> TransitionMessage:
    """Decode and validate; images are float32 unless ``keep_half`` leaves float16 ones as read-only float16
    (the replay stores float16 anyway and skips two conversions per image)."""
    schema = spec.schema
    msg = unpack_message(data, "transition", transition_max_bytes(spec))
    _only(msg, _transition_keys(schema))
    obs = _unpack_obs(msg, "obs", schema, keep_half)
    next_obs = _unpack_obs(msg, "next_obs", schema, keep_half)
    rows = {f.name: _decode_value(f, msg, "", keep_half) for f in schema.row_fields}
    return TransitionMessage(
        transition=transition(obs, next_obs, rows),
        actor=_chunk_field(msg, "actor"),
        incarnation=_int(msg, "incarnation"),
        episode=_int(msg, "episode"),
        t=_int(msg, "t"),
        seq=_int(msg, "seq"),
        policy_version=_int(msg, "policy_version"),
        outcome=_outcome(msg, bool(rows["done"])),
        boot=_int(msg, "boot") if "boot" in msg else None,
    )


# -- ack --------------------------------------------------------------------------------------------------
@dataclass
class Ack:
    actor: str
    incarnation: int
    seqs: np.ndarray  # int64
    refused: str = ""  # non-empty: the sender process ``boot`` is refused, for this reason
    boot: int | None = None


def encode_ack(
    actor: str, incarnation: int, seqs: np.ndarray | list[int], refused: str = "", boot: int | None = None
) -> bytes:
    """An ack of ``seqs``, or (``refused`` non-empty) the refusal of the sender process ``boot``."""
    msg: dict[str, Any] = {
        "v": VERSION,
        "kind": "ack",
        "actor": check_chunk(actor, "actor id"),
        "incarnation": int(incarnation),
        "seqs": pack_array(np.asarray(seqs, dtype=np.int64).reshape(-1)),
    }
    if refused:
        msg["refused"] = refused[:MAX_REASON_CHARS]
    if boot is not None:
        msg["boot"] = int(boot)
    return _pack(msg, False)


def decode_ack(data: bytes) -> Ack:
    msg = _unpack_kind(data, "ack")
    seqs = unpack_array(msg.get("seqs"), "seqs", ("<i8",), (None,))
    if ((seqs < 0) | (seqs > MAX_COUNTER)).any():
        raise WireError(f"field 'seqs': sequence numbers must lie in [0, {MAX_COUNTER}]")
    refused = _get(msg, "refused", str) if "refused" in msg else ""
    if len(refused) > MAX_REASON_CHARS or not refused.isprintable():
        raise WireError(f"field 'refused': not a printable line of <= {MAX_REASON_CHARS} chars")
    boot = _int(msg, "boot") if "boot" in msg else None
    return Ack(_chunk_field(msg, "actor"), _int(msg, "incarnation"), seqs.copy(), refused, boot)


# -- sample request / batch / retry -----------------------------------------------------------------------
@dataclass
class SampleRequest:
    batch_size: int
    phase: str


def encode_sample_request(batch_size: int, phase: str) -> bytes:
    return _pack(
        {"v": VERSION, "kind": "sample_request", "batch_size": int(batch_size), "phase": phase}, False
    )


def _phase(msg: dict[str, Any]) -> str:
    phase = _get(msg, "phase", str)
    if phase not in PHASES:
        raise WireError(f"field 'phase': {phase!r} is not one of {', '.join(PHASES)}")
    return phase


def decode_sample_request(data: bytes) -> SampleRequest:
    msg = _unpack_kind(data, "sample_request")
    size = _int(msg, "batch_size", lo=1)
    if size > MAX_BATCH:
        raise WireError(f"field 'batch_size' = {size} exceeds {MAX_BATCH}")
    return SampleRequest(size, _phase(msg))


@dataclass
class BatchMessage:
    """A sampled batch: ``ids`` are insert numbers within ``table`` (``EXPERT_TABLE`` or ``SELFPLAY_TABLE``)."""

    batch: TransitionBatch
    ids: np.ndarray
    table: np.ndarray
    policy_version: np.ndarray
    phase: str
    meta: dict[str, Any] = field(default_factory=dict)


def encode_batch(
    batch: TransitionBatch,
    *,
    ids: np.ndarray,
    table: np.ndarray,
    policy_version: np.ndarray,
    phase: str,
    meta: dict[str, Any] | None = None,
    compress: bool = False,
    schema: TransitionSchema | None = None,
) -> bytes:
    """The ``batch`` message of the ``schema``'s arrays of ``batch`` (images under the float16 policy)."""
    schema = schema or default_schema()
    unknown = sorted(set(batch.names) - set(schema.batch_names))
    if unknown:
        raise ValueError(f"encode_batch: arrays {unknown} are not in the schema (pass the run's spec.schema)")
    arrays = {name: _encode_rows(schema.field(name), batch.arrays[name]) for name in schema.batch_names}
    arrays |= {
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
    return _decode_batch_map(_unpack_kind(data, "batch"), spec)


def _counter_array(arrays: dict[str, Any], name: str, n: int) -> np.ndarray:
    arr = unpack_array(arrays.get(name), name, ("<i8",), (n,))
    if ((arr < 0) | (arr > MAX_COUNTER)).any():
        raise WireError(f"field '{name}': values must lie in [0, {MAX_COUNTER}]")
    return arr.copy()


def _decode_batch_map(msg: dict[str, Any], spec: WireSpec) -> BatchMessage:
    schema = spec.schema
    n = _int(msg, "n", lo=1, hi=MAX_BATCH)
    phase = _phase(msg)
    arrays = _get(msg, "arrays", dict)
    _only(arrays, schema.batch_names + _BATCH_EXTRA, "arrays.")
    batch = TransitionBatch(
        **{name: _field_array(schema.field(name), arrays.get(name), name, n) for name in schema.batch_names}
    )
    table = unpack_array(arrays.get("table"), "table", ("|u1",), (n,)).copy()
    if (table > SELFPLAY_TABLE).any():
        raise WireError(
            f"field 'table': codes must be {EXPERT_TABLE} (expert) or {SELFPLAY_TABLE} (self-play)"
        )
    return BatchMessage(
        batch=batch,
        ids=_counter_array(arrays, "ids", n),
        table=table,
        policy_version=_counter_array(arrays, "policy_version", n),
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
    return _retry_map(_unpack_kind(data, "retry"))


def _retry_map(msg: dict[str, Any]) -> Retry:
    return Retry(_get(msg, "reason", str), max(0.0, _float(msg, "after")))


def decode_sample_reply(data: bytes, spec: WireSpec) -> BatchMessage | Retry:
    """The reply to a sample request: a batch, or a retry-later notice."""
    msg = unpack_message(data, ("batch", "retry"))
    _only(msg, _ENVELOPE + KEYS[msg["kind"]])
    return _decode_batch_map(msg, spec) if msg["kind"] == "batch" else _retry_map(msg)


# -- weights ----------------------------------------------------------------------------------------------
@dataclass
class Weights:
    version: int
    step: int
    arch: str
    tensors: dict[str, np.ndarray]
    checksum: int
    phase: str = "selfplay"  # the learner's phase at the snapshot (one of PHASES)
    run: str = ""  # the learner's run identity "<run name>:<id>" (learner.versions); actors check it


MAX_RUN_IDENTITY = 256


def _packed_checksum(packed: dict[str, list[Any]]) -> int:
    crc = 0
    for name in sorted(packed):
        crc = zlib.crc32(name.encode(), crc)
        crc = zlib.crc32(packed[name][2], crc)
    return crc


def tensors_checksum(tensors: dict[str, np.ndarray]) -> int:
    """crc32 over the tensor names and raw little-endian bytes, in name order."""
    return _packed_checksum({name: pack_array(t) for name, t in tensors.items()})


BF16 = "bf16"  # dtype tag of bfloat16 tensors: the upper 16 bits of float32, little-endian (numpy has none)


def pack_bf16(arr: np.ndarray) -> list[Any]:
    """``[BF16, shape, bytes]`` of a float32 array rounded to bfloat16, to nearest even as torch converts."""
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    bits = arr.view(np.uint32)
    rounded = (bits >> 16) & 1
    rounded += 0x7FFF
    rounded += bits  # finite values cannot overflow; NaN and inf are truncated below (decoders refuse them)
    rounded >>= 16
    if not np.isfinite(arr).all():
        rounded = np.where(np.isfinite(arr), rounded, bits >> 16)
    return [BF16, list(arr.shape), rounded.astype("<u2").tobytes()]


def _unpack_tensor(item: Any, name: str) -> np.ndarray:
    """A weights tensor: any of ``_TENSOR_DTYPES``, or a ``BF16`` one widened to float32 (exactly)."""
    if isinstance(item, (list, tuple)) and len(item) == 3 and item[0] == BF16:
        upper = unpack_array(["<u2", item[1], item[2]], name, ("<u2",))
        arr = (upper.astype(np.uint32) << 16).view(np.float32)
        if not np.isfinite(arr).all():
            raise WireError(f"field '{name}': holds NaN or infinite values")
        return arr
    return unpack_array(item, name, _TENSOR_DTYPES)


def encode_weights(
    version: int,
    step: int,
    arch: str,
    tensors: dict[str, np.ndarray],
    compress: bool = False,
    phase: str = "selfplay",
    bf16: bool = False,
    run: str = "",
) -> bytes:
    """The weights message; ``bf16`` sends float32 tensors as bfloat16 (half the bytes), for actors whose
    chain runs in bf16 autocast anyway."""
    if phase not in PHASES:
        raise ValueError(f"weights phase must be one of {PHASES}, got {phase!r}")
    packed = {
        name: pack_bf16(t) if bf16 and np.asarray(t).dtype == np.float32 else pack_array(t)
        for name, t in tensors.items()
    }
    msg = {
        "v": VERSION,
        "kind": "weights",
        "version": int(version),
        "step": int(step),
        "arch": str(arch),
        "phase": phase,
        "run": str(run),
        "tensors": packed,
        "checksum": _packed_checksum(packed),
    }
    return _pack(msg, compress)


def decode_weights(data: bytes) -> Weights:
    msg = _unpack_kind(data, "weights")
    raw = _get(msg, "tensors", dict)
    tensors = {}
    for name, item in raw.items():
        if not isinstance(name, str):
            raise WireError("field 'tensors': tensor names must be strings")
        tensors[name] = _unpack_tensor(item, f"tensors.{name}")
    checksum = _int(msg, "checksum", hi=0xFFFFFFFF)
    actual = _packed_checksum(raw)
    if actual != checksum:
        raise WireError(f"field 'checksum': {checksum} does not match the tensors' crc32 {actual}")
    phase = _get(msg, "phase", str)
    if phase not in PHASES:
        raise WireError(f"field 'phase': {phase!r} is not one of {', '.join(PHASES)}")
    run = _get(msg, "run", str)
    if len(run) > MAX_RUN_IDENTITY:
        raise WireError(f"field 'run': {len(run)} characters, at most {MAX_RUN_IDENTITY}")
    version, step, arch = _int(msg, "version"), _int(msg, "step"), _get(msg, "arch", str)
    return Weights(version, step, arch, tensors, checksum, phase, run)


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
    msg = _unpack_kind(data, "stats")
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
    msg = _unpack_kind(data, "control")
    command = _get(msg, "command", str)
    if command not in CONTROL_COMMANDS:
        raise WireError(f"field 'command': {command!r} is not one of {', '.join(CONTROL_COMMANDS)}")
    return Control(command, _get(msg, "target", str))

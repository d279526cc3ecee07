"""Wire messages of central inference and of the policy server (docs/inference.md), built on ``common.wire``.

Same framing as every message (msgpack map with ``v`` and ``kind``, arrays as ``[dtype, shape, bytes]``), four
kinds:

- ``act_request`` (remote actor → ``act/<server>``): ``actor``, ``request`` (the asker's counter, echoed),
  ``obs`` {heightmap, in_hand, holding} as in a transition but always float32 (the server acts on exactly
  the actor's observation), ``q_values`` (bool: send the Q-maps back).
- ``act_reply``: ``request``, ``server``, ``action`` (n,) int64 grid indices, ``policy_version``, ``batch``
  (how many requests shared the forward pass) and, when asked, ``q_values`` (q1 (S, S), q2.. (N_l,)) float32,
  −inf on the pixels ``agent.action_mask`` rules out.
- ``serve_request`` (robot → ``serve/<name>/act``): ``request``, ``heightmap`` (S, S) metres above the
  workspace floor, rows = x, columns = y; ``holding`` (bool); ``in_hand`` (C, 24, 24), required while holding
  (zeros are used when the hand is empty and it is left out).
- ``serve_reply``: ``request``, ``action`` (n,) grid indices, ``fields`` (their names), ``pose`` {x, y, z,
  theta, phi, psi} in metres / radians in the workspace frame, ``primitive`` ("pick" or "place"),
  ``q_value`` (the chosen action's Q at the last level), ``q_levels`` (the chosen Q of every level) and
  ``checkpoint`` (its identity: file name, arch, step, version, crc32 of the file, task, action space) and ``workspace`` (the x, y, z
  bounds in metres, heightmap size and resolution the policy was trained for).
- ``error`` (either server's answer to a request it cannot serve): ``request`` (−1 when the request did not
  decode far enough), ``code`` (``bad_request``, ``no_weights``, ``busy``) and ``reason``, one readable line.

Every decoder validates kinds, types, shapes against the run's ``WireSpec``, finiteness and value ranges and
raises ``WireError`` naming the field; a request larger than ``MAX_REQUEST_BYTES`` is refused unread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from common.keys import check_chunk
from common.transition import Observation
from common.wire import VERSION, WireError, WireSpec, pack_array, unpack_array, unpack_message

MAX_REQUEST_BYTES = 1 << 22  # 4 MiB: a 90×90 heightmap and a 3×24×24 image in float32 are ~40 KB
MAX_HEIGHT = 1.0  # metres; larger heights are a unit error (millimetres?) or a broken depth image
MAX_VOXEL_COUNT = 24.0  # 6-DOF in-hand images count voxels along a 24-voxel axis
ERROR_CODES = ("bad_request", "no_weights", "busy")
POSE_FIELDS = ("x", "y", "z", "theta", "phi", "psi")
PRIMITIVES = ("pick", "place")
_IMAGE_DTYPES = ("<f4", "<f2")
_ACTION_DTYPES = ("<i8", "<i4")


# -- framing ----------------------------------------------------------------------------------------------
def _pack(kind: str, body: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": VERSION, "kind": kind, **body}, use_bin_type=True)


def _unpack(data: bytes | bytearray | memoryview, kinds: tuple[str, ...]) -> dict[str, Any]:
    return unpack_message(data, kinds, MAX_REQUEST_BYTES)


def _field(msg: dict[str, Any], name: str, types: type | tuple[type, ...]) -> Any:
    if name not in msg:
        raise WireError(f"field '{name}' is missing")
    value = msg[name]
    ok = types if isinstance(types, tuple) else (types,)
    if not isinstance(value, ok) or (isinstance(value, bool) and bool not in ok):
        raise WireError(f"field '{name}': expected {ok[0].__name__}, got {type(value).__name__}")
    return value


def _request_id(msg: dict[str, Any]) -> int:
    value = _field(msg, "request", int)
    if not 0 <= value < 1 << 63:
        raise WireError(f"field 'request' = {value} must lie in [0, 2**63)")
    return value


def request_id_of(data: bytes) -> int:
    """The ``request`` number of a (possibly malformed) request, −1 when it cannot be read: the error reply
    echoes it so the asker can match the refusal to its question."""
    try:
        msg = msgpack.unpackb(bytes(data[:MAX_REQUEST_BYTES]), raw=False, strict_map_key=True)
        value = msg.get("request") if isinstance(msg, dict) else None
    except Exception:  # garbage: no id to echo
        return -1
    return value if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 1 << 63 else -1


# -- images -----------------------------------------------------------------------------------------------
def _bounded(arr: np.ndarray, name: str, lo: float, hi: float, unit: str) -> np.ndarray:
    if arr.size and (float(arr.min()) < lo or float(arr.max()) > hi):
        raise WireError(
            f"field '{name}': values must lie in [{lo:g}, {hi:g}] {unit}, got [{float(arr.min()):g}, "
            f"{float(arr.max()):g}]" + (" (millimetres instead of metres?)" if float(arr.max()) > 10 else "")
        )
    return arr


def _heightmap(item: Any, name: str, spec: WireSpec) -> np.ndarray:
    arr = unpack_array(item, name, _IMAGE_DTYPES, spec.heightmap_shape).astype(np.float32)
    return _bounded(arr, name, -MAX_HEIGHT, MAX_HEIGHT, "metres")


def _in_hand(item: Any, name: str, spec: WireSpec) -> np.ndarray:
    arr = unpack_array(item, name, _IMAGE_DTYPES, spec.in_hand_shape).astype(np.float32)
    if spec.action_space == "xyt":
        return _bounded(arr, name, -MAX_HEIGHT, MAX_HEIGHT, "metres")
    return _bounded(arr, name, 0.0, MAX_VOXEL_COUNT, "voxels")


def _actions(item: Any, name: str, spec: WireSpec) -> np.ndarray:
    arr = unpack_array(item, name, _ACTION_DTYPES, (len(spec.action_sizes),)).astype(np.int64)
    bad = (arr < 0) | (arr >= np.asarray(spec.action_sizes))
    if bad.any():
        i = int(np.argmax(bad))
        raise WireError(f"field '{name}[{i}]' = {int(arr[i])} is out of range [0, {spec.action_sizes[i]})")
    return arr


def _q_values(item: Any, name: str) -> np.ndarray:
    """A Q-map or Q-vector: finite, or −inf where ``agent.action_mask`` rules the action out (common.masks)."""
    arr = unpack_array(item, name, ("<f4",), finite=False)
    if np.isnan(arr).any() or np.isposinf(arr).any():
        raise WireError(f"field '{name}': holds NaN or +inf values (only masked actions may be -inf)")
    return arr


# -- act request / reply (remote actors ↔ inference server) -----------------------------------------------
@dataclass
class ActRequest:
    actor: str
    request: int
    obs: Observation
    q_values: bool = False


def encode_act_request(actor: str, request: int, obs: Observation, q_values: bool = False) -> bytes:
    body = {
        "actor": check_chunk(actor, "actor id"),
        "request": int(request),
        "obs": {
            # float32, not the transitions' float16: the server must act on the very observation the actor has
            "heightmap": pack_array(np.asarray(obs.heightmap, dtype=np.float32)),
            "in_hand": pack_array(np.asarray(obs.in_hand, dtype=np.float32)),
            "holding": bool(obs.holding),
        },
        "q_values": bool(q_values),
    }
    return _pack("act_request", body)


def decode_act_request(data: bytes, spec: WireSpec) -> ActRequest:
    msg = _unpack(data, ("act_request",))
    obs = _field(msg, "obs", dict)
    actor = _field(msg, "actor", str)
    try:
        check_chunk(actor, "field 'actor'")
    except ValueError as exc:
        raise WireError(str(exc)) from exc
    holding = obs.get("holding")
    if not isinstance(holding, bool):
        raise WireError(f"field 'obs.holding': expected bool, got {type(holding).__name__}")
    return ActRequest(
        actor=actor,
        request=_request_id(msg),
        obs=Observation(
            _heightmap(obs.get("heightmap"), "obs.heightmap", spec),
            _in_hand(obs.get("in_hand"), "obs.in_hand", spec),
            holding,
        ),
        q_values=bool(msg.get("q_values", False)),
    )


@dataclass
class ActReply:
    request: int
    server: str
    action: np.ndarray  # (n,) int64
    policy_version: int
    batch: int
    q_values: list[np.ndarray] | None = None


def encode_act_reply(
    request: int,
    server: str,
    action: np.ndarray,
    policy_version: int,
    batch: int,
    q_values: list[np.ndarray] | None = None,
) -> bytes:
    body: dict[str, Any] = {
        "request": int(request),
        "server": server,
        "action": pack_array(np.asarray(action, dtype=np.int64)),
        "policy_version": int(policy_version),
        "batch": int(batch),
    }
    if q_values is not None:
        body["q_values"] = [pack_array(np.asarray(q, dtype=np.float32)) for q in q_values]
    return _pack("act_reply", body)


def decode_act_reply(data: bytes, spec: WireSpec) -> ActReply | ErrorReply:
    """An act reply, or the server's ``ErrorReply``."""
    msg = _unpack(data, ("act_reply", "error"))
    if msg["kind"] == "error":
        return _error(msg)
    qs = msg.get("q_values")
    if qs is not None:
        if not isinstance(qs, list):
            raise WireError("field 'q_values' must be a list of arrays")
        qs = [_q_values(q, f"q_values[{i}]") for i, q in enumerate(qs)]
    version, batch = _field(msg, "policy_version", int), _field(msg, "batch", int)
    if version < 0 or batch < 1:
        raise WireError(f"fields 'policy_version' ({version}) and 'batch' ({batch}) must be >= 0 and >= 1")
    return ActReply(
        request=_request_id(msg),
        server=_field(msg, "server", str),
        action=_actions(msg.get("action"), "action", spec),
        policy_version=version,
        batch=batch,
        q_values=qs,
    )


# -- serve request / reply (robot ↔ policy server) --------------------------------------------------------
@dataclass
class ServeRequest:
    request: int
    obs: Observation


def encode_serve_request(
    request: int, heightmap: np.ndarray, holding: bool = False, in_hand: np.ndarray | None = None
) -> bytes:
    body: dict[str, Any] = {
        "request": int(request),
        "heightmap": pack_array(np.asarray(heightmap, dtype=np.float32)),
        "holding": bool(holding),
    }
    if in_hand is not None:
        body["in_hand"] = pack_array(np.asarray(in_hand, dtype=np.float32))
    return _pack("serve_request", body)


def decode_serve_request(data: bytes, spec: WireSpec) -> ServeRequest:
    msg = _unpack(data, ("serve_request",))
    holding = _field(msg, "holding", bool)
    heightmap = _heightmap(msg.get("heightmap"), "heightmap", spec)
    if "in_hand" in msg:
        in_hand = _in_hand(msg["in_hand"], "in_hand", spec)
    elif holding:
        raise WireError(
            "field 'in_hand' is missing: while holding, send the in-hand image of the pick "
            "(common.client.in_hand_image of the heightmap and action of that pick)"
        )
    else:
        in_hand = np.zeros(spec.in_hand_shape, dtype=np.float32)
    return ServeRequest(_request_id(msg), Observation(heightmap, in_hand, holding))


@dataclass
class ServeReply:
    """The policy server's answer: the action as grid indices and as a workspace-frame pose."""

    request: int
    action: np.ndarray  # (n,) int64 grid indices, ordered as ``fields``
    fields: tuple[str, ...]
    pose: dict[str, float]  # x, y, z (m), theta, phi, psi (rad), workspace frame
    primitive: str  # "pick" or "place"
    q_value: float
    q_levels: list[float]
    checkpoint: dict[str, Any] = field(default_factory=dict)
    workspace: dict[str, Any] = field(default_factory=dict)  # x, y, z bounds (m), heightmap_size, resolution


def encode_serve_reply(reply: ServeReply) -> bytes:
    body = {
        "request": int(reply.request),
        "action": pack_array(np.asarray(reply.action, dtype=np.int64)),
        "fields": list(reply.fields),
        "pose": {k: float(reply.pose[k]) for k in POSE_FIELDS},
        "primitive": reply.primitive,
        "q_value": float(reply.q_value),
        "q_levels": [float(q) for q in reply.q_levels],
        "checkpoint": dict(reply.checkpoint),
        "workspace": dict(reply.workspace),
    }
    return _pack("serve_reply", body)


def decode_serve_reply(data: bytes, spec: WireSpec | None = None) -> ServeReply | ErrorReply:
    """A serve reply, or the server's ``ErrorReply``; without ``spec`` (a robot client that does not know the
    run's config) the action is checked against its own ``fields`` only."""
    msg = _unpack(data, ("serve_reply", "error"))
    if msg["kind"] == "error":
        return _error(msg)
    pose = _field(msg, "pose", dict)
    values = {}
    for k in POSE_FIELDS:
        v = pose.get(k)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise WireError(f"field 'pose.{k}' must be a finite number, got {v!r}")
        values[k] = float(v)
    primitive = _field(msg, "primitive", str)
    if primitive not in PRIMITIVES:
        raise WireError(f"field 'primitive': {primitive!r} is not pick or place")
    fields_ = tuple(_field(msg, "fields", list))
    if spec is None:
        action = unpack_array(msg.get("action"), "action", _ACTION_DTYPES, (len(fields_),)).astype(np.int64)
        if len(fields_) not in (3, 6) or (action < 0).any():
            raise WireError(f"field 'action': {action.tolist()} is not a grid action of fields {fields_}")
    else:
        action = _actions(msg.get("action"), "action", spec)
    return ServeReply(
        request=_request_id(msg),
        action=action,
        fields=fields_,
        pose=values,
        primitive=primitive,
        q_value=float(_field(msg, "q_value", (float, int))),
        q_levels=[float(q) for q in _field(msg, "q_levels", list)],
        checkpoint=_field(msg, "checkpoint", dict),
        workspace=_field(msg, "workspace", dict),
    )


# -- errors -----------------------------------------------------------------------------------------------
@dataclass
class ErrorReply:
    """A server's refusal: ``code`` says what to do (fix the request, wait for weights, ask elsewhere)."""

    request: int
    code: str
    reason: str


def encode_error(request: int, code: str, reason: str) -> bytes:
    if code not in ERROR_CODES:
        raise ValueError(f"error code must be one of {ERROR_CODES}, got {code!r}")
    return _pack("error", {"request": int(request), "code": code, "reason": str(reason)[:2000]})


def _error(msg: dict[str, Any]) -> ErrorReply:
    code = _field(msg, "code", str)
    if code not in ERROR_CODES:
        raise WireError(f"field 'code': {code!r} is not one of {', '.join(ERROR_CODES)}")
    request = _field(msg, "request", int)
    return ErrorReply(request if request >= 0 else -1, code, _field(msg, "reason", str))

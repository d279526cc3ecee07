"""Versioned, self-describing learner checkpoints, written atomically (docs/design.md §6).

Layout (integers little-endian; the preamble is ``common.framing.Preamble``, shared with the expert dataset):

    file    = MAGIC (8 bytes) · u32 format version · u32 header length · u32 crc32(header) · header · payload
    header  = msgpack map: arch (learner.algorithms.arch_hash), net (what the hash covers, for messages),
              config (the run config as a dict), counters (step, version, …), extra, payload length and crc32
    payload = torch.save({"agent": Agent.state_dict(), "rng": {"torch": …, "cuda": […]}})

The header is readable without torch and without loading tensors (``read_header``), so a tool can tell what
a checkpoint holds cheaply. ``save_checkpoint`` writes a temporary file in the same folder, fsyncs it,
renames it over the target and fsyncs the folder: a crash leaves either the old or the new checkpoint,
never a torn one. Every problem on reading raises ``CheckpointError`` naming the file and what is wrong.

A run folder's checkpoint that cannot be read (a truncated or corrupt ``learner.ckpt``) is never overwritten
silently: a learner started without ``--resume`` refuses in one line (``refuse_unreadable``) instead of
training from step 0 and replacing it; the operator moves it away (or restores a good copy and resumes).
"""

from __future__ import annotations

import io
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from common.config import Config
from common.errors import Asrse3Error
from common.framing import FramingError, Preamble, replace_file, require_file
from learner.algorithms import arch_hash
from learner.networks import net_spec

MAGIC = b"ASRSE3CK"
FORMAT_VERSION = 1
PREAMBLE = Preamble(MAGIC, FORMAT_VERSION, "a learner checkpoint")
_HEADER_KEYS = ("arch", "net", "config", "counters", "payload_bytes", "payload_crc")


class CheckpointError(Asrse3Error, ValueError):
    """A checkpoint that cannot be read or does not fit this config; the message names the file."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: the header fields and the torch payload."""

    path: Path
    arch: str
    net: dict[str, Any]
    config: dict[str, Any]
    counters: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)
    agent: dict[str, Any] = field(default_factory=dict)  # Agent.state_dict()
    rng: dict[str, Any] = field(default_factory=dict)


def describe_net(net: dict[str, Any]) -> str:
    """A short human description of a ``NetSpec`` dict, e.g. ``asrse3/xyt size=compact width=0.125
    canvas=96`` (a header from before ``model.canvas`` existed was made with 128)."""
    return (
        f"{net.get('architecture')}/{net.get('action_space')} size={net.get('size')} width={net.get('width')} "
        f"canvas={net.get('canvas', 128)}"
    )


def rng_state() -> dict[str, Any]:
    """The torch RNG streams of this process (CPU and, when present, every CUDA device)."""
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    path: str | Path,
    cfg: Config,
    agent_state: dict[str, Any],
    counters: dict[str, Any],
    extra: dict[str, Any] | None = None,
) -> Path:
    """Atomically write a checkpoint of ``agent_state`` (``Agent.state_dict()``) with this process's RNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save({"agent": agent_state, "rng": rng_state()}, buf)
    payload = buf.getbuffer()
    header = {
        "arch": arch_hash(cfg),
        "net": asdict(net_spec(cfg)),
        "config": cfg.to_dict(),
        "counters": dict(counters),
        "extra": dict(extra or {}),
        "created": time.time(),
        "payload_bytes": len(payload),
        "payload_crc": zlib.crc32(payload),
    }
    replace_file(path, PREAMBLE.pack(header), payload)
    return path


def _read_preamble_and_header(f: Any, path: Path) -> tuple[dict[str, Any], int]:
    try:
        header, end = PREAMBLE.read(f, path)
    except FramingError as exc:
        raise CheckpointError(str(exc)) from exc
    missing = [key for key in _HEADER_KEYS if key not in header]
    if missing:
        raise CheckpointError(f"checkpoint '{path}': header lacks {missing} (not written by this project?)")
    return header, end


def _require_file(path: str | Path) -> Path:
    return require_file(path, "checkpoint", CheckpointError)


def read_header(path: str | Path) -> Checkpoint:
    """The header of a checkpoint (arch, config, counters) without loading its tensors."""
    path = _require_file(path)
    with open(path, "rb") as f:
        header, _ = _read_preamble_and_header(f, path)
    return _from_header(path, header)


def _from_header(path: Path, header: dict[str, Any]) -> Checkpoint:
    return Checkpoint(
        path=path,
        arch=header["arch"],
        net=header["net"],
        config=header["config"],
        counters=header["counters"],
        extra=header.get("extra", {}),
    )


def _verified_payload(path: str | Path) -> tuple[Path, dict[str, Any], bytes]:
    """The header and payload of a checkpoint whose length and checksum are right (tensors not loaded)."""
    path = _require_file(path)
    with open(path, "rb") as f:
        header, _ = _read_preamble_and_header(f, path)
        payload = f.read()
    want = int(header["payload_bytes"])
    if len(payload) < want:
        raise CheckpointError(f"checkpoint '{path}' is truncated: payload has {len(payload)} of {want} bytes")
    if len(payload) > want:
        raise CheckpointError(
            f"checkpoint '{path}': {len(payload) - want} unexpected bytes after the payload"
        )
    if zlib.crc32(payload) != int(header["payload_crc"]):
        raise CheckpointError(f"checkpoint '{path}': payload checksum mismatch (corrupt file)")
    return path, header, payload


def refuse_unreadable(path: str | Path, resume: str | Path | None) -> None:
    """Refuse (``CheckpointError``, one line) to start a learner that would overwrite the unreadable
    checkpoint ``path`` (module docstring); resuming from ``path`` itself reports its damage when it loads."""
    path = Path(path)
    if not path.is_file() or (resume and Path(resume).resolve() == path.resolve()):
        return
    try:
        _verified_payload(path)
    except CheckpointError as exc:
        raise CheckpointError(
            f"{exc}; this learner would overwrite it: move it away to start afresh, or restore a good copy "
            "and --resume it"
        ) from exc


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read and verify a whole checkpoint (header, payload length and checksum, tensors)."""
    path, header, payload = _verified_payload(path)
    try:
        body = torch.load(io.BytesIO(payload), map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several unrelated types on a bad pickle
        raise CheckpointError(f"checkpoint '{path}': payload does not load ({exc!r})") from exc
    ckpt = _from_header(path, header)
    ckpt.agent, ckpt.rng = body["agent"], body.get("rng", {})
    return ckpt


def check_arch(ckpt: Checkpoint, cfg: Config) -> None:
    """Raise ``CheckpointError`` unless ``cfg`` builds the networks the checkpoint was made for."""
    mine = arch_hash(cfg)
    if ckpt.arch != mine:
        raise CheckpointError(
            f"checkpoint '{ckpt.path}' is for arch {ckpt.arch} ({describe_net(ckpt.net)}) but this config "
            f"builds {mine} ({describe_net(asdict(net_spec(cfg)))})"
        )


def load_checkpoint(path: str | Path, cfg: Config, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint and check that it fits ``cfg``'s architecture (the usual way to open one)."""
    ckpt = read_checkpoint(path, map_location)
    check_arch(ckpt, cfg)
    return ckpt

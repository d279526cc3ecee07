"""The expert dataset file: a header plus a sequence of independently checksummed, compressed chunks.

Written by ``actor/`` (``asrse3 expert``), read by ``replay/`` and ``learner/`` (docs/design.md §2). Layout,
all integers little-endian (docs/dataset.md has the full description):

    file   = MAGIC (8 bytes) · u32 format version · u32 header length · u32 crc32(header) · header · chunk*
    header = msgpack map (task, action_space, heightmap_size, in_hand_channels, action_dims, config, creation)
    chunk  = CHUNK_MAGIC (4 bytes) · u32 payload length · u32 crc32(payload) · payload
    payload = zstd(msgpack {"n": rows, "meta": map, "arrays": {field: [dtype, shape, raw bytes]}})

Every chunk is complete in itself, so a writer that dies mid-append leaves a file whose complete chunks are
all readable: ``DatasetWriter(..., resume=True)`` keeps them, cuts the torn tail and appends after them.
Image arrays are stored as float16 when that round trip is within ``FLOAT16_TOLERANCE`` (0.1 mm for
heights; exact for the 6-DOF voxel counts), else as float32; they always read back as float32.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zstandard

from common.errors import Asrse3Error
from common.transition import TransitionBatch, in_hand_channels

MAGIC = b"ASRSE3DS"
CHUNK_MAGIC = b"CHNK"
FORMAT_VERSION = 1
FLOAT16_TOLERANCE = 1e-4  # metres: the largest round-trip error allowed when storing images as float16
ZSTD_LEVEL = 3

_PREAMBLE = struct.Struct("<8sIII")  # magic, version, header length, header crc32
_CHUNK_HEAD = struct.Struct("<4sII")  # chunk magic, payload length, payload crc32
_IMAGE_FIELDS = ("heightmap", "in_hand", "next_heightmap", "next_in_hand")
_DTYPES = {
    "heightmap": np.float32,
    "in_hand": np.float32,
    "holding": np.bool_,
    "action": np.int64,
    "reward": np.float32,
    "done": np.bool_,
    "next_heightmap": np.float32,
    "next_in_hand": np.float32,
    "next_holding": np.bool_,
    "step_left": np.int64,
    "expert": np.bool_,
}
_REQUIRED_HEADER = ("task", "action_space")


class DatasetError(Asrse3Error, ValueError):
    """A dataset file that cannot be read or appended to; the message names the file and the problem."""


@dataclass
class ChunkInfo:
    """Where one complete chunk lies in the file and what its writer recorded about it."""

    offset: int
    length: int  # bytes including the chunk head
    rows: int
    meta: dict[str, Any]


@dataclass
class DatasetScan:
    """The result of walking a file: its header, its valid chunks and, if the file ends mid-chunk, where."""

    header: dict[str, Any]
    chunks: list[ChunkInfo] = field(default_factory=list)
    valid_end: int = 0  # byte offset just after the last complete chunk
    torn: str | None = None  # description of an incomplete tail, None when the file ends cleanly

    @property
    def rows(self) -> int:
        return sum(c.rows for c in self.chunks)


def make_header(
    task: str, action_space: str, config: dict[str, Any], creation: dict[str, Any]
) -> dict[str, Any]:
    """A complete header for a dataset of ``task`` in ``action_space``; shapes are derived from the config."""
    size = int(config.get("env", {}).get("heightmap_size", 90))
    return {
        "task": task,
        "action_space": action_space,
        "heightmap_size": size,
        "in_hand_channels": in_hand_channels(action_space),
        "action_dims": 3 if action_space == "xyt" else 6,
        "config": config,
        "creation": creation,
    }


def _complete_header(header: dict[str, Any], path: Path) -> dict[str, Any]:
    for key in _REQUIRED_HEADER:
        if key not in header:
            raise DatasetError(f"dataset header for '{path}' lacks '{key}'")
    if header["action_space"] not in ("xyt", "6dof"):
        raise DatasetError(
            f"dataset header for '{path}': action_space {header['action_space']!r} is not xyt/6dof"
        )
    full = make_header(
        header["task"], header["action_space"], header.get("config", {}), header.get("creation", {})
    )
    full.update(header)
    return full


# -- arrays -----------------------------------------------------------------------------------------
def _encode_array(name: str, arr: np.ndarray) -> list[Any]:
    arr = np.ascontiguousarray(arr, dtype=_DTYPES[name])
    if name in _IMAGE_FIELDS:
        half = arr.astype(np.float16)
        error = np.abs(half.astype(np.float32) - arr)
        if arr.size == 0 or (np.all(np.isfinite(half)) and float(error.max()) < FLOAT16_TOLERANCE):
            arr = half
    arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
    return [arr.dtype.str, list(arr.shape), arr.tobytes()]


def _decode_array(name: str, item: Any, where: str) -> np.ndarray:
    try:
        dtype, shape, raw = item
        arr = np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: array '{name}' is malformed ({exc})") from exc
    return arr.astype(_DTYPES[name])


def _expected_shapes(header: dict[str, Any], rows: int) -> dict[str, tuple[int, ...]]:
    s, c, n = int(header["heightmap_size"]), int(header["in_hand_channels"]), int(header["action_dims"])
    image, hand, scalar = (rows, s, s), (rows, c, 24, 24), (rows,)
    return {
        "heightmap": image,
        "in_hand": hand,
        "holding": scalar,
        "action": (rows, n),
        "reward": scalar,
        "done": scalar,
        "next_heightmap": image,
        "next_in_hand": hand,
        "next_holding": scalar,
        "step_left": scalar,
        "expert": scalar,
    }


def _check_shapes(arrays: dict[str, np.ndarray], header: dict[str, Any], where: str) -> None:
    missing = [f.name for f in fields(TransitionBatch) if f.name not in arrays]
    if missing:
        raise DatasetError(f"{where}: missing arrays {missing}")
    rows = int(arrays["action"].shape[0]) if arrays["action"].ndim else -1
    for name, shape in _expected_shapes(header, rows).items():
        if tuple(arrays[name].shape) != shape:
            raise DatasetError(
                f"{where}: wrong shape for '{name}': {tuple(arrays[name].shape)}, expected {shape}"
            )


# -- writing ----------------------------------------------------------------------------------------
def _pack_header(header: dict[str, Any]) -> bytes:
    raw = msgpack.packb(header, use_bin_type=True)
    return _PREAMBLE.pack(MAGIC, FORMAT_VERSION, len(raw), zlib.crc32(raw)) + raw


def _header_identity(header: dict[str, Any]) -> dict[str, Any]:
    """The parts of a header that must agree for a resumed run to append to an existing file."""
    return {k: v for k, v in header.items() if k != "creation"}


class DatasetWriter:
    """Appends TransitionBatch chunks to a dataset file; each ``append`` is one durable chunk.

    ``resume=True`` on an existing file checks that its header matches ``header`` (creation info aside),
    truncates an incomplete tail chunk and appends after the valid ones; ``chunks`` then lists what the file
    already held (with the ``meta`` each append recorded) so a generator can continue where it stopped.
    Without ``resume`` an existing file is replaced.
    """

    def __init__(self, path: str | Path, header: dict[str, Any], resume: bool = False) -> None:
        self.path = Path(path)
        self.header = _complete_header(dict(header), self.path)
        self.chunks: list[ChunkInfo] = []
        self._cctx = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        if resume and self.path.exists() and self.path.stat().st_size > 0:
            scan = scan_dataset(self.path)
            if _header_identity(scan.header) != _header_identity(msgpack.unpackb(msgpack.packb(self.header))):
                raise DatasetError(
                    f"cannot resume '{self.path}': its header differs from this run's "
                    f"(file: task={scan.header.get('task')!r}, action_space={scan.header.get('action_space')!r}); "
                    "use another --out or delete the file"
                )
            self.header = scan.header
            self.chunks = scan.chunks
            self._file = open(self.path, "r+b")  # noqa: SIM115 - closed in close()
            self._file.truncate(scan.valid_end)
            self._file.seek(scan.valid_end)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
            self._file.write(_pack_header(self.header))
            self._file.flush()

    @property
    def rows(self) -> int:
        return sum(c.rows for c in self.chunks)

    def append(self, batch: TransitionBatch, meta: dict[str, Any] | None = None) -> None:
        """Write ``batch`` as one chunk (with optional msgpack-able ``meta``) and flush it to the OS."""
        arrays = {f.name: np.asarray(getattr(batch, f.name)) for f in fields(TransitionBatch)}
        _check_shapes(arrays, self.header, f"append to '{self.path}'")
        body = {
            "n": len(batch),
            "meta": meta or {},
            "arrays": {name: _encode_array(name, arr) for name, arr in arrays.items()},
        }
        payload = self._cctx.compress(msgpack.packb(body, use_bin_type=True))
        offset = self._file.tell()
        self._file.write(_CHUNK_HEAD.pack(CHUNK_MAGIC, len(payload), zlib.crc32(payload)) + payload)
        self._file.flush()
        self.chunks.append(ChunkInfo(offset, _CHUNK_HEAD.size + len(payload), len(batch), meta or {}))

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading ----------------------------------------------------------------------------------------
def _read_header(f: Any, path: Path) -> tuple[dict[str, Any], int]:
    pre = f.read(_PREAMBLE.size)
    if len(pre) < _PREAMBLE.size:
        raise DatasetError(f"'{path}' is not an expert dataset: file too short ({len(pre)} bytes)")
    magic, version, length, crc = _PREAMBLE.unpack(pre)
    if magic != MAGIC:
        raise DatasetError(f"'{path}' is not an expert dataset: bad magic {magic!r}, expected {MAGIC!r}")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"'{path}': unsupported dataset format version {version} (this build reads {FORMAT_VERSION})"
        )
    raw = f.read(length)
    if len(raw) < length:
        raise DatasetError(f"'{path}': truncated header ({len(raw)} of {length} bytes)")
    if zlib.crc32(raw) != crc:
        raise DatasetError(f"'{path}': header checksum mismatch")
    header = msgpack.unpackb(raw, raw=False)
    if not isinstance(header, dict):
        raise DatasetError(f"'{path}': header is not a map")
    return _complete_header(header, path), _PREAMBLE.size + length


def _chunks(path: Path, decode_arrays: bool) -> Iterator[tuple[dict[str, Any], ChunkInfo, dict[str, Any]]]:
    """Yield (header, chunk info, chunk body) per complete chunk; a torn tail yields a final info-less item.

    A corrupt complete chunk (bad magic, checksum, undecodable payload) raises: only the tail of a file can
    legitimately be incomplete, because chunks are only ever appended.
    """
    with open(path, "rb") as f:
        header, pos = _read_header(f, path)
        yield header, ChunkInfo(pos, 0, 0, {}), {}
        dctx = zstandard.ZstdDecompressor()
        size = os.fstat(f.fileno()).st_size
        k = 0
        while pos < size:
            head = f.read(_CHUNK_HEAD.size)
            if len(head) < _CHUNK_HEAD.size:
                torn = f"truncated chunk {k} at byte {pos} (head has {len(head)} of {_CHUNK_HEAD.size} bytes)"
                yield header, ChunkInfo(pos, -1, 0, {"torn": torn}), {}
                return
            magic, length, crc = _CHUNK_HEAD.unpack(head)
            if magic != CHUNK_MAGIC:
                raise DatasetError(f"'{path}': bad chunk magic {magic!r} in chunk {k} at byte {pos}")
            payload = f.read(length)
            if len(payload) < length:
                torn = f"truncated chunk {k} at byte {pos} ({len(payload)} of {length} payload bytes)"
                yield header, ChunkInfo(pos, -1, 0, {"torn": torn}), {}
                return
            if zlib.crc32(payload) != crc:
                raise DatasetError(f"'{path}': checksum mismatch in chunk {k} at byte {pos}")
            try:
                body = msgpack.unpackb(dctx.decompress(payload), raw=False)
                rows, meta = int(body["n"]), dict(body["meta"])
            except (zstandard.ZstdError, ValueError, KeyError, TypeError) as exc:
                raise DatasetError(f"'{path}': chunk {k} at byte {pos} does not decode ({exc})") from exc
            info = ChunkInfo(pos, _CHUNK_HEAD.size + length, rows, meta)
            if decode_arrays:
                where = f"'{path}' chunk {k} at byte {pos}"
                names = {f.name for f in fields(TransitionBatch)}
                arrays = {
                    n: _decode_array(n, item, where) for n, item in body["arrays"].items() if n in names
                }
                _check_shapes(arrays, header, where)
                if len(arrays["action"]) != rows:
                    raise DatasetError(f"{where}: holds {len(arrays['action'])} rows, its count says {rows}")
                body = arrays
            yield header, info, body
            pos += info.length
            k += 1


def _require_file(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset '{path}' does not exist")
    return path


def scan_dataset(path: str | Path) -> DatasetScan:
    """Header and valid chunks of a file, tolerating an incomplete tail (what resuming needs)."""
    path = _require_file(path)
    scan: DatasetScan | None = None
    for header, info, _ in _chunks(path, decode_arrays=False):
        if scan is None:
            scan = DatasetScan(header=header, valid_end=info.offset)
        elif info.length < 0:
            scan.torn = info.meta["torn"]
        else:
            scan.chunks.append(info)
            scan.valid_end = info.offset + info.length
    assert scan is not None
    return scan


def dataset_counts(chunks: list[ChunkInfo]) -> dict[str, int]:
    """Counts derived from chunks: transitions, chunks, and the episode tallies their writer recorded."""
    return {
        "transitions": sum(c.rows for c in chunks),
        "chunks": len(chunks),
        "episodes": sum(int(c.meta.get("episodes", 0)) for c in chunks),
        "episodes_tried": max((int(c.meta.get("next_episode", 0)) for c in chunks), default=0),
    }


def iter_dataset(path: str | Path) -> Iterator[tuple[dict[str, Any], TransitionBatch]]:
    """Stream (header, chunk batch) pairs without holding the whole file; any damage raises DatasetError."""
    path = _require_file(path)
    items = _chunks(path, decode_arrays=True)
    next(items)
    for header, info, arrays in items:
        if info.length < 0:
            raise DatasetError(f"'{path}': {info.meta['torn']} (an interrupted writer; rerun it to resume)")
        yield header, TransitionBatch(**arrays)


def read_dataset(path: str | Path) -> tuple[dict[str, Any], TransitionBatch]:
    """Read a whole dataset into one batch; the returned header gains ``counts``. Damage raises DatasetError."""
    path = _require_file(path)
    items = _chunks(path, decode_arrays=True)
    header = dict(next(items)[0])
    scan = DatasetScan(header=header)
    batches = []
    for _, info, arrays in items:
        if info.length < 0:
            raise DatasetError(f"'{path}': {info.meta['torn']} (an interrupted writer; rerun it to resume)")
        scan.chunks.append(info)
        batches.append(TransitionBatch(**arrays))
    if batches:
        batch = TransitionBatch.concatenate(batches)
    else:
        empty = _expected_shapes(header, 0)
        batch = TransitionBatch(
            **{name: np.zeros(shape, dtype=_DTYPES[name]) for name, shape in empty.items()}
        )
    header["counts"] = dataset_counts(scan.chunks)
    return header, batch

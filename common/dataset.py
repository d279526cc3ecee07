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

import mmap
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from common import compression
from common.errors import Asrse3Error
from common.framing import Damage, FramingError, Preamble, RecordFormat, require_file, scan_records
from common.schema import (
    FLOAT16_TOLERANCE,
    Field,
    TransitionSchema,
    WireSpec,
    env_bounds,
    half_if_close,
    in_hand_channels,
)
from common.transition import TransitionBatch
from common.wire import WireError, unpack_array

__all__ = [
    "FLOAT16_TOLERANCE",
    "DatasetError",
    "DatasetWriter",
    "iter_dataset",
    "read_dataset",
    "scan_dataset",
]

MAGIC = b"ASRSE3DS"
CHUNK_MAGIC = b"CHNK"
FORMAT_VERSION = 1
ZSTD_LEVEL = 3
MAX_CHUNK_BYTES = 1 << 31  # a chunk's payload may inflate to at most this
PREAMBLE = Preamble(MAGIC, FORMAT_VERSION, "an expert dataset")
CHUNKS = RecordFormat(CHUNK_MAGIC, typed=False, max_length=MAX_CHUNK_BYTES)
_REQUIRED_HEADER = ("task", "action_space")
_INT16_SIZES = 1 << 15  # the header does not record the action grid: indices are bounded by the int16 store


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


def header_spec(header: dict[str, Any]) -> WireSpec:
    """The spec a header implies: its image sizes and the bounds its recorded ``env`` config gives (Perlin
    noise, step budget); action indices bounded by the replay's int16 store (the header does not record the
    grid, so readers that know their run pass its ``WireSpec`` instead)."""
    env = header.get("config", {}).get("env", {})
    return WireSpec(
        action_space=header["action_space"],
        heightmap_size=int(header["heightmap_size"]),
        in_hand_channels=int(header["in_hand_channels"]),
        action_sizes=(_INT16_SIZES,) * int(header["action_dims"]),
        **env_bounds(
            env.get("perlin_noise", 0.0), env.get("max_steps", 0), env.get("workspace_z", (0, 0))[1]
        ),
    )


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


def _schema(header: dict[str, Any], spec: WireSpec | None, path: Path) -> TransitionSchema:
    """The schema to read or write ``path`` with: ``spec``'s, which must match the header's sizes."""
    implied = header_spec(header)
    if spec is None:
        return implied.schema
    for key in ("action_space", "heightmap_size", "in_hand_channels"):
        if getattr(spec, key) != getattr(implied, key):
            raise DatasetError(
                f"'{path}': {key} is {getattr(implied, key)!r}, this run needs {getattr(spec, key)!r}"
            )
    if len(spec.action_sizes) != len(implied.action_sizes):
        raise DatasetError(
            f"'{path}': {len(implied.action_sizes)} action indices, this run needs {len(spec.action_sizes)}"
        )
    return spec.schema


# -- arrays -----------------------------------------------------------------------------------------
def _encode_array(f: Field, arr: np.ndarray) -> list[Any]:
    arr = np.ascontiguousarray(arr, dtype=f.dtype)
    if f.image:
        arr = half_if_close(arr)
    arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
    return [arr.dtype.str, list(arr.shape), arr.tobytes()]


def _decode_array(f: Field, name: str, item: Any, rows: int, where: str) -> np.ndarray:
    try:
        arr = unpack_array(item, name, f.wire_dtypes, (rows, *f.shape))
    except WireError as exc:
        raise DatasetError(f"{where}: {exc}") from exc
    problem = f.problem(arr, name)
    if problem:
        raise DatasetError(f"{where}: {problem}")
    return arr.astype(f.dtype)


# -- writing ----------------------------------------------------------------------------------------
def _header_identity(header: dict[str, Any]) -> dict[str, Any]:
    """The parts of a header that must agree for a resumed run to append to an existing file."""
    return {k: v for k, v in header.items() if k != "creation"}


def _header_differences(file: Any, run: Any, key: str = "") -> list[str]:
    """The dotted keys where two headers differ, each with both values (the first 5): what a refused resume
    names, e.g. ``config.env.grip_force (file 5.0, run 40.0)``."""
    if isinstance(file, dict) and isinstance(run, dict):
        out = []
        for k in sorted(file.keys() | run.keys(), key=str):
            out += _header_differences(file.get(k), run.get(k), f"{key}.{k}" if key else str(k))
        return out[:5]
    return [] if file == run else [f"{key} (file {file!r}, run {run!r})"]


class DatasetWriter:
    """Appends TransitionBatch chunks to a dataset file; each ``append`` is one durable chunk.

    ``resume=True`` on an existing file checks that its header matches ``header`` (creation info aside),
    truncates an incomplete tail chunk and appends after the valid ones; ``chunks`` then lists what the file
    already held (with the ``meta`` each append recorded) so a generator can continue where it stopped.
    Without ``resume`` an existing file is replaced. ``spec`` gives the schema (default: the header's).
    """

    def __init__(
        self, path: str | Path, header: dict[str, Any], resume: bool = False, spec: WireSpec | None = None
    ) -> None:
        self.path = Path(path)
        self.header = _complete_header(dict(header), self.path)
        self.schema = _schema(self.header, spec, self.path)
        self.chunks: list[ChunkInfo] = []
        if resume and self.path.exists() and self.path.stat().st_size > 0:
            scan = scan_dataset(self.path)
            differ = _header_differences(
                _header_identity(scan.header), _header_identity(msgpack.unpackb(msgpack.packb(self.header)))
            )
            if differ:
                raise DatasetError(
                    f"cannot resume '{self.path}': its header differs from this run's in {'; '.join(differ)} "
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
            self._file.write(PREAMBLE.pack(self.header))
            self._file.flush()

    @property
    def rows(self) -> int:
        return sum(c.rows for c in self.chunks)

    def append(self, batch: TransitionBatch, meta: dict[str, Any] | None = None) -> None:
        """Write ``batch`` as one chunk (with optional msgpack-able ``meta``) and flush it to the OS."""
        arrays = {n: np.asarray(a) for n, a in batch.arrays.items() if n in self.schema.batch_names}
        problem = self.schema.problem(arrays)
        if problem:
            raise DatasetError(f"append to '{self.path}': {problem}")
        body = {
            "n": len(batch),
            "meta": meta or {},
            "arrays": {n: _encode_array(self.schema.field(n), a) for n, a in arrays.items()},
        }
        payload = compression.compress(msgpack.packb(body, use_bin_type=True), level=ZSTD_LEVEL)
        offset = self._file.tell()
        self._file.write(CHUNKS.pack(payload))
        self._file.flush()
        self.chunks.append(ChunkInfo(offset, CHUNKS.head.size + len(payload), len(batch), meta or {}))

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
    try:
        header, end = PREAMBLE.read(f, path)
    except FramingError as exc:
        raise DatasetError(str(exc)) from exc
    return _complete_header(header, path), end


def _body(payload: bytes, where: str) -> tuple[int, dict[str, Any], dict[str, Any]]:
    """(rows, meta, arrays) of one chunk payload."""
    try:
        body = msgpack.unpackb(compression.decompress(payload, MAX_CHUNK_BYTES), raw=False)
        rows, meta, arrays = int(body["n"]), dict(body["meta"]), dict(body["arrays"])
    except (compression.CompressionError, ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{where} does not decode ({exc})") from exc
    return rows, meta, arrays


def _chunks(
    path: Path, decode: bool, spec: WireSpec | None = None
) -> Iterator[tuple[dict[str, Any], ChunkInfo, dict[str, Any]]]:
    """Yield (header, info, {}) first, then (header, chunk info, arrays) per complete chunk (arrays decoded
    and checked against ``spec``'s schema, default the header's, when ``decode``); a torn tail yields a final
    item whose info has ``length`` -1.

    A corrupt complete chunk (bad magic, checksum, undecodable payload) raises: only the tail of a file can
    legitimately be incomplete, because chunks are only ever appended.
    """
    with open(path, "rb") as f:
        header, pos = _read_header(f, path)
        yield header, ChunkInfo(pos, 0, 0, {}), {}
        if os.fstat(f.fileno()).st_size <= pos:
            return
        schema = _schema(header, spec, path) if decode else None
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            for k, rec in enumerate(scan_records(buf, pos, CHUNKS)):
                if isinstance(rec, Damage):
                    if rec.torn:
                        torn = f"truncated chunk {k} at byte {rec.offset} ({rec.problem})"
                        yield header, ChunkInfo(rec.offset, -1, 0, {"torn": torn}), {}
                        return
                    raise DatasetError(f"'{path}': {rec.problem} in chunk {k} at byte {rec.offset}")
                where = f"'{path}' chunk {k} at byte {rec.offset}"
                rows, meta, arrays = _body(rec.payload, where)
                info = ChunkInfo(rec.offset, rec.end - rec.offset, rows, meta)
                if schema is not None:
                    arrays = _decode_arrays(arrays, schema, rows, where)
                yield header, info, arrays


def _decode_arrays(raw: dict[str, Any], schema: TransitionSchema, rows: int, where: str) -> dict[str, Any]:
    missing = [n for n in schema.batch_names if n not in raw]
    if missing:
        raise DatasetError(f"{where}: missing arrays {missing}")
    return {n: _decode_array(schema.field(n), n, raw[n], rows, where) for n in schema.batch_names}


def _require_file(path: str | Path) -> Path:
    return require_file(path, "dataset", DatasetError)


def scan_dataset(path: str | Path) -> DatasetScan:
    """Header and valid chunks of a file, tolerating an incomplete tail (what resuming needs)."""
    path = _require_file(path)
    scan: DatasetScan | None = None
    for header, info, _ in _chunks(path, decode=False):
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


def _decoded(path: Path, spec: WireSpec | None) -> Iterator[tuple[dict[str, Any], ChunkInfo, dict[str, Any]]]:
    items = _chunks(path, decode=True, spec=spec)
    next(items)
    for header, info, arrays in items:
        if info.length < 0:
            raise DatasetError(f"'{path}': {info.meta['torn']} (an interrupted writer; rerun it to resume)")
        yield header, info, arrays


def iter_dataset(
    path: str | Path, spec: WireSpec | None = None
) -> Iterator[tuple[dict[str, Any], TransitionBatch]]:
    """Stream (header, chunk batch) pairs without holding the whole file; any damage raises DatasetError.
    Arrays are checked against ``spec``'s schema (shapes, bounds; default: the header's)."""
    for header, _, arrays in _decoded(_require_file(path), spec):
        yield header, TransitionBatch(**arrays)


def read_dataset(path: str | Path, spec: WireSpec | None = None) -> tuple[dict[str, Any], TransitionBatch]:
    """Read a whole dataset into one batch; the returned header gains ``counts``. Damage raises DatasetError."""
    path = _require_file(path)
    with open(path, "rb") as f:
        header = dict(_read_header(f, path)[0])
    chunks, batches = [], []
    for _, info, arrays in _decoded(path, spec):
        chunks.append(info)
        batches.append(TransitionBatch(**arrays))
    if batches:
        batch = TransitionBatch.concatenate(batches)
    else:
        batch = TransitionBatch(**(spec or header_spec(header)).schema.empty(0))
    header["counts"] = dataset_counts(chunks)
    return header, batch

"""Append-only, checksummed segment files: the replay's durable log (docs/design.md §5).

A log is a folder of ``seg-<n>.log`` files. Each file is a sequence of frames::

    frame = b"SEGF" · u8 type · u32 payload length · u32 crc32(payload) · payload      (little-endian)

Type 0 is a header (a msgpack map: the delivery state when the segment was started, so older segments can
be deleted without losing duplicate detection); type 1 is a record (a wire message, zstd level 1
compressed unless it already is). Every process start opens a fresh segment, so a cut tail is never
appended to; a segment rolls over once it passes ``segment_bytes``.

Durability policy: ``append`` writes into the file buffer; ``sync`` flushes and ``fsync``s. The replay
calls ``sync`` once per ingest round, before it sends the acks of that round, so an acknowledged transition
survives a kill -9 of the process and a crash of the host.

``replay()`` reads every segment in order and yields ``("header", dict)`` and ``("record", bytes)``; a torn
or corrupt frame (a crash mid-write) ends its segment: the file is cut there with a warning, never an error.
``prune(keep)`` deletes the oldest closed segments while the newer ones still hold ``keep`` records.
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import zstandard

log = logging.getLogger(__name__)

FRAME_MAGIC = b"SEGF"
HEADER, RECORD = 0, 1
MAX_FRAME = 1 << 30
_HEAD = struct.Struct("<4sBII")
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


class SegmentLog:
    """One append-only log folder (see the module docstring)."""

    def __init__(self, directory: str | Path, segment_bytes: int = 64 * 1024 * 1024) -> None:
        if segment_bytes < 1024:
            raise ValueError(f"replay.segment_bytes must be >= 1024, got {segment_bytes}")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.segment_bytes = segment_bytes
        self._records: dict[Path, int] = {}  # records per segment file, oldest first
        self._file: Any = None
        self._path: Path | None = None
        self._bytes = 0
        self.cut = 0  # torn tails cut during replay()
        self._compress = zstandard.ZstdCompressor(level=1)

    def segments(self) -> list[Path]:
        return sorted(self.dir.glob("seg-*.log"))

    # -- reading ----------------------------------------------------------------------------------------
    def replay(self) -> Iterator[tuple[str, Any]]:
        """Yield the log's headers and records in order, cutting torn tails."""
        decompress = zstandard.ZstdDecompressor()
        for path in self.segments():
            count = 0
            for kind, payload in self._frames(path):
                if kind == HEADER:
                    yield "header", msgpack.unpackb(payload, raw=False)
                else:
                    count += 1
                    yield "record", decompress.decompress(payload) if payload[:4] == _ZSTD_MAGIC else payload
            self._records[path] = count

    def _frames(self, path: Path) -> Iterator[tuple[int, bytes]]:
        size = path.stat().st_size
        with path.open("rb") as f:
            offset = 0
            while offset < size:
                head = f.read(_HEAD.size)
                problem = None
                if len(head) < _HEAD.size:
                    problem = "truncated frame head"
                else:
                    magic, kind, length, crc = _HEAD.unpack(head)
                    if magic != FRAME_MAGIC or kind not in (HEADER, RECORD) or length > MAX_FRAME:
                        problem = "bad frame head"
                    else:
                        payload = f.read(length)
                        if len(payload) < length:
                            problem = f"truncated frame ({len(payload)} of {length} bytes)"
                        elif zlib.crc32(payload) != crc:
                            problem = "checksum mismatch"
                if problem is not None:
                    log.warning(
                        "replay log %s: %s at byte %d of %d; cutting the tail there",
                        path,
                        problem,
                        offset,
                        size,
                    )
                    self.cut += 1
                    break
                offset += _HEAD.size + length
                yield kind, payload
        if offset < size:
            with path.open("r+b") as f:
                f.truncate(offset)
                os.fsync(f.fileno())

    # -- writing ----------------------------------------------------------------------------------------
    def start(self, header: dict[str, Any]) -> None:
        """Open a new segment beginning with ``header`` (call after ``replay`` and on every roll)."""
        self.close()
        existing = self.segments()
        index = int(existing[-1].stem.split("-")[1]) + 1 if existing else 1
        self._path = self.dir / f"seg-{index:08d}.log"
        self._file = self._path.open("xb")
        self._records[self._path] = 0
        self._bytes = 0
        self._write(HEADER, msgpack.packb(header, use_bin_type=True))

    def _write(self, kind: int, payload: bytes) -> None:
        self._file.write(_HEAD.pack(FRAME_MAGIC, kind, len(payload), zlib.crc32(payload)))
        self._file.write(payload)
        self._bytes += _HEAD.size + len(payload)

    def append(self, record: bytes) -> None:
        if self._file is None:
            raise RuntimeError("SegmentLog.append before start()")
        self._write(RECORD, record if record[:4] == _ZSTD_MAGIC else self._compress.compress(record))
        self._records[self._path] += 1

    @property
    def needs_roll(self) -> bool:
        return self._bytes >= self.segment_bytes

    def sync(self) -> None:
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())

    def prune(self, keep: int) -> list[Path]:
        """Delete the oldest closed segments while the newer ones hold at least ``keep`` records."""
        removed = []
        paths = [p for p in self._records if p != self._path]
        total = sum(self._records.values())
        for path in paths:
            if total - self._records[path] < keep:
                break
            total -= self._records.pop(path)
            path.unlink(missing_ok=True)
            removed.append(path)
        return removed

    @property
    def records(self) -> int:
        return sum(self._records.values())

    def close(self) -> None:
        if self._file is not None:
            self.sync()
            self._file.close()
            self._file = None

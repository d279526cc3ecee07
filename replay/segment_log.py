"""Append-only, checksummed segment files: the replay's durable log (docs/design.md §5).

A log is a folder of ``seg-<n>.log`` files. Each file is a sequence of frames (``common.framing``)::

    frame = b"SEGF" · u8 type · u32 payload length · u32 crc32(type · payload) · payload      (little-endian)

Type 0 is a header (a msgpack map: the delivery state when the segment was started, so older segments can
be deleted without losing duplicate detection); type 1 is a record (a wire message, zstd level 1
compressed unless it already is). Every process start opens a fresh segment, so a damaged or torn file is
never appended to; a segment rolls over once it passes ``segment_bytes``.

Durability policy: ``append`` (and ``start``'s header) only queue frames in memory; ``sync`` writes the
queued frames and ``fsync``s. The replay calls ``sync`` once per ingest round, before it sends the acks of
that round, so an acknowledged transition survives a kill -9 of the process and a crash of the host. A
write or fsync that fails (disk full: ``OSError`` ENOSPC) raises; the caller then calls ``abort``, which
cuts the file back to its last synced byte (or deletes a file whose header never became durable), forgets
the queued frames and closes it: the file never holds the failed round, so the round can be written again
(after a ``start``) once its transitions are resent.

``replay()`` reads every segment in order and yields ``("header", dict)`` and ``("record", bytes)``. Damage
costs only the damaged bytes, and every loss is logged with the file and byte offsets and counted in
``damage`` (and ``cut`` for torn tails):

- a frame that does not parse (flipped byte, bad checksum) is skipped and the reader resynchronises on the
  next valid frame (the ``SEGF`` magic is the sync marker; a candidate must also pass its checksum);
- a segment with such damage is never cut or rewritten in place: its bytes are kept as
  ``<name>.corrupt`` and the file is replaced (atomically) by its intact frames, so the next start reads it
  clean; a torn tail (a crash mid-write: the file ends inside a frame) is skipped and the file left as is;
- a record whose payload passes its checksum but does not inflate (a zstd frame without declared size, from
  an older build) is skipped;
- a gap in the segment numbering (a deleted file) is reported with the missing names (``missing``).

``prune(keep)`` deletes the oldest closed segments while the newer ones still hold ``keep`` records.
"""

from __future__ import annotations

import logging
import mmap
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from common import compression
from common.framing import Damage, Record, RecordFormat, fsync_dir, scan_records

log = logging.getLogger(__name__)

FRAME_MAGIC = b"SEGF"
HEADER, RECORD = 0, 1
MAX_FRAME = 1 << 30
FRAMES = RecordFormat(FRAME_MAGIC, typed=True, kinds=(HEADER, RECORD), max_length=MAX_FRAME)


@dataclass
class LogDamage:
    """One stretch of a segment that was skipped on replay, and why."""

    path: Path
    offset: int
    end: int
    problem: str


def _index(path: Path) -> int:
    return int(path.name.split("-")[1].split(".")[0])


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
        self._bytes = 0  # bytes of the open segment, queued ones included
        self._synced = 0  # of those, written and fsync'ed
        self._queued = bytearray()
        self._queued_records = 0
        self.cut = 0  # torn tails skipped during replay()
        self.damage: list[LogDamage] = []  # every stretch skipped during replay()
        self.missing: list[str] = []  # segment file names absent from the numbering

    def segments(self) -> list[Path]:
        return sorted(self.dir.glob("seg-*.log"))

    # -- reading ----------------------------------------------------------------------------------------
    def replay(self) -> Iterator[tuple[str, Any]]:
        """Yield the log's headers and records in order, skipping (and reporting) damaged bytes."""
        paths = self.segments()
        self._report_missing(paths)
        for path in paths:
            count = 0
            for kind, payload in self._segment(path):
                if kind == HEADER:
                    yield "header", payload
                else:
                    count += 1
                    yield "record", payload
            self._records[path] = count

    def _report_missing(self, paths: list[Path]) -> None:
        present = {_index(p) for p in paths}
        if not present:
            return
        gaps = sorted(set(range(min(present), max(present) + 1)) - present)
        self.missing = [f"seg-{i:08d}.log" for i in gaps]
        if self.missing:
            log.warning(
                "replay log %s: segment(s) %s missing from the numbering (deleted?): their records are lost",
                self.dir,
                ", ".join(self.missing),
            )

    def _segment(self, path: Path) -> Iterator[tuple[int, Any]]:
        """(type, decoded payload) of every intact frame of ``path``; damage is logged and set aside."""
        intact: list[Record] = []
        damaged = False
        for item in self._scan(path):
            if isinstance(item, Damage):
                damaged |= not item.torn
                self._skip(path, item.offset, item.end, item.problem, item.torn)
                continue
            decoded = self._decode(path, item)
            if decoded is not None:
                intact.append(item)
                yield item.kind, decoded
        if damaged:
            self._set_aside(path, intact)

    def _scan(self, path: Path) -> Iterator[Record | Damage]:
        size = path.stat().st_size
        if size == 0:
            return
        with path.open("rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            yield from scan_records(buf, 0, FRAMES)

    def _decode(self, path: Path, rec: Record) -> Any:
        """A frame's payload as yielded (header map, inflated record), or None if it does not decode."""
        try:
            if rec.kind == HEADER:
                header = msgpack.unpackb(rec.payload, raw=False)
                if not isinstance(header, dict):
                    raise ValueError("header is not a map")
                return header
            if compression.is_compressed(rec.payload):
                return compression.decompress(rec.payload, MAX_FRAME)
            return rec.payload
        except (ValueError, compression.CompressionError) as exc:
            self._skip(path, rec.offset, rec.end, f"frame does not decode ({exc})", torn=False)
            return None

    def _skip(self, path: Path, offset: int, end: int, problem: str, torn: bool) -> None:
        self.damage.append(LogDamage(path, offset, end, problem))
        if torn:
            self.cut += 1
            log.warning(
                "replay log %s: %s at byte %d: a torn tail (a crash mid-write), %d bytes skipped; the file is "
                "left as is and never appended to",
                path,
                problem,
                offset,
                end - offset,
            )
        else:
            log.warning(
                "replay log %s: %s at byte %d: skipped bytes %d..%d and resynchronised on the next valid frame",
                path,
                problem,
                offset,
                offset,
                end,
            )

    def _set_aside(self, path: Path, intact: list[Record]) -> None:
        """Keep the damaged file as ``<name>.corrupt`` and replace it by its intact frames (atomically)."""
        aside = path.with_name(path.name + ".corrupt")
        n = 1
        while aside.exists():
            aside, n = path.with_name(f"{path.name}.corrupt.{n}"), n + 1
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("wb") as f:
            for rec in intact:
                f.write(FRAMES.pack(rec.payload, rec.kind))
            f.flush()
            os.fsync(f.fileno())
        os.link(path, aside)
        os.replace(tmp, path)
        fsync_dir(self.dir)
        log.warning(
            "replay log %s: damaged; its bytes are kept as %s and the file now holds its %d intact frames",
            path,
            aside.name,
            len(intact),
        )

    # -- writing ----------------------------------------------------------------------------------------
    def start(self, header: dict[str, Any]) -> None:
        """Open a new segment beginning with ``header`` (call after ``replay``, on every roll and after an
        ``abort``); the header is queued like a record and becomes durable with the next ``sync``."""
        self.close()
        existing = self.segments()
        index = _index(existing[-1]) + 1 if existing else 1
        self._path = self.dir / f"seg-{index:08d}.log"
        self._file = self._path.open("xb", buffering=0)
        self._records[self._path] = 0
        self._bytes = self._synced = 0
        self._write(HEADER, msgpack.packb(header, use_bin_type=True))

    @property
    def is_open(self) -> bool:
        return self._file is not None

    def _write(self, kind: int, payload: bytes) -> None:
        frame = FRAMES.pack(payload, kind)
        self._queued += frame
        self._bytes += len(frame)

    def append(self, record: bytes) -> None:
        if self._file is None:
            raise RuntimeError("SegmentLog.append before start()")
        self._write(
            RECORD, record if compression.is_compressed(record) else compression.compress(record, level=1)
        )
        self._queued_records += 1

    @property
    def needs_roll(self) -> bool:
        return self._bytes >= self.segment_bytes

    def sync(self) -> None:
        """Write the queued frames and fsync; after an ``OSError`` (disk full, I/O error) call ``abort``."""
        if self._file is None:
            return
        view, done = memoryview(self._queued), 0
        while done < len(view):
            done += self._file.write(view[done:])
        os.fsync(self._file.fileno())
        self._synced = self._bytes
        self._records[self._path] += self._queued_records
        self._queued, self._queued_records = bytearray(), 0

    def abort(self) -> None:
        """After a failed ``sync``: cut the file back to its last durable byte (delete it if that is none),
        forget the queued frames, close it. Never raises: a cut that fails leaves a torn tail, which
        ``replay`` skips, and the file is never appended to again."""
        if self._file is None:
            return
        path, synced = self._path, self._synced
        try:
            self._file.truncate(synced)
        except OSError as exc:
            log.warning(
                "replay log %s: cannot cut back to byte %d (%s); a torn tail is left", path, synced, exc
            )
        try:
            self._file.close()
        except OSError:
            pass
        self._file, self._queued, self._queued_records = None, bytearray(), 0
        self._bytes = self._synced = 0
        if synced == 0:
            path.unlink(missing_ok=True)
            self._records.pop(path, None)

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
        """Sync and close the open segment; if that sync fails, what was queued is dropped (``abort``: it
        was never acknowledged) and the error is logged, not raised."""
        if self._file is None:
            return
        try:
            self.sync()
        except OSError as exc:
            log.warning(
                "replay log %s: the last queued frames could not be written (%s); dropped", self._path, exc
            )
            self.abort()
            return
        self._file.close()
        self._file = None

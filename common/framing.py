"""The binary framing shared by asrse3's files: the expert dataset, the learner checkpoint, the replay log.

Two building blocks, all integers little-endian:

- ``Preamble``: ``magic (8 bytes) · u32 format version · u32 header length · u32 crc32(header) · header``
  at the start of a file (the dataset and the checkpoint); the header is a msgpack map.
- ``RecordFormat``: ``magic (4 bytes) · [u8 type] · u32 payload length · u32 crc32([type ·] payload) · payload``,
  appended one after another (dataset chunks have no type byte; segment-log frames do).

``scan_records`` walks a buffer of records and yields each one as a ``Record`` or, where a record does not
parse, a ``Damage`` that says where and why and where the next valid record starts (the magic doubles as a
sync marker: after damage the scan resynchronises on the next offset whose head and checksum are valid),
so a reader can refuse damage (the dataset) or skip just the damaged bytes (the replay log). Every problem
is reported with the file name and the byte offset (``FramingError``).
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import msgpack

from common.errors import Asrse3Error


class FramingError(Asrse3Error, ValueError):
    """A file whose framing does not parse; the message names the file and the byte offset."""


def require_file(path: str | Path, what: str, error: type[Exception] = FramingError) -> Path:
    """``path`` as a Path, or ``error`` saying that the ``what`` (e.g. "dataset") does not exist."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} '{path}' does not exist")
    return path


def fsync_dir(folder: Path) -> None:
    """Make a rename or a new file in ``folder`` durable (fsync the directory entry)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def replace_file(path: str | Path, *parts: bytes) -> None:
    """Write ``parts`` to ``path`` atomically and durably: a reader (or a crash) sees the old file or the new
    one, never a torn mix. The temporary file is per process, so two writers never share it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            for part in parts:
                f.write(part)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)


@dataclass(frozen=True)
class Preamble:
    """The file preamble of one format: ``what`` names the format in errors (e.g. "an expert dataset")."""

    magic: bytes
    version: int
    what: str

    _STRUCT = struct.Struct("<8sIII")

    @property
    def size(self) -> int:
        return self._STRUCT.size

    def pack(self, header: dict[str, Any]) -> bytes:
        """Preamble plus msgpack ``header``."""
        raw = msgpack.packb(header, use_bin_type=True)
        return self._STRUCT.pack(self.magic, self.version, len(raw), zlib.crc32(raw)) + raw

    def read(self, f: BinaryIO, path: Path) -> tuple[dict[str, Any], int]:
        """The header map of file ``f`` (named ``path``) and the offset just after it."""
        pre = f.read(self.size)
        if len(pre) < self.size:
            raise FramingError(f"'{path}' is not {self.what}: file too short ({len(pre)} bytes)")
        magic, version, length, crc = self._STRUCT.unpack(pre)
        if magic != self.magic:
            raise FramingError(f"'{path}' is not {self.what}: bad magic {magic!r}, expected {self.magic!r}")
        if version != self.version:
            raise FramingError(
                f"'{path}': unsupported format version {version} (this build reads {self.version})"
            )
        raw = f.read(length)
        if len(raw) < length:
            raise FramingError(
                f"'{path}' is truncated: header has {len(raw)} of {length} bytes (at byte {self.size})"
            )
        if zlib.crc32(raw) != crc:
            raise FramingError(f"'{path}': header checksum mismatch at byte {self.size} (corrupt file)")
        try:
            header = msgpack.unpackb(raw, raw=False)
        except Exception as exc:  # msgpack raises several unrelated types on garbage
            raise FramingError(f"'{path}': header at byte {self.size} does not decode ({exc!r})") from exc
        if not isinstance(header, dict):
            raise FramingError(f"'{path}': header at byte {self.size} is not a map")
        return header, self.size + length


@dataclass
class Record:
    """One intact record: its type (0 when the format has none), payload, and byte span."""

    offset: int
    end: int
    kind: int
    payload: bytes


@dataclass
class Damage:
    """Bytes ``offset``..``end`` that hold no valid record; ``torn`` when the buffer ends inside the record
    there and no valid record follows (a writer cut mid-record, not corruption)."""

    offset: int
    end: int
    problem: str
    torn: bool


@dataclass(frozen=True)
class RecordFormat:
    """The record framing of one format (see the module docstring)."""

    magic: bytes
    typed: bool
    kinds: tuple[int, ...] = (0,)
    max_length: int = 1 << 30

    @property
    def head(self) -> struct.Struct:
        return struct.Struct("<4sBII" if self.typed else "<4sII")

    def checksum(self, payload: bytes, kind: int) -> int:
        """crc32 of the type byte and the payload (typed formats), so a flipped type fails it too."""
        return zlib.crc32(payload, zlib.crc32(bytes([kind]))) if self.typed else zlib.crc32(payload)

    def pack(self, payload: bytes, kind: int = 0) -> bytes:
        """Head plus ``payload``."""
        fields = (kind,) if self.typed else ()
        head = self.head.pack(self.magic, *fields, len(payload), self.checksum(payload, kind))
        return head + bytes(payload)

    def parse(self, buf: memoryview, offset: int) -> Record | str:
        """The record at ``offset`` of ``buf``, or a description of why there is none."""
        head = self.head
        if len(buf) - offset < head.size:
            return f"truncated record head ({len(buf) - offset} of {head.size} bytes)"
        values = head.unpack_from(buf, offset)
        magic, kind, length, crc = values if self.typed else (values[0], 0, *values[1:])
        if magic != self.magic:
            return f"bad record magic {bytes(magic)!r}"
        if kind not in self.kinds or length > self.max_length:
            return f"bad record head (type {kind}, length {length})"
        start = offset + head.size
        if len(buf) - start < length:
            return f"truncated record ({len(buf) - start} of {length} payload bytes)"
        payload = bytes(buf[start : start + length])
        # typed records written before the type byte was checksummed carry crc32(payload): still read
        if crc != self.checksum(payload, kind) and not (self.typed and crc == zlib.crc32(payload)):
            return "checksum mismatch"
        return Record(offset, start + length, kind, payload)

    def resync(self, buf: memoryview, offset: int) -> Record | None:
        """The first intact record starting after ``offset``, found by its magic, or None."""
        data = buf.obj if hasattr(buf.obj, "find") else bytes(buf)
        pos = offset
        while True:
            pos = data.find(self.magic, pos + 1)
            if pos < 0:
                return None
            found = self.parse(buf, pos)
            if isinstance(found, Record):
                return found


def scan_records(buf: bytes | Any, start: int, fmt: RecordFormat) -> Iterator[Record | Damage]:
    """Every record of ``buf`` from ``start`` on, with a ``Damage`` for each stretch that holds none."""
    view = memoryview(buf)
    offset = start
    while offset < len(buf):
        found = fmt.parse(view, offset)
        if isinstance(found, str):
            nxt = fmt.resync(view, offset)
            end = nxt.offset if nxt is not None else len(buf)
            yield Damage(offset, end, found, torn=nxt is None and found.startswith("truncated"))
            if nxt is None:
                return
            found = nxt
        yield found
        offset = found.end

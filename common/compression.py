"""The one zstd helper: what asrse3 writes (single frames with their content size) and bounded reading.

Wire messages (level 1), segment-log records (level 1) and expert dataset chunks (level 3) are compressed
with ``compress``: one zstd frame whose header declares the decompressed size. ``decompress`` accepts only
that framing, so a hostile payload cannot make a reader allocate more than its caller allows:

- the data must start with the zstd frame magic and hold exactly one frame (no trailing bytes or frames);
- the header must declare the content size (a streamed frame without it is refused, never inflated);
- the declared size must not exceed ``max_size``, and the frame must inflate to exactly that size.

Every refusal raises ``CompressionError`` naming the problem; callers wrap it in their own error type.
"""

from __future__ import annotations

import zstandard

from common.errors import Asrse3Error

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


class CompressionError(Asrse3Error, ValueError):
    """Compressed data that asrse3 did not write or that would inflate past its allowed size."""


def is_compressed(data: bytes | bytearray | memoryview) -> bool:
    """True when ``data`` starts with the zstd frame magic."""
    return bytes(data[:4]) == ZSTD_MAGIC


def compress(data: bytes | bytearray | memoryview, level: int = 1) -> bytes:
    """One zstd frame of ``data`` with its content size in the header (what ``decompress`` accepts)."""
    return zstandard.ZstdCompressor(level=level, write_content_size=True).compress(data)


def decompress(data: bytes | bytearray | memoryview, max_size: int) -> bytes:
    """Inflate one asrse3 zstd frame of at most ``max_size`` bytes (see the module docstring)."""
    if not is_compressed(data):
        raise CompressionError("not a zstd frame (bad magic)")
    try:
        size = zstandard.frame_content_size(data)
    except zstandard.ZstdError as exc:
        raise CompressionError(f"corrupt zstd frame header: {exc}") from exc
    if size < 0:
        raise CompressionError(
            "zstd frame without a content size in its header (a streamed frame); only single frames that "
            "declare their size are accepted"
        )
    if size > max_size:
        raise CompressionError(f"zstd frame declares {size} bytes, more than the {max_size} allowed")
    try:
        out = zstandard.ZstdDecompressor().decompress(data, max_output_size=size, allow_extra_data=False)
    except zstandard.ZstdError as exc:
        raise CompressionError(f"corrupt zstd frame: {exc}") from exc
    if len(out) != size:
        raise CompressionError(f"zstd frame inflates to {len(out)} bytes, its header declares {size}")
    return out

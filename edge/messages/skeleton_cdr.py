"""``SkeletonFrame`` CDR written out by hand for the ingest thread, which reads one per input frame (~500 a
second with four people at 120 Hz) and writes one per filtered frame, holding Python's GIL while it does.
The joint names, the same in every frame of a cell, are compared as one block of bytes against the
configured names' encoding instead of being decoded string by string. The bytes are those of the rosbags
typestore (``tests/test_messages.py`` checks both ways, and that every truncation or corruption of a
payload is refused with a :class:`CdrError` and never read past).

Reading is bounded: every count and length is checked against the bytes left before anything is read or
allocated, strings must be NUL-terminated UTF-8, and at most CDR's padding (three bytes) may follow the
message. Both byte orders are read; little-endian is written (what ROS 2 nodes send on x86 and ARM).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

LE_HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation
_U32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_STAMP = {"<": struct.Struct("<iI"), ">": struct.Struct(">iI")}


class CdrError(ValueError):
    """Bytes that are not a well-formed CDR ``SkeletonFrame``; the message says where and why."""


class SkeletonFields(NamedTuple):
    sec: int
    nanosec: int
    frame_id: str
    track_id: str
    joint_names: list[str] | None  # None: exactly the names the reader was made for
    positions: np.ndarray  # float32 [n], native byte order (read-only view of the payload when it can be)
    valid: np.ndarray  # uint8 [n]
    variance: np.ndarray  # float32 [n]


def names_block(names) -> bytes:
    """The CDR of a ``string[]`` starting at a 4-aligned offset (as it does in a SkeletonFrame): its count,
    then each string's length, bytes, NUL and padding to the next string."""
    out = bytearray(struct.pack("<I", len(names)))
    for i, name in enumerate(names):
        raw = name.encode("utf-8") + b"\x00"
        out += struct.pack("<I", len(raw)) + raw
        if i + 1 < len(names):
            out += b"\x00" * (-len(out) % 4)
    return bytes(out)


class SkeletonReader:
    """Reads SkeletonFrame payloads; ``expected_names`` take the fast path (one comparison of bytes)."""

    def __init__(self, expected_names):
        self.expected = names_block(list(expected_names))

    def read(self, data: bytes) -> SkeletonFields:
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise CdrError(f"no CDR encapsulation header (first bytes {bytes(data[:4]).hex() or 'none'})")
        order = "<" if data[1] == 1 else ">"
        end = len(data)
        if end < 12:
            raise CdrError(f"header.stamp: 8 bytes needed at offset 4, {end - 4} left")
        sec, nanosec = _STAMP[order].unpack_from(data, 4)
        pos = 12
        frame_id, pos = _string(data, pos, order, "header.frame_id")
        track_id, pos = _string(data, pos, order, "track_id")
        pos += -pos % 4  # (offsets count from the encapsulation header's start: it is 4 bytes, so alignment holds)
        names = None
        if order == "<" and data[pos:pos + len(self.expected)] == self.expected:
            pos += len(self.expected)
        else:
            count, pos = _count(data, pos, order, "joint_names", 5)  # each string takes at least 5 bytes
            names = []
            for _ in range(count):
                pos += -pos % 4
                name, pos = _string(data, pos, order, "joint_names")
                names.append(name)
        positions, pos = _array(data, pos, order, "f4", "positions")
        valid, pos = _array(data, pos, order, "u1", "valid")
        variance, pos = _array(data, pos, order, "f4", "variance")
        if end - pos > 3:
            raise CdrError(f"SkeletonFrame: {end - pos} bytes after the end of the message")
        return SkeletonFields(sec, nanosec, frame_id, track_id, names, positions, valid, variance)


def _count(data: bytes, pos: int, order: str, what: str, item_bytes: int) -> tuple[int, int]:
    pos += -pos % 4
    if pos + 4 > len(data):
        raise CdrError(f"{what}: 4 bytes needed at offset {pos}, {max(len(data) - pos, 0)} left")
    (count,) = _U32[order].unpack_from(data, pos)
    pos += 4
    if count * item_bytes > len(data) - pos:
        raise CdrError(f"{what}: {count} items cannot fit in the {len(data) - pos} bytes left")
    return count, pos


def _string(data: bytes, pos: int, order: str, what: str) -> tuple[str, int]:
    n, pos = _count(data, pos, order, what, 1)
    if n < 1 or data[pos + n - 1] != 0:
        raise CdrError(f"{what}: string not NUL-terminated")
    try:
        return data[pos:pos + n - 1].decode("utf-8"), pos + n
    except UnicodeDecodeError as exc:
        raise CdrError(f"{what}: not UTF-8 ({exc.reason} at byte {exc.start})") from None


def _array(data: bytes, pos: int, order: str, dtype: str, what: str) -> tuple[np.ndarray, int]:
    size = 4 if dtype == "f4" else 1
    count, pos = _count(data, pos, order, what, size)
    pos += -pos % size
    if pos + count * size > len(data):
        raise CdrError(f"{what}: {count * size} bytes needed at offset {pos}, {len(data) - pos} left")
    values = np.frombuffer(data, order + dtype, count, pos)
    return (values if values.dtype.isnative else values.astype(dtype)), pos + count * size


def write(sec: int, nanosec: int, frame_id: str, track_id: str, block: bytes, positions: np.ndarray,
          valid: np.ndarray, variance: np.ndarray | None) -> bytes:
    """A little-endian SkeletonFrame; ``block``: :func:`names_block` of the joint names."""
    parts = [LE_HEADER, struct.pack("<iI", sec, nanosec)]
    pos = 8
    for text in (frame_id, track_id):
        raw = text.encode("utf-8") + b"\x00"
        pad = -pos % 4
        parts.append(b"\x00" * pad + struct.pack("<I", len(raw)) + raw)
        pos += pad + 4 + len(raw)
    pad = -pos % 4
    parts.append(b"\x00" * pad + block)
    pos += pad + len(block)
    for values, dtype in ((positions, "<f4"), (valid, "u1"), (variance, "<f4")):
        values = np.zeros(0, dtype) if values is None else np.ascontiguousarray(values, dtype).reshape(-1)
        pad = -pos % 4
        parts.append(b"\x00" * pad + struct.pack("<I", len(values)))
        pos += pad + 4  # a count is 4-aligned; then float32 items are too, and uint8 ones need none
        parts.append(values.tobytes())
        pos += values.nbytes
    return b"".join(parts)

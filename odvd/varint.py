"""Protobuf wire primitives as libcluon uses them: base-128 varints, zigzag, and skipping a field's value."""

from __future__ import annotations

from odvd.errors import EncodeError, FrameError

__all__ = ["read_uvarint", "skip_field", "uvarint", "zigzag", "zigzag_decode32"]

_ONE_BYTE = [bytes((i,)) for i in range(128)]


def uvarint(value: int) -> bytes:
    """Protobuf base-128 varint of a non-negative integer below 2**64."""
    if 0 <= value < 0x80:
        return _ONE_BYTE[value]
    if 0 < value < 0x4000:
        return bytes(((value & 0x7F) | 0x80, value >> 7))
    if 0 < value < 0x200000:
        return bytes(((value & 0x7F) | 0x80, ((value >> 7) & 0x7F) | 0x80, value >> 14))
    if value < 0 or value >= 1 << 64:
        raise EncodeError(f"varint value {value} is out of range [0, 2**64)")
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def zigzag(value: int) -> int:
    """Zigzag mapping of a signed 64-bit integer (0, -1, 1, -2 ... -> 0, 1, 2, 3 ...)."""
    return (value << 1) ^ (value >> 63)


def zigzag_decode32(v: int) -> int:
    """A zigzag varint read as libcluon reads an int32: truncated to 32 bits, then decoded."""
    v &= 0xFFFFFFFF
    return (v >> 1) ^ -(v & 1)


def read_uvarint(data: bytes | memoryview, pos: int, end: int) -> tuple[int, int]:
    """Decode a varint at ``pos``; returns (value, next position).  Raises FrameError if truncated or overlong."""
    result = 0
    shift = 0
    while True:
        if pos >= end:
            raise FrameError("truncated varint")
        b = data[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result & 0xFFFFFFFFFFFFFFFF, pos
        shift += 7
        if shift >= 70:
            raise FrameError("varint longer than 10 bytes")


def skip_field(data: bytes | memoryview, pos: int, end: int, wt: int) -> int:
    """Skip a field's value of wire type ``wt``; returns the position after it."""
    if wt == 0:
        return read_uvarint(data, pos, end)[1]
    if wt == 1:
        pos += 8
    elif wt == 5:
        pos += 4
    elif wt == 2:
        n, pos = read_uvarint(data, pos, end)
        pos += n
    else:
        raise FrameError(f"unsupported wire type {wt}")
    if pos > end:
        raise FrameError("truncated field")
    return pos

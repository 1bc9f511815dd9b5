"""Structure-aware mutations of valid samples, with a fixed seed: what the fuzz targets feed their decoders.

A sample is walked once as OD4 frames holding protobuf messages (nested length-delimited fields that parse
as messages are walked too); a mutation then edits one field and, unless it is meant to lie, rewrites the
lengths that enclose it (the fields' length varints and the frame's 24-bit header), so that the edit gets
past the framing and reaches the decoder behind it.  Besides the field edits (a repeated field, a dropped
field, a wrong wire type, an over-long or overflowing varint, a length that lies, text that is not UTF-8,
a huge unknown field), there are the blind ones: bit flips, byte values, truncation, insertion, deletion,
splicing two samples, and random bytes.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass

from odvd.errors import FrameError
from odvd.varint import read_uvarint, uvarint

__all__ = ["Field", "Mutator", "Sample", "walk_frames", "walk_message"]

_INTERESTING = (0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF)
#: varints a field's value is replaced with: 2**64 - 1, an 11-byte over-long one, a 10-byte zero, 2**32 - 1,
#: 2**32 (one over uint32), 2**63 (int64's sign bit), 0x80 (a narrow type's overflow)
_HOSTILE_VARINTS = (
    b"\xff" * 9 + b"\x01",
    b"\xff" * 10 + b"\x01",
    b"\x80" * 9 + b"\x00",
    b"\xff\xff\xff\xff\x0f",
    b"\x80\x80\x80\x80\x10",
    b"\x80" * 9 + b"\x01",
    b"\x80\x02",
)
_LENGTH_LIES = (0, 1, 127, 128, 65535, 2**31, 2**32 + 1, 2**63, 2**64 - 1)


@dataclass(frozen=True, slots=True)
class Field:
    """One protobuf field of a sample: where its tag, its value and (wire type 2) its length varint are, and
    the lengths that enclose it (("v", position) of a length varint, ("h", position) of an OD4 header)."""

    tag: int  # position of the tag
    value: int  # position of the value (of the length varint, for wire type 2)
    data: int  # position of the value's bytes (== value except for wire type 2)
    end: int  # position after the field
    wt: int
    parents: tuple[tuple[str, int], ...]


@dataclass(frozen=True, slots=True)
class Sample:
    data: bytes
    fields: tuple[Field, ...]


def walk_message(
    data: bytes, start: int, end: int, parents: tuple[tuple[str, int], ...], out: list[Field], depth: int = 0
) -> bool:
    """Append the fields of the message in ``data[start:end]`` (and of nested ones) to ``out``; False (and
    nothing appended) if those bytes do not parse as a message."""
    found: list[Field] = []
    pos = start
    try:
        while pos < end:
            tag = pos
            key, pos = read_uvarint(data, pos, end)
            wt = key & 7
            if key >> 3 == 0:
                return False
            if wt == 0:
                value = pos
                _, pos = read_uvarint(data, pos, end)
                found.append(Field(tag, value, value, pos, wt, parents))
            elif wt in (1, 5):
                value = pos
                pos += 8 if wt == 1 else 4
                if pos > end:
                    return False
                found.append(Field(tag, value, value, pos, wt, parents))
            elif wt == 2:
                value = pos
                n, pos = read_uvarint(data, pos, end)
                if pos + n > end:
                    return False
                f = Field(tag, value, pos, pos + n, wt, parents)
                found.append(f)
                if depth < 4 and n:
                    walk_message(data, pos, pos + n, (*parents, ("v", value)), found, depth + 1)
                pos += n
            else:
                return False
    except FrameError:
        return False
    out.extend(found)
    return True


def walk_frames(data: bytes) -> Sample:
    """The fields of every OD4 frame in ``data`` (frames back to back; bytes that are not a frame: none)."""
    out: list[Field] = []
    pos = 0
    while pos + 5 <= len(data) and data[pos] == 0x0D and data[pos + 1] == 0xA4:
        n = data[pos + 2] | (data[pos + 3] << 8) | (data[pos + 4] << 16)
        if pos + 5 + n > len(data):
            break
        walk_message(data, pos + 5, pos + 5 + n, (("h", pos),), out)
        pos += 5 + n
    return Sample(data, tuple(out))


def _resize(data: bytearray, parents: Sequence[tuple[str, int]], delta: int) -> None:
    """The enclosing lengths of an edit that changed the size by ``delta``, rewritten (innermost first)."""
    for kind, pos in reversed(parents):
        if delta == 0:
            return
        if kind == "h":
            n = data[pos + 2] | (data[pos + 3] << 8) | (data[pos + 4] << 16)
            n = max(0, min(n + delta, 0xFFFFFF))
            data[pos + 2 : pos + 5] = n.to_bytes(3, "little")
            return  # a frame header is outermost
        n, stop = read_uvarint(data, pos, len(data))
        new = uvarint(max(0, n + delta))
        data[pos:stop] = new
        delta += len(new) - (stop - pos)


class Mutator:
    """Mutations of samples, all drawn from one seeded generator (the same seed, the same inputs)."""

    FIELD_KINDS = ("repeat", "drop", "wire_type", "varint", "length_lie", "not_utf8", "value", "pad")
    BLIND_KINDS = ("bitflip", "byte", "truncate", "insert", "delete", "splice", "random")

    def __init__(self, seed: int, *, pad_every: int = 200, max_random: int = 300) -> None:
        self.rng = random.Random(seed)
        self.pad_every = pad_every  # one field edit in this many pads a field with a huge unknown field
        self.max_random = max_random

    def random_bytes(self, n: int) -> bytes:
        return self.rng.randbytes(n)

    def mutate(self, sample: Sample, others: Sequence[Sample] = ()) -> tuple[str, bytes]:
        """One mutation of ``sample``: (its kind, the bytes)."""
        rng = self.rng
        if sample.fields and rng.random() < 0.6:
            return self.field_edit(sample)
        return self.blind(sample.data, others)

    def field_edit(self, sample: Sample) -> tuple[str, bytes]:
        rng = self.rng
        f = rng.choice(sample.fields)
        data = bytearray(sample.data)
        if rng.randrange(self.pad_every) == 0:
            kind = "pad"
        else:
            kind = rng.choice(self.FIELD_KINDS[:-1])
        fix = rng.random() < 0.9  # else the enclosing lengths are left to lie
        if kind == "repeat":
            copy = data[f.tag : f.end]
            data[f.end : f.end] = copy
            delta = len(copy)
        elif kind == "drop":
            delta = -(f.end - f.tag)
            del data[f.tag : f.end]
        elif kind == "wire_type":
            data[f.tag] = (data[f.tag] & ~7) | rng.choice([w for w in range(8) if w != f.wt])
            delta = 0
        elif kind == "varint":
            if f.wt == 0:
                new = rng.choice(_HOSTILE_VARINTS)
                delta = len(new) - (f.end - f.value)
                data[f.value : f.end] = new
            else:  # an over-long tag: the same field number, padded with continuation bytes
                key, stop = read_uvarint(data, f.tag, len(data))
                pad = bytearray(uvarint(key))
                pad[-1] |= 0x80
                new = bytes(pad) + b"\x80" * rng.randrange(0, 8) + b"\x00"
                delta = len(new) - (stop - f.tag)
                data[f.tag : stop] = new
        elif kind == "length_lie":
            if f.wt == 2:
                n = f.end - f.data
                lie = rng.choice((n + 1, n - 1 if n else 1, n + rng.randrange(2, 300), rng.choice(_LENGTH_LIES)))
                new = uvarint(lie)
                delta = len(new) - (f.data - f.value)
                data[f.value : f.data] = new
            else:
                parents = f.parents
                kind_, pos = parents[-1] if parents else ("h", -1)
                if pos < 0:
                    return "length_lie", bytes(data)
                if kind_ == "h":
                    data[pos + 2 : pos + 5] = rng.randrange(1 << 24).to_bytes(3, "little")
                else:
                    _, stop = read_uvarint(data, pos, len(data))
                    data[pos:stop] = uvarint(rng.choice(_LENGTH_LIES))
                return "length_lie", bytes(data)
            fix = fix and rng.random() < 0.5
        elif kind == "not_utf8":
            if f.wt == 2 and f.end > f.data:
                i = rng.randrange(f.data, f.end)
                bad = rng.choice((b"\xff", b"\xc0\x80", b"\xed\xa0\x80", b"\xe2\x82", b"\xf4\x90\x80\x80"))
                data[i : i + 1] = bad
                delta = len(bad) - 1
            else:
                data[f.data : f.end] = rng.randbytes(f.end - f.data)
                delta = 0
        elif kind == "value":
            n = f.end - f.data
            data[f.data : f.end] = rng.randbytes(n)
            delta = 0
            if f.wt == 0 and n:
                data[f.end - 1] &= 0x7F  # still a varint of the same length
        else:  # pad: a huge unknown field inside this one (or after it, at the top level)
            # 65,330 / 65,345: a status frame of 65,480-65,500 bytes, which fits, whose NeighbourState does not
            # (issue 12, item 1); 65,440: a frame over the OD4 limit
            size = rng.choice((1000, 20_000, 65_000, 65_330, 65_345, 65_440))
            tag = uvarint((rng.randrange(900, 2000) << 3) | 2)
            blob = tag + uvarint(size) + bytes(size)
            at = f.end
            data[at:at] = blob
            delta = len(blob)
            parents = (*f.parents, ("v", f.value)) if f.wt == 2 and f.end > f.data else f.parents
            _resize(data, parents, delta)
            return kind, bytes(data)
        if fix and delta:
            _resize(data, f.parents, delta)
        return kind, bytes(data)

    def blind(self, data: bytes, others: Sequence[Sample] = ()) -> tuple[str, bytes]:
        rng = self.rng
        kind = rng.choice(self.BLIND_KINDS)
        b = bytearray(data)
        n = len(b)
        if kind == "random" or not n:
            return "random", rng.randbytes(rng.randrange(self.max_random + 1))
        if kind == "bitflip":
            for _ in range(rng.randrange(1, 5)):
                i = rng.randrange(n)
                b[i] ^= 1 << rng.randrange(8)
        elif kind == "byte":
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(n)] = rng.choice(_INTERESTING) if rng.random() < 0.5 else rng.randrange(256)
        elif kind == "truncate":
            del b[rng.randrange(n) :]
        elif kind == "insert":
            i = rng.randrange(n + 1)
            b[i:i] = rng.randbytes(rng.randrange(1, 17))
        elif kind == "delete":
            i = rng.randrange(n)
            del b[i : i + rng.randrange(1, 17)]
        else:  # splice: the head of this sample, the tail of another
            other = rng.choice(others).data if others else data
            b = b[: rng.randrange(n + 1)] + other[rng.randrange(len(other) + 1) :]
        return kind, bytes(b)

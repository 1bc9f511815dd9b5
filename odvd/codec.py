"""OD4 framing and the cluon.data.Envelope codec, byte-identical to libcluon.  I/O-free: bytes in, bytes out.

A frame is ``0x0D 0xA4 L0 L1 L2 <Envelope>`` with L the Envelope's length as 24-bit little-endian
(od4-wire.md §1).  The Envelope is encoded the way libcluon's ToProtoVisitor does it (§2): every field is
written, in declaration order, signed integers zigzag-encoded.  On decoding, a field that appears twice
keeps its first value (protobuf would keep the last one).
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator
from typing import Any, NamedTuple

from odvd.errors import EncodeError, FrameError
from odvd.pool import cluon_classes
from odvd.varint import read_uvarint, skip_field, uvarint, zigzag, zigzag_decode32

__all__ = [
    "HEADER_SIZE",
    "MAX_FRAME_OVERHEAD",
    "MAX_FRAME_SIZE",
    "Envelope",
    "TimeStamp",
    "canonical_payload",
    "decode_envelope",
    "decode_frame",
    "encode_envelope",
    "encode_frame",
    "frame_extent",
    "frame_payload",
    "frame_size",
    "iter_frames",
    "split_frames",
]

#: Largest frame libcluon sends or receives: 65535 - 20 (IP) - 8 (UDP) bytes, header included.
MAX_FRAME_SIZE = 65507
HEADER_SIZE = 5
#: The most bytes an Envelope's fields other than the payload take in a frame, header included: 5 + dataType
#: 6 + payload tag and length 4 + three TimeStamps 14 each + senderStamp 6.  A payload of at most
#: ``MAX_FRAME_SIZE - MAX_FRAME_OVERHEAD`` bytes fits a frame whatever the other (valid) fields hold.
MAX_FRAME_OVERHEAD = 63
_MAGIC0, _MAGIC1 = 0x0D, 0xA4

_ONE_BYTE = [bytes((i,)) for i in range(128)]
_HEADER_TAIL = struct.Struct("<I")  # bytes 1..4 of the header: 0xA4 then the 24-bit length


class TimeStamp(NamedTuple):
    """cluon.data.TimeStamp: whole seconds and microseconds since the Unix epoch (both int32 on the wire)."""

    seconds: int = 0
    microseconds: int = 0

    @classmethod
    def from_float(cls, t: float) -> TimeStamp:
        s = int(t // 1)
        us = int(round((t - s) * 1e6))
        if us >= 1_000_000:
            s, us = s + 1, us - 1_000_000
        return cls(s, us)

    @classmethod
    def from_micros(cls, us: int) -> TimeStamp:
        s, rem = divmod(int(us), 1_000_000)
        return cls(s, rem)

    @classmethod
    def now(cls) -> TimeStamp:
        return cls.from_micros(time.time_ns() // 1000)

    def to_float(self) -> float:
        return self.seconds + self.microseconds * 1e-6

    def to_micros(self) -> int:
        return self.seconds * 1_000_000 + self.microseconds

    def is_zero(self) -> bool:
        return self.seconds == 0 and self.microseconds == 0


_ZERO_TS = TimeStamp(0, 0)
_new_tuple = tuple.__new__


def _ts(seconds: int, microseconds: int) -> TimeStamp:
    """A TimeStamp without NamedTuple's Python-level __new__ (hot path of decoding)."""
    return _new_tuple(TimeStamp, (seconds, microseconds))


class Envelope:
    """cluon.data.Envelope: a message id, its encoded payload, three timestamps and the sender stamp.

    A decoded Envelope turns its timestamps into :class:`TimeStamp` values only when they are read.
    """

    __slots__ = ("data_type", "payload", "sender_stamp", "_sent", "_received", "_sample", "_pb", "_raw", "_spans")

    def __init__(
        self,
        data_type: int,
        payload: bytes = b"",
        sent: TimeStamp = _ZERO_TS,
        received: TimeStamp = _ZERO_TS,
        sample: TimeStamp = _ZERO_TS,
        sender_stamp: int = 0,
    ) -> None:
        self.data_type = data_type
        self.payload = payload
        self.sender_stamp = sender_stamp
        self._sent: TimeStamp | None = sent
        self._received: TimeStamp | None = received
        self._sample: TimeStamp | None = sample
        self._pb: Any = None
        self._raw: bytes | None = None  # a frame checked to be libcluon's layout (see MessageSet.decode_frame)
        self._spans: tuple[tuple[int, int], ...] = ()  # where in _raw its sent, received and sample bodies are

    def _unpack(self) -> None:
        """Fill in the timestamps not read yet, from the protobuf parse or from the checked frame bytes."""
        pb = self._pb
        if pb is not None:
            stamps = [pb.sent, pb.received, pb.sampleTimeStamp]
            values = [_ts(t.seconds, t.microseconds) for t in stamps]
        else:
            raw = self._raw
            assert raw is not None, "an Envelope has its timestamps, a protobuf parse or checked frame bytes"
            values = [_decode_timestamp(raw, a, b) for a, b in self._spans]
        if self._sent is None:
            self._sent = values[0]
        if self._received is None:
            self._received = values[1]
        if self._sample is None:
            self._sample = values[2]

    @property
    def sent(self) -> TimeStamp:
        ts = self._sent
        if ts is None:
            self._unpack()
            ts = self._sent
            assert ts is not None
        return ts

    @sent.setter
    def sent(self, value: TimeStamp) -> None:
        self._sent = value

    @property
    def received(self) -> TimeStamp:
        ts = self._received
        if ts is None:
            self._unpack()
            ts = self._received
            assert ts is not None
        return ts

    @received.setter
    def received(self, value: TimeStamp) -> None:
        self._received = value

    @property
    def sample(self) -> TimeStamp:
        ts = self._sample
        if ts is None:
            self._unpack()
            ts = self._sample
            assert ts is not None
        return ts

    @sample.setter
    def sample(self, value: TimeStamp) -> None:
        self._sample = value

    def _key(self) -> tuple[int, bytes, TimeStamp, TimeStamp, TimeStamp, int]:
        return (self.data_type, self.payload, self.sent, self.received, self.sample, self.sender_stamp)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Envelope):
            return NotImplemented
        return self._key() == other._key()

    __hash__ = None  # type: ignore[assignment]  # mutable, like the dataclass it replaces

    def __repr__(self) -> str:
        return (
            f"Envelope(data_type={self.data_type}, payload={self.payload!r}, sent={self.sent}, "
            f"received={self.received}, sample={self.sample}, sender_stamp={self.sender_stamp})"
        )


def _lazy_envelope(pb: Any, data_type: int, payload: bytes, sender_stamp: int) -> Envelope:
    env = _new_object(Envelope)
    env.data_type = data_type
    env.payload = payload
    env.sender_stamp = sender_stamp
    env._sent = env._received = env._sample = None
    env._pb = pb
    env._raw = None
    return env


def _raw_envelope(
    data: bytes, spans: tuple[tuple[int, int], ...], data_type: int, payload: bytes, sender_stamp: int
) -> Envelope:
    """An Envelope of a frame whose layout has been checked to be libcluon's, its timestamps read when used."""
    env = _new_object(Envelope)
    env.data_type = data_type
    env.payload = payload
    env.sender_stamp = sender_stamp
    env._sent = env._received = env._sample = env._pb = None
    env._raw = data
    env._spans = spans
    return env


def _sent_envelope(data_type: int, payload: bytes, sent: TimeStamp, sample: TimeStamp, sender_stamp: int) -> Envelope:
    """``Envelope(data_type, payload, sent, TimeStamp(0, 0), sample, sender_stamp)`` for a send's hot path."""
    env = _new_object(Envelope)
    env.data_type = data_type
    env.payload = payload
    env.sender_stamp = sender_stamp
    env._sent = sent
    env._received = _ZERO_TS
    env._sample = sample
    env._pb = env._raw = None
    return env


_new_object = object.__new__


_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


_SECONDS_CACHE: dict[int, bytes] = {}  # zigzag varint of recent whole seconds: they change once a second


def _timestamp_bytes(ts: TimeStamp) -> bytes:
    s, us = ts
    if s == 0 and us == 0:
        return b"\x04\x08\x00\x10\x00"
    sec = _SECONDS_CACHE.get(s)
    if sec is None:
        if not _INT32_MIN <= s <= _INT32_MAX:
            raise EncodeError(f"timestamp {ts} does not fit int32 seconds/microseconds")
        if len(_SECONDS_CACHE) > 64:
            _SECONDS_CACHE.clear()
        sec = _SECONDS_CACHE[s] = b"\x08" + uvarint(zigzag(s))
    if not _INT32_MIN <= us <= _INT32_MAX:
        raise EncodeError(f"timestamp {ts} does not fit int32 seconds/microseconds")
    inner = sec + b"\x10" + uvarint((us << 1) ^ (us >> 63))  # zigzag, inlined: this runs for every frame
    return _ONE_BYTE[len(inner)] + inner  # at most 12 bytes


_HEAD_CACHE: dict[int, bytes] = {}  # field 1 (dataType, zigzag) and the tag of field 2, per dataType


def _head_bytes(data_type: int) -> bytes:
    if not _INT32_MIN <= data_type <= _INT32_MAX:
        raise EncodeError(f"dataType {data_type} does not fit int32")
    if len(_HEAD_CACHE) > 1024:
        _HEAD_CACHE.clear()
    head = _HEAD_CACHE[data_type] = b"\x08" + uvarint(zigzag(data_type)) + b"\x12"
    return head


def _envelope_bytes(
    data_type: int, payload: bytes, sent: TimeStamp, received: TimeStamp, sample: TimeStamp, sender_stamp: int
) -> bytes:
    head = _HEAD_CACHE.get(data_type) or _head_bytes(data_type)
    if not 0 <= sender_stamp <= 0xFFFFFFFF:
        raise EncodeError(f"senderStamp {sender_stamp} does not fit uint32")
    tsb = _timestamp_bytes
    return b"".join(
        (
            head,
            uvarint(len(payload)),
            payload,
            b"\x1a",
            tsb(sent),
            b'"',
            tsb(received),
            b"*",
            tsb(sample),
            b"0",
            uvarint(sender_stamp),
        )
    )


# --- the fast encoder ----------------------------------------------------------------------------------
# The same bytes as _envelope_bytes + frame_bytes (the general encoder above, which the tests hold it to),
# built from cached pieces: the dataType field, the senderStamp field and the seconds of a timestamp change
# seldom, so only the microseconds and the lengths are encoded per frame, and the frame is one join.

_FRAME_HEAD = struct.Struct("<BI")  # 0x0D, then 0xA4 and the 24-bit length: the whole 5-byte header
_US_ONE = [bytes((0x10, i)) for i in range(128)]  # field 2 of a TimeStamp, zigzag microseconds below 64
_RECEIVED_ZERO = b'"\x04\x08\x00\x10\x00*'  # field 4 = {0, 0}, as every sender writes it, and field 5's tag
_ZERO_PARTS = (b"\x04\x08\x00", b"\x10\x00")
_SEC_PREFIXES: dict[int, tuple[bytes, ...]] = {}  # seconds -> (length byte + field 1) for each field-2 size
_STAMP_CACHE: dict[int, bytes] = {}  # senderStamp -> field 6


def _seconds_prefixes(s: int) -> tuple[bytes, ...]:
    if not _INT32_MIN <= s <= _INT32_MAX:
        raise EncodeError(f"timestamp seconds {s} do not fit int32")
    if len(_SEC_PREFIXES) > 64:
        _SEC_PREFIXES.clear()
    sec = b"\x08" + uvarint(zigzag(s))
    pre = _SEC_PREFIXES[s] = tuple(_ONE_BYTE[len(sec) + k] + sec for k in range(7))  # field 2 takes 2..6 bytes
    return pre


def _stamp_bytes(stamp: int) -> bytes:
    if not 0 <= stamp <= 0xFFFFFFFF:
        raise EncodeError(f"senderStamp {stamp} does not fit uint32")
    if len(_STAMP_CACHE) > 1024:
        _STAMP_CACHE.clear()
    out = _STAMP_CACHE[stamp] = b"0" + uvarint(stamp)
    return out


def _us_bytes(us: int) -> bytes:
    """Field 2 of a TimeStamp (tag and zigzag varint of the microseconds)."""
    if 0 <= us < 1_000_000:  # zigzag of a non-negative value is 2 * value, below 2**21: at most 3 bytes
        zz = us << 1
        if zz < 0x80:
            return _US_ONE[zz]
        if zz < 0x4000:
            return bytes((0x10, zz & 0x7F | 0x80, zz >> 7))
        return bytes((0x10, zz & 0x7F | 0x80, zz >> 7 & 0x7F | 0x80, zz >> 14))
    if not _INT32_MIN <= us <= _INT32_MAX:
        raise EncodeError(f"timestamp microseconds {us} do not fit int32")
    return b"\x10" + uvarint(zigzag(us))


def _ts_parts(ts: TimeStamp) -> tuple[bytes, bytes]:
    """A TimeStamp's length-delimited value in two pieces: (length byte + field 1, field 2)."""
    s, us = ts
    if s == 0 and us == 0:
        return _ZERO_PARTS
    u = _us_bytes(us)
    return (_SEC_PREFIXES.get(s) or _seconds_prefixes(s))[len(u)], u


def _frame(
    data_type: int, payload: bytes, sent: TimeStamp, received: TimeStamp, sample: TimeStamp, sender_stamp: int
) -> bytes:
    """One OD4 frame: the bytes of ``frame_bytes(_envelope_bytes(...))``, and the same EncodeErrors."""
    head = _HEAD_CACHE.get(data_type) or _head_bytes(data_type)
    sp, su = _ts_parts(sent)
    mp, mu = (sp, su) if sample is sent else _ts_parts(sample)
    stamp = _STAMP_CACHE.get(sender_stamp) or _stamp_bytes(sender_stamp)
    n = len(payload)
    plen = _ONE_BYTE[n] if n < 0x80 else uvarint(n)
    size = len(head) + len(plen) + n + len(sp) + len(su) + len(mp) + len(mu) + len(stamp)
    if received[0] == 0 and received[1] == 0:
        size += 8
        return b"".join(
            (
                _frame_header(size),
                head,
                plen,
                payload,
                b"\x1a",
                sp,
                su,
                _RECEIVED_ZERO,
                mp,
                mu,
                stamp,
            )
        )
    rp, ru = _ts_parts(received)
    size += 3 + len(rp) + len(ru)
    return b"".join((_frame_header(size), head, plen, payload, b"\x1a", sp, su, b'"', rp, ru, b"*", mp, mu, stamp))


def _frame_header(size: int) -> bytes:
    if size + HEADER_SIZE > MAX_FRAME_SIZE:
        raise EncodeError(f"frame of {size + HEADER_SIZE} bytes is over the OD4 limit of {MAX_FRAME_SIZE}")
    return _FRAME_HEAD.pack(0x0D, (size << 8) | 0xA4)


def frame_now(data_type: int, payload: bytes, sender_stamp: int, sample: TimeStamp | None) -> tuple[bytes, Envelope]:
    """The frame ``od4.send(msg, sample, stamp)`` sends, and its Envelope: sent = now, received = {0, 0},
    sample = sent if it is None or zero.  Raises EncodeError like :func:`frame_payload`."""
    s, us = divmod(time.time_ns() // 1000, 1_000_000)
    sent: TimeStamp = _new_tuple(TimeStamp, (s, us))
    if sample is not None and (sample[0] != 0 or sample[1] != 0):
        return _frame(data_type, payload, sent, _ZERO_TS, sample, sender_stamp), _sent_envelope(
            data_type, payload, sent, sample, sender_stamp
        )
    # sample = sent: the one timestamp written twice, inlined (this is every send's hot path)
    zz = us << 1  # 0 <= us < 10**6
    if zz < 0x80:
        u = _US_ONE[zz]
    elif zz < 0x4000:
        u = bytes((0x10, zz & 0x7F | 0x80, zz >> 7))
    else:
        u = bytes((0x10, zz & 0x7F | 0x80, zz >> 7 & 0x7F | 0x80, zz >> 14))
    sp = (_SEC_PREFIXES.get(s) or _seconds_prefixes(s))[len(u)]
    head = _HEAD_CACHE.get(data_type) or _head_bytes(data_type)
    stamp = _STAMP_CACHE.get(sender_stamp) or _stamp_bytes(sender_stamp)
    n = len(payload)
    plen = _ONE_BYTE[n] if n < 0x80 else uvarint(n)
    size = len(head) + len(plen) + n + 2 * (len(sp) + len(u)) + len(stamp) + 8
    if size + HEADER_SIZE > MAX_FRAME_SIZE:
        raise EncodeError(f"frame of {size + HEADER_SIZE} bytes is over the OD4 limit of {MAX_FRAME_SIZE}")
    frame = b"".join(
        (_FRAME_HEAD.pack(0x0D, (size << 8) | 0xA4), head, plen, payload, b"\x1a", sp, u, _RECEIVED_ZERO, sp, u, stamp)
    )
    env = _new_object(Envelope)
    env.data_type = data_type
    env.payload = payload
    env.sender_stamp = sender_stamp
    env._sent = env._sample = sent
    env._received = _ZERO_TS
    env._pb = env._raw = None
    return frame, env


def encode_envelope(env: Envelope) -> bytes:
    """The Envelope's bytes as libcluon writes them (no frame header)."""
    return _envelope_bytes(env.data_type, env.payload, env.sent, env.received, env.sample, env.sender_stamp)


def frame_payload(
    data_type: int,
    payload: bytes,
    *,
    sender_stamp: int = 0,
    sent: TimeStamp = _ZERO_TS,
    received: TimeStamp = _ZERO_TS,
    sample: TimeStamp = _ZERO_TS,
) -> bytes:
    """One OD4 frame carrying an already encoded payload, as libcluon writes it (the fast path: no Envelope
    object).  Raises EncodeError for values that do not fit, or a frame over 65507 bytes."""
    return _frame(data_type, payload, sent, received, sample, sender_stamp)


def frame_bytes(envelope_bytes: bytes) -> bytes:
    """Prefix encoded Envelope bytes with the 5-byte OD4 header.  Raises EncodeError above 65507 bytes."""
    n = len(envelope_bytes)
    if n + HEADER_SIZE > MAX_FRAME_SIZE:
        raise EncodeError(f"frame of {n + HEADER_SIZE} bytes is over the OD4 limit of {MAX_FRAME_SIZE}")
    return b"\x0d" + _HEADER_TAIL.pack((n << 8) | 0xA4) + envelope_bytes


def encode_frame(env: Envelope) -> bytes:
    """One OD4 frame (header + Envelope), exactly as libcluon puts it in a datagram or a .rec file."""
    return _frame(env.data_type, env.payload, env.sent, env.received, env.sample, env.sender_stamp)


def _uvarint_size(value: int) -> int:
    return 1 if value < 0x80 else (value.bit_length() + 6) // 7


def frame_size(env: Envelope) -> int:
    """``len(encode_frame(env))`` without building the frame: raises EncodeError exactly where
    :func:`encode_frame` would (a value that does not fit its field, a frame over 65507 bytes).  For code that
    hands Envelopes to a sender and must know now that they can be sent."""
    head = _HEAD_CACHE.get(env.data_type) or _head_bytes(env.data_type)
    stamp = env.sender_stamp
    if not 0 <= stamp <= 0xFFFFFFFF:
        raise EncodeError(f"senderStamp {stamp} does not fit uint32")
    tsb = _timestamp_bytes
    n = len(env.payload)
    size = (
        HEADER_SIZE
        + len(head)
        + _uvarint_size(n)
        + n
        + 4  # the tags of fields 3, 4, 5 and 6
        + len(tsb(env.sent))
        + len(tsb(env.received))
        + len(tsb(env.sample))
        + _uvarint_size(stamp)
    )
    if size > MAX_FRAME_SIZE:
        raise EncodeError(f"frame of {size} bytes is over the OD4 limit of {MAX_FRAME_SIZE}")
    return size


def _frame_length(data: bytes | memoryview, pos: int) -> int:
    avail = len(data) - pos
    if avail < HEADER_SIZE:
        raise FrameError(f"truncated OD4 header: {avail} of {HEADER_SIZE} bytes")
    if data[pos] != _MAGIC0 or data[pos + 1] != _MAGIC1:
        raise FrameError(f"bad OD4 magic 0x{data[pos]:02x}{data[pos + 1]:02x}, expected 0x0da4")
    length = data[pos + 2] | (data[pos + 3] << 8) | (data[pos + 4] << 16)
    if length + HEADER_SIZE > MAX_FRAME_SIZE:
        raise FrameError(f"frame length {length + HEADER_SIZE} is over the OD4 limit of {MAX_FRAME_SIZE}")
    if avail - HEADER_SIZE < length:
        raise FrameError(f"truncated OD4 frame: {avail - HEADER_SIZE} of {length} Envelope bytes")
    return length


def frame_extent(data: bytes | bytearray | memoryview, pos: int = 0) -> int | None:
    """Size (header included) of the frame at ``pos``, or None if ``data`` ends before the frame does.

    For readers of a byte stream (a .rec file read in chunks): raises FrameError for a bad magic or a
    frame over the OD4 limit as soon as the header shows it.
    """
    avail = len(data) - pos
    if avail >= 1 and data[pos] != _MAGIC0 or avail >= 2 and data[pos + 1] != _MAGIC1:
        raise FrameError(f"bad OD4 magic {bytes(data[pos : pos + 2]).hex()}, expected 0da4")
    if avail < HEADER_SIZE:
        return None
    size = HEADER_SIZE + (data[pos + 2] | (data[pos + 3] << 8) | (data[pos + 4] << 16))
    if size > MAX_FRAME_SIZE:
        raise FrameError(f"frame length {size} is over the OD4 limit of {MAX_FRAME_SIZE}")
    return size if avail >= size else None


def is_frame(data: bytes | bytearray | memoryview) -> bool:
    """True if ``data`` is exactly one OD4 frame by its header: the magic, and a length (within the OD4 limit)
    that ends it at the end of ``data``.  ``frame_extent(data) == len(data)`` without raising; for readers
    of whole messages (a datagram, a WebSocket message) on their hot path."""
    n = len(data)
    return (
        n >= HEADER_SIZE
        and data[0] == _MAGIC0
        and data[1] == _MAGIC1
        and HEADER_SIZE + (data[2] | (data[3] << 8) | (data[4] << 16)) == n
        and n <= MAX_FRAME_SIZE
    )


def canonical_payload(data: bytes) -> tuple[int, int, int, int] | None:
    """``(dataType, payload start, payload end, frame end)`` of a frame at the start of ``data`` that opens as
    libcluon writes one (field 1, then field 2), or None for any other layout or a buffer cut short.

    A shortcut for parsers only: the caller must still check the rest of the frame.
    """
    n = len(data)
    if n <= 9 or data[0] != _MAGIC0 or data[1] != _MAGIC1 or data[5] != 0x08:
        return None
    end = HEADER_SIZE + (data[2] | (data[3] << 8) | (data[4] << 16))
    b = data[6]
    if b < 0x80:
        zz, pos = b, 7
    elif data[7] < 0x80:
        zz, pos = (b & 0x7F) | (data[7] << 7), 8
    else:
        return None
    if end > n or pos >= end or data[pos] != 0x12:
        return None
    try:
        plen, at = read_uvarint(data, pos + 1, end)
    except FrameError:
        return None
    if at + plen > end:
        return None
    return (zz >> 1) ^ -(zz & 1), at, at + plen, end


#: How a TimeStamp's value is laid out for a given length byte, in the frames the fast path of
#: MessageSet.decode_frame takes: (bytes of field 1, bytes of field 2).  {0, 0} is 4 bytes; any time since
#: 1974 has 5-byte seconds.  Any other layout takes the general path.
_TS_LAYOUT = {4: (1, 1)} | {n: (5, n - 7) for n in range(8, 13)}


def _varint_check(n: int) -> tuple[bytes, bytes]:
    """(mask, expected) of the bytes of an n-byte varint: the continuation bit set on all but the last."""
    return b"\x80" * n, b"\x80" * (n - 1) + b"\x00"


def canonical_tail(data: bytes, pos: int, end: int) -> tuple[bytes, bytes, tuple[tuple[int, int], ...], int] | None:
    """The check of the Envelope fields after the payload (sent, received, sample, senderStamp), for a frame
    whose bytes ``pos:end`` are laid out as libcluon writes them with ``received`` = {0, 0}, or None.

    Returns ``(mask, expected, spans, n)``: every frame whose bytes there give ``byte & mask == expected``
    has these fields in this order, each once, with these lengths (so its parse is libcluon's, and the
    timestamps can be read later from ``spans``, the value bytes of the three TimeStamps); n is the size
    of the senderStamp varint, which ends the frame.
    """
    try:
        l1 = data[pos + 1]
        r = pos + 2 + l1
        l3 = data[r + 7]
        q = r + 8 + l3
        if data[pos] != 0x1A or data[r : r + 7] != _RECEIVED_ZERO or data[q] != 0x30:
            return None
    except IndexError:
        return None
    n = end - q - 1
    sent, sample = _TS_LAYOUT.get(l1), _TS_LAYOUT.get(l3)
    if sent is None or sample is None or not 1 <= n <= 5:
        return None
    mask, want = bytearray(), bytearray()

    def exact(b: bytes) -> None:
        mask.extend(b"\xff" * len(b))
        want.extend(b)

    def varint(k: int) -> None:
        m, w = _varint_check(k)
        mask.extend(m)
        want.extend(w)

    for tag, (a, b) in ((b"\x1a", sent), (_RECEIVED_ZERO, sample)):
        exact(tag + bytes((2 + a + b,)) + b"\x08")
        varint(a)
        exact(b"\x10")
        varint(b)
    exact(b"0")
    varint(n)
    spans = ((pos + 2, r), (r + 2, r + 6), (r + 8, q))
    return bytes(mask), bytes(want), spans, n


def decode_frame(data: bytes | memoryview) -> Envelope:
    """Decode the first OD4 frame in ``data`` (bytes after it are ignored, as libcluon does for datagrams)."""
    length = _frame_length(data, 0)
    return decode_envelope(bytes(data[HEADER_SIZE : HEADER_SIZE + length]))


def iter_frames(data: bytes | memoryview) -> Iterator[Envelope]:
    """Decode every frame of a buffer holding frames back to back (.rec content, a WebSocket message).

    Raises FrameError at the first frame that is bad or cut short; the frames before it have been yielded.
    """
    pos, end = 0, len(data)
    while pos < end:
        length = _frame_length(data, pos)
        start = pos + HEADER_SIZE
        yield decode_envelope(bytes(data[start : start + length]))
        pos = start + length


def split_frames(data: bytes | memoryview) -> Iterator[tuple[int, int]]:
    """(start, end) of each frame's Envelope bytes in ``data``; raises FrameError like :func:`iter_frames`."""
    pos, end = 0, len(data)
    while pos < end:
        length = _frame_length(data, pos)
        start = pos + HEADER_SIZE
        yield start, start + length
        pos = start + length


# --- Envelope decoding -------------------------------------------------------------------------------
# Fast path: protobuf's C parser on the proto2 form of the Envelope (sint32 dataType, uint32 senderStamp).
# It is exact when the input has no repeated field: then the canonical size of what it parsed equals the
# input size.  Otherwise (a repeated field, an over-long varint) the first-wins decoder below decides.


_ENV_CLS: Any = None


def decode_envelope(data: bytes) -> Envelope:
    """Decode Envelope bytes (no header).  Raises FrameError on malformed input, never anything else."""
    global _ENV_CLS
    cls = _ENV_CLS
    if cls is None:
        cls = _ENV_CLS = cluon_classes()["cluon.data.Envelope"].message
    try:
        e = cls.FromString(data)
    except Exception as exc:  # google.protobuf.message.DecodeError and friends
        raise FrameError(f"malformed Envelope: {exc}") from exc
    if e.ByteSize() == len(data):
        return _lazy_envelope(e, e.dataType, e.serializedData, e.senderStamp)
    return _decode_envelope_first_wins(data)


def _decode_timestamp(data: bytes, pos: int, end: int) -> TimeStamp:
    seen: dict[int, int] = {}
    while pos < end:
        key, pos = read_uvarint(data, pos, end)
        fid, wt = key >> 3, key & 7
        if wt == 0:
            v, pos = read_uvarint(data, pos, end)
            if fid in (1, 2) and fid not in seen:
                seen[fid] = zigzag_decode32(v)
        else:
            pos = skip_field(data, pos, end, wt)
    return TimeStamp(seen.get(1, 0), seen.get(2, 0))


def _decode_envelope_first_wins(data: bytes) -> Envelope:
    end = len(data)
    pos = 0
    seen: set[int] = set()
    data_type = sender_stamp = 0
    payload = b""
    stamps = [_ZERO_TS, _ZERO_TS, _ZERO_TS]  # sent, received, sample (fields 3, 4, 5)
    while pos < end:
        key, pos = read_uvarint(data, pos, end)
        fid, wt = key >> 3, key & 7
        if fid == 0:
            raise FrameError("field number 0")
        if wt == 0 and fid in (1, 6):
            v, pos = read_uvarint(data, pos, end)
            if fid not in seen:
                seen.add(fid)
                if fid == 1:
                    data_type = zigzag_decode32(v)
                else:
                    sender_stamp = v & 0xFFFFFFFF
        elif wt == 2 and fid in (2, 3, 4, 5):
            n, pos = read_uvarint(data, pos, end)
            if pos + n > end:
                raise FrameError("truncated Envelope field")
            if fid not in seen:
                seen.add(fid)
                if fid == 2:
                    payload = bytes(data[pos : pos + n])
                else:
                    stamps[fid - 3] = _decode_timestamp(data, pos, pos + n)
            pos += n
        else:
            pos = skip_field(data, pos, end, wt)
    return Envelope(data_type, payload, stamps[0], stamps[1], stamps[2], sender_stamp)

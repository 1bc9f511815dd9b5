"""A relay's fast path for one message type: a frame read in one protobuf parse, written back in one.

What a relay does with the frames it forwards (Hermes with every vehicle's status, 20 times a second from
each): decode the Envelope and its payload, check them, and re-encode them with its own senderStamp and
received time.  :meth:`odvd.messages.MessageSet.decode_frame` and :meth:`~odvd.messages.MessageSet.reframe`
do that for any frame, through an :class:`~odvd.codec.Envelope` and several checks of the layout.  For the
common case, a frame that is the complete encoding of the one expected type, :class:`FrameRelay` does the
same work with no Python object but protobuf's own:

* :meth:`FrameRelay.parse` returns the parsed frame (a handle: the Envelope protobuf message whose
  ``serializedData`` is the decoded payload) only when that parse is exactly what libcluon would decode and
  what the general path would return: the frame header matches the datagram, the dataType is this one,
  every field is present once (``IsInitialized`` and ``ByteSize`` equal to the length, so no field twice and
  no over-long varint), the narrow integers fit their ODVD types, and strings are UTF-8.  A relay may add
  ranges of its own (fields of the payload and of the Envelope), checked in the same pass.  Anything else
  gives None, and the caller takes the general path, which decides as it always has.
* :meth:`FrameRelay.reframe` writes the handle back as libcluon writes it (every field, in order, unknown
  ones gone), with a new senderStamp and received time: the bytes :meth:`MessageSet.reframe` writes.

A test checks both against the general path, frame for frame, on valid and on mutated frames.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Collection, Mapping
from typing import Any

from odvd.codec import HEADER_SIZE, frame_bytes, is_frame
from odvd.errors import EncodeError
from odvd.messages import MessageSet

__all__ = ["FrameRelay", "range_check"]

Ranges = Mapping[str, tuple[float, float]]


def range_check(ranges: Ranges, *, strings: Collection[str] = (), what: str = "ranges") -> Callable[[Any], bool]:
    """``ok(obj)``, compiled to one expression: every attribute named in ``ranges`` (dotted paths allowed) in
    its closed range, and every one named in ``strings`` a str whose length is in its range.  The values
    are read in one C call (``attrgetter``), so a check of 20 fields costs about a microsecond."""
    names = list(ranges)
    if not names:
        return lambda obj: True
    terms = []
    for i, name in enumerate(names):
        lo, hi = ranges[name]
        if name in strings:
            terms.append(f"_{i}.__class__ is str and {lo!r} <= len(_{i}) <= {hi!r}")
        else:
            terms.append(f"{lo!r} <= _{i} <= {hi!r}")
    ns: dict[str, Any] = {"_get": operator.attrgetter(*names)}
    unpack = ", ".join(f"_{i}" for i in range(len(names))) + ("," if len(names) > 1 else "")  # one: not a tuple
    src = f"def ok(m):\n    {unpack} = _get(m)\n    return " + " and ".join(f"({t})" for t in terms) + "\n"
    exec(compile(src, f"<range check {what}>", "exec"), ns)
    fn: Callable[[Any], bool] = ns["ok"]
    return fn


_UINT32_MAX = 0xFFFFFFFF
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


class FrameRelay:
    """The fast path of :mod:`odvd.relay` for message type ``name`` of ``ms`` (a type protobuf writes as
    libcluon does: fields in id order, no ``char``; ValueError otherwise).

    ``ranges`` (payload fields; those in ``strings`` by length) and ``envelope_ranges`` (Envelope fields,
    dotted: ``"sent.seconds"``) are the relay's own rules: a frame outside them is not parsed here either."""

    __slots__ = ("data_type", "_from_string", "_check", "_check_envelope", "_nested_in_range")

    def __init__(
        self,
        ms: MessageSet,
        name: str,
        *,
        ranges: Ranges | None = None,
        strings: Collection[str] = (),
        envelope_ranges: Ranges | None = None,
    ) -> None:
        codec = ms._codec(name)  # the message set's own compiled parts: same package
        if not codec.native:
            raise ValueError(f"{name}: protobuf does not write this type as libcluon does, there is no fast path")
        self.data_type = ms.id_of(name)
        self._from_string = codec.framed.FromString
        # one pass for every range: the narrow integers' types, narrowed further by the relay's own ranges
        own = dict(ranges or {})
        for field, lo, hi in codec.narrow:
            if field in own:
                own_lo, own_hi = own[field]
                own[field] = (max(lo, own_lo), min(hi, own_hi))
            else:
                own[field] = (lo, hi)
        self._check = range_check(own, strings=strings, what=name)
        self._check_envelope = range_check(envelope_ranges or {}, what=f"the Envelope of {name}")
        # narrow integers inside nested messages keep the message set's own check
        self._nested_in_range = codec.in_range if codec.nested else None

    def parse(self, frame: bytes) -> Any | None:
        """The parsed frame (see the module's doc), or None where the general path must decide."""
        n = len(frame) - HEADER_SIZE
        if n <= 0 or not is_frame(frame):
            return None
        try:
            e = self._from_string(frame[HEADER_SIZE:])
        except Exception:  # protobuf refused it (DecodeError, a string that is not UTF-8): the general path says why
            return None
        if e.dataType != self.data_type or e.ByteSize() != n or not e.IsInitialized():
            return None
        has = e.HasField
        # a nested field left out (a mutated tag can hide one as an unknown field of the same length): the
        # general path fills in its defaults and writes them, protobuf would leave it out
        if not (has("serializedData") and has("sent") and has("sampleTimeStamp")):
            return None
        msg = e.serializedData
        if not (self._check(msg) and self._check_envelope(e)):
            return None
        nested = self._nested_in_range
        if nested is not None and not nested(msg):
            return None
        return e

    @staticmethod
    def times(e: Any) -> tuple[int, int, int, int]:
        """``(sent seconds, sent µs, sample seconds, sample µs)`` of a parsed frame."""
        sent = e.sent
        sample = e.sampleTimeStamp
        return sent.seconds, sent.microseconds, sample.seconds, sample.microseconds

    @staticmethod
    def reframe(e: Any, sender_stamp: int, received_us: int) -> bytes:
        """The parsed frame re-encoded with this senderStamp and received time (µs since the epoch): what
        :meth:`MessageSet.reframe` writes.  Raises EncodeError for values that do not fit."""
        s, us = divmod(received_us, 1_000_000)
        if not (0 <= sender_stamp <= _UINT32_MAX and _INT32_MIN <= s <= _INT32_MAX):
            raise EncodeError(f"senderStamp {sender_stamp} or received time {received_us} µs does not fit its field")
        e.DiscardUnknownFields()  # libcluon skips unknown ids when it decodes: they never come back
        e.senderStamp = sender_stamp
        r = e.received
        r.seconds = s
        r.microseconds = us
        return frame_bytes(e.SerializeToString())

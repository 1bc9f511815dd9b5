"""WebSocket frames (RFC 6455 §5) without I/O: bytes in, events out; messages in, bytes out.

One codec for every place that frames WebSocket data by hand: Hermes' fast path after the websockets
handshake, the test helpers and the load generator.  Like h11 and websockets' protocol core it never touches a
socket, a clock, an event loop or a logger; the caller decides what to do with what it returns.

Encoding: :func:`encode_frame` builds any frame the wire can carry (server frames unmasked, client frames
masked with the caller's 4-byte key); it checks only that the fields fit their bits, so tests also use it to
build frames a peer must refuse.  :func:`encode_close` builds a valid close frame.

Parsing: a :class:`FrameParser` is fed bytes as they arrive and returns the events completed by them:

* :class:`DataMessage`: one whole text or binary message, fragments already joined;
* :class:`ControlFrame`: a ping, pong or close frame with its payload *and its raw bytes*, so a caller can hand
  it whole to websockets' protocol object (which answers pings and runs the closing handshake); a close frame
  also carries its code and reason.

A partial frame is kept until the rest arrives.  A frame is checked as soon as the bytes that decide a check
are there: the first byte (reserved bits, opcode, fragmentation state, fragment cap), the second (mask bit),
the length (its top bit, then the control frame or message size limit).  So a hostile length fails on its
header, before any of its payload is buffered, and the error for a given byte stream is the same however the
stream is split into :meth:`FrameParser.feed` calls.  Non-minimal length encodings are accepted (websockets
accepts them too).

Errors: the peer breaking the protocol raises :class:`WebSocketProtocolError` with the close code to fail the
connection with (1002 protocol error, 1007 invalid UTF-8, 1009 too big).  Frames that came before the faulty
one in the same ``feed`` are not lost: they are in the exception's ``events``, in order, and the counters
include them; the bytes after the faulty frame are never looked at.  Trailing bytes that could still begin a
valid frame are kept until they complete it or fail a check; a byte that cannot begin one fails at once, even
alone.  After an error the parser is dead: every later ``feed`` raises the same code and reason again
(with empty ``events``) and nothing more is parsed.  Local misuse (a bad option, a mask that is not 4 bytes)
raises :class:`ValueError` instead.

Close: after a close frame the peer may send nothing more (RFC 6455 §5.5.1), so, like websockets, the parser
stops there: the rest of that ``feed`` and all later input are discarded and counted in
``counters.discarded_bytes``; ``feed`` then returns no events and raises nothing.  A close frame in the middle
of a fragmented message is accepted (RFC 6455 §5.4 lets control frames come between fragments) and the
unfinished message is dropped; websockets' own protocol fails the connection with 1002 there instead.

A server's read path, in short::

    try:
        events = parser.feed(data)
    except WebSocketProtocolError as exc:
        handle(exc.events)  # what came before the fault, then
        fail_connection(exc.code, exc.reason)
    else:
        handle(events)  # DataMessage: deliver; ControlFrame: hand .raw to websockets' protocol

Hermes' hot path is many small masked binary frames, so the common case is kept cheap: a feed that holds
whole frames is parsed in place (no copy into a buffer), each payload is one slice plus websockets' C
``apply_mask``, and events are tuples.
"""

from __future__ import annotations

import codecs
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, TypeAlias

try:  # websockets' C helper (it ships compiled); the pure-Python one is the fallback
    from websockets.speedups import apply_mask
except ImportError:  # pragma: no cover
    from websockets.utils import apply_mask

__all__ = [
    "OP_CONT",
    "OP_TEXT",
    "OP_BINARY",
    "OP_CLOSE",
    "OP_PING",
    "OP_PONG",
    "MAX_MESSAGE_SIZE",
    "MAX_FRAGMENTS",
    "MAX_CONTROL_PAYLOAD",
    "ControlFrame",
    "DataMessage",
    "Event",
    "FrameCounters",
    "FrameParser",
    "WebSocketProtocolError",
    "close_reason",
    "encode_close",
    "encode_frame",
]

OP_CONT, OP_TEXT, OP_BINARY = 0x0, 0x1, 0x2
OP_CLOSE, OP_PING, OP_PONG = 0x8, 0x9, 0xA

#: default limit on one assembled message (websockets' default ``max_size`` too)
MAX_MESSAGE_SIZE = 1 << 20
#: default limit on the frames of one fragmented message, its first frame included
MAX_FRAGMENTS = 1024
#: a control frame's payload limit (RFC 6455 §5.5)
MAX_CONTROL_PAYLOAD = 125

_PROTOCOL_ERROR = 1002
_NO_STATUS_RCVD = 1005
_INVALID_DATA = 1007
_MESSAGE_TOO_BIG = 1009
#: codes a close frame may carry (RFC 6455 §7.4, IANA registry); 3000-4999 are also allowed
_CLOSE_CODES = frozenset((1000, 1001, 1002, 1003, 1007, 1008, 1009, 1010, 1011, 1012, 1013, 1014))

_Bytes: TypeAlias = bytes | bytearray | memoryview
_pack_16 = struct.Struct("!BBH").pack
_pack_64 = struct.Struct("!BBQ").pack
_utf8_decoder = codecs.getincrementaldecoder("utf-8")


class WebSocketProtocolError(Exception):
    """The peer broke RFC 6455.  ``code`` is the close code to fail the connection with, ``reason`` says why;
    ``events`` are the events completed earlier in the same :meth:`FrameParser.feed` call."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(code, reason)
        self.code = code
        self.reason = reason
        self.events: list[Event] = []

    def __str__(self) -> str:
        return f"{self.code} {self.reason}"


class DataMessage(NamedTuple):
    """A whole text (``text`` True) or binary message.  A text payload is UTF-8 (checked unless the parser was
    made with ``validate_utf8=False``), still as bytes."""

    text: bool
    payload: bytes


class ControlFrame(NamedTuple):
    """A ping, pong or close frame.  ``raw`` is the frame as received (header, mask and masked payload).
    For a close frame ``close_code`` is its code (1005 when the payload is empty) and ``close_reason`` its
    reason; for ping and pong ``close_code`` is None."""

    opcode: int
    payload: bytes
    raw: bytes
    close_code: int | None = None
    close_reason: str = ""


Event: TypeAlias = DataMessage | ControlFrame
_Append: TypeAlias = Callable[[Event], None]
_new = tuple.__new__  # makes an event without the NamedTuple's Python-level __new__


@dataclass(slots=True)
class FrameCounters:
    """Frames a parser accepted, per kind (a frame that fails a check is not counted).

    ``data`` counts text and binary frames (the first frame of each message), ``continuation`` continuation
    frames, ``fragments`` every frame of a fragmented message (its first frame and its continuations),
    ``discarded_bytes`` the bytes that followed a close frame."""

    data: int = 0
    continuation: int = 0
    ping: int = 0
    pong: int = 0
    close: int = 0
    fragments: int = 0
    discarded_bytes: int = 0


def encode_frame(opcode: int, payload: _Bytes, *, fin: bool = True, mask: bytes | None = None, rsv: int = 0) -> bytes:
    """One frame (RFC 6455 §5.2), with the shortest length encoding.

    ``mask`` None gives an unmasked frame (what a server sends); a 4-byte key gives a masked one (what a client
    sends, RFC 6455 §5.3: the key should come from a strong random source, e.g. ``secrets.token_bytes(4)``).
    ``rsv`` is the three reserved bits as a number (0-7).  Only representability is checked; the frame may
    still break the protocol (a long or fragmented control frame, an unknown opcode, reserved bits): that is
    for building test frames."""
    if not 0 <= opcode <= 15:
        raise ValueError(f"opcode must be 0-15, got {opcode}")
    if not 0 <= rsv <= 7:
        raise ValueError(f"rsv must be 0-7, got {rsv}")
    b0 = (0x80 if fin else 0) | (rsv << 4) | opcode
    n = len(payload)
    if mask is None:
        if n < 126:
            return bytes((b0, n)) + payload
        if n < 65536:
            return _pack_16(b0, 126, n) + payload
        return _pack_64(b0, 127, n) + payload
    if len(mask) != 4:
        raise ValueError(f"a masking key is 4 bytes, got {len(mask)}")
    if n < 126:
        head = bytes((b0, 0x80 | n))
    elif n < 65536:
        head = _pack_16(b0, 0xFE, n)
    else:
        head = _pack_64(b0, 0xFF, n)
    return head + mask + apply_mask(payload, mask)


def encode_close(code: int, reason: str = "", *, mask: bytes | None = None) -> bytes:
    """A close frame with ``code`` and ``reason``; a reason longer than the 123 bytes left in a control frame
    is cut at the last whole UTF-8 character that fits.  ``code`` must be one a close frame may carry
    (1000-1003, 1007-1014, 3000-4999)."""
    if not (code in _CLOSE_CODES or 3000 <= code < 5000):
        raise ValueError(f"close code {code} cannot be sent in a close frame")
    return encode_frame(OP_CLOSE, code.to_bytes(2, "big") + close_reason(reason).encode("utf-8"), mask=mask)


def close_reason(reason: str) -> str:
    """``reason`` cut to the 123 bytes a close frame holds beside its code, at a whole UTF-8 character."""
    b = reason.encode("utf-8")
    limit = MAX_CONTROL_PAYLOAD - 2
    if len(b) <= limit:
        return reason
    return b[:limit].decode("utf-8", "ignore")  # drops a character cut in half


def _parse_close(payload: bytes) -> tuple[int, str]:
    """Code and reason of a close frame's payload, checked as websockets checks them."""
    if not payload:
        return _NO_STATUS_RCVD, ""
    if len(payload) == 1:
        raise WebSocketProtocolError(_PROTOCOL_ERROR, "close frame too short")
    try:
        reason = payload[2:].decode("utf-8")
    except UnicodeDecodeError:
        raise WebSocketProtocolError(_INVALID_DATA, "invalid UTF-8 in close reason") from None
    code = (payload[0] << 8) | payload[1]
    if not (code in _CLOSE_CODES or 3000 <= code < 5000):
        raise WebSocketProtocolError(_PROTOCOL_ERROR, f"invalid close code {code}")
    return code, reason


class FrameParser:
    """Incremental parser for the frames one peer sends (see the module doc for events, errors and close).

    Options (keyword-only):

    * ``require_mask``: which side this is.  True on a server: every client frame must be masked.  False on a
      client: a masked server frame is refused.  Either way a mismatch is a 1002.  No default: getting the side
      wrong would refuse every frame.
    * ``max_message_size``: bytes in one assembled message; more is a 1009, raised when a header announces
      it, before its payload is buffered.
    * ``max_fragments``: frames in one fragmented message, its first frame and empty continuation frames
      included; one more is a 1009.  It bounds what a stream of empty non-final continuations can cost.
    * ``validate_utf8``: check that text messages are UTF-8 (1007 if not), fragment by fragment.
    """

    def __init__(
        self,
        *,
        require_mask: bool,
        max_message_size: int = MAX_MESSAGE_SIZE,
        max_fragments: int = MAX_FRAGMENTS,
        validate_utf8: bool = True,
    ) -> None:
        if max_message_size < 0:
            raise ValueError(f"max_message_size must be >= 0, got {max_message_size}")
        if max_fragments < 1:
            raise ValueError(f"max_fragments must be >= 1, got {max_fragments}")
        self._require_mask = require_mask
        self.max_message_size = max_message_size
        self.max_fragments = max_fragments
        self.validate_utf8 = validate_utf8
        self.counters = FrameCounters()
        self._mask_bit = 0x80 if require_mask else 0
        self._buf = bytearray()  # the start of a frame not yet complete
        self._need = 0  # len(self._buf) at which parsing it again can make progress
        self._frag: list[bytes] | None = None  # the non-empty payloads of the open fragmented message
        self._frag_text = False
        self._frag_size = 0  # bytes in self._frag; 0 when no message is open
        self._frag_count = 0  # frames of the open message, empty ones included
        self._decoder: codecs.IncrementalDecoder | None = None  # the open text message's UTF-8 check
        self._closed = False
        self._error: WebSocketProtocolError | None = None

    @property
    def require_mask(self) -> bool:
        """True on a server (client frames must be masked), False on a client (server frames must not be)."""
        return self._require_mask

    @property
    def closed(self) -> bool:
        """A close frame was received: all further input is discarded."""
        return self._closed

    @property
    def error(self) -> WebSocketProtocolError | None:
        """The error that stopped this parser, if any."""
        return self._error

    @property
    def buffered(self) -> int:
        """Bytes held: the start of an incomplete frame plus the fragments of an unfinished message."""
        return len(self._buf) + self._frag_size

    def feed(self, data: _Bytes) -> list[Event]:
        """Parse ``data`` after what came before; returns the events it completed, in order.

        Raises :class:`WebSocketProtocolError` (with the events before the faulty frame in its ``events``)."""
        if self._error is not None:
            raise WebSocketProtocolError(self._error.code, self._error.reason)
        if self._closed:
            self.counters.discarded_bytes += len(data)
            return []
        buf = self._buf
        view: bytes | bytearray
        if buf:
            buf += data
            if len(buf) < self._need:
                return []
            view = buf
        elif type(data) is bytes:
            view = data
        else:
            view = bytes(data)
        events: list[Event] = []
        append = events.append
        end = len(view)
        pos = 0
        mask_bit = self._mask_bit
        head = 6 if mask_bit else 2
        max_size = self.max_message_size
        validate = self.validate_utf8
        in_message = self._frag is not None
        whole = 0  # frames taken by the fast path, added to counters.data once
        try:
            while True:
                if end - pos < 2:
                    if end > pos:
                        self._check_first_byte(view[pos])
                    self._need = 2
                    break
                b0 = view[pos]
                n = view[pos + 1] ^ mask_bit  # < 127: the mask bit is as required, a 7- or 16-bit length
                if n < 127 and (b0 == 0x82 or b0 == 0x81) and not in_message:
                    # the common case: a whole text or binary message in one frame of up to 64 KiB
                    start = pos + head
                    if n == 126:
                        if end - pos < 4:
                            self._need = 4
                            break
                        n = (view[pos + 2] << 8) | view[pos + 3]
                        start += 2
                    if n > max_size:
                        raise WebSocketProtocolError(_MESSAGE_TOO_BIG, f"message over {max_size} bytes ({n} announced)")
                    stop = start + n
                    if stop > end:
                        self._need = stop - pos
                        break
                    if mask_bit:
                        payload = apply_mask(view[start:stop], view[start - 4 : start])
                    else:
                        payload = bytes(view[start:stop])  # no copy of a bytes slice
                    if b0 == 0x81:
                        if validate:
                            _check_text(payload)
                        append(_new(DataMessage, (True, payload)))
                    else:
                        append(_new(DataMessage, (False, payload)))
                    whole += 1
                    pos = stop
                    continue
                stop = self._frame(view, pos, append)
                if stop == pos:
                    break
                pos = stop
                in_message = self._frag is not None
        except WebSocketProtocolError as exc:
            self.counters.data += whole
            self._error = exc
            self._buf = bytearray()
            self._frag = None
            self._frag_size = 0
            self._decoder = None
            exc.events = events
            raise
        if whole:
            self.counters.data += whole
        if pos == end:
            if buf:
                buf.clear()
            self._need = 0
        elif buf:
            del buf[:pos]
        else:
            self._buf = bytearray(view[pos:])
        return events

    def _frame(self, view: bytes | bytearray, pos: int, append: _Append) -> int:
        """Any frame starting at ``pos``: its events go to ``append``.  Returns where the next frame starts, or
        ``pos`` itself if this one is incomplete (``self._need`` then says how many bytes it needs so far), or
        ``len(view)`` after a close frame."""
        left = len(view) - pos
        b0 = view[pos]
        b1 = view[pos + 1]
        self._check_first_byte(b0)
        mask_bit = self._mask_bit
        if b1 & 0x80 != mask_bit:
            raise WebSocketProtocolError(_PROTOCOL_ERROR, "unmasked frame" if mask_bit else "masked frame")
        n = b1 & 0x7F
        op = b0 & 0x0F
        if n < 126:
            hl = 2
        elif n == 126:
            if left < 4:
                self._need = 4
                return pos
            n = (view[pos + 2] << 8) | view[pos + 3]
            hl = 4
        else:
            if left < 10:
                self._need = 10
                return pos
            n = int.from_bytes(view[pos + 2 : pos + 10], "big")
            if n >> 63:
                raise WebSocketProtocolError(_PROTOCOL_ERROR, "payload length with the top bit set")
            hl = 10
        if op >= 8:
            if n > MAX_CONTROL_PAYLOAD:  # a non-minimal length encoding of a shorter payload is accepted
                raise WebSocketProtocolError(_PROTOCOL_ERROR, "control frame payload over 125 bytes")
        elif n + self._frag_size > self.max_message_size:
            raise WebSocketProtocolError(
                _MESSAGE_TOO_BIG, f"message over {self.max_message_size} bytes ({n + self._frag_size} announced)"
            )
        if mask_bit:
            hl += 4
        if hl + n > left:
            self._need = hl + n
            return pos
        start = pos + hl
        stop = start + n
        if mask_bit:
            payload = apply_mask(view[start:stop], view[start - 4 : start])
        else:
            payload = bytes(view[start:stop])
        counters = self.counters
        fin = b0 & 0x80
        if op == OP_BINARY or op == OP_TEXT:
            counters.data += 1
            if fin:
                if op == OP_TEXT and self.validate_utf8:
                    _check_text(payload)
                append(_new(DataMessage, (op == OP_TEXT, payload)))
            else:
                counters.fragments += 1
                self._open_message(op == OP_TEXT, payload)
        elif op == OP_CONT:
            counters.continuation += 1
            counters.fragments += 1
            self._continue_message(payload, fin, append)
        else:
            raw = bytes(view[pos:stop])
            if op == OP_CLOSE:
                code, reason = _parse_close(payload)
                counters.close += 1
                append(_new(ControlFrame, (op, payload, raw, code, reason)))
                self._closed = True
                self._frag = None  # an unfinished message is dropped
                self._frag_size = 0
                self._decoder = None
                counters.discarded_bytes += len(view) - stop
                return len(view)
            if op == OP_PING:
                counters.ping += 1
            else:
                counters.pong += 1
            append(_new(ControlFrame, (op, payload, raw, None, "")))
        return stop

    def _check_first_byte(self, b0: int) -> None:
        """The checks a frame's first byte decides, given the fragmentation state."""
        if b0 & 0x70:
            raise WebSocketProtocolError(_PROTOCOL_ERROR, "reserved bits set")
        op = b0 & 0x0F
        if op >= 8:
            if op > OP_PONG:
                raise WebSocketProtocolError(_PROTOCOL_ERROR, f"invalid opcode {op}")
            if not b0 & 0x80:
                raise WebSocketProtocolError(_PROTOCOL_ERROR, "fragmented control frame")
        elif op == OP_CONT:
            if self._frag is None:
                raise WebSocketProtocolError(_PROTOCOL_ERROR, "unexpected continuation frame")
            if self._frag_count >= self.max_fragments:
                raise WebSocketProtocolError(_MESSAGE_TOO_BIG, f"message in more than {self.max_fragments} frames")
        elif op <= OP_BINARY:
            if self._frag is not None:
                raise WebSocketProtocolError(_PROTOCOL_ERROR, "expected a continuation frame")
        else:
            raise WebSocketProtocolError(_PROTOCOL_ERROR, f"invalid opcode {op}")

    def _open_message(self, text: bool, payload: bytes) -> None:
        if text and self.validate_utf8:
            decoder = self._decoder = _utf8_decoder()
            self._check_utf8(decoder, payload, False)
        self._frag = [payload] if payload else []
        self._frag_text = text
        self._frag_size = len(payload)
        self._frag_count = 1

    def _continue_message(self, payload: bytes, fin: int, append: _Append) -> None:
        frag = self._frag
        assert frag is not None  # _check_first_byte refused a continuation with no message open
        decoder = self._decoder
        if decoder is not None:
            self._check_utf8(decoder, payload, bool(fin))
        if payload:
            frag.append(payload)
            self._frag_size += len(payload)
        self._frag_count += 1
        if fin:
            message = frag[0] if len(frag) == 1 else b"".join(frag)
            append(_new(DataMessage, (self._frag_text, message)))
            self._frag = None
            self._frag_size = 0
            self._frag_count = 0
            self._decoder = None

    @staticmethod
    def _check_utf8(decoder: codecs.IncrementalDecoder, payload: bytes, final: bool) -> None:
        try:
            decoder.decode(payload, final)
        except UnicodeDecodeError:
            raise WebSocketProtocolError(_INVALID_DATA, "invalid UTF-8 in text message") from None


def _check_text(payload: bytes) -> None:
    try:
        payload.decode("utf-8")
    except UnicodeDecodeError:
        raise WebSocketProtocolError(_INVALID_DATA, "invalid UTF-8 in text message") from None

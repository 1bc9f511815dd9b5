"""The WebSocket frame codec: splits, faults, limits, round trips, and websockets as the peer.

Frames a peer must refuse are built here by :func:`raw` (its own header packing and XOR masking), so the
parser is never checked only against our own encoder; the encoder is checked against RFC 6455's examples and
websockets' ``Frame.serialize``, and the parser against websockets' ``Frame.parse`` and sans-I/O ``Protocol``.
"""

from __future__ import annotations

import struct
import tracemalloc
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import PayloadTooBig, ProtocolError
from websockets.frames import Close, Frame, Opcode
from websockets.protocol import Protocol, Side
from websockets.streams import StreamReader

from services.common.wsframe import (
    MAX_FRAGMENTS,
    OP_BINARY,
    OP_CLOSE,
    OP_CONT,
    OP_PING,
    OP_PONG,
    OP_TEXT,
    ControlFrame,
    DataMessage,
    Event,
    FrameCounters,
    FrameParser,
    WebSocketProtocolError,
    encode_close,
    encode_frame,
)

KEY = b"\x37\xfa\x21\x3d"  # RFC 6455 §5.7's masking key
HYPOTHESIS = settings(deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow])


# -- helpers: an independent frame builder, and a driver that records what a parser did ----------------------
def xor_mask(data: bytes, key: bytes) -> bytes:
    return bytes(b ^ key[i % 4] for i, b in enumerate(data))


def raw(b0: int, payload: bytes = b"", *, mask: bytes | None = KEY, length: str = "min", n: int | None = None) -> bytes:
    """A frame with first byte ``b0``; ``length`` "min", "16" or "64" picks the length field (the last two may
    be non-minimal); ``n`` overrides the announced length."""
    n = len(payload) if n is None else n
    mbit = 0x80 if mask is not None else 0
    if length == "min":
        length = "7" if n < 126 else "16" if n < 65536 else "64"
    if length == "7":
        head = bytes((b0, mbit | n))
    elif length == "16":
        head = bytes((b0, mbit | 126)) + struct.pack("!H", n)
    else:
        head = bytes((b0, mbit | 127)) + struct.pack("!Q", n)
    if mask is None:
        return head + payload
    return head + mask + xor_mask(payload, mask)


@dataclass
class Outcome:
    """Everything a parser produced from a stream: events in order, then the error that stopped it (if any)."""

    events: list[Event] = field(default_factory=list)
    error: tuple[int, str] | None = None
    error_at: int | None = None  # bytes fed up to the end of the feed that raised
    counters: FrameCounters | None = None
    closed: bool = False


def run(chunks: Iterable[bytes], **options: Any) -> Outcome:
    options.setdefault("require_mask", True)
    parser = FrameParser(**options)
    out = Outcome()
    fed = 0
    for chunk in chunks:
        fed += len(chunk)
        try:
            out.events += parser.feed(chunk)
        except WebSocketProtocolError as exc:
            out.events += exc.events
            out.error = (exc.code, exc.reason)
            out.error_at = fed
            assert parser.error is exc
            break
    out.counters = parser.counters
    out.closed = parser.closed
    return out


def splits(data: bytes, *, every_offset: bool = True) -> Iterator[tuple[str, list[bytes]]]:
    """The stream whole, one byte per feed, and in two feeds split at every offset (or at offsets near the
    ends only, for a long stream)."""
    yield "whole", [data]
    yield "bytewise", [data[i : i + 1] for i in range(len(data))]
    offsets: Iterable[int] = range(len(data) + 1)
    if not every_offset:
        offsets = sorted({*range(min(40, len(data))), *range(max(0, len(data) - 40), len(data) + 1)})
    for i in offsets:
        yield f"split@{i}", [data[:i], data[i:]]


def same_for_every_split(data: bytes, *, every_offset: bool = True, **options: Any) -> Outcome:
    whole = run([data], **options)
    for name, chunks in splits(data, every_offset=every_offset):
        got = run(chunks, **options)
        assert (got.events, got.error, got.counters, got.closed) == (
            whole.events,
            whole.error,
            whole.counters,
            whole.closed,
        ), name
    return whole


def msg(payload: bytes | str) -> DataMessage:
    if isinstance(payload, str):
        return DataMessage(True, payload.encode())
    return DataMessage(False, payload)


def ctl(opcode: int, payload: bytes, frame: bytes, code: int | None = None, reason: str = "") -> ControlFrame:
    return ControlFrame(opcode, payload, frame, code, reason)


# -- encoding ----------------------------------------------------------------------------------------------
def test_encoder_reproduces_the_rfc_examples() -> None:
    hello = b"Hello"
    masked_hello = bytes.fromhex("37fa213d7f9f4d5158")
    assert encode_frame(OP_TEXT, hello) == bytes.fromhex("810548656c6c6f")
    assert encode_frame(OP_TEXT, hello, mask=KEY) == bytes.fromhex("8185") + masked_hello
    assert encode_frame(OP_TEXT, b"Hel", fin=False) + encode_frame(OP_CONT, b"lo") == bytes.fromhex(
        "010348656c80026c6f"
    )
    assert encode_frame(OP_PING, hello) == bytes.fromhex("890548656c6c6f")
    assert encode_frame(OP_PONG, hello, mask=KEY) == bytes.fromhex("8a85") + masked_hello
    assert encode_frame(OP_BINARY, bytes(256))[:4] == bytes.fromhex("827e0100")
    assert encode_frame(OP_BINARY, bytes(65536))[:10] == bytes.fromhex("827f0000000000010000")


@pytest.mark.parametrize("n", [0, 1, 125, 126, 127, 65535, 65536, 70000])
@pytest.mark.parametrize("opcode", [Opcode.CONT, Opcode.TEXT, Opcode.BINARY])
@pytest.mark.parametrize("fin", [True, False])
def test_unmasked_frames_are_byte_for_byte_websockets_frames(n: int, opcode: Opcode, fin: bool) -> None:
    payload = bytes(i % 251 for i in range(n))
    assert encode_frame(opcode, payload, fin=fin) == Frame(opcode, payload, fin).serialize(mask=False)


@pytest.mark.parametrize(
    "kwargs",
    [{"opcode": 16}, {"opcode": -1}, {"rsv": 8}, {"rsv": -1}, {"mask": b"abc"}, {"mask": b"abcde"}],
)
def test_encoder_refuses_fields_that_do_not_fit(kwargs: dict[str, Any]) -> None:
    args: dict[str, Any] = {"opcode": OP_BINARY, **kwargs}
    opcode = args.pop("opcode")
    with pytest.raises(ValueError):
        encode_frame(opcode, b"x", **args)


def test_encoder_sets_reserved_bits_and_fin_as_asked() -> None:
    for rsv in range(8):
        for fin in (True, False):
            b0 = encode_frame(OP_PING, b"", rsv=rsv, fin=fin)[0]
            assert b0 == (0x80 if fin else 0) | rsv << 4 | OP_PING


def longest_prefix_within(reason: str, limit: int) -> str:
    """Independent of the codec: the longest prefix of whole characters whose UTF-8 fits ``limit`` bytes."""
    out = ""
    for ch in reason:
        if len((out + ch).encode()) > limit:
            break
        out += ch
    return out


@pytest.mark.parametrize(
    "reason", ["", "bye", "x" * 123, "x" * 124, "é" * 80, "€" * 41, "€" * 42, "😀" * 40, "a" + "😀" * 31]
)
def test_close_reason_is_cut_on_a_character_boundary(reason: str) -> None:
    frame = encode_close(4000, reason)
    parsed = run([frame], require_mask=False).events
    assert len(frame) - 2 <= 125
    assert parsed == [ctl(OP_CLOSE, frame[2:], frame, 4000, longest_prefix_within(reason, 123))]
    assert Close.parse(frame[2:]) == Close(4000, longest_prefix_within(reason, 123))


@pytest.mark.parametrize("code", [0, 999, 1004, 1005, 1006, 1015, 1016, 2999, 5000, 65535])
def test_close_codes_a_frame_cannot_carry_are_refused(code: int) -> None:
    with pytest.raises(ValueError):
        encode_close(code)


def test_masked_close_is_websockets_close() -> None:
    frame = encode_close(1001, "going", mask=KEY)
    assert parse_with_websockets(frame, mask=True) == [Frame(Opcode.CLOSE, Close(1001, "going").serialize())]


# -- parsing: every split gives the same events -------------------------------------------------------------
OK = raw(0x82, b"ok")
FRAG_TEXT = "€uro"  # the euro sign's 3 bytes are split between the first two fragments
EURO = FRAG_TEXT.encode()
PING = raw(0x89, b"p")
CLOSE = raw(0x88, b"\x03\xe8bye")
BIG16 = bytes(i % 256 for i in range(300))
BIG64 = bytes(i % 253 for i in range(70_000))

VALID_SERVER_SIDE: list[tuple[str, bytes, list[Event]]] = [
    ("binary", raw(0x82, b"hello"), [msg(b"hello")]),
    ("text", raw(0x81, "héllo".encode()), [msg("héllo")]),
    ("empty messages", raw(0x82) + raw(0x81), [msg(b""), msg("")]),
    ("16-bit length", raw(0x82, BIG16), [msg(BIG16)]),
    ("non-minimal 16-bit", raw(0x82, b"abc", length="16"), [msg(b"abc")]),
    ("non-minimal 64-bit", raw(0x81, b"abc", length="64") + raw(0x82, BIG16, length="64"), [msg("abc"), msg(BIG16)]),
    ("non-minimal control", raw(0x89, b"ping", length="16"), [ctl(OP_PING, b"ping", raw(0x89, b"ping", length="16"))]),
    (
        "fragmented text, ping between",
        raw(0x01, EURO[:1]) + PING + raw(0x00, EURO[1:4]) + raw(0x00) + raw(0x80, EURO[4:]),
        [ctl(OP_PING, b"p", PING), msg(FRAG_TEXT)],
    ),
    ("fragmented binary", raw(0x02, b"ab") + raw(0x80, b"cd") + OK, [msg(b"abcd"), msg(b"ok")]),
    ("all-empty fragments", raw(0x02) + raw(0x00) + raw(0x80), [msg(b"")]),
    ("pong 125", raw(0x8A, bytes(125)), [ctl(OP_PONG, bytes(125), raw(0x8A, bytes(125)))]),
    ("close, then data", OK + CLOSE + OK + b"\xff", [msg(b"ok"), ctl(OP_CLOSE, b"\x03\xe8bye", CLOSE, 1000, "bye")]),
    ("empty close", raw(0x88), [ctl(OP_CLOSE, b"", raw(0x88), 1005, "")]),
    ("close 4999", raw(0x88, b"\x13\x87"), [ctl(OP_CLOSE, b"\x13\x87", raw(0x88, b"\x13\x87"), 4999, "")]),
    (
        "close mid-message",
        raw(0x02, b"a") + CLOSE,
        [ctl(OP_CLOSE, b"\x03\xe8bye", CLOSE, 1000, "bye")],
    ),
    (
        "twenty 60-byte frames",
        b"".join(raw(0x82, bytes([i]) * 60) for i in range(20)),
        [msg(bytes([i]) * 60) for i in range(20)],
    ),
    ("partial frame at the end", OK + raw(0x82, b"later")[:-1], [msg(b"ok")]),
]


@pytest.mark.parametrize("name, data, expected", VALID_SERVER_SIDE, ids=[c[0] for c in VALID_SERVER_SIDE])
def test_valid_streams_parse_the_same_however_split(name: str, data: bytes, expected: list[Event]) -> None:
    out = same_for_every_split(data)
    assert out.error is None
    assert out.events == expected


def test_a_64_bit_length_frame_parses_the_same_however_split() -> None:
    data = OK + raw(0x82, BIG64) + OK
    out = same_for_every_split(data, every_offset=False)
    assert (out.events, out.error) == ([msg(b"ok"), msg(BIG64), msg(b"ok")], None)


VALID_CLIENT_SIDE: list[tuple[str, bytes, list[Event]]] = [
    ("binary", raw(0x82, b"hello", mask=None), [msg(b"hello")]),
    ("16-bit text", raw(0x81, b"t" * 300, mask=None), [msg("t" * 300)]),
    (
        "fragmented with pong",
        raw(0x02, b"a", mask=None) + raw(0x8A, b"", mask=None) + raw(0x80, b"b", mask=None),
        [ctl(OP_PONG, b"", raw(0x8A, b"", mask=None)), msg(b"ab")],
    ),
    ("close", raw(0x88, b"\x03\xe9", mask=None), [ctl(OP_CLOSE, b"\x03\xe9", raw(0x88, b"\x03\xe9", mask=None), 1001)]),
]


@pytest.mark.parametrize("name, data, expected", VALID_CLIENT_SIDE, ids=[c[0] for c in VALID_CLIENT_SIDE])
def test_client_side_streams_parse_the_same_however_split(name: str, data: bytes, expected: list[Event]) -> None:
    out = same_for_every_split(data, require_mask=False)
    assert (out.events, out.error) == (expected, None)


# -- faults: each after a valid frame, so the valid events must come first ---------------------------------
FAULTS: list[tuple[str, bytes, int, dict[str, Any]]] = [
    ("reserved bit 1", raw(0xC2, b"x"), 1002, {}),
    ("reserved bit 3 on ping", raw(0x99), 1002, {}),
    ("reserved bits on continuation", raw(0x02, b"a") + raw(0xA0, b"b"), 1002, {}),
    ("opcode 3", raw(0x83, b"x"), 1002, {}),
    ("opcode 7", raw(0x87), 1002, {}),
    ("opcode 11", raw(0x8B), 1002, {}),
    ("opcode 15", raw(0x8F, b"x"), 1002, {}),
    ("unmasked client frame", raw(0x82, b"x", mask=None), 1002, {}),
    ("fragmented ping", raw(0x09, b"p"), 1002, {}),
    ("fragmented close", raw(0x08), 1002, {}),
    ("ping of 126 bytes", raw(0x89, bytes(126)), 1002, {}),
    ("close of 200 bytes, 64-bit length", raw(0x88, b"\x03\xe8" + bytes(198), length="64"), 1002, {}),
    ("continuation without a message", raw(0x80, b"x"), 1002, {}),
    ("non-final continuation without a message", raw(0x00), 1002, {}),
    ("new message while one is open", raw(0x02, b"a") + raw(0x82, b"b"), 1002, {}),
    ("new fragmented text while one is open", raw(0x01, b"a") + raw(0x01, b"b"), 1002, {}),
    ("64-bit length with the top bit", raw(0x82, n=1 << 63), 1002, {}),
    ("64-bit length, all ones", raw(0x82, n=(1 << 64) - 1), 1002, {}),
    ("close of one byte", raw(0x88, b"\x03"), 1002, {}),
    ("close code 1005", raw(0x88, b"\x03\xed"), 1002, {}),
    ("close code 999", raw(0x88, b"\x03\xe7"), 1002, {}),
    ("close code 5000", raw(0x88, b"\x13\x88"), 1002, {}),
    ("close reason not UTF-8", raw(0x88, b"\x03\xe8\xc3\x28"), 1007, {}),
    ("text not UTF-8", raw(0x81, b"ok\xff"), 1007, {}),
    ("text ends in half a character", raw(0x81, EURO[:2]), 1007, {}),
    ("fragmented text, bad first fragment", raw(0x01, b"\xed\xa0\x80"), 1007, {}),  # a UTF-16 surrogate
    ("fragmented text ends in half a character", raw(0x01, b"a") + raw(0x80, EURO[:2]), 1007, {}),
    ("message over the limit", raw(0x82, bytes(101)), 1009, {"max_message_size": 100}),
    ("text over the limit", raw(0x81, b"t" * 101), 1009, {"max_message_size": 100}),
    ("16-bit length over the limit", raw(0x82, bytes(1001)), 1009, {"max_message_size": 1000}),
    ("fragments over the limit", raw(0x02, bytes(60)) + raw(0x80, bytes(41)), 1009, {"max_message_size": 100}),
    ("too many fragments", raw(0x02) + raw(0x00) * 3, 1009, {"max_fragments": 3}),
    ("too many fragments, all empty, FIN last", raw(0x01) + raw(0x00) * 2 + raw(0x80), 1009, {"max_fragments": 3}),
]


@pytest.mark.parametrize("name, fault, code, options", FAULTS, ids=[c[0] for c in FAULTS])
def test_faults_fail_after_the_valid_events_however_split(name: str, fault: bytes, code: int, options: Any) -> None:
    valid = OK + PING
    out = same_for_every_split(valid + fault + OK, **options)
    assert out.events == [msg(b"ok"), ctl(OP_PING, b"p", PING)]
    assert out.error is not None and out.error[0] == code
    # the fault is noticed within the faulty frame, never on the bytes after it
    bytewise = run([bytes([b]) for b in valid + fault + OK], **options)
    assert bytewise.error_at is not None and len(valid) < bytewise.error_at <= len(valid + fault)


@pytest.mark.parametrize(
    "fault", [raw(0xC2, b"x"), raw(0x83), raw(0x09), raw(0x80, b"x")], ids=["rsv", "op3", "frag-ping", "cont"]
)
def test_a_bad_first_byte_fails_before_the_second_arrives(fault: bytes) -> None:
    parser = FrameParser(require_mask=True)
    assert parser.feed(OK) == [msg(b"ok")]
    with pytest.raises(WebSocketProtocolError) as info:
        parser.feed(fault[:1])
    assert (info.value.code, info.value.events) == (1002, [])


def test_trailing_garbage_gives_the_valid_events_first_then_the_error_and_then_nothing() -> None:
    parser = FrameParser(require_mask=True)
    with pytest.raises(WebSocketProtocolError) as info:
        parser.feed(OK + PING + b"\xf3garbage")
    exc = info.value
    assert exc.events == [msg(b"ok"), ctl(OP_PING, b"p", PING)]
    assert (exc.code, exc.reason) == (1002, "reserved bits set")
    assert (parser.counters.data, parser.counters.ping, parser.buffered, parser.error) == (1, 1, 0, exc)
    for later in (OK, b"", b"\x82"):  # a dead parser refuses everything, valid frames and nothing included
        with pytest.raises(WebSocketProtocolError) as again:
            parser.feed(later)
        assert (again.value.code, again.value.reason, again.value.events) == (1002, "reserved bits set", [])
    assert parser.counters.data == 1


def test_trailing_bytes_that_could_start_a_frame_wait_for_the_rest() -> None:
    parser = FrameParser(require_mask=True)
    assert parser.feed(OK + b"\x82\x85ab") == [msg(b"ok")]
    assert parser.buffered == 4 and parser.error is None
    assert parser.feed(b"cd" + xor_mask(b"later", b"abcd")) == [msg(b"later")]
    assert parser.buffered == 0


def test_masked_server_frame_fails_a_client() -> None:
    out = same_for_every_split(raw(0x82, b"a", mask=None) + raw(0x82, b"b"), require_mask=False)
    assert (out.events, out.error) == ([msg(b"a")], (1002, "masked frame"))


# -- limits ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [101, 126, 65536, 1 << 40, (1 << 63) - 1])
def test_an_oversize_header_fails_before_any_payload_is_buffered(n: int) -> None:
    header = raw(0x82, n=n)[: 2 if n < 126 else 4 if n < 65536 else 10]  # no masking key, no payload yet
    parser = FrameParser(require_mask=True, max_message_size=100)
    for i in range(len(header) - 1):
        assert parser.feed(header[i : i + 1]) == []
        assert parser.buffered == i + 1
    with pytest.raises(WebSocketProtocolError) as info:
        parser.feed(header[-1:])
    assert info.value.code == 1009 and str(n) in info.value.reason
    assert parser.buffered == 0


def test_the_size_limit_counts_the_whole_message_and_is_inclusive() -> None:
    limit = 100
    ok = raw(0x02, bytes(60)) + PING + raw(0x00, bytes(30)) + raw(0x80, bytes(10)) + raw(0x82, bytes(100))
    out = run([ok], max_message_size=limit)
    assert (out.events, out.error) == ([ctl(OP_PING, b"p", PING), msg(bytes(100)), msg(bytes(100))], None)
    parser = FrameParser(require_mask=True, max_message_size=limit)
    parser.feed(raw(0x02, bytes(60)) + raw(0x00, bytes(30)))
    assert parser.buffered == 90
    with pytest.raises(WebSocketProtocolError) as info:
        parser.feed(raw(0x80, bytes(11))[:2])  # the continuation's header is enough
    assert info.value.code == 1009


def test_control_frames_do_not_count_towards_the_message_limit() -> None:
    out = run([raw(0x02, bytes(10)) + raw(0x89, bytes(125)) + raw(0x80, bytes(10))], max_message_size=20)
    assert out.error is None and out.events[-1] == msg(bytes(20))


def test_empty_continuation_frames_are_capped_and_hold_no_memory() -> None:
    empty = raw(0x00)
    parser = FrameParser(require_mask=True)
    parser.feed(raw(0x02, b"start"))
    assert parser.feed(empty * (MAX_FRAGMENTS - 1)) == []  # the default cap: 1024 frames, the first included
    assert parser.buffered == 5
    assert (parser.counters.continuation, parser.counters.fragments) == (MAX_FRAGMENTS - 1, MAX_FRAGMENTS)
    with pytest.raises(WebSocketProtocolError) as info:
        parser.feed(empty)
    assert info.value.code == 1009
    uncapped = FrameParser(require_mask=True, max_fragments=10**6)
    uncapped.feed(raw(0x02, b"start"))
    flood = empty * 20_000
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        uncapped.feed(flood)
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert uncapped.buffered == 5 and held < 16_000  # empty fragments are counted, not kept (a list would be 160 kB)
    assert uncapped.feed(raw(0x80, b"!")) == [msg(b"start!")]


def test_a_message_of_exactly_max_fragments_frames_passes() -> None:
    frames = raw(0x01, b"a") + raw(0x00, b"b") + raw(0x80, b"c")
    assert run([frames], max_fragments=3).events == [msg("abc")]
    assert run([frames], max_fragments=2).error == (1009, "message in more than 2 frames")


@pytest.mark.parametrize("options", [{"max_message_size": -1}, {"max_fragments": 0}])
def test_bad_options_are_local_errors(options: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        FrameParser(require_mask=True, **options)


# -- UTF-8 -------------------------------------------------------------------------------------------------
def test_invalid_text_fails_on_its_first_fragment_not_at_the_end() -> None:
    parser = FrameParser(require_mask=True)
    parser.feed(raw(0x01, b"fine"))
    with pytest.raises(WebSocketProtocolError) as info:
        parser.feed(raw(0x00, b"\xc0\xaf"))  # an overlong "/"
    assert info.value.code == 1007


def test_utf8_checks_can_be_turned_off_and_never_apply_to_binary() -> None:
    bad = b"\xff\xfe"
    assert run([raw(0x81, bad) + raw(0x01, bad) + raw(0x80, b"\xc3")], validate_utf8=False).events == [
        DataMessage(True, bad),
        DataMessage(True, bad + b"\xc3"),
    ]
    assert run([raw(0x82, bad)]).events == [msg(bad)]


# -- after close, counters, input types ----------------------------------------------------------------------
def test_input_after_a_close_frame_is_discarded_and_counted() -> None:
    parser = FrameParser(require_mask=True)
    assert parser.feed(CLOSE + OK + b"\xff") == [ctl(OP_CLOSE, b"\x03\xe8bye", CLOSE, 1000, "bye")]
    assert parser.closed and parser.error is None
    assert parser.feed(b"\xffjunk") == []
    assert parser.counters.discarded_bytes == len(OK) + 1 + 5
    assert (parser.counters.data, parser.counters.close) == (0, 1)


def test_a_close_between_fragments_drops_the_unfinished_message() -> None:
    parser = FrameParser(require_mask=True)
    assert parser.feed(raw(0x01, b"half") + raw(0x00, b" a message")) == []
    assert parser.buffered == 14
    assert parser.feed(CLOSE + raw(0x80, b"!")) == [ctl(OP_CLOSE, b"\x03\xe8bye", CLOSE, 1000, "bye")]
    assert (parser.buffered, parser.closed, parser.counters.continuation) == (0, True, 1)


def test_counters_count_each_kind_of_frame() -> None:
    stream = (
        OK * 3
        + raw(0x81, b"t")
        + raw(0x02, b"a")
        + raw(0x89)
        + raw(0x00, b"b")
        + raw(0x8A)
        + raw(0x8A)
        + raw(0x80)
        + raw(0x01, b"x")
        + raw(0x80, b"y")
        + raw(0x88, b"\x03\xe8")
    )
    out = same_for_every_split(stream)
    assert out.error is None and len(out.events) == 4 + 1 + 3 + 1 + 1
    assert out.counters == FrameCounters(data=6, continuation=3, ping=1, pong=2, close=1, fragments=5)


def test_feed_takes_bytearray_and_memoryview() -> None:
    data = OK + raw(0x81, b"txt")
    for form in (bytearray(data), memoryview(data)):
        parser = FrameParser(require_mask=True)
        events = parser.feed(form[:3]) + parser.feed(form[3:])
        assert events == [msg(b"ok"), msg("txt")]
        assert all(type(e.payload) is bytes for e in events)


def test_payloads_and_raw_frames_are_bytes_on_both_sides() -> None:
    for require_mask, mask in ((True, KEY), (False, None)):
        frames = raw(0x82, b"d", mask=mask) + raw(0x89, b"p", mask=mask) + raw(0x02, b"x", mask=mask)
        frames += raw(0x80, b"y", mask=mask)
        for _, chunks in splits(frames):
            for event in run(chunks, require_mask=require_mask).events:
                assert type(event.payload) is bytes
                if isinstance(event, ControlFrame):
                    assert type(event.raw) is bytes


# -- round trips -------------------------------------------------------------------------------------------
control_frames = st.tuples(st.sampled_from([OP_PING, OP_PONG]), st.binary(max_size=125))
data_messages = st.one_of(
    st.text(max_size=300).map(lambda s: (True, s.encode())),
    st.binary(max_size=300).map(lambda b: (False, b)),
)


def cut(draw: Any, payload: bytes) -> list[bytes]:
    """``payload`` in 1-6 pieces at drawn offsets (empty pieces possible, UTF-8 characters cut)."""
    offsets = sorted(draw(st.lists(st.integers(0, len(payload)), max_size=5)))
    bounds = [0, *offsets, len(payload)]
    return [payload[a:b] for a, b in zip(bounds, bounds[1:], strict=False)]


def stream_split(draw: Any, data: bytes) -> list[bytes]:
    return cut(draw, data) if data else [data]


@HYPOTHESIS
@given(st.data(), st.booleans())
def test_round_trip_of_random_messages_fragmented_and_masked(data: Any, server_side: bool) -> None:
    draw = data.draw
    stream = bytearray()
    expected: list[Event] = []
    items = draw(
        st.lists(
            st.one_of(data_messages.map(lambda m: ("data", m)), control_frames.map(lambda c: ("ctl", c))), max_size=8
        )
    )

    def key() -> bytes | None:
        return draw(st.binary(min_size=4, max_size=4)) if server_side else None

    for kind, item in items:
        if kind == "ctl":
            op, payload = item
            frame = encode_frame(op, payload, mask=key())
            stream += frame
            expected.append(ControlFrame(op, payload, frame))
            continue
        text, payload = item
        pieces = cut(draw, payload)
        for i, piece in enumerate(pieces):
            op = (OP_TEXT if text else OP_BINARY) if i == 0 else OP_CONT
            stream += encode_frame(op, piece, fin=i == len(pieces) - 1, mask=key())
            if i < len(pieces) - 1 and draw(st.booleans()):  # a control frame between fragments
                ping = encode_frame(OP_PING, b"between", mask=key())
                stream += ping
                expected.append(ControlFrame(OP_PING, b"between", ping))
        expected.append(DataMessage(text, payload))
    out = run(stream_split(draw, bytes(stream)), require_mask=server_side)
    assert (out.events, out.error) == (expected, None)


# -- websockets as the peer --------------------------------------------------------------------------------
def parse_with_websockets(data: bytes, *, mask: bool) -> list[Frame]:
    """websockets' own frame parser, driven the way its protocol drives it."""
    reader = StreamReader()
    frames: list[Frame] = []

    def parse() -> Any:
        while True:
            frames.append((yield from Frame.parse(reader.read_exact, mask=mask, max_size=None)))

    parser = parse()
    next(parser)
    reader.feed_data(data)
    next(parser)
    assert not reader.buffer, "websockets left bytes unparsed"
    return frames


ws_data_frames = st.tuples(
    st.sampled_from([Opcode.TEXT, Opcode.BINARY, Opcode.CONT, Opcode.PING, Opcode.PONG, Opcode.CLOSE]),
    st.binary(max_size=200),
    st.booleans(),
)


@HYPOTHESIS
@given(st.lists(ws_data_frames, max_size=8), st.booleans(), st.binary(min_size=4, max_size=4))
def test_websockets_parses_our_frames(specs: list[tuple[Opcode, bytes, bool]], masked: bool, key: bytes) -> None:
    frames = []
    for opcode, payload, fin in specs:
        if opcode in (Opcode.PING, Opcode.PONG, Opcode.CLOSE):
            payload, fin = payload[:125], True
            if opcode is Opcode.CLOSE:
                payload = Close(3000 + len(payload), payload.hex()[:100]).serialize()
        frames.append(Frame(opcode, payload, fin))
    stream = b"".join(encode_frame(f.opcode, f.data, fin=f.fin, mask=key if masked else None) for f in frames)
    assert parse_with_websockets(stream, mask=masked) == frames


@HYPOTHESIS
@given(st.lists(st.tuples(data_messages, st.integers(1, 4)), max_size=6), st.booleans(), st.data())
def test_we_parse_websockets_frames(messages: list[tuple[tuple[bool, bytes], int]], masked: bool, data: Any) -> None:
    stream = b""
    expected: list[Event] = []
    for (text, payload), parts in messages:
        size = -(-len(payload) // parts) or 1
        pieces = [payload[i : i + size] for i in range(0, len(payload), size)] or [b""]
        for i, piece in enumerate(pieces):
            opcode = (Opcode.TEXT if text else Opcode.BINARY) if i == 0 else Opcode.CONT
            stream += Frame(opcode, piece, fin=i == len(pieces) - 1).serialize(mask=masked)
        expected.append(DataMessage(text, payload))
        ping = Frame(Opcode.PING, payload[:125]).serialize(mask=masked)
        stream += ping
        expected.append(ControlFrame(OP_PING, payload[:125], ping))
    close = Frame(Opcode.CLOSE, Close(1000, "done").serialize()).serialize(mask=masked)
    stream += close
    expected.append(ControlFrame(OP_CLOSE, Close(1000, "done").serialize(), close, 1000, "done"))
    out = run(stream_split(data.draw, stream), require_mask=masked)
    assert (out.events, out.error, out.closed) == (expected, None, True)


def test_websockets_big_frames_parse_here() -> None:
    for n in (125, 126, 65535, 65536, 200_000):
        payload = bytes(i % 249 for i in range(n))
        for masked in (True, False):
            frame = Frame(Opcode.BINARY, payload).serialize(mask=masked)
            assert run([frame], require_mask=masked).events == [msg(payload)]


# -- differential: random frames, many of them faulty, through websockets' sans-I/O protocol and ours --------
@st.composite
def hostile_stream(draw: Any, *, masked: bool, faults: bool) -> bytes:
    """Up to 12 frames, mostly in a legal order (a message's continuations follow it, control frames come
    anywhere), with non-minimal lengths and empty fragments.  With ``faults``, each frame has a small chance of
    being out of order, having a reserved bit, an unknown opcode, the wrong mask bit, an oversize control
    payload or a bad close payload (a code a close frame cannot carry, a reason that is not UTF-8)."""
    stream = b""
    in_message = False
    odd = 1 if faults else 0
    for _ in range(draw(st.integers(1, 12))):
        kind = draw(st.sampled_from(["data"] * 8 + ["control"] * 3 + ["out of order"] * 2 * odd))
        if kind == "control":
            op = draw(st.sampled_from([8, 9, 9, 10, 10]))
        elif kind == "data":
            op = 0 if in_message else draw(st.sampled_from([1, 2]))
        else:
            op = draw(st.sampled_from([1, 2, 3, 11])) if in_message else draw(st.sampled_from([0, 3, 11]))
        if op >= 8:
            fin = not (faults and draw(st.integers(0, 15)) == 0)
        else:
            fin = draw(st.booleans())
        if op == 8:
            codes = [1000, 1001, 1003, 1012, 3000, 4999] + [1004, 1005, 1006, 1015, 2999, 5000, 0] * odd
            reasons = [b"", b"bye", "h\u00e9".encode()] + [b"\xc3\x28", b"\xff"] * odd
            payload = draw(st.sampled_from(codes)).to_bytes(2, "big") + draw(st.sampled_from(reasons))
            payload = payload if draw(st.integers(0, 5)) else draw(st.binary(max_size=2 * odd))
        elif op >= 8 and faults and draw(st.integers(0, 19)) == 0:
            payload = bytes(draw(st.sampled_from([126, 126, 127, 200])))
        else:
            payload = draw(st.binary(max_size=40))
        rsv = draw(st.sampled_from([0] * 30 + [1, 4, 7] * odd))
        mask = draw(st.sampled_from([masked] * 30 + [not masked] * odd))
        length = draw(st.sampled_from(["min"] * 6 + ["16", "64"]))
        key = draw(st.binary(min_size=4, max_size=4)) if mask else None
        stream += raw((0x80 if fin else 0) | rsv << 4 | op, payload, mask=key, length=length)
        if op < 3:
            in_message = not fin
    return stream


def websockets_outcome(stream: bytes, side: Side) -> tuple[list[tuple[Any, ...]], int | None, Exception | None]:
    proto = Protocol(side, max_size=2**20)
    proto.receive_data(stream)
    events: list[tuple[Any, ...]] = []
    parts: list[bytes] | None = None
    text = False
    for frame in proto.events_received():
        assert isinstance(frame, Frame)
        data = bytes(frame.data)
        if frame.opcode is Opcode.TEXT or frame.opcode is Opcode.BINARY:
            parts, text = [data], frame.opcode is Opcode.TEXT
        elif frame.opcode is Opcode.CONT:
            assert parts is not None
            parts.append(data)
        else:
            events.append(("control", int(frame.opcode), data))
            continue
        if frame.fin:
            events.append(("message", text, b"".join(parts)))
            parts = None
    failed = proto.close_sent.code if proto.parser_exc is not None and proto.close_sent is not None else None
    return events, failed, proto.parser_exc


def ours_outcome(out: Outcome) -> list[tuple[Any, ...]]:
    return [
        ("message", e.text, e.payload) if isinstance(e, DataMessage) else ("control", e.opcode, e.payload)
        for e in out.events
    ]


@settings(deadline=None, max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(st.booleans(), st.booleans(), st.data())
def test_we_accept_and_refuse_what_websockets_does(server_side: bool, faults: bool, data: Any) -> None:
    stream = data.draw(hostile_stream(masked=server_side, faults=faults))
    ws_events, ws_code, ws_exc = websockets_outcome(stream, Side.SERVER if server_side else Side.CLIENT)
    out = run([stream], require_mask=server_side, validate_utf8=False, max_fragments=10**6)
    ours = ours_outcome(out)
    if isinstance(ws_exc, ProtocolError) and str(ws_exc) == "incomplete fragmented message":
        # the one documented difference: a close frame between fragments is legal here (RFC 6455 §5.4)
        assert out.error is None and out.closed
        assert ours[:-1] == ws_events and ours[-1][:2] == ("control", OP_CLOSE)
        return
    assert ours == ws_events
    assert (out.error[0] if out.error else None) == ws_code, (out.error, ws_exc)


@pytest.mark.parametrize(
    "frames, limit",
    [
        ([raw(0x82, bytes(301))], 300),
        ([raw(0x02, bytes(200)), raw(0x80, bytes(101))], 300),
        ([raw(0x82, bytes(300))], 300),
    ],
    ids=["single", "fragmented", "at-the-limit"],
)
def test_message_limit_agrees_with_websockets(frames: Sequence[bytes], limit: int) -> None:
    stream = b"".join(frames)
    proto = Protocol(Side.SERVER, max_size=limit)
    proto.receive_data(stream)
    ws_code = proto.close_sent.code if proto.close_sent is not None else None
    assert isinstance(proto.parser_exc, PayloadTooBig) == (ws_code == 1009)
    out = run([stream], max_message_size=limit)
    assert (out.error[0] if out.error else None) == ws_code


def test_close_payload_checks_agree_with_websockets() -> None:
    for code in [*range(0, 5100), 65535]:
        payload = code.to_bytes(2, "big") + b"r"
        try:
            Close.parse(payload)
            ws_ok = True
        except ProtocolError:
            ws_ok = False
        out = run([raw(0x88, payload)])
        assert (out.error is None) == ws_ok, code
        assert out.error is None or out.error[0] == 1002

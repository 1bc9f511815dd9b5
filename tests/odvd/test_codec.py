"""The Envelope and payload codec against the bytes real libcluon produced (od4-wire.md §7), and fuzzing."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from odvd import (
    EncodeError,
    Envelope,
    FrameError,
    TimeStamp,
    decode_frame,
    default_message_set,
    encode_frame,
    frame_extent,
    frame_payload,
    iter_frames,
    split_frames,
)
from odvd.codec import MAX_FRAME_OVERHEAD, MAX_FRAME_SIZE, decode_envelope, frame_size, is_frame
from odvd.errors import PayloadError, UnknownMessageError
from odvd.messages import MessageSet
from odvd.relay import FrameRelay
from odvd.schema import MessageSpec, parse_odvd

ms = default_message_set()

# V1: a GeodeticWgs84Reading(57.7, 11.9) sent by pycluon's OD4Session (real libcluon), captured from the socket.
V1 = bytes.fromhex(
    "0da4360000 0826 1212 099a99999999d94c40 19cdcccccccccc2740"
    "1a0a 08808290d90c 1080890f 2204 0800 1000 2a0a 08808290d90c 10c09a0c 3003".replace(" ", "")
)


def test_v1_envelope_is_byte_identical_to_libcluon() -> None:
    msg = ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=57.7, longitude=11.9)
    env = ms.envelope(msg, sender_stamp=3, sent=TimeStamp(1704067200, 123456), sample=TimeStamp(1704067200, 100000))
    assert encode_frame(env) == V1
    back = decode_frame(V1)
    assert back == env
    decoded = ms.unpack(back)
    assert (decoded.latitude, decoded.longitude) == (57.7, 11.9)


@pytest.mark.parametrize(
    ("name", "fields", "hexbytes"),
    [
        (
            "opendlv.proxy.GeodeticWgs84Reading",
            {"latitude": 57.7, "longitude": 11.9},
            "099a99999999d94c4019cdcccccccccc2740",
        ),
        ("opendlv.proxy.GeodeticWgs84Reading", {}, "090000000000000000190000000000000000"),
        ("opendlv.proxy.GeodeticHeadingReading", {"northHeading": 1.5}, "0d0000c03f"),
        ("opendlv.proxy.GroundSpeedReading", {"groundSpeed": 12.5}, "0d00004841"),
        (
            "opendlv.proxy.AccelerationReading",
            {"accelerationX": 0.5, "accelerationY": -1, "accelerationZ": 9.81},
            "0d0000003f15000080bf1dc3f51c41",
        ),
        ("opendlv.proxy.PedalPositionRequest", {"position": 0.25}, "0d0000803e"),
        ("opendlv.proxy.GroundDecelerationRequest", {"groundDeceleration": 2.0}, "0d00000040"),
        ("opendlv.proxy.SwitchStateReading", {"state": -1}, "0801"),
        ("opendlv.proxy.SwitchStateReading", {"state": 300}, "08d804"),
        ("opendlv.system.LogMessage", {}, "08061200"),
        ("opendlv.system.SignalStatusMessage", {"code": -2, "description": "ok"}, "080312026f6b"),
        ("opendlv.proxy.PulseWidthModulationRequest", {"dutyCycleNs": 1500000}, "08e0c65b"),
        ("cluon.data.TimeStamp", {"seconds": -1, "microseconds": 999999}, "080110fe887a"),
    ],
)
def test_v2_payloads_match_libcluon(name: str, fields: dict[str, object], hexbytes: str) -> None:
    msg = ms.new(name, **fields)
    assert ms.encode(msg).hex() == hexbytes
    back = ms.decode(name, bytes.fromhex(hexbytes))
    assert ms.encode(back).hex() == hexbytes


def test_v2_empty_envelope_frame() -> None:
    assert encode_frame(Envelope(0)).hex() == "0da4180000080012001a04080010002204080010002a04080010003000"


def test_v3_libcluon_unit_test_vector() -> None:
    payload = ms.encode(ms.new("cluon.data.TimeStamp", seconds=3, microseconds=4))
    env = Envelope(12, payload, TimeStamp(1, 2), TimeStamp(10, 20), TimeStamp(100, 200), 2)
    expected = bytes.fromhex(
        "0da41e0000 0818 1204 08061008 1a04 08021004 2204 08141028 2a06 08c801 109003 3002".replace(" ", "")
    )
    assert encode_frame(env) == expected
    assert decode_frame(expected) == env


def test_d1_missing_field_takes_odvd_default() -> None:
    env = decode_frame(bytes.fromhex("0da4050000089e111200"))
    msg = ms.unpack(env)
    assert env.data_type == 1103
    assert (msg.level, msg.description) == (6, "")


def test_d2_signed_field_sent_without_zigzag_decodes_as_libcluon() -> None:
    msg = ms.unpack(decode_frame(bytes.fromhex("0da410000008a010120b08ffffffffffffffffff01")))
    assert msg.state == -32768


def test_d3_first_duplicate_field_wins() -> None:
    msg = ms.unpack(decode_frame(bytes.fromhex("0da41600000826121209000000000000f03f090000000000000040")))
    assert (msg.latitude, msg.longitude) == (1.0, 0.0)


def test_d4_fields_in_reverse_order() -> None:
    env = decode_frame(bytes.fromhex("0da422000030072a0808808290d90c100a121219cdcccccccccc2740099a99999999d94c400826"))
    assert (env.data_type, env.sender_stamp) == (19, 7)
    assert env.sample == TimeStamp(1704067200, 5)
    assert env.sent == TimeStamp(0, 0) and env.received == TimeStamp(0, 0)
    msg = ms.unpack(env)
    assert (msg.latitude, msg.longitude) == (57.7, 11.9)


def test_first_wins_in_envelope_and_nested_messages() -> None:
    # dataType twice (19 then 1046), senderStamp twice: libcluon keeps the first of each.
    raw = b"\x08\x26\x08\xac\x10\x30\x05\x30\x09"
    env = decode_envelope(raw)
    assert (env.data_type, env.sender_stamp) == (19, 5)
    # A nested status whose whoami appears twice inside NeighbourState.
    inner = b"\x0a\x03abc\x0a\x03xyz"
    payload = b"\x0a" + bytes([len(inner)]) + inner + b"\x10\x07"
    msg = ms.decode("cic.NeighbourState", payload)
    assert msg.status.whoami == "abc"
    assert msg.nodeId == 7


def test_narrow_integer_out_of_range_is_truncated_like_libcluon() -> None:
    # uint8 connectionStatus sent as 300 (canonical varint): libcluon keeps the low 8 bits (44).
    payload = b"\x68" + bytes([0xAC, 0x02])
    msg = ms.decode("cic.VehicleStatus", payload)
    assert msg.connectionStatus == 300 & 0xFF


def test_encode_rejects_out_of_range_narrow_integer() -> None:
    with pytest.raises(EncodeError):
        ms.encode(ms.new("opendlv.proxy.SwitchStateReading", state=40000))


def test_frame_size_limit() -> None:
    big = ms.new("opendlv.system.LogMessage", description="x" * (MAX_FRAME_SIZE - 40))
    with pytest.raises(EncodeError):
        ms.frame(big)
    ok = ms.new("opendlv.system.LogMessage", description="x" * (MAX_FRAME_SIZE - 60))
    frame = ms.frame(ok)
    assert len(frame) <= MAX_FRAME_SIZE
    assert ms.unpack(decode_frame(frame)).description == ok.description


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"\x0d",
        b"\x0d\xa4\x05\x00",
        b"\x0c\xa4\x00\x00\x00",
        b"\x0d\xa5\x00\x00\x00",
        b"\x0d\xa4\x10\x00\x00\x08\x26",
        b"\x0d\xa4\xff\xff\xff" + b"\x00" * 100,
    ],
)
def test_bad_frames_raise_frame_error(data: bytes) -> None:
    with pytest.raises(FrameError):
        decode_frame(data)


def test_trailing_bytes_after_a_datagram_frame_are_ignored() -> None:
    assert decode_frame(V1 + b"garbage") == decode_frame(V1)


def test_iter_frames_reads_back_to_back_frames_and_rejects_a_cut_tail() -> None:
    frames = [
        ms.frame(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=float(i)), sender_stamp=i) for i in range(5)
    ]
    buf = b"".join(frames)
    assert [e.sender_stamp for e in iter_frames(buf)] == list(range(5))
    got = []
    with pytest.raises(FrameError):
        for e in iter_frames(buf[:-3]):
            got.append(e.sender_stamp)
    assert got == [0, 1, 2, 3]


# --- property tests ------------------------------------------------------------------------------

_INT_LIMITS = {
    "int8": (-(2**7), 2**7 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint8": (0, 255),
    "uint16": (0, 65535),
    "uint32": (0, 2**32 - 1),
    "uint64": (0, 2**64 - 1),
    "char": (0, 255),
}


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _field_strategy(ftype: str) -> st.SearchStrategy[object]:
    if ftype in _INT_LIMITS:
        lo, hi = _INT_LIMITS[ftype]
        return st.integers(lo, hi)
    if ftype == "bool":
        return st.booleans()
    if ftype == "float":
        return st.floats(width=32, allow_nan=False)
    if ftype == "double":
        return st.floats(allow_nan=False)
    if ftype == "string":
        return st.text(max_size=40)
    if ftype == "bytes":
        return st.binary(max_size=40)
    return _message_strategy(ms.spec(ftype))


def _message_strategy(spec: MessageSpec) -> st.SearchStrategy[dict[str, object]]:
    return st.fixed_dictionaries({f.name: _field_strategy(f.type) for f in spec.fields})


@pytest.mark.parametrize("name", ms.names)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.data(),
    stamp=st.integers(0, 2**32 - 1),
    sec=st.integers(-(2**31), 2**31 - 1),
    usec=st.integers(-(2**31), 2**31 - 1),
)
def test_round_trip_every_message_type(name: str, data: st.DataObject, stamp: int, sec: int, usec: int) -> None:
    values = data.draw(_message_strategy(ms.spec(name)))
    msg = ms.from_dict(name, values)
    env = ms.envelope(msg, sender_stamp=stamp, sent=TimeStamp(sec, usec), sample=TimeStamp(usec, sec))
    frame = encode_frame(env)
    back_env = decode_frame(frame)
    assert back_env == env
    back = ms.unpack(back_env)
    assert ms.encode(back) == env.payload
    assert ms.to_dict(back) == ms.to_dict(msg)


def test_every_field_is_written_even_when_zero() -> None:
    for name in ms.names:
        spec = ms.spec(name)
        payload = ms.encode(ms.cls(name)())
        # Walk the top-level fields: every declared id appears exactly once, in declaration order.
        ids = []
        pos = 0
        from odvd.codec import read_uvarint, skip_field

        while pos < len(payload):
            key, pos = read_uvarint(payload, pos, len(payload))
            ids.append(key >> 3)
            pos = skip_field(payload, pos, len(payload), key & 7)
        assert ids == [f.id for f in spec.fields], name


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_frame_error(data: bytes) -> None:
    for candidate in (data, b"\x0d\xa4" + len(data).to_bytes(3, "little") + data):
        try:
            env = decode_frame(candidate)
        except FrameError:
            continue
        for name in (
            "opendlv.proxy.GeodeticWgs84Reading",
            "cic.VehicleStatus",
            "cic.NeighbourState",
            "opendlv.system.LogMessage",
        ):
            try:
                ms.decode(name, env.payload)
            except FrameError:
                pass


@settings(max_examples=400, deadline=None)
@given(pos=st.integers(0, len(V1) - 1), value=st.integers(0, 255), cut=st.integers(0, len(V1)))
def test_mutated_frames_raise_only_frame_error(pos: int, value: int, cut: int) -> None:
    data = bytearray(V1)
    data[pos] = value
    for candidate in (bytes(data), bytes(data[:cut])):
        try:
            env = decode_frame(candidate)
        except FrameError:
            continue
        try:
            msg = ms.decode(19, env.payload)
        except FrameError:
            continue
        assert isinstance(msg.latitude, float)


# --- the one-parse path (Envelope and payload together) must agree with the two-step path ------------


@pytest.mark.parametrize("name", ms.names)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), stamp=st.integers(0, 2**32 - 1))
def test_decode_frame_agrees_with_two_steps(name: str, data: st.DataObject, stamp: int) -> None:
    msg = ms.from_dict(name, data.draw(_message_strategy(ms.spec(name))))
    frame = ms.frame(msg, sender_stamp=stamp)
    env, got = ms.decode_frame(frame)
    assert env == decode_frame(frame)
    assert got is not None and ms.to_dict(got) == ms.to_dict(ms.unpack(env))


@settings(max_examples=300, deadline=None)
@given(pos=st.integers(0, len(V1) - 1), value=st.integers(0, 255))
def test_decode_frame_on_mutated_frames_matches_the_two_step_path(pos: int, value: int) -> None:
    data = bytearray(V1)
    data[pos] = value
    frame = bytes(data)
    try:
        env2 = decode_frame(frame)
    except FrameError:
        with pytest.raises(FrameError):
            ms.decode_frame(frame)
        return
    try:
        msg2 = ms.unpack(env2)
    except FrameError:
        with pytest.raises(PayloadError) as err:
            ms.decode_frame(frame)
        assert err.value.envelope == env2
        return
    except UnknownMessageError:
        env, msg = ms.decode_frame(frame)
        assert env == env2 and msg is None
        return
    env, msg = ms.decode_frame(frame)
    assert env == env2 and ms.to_dict(msg) == ms.to_dict(msg2)


def test_decode_frame_applies_first_wins_and_narrow_rules() -> None:
    d3 = bytes.fromhex("0da41600000826121209000000000000f03f090000000000000040")
    env, msg = ms.decode_frame(d3)
    assert (msg.latitude, msg.longitude) == (1.0, 0.0)
    d2 = bytes.fromhex("0da410000008a010120b08ffffffffffffffffff01")
    assert ms.decode_frame(d2)[1].state == -32768


@settings(max_examples=400, deadline=None)
@given(pos=st.integers(0, len(V1) - 1), value=st.integers(0, 255), cut=st.integers(-3, 8))
def test_is_frame_is_frame_extent_of_the_whole_buffer(pos: int, value: int, cut: int) -> None:
    data = bytearray(V1)
    data[pos] = value
    buf = bytes(data[: len(data) - cut]) if cut >= 0 else bytes(data) + b"\x00" * -cut
    try:
        whole = frame_extent(buf) == len(buf)
    except FrameError:
        whole = False
    assert is_frame(buf) is whole
    assert is_frame(V1) and not is_frame(b"") and not is_frame(V1[:4])
    big = b"\x0d\xa4" + (MAX_FRAME_SIZE - 4).to_bytes(3, "little") + bytes(MAX_FRAME_SIZE - 4)
    assert not is_frame(big)  # over the OD4 limit, as frame_extent says


# --- a relay's one-parse path (odvd.relay) must agree with decode_frame + reframe, frame for frame ---------

_NATIVE = [n for n in ms.names if ms._codec(n).native]


def _general_reframe(frame: bytes, stamp: int, received_us: int) -> tuple[dict[str, object], bytes] | None:
    """What the general path makes of a frame: the message and the bytes a relay forwards, or None."""
    try:
        env, msg = ms.decode_frame(frame)
    except FrameError:
        return None
    if msg is None:
        return None
    return ms.to_dict(msg), ms.reframe(env, msg, sender_stamp=stamp, received=TimeStamp.from_micros(received_us))


def _relayed(relay: FrameRelay, frame: bytes, stamp: int, received_us: int) -> tuple[dict[str, object], bytes] | None:
    parsed = relay.parse(frame)
    if parsed is None:
        return None
    return ms.to_dict(parsed.serializedData), FrameRelay.reframe(parsed, stamp, received_us)


@pytest.mark.parametrize("name", _NATIVE)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), stamp=st.integers(0, 2**32 - 1), received_us=st.integers(0, 2**31 * 10**6 - 1))
def test_relay_takes_every_complete_frame_and_forwards_the_general_paths_bytes(
    name: str, data: st.DataObject, stamp: int, received_us: int
) -> None:
    msg = ms.from_dict(name, data.draw(_message_strategy(ms.spec(name))))
    frame = ms.frame(msg, sender_stamp=7, sent=TimeStamp(5, 6), sample=TimeStamp(3, 4))
    relay = FrameRelay(ms, name)
    got = _relayed(relay, frame, stamp, received_us)
    assert got is not None, "a frame as libcluon writes it takes the fast path"
    assert got == _general_reframe(frame, stamp, received_us)
    parsed = relay.parse(frame)
    assert FrameRelay.times(parsed) == (5, 6, 3, 4)


_STATUS = ms.frame(
    ms.new("cic.VehicleStatus", whoami="XC90", vehicleType=1, latitude=57.7, localSequence=300, controlMode=2),
    sender_stamp=9,
    sent=TimeStamp(1_700_000_000, 5),
    sample=TimeStamp(1_700_000_000, 1),
)
_RELAY = FrameRelay(ms, "cic.VehicleStatus")


@settings(max_examples=600, deadline=None)
@given(pos=st.integers(0, len(_STATUS) - 1), value=st.integers(0, 255), cut=st.integers(0, 8))
@example(pos=8, value=185, cut=0)  # serializedData's tag turned into an unknown field's: no payload at all
def test_relay_on_mutated_frames_agrees_with_the_general_path_or_declines(pos: int, value: int, cut: int) -> None:
    data = bytearray(_STATUS)
    data[pos] = value
    frame = bytes(data[: len(data) - cut])
    got = _relayed(_RELAY, frame, 3, 1_800_000_000_000_000)
    if got is not None:  # taken: exactly what the general path forwards
        assert got == _general_reframe(frame, 3, 1_800_000_000_000_000)


def _with_payload(payload: bytes, data_type: int = 7402) -> bytes:
    return frame_payload(data_type, payload, sender_stamp=1, sent=TimeStamp(1, 2), sample=TimeStamp(3, 4))


def test_relay_declines_what_only_the_general_path_decides() -> None:
    payload = ms.encode(ms.new("cic.VehicleStatus", whoami="XC90", vehicleType=1, localSequence=5))
    assert payload[:10] == b"\x0a\x04XC90\x10\x01\x18\x00"  # whoami, vehicleType = 1, automation = 0
    status_id = ms.id_of("cic.VehicleStatus")
    assert _RELAY.parse(_with_payload(payload, status_id)) is not None
    declined = {
        "another dataType": _with_payload(payload, ms.id_of("cic.TrafficUpdate")),
        "a field twice (libcluon keeps the first)": _with_payload(payload + b"\x10\x02", status_id),
        "a field missing": _with_payload(payload[:8] + payload[10:], status_id),
        "a uint8 over 255 (libcluon truncates it)": _with_payload(
            payload[:6] + b"\x10\x81\x02" + payload[8:], status_id
        ),
        "a string that is not UTF-8": _with_payload(payload.replace(b"XC90", b"XC\xff0"), status_id),
        "a header that does not match the datagram": _with_payload(payload, status_id) + b"\x00",
        "a truncated frame": _with_payload(payload, status_id)[:-1],
    }
    for why, frame in declined.items():
        assert _RELAY.parse(frame) is None, why
    # an unknown field is parsed, and not forwarded (libcluon skips unknown ids)
    unknown = _with_payload(payload + b"\xf8\x07\x01", status_id)
    parsed = _RELAY.parse(unknown)
    assert parsed is not None
    general = _general_reframe(unknown, 1, 0)
    assert general is not None
    assert FrameRelay.reframe(parsed, 1, 0) == general[1]
    assert b"\xf8\x07" not in general[1]


def test_relay_refuses_values_that_do_not_fit_and_types_protobuf_cannot_write() -> None:
    parsed = _RELAY.parse(_STATUS)
    with pytest.raises(EncodeError):
        FrameRelay.reframe(parsed, 2**32, 0)
    with pytest.raises(EncodeError):
        FrameRelay.reframe(parsed, 1, 2**31 * 10**6)
    non_native = [n for n in ms.names if not ms._codec(n).native]
    if non_native:
        with pytest.raises(ValueError):
            FrameRelay(ms, non_native[0])


# --- the exported fast paths: frame a payload, pre-encoded sub-messages, frame extents ---------------------


@settings(max_examples=200, deadline=None)
@given(
    dt=st.integers(-(2**31), 2**31 - 1),
    payload=st.binary(max_size=300),
    stamp=st.integers(0, 2**32 - 1),
    ts=st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 6),
)
def test_frame_payload_equals_the_envelope_path(dt: int, payload: bytes, stamp: int, ts: tuple[int, ...]) -> None:
    sent, received, sample = TimeStamp(*ts[0:2]), TimeStamp(*ts[2:4]), TimeStamp(*ts[4:6])
    fast = frame_payload(dt, payload, sender_stamp=stamp, sent=sent, received=received, sample=sample)
    assert fast == encode_frame(Envelope(dt, payload, sent, received, sample, stamp))
    assert decode_frame(fast) == Envelope(dt, payload, sent, received, sample, stamp)


def test_frame_payload_refuses_what_libcluon_would_not_send() -> None:
    with pytest.raises(EncodeError, match="over the OD4 limit"):
        frame_payload(19, b"x" * MAX_FRAME_SIZE)
    with pytest.raises(EncodeError, match="senderStamp"):
        frame_payload(19, b"", sender_stamp=2**32)
    with pytest.raises(EncodeError, match="dataType"):
        frame_payload(2**31, b"")
    # the largest frame that fits is sent
    big = frame_payload(19, b"x" * (MAX_FRAME_SIZE - 40))
    assert len(big) <= MAX_FRAME_SIZE and frame_extent(big) == len(big)


def test_message_set_frame_is_the_envelope_path() -> None:
    msg = ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=57.7, longitude=11.9)
    ts = TimeStamp(1704067200, 123456)
    assert ms.frame(msg, sender_stamp=3, sent=ts, sample=TimeStamp(1704067200, 100000))[11:] == V1[11:]
    assert encode_frame(ms.envelope(msg, sender_stamp=3, sent=ts)) == ms.frame(msg, sender_stamp=3, sent=ts)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_encode_fields_with_a_pre_encoded_sub_message(data: st.DataObject) -> None:
    """A nested message given as its bytes is copied in as it is: the result is the codec's own encoding."""
    status = ms.from_dict("cic.VehicleStatus", data.draw(_message_strategy(ms.spec("cic.VehicleStatus"))))
    rest = data.draw(_message_strategy(ms.spec("cic.NeighbourState")))
    rest.pop("status")
    whole = ms.from_dict("cic.NeighbourState", {**rest, "status": ms.to_dict(status)})
    assert ms.encode_fields("cic.NeighbourState", status=ms.encode(status), **rest) == ms.encode(whole)
    # and as a message object, too
    assert ms.encode_fields("cic.NeighbourState", status=status, **rest) == ms.encode(whole)


def test_encode_fields_defaults_and_errors() -> None:
    # fields not given take their ODVD default (LogMessage.level is 6 by default)
    assert ms.encode_fields("opendlv.system.LogMessage") == bytes.fromhex("08061200")
    assert ms.encode_fields("cic.NeighbourState") == ms.encode(ms.new("cic.NeighbourState"))
    # pre-encoded bytes go in as they are, even empty ones (a nested message with no field on the wire)
    assert ms.encode_fields("cic.NeighbourState", status=b"").startswith(b"\x0a\x00\x10")
    with pytest.raises(EncodeError, match="no field 'nope'"):
        ms.encode_fields("cic.NeighbourState", nope=1)
    with pytest.raises(EncodeError):
        ms.encode_fields("cic.NeighbourState", nodeId=-1)
    with pytest.raises(EncodeError):
        ms.encode_fields("cic.NeighbourState", status=1.5)


def test_frame_extent_reads_a_stream_of_frames() -> None:
    frames = V1 + encode_frame(Envelope(1)) + V1
    pos, sizes = 0, []
    while pos < len(frames):
        # every prefix of the next frame says "not yet"; the whole frame gives its size
        size = frame_extent(frames, pos)
        assert size is not None
        assert all(frame_extent(frames[: pos + k], pos) is None for k in range(size))
        sizes.append(size)
        pos += size
    assert sizes == [len(V1), len(encode_frame(Envelope(1))), len(V1)]
    starts = [0, sizes[0], sizes[0] + sizes[1]]
    assert list(split_frames(frames)) == [(a + 5, a + n) for a, n in zip(starts, sizes, strict=True)]
    with pytest.raises(FrameError, match="magic"):
        frame_extent(b"\x0d\xa5")
    with pytest.raises(FrameError, match="magic"):
        frame_extent(b"\x0e")
    with pytest.raises(FrameError, match="over the OD4 limit"):
        frame_extent(b"\x0d\xa4\xff\xff\x00")


# --- protobuf's serializer as a fast path of the libcluon encoder --------------------------------------


@pytest.mark.parametrize("name", ms.names)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_the_native_fast_path_writes_the_compiled_encoders_bytes(name: str, data: st.DataObject) -> None:
    """MessageSet.encode lets protobuf serialize a message that has every field present (odvd.pool); for
    every message type, that must be byte for byte what the compiled libcluon encoder writes."""
    codec = ms._codec(name)
    msg = ms.from_dict(name, data.draw(_message_strategy(ms.spec(name))))
    compiled = codec.encode(msg)
    assert ms.encode(msg) == compiled
    if codec.native:
        assert msg.IsInitialized() and msg.SerializeToString() == compiled  # the fast path was taken
    # decoded from libcluon's bytes with an unknown field added: the unknown field never comes back
    decoded = ms.decode(name, compiled + b"\xf8\x7f\x05")  # field 4095, varint 5
    assert ms.encode(decoded) == compiled


def test_the_fast_path_is_not_taken_for_partial_messages_or_out_of_range_values() -> None:
    partial = ms.new("cic.VehicleStatus", whoami="XC90")  # the others absent: libcluon writes them anyway
    assert not partial.IsInitialized()
    assert ms.encode(partial) == ms._codec("cic.VehicleStatus").encode(partial)
    full = ms.decode("cic.VehicleStatus", ms.encode(partial))
    assert full.IsInitialized()
    full.vehicleType = 300  # uint8: out of range, the compiled encoder refuses it
    with pytest.raises(EncodeError, match="out of range"):
        ms.encode(full)
    # a message type declared out of id order keeps the compiled encoder
    odd = MessageSet([parse_odvd("message T [id = 7] { uint32 b [id = 2]; uint32 a [id = 1]; }", "t.odvd")])
    t = odd.new("T", a=1, b=2)
    assert not odd._codec("T").native and odd.encode(t) == bytes.fromhex("10020801")


# --- MessageSet.encode_fields: protobuf's serializer for native types, the compiled encoder otherwise -----
def _odd_value(ftype: str) -> st.SearchStrategy[object]:
    """A field value as a caller might pass it: right, out of range, or of another type."""
    return st.one_of(
        _field_strategy(ftype) if not ms._codecs.get(ftype) else st.binary(max_size=20),
        st.integers(-(2**65), 2**65),
        st.booleans(),
        st.floats(),
        st.text(max_size=5),
        st.sampled_from(["\udc80", b"\xff", None, 3.0]),
    )


def _compiled_encode_fields(name: str, values: dict[str, object]) -> object:
    """What encode_fields gives with the compiled libcluon encoder only: the payload, or EncodeError."""
    from types import SimpleNamespace

    codec = ms._codec(name)
    try:
        return codec.encode(SimpleNamespace(**{**codec.defaults, **values}))
    except Exception:
        return EncodeError


@pytest.mark.parametrize("name", [n for n in ms.names if ms._codec(n).fields_plan is not None])
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_encode_fields_fast_path_writes_the_compiled_encoders_bytes(name: str, data: st.DataObject) -> None:
    spec = ms.spec(name)
    right = data.draw(st.booleans())
    values = {
        f.name: data.draw(_field_strategy(f.type) if right and not f.is_message else _odd_value(f.type))
        for f in spec.fields
        if data.draw(st.booleans())
    }
    for f in spec.fields:
        if f.is_message and f.name in values and right:
            values[f.name] = ms.encode(ms.from_dict(f.type, data.draw(_message_strategy(ms.spec(f.type)))))
    try:
        got: object = ms.encode_fields(name, **values)
    except EncodeError:
        got = EncodeError
    assert got == _compiled_encode_fields(name, values)


def test_encode_fields_takes_the_fast_path_for_the_replayed_neighbour_state() -> None:
    from odvd import messages

    codec = ms._codec("cic.NeighbourState")
    assert codec.fields_plan is not None
    values = {**codec.defaults, "status": b"\x0a\x02ab", "nodeId": 3, "globalTimestamp": -5, "active": True}
    assert messages._encode_planned(codec, codec.fields_plan, values) == _compiled_encode_fields(
        "cic.NeighbourState", values
    )
    assert messages._encode_planned(codec, codec.fields_plan, {**values, "clockStatus": 256}) is None  # uint8
    assert messages._encode_planned(codec, codec.fields_plan, {**values, "nodeId": 2**32}) is None
    assert messages._encode_planned(codec, codec.fields_plan, {**values, "active": 1}) is None  # not a bool


_I32 = st.integers(-(2**31), 2**31 - 1)
_TS = st.builds(TimeStamp, _I32 | st.sampled_from([2**31, -(2**31) - 1]), _I32)


@settings(max_examples=300, deadline=None)
@given(
    st.integers(-(2**31), 2**31 - 1) | st.sampled_from([2**31, -(2**31) - 1]),
    st.integers(0, 64) | st.integers(MAX_FRAME_SIZE - 100, MAX_FRAME_SIZE),
    _TS,
    _TS,
    _TS,
    st.integers(0, 2**32 - 1) | st.sampled_from([-1, 2**32]),
)
def test_frame_size_is_the_encoded_size_and_refuses_what_encoding_refuses(
    dt: int, n: int, sent: TimeStamp, received: TimeStamp, sample: TimeStamp, stamp: int
) -> None:
    """What hands Envelopes to a sender checks them with frame_size: it must say what encode_frame would."""
    env = Envelope(dt, b"p" * n, sent, received, sample, stamp)
    try:
        want: int | None = len(encode_frame(env))
    except EncodeError:
        want = None
    try:
        got: int | None = frame_size(env)
    except EncodeError:
        got = None
    assert got == want


def test_a_payload_within_the_overhead_bound_always_fits() -> None:
    worst = TimeStamp(-(2**31), -(2**31))
    env = Envelope(-(2**31), b"x" * (MAX_FRAME_SIZE - MAX_FRAME_OVERHEAD), worst, worst, worst, 2**32 - 1)
    assert len(encode_frame(env)) == frame_size(env) == MAX_FRAME_SIZE  # the bound is tight
    env.payload += b"x"
    with pytest.raises(EncodeError):
        frame_size(env)

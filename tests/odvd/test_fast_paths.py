"""The fast paths of the wire layer, held byte for byte to the general encoder and decoder they stand in for.

* the frame encoder (``codec._frame``, ``frame_now``, ``MessageSet.framed_now``: what every send runs)
  against ``frame_bytes(_envelope_bytes(...))``, at the varint-width edges of every field;
* ``MessageSet.decode_frame``'s layout-mask path for fixed-size message types against the two-step
  first-wins decoder, on valid frames and on mutated ones.
"""

from __future__ import annotations

import time
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from odvd import EncodeError, FrameError, TimeStamp, decode_frame, default_message_set
from odvd.codec import _ZERO_TS, _envelope_bytes, _frame, frame_bytes, frame_now
from odvd.errors import PayloadError
from odvd.messages import DEFAULT_ODVD_FILES, MessageSet
from odvd.varint import uvarint, zigzag
from tests.odvd.test_codec import V1, _message_strategy

ms = default_message_set()
FIXED = [n for n in ms.names if ms._codec(n).fixed is not None]

INT32 = (-(2**31), 2**31 - 1)


# values on both sides of every varint-width edge: zigzag (int32) crosses a width at +-2**6, 2**13, ...
INT32_EDGES = st.sampled_from(
    sorted({0, 1, -1, *INT32} | {v for k in (6, 13, 20, 27) for v in (2**k - 1, 2**k, -(2**k), -(2**k) - 1)})
)
UINT32_EDGES = st.sampled_from(sorted({0, 1, 2**32 - 1} | {v for k in (7, 14, 21, 28) for v in (2**k - 1, 2**k)}))
int32s = st.one_of(INT32_EDGES, st.integers(*INT32))
uint32s = st.one_of(UINT32_EDGES, st.integers(0, 2**32 - 1))
timestamps = st.one_of(
    st.just(TimeStamp(0, 0)),
    st.builds(TimeStamp, int32s, st.one_of(st.integers(0, 999_999), int32s)),
)
payloads = st.one_of(
    st.binary(max_size=200),
    st.sampled_from([127, 128, 16383, 16384]).map(bytes),  # the length's varint widths
)


def _general(dt: int, payload: bytes, sent: TimeStamp, received: TimeStamp, sample: TimeStamp, stamp: int) -> bytes:
    return frame_bytes(_envelope_bytes(dt, payload, sent, received, sample, stamp))


@settings(max_examples=400, deadline=None)
@given(dt=int32s, payload=payloads, sent=timestamps, received=timestamps, sample=timestamps, stamp=uint32s)
def test_fast_frame_encoder_writes_the_general_encoders_bytes(
    dt: int, payload: bytes, sent: TimeStamp, received: TimeStamp, sample: TimeStamp, stamp: int
) -> None:
    assert _frame(dt, payload, sent, received, sample, stamp) == _general(dt, payload, sent, received, sample, stamp)
    # the one-timestamp shortcut (sample is sent)
    assert _frame(dt, payload, sent, received, sent, stamp) == _general(dt, payload, sent, received, sent, stamp)


@settings(max_examples=200, deadline=None)
@given(
    dt=st.one_of(st.integers(-(2**40), 2**40), int32s),
    stamp=st.one_of(st.integers(-(2**40), 2**40), uint32s),
    sent=st.builds(TimeStamp, st.integers(-(2**40), 2**40), st.integers(-(2**40), 2**40)),
)
def test_fast_frame_encoder_refuses_what_the_general_encoder_refuses(dt: int, stamp: int, sent: TimeStamp) -> None:
    try:
        want: bytes | None = _general(dt, b"x", sent, _ZERO_TS, sent, stamp)
    except EncodeError:
        want = None
    if want is None:
        with pytest.raises(EncodeError):
            _frame(dt, b"x", sent, _ZERO_TS, sent, stamp)
    else:
        assert _frame(dt, b"x", sent, _ZERO_TS, sent, stamp) == want


def test_fast_frame_encoder_refuses_a_frame_over_the_limit_where_the_general_one_does() -> None:
    for n in range(65507 - 40, 65507 - 10):
        payload = bytes(n)
        try:
            want: bytes | None = _general(19, payload, TimeStamp(1, 2), _ZERO_TS, TimeStamp(1, 2), 3)
        except EncodeError:
            want = None
        if want is None:
            with pytest.raises(EncodeError):
                _frame(19, payload, TimeStamp(1, 2), _ZERO_TS, TimeStamp(1, 2), 3)
            with pytest.raises(EncodeError):
                frame_now(19, payload, 3, None)
        else:
            assert _frame(19, payload, TimeStamp(1, 2), _ZERO_TS, TimeStamp(1, 2), 3) == want


# microseconds at each width of their zigzag varint (1, 2, 3 bytes), seconds at the 2038 edge and today
_NOW_US = [0, 63, 64, 8191, 8192, 999_999]
_NOW_S = [0, 1, 63, 64, 1_704_067_200, 2**31 - 1]


@pytest.mark.parametrize("sec", _NOW_S)
@pytest.mark.parametrize("usec", _NOW_US)
@pytest.mark.parametrize("sample", [None, TimeStamp(0, 0), TimeStamp(1_700_000_000, 5), TimeStamp(-1, -1)])
def test_frame_now_is_the_general_frame_of_now(
    monkeypatch: pytest.MonkeyPatch, sec: int, usec: int, sample: TimeStamp | None
) -> None:
    monkeypatch.setattr(time, "time_ns", lambda: (sec * 1_000_000 + usec) * 1000 + 999)
    payload = ms.encode(ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=57.7, longitude=11.9))
    for stamp in (0, 127, 128, 2**32 - 1):
        frame, env = frame_now(19, payload, stamp, sample)
        now = TimeStamp(sec, usec)
        want_sample = now if sample is None or sample.is_zero() else sample
        assert env.sent == now and env.sample == want_sample and env.received == TimeStamp(0, 0)
        assert env.data_type == 19 and env.payload == payload and env.sender_stamp == stamp
        assert frame == _general(19, payload, now, _ZERO_TS, want_sample, stamp)
        assert decode_frame(frame) == env


@pytest.mark.parametrize("name", ms.names)
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), stamp=uint32s)
def test_framed_now_is_the_message_sets_frame_and_envelope(name: str, data: st.DataObject, stamp: int) -> None:
    msg = ms.from_dict(name, data.draw(_message_strategy(ms.spec(name))))
    frame, env = ms.framed_now(msg, stamp, None)
    assert frame == ms.frame(msg, sender_stamp=stamp, sent=env.sent, sample=env.sample)
    assert env == ms.envelope(msg, sender_stamp=stamp, sent=env.sent, sample=env.sample)


def test_framed_now_refuses_what_encode_refuses() -> None:
    bad = ms.cls("opendlv.proxy.SwitchStateReading")(state=70000)  # int16 out of range
    with pytest.raises(EncodeError):
        ms.encode(bad)
    with pytest.raises(EncodeError):
        ms.framed_now(bad, 0, None)


# --- decode_frame's layout-mask path ----------------------------------------------------------------


def _two_step(frame: bytes) -> tuple[object, object]:
    """The general decoder: the Envelope by the first-wins rules, then the payload by its dataType."""
    env = decode_frame(frame)
    if env.data_type not in ms:
        return env, None
    return env, ms.to_dict(ms.unpack(env))


def _fast(m: MessageSet, frame: bytes) -> tuple[object, object]:
    env, msg = m.decode_frame(frame)
    return env, None if msg is None else m.to_dict(msg)


def _in_a_taken_layout(t: TimeStamp) -> bool:
    """A TimeStamp laid out as decode_frame's layout path takes it: {0, 0}-sized, or 5-byte seconds."""
    sec, usec = len(uvarint(zigzag(t.seconds))), len(uvarint(zigzag(t.microseconds)))
    return (sec, usec) == (1, 1) or sec == 5


@pytest.mark.parametrize("name", FIXED)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), stamp=uint32s, sent=timestamps, sample=timestamps)
def test_the_layout_path_decodes_what_the_general_decoder_does(
    name: str, data: st.DataObject, stamp: int, sent: TimeStamp, sample: TimeStamp
) -> None:
    msg = ms.from_dict(name, data.draw(_message_strategy(ms.spec(name))))
    frame = ms.frame(msg, sender_stamp=stamp, sent=sent, sample=sample)
    want = _two_step(frame)
    assert _fast(ms, frame) == want  # the first time: learnt (or not: a layout the path does not take)
    env, got = ms.decode_frame(frame)
    assert (env, ms.to_dict(got)) == want  # the second: taken, if the layout is one it takes
    sample = sent if sample.is_zero() else sample  # what ms.frame (od4.send) writes
    assert env.received == TimeStamp(0, 0) and env.sent == sent and env.sample == sample
    if _in_a_taken_layout(sent) and _in_a_taken_layout(sample):  # e.g. any time since 1974, or zero
        assert env._raw is frame and env._pb is None


def test_the_layout_path_takes_libcluons_own_frame() -> None:
    m = MessageSet.from_files(DEFAULT_ODVD_FILES)
    assert _fast(m, V1) == _two_step(V1)
    env, msg = m.decode_frame(V1)
    assert env._raw is V1  # the second time by the layout path
    assert msg is not None and (msg.latitude, msg.longitude) == (57.7, 11.9)
    assert env.sender_stamp == 3 and env.sent == TimeStamp(1704067200, 123456)
    assert env.sample == TimeStamp(1704067200, 100000) and env.received == TimeStamp(0, 0)


_LEARNT = MessageSet.from_files(DEFAULT_ODVD_FILES)
_LEARNT.decode_frame(V1)  # V1's layout learnt: every mutation below meets the layout path first


@settings(max_examples=1500, deadline=None)
@given(pos=st.integers(0, len(V1) - 1), value=st.integers(0, 255), cut=st.sampled_from([0, 0, 0, 1, 5]))
def test_the_layout_path_on_mutated_frames_agrees_with_the_general_decoder(pos: int, value: int, cut: int) -> None:
    data = bytearray(V1)
    data[pos] = value
    frame = bytes(data[: len(data) - cut])
    try:
        want = _two_step(frame)
    except PayloadError as exc:
        with pytest.raises(PayloadError) as err:
            _LEARNT.decode_frame(frame)
        assert err.value.envelope == exc.envelope
        return
    except FrameError:
        with pytest.raises(FrameError):
            _LEARNT.decode_frame(frame)
        return
    assert _fast(_LEARNT, frame) == want


def test_duplicates_and_reordered_fields_never_take_the_layout_path() -> None:
    # D3 (latitude twice: the first wins) and D4 (every field in reverse order), after V1's layout is learnt
    d3 = bytes.fromhex("0da41600000826121209000000000000f03f090000000000000040")
    d4 = bytes.fromhex("0da422000030072a0808808290d90c100a121219cdcccccccccc2740099a99999999d94c400826")
    for frame in (d3, d4):
        env, msg = _LEARNT.decode_frame(frame)
        assert env._raw is None
        assert (env, _LEARNT.to_dict(msg)) == _two_step(frame)
    # V1 with the payload's two fields swapped: same size, same layout of the Envelope
    swapped = bytearray(V1)
    swapped[9:27] = V1[18:27] + V1[9:18]
    env, msg = _LEARNT.decode_frame(bytes(swapped))
    assert env._raw is None and msg is not None and (msg.latitude, msg.longitude) == (57.7, 11.9)


def test_the_layout_path_reads_a_frame_with_trailing_bytes_as_the_general_path() -> None:
    env, msg = _LEARNT.decode_frame(V1 + b"\x00junk")
    assert (env, _LEARNT.to_dict(msg)) == _two_step(V1)


def test_the_layout_path_takes_any_buffer_the_general_path_takes() -> None:
    m = MessageSet.from_files(DEFAULT_ODVD_FILES)
    want = _two_step(V1)
    buffers: list[Any] = [bytearray(V1), memoryview(V1), bytearray(V1), V1, memoryview(V1)]
    for buf in buffers:  # the first one learns the layout, from a buffer that is not bytes
        env, msg = m.decode_frame(buf)
        assert (env, m.to_dict(msg)) == want

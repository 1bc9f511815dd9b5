"""The kernel filter of OD4 datagrams, run by the kernel: a real UDP socket on 127.0.0.1 with the program
attached, and frames sent to it.  What reaches the socket must be exactly the frames of the chosen
dataTypes, plus every datagram that is not laid out as libcluon writes a frame."""

from __future__ import annotations

import socket

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odvd import TimeStamp, default_message_set, frame_payload
from odvd.kfilter import MAX_TYPE_ID, MAX_TYPES, attach, detach, program

MS = default_message_set()
SENTINEL_TYPE = 1


def _pair(types: list[int]) -> tuple[socket.socket, socket.socket, tuple[str, int]]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    assert attach(rx, types)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    return rx, tx, rx.getsockname()


def _through(types: list[int], datagrams: list[bytes]) -> list[bytes]:
    """What of ``datagrams`` reaches a socket filtered for ``types`` (+ the sentinel's), in order."""
    rx, tx, addr = _pair([*types, SENTINEL_TYPE])
    sentinel = frame_payload(SENTINEL_TYPE, b"end", sent=TimeStamp(1, 0))
    with rx, tx:
        for d in datagrams:
            tx.sendto(d, addr)
        tx.sendto(sentinel, addr)
        got = []
        while (d := rx.recv(65536)) != sentinel:
            got.append(d)
    return got


def _frame(data_type: int, payload: bytes = b"\x09" + bytes(8)) -> bytes:
    return frame_payload(data_type, payload, sent=TimeStamp(1_700_000_000, 5), sender_stamp=3)


def test_frames_of_other_types_never_reach_the_socket() -> None:
    ids = [MS.id_of("opendlv.proxy.GeodeticWgs84Reading"), MS.id_of("cic.TrafficUpdate"), 0, 63, 64, 8191]
    others = [2, 19 + 1, 62, 65, 127, 128, 1030, 7402, 8190]
    frames = [_frame(t) for t in ids + others]
    assert _through(ids, frames) == frames[: len(ids)]


def test_what_is_not_a_libcluon_frame_is_passed_up_for_the_session_to_count() -> None:
    not_frames = [
        b"",  # empty
        b"junk",
        b"\x0d\xa4\x00",  # a header cut short
        b"\x0e\xa4" + _frame(2)[2:],  # bad magic
        b"\x0d\xa5" + _frame(2)[2:],
        _frame(2)[:5] + b"\x10" + _frame(2)[6:],  # field 2 first: not how libcluon writes an Envelope
        _frame(8192),  # a dataType whose zigzag varint takes three bytes: not judged here
        _frame(-1),  # well formed, dataType -1 (zigzag 1): judged, and not among the types
    ]
    assert _through([5], not_frames) == not_frames[:-1]


@settings(max_examples=60, deadline=None)
@given(
    types=st.sets(st.integers(0, MAX_TYPE_ID), min_size=1, max_size=20),
    sent=st.lists(st.integers(0, MAX_TYPE_ID + 50), max_size=30),
)
def test_the_kernel_passes_exactly_the_chosen_types(types: set[int], sent: list[int]) -> None:
    frames = [_frame(t) for t in sent]
    expect = [f for t, f in zip(sent, frames, strict=True) if t in types or t == SENTINEL_TYPE or t > MAX_TYPE_ID]
    assert _through(sorted(types), frames) == expect


def test_no_types_drops_every_frame_and_passes_the_rest() -> None:
    rx, tx, addr = _pair([])
    with rx, tx:
        for d in (_frame(1), _frame(5), b"junk"):
            tx.sendto(d, addr)
        assert rx.recv(65536) == b"junk"


def test_detach_lets_everything_through_again() -> None:
    rx, tx, addr = _pair([5])
    with rx, tx:
        tx.sendto(_frame(6), addr)
        tx.sendto(_frame(5), addr)
        assert rx.recv(65536) == _frame(5)
        detach(rx)
        tx.sendto(_frame(6), addr)
        assert rx.recv(65536) == _frame(6)


def test_a_program_refuses_what_it_cannot_express() -> None:
    with pytest.raises(ValueError):
        program([-1])
    with pytest.raises(ValueError):
        program([MAX_TYPE_ID + 1])
    with pytest.raises(ValueError):
        program(range(MAX_TYPES + 1))
    widest = program(range(MAX_TYPES))
    assert max(max(jt, jf) for _c, jt, jf, _k in widest) <= 255  # every jump fits its 8 bits...
    assert _through(list(range(2, MAX_TYPES + 1)), [_frame(MAX_TYPES), _frame(MAX_TYPES + 1)]) == [_frame(MAX_TYPES)]

"""OD4 sessions over real multicast sockets on 127.0.0.1 (CIDs 100-119)."""

from __future__ import annotations

import asyncio
import socket
import struct
import time

import pytest

from odvd import Envelope, TimeStamp, decode_frame, default_message_set, encode_frame
from odvd.session import OD4Session, group_address
from odvd.varint import zigzag

ms = default_message_set()
LO = "127.0.0.1"


def speed(v: float):
    return ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=v)


async def wait_for(pred, timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


async def test_send_receive_with_stamps_and_timestamps() -> None:
    async with OD4Session(101, mcast_if=LO, sender_stamp=4) as a, OD4Session(101, mcast_if=LO) as b:
        got = []
        b.on("opendlv.proxy.GroundSpeedReading", lambda m, e: got.append((m.groundSpeed, e)))
        before = time.time()
        a.send(speed(12.5))
        a.send(speed(1.0), sender_stamp=9, sample=TimeStamp(1000, 5))
        await wait_for(lambda: len(got) == 2)
        (v0, e0), (v1, e1) = got
        assert (v0, e0.sender_stamp, v1, e1.sender_stamp) == (12.5, 4, 1.0, 9)
        assert e0.sample == e0.sent and before - 1 <= e0.sent.to_float() <= time.time()
        assert e1.sample == TimeStamp(1000, 5)
        assert e0.received.to_float() >= e0.sent.to_float() - 0.01
        assert a.counters.sent == 2 and b.counters.received == 2


async def test_own_datagrams_are_filtered_but_other_sessions_in_process_receive_them() -> None:
    async with OD4Session(102, mcast_if=LO) as a, OD4Session(102, mcast_if=LO) as b:
        seen_a, seen_b = [], []
        a.on_envelope(seen_a.append)
        b.on_envelope(seen_b.append)
        a.send(speed(3.0))
        await wait_for(lambda: len(seen_b) == 1)
        await asyncio.sleep(0.05)
        assert seen_a == []
        assert a.counters.filtered_own == 1


async def test_a_session_does_not_see_another_cid() -> None:
    async with OD4Session(103, mcast_if=LO) as a, OD4Session(104, mcast_if=LO) as b, OD4Session(104, mcast_if=LO) as c:
        seen_a = []
        a.on_envelope(seen_a.append)
        seen_b = []
        b.on_envelope(seen_b.append)
        c.send(speed(1.0))
        await wait_for(lambda: len(seen_b) == 1)
        await asyncio.sleep(0.05)
        assert seen_a == []


async def test_malformed_datagrams_are_counted_and_valid_traffic_still_flows() -> None:
    async with OD4Session(105, mcast_if=LO) as a, OD4Session(105, mcast_if=LO) as b:
        got = []
        b.on("opendlv.proxy.GroundSpeedReading", lambda m, e: got.append(m.groundSpeed))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LO))
            for junk in (b"", b"\x0d\xa4\xff\x00\x00abc", b"hello", b"\x0d\xa4\x02\x00\x00\x08"):
                raw.sendto(junk, (group_address(105), 12175))
            # a well-framed envelope with a payload that is not a GroundSpeedReading
            env = ms.envelope(speed(0.0))
            env.payload = b"\x0d\x00"
            from odvd import encode_frame

            raw.sendto(encode_frame(env), (group_address(105), 12175))
        a.send(speed(7.0))
        await wait_for(lambda: got == [7.0])
        assert b.counters.dropped_malformed == 5


async def test_callback_errors_are_counted_not_fatal() -> None:
    async with OD4Session(106, mcast_if=LO) as a, OD4Session(106, mcast_if=LO) as b:
        got = []

        def bad(m, e):
            raise RuntimeError("boom")

        async def good(m, e):
            got.append(m.groundSpeed)

        b.on("opendlv.proxy.GroundSpeedReading", bad)
        b.on("opendlv.proxy.GroundSpeedReading", good)
        a.send(speed(1.0))
        a.send(speed(2.0))
        await wait_for(lambda: got == [1.0, 2.0])
        assert b.counters.callback_errors == 2


async def test_time_trigger_keeps_its_rate_and_stops_on_false() -> None:
    async with OD4Session(107, mcast_if=LO) as a:
        ticks: list[float] = []

        def tick() -> bool:
            ticks.append(time.monotonic())
            return len(ticks) < 41

        await asyncio.wait_for(a.time_trigger(100.0, tick), timeout=5)
        assert len(ticks) == 41
        span = ticks[-1] - ticks[0]
        assert 0.36 <= span <= 0.6  # 40 periods of 10 ms, on a grid that does not drift


def test_cid_and_ttl_validation() -> None:
    for cid in (0, 255, -1, 1000):
        with pytest.raises(ValueError):
            OD4Session(cid)
    with pytest.raises(ValueError):
        OD4Session(100, ttl=300)


async def test_ttl_and_interface_are_set_on_the_sender() -> None:
    async with OD4Session(108, mcast_if=LO, ttl=3) as a:
        sock = a._send_sock
        assert sock is not None
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 3
        assert socket.inet_ntoa(sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)) == LO


async def test_a_plain_socket_bound_to_the_group_gets_libcluon_framing() -> None:
    # What libcluon's receiver does: bind to 225.0.0.CID:12175 with SO_REUSEADDR and join the group.
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    rx.bind((group_address(109), 12175))
    rx.setsockopt(
        socket.IPPROTO_IP,
        socket.IP_ADD_MEMBERSHIP,
        struct.pack("=4s4s", socket.inet_aton(group_address(109)), socket.inet_aton(LO)),
    )
    rx.settimeout(2)
    try:
        async with OD4Session(109, mcast_if=LO) as a:
            env = a.send(speed(5.0), sender_stamp=2)
            data, _ = await asyncio.get_running_loop().run_in_executor(None, rx.recvfrom, 65507)
        assert decode_frame(data) == env
    finally:
        rx.close()


def _raw_sender() -> socket.socket:
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LO))
    return raw


def _bad_payload_frame(data_type: int) -> bytes:
    # a well-framed Envelope, in libcluon's layout, whose payload no message type decodes (a cut double)
    ts = TimeStamp(1_700_000_000, 5)
    return encode_frame(Envelope(data_type, b"\x09\x00\x00", ts, TimeStamp(0, 0), ts, 4))


def _reordered_bad_payload_frame(data_type: int) -> bytes:
    # the same, with the Envelope's fields in reverse order (libcluon decodes any order; od4-wire.md D4)
    env = bytes.fromhex("3004") + b"\x12\x03\x09\x00\x00" + b"\x08" + bytes([zigzag(data_type)])
    return bytes([0x0D, 0xA4, len(env), 0, 0]) + env


@pytest.mark.parametrize("kernel_filter", [False, True], ids=["python-filter", "kernel-filter"])
async def test_a_payload_nobody_subscribed_to_is_not_decoded(kernel_filter: bool) -> None:
    # A GeodeticWgs84Reading (19) and a GeodeticHeadingReading (1051) that nobody registered for carry payloads
    # that do not decode: they are counted as received, never as malformed, since nothing decodes them.  With
    # the kernel filter, the two in libcluon's layout never reach the session at all; the reordered one is not
    # the kernel's to judge, and is peeked at here.
    async with OD4Session(116, mcast_if=LO) as a, OD4Session(116, mcast_if=LO, kernel_filter=kernel_filter) as b:
        got = []
        b.on("opendlv.proxy.GroundSpeedReading", lambda m, e: got.append(m.groundSpeed))
        assert b.kernel_filtered is kernel_filter
        with _raw_sender() as raw:
            for frame in (_bad_payload_frame(19), _reordered_bad_payload_frame(19), _bad_payload_frame(1051)):
                raw.sendto(frame, (group_address(116), 12175))
            raw.sendto(_bad_payload_frame(1046), (group_address(116), 12175))  # subscribed: decoded, malformed
        a.send(speed(7.0))
        await wait_for(lambda: got == [7.0])
        assert b.counters.dropped_malformed == 1
        assert b.counters.received == (3 if kernel_filter else 5) and b.counters.unknown_type == 0


async def test_the_kernel_filter_follows_the_callbacks() -> None:
    """Types registered after start reach the session; an on_envelope callback lifts the filter (it wants every
    Envelope); a session with no callback at all is woken by no frame in libcluon's layout."""
    async with OD4Session(119, mcast_if=LO) as a, OD4Session(119, mcast_if=LO) as b:
        assert b.kernel_filtered
        a.send(speed(1.0))
        await asyncio.sleep(0.1)
        assert b.counters.received == 0  # no callback yet: dropped in the kernel
        got: list[float] = []
        b.on("opendlv.proxy.GroundSpeedReading", lambda m, e: got.append(m.groundSpeed))
        a.send(speed(2.0))
        a.send(ms.new("opendlv.proxy.PedalPositionRequest", position=0.5))
        await wait_for(lambda: got == [2.0])
        await asyncio.sleep(0.1)
        assert b.counters.received == 1  # the pedal request never arrived
        envs: list[Envelope] = []
        b.on_envelope(envs.append)
        assert not b.kernel_filtered
        a.send(ms.new("opendlv.proxy.PedalPositionRequest", position=0.5))
        await wait_for(lambda: len(envs) == 1)
        assert envs[0].data_type == ms.id_of("opendlv.proxy.PedalPositionRequest")


async def test_a_send_only_session_sends_the_same_frames_and_receives_nothing() -> None:
    async with OD4Session(119, mcast_if=LO) as listener, OD4Session(119, mcast_if=LO, receive=False) as tx:
        assert tx.running and not tx.kernel_filtered
        got: list[tuple[float, int]] = []
        listener.on("opendlv.proxy.GroundSpeedReading", lambda m, e: got.append((m.groundSpeed, e.sender_stamp)))
        got_tx: list[float] = []
        tx.on("opendlv.proxy.GroundSpeedReading", lambda m, e: got_tx.append(m.groundSpeed))
        tx.send(speed(3.0), sender_stamp=7)
        listener.send(speed(4.0))
        await wait_for(lambda: got == [(3.0, 7)])
        await asyncio.sleep(0.1)
        assert got_tx == [] and tx.counters.received == 0 and tx.counters.sent == 1


async def test_on_envelope_gets_unsubscribed_types_with_the_payload_undecoded() -> None:
    async with OD4Session(117, mcast_if=LO) as a, OD4Session(117, mcast_if=LO) as b:
        envs: list[Envelope] = []
        b.on_envelope(envs.append)
        with _raw_sender() as raw:
            raw.sendto(_bad_payload_frame(19), (group_address(117), 12175))
            raw.sendto(_reordered_bad_payload_frame(19), (group_address(117), 12175))
            raw.sendto(_bad_payload_frame(7399), (group_address(117), 12175))  # no such type: counted unknown
            raw.sendto(b"\x0d\xa4\x40\x00\x00\x08\x26\x12", (group_address(117), 12175))  # cut short: malformed
        a.send(speed(7.0))
        await wait_for(lambda: len(envs) == 4)
        assert [e.data_type for e in envs] == [19, 19, 7399, 1046]
        assert envs[0].payload == envs[1].payload == b"\x09\x00\x00" and envs[0].sender_stamp == 4
        assert b.counters.dropped_malformed == 1 and b.counters.unknown_type == 1


async def test_send_writes_the_message_sets_frame_on_a_connected_socket() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    rx.bind((group_address(118), 12175))
    rx.setsockopt(
        socket.IPPROTO_IP,
        socket.IP_ADD_MEMBERSHIP,
        struct.pack("=4s4s", socket.inet_aton(group_address(118)), socket.inet_aton(LO)),
    )
    rx.settimeout(2)
    try:
        async with OD4Session(118, mcast_if=LO, sender_stamp=300) as a:
            assert a._connected
            sent = [
                a.send(ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=57.7, longitude=11.9)),
                a.send(speed(5.0), sender_stamp=2, sample=TimeStamp(1_700_000_000, 1)),
                a.send(ms.new("cic.VehicleStatus", whoami="XC90", latitude=57.7), sender_stamp=2**32 - 1),
            ]
            loop = asyncio.get_running_loop()
            for env in sent:
                data, addr = await loop.run_in_executor(None, rx.recvfrom, 65507)
                assert addr[1] == a.sender_port
                want = ms.frame(ms.unpack(env), sender_stamp=env.sender_stamp, sent=env.sent, sample=env.sample)
                assert data == want and decode_frame(data) == env
    finally:
        rx.close()

"""OD4 sessions over real multicast sockets on 127.0.0.1 (CIDs 100-119)."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from odvd import TimeStamp, decode_frame, default_message_set
from odvd.session import OD4Session, group_address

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
    import struct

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

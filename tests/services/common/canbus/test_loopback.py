"""The udp_loopback python-can back-end: real sockets on 127.0.0.1, opened through can.Bus like any interface."""

from __future__ import annotations

import socket

import can
import pytest

GROUP = "239.74.163.77"


@pytest.fixture
def pair():
    a = can.Bus(interface="udp_loopback", channel=GROUP, port=43177)
    b = can.Bus(interface="udp_loopback", channel=GROUP, port=43177)
    yield a, b
    a.shutdown()
    b.shutdown()


def test_frames_cross_between_buses_and_not_back_to_the_sender(pair) -> None:
    a, b = pair
    sent = [can.Message(arbitration_id=0x100 + i, data=bytes([i, 2, 3]), is_extended_id=False) for i in range(20)]
    for m in sent:
        a.send(m)
    got = [b.recv(1.0) for _ in sent]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in sent]
    assert a.recv(0.05) is None


def test_sender_is_pinned_to_loopback(pair) -> None:
    a, _ = pair
    iface = a._send.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
    assert socket.inet_ntoa(iface) == "127.0.0.1"
    assert a._send.getsockname()[0] == "127.0.0.1"


def test_garbage_datagram_is_a_can_operation_error_and_the_bus_goes_on(pair) -> None:
    a, b = pair
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        s.sendto(b"\xff\x00garbage", (GROUP, 43177))
    with pytest.raises(can.CanOperationError):
        b.recv(1.0)
    a.send(can.Message(arbitration_id=0x7, data=b"\x01"))
    assert b.recv(1.0).arbitration_id == 0x7


@pytest.mark.parametrize("channel", ["10.1.2.3", "not-an-address"])
def test_bad_channel_is_refused(channel: str) -> None:
    with pytest.raises(can.CanInitializationError):
        can.Bus(interface="udp_loopback", channel=channel)

"""``udp_loopback``: python-can's ``udp_multicast`` wire format, pinned to the loopback interface.

python-can's ``udp_multicast`` bus joins and sends on the default route and cannot pin an interface, so on a
host with a real network its CAN frames could leave the machine.  This bus speaks the same datagrams
(msgpack-packed ``can.Message``, so it interoperates with ``udp_multicast`` peers on the same loopback
group) but sets IP_MULTICAST_IF and IP_ADD_MEMBERSHIP to 127.0.0.1 with TTL 0-1: every frame stays on
this host.  It is how the local demo and tests link vehicle_sim, can_proxy and actuation without vcan.

Registered as the python-can interface ``udp_loopback`` (entry point group ``can.interface``)::

    can.Bus(interface="udp_loopback", channel="239.74.163.2", port=43113)
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import time
from typing import Any

import can
from can import BusABC, CanProtocol, Message
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

__all__ = ["UdpLoopbackBus"]

log = logging.getLogger(__name__)

DEFAULT_GROUP = "239.74.163.2"
DEFAULT_PORT = 43113
_LOOPBACK = "127.0.0.1"
_MAX_DATAGRAM = 4096  # a packed CAN FD frame is well under 200 bytes


class UdpLoopbackBus(BusABC):
    """A CAN bus between processes of this host: UDP multicast on 127.0.0.1 only."""

    def __init__(
        self,
        channel: str = DEFAULT_GROUP,
        port: int = DEFAULT_PORT,
        fd: bool = True,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        group = str(channel or DEFAULT_GROUP)
        bad = f"udp_loopback channel must be an IPv4 multicast group: {group!r}"
        try:
            packed = socket.inet_aton(group)
        except OSError as exc:
            raise can.CanInitializationError(bad) from exc
        if not 224 <= packed[0] <= 239:
            raise can.CanInitializationError(bad)
        self.group = group
        self.port = int(port)
        self._receive_own = receive_own_messages
        self._send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        self._recv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            self._send.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(_LOOPBACK))
            self._send.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            self._send.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            self._send.bind((_LOOPBACK, 0))
            self._own = self._send.getsockname()
            self._recv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._recv.bind((group, self.port))
            mreq = struct.pack("=4s4s", packed, socket.inet_aton(_LOOPBACK))
            self._recv.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        except OSError as exc:
            self._send.close()
            self._recv.close()
            raise can.CanInitializationError(f"udp_loopback cannot open {group}:{self.port}: {exc}") from exc
        self.channel_info = f"udp_loopback {group}:{self.port}"
        super().__init__(channel=group, **kwargs)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([self._recv], [], [], remaining)
            except (OSError, ValueError) as exc:  # closed underneath us
                raise can.CanOperationError(f"udp_loopback receive failed: {exc}") from exc
            if not ready:
                return None, False
            data, addr = self._recv.recvfrom(_MAX_DATAGRAM)
            if addr == self._own and not self._receive_own:
                continue
            try:
                msg = unpack_message(data, replace={"timestamp": time.time()}, check=True)
            except Exception as exc:  # anything msgpack or can.Message rejects
                raise can.CanOperationError(f"could not unpack a received datagram: {exc}") from exc
            if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
                return None, False
            return msg, False

    def send(self, msg: Message, timeout: float | None = None) -> None:
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send a CAN FD frame on a bus opened with fd=False")
        try:
            self._send.sendto(pack_message(msg), (self.group, self.port))
        except OSError as exc:
            raise can.CanOperationError(f"udp_loopback send failed: {exc}") from exc

    def fileno(self) -> int:
        return self._recv.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._send.close()
        self._recv.close()

    @staticmethod
    def _detect_available_configs() -> list[Any]:
        return [{"interface": "udp_loopback", "channel": DEFAULT_GROUP}]

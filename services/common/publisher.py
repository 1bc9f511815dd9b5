"""A send-only OD4 session, for the services that only publish (gnss_proxy, can_proxy).

An :class:`~odvd.session.OD4Session` always joins its group, so its process is woken for every datagram on
the vehicle's LAN, whether it wants any or not: at one vehicle's traffic (about 300 datagrams a second)
that alone costs a Python service ~1.7 % of a core.  A proxy that subscribes to nothing needs none of it.
:class:`Od4Publisher` sends exactly what an OD4Session sends (the same Envelopes, the same socket rules:
an ephemeral UDP port, ``IP_MULTICAST_IF`` pinned to ``mcast_if``, the TTL, multicast loop on) and joins
nothing.  It has the session's sending interface (``send``, ``send_envelope``, ``send_frame``, ``messages``,
``running``, ``counters``), so a service can be given either.
"""

from __future__ import annotations

import logging
import socket

from google.protobuf.message import Message

from odvd.codec import MAX_FRAME_SIZE, Envelope, TimeStamp, encode_frame
from odvd.errors import EncodeError
from odvd.messages import MessageSet, default_message_set
from odvd.session import OD4_PORT, SessionCounters, group_address

__all__ = ["Od4Publisher"]

log = logging.getLogger(__name__)


class Od4Publisher:
    """Sends on OD4 session ``cid`` (group 225.0.0.CID) and receives nothing; ``await start()`` ... ``close()``."""

    def __init__(
        self,
        cid: int,
        *,
        message_set: MessageSet | None = None,
        mcast_if: str | None = None,
        ttl: int = 1,
        sender_stamp: int = 0,
        port: int = OD4_PORT,
    ) -> None:
        if not 0 <= ttl <= 255:
            raise ValueError(f"multicast TTL must be in 0..255, got {ttl}")
        self.cid = cid
        self.group = group_address(cid)
        self.port = port
        self.mcast_if = mcast_if or None
        self.ttl = ttl
        self.sender_stamp = sender_stamp
        self.messages = message_set or default_message_set()
        self.counters = SessionCounters()
        self._sock: socket.socket | None = None

    async def start(self) -> Od4Publisher:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.ttl)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            if self.mcast_if:
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.mcast_if))
            sock.bind(("0.0.0.0", 0))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        log.info(
            "OD4 publisher CID %d to %s:%d (interface %s, sender port %d)",
            self.cid,
            self.group,
            self.port,
            self.mcast_if or "default",
            sock.getsockname()[1],
        )
        return self

    async def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    async def __aenter__(self) -> Od4Publisher:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def running(self) -> bool:
        return self._sock is not None

    def send(self, msg: Message, *, sender_stamp: int | None = None, sample: TimeStamp | None = None) -> Envelope:
        """Send a message, as ``OD4Session.send`` does; returns its Envelope."""
        env = self.messages.envelope(
            msg, sender_stamp=self.sender_stamp if sender_stamp is None else sender_stamp, sample=sample
        )
        self.send_envelope(env)
        return env

    def send_envelope(self, env: Envelope) -> None:
        """Send an Envelope exactly as given.  Raises EncodeError for frames over 65507 bytes."""
        self.send_frame(encode_frame(env))

    def send_frame(self, frame: bytes) -> None:
        """Send one already-encoded OD4 frame; a failed send is a lost datagram (counted, logged once)."""
        if len(frame) > MAX_FRAME_SIZE:
            raise EncodeError(f"frame of {len(frame)} bytes is over the OD4 limit of {MAX_FRAME_SIZE}")
        sock = self._sock
        if sock is None:
            raise RuntimeError("OD4 publisher is not started")
        try:
            sock.sendto(frame, (self.group, self.port))
        except OSError as exc:  # ENOBUFS, EAGAIN, ENETUNREACH: a lost datagram, as UDP allows
            self.counters.send_errors += 1
            if self.counters.send_errors == 1:
                log.warning("OD4 send failed on CID %d: %s (further ones are counted)", self.cid, exc)
            return
        self.counters.sent += 1

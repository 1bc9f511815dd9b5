"""An OD4 session on asyncio: libcluon's multicast socket rules, dataTrigger callbacks and a timeTrigger loop.

Socket rules (od4-wire.md §1): the receiver binds to the group 225.0.0.CID:12175 with SO_REUSEADDR and joins
it; the sender is a plain UDP socket on an ephemeral port; a datagram is dropped as our own only if its
source address is one of this host's and its source port is this session's sender port.  ``mcast_if``
pins both directions to one interface address (127.0.0.1 keeps every packet on this host).

Receiving decodes only what is asked for: a payload is decoded only for a dataType registered with
:meth:`OD4Session.on`; an ``on_envelope`` callback gets the Envelope of any other type without its payload
decoded, and with no such callback a frame in libcluon's layout is only peeked at (its header and dataType),
counted as received and dropped.  Before any of that, the kernel drops frames of the types nobody
registered for (:mod:`odvd.kfilter`, a socket filter kept in step with the callbacks): they never wake
the process and are not counted; ``kernel_filter=False`` keeps them coming (an ``on_envelope`` callback
does too).  ``receive=False`` is a session that only sends: it joins nothing and is woken by nothing.
Sending goes out on a sender socket connected to the group (the same
datagrams as ``sendto``, without the per-datagram address look-up).
"""

from __future__ import annotations

import asyncio
import fcntl
import inspect
import logging
import socket
import struct
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from google.protobuf.message import Message

from odvd import kfilter
from odvd.codec import MAX_FRAME_SIZE, Envelope, TimeStamp, canonical_payload, decode_frame, encode_frame
from odvd.errors import EncodeError, FrameError, PayloadError, UnknownMessageError
from odvd.messages import MessageSet, default_message_set
from odvd.varint import uvarint, zigzag

__all__ = ["OD4_PORT", "OD4Session", "SessionCounters", "group_address", "local_ipv4_addresses"]

log = logging.getLogger(__name__)

OD4_PORT = 12175
_RCVBUF = 26214400  # what libcluon asks for; the kernel caps it at net.core.rmem_max

_new_tuple = tuple.__new__
_NOT_DECODED: Any = object()  # a known type's payload nobody asked for: not decoded, not counted as unknown

MessageCallback = Callable[[Message, Envelope], Any]
EnvelopeCallback = Callable[[Envelope], Any]


def group_address(cid: int) -> str:
    """The multicast group of an OD4 session: 225.0.0.CID.  CIDs outside 1..254 are refused."""
    if not isinstance(cid, int) or not 1 <= cid <= 254:
        raise ValueError(f"OD4 CID must be an integer in 1..254, got {cid!r}")
    return f"225.0.0.{cid}"


def local_ipv4_addresses() -> frozenset[str]:
    """Every IPv4 address of this host's interfaces (what libcluon lists to filter its own datagrams)."""
    addrs = {"127.0.0.1"}
    siocgifaddr = 0x8915
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _, name in socket.if_nameindex():
            try:
                res = fcntl.ioctl(s.fileno(), siocgifaddr, struct.pack("256s", name.encode()[:15]))
            except OSError:
                continue
            addrs.add(socket.inet_ntoa(res[20:24]))
    return frozenset(addrs)


@dataclass
class SessionCounters:
    sent: int = 0
    received: int = 0
    dropped_malformed: int = 0
    unknown_type: int = 0
    filtered_own: int = 0
    callback_errors: int = 0
    send_errors: int = 0
    trigger_overruns: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class _Receiver(asyncio.DatagramProtocol):
    def __init__(self, session: OD4Session) -> None:
        self.session = session

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.session._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.warning("OD4 receive error on CID %d: %s", self.session.cid, exc)


class OD4Session:
    """One OD4 session (CID) for sending and receiving Envelopes.

    Use as ``async with OD4Session(111, mcast_if="127.0.0.1") as od4: ...``.  Callbacks registered with
    :meth:`on` get ``(message, envelope)``; :meth:`on_envelope` gets every Envelope undecoded.  A callback
    may be a coroutine function; its task is tracked and its exceptions counted and logged.
    """

    def __init__(
        self,
        cid: int,
        *,
        message_set: MessageSet | None = None,
        mcast_if: str | None = None,
        ttl: int = 1,
        sender_stamp: int = 0,
        port: int = OD4_PORT,
        loopback: bool = True,
        receive: bool = True,
        kernel_filter: bool = True,
    ) -> None:
        self.cid = cid
        self.receive = receive
        self.kernel_filter = kernel_filter
        self.group = group_address(cid)
        self.port = port
        self.mcast_if = mcast_if or None
        if not 0 <= ttl <= 255:
            raise ValueError(f"multicast TTL must be in 0..255, got {ttl}")
        self.ttl = ttl
        self.loopback = loopback
        self.sender_stamp = sender_stamp
        self.messages = message_set or default_message_set()
        self.counters = SessionCounters()
        self._callbacks: dict[int, list[MessageCallback]] = {}
        #: bytes 5..7 of a frame of a subscribed type, as libcluon writes it (field 1 and the tag of field 2)
        self._heads: dict[bytes, int] = {}
        self._envelope_callbacks: list[EnvelopeCallback] = []
        self._send_sock: socket.socket | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._recv_sock: socket.socket | None = None
        self._filtered = False  # a kernel filter is attached to the receiving socket
        self._local_addrs: frozenset[str] = frozenset()
        self._sender_port = 0
        self._connected = False  # the sender socket is connected to the group: send() instead of sendto()
        self._tasks: set[asyncio.Task[Any]] = set()

    # --- lifecycle --------------------------------------------------------------------------------
    async def start(self) -> OD4Session:
        loop = asyncio.get_running_loop()
        iface = self.mcast_if or "0.0.0.0"
        send = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        send.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.ttl)
        send.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1 if self.loopback else 0)
        if self.mcast_if:
            send.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.mcast_if))
        send.bind(("0.0.0.0", 0))
        send.setblocking(False)
        self._sender_port = send.getsockname()[1]
        try:  # a connected UDP socket skips the address parsing and route look-up of every sendto
            send.connect((self.group, self.port))
            self._connected = True
        except OSError as exc:  # no route to the group yet (a LAN not up): sendto, which retries it each time
            self._connected = False
            log.info("OD4 sender on CID %d not connected (%s): each datagram is routed on its own", self.cid, exc)
        self._send_sock = send
        if not self.receive:
            log.info(
                "OD4 session CID %d, send only, to %s:%d (sender port %d)",
                self.cid,
                self.group,
                self.port,
                self._sender_port,
            )
            return self
        recv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            recv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                recv.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
            except OSError:
                pass
            recv.bind((self.group, self.port))
            mreq = struct.pack("=4s4s", socket.inet_aton(self.group), socket.inet_aton(iface))
            recv.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            recv.setblocking(False)
        except OSError:
            recv.close()
            send.close()
            self._send_sock = None
            raise
        self._local_addrs = local_ipv4_addresses()
        self._recv_sock = recv
        self._refilter()  # before the first datagram can wake us
        transport, _ = await loop.create_datagram_endpoint(lambda: _Receiver(self), sock=recv)
        self._transport = transport
        log.info(
            "OD4 session CID %d on %s:%d (interface %s, sender port %d, kernel filter %s)",
            self.cid,
            self.group,
            self.port,
            iface,
            self._sender_port,
            "on" if self._filtered else "off",
        )
        return self

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._recv_sock = None
        if self._send_sock is not None:
            self._send_sock.close()
            self._send_sock = None
        for t in list(self._tasks):
            t.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)

    async def __aenter__(self) -> OD4Session:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def running(self) -> bool:
        return self._send_sock is not None

    @property
    def sender_port(self) -> int:
        return self._sender_port

    # --- callbacks (dataTrigger) ---------------------------------------------------------------------
    def on(self, message: str | int, callback: MessageCallback) -> None:
        """Call ``callback(message, envelope)`` for every received message of this type (name or id)."""
        data_type = message if isinstance(message, int) else self.messages.id_of(message)
        self._callbacks.setdefault(data_type, []).append(callback)
        zz = zigzag(data_type)
        if zz < 0x80:
            self._heads[b"\x08" + uvarint(zz) + b"\x12"] = data_type
        elif zz < 0x4000:
            self._heads[b"\x08" + uvarint(zz)] = data_type
        self._refilter()

    def on_envelope(self, callback: EnvelopeCallback) -> None:
        """Call ``callback(envelope)`` for every valid Envelope received, whatever its type."""
        self._envelope_callbacks.append(callback)
        self._refilter()

    @property
    def kernel_filtered(self) -> bool:
        """Whether the kernel drops the frames of types nobody registered for (see the module doc)."""
        return self._filtered

    def _refilter(self) -> None:
        """Keep the kernel filter in step with the callbacks: the registered types, or none at all while an
        ``on_envelope`` callback wants every Envelope (or where the kernel refuses a filter)."""
        sock = self._recv_sock
        if sock is None:
            return
        types = self._callbacks.keys()
        if self.kernel_filter and not self._envelope_callbacks and kfilter.expressible(types):
            self._filtered = kfilter.attach(sock, types)
        elif self._filtered:
            kfilter.detach(sock)
            self._filtered = False

    @staticmethod
    def _report(count: int, msg: str, *args: object, exc_info: bool = False) -> None:
        """A fault of a kind the session counts: a warning the first time, then debug (see the counters)."""
        if count == 1:
            log.warning(msg + " (further ones are counted; see the session counters)", *args, exc_info=exc_info)
        else:
            log.debug(msg, *args, exc_info=exc_info)

    def _run_callback(self, fn: Callable[..., Any], *args: Any) -> None:
        try:
            result = fn(*args)
        except Exception:
            self.counters.callback_errors += 1
            self._report(self.counters.callback_errors, "OD4 callback %r raised", fn, exc_info=True)
            return
        if inspect.isawaitable(result):
            task = asyncio.ensure_future(result)
            self._tasks.add(task)
            task.add_done_callback(self._task_done)

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            self.counters.callback_errors += 1
            self._report(self.counters.callback_errors, "OD4 callback task failed: %r", task.exception())

    def _on_datagram(self, data: bytes, addr: tuple[Any, int]) -> None:
        if addr[1] == self._sender_port and addr[0] in self._local_addrs:
            self.counters.filtered_own += 1
            return
        us = time.time_ns() // 1000
        received: TimeStamp = _new_tuple(TimeStamp, (us // 1_000_000, us % 1_000_000))
        bad_payload = False
        msg: Message | None
        if data[5:8] in self._heads:  # a subscribed type in libcluon's layout: the hot path
            try:
                env, msg = self.messages.decode_frame(data)
            except PayloadError as exc:  # a good Envelope whose payload is not what its dataType says
                env, msg, bad_payload = exc.envelope, None, True
                self._bad_payload(env, exc)
            except FrameError as exc:
                self._malformed(addr, exc)
                return
        else:
            # Nobody may want the payload: it is decoded only for a type someone registered for with on().
            # A frame in libcluon's layout is only peeked at when no on_envelope callback wants its Envelope.
            head = canonical_payload(data)
            if head is not None and head[0] not in self._callbacks and not self._envelope_callbacks:
                self.counters.received += 1
                if head[0] not in self.messages:
                    self.counters.unknown_type += 1
                return
            try:
                env = decode_frame(data)  # the header and the Envelope, not the payload
            except FrameError as exc:
                self._malformed(addr, exc)
                return
            msg = None
            if env.data_type in self._callbacks:  # subscribed, in a layout of its own (fields reordered)
                try:
                    msg = self.messages.unpack(env)
                except UnknownMessageError:  # registered by an id the message set does not have
                    msg = None
                except PayloadError as exc:
                    bad_payload = True
                    self._bad_payload(env, exc)
            elif env.data_type in self.messages:
                msg = _NOT_DECODED
        env.received = received
        self.counters.received += 1
        for ecb in self._envelope_callbacks:
            self._run_callback(ecb, env)
        if bad_payload or msg is _NOT_DECODED:
            return
        if msg is None:
            self.counters.unknown_type += 1
            return
        callbacks = self._callbacks.get(env.data_type)
        if callbacks:
            for cb in callbacks:
                self._run_callback(cb, msg, env)

    def _bad_payload(self, env: Envelope, exc: FrameError) -> None:
        self.counters.dropped_malformed += 1
        self._report(
            self.counters.dropped_malformed, "dropped a malformed payload of dataType %d: %s", env.data_type, exc
        )

    def _malformed(self, addr: tuple[Any, int], exc: FrameError) -> None:
        self.counters.dropped_malformed += 1
        self._report(
            self.counters.dropped_malformed, "dropped a malformed OD4 datagram from %s:%d: %s", addr[0], addr[1], exc
        )

    # --- sending ----------------------------------------------------------------------------------
    def send(
        self,
        msg: Message,
        *,
        sender_stamp: int | None = None,
        sample: TimeStamp | None = None,
    ) -> Envelope:
        """Send a message, as libcluon's ``od4.send(msg, sampleTimeStamp, senderStamp)``; returns its Envelope."""
        frame, env = self.messages.framed_now(
            msg, self.sender_stamp if sender_stamp is None else sender_stamp, sample
        )  # EncodeError for frames over 65507 bytes
        self._transmit(frame)
        return env

    def send_envelope(self, env: Envelope) -> None:
        """Send an Envelope exactly as given.  Raises EncodeError for frames over 65507 bytes."""
        self._transmit(encode_frame(env))

    def send_frame(self, frame: bytes) -> None:
        """Send one already-encoded OD4 frame."""
        if len(frame) > MAX_FRAME_SIZE:
            raise EncodeError(f"frame of {len(frame)} bytes is over the OD4 limit of {MAX_FRAME_SIZE}")
        self._transmit(frame)

    def _transmit(self, frame: bytes) -> None:
        sock = self._send_sock
        if sock is None:
            raise RuntimeError("OD4 session is not started")
        try:
            if self._connected:
                sock.send(frame)
            else:
                sock.sendto(frame, (self.group, self.port))
        except OSError as exc:  # ENOBUFS, EAGAIN, ENETUNREACH: a lost datagram, as UDP allows
            self.counters.send_errors += 1
            self._report(self.counters.send_errors, "OD4 send failed on CID %d: %s", self.cid, exc)
            return
        self.counters.sent += 1

    # --- time trigger -------------------------------------------------------------------------------
    async def time_trigger(self, freq: float, fn: Callable[[], bool | None | Awaitable[bool | None]]) -> None:
        """Call ``fn`` every 1/freq s (libcluon's timeTrigger) until it returns False or the task is cancelled.

        Ticks are scheduled on an absolute grid, so the rate does not drift; a call that overruns its slice
        is counted and the missed ticks are skipped.
        """
        if freq <= 0:
            raise ValueError(f"frequency must be positive, got {freq}")
        period = 1.0 / freq
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            result = fn()
            if inspect.isawaitable(result):
                result = await result
            if result is False:
                return
            next_t += period
            now = loop.time()
            if now > next_t:
                self.counters.trigger_overruns += 1
                if self.counters.trigger_overruns == 1:
                    log.warning("time-triggered delegate violated allocated time slice (%.1f ms)", period * 1e3)
                next_t = now + period - ((now - next_t) % period)
            await asyncio.sleep(max(0.0, next_t - loop.time()))

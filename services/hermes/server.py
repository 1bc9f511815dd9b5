"""Hermes on the network: the adapter between a ``websockets`` server and the hub (:mod:`services.hermes.hub`).

One port serves everything:

* ``/v1/vehicles`` (WebSocket, binary OD4 frames) and ``/v1/monitor`` (WebSocket, JSON text), here;
* the HTTP routes (the monitor page, ``/healthz``, ``/metrics``, ``/v1/intersections``, ``/v1/control``),
  answered by :mod:`services.hermes.http`.  websockets' HTTP parser refuses a request body, so
  :class:`_HermesConnection` (the server's ``create_connection`` class) looks at the first bytes of every
  connection: a ``GET`` goes to websockets unchanged, any other request (POST, or a method Hermes answers
  405) is parsed by :func:`services.hermes.http.parse_request` and answered there.

Hot path: incoming data frames go straight from the sans-I/O protocol to the hub (``process_event``), with
no queue and no task switch; every outgoing message is framed once (server frames are never masked and no
extension is negotiated, so the bytes are the same for every receiver) and written to each client's
transport.  A client whose transport buffer is above its high-water mark gets its updates in a bounded
queue instead, oldest dropped first (counted), flushed when the transport drains: a stalled client never
delays anyone else.

Every connection's frames are charged to its budgets (:mod:`services.hermes.budget`) as they are parsed,
:data:`FEED_SLICE` bytes of a read at a time, on Hermes' parser and on websockets' alike: a slice that goes
over one is not processed, nor is the rest of the read, and the connection is failed with 4430.  A failed
connection whose peer has not closed its end :data:`FAIL_LINGER` s later is aborted.  Frames a client
pipelines with its request are held until the response is out (websockets would answer its pings before
the 101), then charged like the rest.  A GET request's head is checked by Hermes' strict parser before
websockets sees it, so that a malformed one is answered 400 (or 431) rather than dropped.
"""

from __future__ import annotations

import asyncio
import bisect
import json
import logging
import math
import socket
import ssl
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.frames import Frame, Opcode
from websockets.http11 import Request, Response
from websockets.protocol import OPEN

from services.common.hermes_protocol import (
    CLOSE_AUTH,
    CLOSE_BUDGET,
    CLOSE_PROTOCOL,
    CLOSE_TOO_BIG,
    MAX_VEHICLE_MESSAGE,
    PATH_MONITOR,
    PATH_VEHICLES,
    normalise_name,
)
from services.common.runtime import ConfigError
from services.common.wsframe import (
    MAX_FRAGMENTS,
    OP_BINARY,
    OP_TEXT,
    ControlFrame,
    DataMessage,
    Event,
    FrameCounters,
    FrameParser,
    WebSocketProtocolError,
    close_reason,
    encode_frame,
)
from services.hermes.auth import TokenTable
from services.hermes.budget import MONITOR, PRE_SUBSCRIBE, VEHICLE, FrameBudgets, FrameMeter
from services.hermes.http import (
    MAX_HTTP_BODY,
    MAX_HTTP_HEAD,
    HermesHttp,
    HttpError,
    bearer_token,
    check_get_head,
    json_response,
    parse_request,
)
from services.hermes.hub import ACTIVE, AWAIT_SUBSCRIBE, CLOSING, COUNTER_NAMES, Client, Hub, HubLimits
from services.hermes.metrics import HermesCollector, new_registry, render_metrics

__all__ = ["HermesConfig", "HermesServer"]

log = logging.getLogger(__name__)
#: websockets' connection logger (handshake failures, keepalive): quiet unless the service runs --verbose
WEBSOCKETS_LOG = logging.getLogger(f"{__name__}.websockets")
#: upper bounds (s) of the tick-duration histogram: how long after globalTimestamp the last client's write is
TICK_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
_OP_BINARY, _OP_TEXT, _OP_CONT = Opcode.BINARY, Opcode.TEXT, Opcode.CONT
_OP_PING, _OP_PONG = Opcode.PING, Opcode.PONG
#: bytes a client may send after its request head before the response is out; beyond, reading pauses
MAX_HELD = 16 * 1024
#: s a failed connection's peer has to close its end after Hermes' close frame and FIN, then it is aborted
FAIL_LINGER = 1.0
#: a read is parsed and charged to the budgets this many bytes at a time, so that a flood is stopped after
#: a few hundred frames rather than after a whole read (up to 256 KiB: tens of thousands of pings)
FEED_SLICE = 4096
_HUB_COUNTERS = frozenset(COUNTER_NAMES)


@dataclass
class HermesConfig:
    """Everything a Hermes server needs; ``cic hermes`` fills it from flags and CIC_* variables."""

    host: str = "127.0.0.1"
    port: int = 0
    rate: float = 20.0  # traffic updates per second
    stale_ms: float = 500.0  # a vehicle with no status for this long is sent as inactive
    relay: str = "periodic"  # or "immediate": also forward each accepted status at once
    auth_file: str | None = None  # YAML token file; None runs open (with a warning)
    tls_cert: str | None = None
    tls_key: str | None = None
    intersections: Sequence[str] = ()  # intersection YAML files, drawn by the monitor page
    log_file: str | None = None  # JSON-lines event log
    max_message_size: int = MAX_VEHICLE_MESSAGE  # bytes of one incoming WebSocket message (over: close 1009)
    queue_size: int = 64  # updates a client's send queue holds while its transport is backed up
    write_limit: int = 64 * 1024  # transport buffer high-water mark per client (bytes)
    send_buffer: int | None = 256 * 1024  # SO_SNDBUF per client socket (None: kernel default)
    max_clients: int = 10000  # connections beyond this get HTTP 503
    subscribe_timeout: float = 3.0  # a vehicle link without Subscribe by then (after the handshake): 4400
    handshake_timeout: float = 10.0  # TCP connection to the end of the opening handshake (or HTTP request)
    ping_interval: float | None = 20.0  # WebSocket keepalive
    fast_parser: bool = True  # parse client frames in Hermes (False: websockets' parser, slower)
    limits: HubLimits = field(default_factory=HubLimits)
    # several sites sharing intersection groups over NATS (services.hermes.cluster); () = one site
    nats: Sequence[str] = ()
    site: str = ""
    nats_replicas: int = 1  # replicas of the JetStream key-value buckets
    # frame budgets per connection phase (see services.hermes.budget); over one: close 4430
    pre_subscribe_budgets: FrameBudgets = PRE_SUBSCRIBE
    vehicle_budgets: FrameBudgets = VEHICLE
    monitor_budgets: FrameBudgets = MONITOR

    def validate(self) -> None:
        if not (0 <= int(self.port) <= 65535):
            raise ConfigError(f"port must be in 0..65535, got {self.port}")
        if not (self.rate > 0 and math.isfinite(self.rate)) or self.rate > 1000:
            raise ConfigError(f"rate must be in (0, 1000] Hz, got {self.rate}")
        if not self.stale_ms > 0:
            raise ConfigError(f"stale-ms must be positive, got {self.stale_ms}")
        if self.relay not in ("periodic", "immediate"):
            raise ConfigError(f"relay must be 'periodic' or 'immediate', got {self.relay!r}")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("TLS needs both --tls-cert and --tls-key")
        if self.max_message_size < 1024:
            raise ConfigError("max message size must be at least 1024 bytes")
        if self.queue_size < 1:
            raise ConfigError("queue size must be at least 1")
        if not self.subscribe_timeout > 0 or not self.handshake_timeout > 0:
            raise ConfigError("the subscribe and handshake timeouts must be positive")
        if bool(self.nats) != bool(self.site):
            raise ConfigError("--nats and --site go together: a site of a cluster has a name")


class _HermesConnection(ServerConnection):
    """websockets' server connection, with Hermes' hooks (see the module doc).  ``hermes`` is set on a
    per-server subclass."""

    hermes: HermesServer

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.hermes_client: Client | None = None
        self.hermes_reject: tuple[int, str] | None = None
        self.backlog: deque[bytes] | None = None
        self.queue_dropped = 0
        self._sniff: bytearray | None = bytearray()
        self._http: bytearray | None = None
        self._frag: list[bytes] | None = None  # websockets' frames of a fragmented message (fast_parser off)
        self._frag_text = False
        self.fast = False  # Hermes parses this connection's frames itself (see data_received)
        self.parser: FrameParser | None = None  # the frame parser once fast is on
        self.early: list[tuple[Any, bool]] | None = []  # messages before the handler runs, replayed in order
        self.meter: FrameMeter | None = None  # this connection's frame budgets, once it is a WebSocket client
        self.phase = -1  # the hub state the meter's budgets are for
        self.slow_counts = FrameCounters()  # frames websockets' parser delivered (before or without fast)
        self.failed = False  # closed for a budget: nothing more of its input is processed
        self._held: bytearray | None = None  # bytes after a GET head, held until the response is out

    # -- transport callbacks ----------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        sndbuf = self.hermes.config.send_buffer
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if sndbuf:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
            except OSError:  # not a TCP socket (e.g. a unix socket in a test)
                pass

    def data_received(self, data: bytes) -> None:
        held = self._held
        if held is not None:  # frames sent before the 101: parsed only once it is out (see release_held)
            held += data
            if len(held) > MAX_HELD:
                self.transport.pause_reading()
            return
        if self.fast:
            self._fast_data(data)
            hermes = self.hermes
            if self.loop.time() >= hermes.next_tick:  # the tick first, then more reads
                hermes.tick_if_due(self.loop.time())
            return
        sniff = self._sniff
        if sniff is None:
            if self._http is not None:
                self._http_data(data)
            elif self.meter is not None and len(data) > FEED_SLICE:  # charged as it goes, as on the fast path
                for i in range(0, len(data), FEED_SLICE):
                    self._sync_phase()
                    super().data_received(data[i : i + FEED_SLICE])
                    if self.failed:
                        return
            else:
                self._sync_phase()
                super().data_received(data)
            return
        sniff += data
        if len(sniff) < 4 and b"GET "[: len(sniff)] == bytes(sniff):
            return  # too early to tell
        if sniff.startswith(b"GET "):
            # the head is checked here first: websockets drops a request it cannot parse without an answer
            end = sniff.find(b"\r\n\r\n", 0, MAX_HTTP_HEAD + 4)
            if end < 0:
                if len(sniff) > MAX_HTTP_HEAD:
                    self._sniff = None
                    self._http_reply(json_response(431, {"error": "request head too large"}))
                return  # the rest of the head is still to come
            self._sniff = None
            try:
                check_get_head(sniff[: end + 4])
            except HttpError as exc:
                self._http_reply(json_response(exc.status, {"error": exc.message}))
                return
            # websockets would parse (and answer) frames pipelined with the request before its 101 is out,
            # and before the connection has its budgets: they wait until the response is written
            self._held = bytearray(sniff[end + 4 :])
            super().data_received(bytes(sniff[: end + 4]))
        else:  # POST, or any other method (websockets would drop a request with a body unanswered)
            self._sniff = None
            self._http = bytearray()
            self._http_data(bytes(sniff))

    def eof_received(self) -> None:
        if self.fast:
            self.fast = False  # the protocol's parser sits at a frame boundary: let it see the EOF
        if self._http is not None or self._sniff:
            return None  # close the transport; the POST (if any) was incomplete
        super().eof_received()

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        client = self.hermes_client
        if client is not None:
            p = self.protocol
            code = (
                p.close_sent.code
                if p.close_sent is not None
                else (p.close_rcvd.code if p.close_rcvd is not None else None)
            )
            reason = p.close_sent.reason if p.close_sent is not None else ""
            self.hermes.hub.disconnect(client, code, reason)
        self.backlog = None

    def resume_writing(self) -> None:
        super().resume_writing()
        q = self.backlog
        if q:
            write = self.transport.write
            while q and not self.paused and self.protocol.state is OPEN:
                write(q.popleft())

    # -- incoming frames --------------------------------------------------------------------------
    def process_event(self, event: Any) -> None:
        if self.request is None or not isinstance(event, Frame) or self.fast:
            # (fast: a control frame Hermes' parser handed over, counted there already)
            super().process_event(event)
            return
        if self.failed:
            return
        op = event.opcode
        counts = self.slow_counts
        if op is _OP_BINARY or op is _OP_TEXT:
            counts.data += 1
            if not event.fin:
                counts.fragments += 1
        elif op is _OP_CONT:
            counts.continuation += 1
            counts.fragments += 1
        elif op is _OP_PING:
            counts.ping += 1
        elif op is _OP_PONG:
            counts.pong += 1
        if self.meter is not None and self._over_budget(counts):
            return
        if op is _OP_BINARY or op is _OP_TEXT or op is _OP_CONT:
            if op is not _OP_CONT:
                if event.fin:
                    self._deliver(event.data, op is _OP_TEXT)
                    return
                self._frag = [bytes(event.data)]
                self._frag_text = op is _OP_TEXT
                return
            frag = self._frag
            if frag is None:  # the protocol layer already refuses this; be safe
                return
            if event.data:
                frag.append(bytes(event.data))
            if len(frag) > MAX_FRAGMENTS:  # unreachable within the budgets; a bound of its own all the same
                self._fail(CLOSE_TOO_BIG, f"message in more than {MAX_FRAGMENTS} frames")
                return
            if event.fin:
                self._frag = None
                self._deliver(b"".join(frag), self._frag_text)
            return
        super().process_event(event)

    # -- budgets ----------------------------------------------------------------------------------
    def _over_budget(self, counts: FrameCounters) -> bool:
        """Charge the frames counted so far to the budgets; fail the connection (4430) if they exceed one."""
        meter = self.meter
        assert meter is not None
        client = self.hermes_client
        if client is not None and client.state != self.phase:
            self._switch_phase(client)
        kind = meter.charge(counts, self.loop.time())
        if kind is None:
            return False
        self.failed = True
        if client is not None:
            self.hermes.hub.budget_exceeded(client, kind)
        self._fail(CLOSE_BUDGET, f"{kind} frame budget exceeded")
        return True

    def _sync_phase(self) -> None:
        """The budgets and the message size limit of the client's current phase, before a read is parsed:
        a frame header is checked against the limit as soon as it is read, so the Subscribe that the last
        read delivered must already have raised it."""
        client = self.hermes_client
        if client is not None and self.meter is not None and client.state != self.phase:
            self._switch_phase(client)

    def _switch_phase(self, client: Client) -> None:
        cfg = self.hermes.config
        meter = self.meter
        assert meter is not None
        self.phase = client.state
        if client.kind == "monitor":
            budgets = cfg.monitor_budgets
        elif client.state == AWAIT_SUBSCRIBE:
            budgets = cfg.pre_subscribe_budgets
        elif client.state == ACTIVE:
            budgets = cfg.vehicle_budgets
        else:
            return  # closing: the budgets stay
        meter.switch(budgets)
        size = cfg.max_message_size
        if budgets.max_message is not None:
            size = min(size, budgets.max_message)
        if self.parser is not None:
            self.parser.max_message_size = size
        self.protocol.max_message_size = size

    def release_held(self) -> None:
        """The 101 is out: parse what the client sent before it, charged to the connection's budgets."""
        held = self._held
        if held is None:
            return
        self._held = None
        if len(held) > MAX_HELD:
            self.transport.resume_reading()
        if held:
            self.data_received(bytes(held))

    def drop_held(self) -> None:
        held = self._held
        self._held = None
        if held is not None and len(held) > MAX_HELD:
            self.transport.resume_reading()

    # -- incoming frames, fast path ------------------------------------------------------------------
    # Once the handshake is answered, Hermes parses client frames itself (services.common.wsframe): websockets'
    # generator-based parser costs several times more per frame, and data frames are all a vehicle sends.
    # Control frames (ping, pong, close) are handed to the protocol object whole, at a frame boundary, so it
    # keeps answering pings, tracking pongs and running the closing handshake.
    def start_fast(self, max_message_size: int) -> None:
        self.parser = FrameParser(require_mask=True, max_message_size=max_message_size)
        self.parser.counters = self.slow_counts  # frames before the switch (none, by the switch rule) count too
        self.fast = True

    def _fast_data(self, data: bytes) -> None:
        if len(data) > FEED_SLICE:
            for i in range(0, len(data), FEED_SLICE):
                self._fast_feed(data[i : i + FEED_SLICE])
                if not self.fast:  # failed, or closed: the rest of this read is not for the hub
                    return
            return
        self._fast_feed(data)

    def _fast_feed(self, data: bytes) -> None:
        parser = self.parser
        assert parser is not None
        self._sync_phase()
        try:
            events = parser.feed(data)
        except WebSocketProtocolError as exc:
            if self._over_budget(parser.counters):
                return
            self._handle_events(exc.events)
            if self.fast:
                self._fail(exc.code, exc.reason)
            return
        if self._over_budget(parser.counters):
            return
        self._handle_events(events)

    def _handle_events(self, events: list[Event]) -> None:
        for ev in events:
            if ev.__class__ is DataMessage:
                self._deliver(ev.payload, ev.text)
                client = self.hermes_client
                if client is not None and client.state == CLOSING:  # the hub closed it
                    return
            else:
                assert isinstance(ev, ControlFrame)
                super().data_received(ev.raw)
                if not self.fast or self.protocol.state is not OPEN:  # failed, or the closing handshake
                    return

    def _fail(self, code: int, reason: str) -> None:
        """Fail the connection as websockets would (close frame, then TCP close), and abort it if the peer
        has not closed its end within :data:`FAIL_LINGER` s: websockets enforces its close timeout only while
        a coroutine awaits the close, and none does here, so a peer that never closed would hold the
        connection (and its place among max_clients) for ever."""
        self.fast = False
        log.debug("failing %r: %d %s", self.hermes_client, code, reason)
        self.protocol.fail(code, reason)
        self.send_data()
        self.loop.call_later(FAIL_LINGER, self._abort_if_open)

    def _abort_if_open(self) -> None:
        if not self.connection_lost_waiter.done():
            self.transport.abort()

    def _deliver(self, data: Any, text: bool) -> None:
        early = self.early
        if early is not None:  # the connection's handler has not started: keep order, replay there
            if len(early) < 16:
                early.append((bytes(data), text))
            else:
                self.hermes.hub.counters["dropped_unexpected"] += 1
            return
        client = self.hermes_client
        if client is None:
            return
        try:
            self.hermes.hub.on_message(client, "" if text else data)
        except Exception:  # a bug, not the peer's fault: count it, keep serving
            self.hermes.hub.counters["handler_errors"] += 1
            log.exception("error handling a message from %r", client)

    # -- sending ----------------------------------------------------------------------------------
    def enqueue(self, frame: bytes) -> None:
        q = self.backlog
        if q is None:
            q = self.backlog = deque()
        if len(q) >= self.hermes.config.queue_size:
            q.popleft()
            self.queue_dropped += 1
            self.hermes.hub.counters["dropped_queue_overflow"] += 1
        q.append(frame)

    # -- POST /v1/control -------------------------------------------------------------------------
    def _http_data(self, data: bytes) -> None:
        buf = self._http
        assert buf is not None
        if len(buf) + len(data) > MAX_HTTP_HEAD + 4 + MAX_HTTP_BODY:
            self._http_reply(json_response(413, {"error": "request too large"}))
            return
        buf += data
        try:
            request = parse_request(buf)
        except HttpError as exc:
            self._http_reply(json_response(exc.status, {"error": exc.message}))
            return
        if request is not None:
            self._http_reply(self.hermes.http.post(request))

    def _http_reply(self, response: Response) -> None:
        self._http = bytearray()  # ignore whatever else arrives
        self.transport.write(response.serialize())
        self.transport.close()


class _Transport:
    """The hub's Transport: framing once, writing to many, queueing for the backed-up."""

    def __init__(self, server: HermesServer) -> None:
        self.server = server
        self.tasks: set[asyncio.Task[None]] = set()

    def fanout(self, clients: Sequence[Client], message: bytes | str) -> None:
        if isinstance(message, str):
            frame = encode_frame(OP_TEXT, message.encode())
        else:
            frame = encode_frame(OP_BINARY, message)
        for c in clients:
            ws: _HermesConnection = c.link
            if ws.protocol.state is not OPEN:
                continue
            try:
                if ws.backlog or ws.paused:
                    ws.enqueue(frame)
                else:
                    ws.transport.write(frame)
            except Exception:  # a transport in the middle of closing
                log.debug("write to %r failed", c, exc_info=True)

    def close(self, client: Client, code: int, reason: str) -> None:
        ws: _HermesConnection = client.link
        task = asyncio.get_running_loop().create_task(ws.close(code, close_reason(reason)))
        self.tasks.add(task)
        task.add_done_callback(self._closed)

    def _closed(self, task: asyncio.Task[None]) -> None:
        self.tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.debug("closing a connection failed: %s", task.exception())


class HermesServer:
    """The Hermes traffic manager.  ``async with HermesServer(cfg) as hermes:`` listens once entered."""

    def __init__(self, config: HermesConfig | None = None, **kwargs: Any) -> None:
        self.config = config if config is not None else HermesConfig(**kwargs)
        self.config.validate()
        cfg = self.config
        self.tokens = TokenTable.load(cfg.auth_file) if cfg.auth_file else TokenTable.open()
        self.intersections = self._load_intersections(cfg.intersections)
        self.ssl_context = self._ssl_context() if cfg.tls_cert else None
        self._transport = _Transport(self)
        self.hub: Hub = None  # type: ignore[assignment]  # built in start(): it needs the start time
        self._ws_server: Server | None = None
        self._tick_task: asyncio.Task[None] | None = None
        self._log_fh: Any = None
        self._started_mono = 0.0
        self._last_tick_mono = 0.0
        self._period = 1.0 / self.config.rate
        self.tick_buckets = [0] * (len(TICK_BUCKETS) + 1)  # histogram of the time one tick takes
        self.tick_seconds_sum = 0.0
        self.next_tick = math.inf  # loop time of the next traffic update (set when the tick task starts)
        self.tick_seconds_last = 0.0
        self.tick_seconds_max = 0.0
        self.port = 0
        self._conn_cls = type("HermesConnection", (_HermesConnection,), {"hermes": self})
        self._metrics_registry: Any = None
        self.cluster: Any = None  # the NATS adapter (services.hermes.cluster.NatsCluster) with --nats

    # -- public API -------------------------------------------------------------------------------
    @property
    def server_epoch(self) -> int:
        return self.hub.server_epoch

    @property
    def counters(self) -> dict[str, int]:
        return self.hub.counters

    @property
    def url(self) -> str:
        scheme = "wss" if self.ssl_context else "ws"
        host = self.config.host
        if ":" in host:
            host = f"[{host}]"
        return f"{scheme}://{host}:{self.port}"

    @property
    def http_url(self) -> str:
        return ("https" if self.ssl_context else "http") + self.url[self.url.index(":") :]

    async def start(self) -> None:
        cfg = self.config
        epoch = time.time_ns() // 1000
        if cfg.log_file:
            try:
                self._log_fh = open(cfg.log_file, "a", encoding="utf-8", buffering=1)  # noqa: SIM115
            except OSError as exc:
                raise ConfigError(f"cannot open event log {cfg.log_file}: {exc}") from exc
        hub_options: dict[str, Any] = dict(
            rate=cfg.rate,
            stale_ms=cfg.stale_ms,
            relay=cfg.relay,
            server_epoch=epoch,
            tokens=self.tokens,
            limits=cfg.limits,
            groups=[i.name for i in self.intersections],
            on_event=self._event,
        )
        if cfg.nats:
            self.hub = await self._cluster_hub(hub_options)
        else:
            self.hub = Hub(self._transport, **hub_options)
        self._metrics_registry = new_registry(
            HermesCollector(self.hub, self._client_queues, self._extra_metrics, self._tick_histogram)
        )
        self.http = HermesHttp(
            self.hub,
            self.tokens,
            rate=cfg.rate,
            intersections=self.intersections,
            metrics_text=self.metrics_text,
            last_tick=lambda: self._last_tick_mono,
            started=time.monotonic(),
            cluster_info=self.cluster_info if self.cluster is not None else None,
        )
        if not self.tokens.enabled:
            log.warning(
                "Hermes runs OPEN (no --auth file): any client may subscribe as any vehicle, "
                "monitor and set control-side info"
            )
        self._ws_server = await serve(
            self._handler,
            cfg.host,
            cfg.port,
            process_request=self._process_request,
            process_response=self._process_response,
            compression=None,
            max_size=cfg.max_message_size,
            max_queue=None,
            write_limit=cfg.write_limit,
            ping_interval=cfg.ping_interval,
            ping_timeout=cfg.ping_interval,
            close_timeout=5,
            open_timeout=cfg.handshake_timeout,
            ssl=self.ssl_context,
            create_connection=self._conn_cls,
            logger=WEBSOCKETS_LOG,
            server_header="cic-hermes",
            backlog=1024,  # a fleet reconnecting at once after an outage
        )
        sock = self._ws_server.sockets[0]
        self.port = sock.getsockname()[1]
        self._started_mono = time.monotonic()
        self._tick_task = asyncio.get_running_loop().create_task(self._tick_loop(), name="hermes-tick")
        self._event(
            {
                "event": "start",
                "url": self.url,
                "serverEpoch": epoch,
                "rate": cfg.rate,
                "relay": cfg.relay,
                "auth": self.tokens.enabled,
            }
        )
        auth = "on" if self.tokens.enabled else "OFF"
        log.info(
            "Hermes listening on %s (rate %.1f Hz, stale %.0f ms, relay %s, auth %s, epoch %d)",
            self.url,
            cfg.rate,
            cfg.stale_ms,
            cfg.relay,
            auth,
            epoch,
        )

    async def _cluster_hub(self, hub_options: dict[str, Any]) -> Hub:
        """A site of a cluster: its NATS connection, then its hub (imported only with --nats)."""
        from services.hermes.cluster import ClusterConfig, ClusterError, ClusterHub, NatsCluster

        cfg = self.config
        try:
            ccfg = ClusterConfig(servers=tuple(cfg.nats), site=cfg.site, kv_replicas=cfg.nats_replicas)
            cluster = NatsCluster(ccfg)
            await cluster.connect()
        except ClusterError as exc:
            raise ConfigError(str(exc)) from exc
        self.cluster = cluster
        hub = ClusterHub(self._transport, site=cfg.site, link=cluster, config=ccfg, **hub_options)
        cluster.attach(hub)
        cluster.start()
        return hub

    def cluster_info(self) -> dict[str, Any] | None:
        """A site's part in its cluster (None without --nats): for /healthz and the health record."""
        if self.cluster is None:
            return None
        info: dict[str, Any] = self.cluster.hub.cluster_info()
        info["connected"] = self.cluster.connected
        return info

    async def close(self) -> None:
        if self._tick_task is not None:
            self._tick_task.cancel()
            try:
                await self._tick_task
            except asyncio.CancelledError:
                pass
            self._tick_task = None
        if self._ws_server is not None:
            self._ws_server.close(close_connections=True)
            await self._ws_server.wait_closed()
            self._ws_server = None
            if self.cluster is not None:
                await self.cluster.close()
            self._event({"event": "stop", "counters": dict(self.hub.counters)})
            log.info("Hermes stopped")
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None

    async def __aenter__(self) -> HermesServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def metrics_text(self) -> bytes:
        return render_metrics(self._metrics_registry)

    # -- ticks ------------------------------------------------------------------------------------
    async def _tick_loop(self) -> None:
        loop = asyncio.get_running_loop()
        self.next_tick = loop.time() + self._period
        while True:
            delay = self.next_tick - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            self.tick_if_due(loop.time())

    def tick_if_due(self, now: float) -> None:
        """Send the traffic update if its time has come.  Called by the tick task and, so that a busy loop
        does not hold the tick back behind a long run of reads, by every connection's read callback."""
        if now < self.next_tick:
            return
        period = self._period
        late = now - self.next_tick
        if late > period:  # overloaded: skip the missed ticks rather than burst them
            missed = int(late / period)
            self.next_tick += missed * period
            self.hub.counters["ticks_skipped"] += missed
        self.next_tick += period
        t0 = time.perf_counter()
        try:
            self.hub.tick()
        except Exception:
            self.hub.counters["handler_errors"] += 1
            log.exception("error in tick")
        dt = time.perf_counter() - t0
        self.tick_seconds_last = dt
        if dt > self.tick_seconds_max:
            self.tick_seconds_max = dt
        self.tick_seconds_sum += dt
        self.tick_buckets[bisect.bisect_left(TICK_BUCKETS, dt)] += 1
        self._last_tick_mono = time.monotonic()

    # -- connections ------------------------------------------------------------------------------
    def _process_request(self, conn: ServerConnection, request: Request) -> Response | None:
        ws = cast(_HermesConnection, conn)
        parts = urlsplit(request.path)
        path = parts.path
        query = parse_qs(parts.query)
        if request.method != "GET":
            return json_response(405, {"error": f"{request.method} not allowed on {path}"})
        if path == PATH_VEHICLES or path == PATH_MONITOR:
            if len(self.hub.clients) >= self.config.max_clients:
                return json_response(503, {"error": "too many connections"})
            peer = _peer(ws)
            if path == PATH_VEHICLES:
                client = Client("vehicle", ws, peer=peer)
            else:
                inter = query.get("intersection", [""])[0] or None
                client = Client("monitor", ws, peer=peer, intersection=inter)
                try:
                    token = bearer_token(request.headers, query)
                except HttpError as exc:
                    return json_response(exc.status, {"error": exc.message})
                if not self.tokens.allows_monitor(token):
                    ws.hermes_reject = (CLOSE_AUTH, "bad or missing token")
                    self.hub.counters["rejected_bad_token"] += 1
                    return None
                if inter is not None:
                    inter = normalise_name(inter)
                    if inter is None:
                        ws.hermes_reject = (CLOSE_PROTOCOL, "bad intersection name")
                        return None
                    client.intersection = inter
            ws.hermes_client = client
            ws.meter = FrameMeter(self.config.pre_subscribe_budgets, ws.loop.time())
            ws._switch_phase(client)
            self.hub.connect(client)
            return None
        return self.http.get(path, request.headers, query)

    def _process_response(self, conn: ServerConnection, request: Request, response: Response) -> None:
        ws = cast(_HermesConnection, conn)
        # Switch to Hermes' own frame parser right before the 101 goes out, while the protocol's parser
        # is at a frame boundary (a client sends no frame before it has the 101).
        ok = ws.hermes_client is not None and ws.hermes_reject is None
        if response.status_code == 101 and ok:
            if self.config.fast_parser and not ws.protocol.reader.buffer:
                ws.start_fast(ws.protocol.max_message_size or self.config.max_message_size)
            # the 101 is written right after this returns, without yielding: then the held frames
            ws.loop.call_soon(ws.release_held)
        else:  # an HTTP answer, or a refusal (closed at once): what the client sent early is not read
            ws.drop_held()
        return None

    async def _handler(self, conn: ServerConnection) -> None:
        ws = cast(_HermesConnection, conn)
        if ws.hermes_reject is not None:
            await ws.close(*ws.hermes_reject)
            return
        client = ws.hermes_client
        if client is None:
            return
        early, ws.early = ws.early, None
        for data, text in early or ():
            ws._deliver(data, text)
        timer = None
        if client.kind == "vehicle":
            timer = asyncio.get_running_loop().call_later(
                self.config.subscribe_timeout, self._subscribe_timeout, client
            )
        try:
            await ws.wait_closed()
        finally:
            if timer is not None:
                timer.cancel()

    def _subscribe_timeout(self, client: Client) -> None:
        if client.vehicle is None and client in self.hub.clients:
            self.hub.close(client, CLOSE_PROTOCOL, "no cic.Subscribe in time", "closed_subscribe_timeout")

    # -- helpers ----------------------------------------------------------------------------------
    def _client_queues(self) -> list[tuple[str, str, int, int, int]]:
        out = []
        for c in list(self.hub.clients):
            ws: _HermesConnection = c.link
            q = ws.backlog
            try:
                buffered = ws.transport.get_write_buffer_size()
            except Exception:
                buffered = 0
            out.append((c.kind, c.name, len(q) if q else 0, buffered, ws.queue_dropped))
        return out

    def _tick_histogram(self) -> tuple[list[tuple[str, float]], float]:
        buckets, acc = [], 0
        for bound, n in zip((*map(str, TICK_BUCKETS), "+Inf"), self.tick_buckets, strict=True):
            acc += n
            buckets.append((bound, float(acc)))
        return buckets, self.tick_seconds_sum

    def _extra_metrics(self) -> dict[str, float]:
        out = {
            "tick_seconds_last": self.tick_seconds_last,
            "tick_seconds_max": self.tick_seconds_max,
            "rate_hz": self.config.rate,
        }
        info = self.cluster_info()
        if info is not None:
            out["cluster_connected"] = float(info["connected"])
            out["cluster_cut_off"] = float(info["cutOff"])
            out["cluster_owned_groups"] = float(len(info["owned"]))
            out["cluster_sites_alive"] = float(len(info["sites"]))
            out["cluster_groups_silent"] = float(len(info["silent"]))
            c = self.hub.counters
            out.update((k, float(v)) for k, v in c.items() if k not in _HUB_COUNTERS)  # the cluster's own
        return out

    def _event(self, doc: dict[str, Any]) -> None:
        log.debug("event %s", doc)
        fh = self._log_fh
        if fh is not None:
            try:
                fh.write(json.dumps({"ts": round(time.time(), 6), **doc}, default=str) + "\n")
            except (OSError, ValueError):
                log.debug("cannot write the event log", exc_info=True)

    def _ssl_context(self) -> ssl.SSLContext:
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        try:
            ctx.load_cert_chain(str(self.config.tls_cert), str(self.config.tls_key))
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(f"cannot load TLS certificate/key: {exc}") from exc
        return ctx

    @staticmethod
    def _load_intersections(paths: Sequence[str]) -> list[Any]:
        if not paths:
            return []
        from services.common.geometry import Intersection, IntersectionError

        out = []
        for p in paths:
            try:
                out.append(Intersection.load(p))
            except IntersectionError as exc:
                raise ConfigError(str(exc)) from exc
        return out


def _peer(ws: ServerConnection) -> str:
    try:
        addr = ws.remote_address
    except Exception:
        return "?"
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)

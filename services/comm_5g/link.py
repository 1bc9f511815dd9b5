"""comm_5g on the network: the vehicle's OD4 LAN on one side, one or more WebSocket links to Hermes on the other.

Programmatic use (the demo and the tests run it in-process)::

    cfg = Comm5GConfig(cid=111, sender_stamp=0, hermes_urls=("ws://127.0.0.1:8080/v1/vehicles",),
                       whoami="XC90", vehicle_type="car", automation="autonomous", length=4.6,
                       intersection="scenarios/astazero-intersection.yaml", mcast_if="127.0.0.1")
    async with Comm5G(cfg) as comm:
        ...   # comm.counters(), comm.state_rtt(), comm.links

What it does (the decisions are in the pure core, :mod:`services.comm_5g.core`):

- **Inputs** (LAN): GeodeticWgs84Reading and GeodeticHeadingReading from ``gnss_id``, GroundSpeedReading
  from ``speed_id``, AccelerationReading from ``accel_id``, ControllerState from ``controller_id`` (None:
  any sender) feed the :class:`~services.comm_5g.core.StatusBuilder`.
- **Sender** (time-triggered at ``freq``): one status per tick, the same bytes on every subscribed link;
  localSequence +1 per status, 0 again when the vehicle subscribes after losing every link (as the paper
  does; a link that comes back while another is up continues the count, which any Hermes accepts).
- **Receiver** (event-triggered, per link): a TrafficUpdate goes through the one
  :class:`~services.comm_5g.core.SequenceFilter` shared by all links, so the first copy of each
  (serverEpoch, globalSequence) wins; accepted ones are replayed on the LAN as NeighbourState per other
  vehicle, the TrafficUpdate summary and a LinkStatus.  Single relayed statuses (Hermes' immediate mode)
  are replayed as NeighbourState, never older or repeated.  Own statuses coming back give the state RTT.
- **Redundant links**: every link subscribes with the same ``linkSession`` (a random non-zero 63-bit number
  drawn at start-up), so a Hermes that knows the field takes a second link of the vehicle into the same
  subscription and both stay connected; one that refuses it as a duplicate whoami (4409, an older Hermes)
  leaves that link as a standby that retries at least every second and takes over when the other goes.
- **Link loss**: a link that closes, or that brings no update for ``link_timeout_ms``, is inactive; with
  no active link, LinkStatus(status=0) goes out at once and then every ``inactive_period_s``.  A closed
  link (or one silent for ``silence_timeout_s``) reconnects with exponential backoff and jitter and
  subscribes again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import secrets
import ssl
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from odvd.codec import Envelope, TimeStamp
from odvd.errors import EncodeError
from odvd.messages import MessageSet, default_message_set
from odvd.session import OD4Session
from services.comm_5g.core import (
    AUTOMATION,
    VEHICLE_TYPES,
    Backoff,
    Replayer,
    SequenceFilter,
    StateRttTracker,
    StatusBuilder,
    VehicleIdentity,
    Verdict,
)
from services.common.geometry import Intersection
from services.common.hermes_protocol import (
    CLOSE_AUTH,
    CLOSE_DUPLICATE,
    CLOSE_NAMES,
    MAX_SERVER_MESSAGE,
    ParsedMessage,
    normalise_name,
    parse_server_message,
    subscribe_frame,
)

__all__ = ["Comm5G", "Comm5GConfig", "Comm5GError", "LinkInfo"]

log = logging.getLogger("services.comm_5g")

#: Largest WebSocket message taken from Hermes (an update for ~5000 vehicles); above it the link closes (1009).
MAX_MESSAGE_SIZE = MAX_SERVER_MESSAGE
#: Statuses a link holds while its socket is backed up; the oldest is dropped first (counted).
SEND_QUEUE = 4
#: How often the monitor loop looks at link timeouts.
MONITOR_PERIOD = 0.025


class Comm5GError(ValueError):
    """comm_5g's configuration is invalid."""


@dataclass(frozen=True)
class Comm5GConfig:
    """Everything comm_5g needs; ``cic comm-5g`` fills it from flags and CIC_* variables."""

    cid: int
    sender_stamp: int
    hermes_urls: Sequence[str]
    whoami: str
    vehicle_type: int | str  # 1..4 or car / truck / bus / emergency
    automation: int | str  # 1, 2 or autonomous / human
    length: float  # m
    intersection: Intersection | str | Path
    token: str = ""
    freq: float = 20.0  # statuses per second
    mcast_if: str | None = None
    ttl: int = 1
    # senderStamps of the LAN inputs (None: any sender)
    gnss_id: int | None = 0
    speed_id: int | None = None
    accel_id: int | None = None
    controller_id: int | None = None
    stale_input_ms: float = 500.0  # position/speed older than this: inputsStale
    path_name: str | None = None  # None: the path nearest to the vehicle
    link_timeout_ms: float = 150.0  # no update for this long: the link is inactive (3 ticks at 20 Hz)
    connection_timeout_ms: float = 500.0  # no update for this long: our statuses say connectionStatus 0
    silence_timeout_s: float = 2.0  # nothing at all for this long: drop the connection and reconnect
    failover_after_s: float = 1.0  # current serverEpoch silent this long: take another server's updates
    connect_timeout_s: float = 2.0  # TCP + WebSocket handshake + SubscribeAck
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 5.0
    inactive_period_s: float = 0.1  # LinkStatus(status=0) period while no link is active
    rtt_log_period_s: float = 10.0
    max_message_size: int = MAX_MESSAGE_SIZE
    send_queue: int = SEND_QUEUE
    tls_ca: str | None = None  # CA file to verify a wss:// Hermes (default: the system's)

    def validate(self) -> None:
        if not self.hermes_urls:
            raise Comm5GError("at least one Hermes URL is needed")
        for url in self.hermes_urls:
            if not (url.startswith("ws://") or url.startswith("wss://")):
                raise Comm5GError(f"Hermes URL must be ws:// or wss://, got {url!r}")
        if len(set(self.hermes_urls)) != len(self.hermes_urls):
            raise Comm5GError("the same Hermes URL is given twice")
        if normalise_name(self.whoami) != self.whoami:
            raise Comm5GError(f"whoami must be 1..64 printable characters (NFC) without spaces, invisible characters "
                              f"or commas, got {self.whoami!r}")  # fmt: skip
        vehicle_type(self.vehicle_type)
        automation(self.automation)
        if not (math.isfinite(self.length) and 0 < self.length < 100):
            raise Comm5GError(f"length must be in (0, 100) m, got {self.length}")
        if not (math.isfinite(self.freq) and 0 < self.freq <= 1000):
            raise Comm5GError(f"freq must be in (0, 1000] Hz, got {self.freq}")
        if not 0 <= self.sender_stamp <= 0xFFFFFFFF:
            raise Comm5GError(f"sender stamp must fit uint32, got {self.sender_stamp}")
        for name in ("stale_input_ms", "link_timeout_ms", "connection_timeout_ms", "silence_timeout_s",
                     "failover_after_s", "connect_timeout_s", "backoff_initial_s", "backoff_max_s",
                     "inactive_period_s", "rtt_log_period_s"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise Comm5GError(f"{name} must be positive, got {v}")
        if self.backoff_initial_s > self.backoff_max_s:
            raise Comm5GError("backoff_initial_s must not exceed backoff_max_s")
        if self.max_message_size < 1024 or self.send_queue < 1:
            raise Comm5GError("max_message_size must be >= 1024 and send_queue >= 1")


def vehicle_type(v: int | str) -> int:
    if isinstance(v, str):
        if v.lower() not in VEHICLE_TYPES:
            raise Comm5GError(f"vehicle type must be one of {sorted(VEHICLE_TYPES)}, got {v!r}")
        return VEHICLE_TYPES[v.lower()]
    if v not in VEHICLE_TYPES.values():
        raise Comm5GError(f"vehicle type must be 1..4, got {v!r}")
    return int(v)


def automation(v: int | str) -> int:
    if isinstance(v, str):
        if v.lower() not in AUTOMATION:
            raise Comm5GError(f"automation must be one of {sorted(AUTOMATION)}, got {v!r}")
        return AUTOMATION[v.lower()]
    if v not in AUTOMATION.values():
        raise Comm5GError(f"automation must be 1 or 2, got {v!r}")
    return int(v)


LINK_COUNTERS = ("connects", "connect_failures", "subscriptions", "rejected", "disconnects", "silence_aborts",
                 "messages", "updates", "duplicates", "relays", "statuses_sent", "dropped_send_backlog",
                 "send_errors")  # fmt: skip


@dataclass
class LinkInfo:
    """One link's state, as the service sees it (read-only for callers)."""

    url: str
    index: int
    state: str = "idle"  # idle, connecting, subscribed, backoff, closed
    node_id: int = 0
    server_epoch: int = 0
    subscribed_at: float = -math.inf  # monotonic
    last_update: float = -math.inf  # monotonic time of the last TrafficUpdate received
    last_rx: float = -math.inf  # monotonic time of the last message of any kind
    last_close_code: int | None = None
    close_codes: dict[int, int] = field(default_factory=dict)  # how often each WebSocket close code ended a link
    last_error: str = ""
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LINK_COUNTERS, 0))

    def active(self, now: float, timeout: float) -> bool:
        """Subscribed, and a TrafficUpdate came within ``timeout`` seconds."""
        return self.state == "subscribed" and now - self.last_update <= timeout

    def connection_status(self, now: float, timeout: float) -> int:
        """1 unless the link has lost its updates (a fresh subscription gets ``timeout`` to bring one)."""
        if self.state != "subscribed":
            return 0
        return 1 if now - max(self.last_update, self.subscribed_at) <= timeout else 0


class _Link:
    """One WebSocket link to Hermes: connect, subscribe, read, write; reconnect after a loss."""

    def __init__(self, comm: Comm5G, url: str, index: int) -> None:
        self.comm = comm
        self.info = LinkInfo(url, index)
        self.ws: ClientConnection | None = None
        self.queue: deque[bytes] = deque()
        self.wakeup = asyncio.Event()
        cfg = comm.config
        self.backoff = Backoff(cfg.backoff_initial_s, cfg.backoff_max_s)
        self.task: asyncio.Task[None] | None = None
        self._logged: set[str] = set()

    def _log_once(self, key: str, level: int, msg: str, *args: object) -> None:
        if key not in self._logged:
            self._logged.add(key)
            log.log(level, msg, *args)

    # --- sending ----------------------------------------------------------------------------------
    def enqueue(self, frame: bytes) -> None:
        if len(self.queue) >= self.comm.config.send_queue:
            self.queue.popleft()
            self.info.counters["dropped_send_backlog"] += 1
        self.queue.append(frame)
        self.wakeup.set()

    async def _writer(self, ws: ClientConnection) -> None:
        q = self.queue
        while True:
            while not q:
                self.wakeup.clear()
                await self.wakeup.wait()
            frame = q.popleft()
            await ws.send(frame)
            self.info.counters["statuses_sent"] += 1

    # --- the connection loop ---------------------------------------------------------------------
    async def run(self) -> None:
        info = self.info
        while True:
            delay = None
            try:
                await self._session()
                delay = self.backoff.next()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # every failure of one attempt: count, log once per kind, retry
                info.last_error = f"{type(exc).__name__}: {exc}"
                self._log_once(f"err:{type(exc).__name__}", logging.WARNING, "link %s: %s (logged once)",
                               info.url, info.last_error)  # fmt: skip
                delay = self.backoff.next()
            finally:
                if info.last_close_code is not None:
                    info.close_codes[info.last_close_code] = info.close_codes.get(info.last_close_code, 0) + 1
                was = info.state
                info.state = "backoff"
                self.ws = None
                self.queue.clear()
                if was == "subscribed" and self.comm._started:
                    info.counters["disconnects"] += 1
                    log.info("link %s lost (close code %s)", info.url, info.last_close_code)
                self.comm._link_changed()
            if info.last_close_code == CLOSE_DUPLICATE:
                delay = min(delay, 1.0)  # the whoami is taken: maybe our own old connection, about to go
            await asyncio.sleep(delay)

    async def _session(self) -> None:
        comm, info, cfg = self.comm, self.info, self.comm.config
        info.state = "connecting"
        info.last_close_code = None
        info.counters["connects"] += 1
        try:
            async with asyncio.timeout(cfg.connect_timeout_s):
                ws = await connect(
                    info.url,
                    compression=None,
                    proxy=None,
                    open_timeout=None,  # the timeout around covers TCP, TLS and the handshake
                    ping_interval=None,  # the 20 Hz updates are the heartbeat (silence_timeout_s)
                    close_timeout=1.0,
                    max_size=cfg.max_message_size,
                    max_queue=64,
                    ssl=comm.ssl_context if info.url.startswith("wss://") else None,
                    user_agent_header=f"cic-comm-5g ({cfg.whoami})",
                )
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            info.counters["connect_failures"] += 1
            info.last_error = f"{type(exc).__name__}: {exc}"
            self._log_once("connect", logging.WARNING, "link %s: cannot connect: %s (retrying with backoff; "
                           "logged once)", info.url, info.last_error)  # fmt: skip
            return
        self.ws = ws
        try:
            await ws.send(comm._subscribe_frame)
            ack = await self._await_ack(ws, cfg.connect_timeout_s)
            if ack is None:
                return
            info.state = "subscribed"
            info.node_id = ack.nodeId
            info.server_epoch = ack.serverEpoch
            info.subscribed_at = info.last_rx = time.monotonic()
            info.last_update = -math.inf
            if not any(other.info.state == "subscribed" for other in comm._links if other is not self):
                comm.next_sequence = 0  # a new subscription of the vehicle: localSequence starts again at 0
            info.counters["subscriptions"] += 1
            self.backoff.reset()
            self._logged.discard("connect")
            log.info("link %s subscribed as %s: nodeId %d, serverEpoch %d", info.url, cfg.whoami, ack.nodeId,
                     ack.serverEpoch)  # fmt: skip
            comm._link_changed()
            writer = asyncio.create_task(self._writer(ws))
            try:
                async for message in ws:
                    comm._on_message(self, message)
            finally:
                writer.cancel()
                with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                    await writer
        except ConnectionClosed:
            pass
        finally:
            info.last_close_code = info.last_close_code or _close_code(ws)
            await self._drop(ws)

    async def _await_ack(self, ws: ClientConnection, timeout: float) -> Any:
        comm, info = self.comm, self.info
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                info.last_error = "no SubscribeAck in time"
                self._log_once("ack-timeout", logging.WARNING, "link %s: no SubscribeAck within %.1f s", info.url,
                               timeout)  # fmt: skip
                return None
            try:
                async with asyncio.timeout(left):
                    message = await ws.recv()
            except TimeoutError:
                continue
            info.last_rx = time.monotonic()
            if isinstance(message, str):
                comm._malformed(self, "text message from Hermes")
                continue
            parsed = parse_server_message(message, comm.ms)
            if not parsed.acks:
                comm._count_parse(self, parsed)
                continue
            ack = parsed.acks[0]
            if not ack.accepted:
                info.counters["rejected"] += 1
                # Hermes closes with its reason code right after the ack; wait for it
                with contextlib.suppress(TimeoutError, ConnectionClosed):
                    async with asyncio.timeout(1.0):
                        await ws.wait_closed()
                code = _close_code(ws)
                info.last_close_code = code
                info.last_error = f"rejected ({code}): {ack.reason}"
                comm.counters_[f"rejected_{CLOSE_NAMES.get(code or 0, 'other')}"] += 1
                if code == CLOSE_DUPLICATE and any(o.info.state == "subscribed" for o in comm._links if o is not self):
                    self._log_once("standby", logging.WARNING, "link %s: Hermes refused a second link of %s (4409; "
                                   "a Hermes without linkSession?): the link stays a standby that takes over when "
                                   "the other one goes (logged once)", info.url, comm.config.whoami)  # fmt: skip
                    return None
                level = logging.ERROR if code == CLOSE_AUTH else logging.WARNING
                self._log_once(f"reject:{code}", level, "link %s: Hermes refused the subscription (%s): %s",
                               info.url, code, ack.reason)  # fmt: skip
                return None
            return ack

    async def _drop(self, ws: ClientConnection) -> None:
        """Close the connection (a short close handshake if it is still open), and always release it."""
        try:
            if ws.state.name in ("OPEN", "CLOSING"):
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(0.5):
                        await ws.close()
        finally:
            with contextlib.suppress(Exception):
                ws.transport.abort()

    def abort(self) -> None:
        """Drop the connection now (a silent link): the reader sees it closed and the loop reconnects."""
        ws = self.ws
        if ws is not None:
            ws.transport.abort()


def _close_code(ws: ClientConnection) -> int:
    """The close code that ended a connection: Hermes' if it sent one, else ours, else 1006 (no close frame)."""
    p = ws.protocol
    if p.close_rcvd is not None:
        return int(p.close_rcvd.code)
    if p.close_sent is not None:
        return int(p.close_sent.code)
    return 1006


class Comm5G:
    """The comm_5g service: LAN inputs -> VehicleStatus -> Hermes, and Hermes' updates -> LAN."""

    def __init__(self, config: Comm5GConfig, *, message_set: MessageSet | None = None) -> None:
        config.validate()
        self.config = config
        self.ms = message_set or default_message_set()
        inter = config.intersection
        self.intersection = inter if isinstance(inter, Intersection) else Intersection.load(inter)
        self.identity = VehicleIdentity(config.whoami, vehicle_type(config.vehicle_type),
                                        automation(config.automation), float(config.length))  # fmt: skip
        self.builder = StatusBuilder(self.ms, self.intersection, self.identity, path_name=config.path_name,
                                     input_max_age=config.stale_input_ms / 1e3)  # fmt: skip
        self.filter = SequenceFilter(failover_after=config.failover_after_s)
        self.replayer = Replayer(self.ms, config.whoami, config.sender_stamp)
        self.rtt = StateRttTracker(window=config.rtt_log_period_s)
        self.od4 = OD4Session(config.cid, message_set=self.ms, mcast_if=config.mcast_if, ttl=config.ttl,
                              sender_stamp=config.sender_stamp)  # fmt: skip
        self.ssl_context: ssl.SSLContext | None = None
        if any(u.startswith("wss://") for u in config.hermes_urls):
            self.ssl_context = ssl.create_default_context(cafile=config.tls_ca)
        self._links = [_Link(self, url, i) for i, url in enumerate(config.hermes_urls)]
        self.counters_: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        #: sent in the Subscribe of every link: a Hermes takes the links of one linkSession as one subscription
        self.link_session = secrets.randbits(63) | 1
        self._subscribe_frame = subscribe_frame(
            self.ms, whoami=config.whoami, vehicle_type=self.identity.vehicle_type,
            automation=self.identity.automation, length=self.identity.length, intersection=self.intersection.name,
            token=config.token, link_session=self.link_session, sender_stamp=config.sender_stamp,
        )  # fmt: skip
        self._ls_cls = self.ms.cls("cic.LinkStatus")
        self._tasks: list[asyncio.Task[Any]] = []
        self._last_ts = 0
        self._any_active = False
        self._last_inactive = -math.inf
        self._last_rtt_log = 0.0
        self._logged: set[str] = set()
        self._started = False
        self.link_timeout = config.link_timeout_ms / 1e3
        self.next_sequence = 0  # localSequence of the next status
        self.connection_timeout = config.connection_timeout_ms / 1e3
        #: (counters, state RTT) as of the last monitor pass, for readers in other threads (metrics)
        self.metrics_snapshot: tuple[dict[str, Any], dict[str, float]] = ({}, {})
        self._last_snapshot = -math.inf

    # --- lifecycle --------------------------------------------------------------------------------
    async def start(self) -> Comm5G:
        await self.od4.start()
        od4, cfg = self.od4, self.config
        od4.on("opendlv.proxy.GeodeticWgs84Reading", self._on_position)
        od4.on("opendlv.proxy.GeodeticHeadingReading", self._on_heading)
        od4.on("opendlv.proxy.GroundSpeedReading", self._on_speed)
        od4.on("opendlv.proxy.AccelerationReading", self._on_acceleration)
        od4.on("cic.ControllerState", self._on_controller)
        self._last_rtt_log = time.monotonic()
        for link in self._links:
            link.task = asyncio.create_task(link.run(), name=f"comm5g-link-{link.info.index}")
            self._tasks.append(link.task)
        self._tasks.append(asyncio.create_task(od4.time_trigger(cfg.freq, self._tick), name="comm5g-sender"))
        self._tasks.append(asyncio.create_task(self._monitor(), name="comm5g-monitor"))
        self._started = True
        log.info("comm_5g %s (%s) on CID %d: %d Hermes link(s), %.1f Hz, intersection %s", cfg.whoami,
                 self.identity, cfg.cid, len(self._links), cfg.freq, self.intersection.name)  # fmt: skip
        self._publish_link_status(time.monotonic())
        return self

    async def close(self) -> None:
        self._started = False
        for link in self._links:
            link.abort()
        pending = set(self._tasks)
        while pending:  # cancel until done: a cancellation can race with a connect that just completed
            for t in pending:
                t.cancel()
            _, pending = await asyncio.wait(pending, timeout=0.5)
        self._tasks.clear()
        for link in self._links:
            link.info.state = "closed"
        if self.od4.running:
            with contextlib.suppress(Exception):
                self._publish_link_status(time.monotonic(), force_inactive=True)
        await self.od4.close()

    async def __aenter__(self) -> Comm5G:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --- introspection ----------------------------------------------------------------------------
    @property
    def links(self) -> list[LinkInfo]:
        return [link.info for link in self._links]

    def active_links(self, now: float | None = None) -> int:
        now = time.monotonic() if now is None else now
        return sum(1 for link in self._links if link.info.active(now, self.link_timeout))

    def state_rtt(self) -> dict[str, float]:
        """Latest state RTT and p50/p99 over the window (ms), and the software share (RTT minus tick wait)."""
        now = time.monotonic()
        n, p50, p99 = self.rtt.stats(now)
        _, s50, s99 = self.rtt.software_stats(now)
        return {"samples": n, "latest_ms": self.rtt.latest_ms, "p50_ms": p50, "p99_ms": p99,
                "software_p50_ms": s50, "software_p99_ms": s99, "total_samples": self.rtt.count}  # fmt: skip

    def counters(self) -> dict[str, Any]:
        """Every counter (for the health record and the metrics)."""
        out: dict[str, Any] = dict(self.counters_)
        f = self.filter
        out["dropped_out_of_sequence"] = f.dropped_out_of_sequence
        out["dropped_duplicate"] = f.dropped_duplicate
        out["dropped_implausible"] = f.dropped_implausible
        out["resyncs"] = f.counts[Verdict.RESYNC]
        out["updates_accepted"] = sum(f.counts[v] for v in Verdict if v.accepted)
        out["epoch_changes"] = f.counts[Verdict.NEW_EPOCH] + f.counts[Verdict.FAILOVER]
        out["dropped_older_neighbour"] = self.replayer.dropped_older_neighbour
        out["skipped_repeated_neighbour"] = self.replayer.skipped_repeated_neighbour
        out["dropped_duplicate_relay"] = self.replayer.dropped_duplicate_relay
        out["reconnects"] = sum(max(0, link.info.counters["subscriptions"] - 1) for link in self._links)
        for link in self._links:
            for k, v in link.info.counters.items():
                out[k] = out.get(k, 0) + v
        out["active_links"] = self.active_links()
        out["links_connected"] = sum(1 for link in self._links if link.info.state == "subscribed")
        for link in self._links:
            i, lc = link.info.index, link.info.counters
            out[f"link{i}_updates"] = lc["updates"]
            out[f"link{i}_duplicates"] = lc["duplicates"]
        out["state_rtt_ms"] = round(self.rtt.latest_ms, 3)
        n, p50, p99 = self.rtt.stats(time.monotonic())
        out["state_rtt_p50_ms"] = round(p50, 3) if n else None
        out["state_rtt_p99_ms"] = round(p99, 3) if n else None
        out["state_rtt_samples"] = self.rtt.count
        for k, v in self.od4.counters.as_dict().items():
            out[f"od4_{k}"] = v
        return out

    # --- LAN inputs ---------------------------------------------------------------------------------
    def _bad_input(self, what: str, exc: Exception) -> None:
        self.counters_["dropped_bad_input"] += 1
        self._log_once(f"input:{what}", logging.WARNING, "dropped a bad %s input: %s (logged once)", what, exc)

    def _on_position(self, msg: Any, env: Envelope) -> None:
        want = self.config.gnss_id
        if want is not None and env.sender_stamp != want:
            return
        sample = env.sample if not env.sample.is_zero() else env.received
        try:
            self.builder.on_position(msg.latitude, msg.longitude, sample.to_micros(), time.monotonic())
        except ValueError as exc:
            self._bad_input("position", exc)

    def _on_heading(self, msg: Any, env: Envelope) -> None:
        want = self.config.gnss_id
        if want is not None and env.sender_stamp != want:
            return
        try:
            self.builder.on_heading(msg.northHeading, time.monotonic())
        except ValueError as exc:
            self._bad_input("heading", exc)

    def _on_speed(self, msg: Any, env: Envelope) -> None:
        want = self.config.speed_id
        if want is not None and env.sender_stamp != want:
            return
        try:
            self.builder.on_speed(msg.groundSpeed, time.monotonic())
        except ValueError as exc:
            self._bad_input("speed", exc)

    def _on_acceleration(self, msg: Any, env: Envelope) -> None:
        want = self.config.accel_id
        if want is not None and env.sender_stamp != want:
            return
        try:
            self.builder.on_acceleration(msg.accelerationX, time.monotonic())
        except ValueError as exc:
            self._bad_input("acceleration", exc)

    def _on_controller(self, msg: Any, env: Envelope) -> None:
        want = self.config.controller_id
        if want is not None and env.sender_stamp != want:
            return
        try:
            self.builder.on_controller(msg.pathPosition, msg.mode, time.monotonic())
        except ValueError as exc:
            self._bad_input("controller", exc)

    # --- remote sender (time-triggered) -----------------------------------------------------------
    def _tick(self) -> None:
        now = time.monotonic()
        links = [link for link in self._links if link.info.state == "subscribed"]
        if not links:
            return
        now_us = time.time_ns() // 1000
        ts = self._last_ts = max(now_us, self._last_ts + 1)  # unique and increasing per built status
        status = self.builder.build(now, ts, latency_ms=self.rtt.latest_ms, connection_status=1)
        if status is None:
            self.counters_["statuses_without_position"] += 1
            return
        if status.inputsStale:
            self.counters_["statuses_inputs_stale"] += 1
        sample = TimeStamp.from_micros(status.sampleTimestamp) if status.sampleTimestamp > 0 else None
        # one status, the same bytes on every link: one localSequence for the vehicle (0 again only when it
        # subscribes with no other link up), and connectionStatus 1 while any link brings updates
        status.localSequence = self.next_sequence
        status.connectionStatus = max(link.info.connection_status(now, self.connection_timeout) for link in links)
        try:
            frame = self.ms.frame(status, sender_stamp=self.config.sender_stamp, sample=sample)
        except EncodeError as exc:
            self.counters_["dropped_unencodable_status"] += 1
            self._log_once("encode", logging.WARNING, "cannot encode the status: %s (logged once)", exc)
            return
        self.next_sequence += 1
        for link in links:
            link.enqueue(frame)
        self.rtt.sent(ts, now, now_us)
        self.counters_["statuses_built"] += 1

    # --- remote receiver (event-triggered) --------------------------------------------------------
    def _malformed(self, link: _Link, why: str, n: int = 1) -> None:
        self.counters_["dropped_malformed"] += n
        self._log_once(f"malformed:{link.info.index}", logging.WARNING,
                       "link %s: dropped a malformed message from Hermes: %s (logged once; see counters)",
                       link.info.url, why)  # fmt: skip
        log.debug("link %s: malformed: %s", link.info.url, why)

    def _count_parse(self, link: _Link, parsed: ParsedMessage) -> None:
        if parsed.malformed:
            self._malformed(link, parsed.error or "malformed frame", parsed.malformed)
        if parsed.unknown:
            self.counters_["dropped_unexpected"] += parsed.unknown
        if parsed.acks:
            self.counters_["dropped_unexpected"] += len(parsed.acks)

    def _on_message(self, link: _Link, message: bytes | str) -> None:
        now = time.monotonic()
        info = link.info
        info.last_rx = now
        info.counters["messages"] += 1
        if isinstance(message, str):
            self._malformed(link, "text message from Hermes")
            return
        try:
            parsed = parse_server_message(message, self.ms)
        except Exception as exc:  # a bug, not the peer: count it and keep the link
            self.counters_["handler_errors"] += 1
            self._log_once("parse-bug", logging.ERROR, "error parsing a message from Hermes: %r", exc)
            return
        self._count_parse(link, parsed)
        if not (parsed.updates or parsed.relays):
            return
        send = self.od4.send_envelope
        now_ts = TimeStamp.now()
        own = self.config.whoami
        for su in parsed.updates:
            info.counters["updates"] += 1
            info.last_update = now
            tu = su.update
            for rs in su.statuses:
                if rs.status.whoami == own:
                    self.rtt.received(rs.status.localTimestamp, now, tick_us=tu.globalTimestamp)
            verdict = self.filter.check(tu.serverEpoch, tu.globalSequence, tu.globalTimestamp, now)
            if not verdict.accepted:
                if verdict is Verdict.DUPLICATE:
                    info.counters["duplicates"] += 1
                log.debug("link %s: %s update (%d, %d)", info.url, verdict.value, tu.serverEpoch, tu.globalSequence)
                continue
            if verdict in (Verdict.NEW_EPOCH, Verdict.FAILOVER):
                log.info("following serverEpoch %d (%s, via %s)", tu.serverEpoch, verdict.value, info.url)
            elif verdict is Verdict.RESYNC:
                log.warning("serverEpoch %d: globalSequence went back to %d and stayed there; following it again",
                            tu.serverEpoch, tu.globalSequence)  # fmt: skip
            if not su.complete:
                self.counters_["incomplete_updates"] += 1
            try:
                for env in self.replayer.update(su, now_ts):
                    send(env)
            except EncodeError as exc:
                self.counters_["dropped_unencodable_replay"] += 1
                self._log_once("replay-encode", logging.WARNING, "cannot replay an update: %s (logged once)", exc)
            self.counters_["updates_replayed"] += 1
            self._publish_link_status(now)
        for rs in parsed.relays:
            info.counters["relays"] += 1
            if rs.status.whoami == own:
                self.rtt.received(rs.status.localTimestamp, now)
                continue
            if self.filter.epoch is not None and info.server_epoch != self.filter.epoch:
                self.counters_["dropped_relay_other_epoch"] += 1
                continue
            try:
                relayed = self.replayer.relay(rs, now_ts)
            except EncodeError as exc:
                self.counters_["dropped_unencodable_replay"] += 1
                self._log_once("relay-encode", logging.WARNING, "cannot replay a relay: %s (logged once)", exc)
                continue
            if relayed is not None:
                send(relayed)
                self.counters_["relays_replayed"] += 1

    # --- link status ------------------------------------------------------------------------------
    def _link_changed(self) -> None:
        """A link subscribed or went down: with no active link left, tell the LAN at once."""
        if not self._started:
            return
        now = time.monotonic()
        if self.active_links(now) == 0:
            self._any_active = False
            self._publish_link_status(now)

    def _publish_link_status(self, now: float, *, force_inactive: bool = False) -> None:
        active = 0 if force_inactive else self.active_links(now)
        n, p50, p99 = self.rtt.stats(now)
        ctx = self.replayer.context
        msg = self._ls_cls(
            status=1 if active else 0,
            stateRtt=self.rtt.latest_ms,
            stateRttP50=p50 if n else 0.0,
            stateRttP99=p99 if n else 0.0,
            connectedNodes=ctx.connected_nodes,
            serverEpoch=ctx.server_epoch,
            globalSequence=ctx.global_sequence,
            activeLinks=active,
            droppedOutOfSequence=self.filter.dropped_out_of_sequence,
        )
        self.od4.send(msg)
        self.counters_["link_status_sent"] += 1
        if not active:
            self._last_inactive = now
            self.counters_["link_status_inactive_sent"] += 1

    async def _monitor(self) -> None:
        cfg = self.config
        while True:
            now = time.monotonic()
            active = self.active_links(now)
            if active == 0:
                if self._any_active or now - self._last_inactive >= cfg.inactive_period_s:
                    if self._any_active:
                        log.info("no active Hermes link: LinkStatus inactive")
                    self._publish_link_status(now)
            elif not self._any_active:
                log.info("Hermes link active (%d of %d)", active, len(self._links))
            self._any_active = active > 0
            for link in self._links:
                info = link.info
                if info.state == "subscribed" and now - info.last_rx > cfg.silence_timeout_s:
                    info.counters["silence_aborts"] += 1
                    log.info("link %s silent for %.1f s: reconnecting", info.url, now - info.last_rx)
                    info.last_rx = now  # once per silence
                    link.abort()
            if now - self._last_snapshot >= 0.5:
                self._last_snapshot = now
                self.metrics_snapshot = (self.counters(), self.state_rtt())
            if now - self._last_rtt_log >= cfg.rtt_log_period_s:
                self._last_rtt_log = now
                self._log_rtt(now)
            await asyncio.sleep(MONITOR_PERIOD)

    def _log_rtt(self, now: float) -> None:
        n, p50, p99 = self.rtt.stats(now)
        if n:
            _, s50, s99 = self.rtt.software_stats(now)
            log.info("state RTT over %.0f s: p50 %.1f ms, p99 %.1f ms (%d samples; software share p50 %.1f, "
                     "p99 %.1f ms)", self.config.rtt_log_period_s, p50, p99, n, s50, s99)  # fmt: skip
        else:
            log.info("state RTT: no samples in the last %.0f s", self.config.rtt_log_period_s)

    def _log_once(self, key: str, level: int, msg: str, *args: object) -> None:
        if key not in self._logged:
            self._logged.add(key)
            log.log(level, msg, *args)


COUNTERS = (
    "statuses_built",
    "statuses_without_position",
    "statuses_inputs_stale",
    "dropped_unencodable_status",
    "dropped_bad_input",
    "dropped_malformed",
    "dropped_unexpected",
    "dropped_relay_other_epoch",
    "dropped_unencodable_replay",
    "incomplete_updates",
    "updates_replayed",
    "relays_replayed",
    "link_status_sent",
    "link_status_inactive_sent",
    "rejected_protocol",
    "rejected_auth",
    "rejected_duplicate",
    "rejected_rate",
    "rejected_oversize",
    "rejected_budget",
    "rejected_other",
    "handler_errors",
)

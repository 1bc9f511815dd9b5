"""Hermes' core: subscriptions, sequence checks, staleness, intersection groups and the bytes of every update.

I/O-free: the transport adapter (``services.hermes.server``) feeds it whole WebSocket messages and calls
:meth:`Hub.tick` every 1/rate s; the hub answers through a :class:`Transport` it was given (fan a message
out to some clients, close a client).  Time comes from injectable clocks, so every rule here can be tested
without sockets.

Protocol (see the ``cic hermes`` issue; close codes below):

* a vehicle's first frame is ``cic.Subscribe``; Hermes answers ``cic.SubscribeAck``;
* then ``cic.VehicleStatus`` frames: dropped and counted if their whoami is not the subscribed one
  (``spoofed``), a field is outside its declared range (``out_of_range``, see
  :data:`services.common.hermes_protocol.STATUS_RANGES`; logged once per vehicle), or their localSequence
  is not above the last accepted one (``out_of_sequence``, or ``redundant_copy`` when it is the copy of an
  accepted status that came on the vehicle's other link);
* a second link of a connected whoami with the same non-zero linkSession joins its subscription
  (at most :data:`MAX_LINKS` links); each link gets every update;
* every tick each group's vehicles get one message: a ``cic.TrafficUpdate`` frame and the latest
  ``cic.VehicleStatus`` of every vehicle in the group (senderStamp = its nodeId, the status as Hermes
  decoded and re-encoded it: unknown fields gone, whoami in its normalised form; a stale one with
  connectionStatus = 0); monitors get the same as one JSON object.

A vehicle's nodeId is kept while it is connected and, after it leaves, in a map of the last
:attr:`HubLimits.node_id_memory` vehicles (least recently left forgotten first), so a vehicle that
reconnects gets its nodeId back and the memory of vehicles that left stays bounded.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from odvd import Envelope, FrameError, MessageSet, PayloadError, TimeStamp, default_message_set
from odvd.codec import HEADER_SIZE, frame_payload, is_frame, split_frames
from odvd.errors import EncodeError
from odvd.relay import FrameRelay
from odvd.types.cic import Subscribe, TrafficUpdate, VehicleStatus
from services.common.counters import counter_dict
from services.common.hermes_protocol import (
    CLOSE_AUTH,
    CLOSE_BUDGET,
    CLOSE_DUPLICATE,
    CLOSE_PROTOCOL,
    CLOSE_RATE,
    CLOSE_TOO_BIG,
    ENVELOPE_TIME_RANGES,
    MAX_LINKS,
    STATUS_RANGES,
    ack_frame,
    envelope_time_error,
    envelope_times_valid,
    message_ids,
    normalise_name,
    status_in_range,
    status_range_error,
    subscribe_range_error,
)
from services.common.logs import LogOnce

__all__ = [
    "Client",
    "Control",
    "ControlError",
    "Hub",
    "HubLimits",
    "Transport",
    "Vehicle",
    "vehicle_json",
]

log = logging.getLogger(__name__)

_RECENT = 16  # accepted localSequences remembered per vehicle, to tell a redundant copy from a late status

DEFAULT_GROUP = "default"


class ControlError(ValueError):
    """An operator's control-side request is invalid."""


class Transport(Protocol):
    """What the hub needs from the transport adapter."""

    def fanout(self, clients: Sequence[Client], message: bytes | str) -> None:
        """Send ``message`` (binary if bytes, text if str) to every client, never blocking."""

    def close(self, client: Client, code: int, reason: str) -> None:
        """Close the client's connection with a WebSocket close code."""


@dataclass(frozen=True, slots=True)
class HubLimits:
    """Per-connection abuse limits.  Rates are in OD4 frames (or text messages) per second."""

    rate_limit: float = 200.0  # sustained frames/s a client may send (a vehicle sends 20)
    rate_burst: float = 100.0  # frames above the sustained rate it may send at once
    abuse_seconds: float = 3.0  # rate-limited for this long without a quiet second: close 4429
    malformed_limit: float = 10.0  # malformed messages above the leak rate before close 4400
    malformed_leak: float = 1.0  # malformed messages/s that are forgiven
    node_id_memory: int = 10000  # vehicles that left whose nodeId is kept for their return (LRU)


@dataclass(slots=True)
class Control:
    """Control-side info of one intersection, set by an operator through POST /v1/control."""

    priority_vehicle: str = ""
    forced_order: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"priorityVehicle": self.priority_vehicle, "forcedOrder": list(self.forced_order)}


# Client states
AWAIT_SUBSCRIBE, ACTIVE, CLOSING = 0, 1, 2


class Client:
    """One WebSocket connection: a vehicle link (``kind='vehicle'``) or a monitor (``kind='monitor'``)."""

    __slots__ = (
        "kind",
        "peer",
        "link",
        "state",
        "vehicle",
        "intersection",
        "tokens",
        "t_tokens",
        "abuse_since",
        "last_limited",
        "malformed_level",
        "t_malformed",
        "name",
    )

    def __init__(self, kind: str, link: Any = None, *, peer: str = "", intersection: str | None = None) -> None:
        self.kind = kind
        self.peer = peer
        self.link = link  # the transport adapter's connection object
        self.state = AWAIT_SUBSCRIBE if kind == "vehicle" else ACTIVE
        self.vehicle: Vehicle | None = None
        self.intersection = intersection  # monitors: one group, or None for all
        self.tokens = -1.0  # rate-limit bucket, filled on first use
        self.t_tokens = 0.0
        self.abuse_since = -1.0
        self.last_limited = -math.inf
        self.malformed_level = 0.0
        self.t_malformed = 0.0
        self.name = peer

    def __repr__(self) -> str:
        return f"Client({self.kind}, {self.name!r})"


class Vehicle:
    """A subscribed vehicle and its latest accepted status."""

    __slots__ = (
        "whoami",
        "node_id",
        "group",
        "links",
        "link_session",
        "links_joined",
        "recent",
        "vehicle_type",
        "automation",
        "length",
        "last_seq",
        "msg",
        "frame",
        "times",
        "stale_frame",
        "rx",
        "json_base",
        "subscribed_at",
        "range_logged",
    )

    def __init__(self, whoami: str, node_id: int, group: Group, client: Client, sub: Subscribe, now: float) -> None:
        self.whoami = whoami
        self.node_id = node_id
        self.group = group
        self.links: list[Client] = [client]  # its open links, the first subscriber first
        self.link_session = int(sub.linkSession)  # 0: no redundant link may join
        self.links_joined = 1
        self.recent: list[tuple[int, Client]] = []  # (localSequence, link) of the last accepted statuses
        self.vehicle_type = int(sub.vehicleType)
        self.automation = int(sub.automation)
        self.length = float(sub.length)
        self.last_seq = -1  # the first status of a subscription is accepted whatever its localSequence
        self.msg: VehicleStatus | None = None  # latest accepted status (decoded as libcluon decodes it)
        self.frame: bytes | None = None  # its OD4 frame as Hermes forwards it (re-encoded, senderStamp = nodeId)
        self.times: Any = (0, 0, 0, 0)  # sent and sample times of its Envelope (s, µs, s, µs), or a FrameRelay handle
        self.stale_frame: bytes | None = None  # the same with connectionStatus = 0, built when first needed
        self.rx = -math.inf  # monotonic time it was accepted
        self.json_base: dict[str, Any] | None = None
        self.subscribed_at = now
        self.range_logged = False  # an out-of-range status of this subscription was logged

    @property
    def client(self) -> Client:
        """Its first open link."""
        return self.links[0]


class Group:
    """An intersection group: the vehicles that subscribed with the same intersection name."""

    __slots__ = ("name", "members", "clients", "monitors", "tu", "configured")

    def __init__(self, name: str, tu: TrafficUpdate, configured: bool = False) -> None:
        self.name = name
        self.members: list[Vehicle] = []
        self.clients: list[Client] = []  # members' links, in the members' order
        self.monitors: list[Client] = []  # monitors of just this group
        self.tu = tu  # this group's reusable cic.TrafficUpdate message
        self.configured = configured  # an intersection file names it: kept even when empty


COUNTER_NAMES = (
    "connections_vehicle",
    "connections_monitor",
    "subscriptions",
    "statuses_accepted",
    "dropped_spoofed",
    "dropped_out_of_sequence",
    "dropped_redundant_copy",
    "dropped_malformed",
    "dropped_out_of_range",
    "dropped_rate_limited",
    "dropped_unexpected",
    "dropped_monitor_input",
    "dropped_queue_overflow",
    "rejected_protocol",
    "rejected_bad_token",
    "rejected_duplicate_whoami",
    "rejected_too_many_links",
    "links_joined",
    "closed_malformed",
    "closed_rate_limit",
    "closed_oversize",
    "closed_subscribe_timeout",
    "closed_budget",
    "ticks",
    "ticks_skipped",
    "updates_sent",
    "monitor_updates_sent",
    "relays_sent",
    "controls_set",
    "handler_errors",
)

#: counters that are drops, by reason (the metrics' ``hermes_dropped_total{reason=...}``)
DROP_REASONS = {
    "dropped_spoofed": "spoofed",
    "dropped_out_of_sequence": "out_of_sequence",
    "dropped_redundant_copy": "redundant_copy",
    "dropped_malformed": "malformed",
    "dropped_out_of_range": "out_of_range",
    "dropped_rate_limited": "rate_limited",
    "dropped_unexpected": "unexpected_type",
    "dropped_monitor_input": "monitor_input",
    "dropped_queue_overflow": "queue_overflow",
}


def _f32(x: float) -> float:
    """A float32 field as a short JSON number."""
    return round(float(x), 4) if math.isfinite(x) else 0.0


class Hub:
    """Hermes' state and rules.  Not thread-safe: one event loop drives it."""

    def __init__(
        self,
        transport: Transport,
        *,
        rate: float = 20.0,
        stale_ms: float = 500.0,
        relay: str = "periodic",
        server_epoch: int | None = None,
        tokens: Any = None,
        limits: HubLimits | None = None,
        groups: Iterable[str] = (),
        message_set: MessageSet | None = None,
        on_event: Callable[[dict[str, Any]], None] | None = None,
        mono: Callable[[], float] = time.monotonic,
        wall_us: Callable[[], int] = lambda: time.time_ns() // 1000,
    ) -> None:
        if relay not in ("periodic", "immediate"):
            raise ValueError(f"relay must be 'periodic' or 'immediate', got {relay!r}")
        if not rate > 0 or not math.isfinite(rate):
            raise ValueError(f"rate must be a positive number, got {rate}")
        if not stale_ms > 0:
            raise ValueError(f"stale_ms must be positive, got {stale_ms}")
        from services.hermes.auth import TokenTable

        self.transport = transport
        self.rate = float(rate)
        self.stale_s = float(stale_ms) / 1000.0
        self.relay_immediate = relay == "immediate"
        self.mono = mono
        self.wall_us = wall_us
        self.server_epoch = int(server_epoch if server_epoch is not None else wall_us())
        self.tokens: TokenTable = tokens if tokens is not None else TokenTable.open()
        self.limits = limits or HubLimits()
        self.on_event = on_event
        self.ms = message_set or default_message_set()
        ms = self.ms
        ids = message_ids(ms)
        self.id_subscribe = ids.subscribe
        self.id_status = ids.vehicle_status
        self.id_tu = ids.traffic_update
        self._cls_status = ms.cls("cic.VehicleStatus")
        self._cls_tu = ms.cls("cic.TrafficUpdate")
        # statuses as vehicles send them are read and checked in one pass (odvd.relay); the rest by _on_frame
        self._relay = FrameRelay(
            ms,
            "cic.VehicleStatus",
            ranges=STATUS_RANGES,
            strings=("whoami",),
            envelope_ranges=ENVELOPE_TIME_RANGES,
        )
        self._rate_limit = self.limits.rate_limit
        self._rate_burst = self.limits.rate_burst
        self.global_sequence = 0
        self.counters: dict[str, int] = counter_dict(COUNTER_NAMES)
        self.groups: dict[str, Group] = {}
        self.vehicles: dict[str, Vehicle] = {}  # by whoami
        # whoami -> nodeId of vehicles that left, least recently left first (at most limits.node_id_memory)
        self.node_ids: dict[str, int] = {}
        self._next_node_id = 1
        self._wrapped = False  # the nodeId counter went past 2^32 - 1 once: from then on, skip the ones in use
        self._log_once = LogOnce(log)
        self.controls: dict[str, Control] = {}
        self.all_monitors: list[Client] = []
        self.clients: set[Client] = set()
        self.last_tick_wall_us = 0
        # "default" always exists, so a monitor of every group sees the ticks even before any vehicle is there
        for name in (DEFAULT_GROUP, *groups):
            self._group(name).configured = True

    # -- connections --------------------------------------------------------------------------------
    def connect(self, client: Client) -> None:
        """A connection was opened (after the WebSocket handshake and, for monitors, the token check)."""
        self.clients.add(client)
        if client.kind == "monitor":
            self.counters["connections_monitor"] += 1
            if client.intersection is None:
                self.all_monitors.append(client)
            else:
                self._group(client.intersection).monitors.append(client)
            self._event("monitor_connect", peer=client.peer, intersection=client.intersection or "*")
        else:
            self.counters["connections_vehicle"] += 1

    def disconnect(self, client: Client, code: int | None = None, reason: str = "") -> None:
        """The connection is gone: a vehicle leaves its group at once (if it has not when it was closed)."""
        if client not in self.clients:
            return
        self.clients.discard(client)
        if code == CLOSE_TOO_BIG:
            self.counters["closed_oversize"] += 1
        if client.state != CLOSING:
            client.state = CLOSING
            self._leave(client, code, reason)

    def _leave(self, client: Client, code: int | None, reason: str) -> None:
        """The client leaves its group, and a vehicle whose last link it was its whoami: when it is closed,
        not when its TCP connection ends (the closing handshake may take the close timeout), so that a
        closed vehicle is in no one's update and may subscribe again at once."""
        if client.kind == "monitor":
            if client.intersection is None:
                _remove(self.all_monitors, client)
            else:
                g = self.groups.get(client.intersection)
                if g is not None:
                    _remove(g.monitors, client)
                    self._maybe_drop_group(g)
            self._event("monitor_disconnect", peer=client.peer, code=code, reason=reason)
            return
        v = client.vehicle
        if v is None:
            return
        client.vehicle = None
        g = v.group
        _remove(g.clients, client)
        if client in v.links:
            v.links.remove(client)
        if v.links:  # a redundant link is left: the subscription goes on
            self._event(
                "link_disconnect",
                whoami=v.whoami,
                nodeId=v.node_id,
                intersection=g.name,
                peer=client.peer,
                code=code,
                reason=reason,
                links=len(v.links),
            )
            return
        if self.vehicles.get(v.whoami) is v:
            del self.vehicles[v.whoami]
            self._remember_node_id(v.whoami, v.node_id)
        if v in g.members:
            g.members.remove(v)
        self._maybe_drop_group(g)
        self._event(
            "disconnect",
            whoami=v.whoami,
            nodeId=v.node_id,
            intersection=g.name,
            peer=client.peer,
            code=code,
            reason=reason,
        )

    def budget_exceeded(self, client: Client, kind: str) -> None:
        """The transport failed the client's connection (4430): it sent more ``kind`` frames than its budget."""
        if client.state == CLOSING:
            return
        client.state = CLOSING
        self.counters["closed_budget"] += 1
        self._event("budget_exceeded", peer=client.peer, whoami=client.name, kind=kind)
        self._leave(client, CLOSE_BUDGET, f"{kind} frame budget exceeded")

    def close(self, client: Client, code: int, reason: str, counter: str | None = None) -> None:
        if client.state == CLOSING:
            return
        client.state = CLOSING
        if counter:
            self.counters[counter] += 1
        log.debug("closing %r: %d %s", client, code, reason)
        self._leave(client, code, reason)
        self.transport.close(client, code, reason)

    # -- incoming -----------------------------------------------------------------------------------
    def on_message(self, client: Client, data: bytes | bytearray | memoryview | str) -> None:
        """One whole WebSocket message from a client.  Never raises for anything the peer sends."""
        if (
            client.state == ACTIVE and client.vehicle is not None and data.__class__ is bytes and is_frame(data)
        ):  # one whole OD4 frame from a subscribed vehicle: what every vehicle sends at 20 Hz
            if self._charge_one(client):
                try:
                    parsed = self._relay.parse(data)  # a status, read and checked in one pass: odvd.relay
                except Exception as exc:  # it should return None for anything it does not take
                    self._decoder_fault(client, exc)
                    return
                if parsed is None or not self._on_parsed_status(client, parsed):
                    self._on_frame(client, data)  # anything unusual: the general path decides
            return
        if client.state == CLOSING:
            return
        if client.kind == "monitor":
            if self._allow(client, 1):
                self.counters["dropped_monitor_input"] += 1
            return
        if isinstance(data, str):
            self._malformed(client, "text message on /v1/vehicles")
            return
        if isinstance(data, bytearray | memoryview):
            data = bytes(data)
        if is_frame(data):  # a message holding exactly one frame
            if self._charge_one(client):
                self._on_frame(client, data)
            return
        try:
            spans = list(split_frames(data))
        except FrameError as exc:
            # Frames before the bad one are still good: handle them, then count the message malformed.
            spans = []
            pos = 0
            while True:
                try:
                    span = next(split_frames(memoryview(data)[pos:]))
                except (FrameError, StopIteration):
                    break
                spans.append((span[0] + pos, span[1] + pos))
                pos += span[1]
            self._handle_spans(client, data, spans)
            self._malformed(client, str(exc))
            return
        if not spans:
            self._malformed(client, "empty message")
            return
        self._handle_spans(client, data, spans)

    def _charge_one(self, client: Client) -> bool:
        """:meth:`_allow` for one frame, its common case inlined: this runs for every status of every vehicle."""
        now = self.mono()
        tokens = client.tokens + (now - client.t_tokens) * self._rate_limit
        if tokens > self._rate_burst:
            tokens = self._rate_burst
        client.t_tokens = now
        if tokens < 1.0 or client.tokens < 0:
            client.tokens = tokens if client.tokens >= 0 else -1.0
            return self._allow(client, 1)
        client.tokens = tokens - 1.0
        return True

    def _handle_spans(self, client: Client, data: bytes, spans: list[tuple[int, int]]) -> None:
        for start, end in spans:
            if client.state == CLOSING or not self._allow(client, 1):
                return
            self._on_frame(client, data[start - HEADER_SIZE : end])

    def _on_frame(self, client: Client, frame: bytes) -> None:
        """One OD4 frame from a vehicle link: its Envelope and payload decoded together, as libcluon does."""
        try:
            env, msg = self.ms.decode_frame(frame)
        except PayloadError as exc:  # a good Envelope whose payload is not what its dataType says
            env, msg = exc.envelope, None
            if client.state == AWAIT_SUBSCRIBE or env.data_type == self.id_status:
                self._malformed(client, str(exc))
                return
        except FrameError as exc:
            self._malformed(client, str(exc))
            return
        except Exception as exc:  # the decoder should raise only FrameError
            self._decoder_fault(client, exc)
            return
        if client.state == ACTIVE:
            v = client.vehicle
            assert v is not None
            if env.data_type == self.id_status and msg is not None:
                self._on_status(client, v, env, msg)
            else:
                self.counters["dropped_unexpected"] += 1
        elif client.state == AWAIT_SUBSCRIBE:
            self._on_subscribe(client, env, msg)

    def _decoder_fault(self, client: Client, exc: Exception) -> None:
        """A decoder raised what it should not: a bug, but still the peer's bytes, so counted malformed."""
        self._log_once(
            "decoder-bug",
            logging.WARNING,
            "the frame decoder raised %s (counted as malformed): %s",
            type(exc).__name__,
            exc,
        )
        self._malformed(client, f"{type(exc).__name__}: {exc}")

    def _allow(self, client: Client, cost: float) -> bool:
        """Token bucket per connection; sustained excess closes it with 4429."""
        now = self.mono()
        lim = self.limits
        if client.tokens < 0:
            client.tokens = lim.rate_burst
            client.t_tokens = now
        tokens = client.tokens + (now - client.t_tokens) * lim.rate_limit
        if tokens > lim.rate_burst:
            tokens = lim.rate_burst
        client.t_tokens = now
        if tokens >= cost:
            client.tokens = tokens - cost
            return True
        client.tokens = tokens
        self.counters["dropped_rate_limited"] += 1
        if now - client.last_limited > 1.0:
            client.abuse_since = now  # a quiet second ends an episode of abuse
        client.last_limited = now
        if now - client.abuse_since >= lim.abuse_seconds:
            self.close(client, CLOSE_RATE, "sustained rate-limit abuse", "closed_rate_limit")
        return False

    def _malformed(self, client: Client, why: str) -> None:
        if client.state == AWAIT_SUBSCRIBE:
            self._reject(client, CLOSE_PROTOCOL, f"first frame must be cic.Subscribe ({why})", "rejected_protocol")
            return
        self.counters["dropped_malformed"] += 1
        now = self.mono()
        lim = self.limits
        level = client.malformed_level - (now - client.t_malformed) * lim.malformed_leak
        client.malformed_level = (level if level > 0 else 0.0) + 1.0
        client.t_malformed = now
        log.debug("malformed message from %r: %s", client, why)
        if client.malformed_level > lim.malformed_limit:
            self.close(client, CLOSE_PROTOCOL, "persistent malformed frames", "closed_malformed")

    # -- subscription -------------------------------------------------------------------------------
    def _ack(self, client: Client, accepted: bool, node_id: int = 0, reason: str = "") -> None:
        frame = ack_frame(self.ms, accepted=accepted, node_id=node_id, server_epoch=self.server_epoch, reason=reason)
        self.transport.fanout((client,), frame)

    def _reject(self, client: Client, code: int, reason: str, counter: str) -> None:
        reason = reason[:200]
        self._ack(client, False, 0, reason)
        self._event("reject", peer=client.peer, code=code, reason=reason)
        self.close(client, code, reason, counter)

    def _on_subscribe(self, client: Client, env: Envelope, sub: Subscribe | None) -> None:
        dt = env.data_type
        if dt != self.id_subscribe or sub is None:
            name = self.ms.name_of(dt) if dt in self.ms else f"id {dt}"
            self._reject(client, CLOSE_PROTOCOL, f"first frame must be cic.Subscribe, got {name}", "rejected_protocol")
            return
        bad = subscribe_range_error(sub)
        if bad is not None:
            self._reject(client, CLOSE_PROTOCOL, f"bad cic.Subscribe: {bad}", "rejected_protocol")
            return
        whoami = normalise_name(sub.whoami)
        if whoami is None:
            self._reject(
                client,
                CLOSE_PROTOCOL,
                "whoami must be 1..64 printable characters (NFC) without spaces, invisible characters or commas",
                "rejected_protocol",
            )
            return
        intersection = normalise_name(sub.intersection or DEFAULT_GROUP)
        if intersection is None:
            self._reject(
                client,
                CLOSE_PROTOCOL,
                "intersection must be 1..64 printable characters (NFC) without spaces, invisible characters or commas",
                "rejected_protocol",
            )
            return
        if not self.tokens.allows_vehicle(sub.token, whoami):
            self._reject(client, CLOSE_AUTH, "bad or missing token", "rejected_bad_token")
            return
        self._admit(client, whoami, intersection, sub)

    def _admit(self, client: Client, whoami: str, intersection: str, sub: Subscribe) -> None:
        """A valid Subscribe whose token allows its whoami: a redundant link of a connected vehicle, a
        duplicate, or a new subscription (a hook: a Hermes of several sites checks its other sites first)."""
        old = self.vehicles.get(whoami)
        if old is not None:
            session = int(sub.linkSession)
            if session == 0 or session != old.link_session:
                self._reject(
                    client, CLOSE_DUPLICATE, f"whoami {whoami} is already connected", "rejected_duplicate_whoami"
                )
            elif len(old.links) >= MAX_LINKS:
                self._reject(client, CLOSE_DUPLICATE, "too many links", "rejected_too_many_links")
            else:
                self._join(client, old)
            return
        node_id = self.node_ids.pop(whoami, None)
        if node_id is None:
            node_id = self._new_node_id()
        self._subscribe_new(client, whoami, intersection, sub, node_id)

    def _subscribe_new(self, client: Client, whoami: str, intersection: str, sub: Subscribe, node_id: int) -> None:
        """A new subscription of a whoami that is not connected, with its nodeId."""
        g = self._group(intersection)
        v = Vehicle(whoami, node_id, g, client, sub, self.mono())
        self.vehicles[whoami] = v
        g.members.append(v)
        g.clients.append(client)
        client.vehicle = v
        client.state = ACTIVE
        client.name = whoami
        self.counters["subscriptions"] += 1
        self._ack(client, True, node_id)
        self._event(
            "subscribe",
            whoami=whoami,
            nodeId=node_id,
            intersection=intersection,
            peer=client.peer,
            vehicleType=v.vehicle_type,
            automation=v.automation,
        )

    def _join(self, client: Client, v: Vehicle) -> None:
        """A redundant link joins the vehicle's subscription: same nodeId, same group, same sequence."""
        g = v.group
        # the group's clients stay in member order: the new link goes right after the vehicle's others
        i = max(g.clients.index(c) for c in v.links) + 1
        g.clients.insert(i, client)
        v.links.append(client)
        v.links_joined += 1
        client.vehicle = v
        client.state = ACTIVE
        client.name = f"{v.whoami}#{v.links_joined}"  # per-link metrics need a label of their own
        self.counters["links_joined"] += 1
        self._ack(client, True, v.node_id)
        self._event(
            "link_join", whoami=v.whoami, nodeId=v.node_id, intersection=g.name, peer=client.peer, links=len(v.links)
        )

    # -- status -------------------------------------------------------------------------------------
    def _on_parsed_status(self, client: Client, parsed: Any) -> bool:
        """A status that :class:`odvd.relay.FrameRelay` read, every field in range: accepted or dropped exactly
        as :meth:`_on_status` would.  False hands the frame to the general path: a whoami that is not the
        subscribed one as it stands, a value that cannot be forwarded (what that path counts and logs)."""
        v = client.vehicle
        assert v is not None
        msg = parsed.serializedData
        if msg.whoami != v.whoami:
            return False
        seq = msg.localSequence
        if seq <= v.last_seq:
            self._not_newer(client, v, seq)
            return True
        try:
            frame = FrameRelay.reframe(parsed, v.node_id, self.wall_us())
        except EncodeError:
            return False
        self._accept(client, v, seq, msg, parsed, frame)
        return True

    def _on_status(self, client: Client, v: Vehicle, env: Envelope, msg: VehicleStatus) -> None:
        whoami = msg.whoami
        if whoami != v.whoami:
            if whoami.__class__ is not str:  # a string field that is not UTF-8
                self._malformed(client, "whoami is not UTF-8 text")
                return
            if normalise_name(whoami) != v.whoami:
                self.counters["dropped_spoofed"] += 1
                return
            msg.whoami = v.whoami  # forwarded in its one form: never longer than a normalised name
        if not (status_in_range(msg) and envelope_times_valid(env)):
            self.counters["dropped_out_of_range"] += 1
            if not v.range_logged:
                v.range_logged = True
                bad = status_range_error(msg) or envelope_time_error(env)
                log.warning("dropping out-of-range statuses from %s (logged once per subscription): %s", v.whoami, bad)
                self._event("out_of_range", whoami=v.whoami, nodeId=v.node_id, reason=bad)
            return
        seq = msg.localSequence
        if seq <= v.last_seq:
            self._not_newer(client, v, seq)
            return
        # Forwarded as Hermes encodes it, not as received: senderStamp = its nodeId, received = now.
        try:
            frame = self.ms.reframe(env, msg, sender_stamp=v.node_id, received=TimeStamp.from_micros(self.wall_us()))
        except EncodeError as exc:
            self._malformed(client, f"status cannot be forwarded: {exc}")
            return
        self._accept(client, v, seq, msg, (*env.sent, *env.sample), frame)

    def _not_newer(self, client: Client, v: Vehicle, seq: int) -> None:
        """A status whose localSequence is not above the last accepted one: a redundant copy, or late."""
        for s, link in v.recent:
            if s == seq and link is not client:  # the other link's copy of an accepted status
                self.counters["dropped_redundant_copy"] += 1
                return
        self.counters["dropped_out_of_sequence"] += 1

    def _accept(self, client: Client, v: Vehicle, seq: int, msg: VehicleStatus, times: Any, frame: bytes) -> None:
        """``times``: the Envelope's (sent s, µs, sample s, µs), or the FrameRelay handle that holds them (read
        only if the vehicle goes silent)."""
        v.last_seq = seq
        recent = v.recent
        recent.append((seq, client))
        if len(recent) > _RECENT:
            del recent[0]
        v.msg = msg
        v.rx = self.mono()
        v.frame = frame
        v.times = times
        v.stale_frame = None
        v.json_base = None
        self.counters["statuses_accepted"] += 1
        if self.relay_immediate:
            clients = v.group.clients
            self.transport.fanout(clients, frame)
            self.counters["relays_sent"] += len(clients)

    def _stale(self, v: Vehicle) -> bytes:
        """The vehicle's last status with connectionStatus = 0 (it went silent), built once per silence."""
        f = v.stale_frame
        if f is None:
            assert v.msg is not None  # a vehicle with a frame has its status
            times = v.times
            sent_s, sent_us, sample_s, sample_us = times if times.__class__ is tuple else FrameRelay.times(times)
            m = self._cls_status()
            m.CopyFrom(v.msg)
            m.connectionStatus = 0
            f = v.stale_frame = frame_payload(
                self.id_status,
                self.ms.encode(m),
                sender_stamp=v.node_id,
                sent=TimeStamp(sent_s, sent_us),
                received=TimeStamp.from_micros(self.wall_us()),
                sample=TimeStamp(sample_s, sample_us),
            )
        return f

    # -- ticks --------------------------------------------------------------------------------------
    def _tick_stamp(self) -> tuple[int, int]:
        """A tick's globalSequence (taken) and wall time (µs, kept as the last tick's)."""
        seq = self.global_sequence
        self.global_sequence = seq + 1
        self.counters["ticks"] += 1
        ts_us = self.last_tick_wall_us = self.wall_us()
        return seq, ts_us

    def tick(self) -> int:
        """Send one traffic update to every group; returns the globalSequence it used."""
        seq, ts_us = self._tick_stamp()
        stale_before = self.mono() - self.stale_s
        tick_ts = TimeStamp.from_micros(ts_us)
        all_monitors = self.all_monitors
        fanout = self.transport.fanout
        sent = 0
        for g in list(self.groups.values()):
            clients = g.clients
            monitors = g.monitors
            if not clients and not monitors and not all_monitors:
                continue
            parts: list[bytes] = [b""]
            active = 0
            flags: list[bool] = []
            for v in g.members:
                if v.frame is None:
                    continue
                if v.rx < stale_before:
                    parts.append(self._stale(v))
                    flags.append(False)
                else:
                    parts.append(v.frame)
                    active += 1
                    flags.append(True)
            control = self.controls.get(g.name)
            tu = g.tu
            tu.connectedNodes = active
            tu.globalSequence = seq
            tu.globalTimestamp = ts_us
            tu.vehicleCount = len(parts) - 1
            if control is not None:
                tu.priorityVehicle = control.priority_vehicle
                tu.forcedOrder = ",".join(control.forced_order)
            else:
                tu.priorityVehicle = ""
                tu.forcedOrder = ""
            parts[0] = frame_payload(self.id_tu, self.ms.encode(tu), sent=tick_ts, received=tick_ts, sample=tick_ts)
            if clients:
                fanout(clients, b"".join(parts))
                sent += len(clients)
            if monitors or all_monitors:
                doc = self._monitor_doc(g, seq, ts_us, active, flags, control)
                text = json.dumps(doc, separators=(",", ":"), allow_nan=False)
                targets = monitors + all_monitors if monitors else all_monitors
                fanout(targets, text)
                self.counters["monitor_updates_sent"] += len(targets)
        self.counters["updates_sent"] += sent
        return seq

    def _monitor_doc(
        self, g: Group, seq: int, ts_us: int, active: int, flags: list[bool], control: Control | None
    ) -> dict[str, Any]:
        vehicles = []
        now = self.mono()
        i = 0
        for v in g.members:
            if v.frame is None:
                continue
            base = v.json_base
            if base is None:
                base = v.json_base = self._vehicle_json(v)
            d = dict(base)
            d["active"] = flags[i]
            d["links"] = len(v.links)
            d["ageMs"] = round((now - v.rx) * 1000.0, 1)
            vehicles.append(d)
            i += 1
        return {
            "connectedNodes": active,
            "globalSequence": seq,
            "globalTimestamp": ts_us,
            "serverEpoch": self.server_epoch,
            "intersection": g.name,
            "rate": self.rate,
            "control": (control or Control()).as_dict(),
            "vehicles": vehicles,
        }

    def _vehicle_json(self, v: Vehicle) -> dict[str, Any]:
        assert v.msg is not None  # only vehicles that sent a status are shown
        return vehicle_json(v.node_id, v.whoami, v.msg)

    # -- control-side info --------------------------------------------------------------------------
    def set_control(self, body: Any) -> dict[str, Any]:
        """Apply an operator's POST /v1/control body; returns the intersection's new control info."""
        if not isinstance(body, dict):
            raise ControlError("body must be a JSON object")
        unknown = set(body) - {"intersection", "priorityVehicle", "forcedOrder"}
        if unknown:
            raise ControlError(f"unknown field {sorted(unknown)[0]!r}")
        name = body.get("intersection", DEFAULT_GROUP)
        if not isinstance(name, str):
            raise ControlError("intersection must be a string")
        name = normalise_name(name or DEFAULT_GROUP)
        if name is None:
            raise ControlError("intersection must be 1..64 printable characters without spaces or commas")
        if name not in self.controls and len(self.controls) >= 1024:
            raise ControlError("too many intersections with control-side info")
        old = self.controls.get(name, Control())
        priority = body.get("priorityVehicle", old.priority_vehicle)
        if priority is None:
            priority = ""
        if not isinstance(priority, str) or (priority and normalise_name(priority) is None):
            raise ControlError("priorityVehicle must be a whoami or empty")
        priority = normalise_name(priority) or ""
        order = body.get("forcedOrder", list(old.forced_order))
        if order is None:
            order = []
        if not isinstance(order, list) or len(order) > 256:
            raise ControlError("forcedOrder must be a list of at most 256 whoamis")
        for w in order:
            if not isinstance(w, str) or normalise_name(w) is None:
                raise ControlError("forcedOrder must hold whoamis (strings without spaces or commas)")
        order = [normalise_name(w) for w in order]
        if len(set(order)) != len(order):
            raise ControlError("forcedOrder names a whoami twice")
        c = Control(priority, tuple(order))
        if c.priority_vehicle or c.forced_order:
            self.controls[name] = c
            self._group(name)
        else:
            self.controls.pop(name, None)
            g = self.groups.get(name)
            if g is not None:
                self._maybe_drop_group(g)
        self.counters["controls_set"] += 1
        self._event("control", intersection=name, **c.as_dict())
        return {"intersection": name, **c.as_dict()}

    def control_of(self, name: str) -> dict[str, Any]:
        return {"intersection": name, **self.controls.get(name, Control()).as_dict()}

    # -- helpers ------------------------------------------------------------------------------------
    def _new_node_id(self) -> int:
        """A nodeId no connected or remembered vehicle has: the next of a counter, wrapping before 2^32.

        Until the counter first wraps (after 4e9 subscriptions) every value it gives is new, so no set of the
        ids in use is kept (it would cost memory per vehicle that ever subscribed); after a wrap, the ids of
        the connected and the remembered vehicles are gathered and skipped."""
        n = self._next_node_id
        if self._wrapped:
            used = {v.node_id for v in self.vehicles.values()}
            used.update(self.node_ids.values())
            while n in used:
                n = n + 1 if n < 0xFFFFFFFF else 1
        if n >= 0xFFFFFFFF:
            self._next_node_id, self._wrapped = 1, True
        else:
            self._next_node_id = n + 1
        return n

    def _remember_node_id(self, whoami: str, node_id: int) -> None:
        """A vehicle left: keep its nodeId for its return, forgetting the least recently left beyond the limit."""
        ids = self.node_ids
        ids.pop(whoami, None)
        ids[whoami] = node_id  # a dict keeps insertion order: the least recently left come first
        while len(ids) > self.limits.node_id_memory:
            del ids[next(iter(ids))]

    def _group(self, name: str) -> Group:
        g = self.groups.get(name)
        if g is None:
            tu = self._cls_tu(
                connectedNodes=0,
                globalSequence=0,
                globalTimestamp=0,
                serverEpoch=self.server_epoch,
                priorityVehicle="",
                forcedOrder="",
                vehicleCount=0,
                intersection=name,
            )
            g = self.groups[name] = Group(name, tu)
        return g

    def _maybe_drop_group(self, g: Group) -> None:
        if not (g.members or g.monitors or g.configured or g.name in self.controls):
            self.groups.pop(g.name, None)

    def _event(self, event: str, **fields: Any) -> None:
        if self.on_event is not None:
            self.on_event({"event": event, **fields})

    def snapshot(self) -> dict[str, Any]:
        """Groups and vehicles, for /healthz and the log."""
        return {
            "groups": {name: [v.whoami for v in g.members] for name, g in self.groups.items()},
            "vehicles": len(self.vehicles),
            "monitors": sum(1 for c in self.clients if c.kind == "monitor"),
        }


def _remove(seq: list[Client], item: Client) -> None:
    try:
        seq.remove(item)
    except ValueError:
        pass


def vehicle_json(node_id: int, whoami: str, m: VehicleStatus) -> dict[str, Any]:
    """A vehicle's status as the monitor JSON shows it."""
    lat, lon = float(m.latitude), float(m.longitude)
    return {
        "nodeId": node_id,
        "whoami": whoami,
        "vehicleType": int(m.vehicleType),
        "automation": int(m.automation),
        "latitude": lat if math.isfinite(lat) else None,
        "longitude": lon if math.isfinite(lon) else None,
        "heading": _f32(m.heading),
        "speed": _f32(m.speedLongitudinal),
        "speedLateral": _f32(m.speedLateral),
        "acceleration": _f32(m.acceleration),
        "proximity": _f32(m.proximity),
        "pathPosition": _f32(m.pathPosition),
        "length": _f32(m.length),
        "connectionStatus": int(m.connectionStatus),
        "latency": _f32(m.latency),
        "localTimestamp": int(m.localTimestamp),
        "localSequence": int(m.localSequence),
        "inputsStale": bool(m.inputsStale),
        "controlMode": int(m.controlMode),
        "sampleTimestamp": int(m.sampleTimestamp),
    }

"""The Hermes protocol, shared by Hermes (``services.hermes``) and the vehicles' comm_5g (``services.comm_5g``).

One WebSocket per vehicle link on :data:`PATH_VEHICLES`, binary messages holding OD4 frames back to back
(the cic extension of the OpenDLV message set, ``odvd/cic.odvd``):

* the vehicle's first frame is ``cic.Subscribe``; Hermes answers ``cic.SubscribeAck``, and after a refusal
  closes the connection with one of the close codes below;
* then the vehicle sends ``cic.VehicleStatus`` frames (20 Hz), one per message;
* Hermes sends, every 1/rate s, one message per vehicle: a ``cic.TrafficUpdate`` frame followed by the
  ``cic.VehicleStatus`` of every vehicle in its intersection group (senderStamp = that vehicle's nodeId);
  in relay mode "immediate" it also forwards each accepted status at once, as a message of one frame.

Names (whoami, intersection) follow :func:`normalise_name`; every field of a status or a Subscribe has a
declared range (:data:`STATUS_RANGES`, :data:`SUBSCRIBE_RANGES`), checked by :func:`status_range_error` and
:func:`subscribe_range_error`.  This module is I/O-free: constants, the name rule, the ranges, the frames a
client sends, and the parser of what a server sends.
"""

from __future__ import annotations

import functools
import unicodedata
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from odvd.codec import Envelope, TimeStamp, iter_frames
from odvd.errors import FrameError
from odvd.messages import MessageSet
from odvd.relay import range_check
from odvd.types.cic import SubscribeAck, TrafficUpdate, VehicleStatus

__all__ = [
    "CLOSE_AUTH",
    "CLOSE_BUDGET",
    "CLOSE_DUPLICATE",
    "CLOSE_NAMES",
    "CLOSE_PROTOCOL",
    "CLOSE_RATE",
    "CLOSE_TOO_BIG",
    "CLOSE_TRY_AGAIN",
    "ENVELOPE_TIME_RANGES",
    "MAX_LINKS",
    "MAX_NAME_LENGTH",
    "MAX_TOKEN_LENGTH",
    "STATUS_RANGES",
    "SUBSCRIBE_RANGES",
    "TIMESTAMP_RANGE_US",
    "PATH_MONITOR",
    "PATH_VEHICLES",
    "MessageIds",
    "ParsedMessage",
    "RemoteStatus",
    "ServerUpdate",
    "ack_frame",
    "message_ids",
    "envelope_time_error",
    "envelope_times_valid",
    "normalise_name",
    "parse_server_message",
    "status_in_range",
    "status_range_error",
    "subscribe_frame",
    "subscribe_range_error",
]

PATH_VEHICLES = "/v1/vehicles"
PATH_MONITOR = "/v1/monitor"

# --- close codes ------------------------------------------------------------------------------------
#: Protocol violation: a first frame that is not cic.Subscribe, a bad Subscribe, persistent malformed frames,
#: no Subscribe in time.
CLOSE_PROTOCOL = 4400
#: Bad or missing token.
CLOSE_AUTH = 4401
#: The whoami is already connected (the paper's rule: one link per vehicle) and this is not a redundant
#: link of it (same non-zero linkSession), or the vehicle already has MAX_LINKS links.
CLOSE_DUPLICATE = 4409
#: Sustained rate-limit abuse of data frames.
CLOSE_RATE = 4429
#: A per-connection budget of WebSocket frames (data, continuation, fragments, ping, pong) was exceeded.
CLOSE_BUDGET = 4430
#: A message over the size limit (RFC 6455's "message too big").
CLOSE_TOO_BIG = 1009
#: A Hermes site of a cluster cannot check the whoami with its other sites now (cut off from NATS): RFC
#: 6455's "try again later" (not in CLOSE_NAMES: a peer counts it as another code).
CLOSE_TRY_AGAIN = 1013
#: close code -> the short name counters and logs use
CLOSE_NAMES = {
    CLOSE_PROTOCOL: "protocol",
    CLOSE_AUTH: "auth",
    CLOSE_DUPLICATE: "duplicate",
    CLOSE_RATE: "rate",
    CLOSE_BUDGET: "budget",
    CLOSE_TOO_BIG: "oversize",
}

# --- limits -----------------------------------------------------------------------------------------
#: Links one vehicle may have at once (two modems to one edge server).
MAX_LINKS = 2
#: Characters of a whoami or an intersection name, after normalisation.
MAX_NAME_LENGTH = 64
#: Largest message a vehicle link sends Hermes (a status is about 120 bytes).
MAX_VEHICLE_MESSAGE = 65536
#: Largest message Hermes sends a vehicle (an update of ~5000 vehicles).
MAX_SERVER_MESSAGE = 1 << 20
#: Characters of a Subscribe's token (Hermes' token file holds none longer).
MAX_TOKEN_LENGTH = 4096

# --- ranges -----------------------------------------------------------------------------------------
# Every field of a cic.VehicleStatus and a cic.Subscribe that Hermes takes, with the values it accepts (both
# ends included; NaN is in no range).  A status outside them is dropped and counted (out_of_range), a
# Subscribe outside them is refused (4400).  They are wide enough for any real vehicle and narrow enough
# that what one vehicle sends cannot overflow a receiver's arithmetic: every timestamp fits a
# cluon.data.TimeStamp (int32 seconds), and a timestamp plus a clock offset still fits an int64.
_TWO_PI = 6.2832  # 2 pi rounded up (a float32 2 pi is 6.2831855): every end here is its own float32 rounding
#: µs since the Unix epoch a timestamp may carry: 0 (unknown) up to the last second a cluon.data.TimeStamp
#: holds (2038-01-19)
TIMESTAMP_RANGE_US = (0, (2**31 - 1) * 1_000_000)
_EARTH_M = 2.1e7  # m, more than any distance along the Earth's surface (half a meridian is 2.0e7)

#: cic.VehicleStatus field -> (lowest, highest) value accepted.  whoami is a string: (shortest, longest) in
#: characters before NFC normalisation; it must also name the subscribed vehicle once normalised.
STATUS_RANGES: Mapping[str, tuple[float, float]] = MappingProxyType(
    {
        "whoami": (1, 4 * MAX_NAME_LENGTH),
        "vehicleType": (0, 4),  # unknown, car, truck, bus, emergency
        "automation": (0, 2),  # unknown, autonomous, human-driven
        "latitude": (-90.0, 90.0),  # degrees (WGS84)
        "longitude": (-180.0, 180.0),  # degrees (WGS84)
        "heading": (-_TWO_PI, _TWO_PI),  # rad clockwise from north: [0, 2 pi) and (-pi, pi] both fit
        "speedLongitudinal": (-100.0, 100.0),  # m/s (360 km/h; negative when reversing)
        "speedLateral": (-100.0, 100.0),  # m/s
        "acceleration": (-50.0, 50.0),  # m/s^2 (about 5 g)
        "proximity": (0.0, _EARTH_M),  # m to the intersection centre
        "pathPosition": (-_EARTH_M, _EARTH_M),  # m along the own path
        "length": (0.0, 60.0),  # m (0: unknown; a road train is 53.5 m)
        "connectionStatus": (0, 1),
        "latency": (0.0, 3.6e6),  # ms, the latest state RTT (0: none yet); an hour at most
        "localTimestamp": TIMESTAMP_RANGE_US,
        "localSequence": (0, 2**32 - 1),  # any uint32: the sequence rule, not the range, orders statuses
        "inputsStale": (0, 1),
        "controlMode": (0, 5),  # see cic.ControllerState.mode
        "sampleTimestamp": TIMESTAMP_RANGE_US,
        "clockOffset": (-TIMESTAMP_RANGE_US[1], TIMESTAMP_RANGE_US[1]),  # µs
        "clockUncertainty": (-1.0, 3.6e6),  # ms; -1 while unknown
        "clockStatus": (0, 3),  # unknown, ok, uncertain, jumped
    }
)
#: cic.Subscribe field -> (lowest, highest).  Strings: lengths in characters before normalisation (whoami and
#: intersection must also be valid names, see normalise_name; an empty intersection is "default").
SUBSCRIBE_RANGES: Mapping[str, tuple[float, float]] = MappingProxyType(
    {
        "whoami": (1, 4 * MAX_NAME_LENGTH),
        "vehicleType": STATUS_RANGES["vehicleType"],
        "automation": STATUS_RANGES["automation"],
        "length": STATUS_RANGES["length"],
        "intersection": (0, 4 * MAX_NAME_LENGTH),
        "token": (0, MAX_TOKEN_LENGTH),
        "linkSession": (0, 2**64 - 1),
    }
)
_STRING_FIELDS = frozenset(("whoami", "intersection", "token"))


def _first_error(ranges: Mapping[str, tuple[float, float]], msg: Any) -> str:
    for name, (lo, hi) in ranges.items():
        v = getattr(msg, name)
        if name in _STRING_FIELDS:
            if v.__class__ is not str:
                return f"{name} is not UTF-8 text"
            if not lo <= len(v) <= hi:
                return f"{name} has {len(v)} characters, not {lo}..{hi}"
        elif not lo <= v <= hi:
            return f"{name} = {v!r} outside [{lo!r}, {hi!r}]"
    return ""


_BY_TYPE = frozenset(("localSequence", "inputsStale"))  # a full uint32 and a bool: their type holds them
_status_ok = range_check(
    {k: v for k, v in STATUS_RANGES.items() if k not in _BY_TYPE}, strings=_STRING_FIELDS, what="cic.VehicleStatus"
)
_subscribe_ok = range_check(SUBSCRIBE_RANGES, strings=_STRING_FIELDS, what="cic.Subscribe")


#: ``status_in_range(msg)``: True if every field of the cic.VehicleStatus is in :data:`STATUS_RANGES` (the
#: fast check of every status; :func:`status_range_error` says what is wrong)
status_in_range: Callable[[VehicleStatus], bool] = _status_ok


def status_range_error(msg: VehicleStatus) -> str | None:
    """None if every field of the status is in :data:`STATUS_RANGES`, else what is wrong with the first."""
    if _status_ok(msg):
        return None
    return _first_error(STATUS_RANGES, msg)


def subscribe_range_error(msg: Any) -> str | None:
    """None if every field of the ``cic.Subscribe`` is in :data:`SUBSCRIBE_RANGES`, else what is wrong."""
    if _subscribe_ok(msg):
        return None
    return _first_error(SUBSCRIBE_RANGES, msg)


_US_MAX = 999_999
_S_MAX = TIMESTAMP_RANGE_US[1] // 1_000_000


#: the Envelope's times forwarded to others, as ranges of its fields (for :class:`odvd.relay.FrameRelay`)
ENVELOPE_TIME_RANGES: Mapping[str, tuple[float, float]] = MappingProxyType(
    {
        "sent.seconds": (0, _S_MAX),
        "sent.microseconds": (0, _US_MAX),
        "sampleTimeStamp.seconds": (0, _S_MAX),
        "sampleTimeStamp.microseconds": (0, _US_MAX),
    }
)


def envelope_times_valid(env: Envelope) -> bool:
    """True if the Envelope's sent and sample times (forwarded to others as received) are valid times:
    seconds in 0..2^31-1, microseconds in 0..999999 (:data:`ENVELOPE_TIME_RANGES`)."""
    s, us = env.sent
    if 0 <= s <= _S_MAX and 0 <= us <= _US_MAX:
        s, us = env.sample
        return 0 <= s <= _S_MAX and 0 <= us <= _US_MAX
    return False


def envelope_time_error(env: Envelope) -> str | None:
    """None if :func:`envelope_times_valid`, else which time is not valid."""
    for what, (s, us) in (("sent", env.sent), ("sample", env.sample)):
        if not (0 <= s <= _S_MAX and 0 <= us <= _US_MAX):
            return f"{what} time {s}.{us:06d} is not a valid time"
    return None


# --- names ------------------------------------------------------------------------------------------
_FORBIDDEN_CATEGORIES = frozenset(("Cc", "Cf", "Cs", "Zl", "Zp", "Zs"))


@functools.lru_cache(maxsize=256)  # names are normalised at Subscribe and control requests, not per status
def normalise_name(name: str) -> str | None:
    """A whoami or intersection name in its one form (NFC), or None if it is not a valid name.

    Valid: 1..64 characters after NFC normalisation, none of them a control (Cc), a format character (Cf:
    zero-width spaces, bidirectional overrides, the byte-order mark), a surrogate, a separator (Zs, Zl, Zp:
    every kind of space) or a comma (forcedOrder is a comma-separated list of whoamis).  Names are compared
    in this form, so ``"XC90"`` and a look-alike with an invisible character cannot both subscribe.
    """
    if not isinstance(name, str) or not name or len(name) > 4 * MAX_NAME_LENGTH:
        return None
    norm = unicodedata.normalize("NFC", name)
    if len(norm) > MAX_NAME_LENGTH or "," in norm:
        return None
    if not norm.isascii() or not norm.isprintable():
        for ch in norm:
            if unicodedata.category(ch) in _FORBIDDEN_CATEGORIES:
                return None
    elif " " in norm:
        return None
    return norm


# --- message ids ------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class MessageIds:
    """The dataTypes of the protocol's messages in a message set."""

    subscribe: int
    subscribe_ack: int
    vehicle_status: int
    traffic_update: int


@functools.lru_cache(maxsize=8)
def message_ids(ms: MessageSet) -> MessageIds:
    return MessageIds(
        ms.id_of("cic.Subscribe"),
        ms.id_of("cic.SubscribeAck"),
        ms.id_of("cic.VehicleStatus"),
        ms.id_of("cic.TrafficUpdate"),
    )


# --- frames -----------------------------------------------------------------------------------------
def subscribe_frame(
    ms: MessageSet,
    *,
    whoami: str,
    vehicle_type: int,
    automation: int,
    length: float,
    intersection: str,
    token: str = "",
    link_session: int = 0,
    sender_stamp: int = 0,
) -> bytes:
    """The ``cic.Subscribe`` frame a vehicle link sends first."""
    msg = ms.new(
        "cic.Subscribe",
        whoami=whoami,
        vehicleType=vehicle_type,
        automation=automation,
        length=length,
        intersection=intersection,
        token=token,
        linkSession=link_session,
    )
    return ms.frame(msg, sender_stamp=sender_stamp)


def ack_frame(ms: MessageSet, *, accepted: bool, node_id: int, server_epoch: int, reason: str = "") -> bytes:
    """Hermes' ``cic.SubscribeAck`` frame."""
    ack = ms.new("cic.SubscribeAck", accepted=accepted, nodeId=node_id, serverEpoch=server_epoch, reason=reason)
    return ms.frame(ack, sender_stamp=0)


# --- what Hermes sends -----------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RemoteStatus:
    """One vehicle's status as Hermes forwarded it: senderStamp = its nodeId, payload as Hermes encoded it,
    ``received`` when Hermes accepted it (Hermes' clock)."""

    node_id: int
    status: VehicleStatus
    payload: bytes
    sample: TimeStamp
    received: TimeStamp = TimeStamp()


@dataclass(frozen=True, slots=True)
class ServerUpdate:
    """A ``cic.TrafficUpdate`` and the VehicleStatus frames that followed it in the same message."""

    update: TrafficUpdate
    statuses: tuple[RemoteStatus, ...]
    payload: bytes = b""  # the TrafficUpdate's payload as Hermes sent it

    @property
    def complete(self) -> bool:
        return bool(len(self.statuses) == self.update.vehicleCount)


@dataclass(slots=True)
class ParsedMessage:
    acks: list[SubscribeAck] = field(default_factory=list)
    updates: list[ServerUpdate] = field(default_factory=list)
    relays: list[RemoteStatus] = field(default_factory=list)  # VehicleStatus frames with no TrafficUpdate
    malformed: int = 0  # frames (or trailing bytes) that could not be decoded; dropped
    unknown: int = 0  # well-formed frames of a type comm_5g does not take from Hermes; dropped
    error: str | None = None  # the first decoding problem, for a log line


def parse_server_message(data: bytes, ms: MessageSet) -> ParsedMessage:
    """Split one binary WebSocket message from Hermes into what it holds.

    A message is OD4 frames back to back.  A ``TrafficUpdate`` frame opens a group that takes the
    ``VehicleStatus`` frames after it; VehicleStatus frames before any TrafficUpdate are single relayed
    statuses (Hermes' "immediate" relay mode).  Bad frames are counted and dropped, valid ones kept; bytes
    after a framing error cannot be re-synchronised and count as one malformed frame.  The statuses after a
    TrafficUpdate whose payload is bad are dropped too, so that they are never taken for relays.
    """
    ids = message_ids(ms)
    out = ParsedMessage()
    group: tuple[TrafficUpdate, list[RemoteStatus], bytes] | None = None
    broken_group = False

    def close_group() -> None:
        nonlocal group
        if group is not None:
            out.updates.append(ServerUpdate(group[0], tuple(group[1]), group[2]))
            group = None

    def bad(why: str) -> None:
        out.malformed += 1
        if out.error is None:
            out.error = why

    frames = iter_frames(data)
    while True:
        try:
            env = next(frames)
        except StopIteration:
            break
        except FrameError as exc:
            bad(str(exc))
            break
        dt = env.data_type
        if dt == ids.vehicle_status:
            if broken_group:
                bad("VehicleStatus after a malformed TrafficUpdate")
                continue
            try:
                status = ms.decode(dt, env.payload)
            except FrameError as exc:
                bad(str(exc))
                continue
            rs = RemoteStatus(env.sender_stamp, status, env.payload, env.sample, env.received)
            if group is not None:
                group[1].append(rs)
            else:
                out.relays.append(rs)
        elif dt == ids.traffic_update:
            close_group()
            try:
                group = (ms.decode(dt, env.payload), [], env.payload)
                broken_group = False
            except FrameError as exc:
                broken_group = True
                bad(str(exc))
        elif dt == ids.subscribe_ack:
            close_group()
            broken_group = False
            try:
                out.acks.append(ms.decode(dt, env.payload))
            except FrameError as exc:
                bad(str(exc))
        else:
            out.unknown += 1
            if out.error is None:
                out.error = f"unexpected dataType {dt}"
    close_group()
    return out

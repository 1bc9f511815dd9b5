"""The Hermes protocol, shared by Hermes (``services.hermes``) and the vehicles' comm_5g (``services.comm_5g``).

One WebSocket per vehicle link on :data:`PATH_VEHICLES`, binary messages holding OD4 frames back to back
(the cic extension of the OpenDLV message set, ``odvd/cic.odvd``):

* the vehicle's first frame is ``cic.Subscribe``; Hermes answers ``cic.SubscribeAck``, and after a refusal
  closes the connection with one of the close codes below;
* then the vehicle sends ``cic.VehicleStatus`` frames (20 Hz), one per message;
* Hermes sends, every 1/rate s, one message per vehicle: a ``cic.TrafficUpdate`` frame followed by the
  ``cic.VehicleStatus`` of every vehicle in its intersection group (senderStamp = that vehicle's nodeId);
  in relay mode "immediate" it also forwards each accepted status at once, as a message of one frame.

Names (whoami, intersection) follow :func:`normalise_name`.  This module is I/O-free: constants, the name
rule, the frames a client sends, and the parser of what a server sends.
"""

from __future__ import annotations

import functools
import unicodedata
from dataclasses import dataclass, field

from odvd.codec import TimeStamp, iter_frames
from odvd.errors import FrameError
from odvd.messages import MessageSet
from odvd.types.cic import SubscribeAck, TrafficUpdate, VehicleStatus

__all__ = [
    "CLOSE_AUTH",
    "CLOSE_BUDGET",
    "CLOSE_DUPLICATE",
    "CLOSE_NAMES",
    "CLOSE_PROTOCOL",
    "CLOSE_RATE",
    "CLOSE_TOO_BIG",
    "MAX_LINKS",
    "MAX_NAME_LENGTH",
    "PATH_MONITOR",
    "PATH_VEHICLES",
    "MessageIds",
    "ParsedMessage",
    "RemoteStatus",
    "ServerUpdate",
    "ack_frame",
    "message_ids",
    "normalise_name",
    "parse_server_message",
    "subscribe_frame",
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
#: A per-connection budget of control frames (ping, pong) or fragments was exceeded.
CLOSE_BUDGET = 4430
#: A message over the size limit (RFC 6455's "message too big").
CLOSE_TOO_BIG = 1009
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

# --- names ------------------------------------------------------------------------------------------
_FORBIDDEN_CATEGORIES = frozenset(("Cc", "Cf", "Cs", "Zl", "Zp", "Zs"))


@functools.lru_cache(maxsize=4096)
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

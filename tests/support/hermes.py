"""Test doubles of Hermes' transport: a transport that records what the hub sends, for tests without sockets."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from odvd import default_message_set
from services.hermes.hub import Client

MS = default_message_set()


@dataclass
class RecordingTransport:
    """A transport that records what the hub sends: for tests of the core without sockets."""

    sent: list[tuple[Client, bytes | str]] = field(default_factory=list)
    closed: list[tuple[Client, int, str]] = field(default_factory=list)

    def fanout(self, clients: Sequence[Client], message: bytes | str) -> None:
        for c in clients:
            self.sent.append((c, message))

    def close(self, client: Client, code: int, reason: str) -> None:
        self.closed.append((client, code, reason))


# --- frames Hermes sends, built for tests ------------------------------------------------------------
def vehicle_status(whoami: str = "XC90", seq: int = 0, ts: int = 1_000_000, **kw: object) -> object:
    """A cic.VehicleStatus (localSequence ``seq``, localTimestamp ``ts``), active unless told otherwise."""
    return MS.new(
        "cic.VehicleStatus",
        whoami=whoami,
        localSequence=seq,
        localTimestamp=ts,
        connectionStatus=kw.pop("connectionStatus", 1),
        **kw,
    )


def plausible_status(whoami: str, seq: int, ts: int, *, age_us: int = 0, **kw: Any) -> Any:
    """A cic.VehicleStatus every range check accepts: a car near the test intersection at 8 m/s, built at
    ``ts`` (µs) from inputs ``age_us`` older; ``kw`` overrides fields."""
    fields: dict[str, Any] = dict(
        whoami=whoami,
        vehicleType=1,
        automation=1,
        latitude=57.78,
        longitude=12.78,
        speedLongitudinal=8.0,
        length=4.6,
        connectionStatus=1,
        localTimestamp=ts,
        localSequence=seq,
        sampleTimestamp=ts - age_us,
    )
    fields.update(kw)
    return MS.new("cic.VehicleStatus", **fields)


def forwarded_status_frame(node: int, st_msg: object) -> bytes:
    """A status as Hermes forwards it (senderStamp = the vehicle's nodeId)."""
    return MS.frame(st_msg, sender_stamp=node)


def update_frame(gseq: int, epoch: int = 1000, count: int = 0, connected: int = 0, gts: int = 5_000_000) -> bytes:
    """A cic.TrafficUpdate frame (count: how many status frames follow it)."""
    tu = MS.new(
        "cic.TrafficUpdate",
        connectedNodes=connected,
        globalSequence=gseq,
        globalTimestamp=gts,
        serverEpoch=epoch,
        vehicleCount=count,
        intersection="astazero",
    )
    return MS.frame(tu)

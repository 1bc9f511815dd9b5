"""A stand-in for the controller's neighbours on the vehicle LAN: gnss_proxy, can_proxy and comm_5g.

:class:`LanStandIn` publishes on a real OD4 session what those services publish (GNSS fix, heading and
speed; CAN wheel speed; other vehicles' ``cic.NeighbourState``; ``cic.LinkStatus``; ``cic.TrafficUpdate``)
and records what the controller publishes.  It plays the other services' role; it is not a mock of the
controller, which runs for real on its own session.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from odvd import Envelope, TimeStamp
from odvd.session import OD4Session
from services.common.geometry import Intersection

REPO = Path(__file__).resolve().parents[3]
INTERSECTION_FILE = REPO / "scenarios" / "astazero-intersection.yaml"
SCENARIO_FILE = REPO / "scenarios" / "astazero.yaml"

RECORDED = (
    "cic.ControllerState",
    "opendlv.proxy.GroundAccelerationRequest",
    "opendlv.proxy.GroundDecelerationRequest",
    "opendlv.system.LogMessage",
)


@dataclass
class Vehicle:
    """One simulated vehicle's state as the stand-in publishes it."""

    whoami: str
    path: str
    p: float
    v: float
    length: float = 4.6
    automation: int = 1  # 1 autonomous, 2 human
    node_id: int = 0
    a: float = 0.0
    publish: bool = True
    local_sequence: int = 0


@dataclass
class Received:
    t: float  # wall clock at receipt
    msg: Any
    env: Envelope


@dataclass
class LanStandIn:
    """Publishes the controller's inputs at ``rate`` Hz and records its outputs (see the module doc)."""

    od4: OD4Session
    inter: Intersection
    own: Vehicle
    neighbours: dict[str, Vehicle] = field(default_factory=dict)
    gnss_id: int = 0
    can_id: int = 1
    rate: float = 20.0
    publish_gnss: bool = True
    publish_can: bool = True
    link_status: int | None = 1  # None: publish no LinkStatus
    #: the own vehicle moves at its speed between publications (its fixes agree with its wheels); else it stands
    #: where it is while its wheels say v, which the controller's odometry check flags after a second
    moving: bool = False
    _t_published: float = 0.0
    server_epoch: int = 1
    global_sequence: int = 0
    received: dict[str, list[Received]] = field(default_factory=dict)
    last_sent: dict[str, float] = field(default_factory=dict)  # stream -> wall time of its last publication
    _task: asyncio.Task[None] | None = None

    def __post_init__(self) -> None:
        for name in RECORDED:
            self.received[name] = []
            self.od4.on(name, self._recorder(name))

    def _recorder(self, name: str) -> Callable[[Any, Envelope], None]:
        def rec(msg: Any, env: Envelope) -> None:
            self.received[name].append(Received(time.time(), msg, env))

        return rec

    # -- publishing ------------------------------------------------------------------------------------
    def send_gnss(self, now: float) -> None:
        ms = self.od4.messages
        lat, lon = self.inter.wgs84_at(self.own.path, self.own.p)
        heading = self.inter.path(self.own.path).heading_at(self.own.p) % (2 * math.pi)
        sample = TimeStamp.from_float(now)
        self.od4.send(
            ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=lat, longitude=lon),
            sender_stamp=self.gnss_id,
            sample=sample,
        )
        self.od4.send(
            ms.new("opendlv.proxy.GeodeticHeadingReading", northHeading=heading),
            sender_stamp=self.gnss_id,
            sample=sample,
        )
        self.od4.send(
            ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=self.own.v), sender_stamp=self.gnss_id, sample=sample
        )
        self.last_sent["gnss"] = now

    def send_can(self, now: float) -> None:
        ms = self.od4.messages
        sample = TimeStamp.from_float(now)
        self.od4.send(
            ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=self.own.v), sender_stamp=self.can_id, sample=sample
        )
        self.od4.send(
            ms.new("opendlv.proxy.AccelerationReading", accelerationX=self.own.a),
            sender_stamp=self.can_id,
            sample=sample,
        )
        self.last_sent["can"] = now

    def neighbour_state(
        self, veh: Vehicle, now: float, *, global_sequence: int | None = None, active: bool = True, **status: Any
    ) -> Any:
        """The ``cic.NeighbourState`` comm_5g would replay for ``veh`` (``status`` overrides fields)."""
        lat, lon = self.inter.wgs84_at(veh.path, veh.p)
        e, n = self.inter.path(veh.path).position_at(veh.p)
        us = int(now * 1e6)
        st = dict(
            whoami=veh.whoami,
            vehicleType=2 if veh.length > 6 else 1,
            automation=veh.automation,
            latitude=lat,
            longitude=lon,
            heading=self.inter.path(veh.path).heading_at(veh.p) % (2 * math.pi),
            speedLongitudinal=veh.v,
            acceleration=veh.a,
            proximity=math.hypot(e, n),
            pathPosition=veh.p,
            length=veh.length,
            connectionStatus=1 if active else 0,
            localTimestamp=us,
            localSequence=veh.local_sequence,
            sampleTimestamp=us,
        )
        st.update(status)
        return self.od4.messages.new(
            "cic.NeighbourState",
            status=st,
            nodeId=veh.node_id,
            connectedNodes=len(self.neighbours) + 1,
            globalSequence=self.global_sequence if global_sequence is None else global_sequence,
            serverEpoch=self.server_epoch,
            globalTimestamp=us,
            active=active,
            sampleTimestamp=int(st["sampleTimestamp"]),  # as comm_5g puts it on this vehicle's clock
            clockStatus=1,
        )

    def send_neighbour(self, veh: Vehicle, now: float, **kw: Any) -> None:
        msg = self.neighbour_state(veh, now, **kw)
        self.od4.send(msg, sender_stamp=veh.node_id, sample=TimeStamp.from_float(now))
        self.last_sent[veh.whoami] = now

    def send_link(self, status: int) -> None:
        self.last_sent["link"] = time.time()  # before sending: the receiver's clock reads later
        ms = self.od4.messages
        self.od4.send(
            ms.new(
                "cic.LinkStatus",
                status=status,
                stateRtt=12.0,
                connectedNodes=3,
                serverEpoch=self.server_epoch,
                globalSequence=self.global_sequence,
                clockStatus=1,
            )
        )

    def send_traffic_update(self, priority: str = "", forced: str = "", intersection: str = "astazero") -> None:
        self.global_sequence += 1
        ms = self.od4.messages
        self.od4.send(
            ms.new(
                "cic.TrafficUpdate",
                connectedNodes=3,
                globalSequence=self.global_sequence,
                globalTimestamp=int(time.time() * 1e6),
                serverEpoch=self.server_epoch,
                priorityVehicle=priority,
                forcedOrder=forced,
                vehicleCount=0,
                intersection=intersection,
            )
        )

    def publish_once(self) -> None:
        now = time.time()
        if self.moving and self._t_published:
            self.own.p += self.own.v * (now - self._t_published)
        self._t_published = now
        self.global_sequence += 1
        if self.publish_gnss:
            self.send_gnss(now)
        if self.publish_can:
            self.send_can(now)
        for veh in self.neighbours.values():
            if veh.publish:
                veh.local_sequence += 1
                self.send_neighbour(veh, now)
        if self.link_status is not None:
            self.send_link(self.link_status)

    async def _loop(self) -> None:
        period = 1.0 / self.rate
        while True:
            self.publish_once()
            await asyncio.sleep(period)

    def start(self) -> LanStandIn:
        self._task = asyncio.create_task(self._loop())
        return self

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    # -- observing ---------------------------------------------------------------------------------------
    def states(self, since: float = 0.0) -> list[Received]:
        return [r for r in self.received["cic.ControllerState"] if r.t >= since]

    def requests(self, since: float = 0.0) -> list[Received]:
        acc = self.received["opendlv.proxy.GroundAccelerationRequest"]
        dec = self.received["opendlv.proxy.GroundDecelerationRequest"]
        return sorted((r for r in acc + dec if r.t >= since), key=lambda r: r.t)

    async def wait_state(self, pred: Callable[[Any], bool], *, since: float = 0.0, timeout: float = 3.0) -> Received:
        """The first ControllerState received after ``since`` that satisfies ``pred``."""
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            states = self.states(since)
            for r in states[seen:]:
                if pred(r.msg):
                    return r
            seen = len(states)
            if time.monotonic() > deadline:
                last = states[-1].msg if states else None
                raise AssertionError(f"no matching ControllerState within {timeout} s; last: {last}")
            await asyncio.sleep(0.005)

    async def wait_log(self, text: str, *, since: float = 0.0, timeout: float = 3.0) -> Received:
        deadline = time.monotonic() + timeout
        while True:
            for r in self.received["opendlv.system.LogMessage"]:
                if r.t >= since and text in r.msg.description:
                    return r
            if time.monotonic() > deadline:
                logs = [r.msg.description for r in self.received["opendlv.system.LogMessage"]]
                raise AssertionError(f"no LogMessage with {text!r} within {timeout} s; got {logs}")
            await asyncio.sleep(0.005)


def paper_vehicles() -> tuple[Vehicle, dict[str, Vehicle]]:
    """The paper's scenario as seen from the XC90: own vehicle and the two neighbours (FH16 human-driven)."""
    own = Vehicle("XC90", "west_east", -235.0, 9.7)
    nbs = {
        "FH16": Vehicle("FH16", "south_north", -220.0, 10.0, length=7.8, automation=2, node_id=11),
        "S90": Vehicle("S90", "north_south", -250.0, 9.8, node_id=13),
    }
    return own, nbs

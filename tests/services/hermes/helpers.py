"""Real WebSocket clients for the Hermes tests: a vehicle link, a monitor, and a small moving test fleet."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.client import ClientConnection, connect

from odvd import Envelope, default_message_set, iter_frames
from services.common import hermes_protocol

MS = default_message_set()
ID_TU = MS.id_of("cic.TrafficUpdate")
ID_STATUS = MS.id_of("cic.VehicleStatus")
ID_ACK = MS.id_of("cic.SubscribeAck")


def now_us() -> int:
    return time.time_ns() // 1000


def subscribe_frame(
    whoami: str,
    *,
    intersection: str = "",
    token: str = "",
    vehicle_type: int = 1,
    automation: int = 1,
    length: float = 4.6,
    link_session: int = 0,
) -> bytes:
    """The protocol module's Subscribe frame, with a car's defaults."""
    return hermes_protocol.subscribe_frame(
        MS,
        whoami=whoami,
        vehicle_type=vehicle_type,
        automation=automation,
        length=length,
        intersection=intersection,
        token=token,
        link_session=link_session,
    )


def status_frame(whoami: str, seq: int, **fields: Any) -> bytes:
    doc: dict[str, Any] = {
        "whoami": whoami,
        "localSequence": seq,
        "localTimestamp": now_us(),
        "connectionStatus": 1,
        "latitude": 57.783,
        "longitude": 12.78,
    }
    doc.update(fields)
    return MS.frame(MS.new("cic.VehicleStatus", **doc))


@dataclass
class Update:
    """One traffic update as a vehicle receives it."""

    received: float  # time.time() at receipt
    tu: Any
    envelopes: list[Envelope]
    statuses: list[Any] = field(default_factory=list)

    @property
    def by_node(self) -> dict[int, Any]:
        return {e.sender_stamp: s for e, s in zip(self.envelopes[1:], self.statuses, strict=True)}


def parse_update(data: bytes) -> Update:
    envs = list(iter_frames(data))
    assert envs and envs[0].data_type == ID_TU, f"first frame is {envs[0].data_type if envs else None}"
    tu = MS.unpack(envs[0])
    statuses = [MS.unpack(e) for e in envs[1:]]
    assert all(e.data_type == ID_STATUS for e in envs[1:])
    return Update(time.time(), tu, envs, statuses)


class VehicleLink:
    """A vehicle's link to Hermes: subscribe, send statuses, read updates."""

    def __init__(self, url: str, whoami: str, **sub: Any) -> None:
        self.url = url
        self.whoami = whoami
        self.sub = sub
        self.ws: ClientConnection | None = None
        self.ack: Any = None
        self.seq = 0

    async def open(self, *, expect_accept: bool = True, **connect_kwargs: Any) -> Any:
        connect_kwargs.setdefault("max_queue", None)  # a test reads when it wants; never stall the link
        self.ws = await connect(self.url + "/v1/vehicles", compression=None, **connect_kwargs)
        await self.ws.send(subscribe_frame(self.whoami, **self.sub))
        data = await asyncio.wait_for(self.ws.recv(), 5)
        env = next(iter_frames(data))
        assert env.data_type == ID_ACK
        self.ack = MS.unpack(env)
        if expect_accept:
            assert self.ack.accepted, self.ack.reason
        return self.ack

    async def send_status(self, **fields: Any) -> int:
        assert self.ws is not None
        seq = self.seq
        await self.ws.send(status_frame(self.whoami, seq, **fields))
        self.seq += 1
        return seq

    async def recv_update(self, timeout: float = 5.0) -> Update:
        assert self.ws is not None
        while True:
            # asyncio.timeout, not wait_for: on 3.11, wait_for swallows a cancellation that lands as recv()
            # completes, and a reader task cancelled that way reads on for ever (a test's stop() then hangs)
            async with asyncio.timeout(timeout):
                data = await self.ws.recv()
            assert isinstance(data, bytes)
            env = next(iter_frames(data))
            if env.data_type == ID_TU:
                return parse_update(data)

    async def update_after(self, t: float | None = None, timeout: float = 5.0) -> Update:
        """The first update whose tick came after wall time ``t``, skipping older ones.

        The default is now plus 20 ms. A frame this link has just sent sits in the socket until the server's
        loop reads it, and a tick that fires in between is stamped after "now" but does not reflect the frame.
        """
        t = time.time() + 0.02 if t is None else t
        while True:
            upd = await self.recv_update(timeout)
            if upd.tu.globalTimestamp / 1e6 > t:
                return upd

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()

    async def __aenter__(self) -> VehicleLink:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


async def monitor_messages(
    url: str, n: int, *, path: str = "/v1/monitor", timeout: float = 5.0, **connect_kwargs: Any
) -> list[dict[str, Any]]:
    out = []
    async with connect(url + path, compression=None, **connect_kwargs) as ws:
        while len(out) < n:
            out.append(json.loads(await asyncio.wait_for(ws.recv(), timeout)))
    return out


FLEET = (  # the paper's scenario: whoami, type, automation, path, length, p0, v0
    ("FH16", 2, 2, "south_north", 7.8, -220.0, 10.0),
    ("XC90", 1, 1, "west_east", 4.6, -235.0, 9.7),
    ("S90", 1, 1, "north_south", 4.6, -250.0, 9.8),
)


async def run_fleet(
    url: str | Mapping[str, str],
    intersection_file: str,
    stop: asyncio.Event,
    *,
    rate: float = 20.0,
    intersection: str = "astazero",
    speedup: float = 1.0,
) -> None:
    """Drive the three vehicles of the paper's scenario along their paths until ``stop`` is set; ``url``:
    Hermes' for all of them, or each whoami's (sites of a cluster)."""
    from services.common.geometry import Intersection

    inter = Intersection.load(intersection_file)
    links = [
        VehicleLink(
            url if isinstance(url, str) else url[w],
            w,
            intersection=intersection,
            vehicle_type=t,
            automation=a,
            length=ln,
        )
        for w, t, a, _p, ln, _p0, _v0 in FLEET
    ]
    for link in links:
        await link.open()

    async def drain(link: VehicleLink) -> None:
        assert link.ws is not None
        async for _ in link.ws:
            pass

    drains = [asyncio.create_task(drain(link)) for link in links]
    t0 = time.monotonic()
    try:
        while not stop.is_set():
            t = (time.monotonic() - t0) * speedup
            for k, (link, (_w, _t, _a, path, ln, p0, v0)) in enumerate(zip(links, FLEET, strict=True)):
                p = p0 + v0 * t
                lat, lon = inter.wgs84_at(path, p)
                heading = inter.path(path).heading_at(p)
                await link.send_status(
                    vehicleType=_t,
                    automation=_a,
                    latitude=float(lat),
                    longitude=float(lon),
                    heading=float(heading),
                    speedLongitudinal=v0,
                    length=ln,
                    proximity=float(inter.proximity(lat, lon)),
                    pathPosition=p,
                    latency=12.0 + 6.0 * k + 3.0 * (link.seq % 7),
                    controlMode=1,
                )
            try:
                await asyncio.wait_for(stop.wait(), 1.0 / rate)
            except TimeoutError:
                pass
    finally:
        for d in drains:
            d.cancel()
        for link in links:
            await link.close()

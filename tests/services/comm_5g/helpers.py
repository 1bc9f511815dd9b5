"""Rigs for the comm_5g tests: a vehicle LAN (inputs in, replay recorded), the real Hermes, a tampering relay.

Everything is real: OD4 multicast pinned to 127.0.0.1 on this suite's CIDs, the real Hermes server
(``services.hermes.server``) on an ephemeral loopback port, real WebSocket connections.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from websockets.asyncio.client import ClientConnection, connect
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from odvd import Envelope, decode_envelope, decode_frame, default_message_set, frame_payload, split_frames
from odvd.codec import MAX_FRAME_SIZE
from odvd.session import OD4Session
from odvd.varint import uvarint
from services.comm_5g.config import Comm5GConfig
from services.comm_5g.node import Comm5G
from services.common.geometry import Intersection
from services.hermes.server import HermesConfig, HermesServer

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[3]
INTERSECTION_FILE = ROOT / "scenarios" / "astazero-intersection.yaml"
INTERSECTION = Intersection.load(INTERSECTION_FILE)

ID_NEIGHBOUR = ms.id_of("cic.NeighbourState")
ID_UPDATE = ms.id_of("cic.TrafficUpdate")
ID_LINK = ms.id_of("cic.LinkStatus")
ID_SUBSCRIBE = ms.id_of("cic.Subscribe")
ID_STATUS = ms.id_of("cic.VehicleStatus")
CIC_IDS = {ID_NEIGHBOUR, ID_UPDATE, ID_LINK}


def hermes_config(**kw: Any) -> HermesConfig:
    base: dict[str, Any] = dict(
        host="127.0.0.1",
        port=0,
        rate=20.0,
        stale_ms=500,
        relay="periodic",
        auth_file=None,
        tls_cert=None,
        tls_key=None,
        intersections=(),
    )
    base.update(kw)
    return HermesConfig(**base)


@contextlib.asynccontextmanager
async def hermes(**kw: Any) -> AsyncIterator[HermesServer]:
    async with HermesServer(hermes_config(**kw)) as h:
        yield h


def vehicles_url(base: str) -> str:
    return base + "/v1/vehicles"


@dataclass
class Seen:
    t: float  # monotonic, when the LAN recorder got it
    env: Envelope
    msg: Any


@dataclass
class Lan:
    """One vehicle's LAN: sends the GNSS/speed inputs of a vehicle moving along a path, records what
    comm_5g replays (NeighbourState, TrafficUpdate, LinkStatus)."""

    cid: int
    path: str = "south_north"
    p0: float = -200.0
    speed: float = 10.0
    rate: float = 20.0
    gnss_stamp: int = 0
    seen: list[Seen] = field(default_factory=list)
    feeding: bool = True
    od4: OD4Session | None = None
    _task: asyncio.Task[None] | None = None
    _t0: float = 0.0
    _t0_wall: float = 0.0

    async def start(self) -> Lan:
        self.od4 = await OD4Session(self.cid, mcast_if="127.0.0.1").start()
        self.od4.on_envelope(self._on_envelope)
        self._t0 = time.monotonic()
        self._t0_wall = time.time()
        self._task = asyncio.create_task(self._feed())
        return self

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self.od4 is not None:
            await self.od4.close()

    def position(self) -> float:
        return self.p0 + self.speed * (time.monotonic() - self._t0)

    def position_at_wall(self, t: float) -> float:
        """Where this LAN's vehicle was at wall-clock time ``t`` (what a status stamped ``t`` must say)."""
        return self.p0 + self.speed * (t - self._t0_wall)

    async def _feed(self) -> None:
        assert self.od4 is not None
        while True:
            if self.feeding:
                lat, lon = INTERSECTION.wgs84_at(self.path, self.position())
                self.od4.send(
                    ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=lat, longitude=lon),
                    sender_stamp=self.gnss_stamp,
                )
                heading = INTERSECTION.path(self.path).heading_at(self.position())
                self.od4.send(
                    ms.new("opendlv.proxy.GeodeticHeadingReading", northHeading=heading), sender_stamp=self.gnss_stamp
                )
                self.od4.send(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=self.speed), sender_stamp=1)
            await asyncio.sleep(1.0 / self.rate)

    def _on_envelope(self, env: Envelope) -> None:
        if env.data_type in CIC_IDS:
            self.seen.append(Seen(time.monotonic(), env, ms.unpack(env)))

    # queries ------------------------------------------------------------------------------------
    def of(self, data_type: int, since: float = -1.0) -> list[Seen]:
        return [s for s in self.seen if s.env.data_type == data_type and s.t >= since]

    def updates(self, since: float = -1.0) -> list[Seen]:
        return self.of(ID_UPDATE, since)

    def neighbours(self, since: float = -1.0) -> list[Seen]:
        return self.of(ID_NEIGHBOUR, since)

    def link_status(self, since: float = -1.0) -> list[Seen]:
        return self.of(ID_LINK, since)

    async def wait_for(self, pred: Callable[[Seen], bool], timeout: float, since: float = -1.0) -> Seen:
        """The first recorded message at or after ``since`` for which ``pred`` holds (waits up to timeout)."""
        deadline = time.monotonic() + timeout
        i = 0
        while True:
            while i < len(self.seen):
                s = self.seen[i]
                i += 1
                if s.t >= since and pred(s):
                    return s
            if time.monotonic() > deadline:
                raise TimeoutError("no such message on the LAN")
            await asyncio.sleep(0.005)


def link_active(s: Seen) -> bool:
    return s.env.data_type == ID_LINK and s.msg.status == 1


def link_inactive(s: Seen) -> bool:
    return s.env.data_type == ID_LINK and s.msg.status == 0


def comm_config(cid: int, whoami: str, urls: tuple[str, ...], **kw: Any) -> Comm5GConfig:
    base: dict[str, Any] = dict(
        cid=cid,
        sender_stamp=9,
        hermes_urls=urls,
        whoami=whoami,
        vehicle_type="car",
        automation="autonomous",
        length=4.6,
        intersection=INTERSECTION,
        mcast_if="127.0.0.1",
    )
    base.update(kw)
    return Comm5GConfig(**base)


@dataclass
class Vehicle:
    lan: Lan
    comm: Comm5G

    @property
    def whoami(self) -> str:
        return self.comm.config.whoami


@contextlib.asynccontextmanager
async def fleet(
    specs: list[tuple[str, int, str, float]], urls: tuple[str, ...] | Callable[[int], tuple[str, ...]], **kw: Any
) -> AsyncIterator[list[Vehicle]]:
    """Vehicles ``(whoami, cid, path, p0)``, each with its LAN and comm_5g, all started."""
    out: list[Vehicle] = []
    try:
        for i, (who, cid, path, p0) in enumerate(specs):
            lan = await Lan(cid, path=path, p0=p0).start()
            u = urls(i) if callable(urls) else urls
            comm = await Comm5G(comm_config(cid, who, u, **kw)).start()
            out.append(Vehicle(lan, comm))
        yield out
    finally:
        for v in out:
            await v.comm.close()
            await v.lan.close()


async def wait_until(pred: Callable[[], bool], timeout: float, step: float = 0.01) -> float:
    """Wait until pred() holds; returns the time it took.  TimeoutError otherwise."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError("condition not met in time")
        await asyncio.sleep(step)
    return time.monotonic() - t0


class TamperRelay:
    """A WebSocket relay between comm_5g and the real Hermes that forwards every message both ways unchanged
    and can inject extra messages towards the client: how the tests put malformed frames "from the server"
    on a live link.  It does not answer anything itself; Hermes does.  It records what the client sends
    (``from_client``), ``rewrite_up`` may change each client message before it goes on to Hermes, and
    ``rewrite_down`` each of Hermes' messages before it goes on to the client (how the tests play a Hermes
    that forwards what it should not)."""

    def __init__(
        self,
        target: str,
        rewrite_up: Callable[[bytes], bytes] | None = None,
        rewrite_down: Callable[[bytes], bytes] | None = None,
    ) -> None:
        self.target = target
        self.rewrite_up = rewrite_up
        self.rewrite_down = rewrite_down
        self.server: Server | None = None
        self.clients: list[ServerConnection] = []
        self.forwarded = 0
        self.from_client: list[bytes] = []

    async def start(self) -> TamperRelay:
        self.server = await serve(self._handle, "127.0.0.1", 0, compression=None, max_size=None)
        return self

    @property
    def port(self) -> int:
        assert self.server is not None
        return int(self.server.sockets[0].getsockname()[1])

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/vehicles"

    async def close(self) -> None:
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()

    async def inject(self, message: bytes | str) -> None:
        for c in list(self.clients):
            with contextlib.suppress(ConnectionClosed):
                await c.send(message)

    async def _handle(self, client: ServerConnection) -> None:
        upstream: ClientConnection = await connect(self.target, compression=None, proxy=None, max_size=None)
        self.clients.append(client)

        async def pump(src: Any, dst: Any, count: bool) -> None:
            with contextlib.suppress(ConnectionClosed):
                async for m in src:
                    if not count and isinstance(m, bytes):
                        self.from_client.append(m)
                        if self.rewrite_up is not None:
                            m = self.rewrite_up(m)
                    elif count and isinstance(m, bytes) and self.rewrite_down is not None:
                        m = self.rewrite_down(m)
                    await dst.send(m)
                    if count:
                        self.forwarded += 1

        try:
            tasks = [
                asyncio.create_task(pump(client, upstream, False)),
                asyncio.create_task(pump(upstream, client, True)),
            ]
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in tasks:
                t.cancel()
            code = upstream.close_code
            if code is not None and code != 1006:  # Hermes' close code (4409 and the like) reaches the client
                with contextlib.suppress(ConnectionClosed):
                    await client.close(code, upstream.close_reason or "")
        finally:
            self.clients.remove(client)
            await upstream.close()


def subscribes(messages: list[bytes]) -> list[Any]:
    """The cic.Subscribe messages among recorded client messages."""
    out = []
    for m in messages:
        env = decode_frame(m)
        if env.data_type == ID_SUBSCRIBE:
            out.append(ms.unpack(env))
    return out


def without_link_session(message: bytes) -> bytes:
    """A client message with the linkSession of a Subscribe set to 0 (what a comm_5g without it sends):
    the real Hermes then refuses a second link of the whoami (4409), as an older Hermes always does."""
    env = decode_frame(message)
    if env.data_type != ID_SUBSCRIBE:
        return message
    sub = ms.unpack(env)
    sub.linkSession = 0
    return ms.frame(sub, sender_stamp=env.sender_stamp)


def rewrite_statuses(message: bytes, whoami: str, change: Callable[[Any, bytes], bytes]) -> bytes:
    """A message from Hermes with the payload of every VehicleStatus of ``whoami`` replaced by
    ``change(status, payload)`` (the frames kept in order, every other frame as it was)."""
    out = []
    for start, end in split_frames(message):
        env = decode_envelope(message[start:end])
        if env.data_type == ID_STATUS:
            st = ms.unpack(env)
            if st.whoami == whoami:
                out.append(
                    frame_payload(
                        env.data_type,
                        change(st, env.payload),
                        sender_stamp=env.sender_stamp,
                        sent=env.sent,
                        received=env.received,
                        sample=env.sample,
                    )
                )
                continue
        out.append(message[start - 5 : end])
    return b"".join(out)


def fill_updates(message: bytes) -> bytes:
    """A message from Hermes with every TrafficUpdate padded (an unknown field) so that its frame is exactly
    65,507 bytes with the timestamps left zero: a frame a Hermes may send, whose summary comm_5g cannot put
    on its LAN (its replay stamps real times and its own sender stamp, a few bytes more).  The other frames
    are kept as they were."""
    out = []
    for start, end in split_frames(message):
        env = decode_envelope(message[start:end])
        if env.data_type == ID_UPDATE:
            room = MAX_FRAME_SIZE - len(frame_payload(ID_UPDATE, b"", sender_stamp=env.sender_stamp))
            tag = uvarint((999 << 3) | 2)
            n = room - len(env.payload) - len(tag) - 3 - 2  # 3: the filler's length; 2: the payload's grows to 3
            frame = frame_payload(ID_UPDATE, env.payload + tag + uvarint(n) + b"\0" * n, sender_stamp=env.sender_stamp)
            assert len(frame) == MAX_FRAME_SIZE, len(frame)
            out.append(frame)
            continue
        out.append(message[start - 5 : end])
    return b"".join(out)

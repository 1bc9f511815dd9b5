"""Hermes on several sites over NATS (``--nats``, services.hermes.cluster): real nats-server processes, real
Hermes servers and real WebSocket vehicle links, all on 127.0.0.1.

Every vehicle link here checks every update it gets, whatever the test: globalSequence never goes back
within a serverEpoch, the epoch itself never goes back, and a status marked active is fresh (its
localTimestamp within --stale-ms of the update's globalTimestamp): never a stale one presented as fresh.
"""

from __future__ import annotations

import asyncio
import contextlib
import statistics
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed

from services.hermes.server import HermesConfig, HermesServer
from tests.support.nats import NatsServer

from .helpers import Update, VehicleLink

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[3]
STALE_MS = 500.0
INTER = "X-1"


class Car:
    """A vehicle on one site: sends a status at 20 Hz and reads every update, checking each (module doc)."""

    def __init__(self, url: str, whoami: str, *, link_session: int = 0) -> None:
        self.whoami = whoami
        self.link_session = link_session
        self.url = url
        self.link = VehicleLink(url, whoami, intersection=INTER, link_session=link_session)
        self.updates: list[Update] = []
        self.last: dict[int, int] = {}  # serverEpoch -> last globalSequence
        self.epoch = 0
        self.sent: dict[int, float] = {}  # localSequence -> time.time() it was sent
        self.rtt: list[float] = []  # s from sending a status to the first update that carries it
        self.delivery: list[float] = []  # s from an update's tick (globalTimestamp) to its receipt here
        self._seen_seq = -1
        self.node_id = 0
        self._tasks: list[asyncio.Task[None]] = []
        self.closed = asyncio.Event()

    async def start(self) -> Car:
        ack = await self.link.open()
        self.node_id = ack.nodeId
        self.closed.clear()
        self._tasks = [asyncio.create_task(self._send()), asyncio.create_task(self._read())]
        return self

    async def move_to(self, url: str) -> None:
        """Hand over to another site (a cell change): this link closes, a new one subscribes there."""
        await self.stop()
        self.url = url
        self.link = VehicleLink(url, self.whoami, intersection=INTER, link_session=self.link_session)
        self.link.seq = max(self.sent, default=-1) + 1
        await self.start()

    async def _send(self) -> None:
        with contextlib.suppress(ConnectionClosed):
            while True:
                self.sent[self.link.seq] = time.time()
                await self.link.send_status()
                await asyncio.sleep(0.05)

    async def _read(self) -> None:
        try:
            while True:
                self.check(await self.link.recv_update(10))
        except ConnectionClosed:
            self.closed.set()

    def check(self, u: Update) -> None:
        epoch, seq = u.tu.serverEpoch, u.tu.globalSequence
        assert epoch >= self.epoch, f"{self.whoami}: serverEpoch went back from {self.epoch} to {epoch}"
        assert seq > self.last.get(epoch, -1), f"{self.whoami}: globalSequence went back in epoch {epoch}"
        self.epoch = epoch
        self.last[epoch] = seq
        self.delivery.append(u.received - u.tu.globalTimestamp / 1e6)
        for st in u.statuses:
            if st.connectionStatus == 1:
                age_ms = (u.tu.globalTimestamp - st.localTimestamp) / 1000
                assert age_ms <= STALE_MS + 100, f"{self.whoami}: {st.whoami} shown active {age_ms:.0f} ms old"
            if st.whoami == self.whoami and st.localSequence > self._seen_seq:
                self._seen_seq = st.localSequence
                sent = self.sent.get(st.localSequence)
                if sent is not None:
                    self.rtt.append(u.received - sent)
        self.updates.append(u)

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                await t
        with contextlib.suppress(Exception):
            await self.link.close()

    def latest(self) -> Update:
        return self.updates[-1]


def site_config(servers: list[str], site: str, **kw: Any) -> HermesConfig:
    return HermesConfig(host="127.0.0.1", port=0, nats=tuple(servers), site=site, stale_ms=STALE_MS, **kw)


@contextlib.asynccontextmanager
async def sites(servers: list[str], *names: str, **kw: Any) -> AsyncIterator[list[HermesServer]]:
    """Hermes sites started in order (the first one owns what it is first to see)."""
    started: list[HermesServer] = []
    try:
        for name in names:
            h = HermesServer(site_config(servers, name, **kw))
            await h.start()
            started.append(h)
        yield started
    finally:
        for h in reversed(started):
            await h.close()


async def until(cond: Any, timeout: float, what: str, step: float = 0.02) -> float:
    """Wait for ``cond()``; the time it took."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"not within {timeout} s: {what}")
        await asyncio.sleep(step)
    return time.monotonic() - t0


def sees_all(car: Car, n: int, epoch: int | None = None) -> bool:
    """The car's latest update shows ``n`` vehicles, all active (of ``epoch`` if given), and is recent."""
    if not car.updates:
        return False
    u = car.latest()
    return (
        u.tu.connectedNodes == n
        and u.tu.vehicleCount == n
        and all(s.connectionStatus == 1 for s in u.statuses)
        and (epoch is None or u.tu.serverEpoch == epoch)
        and time.time() - u.received < 0.3
    )


def pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))]


@pytest.fixture
def nats(tmp_path: Path) -> Any:
    with NatsServer(tmp_path / "nats") as server:
        yield server


async def test_two_sites_one_group_one_sequence(nats: NatsServer) -> None:
    """Vehicles of one intersection split over two sites: every vehicle sees all of them in one update, of
    one epoch and one increasing globalSequence; the owner's vehicles and the other site's alike."""
    async with sites([nats.url], "A", "B") as (a, b):
        cars = [await Car(a.url, "A1").start(), await Car(a.url, "A2").start()]
        cars += [await Car(b.url, "B1").start(), await Car(b.url, "B2").start()]
        try:
            await until(lambda: all(sees_all(c, 4) for c in cars), 5, "every car sees the four")
            await asyncio.sleep(1.5)
            ids = {c.node_id for c in cars}
            assert len(ids) == 4
            epochs = {c.latest().tu.serverEpoch for c in cars}
            assert len(epochs) == 1, epochs
            assert INTER in a.cluster_info()["owned"] and INTER not in b.cluster_info()["owned"]
            for c in cars:
                u = c.latest()
                assert {e.sender_stamp for e in u.envelopes[1:]} == ids
                assert [s.whoami for s in u.statuses] == ["A1", "A2", "B1", "B2"]  # one order everywhere
            # both sites' vehicles got the same updates: the same sequences of the one epoch
            (epoch,) = epochs
            seqs = [{u.tu.globalSequence for u in c.updates if u.tu.serverEpoch == epoch} for c in cars]
            common = set.intersection(*seqs)
            assert len(common) >= 20
            for c in cars:
                assert c.updates[-1].tu.globalSequence >= c.updates[0].tu.globalSequence
            for what, near, far in (
                ("state RTT", cars[0].rtt + cars[1].rtt, cars[2].rtt + cars[3].rtt),
                ("tick->receipt", cars[0].delivery + cars[1].delivery, cars[2].delivery + cars[3].delivery),
            ):
                print(
                    f"{what}: owner's site p50 {1000 * statistics.median(near):.2f} ms p99 "
                    f"{1000 * pct(near, 0.99):.2f} ms; other site p50 {1000 * statistics.median(far):.2f} ms "
                    f"p99 {1000 * pct(far, 0.99):.2f} ms (n = {len(near)}, {len(far)})"
                )
            assert b.counters["cluster_updates_received"] > 20 and a.counters["cluster_statuses_received"] > 20
        finally:
            for c in cars:
                await c.stop()

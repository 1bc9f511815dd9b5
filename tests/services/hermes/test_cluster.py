"""Hermes on several sites over NATS (``--nats``, services.hermes.cluster): real nats-server processes, real
Hermes servers and real WebSocket vehicle links, all on 127.0.0.1.

Every vehicle link here checks every update it gets, whatever the test: globalSequence never goes back
within a serverEpoch, the epoch itself never goes back, and a status marked active is fresh (its
localTimestamp within --stale-ms of the update's globalTimestamp): never a stale one presented as fresh.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import statistics
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed

from odvd import TimeStamp
from odvd.codec import frame_payload
from services.hermes.server import HermesConfig, HermesServer
from tests.support.nats import NatsServer, TcpProxy, nats_cluster

from .helpers import MS, Update, VehicleLink, parse_update, status_frame, subscribe_frame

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


# --- the site's hub without sockets or NATS ---------------------------------------------------------------
class FakeLink:
    """A ClusterLink that records what the hub publishes and gives every whoami claim the next nodeId."""

    def __init__(self) -> None:
        self.published: list[tuple[str, bytes]] = []
        self.joined: list[str] = []
        self.left: list[tuple[str, bool]] = []
        self.released: list[str] = []
        self.next_node = 7

    def publish(self, subject: str, data: bytes) -> None:
        self.published.append((subject, data))

    def join(self, cg: Any) -> None:
        self.joined.append(cg.name)

    def leave(self, cg: Any, owned: bool) -> None:
        self.left.append((cg.name, owned))

    def claim(self, whoami: str, link_session: int, done: Any) -> None:
        self.next_node += 1
        done(self.next_node, "")

    def release(self, whoami: str) -> None:
        self.released.append(whoami)


def status_with_received(whoami: str, seq: int, node_id: int, received_us: int) -> bytes:
    """A status as another site forwards it: senderStamp = its nodeId, received = when that site took it."""
    msg = MS.new("cic.VehicleStatus", whoami=whoami, localSequence=seq, localTimestamp=received_us, connectionStatus=1)
    t = TimeStamp.from_micros(received_us)
    return frame_payload(
        MS.id_of("cic.VehicleStatus"), MS.encode(msg), sender_stamp=node_id, sent=t, received=t, sample=t
    )


def last_update(tr: Any) -> Update:
    data = tr.sent[-1][1]
    assert isinstance(data, bytes)
    return parse_update(data)


def test_cluster_hub_builds_one_update_from_both_sites_and_never_shows_stale_as_fresh() -> None:
    from services.hermes.cluster import ClusterConfig, ClusterHub
    from services.hermes.hub import Client
    from tests.support.hermes import RecordingTransport

    t = [100.0]
    wall = lambda: int((1_700_000_000 + t[0]) * 1e6)  # noqa: E731
    tr, link = RecordingTransport(), FakeLink()
    hub = ClusterHub(
        tr,
        site="A",
        link=link,
        config=ClusterConfig(servers=("nats://127.0.0.1:1",), site="A"),
        mono=lambda: t[0],
        wall_us=wall,
        stale_ms=STALE_MS,
    )
    car = Client("vehicle", peer="car")
    hub.connect(car)
    hub.on_message(car, subscribe_frame("P", intersection=INTER))
    assert car.vehicle is not None and car.vehicle.node_id == 8 and INTER in link.joined
    cg = hub.cgroups[INTER]
    hub.became_owner(cg, 5000, 1)
    hub.on_message(car, status_frame("P", 0))
    hub.on_members(cg.token, "B", b'[[42, "R"]]')
    hub.on_status(cg.token, "B", status_with_received("R", 0, 42, wall()))
    hub.on_status(cg.token, "B", status_with_received("R", 0, 42, wall()))  # a copy: not newer
    hub.tick()
    upd = last_update(tr)
    assert (upd.tu.serverEpoch, upd.tu.globalSequence, upd.tu.connectedNodes) == (5000, 0, 2)
    assert [(e.sender_stamp, s.whoami) for e, s in zip(upd.envelopes[1:], upd.statuses, strict=True)] == [
        (8, "P"),
        (42, "R"),
    ]
    assert [s for s, _ in link.published][-1] == f"cic.{INTER}.update.A"
    assert f"cic.{INTER}.status.A" in [s for s, _ in link.published]
    # a status NATS delivers late (accepted at B 0.6 s ago) is stale at once: never shown as fresh
    t[0] += 0.3
    hub.on_message(car, status_frame("P", 1))
    hub.on_status(cg.token, "B", status_with_received("R", 1, 42, wall() - 600_000))
    hub.tick()
    upd = last_update(tr)
    assert [s.connectionStatus for s in upd.statuses] == [1, 0] and upd.tu.connectedNodes == 1
    # cut off: an epoch of its own, every vehicle inactive
    hub.set_cut_off(True)
    hub.tick()
    upd = last_update(tr)
    assert upd.tu.serverEpoch > 5000 and upd.tu.globalSequence == 0 and upd.tu.connectedNodes == 0
    assert [s.connectionStatus for s in upd.statuses] == [0, 0]
    # B goes silent and its vehicle leaves: hidden at once, forgotten after the handover grace
    hub.set_cut_off(False)
    hub.became_owner(cg, 9_000_000_000_000_000, 2)
    hub.on_members(cg.token, "B", b"[]")
    hub.tick()
    assert [s.whoami for s in last_update(tr).statuses] == ["P"]
    assert 42 in cg.slots
    for _ in range(20 * 5):  # the sweep runs once a second; the grace is 3 s
        t[0] += 0.05
        hub.tick()
    assert 42 not in cg.slots
    # control-side info from other sites: the latest set wins, an older one arriving late does not
    newer = {"intersection": INTER, "priorityVehicle": "P", "forcedOrder": ["P"], "setAt": wall() + 10}
    older = {"intersection": INTER, "priorityVehicle": "R", "forcedOrder": [], "setAt": wall() + 5}
    hub.on_control(json.dumps(newer).encode())
    hub.on_control(json.dumps(older).encode())
    hub.on_control(b"not json")
    assert hub.control_of(INTER)["priorityVehicle"] == "P" and hub.counters["cluster_dropped_malformed"] == 1
    hub.set_control({"intersection": INTER, "priorityVehicle": ""})  # set here: later than both
    assert hub.control_at[INTER] > wall() + 10 and link.published[-1][0] == f"cic.{INTER}.control"
    # no owner's update for 2 s (no site could take the lease): the site says which of its groups are silent
    hub.step_down(cg, "test")
    assert hub.cluster_info()["silent"] == []
    t[0] += 2.5
    assert hub.cluster_info()["silent"] == [INTER]


def test_a_monitor_at_any_site_names_the_owner_the_updates_come_from() -> None:
    """The monitor's ``owner``: this site while it owns the intersection; another site's name from its first
    update on (a site that never looked at the lease showed "", one that stepped down itself); none while cut
    off from NATS."""
    from services.hermes.cluster import ClusterConfig, ClusterHub
    from services.hermes.hub import Client
    from tests.support.hermes import RecordingTransport

    t = [100.0]
    wall = lambda: int((1_700_000_000 + t[0]) * 1e6)  # noqa: E731
    hubs, links, monitors = {}, {}, {}
    for site in ("A", "B"):
        tr, link = RecordingTransport(), FakeLink()
        hub = ClusterHub(
            tr,
            site=site,
            link=link,
            config=ClusterConfig(servers=("nats://127.0.0.1:1",), site=site),
            mono=lambda: t[0],
            wall_us=wall,
            stale_ms=STALE_MS,
        )
        car = Client("vehicle", peer=f"car-{site}")
        hub.connect(car)
        hub.on_message(car, subscribe_frame(f"P{site}", intersection=INTER))
        mon = Client("monitor", peer=f"monitor-{site}")
        hub.connect(mon)
        hubs[site], links[site], monitors[site] = hub, (tr, link), mon

    def owner_seen_at(site: str) -> str:
        tr = links[site][0]
        docs = [json.loads(d) for c, d in tr.sent if c is monitors[site] and isinstance(d, str)]
        return str(docs[-1]["owner"])

    a, b = hubs["A"], hubs["B"]
    a.became_owner(a.cgroups[INTER], 5000, 1)
    a.tick()
    assert owner_seen_at("A") == "A"
    subject, data = links["A"][1].published[-1]
    assert subject == f"cic.{INTER}.update.A"
    b.on_update(b.cgroups[INTER].token, "A", data)
    assert owner_seen_at("B") == "A"
    # A loses the lease to B: A names no one until B's first update, then B
    b.became_owner(b.cgroups[INTER], 6000, 2)
    t[0] += 0.05
    b.tick()
    assert owner_seen_at("B") == "B"
    a.step_down(a.cgroups[INTER], "test")
    a.on_update(a.cgroups[INTER].token, "B", links["B"][1].published[-1][1])
    assert owner_seen_at("A") == "B"
    # cut off from NATS, a site knows no owner (and says it is cut off), not the one it saw last
    b.set_cut_off(True)
    b.tick()
    tr = links["B"][0]
    doc = [json.loads(d) for c, d in tr.sent if c is monitors["B"] and isinstance(d, str)][-1]
    assert doc["owner"] == "" and doc["cutOff"] is True


def test_without_nats_no_cluster_code_is_loaded() -> None:
    """A single-site Hermes imports neither the cluster module nor the NATS client."""
    code = (
        "import asyncio, sys\n"
        "from services.hermes.server import HermesServer\n"
        "async def main():\n"
        "    async with HermesServer(host='127.0.0.1', port=0) as h:\n"
        "        await asyncio.sleep(0.1)\n"
        "        assert type(h.hub).__name__ == 'Hub' and h.cluster is None\n"
        "asyncio.run(main())\n"
        "assert 'services.hermes.cluster' not in sys.modules and 'nats' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=30, capture_output=True)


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
            # an operator's control-side info, posted at the site that does not own the intersection
            body = json.dumps({"intersection": INTER, "priorityVehicle": "B1", "forcedOrder": ["B1", "A2"]})
            req = urllib.request.Request(b.http_url + "/v1/control", data=body.encode(), method="POST")
            req.add_header("Content-Type", "application/json")
            with await asyncio.to_thread(urllib.request.urlopen, req) as r:
                assert r.status == 200
            await until(
                lambda: all(
                    (c.latest().tu.priorityVehicle, c.latest().tu.forcedOrder) == ("B1", "B1,A2") for c in cars
                ),
                2,
                "every car sees the control-side info",
            )
            assert a.hub.control_of(INTER)["forcedOrder"] == ["B1", "A2"]
        finally:
            for c in cars:
                await c.stop()


class SiteProcess:
    """``cic hermes --nats ... --site NAME`` as a process of its own, so that it can be killed with -9."""

    def __init__(self, servers: list[str], site: str) -> None:
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tools.cli",
                "hermes",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--nats",
                ",".join(servers),
                "--site",
                site,
                "--stale-ms",
                str(int(STALE_MS)),
            ],
            cwd=ROOT,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stderr is not None
        self.lines: list[str] = []
        self.url = ""
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not self.url:
            line = self.proc.stderr.readline()
            if not line:
                break
            self.lines.append(line)
            m = re.search(r"Hermes listening on (ws://\S+)", line)
            if m:
                self.url = m.group(1)
        if not self.url:
            self.proc.kill()
            raise AssertionError("site did not start:\n" + "".join(self.lines))
        # keep reading its log, so that it never blocks on a full pipe
        threading.Thread(target=lambda: self.lines.extend(self.proc.stderr or ()), daemon=True).start()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(5)


async def test_owner_killed_another_site_takes_over(nats: NatsServer) -> None:
    """kill -9 of the owner's process: another site takes the intersection over within 1 s with a new
    serverEpoch, and every vehicle (those of the dead site reconnecting to the other one, with their
    linkSession as comm_5g sends it) is active again within 2 s."""
    a = await asyncio.to_thread(SiteProcess, [nats.url], "A")
    try:
        async with sites([nats.url], "B") as (b,):
            cars = [await Car(a.url, f"A{i}", link_session=100 + i).start() for i in (1, 2)]
            await until(lambda: all(c.updates for c in cars), 5, "A's cars get updates")
            cars += [await Car(b.url, f"B{i}", link_session=200 + i).start() for i in (1, 2)]
            try:
                await until(lambda: all(sees_all(c, 4) for c in cars), 5, "every car sees the four")
                assert INTER not in b.cluster_info()["owned"]
                old_epoch = cars[0].latest().tu.serverEpoch
                ids = [c.node_id for c in cars]
                t_kill = time.monotonic()
                a.kill()
                # the dead site's vehicles notice their link closed and reconnect to B, as comm_5g does
                for c in cars[:2]:
                    await asyncio.wait_for(c.closed.wait(), 2)
                    await c.move_to(b.url)
                new_epoch = 0

                def taken_over() -> bool:
                    nonlocal new_epoch
                    u = cars[2].latest()
                    new_epoch = u.tu.serverEpoch
                    return new_epoch > old_epoch

                took = await until(taken_over, 1.5, "B takes over")
                took = time.monotonic() - t_kill
                assert took < 1.0, f"takeover took {took:.3f} s"
                assert INTER in b.cluster_info()["owned"]
                await until(lambda: all(sees_all(c, 4, new_epoch) for c in cars), 2.5 - took, "all active again")
                back = time.monotonic() - t_kill
                assert back < 2.0, f"every vehicle active again after {back:.3f} s"
                assert [c.node_id for c in cars] == ids  # the moved vehicles kept their nodeIds
                assert [s.whoami for s in cars[0].latest().statuses] == ["A1", "A2", "B1", "B2"]
                print(f"takeover {1000 * took:.0f} ms after kill -9; every vehicle active {1000 * back:.0f} ms after")
            finally:
                for c in cars:
                    await c.stop()
    finally:
        if a.proc.poll() is None:
            a.kill()


async def test_nats_cluster_node_killed_statuses_keep_flowing(tmp_path: Path) -> None:
    """Three NATS nodes on loopback, the key-value buckets replicated on all three; each site has the three
    in its server list.  kill -9 of the node the owner site is connected to: it reconnects to another,
    statuses keep flowing between the sites and every vehicle goes on seeing all of them."""
    nodes = await asyncio.to_thread(nats_cluster, tmp_path / "nats", 3)
    try:
        urls = [n.url for n in nodes]
        async with sites(urls, "A", "B", nats_replicas=3) as (a, b):
            assert a.cluster is not None
            cars = [await Car(a.url, "A1").start(), await Car(a.url, "A2").start()]
            cars += [await Car(b.url, "B1").start(), await Car(b.url, "B2").start()]
            try:
                await until(lambda: all(sees_all(c, 4) for c in cars), 10, "every car sees the four")
                port = a.cluster.nc.connected_url.port
                (victim,) = [n for n in nodes if n.port == port]
                received = b.counters["cluster_statuses_received"]
                n_updates = [len(c.updates) for c in cars]
                t_kill = time.time()
                victim.kill()
                await asyncio.sleep(3.0)
                assert a.cluster.connected and a.cluster.nc.connected_url.port != port
                assert not a.cluster_info()["cutOff"] and not b.cluster_info()["cutOff"]
                # B went on receiving A's statuses, about 2 vehicles x 20 Hz x 3 s of them
                assert b.counters["cluster_statuses_received"] - received > 60
                for c, n in zip(cars, n_updates, strict=True):
                    assert sees_all(c, 4), c.whoami
                    after = [u for u in c.updates[n:] if u.received > t_kill]
                    gaps = [y.received - x.received for x, y in zip(after, after[1:], strict=False)]
                    assert len(after) > 40 and max(gaps) < 0.5, (c.whoami, len(after), max(gaps, default=0))
                    # every vehicle saw the others active again after the kill
                    assert any(u.tu.connectedNodes == 4 for u in after[-10:])
                    epochs = sorted({u.tu.serverEpoch for u in after})
                    print(f"{c.whoami}: largest gap {1000 * max(gaps):.0f} ms, epochs {len(epochs)}")
                assert a.counters["cluster_cutoffs"] == 0 and b.counters["cluster_cutoffs"] == 0
            finally:
                for c in cars:
                    await c.stop()
    finally:
        for n in nodes:
            n.stop()


def http_get(url: str) -> tuple[int, dict[str, Any]]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


async def test_site_cut_off_from_nats_sends_inactive_never_stale_as_fresh(nats: NatsServer) -> None:
    """Site B reaches NATS through a proxy that is then cut: B says so (log, /healthz 503, metrics) and its
    vehicles get updates in which every vehicle is inactive; the owner shows B's vehicles inactive too.
    When the proxy is back B takes its groups over with a later epoch, and all are active again."""
    proxy = await TcpProxy(nats.port).start()
    try:
        async with sites([nats.url], "A") as (a,), sites([proxy.url], "B") as (b,):
            cars = [await Car(a.url, "A1").start(), await Car(b.url, "B1").start(), await Car(b.url, "B2").start()]
            try:
                await until(lambda: all(sees_all(c, 3) for c in cars), 5, "every car sees the three")
                status, doc = await asyncio.to_thread(http_get, b.http_url + "/healthz")
                assert status == 200 and doc["cluster"]["connected"] and not doc["cluster"]["cutOff"]
                epoch = cars[1].latest().tu.serverEpoch
                t_cut = time.time()
                await proxy.cut()

                def b_inactive() -> bool:
                    u = cars[1].latest()
                    return (
                        u.received > t_cut
                        and u.tu.connectedNodes == 0
                        and u.tu.vehicleCount == 3
                        and all(s.connectionStatus == 0 for s in u.statuses)
                    )

                await until(b_inactive, 2, "B's vehicles get inactive updates")
                assert cars[1].latest().tu.serverEpoch > epoch  # B's own epoch while cut off
                assert b.cluster_info()["cutOff"] and not b.cluster_info()["connected"]
                status, doc = await asyncio.to_thread(http_get, b.http_url + "/healthz")
                assert status == 503 and doc["ok"] is False and doc["cluster"]["cutOff"] is True
                metrics = (await asyncio.to_thread(urllib.request.urlopen, b.http_url + "/metrics")).read().decode()
                assert "hermes_cluster_cut_off 1.0" in metrics and "hermes_cluster_connected 0.0" in metrics
                # the owner: B's vehicles inactive once their last statuses are stale, A1 active
                await until(
                    lambda: [s.connectionStatus for s in cars[0].latest().statuses] == [1, 0, 0], 2, "A: B's stale"
                )
                await asyncio.sleep(0.5)
                for c in cars[1:]:
                    after = [u for u in c.updates if u.received > t_cut + 0.1]
                    assert after and all(u.tu.connectedNodes == 0 for u in after)
                cut_epoch = cars[1].latest().tu.serverEpoch
                await proxy.restore()
                await until(lambda: all(sees_all(c, 3) for c in cars), 5, "all active again after the cut")
                assert not b.cluster_info()["cutOff"]
                assert cars[1].latest().tu.serverEpoch > cut_epoch > epoch  # no vehicle's epoch went back
                assert INTER in b.cluster_info()["owned"]  # B took its groups over on its return
                assert b.counters["cluster_cutoffs"] == 1
            finally:
                for c in cars:
                    await c.stop()
    finally:
        await proxy.close()


async def test_whoami_unique_across_sites_redundant_link_accepted(nats: NatsServer) -> None:
    """A whoami connected at one site is refused at another with 4409 (linkSession 0, or another one); a
    Subscribe with the subscription's linkSession is its redundant link and is accepted with its nodeId."""
    async with sites([nats.url], "A", "B") as (a, b):
        x = await Car(a.url, "X").start()
        y = await Car(a.url, "Y", link_session=77).start()
        extra: list[Car] = []
        try:
            for whoami, session in (("X", 0), ("X", 5), ("Y", 0), ("Y", 78)):
                dup = VehicleLink(b.url, whoami, intersection=INTER, link_session=session)
                ack = await dup.open(expect_accept=False)
                assert not ack.accepted and "another site" in ack.reason
                assert dup.ws is not None
                with pytest.raises(ConnectionClosed):
                    await asyncio.wait_for(dup.ws.recv(), 5)
                assert dup.ws.close_code == 4409
            assert b.counters["rejected_duplicate_remote"] == 4
            y2 = Car(b.url, "Y", link_session=77)
            await y2.start()
            extra.append(y2)
            assert y2.node_id == y.node_id
            await until(lambda: all(sees_all(c, 2) for c in (x, y, y2)), 5, "Y's two links see X and Y")
            assert [s.whoami for s in y2.latest().statuses] == ["X", "Y"]
            await y2.stop()
            # with one of its two links left, Y is still connected at A: still refused at B without its session
            dup = VehicleLink(b.url, "Y", intersection=INTER)
            assert not (await dup.open(expect_accept=False)).accepted
            await dup.close()
            for c in (x, y):
                assert c.updates and all(u.tu.serverEpoch == c.updates[0].tu.serverEpoch for u in c.updates)
        finally:
            for c in (x, y, *extra):
                await c.stop()


async def test_handover_keeps_node_id_and_place(nats: NatsServer) -> None:
    """A vehicle that leaves one site and subscribes at another, as when it changes cells, keeps its nodeId
    and its place in the group, in every vehicle's update."""
    async with sites([nats.url], "A", "B") as (a, b):
        cars = [await Car(a.url, "P").start(), await Car(a.url, "Q").start(), await Car(b.url, "R").start()]
        try:
            await until(lambda: all(sees_all(c, 3) for c in cars), 5, "every car sees the three")
            # the place each vehicle has in the group: the order the owner lists them in (which site's status
            # came first decides it), the same in every vehicle's update
            order = [e.sender_stamp for e in cars[0].latest().envelopes[1:]]
            assert sorted(order) == sorted(c.node_id for c in cars)
            names = [s.whoami for s in cars[0].latest().statuses]
            q = cars[1]
            epoch = q.latest().tu.serverEpoch
            for target in (b, a, b):  # to the other site, back, and away again: always the same place
                node = q.node_id
                await q.move_to(target.url)
                assert q.node_id == node
                await until(lambda: all(sees_all(c, 3) for c in cars), 3, "every car sees the three again")
                for c in cars:
                    assert [e.sender_stamp for e in c.latest().envelopes[1:]] == order, c.whoami
                    assert [s.whoami for s in c.latest().statuses] == names
            assert all(c.latest().tu.serverEpoch == epoch for c in cars)  # the owner never changed
            # a vehicle that leaves and does not come back is gone from everyone's next updates
            await cars[2].stop()
            t_left = time.time()
            await until(
                lambda: all(
                    [s.whoami for s in c.latest().statuses] == [w for w in names if w != "R"] for c in cars[:2]
                ),
                0.5,
                "R gone at every site",
            )
            for c in cars[:2]:
                assert all(u.tu.vehicleCount == 2 for u in c.updates if u.received > t_left + 0.2)
        finally:
            for c in cars:
                await c.stop()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--nats", "nats://127.0.0.1:4222"], "--nats and --site go together"),
        (["--site", "A"], "--nats and --site go together"),
        (["--nats", "nats://127.0.0.1:4222", "--site", "A.1"], "--site must be"),
    ],
)
def test_cli_refuses_a_half_configured_site(args: list[str], message: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "hermes", "--port", "0", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and message in r.stderr, r.stderr


#: OD4 CIDs of this file's vehicle LANs (the comm_5g suite has 120-139, the controller's 140-159)
COMM_CIDS = (180, 181, 182)
#: the vehicles of this file's comm_5g tests: (whoami, CID, path, p0)
COMM_SPECS = [
    ("FH16", COMM_CIDS[0], "west_east", -220.0),
    ("XC90", COMM_CIDS[1], "south_north", -235.0),
    ("S90", COMM_CIDS[2], "north_south", -250.0),
]


def active_states(v: Any, since: float) -> list[Any]:
    """The NeighbourStates on ``v``'s LAN since ``since`` that say the vehicle is active."""
    return [n for n in v.lan.neighbours(since) if n.msg.active]


def hear_the_others_active(vs: list[Any], since: float) -> bool:
    """Every vehicle's LAN has had, since ``since``, an active state of each of the others."""
    names = {v.whoami for v in vs}
    return all({n.msg.status.whoami for n in active_states(v, since)} == names - {v.whoami} for v in vs)


@pytest.mark.parametrize("how", ["close", "kill -9"])
async def test_comm_5g_with_a_link_to_each_site_rides_through_the_owner_going_away(nats: NatsServer, how: str) -> None:
    """The real comm_5g, each vehicle with one link to each of two sites (one subscription across them,
    by its linkSession): the owner site goes away (it closes, or its process is killed with -9), the other
    takes over with a new epoch, and every vehicle's LAN has the others' states of the new epoch within 2 s;
    from the LAN recordings, no update reaches a LAN twice or out of order, and no epoch goes back."""
    from tests.services.comm_5g.helpers import INTERSECTION, fleet, vehicles_url, wait_until

    a: HermesServer | None = None  # site A in this process ("close"), or None: A is a process of its own
    async with contextlib.AsyncExitStack() as stack:
        if how == "close":
            a, b = await stack.enter_async_context(sites([nats.url], "A", "B"))
            a_url, stop_a = a.url, a.close
        else:
            proc = await asyncio.to_thread(SiteProcess, [nats.url], "A")
            stack.callback(lambda: proc.proc.poll() is None and proc.kill())
            (b,) = await stack.enter_async_context(sites([nats.url], "B"))
            a_url = proc.url

            async def kill_a() -> None:
                proc.kill()

            stop_a = kill_a
        urls = (vehicles_url(a_url), vehicles_url(b.url))
        async with fleet(COMM_SPECS, urls, failover_after_s=0.5) as vs:
            names = {v.whoami for v in vs}

            def hears_all(v: Any, since: float, newer_than: int = 0) -> bool:
                got = {n.msg.status.whoami for n in v.lan.neighbours(since) if n.msg.serverEpoch > newer_than}
                return got == names - {v.whoami}

            await wait_until(lambda: all(v.comm.active_links() == 2 for v in vs), 5)
            t0 = time.monotonic()
            await wait_until(lambda: all(hears_all(v, t0) for v in vs), 5)
            assert len(b.hub.vehicles) == 3 and INTERSECTION.name not in b.cluster_info()["owned"]
            if a is not None:
                for w in names:  # one nodeId per vehicle, whichever site its link is at
                    assert a.hub.vehicles[w].node_id == b.hub.vehicles[w].node_id
            followed = vs[0].lan.updates()[-1].msg.serverEpoch
            t_stop = time.monotonic()
            await stop_a()  # the owner site goes away
            took = await wait_until(lambda: all(hears_all(v, t_stop, followed) for v in vs), 3)
            assert took < 2.0, f"back after {took:.2f} s"
            print(f"comm_5g ({how}): every LAN hears the others in the new epoch {1000 * took:.0f} ms after")
            assert INTERSECTION.name in b.cluster_info()["owned"]
            for v in vs:
                assert_lan_in_order(v)
                assert v.comm.active_links() == 1


def assert_lan_in_order(v: Any) -> None:
    """On ``v``'s LAN recording: no update twice, no serverEpoch back, no globalSequence back within one."""
    ups = [(u.msg.serverEpoch, u.msg.globalSequence) for u in v.lan.updates()]
    assert ups, f"{v.whoami}: no update on the LAN"
    assert len(ups) == len(set(ups)), f"{v.whoami}: an update reached the LAN twice"
    epochs = [e for e, _ in ups]
    assert epochs == sorted(epochs), f"{v.whoami}: an epoch went back"
    for e in set(epochs):
        seqs = [g for ee, g in ups if ee == e]
        assert seqs == sorted(seqs), f"{v.whoami}: an update reached the LAN out of order in epoch {e}"


async def test_comm_5g_rides_through_a_nats_node_killed(tmp_path: Path) -> None:
    """The real comm_5g, FH16 at site A and XC90, S90 at site B, on a 3-node NATS cluster: kill -9 of the
    node A is connected to.  From the LAN recordings: every vehicle goes on hearing the other two active,
    with no gap of 0.5 s, and no update comes twice, no epoch goes back, no globalSequence goes back."""
    from tests.services.comm_5g.helpers import fleet, vehicles_url, wait_until

    nodes = await asyncio.to_thread(nats_cluster, tmp_path / "nats", 3)
    try:
        async with sites([n.url for n in nodes], "A", "B", nats_replicas=3) as (a, b):
            assert a.cluster is not None
            urls = (vehicles_url(a.url), vehicles_url(b.url), vehicles_url(b.url))
            async with fleet(COMM_SPECS, lambda i: (urls[i],)) as vs:
                names = {v.whoami for v in vs}
                t0 = time.monotonic()
                await wait_until(lambda: hear_the_others_active(vs, t0), 10)
                port = a.cluster.nc.connected_url.port
                (victim,) = [n for n in nodes if n.port == port]
                t_kill = time.monotonic()
                victim.kill()
                await asyncio.sleep(3.0)
                assert a.cluster.connected and a.cluster.nc.connected_url.port != port
                for v in vs:
                    for other in names - {v.whoami}:
                        times = [t_kill] + [n.t for n in active_states(v, t_kill) if n.msg.status.whoami == other]
                        gaps = [y - x for x, y in zip(times, times[1:], strict=False)]
                        assert len(times) > 40 and max(gaps) < 0.5, (v.whoami, other, len(times), max(gaps))
                    assert_lan_in_order(v)
    finally:
        for n in nodes:
            n.stop()


async def test_comm_5g_at_a_site_cut_off_from_nats_never_sees_a_stale_state_as_fresh(nats: NatsServer) -> None:
    """The real comm_5g: FH16 at site A, XC90 and S90 at site B, which reaches NATS through a proxy that is
    then cut.  From the LAN recordings: once the cut is known, no vehicle's LAN gets a state of a vehicle
    across the cut marked active (B's vehicles still hear the others, inactive; A's hears B's go inactive,
    then no more of them once B is silent); when the proxy is
    back every LAN hears the others active again; and on every LAN no update comes twice, no epoch goes back
    and no globalSequence goes back within an epoch."""
    from tests.services.comm_5g.helpers import fleet, vehicles_url, wait_until

    proxy = await TcpProxy(nats.port).start()
    try:
        async with sites([nats.url], "A") as (a,), sites([proxy.url], "B") as (b,):
            urls = (vehicles_url(a.url), vehicles_url(b.url), vehicles_url(b.url))
            async with fleet(COMM_SPECS, lambda i: (urls[i],)) as vs:
                names = {v.whoami for v in vs}
                t0 = time.monotonic()
                await wait_until(lambda: hear_the_others_active(vs, t0), 5)
                t_cut = time.monotonic()
                await proxy.cut()
                # known at B at once (its own epoch, every vehicle inactive); at A once B's statuses are stale
                await wait_until(lambda: b.cluster_info()["cutOff"], 2)
                await asyncio.sleep(1.0)
                t_known = time.monotonic()
                await asyncio.sleep(1.0)
                for v in vs:
                    across = {"FH16"} if v.whoami != "FH16" else {"XC90", "S90"}
                    fresh = {n.msg.status.whoami for n in active_states(v, t_known)} & across
                    assert not fresh, f"{v.whoami}'s LAN got {fresh} as active across the cut"
                    if v.whoami != "FH16":  # B's own updates still list every vehicle, all inactive
                        heard = {n.msg.status.whoami for n in v.lan.neighbours(t_known)}
                        assert heard == names - {v.whoami}, f"{v.whoami}'s LAN heard only {heard} while cut off"
                await proxy.restore()
                t_back = time.monotonic()
                took = await wait_until(lambda: hear_the_others_active(vs, t_back), 5)
                print(f"comm_5g: cut {1000 * (t_known - t_cut):.0f} ms before checking; all active {took:.2f} s after")
                for v in vs:
                    assert_lan_in_order(v)
    finally:
        await proxy.close()

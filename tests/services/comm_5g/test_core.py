"""comm_5g's protocol core against Hermes' hub, both sans-I/O, joined by hand: no sockets, a clock of our own.

Each test carries bytes between a :class:`Comm5GCore` and a real :class:`Hub` (the two ends of the Hermes
protocol), so every decision of the link is checked without a network and without waiting.
"""

from __future__ import annotations

from typing import Any

import pytest

from odvd import TimeStamp, default_message_set, iter_frames
from services.comm_5g.config import Comm5GConfig
from services.comm_5g.core import Comm5GCore, Output
from services.common.geometry import Intersection
from services.common.hermes_protocol import CLOSE_DUPLICATE
from services.hermes.hub import Client, Hub
from tests.support.hermes import RecordingTransport
from tests.support.require import REPO

MS = default_message_set()
INTERSECTION = Intersection.load(REPO / "scenarios" / "astazero-intersection.yaml")
ID_LINK = MS.id_of("cic.LinkStatus")
ID_NEIGHBOUR = MS.id_of("cic.NeighbourState")


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def ts(self) -> TimeStamp:
        return TimeStamp.from_float(1.8e9 + self.t)

    def us(self) -> int:
        return int((1.8e9 + self.t) * 1e6)


def config(whoami: str, urls: tuple[str, ...] = ("ws://hermes/v1/vehicles",), **kw: Any) -> Comm5GConfig:
    base: dict[str, Any] = dict(
        cid=120,
        sender_stamp=4,
        hermes_urls=urls,
        whoami=whoami,
        vehicle_type="car",
        automation="autonomous",
        length=4.6,
        intersection=INTERSECTION,
        path_name="south_north",
    )
    base.update(kw)
    return Comm5GConfig(**base)


class Rig:
    """One Hub and the cores of some vehicles, each link a Client of the hub."""

    def __init__(self) -> None:
        self.clock = Clock()
        self.tr = RecordingTransport()
        self.hub = Hub(self.tr, mono=lambda: self.clock.t, wall_us=self.clock.us, server_epoch=7)
        self.clients: dict[tuple[int, int], Client] = {}
        self.offset_us: dict[int, int] = {}  # a vehicle's clock minus Hermes' (µs)

    def ts_of(self, core: Comm5GCore) -> TimeStamp:
        return TimeStamp.from_micros(self.clock.us() + self.offset_us.get(id(core), 0))

    def add(self, core: Comm5GCore) -> None:
        core.start(self.clock.t, self.clock.ts())

    def connect(self, core: Comm5GCore, i: int = 0) -> Output:
        """Open link i: its Subscribe to the hub, the hub's answer back to the core."""
        c = Client("vehicle", peer=f"{core.config.whoami}#{i}")
        self.clients[(id(core), i)] = c
        self.hub.connect(c)
        core.link_connecting(i, self.clock.t)
        self.hub.on_message(c, core.link_open(i, self.clock.t))
        return self.deliver(core, i)

    def deliver(self, core: Comm5GCore, i: int = 0) -> Output:
        """Everything the hub sent this link so far, to the core."""
        c = self.clients[(id(core), i)]
        out = Output()
        for client, msg in list(self.tr.sent):
            if client is c:
                assert isinstance(msg, bytes)
                out.extend(core.on_message(i, msg, self.clock.t, self.ts_of(core)))
        self.tr.sent[:] = [(cl, m) for cl, m in self.tr.sent if cl is not c]
        return out

    def send_status(self, core: Comm5GCore) -> int:
        got = core.tick(self.clock.t, self.ts_of(core).to_micros())
        assert got is not None
        frame, links = got
        for i in links:
            self.hub.on_message(self.clients[(id(core), i)], frame)
        return len(links)

    def closed(self, core: Comm5GCore, i: int = 0) -> int | None:
        c = self.clients[(id(core), i)]
        codes = [code for cl, code, _ in self.tr.closed if cl is c]
        return codes[-1] if codes else None


def with_position(core: Comm5GCore, clock: Clock) -> None:
    lat, lon = INTERSECTION.wgs84_at("south_north", -150.0)
    core.on_position(0, lat, lon, clock.us(), clock.t)
    core.on_speed(1, 10.0, clock.t)


def link_status(out: Output) -> list[Any]:
    return [MS.unpack(e) for e in out.lan if e.data_type == ID_LINK]


def test_subscribe_ack_then_updates_make_the_link_active() -> None:
    rig = Rig()
    core = Comm5GCore(config("XC90"), message_set=MS, link_session=5)
    rig.add(core)
    core.next_sequence = 17  # a previous subscription's count
    out = rig.connect(core)
    info = core.links[0]
    assert info.state == "subscribed" and info.node_id == 1 and info.server_epoch == 7
    assert core.next_sequence == 0  # a new subscription of the vehicle: localSequence starts again
    # subscribed, but no update yet: not active, and the LAN is told so at once, with the nodeId Hermes gave
    assert [(ls.status, ls.nodeId, ls.subscriptionError) for ls in link_status(out)] == [(0, 1, "")]
    with_position(core, rig.clock)
    assert rig.send_status(core) == 1
    rig.clock.t += 0.05
    rig.hub.tick()
    out = rig.deliver(core)
    assert core.active_links(rig.clock.t) == 1
    assert [ls.status for ls in link_status(out)] == [1]
    assert core.rtt.count == 1 and abs(core.rtt.latest_ms - 50.0) < 1e-6  # its own status came back
    assert core.counters(rig.clock.t)["updates_replayed"] == 1


def test_the_other_vehicles_are_replayed_and_not_the_own_one() -> None:
    rig = Rig()
    a = Comm5GCore(config("XC90"), message_set=MS)
    b = Comm5GCore(config("S90", path_name="west_east"), message_set=MS)
    for core in (a, b):
        rig.add(core)
        rig.connect(core)
        with_position(core, rig.clock)
        rig.send_status(core)
    rig.hub.tick()
    out = rig.deliver(a)
    ns = [MS.unpack(e) for e in out.lan if e.data_type == ID_NEIGHBOUR]
    assert [n.status.whoami for n in ns] == ["S90"] and ns[0].nodeId == 2


def test_a_refused_duplicate_whoami_is_counted_and_retries_within_a_second() -> None:
    rig = Rig()
    first = Comm5GCore(config("XC90"), message_set=MS, link_session=1)
    twin = Comm5GCore(config("XC90"), message_set=MS, link_session=2)  # another vehicle claiming the name
    for core in (first, twin):
        rig.add(core)
    rig.connect(first)
    out = rig.connect(twin)
    assert out.close  # Hermes refused: close once it has
    assert rig.closed(twin) == CLOSE_DUPLICATE
    delay, down = twin.link_down(0, rig.clock.t, rig.clock.ts(), close_code=CLOSE_DUPLICATE)
    assert 0 < delay <= 1.0
    # the LAN learns at once that no link is subscribed, and why
    [ls] = link_status(down)
    assert ls.status == 0 and ls.nodeId == 0 and ls.subscriptionError.startswith("rejected (4409): ")
    c = twin.counters(rig.clock.t)
    assert c["rejected_duplicate"] == 1 and c["rejected"] == 1
    assert "rejected (4409)" in twin.links[0].last_error
    assert twin.links[0].close_codes == {CLOSE_DUPLICATE: 1} and twin.links[0].state == "backoff"


def test_a_second_link_of_the_same_vehicle_joins_its_subscription() -> None:
    rig = Rig()
    core = Comm5GCore(config("XC90", urls=("ws://a/v1/vehicles", "ws://b/v1/vehicles")), message_set=MS)
    rig.add(core)
    rig.connect(core, 0)
    with_position(core, rig.clock)
    rig.send_status(core)
    seq = core.next_sequence
    rig.connect(core, 1)
    assert [li.state for li in core.links] == ["subscribed", "subscribed"]
    assert core.next_sequence == seq  # another link up: the count goes on
    assert rig.send_status(core) == 2  # the same status on both links
    assert rig.hub.counters["dropped_redundant_copy"] == 1


def test_silence_and_a_late_ack_drop_the_link() -> None:
    rig = Rig()
    core = Comm5GCore(config("XC90"), message_set=MS)
    rig.add(core)
    rig.connect(core)
    rig.clock.t += core.config.silence_timeout_s + 0.01
    assert core.poll(rig.clock.t, rig.clock.ts()).abort == [0]
    assert core.links[0].counters["silence_aborts"] == 1
    assert core.poll(rig.clock.t, rig.clock.ts()).abort == []  # once per silence
    # a link whose SubscribeAck never comes
    core.link_down(0, rig.clock.t, rig.clock.ts(), close_code=1006)
    core.link_connecting(0, rig.clock.t)
    core.link_open(0, rig.clock.t)
    rig.clock.t += core.config.connect_timeout_s + 0.01
    assert core.poll(rig.clock.t, rig.clock.ts()).abort == [0]
    assert core.links[0].last_error == "no SubscribeAck in time"


def test_without_an_active_link_the_inactive_status_repeats() -> None:
    rig = Rig()
    core = Comm5GCore(config("XC90"), message_set=MS)
    assert [MS.unpack(e).status for e in core.start(rig.clock.t, rig.clock.ts()).lan] == [0]
    sent = []
    for _ in range(40):  # 1 s in 25 ms polls
        rig.clock.t += 0.025
        sent += link_status(core.poll(rig.clock.t, rig.clock.ts()))
    assert all(ls.status == 0 for ls in sent)
    assert 9 <= len(sent) <= 11  # every inactive_period_s (0.1 s)
    assert [MS.unpack(e).status for e in core.stop(rig.clock.t, rig.clock.ts()).lan] == [0]


def test_bad_lan_inputs_are_counted_not_raised() -> None:
    core = Comm5GCore(config("XC90"), message_set=MS)
    core.on_position(0, float("nan"), 11.0, 0, 0.0)
    core.on_speed(1, float("inf"), 0.0)
    core.on_position(7, 57.7, 11.9, 0, 0.0)  # another sender than gnss_id: ignored
    assert core.counters(0.0)["dropped_bad_input"] == 2
    assert not core.builder.has_position


def test_a_hostile_message_is_dropped_and_counted() -> None:
    rig = Rig()
    core = Comm5GCore(config("XC90"), message_set=MS)
    rig.add(core)
    rig.connect(core)
    out = core.on_message(0, b"\x0d\xa4\xff\xff\x00junk", rig.clock.t, rig.clock.ts())
    assert out.lan == [] and core.counters(rig.clock.t)["dropped_malformed"] == 1
    out = core.on_message(0, "text", rig.clock.t, rig.clock.ts())
    assert core.counters(rig.clock.t)["dropped_malformed"] == 2 and core.links[0].state == "subscribed"
    assert list(iter_frames(b"")) == []


def test_clock_offsets_are_estimated_and_neighbour_times_put_on_the_own_clock() -> None:
    """Two vehicles whose clocks are 40 ms ahead of and 30 ms behind Hermes': each estimates its offset from
    its round trips (here the network is instant, so exactly), and the other's fix time reaches its LAN on its
    own clock."""
    rig = Rig()
    a = Comm5GCore(config("XC90"), message_set=MS)
    b = Comm5GCore(config("S90", path_name="west_east"), message_set=MS)
    rig.offset_us = {id(a): 40_000, id(b): -30_000}
    for core in (a, b):
        rig.add(core)
        rig.connect(core)
    for _ in range(5):
        for core in (a, b):
            lat, lon = INTERSECTION.wgs84_at(core.builder.fixed_path or "", -150.0)
            core.on_position(0, lat, lon, rig.ts_of(core).to_micros(), rig.clock.t)  # a fix stamped now
            core.on_speed(1, 10.0, rig.clock.t)
            rig.send_status(core)
        rig.clock.t += 0.05
        rig.hub.tick()
        out_a = rig.deliver(a)
        rig.deliver(b)
    ea, eb = a.clock.estimate(rig.clock.t), b.clock.estimate(rig.clock.t)
    assert ea.ok and eb.ok
    assert ea.offset_us == pytest.approx(-40_000, abs=2) and eb.offset_us == pytest.approx(30_000, abs=2)
    ls = link_status(out_a)[-1]
    assert ls.clockStatus == 1 and ls.clockOffset == ea.offset_us and ls.clockReason == ""
    ns = [MS.unpack(e) for e in out_a.lan if e.data_type == ID_NEIGHBOUR][-1]
    t_fix_hermes = ns.status.sampleTimestamp - (-30_000)  # S90's fix time on Hermes' clock
    assert ns.clockStatus == 1
    assert ns.sampleTimestamp == pytest.approx(t_fix_hermes + 40_000, abs=5)  # ... and on XC90's clock


def test_a_vehicle_whose_clock_is_unknown_is_replayed_as_uncorrectable() -> None:
    rig = Rig()
    a = Comm5GCore(config("XC90"), message_set=MS)
    b = Comm5GCore(config("S90", path_name="west_east"), message_set=MS)
    for core in (a, b):
        rig.add(core)
        rig.connect(core)
        with_position(core, rig.clock)
    rig.send_status(b)  # S90's first status: no round trip yet, its clock offset unknown
    rig.hub.tick()
    ns = [MS.unpack(e) for e in rig.deliver(a).lan if e.data_type == ID_NEIGHBOUR]
    assert ns and ns[0].status.clockStatus == 0 and ns[0].clockStatus == 0 and ns[0].sampleTimestamp == 0


def test_the_health_line_says_why_each_link_is_down_and_which_url_it_tried() -> None:
    rig = Rig()
    urls = ("ws://a/v1/vehicles", "ws://hermes:8080/v1/vehicles")
    core = Comm5GCore(config("XC90", urls=urls), message_set=MS)
    twin = Comm5GCore(config("XC90"), message_set=MS, link_session=9)
    rig.add(core)
    rig.add(twin)
    assert core.describe_links(rig.clock.t) == (
        "0 of 2 Hermes link(s) active; ws://a/v1/vehicles: idle; ws://hermes:8080/v1/vehicles: idle"
    )
    rig.connect(core, 0)
    assert "ws://a/v1/vehicles: subscribed, waiting for the first TrafficUpdate" in core.describe_links(rig.clock.t)
    rig.clock.t += 0.05
    rig.hub.tick()
    rig.deliver(core, 0)
    core.link_connecting(1, rig.clock.t)
    core.link_connect_failed(1, "OSError: [Errno -2] Name or service not known")
    core.link_down(1, rig.clock.t, rig.clock.ts())
    line = core.describe_links(rig.clock.t)
    assert line.startswith("1 of 2 Hermes link(s) active; ws://hermes:8080/v1/vehicles: OSError: [Errno -2]")
    assert "ws://a/v1" not in line  # the active link is not listed
    # refused by Hermes: the close code and Hermes' reason
    rig.connect(twin)
    twin.link_down(0, rig.clock.t, rig.clock.ts(), close_code=CLOSE_DUPLICATE)
    assert f"ws://hermes/v1/vehicles: rejected ({CLOSE_DUPLICATE}): " in twin.describe_links(rig.clock.t)
    # subscribed but silent
    rig.clock.t += 2.0
    assert "ws://a/v1/vehicles: subscribed, no TrafficUpdate for 2.0 s" in core.describe_links(rig.clock.t)


def test_an_old_error_is_not_the_reason_once_the_link_came_up_again() -> None:
    rig = Rig()
    core = Comm5GCore(config("XC90"), message_set=MS)
    rig.add(core)
    core.link_connecting(0, rig.clock.t)
    core.link_connect_failed(0, "OSError: [Errno 111] Connection refused")
    core.link_down(0, rig.clock.t, rig.clock.ts())
    assert "Connection refused" in core.describe_links(rig.clock.t)
    rig.connect(core)  # subscribed now: the refusal is history
    assert core.links[0].last_error == ""
    _, out = core.link_down(0, rig.clock.t, rig.clock.ts(), close_code=1001)  # Hermes went away
    ls = link_status(out)
    assert core.links[0].last_error == "closed (1001)"
    assert "ws://hermes/v1/vehicles: closed (1001)" in core.describe_links(rig.clock.t)
    assert [m.subscriptionError for m in ls] == ["closed (1001)"]

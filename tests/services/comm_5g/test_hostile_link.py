"""A hostile neighbour costs the other vehicles nothing: real Hermes, real comm_5g, real OD4 LANs on 127.0.0.1.

Four vehicles (FH16, XC90, S90 and EVIL), each with its comm_5g and its LAN (an OD4 session pinned to
127.0.0.1 on this suite's CIDs, recording what comm_5g replays).  XC90's link goes through
:class:`TamperRelay`, a WebSocket server on 127.0.0.1 that stands in for Hermes: it passes the real Hermes'
messages on and changes EVIL's statuses as they should never reach a vehicle (padded to 65,440 bytes, times
no TimeStamp holds, a name that is not UTF-8, a clock status this version does not know, sequences running
backwards), or pads every TrafficUpdate to the frame limit.  A stand-in is what this needs: the subject is
comm_5g facing a hostile Hermes payload (today's Hermes forwards statuses verbatim; a Hermes that re-encodes
them would no longer let a vehicle send these, and comm_5g must hold up all the same).  In the flood case
EVIL itself sends 120 statuses a second to the real Hermes, which relays each one at once.

A bad neighbour: XC90's comm_5g must survive (no reconnect, its link task alive), replay FH16 and S90 at
19 Hz or more, replay every TrafficUpdate, keep saying the link is fine, and count what it dropped.  S90's
LAN, whose link nothing touches, is the control: should this machine be too busy for it to reach 19 Hz,
XC90's LAN must get what the control got (see :class:`Window`).
Updates whose TrafficUpdate cannot be replayed: the neighbours still go out, the drop is counted, and
LinkStatus says 0 (the controllers get no TrafficUpdate) until replayable updates come again.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

import pytest
from websockets.asyncio.client import connect

from odvd import default_message_set
from services.comm_5g.config import automation, vehicle_type
from services.comm_5g.replay import RELAY_BURST, RELAY_RATE_HZ
from services.common.hermes_protocol import subscribe_frame
from tests.support.hermes import plausible_status

from .helpers import (
    ID_UPDATE,
    TamperRelay,
    Vehicle,
    fill_updates,
    fleet,
    hermes,
    link_active,
    link_inactive,
    rewrite_statuses,
    vehicles_url,
    wait_until,
)
from .test_hostile import padded

ms = default_message_set()
#: long enough that one stall of this busy machine's event loop (Hermes' ticks lost) does not take a rate under
#: MIN_RATE_HZ: 19 Hz is the issue's bar for the vehicles left unharmed
WINDOW_S = 6.0
MIN_RATE_HZ = 19.0


def _oversize(st: Any, payload: bytes) -> bytes:
    return padded(payload)


def _time_out_of_range(st: Any, payload: bytes) -> bytes:
    st.sampleTimestamp, st.clockOffset, st.clockStatus = 2**63 - 1, 2**63 - 1, 1
    return ms.encode(st)


def _non_utf8_name(st: Any, payload: bytes) -> bytes:
    return payload.replace(b"EVIL", b"EV\xffL", 1)


def _unknown_clock_status(st: Any, payload: bytes) -> bytes:
    st.clockStatus = 9
    return ms.encode(st)


def _backwards(st: Any, payload: bytes) -> bytes:
    st.localSequence = 10**6 - st.localSequence
    st.localTimestamp = 4 * 10**15 - st.localTimestamp
    return ms.encode(st)


#: mode -> (what the relay does to EVIL's statuses, the counter that must show it, is EVIL still replayed?)
TAMPER: dict[str, tuple[Callable[[Any, bytes], bytes], str | None, bool]] = {
    "oversize": (_oversize, "dropped_unencodable_replay", False),
    "time_out_of_range": (_time_out_of_range, "dropped_unencodable_replay", False),
    "non_utf8_name": (_non_utf8_name, "dropped_malformed", False),
    "unknown_clock_status": (_unknown_clock_status, None, True),
    "backwards_sequence": (_backwards, "dropped_older_neighbour", False),
}

SPECS = [
    ("FH16", "west_east", -220.0),
    ("XC90", "south_north", -235.0),
    ("S90", "north_south", -250.0),
    ("EVIL", "west_east", -300.0),
]


@contextlib.asynccontextmanager
async def flooder(url: str, whoami: str, rate: float) -> AsyncIterator[dict[str, int]]:
    """A vehicle link that sends ``rate`` valid statuses a second (a new localSequence each), on an absolute
    schedule: what a late event loop did not send goes out at once, so the rate holds on a busy machine."""
    stats = {"sent": 0}
    ws = await connect(url, compression=None, proxy=None)
    await ws.send(
        subscribe_frame(
            ms,
            whoami=whoami,
            vehicle_type=vehicle_type("car"),
            automation=automation("autonomous"),
            length=4.6,
            intersection="astazero",
        )
    )
    await ws.recv()  # the SubscribeAck

    async def send() -> None:
        seq = 0
        t0 = time.monotonic()
        while True:
            now_us = time.time_ns() // 1000
            st = plausible_status(whoami, seq, now_us, latitude=57.7, longitude=11.9, speedLongitudinal=0.0)
            await ws.send(ms.frame(st, sender_stamp=0))
            stats["sent"] += 1
            seq += 1
            await asyncio.sleep(max(0.0, t0 + seq / rate - time.monotonic()))

    async def drain() -> None:
        async for _ in ws:
            pass

    tasks = [asyncio.create_task(send()), asyncio.create_task(drain())]
    try:
        yield stats
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await ws.close()


@dataclass
class Window:
    """What XC90's LAN got over WINDOW_S, and what the LAN of S90 (whose link nothing touches) got in the
    same window: the control.  Every comm_5g here shares one event loop with Hermes, so a stall of this busy
    machine costs every LAN alike; the control tells such a stall from harm done to XC90."""

    rates: dict[str, float]  # NeighbourStates per vehicle on XC90's LAN (Hz)
    updates: float  # TrafficUpdates on XC90's LAN (Hz)
    link: list[Any]  # LinkStatus messages on XC90's LAN
    control_rate: float  # FH16's NeighbourStates on S90's LAN (Hz)
    control_inactive: int  # LinkStatus(status=0) on S90's LAN

    @property
    def bar(self) -> float:
        """The rate XC90's LAN must reach: 19 Hz (the issue's bar), or, should this machine be so busy that the
        untouched control fell under it, the control's rate less two frames (the window's edges)."""
        return min(MIN_RATE_HZ, self.control_rate - 2 / WINDOW_S)


async def measure(xc: Vehicle, control: Vehicle, nodes: dict[str, int]) -> Window:
    t0 = time.monotonic()
    await asyncio.sleep(WINDOW_S)
    t1 = time.monotonic()
    lan, ctl = xc.lan, control.lan
    rates = {
        who: sum(1 for s in lan.neighbours(t0) if s.t < t1 and s.env.sender_stamp == node) / (t1 - t0)
        for who, node in nodes.items()
    }
    updates = sum(1 for s in lan.updates(t0) if s.t < t1) / (t1 - t0)
    control_rate = sum(1 for s in ctl.neighbours(t0) if s.t < t1 and s.env.sender_stamp == nodes["FH16"]) / (t1 - t0)
    return Window(
        rates,
        updates,
        [s.msg for s in lan.link_status(t0) if s.t < t1],
        control_rate,
        sum(1 for s in ctl.link_status(t0) if s.t < t1 and s.msg.status == 0),
    )


def check_unharmed(xc: Vehicle, w: Window) -> dict[str, Any]:
    """FH16, S90 and the TrafficUpdates at the bar; LinkStatus says 1 -- never 0 while updates arrive
    (activeLinks > 0: what an update not replayed looks like), and no more often 0 than on the control LAN
    (a stall seen by every comm_5g); no reconnect, no error, the link task alive."""
    assert w.rates["FH16"] >= w.bar and w.rates["S90"] >= w.bar, (w.rates, w.control_rate)
    assert w.updates >= w.bar, (w.updates, w.control_rate)
    inactive = [(m.status, m.activeLinks) for m in w.link if m.status != 1]
    assert len(w.link) >= w.bar * WINDOW_S, len(w.link)
    assert all(a == 0 for _, a in inactive) and len(inactive) <= w.control_inactive + 2, (inactive, w.control_inactive)
    c = xc.comm.counters()
    assert c["reconnects"] == 0 and c["handler_errors"] == 0 and c.get("dropped_unsendable_lan", 0) == 0, c
    assert c["links_connected"] == 1
    task = xc.comm._links[0].task
    assert task is not None and not task.done()  # the link loop runs on: nothing escaped it
    return c


@pytest.mark.parametrize("mode", list(TAMPER))
def test_a_tampered_neighbour_costs_the_others_nothing(run, cids, mode: str) -> None:
    change, counter, evil_replayed = TAMPER[mode]

    async def main() -> None:
        async with hermes() as h:
            relay = await TamperRelay(
                vehicles_url(h.url), rewrite_down=lambda m: rewrite_statuses(m, "EVIL", change)
            ).start()
            try:
                specs = [(who, cid, path, p0) for (who, path, p0), cid in zip(SPECS, cids(4), strict=True)]
                urls: Callable[[int], tuple[str, ...]] = lambda i: (relay.url if i == 1 else vehicles_url(h.url),)  # noqa: E731
                async with fleet(specs, urls) as vs:
                    xc = vs[1]
                    await wait_until(lambda: all(v.comm.links[0].node_id for v in vs), 10)
                    await wait_until(lambda: xc.comm.counters()["clock_status"] == "ok", 10)
                    nodes = {v.whoami: v.comm.links[0].node_id for v in vs}
                    await wait_until(
                        lambda: {s.env.sender_stamp for s in xc.lan.neighbours()} >= {nodes["FH16"], nodes["S90"]}, 5
                    )
                    before = xc.comm.counters().get(counter or "", 0)
                    w = await measure(xc, vs[2], nodes)
                    c = check_unharmed(xc, w)
                    if counter is not None:
                        # every update brings EVIL's status, tampered: one drop each (0.9: the window's edges)
                        dropped = c.get(counter, 0) - before
                        assert dropped >= 0.9 * w.updates * WINDOW_S, (counter, dropped, w.updates * WINDOW_S)
                    if evil_replayed:
                        assert w.rates["EVIL"] >= w.bar, (w.rates, w.control_rate)
                    else:
                        assert w.rates["EVIL"] <= 1.0, w.rates
                    # the untampered vehicles see EVIL as it is
                    fh = vs[0].lan
                    assert any(s.env.sender_stamp == nodes["EVIL"] for s in fh.neighbours())
            finally:
                await relay.close()

    run(main(), 60)


def test_a_flooding_neighbour_costs_the_others_nothing(run, cids) -> None:
    async def main() -> None:
        async with hermes(relay="immediate") as h:
            specs = [(who, cid, path, p0) for (who, path, p0), cid in zip(SPECS[:3], cids(3), strict=True)]
            async with fleet(specs, (vehicles_url(h.url),)) as vs, flooder(vehicles_url(h.url), "EVIL", 120) as fl:
                xc = vs[1]
                await wait_until(lambda: all(v.comm.links[0].node_id for v in vs), 10)
                nodes = {v.whoami: v.comm.links[0].node_id for v in vs}
                await wait_until(lambda: h.hub.vehicles.get("EVIL") is not None, 5)
                nodes["EVIL"] = h.hub.vehicles["EVIL"].node_id
                await wait_until(lambda: any(s.env.sender_stamp == nodes["EVIL"] for s in xc.lan.neighbours()), 5)
                sent0, flood0 = fl["sent"], xc.comm.counters()["dropped_relay_flood"]
                w = await measure(xc, vs[2], nodes)
                c = check_unharmed(xc, w)
                sent = fl["sent"] - sent0
                assert sent >= 120 * WINDOW_S * 0.95, sent  # it did flood
                # its relays are cut to the cap (50/s) plus what the periodic updates bring (20/s)
                assert w.bar <= w.rates["EVIL"] <= RELAY_RATE_HZ + 20 + 5, w.rates
                # and the rest of what it sent is counted (0.9: relays still on their way at the window's edges)
                flood = c["dropped_relay_flood"] - flood0
                assert flood >= 0.9 * (sent - RELAY_RATE_HZ * WINDOW_S - RELAY_BURST), (flood, sent)

    run(main(), 60)


def test_updates_that_cannot_be_replayed_make_link_status_say_so(run, cids) -> None:
    """Every TrafficUpdate padded to the frame limit (a Hermes may send it; comm_5g's replay of it is a few
    bytes over): FH16's and S90's NeighbourStates still reach XC90's LAN at the bar, no TrafficUpdate
    does, each one is counted (dropped_unreplayable_update), and LinkStatus says 0 within the link timeout
    (with activeLinks 1: updates do arrive) -- the controllers are told they are blind.  When the updates
    can be replayed again, LinkStatus says 1 again, on the same connection."""
    tamper = {"on": False}

    def down(message: bytes) -> bytes:
        return fill_updates(message) if tamper["on"] else message

    async def main() -> None:
        async with hermes() as h:
            relay = await TamperRelay(vehicles_url(h.url), rewrite_down=down).start()
            try:
                specs = [(who, cid, path, p0) for (who, path, p0), cid in zip(SPECS[:3], cids(3), strict=True)]
                urls: Callable[[int], tuple[str, ...]] = lambda i: (relay.url if i == 1 else vehicles_url(h.url),)  # noqa: E731
                async with fleet(specs, urls) as vs:
                    xc = vs[1]
                    await wait_until(lambda: all(v.comm.links[0].node_id for v in vs), 10)
                    nodes = {v.whoami: v.comm.links[0].node_id for v in vs}
                    await xc.lan.wait_for(link_active, 10)
                    timeout_s = xc.comm.config.link_timeout_ms / 1e3
                    t_on = time.monotonic()
                    tamper["on"] = True
                    first = await xc.lan.wait_for(link_inactive, 5, since=t_on)
                    assert first.t - t_on <= timeout_s + 0.5, first.t - t_on  # 0.5: a busy machine's slack
                    w = await measure(xc, vs[2], nodes)
                    assert w.rates["FH16"] >= w.bar and w.rates["S90"] >= w.bar, (w.rates, w.control_rate)
                    assert w.updates == 0, w.updates
                    assert len(w.link) >= w.bar * WINDOW_S and all(m.status == 0 for m in w.link), w.link
                    # updates arrive, they are not replayed: activeLinks 1 (0 only if this machine stalled the
                    # loop past the link timeout, and then no more often than the control LAN saw it)
                    stalled = [m for m in w.link if m.activeLinks != 1]
                    assert len(stalled) <= w.control_inactive + 2, (len(stalled), w.control_inactive)
                    c = xc.comm.counters()
                    dropped = c["dropped_unreplayable_update"]
                    assert dropped >= w.bar * WINDOW_S, dropped
                    assert c["lan_active"] == 0, c
                    assert c["reconnects"] == 0 and c["handler_errors"] == 0 and c["dropped_unsendable_lan"] == 0, c
                    task = xc.comm._links[0].task
                    assert task is not None and not task.done()
                    t_off = time.monotonic()
                    tamper["on"] = False
                    back = await xc.lan.wait_for(link_active, 5, since=t_off)
                    await xc.lan.wait_for(lambda s: s.env.data_type == ID_UPDATE, 5, since=t_off)
                    assert back.t - t_off <= 1.0
                    assert xc.comm.counters()["reconnects"] == 0
            finally:
                await relay.close()

    run(main(), 60)

"""comm_5g against the real Hermes on loopback: LAN replay, state RTT, link loss, redundant links, bad frames.

Each vehicle has its own OD4 LAN (a CID of this suite's range, pinned to 127.0.0.1) fed with GNSS and speed
readings of a vehicle moving along a path of the AstaZero intersection; the recorder on the same LAN sees what
comm_5g replays.  Hermes is the project's server (``services.hermes.server.HermesServer``) on an ephemeral
port; a ``LinkEmulator`` sits in between where a test needs delay, stalls or cuts.
"""

from __future__ import annotations

import asyncio
import logging
import math
import statistics
import subprocess
import time

import pytest

from odvd import default_message_set
from services.comm_5g.config import Comm5GConfig
from services.comm_5g.node import Comm5G
from services.hermes.server import HermesServer
from tools.linkemu import LinkEmulator

from .helpers import (
    ID_LINK,
    ID_NEIGHBOUR,
    ID_UPDATE,
    INTERSECTION,
    TamperRelay,
    comm_config,
    fleet,
    hermes,
    hermes_config,
    link_active,
    link_inactive,
    subscribes,
    vehicles_url,
    wait_until,
    without_link_session,
)

ms = default_message_set()
TIMEOUT = 40


def three(cids: list[int]) -> list[tuple[str, int, str, float]]:
    """The paper's vehicles (as many as CIDs given): whoami, LAN CID, path, starting path position."""
    vehicles = [("FH16", "west_east", -220.0), ("XC90", "south_north", -235.0), ("S90", "north_south", -250.0)]
    return [(who, cid, path, p0) for (who, path, p0), cid in zip(vehicles, cids, strict=False)]


# --- what reaches the LAN ---------------------------------------------------------------------------
@pytest.mark.parametrize("relay", ["periodic", "immediate"])
def test_lan_replay_content(run, cids, relay) -> None:
    async def main() -> None:
        async with hermes(relay=relay) as h, fleet(three(cids(3)), (vehicles_url(h.url),)) as vs:
            fh, xc, s90 = vs
            await wait_until(lambda: all(len(v.lan.updates()) >= 1 for v in vs), 5)
            await asyncio.sleep(0.6)  # every vehicle's statuses are in the updates now
            t0 = time.monotonic()
            await asyncio.sleep(0.5)
            node = {v.whoami: v.comm.links[0].node_id for v in vs}
            assert sorted(node.values()) == [1, 2, 3]
            lan = xc.lan
            updates = lan.updates(t0)
            assert len(updates) >= 7  # 20 Hz
            for u in updates:
                assert u.env.sender_stamp == 9  # the comm_5g --id
                assert u.msg.serverEpoch == h.server_epoch and u.msg.connectedNodes == 3
                assert u.msg.vehicleCount == 3 and u.msg.intersection == "astazero"
            gseqs = [u.msg.globalSequence for u in updates]
            assert gseqs == sorted(set(gseqs))
            neigh = lan.neighbours(t0)
            by_stamp: dict[int, list] = {}
            for n in neigh:
                by_stamp.setdefault(n.env.sender_stamp, []).append(n)
            # one NeighbourState per other vehicle per update (immediate: per relayed status, each once),
            # senderStamp = its nodeId; never the own one
            assert set(by_stamp) == {node["FH16"], node["S90"]}
            assert abs(len(by_stamp[node["FH16"]]) - len(updates)) <= 2
            for ns in by_stamp.values():
                seqs = [n.msg.status.localSequence for n in ns]
                assert seqs == sorted(seqs)
                if relay == "immediate":
                    assert len(seqs) == len(set(seqs))  # each status once: the periodic copy is not replayed
            for n in neigh:
                st = n.msg.status
                assert st.whoami != "XC90"
                assert n.msg.nodeId == n.env.sender_stamp == node[st.whoami]
                assert n.msg.serverEpoch == h.server_epoch and n.msg.connectedNodes == 3 and n.msg.active
                assert gseqs[0] - 1 <= n.msg.globalSequence <= gseqs[-1] + 1  # (a relay: the last update before)
                # its sample time on this vehicle's clock (corrected with both clock offsets to Hermes: on one
                # host the clocks are one, so the correction is only the offsets' estimation error, < 2 ms)
                assert n.msg.clockStatus == 1 and st.clockStatus == 1
                assert n.env.sample.to_micros() == n.msg.sampleTimestamp > 0, (
                    f"{st.whoami} seq {st.localSequence} at t={n.t:.3f}: envelope sample {n.env.sample}, "
                    f"corrected {n.msg.sampleTimestamp}, status sampleTimestamp {st.sampleTimestamp}, gseq "
                    f"{n.msg.globalSequence}, epoch {n.msg.serverEpoch}"
                )
                assert abs(n.msg.sampleTimestamp - st.sampleTimestamp) < 2000
            # the content is what the other vehicle's inputs say
            last = by_stamp[node["FH16"]][-1].msg.status
            assert last.vehicleType == 1 and last.automation == 1 and last.length == pytest.approx(4.6)
            assert last.speedLongitudinal == pytest.approx(10.0) and not last.inputsStale
            # valid at its sampleTimestamp: where the vehicle was then (the LAN stamps each fix when it sends it)
            p_then = fh.lan.position_at_wall(last.sampleTimestamp * 1e-6)
            assert last.pathPosition == pytest.approx(p_then, abs=0.1)
            lat, lon = INTERSECTION.wgs84_at("west_east", last.pathPosition)
            assert last.latitude == pytest.approx(lat, abs=1e-6) and last.longitude == pytest.approx(lon, abs=1e-6)
            assert last.proximity == pytest.approx(abs(last.pathPosition), abs=0.05)
            assert last.heading == pytest.approx(math.pi / 2, abs=1e-3)
            assert last.connectionStatus == 1 and last.latency > 0
            s90_last = by_stamp[node["S90"]][-1].msg.status
            assert s90_last.pathPosition < 0 and s90_last.heading == pytest.approx(math.pi, abs=1e-3)
            # LinkStatus at every accepted update
            ls = lan.link_status(t0)
            assert len(ls) >= len(updates) - 1
            assert all(s.env.sender_stamp == 9 and s.msg.status == 1 and s.msg.activeLinks == 1 for s in ls)
            assert ls[-1].msg.connectedNodes == 3 and ls[-1].msg.serverEpoch == h.server_epoch
            assert ls[-1].msg.stateRtt > 0 and 0 < ls[-1].msg.stateRttP50 <= ls[-1].msg.stateRttP99
            c = xc.comm.counters()
            assert c["dropped_malformed"] == 0 and c["dropped_out_of_sequence"] == 0 and c["reconnects"] == 0

    run(main(), TIMEOUT)


def test_stale_inputs_and_controller_state_reach_the_others(run, cids) -> None:
    async def main() -> None:
        async with hermes() as h, fleet(three(cids(2)), (vehicles_url(h.url),), stale_input_ms=300) as vs:
            fh, xc = vs
            await wait_until(lambda: len(xc.lan.neighbours()) > 3, 5)
            assert not xc.lan.neighbours()[-1].msg.status.inputsStale
            # the controller publishes its state: comm_5g takes its mode, and never its (predicted) path position
            assert fh.lan.od4 is not None
            for _ in range(5):
                fh.lan.od4.send(ms.new("cic.ControllerState", pathPosition=-123.5, mode=1, platoonRank=0))
                await asyncio.sleep(0.05)
            seen = await xc.lan.wait_for(lambda s: s.env.data_type == ID_NEIGHBOUR and s.msg.status.controlMode == 1, 2)
            st = seen.msg.status
            assert st.pathPosition == pytest.approx(fh.lan.position_at_wall(st.sampleTimestamp * 1e-6), abs=0.1)
            # the GNSS stops: after the freshness bound, the status is flagged, still sent
            fh.lan.feeding = False
            t_stop = time.monotonic()
            # (since t_stop: a status sent while the link came up, before the first fix, is flagged too)
            seen = await xc.lan.wait_for(
                lambda s: s.env.data_type == ID_NEIGHBOUR and s.msg.status.inputsStale, 2, since=t_stop
            )
            assert 0.3 <= seen.t - t_stop < 0.3 + 0.3
            assert seen.msg.active  # the link is fine; only the inputs are old
            assert fh.comm.counters()["statuses_inputs_stale"] > 0

    run(main(), TIMEOUT)


# --- state RTT --------------------------------------------------------------------------------------
@pytest.mark.parametrize("relay", ["immediate", "periodic"])
def test_state_rtt_follows_the_added_delay(run, cids, relay) -> None:
    async def main() -> None:
        async with hermes(relay=relay) as h, LinkEmulator(target_port=h.port, delay_ms=40) as emu:
            specs = three(cids(2))
            async with fleet(specs, (f"ws://127.0.0.1:{emu.port}/v1/vehicles",)) as vs:
                comm = vs[0].comm

                async def samples(n: int) -> list:
                    start = comm.rtt.count
                    got: list = []
                    while len(got) < n:
                        await asyncio.sleep(0.05)
                        if comm.rtt.latest is not None and comm.rtt.count > start + len(got):
                            got.append(comm.rtt.latest)
                    return got

                await wait_until(lambda: comm.rtt.count > 3, 5)
                s40 = await samples(20)
                emu.set_delay(80)
                await asyncio.sleep(0.4)  # bytes in flight at the old delay
                s80 = await samples(20)
                # (bounds leave room for the scheduling delays of a host that other test suites load)
                for d, ss in ((0.040, s40), (0.080, s80)):
                    rtts = [s.rtt for s in ss]
                    assert min(rtts) >= 2 * d
                    if relay == "immediate":  # no tick wait: 2 x delay + software
                        assert statistics.median(rtts) < 2 * d + 0.020, rtts
                        assert all(s.tick_wait == 0 for s in ss)
                    else:  # 2 x delay + up to one Hermes tick (50 ms)
                        assert statistics.median(rtts) < 2 * d + 0.050 + 0.020, rtts
                        # the tick wait measured from the send includes the uplink: RTT - wait = downlink
                        assert statistics.median(s.rtt - s.tick_wait for s in ss) == pytest.approx(d, abs=0.012)
                if relay == "immediate":  # 40 ms more each way: 80 ms more RTT
                    step = statistics.median(s.rtt for s in s80) - statistics.median(s.rtt for s in s40)
                    assert step == pytest.approx(0.080, abs=0.012)
                # the latest RTT goes in the next status: the other vehicle sees it
                n = vs[1].lan.neighbours()[-1].msg.status
                assert n.whoami == vs[0].whoami and n.latency >= 160.0 * 0.99
                ls = vs[0].lan.link_status()[-1].msg
                assert ls.stateRtt >= 160.0 * 0.99 and ls.stateRttP99 >= ls.stateRttP50 >= 80

    run(main(), TIMEOUT)


# --- link loss --------------------------------------------------------------------------------------
def test_hermes_restart_inactive_meanwhile_and_back_within_2s(run, cids) -> None:
    async def main() -> None:
        h1 = HermesServer(hermes_config())
        await h1.start()
        port, epoch1 = h1.port, h1.server_epoch
        h2 = None
        try:
            async with fleet(three(cids(3)), (vehicles_url(h1.url),)) as vs:
                await wait_until(lambda: all(len(v.lan.neighbours()) > 10 for v in vs), 5)
                t_kill = time.monotonic()
                await h1.close()
                for v in vs:
                    s = await v.lan.wait_for(link_inactive, 1.0, since=t_kill)
                    assert s.t - t_kill <= 0.200, f"{v.whoami}: inactive after {s.t - t_kill:.3f} s"
                await asyncio.sleep(0.3)  # Hermes stays down a while: the LAN keeps hearing "inactive"
                for v in vs:
                    assert len([s for s in v.lan.link_status(t_kill) if s.msg.status == 0]) >= 3
                h2 = HermesServer(hermes_config(port=port))
                await h2.start()
                t_up = time.monotonic()
                assert h2.server_epoch > epoch1

                def back(v) -> bool:
                    others = {x.whoami for x in vs} - {v.whoami}
                    got = {n.msg.status.whoami for n in v.lan.neighbours(t_up) if n.msg.serverEpoch == h2.server_epoch}
                    return got == others

                took = await wait_until(lambda: all(back(v) for v in vs), 3.0)
                assert took <= 2.0, f"back after {took:.2f} s"
                for v in vs:
                    ls = await v.lan.wait_for(link_active, 1, since=t_up)
                    assert ls.msg.serverEpoch == h2.server_epoch, (
                        f"{v.whoami}: active LinkStatus at t_up{ls.t - t_up:+.3f} s with epoch {ls.msg.serverEpoch} "
                        f"(old {epoch1}, new {h2.server_epoch}), globalSequence {ls.msg.globalSequence}, "
                        f"sender {ls.env.sender_stamp}"
                    )
                    first = [n for n in v.lan.neighbours(t_up) if n.msg.serverEpoch == h2.server_epoch][0]
                    assert first.msg.status.localSequence < 10  # the sequence started again at 0
                    assert v.comm.counters()["reconnects"] == 1
                    assert v.comm.next_sequence < 60
                # nothing of the old epoch after the new one
                for v in vs:
                    epochs = [u.msg.serverEpoch for u in v.lan.updates()]
                    assert epochs == sorted(epochs)
        finally:
            if h2 is not None:
                await h2.close()
            await h1.close()

    run(main(), TIMEOUT)


def test_a_stall_gives_inactive_after_the_link_timeout_a_cut_within_200ms_then_recover(run, cids) -> None:
    """A cut (the connection closed) is reported at once; a stall (TCP open, nothing comes) only after the
    link timeout, 400 ms, since on 5G a lost segment holds the stream for one retransmission timeout (200 ms)
    and that is not a dead link."""

    async def main() -> None:
        async with hermes() as h, LinkEmulator(target_port=h.port) as emu:
            url = f"ws://127.0.0.1:{emu.port}/v1/vehicles"
            async with fleet(three(cids(2)), (url,), silence_timeout_s=1.0) as vs:
                lan = vs[0].lan
                await wait_until(lambda: len(lan.updates()) > 5, 5)
                # a stall: the TCP stays open, the updates stop
                t0 = time.monotonic()
                emu.stall(0.8)
                s = await lan.wait_for(link_inactive, 1.5, since=t0)
                timeout = Comm5GConfig.link_timeout_ms / 1e3
                assert timeout - 0.05 <= s.t - t0 <= timeout + 0.150, s.t - t0  # the last update came <= 50 ms before
                ls = await lan.wait_for(link_active, 2.0, since=t0 + 0.8)
                assert ls.t - t0 < 0.8 + 0.3
                assert vs[0].comm.counters()["reconnects"] == 0  # a short stall: the same connection
                # a cut: connections reset, refused for a while
                await asyncio.sleep(0.3)
                t1 = time.monotonic()
                emu.cut(refuse_for=0.5)
                s = await lan.wait_for(link_inactive, 1.0, since=t1)
                assert s.t - t1 <= 0.200, s.t - t1
                await lan.wait_for(link_active, 3.0, since=t1 + 0.5)
                assert vs[0].comm.counters()["reconnects"] == 1
                # a long stall: the silent connection is dropped and made again
                t2 = time.monotonic()
                emu.stall(1.5)
                await lan.wait_for(link_inactive, 1.0, since=t2)
                await lan.wait_for(link_active, 5.0, since=t2 + 1.5)
                c = vs[0].comm.counters()
                assert c["silence_aborts"] >= 1 and c["reconnects"] >= 2
                gseqs = [(u.msg.serverEpoch, u.msg.globalSequence) for u in lan.updates()]
                assert gseqs == sorted(set(gseqs))  # nothing twice, nothing out of order

    run(main(), TIMEOUT)


# --- redundant links ----------------------------------------------------------------------------------
def test_two_links_of_different_delay_to_two_edge_servers(run, cids) -> None:
    """Both links stay connected; no update reaches the LAN twice or out of order; when the followed server
    goes away, the other one takes over."""

    async def main() -> None:
        async with (
            hermes() as ha,
            hermes() as hb,
            LinkEmulator(target_port=ha.port, delay_ms=5) as ea,
            LinkEmulator(target_port=hb.port, delay_ms=40, jitter_ms=10) as eb,
        ):
            urls = (f"ws://127.0.0.1:{ea.port}/v1/vehicles", f"ws://127.0.0.1:{eb.port}/v1/vehicles")
            async with fleet(three(cids(3)), urls, failover_after_s=0.5) as vs:
                await wait_until(lambda: all(v.comm.active_links() == 2 for v in vs), 5)
                await asyncio.sleep(1.5)
                for v in vs:
                    assert [li.state for li in v.comm.links] == ["subscribed", "subscribed"]
                    assert v.lan.link_status()[-1].msg.activeLinks == 2
                emu_of = {ha.server_epoch: ea, hb.server_epoch: eb}
                followed = vs[0].lan.updates()[-1].msg.serverEpoch
                assert all(v.lan.updates()[-1].msg.serverEpoch == followed for v in vs)
                t_cut = time.monotonic()
                emu_of[followed].cut(refuse_for=10)
                await asyncio.sleep(1.5)
                for v in vs:
                    ups = [(u.msg.serverEpoch, u.msg.globalSequence) for u in v.lan.updates()]
                    assert len(ups) == len(set(ups)), "an update reached the LAN twice"
                    for e in {e for e, _ in ups}:
                        seqs = [g for ee, g in ups if ee == e]
                        assert seqs == sorted(seqs), "an update reached the LAN out of order"
                    runs = [e for i, (e, _) in enumerate(ups) if i == 0 or ups[i - 1][0] != e]
                    assert len(runs) <= 3  # (the first to answer,) the larger epoch, the failover: no flapping
                    assert runs[-1] != followed
                    # the failover after ~failover_after: updates again from the other server
                    after = [u for u in v.lan.updates(t_cut) if u.msg.serverEpoch != followed]
                    assert after and after[0].t - t_cut < 0.5 + 0.3
                    # neighbour states never go back for a vehicle, across both servers: one localSequence
                    # per vehicle, the same on both links, not restarted while one link stays up
                    last: dict = {}
                    for n in v.lan.neighbours():
                        key = n.msg.status.whoami
                        seq = n.msg.status.localSequence
                        assert seq >= last.get(key, -1)
                        last[key] = seq
                    c = v.comm.counters()
                    assert c["epoch_changes"] >= 1 and c["dropped_out_of_sequence"] > 0  # the other server's
                    assert v.comm.active_links() == 1

    run(main(), TIMEOUT)


def test_every_link_subscribes_with_the_one_link_session(run, cids) -> None:
    """Both links send the same non-zero linkSession, the one of this comm_5g; another comm_5g has its own."""

    async def main() -> None:
        async with hermes() as h:
            ra = await TamperRelay(vehicles_url(h.url)).start()
            rb = await TamperRelay(vehicles_url(h.url)).start()
            try:
                a, b = cids(2)
                async with (
                    Comm5G(comm_config(a, "XC90", (ra.url, rb.url))) as comm,
                    Comm5G(comm_config(b, "S90", (vehicles_url(h.url),))) as other,
                ):
                    await wait_until(lambda: bool(subscribes(ra.from_client) and subscribes(rb.from_client)), 5)
                    sa, sb = subscribes(ra.from_client)[0], subscribes(rb.from_client)[0]
                    assert sa.linkSession == sb.linkSession == comm.link_session
                    assert 0 < comm.link_session < 2**63 and comm.link_session != other.link_session
                    assert sa.whoami == sb.whoami == "XC90"
            finally:
                await ra.close()
                await rb.close()

    run(main(), TIMEOUT)


@pytest.mark.parametrize("relay", ["periodic", "immediate"])
def test_two_links_to_one_hermes_both_stay_connected(run, cids, relay) -> None:
    """Two links (two modems) to one Hermes: both join the one subscription (same nodeId); with different
    delays, the faster link's copies win and nothing reaches the LAN twice or out of order; one link cut:
    updates keep flowing, no LinkStatus inactive, and the link rejoins (same nodeId, no sequence restart);
    both cut: inactive within 200 ms."""

    async def main() -> None:
        async with (
            hermes(relay=relay) as h,
            LinkEmulator(target_port=h.port, delay_ms=2) as ea,
            LinkEmulator(target_port=h.port, delay_ms=30) as eb,
        ):
            urls = (f"ws://127.0.0.1:{ea.port}/v1/vehicles", f"ws://127.0.0.1:{eb.port}/v1/vehicles")
            async with fleet(three(cids(2)), urls) as vs:
                await wait_until(lambda: all(v.comm.active_links() == 2 for v in vs), 5)
                node = {}
                for v in vs:
                    la, lb = v.comm.links
                    assert la.state == lb.state == "subscribed" and la.node_id == lb.node_id > 0
                    node[v.whoami] = la.node_id
                    assert v.comm.counters()["links_connected"] == 2
                    assert len(h.hub.vehicles[v.whoami].links) == 2  # Hermes' side of it
                    assert v.comm.counters()["rejected_duplicate"] == 0
                assert h.counters["links_joined"] == 2
                await asyncio.sleep(0.5)
                before = {v.whoami: v.comm.counters() for v in vs}
                hb = dict(h.counters)
                await asyncio.sleep(1.0)
                for v in vs:
                    c, b = v.comm.counters(), before[v.whoami]
                    fast_u, slow_u = c["link0_updates"] - b["link0_updates"], c["link1_updates"] - b["link1_updates"]
                    fast_d = c["link0_duplicates"] - b["link0_duplicates"]
                    slow_d = c["link1_duplicates"] - b["link1_duplicates"]
                    assert fast_u >= 12 and slow_u >= 12  # each link gets every update (20 Hz)
                    assert slow_d >= slow_u - 2 and fast_d <= 2, (fast_u, fast_d, slow_u, slow_d)  # fast wins
                    assert c["dropped_out_of_sequence"] == 0 and v.comm.active_links() == 2
                    assert v.lan.link_status()[-1].msg.activeLinks == 2
                # Hermes took one copy of each status and dropped the other link's copy as redundant
                assert h.counters["dropped_redundant_copy"] - hb["dropped_redundant_copy"] >= 2 * 12
                assert h.counters["dropped_out_of_sequence"] == hb["dropped_out_of_sequence"]
                # the fast link cut: the slow one carries on, the LAN never hears "inactive"
                seq_at_cut = {v.whoami: v.comm.next_sequence for v in vs}
                t_cut = time.monotonic()
                ea.cut(refuse_for=0.8)
                await asyncio.sleep(0.6)
                for v in vs:
                    assert not [s for s in v.lan.link_status(t_cut) if s.msg.status == 0]
                    assert len(v.lan.updates(t_cut + 0.1)) >= 6
                    assert v.comm.active_links() == 1 and len(h.hub.vehicles[v.whoami].links) == 1
                # the cut link comes back and rejoins the same subscription
                await wait_until(lambda: all(v.comm.active_links() == 2 for v in vs), 4)
                for v in vs:
                    assert [li.node_id for li in v.comm.links] == [node[v.whoami]] * 2
                    assert v.comm.counters()["reconnects"] == 1
                    assert v.comm.next_sequence > seq_at_cut[v.whoami]  # not restarted
                    assert not [s for s in v.lan.link_status(t_cut) if s.msg.status == 0]
                assert h.counters["links_joined"] == 4
                await asyncio.sleep(0.3)
                for v in vs:
                    ups = [(u.msg.serverEpoch, u.msg.globalSequence) for u in v.lan.updates()]
                    assert ups == sorted(set(ups)), "an update reached the LAN twice or out of order"
                    # the other vehicle's statuses never go back: one localSequence over both links
                    seqs = [n.msg.status.localSequence for n in v.lan.neighbours()]
                    assert seqs == sorted(seqs) and seqs[-1] > 30
                    if relay == "immediate":  # each status once, though both links relay it
                        assert len(seqs) == len(set(seqs))
                        assert v.comm.counters()["dropped_duplicate_relay"] > 0
                    assert {n.msg.nodeId for n in v.lan.neighbours()} == set(node.values()) - {node[v.whoami]}
                # both cut: inactive within 200 ms
                t2 = time.monotonic()
                ea.cut(refuse_for=5)
                eb.cut(refuse_for=5)
                for v in vs:
                    s = await v.lan.wait_for(link_inactive, 1.0, since=t2)
                    assert s.t - t2 <= 0.200, f"{v.whoami}: inactive after {s.t - t2:.3f} s"

    run(main(), TIMEOUT)


def test_a_hermes_that_refuses_the_second_link_leaves_it_a_standby(run, cids, caplog) -> None:
    """A Hermes that refuses a second link of the vehicle (4409: here the real one, with the linkSession
    taken out of the Subscribe on the way, as an older Hermes treats every second link): that link stays a
    standby, logged once, and takes over when the other one is cut."""
    caplog.set_level(logging.WARNING, logger="services.comm_5g")

    async def main() -> None:
        async with hermes() as h:
            relays = [await TamperRelay(vehicles_url(h.url), without_link_session).start() for _ in range(2)]
            try:
                async with (
                    LinkEmulator(target_port=relays[0].port, delay_ms=2) as ea,
                    LinkEmulator(target_port=relays[1].port, delay_ms=2) as eb,
                ):
                    emus = (ea, eb)
                    urls = tuple(f"ws://127.0.0.1:{e.port}/v1/vehicles" for e in emus)
                    async with fleet(three(cids(2)), urls) as vs:
                        await wait_until(lambda: all(v.comm.counters()["rejected_duplicate"] >= 1 for v in vs), 5)
                        await asyncio.sleep(1.0)
                        primary = {}
                        for v in vs:
                            assert v.comm.active_links() == 1
                            states = [li.state for li in v.comm.links]
                            assert states.count("subscribed") == 1
                            primary[v.whoami] = states.index("subscribed")
                        t_cut = time.monotonic()
                        for i in set(primary.values()):
                            emus[i].cut(refuse_for=10)
                        for v in vs:
                            down = await v.lan.wait_for(link_inactive, 1.0, since=t_cut)
                            assert down.t - t_cut <= 0.2
                            up = await v.lan.wait_for(link_active, 2.5, since=down.t)
                            assert up.t - t_cut < 1.0 + 0.5  # the standby retries at least every second
                            if len(set(primary.values())) == 1:
                                assert v.comm.links[1 - primary[v.whoami]].state == "subscribed"
                            ups = [u.msg.globalSequence for u in v.lan.updates()]
                            assert ups == sorted(set(ups))
                        for v in vs:
                            logged = [
                                r for r in caplog.records if "standby" in r.getMessage() and v.whoami in r.getMessage()
                            ]
                            assert 1 <= len(logged) <= 2  # once per link that was refused
            finally:
                for r in relays:
                    await r.close()

    run(main(), TIMEOUT)


# --- hostile input from the server ----------------------------------------------------------------------
def test_malformed_frames_from_the_server_are_counted_and_dropped(run, cids) -> None:
    async def main() -> None:
        async with hermes(relay="immediate") as h:
            relay = await TamperRelay(vehicles_url(h.url)).start()
            try:
                async with fleet(three(cids(2)), (relay.url,)) as vs:
                    xc = vs[1]
                    await wait_until(lambda: len(xc.lan.neighbours()) > 5, 5)
                    good_status = ms.frame(ms.new("cic.VehicleStatus", whoami="FAKE", localSequence=1), sender_stamp=77)
                    update = ms.frame(
                        ms.new("cic.TrafficUpdate", serverEpoch=h.server_epoch, globalSequence=10**9, vehicleCount=1)
                    )
                    bad = [
                        b"",  # empty
                        b"\x00\x01\x02garbage",  # no OD4 header
                        b"\x0d\xa4\xff\xff\x00",  # a length longer than the message
                        b"\x0d\xa4\x03\x00\x00\xff\xff\xff",  # an Envelope that is not one
                        good_status[:-3],  # cut short
                        ms.frame(ms.new("cic.TrafficUpdate"))[:7] + b"\x01" + good_status,  # broken update + status
                        "a text message",
                        bytes(range(256)) * 4,
                    ]
                    t0 = time.monotonic()
                    before = xc.comm.counters()
                    for m in bad:
                        await relay.inject(m)
                    # an unknown type is dropped too, but not as malformed
                    await relay.inject(ms.frame(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=3.0)))
                    await asyncio.sleep(0.5)
                    c = xc.comm.counters()
                    assert c["dropped_malformed"] - before["dropped_malformed"] >= len(bad) - 1
                    assert c["dropped_unexpected"] - before["dropped_unexpected"] == 1
                    assert c["reconnects"] == 0 and xc.comm.active_links() == 1  # the link stays up
                    assert len(xc.lan.updates(t0 + 0.2)) >= 5  # and valid traffic keeps flowing
                    for n in xc.lan.neighbours(t0):
                        assert n.msg.status.whoami == "FH16"  # nothing of the injected content replayed
                    # a well-formed update with a sequence number no Hermes could have reached: refused, else
                    # every real update after it would be "out of sequence"
                    t1 = time.monotonic()
                    await relay.inject(update + good_status)
                    await asyncio.sleep(0.3)
                    c = xc.comm.counters()
                    assert c["dropped_implausible"] == 1 and c["dropped_out_of_sequence"] == 0
                    assert len(xc.lan.updates(t1 + 0.1)) >= 3
                    assert all(u.msg.globalSequence < 10**9 for u in xc.lan.updates())
            finally:
                await relay.close()

    run(main(), TIMEOUT)


def test_oversize_message_closes_and_the_link_comes_back(run, cids) -> None:
    async def main() -> None:
        async with hermes() as h:
            relay = await TamperRelay(vehicles_url(h.url)).start()
            try:
                comm_kw = dict(max_message_size=4096)
                async with fleet(three(cids(1)), (relay.url,), **comm_kw) as vs:
                    v = vs[0]
                    await wait_until(lambda: v.comm.active_links() == 1, 5)
                    t0 = time.monotonic()
                    await relay.inject(b"\x0d\xa4" + b"\x00" * 10000)
                    await v.lan.wait_for(link_inactive, 1.0, since=t0)
                    await v.lan.wait_for(link_active, 3.0, since=t0)
                    assert v.comm.links[0].close_codes.get(1009) == 1  # "message too big", then a new link
                    assert v.comm.counters()["reconnects"] == 1
            finally:
                await relay.close()

    run(main(), TIMEOUT)


def test_bad_token_is_refused_and_retried(run, cid, tmp_path) -> None:
    auth = tmp_path / "auth.yaml"
    auth.write_text("tokens:\n  - {token: s3cret-xc90, role: vehicle, whoami: XC90}\n")

    async def main() -> None:
        async with hermes(auth_file=str(auth)) as h:
            comm = Comm5G(comm_config(cid, "XC90", (vehicles_url(h.url),), token="wrong"))
            async with comm:
                await wait_until(lambda: comm.counters()["rejected_auth"] >= 2, 3)
                assert comm.links[0].last_close_code == 4401 and comm.active_links() == 0

    run(main(), TIMEOUT)


def test_type_ids() -> None:
    assert (ID_NEIGHBOUR, ID_UPDATE, ID_LINK) == (7404, 7403, 7405)


def test_wss_with_a_private_ca(run, cids, tmp_path) -> None:
    """Hermes over TLS: comm_5g verifies it with the given CA file, and refuses it without."""
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            str(key),
            "-out",
            str(cert),
            "-days",
            "2",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=IP:127.0.0.1,DNS:localhost",
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )

    async def main() -> None:
        async with hermes(tls_cert=str(cert), tls_key=str(key)) as h:
            assert h.url.startswith("wss://")
            a, b = cids(2)
            async with fleet([("XC90", a, "south_north", -235.0)], (vehicles_url(h.url),), tls_ca=str(cert)) as vs:
                await vs[0].lan.wait_for(link_active, 5)
            comm = Comm5G(comm_config(b, "S90", (vehicles_url(h.url),)))  # the system CAs do not know it
            async with comm:
                await wait_until(lambda: comm.links[0].counters["connect_failures"] >= 1, 5)
                assert "certificate" in comm.links[0].last_error.lower() and comm.active_links() == 0

    run(main(), TIMEOUT)


# --- one time base ----------------------------------------------------------------------------------
def test_the_status_hermes_gets_is_one_snapshot_at_the_fix_time(run, cid) -> None:
    """The controller publishes its own path position, predicted to its step time; if comm_5g sent that with
    the fix's sampleTimestamp, every receiver that predicts from sampleTimestamp would see the vehicle v * dt
    ahead (the bias the paper's crossing showed: +0.85 m at 10 m/s).  The status must hold the fix's own
    path position, valid at the fix time."""
    from odvd import TimeStamp
    from odvd.session import OD4Session

    async def main() -> None:
        async with hermes() as h, OD4Session(cid, mcast_if="127.0.0.1") as lan:
            cfg = comm_config(cid, "XC90", (vehicles_url(h.url),), path_name="south_north", controller_id=3)
            async with Comm5G(cfg):
                fix_p, v = -100.0, 10.0
                for _ in range(40):
                    fix_ts = TimeStamp.now()
                    lat, lon = INTERSECTION.wgs84_at("south_north", fix_p)
                    geo = ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=lat, longitude=lon)
                    lan.send(geo, sender_stamp=0, sample=fix_ts)
                    lan.send(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=v), sender_stamp=1)
                    # the controller's estimate, 40 ms after the fix
                    lan.send(
                        ms.new("cic.ControllerState", pathPosition=fix_p + v * 0.04, mode=1, path="south_north"),
                        sender_stamp=3,
                    )
                    await asyncio.sleep(0.05)
                    got = h.hub.vehicles.get("XC90")
                    if got is not None and got.msg is not None and got.msg.controlMode == 1:
                        break
                st = h.hub.vehicles["XC90"].msg
                assert st is not None and st.controlMode == 1
                assert st.pathPosition == pytest.approx(fix_p, abs=0.02)  # the fix's, not the estimate
                lat, lon = st.latitude, st.longitude
                assert INTERSECTION.path_position("south_north", lat, lon) == pytest.approx(st.pathPosition, abs=0.02)

    run(main(), timeout=TIMEOUT)

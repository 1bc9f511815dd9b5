"""The controller service on a real OD4 session (loopback, CIDs 140-159).

Each test runs a real :class:`ControllerNode` on its own OD4 session and a :class:`LanStandIn` on another
session of the same CID: the stand-in plays gnss_proxy, can_proxy and comm_5g by publishing their messages
(GNSS fix/heading/speed, CAN speed, ``cic.NeighbourState``, ``cic.LinkStatus``, ``cic.TrafficUpdate``) and
records what the controller publishes.  That is a stand-in for the other services, not a mock of the
controller: every datagram goes through the kernel's multicast loopback.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import time
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest

from odvd import Envelope, TimeStamp, encode_frame
from odvd.session import OD4Session
from services.common.geometry import Intersection
from services.controller import law
from services.controller.law import LawConfig
from services.controller.node import ControllerNode
from services.controller.safety import Mode
from tests.services.controller.lan import INTERSECTION_FILE, LanStandIn, Vehicle, paper_vehicles

ID = 7  # the controller's senderStamp
STALE_MS = 300.0  # the default
FREQ = 50.0
PERIOD_MS = 1000.0 / FREQ
SLACK_MS = 150.0  # scheduling of the controller's tick on a loaded 2-core machine


def sent(r: Any) -> float:
    """When the controller sent it (its envelope's sent time: the receiver's own scheduling left out)."""
    return float(r.env.sent.to_float())


INTER = Intersection.load(INTERSECTION_FILE)


def f32(x: float) -> float:
    return float(np.float32(x))


@contextlib.asynccontextmanager
async def controller(
    cid: int,
    *,
    own: Vehicle | None = None,
    neighbours: dict[str, Vehicle] | None = None,
    **node_kw: Any,
) -> AsyncIterator[tuple[ControllerNode, LanStandIn]]:
    """A started controller and a started stand-in for its LAN neighbours (default: the paper's scenario)."""
    p_own, p_nbs = paper_vehicles()
    own = own or p_own
    nbs = p_nbs if neighbours is None else neighbours
    kw: dict[str, Any] = dict(whoami=own.whoami, path=own.path, length=own.length, freq=FREQ, stale_ms=STALE_MS)
    kw.update(node_kw)
    node = ControllerNode(cid=cid, intersection=INTER, sender_stamp=ID, mcast_if="127.0.0.1", **kw)
    async with OD4Session(cid, mcast_if="127.0.0.1") as od4:
        lan = LanStandIn(od4, INTER, own, nbs)
        await node.start()
        lan.start()
        try:
            yield node, lan
        finally:
            await lan.stop()
            await node.close()
    assert node.tick_errors == 0


async def cooperative(lan: LanStandIn, rank: int | None = None, size: int | None = None) -> Any:
    def ok(m: Any) -> bool:
        return (
            m.mode == Mode.COOPERATIVE
            and (rank is None or m.platoonRank == rank)
            and (size is None or m.platoonSize == size)
        )

    return (await lan.wait_state(ok)).msg


def expected_command(lan: LanStandIn, order: list[str], own_p: float, cfg: LawConfig) -> float:
    """The law's command computed here from what the stand-in published (float32 as on the wire)."""
    vs = {lan.own.whoami: lan.own, **lan.neighbours}
    rank = order.index(lan.own.whoami)
    members = law.NeighbourStates.from_lists(
        [f32(vs[w].p) for w in order],
        [f32(vs[w].v) for w in order],
        [0.0] * len(order),
        [0.0] * len(order),
        [f32(vs[w].length) for w in order],
    )
    return law.step_one(rank, own_p, f32(lan.own.v), members, 0.0, cfg, 2.0, 4.0)


# -- cooperative mode, rank, the law's command and the request's sign --------------------------------------


def test_cooperative_rank_and_law_command(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (node, lan):
            st = await cooperative(lan, rank=1, size=3)
            assert node.core.last is not None and node.core.last.order == ("FH16", "XC90", "S90")
            t0 = time.time()
            await asyncio.sleep(0.2)
            for r in lan.states(t0)[-5:]:
                st = r.msg
                assert r.env.sender_stamp == ID
                assert st.platoonRank == 1 and st.platoonSize == 3 and st.mode == Mode.COOPERATIVE
                # the fix, dead-reckoned with the speed since (for less than stale_ms: no fallback)
                assert -1e-3 <= st.pathPosition - lan.own.p < lan.own.v * STALE_MS / 1000.0
                u = expected_command(lan, ["FH16", "XC90", "S90"], st.pathPosition, LawConfig())
                assert st.acceleration == pytest.approx(u, abs=2e-3)
                # spacing error to FH16: p_k - p_{k-1} + r + h v_k + L_{k-1}
                e = st.pathPosition - f32(-220.0) + 10.0 + 0.8 * f32(9.7) + f32(7.8)
                assert st.spacingError == pytest.approx(e, abs=1e-3)
            reqs = lan.requests(t0)
            assert len(reqs) >= max(3, len(lan.states(t0)) - 1)  # one request per step
            assert all(r.env.sender_stamp == ID for r in reqs)

    run(body())


@pytest.mark.parametrize(
    ("leader_p", "kind"),
    [
        (-228.0, "opendlv.proxy.GroundDecelerationRequest"),
        (-150.0, "opendlv.proxy.GroundAccelerationRequest"),
    ],
)
def test_request_sign(cid: int, run: Any, leader_p: float, kind: str) -> None:
    """u < 0 goes out as a GroundDecelerationRequest (a positive magnitude), u >= 0 as an acceleration one."""

    async def body() -> None:
        own = Vehicle("XC90", "west_east", -235.0, 9.7)
        nbs = {"FH16": Vehicle("FH16", "south_north", leader_p, 10.0, length=7.8, automation=2, node_id=11)}
        async with controller(cid, own=own, neighbours=nbs) as (_node, lan):
            await cooperative(lan, rank=1, size=2)
            t0 = time.time()
            await asyncio.sleep(0.25)
            reqs = [r for r in lan.requests(t0)]
            assert reqs and all(r.env.data_type == lan.od4.messages.id_of(kind) for r in reqs), [
                lan.od4.messages.name_of(r.env.data_type) for r in reqs
            ]
            last_state = lan.states(t0)[-1].msg
            if kind.endswith("DecelerationRequest"):
                mags = [r.msg.groundDeceleration for r in reqs]
                assert all(m > 0 for m in mags)
                assert last_state.acceleration == pytest.approx(-mags[-1], abs=0.05)
                u = expected_command(lan, ["FH16", "XC90"], last_state.pathPosition, LawConfig())
                assert -mags[-1] == pytest.approx(u, abs=2e-2)
            else:
                vals = [r.msg.groundAcceleration for r in reqs]
                assert all(v == 2.0 for v in vals)  # saturated at a_max
                assert last_state.acceleration == 2.0

    run(body())


def test_jerk_limit_and_unlimited_fallback_braking(cid: int, run: Any) -> None:
    """With a jerk limit the command ramps; the fallback brake comes at once (its stop distance needs it)."""

    async def body() -> None:
        own = Vehicle("XC90", "west_east", -235.0, 9.7)
        nbs = {"FH16": Vehicle("FH16", "south_north", -150.0, 10.0, length=7.8, automation=2, node_id=11)}
        j = 10.0
        async with controller(cid, own=own, neighbours=nbs, law=LawConfig(j_max=j)) as (_node, lan):
            await lan.wait_state(lambda m: m.mode == Mode.COOPERATIVE and m.acceleration == 2.0)
            lan.link_status = 0
            fb = await lan.wait_state(lambda m: m.mode == Mode.FALLBACK)
            u_fb = fb.msg.acceleration
            assert u_fb == pytest.approx(-0.5)  # 230 m before the line: the fallback's floor, at once (no ramp)
            lan.link_status = 1
            t_rec = (await lan.wait_state(lambda m: m.mode == Mode.COOPERATIVE, since=fb.t)).t
            await lan.wait_state(lambda m: m.acceleration == 2.0, since=t_rec, timeout=3.0)
            after = lan.states(fb.t)
            coop = [r for r in after if r.msg.mode == Mode.COOPERATIVE]
            us = [r.msg.acceleration for r in coop]
            # per step at most j times the step (which the controller caps at 0.1 s), between consecutive
            # cooperative steps (a loaded machine may slip a fallback in) ...
            pairs = zip(after, after[1:], strict=False)
            steps = [(a.msg, b.msg) for a, b in pairs if a.msg.mode == b.msg.mode == Mode.COOPERATIVE]
            assert steps and all(abs(b.acceleration - a.acceleration) <= j * 0.1 + 1e-4 for a, b in steps)
            assert us[0] <= u_fb + j * 0.1 + 1e-4  # the first cooperative command did not jump to +2
            # ... and on average at most j: the ramp from -0.5 to +2 took (2 + 0.5) / j seconds at least
            top = next(k for k, u in enumerate(us) if u == 2.0)
            assert sent(coop[top]) - sent(fb) >= (2.0 - u_fb) / j * 0.95

    run(body())


def test_before_the_first_fix_only_a_comfortable_stop_is_requested(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (node, lan):
            lan.publish_gnss = False
            t0 = time.time()
            await asyncio.sleep(0.3)
            reqs = lan.requests(t0)
            assert reqs and all(r.env.data_type == 1093 and r.msg.groundDeceleration == 2.5 for r in reqs)
            assert lan.states() == []  # no ControllerState without an own position
            assert node.health() == (True, "idle, rank -1/0: waiting for the own GNSS position")
            lan.publish_gnss = True
            await cooperative(lan, rank=1, size=3)
            assert all(math.isfinite(r.msg.pathPosition) for r in lan.states())

    run(body())


# -- fallback: triggers, response, recovery ------------------------------------------------------------------


def test_neighbour_silence_fallback_and_recovery(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (_node, lan):
            await cooperative(lan, rank=1, size=3)
            t_flag = time.time()
            lan.neighbours["S90"].publish = False
            await asyncio.sleep(0)
            last = lan.last_sent["S90"]
            fb = await lan.wait_state(lambda m: m.mode == Mode.FALLBACK, since=t_flag)
            latency_ms = (sent(fb) - last) * 1000.0
            assert STALE_MS <= latency_ms <= STALE_MS + PERIOD_MS + SLACK_MS, latency_ms
            assert "stale data from S90" in fb.msg.reason and "braking" in fb.msg.reason
            assert fb.msg.platoonSize == 3  # the silent vehicle is still a member
            log_msg = await lan.wait_log("fallback", since=t_flag)
            assert log_msg.msg.level == 4 and "S90" in log_msg.msg.description
            await asyncio.sleep(0.1)
            decels = lan.received["opendlv.proxy.GroundDecelerationRequest"]
            after = [r.msg.groundDeceleration for r in decels if r.t > fb.t]
            # far from the line: the fallback's floor (min_decel), enough to stop long before it
            assert after and all(d == pytest.approx(0.5) for d in after)
            assert not [r for r in lan.received["opendlv.proxy.GroundAccelerationRequest"] if r.t > fb.t + 0.03]
            t_back = time.time()
            lan.neighbours["S90"].publish = True
            back = await lan.wait_state(lambda m: m.mode == Mode.COOPERATIVE, since=t_back)
            assert (sent(back) - t_back) * 1000.0 <= 1000.0 / lan.rate + PERIOD_MS + SLACK_MS
            assert "fresh again" in back.msg.reason and back.msg.platoonRank == 1
            assert (await lan.wait_log("cooperative", since=t_back)).msg.level == 6

    run(body())


def test_link_inactive_fallback_and_recovery(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (_node, lan):
            await cooperative(lan, rank=1)
            t0 = time.time()
            lan.link_status = 0
            fb = await lan.wait_state(lambda m: m.mode == Mode.FALLBACK, since=t0)
            assert (sent(fb) - t0) * 1000.0 <= 1000.0 / lan.rate + PERIOD_MS + SLACK_MS
            assert fb.msg.reason.startswith("link inactive")
            await lan.wait_log("link inactive", since=t0)
            t1 = time.time()
            lan.link_status = 1
            back = await lan.wait_state(lambda m: m.mode == Mode.COOPERATIVE, since=t1)
            assert "fresh again" in back.msg.reason

    run(body())


def test_missing_link_status_fallback(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (_node, lan):
            await cooperative(lan, rank=1)
            t0 = time.time()
            lan.link_status = None
            await asyncio.sleep(0)
            last = lan.last_sent["link"]
            fb = await lan.wait_state(lambda m: m.mode == Mode.FALLBACK, since=t0)
            assert STALE_MS <= (sent(fb) - last) * 1000.0 <= STALE_MS + PERIOD_MS + SLACK_MS
            assert "link status" in fb.msg.reason
            lan.link_status = 1
            await lan.wait_state(lambda m: m.mode == Mode.COOPERATIVE, since=fb.t)

    run(body())


def test_own_gnss_stale_fallback(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (node, lan):
            await cooperative(lan, rank=1)
            t0 = time.time()
            lan.publish_gnss = False
            await asyncio.sleep(0)
            last = lan.last_sent["gnss"]
            fb = await lan.wait_state(lambda m: m.mode == Mode.FALLBACK, since=t0)
            assert STALE_MS <= (sent(fb) - last) * 1000.0 <= STALE_MS + PERIOD_MS + SLACK_MS
            assert "own GNSS position" in fb.msg.reason
            assert node.status()["gnss_age_ms"] > STALE_MS
            lan.publish_gnss = True
            await lan.wait_state(lambda m: m.mode == Mode.COOPERATIVE, since=fb.t)

    run(body())


def test_speed_source_auto_falls_back_to_gnss_speed(cid: int, run: Any) -> None:
    """auto: CAN wheel speed while fresh, else GNSS speed; only with neither is the own speed stale."""

    stale_ms = 600.0  # a starved test machine must not make the other inputs stale meanwhile

    async def body() -> None:
        async with controller(cid, stale_ms=stale_ms) as (node, lan):
            await cooperative(lan, rank=1)
            assert node.status()["speed_source"] == "can"
            t0 = time.time()
            lan.publish_can = False
            await asyncio.sleep((stale_ms + 3 * PERIOD_MS) / 1000.0)
            assert all(r.msg.mode == Mode.COOPERATIVE for r in lan.states(t0))
            assert node.status()["speed_source"] == "gnss" and node.status()["speed_age_ms"] < stale_ms
            lan.publish_gnss = False  # now neither speed is fresh (nor the position)
            fb = await lan.wait_state(lambda m: m.mode == Mode.FALLBACK, since=time.time())
            assert "own" in fb.msg.reason

    run(body())


def test_speed_source_can_stale_fallback(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid, speed_source="can") as (_node, lan):
            await cooperative(lan, rank=1)
            t0 = time.time()
            lan.publish_can = False
            fb = await lan.wait_state(lambda m: m.mode == Mode.FALLBACK, since=t0)
            assert "own speed" in fb.msg.reason

    run(body())


def test_too_close_to_stop_continues(cid: int, run: Any) -> None:
    """Fallback at 15 m/s, 4 m before the entry line: stopping needs far more than b_max, so it continues."""

    async def body() -> None:
        entry = INTER.path("west_east").ca_entry
        own = Vehicle("XC90", "west_east", entry - 4.0, 15.0)
        nbs = {"S90": Vehicle("S90", "north_south", -60.0, 9.8, node_id=13)}
        async with controller(cid, own=own, neighbours=nbs) as (_node, lan):
            await cooperative(lan, rank=0, size=2)
            t0 = time.time()
            lan.link_status = 0
            fc = await lan.wait_state(lambda m: m.mode in (Mode.FALLBACK, Mode.FALLBACK_CONTINUE), since=t0)
            assert fc.msg.mode == Mode.FALLBACK_CONTINUE
            assert "cannot stop before the conflict area" in fc.msg.reason and "continuing" in fc.msg.reason
            log_msg = await lan.wait_log("continuing", since=t0)
            assert log_msg.msg.level == 4
            await asyncio.sleep(0.1)
            after = [r for r in lan.requests(fc.t + 0.001)]
            assert after and all(r.env.data_type == 1092 and r.msg.groundAcceleration == 0.0 for r in after)
            assert all(r.msg.mode == Mode.FALLBACK_CONTINUE for r in lan.states(fc.t))

    run(body())


# -- human-driven vehicle ------------------------------------------------------------------------------------


def test_human_mode_publishes_state_but_no_requests(cid: int, run: Any) -> None:
    async def body() -> None:
        own = Vehicle("FH16", "south_north", -220.0, 10.0, length=7.8, automation=2)
        nbs = {
            "XC90": Vehicle("XC90", "west_east", -235.0, 9.7, node_id=12),
            "S90": Vehicle("S90", "north_south", -250.0, 9.8, node_id=13),
        }
        async with controller(cid, own=own, neighbours=nbs, automation="human") as (_node, lan):
            first = await lan.wait_state(lambda m: m.mode == Mode.PASSIVE)
            st = (await lan.wait_state(lambda m: m.platoonSize == 3, since=first.t)).msg
            assert st.platoonRank == 0 and st.mode == Mode.PASSIVE
            assert -1e-3 <= st.pathPosition - (-220.0) < 10.0 * STALE_MS / 1000.0
            lan.link_status = 0  # a trigger that would make an autonomous vehicle brake
            await asyncio.sleep(0.4)
            assert all(r.msg.mode == Mode.PASSIVE for r in lan.states(first.t))
            assert all(r.msg.acceleration == 0.0 for r in lan.states())
            assert lan.requests() == []  # none at all, not even while waiting for the first fix

    run(body())


# -- neighbour states: sequence, control-side order, leaving, bad input ------------------------------------


def test_out_of_sequence_neighbour_states_dropped(cid: int, run: Any) -> None:
    async def body() -> None:
        p_own, nbs = paper_vehicles()
        s90 = nbs["S90"]
        s90.publish = False  # sent by hand below
        async with controller(cid, neighbours=nbs) as (node, lan):

            async def send(p: float, gseq: int, lseq: int, epoch: int = 1) -> None:
                lan.server_epoch = epoch
                s90.p = p
                s90.local_sequence = lseq
                lan.send_neighbour(s90, time.time(), global_sequence=gseq)
                lan.server_epoch = 1
                await asyncio.sleep(0.03)

            base = node.counters["dropped_out_of_sequence"]
            await send(-250.0, 1000, 1)
            await cooperative(lan, rank=1, size=3)
            assert node.core.neighbours["S90"].p == -250.0
            await send(-200.0, 999, 2)  # older global sequence
            await send(-201.0, 1000, 1)  # the same state again
            assert node.core.neighbours["S90"].p == -250.0
            await send(-249.0, 1000, 2)  # relayed: equal global sequence, newer local sequence
            assert node.core.neighbours["S90"].p == -249.0
            await send(-202.0, 1000, 1)  # relayed, older local sequence
            assert node.core.neighbours["S90"].p == -249.0
            await send(-248.0, 1, 1, epoch=2)  # the server restarted: a new epoch starts over
            assert node.core.neighbours["S90"].p == -248.0
            assert node.counters["dropped_out_of_sequence"] - base == 3
            assert node.counters["dropped_invalid"] == 0

    run(body())


def test_traffic_update_priority_and_forced_order(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (node, lan):
            await cooperative(lan, rank=1, size=3)
            lan.send_traffic_update(priority="XC90")
            await cooperative(lan, rank=0, size=3)
            lan.send_traffic_update(forced="S90, FH16,XC90")
            await cooperative(lan, rank=2, size=3)
            assert node.core.last is not None and node.core.last.order == ("S90", "FH16", "XC90")
            # an out-of-sequence update and one for another intersection change nothing
            lan.od4.send(
                lan.od4.messages.new("cic.TrafficUpdate", globalSequence=1, serverEpoch=1, priorityVehicle="XC90")
            )
            lan.send_traffic_update(priority="XC90", intersection="elsewhere")
            await asyncio.sleep(0.15)
            assert lan.states()[-1].msg.platoonRank == 2
            assert node.counters["traffic_dropped_out_of_sequence"] == 1
            assert node.counters["traffic_other_intersection"] == 1
            lan.send_traffic_update()  # control info withdrawn: by distance again
            await cooperative(lan, rank=1, size=3)

    run(body())


def test_vehicle_that_left_the_conflict_area_leaves_the_platoon(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (node, lan):
            await cooperative(lan, rank=1, size=3)
            fh16 = lan.neighbours["FH16"]
            fh16.p = 5.0  # inside the conflict area, its rear not yet out
            t0 = time.time()
            await asyncio.sleep(0.2)
            assert all(r.msg.platoonSize == 3 and r.msg.platoonRank == 1 for r in lan.states(t0))
            fh16.p = 30.0  # rear (30 - 7.8 m) past the exit line (+7.665 m)
            st = await cooperative(lan, rank=0, size=2)
            assert st.spacingError == 0.0  # first in the platoon now
            assert "FH16" in node.core.platoon.crossed
            assert node.core.last is not None and node.core.last.order == ("XC90", "S90")

    run(body())


def test_bad_inputs_are_counted_not_fatal(cid: int, run: Any) -> None:
    async def body() -> None:
        async with controller(cid) as (node, lan):
            await cooperative(lan, rank=1, size=3)
            od4 = lan.od4
            ms = od4.messages
            now = time.time()
            ts = TimeStamp.from_float(now)
            # garbage datagrams: random bytes, a bad header, a frame cut short, a payload that is no message
            od4.send_frame(os.urandom(64))
            od4.send_frame(b"\x0d\xa4\xff\xff\x00garbage")
            good = encode_frame(ms.envelope(ms.new("cic.LinkStatus", status=1)))
            od4.send_frame(good[: len(good) // 2])
            od4.send_frame(encode_frame(Envelope(7404, b"\xff\xff\xff\xff", ts, TimeStamp(0, 0), ts, 13)))
            od4.send_frame(encode_frame(Envelope(7399, b"\x08\x01", ts, TimeStamp(0, 0), ts, 13)))  # unknown id
            # NaN and absurd values
            s90 = lan.neighbours["S90"]  # keeps publishing valid states meanwhile
            for status in (
                {"pathPosition": math.nan},
                {"speedLongitudinal": math.inf},
                {"whoami": ""},
                {"length": -3.0},
                {"speedLongitudinal": 1e6},
            ):
                s90.local_sequence += 1
                lan.send_neighbour(s90, time.time(), global_sequence=lan.global_sequence + 100, **status)
            od4.send(
                ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=math.nan, longitude=12.78),
                sender_stamp=0,
            )
            od4.send(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=math.nan), sender_stamp=1)
            od4.send(ms.new("opendlv.proxy.GeodeticHeadingReading", northHeading=math.inf), sender_stamp=0)
            await asyncio.sleep(0.1)
            t1 = time.time()
            await asyncio.sleep(0.15)
            c = node.counters
            assert c["dropped_invalid"] == 5
            assert c["dropped_invalid_own"] == 3
            assert c["od4_dropped_malformed"] >= 3
            assert c["od4_callback_errors"] == 0 and c["tick_errors"] == 0
            assert math.isfinite(node.core.neighbours["S90"].p)
            # still publishing, still cooperative on the valid traffic that kept coming
            await lan.wait_state(lambda m: m.mode == Mode.COOPERATIVE and m.platoonRank == 1, since=t1)
            assert all(math.isfinite(r.msg.acceleration) for r in lan.states())
            reqs = lan.requests(t1)
            assert reqs and all(
                math.isfinite(getattr(r.msg, "groundAcceleration", 0.0))
                and math.isfinite(getattr(r.msg, "groundDeceleration", 0.0))
                for r in reqs
            )

    run(body())


@pytest.mark.parametrize(
    ("flag", "reason"),
    [({"active": False}, "S90 (reported inactive)"), ({"inputsStale": True}, "S90 (its own inputs stale)")],
)
def test_member_reported_inactive_or_stale_means_fallback_at_once(
    cid: int, run: Any, flag: dict[str, Any], reason: str
) -> None:
    """A member reported inactive (or with stale inputs of its own) stays a member and triggers the fallback
    at once, not after stale_ms; the others stop before the conflict area."""

    stale_ms = 2000.0  # long, so that "at once" is unmistakable even on a starved machine

    async def body() -> None:
        async with controller(cid, stale_ms=stale_ms) as (_node, lan):
            await cooperative(lan, rank=1, size=3)
            s90 = lan.neighbours["S90"]
            s90.publish = False
            t0 = time.time()
            s90.local_sequence += 1
            lan.send_neighbour(s90, time.time(), global_sequence=lan.global_sequence + 1, **flag)
            fb = await lan.wait_state(lambda m: m.mode == Mode.FALLBACK, since=t0, timeout=1.0)
            assert (sent(fb) - t0) * 1000.0 < stale_ms / 4
            assert reason in fb.msg.reason and fb.msg.platoonSize == 3

    run(body())

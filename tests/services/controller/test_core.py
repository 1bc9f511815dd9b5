"""The controller's pure core (no sockets): the cached-graph law against law.step_one, path matching, dead
reckoning, forgetting a silent member and the state before the first fix.  Time is passed in explicitly."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from odvd import default_message_set
from services.common.geometry import Intersection
from services.controller import law
from services.controller.core import ControllerConfig, ControllerCore, match_path
from services.controller.law import LawConfig
from services.controller.safety import Mode, required_decel
from tests.services.controller.lan import INTERSECTION_FILE

MS = default_message_set()
INTER = Intersection.load(INTERSECTION_FILE)
T0 = 1_800_000_000.0


def neighbour_msg(
    whoami: str,
    path: str,
    p: float,
    v: float,
    t: float,
    *,
    node: int,
    seq: int,
    length: float = 4.6,
    automation: int = 1,
    active: bool = True,
) -> Any:
    lat, lon = INTER.wgs84_at(path, p)
    us = int(t * 1e6)
    return MS.new(
        "cic.NeighbourState",
        status=dict(
            whoami=whoami,
            automation=automation,
            latitude=lat,
            longitude=lon,
            heading=INTER.path(path).heading_at(p) % (2 * math.pi),
            speedLongitudinal=v,
            pathPosition=p,
            length=length,
            localSequence=seq,
            sampleTimestamp=us,
            localTimestamp=us,
        ),
        nodeId=node,
        globalSequence=seq,
        serverEpoch=1,
        active=active,
        sampleTimestamp=us,  # on this vehicle's clock, as comm_5g corrects it
        clockStatus=1,
    )


Own = tuple[str, float, float]  # path, path position, speed


def feed(core: ControllerCore, t: float, own: Own, others: dict[str, Own], seq: int, link: int = 1) -> None:
    path, p, v = own
    lat, lon = INTER.wgs84_at(path, p)
    core.on_heading(INTER.path(path).heading_at(p) % (2 * math.pi), t, t)
    core.on_wgs84(lat, lon, t, t)
    core.on_speed("can", v, t, t)
    core.on_link_status(link, t)
    for k, (w, (op, pp, vv)) in enumerate(sorted(others.items())):
        core.on_neighbour(neighbour_msg(w, op, pp, vv, t, node=10 + k, seq=seq), 10 + k, t, t)


@pytest.mark.parametrize("cfg", [LawConfig(), LawConfig(topology="chain", eps_p=0.5, eps_v=0.2, predict=True)])
def test_cached_graph_command_equals_step_one(cfg: LawConfig) -> None:
    rng = np.random.default_rng(1)
    for trial in range(20):
        n = int(rng.integers(2, 6))
        names = [f"V{i}" for i in range(n)]
        ps = np.sort(rng.uniform(-280, -40, n))[::-1]
        vs = rng.uniform(5, 14, n)
        lens = rng.choice([4.6, 7.8], n)
        own_k = int(rng.integers(0, n))
        own_cfg = ControllerConfig(whoami=names[own_k], path="west_east", length=float(lens[own_k]), law=cfg)
        core = ControllerCore(own_cfg, INTER)
        paths = ["south_north", "north_south"]
        t = T0 + trial
        for k, w in enumerate(names):
            if k == own_k:
                continue
            msg = neighbour_msg(
                w, paths[k % 2], float(ps[k]), float(vs[k]), t - 0.05, node=k + 1, seq=1, length=float(lens[k])
            )
            assert core.on_neighbour(msg, k + 1, t - 0.05, t - 0.05)
        lat, lon = INTER.wgs84_at("west_east", float(ps[own_k]))
        core.on_wgs84(lat, lon, t, t)
        core.on_speed("can", float(vs[own_k]), t, t)
        core.on_link_status(1, t)
        res = core.step(t)
        assert res.mode == Mode.COOPERATIVE and res.order == tuple(names) and res.rank == own_k
        nb = core.neighbours
        members = law.NeighbourStates.from_lists(
            [res.p if w == names[own_k] else nb[w].p for w in names],
            [res.v if w == names[own_k] else nb[w].v for w in names],
            [0.0 if w == names[own_k] else nb[w].a for w in names],
            [t if w == names[own_k] else nb[w].t_valid for w in names],
            [float(x) for x in np.float32(lens)],
        )
        want = law.step_one(own_k, res.p, res.v, members, t, cfg, 2.0, 4.0)
        assert res.u == pytest.approx(want, abs=1e-7)
        if own_k > 0:
            e = law.spacing_errors(members.p, members.v, members.length, cfg)[own_k - 1]
            assert res.spacing_error == pytest.approx(float(e), abs=1e-7)


def test_match_path_uses_heading_on_a_shared_line() -> None:
    e, n = INTER.path("north_south").position_at(-100.0)  # 100 m north of the centre
    m = match_path(INTER, e, n, math.pi)
    assert m is not None and m.name == "north_south" and not m.ambiguous
    m = match_path(INTER, e, n, 0.0)
    assert m is not None and m.name == "south_north" and m.p == pytest.approx(100.0)
    m = match_path(INTER, e, n, None)  # one road, two directions, no heading: cannot tell
    assert m is not None and m.ambiguous
    e, n = INTER.path("west_east").position_at(-50.0)
    m = match_path(INTER, e + 1.0, n + 2.0, None)
    assert m is not None and (m.name, m.ambiguous) == ("west_east", False)
    assert m.p == pytest.approx(-49.0) and m.distance == pytest.approx(2.0)
    m = match_path(INTER, 0.5, 0.5, math.pi / 2)  # at the centre, heading east
    assert m is not None and m.name == "west_east" and not m.ambiguous


def test_own_path_chosen_by_projection_and_heading() -> None:
    core = ControllerCore(ControllerConfig(whoami="S90"), INTER)
    feed(core, T0, ("north_south", -250.0, 9.8), {}, 1)
    assert core.path_name == "north_south"
    res = core.step(T0)
    assert res.p == pytest.approx(-250.0, abs=1e-6) and res.rank == 0


def test_own_path_without_heading_waits_then_uses_the_direction_of_motion() -> None:
    core = ControllerCore(ControllerConfig(whoami="S90"), INTER)
    core.on_link_status(1, T0)
    for k in range(6):  # driving south at 15 m/s, fixes at 10 Hz, no GNSS heading
        t = T0 + 0.1 * k
        lat, lon = INTER.wgs84_at("north_south", -250.0 + 1.5 * k)
        accepted = core.on_wgs84(lat, lon, t, t)
        core.on_speed("can", 15.0, t, t)
        res = core.step(t)
        if k < 2:  # not yet 2 m of motion: the road's two directions cannot be told apart
            assert not accepted and core.path_name is None and res.mode == Mode.IDLE and "waiting" in res.reason
    assert core.path_name == "north_south" and core.counters["waiting_for_path"] == 2
    assert res.p == pytest.approx(-242.5, abs=1e-6)


def test_waiting_for_the_first_fix_requests_a_comfortable_stop() -> None:
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    res = core.step(T0)
    assert res.mode == Mode.IDLE and res.request and res.u == -2.5 and "waiting" in res.reason
    human = ControllerCore(ControllerConfig(whoami="FH16", automation="human"), INTER)
    assert not human.step(T0).request


def test_stale_speed_is_dead_reckoned_with_the_braking_command() -> None:
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east", speed_source="can"), INTER)
    others = {"S90": ("north_south", -250.0, 9.8)}
    feed(core, T0, ("west_east", -235.0, 10.0), others, 1)
    assert core.step(T0).mode == Mode.COOPERATIVE
    t, seq = T0, 1
    lat, lon = INTER.wgs84_at("west_east", -235.0)
    while t < T0 + 1.0:  # GNSS, link and neighbour keep coming; the CAN speed stops
        t += 0.02
        seq += 1
        core.on_wgs84(lat, lon, t, t)
        core.on_link_status(1, t)
        core.on_neighbour(neighbour_msg("S90", "north_south", -250.0, 9.8, t, node=10, seq=seq), 10, t, t)
        res = core.step(t)
    assert res.mode == Mode.FALLBACK and "own speed" in res.reason
    # ~0.7 s of braking since the speed went stale at 0.3 s, at the fallback's floor of 0.5 m/s^2 (226 m
    # before the line a stop needs 0.22 m/s^2)
    assert res.v == pytest.approx(10.0 - 0.5 * 0.7, abs=0.04)


def test_silent_member_is_forgotten_after_forget_s() -> None:
    cfg = ControllerConfig(whoami="XC90", path="west_east", forget_s=2.0)
    core = ControllerCore(cfg, INTER)
    feed(
        core,
        T0,
        ("west_east", -235.0, 9.7),
        {"FH16": ("south_north", -220.0, 10.0), "S90": ("north_south", -250.0, 9.8)},
        1,
    )
    assert core.step(T0).platoon_size == 3
    modes = []
    t, seq = T0, 1
    while t < T0 + 2.5:  # S90 falls silent
        t += 0.05
        seq += 1
        # every vehicle drives on (a track that stood still while the wheels turn is a GNSS fault of its own)
        own = ("west_east", -235.0 + 9.7 * (t - T0), 9.7)
        feed(core, t, own, {"FH16": ("south_north", -220.0 + 10.0 * (t - T0), 10.0)}, seq)
        res = core.step(t)
        modes.append((round(t - T0, 2), res.mode, res.platoon_size))
    stale = [m for m in modes if m[1] == Mode.FALLBACK]
    assert stale and stale[0][0] == pytest.approx(0.35, abs=0.06) and stale[0][2] == 3
    assert modes[-1][1] == Mode.COOPERATIVE and modes[-1][2] == 2
    assert core.counters["forgotten"] == 1 and "S90" not in core.neighbours
    never = ControllerCore(replace(cfg, forget_s=0.0), INTER)
    feed(never, T0, ("west_east", -235.0, 9.7), {"S90": ("north_south", -250.0, 9.8)}, 1)
    feed(never, T0 + 100.0, ("west_east", -235.0, 9.7), {}, 2)
    assert never.step(T0 + 100.0).mode == Mode.FALLBACK


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="whoami"):
        ControllerConfig(whoami="")
    with pytest.raises(ValueError, match="comfort_decel"):
        ControllerConfig(whoami="A", comfort_decel=5.0, b_max=4.0)
    with pytest.raises(ValueError, match="no path"):
        ControllerCore(ControllerConfig(whoami="A", path="nowhere"), INTER)
    with pytest.raises(ValueError, match="stale_ms"):
        ControllerConfig(whoami="A", stale_ms=math.nan)


def test_position_is_dead_reckoned_between_and_after_fixes() -> None:
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    feed(core, T0, ("west_east", -235.0, 10.0), {}, 1)
    assert core.step(T0).p == pytest.approx(-235.0, abs=1e-6)
    t = T0
    for _ in range(10):  # no new fix for 0.2 s, the CAN speed keeps coming
        t += 0.02
        core.on_speed("can", 10.0, t, t)
        res = core.step(t)
    assert res.p == pytest.approx(-233.0, abs=1e-4)
    lat, lon = INTER.wgs84_at("west_east", -230.0)
    core.on_wgs84(lat, lon, t - 0.01, t)  # a fix sampled 10 ms ago, predicted to now
    assert core.step(t).p == pytest.approx(-229.9, abs=1e-4)


def test_a_clock_not_known_to_hermes_sends_the_controller_to_fallback_and_says_why() -> None:
    core = ControllerCore(ControllerConfig(whoami="XC90", path="south_north"), INTER)
    others = {"FH16": ("west_east", -120.0, 10.0)}
    feed(core, T0, ("south_north", -130.0, 10.0), others, 1)
    assert core.step(T0).mode == Mode.COOPERATIVE
    # comm_5g says the own clock's offset to Hermes jumped: the neighbours' times on our clock are in doubt
    core.on_link_status(1, T0 + 0.02, clock_status=3, clock_reason="clock offset to Hermes jumped by +150 ms")
    res = core.step(T0 + 0.02)
    assert res.mode == Mode.FALLBACK and "jumped by +150 ms" in res.reason
    core.on_link_status(1, T0 + 0.04, clock_status=1)
    feed(core, T0 + 0.04, ("south_north", -129.6, 10.0), {"FH16": ("west_east", -119.6, 10.0)}, 2)
    assert core.step(T0 + 0.04).mode == Mode.COOPERATIVE


def test_a_neighbour_whose_time_cannot_be_put_on_the_own_clock_counts_as_stale() -> None:
    core = ControllerCore(ControllerConfig(whoami="XC90", path="south_north"), INTER)
    feed(core, T0, ("south_north", -130.0, 10.0), {"FH16": ("west_east", -120.0, 10.0)}, 1)
    assert core.step(T0).mode == Mode.COOPERATIVE
    msg = neighbour_msg("FH16", "west_east", -119.8, 10.0, T0 + 0.02, node=10, seq=2)
    msg.clockStatus = 0  # FH16's clock offset to Hermes unknown: comm_5g could not correct its time
    msg.sampleTimestamp = 0
    assert core.on_neighbour(msg, 10, T0 + 0.02, T0 + 0.02)
    res = core.step(T0 + 0.02)
    assert res.mode == Mode.FALLBACK and "FH16 (its time not on this vehicle's clock)" in res.reason


def test_the_link_status_median_rtt_widens_only_the_neighbours_staleness_bound() -> None:
    """A 200 ms link: FH16's state arrives ~0.4 s old. With the RTT from cic.LinkStatus that is fresh
    enough (bound 300 + 200 ms); without it (the RTT not measured yet) it is stale."""
    for rtt, want in ((200.0, Mode.COOPERATIVE), (0.0, Mode.FALLBACK)):
        core = ControllerCore(ControllerConfig(whoami="XC90", path="south_north"), INTER)
        feed(core, T0, ("south_north", -130.0, 10.0), {"FH16": ("west_east", -120.0, 10.0)}, 1)
        t = T0 + 0.42
        lat, lon = INTER.wgs84_at("south_north", -125.8)
        core.on_wgs84(lat, lon, t, t)
        core.on_speed("can", 10.0, t, t)
        core.on_link_message(MS.new("cic.LinkStatus", status=1, clockStatus=1, stateRttP50=rtt), t)
        res = core.step(t)
        assert res.mode == want, (rtt, res.reason)
        if want == Mode.FALLBACK:
            assert "stale data from FH16: 420 ms > 300 ms" in res.reason


def test_a_newcomer_whose_time_is_not_on_this_vehicles_clock_does_not_join_until_it_is() -> None:
    core = ControllerCore(ControllerConfig(whoami="XC90", path="south_north"), INTER)
    feed(core, T0, ("south_north", -130.0, 10.0), {"FH16": ("west_east", -120.0, 10.0)}, 1)
    assert core.step(T0).platoon_size == 2
    t = T0 + 0.02
    msg = neighbour_msg("S90", "north_south", -140.0, 10.0, t, node=20, seq=1)
    msg.clockStatus, msg.sampleTimestamp = 0, 0  # its clock offset to Hermes not known yet
    assert core.on_neighbour(msg, 20, t, t)
    feed(core, t, ("south_north", -129.8, 10.0), {"FH16": ("west_east", -119.8, 10.0)}, 2)
    res = core.step(t)
    assert (res.mode, res.platoon_size) == (Mode.COOPERATIVE, 2)  # not a member, so not a stale one
    t += 0.02
    assert core.on_neighbour(neighbour_msg("S90", "north_south", -139.8, 10.0, t, node=20, seq=2), 20, t, t)
    feed(core, t, ("south_north", -129.6, 10.0), {"FH16": ("west_east", -119.6, 10.0)}, 3)
    res = core.step(t)
    assert (res.mode, res.platoon_size) == (Mode.COOPERATIVE, 3)


def test_two_vehicles_at_nearly_the_same_distance_agree_on_the_order_over_a_delayed_link() -> None:
    """XC90 is truly 1 m closer to the centre than S90.  Each hears of the other 0.3 s late (2.7 m at 9 m/s):
    ordered by the own fresh position against the other's as sampled, each would put itself first and both
    would take slot 0.  Seen where the other is now, both agree."""
    t = T0 + 0.3
    ranks = {}
    for me, (my_path, my_p), (other, other_path, other_p) in (
        ("XC90", ("west_east", -100.0), ("S90", "north_south", -101.0)),
        ("S90", ("north_south", -101.0), ("XC90", "west_east", -100.0)),
    ):
        core = ControllerCore(ControllerConfig(whoami=me, path=my_path), INTER)
        lat, lon = INTER.wgs84_at(my_path, my_p)
        core.on_heading(INTER.path(my_path).heading_at(my_p) % (2 * math.pi), t, t)
        core.on_wgs84(lat, lon, t, t)
        core.on_speed("can", 9.0, t, t)
        core.on_link_status(1, t)
        sampled = other_p - 9.0 * 0.3  # where it was 0.3 s ago
        assert core.on_neighbour(neighbour_msg(other, other_path, sampled, 9.0, T0, node=10, seq=1), 10, T0, t)
        res = core.step(t)
        ranks[me] = res.rank
        assert res.order == ("XC90", "S90")
    assert ranks == {"XC90": 0, "S90": 1}


def test_a_follower_does_not_enter_while_its_predecessor_stands_in_the_conflict_area() -> None:
    """FH16 (first in the platoon) has stopped in the middle of the conflict area; XC90, 30 m before the line
    at 10 m/s with fresh data, is cooperative but brakes along the stop profile rather than follow the law."""
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    feed(core, T0, ("west_east", -30.0, 10.0), {"FH16": ("south_north", 0.0, 0.0)}, 1)
    res = core.step(T0)
    assert res.mode == Mode.COOPERATIVE and res.order == ("FH16", "XC90")
    entry = INTER.path("west_east").ca_entry
    assert res.u == pytest.approx(-required_decel(10.0, entry + 30.0 - 1.0), abs=1e-6)
    assert core.counters["guard_engaged"] == 1
    # FH16 drives out: the guard lets go
    t = T0 + 0.02
    feed(core, t, ("west_east", -29.8, 10.0), {"FH16": ("south_north", 30.0, 10.0)}, 2)
    assert core.step(t).u > -0.5


def test_a_vehicle_with_a_human_driven_follower_close_behind_clears_the_conflict_area_first() -> None:
    """The truck (human-driven, last in the platoon) will reach the conflict area in about 2 s; XC90 ahead
    of it has 22 m to clear at 8 m/s: it accelerates, whatever the law says, since the truck will not wait."""
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    truck = ("south_north", -30.0, 12.0)
    feed(core, T0, ("west_east", -10.0, 8.0), {"FH16": truck}, 1)
    core.on_neighbour(neighbour_msg("FH16", *truck, T0, node=10, seq=2, length=7.8, automation=2), 10, T0, T0)
    res = core.step(T0)
    assert res.mode == Mode.COOPERATIVE and res.order == ("XC90", "FH16")
    assert res.u == pytest.approx(2.0)  # a_max
    assert core.counters["rear_clearance_steps"] == 1


def test_a_vehicle_that_cannot_stay_ahead_of_a_human_driven_follower_lets_it_pass_first() -> None:
    """The truck (human-driven, behind XC90 in the platoon) reaches the conflict area in about 3 s at
    12 m/s; XC90, 40 m before its entry at 8 m/s, would need more than a_max to be out by then, and it can
    still stop: it lets the truck pass, waiting for it as for a predecessor, then goes on once it is out."""
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    truck = ("south_north", -45.0, 12.0)
    feed(core, T0, ("west_east", -40.0, 8.0), {"FH16": truck}, 1)
    core.on_neighbour(neighbour_msg("FH16", *truck, T0, node=10, seq=2, length=7.8, automation=2), 10, T0, T0)
    res = core.step(T0)
    assert res.mode == Mode.COOPERATIVE and res.order == ("XC90", "FH16")
    assert core.counters["yielded"] == 1 and core.counters["rear_clearance_steps"] == 0
    assert res.u < 0.0  # held back for the truck, not pushed ahead of it
    assert core.counters["guard_engaged"] == 1
    # the truck has left the conflict area: no longer yielding, the guard lets go
    t = T0 + 0.02
    gone = ("south_north", 40.0, 12.0)
    feed(core, t, ("west_east", -39.84, 8.0), {"FH16": gone}, 3)
    core.on_neighbour(neighbour_msg("FH16", *gone, t, node=10, seq=3, length=7.8, automation=2), 10, t, t)
    res = core.step(t)
    assert core.counters["yielded"] == 1 and res.u > -0.5


def test_a_yield_that_falls_behind_its_stop_profile_still_stops_before_the_conflict_area() -> None:
    """Monte Carlo seed 1, 200 ms, 5 %, run 171.  S90, 22.6 m before its entry at 8.3 m/s, cannot stay ahead
    of the truck (human-driven, behind it in the platoon) and can just stop at comfort_decel (2.47 m/s^2):
    it lets the truck pass.  Its actuator (5 m/s^3 rate limit, 0.3 s lag) falls behind the guard's stop
    profile, and what the stop at the line needs grows to over b_max 1.3 s later, 4.9 m before the entry,
    when the stop before the entry line itself needs 3.2.  The guard brakes at b_max there: S90 stops before
    the entry line, the truck crosses, then S90.  (The guard let go there: S90 crept in at 3.6 m/s, with
    the yield still suppressing the rear clearance, and was inside when the truck arrived.)"""
    core = ControllerCore(ControllerConfig(whoami="S90", path="north_south"), INTER)
    entry = INTER.path("north_south").ca_entry
    exit_ = INTER.path("south_north").ca_exit
    p, v, a, cmd, p_truck = -22.6, 8.3, 0.0, 0.0, -40.0
    dt, tau, rate = 0.02, 0.3, 5.0
    overlap, stopped_at, crossed_at = [], None, None
    for k in range(600):
        t = T0 + k * dt
        feed(core, t, ("north_south", p, v), {}, k + 1)
        truck = neighbour_msg("FH16", "south_north", p_truck, 8.6, t, node=10, seq=k + 1, length=7.8, automation=2)
        core.on_neighbour(truck, 10, t, t)
        res = core.step(t)
        if k == 0:
            assert res.order == ("S90", "FH16") and core.counters["yielded"] == 1
        assert res.u >= -4.0
        cmd += min(max(res.u - cmd, -rate * dt), rate * dt)  # the actuation's rate limit
        a += (cmd - a) * (1.0 - math.exp(-dt / tau))  # the vehicle's lag
        v = max(0.0, v + a * dt)
        p += v * dt
        p_truck += 8.6 * dt
        if v == 0.0 and stopped_at is None:
            stopped_at = p
        if crossed_at is None and p - 4.6 > exit_:
            crossed_at = k * dt
        if p >= entry and p - 4.6 < exit_ and p_truck >= entry and p_truck - 7.8 < exit_:
            overlap.append(round(k * dt, 2))
    assert overlap == []
    assert stopped_at is not None and entry - 1.5 < stopped_at < entry
    assert crossed_at is not None  # and it goes on once the truck is out


def test_a_member_inside_the_conflict_area_out_of_the_platoon_order_holds_the_vehicle_back() -> None:
    """XC90 is first in its platoon, but S90, behind it in that order, is already in the conflict area (its
    own order put it first): XC90, 30 m before its line, brakes for it as for a predecessor.  (S90 passed it
    by far more than the reorder margin, which would also swap the two: the margin is raised here so that
    the guard alone is under test; it is the last line while two orders disagree within the margin.)"""
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    core.platoon.reorder_margin_m = 1e6
    far = ("north_south", -60.0, 10.0)
    feed(core, T0, ("west_east", -30.0, 10.0), {"S90": far}, 1)
    core.on_neighbour(neighbour_msg("S90", *far, T0, node=10, seq=2), 10, T0, T0)
    res = core.step(T0)
    assert res.order == ("XC90", "S90") and core.counters["guard_engaged"] == 0
    # the order is frozen while the membership is; S90's next state puts it inside
    t = T0 + 0.02
    inside = ("north_south", -2.0, 3.0)
    feed(core, t, ("west_east", -29.8, 10.0), {"S90": inside}, 3)
    core.on_neighbour(neighbour_msg("S90", *inside, t, node=10, seq=4), 10, t, t)
    res = core.step(t)
    assert res.mode == Mode.COOPERATIVE and res.order == ("XC90", "S90")
    entry = INTER.path("west_east").ca_entry
    assert res.u == pytest.approx(-required_decel(10.0, entry + 29.8 - 1.0), abs=1e-6)
    assert core.counters["guard_engaged"] == 1


def test_a_member_that_passed_the_vehicle_takes_its_slot_and_is_waited_for() -> None:
    """The same start with the default reorder margin: S90 is 28 m past XC90, so XC90's order puts S90 first
    (as S90's own does), and XC90 waits for it as for its predecessor."""
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    far = ("north_south", -60.0, 10.0)
    feed(core, T0, ("west_east", -30.0, 10.0), {"S90": far}, 1)
    core.on_neighbour(neighbour_msg("S90", *far, T0, node=10, seq=2), 10, T0, T0)
    assert core.step(T0).order == ("XC90", "S90")
    t = T0 + 0.02
    inside = ("north_south", -2.0, 3.0)
    feed(core, t, ("west_east", -29.8, 10.0), {"S90": inside}, 3)
    core.on_neighbour(neighbour_msg("S90", *inside, t, node=10, seq=4), 10, t, t)
    res = core.step(t)
    assert res.mode == Mode.COOPERATIVE and res.order == ("S90", "XC90") and res.rank == 1
    assert res.u < 0.0 and core.counters["guard_steps"] == 1


def test_a_vehicle_that_could_stop_only_near_b_max_does_not_yield_but_clears_first() -> None:
    """As above, but XC90 is 22 m before its line at 10 m/s: stopping needs 3.7 m/s^2, under b_max (4) but
    over comfort_decel (2.5).  Braking that hard takes the jerk limit and the actuator's lag a few tenths of
    a second to reach, and a yield that does not stop in time leaves XC90 slowed down at the entry with the
    truck arriving: it does the most it can to clear first instead (a_max)."""
    core = ControllerCore(ControllerConfig(whoami="XC90", path="west_east"), INTER)
    truck = ("south_north", -35.0, 12.0)
    feed(core, T0, ("west_east", -22.0, 10.0), {"FH16": truck}, 1)
    core.on_neighbour(neighbour_msg("FH16", *truck, T0, node=10, seq=2, length=7.8, automation=2), 10, T0, T0)
    res = core.step(T0)
    entry = INTER.path("west_east").ca_entry
    assert 2.5 < required_decel(10.0, entry + 22.0 - 1.0) < 4.0
    assert res.mode == Mode.COOPERATIVE and res.order == ("XC90", "FH16")
    assert core.counters["yielded"] == 0 and core.counters["rear_clearance_steps"] == 1
    assert res.u == pytest.approx(2.0)  # a_max


def test_a_fresh_but_frozen_gnss_track_is_not_believed_the_controller_dead_reckons_and_falls_back() -> None:
    """What the real opendlv-device-gps-nmea sends when the receiver loses its fix: the same position again
    and again, each with the fresh time it read the bytes (then a made-up one at the end of the path).  The
    controller must see that the track stopped while the wheels turn, drop those fixes, keep its own estimate
    moving, and fall back, naming why."""
    cfg = ControllerConfig(whoami="XC90", path="west_east")
    core = ControllerCore(cfg, INTER)
    others = {"FH16": ("south_north", -220.0, 10.0), "S90": ("north_south", -250.0, 9.8)}
    t, seq = T0, 0
    while t < T0 + 3.0:  # cooperating, every vehicle on its track
        seq += 1
        dt = t - T0
        feed(
            core,
            t,
            ("west_east", -235.0 + 9.7 * dt, 9.7),
            {w: (pa, p + v * dt, v) for w, (pa, p, v) in others.items()},
            seq,
        )
        res = core.step(t)
        t += 0.1
    assert res.mode == Mode.COOPERATIVE and core.counters["dropped_disagrees_odometry"] == 0
    frozen_p = -235.0 + 9.7 * (t - 0.1 - T0)
    modes = []
    while t < T0 + 5.0:  # the GNSS track freezes at its last position, with fresh times
        seq += 1
        dt = t - T0
        feed(core, t, ("west_east", frozen_p, 9.7), {w: (pa, p + v * dt, v) for w, (pa, p, v) in others.items()}, seq)
        res = core.step(t)
        modes.append((round(dt, 1), res.mode))
        t += 0.1
    first = next(m for m in modes if m[1] == Mode.FALLBACK)
    assert first[0] <= 4.0  # named within a second of the freeze
    assert "disagrees with the wheel speed" in core.reason
    assert core.counters["dropped_disagrees_odometry"] > 5
    truth = -235.0 + 9.7 * (t - 0.1 - T0)
    assert abs(res.p - frozen_p) > 10.0 and abs(res.p - truth) < 12.0  # its estimate went on, not frozen
    # a made-up position far away (the u-blox form's 0 N, 1.67 E) is dropped as well
    assert not core.on_wgs84(0.0, 1.6665, t, t) and core.path_name == "west_east"

"""Every transition of the fallback state machine (pure level)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from services.controller.safety import (
    Mode,
    SafetyConfig,
    SafetyInputs,
    SafetyState,
    SafetySupervisor,
    conflict_area_guard,
    rear_clearance,
    required_decel,
    safety_step,
)

CFG = SafetyConfig(stale_ms=300.0, comfort_decel=2.5, b_max=4.0, stop_margin_m=1.0)
ENTRY = -7.665


def inp(**kw: object) -> SafetyInputs:
    base: dict[str, object] = dict(now=0.0, p=-100.0, v=10.0, ca_entry=ENTRY, in_zone=True, member_ages_ms={"B": 50.0})
    base.update(kw)
    return SafetyInputs(**base)  # type: ignore[arg-type]


def go(mode: Mode, **kw: object):  # type: ignore[no-untyped-def]
    return safety_step(SafetyState(mode=mode), inp(**kw), CFG)


def test_mode_numbers_on_the_wire() -> None:
    assert [int(m) for m in Mode] == [0, 1, 2, 3, 4, 5]
    assert (Mode.IDLE, Mode.COOPERATIVE, Mode.FALLBACK, Mode.FALLBACK_CONTINUE, Mode.PASSIVE, Mode.CROSSED) == (
        0,
        1,
        2,
        3,
        4,
        5,
    )


def test_required_decel() -> None:
    assert required_decel(10.0, 25.0) == pytest.approx(2.0)  # 100 / 50
    assert required_decel(0.0, -1.0) == 0.0
    assert math.isinf(required_decel(5.0, 0.0))


def test_idle_to_cooperative_and_back() -> None:
    st, d = go(Mode.IDLE)
    assert d.mode == Mode.COOPERATIVE and d.u_override is None
    assert d.event is not None and d.event.from_mode == Mode.IDLE and d.event.to_mode == Mode.COOPERATIVE
    assert d.event.reason
    st, d = safety_step(st, inp(in_zone=False), CFG)
    assert d.mode == Mode.IDLE and d.event is not None and "outside" in d.event.reason
    # no event without a change
    _, d = go(Mode.IDLE, in_zone=False)
    assert d.mode == Mode.IDLE and d.event is None


def test_stale_data_triggers_fallback_braking() -> None:
    # 100 m to the line less 1 m margin: needs 100 / (2 * 91.335) = 0.55 m/s^2 -> brakes 1.5 times that
    _, d = go(Mode.COOPERATIVE, member_ages_ms={"B": 50.0, "C": 301.0})
    assert d.mode == Mode.FALLBACK
    assert d.required_decel == pytest.approx(100.0 / (2 * (ENTRY + 100.0 - 1.0)))
    assert d.u_override == pytest.approx(-1.5 * d.required_decel)
    # far from the line: at least min_decel
    _, d = go(Mode.COOPERATIVE, p=-250.0, member_ages_ms={"C": 301.0})
    assert d.required_decel < 0.3 and d.u_override == pytest.approx(-0.5)
    assert d.event is not None and "C" in d.event.reason and "301" in d.event.reason
    # exactly stale_ms is still fresh
    _, d = go(Mode.COOPERATIVE, member_ages_ms={"B": 300.0})
    assert d.mode == Mode.COOPERATIVE


def test_link_inactive_triggers_fallback_and_brakes_harder_when_needed() -> None:
    # 20 m before the line at 10 m/s: needs 100 / (2 * 11.335) = 4.41 > b_max 4 -> continue
    _, d = go(Mode.COOPERATIVE, p=-20.0, link_active=False)
    assert d.mode == Mode.FALLBACK_CONTINUE and d.u_override == 0.0
    assert d.event is not None and "link inactive" in d.event.reason and "continuing" in d.event.reason
    # 25 m before: needs 100 / (2 * 16.335) = 3.06, within b_max -> brakes with b_max (1.5 x 3.06 = 4.6 > 4)
    _, d = go(Mode.COOPERATIVE, p=-25.0, link_active=False)
    assert d.mode == Mode.FALLBACK and d.u_override == pytest.approx(-4.0)
    # 40 m before: needs 1.55 -> 2.33, the stop comes a third of the distance before the line
    _, d = go(Mode.COOPERATIVE, p=-40.0, link_active=False)
    assert d.u_override == pytest.approx(-1.5 * 100.0 / (2 * (40.0 + ENTRY - 1.0)))


def test_front_past_the_line_continues() -> None:
    _, d = go(Mode.COOPERATIVE, p=-7.0, member_ages_ms={"B": 1000.0})
    assert d.mode == Mode.FALLBACK_CONTINUE and math.isinf(d.required_decel)
    assert d.event is not None and "past the entry line" in d.event.reason


def test_fallback_switches_to_continue_when_it_can_no_longer_stop() -> None:
    _, d = go(Mode.FALLBACK, p=-15.0, v=10.0, member_ages_ms={"B": 400.0})  # needs 7.4 m/s^2
    assert d.mode == Mode.FALLBACK_CONTINUE and d.event is not None


def test_fallback_continue_stays_while_stale() -> None:
    _, d = go(Mode.FALLBACK_CONTINUE, p=-100.0, member_ages_ms={"B": 400.0})
    assert d.mode == Mode.FALLBACK_CONTINUE and d.event is None and d.u_override == 0.0


@pytest.mark.parametrize("mode", [Mode.FALLBACK, Mode.FALLBACK_CONTINUE])
def test_recovery_when_fresh(mode: Mode) -> None:
    _, d = go(mode)
    assert d.mode == Mode.COOPERATIVE and d.u_override is None
    assert d.event is not None and "fresh" in d.event.reason


def test_recovery_hold_time() -> None:
    cfg = replace(CFG, recover_after_ms=200.0)
    st = SafetyState(mode=Mode.FALLBACK)
    st, d = safety_step(st, inp(now=1.0), cfg)
    assert d.mode == Mode.FALLBACK  # fresh for 0 ms
    st, d = safety_step(st, inp(now=1.1), cfg)
    assert d.mode == Mode.FALLBACK
    st, d = safety_step(st, inp(now=1.15, member_ages_ms={"B": 500.0}), cfg)  # stale again: restart
    st, d = safety_step(st, inp(now=1.2), cfg)
    st, d = safety_step(st, inp(now=1.35), cfg)
    assert d.mode == Mode.FALLBACK
    st, d = safety_step(st, inp(now=1.4), cfg)
    assert d.mode == Mode.COOPERATIVE


def test_human_is_passive_and_never_falls_back() -> None:
    _, d = go(Mode.IDLE, human=True)
    assert d.mode == Mode.PASSIVE and d.u_override is None and d.event is not None
    _, d = go(Mode.PASSIVE, human=True, link_active=False, member_ages_ms={"B": 5000.0})
    assert d.mode == Mode.PASSIVE and d.event is None


@pytest.mark.parametrize("mode", [Mode.COOPERATIVE, Mode.FALLBACK, Mode.FALLBACK_CONTINUE, Mode.PASSIVE])
def test_crossed_then_idle(mode: Mode) -> None:
    st, d = go(mode, p=20.0, crossed=True)
    assert d.mode == Mode.CROSSED and d.event is not None and "exit" in d.event.reason
    st, d = safety_step(st, inp(p=200.0, crossed=True), CFG)
    assert d.mode == Mode.CROSSED and d.event is None
    st, d = safety_step(st, inp(p=320.0, crossed=True, in_zone=False), CFG)
    assert d.mode == Mode.IDLE and d.event is not None


def test_supervisor_wrapper() -> None:
    sup = SafetySupervisor(CFG)
    assert sup.mode == Mode.IDLE
    events = [sup.step(inp(now=t, member_ages_ms={"B": age})).event for t, age in [(0, 10), (1, 999), (2, 10)]]
    assert [(e.from_mode, e.to_mode) for e in events if e] == [
        (Mode.IDLE, Mode.COOPERATIVE),
        (Mode.COOPERATIVE, Mode.FALLBACK),
        (Mode.FALLBACK, Mode.COOPERATIVE),
    ]
    with pytest.raises(ValueError):
        SafetyConfig(stale_ms=0)


def test_a_neighbours_state_may_be_one_link_delay_older_than_an_own_input() -> None:
    # 200 ms median state RTT: a neighbour's state arrives ~200 ms old, so its bound is 300 + 200 ms
    _, d = go(Mode.COOPERATIVE, member_ages_ms={}, link_ages_ms={"B": 480.0}, link_delay_ms=200.0)
    assert d.mode == Mode.COOPERATIVE
    _, d = go(Mode.COOPERATIVE, member_ages_ms={}, link_ages_ms={"B": 501.0}, link_delay_ms=200.0)
    assert d.mode == Mode.FALLBACK and d.event is not None and "B: 501 ms > 500 ms" in d.event.reason
    # the own inputs keep stale_ms: the link's delay says nothing about the own GNSS
    _, d = go(Mode.COOPERATIVE, member_ages_ms={"own GNSS position": 350.0}, link_delay_ms=200.0)
    assert d.mode == Mode.FALLBACK and d.event is not None and "own GNSS position: 350 ms > 300 ms" in d.event.reason
    # not measured yet (0) or garbage (NaN, negative): no allowance
    for unknown in (0.0, math.nan, -50.0):
        _, d = go(Mode.COOPERATIVE, member_ages_ms={}, link_ages_ms={"B": 350.0}, link_delay_ms=unknown)
        assert d.mode == Mode.FALLBACK, unknown


def test_a_link_slower_than_the_bound_is_a_trigger_of_its_own() -> None:
    _, d = go(Mode.COOPERATIVE, link_ages_ms={"B": 100.0}, link_delay_ms=401.0)
    assert d.mode == Mode.FALLBACK and d.event is not None
    assert "link too slow to cooperate: state RTT 401 ms > 400 ms" in d.event.reason
    _, d = go(Mode.COOPERATIVE, link_ages_ms={"B": 100.0}, link_delay_ms=math.inf)
    assert d.mode == Mode.FALLBACK
    with pytest.raises(ValueError):
        SafetyConfig(max_link_delay_ms=0.0)


def test_the_fallback_always_stops_before_the_line_whatever_its_settings() -> None:
    """Braking with the fallback's command, recomputed at 50 Hz, stops the vehicle before the entry line from
    every start it chose to brake from (the supervisor never promised a stop it cannot make)."""
    for p0 in (-250.0, -120.0, -60.0, -30.0, -22.0):
        for v0 in (6.0, 10.0, 14.0):
            for cfg in (CFG, replace(CFG, stop_factor=1.0, min_decel=0.1), replace(CFG, stop_factor=3.0)):
                st, d = safety_step(SafetyState(mode=Mode.COOPERATIVE), inp(p=p0, v=v0, link_active=False), cfg)
                if d.mode != Mode.FALLBACK:
                    assert d.mode == Mode.FALLBACK_CONTINUE and d.required_decel > cfg.b_max
                    continue
                p, v, dt = p0, v0, 0.02
                while v > 0:
                    st, d = safety_step(st, inp(p=p, v=v, link_active=False), cfg)
                    assert d.mode == Mode.FALLBACK and d.u_override is not None
                    v = max(0.0, v + d.u_override * dt)
                    p += v * dt
                assert p < ENTRY, (p0, v0, cfg)


def test_the_allowance_is_what_the_link_normally_delivers_a_retransmission_included() -> None:
    # 5 % loss over TCP: the median 220 ms, the 99th percentile one retransmission (200 ms) later
    base = dict(member_ages_ms={}, link_delay_ms=220.0, link_delay_p99_ms=430.0)
    _, d = go(Mode.COOPERATIVE, link_ages_ms={"B": 720.0, "link status": 700.0}, **base)
    assert d.mode == Mode.COOPERATIVE
    _, d = go(Mode.COOPERATIVE, link_ages_ms={"B": 100.0, "link status": 740.0}, **base)
    assert d.mode == Mode.FALLBACK and d.event is not None and "link status: 740 ms > 730 ms" in d.event.reason
    # never more than twice max_link_delay_ms, however bad the tail
    _, d = go(
        Mode.COOPERATIVE, link_ages_ms={"B": 1150.0}, member_ages_ms={}, link_delay_ms=220.0, link_delay_p99_ms=5000.0
    )
    assert d.mode == Mode.FALLBACK and d.event is not None and "B: 1150 ms > 1100 ms" in d.event.reason


def test_the_conflict_area_guard_stops_a_vehicle_whose_predecessor_is_still_inside() -> None:
    """A follower at 10 m/s whose predecessor leaves the conflict area only after it would arrive: from where
    a stop needs the guard's deceleration it brakes along the stop profile, stops before the line, waits,
    and drives on once the predecessor has cleared.  With the predecessor out in time it never interferes."""
    cfg = CFG
    assert conflict_area_guard(-200.0, 10.0, ENTRY, 6.0, cfg) is None  # arrives in 19 s, it clears in 6
    assert conflict_area_guard(-60.0, 10.0, ENTRY, 2.0, cfg) is None  # arrives in 5.1 s, it clears in 2
    assert conflict_area_guard(-60.0, 10.0, ENTRY, 0.0, cfg) is None  # cleared
    assert conflict_area_guard(-9.0, 10.0, ENTRY, 6.0, cfg) is None  # too late to stop before the line
    assert conflict_area_guard(-200.0, 10.0, ENTRY, 30.0, cfg) is None  # 19 s away: the law's job yet
    # a little early (arrives in 4.7 s, it clears in 5): at the stop line at 5.1 s, a gentle constant deceleration
    gentle = conflict_area_guard(-55.0, 10.0, ENTRY, 5.0, cfg)
    assert gentle == pytest.approx(2 * ((55.0 + ENTRY - 1) - 10.0 * 5.1) / 5.1**2) and -0.4 < gentle < 0
    # a little late at the current speed (at the stop line in 4.2 s, it clears in 4): the law may not speed up
    # beyond arriving there at 4.1 s (a creeping vehicle let go would overshoot into the area)
    late = conflict_area_guard(-51.0, 10.0, ENTRY, 4.0, cfg)
    assert late == pytest.approx(2 * ((51.0 + ENTRY - 1) - 10.0 * 4.1) / 4.1**2) and 0 < late < 0.3
    # far too early (it clears in 30 s): that deceleration would stop it first, so the stop before the line
    assert conflict_area_guard(-30.0, 10.0, ENTRY, 30.0, cfg) == pytest.approx(-required_decel(10.0, 30.0 + ENTRY - 1))
    # waiting at the line: creep forward to arrive as it clears
    creep = conflict_area_guard(-9.0, 0.0, ENTRY, 3.0, cfg)
    assert creep == pytest.approx(2 * (9.0 + ENTRY - 1) / 3.1**2)
    # past the stop line, the predecessor still inside: wait (or stop) before the entry line
    assert conflict_area_guard(ENTRY - 0.5, 0.0, ENTRY, 3.0, cfg) == 0.0
    assert conflict_area_guard(ENTRY - 0.5, 0.5, ENTRY, 3.0, cfg) == pytest.approx(-required_decel(0.5, 0.5))
    # a predecessor that stops before clearing: keep able to stop (an envelope), the stop profile once on it
    envelope = conflict_area_guard(-200.0, 10.0, ENTRY, math.inf, cfg)
    assert envelope is not None and envelope > 10.0
    assert conflict_area_guard(-30.0, 10.0, ENTRY, math.inf, cfg) == pytest.approx(-required_decel(10.0, 21.335))
    assert conflict_area_guard(-9.0, 0.0, ENTRY, math.inf, cfg) == pytest.approx(2.0 * math.sqrt(2 * 1.5 * 0.335))
    p, v, t, dt = -80.0, 10.0, 0.0, 0.02
    clears_at, entered_at, v_min = 14.0, None, v
    while t < 20.0:
        cap = conflict_area_guard(p, v, ENTRY, max(clears_at - t, 0.0), cfg)
        u = 1.0 if cap is None else min(1.0, cap)  # a law that wants to go on at +1 m/s^2
        assert cap is None or cap >= -cfg.b_max
        v = min(max(0.0, v + u * dt), 12.0)
        p += v * dt
        t += dt
        v_min = min(v_min, v)
        if entered_at is None and p > ENTRY:
            entered_at = t
    assert v_min < 0.5 and entered_at is not None and clears_at < entered_at < clears_at + 1.0


def test_the_guard_brakes_at_b_max_while_that_still_stops_before_the_entry_line() -> None:
    """Behind its stop profile (the actuator's lag): 4.9 m before the entry line at 5.6 m/s, the stop at the
    stop line needs 4.01 m/s^2, over b_max, but the stop before the entry line itself only 3.2.  The guard
    brakes at b_max rather than let go: let go, the vehicle is slowed down at the entry and goes in with the
    area still occupied (Monte Carlo seed 1, 200 ms, 5 %, run 171: S90 3.3 s inside, the truck arriving)."""
    cfg = CFG
    p, v = ENTRY - 4.865, 5.57
    assert required_decel(v, ENTRY - p - cfg.stop_margin_m) > cfg.b_max >= required_decel(v, ENTRY - p)
    assert conflict_area_guard(p, v, ENTRY, 6.0, cfg) == -cfg.b_max
    assert conflict_area_guard(p, v, ENTRY, math.inf, cfg) == -cfg.b_max  # a predecessor stopping inside
    # too late even for the entry line: no limit (it would stop inside)
    assert conflict_area_guard(ENTRY - 3.0, 5.57, ENTRY, 6.0, cfg) is None
    assert conflict_area_guard(ENTRY - 3.0, 5.57, ENTRY, math.inf, cfg) is None


def test_rear_clearance_keeps_a_vehicle_ahead_of_a_human_driven_follower() -> None:
    cfg = CFG
    # 25 m to clear (the conflict area and its own length) at 10 m/s: 2.5 s; the human arrives in 3.5 s,
    # and it must be out rear_margin_s (0.8 s) before
    assert rear_clearance(25.0, 10.0, 3.5, cfg) is None  # clears in time as it goes
    # ... in 3 s: it must average 25/2.2 m/s over 2.2 s: accelerate
    need = rear_clearance(25.0, 10.0, 3.0, cfg)
    assert need == pytest.approx(2 * (25.0 - 10.0 * 2.2) / 2.2**2)
    assert rear_clearance(25.0, 10.0, 0.5, cfg) == math.inf  # about to arrive: all it has
    assert rear_clearance(25.0, 1.0, 7.9, cfg) is not None  # acting from rear_horizon_s (8 s) before
    assert rear_clearance(-1.0, 10.0, 1.0, cfg) is None  # cleared
    assert rear_clearance(25.0, 1.0, 30.0, cfg) is None  # the human is far away: the law's job

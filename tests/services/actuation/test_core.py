"""The actuation core as a pure function of (state, inputs, time): limits, jerk, watchdog, override, re-arm."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.actuation.core import ActuationCore, ActuationLimits, ActuationState, Mode

DT = 0.02


def run(core: ActuationCore, t0: float, t1: float, request: float | None = None) -> list:
    out = []
    t = t0
    while t < t1 - 1e-9:
        if request is not None:
            core.request(request, t)
        out.append(core.step(t))
        t += DT
    return out


def test_clamped_and_rate_limited() -> None:
    core = ActuationCore(ActuationLimits(max_accel=2.0, max_decel=6.0, max_jerk=5.0))
    outs = run(core, 0.0, 1.0, request=10.0)
    acc = [o.commanded for o in outs]
    assert max(acc) == pytest.approx(2.0)
    assert all(b - a <= 5.0 * DT + 1e-12 for a, b in zip(acc, acc[1:], strict=False))
    assert acc[1] == pytest.approx(0.1) and acc[20] == pytest.approx(2.0)
    outs = run(core, 1.0, 4.0, request=-100.0)
    assert outs[-1].commanded == pytest.approx(-6.0) and outs[-1].state == ActuationState.ARMED
    assert outs[-1].enable and outs[-1].mode == Mode.AUTOMATION


def test_watchdog_fires_on_the_first_step_after_the_timeout_and_brakes_smoothly() -> None:
    core = ActuationCore(ActuationLimits(max_jerk=5.0, safe_decel=3.0, watchdog_s=0.2))
    run(core, 0.0, 0.5, request=1.0)
    last_req = 0.48
    t = 0.5
    fired_at = None
    while fired_at is None:
        o = core.step(t)
        if o.state == ActuationState.WATCHDOG:
            fired_at = t
            assert o.mode == Mode.SAFE_STOP and o.enable and "watchdog" in o.fault
            assert o.events and o.events[0].level == 4
        t += DT
    assert 0.2 < fired_at - last_req <= 0.2 + DT + 1e-9
    outs = run(core, t, t + 2.0)
    acc = [o.commanded for o in outs]
    assert acc[-1] == pytest.approx(-3.0) and min(acc) >= -3.0 - 1e-12
    assert all(a - b <= 5.0 * DT + 1e-12 for a, b in zip(acc, acc[1:], strict=False))
    # requests resume
    o = run(core, t + 2.0, t + 2.1, request=0.5)[-1]
    assert o.state == ActuationState.ARMED and core.counters.watchdog_trips == 1


def test_watchdog_from_the_start_when_no_request_ever_comes() -> None:
    core = ActuationCore(start_time=10.0)
    assert core.step(10.1).state == ActuationState.ARMED
    o = core.step(10.21)
    assert o.state == ActuationState.WATCHDOG and "no acceleration request yet" in o.events[0].text


def test_latched_watchdog_needs_a_rearm() -> None:
    core = ActuationCore(ActuationLimits(latch_watchdog=True))
    run(core, 0.0, 0.1, request=0.0)
    run(core, 0.1, 0.5)
    assert run(core, 0.5, 0.6, request=1.0)[-1].state == ActuationState.WATCHDOG
    assert core.rearm(0.6)
    assert run(core, 0.6, 0.7, request=1.0)[-1].state == ActuationState.ARMED


def test_override_disarms_and_rearm_is_refused_until_it_ends() -> None:
    core = ActuationCore()
    run(core, 0.0, 0.5, request=1.5)
    core.driver(override=True, t=0.5)
    o = core.step(0.52)
    assert (o.state, o.enable, o.mode, o.commanded) == (ActuationState.DISARMED, False, Mode.OFF, 0.0)
    assert "override" in o.fault and o.events[0].level == 4
    assert not core.rearm(0.6) and core.counters.rearms_refused == 1
    core.driver(override=False, t=0.7)
    assert run(core, 0.7, 1.0, request=1.5)[-1].state == ActuationState.DISARMED  # stays disarmed
    assert core.rearm(1.0)
    outs = run(core, 1.0, 1.2, request=1.5)
    assert outs[-1].state == ActuationState.ARMED
    assert outs[0].commanded == pytest.approx(0.0, abs=5.0 * DT + 1e-9)  # ramps up again from 0


def test_enable_switch_rising_edge_rearms() -> None:
    core = ActuationCore(start_armed=False)
    core.driver(enable=True, t=0.0)  # already on at start: not an edge
    assert run(core, 0.0, 0.1, request=1.0)[-1].state == ActuationState.DISARMED
    core.driver(enable=False, t=0.1)
    core.driver(enable=True, t=0.2)
    assert run(core, 0.2, 0.3, request=1.0)[-1].state == ActuationState.ARMED


def test_disarm_request_and_dry_run() -> None:
    core = ActuationCore(dry_run=True)
    o = run(core, 0.0, 0.2, request=1.0)[-1]
    assert o.state == ActuationState.DRY_RUN and not o.send and o.commanded > 0
    core.disarm(0.2)
    o = core.step(0.22)
    assert o.state == ActuationState.DRY_RUN and not o.enable and o.fault


def test_deceleration_requests_always_brake_and_nan_is_rejected() -> None:
    core = ActuationCore()
    assert core.request_deceleration(-2.0, 0.0) and core.requested == -2.0
    assert core.request_deceleration(2.0, 0.0) and core.requested == -2.0
    assert not core.request(math.nan, 0.1) and not core.request_deceleration(math.inf, 0.1)
    assert core.counters.rejected_requests == 2
    assert core.step(0.35).state == ActuationState.WATCHDOG  # rejected requests do not feed the watchdog


def test_limits_are_validated() -> None:
    for bad in ({"max_jerk": 0.0}, {"safe_decel": 7.0, "max_decel": 6.0}, {"watchdog_s": math.nan}):
        with pytest.raises(ValueError):
            ActuationLimits(**bad)  # type: ignore[arg-type]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(-20, 20), st.booleans(), st.booleans()), min_size=1, max_size=60))
def test_command_never_leaves_the_limits_nor_jumps(seq: list[tuple[float, bool, bool]]) -> None:
    lim = ActuationLimits(max_accel=2.0, max_decel=6.0, max_jerk=5.0)
    core = ActuationCore(lim)
    prev = 0.0
    t = 0.0
    for req, send, override in seq:
        if send:
            core.request(req, t)
        core.driver(override=override, t=t)
        o = core.step(t)
        assert -6.0 - 1e-9 <= o.commanded <= 2.0 + 1e-9
        if o.state == ActuationState.DISARMED:
            assert o.commanded == 0.0 and not o.enable
        elif core.counters.steps > 1:
            assert abs(o.commanded - prev) <= 5.0 * DT + 1e-9
        prev = o.commanded
        t += DT

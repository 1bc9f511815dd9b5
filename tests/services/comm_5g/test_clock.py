"""The clock offset to Hermes from status round trips (NTP's on-wire rule and clock filter)."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.comm_5g.clock import ClockOffsetEstimator, ClockStatus


def round_trip(
    est: ClockOffsetEstimator, now: float, offset_ms: float, up_ms: float, down_ms: float, tick_wait_ms: float = 20.0
) -> None:
    """One status round trip at true time ``now`` (s) for a vehicle whose clock is ``offset_ms`` behind
    Hermes' (Hermes = vehicle + offset): built, sent up, waits for the tick, comes down."""
    t = now * 1e6  # Hermes' clock, µs
    off = offset_ms * 1000
    t1 = t - off  # the vehicle's clock
    t2 = t + up_ms * 1000
    t3 = t2 + tick_wait_ms * 1000
    t4 = t3 + down_ms * 1000 - off
    est.sample(int(t1), int(t2), int(t3), int(t4), now)


def test_symmetric_links_give_the_offset_and_half_the_delay_as_bound() -> None:
    est = ClockOffsetEstimator()
    assert est.estimate(0.0).status is ClockStatus.UNKNOWN
    for i in range(20):
        round_trip(est, 1.0 + 0.05 * i, offset_ms=-37.0, up_ms=35.0, down_ms=35.0)
    e = est.estimate(2.0)
    assert e.status is ClockStatus.OK and e.reason == ""
    assert e.offset_us == pytest.approx(-37_000, abs=1)
    assert e.uncertainty_ms == pytest.approx(35.0, abs=0.1)


def test_the_least_delay_sample_wins_and_jitter_does_not_move_the_estimate() -> None:
    rng = random.Random(1)
    est = ClockOffsetEstimator()
    for i in range(100):
        up, down = 20 + rng.uniform(0, 30), 20 + rng.uniform(0, 30)
        round_trip(est, 1.0 + 0.05 * i, offset_ms=12.0, up_ms=up, down_ms=down)
    e = est.estimate(6.0)
    assert e.status is ClockStatus.OK
    assert abs(e.offset_us / 1000 - 12.0) <= e.uncertainty_ms <= 26.0


@settings(max_examples=200, deadline=None)
@given(
    offset=st.floats(-500.0, 500.0),
    delays=st.lists(
        st.tuples(st.floats(0.0, 150.0), st.floats(0.0, 150.0), st.floats(0.0, 50.0)), min_size=1, max_size=30
    ),
)
def test_the_true_offset_is_always_within_the_bound(offset: float, delays: list[tuple[float, float, float]]) -> None:
    """Whatever the split between uplink and downlink, the truth is within estimate +- uncertainty."""
    est = ClockOffsetEstimator(max_jump_ms=1000.0)
    for i, (up, down, wait) in enumerate(delays):
        round_trip(est, 1.0 + 0.05 * i, offset, up, down, wait)
    e = est.estimate(1.0 + 0.05 * len(delays))
    assert math.isfinite(e.uncertainty_ms)
    assert abs(e.offset_us / 1000 - offset) <= e.uncertainty_ms + 1e-3


def test_a_jump_is_held_as_jumped_then_followed() -> None:
    est = ClockOffsetEstimator(hold_s=2.0, max_jump_ms=20.0)
    t = 1.0
    for _ in range(20):
        round_trip(est, t, 0.0, 10.0, 10.0)
        t += 0.05
    assert est.estimate(t).status is ClockStatus.OK
    round_trip(est, t, 150.0, 10.0, 10.0)  # one late, odd sample: noise, not a jump
    t += 0.05
    assert est.estimate(t).status is ClockStatus.OK and est.jumps == 0
    for _ in range(2):  # the vehicle's clock was stepped by 150 ms: samples keep disagreeing
        round_trip(est, t, 150.0, 10.0, 10.0)
        t += 0.05
    e = est.estimate(t)
    assert e.status is ClockStatus.JUMPED and "jumped by +150 ms" in e.reason and est.jumps == 1
    assert e.offset_us == pytest.approx(150_000, abs=1)  # following the new clock
    while t < 3.0:
        round_trip(est, t, 150.0, 10.0, 10.0)
        t += 0.05
    assert est.estimate(t).status is ClockStatus.JUMPED  # held
    t += 2.0
    round_trip(est, t, 150.0, 10.0, 10.0)
    assert est.estimate(t).status is ClockStatus.OK


def test_long_round_trips_make_the_offset_uncertain() -> None:
    est = ClockOffsetEstimator(max_uncertainty_ms=120.0)
    for i in range(10):
        round_trip(est, 1.0 + 0.1 * i, 5.0, 150.0, 150.0)
    e = est.estimate(2.0)
    assert e.status is ClockStatus.UNCERTAIN and "uncertain" in e.reason and e.uncertainty_ms > 120


def test_an_old_estimate_becomes_unknown_and_its_bound_grows_with_drift() -> None:
    est = ClockOffsetEstimator(max_age_s=30.0, drift_ppm=50.0)
    round_trip(est, 1.0, 0.0, 10.0, 10.0)
    assert est.estimate(1.0).uncertainty_ms == pytest.approx(10.0, abs=0.01)
    assert est.estimate(21.0).uncertainty_ms == pytest.approx(10.0 + 50e-6 * 20 * 1000, abs=0.01)
    e = est.estimate(40.0)
    assert e.status is ClockStatus.UNKNOWN and "no round trip" in e.reason


def test_timestamps_that_are_not_a_round_trip_are_refused() -> None:
    est = ClockOffsetEstimator()
    assert est.sample(0, 5, 6, 7, 1.0) is None  # no t1
    assert est.sample(10, 50, 40, 100, 1.0) is None  # t3 before t2
    assert est.sample(100, 50, 60, 90, 1.0) is None  # t4 before t1
    assert est.sample(100, 50, 200, 110, 1.0) is None  # negative delay
    assert est.rejected == 4 and est.estimate(1.0).status is ClockStatus.UNKNOWN
    with pytest.raises(ValueError):
        ClockOffsetEstimator(max_uncertainty_ms=0)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.booleans(),  # a round trip, or an estimate only
            st.floats(0.0, 3.0),  # time step (s)
            st.floats(-500.0, 500.0),  # offset (ms)
            st.floats(0.0, 80.0),  # uplink (ms)
            st.floats(0.0, 80.0),  # downlink (ms)
        ),
        max_size=90,
    ),
    st.integers(1, 8),
)
def test_the_estimate_is_that_of_the_least_delay_sample_computed_afresh(
    steps: list[tuple[bool, float, float, float, float]], max_samples: int
) -> None:
    """The estimator remembers its best sample and its last estimate: each estimate must equal the one a
    fresh search of the window gives (min by delay plus drift, the first of equals), twice in a row."""
    import copy

    est = ClockOffsetEstimator(max_samples=max_samples, window_s=5.0, max_age_s=8.0, hold_s=1.0, drift_ppm=500.0)
    now = 0.0
    for trip, dt, offset, up, down in steps:
        now += dt
        if trip:
            round_trip(est, now, offset, up, down)
        fresh = copy.deepcopy(est)
        fresh._memo = None
        fresh._best = None
        got = est.estimate(now)
        assert est.estimate(now) is got
        assert got == fresh.estimate(now)
        samples = fresh._samples
        if samples:
            want = min(samples, key=lambda x: x.delay_us + fresh.drift * (now - x.at) * 1e6)
            assert fresh._best is want

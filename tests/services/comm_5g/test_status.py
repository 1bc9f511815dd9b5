"""The vehicle's status from its LAN inputs (StatusBuilder)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from odvd import default_message_set
from services.comm_5g.status import StatusBuilder, VehicleIdentity
from services.common.geometry import Intersection, IntersectionError

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[3]
INTERSECTION = ROOT / "scenarios" / "astazero-intersection.yaml"


# --- StatusBuilder ----------------------------------------------------------------------------------
@pytest.fixture
def inter() -> Intersection:
    return Intersection.load(INTERSECTION)


def builder(inter: Intersection, **kw: object) -> StatusBuilder:
    return StatusBuilder(ms, inter, VehicleIdentity("XC90", 1, 1, 4.6), **kw)  # type: ignore[arg-type]


def test_status_from_inputs(inter: Intersection) -> None:
    b = builder(inter, input_max_age=0.5)
    assert b.build(0.0, 1, latency_ms=0, connection_status=1) is None  # no position yet: nothing to say
    lat, lon = inter.wgs84_at("south_north", -220.0)
    b.on_position(lat, lon, 1_700_000_000_000_000, now=10.0)
    b.on_heading(0.01, now=10.0)
    b.on_speed(9.7, now=10.0)
    b.on_acceleration(0.3, now=10.0)
    s = b.build(10.1, 1_700_000_000_100_000, latency_ms=42.5, connection_status=1)
    assert s.whoami == "XC90" and s.vehicleType == 1 and s.automation == 1 and s.length == pytest.approx(4.6)
    assert s.latitude == lat and s.longitude == lon
    assert s.proximity == pytest.approx(220.0, abs=0.05)
    assert s.pathPosition == pytest.approx(-220.0, abs=0.05)
    assert b.path_name == "south_north"  # the nearest path whose heading matches (not north_south)
    assert s.heading == pytest.approx(0.01) and s.speedLongitudinal == pytest.approx(9.7)
    assert s.acceleration == pytest.approx(0.3) and s.latency == pytest.approx(42.5)
    assert s.localTimestamp == 1_700_000_000_100_000 and s.sampleTimestamp == 1_700_000_000_000_000
    assert not s.inputsStale and s.connectionStatus == 1
    ms.encode(s)  # encodable


def test_stale_inputs_are_flagged(inter: Intersection) -> None:
    b = builder(inter, input_max_age=0.5)
    lat, lon = inter.wgs84_at("west_east", -100.0)
    b.on_position(lat, lon, 1, now=0.0)
    b.on_speed(5.0, now=0.0)
    assert not b.build(0.5, 2, latency_ms=0, connection_status=1).inputsStale
    assert b.build(0.6, 3, latency_ms=0, connection_status=1).inputsStale  # both too old
    b.on_position(lat, lon, 2, now=0.6)
    assert b.build(0.7, 4, latency_ms=0, connection_status=1).inputsStale  # speed still too old
    b.on_speed(5.0, now=0.7)
    assert not b.build(0.7, 5, latency_ms=0, connection_status=0).inputsStale
    b2 = builder(inter)
    b2.on_position(lat, lon, 1, now=0.0)
    assert b2.build(0.0, 1, latency_ms=0, connection_status=1).inputsStale  # no speed ever


def test_nearest_path_follows_the_heading(inter: Intersection) -> None:
    b = builder(inter)
    lat, lon = inter.wgs84_at("north_south", -150.0)  # on the north approach, heading south
    b.on_heading(math.pi, now=0.0)
    b.on_position(lat, lon, 1, now=0.0)
    b.on_speed(1, now=0)
    assert b.build(0.0, 1, latency_ms=0, connection_status=1).pathPosition == pytest.approx(-150.0, abs=0.05)
    assert b.path_name == "north_south"
    fixed = builder(inter, path_name="south_north")
    fixed.on_position(lat, lon, 1, now=0.0)
    fixed.on_speed(1, now=0)
    s = fixed.build(0.0, 1, latency_ms=0, connection_status=1)
    assert s.pathPosition == pytest.approx(150.0, abs=0.05)  # on south_north that point is past the centre
    with pytest.raises(IntersectionError):
        builder(inter, path_name="nowhere")


def test_the_path_position_is_the_fixs_at_its_sample_time(inter: Intersection) -> None:
    """The status is one snapshot at the fix time: its pathPosition is the fix's projection, whatever the
    controller estimated (its ControllerState path position is predicted to its own step time)."""
    b = builder(inter, input_max_age=0.5)
    fix_us = 1_800_000_000_000_000
    lat, lon = inter.wgs84_at("south_north", -100.0)
    b.on_position(lat, lon, fix_us, now=0.0)
    b.on_speed(10.0, now=0.0)
    b.on_controller(1, now=0.04, path="south_north")
    s = b.build(0.05, fix_us + 50_000, latency_ms=0, connection_status=1)
    assert s.sampleTimestamp == fix_us
    assert s.pathPosition == pytest.approx(-100.0, abs=0.01)
    assert s.controlMode == 1
    s = b.build(0.8, fix_us + 800_000, latency_ms=0, connection_status=1)
    assert s.controlMode == 0  # the controller went quiet: its mode is no longer claimed


def test_a_receiver_predicting_from_the_sample_time_lands_on_the_truth(inter: Intersection) -> None:
    """What the other vehicles' controllers do with a status (law.predict from sampleTimestamp) must give
    where the vehicle really is: no v * delta ahead, as when an already predicted position was stamped
    with the older fix time."""
    from services.controller import law

    b = builder(inter, input_max_age=0.5)
    v, t_fix = 10.0, 100.0
    lat, lon = inter.wgs84_at("south_north", -100.0)
    b.on_position(lat, lon, int(t_fix * 1e6), now=t_fix)
    b.on_speed(v, now=t_fix)
    b.on_controller(1, now=t_fix + 0.045, path="south_north")  # the controller stepped 45 ms after the fix
    s = b.build(t_fix + 0.05, int((t_fix + 0.05) * 1e6), latency_ms=0, connection_status=1)
    t = t_fix + 0.12  # when the receiver's controller uses it
    p, _ = law.predict(s.pathPosition, s.speedLongitudinal, 0.0, s.sampleTimestamp * 1e-6, t)
    assert float(p) == pytest.approx(-100.0 + v * (t - t_fix), abs=0.02)


def test_the_controllers_path_is_used_while_fresh(inter: Intersection) -> None:
    b = builder(inter, input_max_age=0.5)
    lat, lon = inter.wgs84_at("west_east", -100.0)  # nearest to west_east
    b.on_position(lat, lon, 1, now=0.0)
    b.on_speed(1.0, now=0.0)
    assert b.build(0.1, 1, latency_ms=0, connection_status=1).pathPosition == pytest.approx(-100.0, abs=0.05)
    b.on_controller(1, now=0.1, path="south_north")  # the controller drives the other road
    s = b.build(0.2, 2, latency_ms=0, connection_status=1)
    assert b.path_name == "south_north" and s.pathPosition == pytest.approx(0.0, abs=0.05)
    s = b.build(0.7, 3, latency_ms=0, connection_status=1)  # its state is stale: the nearest path again
    assert b.path_name == "west_east"


def test_bad_inputs_are_refused(inter: Intersection) -> None:
    b = builder(inter)
    for call in (
        lambda: b.on_position(math.nan, 0, 1, 0),
        lambda: b.on_position(91, 0, 1, 0),
        lambda: b.on_speed(math.inf, 0),
        lambda: b.on_heading(math.nan, 0),
        lambda: b.on_acceleration(math.nan, 0),
        lambda: b.on_controller(1, 0, path="no such path"),
    ):
        with pytest.raises(ValueError):
            call()
    assert not b.has_position


def test_a_fresh_but_frozen_track_is_flagged_stale_so_that_nobody_trusts_it(inter: Intersection) -> None:
    """A GNSS proxy that publishes without a fix (the real opendlv-device-gps-nmea does) sends the same
    position again with fresh times: the other vehicles must not take it for a vehicle standing there."""
    b = builder(inter, input_max_age=0.5)
    t = 0.0
    while t < 3.0:  # driving at 10 m/s: fixes at 10 Hz, wheel speeds at 50 Hz
        b.on_speed(10.0, now=t)
        if round(t * 50) % 5 == 0:
            lat, lon = inter.wgs84_at("west_east", -200.0 + 10.0 * min(t, 2.0))  # the track freezes at 2 s
            b.on_position(lat, lon, int(t * 1e6), now=t)
        s = b.build(t, int(t * 1e6), latency_ms=0, connection_status=1)
        if t < 2.0:
            assert not s.inputsStale, t
        t = round(t + 0.02, 2)
    assert s.inputsStale and "disagrees with the wheel speed" in (b.freshness(t).fault or "")
    # the GNSS proxy's own speed is no check of its own track: only the wheels' count
    g = builder(inter, input_max_age=0.5)
    for k in range(30):
        lat, lon = inter.wgs84_at("west_east", -200.0)
        g.on_speed(10.0, now=k / 10, wheels=False)
        g.on_position(lat, lon, k * 100_000, now=k / 10)
    assert g.freshness(2.9).fault is None and not g.build(2.9, 1, latency_ms=0, connection_status=1).inputsStale

"""The simulator's pure core: plant with actuator lag, command validation, human driver, faults, outputs."""

from __future__ import annotations

import math

import pynmea2
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.canbus.mapping import CanMapping, CommandFrame
from services.gnss_proxy.core import NmeaDecoder, Position
from services.vehicle_sim.plant import (
    LongitudinalPlant,
    SpeedProfile,
    VehicleModel,
    parse_fault_spec,
)
from services.vehicle_sim.service import load_vehicle


def test_first_order_lag_matches_the_closed_form() -> None:
    pl = LongitudinalPlant(0.0, 10.0, tau=0.5, a_max=2.0, b_max=6.0)
    pl.step(-2.0, 1.0)
    e = math.exp(-2.0)
    assert pl.a == pytest.approx(-2.0 * (1 - e), rel=1e-9)
    assert pl.v == pytest.approx(10.0 - 2.0 * 1.0 + 2.0 * 0.5 * (1 - e), rel=1e-9)
    assert pl.p == pytest.approx(10.0 - 1.0 + 2.0 * 0.5 * (1.0 - 0.5 * (1 - e)), rel=1e-9)


def test_lag_against_fine_euler() -> None:
    pl = LongitudinalPlant(0.0, 5.0, tau=0.3, a_max=2.0, b_max=4.0)
    p, v, a, h = 0.0, 5.0, 0.0, 1e-5
    for _ in range(int(2.0 / h)):
        p, v, a = p + v * h, v + a * h, a + (1.5 - a) / 0.3 * h
    pl.step(1.5, 2.0)
    assert (pl.p, pl.v, pl.a) == (pytest.approx(p, abs=1e-3), pytest.approx(v, abs=1e-4), pytest.approx(a, abs=1e-4))


def test_command_is_clamped_and_the_vehicle_stops_without_rolling_back() -> None:
    pl = LongitudinalPlant(0.0, 2.0, tau=0.0, a_max=2.0, b_max=4.0)
    pl.step(-100.0, 0.1)
    assert pl.a == -4.0 and pl.v == pytest.approx(1.6)
    pl.step(-4.0, 2.0)
    assert pl.v == 0.0 and pl.a == 0.0
    p_stop = pl.p
    assert p_stop == pytest.approx(2.0**2 / (2 * 4.0), abs=0.02)
    pl.step(-1.0, 1.0)
    assert pl.p == p_stop and pl.v == 0.0
    pl.step(1.0, 1.0)
    assert pl.v == pytest.approx(1.0, abs=1e-6)


@settings(max_examples=100, deadline=None)
@given(u=st.lists(st.floats(-10, 10), min_size=1, max_size=30), tau=st.floats(0.0, 1.0))
def test_plant_invariants(u: list[float], tau: float) -> None:
    pl = LongitudinalPlant(0.0, 8.0, tau=tau, a_max=2.0, b_max=4.0)
    p_prev = 0.0
    for x in u:
        pl.step(x, 0.137)
        assert pl.v >= 0.0 and -4.0 - 1e-9 <= pl.a <= 2.0 + 1e-9
        assert pl.p >= p_prev - 1e-9
        p_prev = pl.p


def test_speed_profile() -> None:
    sp = SpeedProfile(10.0, [(0.0, 10.0), (10.0, 5.0), (20.0, 5.0)])
    assert (sp(-1), sp(5.0), sp(15.0), sp(99.0)) == (10.0, 7.5, 5.0, 5.0)
    assert SpeedProfile(9.0)(123.0) == 9.0


def _frame(a: float, counter: int, *, enable: bool = True, ok: bool = True) -> CommandFrame:
    return CommandFrame(acceleration=a, enable=enable, mode=1, counter=counter, checksum_ok=ok)


def test_autonomous_vehicle_follows_valid_commands_only(scenario_path: str) -> None:
    m = load_vehicle(scenario_path, "XC90")
    assert (m.path.name, m.p0, m.v0, m.tau, m.human) == ("west_east", -235.0, 9.7, 0.3, False)
    m.advance(0.0, wall=0.0)
    assert m.u == 0.0  # no actuation yet: the driver holds the speed
    assert m.command(_frame(-2.0, 1), wall=0.0)
    m.advance(0.1, wall=0.1)
    assert m.u == -2.0
    assert not m.command(_frame(1.0, 1), wall=0.1)  # alive counter did not move on
    assert not m.command(_frame(1.0, 2, ok=False), wall=0.1)  # bad checksum
    m.advance(0.2, wall=0.2)
    assert m.u == -2.0
    m.advance(0.6, wall=0.6)  # no fresh command for more than the timeout
    assert m.u == 0.0
    assert m.command(_frame(-1.0, 3), wall=0.6)
    assert not m.command(_frame(-1.0, 4, enable=False), wall=0.61)  # actuation disarmed: the driver drives
    m.advance(0.7, wall=0.7)
    assert m.u == 0.0
    c = m.counters
    assert (c.stale_counter, c.bad_checksum, c.commands_disabled, c.commands_applied) == (1, 1, 1, 2)


def test_human_driven_truck_follows_its_profile_and_ignores_actuation(scenario_path: str) -> None:
    m = load_vehicle(scenario_path, "FH16")
    assert m.human and m.v0 == 10.0
    m.plant.v = 8.0
    assert not m.command(_frame(-4.0, 1), wall=0.0)
    m.advance(0.01, wall=0.01)
    assert m.u == pytest.approx(1.0)  # k (v_ref - v) = 1.0 * 2.0, clamped to a_max 1.0
    assert m.counters.ignored_human == 1
    assert m.can_readings()["automation_enable"] == 0.0


def test_stuck_actuator_freezes_the_command(scenario_path: str) -> None:
    m = load_vehicle(scenario_path, "S90")
    m.command(_frame(-1.0, 1), wall=0.0)
    m.advance(0.05, wall=0.05)
    m.set_fault("stuck-actuator", True)
    m.command(_frame(-3.0, 2), wall=0.06)
    m.advance(0.1, wall=0.1)
    assert m.u == -1.0
    m.set_fault("stuck-actuator", False)
    m.command(_frame(-3.0, 3), wall=0.11)
    m.advance(0.15, wall=0.15)
    assert m.u == -3.0


def test_nmea_positions_come_from_the_path_geometry(scenario_path: str) -> None:
    m = load_vehicle(scenario_path, "XC90")  # west_east: heading east, p0 = -235 m
    epoch = 1_714_564_800.0
    lines = m.nmea_epoch(epoch)
    assert [ln[3:6] for ln in lines] == [b"GGA", b"RMC", b"VTG", b"HDT"]
    assert all(ln.endswith(b"\r\n") for ln in lines)
    g = pynmea2.parse(lines[0].decode().strip(), check=True)
    e, n = m.intersection.to_enu(g.latitude, g.longitude)
    assert (e, n) == (pytest.approx(-235.0, abs=0.01), pytest.approx(0.0, abs=0.01))
    assert g.gps_qual == 4
    h = pynmea2.parse(lines[3].decode().strip(), check=True)
    assert float(h.heading) == pytest.approx(90.0)
    d = NmeaDecoder()
    out = [r for ln in lines for r in d.feed(ln, epoch)]
    (p,) = [r for r in out if isinstance(r, Position)]
    assert p.time == pytest.approx(epoch)


def test_gnss_dropout_modes(scenario_path: str) -> None:
    m = load_vehicle(scenario_path, "XC90")
    m.set_fault("gnss-dropout", True, "silent")
    assert m.nmea_epoch(0.0) == []
    m.set_fault("gnss-dropout", True, "nofix")
    lines = m.nmea_epoch(0.0)
    assert pynmea2.parse(lines[0].decode().strip(), check=True).gps_qual == 0
    m.set_fault("gnss-dropout", False)
    assert len(m.nmea_epoch(0.0)) == 4
    assert (m.counters.nmea_epochs_silent, m.counters.nmea_epochs_nofix) == (1, 1)
    with pytest.raises(ValueError):
        m.set_fault("gnss-dropout", True, "sometimes")
    with pytest.raises(ValueError):
        m.set_fault("warp-drive", True)


def test_corruption_damages_sentences_of_every_kind(scenario_path: str) -> None:
    m = load_vehicle(scenario_path, "XC90", seed=3)
    m.set_fault("nmea-corrupt", True, "1.0")
    damaged = m.nmea_epoch(0.0) + m.nmea_epoch(0.1)
    assert set(m.corruptor.counts.values()) == {2}
    for ln in damaged:
        body = ln[:-2]
        assert b"\n" not in body and b"\r" not in body
        with pytest.raises(Exception):  # noqa: B017 (pynmea2 raises ParseError/ChecksumError or a ValueError)
            pynmea2.parse(body.decode("latin-1"), check=True)
    assert m.counters.nmea_epochs_position_intact == 0


def test_scheduled_faults(scenario_path: str) -> None:
    w = parse_fault_spec("gnss-dropout:nofix@1:2")
    m = load_vehicle(scenario_path, "XC90", schedule=[w, parse_fault_spec("can-silence@1.5")])
    m.advance(0.5, 0.5)
    assert m.faults.gnss_dropout is None and not m.faults.can_silence
    m.advance(1.6, 1.6)
    assert m.faults.gnss_dropout == "nofix" and m.faults.can_silence
    m.advance(2.5, 2.5)
    assert m.faults.gnss_dropout is None and m.faults.can_silence
    for bad in ("gnss-dropout", "teleport@1", "can-silence@5:2", "nmea-corrupt:2@0", "gnss-dropout:maybe@0"):
        with pytest.raises(ValueError):
            parse_fault_spec(bad)


def test_can_readings_encode_with_the_mapping(scenario_path: str) -> None:
    m: VehicleModel = load_vehicle(scenario_path, "XC90")
    m.command(_frame(-2.0, 1), wall=0.0)
    m.advance(0.5, wall=0.1)
    mp = CanMapping.load()
    frames = dict(mp.encode_readings(m.can_readings(), counter=1))
    assert mp.decode_readings(0x0B0, frames[0x0B0])["ground_speed"] == pytest.approx(m.plant.v, abs=0.003)
    assert mp.decode_readings(0x0D0, frames[0x0D0])["brake_pedal"] == pytest.approx(0.5, abs=0.004)

"""Entry points and the simulator as a service: flags, clear configuration errors, the control socket,
time scale, CAN frames at their rates.  Real sockets and real (virtual) CAN buses; OD4 CIDs 160-189."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path
from typing import Any

import pytest

from services.actuation.service import main as actuation_main
from services.can_proxy.service import main as can_proxy_main
from services.common.canbus.mapping import CanMapping
from services.common.canbus.port import CanBusConfig
from services.gnss_proxy.service import main as gnss_main
from services.vehicle_sim.control import MAX_LINE, ControlError, parse_control
from services.vehicle_sim.service import VehicleSim, load_vehicle
from services.vehicle_sim.service import main as sim_main
from tests.support.devices import wait_for

LO = "127.0.0.1"


@pytest.mark.parametrize(
    ("main", "argv", "needle"),
    [
        (gnss_main, ["--cid=160"], "exactly one of"),
        (gnss_main, ["--cid=160", "--nmea-tcp=nonsense"], "HOST:PORT"),
        (gnss_main, ["--cid=160", "--nmea-tcp=h:1", "--nmea-udp=2"], "exactly one of"),
        (gnss_main, ["--cid=160", "--nmea-file=x", "--rate=-1"], "--rate"),
        (gnss_main, ["--cid=160", "--nmea-udp=5", "--max-line=3"], "--max-line"),
        (can_proxy_main, ["--cid=160", "--can-interface=nosuchbus", "--can-channel=x"], "nosuchbus"),
        (can_proxy_main, ["--cid=160", "--can-mapping=/nonexistent.yaml"], "cannot read"),
        (can_proxy_main, ["--cid=160", "--can-interface=virtual", "--can-option=oops"], "KEY=VALUE"),
        (actuation_main, ["--cid=160", "--can-interface=virtual", "--safe-decel=9"], "safe_decel"),
        (actuation_main, ["--cid=160", "--can-interface=virtual", "--max-jerk=0"], "max_jerk"),
        (sim_main, ["--scenario=scenarios/astazero.yaml", "--vehicle=NOPE"], "no vehicle 'NOPE'"),
        (sim_main, ["--scenario=/nonexistent.yaml", "--vehicle=XC90"], "cannot read"),
        (sim_main, ["--scenario=scenarios/astazero.yaml", "--vehicle=XC90", "--fault=warp@1"], "unknown fault"),
        (sim_main, ["--scenario=scenarios/astazero.yaml", "--vehicle=XC90", "--nmea-udp=nohost"], "HOST:PORT"),
        (sim_main, ["--scenario=scenarios/astazero.yaml", "--vehicle=XC90", "--nmea-rate=500"], "--nmea-rate"),
    ],
)
def test_bad_configuration_exits_2_with_a_clear_message(
    main: Any, argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: Any
) -> None:
    monkeypatch.chdir(Path(__file__).resolve().parents[3])
    root = logging.getLogger()
    saved = (root.handlers[:], root.level)
    try:
        rc = main(
            [*argv, f"--health-file={tmp_path / 'h.json'}", "--mcast-if=127.0.0.1"]
            if "--cid=160" in argv
            else [*argv, f"--health-file={tmp_path / 'h.json'}"]
        )
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
    assert rc == 2
    err = capsys.readouterr().err
    assert "configuration error" in err and needle in err


def test_control_commands_parse() -> None:
    assert parse_control("status\n").verb == "status"
    c = parse_control("fault gnss-dropout on nofix")
    assert (c.fault, c.on, c.arg) == ("gnss-dropout", True, "nofix")
    assert parse_control("FAULT can-silence OFF").on is False
    assert parse_control("driver override on").fault == "override"
    c = parse_control("driver enable off")
    assert (c.fault, c.on) == ("enable-off", True)
    for bad in (
        "",
        "fly",
        "fault warp on",
        "fault can-silence maybe",
        "fault can-silence on x",
        "fault gnss-dropout on sometimes",
        "fault nmea-corrupt on 2",
        "driver brake on",
        "fault gnss-dropout off nofix",
    ):
        with pytest.raises(ControlError):
            parse_control(bad)


async def _lines(port: int, payload: bytes, n: int) -> list[dict[str, Any]]:
    reader, writer = await asyncio.open_connection(LO, port)
    writer.write(payload)
    await writer.drain()
    out = [json.loads(await asyncio.wait_for(reader.readline(), 2.0)) for _ in range(n)]
    writer.close()
    return out


async def test_control_socket_answers_hostile_input(scenario_path: str) -> None:
    sim = await VehicleSim(model=load_vehicle(scenario_path, "XC90"), nmea_tcp=None, control=(LO, 0)).start()
    try:
        assert sim.control_port
        r = await _lines(sim.control_port, b"status\n\xff\xfe\nfault teleport on\nfault can-silence on\n", 4)
        assert r[0]["ok"] and r[0]["whoami"] == "XC90" and "v" in r[0]
        assert not r[1]["ok"] and not r[2]["ok"] and "unknown fault" in r[2]["error"]
        assert r[3]["ok"] and r[3]["faults"]["can_silence"] is True
        (long,) = await _lines(sim.control_port, b"x" * (MAX_LINE * 4) + b"\n", 1)
        assert not long["ok"] and "line over" in long["error"]
        (still,) = await _lines(sim.control_port, b"status\n", 1)  # the server is still there
        assert still["ok"]
    finally:
        await sim.close()
    with pytest.raises(ValueError):
        VehicleSim(model=load_vehicle(scenario_path, "XC90"), control=("0.0.0.0", 0))


async def test_simulator_can_frames_rates_time_scale_and_can_silence(scenario_path: str, peer_factory: Any) -> None:
    bus = CanBusConfig("virtual", "sim-rates")
    peer = await peer_factory(bus)
    sim = await VehicleSim(
        model=load_vehicle(scenario_path, "XC90"),
        nmea_tcp=None,
        can=bus,
        can_rate=50.0,
        time_scale=4.0,
        control=(LO, 0),
    ).start()
    try:
        await asyncio.sleep(1.0)
        wheels, dyn, driver = len(peer.of(0x0B0)), len(peer.of(0x0C0)), len(peer.of(0x0E0))
        assert 40 <= wheels <= 60 and 40 <= dyn <= 60  # 50 frames per wall second
        assert 8 <= driver <= 12  # every 5th tick
        assert sim.model.t == pytest.approx(4.0, abs=0.3)  # 4 simulated seconds per wall second
        # 4 simulated seconds at 9.7 m/s
        assert sim.model.plant.p == pytest.approx(-235.0 + 9.7 * sim.model.t, abs=0.5)
        mp = CanMapping.load()
        ctr = [m.data[6] & 0xF for _, m in peer.of(0x0C0)]
        assert all((b - a) % 16 == 1 for a, b in zip(ctr, ctr[1:], strict=False))
        assert sim.control_port
        reader, writer = await asyncio.open_connection(LO, sim.control_port)
        writer.write(b"fault can-silence on\n")
        await reader.readline()
        await asyncio.sleep(0.05)
        n = len(peer.frames)
        await asyncio.sleep(0.4)
        assert len(peer.frames) == n  # silence
        writer.write(b"fault can-silence off\n")
        await reader.readline()
        writer.close()
        assert await wait_for(lambda: len(peer.frames) > n)
        (_, last) = peer.of(0x0B0)[-1]
        assert mp.decode_readings(0x0B0, bytes(last.data))["ground_speed"] == pytest.approx(9.7, abs=0.01)
    finally:
        await sim.close()


async def test_start_delay_serves_nothing_until_the_vehicle_starts(scenario_path: str, peer_factory: Any) -> None:
    bus = CanBusConfig("virtual", "sim-delay")
    peer = await peer_factory(bus)
    sim = await VehicleSim(model=load_vehicle(scenario_path, "S90"), nmea_tcp=(LO, 0), can=bus, start_delay=0.4).start()
    try:
        await asyncio.sleep(0.3)
        assert not sim.started.is_set() and peer.frames == []
        assert await wait_for(lambda: len(peer.frames) > 5, timeout=2.0)
    finally:
        await sim.close()


async def test_simulated_duration_ends_the_run(scenario_path: str) -> None:
    sim = VehicleSim(model=load_vehicle(scenario_path, "S90"), nmea_tcp=None, time_scale=10.0, duration=2.0)
    await asyncio.wait_for(sim.run(asyncio.Event()), 3.0)
    assert sim.model.t >= 2.0


async def test_programmatic_construction_from_config_strings(scenario_path: str, peer_factory: Any) -> None:
    """What the demo does: build a vehicle from the scenario by name, buses as INTERFACE:CHANNEL strings."""
    peer = await peer_factory(CanBusConfig.parse("virtual:prog"))
    sim = VehicleSim.from_scenario(scenario_path, "FH16", can="virtual:prog", nmea_tcp=None, faults=["can-silence@100"])
    await sim.start()
    try:
        assert sim.model.human and sim.model.schedule[0].name == "can-silence"
        assert await wait_for(lambda: len(peer.of(0x0B0)) > 3)
    finally:
        await sim.close()
    with pytest.raises(ValueError):
        CanBusConfig.parse("vcan0")

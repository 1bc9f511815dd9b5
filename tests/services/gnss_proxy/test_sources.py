"""gnss_proxy on real sockets: fed by the simulator over TCP and UDP (valid and corrupted), a pty serial
port, a replayed log; published on OD4 (CIDs 160-189) with the fix time as sample time."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import os
import time
from pathlib import Path
from typing import Any

import pytest

from odvd.session import OD4Session
from services.common.nmea import Fix, receiver_sentences
from services.gnss_proxy.service import GnssProxy
from services.gnss_proxy.sources import SourceError, UdpSource, parse_source
from services.vehicle_sim.service import VehicleSim, load_vehicle
from tests.support.devices import Collected, wait_for

LO = "127.0.0.1"
POS = "opendlv.proxy.GeodeticWgs84Reading"


async def control(port: int, *lines: str) -> list[dict[str, Any]]:
    """Talk to the simulator's control socket like an operator with nc would."""
    reader, writer = await asyncio.open_connection(LO, port)
    replies = []
    for line in lines:
        writer.write(line.encode() + b"\n")
        await writer.drain()
        replies.append(json.loads(await reader.readline()))
    writer.close()
    await writer.wait_closed()
    return replies


async def _sim_and_proxy(transport: str, cid: int, scenario_path: str) -> tuple[VehicleSim, GnssProxy]:
    model = load_vehicle(scenario_path, "XC90", seed=7)
    if transport == "tcp":
        sim = await VehicleSim(model=model, nmea_tcp=(LO, 0), control=(LO, 0), nmea_rate=20.0).start()
        proxy = await GnssProxy(cid=cid, source=f"nmea-tcp:{LO}:{sim.nmea_port}", mcast_if=LO).start()
    else:
        src = UdpSource(0, LO)
        proxy = await GnssProxy(cid=cid, source=src, mcast_if=LO).start()
        await asyncio.wait_for(src.bound.wait(), 2.0)
        sim = await VehicleSim(
            model=model, nmea_tcp=None, nmea_udp=(LO, src.port), control=(LO, 0), nmea_rate=20.0
        ).start()
    return sim, proxy


@pytest.mark.parametrize("transport", ["tcp", "udp"])
@pytest.mark.parametrize("corrupt", [False, True], ids=["valid", "corrupted"])
async def test_fed_by_the_simulator(
    transport: str, corrupt: bool, cid: int, od4_listener: tuple[OD4Session, Collected], scenario_path: str
) -> None:
    _, col = od4_listener
    sim, proxy = await _sim_and_proxy(transport, cid, scenario_path)
    try:
        assert sim.control_port is not None
        (r,) = await control(sim.control_port, "fault gnss-dropout on silent")
        assert r["ok"]
        if transport == "tcp":
            assert await wait_for(lambda: proxy.source.connected)
        await asyncio.sleep(0.2)
        s0, p0 = sim.counters, dict(proxy.counters)  # what went out before the proxy was connected
        n0 = len(col.of(POS, 0))
        cmds = ["fault gnss-dropout off"] + (["fault nmea-corrupt on 0.3"] if corrupt else [])
        assert all(x["ok"] for x in await control(sim.control_port, *cmds))
        await asyncio.sleep(1.0)
        await control(sim.control_port, "fault gnss-dropout on silent")
        await asyncio.sleep(0.2)  # nothing in flight any more
        sc = {k: v - s0.get(k, 0) for k, v in sim.counters.items() if isinstance(v, int)}
        pc = {k: v - p0.get(k, 0) for k, v in proxy.counters.items() if isinstance(v, int)}
        intact = sc["sim_nmea_epochs_position_intact"]
        assert intact >= 15
        assert pc["positions"] == intact  # every epoch with a valid position sentence, exactly once
        assert len(col.of(POS, 0)) - n0 == intact
        damaged = sc["sim_nmea_damaged"]
        errors = pc["bad_checksum"] + pc["garbage"] + pc["too_long"] + pc["invalid_fields"]
        if corrupt:
            assert damaged >= 10 and errors == damaged
            assert pc["bad_checksum"] > 0 and pc["garbage"] > 0 and pc["too_long"] > 0
        else:
            assert damaged == 0 and errors == 0
            assert pc["speeds"] == intact
            assert pc["headings"] in (intact, intact + 1)  # + the course before the first HDT
        # positions on the XC90's path (west_east: north = 0), sample time = fix time (simulated UTC)
        msg, env = col.of(POS, 0)[-1]
        e, n = sim.model.intersection.to_enu(msg.latitude, msg.longitude)
        assert abs(n) < 0.01 and -236.0 < e < -200.0
        fix_t = env.sample.to_float()
        assert abs(fix_t - (sim.epoch_utc + sim.model.t)) < 0.5
        assert abs(env.sent.to_float() - fix_t) < 0.5  # time scale 1: simulated UTC tracks the wall clock
    finally:
        await proxy.close()
        await sim.close()


async def test_lost_fix_publishes_nothing(
    cid: int, od4_listener: tuple[OD4Session, Collected], scenario_path: str
) -> None:
    _, col = od4_listener
    sim, proxy = await _sim_and_proxy("tcp", cid, scenario_path)
    try:
        assert await wait_for(lambda: len(col.of(POS, 0)) >= 3)
        assert sim.control_port is not None
        await control(sim.control_port, "fault gnss-dropout on nofix")
        await asyncio.sleep(0.2)
        n_pos = len(col.of(POS, 0))
        n_all = len(col.envelopes)
        no_fix0 = proxy.counters["no_fix"]
        await asyncio.sleep(0.6)
        assert len(col.of(POS, 0)) == n_pos and len(col.envelopes) == n_all  # nothing at all
        assert proxy.counters["no_fix"] - no_fix0 >= 10  # the quality-0 epochs did arrive
        assert proxy.health() == (True, "connected, no fix") or proxy.health()[1] == "fix"
        await control(sim.control_port, "fault gnss-dropout off")
        assert await wait_for(lambda: len(col.of(POS, 0)) > n_pos)
    finally:
        await proxy.close()
        await sim.close()


async def test_tcp_client_reconnects_when_the_server_comes_back(
    cid: int, od4_listener: tuple[OD4Session, Collected], scenario_path: str
) -> None:
    _, col = od4_listener
    sim = await VehicleSim(model=load_vehicle(scenario_path, "S90"), nmea_tcp=(LO, 0)).start()
    port = sim.nmea_port
    assert port is not None
    proxy = await GnssProxy(cid=cid, source=f"nmea-tcp:{LO}:{port}", mcast_if=LO).start()
    try:
        assert await wait_for(lambda: len(col.of(POS, 0)) >= 2)
        await sim.close()  # the receiver goes away
        assert await wait_for(lambda: not proxy.source.connected)
        assert not proxy.health()[0]
        await asyncio.sleep(0.3)  # a few failed connects, backing off
        assert proxy.counters["source_open_errors"] >= 1
        sim = await VehicleSim(model=load_vehicle(scenario_path, "S90"), nmea_tcp=(LO, port)).start()
        n = len(col.of(POS, 0))
        assert await wait_for(lambda: len(col.of(POS, 0)) > n + 2, timeout=8.0)
        assert proxy.counters["source_connects"] == 2
    finally:
        await proxy.close()
        await sim.close()


async def test_serial_port_on_a_pty(cid: int, od4_listener: tuple[OD4Session, Collected]) -> None:
    """A pseudo-terminal is a real serial device for pyserial; the test writes what a receiver would."""
    _, col = od4_listener
    master, slave = os.openpty()
    path = os.ttyname(slave)
    proxy = await GnssProxy(cid=cid, source=f"serial:{path}@115200", mcast_if=LO).start()
    try:
        assert await wait_for(lambda: proxy.source.connected)
        # a live receiver: today's fixes (before its first RMC a GGA is dated by the host's clock)
        t0 = dt.datetime.now(dt.UTC).replace(microsecond=0)
        data = b""
        for i in range(5):
            f = Fix(time=t0 + dt.timedelta(seconds=0.1 * i), lat=57.78, lon=12.78 + i * 1e-5, speed=5.0)
            data += b"".join(s.encode() + b"\r\n" for s in receiver_sentences(f))
            data += b"$GNGGA,garbage*00\r\n"
        os.write(master, data[:37])
        await asyncio.sleep(0.05)
        os.write(master, data[37:])
        assert await wait_for(lambda: len(col.of(POS, 0)) == 5)
        times = [env.sample.to_float() for _, env in col.of(POS, 0)]
        assert times == pytest.approx([t0.timestamp() + 0.1 * i for i in range(5)])
        assert proxy.counters["bad_checksum"] == 5
    finally:
        await proxy.close()
        os.close(master)
        os.close(slave)


def _log(path: Path, epochs: int = 5) -> Path:
    t0 = dt.datetime(2024, 5, 1, 10, 0, 0, tzinfo=dt.UTC)
    with open(path, "wb") as fh:
        for i in range(epochs):
            f = Fix(time=t0 + dt.timedelta(seconds=0.1 * i), lat=57.78, lon=12.78, speed=5.0)
            for s in receiver_sentences(f):
                fh.write(s.encode() + b"\r\n")
            fh.write(b"not nmea\r\n" + b"$" + b"x" * 500 + b"\r\n")
    return path


@pytest.mark.parametrize(("rate", "lo", "hi"), [(1.0, 0.35, 2.0), (0.0, 0.0, 0.3)])
async def test_file_replay_paced_by_fix_times(
    tmp_path: Path, rate: float, lo: float, hi: float, cid: int, od4_listener: tuple[OD4Session, Collected]
) -> None:
    _, col = od4_listener
    proxy = GnssProxy(cid=cid, source=f"file:{_log(tmp_path / 'drive.nmea')}", replay_rate=rate, mcast_if=LO)
    t0 = time.monotonic()
    await proxy.start()
    try:
        await asyncio.wait_for(proxy.wait_done(), 5.0)
        took = time.monotonic() - t0
        assert lo <= took <= hi
        assert await wait_for(lambda: len(col.of(POS, 0)) == 5)
        assert proxy.counters["garbage"] == 5 and proxy.counters["too_long"] == 5
        assert proxy.health()[0]
    finally:
        await proxy.close()


def test_source_config_strings() -> None:
    assert parse_source("nmea-tcp:127.0.0.1:5000").describe() == "nmea-tcp:127.0.0.1:5000"
    assert parse_source("nmea-udp:5001").describe() == "nmea-udp:0.0.0.0:5001"
    assert parse_source("serial:/dev/ttyUSB0@115200").describe() == "serial:/dev/ttyUSB0@115200"
    assert parse_source("file:x.nmea").describe() == "file:x.nmea"
    for bad in (
        "nmea-tcp:5000",
        "nmea-tcp:h:0",
        "nmea-tcp:h:99999",
        "gps:x",
        "serial:/dev/x@fast",
        "nmea-udp:h:p",
        "nothing",
    ):
        with pytest.raises(SourceError):
            parse_source(bad)


async def test_missing_log_file_is_a_clear_error(tmp_path: Path, cid: int) -> None:
    proxy = GnssProxy(cid=cid, source=f"file:{tmp_path / 'none.nmea'}", mcast_if=LO)
    with pytest.raises(SourceError, match="cannot open"):
        await proxy.run(asyncio.Event())

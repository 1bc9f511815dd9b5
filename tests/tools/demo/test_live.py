"""The demo's live view: phases, crossing order, conflicts, the table, and a real OD4 session feeding it."""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path

import pytest

from odvd import default_message_set
from odvd.session import OD4Session
from services.common.geometry import Intersection
from tools.demo.live import LiveView, VehicleView, phase_of, render

INTER = Intersection.load(Path(__file__).resolve().parents[3] / "scenarios" / "astazero-intersection.yaml")
CID = 208  # deploy/demo test range 190-230


def test_phases_follow_the_path_position_and_mode() -> None:
    path = INTER.path("west_east")
    ent, ext, L = float(path.ca_entry), float(path.ca_exit), 4.6
    assert phase_of(None, L, ent, ext, 300, 1, 0.0) == "no data"
    assert phase_of(-350.0, L, ent, ext, 300, 1, 0.0) == "approaching"
    assert phase_of(-200.0, L, ent, ext, 300, 0, None) == "approaching"  # idle controller
    assert phase_of(-200.0, L, ent, ext, 300, 1, 3.0) == "cooperating"
    assert phase_of(-200.0, L, ent, ext, 300, 1, -0.3) == "settled"
    assert phase_of(-200.0, L, ent, ext, 300, 2, 0.1) == "fallback"
    assert phase_of(ent + 0.1, L, ent, ext, 300, 1, 0.0) == "crossing"
    assert phase_of(ext + L - 0.1, L, ent, ext, 300, 1, 0.0) == "crossing"  # rear still inside
    assert phase_of(ext + L + 0.1, L, ent, ext, 300, 5, 0.0) == "crossed"


def _view(*names: str) -> LiveView:
    paths = {"FH16": "south_north", "XC90": "west_east", "S90": "north_south"}
    vs = [VehicleView(n, 200 + i, paths[n], 4.6, False) for i, n in enumerate(names)]
    return LiveView(INTER, 300.0, vs, t_start=time.time())


def test_order_and_conflicts_from_occupancy() -> None:
    live = _view("FH16", "XC90", "S90")
    a, b, c = live.vehicles
    a.ca_enter_t, a.ca_exit_t = 20.0, 22.0
    b.ca_enter_t, b.ca_exit_t = 22.5, 24.0
    c.ca_enter_t = 23.9  # enters before XC90 has left: one overlap, and it is still inside
    assert live.crossing_order() == ["FH16", "XC90", "S90"]
    assert live.conflicts() == 1
    assert not live.all_crossed()
    c.ca_enter_t, c.ca_exit_t = 24.5, 26.0
    assert live.conflicts() == 0
    assert live.all_crossed()


def test_render_shows_every_vehicle_and_the_status_line() -> None:
    rows = [
        {
            "whoami": "FH16",
            "cid": 200,
            "distance": 120.0,
            "speed": 10.0,
            "mode": "passive",
            "rank": 0,
            "rtt_ms": 12.3,
            "link": 1,
            "phase": "cooperating",
        },
        {
            "whoami": "XC90",
            "cid": 201,
            "distance": None,
            "speed": None,
            "mode": None,
            "rank": -1,
            "rtt_ms": None,
            "link": 0,
            "phase": "no data",
        },
    ]
    lines = render(rows, t=12.34, order=["FH16"], conflicts=0)
    assert "12.3 s" in lines[0] and "FH16" in lines[0] and "conflicts: 0" in lines[0]
    assert "FH16" in lines[2] and "120.0 m" in lines[2] and "12.3 ms" in lines[2] and "cooperating" in lines[2]
    assert "XC90" in lines[3] and "link down" in lines[3] and "no data" in lines[3]


def test_a_real_od4_session_feeds_the_view() -> None:
    """Positions, speed, controller state and link status sent on CID 208 (127.0.0.1) reach the table."""
    ms = default_message_set()
    live = _view("XC90")
    v = live.vehicles[0]
    v.cid = CID
    ent = float(INTER.path("west_east").ca_entry)

    async def run() -> None:
        async with OD4Session(CID, mcast_if="127.0.0.1") as rx, OD4Session(CID, mcast_if="127.0.0.1") as tx:
            live.attach(rx, v)
            for p in (-150.0, ent + 1.0):
                lat, lon = INTER.wgs84_at("west_east", p)
                tx.send(ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=lat, longitude=lon), sender_stamp=0)
                tx.send(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=9.5), sender_stamp=1)
                tx.send(ms.new("cic.ControllerState", pathPosition=p, platoonRank=1, mode=1, spacingError=0.2))
                tx.send(ms.new("cic.LinkStatus", status=1, stateRtt=21.5))
                for _ in range(100):
                    await asyncio.sleep(0.01)
                    if v.p is not None and math.isclose(v.p, p, abs_tol=0.5) and v.rtt_ms is not None:
                        break
                if p < 0 and ent > p:
                    assert live.phase(v) == "settled"
            # a position from another sender (not gnss_proxy) is not the vehicle's own
            lat, lon = INTER.wgs84_at("west_east", 100.0)
            tx.send(ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=lat, longitude=lon), sender_stamp=7)
            await asyncio.sleep(0.1)

    asyncio.run(run())
    assert v.p == pytest.approx(ent + 1.0, abs=0.5)
    assert v.speed == pytest.approx(9.5)
    assert (v.mode, v.rank, v.rtt_ms, v.link) == (1, 1, pytest.approx(21.5), 1)
    assert v.ca_enter_t is not None and v.ca_exit_t is None
    assert live.phase(v) == "crossing"
    assert live.rows()[0]["distance"] == pytest.approx(-(ent + 1.0), abs=0.5)

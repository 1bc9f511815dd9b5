"""Metrics from recordings: .rec files written from a simulator run must give the simulator's own metrics."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from odvd import TimeStamp, default_message_set
from odvd.rec import RecordingWriter
from services.common.scenario import Scenario
from tools.analysis.metrics import SimResult, compute_metrics
from tools.analysis.recordings import crossing_metrics, load_track, read_track
from tools.sim.ideal import simulate

MS = default_message_set()


def _env(name: str, stamp: int, ts: TimeStamp, **fields: float) -> object:
    return MS.envelope(MS.new(name, **fields), sender_stamp=stamp, sample=ts)


REPO = Path(__file__).resolve().parents[3]
SCENARIO = Scenario.load(REPO / "scenarios" / "astazero.yaml")
T0 = 1_800_000_000.0  # sample time of t = 0


def _write(
    path: Path,
    sc: Scenario,
    name: str,
    t: np.ndarray,
    p: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    rank: int,
    *,
    shift: float = 0.0,
) -> None:
    vs = next(x for x in sc.vehicles if x.whoami == name)
    with RecordingWriter(path) as w:
        for k in range(0, len(t), 2):  # 50 Hz of CAN, 10 Hz of GNSS from a 100 Hz run
            ts = TimeStamp.from_float(T0 + t[k] + shift)
            w.write(_env("opendlv.proxy.GroundSpeedReading", 1, ts, groundSpeed=float(v[k])))
            w.write(_env("opendlv.proxy.AccelerationReading", 1, ts, accelerationX=float(a[k])))
            w.write(_env("cic.ControllerState", 3, ts, pathPosition=float(p[k]), platoonRank=rank, mode=1))
            if k % 10 == 0:
                lat, lon = sc.intersection.wgs84_at(vs.path, float(p[k]))
                w.write(_env("opendlv.proxy.GeodeticWgs84Reading", 0, ts, latitude=lat, longitude=lon))
                # someone else's position on the LAN must not count as the vehicle's
                w.write(_env("opendlv.proxy.GeodeticWgs84Reading", 9, ts, latitude=0.0, longitude=0.0))


@functools.cache
def _run() -> SimResult:
    return simulate(SCENARIO, duration_s=35.0)


def _tracks(tmp: Path, shifts: dict[str, float] | None = None) -> tuple[list, dict]:
    res = _run()
    want = compute_metrics(res)[0]
    ranks = {res.names[j]: r for r, j in enumerate(res.order[0])}
    tracks = []
    for i, vs in enumerate(SCENARIO.vehicles):
        f = tmp / f"{vs.whoami}.rec"
        p, v, a = res.p[:, 0, i], res.v[:, 0, i], res.a[:, 0, i]
        _write(f, SCENARIO, vs.whoami, res.t, p, v, a, ranks[vs.whoami], shift=(shifts or {}).get(vs.whoami, 0.0))
        tracks.append(
            load_track(
                f,
                vs.whoami,
                lambda la, lo, pn=vs.path: SCENARIO.intersection.path_position(pn, la, lo),
                controller_id=3,
            )
        )
    return tracks, want


def test_recordings_of_a_simulated_run_give_its_metrics(tmp_path: Path) -> None:
    tracks, want = _tracks(tmp_path)
    got = crossing_metrics(SCENARIO, tracks, t_start=T0).metrics
    assert set(want) <= set(got)
    assert got["crossing_order"] == want["crossing_order"] == ["FH16", "XC90", "S90"]
    assert got["ca_conflicts"] == want["ca_conflicts"] == 0
    assert got["virtual_platoon_order"] == want["virtual_platoon_order"]
    assert got["first_ca_entry_s"] == pytest.approx(want["first_ca_entry_s"], abs=0.11)
    for g, w in zip(got["ca_occupancy"], want["ca_occupancy"], strict=True):
        assert g["vehicle"] == w["vehicle"]
        assert g["enter_s"] == pytest.approx(w["enter_s"], abs=0.11)
        assert g["exit_s"] == pytest.approx(w["exit_s"], abs=0.11)
    assert got["min_gap_m"] == pytest.approx(want["min_gap_m"], abs=0.3)
    assert tracks[0].by_type["opendlv.proxy.GeodeticWgs84Reading"] == 2 * len(tracks[0].pos_t)


def test_an_overlap_in_the_recordings_is_a_conflict(tmp_path: Path) -> None:
    """S90's recording 2.5 s early: it enters the conflict area while XC90 is still inside."""
    tracks, _ = _tracks(tmp_path, shifts={"S90": -2.5})
    got = crossing_metrics(SCENARIO, tracks, t_start=T0).metrics
    assert got["ca_conflicts"] >= 1
    occ = {o["vehicle"]: o for o in got["ca_occupancy"]}
    assert occ["S90"]["enter_s"] < occ["XC90"]["exit_s"]


def test_a_cut_off_recording_still_reads_and_a_missing_vehicle_is_an_error(tmp_path: Path) -> None:
    tracks, _ = _tracks(tmp_path)
    f = tmp_path / "XC90.rec"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) - 7])  # the last write was interrupted
    xc90 = load_track(f, "XC90", lambda la, lo: SCENARIO.intersection.path_position("west_east", la, lo))
    assert 0 < len(xc90.pos_t) <= len(tracks[1].pos_t)
    with pytest.raises(ValueError, match="S90"):
        crossing_metrics(SCENARIO, [tracks[0], tracks[1]])


def test_what_is_not_a_position_or_a_number_is_left_out_and_counted(tmp_path: Path) -> None:
    """A fix that is NaN, infinite, out of range or exactly 0, 0 (a receiver without a fix), a NaN speed or
    acceleration and a relayed status at no position are left out, each counted; nothing read is NaN."""
    f = tmp_path / "x.rec"
    good = (57.78, 12.77)
    bad = [(math.nan, 12.77), (57.78, math.inf), (91.0, 12.77), (57.78, -180.5), (0.0, 0.0)]
    with RecordingWriter(f) as w:
        for k, (lat, lon) in enumerate([good, *bad, good]):
            ts = TimeStamp.from_float(T0 + k)
            w.write(_env("opendlv.proxy.GeodeticWgs84Reading", 0, ts, latitude=lat, longitude=lon))
            w.write(_env("opendlv.proxy.GroundSpeedReading", 1, ts, groundSpeed=math.nan if k == 1 else 5.0))
            w.write(_env("opendlv.proxy.AccelerationReading", 1, ts, accelerationX=math.inf if k == 2 else 0.1))
            status = {
                "whoami": "FH16",
                "latitude": lat,
                "longitude": lon,
                "length": 7.8,
                "sampleTimestamp": ts.to_micros(),
            }
            w.write(MS.envelope(MS.new("cic.NeighbourState", status=status, nodeId=1), sender_stamp=1, sample=ts))
    tr = read_track(f)
    assert (tr.dropped_fixes, tr.dropped_readings, tr.dropped_statuses) == (len(bad), 2, len(bad))
    assert tr.pos_t == [T0, T0 + len(bad) + 1] and (tr.lat, tr.lon) == ([good[0]] * 2, [good[1]] * 2)
    assert len(tr.speed_v) == len(tr.accel_a) == len(bad) + 1 and tr.neighbours["FH16"].lat == [good[0]] * 2
    assert all(math.isfinite(x) for x in [*tr.speed_v, *tr.accel_a])

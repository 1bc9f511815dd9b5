"""A crossing's metrics and figures from what the vehicles recorded (one .rec per vehicle).

Each vehicle's recording holds its LAN: gnss_proxy's ``GeodeticWgs84Reading`` (the position, projected on
the vehicle's path), can_proxy's ``GroundSpeedReading`` and ``AccelerationReading``, the controller's
``cic.ControllerState`` and comm_5g's ``cic.LinkStatus`` and ``cic.NeighbourState`` (the other vehicles' statuses
as Hermes relayed them: what :mod:`tools.analysis.report` tells a recording's vehicle by).  The series are
resampled on one time base
(sample timestamps, so the same for every vehicle) and handed to the simulator's own metrics
(:func:`tools.analysis.metrics.compute_metrics`) and figures
(:func:`tools.analysis.plots.plot_crossing`), so ``metrics.json`` has the keys ``cic sim`` writes.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from odvd import default_message_set
from odvd.errors import FrameError, UnknownMessageError
from odvd.rec import read_recording
from services.controller.law import LawConfig

__all__ = [
    "Crossing",
    "Neighbour",
    "RecordingError",
    "Track",
    "Vehicle",
    "crossing_metrics",
    "crossing_metrics_of",
    "load_track",
    "order_from_ranks",
    "read_track",
    "resample",
    "valid_fix",
]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
GRID_HZ = 20.0


class RecordingError(ValueError):
    """A file that is not an OD4 recording (its first frame does not decode)."""


def valid_fix(lat: float, lon: float) -> bool:
    """A WGS84 fix that can be a position: finite, in range, and not exactly 0, 0 (what a receiver without
    a fix, or a proxy that never had one, publishes)."""
    return (
        math.isfinite(lat)
        and math.isfinite(lon)
        and -90.0 <= lat <= 90.0
        and -180.0 <= lon <= 180.0
        and (lat, lon) != (0.0, 0.0)
    )


@dataclass
class Neighbour:
    """Another vehicle's statuses as comm_5g replayed them on this LAN (``cic.NeighbourState``)."""

    t: list[float] = field(default_factory=list)  # status.sampleTimestamp, s since the epoch (its clock)
    lat: list[float] = field(default_factory=list)
    lon: list[float] = field(default_factory=list)
    length: list[float] = field(default_factory=list)
    automation: list[int] = field(default_factory=list)


@dataclass
class Track:
    """The recorded series of one vehicle (times: sample timestamps, s since the epoch)."""

    whoami: str
    pos_t: list[float] = field(default_factory=list)
    pos_p: list[float] = field(default_factory=list)  # path positions, once projected (:meth:`project`)
    lat: list[float] = field(default_factory=list)  # the GNSS fixes of pos_t
    lon: list[float] = field(default_factory=list)
    speed_t: list[float] = field(default_factory=list)
    speed_v: list[float] = field(default_factory=list)
    accel_t: list[float] = field(default_factory=list)
    accel_a: list[float] = field(default_factory=list)
    rank_t: list[float] = field(default_factory=list)
    rank: list[int] = field(default_factory=list)
    modes: list[tuple[float, int]] = field(default_factory=list)  # mode changes
    rtt_ms: list[float] = field(default_factory=list)  # each LinkStatus' latest state RTT, scenario ms
    rtt_t: list[float] = field(default_factory=list)  # the sample time of each of rtt_ms
    update_t: list[float] = field(default_factory=list)  # when comm_5g put each cic.TrafficUpdate on the LAN
    controller_paths: dict[str, int] = field(default_factory=dict)  # ControllerState.path values, counted
    neighbours: dict[str, Neighbour] = field(default_factory=dict)  # by whoami
    envelopes: int = 0
    undecodable: int = 0
    dropped_fixes: int = 0  # own GNSS fixes left out: not a position (:func:`valid_fix`)
    dropped_readings: int = 0  # speed and acceleration readings left out: not a finite number
    dropped_statuses: int = 0  # relayed statuses left out: their position is not one (:func:`valid_fix`)
    by_type: dict[str, int] = field(default_factory=dict)
    stopped: str | None = None  # where and why reading stopped before the end of the file (a cut-off last frame)

    def project(self, project: Any) -> None:
        """Fill in the path positions: ``project(lat, lon)`` gives the path position of WGS84 fixes."""
        if self.lat:
            pos = np.asarray(project(np.asarray(self.lat), np.asarray(self.lon)), dtype=float)
            self.pos_p = [float(x) for x in pos]
        else:
            self.pos_p = []


def load_track(
    rec: str | Path,
    whoami: str,
    project: Any,
    *,
    gnss_id: int = 0,
    can_id: int = 1,
    controller_id: int | None = None,
) -> Track:
    """Read one vehicle's recording.  ``project(lat, lon)`` gives the path position of a WGS84 fix."""
    tr = read_track(rec, whoami, gnss_id=gnss_id, can_id=can_id, controller_id=controller_id)
    tr.project(project)
    return tr


def read_track(
    rec: str | Path,
    whoami: str = "",
    *,
    gnss_id: int = 0,
    can_id: int = 1,
    controller_id: int | None = None,
) -> Track:
    """Read one vehicle's recording, without path positions (:meth:`Track.project` adds them).

    Raises RecordingError if the file does not start with an OD4 frame, OSError if it cannot be read.  A frame
    that does not decode further on ends the reading there (``Track.stopped`` says where), as cluon-replay
    does with a file whose last write was interrupted.  A GNSS fix or a relayed status whose position is not
    one (:func:`valid_fix`), and a speed or acceleration that is not a finite number, are left out and
    counted (``Track.dropped_*``): nothing read is NaN.
    """
    ms = default_message_set()
    ids = {
        name: ms.id_of(name)
        for name in (
            "opendlv.proxy.GeodeticWgs84Reading",
            "opendlv.proxy.GroundSpeedReading",
            "opendlv.proxy.AccelerationReading",
            "cic.ControllerState",
            "cic.LinkStatus",
            "cic.NeighbourState",
        )
    }
    id_update = ms.id_of("cic.TrafficUpdate")
    tr = Track(whoami)
    lat: list[float] = []
    lon: list[float] = []
    gnss_speed: list[tuple[float, float]] = []
    last_mode: int | None = None
    envelopes = read_recording(rec, strict=True)
    while True:
        try:
            env = next(envelopes)
        except StopIteration:
            break
        except FrameError as exc:
            if tr.envelopes == 0:
                raise RecordingError(f"{rec}: not an OD4 recording (no OD4 frame at its start: {exc})") from exc
            tr.stopped = str(exc)
            log.warning("recording %s: stopped after %d envelopes: %s", rec, tr.envelopes, exc)
            break
        tr.envelopes += 1
        dt = env.data_type
        try:
            name = ms.name_of(dt)
        except UnknownMessageError:
            tr.undecodable += 1
            continue
        tr.by_type[name] = tr.by_type.get(name, 0) + 1
        if dt == id_update:
            tr.update_t.append(env.sent.to_float())
            continue
        if dt not in ids.values():
            continue
        try:
            msg = ms.unpack(env)
        except (FrameError, UnknownMessageError):
            tr.undecodable += 1
            continue
        t = env.sample.to_float()
        if dt == ids["opendlv.proxy.GeodeticWgs84Reading"] and env.sender_stamp == gnss_id:
            la, lo = float(msg.latitude), float(msg.longitude)
            if not valid_fix(la, lo):
                tr.dropped_fixes += 1
                continue
            tr.pos_t.append(t)
            lat.append(la)
            lon.append(lo)
        elif dt == ids["opendlv.proxy.GroundSpeedReading"] and env.sender_stamp in (can_id, gnss_id):
            v = float(msg.groundSpeed)
            if not math.isfinite(v):
                tr.dropped_readings += 1
            elif env.sender_stamp == can_id:
                tr.speed_t.append(t)
                tr.speed_v.append(v)
            else:
                gnss_speed.append((t, v))
        elif dt == ids["opendlv.proxy.AccelerationReading"] and env.sender_stamp == can_id:
            acc = float(msg.accelerationX)
            if not math.isfinite(acc):
                tr.dropped_readings += 1
                continue
            tr.accel_t.append(t)
            tr.accel_a.append(acc)
        elif dt == ids["cic.ControllerState"] and (controller_id is None or env.sender_stamp == controller_id):
            tr.rank_t.append(t)
            tr.rank.append(int(msg.platoonRank))
            if int(msg.mode) != last_mode:
                last_mode = int(msg.mode)
                tr.modes.append((t, last_mode))
            if msg.path:
                tr.controller_paths[str(msg.path)] = tr.controller_paths.get(str(msg.path), 0) + 1
        elif dt == ids["cic.LinkStatus"]:
            rtt = float(msg.stateRtt)
            if math.isfinite(rtt) and rtt > 0:
                tr.rtt_ms.append(rtt)  # comm_5g's clock runs at the scenario's rate: scenario ms
                tr.rtt_t.append(t)
        elif dt == ids["cic.NeighbourState"]:
            st = msg.status
            if st.whoami and st.sampleTimestamp > 0:
                if not valid_fix(float(st.latitude), float(st.longitude)):
                    tr.dropped_statuses += 1
                    continue
                nb = tr.neighbours.setdefault(str(st.whoami), Neighbour())
                nb.t.append(st.sampleTimestamp * 1e-6)
                nb.lat.append(float(st.latitude))
                nb.lon.append(float(st.longitude))
                nb.length.append(float(st.length))
                nb.automation.append(int(st.automation))
    if lat:
        order = np.argsort(np.asarray(tr.pos_t), kind="stable")
        tr.pos_t = [tr.pos_t[i] for i in order]
        tr.lat = [lat[i] for i in order]
        tr.lon = [lon[i] for i in order]
    if not tr.speed_t and gnss_speed:  # no CAN speed: the receiver's
        tr.speed_t, tr.speed_v = [t for t, _ in gnss_speed], [v for _, v in gnss_speed]
    return tr


def resample(t: FloatArray, ts: Sequence[float], xs: Sequence[float]) -> FloatArray:
    """Linear interpolation of (ts, xs) onto t, holding the end values (NaN if there is no sample)."""
    if not ts:
        return np.full(t.shape, np.nan)
    order = np.argsort(np.asarray(ts, dtype=float), kind="stable")
    tt = np.asarray(ts, dtype=float)[order]
    xx = np.asarray(xs, dtype=float)[order]
    return np.interp(t, tt, xx)


@dataclass
class Crossing:
    metrics: dict[str, Any]
    t: FloatArray
    p: FloatArray  # (S, N)
    v: FloatArray
    a: FloatArray
    order: list[int]
    t0: float  # s since the epoch of t = 0


@dataclass(frozen=True)
class Vehicle:
    """What the metrics need to know of a recorded vehicle besides its track."""

    whoami: str
    path: str  # the intersection's path it drove
    length: float  # m
    human: bool = False  # human-driven (a member that does not actuate)


def crossing_metrics(scenario: Any, tracks: Sequence[Track], *, t_start: float | None = None) -> Crossing:
    """The simulator's metrics of a recorded crossing of ``scenario`` (a ``services.common.scenario.Scenario``):
    :func:`crossing_metrics_of` with its vehicles, intersection and law."""
    vehicles = [Vehicle(v.whoami, v.path, float(v.length), bool(v.human)) for v in scenario.vehicles]
    law = LawConfig.from_mapping(scenario.law, source=scenario.source)
    return crossing_metrics_of(scenario.intersection, vehicles, law, tracks, t_start=t_start)


def crossing_metrics_of(
    intersection: Any,
    vehicles: Sequence[Vehicle],
    law: LawConfig,
    tracks: Sequence[Track],
    *,
    t_start: float | None = None,
) -> Crossing:
    """The simulator's metrics of a recorded crossing (``intersection``: a ``services.common.geometry.Intersection``;
    ``tracks`` with path positions, matched to ``vehicles`` by whoami).

    ``t_start`` (s since the epoch) is time zero; default: the first position sample of any vehicle.
    Raises ValueError if a vehicle has no positions.
    """
    from services.controller.platoon import MemberInfo, virtual_platoon_order
    from tools.analysis.metrics import SimResult, compute_metrics

    names = [v.whoami for v in vehicles]
    by_name = {tr.whoami: tr for tr in tracks}
    missing = [n for n in names if not by_name.get(n) or not by_name[n].pos_t]
    if missing:
        raise ValueError(f"no recorded positions of {', '.join(missing)}")
    trs = [by_name[n] for n in names]
    t0 = min(tr.pos_t[0] for tr in trs) if t_start is None else t_start
    t1 = min(tr.pos_t[-1] for tr in trs)
    if t1 <= t0:
        raise ValueError("the recordings do not overlap in time")
    grid = np.arange(t0, t1, 1.0 / GRID_HZ)
    p = np.stack([resample(grid, tr.pos_t, tr.pos_p) for tr in trs], axis=1)
    v = np.stack([resample(grid, tr.speed_t, tr.speed_v) for tr in trs], axis=1)
    for i in range(len(trs)):  # no speed recorded: differentiate the positions
        if np.isnan(v[:, i]).all():
            v[:, i] = np.gradient(p[:, i], grid)
    a = np.empty_like(v)
    for i, tr in enumerate(trs):
        a[:, i] = resample(grid, tr.accel_t, tr.accel_a) if tr.accel_t else np.gradient(v[:, i], grid)
    paths = [intersection.path(vs.path) for vs in vehicles]
    length = np.array([vs.length for vs in vehicles], dtype=float)
    ca_entry = np.array([float(pth.ca_entry) for pth in paths])
    ca_exit = np.array([float(pth.ca_exit) for pth in paths])
    # the platoon order the controllers used: their ranks when all of them had one; else from the start
    order = _recorded_order(trs)
    if order is None:
        infos = [MemberInfo(n, float(p[0, i]), float(length[i]), float(ca_exit[i])) for i, n in enumerate(names)]
        order = [names.index(w) for w in virtual_platoon_order(infos)]
    t = grid - t0
    res = SimResult(
        t=t,
        p=p[:, None, :],
        v=v[:, None, :],
        a=a[:, None, :],
        u=a[:, None, :],
        order=np.asarray([order], dtype=np.intp),
        names=names,
        length=length,
        human=np.array([vs.human for vs in vehicles], dtype=bool),
        ca_entry=ca_entry,
        ca_exit=ca_exit,
        p0=p[:1],
        v0=v[:1],
        law=law,
    )
    metrics = compute_metrics(res)[0]
    return Crossing(metrics, t, p, v, a, order, float(t0))


def _recorded_order(trs: Sequence[Track]) -> list[int] | None:
    """Vehicle indices by the controllers' platoonRank, at the first time every vehicle had a rank >= 0."""
    if any(not tr.rank_t for tr in trs):
        return None
    return order_from_ranks([(tr.rank_t, tr.rank) for tr in trs])


def order_from_ranks(series: Sequence[tuple[Sequence[float], Sequence[int]]]) -> list[int] | None:
    """The platoon order the controllers agreed on: vehicle indices by rank at the first time every
    vehicle's latest rank (``(times, ranks)`` per vehicle, -1: none) was >= 0 and the ranks were 0..N-1."""
    arrs = [(np.asarray(ts, dtype=float), np.asarray(rk, dtype=int)) for ts, rk in series]
    if any(ts.size == 0 for ts, _ in arrs):
        return None
    candidates = sorted({float(t) for ts, rk in arrs for t in ts[rk >= 0]})
    for t in candidates:
        ranks = []
        for ts, rk in arrs:
            i = int(np.searchsorted(ts, t, side="right")) - 1
            if i < 0 or rk[i] < 0:
                break
            ranks.append(int(rk[i]))
        else:
            if sorted(ranks) == list(range(len(arrs))):
                return [int(i) for i in np.argsort(ranks)]
    return None

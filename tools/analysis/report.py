"""``cic report``: ``metrics.json`` and the figures of a crossing from its recordings, ours or a vehicle's.

    cic report RUN_DIR | FILE.rec... (--intersection FILE | --scenario FILE | both) [--out DIR] [--no-plots]
               [--gnss-id N] [--can-id N] [--controller-id N]

A RUN_DIR means every ``*.rec`` in it (``cic demo`` writes ``<WHOAMI>.rec`` per vehicle).  A .rec is OD4
frames back to back, as ``cic od4 record`` and libcluon's ``cluon-OD4toStdout --cid=N > F.rec`` both write it
(libcluon's recorder fills in ``received`` with its own receive time; nothing here reads ``received``).

With ``--scenario`` the law settings and every vehicle's path, length and automation are the scenario's, and
so is the intersection: ``--intersection`` may be left out, and if given it must be the scenario's (the same
name, centre, conflict area and paths; exit code 2 otherwise).
Without it the law is :class:`~services.controller.law.LawConfig`'s defaults, and each recording tells:

* its vehicle's whoami: the other vehicles' recordings carry its status as Hermes relayed it
  (``cic.NeighbourState``, never replayed on its own LAN); the one whose positions lie on this recording's GNSS
  track (median within :data:`SAME_VEHICLE_MAX_M`) is it.  With no such status: the file's name;
* its path: the one its controller drove (``cic.ControllerState.path``), else the one the controller's own
  matching (:func:`~services.controller.core.match_path`, with the track's direction of motion as the heading)
  gives along its GNSS track: the nearest path it moved forward along; either way that track must lie within
  :data:`NEAREST_PATH_MAX_M` of it;
* its length: what it published to Hermes (``VehicleStatus.length`` in the others' recordings), else
  :data:`DEFAULT_LENGTH_M`; human-driven if it said so (``automation`` 2) or its controller was passive (mode 4).

A GNSS fix that is not a position (not finite, out of range, or exactly 0, 0: a receiver without a fix), a
speed or acceleration that is not finite and a relayed status at no position are left out as the recording is
read; ``metrics.json`` is strict JSON (what is undefined is ``null``, never ``NaN``).

``metrics.json`` names, for every vehicle, where each of these came from, and how many fixes, readings and
relayed statuses its recording had that were left out (``dropped_fixes``, ``dropped_readings``,
``dropped_statuses``).  The analysis is :func:`analyse_recordings`, which ``cic demo`` runs on its own
recordings too (one code path).

Exit code 0; 2 for input it cannot analyse (a file that is no recording, a recording with no GNSS fix that is a
position, a path the intersection does not have), with a message that names the file and the problem.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from odvd.flags import normalise_flags
from services.common import lan
from services.controller.law import LawConfig
from tools.analysis.recordings import RecordingError, Track, Vehicle, crossing_metrics_of, read_track

__all__ = [
    "DEFAULT_LENGTH_M",
    "NEAREST_PATH_MAX_M",
    "SAME_VEHICLE_MAX_M",
    "RecordedVehicle",
    "ReportError",
    "analyse_recordings",
    "find_recordings",
    "identify",
    "main",
    "read_tracks",
    "report",
]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

DEFAULT_LENGTH_M = 4.6  # m, a passenger car (the scenario's XC90 and S90), for a vehicle that never said
NEAREST_PATH_MAX_M = 10.0  # m, median distance of a GNSS track to its path; further: on none of the paths
SAME_VEHICLE_MAX_M = 5.0  # m, median distance of a relayed status to a GNSS track at the same times: one vehicle
MIN_MATCHES = 5  # relayed statuses within the track's time span, at least, to tell a vehicle by them
HUMAN = 2  # cic automation: human-driven
PASSIVE = 4  # cic.ControllerState.mode: passive (human-driven)
_TRACK_POINTS = 400  # GNSS fixes of a track used to find its path (evenly spaced)


class ReportError(ValueError):
    """Input ``cic report`` cannot analyse; the message names the file and the problem."""


@dataclass(frozen=True)
class RecordedVehicle:
    """A recording and the vehicle it is of; ``found`` says where each fact came from."""

    recording: Path
    vehicle: Vehicle
    found: Mapping[str, str]  # {"whoami" | "path" | "length" | "human": "scenario" | "neighbour states" | ...}
    path_distance_m: float | None = None  # median distance of the GNSS track to the path


# --- inputs ---------------------------------------------------------------------------------------


def find_recordings(inputs: Sequence[str | Path]) -> list[Path]:
    """The recordings named: every ``*.rec`` of a folder (sorted), files as given.  ReportError if none."""
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            recs = sorted(p.glob("*.rec"))
            if not recs:
                raise ReportError(f"{p}: no *.rec recordings in this folder")
            out += recs
        elif p.is_file():
            out.append(p)
        else:
            raise ReportError(f"{p}: no such file or folder")
    if not out:
        raise ReportError("no recordings given")
    dupes = [str(p) for p, n in Counter(x.resolve() for x in out).items() if n > 1]
    if dupes:
        raise ReportError(f"a recording given twice: {', '.join(dupes)}")
    return out


def read_tracks(
    recordings: Sequence[Path], *, gnss_id: int = lan.GNSS, can_id: int = lan.CAN, controller_id: int | None = None
) -> list[Track]:
    """Every recording's track (no whoami, no path positions yet).  ReportError for a file that is not a
    recording, cannot be read, or has no GNSS fix from ``gnss_id`` that is a position (the others are left
    out and counted: ``Track.dropped_fixes``)."""
    tracks = []
    for rec in recordings:
        try:
            tr = read_track(rec, gnss_id=gnss_id, can_id=can_id, controller_id=controller_id)
        except RecordingError as exc:
            raise ReportError(str(exc)) from exc
        except OSError as exc:
            raise ReportError(f"{rec}: cannot read it: {exc.strerror or exc}") from exc
        if tr.envelopes == 0:
            raise ReportError(f"{rec}: empty (no OD4 frame)")
        if not tr.pos_t and tr.dropped_fixes:
            raise ReportError(
                f"{rec}: no valid GNSS fix: all {tr.dropped_fixes} fixes from senderStamp {gnss_id} are not a "
                "position (not a finite number, out of range, or 0, 0: a receiver without a fix), so the vehicle "
                "cannot be placed on the intersection"
            )
        if not tr.pos_t:
            seen = ", ".join(f"{k} x{n}" for k, n in sorted(tr.by_type.items())) or "nothing it can decode"
            raise ReportError(
                f"{rec}: no GNSS fix (opendlv.proxy.GeodeticWgs84Reading from senderStamp {gnss_id}), so the "
                f"vehicle cannot be placed on the intersection; it holds {seen}"
            )
        if tr.dropped_fixes:
            log.warning("recording %s: %d GNSS fixes that are not a position left out", rec, tr.dropped_fixes)
        tracks.append(tr)
    return tracks


# --- which vehicle each recording is of ----------------------------------------------------------


def _enu_of_track(intersection: Any, tr: Track) -> tuple[FloatArray, FloatArray]:
    e, n = intersection.to_enu(np.asarray(tr.lat, dtype=float), np.asarray(tr.lon, dtype=float))
    return np.asarray(e, dtype=float), np.asarray(n, dtype=float)


def _path_distance(intersection: Any, path_name: str, e: FloatArray, n: FloatArray) -> float:
    """Median distance (m) of ENU points to a path of the intersection."""
    pth = intersection.path(path_name)
    s = np.asarray(pth.project(e, n), dtype=float)
    pe, pn = pth.position_at(s)
    return float(np.median(np.hypot(e - np.asarray(pe, dtype=float), n - np.asarray(pn, dtype=float))))


def _match_neighbours(intersection: Any, tracks: Sequence[Track]) -> list[tuple[str, float]]:
    """``(whoami, median m)`` of the relayed status that lies on each track (``("", inf)``: none)."""
    out: list[tuple[str, float]] = []
    for i, tr in enumerate(tracks):
        t = np.asarray(tr.pos_t, dtype=float)
        e, n = _enu_of_track(intersection, tr)
        own_neighbours = set(tr.neighbours)  # comm_5g never replays its own vehicle's status
        dists: dict[str, list[float]] = {}
        for j, other in enumerate(tracks):
            if j == i:
                continue
            for who, nb in other.neighbours.items():
                if who in own_neighbours:
                    continue
                nt = np.asarray(nb.t, dtype=float)
                inside = (nt >= t[0]) & (nt <= t[-1])
                if not inside.any():
                    continue
                ne, nn = intersection.to_enu(np.asarray(nb.lat)[inside], np.asarray(nb.lon)[inside])
                d = np.hypot(np.interp(nt[inside], t, e) - ne, np.interp(nt[inside], t, n) - nn)
                dists.setdefault(who, []).extend(float(x) for x in d)
        best = ("", float("inf"))
        for who, d in dists.items():
            med = float(np.median(d))
            if len(d) >= MIN_MATCHES and med <= SAME_VEHICLE_MAX_M and med < best[1]:
                best = (who, med)
        out.append(best)
    return out


def identify(
    recordings: Sequence[Path],
    tracks: Sequence[Track],
    intersection: Any,
    *,
    scenario: Any | None = None,
) -> list[RecordedVehicle]:
    """The vehicle of each recording (see the module doc), with where each fact came from; sets each track's
    whoami.  ReportError if two recordings are of one vehicle, a scenario vehicle cannot be told, a path is
    not the intersection's, or a GNSS track lies on none of its paths."""
    matched = _match_neighbours(intersection, tracks)
    in_scenario = {v.whoami: v for v in scenario.vehicles} if scenario is not None else {}
    out: list[RecordedVehicle] = []
    for rec, tr, (who, _dist) in zip(recordings, tracks, matched, strict=True):
        found: dict[str, str] = {}
        if who and (scenario is None or who in in_scenario):
            whoami, found["whoami"] = who, "neighbour states"
        elif scenario is None or rec.stem in in_scenario:
            whoami, found["whoami"] = rec.stem, "file name"
        else:
            raise ReportError(
                f"{rec}: which of the scenario's vehicles ({', '.join(in_scenario)}) is it? No other recording "
                "relays a status that lies on its GNSS track, and its file name is none of theirs"
            )
        e, n = _enu_of_track(intersection, tr)
        if whoami in in_scenario:
            vs = in_scenario[whoami]
            path, found["path"] = vs.path, "scenario"
            length, found["length"] = float(vs.length), "scenario"
            human, found["human"] = bool(vs.human), "scenario"
            if path not in intersection.paths:
                raise ReportError(
                    f"{rec}: the scenario's {whoami} drives path {path!r}, which {intersection.source} does not have "
                    f"(its paths: {', '.join(intersection.paths)})"
                )
        else:
            path, found["path"] = _path_of(rec, tr, intersection, e, n)
            length, human = DEFAULT_LENGTH_M, False
            found["length"], found["human"] = "default", "default"
            statuses = [o.neighbours[whoami] for o in tracks if o is not tr and whoami in o.neighbours]
            lengths = [x for nb in statuses for x in nb.length if math.isfinite(x) and x > 0]
            if lengths:
                length, found["length"] = round(float(np.median(lengths)), 3), "neighbour states"
            automations = [a for nb in statuses for a in nb.automation]
            if automations:
                human, found["human"] = Counter(automations).most_common(1)[0][0] == HUMAN, "neighbour states"
            elif any(m == PASSIVE for _, m in tr.modes):
                human, found["human"] = True, "controller"
        k = max(1, len(e) // _TRACK_POINTS)
        dist = _path_distance(intersection, path, e[::k], n[::k])
        if dist > NEAREST_PATH_MAX_M:
            raise ReportError(
                f"{rec}: its GNSS track is on none of {intersection.source}'s paths: median {dist:.0f} m from "
                f"{path!r} (at most {NEAREST_PATH_MAX_M:g} m); is it this intersection's recording?"
            )
        tr.whoami = whoami
        out.append(RecordedVehicle(rec, Vehicle(whoami, path, length, human), found, round(dist, 3)))
    seen = Counter(rv.vehicle.whoami for rv in out)
    twice = [w for w, c in seen.items() if c > 1]
    if twice:
        files = ", ".join(str(rv.recording) for rv in out if rv.vehicle.whoami in twice)
        raise ReportError(f"{', '.join(twice)}: more than one recording of the same vehicle ({files})")
    return out


def _path_of(rec: Path, tr: Track, intersection: Any, e: FloatArray, n: FloatArray) -> tuple[str, str]:
    """The path the controller said it drove, else the one the controller's own matching
    (:func:`~services.controller.core.match_path`) gives most often along the GNSS track, driving in its
    direction of motion: a path it moved forward along (two directions of one road are two paths on one line;
    only one of them has the track's direction).  A track that never moved far enough to have a direction
    gets the nearest path, ``"nearest path (ambiguous)"`` when another one fits as well."""
    from services.controller.core import match_path

    if tr.controller_paths:
        name = max(tr.controller_paths.items(), key=lambda kv: kv[1])[0]
        if name not in intersection.paths:
            raise ReportError(
                f"{rec}: its controller drove path {name!r}, which {intersection.source} does not have "
                f"(its paths: {', '.join(intersection.paths)})"
            )
        return name, "controller"
    headings = _motion_headings(e, n)
    k = max(1, len(e) // _TRACK_POINTS)
    clear: Counter[str] = Counter()  # matches no other path explains about as well
    ambiguous: Counter[str] = Counter()
    for i in range(0, len(e), k):
        m = match_path(intersection, float(e[i]), float(n[i]), headings[i])
        if m is not None:
            (ambiguous if m.ambiguous else clear)[m.name] += 1
    votes = clear or ambiguous
    if not votes:
        raise ReportError(f"{rec}: {intersection.source} has no paths")
    name = min(votes, key=lambda nm: (-votes[nm], nm))
    return name, "nearest path" if clear else "nearest path (ambiguous)"


def _motion_headings(e: FloatArray, n: FloatArray) -> list[float | None]:
    """The direction of motion at each ENU point (rad clockwise from north), as the controller takes it
    without a GNSS heading: over the last :data:`~services.controller.core.MOTION_HEADING_M` moved (None
    until the track has moved that far)."""
    from services.controller.core import MOTION_HEADING_M

    out: list[float | None] = []
    heading: float | None = None
    ae, an = (float(e[0]), float(n[0])) if len(e) else (0.0, 0.0)
    for x, y in zip(e.tolist(), n.tolist(), strict=True):
        if math.hypot(x - ae, y - an) >= MOTION_HEADING_M:
            heading, ae, an = math.atan2(x - ae, y - an), x, y
        out.append(heading)
    return out


# --- the analysis ----------------------------------------------------------------------------------


def analyse_recordings(
    vehicles: Sequence[RecordedVehicle],
    tracks: Sequence[Track],
    intersection: Any,
    law: LawConfig,
    out: Path,
    *,
    name: str | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """The metrics of recorded tracks (``tracks[i]`` of ``vehicles[i]``, whoami set) and, with ``plots``, the
    figures in ``out``: the part of ``metrics.json`` that ``cic report`` and ``cic demo`` share."""
    vs = [rv.vehicle for rv in vehicles]
    for rv, tr in zip(vehicles, tracks, strict=True):
        if tr.whoami != rv.vehicle.whoami:
            raise ValueError(f"track of {tr.whoami!r} given for {rv.vehicle.whoami!r}")
        tr.project(lambda la, lo, pn=rv.vehicle.path: intersection.path_position(pn, la, lo))
    crossing = crossing_metrics_of(intersection, vs, law, tracks)
    rates = {tr.whoami: _rate_hz(tr.update_t) for tr in tracks}
    rtts = {tr.whoami: _rtt_summary(tr.rtt_ms) for tr in tracks}
    measured_rates = sorted(r for r in rates.values() if r is not None)
    measured_rtts = sorted(float(r["p50"]) for r in rtts.values() if r["p50"] is not None)
    metrics: dict[str, Any] = {
        "scenario": name,
        "law": {k: getattr(law, k) for k in law.__dataclass_fields__},
        "comm": {
            # what the vehicles saw: traffic updates on their LAN, and comm_5g's state RTT (scenario time)
            "update_rate_hz_measured": measured_rates[len(measured_rates) // 2] if measured_rates else None,
            "state_rtt_ms_measured": measured_rtts[len(measured_rtts) // 2] if measured_rtts else None,
        },
        "source": "recordings",
        **crossing.metrics,
        "vehicles": {
            tr.whoami: {
                "recording": rv.recording.name,
                "path": rv.vehicle.path,
                "length": rv.vehicle.length,
                "human": rv.vehicle.human,
                "found": dict(rv.found),
                "path_distance_m": rv.path_distance_m,
                "envelopes": tr.envelopes,
                "undecodable": tr.undecodable,
                "stopped": tr.stopped,
                "positions": len(tr.pos_t),
                "dropped_fixes": tr.dropped_fixes,
                "dropped_readings": tr.dropped_readings,
                "dropped_statuses": tr.dropped_statuses,
                "state_rtt_ms": rtts[tr.whoami],
                "update_rate_hz": rates[tr.whoami],
                "modes": [{"t": round(t - crossing.t0, 3), "mode": m} for t, m in tr.modes][:50],
            }
            for tr, rv in zip(tracks, vehicles, strict=True)
        },
    }
    if plots:
        from tools.analysis.plots import plot_ca_occupancy, plot_crossing, plot_state_rtt

        names = [v.whoami for v in vs]
        paths = [intersection.path(v.path) for v in vs]
        files = plot_crossing(
            crossing.t,
            crossing.p,
            crossing.v,
            crossing.a,
            names,
            [v.length for v in vs],
            [float(p.ca_entry) for p in paths],
            [float(p.ca_exit) for p in paths],
            out,
            order=crossing.order,
            law_cfg=law,
            human=[v.human for v in vs],
            title=f"recorded: virtual platoon {' > '.join(names[i] for i in crossing.order)}",
        )
        rtt = {tr.whoami: ([t - crossing.t0 for t in tr.rtt_t], tr.rtt_ms) for tr in tracks}
        files.append(plot_state_rtt(rtt, out))
        t_end = float(crossing.t[-1]) if len(crossing.t) else 0.0
        files.append(plot_ca_occupancy(crossing.metrics["ca_occupancy"], t_end, out))
        metrics["plots"] = [f.name for f in files]
    return metrics


def _rate_hz(times: Sequence[float]) -> float | None:
    """Messages per (scenario) second over the recording."""
    if len(times) < 2:
        return None
    span = max(times) - min(times)
    return round((len(times) - 1) / span, 3) if span > 0 else None


def _rtt_summary(values: Sequence[float]) -> dict[str, float | int | None]:
    if not values:
        return {"count": 0, "p50": None, "p99": None, "max": None}
    from services.common.stats import percentile

    srt = sorted(values)
    return {
        "count": len(srt),
        "p50": round(percentile(srt, 50), 3),
        "p99": round(percentile(srt, 99), 3),
        "max": round(srt[-1], 3),
    }


def report(
    inputs: Sequence[str | Path],
    intersection_file: str | Path | None,
    out: Path,
    *,
    scenario_file: str | Path | None = None,
    plots: bool = True,
    gnss_id: int = lan.GNSS,
    can_id: int = lan.CAN,
    controller_id: int | None = None,
) -> dict[str, Any]:
    """``cic report``: read, identify, analyse; writes ``out/metrics.json`` (and the figures) and returns it.
    ``intersection_file`` may be None with a ``scenario_file`` (its intersection); given both, they must be
    one intersection.  ReportError (and the intersection's or scenario's own errors, both ValueErrors) for
    bad input."""
    from services.common.geometry import Intersection
    from services.common.scenario import Scenario

    scenario = Scenario.load(scenario_file) if scenario_file is not None else None
    if intersection_file is not None:
        intersection = Intersection.load(intersection_file)
    elif scenario is not None:
        intersection = scenario.intersection
    else:
        raise ReportError("which intersection? Give --intersection FILE, or --scenario FILE (its intersection)")
    if scenario is not None:
        diff = _intersection_difference(intersection, scenario.intersection)
        if diff:
            raise ReportError(
                f"--intersection {intersection.source} is not the intersection of --scenario {scenario.source} "
                f"({scenario.intersection.source}): {diff}; leave --intersection out to use the scenario's"
            )
    law = LawConfig.from_mapping(scenario.law, source=scenario.source) if scenario is not None else LawConfig()
    recordings = find_recordings(inputs)
    tracks = read_tracks(recordings, gnss_id=gnss_id, can_id=can_id, controller_id=controller_id)
    vehicles = identify(recordings, tracks, intersection, scenario=scenario)
    vehicles, tracks = _in_order(vehicles, tracks, intersection, scenario)
    out.mkdir(parents=True, exist_ok=True)
    try:
        metrics = analyse_recordings(
            vehicles, tracks, intersection, law, out, name=scenario.name if scenario else None, plots=plots
        )
    except ValueError as exc:  # the recordings do not overlap in time, ...
        raise ReportError(f"cannot analyse these recordings together: {exc}") from exc
    metrics["intersection"] = str(intersection_file) if intersection_file is not None else intersection.source
    metrics["recordings"] = [str(p) for p in recordings]
    try:
        text = json.dumps(metrics, indent=2, allow_nan=False)  # strict JSON: what can be undefined is null
    except ValueError as exc:
        raise ReportError(f"a metric is not a finite number ({exc}); metrics.json is not written") from exc
    (out / "metrics.json").write_text(text, encoding="utf-8")
    return metrics


def _intersection_difference(a: Any, b: Any) -> str | None:
    """How intersection ``b`` differs from ``a`` in what the analysis reads (its name, centre, conflict area
    and paths); None: it does not."""
    if a.name != b.name:
        return f"named {a.name!r}, not {b.name!r}"
    if not np.allclose(tuple(a.centre), tuple(b.centre), rtol=0.0, atol=1e-9):
        return f"centred at {tuple(a.centre)}, not {tuple(b.centre)}"
    if a.conflict_area.shape != b.conflict_area.shape or not np.allclose(a.conflict_area, b.conflict_area):
        return "another conflict area"
    if set(a.paths) != set(b.paths):
        return f"paths {', '.join(a.paths)}, not {', '.join(b.paths)}"
    for name, pth in a.paths.items():
        other = b.paths[name].points
        if pth.points.shape != other.shape or not np.allclose(pth.points, other):
            return f"another path {name!r}"
    return None


def _in_order(
    vehicles: Sequence[RecordedVehicle], tracks: Sequence[Track], intersection: Any, scenario: Any | None
) -> tuple[list[RecordedVehicle], list[Track]]:
    """The scenario's vehicle order; without a scenario, closest to the centre first when the first of them
    has a fix (the order a scenario lists them in, and :func:`~tools.analysis.plots.plot_crossing`'s default)."""
    if scenario is not None:
        rank = {v.whoami: i for i, v in enumerate(scenario.vehicles)}
        key = [float(rank.get(rv.vehicle.whoami, len(rank))) for rv in vehicles]
    else:
        t0 = min(tr.pos_t[0] for tr in tracks)
        key = []
        for rv, tr in zip(vehicles, tracks, strict=True):
            ps = intersection.path_position(rv.vehicle.path, np.asarray(tr.lat), np.asarray(tr.lon))
            p = float(np.interp(t0, np.asarray(tr.pos_t, dtype=float), np.asarray(ps, dtype=float)))
            key.append(-p)
    idx = sorted(range(len(vehicles)), key=lambda i: key[i])
    return [vehicles[i] for i in idx], [tracks[i] for i in idx]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cic report", description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("inputs", nargs="+", metavar="RUN_DIR | FILE.rec", help="a run folder (its *.rec) or recordings")
    p.add_argument(
        "--intersection",
        type=Path,
        default=None,
        help="the intersection file the vehicles crossed (default: the scenario's; without --scenario: needed)",
    )
    p.add_argument(
        "--scenario", type=Path, default=None, help="scenario file: law settings, the vehicles, the intersection"
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/report-<date>-<time>)")
    p.add_argument("--no-plots", action="store_true", help="metrics.json only")
    p.add_argument("--gnss-id", type=int, default=lan.GNSS, help=f"senderStamp of the GNSS fixes (default {lan.GNSS})")
    p.add_argument("--can-id", type=int, default=lan.CAN, help=f"senderStamp of CAN speed/accel (default {lan.CAN})")
    p.add_argument("--controller-id", type=int, default=None, help="senderStamp of cic.ControllerState (default: any)")
    return p


def main(argv: Sequence[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(normalise_flags(list(argv)))
    if args.intersection is None and args.scenario is None:
        parser.error("--intersection FILE is needed without --scenario FILE")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = args.out or Path("out") / time.strftime("report-%Y%m%d-%H%M%S")
    try:
        metrics = report(
            args.inputs,
            args.intersection,
            out,
            scenario_file=args.scenario,
            plots=not args.no_plots,
            gnss_id=args.gnss_id,
            can_id=args.can_id,
            controller_id=args.controller_id,
        )
    except (ValueError, OSError) as exc:  # ReportError, IntersectionError, ScenarioError, LawError, ...
        print(f"cic report: {exc}", file=sys.stderr)
        return 2
    for who, v in metrics["vehicles"].items():
        f = v["found"]
        note = f"; reading stopped early: {v['stopped']}" if v["stopped"] else ""
        print(
            f"{who}: {v['recording']}, path {v['path']}, {v['length']:g} m{', human-driven' if v['human'] else ''} "
            f"(whoami: {f['whoami']}, path: {f['path']}, length: {f['length']}){note}"
        )
    order = " > ".join(metrics["crossing_order"]) or "-"
    print(
        f"crossing order {order}, {metrics['ca_conflicts']} conflict-area overlap(s), settled before the conflict "
        f"area: {'yes' if metrics['settled_before_ca'] else 'no'}\n"
        f"metrics: {out / 'metrics.json'}; figures: {', '.join(metrics.get('plots', [])) or '-'}"
    )
    return 0

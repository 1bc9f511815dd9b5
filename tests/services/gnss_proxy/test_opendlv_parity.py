"""Same bytes, same meaning: our ``cic gnss-proxy`` against the real OpenDLV one, opendlv-device-gps-nmea.

One NMEA stream goes over TCP on 127.0.0.1 to both proxies at once: GGA + RMC at 10 Hz on a known track
(10 m/s, courses through 360/0 and past 180 degrees), then what a receiver also sends: slow and stopped
epochs, a corrupted sentence, lost fixes, VTG, HDT (dual antenna) and GNS.  Both publish on one CID, ours
with senderStamp 0 and theirs with 5; a plain socket records the OD4 traffic.  This runs inside a private
network namespace (parity_peer.py): the real binary joins the group on the default interface and cannot be
pinned to 127.0.0.1.

Every difference between what the two publish is NAMED (see DOCUMENTED), with the values seen as evidence;
the test asserts that the differences found are exactly the documented ones, so a new difference, or one
that went away, fails it by name.  The evidence is also written to artifacts/opendlv-gps-nmea-parity.json.

The binary is built from its source tarball beside the repository by scripts/build-opendlv-gps-nmea
(cached in .ci-cache/).  Without cmake/g++ or the tarball, or without network namespaces, the tests skip
and say why, except under CI=true, where they fail.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import signal
import struct
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.support.netns import run_in_netns
from tests.support.require import require_netns, require_opendlv_gps_nmea

REPO = Path(__file__).resolve().parents[3]
PEER = Path(__file__).resolve().parent / "parity_peer.py"

CID = 111  # OpenDLV's usual session: nothing outside the private namespace can see it
OURS_ID, THEIRS_ID = 0, 5
RATE_HZ = 10.0
LAT0, LON0 = 57.78, 12.78
M_PER_DEG = 111_320.0
KNOT = 1852.0 / 3600.0  # m/s per knot
THEIRS_KNOT = struct.unpack("<f", struct.pack("<f", 0.514444))[0]  # their factor, a float constant
TWO_PI = 2.0 * math.pi
F32_TWO_PI = struct.unpack("<f", struct.pack("<f", TWO_PI))[0]
DRIVE_KN = 19.438  # ~10 m/s
LATENCY_S = 1.0  # the fix times lie this far (at least) before the bytes are written

POSITION, HEADING, SPEED = "position", "heading", "speed"
KIND_OF = {19: POSITION, 1051: HEADING, 1046: SPEED}

# The differences the real proxy and ours show on this stream: name -> what it is.
DOCUMENTED = {
    "sample_time": "sampleTimeStamp: ours is the fix time from the sentence, theirs the time the bytes were read",
    "position_twice": "position: theirs sends one GeodeticWgs84Reading per GGA and one per RMC (two per epoch, "
    "same values), ours one per epoch",
    "speed_factor": "groundSpeed: theirs is knots x 0.514444 (a float constant, 0.88 ppm low), ours knots x 1852/3600",
    "heading_at_360": "northHeading of a course written as 360.0: theirs 2 pi, ours 0 (ours stays in [0, 2 pi))",
    "heading_when_slow": "northHeading below 0.5 m/s: theirs sends every RMC's course, ours none",
    "hdt": "northHeading with HDT (dual antenna): ours the HDT heading (and, in the first HDT epoch, the RMC "
    "course before it), theirs always the RMC course",
    "gns_vtg_hdt_only": "GNS + VTG + HDT without GGA/RMC: ours publishes position, speed and heading, theirs nothing",
    "bad_checksum": "checksum: theirs decodes a sentence whose checksum is wrong (a corrupted GGA's position went "
    "out), ours drops the sentence",
    "no_fix": "no fix (GGA quality 0, RMC status V, positions filled in): theirs publishes position, heading and "
    "speed anyway, ours nothing",
    "empty_course": "RMC with an empty course (stopped): theirs skips empty fields and reads the next one, the date "
    "ddmmyy, as the course in degrees; ours sends no heading",
    "lost_fix_bogus_position": "no-fix GGA with empty position fields and HDOP 99.99 (the u-blox form): theirs "
    "skips the empty fields and sends a position made of the later ones (0 N, 1.6665 E), ours nothing",
    "aborts_on_empty_gga": "no-fix GGA with empty fields and the unit fields 'M' present: theirs aborts "
    "(std::invalid_argument from stod, SIGABRT) and publishes nothing more, ours counts it and goes on",
}


# --- the NMEA stream ------------------------------------------------------------------------------------


def _checksum(body: str) -> int:
    c = 0
    for b in body.encode("ascii"):
        c ^= b
    return c


def _line(body: str, checksum: int | None = None) -> str:
    return f"${body}*{_checksum(body) if checksum is None else checksum:02X}\r\n"


def _dm(value: float, deg_digits: int, pos: str, neg: str) -> tuple[str, str, float]:
    """NMEA (d)ddmm.mmmmmm and hemisphere for a coordinate, and the value in degrees those fields stand for."""
    micro_min = round(abs(value) * 60e6)
    d, mm = divmod(micro_min, 60_000_000)
    text = f"{d:0{deg_digits}d}{mm // 1_000_000:02d}.{mm % 1_000_000:06d}"
    deg = d + mm / 60e6
    return text, (pos if value >= 0 else neg), (deg if value >= 0 else -deg)


@dataclass
class Epoch:
    """One epoch of the stream: what was written, and the truth it stands for."""

    index: int
    phase: str
    fix_cs: int  # fix time in centiseconds since the Unix epoch (time of day in every sentence, date in RMC)
    lat: float  # the position the sentences carry, degrees
    lon: float
    knots: float  # speed field as written
    course: str  # RMC course field as written ("" = left empty)
    hdt: float | None  # HDT heading, degrees
    date: str  # RMC date field, ddmmyy
    written: list[tuple[float, float]] = field(default_factory=list)  # positions that may go out (corrupt too)
    data: str = ""

    @property
    def fix_us(self) -> int:
        return self.fix_cs * 10_000


def build_stream(fix0_cs: int) -> list[Epoch]:
    """The stream, epoch by epoch; the first fix is at ``fix0_cs``."""
    north = east = 0.0
    epochs: list[Epoch] = []

    def add(
        phase: str,
        knots: float,
        course: str,
        *,
        sentences: tuple[str, ...],
        hdt: float | None = None,
        nudge: float = 0.0,
    ) -> None:
        nonlocal north, east
        i = len(epochs)
        fix_cs = fix0_cs + 10 * i
        t = dt.datetime.fromtimestamp(fix_cs / 100, dt.UTC)
        hms, date = f"{t:%H%M%S}.{fix_cs % 100:02d}", f"{t:%d%m%y}"
        lat_s, ns, lat = _dm(LAT0 + north / M_PER_DEG, 2, "N", "S")
        lon_s, ew, lon = _dm(LON0 + east / (M_PER_DEG * math.cos(math.radians(LAT0))), 3, "E", "W")
        e = Epoch(i, phase, fix_cs, lat, lon, knots, course, hdt, date, written=[(lat, lon)])
        pos = f"{lat_s},{ns},{lon_s},{ew}"
        out = []
        for s in sentences:
            if s == "GGA":
                out.append(_line(f"GPGGA,{hms},{pos},1,12,0.8,45.0,M,38.0,M,,"))
            elif s == "GGA-corrupt":  # one digit of the latitude minutes damaged on the line, checksum as sent
                body = f"GPGGA,{hms},{pos},1,12,0.8,45.0,M,38.0,M,,"
                bad = lat_s[:3] + str((int(lat_s[3]) + 1) % 10) + lat_s[4:]
                out.append(_line(body.replace(lat_s, bad, 1), _checksum(body)))
                e.written.append((float(bad[:2]) + float(bad[2:]) / 60.0, lon))
            elif s == "GGA-q0":
                out.append(_line(f"GPGGA,{hms},{pos},0,03,9.9,45.0,M,38.0,M,,"))
            elif s == "GGA-nofix-hdop":  # their field skipping reads HDOP 99.99 as the longitude ddmm.mm
                out.append(_line(f"GPGGA,{hms},,,,,0,00,99.99,,,,,,"))
                e.written = [(0.0, 0.9999 * 100.0 / 60.0)]
            elif s == "GGA-nofix-units":
                out.append(_line(f"GPGGA,{hms},,,,,0,00,,,M,,M,,"))
                e.written = []
            elif s == "RMC":
                out.append(_line(f"GPRMC,{hms},A,{pos},{knots:.3f},{course},{date},,,A"))
            elif s == "RMC-void":
                out.append(_line(f"GPRMC,{hms},V,{pos},{knots:.3f},{course},{date},,,N"))
            elif s == "VTG":
                out.append(_line(f"GPVTG,{course},T,,M,{knots:.3f},N,{knots * 1.852:.3f},K,A"))
            elif s == "HDT":
                assert hdt is not None
                out.append(_line(f"GPHDT,{hdt:.1f},T"))
            elif s == "GNS":
                out.append(_line(f"GNGNS,{hms},{pos},AA,14,0.8,45.0,38.0,,"))
            else:  # pragma: no cover
                raise ValueError(s)
        e.data = "".join(out)
        epochs.append(e)
        v = knots * KNOT
        c = math.radians(float(course)) if course else 0.0
        north += v / RATE_HZ * math.cos(c) + nudge
        east += v / RATE_HZ * math.sin(c)

    # A right-hand circle at 10 m/s: courses 345, 352.5, "360.0", 7.5, ... 180, ... 247.5 degrees.
    for k in range(36):
        c = (345.0 + 7.5 * k) % 360.0
        add("drive", DRIVE_KN, "360.0" if c == 0.0 else f"{c:.1f}", sentences=("GGA", "RMC", "VTG"))
    for _ in range(3):  # creeping: 0.2 m/s, the last course held
        add("slow", 0.4, "247.5", sentences=("GGA", "RMC"))
    for _ in range(3):  # stopped: no course (1 cm of position noise per epoch keeps the positions apart)
        add("stopped", 0.0, "", sentences=("GGA", "RMC"), nudge=0.01)
    add("corrupt", DRIVE_KN, "90.0", sentences=("GGA-corrupt", "RMC"))
    add("nofix", DRIVE_KN, "90.0", sentences=("GGA-q0", "RMC-void"))
    for _ in range(8):  # dual antenna: true heading 78 degrees while the course over ground is 90
        add("dual_antenna", DRIVE_KN, "90.0", sentences=("GGA", "RMC", "HDT"), hdt=78.0)
    for _ in range(6):
        add("gns_only", DRIVE_KN, "90.0", sentences=("GNS", "VTG", "HDT"), hdt=78.0)
    add("lost_fix_hdop", DRIVE_KN, "90.0", sentences=("GGA-nofix-hdop",))
    add("lost_fix_units", DRIVE_KN, "90.0", sentences=("GGA-nofix-units",))
    for _ in range(3):
        add("after", DRIVE_KN, "90.0", sentences=("GGA", "RMC"))
    return epochs


# --- running both proxies -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def opendlv_gps_nmea() -> Path:
    """The real binary, built once and cached (scripts/build-opendlv-gps-nmea)."""
    return require_opendlv_gps_nmea()


@dataclass
class Run:
    epochs: list[Epoch]
    report: dict[str, Any]
    seconds: float


@pytest.fixture(scope="module")
def parity_run(opendlv_gps_nmea: Path, tmp_path_factory: pytest.TempPathFactory) -> Run:
    require_netns()
    work = tmp_path_factory.mktemp("opendlv-parity")
    fix0_cs = int((time.time() - LATENCY_S) * 10) * 10
    epochs = build_stream(fix0_cs)
    plan = {
        "cid": CID,
        "rate_hz": RATE_HZ,
        "ours_id": OURS_ID,
        "theirs_id": THEIRS_ID,
        "epochs": [{"phase": e.phase, "data": e.data} for e in epochs],
    }
    (work / "plan.json").write_text(json.dumps(plan))
    (work / "stream.nmea").write_text("".join(e.data for e in epochs))  # the bytes both were fed, to look at
    t0 = time.monotonic()
    r = run_in_netns(
        [sys.executable, str(PEER), str(work / "plan.json"), str(opendlv_gps_nmea), str(work / "report.json")],
        env={"PYTHONPATH": str(REPO), "TZ": "UTC"},
        cwd=str(REPO),
        timeout=120,
    )
    seconds = time.monotonic() - t0
    assert r.returncode == 0, f"parity_peer.py failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    return Run(epochs, json.loads((work / "report.json").read_text()), seconds)


# --- what each published, per epoch ---------------------------------------------------------------------


@dataclass
class Side:
    """What one proxy published: per epoch and kind, the values in the order they arrived."""

    # epoch -> kind -> (value, payload hex) in arrival order
    per_epoch: dict[int, dict[str, list[tuple[Any, str]]]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(list))
    )
    frames: list[dict[str, Any]] = field(default_factory=list)
    epoch_of_frame: list[int | None] = field(default_factory=list)

    def values(self, i: int, kind: str) -> list[Any]:
        return [v for v, _ in self.per_epoch.get(i, {}).get(kind, [])]

    def payloads(self, i: int, kind: str) -> list[str]:
        return [p for _, p in self.per_epoch.get(i, {}).get(kind, [])]


def _value(kind: str, msg: dict[str, Any]) -> Any:
    if kind == POSITION:
        return (msg["latitude"], msg["longitude"])
    return msg["northHeading"] if kind == HEADING else msg["groundSpeed"]


def _close(kind: str, a: Any, b: Any) -> bool:
    if kind == POSITION:
        return abs(a[0] - b[0]) <= 1e-9 and abs(a[1] - b[1]) <= 1e-9  # 0.1 mm
    if kind == HEADING:
        return abs(a - b) <= 1e-6  # two float32 steps near 2 pi
    return abs(a - b) <= 2e-7 * max(abs(a), abs(b)) + 1e-12  # float32 rounding of each


def _same(kind: str, ours: list[Any], theirs: list[Any]) -> bool:
    return len(ours) == len(theirs) and all(_close(kind, o, t) for o, t in zip(ours, theirs, strict=True))


@dataclass
class Analysis:
    epochs: list[Epoch]
    ours: Side
    theirs: Side
    found: dict[str, list[str]]  # difference name -> evidence lines
    agreements: dict[str, str]  # what both do alike -> evidence
    report: dict[str, Any]


def analyse(run: Run) -> Analysis:
    epochs, report = run.epochs, run.report
    found: dict[str, list[str]] = defaultdict(list)
    cases: dict[str, int] = defaultdict(int)
    agreements: dict[str, str] = {}

    def note(name: str, evidence: str) -> None:
        cases[name] += 1
        if len(found[name]) < 5:
            found[name].append(evidence)

    # Who sent what: every datagram decodes; each sender port carries one senderStamp.
    ours, theirs = Side(), Side()
    stamps_by_port: dict[int, set[int]] = defaultdict(set)
    for f in report["frames"]:
        if "error" in f:
            note("undecodable frame", f"{f['error']}: {f['hex'][:80]}")
            continue
        stamps_by_port[f["src_port"]].add(f["senderStamp"])
        side = {OURS_ID: ours, THEIRS_ID: theirs}.get(f["senderStamp"])
        if side is None:
            note(
                "sender_stamp", f"a frame with senderStamp {f['senderStamp']} (neither --id {OURS_ID} nor {THEIRS_ID})"
            )
            continue
        if f["dataType"] not in KIND_OF:
            note("message_ids", f"a {f['dataType']} from senderStamp {f['senderStamp']}: {f['message']}")
            continue
        side.frames.append(f)
    if sorted(map(sorted, stamps_by_port.values())) != [[OURS_ID], [THEIRS_ID]]:
        note("sender_stamp", f"senderStamps per sender port: { {p: sorted(s) for p, s in stamps_by_port.items()} }")
    else:
        agreements["senderStamp"] = (
            f"each sends every message with its --id as senderStamp: ours {OURS_ID}, "
            f"theirs {THEIRS_ID}, from one sender port each"
        )
    ids = {name: sorted({f["dataType"] for f in s.frames}) for name, s in (("ours", ours), ("theirs", theirs))}
    if ids["ours"] != ids["theirs"] or set(ids["ours"]) != set(KIND_OF):
        note("message_ids", f"message ids: ours {ids['ours']}, theirs {ids['theirs']}")
    else:
        agreements["message ids"] = (
            f"both send {ids['ours']} = GeodeticWgs84Reading (19), GroundSpeedReading "
            "(1046), GeodeticHeadingReading (1051), and nothing else"
        )

    # Ours: by sample time, which must be the fix time of an epoch.
    by_fix = {e.fix_us: e.index for e in epochs}
    for f in ours.frames:
        i = by_fix.get(f["sample_us"])
        ours.epoch_of_frame.append(i)
        if i is None:
            note(
                "unexplained: ours sampleTimeStamp",
                f"{f['sample_us'] / 1e6:.6f} is no epoch's fix time ({f['message']})",
            )
            continue
        kind = KIND_OF[f["dataType"]]
        ours.per_epoch[i][kind].append((_value(kind, f["message"]), f["payload"]))
    # Theirs: by position (each epoch's positions differ), heading and speed belong to the position before them.
    current: int | None = None
    for f in theirs.frames:
        kind = KIND_OF[f["dataType"]]
        v = _value(kind, f["message"])
        if kind == POSITION:
            current = next((e.index for e in epochs if any(_close(POSITION, v, w) for w in e.written)), None)
            if current is None:
                note("unexplained: theirs position", f"{v} is in no sentence of the stream")
        theirs.epoch_of_frame.append(current)
        if current is not None:
            theirs.per_epoch[current][kind].append((v, f["payload"]))
        elif kind != POSITION:
            note("unexplained: theirs order", f"{kind} {v} before any known position")

    # Timestamps: ours = the fix time; theirs = when the bytes were read (just after they were written).
    writes = report["writes"]
    theirs_lag = [
        f["sample_us"] / 1e6 - writes[i]
        for f, i in zip(theirs.frames, theirs.epoch_of_frame, strict=True)
        if i is not None
    ]
    theirs_vs_fix = [
        f["sample_us"] / 1e6 - epochs[i].fix_cs / 100
        for f, i in zip(theirs.frames, theirs.epoch_of_frame, strict=True)
        if i is not None
    ]
    ours_vs_fix = [
        f["sample_us"] - epochs[i].fix_us
        for f, i in zip(ours.frames, ours.epoch_of_frame, strict=True)
        if i is not None
    ]
    # (Every write is more than LATENCY_S after its epoch's fix time; a late reader may lag its write a little.)
    if (
        ours_vs_fix
        and theirs_lag
        and all(d == 0 for d in ours_vs_fix)
        and all(0 <= d < 1.0 for d in theirs_lag)
        and min(theirs_vs_fix) > LATENCY_S
    ):
        note("sample_time", f"ours: sample - fix time = 0 us in all {len(ours_vs_fix)} messages")
        note(
            "sample_time",
            f"theirs: sample - write time {min(theirs_lag) * 1e3:.2f}..{max(theirs_lag) * 1e3:.2f} ms, "
            f"sample - fix time {min(theirs_vs_fix):.3f}..{max(theirs_vs_fix):.3f} s "
            f"(the stream ran {LATENCY_S:g} s+ behind its fix times)",
        )
    else:
        note(
            "unexplained: sampleTimeStamp",
            f"ours - fix (us) {sorted(set(ours_vs_fix))[:5]}, theirs - write (s) "
            f"{sorted(theirs_lag)[:3]}, theirs - fix (s) {sorted(theirs_vs_fix)[:3]}",
        )
    sent_lag: dict[str, list[float]] = {}
    for name, side in (("ours", ours), ("theirs", theirs)):
        lags = [
            f["sent_us"] / 1e6 - writes[i]
            for f, i in zip(side.frames, side.epoch_of_frame, strict=True)
            if i is not None
        ]
        sent_lag[name] = lags
        if not lags or not all(0 <= d < 1.0 for d in lags):
            note(
                f"unexplained: {name} sent",
                f"sent - write time {min(lags, default=0):.3f}..{max(lags, default=0):.3f} s",
            )
        if any(f["received_us"] != 0 for f in side.frames):
            note(f"unexplained: {name} received", "a sender filled in the received timestamp")
    agreements["sent"] = (
        "both stamp 'sent' with the time of sending and leave 'received' at 0; sent - write "
        + ", ".join(f"{n} {min(v, default=0) * 1e3:.1f}..{max(v, default=0) * 1e3:.1f} ms" for n, v in sent_lag.items())
    )

    # Values, epoch by epoch: each difference must be explained by name.
    rc = report["returncodes"]
    theirs_aborted = rc["theirs"] == -signal.SIGABRT
    if theirs_aborted and "stod" in report["stderr"]["theirs"]:
        note("aborts_on_empty_gga", f"theirs ended with SIGABRT: {report['stderr']['theirs'].strip()!r}")
    elif rc["theirs"] not in (None, -signal.SIGTERM):
        note("unexplained: theirs exit", f"exit {rc['theirs']}: {report['stderr']['theirs'][-300:]!r}")
    if rc["ours"] != 0:
        note("unexplained: ours exit", f"exit {rc['ours']}: {report['stderr']['ours'][-300:]!r}")

    explainers = _explainers(theirs_aborted)
    for e in epochs:
        for kind in (POSITION, HEADING, SPEED):
            o, t = ours.values(e.index, kind), theirs.values(e.index, kind)
            if _same(kind, o, t):
                continue
            why = next((n for n, test in explainers if test(e, kind, o, t)), None)
            evidence = f"epoch {e.index} ({e.phase}, course {e.course!r}) {kind}: ours {_fmt(o)}, theirs {_fmt(t)}"
            note(why or f"unexplained: {e.phase} {kind}", evidence)
    _agreements_on_values(epochs, ours, theirs, agreements)
    # Same values, same bytes: the payload encodings agree wherever the values are equal bit for bit.
    equal_values = [
        (e.index, k, po, pt)
        for e in epochs
        for k in (POSITION, HEADING, SPEED)
        for vo, po in ours.per_epoch.get(e.index, {}).get(k, [])
        for vt, pt in theirs.per_epoch.get(e.index, {}).get(k, [])
        if vo == vt
    ]
    for i, k, po, pt in equal_values:
        if po != pt:
            note("unexplained: encoding", f"epoch {i} {k}: equal values, payloads ours {po}, theirs {pt}")
    agreements["payload bytes"] = (
        f"the payloads of equal values are byte for byte the same ({len(equal_values)} "
        f"pairs, e.g. {equal_values[0][1]} {equal_values[0][2]})"
        if equal_values
        else "no equal values to compare"
    )
    found = {n: ([f"{cases[n]} cases, for example:"] if cases[n] > len(ev) else []) + ev for n, ev in found.items()}
    return Analysis(epochs, ours, theirs, found, agreements, report)


def _agreements_on_values(epochs: list[Epoch], ours: Side, theirs: Side, agreements: dict[str, str]) -> None:
    """Evidence of what both do alike, for the report (the tests assert it)."""
    both = [
        (o, t)
        for e in epochs
        if e.phase != "corrupt"
        for o in ours.values(e.index, POSITION)[:1]
        for t in theirs.values(e.index, POSITION)
    ]
    if both:
        worst = max(max(abs(o[0] - t[0]), abs(o[1] - t[1])) for o, t in both)
        exact = sum(o == t for o, t in both)
        agreements["position"] = (
            f"latitude/longitude in degrees (WGS84), the same values: {exact} of {len(both)} "
            f"pairs bit for bit, the others within {worst:.1e} deg"
        )
    examples = []
    for e in epochs:
        if e.phase == "drive" and e.course in ("352.5", "7.5", "90.0", "180.0", "187.5", "247.5"):
            o, t = ours.values(e.index, HEADING), theirs.values(e.index, HEADING)
            examples.append(f"course {e.course} deg: ours {_fmt(o)}, theirs {_fmt(t)}")
    agreements["heading"] = (
        "northHeading in radians clockwise from north, in [0, 2 pi) for both (except a course "
        "written as 360.0, see heading_at_360): " + "; ".join(examples)
    )
    e = next(x for x in epochs if x.phase == "drive")
    agreements["speed"] = (
        f"groundSpeed in m/s: {e.knots} kn -> ours {_fmt(ours.values(e.index, SPEED))}, theirs "
        f"{_fmt(theirs.values(e.index, SPEED))} (see speed_factor)"
    )


def _fmt(values: list[Any]) -> str:
    def one(v: Any) -> str:
        return f"({v[0]:.9f}, {v[1]:.9f})" if isinstance(v, tuple) else f"{v:.9g}"

    return "[" + ", ".join(one(v) for v in values) + "]"


Explainer = Callable[[Epoch, str, list[Any], list[Any]], bool]


def _explainers(theirs_aborted: bool) -> list[tuple[str, Explainer]]:
    """The documented differences (and one that is not), each as a test of one epoch's values."""
    rad = math.radians

    def heading_is(values: list[Any], *expected: float) -> bool:
        return _same(HEADING, values, list(expected))

    def position_twice(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:
        return k == POSITION and len(o) == 1 and len(t) == 2 and all(_close(k, x, o[0]) for x in t)

    def bad_checksum(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:
        return (
            e.phase == "corrupt"
            and k == POSITION
            and len(o) == 1
            and len(t) == 2
            and _close(k, t[0], e.written[1])
            and _close(k, t[1], o[0])
        )

    def speed_factor(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:
        return (
            k == SPEED
            and len(o) == len(t) > 0
            and all(_close(k, x * THEIRS_KNOT / KNOT, y) for x, y in zip(o, t, strict=True))
        )

    def heading_at_360(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:
        return k == HEADING and e.course == "360.0" and heading_is(o, 0.0) and heading_is(t, F32_TWO_PI)

    def heading_when_slow(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:
        return (
            k == HEADING and e.knots * KNOT < 0.5 and e.course != "" and not o and heading_is(t, rad(float(e.course)))
        )

    def empty_course(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:
        date_as_course = rad(float(e.date))  # thousands of radians: compare to float32 precision
        return (
            k == HEADING
            and e.course == ""
            and not o
            and len(t) == 1
            and abs(t[0] - date_as_course) <= 1e-6 * abs(date_as_course)
        )

    def hdt(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:
        if k != HEADING or e.hdt is None or e.phase == "gns_only":
            return False
        course, true = rad(float(e.course)), rad(e.hdt)
        return heading_is(t, course) and (heading_is(o, true) or heading_is(o, course, true))

    def only_ours(phase: str) -> Explainer:
        return lambda e, k, o, t: e.phase == phase and bool(o) and not t

    def only_theirs(phase: str) -> Explainer:
        return lambda e, k, o, t: e.phase == phase and not o and bool(t)

    def aborted(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:
        return theirs_aborted and e.phase == "after" and bool(o) and not t

    def heading_range(e: Epoch, k: str, o: list[Any], t: list[Any]) -> bool:  # not documented: must not happen
        return (
            k == HEADING
            and len(o) == len(t) > 0
            and all(abs(abs(x - y) - TWO_PI) < 1e-5 for x, y in zip(o, t, strict=True))
        )

    return [
        ("gns_vtg_hdt_only", only_ours("gns_only")),
        ("aborts_on_empty_gga", aborted),
        ("no_fix", only_theirs("nofix")),
        ("lost_fix_bogus_position", only_theirs("lost_fix_hdop")),
        ("bad_checksum", bad_checksum),
        ("position_twice", position_twice),
        ("speed_factor", speed_factor),
        ("heading_at_360", heading_at_360),
        ("heading_when_slow", heading_when_slow),
        ("empty_course", empty_course),
        ("hdt", hdt),
        ("heading range: ours and theirs differ by 2 pi (one is not in [0, 2 pi))", heading_range),
    ]


@pytest.fixture(scope="module")
def analysis(parity_run: Run, artifacts_dir: Path) -> Analysis:
    a = analyse(parity_run)
    out = {
        "differences": {n: {"what": DOCUMENTED.get(n, "NOT DOCUMENTED"), "evidence": ev} for n, ev in a.found.items()},
        "agreements": a.agreements,
        "run_seconds": round(parity_run.seconds, 2),
        "messages": {"ours": len(a.ours.frames), "theirs": len(a.theirs.frames)},
        "returncodes": a.report["returncodes"],
    }
    (artifacts_dir / "opendlv-gps-nmea-parity.json").write_text(json.dumps(out, indent=2) + "\n")
    return a


# --- the tests ------------------------------------------------------------------------------------------


def test_differences_are_exactly_the_documented_ones(analysis: Analysis) -> None:
    found = analysis.found
    report = "\n".join(
        f"- {n}: {DOCUMENTED.get(n, 'NOT DOCUMENTED')}\n    " + "\n    ".join(ev) for n, ev in sorted(found.items())
    )
    new = sorted(set(found) - set(DOCUMENTED))
    gone = sorted(set(DOCUMENTED) - set(found))
    assert not new and not gone, f"new differences: {new}; documented but not seen: {gone}\n{report}"


def test_both_speak_the_same_units_on_the_known_track(analysis: Analysis) -> None:
    """Degrees, m/s, radians clockwise from north in [0, 2 pi): both, against the track written to them."""
    seen_past_180 = 0
    for e in analysis.epochs:
        if e.phase != "drive":
            continue
        course = float(e.course) % 360.0
        for name, side, knot in (("ours", analysis.ours, KNOT), ("theirs", analysis.theirs, THEIRS_KNOT)):
            pos, heading, speed = (side.values(e.index, k) for k in (POSITION, HEADING, SPEED))
            assert pos and all(_close(POSITION, p, (e.lat, e.lon)) for p in pos), (name, e.index, pos)
            assert speed and _close(SPEED, speed[0], e.knots * knot), (name, e.index, speed)
            assert abs(speed[0] - 10.0) < 0.01, (name, speed)  # m/s, not knots or km/h
            assert len(heading) == 1, (name, e.index, heading)
            if e.course != "360.0":
                assert _close(HEADING, heading[0], math.radians(course)), (name, e.index, e.course, heading)
                assert 0.0 <= heading[0] < TWO_PI
                seen_past_180 += course > 180.0
    assert seen_past_180 >= 2 * 8  # both, on courses past 180 degrees (the convention shows there)


def test_ours_publishes_one_of_each_per_epoch_at_the_fix_time(analysis: Analysis) -> None:
    """Our side of the comparison in absolute terms, so the named differences rest on what ours is meant to do."""
    for e in analysis.epochs:
        got = {k: analysis.ours.values(e.index, k) for k in (POSITION, HEADING, SPEED)}
        counts = {k: len(v) for k, v in got.items()}
        if e.phase in ("nofix", "lost_fix_hdop", "lost_fix_units"):
            assert counts == {POSITION: 0, HEADING: 0, SPEED: 0}, (e.index, e.phase, got)
        elif e.phase in ("slow", "stopped", "after"):  # no heading: too slow, no course, or an HDT 2 s ago
            assert counts == {POSITION: 1, HEADING: 0, SPEED: 1}, (e.index, e.phase, got)
        elif e.phase == "dual_antenna" and e.index == min(x.index for x in analysis.epochs if x.phase == e.phase):
            assert counts == {POSITION: 1, HEADING: 2, SPEED: 1}, (e.index, e.phase, got)
        else:
            assert counts == {POSITION: 1, HEADING: 1, SPEED: 1}, (e.index, e.phase, got)
    assert None not in analysis.ours.epoch_of_frame  # every sampleTimeStamp is the fix time of an epoch
    assert analysis.report["returncodes"]["ours"] == 0, analysis.report["stderr"]["ours"]

"""``cic vehicle check``'s pure core: recorded LAN messages and the time in, one result per check out (no sockets).

A healthy vehicle is recorded first (XC90, autonomous, on west_east at 9.7 m/s, every service talking at its
rate); each case then breaks one thing and expects that check to fail with its reason while the others keep
passing.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from odvd import default_message_set
from services.actuation.core import ActuationState
from services.common.geometry import Intersection
from services.controller.core import REQ_ACCEL
from services.controller.safety import Mode
from tools.containers.vehicle import main as vehicle_main
from tools.preflight import (
    ACTUATION_MAX_AGE_S,
    FIX_MAX_AGE_S,
    MAX_PLAUSIBLE_SPEED,
    LanRecord,
    Limits,
    format_results,
    run_checks,
)

REPO = Path(__file__).resolve().parents[2]
INTERSECTION_FILE = REPO / "scenarios" / "astazero-intersection.yaml"
INTER = Intersection.load(INTERSECTION_FILE)
MS = default_message_set()
NOW = 1_800_000_000.0
WINDOW = 3.0
NAMES = ["gnss fix", "on path", "speed", "actuation", "5g link", "subscription", "clock"]
ARMED, DISARMED, WATCHDOG, DRY_RUN = (int(s) for s in ActuationState)
NO_REQUEST = "watchdog: no acceleration request"  # the actuation's fault while its watchdog has tripped


def link_status(**kw: Any) -> Any:
    fields: dict[str, Any] = dict(
        status=1,
        stateRtt=3.2,
        stateRttP50=3.0,
        stateRttP99=5.5,
        activeLinks=1,
        serverEpoch=77,
        clockOffset=12_345,
        clockUncertainty=1.5,
        clockStatus=1,
        nodeId=2,
    )
    fields.update(kw)
    return MS.new("cic.LinkStatus", **fields)


def record(
    *,
    path: str = "west_east",
    p0: float = -200.0,
    speed: float = 9.7,
    can_speed: float | None = None,
    fix: Callable[[float, float], tuple[float, float]] | None = None,
    fix_lag: float = 0.05,
    heading: float | str | None = "path",
    gnss_until: float = NOW,
    can_until: float = NOW,
    actuation_until: float = NOW,
    actuation: tuple[int, str] | Callable[[float], tuple[int, str]] = (ARMED, ""),
    controller: tuple[int, bool] | None = (Mode.COOPERATIVE, True),
    controller_until: float = NOW,
    link: Any = None,
    link_at: float = NOW - 0.02,
) -> LanRecord:
    """What a healthy vehicle sends over WINDOW s up to NOW; the arguments break one part of it.

    ``heading``: gnss_proxy's GeodeticHeadingReading ("path": the path's heading; None: none sent);
    ``actuation``: its (state, fault), or a function of the time giving them; ``controller``: the mode in
    its cic.ControllerState and whether it sends acceleration requests (None: the controller is silent).
    """
    rec = LanRecord()
    t0 = NOW - WINDOW
    for k in range(int(WINDOW * 10)):  # gnss_proxy: 10 Hz fixes, headings and speeds
        at = t0 + 0.1 * k + 0.01
        if at > gnss_until:
            break
        p = p0 + speed * (at - t0)
        lat, lon = INTER.wgs84_at(path, p) if fix is None else fix(at, p)
        rec.observe(
            "opendlv.proxy.GeodeticWgs84Reading",
            0,
            MS.new("opendlv.proxy.GeodeticWgs84Reading", latitude=lat, longitude=lon),
            at=at,
            sample=at - fix_lag,
        )
        if heading is not None:
            h = INTER.path(path).heading_at(p) if heading == "path" else float(heading)
            msg = MS.new("opendlv.proxy.GeodeticHeadingReading", northHeading=h)
            rec.observe("opendlv.proxy.GeodeticHeadingReading", 0, msg, at=at, sample=at - fix_lag)
        rec.observe(
            "opendlv.proxy.GroundSpeedReading",
            0,
            MS.new("opendlv.proxy.GroundSpeedReading", groundSpeed=speed),
            at=at,
            sample=at - fix_lag,
        )
    for k in range(int(WINDOW * 50)):  # can_proxy, controller and actuation: 50 Hz
        at = t0 + 0.02 * k + 0.005
        if at <= can_until:
            v = speed + 0.02 if can_speed is None else can_speed
            msg = MS.new("opendlv.proxy.GroundSpeedReading", groundSpeed=v)
            rec.observe("opendlv.proxy.GroundSpeedReading", 1, msg, at=at, sample=at)
        if controller is not None and at <= controller_until:
            mode, requests = controller
            if requests:
                rec.observe(REQ_ACCEL, 3, MS.new(REQ_ACCEL, groundAcceleration=0.1), at=at, sample=at)
            cs = MS.new("cic.ControllerState", mode=int(mode), pathPosition=p0, path=path)
            rec.observe("cic.ControllerState", 3, cs, at=at, sample=at)
        if at <= actuation_until:
            state, fault = actuation(at) if callable(actuation) else actuation
            st = MS.new("cic.ActuationStatus", state=state, fault=fault)
            rec.observe("cic.ActuationStatus", 2, st, at=at, sample=at)
    rec.observe("cic.LinkStatus", 4, link if link is not None else link_status(), at=link_at, sample=link_at)
    return rec


def results(rec: LanRecord, **kw: Any) -> dict[str, Any]:
    out = run_checks(rec, NOW, INTER, window=WINDOW, **kw)
    assert [r.name for r in out] == NAMES
    return {r.name: r for r in out}


def test_a_healthy_vehicle_passes_every_check_and_each_line_says_why() -> None:
    got = results(record())
    assert all(r.ok for r in got.values()), [r for r in got.values() if not r.ok]
    assert "10 fixes/s" in got["gnss fix"].reason
    assert got["on path"].reason.startswith("0.0 m from west_east, path position -171")
    assert "CAN 9.72 m/s, GNSS 9.70 m/s: median difference 0.02 m/s over 30 pairs (limit 0.97)" in got["speed"].reason
    assert got["actuation"].reason == "armed, watchdog fed, 50 statuses/s"
    assert got["5g link"].reason == "up, 1 active link, state RTT 3.2 ms (p50 3.0, p99 5.5 ms)"
    assert got["subscription"].reason == "Hermes accepted: nodeId 2, serverEpoch 77"
    assert got["clock"].reason == "offset to Hermes +12.345 ms +- 1.5 ms (limit 120 ms)"
    lines = format_results(list(got.values()))
    assert all(line.startswith("ok    ") for line in lines) and len(lines) == 7


def _jump(at: float, p: float) -> tuple[float, float]:
    return INTER.wgs84_at("west_east", p + (300.0 if at > NOW - 1.0 else 0.0))


CASES: list[tuple[str, dict[str, Any], str, str]] = [
    # (id, how the record is broken, the check that fails, what its reason says)
    ("gnss-silent", dict(gnss_until=NOW - WINDOW), "gnss fix", "no GeodeticWgs84Reading from gnss_proxy"),
    ("gnss-stale", dict(gnss_until=NOW - 1.5), "gnss fix", f"ago (limit {FIX_MAX_AGE_S:g} s)"),
    ("gnss-null-island", dict(fix=lambda at, p: (0.0, 0.0)), "gnss fix", "0, 0"),
    ("gnss-out-of-range", dict(fix=lambda at, p: (91.0, 12.0)), "gnss fix", "out of range"),
    ("gnss-lag", dict(fix_lag=5.0), "gnss fix", "5.0 s after its fix time"),
    ("gnss-jump", dict(fix=_jump), "gnss fix", "position jumped 301 m in 0.10 s"),  # 300 m + 0.1 s of 9.7 m/s
    (
        "off-path",
        dict(fix=lambda at, p: INTER.to_wgs84(20.0, -100.0), heading=0.0),  # northbound, 20 m east of the road
        "on path",
        "20.0 m from the nearest path south_north",
    ),
    ("beyond-the-end", dict(p0=430.0), "on path", "from the nearest path west_east (by position and GNSS heading)"),
    ("can-silent", dict(can_until=NOW - WINDOW), "speed", "no CAN GroundSpeedReading (senderStamp 1)"),
    ("can-stale", dict(can_until=NOW - 2.0), "speed", "latest CAN GroundSpeedReading (senderStamp 1) arrived 2.0"),
    ("speeds-disagree", dict(can_speed=8.0), "speed", "CAN 8.00 m/s, GNSS 9.70 m/s disagree: median difference 1.70"),
    ("actuation-silent", dict(actuation_until=NOW - WINDOW), "actuation", "no cic.ActuationStatus"),
    ("actuation-stopped", dict(actuation_until=NOW - 1.0), "actuation", "stopped: latest ActuationStatus 1.0 s ago"),
    ("watchdog", dict(actuation=(WATCHDOG, NO_REQUEST)), "actuation", "watchdog tripped: watchdog:"),
    ("disarmed", dict(actuation=(DISARMED, "driver override")), "actuation", "disarmed: driver override"),
    (
        "dry-run-watchdog-autonomous",
        dict(actuation=(DRY_RUN, NO_REQUEST)),
        "actuation",
        "dry run, but watchdog tripped: watchdog: no acceleration request (the controller is cooperative and sent",
    ),
    (
        "dry-run-watchdog-no-controller",
        dict(actuation=(DRY_RUN, NO_REQUEST), controller=None),
        "actuation",
        "(no fresh cic.ControllerState (senderStamp 3) says human-driven)",
    ),
    (
        "dry-run-watchdog-controller-stopped",
        dict(actuation=(DRY_RUN, NO_REQUEST), controller=(Mode.PASSIVE, False), controller_until=NOW - 2.0),
        "actuation",
        "no fresh cic.ControllerState",
    ),
    (
        "dry-run-watchdog-cooperative-no-requests",  # only a human-driven controller sends none, and not cooperative
        dict(actuation=(DRY_RUN, NO_REQUEST), controller=(Mode.COOPERATIVE, False)),
        "actuation",
        "the controller is cooperative and sent 0 requests",
    ),
    (
        "dry-run-watchdog-idle-requesting",  # an autonomous controller outside the zone: it requests
        dict(actuation=(DRY_RUN, NO_REQUEST), controller=(Mode.IDLE, True)),
        "actuation",
        "the controller is idle and sent 150 requests",
    ),
    (
        "human-driven-armed",  # armed, a tripped watchdog commands a safe stop: not for a human-driven vehicle
        dict(actuation=(WATCHDOG, NO_REQUEST), controller=(Mode.PASSIVE, False)),
        "actuation",
        "watchdog tripped: watchdog:",
    ),
    (
        "watchdog-flapping",
        dict(actuation=lambda at: (WATCHDOG, NO_REQUEST) if NOW - 2.0 < at < NOW - 1.8 else (ARMED, "")),
        "actuation",
        "armed, but the watchdog tripped in 10 of the 150 statuses",
    ),
    (
        "watchdog-flapping-dry-run",
        dict(actuation=lambda at: (DRY_RUN, NO_REQUEST if NOW - 2.0 < at < NOW - 1.8 else "")),
        "actuation",
        "dry run, but the watchdog tripped in 10 of the 150 statuses",
    ),
    ("actuation-unknown", dict(actuation=(9, "")), "actuation", "unknown state 9"),
    ("link-down", dict(link=link_status(status=0, activeLinks=0)), "5g link", "down (0 active links"),
    ("no-rtt", dict(link=link_status(stateRtt=0.0)), "5g link", "up (1 active link), but no state RTT measured yet"),
    (
        "refused",
        dict(link=link_status(status=0, nodeId=0, subscriptionError="rejected (4401): bad token")),
        "subscription",
        "not subscribed: rejected (4401): bad token",
    ),
    ("no-attempt-yet", dict(link=link_status(status=0, nodeId=0)), "subscription", "no attempt has ended yet"),
    ("clock-unknown", dict(link=link_status(clockStatus=0)), "clock", "unknown: no round trip yet"),
    (
        "clock-uncertain",
        dict(link=link_status(clockStatus=2, clockUncertainty=150.0, clockReason="round trips too slow")),
        "clock",
        "uncertain: offset to Hermes +12.345 ms +- 150.0 ms (round trips too slow)",
    ),
    ("clock-jumped", dict(link=link_status(clockStatus=3, clockReason="stepped 50 ms")), "clock", "jumped:"),
]


@pytest.mark.parametrize(("broken", "check", "reason"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_each_fault_fails_its_check_with_the_reason(broken: dict[str, Any], check: str, reason: str) -> None:
    got = results(record(**broken))
    assert not got[check].ok, got[check]
    assert reason in got[check].reason, got[check].reason


@pytest.mark.parametrize(
    "broken",
    [dict(can_until=NOW - 2.0), dict(actuation=(DISARMED, "driver override")), dict(link=link_status(clockStatus=0))],
    ids=["can", "actuation", "clock"],
)
def test_one_fault_leaves_the_gnss_and_path_checks_passing(broken: dict[str, Any]) -> None:
    got = results(record(**broken))
    assert got["gnss fix"].ok and got["on path"].ok


def test_the_link_checks_without_a_fresh_link_status_all_fail_and_say_so() -> None:
    for rec in (record(link_at=NOW - 2.0), LanRecord()):
        got = results(rec)
        for name in ("5g link", "subscription", "clock"):
            assert not got[name].ok
        assert "cic.LinkStatus" in got["clock"].reason
    assert "no cic.LinkStatus from comm_5g (senderStamp 4) in 3.0 s" == results(LanRecord())["5g link"].reason


def test_a_dry_run_actuation_with_a_fed_watchdog_passes() -> None:
    got = results(record(actuation=(DRY_RUN, "")))["actuation"]
    assert got.ok and got.reason == "dry run, watchdog fed, 50 statuses/s"
    # a dry run the driver disarmed: nothing is sent either way; the fault (the disarm reason) hides the
    # watchdog's state, so the line does not claim it is fed
    got = results(record(actuation=(DRY_RUN, "driver override")))["actuation"]
    assert got.ok and got.reason == "dry run (driver override), 50 statuses/s"
    assert ACTUATION_MAX_AGE_S < FIX_MAX_AGE_S


@pytest.mark.parametrize(
    ("mode", "says"),
    [(Mode.PASSIVE, "controller passive"), (Mode.IDLE, "controller idle, no requests sent")],
    ids=["in-the-zone", "outside-the-zone"],
)
def test_a_human_driven_vehicle_in_dry_run_passes_with_its_watchdog_tripped(mode: Mode, says: str) -> None:
    """Its controller requests nothing (passive, or idle outside the cooperation zone), so the dry-run
    actuation's watchdog trips by design: every status says so, and that is what is expected."""
    rec = record(actuation=(DRY_RUN, NO_REQUEST + " yet"), controller=(mode, False))
    got = results(rec)
    assert all(r.ok for r in got.values()), [r for r in got.values() if not r.ok]
    assert got["actuation"].reason == f"dry run, human-driven ({says}): no requests expected, 50 statuses/s"


def test_two_positions_of_one_epoch_are_no_jump_but_a_jump_between_them_is() -> None:
    """The real OpenDLV GNSS proxy publishes a position per GGA and per RMC, stamped microseconds apart: 0.3 m
    in 1 ms is 300 m/s, but no jump; 50 m in 1 ms is one."""

    def twins(offset_m: float) -> LanRecord:
        rec = LanRecord()
        for f in record().fixes:
            for dt, dn in ((0.0, 0.0), (0.001, offset_m)):
                e, n = INTER.to_enu(f.lat, f.lon)
                lat, lon = INTER.to_wgs84(e, n + dn)
                msg = MS.new("opendlv.proxy.GeodeticWgs84Reading", latitude=lat, longitude=lon)
                rec.observe("opendlv.proxy.GeodeticWgs84Reading", 0, msg, at=f.at + dt, sample=f.sample + dt)
        return rec

    assert 0.3 / 0.001 > MAX_PLAUSIBLE_SPEED
    got = results(twins(0.3))["gnss fix"]
    assert got.ok and "20 fixes/s" in got.reason, got
    got = results(twins(50.0))["gnss fix"]
    assert not got.ok and "position jumped 50 m in 0.00 s" in got.reason, got


@pytest.mark.parametrize(
    ("path", "heading", "says"),
    [
        ("south_north", "path", "0.0 m from south_north, path position -171.8 m, 172 m from the centre of astazero"),
        ("north_south", "path", "0.0 m from north_south, path position -171.8 m"),
        ("south_north", None, "(another path fits about as well: no fresh GNSS heading)"),
    ],
    ids=["northbound", "southbound", "no-heading"],
)
def test_the_nearest_path_is_told_by_the_heading(path: str, heading: str | None, says: str) -> None:
    """south_north and north_south are one road: the position alone cannot tell them apart, the heading can."""
    got = results(record(path=path, heading=heading))["on path"]
    assert got.ok and says in got.reason, got
    if heading is not None:
        assert got.reason.endswith("(by position and GNSS heading)")


def test_a_stale_heading_is_not_used() -> None:
    rec = record(path="north_south")
    assert rec.heading is not None
    rec.heading = type(rec.heading)(NOW - 2.0, rec.heading.heading)
    assert "no fresh GNSS heading" in results(rec)["on path"].reason


def test_speed_tolerance_grows_with_speed_and_old_comm_5g_counts_as_subscribed() -> None:
    fast = results(record(speed=30.0, can_speed=32.5))["speed"]  # 10 % of 32.5 m/s: 3.25 m/s
    assert fast.ok and "limit 3.25" in fast.reason
    old = results(record(link=link_status(nodeId=0)))["subscription"]
    assert old.ok and "does not say its nodeId" in old.reason


def test_a_given_path_is_the_only_one_checked() -> None:
    assert results(record(), path="west_east")["on path"].ok
    got = results(record(), path="south_north")["on path"]
    assert not got.ok and "from the path south_north" in got.reason
    # beyond the path's end: measured to the end, not to the polyline's extension
    got = results(record(p0=430.0), path="west_east")["on path"]
    assert not got.ok and got.reason.startswith("58.2 m from the path west_east (limit 5 m); path position 458.2 m")


def test_a_stricter_clock_limit_fails_an_ok_clock() -> None:
    got = results(record(), limits=Limits(clock_max_uncertainty_ms=1.0))["clock"]
    assert not got.ok and "over the 1 ms limit" in got.reason


def test_other_senders_and_types_are_ignored() -> None:
    rec = LanRecord()
    speed = MS.new("opendlv.proxy.GroundSpeedReading", groundSpeed=3.0)
    rec.observe("opendlv.proxy.GroundSpeedReading", 7, speed, at=NOW, sample=NOW)
    rec.observe("cic.ActuationStatus", 3, MS.new("cic.ActuationStatus"), at=NOW, sample=NOW)
    rec.observe("cic.LinkStatus", 12, link_status(), at=NOW, sample=NOW)  # a neighbour's nodeId, not comm_5g
    heading = MS.new("opendlv.proxy.GeodeticHeadingReading")
    rec.observe("opendlv.proxy.GeodeticHeadingReading", 1, heading, at=NOW, sample=NOW)
    rec.observe("cic.ControllerState", 2, MS.new("cic.ControllerState"), at=NOW, sample=NOW)
    rec.observe(REQ_ACCEL, 0, MS.new(REQ_ACCEL), at=NOW, sample=NOW)
    assert not rec.can_speeds and not rec.gnss_speeds and not rec.actuation and rec.link is None and not rec.fixes
    assert rec.heading is None and rec.controller is None and rec.requests == 0


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--intersection", "/nonexistent/x.yaml"], "x.yaml"),
        (["--intersection", str(INTERSECTION_FILE), "--path", "nowhere"], "no path 'nowhere'"),
        (["--intersection", str(INTERSECTION_FILE), "--cid", "0"], "--cid must be in 1..254"),
    ],
    ids=["missing-file", "unknown-path", "cid"],
)
def test_usage_errors_exit_2_with_a_message_and_no_traceback(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["check", "--cid", "217", *argv] if "--cid" not in argv else ["check", *argv]
    assert vehicle_main(args) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err and err.startswith("cic vehicle check: ")

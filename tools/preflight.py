"""``cic vehicle check``: a pre-flight check of one vehicle, from what its services put on the vehicle LAN.

It joins the vehicle's OD4 session for ``--seconds`` (default 3), keeps what the vehicle's own services
sent (by senderStamp, :mod:`services.common.lan`) and prints one line per check, ``ok`` or ``FAIL``, with the
reason.  No Docker, no access to the services themselves: only the LAN, as the controller sees it.

===============  =========================================================================================
check            passes when
===============  =========================================================================================
gnss fix         gnss_proxy's latest ``GeodeticWgs84Reading`` arrived within :data:`FIX_MAX_AGE_S`, its fix
                 time is within :data:`FIX_MAX_LAG_S` of its arrival, its latitude/longitude are in range
                 (and not 0, 0), and no two consecutive fixes are further apart than
                 :data:`MAX_PLAUSIBLE_SPEED` allows over their fix times, plus :data:`JUMP_SLACK_M` (a
                 receiver's two positions of one epoch, GGA and RMC, come microseconds apart)
on path          that fix is within :data:`ON_PATH_MAX_M` of the polyline of a path of the intersection
                 file: of ``--path``, else of the one the controller would choose
                 (:func:`services.controller.core.match_path`, with gnss_proxy's
                 ``GeodeticHeadingReading`` when one arrived within ``HEADING_FRESH_S``, so the two
                 directions of one road are told apart).  The polyline ends at the path's ends: a fix
                 beyond an end is measured to that end, so it passes only within the same distance of it
speed            can_proxy's and gnss_proxy's ``GroundSpeedReading`` both arrived within
                 :data:`SPEED_MAX_AGE_S`, and the median difference of each GNSS speed and the CAN speed
                 that arrived nearest to it (within :data:`SPEED_PAIR_MAX_DT_S`) is at most
                 :data:`SPEED_TOLERANCE_MPS` or :data:`SPEED_TOLERANCE_FRACTION` of the speed, the larger
actuation        ``cic.ActuationStatus`` arrives (the latest within :data:`ACTUATION_MAX_AGE_S`: its loop
                 and watchdog run), it says armed or dry run, and its watchdog tripped in none of the
                 window's statuses (a flapping watchdog fails as well as a tripped one) -- unless the
                 vehicle is human-driven and the actuation in dry run: the controller's latest
                 ``cic.ControllerState`` (within :data:`CONTROLLER_MAX_AGE_S`) says passive, or idle or
                 crossed while it sent no acceleration/deceleration request in the window (an
                 autonomous controller requests in every mode but passive), so no request is expected
5g link          comm_5g's latest ``cic.LinkStatus`` arrived within :data:`LINK_MAX_AGE_S`, says the link is
                 up, and a state RTT has been measured (printed either way)
subscription     that LinkStatus names the nodeId Hermes gave in its SubscribeAck (else: why not)
clock            its clockStatus is ok and the offset's error bound is at most ``--clock-max-uncertainty-ms``
                 (default: comm_5g's own limit, :data:`CLOCK_MAX_UNCERTAINTY_MS`)
===============  =========================================================================================

Exit code 0 only if every check passes, 1 if one fails, 2 for a usage error (a bad intersection file, an
unknown path, a CID out of range).

The core is pure: :class:`LanRecord` takes decoded messages with the time they arrived, and
:func:`run_checks` turns a record, the time now and the intersection into :class:`CheckResult` s;
:func:`listen` is the thin adapter that feeds a record from an OD4 session.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import statistics
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from services.actuation.core import ActuationState
from services.comm_5g.clock import ClockStatus
from services.comm_5g.config import Comm5GConfig
from services.common import lan
from services.controller.core import HEADING_FRESH_S, REQ_ACCEL, REQ_DECEL, match_path
from services.controller.safety import Mode

if TYPE_CHECKING:
    from services.common.geometry import Intersection

__all__ = [
    "ACTUATION_MAX_AGE_S",
    "CLOCK_MAX_UNCERTAINTY_MS",
    "CONTROLLER_MAX_AGE_S",
    "FIX_MAX_AGE_S",
    "FIX_MAX_LAG_S",
    "JUMP_SLACK_M",
    "LINK_MAX_AGE_S",
    "MAX_PLAUSIBLE_SPEED",
    "ON_PATH_MAX_M",
    "SPEED_MAX_AGE_S",
    "SPEED_PAIR_MAX_DT_S",
    "SPEED_TOLERANCE_FRACTION",
    "SPEED_TOLERANCE_MPS",
    "CheckResult",
    "LanRecord",
    "Limits",
    "Senders",
    "add_arguments",
    "format_results",
    "listen",
    "run",
    "run_checks",
]

# -- thresholds ---------------------------------------------------------------------------------------------
FIX_MAX_AGE_S = 1.0  # the latest GNSS fix arrived within this (a receiver sends 10-20 Hz)
FIX_MAX_LAG_S = 1.0  # the fix time within this of the fix's arrival (a late receiver or a wrong clock)
MAX_PLAUSIBLE_SPEED = 70.0  # m/s: consecutive fixes further apart than this implies (plus the slack) jumped
JUMP_SLACK_M = 1.0  # m: ... plus this (two positions of one epoch, microseconds apart, may differ a little)
ON_PATH_MAX_M = 5.0  # m from the path's polyline (a lane's centre line: half a lane plus GNSS error)
SPEED_MAX_AGE_S = 1.0  # both speeds arrived within this
SPEED_TOLERANCE_MPS = 0.5  # CAN and GNSS speed agree within this ...
SPEED_TOLERANCE_FRACTION = 0.10  # ... or this fraction of the speed, whichever is larger
SPEED_PAIR_MAX_DT_S = 0.2  # a GNSS speed is compared with the CAN speed that arrived nearest, within this
ACTUATION_MAX_AGE_S = 0.5  # the actuation publishes at 50 Hz; its watchdog trips after 200 ms
CONTROLLER_MAX_AGE_S = 1.0  # the controller publishes cic.ControllerState at its rate (10-100 Hz)
LINK_MAX_AGE_S = 1.0  # comm_5g publishes LinkStatus at every update (20 Hz) and every 0.1 s while down
CLOCK_MAX_UNCERTAINTY_MS = Comm5GConfig.clock_max_uncertainty_ms  # comm_5g's own bound (ms)
HISTORY = 512  # readings of each kind kept (a few seconds at 50 Hz)

#: the modes of a human-driven vehicle's controller (it requests in none; an autonomous one requests in all of
#: them, and is never passive)
_QUIET_MODES = (Mode.PASSIVE, Mode.IDLE, Mode.CROSSED)


@dataclass(frozen=True)
class Senders:
    """The senderStamps of the vehicle's own services (the LAN layout of :mod:`services.common.lan`)."""

    gnss: int = lan.GNSS
    can: int = lan.CAN
    actuation: int = lan.ACTUATION
    controller: int = lan.CONTROLLER
    comm_5g: int = lan.COMM_5G


@dataclass(frozen=True)
class Limits:
    clock_max_uncertainty_ms: float = CLOCK_MAX_UNCERTAINTY_MS


@dataclass(frozen=True)
class Fix:
    at: float  # s, wall clock, when it arrived
    sample: float  # s, its fix time (the Envelope's sampleTimeStamp)
    lat: float
    lon: float


@dataclass(frozen=True)
class Speed:
    at: float
    speed: float  # m/s


@dataclass(frozen=True)
class Heading:
    at: float
    heading: float  # rad clockwise from north (GeodeticHeadingReading.northHeading)


@dataclass(frozen=True)
class ControllerReading:
    at: float
    mode: int  # cic.ControllerState.mode (services.controller.safety.Mode)


@dataclass(frozen=True)
class ActuationReading:
    at: float
    state: int
    fault: str


@dataclass(frozen=True)
class LinkReading:
    at: float
    msg: Any  # cic.LinkStatus


@dataclass
class LanRecord:
    """What the vehicle's services sent during the listen window, each with its arrival time (wall s)."""

    senders: Senders = field(default_factory=Senders)
    fixes: deque[Fix] = field(default_factory=lambda: deque(maxlen=HISTORY))
    gnss_speeds: deque[Speed] = field(default_factory=lambda: deque(maxlen=HISTORY))
    can_speeds: deque[Speed] = field(default_factory=lambda: deque(maxlen=HISTORY))
    heading: Heading | None = None
    actuation: deque[ActuationReading] = field(default_factory=lambda: deque(maxlen=HISTORY))
    actuation_count: int = 0
    controller: ControllerReading | None = None
    requests: int = 0  # the controller's acceleration/deceleration requests
    link: LinkReading | None = None
    undecodable: int = 0

    def observe(self, name: str, sender: int, msg: Any, *, at: float, sample: float) -> None:
        """One decoded message of type ``name`` from ``sender`` that arrived at ``at`` (sampled at ``sample``)."""
        s = self.senders
        if name == "opendlv.proxy.GeodeticWgs84Reading" and sender == s.gnss:
            self.fixes.append(Fix(at, sample, float(msg.latitude), float(msg.longitude)))
        elif name == "opendlv.proxy.GeodeticHeadingReading" and sender == s.gnss:
            self.heading = Heading(at, float(msg.northHeading))
        elif name == "opendlv.proxy.GroundSpeedReading" and sender == s.gnss:
            self.gnss_speeds.append(Speed(at, float(msg.groundSpeed)))
        elif name == "opendlv.proxy.GroundSpeedReading" and sender == s.can:
            self.can_speeds.append(Speed(at, float(msg.groundSpeed)))
        elif name == "cic.ActuationStatus" and sender == s.actuation:
            self.actuation.append(ActuationReading(at, int(msg.state), str(msg.fault)))
            self.actuation_count += 1
        elif name == "cic.ControllerState" and sender == s.controller:
            self.controller = ControllerReading(at, int(msg.mode))
        elif name in (REQ_ACCEL, REQ_DECEL) and sender == s.controller:
            self.requests += 1
        elif name == "cic.LinkStatus" and sender == s.comm_5g:
            self.link = LinkReading(at, msg)


@dataclass(frozen=True)
class CheckResult:
    name: str
    ok: bool
    reason: str


def _none_in(what: str, window: float) -> str:
    return f"no {what} in {window:.1f} s"


def _plausible(lat: float, lon: float) -> str | None:
    if not (math.isfinite(lat) and math.isfinite(lon)):
        return f"latitude/longitude not finite ({lat}, {lon})"
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return f"latitude/longitude out of range ({lat}, {lon})"
    if lat == 0.0 and lon == 0.0:
        return "latitude/longitude 0, 0 (a receiver without a fix)"
    return None


def check_gnss(rec: LanRecord, now: float, window: float, inter: Intersection) -> CheckResult:
    name = "gnss fix"
    what = f"GeodeticWgs84Reading from gnss_proxy (senderStamp {rec.senders.gnss})"
    if not rec.fixes:
        return CheckResult(name, False, _none_in(what, window))
    last = rec.fixes[-1]
    age = now - last.at
    if age > FIX_MAX_AGE_S:
        return CheckResult(name, False, f"latest fix arrived {age:.1f} s ago (limit {FIX_MAX_AGE_S:g} s)")
    bad = _plausible(last.lat, last.lon)
    if bad:
        return CheckResult(name, False, bad)
    lag = last.at - last.sample
    if abs(lag) > FIX_MAX_LAG_S:
        side = "after" if lag > 0 else "before"
        return CheckResult(
            name,
            False,
            f"fix arrived {abs(lag):.1f} s {side} its fix time (limit {FIX_MAX_LAG_S:g} s: receiver lag or clock)",
        )
    fixes = list(rec.fixes)
    for a, b in zip(fixes, fixes[1:], strict=False):
        dt = b.sample - a.sample
        if dt < 0 or _plausible(a.lat, a.lon) or _plausible(b.lat, b.lon):
            continue
        # local ENU metres of the intersection's frame (exact near it, and a jump is no subtle distance)
        (ea, na), (eb, nb) = inter.to_enu(a.lat, a.lon), inter.to_enu(b.lat, b.lon)
        d = math.hypot(eb - ea, nb - na)
        if d > MAX_PLAUSIBLE_SPEED * dt + JUMP_SLACK_M:
            return CheckResult(
                name,
                False,
                f"position jumped {d:.0f} m in {dt:.2f} s (over {MAX_PLAUSIBLE_SPEED:g} m/s + {JUMP_SLACK_M:g} m)",
            )
    rate = len(fixes) / window if window > 0 else 0.0
    return CheckResult(
        name, True, f"{last.lat:.6f}, {last.lon:.6f}, {age:.2f} s old, fix time lag {lag:.2f} s, {rate:.0f} fixes/s"
    )


def _fresh_heading(rec: LanRecord, now: float) -> float | None:
    """gnss_proxy's heading if it arrived within ``HEADING_FRESH_S`` (the controller's own limit)."""
    h = rec.heading
    if h is None or now - h.at > HEADING_FRESH_S or not math.isfinite(h.heading):
        return None
    return h.heading


def check_path(rec: LanRecord, now: float, inter: Intersection, path: str | None) -> CheckResult:
    name = "on path"
    if not rec.fixes or now - rec.fixes[-1].at > FIX_MAX_AGE_S or _plausible(rec.fixes[-1].lat, rec.fixes[-1].lon):
        return CheckResult(name, False, "no fresh, plausible GNSS fix to place the vehicle")
    fix = rec.fixes[-1]
    e, n = inter.to_enu(fix.lat, fix.lon)
    how = ""
    if path is None:  # the path the controller would choose: by projection and heading
        heading = _fresh_heading(rec, now)
        m = match_path(inter, e, n, heading)
        if m is None:
            return CheckResult(name, False, f"{inter.name} has no paths")
        which, pname = f"nearest path {m.name}", m.name
        if m.ambiguous:
            how = " (another path fits about as well" + ("" if heading is not None else ": no fresh GNSS heading") + ")"
        elif heading is not None:
            how = " (by position and GNSS heading)"
    else:
        which, pname = f"path {path}", path
    p = inter.paths[pname]
    pos = float(p.project(e, n))
    pe, pn = p.position_at(min(max(pos, p.start), p.end))  # the polyline ends at the path's ends
    d = math.hypot(e - pe, n - pn)
    where = f"path position {pos:.1f} m, {math.hypot(e, n):.0f} m from the centre of {inter.name}"
    if d > ON_PATH_MAX_M:
        return CheckResult(name, False, f"{d:.1f} m from the {which}{how} (limit {ON_PATH_MAX_M:g} m); {where}")
    return CheckResult(name, True, f"{d:.1f} m from {pname}, {where}{how}")


def check_speed(rec: LanRecord, now: float, window: float) -> CheckResult:
    name = "speed"
    s = rec.senders
    for label, readings, sender in (("CAN", rec.can_speeds, s.can), ("GNSS", rec.gnss_speeds, s.gnss)):
        who = f"{label} GroundSpeedReading (senderStamp {sender})"
        if not readings:
            return CheckResult(name, False, _none_in(who, window))
        age = now - readings[-1].at
        if age > SPEED_MAX_AGE_S:
            return CheckResult(name, False, f"latest {who} arrived {age:.1f} s ago (limit {SPEED_MAX_AGE_S:g} s)")
    diffs: list[float] = []
    for g in rec.gnss_speeds:
        nearest = _nearest(rec.can_speeds, g.at)
        if abs(nearest.at - g.at) <= SPEED_PAIR_MAX_DT_S:
            diffs.append(abs(nearest.speed - g.speed))
    v_can, v_gnss = rec.can_speeds[-1].speed, rec.gnss_speeds[-1].speed
    both = f"CAN {v_can:.2f} m/s, GNSS {v_gnss:.2f} m/s"
    if not diffs:
        return CheckResult(name, False, f"{both}, but none of them arrived within {SPEED_PAIR_MAX_DT_S:g} s")
    tol = max(SPEED_TOLERANCE_MPS, SPEED_TOLERANCE_FRACTION * max(abs(v_can), abs(v_gnss)))
    diff = statistics.median(diffs)
    how = f"median difference {diff:.2f} m/s over {len(diffs)} pairs (limit {tol:.2f})"
    return CheckResult(name, diff <= tol, f"{both}: {how}" if diff <= tol else f"{both} disagree: {how}")


def _nearest(readings: Sequence[Speed] | deque[Speed], at: float) -> Speed:
    """The reading that arrived nearest to ``at`` (``readings`` is not empty)."""
    return min(readings, key=lambda r: abs(r.at - at))


def _tripped(r: ActuationReading) -> bool:
    """The watchdog had tripped when ``r`` was sent (in dry run the fault says so)."""
    return r.state == ActuationState.WATCHDOG or (r.state == ActuationState.DRY_RUN and r.fault.startswith("watchdog"))


def _mode_name(mode: int) -> str:
    try:
        return Mode(mode).name.lower().replace("_", "-")
    except ValueError:
        return f"mode {mode}"


def _human_driven(rec: LanRecord, now: float) -> str | None:
    """Why the controller's own messages say it sends no requests (a human-driven vehicle), or None."""
    c = rec.controller
    if c is None or now - c.at > CONTROLLER_MAX_AGE_S:
        return None
    if c.mode == Mode.PASSIVE:
        return "controller passive"
    if c.mode in _QUIET_MODES and rec.requests == 0:
        return f"controller {_mode_name(c.mode)}, no requests sent"
    return None


def check_actuation(rec: LanRecord, now: float, window: float) -> CheckResult:
    name = "actuation"
    if not rec.actuation:
        return CheckResult(name, False, _none_in(f"cic.ActuationStatus (senderStamp {rec.senders.actuation})", window))
    last = rec.actuation[-1]
    age = now - last.at
    rate = rec.actuation_count / window if window > 0 else 0.0
    if age > ACTUATION_MAX_AGE_S:
        return CheckResult(
            name, False, f"stopped: latest ActuationStatus {age:.1f} s ago (limit {ACTUATION_MAX_AGE_S:g} s)"
        )
    fault = f": {last.fault}" if last.fault else ""
    alive = f"{rate:.0f} statuses/s"
    try:
        state = ActuationState(last.state)
    except ValueError:
        return CheckResult(name, False, f"unknown state {last.state}{fault}")
    if state == ActuationState.WATCHDOG:
        return CheckResult(name, False, f"watchdog tripped{fault}")
    if state == ActuationState.DISARMED:
        return CheckResult(name, False, f"disarmed{fault}")
    if state == ActuationState.DRY_RUN:
        human = _human_driven(rec, now)
        if human is not None:  # its watchdog trips, by design: nothing requests, nothing is sent
            return CheckResult(name, True, f"dry run, human-driven ({human}): no requests expected, {alive}")
        if _tripped(last):
            c = rec.controller
            says = (
                f"the controller is {_mode_name(c.mode)} and sent {rec.requests} requests"
                if c is not None and now - c.at <= CONTROLLER_MAX_AGE_S
                else f"no fresh cic.ControllerState (senderStamp {rec.senders.controller}) says human-driven"
            )
            return CheckResult(name, False, f"dry run, but watchdog tripped{fault} ({says})")
    tripped = sum(1 for r in rec.actuation if _tripped(r))
    label = "armed" if state == ActuationState.ARMED else f"dry run{f' ({last.fault})' if last.fault else ''}"
    if tripped:
        return CheckResult(
            name, False, f"{label}, but the watchdog tripped in {tripped} of the {len(rec.actuation)} statuses"
        )
    if state == ActuationState.DRY_RUN and last.fault:  # disarmed in dry run: the fault hides the watchdog
        return CheckResult(name, True, f"{label}, {alive}")
    return CheckResult(name, True, f"{label}, watchdog fed, {alive}")


def _link(rec: LanRecord, now: float, window: float) -> tuple[Any, str | None]:
    """The fresh LinkStatus, or (None, why there is none)."""
    if rec.link is None:
        return None, _none_in(f"cic.LinkStatus from comm_5g (senderStamp {rec.senders.comm_5g})", window)
    age = now - rec.link.at
    if age > LINK_MAX_AGE_S:
        return None, f"latest cic.LinkStatus arrived {age:.1f} s ago (limit {LINK_MAX_AGE_S:g} s)"
    return rec.link.msg, None


def check_link(rec: LanRecord, now: float, window: float) -> CheckResult:
    name = "5g link"
    ls, why = _link(rec, now, window)
    if ls is None:
        return CheckResult(name, False, str(why))
    n = int(ls.activeLinks)
    links = f"{n} active link{'' if n == 1 else 's'}"
    rtt = float(ls.stateRtt)
    rtt_text = (
        f"state RTT {rtt:.1f} ms (p50 {float(ls.stateRttP50):.1f}, p99 {float(ls.stateRttP99):.1f} ms)"
        if rtt > 0
        else "no state RTT measured yet"
    )
    if int(ls.status) != 1:
        return CheckResult(name, False, f"down ({links}: no update replayed on the LAN lately); {rtt_text}")
    if rtt <= 0:
        return CheckResult(name, False, f"up ({links}), but {rtt_text}")
    return CheckResult(name, True, f"up, {links}, {rtt_text}")


def check_subscription(rec: LanRecord, now: float, window: float) -> CheckResult:
    name = "subscription"
    ls, why = _link(rec, now, window)
    if ls is None:
        return CheckResult(name, False, str(why))
    node = int(ls.nodeId)
    if node:
        return CheckResult(name, True, f"Hermes accepted: nodeId {node}, serverEpoch {int(ls.serverEpoch)}")
    if int(ls.status) == 1:  # a comm_5g older than LinkStatus.nodeId: updates replayed, so it is subscribed
        return CheckResult(name, True, "Hermes accepted (updates are replayed; this comm_5g does not say its nodeId)")
    err = str(ls.subscriptionError)
    return CheckResult(name, False, f"not subscribed: {err}" if err else "not subscribed (no attempt has ended yet)")


def check_clock(rec: LanRecord, now: float, window: float, limits: Limits) -> CheckResult:
    name = "clock"
    ls, why = _link(rec, now, window)
    if ls is None:
        return CheckResult(name, False, str(why))
    status = int(ls.clockStatus)
    unc = float(ls.clockUncertainty)
    offset_ms = int(ls.clockOffset) / 1000.0
    reason = f" ({ls.clockReason})" if ls.clockReason else ""
    limit = limits.clock_max_uncertainty_ms
    if status == ClockStatus.UNKNOWN:
        return CheckResult(name, False, f"offset to Hermes unknown: no round trip yet{reason}")
    shown = f"offset to Hermes {offset_ms:+.3f} ms +- {unc:.1f} ms"
    if status == ClockStatus.OK and 0.0 <= unc <= limit:
        return CheckResult(name, True, f"{shown} (limit {limit:g} ms)")
    if status == ClockStatus.OK:
        return CheckResult(name, False, f"{shown}: over the {limit:g} ms limit")
    names = {int(ClockStatus.UNCERTAIN): "uncertain", int(ClockStatus.JUMPED): "jumped"}
    state = names.get(status, f"status {status}")
    return CheckResult(name, False, f"{state}: {shown}{reason}")


def run_checks(
    rec: LanRecord,
    now: float,
    intersection: Intersection,
    *,
    window: float,
    path: str | None = None,
    limits: Limits | None = None,
) -> list[CheckResult]:
    """Every check, in the order printed, of what was recorded over the last ``window`` s up to ``now``."""
    lim = limits or Limits()
    return [
        check_gnss(rec, now, window, intersection),
        check_path(rec, now, intersection, path),
        check_speed(rec, now, window),
        check_actuation(rec, now, window),
        check_link(rec, now, window),
        check_subscription(rec, now, window),
        check_clock(rec, now, window, lim),
    ]


def format_results(results: Sequence[CheckResult]) -> list[str]:
    width = max((len(r.name) for r in results), default=0)
    return [f"{'ok' if r.ok else 'FAIL':<4}  {r.name:<{width}}  {r.reason}" for r in results]


# -- the adapter: an OD4 session feeding a record -----------------------------------------------------------
async def listen(cid: int, *, seconds: float, mcast_if: str | None, senders: Senders | None = None) -> LanRecord:
    """Join OD4 session ``cid`` on ``mcast_if`` for ``seconds`` and record what the vehicle's services send."""
    from odvd import Envelope, default_message_set
    from odvd.errors import WireError
    from odvd.session import OD4Session

    ms = default_message_set()
    rec = LanRecord(senders or Senders())

    def on_env(env: Envelope) -> None:
        try:
            name = ms.name_of(env.data_type)
            msg = ms.unpack(env)
        except WireError:
            rec.undecodable += 1
            return
        rec.observe(name, env.sender_stamp, msg, at=env.received.to_float(), sample=env.sample.to_float())

    async with OD4Session(cid, mcast_if=mcast_if) as od4:
        od4.on_envelope(on_env)
        await asyncio.sleep(seconds)
    return rec


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.common.runtime import positive_float

    p.add_argument("--cid", type=int, required=True, help="the vehicle's OD4 session (1..254)")
    p.add_argument("--intersection", required=True, help="intersection file (the one the vehicle's services use)")
    p.add_argument("--path", default=None, help="the path the vehicle drives (default: any path of the file)")
    p.add_argument("--seconds", type=positive_float, default=3.0, help="how long to listen on the LAN (default 3)")
    p.add_argument(
        "--mcast-if", default=None, help="interface address for OD4 multicast; 127.0.0.1 keeps traffic on this host"
    )
    p.add_argument(
        "--clock-max-uncertainty-ms",
        type=positive_float,
        default=CLOCK_MAX_UNCERTAINTY_MS,
        help=f"the clock offset's error bound must be at most this (default {CLOCK_MAX_UNCERTAINTY_MS:g}, comm_5g's)",
    )
    for flag, svc in (
        ("gnss", "gnss_proxy"),
        ("can", "can_proxy"),
        ("actuation", "actuation"),
        ("controller", "controller"),
        ("comm-5g", "comm_5g"),
    ):
        default = lan.SENDER_STAMPS[svc]
        p.add_argument(f"--{flag}-id", type=int, default=default, help=f"senderStamp of {svc} (default {default})")


def run(args: argparse.Namespace, out: Any = None) -> int:
    """``cic vehicle check`` with parsed arguments: prints the lines, returns the exit code."""
    from services.common.geometry import Intersection, IntersectionError

    out = out or sys.stdout
    err = sys.stderr
    if not 1 <= args.cid <= 254:
        print(f"cic vehicle check: --cid must be in 1..254, got {args.cid}", file=err)
        return 2
    try:
        inter = Intersection.load(args.intersection)
    except (IntersectionError, OSError) as exc:
        print(f"cic vehicle check: {exc}", file=err)
        return 2
    if args.path is not None and args.path not in inter.paths:
        print(
            f"cic vehicle check: {args.intersection}: no path {args.path!r} (paths: {', '.join(inter.paths)})",
            file=err,
        )
        return 2
    senders = Senders(
        gnss=args.gnss_id,
        can=args.can_id,
        actuation=args.actuation_id,
        controller=args.controller_id,
        comm_5g=args.comm_5g_id,
    )
    try:
        rec = asyncio.run(listen(args.cid, seconds=args.seconds, mcast_if=args.mcast_if, senders=senders))
    except OSError as exc:
        print(
            f"cic vehicle check: cannot join OD4 session {args.cid} on {args.mcast_if or 'the default route'}: {exc}",
            file=err,
        )
        return 2
    results = run_checks(
        rec,
        time.time(),
        inter,
        window=args.seconds,
        path=args.path,
        limits=Limits(clock_max_uncertainty_ms=args.clock_max_uncertainty_ms),
    )
    for line in format_results(results):
        print(line, file=out)
    failed = [r.name for r in results if not r.ok]
    print(
        f"{'FAIL' if failed else 'ok'}: {len(results) - len(failed)} of {len(results)} checks passed"
        + (f" ({', '.join(failed)} failed)" if failed else "")
        + f"; CID {args.cid}, {args.seconds:g} s",
        file=out,
    )
    return 1 if failed else 0

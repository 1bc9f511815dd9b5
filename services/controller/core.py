"""One vehicle's crossing controller as a pure core: :class:`ControllerCore` (its OD4 adapter is
:class:`services.controller.node.ControllerNode`).

The core is a function of (state, inputs, time): the adapter hands it every reading it receives with the
wall-clock time, and calls :meth:`ControllerCore.step` at ``freq`` from ``od4.time_trigger``; the step
returns what to publish.  No sockets, no event loop and no clocks inside the core, so it is tested and
profiled without a network.

One step
--------
1. Own state: the path position of the latest GNSS fix on the own path (``path``, else the path that best
   fits the fix and the heading -- the GNSS heading, or the direction of motion -- chosen again on every fix
   until the vehicle is inside the cooperation zone; no position at all while two paths fit equally well,
   e.g. both directions of a road at standstill), dead-reckoned to ``now`` with the
   own speed (CAN wheel speed if fresh, else GNSS speed, by ``speed_source``); a stale speed is integrated
   with the command last published.
2. Virtual platoon (:class:`~services.controller.platoon.VirtualPlatoon`): every connected vehicle inside
   the cooperation zone (human-driven ones included) until its rear has left the conflict area; order by
   descending path position, frozen while the membership is unchanged; a priority vehicle or a forced order
   from the latest ``cic.TrafficUpdate`` overrides it.  A member whose data stops stays a member (and keeps
   the others in fallback) until it has been silent for ``forget_s``.
3. Safety (:class:`~services.controller.safety.SafetySupervisor`): stale member data (older than
   ``stale_ms`` on top of the link's 99th-percentile state RTT from ``cic.LinkStatus``, whose median must
   stay below ``max_link_delay_ms``), own GNSS or speed stale, ``cic.LinkStatus`` inactive or missing for ``stale_ms``,
   this vehicle's clock offset to Hermes not ok ->
   fallback: brake comfortably to stop before the conflict-area entry line, or, if that needs more than
   ``b_max``, continue across (fallback-continue).  Back to cooperative when everything is fresh again.
   A member reported inactive (``NeighbourState.active`` false) or flagging its own inputs stale
   (``VehicleStatus.inputsStale``) counts as stale at once.
4. Command: cooperative -> the consensus law (:func:`~services.controller.law.step_one`: prediction and
   boundary layer as configured, saturation to ``[-b_max, a_max]``, jerk limit ``law.j_max``), no higher
   than the conflict-area guard allows (:func:`~services.controller.safety.conflict_area_guard`: not into
   the conflict area before the predecessor in the platoon, or any member found inside it, has left it)
   and no lower than a human-driven follower needs to find the area clear (the rear clearance), unless
   that is out of reach and the vehicle can still stop: then it lets the human pass first; fallback
   -> the supervisor's braking (saturated, never jerk-limited: its stopping distance assumes it starts at
   once); fallback-continue, idle (outside the zone) and crossed -> hold speed (or track ``cruise_speed``),
   saturated and jerk-limited; passive (human-driven) -> no request at all.

Before the first own position the vehicle is idle and (autonomous) requests a comfortable deceleration;
no ``cic.ControllerState`` is published then, since comm_5g would take its pathPosition for the truth.

Out-of-sequence neighbour states are dropped per nodeId: a state whose (serverEpoch, globalSequence,
localSequence) is not newer than the last accepted one from that node is counted and ignored.
Malformed values (NaN, infinities, absurd speeds or positions) are counted and ignored.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np

from odvd.types.cic import LinkStatus, NeighbourState, TrafficUpdate
from services.common.counters import counter_dict
from services.common.geometry import Intersection, Path
from services.common.odometry import OdometryCheck
from services.controller import law
from services.controller.law import LawConfig, LawError
from services.controller.platoon import MemberInfo, PlatoonControl, VirtualPlatoon, has_crossed
from services.controller.safety import (
    Mode,
    SafetyConfig,
    SafetyEvent,
    SafetyInputs,
    SafetySupervisor,
    conflict_area_guard,
    rear_clearance,
    required_decel,
)

__all__ = [
    "AUTOMATION_AUTONOMOUS",
    "AUTOMATION_HUMAN",
    "REQ_ACCEL",
    "REQ_DECEL",
    "ControllerConfig",
    "ControllerCore",
    "Neighbour",
    "PathMatch",
    "StepResult",
    "match_path",
]

log = logging.getLogger(__name__)

SpeedSource = Literal["auto", "can", "gnss"]
AgeFrom = Literal["sample", "receipt"]

#: cic.VehicleStatus.automation values
AUTOMATION_AUTONOMOUS = 1
AUTOMATION_HUMAN = 2

MAX_ABS_POSITION_M = 100_000.0  # a path position beyond this is garbage
MAX_SPEED_MPS = 100.0
MAX_ABS_ACCEL = 50.0
MAX_LENGTH_M = 100.0
MAX_STEP_DT_S = 0.1  # longest time step used for jerk limiting and dead reckoning
#: a rear clearance that needs more than this share of a_max is out of reach (actuator lag, jerk limit): the
#: vehicle lets the human-driven follower pass first instead, if it can still stop before the entry line
YIELD_FRACTION = 0.8
MAX_ORDER_PREDICTION_S = 1.0  # the platoon order sees a neighbour at most this far ahead of its state
WRONG_WAY_COST_M = 1000.0  # path matching: penalty for a path that runs against the heading
HEADING_COST_M_PER_RAD = 10.0  # path matching: cost of a heading difference
AMBIGUOUS_M = 1.0  # path matching: a runner-up this close in cost makes the match ambiguous
HEADING_FRESH_S = 1.0  # a GNSS heading older than this is not used for path matching
MOTION_HEADING_M = 2.0  # without a GNSS heading, the direction of motion over this distance is used

REQ_ACCEL = "opendlv.proxy.GroundAccelerationRequest"
REQ_DECEL = "opendlv.proxy.GroundDecelerationRequest"


@dataclass(frozen=True)
class ControllerConfig:
    """Everything one vehicle's controller is configured with (the service's flags, resolved)."""

    whoami: str
    length: float = 4.6  # m
    automation: Literal["autonomous", "human"] = "autonomous"
    path: str | None = None  # own path; None: the nearest path by projection (and heading)
    freq: float = 50.0  # Hz
    law: LawConfig = field(default_factory=LawConfig)
    a_max: float = 2.0  # m/s^2
    b_max: float = 4.0  # m/s^2 (positive)
    stale_ms: float = 300.0
    max_link_delay_ms: float = 400.0  # median state RTT above which the link is too slow to cooperate
    comfort_decel: float = 2.5  # m/s^2
    fallback_min_decel: float = 0.5  # m/s^2, the fallback's braking: at least this ...
    fallback_stop_factor: float = 1.5  # ... and this many times what stops the vehicle at the line
    stop_margin_m: float = 1.0
    recover_after_ms: float = 0.0
    forget_s: float = 60.0  # a silent member is forgotten after this long (0: never)
    speed_source: SpeedSource = "auto"
    # "sample": age from the older of the sample and receipt times; "receipt": from the receipt only
    age_from: AgeFrom = "sample"
    cruise_speed: float | None = None  # m/s outside the platoon (None: hold the current speed)
    cruise_gain: float = 0.5  # 1/s
    r_cz: float | None = None  # cooperation-zone radius (None: the intersection file's)

    def __post_init__(self) -> None:
        if not self.whoami:
            raise ValueError("whoami must not be empty")
        if self.automation not in ("autonomous", "human"):
            raise ValueError(f"automation must be 'autonomous' or 'human', got {self.automation!r}")
        if self.speed_source not in ("auto", "can", "gnss"):
            raise ValueError(f"speed_source must be auto, can or gnss, got {self.speed_source!r}")
        if self.age_from not in ("sample", "receipt"):
            raise ValueError(f"age_from must be sample or receipt, got {self.age_from!r}")
        for name in ("freq", "a_max", "b_max", "stale_ms", "max_link_delay_ms", "comfort_decel", "cruise_gain"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v}")
        for name in ("length", "stop_margin_m", "recover_after_ms", "forget_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        if self.comfort_decel > self.b_max:
            raise ValueError(f"comfort_decel {self.comfort_decel} exceeds b_max {self.b_max}")
        if self.cruise_speed is not None and not (math.isfinite(self.cruise_speed) and self.cruise_speed >= 0):
            raise ValueError(f"cruise_speed must be >= 0, got {self.cruise_speed}")
        if self.r_cz is not None and not (math.isfinite(self.r_cz) and self.r_cz > 0):
            raise ValueError(f"r_cz must be > 0, got {self.r_cz}")
        self.safety  # noqa: B018 - the supervisor's own checks (fallback braking, link delay)

    @property
    def human(self) -> bool:
        return self.automation == "human"

    @property
    def safety(self) -> SafetyConfig:
        return SafetyConfig(
            stale_ms=self.stale_ms,
            comfort_decel=self.comfort_decel,
            b_max=self.b_max,
            stop_margin_m=self.stop_margin_m,
            recover_after_ms=self.recover_after_ms,
            max_link_delay_ms=self.max_link_delay_ms,
            min_decel=self.fallback_min_decel,
            stop_factor=self.fallback_stop_factor,
        )


@dataclass
class Neighbour:
    """The latest accepted state of another vehicle (from ``cic.NeighbourState``)."""

    whoami: str
    node_id: int
    p: float
    v: float
    a: float
    length: float
    t_valid: float  # s, wall clock: when this state was true (see ControllerConfig.age_from)
    human: bool
    active: bool
    proximity: float | None
    ca_exit: float
    path: str | None
    inputs_stale: bool = False  # the vehicle flagged its own sensor inputs stale (VehicleStatus.inputsStale)
    clock_ok: bool = True  # its sample time is on this vehicle's clock (both clock offsets to Hermes known)


@dataclass(frozen=True)
class StepResult:
    """What one step decided, and what the adapter publishes."""

    mode: Mode
    rank: int  # -1: not a member
    platoon_size: int
    order: tuple[str, ...]
    p: float  # own path position (nan before the first fix)
    v: float
    u: float  # the command (0 when none is published)
    request: bool  # publish an acceleration/deceleration request?
    spacing_error: float
    reason: str
    event: SafetyEvent | None


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class PathMatch(NamedTuple):
    name: str
    p: float  # path position on it
    distance: float  # lateral distance to it, m
    ambiguous: bool  # another path fits about as well (same line, or near the centre without a heading)


def match_path(inter: Intersection, e: float, n: float, heading: float | None = None) -> PathMatch | None:
    """The path that best explains ENU ``(e, n)`` driving along ``heading`` (rad clockwise from north).

    Cost: lateral distance plus ``HEADING_COST_M_PER_RAD`` per radian of heading difference (and
    ``WRONG_WAY_COST_M`` against the path's direction).  ``ambiguous`` when the runner-up costs less than
    ``AMBIGUOUS_M`` more, e.g. the two directions of one road without a heading.  ``None``: no path.
    """
    ranked: list[tuple[float, str, float, float]] = []
    for name, path in inter.paths.items():
        p = path.project(e, n)
        pe, pn = path.position_at(p)
        d = math.hypot(e - pe, n - pn)
        cost = d
        if heading is not None and math.isfinite(heading):
            dh = abs(_wrap(heading - path.heading_at(p)))
            cost += HEADING_COST_M_PER_RAD * dh + (WRONG_WAY_COST_M if dh > math.pi / 2 else 0.0)
        ranked.append((cost, name, float(p), d))
    if not ranked:
        return None
    ranked.sort()
    best = ranked[0]
    ambiguous = len(ranked) > 1 and ranked[1][0] - best[0] < AMBIGUOUS_M
    return PathMatch(best[1], best[2], best[3], ambiguous)


@dataclass
class _Reading:
    value: float = math.nan
    t_valid: float | None = None  # None: never received
    t_recv: float = 0.0


#: The controller's counters (health record and metrics), each starting at 0.
COUNTER_NAMES = (
    "steps",
    "neighbour_states",
    "dropped_out_of_sequence",
    "dropped_invalid",
    "dropped_own",
    "traffic_updates",
    "traffic_dropped_out_of_sequence",
    "traffic_other_intersection",
    "link_status",
    "gnss_readings",
    "speed_readings",
    "dropped_invalid_own",
    "dropped_disagrees_odometry",  # own fixes dropped: the track and the wheel speed disagree (see odometry)
    "law_errors",
    "mode_changes",
    "forgotten",
    "waiting_for_path",
    "guard_engaged",  # times the conflict-area guard started to wait for a predecessor
    "guard_steps",  # steps it lowered the law's command
    "rear_clearance_steps",  # steps a human-driven follower's arrival raised it
    "yielded",  # times it let a human-driven follower it could not stay ahead of pass first
)


class ControllerCore:
    """The controller of one vehicle, without I/O (see the module doc)."""

    def __init__(self, cfg: ControllerConfig, intersection: Intersection) -> None:
        self.cfg = cfg
        self.inter = intersection
        if cfg.path is not None and cfg.path not in intersection.paths:
            raise ValueError(f"no path {cfg.path!r} in {intersection.source} (paths: {sorted(intersection.paths)})")
        self.r_cz = cfg.r_cz if cfg.r_cz is not None else intersection.r_cz
        self.law_cfg = cfg.law
        self.supervisor = SafetySupervisor(cfg.safety)
        self.platoon = VirtualPlatoon(self.r_cz)
        self.control = PlatoonControl()
        self.neighbours: dict[str, Neighbour] = {}
        self._seq: dict[int, tuple[int, int, int]] = {}
        self._traffic_seq: tuple[int, int] | None = None
        self._ca_exit_all = max(p.ca_exit for p in intersection.paths.values())
        # own state
        self.path_name: str | None = cfg.path
        self._path: Path | None = intersection.path(cfg.path) if cfg.path else None
        self._path_locked = cfg.path is not None
        self._fix_p = math.nan
        self._fix_t: float | None = None
        self._fix_new = False
        self._heading = _Reading()
        self._speed = {"can": _Reading(), "gnss": _Reading()}
        self._accel = _Reading(0.0)
        self._p_est = math.nan
        self._v_dr = math.nan  # dead-reckoned speed while the speed input is stale
        self._link_status: int | None = None
        self._clock_fault: str | None = "no LinkStatus yet"  # this vehicle's clock offset to Hermes not ok
        self._link_t: float | None = None
        self._link_delay_ms = 0.0  # the link's median state RTT (LinkStatus.stateRttP50), 0 until measured
        self._link_delay_p99_ms = 0.0  # and its 99th percentile (stateRttP99)
        self._guarding: str | None = None  # the predecessor the conflict-area guard waits for
        self._yielding: str | None = None  # the human-driven follower let pass first (see _start_yield)
        self._resume_v: float | None = None  # the speed to regain after the guard held the vehicle back
        self._u_prev: float | None = None
        self._t_prev: float | None = None
        self._graph_key: tuple[int, bytes, bytes] | None = None
        self._graph_cache: law.PlatoonGraph | None = None
        self._fix_prox = math.nan
        self._odometry = OdometryCheck()
        self._gnss_fault: str | None = None  # why the own fixes are not believed now (None: they are)
        self._motion_anchor: tuple[float, float] | None = None
        self._motion_heading: float | None = None
        self.reason = "starting"
        self.last: StepResult | None = None
        self.counters: dict[str, int] = counter_dict(COUNTER_NAMES)

    # -- times ----------------------------------------------------------------------------------------
    def _valid_time(self, t_sample: float | None, t_recv: float) -> float:
        if self.cfg.age_from == "receipt" or t_sample is None or t_sample <= 0 or not math.isfinite(t_sample):
            return t_recv
        return min(t_sample, t_recv)

    @staticmethod
    def _age_ms(t_valid: float | None, now: float) -> float:
        return math.inf if t_valid is None else max(0.0, (now - t_valid) * 1000.0)

    # -- own sensors (gnss_proxy, can_proxy) ------------------------------------------------------------
    def on_wgs84(self, lat: float, lon: float, t_sample: float | None, t_recv: float) -> bool:
        """A GNSS fix of the own vehicle.  Returns False if it was dropped as invalid."""
        if not (_finite(lat, lon) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            self.counters["dropped_invalid_own"] += 1
            return False
        e, n = self.inter.to_enu(lat, lon)
        t_valid = self._valid_time(t_sample, t_recv)
        self._odometry.on_fix(t_valid, e, n)
        fault = self._odometry.fault()
        if fault is not None:  # fresh but wrong (a proxy that publishes without a fix): dead-reckon instead
            if self._gnss_fault is None:
                log.warning("%s: own GNSS fixes dropped: %s", self.cfg.whoami, fault)
            self._gnss_fault = fault
            self.counters["dropped_disagrees_odometry"] += 1
            return False
        if self._gnss_fault is not None:
            log.info("%s: own GNSS track agrees with the wheel speed again", self.cfg.whoami)
            self._gnss_fault = None
        if self._path_locked and self.cfg.path is None and math.hypot(e, n) > self.r_cz:
            self._path_locked = False  # out of the zone: the next approach may be on another road
        if not self._path_locked and not self._choose_path(e, n, t_recv):
            self.counters["waiting_for_path"] += 1
            return False
        assert self._path is not None
        p = float(self._path.project(e, n))
        if not (math.isfinite(p) and abs(p) < MAX_ABS_POSITION_M):
            self.counters["dropped_invalid_own"] += 1
            return False
        self._fix_p = p
        self._fix_prox = math.hypot(e, n)
        self._fix_t = t_valid
        self._fix_new = True
        self.counters["gnss_readings"] += 1
        return True

    def _choose_path(self, e: float, n: float, now: float) -> bool:
        """Own path by projection and heading (GNSS heading, else the direction of motion); False: not yet."""
        heading: float | None = None
        if self._heading.t_valid is not None and now - self._heading.t_recv <= HEADING_FRESH_S:
            heading = self._heading.value
        elif self._motion_anchor is not None:
            de, dn = e - self._motion_anchor[0], n - self._motion_anchor[1]
            if math.hypot(de, dn) >= MOTION_HEADING_M:
                self._motion_heading = math.atan2(de, dn)
                self._motion_anchor = (e, n)
            heading = self._motion_heading
        if self._motion_anchor is None:
            self._motion_anchor = (e, n)
        m = match_path(self.inter, e, n, heading)
        if m is None or (m.ambiguous and self._path is None):
            return False  # e.g. standing on a two-way road without a heading: wait (or give --path)
        if not m.ambiguous and m.name != self.path_name:
            log.info("own path: %s (by projection%s)", m.name, " and heading" if heading is not None else "")
            self.path_name = m.name
            self._path = self.inter.path(m.name)
        # lock once inside the cooperation zone on an unambiguous match
        if not m.ambiguous and math.hypot(e, n) <= self.r_cz:
            self._path_locked = True
            log.info("own path %s locked", m.name)
        return True

    def on_heading(self, heading: float, t_sample: float | None, t_recv: float) -> bool:
        if not math.isfinite(heading):
            self.counters["dropped_invalid_own"] += 1
            return False
        self._heading = _Reading(heading, self._valid_time(t_sample, t_recv), t_recv)
        return True

    def on_speed(self, source: Literal["can", "gnss"], v: float, t_sample: float | None, t_recv: float) -> bool:
        if not (math.isfinite(v) and -1.0 <= v <= MAX_SPEED_MPS):
            self.counters["dropped_invalid_own"] += 1
            return False
        t_valid = self._valid_time(t_sample, t_recv)
        self._speed[source] = _Reading(max(0.0, v), t_valid, t_recv)
        if source == "can":
            self._odometry.on_speed(t_valid, max(0.0, v))
        self.counters["speed_readings"] += 1
        return True

    def on_acceleration(self, ax: float, t_sample: float | None, t_recv: float) -> bool:
        if not (math.isfinite(ax) and abs(ax) <= MAX_ABS_ACCEL):
            self.counters["dropped_invalid_own"] += 1
            return False
        self._accel = _Reading(ax, self._valid_time(t_sample, t_recv), t_recv)
        return True

    def _speed_reading(self, now: float) -> tuple[_Reading, str]:
        src = self.cfg.speed_source
        if src != "auto":
            return self._speed[src], src
        can, gnss = self._speed["can"], self._speed["gnss"]
        if self._age_ms(can.t_valid, now) <= self.cfg.stale_ms:
            return can, "can"
        if gnss.t_valid is not None and (can.t_valid is None or gnss.t_valid > can.t_valid):
            return gnss, "gnss"
        return can, "can"

    # -- comm_5g ---------------------------------------------------------------------------------------
    def on_neighbour(self, msg: NeighbourState, sender_stamp: int, t_sample_env: float | None, t_recv: float) -> bool:
        """A ``cic.NeighbourState``; returns True if accepted (False: dropped and counted)."""
        st = msg.status
        whoami = str(st.whoami)
        node_id = int(msg.nodeId) or int(sender_stamp)
        if whoami == self.cfg.whoami:
            self.counters["dropped_own"] += 1
            return False
        p, v, a, length = (
            float(st.pathPosition),
            float(st.speedLongitudinal),
            float(st.acceleration),
            float(st.length),
        )
        if (
            not whoami
            or not (math.isfinite(p) and abs(p) < MAX_ABS_POSITION_M)
            or not (math.isfinite(v) and -1.0 <= v <= MAX_SPEED_MPS)
            or not (math.isfinite(length) and 0.0 <= length <= MAX_LENGTH_M)
        ):
            self.counters["dropped_invalid"] += 1
            log.debug("dropped an invalid neighbour state from node %d (%r)", node_id, whoami)
            return False
        if not (math.isfinite(a) and abs(a) <= MAX_ABS_ACCEL):
            a = 0.0
        seq = (int(msg.serverEpoch), int(msg.globalSequence), int(st.localSequence))
        last = self._seq.get(node_id)
        if last is not None and seq <= last:
            self.counters["dropped_out_of_sequence"] += 1
            log.debug("dropped an out-of-sequence state from node %d: %s <= %s", node_id, seq, last)
            return False
        self._seq[node_id] = seq
        self.counters["neighbour_states"] += 1
        active = bool(msg.active)
        old = self.neighbours.get(whoami)
        if not active:
            if old is not None:
                old.active = False  # keeps its last data (and its membership) until forgotten
                old.node_id = node_id
            return True
        # when its state was true, on this vehicle's clock: comm_5g corrected it with both clocks' offsets
        # to Hermes (NeighbourState.sampleTimestamp); without that correction the state cannot be used
        clock_ok = int(msg.clockStatus) == 1 and int(msg.sampleTimestamp) > 0
        t_sample: float | None = int(msg.sampleTimestamp) * 1e-6 if clock_ok else t_sample_env
        lat, lon, heading = float(st.latitude), float(st.longitude), float(st.heading)
        prox = float(st.proximity)
        have_pos = _finite(lat, lon) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and (lat, lon) != (0.0, 0.0)
        proximity: float | None = prox if math.isfinite(prox) and prox > 0 else None
        path_name = old.path if old is not None else None
        ca_exit = old.ca_exit if old is not None else self._ca_exit_all
        outside = proximity is not None and proximity > self.r_cz
        if have_pos and (proximity is None or path_name is None or outside):
            # its path (for its conflict-area exit): matched until it is inside the zone, then kept (a new
            # approach on another road re-matches once it has been outside the zone)
            e, n = self.inter.to_enu(lat, lon)
            if proximity is None:
                proximity = math.hypot(e, n)
            m = match_path(self.inter, e, n, heading if math.isfinite(heading) else None)
            if m is not None and not m.ambiguous:
                path_name = m.name
                ca_exit = self.inter.path(path_name).ca_exit
        self.neighbours[whoami] = Neighbour(
            whoami=whoami,
            node_id=node_id,
            p=p,
            v=max(0.0, v),
            a=a,
            length=length,
            t_valid=self._valid_time(t_sample, t_recv),
            human=int(st.automation) == AUTOMATION_HUMAN,
            active=True,
            inputs_stale=bool(st.inputsStale),
            clock_ok=clock_ok,
            proximity=proximity,
            ca_exit=ca_exit,
            path=path_name,
        )
        return True

    def on_traffic_update(self, msg: TrafficUpdate, t_recv: float) -> bool:
        """A ``cic.TrafficUpdate``: the control-side information (priority vehicle, forced order)."""
        m = msg
        inter_name = str(m.intersection)
        if inter_name and inter_name != self.inter.name:
            self.counters["traffic_other_intersection"] += 1
            return False
        seq = (int(m.serverEpoch), int(m.globalSequence))
        if self._traffic_seq is not None and seq <= self._traffic_seq:
            self.counters["traffic_dropped_out_of_sequence"] += 1
            return False
        self._traffic_seq = seq
        self.counters["traffic_updates"] += 1
        prio = str(m.priorityVehicle).strip() or None
        forced = tuple(w.strip() for w in str(m.forcedOrder).split(",") if w.strip()) or None
        ctl = PlatoonControl(priority=prio, forced_order=forced)
        if ctl != self.control:
            log.info("control-side order info: priority %s, forced order %s", prio, ",".join(forced or ()) or None)
            self.control = ctl
        return True

    def on_link_message(self, msg: LinkStatus, t_recv: float) -> None:
        """A ``cic.LinkStatus`` as it came off the LAN."""
        self.on_link_status(
            int(msg.status),
            t_recv,
            int(msg.clockStatus),
            str(msg.clockReason),
            float(msg.stateRttP50),
            float(msg.stateRttP99),
        )

    def on_link_status(
        self,
        status: int,
        t_recv: float,
        clock_status: int = 1,
        clock_reason: str = "",
        state_rtt_ms: float = 0.0,
        state_rtt_p99_ms: float = 0.0,
    ) -> None:
        """comm_5g's ``cic.LinkStatus``: the link, its median and 99th-percentile state RTT (``stateRttP50``,
        ``stateRttP99``, 0 until measured) and this vehicle's clock offset to Hermes (1: ok)."""
        self._link_status = int(status)
        self._link_t = t_recv
        self._link_delay_ms = float(state_rtt_ms)
        self._link_delay_p99_ms = float(state_rtt_p99_ms)
        self._clock_fault = None if clock_status == 1 else (clock_reason or f"clock status {clock_status}")
        self.counters["link_status"] += 1

    # -- the step -------------------------------------------------------------------------------------
    def _own_estimate(self, now: float, dt: float) -> tuple[float, float, float, float]:
        """Own (p, v, gnss age ms, speed age ms), dead-reckoned to ``now``."""
        reading, _src = self._speed_reading(now)
        speed_age = self._age_ms(reading.t_valid, now)
        if reading.t_valid is None:
            v = 0.0 if math.isnan(self._v_dr) else self._v_dr
        elif speed_age <= self.cfg.stale_ms:
            v = reading.value
            self._v_dr = v
        else:  # stale: integrate what we asked for (braking in fallback)
            if math.isnan(self._v_dr):
                self._v_dr = reading.value
            self._v_dr = max(0.0, self._v_dr + (self._u_prev or 0.0) * dt)
            v = self._v_dr
        gnss_age = self._age_ms(self._fix_t, now)
        if self._fix_new and self._fix_t is not None:
            self._p_est = self._fix_p + v * max(0.0, min(now - self._fix_t, 10.0))
            self._fix_new = False
        elif not math.isnan(self._p_est):
            self._p_est += v * dt
        return self._p_est, v, gnss_age, speed_age

    def _hold_or_cruise(self, v: float, dt: float) -> float:
        """Track ``cruise_speed``; without one, hold the speed, or first regain the one the conflict-area
        guard found the vehicle at (see :meth:`_note_guard`)."""
        target = self.cfg.cruise_speed
        if target is None and self._resume_v is not None and self._guarding is None:
            if v >= self._resume_v - 0.05:
                self._resume_v = None  # regained: hold from now on
            else:
                target = self._resume_v
        u = 0.0 if target is None else self.cfg.cruise_gain * (target - v)
        return self._limit(u, dt)

    def _limit(self, u: float, dt: float) -> float:
        u = min(max(u, -self.cfg.b_max), self.cfg.a_max)
        j = self.law_cfg.j_max
        if j is not None and self._u_prev is not None:
            du = j * dt
            u = min(max(u, self._u_prev - du), self._u_prev + du)
        return u

    def step(self, now: float) -> StepResult:
        """One control step at wall-clock time ``now`` (s)."""
        cfg = self.cfg
        self.counters["steps"] += 1
        dt = MAX_STEP_DT_S if self._t_prev is None else min(max(now - self._t_prev, 0.0), MAX_STEP_DT_S)
        self._t_prev = now
        p, v, gnss_age, speed_age = self._own_estimate(now, dt)
        if math.isnan(p) or self._path is None:
            return self._waiting(now, dt, v)
        path = self._path
        # forget members that went silent long ago
        if cfg.forget_s > 0:
            for w in [w for w, nb in self.neighbours.items() if now - nb.t_valid > cfg.forget_s]:
                log.info("forgetting %s: no state for %.0f s", w, cfg.forget_s)
                del self.neighbours[w]
                self.counters["forgotten"] += 1
        if gnss_age <= cfg.stale_ms:
            prox = self._fix_prox
        else:  # dead reckoning: where the path puts the estimate
            pe, pn = path.position_at(p)
            prox = math.hypot(pe, pn)
        own_info = MemberInfo(cfg.whoami, p, cfg.length, path.ca_exit, prox, True, cfg.human)
        infos = [own_info]
        members_before = set(self.platoon.order)
        for nb in self.neighbours.values():
            # a silent or inactive member stays connected (and stale) until forgotten;
            # a vehicle not yet in the platoon must be active, its time on this vehicle's clock, to join
            connected = (nb.active and nb.clock_ok) or nb.whoami in members_before
            # where it is now, as the own position is: an order from the own fresh position against the
            # others' states as sampled (a round trip ago) puts every vehicle ahead of its near-equals, and two
            # vehicles would each take the other's slot
            p_now = nb.p + nb.v * min(max(now - nb.t_valid, 0.0), MAX_ORDER_PREDICTION_S)
            infos.append(MemberInfo(nb.whoami, p_now, nb.length, nb.ca_exit, nb.proximity, connected, nb.human))
        order = self.platoon.update(infos, self.control)
        rank_opt = self.platoon.rank(cfg.whoami)
        in_zone = own_info.distance <= self.r_cz
        crossed = cfg.whoami in self.platoon.crossed or has_crossed(p, cfg.length, path.ca_exit)
        ages: dict[str, float] = {}  # of what came over the link
        for w in order:
            if w == cfg.whoami:
                continue
            nb = self.neighbours[w]
            if not nb.active:
                ages[f"{w} (reported inactive)"] = math.inf
            elif nb.inputs_stale:
                ages[f"{w} (its own inputs stale)"] = math.inf
            elif not nb.clock_ok:
                ages[f"{w} (its time not on this vehicle's clock)"] = math.inf
            else:
                ages[w] = self._age_ms(nb.t_valid, now)
        own_ages = {"own GNSS position": gnss_age, "own speed": speed_age}
        ages["link status"] = self._age_ms(self._link_t, now)  # it comes with each traffic update
        link_active = self._link_status == 1
        decision = self.supervisor.step(
            SafetyInputs(
                now=now,
                p=p,
                v=v,
                ca_entry=path.ca_entry,
                in_zone=in_zone,
                crossed=crossed,
                human=cfg.human,
                link_active=link_active,
                clock_fault=self._clock_fault,
                own_fault=self._gnss_fault,
                member_ages_ms=own_ages,
                link_ages_ms=ages,
                link_delay_ms=self._link_delay_ms,
                link_delay_p99_ms=self._link_delay_p99_ms,
            )
        )
        mode = decision.mode
        if mode in (Mode.IDLE, Mode.CROSSED):
            self._yielding = None
        if decision.event is not None:
            self.counters["mode_changes"] += 1
            self.reason = decision.event.reason
        spacing = 0.0
        members: law.NeighbourStates | None = None
        graph: law.PlatoonGraph | None = None
        if rank_opt is not None and len(order) > 1:
            members = self._member_arrays(order, rank_opt, p, v, now)
            graph = self._graph(rank_opt, members)
            if rank_opt > 0:  # e_k = q_k - q_{k-1} with the virtual positions q = p - c of the law
                q = graph.virtual_positions(members.p, members.v)
                spacing = float(q[rank_opt] - q[rank_opt - 1])
        request = not cfg.human
        if mode == Mode.COOPERATIVE and rank_opt is not None:
            u = self._consensus(rank_opt, v, members, graph, now, dt)
            ahead = order[rank_opt - 1] if rank_opt > 0 else None
            cap = self._guard(ahead, p, v, path.ca_entry, now)
            floor = None if self._yielding is not None else self._rear(order, rank_opt, p, v, path.ca_exit, now)
            if floor is not None and (floor > YIELD_FRACTION * cfg.a_max or (cap is not None and cap < floor)):
                self._start_yield(order[rank_opt + 1], p, v, path.ca_entry)
            if self._yielding is not None:
                # let the human-driven follower pass first: it is the one to wait for
                cap_h = self._guard(self._yielding, p, v, path.ca_entry, now)
                if cap_h is None and self._cleared(self._yielding, now):
                    log.info("%s has crossed: no longer yielding", self._yielding)
                    self._yielding = None
                else:
                    floor = None
                    if cap_h is not None and (cap is None or cap_h < cap):
                        cap, ahead = cap_h, self._yielding
            occupant = self._occupant(order, ahead)
            if occupant is not None:  # a member out of the platoon's order is inside: wait for it as well
                cap_o = self._guard(occupant, p, v, path.ca_entry, now)
                if cap_o is not None and (cap is None or cap_o < cap):
                    cap, ahead, floor = cap_o, occupant, None
            if floor is not None and floor > u:
                u = min(floor, cfg.a_max)
                self.counters["rear_clearance_steps"] += 1
            binding = cap is not None and cap < u
            self._note_guard(ahead if binding else None, v)
            if cap is not None and binding:
                u = max(cap, -cfg.b_max)
                self.counters["guard_steps"] += 1
        elif mode == Mode.FALLBACK:
            u = min(
                max(decision.u_override if decision.u_override is not None else -cfg.comfort_decel, -cfg.b_max),
                0.0,
            )
        elif mode == Mode.PASSIVE:
            u, request = 0.0, False
        else:  # FALLBACK_CONTINUE, IDLE, CROSSED
            u = self._hold_or_cruise(v, dt) if decision.u_override is None else self._limit(decision.u_override, dt)
        if not math.isfinite(u):  # never publish garbage
            self.counters["law_errors"] += 1
            u = -cfg.comfort_decel
        if request:
            self._u_prev = u
        res = StepResult(
            mode=mode,
            rank=-1 if rank_opt is None else rank_opt,
            platoon_size=len(order),
            order=order,
            p=p,
            v=v,
            u=u if request else 0.0,
            request=request,
            spacing_error=spacing if math.isfinite(spacing) else 0.0,
            reason=self.reason,
            event=decision.event,
        )
        self.last = res
        return res

    def _clears_in(self, whoami: str, now: float) -> float | None:
        """Seconds until ``whoami``'s rear passes its conflict-area exit, predicted to now (0 once it has; inf
        if it is stopping first); None if it is not a neighbour."""
        nb = self.neighbours.get(whoami)
        if nb is None:
            return None
        age = min(max(now - nb.t_valid, 0.0), 1.0)
        return max(_time_to_travel(nb.ca_exit + nb.length - nb.p, nb.v, nb.a) - age, 0.0)

    def _cleared(self, whoami: str, now: float) -> bool:
        clears_in = self._clears_in(whoami, now)
        return clears_in is None or clears_in <= 0.0

    def _guard(self, ahead: str | None, p: float, v: float, ca_entry: float, now: float) -> float | None:
        """The conflict-area guard's limit on the command (:func:`~services.controller.safety.conflict_area_guard`):
        the vehicle ``ahead`` (the predecessor in the platoon, or a human-driven follower let pass first),
        predicted to now, must have left the conflict area before the own arrival."""
        if ahead is None or self.cfg.human:
            return None
        clears_in = self._clears_in(ahead, now)
        if clears_in is None:
            return None
        return conflict_area_guard(p, v, ca_entry, clears_in, self.supervisor.cfg)

    def _occupant(self, order: tuple[str, ...], ahead: str | None) -> str | None:
        """A platoon member other than ``ahead`` whose last state puts it inside the conflict area (front
        past its entry, rear not past its exit): a human-driven vehicle that went first, or a vehicle that
        took this one's slot.  The guard waits for it too, whatever the order says."""
        for w in order:
            if w == self.cfg.whoami or w == ahead:
                continue
            nb = self.neighbours.get(w)
            path = self._neighbour_path(nb) if nb is not None else None
            if nb is not None and path is not None and nb.p >= path.ca_entry and nb.p - nb.length < nb.ca_exit:
                return w
        return None

    def _start_yield(self, human: str, p: float, v: float, ca_entry: float) -> None:
        """The human-driven follower arrives before this vehicle can leave the conflict area (the rear
        clearance needs more than ``YIELD_FRACTION`` of ``a_max``, or more than the guard behind its own
        predecessor allows): if it can still stop before the entry line at ``comfort_decel``, it lets the
        human pass first and waits for it as for a predecessor, until the human has crossed; otherwise it
        does the most it can to clear (the rear clearance at ``a_max``).  Not up to ``b_max``: the jerk limit
        and the actuator's lag take a few tenths of a second to reach it, and a yield that turns out not to
        stop in time ends in the worst place, slowed down at the entry with the human arriving."""
        cfg = self.supervisor.cfg
        if required_decel(v, ca_entry - p - cfg.stop_margin_m) > cfg.comfort_decel:
            return
        self._yielding = human
        self.counters["yielded"] += 1
        log.info("cannot leave the conflict area before %s (human-driven) arrives: letting it pass first", human)

    def _rear(self, order: tuple[str, ...], rank: int, p: float, v: float, ca_exit: float, now: float) -> float | None:
        """The rear clearance's floor on the command (:func:`~services.controller.safety.rear_clearance`)
        when the follower in the platoon is human-driven (an autonomous one holds itself back)."""
        if rank + 1 >= len(order) or self.cfg.human:
            return None
        behind = self.neighbours.get(order[rank + 1])
        if behind is None or not behind.human:
            return None
        path = self._neighbour_path(behind)
        if path is None:
            return None
        age = min(max(now - behind.t_valid, 0.0), 1.0)
        arrives_in = _time_to_travel(path.ca_entry - behind.p, behind.v, max(behind.a, 0.0)) - age
        return rear_clearance(ca_exit + self.cfg.length - p, v, max(arrives_in, 0.0), self.supervisor.cfg)

    def _neighbour_path(self, nb: Neighbour) -> Path | None:
        try:
            return self.inter.path(nb.path) if nb.path else None
        except (KeyError, ValueError):
            return None

    def _note_guard(self, waiting_for: str | None, v: float) -> None:
        """Log (and count) when the guard starts to hold the vehicle back, and when it lets go.  The speed
        it had then is the one to resume (:meth:`_hold_or_cruise`) once nobody is left to agree with: a
        vehicle the guard stopped must not stay stopped when its platoon has crossed."""
        if waiting_for == self._guarding:
            return
        if waiting_for is not None:
            if self._resume_v is None:
                self._resume_v = v
            self.counters["guard_engaged"] += 1
            log.info("conflict-area guard: waiting for %s to leave the conflict area", waiting_for)
        else:
            log.info("conflict-area guard released")
        self._guarding = waiting_for

    def _waiting(self, now: float, dt: float, v: float) -> StepResult:
        """No own position yet: idle, and (autonomous) a comfortable deceleration request."""
        self.reason = "waiting for the own GNSS position"
        request = not self.cfg.human
        u = 0.0
        if request:
            u = min(max(-self.cfg.comfort_decel, -self.cfg.b_max), 0.0)
            self._u_prev = u
        res = StepResult(Mode.IDLE, -1, 0, (), math.nan, v, u, request, 0.0, self.reason, None)
        self.last = res
        return res

    def _member_arrays(self, order: tuple[str, ...], rank: int, p: float, v: float, now: float) -> law.NeighbourStates:
        m = len(order)
        pa = np.empty(m)
        va = np.empty(m)
        aa = np.zeros(m)
        ta = np.empty(m)
        la = np.empty(m)
        ha = np.zeros(m, dtype=bool)
        for k, w in enumerate(order):
            if k == rank:
                pa[k], va[k], ta[k], la[k], ha[k] = p, v, now, self.cfg.length, self.cfg.human
            else:
                nb = self.neighbours[w]
                pa[k], va[k], aa[k], ta[k], la[k], ha[k] = nb.p, nb.v, nb.a, nb.t_valid, nb.length, nb.human
        return law.NeighbourStates(pa, va, aa, ta, la, ha)

    def _graph(self, rank: int, members: law.NeighbourStates) -> law.PlatoonGraph:
        """The law's per-membership constants, computed again only when the rank, the lengths or who is
        human-driven change."""
        human = members.human
        key = (rank, members.length.tobytes(), b"" if human is None else human.tobytes())
        if self._graph_key != key or self._graph_cache is None:
            self._graph_cache = law.platoon_graph([rank], members.length, self.law_cfg, human=human)
            self._graph_key = key
        return self._graph_cache

    def _consensus(
        self,
        rank: int,
        v: float,
        members: law.NeighbourStates | None,
        graph: law.PlatoonGraph | None,
        now: float,
        dt: float,
    ) -> float:
        """The law's command for the own slot (:func:`law.step_one` with the cached graph)."""
        if members is None or graph is None:  # alone in the platoon: nobody to agree with
            return self._hold_or_cruise(v, dt)
        own_a = self._accel.value if self._age_ms(self._accel.t_valid, now) <= self.cfg.stale_ms else 0.0
        try:
            return law.step_one(
                rank,
                float(members.p[rank]),
                v,
                members,
                now,
                self.law_cfg,
                self.cfg.a_max,
                self.cfg.b_max,
                own_a=own_a,
                u_prev=self._u_prev,
                dt=dt,
                graph=graph,
            )
        except (LawError, ValueError, FloatingPointError) as exc:
            self.counters["law_errors"] += 1
            log.debug("law failed: %s", exc)
            return -self.cfg.comfort_decel

    # -- monitoring -----------------------------------------------------------------------------------
    def staleness_ms(self, now: float) -> dict[str, float | None]:
        """Ages (ms, None: never received) of the inputs, for the health record."""

        def ms(t: float | None) -> float | None:
            return None if t is None else round(self._age_ms(t, now), 1)

        reading, src = self._speed_reading(now)
        member_ages = [
            self._age_ms(self.neighbours[w].t_valid, now)
            for w in self.platoon.order
            if w != self.cfg.whoami and w in self.neighbours
        ]
        return {
            "gnss_age_ms": ms(self._fix_t),
            "speed_age_ms": ms(reading.t_valid),
            "link_status_age_ms": ms(self._link_t),
            "max_member_age_ms": round(max(member_ages), 1) if member_ages else None,
        }

    def speed_source_in_use(self, now: float) -> str:
        return self._speed_reading(now)[1]


def _time_to_travel(s: float, v: float, a: float) -> float:
    """Time to cover ``s`` metres from speed ``v`` at constant acceleration ``a`` (0 if ``s <= 0``; inf if
    the vehicle stops first: a predecessor braking at the line is not about to clear it)."""
    if s <= 0.0:
        return 0.0
    if abs(a) < 1e-6:
        return s / v if v > 0.05 else math.inf
    disc = v * v + 2.0 * a * s
    if disc < 0.0:
        return math.inf
    return (math.sqrt(disc) - v) / a

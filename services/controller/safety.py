"""Fallback decision of one vehicle as a pure state machine (no I/O).

Modes (integers, used on the wire):

====  ====================  =====================================================================
0     idle                  outside the cooperation zone (not a platoon member)
1     cooperative           member, fresh data: the consensus law drives the vehicle
2     fallback              stale data or inactive link: brake to stop before the conflict area
3     fallback-continue     as 2, but it cannot stop before the entry line with ``b_max``: continue
4     passive               human-driven member: is a neighbour, never actuated
5     crossed               has left the conflict area
====  ====================  =====================================================================

Trigger: the link status inactive, this vehicle's clock not ok, an own input (GNSS, speed) older than
``stale_ms``, or a neighbour's state (or the link status, which comes with every traffic update) older than
``stale_ms`` on top of the link's measured delay.
A neighbour's state is already one state round trip old when it arrives (uplink, Hermes' tick, downlink),
and over TCP a lost segment comes again one retransmission timeout later, so its bound is ``stale_ms`` on
top of what the link normally delivers: the 99th percentile of the state RTTs comm_5g measures
(``cic.LinkStatus.stateRttP99``; 0 until measured), at most ``2 max_link_delay_ms``.  A link whose
median state RTT (``stateRttP50``) exceeds ``max_link_delay_ms`` is itself a trigger ("too slow to
cooperate").  Response: brake so as to
stop before the conflict area, ``min(b_max, max(min_decel, stop_factor v^2 / (2 d)))`` where ``d`` is the
distance from the front to the entry line (less a margin): the conflict area is the only place the
vehicles share, so stopping before it is what keeps them apart while nothing is known, and braking no
harder than that keeps the platoon's formation for when the data comes back (a 1 s outage 150 m before the
line costs 0.5 m/s, not 2.5).  If ``v^2 / (2 d)`` exceeds ``b_max`` (or the front is already past the line)
the vehicle holds its speed and continues across (mode 3).  Recovery to cooperative once all data is fresh
again (optionally for ``recover_after_ms``).  Every mode change yields a :class:`SafetyEvent` with a reason.

The conflict-area guard (:func:`conflict_area_guard`) is the last line while cooperative: the law's formation
puts every vehicle's predecessor out of the conflict area before it arrives, but nothing in the law itself
forbids entering early (a start it could not sort out in time, a human driver ahead slowing down).  So a
vehicle whose predecessor will still be inside when it arrives is held back until the predecessor has
cleared.  A human-driven follower cannot be held back: a vehicle with one behind it keeps clear of it
(:func:`rear_clearance`), leaving the conflict area before the human arrives, as far as its own guard
and ``a_max`` allow.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import IntEnum

__all__ = [
    "Mode",
    "SafetyConfig",
    "SafetyDecision",
    "SafetyEvent",
    "SafetyInputs",
    "SafetyState",
    "SafetySupervisor",
    "conflict_area_guard",
    "rear_clearance",
    "required_decel",
    "safety_step",
]

log = logging.getLogger(__name__)

GUARD_GAIN = 2.0  # 1/s, how fast the guard pulls the speed under its envelope


class Mode(IntEnum):
    IDLE = 0
    COOPERATIVE = 1
    FALLBACK = 2
    FALLBACK_CONTINUE = 3
    PASSIVE = 4
    CROSSED = 5


@dataclass(frozen=True)
class SafetyConfig:
    stale_ms: float = 300.0
    comfort_decel: float = 2.5  # m/s^2
    b_max: float = 4.0  # m/s^2, the most the vehicle may brake
    stop_margin_m: float = 1.0  # stop this far before the entry line
    recover_after_ms: float = 0.0  # data must be fresh this long before going back to cooperative
    max_link_delay_ms: float = 400.0  # a slower link (median state RTT) is a trigger of its own
    stop_factor: float = 1.5  # fallback: brake this many times harder than the stop at the line needs
    min_decel: float = 0.5  # m/s^2, and at least this hard
    guard_decel: float = 1.5  # m/s^2: the guard brakes once a stop before the line needs this much
    guard_margin_s: float = 0.1  # the predecessor must have cleared this long before the own arrival
    guard_horizon_s: float = 5.0  # the guard acts this close to the arrival (before that: the law's job)
    # a vehicle ahead of a human-driven follower leaves the conflict area this long before the human's
    # predicted arrival (a driver's speed is not the one predicted: +-1 m/s over seconds), acting from
    # rear_horizon_s before it
    rear_margin_s: float = 0.8
    rear_horizon_s: float = 8.0

    def __post_init__(self) -> None:
        if self.stale_ms <= 0 or self.comfort_decel <= 0 or self.b_max <= 0 or not self.max_link_delay_ms > 0:
            raise ValueError("stale_ms, comfort_decel, b_max and max_link_delay_ms must be > 0")
        if not self.stop_factor >= 1.0 or not 0.0 < self.min_decel <= self.b_max:
            raise ValueError("stop_factor must be >= 1 and min_decel in (0, b_max]")
        if not 0.0 < self.guard_decel <= self.b_max or not self.guard_margin_s >= 0.0:
            raise ValueError("guard_decel must be in (0, b_max] and guard_margin_s >= 0")
        if not self.guard_horizon_s > 0.0 or not self.rear_horizon_s > 0.0 or not self.rear_margin_s >= 0.0:
            raise ValueError("guard_horizon_s and rear_horizon_s must be > 0, rear_margin_s >= 0")
        if self.stop_margin_m < 0 or self.recover_after_ms < 0:
            raise ValueError("stop_margin_m and recover_after_ms must be >= 0")


@dataclass(frozen=True)
class SafetyInputs:
    """Everything the decision needs at one instant."""

    now: float  # s
    p: float  # own path position (front), m
    v: float  # own speed, m/s
    ca_entry: float  # path position of the conflict-area entry line
    in_zone: bool  # inside the cooperation zone (a platoon member)
    crossed: bool = False  # rear has passed ca_exit
    human: bool = False
    link_active: bool = True
    clock_fault: str | None = None  # why this vehicle's clock offset to Hermes is not ok (None: it is)
    own_fault: str | None = None  # why an own input is fresh but not believed (the GNSS track vs the wheels)
    member_ages_ms: Mapping[str, float] = field(default_factory=dict)  # age of each own input (bound: stale_ms)
    # of what comes over the 5G link: each neighbour's latest state, and comm_5g's LinkStatus (which goes out
    # with every traffic update)
    link_ages_ms: Mapping[str, float] = field(default_factory=dict)
    link_delay_ms: float = 0.0  # the link's median state RTT (0: not measured)
    link_delay_p99_ms: float = 0.0  # its 99th percentile: a neighbour's bound is stale_ms + this


@dataclass(frozen=True)
class SafetyEvent:
    t: float
    from_mode: Mode
    to_mode: Mode
    reason: str


@dataclass(frozen=True)
class SafetyState:
    mode: Mode = Mode.IDLE
    fresh_since: float | None = None  # when data became fresh again (for recover_after_ms)


@dataclass(frozen=True)
class SafetyDecision:
    mode: Mode
    u_override: float | None  # None: apply the consensus command; else this acceleration (m/s^2)
    event: SafetyEvent | None
    required_decel: float  # v^2 / (2 d) to stop before the entry line (inf if impossible)


def required_decel(v: float, distance: float) -> float:
    """Deceleration ``v^2 / (2 d)`` to stop within ``distance`` (inf if ``distance <= 0`` and moving)."""
    if v <= 0.0:
        return 0.0
    if distance <= 0.0:
        return math.inf
    return v * v / (2.0 * distance)


def conflict_area_guard(
    p: float, v: float, ca_entry: float, predecessor_clears_in_s: float, cfg: SafetyConfig
) -> float | None:
    """The most a cooperative vehicle may accelerate (m/s^2) so that it does not enter the conflict area
    before its predecessor in the platoon has left it; None when there is no such limit.

    ``predecessor_clears_in_s``: until the predecessor's rear passes its exit (0 once it has, inf if it is
    stopping first).  Within ``guard_horizon_s`` of the own arrival (at the current speed), the
    acceleration may be at most the constant one that reaches the stop line (``stop_margin_m`` before the
    entry) at ``T = clears_in + guard_margin_s``, ``2 (d - v T) / T^2``: positive when the current speed
    arrives later (a creeping vehicle let go would speed up and overshoot into the area), gentle when it
    is a little early, a creep forward from a standstill; where that would stop the vehicle first, the
    stop at the line; past the stop line, the stop (or the wait) before the entry line.  A
    predecessor that is not going to clear keeps the vehicle able to stop before the line: a speed envelope
    ``sqrt(2 guard_decel d)``, braking along the stop profile once on it.  Where stopping at the stop line
    would need more than ``b_max`` but stopping before the entry line itself would not, ``-b_max``: the
    vehicle follows the stop profile with its actuator's lag, so what the stop needs grows as it falls
    behind, and letting go there leaves it slowed down at the entry, to be driven into the area while it is
    still occupied.  No limit only when even the stop before the entry line would need more than ``b_max``
    (too late: it would stop inside).
    """
    to_entry = ca_entry - p
    if predecessor_clears_in_s <= 0.0 or to_entry <= 0.0:  # cleared, or the own front is already in
        return None
    d = to_entry - cfg.stop_margin_m  # to the stop line
    if math.isinf(predecessor_clears_in_s):
        b = _stop_decel(v, d, to_entry)
        if b > cfg.b_max:
            return _last_stop(v, to_entry, cfg)
        if b >= cfg.guard_decel:
            return -b
        return GUARD_GAIN * (math.sqrt(2.0 * cfg.guard_decel * max(d, 0.0)) - v)
    t_clear = predecessor_clears_in_s + cfg.guard_margin_s
    if v > 0.1 and to_entry / v > cfg.guard_horizon_s:
        return None
    # also when the current speed arrives after t_clear: the cap then bounds the law's acceleration (a
    # vehicle creeping towards the line would otherwise be let go, speed up and overshoot into the area)
    if d > 0.0:
        cap = 2.0 * (d - v * t_clear) / (t_clear * t_clear)
        if v + cap * t_clear < 0.0:  # that deceleration stops the vehicle before t_clear: stop at the line
            cap = -required_decel(v, d)
    else:  # past the stop line with the predecessor still to clear: stop (or stay) before the entry line
        cap = -required_decel(v, to_entry)
    return _last_stop(v, to_entry, cfg) if cap < -cfg.b_max else cap


def _last_stop(v: float, to_entry: float, cfg: SafetyConfig) -> float | None:
    """The guard's command once stopping at the stop line needs more than ``b_max``: ``-b_max`` while that
    still stops the vehicle before the entry line, else None (too late: it would stop inside)."""
    return -cfg.b_max if required_decel(v, to_entry) <= cfg.b_max else None


def rear_clearance(to_clear: float, v: float, follower_arrives_in_s: float, cfg: SafetyConfig) -> float | None:
    """The least a cooperative vehicle must accelerate (m/s^2) to have left the conflict area
    (``to_clear``: metres until its rear passes the exit) ``rear_margin_s`` before a human-driven
    follower, who cannot be held back, arrives at it (``follower_arrives_in_s``); None when its current
    speed does that, when the follower's arrival is further than ``rear_horizon_s`` away, or when it has
    cleared.  The caller caps it at ``a_max``: a floor it cannot reach still gives the most it can do."""
    if to_clear <= 0.0 or not follower_arrives_in_s <= cfg.rear_horizon_s:
        return None
    t = follower_arrives_in_s - cfg.rear_margin_s
    if t <= 0.0:
        return math.inf  # the follower is about to arrive: as fast as it can
    need = 2.0 * (to_clear - v * t) / (t * t)
    return need if need > 0.0 else None


def _stop_decel(v: float, d_stop: float, to_entry: float) -> float:
    """Deceleration to stop at the stop line, or (already past it) before the entry line itself."""
    return required_decel(v, d_stop) if d_stop > 0.0 else required_decel(v, to_entry)


def _trigger(inp: SafetyInputs, cfg: SafetyConfig) -> str | None:
    if not inp.link_active:
        return "link inactive"
    if inp.own_fault is not None:
        return inp.own_fault
    if inp.clock_fault is not None:
        return inp.clock_fault
    delay = inp.link_delay_ms if inp.link_delay_ms > 0.0 else 0.0  # NaN or <= 0: not measured, no allowance
    if delay > cfg.max_link_delay_ms:
        return f"link too slow to cooperate: state RTT {delay:.0f} ms > {cfg.max_link_delay_ms:.0f} ms"
    p99 = inp.link_delay_p99_ms
    allowance = min(max(p99 if p99 > 0.0 else 0.0, delay), 2.0 * cfg.max_link_delay_ms)
    worst: tuple[float, str, float, float] | None = None  # (excess, who, age, bound)
    for ages, bound in (
        (inp.member_ages_ms, cfg.stale_ms),
        (inp.link_ages_ms, cfg.stale_ms + allowance),
    ):
        for w, a in ages.items():
            if a > bound and (worst is None or a - bound > worst[0]):
                worst = (a - bound, w, a, bound)
    if worst is not None:
        _, w, a, bound = worst
        return f"stale data from {w}: {a:.0f} ms > {bound:.0f} ms"
    return None


def safety_step(state: SafetyState, inp: SafetyInputs, cfg: SafetyConfig) -> tuple[SafetyState, SafetyDecision]:
    """Advance the state machine by one decision; returns the new state and the decision."""
    b_req = required_decel(inp.v, inp.ca_entry - inp.p - cfg.stop_margin_m)
    old = state.mode
    fresh_since = state.fresh_since
    u: float | None = None
    reason = ""
    if inp.crossed:
        new, reason = Mode.CROSSED, "rear passed the conflict-area exit"
        if old == Mode.CROSSED and not inp.in_zone:
            new, reason = Mode.IDLE, "left the cooperation zone after crossing"
        elif old == Mode.IDLE:
            new = Mode.IDLE  # already out: stay idle
    elif not inp.in_zone:
        new, reason = Mode.IDLE, "outside the cooperation zone"
    elif inp.human:
        new, reason = Mode.PASSIVE, "human-driven member: neighbour only, not actuated"
    else:
        trig = _trigger(inp, cfg)
        if trig is not None:
            fresh_since = None
            if old == Mode.FALLBACK_CONTINUE:
                new = Mode.FALLBACK_CONTINUE
            elif b_req <= cfg.b_max:
                new = Mode.FALLBACK
                reason = f"{trig}: braking to stop before the conflict area (needs {b_req:.2f} m/s^2)"
            else:
                new = Mode.FALLBACK_CONTINUE
                need = "front already past the entry line" if math.isinf(b_req) else f"needs {b_req:.2f} m/s^2"
                reason = f"{trig}: cannot stop before the conflict area ({need} > b_max {cfg.b_max:.2f}): continuing"
        elif old in (Mode.FALLBACK, Mode.FALLBACK_CONTINUE):
            if fresh_since is None:
                fresh_since = inp.now
            if (inp.now - fresh_since) * 1000.0 >= cfg.recover_after_ms - 1e-6:
                new, reason = Mode.COOPERATIVE, "data fresh again: back to cooperative"
                fresh_since = None
            else:
                new = old
        else:
            new, reason = Mode.COOPERATIVE, "member of the virtual platoon with fresh data"
            fresh_since = None
    if new == Mode.FALLBACK:
        u = -min(cfg.b_max, max(cfg.min_decel, cfg.stop_factor * b_req))
    elif new == Mode.FALLBACK_CONTINUE:
        u = 0.0  # hold speed and clear the conflict area
    event = SafetyEvent(inp.now, old, new, reason) if new != old else None
    if event is not None:
        log.debug("mode %s -> %s: %s", old.name, new.name, reason)
    return replace(state, mode=new, fresh_since=fresh_since), SafetyDecision(new, u, event, b_req)


class SafetySupervisor:
    """Convenience wrapper keeping the :class:`SafetyState` of one vehicle."""

    def __init__(self, cfg: SafetyConfig | None = None) -> None:
        self.cfg = cfg or SafetyConfig()
        self.state = SafetyState()

    @property
    def mode(self) -> Mode:
        return self.state.mode

    def step(self, inp: SafetyInputs) -> SafetyDecision:
        self.state, decision = safety_step(self.state, inp, self.cfg)
        return decision

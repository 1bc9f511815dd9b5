"""The actuation service's pure core: requests, driver switches and time in; the command to send out.

:class:`ActuationCore` is a function of (state, inputs, time) with no I/O: feed it
:meth:`~ActuationCore.request` (from GroundAccelerationRequest / GroundDecelerationRequest),
:meth:`~ActuationCore.driver` (override and enable switches from CAN), :meth:`~ActuationCore.rearm` /
:meth:`~ActuationCore.disarm` (from a SwitchStateRequest), and call :meth:`~ActuationCore.step` at the send
rate; it returns the command for the frame and the status to publish, plus events (faults) to log.

Behaviour:

* **Limits**: the target is clamped to ``[-max_decel, max_accel]``; the commanded value moves toward it by
  at most ``max_jerk * dt`` per step (rate limit), in every state that commands the vehicle.
* **Watchdog**: if no valid request arrived for ``watchdog_s`` (also right after start), the target becomes
  ``-safe_decel`` (mode 2, "safe stop"), reached with the same rate limit, and a fault is raised.  A fresh
  request clears it, unless ``latch_watchdog`` is set: then only a re-arm does.
* **Driver override** (the CAN switch) disarms at once: the frame goes out with enable 0 and acceleration 0
  (the driver has the vehicle).  It stays disarmed after the override ends, until re-armed: a
  SwitchStateRequest with state 1, or a rising edge (0 -> 1) of the automation-enable switch.  A re-arm is
  refused while the override is still active.
* **Dry run**: everything is computed and published (state 3), nothing is sent.

Requests: ``GroundAccelerationRequest.groundAcceleration`` is taken as signed m/s^2;
``GroundDecelerationRequest.groundDeceleration`` is a magnitude (its sign is ignored): it always brakes.
The latest request wins.  Non-finite values are rejected (counted) and do not feed the watchdog.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

from services.common.counters import Counters

__all__ = [
    "ActuationCore",
    "ActuationLimits",
    "ActuationOutput",
    "ActuationState",
    "CoreCounters",
    "Event",
    "Mode",
]


class ActuationState(IntEnum):
    """cic.ActuationStatus.state."""

    ARMED = 0
    DISARMED = 1  # by driver override (or a disarm request), until re-armed
    WATCHDOG = 2  # no request: safe deceleration
    DRY_RUN = 3


class Mode(IntEnum):
    """The command frame's RequestMode signal."""

    OFF = 0
    AUTOMATION = 1
    SAFE_STOP = 2


@dataclass(frozen=True)
class ActuationLimits:
    max_accel: float = 2.0  # m/s^2
    max_decel: float = 6.0  # m/s^2 (magnitude)
    max_jerk: float = 5.0  # m/s^3, rate limit of the commanded acceleration
    safe_decel: float = 3.0  # m/s^2 (magnitude) commanded by the watchdog
    watchdog_s: float = 0.2
    latch_watchdog: bool = False

    def __post_init__(self) -> None:
        for name in ("max_accel", "max_decel", "max_jerk", "safe_decel", "watchdog_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        if self.safe_decel > self.max_decel:
            raise ValueError(f"safe_decel {self.safe_decel} exceeds max_decel {self.max_decel}")


@dataclass(frozen=True)
class Event:
    level: int  # syslog level: 4 warning, 6 info
    text: str


@dataclass(frozen=True)
class ActuationOutput:
    commanded: float  # m/s^2 after clamp and rate limit (0 when disarmed)
    requested: float  # m/s^2 as last received (signed)
    state: ActuationState
    enable: bool  # the frame's RequestEnable
    mode: Mode
    fault: str  # "" if none
    send: bool  # False in dry run
    events: tuple[Event, ...] = ()


@dataclass
class CoreCounters(Counters):
    requests: int = 0
    rejected_requests: int = 0
    watchdog_trips: int = 0
    overrides: int = 0
    rearms: int = 0
    rearms_refused: int = 0
    steps: int = 0


@dataclass
class ActuationCore:
    limits: ActuationLimits = field(default_factory=ActuationLimits)
    dry_run: bool = False
    start_time: float = 0.0
    start_armed: bool = True

    def __post_init__(self) -> None:
        self.reset(self.start_time)

    def reset(self, t: float) -> None:
        """Back to the initial state at time ``t`` (the watchdog counts from ``t``)."""
        self.start_time = t
        self.counters = CoreCounters()
        self.requested = 0.0
        self.commanded = 0.0
        self._last_request_t = self.start_time
        self._have_request = False
        self._armed = self.start_armed
        self._override = False
        self._enable_switch: bool | None = None
        self._watchdog = False
        self._latched = False
        self._last_step_t: float | None = None
        self._events: list[Event] = []
        self._disarm_reason = "" if self.start_armed else "not armed yet"

    # -- inputs -----------------------------------------------------------------------------------------
    def request(self, acceleration: float, t: float) -> bool:
        """A signed acceleration request (m/s^2) at time ``t``; False if rejected."""
        if not math.isfinite(acceleration):
            self.counters.rejected_requests += 1
            return False
        self.counters.requests += 1
        self.requested = float(acceleration)
        self._last_request_t = t
        self._have_request = True
        return True

    def request_deceleration(self, deceleration: float, t: float) -> bool:
        """A GroundDecelerationRequest: always braking, by ``|deceleration|``."""
        if not math.isfinite(deceleration):
            self.counters.rejected_requests += 1
            return False
        return self.request(-abs(deceleration), t)

    def driver(self, *, override: bool | None = None, enable: bool | None = None, t: float = 0.0) -> None:
        """Driver switches read from CAN (None: not in this frame)."""
        if override is not None:
            if override and not self._override:
                self.counters.overrides += 1
                if self._armed:
                    self._armed = False
                    self._disarm_reason = "driver override"
                    self._events.append(Event(4, "driver override: automation disarmed until re-armed"))
            self._override = override
        if enable is not None:
            rising = enable and self._enable_switch is False
            self._enable_switch = enable
            if rising:
                self.rearm(t, source="automation enable switch")

    def rearm(self, t: float, *, source: str = "re-arm request") -> bool:
        """Re-arm automation; refused (False) while the driver override is active."""
        if self._override:
            self.counters.rearms_refused += 1
            self._events.append(Event(4, f"{source}: re-arm refused, driver override still active"))
            return False
        was = not self._armed or self._latched
        self._armed = True
        self._latched = False
        self._disarm_reason = ""
        if was:
            self.counters.rearms += 1
            self._events.append(Event(6, f"{source}: automation armed"))
        return True

    def disarm(self, t: float, *, reason: str = "disarm request") -> None:
        if self._armed:
            self._armed = False
            self._disarm_reason = reason
            self._events.append(Event(6, f"{reason}: automation disarmed"))

    # -- state --------------------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def override(self) -> bool:
        return self._override

    @property
    def watchdog(self) -> bool:
        return self._watchdog

    def _rate_limit(self, target: float, dt: float) -> float:
        step = self.limits.max_jerk * dt
        return self.commanded + max(-step, min(step, target - self.commanded))

    def step(self, t: float) -> ActuationOutput:
        """Advance to time ``t``; the command for the next frame and the status."""
        lim = self.limits
        self.counters.steps += 1
        dt = 0.0 if self._last_step_t is None else max(0.0, t - self._last_step_t)
        self._last_step_t = t

        stale = t - self._last_request_t > lim.watchdog_s
        if stale and not self._watchdog:
            self._watchdog = True
            self.counters.watchdog_trips += 1
            if lim.latch_watchdog:
                self._latched = True
            age = (t - self._last_request_t) * 1e3
            what = (
                "no acceleration request yet" if not self._have_request else f"no acceleration request for {age:.0f} ms"
            )
            self._events.append(Event(4, f"watchdog: {what}; commanding safe deceleration {lim.safe_decel:g} m/s^2"))
        elif not stale and self._watchdog and not self._latched:
            self._watchdog = False
            self._events.append(Event(6, "watchdog: acceleration requests resumed"))
        elif not stale and self._watchdog and self._latched:
            pass  # stays in safe stop until re-armed

        fault = ""
        if not self._armed:
            self.commanded = 0.0
            enable, mode = False, Mode.OFF
            state = ActuationState.DISARMED
            fault = self._disarm_reason
        elif self._watchdog:
            self.commanded = self._rate_limit(-lim.safe_decel, dt)
            enable, mode = True, Mode.SAFE_STOP
            state = ActuationState.WATCHDOG
            fault = "watchdog: no acceleration request" + (" (latched until re-armed)" if self._latched else "")
        else:
            target = max(-lim.max_decel, min(lim.max_accel, self.requested))
            self.commanded = self._rate_limit(target, dt)
            enable, mode = True, Mode.AUTOMATION
            state = ActuationState.ARMED
        if self.dry_run:
            state = ActuationState.DRY_RUN
        events = tuple(self._events)
        self._events.clear()
        return ActuationOutput(
            commanded=self.commanded,
            requested=self.requested,
            state=state,
            enable=enable,
            mode=mode,
            fault=fault,
            send=not self.dry_run,
            events=events,
        )

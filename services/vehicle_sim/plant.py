"""The simulated vehicle's pure core: longitudinal plant, command handling, driver, faults, sensor outputs.

No I/O and no clock: every method takes the simulated time ``t`` (s since the vehicle started) and, where
command freshness matters, the wall time ``wall`` of the event.

* **Plant**: a point moving along its path (``p`` = path position, m), ``p' = v``, ``v' = a``, with a
  first-order actuator lag ``a' = (u - a) / tau`` integrated exactly over sub-steps of at most
  :data:`MAX_SUBSTEP` s.  The vehicle does not roll backwards: at ``v = 0`` with ``u <= 0`` it stands still.
  ``u`` is clamped to ``[-b_max, a_max]``.
* **Autonomous**: ``u`` is the latest valid command frame (enable 1, checksum right, alive counter moved on)
  received within :data:`COMMAND_TIMEOUT` s of wall time.  Without one (no actuation yet, actuation
  disarmed, frames stopped) the built-in driver holds the current speed (``u = 0``).
* **Human-driven** (the paper's truck): ``u = k (v_ref(t) - v)`` from the scenario's speed profile; command
  frames are read but ignored.
* **Faults**: GNSS dropout (``silent``: no sentences; ``nofix``: quality-0 sentences), CAN silence (no
  frames out), stuck actuator (``u`` frozen at its value when the fault started), NMEA corruption
  (a fraction of the sentences damaged), and the driver switches (override, automation enable).
"""

from __future__ import annotations

import bisect
import datetime as _dt
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from services.common.canbus.mapping import CanMapping, CommandFrame
from services.common.counters import Counters
from services.common.nmea import Fix, receiver_sentences

__all__ = [
    "COMMAND_TIMEOUT",
    "DRIVER_GAIN",
    "FAULTS",
    "MAX_SUBSTEP",
    "SLOW_FRAME_DIVIDER",
    "FaultWindow",
    "Faults",
    "LongitudinalPlant",
    "NmeaCorruptor",
    "SimCounters",
    "SpeedProfile",
    "VehicleModel",
    "parse_fault_spec",
]

MAX_SUBSTEP = 0.01  # s of simulated time
SLOW_FRAME_DIVIDER = 5  # pedals and driver switches go out every 5th CAN tick
COMMAND_TIMEOUT = 0.25  # s of wall time
DRIVER_GAIN = 1.0  # 1/s, the human driver's speed tracking (as in the controller's simulator)
FAULTS = ("gnss-dropout", "can-silence", "stuck-actuator", "nmea-corrupt", "override", "enable-off")


class LongitudinalPlant:
    """Double integrator with a first-order actuator lag; see the module doc."""

    def __init__(self, p: float, v: float, *, tau: float, a_max: float, b_max: float, a: float = 0.0) -> None:
        if tau < 0 or a_max <= 0 or b_max <= 0 or v < 0:
            raise ValueError("need tau >= 0, a_max > 0, b_max > 0, v >= 0")
        self.p, self.v, self.a = float(p), float(v), float(a)
        self.tau, self.a_max, self.b_max = float(tau), float(a_max), float(b_max)

    def clamp(self, u: float) -> float:
        return max(-self.b_max, min(self.a_max, u))

    def step(self, u: float, dt: float) -> None:
        """Advance ``dt`` s with the command ``u`` held (exact for the lag, sub-stepped for the standstill)."""
        u = self.clamp(u)
        while dt > 1e-12:
            h = min(dt, MAX_SUBSTEP)
            self._step(u, h)
            dt -= h

    def _step(self, u: float, h: float) -> None:
        if self.v <= 0.0 and u <= 0.0:  # standing still: the brakes hold it, nothing rolls back
            self.v = 0.0
            self.a = 0.0
            return
        if self.tau == 0:
            a0, decay, lag_v, lag_p = u, 0.0, 0.0, 0.0
        else:
            a0 = self.a
            decay = math.exp(-h / self.tau)
            lag_v = self.tau * (1.0 - decay)
            lag_p = self.tau * (h - lag_v)
        d = a0 - u
        v_new = self.v + u * h + d * lag_v
        p_new = self.p + self.v * h + 0.5 * u * h * h + d * lag_p
        a_new = u + d * decay
        if v_new < 0.0:  # stops within this sub-step: stop where v reaches 0 (linearised)
            frac = self.v / max(self.v - v_new, 1e-12)
            p_new = self.p + 0.5 * self.v * frac * h
            v_new = 0.0
            a_new = 0.0
        self.p, self.v, self.a = p_new, v_new, a_new


class SpeedProfile:
    """A human driver's reference speed: constant, or piecewise linear through ``[(t, v), ...]`` (held at the ends)."""

    def __init__(self, v0: float, points: Sequence[tuple[float, float]] | None = None) -> None:
        self.v0 = v0
        pts = sorted((float(t), float(v)) for t, v in (points or []))
        self._t = [t for t, _ in pts]
        self._v = [v for _, v in pts]

    def __call__(self, t: float) -> float:
        if not self._t:
            return self.v0
        if t <= self._t[0]:
            return self._v[0]
        if t >= self._t[-1]:
            return self._v[-1]
        i = bisect.bisect_right(self._t, t)
        t0, t1, v0, v1 = self._t[i - 1], self._t[i], self._v[i - 1], self._v[i]
        return v0 + (v1 - v0) * (t - t0) / (t1 - t0) if t1 > t0 else v1


@dataclass
class Faults:
    gnss_dropout: str | None = None  # None, "silent" or "nofix"
    can_silence: bool = False
    stuck_actuator: bool = False
    nmea_corrupt: float = 0.0  # fraction of sentences damaged
    override: bool = False  # the driver overrides (DriverOverride = 1)
    enable: bool = True  # the automation enable switch

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class FaultWindow:
    """A scheduled fault: ``name[:arg]@start[:end]`` in simulated seconds (no end: until the run ends)."""

    name: str
    arg: str | None
    start: float
    end: float | None


def parse_fault_spec(text: str) -> FaultWindow:
    """``gnss-dropout:nofix@10:15``, ``can-silence@20:22``, ``stuck-actuator@5``, ``nmea-corrupt:0.2@0:30``."""
    head, at, window = text.partition("@")
    if not at:
        raise ValueError(f"fault {text!r}: expected NAME[:ARG]@START[:END]")
    name, _, arg = head.partition(":")
    if name not in FAULTS:
        raise ValueError(f"fault {text!r}: unknown fault {name!r} (known: {', '.join(FAULTS)})")
    s, _, e = window.partition(":")
    try:
        start = float(s)
        end = float(e) if e else None
    except ValueError:
        raise ValueError(f"fault {text!r}: bad time window {window!r}") from None
    if start < 0 or (end is not None and end <= start):
        raise ValueError(f"fault {text!r}: need 0 <= START < END")
    if name == "gnss-dropout" and arg not in ("", "silent", "nofix"):
        raise ValueError(f"fault {text!r}: gnss-dropout takes silent or nofix")
    if name == "nmea-corrupt":
        try:
            f = float(arg or "0.2")
        except ValueError:
            raise ValueError(f"fault {text!r}: nmea-corrupt takes a fraction") from None
        if not 0 < f <= 1:
            raise ValueError(f"fault {text!r}: nmea-corrupt fraction must be in (0, 1]")
    return FaultWindow(name, arg or None, start, end)


class NmeaCorruptor:
    """Damages a fraction of the sentences, as a noisy serial line or a broken receiver does.

    Kinds, in turn: ``checksum`` (a body character changed, checksum kept), ``garbage`` (random bytes, not
    all ASCII), ``long`` (the sentence padded far past the line limit), ``truncated`` (cut before its
    checksum).  Seeded, so a test run is reproducible.
    """

    KINDS = ("checksum", "garbage", "long", "truncated")

    def __init__(self, seed: int = 0) -> None:
        self.rng = random.Random(seed)
        self._next = 0
        self.counts = {k: 0 for k in self.KINDS}

    def damage(self, sentence: str) -> bytes:
        kind = self.KINDS[self._next % len(self.KINDS)]
        self._next += 1
        self.counts[kind] += 1
        rng = self.rng
        if kind == "checksum":
            star = sentence.rfind("*")
            i = rng.randrange(7, max(8, star))
            ch = sentence[i]
            new = "7" if ch != "7" else "3"
            if ch == ",":
                new = ";"
            return (sentence[:i] + new + sentence[i + 1 :]).encode()
        if kind == "garbage":
            n = rng.randrange(10, 70)
            return bytes(rng.choice([b for b in range(1, 256) if b not in (10, 13)]) for _ in range(n))
        if kind == "long":
            star = sentence.rfind("*")
            return (sentence[:star] + "," + "9" * 300 + sentence[star:]).encode()
        cut = rng.randrange(8, max(9, sentence.rfind("*")))
        return sentence[:cut].encode()


@dataclass
class SimCounters(Counters):
    PREFIX = "sim_"

    command_frames: int = 0
    commands_applied: int = 0
    commands_disabled: int = 0  # RequestEnable 0
    bad_checksum: int = 0
    stale_counter: int = 0
    decode_errors: int = 0
    ignored_human: int = 0
    nmea_epochs: int = 0
    nmea_epochs_silent: int = 0
    nmea_epochs_nofix: int = 0
    nmea_epochs_position_intact: int = 0  # valid fix and GGA or RMC undamaged
    nmea_sentences: int = 0
    nmea_damaged: int = 0
    can_ticks: int = 0
    can_ticks_silent: int = 0


@dataclass
class VehicleModel:
    """One simulated vehicle on its path; the pure core of :mod:`services.vehicle_sim`."""

    whoami: str
    path: Any  # services.common.geometry.Path
    intersection: Any  # services.common.geometry.Intersection
    p0: float
    v0: float
    tau: float = 0.3
    a_max: float = 2.0
    b_max: float = 4.0
    human: bool = False
    speed_profile: SpeedProfile | None = None
    gnss_quality: int = 4
    with_hdt: bool = True
    with_vtg: bool = True
    with_gns: bool = False
    seed: int = 0
    schedule: Sequence[FaultWindow] = ()
    faults: Faults = field(default_factory=Faults)

    def __post_init__(self) -> None:
        self.plant = LongitudinalPlant(self.p0, self.v0, tau=self.tau, a_max=self.a_max, b_max=self.b_max)
        self.t = 0.0
        self.u = 0.0
        self.counters = SimCounters()
        self.corruptor = NmeaCorruptor(self.seed)
        self._rng = random.Random(self.seed + 1)
        self._cmd: CommandFrame | None = None
        self._cmd_wall = -math.inf
        self._last_counter: int | None = None
        self._stuck_u: float | None = None
        self._sched_on: set[int] = set()
        self._fast_kinds: tuple[CanMapping, frozenset[str]] | None = None  # a mapping, the kinds of its fast frames
        if self.speed_profile is None:
            self.speed_profile = SpeedProfile(self.v0)

    # -- commands -----------------------------------------------------------------------------------
    def command(self, frame: CommandFrame, wall: float) -> bool:
        """A decoded command frame received at wall time ``wall``; True if it now drives the vehicle."""
        c = self.counters
        c.command_frames += 1
        if self.human:
            c.ignored_human += 1
            return False
        if not frame.checksum_ok:
            c.bad_checksum += 1
            return False
        if frame.counter is not None:
            if frame.counter == self._last_counter:
                c.stale_counter += 1
                return False
            self._last_counter = frame.counter
        if not frame.enable:
            c.commands_disabled += 1
            self._cmd = None
            return False
        c.commands_applied += 1
        self._cmd = frame
        self._cmd_wall = wall
        return True

    def _control(self, wall: float) -> float:
        if self.faults.stuck_actuator:
            if self._stuck_u is None:
                self._stuck_u = self.u
            return self._stuck_u
        self._stuck_u = None
        if self.human:
            assert self.speed_profile is not None
            return self.plant.clamp(DRIVER_GAIN * (self.speed_profile(self.t) - self.plant.v))
        if self._cmd is not None and wall - self._cmd_wall <= COMMAND_TIMEOUT:
            return self.plant.clamp(self._cmd.acceleration)
        return 0.0  # the driver holds the speed

    @property
    def automated(self) -> bool:
        """True while a fresh, enabled command drives the vehicle (at the last advance)."""
        return self._cmd is not None and not self.human

    # -- time -----------------------------------------------------------------------------------------
    def advance(self, t: float, wall: float) -> None:
        """Integrate up to simulated time ``t`` (s), with the control as of wall time ``wall``."""
        self._apply_schedule(t)
        self.u = self._control(wall)
        if t > self.t:
            self.plant.step(self.u, t - self.t)
            self.t = t

    def _apply_schedule(self, t: float) -> None:
        for i, w in enumerate(self.schedule):
            active = w.start <= t and (w.end is None or t < w.end)
            if active and i not in self._sched_on:
                self._sched_on.add(i)
                self.set_fault(w.name, True, w.arg)
            elif not active and i in self._sched_on:
                self._sched_on.discard(i)
                self.set_fault(w.name, False)

    def set_fault(self, name: str, on: bool, arg: str | None = None) -> None:
        """Turn a fault on or off (``FAULTS``); raises ValueError for a bad name or argument."""
        f = self.faults
        if name == "gnss-dropout":
            mode = arg or "silent"
            if mode not in ("silent", "nofix"):
                raise ValueError(f"gnss-dropout takes silent or nofix, got {arg!r}")
            f.gnss_dropout = mode if on else None
        elif name == "can-silence":
            f.can_silence = on
        elif name == "stuck-actuator":
            f.stuck_actuator = on
        elif name == "nmea-corrupt":
            frac = float(arg) if arg else 0.2
            if on and not 0 < frac <= 1:
                raise ValueError(f"nmea-corrupt fraction must be in (0, 1], got {frac}")
            f.nmea_corrupt = frac if on else 0.0
        elif name == "override":
            f.override = on
        elif name == "enable-off":
            f.enable = not on
        else:
            raise ValueError(f"unknown fault {name!r} (known: {', '.join(FAULTS)})")

    # -- outputs -----------------------------------------------------------------------------------------
    def state(self) -> dict[str, float]:
        return {"t": self.t, "p": self.plant.p, "v": self.plant.v, "a": self.plant.a, "u": self.u}

    def nmea_epoch(self, epoch_utc: float) -> list[bytes]:
        """The receiver's sentences for now (CR LF terminated), fix time = ``epoch_utc + t``; [] when silent."""
        c = self.counters
        c.nmea_epochs += 1
        if self.faults.gnss_dropout == "silent":
            c.nmea_epochs_silent += 1
            return []
        t_utc = epoch_utc + self.t
        t_fix = math.floor(t_utc * 100.0 + 1e-6) / 100.0  # the centisecond the sentences can say
        p = self.plant.p - self.plant.v * (t_utc - t_fix)
        e, n = self.path.position_at(p)
        lat, lon = self.intersection.to_wgs84(e, n)
        heading = float(self.path.heading_at(p))
        quality = 0 if self.faults.gnss_dropout == "nofix" else self.gnss_quality
        if quality == 0:
            c.nmea_epochs_nofix += 1
        fix = Fix(
            time=_dt.datetime.fromtimestamp(t_fix, _dt.UTC),
            lat=float(lat),
            lon=float(lon),
            speed=self.plant.v,
            course=heading,
            heading=heading if self.with_hdt else None,
            quality=quality,
        )
        sentences = receiver_sentences(fix, with_vtg=self.with_vtg, with_hdt=self.with_hdt, with_gns=self.with_gns)
        out: list[bytes] = []
        position_intact = False
        frac = self.faults.nmea_corrupt
        for s in sentences:
            c.nmea_sentences += 1
            if frac > 0 and self._rng.random() < frac:
                c.nmea_damaged += 1
                out.append(self.corruptor.damage(s) + b"\r\n")
                continue
            if s[3:6] in ("GGA", "RMC", "GNS"):
                position_intact = True
            out.append(s.encode() + b"\r\n")
        if position_intact and quality != 0:
            c.nmea_epochs_position_intact += 1
        return out

    def can_frames(self, mapping: CanMapping, tick: int) -> list[tuple[int, bytes]]:
        """The CAN frames of CAN tick number ``tick`` (50 Hz): speed and acceleration every tick, pedals and
        driver switches every :data:`SLOW_FRAME_DIVIDER`-th; [] while the CAN bus is silent (a fault)."""
        c = self.counters
        c.can_ticks += 1
        if self.faults.can_silence:
            c.can_ticks_silent += 1
            return []
        values = self.can_readings()
        if tick % SLOW_FRAME_DIVIDER != 0:
            known = self._fast_kinds
            if known is not None and known[0] is mapping:
                fast_kinds = known[1]
            else:  # the kinds that share a message with the speed or the acceleration, found once per mapping
                fast = {mapping.message_of("ground_speed"), mapping.message_of("acceleration")}
                fast_kinds = frozenset(k for k in values if mapping.message_of(k) in fast)
                self._fast_kinds = (mapping, fast_kinds)
            values = {k: v for k, v in values.items() if k in fast_kinds}
        return mapping.encode_readings(values, counter=tick)

    def can_readings(self) -> dict[str, float]:
        """Sensor values for the CAN frames (mapping reading kinds, cic units)."""
        u = self.u
        return {
            "ground_speed": self.plant.v,
            "acceleration": self.plant.a,
            "accelerator_pedal": max(0.0, min(1.0, u / self.a_max)) if u > 0 else 0.0,
            "brake_pedal": max(0.0, min(1.0, -u / self.b_max)) if u < 0 else 0.0,
            "driver_override": 1.0 if self.faults.override else 0.0,
            "automation_enable": 0.0 if self.human or not self.faults.enable else 1.0,
        }

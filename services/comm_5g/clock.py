"""The vehicle's clock offset to Hermes, estimated from each status round trip as NTP does (pure).

Every status comes back in Hermes' next traffic update, which gives four timestamps:

* t1: when comm_5g built the status (its localTimestamp, the vehicle's clock);
* t2: when Hermes accepted it (the forwarded status' Envelope ``received``, Hermes' clock);
* t3: the update's globalTimestamp (Hermes' clock);
* t4: when the update reached comm_5g (the vehicle's clock).

NTP's on-wire rule: offset ``theta = ((t2 - t1) + (t3 - t4)) / 2`` (Hermes' clock minus the vehicle's) and
round-trip delay ``delta = (t4 - t1) - (t3 - t2)`` (the network only: the wait for Hermes' tick is taken out).
Whatever the split between uplink and downlink, the true offset is within ``delta / 2`` of ``theta``.  Like
NTP's clock filter, the estimate is the sample of least delay in a recent window; its error bound
(``uncertainty``) is that sample's ``delta / 2`` plus the drift of the clocks since it was taken.

The status is what the controller acts on:

* UNKNOWN until the first round trip, or when the last sample is too old;
* UNCERTAIN while the error bound is over ``max_uncertainty_ms``;
* JUMPED when samples keep disagreeing with the estimate by more than their bounds plus ``max_jump_ms`` (a
  clock was stepped, or Hermes restarted on another machine): the estimate follows the new samples, and the
  status stays JUMPED until they have been steady for ``hold_s``;
* OK otherwise.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

__all__ = ["ClockEstimate", "ClockOffsetEstimator", "ClockSample", "ClockStatus"]


class ClockStatus(IntEnum):
    UNKNOWN = 0
    OK = 1
    UNCERTAIN = 2
    JUMPED = 3


@dataclass(frozen=True, slots=True)
class ClockSample:
    at: float  # monotonic s, when it was taken
    offset_us: float  # theta
    delay_us: float  # delta (>= 0)


@dataclass(frozen=True, slots=True)
class ClockEstimate:
    offset_us: int  # Hermes' clock minus the vehicle's
    uncertainty_ms: float  # bound on the error of offset_us (inf while unknown)
    status: ClockStatus
    reason: str  # why the status is not OK ("" when it is)

    @property
    def ok(self) -> bool:
        return self.status is ClockStatus.OK


class ClockOffsetEstimator:
    """NTP's clock filter over status round trips (see the module doc).  Time is an argument."""

    #: consecutive disagreeing samples that make a jump (one is noise, a late update)
    JUMP_RUN = 3

    def __init__(
        self,
        *,
        window_s: float = 10.0,
        max_samples: int = 64,
        max_uncertainty_ms: float = 120.0,
        max_jump_ms: float = 20.0,
        hold_s: float = 2.0,
        max_age_s: float = 30.0,
        drift_ppm: float = 50.0,
    ) -> None:
        for name, v in (
            ("window_s", window_s),
            ("max_uncertainty_ms", max_uncertainty_ms),
            ("max_jump_ms", max_jump_ms),
            ("max_age_s", max_age_s),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if hold_s < 0 or drift_ppm < 0 or max_samples < 1:
            raise ValueError("need hold_s >= 0, drift_ppm >= 0 and max_samples >= 1")
        self.window_s = window_s
        self.max_uncertainty_ms = max_uncertainty_ms
        self.max_jump_ms = max_jump_ms
        self.hold_s = hold_s
        self.max_age_s = max_age_s
        self.drift = drift_ppm * 1e-6
        self._samples: deque[ClockSample] = deque(maxlen=max_samples)
        self._best: ClockSample | None = None  # the estimate's sample
        self._disagree: list[ClockSample] = []  # consecutive samples outside the estimate's bound
        self._jumped_at = -math.inf
        self._jump_ms = 0.0
        self.samples = 0
        self.jumps = 0
        self.rejected = 0
        self._memo: tuple[float, int, ClockEstimate] | None = None  # the last estimate: (now, version, it)
        self._version = 0  # +1 at every change of the samples or the jump state

    def sample(self, t1_us: int, t2_us: int, t3_us: int, t4_us: int, now: float) -> ClockSample | None:
        """One round trip (µs; see the module doc).  Returns the sample, or None if it is not one."""
        delay = (t4_us - t1_us) - (t3_us - t2_us)
        if t1_us <= 0 or t2_us <= 0 or t3_us < t2_us or t4_us < t1_us or delay < 0:
            self.rejected += 1  # a timestamp missing, or Hermes' clock not monotonic across the round trip
            return None
        s = ClockSample(now, ((t2_us - t1_us) + (t3_us - t4_us)) / 2.0, float(delay))
        self.samples += 1
        self._version += 1
        best = self._current(now)
        if best is not None and not self._agrees(s, best, now):
            self._disagree.append(s)
            if len(self._disagree) < self.JUMP_RUN:
                return s  # held back: maybe a lone outlier
            # a step: the estimate follows the new samples from now on
            self.jumps += 1
            self._jump_ms = (s.offset_us - best.offset_us) / 1000.0
            self._jumped_at = now
            self._samples.clear()
            self._samples.extend(self._disagree)
            self._disagree = []
            self._best = None
            return s
        self._samples.extend(self._disagree)  # they agree after all: keep them
        self._disagree = []
        self._samples.append(s)
        self._best = None
        return s

    def _agrees(self, s: ClockSample, best: ClockSample, now: float) -> bool:
        bound_us = s.delay_us / 2.0 + self._bound_us(best, now) + self.max_jump_ms * 1000.0
        return abs(s.offset_us - best.offset_us) <= bound_us

    def _bound_us(self, s: ClockSample, now: float) -> float:
        return s.delay_us / 2.0 + self.drift * max(0.0, now - s.at) * 1e6

    def _current(self, now: float) -> ClockSample | None:
        """The least-delay sample of the window (the estimate's), or None without one."""
        samples = self._samples
        while samples and now - samples[0].at > self.window_s and len(samples) > 1:
            samples.popleft()  # the newest one is kept whatever its age: it still bounds the offset
            self._best = None
        if not samples:
            return None
        best = self._best
        if best is None:
            drift = self.drift
            # the sample of least delay + drift since (the first of equals), with the very float operations of
            # min(samples, key=lambda x: x.delay_us + drift * (now - x.at) * 1e6), in a third of the time
            keys = [x.delay_us + drift * (now - x.at) * 1e6 for x in samples]
            best = self._best = samples[keys.index(min(keys))]
        return best

    def estimate(self, now: float) -> ClockEstimate:
        """The offset estimate now (the same object again for the same ``now`` and samples: it is frozen)."""
        memo = self._memo
        if memo is not None and memo[0] == now and memo[1] == self._version:
            return memo[2]
        est = self._estimate(now)
        self._memo = (now, self._version, est)
        return est

    def _estimate(self, now: float) -> ClockEstimate:
        best = self._current(now)
        if best is None:
            return ClockEstimate(0, math.inf, ClockStatus.UNKNOWN, "no round trip to Hermes yet")
        uncertainty = self._bound_us(best, now) / 1000.0
        offset = int(round(best.offset_us))
        if now - self._samples[-1].at > self.max_age_s:
            why = f"no round trip to Hermes for {now - self._samples[-1].at:.0f} s"
            return ClockEstimate(offset, uncertainty, ClockStatus.UNKNOWN, why)
        if now - self._jumped_at < self.hold_s:
            why = f"clock offset to Hermes jumped by {self._jump_ms:+.0f} ms"
            return ClockEstimate(offset, uncertainty, ClockStatus.JUMPED, why)
        if uncertainty > self.max_uncertainty_ms:
            why = f"clock offset to Hermes uncertain: +-{uncertainty:.0f} ms > {self.max_uncertainty_ms:.0f} ms"
            return ClockEstimate(offset, uncertainty, ClockStatus.UNCERTAIN, why)
        return ClockEstimate(offset, uncertainty, ClockStatus.OK, "")

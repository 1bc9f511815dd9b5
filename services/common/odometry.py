"""Whether the own GNSS track and the wheel speed tell the same story: a position that is fresh but wrong.

A GNSS proxy that loses its fix may keep publishing: the real OpenDLV one (opendlv-device-gps-nmea) sends
the receiver's last or made-up position with the time it read the bytes, so every reader sees a fresh
fix that does not move, or that jumps to the end of the path.  Its age cannot tell; the wheels can.
:class:`OdometryCheck` compares the distance between the first and the last fix of the last
:data:`WINDOW_S` seconds with what the CAN speed integrates to over the same time, and names the
disagreement when it exceeds :data:`TOLERANCE_M` plus :data:`TOLERANCE_FRACTION` of the distance
driven; and the newest fix against the one before it, which catches a single jump.  A track that stops
while the wheels turn at 10 m/s is named within about a second.  Both the controller (which then drops
the fixes, dead-reckons and falls back) and comm_5g (which then marks its status ``inputsStale``, so that
the other vehicles do not trust it) run it.

Pure: fixes and speeds go in with their valid times (s, the vehicle's clock); no verdict without enough of
both (at least :data:`MIN_SPAN_S` of fixes, and speeds covering that span).
"""

from __future__ import annotations

import math
from collections import deque

__all__ = ["MIN_SPAN_S", "TOLERANCE_FRACTION", "TOLERANCE_M", "WINDOW_S", "OdometryCheck"]

WINDOW_S = 2.0  # s of fixes compared
MIN_SPAN_S = 1.0  # s: fixes spanning less give no verdict
TOLERANCE_M = 3.0  # m: GNSS noise and the CAN speed's resolution and lag, over the window
TOLERANCE_FRACTION = 0.2  # of the distance the wheels drove: wheel slip, tyre radius, a curved path's chord
MAX_SPEED_GAP_S = 0.5  # s: a longer gap between two speeds leaves the span without a verdict


class OdometryCheck:
    """The last :data:`WINDOW_S` s of own fixes (ENU, m) and wheel speeds (m/s), and their disagreement."""

    def __init__(self) -> None:
        self._fixes: deque[tuple[float, float, float]] = deque()  # (t, e, n)
        self._speeds: deque[tuple[float, float]] = deque()  # (t, v)

    def on_fix(self, t: float, e: float, n: float) -> None:
        if self._fixes and t < self._fixes[-1][0]:
            self._fixes.clear()  # time went back (a replay, a clock step): start over
        self._fixes.append((t, e, n))
        while self._fixes[0][0] < t - WINDOW_S:
            self._fixes.popleft()
        self._prune_speeds()

    def on_speed(self, t: float, v: float) -> None:
        if self._speeds and t < self._speeds[-1][0]:
            self._speeds.clear()
        self._speeds.append((t, v))
        while self._fixes and self._fixes[0][0] < t - 2.0 * WINDOW_S:
            self._fixes.popleft()  # no fix for a while (a dropout): what is left is too old to compare
        self._prune_speeds()

    def _prune_speeds(self) -> None:
        # keep the speeds from just before the oldest fix on: they bound the integral's first interval
        start = self._fixes[0][0] if self._fixes else (self._speeds[-1][0] if self._speeds else 0.0)
        while len(self._speeds) > 1 and self._speeds[1][0] <= start:
            self._speeds.popleft()
        while len(self._speeds) > 1 and self._speeds[0][0] < start - WINDOW_S:
            self._speeds.popleft()

    def wheel_distance(self, t0: float, t1: float) -> float | None:
        """The distance the wheel speed integrates to from ``t0`` to ``t1`` (s; trapezoids, the speed held
        flat beyond its first and last sample by at most :data:`MAX_SPEED_GAP_S`), or None if it does not
        cover the span."""
        sp = self._speeds
        if not sp or sp[0][0] > t0 + MAX_SPEED_GAP_S or sp[-1][0] < t1 - MAX_SPEED_GAP_S:
            return None
        total = 0.0
        prev_t, prev_v = t0, sp[0][1]
        for t, v in sp:
            if t <= t0:
                prev_v = v
                continue
            if t > t1:
                break
            if t - prev_t > MAX_SPEED_GAP_S:
                return None
            total += 0.5 * (prev_v + v) * (t - prev_t)
            prev_t, prev_v = t, v
        if t1 - prev_t > MAX_SPEED_GAP_S:
            return None
        return total + prev_v * (t1 - prev_t)

    def fault(self) -> str | None:
        """Why the GNSS track and the wheels disagree, or None (they agree, or there is no verdict): the
        newest fix against the one before it (a jump), then the window's first against its last (a track
        that stopped, or crawls, while the wheels turn)."""
        if len(self._fixes) < 2:
            return None
        last = self._disagreement(self._fixes[-2], self._fixes[-1])
        if last is not None:
            return last
        t0, t1 = self._fixes[0][0], self._fixes[-1][0]
        return self._disagreement(self._fixes[0], self._fixes[-1]) if t1 - t0 >= MIN_SPAN_S else None

    def _disagreement(self, a: tuple[float, float, float], b: tuple[float, float, float]) -> str | None:
        wheels = self.wheel_distance(a[0], b[0])
        if wheels is None:
            return None
        moved = math.hypot(b[1] - a[1], b[2] - a[2])
        if abs(moved - wheels) <= TOLERANCE_M + TOLERANCE_FRACTION * wheels:
            return None
        return (
            f"own GNSS position disagrees with the wheel speed: it moved {moved:.1f} m in {b[0] - a[0]:.1f} s, "
            f"the wheels {wheels:.1f} m"
        )

"""Exponential reconnect delays with jitter, for every link that reconnects (Hermes links, NMEA, CAN)."""

from __future__ import annotations

import random

__all__ = ["Backoff"]


class Backoff:
    """Exponential reconnect delays from ``initial`` to ``maximum`` seconds with jitter.

    The n-th delay is drawn uniformly from [(1 - jitter) * d, d] with d = min(maximum, initial * factor**n),
    and never below ``initial``.  :meth:`reset` after a successful connection.
    """

    def __init__(
        self,
        initial: float = 0.1,
        maximum: float = 5.0,
        *,
        factor: float = 2.0,
        jitter: float = 0.5,
        rng: random.Random | None = None,
    ) -> None:
        if not 0 < initial <= maximum:
            raise ValueError(f"need 0 < initial <= maximum, got {initial}, {maximum}")
        if factor < 1 or not 0 <= jitter <= 1:
            raise ValueError(f"need factor >= 1 and 0 <= jitter <= 1, got {factor}, {jitter}")
        self.initial = initial
        self.maximum = maximum
        self.factor = factor
        self.jitter = jitter
        self.attempt = 0
        self._rng = rng or random.Random()

    def next(self) -> float:
        """The delay before the next attempt (and count the attempt)."""
        d = min(self.maximum, self.initial * self.factor ** min(self.attempt, 64))
        self.attempt += 1
        return max(self.initial, d * self._rng.uniform(1.0 - self.jitter, 1.0))

    def reset(self) -> None:
        self.attempt = 0

"""State RTT: the time from sending the vehicle's status to Hermes until that same status comes back in an update."""

from __future__ import annotations

import bisect
from collections import OrderedDict, deque
from dataclasses import dataclass

from services.common.stats import percentile

__all__ = ["RttSample", "StateRttTracker"]


@dataclass(frozen=True, slots=True)
class RttSample:
    at: float  # monotonic s, when the status came back
    rtt: float  # s
    tick_wait: float  # s, the part spent waiting for Hermes' tick (0 for an immediate relay)

    @property
    def software(self) -> float:
        return max(0.0, self.rtt - self.tick_wait)


class StateRttTracker:
    """State RTT: the time from sending a status to receiving that same status back from Hermes.

    A status is known by its localTimestamp (unique per built status, the same on every redundant link).
    The first copy to come back gives the sample; later copies (the other link, the periodic update
    after an immediate relay) find nothing pending.  Pending statuses older than ``pending_ttl`` are
    forgotten (at most ``max_pending`` are kept).  Percentiles are over the last ``window`` seconds.
    """

    def __init__(self, *, window: float = 10.0, pending_ttl: float = 5.0, max_pending: int = 1024) -> None:
        self.window = window
        self.pending_ttl = pending_ttl
        self.max_pending = max_pending
        self._pending: OrderedDict[int, tuple[float, int]] = OrderedDict()  # ts -> (sent mono, sent µs)
        self._samples: deque[RttSample] = deque()
        self._sorted: list[float] = []  # the window's RTTs, kept sorted as samples come and go
        self.latest: RttSample | None = None
        self.count = 0
        self.expired = 0

    def sent(self, local_timestamp: int, now: float, now_us: int) -> None:
        if local_timestamp in self._pending:
            return  # the same status on a second link: the first send counts
        self._pending[local_timestamp] = (now, now_us)
        while len(self._pending) > self.max_pending:
            self._pending.popitem(last=False)
            self.expired += 1

    def received(self, local_timestamp: int, now: float, *, tick_us: int | None = None) -> RttSample | None:
        """The own status with this localTimestamp came back; ``tick_us``: the update's globalTimestamp
        (None for an immediate relay).  Returns the new sample, or None for a copy already counted."""
        sent = self._pending.pop(local_timestamp, None)
        self._expire(now)
        if sent is None:
            return None
        t_sent, sent_us = sent
        rtt = max(0.0, now - t_sent)
        wait = 0.0 if tick_us is None else min(rtt, max(0.0, (tick_us - sent_us) / 1e6))
        sample = RttSample(now, rtt, wait)
        self.latest = sample
        self.count += 1
        self._samples.append(sample)
        bisect.insort(self._sorted, rtt)
        return sample

    def _expire(self, now: float) -> None:
        while self._pending:
            ts, (t_sent, _) = next(iter(self._pending.items()))
            if now - t_sent <= self.pending_ttl:
                break
            self._pending.popitem(last=False)
            self.expired += 1
        cutoff = now - self.window
        while self._samples and self._samples[0].at < cutoff:
            old = self._samples.popleft().rtt
            del self._sorted[bisect.bisect_left(self._sorted, old)]

    def samples(self) -> list[RttSample]:
        """The samples in the window, oldest first."""
        return list(self._samples)

    def reset_pending(self) -> None:
        self._pending.clear()

    def stats(self, now: float) -> tuple[int, float, float]:
        """(samples, p50 ms, p99 ms) over the window (NaN without samples)."""
        self._expire(now)
        return len(self._sorted), percentile(self._sorted, 50) * 1e3, percentile(self._sorted, 99) * 1e3

    def software_stats(self, now: float) -> tuple[int, float, float]:
        """(samples, p50 ms, p99 ms) of the software share (RTT minus the tick wait) over the window."""
        self._expire(now)
        values = sorted(s.software for s in self._samples)
        return len(values), percentile(values, 50) * 1e3, percentile(values, 99) * 1e3

    @property
    def latest_ms(self) -> float:
        return 0.0 if self.latest is None else self.latest.rtt * 1e3

    @property
    def pending(self) -> int:
        return len(self._pending)

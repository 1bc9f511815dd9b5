"""Per-connection budgets of WebSocket frames: how many data, continuation, fragment, ping and pong frames a
connection may send, before and after its Subscribe.

I/O-free: the server adapter counts the frames each read brought (the frame parser's
:class:`~services.common.wsframe.FrameCounters`, or one by one on websockets' parser) and asks a
:class:`FrameMeter` whether they fit; a connection over any budget is closed with
:data:`~services.common.hermes_protocol.CLOSE_BUDGET` (4430) and the rest of that read is not processed.

Each budget is a leaky bucket: ``burst`` frames at once, refilled at ``rate`` frames per second.  A vehicle
link that has not subscribed yet (nobody knows who it is: its token comes with the Subscribe) gets the
smallest budgets and the smallest message size; a subscribed vehicle link gets budgets far above what comm_5g
sends (20 statuses/s, one per message, one keepalive ping per 20 s, no fragments), so that only a flood
reaches them.  The hub's own rate limit (:class:`services.hermes.hub.HubLimits`: 200 OD4 frames/s, excess
dropped, 4429 after 3 s) stays the soft limit for a vehicle that merely sends too often.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.common.wsframe import FrameCounters

__all__ = [
    "KINDS",
    "MONITOR",
    "PRE_SUBSCRIBE",
    "VEHICLE",
    "Budget",
    "FrameBudgets",
    "FrameMeter",
]

#: the frame kinds with a budget (wsframe's counters: ``data`` are the first frames of messages, text or
#: binary; ``continuation`` the continuation frames; ``fragments`` every frame of a fragmented message)
KINDS = ("data", "continuation", "fragments", "ping", "pong")


@dataclass(frozen=True, slots=True)
class Budget:
    """A leaky bucket: ``burst`` frames at once, ``rate`` frames per second sustained."""

    rate: float
    burst: float

    def __post_init__(self) -> None:
        if not (self.rate >= 0 and self.burst >= 1):
            raise ValueError(f"a budget needs rate >= 0 and burst >= 1, got {self.rate}, {self.burst}")


@dataclass(frozen=True, slots=True)
class FrameBudgets:
    """The budget of every frame kind for one phase of a connection, and its largest message (bytes)."""

    data: Budget
    continuation: Budget
    fragments: Budget
    ping: Budget
    pong: Budget
    max_message: int | None = None  # None: the server's max_message_size


#: A vehicle link before its Subscribe is accepted: one Subscribe (perhaps fragmented) and little else.
PRE_SUBSCRIBE = FrameBudgets(
    data=Budget(rate=2.0, burst=8.0),
    continuation=Budget(rate=4.0, burst=32.0),
    fragments=Budget(rate=4.0, burst=32.0),
    ping=Budget(rate=1.0, burst=4.0),
    pong=Budget(rate=1.0, burst=4.0),
    max_message=8192,  # a Subscribe with the longest token is under 5 KB
)
#: A subscribed vehicle link (comm_5g sends 20 messages/s and a ping every 20 s).
VEHICLE = FrameBudgets(
    data=Budget(rate=1000.0, burst=1000.0),
    continuation=Budget(rate=100.0, burst=200.0),
    fragments=Budget(rate=100.0, burst=200.0),
    ping=Budget(rate=2.0, burst=20.0),
    pong=Budget(rate=2.0, burst=20.0),
)
#: A monitor (it only reads: whatever it sends is dropped).
MONITOR = FrameBudgets(
    data=Budget(rate=10.0, burst=50.0),
    continuation=Budget(rate=10.0, burst=50.0),
    fragments=Budget(rate=10.0, burst=50.0),
    ping=Budget(rate=2.0, burst=20.0),
    pong=Budget(rate=2.0, burst=20.0),
)


class FrameMeter:
    """The budgets of one connection.  :meth:`charge` takes the cumulative frame counts after each read."""

    __slots__ = ("budgets", "_levels", "_times", "_seen", "_data_rate", "_data_burst")

    def __init__(self, budgets: FrameBudgets, now: float) -> None:
        self.budgets = budgets
        self._levels = [0.0] * len(KINDS)
        self._times = [now] * len(KINDS)
        self._seen = [0] * len(KINDS)
        self._data_rate = budgets.data.rate
        self._data_burst = budgets.data.burst

    def switch(self, budgets: FrameBudgets) -> None:
        """Another phase (the Subscribe was accepted): the levels carry over, the limits change."""
        self.budgets = budgets
        self._data_rate = budgets.data.rate
        self._data_burst = budgets.data.burst

    def charge(self, counts: FrameCounters, now: float) -> str | None:
        """Spend the frames counted since the last call; the kind whose budget they exceed, or None."""
        seen = self._seen
        n = counts.data - seen[0]
        if n:
            seen[0] = counts.data
            lv = self._levels[0] - (now - self._times[0]) * self._data_rate
            lv = (lv if lv > 0.0 else 0.0) + n
            self._levels[0] = lv
            self._times[0] = now
            if lv > self._data_burst:
                return "data"
        if counts.fragments != seen[2] or counts.ping != seen[3] or counts.pong != seen[4]:
            return self._charge_rest(counts, now)
        return None

    def _charge_rest(self, counts: FrameCounters, now: float) -> str | None:
        b = self.budgets
        over = None
        for i, (n_now, budget) in enumerate(
            (
                (counts.continuation, b.continuation),
                (counts.fragments, b.fragments),
                (counts.ping, b.ping),
                (counts.pong, b.pong),
            ),
            start=1,
        ):
            n = n_now - self._seen[i]
            if not n:
                continue
            self._seen[i] = n_now
            lv = self._levels[i] - (now - self._times[i]) * budget.rate
            lv = (lv if lv > 0.0 else 0.0) + n
            self._levels[i] = lv
            self._times[i] = now
            if lv > budget.burst and over is None:
                over = KINDS[i]
        return over

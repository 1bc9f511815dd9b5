"""The sequence rules of comm_5g: which traffic updates and which neighbour states go on the LAN.

- :class:`SequenceFilter`: the paper's rule against late predecessors, per serverEpoch, across redundant links.
- :class:`NeighbourFilter`: never replays an older (or, for relays, an equal) status of a vehicle.
"""

from __future__ import annotations

import enum
import math
from collections import OrderedDict
from collections.abc import Iterable

from odvd.types.cic import VehicleStatus

__all__ = ["NeighbourFilter", "SequenceFilter", "Verdict", "compare_status"]


class Verdict(enum.Enum):
    ACCEPT = "accept"  # next in sequence of the current epoch
    FIRST = "first"  # the first update ever
    NEW_EPOCH = "new_epoch"  # Hermes restarted (a larger serverEpoch): the sequence starts again
    FAILOVER = "failover"  # a smaller epoch, after the current one went silent (another edge server)
    DUPLICATE = "duplicate"  # (epoch, globalSequence) already accepted: a copy from a redundant link
    OUT_OF_SEQUENCE = "out_of_sequence"  # not above the last accepted of its epoch: a late predecessor
    OLD_EPOCH = "old_epoch"  # from an older epoch while the current one is alive
    IMPLAUSIBLE = "implausible"  # a jump ahead larger than any Hermes could tick in the time since the last
    RESYNC = "resync"  # the current epoch's sequence went back and stayed back: follow it again

    @property
    def accepted(self) -> bool:
        return self in _ACCEPTED


_ACCEPTED = frozenset((Verdict.ACCEPT, Verdict.FIRST, Verdict.NEW_EPOCH, Verdict.FAILOVER, Verdict.RESYNC))


class SequenceFilter:
    """Accept a TrafficUpdate only if it is newer than everything accepted so far.

    Within one serverEpoch an update is accepted only if its globalSequence is above the last accepted
    one of that epoch (the paper's rule against late predecessors).  An epoch never accepted before and
    larger than the current one is a restarted Hermes: accepted, and its sequence starts afresh.  Any
    other change of epoch (a smaller one: another edge server behind a redundant link; or an epoch that
    was current before) is a failover, accepted only once the current epoch has been silent for
    ``failover_after`` seconds *and* the update's globalTimestamp is later than the last accepted one, so
    that bytes held up in a stalled link never get through as news.  The last ``remember`` accepted keys
    tell duplicates (the copy from the other link) from late predecessors in the counters.

    Two guards keep one bad update from locking the link out: a jump ahead of more than ``max_rate``
    ticks per second since the last accepted update is refused (Hermes ticks at most 1000 times a
    second); and if the current epoch's updates keep coming below the accepted sequence, increasing among
    themselves, for ``resync_after`` seconds with nothing accepted, the sequence is followed again.
    """

    MAX_EPOCHS = 16
    RESYNC_RUN = 3  # consecutive increasing refusals needed for a resync

    def __init__(
        self, *, failover_after: float = 1.0, remember: int = 512, max_rate: float = 1000.0, resync_after: float = 2.0
    ) -> None:
        self.failover_after = failover_after
        self.max_rate = max_rate
        self.resync_after = resync_after
        self._refused_run = 0
        self._refused_last = -1
        self.epoch: int | None = None
        self.sequence = -1
        self.timestamp_us = 0
        self.accepted_at = -math.inf
        self.counts: dict[Verdict, int] = dict.fromkeys(Verdict, 0)
        self._recent: OrderedDict[tuple[int, int], None] = OrderedDict()
        self._remember = remember
        self._last: OrderedDict[int, int] = OrderedDict()  # epoch -> last accepted globalSequence

    def check(self, epoch: int, sequence: int, timestamp_us: int, now: float) -> Verdict:
        """Verdict on an update (and take it as the latest if accepted).  ``now``: monotonic seconds."""
        v = self._verdict(epoch, sequence, timestamp_us, now)
        if epoch == self.epoch and v in (Verdict.OUT_OF_SEQUENCE, Verdict.IMPLAUSIBLE):
            self._refused_run = self._refused_run + 1 if sequence > self._refused_last else 1
            self._refused_last = sequence
            if self._refused_run >= self.RESYNC_RUN and now - self.accepted_at >= self.resync_after:
                v = Verdict.RESYNC
        self.counts[v] += 1
        if v.accepted:
            self._refused_run = 0
            self._refused_last = -1
            self.epoch = epoch
            self.sequence = sequence
            self.timestamp_us = timestamp_us
            self.accepted_at = now
            self._recent[(epoch, sequence)] = None
            if len(self._recent) > self._remember:
                self._recent.popitem(last=False)
            self._last[epoch] = sequence
            self._last.move_to_end(epoch)
            if len(self._last) > self.MAX_EPOCHS:
                self._last.popitem(last=False)
        return v

    def _verdict(self, epoch: int, sequence: int, timestamp_us: int, now: float) -> Verdict:
        if self.epoch is None:
            return Verdict.FIRST
        last = self._last.get(epoch)
        if last is not None and sequence <= last:
            return Verdict.DUPLICATE if (epoch, sequence) in self._recent else Verdict.OUT_OF_SEQUENCE
        if epoch == self.epoch:
            if sequence - self.sequence > self.max_rate * (now - self.accepted_at) + 2:
                return Verdict.IMPLAUSIBLE
            return Verdict.ACCEPT
        if epoch > self.epoch and last is None:
            return Verdict.NEW_EPOCH
        if now - self.accepted_at >= self.failover_after and timestamp_us > self.timestamp_us:
            return Verdict.FAILOVER
        return Verdict.OLD_EPOCH

    @property
    def dropped_out_of_sequence(self) -> int:
        """Late predecessors: updates not above the last accepted of their epoch, or from a superseded one."""
        return self.counts[Verdict.OUT_OF_SEQUENCE] + self.counts[Verdict.OLD_EPOCH]

    @property
    def dropped_implausible(self) -> int:
        return self.counts[Verdict.IMPLAUSIBLE]

    @property
    def dropped_duplicate(self) -> int:
        return self.counts[Verdict.DUPLICATE]


def compare_status(seq: int, ts: int, last_seq: int, last_ts: int) -> int:
    """Order of two statuses of one vehicle: 1 if (seq, ts) is newer than (last_seq, last_ts), 0 if the
    same, -1 if older.

    localSequence orders statuses within a subscription; it starts again at 0 when the vehicle
    re-subscribes, and then its localTimestamp (µs, increasing) tells that the lower sequence is newer.
    """
    if seq == last_seq:
        return 0 if ts == last_ts else (1 if ts > last_ts else -1)
    if seq > last_seq:
        return 1
    return 1 if ts > last_ts else -1  # a lower sequence is newer only after a re-subscription


class NeighbourFilter:
    """What has been replayed on the LAN for each nodeId, so that nothing older or repeated follows it.

    Relays (Hermes' immediate mode) are admitted only if newer than what was replayed.  A status in a
    periodic update is admitted if newer, or if equal unless it was already delivered by a relay with the
    same active flag: an equal status in a periodic update still carries news (the next globalSequence,
    or Hermes marking the vehicle stale).  Node ids belong to one Hermes instance: :meth:`reset` when the
    accepted serverEpoch changes.
    """

    def __init__(self) -> None:
        self._last: dict[int, tuple[int, int, bool, bool]] = {}  # node -> (seq, ts, active, via relay)

    def reset(self) -> None:
        self._last.clear()

    ADMITTED, REPEATED, OLDER = 0, 1, 2

    def check(self, node_id: int, status: VehicleStatus, *, relay: bool) -> int:
        """ADMITTED (and remembered), REPEATED (already replayed) or OLDER (than already replayed)."""
        seq, ts = status.localSequence, status.localTimestamp
        active = status.connectionStatus == 1
        last = self._last.get(node_id)
        if last is not None:
            order = compare_status(seq, ts, last[0], last[1])
            if order < 0:
                return self.OLDER
            if order == 0 and (relay or (last[3] and last[2] == active)):
                return self.REPEATED
        self._last[node_id] = (seq, ts, active, relay)
        return self.ADMITTED

    def admit(self, node_id: int, status: VehicleStatus, *, relay: bool) -> bool:
        return self.check(node_id, status, relay=relay) == self.ADMITTED

    def retain(self, node_ids: Iterable[int]) -> None:
        """Forget every node not in ``node_ids`` (the vehicles of a complete update)."""
        keep = set(node_ids)
        for n in [n for n in self._last if n not in keep]:
            del self._last[n]

    def __len__(self) -> int:
        return len(self._last)

"""The comm_5g protocol core: pure state machines, no sockets, no timers, no event loop.

Every class takes the current time as an argument (seconds on a monotonic clock, or µs since the epoch
where the wire wants wall-clock time), so each one is tested by feeding it inputs.

- :func:`parse_server_message`: one WebSocket message from Hermes -> acks, traffic updates, relayed statuses.
- :class:`SequenceFilter`: the paper's rule against late predecessors, per serverEpoch, across redundant links.
- :class:`NeighbourFilter`: never replays an older (or, for relays, an equal) status of a vehicle.
- :class:`StateRttTracker`: state RTT, status sent -> same status seen again in an update.
- :class:`Backoff`: exponential reconnect delay with jitter.
- :class:`StatusBuilder`: the vehicle's LAN inputs -> ``cic.VehicleStatus``.
- :class:`Replayer`: an accepted update -> the Envelopes comm_5g puts on the LAN.
"""

from __future__ import annotations

import bisect
import enum
import math
import random
from collections import OrderedDict, deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from odvd.codec import Envelope, TimeStamp
from odvd.messages import MessageSet
from services.common.geometry import Intersection, Path
from services.common.hermes_protocol import RemoteStatus, ServerUpdate

__all__ = [
    "AUTOMATION",
    "VEHICLE_TYPES",
    "Backoff",
    "InputFreshness",
    "NeighbourFilter",
    "Replayer",
    "RttSample",
    "SequenceFilter",
    "StateRttTracker",
    "StatusBuilder",
    "Verdict",
    "VehicleIdentity",
    "compare_status",
    "percentile",
]

VEHICLE_TYPES = {"car": 1, "truck": 2, "bus": 3, "emergency": 4}
AUTOMATION = {"autonomous": 1, "human": 2}

# --- the sequence rule ------------------------------------------------------------------------------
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

    def check(self, node_id: int, status: Any, *, relay: bool) -> int:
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

    def admit(self, node_id: int, status: Any, *, relay: bool) -> bool:
        return self.check(node_id, status, relay=relay) == self.ADMITTED

    def retain(self, node_ids: Iterable[int]) -> None:
        """Forget every node not in ``node_ids`` (the vehicles of a complete update)."""
        keep = set(node_ids)
        for n in [n for n in self._last if n not in keep]:
            del self._last[n]

    def __len__(self) -> int:
        return len(self._last)


# --- state RTT --------------------------------------------------------------------------------------
def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile (q in 0..100) of an ascending list; NaN for an empty one."""
    if not sorted_values:
        return math.nan
    k = max(0, math.ceil(q / 100.0 * len(sorted_values)) - 1)
    return sorted_values[min(k, len(sorted_values) - 1)]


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


# --- reconnecting -----------------------------------------------------------------------------------
class Backoff:
    """Exponential reconnect delays from ``initial`` to ``maximum`` seconds with jitter.

    The n-th delay is drawn uniformly from [(1 - jitter) * d, d] with d = min(maximum, initial * factor**n),
    and never below ``initial``.  :meth:`reset` after a successful subscription.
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
        d = min(self.maximum, self.initial * self.factor ** min(self.attempt, 64))
        self.attempt += 1
        return max(self.initial, d * self._rng.uniform(1.0 - self.jitter, 1.0))

    def reset(self) -> None:
        self.attempt = 0


# --- building the vehicle's status ------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class VehicleIdentity:
    whoami: str
    vehicle_type: int  # 1 car, 2 truck, 3 bus, 4 emergency
    automation: int  # 1 autonomous, 2 human
    length: float  # m


@dataclass(frozen=True, slots=True)
class InputFreshness:
    position_age: float  # s since the last position input (inf if none yet)
    speed_age: float
    stale: bool


class StatusBuilder:
    """The vehicle's own ``cic.VehicleStatus`` from its latest LAN inputs.

    Inputs carry the monotonic time they were received (``now``), which decides their freshness: a status
    whose position or speed input is older than ``input_max_age`` seconds has ``inputsStale`` set.  The
    path position comes from the controller's ``ControllerState`` while that is fresh, else from the
    intersection geometry along ``path_name`` (or, if None, the path nearest to the vehicle, preferring
    the one whose heading matches and keeping the current choice unless another is clearly nearer).
    """

    #: A path is "as near" as the nearest one if its lateral distance is within this (m).
    PATH_TIE_M = 2.0

    def __init__(
        self,
        ms: MessageSet,
        intersection: Intersection,
        identity: VehicleIdentity,
        *,
        path_name: str | None = None,
        input_max_age: float = 0.5,
    ) -> None:
        self.ms = ms
        self.intersection = intersection
        self.identity = identity
        if path_name is not None:
            intersection.path(path_name)  # IntersectionError if there is no such path
        self.fixed_path = path_name
        self.path_name: str | None = path_name
        self.input_max_age = input_max_age
        self._cls = ms.cls("cic.VehicleStatus")
        self.position: tuple[float, float] | None = None
        self.position_sample_us = 0
        self.position_at = -math.inf
        self.heading = 0.0
        self.heading_at = -math.inf
        self.speed = 0.0
        self.speed_at = -math.inf
        self.acceleration = 0.0
        self.acceleration_at = -math.inf
        self.controller: tuple[float, int] | None = None
        self.controller_at = -math.inf
        self._geo: tuple[float, float] = (math.inf, 0.0)  # (proximity, path position) of the last position

    # inputs -------------------------------------------------------------------------------------
    def on_position(self, lat: float, lon: float, sample_us: int, now: float) -> None:
        if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
            raise ValueError(f"position out of range: {lat}, {lon}")
        self.position = (lat, lon)
        self.position_sample_us = sample_us
        self.position_at = now
        self._geo = self._geometry(lat, lon)

    def on_heading(self, north_heading: float, now: float) -> None:
        if not math.isfinite(north_heading):
            raise ValueError(f"heading not finite: {north_heading}")
        self.heading = north_heading
        self.heading_at = now

    def on_speed(self, speed: float, now: float) -> None:
        if not math.isfinite(speed):
            raise ValueError(f"speed not finite: {speed}")
        self.speed = speed
        self.speed_at = now

    def on_acceleration(self, acceleration: float, now: float) -> None:
        if not math.isfinite(acceleration):
            raise ValueError(f"acceleration not finite: {acceleration}")
        self.acceleration = acceleration
        self.acceleration_at = now

    def on_controller(self, path_position: float, mode: int, now: float) -> None:
        if not math.isfinite(path_position):
            raise ValueError(f"path position not finite: {path_position}")
        self.controller = (path_position, mode)
        self.controller_at = now

    # geometry -----------------------------------------------------------------------------------
    def _geometry(self, lat: float, lon: float) -> tuple[float, float]:
        inter = self.intersection
        e, n = inter.to_enu(lat, lon)
        proximity = math.hypot(e, n)
        if self.fixed_path is None:
            self.path_name = self._nearest_path(e, n)
        assert self.path_name is not None
        return proximity, float(inter.path(self.path_name).project(e, n))

    def _nearest_path(self, e: float, n: float) -> str:
        scored: list[tuple[float, float, str]] = []  # (lateral distance, heading error, name)
        heading_known = math.isfinite(self.heading_at)
        for name, path in self.intersection.paths.items():
            p = path.project(e, n)
            pe, pn = path.position_at(p)
            lateral = math.hypot(e - pe, n - pn)
            herr = _angle_diff(path.heading_at(p), self.heading) if heading_known else 0.0
            scored.append((lateral, herr, name))
        best_lateral = min(s[0] for s in scored)
        near = [s for s in scored if s[0] <= best_lateral + self.PATH_TIE_M]
        current = next((s for s in near if s[2] == self.path_name), None)
        if current is not None and current[1] <= math.pi / 2:
            return current[2]
        return min(near, key=lambda s: (s[1], s[0]))[2]

    def path(self) -> Path | None:
        return None if self.path_name is None else self.intersection.path(self.path_name)

    # output -------------------------------------------------------------------------------------
    def freshness(self, now: float) -> InputFreshness:
        pa, sa = now - self.position_at, now - self.speed_at
        return InputFreshness(pa, sa, not (pa <= self.input_max_age and sa <= self.input_max_age))

    @property
    def has_position(self) -> bool:
        return self.position is not None

    def build(self, now: float, timestamp_us: int, *, latency_ms: float, connection_status: int) -> Any:
        """The status now (localSequence 0: the sender stamps each link's own), or None without a position."""
        if self.position is None:
            return None
        ident = self.identity
        lat, lon = self.position
        proximity, path_position = self._geo
        mode = 0
        if self.controller is not None and now - self.controller_at <= self.input_max_age:
            path_position, mode = self.controller
        fresh = self.freshness(now)
        return self._cls(
            whoami=ident.whoami,
            vehicleType=ident.vehicle_type,
            automation=ident.automation,
            latitude=lat,
            longitude=lon,
            heading=self.heading,
            speedLongitudinal=self.speed,
            speedLateral=0.0,
            acceleration=self.acceleration if now - self.acceleration_at <= self.input_max_age else 0.0,
            proximity=proximity,
            pathPosition=path_position,
            length=ident.length,
            connectionStatus=connection_status,
            latency=latency_ms,
            localTimestamp=timestamp_us,
            localSequence=0,
            inputsStale=fresh.stale,
            controlMode=mode if 0 <= mode <= 255 else 0,
            sampleTimestamp=self.position_sample_us,
        )


def _angle_diff(a: float, b: float) -> float:
    d = (a - b + math.pi) % (2 * math.pi) - math.pi
    return abs(d)


# --- replay on the LAN ------------------------------------------------------------------------------
@dataclass(slots=True)
class UpdateContext:
    """What the last accepted TrafficUpdate said, for relayed statuses replayed between updates."""

    connected_nodes: int = 0
    global_sequence: int = 0
    server_epoch: int = 0
    global_timestamp: int = 0


class Replayer:
    """Accepted updates and relays -> the Envelopes comm_5g sends on its LAN (pure; the caller sends them).

    For an accepted update: one ``cic.NeighbourState`` per other vehicle (senderStamp = its nodeId,
    sample time = the status' sampleTimestamp), then the ``cic.TrafficUpdate`` summary (senderStamp =
    ``sender_stamp``, sample time = its globalTimestamp).  The own status (by whoami) is not replayed.
    What :class:`NeighbourFilter` refuses is left out and counted.  The NeighbourState embeds the status
    bytes exactly as Hermes forwarded them, and the summary is the TrafficUpdate payload as received.
    """

    def __init__(self, ms: MessageSet, own_whoami: str, sender_stamp: int) -> None:
        self.ms = ms
        self.own = own_whoami
        self.sender_stamp = sender_stamp
        self.neighbours = NeighbourFilter()
        self.context = UpdateContext()
        self._ns_id = ms.id_of("cic.NeighbourState")
        self._tu_id = ms.id_of("cic.TrafficUpdate")
        self.dropped_older_neighbour = 0  # a status older than one already replayed for that node
        self.skipped_repeated_neighbour = 0  # a periodic copy of a status a relay already replayed
        self.dropped_duplicate_relay = 0  # a relayed status already replayed (the other link's copy)

    def _neighbour(self, rs: RemoteStatus, now_ts: TimeStamp) -> Envelope:
        ctx = self.context
        payload = self.ms.encode_fields(
            "cic.NeighbourState",
            status=rs.payload,  # the status bytes as Hermes forwarded them
            nodeId=rs.node_id,
            connectedNodes=ctx.connected_nodes,
            globalSequence=ctx.global_sequence,
            serverEpoch=ctx.server_epoch,
            globalTimestamp=ctx.global_timestamp,
            active=rs.status.connectionStatus == 1,
        )
        sample = TimeStamp.from_micros(rs.status.sampleTimestamp) if rs.status.sampleTimestamp > 0 else now_ts
        return Envelope(self._ns_id, payload, now_ts, TimeStamp(0, 0), sample, rs.node_id)

    def update(self, su: ServerUpdate, now_ts: TimeStamp, *, update_payload: bytes | None = None) -> list[Envelope]:
        """The LAN Envelopes for an update the sequence filter accepted."""
        tu = su.update
        if tu.serverEpoch != self.context.server_epoch:
            self.neighbours.reset()  # another Hermes instance: node ids start again
        self.context = UpdateContext(tu.connectedNodes, tu.globalSequence, tu.serverEpoch, tu.globalTimestamp)
        out: list[Envelope] = []
        for rs in su.statuses:
            if rs.status.whoami == self.own:
                continue
            verdict = self.neighbours.check(rs.node_id, rs.status, relay=False)
            if verdict != NeighbourFilter.ADMITTED:
                if verdict == NeighbourFilter.OLDER:
                    self.dropped_older_neighbour += 1
                else:
                    self.skipped_repeated_neighbour += 1
                continue
            out.append(self._neighbour(rs, now_ts))
        if su.complete:
            self.neighbours.retain(rs.node_id for rs in su.statuses)
        payload = update_payload if update_payload is not None else (su.payload or self.ms.encode(tu))
        sample = TimeStamp.from_micros(tu.globalTimestamp) if tu.globalTimestamp > 0 else now_ts
        out.append(Envelope(self._tu_id, payload, now_ts, TimeStamp(0, 0), sample, self.sender_stamp))
        return out

    def relay(self, rs: RemoteStatus, now_ts: TimeStamp) -> Envelope | None:
        """The LAN Envelope for a relayed status (None: the own one, or not newer than already replayed)."""
        if rs.status.whoami == self.own:
            return None
        verdict = self.neighbours.check(rs.node_id, rs.status, relay=True)
        if verdict != NeighbourFilter.ADMITTED:
            if verdict == NeighbourFilter.OLDER:
                self.dropped_older_neighbour += 1
            else:
                self.dropped_duplicate_relay += 1
            return None
        return self._neighbour(rs, now_ts)

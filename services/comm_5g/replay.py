"""Accepted traffic updates and relayed statuses -> the Envelopes comm_5g puts on the vehicle's LAN (pure)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from odvd.codec import MAX_FRAME_OVERHEAD, MAX_FRAME_SIZE, Envelope, TimeStamp, frame_size
from odvd.errors import EncodeError
from odvd.messages import MessageSet
from services.comm_5g.clock import ClockEstimate, ClockStatus
from services.comm_5g.sequence import NeighbourFilter
from services.common.hermes_protocol import RemoteStatus, ServerUpdate
from services.common.logs import LogOnce

__all__ = ["Replayer", "UpdateContext"]

log = logging.getLogger(__name__)

#: a vehicle whose clock offset is not known yet: its neighbours' sample times cannot be corrected
UNKNOWN_CLOCK = ClockEstimate(0, float("inf"), ClockStatus.UNKNOWN, "no round trip to Hermes yet")
#: a payload this long fits an OD4 frame whatever the Envelope holds besides (longer ones are measured)
_ALWAYS_FITS = MAX_FRAME_SIZE - MAX_FRAME_OVERHEAD
#: the latest sample time (µs since the epoch) an Envelope's TimeStamp can carry: int32 seconds (2038)
_MAX_SAMPLE_US = (2**31 - 1) * 1_000_000 + 999_999
#: Relayed statuses of one vehicle go on the LAN at most this often on average, with bursts of
#: RELAY_BURST (a vehicle sends 20 a second; Hermes lets one client send 200 frames a second).  A relay over
#: the rate is dropped before the neighbour filter sees it, so the next periodic update still brings that
#: vehicle's latest state: a flood costs the LAN at most this rate, and the flooder only its relays.
RELAY_RATE_HZ = 50.0
RELAY_BURST = 10.0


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

    Every Envelope it returns can be sent: it fits an OD4 frame and every value fits its field.  One that
    would not -- a status padded to nearly 64 KiB, a sample time past what a TimeStamp holds, a corrected
    time that overflows int64 -- is left out: one neighbour, one count (``dropped_unreplayable_neighbour``,
    logged once per node), and the rest of the update (the other neighbours, the summary) goes out as
    usual.  A summary that cannot be sent is counted as ``dropped_unreplayable_update``, and
    :attr:`update_replayed` says whether the last update's summary went out.  The replay does not judge a
    neighbour's physics (a NaN position is the controller's to refuse); it guarantees that one vehicle's
    data never stops the others'.
    """

    def __init__(self, ms: MessageSet, own_whoami: str, sender_stamp: int, *, warn: LogOnce | None = None) -> None:
        self.ms = ms
        self.own = own_whoami
        self.sender_stamp = sender_stamp
        self.neighbours = NeighbourFilter()
        self.context = UpdateContext()
        self._ns_id = ms.id_of("cic.NeighbourState")
        self._tu_id = ms.id_of("cic.TrafficUpdate")
        self._warn = warn if warn is not None else LogOnce(log)
        self.dropped_older_neighbour = 0  # a status older than one already replayed for that node
        self.skipped_repeated_neighbour = 0  # a periodic copy of a status a relay already replayed
        self.dropped_duplicate_relay = 0  # a relayed status already replayed (the other link's copy)
        self.dropped_unreplayable_neighbour = 0  # a neighbour state (update or relay) that could not be sent
        self.dropped_unreplayable_update = 0  # a TrafficUpdate summary that could not be sent
        self.dropped_relay_flood = 0  # a relay over RELAY_RATE_HZ for its vehicle
        self.update_replayed = False  # did the last update's TrafficUpdate summary go out?
        self._relay_tokens: dict[int, tuple[float, float]] = {}  # node -> (tokens, monotonic time)

    def _neighbour(self, rs: RemoteStatus, now_ts: TimeStamp, clock: ClockEstimate) -> Envelope:
        """The NeighbourState Envelope of ``rs``; EncodeError if it cannot be sent."""
        ctx = self.context
        st = rs.status
        # its sample time on this vehicle's clock: the sender's clock -> Hermes' -> ours
        status_clock = st.clockStatus
        if clock.ok and status_clock == ClockStatus.OK and st.sampleTimestamp > 0:
            local_sample = st.sampleTimestamp + st.clockOffset - clock.offset_us
            if not 0 < local_sample <= _MAX_SAMPLE_US:
                raise EncodeError(
                    f"its sample time {st.sampleTimestamp} + clock offset {st.clockOffset} us is not a time a "
                    "TimeStamp can carry"
                )
            clock_status = int(ClockStatus.OK)
        else:
            local_sample = 0
            # its own clockStatus as it sent it (a value this version does not know stays what it is)
            clock_status = status_clock if status_clock != ClockStatus.OK else int(clock.status)
        payload = self.ms.encode_fields(
            "cic.NeighbourState",
            status=rs.payload,  # the status bytes as Hermes forwarded them
            nodeId=rs.node_id,
            connectedNodes=ctx.connected_nodes,
            globalSequence=ctx.global_sequence,
            serverEpoch=ctx.server_epoch,
            globalTimestamp=ctx.global_timestamp,
            active=st.connectionStatus == 1,
            sampleTimestamp=local_sample,
            clockStatus=clock_status,
        )
        sample = TimeStamp.from_micros(local_sample) if local_sample > 0 else now_ts
        env = Envelope(self._ns_id, payload, now_ts, TimeStamp(0, 0), sample, rs.node_id)
        if len(payload) > _ALWAYS_FITS:
            frame_size(env)  # raises EncodeError over 65507 bytes
        return env

    def _replayable(self, rs: RemoteStatus, now_ts: TimeStamp, clock: ClockEstimate) -> Envelope | None:
        """:meth:`_neighbour`, or None (counted, logged once per node) if it cannot be sent."""
        try:
            return self._neighbour(rs, now_ts, clock)
        except EncodeError as exc:
            self.dropped_unreplayable_neighbour += 1
            self._warn(
                f"neighbour:{rs.node_id}",
                logging.WARNING,
                "cannot replay the state of node %d (%r, a %d-byte status) on the LAN; left out, the others go on: %s",
                rs.node_id,
                rs.status.whoami,
                len(rs.payload),
                exc,
            )
            return None

    def update(
        self,
        su: ServerUpdate,
        now_ts: TimeStamp,
        clock: ClockEstimate = UNKNOWN_CLOCK,
        *,
        update_payload: bytes | None = None,
    ) -> list[Envelope]:
        """The LAN Envelopes for an update the sequence filter accepted (``clock``: this vehicle's offset to
        Hermes, which puts the neighbours' sample times on this vehicle's clock)."""
        tu = su.update
        if tu.serverEpoch != self.context.server_epoch:
            self.neighbours.reset()  # another Hermes instance: node ids start again
            self._relay_tokens.clear()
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
            env = self._replayable(rs, now_ts, clock)
            if env is not None:
                out.append(env)
        if su.complete:
            self.neighbours.retain(rs.node_id for rs in su.statuses)
            if len(self._relay_tokens) > len(su.statuses):
                keep = {rs.node_id for rs in su.statuses}
                self._relay_tokens = {n: b for n, b in self._relay_tokens.items() if n in keep}
        payload = update_payload if update_payload is not None else (su.payload or self.ms.encode(tu))
        gts = tu.globalTimestamp
        try:
            if gts > _MAX_SAMPLE_US:
                raise EncodeError(f"its globalTimestamp {gts} us is not a time a TimeStamp can carry")
            sample = TimeStamp.from_micros(gts) if gts > 0 else now_ts
            summary = Envelope(self._tu_id, payload, now_ts, TimeStamp(0, 0), sample, self.sender_stamp)
            if len(payload) > _ALWAYS_FITS:
                frame_size(summary)  # raises EncodeError over 65507 bytes
        except EncodeError as exc:
            self.update_replayed = False
            self.dropped_unreplayable_update += 1
            self._warn("update", logging.WARNING, "cannot replay a TrafficUpdate on the LAN: %s", exc)
            return out
        self.update_replayed = True
        out.append(summary)
        return out

    def relay(
        self,
        rs: RemoteStatus,
        now_ts: TimeStamp,
        clock: ClockEstimate = UNKNOWN_CLOCK,
        *,
        now: float | None = None,
    ) -> Envelope | None:
        """The LAN Envelope for a relayed status (None: the own one, not newer than already replayed, over
        :data:`RELAY_RATE_HZ` for its vehicle, or one that cannot be sent -- counted).  ``now``: monotonic
        seconds, for the rate (None: no rate limit)."""
        if rs.status.whoami == self.own:
            return None
        if now is not None and not self._relay_allowed(rs.node_id, now):
            self.dropped_relay_flood += 1
            self._warn(
                f"flood:{rs.node_id}",
                logging.WARNING,
                "node %d (%r) is relayed more than %.0f times a second: the excess is dropped (its periodic "
                "updates still go out)",
                rs.node_id,
                rs.status.whoami,
                RELAY_RATE_HZ,
            )
            return None
        verdict = self.neighbours.check(rs.node_id, rs.status, relay=True)
        if verdict != NeighbourFilter.ADMITTED:
            if verdict == NeighbourFilter.OLDER:
                self.dropped_older_neighbour += 1
            else:
                self.dropped_duplicate_relay += 1
            return None
        return self._replayable(rs, now_ts, clock)

    def _relay_allowed(self, node_id: int, now: float) -> bool:
        tokens, t = self._relay_tokens.get(node_id, (RELAY_BURST, now))
        tokens = min(RELAY_BURST, tokens + max(0.0, now - t) * RELAY_RATE_HZ)
        if tokens < 1.0:
            self._relay_tokens[node_id] = (tokens, now)
            return False
        self._relay_tokens[node_id] = (tokens - 1.0, now)
        return True

"""Accepted traffic updates and relayed statuses -> the Envelopes comm_5g puts on the vehicle's LAN (pure)."""

from __future__ import annotations

from dataclasses import dataclass

from odvd.codec import Envelope, TimeStamp
from odvd.messages import MessageSet
from services.comm_5g.clock import ClockEstimate, ClockStatus
from services.comm_5g.sequence import NeighbourFilter
from services.common.hermes_protocol import RemoteStatus, ServerUpdate

__all__ = ["Replayer", "UpdateContext"]

#: a vehicle whose clock offset is not known yet: its neighbours' sample times cannot be corrected
UNKNOWN_CLOCK = ClockEstimate(0, float("inf"), ClockStatus.UNKNOWN, "no round trip to Hermes yet")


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

    def _neighbour(self, rs: RemoteStatus, now_ts: TimeStamp, clock: ClockEstimate) -> Envelope:
        ctx = self.context
        st = rs.status
        # its sample time on this vehicle's clock: the sender's clock -> Hermes' -> ours
        if clock.ok and st.clockStatus == ClockStatus.OK and st.sampleTimestamp > 0:
            local_sample = st.sampleTimestamp + st.clockOffset - clock.offset_us
            clock_status = ClockStatus.OK
        else:
            local_sample = 0
            clock_status = ClockStatus(st.clockStatus) if st.clockStatus != ClockStatus.OK else clock.status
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
            clockStatus=int(clock_status),
        )
        sample = TimeStamp.from_micros(local_sample) if local_sample > 0 else now_ts
        return Envelope(self._ns_id, payload, now_ts, TimeStamp(0, 0), sample, rs.node_id)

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
            out.append(self._neighbour(rs, now_ts, clock))
        if su.complete:
            self.neighbours.retain(rs.node_id for rs in su.statuses)
        payload = update_payload if update_payload is not None else (su.payload or self.ms.encode(tu))
        sample = TimeStamp.from_micros(tu.globalTimestamp) if tu.globalTimestamp > 0 else now_ts
        out.append(Envelope(self._tu_id, payload, now_ts, TimeStamp(0, 0), sample, self.sender_stamp))
        return out

    def relay(self, rs: RemoteStatus, now_ts: TimeStamp, clock: ClockEstimate = UNKNOWN_CLOCK) -> Envelope | None:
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
        return self._neighbour(rs, now_ts, clock)

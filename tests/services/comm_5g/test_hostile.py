"""One bad neighbour is one counted drop (issue 12, item 1), against the real replay and the real comm_5g core.

A vehicle's status reaches every other vehicle's LAN through comm_5g.  Whatever that status holds -- padding
to nearly 64 KiB, times no TimeStamp can carry, sums that overflow int64, a clock status this version does
not know, a flood of relays -- it must cost the other vehicles nothing: their NeighbourStates, the
TrafficUpdate and the LinkStatus of the same update still go out, every Envelope handed to the LAN can be
sent, and the drop is counted and logged once per neighbour.  Hermes re-encodes and checks statuses now;
these tests build the server's messages by hand, as an older Hermes (or a broken one) sent them.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from odvd import Envelope, TimeStamp, default_message_set, encode_frame, frame_payload
from odvd.varint import uvarint
from services.comm_5g.clock import ClockEstimate, ClockStatus
from services.comm_5g.core import Comm5GCore, Output
from services.comm_5g.node import Comm5G
from services.comm_5g.replay import RELAY_BURST, RELAY_RATE_HZ, Replayer
from services.common.hermes_protocol import RemoteStatus, ServerUpdate, ack_frame
from tests.support.hermes import vehicle_status

from .helpers import Lan, comm_config, wait_until

ms = default_message_set()
ID_NS = ms.id_of("cic.NeighbourState")
ID_TU = ms.id_of("cic.TrafficUpdate")
ID_LINK = ms.id_of("cic.LinkStatus")
ID_STATUS = ms.id_of("cic.VehicleStatus")
CLOCK_OK = ClockEstimate(0, 0.4, ClockStatus.OK, "")
NOW = TimeStamp(1_800_000_000, 0)
#: the issue's status: padded to 65,440 bytes of payload
PADDED_SIZE = 65_440


def padded(payload: bytes, size: int = PADDED_SIZE) -> bytes:
    """``payload`` with an unknown field (id 999, bytes) that brings it to ``size`` bytes: libcluon skips it."""
    tag = uvarint((999 << 3) | 2)
    n = size - len(payload) - len(tag) - 3
    out = payload + tag + uvarint(n) + b"\0" * n
    assert len(out) == size
    return out


def status(who: str, seq: int, **kw: Any) -> Any:
    kw.setdefault("sampleTimestamp", NOW.to_micros() - 20_000)
    kw.setdefault("clockStatus", 1)
    return vehicle_status(who, seq, ts=NOW.to_micros() - 10_000 + seq, **kw)


def remote(node: int, st: Any, payload: bytes | None = None) -> RemoteStatus:
    return RemoteStatus(node, st, ms.encode(st) if payload is None else payload, TimeStamp(0, 0))


def bad_neighbour(kind: str, seq: int = 1) -> RemoteStatus:
    """Node 4 ("EVIL"), bad in one way."""
    if kind == "oversize":
        st = status("EVIL", seq)
        return remote(4, st, padded(ms.encode(st)))
    if kind == "sample_time_past_2038":  # fits its int64 field; no Envelope TimeStamp can carry it
        return remote(4, status("EVIL", seq, sampleTimestamp=2**31 * 10**6))
    if kind == "corrected_time_overflows_int64":
        return remote(4, status("EVIL", seq, sampleTimestamp=2**63 - 1, clockOffset=2**63 - 1))
    if kind == "corrected_time_negative":
        return remote(4, status("EVIL", seq, sampleTimestamp=1, clockOffset=-(2**62)))
    raise AssertionError(kind)


BAD_KINDS = ["oversize", "sample_time_past_2038", "corrected_time_overflows_int64", "corrected_time_negative"]


def traffic_update(gseq: int, count: int = 3, **kw: Any) -> Any:
    base: dict[str, Any] = dict(
        connectedNodes=count,
        globalSequence=gseq,
        globalTimestamp=NOW.to_micros(),
        serverEpoch=7,
        vehicleCount=count,
        intersection="astazero",
    )
    base.update(kw)
    return ms.new("cic.TrafficUpdate", **base)


def sendable(envs: list[Envelope]) -> list[Envelope]:
    """Every Envelope encodes as a frame (what the OD4 session will do with it)."""
    for e in envs:
        encode_frame(e)
    return envs


# --- the replay ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", BAD_KINDS)
def test_one_bad_neighbour_is_one_drop_and_the_rest_of_the_update_goes_out(kind: str, caplog: Any) -> None:
    r = Replayer(ms, "XC90", sender_stamp=9)
    caplog.set_level(logging.WARNING)
    for gseq in range(1, 4):
        su = ServerUpdate(
            traffic_update(gseq),
            (remote(2, status("FH16", gseq)), bad_neighbour(kind, gseq), remote(3, status("S90", gseq))),
        )
        envs = sendable(r.update(su, NOW, CLOCK_OK))
        assert [(e.data_type, e.sender_stamp) for e in envs] == [(ID_NS, 2), (ID_NS, 3), (ID_TU, 9)]
        assert [ms.unpack(e).status.localSequence for e in envs[:2]] == [gseq, gseq]
        assert r.update_replayed and r.dropped_unreplayable_neighbour == gseq
    # relayed: the same verdict
    assert r.relay(bad_neighbour(kind, 10), NOW, CLOCK_OK) is None
    assert r.dropped_unreplayable_neighbour == 4
    ok = r.relay(remote(2, status("FH16", 10)), NOW, CLOCK_OK)
    assert ok is not None and sendable([ok])
    # logged once for the node, with what it was
    lines = [rec.getMessage() for rec in caplog.records if "node 4" in rec.getMessage()]
    assert len(lines) == 1 and "EVIL" in lines[0] and "the others go on" in lines[0]


def test_what_the_replay_does_not_judge_goes_out_as_it_came() -> None:
    """A clock status this version does not know, NaN kinematics, a negative sample time: replayed (the
    controller refuses what it cannot use, and counts it); an unknown clock status used to raise ValueError."""
    r = Replayer(ms, "XC90", sender_stamp=9)
    odd = status("ODD", 1, clockStatus=9, latitude=math.nan, speedLongitudinal=math.inf)
    neg = status("NEG", 1, sampleTimestamp=-5)
    envs = sendable(r.update(ServerUpdate(traffic_update(1, 2), (remote(5, odd), remote(6, neg))), NOW, CLOCK_OK))
    assert [e.data_type for e in envs] == [ID_NS, ID_NS, ID_TU] and r.dropped_unreplayable_neighbour == 0
    a, b = (ms.unpack(e) for e in envs[:2])
    assert a.clockStatus == 9 and a.sampleTimestamp == 0 and math.isnan(a.status.latitude)
    assert b.clockStatus == 1 and b.sampleTimestamp == 0  # nothing to correct: the Envelope says "now"
    assert envs[1].sample == NOW


def test_an_unsendable_traffic_update_is_counted_and_its_neighbours_still_go_out() -> None:
    r = Replayer(ms, "XC90", sender_stamp=9)
    su = ServerUpdate(traffic_update(1, 1, globalTimestamp=2**31 * 10**6), (remote(2, status("FH16", 1)),))
    envs = sendable(r.update(su, NOW, CLOCK_OK))
    assert [e.data_type for e in envs] == [ID_NS]
    assert not r.update_replayed and r.dropped_unreplayable_update == 1
    # a summary padded so that it fitted Hermes' frame (zero timestamps) and not ours (real ones)
    size = 65_507 - len(frame_payload(ID_TU, b"")) - 2  # 2: the payload's length takes 3 bytes, not 1
    payload = padded(ms.encode(traffic_update(2, 1)), size)
    assert len(frame_payload(ID_TU, payload)) == 65_507  # Hermes could send it
    envs = sendable(r.update(ServerUpdate(traffic_update(2, 1), (), payload), NOW, CLOCK_OK))
    assert envs == [] and r.dropped_unreplayable_update == 2
    envs = sendable(r.update(ServerUpdate(traffic_update(3, 1), ()), NOW, CLOCK_OK))
    assert [e.data_type for e in envs] == [ID_TU] and r.update_replayed


def test_a_flood_of_relays_is_cut_and_the_periodic_update_still_brings_the_latest_state() -> None:
    r = Replayer(ms, "XC90", sender_stamp=9)
    r.update(ServerUpdate(traffic_update(1, 2), (remote(2, status("FH16", 0)), remote(4, status("EVIL", 0)))), NOW)
    t = 100.0
    out = [r.relay(remote(4, status("EVIL", seq)), NOW, now=t) for seq in range(1, 201)]  # 200 at once
    assert sum(e is not None for e in out) == RELAY_BURST and r.dropped_relay_flood == 200 - RELAY_BURST
    # a second later, 200 more in that second: at most the rate gets through
    out = [r.relay(remote(4, status("EVIL", 200 + i)), NOW, now=t + 1.0 + i / 200) for i in range(1, 201)]
    assert RELAY_RATE_HZ - 2 <= sum(e is not None for e in out) - RELAY_BURST <= RELAY_RATE_HZ + 2
    # the other vehicle's relays are not touched by it
    assert all(r.relay(remote(2, status("FH16", s)), NOW, now=t + 2.0 + s / 20) is not None for s in range(1, 21))
    # a dropped relay was never "replayed": the next update carries that latest state
    envs = r.update(
        ServerUpdate(traffic_update(2, 2), (remote(2, status("FH16", 20)), remote(4, status("EVIL", 400)))), NOW
    )
    assert [ms.unpack(e).status.whoami for e in envs[:-1]] == ["EVIL"]  # FH16 20 was relayed already
    assert ms.unpack(envs[0]).status.localSequence == 400


# --- the core -----------------------------------------------------------------------------------------
class Link:
    """A comm_5g core with one subscribed link, fed server messages built by hand."""

    def __init__(self) -> None:
        cfg = comm_config(120, "XC90", ("ws://hermes/v1/vehicles",), path_name="south_north")
        self.core = Comm5GCore(cfg, message_set=ms, link_session=5)
        self.t = 1000.0
        self.core.start(self.t, self.ts())
        self.core.link_connecting(0, self.t)
        self.core.link_open(0, self.t)
        self.core.on_message(0, ack_frame(ms, accepted=True, node_id=1, server_epoch=7), self.t, self.ts())
        assert self.core.links[0].state == "subscribed"

    def ts(self) -> TimeStamp:
        return TimeStamp.from_float(1.8e9 + self.t)

    def update(self, gseq: int, statuses: list[tuple[int, bytes]], **tu: Any) -> list[Envelope]:
        message = ms.frame(traffic_update(gseq, len(statuses), **tu), sender_stamp=0) + b"".join(
            frame_payload(ID_STATUS, payload, sender_stamp=node) for node, payload in statuses
        )
        out = self.core.on_message(0, message, self.t, self.ts())
        return sendable(out.lan)

    def poll(self) -> list[Envelope]:
        return sendable(self.core.poll(self.t, self.ts()).lan)


def link_statuses(envs: list[Envelope]) -> list[Any]:
    return [ms.unpack(e) for e in envs if e.data_type == ID_LINK]


def test_the_issue_a_padded_status_does_not_blank_the_other_vehicles_lan(caplog: Any) -> None:
    """The issue's run: five vehicles, one of them sends a 65,440-byte status that Hermes forwards verbatim.
    For 10 s at 20 Hz the other vehicles' LAN must get every NeighbourState of the three good others (the own
    one is not replayed), every TrafficUpdate and a LinkStatus that says the link is fine.  (The padded one's
    NeighbourState is 4 bytes over the limit, except when the time's microseconds are 0 and their varints 2
    bytes shorter: then it fits, and goes out.)"""
    link = Link()
    caplog.set_level(logging.WARNING)
    good = evil = updates = 0
    link_ok = []
    for gseq in range(1, 201):
        link.t += 0.05
        envs = link.update(
            gseq,
            [
                (1, ms.encode(status("XC90", gseq))),
                (2, ms.encode(status("FH16", gseq))),
                (3, padded(ms.encode(status("EVIL", gseq)))),
                (4, ms.encode(status("S90", gseq))),
                (5, ms.encode(status("V70", gseq))),
            ],
        )
        envs += link.poll()
        good += sum(e.data_type == ID_NS and e.sender_stamp in (2, 4, 5) for e in envs)
        evil += sum(e.data_type == ID_NS and e.sender_stamp == 3 for e in envs)
        updates += sum(e.data_type == ID_TU for e in envs)
        link_ok += [ls.status == 1 and ls.connectedNodes == 5 for ls in link_statuses(envs)]
    assert good == 3 * 200 and updates == 200
    assert link_ok and all(link_ok)
    c = link.core.counters(link.t)
    assert c["dropped_unencodable_replay"] == 200 - evil >= 190
    assert c["updates_replayed"] == 200 and c["handler_errors"] == 0 and c["lan_active"] == 1
    assert sum("node 3" in r.getMessage() for r in caplog.records) == 1


def test_link_status_says_inactive_when_no_update_could_be_replayed_for_the_link_timeout() -> None:
    """Updates keep coming (the link is up), but none can be replayed (a summary no TimeStamp can carry):
    the controllers are as blind as without a link, so LinkStatus says 0 once ``link_timeout_ms`` has passed
    since the last replayed update, at once from poll, and again every inactive period; activeLinks still
    says a link brings updates.  The first replayable update makes it 1 again."""
    link = Link()
    timeout = link.core.link_timeout
    link.t += 0.05
    assert [ls.status for ls in link_statuses(link.update(1, [(2, ms.encode(status("FH16", 1)))]))] == [1]
    t_last = link.t
    seen: list[tuple[float, int, int]] = []
    for gseq in range(2, 40):  # 1.9 s of unreplayable updates, polled every 25 ms
        link.t += 0.025
        envs = link.poll()
        if gseq % 2 == 0:
            envs += link.update(gseq, [(2, ms.encode(status("FH16", gseq)))], globalTimestamp=2**62)
            assert any(e.data_type == ID_NS for e in envs)  # its neighbour still goes out
        seen += [(link.t - t_last, ls.status, ls.activeLinks) for ls in link_statuses(envs)]
    assert all(s == 1 for dt, s, _ in seen if dt <= timeout)
    late = [(s, a) for dt, s, a in seen if dt > timeout + 0.03]
    assert late and all(s == 0 and a == 1 for s, a in late)
    first_zero = min(dt for dt, s, _ in seen if s == 0)
    assert first_zero <= timeout + 0.03
    c = link.core.counters(link.t)
    assert c["lan_active"] == 0 and c["active_links"] == 1 and c["dropped_unreplayable_update"] == 19
    link.t += 0.05
    assert [ls.status for ls in link_statuses(link.update(50, [(2, ms.encode(status("FH16", 50)))]))] == [1]


def test_every_envelope_the_core_returns_can_be_sent_whatever_a_neighbour_holds() -> None:
    """Each bad kind through the core (statuses as forwarded, the own clock unknown and then known)."""
    link = Link()
    for gseq, kind in enumerate(BAD_KINDS * 2, start=1):
        link.t += 0.05
        bad = bad_neighbour(kind, gseq)
        envs = link.update(gseq, [(2, ms.encode(status("FH16", gseq))), (4, bad.payload)])
        assert [e.data_type for e in envs] in ([ID_NS, ID_TU, ID_LINK], [ID_NS, ID_NS, ID_TU, ID_LINK])
        assert ms.unpack(envs[0]).status.whoami == "FH16"
    c = link.core.counters(link.t)
    assert c["handler_errors"] == 0 and c["updates_replayed"] == 2 * len(BAD_KINDS)
    assert c["dropped_unencodable_replay"] >= 2  # oversize always; the times only once the own clock is ok


def test_the_service_sends_the_envelopes_after_one_it_cannot_send(run: Any, cid: int) -> None:
    """The last line of defence, in the asyncio service: an Envelope the OD4 session refuses is counted and
    the ones after it still go out (the core's own checks make this a bug, never a blind LAN)."""

    async def main() -> None:
        lan = await Lan(cid).start()
        lan.feeding = False
        comm = await Comm5G(comm_config(cid, "XC90", ("ws://127.0.0.1:9/v1/vehicles",))).start()
        try:
            too_big = Envelope(ID_NS, b"\0" * 65_500, NOW, TimeStamp(0, 0), NOW, 3)
            fine = Envelope(ID_TU, ms.encode(traffic_update(1)), NOW, TimeStamp(0, 0), NOW, 9)
            comm._carry_out(Output([too_big, fine]))
            await wait_until(lambda: len(lan.updates()) == 1, 5)
            assert comm.counters()["dropped_unsendable_lan"] == 1
        finally:
            await comm.close()
            await lan.close()

    run(main(), 20)


def test_a_status_whose_name_is_not_utf8_is_one_malformed_frame_and_the_rest_of_the_update_goes_out() -> None:
    """A status whose whoami is not UTF-8 (item 5 reaching comm_5g): one malformed frame, counted; the
    other neighbours, the TrafficUpdate and a LinkStatus that says the link is fine still go out.  It is
    never replayed: its NeighbourState would be one no controller can decode."""
    link = Link()
    for gseq in range(1, 21):
        link.t += 0.05
        bad = ms.encode(status("EVIL", gseq)).replace(b"EVIL", b"EV\xffL", 1)
        envs = link.update(gseq, [(2, ms.encode(status("FH16", gseq))), (4, bad), (3, ms.encode(status("S90", gseq)))])
        assert [(e.data_type, e.sender_stamp) for e in envs] == [(ID_NS, 2), (ID_NS, 3), (ID_TU, 9), (ID_LINK, 9)]
        assert [ms.unpack(e).status.whoami for e in envs[:2]] == ["FH16", "S90"]
        assert [ls.status for ls in link_statuses(envs)] == [1]
    c = link.core.counters(link.t)
    assert c["dropped_malformed"] == 20 and c["incomplete_updates"] == 20, c
    assert c["updates_replayed"] == 20 and c["handler_errors"] == 0 and c["lan_active"] == 1


def test_a_flood_of_relays_through_the_core_is_counted_and_the_other_vehicles_relays_go_out() -> None:
    """Hermes' immediate relay mode, one vehicle relayed 200 times in a second: the core replays at most the
    burst plus the rate of them and counts the rest (dropped_relay_flood); the other vehicle's relays in
    the same messages all go out."""
    link = Link()
    link.t += 0.05
    link.update(1, [(2, ms.encode(status("FH16", 0))), (4, ms.encode(status("EVIL", 0)))])
    evil = fh16 = 0
    for i in range(1, 201):
        link.t += 0.005
        frames = frame_payload(ID_STATUS, ms.encode(status("EVIL", i)), sender_stamp=4)
        if i % 10 == 0:  # FH16 at its own 20 Hz
            frames += frame_payload(ID_STATUS, ms.encode(status("FH16", i)), sender_stamp=2)
        envs = sendable(link.core.on_message(0, frames, link.t, link.ts()).lan)
        evil += sum(e.sender_stamp == 4 for e in envs)
        fh16 += sum(e.sender_stamp == 2 for e in envs)
    assert fh16 == 20
    assert evil <= RELAY_BURST + RELAY_RATE_HZ * 1.0 + 1, evil
    c = link.core.counters(link.t)
    assert c["dropped_relay_flood"] == 200 - evil and c["relays_replayed"] == evil + fh16, c
    assert c["handler_errors"] == 0


_U32, _U64 = st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1)
_I64, _U8 = st.integers(-(2**63), 2**63 - 1), st.integers(0, 255)
_NAMES = st.sampled_from(["XC90", "FH16", "EVIL", "", "x" * 300])
_ANY_STATUS = st.fixed_dictionaries(
    dict(
        whoami=_NAMES,
        latitude=st.floats(),
        longitude=st.floats(),
        speedLongitudinal=st.floats(width=32),
        length=st.floats(width=32),
        connectionStatus=_U8,
        localTimestamp=_I64,
        localSequence=_U32,
        sampleTimestamp=_I64,
        clockOffset=_I64,
        clockUncertainty=st.floats(width=32),
        clockStatus=_U8,
    )
)
_ANY_UPDATE = st.fixed_dictionaries(
    dict(
        connectedNodes=_U32,
        globalSequence=_U64,
        globalTimestamp=_I64,
        serverEpoch=_U64,
        vehicleCount=_U32,
        priorityVehicle=_NAMES,
        forcedOrder=_NAMES,
        intersection=_NAMES,
    )
)
#: one server message: a relay-only message or an update, its statuses (nodeId, fields), and the time after the last
_MESSAGE = st.tuples(st.booleans(), _ANY_UPDATE, st.lists(st.tuples(_U32, _ANY_STATUS), max_size=4), st.floats(0, 2))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_MESSAGE, min_size=1, max_size=6))
def test_whatever_valid_frames_hermes_sends_the_core_returns_only_what_can_be_sent(messages: list[Any]) -> None:
    """Any value in any field of the updates and statuses (the whole range of each type, the own whoami
    included, so the clock and RTT paths see them too): nothing escapes the core, it never counts a
    handler error, and every Envelope it hands to the LAN encodes as a frame."""
    link = Link()
    for relay_only, tu, statuses, dt in messages:
        link.t += dt
        message = b"" if relay_only else ms.frame(ms.new("cic.TrafficUpdate", **tu), sender_stamp=0)
        message += b"".join(
            frame_payload(ID_STATUS, ms.encode(ms.new("cic.VehicleStatus", **fields)), sender_stamp=node)
            for node, fields in statuses
        )
        sendable(link.core.on_message(0, message, link.t, link.ts()).lan)
        sendable(link.core.poll(link.t, link.ts()).lan)
    assert link.core.counters(link.t)["handler_errors"] == 0

"""The replay of accepted updates and relays on the LAN."""

from __future__ import annotations

from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from odvd import TimeStamp, default_message_set
from services.comm_5g.clock import ClockEstimate, ClockStatus
from services.comm_5g.replay import Replayer
from services.common.hermes_protocol import RemoteStatus, ServerUpdate
from tests.support.hermes import vehicle_status as status

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[3]
INTERSECTION = ROOT / "scenarios" / "astazero-intersection.yaml"


def remote(node: int, st_msg: object) -> RemoteStatus:
    return RemoteStatus(node, st_msg, ms.encode(st_msg), TimeStamp(0, 0))


def test_replay_of_an_update() -> None:
    r = Replayer(ms, "XC90", sender_stamp=7)
    tu = ms.new(
        "cic.TrafficUpdate",
        connectedNodes=3,
        globalSequence=12,
        globalTimestamp=1_700_000_000_500_000,
        serverEpoch=900,
        priorityVehicle="FH16",
        forcedOrder="FH16,XC90,S90",
        vehicleCount=3,
        intersection="astazero",
    )
    own = status("XC90", 1, 10)
    fh = status("FH16", 4, 20, sampleTimestamp=1_700_000_000_400_000, clockOffset=3000, clockStatus=1)
    s90 = status("S90", 2, 30, connectionStatus=0)  # its clock offset unknown
    clock = ClockEstimate(1000, 0.4, ClockStatus.OK, "")  # ours: Hermes' clock is 1 ms ahead of this vehicle's
    envs = r.update(ServerUpdate(tu, (remote(1, own), remote(2, fh), remote(3, s90))), TimeStamp(1, 0), clock)
    assert [e.data_type for e in envs] == [7404, 7404, 7403]
    n1, n2 = (ms.unpack(e) for e in envs[:2])
    assert (envs[0].sender_stamp, envs[1].sender_stamp) == (2, 3)
    assert (
        ms.encode(n1.status) == ms.encode(fh) and n1.nodeId == 2 and n1.connectedNodes == 3 and n1.globalSequence == 12
    )
    assert n1.serverEpoch == 900 and n1.globalTimestamp == tu.globalTimestamp and n1.active
    # its sample time on this vehicle's clock: its clock -> Hermes' (+3 ms) -> ours (-1 ms)
    assert n1.sampleTimestamp == 1_700_000_000_402_000 and n1.clockStatus == 1
    assert envs[0].sample == TimeStamp.from_micros(1_700_000_000_402_000)
    assert n2.status.whoami == "S90" and not n2.active  # Hermes reported it stale
    assert n2.sampleTimestamp == 0 and n2.clockStatus == 0  # cannot be put on our clock
    # our own clock unknown: nobody's time can be corrected
    r2 = Replayer(ms, "XC90", sender_stamp=7)
    (e, _) = r2.update(ServerUpdate(tu, (remote(2, fh),)), TimeStamp(1, 0))
    assert ms.unpack(e).sampleTimestamp == 0 and ms.unpack(e).clockStatus == 0
    summary = ms.unpack(envs[2])
    assert ms.encode(summary) == ms.encode(tu) and envs[2].sender_stamp == 7
    # the next update with the same statuses: replayed again (new globalSequence); relays of them are not
    assert r.relay(remote(2, fh), TimeStamp(1, 0)) is None
    assert r.relay(remote(1, status("XC90", 2, 11)), TimeStamp(1, 0)) is None  # own
    e = r.relay(remote(2, status("FH16", 5, 25)), TimeStamp(1, 0))
    assert e is not None and ms.unpack(e).globalSequence == 12  # context of the last accepted update
    assert r.dropped_duplicate_relay == 1


def test_replay_forgets_node_ids_on_a_new_epoch() -> None:
    r = Replayer(ms, "XC90", sender_stamp=7)

    def tu(epoch: int, gseq: int) -> object:
        return ms.new("cic.TrafficUpdate", serverEpoch=epoch, globalSequence=gseq, vehicleCount=1)

    assert len(r.update(ServerUpdate(tu(1, 5), (remote(2, status("FH16", 50, 500)),)), TimeStamp(1, 0))) == 2
    # same epoch, an older status of node 2: left out
    assert len(r.update(ServerUpdate(tu(1, 6), (remote(2, status("FH16", 40, 400)),)), TimeStamp(1, 0))) == 1
    assert r.dropped_older_neighbour == 1
    # Hermes restarted: node 2 is somebody else now, with sequence 0 and an earlier clock
    assert len(r.update(ServerUpdate(tu(2, 0), (remote(2, status("S90", 0, 100)),)), TimeStamp(1, 0))) == 2


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**64 - 1),
    st.integers(0, 2**64 - 1),
    st.integers(-(2**63), (2**31 - 1) * 10**6),  # a globalTimestamp a TimeStamp can carry (later: below)
    st.integers(0, 2**32 - 1),
    st.sampled_from([0, 1]),
    st.text(max_size=20),
)
def test_neighbour_state_bytes_equal_the_codec(
    node: int, connected: int, gseq: int, epoch: int, gts: int, seq: int, conn: int, who: str
) -> None:
    """The replay embeds the forwarded status bytes as they are (a pre-encoded sub-message): the NeighbourState
    must be exactly what the message set's (libcluon-identical) encoder writes for the decoded messages."""
    r = Replayer(ms, "OWN", sender_stamp=1)
    tu = ms.new(
        "cic.TrafficUpdate",
        connectedNodes=connected,
        globalSequence=gseq,
        serverEpoch=epoch,
        globalTimestamp=gts,
        vehicleCount=1,
    )
    vs = status("n" + who, seq, 5, connectionStatus=conn, latitude=1.5)
    (env, _) = r.update(ServerUpdate(tu, (remote(node, vs),)), TimeStamp(1, 0))
    expected = ms.new(
        "cic.NeighbourState",
        status=vs,
        nodeId=node,
        connectedNodes=connected,
        globalSequence=gseq,
        serverEpoch=epoch,
        globalTimestamp=gts,
        active=conn == 1,
    )
    assert env.payload == ms.encode(expected)

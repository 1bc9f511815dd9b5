"""The comm_5g core state machines, fed their inputs directly (no sockets)."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odvd import TimeStamp, default_message_set, encode_frame
from odvd.codec import Envelope
from services.comm_5g.replay import Replayer
from services.comm_5g.rtt import StateRttTracker
from services.comm_5g.sequence import NeighbourFilter, SequenceFilter, Verdict, compare_status
from services.comm_5g.status import StatusBuilder, VehicleIdentity
from services.common.backoff import Backoff
from services.common.geometry import Intersection, IntersectionError
from services.common.hermes_protocol import RemoteStatus, ServerUpdate, parse_server_message
from services.common.stats import percentile

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[2]
INTERSECTION = ROOT / "scenarios" / "astazero-intersection.yaml"


def status(whoami: str = "XC90", seq: int = 0, ts: int = 1_000_000, **kw: object) -> object:
    return ms.new("cic.VehicleStatus", whoami=whoami, localSequence=seq, localTimestamp=ts,
                  connectionStatus=kw.pop("connectionStatus", 1), **kw)  # fmt: skip


def status_frame(node: int, st_msg: object) -> bytes:
    return ms.frame(st_msg, sender_stamp=node)


def update_frame(gseq: int, epoch: int = 1000, count: int = 0, connected: int = 0, gts: int = 5_000_000) -> bytes:
    tu = ms.new("cic.TrafficUpdate", connectedNodes=connected, globalSequence=gseq, globalTimestamp=gts,
                serverEpoch=epoch, vehicleCount=count, intersection="astazero")  # fmt: skip
    return ms.frame(tu)


# --- parse_server_message ---------------------------------------------------------------------------
def test_parse_update_with_statuses() -> None:
    a, b = status("XC90", 3, 10), status("FH16", 7, 20)
    data = update_frame(5, count=2, connected=2) + status_frame(1, a) + status_frame(2, b)
    p = parse_server_message(data, ms)
    assert p.malformed == 0 and p.unknown == 0 and not p.relays and not p.acks
    (u,) = p.updates
    assert u.update.globalSequence == 5 and u.complete
    assert [(r.node_id, r.status.whoami, r.status.localSequence) for r in u.statuses] == [
        (1, "XC90", 3),
        (2, "FH16", 7),
    ]
    assert u.statuses[0].payload == ms.encode(a)  # the payload bytes exactly as sent


def test_parse_relay_ack_and_several_updates() -> None:
    ack = ms.frame(ms.new("cic.SubscribeAck", accepted=True, nodeId=4, serverEpoch=99))
    data = ack + status_frame(3, status("S90", 1)) + update_frame(1, count=1) + status_frame(3, status("S90", 1))
    data += update_frame(2, count=0)
    p = parse_server_message(data, ms)
    assert [a.nodeId for a in p.acks] == [4]
    assert [r.node_id for r in p.relays] == [3]
    assert [u.update.globalSequence for u in p.updates] == [1, 2]
    assert [len(u.statuses) for u in p.updates] == [1, 0]


def test_parse_keeps_valid_frames_and_counts_bad_ones() -> None:
    good = update_frame(9, count=2) + status_frame(1, status("A", 1))
    bad_payload = encode_frame(Envelope(7402, b"\xff\xff\xff", sender_stamp=2))  # truncated varint
    p = parse_server_message(good + bad_payload + b"\x0d\xa4garbage", ms)
    assert p.malformed == 2 and p.error
    (u,) = p.updates
    assert len(u.statuses) == 1 and not u.complete


def test_parse_drops_statuses_of_a_broken_update() -> None:
    broken = encode_frame(Envelope(7403, b"\x08", sender_stamp=0))
    p = parse_server_message(broken + status_frame(1, status("A")) + status_frame(2, status("B")), ms)
    assert p.malformed == 3 and not p.updates and not p.relays  # never taken for relays


def test_parse_unknown_type_and_garbage() -> None:
    p = parse_server_message(ms.frame(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=1.0)), ms)
    assert p.unknown == 1 and p.malformed == 0
    for junk in (b"", b"\x00", b"hello world", b"\x0d\xa4\xff\xff\xff", bytes(range(256))):
        p = parse_server_message(junk, ms)
        assert not p.updates and not p.relays and p.malformed == (1 if junk else 0)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_parse_never_raises(data: bytes) -> None:
    parse_server_message(data, ms)


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=0, max_value=200), st.binary(min_size=1, max_size=20))
def test_parse_valid_prefix_survives_trailing_garbage(cut: int, tail: bytes) -> None:
    data = update_frame(3, count=2) + status_frame(1, status("A", 1)) + status_frame(2, status("B", 2))
    p = parse_server_message(data + tail, ms)
    assert len(p.updates) == 1 and len(p.updates[0].statuses) == 2
    p2 = parse_server_message(data[:cut], ms)  # cut short anywhere: never an exception, never a wrong status
    for u in p2.updates:
        assert all(r.status.whoami in ("A", "B") for r in u.statuses)


# --- SequenceFilter ---------------------------------------------------------------------------------
def test_sequence_rule_within_an_epoch() -> None:
    f = SequenceFilter()
    assert f.check(100, 5, 1, 0.0) is Verdict.FIRST
    assert f.check(100, 6, 2, 0.05) is Verdict.ACCEPT
    assert f.check(100, 6, 2, 0.06) is Verdict.DUPLICATE  # the copy from the other link
    assert f.check(100, 4, 0, 0.07) is Verdict.OUT_OF_SEQUENCE  # a late predecessor never accepted
    assert f.check(100, 5, 1, 0.07) is Verdict.DUPLICATE
    assert f.check(100, 9, 3, 0.1) is Verdict.ACCEPT  # gaps are fine
    assert f.check(100, 7, 2, 0.1) is Verdict.OUT_OF_SEQUENCE
    assert (f.epoch, f.sequence) == (100, 9)
    assert f.dropped_out_of_sequence == 2 and f.dropped_duplicate == 2


def test_restart_gives_a_new_epoch_and_the_sequence_starts_again() -> None:
    f = SequenceFilter()
    f.check(100, 500, 10, 0.0)
    assert f.check(200, 0, 11, 0.05) is Verdict.NEW_EPOCH
    assert f.check(200, 1, 12, 0.1) is Verdict.ACCEPT
    assert f.check(100, 501, 13, 0.1) is Verdict.OLD_EPOCH  # the dead server's late update
    assert f.dropped_out_of_sequence == 1


def test_failover_to_a_smaller_epoch_only_after_silence_and_with_a_later_timestamp() -> None:
    f = SequenceFilter(failover_after=1.0)
    f.check(200, 10, 5_000_000, 0.0)
    assert f.check(100, 50, 5_100_000, 0.5) is Verdict.OLD_EPOCH  # the current server is alive
    assert f.check(100, 51, 4_000_000, 2.0) is Verdict.OLD_EPOCH  # silent, but this update is older
    assert f.check(100, 52, 6_000_000, 2.0) is Verdict.FAILOVER
    assert f.check(100, 53, 6_050_000, 2.05) is Verdict.ACCEPT
    # the larger epoch is back (its link stalled and now releases held updates): not while 100 is alive
    assert f.check(200, 11, 5_050_000, 2.1) is Verdict.OLD_EPOCH
    assert f.check(100, 52, 6_000_000, 2.1) is Verdict.DUPLICATE
    assert f.check(100, 40, 6_000_000, 4.0) is Verdict.OUT_OF_SEQUENCE  # a late predecessor, even when silent
    assert f.check(300, 0, 7_000_000, 4.0) is Verdict.NEW_EPOCH  # a server that just started


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([1, 2, 3]), st.integers(0, 30)), max_size=80))
def test_accepted_keys_are_unique_and_increase_within_an_epoch(stream: list[tuple[int, int]]) -> None:
    f = SequenceFilter(resync_after=math.inf)  # (a resync follows a sequence back on purpose: tested below)
    seen: set[tuple[int, int]] = set()
    last: dict[int, int] = {}
    for i, (epoch, seq) in enumerate(stream):
        if f.check(epoch, seq, i, i * 0.05).accepted:
            assert (epoch, seq) not in seen
            assert seq > last.get(epoch, -1)
            seen.add((epoch, seq))
            last[epoch] = seq


# --- statuses of one vehicle ------------------------------------------------------------------------
def test_compare_status() -> None:
    assert compare_status(5, 100, 4, 90) == 1
    assert compare_status(4, 90, 5, 100) == -1
    assert compare_status(5, 100, 5, 100) == 0
    assert compare_status(0, 200, 57, 100) == 1  # re-subscribed: sequence 0 again, later timestamp
    assert compare_status(3, 50, 57, 100) == -1


def test_neighbour_filter_relays_and_periodic() -> None:
    f = NeighbourFilter()
    assert f.admit(1, status(seq=5, ts=50), relay=True)
    assert not f.admit(1, status(seq=5, ts=50), relay=True)  # the other link's copy
    assert not f.admit(1, status(seq=5, ts=50), relay=False)  # periodic after the relay: already there
    assert not f.admit(1, status(seq=4, ts=40), relay=False)  # older
    assert f.admit(1, status(seq=5, ts=50, connectionStatus=0), relay=False)  # now reported stale: news
    assert f.admit(1, status(seq=5, ts=50, connectionStatus=0), relay=False)  # periodic refresh
    assert f.admit(1, status(seq=6, ts=60), relay=False)
    assert f.admit(1, status(seq=0, ts=70), relay=True)  # re-subscribed neighbour
    assert f.admit(2, status(seq=0, ts=1), relay=True)
    f.retain([2])
    assert len(f) == 1
    f.reset()
    assert len(f) == 0


# --- StateRttTracker --------------------------------------------------------------------------------
def test_state_rtt_first_copy_counts() -> None:
    t = StateRttTracker(window=10.0)
    t.sent(111, 1.000, 1_000_000)
    t.sent(111, 1.001, 1_001_000)  # the same status on a second link: the first send counts
    s = t.received(111, 1.030, tick_us=1_020_000)
    assert s is not None and math.isclose(s.rtt, 0.030) and math.isclose(s.tick_wait, 0.020)
    assert math.isclose(s.software, 0.010)
    assert t.received(111, 1.040) is None  # a later copy
    assert t.received(999, 1.040) is None  # never sent
    assert math.isclose(t.latest_ms, 30.0)
    t.sent(112, 2.0, 2_000_000)
    s2 = t.received(112, 2.004)  # immediate relay: no tick wait
    assert s2 is not None and s2.tick_wait == 0 and math.isclose(s2.software, 0.004)


def test_state_rtt_percentiles_window_and_expiry() -> None:
    t = StateRttTracker(window=10.0, pending_ttl=1.0, max_pending=100)
    for i in range(100):
        t.sent(i, i * 0.05, 0)
        t.received(i, i * 0.05 + (i + 1) / 1000)
    n, p50, p99 = t.stats(5.0)
    assert n == 100 and math.isclose(p50, 50.0) and math.isclose(p99, 99.0)
    n, _, _ = t.stats(5.0 + 10.0 - 2.0)  # the first samples left the window
    assert 0 < n < 100
    assert t.stats(100.0)[0] == 0 and math.isnan(t.stats(100.0)[1])
    t.sent(1000, 200.0, 0)
    t.received(5, 201.5)  # expiry runs
    assert t.pending == 0 and t.expired == 1
    for i in range(150):
        t.sent(2000 + i, 300.0, 0)
    assert t.pending == 100


def test_percentile_nearest_rank() -> None:
    v = sorted(range(1, 11))
    assert percentile(v, 50) == 5 and percentile(v, 99) == 10 and percentile(v, 0) == 1
    assert math.isnan(percentile([], 50))


# --- Backoff ----------------------------------------------------------------------------------------
def test_backoff_grows_with_jitter_within_bounds() -> None:
    b = Backoff(0.1, 5.0, rng=random.Random(3))
    delays = [b.next() for _ in range(12)]
    assert all(0.1 <= d <= 5.0 for d in delays)
    assert delays[0] == pytest.approx(0.1)  # the first retry is quick
    assert max(delays[8:]) > 2.5  # reaches the cap region
    assert len(set(delays[6:])) > 1  # jittered, not a fixed value
    b.reset()
    assert b.next() == pytest.approx(0.1)


@given(st.integers(0, 200), st.floats(0.0, 1.0))
def test_backoff_bounds(n: int, jitter: float) -> None:
    b = Backoff(0.1, 5.0, jitter=jitter, rng=random.Random(n))
    for _ in range(n % 40):
        d = b.next()
        assert 0.1 <= d <= 5.0


def test_backoff_refuses_bad_settings() -> None:
    with pytest.raises(ValueError):
        Backoff(0.0, 1.0)
    with pytest.raises(ValueError):
        Backoff(2.0, 1.0)
    with pytest.raises(ValueError):
        Backoff(0.1, 1.0, jitter=2)


# --- StatusBuilder ----------------------------------------------------------------------------------
@pytest.fixture
def inter() -> Intersection:
    return Intersection.load(INTERSECTION)


def builder(inter: Intersection, **kw: object) -> StatusBuilder:
    return StatusBuilder(ms, inter, VehicleIdentity("XC90", 1, 1, 4.6), **kw)  # type: ignore[arg-type]


def test_status_from_inputs(inter: Intersection) -> None:
    b = builder(inter, input_max_age=0.5)
    assert b.build(0.0, 1, latency_ms=0, connection_status=1) is None  # no position yet: nothing to say
    lat, lon = inter.wgs84_at("south_north", -220.0)
    b.on_position(lat, lon, 1_700_000_000_000_000, now=10.0)
    b.on_heading(0.01, now=10.0)
    b.on_speed(9.7, now=10.0)
    b.on_acceleration(0.3, now=10.0)
    s = b.build(10.1, 1_700_000_000_100_000, latency_ms=42.5, connection_status=1)
    assert s.whoami == "XC90" and s.vehicleType == 1 and s.automation == 1 and s.length == pytest.approx(4.6)
    assert s.latitude == lat and s.longitude == lon
    assert s.proximity == pytest.approx(220.0, abs=0.05)
    assert s.pathPosition == pytest.approx(-220.0, abs=0.05)
    assert b.path_name == "south_north"  # the nearest path whose heading matches (not north_south)
    assert s.heading == pytest.approx(0.01) and s.speedLongitudinal == pytest.approx(9.7)
    assert s.acceleration == pytest.approx(0.3) and s.latency == pytest.approx(42.5)
    assert s.localTimestamp == 1_700_000_000_100_000 and s.sampleTimestamp == 1_700_000_000_000_000
    assert not s.inputsStale and s.connectionStatus == 1
    ms.encode(s)  # encodable


def test_stale_inputs_are_flagged(inter: Intersection) -> None:
    b = builder(inter, input_max_age=0.5)
    lat, lon = inter.wgs84_at("west_east", -100.0)
    b.on_position(lat, lon, 1, now=0.0)
    b.on_speed(5.0, now=0.0)
    assert not b.build(0.5, 2, latency_ms=0, connection_status=1).inputsStale
    assert b.build(0.6, 3, latency_ms=0, connection_status=1).inputsStale  # both too old
    b.on_position(lat, lon, 2, now=0.6)
    assert b.build(0.7, 4, latency_ms=0, connection_status=1).inputsStale  # speed still too old
    b.on_speed(5.0, now=0.7)
    assert not b.build(0.7, 5, latency_ms=0, connection_status=0).inputsStale
    b2 = builder(inter)
    b2.on_position(lat, lon, 1, now=0.0)
    assert b2.build(0.0, 1, latency_ms=0, connection_status=1).inputsStale  # no speed ever


def test_nearest_path_follows_the_heading(inter: Intersection) -> None:
    b = builder(inter)
    lat, lon = inter.wgs84_at("north_south", -150.0)  # on the north approach, heading south
    b.on_heading(math.pi, now=0.0)
    b.on_position(lat, lon, 1, now=0.0)
    assert b.path_name == "north_south"
    b.on_speed(1, now=0)
    assert b.build(0.0, 1, latency_ms=0, connection_status=1).pathPosition == pytest.approx(-150.0, abs=0.05)
    fixed = builder(inter, path_name="south_north")
    fixed.on_position(lat, lon, 1, now=0.0)
    assert fixed._geo[1] == pytest.approx(150.0, abs=0.05)  # on south_north that point is past the centre
    with pytest.raises(IntersectionError):
        builder(inter, path_name="nowhere")


def test_controller_path_position_wins_while_fresh(inter: Intersection) -> None:
    b = builder(inter, input_max_age=0.5)
    lat, lon = inter.wgs84_at("south_north", -100.0)
    b.on_position(lat, lon, 1, now=0.0)
    b.on_speed(1.0, now=0.0)
    b.on_controller(-99.0, 1, now=0.0)
    s = b.build(0.2, 1, latency_ms=0, connection_status=1)
    assert s.pathPosition == pytest.approx(-99.0) and s.controlMode == 1
    s = b.build(0.8, 2, latency_ms=0, connection_status=1)
    assert s.pathPosition == pytest.approx(-100.0, abs=0.05) and s.controlMode == 0


def test_bad_inputs_are_refused(inter: Intersection) -> None:
    b = builder(inter)
    for call in (lambda: b.on_position(math.nan, 0, 1, 0), lambda: b.on_position(91, 0, 1, 0),
                 lambda: b.on_speed(math.inf, 0), lambda: b.on_heading(math.nan, 0),
                 lambda: b.on_acceleration(math.nan, 0), lambda: b.on_controller(math.nan, 1, 0)):  # fmt: skip
        with pytest.raises(ValueError):
            call()
    assert not b.has_position


# --- Replayer ---------------------------------------------------------------------------------------
def remote(node: int, st_msg: object) -> RemoteStatus:
    return RemoteStatus(node, st_msg, ms.encode(st_msg), TimeStamp(0, 0))


def test_replay_of_an_update() -> None:
    r = Replayer(ms, "XC90", sender_stamp=7)
    tu = ms.new("cic.TrafficUpdate", connectedNodes=3, globalSequence=12, globalTimestamp=1_700_000_000_500_000,
                serverEpoch=900, priorityVehicle="FH16", forcedOrder="FH16,XC90,S90", vehicleCount=3,
                intersection="astazero")  # fmt: skip
    own = status("XC90", 1, 10)
    fh = status("FH16", 4, 20, sampleTimestamp=1_700_000_000_400_000)
    s90 = status("S90", 2, 30, connectionStatus=0)
    envs = r.update(ServerUpdate(tu, (remote(1, own), remote(2, fh), remote(3, s90))), TimeStamp(1, 0))
    assert [e.data_type for e in envs] == [7404, 7404, 7403]
    n1, n2 = (ms.unpack(e) for e in envs[:2])
    assert (envs[0].sender_stamp, envs[1].sender_stamp) == (2, 3)
    assert (
        ms.encode(n1.status) == ms.encode(fh) and n1.nodeId == 2 and n1.connectedNodes == 3 and n1.globalSequence == 12
    )
    assert n1.serverEpoch == 900 and n1.globalTimestamp == tu.globalTimestamp and n1.active
    assert envs[0].sample == TimeStamp.from_micros(1_700_000_000_400_000)
    assert n2.status.whoami == "S90" and not n2.active  # Hermes reported it stale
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


def test_an_implausible_jump_ahead_is_refused() -> None:
    f = SequenceFilter(max_rate=1000.0)
    f.check(100, 5, 1, 0.0)
    assert f.check(100, 5 + 10**9, 2, 0.05) is Verdict.IMPLAUSIBLE  # would lock the link out if accepted
    assert f.check(100, 6, 3, 0.05) is Verdict.ACCEPT
    assert f.check(100, 6 + 40, 4, 0.1) is Verdict.ACCEPT  # 50 ms allow up to 52 ticks at 1000 Hz
    assert f.check(100, 46 + 9_000, 5, 10.1) is Verdict.ACCEPT  # a long gap allows a long jump
    assert f.dropped_implausible == 1


def test_a_sequence_that_went_back_and_stays_back_is_followed_again() -> None:
    f = SequenceFilter(resync_after=2.0)
    f.check(100, 10**6, 1, 0.0)  # the very first update had a bad sequence number: nothing to compare with
    t = 0.0
    verdicts = []
    for seq in range(1, 60):
        t += 0.05
        verdicts.append(f.check(100, seq, seq, t))
    assert verdicts[0] is Verdict.OUT_OF_SEQUENCE
    resync = verdicts.index(Verdict.RESYNC)
    assert 2.0 <= (resync + 1) * 0.05 < 2.1  # after resync_after of refusals, not before
    assert set(verdicts[resync + 1 :]) == {Verdict.ACCEPT}
    # a single late predecessor does not trigger it, nor do non-increasing repeats
    g = SequenceFilter(resync_after=0.1)
    g.check(100, 50, 1, 0.0)
    assert [g.check(100, 10, 1, 1.0 + i) for i in range(5)] == [Verdict.OUT_OF_SEQUENCE] * 5


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**64 - 1),
    st.integers(0, 2**64 - 1),
    st.integers(-(2**63), 2**63 - 1),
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
    tu = ms.new("cic.TrafficUpdate", connectedNodes=connected, globalSequence=gseq, serverEpoch=epoch,
                globalTimestamp=gts, vehicleCount=1)  # fmt: skip
    vs = status("n" + who, seq, 5, connectionStatus=conn, latitude=1.5)
    (env, _) = r.update(ServerUpdate(tu, (remote(node, vs),)), TimeStamp(1, 0))
    expected = ms.new("cic.NeighbourState", status=vs, nodeId=node, connectedNodes=connected, globalSequence=gseq,
                      serverEpoch=epoch, globalTimestamp=gts, active=conn == 1)  # fmt: skip
    assert env.payload == ms.encode(expected)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.5), st.floats(0.0, 0.2)), min_size=1, max_size=300))
def test_state_rtt_percentiles_match_a_full_sort(steps: list[tuple[float, float]]) -> None:
    """The window is kept sorted incrementally (stats run at every update): same answer as sorting it."""
    t = StateRttTracker(window=2.0)
    now = 0.0
    for i, (gap, rtt) in enumerate(steps):
        now += gap
        t.sent(i, now - rtt, 0)
        t.received(i, now)
        n, p50, p99 = t.stats(now)
        window = sorted(s.rtt for s in t.samples())
        assert n == len(window)
        assert p50 == percentile(window, 50) * 1e3 and p99 == percentile(window, 99) * 1e3

"""What comm_5g reads from Hermes: parse_server_message on whole, broken and hostile messages."""

from __future__ import annotations

from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from odvd import default_message_set, encode_frame
from odvd.codec import Envelope
from services.common.hermes_protocol import parse_server_message
from tests.support.hermes import forwarded_status_frame as status_frame
from tests.support.hermes import update_frame
from tests.support.hermes import vehicle_status as status

ms = default_message_set()
ROOT = Path(__file__).resolve().parents[3]
INTERSECTION = ROOT / "scenarios" / "astazero-intersection.yaml"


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

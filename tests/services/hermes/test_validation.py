"""The hub's checks of what a vehicle sends, on the I/O-free core: declared ranges, normalised whoamis,
strings that are not UTF-8, decoder faults, and the bounded memory of nodeIds."""

from __future__ import annotations

import gc
import logging
import math
import tracemalloc
from types import SimpleNamespace
from typing import Any

import pytest

from odvd import Envelope, TimeStamp, encode_frame, iter_frames
from odvd.varint import uvarint
from services.common.hermes_protocol import (
    CLOSE_PROTOCOL,
    STATUS_RANGES,
    SUBSCRIBE_RANGES,
    TIMESTAMP_RANGE_US,
    status_range_error,
)
from services.hermes.auth import TokenTable
from services.hermes.hub import Client, Hub, HubLimits
from tests.support.hermes import RecordingTransport

from .helpers import ID_STATUS, ID_TU, MS, now_us, status_frame, subscribe_frame
from .test_hub import make_hub, subscribed

#: a VehicleStatus-ish frame whose whoami is b"A\xffB" (not UTF-8), from the adversarial pass (issue 12)
NON_UTF8_FRAME = bytes.fromhex("0da41e000008d07312050a0341ff421a04080210002204080010002a04080210003000")
NON_UTF8_PAYLOAD = b"\x0a\x03A\xffB"  # field 1 (whoami), 3 bytes


def _fields(name: str) -> list[str]:
    return [f.name for f in MS.cls(name).DESCRIPTOR.fields]


def test_every_field_of_status_and_subscribe_has_a_declared_range() -> None:
    assert list(STATUS_RANGES) == _fields("cic.VehicleStatus")
    assert list(SUBSCRIBE_RANGES) == _fields("cic.Subscribe")
    for lo, hi in (*STATUS_RANGES.values(), *SUBSCRIBE_RANGES.values()):
        assert lo <= hi and math.isfinite(lo) and math.isfinite(hi)


def _beyond(name: str) -> list[Any]:
    """Values just outside a field's range that its ODVD type can carry (and NaN for a float field)."""
    lo, hi = STATUS_RANGES[name]
    ftype = {f.name: f.type for f in MS.cls("cic.VehicleStatus").DESCRIPTOR.fields}[name]
    if ftype in (1, 2):  # double, float
        return [lo - abs(lo) * 1e-3 - 1e-3, hi + abs(hi) * 1e-3 + 1e-3, math.nan, math.inf]
    kind = {"vehicleType": 255, "automation": 255, "connectionStatus": 255, "controlMode": 255, "clockStatus": 255}
    out = []
    if name in kind:
        out.append(hi + 1)
    elif name in ("localTimestamp", "sampleTimestamp", "clockOffset"):
        out += [lo - 1, hi + 1, -(2**63), 2**63 - 1]
    return out


RANGED = [n for n in STATUS_RANGES if n not in ("whoami", "localSequence", "inputsStale")]


@pytest.mark.parametrize("name", RANGED)
def test_a_status_outside_a_range_is_dropped_and_counted_and_the_ends_are_accepted(
    name: str, caplog: pytest.LogCaptureFixture
) -> None:
    hub, tr, clock = make_hub(limits=HubLimits(rate_limit=1e6, rate_burst=1e6))
    c = subscribed(hub)
    seq = 0
    lo, hi = STATUS_RANGES[name]
    for v in (lo, hi):
        hub.on_message(c, status_frame("XC90", seq, **{name: v}))
        seq += 1
    assert hub.counters["statuses_accepted"] == 2, name
    good = c.vehicle.frame if c.vehicle else None
    bad_values = _beyond(name)
    assert bad_values, name
    with caplog.at_level(logging.WARNING, logger="services.hermes.hub"):
        for v in bad_values:
            hub.on_message(c, status_frame("XC90", seq, **{name: v}))
            seq += 1
    assert hub.counters["dropped_out_of_range"] == len(bad_values), name
    assert hub.counters["statuses_accepted"] == 2
    assert c.vehicle is not None and c.vehicle.frame is good  # the last good status stays the one forwarded
    logged = [r for r in caplog.records if "out-of-range" in r.getMessage()]
    assert len(logged) == 1 and name in logged[0].getMessage()  # once per vehicle, naming the field


def test_range_error_names_the_field_and_accepts_a_real_status() -> None:
    real = MS.new(
        "cic.VehicleStatus",
        whoami="FH16",
        vehicleType=2,
        automation=2,
        latitude=57.78,
        longitude=12.78,
        heading=6.2,
        speedLongitudinal=10.0,
        length=7.8,
        connectionStatus=1,
        latency=35.0,
        localTimestamp=now_us(),
        sampleTimestamp=now_us() - 30_000,
        clockOffset=-1200,
        clockUncertainty=-1.0,
        clockStatus=0,
        controlMode=4,
    )
    assert status_range_error(real) is None
    real.latitude = 91.0
    assert "latitude" in (status_range_error(real) or "")


def test_envelope_times_outside_a_valid_time_are_dropped() -> None:
    hub, tr, clock = make_hub()
    c = subscribed(hub)
    msg = MS.new("cic.VehicleStatus", whoami="XC90", localSequence=1)
    for sent, sample in (
        (TimeStamp(-5, 0), TimeStamp(1, 0)),
        (TimeStamp(5, 1_000_000), TimeStamp(1, 0)),
        (TimeStamp(5, 0), TimeStamp(1, -1)),
    ):
        hub.on_message(c, MS.frame(msg, sent=sent, sample=sample))
    assert hub.counters["dropped_out_of_range"] == 3 and hub.counters["statuses_accepted"] == 0


@pytest.mark.parametrize(
    "fields",
    [
        {"vehicle_type": 9},
        {"automation": 3},
        {"length": -1.0},
        {"length": math.nan},
        {"length": 61.0},
        {"token": "t" * 5000},
    ],
)
def test_a_subscribe_outside_its_ranges_is_refused_with_4400(fields: dict[str, Any]) -> None:
    hub, tr, _ = make_hub()
    c = Client("vehicle", None)
    hub.connect(c)
    hub.on_message(c, subscribe_frame("XC90", **fields))
    assert tr.closed and tr.closed[0][1] == CLOSE_PROTOCOL, fields
    assert "bad cic.Subscribe" in tr.closed[0][2]
    assert hub.counters["rejected_protocol"] == 1 and not hub.vehicles


# -- what others receive ------------------------------------------------------------------------------


def _others_update(hub: Hub, tr: RecordingTransport, other: Client) -> bytes:
    tr.sent.clear()
    hub.tick()
    (msg,) = [m for c, m in tr.sent if c is other]
    assert isinstance(msg, bytes)
    return msg


def test_a_padded_status_never_makes_the_others_updates_grow() -> None:
    """Unknown fields, a repeated field, a look-alike (non-NFC) whoami: others get Hermes' own encoding."""
    hub, tr, clock = make_hub(limits=HubLimits(rate_limit=1e6, rate_burst=1e6))
    a = subscribed(hub, "Å1")  # NFC: one character, 2 bytes in UTF-8
    b = subscribed(hub, "B")
    base_fields: dict[str, Any] = {"localTimestamp": 1_700_000_000_000_000, "latitude": 57.7, "longitude": 12.7}
    hub.on_message(a, status_frame("Å1", 0, **base_fields))
    hub.on_message(b, status_frame("B", 0, **base_fields))
    reference = _others_update(hub, tr, b)
    padding = [
        b"\xfa\x06" + uvarint(20000) + b"x" * 20000,  # field 111, 20 KB of bytes: unknown to the schema
        b"\x0a\x10" + b"Z" * 16,  # whoami again (first value wins)
        b"\xa8\x1f\x01" * 500,  # field 501 as a varint, 500 times
    ]
    seq = 1
    for pad in padding:
        payload = MS.encode(MS.new("cic.VehicleStatus", whoami="Å1", localSequence=seq, **base_fields)) + pad
        hub.on_message(a, encode_frame(Envelope(ID_STATUS, payload, TimeStamp(1, 0), sender_stamp=7)))
        assert hub.counters["statuses_accepted"] == 2 + seq, pad[:4]
        got = _others_update(hub, tr, b)
        assert len(got) <= len(reference) + 2, (len(got), len(reference))  # +2: the varints of seq and time
        seq += 1
    # a whoami in another normal form (A + combining ring: 3 characters, 4 bytes) is forwarded in its one form
    hub.on_message(a, status_frame("A\u030a1", seq, **base_fields))
    assert hub.counters["statuses_accepted"] == 2 + seq and hub.counters["dropped_spoofed"] == 0
    got = _others_update(hub, tr, b)
    statuses = [MS.unpack(e) for e in iter_frames(got) if e.data_type == ID_STATUS]
    assert [s.whoami for s in statuses] == ["Å1", "B"]
    assert len(got) <= len(reference) + 2


def max_forwarded_status() -> int:
    """The largest status frame Hermes can forward: every field at the end of its range with the longest
    encoding, the longest whoami (64 characters of 4 bytes), every Envelope field at its largest."""
    fields: dict[str, Any] = {}
    for name, (lo, hi) in STATUS_RANGES.items():
        if name == "whoami":
            fields[name] = "\U0001d54f" * 64
        elif isinstance(lo, float) or isinstance(hi, float):
            fields[name] = float(hi)
        else:
            fields[name] = lo if abs(lo) > abs(hi) else hi
    ts = TimeStamp(TIMESTAMP_RANGE_US[1] // 1_000_000, 999_999)
    return len(MS.frame(MS.new("cic.VehicleStatus", **fields), sender_stamp=0xFFFFFFFF, sent=ts, sample=ts)) + 5


def test_every_forwarded_status_is_within_the_schema_maximum() -> None:
    hub, tr, _ = make_hub()
    c = subscribed(hub, "\U0001d54f" * 64)
    hub.on_message(c, status_frame("\U0001d54f" * 64, 0) + b"")
    hub.tick()
    limit = max_forwarded_status()
    for _c, m in tr.sent:
        if isinstance(m, bytes):
            for e in iter_frames(m):
                if e.data_type == ID_STATUS:
                    assert len(encode_frame(e)) <= limit
    assert 200 < limit < 600


# -- strings that are not UTF-8 -----------------------------------------------------------------------


def test_the_non_utf8_frame_as_subscribe_is_refused_with_4400() -> None:
    hub, tr, _ = make_hub()
    c = Client("vehicle", None)
    hub.connect(c)
    hub.on_message(c, NON_UTF8_FRAME)
    assert tr.closed == [(c, CLOSE_PROTOCOL, tr.closed[0][2])]
    assert hub.counters["rejected_protocol"] == 1 and hub.counters["handler_errors"] == 0 and not hub.vehicles


def test_the_non_utf8_payload_as_status_is_a_counted_malformed_status() -> None:
    hub, tr, _ = make_hub()
    c = subscribed(hub, "A")
    frame = encode_frame(Envelope(ID_STATUS, NON_UTF8_PAYLOAD, TimeStamp(1, 0), sender_stamp=0))
    hub.on_message(c, frame)
    assert hub.counters["dropped_malformed"] == 1
    assert hub.counters["dropped_spoofed"] == 0 and hub.counters["statuses_accepted"] == 0
    # ... and a Subscribe frame after the subscription (the hex frame itself) is an unexpected type
    hub.on_message(c, NON_UTF8_FRAME)
    assert hub.counters["dropped_unexpected"] + hub.counters["dropped_malformed"] == 2


def test_a_token_that_is_not_utf8_is_refused_not_an_error() -> None:
    tokens = TokenTable.from_dict({"tokens": [{"token": "t", "role": "vehicle", "whoami": "XC90"}]})
    hub, tr, _ = make_hub(tokens=tokens)
    c = Client("vehicle", None)
    hub.connect(c)
    sub = MS.encode(MS.new("cic.Subscribe", whoami="XC90", intersection="x")) + b"\x32\x02\xff\xfe"  # token
    hub.on_message(c, encode_frame(Envelope(MS.id_of("cic.Subscribe"), sub, TimeStamp(1, 0))))
    assert tr.closed and tr.closed[0][1] == CLOSE_PROTOCOL  # refused at once, not left to time out
    assert hub.counters["handler_errors"] == 0


def test_a_decoder_fault_other_than_frame_error_is_counted_malformed_and_logged_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    hub, tr, _ = make_hub()
    c = subscribed(hub)

    def broken(data: bytes) -> Any:
        raise UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte")

    # the general decoder (a frame the one-pass status reader declines), then that reader itself
    monkeypatch.setattr(hub.ms, "decode_frame", broken)
    with caplog.at_level(logging.WARNING, logger="services.hermes.hub"):
        for seq in range(3):
            hub.on_message(c, status_frame("XC90", seq, latitude=91.0))  # out of range: not the fast path's
        assert hub.counters["dropped_malformed"] == 3
        monkeypatch.setattr(hub, "_relay", SimpleNamespace(parse=broken))
        for seq in range(3):
            hub.on_message(c, status_frame("XC90", seq))
    assert hub.counters["dropped_malformed"] == 6
    assert hub.counters["statuses_accepted"] == 0
    assert len([r for r in caplog.records if "decoder raised" in r.getMessage()]) == 1


# -- nodeIds ------------------------------------------------------------------------------------------


def test_node_ids_of_vehicles_that_left_are_bounded_and_stable_while_remembered() -> None:
    hub, tr, _ = make_hub(limits=HubLimits(node_id_memory=100))
    first = subscribed(hub, "KEEP")
    keep_id = first.vehicle.node_id if first.vehicle else 0
    hub.disconnect(first)
    tracemalloc.start()
    try:
        for i in range(10000):
            c = subscribed(hub, f"W{i}")
            hub.disconnect(c)
            tr.sent.clear()
            if i == 50:
                again = subscribed(hub, "KEEP")  # within the memory: the same nodeId
                assert again.vehicle is not None and again.vehicle.node_id == keep_id
                hub.disconnect(again)
            if i == 6000:  # normalise_name's cache (256 names) is long full by now
                base = tracemalloc.get_traced_memory()[0]
        grown = tracemalloc.get_traced_memory()[0] - base
    finally:
        tracemalloc.stop()
    assert len(hub.node_ids) == 100
    assert grown < 32 * 1024, grown  # 4000 more whoamis, no more memory
    late = subscribed(hub, "KEEP")  # forgotten: a new nodeId, unlike any remembered one
    assert late.vehicle is not None and late.vehicle.node_id not in hub.node_ids.values()
    assert late.vehicle.node_id != keep_id


def test_a_remembered_whoami_costs_its_name_and_nodeid_and_little_more() -> None:
    # A vehicle that left keeps only whoami -> nodeId (limits.node_id_memory of them): no set of ids in use, no
    # large cache of normalised names, so the memory of a long-running Hermes follows what it must remember.
    hub, tr, _ = make_hub(limits=HubLimits(node_id_memory=100_000))
    for i in range(1000):  # warm the allocator and the caches
        hub.disconnect(subscribed(hub, f"warm{i}"))
    tr.sent.clear()
    gc.collect()
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        for i in range(10_000):
            hub.disconnect(subscribed(hub, f"VEHICLE-{i:06d}"))
            tr.sent.clear()
        gc.collect()
        per = (tracemalloc.get_traced_memory()[0] - base) / 10_000
    finally:
        tracemalloc.stop()
    assert len(hub.node_ids) == 11_000
    assert per < 220, f"{per:.0f} bytes per remembered whoami"  # 285 with a set of ids in use and a larger cache


def test_node_ids_wrap_before_2_32_and_skip_the_ones_in_use() -> None:
    hub, tr, _ = make_hub()
    a = subscribed(hub, "A")  # nodeId 1
    hub._next_node_id = 0xFFFFFFFF
    b = subscribed(hub, "B")
    c = subscribed(hub, "C")
    ids = [x.vehicle.node_id for x in (a, b, c) if x.vehicle]
    assert ids == [1, 0xFFFFFFFF, 2]


def test_the_forwarded_update_of_a_vehicle_is_well_formed_after_all_this() -> None:
    hub, tr, _ = make_hub()
    c = subscribed(hub)
    hub.on_message(c, status_frame("XC90", 0))
    hub.tick()
    (_, msg) = tr.sent[-1]
    assert isinstance(msg, bytes)
    envs = list(iter_frames(msg))
    assert [e.data_type for e in envs] == [ID_TU, ID_STATUS]

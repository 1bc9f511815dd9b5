"""String fields whose bytes are not UTF-8 (issue 12, item 5): one documented error on every decode path.

libcluon copies a string's bytes as they are; a Python ``str`` must be text.  The wire layer refuses such a
payload with FrameError (PayloadError, its subclass carrying the Envelope, where the Envelope decoded first),
never hands out ``bytes`` where ``str`` is declared, and stays libcluon's byte for byte for valid text.
"""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odvd import FrameError, PayloadError, decode_frame, default_message_set, frame_payload, typed
from odvd.rec import read_recording
from odvd.session import group_address
from odvd.types.cic import Subscribe, VehicleStatus
from odvd.varint import uvarint

ms = default_message_set()
#: the frame of the issue: a cic.Subscribe whose whoami is b"A\xffB"
ISSUE_FRAME = bytes.fromhex("0da41e000008d07312050a0341ff421a04080210002204080010002a04080210003000")
BAD_TEXTS = [
    b"A\xffB",  # a byte that is never UTF-8
    b"\xc3",  # a sequence cut short
    b"\xc0\xaf",  # an overlong encoding of "/"
    b"\xed\xa0\x80",  # a surrogate (CESU-8)
    b"\xf4\x90\x80\x80",  # above U+10FFFF
    b"ok\x80",  # a continuation byte alone
]


def _string_field(fid: int, raw: bytes) -> bytes:
    return uvarint((fid << 3) | 2) + uvarint(len(raw)) + raw


def _frame(message: str, payload: bytes) -> bytes:
    return frame_payload(ms.id_of(message), payload, sender_stamp=1)


def test_the_issue_frame_raises_the_documented_error_on_every_path() -> None:
    env = decode_frame(ISSUE_FRAME)  # the Envelope itself is fine
    assert env.data_type == ms.id_of("cic.Subscribe") and env.payload == b"\n\x03A\xffB"
    with pytest.raises(PayloadError, match="whoami of cic.Subscribe is not UTF-8") as info:
        ms.decode_frame(ISSUE_FRAME)
    assert info.value.envelope == env
    with pytest.raises(PayloadError, match="not UTF-8") as info:
        ms.unpack(env)
    assert info.value.envelope is env
    with pytest.raises(FrameError, match="not UTF-8"):
        ms.decode("cic.Subscribe", env.payload)
    with pytest.raises(FrameError, match="not UTF-8"):
        typed.decode(ms, Subscribe, env.payload)
    with pytest.raises(FrameError, match="not UTF-8"):
        typed.unpack(ms, Subscribe, env)
    # the first-wins decoder (taken when a field repeats): the same error
    with pytest.raises(FrameError, match="not UTF-8"):
        ms.decode("cic.Subscribe", env.payload + _string_field(1, b"B"))


@pytest.mark.parametrize("raw", BAD_TEXTS, ids=repr)
@pytest.mark.parametrize(
    "message, fid",
    [("cic.VehicleStatus", 1), ("cic.TrafficUpdate", 6), ("opendlv.system.LogMessage", 2), ("cic.LinkStatus", 13)],
)
def test_every_string_field_refuses_bad_text_on_both_decoders(message: str, fid: int, raw: bytes) -> None:
    good = ms.encode(ms.new(message))
    for payload in (
        _string_field(fid, raw),  # alone: protobuf's parser
        good + _string_field(fid, raw),  # a repeat (first wins): libcluon's rules; the bad text still refuses
        _string_field(fid, raw) + good,
    ):
        with pytest.raises(FrameError, match="not UTF-8"):
            ms.decode(message, payload)
        with pytest.raises(PayloadError):
            ms.decode_frame(_frame(message, payload))


def test_a_nested_status_with_bad_text_refuses_the_neighbour_state() -> None:
    status = ms.encode(ms.new("cic.VehicleStatus", whoami="XC90"))
    bad = status.replace(b"XC90", b"XC\xff0")
    ns = ms.encode_fields("cic.NeighbourState", status=bad, nodeId=2)
    with pytest.raises(FrameError, match="whoami of cic.VehicleStatus is not UTF-8"):
        ms.decode("cic.NeighbourState", ns)
    with pytest.raises(PayloadError):
        ms.decode_frame(_frame("cic.NeighbourState", ns))
    ok = ms.decode("cic.NeighbourState", ms.encode_fields("cic.NeighbourState", status=status, nodeId=2))
    assert ok.status.whoami == "XC90"


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=12), st.booleans())
def test_decoding_accepts_exactly_the_utf8_texts(raw: bytes, repeat: bool) -> None:
    """Protobuf's parser and the first-wins decoder (``repeat``) draw the same line: Python's UTF-8."""
    payload = _string_field(1, raw) + (_string_field(1, b"x") if repeat else b"")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        with pytest.raises(FrameError):
            ms.decode("cic.VehicleStatus", payload)
        with pytest.raises(PayloadError):
            ms.decode_frame(_frame("cic.VehicleStatus", payload))
        return
    msg = ms.decode("cic.VehicleStatus", payload)
    assert type(msg.whoami) is str and msg.whoami == text
    env, framed = ms.decode_frame(_frame("cic.VehicleStatus", payload))
    assert framed is not None and framed.whoami == text


@pytest.mark.parametrize("text", ["Åsa", "北京", "🚗 truck", "e\u0301", ""])
def test_valid_text_is_libcluons_bytes_on_both_encoders(text: str) -> None:
    """UTF-8 text: the bytes are the string's UTF-8 with a length prefix, from protobuf's serializer (every field
    set) and from the compiled encoder alike, and decode back to the same text."""
    full = typed.new(ms, VehicleStatus, whoami=text, latitude=1.0)
    fast = ms.encode(typed.as_message(full))
    partial = ms.cls("cic.VehicleStatus")(whoami=text)  # not every field set: the compiled encoder
    slow = ms.encode(partial)
    want = _string_field(1, text.encode("utf-8"))
    assert fast.startswith(want) and slow.startswith(want)
    assert typed.decode(ms, VehicleStatus, fast).whoami == text == ms.decode("cic.VehicleStatus", slow).whoami


# --- the tools ---------------------------------------------------------------------------------------
def _rec_with_the_issue_frame(path: Path) -> None:
    good = ms.frame(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=1.5), sender_stamp=1)
    path.write_bytes(good + ISSUE_FRAME + good)


def test_dump_prints_a_counted_line_for_the_bad_envelope_and_goes_on(cic: list[str], tmp_path: Path) -> None:
    rec = tmp_path / "bad.rec"
    _rec_with_the_issue_frame(rec)
    r = subprocess.run([*cic, "od4", "dump", str(rec)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    docs = [json.loads(line) for line in r.stdout.splitlines()]
    assert [d["type"] for d in docs] == [
        "opendlv.proxy.GroundSpeedReading",
        "cic.Subscribe",
        "opendlv.proxy.GroundSpeedReading",
    ]
    assert docs[1]["message"] is None and docs[1]["payload"] == "0a0341ff42"
    assert "whoami of cic.Subscribe is not UTF-8" in docs[1]["error"]
    assert docs[2]["message"] == {"groundSpeed": 1.5}
    assert "undecodable payload #1: cic.Subscribe (7400)" in r.stderr
    assert "1 envelope(s) with an undecodable payload" in r.stderr


def test_rec2csv_leaves_the_bad_envelope_out_counted(cic: list[str], tmp_path: Path) -> None:
    rec = tmp_path / "bad.rec"
    _rec_with_the_issue_frame(rec)
    out = tmp_path / "csv"
    r = subprocess.run(
        [*cic, "od4", "rec2csv", str(rec), "--out", str(out)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert {p.name for p in out.iterdir()} == {"opendlv.proxy.GroundSpeedReading-1.csv"}
    assert len((out / "opendlv.proxy.GroundSpeedReading-1.csv").read_text().splitlines()) == 3  # header + 2 rows
    assert "undecodable payload #1: cic.Subscribe (7400)" in r.stderr and "1 envelope(s)" in r.stderr


def test_live_dump_and_record_go_on_after_the_bad_envelope(cic: list[str], tmp_path: Path) -> None:
    cid = 116
    out = tmp_path / "live.rec"
    dump = subprocess.Popen(
        [*cic, "od4", "dump", f"--cid={cid}", "--mcast-if", "127.0.0.1", "--count", "3", "--timeout", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    rec = subprocess.Popen(
        [*cic, "od4", "record", f"--cid={cid}", "--mcast-if", "127.0.0.1", "-o", str(out), "--count", "3"]
        + ["--timeout", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(1.5)  # both join the group
    good = ms.frame(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=2.5), sender_stamp=4)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # as tests/odvd/test_session.py: out on loopback only
    try:
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        for frame in (good, ISSUE_FRAME, good):
            s.sendto(frame, (group_address(cid), 12175))
            time.sleep(0.05)
    finally:
        s.close()
    o, e = dump.communicate(timeout=30)
    ro, re_ = rec.communicate(timeout=30)
    assert dump.returncode == 0 and rec.returncode == 0, (e, re_)
    assert "Traceback" not in e + re_
    docs = [json.loads(line) for line in o.splitlines()]
    assert [d["type"] for d in docs] == [
        "opendlv.proxy.GroundSpeedReading",
        "cic.Subscribe",
        "opendlv.proxy.GroundSpeedReading",
    ]
    assert "not UTF-8" in docs[1]["error"] and "undecodable payload #1" in e
    # the recorder keeps the envelope as it came: a recording is evidence
    got = list(read_recording(out))
    assert [g.data_type for g in got] == [1046, 7400, 1046] and got[1].payload == b"\n\x03A\xffB"

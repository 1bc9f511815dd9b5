"""`cic od4` commands as a user runs them: real processes, real multicast on 127.0.0.1 (CIDs 110-119)."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

from odvd import TimeStamp, default_message_set
from odvd.rec import RecordingWriter, read_recording

ms = default_message_set()
LO = ["--mcast-if", "127.0.0.1"]


def _spawn(cic: list[str], *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([*cic, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _send(cic: list[str], cid: int, type_: str, fields: dict[str, object], stamp: int = 0) -> None:
    subprocess.run(
        [*cic, "od4", "send", f"--cid={cid}", *LO, "--type", type_, "--json", json.dumps(fields), "--id", str(stamp)],
        check=True,
        capture_output=True,
        timeout=30,
    )


def test_send_is_seen_by_dump(cic: list[str]) -> None:
    dump = _spawn(cic, "od4", "dump", "--cid", "110", *LO, "--count", "2", "--timeout", "20")
    time.sleep(1.0)  # let the dump join the group
    _send(cic, 110, "opendlv.proxy.GeodeticWgs84Reading", {"latitude": 57.7, "longitude": 11.9}, stamp=3)
    _send(cic, 110, "cic.ControllerState", {"pathPosition": -12.5, "platoonRank": 1, "reason": "ok"}, stamp=5)
    out, err = dump.communicate(timeout=30)
    assert dump.returncode == 0, err
    docs = [json.loads(line) for line in out.splitlines()]
    assert [(d["type"], d["senderStamp"]) for d in docs] == [
        ("opendlv.proxy.GeodeticWgs84Reading", 3),
        ("cic.ControllerState", 5),
    ]
    assert docs[0]["message"] == {"latitude": 57.7, "longitude": 11.9}
    assert docs[1]["message"]["platoonRank"] == 1 and docs[1]["message"]["reason"] == "ok"
    assert docs[0]["dataType"] == 19 and docs[0]["received"] >= docs[0]["sent"] > 1.7e9


def test_send_rejects_bad_json_and_unknown_fields(cic: list[str]) -> None:
    for payload in ("{not json", '{"nosuchfield": 1}'):
        r = subprocess.run(
            [*cic, "od4", "send", "--cid=111", *LO, "--type", "opendlv.proxy.GroundSpeedReading", "--json", payload],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert r.returncode == 1
        assert "cic od4 send" in r.stderr
    r = subprocess.run([*cic, "od4", "send", "--cid=111", *LO, "--type", "no.Such"], capture_output=True, text=True)
    assert r.returncode == 1 and "no.Such" in r.stderr


def test_record_then_replay_in_sample_time_order(cic: list[str], tmp_path: Path) -> None:
    src = tmp_path / "src.rec"
    samples = [3.0, 1.0, 2.0]
    with RecordingWriter(src) as w:
        for i, s in enumerate(samples):
            env = ms.envelope(
                ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=float(i)),
                sender_stamp=i,
                sample=TimeStamp.from_float(1_700_000_000 + s * 0.1),
            )
            w.write(env)
    out = tmp_path / "out.rec"
    rec = _spawn(cic, "od4", "record", "--cid=112", *LO, "-o", str(out), "--count", "3", "--timeout", "20")
    time.sleep(1.0)
    t0 = time.monotonic()
    r = subprocess.run([*cic, "od4", "replay", str(src), "--cid=112", *LO], capture_output=True, text=True, timeout=30)
    replay_time = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    rec.communicate(timeout=30)
    got = list(read_recording(out))
    assert [e.sender_stamp for e in got] == [1, 2, 0]  # sample-time order
    assert all(not e.received.is_zero() for e in got)
    assert replay_time >= 0.2  # real-time spacing: 0.1 s + 0.1 s between the three samples
    # --nodelay sends the same order as fast as it can
    out2 = tmp_path / "out2.rec"
    rec = _spawn(cic, "od4", "record", "--cid=113", *LO, "-o", str(out2), "--count", "3", "--timeout", "20")
    time.sleep(1.0)
    subprocess.run(
        [*cic, "od4", "replay", str(src), "--cid=113", *LO, "--nodelay"], check=True, timeout=30, capture_output=True
    )
    rec.communicate(timeout=30)
    assert [e.sender_stamp for e in read_recording(out2)] == [1, 2, 0]


def test_record_stops_cleanly_on_sigterm(cic: list[str], tmp_path: Path) -> None:
    out = tmp_path / "x.rec"
    rec = _spawn(cic, "od4", "record", "--cid=114", *LO, "-o", str(out))
    time.sleep(1.0)
    _send(cic, 114, "opendlv.proxy.GroundSpeedReading", {"groundSpeed": 2.5})
    time.sleep(0.3)
    rec.send_signal(signal.SIGTERM)
    _, err = rec.communicate(timeout=20)
    assert rec.returncode == 0, err
    assert [ms.unpack(e).groundSpeed for e in read_recording(out)] == [2.5]


def test_flags_accept_both_forms_and_odvd_option(cic: list[str], tmp_path: Path) -> None:
    spec = tmp_path / "extra.odvd"
    spec.write_text("message lab.Thing [id = 9001] { float x [id = 1]; string note [id = 2]; }\n")
    dump = _spawn(
        cic,
        "od4",
        "dump",
        "--cid",
        "115",
        "--mcast_if=127.0.0.1",
        "--odvd",
        str(spec),
        "--count",
        "1",
        "--timeout",
        "20",
    )
    time.sleep(1.0)
    subprocess.run(
        [
            *cic,
            "od4",
            "send",
            "--cid=115",
            *LO,
            "--odvd",
            str(spec),
            "--type",
            "lab.Thing",
            "--json",
            '{"x": 1.5, "note": "n"}',
        ],
        check=True,
        capture_output=True,
        timeout=30,
    )
    out, err = dump.communicate(timeout=30)
    assert json.loads(out.splitlines()[0])["message"] == {"x": 1.5, "note": "n"}, err

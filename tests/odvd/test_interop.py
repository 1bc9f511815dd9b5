"""Interop with real libcluon through pycluon: live sessions both ways, and libcluon's tools on our .rec files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from odvd import DEFAULT_ODVD_FILES, Envelope, TimeStamp, decode_frame, default_message_set, encode_frame, iter_frames
from odvd.rec import RecordingWriter, read_recording, to_csv_tables
from tests.support.netns import netns_available, run_in_netns

ms = default_message_set()
PEER = Path(__file__).resolve().parents[1] / "support" / "interop_peer.py"
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def live_exchange() -> dict[str, list[dict[str, object]]]:
    ok, why = netns_available()
    if not ok:
        pytest.fail(f"interop tests need a private network namespace for pycluon's multicast: {why}")
    # pycluon's importer runs protoc, which the protoc wheel installs beside this interpreter.
    env = {"TZ": "UTC", "PYTHONPATH": str(REPO), "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    r = run_in_netns([sys.executable, str(PEER), "111"], env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def test_libcluon_receives_our_frames_unchanged(live_exchange: dict[str, list[dict[str, object]]]) -> None:
    got = {(m["dataType"], m["senderStamp"]): m for m in live_exchange["from_ours"]}
    sent = live_exchange["sent_by_ours"]
    assert len(got) == len(sent) == 3
    for s in sent:
        r = got[(s["dataType"], s["senderStamp"])]
        assert r["payload"] == s["payload"]
        assert abs(float(r["sent"]) - float(s["sent"])) < 1e-6  # type: ignore[arg-type]
        assert abs(float(r["sample"]) - float(s["sample"])) < 1e-6  # type: ignore[arg-type]
    # libcluon's generated protobuf classes decode our payloads to the values we sent.
    by_type = {
        m["dataType"]: d for m, d in zip(live_exchange["from_ours"], live_exchange["decoded_by_ref"], strict=True)
    }
    assert by_type[19] == {"latitude": 57.7, "longitude": 11.9}
    assert by_type[7402]["whoami"] == "XC90" and by_type[7402]["localSequence"] == 42
    assert by_type[7402]["localTimestamp"] == -5 and by_type[7402]["inputsStale"] is True
    assert by_type[1040] == {"state": -300}


def test_we_decode_libcluon_frames(live_exchange: dict[str, list[dict[str, object]]]) -> None:
    got = {m["dataType"]: m for m in live_exchange["from_ref"]}
    assert set(got) == {19, 7402, 1103}
    assert got[19]["message"] == {"latitude": 1.25, "longitude": -2.5}
    assert got[19]["senderStamp"] == 7
    assert got[7402]["message"]["whoami"] == "FH16"  # type: ignore[index]
    assert got[7402]["message"]["localSequence"] == 9  # type: ignore[index]
    # pycluon's protobuf leaves out the unset level: we read LogMessage's ODVD default, 6.
    assert got[1103]["message"] == {"level": 6, "description": "hello"}
    assert got[19]["sent"] == pytest.approx(1704067201.25)
    assert got[19]["sample"] == pytest.approx(1704067200.5)


def _recording(tmp_path: Path) -> tuple[Path, list[Envelope]]:
    envs = []
    samples = [5, 1, 3, 3, 2, 4]  # out of order on purpose: replay and rec2csv go by sample time
    msgs = [
        ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=57.123456789012, longitude=-1e-7),
        ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=12.3456789),
        ms.new("opendlv.system.LogMessage", level=3, description="hello; world\nx"),
        ms.new("opendlv.proxy.SwitchStateReading", state=-5),
        ms.new("cic.NeighbourState", status={"whoami": "XC90", "latitude": 1.5, "localSequence": 7}, nodeId=2),
        ms.new("cic.VehicleStatus", whoami="S90", heading=3.14159, localTimestamp=-12345678901234, inputsStale=True),
    ]
    for i, (msg, s) in enumerate(zip(msgs, samples, strict=True)):
        env = ms.envelope(
            msg, sender_stamp=i % 3, sent=TimeStamp(1704067200 + i, 123456), sample=TimeStamp(1704067300 + s, 5)
        )
        env.received = TimeStamp(1704067400 + i, 7)
        envs.append(env)
    path = tmp_path / "t.rec"
    with RecordingWriter(path) as w:
        for e in envs:
            w.write(e)
    return path, envs


def test_recording_is_frames_back_to_back(tmp_path: Path) -> None:
    path, envs = _recording(tmp_path)
    data = path.read_bytes()
    assert data == b"".join(encode_frame(e) for e in envs)
    assert list(read_recording(path)) == envs
    assert list(iter_frames(data)) == envs


def test_cluon_rec2csv_reads_our_recording_as_we_do(tmp_path: Path, pycluon_bin: Path) -> None:
    path, envs = _recording(tmp_path)
    ours = to_csv_tables(read_recording(path), ms)
    theirs: dict[str, str] = {}
    for odvd in DEFAULT_ODVD_FILES:
        out = tmp_path / odvd.stem
        out.mkdir()
        subprocess.run(
            [str(pycluon_bin / "cluon-rec2csv"), f"--rec={path}", f"--odvd={odvd}"],
            cwd=out,
            check=True,
            capture_output=True,
        )
        theirs.update({p.name: p.read_text() for p in out.glob("*.csv")})
    assert sorted(theirs) == sorted(ours)
    for name in ours:
        assert ours[name] == theirs[name], name


def test_cluon_replay_re_encodes_our_frames_byte_for_byte(tmp_path: Path, pycluon_bin: Path) -> None:
    path, envs = _recording(tmp_path)
    r = subprocess.run(
        [str(pycluon_bin / "cluon-replay"), "--stdout", "--nodelay", str(path)],
        capture_output=True,
        timeout=60,
        check=True,
    )
    out = list(iter_frames(r.stdout))
    assert [e.data_type for e in out[:2]] == [10, 10]  # cluon-replay starts with two PlayerStatus ...
    replayed = [e for e in out if e.data_type != 10]  # ... and sends more of them as it goes
    expected = sorted(envs, key=lambda e: e.sample.to_micros())
    assert b"".join(encode_frame(e) for e in replayed) == b"".join(encode_frame(e) for e in expected)


def test_cic_od4_rec2csv_and_dump_of_a_file(tmp_path: Path, cic: list[str]) -> None:
    path, envs = _recording(tmp_path)
    out = tmp_path / "csv"
    subprocess.run([*cic, "od4", "rec2csv", str(path), "--out", str(out)], check=True, capture_output=True)
    assert {p.name for p in out.iterdir()} == set(to_csv_tables(envs, ms))
    r = subprocess.run([*cic, "od4", "dump", str(path)], check=True, capture_output=True, text=True)
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert [d["type"] for d in lines] == [ms.name_of(e.data_type) for e in envs]
    assert lines[0]["message"] == {"latitude": 57.123456789012, "longitude": -1e-7}
    assert lines[4]["message"]["status"]["whoami"] == "XC90"
    assert lines[0]["sampleTimeStamp"] == pytest.approx(envs[0].sample.to_float())


def test_reading_a_cut_recording(tmp_path: Path) -> None:
    path, envs = _recording(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[:-4])
    assert list(read_recording(path, strict=False)) == envs[:-1]
    with pytest.raises(Exception, match="at byte"):
        list(read_recording(path))
    assert decode_frame(data) == envs[0]

"""``cic report`` on what libcluon's own recorder wrote of a live OD4 LAN.

Inside a private network namespace, ``cluon-OD4toStdout --cid=N > F.rec`` (pycluon's bundled binary: real
libcluon) records each vehicle's OD4 session while ``cic od4 replay`` puts that vehicle's recording of a
simulated crossing on it; ``cic report`` of libcluon's files must give the source recordings' metrics.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from odvd import TimeStamp, encode_frame
from odvd.rec import read_recording
from tests.support.netns import run_in_netns
from tests.support.recordings import INTERSECTION_FILE, SCENARIO, write_fleet
from tests.support.require import require_netns

REPO = Path(__file__).resolve().parents[3]
DRIVER = REPO / "tests" / "support" / "cluon_lan.py"
PROBE_STAMP = 99  # the driver's LogMessages that check the recorder is up before the replay
CIDS = [121, 122, 123]


@pytest.fixture(scope="module")
def cluon_recorded(tmp_path_factory: pytest.TempPathFactory, pycluon_bin: Path) -> tuple[Path, Path, dict]:
    require_netns()
    tmp = tmp_path_factory.mktemp("cluon")
    src = tmp / "source"
    files = write_fleet(src)
    pairs = [f"{cid}={f}" for cid, f in zip(CIDS, files, strict=True)]
    env = {"TZ": "UTC", "PYTHONPATH": str(REPO)}
    r = run_in_netns([sys.executable, str(DRIVER), str(pycluon_bin), str(tmp / "lan"), *pairs], env=env, cwd=str(REPO))
    assert r.returncode == 0, r.stderr
    return src, tmp / "lan", json.loads(r.stdout.strip().splitlines()[-1])


def test_cluon_od4tostdout_writes_our_format_with_received_filled_in(cluon_recorded: tuple[Path, Path, dict]) -> None:
    """The format is ours (OD4 frames back to back, no header, no index); the one difference is content:
    libcluon's recorder sets ``received`` (its receive time) and re-encodes each Envelope, payload unchanged."""
    src, lan, info = cluon_recorded
    for cid, vs in zip(CIDS, SCENARIO.vehicles, strict=True):
        theirs_file = Path(info[str(cid)]["recording"])
        assert theirs_file.parent == lan
        theirs = list(read_recording(theirs_file))  # strict: every byte is a whole frame
        ours = list(read_recording(src / f"{vs.whoami}.rec"))
        probes = [e for e in theirs if e.sender_stamp == PROBE_STAMP]
        replayed = [e for e in theirs if e.sender_stamp != PROBE_STAMP]
        assert len(probes) == info[str(cid)]["probes"] >= 1
        assert len(replayed) == len(ours), f"CID {cid}: lost datagrams"
        assert all(o.received.is_zero() for o in ours)
        assert all(not e.received.is_zero() for e in theirs)  # the one field libcluon fills in
        assert theirs_file.stat().st_size == sum(len(encode_frame(e)) for e in theirs)
        for o, t in zip(ours, replayed, strict=True):
            t.received = TimeStamp(0, 0)
            assert encode_frame(t) == encode_frame(o)  # byte for byte, once `received` is set back to 0


def test_cic_report_of_libcluons_recordings_gives_the_sources_metrics(
    cluon_recorded: tuple[Path, Path, dict], tmp_path: Path, cic: list[str]
) -> None:
    src, lan, info = cluon_recorded
    probes = {vs.whoami: info[str(cid)]["probes"] for cid, vs in zip(CIDS, SCENARIO.vehicles, strict=True)}
    got = {}
    for name, folder in (("source", src), ("cluon", lan)):
        out = tmp_path / name
        r = subprocess.run(
            [*cic, "report", str(folder), "--intersection", str(INTERSECTION_FILE), "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=REPO,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
        assert r.returncode == 0, r.stderr
        got[name] = json.loads((out / "metrics.json").read_text())
    ours, theirs = got["source"], got["cluon"]
    # the vehicles told apart by what they relayed, not by the file names (CID-121-recording-...)
    assert list(theirs["vehicles"]) == list(ours["vehicles"]) == ["FH16", "XC90", "S90"]
    for who, v in theirs["vehicles"].items():
        o = ours["vehicles"][who]
        assert v["recording"].startswith("CID-") and o["recording"] == f"{who}.rec"
        assert v["found"]["whoami"] == "neighbour states"
        assert v["envelopes"] == o["envelopes"] + probes[who]
        for key in set(v) - {"recording", "envelopes"}:
            assert v[key] == o[key], (who, key)
    for key in set(ours) - {"recordings", "vehicles"}:
        assert theirs[key] == ours[key], key
    assert ours["crossing_order"] == ["FH16", "XC90", "S90"] and ours["ca_conflicts"] == 0
    assert ours["comm"]["state_rtt_ms_measured"] is not None and ours["settled_before_ca"] is not None

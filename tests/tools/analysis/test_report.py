"""``cic report`` on recordings of a simulated crossing: it tells each recording's vehicle from the recordings
alone, gives the metrics the known scenario gives, agrees with ``cic demo``'s analysis, and turns bad input
into a message and exit code 2."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from odvd.rec import RecordingWriter, read_recording
from services.common import lan
from tests.support.recordings import (
    DEMO_ONLY,
    INTERSECTION_FILE,
    MS,
    SCENARIO,
    SCENARIO_FILE,
    differences_from_demo,
    rewrite_recording,
    rtt_ms,
    simulated_run,
    write_fleet,
)
from tools.analysis.metrics import compute_metrics
from tools.analysis.recordings import Track, crossing_metrics, load_track
from tools.analysis.report import DEFAULT_LENGTH_M, identify, main, report
from tools.demo.plan import plan_demo
from tools.demo.report import analyse

#: what vehicle-view names recordings: nothing in the name says which vehicle it is
VEHICLE_VIEW = [f"CID-{111 + i}-recording-2026-01-01_12000{i}.rec" for i in range(3)]
WHERE = {"FH16": "south_north", "XC90": "west_east", "S90": "north_south"}


def _known_metrics(files: list[Path]) -> dict[str, object]:
    """The metrics of these recordings when the scenario says which vehicle each is (the truth)."""
    tracks = []
    for f, vs in zip(files, SCENARIO.vehicles, strict=True):
        project = lambda la, lo, pn=vs.path: SCENARIO.intersection.path_position(pn, la, lo)  # noqa: E731
        tracks.append(load_track(f, vs.whoami, project, controller_id=lan.CONTROLLER))
    return crossing_metrics(SCENARIO, tracks).metrics


def test_without_a_scenario_the_recordings_tell_each_vehicle(tmp_path: Path) -> None:
    """Named as vehicle-view names them, with no path in ControllerState: the whoami from the statuses the
    other vehicles' recordings relay, the path nearest the GNSS track, the length and automation as published."""
    files = write_fleet(tmp_path / "run", names=VEHICLE_VIEW, controller_path=False)
    got = report([tmp_path / "run"], INTERSECTION_FILE, tmp_path / "report")
    assert list(got["vehicles"]) == ["FH16", "XC90", "S90"]  # closest to the centre first, as the scenario lists
    for vs, f in zip(SCENARIO.vehicles, files, strict=True):
        v = got["vehicles"][vs.whoami]
        assert v["recording"] == f.name
        assert (v["path"], v["length"], v["human"]) == (WHERE[vs.whoami], vs.length, vs.human)
        assert v["found"] == {
            "whoami": "neighbour states",
            "path": "nearest path",
            "length": "neighbour states",
            "human": "neighbour states",
        }
        assert v["path_distance_m"] < 0.01
        assert v["stopped"] is None and v["undecodable"] == 0
    want = _known_metrics(files)
    assert {k: got[k] for k in want} == want
    # and what the simulator itself says of the run the recordings were made from
    sim = compute_metrics(simulated_run())[0]
    assert got["crossing_order"] == sim["crossing_order"] == ["FH16", "XC90", "S90"]
    assert got["ca_conflicts"] == sim["ca_conflicts"] == 0
    assert got["first_ca_entry_s"] == pytest.approx(sim["first_ca_entry_s"], abs=0.11)
    # the state RTT the vehicles published, and the figures
    xc90 = [rtt_ms(1, 0.05 * k) for k in range(int(35.0 / 0.05) + 1)]
    assert got["vehicles"]["XC90"]["state_rtt_ms"]["max"] == pytest.approx(max(xc90), abs=0.01)
    assert got["vehicles"]["XC90"]["update_rate_hz"] == pytest.approx(20.0, abs=0.01)
    assert got["plots"] == ["timeseries.png", "phase_plane.png", "state_rtt.png", "ca_occupancy.png"]
    for p in got["plots"]:
        assert (tmp_path / "report" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "report" / "metrics.json").read_text()) == json.loads(json.dumps(got))


def test_the_controllers_path_and_the_file_name_when_nothing_else_tells(tmp_path: Path) -> None:
    """One vehicle's recording alone: no other recording relays its status, so the file name is its whoami
    and the length is the default; its controller names the path."""
    (f,) = write_fleet(tmp_path / "all")[1:2]
    got = report([f], INTERSECTION_FILE, tmp_path / "report", plots=False)
    v = got["vehicles"]["XC90"]
    assert v["found"] == {"whoami": "file name", "path": "controller", "length": "default", "human": "default"}
    assert (v["path"], v["length"], v["human"]) == ("west_east", DEFAULT_LENGTH_M, False)
    assert got["crossing_order"] == ["XC90"] and got["ca_conflicts"] == 0


def test_cic_report_gives_the_demos_metrics_for_the_demos_recordings(tmp_path: Path, cic: list[str]) -> None:
    """One code path: ``cic demo``'s analysis of a run folder and ``cic report`` of the same folder (no scenario)."""
    run = tmp_path / "run"
    write_fleet(run)
    plan = plan_demo(SCENARIO, SCENARIO_FILE, run, cid_base=211, time_scale=1.0, port=0)
    demo = analyse(SCENARIO, plan, wall_s=1.0)
    assert json.loads((run / "metrics.json").read_text()) == json.loads(json.dumps(demo))
    out = tmp_path / "report"
    r = subprocess.run(
        [*cic, "report", str(run), "--intersection", str(INTERSECTION_FILE), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "XC90: XC90.rec, path west_east, 4.6 m (whoami: neighbour states" in r.stdout
    got = json.loads((out / "metrics.json").read_text())
    assert differences_from_demo(got, demo) == []
    assert got["scenario"] is None and demo["scenario"] == SCENARIO.name
    assert set(demo) - set(got) == DEMO_ONLY
    for who, v in got["vehicles"].items():
        assert demo["vehicles"][who]["found"]["path"] == "scenario" and v["found"]["path"] == "controller"
        assert demo["vehicles"][who]["cid"] == next(p.cid for p in plan.vehicles if p.whoami == who)
    assert got["ca_occupancy"] == demo["ca_occupancy"] and demo["ca_conflicts"] == 0  # not vacuous


def _bad(tmp_path: Path, capsys: pytest.CaptureFixture[str], *inputs: Path | str, **kw: str) -> str:
    argv = [str(x) for x in inputs] + ["--intersection", kw.get("intersection", str(INTERSECTION_FILE))]
    argv += ["--out", str(tmp_path / "out"), "--no-plots"]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("cic report: ") and "Traceback" not in err
    return err


def test_bad_input_is_a_message_and_exit_code_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    files = write_fleet(run)
    text = tmp_path / "notes.rec"
    text.write_text("these are notes, not a recording\n")
    assert "notes.rec: not an OD4 recording" in _bad(tmp_path, capsys, text)
    empty = tmp_path / "empty.rec"
    empty.write_bytes(b"")
    assert "empty.rec: empty" in _bad(tmp_path, capsys, empty)
    (tmp_path / "nothing").mkdir()
    assert "no *.rec recordings in this folder" in _bad(tmp_path, capsys, tmp_path / "nothing")
    assert "no such file or folder" in _bad(tmp_path, capsys, tmp_path / "missing.rec")
    assert "missing.yaml" in _bad(tmp_path, capsys, run, intersection=str(tmp_path / "missing.yaml"))
    # a recording with no GNSS fix: only the link's status
    no_gnss = tmp_path / "no_gnss.rec"
    with RecordingWriter(no_gnss) as w:
        w.write(MS.envelope(MS.new("cic.LinkStatus", stateRtt=30.0), sender_stamp=lan.COMM_5G))
    err = _bad(tmp_path, capsys, no_gnss)
    assert "no_gnss.rec: no GNSS fix" in err and "cic.LinkStatus x1" in err
    # the controller drove a path the intersection does not have
    odd = tmp_path / "odd" / "XC90.rec"
    odd.parent.mkdir()
    envs = list(read_recording(files[1]))
    with RecordingWriter(odd) as w:
        for e in envs:
            if e.data_type == MS.id_of("cic.ControllerState"):
                msg = MS.unpack(e)
                msg.path = "east_west_ramp"
                e = MS.envelope(msg, sender_stamp=e.sender_stamp, sent=e.sent, sample=e.sample)
            w.write(e)
    err = _bad(tmp_path, capsys, odd)
    assert "drove path 'east_west_ramp'" in err and "south_north" in err
    # a recording made somewhere else: 1 km north of every path
    far = tmp_path / "far" / "XC90.rec"
    far.parent.mkdir()
    with RecordingWriter(far) as w:
        for e in envs:
            if e.data_type == MS.id_of("opendlv.proxy.GeodeticWgs84Reading"):
                msg = MS.unpack(e)
                msg.latitude += 0.01
                e = MS.envelope(msg, sender_stamp=e.sender_stamp, sent=e.sent, sample=e.sample)
            w.write(e)
    assert "GNSS track is on none of" in _bad(tmp_path, capsys, far)
    # two recordings of one vehicle
    shutil.copy(files[1], tmp_path / "XC90-again.rec")
    err = _bad(tmp_path, capsys, files[1], tmp_path / "XC90-again.rec", files[0])
    assert "more than one recording of the same vehicle" in err


def test_a_cut_off_recording_is_read_up_to_the_cut_and_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files = write_fleet(tmp_path / "run")
    data = files[2].read_bytes()
    files[2].write_bytes(data[:-7])  # S90's recorder was killed mid-write
    assert main([str(tmp_path / "run"), "--intersection", str(INTERSECTION_FILE), "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "S90: S90.rec" in out and "reading stopped early" in out
    got = json.loads((tmp_path / "r" / "metrics.json").read_text())
    s90 = got["vehicles"]["S90"]
    assert "cut-off OD4 frame" in s90["stopped"] and got["vehicles"]["XC90"]["stopped"] is None
    full = sum(1 for _ in read_recording(files[1]))  # the same number of envelopes per vehicle
    assert s90["envelopes"] == full - 1
    assert got["crossing_order"] == ["FH16", "XC90", "S90"]


GNSS = "opendlv.proxy.GeodeticWgs84Reading"


def test_a_fix_that_is_not_a_position_is_left_out_and_counted(tmp_path: Path) -> None:
    """One NaN fix among XC90's many: the report is the one of the recordings without it, but for the count
    that says it was left out; metrics.json is strict JSON (no NaN)."""
    files = write_fleet(tmp_path / "src", controller_path=False)
    bad_k = 120  # a fix in the middle of the crossing

    def nan_fix(name: str, msg: Any, k: int) -> bool:
        if name == GNSS and k == bad_k:
            msg.latitude = float("nan")
        return True

    def no_fix(name: str, msg: Any, k: int) -> bool:
        return not (name == GNSS and k == bad_k)

    got = {}
    for label, edit in (("nan", nan_fix), ("without", no_fix)):
        for f in files:
            rewrite_recording(f, tmp_path / label / f.name, edit if f.stem == "XC90" else lambda *_: True)
        report([tmp_path / label], INTERSECTION_FILE, tmp_path / f"report-{label}", plots=False)
        text = (tmp_path / f"report-{label}" / "metrics.json").read_text()
        got[label] = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in metrics.json"))
    nan, without = got["nan"], got["without"]
    assert nan["vehicles"]["XC90"]["dropped_fixes"] == 1 and without["vehicles"]["XC90"]["dropped_fixes"] == 0
    assert nan["vehicles"]["XC90"]["positions"] == without["vehicles"]["XC90"]["positions"]
    assert nan["vehicles"]["XC90"]["found"]["whoami"] == "neighbour states"
    assert nan["vehicles"]["XC90"]["envelopes"] == without["vehicles"]["XC90"]["envelopes"] + 1
    nan["vehicles"]["XC90"] |= {"dropped_fixes": 0, "envelopes": without["vehicles"]["XC90"]["envelopes"]}
    nan.pop("recordings"), without.pop("recordings")
    assert nan == without
    assert nan["crossing_order"] == ["FH16", "XC90", "S90"]


def test_a_recording_whose_every_fix_is_not_a_position_is_exit_code_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (f,) = write_fleet(tmp_path / "src")[1:2]

    def nan_fixes(name: str, msg: Any, k: int) -> None:
        if name == GNSS:
            msg.latitude = msg.longitude = float("nan")

    rewrite_recording(f, tmp_path / "nan" / f.name, nan_fixes)
    err = _bad(tmp_path, capsys, tmp_path / "nan" / f.name)
    assert "XC90.rec: no valid GNSS fix: all 351 fixes from senderStamp 0 are not a position" in err
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.parametrize(
    ("p", "path", "found"),
    [
        (np.linspace(-150.0, 60.0, 300), "north_south", "nearest path"),  # moving south: p grows on north_south
        (np.linspace(60.0, -150.0, 300), "south_north", "nearest path"),  # the same line, the other way
        (np.linspace(-40.0, -20.0, 300), "north_south", "nearest path"),  # slowly: 20 m in 300 fixes
        (np.full(300, -40.0), "north_south", "nearest path (ambiguous)"),  # standing: no direction of motion
    ],
)
def test_the_path_is_the_one_it_moved_forward_along(p: np.ndarray, path: str, found: str) -> None:
    """Without a controller's path, the controller's own matching along the track in its direction of motion:
    north_south and south_north lie on one line, only the direction tells them apart."""
    lat, lon = SCENARIO.intersection.wgs84_at("north_south", p)
    tr = Track("", pos_t=[float(t) for t in range(len(p))], lat=list(lat), lon=list(lon))
    (rv,) = identify([Path("A.rec")], [tr], SCENARIO.intersection)
    assert (rv.vehicle.path, rv.found["path"]) == (path, found)
    assert rv.path_distance_m is not None and rv.path_distance_m < 0.01


def test_with_a_scenario_the_intersection_is_the_scenarios(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--scenario alone: its intersection, vehicles and law; --intersection besides it must be the same
    intersection (a copy of its file is), or it is exit code 2 naming the difference."""
    run = tmp_path / "run"
    files = write_fleet(run, names=VEHICLE_VIEW[::-1])  # the names do not matter: the statuses tell
    out = tmp_path / "r"
    assert main([str(run), "--scenario", str(SCENARIO_FILE), "--out", str(out), "--no-plots"]) == 0
    got = json.loads((out / "metrics.json").read_text())
    assert got["scenario"] == SCENARIO.name and got["intersection"] == str(INTERSECTION_FILE)
    assert {w: v["found"]["path"] for w, v in got["vehicles"].items()} == dict.fromkeys(WHERE, "scenario")
    want = _known_metrics(files)
    assert {k: got[k] for k in want} == want
    copy = tmp_path / "copy.yaml"
    shutil.copy(INTERSECTION_FILE, copy)
    argv = [str(run), "--scenario", str(SCENARIO_FILE), "--intersection", str(copy), "--out", str(out)]
    assert main([*argv, "--no-plots"]) == 0
    assert json.loads((out / "metrics.json").read_text())["intersection"] == str(copy)
    text = INTERSECTION_FILE.read_text()
    for change, why in (
        (("name: astazero", "name: elsewhere"), "named 'elsewhere', not 'astazero'"),
        (("lon: 12.7800", "lon: 12.7900"), "centred at"),
        (("length: 15.33", "length: 12.0"), "another conflict area"),
        (("[[-400, 0], [400, 0]]", "[[-400, 2], [400, 2]]"), "another path 'west_east'"),
    ):
        other = tmp_path / "other.yaml"
        other.write_text(text.replace(*change))
        err = _bad(tmp_path, capsys, run, "--scenario", str(SCENARIO_FILE), intersection=str(other))
        assert f"--intersection {other} is not the intersection of --scenario {SCENARIO_FILE}" in err
        assert why in err and "leave --intersection out" in err
    with pytest.raises(SystemExit) as exc:  # neither: argparse's usage error
        main([str(run), "--out", str(out)])
    assert exc.value.code == 2 and "--intersection FILE is needed without --scenario" in capsys.readouterr().err

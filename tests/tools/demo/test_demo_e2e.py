"""`cic demo` itself, as a user runs it: Hermes and three vehicles' services as local processes.

In real time at 0 ms and at the paper's measured 70 ms state RTT (35 + 35 ms and 10 ms jitter through the
link emulator); the Ctrl-C test faster (``--time-scale 2``: the whole fleet's clocks warped together).  Checked:
PASS, which is the paper's claim (the crossing order, no overlap in the conflict area, settled before the
first entry, at least r between the vehicles there), every vehicle subscribed at Hermes, the same figures
again, independently, from the recordings, ``cic report`` of the run folder (the same metrics, with no
scenario), what the vehicles measured of the link, and the agreement
with the deployed-code simulation of the same scenario and delays; no child process left behind, also
after a Ctrl-C.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from services.common.scenario import Scenario
from services.controller.law import ROBUST_LAW, LawConfig
from tests.support.recordings import differences_from_demo
from tools.analysis.metrics import agreement, compute_metrics
from tools.analysis.recordings import crossing_metrics, load_track
from tools.sim.deployed import NetworkModel, RunSpec, simulate_deployed
from tools.sim.ideal import simulate

REPO = Path(__file__).resolve().parents[3]
SCENARIO = Scenario.load(REPO / "scenarios" / "astazero.yaml")
# the order the scenario expects: the vehicle closest to the centre first (FH16 -220 m, XC90 -235, S90 -250)
EXPECTED = [v.whoami for v in sorted(SCENARIO.vehicles, key=lambda v: -v.p0)]


def _processes_naming(text: str) -> list[str]:
    """Command lines of live processes that mention ``text`` (every demo child names its output folder)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split(")")[-1].split()[0]
        except OSError:
            continue
        if text in cmd and state != "Z":
            found.append(f"{d.name}: {cmd[:160]}")
    return found


def _demo(out: Path, cid_base: int, *extra: str, time_scale: float = 2.0) -> subprocess.Popen[str]:
    cmd = [
        sys.executable,
        "-m",
        "tools.cli",
        "demo",
        "--out",
        str(out),
        "--port",
        "0",
        "--cid-base",
        str(cid_base),
        "--time-scale",
        f"{time_scale:g}",
        *extra,
    ]
    return subprocess.Popen(
        cmd,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )


def _read_stdout(proc: subprocess.Popen[str]) -> tuple[list[str], threading.Event, threading.Thread]:
    """A thread that collects the demo's stdout lines as they come; the event is set at "vehicles up"."""
    lines: list[str] = []
    up = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if "vehicles up" in line:
                up.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    return lines, up, reader


@pytest.mark.timeout(240)
@pytest.mark.parametrize(("rtt_ms", "cid_base"), [(0.0, 200), (70.0, 207)], ids=["0ms", "70ms"])
def test_the_demo_reaches_the_formation_before_the_conflict_area(tmp_path: Path, rtt_ms: float, cid_base: int) -> None:
    out = tmp_path / "demo"
    t0 = time.monotonic()
    link = ["--uplink-delay-ms", f"{rtt_ms / 2:g}", "--downlink-delay-ms", f"{rtt_ms / 2:g}", "--jitter-ms", "10"]
    # in real time: the simulation it is held to runs every service at its real rate
    proc = _demo(out, cid_base, "--no-monitor", *(link if rtt_ms else []), time_scale=1.0)
    stdout, stderr = proc.communicate(timeout=200)
    wall = time.monotonic() - t0
    print(f"cic demo at {rtt_ms:g} ms: {wall:.1f} s wall time")
    assert proc.returncode == 0, f"exit {proc.returncode}\n{stdout[-3000:]}\n{stderr[-3000:]}"
    assert f"output folder: {out}" in stdout and "PASS" in stdout and "settled before the conflict area" in stdout

    metrics = json.loads((out / "metrics.json").read_text())
    sim_keys = set(compute_metrics(simulate(SCENARIO, duration_s=5.0))[0])
    assert sim_keys <= set(metrics), f"missing {sim_keys - set(metrics)}"
    assert metrics["crossing_order"] == EXPECTED == metrics["expected_order"]
    assert metrics["ca_conflicts"] == 0
    assert metrics["time_scale"] == 1.0
    assert metrics["settled_before_ca"] and metrics["min_gap_at_ca_entry_m"] >= metrics["law"]["r"]
    # what the vehicles measured: Hermes' 20 Hz, and the emulated delay plus the wait for Hermes' tick
    comm = metrics["comm"]
    assert comm["link"]["emulated"] == bool(rtt_ms)
    assert 19.0 <= comm["update_rate_hz_measured"] <= 21.0
    assert rtt_ms <= comm["state_rtt_ms_measured"] <= rtt_ms + 10.0 + 50.0 + 30.0
    assert set(metrics["plots"]) == {"timeseries.png", "phase_plane.png", "state_rtt.png", "ca_occupancy.png"}
    for p in metrics["plots"]:
        assert (out / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # Hermes' log: every vehicle subscribed
    events = [json.loads(line) for line in (out / "hermes.log").read_text().splitlines() if line.strip()]
    assert sorted(e["whoami"] for e in events if e.get("event") == "subscribe") == sorted(EXPECTED)

    # the recordings, analysed here again: the same order, no overlap, positions all along
    tracks = []
    for v in SCENARIO.vehicles:
        project = lambda la, lo, pn=v.path: SCENARIO.intersection.path_position(pn, la, lo)  # noqa: E731
        tr = load_track(out / f"{v.whoami}.rec", v.whoami, project)
        assert len(tr.pos_t) > 100 and tr.by_type.get("cic.NeighbourState", 0) > 100
        tracks.append(tr)
    again = crossing_metrics(SCENARIO, tracks).metrics
    assert again["crossing_order"] == EXPECTED and again["ca_conflicts"] == 0
    occ = sorted(again["ca_occupancy"], key=lambda o: o["enter_s"])
    assert all(a["exit_s"] <= b["enter_s"] for a, b in zip(occ, occ[1:], strict=False))
    assert again["settled_before_ca"]

    # cic report of the run folder, given no scenario: the demo's metrics (one analysis), each recording's
    # vehicle told from the recordings (the statuses the others relayed), the law's defaults but for the
    # demo's robust overrides, which no recording holds
    rep = tmp_path / "report"
    inter = REPO / "scenarios" / "astazero-intersection.yaml"
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "report", str(out), "--intersection", str(inter), "--out", str(rep)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert r.returncode == 0, r.stderr
    reported = json.loads((rep / "metrics.json").read_text())
    assert differences_from_demo(reported, metrics, law_keys_differ=ROBUST_LAW) == []
    assert {w: v["found"]["whoami"] for w, v in reported["vehicles"].items()} == dict.fromkeys(
        EXPECTED, "neighbour states"
    )

    # the deployed-code simulation of the same scenario and link agrees with the live run
    law = LawConfig.from_mapping({**SCENARIO.law, **ROBUST_LAW})
    net = NetworkModel.state_rtt(rtt_ms, jitter_ms=10.0 if rtt_ms else 0.0)
    sim = compute_metrics(simulate_deployed(SCENARIO, RunSpec(network=net, seed=1), law=law).result)[0]
    print(
        f"settling live {metrics['settling_time_s']} s, simulated {sim['settling_time_s']} s; spacing errors at "
        f"the first entry live {metrics['spacing_error_at_ca_entry_m']}, simulated {sim['spacing_error_at_ca_entry_m']}"
    )
    assert agreement(metrics, sim) == []

    assert not _processes_naming(str(out)), "children outlived the demo"


@pytest.mark.timeout(120)
def test_ctrl_c_stops_every_child(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = _demo(out, 204)
    lines, up, _ = _read_stdout(proc)
    try:
        assert up.wait(90), "the demo did not come up:\n" + "".join(lines[-20:])
        # the monitor page it announced is served
        url = next(line.split()[1] for line in lines if line.startswith("monitor: "))
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        time.sleep(1.0)
        children = _processes_naming(str(out))
        assert len(children) >= 22, children  # Hermes + 3 x 7
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 130
    assert "every child process has exited" in (proc.stderr.read() if proc.stderr else "")
    assert not _processes_naming(str(out)), "children outlived the demo"


@pytest.mark.timeout(300)
def test_the_demo_with_the_real_opendlv_gnss_proxy_in_every_vehicle(tmp_path: Path, pycluon_bin: Path) -> None:
    """``--gnss opendlv-device-gps-nmea``: the real OpenDLV microservice, built from ../shared/opendlv/, in
    place of ``cic gnss-proxy``, fed by each simulator's NMEA over TCP.  The demo runs itself inside a private
    network namespace (the binary's OD4 session joins on the default interface); the paper's claim must hold
    as with ours, and the recordings must show the real binary's signature, not ours: a position for each
    GGA and each RMC (20 a second at the simulator's 10 Hz; ours sends one per epoch).

    In the same namespace, libcluon's own ``cluon-OD4toStdout`` records XC90's live LAN (nsenter into the
    demo's namespace, which keeps its pid through the re-run); ``cic report`` of that recording, beside the
    demo's of the two others, gives the demo's crossing."""
    from odvd.rec import read_recording
    from services.common import lan
    from tests.support.require import require_netns, require_opendlv_gps_nmea

    binary = require_opendlv_gps_nmea()
    require_netns()
    out = tmp_path / "demo"
    proc = _demo(
        out, 214, "--no-monitor", "--gnss", "opendlv-device-gps-nmea", "--gnss-binary", str(binary), time_scale=1
    )
    lines, up, reader = _read_stdout(proc)
    cluon_rec = tmp_path / "cluon" / "XC90.rec"
    cluon_rec.parent.mkdir()
    recorder: subprocess.Popen[bytes] | None = None
    try:
        assert up.wait(120), "the demo did not come up:\n" + "".join(lines[-20:])
        with open(cluon_rec, "wb") as fh:  # XC90 is the second vehicle: CID 215
            recorder = subprocess.Popen(
                ["nsenter", f"--net=/proc/{proc.pid}/ns/net", str(pycluon_bin / "cluon-OD4toStdout"), "--cid=215"],
                stdout=fh,
            )
        proc.wait(timeout=200)
    finally:
        if recorder is not None:
            recorder.terminate()
            recorder.wait(timeout=10)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    stdout, stderr = "".join(lines), proc.stderr.read() if proc.stderr else ""
    assert proc.returncode == 0, f"exit {proc.returncode}\n{stdout[-3000:]}\n{stderr[-3000:]}"
    assert "inside a private network namespace" in stdout
    assert "vehicles up (opendlv-device-gps-nmea)" in stdout
    assert "PASS" in stdout and "settled before the conflict area" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["gnss_proxy"] == "opendlv-device-gps-nmea"
    assert metrics["crossing_order"] == EXPECTED and metrics["ca_conflicts"] == 0 and metrics["settled_before_ca"]
    assert metrics["min_gap_at_ca_entry_m"] >= metrics["law"]["r"]
    for v in SCENARIO.vehicles:
        times = [
            e.sample.to_micros() / 1e6
            for e in read_recording(out / f"{v.whoami}.rec")
            if e.data_type == 19 and e.sender_stamp == lan.GNSS
        ]
        rate = (len(times) - 1) / (times[-1] - times[0])
        assert 18.0 <= rate <= 22.0, f"{v.whoami}: {rate:.1f} positions/s, not the real binary's two per epoch"
    assert not _processes_naming(str(out)), "children outlived the demo"

    # cic report with libcluon's live recording of XC90 in place of ours: the same crossing
    for w in ("FH16", "S90"):
        shutil.copy(out / f"{w}.rec", cluon_rec.parent / f"{w}.rec")
    rep = tmp_path / "report"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "report",
            str(cluon_rec.parent),
            "--scenario",
            str(REPO / "scenarios" / "astazero.yaml"),
            "--out",
            str(rep),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    got = json.loads((rep / "metrics.json").read_text())
    assert got["crossing_order"] == EXPECTED and got["ca_conflicts"] == 0 and got["settled_before_ca"]
    assert got["min_gap_at_ca_entry_m"] == pytest.approx(metrics["min_gap_at_ca_entry_m"], abs=0.2)
    span = {o["vehicle"]: o["exit_s"] - o["enter_s"] for o in metrics["ca_occupancy"]}
    for o in got["ca_occupancy"]:
        assert o["exit_s"] - o["enter_s"] == pytest.approx(span[o["vehicle"]], abs=0.1), o


def _sequences_on_the_lan(rec: Path) -> list[tuple[int, int]]:
    """(serverEpoch, globalSequence) of every cic.LinkStatus comm_5g put on the vehicle's LAN, in order."""
    from odvd import default_message_set
    from odvd.rec import read_recording

    ms = default_message_set()
    link_status = ms.id_of("cic.LinkStatus")
    out = []
    for env in read_recording(rec):
        if env.data_type == link_status:
            msg = ms.unpack(env)
            if int(msg.serverEpoch):  # 0: no update yet
                out.append((int(msg.serverEpoch), int(msg.globalSequence)))
    return out


@pytest.mark.timeout(120)
def test_the_demo_over_three_hermes_sites_on_nats_crosses_as_with_one(tmp_path: Path) -> None:
    """``cic demo --sites 3``: a real nats-server on 127.0.0.1 and three ``cic hermes --nats --site`` processes,
    each vehicle attached to its own site.  The paper's claim must hold as with one Hermes (PASS, settled
    before the conflict area, the expected order); each site had its own vehicle only; on every vehicle's LAN
    the traffic updates' serverEpoch never went back, nor globalSequence within an epoch; and metrics.json
    has the extra state RTT that NATS added, as measured on the run."""
    out = tmp_path / "demo"
    t0 = time.monotonic()
    proc = _demo(out, 220, "--no-monitor", "--sites", "3", time_scale=2.0)
    stdout, stderr = proc.communicate(timeout=100)
    wall = time.monotonic() - t0
    print(f"cic demo --sites 3: {wall:.1f} s wall time")
    assert proc.returncode == 0, f"exit {proc.returncode}\n{stdout[-3000:]}\n{stderr[-3000:]}"
    assert "PASS" in stdout and "settled before the conflict area" in stdout, stdout[-2000:]
    assert "3 Hermes sites on nats-server nats://127.0.0.1:" in stdout
    assert "extra state RTT through NATS p50" in stdout

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["crossing_order"] == EXPECTED == metrics["expected_order"]
    assert metrics["ca_conflicts"] == 0 and metrics["settled_before_ca"]
    assert metrics["min_gap_at_ca_entry_m"] >= metrics["law"]["r"]
    assert 19.0 <= metrics["comm"]["update_rate_hz_measured"] <= 21.0
    sites = metrics["sites"]
    where = {"FH16": "e1", "XC90": "e2", "S90": "e3"}
    assert sites["count"] == 3 and sites["vehicles"] == where and sites["probe_errors"] == []
    assert {w: v["site"] for w, v in metrics["vehicles"].items()} == where
    (owner,) = sites["updates_by_owner"]  # one owner all along: no takeover in a healthy run
    through_nats = [w for w, s in where.items() if s != owner]
    assert sorted(sites["by_vehicle"]) == sorted(through_nats)
    extra = sites["extra_state_rtt_ms"]
    # measured: as many statuses as the vehicles through NATS sent over the run, each a positive hop
    assert extra["samples"] >= 0.8 * 20 * len(through_nats) * metrics["first_ca_entry_s"]
    assert 0.0 < extra["p50"] <= extra["p99"] <= extra["max"] < 1000.0
    assert all(h["p50"] > 0.0 for h in sites["update_hop_ms"].values())
    # the owner's own vehicle never crosses NATS: its statuses make their tick as at one Hermes
    own = sites["owner_site_statuses_that_missed_a_tick"]
    assert own["of"] > 100 and own["missed"] <= 0.01 * own["of"], own

    # each site's log: the vehicle attached there subscribed there, and nowhere else
    for site, log_name in zip(("e1", "e2", "e3"), sites["hermes_logs"], strict=True):
        assert log_name == f"hermes-{site}.log"
        events = [json.loads(line) for line in (out / log_name).read_text().splitlines() if line.strip()]
        assert [e["whoami"] for e in events if e.get("event") == "subscribe"] == [
            w for w, s in where.items() if s == site
        ]

    # every vehicle's LAN: updates of one increasing globalSequence within each epoch, epochs never back
    for w in EXPECTED:
        seqs = _sequences_on_the_lan(out / f"{w}.rec")
        assert len(seqs) > 100, w
        for (e0, s0), (e1, s1) in zip(seqs, seqs[1:], strict=False):
            assert e1 >= e0, f"{w}: serverEpoch went back from {e0} to {e1}"
            assert e1 > e0 or s1 >= s0, f"{w}: globalSequence went back from {s0} to {s1} in epoch {e0}"
        assert seqs[-1][1] - seqs[0][1] > 20 * 10, w  # the sequence moved on: updates all along

    assert not _processes_naming(str(out)), "children (nats-server, the sites) outlived the demo"

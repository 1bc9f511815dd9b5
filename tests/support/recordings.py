"""A simulated crossing written as each vehicle's LAN recording: what our services put on the LAN, from
the ideal simulator's run of the paper's scenario (so tests know the truth the recordings must give back).

Per vehicle, at 20 Hz: can_proxy's speed and acceleration (senderStamp 1), the controller's ControllerState
(3), comm_5g's LinkStatus and TrafficUpdate (4) and one NeighbourState per other vehicle (senderStamp its
nodeId, the status as that vehicle sent it); at 10 Hz gnss_proxy's fix (0).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from odvd import Envelope, TimeStamp, default_message_set
from odvd.rec import RecordingWriter, read_recording
from services.common import lan
from services.common.scenario import Scenario
from tools.analysis.metrics import SimResult
from tools.sim.ideal import simulate

REPO = Path(__file__).resolve().parents[2]
SCENARIO_FILE = REPO / "scenarios" / "astazero.yaml"
INTERSECTION_FILE = REPO / "scenarios" / "astazero-intersection.yaml"
SCENARIO = Scenario.load(SCENARIO_FILE)
T0 = 1_800_000_000.0  # sample time of the simulation's t = 0
DURATION_S = 35.0
MS = default_message_set()


@functools.cache
def simulated_run() -> SimResult:
    return simulate(SCENARIO, duration_s=DURATION_S)


def rtt_ms(i: int, t: float) -> float:
    """The state RTT vehicle ``i``'s comm_5g reports at scenario time ``t``."""
    return 30.0 + 10.0 * i + 8.0 * math.sin(0.5 * t + i)


def _env(name: str, stamp: int, ts: TimeStamp, **fields: object) -> Envelope:
    return MS.envelope(MS.new(name, **fields), sender_stamp=stamp, sent=ts, sample=ts)


def write_fleet(
    folder: Path,
    *,
    names: Sequence[str] | None = None,
    controller_path: bool = True,
) -> list[Path]:
    """One recording per scenario vehicle in ``folder`` (``names[i]``: its file's name, default
    ``<WHOAMI>.rec``); ``controller_path``: whether ControllerState says the path.  Returns the files."""
    res = simulated_run()
    sc = SCENARIO
    folder.mkdir(parents=True, exist_ok=True)
    ranks = {res.names[j]: r for r, j in enumerate(res.order[0])}
    lat_lon = [sc.intersection.wgs84_at(v.path, res.p[:, 0, i]) for i, v in enumerate(sc.vehicles)]
    files = []
    for i, vs in enumerate(sc.vehicles):
        f = folder / (names[i] if names else f"{vs.whoami}.rec")
        with RecordingWriter(f) as w:
            for k in range(0, len(res.t), 5):
                t = float(res.t[k])
                ts = TimeStamp.from_float(T0 + t)
                w.write(_env("opendlv.proxy.GroundSpeedReading", lan.CAN, ts, groundSpeed=float(res.v[k, 0, i])))
                w.write(_env("opendlv.proxy.AccelerationReading", lan.CAN, ts, accelerationX=float(res.a[k, 0, i])))
                w.write(
                    _env(
                        "cic.ControllerState",
                        lan.CONTROLLER,
                        ts,
                        pathPosition=float(res.p[k, 0, i]),
                        platoonRank=ranks[vs.whoami],
                        mode=4 if vs.human else 1,
                        platoonSize=len(sc.vehicles),
                        path=vs.path if controller_path else "",
                    )
                )
                if k % 10 == 0:
                    lat, lon = float(lat_lon[i][0][k]), float(lat_lon[i][1][k])
                    w.write(_env("opendlv.proxy.GeodeticWgs84Reading", lan.GNSS, ts, latitude=lat, longitude=lon))
                w.write(_env("cic.TrafficUpdate", lan.COMM_5G, ts, connectedNodes=3, vehicleCount=3))
                for j, other in enumerate(sc.vehicles):
                    if j == i:
                        continue  # comm_5g never replays its own vehicle's status
                    status = {
                        "whoami": other.whoami,
                        "automation": 2 if other.human else 1,
                        "latitude": float(lat_lon[j][0][k]),
                        "longitude": float(lat_lon[j][1][k]),
                        "length": other.length,
                        "sampleTimestamp": ts.to_micros(),
                    }
                    w.write(_env("cic.NeighbourState", j + 1, ts, status=status, nodeId=j + 1, active=True))
                w.write(_env("cic.LinkStatus", lan.COMM_5G, ts, status=1, stateRtt=rtt_ms(i, t)))
        files.append(f)
    return files


def rewrite_recording(src: Path, dst: Path, edit: Callable[[str, Any, int], bool | None]) -> None:
    """``src`` written to ``dst`` with each message edited in place by ``edit(name, msg, k)`` (``k``: how many
    of that message came before it; it returns False to leave the message out), times and stamps kept."""
    seen: dict[str, int] = {}
    dst.parent.mkdir(parents=True, exist_ok=True)
    with RecordingWriter(dst) as w:
        for env in read_recording(src):
            name = MS.name_of(env.data_type)
            k = seen.get(name, 0)
            seen[name] = k + 1
            msg = MS.unpack(env)
            if edit(name, msg, k) is False:
                continue
            w.write(MS.envelope(msg, sender_stamp=env.sender_stamp, sent=env.sent, sample=env.sample))


#: keys only ``cic report`` writes (what it read), and the scenario's name, which it knows only from a scenario
REPORT_ONLY = frozenset({"intersection", "recordings", "scenario"})
#: keys only ``cic demo`` writes: its own run's facts, which no recording holds
DEMO_ONLY = frozenset({"wall_time_s", "time_scale", "expected_order", "hermes_log", "gnss_proxy"})


def differences_from_demo(
    report: Mapping[str, Any], demo: Mapping[str, Any], *, law_keys_differ: Iterable[str] = ()
) -> list[str]:
    """Where ``cic report``'s metrics.json (no scenario) and ``cic demo``'s of the same run folder differ,
    beyond what only one of them knows: the demo's run facts (:data:`DEMO_ONLY`, the link, CIDs), where ``cic report``
    found each vehicle's facts, and the law settings in ``law_keys_differ`` (the demo's overrides, which no
    recording holds and which the metrics do not read).  Empty: they agree."""
    out = [f"{k}: only in cic report" for k in set(report) - REPORT_ONLY - set(demo)]
    out += [f"{k}: only in cic demo" for k in set(demo) - DEMO_ONLY - set(report)]
    skip = set(law_keys_differ)
    for key in set(report) - REPORT_ONLY - {"vehicles", "comm", "law"}:
        if key in demo and report[key] != demo[key]:
            out.append(f"{key}: report {report[key]!r}, demo {demo[key]!r}")
    law_r = {k: v for k, v in report["law"].items() if k not in skip}
    law_d = {k: v for k, v in demo["law"].items() if k not in skip}
    if law_r != law_d:
        out.append(f"law: report {law_r}, demo {law_d}")
    for k, v in report["comm"].items():
        if demo["comm"].get(k) != v:
            out.append(f"comm.{k}: report {v!r}, demo {demo['comm'].get(k)!r}")
    if list(report["vehicles"]) != list(demo["vehicles"]):
        out.append(f"vehicles: report {list(report['vehicles'])}, demo {list(demo['vehicles'])}")
    for who, v in report["vehicles"].items():
        d = demo["vehicles"].get(who, {})
        for k in set(v) - {"found"}:
            if d.get(k) != v[k]:
                out.append(f"vehicles.{who}.{k}: report {v[k]!r}, demo {d.get(k)!r}")
    return out

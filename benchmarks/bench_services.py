"""CPU, memory and start-up time of one vehicle's five services, as deployed, on a LAN carrying its traffic.

    .venv/bin/python -m benchmarks.bench_services [--vehicle XC90] [--duration 15] [--warmup 5] [--json out.json]

It starts, as real processes and with the command lines ``cic demo`` gives them (:func:`tools.demo.plan.
child_commands`): a local ``cic hermes`` on 127.0.0.1, then one vehicle's ``can-proxy``, ``actuation``,
``controller`` and ``comm-5g`` one after the other, its ``vehicle-sim`` (NMEA over TCP at 10 Hz, CAN at
50 Hz over ``udp_loopback``), and its ``gnss-proxy`` -- one OD4 session pinned to 127.0.0.1, the paper's
rates (controller and actuation 50 Hz, comm_5g 20 Hz, Hermes' 20 Hz ticks).  Each service is started
only once the one before is healthy, so its start-up time is its own: from the process start to the
first health record that says ``ok`` (the record a docker HEALTHCHECK and ``cic demo`` read).

After ``--warmup`` s it measures every process's CPU time (utime + stime from /proc) over ``--duration``
s and its resident memory, and prints per service: CPU % of one core, RSS MB, start-up s; the total of
the five against the goal (at most 10 % of a core), the start-up goal (< 1 s each), and Hermes' and
vehicle_sim's CPU beside them (they are not the vehicle's services).  The machine is shared: run it
three times and read the range.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.support import REPO, calibrate, free_port, proc_cpu, proc_rss_mb
from tools.demo.plan import child_commands, hermes_command, plan_demo
from tools.demo.procs import Child, ProcessGroup

SERVICES = ("gnss_proxy", "can_proxy", "controller", "actuation", "comm_5g")
CPU_GOAL = 0.10  # of one core, the five together
STARTUP_GOAL_S = 1.0
STARTUP_TIMEOUT_S = 30.0


def _health(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _wait_healthy(child: Child, path: Path, t_start: float) -> float:
    """Seconds from ``t_start`` (just before the process was started) to its first ``ok`` health record."""
    while True:
        doc = _health(path)
        if doc is not None and doc.get("ok") and doc.get("pid") == child.pid:
            return time.monotonic() - t_start
        if child.poll() is not None:
            raise RuntimeError(f"{child.name} exited with {child.poll()}:\n{child.tail()}")
        if time.monotonic() - t_start > STARTUP_TIMEOUT_S:
            raise RuntimeError(f"{child.name} not healthy after {STARTUP_TIMEOUT_S:.0f} s: {doc}")
        time.sleep(0.005)


def _wait_port(port: int, child: Child, timeout: float = STARTUP_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if child.poll() is not None:
            raise RuntimeError(f"{child.name} exited with {child.poll()}:\n{child.tail()}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.01)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port}")


def _py_spy(folder: str, name: str, pid: int, seconds: float) -> subprocess.Popen[bytes]:
    """``py-spy record`` of one service for ``seconds`` into FOLDER/NAME.txt (collapsed stacks; the profile
    costs CPU of its own, so the CPU figures of such a run read high)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    spy = Path(sys.executable).with_name("py-spy")
    argv = [str(spy), "record", "--pid", str(pid), "--duration", str(int(seconds)), "--rate", "200"]
    argv += ["--format", "raw", "--nonblocking", "--output", str(Path(folder) / f"{name}.txt")]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def run_once(a: argparse.Namespace, out: Path) -> dict[str, Any]:
    from services.common.scenario import Scenario

    scenario_file = REPO / "scenarios" / "astazero.yaml"
    scenario = Scenario.load(scenario_file)
    if a.vehicle not in scenario.names:
        raise SystemExit(f"no vehicle {a.vehicle!r} in {scenario_file} (have {', '.join(scenario.names)})")
    plan = plan_demo(scenario, scenario_file, out, cid_base=a.cid_base, time_scale=1.0, port=free_port())
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    procs = ProcessGroup(out / "logs", env=env)
    startup: dict[str, float] = {}
    try:
        hermes_health = plan.health_file("hermes")
        t0 = time.monotonic()
        hermes = procs.start("hermes", hermes_command(plan, out / "hermes.log", hermes_health))
        startup["hermes"] = _wait_healthy(hermes, hermes_health, t0)
        url = f"ws://127.0.0.1:{plan.hermes_port}"
        prefix = f"{a.vehicle}-"
        cmds = {n[len(prefix) :]: argv for n, argv in child_commands(plan, url) if n.startswith(prefix)}
        children: dict[str, Child] = {"hermes": hermes}
        for name in ("can_proxy", "actuation", "controller", "comm_5g"):
            t0 = time.monotonic()
            children[name] = procs.start(name, cmds[name])
            startup[name] = _wait_healthy(children[name], plan.health_file(prefix + name), t0)
        t0 = time.monotonic()
        children["vehicle_sim"] = sim = procs.start("vehicle_sim", cmds["vehicle_sim"])
        vplan = next(v for v in plan.vehicles if v.whoami == a.vehicle)
        _wait_port(vplan.nmea_port, sim)
        startup["vehicle_sim"] = _wait_healthy(sim, plan.health_file(prefix + "vehicle_sim"), t0)
        t0 = time.monotonic()
        children["gnss_proxy"] = procs.start("gnss_proxy", cmds["gnss_proxy"])
        startup["gnss_proxy"] = _wait_healthy(children["gnss_proxy"], plan.health_file(prefix + "gnss_proxy"), t0)
        time.sleep(a.warmup)
        spies = [_py_spy(a.py_spy, n, children[n].pid, a.duration) for n in SERVICES] if a.py_spy else []
        cpu0 = {n: proc_cpu(c.pid) for n, c in children.items()}
        w0 = time.monotonic()
        time.sleep(a.duration)
        wall = time.monotonic() - w0
        cpu = {n: (proc_cpu(c.pid) - cpu0[n]) / wall for n, c in children.items()}
        rss = {n: proc_rss_mb(c.pid)[0] for n, c in children.items()}
        dead = [n for n, c in children.items() if c.poll() is not None]
        if dead:
            raise RuntimeError(f"exited while measured: {', '.join(dead)}")
        health = {n: _health(plan.health_file(prefix + n)) or {} for n in SERVICES}
        for spy in spies:
            spy.wait(timeout=30)
    finally:
        procs.stop_all()
    counters = {n: h.get("counters", {}) for n, h in health.items()}
    detail = {n: str(h.get("detail", "")) for n, h in health.items()}
    return {"cpu": cpu, "rss": rss, "startup": startup, "detail": detail, "counters": counters, "wall": wall}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicle", default="XC90", help="the scenario's vehicle to run (default XC90, autonomous)")
    p.add_argument("--duration", type=float, default=15.0, help="measured seconds (default 15)")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds after the last start before measuring")
    p.add_argument("--cid-base", type=int, default=80, help="OD4 CID of the vehicle's LAN (default 80)")
    p.add_argument("--json", default=None, help="write the results here too")
    p.add_argument("--py-spy", default=None, metavar="DIR", help="also record each service with py-spy into DIR")
    p.add_argument("--keep", action="store_true", help="keep the folder of logs and health records")
    a = p.parse_args()
    calib = calibrate()
    with tempfile.TemporaryDirectory(prefix="bench-services-") as tmp:
        out = Path(tmp)
        r = run_once(a, out)
        if a.keep:
            kept = Path(tempfile.mkdtemp(prefix="bench-services-kept-"))
            os.system(f"cp -r {tmp}/. {kept}")  # noqa: S605 - our own temp folders
            print(f"logs: {kept}")
    cpu, rss, startup = r["cpu"], r["rss"], r["startup"]
    print(
        f"one vehicle's services ({a.vehicle}), {r['wall']:.0f} s measured after {a.warmup:.0f} s, "
        f"{os.cpu_count()} cores, calibration loop {calib:.0f} ms"
    )
    print(f"{'service':<13}{'CPU %':>7}{'RSS MB':>8}{'start s':>9}  health")
    for n in SERVICES:
        print(f"{n:<13}{cpu[n] * 100:>7.2f}{rss[n]:>8.1f}{startup[n]:>9.2f}  {r['detail'][n]}")
    total = sum(cpu[n] for n in SERVICES)
    total_rss = sum(rss[n] for n in SERVICES)
    worst = max(startup[n] for n in SERVICES)
    print(f"{'total (5)':<13}{total * 100:>7.2f}{total_rss:>8.1f}{worst:>9.2f}  (start: the slowest)")
    print(
        f"goal: five services <= {CPU_GOAL * 100:.0f} % of a core: {'met' if total <= CPU_GOAL else 'NOT met'}; "
        f"each start-up < {STARTUP_GOAL_S:.0f} s: {'met' if worst < STARTUP_GOAL_S else 'NOT met'}"
    )
    for n in ("hermes", "vehicle_sim"):
        print(f"{n:<13}{cpu[n] * 100:>7.2f}{rss[n]:>8.1f}{startup[n]:>9.2f}  (not one of the five)")
    comm = r["counters"]["comm_5g"]
    print(
        f"traffic: comm_5g updates accepted {comm.get('updates_accepted', '-')}, statuses sent "
        f"{comm.get('statuses_sent', '-')}; gnss_proxy lines {r['counters']['gnss_proxy'].get('lines', '-')}; "
        f"can_proxy frames {r['counters']['can_proxy'].get('frames', '-')}"
    )
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

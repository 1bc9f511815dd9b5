"""Benchmark of the 5G link on loopback: LAN -> comm_5g -> Hermes -> comm_5g -> LAN.

    .venv/bin/python -m benchmarks.bench_comm_5g [--vehicles 3,10,50] [--relay periodic,immediate]
                                                 [--duration 15] [--all-real] [--json out.json]

Per configuration (Hermes relay mode x vehicles in one group) it starts ``cic hermes`` as its own process,
three measured vehicles (each its own process: a LAN feeding GNSS and speed at 20 Hz, the real comm_5g, and a
recorder of the LAN replay), and the rest of the group as a load process of plain WebSocket clients that
subscribe and send a VehicleStatus at 20 Hz (in a real fleet every comm_5g runs on its own vehicle's
computer, so the others' CPU is not this vehicle's; ``--all-real`` runs every vehicle as a full comm_5g
process instead, which on a small host measures CPU contention more than the link).

It reports, over the measured vehicles:

- **state RTT** as comm_5g measures it (status sent -> the same status received in an update), p50/p99;
- the **tick wait**: from sending a status to the globalTimestamp of the tick that carried it back (Hermes'
  periodic mode; 0 for an immediate relay).  On loopback the uplink transit is ~0, so this is the time the
  status waited in Hermes for its tick;
- the **software share** = state RTT - tick wait (goal: p99 <= 2 ms);
- **LAN to LAN**: from a status being built on vehicle A to its NeighbourState on vehicle B's LAN, minus
  Hermes' tick wait: what the software adds end to end (plus the total from the GNSS sample, which also holds
  comm_5g's own 20 Hz sender wait).

All clocks are this host's, so the timestamps of different processes compare directly.  OD4 CIDs 120..122
(``--cid-base``), multicast pinned to 127.0.0.1.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.support import PY, REPO, free_port, hermes_metrics, pct, proc_cpu, wait_port
from odvd import Envelope, default_message_set
from odvd.session import OD4Session

INTERSECTION_FILE = REPO / "scenarios" / "astazero-intersection.yaml"
MEASURED = [("FH16", "west_east", -220.0), ("XC90", "south_north", -235.0), ("S90", "north_south", -250.0)]


# --- role: one measured vehicle -------------------------------------------------------------------
async def vehicle_main(a: argparse.Namespace) -> dict[str, Any]:
    from services.comm_5g.config import Comm5GConfig
    from services.comm_5g.node import Comm5G
    from services.common.geometry import Intersection

    ms = default_message_set()
    inter = Intersection.load(INTERSECTION_FILE)
    t_start = a.t0 + a.warmup
    t_end = t_start + a.duration
    cfg = Comm5GConfig(
        cid=a.cid,
        sender_stamp=9,
        hermes_urls=(a.url,),
        whoami=a.whoami,
        vehicle_type="car",
        automation="autonomous",
        length=4.6,
        intersection=inter,
        mcast_if="127.0.0.1",
        rtt_log_period_s=a.warmup + a.duration + 30,
    )
    lan2lan: list[tuple[float, float, float]] = []  # (total from sample, from build, hermes tick wait) s
    seen: set[tuple[str, int]] = set()
    ns_id = ms.id_of("cic.NeighbourState")

    def on_env(env: Envelope) -> None:
        if env.data_type != ns_id:
            return
        now_us = time.time_ns() // 1000
        if not t_start <= time.monotonic() <= t_end:
            return
        n = ms.unpack(env)
        st = n.status
        key = (st.whoami, st.localTimestamp)
        if key in seen:
            return  # the first copy of each status is the one that counts
        seen.add(key)
        hermes_wait = max(0, n.globalTimestamp - st.localTimestamp)
        lan2lan.append(((now_us - st.sampleTimestamp) / 1e6, (now_us - st.localTimestamp) / 1e6, hermes_wait / 1e6))

    lan = await OD4Session(a.cid, mcast_if="127.0.0.1").start()
    lan.on_envelope(on_env)
    path = inter.path(a.path)
    t_feed = time.monotonic()

    async def feed() -> None:
        while True:
            p = a.p0 + 10.0 * (time.monotonic() - t_feed)
            lat, lon = inter.wgs84_at(a.path, p)
            lan.send(ms.new("opendlv.proxy.GeodeticWgs84Reading", latitude=lat, longitude=lon))
            lan.send(ms.new("opendlv.proxy.GeodeticHeadingReading", northHeading=path.heading_at(p)))
            lan.send(ms.new("opendlv.proxy.GroundSpeedReading", groundSpeed=10.0), sender_stamp=1)
            await asyncio.sleep(0.05)

    feeder = asyncio.create_task(feed())
    comm = Comm5G(cfg)
    # the CPU time comm_5g spends on each message from Hermes (parse, sequence rule, RTT, replay on the LAN):
    # what the software costs whatever else the host runs
    handler_cpu: list[tuple[int, float]] = []  # (frames in the message, CPU seconds)
    on_message = comm.core.on_message

    def timed(i: int, message: bytes | str, now: float, now_ts: Any) -> Any:
        c0 = time.thread_time()
        out = on_message(i, message, now, now_ts)
        if t_start <= time.monotonic() <= t_end:
            handler_cpu.append((len(message), time.thread_time() - c0))
        return out

    comm.core.on_message = timed  # type: ignore[method-assign]
    import gc

    gc.freeze()  # as ``cic comm-5g`` does once started: the start-up objects leave the collector's scans
    async with comm:
        await asyncio.sleep(max(0.0, t_start - time.monotonic()))
        cpu0 = time.process_time()
        await asyncio.sleep(max(0.0, t_end - time.monotonic()))
        cpu = (time.process_time() - cpu0) / a.duration
        await asyncio.sleep(0.2)
        samples = [s for s in comm.rtt.samples() if t_start <= s.at <= t_end]
        counters = comm.counters()
    feeder.cancel()
    await lan.close()
    return {
        "whoami": a.whoami,
        "cpu": cpu,  # CPU seconds per second of this vehicle's process (comm_5g + its LAN feeder and recorder)
        "rtt": [s.rtt for s in samples],
        "tick_wait": [s.tick_wait for s in samples],
        "lan2lan": lan2lan,
        "handler_cpu": handler_cpu,
        "counters": {
            k: counters[k]
            for k in (
                "updates_accepted",
                "dropped_out_of_sequence",
                "dropped_malformed",
                "reconnects",
                "od4_trigger_overruns",
            )
            if k in counters
        },
    }


# --- role: the rest of the group, as lightweight WebSocket clients -------------------------------------
async def load_main(a: argparse.Namespace) -> dict[str, Any]:
    """Vehicles that subscribe and send a status at 20 Hz, and discard what Hermes sends without parsing it
    (in immediate mode each of them gets ~20 x N messages a second; parsing them all in one process would
    load this host's two cores more than the link under test)."""
    from websockets.client import ClientProtocol
    from websockets.frames import Frame, Opcode
    from websockets.http11 import Response
    from websockets.uri import parse_uri

    from services.common.geometry import Intersection

    ms = default_message_set()
    inter = Intersection.load(INTERSECTION_FILE)
    received = 0
    uri = parse_uri(a.url)

    async def one(i: int) -> None:
        nonlocal received
        who = f"L{a.first + i:03d}"
        reader, writer = await asyncio.open_connection(uri.host, uri.port)
        proto = ClientProtocol(uri, max_size=None)
        proto.send_request(proto.connect())
        writer.write(b"".join(proto.data_to_send()))
        while not any(isinstance(e, Response) for e in proto.events_received()):
            proto.receive_data(await reader.read(4096))

        def frame(msg: Any) -> bytes:
            return Frame(Opcode.BINARY, ms.frame(msg)).serialize(mask=True)

        writer.write(
            frame(ms.new("cic.Subscribe", whoami=who, vehicleType=1, automation=1, length=4.6, intersection=inter.name))
        )

        async def drain() -> None:
            nonlocal received
            while data := await reader.read(1 << 16):
                received += len(data)

        rt = asyncio.create_task(drain())
        pname = list(inter.paths)[i % len(inter.paths)]
        p0 = -300.0 + 4.0 * i
        lat, lon = inter.wgs84_at(pname, p0)
        await asyncio.sleep(random.uniform(0, 0.05))
        seq = 0
        while not rt.done():
            now_us = time.time_ns() // 1000
            writer.write(
                frame(
                    ms.new(
                        "cic.VehicleStatus",
                        whoami=who,
                        vehicleType=1,
                        automation=1,
                        latitude=lat,
                        longitude=lon,
                        speedLongitudinal=10.0,
                        proximity=-p0,
                        pathPosition=p0,
                        length=4.6,
                        connectionStatus=1,
                        localTimestamp=now_us,
                        localSequence=seq,
                        sampleTimestamp=now_us,
                    )
                )
            )
            seq += 1
            await asyncio.sleep(0.05)

    tasks = [asyncio.create_task(one(i)) for i in range(a.count)]
    await asyncio.sleep(a.t0 + a.warmup + a.duration + 1.0 - time.monotonic())
    failed = sum(1 for t in tasks if t.done() and not t.cancelled() and t.exception() is not None)
    for t in tasks:
        t.cancel()
    return {"received_bytes": received, "failed": failed}


# --- role: how late this host wakes a sleeping process ------------------------------------------------
def probe_main(a: argparse.Namespace) -> dict[str, Any]:
    """Sleep 1 ms again and again and record how late each wake-up is: the host's scheduling noise, which
    every process of the link (Hermes, each comm_5g) also meets at every message."""
    t_start, t_end = a.t0 + a.warmup, a.t0 + a.warmup + a.duration
    time.sleep(max(0.0, t_start - time.monotonic()))
    late: list[float] = []
    while (t := time.monotonic()) < t_end:
        time.sleep(0.001)
        late.append(time.monotonic() - t - 0.001)
    return {"late": late}


# --- the driver ------------------------------------------------------------------------------------


def run_config(relay: str, n: int, args: argparse.Namespace) -> dict[str, Any]:
    port = free_port()
    url = f"ws://127.0.0.1:{port}/v1/vehicles"
    env = {k: v for k, v in os.environ.items() if not k.startswith("CIC_")}
    hermes = subprocess.Popen(
        [PY, "-m", "tools.cli", "hermes", "--host", "127.0.0.1", "--port", str(port), "--relay", relay],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    procs: list[subprocess.Popen[str]] = []
    try:
        wait_port(port)
        t0 = time.monotonic() + 0.5
        common = ["--url", url, "--t0", repr(t0), "--warmup", str(args.warmup), "--duration", str(args.duration)]
        measured = MEASURED[: min(3, n)]
        n_real = n if args.all_real else len(measured)
        for i in range(n_real):
            who, path, p0 = measured[i] if i < len(measured) else (f"R{i:03d}", MEASURED[i % 3][1], -300.0 + 4 * i)
            cid = args.cid_base + i if i < len(measured) else args.cid_base + 3 + (i % 17)
            procs.append(
                subprocess.Popen(
                    [
                        PY,
                        "-m",
                        "benchmarks.bench_comm_5g",
                        "--role",
                        "vehicle",
                        "--whoami",
                        who,
                        "--cid",
                        str(cid),
                        "--path",
                        path,
                        "--p0",
                        str(p0),
                        *common,
                    ],
                    cwd=REPO,
                    env=env,
                    stdout=subprocess.PIPE,
                    text=True,
                )
            )
        probe = subprocess.Popen(
            [PY, "-m", "benchmarks.bench_comm_5g", "--role", "probe", *common],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            text=True,
        )
        load_proc = None
        if n > n_real:
            load_proc = len(procs)
            procs.append(
                subprocess.Popen(
                    [
                        PY,
                        "-m",
                        "benchmarks.bench_comm_5g",
                        "--role",
                        "load",
                        "--count",
                        str(n - n_real),
                        "--first",
                        str(n_real),
                        *common,
                    ],
                    cwd=REPO,
                    env=env,
                    stdout=subprocess.PIPE,
                    text=True,
                )
            )
        load0 = os.getloadavg()[0]
        time.sleep(max(0.0, t0 + args.warmup - time.monotonic()))
        h_cpu0 = proc_cpu(hermes.pid)
        l_cpu0 = proc_cpu(procs[load_proc].pid) if load_proc is not None else 0.0
        time.sleep(args.duration)
        hermes_cpu = (proc_cpu(hermes.pid) - h_cpu0) / args.duration
        load_cpu = (proc_cpu(procs[load_proc].pid) - l_cpu0) / args.duration if load_proc is not None else 0.0
        outs = [json.loads(p.communicate(timeout=args.warmup + args.duration + 60)[0]) for p in procs]
        late = json.loads(probe.communicate(timeout=30)[0])["late"]
        tick_max = hermes_metrics(port, timeout=3).get("hermes_tick_seconds_max")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        hermes.terminate()
        try:
            hermes.wait(10)
        except subprocess.TimeoutExpired:
            hermes.kill()
    vehicles = [o for o in outs if "rtt" in o][: len(MEASURED)]
    rtt = [x for o in vehicles for x in o["rtt"]]
    wait = [x for o in vehicles for x in o["tick_wait"]]
    soft = [r - w for o in vehicles for r, w in zip(o["rtt"], o["tick_wait"], strict=True)]
    l2l = [x for o in vehicles for x in o["lan2lan"]]
    l2l_soft = [b - h for _, b, h in l2l]
    cpu_all = [c for o in vehicles for _, c in o["handler_cpu"]]
    big = max((size for o in vehicles for size, _ in o["handler_cpu"]), default=0)
    cpu_upd = [c for o in vehicles for size, c in o["handler_cpu"] if size > big / 2]  # the TrafficUpdates
    ms_ = 1e3
    return {
        "relay": relay,
        "vehicles": n,
        "all_real": args.all_real,
        "samples": len(rtt),
        "lan_samples": len(l2l),
        "rtt_p50": pct(rtt, 50) * ms_,
        "rtt_p99": pct(rtt, 99) * ms_,
        "tick_wait_p50": pct(wait, 50) * ms_,
        "soft_p50": pct(soft, 50) * ms_,
        "soft_p99": pct(soft, 99) * ms_,
        "soft_max": max(soft, default=math.nan) * ms_,
        "lan_total_p50": pct([t for t, _, _ in l2l], 50) * ms_,
        "lan_total_p99": pct([t for t, _, _ in l2l], 99) * ms_,
        "lan_soft_p50": pct(l2l_soft, 50) * ms_,
        "lan_soft_p99": pct(l2l_soft, 99) * ms_,
        "hermes_tick_max_ms": None if tick_max is None else tick_max * ms_,
        "loadavg": round(load0, 2),
        "vehicle_cpu": max((o["cpu"] for o in vehicles), default=math.nan),
        "hermes_cpu": hermes_cpu,
        "load_cpu": load_cpu,
        "wake_late_p50": pct(late, 50) * ms_,
        "wake_late_p99": pct(late, 99) * ms_,
        "handler_cpu_p50": pct(cpu_all, 50) * ms_,
        "handler_cpu_p99": pct(cpu_all, 99) * ms_,
        "update_cpu_p50": pct(cpu_upd, 50) * ms_,
        "update_cpu_p99": pct(cpu_upd, 99) * ms_,
        "counters": [o["counters"] for o in vehicles],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--role", choices=("driver", "vehicle", "load", "probe"), default="driver", help=argparse.SUPPRESS)
    p.add_argument("--vehicles", default="3,10,50", help="group sizes (default 3,10,50)")
    p.add_argument("--relay", default="periodic,immediate", help="Hermes relay modes")
    p.add_argument("--duration", type=float, default=15.0, help="measured seconds per configuration")
    p.add_argument("--warmup", type=float, default=6.0, help="seconds before measuring")
    p.add_argument("--all-real", action="store_true", help="every vehicle a full comm_5g process")
    p.add_argument("--cid-base", type=int, default=60, help="first of 20 OD4 CIDs (no test suite uses 60-79)")
    p.add_argument("--json", default=None, help="write the results here too")
    # roles
    for flag in ("--url", "--whoami", "--path"):
        p.add_argument(flag, help=argparse.SUPPRESS)
    for flag in ("--t0", "--p0"):
        p.add_argument(flag, type=float, help=argparse.SUPPRESS)
    for flag in ("--cid", "--count", "--first"):
        p.add_argument(flag, type=int, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.role == "vehicle":
        print(json.dumps(asyncio.run(vehicle_main(a))))
        return 0
    if a.role == "load":
        print(json.dumps(asyncio.run(load_main(a))))
        return 0
    if a.role == "probe":
        print(json.dumps(probe_main(a)))
        return 0

    results = []
    print(f"comm_5g link benchmark on {os.cpu_count()} cores; {a.duration:.0f} s per configuration")
    head = (
        f"{'relay':<10}{'N':>4}{'samples':>8}  {'RTT p50':>8}{'p99':>8}  {'wait p50':>8}  {'soft p50':>8}"
        f"{'p99':>7}{'max':>7}  {'LAN sw p50':>10}{'p99':>7}  {'LAN tot p50':>11}{'p99':>7}"
        f"  {'load':>5}  {'cpu':>5}  goal"
    )
    print(head)
    for relay in a.relay.split(","):
        for n in (int(x) for x in a.vehicles.split(",")):
            r = run_config(relay, n, a)
            results.append(r)
            goal = "ok" if r["soft_p99"] <= 2.0 else "MISSED"
            print(
                f"{relay:<10}{n:>4}{r['samples']:>8}  {r['rtt_p50']:>8.2f}{r['rtt_p99']:>8.2f}  "
                f"{r['tick_wait_p50']:>8.2f}  {r['soft_p50']:>8.2f}{r['soft_p99']:>7.2f}{r['soft_max']:>7.2f}  "
                f"{r['lan_soft_p50']:>10.2f}{r['lan_soft_p99']:>7.2f}  {r['lan_total_p50']:>11.2f}"
                f"{r['lan_total_p99']:>7.2f}  {r['loadavg']:>5.1f}  {r['vehicle_cpu'] * 100:>4.0f}%  {goal}",
                flush=True,
            )
    print(
        "(ms; soft = state RTT - tick wait: p99 goal <= 2 ms; LAN sw = status built on A -> NeighbourState on B's "
        "LAN, minus Hermes' tick wait; LAN tot = GNSS sample on A -> B's LAN; load = 1-min load average)"
    )
    print("\ncomm_5g CPU per message from Hermes (thread time, ms; independent of the host's load):")
    print(
        f"{'relay':<10}{'N':>4}  {'any p50':>8}{'p99':>7}  {'update p50':>10}{'p99':>7}    "
        "host wake-up lateness p50 / p99 (ms)"
    )
    for r in results:
        print(
            f"{r['relay']:<10}{r['vehicles']:>4}  {r['handler_cpu_p50']:>8.3f}{r['handler_cpu_p99']:>7.3f}  "
            f"{r['update_cpu_p50']:>10.3f}{r['update_cpu_p99']:>7.3f}    {r['wake_late_p50']:.3f} / "
            f"{r['wake_late_p99']:.3f}    Hermes CPU {r['hermes_cpu'] * 100:.0f}%, the other "
            f"vehicles' process {r['load_cpu'] * 100:.0f}%"
        )
    base = {(r["relay"], r["vehicles"]): r for r in results}
    for relay in a.relay.split(","):
        ref = base.get((relay, 3))
        if ref is None:
            continue
        for n in (int(x) for x in a.vehicles.split(",")):
            other = base.get((relay, n))
            if other is not None and n != 3:
                print(
                    f"{relay}: {n} vehicles vs 3: software p50 x{other['soft_p50'] / ref['soft_p50']:.2f}, "
                    f"p99 x{other['soft_p99'] / ref['soft_p99']:.2f}; LAN software p99 x"
                    f"{other['lan_soft_p99'] / ref['lan_soft_p99']:.2f}; comm_5g CPU per update x"
                    f"{other['update_cpu_p50'] / ref['update_cpu_p50']:.2f}"
                )
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Hermes over several sites on NATS: many small intersections on 1, 2 and 4 sites of this machine.

Run: ``.venv/bin/python -m benchmarks.bench_hermes_sites`` (defaults: 200 intersections x 5 vehicles at
20 Hz, 8 s windows, on one Hermes without NATS, then on 1, 2 and 4 sites sharing one nats-server).  The
vehicles of one intersection are spread over the sites (vehicle j of group g at site (5 g + j) mod k), the
case where sites must talk most: every group's update is built by one owner from statuses of every site.

The load is bench_hermes' (benchmarks/hermes_load.py): a bulk fleet per site (plain sockets, pre-encoded
statuses, no parsing) and 20 probes, one in each of 20 groups spread over all, which parse everything.
Per run it prints: every site's CPU per status it accepted from its own vehicles (µs) and its CPU share,
the nats-server's CPU share, the update rate every client got (min, median), the probes' tick-to-receipt
p50/p99 and state RTT p50/p99, and the load generator's CPU.  Everything runs on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import tempfile
import time
from array import array
from pathlib import Path
from typing import Any

from benchmarks.bench_hermes import probe_ids, start_hermes
from benchmarks.hermes_load import LoadWorkers, bulk_main, worker_main
from benchmarks.support import REPO, calibrate, pct, proc_cpu
from tests.support.nats import NatsServer

RATE = 20.0


def run_sites(
    sites: int, groups: int, group_size: int, *, nats: bool, warmup: float, window: float, probes: int
) -> dict[str, Any]:
    """One run: ``sites`` Hermes processes (on NATS if ``nats``), groups x group_size vehicles spread over them."""
    with tempfile.TemporaryDirectory(prefix="cic-sites-") as tmp:
        server = NatsServer(Path(tmp)).start() if nats else None
        hermes: list[tuple[subprocess.Popen[str], int]] = []
        load = LoadWorkers()
        try:
            for k in range(sites):
                extra = ["--nats", server.url, "--site", f"S{k}"] if server is not None else []
                p, port, _lines = start_hermes("periodic", RATE, None, extra=extra)
                hermes.append((p, port))
            n = groups * group_size
            site_of = [i % sites for i in range(n)]  # vehicle j of group g: site (group_size g + j) mod sites
            port_of = {i: hermes[site_of[i]][1] for i in range(n)}
            probe = probe_ids(n, group_size, probes)
            bulk = sorted(set(range(n)) - set(probe))
            load.start(
                worker_main,
                {
                    "host": "127.0.0.1",
                    "port": hermes[0][1],
                    "ports": {i: port_of[i] for i in probe},
                    "relay": "periodic",
                    "rate": RATE,
                    "group_size": group_size,
                    "ids": probe,
                },
            )
            names = [(f"V{i:05d}", f"g{i // group_size}", port_of[i]) for i in bulk]
            load.start(bulk_main, {"host": "127.0.0.1", "port": hermes[0][1], "rate": RATE, "names": names})
            load.ready(180.0)
            t_start = time.time() + warmup
            t_end = t_start + window
            load.go(t_start, t_end)
            time.sleep(max(0.0, t_start - time.time()))
            pids = [p.pid for p, _ in hermes]
            cpu0 = [proc_cpu(pid) for pid in pids]
            nats0 = proc_cpu(server.proc.pid) if server is not None and server.proc is not None else 0.0
            time.sleep(max(0.0, t_end - time.time()))
            cpu1 = [proc_cpu(pid) for pid in pids]
            nats1 = proc_cpu(server.proc.pid) if server is not None and server.proc is not None else 0.0
            results = load.results()
        finally:
            load.stop()
            for p, _port in hermes:
                p.send_signal(signal.SIGTERM)
            for p, _port in hermes:
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
            if server is not None:
                server.stop()
    probe_res, bulk_res = results
    per_site_vehicles = [site_of.count(k) for k in range(sites)]
    sent = probe_res["sent"] + bulk_res["sent"]
    site_cpu = [(b - a) / window for a, b in zip(cpu0, cpu1, strict=True)]
    # a site's statuses: what its own vehicles sent in the window (it accepts every one of them)
    site_statuses = [sent * v / n for v in per_site_vehicles]
    delays: array[float] = array("d")
    rtts: array[float] = array("d")
    delays.frombytes(probe_res["delays"])
    rtts.frombytes(probe_res["rtts"])
    rates = probe_res["rates"] + bulk_res["rates"]
    return {
        "sites": sites,
        "nats": nats,
        "groups": groups,
        "group_size": group_size,
        "vehicles": n,
        "site_cpu": site_cpu,
        "site_us_per_status": [c * window * 1e6 / s for c, s in zip(site_cpu, site_statuses, strict=True)],
        "nats_cpu": (nats1 - nats0) / window,
        "rate_min": min(rates),
        "rate_median": pct(rates, 50),
        "tick_p50_ms": pct(delays, 50),
        "tick_p99_ms": pct(delays, 99),
        "rtt_p50_ms": pct(rtts, 50),
        "rtt_p99_ms": pct(rtts, 99),
        "gaps": probe_res["gaps"],
        "load_cpu": (probe_res["cpu"] + bulk_res["cpu"]) / window,
        "errors": probe_res["n_errors"] + bulk_res["n_errors"],
    }


def row(r: dict[str, Any]) -> str:
    label = f"{r['sites']} site{'s' if r['sites'] > 1 else ''}" + (" on NATS" if r["nats"] else ", no NATS")
    us = " ".join(f"{x:4.0f}" for x in r["site_us_per_status"])
    cpu = " ".join(f"{x * 100:3.0f}%" for x in r["site_cpu"])
    return (
        f"{label:18s} | us/status {us:20s} | CPU {cpu:18s} | NATS {r['nats_cpu'] * 100:3.0f}% | "
        f"Hz min {r['rate_min']:5.2f} med {r['rate_median']:5.2f} | tick p50 {r['tick_p50_ms']:6.2f} "
        f"p99 {r['tick_p99_ms']:6.2f} ms | RTT p50 {r['rtt_p50_ms']:6.1f} p99 {r['rtt_p99_ms']:6.1f} ms | "
        f"gaps {r['gaps']} | load {r['load_cpu'] * 100:3.0f}% | errors {r['errors']}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--groups", type=int, default=200)
    p.add_argument("--group-size", type=int, default=5)
    p.add_argument("--sites", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--window", type=float, default=8.0)
    p.add_argument("--probes", type=int, default=20)
    p.add_argument("--json", default=str(REPO / "artifacts" / "bench-hermes-sites.json"))
    a = p.parse_args(argv)
    print(
        f"Hermes sites on NATS: {a.groups} intersections x {a.group_size} vehicles at {RATE:g} Hz, "
        f"{a.window:g} s windows; calibration loop {calibrate():.1f} ms"
    )
    out = [run_sites(1, a.groups, a.group_size, nats=False, warmup=a.warmup, window=a.window, probes=a.probes)]
    print(row(out[-1]), flush=True)
    for k in a.sites:
        out.append(run_sites(k, a.groups, a.group_size, nats=True, warmup=a.warmup, window=a.window, probes=a.probes))
        print(row(out[-1]), flush=True)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    print(f"results: {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Hermes under load: N simulated vehicles at 20 Hz in groups, against ``cic hermes`` and, with ``--peer``,
against a bare websockets relay under the same load.

Run: ``.venv/bin/python -m benchmarks.bench_hermes`` (defaults: N = 10 100 500 1000 2000, both relay modes,
groups of 10, 8 s windows).  The load (benchmarks/hermes_load.py) is a bulk fleet in one process (plain
sockets, pre-encoded status frames, reads that walk WebSocket headers only) and 20 probe vehicles in another,
one in each of 20 groups spread over all of them, which parse everything and measure.  Columns:

* ``Hz min p1 med <19.5``: traffic updates per second each client received (probes and bulk; a bulk rate is
  counted between read passes, so it may be up to one update off over the window; in immediate mode it
  counts the relays too, so its median is about (1 + group size) x 20);
* ``tick p50 p99``: probes' receipt time minus the update's globalTimestamp (one host clock), ms;
  ``srv99``: Hermes' own tick-duration histogram, upper bound of the p99 bucket, ms;
* ``RTT p50 p99``: probes' state RTT, from sending a status to seeing it in an update, ms;
* ``gaps``: globalSequence numbers the probes never saw;
* ``Hermes CPU``: the server's CPU share of one core; ``us/st``: its CPU per status accepted (for the bare
  relay: per status the load sent), ``sys``: the kernel's part of that; ``RSS MB``: its peak;
* ``load CPU``: the whole load generator's (bulk + probes), printed so a reader can tell when the
  generator, not the server, is the limit.

``--event-loop asyncio uvloop`` runs each N on each loop; ``--group-sizes 5 10 20 50`` sweeps group size at
``--sweep-n`` vehicles; ``--profile N`` runs Hermes under cProfile for one N and prints where its time goes;
``--hermes-from DIR`` runs another checkout's Hermes under this load.  Everything runs on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from array import array
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.hermes_load import LoadWorkers, bulk_main, worker_main
from benchmarks.support import REPO, calibrate, hermes_metrics, pct, proc_cpu, proc_cpu_split, proc_rss_mb

CLK_TCK = os.sysconf("SC_CLK_TCK")


def start_hermes(
    relay: str,
    rate: float,
    profile: str | None,
    tree: Path | None = None,
    *,
    server: str = "hermes",
    event_loop: str | None = None,
    extra: Sequence[str] = (),
) -> tuple[subprocess.Popen[str], int, list[str]]:
    """``cic hermes`` of this checkout, or of the checkout ``tree`` (an older commit, for a before/after run
    under one load generator: its command line module is ``tools.cli``, or ``services.cli`` before the tools
    left ``services/``); with ``server="bare"``, the bare relay (benchmarks/bare_relay.py) instead."""
    root = REPO if tree is None else tree.resolve()
    cli = "tools.cli" if (root / "tools" / "cli.py").exists() else "services.cli"
    cmd = [sys.executable]
    if profile:
        cmd += ["-m", "cProfile", "-o", profile]
    if server == "bare":
        root = REPO
        cmd += ["-m", "benchmarks.bare_relay", "--port", "0", "--rate", str(rate)]
    else:
        cmd += [
            "-m",
            cli,
            "hermes",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--rate",
            str(rate),
            "--relay",
            relay,
            "--max-clients",
            "20000",
        ]
    if event_loop:
        cmd += ["--event-loop", event_loop]
    cmd += list(extra)
    env = None if tree is None or server == "bare" else {**os.environ, "PYTHONPATH": str(root)}
    p = subprocess.Popen(cmd, cwd=root, stderr=subprocess.PIPE, text=True, env=env)
    assert p.stderr is not None
    lines: list[str] = []
    deadline = time.monotonic() + 30
    port = 0
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"listening on ws://127\.0\.0\.1:(\d+)", line)
        if m:
            port = int(m.group(1))
            break
    if not port:
        p.kill()
        raise RuntimeError("the server did not start:\n" + "".join(lines))
    threading.Thread(target=lambda: lines.extend(p.stderr), daemon=True).start()  # type: ignore[arg-type]
    return p, port, lines


def tick_quantile(delta: dict[str, float], q: float) -> float:
    """Upper bound (ms) of the tick-duration bucket holding quantile q, from the histogram's window delta."""
    buckets = sorted(
        (
            (float(k.split("[", 1)[1].rstrip("]")), v)
            for k, v in delta.items()
            if k.startswith("hermes_tick_seconds_bucket[")
        ),
        key=lambda kv: kv[0],
    )
    if not buckets or buckets[-1][1] <= 0:
        return float("nan")
    total = buckets[-1][1]
    for bound, count in buckets:
        if count >= q * total:
            return bound * 1000.0
    return float("inf")


def probe_ids(n: int, group_size: int, probes: int) -> list[int]:
    """The vehicles that parse and measure: the first member of ``probes`` groups spread over all groups."""
    groups = (n + group_size - 1) // group_size
    k = max(1, min(probes, groups, n))
    return sorted({(j * groups // k) * group_size for j in range(k)})


def run_one(
    n: int,
    relay: str,
    *,
    group_size: int,
    procs: int,
    rate: float,
    warmup: float,
    window: float,
    probes: int = 20,
    profile: str | None = None,
    hermes_from: Path | None = None,
    server: str = "hermes",
    event_loop: str | None = None,
) -> dict[str, Any]:
    """One load run: ``probes`` measuring vehicles in one asyncio process, the others a bulk fleet (plain
    sockets, pre-encoded frames) over ``procs`` processes; ``server`` is ``hermes`` or the ``bare`` relay."""
    hermes, port, log_lines = start_hermes(relay, rate, profile, hermes_from, server=server, event_loop=event_loop)
    load = LoadWorkers()
    probe = probe_ids(n, group_size, probes)
    bulk = sorted(set(range(n)) - set(probe))
    try:
        load.start(
            worker_main,
            {
                "host": "127.0.0.1",
                "port": port,
                "relay": relay,
                "rate": rate,
                "group_size": group_size,
                "ids": probe,
            },
        )
        procs = max(1, min(procs, len(bulk))) if bulk else 0
        for k in range(procs):
            names = [(f"V{i:05d}", f"g{i // group_size}") for i in bulk[k::procs]]
            load.start(bulk_main, {"host": "127.0.0.1", "port": port, "rate": rate, "names": names})
        load.ready(max(120.0, 0.25 * n), f"; the server said: {''.join(log_lines[-5:])}")
        t_start = time.time() + warmup
        t_end = t_start + window
        load.go(t_start, t_end)
        time.sleep(max(0.0, t_start - time.time()))
        cpu0, t_cpu0 = proc_cpu(hermes.pid), time.time()
        c0 = hermes_metrics(port) if server == "hermes" else {}  # an overloaded Hermes answers late:
        cpu0c = proc_cpu(hermes.pid)  # CPU is read again after each answer
        sys0 = proc_cpu_split(hermes.pid)[1]
        time.sleep(max(0.0, t_end - time.time()))
        cpu1, t_cpu1 = proc_cpu(hermes.pid), time.time()
        rss, hwm = proc_rss_mb(hermes.pid)
        counters = hermes_metrics(port) if server == "hermes" else {}
        cpu1c = proc_cpu(hermes.pid)
        sys1 = proc_cpu_split(hermes.pid)[1]
        delta = {k: v - c0.get(k, 0.0) for k, v in counters.items()}
        results = load.results()
    finally:
        load.stop()
        hermes.send_signal(signal.SIGTERM)
        try:
            hermes.wait(timeout=30)
        except subprocess.TimeoutExpired:
            hermes.kill()
    probe_res, bulk_res = results[0], results[1:]
    # the bare relay sends no traffic update, which is what a probe counts: its rates are the bulk fleet's
    rates = (probe_res["rates"] if server == "hermes" else []) + [r for res in bulk_res for r in res["rates"]]
    delays: array[float] = array("d")
    rtts: array[float] = array("d")
    delays.frombytes(probe_res["delays"])
    rtts.frombytes(probe_res["rtts"])
    load_cpu = sum(res["cpu"] for res in results) / window
    errors = [e for res in results for e in res["errors"]]
    sent = sum(res.get("sent", 0) for res in bulk_res) + probe_res.get("sent", 0)
    # per status Hermes accepted; the bare relay has no counters, and an overloaded Hermes may not answer
    # /metrics in time: then per status the load sent (Hermes accepts every one of them, as the tests show)
    statuses = delta.get("hermes_statuses_accepted_total", 0.0) if server == "hermes" and c0 and counters else 0.0
    if statuses <= 0:
        statuses, cpu0c, cpu1c = float(sent), cpu0, cpu1
    return {
        "server": server,
        "event_loop": event_loop or "default",
        "n": n,
        "relay": relay,
        "group_size": group_size,
        "clients": len(rates),
        "probes": len(probe),
        "rate_min": min(rates),
        "rate_p1": pct(rates, 1),
        "rate_median": pct(rates, 50),
        "probe_rate_min": min(probe_res["rates"]) if server == "hermes" else float("nan"),
        "clients_below_19_5": sum(1 for r in rates if r < 19.5),
        "tick_p50_ms": pct(delays, 50),
        "tick_p99_ms": pct(delays, 99),
        "rtt_p50_ms": pct(rtts, 50),
        "rtt_p99_ms": pct(rtts, 99),
        "gaps": probe_res["gaps"],
        "hermes_cpu": (cpu1 - cpu0) / (t_cpu1 - t_cpu0),  # the readings are late when Hermes answers late
        # CPU per unit of work: robust to other load on the machine (a share of wall time is not)
        "hermes_cpu_us_per_status": (cpu1c - cpu0c) * 1e6 / statuses if statuses > 0 else float("nan"),
        "hermes_sys_us_per_status": (sys1 - sys0) * 1e6 / statuses if statuses > 0 else float("nan"),
        "statuses_sent": sent,
        "hermes_ticks_skipped": delta.get("hermes_ticks_skipped_total", 0.0),
        "hermes_tick_p50_ms": tick_quantile(delta, 0.5) if c0 else float("nan"),
        "hermes_tick_p99_ms": tick_quantile(delta, 0.99) if c0 else float("nan"),
        "hermes_updates_sent": delta.get("hermes_updates_sent_total[traffic_update]", 0.0),
        "hermes_relays_sent": delta.get("hermes_updates_sent_total[relay]", 0.0),
        "hermes_statuses": delta.get("hermes_statuses_accepted_total", 0.0),
        "hermes_rss_mb": rss,
        "hermes_hwm_mb": hwm,
        "load_cpu": load_cpu,
        "load_cpu_probes": probe_res["cpu"] / window,
        "load_late_send_slots": sum(res["late_send_slots"] for res in results),
        "hermes_counters": counters,
        "errors": sum(res["n_errors"] for res in results),
        "error_samples": errors[:5],
        "hermes_log_tail": [ln for ln in log_lines if ("WARNING" in ln or "ERROR" in ln) and "OPEN" not in ln][-5:],
    }


HEADER = (
    f"{'server':>6} {'loop':>7} {'N':>5} {'relay':>9} {'grp':>4} | {'Hz min':>6} {'p1':>5} {'med':>5} {'<19.5':>5} | "
    f"{'tick p50':>8} {'p99':>6} {'srv99':>5} | {'RTT p50':>7} {'p99':>6} | {'gaps':>5} | "
    f"{'Hermes CPU':>10} {'us/st':>5} {'sys':>4} {'skip':>4} {'RSS MB':>6} | {'load CPU':>8}"
)


def row(r: dict[str, Any]) -> str:
    return (
        f"{r['server']:>6} {r['event_loop']:>7} {r['n']:>5} {r['relay']:>9} {r['group_size']:>4} | "
        f"{r['rate_min']:>6.2f} {r['rate_p1']:>5.2f} "
        f"{r['rate_median']:>5.2f} {r['clients_below_19_5']:>5} | {r['tick_p50_ms']:>8.2f} "
        f"{r['tick_p99_ms']:>6.2f} {r['hermes_tick_p99_ms']:>5.1f} | {r['rtt_p50_ms']:>7.2f} "
        f"{r['rtt_p99_ms']:>6.2f} | {r['gaps']:>5} | "
        f"{r['hermes_cpu'] * 100:>9.0f}% {r['hermes_cpu_us_per_status']:>5.0f} "
        f"{r['hermes_sys_us_per_status']:>4.0f} {r['hermes_ticks_skipped']:>4.0f} "
        f"{r['hermes_hwm_mb']:>6.0f} | {r['load_cpu'] * 100:>7.0f}%"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[10, 100, 500, 1000, 2000])
    p.add_argument("--relay", nargs="+", choices=("periodic", "immediate"), default=["periodic", "immediate"])
    p.add_argument("--group-size", type=int, default=10)
    p.add_argument("--group-sizes", type=int, nargs="*", default=[], help="sweep group size at --sweep-n")
    p.add_argument("--sweep-n", type=int, default=1000)
    p.add_argument("--procs", type=int, default=1, help="bulk load-generator processes")
    p.add_argument("--probes", type=int, default=20, help="measuring vehicles (one per group, spread)")
    p.add_argument(
        "--event-loop",
        nargs="+",
        choices=("asyncio", "uvloop"),
        default=[],
        help="run Hermes (and the peer) on each of these loops (default: Hermes' own default)",
    )
    p.add_argument(
        "--peer",
        action="store_true",
        help="also run the bare websockets relay (benchmarks/bare_relay.py) under the same load, for each N",
    )
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--warmup", type=float, default=2.0)
    p.add_argument("--window", type=float, default=8.0)
    p.add_argument("--profile", type=int, default=0, metavar="N", help="profile Hermes (cProfile) at N vehicles")
    p.add_argument("--costs", action="store_true", help="also measure Hermes' unit costs and print a cost model")
    p.add_argument(
        "--hermes-from",
        type=Path,
        metavar="DIR",
        help="run the Hermes of another checkout (e.g. an older commit) under this load generator",
    )
    p.add_argument("--json", default=str(REPO / "artifacts" / "bench-hermes.json"))
    args = p.parse_args(argv)

    out: list[dict[str, Any]] = []
    print(
        f"Hermes load benchmark: {os.cpu_count()} CPUs, {args.procs} load processes, rate {args.rate} Hz, "
        f"window {args.window} s after {args.warmup} s warm-up"
    )
    print(
        f"machine load average {os.getloadavg()[0]:.1f}, calibration loop {calibrate():.1f} ms "
        "(higher when other processes share the CPUs)"
    )
    if args.hermes_from:
        print(f"Hermes from {args.hermes_from.resolve()}")
    print(HEADER)
    loops: list[str | None] = list(args.event_loop) or [None]
    runs = [("hermes", lp, n, relay, args.group_size) for relay in args.relay for n in args.n for lp in loops]
    runs += [("hermes", lp, args.sweep_n, "periodic", g) for g in args.group_sizes for lp in loops]
    if args.peer:
        runs += [("bare", lp, n, "periodic", args.group_size) for n in args.n for lp in loops]
    for server, lp, n, relay, g in runs:
        r = run_one(
            n,
            relay,
            group_size=g,
            procs=args.procs,
            rate=args.rate,
            warmup=args.warmup,
            window=args.window,
            probes=args.probes,
            hermes_from=args.hermes_from,
            server=server,
            event_loop=lp,
        )
        r["loadavg_1m"] = os.getloadavg()[0]
        out.append(r)
        print(row(r) + f"  (load {r['loadavg_1m']:.1f})", flush=True)
        if r["errors"] or r["hermes_log_tail"]:
            print("      errors:", r["error_samples"], r["hermes_log_tail"])
    if args.peer:
        print("\nHermes CPU per status against the bare websockets relay, same load (goal: at most 1.3x):")
        for r in out:
            peer = next(
                (b for b in out if b["server"] == "bare" and b["n"] == r["n"] and b["event_loop"] == r["event_loop"]),
                None,
            )
            if r["server"] == "hermes" and r["relay"] == "periodic" and r["group_size"] == args.group_size and peer:
                ratio = r["hermes_cpu_us_per_status"] / peer["hermes_cpu_us_per_status"]
                print(
                    f"  N={r['n']:>5} loop {r['event_loop']:>7}: Hermes {r['hermes_cpu_us_per_status']:5.1f} us, "
                    f"bare relay {peer['hermes_cpu_us_per_status']:5.1f} us: {ratio:.2f}x"
                )
    base = next(
        (r for r in out if r["server"] == "hermes" and r["relay"] == "periodic" and r["group_size"] == args.group_size),
        None,
    )
    if base:
        print(
            "\nHermes CPU per vehicle (periodic): "
            + ", ".join(
                f"N={r['n']}: {r['hermes_cpu'] / r['n'] * 1e3:.2f} ms/s"
                for r in out
                if r["server"] == "hermes" and r["relay"] == "periodic" and r["group_size"] == args.group_size
            )
        )
    if args.group_sizes:
        print(
            "Hermes CPU by group size at N=%d: " % args.sweep_n
            + ", ".join(
                f"g={r['group_size']}: {r['hermes_cpu'] * 100:.0f}%"
                for r in out
                if r["n"] == args.sweep_n and r["relay"] == "periodic"
            )
        )
    goal = [r for r in out if r["server"] == "hermes" and r["n"] == 2000 and r["group_size"] == 10]
    for r in goal:
        ok = r["rate_min"] >= 19.5 and r["tick_p99_ms"] <= 10.0
        print(
            f"goal at N=2000 ({r['relay']}, loop {r['event_loop']}): every client >= 19.5 Hz and tick p99 <= 10 ms: "
            f"{'MET' if ok else 'NOT MET'} (min {r['rate_min']:.2f} Hz, p99 {r['tick_p99_ms']:.2f} ms)"
        )
    if args.costs:
        from benchmarks.hermes_costs import all_costs

        c = all_costs()
        print("\nunit costs (CPU us, best of repeats): " + ", ".join(f"{k} {v:.2f}" for k, v in c.items()))
        per_status = c["status"] + c["ws_parse_hermes"]
        print("cost model, Hermes CPU share of one core at 20 Hz, groups of 10 (I/O wake-ups not included):")
        for n in (100, 500, 1000, 2000):
            periodic = n * 20 * (per_status + c["send[1400]"]) + n / 10 * 20 * c["tick_group[10]"]
            relay = periodic + n * 20 * 10 * c["send[400]"]
            print(f"  N={n:>5}: periodic {periodic / 1e4:5.0f} %, immediate {relay / 1e4:5.0f} %")
        out.append({"unit_costs_us": c})
    if args.profile:
        prof = str(REPO / "artifacts" / "hermes.prof")
        Path(prof).parent.mkdir(exist_ok=True)
        r = run_one(
            args.profile,
            "periodic",
            group_size=args.group_size,
            procs=args.procs,
            rate=args.rate,
            warmup=args.warmup,
            window=args.window,
            profile=prof,
        )
        print("\nunder cProfile (slower):\n" + HEADER + "\n" + row(r))
        import pstats

        st = pstats.Stats(prof)
        st.sort_stats("tottime").print_stats(25)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    print(f"\nresults: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

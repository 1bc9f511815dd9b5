"""Controller benchmark: simulator speed, control-step cost and conflict rates under delay and loss.

1. Paper scenario (scenarios/astazero.yaml, 60 s at 100 Hz): wall time (goal < 0.5 s), both topologies.
2. Monte Carlo: ``--runs`` (default 1000) randomised runs, wall time (goal < 60 s on 2 cores).
3. One control step for a 100-vehicle platoon (goal < 1 ms): one vehicle (the service) and all vehicles.
4. Conflict rates at 0, 70 and 200 ms delay with 0 % and 5 % loss, for the exact law and with prediction
   and/or a boundary layer (goal: 0 conflicts at 200 ms + 5 %), with ratios against the exact law.
5. ``--sweep-r``: what the exact law (no prediction) would need instead: a larger standstill distance r.

Run: ``.venv/bin/python -m benchmarks.bench_controller [--runs N] [--rate-runs N] [--workers W] [--json F]``
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.support import REPO, best_of
from services.common.scenario import Scenario
from services.controller import law
from services.controller.law import LawConfig
from tools.analysis.metrics import compute_metrics, summarise_monte_carlo
from tools.sim.ideal import simulate
from tools.sim.montecarlo import monte_carlo

SCENARIO = REPO / "scenarios" / "astazero.yaml"
EPS_P, EPS_V = 1.0, 0.5  # boundary layer widths used for the "BL" variants (m, m/s)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def bench_paper(sc: Scenario) -> dict[str, Any]:
    out: dict[str, Any] = {}
    print("\n== 1. paper scenario, 60 s at 100 Hz (goal < 0.5 s) ==")
    for topo in ("complete", "chain"):
        for label, cfg in (
            ("exact", replace(LawConfig.from_mapping(sc.law), topology=topo)),
            ("pred+BL", replace(LawConfig.from_mapping(sc.law), topology=topo, predict=True, eps_p=EPS_P, eps_v=EPS_V)),
        ):
            wall, res = best_of(lambda cfg=cfg: simulate(sc, law_cfg=cfg), 3)
            m = compute_metrics(res)[0]
            out[f"{topo}/{label}"] = {"wall_s": wall, **m}
            print(
                f"{topo:8s} {label:8s} wall {wall:6.3f} s | settling {m['settling_time_s']} s, first CA entry "
                f"{m['first_ca_entry_s']} s, settled before CA {m['settled_before_ca']}, conflicts "
                f"{m['ca_conflicts']}, order {m['crossing_order']}, min gap at CA entry "
                f"{m['min_gap_at_ca_entry_m']} m, max |a| {m['max_abs_accel']}, jerk RMS {m['steady_jerk_rms']}"
            )
    return out


def bench_mc(sc: Scenario, runs: int, workers: int) -> dict[str, Any]:
    print(f"\n== 2. Monte Carlo, {runs} runs, {workers} workers (goal < 60 s) ==")
    t0 = time.perf_counter()
    s = summarise_monte_carlo(monte_carlo(sc, runs, seed=1, workers=workers))
    wall = time.perf_counter() - t0
    print(f"wall {wall:.2f} s ({1000 * wall / runs:.2f} ms per run): {s}")
    return {"wall_s": wall, **s}


def bench_step(m: int = 100) -> dict[str, float]:
    print(f"\n== 3. one control step, {m}-vehicle platoon (goal < 1 ms) ==")
    cfg = law.LawConfig(predict=True, eps_p=EPS_P, eps_v=EPS_V, j_max=10.0)
    rng = np.random.default_rng(0)
    p = -np.sort(rng.uniform(0, 3000, m))
    v = rng.uniform(8, 12, m)
    a = rng.uniform(-1, 1, m)
    t = np.full(m, -0.07)
    ln = rng.choice([4.6, 7.8], m)
    members = law.NeighbourStates.from_lists(p, v, a, t, ln)
    k = m // 2
    graph1 = law.platoon_graph([k], ln, cfg)
    graph_all = law.platoon_graph(np.arange(m), ln, cfg)
    vp, vv, va, vt = (np.ascontiguousarray(np.broadcast_to(x, (m, m))) for x in (p, v, a, t))
    n = 2000

    def timeit(fn: Any) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t0) / n * 1e6

    res = {
        "step_one_us": timeit(lambda: law.step_one(k, p[k], v[k], members, 0.0, cfg, 2.0, 4.0, u_prev=0.0, dt=0.01)),
        "step_one_cached_graph_us": timeit(
            lambda: law.step_one(k, p[k], v[k], members, 0.0, cfg, 2.0, 4.0, u_prev=0.0, dt=0.01, graph=graph1)
        ),
        "step_all_cached_graph_us": timeit(
            lambda: law.step(
                np.arange(m), vp, vv, va, vt, 0.0, ln, cfg, 2.0, 4.0, u_prev=np.zeros(m), dt=0.01, graph=graph_all
            )
        ),
        "platoon_graph_all_us": timeit(lambda: law.platoon_graph(np.arange(m), ln, cfg)),
    }
    for key, us in res.items():
        print(f"{key:28s} {us:9.1f} us")
    return res


VARIANTS = {
    "exact": {},
    "pred": {"predict": True},
    "BL": {"eps_p": EPS_P, "eps_v": EPS_V},
    "pred+BL": {"predict": True, "eps_p": EPS_P, "eps_v": EPS_V},
}


def bench_rates(sc: Scenario, runs: int, workers: int, jitter_ms: float, topology: str) -> list[dict[str, Any]]:
    print(
        f"\n== 4. conflict rates, {runs} runs per cell, topology {topology}, jitter +-{jitter_ms} ms "
        f"(BL: eps_p {EPS_P} m, eps_v {EPS_V} m/s) =="
    )
    rows = []
    hdr = (
        f"{'delay':>6s} {'loss':>5s} {'variant':8s} {'conflict':>9s} {'settled':>8s} {'settle p50':>10s} "
        f"{'p95':>7s} {'gap@CA':>7s} {'jerkRMS':>8s} {'wall':>6s}"
    )
    print(hdr)
    for delay in (0.0, 70.0, 200.0):
        for loss in (0.0, 0.05):
            comm = replace(sc.comm, delay_ms=delay, loss=loss, jitter_ms=jitter_ms)
            for name, over in VARIANTS.items():
                cfg = replace(LawConfig.from_mapping(sc.law), topology=topology, **over)  # type: ignore[arg-type]
                t0 = time.perf_counter()
                s = summarise_monte_carlo(monte_carlo(sc, runs, seed=11, law_cfg=cfg, comm=comm, workers=workers))
                wall = time.perf_counter() - t0
                row = {"delay_ms": delay, "loss": loss, "variant": name, "wall_s": wall, **s}
                rows.append(row)
                st = s["settling_time_s"]
                print(
                    f"{delay:6.0f} {loss:5.2f} {name:8s} {s['conflict_rate']:9.3f} {s['settled_before_ca_rate']:8.3f} "
                    f"{_fmt(st['p50']):>10} {_fmt(st['p95']):>7} "
                    f"{s['min_gap_at_ca_entry_m']:7.2f} {s['steady_jerk_rms_mean']:8.3f} {wall:6.1f}",
                    flush=True,
                )
    print("\nratios against the exact law in the same cell (conflict rate, settled rate, jerk RMS):")
    for delay in (0.0, 70.0, 200.0):
        for loss in (0.0, 0.05):
            cell = {r["variant"]: r for r in rows if r["delay_ms"] == delay and r["loss"] == loss}
            ex = cell["exact"]
            parts = []
            for name in ("pred", "BL", "pred+BL"):
                r = cell[name]
                cr = (
                    "0/0"
                    if ex["conflict_rate"] == 0 and r["conflict_rate"] == 0
                    else (f"{r['conflict_rate'] / ex['conflict_rate']:.2f}" if ex["conflict_rate"] else "inf")
                )
                sr = (
                    r["settled_before_ca_rate"] / ex["settled_before_ca_rate"]
                    if ex["settled_before_ca_rate"]
                    else float("inf")
                )
                jr = r["steady_jerk_rms_mean"] / ex["steady_jerk_rms_mean"]
                parts.append(f"{name}: conflicts x{cr}, settled x{sr:.2f}, jerk x{jr:.2f}")
            print(f"  {delay:4.0f} ms {loss:4.2f}: " + " | ".join(parts))
    return rows


def bench_sweep_r(sc: Scenario, runs: int, workers: int) -> list[dict[str, Any]]:
    print(f"\n== 5. exact law (no prediction) at 200 ms + 5 % loss: standstill distance r, {runs} runs ==")
    comm = replace(sc.comm, delay_ms=200.0, loss=0.05)
    rows = []
    for r in (10.0, 15.0, 20.0, 25.0, 30.0):
        for name in ("exact", "BL"):
            cfg = replace(LawConfig.from_mapping(sc.law), r=r, **VARIANTS[name])  # type: ignore[arg-type]
            s = summarise_monte_carlo(monte_carlo(sc, runs, seed=11, law_cfg=cfg, comm=comm, workers=workers))
            rows.append({"r": r, "variant": name, **s})
            print(
                f"r {r:4.0f} m {name:5s}: conflict rate {s['conflict_rate']:.3f}, "
                f"settled {s['settled_before_ca_rate']:.3f}, min gap at CA entry {s['min_gap_at_ca_entry_m']} m"
            )
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000, help="Monte-Carlo runs for the wall-time part")
    ap.add_argument("--rate-runs", type=int, default=1000, help="runs per conflict-rate cell")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    ap.add_argument("--topology", choices=("complete", "chain"), default="complete")
    ap.add_argument("--sweep-r", action="store_true", help="also sweep r for the exact law at 200 ms + 5 %%")
    ap.add_argument("--skip-rates", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    args = ap.parse_args()
    sc = Scenario.load(SCENARIO)
    print(f"cic controller benchmark on {os.cpu_count()} CPUs, numpy {np.__version__}")
    out: dict[str, Any] = {"paper": bench_paper(sc), "monte_carlo": bench_mc(sc, args.runs, args.workers)}
    out["step"] = bench_step()
    if not args.skip_rates:
        out["rates"] = bench_rates(sc, args.rate_runs, args.workers, args.jitter_ms, args.topology)
    if args.sweep_r:
        out["sweep_r"] = bench_sweep_r(sc, args.rate_runs, args.workers)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

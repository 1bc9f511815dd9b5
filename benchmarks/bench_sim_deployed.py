"""The safety figures, from the deployed code: Monte Carlo cells of ``cic sim``'s default model.

Every run is the services' own cores on a simulated clock (:mod:`tools.sim.deployed`) with the demo's law
settings, randomised as :mod:`tools.sim.montecarlo` says (starts, tick phases, clock offsets up to
+-50 ms, the truck driver's +-1 m/s, a 1 s outage in 10 % of runs).  Prints, per cell, conflicts with the
95 % upper bound on the conflict probability, the settled-before-the-conflict-area rate, settling times,
jerk RMS, the fallback's outcomes and the measured state RTT; and the wall time per 1000 runs.

1. ``--cells``: state RTT 0, 70 and 200 ms x loss 0 and 5 %, 10 ms jitter (``--runs`` per cell).
2. ``--exponents``: the paper's exponents against the finite-time form at 0, 70 and 200 ms: the paper
   scenario itself and a Monte Carlo of ``--exponent-runs``.
3. ``--ceiling``: where the settled-before-the-conflict-area rate goes, on the same starts: the law alone
   (``--model ideal``: exact states, the truck at constant speed), the deployed code at 70 ms with the truck
   at constant speed, and the deployed code at 70 ms with the human driver's +-1 m/s profile.

Run: ``.venv/bin/python -m benchmarks.bench_sim_deployed [--runs N] [--cells] [--exponents] [--ceiling] [--json F]``
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

from benchmarks.support import REPO
from services.common.scenario import Scenario
from services.controller.law import ROBUST_LAW, LawConfig
from tools.analysis.metrics import compute_metrics, summarise_monte_carlo
from tools.sim.deployed import NetworkModel, RunSpec, fallback_outcome, simulate_deployed
from tools.sim.montecarlo import DeployedMonteCarlo, deployed_monte_carlo, monte_carlo

SCENARIO = REPO / "scenarios" / "astazero.yaml"
RTTS = (0.0, 70.0, 200.0)
LOSSES = (0.0, 0.05)
JITTER_MS = 10.0


def _law(sc: Scenario, exponents: str | None = None) -> LawConfig:
    section = {**sc.law, **ROBUST_LAW}
    if exponents is not None:
        section["exponents"] = exponents
    return LawConfig.from_mapping(section, source=sc.source)


def _row(label: str, s: dict[str, Any], wall: float) -> str:
    st = s["settling_time_s"]
    bound = s["conflict_probability_upper_95"] * 100
    per_1000 = wall / max(1, s["runs"]) * 1000
    return (
        f"{label:24s} conflicts {s['runs_with_conflict']:4d}/{s['runs']:<5d} (95 % bound {bound:5.2f} %)"
        f" | settled before CA {s['settled_before_ca_rate'] * 100:5.1f} %"
        f" (formed {s['formed_before_ca_rate'] * 100:5.1f} %)"
        f" | settling p50 {st['p50']} s p95 {st['p95']} s | jerk RMS {s['steady_jerk_rms_mean']:.3f} m/s^3"
        f" | min gap at entry {s['min_gap_at_ca_entry_m']} m | fallback {s.get('fallback_outcomes')}"
        f" | not all crossed {s['runs_not_all_crossed']} | reordered {s['runs_crossed_out_of_platoon_order']}"
        f" | unsettled by {s.get('unsettled_by')}"
        f" | state RTT p50 {s.get('state_rtt_p50_ms_median')} ms | {wall:6.1f} s ({per_1000:5.0f} s/1000)"
    )


def bench_cells(
    sc: Scenario, runs: int, workers: int | None, seed: int, only: list[tuple[float, float]] | None = None
) -> dict[str, Any]:
    print(f"\n== 1. Monte Carlo cells, {runs} deployed-code runs each ==", flush=True)
    law = _law(sc)
    out: dict[str, Any] = {}
    for rtt in RTTS:
        for loss in LOSSES:
            if only and (rtt, loss) not in only:
                continue
            mc = DeployedMonteCarlo(network=NetworkModel.state_rtt(rtt, jitter_ms=JITTER_MS, loss=loss))
            t0 = time.perf_counter()
            per = deployed_monte_carlo(sc, runs, mc, seed=seed, law_cfg=law, workers=workers)
            wall = time.perf_counter() - t0
            s = summarise_monte_carlo(per)
            s["wall_s"] = wall
            s["settled_before_ca_rate_without_outage"] = sum(
                m["settled_before_ca"] for m in per if not m["outage"]
            ) / max(1, sum(not m["outage"] for m in per))
            out[f"rtt{rtt:g}_loss{loss:g}"] = s
            print(_row(f"RTT {rtt:3.0f} ms, loss {loss * 100:2.0f} %", s, wall), flush=True)
    return out


def bench_exponents(sc: Scenario, runs: int, workers: int | None, seed: int) -> dict[str, Any]:
    print(f"\n== 2. exponents: the paper scenario, then {runs} randomised runs, per state RTT ==", flush=True)
    out: dict[str, Any] = {}
    for form in ("paper", "homogeneous"):
        law = _law(sc, form)
        for rtt in RTTS:
            net = NetworkModel.state_rtt(rtt, jitter_ms=JITTER_MS)
            run = simulate_deployed(sc, RunSpec(network=net, seed=seed), law=law)
            m = compute_metrics(run.result)[0]
            mc = DeployedMonteCarlo(network=net)
            t0 = time.perf_counter()
            s = summarise_monte_carlo(deployed_monte_carlo(sc, runs, mc, seed=seed, law_cfg=law, workers=workers))
            wall = time.perf_counter() - t0
            out[f"{form}/rtt{rtt:g}"] = {"paper_scenario": m, "fallback": fallback_outcome(run), "monte_carlo": s}
            print(
                f"{form:11s} RTT {rtt:3.0f} ms | paper scenario: settling {m['settling_time_s']} s, settled "
                f"before CA {m['settled_before_ca']}, jerk RMS {m['steady_jerk_rms']:.3f}, conflicts "
                f"{m['ca_conflicts']}",
                flush=True,
            )
            print("   " + _row(f"{runs} runs", s, wall), flush=True)
    return out


def bench_ceiling(sc: Scenario, runs: int, workers: int | None, seed: int) -> dict[str, Any]:
    print(f"\n== 3. where settling goes: {runs} runs each, the same seed ==", flush=True)
    law = _law(sc)
    out: dict[str, Any] = {}
    t0 = time.perf_counter()
    s = summarise_monte_carlo(monte_carlo(sc, runs, seed=seed, law_cfg=law, workers=workers))
    out["ideal"] = s
    print(_row("law alone (ideal)", s, time.perf_counter() - t0), flush=True)
    net = NetworkModel.state_rtt(70.0, jitter_ms=JITTER_MS)
    for label, human in (("deployed, truck constant", 0.0), ("deployed, truck +-1 m/s", 1.0)):
        t0 = time.perf_counter()
        mc = DeployedMonteCarlo(network=net, human_speed_mps=human)
        s = summarise_monte_carlo(deployed_monte_carlo(sc, runs, mc, seed=seed, law_cfg=law, workers=workers))
        out[label] = s
        print(_row(label, s, time.perf_counter() - t0), flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs per Monte-Carlo cell (default 1000)")
    ap.add_argument("--exponent-runs", type=int, default=200, help="runs per exponent comparison (default 200)")
    ap.add_argument("--cells", action="store_true", help="the Monte-Carlo cells")
    ap.add_argument("--exponents", action="store_true", help="the exponent comparison")
    ap.add_argument("--ceiling", action="store_true", help="where the settling rate goes (law alone, truck constant)")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: CPUs)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--cell", action="append", default=None, metavar="RTT_MS,LOSS", help="only this cell (repeatable), e.g. 70,0.05"
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    if not (args.cells or args.exponents or args.ceiling):
        args.cells = args.exponents = True
    sc = Scenario.load(SCENARIO)
    print(f"{os.cpu_count()} CPUs, workers {args.workers or os.cpu_count()}", flush=True)
    out: dict[str, Any] = {}
    if args.exponents:
        out["exponents"] = bench_exponents(sc, args.exponent_runs, args.workers, args.seed)
    if args.ceiling:
        out["ceiling"] = bench_ceiling(sc, args.runs, args.workers, args.seed)
    if args.cells:
        only = [(float(c.split(",")[0]), float(c.split(",")[1])) for c in args.cell] if args.cell else None
        out["cells"] = bench_cells(sc, args.runs, args.workers, args.seed, only)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

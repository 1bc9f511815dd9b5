"""``cic sim SCENARIO.yaml --out DIR``: one run (and optionally a Monte Carlo), ``metrics.json`` and figures."""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path as FsPath
from typing import Any

from services.common.geometry import IntersectionError
from services.common.scenario import Scenario, ScenarioError
from services.controller.law import LawConfig
from tools.analysis.metrics import compute_metrics, summarise_monte_carlo
from tools.sim.ideal import simulate
from tools.sim.montecarlo import monte_carlo

__all__ = ["main"]

log = logging.getLogger(__name__)


def _build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cic sim", description="Closed-loop cooperative intersection crossing simulation")
    ap.add_argument("scenario", type=FsPath, help="scenario YAML (e.g. scenarios/astazero.yaml)")
    ap.add_argument("--out", type=FsPath, required=True, help="output directory (metrics.json, *.png)")
    ap.add_argument("--delay-ms", type=float, default=None, help="one-way network delay (default: scenario)")
    ap.add_argument("--jitter-ms", type=float, default=None, help="uniform jitter +- (default: scenario)")
    ap.add_argument("--loss", type=float, default=None, help="per-packet loss probability (default: scenario)")
    ap.add_argument("--monte-carlo", type=int, default=0, metavar="K", help="also run K randomised runs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--topology", choices=("complete", "chain"), default=None)
    ap.add_argument("--exponents", choices=("paper", "homogeneous"), default=None, help="law exponents")
    ap.add_argument("--predict", action="store_true", default=None, help="predict neighbour states")
    ap.add_argument("--eps-p", type=float, default=None, help="position boundary layer (m)")
    ap.add_argument("--eps-v", type=float, default=None, help="speed boundary layer (m/s)")
    ap.add_argument("--workers", type=int, default=None, help="Monte-Carlo processes (default: CPUs)")
    ap.add_argument("--no-plots", action="store_true")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """``cic sim SCENARIO.yaml --out DIR [...]``: writes DIR/metrics.json and DIR/*.png; returns 0/1/2."""
    args = _build_parser().parse_args(argv)
    try:
        scenario = Scenario.load(args.scenario)
    except (ScenarioError, IntersectionError) as exc:
        log.error("%s", exc)
        print(f"cic sim: {exc}")
        return 2
    comm = scenario.comm
    comm = replace(
        comm,
        delay_ms=comm.delay_ms if args.delay_ms is None else args.delay_ms,
        jitter_ms=comm.jitter_ms if args.jitter_ms is None else args.jitter_ms,
        loss=comm.loss if args.loss is None else args.loss,
    )
    overrides: dict[str, Any] = {}
    if args.topology is not None:
        overrides["topology"] = args.topology
    if args.exponents is not None:
        overrides["exponents"] = args.exponents
    if args.predict:
        overrides["predict"] = True
    if args.eps_p is not None:
        overrides["eps_p"] = args.eps_p
    if args.eps_v is not None:
        overrides["eps_v"] = args.eps_v
    try:
        cfg = replace(LawConfig.from_mapping(scenario.law, source=scenario.source), **overrides)
    except ValueError as exc:
        print(f"cic sim: {exc}")
        return 2
    if not 0.0 <= comm.loss < 1.0 or comm.delay_ms < 0 or comm.jitter_ms < 0:
        print("cic sim: need 0 <= loss < 1, delay >= 0, jitter >= 0")
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    res = simulate(scenario, seed=args.seed, law_cfg=cfg, comm=comm)
    metrics: dict[str, Any] = {
        "scenario": scenario.name,
        "law": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "comm": {k: getattr(comm, k) for k in comm.__dataclass_fields__},
        "seed": args.seed,
        **compute_metrics(res)[0],
        "wall_time_s": round(res.wall_s, 3),
    }
    if args.monte_carlo > 0:
        t0 = time.perf_counter()
        per_run = monte_carlo(scenario, args.monte_carlo, seed=args.seed, law_cfg=cfg, comm=comm, workers=args.workers)
        metrics["monte_carlo"] = {
            **summarise_monte_carlo(per_run),
            "p0_range": list(scenario.monte_carlo.p0_range),
            "v0_range": list(scenario.monte_carlo.v0_range),
            "wall_time_s": round(time.perf_counter() - t0, 3),
        }
    if not args.no_plots:
        from tools.analysis.plots import plot_sim_result

        files = plot_sim_result(res, args.out)
        metrics["plots"] = [f.name for f in files]
    with open(args.out / "metrics.json", "w", encoding="utf-8") as fh:
        json.dump(metrics, fh, indent=2)
    log.info("wrote %s", args.out / "metrics.json")
    mc = metrics.get("monte_carlo")
    print(
        f"{scenario.name}: settling {metrics['settling_time_s']} s, first CA entry {metrics['first_ca_entry_s']} s, "
        f"conflicts {metrics['ca_conflicts']}, order {metrics['crossing_order']}"
        + (f"; monte-carlo {mc['runs_with_conflict']}/{mc['runs']} with conflict" if mc else "")
    )
    return 0

"""``cic sim SCENARIO.yaml --out DIR``: one run (and optionally a Monte Carlo), ``metrics.json`` and figures.

Two models:

* ``--model deployed`` (the default, and the one every safety figure comes from): the services' own cores
  on a simulated clock (:mod:`tools.sim.deployed`), with the demo's law settings (``--law robust``).
* ``--model ideal``: the consensus law alone, every vehicle sampled exactly (:mod:`tools.sim.ideal`), with
  the scenario's law: the paper's figures.

``--delay-ms D`` is the state delay through Hermes (a vehicle's state to another vehicle): in the deployed
model the network round trip, ``D/2`` up and ``D/2`` down unless ``--uplink-delay-ms`` /
``--downlink-delay-ms`` say otherwise (Hermes' tick and the LAN come on top, as on the road).
"""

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
from services.common.scenario import CommConfig, Scenario, ScenarioError
from services.controller.law import ROBUST_LAW, LawConfig, LawError
from tools.analysis.metrics import SimResult, compute_metrics, summarise_monte_carlo
from tools.sim.deployed import NetworkModel, RunSpec, fallback_outcome, simulate_deployed
from tools.sim.ideal import simulate
from tools.sim.montecarlo import DeployedMonteCarlo, deployed_monte_carlo, monte_carlo

__all__ = ["main"]

log = logging.getLogger(__name__)


def _build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cic sim", description="Closed-loop cooperative intersection crossing simulation")
    ap.add_argument("scenario", type=FsPath, help="scenario YAML (e.g. scenarios/astazero.yaml)")
    ap.add_argument("--out", type=FsPath, required=True, help="output directory (metrics.json, *.png)")
    ap.add_argument(
        "--model",
        choices=("deployed", "ideal"),
        default="deployed",
        help="deployed: the services' own code on a simulated clock (default); ideal: the law alone",
    )
    ap.add_argument(
        "--law",
        choices=("robust", "scenario"),
        default=None,
        help="robust: the scenario's law with the demo's settings for sampled data (prediction, boundary "
        "layers, jerk limit); scenario: as written (default: robust for deployed, scenario for ideal)",
    )
    net = ap.add_argument_group("network (default: the scenario's comm section)")
    net.add_argument("--delay-ms", type=float, default=None, help="state delay through Hermes (see above)")
    net.add_argument("--uplink-delay-ms", type=float, default=None, help="deployed: vehicle -> Hermes, one way")
    net.add_argument("--downlink-delay-ms", type=float, default=None, help="deployed: Hermes -> vehicle, one way")
    net.add_argument("--jitter-ms", type=float, default=None, help="uniform jitter +- (per direction if deployed)")
    net.add_argument(
        "--loss",
        type=float,
        default=None,
        help="per-packet loss probability (deployed: a lost TCP segment comes again after --rto-ms)",
    )
    net.add_argument("--rto-ms", type=float, default=200.0, help="deployed: TCP retransmission timeout (200)")
    net.add_argument("--clock-offset-ms", type=float, default=None, help="deployed: vehicle clock offsets, +- (MC: 50)")
    mc = ap.add_argument_group("Monte Carlo")
    mc.add_argument("--monte-carlo", type=int, default=0, metavar="K", help="also run K randomised runs")
    mc.add_argument("--outage-fraction", type=float, default=0.1, help="deployed: runs with a 5G outage (0.1)")
    mc.add_argument("--outage-s", type=float, default=1.0, help="deployed: that outage's length (1 s)")
    mc.add_argument("--human-speed-mps", type=float, default=1.0, help="deployed: human drivers' speed +- (1)")
    mc.add_argument("--workers", type=int, default=None, help="Monte-Carlo processes (default: CPUs)")
    ap.add_argument("--seed", type=int, default=0)
    law = ap.add_argument_group("law overrides")
    law.add_argument("--topology", choices=("complete", "chain"), default=None)
    law.add_argument("--exponents", choices=("paper", "homogeneous"), default=None, help="law exponents")
    law.add_argument("--predict", action="store_true", default=None, help="predict neighbour states")
    law.add_argument("--eps-p", type=float, default=None, help="position boundary layer (m)")
    law.add_argument("--eps-v", type=float, default=None, help="speed boundary layer (m/s)")
    ap.add_argument("--no-plots", action="store_true")
    return ap


def _law(args: argparse.Namespace, scenario: Scenario) -> LawConfig:
    which = args.law or ("robust" if args.model == "deployed" else "scenario")
    section = {**scenario.law, **ROBUST_LAW} if which == "robust" else dict(scenario.law)
    for key in ("topology", "exponents", "eps_p", "eps_v"):
        if getattr(args, key) is not None:
            section[key] = getattr(args, key)
    if args.predict:
        section["predict"] = True
    return LawConfig.from_mapping(section, source=scenario.source)


def _network(args: argparse.Namespace, comm: CommConfig) -> NetworkModel:
    half = comm.delay_ms / 2.0
    return NetworkModel(
        uplink_ms=half if args.uplink_delay_ms is None else args.uplink_delay_ms,
        downlink_ms=half if args.downlink_delay_ms is None else args.downlink_delay_ms,
        jitter_ms=comm.jitter_ms,
        loss=comm.loss,
        rto_ms=args.rto_ms,
    )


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
    try:
        cfg = _law(args, scenario)
        if not 0.0 <= comm.loss < 1.0 or comm.delay_ms < 0 or comm.jitter_ms < 0:
            raise ValueError("need 0 <= loss < 1, delay >= 0, jitter >= 0")
        network = _network(args, comm)
        mc_cfg = DeployedMonteCarlo(
            network=network,
            clock_offset_ms=50.0 if args.clock_offset_ms is None else args.clock_offset_ms,
            human_speed_mps=args.human_speed_mps,
            outage_fraction=args.outage_fraction,
            outage_s=args.outage_s,
        )
    except (LawError, ValueError) as exc:
        print(f"cic sim: {exc}")
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res: SimResult
    extra: dict[str, Any] = {}
    if args.model == "deployed":
        n = len(scenario.vehicles)
        offs = None
        if args.clock_offset_ms:  # one run: alternate +offset / -offset, the worst case for a pair
            offs = tuple(args.clock_offset_ms * (1 if i % 2 == 0 else -1) for i in range(n))
        run = simulate_deployed(scenario, RunSpec(network=network, clock_offsets_ms=offs, seed=args.seed), law=cfg)
        res = run.result
        rtts = sorted(x for tr in run.traces.values() for x in tr.rtt_ms)
        extra = {
            "network": {k: getattr(network, k) for k in network.__dataclass_fields__},
            "fallback": fallback_outcome(run),
            "state_rtt_ms_measured": {"p50": rtts[len(rtts) // 2], "max": rtts[-1]} if rtts else None,
            "fallback_reasons": {w: tr.reasons for w, tr in run.traces.items()},
        }
    else:
        res = simulate(scenario, seed=args.seed, law_cfg=cfg, comm=comm)
    wall = time.perf_counter() - t0
    metrics: dict[str, Any] = {
        "scenario": scenario.name,
        "model": args.model,
        "law": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "comm": {k: getattr(comm, k) for k in comm.__dataclass_fields__},
        "seed": args.seed,
        **compute_metrics(res)[0],
        **extra,
        "wall_time_s": round(wall, 3),
    }
    if args.monte_carlo > 0:
        t0 = time.perf_counter()
        if args.model == "deployed":
            per_run = deployed_monte_carlo(
                scenario, args.monte_carlo, mc_cfg, seed=args.seed, law_cfg=cfg, workers=args.workers
            )
            randomised: dict[str, Any] = {
                "clock_offset_ms": mc_cfg.clock_offset_ms,
                "human_speed_mps": mc_cfg.human_speed_mps,
                "outage_fraction": mc_cfg.outage_fraction,
                "outage_s": mc_cfg.outage_s,
            }
        else:
            per_run = monte_carlo(
                scenario, args.monte_carlo, seed=args.seed, law_cfg=cfg, comm=comm, workers=args.workers
            )
            randomised = {}
        metrics["monte_carlo"] = {
            **summarise_monte_carlo(per_run),
            "p0_range": list(scenario.monte_carlo.p0_range),
            "v0_range": list(scenario.monte_carlo.v0_range),
            **randomised,
            "wall_time_s": round(time.perf_counter() - t0, 3),
        }
    if not args.no_plots:
        from tools.analysis.plots import plot_sim_result

        files = plot_sim_result(res, args.out)
        metrics["plots"] = [f.name for f in files]
    with open(args.out / "metrics.json", "w", encoding="utf-8") as fh:
        json.dump(metrics, fh, indent=2)
    log.info("wrote %s", args.out / "metrics.json")
    print(
        f"{scenario.name} ({args.model}): settling {metrics['settling_time_s']} s, first CA entry "
        f"{metrics['first_ca_entry_s']} s, settled before the conflict area {metrics['settled_before_ca']}, "
        f"conflicts {metrics['ca_conflicts']}, order {metrics['crossing_order']}"
    )
    mcs = metrics.get("monte_carlo")
    if mcs:
        print(
            f"monte carlo: {mcs['runs_with_conflict']}/{mcs['runs']} runs with a conflict (95 % upper bound on "
            f"the conflict probability {mcs['conflict_probability_upper_95'] * 100:.2f} %), settled before the "
            f"conflict area in {mcs['settled_before_ca_rate'] * 100:.1f} %"
            + (f", fallback outcomes {mcs['fallback_outcomes']}" if "fallback_outcomes" in mcs else "")
            + f", {mcs['wall_time_s']:.1f} s"
        )
    return 0

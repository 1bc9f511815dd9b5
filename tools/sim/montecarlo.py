"""Monte Carlo over randomised runs, in parallel processes.

* :func:`monte_carlo` (``--model ideal``): the law alone, runs vectorised in chunks.
* :func:`deployed_monte_carlo` (the default): the deployed code (:mod:`tools.sim.deployed`), one run at a
  time.  Every run draws, from the seed: the starts (the scenario's ``monte_carlo`` ranges), the phases
  of every service's and Hermes' ticks, each vehicle's clock offset (uniform within ``clock_offset_ms``),
  the human drivers' speed profiles (a reference speed through ``v0 + U(-human_speed_mps, +human_speed_mps)``
  every :data:`HUMAN_PROFILE_STEP_S`) and, in ``outage_fraction`` of the runs, an outage of every
  vehicle's 5G link for ``outage_s`` in the middle of the approach.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from services.common.scenario import CommConfig, Scenario
from services.controller.law import LawConfig
from tools.analysis.metrics import compute_metrics
from tools.sim.deployed import NetworkModel, RunSpec, fallback_outcome, simulate_deployed
from tools.sim.ideal import random_initial_states, simulate

__all__ = ["DeployedMonteCarlo", "deployed_monte_carlo", "deployed_run_specs", "monte_carlo"]

FloatArray = npt.NDArray[np.float64]
CHUNK_RUNS = 100  # Monte-Carlo runs simulated together (memory ~ 100 MB per chunk at 60 s, 100 Hz)


def _mc_chunk(
    args: tuple[Scenario, FloatArray, FloatArray, int, LawConfig, CommConfig],
) -> list[dict[str, Any]]:
    scenario, p0, v0, seed, cfg, comm = args
    res = simulate(scenario, p0=p0, v0=v0, seed=seed, law_cfg=cfg, comm=comm, stop_when_crossed=True)
    return compute_metrics(res)


def monte_carlo(
    scenario: Scenario,
    runs: int,
    *,
    seed: int = 0,
    law_cfg: LawConfig | None = None,
    comm: CommConfig | None = None,
    workers: int | None = None,
    chunk: int = CHUNK_RUNS,
) -> list[dict[str, Any]]:
    """Per-run metrics of ``runs`` randomised runs (vectorised in chunks, chunks in parallel)."""
    rng = np.random.default_rng(seed)
    p0, v0 = random_initial_states(scenario, runs, rng)
    cfg = law_cfg or LawConfig.from_mapping(scenario.law, source=scenario.source)
    com = comm or scenario.comm
    seeds = rng.integers(0, 2**31 - 1, size=(runs + chunk - 1) // chunk)
    jobs = [
        (scenario, p0[i : i + chunk], v0[i : i + chunk], int(seeds[i // chunk]), cfg, com)
        for i in range(0, runs, chunk)
    ]
    n_workers = min(len(jobs), workers if workers is not None else (os.cpu_count() or 1))
    if n_workers <= 1:
        parts = [_mc_chunk(j) for j in jobs]
    else:
        with ProcessPoolExecutor(max_workers=n_workers) as ex:
            parts = list(ex.map(_mc_chunk, jobs))
    return [m for part in parts for m in part]


HUMAN_PROFILE_STEP_S = 10.0  # a human driver's reference speed changes direction this often
OUTAGE_WINDOW = (0.35, 0.65)  # an outage starts in this fraction of the time to the first entry


@dataclass(frozen=True)
class DeployedMonteCarlo:
    """What is randomised in :func:`deployed_monte_carlo` (see the module doc)."""

    network: NetworkModel = NetworkModel()
    clock_offset_ms: float = 50.0
    human_speed_mps: float = 1.0
    outage_fraction: float = 0.1
    outage_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.outage_fraction <= 1.0:
            raise ValueError(f"outage_fraction must be in [0, 1], got {self.outage_fraction}")
        for name in ("clock_offset_ms", "human_speed_mps", "outage_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")


def deployed_run_specs(scenario: Scenario, runs: int, mc: DeployedMonteCarlo, seed: int = 0) -> list[RunSpec]:
    """The randomised runs, a function of the seed alone."""
    rng = np.random.default_rng(seed)
    p0, v0 = random_initial_states(scenario, runs, rng)
    n = len(scenario.vehicles)
    entry = np.array([scenario.intersection.path(v.path).ca_entry for v in scenario.vehicles])
    specs = []
    for k in range(runs):
        offsets = tuple(float(x) for x in rng.uniform(-mc.clock_offset_ms, mc.clock_offset_ms, n))
        profiles: dict[str, tuple[tuple[float, float], ...]] = {}
        for i, vs in enumerate(scenario.vehicles):
            if vs.human and mc.human_speed_mps > 0:
                times = np.arange(0.0, scenario.duration_s + HUMAN_PROFILE_STEP_S, HUMAN_PROFILE_STEP_S)
                dv = rng.uniform(-mc.human_speed_mps, mc.human_speed_mps, times.size)
                dv[0] = 0.0  # it starts at its v0
                profiles[vs.whoami] = tuple(
                    (float(t), float(max(v0[k, i] + d, 0.0))) for t, d in zip(times, dv, strict=True)
                )
        outage = None
        if rng.random() < mc.outage_fraction:
            t_entry = float(np.min((entry - p0[k]) / np.maximum(v0[k], 0.1)))
            start = float(rng.uniform(*OUTAGE_WINDOW)) * t_entry
            outage = (start, mc.outage_s)
        specs.append(
            RunSpec(
                p0=tuple(float(x) for x in p0[k]),
                v0=tuple(float(x) for x in v0[k]),
                network=mc.network,
                clock_offsets_ms=offsets,
                outage=outage,
                human_profiles=profiles or None,
                seed=int(rng.integers(0, 2**31 - 1)),
            )
        )
    return specs


def _deployed_chunk(args: tuple[Scenario, LawConfig, Sequence[RunSpec]]) -> list[dict[str, Any]]:
    scenario, law, specs = args
    out = []
    for spec in specs:
        run = simulate_deployed(scenario, spec, law=law)
        m = compute_metrics(run.result)[0]
        rtts = sorted(x for tr in run.traces.values() for x in tr.rtt_ms)
        m.update(
            fallback=fallback_outcome(run),
            outage=spec.outage is not None,
            state_rtt_p50_ms=rtts[len(rtts) // 2] if rtts else None,
            clock_error_max_ms=max(
                (abs(tr.clock_error_ms) for tr in run.traces.values() if np.isfinite(tr.clock_error_ms)), default=None
            ),
            sim_s=run.sim_s,
            seed=spec.seed,
        )
        out.append(m)
    return out


def deployed_monte_carlo(
    scenario: Scenario,
    runs: int,
    mc: DeployedMonteCarlo | None = None,
    *,
    seed: int = 0,
    law_cfg: LawConfig | None = None,
    workers: int | None = None,
) -> list[dict[str, Any]]:
    """Per-run metrics (:func:`compute_metrics` plus ``fallback``, ``outage``, ``state_rtt_p50_ms``,
    ``clock_error_max_ms``) of ``runs`` randomised runs of the deployed code, in parallel processes."""
    cfg = law_cfg or LawConfig.from_mapping(scenario.law, source=scenario.source)
    specs = deployed_run_specs(scenario, runs, mc or DeployedMonteCarlo(), seed)
    n_workers = max(1, min(runs, workers if workers is not None else (os.cpu_count() or 1)))
    per = max(1, min(25, -(-runs // (4 * n_workers))))  # small chunks: the workers finish together
    jobs = [(scenario, cfg, specs[i : i + per]) for i in range(0, runs, per)]
    if n_workers <= 1:
        parts = [_deployed_chunk(j) for j in jobs]
    else:
        with ProcessPoolExecutor(max_workers=n_workers) as ex:
            parts = list(ex.map(_deployed_chunk, jobs))
    return [m for part in parts for m in part]

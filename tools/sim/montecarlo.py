"""Monte Carlo over randomised starts: chunks of runs simulated together, chunks in parallel processes."""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import numpy.typing as npt

from services.common.scenario import CommConfig, Scenario
from services.controller.law import LawConfig
from tools.analysis.metrics import compute_metrics
from tools.sim.ideal import random_initial_states, simulate

__all__ = ["monte_carlo"]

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

"""Closed-loop simulator: the paper scenario's metrics, Monte Carlo under delay, network model, CLI, plots."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from services.common.scenario import CommConfig, Scenario, ScenarioError
from services.controller.law import LawConfig, LawError
from tools.analysis.metrics import SimResult, compute_metrics, summarise_monte_carlo
from tools.analysis.plots import plot_crossing
from tools.sim import cli as sim_cli
from tools.sim.ideal import _comm_hold_indices, simulate
from tools.sim.montecarlo import monte_carlo

REPO = Path(__file__).resolve().parents[3]
SCENARIO = REPO / "scenarios" / "astazero.yaml"


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return Scenario.load(SCENARIO)


@pytest.fixture(scope="module")
def paper(scenario: Scenario) -> tuple[SimResult, dict]:
    res = simulate(scenario)
    return res, compute_metrics(res)[0]


def test_scenario_is_the_papers_table(scenario: Scenario) -> None:
    assert scenario.names == ["FH16", "XC90", "S90"]
    assert [v.p0 for v in scenario.vehicles] == [-220.0, -235.0, -250.0]
    assert [v.v0 for v in scenario.vehicles] == [10.0, 9.7, 9.8]
    assert [v.length for v in scenario.vehicles] == [7.8, 4.6, 4.6]
    assert [v.automation for v in scenario.vehicles] == ["human", "autonomous", "autonomous"]
    law = LawConfig.from_mapping(scenario.law)
    assert (law.alpha, law.h, law.r) == (0.1, 0.8, 10.0)
    assert scenario.intersection.conflict_area_m2 == pytest.approx(235.0, rel=1e-3)
    assert scenario.duration_s == 60.0 and all(abs(v.p0) <= scenario.r_cz for v in scenario.vehicles)


def test_paper_scenario_metrics(paper: tuple[SimResult, dict]) -> None:
    res, m = paper
    assert m["settled_before_ca"] is True
    assert m["settling_time_s"] is not None and m["settling_time_s"] < 20.0
    assert m["settling_time_s"] < m["first_ca_entry_s"]
    assert m["ca_conflicts"] == 0
    assert m["crossing_order"] == ["FH16", "XC90", "S90"]
    # the truck is first: its entry time is that of 213.3 m at 10 m/s
    assert m["first_ca_entry_s"] == pytest.approx((220.0 - 7.665) / 10.0, abs=0.02)
    # the human-driven truck holds its speed profile (constant 10 m/s) and is never actuated by the law
    np.testing.assert_allclose(res.v[:, 0, 0], 10.0)
    assert m["max_abs_accel"] <= 4.0 + 1e-9


def test_occupancy_matches_the_trajectories(paper: tuple[SimResult, dict]) -> None:
    res, m = paper
    t = res.t
    for i, occ in enumerate(m["ca_occupancy"]):
        p = res.p[:, 0, i]
        enter = t[np.argmax(p > res.ca_entry[i])]
        exit_ = t[np.argmax(p - res.length[i] > res.ca_exit[i])]
        assert occ["vehicle"] == res.names[i]
        assert occ["enter_s"] == pytest.approx(enter) and occ["exit_s"] == pytest.approx(exit_)
    occ = sorted(m["ca_occupancy"], key=lambda o: o["enter_s"])
    assert all(a["exit_s"] <= b["enter_s"] for a, b in zip(occ, occ[1:], strict=False))


def test_chain_topology(scenario: Scenario) -> None:
    m = compute_metrics(simulate(scenario, law_cfg=replace(LawConfig.from_mapping(scenario.law), topology="chain")))[0]
    assert m["ca_conflicts"] == 0 and m["crossing_order"] == ["FH16", "XC90", "S90"]
    # with prediction (removing the sample-and-hold bias) the chain settles too
    cfg = replace(LawConfig.from_mapping(scenario.law), topology="chain", predict=True)
    m = compute_metrics(simulate(scenario, law_cfg=cfg))[0]
    assert m["settled_before_ca"] and m["settling_time_s"] < 20.0 and m["ca_conflicts"] == 0


def test_conflicts_are_detected(scenario: Scenario) -> None:
    # two uncontrolled (human) vehicles 5 m apart at the same speed must overlap in the conflict area
    humans = tuple(replace(v, automation="human") for v in scenario.vehicles[:2])
    sc = replace(scenario, vehicles=humans)
    m = compute_metrics(simulate(sc, p0=[[-100.0, -105.0]], v0=[[10.0, 10.0]], duration_s=20.0))[0]
    assert m["ca_conflicts"] == 1
    m = compute_metrics(simulate(sc, p0=[[-100.0, -140.0]], v0=[[10.0, 10.0]], duration_s=20.0))[0]
    assert m["ca_conflicts"] == 0


def test_monte_carlo_at_70ms(scenario: Scenario) -> None:
    comm = replace(scenario.comm, delay_ms=70.0, jitter_ms=10.0)
    robust = replace(LawConfig.from_mapping(scenario.law), predict=True, eps_p=1.0, eps_v=0.5)
    runs = monte_carlo(scenario, 50, seed=7, law_cfg=robust, comm=comm, workers=1)
    summary = summarise_monte_carlo(runs)
    assert summary["runs"] == 50
    assert summary["runs_with_conflict"] == 0
    assert summary["settled_before_ca_rate"] >= 0.6
    exact = summarise_monte_carlo(monte_carlo(scenario, 50, seed=7, comm=comm, workers=1))
    # the exact law on delayed held data is biased (neighbours look behind): never better than the robust one
    assert exact["runs_with_conflict"] >= summary["runs_with_conflict"]


def test_comm_hold_model() -> None:
    rng = np.random.default_rng(0)
    dt = 0.01
    held = _comm_hold_indices(1000, 4, 3, dt, CommConfig(rate_hz=20.0, delay_ms=70.0), rng)
    steps = np.arange(1000)[:, None, None, None]
    age = (steps - held) * dt
    off = ~np.eye(3, dtype=bool)[None, None]
    late = age[200:][np.broadcast_to(off, age[200:].shape)]
    assert late.min() >= 0.07 - 1e-9 and late.max() <= 0.07 + 0.05 + dt + 1e-9
    assert (age[:, :, [0, 1, 2], [0, 1, 2]] == 0).all()  # own state always fresh
    lossy = _comm_hold_indices(1000, 4, 3, dt, CommConfig(delay_ms=70.0, loss=0.5), rng)
    assert (np.diff(lossy, axis=0) >= 0).all()  # sample and hold: never goes back to older data
    assert ((steps - lossy) * dt)[200:].max() > 0.2  # consecutive losses age the data


def test_cli_writes_metrics_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "out"
    rc = sim_cli.main(
        [
            str(SCENARIO),
            "--out",
            str(out),
            "--model",
            "ideal",
            "--delay-ms",
            "70",
            "--monte-carlo",
            "4",
            "--workers",
            "1",
        ]
    )
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("settling_time_s", "first_ca_entry_s", "settled_before_ca", "ca_occupancy", "ca_conflicts"):
        assert key in m
    assert {"crossing_order", "min_gap_m", "max_abs_accel"} <= set(m)
    assert m["comm"]["delay_ms"] == 70.0
    mc = m["monte_carlo"]
    assert mc["runs"] == 4 and {"runs_with_conflict", "settled_before_ca_rate", "settling_time_s"} <= set(mc)
    assert set(mc["settling_time_s"]) >= {"p50", "p95", "max"}
    for name in m["plots"]:
        assert (out / name).stat().st_size > 10_000
    assert sorted(m["plots"]) == ["phase_plane.png", "timeseries.png"]


def test_cli_bad_scenario(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    d = yaml.safe_load(SCENARIO.read_text())
    d["vehicles"][0]["p0"] = -400.0  # outside the cooperation zone
    d["intersection"] = str(REPO / "scenarios" / "astazero-intersection.yaml")
    bad.write_text(yaml.safe_dump(d))
    assert sim_cli.main([str(bad), "--out", str(tmp_path / "o"), "--model", "ideal", "--no-plots"]) == 2
    with pytest.raises(ScenarioError, match=r"vehicles\[0\]\.p0"):
        Scenario.load(bad)
    d["vehicles"][0]["p0"] = -220.0
    d["law"]["gain"] = 3
    bad.write_text(yaml.safe_dump(d))
    assert sim_cli.main([str(bad), "--out", str(tmp_path / "o"), "--model", "ideal", "--no-plots"]) == 2
    with pytest.raises(LawError, match=r"law\.gain"):
        LawConfig.from_mapping(Scenario.load(bad).law, source=str(bad))


def test_plots_from_recorded_arrays(tmp_path: Path) -> None:
    t = np.arange(0.0, 30.0, 0.1)
    p = np.stack([-100 + 10 * t, -130 + 10 * t, -160 + 10 * t], axis=1)
    v = np.full_like(p, 10.0)
    a = np.zeros_like(p)
    files = plot_crossing(t, p, v, a, ["A", "B", "C"], [7.8, 4.6, 4.6], -7.665, 7.665, tmp_path, prefix="rec_")
    assert [f.name for f in files] == ["rec_timeseries.png", "rec_phase_plane.png"]
    assert all(f.stat().st_size > 10_000 for f in files)

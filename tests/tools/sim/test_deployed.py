"""The deployed-code closed loop: the services' cores on a simulated clock, its network model, its Monte Carlo
and ``cic sim --model deployed``.  Nothing is mocked: every decision is the services' code."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest

from services.common.scenario import Scenario
from services.controller.law import ROBUST_LAW, LawConfig
from services.controller.safety import Mode
from tools.analysis.metrics import compute_metrics, summarise_monte_carlo
from tools.sim import cli as sim_cli
from tools.sim.deployed import NetworkModel, RunSpec, _Loop, _Pipe, fallback_outcome, simulate_deployed
from tools.sim.montecarlo import DeployedMonteCarlo, deployed_monte_carlo, deployed_run_specs

REPO = Path(__file__).resolve().parents[3]
SCENARIO = REPO / "scenarios" / "astazero.yaml"


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return Scenario.load(SCENARIO)


@pytest.fixture(scope="module")
def robust(scenario: Scenario) -> LawConfig:
    return LawConfig.from_mapping({**scenario.law, **ROBUST_LAW})


@pytest.mark.parametrize("rtt_ms", [0.0, 70.0, 200.0])
def test_the_paper_scenario_forms_before_the_conflict_area(
    scenario: Scenario, robust: LawConfig, rtt_ms: float
) -> None:
    """The paper's claim on the deployed code: settled (|e| < 0.5 m, |dv| < 0.1 m/s) before the first
    entry, one vehicle at a time in the platoon's order, at least r between them at every entry."""
    run = simulate_deployed(
        scenario, RunSpec(network=NetworkModel.state_rtt(rtt_ms, jitter_ms=10.0), seed=1), law=robust
    )
    m = compute_metrics(run.result)[0]
    assert m["settled_before_ca"], m["settling_time_s"]
    assert m["settling_time_s"] < 15.0
    assert m["ca_conflicts"] == 0
    assert m["crossing_order"] == ["FH16", "XC90", "S90"] == m["virtual_platoon_order"]
    assert m["min_gap_at_ca_entry_m"] >= robust.r
    assert fallback_outcome(run) == "none"
    # the formation alone kept them apart: the conflict-area guard never had to hold anyone back
    assert all(c.get("guard_engaged") == 0 for w, c in run.counters.items() if w != "hermes")
    # the RTT the vehicles measured: the network's plus the wait for Hermes' 20 Hz tick
    rtts = [x for tr in run.traces.values() for x in tr.rtt_ms]
    assert rtt_ms - 10.0 <= float(np.median(rtts)) <= rtt_ms + 10.0 + 50.0 + 5.0


def test_a_run_is_a_function_of_its_seed(scenario: Scenario, robust: LawConfig) -> None:
    spec = RunSpec(network=NetworkModel.state_rtt(70.0, jitter_ms=10.0, loss=0.05), duration_s=8.0, seed=3)
    a = simulate_deployed(scenario, spec, law=robust).result
    b = simulate_deployed(scenario, spec, law=robust).result
    c = simulate_deployed(scenario, RunSpec(network=spec.network, duration_s=8.0, seed=4), law=robust).result
    assert np.array_equal(a.p, b.p) and np.array_equal(a.u, b.u)
    assert not np.array_equal(a.u, c.u)  # other tick phases, other jitter


def test_uplink_and_downlink_are_separate_and_clock_offsets_are_estimated(
    scenario: Scenario, robust: LawConfig
) -> None:
    offsets = (40.0, -50.0, 15.0)
    spec = RunSpec(
        network=NetworkModel(uplink_ms=60.0, downlink_ms=10.0, jitter_ms=5.0),
        clock_offsets_ms=offsets,
        duration_s=8.0,
        seed=2,
    )
    run = simulate_deployed(scenario, spec, law=robust)
    for tr in run.traces.values():
        assert 65.0 <= float(np.median(tr.rtt_ms)) <= 70.0 + 50.0 + 5.0
        # an asymmetric path biases NTP's estimate by half the asymmetry, (60 - 10) / 2 = 25 ms, and no more
        assert abs(tr.clock_error_ms) <= 25.0 + 5.0
        assert abs(tr.clock_error_ms) >= 15.0
    sym = simulate_deployed(
        scenario,
        RunSpec(network=NetworkModel.state_rtt(70.0, jitter_ms=5.0), clock_offsets_ms=offsets, duration_s=8.0, seed=2),
        law=robust,
    )
    for w, tr in sym.traces.items():
        assert abs(tr.clock_error_ms) <= 5.0, w


def test_an_outage_sends_the_platoon_to_fallback_for_the_controllers_reason(
    scenario: Scenario, robust: LawConfig
) -> None:
    run = simulate_deployed(scenario, RunSpec(network=NetworkModel(), outage=(12.0, 1.0), seed=5), law=robust)
    assert fallback_outcome(run) == "recovered"
    xc90 = run.traces["XC90"]
    changes = list(zip(xc90.modes, xc90.reasons, strict=True))
    fallbacks = [(t, r) for (t, mode), r in changes if mode == Mode.FALLBACK and t > 5.0]
    assert len(fallbacks) == 1 and 12.0 < fallbacks[0][0] < 12.0 + 0.5
    assert "link inactive" in fallbacks[0][1] or "stale data from" in fallbacks[0][1]
    back = [t for (t, mode), _ in changes if mode == Mode.COOPERATIVE and t > fallbacks[0][0]]
    assert back and 13.0 < back[0] < 13.5  # cooperative again once the link is back
    m = compute_metrics(run.result)[0]
    assert m["ca_conflicts"] == 0


def _through_pipe(loss: float, outage: tuple[float, float] | None, seed: int = 1) -> list[tuple[float, float]]:
    """(sent, delivered) of 200 messages, one every 10 ms, through one pipe: 35 ms +- 10 ms."""
    loop = _Loop()
    loop.t = 0.0
    got: list[tuple[float, float]] = []
    pipe = _Pipe(loop, 0.035, 0.010, loss, 0.2, random.Random(seed), outage=outage)
    for k in range(200):
        loop.at(k * 0.01, lambda k=k: pipe.send(lambda: got.append((k * 0.01, loop.t))))
    loop.run_until(10.0, lambda: False)
    return got


def test_the_tcp_pipe_keeps_order_and_turns_loss_into_delay() -> None:
    clean = _through_pipe(0.0, None)
    assert [s for s, _ in clean] == sorted(s for s, _ in clean) and len(clean) == 200
    assert all(0.025 - 1e-9 <= d - s <= 0.045 + 1e-9 for s, d in clean)
    lossy = _through_pipe(0.05, None)
    assert [s for s, _ in lossy] == [s for s, _ in clean]  # in order, none lost
    late = [d - s for s, d in lossy if d - s > 0.045 + 1e-9]
    assert late and max(late) >= 0.2 + 0.025  # a retransmission, one RTO later
    assert all(d2 >= d1 for (_, d1), (_, d2) in zip(lossy, lossy[1:], strict=False))  # head-of-line blocking


def test_the_tcp_pipe_holds_what_is_sent_during_an_outage_until_it_ends() -> None:
    got = _through_pipe(0.0, (1.0, 0.5))
    assert len(got) == 200
    held = [(s, d) for s, d in got if 1.0 - 0.045 <= s < 1.5]
    assert held and all(d >= 1.5 + 0.035 - 1e-9 for s, d in held if s >= 1.0)
    assert all(d - s <= 0.045 + 1e-9 for s, d in got if s < 1.0 - 0.045 or s >= 1.5 + 0.02)


def test_monte_carlo_specs_are_random_as_specified(scenario: Scenario) -> None:
    mc = DeployedMonteCarlo(network=NetworkModel.state_rtt(70.0), clock_offset_ms=50.0, outage_fraction=0.1)
    specs = deployed_run_specs(scenario, 400, mc, seed=11)
    assert specs == deployed_run_specs(scenario, 400, mc, seed=11)
    p0 = np.array([s.p0 for s in specs])
    v0 = np.array([s.v0 for s in specs])
    assert p0.min() >= -290.0 and p0.max() <= -200.0 and v0.min() >= 8.0 and v0.max() <= 12.0
    offs = np.array([s.clock_offsets_ms for s in specs])
    assert np.abs(offs).max() <= 50.0 and np.abs(offs).max() > 45.0
    outages = [s.outage for s in specs if s.outage is not None]
    assert 20 <= len(outages) <= 60  # 10 % of 400
    assert all(d == 1.0 and 3.0 < t0 < 20.0 for t0, d in outages)
    truck = [s.human_profiles["FH16"] for s in specs if s.human_profiles]
    assert len(truck) == 400
    for prof, v in zip(truck, v0[:, 0], strict=True):
        speeds = np.array([x for _, x in prof])
        assert speeds[0] == v and np.abs(speeds - v).max() <= 1.0 and np.ptp(speeds) > 0.1
    assert len({s.seed for s in specs}) == 400


def test_deployed_monte_carlo_in_parallel_is_the_same_as_in_series(scenario: Scenario, robust: LawConfig) -> None:
    mc = DeployedMonteCarlo(network=NetworkModel.state_rtt(70.0, jitter_ms=10.0), outage_fraction=0.5)
    two = deployed_monte_carlo(scenario, 4, mc, seed=3, law_cfg=robust, workers=2)
    one = deployed_monte_carlo(scenario, 4, mc, seed=3, law_cfg=robust, workers=1)
    assert [m["ca_occupancy"] for m in one] == [m["ca_occupancy"] for m in two]
    s = summarise_monte_carlo(two)
    assert s["runs"] == 4 and s["runs_with_conflict"] == 0
    assert s["conflict_probability_upper_95"] == pytest.approx(1 - 0.05 ** (1 / 4))
    assert sum(s["fallback_outcomes"].values()) == 4
    assert s["outage_runs"] == sum(m["outage"] for m in two)
    assert 70.0 <= s["state_rtt_p50_ms_median"] <= 130.0


def test_the_summary_counts_runs_not_all_crossed_and_crossings_out_of_platoon_order() -> None:
    base = {"settling_time_s": None, "settled_before_ca": False, "min_gap_m": 20.0, "ca_conflicts": 0}
    both = [{"exit_s": 3.0}, {"exit_s": 6.0}]
    ok = {**base, "ca_occupancy": both, "crossing_order": ["A", "B"], "virtual_platoon_order": ["A", "B"]}
    swapped = {**ok, "crossing_order": ["B", "A"]}  # B let pass first
    stuck = {**ok, "ca_occupancy": [{"exit_s": 3.0}, {"exit_s": None}], "crossing_order": ["A"]}
    s = summarise_monte_carlo([ok, swapped, stuck])
    assert (s["runs_not_all_crossed"], s["runs_crossed_out_of_platoon_order"]) == (1, 1)


def test_cli_runs_the_deployed_code_by_default(tmp_path: Path) -> None:
    out = tmp_path / "out"
    rc = sim_cli.main(
        [str(SCENARIO), "--out", str(out), "--delay-ms", "70", "--jitter-ms", "10", "--monte-carlo", "2"]
        + ["--workers", "2", "--no-plots"]
    )
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["model"] == "deployed"
    assert (m["network"]["uplink_ms"], m["network"]["downlink_ms"], m["network"]["jitter_ms"]) == (35.0, 35.0, 10.0)
    assert m["law"]["predict"] and m["law"]["j_max"] == ROBUST_LAW["j_max"]  # the demo's settings
    assert m["settled_before_ca"] and m["ca_conflicts"] == 0
    assert m["state_rtt_ms_measured"]["p50"] >= 60.0
    mc = m["monte_carlo"]
    assert mc["runs"] == 2 and "fallback_outcomes" in mc and mc["clock_offset_ms"] == 50.0
    assert sim_cli.main([str(SCENARIO), "--out", str(out), "--loss", "1.5", "--no-plots"]) == 2

"""The metrics' comparisons: the live run against the deployed-code simulation, and the conflict bound."""

from __future__ import annotations

import pytest

from tools.analysis.metrics import agreement, binomial_upper_bound

SIM = {  # the deployed-code simulation of the paper scenario at 70 ms (tests/tools/demo runs the real one)
    "crossing_order": ["FH16", "XC90", "S90"],
    "settled_before_ca": True,
    "settling_time_s": 13.0,
    "spacing_error_at_ca_entry_m": [-0.0005, 0.0125],
}


def test_runs_that_agree() -> None:
    live = SIM | {"settling_time_s": 12.95, "spacing_error_at_ca_entry_m": [0.02, -0.15]}
    assert agreement(live, SIM) == []


def test_the_discrepancy_the_demo_had_fails_the_agreement() -> None:
    """The demo as it was: XC90 held +0.85 m behind its slot until the conflict area (every neighbour
    predicted twice), so the spacing errors never all came below 0.5 m, while the simulation settled."""
    live = SIM | {"settled_before_ca": False, "settling_time_s": None, "spacing_error_at_ca_entry_m": [0.85, 0.02]}
    found = agreement(live, SIM)
    assert len(found) == 2
    assert found[0].startswith("settled before the conflict area: live None s, simulated 13.0 s")
    assert found[1] == "spacing error of follower 1 at the first entry: live 0.85 m, simulated -0.0005 m"


def test_order_settling_time_and_missing_entries_are_each_a_disagreement() -> None:
    assert agreement(SIM | {"crossing_order": ["XC90", "FH16", "S90"]}, SIM) == [
        "crossing order: live ['XC90', 'FH16', 'S90'], simulated ['FH16', 'XC90', 'S90']"
    ]
    assert agreement(SIM | {"settling_time_s": 14.2}, SIM) == [
        "settling time: live 14.20 s, simulated 13.00 s (more than 1 s apart)"
    ]
    assert agreement(SIM | {"settling_time_s": 14.2}, SIM, settling_s=1.5) == []
    assert len(agreement(SIM | {"spacing_error_at_ca_entry_m": None}, SIM)) == 1  # nobody entered


def test_the_conflict_bound_is_clopper_pearsons() -> None:
    assert binomial_upper_bound(0, 1000) == pytest.approx(1 - 0.05 ** (1 / 1000))  # 0.30 %
    assert binomial_upper_bound(0, 1000) == pytest.approx(0.002991, abs=1e-6)
    assert binomial_upper_bound(1, 1000) == pytest.approx(0.004735, abs=1e-6)  # tables: 0.4735 %
    assert binomial_upper_bound(5, 100) == pytest.approx(0.10225, abs=1e-5)
    assert binomial_upper_bound(3, 3) == 1.0 and binomial_upper_bound(0, 0) == 1.0
    assert binomial_upper_bound(0, 1000, 0.99) == pytest.approx(1 - 0.01 ** (1 / 1000))

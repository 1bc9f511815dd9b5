"""The metrics' comparisons: the live run against the deployed-code simulation, and the conflict bound."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from services.controller.law import LawConfig
from tools.analysis.metrics import (
    UNSETTLED_BY,
    SimResult,
    agreement,
    binomial_upper_bound,
    compute_metrics,
    summarise_monte_carlo,
)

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


def _two_vehicles(
    *,
    follower_off_m: float = 0.0,
    follower_dv: float = 0.0,
    order: tuple[int, int] = (0, 1),
    ca_entry: float = -5.0,
    accel: float = 0.0,
) -> SimResult:
    """A leader from 10 m/s at ``accel`` and a follower at its gap (r + h v + L, v its own speed) behind,
    ``follower_off_m`` nearer and ``follower_dv`` faster (level with its gap at 19 s), on one axis for 30 s;
    the conflict area starts at ``ca_entry``."""
    cfg = LawConfig()
    t = np.arange(0.0, 30.0, 0.1)
    length = np.array([4.0, 4.0])
    v_lead = 10.0 + accel * t
    p_lead = -200.0 + 10.0 * t + 0.5 * accel * t**2
    v_fol = v_lead - cfg.h * accel + follower_dv  # in formation the gap follows the speed: dv = -h a
    gap = cfg.r + cfg.h * v_fol + length[0]
    p_fol = p_lead - gap + follower_off_m + follower_dv * (t - 19.0)  # the leader enters at 19.5 s (a = 0)
    p = np.stack([p_lead, p_fol], axis=1)[:, None, :]
    v = np.stack([v_lead, v_fol], axis=1)[:, None, :]
    return SimResult(
        t=t,
        p=p,
        v=v,
        a=np.full_like(v, accel),
        u=np.zeros_like(v),
        order=np.array([order], dtype=np.intp),
        names=["lead", "follow"],
        length=length,
        human=np.array([False, False]),
        ca_entry=np.array([ca_entry, ca_entry]),
        ca_exit=np.array([ca_entry + 20.0, ca_entry + 20.0]),
        p0=p[:1, :, :].reshape(1, 2),
        v0=v[:1, :, :].reshape(1, 2),
        law=cfg,
    )


@pytest.mark.parametrize(
    ("kwargs", "why"),
    [
        ({}, None),
        ({"follower_off_m": 2.0}, "spacing"),
        # 0.15 m/s faster all along: the error is within 0.5 m around the entry, the speeds are not common
        ({"follower_dv": 0.15, "follower_off_m": 0.0}, "speed"),
        ({"order": (1, 0)}, "order"),
        ({"ca_entry": 500.0}, "no_entry"),
    ],
)
def test_an_unsettled_run_says_what_held_it_back(kwargs: dict[str, Any], why: str | None) -> None:
    m = compute_metrics(_two_vehicles(**kwargs))[0]
    assert m["unsettled_by"] == why, m
    assert m["settled_before_ca"] is (why is None)
    s = summarise_monte_carlo([m, compute_metrics(_two_vehicles())[0]])
    assert sum(s["unsettled_by"].values()) == (why is not None) and set(s["unsettled_by"]) == set(UNSETTLED_BY)


def test_a_formation_that_follows_a_change_of_speed_is_formed_though_its_speeds_differ() -> None:
    """Both slowing at 0.15 m/s^2 in formation: the follower is h a = 0.12 m/s slower all along (its gap
    shrinks with its speed), the spacing error stays 0: formed, not settled.  A follower 0.15 m/s faster at
    a constant speed is neither: its spacing error changes at 0.15 m/s."""
    m = compute_metrics(_two_vehicles(accel=-0.15))[0]
    assert m["speed_difference_at_ca_entry_mps"][0] == pytest.approx(0.12, abs=1e-6)
    assert not m["settled_before_ca"] and m["unsettled_by"] == "speed"
    assert m["formed_before_ca"] and m["formation_time_s"] == 0.0
    m = compute_metrics(_two_vehicles(follower_dv=0.15))[0]
    assert not m["settled_before_ca"] and not m["formed_before_ca"] and m["formation_time_s"] is None
    m = compute_metrics(_two_vehicles())[0]
    assert m["settled_before_ca"] and m["formed_before_ca"]
    s = summarise_monte_carlo([compute_metrics(_two_vehicles(accel=-0.15))[0], m])
    assert s["settled_before_ca_rate"] == 0.5 and s["formed_before_ca_rate"] == 1.0

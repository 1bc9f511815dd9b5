"""The demo's verdict: PASS only when the paper's claim held, and every part that failed is named."""

from __future__ import annotations

from tools.demo.report import verdict


def test_the_demo_verdict_is_the_papers_claim_and_names_every_part_that_failed() -> None:
    occ = [{"vehicle": w, "enter_s": t, "exit_s": t + 2.0} for w, t in (("FH16", 20.0), ("XC90", 23.0), ("S90", 26.0))]
    good = {
        "crossing_order": ["FH16", "XC90", "S90"],
        "expected_order": ["FH16", "XC90", "S90"],
        "ca_conflicts": 0,
        "ca_occupancy": occ,
        "law": {"r": 10.0},
        "settled_before_ca": True,
        "settling_time_s": 11.3,
        "first_ca_entry_s": 20.0,
        "min_gap_at_ca_entry_m": 17.9,
        "spacing_error_at_ca_entry_m": [0.02, -0.01],
        "speed_difference_at_ca_entry_mps": [0.01, 0.0],
    }
    ok, why = verdict(good)
    assert ok and "settled before the conflict area (at 11.3 s, first entry 20.0 s)" in why and "17.90 m" in why
    assert verdict(good | {"ca_conflicts": 1}) == (False, "1 conflict-area overlap(s)")
    ok, why = verdict(good | {"crossing_order": ["FH16", "S90", "XC90"]})
    assert not ok and why == "crossing order FH16 > S90 > XC90, expected FH16 > XC90 > S90"
    stuck = [dict(o) for o in occ]
    stuck[2]["exit_s"] = None  # S90 entered and stopped inside
    ok, why = verdict(good | {"ca_occupancy": stuck})
    assert not ok and why == "not crossed: S90"
    # crossed in order, one at a time, but the formation was not there: the claim failed, and why
    unsettled = good | {"settled_before_ca": False, "settling_time_s": None, "spacing_error_at_ca_entry_m": [0.85, 0.1]}
    ok, why = verdict(unsettled)
    assert not ok and why.startswith("not settled before the conflict area") and "+0.85" in why
    ok, why = verdict(good | {"min_gap_at_ca_entry_m": 8.0})
    assert not ok and why == "min gap at conflict-area entry 8.00 m < r = 10 m"
    # every failure is named, not only the first
    ok, why = verdict(unsettled | {"ca_conflicts": 2, "min_gap_at_ca_entry_m": 3.0})
    assert not ok and why.count(";") == 2 and "2 conflict-area overlap(s)" in why and "3.00 m" in why

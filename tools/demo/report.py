"""What a ``cic demo`` run showed: ``metrics.json`` and the figures from its recordings (:func:`analyse`), and
whether the paper's claim held (:func:`verdict`).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from services.common import lan
from tools.demo.plan import DemoPlan

__all__ = ["analyse", "verdict"]


def _expected_order(scenario: Any) -> list[str]:
    from services.controller.platoon import MemberInfo, virtual_platoon_order

    infos = [
        MemberInfo(v.whoami, v.p0, v.length, float(scenario.intersection.path(v.path).ca_exit))
        for v in scenario.vehicles
    ]
    return list(virtual_platoon_order(infos))


def analyse(
    scenario: Any, plan: DemoPlan, *, wall_s: float, plots: bool = True, sites: dict[str, Any] | None = None
) -> dict[str, Any]:
    """metrics.json and the figures from the recordings; returns the metrics.

    The analysis is ``cic report --scenario``'s (:mod:`tools.analysis.report`: the same reading, the same
    identification of each recording's vehicle, the same metrics and figures); the run's own facts are added
    (the emulated link, wall time, time scale, the expected order, each vehicle's CID and, with ``sites``,
    its Hermes site and what NATS added to the state RTT, :func:`tools.demo.sites.nats_extra`)."""
    from services.controller.law import LawConfig
    from tools.analysis.report import analyse_recordings, identify, read_tracks

    recs = [plan.rec_file(v) for v in plan.vehicles]
    for rec in recs:
        if not rec.exists():
            raise ValueError(f"no recording {rec}")
    tracks = read_tracks(recs, gnss_id=lan.GNSS, can_id=lan.CAN, controller_id=lan.CONTROLLER)
    vehicles = identify(recs, tracks, scenario.intersection, scenario=scenario)
    for rv, v in zip(vehicles, plan.vehicles, strict=True):
        if rv.vehicle.whoami != v.whoami:
            raise ValueError(f"{rv.recording} is {v.whoami}'s recording, but holds {rv.vehicle.whoami}'s track")
    law = LawConfig.from_mapping(scenario.law, source=scenario.source)
    common = analyse_recordings(vehicles, tracks, scenario.intersection, law, plan.out, name=scenario.name, plots=plots)
    metrics: dict[str, Any] = {
        **common,
        "gnss_proxy": plan.gnss,
        "comm": {
            "hermes": "cic hermes (local)"
            if sites is None
            else f"{sites['count']} cic hermes sites on one nats-server (local)",
            "link": {**dataclasses.asdict(plan.link), "emulated": plan.link.emulated},
            **common["comm"],
        },
        "wall_time_s": round(wall_s, 3),
        "time_scale": plan.time_scale,
        "expected_order": _expected_order(scenario),
        "hermes_log": plan.hermes_log().name if sites is None else sites["hermes_logs"][0],
    }
    if sites is not None:
        metrics["sites"] = sites
    for v in plan.vehicles:
        site = {"site": plan.site_of(v.whoami).name} if plan.multi_site else {}
        metrics["vehicles"][v.whoami] = {"cid": v.cid, **site, **metrics["vehicles"][v.whoami]}
    text = json.dumps(metrics, indent=2, allow_nan=False)  # strict JSON, as cic report writes it
    (plan.out / "metrics.json").write_text(text, encoding="utf-8")
    return metrics


def verdict(metrics: dict[str, Any]) -> tuple[bool, str]:
    """Pass only if the paper's claim held: every vehicle crossed, in the expected order, one at a time;
    settled before the first entry into the conflict area; every follower at least r behind its
    predecessor when it entered.  Returns (ok, what held or every part that failed)."""
    order, expected = metrics.get("crossing_order") or [], metrics.get("expected_order") or []
    conflicts = metrics.get("ca_conflicts")
    r = float((metrics.get("law") or {}).get("r", 0.0))
    failed: list[str] = []
    stuck = [
        o["vehicle"] for o in metrics.get("ca_occupancy") or [] if o.get("enter_s") is None or o.get("exit_s") is None
    ]
    if stuck:
        failed.append(f"not crossed: {', '.join(stuck)}")
    if order != expected:
        failed.append(f"crossing order {' > '.join(order) or '-'}, expected {' > '.join(expected)}")
    if conflicts != 0:
        failed.append(f"{conflicts} conflict-area overlap(s)")
    entry = metrics.get("first_ca_entry_s")
    if not metrics.get("settled_before_ca"):
        e = metrics.get("spacing_error_at_ca_entry_m") or []
        dv = metrics.get("speed_difference_at_ca_entry_mps") or []
        at = (
            f" (at the first entry, {entry:.1f} s: spacing errors {', '.join(f'{x:+.2f}' for x in e)} m, "
            f"speed differences {', '.join(f'{x:+.2f}' for x in dv)} m/s)"
            if entry is not None
            else ""
        )
        failed.append("not settled before the conflict area: |e| < 0.5 m and |dv| < 0.1 m/s did not hold" + at)
    gap = metrics.get("min_gap_at_ca_entry_m")
    if gap is None or gap < r:
        failed.append(f"min gap at conflict-area entry {'-' if gap is None else f'{gap:.2f}'} m < r = {r:g} m")
    if failed:
        return False, "; ".join(failed)
    return True, (
        f"all {len(order)} crossed in order {' > '.join(order)}, no conflict-area overlap, settled before the "
        f"conflict area (at {metrics['settling_time_s']:.1f} s, first entry {entry:.1f} s), min gap at entry "
        f"{gap:.2f} m >= r = {r:g} m"
    )

"""What a ``cic demo`` run showed: ``metrics.json`` and the figures from its recordings (:func:`analyse`), and
whether the paper's claim held (:func:`verdict`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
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


def analyse(scenario: Any, plan: DemoPlan, *, wall_s: float, plots: bool = True) -> dict[str, Any]:
    """metrics.json and the figures from the recordings; returns the metrics."""
    from services.controller.law import LawConfig
    from tools.analysis.recordings import crossing_metrics, load_track

    tracks = []
    for v in plan.vehicles:
        rec = plan.rec_file(v)
        if not rec.exists():
            raise ValueError(f"no recording {rec}")
        path_name = v.path
        tracks.append(
            load_track(
                rec,
                v.whoami,
                lambda la, lo, pn=path_name: scenario.intersection.path_position(pn, la, lo),
                gnss_id=lan.GNSS,
                can_id=lan.CAN,
                controller_id=lan.CONTROLLER,
            )
        )
    crossing = crossing_metrics(scenario, tracks)
    law = LawConfig.from_mapping(scenario.law, source=scenario.source)
    rates = {tr.whoami: _rate_hz(tr.update_t) for tr in tracks}
    rtts = {tr.whoami: _rtt_summary(tr.rtt_ms) for tr in tracks}
    measured_rates = sorted(r for r in rates.values() if r is not None)
    measured_rtts = sorted(float(r["p50"]) for r in rtts.values() if r["p50"] is not None)
    metrics: dict[str, Any] = {
        "scenario": scenario.name,
        "gnss_proxy": plan.gnss,
        "law": {k: getattr(law, k) for k in law.__dataclass_fields__},
        "comm": {
            "hermes": "cic hermes (local)",
            "link": {**dataclasses.asdict(plan.link), "emulated": plan.link.emulated},
            # what the vehicles saw: traffic updates on their LAN, and comm_5g's state RTT (scenario time)
            "update_rate_hz_measured": measured_rates[len(measured_rates) // 2] if measured_rates else None,
            "state_rtt_ms_measured": measured_rtts[len(measured_rtts) // 2] if measured_rtts else None,
        },
        "source": "recordings",
        **crossing.metrics,
        "wall_time_s": round(wall_s, 3),
        "time_scale": plan.time_scale,
        "expected_order": _expected_order(scenario),
        "vehicles": {
            tr.whoami: {
                "cid": v.cid,
                "recording": plan.rec_file(v).name,
                "envelopes": tr.envelopes,
                "positions": len(tr.pos_t),
                "state_rtt_ms": rtts[tr.whoami],
                "update_rate_hz": rates[tr.whoami],
                "modes": [{"t": round(t - crossing.t0, 3), "mode": m} for t, m in tr.modes][:50],
            }
            for tr, v in zip(tracks, plan.vehicles, strict=True)
        },
        "hermes_log": "hermes.log",
    }
    if plots:
        from tools.analysis.plots import plot_crossing

        names = [vs.whoami for vs in scenario.vehicles]
        files = plot_crossing(
            crossing.t,
            crossing.p,
            crossing.v,
            crossing.a,
            names,
            [vs.length for vs in scenario.vehicles],
            [float(scenario.intersection.path(vs.path).ca_entry) for vs in scenario.vehicles],
            [float(scenario.intersection.path(vs.path).ca_exit) for vs in scenario.vehicles],
            plan.out,
            order=crossing.order,
            law_cfg=law,
            human=[vs.human for vs in scenario.vehicles],
            title=f"recorded: virtual platoon {' > '.join(names[i] for i in crossing.order)}",
        )
        metrics["plots"] = [f.name for f in files]
    with open(plan.out / "metrics.json", "w", encoding="utf-8") as fh:
        json.dump(metrics, fh, indent=2)
    return metrics


def _rate_hz(times: Sequence[float]) -> float | None:
    """Messages per (scenario) second over the recording."""
    if len(times) < 2:
        return None
    span = max(times) - min(times)
    return round((len(times) - 1) / span, 3) if span > 0 else None


def _rtt_summary(values: Sequence[float]) -> dict[str, float | int | None]:
    if not values:
        return {"count": 0, "p50": None, "p99": None, "max": None}
    from services.common.stats import percentile

    srt = sorted(values)
    return {
        "count": len(srt),
        "p50": round(percentile(srt, 50), 3),
        "p99": round(percentile(srt, 99), 3),
        "max": round(srt[-1], 3),
    }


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

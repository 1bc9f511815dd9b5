"""Paper metrics of crossing runs (simulated or recorded): settling, conflict-area occupancy, gaps, chatter.

:class:`SimResult` holds the time series of a batch of runs on one time base; :func:`compute_metrics` turns
it into the keys of ``metrics.json`` (the same for ``cic sim``, ``cic demo`` and ``cic report``), and
:func:`summarise_monte_carlo` aggregates many runs.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from services.common.stats import percentile
from services.controller import law
from services.controller.law import LawConfig

__all__ = [
    "SETTLE_SPACING_M",
    "SETTLE_SPEED_MPS",
    "UNSETTLED_BY",
    "SimResult",
    "agreement",
    "binomial_upper_bound",
    "compute_metrics",
    "spacing_error_series",
    "summarise_monte_carlo",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

SETTLE_SPACING_M = 0.5
SETTLE_SPEED_MPS = 0.1
#: why a run did not settle before the conflict area (``unsettled_by``): it crossed in another order than
#: its platoon's (a yield to a human-driven follower), a spacing error was 0.5 m or more at the last
#: unsettled sample, only a speed difference was 0.1 m/s or more there, or no vehicle entered the area
UNSETTLED_BY = ("order", "spacing", "speed", "no_entry")
FORMATION_RATE_WINDOW_S = 0.5  # the spacing errors' rate is their change over this window
STEADY_WINDOW_S = 5.0  # chatter metrics over this window before the first conflict-area entry


@dataclass
class SimResult:
    """Time series of a (batch of) simulation(s), in scenario vehicle order."""

    t: FloatArray  # (S,)
    p: FloatArray  # (S, K, N) path positions of the fronts
    v: FloatArray  # (S, K, N)
    a: FloatArray  # (S, K, N) actual accelerations
    u: FloatArray  # (S, K, N) commands (human: driver model)
    order: IntArray  # (K, N) vehicle indices in virtual platoon order
    names: list[str]
    length: FloatArray  # (N,)
    human: BoolArray  # (N,)
    ca_entry: FloatArray  # (N,)
    ca_exit: FloatArray  # (N,)
    p0: FloatArray  # (K, N)
    v0: FloatArray  # (K, N)
    law: LawConfig
    wall_s: float = 0.0


def _first_true(mask: BoolArray, axis: int = 0) -> IntArray:
    """Index of the first True along ``axis`` (``-1`` where never)."""
    idx = np.argmax(mask, axis=axis)
    return np.where(mask.any(axis=axis), idx, -1)


def spacing_error_series(res: SimResult) -> tuple[FloatArray, FloatArray]:
    """Spacing errors and speed differences to the predecessor, ``(S, K, N-1)``, in platoon order."""
    kk = np.arange(res.order.shape[0])[:, None]
    p = res.p[:, kk, res.order]
    v = res.v[:, kk, res.order]
    e = law.spacing_errors(p, v, res.length[res.order], res.law, res.human[res.order])
    dv = v[..., 1:] - v[..., :-1]
    return e, dv


def compute_metrics(res: SimResult) -> list[dict[str, Any]]:
    """Per-run metrics, one dict per run.

    * ``settling_time_s``: from then until the first vehicle enters the conflict area, every spacing error
      is below 0.5 m and every speed difference to the predecessor below 0.1 m/s (None: not settled).
    * ``first_ca_entry_s``, ``settled_before_ca``; ``unsettled_by`` (None if settled): what held the run
      back at the first entry, one of :data:`UNSETTLED_BY`.
    * ``formation_time_s`` / ``formed_before_ca``: the same with the spacing errors' rate of change in place
      of the speed differences (|e| < 0.5 m and |de/dt| < 0.1 m/s).  At a constant speed the two agree; a
      formation that follows a human-driven member changing speed at ``a`` has speed differences of
      ``h_k a`` by its own definition (the gap grows with the follower's speed), so it is formed, not settled.
    * ``ca_occupancy``: ``[{vehicle, enter_s, exit_s}]``, occupied while front > ca_entry and rear
      (front - length) < ca_exit; ``ca_conflicts``: overlapping pairs; ``crossing_order``;
      ``virtual_platoon_order``.
    * ``min_gap_m``: smallest *virtual* bumper-to-bumper gap (path positions, vehicles on different roads,
      so negative at the start is possible) to the predecessor while the follower is before its exit;
      ``min_gap_at_ca_entry_m``: the same when the follower's front enters the conflict area (conflict-free
      needs more than the conflict-area length).
    * ``max_abs_accel`` (actuated vehicles), ``steady_accel_rms`` / ``steady_jerk_rms``: chatter in the
      5 s before the first entry.
    * ``spacing_error_at_ca_entry_m`` / ``speed_difference_at_ca_entry_mps``: each follower's spacing error
      and speed difference to its predecessor (platoon order) at the first entry into the conflict area.
    """
    t = res.t
    s_len = t.shape[0]
    dt = float(t[1] - t[0]) if s_len > 1 else 0.0
    k, n = res.order.shape
    front_in = res.p > res.ca_entry  # (S, K, N)
    rear_out = res.p - res.length > res.ca_exit
    s_enter = _first_true(front_in)  # (K, N)
    s_exit = _first_true(rear_out)
    enter_s = np.where(s_enter >= 0, s_enter * dt, np.nan)
    exit_s = np.where(s_exit >= 0, s_exit * dt, np.where(s_enter >= 0, np.inf, np.nan))
    first_entry = np.where(
        np.isnan(enter_s).all(axis=1), np.nan, np.nanmin(np.where(np.isnan(enter_s), np.inf, enter_s), axis=1)
    )
    s_first = np.where(
        np.isfinite(first_entry), np.round(np.nan_to_num(first_entry, posinf=0) / max(dt, 1e-12)), s_len - 1
    )
    s_first = s_first.astype(np.intp)
    # conflicts: overlapping occupancy intervals [enter, exit)
    en = np.where(np.isnan(enter_s), np.inf, enter_s)
    ex = np.where(np.isnan(exit_s), np.inf, exit_s)
    overlap = (en[:, :, None] < ex[:, None, :]) & (en[:, None, :] < ex[:, :, None]) & np.isfinite(en)[:, :, None]
    overlap &= np.isfinite(en)[:, None, :]
    iu = np.triu_indices(n, 1)
    conflicts = overlap[:, iu[0], iu[1]].sum(axis=1)
    # settling: all spacing errors < 0.5 m and speed differences < 0.1 m/s from then until the first entry
    e, dv = spacing_error_series(res)
    close: BoolArray = np.asarray((np.abs(e) < SETTLE_SPACING_M).all(axis=-1))  # (S, K)
    ok: BoolArray = close & np.asarray((np.abs(dv) < SETTLE_SPEED_MPS).all(axis=-1))
    steps_idx = np.arange(s_len)[:, None]

    def held_from(ok_sk: BoolArray) -> tuple[IntArray, BoolArray]:
        """The last sample up to the first entry at which ``ok_sk`` fails (-1: none), and whether that is
        before the entry."""
        bad = ~ok_sk & (steps_idx <= s_first[None, :])
        last = np.where(bad.any(axis=0), s_len - 1 - np.argmax(bad[::-1], axis=0), -1)
        return last, last < s_first

    last_bad, settled = held_from(ok)
    settling = np.where(settled, (last_bad + 1) * dt, np.nan)
    # the formation of the law's own coordinates: |e| and its rate |de/dt| = |dv + h_k a_k| (over
    # FORMATION_RATE_WINDOW_S); the same as ``settled`` at a constant speed, but while a human-driven member
    # changes speed the formation itself asks for dv = -h_k a_k, which the 0.1 m/s test above refuses
    half = max(1, int(round(FORMATION_RATE_WINDOW_S / 2 / max(dt, 1e-12))))
    hi, lo = np.minimum(np.arange(s_len) + half, s_len - 1), np.maximum(np.arange(s_len) - half, 0)
    span = np.maximum(hi - lo, 1)[:, None, None] * max(dt, 1e-12)
    e_rate = (e[hi] - e[lo]) / span
    last_unformed, formed = held_from(close & np.asarray((np.abs(e_rate) < SETTLE_SPEED_MPS).all(axis=-1)))
    formation = np.where(formed, (last_unformed + 1) * dt, np.nan)
    # what held an unsettled run back at its last bad sample: spacing errors, or the speed differences alone
    s_last = np.clip(last_bad, 0, s_len - 1)
    spacing_bad: BoolArray = np.asarray((np.abs(e[s_last, np.arange(k)]) >= SETTLE_SPACING_M).any(axis=-1))  # (K,)
    # gaps between consecutive platoon members while the follower is before its exit
    kk = np.arange(k)[:, None]
    p_r = res.p[:, kk, res.order]
    l_r = res.length[res.order]
    gap = p_r[..., :-1] - l_r[:, :-1] - p_r[..., 1:]  # (S, K, N-1)
    follower_active = ~rear_out[:, kk, res.order][..., 1:]
    gap = np.where(follower_active, gap, np.inf)
    min_gap = gap.min(axis=(0, 2)) if n > 1 else np.full(k, np.inf)
    act = ~res.human
    max_acc = np.abs(res.a[:, :, act]).max(axis=(0, 2)) if act.any() else np.zeros(k)
    # chatter: RMS acceleration and jerk of the actuated vehicles in the window before the first entry
    win = int(round(STEADY_WINDOW_S / max(dt, 1e-12)))
    in_win = (steps_idx <= s_first[None, :]) & (steps_idx > s_first[None, :] - win)  # (S, K)
    a_act = res.a[:, :, act] if act.any() else np.zeros((s_len, k, 1))
    jerk = np.diff(a_act, axis=0, prepend=a_act[:1]) / max(dt, 1e-12)
    cnt = np.maximum(in_win.sum(axis=0) * a_act.shape[2], 1)
    acc_rms = np.sqrt(np.sum(np.where(in_win[..., None], a_act**2, 0.0), axis=(0, 2)) / cnt)
    jerk_rms = np.sqrt(np.sum(np.where(in_win[..., None], jerk**2, 0.0), axis=(0, 2)) / cnt)
    # virtual gap of each follower to its predecessor when the follower's front enters the conflict area
    s_ent_r = np.take_along_axis(s_enter, res.order, axis=1)[:, 1:]  # (K, N-1) in platoon order
    gap_at = np.full(s_ent_r.shape, np.inf)
    if n > 1:
        valid = s_ent_r >= 0
        g_at = gap[np.clip(s_ent_r, 0, None), np.arange(k)[:, None], np.arange(n - 1)[None, :]]
        gap_at = np.where(valid, g_at, np.inf)
    min_gap_entry = gap_at.min(axis=1) if n > 1 else np.full(k, np.inf)
    s_at = np.clip(s_first, 0, s_len - 1)
    e_at = e[s_at, np.arange(k)]  # (K, N-1)
    dv_at = dv[s_at, np.arange(k)]
    out = []
    for r in range(k):
        occ = [
            {
                "vehicle": res.names[i],
                "enter_s": _json_num(enter_s[r, i]),
                "exit_s": _json_num(exit_s[r, i]),
            }
            for i in range(n)
        ]
        crossing = [res.names[i] for i in np.argsort(en[r], kind="stable") if np.isfinite(en[r, i])]
        platoon = [res.names[i] for i in res.order[r]]
        if settled[r] and np.isfinite(first_entry[r]):
            unsettled_by = None
        elif not np.isfinite(first_entry[r]):
            unsettled_by = "no_entry"
        elif len(crossing) == n and crossing != platoon:
            unsettled_by = "order"
        else:
            unsettled_by = "spacing" if spacing_bad[r] else "speed"
        out.append(
            {
                "settling_time_s": _json_num(settling[r]),
                "first_ca_entry_s": _json_num(first_entry[r]),
                "settled_before_ca": bool(settled[r] and np.isfinite(first_entry[r])),
                "unsettled_by": unsettled_by,
                "formation_time_s": _json_num(formation[r]),
                "formed_before_ca": bool(formed[r] and np.isfinite(first_entry[r])),
                "ca_occupancy": occ,
                "ca_conflicts": int(conflicts[r]),
                "crossing_order": crossing,
                "virtual_platoon_order": platoon,
                "min_gap_m": _json_num(min_gap[r]),
                "max_abs_accel": _json_num(max_acc[r]),
                "min_gap_at_ca_entry_m": _json_num(min_gap_entry[r]),
                "steady_accel_rms": _json_num(acc_rms[r]),
                "steady_jerk_rms": _json_num(jerk_rms[r]),
                "spacing_error_at_ca_entry_m": [_json_num(x) for x in e_at[r]] if np.isfinite(first_entry[r]) else None,
                "speed_difference_at_ca_entry_mps": [_json_num(x) for x in dv_at[r]]
                if np.isfinite(first_entry[r])
                else None,
            }
        )
    return out


def _json_num(x: Any) -> float | None:
    x = float(x)
    return round(x, 4) if math.isfinite(x) else None


def agreement(
    live: Mapping[str, Any], sim: Mapping[str, Any], *, settling_s: float = 1.0, spacing_m: float = 0.3
) -> list[str]:
    """Where a live run's metrics and a simulation's disagree (empty: they agree): the crossing order, the
    settling time (within ``settling_s``; both settled before the conflict area, or neither) and every
    spacing error at the first entry into the conflict area (within ``spacing_m``)."""
    out = []
    if list(live.get("crossing_order") or []) != list(sim.get("crossing_order") or []):
        out.append(f"crossing order: live {live.get('crossing_order')}, simulated {sim.get('crossing_order')}")
    ls, ss = live.get("settling_time_s"), sim.get("settling_time_s")
    if bool(live.get("settled_before_ca")) != bool(sim.get("settled_before_ca")):
        out.append(f"settled before the conflict area: live {ls} s, simulated {ss} s")
    elif ls is not None and ss is not None and abs(ls - ss) > settling_s:
        out.append(f"settling time: live {ls:.2f} s, simulated {ss:.2f} s (more than {settling_s:g} s apart)")
    le, se = live.get("spacing_error_at_ca_entry_m"), sim.get("spacing_error_at_ca_entry_m")
    if le is None or se is None or len(le) != len(se):
        out.append(f"spacing errors at the first conflict-area entry: live {le}, simulated {se}")
    else:
        for k, (a, b) in enumerate(zip(le, se, strict=True)):
            if a is None or b is None or abs(a - b) > spacing_m:
                out.append(f"spacing error of follower {k + 1} at the first entry: live {a} m, simulated {b} m")
    return out


def binomial_upper_bound(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact (Clopper-Pearson) upper bound on a probability seen ``k`` times in ``n`` trials:
    the largest ``p`` with ``P(X <= k | n, p) >= 1 - confidence`` (0 of 1000 at 95 %: 0.30 %)."""
    if n <= 0:
        return 1.0
    if k >= n:
        return 1.0
    alpha = 1.0 - confidence

    def cdf(p: float) -> float:  # P(X <= k), summed in logs so that n in the thousands is fine
        lp, lq = math.log(p), math.log1p(-p)
        c = math.lgamma(n + 1)
        terms = [c - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * lp + (n - i) * lq for i in range(k + 1)]
        top = max(terms)
        return math.exp(top) * sum(math.exp(x - top) for x in terms)

    lo, hi = 0.0, 1.0
    for _ in range(100):  # the cdf falls monotonically in p
        mid = 0.5 * (lo + hi)
        if mid <= 0.0 or cdf(mid) >= alpha:
            lo = mid
        else:
            hi = mid
    return hi


def summarise_monte_carlo(metrics: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Aggregate per-run metrics: conflict counts with their 95 % upper bound, settling rate and
    settling-time percentiles, and (deployed-code runs) the fallback's outcomes and the outages."""
    runs = len(metrics)
    st = np.array([m["settling_time_s"] for m in metrics if m["settling_time_s"] is not None], dtype=float)
    settled = sum(bool(m["settled_before_ca"]) for m in metrics)
    formed = sum(bool(m.get("formed_before_ca")) for m in metrics)
    gaps = np.array([m["min_gap_m"] for m in metrics if m["min_gap_m"] is not None], dtype=float)

    gaps_entry = [m["min_gap_at_ca_entry_m"] for m in metrics if m.get("min_gap_at_ca_entry_m") is not None]
    acc_rms = [m["steady_accel_rms"] for m in metrics if m.get("steady_accel_rms") is not None]
    jerk_rms = [m["steady_jerk_rms"] for m in metrics if m.get("steady_jerk_rms") is not None]

    def pct(q: float) -> float | None:
        return _json_num(percentile(sorted(st.tolist()), q)) if st.size else None

    with_conflict = sum(m["ca_conflicts"] > 0 for m in metrics)
    # liveness: a run in which some vehicle never left the conflict area's far side (stopped, or waiting)
    not_crossed = sum(any(o["exit_s"] is None for o in m.get("ca_occupancy") or ()) for m in metrics)
    # a crossing order other than the platoon's (a vehicle let a human-driven follower pass first)
    reordered = sum(
        list(m.get("crossing_order") or []) != list(m.get("virtual_platoon_order") or [])
        for m in metrics
        if m.get("crossing_order") and not any(o["exit_s"] is None for o in m.get("ca_occupancy") or ())
    )
    extra: dict[str, Any] = {}
    if metrics and "unsettled_by" in metrics[0]:
        why = Counter(str(m["unsettled_by"]) for m in metrics if m["unsettled_by"] is not None)
        extra["unsettled_by"] = {k: why.get(k, 0) for k in UNSETTLED_BY}
    if metrics and "fallback" in metrics[0]:
        outcomes = Counter(str(m["fallback"]) for m in metrics)
        extra["fallback_outcomes"] = {k: outcomes.get(k, 0) for k in ("none", "recovered", "stopped", "continued")}
        extra["outage_runs"] = sum(bool(m.get("outage")) for m in metrics)
        extra["fallback_outcomes_in_outage_runs"] = dict(
            Counter(str(m["fallback"]) for m in metrics if m.get("outage"))
        )
        rtt = sorted(m["state_rtt_p50_ms"] for m in metrics if m.get("state_rtt_p50_ms") is not None)
        extra["state_rtt_p50_ms_median"] = rtt[len(rtt) // 2] if rtt else None
    return {
        "runs": runs,
        "runs_with_conflict": with_conflict,
        "conflict_rate": runs and with_conflict / runs,
        "conflict_probability_upper_95": binomial_upper_bound(with_conflict, runs),
        "settled_before_ca_rate": runs and settled / runs,
        "formed_before_ca_rate": runs and formed / runs,
        "runs_not_all_crossed": not_crossed,
        "runs_crossed_out_of_platoon_order": reordered,
        "settling_time_s": {
            "p50": pct(50),
            "p95": pct(95),
            "max": _json_num(st.max()) if st.size else None,
            "of_runs": int(st.size),
        },
        "min_gap_m": _json_num(gaps.min()) if gaps.size else None,
        "min_gap_at_ca_entry_m": _json_num(min(gaps_entry)) if gaps_entry else None,
        "steady_accel_rms_mean": _json_num(np.mean(acc_rms)) if acc_rms else None,
        "steady_jerk_rms_mean": _json_num(np.mean(jerk_rms)) if jerk_rms else None,
        **extra,
    }

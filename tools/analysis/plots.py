"""Result figures of a crossing (simulated or recorded), like the paper's result figure.

:func:`plot_crossing` only takes time-series arrays, so the live demo can draw the same figures from
recordings (resampled onto one time base); :func:`plot_sim_result` adapts a simulator result.

Files written: ``timeseries.png`` (positions with the conflict-area bounds, speeds, accelerations and
spacing errors, with lines where vehicles enter / leave the conflict area) and ``phase_plane.png``
(each follower's position against the first vehicle's, with the collision rectangle and the uncontrolled
trajectories, initial speeds held, dashed).  From recordings, also :func:`plot_state_rtt` (``state_rtt.png``:
each vehicle's state RTT over time, as its comm_5g published it in ``cic.LinkStatus``) and
:func:`plot_ca_occupancy` (``ca_occupancy.png``: who is inside the conflict area when, one bar per vehicle,
overlaps in red).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path as FsPath
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from services.controller import law
from services.controller.law import LawConfig

if TYPE_CHECKING:
    from tools.analysis.metrics import SimResult

__all__ = ["ca_occupancy_intervals", "plot_ca_occupancy", "plot_crossing", "plot_sim_result", "plot_state_rtt"]

log = logging.getLogger(__name__)


def _save(fig: Any, path: FsPath) -> FsPath:
    """Lay out, write (PNG, 110 dpi) and close a figure; returns its path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def ca_occupancy_intervals(
    t: npt.ArrayLike, p: npt.ArrayLike, length: npt.ArrayLike, ca_entry: npt.ArrayLike, ca_exit: npt.ArrayLike
) -> list[tuple[float | None, float | None]]:
    """``(enter_s, exit_s)`` per vehicle: front past ``ca_entry`` / rear past ``ca_exit`` (None: never)."""
    tt = np.asarray(t, dtype=float)
    pp = np.asarray(p, dtype=float)
    n = pp.shape[1]
    ent = np.broadcast_to(np.asarray(ca_entry, dtype=float), (n,))
    ext = np.broadcast_to(np.asarray(ca_exit, dtype=float), (n,))
    ln = np.broadcast_to(np.asarray(length, dtype=float), (n,))
    out: list[tuple[float | None, float | None]] = []
    for i in range(n):
        fin = np.nonzero(pp[:, i] > ent[i])[0]
        rout = np.nonzero(pp[:, i] - ln[i] > ext[i])[0]
        out.append((float(tt[fin[0]]) if fin.size else None, float(tt[rout[0]]) if rout.size else None))
    return out


def plot_crossing(
    t: npt.ArrayLike,
    p: npt.ArrayLike,
    v: npt.ArrayLike,
    a: npt.ArrayLike,
    names: Sequence[str],
    length: npt.ArrayLike,
    ca_entry: npt.ArrayLike,
    ca_exit: npt.ArrayLike,
    out_dir: str | FsPath,
    *,
    order: Sequence[int] | None = None,
    spacing_error: npt.ArrayLike | None = None,
    law_cfg: LawConfig | None = None,
    human: npt.ArrayLike | None = None,
    title: str = "",
    prefix: str = "",
) -> list[FsPath]:
    """Draw the result figures from time series and return the written files.

    ``t`` is ``(S,)``; ``p``, ``v``, ``a`` are ``(S, N)`` in the order of ``names``; ``order`` lists the
    vehicle indices in virtual platoon order (default: by initial position, closest first).  Spacing errors
    ``(S, N-1)`` are taken from ``spacing_error`` or computed with ``law_cfg`` (default gap parameters) and
    ``human`` (``(N,)``, the human-driven vehicles).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tt = np.asarray(t, dtype=float)
    pp = np.asarray(p, dtype=float)
    vv = np.asarray(v, dtype=float)
    aa = np.asarray(a, dtype=float)
    n = pp.shape[1]
    ln = np.broadcast_to(np.asarray(length, dtype=float), (n,))
    ent = np.broadcast_to(np.asarray(ca_entry, dtype=float), (n,))
    ext = np.broadcast_to(np.asarray(ca_exit, dtype=float), (n,))
    ordr = list(order) if order is not None else list(np.argsort(-pp[0], kind="stable"))
    if spacing_error is None and n > 1:
        cfg = law_cfg or LawConfig()
        hm = None if human is None else np.broadcast_to(np.asarray(human, dtype=bool), (n,))[ordr]
        spacing_error = law.spacing_errors(pp[:, ordr], vv[:, ordr], ln[ordr], cfg, hm)
    occ = ca_occupancy_intervals(tt, pp, ln, ent, ext)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    col = {i: colours[k % len(colours)] for k, i in enumerate(range(n))}
    out = FsPath(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[FsPath] = []

    fig, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    ax_p, ax_v, ax_a, ax_e = axes
    for i in range(n):
        ax_p.plot(tt, pp[:, i], color=col[i], label=names[i])
        ax_v.plot(tt, vv[:, i], color=col[i], label=names[i])
        ax_a.plot(tt, aa[:, i], color=col[i], label=names[i])
    ax_p.axhspan(float(ent.min()), float(ext.max()), color="0.85", zorder=0, label="conflict area")
    ax_p.axhline(float(ent.min()), color="0.4", lw=0.8)
    ax_p.axhline(float(ext.max()), color="0.4", lw=0.8)
    if spacing_error is not None:
        se = np.asarray(spacing_error, dtype=float)
        for k in range(se.shape[1]):
            i = ordr[k + 1]
            ax_e.plot(tt, se[:, k], color=col[i], label=f"{names[i]} to {names[ordr[k]]}")
        ax_e.axhspan(-0.5, 0.5, color="0.9", zorder=0)
    for ax in axes:
        for i, (t_in, t_out) in enumerate(occ):
            if t_in is not None:
                ax.axvline(t_in, color=col[i], ls="--", lw=0.8)
            if t_out is not None:
                ax.axvline(t_out, color=col[i], ls=":", lw=0.8)
        ax.grid(True, alpha=0.3)
    lo = float(np.nanmin(pp[0]))
    ax_p.set_ylim(lo - 10, max(float(ext.max()) + 60, lo + 50))
    ax_p.set_ylabel("path position p [m]")
    ax_v.set_ylabel("speed v [m/s]")
    ax_a.set_ylabel("acceleration a [m/s$^2$]")
    ax_e.set_ylabel("spacing error [m]")
    ax_e.set_xlabel("time [s]  (dashed: enters CA, dotted: leaves CA)")
    ax_p.legend(loc="lower right", fontsize=8)
    ax_e.legend(loc="upper right", fontsize=8)
    if title:
        ax_p.set_title(title)
    f = _save(fig, out / f"{prefix}timeseries.png")
    files.append(f)

    if n > 1:
        lead = ordr[0]
        followers = ordr[1:]
        fig, axs = plt.subplots(1, len(followers), figsize=(5.2 * len(followers), 5), squeeze=False)
        p_unc = pp[0][None, :] + vv[0][None, :] * (tt - tt[0])[:, None]
        for ax, j in zip(axs[0], followers, strict=True):
            x0, x1 = ent[lead], ext[lead] + ln[lead]
            y0, y1 = ent[j], ext[j] + ln[j]
            ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, color="tab:red", alpha=0.3, label="collision"))
            ax.plot(pp[:, lead], pp[:, j], color=col[j], label="controlled")
            ax.plot(p_unc[:, lead], p_unc[:, j], color=col[j], ls="--", label="uncontrolled (v0 held)")
            ax.plot(pp[0, lead], pp[0, j], "ko", ms=4)
            span = 60.0
            ax.set_xlim(min(float(pp[0, lead]), x0) - 10.0, x1 + span)
            ax.set_ylim(min(float(pp[0, j]), y0) - 10.0, y1 + span)
            ax.set_aspect("equal")
            ax.set_xlabel(f"p of {names[lead]} [m]")
            ax.set_ylabel(f"p of {names[j]} [m]")
            ax.grid(True, alpha=0.3)
            ax.legend(loc="upper left", fontsize=8)
        f = _save(fig, out / f"{prefix}phase_plane.png")
        files.append(f)
    log.debug("wrote %s", [str(x) for x in files])
    return files


def plot_sim_result(res: SimResult, out_dir: str | FsPath, run: int = 0, prefix: str = "") -> list[FsPath]:
    """Figures of run ``run`` of a simulator result."""
    return plot_crossing(
        res.t,
        res.p[:, run],
        res.v[:, run],
        res.a[:, run],
        res.names,
        res.length,
        res.ca_entry,
        res.ca_exit,
        out_dir,
        order=list(res.order[run]),
        law_cfg=res.law,
        human=res.human,
        title=f"virtual platoon {' > '.join(res.names[i] for i in res.order[run])} ({res.law.topology})",
        prefix=prefix,
    )


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_state_rtt(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    out_dir: str | FsPath,
    *,
    title: str = "",
    prefix: str = "",
) -> FsPath:
    """``state_rtt.png``: ``{whoami: (times s, state RTT ms)}``, one line per vehicle (a note if none has any)."""
    plt = _pyplot()
    out = FsPath(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(9, 4))
    drawn = 0
    for name, (ts, rtt) in series.items():
        if len(ts):
            ax.plot(np.asarray(ts, dtype=float), np.asarray(rtt, dtype=float), lw=0.9, label=name)
            drawn += 1
    if drawn:
        ax.legend(loc="upper right", fontsize=8)
        ax.set_ylim(bottom=0.0)
    else:
        ax.text(0.5, 0.5, "no state RTT recorded (no cic.LinkStatus)", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("state RTT [ms]")
    ax.grid(True, alpha=0.3)
    ax.set_title(title or "state RTT (comm_5g's cic.LinkStatus)")
    f = _save(fig, out / f"{prefix}state_rtt.png")
    return f


def plot_ca_occupancy(
    occupancy: Sequence[Mapping[str, Any]],
    t_end: float,
    out_dir: str | FsPath,
    *,
    title: str = "",
    prefix: str = "",
) -> FsPath:
    """``ca_occupancy.png``: a bar per vehicle from entering the conflict area (front in) to leaving it (rear
    out), from ``metrics.json``'s ``ca_occupancy`` (``[{vehicle, enter_s, exit_s}]``, None: never / not left,
    drawn to ``t_end`` and hatched); where two bars overlap in time, that span is red."""
    plt = _pyplot()
    out = FsPath(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = list(occupancy)
    fig, ax = plt.subplots(figsize=(9, 1.2 + 0.6 * max(len(rows), 1)))
    spans: list[tuple[float, float]] = []
    for k, o in enumerate(rows):
        enter, leave = o.get("enter_s"), o.get("exit_s")
        if enter is None:
            ax.text(0.0, k, "  did not enter", va="center", fontsize=8)
            spans.append((math.inf, math.inf))
            continue
        end = float(t_end) if leave is None else float(leave)
        ax.broken_barh(
            [(float(enter), end - float(enter))],
            (k - 0.35, 0.7),
            facecolors="tab:blue",
            hatch="//" if leave is None else None,
        )
        spans.append((float(enter), end))
    for i in range(len(spans)):
        for j in range(i + 1, len(spans)):
            lo, hi = max(spans[i][0], spans[j][0]), min(spans[i][1], spans[j][1])
            if lo < hi:
                ax.axvspan(lo, hi, color="tab:red", alpha=0.35, zorder=0)
    ax.set_yticks(range(len(rows)), [str(o.get("vehicle", "?")) for o in rows])
    ax.set_ylim(-0.7, len(rows) - 0.3)
    ax.invert_yaxis()
    ax.set_xlim(0.0, max(float(t_end), 1.0))
    ax.set_xlabel("time [s]  (red: two vehicles inside at once; hatched: not left)")
    ax.grid(True, axis="x", alpha=0.3)
    ax.set_title(title or "conflict-area occupancy")
    f = _save(fig, out / f"{prefix}ca_occupancy.png")
    return f

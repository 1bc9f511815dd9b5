"""Finite-time distributed consensus law of the virtual platoon (pure, vectorised numpy, no I/O).

Each member ``i`` of the virtual platoon applies

    u_i = -k_p * sum_j a_ij sig(p_i - p_j - D_ij)^(2 alpha / (1 + alpha))
          - k_v * sum_j a_ij sig(v_i - v_j)^alpha

with ``sig(x)^b = sign(x) |x|^b`` and ``alpha`` in (0, 1) (the paper has ``k_p = k_v = 1``).  ``p`` is the
*path position* (signed arc length to the intersection centre along the vehicle's own path, negative while
approaching), so vehicles on different roads share one longitudinal axis.

Conventions
-----------
* Arrays are in **virtual platoon order**: index ``k = 0`` is the first vehicle to cross (closest to the
  centre, largest ``p``).
* The desired gap behind vehicle ``k - 1`` (i.e. the one vehicle ``k`` keeps to its predecessor) is
  ``gap_k = r + h_k * v_k + L_{k-1}``: ``v_k`` is the **follower's own speed**, as in the paper's
  ``p*_ij = r_ij + h v_i``, and ``L_{k-1}`` the length of the vehicle ahead (switched off with
  ``include_length=False``).  The length term makes conflict-area access exclusive when
  ``r + h v >= conflict-area length``.  ``h_k = h``, plus ``human_gap_s`` where member ``k`` is
  human-driven (the ``human`` mask): a driver cannot be held back at the conflict area, so the vehicle
  ahead of one leaves it ``rear_margin_s`` before the driver arrives
  (:func:`services.controller.safety.rear_clearance`), and the formation plans that margin in.  Without
  the term the paper's formation leaves only ``(r + h v - CA length) / v`` (0.27 s at 10 m/s), and the
  rear clearance would hold that vehicle away from its formation.  With no human-driven member, or one
  crossing first (the paper's trial), the formation is the paper's.
* ``D_ij = c_i - c_j`` with the virtual offsets ``c_0 = 0``, ``c_k = c_{k-1} - gap_k``: the signed sum of
  the consecutive gaps between ``i`` and ``j``, so ``D_ji = -D_ij`` exactly (the gaps are computed once per
  view).  Hence ``p_i - p_j - D_ij = q_i - q_j`` with the virtual position ``q = p - c``.
* **spacing error** of member ``k >= 1``: ``e_k = p_k - p_{k-1} - D_{k,k-1} = p_k - p_{k-1} + gap_k``
  (positive: closer than desired).

Views
-----
The core works on *views*: row ``r`` of ``p``/``v`` is what the vehicle of rank ``rows[r]`` knows about
every member (its own entry is its fresh state, the others are sampled, delayed network data).  One
vehicle (the OD4 service) is a single row; the simulator passes one row per vehicle (and leading batch
dimensions for Monte-Carlo runs).  Both go through :func:`consensus_rows` / :func:`step`.

Robustness add-ons (all off by default, giving the exact law):

* prediction of each neighbour to the present, ``p + v dt + a dt^2/2`` and ``v + a dt`` (:func:`predict`);
* a boundary layer: ``sig(x)^b`` is replaced by the line ``x * eps^(b-1)`` for ``|x| < eps`` (continuous,
  odd), separately for the position (``eps_p``, m) and speed (``eps_v``, m/s) terms;
* saturation to ``[-b_max, a_max]`` (:func:`saturate`) and a jerk limit (:func:`jerk_limit`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

__all__ = [
    "ROBUST_LAW",
    "LawConfig",
    "LawError",
    "NeighbourStates",
    "PlatoonGraph",
    "adjacency",
    "consensus_input",
    "consensus_rows",
    "desired_offset_matrix",
    "jerk_limit",
    "platoon_graph",
    "predict",
    "saturate",
    "sig",
    "spacing_errors",
    "step",
    "step_one",
    "time_gaps",
    "virtual_offsets",
]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]
Topology = Literal["complete", "chain"]
Exponents = Literal["paper", "homogeneous"]


# The settings for sampled, delayed 5G data that the demo, the containers and the deployed-code simulation
# run with (law section overrides): predict neighbour states to the present, with boundary layers against
# chatter; commands jerk-limited (10 m/s^3: with the boundary layers this costs neither conflicts nor
# settling, see the controller notes in the README).
ROBUST_LAW: Mapping[str, Any] = {"predict": True, "eps_p": 1.0, "eps_v": 0.5, "j_max": 10.0}
_MATMUL_MAX_M = 16  # above this many members the gaps are cumulated with cumsum, not a matrix product
_SCALAR_MAX_M = 24  # step_one in plain Python up to this many members (numpy's per-call cost dominates)


class LawError(ValueError):
    """Invalid law configuration or inconsistent inputs."""


@dataclass(frozen=True)
class LawConfig:
    """Parameters of the consensus law (defaults: the paper's Table II, exact law, in the finite-time form)."""

    alpha: float = 0.1
    h: float = 0.8  # s, time gap on the follower's own speed
    r: float = 10.0  # m, standstill distance
    include_length: bool = True  # add the length of the vehicle ahead to each gap
    topology: Topology = "complete"
    k_p: float = 1.0
    k_v: float = 1.0
    eps_p: float = 0.0  # m, boundary layer of the position term (0: exact)
    eps_v: float = 0.0  # m/s, boundary layer of the speed term (0: exact)
    predict: bool = False  # predict neighbour states to the present
    max_prediction_s: float = 1.0  # never extrapolate further than this
    j_max: float | None = None  # m/s^3 jerk limit of the command (None: off)
    # "paper": position exponent 2a/(1+a), speed exponent a (the law as written in the paper).
    # "homogeneous" (the default): position exponent a, speed exponent 2a/(1+a): the homogeneous form of
    # negative degree (Bhat & Bernstein 2005; Li, Du & Lin 2011) that provably converges in finite time; the
    # paper form only decays polynomially.  The deployed-code Monte Carlo (README, controller) settles more
    # often and more smoothly with it.
    exponents: Exponents = "homogeneous"
    # s, added to h in the gap in front of a human-driven member (the rear-clearance margin planned into the
    # formation: SafetyConfig.rear_margin_s, 0.8 s; 0 gives the paper's formation with humans too)
    human_gap_s: float = 0.8

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise LawError(f"alpha must be in (0, 1), got {self.alpha}")
        if self.exponents not in ("paper", "homogeneous"):
            raise LawError(f"exponents must be 'paper' or 'homogeneous', got {self.exponents!r}")
        if self.topology not in ("complete", "chain"):
            raise LawError(f"topology must be 'complete' or 'chain', got {self.topology!r}")
        for name in ("h", "r", "eps_p", "eps_v", "max_prediction_s", "k_p", "k_v", "human_gap_s"):
            if getattr(self, name) < 0:
                raise LawError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.j_max is not None and self.j_max <= 0:
            raise LawError(f"j_max must be > 0 or None, got {self.j_max}")

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], *, source: str = "<law>") -> LawConfig:
        """The law of a scenario's ``law`` section (:attr:`services.common.scenario.Scenario.law`).

        Raises LawError naming the file and the key for an unknown key or a bad value.
        """
        known = set(cls.__dataclass_fields__)
        for key in d:
            if key not in known:
                raise LawError(f"{source}: law.{key}: unknown (known: {sorted(known)})")
        try:
            return cls(**dict(d))
        except (TypeError, ValueError) as exc:
            raise LawError(f"{source}: law: {exc}") from exc

    @property
    def beta_p(self) -> float:
        """Exponent of the position term: 2 alpha / (1 + alpha) ("paper") or alpha ("homogeneous")."""
        return self.alpha if self.exponents == "homogeneous" else 2.0 * self.alpha / (1.0 + self.alpha)

    @property
    def beta_v(self) -> float:
        """Exponent of the speed term: alpha ("paper") or 2 alpha / (1 + alpha) ("homogeneous")."""
        return 2.0 * self.alpha / (1.0 + self.alpha) if self.exponents == "homogeneous" else self.alpha


def sig(x: npt.ArrayLike, b: float, eps: float = 0.0) -> FloatArray:
    """``sign(x)|x|^b``; with ``eps > 0`` the linear segment ``x eps^(b-1)`` inside ``|x| < eps``."""
    xa = np.asarray(x, dtype=np.float64)
    ax = np.abs(xa)
    out = np.copysign(ax**b, xa)
    if eps > 0.0:
        out = np.where(ax < eps, xa * eps ** (b - 1.0), out)
    return np.asarray(out, dtype=np.float64)


def _member_structure(member: BoolArray | None, m: int) -> tuple[IntArray | None, IntArray]:
    """Index of the previous member (``-1`` if none) and the member rank, per platoon slot."""
    if member is None:
        return None, np.arange(m)
    idx = np.where(member, np.arange(m), -1)
    acc = np.maximum.accumulate(idx, axis=-1)
    prev = np.concatenate([np.full(acc.shape[:-1] + (1,), -1), acc[..., :-1]], axis=-1)
    mrank = np.cumsum(member, axis=-1) - 1
    return prev, mrank


def _gap_structure(length: FloatArray, cfg: LawConfig, member: BoolArray | None) -> tuple[FloatArray, FloatArray]:
    """``has_gap`` (1 where a member has a member ahead) and ``prev_len`` (that member's length)."""
    m = length.shape[-1]
    shape = np.broadcast_shapes(length.shape, () if member is None else member.shape)
    lk = np.broadcast_to(length if cfg.include_length else np.zeros_like(length), shape)
    prev, _ = _member_structure(member, m)
    if prev is None:
        has_gap = np.ones(shape)
        has_gap[..., 0] = 0.0
        prev_len = np.zeros(shape)
        prev_len[..., 1:] = lk[..., :-1]
    else:
        prev_b = np.broadcast_to(prev, shape)
        has_gap = (np.broadcast_to(np.asarray(member), shape) & (prev_b >= 0)).astype(np.float64)
        prev_len = np.take_along_axis(lk, np.clip(prev_b, 0, None), axis=-1) * has_gap
    return has_gap, prev_len


def time_gaps(cfg: LawConfig, human: npt.ArrayLike | None) -> FloatArray | float:
    """``h_k`` of each member: ``h``, plus ``human_gap_s`` where ``human`` (``(..., M)``) is True."""
    if human is None:
        return cfg.h
    return np.asarray(cfg.h + cfg.human_gap_s * np.asarray(human, dtype=np.float64), dtype=np.float64)


def virtual_offsets(
    v: npt.ArrayLike,
    length: npt.ArrayLike,
    cfg: LawConfig,
    member: BoolArray | None = None,
    human: npt.ArrayLike | None = None,
) -> FloatArray:
    """Virtual offsets ``c`` (``c_0 = 0``, ``c_k = c_{k-1} - gap_k``), so that ``D_ij = c_i - c_j``.

    ``v`` has shape ``(..., M)`` in platoon order; ``length``, ``member`` and ``human`` broadcast against
    it.  Non-members (where ``member`` is False) contribute no gap.
    """
    vv = np.asarray(v, dtype=np.float64)
    has_gap, prev_len = _gap_structure(np.asarray(length, dtype=np.float64), cfg, member)
    gap = (cfg.r + time_gaps(cfg, human) * vv) * has_gap + prev_len
    return np.asarray(-np.cumsum(gap, axis=-1), dtype=np.float64)


def desired_offset_matrix(
    v: npt.ArrayLike, length: npt.ArrayLike, cfg: LawConfig, human: npt.ArrayLike | None = None
) -> FloatArray:
    """``D`` with ``D[i, j] = c_i - c_j`` (antisymmetric) for one shared view ``v`` of shape ``(M,)``."""
    c = virtual_offsets(v, length, cfg, human=human)
    return np.asarray(c[:, None] - c[None, :], dtype=np.float64)


def adjacency(m: int, topology: Topology = "complete") -> FloatArray:
    """Adjacency ``a_ij`` of ``m`` members in platoon order: complete graph or chain of neighbours."""
    k = np.arange(m)
    if topology == "complete":
        a = k[:, None] != k[None, :]
    elif topology == "chain":
        a = np.abs(k[:, None] - k[None, :]) == 1
    else:
        raise LawError(f"unknown topology {topology!r}")
    return np.asarray(a, dtype=np.float64)


@dataclass(frozen=True)
class PlatoonGraph:
    """Per-membership constants of the law (computed once while the membership is unchanged).

    The virtual positions are ``q = p - c = p + c0 + v @ w`` with ``c0`` the speed-independent part of the
    cumulated gaps and ``w[m, k] = h`` where member ``m`` has a gap and ``m <= k`` (a cumulative sum as a
    matrix product: the same number for every view, computed in one call).
    """

    rows: IntArray  # (R,) platoon slots of the computing vehicles
    row_index: IntArray  # (R,) = arange(R)
    c0: FloatArray  # (..., 1, M)
    w: FloatArray  # (..., M, M)
    adj: FloatArray  # (..., R, M) a_ij of the rows
    gap_h: FloatArray | None = None  # (..., 1, M) h where a member has a gap (cumsum path for large M)

    def virtual_positions(self, p: npt.ArrayLike, v: npt.ArrayLike) -> FloatArray:
        """``q = p - c`` for views ``(..., R, M)`` (or one shared view ``(M,)``): ``e_k = q_k - q_{k-1}``."""
        pp = np.asarray(p, dtype=np.float64)
        vv = np.asarray(v, dtype=np.float64)
        if self.gap_h is not None and pp.shape[-1] > _MATMUL_MAX_M:
            cg = np.cumsum(vv * (self.gap_h if pp.ndim > 1 else self.gap_h.reshape(-1)), axis=-1)
            return np.asarray(pp + (self.c0 if pp.ndim > 1 else self.c0.reshape(-1)) + cg, dtype=np.float64)
        c0 = self.c0 if pp.ndim > 1 else self.c0.reshape(-1)
        return np.asarray(pp + c0 + vv @ self.w, dtype=np.float64)


def platoon_graph(
    rows: npt.ArrayLike,
    length: npt.ArrayLike,
    cfg: LawConfig,
    member: npt.ArrayLike | None = None,
    human: npt.ArrayLike | None = None,
) -> PlatoonGraph:
    """Constants for :func:`consensus_rows`: gap structure and adjacency (``member``: ``(..., M)`` mask;
    ``human``: ``(..., M)``, the human-driven members, whose gap has ``human_gap_s`` more)."""
    rr = np.asarray(rows, dtype=np.intp).reshape(-1)
    lb = np.asarray(length, dtype=np.float64)
    if lb.ndim == 0:
        raise LawError("length must have one entry per member")
    m = lb.shape[-1]
    if rr.size and (rr.min() < 0 or rr.max() >= m):
        raise LawError(f"rows {rr.tolist()} outside the platoon of {m}")
    mb = None if member is None else np.asarray(member, dtype=bool)
    if mb is not None and mb.shape[-1] != m:
        raise LawError(f"member mask has {mb.shape[-1]} entries, platoon has {m}")
    has_gap, prev_len = _gap_structure(lb, cfg, mb)
    c0 = np.cumsum(cfg.r * has_gap + prev_len, axis=-1)
    tri = np.triu(np.ones((m, m)))
    gap_h = time_gaps(cfg, human) * has_gap
    w = gap_h[..., :, None] * tri
    _, mrank = _member_structure(mb, m)
    r_rank = np.take(mrank, rr, axis=-1)[..., :, None]  # (..., R, 1)
    j_rank = mrank[..., None, :]  # (..., 1, M)
    if cfg.topology == "complete":
        a = r_rank != j_rank
    else:
        a = np.abs(r_rank - j_rank) == 1
    if mb is not None:
        a = a & mb[..., None, :] & np.take(mb, rr, axis=-1)[..., :, None]
    return PlatoonGraph(
        rows=rr,
        row_index=np.arange(rr.size),
        c0=c0[..., None, :],
        w=np.ascontiguousarray(w),
        adj=a.astype(np.float64),
        gap_h=gap_h[..., None, :],
    )


def consensus_rows(
    rows: npt.ArrayLike,
    p: npt.ArrayLike,
    v: npt.ArrayLike,
    length: npt.ArrayLike,
    cfg: LawConfig,
    member: BoolArray | None = None,
    *,
    graph: PlatoonGraph | None = None,
    human: npt.ArrayLike | None = None,
) -> FloatArray:
    """Raw law output ``u`` (no saturation) of the vehicles at platoon slots ``rows``.

    ``p`` and ``v`` are views of shape ``(..., R, M)`` (row ``r``: what vehicle ``rows[r]`` knows about all
    ``M`` members, in platoon order); ``length`` is ``(M,)`` or ``(..., M)``; ``member`` an optional
    ``(..., M)`` mask (non-members are ignored and get ``u = 0``).  Returns ``(..., R)``.  ``graph``
    (from :func:`platoon_graph` with the same rows, lengths and masks) skips recomputing the constants;
    ``human`` marks the human-driven members (see :func:`platoon_graph`).
    """
    g = graph if graph is not None else platoon_graph(rows, length, cfg, member, human)
    pp = np.asarray(p, dtype=np.float64)
    vv = np.asarray(v, dtype=np.float64)
    if pp.ndim < 2 or pp.shape[-2] != g.rows.shape[0] or pp.shape[-1] != g.adj.shape[-1]:
        raise LawError(f"views must be (..., R={g.rows.shape[0]}, M={g.adj.shape[-1]}); got p{pp.shape}")
    # virtual positions q = p - c: p_i - p_j - D_ij = q_i - q_j (the cumulated gaps as one matrix product
    # for small platoons, a cumulative sum for large ones)
    if g.gap_h is not None and pp.shape[-1] > _MATMUL_MAX_M:
        q = pp + g.c0 + np.cumsum(vv * g.gap_h, axis=-1)
    else:
        q = pp + g.c0 + vv @ g.w
    x = q[..., g.row_index, g.rows][..., None] - q
    y = vv[..., g.row_index, g.rows][..., None] - vv
    term_p = np.vecdot(sig(x, cfg.beta_p, cfg.eps_p), g.adj)
    term_v = np.vecdot(sig(y, cfg.beta_v, cfg.eps_v), g.adj)
    return np.asarray(-cfg.k_p * term_p - cfg.k_v * term_v, dtype=np.float64)


def consensus_input(
    p: npt.ArrayLike,
    v: npt.ArrayLike,
    length: npt.ArrayLike,
    cfg: LawConfig,
    member: BoolArray | None = None,
    human: npt.ArrayLike | None = None,
) -> FloatArray:
    """Raw law output of every member from one shared (ideal) view ``p``, ``v`` of shape ``(..., M)``."""
    pp, vv = np.broadcast_arrays(np.asarray(p, dtype=np.float64), np.asarray(v, dtype=np.float64))
    m = pp.shape[-1]
    pv = np.broadcast_to(pp[..., None, :], pp.shape[:-1] + (m, m))
    vview = np.broadcast_to(vv[..., None, :], vv.shape[:-1] + (m, m))
    return consensus_rows(np.arange(m), pv, vview, length, cfg, member, human=human)


def spacing_errors(
    p: npt.ArrayLike, v: npt.ArrayLike, length: npt.ArrayLike, cfg: LawConfig, human: npt.ArrayLike | None = None
) -> FloatArray:
    """Spacing errors ``e_k = p_k - p_{k-1} + gap_k`` of members ``k = 1..M-1`` (shape ``(..., M-1)``;
    ``human``: the human-driven members, whose gap has ``human_gap_s`` more)."""
    pp = np.asarray(p, dtype=np.float64)
    c = virtual_offsets(v, length, cfg, human=human)
    q = pp - c
    return np.asarray(q[..., 1:] - q[..., :-1], dtype=np.float64)


def predict(
    p: npt.ArrayLike,
    v: npt.ArrayLike,
    a: npt.ArrayLike,
    t: npt.ArrayLike,
    now: npt.ArrayLike,
    max_horizon: float = 1.0,
) -> tuple[FloatArray, FloatArray]:
    """Predict sampled states forward to ``now``: ``p + v dt + a dt^2/2``, ``v + a dt``.

    ``dt = now - t`` is clipped to ``[0, max_horizon]``; a braking vehicle is predicted to stop, not to
    reverse (speed clipped at 0, travel up to the stop).
    """
    pp = np.asarray(p, dtype=np.float64)
    vv = np.asarray(v, dtype=np.float64)
    aa = np.asarray(a, dtype=np.float64)
    dt = np.minimum(np.maximum(np.subtract(now, t), 0.0), max_horizon)
    v_pred = vv + aa * dt
    stops = v_pred < 0.0
    if stops.any():  # braking to a stop within dt: travel up to the stop only
        dt = np.where(stops, vv / np.maximum(-aa, 1e-12), dt)
        v_pred = np.maximum(vv + aa * dt, 0.0)
    p_pred = pp + (vv + 0.5 * aa * dt) * dt
    return np.asarray(p_pred, dtype=np.float64), np.asarray(v_pred, dtype=np.float64)


def saturate(u: npt.ArrayLike, a_max: npt.ArrayLike, b_max: npt.ArrayLike) -> FloatArray:
    """Clip ``u`` to ``[-b_max, a_max]`` (``b_max`` is a positive deceleration)."""
    return np.asarray(np.minimum(np.maximum(u, np.negative(b_max)), a_max), dtype=np.float64)


def jerk_limit(u: npt.ArrayLike, u_prev: npt.ArrayLike, dt: float, j_max: float | None) -> FloatArray:
    """Limit the change of the command to ``j_max * dt`` from ``u_prev`` (``None``: no limit)."""
    uu = np.asarray(u, dtype=np.float64)
    if j_max is None:
        return uu
    up = np.asarray(u_prev, dtype=np.float64)
    du = j_max * dt
    return np.asarray(np.minimum(np.maximum(uu, up - du), up + du), dtype=np.float64)


def step(
    rows: npt.ArrayLike,
    p: npt.ArrayLike,
    v: npt.ArrayLike,
    a: npt.ArrayLike,
    t: npt.ArrayLike,
    now: npt.ArrayLike,
    length: npt.ArrayLike,
    cfg: LawConfig,
    a_max: npt.ArrayLike,
    b_max: npt.ArrayLike,
    *,
    u_prev: npt.ArrayLike | None = None,
    dt: float = 0.0,
    actuated: npt.ArrayLike | None = None,
    member: BoolArray | None = None,
    graph: PlatoonGraph | None = None,
    human: npt.ArrayLike | None = None,
) -> FloatArray:
    """One control step: optional prediction, the law, saturation and the jerk limit.

    Views ``p, v, a, t`` (positions, speeds, accelerations, sample timestamps) are ``(..., R, M)`` as in
    :func:`consensus_rows`; ``now`` broadcasts against ``(..., R, 1)`` (own entries should carry
    ``t = now``).  ``a_max``, ``b_max``, ``u_prev`` and ``actuated`` broadcast against ``(..., R)``.
    Rows that are not ``actuated`` (human-driven members: they are neighbours but do not actuate) get
    ``NaN``; use :func:`consensus_rows` if an advisory value is wanted.  ``graph`` and ``human``: see
    :func:`consensus_rows`.
    """
    pp = np.asarray(p, dtype=np.float64)
    vv = np.asarray(v, dtype=np.float64)
    if cfg.predict:
        now_b = np.asarray(now, dtype=np.float64)
        if now_b.ndim and now_b.shape[-1] != 1:
            now_b = now_b[..., None]
        pp, vv = predict(pp, vv, a, t, now_b, cfg.max_prediction_s)
    u = saturate(consensus_rows(rows, pp, vv, length, cfg, member, graph=graph, human=human), a_max, b_max)
    if u_prev is not None and cfg.j_max is not None:
        up = np.asarray(u_prev, dtype=np.float64)
        u = jerk_limit(u, np.where(np.isnan(up), u, up), dt, cfg.j_max)
    if actuated is not None:
        u = np.where(np.asarray(actuated, dtype=bool), u, np.nan)
    return u


@dataclass(frozen=True)
class NeighbourStates:
    """What one vehicle knows about the members of its virtual platoon, in platoon order."""

    p: FloatArray  # path positions, m
    v: FloatArray  # speeds, m/s
    a: FloatArray  # accelerations, m/s^2
    t: FloatArray  # sample timestamps, s (same clock as ``now``)
    length: FloatArray  # vehicle lengths, m
    human: BoolArray | None = None  # human-driven members (None: none)

    @staticmethod
    def from_lists(
        p: npt.ArrayLike,
        v: npt.ArrayLike,
        a: npt.ArrayLike,
        t: npt.ArrayLike,
        length: npt.ArrayLike,
        human: npt.ArrayLike | None = None,
    ) -> NeighbourStates:
        arrs = [np.asarray(x, dtype=np.float64) for x in (p, v, a, t, length)]
        hb = None if human is None else np.asarray(human, dtype=bool)
        if len({x.shape for x in arrs} | ({hb.shape} if hb is not None else set())) != 1 or arrs[0].ndim != 1:
            raise LawError("neighbour arrays must all be 1-D of the same length")
        p_, v_, a_, t_, length_ = arrs
        return NeighbourStates(p_, v_, a_, t_, length_, human=hb)


def step_one(
    rank: int,
    own_p: float,
    own_v: float,
    members: NeighbourStates,
    now: float,
    cfg: LawConfig,
    a_max: float,
    b_max: float,
    *,
    own_a: float = 0.0,
    u_prev: float | None = None,
    dt: float = 0.0,
    graph: PlatoonGraph | None = None,
) -> float:
    """Command of ONE vehicle at platoon slot ``rank`` (the OD4 controller service).

    ``members`` holds the latest received state of every member (the own entry is replaced by the fresh
    ``own_p``/``own_v``/``own_a`` at ``now``).  Returns the saturated, jerk-limited acceleration command.
    ``graph``: ``platoon_graph([rank], members.length, cfg, human=members.human)``, cached while the
    platoon is unchanged.
    """
    m = members.p.shape[0]
    if not 0 <= rank < m:
        raise LawError(f"rank {rank} outside the platoon of {m}")
    if m <= _SCALAR_MAX_M:
        return _step_one_scalar(rank, own_p, own_v, own_a, members, now, cfg, a_max, b_max, u_prev, dt)
    p = members.p.copy()
    v = members.v.copy()
    a = members.a.copy()
    t = members.t.copy()
    p[rank], v[rank], a[rank], t[rank] = own_p, own_v, own_a, now
    u = step(
        [rank],
        p[None, :],
        v[None, :],
        a[None, :],
        t[None, :],
        now,
        members.length,
        cfg,
        a_max,
        b_max,
        u_prev=None if u_prev is None else np.array([u_prev]),
        dt=dt,
        graph=graph,
        human=members.human,
    )
    return float(u[0])


def _sig1(x: float, b: float, eps: float) -> float:
    ax = abs(x)
    if ax < eps:
        return float(x * eps ** (b - 1.0))
    return math.copysign(ax**b, x)


def _step_one_scalar(
    rank: int,
    own_p: float,
    own_v: float,
    own_a: float,
    members: NeighbourStates,
    now: float,
    cfg: LawConfig,
    a_max: float,
    b_max: float,
    u_prev: float | None,
    dt: float,
) -> float:
    """:func:`step_one` for a small platoon, the same arithmetic as :func:`step` one float at a time
    (tests hold the two to 1e-12)."""
    p = members.p.tolist()
    v = members.v.tolist()
    lengths = members.length.tolist()
    p[rank], v[rank] = float(own_p), float(own_v)
    if cfg.predict:
        a = members.a.tolist()
        t = members.t.tolist()
        a[rank], t[rank] = float(own_a), now
        horizon = cfg.max_prediction_s
        for k in range(len(p)):
            ak, vk = a[k], v[k]
            d = min(max(now - t[k], 0.0), horizon)
            vp = vk + ak * d
            if vp < 0.0:  # braking to a stop within d: travel up to the stop only
                d = vk / max(-ak, 1e-12)
                vp = max(vk + ak * d, 0.0)
            p[k] += (vk + 0.5 * ak * d) * d
            v[k] = vp
    # virtual positions q_k = p_k + the gaps cumulated up to k (q = p - c)
    r, h = cfg.r, cfg.h
    human = members.human.tolist() if members.human is not None else None
    q = [p[0]]
    acc = 0.0
    for k in range(1, len(p)):
        hk = h + cfg.human_gap_s if human is not None and human[k] else h
        acc += r + hk * v[k] + (lengths[k - 1] if cfg.include_length else 0.0)
        q.append(p[k] + acc)
    qi, vi = q[rank], v[rank]
    bp, bv, ep, ev = cfg.beta_p, cfg.beta_v, cfg.eps_p, cfg.eps_v
    if cfg.topology == "complete":
        neighbours: range | tuple[int, ...] = range(len(p))
    else:
        neighbours = tuple(j for j in (rank - 1, rank + 1) if 0 <= j < len(p))
    term_p = term_v = 0.0
    for j in neighbours:
        if j != rank:
            term_p += _sig1(qi - q[j], bp, ep)
            term_v += _sig1(vi - v[j], bv, ev)
    u = -cfg.k_p * term_p - cfg.k_v * term_v
    if u != u:  # NaN in, NaN out (the caller rejects it)
        return u
    u = min(max(u, -b_max), a_max)
    if u_prev is not None and cfg.j_max is not None and u_prev == u_prev:
        du = cfg.j_max * dt
        u = min(max(u, u_prev - du), u_prev + du)
    return float(u)

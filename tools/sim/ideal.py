"""The ideal closed loop (``cic sim --model ideal``): the consensus law alone, vectorised over runs.

Model
-----
* Plant per vehicle: longitudinal double integrator along its own path with a first-order actuator lag
  ``tau`` (``a' = (u - a) / tau``, exact zero-order-hold discretisation), speed clipped at 0.
* Controller: the consensus law of :mod:`services.controller.law` at ``controller_rate_hz``, on each
  vehicle's *view*: its own fresh state and the latest received state of every other member.
* Network: every vehicle samples its state at ``comm.rate_hz`` (random phase per vehicle); each packet on
  each (sender, receiver) link independently is lost with probability ``loss`` or arrives after
  ``delay + U(-jitter, +jitter)`` (clipped at 0); the receiver holds the newest packet (sample and hold).
* Human-driven members follow their speed profile (a driver model ``u = k (v_ref - v)``); members leave
  the platoon once their rear has passed ``ca_exit`` and then hold their speed.

This is a model of the law for the paper's figures, not of the deployed services: every sample is stamped
exactly, and there is no comm_5g, Hermes, actuation or sensor decoding.  Safety figures come from the
deployed-code simulation.

Everything is vectorised over Monte-Carlo runs: state arrays are ``(steps, runs, vehicles)``; inside the
loop vehicles are kept in each run's virtual platoon order (frozen, all start inside the cooperation
zone), results are returned in scenario vehicle order.
"""

from __future__ import annotations

import math
import time

import numpy as np
import numpy.typing as npt

from services.common.scenario import CommConfig, Scenario
from services.controller import law
from services.controller.law import LawConfig
from services.controller.platoon import MemberInfo, virtual_platoon_order
from tools.analysis.metrics import SimResult

__all__ = ["random_initial_states", "simulate"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

DRIVER_GAIN = 1.0  # 1/s, human speed tracking


def _comm_hold_indices(steps: int, k: int, n: int, dt: float, comm: CommConfig, rng: np.random.Generator) -> IntArray:
    """Step index of the sample each receiver holds from each sender, ``(steps, K, N_rcv, N_snd)``."""
    period = 1.0 / comm.rate_hz
    horizon = steps * dt
    n_ticks = int(math.ceil(horizon / period)) + 1
    phase = rng.uniform(0.0, period, size=(k, 1, n, 1))  # per sender
    t_send = phase + np.arange(n_ticks)[None, None, None, :] * period  # (K, 1, N_snd, M)
    send_step = np.ceil(t_send / dt - 1e-9).astype(np.int64)
    shape = (k, n, n, n_ticks)
    delay = np.full(shape, comm.delay_ms * 1e-3)
    if comm.jitter_ms > 0:
        delay = delay + rng.uniform(-comm.jitter_ms, comm.jitter_ms, size=shape) * 1e-3
    delay = np.maximum(delay, 0.0)
    arrive = np.ceil((send_step * dt + delay) / dt - 1e-9).astype(np.int64)
    ok = np.broadcast_to(send_step < steps, shape) & (arrive < steps)
    if comm.loss > 0:
        ok &= rng.random(shape) >= comm.loss
    best = np.full((steps, k, n, n), -1, dtype=np.int64)
    kk, ii, jj, _ = np.nonzero(ok)
    send_b = np.broadcast_to(send_step, shape)[ok]
    np.maximum.at(best, (arrive[ok], kk, ii, jj), send_b)
    best[0] = np.maximum(best[0], 0)  # everyone knows the initial states
    held = np.maximum.accumulate(best, axis=0)
    diag = np.arange(n)
    held[:, :, diag, diag] = np.arange(steps)[:, None, None]  # own state is always fresh
    return held.astype(np.intp)


def random_initial_states(scenario: Scenario, runs: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """Independent uniform initial path positions and speeds inside the cooperation zone, ``(K, N)``."""
    n = len(scenario.vehicles)
    lo, hi = sorted(scenario.monte_carlo.p0_range)
    vlo, vhi = sorted(scenario.monte_carlo.v0_range)
    return rng.uniform(lo, hi, size=(runs, n)), rng.uniform(vlo, vhi, size=(runs, n))


def simulate(
    scenario: Scenario,
    *,
    p0: npt.ArrayLike | None = None,
    v0: npt.ArrayLike | None = None,
    seed: int = 0,
    law_cfg: LawConfig | None = None,
    comm: CommConfig | None = None,
    duration_s: float | None = None,
    stop_when_crossed: bool = False,
) -> SimResult:
    """Simulate ``K`` runs (rows of ``p0``/``v0``, default: the scenario's own initial state)."""
    t_wall = time.perf_counter()
    cfg = law_cfg or LawConfig.from_mapping(scenario.law, source=scenario.source)
    com = comm or scenario.comm
    rng = np.random.default_rng(seed)
    veh = scenario.vehicles
    n = len(veh)
    p0a = np.atleast_2d(np.asarray([v.p0 for v in veh] if p0 is None else p0, dtype=np.float64))
    v0a = np.atleast_2d(np.asarray([v.v0 for v in veh] if v0 is None else v0, dtype=np.float64))
    if p0a.shape != v0a.shape or p0a.shape[1] != n:
        raise ValueError(f"p0/v0 must be (runs, {n}), got {p0a.shape} and {v0a.shape}")
    k = p0a.shape[0]
    dt = scenario.dt
    steps = int(round((duration_s or scenario.duration_s) / dt)) + 1

    length_v = np.array([v.length for v in veh])
    human_v = np.array([v.human for v in veh])
    path_objs = [scenario.intersection.path(v.path) for v in veh]
    ca_entry_v = np.array([pth.ca_entry for pth in path_objs])
    ca_exit_v = np.array([pth.ca_exit for pth in path_objs])

    # virtual platoon order per run (frozen: everyone starts inside the cooperation zone)
    order = np.empty((k, n), dtype=np.intp)
    idx_by_name = {v.whoami: i for i, v in enumerate(veh)}
    for r in range(k):
        infos = [MemberInfo(v.whoami, float(p0a[r, i]), v.length, float(ca_exit_v[i])) for i, v in enumerate(veh)]
        order[r] = [idx_by_name[w] for w in virtual_platoon_order(infos)]

    def by_rank(x: FloatArray) -> FloatArray:  # (N,) vehicle order -> (K, N) platoon order
        return np.asarray(x[order])

    L = by_rank(length_v)
    human = by_rank(human_v).astype(bool)
    ca_exit = by_rank(ca_exit_v)
    a_max = by_rank(np.array([v.a_max for v in veh]))
    b_max = by_rank(np.array([v.b_max for v in veh]))
    tau = by_rank(np.array([v.tau for v in veh]))
    lag = np.where(tau > 0, 1.0 - np.exp(-dt / np.where(tau > 0, tau, 1.0)), 1.0)
    kk = np.arange(k)[:, None]
    p = p0a[kk, order].copy()
    v = v0a[kk, order].copy()
    acc = np.zeros((k, n))
    u_prev = np.zeros((k, n))
    member = np.ones((k, n), dtype=bool)

    # human speed profiles (NaN: hold the initial speed)
    tgrid: FloatArray = np.arange(steps, dtype=np.float64) * dt
    vref_tab = np.full((steps, n), np.nan)
    for i, vs in enumerate(veh):
        if vs.speed_profile is not None:
            tp, vp = np.array(vs.speed_profile).T
            vref_tab[:, i] = np.interp(tgrid, tp, vp)
    vref_tab = vref_tab[:, order]  # (steps, K, N)
    v_init = v.copy()

    held = _comm_hold_indices(steps, k, n, dt, com, rng)
    hp = np.empty((steps, k, n))
    hv = np.empty((steps, k, n))
    ha = np.empty((steps, k, n))
    hu = np.empty((steps, k, n))
    k3 = np.arange(k)[:, None, None]
    j3 = np.arange(n)[None, None, :]
    rows = np.arange(n)
    exit_line = ca_exit + L
    any_human = bool(human.any())
    if any_human:
        vref_tab = np.where(np.isnan(vref_tab), v_init[None], vref_tab)
    neg_b = -b_max
    zeros_view = np.zeros((k, n, n))
    half_dt = 0.5 * dt
    last = steps
    graph: law.PlatoonGraph | None = None
    for s in range(steps):
        hp[s] = p
        hv[s] = v
        ha[s] = acc
        idx = held[s]  # (K, N_rcv, N_snd): sample step each vehicle holds from each other one
        if graph is None:
            graph = law.platoon_graph(rows, L, cfg, member, human)
        if cfg.predict:
            pv, vv, av, tv = hp[idx, k3, j3], hv[idx, k3, j3], ha[idx, k3, j3], idx * dt
        else:
            pv, vv, av, tv = hp[idx, k3, j3], hv[idx, k3, j3], zeros_view, 0.0
        u = law.step(rows, pv, vv, av, tv, s * dt, L, cfg, a_max, b_max, u_prev=u_prev, dt=dt, graph=graph)
        if any_human:
            u_h = np.minimum(np.maximum(DRIVER_GAIN * (vref_tab[s] - v), neg_b), a_max)
            u = np.where(human, u_h, u)
        hu[s] = u
        u_prev = u
        # plant: first-order lag (ZOH), then double integrator; no reversing
        acc = acc + (u - acc) * lag
        v_new = np.maximum(v + acc * dt, 0.0)
        p = p + (v + v_new) * half_dt
        acc = np.where(v_new > 0.0, acc, np.maximum(acc, 0.0))
        v = v_new
        left = (p > exit_line) & member
        if left.any():
            member = member & ~left
            graph = None
            if stop_when_crossed and not member.any():
                last = s + 1
                break

    inv = np.argsort(order, axis=1)

    def to_vehicle_order(x: FloatArray) -> FloatArray:
        return np.asarray(x[:last][:, kk, inv])

    return SimResult(
        t=tgrid[:last],
        p=to_vehicle_order(hp),
        v=to_vehicle_order(hv),
        a=to_vehicle_order(ha),
        u=to_vehicle_order(hu),
        order=order,
        names=scenario.names,
        length=length_v,
        human=human_v,
        ca_entry=ca_entry_v,
        ca_exit=ca_exit_v,
        p0=p0a,
        v0=v0a,
        law=cfg,
        wall_s=time.perf_counter() - t_wall,
    )

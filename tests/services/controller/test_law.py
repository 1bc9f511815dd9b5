"""The consensus law against hand-computed values, its structure (antisymmetry, conservation) and add-ons."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.controller import law
from services.controller.law import Exponents, LawConfig, LawError, NeighbourStates, Topology

# 4^(2/3), 2^(2/3) for alpha = 0.5 (position exponent 2a/(1+a) = 2/3, speed exponent a = 1/2)
C4 = 4.0 ** (2.0 / 3.0)  # 2.519842...
C2 = 2.0 ** (2.0 / 3.0)  # 1.587401...


def test_two_vehicles_by_hand() -> None:
    # alpha = 0.5, h = 1 s, r = 10 m, L_0 = 5 m.  Leader p0 = 0, v0 = 10; follower p1 = -20, v1 = 9.
    # gap behind the leader: r + h v1 + L0 = 10 + 9 + 5 = 24 (the follower's own speed), so D_10 = -24.
    # x_10 = p1 - p0 - D_10 = -20 - 0 + 24 = 4 (4 m too close); v1 - v0 = -1.
    # u_1 = -sig(4)^(2/3) - sig(-1)^(1/2) = -2.5198 + 1 = -1.5198 ; u_0 = -u_1 = +1.5198.
    cfg = LawConfig(alpha=0.5, h=1.0, r=10.0, exponents="paper")
    u = law.consensus_input([0.0, -20.0], [10.0, 9.0], [5.0, 4.6], cfg)
    np.testing.assert_allclose(u, [C4 - 1.0, -(C4 - 1.0)], rtol=1e-12)
    assert u[1] == pytest.approx(-1.5198421, abs=1e-6)


def test_three_vehicles_complete_and_chain_by_hand() -> None:
    # alpha = 0.5, h = 0, r = 10, no lengths: offsets c = [0, -10, -20].
    # p = [0, -12, -18] -> q = p - c = [0, -2, 2]; v = [10, 10, 11].
    # complete:
    #   u0 = -[sig(0+2) + sig(0-2)]^(2/3) - [sig(0) + sig(-1)]^(1/2) = -(C2 - C2) + 1 = 1
    #   u1 = -[sig(-2) + sig(-4)] - [sig(0) + sig(-1)] = C2 + C4 + 1 = 5.1072
    #   u2 = -[sig(2) + sig(4)] - [sig(1) + sig(1)] = -(C2 + C4) - 2 = -6.1072
    # chain (0-1, 1-2):
    #   u0 = -sig(2) - sig(0) = -C2 ; u1 = same as complete ; u2 = -sig(4) - sig(1) = -C4 - 1
    cfg = LawConfig(alpha=0.5, h=0.0, r=10.0, include_length=False, exponents="paper")
    p, v, ln = [0.0, -12.0, -18.0], [10.0, 10.0, 11.0], [4.0, 4.0, 4.0]
    np.testing.assert_allclose(law.consensus_input(p, v, ln, cfg), [1.0, C2 + C4 + 1.0, -(C2 + C4) - 2.0], rtol=1e-12)
    chain = LawConfig(alpha=0.5, h=0.0, r=10.0, include_length=False, topology="chain", exponents="paper")
    np.testing.assert_allclose(law.consensus_input(p, v, ln, chain), [-C2, C2 + C4 + 1.0, -C4 - 1.0], rtol=1e-12)


def test_desired_offsets_use_follower_speed_and_leader_length() -> None:
    # h = 1, r = 10: D[0,1] = r + h v1 + L0 = 10 + 9 + 5 = 24 ; D[1,2] = 10 + 8 + 4.6 = 22.6
    cfg = LawConfig(alpha=0.5, h=1.0, r=10.0)
    d = law.desired_offset_matrix([10.0, 9.0, 8.0], [5.0, 4.6, 4.0], cfg)
    assert d[0, 1] == pytest.approx(24.0) and d[1, 2] == pytest.approx(22.6) and d[0, 2] == pytest.approx(46.6)
    np.testing.assert_allclose(d, -d.T)
    # the leader's own speed does not enter any gap; the follower's does
    d2 = law.desired_offset_matrix([30.0, 9.0, 8.0], [5.0, 4.6, 4.0], cfg)
    np.testing.assert_allclose(d2, d)
    d3 = law.desired_offset_matrix([10.0, 10.0, 8.0], [5.0, 4.6, 4.0], cfg)
    assert d3[0, 1] == pytest.approx(25.0)
    no_len = LawConfig(alpha=0.5, h=1.0, r=10.0, include_length=False)
    assert law.desired_offset_matrix([10.0, 9.0], [5.0, 4.6], no_len)[0, 1] == pytest.approx(19.0)


def test_spacing_errors_sign() -> None:
    cfg = LawConfig(alpha=0.5, h=1.0, r=10.0)
    # follower at -20 where -24 is desired: 4 m too close -> +4
    np.testing.assert_allclose(law.spacing_errors([0.0, -20.0], [10.0, 9.0], [5.0, 4.6], cfg), [4.0])
    np.testing.assert_allclose(law.spacing_errors([0.0, -30.0], [10.0, 9.0], [5.0, 4.6], cfg), [-6.0])


def test_gap_in_front_of_a_human_driven_member_includes_the_rear_clearance_margin() -> None:
    # h = 1, r = 10, human_gap_s = 0.8: the human-driven follower's gap is 10 + (1 + 0.8) 9 + 5 = 31.2 m
    cfg = LawConfig(alpha=0.5, h=1.0, r=10.0, human_gap_s=0.8)
    v, ln = [10.0, 9.0, 8.0], [5.0, 4.6, 4.0]
    d = law.desired_offset_matrix(v, ln, cfg, human=[False, True, False])
    assert d[0, 1] == pytest.approx(31.2) and d[1, 2] == pytest.approx(22.6)
    np.testing.assert_allclose(law.spacing_errors([0.0, -31.2, -53.8], v, ln, cfg, [False, True, False]), [0.0, 0.0])
    # a human-driven member that crosses first (the paper's trial) has no gap: the paper's formation
    np.testing.assert_allclose(
        law.desired_offset_matrix(v, ln, cfg, human=[True, False, False]), law.desired_offset_matrix(v, ln, cfg)
    )
    # 0 gives the paper's formation with humans too
    paper = LawConfig(alpha=0.5, h=1.0, r=10.0, human_gap_s=0.0)
    np.testing.assert_allclose(
        law.desired_offset_matrix(v, ln, paper, human=[False, True, True]), law.desired_offset_matrix(v, ln, cfg)
    )
    # the law drives towards that formation: the vehicle ahead of the human is 6 m short of the margin
    u = law.consensus_input([0.0, -25.2], [9.0, 9.0], [5.0, 4.6], cfg, human=[False, True])
    assert u[0] > 0.0 > u[1]  # the one ahead pulls away (the human ignores its command)
    assert law.consensus_input([0.0, -31.2], [9.0, 9.0], [5.0, 4.6], cfg, human=[False, True]) == pytest.approx(
        [0.0, 0.0]
    )
    # batched graphs and a member mask agree with the one-view form
    g = law.platoon_graph([0, 1, 2], ln, cfg, human=[False, True, False])
    q = g.virtual_positions([0.0, -31.2, -53.8], v)
    np.testing.assert_allclose(np.diff(q), [0.0, 0.0], atol=1e-12)


platoons = st.integers(min_value=2, max_value=8).flatmap(
    lambda m: st.tuples(
        st.lists(st.floats(-300, 50), min_size=m, max_size=m),
        st.lists(st.floats(0, 30), min_size=m, max_size=m),
        st.lists(st.floats(0, 20), min_size=m, max_size=m),
        st.floats(0.05, 0.95),
        st.floats(0, 2),
        st.floats(0, 20),
        st.sampled_from(["complete", "chain"]),
        st.sampled_from(["paper", "homogeneous"]),
        st.floats(0, 2),
    )
)


@settings(max_examples=200, deadline=None)
@given(platoons)
def test_conservation_and_antisymmetry(args) -> None:  # type: ignore[no-untyped-def]
    p, v, ln, alpha, h, r, topo, ex, eps = args
    cfg = LawConfig(alpha=alpha, h=h, r=r, topology=topo, exponents=ex, eps_p=eps, eps_v=eps / 4)
    u = law.consensus_input(p, v, ln, cfg)
    scale = max(1.0, float(np.abs(u).max()))
    # symmetric graph, antisymmetric D, odd sig: the pairwise terms cancel, sum of u is zero
    assert abs(float(u.sum())) <= 1e-9 * scale * len(p)
    d = law.desired_offset_matrix(v, ln, cfg)
    np.testing.assert_allclose(d, -d.T, atol=1e-9)


def test_sig_and_boundary_layer() -> None:
    x = np.array([-2.0, -0.5, 0.0, 0.1, 0.5, 3.0])
    np.testing.assert_allclose(law.sig(x, 0.5), np.sign(x) * np.sqrt(np.abs(x)))
    eps = 0.5
    y = law.sig(x, 0.5, eps)
    # outside the layer unchanged, inside linear with slope eps^(b-1), continuous at |x| = eps
    np.testing.assert_allclose(y[[0, 4, 5]], law.sig(x[[0, 4, 5]], 0.5))
    assert y[3] == pytest.approx(0.1 * eps**-0.5)
    assert y[2] == 0.0
    assert law.sig(0.4999999, 0.5, eps) == pytest.approx(law.sig(0.5, 0.5), rel=1e-6)


def test_saturation_and_jerk_limit() -> None:
    np.testing.assert_allclose(law.saturate([-9.0, 0.5, 9.0], 2.0, 4.0), [-4.0, 0.5, 2.0])
    np.testing.assert_allclose(law.jerk_limit([-4.0, 0.5, 2.0], [0.0, 0.0, 1.9], 0.01, 10.0), [-0.1, 0.1, 2.0])
    np.testing.assert_allclose(law.jerk_limit([3.0], [0.0], 0.01, None), [3.0])


def test_prediction() -> None:
    # dt = 0.2 s: p + v dt + a dt^2 / 2 = 10 + 2 + 0.5*1*0.04 = 12.02 ; v + a dt = 10.2
    p, v = law.predict(10.0, 10.0, 1.0, 0.8, 1.0)
    assert float(p) == pytest.approx(12.02) and float(v) == pytest.approx(10.2)
    # braking at 4 m/s^2 from 1 m/s stops after 0.25 s and 0.125 m, it does not reverse
    p, v = law.predict(0.0, 1.0, -4.0, 0.0, 1.0)
    assert float(p) == pytest.approx(0.125) and float(v) == 0.0
    # never further than max_horizon, never backwards in time
    p, _ = law.predict(0.0, 10.0, 0.0, 0.0, 5.0, max_horizon=0.5)
    assert float(p) == pytest.approx(5.0)
    p, _ = law.predict(0.0, 10.0, 0.0, 2.0, 1.0)
    assert float(p) == 0.0


def test_step_one_and_step_all_share_the_core() -> None:
    cfg = LawConfig(alpha=0.1, h=0.8, r=10.0, predict=True, eps_p=0.5, eps_v=0.1)
    rng = np.random.default_rng(1)
    m = 4
    p = -np.sort(rng.uniform(0, 200, m))
    v = rng.uniform(8, 12, m)
    a = rng.uniform(-1, 1, m)
    t = np.full(m, 9.93)
    ln = np.array([7.8, 4.6, 4.6, 4.6])
    now = 10.0
    # all vehicles: each row its own view (own entry fresh at now), the same neighbour data otherwise
    views_p = np.tile(p, (m, 1))
    views_v = np.tile(v, (m, 1))
    views_a = np.tile(a, (m, 1))
    views_t = np.tile(t, (m, 1))
    own_p = p + 0.3
    own_v = v + 0.05
    for i in range(m):
        views_p[i, i], views_v[i, i], views_a[i, i], views_t[i, i] = own_p[i], own_v[i], a[i], now
    u_all = law.step(np.arange(m), views_p, views_v, views_a, views_t, now, ln, cfg, 2.0, 4.0)
    members = NeighbourStates.from_lists(p, v, a, t, ln)
    for i in range(m):
        u_i = law.step_one(i, own_p[i], own_v[i], members, now, cfg, 2.0, 4.0, own_a=a[i])
        assert u_i == pytest.approx(u_all[i], abs=1e-12)
    # human-driven rows are neighbours but get no command
    u_h = law.step(
        np.arange(m), views_p, views_v, views_a, views_t, now, ln, cfg, 2.0, 4.0, actuated=[False, True, True, True]
    )
    assert np.isnan(u_h[0]) and np.allclose(u_h[1:], u_all[1:])


@settings(max_examples=300, deadline=None)
@given(
    m=st.integers(1, 30),
    seed=st.integers(0, 2**31 - 1),
    exponents=st.sampled_from(["paper", "homogeneous"]),
    topology=st.sampled_from(["complete", "chain"]),
    predict=st.booleans(),
    include_length=st.booleans(),
    eps=st.booleans(),
    jerk=st.booleans(),
)
def test_step_one_fast_path_is_the_vectorised_law(
    m: int,
    seed: int,
    exponents: Exponents,
    topology: Topology,
    predict: bool,
    include_length: bool,
    eps: bool,
    jerk: bool,
) -> None:
    """step_one's plain-Python path (small platoons) gives what law.step gives for the same view, in every
    configuration: prediction (with vehicles braking to a stop), both exponent forms, both topologies,
    human-driven members (their larger gap)."""
    cfg = LawConfig(
        alpha=0.5,
        exponents=exponents,
        topology=topology,
        predict=predict,
        include_length=include_length,
        eps_p=0.5 if eps else 0.0,
        eps_v=0.1 if eps else 0.0,
        j_max=5.0 if jerk else None,
    )
    rng = np.random.default_rng(seed)
    p = -np.sort(rng.uniform(0, 300, m))
    v = rng.uniform(0, 12, m)
    a = rng.uniform(-4, 2, m)
    t = 10.0 - rng.uniform(0, 1.5, m)
    ln = rng.uniform(4, 12, m)
    now, rank = 10.0, int(rng.integers(0, m))
    own_p, own_v, own_a = p[rank] + 0.2, v[rank] + 0.1, a[rank]
    u_prev = float(rng.uniform(-2, 2))
    human = rng.uniform(0, 1, m) < 0.3
    members = NeighbourStates.from_lists(p, v, a, t, ln, human)
    got = law.step_one(rank, own_p, own_v, members, now, cfg, 2.0, 4.0, own_a=own_a, u_prev=u_prev, dt=0.02)
    vp, vv, va, vt = (x.copy()[None, :] for x in (p, v, a, t))
    vp[0, rank], vv[0, rank], va[0, rank], vt[0, rank] = own_p, own_v, own_a, now
    want = law.step([rank], vp, vv, va, vt, now, ln, cfg, 2.0, 4.0, u_prev=[u_prev], dt=0.02, human=human)[0]
    assert got == pytest.approx(want, abs=1e-9, rel=1e-12)


def test_step_saturates_and_limits_jerk() -> None:
    cfg = LawConfig(alpha=0.5, h=1.0, r=10.0, j_max=5.0)
    p = np.array([[0.0, -5.0]])  # follower 19 m too close: a hard brake
    v = np.array([[10.0, 10.0]])
    u = law.step([1], p, v, np.zeros_like(p), np.zeros_like(p), 0.0, [5.0, 4.6], cfg, 2.0, 4.0)
    assert u[0] == pytest.approx(-4.0)  # saturated at -b_max (raw: -(19^(2/3)) = -7.1)
    u = law.step([1], p, v, np.zeros_like(p), np.zeros_like(p), 0.0, [5.0, 4.6], cfg, 2.0, 4.0, u_prev=[0.0], dt=0.1)
    assert u[0] == pytest.approx(-0.5)  # jerk-limited: 5 m/s^3 * 0.1 s


def test_member_mask_ignores_non_members() -> None:
    cfg = LawConfig(alpha=0.3, h=0.8, r=10.0)
    p = np.array([5.0, -20.0, -48.0, -70.0])
    v = np.array([10.0, 9.0, 11.0, 10.0])
    ln = np.array([7.8, 4.6, 4.6, 4.6])
    member = np.array([False, True, True, True])  # the first one has crossed
    u = law.consensus_input(p, v, ln, cfg, member=member)
    assert u[0] == 0.0
    np.testing.assert_allclose(u[1:], law.consensus_input(p[1:], v[1:], ln[1:], cfg))
    # a hole in the middle: the chain links the neighbouring members
    chain = LawConfig(alpha=0.3, h=0.8, r=10.0, topology="chain")
    hole = np.array([True, False, True, True])
    u = law.consensus_input(p, v, ln, chain, member=hole)
    np.testing.assert_allclose(u[[0, 2, 3]], law.consensus_input(p[[0, 2, 3]], v[[0, 2, 3]], ln[[0, 2, 3]], chain))


def test_platoon_graph_batched() -> None:
    cfg = LawConfig()
    rng = np.random.default_rng(5)
    p = -np.sort(rng.uniform(0, 200, (6, 3)), axis=1)
    v = rng.uniform(8, 12, (6, 3))
    ln = np.tile([7.8, 4.6, 4.6], (6, 1))
    u = law.consensus_input(p, v, ln, cfg)
    for k in range(6):
        np.testing.assert_allclose(u[k], law.consensus_input(p[k], v[k], ln[k], cfg))


def test_config_validation() -> None:
    with pytest.raises(LawError):
        LawConfig(alpha=1.0)
    with pytest.raises(LawError):
        LawConfig(topology="ring")  # type: ignore[arg-type]
    with pytest.raises(LawError):
        LawConfig(eps_p=-1.0)
    with pytest.raises(LawError):
        law.step_one(3, 0.0, 0.0, NeighbourStates.from_lists([0.0], [0.0], [0.0], [0.0], [4.0]), 0.0, LawConfig(), 2, 4)
    paper = LawConfig(alpha=0.5, exponents="paper")
    assert paper.beta_p == pytest.approx(2 / 3) and paper.beta_v == 0.5
    hom = LawConfig(alpha=0.5)  # the default: the finite-time form
    assert hom.exponents == "homogeneous" and hom.beta_p == 0.5 and hom.beta_v == pytest.approx(2 / 3)


DT = 4e-3


def _ideal_errors(cfg: LawConfig, t_end: float, dt: float = DT) -> np.ndarray:
    """Ideal loop (shared exact states, no lag, no saturation), RK4: max |spacing error|, |speed diff|."""
    p = np.array([0.0, -5.0, -30.0])
    v = np.array([10.0, 12.0, 9.0])
    ln = np.zeros(3)
    rows = np.arange(3)
    graph = law.platoon_graph(rows, ln, cfg)

    def f(p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pv, vv = np.broadcast_to(p, (3, 3)), np.broadcast_to(v, (3, 3))
        return v, law.consensus_rows(rows, pv, vv, ln, cfg, graph=graph)

    out = []
    for _ in range(int(t_end / dt)):
        k1 = f(p, v)
        k2 = f(p + dt / 2 * k1[0], v + dt / 2 * k1[1])
        k3 = f(p + dt / 2 * k2[0], v + dt / 2 * k2[1])
        k4 = f(p + dt * k3[0], v + dt * k3[1])
        p = p + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        out.append(max(np.abs(law.spacing_errors(p, v, ln, cfg)).max(), np.abs(np.diff(v)).max()))
    return np.array(out)


def _first_below(err: np.ndarray, tol: float, dt: float = DT) -> float:
    idx = np.nonzero(err < tol)[0]
    return float(idx[0] * dt) if idx.size else float("inf")


def test_finite_time_convergence_ideal() -> None:
    """Finite time: the error collapses from 1e-2 to 1e-7 in a fraction of the time it took to get to 1e-2.

    An exponentially converging loop needs equal time per decade; the homogeneous finite-time law of
    negative degree needs ever less (the per-decade times shrink geometrically towards the settling time).
    """
    cfg = LawConfig(alpha=0.5, h=0.0, r=10.0, include_length=False, exponents="homogeneous")
    err = _ideal_errors(cfg, 8.0)
    t2, t7 = _first_below(err, 1e-2), _first_below(err, 1e-7)
    assert t7 < 7.5, "did not reach 1e-7 within 7.5 s"
    assert (t7 - t2) < 0.25 * t2, (t2, t7)
    assert err[int(t7 / DT) :].max() < 1e-6  # and stays there
    # control: a (nearly) linear law, alpha -> 1, converges exponentially: the same test fails for it
    lin = _ideal_errors(LawConfig(alpha=0.999, h=0.0, r=10.0, include_length=False, exponents="homogeneous"), 12.0)
    l2, l7 = _first_below(lin, 1e-2), _first_below(lin, 1e-7)
    assert (l7 - l2) > 0.5 * l2, (l2, l7)


def test_paper_exponents_only_converge_polynomially() -> None:
    """Documented finding: with the paper's exponent assignment the ideal loop is not finite-time."""
    cfg = LawConfig(alpha=0.5, h=0.0, r=10.0, include_length=False, exponents="paper")
    err = _ideal_errors(cfg, 14.0)
    t2 = _first_below(err, 1e-2)
    assert t2 < 14.0
    # still above 1e-4 after more than twice the time it took to reach 1e-2
    assert _first_below(err, 1e-4) == float("inf")

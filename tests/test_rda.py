"""RDA baseline: collision-free plans on small scenarios (exact alpha*) with the stopping test firing; its primal QP
against the project's StateInputQP (no obstacle) and against a cvxpy model of the same step (obstacles, the
adaptive distance, the obstacle weights); its clarabel dual SOCP against a cvxpy solve of the same problem, against
certificates and a distance QP; the slack rule against an interior-point solve of the original's formulation; the
multiplier updates and residuals; the named penalties and the nearest-K default."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch
from planner_flights import receding_horizon

from flightstack.collision import min_scale_batch
from flightstack.planners.base import PlanStatus, VehicleState
from flightstack.planners.rda import RDAConfig, RDAPlanner, _Iterate, rda_residuals
from flightstack.planners.rda_socp import RDADualSOCP
from flightstack.planners.registry import make_planner
from flightstack.solvers.state_qp import StateInputQP
from sim.world import make_scenario


def _state_iterate(planner: RDAPlanner, S: np.ndarray, M: int, F: int) -> _Iterate:
    N, T = len(planner.parts), planner.horizon
    return _Iterate(
        states=S,
        inputs=np.tile(planner.u_hover, (T, 1)),
        lam=np.zeros((N, M, T, F)),
        mu=np.zeros((N, M, T, planner.nr)),
        zeta=np.zeros((N, M, T)),
        xi=np.zeros((N, M, T, 3)),
        z=np.zeros((N, M, T)),
    )


def _obstacle_arrays(obstacles):
    """Zero-padded (as the planner pads) obstacle arrays and the face counts."""
    F = max(o.n_faces for o in obstacles)
    A = np.stack([np.concatenate([o.A, np.zeros((F - o.n_faces, 3))]) for o in obstacles])
    b = np.stack([np.concatenate([o.b, np.zeros(F - o.n_faces)]) for o in obstacles])
    return A, b, [o.n_faces for o in obstacles]


def _states_near(sc, T, seed=3):
    rng = np.random.default_rng(seed)
    S = np.zeros((T + 1, 9))
    S[:, 1] = np.linspace(3.0, 5.0, T + 1)
    S[:, 0] = 0.3 * rng.standard_normal()
    S[:, 2] = 1.0
    S[:, 6:9] = 0.05 * rng.standard_normal((T + 1, 3))
    return S


@pytest.mark.parametrize("scenario,n_steps,t0", [("wall", 34, 0.0), ("corridor", 12, 2.6)])
def test_rda_plans_are_collision_free(scenario, n_steps, t0):
    sc = make_scenario(scenario, 0)
    planner = make_planner("rda", threads=2)
    assert isinstance(planner, RDAPlanner)
    try:
        plans, s_end = receding_horizon(planner, sc, n_steps, t0)
    finally:
        planner.close()
    assert all(p.status in (PlanStatus.CONVERGED, PlanStatus.MAX_ITERATIONS) for p in plans)
    # RDA's stopping test fires (before: 229 of 240 plans ran every iteration)
    assert sum(p.status == PlanStatus.CONVERGED for p in plans) >= 0.8 * len(plans)
    for k in range(0, len(plans), 3):  # exact scale LPs (HiGHS) on every third plan
        p = plans[k]
        R = planner.model.rotation(torch.tensor(p.states[1:])).numpy()
        alpha = min_scale_batch(planner.parts, sc.obstacles, R, p.states[1:, 0:3])
        assert alpha.min() >= 1.0, (k, p.message, float(alpha.min()))
        lo, hi = p.info["safety_distance_m"]
        assert 0.1 - 1e-9 <= lo <= hi <= 1.0 + 1e-9
    assert min(p.min_alpha for p in plans) >= 1.0
    start = sc.start_enu_m if t0 == 0.0 else sc.reference.window(t0, 0.1, 1)[0, :3]
    assert np.linalg.norm(s_end[:3] - start) > 1.0  # it moved along


def test_rda_primal_qp_matches_state_input_qp_without_obstacles():
    """With no obstacle the RDA primal step is the proposed planner's QP: same solution as StateInputQP."""
    sc = make_scenario("wall", 0)
    planner = RDAPlanner()
    s0 = np.array([0.2, 1.0, 1.1, 0.1, 0.8, 0.0, 0.02, -0.03, 0.1])
    s_ref = sc.reference.window(1.0, 0.1, planner.horizon + 1)
    U = np.tile(planner.u_hover, (planner.horizon, 1))
    it = _state_iterate(planner, planner.model.rollout(torch.tensor(s0), torch.tensor(U)).numpy(), 0, 8)
    ok, msg = planner.state_update(it, s0, s_ref, np.zeros((0, 8, 3)), np.zeros((0, 8)))
    assert ok, msg
    m = planner.model
    s_min, s_max = m.state_bounds()
    u_min, u_max = m.input_bounds()
    ref = StateInputQP(
        planner.horizon,
        Q_s=planner.Q_s,
        Q_u=planner.Q_u,
        s_min=s_min,
        s_max=s_max,
        u_min=u_min,
        u_max=u_max,
        u_hover=planner.u_hover,
        eps_abs=1e-9,
        eps_rel=1e-10,
    )
    A, B, c = m.linearize(
        torch.tensor(planner.model.rollout(torch.tensor(s0), torch.tensor(U)).numpy()[:-1]), torch.tensor(U)
    )
    res = ref.solve(s0, A, B, c, s_ref)
    assert res.solved
    assert np.max(np.abs(res.states - it.states)) < 1e-5
    assert np.max(np.abs(res.inputs - it.inputs)) < 1e-5


def _primal_reference(pl, it, s0, s_ref, A, b, w):
    """The primal step as a cvxpy problem (the module docstring of rda_primal), H linearised by central
    differences of the model's rotation."""
    T, N, M = pl.horizon, it.lam.shape[0], it.lam.shape[1]
    Al, Bl, cl = pl.model.linearize_np(it.states[:-1], it.inputs)
    Sb = it.states[1:]
    R = pl.model.rotation(torch.tensor(Sb)).numpy()
    a = np.einsum("mfa,nmtf->nmta", A, it.lam)
    I0, Hm = rda_residuals(pl._G, pl._h, A, b, R, Sb[:, 0:3], it.lam, it.mu, 0.0)
    J = np.zeros((N, M, T, 3, 3))
    for k in range(3):
        d = np.zeros_like(Sb)
        d[:, 6 + k] = 1e-6
        Rp, Rm = (pl.model.rotation(torch.tensor(Sb + sg * d)).numpy() for sg in (1, -1))
        J[..., k] = np.einsum("tab,nmta->nmtb", (Rp - Rm) / 2e-6, a)
    S, U, dis = cp.Variable((T, 9)), cp.Variable((T, 4)), cp.Variable(T)
    cfg = pl.config
    cons = [S[0] == Al[0] @ s0 + Bl[0] @ U[0] + cl[0], dis >= cfg.d_min_m, dis <= cfg.d_max_m]
    cons += [S[t] == Al[t] @ S[t - 1] + Bl[t] @ U[t] + cl[t] for t in range(1, T)]
    cons += [np.tile(pl.s_min, (T, 1)) <= S, np.tile(pl.s_max, (T, 1)) >= S, pl.u_min <= U, pl.u_max >= U]
    W = np.tile(pl.Q_s, (T, 1))
    W[-1] = pl.Q_terminal
    cost = cp.sum(cp.multiply(W, cp.square(S - s_ref[1:]))) + cp.sum(cp.multiply(pl.Q_u, cp.square(U - pl.u_hover)))
    cost -= cfg.distance_gain * cp.sum(dis)
    for i in range(N):
        for j in range(M):
            v = [
                a[i, j, t] @ (S[t, 0:3] - Sb[t, 0:3]) + I0[i, j, t] - dis[t] - it.z[i, j, t] + it.zeta[i, j, t]
                for t in range(T)
            ]
            h = [Hm[i, j, t] + J[i, j, t] @ (S[t, 6:9] - Sb[t, 6:9]) + it.xi[i, j, t] for t in range(T)]
            cost += w[j] * 0.5 * pl.rho1 * cp.sum_squares(cp.neg(cp.hstack(v)))
            cost += w[j] * 0.5 * pl.rho2 * cp.sum_squares(cp.vstack(h))
    cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL)
    return S.value, U.value, dis.value


def _dual_iterate(pl, sc, obs, seed=3):
    """An iterate near the corridor's walls with duals from one dual step and non-zero multipliers."""
    T = pl.horizon
    S = _states_near(sc, T, seed)
    A, b, nf = _obstacle_arrays(obs)
    it = _state_iterate(pl, S, len(obs), A.shape[1])
    it.inputs = it.inputs + 0.05
    rng = np.random.default_rng(seed)
    it.zeta[:] = -0.05
    it.xi[:] = 0.02 * rng.standard_normal(it.xi.shape)
    it.dis = np.full(T, 0.4)
    pl.dual_update(it, A, b, nf)
    it.z[:] = 0.01 * rng.random(it.z.shape)
    return it, A, b


def test_rda_primal_qp_matches_a_cvxpy_model_of_the_step():
    """Obstacles, the adaptive distance and the obstacle weights (the last obstacle counted 3 times): the piqp
    solution equals a cvxpy solve of the same step, and the distance stays in its bounds."""
    sc = make_scenario("corridor", 0)
    pl = RDAPlanner(RDAConfig(horizon=5, threads=1, max_obstacles=4))
    obs = sc.obstacles[1::-1]  # the binding wall last: it gets the weight
    it, A, b = _dual_iterate(pl, sc, obs)
    it.weights = pl.obstacle_weights(2)
    np.testing.assert_array_equal(it.weights, [1.0, 3.0])
    s0 = it.states[0]
    s_ref = sc.reference.window(2.6, 0.1, 6)
    S_ref, U_ref, d_ref = _primal_reference(pl, it, s0, s_ref, A, b, it.weights)
    ok, msg = pl.state_update(it, s0, s_ref, A, b)
    assert ok, msg
    assert np.max(np.abs(it.states[1:] - S_ref)) < 1e-4
    assert np.max(np.abs(it.inputs - U_ref)) < 1e-4
    assert np.max(np.abs(it.dis - d_ref)) < 1e-4
    assert np.all(it.dis >= 0.1 - 1e-9) and np.all(it.dis <= 1.0 + 1e-9)


def test_rda_obstacle_weight_equals_the_original_repeating_the_last_obstacle():
    """rda_solver.py:488-490 repeats the last obstacle up to max_obs_num: the weighted primal step with 2 obstacles
    equals the unweighted one with the last obstacle listed 3 more times. The last one is the wall whose I term
    binds, so the weight reaches the slack penalty as well as the H term."""
    sc = make_scenario("corridor", 0)
    pl = RDAPlanner(RDAConfig(horizon=5, threads=1, max_obstacles=5))
    it, A, b = _dual_iterate(pl, sc, sc.obstacles[1::-1])
    rep = [0, 1, 1, 1, 1]
    it2 = _Iterate(
        states=it.states.copy(),
        inputs=it.inputs.copy(),
        lam=it.lam[:, rep].copy(),
        mu=it.mu[:, rep].copy(),
        zeta=it.zeta[:, rep].copy(),
        xi=it.xi[:, rep].copy(),
        z=it.z[:, rep].copy(),
        dis=it.dis.copy(),
    )
    it.weights = pl.obstacle_weights(2)
    s_ref = sc.reference.window(2.6, 0.1, 6)
    assert pl.state_update(it, it.states[0], s_ref, A, b)[0]
    assert pl.state_update(it2, it2.states[0], s_ref, A[rep], b[rep])[0]
    np.testing.assert_allclose(it.states, it2.states, atol=1e-6)
    np.testing.assert_allclose(it.dis, it2.dis, atol=1e-6)
    assert RDAPlanner(RDAConfig(pad_obstacles=False)).obstacle_weights(2).tolist() == [1.0, 1.0]


def _cvxpy_dual(gap, AR, A, G, h, kz, xi, wI, wH, with_z=False):
    F, K = gap.shape
    L, Mu = cp.Variable((F, K), nonneg=True), cp.Variable((G.shape[0], K), nonneg=True)
    Z = cp.Variable(K, nonneg=True)
    Im = cp.sum(cp.multiply(gap, L), axis=0) - h @ Mu + kz - (Z if with_z else 0)
    Hm = cp.vstack([G.T @ Mu[:, t] + AR[t].T @ L[:, t] for t in range(K)]) + xi
    obj = 0.5 * wI * cp.sum_squares(cp.neg(Im)) + 0.5 * wH * cp.sum_squares(Hm)
    prob = cp.Problem(cp.Minimize(obj), [cp.norm(A.T @ L, 2, axis=0) <= 1])
    prob.solve(solver=cp.CLARABEL)
    return prob.value, L.value, Mu.value, Z.value


def _socp_instance(sc, pl, T, j=0, i=1, shift=0.0, seed=4):
    rng = np.random.default_rng(seed)
    S = _states_near(sc, T, seed)
    S[1:, 0] += shift
    ob, part = sc.obstacles[j], pl.parts[i]
    A, b, G, h = np.asarray(ob.A), np.asarray(ob.b), np.asarray(part.A), np.asarray(part.b)
    R = pl.model.rotation(torch.tensor(S[1:])).numpy()
    gap = A @ S[1:, 0:3].T - b[:, None]
    AR = np.einsum("fa,tab->tfb", A, R)
    return gap, AR, A, G, h, -0.4 + 0.1 * rng.standard_normal(T), 0.05 * rng.standard_normal((T, 3))


@pytest.mark.parametrize("wI,wH,kz_shift", [(1.0, 1.0, 0.0), (200.0, 1.0, 0.0), (300.0, 300.0, -2.0)])
def test_rda_clarabel_socp_equals_the_cvxpy_solve(wI, wH, kz_shift):
    """The dual SOCP on cached clarabel data has the optimum of the same problem written in cvxpy (clarabel), and
    its (lam, mu) attain that optimum in the cvxpy objective."""
    sc = make_scenario("corridor", 0)
    pl = RDAPlanner(RDAConfig(threads=1))
    T = 8
    gap, AR, A, G, h, kz, xi = _socp_instance(sc, pl, T)
    kz = kz + kz_shift
    prob = RDADualSOCP(A.shape[0], G.shape[0], T)
    lam, mu, status = prob.solve(gap, AR, A, G, h, kz, xi, wI, wH)
    assert status == "Solved"
    ref, L, Mu, _ = _cvxpy_dual(gap, AR, A, G, h, kz, xi, wI, wH)
    assert abs(prob.last_objective - ref) <= 1e-6 * max(1.0, abs(ref))
    Im = (gap * lam).sum(0) - h @ mu + kz
    Hm = np.einsum("rc,rt->tc", G, mu) + np.einsum("tfc,ft->tc", AR, lam) + xi
    mine = 0.5 * wI * (np.minimum(Im, 0) ** 2).sum() + 0.5 * wH * (Hm**2).sum()
    assert abs(mine - ref) <= 1e-6 * max(1.0, abs(ref))
    assert np.linalg.norm(A.T @ lam, axis=0).max() <= 1 + 1e-7
    if kz_shift < 0:  # the I term binds at every step: a unique optimum, the same multipliers
        assert np.abs(lam - L).max() < 1e-4 and np.abs(mu - Mu).max() < 1e-4


def test_rda_slack_is_the_centre_an_interior_point_solver_returns():
    """The original's z is a variable of the dual problem with every value in [0, max(0, x)] optimal; an
    interior-point solve of that formulation returns about the centre, the value the planner sets."""
    sc = make_scenario("corridor", 0)
    pl = RDAPlanner(RDAConfig(threads=1))
    gap, AR, A, G, h, kz, xi = _socp_instance(sc, pl, 8)
    kz = kz + 1.5  # slack at every step
    _, L, Mu, Z = _cvxpy_dual(gap, AR, A, G, h, kz, xi, 1.0, 1.0, with_z=True)
    x = (gap * L).sum(0) - h @ Mu + kz
    assert np.all(x > 0.05)
    assert np.all(np.abs(Z - 0.5 * x) <= 0.1 * x), (Z / x).round(3)


def test_rda_dual_socp_gives_distance_certificates():
    """Zero multipliers and no required distance at clear states: the SOCP optimum is a certificate (H = 0,
    I >= 0), and its bound never exceeds the true distance (clarabel QP)."""
    sc = make_scenario("wall", 0)
    planner = RDAPlanner({"d_min_m": 0.0, "d_max_m": 0.0, "threads": 1})
    wall = sc.obstacles[0]
    T = planner.horizon
    S = np.zeros((T + 1, 9))
    S[:, 0] = np.linspace(-0.3, 0.6, T + 1)
    S[:, 1] = np.linspace(3.0, 4.3, T + 1)
    S[:, 2] = 1.0
    S[:, 6] = 0.1  # rolled, so the parts' faces are not aligned with the wall's
    A, b, nf = _obstacle_arrays([wall])
    it = _state_iterate(planner, S, 1, A.shape[1])
    n, n_fail, _ = planner.dual_update(it, A, b, nf)
    assert n == len(planner.parts) and n_fail == 0
    R = planner.model.rotation(torch.tensor(S[1:])).numpy()
    Im, Hm = rda_residuals(planner._G, planner._h, A, b, R, S[1:, 0:3], it.lam, it.mu, 0.0)
    assert np.abs(Hm).max() < 1e-5
    assert Im.min() > -1e-5
    assert np.linalg.norm(np.einsum("mfa,nmtf->nmta", A, it.lam), axis=-1).max() <= 1 + 1e-6
    x, y = cp.Variable(3), cp.Variable(3)
    for i, part in enumerate(planner.parts):
        for t in (0, T // 2, T - 1):
            prob = cp.Problem(
                cp.Minimize(cp.sum_squares(R[t] @ x + S[t + 1, 0:3] - y)), [part.A @ x <= part.b, wall.A @ y <= wall.b]
            )
            prob.solve(solver=cp.CLARABEL)
            assert Im[i, 0, t] <= np.sqrt(max(prob.value, 0.0)) + 1e-4


def test_rda_socp_groupings_and_threads_agree():
    """One SOCP per (part, obstacle) over the horizon == one per (part, obstacle, step) (the problem separates);
    the thread pool gives the serial result."""
    sc = make_scenario("corridor", 0)
    T = 6
    S = _states_near(sc, T)
    obs = sc.obstacles[:2]
    A, b, nf = _obstacle_arrays(obs)
    xi = 0.01 * np.random.default_rng(3).standard_normal((5, 2, T, 3))
    out = {}
    for grouping, threads in (("horizon", 1), ("step", 1), ("horizon", 3)):
        pl = RDAPlanner(RDAConfig(horizon=T, socp_grouping=grouping, threads=threads, d_min_m=0.3))
        it = _state_iterate(pl, S, len(obs), A.shape[1])
        it.zeta[:] = -0.05
        it.xi[:] = xi
        pl.dual_update(it, A, b, nf)
        pl.close()
        R = pl.model.rotation(torch.tensor(S[1:])).numpy()
        Im, Hm = rda_residuals(pl._G, pl._h, A, b, R, S[1:, 0:3], it.lam, it.mu, 0.3)
        out[grouping, threads] = (
            0.5 * pl.rho1_dual * (np.minimum(Im + it.zeta, 0) ** 2).sum() + 0.5 * pl.rho2 * ((Hm + it.xi) ** 2).sum(),
            it.lam,
        )
    ref = out["horizon", 1][0]
    assert abs(ref - out["step", 1][0]) <= 1e-5 * max(1.0, ref)
    np.testing.assert_allclose(out["horizon", 3][1], out["horizon", 1][1], atol=1e-12)
    assert np.all(it.lam[:, 0, :, nf[0] :] == 0.0) and np.all(it.lam[:, 1, :, nf[1] :] == 0.0)  # padded faces


def test_rda_multiplier_updates_and_residuals_follow_the_original():
    """z = max(0, I - dis + zeta) / 2 after the dual step; zeta <- zeta + I - dis - z, xi <- xi + H; the primal
    residual is ||H|| (rda_solver.py:687) and the dual one the mean of ||d lam||^2 + ||d mu||^2 + ||d z||^2."""
    sc = make_scenario("corridor", 0)
    pl = RDAPlanner(RDAConfig(horizon=5, threads=1))
    T = 5
    S = _states_near(sc, T)
    obs = sc.obstacles[:2]
    A, b, nf = _obstacle_arrays(obs)
    it = _state_iterate(pl, S, 2, A.shape[1])
    it.dis = np.full(T, 0.3)
    it.zeta[:] = 0.02
    lam0, mu0, z0, zeta0, xi0 = it.lam.copy(), it.mu.copy(), it.z.copy(), it.zeta.copy(), it.xi.copy()
    _, _, r_dual = pl.dual_update(it, A, b, nf)
    R = pl.model.rotation(torch.tensor(S[1:])).numpy()
    Im, Hm = rda_residuals(pl._G, pl._h, A, b, R, S[1:, 0:3], it.lam, it.mu, 0.3)
    np.testing.assert_allclose(it.z, 0.5 * np.maximum(0.0, Im + zeta0), atol=1e-12)
    d = ((it.lam - lam0) ** 2).sum((2, 3)) + ((it.mu - mu0) ** 2).sum((2, 3)) + ((it.z - z0) ** 2).sum(2)
    assert r_dual == pytest.approx(d.mean(), rel=1e-12)
    r_pri = pl.multiplier_update(it, A, b)
    np.testing.assert_allclose(it.zeta, zeta0 + Im - it.z, atol=1e-12)
    np.testing.assert_allclose(it.xi, xi0 + Hm, atol=1e-12)
    assert r_pri == pytest.approx(np.linalg.norm(Hm), rel=1e-12)


def test_rda_plan_reports_socps_and_its_safety_distance():
    sc = make_scenario("wall", 0)
    planner = RDAPlanner({"threads": 1})
    s = VehicleState(2.6, np.array([0.0, 2.8, 1.0]), np.array([0.0, 1.0, 0.0]), np.zeros(3))
    plan = planner.plan(s, sc.reference, sc.obstacles)
    assert plan.iterations >= 1
    assert plan.info["n_socps"] == plan.iterations * len(planner.parts)
    it = planner.last_iterate
    assert plan.info["safety_distance_m"] == (it.dis.min(), it.dis.max())
    assert plan.info["optimizer_clearance_m"] == 0.1  # the supervisor reports d_min_m


def test_rda_named_penalties_and_the_original_defaults():
    cfg = RDAConfig()
    assert cfg.penalty_weights() == (200.0, 1.0, 1.0)  # rda_solver.py:200-201, 257
    assert RDAConfig(penalties="paper").penalty_weights() == (300.0, 300.0, 300.0)
    assert RDAConfig(sigma=5.0).penalty_weights() == (5.0, 5.0, 5.0)
    assert RDAConfig(penalties="paper", rho1=7.0).penalty_weights() == (7.0, 300.0, 300.0)
    assert (cfg.max_obstacles, cfg.max_iterations, cfg.iter_threshold) == (5, 4, 0.2)
    assert (cfg.d_min_m, cfg.d_max_m, cfg.distance_gain) == (0.1, 1.0, 8.0)
    pl = make_planner("rda", threads=1)
    assert pl.supervisor_config.max_obstacles == 5
    sc = make_scenario("paper", 0)
    s0 = sc.reference.window(16.0, 0.1, 1)[0]  # the dense half: 17 obstacles in the sensing box
    plan = pl.plan(VehicleState(16.0, s0[:3], s0[3:6], s0[6:9]), sc.reference, sc.obstacles)
    pl.close()
    assert plan.info["n_in_box"] > 5 and plan.info["n_obstacles"] == 5


@pytest.mark.parametrize(
    "field,value",
    [
        ("sigma", 0.0),
        ("socp_grouping", "parts"),
        ("threads", -1),
        ("max_iterations", 0),
        ("penalties", "both"),
        ("rho2", -1.0),
        ("d_max_m", 0.05),
    ],
)
def test_rda_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        RDAConfig(**{field: value})

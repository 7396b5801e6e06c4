"""RDA baseline: collision-free plans on small scenarios (exact alpha*), its primal QP against the project's
StateInputQP (piqp) on the obstacle-free problem, its dual SOCPs against certificates and a distance QP, and the
equivalence of the per-horizon and per-step SOCP groupings."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from planner_flights import receding_horizon

from flightstack.collision import min_scale_batch
from flightstack.planners.base import PlanStatus, VehicleState
from flightstack.planners.rda import RDAConfig, RDAPlanner, _Iterate, rda_residuals
from flightstack.planners.registry import make_planner
from flightstack.solvers.state_qp import StateInputQP
from sim.world import make_scenario


def _state_iterate(planner: RDAPlanner, S: np.ndarray, M: int, F: int) -> _Iterate:
    N, T = len(planner.parts), planner.horizon
    return _Iterate(states=S, inputs=np.tile(planner.u_hover, (T, 1)), lam=np.zeros((N, M, T, F)),
                    mu=np.zeros((N, M, T, planner.nr)), zeta=np.zeros((N, M, T)), xi=np.zeros((N, M, T, 3)),
                    z=np.zeros((N, M, T)))


def _obstacle_arrays(obstacles, F=8):
    A = np.stack([np.concatenate([o.A, np.repeat(o.A[-1:], F - o.n_faces, 0)]) for o in obstacles])
    b = np.stack([np.concatenate([o.b, np.repeat(o.b[-1:], F - o.n_faces)]) for o in obstacles])
    return A, b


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
    for k in range(0, len(plans), 3):  # exact scale LPs (HiGHS) on every third plan
        p = plans[k]
        R = planner.model.rotation(torch.tensor(p.states[1:])).numpy()
        alpha = min_scale_batch(planner.parts, sc.obstacles, R, p.states[1:, 0:3])
        assert alpha.min() >= 1.0, (k, p.message, float(alpha.min()))
    assert min(p.min_alpha for p in plans) >= 1.0
    start = sc.start_enu_m if t0 == 0.0 else sc.reference.window(t0, 0.1, 1)[0, :3]
    assert np.linalg.norm(s_end[:3] - start) > 1.0  # it moved along


def test_rda_primal_qp_matches_state_input_qp_without_obstacles():
    """With no obstacle the RDA primal step is the proposed planner's QP: same solution as StateInputQP."""
    sc = make_scenario("wall", 0)
    planner = RDAPlanner()
    s0 = np.array([0.2, 1.0, 1.1, 0.1, 0.8, 0.0, 0.02, -0.03, 0.1])
    s_ref = sc.reference.window(1.0, 0.1, planner.horizon + 1)
    it = _state_iterate(planner, None, 0, 8)
    U = np.tile(planner.u_hover, (planner.horizon, 1))
    it.states = planner.model.rollout(torch.tensor(s0), torch.tensor(U)).numpy()
    it.inputs = U
    ok, msg = planner.state_update(it, s0, s_ref, np.zeros((0, 8, 3)), np.zeros((0, 8)))
    assert ok, msg
    m = planner.model
    s_min, s_max = m.state_bounds()
    u_min, u_max = m.input_bounds()
    ref = StateInputQP(planner.horizon, Q_s=planner.Q_s, Q_u=planner.Q_u, s_min=s_min, s_max=s_max, u_min=u_min,
                       u_max=u_max, u_hover=planner.u_hover, eps_abs=1e-9, eps_rel=1e-10)
    A, B, c = m.linearize(torch.tensor(planner.model.rollout(torch.tensor(s0), torch.tensor(U)).numpy()[:-1]),
                          torch.tensor(U))
    res = ref.solve(s0, A, B, c, s_ref)
    assert res.solved
    assert np.max(np.abs(res.states - it.states)) < 1e-5
    assert np.max(np.abs(res.inputs - it.inputs)) < 1e-5


def test_rda_dual_socp_gives_distance_certificates():
    """Zero multipliers and d_min = 0 at clear states: the SOCP optimum is a certificate (H = 0, I >= 0), and
    its bound never exceeds the true distance (clarabel QP)."""
    import cvxpy as cp

    sc = make_scenario("wall", 0)
    planner = RDAPlanner({"d_min_m": 0.0, "threads": 1})
    wall = sc.obstacles[0]
    T = planner.horizon
    S = np.zeros((T + 1, 9))
    S[:, 0] = np.linspace(-0.3, 0.6, T + 1)
    S[:, 1] = np.linspace(3.0, 4.3, T + 1)
    S[:, 2] = 1.0
    S[:, 6] = 0.1  # rolled, so the parts' faces are not aligned with the wall's
    A, b = _obstacle_arrays([wall])
    it = _state_iterate(planner, S, 1, 8)
    n, n_fail = planner.dual_update(it, A, b)
    assert n == len(planner.parts) and n_fail == 0
    R = planner.model.rotation(torch.tensor(S[1:])).numpy()
    Im, Hm = rda_residuals(planner._G, planner._h, A, b, R, S[1:, 0:3], it.lam, it.mu, 0.0)
    assert np.abs(Hm).max() < 1e-5
    assert Im.min() > -1e-5
    assert np.linalg.norm(np.einsum("mfa,nmtf->nmta", A, it.lam), axis=-1).max() <= 1 + 1e-6
    x, y = cp.Variable(3), cp.Variable(3)
    for i, part in enumerate(planner.parts):
        for t in (0, T // 2, T - 1):
            prob = cp.Problem(cp.Minimize(cp.sum_squares(R[t] @ x + S[t + 1, 0:3] - y)),
                              [part.A @ x <= part.b, wall.A @ y <= wall.b])
            prob.solve(solver=cp.CLARABEL)
            assert Im[i, 0, t] <= np.sqrt(max(prob.value, 0.0)) + 1e-4


def test_rda_socp_groupings_agree():
    """One SOCP per (part, obstacle) over the horizon == one per (part, obstacle, step) (the problem separates)."""
    sc = make_scenario("corridor", 0)
    T = 6
    rng = np.random.default_rng(3)
    S = np.zeros((T + 1, 9))
    S[:, 1] = np.linspace(3.0, 5.0, T + 1)
    S[:, 0] = 0.3 * rng.standard_normal()
    S[:, 2] = 1.0
    S[:, 6:9] = 0.05 * rng.standard_normal((T + 1, 3))
    obs = sc.obstacles[:2]
    A, b = _obstacle_arrays(obs)
    out = {}
    for grouping in ("horizon", "step"):
        pl = RDAPlanner(RDAConfig(horizon=T, socp_grouping=grouping, threads=1, d_min_m=0.3))
        it = _state_iterate(pl, S, len(obs), 8)
        it.zeta[:] = -0.05
        it.xi[:] = 0.01 * rng.standard_normal(it.xi.shape) if grouping == "horizon" else out["xi"]
        out["xi"] = it.xi.copy()
        pl.dual_update(it, A, b)
        R = pl.model.rotation(torch.tensor(S[1:])).numpy()
        Im, Hm = rda_residuals(pl._G, pl._h, A, b, R, S[1:, 0:3], it.lam, it.mu, 0.3)
        out[grouping] = 0.5 * pl.config.sigma * (np.minimum(Im + it.zeta, 0) ** 2).sum() \
            + 0.5 * pl.config.sigma * ((Hm + it.xi) ** 2).sum()
    assert abs(out["horizon"] - out["step"]) <= 1e-5 * max(1.0, out["horizon"])


def test_rda_multipliers_stay_one_sided():
    sc = make_scenario("wall", 0)
    planner = RDAPlanner({"threads": 1})
    s = VehicleState(2.6, np.array([0.0, 2.8, 1.0]), np.array([0.0, 1.0, 0.0]), np.zeros(3))
    plan = planner.plan(s, sc.reference, sc.obstacles)
    assert plan.iterations >= 1
    it = planner.last_iterate
    assert it.zeta.max() <= 0.0  # scaled multiplier of the inequality I >= 0
    assert np.all(it.z >= 0.0)
    assert plan.info["n_socps"] == plan.iterations * len(planner.parts)


@pytest.mark.parametrize("field,value", [("sigma", 0.0), ("socp_grouping", "parts"), ("threads", -1),
                                         ("max_iterations", 0)])
def test_rda_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        RDAConfig(**{field: value})

"""OBCA baseline: collision-free plans on small scenarios (checked with the exact alpha*), its solution checked
independently against its own constraints (a distance QP by clarabel, the scale LP, the model), the swept margin
between samples, exact face counts, the multiplier warm start and the anytime return at the budget."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch
from planner_flights import receding_horizon

from flightstack.collision import min_scale, min_scale_batch
from flightstack.geometry import Polytope
from flightstack.planners.base import PlanStatus, VehicleState
from flightstack.planners.obca import OBCAConfig, OBCAPlanner, obca_certificate_residuals
from flightstack.planners.obca_nlp import remap
from flightstack.planners.registry import make_planner
from flightstack.types import Reference
from sim.world import make_scenario, spline_reference

# the supervisor's speed-dependent clearance off: these tests measure OBCA's own margin and warm start
NO_BUDGET = {"clearance_tracking_b_s": 0.0, "clearance_tracking_c_s2": 0.0, "clearance_latency_gain": 0.0,
             "clearance_latency_mover_gain": 0.0}


def plan_min_scale(planner, plan, obstacles) -> float:
    """Exact alpha* (scipy HiGHS LP per triple) over the predicted steps 1..T against every obstacle."""
    st = torch.tensor(plan.states[1:])
    R = planner.model.rotation(st).numpy()
    a = min_scale_batch(planner.parts, obstacles, R, plan.states[1:, 0:3])
    return float(a.min())


def _distances(planner, states: np.ndarray, ob: Polytope, per_step: int = 1) -> np.ndarray:
    """True distance (clarabel QP) of the closest part to ``ob`` at ``per_step`` poses per step, linearly interpolated
    between the samples (as the supervisor's check and the autopilot's setpoint interpolate): ``(T, per_step)``, the
    last column at the samples 1..T."""
    x, y = cp.Variable(3), cp.Variable(3)
    Rp, pp = cp.Parameter((3, 3)), cp.Parameter(3)
    probs = [
        cp.Problem(cp.Minimize(cp.sum_squares(Rp @ x + pp - y)), [part.A @ x <= part.b, ob.A @ y <= ob.b])
        for part in planner.parts
    ]
    out = np.zeros((states.shape[0] - 1, per_step))
    for t in range(states.shape[0] - 1):
        for k, a in enumerate(np.linspace(0.0, 1.0, per_step + 1)[1:]):
            s = (1 - a) * states[t] + a * states[t + 1]
            Rp.value = planner.model.rotation(torch.tensor(s[None])).numpy()[0]
            pp.value = s[0:3]
            out[t, k] = min(np.sqrt(max(pr.solve(solver=cp.CLARABEL), 0.0)) for pr in probs)
    return out


def _line(p0, p1, duration_s: float) -> Reference:
    return spline_reference(np.vstack([p0, p1]).astype(float), duration_s)


@pytest.mark.parametrize("scenario,n_steps,t0", [("wall", 36, 0.0), ("corridor", 16, 2.6)])
def test_obca_plans_are_collision_free(scenario, n_steps, t0):
    sc = make_scenario(scenario, 0)
    planner = make_planner("obca", max_wall_time_s=3.0)
    assert isinstance(planner, OBCAPlanner)
    plans, s_end = receding_horizon(planner, sc, n_steps, t0)
    usable = [p for p in plans if p.status in (PlanStatus.CONVERGED, PlanStatus.MAX_ITERATIONS)]
    assert len(usable) >= 0.9 * len(plans), [p.message for p in plans if p not in usable]
    for k in range(0, len(plans), 3):  # exact LP check of every third plan (all of them: too slow for CI)
        assert plan_min_scale(planner, plans[k], sc.obstacles) >= 1.0, (k, plans[k].message)
    # the reported alpha* (safety pre-filter + exact LP) agrees that every plan is clear
    assert min(p.min_alpha for p in plans) >= 1.0
    # it made progress along the reference
    start = sc.start_enu_m if t0 == 0.0 else sc.reference.window(t0, 0.1, 1)[0, :3]
    assert np.linalg.norm(s_end[:3] - start) > 1.0
    # after the first plan the multipliers were warm-started
    assert all(p.info["multipliers_warm"] for p in plans[1:])


@pytest.mark.parametrize("formulation", ["signed_distance", "distance"])
def test_obca_solution_satisfies_its_constraints(formulation):
    sc = make_scenario("wall", 0)
    planner = OBCAPlanner(OBCAConfig(d_min_m=0.1, formulation=formulation))
    s = np.zeros(9)
    s[:3] = (0.0, 2.8, 1.0)
    s[4] = 1.0  # flying at the wall at 1 m/s
    plan = planner.plan(VehicleState(2.6, s[:3], s[3:6], s[6:9]), sc.reference, sc.obstacles)
    assert plan.status == PlanStatus.CONVERGED, plan.message
    sol = planner.last_solution
    S, U = sol["states"], sol["inputs"]
    # dynamics of the NLP iterate = the torch model
    pred = planner.model.step(torch.tensor(S[:-1]), torch.tensor(U)).numpy()
    assert np.max(np.abs(pred - S[1:])) < 1e-6
    u_min, u_max = planner.model.input_bounds()
    assert np.all(u_min - 1e-7 <= U) and np.all(u_max + 1e-7 >= U)
    res = obca_certificate_residuals(
        planner.parts, sol["obstacles"], planner.model, S, sol["lam"], sol["mu"], 0.1, sol["slack"], sol["swept"]
    )
    assert float(res["min_dual"]) >= -1e-7
    assert res["eq_res"].max() < 1e-5
    if formulation == "signed_distance":  # ||A^T lam|| = 1 (ParkingSignedDist.jl:198), the slack unused here
        assert np.abs(res["norm"] - 1.0).max() < 1e-5
        assert sol["slack"] is not None and float(res["max_slack"]) < 1e-6
    else:
        assert res["norm"].max() <= 1.0 + 1e-6 and sol["slack"] is None
    assert res["dist_lb"].min() >= 0.1 - 1e-5
    # independent: the true distance of every part at every step (clarabel QP) is >= d_min and >= the dual bound
    wall = sol["obstacles"][0]
    R = planner.model.rotation(torch.tensor(S[1:])).numpy()
    x, y = cp.Variable(3), cp.Variable(3)
    Rp, pp = cp.Parameter((3, 3)), cp.Parameter(3)
    for i, part in enumerate(planner.parts):
        prob = cp.Problem(cp.Minimize(cp.sum_squares(Rp @ x + pp - y)), [part.A @ x <= part.b, wall.A @ y <= wall.b])
        for t in range(planner.horizon):
            Rp.value, pp.value = R[t], S[t + 1, 0:3]
            prob.solve(solver=cp.CLARABEL)
            dist = float(np.sqrt(max(prob.value, 0.0)))
            assert dist >= 0.1 - 1e-4, (i, t, dist)
            assert res["dist_lb"][t, i, 0, -1] <= dist + 1e-4  # weak duality (slot t's last end is pose t+1)
    # and the exact scale test on the NLP's own states: clear
    assert min(min_scale(p, R[t], S[t + 1, 0:3], wall) for p in planner.parts for t in range(planner.horizon)) > 1.0
    # the plan it sends (inputs rolled out from the state) is the NLP's trajectory
    assert np.max(np.abs(plan.states - S)) < 1e-6


def test_obca_slack_softens_an_unavoidable_violation():
    """Closing on the wall at 2 m/s from 0.25 m, d_min = 0.3 m cannot hold at step 1: the hard form fails, the
    signed-distance form (the original's slack, ParkingSignedDist.jl:92,206) converges with the slack that the
    clarabel distance confirms (d_min - slack <= true distance at every step)."""
    sc = make_scenario("wall", 0)
    s = np.zeros(9)
    s[:3] = (0.0, 4.85 - 0.25 - 0.25, 1.0)  # the body's half-width is 0.25 m along y
    s[4] = 2.0
    state = VehicleState(2.6, s[:3], s[3:6], s[6:9])
    hard = OBCAPlanner({"d_min_m": 0.3, "formulation": "distance", "supervision": "bare", "max_iter": 60})
    hard.plan(state, sc.reference, sc.obstacles)
    assert hard.last_solution["ipopt_status"] not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    soft = OBCAPlanner({"d_min_m": 0.3, "supervision": "bare"})
    plan = soft.plan(state, sc.reference, sc.obstacles)
    assert plan.status == PlanStatus.CONVERGED, plan.message
    sol = soft.last_solution
    slack = sol["slack"][0]  # (T, N)
    assert slack.max() > 1e-3
    res = obca_certificate_residuals(
        soft.parts, sol["obstacles"], soft.model, sol["states"], sol["lam"], sol["mu"], 0.3, sol["slack"], sol["swept"]
    )
    assert np.min(res["dist_lb"][:, :, 0, :] + slack[..., None]) >= 0.3 - 1e-5
    d = _distances(soft, sol["states"], sol["obstacles"][0])[:, 0]
    assert np.all(d >= 0.3 - slack.max(1) - 1e-4), (d, slack.max(1))


def test_obca_swept_margin_holds_between_samples():
    """Passing a 0.2 m pole 0.2 m off the reference at 3 m/s: with ``margin="samples"`` (the original) d_min holds
    at the samples only and the sweep between them comes closer; ``margin="swept"`` holds it along the sweep (clarabel
    distances at 8 interpolated poses per step)."""
    pole = Polytope.box((0.1, 0.1, 2.0), (0.0, 0.0, 1.0), name="pole")
    ref = _line((-6, 0.2, 1), (6, 0.2, 1), 4.0)
    s = np.array([-1.6, 0.2, 1.0, 3.0, 0, 0, 0, 0, 0])
    state = VehicleState((6 - 1.6) / 3.0, s[:3], s[3:6], s[6:9])
    gaps = {}
    for margin in ("samples", "swept"):
        p = OBCAPlanner({"margin": margin, "supervision": "bare", **NO_BUDGET})
        plan = p.plan(state, ref, [pole])
        assert plan.status == PlanStatus.CONVERGED, plan.message
        gaps[margin] = _distances(p, p.last_solution["states"], pole, per_step=8)
        assert gaps[margin][:, -1].min() >= 0.05 - 1e-4  # both hold d_min at the samples
    assert gaps["samples"].min() < 0.05 - 5e-3  # the original's plan clips the pole between samples ...
    assert gaps["swept"].min() >= 0.05 - 2e-3  # ... the swept one does not (up to the rotation's interpolation)


def test_obca_exact_faces_match_padded_slots():
    """``nlp_faces=None`` builds the NLP with the obstacles' exact face counts (its size is the formula); the
    default 8 face slots fix the unused duals at 0 and give the same solution."""
    sc = make_scenario("paper", 0)
    w = sc.reference.window(10.0, 0.1, 1)[0]
    state = VehicleState(10.0, w[:3], w[3:6], np.zeros(3))
    exact = OBCAPlanner({"nlp_faces": None, "max_obstacles": 4})
    padded = OBCAPlanner({"max_obstacles": 4})
    pe = exact.plan(state, sc.reference, sc.obstacles)
    pp = padded.plan(state, sc.reference, sc.obstacles)
    assert pe.status == pp.status == PlanStatus.CONVERGED, (pe.message, pp.message)
    faces = [o.n_faces for o in exact.last_solution["obstacles"]]
    assert len(faces) == 4 and min(faces) < 8
    assert pe.info["faces"] == tuple(sorted(faces)) and pp.info["faces"] == (8,) * 4
    T, N = exact.horizon, len(exact.parts)
    E = 2 if exact.last_solution["swept"] else 1  # mu per end of a slot
    n_mu = E * sum(p.n_faces for p in exact.parts)
    assert pe.info["n_variables"] == 13 * T + sum(T * (N * (F + 1) + n_mu) for F in faces)
    assert np.max(np.abs(pe.states - pp.states)) < 1e-4
    for la_e, la_p in zip(exact.last_solution["lam"], padded.last_solution["lam"], strict=True):
        assert la_e.shape == la_p.shape and np.max(np.abs(la_e - la_p)) < 1e-3


def test_obca_multiplier_warm_start_shifts_the_solution():
    """remap with shift 0 reproduces a vector; re-solving the same problem from its solution and IPOPT's multipliers
    takes fewer iterations than from the solution alone (the original's start: primal only) and gives the same
    plan."""
    sc = make_scenario("wall", 0)
    s = VehicleState(2.6, np.array([0.0, 2.8, 1.0]), np.array([0.0, 1.0, 0.0]), np.zeros(3))
    iters, states = {}, {}
    for mult in (True, False):
        p = OBCAPlanner({"warm_start_multipliers": mult, **NO_BUDGET})
        first = p.plan(s, sc.reference, sc.obstacles)
        assert first.status == PlanStatus.CONVERGED and not first.info["multipliers_warm"]
        if mult:
            warm = p._warm
            out = np.full_like(warm.x, np.nan)
            remap(warm.nlp.x_idx, warm.nlp.x_idx, warm.x, out, 0)
            for ox in warm.nlp.obs_x:
                remap(ox, ox, warm.x, out, 0)
            np.testing.assert_array_equal(out, warm.x)
        p.governor.reset()  # the same reference window again
        again = p.plan(s, sc.reference, sc.obstacles)
        assert again.info["multipliers_warm"] == mult and again.status == PlanStatus.CONVERGED
        assert np.max(np.abs(again.states - first.states)) < 1e-3
        iters[mult], states[mult] = again.iterations, again.states
    assert iters[True] < iters[False], iters


def test_obca_budget_returns_the_last_iterate_for_the_check():
    """With a budget too small for one iteration IPOPT stops at the deadline (User_Requested_Stop) and its iterate
    is a candidate (DEADLINE, not a failure) that the supervisor checks: sent if safe, else the fallback."""
    sc = make_scenario("wall", 0)
    p = OBCAPlanner({"budget_s": 1e-4})
    p.optimizer.prepare([(8,)])
    s = VehicleState(2.6, np.array([0.0, 2.8, 1.0]), np.array([0.0, 1.0, 0.0]), np.zeros(3))
    plan = p.plan(s, sc.reference, sc.obstacles)
    assert p.last_solution["ipopt_status"] == "User_Requested_Stop"
    assert plan.status == PlanStatus.DEADLINE or plan.status.is_fallback, plan.message
    assert "solver failure" not in plan.message
    if plan.status == PlanStatus.DEADLINE:
        assert plan_min_scale(p, plan, sc.obstacles) >= 1.0


@pytest.mark.parametrize(
    "field,value",
    [
        ("horizon", 0),
        ("max_wall_time_s", -1.0),
        ("d_min_m", float("nan")),
        ("formulation", "penalty"),
        ("margin", "substeps"),
        ("nlp_faces", 2),
        ("budget_s", 0.0),
        ("Q_s", (1.0,) * 8),
        ("max_obstacles", -1),
    ],
)
def test_obca_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        OBCAConfig(**{field: value})
    with pytest.raises(ValueError, match="unknown option"):
        OBCAConfig.from_dict({"obstacle_buckets": (1, 2)})  # removed (docs/baselines/obca.md)

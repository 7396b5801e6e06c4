"""OBCA baseline: collision-free plans on small scenarios (checked with the exact alpha*), and its solution
checked independently against its own constraints (a distance QP by clarabel, the scale LP, the model)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from planner_flights import receding_horizon

from flightstack.collision import min_scale, min_scale_batch
from flightstack.planners.base import PlanStatus, VehicleState
from flightstack.planners.obca import OBCAConfig, OBCAPlanner, obca_certificate_residuals
from flightstack.planners.registry import make_planner
from sim.world import make_scenario


def plan_min_scale(planner, plan, obstacles) -> float:
    """Exact alpha* (scipy HiGHS LP per triple) over the predicted steps 1..T against every obstacle."""
    st = torch.tensor(plan.states[1:])
    R = planner.model.rotation(st).numpy()
    a = min_scale_batch(planner.parts, obstacles, R, plan.states[1:, 0:3])
    return float(a.min())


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


def test_obca_solution_satisfies_its_constraints():
    sc = make_scenario("wall", 0)
    planner = OBCAPlanner(OBCAConfig(d_min_m=0.1))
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
    res = obca_certificate_residuals(planner.parts, sol["obstacles"], planner.model, S, sol["lam"], sol["mu"], 0.1)
    assert float(res["min_dual"]) >= -1e-7
    assert res["eq_res"].max() < 1e-5
    assert res["norm"].max() <= 1.0 + 1e-6
    assert res["dist_lb"].min() >= 0.1 - 1e-5
    # independent: the true distance of every part at every step (clarabel QP) is >= d_min and >= the dual bound
    import cvxpy as cp

    wall = sol["obstacles"][0]
    R = planner.model.rotation(torch.tensor(S[1:])).numpy()
    x, y = cp.Variable(3), cp.Variable(3)
    Rp, pp = cp.Parameter((3, 3)), cp.Parameter(3)
    for i, part in enumerate(planner.parts):
        prob = cp.Problem(cp.Minimize(cp.sum_squares(Rp @ x + pp - y)),
                          [part.A @ x <= part.b, wall.A @ y <= wall.b])
        for t in range(planner.horizon):
            Rp.value, pp.value = R[t], S[t + 1, 0:3]
            prob.solve(solver=cp.CLARABEL)
            dist = float(np.sqrt(max(prob.value, 0.0)))
            assert dist >= 0.1 - 1e-4, (i, t, dist)
            assert res["dist_lb"][i, 0, t] <= dist + 1e-4  # weak duality
    # and the exact scale test on the NLP's own states: clear
    assert min(min_scale(p, R[t], S[t + 1, 0:3], wall) for p in planner.parts for t in range(planner.horizon)) > 1.0
    # the plan it sends (inputs rolled out from the state) is the NLP's trajectory
    assert np.max(np.abs(plan.states - S)) < 1e-6


def test_obca_padded_bucket_matches_exact_size():
    """Padding the obstacle count to a bucket (a far dummy box) does not change the solution."""
    sc = make_scenario("wall", 0)
    s = VehicleState(2.6, np.array([0.0, 2.8, 1.0]), np.array([0.0, 1.0, 0.0]), np.zeros(3))
    exact = OBCAPlanner({"obstacle_buckets": (1, 32)}).plan(s, sc.reference, sc.obstacles)
    padded = OBCAPlanner({"obstacle_buckets": (2, 32)}).plan(s, sc.reference, sc.obstacles)
    assert exact.status == padded.status == PlanStatus.CONVERGED
    assert padded.info["bucket"] == 2 and exact.info["bucket"] == 1
    assert np.max(np.abs(exact.states - padded.states)) < 1e-3


@pytest.mark.parametrize(
    "field,value",
    [("horizon", 0), ("max_wall_time_s", -1.0), ("d_min_m", float("nan")), ("obstacle_buckets", (4, 2)),
     ("Q_s", (1.0,) * 8), ("max_obstacles", 64)],
)
def test_obca_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        OBCAConfig(**{field: value})
    with pytest.raises(ValueError, match="unknown option"):
        OBCAConfig.from_dict({"horizonn": 3})

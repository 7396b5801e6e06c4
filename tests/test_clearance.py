"""The clearance budget (issue 18 item 1): its terms, the grown obstacles, and what the supervisor does with them.

Distances are checked against an independent reference: the Euclidean distance between the posed robot parts and
the true obstacle, solved as a small QP by clarabel through cvxpy (not the alpha* machinery the supervisor uses)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.link import messages as msgs
from flightstack.planners.clearance import ClearanceBudget, grow_polytope
from flightstack.planners.reference_governor import ReferenceGovernor
from flightstack.planners.registry import make_planner
from flightstack.rotations import quat_from_euler_zyx, quat_to_rotation_matrix
from flightstack.types import Reference, VehicleState
from tests.test_link_messages import _wire

cp = pytest.importorskip("cvxpy")


def _distance(part_verts_world: np.ndarray, obstacle: Polytope) -> float:
    """Euclidean distance between conv(part_verts_world) and the obstacle (clarabel QP)."""
    lam = cp.Variable(part_verts_world.shape[0], nonneg=True)
    y = cp.Variable(3)
    x = part_verts_world.T @ lam
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x - y)), [cp.sum(lam) == 1, obstacle.A @ y <= obstacle.b])
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == cp.OPTIMAL, prob.status
    return math.sqrt(max(0.0, float(prob.value)))


def _posed(states: np.ndarray, substeps: int = 2) -> list[np.ndarray]:
    """World vertices of every body part at every checked pose (samples and the interpolated sub-steps)."""
    w = np.arange(substeps + 1) / substeps
    out = []
    for k in range(states.shape[0] - 1):
        for a in w[:-1] if k < states.shape[0] - 2 else w:
            s = (1 - a) * states[k] + a * states[k + 1]
            R = quat_to_rotation_matrix(quat_from_euler_zyx(s[6], s[7], s[8]))
            for part in quadrotor_body():
                out.append(np.asarray(part.vertices()) @ R.T + s[0:3])
    return out


def _line_ref(p0, p1, duration_s: float) -> Reference:
    t = np.linspace(0.0, duration_s, 41)
    a = (t / duration_s)[:, None]
    pos = (1 - a) * np.asarray(p0, float) + a * np.asarray(p1, float)
    vel = np.tile((np.asarray(p1, float) - np.asarray(p0, float)) / duration_s, (t.size, 1))
    return Reference(t, pos, vel, np.zeros(t.size))


# ------------------------------------------------------------------------------------------ the budget
def test_budget_terms_add_up_and_round_up():
    b = ClearanceBudget(base_m=0.05, tracking_a_m=0.01, tracking_b_s=0.02, tracking_c_s2=0.01, estimate_k=2.0,
                        estimate_sigma_h_m=0.1, estimate_sigma_v_m=0.2, latency_gain=0.5)
    c = b.of(speed_mps=3.0, accel_mps2=2.0, latency_s=0.1)
    track = 0.01 + 0.06 + 0.02
    assert c.tracking_m == pytest.approx(track) and c.latency_m == pytest.approx(0.15)
    assert c.estimate_h_m == pytest.approx(0.2) and c.estimate_v_m == pytest.approx(0.4)
    assert c.horizontal_m == pytest.approx(0.05 + track + 0.15 + 0.2)  # 0.49: already on the 1 cm grid
    assert c.vertical_m == pytest.approx(0.69)
    assert b.of(speed_mps=0.0).horizontal_m == pytest.approx(0.05 + 0.01 + 0.2)
    # rounded up to 1 cm, never down
    c2 = ClearanceBudget(base_m=0.0301).of(0.0)
    assert c2.horizontal_m == pytest.approx(0.04)
    # the autopilot's standard deviations replace the configured ones; NaN or negative ones do not
    sig = b.of(0.0, sigma_enu_m=np.array([0.3, 0.1, 0.05]))
    assert sig.estimate_h_m == pytest.approx(0.6) and sig.estimate_v_m == pytest.approx(0.1)
    for bad in (np.array([np.nan, 0.1, 0.1]), np.array([-0.1, 0.1, 0.1]), np.array([0.1, 0.1])):
        assert b.of(0.0, sigma_enu_m=bad).estimate_h_m == pytest.approx(0.2)
    # a moving obstacle moves during the latency too: by its whole displacement (mover gain 1), the vehicle's own
    # part by the fitted gain; and the latency part is capped
    assert b.of(1.0, latency_s=0.2, mover_speed_mps=2.0).latency_m == pytest.approx(0.5 * 0.2 * 1.0)
    m = ClearanceBudget(latency_gain=0.5, latency_mover_gain=1.0, latency_max_m=0.3)
    assert m.of(1.0, latency_s=0.2, mover_speed_mps=1.0).latency_m == pytest.approx(0.5 * 0.2 * 1.0 + 0.2 * 1.0)
    assert m.of(1.0, latency_s=0.2, mover_speed_mps=5.0).latency_m == pytest.approx(0.3)
    # the vehicle's part takes the measured speed, not the previous plan's (the tracking part takes the larger)
    prev = np.zeros((5, 9))
    prev[:, 4] = 3.0
    s0 = np.zeros(9)
    s0[4] = 1.0
    cp = m.for_plan(s0, prev, 0.1, 0.2, None)
    assert cp.latency_m == pytest.approx(0.5 * 0.2 * 1.0) and cp.speed_mps == pytest.approx(3.0)


def test_grown_obstacle_contains_the_minkowski_sum_with_the_ellipsoid():
    rng = np.random.default_rng(3)
    obs = Polytope.hull(rng.normal(size=(12, 3)))
    h, v = 0.3, 0.1
    g = grow_polytope(obs, h, v)
    # obstacle vertex + ellipsoid boundary point: inside the grown shape
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    e = d * np.array([h, h, v])
    pts = (np.asarray(obs.vertices())[:, None, :] + e[None]).reshape(-1, 3)
    assert np.all(g.b[:, None] + 1e-9 >= g.A @ pts.T)
    # tight along every face normal: the support of the ellipsoid is reached
    for i, n in enumerate(np.asarray(obs.A)):
        s = np.array([h, h, v]) ** 2 * n
        x = np.asarray(obs.vertices())[np.argmax(np.asarray(obs.vertices()) @ n)] + s / math.sqrt(float(n @ s))
        assert float(n @ x) == pytest.approx(float(g.b[i]), abs=1e-9)


def test_governor_slows_on_clearance_rejections_and_recovers():
    g = ReferenceGovernor(0.5, slow_factor=0.8, slow_min_pace=0.4, pace_tau_s=1.0)
    assert g.pace == 1.0
    for k in range(3):
        g.note_clearance(0.1 * k, rejected=True)
    assert g.pace == pytest.approx(0.8 ** 3)
    for k in range(10):
        g.note_clearance(0.3 + 0.1 * k, rejected=True)
    assert g.pace == pytest.approx(0.4)  # not below the minimum
    for k in range(60):
        g.note_clearance(1.4 + 0.1 * k, rejected=False)
    assert g.pace > 0.99
    g.reset()
    assert g.pace == 1.0


# ------------------------------------------------------------------------------------------ the supervisor
def test_accepted_plans_keep_the_clearance_by_an_independent_distance():
    """A reference that brushes a box (the body would touch it): every plan the supervisor accepts keeps the
    configured clearance from the true box at every checked pose, by clarabel's distance."""
    clearance = 0.15
    p = make_planner("proposed", safety_inflation_m=clearance, clearance_tracking_b_s=0.0,
                     clearance_tracking_c_s2=0.0, clearance_latency_gain=0.0, budget_s=5.0, ground_z_m=None)
    box = Polytope.box((0.5, 0.5, 1.5), (0.78, 2.0, 1.0), name="box")  # face at x = 0.28: the arm tip at 0.25
    ref = _line_ref((0.0, 0.0, 1.0), (0.0, 4.0, 1.0), 2.5)
    s = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.6, 0.0]), np.zeros(3))
    plan = None
    accepted = 0
    for k in range(6):
        plan = p.plan(s, ref, [box])
        assert plan.info["clearance_h_m"] == pytest.approx(clearance)
        if plan.info["plan_source"] == "optimizer" and "NOT SAFE" not in plan.message:
            accepted += 1
            assert plan.info["clearance_m"] == pytest.approx(clearance)
            dmin = min(_distance(w, box) for w in _posed(plan.states))
            assert dmin >= clearance - 1e-4, (k, dmin, plan.message)
        nxt = plan.states[1]
        s = VehicleState(0.1 * (k + 1), nxt[0:3].copy(), nxt[3:6].copy(), nxt[6:9].copy())
    assert accepted >= 3, plan.message


def test_inside_the_clearance_the_plan_is_checked_against_the_true_obstacles():
    """Hovering 5 cm from a wall with a 0.2 m clearance: no plan can keep it from the first pose on; the supervisor
    says so and accepts a plan that is clear of the true wall (never one closer than that rule allows)."""
    p = make_planner("proposed", safety_inflation_m=0.2, clearance_tracking_b_s=0.0, clearance_tracking_c_s2=0.0,
                     clearance_latency_gain=0.0, budget_s=5.0, ground_z_m=None)
    wall = Polytope.box((0.5, 3.0, 1.5), (0.25 + 0.05 + 0.5, 0.0, 1.0), name="wall")
    hold = _line_ref((0.0, 0.0, 1.0), (0.0, 0.0, 1.0) , 2.0)
    s = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3))
    plan = p.plan(s, hold, [wall])
    assert "not met where the vehicle is now" in plan.message, plan.message
    assert "NOT SAFE" not in plan.message
    assert plan.info["clearance_m"] == 0.0 and plan.info["clearance_h_m"] == pytest.approx(0.2)
    assert min(_distance(w, wall) for w in _posed(plan.states)) > 0.0


def test_the_estimate_sigma_of_the_state_grows_the_clearance():
    p = make_planner("proposed", clearance_estimate_k=2.0, budget_s=5.0, ground_z_m=None)
    ref = _line_ref((0.0, 0.0, 1.0), (0.0, 1.0, 1.0), 2.0)
    s = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3), pos_sigma_enu_m=np.array([0.1, 0.2,
                                                                                                         0.3]))
    plan = p.plan(s, ref, [])
    assert plan.info["clearance_estimate_h_m"] == pytest.approx(0.4)
    assert plan.info["clearance_estimate_v_m"] == pytest.approx(0.6)
    assert plan.info["clearance_v_m"] >= 0.6


@pytest.mark.parametrize("name", ["obca", "rda"])
def test_every_optimizer_plans_around_the_grown_obstacles(name):
    """The baselines see the grown obstacles too (the scene's obstacles), so their accepted plans keep it."""
    pytest.importorskip("casadi" if name == "obca" else "clarabel")
    p = make_planner(name, safety_inflation_m=0.15, clearance_tracking_b_s=0.0, clearance_tracking_c_s2=0.0,
                     clearance_latency_gain=0.0, ground_z_m=None)
    box = Polytope.box((0.5, 0.5, 1.5), (0.78, 2.0, 1.0), name="box")
    s0 = np.array([0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    scene = p.scene([box], s0, 0.0, p.budget.of(1.0))
    assert scene.obstacles[0].b == pytest.approx(np.asarray(box.b) + 0.15)
    assert scene.true_obstacles[0] is box


# ------------------------------------------------------------------------------------------ the link
def test_odometry_pose_covariance_gives_the_position_sigmas_in_enu():
    dec = msgs.MessageDecoder()
    q = [1.0, 0.0, 0.0, 0.0]
    cov = [math.nan] * 21
    cov[0], cov[6], cov[11] = 0.04, 0.09, 0.25  # north, east, down variances (PX4's layout)
    od = dec.decode(_wire("odometry", 1, 1, 1, 1.0, 2.0, -3.0, q, 0, 0, 0, 0, 0, 0, cov, [math.nan] * 21, 0, 0, 100))
    np.testing.assert_allclose(od.pos_sigma_enu_m, [0.3, 0.2, 0.5])  # east, north, up
    unknown = [math.nan] + [0.0] * 20
    od = dec.decode(_wire("odometry", 1, 1, 1, 1.0, 2.0, -3.0, q, 0, 0, 0, 0, 0, 0, unknown, unknown, 0, 0, 100))
    assert np.all(np.isnan(od.pos_sigma_enu_m)) and np.allclose(od.pos_enu_m, [2.0, 1.0, 3.0])
    cov[6] = -1.0  # a negative variance: that axis unknown, the pose kept
    od = dec.decode(_wire("odometry", 1, 1, 1, 1.0, 2.0, -3.0, q, 0, 0, 0, 0, 0, 0, cov, unknown, 0, 0, 100))
    assert math.isnan(od.pos_sigma_enu_m[0]) and od.pos_sigma_enu_m[1] == pytest.approx(0.2)
    assert dec.n_rejected == 0

"""The floor (issue 17): no planned state puts the lowest body point below ground + clearance, in every planner's
state bounds and in the exact acceptance check; the plan record carries the clearances (issue 18)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorModel
from flightstack.planners.base import PlanStatus, Reference, VehicleState
from flightstack.planners.floor import Floor, lowest_points_m, max_drop_m
from flightstack.planners.registry import make_planner
from flightstack.planners.safety import PartsPack

MODEL = QuadrotorModel()
PARTS = quadrotor_body()
VERTS = np.concatenate([np.asarray(p.vertices()) for p in PARTS])  # body frame


def _ref(p0, p1, duration_s: float, n_s: float = 4.0) -> Reference:
    t = np.arange(0.0, n_s + 1e-9, 0.1)
    a = np.clip(t / duration_s, 0, 1)[:, None]
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    vel = np.where(t[:, None] <= duration_s, (p1 - p0) / duration_s, 0.0)
    return Reference(t, (1 - a) * p0 + a * p1, vel, np.zeros(len(t)))


def _state(p, v=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), t_s: float = 0.0) -> VehicleState:
    return VehicleState(t_s, np.asarray(p, float), np.asarray(v, float), np.asarray(rpy, float))


def _planner(name: str, **kw):
    return make_planner(name, **kw)


def _close(p) -> None:
    if callable(getattr(p, "close", None)):
        p.close()


def _true_lowest(states: np.ndarray) -> np.ndarray:
    """The lowest body vertex by the model's own rotation (independent of lowest_points_m's closed form)."""
    R = MODEL.rotation(torch.as_tensor(states)).numpy()
    return (states[:, None, 0:3] + np.einsum("tab,vb->tva", R, VERTS))[..., 2].min(axis=1)


def test_lowest_point_matches_the_rotated_vertices_and_the_drop_bounds_every_attitude() -> None:
    rng = np.random.default_rng(0)
    tilt = MODEL.limits.max_tilt_rad
    s = np.zeros((400, 9))
    s[:, 0:3] = rng.uniform(-2, 2, (400, 3))
    s[:, 6:8] = rng.uniform(-tilt, tilt, (400, 2))
    s[:, 8] = rng.uniform(-math.pi, math.pi, 400)
    low = lowest_points_m(s, VERTS)
    np.testing.assert_allclose(low, _true_lowest(s), atol=1e-12)
    drop = max_drop_m(VERTS, tilt, tilt)
    assert np.all(s[:, 2] - low <= drop + 1e-12)
    # at the corners of the attitude box the bound is nearly reached; level: the body box's bottom (0.04 m)
    corners = np.zeros((4, 9))
    corners[:, 6:8] = [[tilt, tilt], [tilt, -tilt], [-tilt, tilt], [-tilt, -tilt]]
    corners[:, 8] = np.linspace(0, 2 * math.pi, 4, endpoint=False)
    assert (corners[:, 2] - lowest_points_m(corners, VERTS)).max() > 0.8 * drop
    assert max_drop_m(VERTS, 0.0, 0.0) == pytest.approx(0.04)


def test_floor_bounds_relax_only_below_the_floor_and_never_let_the_vehicle_sink() -> None:
    fl = Floor.of(0.0, 0.15, VERTS, 0.6, 0.6)
    assert fl.level_m == pytest.approx(0.15) and fl.com_floor_m == pytest.approx(0.15 + fl.drop_max_m)
    high = fl.com_lower_bounds(np.array([0, 0, 2.0, 0, 0, 0, 0, 0, 0]), 16, 0.1)
    np.testing.assert_allclose(high, fl.com_floor_m + fl.qp_margin_m)
    ground = fl.com_lower_bounds(np.zeros(9), 16, 0.1)  # on the ground at rest: no lower than now
    np.testing.assert_allclose(ground, 0.0)
    sinking = fl.com_lower_bounds(np.array([0, 0, 0.3, 0, 0, -1.0, 0, 0, 0]), 16, 0.1)  # braking at 2 m/s^2
    assert np.all(np.diff(sinking) <= 1e-12) and sinking[-1] == pytest.approx(0.3 - 1.0 / (2 * 2.0))


@pytest.mark.parametrize("name", ["proposed", "obca", "rda"])
def test_a_reference_below_the_floor_gives_a_plan_that_stays_above_it(name) -> None:
    """The floor is in the optimizer's bounds: hovering at 0.8 m with the reference 1 m under the ground, the plan
    (accepted, not a fallback) ends on the floor, its lowest point above ground + clearance."""
    p = _planner(name)
    try:
        st = _state((0.0, 0.0, 0.8))
        plan = None
        for k in range(3):  # a few ticks: the warm start converges onto the floor
            st = _state((0.0, 0.0, 0.8), t_s=0.1 * k)
            plan = p.plan(st, _ref((0, 0, 0.8), (0, 0, -1.0), 1.0), [])
        assert plan.status in (PlanStatus.CONVERGED, PlanStatus.MAX_ITERATIONS), plan.message
        low = _true_lowest(plan.states)
        assert low[1:].min() >= 0.15 - 1e-6, low
        assert plan.states[-1, 2] < 0.6  # it did follow the reference down to the floor
        assert plan.info["floor_margin_m"] == pytest.approx(float((low[1:] - 0.15).min()), abs=1e-9)
        # the bound is in the optimizer's problem itself: the QP/NLP lower bounds on the height
        if name == "proposed":
            z_lo = p.qp.qp_data()["x_l"][2:9 * p.horizon:9]
            np.testing.assert_allclose(z_lo, p.floor.com_floor_m + p.floor.qp_margin_m)
    finally:
        _close(p)


@pytest.mark.parametrize("name", ["proposed", "obca", "rda"])
def test_the_vertical_clearance_raises_the_floor(name) -> None:
    """An estimate with sigma_v 0.3 m (k 2: a vertical clearance of at least 0.6 m) lifts the floor to it: the plan
    toward a reference under the ground stops 0.6 m above it, by the true body; a small sigma leaves the floor's own
    0.15 m (issue 17: PX4's estimate was up to 1.3 m too high and flights touched the ground)."""
    for sigma_v, want in ((0.3, None), (0.02, 0.15)):
        p = _planner(name)
        try:
            plan = None
            for k in range(3):
                st = VehicleState(0.1 * k, np.array([0.0, 0.0, 1.2]), np.zeros(3), np.zeros(3),
                                  pos_sigma_enu_m=np.array([0.05, 0.05, sigma_v]))
                plan = p.plan(st, _ref((0, 0, 1.2), (0, 0, -1.0), 1.0), [])
            info = plan.info
            assert not plan.status.is_fallback, plan.message
            level = max(0.15, info["clearance_v_m"]) if want is None else want
            if want is None:
                assert info["clearance_v_m"] >= 0.6
            assert info["floor_m"] == pytest.approx(level)
            low = _true_lowest(plan.states)
            assert low[1:].min() >= level - 1e-6, (low, level)
            assert plan.states[-1, 2] < 1.1  # it followed the reference down to the (raised) floor
            if name == "proposed":
                z_lo = p.qp.qp_data()["x_l"][2:9 * p.horizon:9]
                np.testing.assert_allclose(z_lo, level + p.floor.drop_max_m + p.floor.qp_margin_m)
        finally:
            _close(p)


@pytest.mark.parametrize("name", ["proposed", "obca", "rda"])
def test_takeoff_from_the_ground_plans_upward(name) -> None:
    p = _planner(name)
    try:
        plan = p.plan(_state((0.0, 0.0, 0.0)), _ref((0, 0, 0), (0, 0, 1.0), 1.5), [])
        assert not plan.status.is_fallback, plan.message
        assert np.all(plan.states[1:, 2] >= -1e-6) and plan.states[-1, 2] > 0.3
        assert plan.info["floor_margin_m"] is not None and "floor" not in plan.message
    finally:
        _close(p)


def test_landing_below_the_floor_is_not_planned_by_the_planner_but_a_hover_on_the_ground_is_accepted() -> None:
    """Sitting on the ground (below the floor), a reference that stays there: the plan may stay (relaxed), never
    sinks, and is accepted."""
    p = _planner("proposed")
    plan = p.plan(_state((0.0, 0.0, 0.05)), _ref((0, 0, 0.05), (0, 0, 0.0), 1.0), [])
    assert not plan.status.is_fallback, plan.message
    assert plan.states[1:, 2].min() >= 0.05 - 0.02


def _diving_previous_plan(p, t_s: float):
    """A tick planned normally at 1.5 m, so the fallback chain has a previous plan."""
    return p.plan(_state((0.0, 0.0, 1.5), t_s=t_s), _ref((0, 0, 1.5), (0, 3.0, 1.5), 3.0), [])


@pytest.mark.parametrize("name", ["proposed", "rda"])
def test_a_plan_heading_into_the_ground_is_rejected_and_replaced_by_the_fallback(name) -> None:
    """Unbounded optimizer (the floor taken out of its bounds, kept in the check): diving at the ground, its plan is
    rejected by the exact floor test ("floor" in the message) and the fallback sent instead."""
    p = _planner(name)
    try:
        _diving_previous_plan(p, 0.0)
        opt = p.optimizer
        real_solve = opt.solve

        def unbounded(problem, warm):
            problem.z_min_m = None  # what an optimizer without the floor would plan
            return real_solve(problem, warm)

        opt.solve = unbounded
        st = _state((0.0, 0.1, 0.6), v=(0.0, 1.0, -2.5), t_s=0.1)
        plan = p.plan(st, _ref((0, 0.1, 0.6), (0, 1.0, -2.0), 1.0), [])
        assert plan.status.is_fallback, plan.message
        assert "floor" in plan.message and "BELOW" in plan.message
        # the fallback chain's candidates are held to the floor the same way: what was sent says how it stands
        low = _true_lowest(plan.states)
        if "NOT SAFE" not in plan.message:
            assert low[1:].min() >= 0.15 - 1e-9
        # the same call with the floor in the bounds gives an accepted plan above it (a shallower dive)
        opt.solve = real_solve
        p.reset()
        _diving_previous_plan(p, 0.0)
        st2 = _state((0.0, 0.1, 1.2), v=(0.0, 1.0, -1.0), t_s=0.1)
        plan2 = p.plan(st2, _ref((0, 0.1, 1.2), (0, 1.0, -2.0), 1.0), [])
        assert _true_lowest(plan2.states)[1:].min() >= 0.15 - 1e-9, plan2.message
    finally:
        _close(p)


def test_the_exact_check_tests_the_tilted_body_and_nothing_without_a_floor() -> None:
    p = _planner("proposed", safety_substeps=4)
    s = np.zeros((17, 9))
    s[:, 2] = 1.0
    s[5, 2] = 0.2  # one sample dips: level, the lowest point is at 0.16 m (above 0.15); its roll puts a guard below
    s[5, 6] = 0.5
    scene = p.scene_of([])
    rep = p.check(s, scene)
    assert not rep.safe and "floor" in rep.message and rep.floor_margin_m < 0
    assert rep.first_unsafe_step(1.0) == 5
    s[5, 6] = 0.0
    assert p.check(s, scene).safe
    p_off = _planner("proposed", ground_z_m=None)
    s[5, 2] = -1.0
    assert p_off.check(s, p_off.scene_of([])).safe and p_off.floor is None


@pytest.mark.parametrize("name", ["proposed", "obca", "rda"])
def test_every_planner_records_its_clearances_and_floor(name) -> None:
    p = _planner(name, safety_inflation_m=0.05, ground_z_m=-0.3, ground_clearance_m=0.2)
    try:
        plan = p.plan(_state((0.0, 0.0, 1.0)), _ref((0, 0, 1.0), (0, 1.0, 1.0), 2.0), [])
        info = plan.info
        # the budget's fixed part plus its speed terms (rounded up to 1 cm)
        assert info["clearance_m"] == max(info["clearance_h_m"], info["clearance_v_m"]) >= 0.05
        assert info["clearance_m"] <= 0.05 + 0.01 + info["clearance_tracking_m"] + info["clearance_latency_m"]
        assert info["floor_m"] == pytest.approx(-0.1)
        assert info["ground_z_m"] == -0.3
        want = p.config.obstacle_inflation_m if name == "proposed" else p.config.d_min_m
        assert info["optimizer_clearance_m"] == want
        assert info["floor_margin_m"] == pytest.approx(float(_true_lowest(plan.states)[1:].min() + 0.1), abs=1e-9)
    finally:
        _close(p)
    off = _planner(name, ground_z_m=None)
    try:
        plan = off.plan(_state((0.0, 0.0, 1.0)), _ref((0, 0, 1.0), (0, 1.0, 1.0), 2.0), [])
        assert plan.info["floor_m"] is None and plan.info["floor_margin_m"] is None
    finally:
        _close(off)


def test_the_floor_uses_the_parts_given_to_the_planner() -> None:
    parts = quadrotor_body(arm_length_m=0.3)
    p = make_planner("proposed", parts=parts)
    pack = PartsPack.from_parts(parts)
    V = (pack.centers[:, None] + pack.verts).reshape(-1, 3)
    tilt = MODEL.limits.max_tilt_rad
    assert p.floor.drop_max_m == pytest.approx(max_drop_m(V, tilt, tilt))
    assert p.floor.drop_max_m > make_planner("proposed").floor.drop_max_m


def test_the_onboard_sets_the_ground_from_the_estimate_before_takeoff() -> None:
    """The frame's ground is where the vehicle stood: set_ground_z(ground_z_below(z_estimate)) moves the floor."""
    p = make_planner("proposed")
    z_est = 0.37  # PX4's local origin is not on the ground
    g = p.ground_z_below(z_est)
    assert g == pytest.approx(z_est - 0.04)
    p.set_ground_z(g)
    assert p.floor.level_m == pytest.approx(g + 0.15) and p.supervisor_config.ground_z_m == g
    plan = p.plan(_state((0.0, 0.0, z_est)), _ref((0, 0, z_est), (0, 0, z_est + 1.0), 1.5), [])
    assert not plan.status.is_fallback and plan.info["ground_z_m"] == g, plan.message
    assert plan.states[1:, 2].min() >= z_est - 1e-6  # from the ground: never lower than where it stands
    below = p.plan(_state((0.0, 0.0, z_est + 1.0), t_s=1.0), _ref((0, 0, z_est + 1.0), (0, 0, -1.0), 1.0), [])
    assert _true_lowest(below.states)[1:].min() >= g + 0.15 - 1e-6, below.message
    p.set_ground_z(None)
    assert p.floor is None
    with pytest.raises(ValueError, match="ground_z_m"):
        p.set_ground_z(math.nan)

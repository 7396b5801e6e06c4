"""Fleet separation (issue 18): another vehicle is its body's box with the fleet's margin around it, and a plan is
checked again against the other vehicles' plans that arrived while it was made (real loopback Zenoh, the real
proposed planner and its exact check).

Distances are checked independently: the Euclidean distance between the posed robot parts and the other vehicle's
box by a clarabel QP (tests/test_clearance.py's reference), not the alpha* machinery the supervisor uses."""

from __future__ import annotations

import time

import numpy as np
import pytest

from flightstack.bus import FleetView, PlanPublisher, open_session, zenoh_config
from flightstack.geometry import Polytope
from flightstack.onboard.fleet_obstacles import FleetObstacles, obstacle_id, vehicle_box
from flightstack.planners.base import MovingObstacle, Plan, PlanStatus
from flightstack.planners.registry import make_planner
from flightstack.types import VehicleState
from tests.test_clearance import _distance, _line_ref, _posed
from tests.test_sitl_fleet import _free_tcp_port, _until

BODY_M, MARGIN_M = 0.26, 0.25


def _hover(t_s: float = 0.0, x_m: float = 0.0) -> VehicleState:
    return VehicleState(t_s=t_s, pos_enu_m=np.array([x_m, 0.0, 1.5]), vel_enu_mps=np.zeros(3), rpy_rad=np.zeros(3))


def _other_plan(pos_enu_m, t0_s: float = 0.0) -> Plan:
    """Another vehicle's plan: hovering at ``pos_enu_m`` for the whole horizon."""
    states = np.zeros((17, 9))
    states[:, 0:3] = np.asarray(pos_enu_m, float)
    return Plan(t0_s=t0_s, dt_s=0.1, states=states, inputs=np.zeros((16, 4)), status=PlanStatus.CONVERGED)


def test_moving_obstacle_margin_is_validated() -> None:
    box = Polytope.box((0.2, 0.2, 0.2))
    assert MovingObstacle.from_velocity(box, 0.0, np.zeros(3), "v").margin_m == 0.0
    assert MovingObstacle.from_path(box, 0.0, 0.1, np.zeros((3, 3)), "v", margin_m=0.3).margin_m == 0.3
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="margin_m"):
            MovingObstacle.from_velocity(box, 0.0, np.zeros(3), "v", bad)
    with pytest.raises(ValueError, match="margin_m"):
        FleetObstacles(None, half_width_m=0.26, half_height_m=0.2, max_age_s=0.5, margin_m=-1.0)


def test_margin_keeps_plans_out_and_waives_a_vehicle_already_inside() -> None:
    """A vehicle box with the margin: the scene grows it by clearance + margin (the true obstacle kept for the
    waiver); a route through the margin is not sent; a vehicle that starts inside the margin gets a plan that the
    true box clears, so it can leave instead of deadlocking."""
    planner = make_planner("proposed")
    other = MovingObstacle.from_velocity(vehicle_box(BODY_M, 0.2).translated([1.4, 0.0, 1.5]), 0.0, np.zeros(3),
                                         obstacle_id("uav2"), MARGIN_M)
    state = _hover()
    s0 = state.as_vector()
    clearance = planner.clearance_for(s0, state, [other])
    scene = planner.scene([other], s0, 0.0, clearance)
    grown, true = scene.obstacles[0], scene.true_obstacles[0]
    # support towards -x (our side): the box face at 1.4 - 0.26, pushed out by clearance + margin
    assert -float(np.max(np.asarray(grown.vertices()) @ [-1.0, 0.0, 0.0])) == pytest.approx(
        1.4 - BODY_M - MARGIN_M - clearance.horizontal_m, abs=1e-6)
    assert -float(np.max(np.asarray(true.vertices()) @ [-1.0, 0.0, 0.0])) == pytest.approx(1.4 - BODY_M, abs=1e-9)
    # flying at the box: every sent plan keeps the margin to the true box (independent distance)
    ref = _line_ref([0.0, 0.0, 1.5], [3.0, 0.0, 1.5], 3.0)
    plan = planner.plan(state, ref, [other])
    box_now = vehicle_box(BODY_M, 0.2).translated([1.4, 0.0, 1.5])
    gaps = [_distance(v, box_now) for v in _posed(np.asarray(plan.states))]
    assert min(gaps) >= MARGIN_M - 1e-3, (min(gaps), plan.message)
    # inside the margin (0.15 m from the true box): waived, and the plan clears the true box
    planner.reset()
    inside = _hover(x_m=1.4 - BODY_M - 0.2 - 0.15)
    gaps0 = [_distance(v, box_now) for v in _posed(inside.as_vector()[None].repeat(2, 0))]
    assert 0.0 < min(gaps0) < MARGIN_M
    plan = planner.plan(inside, _line_ref(inside.pos_enu_m, [-2.0, 0.0, 1.5], 2.0), [other])
    assert "not met where the vehicle is now" in plan.message, plan.message
    assert plan.status in (PlanStatus.CONVERGED, PlanStatus.DEADLINE), plan.message
    assert min(_distance(v, box_now) for v in _posed(np.asarray(plan.states))) > 0.0


@pytest.mark.timeout(120)
def test_recheck_withdraws_a_plan_unsafe_against_a_newer_plan_of_the_other() -> None:
    """uav2 publishes a new plan (over real Zenoh) while ours is being made: unchanged plans -> no recheck; a new
    plan clear of ours -> rechecked and sent; a new plan onto our route -> not sent, and the planner goes on from
    the plan before (the one uav2's was checked against)."""
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    s1 = open_session(zenoh_config("peer", listen=[ep]))
    s2 = open_session(zenoh_config("peer", connect=[ep]))
    try:
        view = FleetView(s1, topics=("state", "plan"), exclude="uav1")
        fleet = FleetObstacles(view, half_width_m=BODY_M, half_height_m=0.2, max_age_s=5.0, margin_m=MARGIN_M)
        pub = PlanPublisher(s2, "uav2")
        planner = make_planner("proposed")
        ref = _line_ref([0.0, 0.0, 1.5], [4.0, 0.0, 1.5], 4.0)

        def publish_and_wait(pos) -> None:
            plan, wall = _other_plan(pos), time.time()
            assert _until(lambda: "uav2" in view.plans() and view.plans()["uav2"].stamp_s == wall,
                          lambda: pub.publish(plan, wall))

        publish_and_wait([2.0, 5.0, 1.5])  # far to the north
        wall0 = time.time()
        state0 = _hover()
        p0 = planner.plan(state0, ref, fleet.obstacles(0.0, wall0))
        assert fleet.recheck(planner, p0, state0, [], 0.0, wall0) is None and fleet.n_recheck == 0
        state1 = _hover(0.1)
        p1 = planner.plan(state1, ref, fleet.obstacles(0.1, wall0 + 0.1))
        assert planner._last_plan is p1
        publish_and_wait([2.0, 4.0, 1.5])  # still clear of our route
        assert fleet.recheck(planner, p1, state1, [], 0.1, wall0 + 0.1) is None
        assert fleet.n_recheck == 1 and fleet.n_withdrawn == 0 and planner._last_plan is p1
        # now onto our route, 0.3 m ahead of the vehicle: p1 passes through it
        publish_and_wait([0.3 + 0.5, 0.0, 1.5])
        box = vehicle_box(BODY_M, 0.2).translated([0.8, 0.0, 1.5])
        assert min(_distance(v, box) for v in _posed(np.asarray(p1.states))) < MARGIN_M
        why = fleet.recheck(planner, p1, state1, [], 0.1, wall0 + 0.1)
        assert why is not None and obstacle_id("uav2") in why
        assert fleet.n_recheck == 2 and fleet.n_withdrawn == 1
        assert planner._last_plan is p0  # the plan before is the one flown
        assert fleet.counts()["withdrawn"] == 1 and fleet.counts()["used"] == {"uav2/plan": 2}
        fleet.close()
    finally:
        s1.close()
        s2.close()

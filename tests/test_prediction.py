"""Latency compensation (issue 18): the state a plan starts from is where the plan in force takes the vehicle
during the expected latency; the supervisor plans from it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.planners.prediction import plan_state_at, predicted_state
from flightstack.planners.registry import make_planner
from flightstack.types import Plan, PlanStatus, VehicleState
from tests.test_clearance import _line_ref


def _cruise_plan(t0_s: float = 10.0, speed_mps: float = 2.0, yaw0_rad: float = 0.0, yaw_rate: float = 0.0) -> Plan:
    """17 states at 0.1 s: east at ``speed_mps`` from the origin at 1.5 m, yaw ramping."""
    st = np.zeros((17, 9))
    st[:, 0] = speed_mps * 0.1 * np.arange(17)
    st[:, 2] = 1.5
    st[:, 3] = speed_mps
    st[:, 8] = yaw0_rad + yaw_rate * 0.1 * np.arange(17)
    return Plan(t0_s=t0_s, dt_s=0.1, states=st, inputs=np.zeros((16, 4)), status=PlanStatus.CONVERGED)


def test_plan_state_at_interpolates_and_holds_at_rest_after_the_end() -> None:
    p = _cruise_plan()
    np.testing.assert_allclose(plan_state_at(p, 10.25)[0:4], [0.5, 0.0, 1.5, 2.0])
    np.testing.assert_allclose(plan_state_at(p, 9.0)[0], 0.0)  # before t0: the first state
    end = plan_state_at(p, 20.0)
    np.testing.assert_allclose(end[0:6], [3.2, 0.0, 1.5, 0.0, 0.0, 0.0])  # after the end: the last, at rest
    assert plan_state_at(None, 10.0) is None
    bad = Plan(t0_s=10.0, dt_s=0.1, states=np.full((17, 9), np.nan), inputs=np.zeros((16, 4)),
               status=PlanStatus.CONVERGED)
    assert plan_state_at(bad, 10.0) is None


def test_predicted_state_carries_the_offset_along_the_plan() -> None:
    p = _cruise_plan(yaw0_rad=math.pi - 0.05, yaw_rate=1.0)
    # the vehicle 0.1 m north of the plan and 0.2 m/s slow, at 10.1 s
    st = VehicleState(t_s=10.1, pos_enu_m=np.array([0.2, 0.1, 1.5]), vel_enu_mps=np.array([1.8, 0.0, 0.0]),
                      rpy_rad=np.array([0.0, 0.0, math.pi - 0.04]), pos_sigma_enu_m=np.array([0.1, 0.1, 0.2]))
    pr = predicted_state(p, st, 0.15)
    assert pr.t_s == pytest.approx(10.25)
    np.testing.assert_allclose(pr.pos_enu_m, [0.5, 0.1, 1.5], atol=1e-12)  # 0.3 m further, offset kept
    np.testing.assert_allclose(pr.vel_enu_mps, [1.8, 0.0, 0.0], atol=1e-12)
    assert math.remainder(pr.rpy_rad[2] - (math.pi - 0.04 + 0.15), math.tau) == pytest.approx(0.0, abs=1e-12)
    assert -math.pi <= pr.rpy_rad[2] <= math.pi  # wrapped across +-pi
    np.testing.assert_array_equal(pr.pos_sigma_enu_m, st.pos_sigma_enu_m)
    assert predicted_state(p, st, 0.0) is st and predicted_state(None, st, 0.2) is st


def test_supervisor_plans_from_the_predicted_state_with_a_latency_scale() -> None:
    """With a latency scale, the second plan starts at the first plan's state carried by the expected latency (the
    measured call time); with the option off, or no latency scale (deterministic runs), at the measured state."""
    ref = _line_ref([0.0, 0.0, 1.5], [6.0, 0.0, 1.5], 3.0)
    s_a = VehicleState(t_s=0.0, pos_enu_m=np.array([0.0, 0.0, 1.5]), vel_enu_mps=np.zeros(3), rpy_rad=np.zeros(3))
    for on in (True, False):
        planner = make_planner("proposed", latency_compensation=on)
        planner.set_latency_scale(1.0)
        first = planner.plan(s_a, ref, [])
        assert first.t0_s == 0.0 and first.info["latency_lead_s"] == 0.0  # nothing in force yet
        s_b = VehicleState(t_s=0.1, pos_enu_m=np.array([0.02, 0.01, 1.5]), vel_enu_mps=np.array([0.3, 0.0, 0.0]),
                           rpy_rad=np.zeros(3))
        lead = planner.expected_call_s()
        assert lead > 0.0
        second = planner.plan(s_b, ref, [])
        if on:
            expect = predicted_state(first, s_b, lead)
            assert second.t0_s == pytest.approx(0.1 + lead) and second.info["latency_lead_s"] == pytest.approx(lead)
            np.testing.assert_allclose(second.states[0], expect.as_vector(), atol=1e-9)
            assert not np.allclose(second.states[0], s_b.as_vector())
        else:
            assert second.t0_s == 0.1 and second.info["latency_lead_s"] == 0.0
            np.testing.assert_allclose(second.states[0], s_b.as_vector(), atol=1e-9)
    deterministic = make_planner("proposed")  # latency scale 0 (replay, compute_scale 0): no lead
    deterministic.plan(s_a, ref, [])
    assert deterministic.plan(s_a, ref, []).info["latency_lead_s"] == 0.0


def test_a_plan_arriving_before_its_start_carries_its_first_state_back() -> None:
    """A latency-compensated plan that arrives earlier than expected streams where the vehicle is (its first
    state carried back at its velocity, at most MAX_EARLY_S), not a setpoint jumped ahead to its first state."""
    from flightstack.types import MAX_EARLY_S

    p = _cruise_plan(t0_s=10.0, speed_mps=2.0)
    sp = p.setpoint_at(9.95)
    np.testing.assert_allclose(sp.pos_enu_m, [-0.1, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(sp.vel_enu_mps, [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(p.setpoint_at(8.0).pos_enu_m, [-2.0 * MAX_EARLY_S, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(p.setpoint_at(10.05).pos_enu_m, [0.1, 0.0, 1.5], atol=1e-12)  # in the plan: as before

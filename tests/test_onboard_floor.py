"""The onboard process puts the planner's floor on the ground it takes off from."""

from __future__ import annotations

import numpy as np

from flightstack.onboard.config import config_from_dict
from flightstack.onboard.loop import OnboardProcess
from flightstack.onboard.mission import mission_from_scenario
from flightstack.types import VehicleState
from sim.world import make_scenario


def test_takeoff_sets_the_planner_floor_from_the_ground_estimate():
    sc = make_scenario("wall", 0)
    proc = OnboardProcess(config_from_dict({"mission": {"start": "auto"}}), mission=mission_from_scenario(sc))
    proc._ground_z = 0.6  # the estimate while the vehicle stood disarmed (PX4's origin is off the true start)
    proc._set_planner_floor()
    ground = proc.planner.ground_z_below(0.6)
    assert ground < 0.6
    assert proc.planner.supervisor_config.ground_z_m == ground
    assert any("planner floor" in text for _, text in proc.events)
    # a plan from 1.6 m toward a reference on the ground stays above the floor it reports
    state = VehicleState(0.0, np.array([0.0, 0.0, 1.6]), np.zeros(3), np.zeros(3))
    ref = sc.reference
    low = type(ref)(ref.t_s, ref.pos_enu_m * np.array([1.0, 1.0, 0.0]), ref.vel_enu_mps * np.array([1.0, 1.0, 0.0]),
                    ref.yaw_rad)
    plan = proc.planner.plan(state, low, list(proc.mission.obstacles))
    assert plan.info["ground_z_m"] == ground
    assert plan.info["floor_margin_m"] is not None and plan.info["floor_margin_m"] >= 0.0
    assert float(plan.states[:, 2].min()) > ground


def test_no_ground_estimate_leaves_the_floor_as_configured():
    sc = make_scenario("wall", 0)
    proc = OnboardProcess(config_from_dict({"mission": {"start": "auto"}}), mission=mission_from_scenario(sc))
    before = proc.planner.supervisor_config.ground_z_m
    proc._set_planner_floor()  # no telemetry yet: nothing to put the floor on
    assert proc.planner.supervisor_config.ground_z_m == before

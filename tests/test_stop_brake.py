"""Braking after a stop request: the planner flies towards a hold reference (flightstack.onboard.loop.hold_reference)
instead of the bare hold setpoint, which overshoots at speed (SITL wall flight: 1.3 m from 2.9 m/s, into the wall)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flightstack.collision.scale import min_scale_batch
from flightstack.geometry.robot import quadrotor_body
from flightstack.onboard.loop import hold_reference
from flightstack.planners.base import TrajectorySetpoint, VehicleState
from flightstack.planners.registry import make_planner
from sim.world import make_scenario


def test_hold_reference_holds_position_and_yaw_at_zero_velocity():
    ref = hold_reference(TrajectorySetpoint.hold(np.array([1.0, 2.0, 3.0]), 0.5), 7.0)
    w = ref.window(6.0, 0.1, 40)  # before, at and after its one sample
    assert np.allclose(w[:, 0:3], [1.0, 2.0, 3.0]) and np.allclose(w[:, 3:6], 0.0) and np.allclose(w[:, 8], 0.5)
    assert hold_reference(TrajectorySetpoint(pos_enu_m=(0.0, 0.0, 1.0)), 0.0).yaw_rad[0] == 0.0  # yaw not set: 0
    with pytest.raises(ValueError, match=r"hold_reference: position \(nan, 0.0, 1.0\), expected three finite"):
        hold_reference(TrajectorySetpoint(pos_enu_m=(math.nan, 0.0, 1.0)), 0.0)


def test_planner_brakes_to_the_hold_reference_in_front_of_the_wall_without_touching_it():
    """The SITL case: 2.9 m/s north and 2 m/s up, 1.4 m in front of the wall's face (y 4.85, top at 2 m). Flying the
    planner's own model in receding horizon towards holding at the request's position, every plan and the flown
    path stay clear of the wall, the vehicle stops and ends near that position."""
    sc = make_scenario("wall", 0)
    planner = make_planner("scale_admm", budget_s=30.0)
    p0 = np.array([0.0, 3.45, 1.58])
    ref = hold_reference(TrajectorySetpoint.hold(p0, 0.0), 0.0)
    s = np.zeros(9)
    s[0:3], s[3:6] = p0, (0.0, 2.9, 2.0)
    parts = quadrotor_body()
    flown, t = [s.copy()], 0.0
    for _ in range(30):
        plan = planner.plan(VehicleState(t, s[0:3].copy(), s[3:6].copy(), s[6:9].copy()), ref, sc.obstacles)
        assert np.isfinite(plan.min_alpha) and plan.min_alpha >= 1.0, plan.message
        s = planner.model.step(torch.tensor(s), torch.tensor(plan.inputs[0])).numpy()
        flown.append(s.copy())
        t = round(t + 0.1, 9)
    flown = np.array(flown)
    R = planner.model.rotation(torch.tensor(flown)).numpy()  # (K, 3, 3)
    alpha = min_scale_batch(parts, list(sc.obstacles), R, flown[:, 0:3])
    assert alpha.min() >= 1.0, alpha.min()
    assert np.linalg.norm(flown[-1, 3:6]) < 0.2, flown[-1]
    assert np.linalg.norm(flown[-1, 0:3] - p0) < 0.5, flown[-1]
    assert flown[:, 1].max() < 4.85 - 0.2  # it never passed the wall's face (nor went over it)

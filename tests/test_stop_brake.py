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
    planner's own model in receding horizon towards holding where it is (as the loop does), every plan and the flown
    path stay clear of the wall and the vehicle stops where the braking took it (measured: 1.2 m on, at 2.2 m,
    within 1.5 s; the clearance budget on)."""
    sc = make_scenario("wall", 0)
    planner = make_planner("scale_admm", budget_s=30.0)
    p0 = np.array([0.0, 3.45, 1.58])
    s = np.zeros(9)
    s[0:3], s[3:6] = p0, (0.0, 2.9, 2.0)
    parts = quadrotor_body()
    flown, t = [s.copy()], 0.0
    for _ in range(30):  # the onboard loop's reference: hold where the vehicle is now (re-anchored every tick)
        ref = hold_reference(TrajectorySetpoint.hold(s[0:3], 0.0), t)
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
    assert flown[:, 1].max() < 4.85 - 0.15  # it never passed the wall's face (nor went over it)
    assert flown[:, 1].max() - flown[-1, 1] < 0.1  # it stopped where braking took it, it did not fly back
    assert np.linalg.norm(flown[-1, 0:3] - p0) < 1.5, flown[-1]


def _wall_process_after_one_plan(pos_enu_m, vel_enu_mps):
    """An OnboardProcess on the wall scenario (its wall from a static source) that planned once from a fix at
    ``pos_enu_m`` / ``vel_enu_mps`` at mission time 0; returns the process, the scenario and the fix."""
    import time

    from flightstack.link.commander import VehicleTelemetry
    from flightstack.onboard.config import config_from_dict
    from flightstack.onboard.loop import OnboardProcess, StaticObstacles
    from flightstack.onboard.mission import mission_from_scenario

    sc = make_scenario("wall", 0)
    proc = OnboardProcess(config_from_dict({"mission": {"start": "auto"}}), mission=mission_from_scenario(sc),
                          planner=make_planner("scale_admm", budget_s=30.0))
    proc.obstacle_source = StaticObstacles(list(sc.obstacles))
    tel = VehicleTelemetry(stamp_s=time.monotonic(), pos_enu_m=np.array(pos_enu_m, float),
                           vel_enu_mps=np.array(vel_enu_mps, float), quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]))
    proc.clock.start(0.0)
    proc.run_planner(tel, send=False)
    assert proc.plan is not None
    return proc, sc, tel


def test_run_planner_brakes_among_the_last_plans_obstacles_when_the_data_is_stale():
    """``freeze_obstacles``: the source may have dropped obstacles (an expired ``ttl_s``), so braking under stale
    data plans among the obstacles of the last applied plan; with fresh data it asks the source again."""
    from flightstack.onboard.loop import StaticObstacles

    proc, sc, tel = _wall_process_after_one_plan([0.0, 3.45, 1.58], [0.0, 2.9, 2.0])
    assert proc.plan is not None and len(proc._plan_obstacles) == len(sc.obstacles) == 1
    proc.obstacle_source = StaticObstacles([])  # the wall dropped out of the (stale) data
    hold = TrajectorySetpoint.hold(np.array([0.0, 3.45, 1.58]), 0.0)
    proc.run_planner(tel, send=False, hold_at=hold, freeze_obstacles=True)
    assert proc.plan_records[-1]["applied"] and len(proc._plan_obstacles) == 1  # still planned around the wall
    assert proc.plan.min_alpha >= 1.0 and np.all(proc.plan.states[:, 1] < 4.85 - 0.2)
    proc.run_planner(tel, send=False, hold_at=hold)
    assert proc.plan_records[-1]["applied"] and proc._plan_obstacles == []  # fresh data: the source's (none)


def test_run_planner_brakes_from_the_propagated_state_when_telemetry_is_stale():
    """``propagate``: with the telemetry frozen at its last fix (2.9 m/s, 2.9 m before the wall), braking plans are
    planned from the plan in force propagated to now (where the autopilot is told to be), never from the stale fix
    behind the vehicle; receding on those plans, the vehicle stops before the wall (measured: 1 m on, in 0.7 s), every
    plan clear of it."""
    from flightstack.onboard.braking import propagated_state

    proc, _, stale = _wall_process_after_one_plan([0.0, 2.0, 1.2], [0.0, 2.9, 0.0])
    speeds, ys = [], []
    for k in range(1, 21):  # the fix never changes; mission time goes on
        proc.clock.start(0.1 * k)
        prop = propagated_state(proc.plan, 0.1 * k)
        proc.run_planner(stale, send=False, hold_at=TrajectorySetpoint.hold(prop.pos_enu_m, 0.0), propagate=True)
        rec = proc.plan_records[-1]
        assert rec["applied"], rec["message"]
        assert abs(proc.plan.t0_s - 0.1 * k) < 0.05  # planned from now ...
        assert np.linalg.norm(proc.plan.states[0, 0:3] - prop.pos_enu_m) < 0.02  # ... at the propagated position
        assert proc.plan.min_alpha >= 1.0  # clear of the wall (the braking fallback or the optimizer's)
        speeds.append(float(np.linalg.norm(prop.vel_enu_mps)))
        ys.append(float(prop.pos_enu_m[1]))
    assert ys[0] > 2.0 + 0.2  # the propagation moved on from the stale fix
    assert speeds[-1] < 0.2 and max(ys) - ys[-1] < 0.15 and max(ys) < 4.85 - 0.5  # stopped where braking took it
    assert propagated_state(None, 1.0) is None


def test_the_mission_time_limit_grows_by_the_time_the_planners_pace_lost():
    """Plans cut at the compute deadline slow the reference (pace <= 0.5 here); the mission time limit grows by the
    reference time lost to it, so a vehicle slowed by late plans or the clearance is not landed short of its goal
    (issue 17: real PX4 flights stalled by the clearance were landed at the 16 s limit). A reset clock (resume)
    resets it."""
    import time

    from flightstack.link.commander import VehicleTelemetry
    from flightstack.onboard.config import config_from_dict
    from flightstack.onboard.loop import OnboardProcess, StaticObstacles
    from flightstack.onboard.mission import mission_from_scenario

    sc = make_scenario("wall", 0)
    planner = make_planner("scale_admm", budget_s=1e-4, reference_pace_gain=1.0, reference_min_pace=0.5,
                           reference_pace_tau_s=0.01)  # every plan late: pace 0.5 (0.4 with rejected plans)
    proc = OnboardProcess(config_from_dict({"mission": {"start": "auto"}}), mission=mission_from_scenario(sc),
                          planner=planner)
    proc.obstacle_source = StaticObstacles(list(sc.obstacles))
    base = proc.mission_limit_s()
    assert base == sc.time_limit_s
    for k in range(21):  # 2 s of mission time, the vehicle on the slowed reference
        proc.clock.start(0.1 * k)
        pos = np.array([0.0, 3.6 + 0.02 * k, 1.0])  # before the wall: every plan needs the ADMM
        tel = VehicleTelemetry(stamp_s=time.monotonic(), pos_enu_m=pos, vel_enu_mps=np.zeros(3),
                               quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]))
        proc.run_planner(tel, send=False)
    assert proc.plan is not None and proc.plan.info["reference_pace"] < 0.6  # late plans (and rejected ones)
    loss = proc.plan.info["reference_pace_loss_s"]
    assert 0.5 < loss <= (1.0 - 0.4) * 2.0 + 1e-9  # (1 - pace) over the 2 s flown; the pace is never below 0.4
    assert proc.mission_limit_s() == pytest.approx(base + loss)
    # a (re)started mission clock resets the planner (OnboardProcess.apply): its next plan starts from no loss
    proc.planner.reset()
    proc.clock.start(0.0)
    proc.run_planner(tel, send=False)
    assert proc.plan.info["reference_pace_loss_s"] == 0.0 and proc.mission_limit_s() == base

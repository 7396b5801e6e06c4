"""flightstack.onboard.link_loss_guard: feed-forward cut where a frozen setpoint (link loss) would drift into an
obstacle. Checked independently (exact alpha* along the drift), through Plan.setpoint_at, and on the simulated
plant: the autopilot flying the last setpoint it got, then holding, as the mock PX4 does after COM_OF_LOSS_T."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorModel
from flightstack.onboard.link_loss_guard import (
    DEFAULT_SCALES,
    DriftModel,
    candidate_pairs,
    drift_components,
    feedforward_scales,
    plan_feedforward_scales,
)
from flightstack.planners.base import MovingObstacle, Plan, PlanStatus
from flightstack.planners.safety import ObstaclePack, PartsPack, check_trajectory

DT = 0.1
WALL = Polytope.box((1.5, 0.15, 1.0), (-0.6, 5.0, 1.0), name="wall")  # the `wall` scenario's wall: y 4.85..5.15
PARTS = PartsPack.from_parts(quadrotor_body())
MODEL = QuadrotorModel(dt_s=DT)


def approach_plan(v_max: float = 0.9, y_stop: float = 4.5, n: int = 31) -> np.ndarray:
    """(n, 9) states: from rest, accelerate at 1.8 m/s^2 to ``v_max`` towards the wall (+y), cruise, brake at
    1.5 m/s^2 to a stop at ``y_stop`` (the body's front 0.13 m from the wall's face: the plan itself is safe)."""
    t = np.arange(n) * DT
    t_brake = t[-1] - 0.2 - v_max / 1.5
    v = np.minimum(np.minimum(1.8 * t, v_max), np.maximum(0.0, 1.5 * (t_brake + v_max / 1.5 - t)))
    y = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    s = np.zeros((n, 9))
    s[:, 1] = y - y[-1] + y_stop
    s[:, 2] = 1.0
    s[:, 4] = v
    return s


def last_cruise_step(states: np.ndarray) -> int:
    """The last step at cruise speed with zero acceleration (the next interval still cruises)."""
    v = states[:, 4]
    return int(np.flatnonzero(v >= v.max() - 1e-9)[-1]) - 1


def drift_alpha(states: np.ndarray, k: int, scale, drift: DriftModel, obs: ObstaclePack) -> float:
    """Independent check: min alpha* (exact LP) over a fine sampling of the step-k drift at ``scale`` (one factor, or
    a (velocity, acceleration) pair)."""
    s_v, s_a = (scale, scale) if np.ndim(scale) == 0 else scale
    d_v, d_a = drift_components(states, DT, drift)
    d = s_v * d_v[k] + s_a * d_a[k]
    scale = 1.0
    f = np.linspace(0.0, 1.0, 21)
    poses = np.repeat(states[k:k + 1], f.size, 0)
    poses[:, 0:3] += scale * f[:, None] * d[None]
    poses[:, 3:6] = 0.0
    poses[:, 6:8] *= (1.0 - f)[:, None]
    rep = check_trajectory(PARTS, obs, MODEL, np.concatenate([states[k:k + 1], poses]), exact_lp=True)
    return float(rep.alpha_steps[1:].min())


def test_plan_itself_is_safe_but_a_frozen_setpoint_is_not():
    s = approach_plan()
    obs = ObstaclePack.from_obstacles([WALL])
    assert check_trajectory(PARTS, obs, MODEL, s, substeps=4).safe
    k = last_cruise_step(s)  # at cruise speed, 0.1 s before braking
    assert drift_alpha(s, k, 1.0, DriftModel(), obs) < 1.0


def test_scales_are_the_largest_safe_candidate_per_step():
    s = approach_plan()
    obs = ObstaclePack.from_obstacles([WALL])
    drift = DriftModel()
    sc = feedforward_scales(PARTS, obs, MODEL, s, DT, drift)
    assert sc.shape == (s.shape[0], 2)
    cands = [tuple(p) for p in candidate_pairs(DEFAULT_SCALES)] + [(0.0, 0.0)]
    assert {tuple(p) for p in sc} <= set(cands)
    np.testing.assert_array_equal(sc[0], 1.0)  # at rest far from the wall: nothing to cut
    assert (sc[:, 0] < 1.0).sum() >= 3
    for k in range(s.shape[0]):
        # every drift at or below the chosen factors is clear (checked finely, with the exact LP)...
        assert drift_alpha(s, k, sc[k], drift, obs) >= 1.0 - 1e-3, (k, sc[k])
        # ...and no earlier pair in the list is (up to the guard's coarser sampling)
        i = cands.index(tuple(sc[k]))
        for c in cands[:i]:  # c, or a listed pair on its segment, drifts into the wall
            below = [b for b in cands[:-1] if b[0] <= c[0] and b[1] <= c[1] and abs(b[0] * c[1] - b[1] * c[0]) < 1e-12]
            assert any(drift_alpha(s, k, b, drift, obs) < 1.0 + 0.05 for b in below), (k, sc[k], c)


def test_motion_along_the_wall_keeps_full_feedforward():
    s = np.zeros((17, 9))
    s[:, 0] = -1.5 + 0.9 * DT * np.arange(17)  # along the wall's face, 0.6 m in front of it
    s[:, 1], s[:, 2], s[:, 3] = 4.25, 1.0, 0.9
    sc = feedforward_scales(PARTS, ObstaclePack.from_obstacles([WALL]), MODEL, s, DT)
    np.testing.assert_array_equal(sc, 1.0)


def test_fast_steps_keep_their_feedforward():
    """Above DriftModel.max_speed_mps (1.5 m/s) the guard does not judge: at 3 m/s towards the wall nothing is cut;
    with the limit raised, the same steps are cut."""
    s = approach_plan(v_max=3.0, y_stop=4.5)
    obs = ObstaclePack.from_obstacles([WALL])
    sc = feedforward_scales(PARTS, obs, MODEL, s, DT)
    fast = np.linalg.norm(s[:, 3:6], axis=1) > 1.5
    assert fast.sum() > 5
    np.testing.assert_array_equal(sc[fast], 1.0)
    sc_all = feedforward_scales(PARTS, obs, MODEL, s, DT, DriftModel(max_speed_mps=10.0))
    np.testing.assert_array_equal(sc_all[~fast], sc[~fast])  # the slow steps are judged the same either way
    assert (sc_all[fast] < 1.0).any()


def test_no_obstacles_non_finite_and_bad_arguments():
    s = approach_plan()
    np.testing.assert_array_equal(feedforward_scales(PARTS, ObstaclePack.from_obstacles([]), MODEL, s, DT), 1.0)
    bad = s.copy()
    bad[3, 1] = math.nan
    np.testing.assert_array_equal(feedforward_scales(PARTS, ObstaclePack.from_obstacles([WALL]), MODEL, bad, DT), 0.0)
    with pytest.raises(ValueError, match="states"):
        feedforward_scales(PARTS, ObstaclePack.from_obstacles([WALL]), MODEL, s[:, :6], DT)
    with pytest.raises(ValueError, match="scales"):
        feedforward_scales(PARTS, ObstaclePack.from_obstacles([WALL]), MODEL, s, DT, scales=(0.5, 1.0))
    with pytest.raises(ValueError, match="DriftModel.vel_s"):
        DriftModel(vel_s=-1.0)
    with pytest.raises(ValueError, match="DriftModel.samples"):
        DriftModel(samples=0)


def test_zero_drift_model_never_cuts():
    s = approach_plan()
    sc = feedforward_scales(PARTS, ObstaclePack.from_obstacles([WALL]), MODEL, s, DT, DriftModel(0.0, 0.0, 0.0))
    np.testing.assert_array_equal(sc, 1.0)


def test_moving_obstacle_is_checked_where_it_will_be():
    """Hovering-speed plan; a box 3 m ahead closing at 1.5 m/s: static it is clear, moving it is not."""
    s = np.zeros((17, 9))
    s[:, 1] = 0.3 * DT * np.arange(17)
    s[:, 2], s[:, 4] = 1.0, 0.3
    box = Polytope.box((0.5, 0.2, 0.5), (0.0, 3.0, 1.0), name="mover")
    plan = Plan(0.0, DT, s, np.zeros((16, 4)), PlanStatus.CONVERGED)
    static = plan_feedforward_scales(plan, PARTS, MODEL, [box])
    moving = plan_feedforward_scales(plan, PARTS, MODEL,
                                     [MovingObstacle.from_velocity(box, 0.0, np.array([0.0, -1.5, 0.0]), "m")])
    np.testing.assert_array_equal(static, 1.0)
    assert moving[0, 0] < 1.0  # the box reaches the drift's end (y 0.3) at about t = 2 s
    # an obstacle far outside the range is left out (and would not matter)
    far = Polytope.box((0.5, 0.5, 0.5), (50.0, 0.0, 1.0), name="far")
    np.testing.assert_array_equal(plan_feedforward_scales(plan, PARTS, MODEL, [far]), 1.0)


def test_setpoint_at_scales_velocity_and_acceleration_by_the_interval_minimum():
    s = approach_plan()
    plan = Plan(0.0, DT, s, np.zeros((s.shape[0] - 1, 4)), PlanStatus.CONVERGED)
    full = plan.setpoint_at(0.45)
    plan.feedforward_scale = np.ones(s.shape[0])
    plan.feedforward_scale[5] = 0.25
    cut = plan.setpoint_at(0.45)  # interval 4..5
    np.testing.assert_allclose(cut.pos_enu_m, full.pos_enu_m)
    np.testing.assert_allclose(cut.vel_enu_mps, 0.25 * np.asarray(full.vel_enu_mps))
    np.testing.assert_allclose(cut.acc_enu_mps2, 0.25 * np.asarray(full.acc_enu_mps2))
    assert plan.setpoint_at(0.65).vel_enu_mps == full_at(s, 0.65).vel_enu_mps  # interval 6..7: untouched
    # (T+1, 2): velocity and acceleration factors apart
    plan.feedforward_scale = np.ones((s.shape[0], 2))
    plan.feedforward_scale[5] = (0.5, 0.0)
    cut = plan.setpoint_at(0.45)
    np.testing.assert_allclose(cut.vel_enu_mps, 0.5 * np.asarray(full.vel_enu_mps))
    np.testing.assert_allclose(cut.acc_enu_mps2, 0.0)


def test_start_from_rest_above_an_obstacle_keeps_the_velocity_feedforward():
    """The wall SITL's crawl (issue 18): the vehicle hovers 0.35 m above the wall's top and the plan starts the
    descent behind it, from rest, with a hard first acceleration down. A frozen step-0 setpoint with that
    acceleration drifts into the wall; its velocity (zero) cannot. The guard cuts the acceleration only, so the
    streamed setpoint still moves with the plan's velocity (one shared factor streamed a still position setpoint and
    every new plan started from rest again)."""
    n = 17
    top_z = WALL.vertices()[:, 2].max()
    vz = np.concatenate([[0.0, -0.7, -0.2], np.zeros(n - 3)])  # 7 m/s^2 down on interval 0, then braked
    vy = np.minimum(0.3 * np.arange(n), 0.9)  # and off the wall's top, +y
    s = np.zeros((n, 9))
    s[:, 4], s[:, 5] = vy, vz
    s[:, 1] = 5.0 + np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * DT)])
    s[:, 2] = top_z + 0.35 + np.concatenate([[0.0], np.cumsum(0.5 * (vz[1:] + vz[:-1]) * DT)])
    obs = ObstaclePack.from_obstacles([WALL])
    d_v, d_a = drift_components(s, DT, DriftModel())
    assert d_a[0, 2] < -3.0  # 0.5 s^2 * 7 m/s^2: 3.5 m into the wall's top
    assert drift_alpha(s, 0, 1.0, DriftModel(), obs) < 1.0
    sc = feedforward_scales(PARTS, obs, MODEL, s, DT)
    np.testing.assert_array_equal(sc[0], (1.0, 0.0))
    plan = Plan(0.0, DT, s, np.zeros((n - 1, 4)), PlanStatus.CONVERGED, feedforward_scale=sc)
    sp = plan.setpoint_at(0.05)
    np.testing.assert_allclose(sp.vel_enu_mps, 0.5 * s[1, 3:6])  # the vehicle is told to move: full velocity
    np.testing.assert_allclose(sp.acc_enu_mps2, 0.0)
    assert drift_alpha(s, 0, sc[0], DriftModel(), obs) >= 1.0 - 1e-3


def full_at(states: np.ndarray, t: float):
    return Plan(0.0, DT, states, np.zeros((states.shape[0] - 1, 4)), PlanStatus.CONVERGED).setpoint_at(t)


@pytest.mark.parametrize("guard", [False, True])
def test_plant_flying_a_frozen_setpoint(guard):
    """The simulated plant streams the approach plan at 50 Hz, then the link drops: it flies the last setpoint for
    COM_OF_LOSS_T (1 s) and then holds where it is (the mock PX4's failsafe) for 2 s. Without the guard the drift
    reaches the wall; with it the vehicle stays clear (exact test along the plant's path)."""
    from scipy.spatial.transform import Rotation

    from flightstack.planners.base import TrajectorySetpoint
    from sim.plant import RotorpyPlant

    s = approach_plan()
    plan = Plan(0.0, DT, s, np.zeros((s.shape[0] - 1, 4)), PlanStatus.CONVERGED)
    if guard:
        plan.feedforward_scale = plan_feedforward_scales(plan, PARTS, MODEL, [WALL])
    k_freeze = last_cruise_step(s)
    p = RotorpyPlant(seed=0)
    p.reset(s[0, 0:3])
    hist = []
    t = 0.0
    for _ in range(int(round(k_freeze * DT / 0.02))):
        p.set_setpoint(plan.setpoint_at(t))
        st = p.step(0.02)
        t += 0.02
        hist.append(st)
    last = plan.setpoint_at(t)  # the last setpoint that got through
    for _ in range(50):  # 1 s on the frozen setpoint
        p.set_setpoint(last)
        hist.append(p.step(0.02))
    p.set_setpoint(TrajectorySetpoint.hold(hist[-1].pos_enu_m, 0.0))
    for _ in range(100):
        hist.append(p.step(0.02))
    poses = np.zeros((len(hist), 9))
    for i, h in enumerate(hist):
        poses[i, 0:3] = h.pos_enu_m
        poses[i, 6:9] = Rotation.from_quat(np.roll(h.quat_wxyz, -1)).as_euler("ZYX")[::-1]
    rep = check_trajectory(PARTS, ObstaclePack.from_obstacles([WALL]), MODEL, poses)
    if not guard:
        assert np.asarray(last.vel_enu_mps)[1] > 0.5  # frozen at cruise speed towards the wall
    if guard:
        assert rep.safe, rep.message
    else:
        assert not rep.safe, rep.message  # the case the guard exists for

"""Committed trajectories and the fallback chain: the previous plan's states shifted, converging onto them, braking."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flightstack.collision import scale as scale_mod
from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorModel
from flightstack.planners.base import PlanStatus, Reference, VehicleState
from flightstack.planners.contingency import CommittedTrajectory, with_stop
from flightstack.planners.scale_admm import ScaleADMMConfig, ScaleADMMPlanner

MODEL = QuadrotorModel()
PARTS = quadrotor_body()


def _exact_min_alpha(obstacles: list[Polytope], states: np.ndarray) -> float:
    """min alpha* over all parts, obstacles and states[1:] by the HiGHS reference ``min_scale``."""
    R = MODEL.rotation(torch.as_tensor(states)).numpy()
    return min(scale_mod.min_scale(p, R[t], states[t, 0:3], ob)
               for p in PARTS for ob in obstacles for t in range(1, states.shape[0]))


def _straight(p0, p1, duration_s: float) -> Reference:
    t = np.arange(0.0, duration_s + 1e-9, 0.1)
    a = np.clip(t / duration_s, 0, 1)[:, None]
    pos = (1 - a) * np.asarray(p0, float) + a * np.asarray(p1, float)
    vel = np.tile((np.asarray(p1, float) - np.asarray(p0, float)) / duration_s, (len(t), 1))
    return Reference(t, pos, vel, np.full(len(t), np.pi / 2))


def test_with_stop_is_the_plan_then_a_dynamically_consistent_brake() -> None:
    s0 = np.array([0.0, 0.0, 1.0, 0.0, 4.0, 0.0, 0.0, 0.0, np.pi / 2])
    u = np.tile(MODEL.hover_input().numpy(), (16, 1))
    states = MODEL.rollout_np(s0, u)
    st, uu = with_stop(MODEL, states, u, 10, 20)
    assert st.shape == (31, 9) and uu.shape == (30, 4)
    np.testing.assert_allclose(st[:11], states[:11])
    np.testing.assert_allclose(MODEL.rollout_np(s0, uu), st, atol=1e-9)
    assert np.linalg.norm(st[-1, 3:6]) < 0.5  # braked from 4 m/s
    with pytest.raises(ValueError, match="with_stop: j=17"):
        with_stop(MODEL, states, u, 17, 3)


def test_committed_remainder_shifts_pads_at_rest_and_ends() -> None:
    states = np.zeros((6, 9))
    states[:, 4] = [3.0, 2.0, 1.0, 0.5, 0.2, 0.1]
    states[:, 1] = np.cumsum(states[:, 4]) * 0.1
    c = CommittedTrajectory(10.0, 0.1, states, np.ones((5, 4)))
    hover = np.array([0.0, 0.0, 0.0, 9.8])
    st, u, k = c.remainder(10.2, 6, hover)
    assert k == 2 and st.shape == (6, 9) and u.shape == (5, 4)
    np.testing.assert_allclose(st[:4], states[2:])
    assert np.all(st[4:, 3:6] == 0.0) and np.all(st[4:, 1] == states[-1, 1])  # its last position, at rest
    np.testing.assert_allclose(u[3:], hover[None].repeat(2, 0))
    assert c.remainder(9.9, 6, hover) is None  # before its start
    assert c.remainder(10.5, 6, hover) is None  # at its end


def test_committed_remainder_between_samples_is_the_interpolated_setpoint_path() -> None:
    """At a time between two samples the remainder's states are the plan interpolated at t + i dt (what the autopilot
    was tracking), so sending it does not make the setpoint jump."""
    s0 = np.array([0.0, 0.0, 1.0, 0.0, 3.0, 0.0, 0.05, 0.0, 0.3])
    u = np.tile(MODEL.hover_input().numpy() + np.array([0.1, 0.0, 0.2, 0.5]), (8, 1))
    states = MODEL.rollout_np(s0, u)
    c = CommittedTrajectory(5.0, 0.1, states, u)
    st, uu, k = c.remainder(5.23, 9, MODEL.hover_input().numpy())
    assert k == 2 and st.shape == (9, 9) and uu.shape == (8, 4)
    for i in range(6):  # 5.23 + i 0.1 inside the trajectory (up to 5.73; it ends at 5.8)
        f = 2.3 + i
        i0 = int(np.floor(f))
        np.testing.assert_allclose(st[i], (i0 + 1 - f) * states[i0] + (f - i0) * states[i0 + 1], atol=1e-12)
    np.testing.assert_allclose(st[6:, 0:3], np.repeat(st[5:6, 0:3], 3, 0))  # then its last sample, at rest
    assert np.all(st[6:, 3:6] == 0.0)
    np.testing.assert_allclose(uu[:6], u[2:])


def test_extended_brakes_from_the_end_and_keeps_the_trajectory() -> None:
    s0 = np.array([0.0, 0.0, 1.0, 0.0, 4.0, 0.0, 0.0, 0.0, np.pi / 2])
    u = np.tile(MODEL.hover_input().numpy(), (16, 1))
    states = MODEL.rollout_np(s0, u)
    c = CommittedTrajectory(0.0, 0.1, states, u)
    assert c.extended(MODEL, 10) is c  # long enough already
    e = c.extended(MODEL, 33)
    assert e.states.shape == (33, 9) and e.inputs.shape == (32, 4) and e.t0_s == c.t0_s
    np.testing.assert_allclose(e.states[:17], states)
    np.testing.assert_allclose(MODEL.rollout_np(s0, e.inputs), e.states, atol=1e-9)  # dynamically consistent
    assert np.linalg.norm(e.states[-1, 3:6]) < 0.5  # braked from 4 m/s


@pytest.mark.parametrize(("tracks", "dv_mps", "t1_s", "expect"), [
    (True, 0.2, 0.1, "states"),  # on the committed path (0.2 m/s off, one tick later): its states
    (True, 0.5, 0.1, "reroll"),  # 0.5 m/s off it (> fallback_track_tol_mps): not what the vehicle can follow
    (True, 0.2, 0.4, "reroll"),  # the planner did not run for 0.4 s (a hold in between): stale
    (False, 0.2, 0.1, "reroll"),  # fallback_tracks_states=False: the old re-roll
])
def test_fallback_flies_the_previous_plans_states_while_the_vehicle_is_on_them(tracks, dv_mps, t1_s, expect) -> None:
    """The vehicle is off its predicted state (faster sideways, as after a model error). A wall then makes the new
    plan unusable: while the vehicle is on the committed path the fallback is the previous plan's states shifted (the
    path that was verified and is being tracked), not its inputs re-rolled from the measured state (which would
    carry the velocity error into a different path); off it, or after a gap, the inputs are re-rolled."""
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, escape=False, fallback_tracks_states=tracks,
                                          fallback_converge=False))
    ref = _straight((0, 0, 1), (0, 40, 1), 10.0)
    s = np.array([0.0, 0.0, 1.0, 0.0, 4.0, 0.0, 0.0, 0.0, np.pi / 2])
    first = pl.plan(VehicleState(0.0, s[0:3], s[3:6], s[6:9]), ref, [])
    assert first.status == PlanStatus.CONVERGED
    k = int(round(t1_s / 0.1))
    s1 = first.states[k].copy()
    s1[3] += dv_mps  # measured: drifting east
    wall = [Polytope.box((3.0, 0.15, 3.0), (0.0, 9.5, 1.0), name="wall")]
    weak = pl.with_config(sigma=1e-4, max_iterations=1)  # the iterate runs into the wall: the new plan is unsafe
    weak._last_plan, weak._committed = pl._last_plan, pl._committed
    fast = _straight((0, 0, 1), (0, 40, 1), 4.0)  # 10 m/s: tracking it runs into the wall within the horizon
    nxt = weak.plan(VehicleState(t1_s, s1[0:3], s1[3:6], s1[6:9]), fast, wall)
    assert nxt.status == PlanStatus.FALLBACK_SHIFTED, nxt.message
    if expect == "states":
        assert f"states shifted by {k}" in nxt.message
        np.testing.assert_allclose(nxt.states[: 17 - k], first.states[k:])
        np.testing.assert_allclose(nxt.inputs[: 16 - k], first.inputs[k:])
        assert _exact_min_alpha(wall, nxt.states) >= 1.0
    else:
        assert f"previous plan shifted by {k}" in nxt.message, nxt.message
        np.testing.assert_allclose(nxt.states[0], s1)  # re-rolled from the measured state
        assert abs(nxt.states[-1, 0] - first.states[-1, 0]) > 0.1  # ... and off the previous path


def test_fallback_off_the_committed_path_converges_onto_it() -> None:
    """fallback_converge (default): 0.5 m/s off the committed path (beyond fallback_track_tol_mps) the fallback is the
    committed remainder plus the tracking error decaying from the measured offset, which starts at the measured state,
    ends on the verified path and is itself checked collision-free."""
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, escape=False))
    assert pl.config.fallback_converge
    ref = _straight((0, 0, 1), (0, 40, 1), 10.0)
    s = np.array([0.0, 0.0, 1.0, 0.0, 4.0, 0.0, 0.0, 0.0, np.pi / 2])
    first = pl.plan(VehicleState(0.0, s[0:3], s[3:6], s[6:9]), ref, [])
    s1 = first.states[1].copy()
    s1[3] += 0.5  # measured: drifting east at 0.5 m/s
    wall = [Polytope.box((3.0, 0.15, 3.0), (0.0, 9.5, 1.0), name="wall")]
    weak = pl.with_config(sigma=1e-4, max_iterations=1)
    weak._last_plan, weak._committed = pl._last_plan, pl._committed
    nxt = weak.plan(VehicleState(0.1, s1[0:3], s1[3:6], s1[6:9]), _straight((0, 0, 1), (0, 40, 1), 4.0), wall)
    assert nxt.status == PlanStatus.FALLBACK_SHIFTED and "converging from 0.00 m / 0.50 m/s off" in nxt.message, \
        nxt.message
    np.testing.assert_allclose(nxt.states[0, 0:6], s1[0:6])
    path = first.states[1:]
    err = nxt.states[: path.shape[0], 0:3] - path[:, 0:3]
    assert err[2, 0] > 0.05  # drifts east first (the velocity error) ...
    assert np.abs(err[-1]).max() < 0.05 and np.all(np.abs(np.diff(err[4:, 0])) < 0.06)  # ... then settles on it
    np.testing.assert_allclose(err[:, 1:], 0.0, atol=1e-12)  # only the east axis was off
    assert _exact_min_alpha(wall, nxt.states) >= 1.0


def test_converging_candidate_is_the_second_order_error_response() -> None:
    """FallbackChain.converging: the exact discretisation of e'' = -2 zeta omega e' - omega^2 e (checked against
    an independent ODE integration), added to the remainder's positions and velocities."""
    from scipy.integrate import solve_ivp

    pl = ScaleADMMPlanner(ScaleADMMConfig(fallback_converge_omega_radps=3.0, fallback_converge_zeta=0.6))
    rem = np.zeros((17, 9))
    rem[:, 1] = 2.0 * 0.1 * np.arange(17)
    rem[:, 4] = 2.0
    rem[:, 8] = 0.3
    s0 = rem[0].copy()
    s0[0:3] += (0.3, -0.1, 0.05)
    s0[3:6] += (-0.4, 0.2, 0.0)
    out = pl.fallback.converging(s0, rem)
    w, z = 3.0, 0.6
    e0 = np.concatenate([s0[0:3] - rem[0, 0:3], s0[3:6] - rem[0, 3:6]])
    sol = solve_ivp(lambda t, y: np.concatenate([y[3:], -2 * z * w * y[3:] - w * w * y[:3]]), (0.0, 1.6), e0,
                    t_eval=0.1 * np.arange(17), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out[:, 0:3] - rem[:, 0:3], sol.y[:3].T, atol=1e-7)
    np.testing.assert_allclose(out[:, 3:6] - rem[:, 3:6], sol.y[3:].T, atol=1e-7)
    np.testing.assert_array_equal(out[:, 6:9], rem[:, 6:9])


def test_braking_extension_is_built_once_per_committed_trajectory(monkeypatch) -> None:
    """A fallback streak on the same committed trajectory reuses its braking extension (one rollout, not one per
    tick); a new committed trajectory gets its own."""
    from flightstack.planners import contingency

    calls = []
    real = contingency.CommittedTrajectory.extended

    def counting(self, model, n):
        calls.append(n)
        return real(self, model, n)

    monkeypatch.setattr(contingency.CommittedTrajectory, "extended", counting)
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, escape=False))
    ref = _straight((0, 0, 1), (0, 40, 1), 10.0)
    s = np.array([0.0, 0.0, 1.0, 0.0, 4.0, 0.0, 0.0, 0.0, np.pi / 2])
    first = pl.plan(VehicleState(0.0, s[0:3], s[3:6], s[6:9]), ref, [])
    wall = [Polytope.box((3.0, 0.15, 3.0), (0.0, 9.5, 1.0), name="wall")]
    weak = pl.with_config(sigma=1e-4, max_iterations=1)
    weak._last_plan, weak._committed = pl._last_plan, pl._committed
    fast = _straight((0, 0, 1), (0, 40, 1), 4.0)
    for k in (1, 2):
        sk = first.states[k]
        nxt = weak.plan(VehicleState(0.1 * k, sk[0:3], sk[3:6], sk[6:9]), fast, wall)
        assert nxt.status == PlanStatus.FALLBACK_SHIFTED and f"states shifted by {k}" in nxt.message, nxt.message
    assert len(calls) == 1, calls
    weak._committed = contingency.CommittedTrajectory(0.2, 0.1, first.states, first.inputs)
    sk = first.states[3]
    weak.plan(VehicleState(0.3, sk[0:3], sk[3:6], sk[6:9]), fast, wall)
    assert len(calls) == 2, calls

"""Latency compensation: where the vehicle will be when a plan made now takes effect.

A plan computed from the state measured at ``t`` reaches the autopilot at ``t + L`` (the call's latency); until
then the vehicle flies the plan in force. A plan that starts at the measured state is therefore already ``L`` old
when it takes over, and the vehicle is where the old plan took it, not where the new one starts: for a plan that
differs by ``delta_a`` in acceleration about ``0.5 delta_a L^2`` off (0.1 m for a braking plan 0.2 s late). The
supervisor plans instead from the state predicted at ``t + L_hat`` (``L_hat`` the expected latency): the measured
state carried along the plan in force, keeping the vehicle's offset from it (:func:`predicted_state`).
"""

from __future__ import annotations

import math

import numpy as np

from flightstack.types import Plan, VehicleState

__all__ = ["plan_state_at", "predicted_state"]


def plan_state_at(plan: Plan | None, t_s: float) -> np.ndarray | None:
    """The plan's state ``(9,)`` at ``t_s``: its states interpolated (before ``t0`` the first; after its end the
    last one at rest, as :meth:`~flightstack.types.Plan.setpoint_at` holds it). None without a plan, or with a
    malformed or non-finite one."""
    if plan is None:
        return None
    st = np.asarray(plan.states, float)
    k_f = (float(t_s) - float(plan.t0_s)) / float(plan.dt_s)
    if st.ndim != 2 or st.shape[0] < 2 or st.shape[1] < 9 or not np.all(np.isfinite(st)) or not math.isfinite(k_f):
        return None
    if k_f >= st.shape[0] - 1:
        s = st[-1, :9].copy()
        s[3:6] = 0.0
        return s
    k = int(math.floor(max(k_f, 0.0)))
    a = max(k_f, 0.0) - k
    return (1.0 - a) * st[k, :9] + a * st[k + 1, :9]


def predicted_state(plan: Plan | None, state: VehicleState, lead_s: float) -> VehicleState:
    """``state`` carried ``lead_s`` ahead along ``plan`` (what the vehicle flies meanwhile): the measured state plus
    the plan's change of position, velocity and attitude over ``[t, t + lead_s]`` (yaw wrapped), at time
    ``t + lead_s``; the position sigma is kept. ``state`` itself when ``lead_s <= 0`` or there is no usable plan."""
    lead = float(lead_s)
    if not (math.isfinite(lead) and lead > 0.0):
        return state
    a = plan_state_at(plan, state.t_s)
    b = plan_state_at(plan, state.t_s + lead)
    if a is None or b is None:
        return state
    d = b - a
    d[8] = math.remainder(float(d[8]), math.tau)
    s = np.asarray(state.as_vector(), float) + d
    s[8] = math.remainder(float(s[8]), math.tau)
    return VehicleState(t_s=float(state.t_s) + lead, pos_enu_m=s[0:3], vel_enu_mps=s[3:6], rpy_rad=s[6:9],
                        pos_sigma_enu_m=state.pos_sigma_enu_m)

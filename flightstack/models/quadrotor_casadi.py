"""casadi twin of :class:`~flightstack.models.quadrotor.QuadrotorModel` for the NLP baselines (reference NLP, OBCA).

Same state/input layout, continuous dynamics, RK4 discretisation and ZYX rotation as the torch model; the tests
check both agree to round-off. casadi is imported here only (it is an optional, baseline-only dependency).
"""

from __future__ import annotations

import casadi as ca

from flightstack.models.quadrotor import INPUT_DIM, STATE_DIM, QuadrotorModel

__all__ = ["casadi_rotation", "casadi_continuous_dynamics", "casadi_step", "casadi_functions"]


def casadi_rotation(s):
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` (3x3 casadi expression) of a state ``s`` (9-vector expression)."""
    cr, sr = ca.cos(s[6]), ca.sin(s[6])
    cp, sp = ca.cos(s[7]), ca.sin(s[7])
    cy, sy = ca.cos(s[8]), ca.sin(s[8])
    return ca.vertcat(
        ca.horzcat(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        ca.horzcat(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        ca.horzcat(-sp, cp * sr, cp * cr),
    )


def casadi_continuous_dynamics(model: QuadrotorModel, s, u):
    """``ds/dt`` (9-vector expression) of the model for state ``s`` (9) and input ``u`` (4)."""
    R = casadi_rotation(s)
    v = s[3:6]
    acc = R[:, 2] * u[3] - model.drag_per_s * v - ca.vertcat(0, 0, model.gravity_mps2)
    inv_tau = 1.0 / model.tau_att_s
    return ca.vertcat(v, acc, (u[0] - s[6]) * inv_tau, (u[1] - s[7]) * inv_tau, u[2])


def casadi_step(model: QuadrotorModel, s, u):
    """One discrete step (RK4, ``model.substeps`` per ``model.dt_s``), exactly as ``QuadrotorModel.step``."""
    h = model.dt_s / model.substeps
    x = s
    for _ in range(model.substeps):
        k1 = casadi_continuous_dynamics(model, x, u)
        k2 = casadi_continuous_dynamics(model, x + 0.5 * h * k1, u)
        k3 = casadi_continuous_dynamics(model, x + 0.5 * h * k2, u)
        k4 = casadi_continuous_dynamics(model, x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def casadi_functions(model: QuadrotorModel) -> dict[str, ca.Function]:
    """``{"step": F(s, u) -> s_next, "rotation": R(s) -> 3x3, "dynamics": f_c(s, u)}`` as casadi Functions."""
    s = ca.SX.sym("s", STATE_DIM)
    u = ca.SX.sym("u", INPUT_DIM)
    return {
        "step": ca.Function("quad_step", [s, u], [casadi_step(model, s, u)], ["s", "u"], ["s_next"]),
        "rotation": ca.Function("quad_rotation", [s], [casadi_rotation(s)], ["s"], ["R"]),
        "dynamics": ca.Function(
            "quad_dynamics", [s, u], [casadi_continuous_dynamics(model, s, u)], ["s", "u"], ["sdot"]
        ),
    }

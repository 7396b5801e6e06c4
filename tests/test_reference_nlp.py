"""Reference NLP (casadi + IPOPT) of the full MPC problem: convergence, dual certificates, dynamics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("casadi")

from flightstack.collision.scale import min_scale  # noqa: E402
from flightstack.geometry import Polytope  # noqa: E402
from flightstack.geometry.robot import quadrotor_body  # noqa: E402
from flightstack.models import QuadrotorModel  # noqa: E402
from flightstack.planners.reference_nlp import (  # noqa: E402
    ReferenceNLPError,
    dual_certificates,
    solve_reference_nlp,
    solve_reference_nlp_polytopes,
)
from flightstack.solvers.state_qp import tracking_cost  # noqa: E402

MODEL = QuadrotorModel()
T = 8
Q_S = np.array([10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 0.1, 0.1, 1.0])
Q_U = np.array([1.0, 1.0, 1.0, 0.1])


def _scene():
    s0 = MODEL.hover_state((0.0, 0.0, 1.0)).numpy()
    s0[4] = 2.0  # flying north at 2 m/s
    ref = np.tile(s0, (T + 1, 1))
    ref[:, 1] = 2.0 * MODEL.dt_s * np.arange(T + 1)
    obstacle = Polytope.box((0.3, 0.2, 1.0), center=(0.05, 1.0, 1.0), name="pillar")
    return s0, ref, obstacle


def _min_alpha(states, parts, obstacle) -> float:
    R = MODEL.rotation(torch.as_tensor(states)).numpy()
    return min(min_scale(q, R[t], states[t, :3], obstacle) for t in range(len(states)) for q in parts)


def test_reference_nlp_avoids_obstacle_with_certificate():
    s0, ref, obstacle = _scene()
    parts = quadrotor_body()
    init = ref.copy()
    init[1:, 0] = -0.7  # a collision-free (not dynamically feasible) initial guess beside the pillar
    out = solve_reference_nlp_polytopes(MODEL, s0, ref, parts, [obstacle], Q_S, Q_U, init_states=init)
    assert out["success"], out["status"]
    assert out["status"] == "Solve_Succeeded"
    states, inputs = out["states"], out["inputs"]
    assert states.shape == (T + 1, 9) and inputs.shape == (T, 4)
    np.testing.assert_array_equal(states[0], s0)
    # dynamics satisfied, checked with the torch model (independent of the casadi twin)
    pred = MODEL.step(torch.as_tensor(states[:-1]), torch.as_tensor(inputs)).numpy()
    assert np.max(np.abs(pred - states[1:])) < 1e-8
    assert out["max_dynamics_residual"] < 1e-8
    # bounds
    u_min, u_max = MODEL.input_bounds()
    s_min, s_max = MODEL.state_bounds()
    assert np.all(inputs >= u_min - 1e-7) and np.all(inputs <= u_max + 1e-7)
    assert np.all(states[1:] >= s_min - 1e-7) and np.all(states[1:] <= s_max + 1e-7)
    # the dual certificate: dual feasible (lam, mu >= 0, b^T lam = 1, A^T lam + R^T C^T mu = 0) and value >= 1
    from flightstack.geometry.robot import stack_polytopes

    A, b_rel, c = stack_polytopes(parts, relative=True)
    steps = out["constrained_steps"]
    np.testing.assert_array_equal(steps, np.arange(1, T + 1))
    cert = dual_certificates(MODEL, states[steps], A, b_rel, c, [obstacle.A], [obstacle.b], out["lam"], out["mu"])
    assert cert["min_y"].min() > -1e-7
    assert cert["eq_res"].max() < 1e-8 and cert["rot_res"].max() < 1e-7
    assert cert["alpha_lb"].min() > 1.0 - 1e-6
    np.testing.assert_allclose(cert["alpha_lb"], 1.0 + out["gamma"], atol=1e-7)
    # independent exact check (primal LP, HiGHS): collision-free along the plan
    assert _min_alpha(states[1:], parts, obstacle) > 1.0 - 1e-6
    assert out["cost"] == pytest.approx(tracking_cost(states, inputs, ref, Q_S, Q_U, None, MODEL.hover_input().numpy()))

    # without the obstacle the optimum flies straight through it, at a lower cost
    free = solve_reference_nlp_polytopes(MODEL, s0, ref, parts, [], Q_S, Q_U)
    assert free["success"]
    assert free["cost"] < out["cost"] - 1.0
    assert _min_alpha(free["states"][1:], parts, obstacle) < 1.0


def test_reference_nlp_rejects_bad_data():
    s0, ref, obstacle = _scene()
    A = np.stack([np.vstack([np.eye(3), -np.eye(3)])])
    b = np.ones((1, 6))
    c = np.zeros((1, 3))
    with pytest.raises(ReferenceNLPError, match="parts_b_rel"):
        solve_reference_nlp(MODEL, s0, ref, A, -b, c, [obstacle.A], [obstacle.b], Q_S, Q_U)
    with pytest.raises(ReferenceNLPError, match=r"s0: expected shape \(9\)"):
        solve_reference_nlp(MODEL, s0[:8], ref, A, b, c, [obstacle.A], [obstacle.b], Q_S, Q_U)
    with pytest.raises(ReferenceNLPError, match="obs_C/obs_d"):
        solve_reference_nlp(MODEL, s0, ref, A, b, c, [obstacle.A], [], Q_S, Q_U)
    with pytest.raises(ReferenceNLPError, match="init_inputs"):
        solve_reference_nlp(MODEL, s0, ref, A, b, c, [], [], Q_S, Q_U, init_inputs=np.zeros((T - 1, 4)))


def test_sqp_on_state_qp_converges_to_reference_nlp():
    """Without obstacles, repeated linearize + StateInputQP (the ADMM state step) reaches the IPOPT optimum."""
    from flightstack.solvers.state_qp import StateInputQP

    s0, ref, _ = _scene()
    ref[:, 0] = 0.8 * np.sin(0.5 * np.arange(T + 1))  # curved, with a yaw ramp: the nonlinearity matters
    ref[:, 8] = 0.05 * np.arange(T + 1)
    nlp = solve_reference_nlp_polytopes(MODEL, s0, ref, quadrotor_body(), [], Q_S, Q_U)
    assert nlp["success"], nlp["status"]
    s_min, s_max = MODEL.state_bounds()
    u_min, u_max = MODEL.input_bounds()
    qp = StateInputQP(T, Q_s=Q_S, Q_u=Q_U, s_min=s_min, s_max=s_max, u_min=u_min, u_max=u_max)
    inputs = np.tile(MODEL.hover_input().numpy(), (T, 1))
    states = MODEL.rollout(torch.as_tensor(s0), torch.as_tensor(inputs)).numpy()
    first_err = None
    for _ in range(8):
        A, B, c = MODEL.linearize(torch.as_tensor(states[:-1]), torch.as_tensor(inputs))
        res = qp.solve(s0, A, B, c, ref)
        assert res.solved
        states, inputs = res.states, res.inputs
        if first_err is None:
            first_err = np.abs(states - nlp["states"]).max()
    assert first_err > 1e-3  # one QP is not enough: the test sees the nonlinearity
    np.testing.assert_allclose(states, nlp["states"], atol=1e-5)
    np.testing.assert_allclose(inputs, nlp["inputs"], atol=1e-5)
    assert res.tracking_cost == pytest.approx(nlp["cost"], rel=1e-6)

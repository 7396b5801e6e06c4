"""QuadrotorModel: dynamics, rotation, Jacobians and linearization against independent references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from flightstack.models import QuadrotorLimits, QuadrotorModel
from flightstack.planners.base import INPUT_DIM, PITCH, ROLL, STATE_DIM, YAW

MODEL = QuadrotorModel()
F64 = torch.float64


def _random_su(n: int, seed: int, dtype=F64) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 9, generator=g, dtype=F64)
    s[:, 6:8] *= 0.4  # tilt within ~+-60 deg
    s[:, 8] *= 2.0
    s[:, 3:6] *= 2.0
    u = torch.randn(n, 4, generator=g, dtype=F64) * torch.tensor([0.3, 0.3, 0.5, 2.0], dtype=F64)
    u[:, 3] += MODEL.gravity_mps2
    return s.to(dtype), u.to(dtype)


def test_layout_matches_planner_base():
    assert MODEL.n_s == STATE_DIM == 9 and MODEL.n_u == INPUT_DIM == 4
    assert (ROLL, PITCH, YAW) == (6, 7, 8)


@settings(max_examples=40, deadline=None)
@given(
    roll=st.floats(-1.4, 1.4),
    pitch=st.floats(-1.4, 1.4),
    yaw=st.floats(-math.pi, math.pi),
)
def test_rotation_matches_scipy_and_is_orthonormal(roll, pitch, yaw):
    s = torch.zeros(9, dtype=F64)
    s[6], s[7], s[8] = roll, pitch, yaw
    R = MODEL.rotation(s).numpy()
    R_ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-13)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-13)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_rotation_frames_flu_to_enu():
    # yaw = 90 deg: body forward (x) points north (+y in ENU), body left points west.
    s = MODEL.hover_state(yaw_rad=math.pi / 2)
    R = MODEL.rotation(s).numpy()
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(R @ [0, 1, 0], [-1, 0, 0], atol=1e-15)


def test_rotation_jacobian_vs_finite_differences():
    s, _ = _random_su(6, seed=1)
    J = MODEL.rotation_jacobian(s)
    assert J.shape == (6, 3, 3, 9)
    eps = 1e-6
    for k in range(9):
        e = torch.zeros(9, dtype=F64)
        e[k] = eps
        fd = (MODEL.rotation(s + e) - MODEL.rotation(s - e)) / (2 * eps)
        torch.testing.assert_close(J[..., k], fd, atol=1e-9, rtol=0)


def test_part_centers_and_jacobian():
    s, _ = _random_su(5, seed=2)
    c = torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.1, 0.0], [-0.1, 0.2, 0.05]], dtype=F64)
    rho = MODEL.part_centers(s, c)
    assert rho.shape == (5, 3, 3)
    for b in range(5):
        R = MODEL.rotation(s[b])
        for i in range(3):
            torch.testing.assert_close(rho[b, i], s[b, :3] + R @ c[i], atol=1e-15, rtol=0)
    J = MODEL.part_centers_jacobian(s, c)
    assert J.shape == (5, 3, 3, 9)
    eps = 1e-6
    for k in range(9):
        e = torch.zeros(9, dtype=F64)
        e[k] = eps
        fd = (MODEL.part_centers(s + e, c) - MODEL.part_centers(s - e, c)) / (2 * eps)
        torch.testing.assert_close(J[..., k], fd, atol=1e-9, rtol=0)


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_hover_is_equilibrium(yaw):
    s = MODEL.hover_state((1.0, -2.0, 3.0), yaw_rad=yaw)
    u = MODEL.hover_input()
    torch.testing.assert_close(MODEL.continuous_dynamics(s, u), torch.zeros(9, dtype=F64), atol=1e-14, rtol=0)
    torch.testing.assert_close(MODEL.step(s, u), s, atol=1e-14, rtol=0)
    u_min, u_max = MODEL.input_bounds()
    assert np.all(u.numpy() >= u_min) and np.all(u.numpy() <= u_max)


def test_tilt_direction_physics():
    # Positive pitch at yaw 0 tilts thrust toward +x (east); positive roll toward -y (body right).
    s = MODEL.hover_state()
    s[7] = 0.2
    assert MODEL.continuous_dynamics(s, MODEL.hover_input())[3] > 0
    s = MODEL.hover_state()
    s[6] = 0.2
    assert MODEL.continuous_dynamics(s, MODEL.hover_input())[4] < 0


def test_step_matches_accurate_ode_integration():
    """RK4 over one dt against scipy's adaptive integrator on the same continuous dynamics.

    One RK4 step over dt = 0.1 s with tau = 0.15 s has a truncation error of ~1e-3 for large attitude steps (the
    random commands here are far from hover); more substeps converge at 4th order.
    """
    s, u = _random_su(4, seed=3)
    for b in range(4):

        def rhs(_t, x, b=b):
            return MODEL.continuous_dynamics(torch.as_tensor(x), u[b]).numpy()

        sol = solve_ivp(rhs, (0.0, MODEL.dt_s), s[b].numpy(), rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(MODEL.step(s[b], u[b]).numpy(), sol.y[:, -1], atol=3e-3)
        fine = QuadrotorModel(substeps=8)
        np.testing.assert_allclose(fine.step(s[b], u[b]).numpy(), sol.y[:, -1], atol=1e-6)


@pytest.mark.parametrize("substeps", [1, 3])
def test_linearize_vs_finite_differences(substeps):
    model = QuadrotorModel(substeps=substeps)
    s, u = _random_su(16, seed=4)
    A, B, c = model.linearize(s, u)
    assert A.shape == (16, 9, 9) and B.shape == (16, 9, 4) and c.shape == (16, 9)
    # exact at the nominal
    torch.testing.assert_close(
        (A @ s[..., None])[..., 0] + (B @ u[..., None])[..., 0] + c, model.step(s, u), atol=1e-12, rtol=0
    )
    eps = 1e-6
    for k in range(9):
        e = torch.zeros(9, dtype=F64)
        e[k] = eps
        fd = (model.step(s + e, u) - model.step(s - e, u)) / (2 * eps)
        torch.testing.assert_close(A[..., k], fd, atol=1e-8, rtol=0)
    for k in range(4):
        e = torch.zeros(4, dtype=F64)
        e[k] = eps
        fd = (model.step(s, u + e) - model.step(s, u - e)) / (2 * eps)
        torch.testing.assert_close(B[..., k], fd, atol=1e-8, rtol=0)


@pytest.mark.parametrize("substeps", [1, 3])
def test_linearize_np_equals_the_torch_linearization(substeps):
    model = QuadrotorModel(substeps=substeps, tau_att_s=0.2, drag_per_s=0.3)
    s, u = _random_su(16, seed=7)
    A, B, c = model.linearize(s, u)
    A2, B2, c2 = model.linearize_np(s.numpy(), u.numpy())
    np.testing.assert_allclose(A2, A.numpy(), atol=1e-13, rtol=0)
    np.testing.assert_allclose(B2, B.numpy(), atol=1e-13, rtol=0)
    np.testing.assert_allclose(c2, c.numpy(), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="linearize_np: expected s_bar"):
        model.linearize_np(s.numpy()[:, :8], u.numpy())


def test_jacobians_match_autograd():
    s, u = _random_su(8, seed=5)
    _, As, Bu = MODEL.step_and_jacobians(s, u)
    for b in range(8):
        Ja, Jb = torch.autograd.functional.jacobian(MODEL.step, (s[b], u[b]))
        torch.testing.assert_close(As[b], Ja, atol=1e-13, rtol=0)
        torch.testing.assert_close(Bu[b], Jb, atol=1e-13, rtol=0)


def test_batched_equals_loop():
    s, u = _random_su(12, seed=6)
    s3, u3 = s.reshape(3, 4, 9), u.reshape(3, 4, 4)
    out = MODEL.step(s3, u3)
    A, B, c = MODEL.linearize(s3, u3)
    R = MODEL.rotation(s3)
    for a in range(3):
        for b in range(4):
            torch.testing.assert_close(out[a, b], MODEL.step(s3[a, b], u3[a, b]), atol=1e-15, rtol=0)
            A1, B1, c1 = MODEL.linearize(s3[a, b][None], u3[a, b][None])
            torch.testing.assert_close(A[a, b], A1[0], atol=1e-15, rtol=0)
            torch.testing.assert_close(B[a, b], B1[0], atol=1e-15, rtol=0)
            torch.testing.assert_close(c[a, b], c1[0], atol=1e-14, rtol=0)
            torch.testing.assert_close(R[a, b], MODEL.rotation(s3[a, b]), atol=1e-15, rtol=0)
    # broadcasting one input over a batch of states
    torch.testing.assert_close(MODEL.step(s, u[0]), MODEL.step(s, u[0].expand(12, 4)), atol=0, rtol=0)


def test_rollout():
    s, u = _random_su(5, seed=7)
    traj = MODEL.rollout(s[0], u)
    assert traj.shape == (6, 9)
    torch.testing.assert_close(traj[0], s[0], atol=0, rtol=0)
    for t in range(5):
        torch.testing.assert_close(traj[t + 1], MODEL.step(traj[t], u[t]), atol=0, rtol=0)


def test_float32_follows_input_dtype():
    s, u = _random_su(6, seed=8)
    s32, u32 = s.float(), u.float()
    for out32, out64 in (
        (MODEL.step(s32, u32), MODEL.step(s, u)),
        (MODEL.rotation(s32), MODEL.rotation(s)),
        (MODEL.rotation_jacobian(s32), MODEL.rotation_jacobian(s)),
    ):
        assert out32.dtype == torch.float32
        torch.testing.assert_close(out32.double(), out64, atol=1e-5, rtol=1e-5)
    A32, B32, c32 = MODEL.linearize(s32, u32)
    A, B, c = MODEL.linearize(s, u)
    assert A32.dtype == B32.dtype == c32.dtype == torch.float32
    torch.testing.assert_close(A32.double(), A, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(B32.double(), B, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(c32.double(), c, atol=1e-4, rtol=1e-5)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    s, u = _random_su(16, seed=9)
    A, B, c = MODEL.linearize(s.cuda(), u.cuda())
    assert A.device.type == "cuda"
    A0, B0, c0 = MODEL.linearize(s, u)
    torch.testing.assert_close(A.cpu(), A0, atol=1e-12, rtol=0)
    torch.testing.assert_close(c.cpu(), c0, atol=1e-12, rtol=0)


def test_bounds():
    s_min, s_max = MODEL.state_bounds()
    u_min, u_max = MODEL.input_bounds()
    assert s_min.shape == s_max.shape == (9,) and u_min.shape == u_max.shape == (4,)
    assert np.all(np.isinf(s_max[:3])) and np.isinf(s_max[8]) and np.all(np.isfinite(s_max[3:8]))
    np.testing.assert_array_equal(s_min, -s_max)
    assert s_max[6] == pytest.approx(math.radians(35))
    g = MODEL.gravity_mps2
    assert u_min[3] == pytest.approx(0.3 * g) and u_max[3] == pytest.approx(2.0 * g)
    np.testing.assert_array_equal(MODEL.s_min, s_min)
    np.testing.assert_array_equal(MODEL.u_max, u_max)


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match=r"s: expected shape \(\.\.\., 9\)"):
        MODEL.step(torch.zeros(8, dtype=F64), torch.zeros(4, dtype=F64))
    with pytest.raises(ValueError, match="u: expected shape"):
        MODEL.step(torch.zeros(9, dtype=F64), torch.zeros(3, dtype=F64))
    with pytest.raises(TypeError, match="s: expected a torch.Tensor"):
        MODEL.rotation(np.zeros(9))
    with pytest.raises(ValueError, match="c_parts"):
        MODEL.part_centers(torch.zeros(9, dtype=F64), torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="share leading dims"):
        MODEL.linearize(torch.zeros(4, 9, dtype=F64), torch.zeros(3, 4, dtype=F64))
    with pytest.raises(ValueError, match="tau_att_s"):
        QuadrotorModel(tau_att_s=0.0)
    with pytest.raises(ValueError, match="substeps"):
        QuadrotorModel(substeps=0)
    with pytest.raises(ValueError, match="max_tilt_rad"):
        QuadrotorLimits(max_tilt_rad=float("nan"))
    with pytest.raises(ValueError, match="thrust_acc_min"):
        QuadrotorLimits(thrust_acc_min_mps2=30.0, thrust_acc_max_mps2=20.0)


def test_casadi_twin_equals_torch_model():
    pytest.importorskip("casadi")
    from flightstack.models.quadrotor_casadi import casadi_functions

    for model in (MODEL, QuadrotorModel(substeps=2, drag_per_s=0.3, tau_att_s=0.2)):
        fns = casadi_functions(model)
        s, u = _random_su(6, seed=10)
        for b in range(6):
            sn = np.asarray(fns["step"](s[b].numpy(), u[b].numpy())).ravel()
            np.testing.assert_allclose(sn, model.step(s[b], u[b]).numpy(), atol=1e-13)
            fc = np.asarray(fns["dynamics"](s[b].numpy(), u[b].numpy())).ravel()
            np.testing.assert_allclose(fc, model.continuous_dynamics(s[b], u[b]).numpy(), atol=1e-13)
            np.testing.assert_allclose(
                np.asarray(fns["rotation"](s[b].numpy())), model.rotation(s[b]).numpy(), atol=1e-14
            )

"""StateInputQP (piqp) against independent solves: condensed dense KKT (numpy) and cvxpy + clarabel."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest
import torch

from flightstack.models import QuadrotorModel
from flightstack.solvers.state_qp import StateInputQP, StateQPError, tracking_cost

MODEL = QuadrotorModel()
T = 12
Q_S = np.array([10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 0.5, 0.5, 1.0])
Q_U = np.array([1.0, 1.0, 0.5, 0.2])
Q_T = 3.0 * Q_S
R_DU = np.array([2.0, 2.0, 1.0, 0.5])
UH = MODEL.hover_input().numpy()


def _problem(seed: int, speed: float = 2.0, yaw: float = 0.3):
    """A linearisation about a perturbed hover trajectory and a reference moving north-east."""
    rng = np.random.default_rng(seed)
    s0 = MODEL.hover_state((0.0, 0.0, 1.5), yaw_rad=yaw).numpy()
    s0[3:6] = rng.normal(0, 0.3, 3)
    s0[6:8] = rng.normal(0, 0.05, 2)
    s_bar = np.tile(s0, (T, 1)) + rng.normal(0, 0.02, (T, 9))
    u_bar = np.tile(UH, (T, 1)) + rng.normal(0, 0.02, (T, 4))
    A, B, c = (x.numpy() for x in MODEL.linearize(torch.as_tensor(s_bar), torch.as_tensor(u_bar)))
    ref = np.tile(s0, (T + 1, 1))
    ref[:, 3:6] = 0.0
    ref[:, 6:8] = 0.0
    k = np.arange(T + 1) * MODEL.dt_s
    ref[:, 0] = 0.6 * speed * k
    ref[:, 1] = 0.8 * speed * k
    ref[:, 3] = 0.6 * speed
    ref[:, 4] = 0.8 * speed
    ref[:, 8] = yaw + 0.2 * k
    return s0, A, B, c, ref


def _psd(rng, scale: float) -> np.ndarray:
    L = rng.normal(0, 1, (T, 9, 3))
    return scale * L @ np.swapaxes(L, 1, 2)


def _condensed_solve(s0, A, B, c, ref, Qs, Qu, Qt, uh, H=None, g=None, R_du=None, u_prev=None):
    """Independent unconstrained solve: states as an affine map of the stacked inputs, normal equations."""
    n_u = T * 4
    Sx = np.zeros((T + 1, 9, n_u))
    Sc = np.zeros((T + 1, 9))
    Sc[0] = s0
    for t in range(T):
        Sx[t + 1] = A[t] @ Sx[t]
        Sx[t + 1][:, 4 * t : 4 * t + 4] += B[t]
        Sc[t + 1] = A[t] @ Sc[t] + c[t]
    Hq = np.zeros((n_u, n_u))
    gq = np.zeros(n_u)
    for t in range(1, T + 1):
        W = np.diag(Qt if t == T else Qs)
        M = 2 * W + (0 if H is None else H[t - 1])
        lin = -2 * W @ ref[t] + (0 if g is None else g[t - 1])
        Hq += Sx[t].T @ M @ Sx[t]
        gq += Sx[t].T @ (M @ Sc[t] + lin)
    Hq += np.kron(np.eye(T), 2 * np.diag(Qu))
    gq += np.tile(-2 * Qu * uh, T)
    if R_du is not None:
        D = np.zeros(((T - 1) * 4, n_u))
        for t in range(1, T):
            D[4 * (t - 1) : 4 * t, 4 * t : 4 * t + 4] = np.eye(4)
            D[4 * (t - 1) : 4 * t, 4 * (t - 1) : 4 * t] = -np.eye(4)
        Rb = np.kron(np.eye(T - 1), 2 * np.diag(R_du))
        Hq += D.T @ Rb @ D
        if u_prev is not None:
            Hq[:4, :4] += 2 * np.diag(R_du)
            gq[:4] += -2 * R_du * u_prev
    U = np.linalg.solve(Hq, -gq)
    S = np.einsum("tan,n->ta", Sx, U) + Sc
    return S, U.reshape(T, 4)


def _cvxpy_solve(s0, A, B, c, ref, Qs, Qu, Qt, uh, bounds, H=None, g=None, R_du=None, u_prev=None):
    s = cp.Variable((T + 1, 9))
    u = cp.Variable((T, 4))
    cons = [s[0] == s0]
    cost = 0
    for t in range(T):
        cons.append(s[t + 1] == A[t] @ s[t] + B[t] @ u[t] + c[t])
        W = Qt if t == T - 1 else Qs
        cost += cp.sum(cp.multiply(W, cp.square(s[t + 1] - ref[t + 1])))
        cost += cp.sum(cp.multiply(Qu, cp.square(u[t] - uh)))
        if H is not None:
            cost += 0.5 * cp.quad_form(s[t + 1], cp.psd_wrap(H[t])) + g[t] @ s[t + 1]
        if R_du is not None and t > 0:
            cost += cp.sum(cp.multiply(R_du, cp.square(u[t] - u[t - 1])))
    if R_du is not None and u_prev is not None:
        cost += cp.sum(cp.multiply(R_du, cp.square(u[0] - u_prev)))
    if bounds:
        s_min, s_max = MODEL.state_bounds()
        u_min, u_max = MODEL.input_bounds()
        fin = np.isfinite(s_max)
        cons += [s[1:, fin] <= s_max[fin], s[1:, fin] >= s_min[fin], u <= u_max, u >= u_min]
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(
        solver=cp.CLARABEL, canon_backend=cp.SCIPY_CANON_BACKEND, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10
    )
    assert prob.status == cp.OPTIMAL
    return s.value, u.value, prob.value


def _qp(bounds: bool, R_du=None) -> StateInputQP:
    kw = {}
    if bounds:
        s_min, s_max = MODEL.state_bounds()
        u_min, u_max = MODEL.input_bounds()
        kw = dict(s_min=s_min, s_max=s_max, u_min=u_min, u_max=u_max)
    return StateInputQP(T, Q_s=Q_S, Q_u=Q_U, Q_terminal=Q_T, u_hover=UH, R_du=R_du, **kw)


@pytest.mark.parametrize("with_extra", [False, True])
@pytest.mark.parametrize("with_rate", [False, True])
def test_unbounded_matches_condensed_kkt(with_extra, with_rate):
    rng = np.random.default_rng(11)
    s0, A, B, c, ref = _problem(seed=1)
    H = _psd(rng, 0.5) if with_extra else None
    g = rng.normal(0, 1, (T, 9)) if with_extra else None
    R_du = R_DU if with_rate else None
    u_prev = UH + 0.1 if with_rate else None
    qp = _qp(bounds=False, R_du=R_du)
    res = qp.solve(s0, A, B, c, ref, H_extra=H, g_extra=g, u_prev=u_prev)
    assert res.solved, res.status
    S, U = _condensed_solve(s0, A, B, c, ref, Q_S, Q_U, Q_T, UH, H, g, R_du, u_prev)
    np.testing.assert_allclose(res.states, S, atol=1e-6)
    np.testing.assert_allclose(res.inputs, U, atol=1e-6)
    assert res.states.shape == (T + 1, 9) and res.inputs.shape == (T, 4)
    np.testing.assert_array_equal(res.states[0], s0)
    # objective = tracking cost + extra terms
    extra = 0.0
    if with_extra:
        extra = sum(0.5 * S[t + 1] @ H[t] @ S[t + 1] + g[t] @ S[t + 1] for t in range(T))
    track = tracking_cost(S, U, ref, Q_S, Q_U, Q_T, UH, R_du, u_prev)
    assert res.tracking_cost == pytest.approx(track, rel=1e-7, abs=1e-7)
    assert res.objective == pytest.approx(track + extra, rel=1e-7, abs=1e-7)


def test_bounded_matches_clarabel_and_kkt():
    s0, A, B, c, ref = _problem(seed=2, speed=12.0)  # demands more than the limits allow
    rng = np.random.default_rng(3)
    H, g = _psd(rng, 0.2), rng.normal(0, 0.5, (T, 9))
    u_prev = UH.copy()
    qp = _qp(bounds=True, R_du=R_DU)
    res = qp.solve(s0, A, B, c, ref, H_extra=H, g_extra=g, u_prev=u_prev)
    assert res.solved, res.status
    S, U, val = _cvxpy_solve(s0, A, B, c, ref, Q_S, Q_U, Q_T, UH, True, H, g, R_DU, u_prev)
    np.testing.assert_allclose(res.states, S, atol=1e-5)
    np.testing.assert_allclose(res.inputs, U, atol=1e-5)
    assert res.objective == pytest.approx(val, rel=1e-6)

    d = qp.qp_data()
    z = np.concatenate([res.states[1:].ravel(), res.inputs.ravel()])
    P = d["P"] + d["P"].T - np.diag(d["P"].diagonal())
    # bounds respected, and some are active (the reference is too fast)
    tol = 1e-7
    assert np.all(z >= d["x_l"] - tol) and np.all(z <= d["x_u"] + tol)
    active = np.isclose(z, d["x_u"], atol=1e-6) | np.isclose(z, d["x_l"], atol=1e-6)
    assert active.sum() >= 3
    # KKT certificate (piqp sign convention): P z + c + A^T y - z_l + z_u = 0, A z = b, complementarity
    zl, zu = res.bound_duals_lower, res.bound_duals_upper
    stat = P @ z + d["c"] + d["A"].T @ res.eq_duals.ravel() - zl + zu
    assert np.max(np.abs(stat)) < 1e-6
    assert np.max(np.abs(d["A"] @ z - d["b"])) < 1e-8
    assert zl.min() >= -1e-9 and zu.min() >= -1e-9
    fl, fu = np.isfinite(d["x_l"]), np.isfinite(d["x_u"])
    assert np.max(np.abs(zl[fl] * (z[fl] - d["x_l"][fl]))) < 1e-6
    assert np.max(np.abs(zu[fu] * (d["x_u"][fu] - z[fu]))) < 1e-6
    assert np.all(zl[~fl] == 0) and np.all(zu[~fu] == 0)


def test_update_path_equals_fresh_setup():
    rng = np.random.default_rng(5)
    qp = _qp(bounds=True, R_du=R_DU)
    for seed in range(4):
        s0, A, B, c, ref = _problem(seed=10 + seed, speed=3.0 + 3 * seed)
        H = _psd(rng, 0.3) if seed % 2 else None
        g = rng.normal(0, 0.5, (T, 9)) if seed % 2 else None
        u_prev = None if seed == 2 else UH + 0.05
        a = qp.solve(s0, A, B, c, ref, H_extra=H, g_extra=g, u_prev=u_prev)
        b = _qp(bounds=True, R_du=R_DU).solve(s0, A, B, c, ref, H_extra=H, g_extra=g, u_prev=u_prev)
        assert a.solved and b.solved
        np.testing.assert_allclose(a.states, b.states, atol=1e-7)
        np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-7)
        assert a.objective == pytest.approx(b.objective, rel=1e-8, abs=1e-8)
    assert qp.n_setups == 1 and qp.n_updates == 3


def test_h_extra_pulls_toward_a_point():
    """A strong penalty w/2 ||p_t - target||^2 at one step drags that step's position onto the target."""
    s0, A, B, c, ref = _problem(seed=6, speed=1.0)
    qp = _qp(bounds=True)
    free = qp.solve(s0, A, B, c, ref)
    t_pull, target = 8, np.array([0.5, -0.4, 1.8])
    errs = [np.linalg.norm(free.states[t_pull, :3] - target)]
    for w in (1e1, 1e3, 1e5, 1e6):
        H = np.zeros((T, 9, 9))
        g = np.zeros((T, 9))
        H[t_pull - 1, :3, :3] = w * np.eye(3)
        g[t_pull - 1, :3] = -w * target
        res = qp.solve(s0, A, B, c, ref, H_extra=H, g_extra=g)
        assert res.solved
        errs.append(np.linalg.norm(res.states[t_pull, :3] - target))
    assert all(b < a for a, b in zip(errs, errs[1:], strict=False)), errs  # monotone pull
    assert errs[0] > 0.5 and errs[-1] < 1e-3  # the error shrinks like 1/w
    H[t_pull - 1, :3, :3] = 1e3 * np.eye(3)  # moderate weight: compare with clarabel
    g[t_pull - 1, :3] = -1e3 * target
    res = qp.solve(s0, A, B, c, ref, H_extra=H, g_extra=g)
    S, U, _ = _cvxpy_solve(s0, A, B, c, ref, Q_S, Q_U, Q_T, UH, True, H, g)
    np.testing.assert_allclose(res.states, S, atol=1e-5)
    np.testing.assert_allclose(res.inputs, U, atol=1e-5)


def test_torch_inputs_and_plan_dynamics_consistent():
    s0, A, B, c, ref = _problem(seed=7)
    qp = _qp(bounds=True)
    res = qp.solve(torch.as_tensor(s0), torch.as_tensor(A), torch.as_tensor(B), torch.as_tensor(c), ref)
    assert res.solved and res.iterations > 0 and res.solve_time_s > 0
    pred = np.einsum("tab,tb->ta", A, res.states[:-1]) + np.einsum("tab,tb->ta", B, res.inputs) + c
    np.testing.assert_allclose(res.states[1:], pred, atol=1e-8)


def test_infeasible_reports_status():
    s0, A, B, c, ref = _problem(seed=8)
    s0[3] = 25.0  # far above the 6 m/s limit: unreachable in one step
    res = _qp(bounds=True).solve(s0, A, B, c, ref)
    assert not res.solved
    assert res.status in ("primal_infeasible", "max_iter_reached", "numerics")


def test_bad_data_raises_clear_errors():
    s0, A, B, c, ref = _problem(seed=9)
    qp = _qp(bounds=True)
    with pytest.raises(StateQPError, match=r"A: expected shape \(12, 9, 9\)"):
        qp.solve(s0, A[:-1], B, c, ref)
    bad = c.copy()
    bad[3, 2] = math.nan
    with pytest.raises(StateQPError, match=r"c: non-finite entry at index \[3, 2\]"):
        qp.solve(s0, A, B, bad, ref)
    with pytest.raises(StateQPError, match="s_ref"):
        qp.solve(s0, A, B, c, ref[:-1])
    with pytest.raises(StateQPError, match="Q_s"):
        StateInputQP(T, Q_s=-Q_S, Q_u=Q_U)
    with pytest.raises(StateQPError, match="u_min/u_max"):
        StateInputQP(T, Q_s=Q_S, Q_u=Q_U, u_min=np.ones(4), u_max=np.zeros(4))
    with pytest.raises(StateQPError, match="T:"):
        StateInputQP(0, Q_s=Q_S, Q_u=Q_U)
    # the solver still works after rejected data
    assert qp.solve(s0, A, B, c, ref).solved

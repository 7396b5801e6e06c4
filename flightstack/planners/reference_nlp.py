"""Reference NLP of the full MPC problem (paper eq. MPC_opt_origin), solved with casadi + IPOPT.

This is the slow, exact baseline the ADMM planner is compared against: the nonlinear RK4 quadrotor model
(:mod:`flightstack.models.quadrotor_casadi`, equal to the torch model), the tracking cost of
:func:`flightstack.solvers.state_qp.tracking_cost`, the same box bounds, and the scale-based collision
constraints for every robot part i, obstacle j and step t = 1..T (t = 0 too with ``include_t0``)::

    lambda_ijt >= 0, mu_ijt >= 0, gamma_ijt >= 0,  b_i^T lambda_ijt = 1,
    T_ijt = 1 + (d_j - C_j rho_it)^T mu_ijt + gamma_ijt = 0,
    R_ijt = A_i^T lambda_ijt + R_t^T C_j^T mu_ijt = 0,          rho_it = p_t + R_t c_i,

with robot parts ``A_i x <= b_i`` relative to their scale centres ``c_i`` (body frame, ``b_i > 0``). Any feasible
point certifies ``alpha*_ijt >= -(d_j - C_j rho_it)^T mu_ijt = 1 + gamma_ijt >= 1`` (LP weak duality).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scipy.optimize import linprog

from flightstack.models.quadrotor import QuadrotorModel
from flightstack.solvers.state_qp import tracking_cost

if TYPE_CHECKING:
    from flightstack.geometry import Polytope

__all__ = ["ReferenceNLPError", "dual_certificates", "solve_reference_nlp", "solve_reference_nlp_polytopes"]

logger = logging.getLogger(__name__)


class ReferenceNLPError(ValueError):
    """Bad data handed to :func:`solve_reference_nlp`."""


def _arr(name: str, x: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    a = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    if a.ndim != len(shape) or any(s is not None and a.shape[k] != s for k, s in enumerate(shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ReferenceNLPError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ReferenceNLPError(f"{name}: contains non-finite entries")
    return a


def _obstacles(obs_C: Any, obs_d: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    if isinstance(obs_C, np.ndarray | torch.Tensor) and np.ndim(obs_C) == 3:
        obs_C = list(obs_C)
        obs_d = list(obs_d)
    if len(obs_C) != len(obs_d):
        raise ReferenceNLPError(f"obs_C/obs_d: {len(obs_C)} matrices but {len(obs_d)} offset vectors")
    out = []
    for j, (C, d) in enumerate(zip(obs_C, obs_d, strict=True)):
        C = _arr(f"obs_C[{j}]", C, (None, 3))
        d = _arr(f"obs_d[{j}]", d, (C.shape[0],))
        out.append((C, d))
    return out


def _dual_lp(A: np.ndarray, b: np.ndarray, C: np.ndarray, d: np.ndarray, R: np.ndarray, rho: np.ndarray):
    """Exact dual of the scale LP: ``max -(d - C rho)^T mu`` s.t. ``b^T lam = 1``, ``A^T lam + R^T C^T mu = 0``."""
    nr, no = A.shape[0], C.shape[0]
    cost = np.concatenate([np.zeros(nr), d - C @ rho])
    A_eq = np.zeros((4, nr + no))
    A_eq[0, :nr] = b
    A_eq[1:, :nr] = A.T
    A_eq[1:, nr:] = R.T @ C.T
    b_eq = np.array([1.0, 0.0, 0.0, 0.0])
    res = linprog(cost, A_eq=A_eq, b_eq=b_eq, bounds=(0, None), method="highs")
    if res.status != 0:
        return None
    return res.x[:nr], res.x[nr:], -float(res.fun)


def dual_certificates(
    model: QuadrotorModel,
    states: np.ndarray,
    parts_A: np.ndarray,
    parts_b_rel: np.ndarray,
    parts_center: np.ndarray,
    obs_C: Any,
    obs_d: Any,
    lam: np.ndarray,
    mu: list[np.ndarray] | np.ndarray,
    gamma: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Check dual collision certificates for ``states (K, 9)``.

    ``lam (N, M, K, nr)``, ``mu`` a list over j of ``(N, K, no_j)`` arrays (or an array ``(N, M, K, no)``).
    Returns ``alpha_lb (N, M, K)`` = ``-(d_j - C_j rho)^T mu`` (a lower bound on alpha* where the certificate is dual
    feasible), ``eq_res (N, M, K)`` = ``|b^T lam - 1|``, ``rot_res (N, M, K)`` = ``||A^T lam + R^T C^T mu||_inf``,
    ``min_y (N, M, K)`` = the most negative entry of ``(lam, mu)``.
    """
    S = np.asarray(states, float)
    obstacles = _obstacles(obs_C, obs_d)
    with torch.no_grad():
        st = torch.as_tensor(S)
        R = model.rotation(st).numpy()
        rho = model.part_centers(st, torch.as_tensor(np.asarray(parts_center, float))).numpy()  # (K, N, 3)
    N, M, K = parts_A.shape[0], len(obstacles), S.shape[0]
    out = {k: np.zeros((N, M, K)) for k in ("alpha_lb", "eq_res", "rot_res", "min_y")}
    for i in range(N):
        for j, (C, d) in enumerate(obstacles):
            mu_ij = mu[j][i] if isinstance(mu, list) else mu[i, j]
            for t in range(K):
                la, m_ = lam[i, j, t], mu_ij[t]
                out["alpha_lb"][i, j, t] = -(d - C @ rho[t, i]) @ m_
                out["eq_res"][i, j, t] = abs(parts_b_rel[i] @ la - 1.0)
                out["rot_res"][i, j, t] = np.max(np.abs(parts_A[i].T @ la + R[t].T @ C.T @ m_))
                out["min_y"][i, j, t] = min(la.min(), m_.min())
    return out


def solve_reference_nlp(
    model: QuadrotorModel,
    s0: Any,
    s_ref: Any,
    parts_A: Any,
    parts_b_rel: Any,
    parts_center: Any,
    obs_C: Any,
    obs_d: Any,
    Q_s: Any,
    Q_u: Any,
    *,
    Q_terminal: Any = None,
    u_hover: Any = None,
    R_du: Any = None,
    u_prev: Any = None,
    init_states: Any = None,
    init_inputs: Any = None,
    init_duals: dict[str, Any] | None = None,
    state_bounds: bool = True,
    include_t0: bool = False,
    max_iter: int = 500,
    tol: float = 1e-8,
    print_level: int = 0,
) -> dict[str, Any]:
    """Solve the full MPC NLP with IPOPT.

    Args:
        model: the prediction model (dynamics, ``dt_s``, bounds).
        s0: (9,) current state; s_ref: (T+1, 9) reference (row 0 unused); T = ``len(s_ref) - 1``.
        parts_A: (N, nr, 3), parts_b_rel: (N, nr) (> 0), parts_center: (N, 3) robot parts in the body frame,
            relative to their scale centres (``geometry.stack_polytopes`` of the parts, with ``b_rel``).
        obs_C, obs_d: obstacles in the world, a list of (no_j, 3) / (no_j,) arrays or arrays (M, no, 3) / (M, no).
        Q_s (9,), Q_u (4,), Q_terminal (9,), u_hover (4,) (default ``model.hover_input()``), R_du (4,), u_prev (4,):
            the cost of :class:`~flightstack.solvers.state_qp.StateInputQP`.
        init_states (T+1, 9) / init_inputs (T, 4): initial guess (default: roll out ``init_inputs`` (default hover)
            from ``s0``; when only states are given the inputs default to hover).
        init_duals: optional ``{"lam": (N, M, K, nr), "mu": list over j of (N, K, no_j), "gamma": (N, M, K)}`` with
            K the constrained steps; default: the exact dual LP at the initial-guess states.
        state_bounds: impose ``model.state_bounds()`` on s_1..s_T (input bounds are always imposed).
        include_t0: also constrain step 0 (fixed ``s0``; infeasible if ``s0`` itself collides).
        max_iter, tol, print_level: IPOPT options.

    Returns:
        dict with ``states (T+1, 9)``, ``inputs (T, 4)``, ``cost`` (tracking cost), ``status`` (IPOPT
        return_status string), ``success`` (bool), ``solve_time_s`` (IPOPT wall time), ``build_time_s``,
        ``iterations``, ``lam (N, M, K, nr_i)``, ``mu`` (list over j of (N, K, no_j)), ``gamma (N, M, K)`` with K
        the constrained steps (T, or T+1 with ``include_t0``; index k is state ``k + 1`` or ``k``),
        ``constrained_steps`` (indices into ``states``) and ``max_dynamics_residual``.
    """
    import casadi as ca

    from flightstack.models.quadrotor_casadi import casadi_functions

    s_ref = _arr("s_ref", s_ref, (None, 9))
    T = s_ref.shape[0] - 1
    if T < 1:
        raise ReferenceNLPError(f"s_ref: expected at least 2 rows (T >= 1), got {s_ref.shape[0]}")
    s0 = _arr("s0", s0, (9,))
    A_p = _arr("parts_A", parts_A, (None, None, 3))
    N, nr = A_p.shape[:2]
    b_p = _arr("parts_b_rel", parts_b_rel, (N, nr))
    if np.any(b_p <= 0):
        raise ReferenceNLPError(f"parts_b_rel: min {b_p.min()}, expected > 0 (centres strictly inside the parts)")
    c_p = _arr("parts_center", parts_center, (N, 3))
    obstacles = _obstacles(obs_C, obs_d)
    M = len(obstacles)
    Qs = _arr("Q_s", Q_s, (9,))
    Qu = _arr("Q_u", Q_u, (4,))
    Qt = Qs if Q_terminal is None else _arr("Q_terminal", Q_terminal, (9,))
    uh = model.hover_input().numpy() if u_hover is None else _arr("u_hover", u_hover, (4,))
    Rdu = None if R_du is None else _arr("R_du", R_du, (4,))
    up = None if u_prev is None else _arr("u_prev", u_prev, (4,))

    # initial guess
    U0 = np.tile(uh, (T, 1)) if init_inputs is None else _arr("init_inputs", init_inputs, (T, 4))
    if init_states is None:
        with torch.no_grad():
            S0 = model.rollout(torch.as_tensor(s0), torch.as_tensor(U0)).numpy()
    else:
        S0 = _arr("init_states", init_states, (T + 1, 9)).copy()
        S0[0] = s0
    steps = list(range(0 if include_t0 else 1, T + 1))
    K = len(steps)

    t_build = time.perf_counter()
    fns = casadi_functions(model)
    F, Rf = fns["step"], fns["rotation"]
    opti = ca.Opti()
    S = opti.variable(9, T)  # s_1..s_T
    U = opti.variable(4, T)

    def state(t: int):
        return ca.DM(s0) if t == 0 else S[:, t - 1]

    cost = 0
    for t in range(T):
        ds = state(t + 1) - s_ref[t + 1]
        W = Qt if t == T - 1 else Qs
        cost += ca.sumsqr(ca.sqrt(ca.DM(W)) * ds)
        cost += ca.sumsqr(ca.sqrt(ca.DM(Qu)) * (U[:, t] - uh))
        if Rdu is not None:
            if t > 0:
                cost += ca.sumsqr(ca.sqrt(ca.DM(Rdu)) * (U[:, t] - U[:, t - 1]))
            elif up is not None:
                cost += ca.sumsqr(ca.sqrt(ca.DM(Rdu)) * (U[:, 0] - up))
        opti.subject_to(state(t + 1) == F(state(t), U[:, t]))
    opti.minimize(cost)
    u_min, u_max = model.input_bounds()
    for k in range(4):
        opti.subject_to(opti.bounded(u_min[k], U[k, :], u_max[k]))
    if state_bounds:
        s_min, s_max = model.state_bounds()
        for k in range(9):
            if np.isfinite(s_min[k]) or np.isfinite(s_max[k]):
                opti.subject_to(opti.bounded(s_min[k], S[k, :], s_max[k]))

    # collision constraints
    with torch.no_grad():
        st0 = torch.as_tensor(S0)
        R0 = model.rotation(st0).numpy()
        rho0 = model.part_centers(st0, torch.as_tensor(c_p)).numpy()
    lam_v = [[opti.variable(nr, K) for _ in range(M)] for _ in range(N)]
    mu_v = [[opti.variable(obstacles[j][0].shape[0], K) for j in range(M)] for _ in range(N)]
    gam_v = [[opti.variable(1, K) for _ in range(M)] for _ in range(N)]
    n_lp_fail = 0
    for k, t in enumerate(steps):
        s_t = state(t)
        R_t = Rf(s_t)
        for i in range(N):
            rho = s_t[0:3] + R_t @ ca.DM(c_p[i])
            for j, (C, d) in enumerate(obstacles):
                lam, mu, gam = lam_v[i][j][:, k], mu_v[i][j][:, k], gam_v[i][j][0, k]
                opti.subject_to(lam >= 0)
                opti.subject_to(mu >= 0)
                opti.subject_to(gam >= 0)
                opti.subject_to(ca.dot(ca.DM(b_p[i]), lam) == 1)
                opti.subject_to(1 + ca.dot(ca.DM(d) - ca.DM(C) @ rho, mu) + gam == 0)
                opti.subject_to(ca.DM(A_p[i]).T @ lam + R_t.T @ (ca.DM(C).T @ mu) == 0)
                # initial guess for the duals
                if init_duals is not None:
                    la0 = np.asarray(init_duals["lam"])[i, j, k]
                    mu0 = np.asarray(init_duals["mu"][j])[i, k]
                    g0 = float(np.asarray(init_duals["gamma"])[i, j, k])
                else:
                    sol = _dual_lp(A_p[i], b_p[i], C, d, R0[t], rho0[t, i])
                    if sol is None:
                        n_lp_fail += 1
                        la0, mu0, g0 = np.full(nr, 1.0 / b_p[i].sum()), np.zeros(C.shape[0]), 0.0
                    else:
                        la0, mu0, a0 = sol
                        g0 = max(a0 - 1.0, 0.0)
                opti.set_initial(lam, la0)
                opti.set_initial(mu, mu0)
                opti.set_initial(gam, g0)
    if n_lp_fail:
        logger.warning("reference NLP: %d dual-LP initial guesses failed; used a neutral guess", n_lp_fail)
    opti.set_initial(S, S0[1:].T)
    opti.set_initial(U, U0.T)
    opti.solver(
        "ipopt",
        {"expand": True, "print_time": False},
        {"print_level": int(print_level), "max_iter": int(max_iter), "tol": float(tol), "sb": "yes"},
    )
    build_time = time.perf_counter() - t_build

    t0 = time.perf_counter()
    try:
        sol = opti.solve()
        val = sol.value
    except RuntimeError as exc:  # IPOPT did not converge: report the last iterate honestly
        logger.info("reference NLP: IPOPT did not converge (%s)", exc)
        val = opti.debug.value
    solve_time = time.perf_counter() - t0
    stats = opti.stats()
    status = str(stats.get("return_status", "unknown"))

    states = np.empty((T + 1, 9))
    states[0] = s0
    states[1:] = np.asarray(val(S)).reshape(9, T).T
    inputs = np.asarray(val(U)).reshape(4, T).T
    lam = np.zeros((N, M, K, nr))
    gamma = np.zeros((N, M, K))
    mu = [np.zeros((N, K, obstacles[j][0].shape[0])) for j in range(M)]
    for i in range(N):
        for j in range(M):
            lam[i, j] = np.asarray(val(lam_v[i][j])).reshape(nr, K).T
            mu[j][i] = np.asarray(val(mu_v[i][j])).reshape(-1, K).T
            gamma[i, j] = np.asarray(val(gam_v[i][j])).reshape(K)
    with torch.no_grad():
        pred = model.step(torch.as_tensor(states[:-1]), torch.as_tensor(inputs)).numpy()
    dyn_res = float(np.max(np.abs(pred - states[1:])))
    return {
        "states": states,
        "inputs": inputs,
        "cost": tracking_cost(states, inputs, s_ref, Qs, Qu, Qt, uh, Rdu, up),
        "status": status,
        "success": bool(stats.get("success", False)),
        "solve_time_s": solve_time,
        "build_time_s": build_time,
        "iterations": int(stats.get("iter_count", -1)),
        "lam": lam,
        "mu": mu,
        "gamma": gamma,
        "constrained_steps": np.array(steps),
        "max_dynamics_residual": dyn_res,
    }


def solve_reference_nlp_polytopes(
    model: QuadrotorModel,
    s0: Any,
    s_ref: Any,
    parts: Sequence[Polytope],
    obstacles: Sequence[Polytope],
    Q_s: Any,
    Q_u: Any,
    **kwargs: Any,
) -> dict[str, Any]:
    """:func:`solve_reference_nlp` with robot parts (body frame) and obstacles (world) given as Polytopes."""
    from flightstack.geometry.robot import stack_polytopes

    parts = [q.as_robot_part() for q in parts]
    A, b_rel, center = stack_polytopes(parts, relative=True)
    return solve_reference_nlp(
        model, s0, s_ref, A, b_rel, center, [o.A for o in obstacles], [o.b for o in obstacles], Q_s, Q_u, **kwargs
    )

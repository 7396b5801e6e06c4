"""RDA's primal step and residuals (:mod:`flightstack.planners.rda`; hanruihua/RDA_planner f53b868,
``rda_solver.py:313-387``).

The QP over ``x = (s_1..s_T, u_0..u_{T-1}, e (N M T), dis (T))``: the tracking cost and the linearised model of the
proposed planner's state step, plus for every (part i, obstacle j, step t) with the duals, ``z``, ``zeta``, ``xi``
fixed ``w_j rho1/2 e^2`` with ``e >= -(I0(p_t) - dis_t - z + zeta)`` (the accelerated ``neg()^2``, exact: ``I0`` is
linear in ``p``), ``w_j rho2/2 ||H(theta_t) + xi||^2`` (``R`` linearised about the iterate), and the adaptive
distance ``d_min_m <= dis_t <= d_max_m`` with the reward ``-distance_gain * dis_t`` (``rda_solver.py:1031, 940``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import piqp
import scipy.sparse as sp
import torch

__all__ = ["rda_residuals", "state_update"]


def rda_residuals(G, h, A, b, R, p, lam, mu, d_min):
    """``I (N, M, T)`` (without ``z``) and ``H (N, M, T, 3)`` of the module docstring (numpy).

    ``G (N, nr, 3)``, ``h (N, nr)`` parts (body), ``A (M, F, 3)``, ``b (M, F)`` obstacles, ``R (T, 3, 3)``,
    ``p (T, 3)``, ``lam (N, M, T, F)``, ``mu (N, M, T, nr)``, ``d_min``: the safety distance, a number or ``(T,)``.
    """
    gap = np.einsum("mfa,ta->mtf", A, p) - b[:, None, :]  # (M, T, F)
    Im = np.einsum("mtf,nmtf->nmt", gap, lam) - np.einsum("nr,nmtr->nmt", h, mu) - np.asarray(d_min, float)
    a = np.einsum("mfa,nmtf->nmta", A, lam)  # A^T lam (world)
    Hm = np.einsum("nrc,nmtr->nmtc", G, mu) + np.einsum("tab,nmta->nmtb", R, a)
    return Im, Hm


def state_update(
    opt: Any, it: Any, s0: np.ndarray, s_ref: np.ndarray, A: np.ndarray, b: np.ndarray
) -> tuple[bool, str]:
    """RDA's primal step for the optimizer ``opt`` (:class:`~flightstack.planners.rda.RDAOptimizer`) at its iterate
    ``it``: one sparse piqp QP over ``(s_1..s_T, u_0..u_{T-1}, e, dis)`` (module docstring); sets ``it.states``,
    ``it.inputs`` and ``it.dis``. Returns (ok, msg)."""
    cfg = opt.config
    T, ns, nu = opt.horizon, 9, 4
    N, M = it.lam.shape[0], it.lam.shape[1]
    Al, Bl, cl = opt.model.linearize_np(it.states[:-1], it.inputs)  # as the proposed planner's state step
    S_bar = it.states[1:]
    Hs = np.zeros((T, ns, ns))
    gs = np.zeros((T, ns))
    B = N * M * T
    w = np.ones(M) if it.weights is None else np.asarray(it.weights, float)
    if B:
        with torch.no_grad():
            st = torch.as_tensor(S_bar)
            R = opt.model.rotation(st).numpy()
            dR = opt.model.rotation_jacobian(st)[..., 6:9].numpy()  # (T, 3, 3, 3) dR[a,b]/dtheta_k
        a = np.einsum("mfa,nmtf->nmta", A, it.lam)  # (N, M, T, 3)
        Hm = np.einsum("nrc,nmtr->nmtc", opt._G, it.mu) + np.einsum("tab,nmta->nmtb", R, a)
        r0 = Hm + it.xi  # (N, M, T, 3)
        J = np.einsum("tabk,nmta->nmtbk", dR, a)  # d(R^T a)_b / dtheta_k  (N, M, T, 3, 3)
        th = S_bar[:, 6:9]
        JtJ = np.einsum("m,nmtbk,nmtbl->tkl", w, J, J)
        Jr = np.einsum("m,nmtbk,nmtb->tk", w, J, r0 - np.einsum("nmtbk,tk->nmtb", J, th))
        Hs[:, 6:9, 6:9] += opt.rho2 * JtJ
        gs[:, 6:9] += opt.rho2 * Jr
    # P (upper triangle) and q over (s, u, e (B), dis (T, with obstacles))
    W = np.tile(opt.Q_s, (T, 1))
    W[-1] = opt.Q_terminal
    nz = T * (ns + nu)
    nd = T if B else 0
    n = nz + B + nd
    e_w = opt.rho1 * np.broadcast_to(w[None, :, None], (N, M, T)).ravel()
    blocks = [sp.csc_matrix(np.triu(Hs[t] + np.diag(2.0 * W[t]))) for t in range(T)]
    extra = [sp.diags(e_w), sp.csc_matrix((nd, nd))] if B else []
    Pu = sp.block_diag(blocks + [sp.diags(np.tile(2.0 * opt.Q_u, T))] + extra, format="csc")
    q = np.concatenate(
        [
            (-2.0 * W * s_ref[1:] + gs).ravel(),
            np.tile(-2.0 * opt.Q_u * opt.u_hover, T),
            np.zeros(B),
            np.full(nd, -cfg.distance_gain),
        ]
    )
    # dynamics: s_{t+1} - A_t s_t - B_t u_t = c_t  (t = 0: A_0 s_0 moved to the right-hand side)
    rows, cols, vals = [], [], []
    for t in range(T):
        r = t * ns + np.arange(ns)
        rows.append(r)
        cols.append(t * ns + np.arange(ns))
        vals.append(np.ones(ns))
        if t > 0:
            ii, jj = np.meshgrid(r, (t - 1) * ns + np.arange(ns), indexing="ij")
            rows.append(ii.ravel())
            cols.append(jj.ravel())
            vals.append(-Al[t].ravel())
        ii, jj = np.meshgrid(r, T * ns + t * nu + np.arange(nu), indexing="ij")
        rows.append(ii.ravel())
        cols.append(jj.ravel())
        vals.append(-Bl[t].ravel())
    Aeq = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(T * ns, n))
    beq = cl.copy()
    beq[0] += Al[0] @ s0
    G = h_l = h_u = None
    if B:
        # e_b >= -(I_b + zeta_b), I_b = I0_b(p) - dis_t - z_b:  a_b^T p_t - dis_t + e_b >= -k_b,
        # k_b = I0_b - a_b^T p_bar_t - z_b + zeta_b  (I0: I without dis)
        I0, _ = rda_residuals(opt._G, opt._h, A, b, R, S_bar[:, 0:3], it.lam, it.mu, 0.0)
        kb = I0 - np.einsum("nmta,ta->nmt", a, S_bar[:, 0:3]) - it.z + it.zeta
        tt = np.broadcast_to(np.arange(T)[None, None, :], (N, M, T)).ravel()
        rb = np.arange(B)
        g_rows = np.concatenate([np.repeat(rb, 3), rb, rb])
        g_cols = np.concatenate([(tt[:, None] * ns + np.arange(3)[None, :]).ravel(), nz + rb, nz + B + tt])
        g_vals = np.concatenate([a.reshape(-1, 3).ravel(), np.ones(B), -np.ones(B)])
        G = sp.csc_matrix((g_vals, (g_rows, g_cols)), shape=(B, n))
        h_l = -kb.ravel()
        h_u = np.full(B, np.inf)
    s_lo = np.tile(opt.s_min, (T, 1))
    z_min = getattr(opt, "_z_min", None)
    if z_min is not None:  # the floor: a lower bound on the height per step
        s_lo[:, 2] = np.maximum(s_lo[:, 2], z_min)
    x_l = np.concatenate([s_lo.ravel(), np.tile(opt.u_min, T), np.zeros(B), np.full(nd, cfg.d_min_m)])
    x_u = np.concatenate([np.tile(opt.s_max, T), np.tile(opt.u_max, T), np.full(B, np.inf), np.full(nd, cfg.d_max_m)])
    solver = piqp.SparseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = cfg.qp_eps_abs
    solver.settings.eps_rel = cfg.qp_eps_rel
    solver.setup(sp.triu(Pu, format="csc"), q, Aeq, beq.ravel(), G, h_l, h_u, x_l, x_u)
    status = solver.solve()
    if status != piqp.PIQP_SOLVED:
        return False, f"piqp status {status}"
    x = np.asarray(solver.result.x, dtype=float)
    if not np.all(np.isfinite(x)):
        return False, "non-finite QP solution"
    it.states = np.vstack([s0, x[: T * ns].reshape(T, ns)])
    it.inputs = x[T * ns : nz].reshape(T, nu)
    if nd:
        it.dis = np.clip(x[nz + B :], cfg.d_min_m, cfg.d_max_m)
    return True, ""

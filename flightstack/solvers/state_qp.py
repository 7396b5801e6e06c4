"""The ADMM state/input update (paper eq. ADMM_state_updates, one SQP step) as one sparse QP solved by piqp.

Decision variables ``z = (s_1 .. s_T, u_0 .. u_{T-1})`` (``s_0`` is the fixed current state). With the affine
model ``s_{t+1} = A_t s_t + B_t u_t + c_t`` (from :meth:`QuadrotorModel.linearize`) the QP is::

    minimize   sum_{t=1}^{T}   ||s_t - s_ref_t||^2_{Q_s}        (Q_terminal at t = T)
             + sum_{t=0}^{T-1} ||u_t - u_hover||^2_{Q_u}
             + sum_{t=0}^{T-1} ||u_t - u_{t-1}||^2_{R_du}        (u_{-1} = u_prev; the t = 0 term only if given)
             + sum_{t=1}^{T}   1/2 s_t^T H_t s_t + g_t^T s_t     (H_extra, g_extra: the ADMM augmented-Lagrangian terms)
    s.t.       s_{t+1} = A_t s_t + B_t u_t + c_t,   t = 0 .. T-1
               s_min <= s_t <= s_max,  u_min <= u_t <= u_max     (hard box bounds; inf = unbounded)
               s_t >= s_lower_t                                  (optional per-call, per-step lower bounds: the floor)

The paper penalises ``||u_t||^2_{Q_u}``; for a quadrotor whose input holds the thrust acceleration that would pull
the thrust toward zero, so the input cost is measured from ``u_hover`` (default ``(0, 0, 0, g)``). The state cost at
``t = 0`` is a constant and is left out. ``||x||^2_Q = x^T diag(Q) x`` (no factor 1/2, as in the paper).

The sparsity pattern depends only on ``T`` (and whether ``R_du`` is used); the first solve calls
``piqp.SparseSolver.setup`` and every later one ``update`` with new values in the same pattern.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import piqp
import scipy.sparse as sp

__all__ = ["StateInputQP", "StateQPError", "StateQPResult", "tracking_cost"]

logger = logging.getLogger(__name__)

_STATUS_NAMES = {
    piqp.PIQP_SOLVED: "solved",
    piqp.PIQP_MAX_ITER_REACHED: "max_iter_reached",
    piqp.PIQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    piqp.PIQP_DUAL_INFEASIBLE: "dual_infeasible",
    piqp.PIQP_NUMERICS: "numerics",
    piqp.PIQP_UNSOLVED: "unsolved",
    piqp.PIQP_INVALID_SETTINGS: "invalid_settings",
}


class StateQPError(ValueError):
    """Bad data handed to :class:`StateInputQP` (the message names the field, value and expectation)."""


@dataclass
class StateQPResult:
    """Answer of :meth:`StateInputQP.solve`.

    Attributes:
        states: (T+1, 9) ``s_0 .. s_T`` (``s_0`` is the given current state).
        inputs: (T, 4) ``u_0 .. u_{T-1}``.
        status: piqp outcome as a string: ``solved``, ``max_iter_reached``, ``primal_infeasible``,
            ``dual_infeasible``, ``numerics``, ``unsolved``, ``invalid_settings``.
        iterations: interior-point iterations.
        solve_time_s: wall time of assembly + piqp setup/update + solve.
        objective: full QP objective including the constant terms and the ``H_extra``/``g_extra`` terms.
        tracking_cost: the tracking part only (state, input and input-rate terms; see :func:`tracking_cost`).
        eq_duals: (T, 9) multipliers of the dynamics rows (piqp sign convention).
        bound_duals_lower, bound_duals_upper: (n_z,) multipliers of the box bounds on ``z``.
    """

    states: np.ndarray
    inputs: np.ndarray
    status: str
    iterations: int
    solve_time_s: float
    objective: float
    tracking_cost: float
    eq_duals: np.ndarray
    bound_duals_lower: np.ndarray
    bound_duals_upper: np.ndarray

    @property
    def solved(self) -> bool:
        return self.status == "solved"


def _vec(name: str, x, n: int, allow_inf: bool = False) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n,):
        raise StateQPError(f"{name}: expected shape ({n},), got {a.shape}")
    bad = np.isnan(a) if allow_inf else ~np.isfinite(a)
    if bad.any():
        raise StateQPError(f"{name}: non-finite entries at {np.flatnonzero(bad).tolist()} ({a[bad].tolist()})")
    return a


def _arr(name: str, x, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    if a.shape != shape:
        raise StateQPError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        idx = np.argwhere(~np.isfinite(a))[0].tolist()
        raise StateQPError(f"{name}: non-finite entry at index {idx} ({a[tuple(idx)]})")
    return a


def tracking_cost(
    states: np.ndarray,
    inputs: np.ndarray,
    s_ref: np.ndarray,
    Q_s: np.ndarray,
    Q_u: np.ndarray,
    Q_terminal: np.ndarray | None = None,
    u_hover: np.ndarray | None = None,
    R_du: np.ndarray | None = None,
    u_prev: np.ndarray | None = None,
) -> float:
    """The tracking cost of the module docstring for ``states (T+1, 9)``, ``inputs (T, 4)``, ``s_ref (T+1, 9)``.

    ``u_hover`` defaults to zero here (pass ``model.hover_input()`` to match :class:`StateInputQP`'s default).
    """
    S = np.asarray(states, float)
    U = np.asarray(inputs, float)
    ref = np.asarray(s_ref, float)
    Qs = np.asarray(Q_s, float)
    Qt = Qs if Q_terminal is None else np.asarray(Q_terminal, float)
    Qu = np.asarray(Q_u, float)
    uh = np.zeros(U.shape[1]) if u_hover is None else np.asarray(u_hover, float)
    e = S[1:] - ref[1:]
    cost = float(np.sum(e[:-1] ** 2 * Qs) + np.sum(e[-1] ** 2 * Qt) + np.sum((U - uh) ** 2 * Qu))
    if R_du is not None:
        R = np.asarray(R_du, float)
        cost += float(np.sum(np.diff(U, axis=0) ** 2 * R))
        if u_prev is not None:
            cost += float(np.sum((U[0] - np.asarray(u_prev, float)) ** 2 * R))
    return cost


class StateInputQP:
    """The state/input QP of one ADMM iteration, set up once and updated in place (see the module docstring).

    Args:
        T: horizon (number of inputs).
        n_s, n_u: state and input sizes (9 and 4 for :class:`~flightstack.models.QuadrotorModel`).
        Q_s: (n_s,) diagonal state weights; Q_u: (n_u,) diagonal input weights (all >= 0).
        Q_terminal: (n_s,) weights at ``t = T`` (default ``Q_s``).
        s_min, s_max: (n_s,) state box (inf allowed); u_min, u_max: (n_u,) input box.
        u_hover: (n_u,) input the ``Q_u`` cost is measured from (default ``(0, 0, 0, 9.80665)`` when n_u == 4, else 0).
        R_du: (n_u,) optional input-rate weights.
        eps_abs, eps_rel, max_iter: piqp settings.
    """

    def __init__(
        self,
        T: int,
        n_s: int = 9,
        n_u: int = 4,
        *,
        Q_s,
        Q_u,
        Q_terminal=None,
        s_min=None,
        s_max=None,
        u_min=None,
        u_max=None,
        u_hover=None,
        R_du=None,
        eps_abs: float = 1e-8,
        eps_rel: float = 1e-9,
        max_iter: int = 200,
    ) -> None:
        if not (isinstance(T, int) and T >= 1):
            raise StateQPError(f"T: {T!r}, expected an int >= 1")
        self.T, self.n_s, self.n_u = T, int(n_s), int(n_u)
        ns, nu = self.n_s, self.n_u
        self.Q_s = _vec("Q_s", Q_s, ns)
        self.Q_u = _vec("Q_u", Q_u, nu)
        self.Q_terminal = self.Q_s.copy() if Q_terminal is None else _vec("Q_terminal", Q_terminal, ns)
        self.R_du = None if R_du is None else _vec("R_du", R_du, nu)
        for name, w in (("Q_s", self.Q_s), ("Q_u", self.Q_u), ("Q_terminal", self.Q_terminal), ("R_du", self.R_du)):
            if w is not None and np.any(w < 0):
                raise StateQPError(f"{name}: {w.tolist()}, expected all entries >= 0")
        inf = math.inf
        self.s_min = np.full(ns, -inf) if s_min is None else _vec("s_min", s_min, ns, allow_inf=True)
        self.s_max = np.full(ns, inf) if s_max is None else _vec("s_max", s_max, ns, allow_inf=True)
        self.u_min = np.full(nu, -inf) if u_min is None else _vec("u_min", u_min, nu, allow_inf=True)
        self.u_max = np.full(nu, inf) if u_max is None else _vec("u_max", u_max, nu, allow_inf=True)
        for lo_name, lo, hi in (("s_min/s_max", self.s_min, self.s_max), ("u_min/u_max", self.u_min, self.u_max)):
            if np.any(lo > hi):
                raise StateQPError(f"{lo_name}: lower {lo.tolist()} exceeds upper {hi.tolist()}")
        if u_hover is None:
            uh = np.zeros(nu)
            if nu == 4:
                uh[3] = 9.80665
            self.u_hover = uh
        else:
            self.u_hover = _vec("u_hover", u_hover, nu)
        self.eps_abs, self.eps_rel, self.max_iter = float(eps_abs), float(eps_rel), int(max_iter)

        self.n_z = T * (ns + nu)
        self._build_pattern()
        self.x_l = np.concatenate([np.tile(self.s_min, T), np.tile(self.u_min, T)])
        self.x_u = np.concatenate([np.tile(self.s_max, T), np.tile(self.u_max, T)])
        self._solver: piqp.SparseSolver | None = None
        self._solver_lower: piqp.SparseSolver | None = None  # the QP with solve()'s s_lower (when they are active)
        self._x_l_last = self.x_l
        self.bound_tol = 1e-6  # s_lower violated by more than this: re-solved with it
        self.n_lower_solves = 0
        self.n_setups = 0
        self.n_updates = 0

    # ------------------------------------------------------------------ structure
    def _su(self, t: int) -> int:  # offset of s_t, t = 1..T
        return (t - 1) * self.n_s

    def _uu(self, t: int) -> int:  # offset of u_t, t = 0..T-1
        return self.T * self.n_s + t * self.n_u

    @staticmethod
    def _csc_with_perm(rows, cols, shape) -> tuple[sp.csc_matrix, np.ndarray]:
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        tag = np.arange(1, rows.size + 1, dtype=np.float64)
        M = sp.coo_matrix((tag, (rows, cols)), shape=shape).tocsc()
        M.sort_indices()
        if M.nnz != rows.size:
            raise RuntimeError("StateInputQP: duplicate pattern entries")
        perm = M.data.astype(np.int64) - 1
        return M, perm

    def _build_pattern(self) -> None:
        T, ns, nu = self.T, self.n_s, self.n_u
        iu, ju = np.triu_indices(ns)
        self._triu = (iu, ju)
        rows, cols = [], []
        for t in range(1, T + 1):  # full upper 9x9 state blocks (Q diag + H_extra)
            o = self._su(t)
            rows.append(o + iu)
            cols.append(o + ju)
        dn = np.arange(nu)
        for t in range(T):  # input diagonals
            o = self._uu(t)
            rows.append(o + dn)
            cols.append(o + dn)
        if self.R_du is not None:
            for t in range(1, T):  # coupling (u_{t-1}, u_t), upper triangle
                rows.append(self._uu(t - 1) + dn)
                cols.append(self._uu(t) + dn)
        self._P, self._P_perm = self._csc_with_perm(np.concatenate(rows), np.concatenate(cols), (self.n_z, self.n_z))

        rows, cols = [], []
        dsn = np.arange(ns)
        for t in range(T):  # +I on s_{t+1}
            rows.append(t * ns + dsn)
            cols.append(self._su(t + 1) + dsn)
        ia, ja = np.meshgrid(np.arange(ns), np.arange(ns), indexing="ij")
        for t in range(1, T):  # -A_t on s_t
            rows.append(t * ns + ia.ravel())
            cols.append(self._su(t) + ja.ravel())
        ib, jb = np.meshgrid(np.arange(ns), np.arange(nu), indexing="ij")
        for t in range(T):  # -B_t on u_t
            rows.append(t * ns + ib.ravel())
            cols.append(self._uu(t) + jb.ravel())
        self._Aeq, self._Aeq_perm = self._csc_with_perm(np.concatenate(rows), np.concatenate(cols), (T * ns, self.n_z))

    # ------------------------------------------------------------------ data
    def _assemble(self, s0, A, B, c, s_ref, H_extra, g_extra, u_prev):
        T, ns = self.T, self.n_s
        iu, ju = self._triu
        H = np.zeros((T, ns, ns)) if H_extra is None else 0.5 * (H_extra + np.swapaxes(H_extra, 1, 2))
        W = np.tile(self.Q_s, (T, 1))
        W[-1] = self.Q_terminal
        Hb = H.copy()
        Hb[:, np.arange(ns), np.arange(ns)] += 2.0 * W
        p_vals = [Hb[:, iu, ju].ravel()]
        du = np.tile(2.0 * self.Q_u, (T, 1))
        if self.R_du is not None:
            cnt = np.full(T, 2.0)
            cnt[-1] = 1.0
            if u_prev is None:
                cnt[0] -= 1.0
            du = du + 2.0 * cnt[:, None] * self.R_du
        p_vals.append(du.ravel())
        if self.R_du is not None and T > 1:
            p_vals.append(np.tile(-2.0 * self.R_du, T - 1))
        pv = np.concatenate(p_vals)
        self._P.data[:] = pv[self._P_perm]

        q_s = -2.0 * W * s_ref[1:]
        if g_extra is not None:
            q_s = q_s + g_extra
        q_u = np.tile(-2.0 * self.Q_u * self.u_hover, (T, 1))
        const = float(np.sum(W * s_ref[1:] ** 2) + T * np.sum(self.Q_u * self.u_hover**2))
        if self.R_du is not None and u_prev is not None:
            q_u[0] += -2.0 * self.R_du * u_prev
            const += float(np.sum(self.R_du * u_prev**2))
        self._q = np.concatenate([q_s.ravel(), q_u.ravel()])
        self._const = const

        av = np.concatenate([np.ones(T * ns), -A[1:].ravel(), -B.ravel()])
        self._Aeq.data[:] = av[self._Aeq_perm]
        beq = c.copy()
        beq[0] += A[0] @ s0
        self._beq = beq.ravel()

    def solve(
        self,
        s0,
        A,
        B,
        c,
        s_ref,
        H_extra=None,
        g_extra=None,
        u_prev=None,
        s_lower=None,
    ) -> StateQPResult:
        """Solve the QP for ``s0 (n_s,)``, ``A (T, n_s, n_s)``, ``B (T, n_s, n_u)``, ``c (T, n_s)``,
        ``s_ref (T+1, n_s)`` (row 0 unused), optional ``H_extra (T, n_s, n_s)`` (PSD, on ``s_1..s_T``, symmetrised),
        ``g_extra (T, n_s)``, ``u_prev (n_u,)`` (the input applied before ``u_0``, for ``R_du``) and ``s_lower
        (T, n_s)``: lower bounds on ``s_1..s_T`` for this call only (-inf = none; combined with ``s_min`` by the
        maximum; e.g. the floor on the height), never above ``s_max``. The QP is solved without them first; only
        when its solution violates them (by more than ``bound_tol``) is it solved again with them (exact: a
        convex QP's optimum that satisfies the extra bounds is the optimum with them).

        numpy arrays or torch tensors (converted to float64 numpy). Raises :class:`StateQPError` on bad shapes or
        non-finite data; a failed solve is reported through ``status``, never raised.
        """
        t_start = time.perf_counter()
        T, ns, nu = self.T, self.n_s, self.n_u
        s0 = _arr("s0", s0, (ns,))
        A = _arr("A", A, (T, ns, ns))
        B = _arr("B", B, (T, ns, nu))
        c = _arr("c", c, (T, ns))
        s_ref = _arr("s_ref", s_ref, (T + 1, ns))
        H_extra = None if H_extra is None else _arr("H_extra", H_extra, (T, ns, ns))
        g_extra = None if g_extra is None else _arr("g_extra", g_extra, (T, ns))
        u_prev = None if u_prev is None else _arr("u_prev", u_prev, (nu,))
        lo = None
        if s_lower is not None:
            lo = np.asarray(s_lower, dtype=np.float64)
            if lo.shape != (T, ns) or np.isnan(lo).any() or np.isposinf(lo).any():
                raise StateQPError(f"s_lower: expected shape ({T}, {ns}) of numbers or -inf, got {lo.shape}")
            lo = np.maximum(lo.ravel(), self.x_l[: T * ns])
            if np.any(lo > self.x_u[: T * ns]):
                raise StateQPError("s_lower: a lower bound exceeds s_max")
        self._assemble(s0, A, B, c, s_ref, H_extra, g_extra, u_prev)
        status, res = self._solve_with(None)
        if lo is not None and status == piqp.PIQP_SOLVED and np.any(
                np.asarray(res.x)[: T * ns] < lo - self.bound_tol):
            # the per-call bounds are active: the same QP with them (a second piqp instance, so that the box-only
            # solver's numbers stay those of the problem without them whenever they are inactive)
            status, res = self._solve_with(np.concatenate([lo, self.x_l[T * ns :]]))
            self.n_lower_solves += 1
        z = np.array(res.x, dtype=np.float64)
        S = np.empty((T + 1, ns))
        S[0] = s0
        S[1:] = z[: T * ns].reshape(T, ns)
        U = z[T * ns : T * (ns + nu)].reshape(T, nu)
        obj = float(0.5 * z @ (self._P @ z + self._P.T @ z - self._P.diagonal() * z) + self._q @ z + self._const)
        name = _STATUS_NAMES.get(status, str(status))
        if name != "solved":
            logger.debug("state QP status %s after %d iterations", name, res.info.iter)
        track = tracking_cost(S, U, s_ref, self.Q_s, self.Q_u, self.Q_terminal, self.u_hover, self.R_du, u_prev)
        return StateQPResult(
            states=S,
            inputs=U,
            status=name,
            iterations=int(res.info.iter),
            solve_time_s=time.perf_counter() - t_start,
            objective=obj,
            tracking_cost=track,
            eq_duals=np.array(res.y, dtype=np.float64).reshape(T, ns),
            bound_duals_lower=np.array(res.z_bl, dtype=np.float64),
            bound_duals_upper=np.array(res.z_bu, dtype=np.float64),
        )

    def _solve_with(self, x_l: np.ndarray | None) -> tuple[Any, Any]:
        """Solve the assembled QP with the box bounds (``x_l`` None: the set-up solver, updated in place) or with the
        lower bounds ``x_l`` (a second solver). Returns (piqp status, result)."""
        bounded = x_l is not None
        x_lo = x_l if bounded else self.x_l
        solver = self._solver_lower if bounded else self._solver
        if solver is None:
            solver = piqp.SparseSolver()
            st = solver.settings
            st.verbose = False
            st.eps_abs = self.eps_abs
            st.eps_rel = self.eps_rel
            st.max_iter = self.max_iter
            solver.setup(self._P, self._q, self._Aeq, self._beq, None, None, None, x_lo, self.x_u)
            if bounded:
                self._solver_lower = solver
            else:
                self._solver = solver
                self.n_setups += 1
        elif bounded:
            solver.update(P=self._P, c=self._q, A=self._Aeq, b=self._beq, x_l=x_lo)
        else:
            solver.update(P=self._P, c=self._q, A=self._Aeq, b=self._beq)
            self.n_updates += 1
        self._x_l_last = x_lo
        return solver.solve(), solver.result

    def qp_data(self) -> dict[str, Any]:
        """The last assembled QP in piqp form (``P`` upper triangle, ``c``, ``A``, ``b``, ``x_l``, ``x_u``,
        ``const``; ``x_l`` with ``s_lower`` when the last solve needed it): ``min 1/2 z^T P_sym z + c^T z + const``,
        ``A z = b``, ``x_l <= z <= x_u``;
        ``z = (s_1..s_T, u_0..u_{T-1})``."""
        return {
            "P": self._P.copy(),
            "c": self._q.copy(),
            "A": self._Aeq.copy(),
            "b": self._beq.copy(),
            "x_l": self._x_l_last.copy(),
            "x_u": self.x_u.copy(),
            "const": self._const,
        }

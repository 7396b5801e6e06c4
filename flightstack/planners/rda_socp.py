"""RDA's dual ("LamMu") problem for one (robot part, obstacle) over ``K`` steps, solved by clarabel directly on
cached problem data (no cvxpy in the loop: the sparsity pattern is built once per ``(K, F, nr)``, every solve only
fills the value vectors).

The problem (hanruihua/RDA_planner ``rda_solver.py:389-421``, the accelerated form; the slack ``z`` is set
afterwards, see :mod:`flightstack.planners.rda`)::

    min  w_I/2 sum_t neg(gap_t^T lam_t - h^T mu_t + kz_t)^2 + w_H/2 sum_t ||G^T mu_t + AR_t^T lam_t + xi_t||^2
    s.t. ||A^T lam_t||_2 <= 1,  lam_t >= 0,  mu_t >= 0        (t = 0..K-1)

with ``gap_t = A p_t - b`` (F,), ``AR_t = A R_t`` (F, 3), ``kz_t = zeta_t - dis_t``. As a clarabel QP over
``x = (lam_0, mu_0, ..., lam_{K-1}, mu_{K-1}, e_0..e_{K-1})``: ``neg(v)^2 = min e^2 s.t. e >= -v`` (one slack per
step, no sign bound needed), the H term is ``x_t^T M_t^T M_t x_t`` with ``M_t = [AR_t^T, G^T]`` (3, F + nr).
"""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

__all__ = ["RDADualSOCP", "SOLVED"]

SOLVED = ("Solved", "AlmostSolved")


@dataclass(frozen=True)
class _Pattern:
    """The fixed sparsity of one problem size: COO (row, col) lists mapped to CSC order once."""

    P_indices: np.ndarray
    P_indptr: np.ndarray
    P_perm: np.ndarray
    A_indices: np.ndarray
    A_indptr: np.ndarray
    A_perm: np.ndarray
    n: int
    m_rows: int


def _csc_pattern(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]):
    """CSC ``indices``, ``indptr`` of the COO pattern and ``perm`` with ``data_csc = data_coo[perm]``."""
    M = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=shape)
    M.sort_indices()
    return M.indices.copy(), M.indptr.copy(), (M.data.astype(np.int64) - 1)


class RDADualSOCP:
    """The dual SOCP of one (part, obstacle) pair over ``K`` steps with ``F`` obstacle faces and ``nr`` part faces
    (exact counts: no padded faces, so no free multipliers). ``solve(...)`` returns ``lam (F, K)``, ``mu (nr, K)``
    and clarabel's status string (``"Solved"``, ``"AlmostSolved"``, ...). ``tol``: clarabel's gap and feasibility
    tolerances. Holds no per-solve state but counters, so threads may share one instance."""

    def __init__(self, F: int, nr: int, K: int, tol: float = 1e-8, max_iter: int = 100) -> None:
        self.F, self.nr, self.K = F, nr, K
        self.m = m = F + nr
        n = K * m + K
        # P: per step the upper triangle of the (m, m) block, then the e diagonal
        iu0, iu1 = np.triu_indices(m)
        self._iu = (iu0, iu1)
        p_rows = np.concatenate([(t * m + iu0) for t in range(K)] + [K * m + np.arange(K)])
        p_cols = np.concatenate([(t * m + iu1) for t in range(K)] + [K * m + np.arange(K)])
        # A: K neg rows (-c_t on x_t, -1 on e_t); K*m rows -I (x >= 0); K SOCs of 4 rows (row 0 empty)
        t_of = np.repeat(np.arange(K), m)
        a_rows = [t_of, np.arange(K), K + np.arange(K * m)]
        a_cols = [np.arange(K * m), K * m + np.arange(K), np.arange(K * m)]
        base = K + K * m
        ff, aa = np.meshgrid(np.arange(F), np.arange(3), indexing="ij")  # entry (f, a) of A: -A[f, a] at (1 + a, f)
        for t in range(K):
            a_rows.append(base + 4 * t + 1 + aa.ravel())
            a_cols.append(t * m + ff.ravel())
        a_rows_v, a_cols_v = np.concatenate(a_rows), np.concatenate(a_cols)
        m_rows = base + 4 * K
        P_ind, P_ptr, P_perm = _csc_pattern(p_rows, p_cols, (n, n))
        A_ind, A_ptr, A_perm = _csc_pattern(a_rows_v, a_cols_v, (m_rows, n))
        self._pat = _Pattern(P_ind, P_ptr, P_perm, A_ind, A_ptr, A_perm, n, m_rows)
        self._cones = [clarabel.NonnegativeConeT(K + K * m)] + [clarabel.SecondOrderConeT(4) for _ in range(K)]
        self._b = np.zeros(m_rows)
        self._b[base::4] = 1.0
        self._settings = []
        for refine in (False, True):  # first without iterative refinement (about 1.5x faster), then with it
            s = clarabel.DefaultSettings()
            s.verbose = False
            s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = tol
            s.max_iter = max_iter
            s.iterative_refinement_enable = refine
            self._settings.append(s)
        self.n_solves = 0
        self.last_objective = float("nan")

    def problem_data(self, gap, AR, A, G, h, kz, xi, w_I: float, w_H: float):
        """``P`` (upper triangle, CSC), ``q``, ``A``, ``b`` of the clarabel problem (module docstring); arguments as
        :meth:`solve`."""
        K, m, pat = self.K, self.m, self._pat
        Mt = np.concatenate([np.transpose(AR, (0, 2, 1)), np.broadcast_to(G.T, (K, 3, self.nr))], axis=2)  # (K,3,m)
        Q = w_H * np.einsum("tai,taj->tij", Mt, Mt)
        p_vals = np.concatenate([Q[:, self._iu[0], self._iu[1]].ravel(), np.full(K, w_I)])
        q = np.concatenate([w_H * np.einsum("tai,ta->ti", Mt, xi).ravel(), np.zeros(K)])
        c = np.concatenate([gap.T, np.broadcast_to(-h, (K, self.nr))], axis=1)  # (K, m)
        a_vals = np.concatenate([-c.ravel(), -np.ones(K), -np.ones(K * m), np.tile(-A.ravel(), K)])
        P = sp.csc_matrix((p_vals[pat.P_perm], pat.P_indices, pat.P_indptr), shape=(pat.n, pat.n))
        Am = sp.csc_matrix((a_vals[pat.A_perm], pat.A_indices, pat.A_indptr), shape=(pat.m_rows, pat.n))
        b = self._b.copy()
        b[:K] = kz
        return P, q, Am, b

    def solve(self, gap, AR, A, G, h, kz, xi, w_I: float, w_H: float) -> tuple[np.ndarray, np.ndarray, str]:
        """``gap (F, K)``, ``AR (K, F, 3)``, obstacle ``A (F, 3)``, part ``G (nr, 3)``, ``h (nr,)``, ``kz (K,)``,
        ``xi (K, 3)``, weights ``w_I`` (the I term), ``w_H`` (the H term). Returns ``lam (F, K)``, ``mu (nr, K)``,
        status; zeros when clarabel returns no usable point."""
        P, q, Am, b = self.problem_data(gap, AR, A, G, h, kz, xi, w_I, w_H)
        for settings in self._settings:  # clarabel releases the GIL while it solves: threads run in parallel
            sol = clarabel.DefaultSolver(P, q, Am, b, self._cones, settings).solve()
            status = str(sol.status).split(".")[-1]
            if status in SOLVED:
                break
        self.n_solves += 1
        x = np.asarray(sol.x, dtype=float)
        if x.shape != (self._pat.n,) or not np.all(np.isfinite(x)):
            return np.zeros((self.F, self.K)), np.zeros((self.nr, self.K)), status
        self.last_objective = float(sol.obj_val) + 0.5 * w_H * float((xi**2).sum())
        X = x[: self.K * self.m].reshape(self.K, self.m)
        return np.maximum(X[:, : self.F].T, 0.0), np.maximum(X[:, self.F :].T, 0.0), status

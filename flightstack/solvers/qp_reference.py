"""Exact per-problem reference solves of the dual-update QPs (piqp, clarabel).

Used as the fallback of :func:`flightstack.solvers.dual_lcp.solve_dual_qps`, as the reference in the tests
and as the baseline in ``tools/bench_dual_update.py``. One problem at a time, float64 numpy:
``minimize 1/2 ||K^T y + bb||^2  s.t.  kappa^T y = eta, y >= 0``.
"""

from __future__ import annotations

import numpy as np
import piqp

__all__ = ["PiqpDualQP", "solve_piqp", "solve_clarabel"]


class PiqpDualQP:
    """A reusable piqp dense solver for one problem size (setup on first use, update afterwards)."""

    def __init__(self, eps_abs: float = 1e-10, eps_rel: float = 1e-10, max_iter: int = 200):
        self._solver: piqp.DenseSolver | None = None
        self._n = -1
        self._settings = dict(eps_abs=eps_abs, eps_rel=eps_rel, max_iter=max_iter)

    def solve(self, K: np.ndarray, bb: np.ndarray, kappa: np.ndarray, eta: float = 1.0):
        """Returns ``(y (n,), objective, ok)``."""
        n = K.shape[0]
        P = np.asfortranarray(K @ K.T)
        c = K @ bb
        A = np.asfortranarray(kappa.reshape(1, n))
        beq = np.array([eta])
        lb = np.zeros(n)
        if self._solver is None or self._n != n:
            s = piqp.DenseSolver()
            for k, v in self._settings.items():
                setattr(s.settings, k, v)
            s.setup(P, c, A, beq, None, None, None, lb, None)
            self._solver, self._n = s, n
        else:
            self._solver.update(P=P, c=c, A=A, b=beq)
        st = self._solver.solve()
        y = np.array(self._solver.result.x, dtype=np.float64)
        r = K.T @ y + bb
        return y, 0.5 * float(r @ r), st == piqp.PIQP_SOLVED


def solve_piqp(K: np.ndarray, bb: np.ndarray, kappa: np.ndarray, eta: float = 1.0):
    """One-off piqp solve (fresh solver). Returns ``(y, objective, ok)``."""
    return PiqpDualQP().solve(K, bb, kappa, eta)


def solve_clarabel(K: np.ndarray, bb: np.ndarray, kappa: np.ndarray, eta: float = 1.0):
    """One clarabel solve (conic interior point, independent of piqp). Returns ``(y, objective, ok)``."""
    import clarabel
    import scipy.sparse as sp

    n = K.shape[0]
    P = sp.csc_matrix(np.triu(K @ K.T))
    c = K @ bb
    A = sp.csc_matrix(np.vstack([kappa.reshape(1, n), -np.eye(n)]))
    b = np.concatenate([[eta], np.zeros(n)])
    cones = [clarabel.ZeroConeT(1), clarabel.NonnegativeConeT(n)]
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-11
    sol = clarabel.DefaultSolver(P, c, A, b, cones, st).solve()
    y = np.array(sol.x)
    r = K.T @ y + bb
    return y, 0.5 * float(r @ r), str(sol.status) in ("Solved", "SolverStatus.Solved")

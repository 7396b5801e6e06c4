"""Small dense LPs on scipy's bundled HiGHS, with one reused solver per thread.

``scipy.optimize.linprog`` costs about 1 ms per call in Python-side setup; the tiny LPs here (a few
variables, tens of rows) solve in about 0.1 ms by passing the model straight to HiGHS. scipy's
binding is used when available (same API as ``highspy``, prints no banner); otherwise ``highspy``;
otherwise ``linprog``.
"""

from __future__ import annotations

import threading

import numpy as np
from scipy.optimize import linprog

try:
    from scipy.optimize._highspy import _core as _hs

    _HighsClass = _hs._Highs
except (ImportError, AttributeError):  # pragma: no cover - depends on the scipy build
    try:
        import highspy as _hs

        _HighsClass = _hs.Highs
    except ImportError:
        _hs = None
        _HighsClass = None

__all__ = ["INFEASIBLE", "INFEASIBLE_OR_UNBOUNDED", "OPTIMAL", "OTHER", "UNBOUNDED", "solve_lp_ub"]

#: Status codes (0, 2, 3, 4 as in ``scipy.optimize.linprog``; 5 = HiGHS "infeasible or unbounded").
OPTIMAL, INFEASIBLE, UNBOUNDED, OTHER, INFEASIBLE_OR_UNBOUNDED = 0, 2, 3, 4, 5

_local = threading.local()


def _solver():
    h = getattr(_local, "h", None)
    if h is None:
        h = _HighsClass()
        h.setOptionValue("output_flag", False)
        _local.h = h
    return h


def solve_lp_ub(
    c: np.ndarray, A_ub: np.ndarray, b_ub: np.ndarray, lb: np.ndarray, ub: np.ndarray
) -> tuple[int, np.ndarray | None, str]:
    """minimize ``c^T x`` s.t. ``A_ub x <= b_ub``, ``lb <= x <= ub`` (+-inf allowed), dense A_ub (m, n).

    Returns ``(status, x or None, status text)``; status as :data:`OPTIMAL` etc.
    """
    m, n = A_ub.shape
    if _HighsClass is None:  # pragma: no cover
        bounds = [
            (None if not np.isfinite(lo) else lo, None if not np.isfinite(hi) else hi)
            for lo, hi in zip(lb, ub, strict=True)
        ]
        res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
        return int(res.status) if res.status in (0, 2, 3) else OTHER, (res.x if res.status == 0 else None), res.message
    inf = _hs.kHighsInf
    lp = _hs.HighsLp()
    lp.num_col_ = n
    lp.num_row_ = m
    lp.col_cost_ = np.asarray(c, dtype=np.float64)
    lp.col_lower_ = np.where(np.isfinite(lb), lb, -inf).astype(np.float64)
    lp.col_upper_ = np.where(np.isfinite(ub), ub, inf).astype(np.float64)
    lp.row_lower_ = np.full(m, -inf)
    lp.row_upper_ = np.asarray(b_ub, dtype=np.float64)
    lp.a_matrix_.format_ = _hs.MatrixFormat.kRowwise
    lp.a_matrix_.start_ = np.arange(0, n * m + 1, n, dtype=np.int32)
    lp.a_matrix_.index_ = np.tile(np.arange(n, dtype=np.int32), m)
    lp.a_matrix_.value_ = np.ascontiguousarray(A_ub, dtype=np.float64).ravel()
    h = _solver()
    h.passModel(lp)
    h.run()
    st = h.getModelStatus()
    text = h.modelStatusToString(st)
    if st == _hs.HighsModelStatus.kOptimal:
        return OPTIMAL, np.array(h.getSolution().col_value), text
    if st == _hs.HighsModelStatus.kInfeasible:
        return INFEASIBLE, None, text
    if st == _hs.HighsModelStatus.kUnbounded:
        return UNBOUNDED, None, text
    if st == _hs.HighsModelStatus.kUnboundedOrInfeasible:
        return INFEASIBLE_OR_UNBOUNDED, None, text
    return OTHER, None, text

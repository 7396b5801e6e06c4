"""Exact scale-based collision test alpha* (design.md section 3) and batched flight checks.

A robot part ``P_i = {x : A_i x <= b_i}`` (body frame) is scaled about its own centre ``c_i``; at body
pose ``(R, p)`` its centre is ``rho = p + R c_i``. With ``b_rel = b_i - A_i c_i > 0``::

    alpha* = min alpha  s.t.  A_i x <= alpha b_rel,  C_j (R x + rho) <= d_j          (primal LP)
           = max -(d_j - C_j rho)^T mu  s.t.  b_rel^T lam = 1,
                                            A_i^T lam + R^T C_j^T mu = 0, lam, mu >= 0   (dual LP)

Collision-free iff ``alpha* >= 1``; ``alpha* = 0`` when the part centre lies in the obstacle.
``min_scale`` / ``min_scale_dual`` are the scipy HiGHS references. ``min_scale_batch`` and
``first_collision`` use a vectorised certified lower bound (separating faces of either polytope)
to skip pairs that are provably far apart and solve the rest exactly with HiGHS.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from scipy.optimize import linprog

from flightstack.geometry import GeometryError, Polytope
from flightstack.geometry._lp import OPTIMAL, solve_lp_ub
from flightstack.geometry.polytope import as_rotation

log = logging.getLogger(__name__)

__all__ = [
    "Collision",
    "ScaleLPError",
    "first_collision",
    "min_scale",
    "min_scale_batch",
    "min_scale_dual",
    "min_scale_lower_bound",
]

#: Relative safety margin applied to the lower bound before it is trusted to skip an LP.
_LB_MARGIN = 1e-9


class ScaleLPError(RuntimeError):
    """The alpha* LP did not finish with an optimal status (should not happen for valid inputs)."""


class Collision(NamedTuple):
    """First collision found by :func:`first_collision`: pose index, part index, obstacle index, alpha*."""

    k: int
    part: int
    obstacle: int
    alpha: float


# ------------------------------------------------------------------------- validation helpers
def _check_part(part: Any, field: str = "part") -> np.ndarray:
    if not isinstance(part, Polytope):
        raise GeometryError(f"{field}: expected a Polytope, got {type(part).__name__}")
    br = part.b_rel
    if np.min(br) <= 0:
        i = int(np.argmin(br))
        raise GeometryError(
            f"{field} {part.name!r}: scale centre {part.center.tolist()} not strictly inside "
            f"(b_rel[{i}] = {br[i]:.3g}); expected b_rel > 0 (see Polytope.as_robot_part)"
        )
    return br


def _check_obstacle(obstacle: Any, field: str = "obstacle") -> None:
    if not isinstance(obstacle, Polytope):
        raise GeometryError(f"{field}: expected a Polytope, got {type(obstacle).__name__}")


def _check_position(p: Any, field: str = "p") -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.shape != (3,):
        raise GeometryError(f"{field}: expected shape (3,), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise GeometryError(f"{field}: expected finite numbers, got {p.tolist()}")
    return p


def _check_poses(R: Any, p: Any) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise GeometryError(f"R: expected shape (T, 3, 3), got {R.shape}")
    if p.shape != (R.shape[0], 3):
        raise GeometryError(f"p: expected shape ({R.shape[0]}, 3) to match R {R.shape}, got {p.shape}")
    if not np.all(np.isfinite(R)):
        k = int(np.argwhere(~np.isfinite(R))[0, 0])
        raise GeometryError(f"R[{k}]: non-finite entries; expected a rotation matrix")
    if not np.all(np.isfinite(p)):
        k = int(np.argwhere(~np.isfinite(p))[0, 0])
        raise GeometryError(f"p[{k}]: non-finite entries {p[k].tolist()}; expected finite positions")
    err = np.max(np.abs(np.einsum("tji,tjk->tik", R, R) - np.eye(3)), axis=(1, 2)) if R.size else np.zeros(0)
    bad = np.flatnonzero(err > 1e-6)
    if bad.size:
        k = int(bad[0])
        raise GeometryError(f"R[{k}]: not orthonormal (max |R^T R - I| = {err[k]:.3g} > 1e-06)")
    det = np.linalg.det(R) if R.size else np.zeros(0)
    bad = np.flatnonzero(det < 0)
    if bad.size:
        raise GeometryError(f"R[{int(bad[0])}]: determinant {det[bad[0]]:.6g} < 0; expected a proper rotation")
    return R, p


def _pair_data(part: Any, R: Any, p: Any, obstacle: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated inputs of one (part, pose, obstacle) LP: ``(b_rel (nr,), R (3,3), rho (3,))`` with ``rho`` the
    part's scale centre in the world."""
    br = _check_part(part)
    _check_obstacle(obstacle)
    R = as_rotation(R, "R")
    p = _check_position(p)
    return br, R, p + R @ part.center


# ------------------------------------------------------------------------- single-pair references
def min_scale(part: Polytope, R: Any, p: Any, obstacle: Polytope) -> float:
    """Exact alpha* for ``part`` (body frame) at body pose ``(R (3,3), p (3,))`` vs ``obstacle`` (world).

    Primal LP over ``(x (3), alpha >= 0)`` solved with scipy HiGHS. Raises :class:`ScaleLPError` if
    the LP is not solved to optimality, :class:`GeometryError` on invalid inputs.
    """
    br, R, rho = _pair_data(part, R, p, obstacle)
    A, C, d = part.A, obstacle.A, obstacle.b
    nr, no = A.shape[0], C.shape[0]
    A_ub = np.zeros((nr + no, 4))
    A_ub[:nr, :3] = A
    A_ub[:nr, 3] = -br
    A_ub[nr:, :3] = C @ R
    b_ub = np.concatenate([np.zeros(nr), d - C @ rho])
    res = linprog(
        np.array([0.0, 0.0, 0.0, 1.0]),
        A_ub=A_ub,
        b_ub=b_ub,
        bounds=[(None, None)] * 3 + [(0.0, None)],
        method="highs",
    )
    if res.status != 0:
        raise ScaleLPError(
            f"min_scale LP for part {part.name!r} vs obstacle {obstacle.name!r}: status {res.status} "
            f"({res.message}); expected 0 (optimal)"
        )
    return float(res.x[3])


def min_scale_dual(part: Polytope, R: Any, p: Any, obstacle: Polytope) -> tuple[float, np.ndarray, np.ndarray]:
    """alpha* from the dual LP: ``(value, lam (nr,), mu (no,))`` (scipy HiGHS)."""
    br, R, rho = _pair_data(part, R, p, obstacle)
    A, C, d = part.A, obstacle.A, obstacle.b
    nr, no = A.shape[0], C.shape[0]
    A_eq = np.zeros((4, nr + no))
    A_eq[0, :nr] = br
    A_eq[1:, :nr] = A.T
    A_eq[1:, nr:] = R.T @ C.T
    b_eq = np.array([1.0, 0.0, 0.0, 0.0])
    cost = np.concatenate([np.zeros(nr), d - C @ rho])  # minimise (d - C rho)^T mu = -objective
    res = linprog(cost, A_eq=A_eq, b_eq=b_eq, bounds=[(0.0, None)] * (nr + no), method="highs")
    if res.status != 0:
        raise ScaleLPError(
            f"min_scale_dual LP for part {part.name!r} vs obstacle {obstacle.name!r}: status {res.status} "
            f"({res.message}); expected 0 (optimal)"
        )
    return float(-res.fun), res.x[:nr].copy(), res.x[nr:].copy()


# ------------------------------------------------------------------------- batched machinery
class _Stack:
    """Padded arrays of parts (relative to their centres) and obstacles with their vertices."""

    def __init__(self, parts: Sequence[Polytope], obstacles: Sequence[Polytope]) -> None:
        parts = list(parts)
        obstacles = list(obstacles)
        if not parts:
            raise GeometryError("parts: expected at least one robot part, got none")
        self.br = [_check_part(q, f"parts[{i}]") for i, q in enumerate(parts)]
        for j, o in enumerate(obstacles):
            _check_obstacle(o, f"obstacles[{j}]")
        self.parts, self.obstacles = parts, obstacles
        self.N, self.M = len(parts), len(obstacles)
        self.c = np.stack([q.center for q in parts])  # (N, 3)
        fr = max(q.n_faces for q in parts)
        vr = max(q.vertices().shape[0] for q in parts)
        self.Ar = np.empty((self.N, fr, 3))
        self.Br = np.empty((self.N, fr))
        self.Vr = np.empty((self.N, vr, 3))  # vertices relative to the centre
        for i, q in enumerate(parts):
            m, V = q.n_faces, q.vertices() - q.center
            self.Ar[i, :m], self.Ar[i, m:] = q.A, q.A[-1]
            self.Br[i, :m], self.Br[i, m:] = self.br[i], self.br[i][-1]
            self.Vr[i, : len(V)], self.Vr[i, len(V) :] = V, V[-1]
        if self.M:
            fo = max(o.n_faces for o in obstacles)
            vo = max(o.vertices().shape[0] for o in obstacles)
        else:
            fo = vo = 1
        self.C = np.zeros((self.M, fo, 3))
        self.D = np.zeros((self.M, fo))
        self.W = np.zeros((self.M, vo, 3))
        for j, o in enumerate(obstacles):
            m, W = o.n_faces, o.vertices()
            self.C[j, :m], self.C[j, m:] = o.A, o.A[-1]
            self.D[j, :m], self.D[j, m:] = o.b, o.b[-1]
            self.W[j, : len(W)], self.W[j, len(W) :] = W, W[-1]
        self.VrT = np.ascontiguousarray(np.transpose(self.Vr, (0, 2, 1)))  # (N, 3, nv)
        self.WT = np.ascontiguousarray(np.transpose(self.W, (0, 2, 1)))  # (M, 3, nw)
        self.pr = np.linalg.norm(self.Vr, axis=-1).max(axis=-1)  # (N,) part radius about its centre
        lo, hi = self.W.min(axis=1), self.W.max(axis=1)
        self.sc = 0.5 * (lo + hi)  # (M, 3) obstacle bounding-sphere centre
        self.sr = np.linalg.norm(self.W - self.sc[:, None], axis=-1).max(axis=-1) if self.M else np.zeros(0)
        self._lp = _HighsScaleLP()

    def lower_bound(self, R: np.ndarray, p: np.ndarray, below: float = np.inf) -> np.ndarray:
        """Certified lower bound on alpha* (N, M, T) for poses R (T,3,3), p (T,3).

        Bounding spheres first; the face bounds are evaluated only where the sphere bound is
        below ``below`` (all pairs for ``below=inf``).
        """
        rho = p[:, None, :] + np.einsum("tab,nb->tna", R, self.c)  # (T, N, 3)
        # Sphere bound: alpha * r_i + r_o < |rho - c_o| => separated.
        dist = np.linalg.norm(rho[:, :, None, :] - self.sc[None, None], axis=-1)  # (T, N, M)
        lb = np.maximum((dist - self.sr[None, None]) / self.pr[None, :, None], 0.0)
        if np.isfinite(below):
            t, n, m = np.nonzero(_maybe_below(lb, below))
        else:
            t, n, m = np.indices(lb.shape).reshape(3, -1)
        if t.size:
            Rt, rh = R[t], rho[t, n]  # (n_c, 3, 3), (n_c, 3)
            # Obstacle face f separates the part scaled by alpha < (C_f rho - d_f) / h_f with
            # h_f = max_v -(C_f R v) > 0, the part's support about its centre in direction -C_f.
            Cm = self.C[m]  # (n_c, fo, 3)
            gap = np.einsum("kfa,ka->kf", Cm, rh) - self.D[m]
            h = -np.matmul(np.matmul(Cm, Rt), self.VrT[n]).min(axis=-1)  # (n_c, fo)
            lb1 = (gap / h).max(axis=-1)
            # Part face f (world normal A_f R^T): s_f = min_w A_f R^T (w - rho) > 0 separates for
            # alpha < s_f / b_rel_f.
            AR = np.matmul(self.Ar[n], np.transpose(Rt, (0, 2, 1)))  # (n_c, fr, 3)
            s = np.matmul(AR, self.WT[m]).min(axis=-1) - np.einsum("kfa,ka->kf", AR, rh)
            lb2 = (s / self.Br[n]).max(axis=-1)
            lb[t, n, m] = np.maximum(lb[t, n, m], np.maximum(lb1, lb2))
        return np.transpose(lb, (1, 2, 0))

    def exact(self, i: int, j: int, R: np.ndarray, p: np.ndarray) -> float:
        o = self.obstacles[j]
        rho = p + R @ self.c[i]
        return self._lp.solve(self.parts[i].A, self.br[i], o.A @ R, o.b - o.A @ rho, i, j)


def _maybe_below(lb: np.ndarray, threshold: float) -> np.ndarray:
    """Where alpha* may be below ``threshold`` given the lower bound ``lb`` (with a rounding margin)."""
    return lb * (1.0 + _LB_MARGIN) + _LB_MARGIN < threshold


class _HighsScaleLP:
    """The primal alpha* LP passed straight to HiGHS (about 5x faster per call than linprog)."""

    _c = np.array([0.0, 0.0, 0.0, 1.0])
    _lb = np.array([-np.inf, -np.inf, -np.inf, 0.0])
    _ub = np.full(4, np.inf)

    def solve(self, A: np.ndarray, br: np.ndarray, CR: np.ndarray, rhs: np.ndarray, i: int, j: int) -> float:
        nr, no = A.shape[0], CR.shape[0]
        A_ub = np.zeros((nr + no, 4))
        A_ub[:nr, :3] = A
        A_ub[:nr, 3] = -br
        A_ub[nr:, :3] = CR
        b_ub = np.concatenate([np.zeros(nr), rhs])
        status, x, text = solve_lp_ub(self._c, A_ub, b_ub, self._lb, self._ub)
        if status != OPTIMAL or x is None:
            raise ScaleLPError(f"alpha* LP for part {i} vs obstacle {j}: HiGHS status {text!r}; expected Optimal")
        return float(x[3])


def min_scale_lower_bound(
    parts: Sequence[Polytope], obstacles: Sequence[Polytope], R: Any, p: Any, *, chunk: int = 256
) -> np.ndarray:
    """Certified lower bound on alpha* (N, M, T), vectorised (no LP).

    The bound is the best single separating face of either polytope; it is exact whenever a face
    of the obstacle or of the part realises the optimum (e.g. face-to-face approach).
    """
    R, p = _check_poses(R, p)
    st = _Stack(parts, obstacles)
    out = np.empty((st.N, st.M, R.shape[0]))
    for t0 in range(0, R.shape[0], chunk):
        out[:, :, t0 : t0 + chunk] = st.lower_bound(R[t0 : t0 + chunk], p[t0 : t0 + chunk])
    return out


def min_scale_batch(
    parts: Sequence[Polytope],
    obstacles: Sequence[Polytope],
    R: Any,
    p: Any,
    *,
    exact_below: float = np.inf,
    chunk: int = 256,
) -> np.ndarray:
    """alpha* for every part i, obstacle j, pose t: ``(N, M, T)`` float64.

    ``R (T, 3, 3)``, ``p (T, 3)`` body poses. With the default ``exact_below=inf`` every entry is the
    exact LP value. With a finite ``exact_below`` entries whose certified lower bound already reaches
    ``exact_below`` are not solved: they hold that lower bound (``<= alpha*``, and ``>= exact_below``);
    all entries below ``exact_below`` are exact.
    """
    R, p = _check_poses(R, p)
    st = _Stack(parts, obstacles)
    T = R.shape[0]
    out = np.empty((st.N, st.M, T))
    for t0 in range(0, T, chunk):
        Rc, pc = R[t0 : t0 + chunk], p[t0 : t0 + chunk]
        res = st.lower_bound(Rc, pc, below=exact_below)
        idx = np.argwhere(_maybe_below(res, exact_below)) if np.isfinite(exact_below) else np.argwhere(res > -1)
        for i, j, t in idx:
            res[i, j, t] = st.exact(int(i), int(j), Rc[t], pc[t])
        out[:, :, t0 : t0 + chunk] = res
    return out


def first_collision(
    parts: Sequence[Polytope],
    obstacles: Sequence[Polytope],
    R: Any,
    p: Any,
    *,
    tol: float = 1e-9,
    chunk: int = 256,
) -> Collision | None:
    """First pose (in index order) where some part has ``alpha* < 1 - tol`` against some obstacle.

    ``R (K, 3, 3)``, ``p (K, 3)``. Returns ``Collision(k, part, obstacle, alpha)`` (the lowest
    ``(part, obstacle)`` at that pose) or None. Pairs whose certified lower bound is >= 1 are skipped;
    the rest are solved exactly, in pose order, stopping at the first hit.
    """
    R, p = _check_poses(R, p)
    st = _Stack(parts, obstacles)
    if st.M == 0:
        return None
    threshold = 1.0 - tol
    n_lp = 0
    for t0 in range(0, R.shape[0], chunk):
        Rc, pc = R[t0 : t0 + chunk], p[t0 : t0 + chunk]
        lb = st.lower_bound(Rc, pc, below=threshold)
        cand = np.argwhere(_maybe_below(lb, threshold))  # (n, 3) rows (i, j, t)
        if cand.size == 0:
            continue
        order = np.lexsort((cand[:, 1], cand[:, 0], cand[:, 2]))
        for i, j, t in cand[order]:
            n_lp += 1
            a = st.exact(int(i), int(j), Rc[t], pc[t])
            if a < threshold:
                log.debug("first_collision: hit after %d LPs", n_lp)
                return Collision(int(t0 + t), int(i), int(j), a)
    log.debug("first_collision: no collision, %d LPs", n_lp)
    return None

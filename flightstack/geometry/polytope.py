"""Bounded convex polytopes in H-representation ``A x <= b`` (3-D, float64, immutable).

Every polytope is validated on construction (finite numbers, shapes, bounded, non-empty with an
interior); each failure raises :class:`GeometryError` naming the check and the offending value.
Rows of ``A`` are normalised to unit length. ``center`` is the scale centre used by the scale-based
collision test (design.md section 3): the Chebyshev centre unless given (boxes: the box centre).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

from flightstack.geometry._lp import INFEASIBLE, INFEASIBLE_OR_UNBOUNDED, OPTIMAL, solve_lp_ub

log = logging.getLogger(__name__)

__all__ = ["GeometryError", "Polytope", "as_rotation"]

#: Smallest Chebyshev radius (m) a polytope must have to count as having an interior.
MIN_INRADIUS_M = 1e-9
#: Tolerance on orthonormality of rotation matrices.
ROTATION_TOL = 1e-6


class GeometryError(ValueError):
    """A geometric input failed validation; the message names the check and the value."""


def _fmt(x: Any) -> str:
    return np.array2string(np.asarray(x), precision=6, separator=", ", threshold=20)


def _as_float_array(value: Any, field: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Convert to a float64 array of the given shape (None = any length); GeometryError otherwise."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{field}: cannot convert {value!r:.80} to a float array ({exc})") from None
    ok = arr.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, arr.shape, strict=False))
    if not ok:
        want = "(" + ", ".join("k" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "")
        raise GeometryError(f"{field}: expected shape {want}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        idx = tuple(int(i) for i in bad)
        raise GeometryError(f"{field}: non-finite entry {float(arr[idx])!r} at index {idx}; expected finite numbers")
    return arr


def as_rotation(R: Any, field: str = "rotation") -> np.ndarray:
    """Validate a proper rotation matrix (3, 3): finite, orthonormal, det +1."""
    R = _as_float_array(R, field, (3, 3))
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ROTATION_TOL:
        raise GeometryError(f"{field}: not orthonormal (max |R^T R - I| = {err:.3g} > {ROTATION_TOL}): {_fmt(R)}")
    det = float(np.linalg.det(R))
    if det < 0:
        raise GeometryError(f"{field}: determinant {det:.6g} < 0 (a reflection); expected a proper rotation")
    return R


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _chebyshev_lp(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray | None, float, int]:
    """Largest inscribed ball of {A x <= b} (unit rows): (centre, radius, status as in _lp)."""
    m = A.shape[0]
    A_ub = np.hstack([A, np.ones((m, 1))])
    lb = np.array([-np.inf, -np.inf, -np.inf, 0.0])
    status, x, _ = solve_lp_ub(np.array([0.0, 0.0, 0.0, -1.0]), A_ub, b, lb, np.full(4, np.inf))
    if status != OPTIMAL or x is None:
        return None, 0.0, status
    return x[:3].copy(), float(x[3]), OPTIMAL


def _recession_direction(A: np.ndarray) -> np.ndarray | None:
    """A direction d != 0 with A d <= 0 (the set is unbounded along it), or None if there is none.

    Bounded <=> the unit normals have rank 3 and the origin lies strictly inside their convex hull
    (then every d != 0 has some a_i . d > 0).
    """
    _, s, vt = np.linalg.svd(A, full_matrices=True)
    if s.size < 3 or s[-1] <= 1e-12 * max(s[0], 1.0):
        return vt[-1]  # A has a null vector d: both +d and -d are recession directions
    try:
        offsets = ConvexHull(A).equations[:, 3]  # n . a + off <= 0 for the normals a, unit n
        if np.max(offsets) < -1e-12:
            return None
    except QhullError:
        pass  # normals affinely flat: the origin cannot be interior
    # Witness for the message: max +-e_k . d over A d <= 0, |d|_inf <= 1.
    m = A.shape[0]
    for k in range(3):
        for sgn in (1.0, -1.0):
            c = np.zeros(3)
            c[k] = -sgn
            r = linprog(c, A_ub=A, b_ub=np.zeros(m), bounds=[(-1.0, 1.0)] * 3, method="highs")
            if r.status == 0 and -r.fun > 1e-9:
                return r.x
    return np.full(3, np.nan)  # numerically borderline: no clean witness direction


class Polytope:
    """Bounded convex polytope ``{x : A x <= b}`` in R^3 with a scale centre.

    Args:
        A: face normals (m, 3), m >= 4; normalised to unit rows on construction.
        b: offsets (m,).
        center: scale centre (3,); default the Chebyshev centre.
        name: free-form label.

    Raises:
        GeometryError: non-numeric / non-finite data, wrong shapes, zero rows, unbounded set,
            empty set or no interior.

    Instances are immutable; the arrays are read-only.
    """

    __slots__ = ("_A", "_b", "_center", "_name", "_cheb", "_vertices")

    def __init__(self, A: Any, b: Any, center: Any = None, name: str = "") -> None:
        A = _as_float_array(A, "A", (None, 3))
        b = _as_float_array(b, "b", (None,))
        if b.shape[0] != A.shape[0]:
            raise GeometryError(f"b: expected shape ({A.shape[0]},) to match A {A.shape}, got {b.shape}")
        if A.shape[0] < 4:
            raise GeometryError(f"A: a bounded 3-D polytope needs at least 4 faces, got {A.shape[0]}")
        norms = np.linalg.norm(A, axis=1)
        scale = max(float(np.max(norms)), 1e-300)
        zero = np.flatnonzero(norms <= 1e-12 * scale)
        if zero.size:
            raise GeometryError(f"A: row {int(zero[0])} is (near) zero ({_fmt(A[zero[0]])}); expected a face normal")
        # Rows already unit to rounding are kept bit-exact (to_dict/from_dict round trips exactly).
        norms = np.where(np.abs(norms - 1.0) <= 4 * np.finfo(np.float64).eps, 1.0, norms)
        A = A / norms[:, None]
        b = b / norms
        d = _recession_direction(A)
        if d is not None:
            raise GeometryError(f"unbounded: the set A x <= b is unbounded along direction {_fmt(d)}")
        cheb, radius, status = _chebyshev_lp(A, b)
        if status in (INFEASIBLE, INFEASIBLE_OR_UNBOUNDED):
            raise GeometryError(f"empty: A x <= b has no feasible point (Chebyshev LP infeasible), b={_fmt(b)}")
        if cheb is None:
            raise GeometryError(f"empty: Chebyshev LP failed with status {status} (expected 0 = optimal)")
        tol = MIN_INRADIUS_M + 1e-12 * float(np.max(np.abs(b)))
        if radius <= tol:
            raise GeometryError(
                f"empty interior: Chebyshev radius {radius:.3g} m <= {tol:.3g} m (flat or empty polytope)"
            )
        self._init_trusted(
            A, b, cheb if center is None else _as_float_array(center, "center", (3,)), name, (cheb, radius)
        )

    def _init_trusted(
        self,
        A: np.ndarray,
        b: np.ndarray,
        center: np.ndarray,
        name: str,
        cheb: tuple[np.ndarray, float] | None,
    ) -> None:
        if not isinstance(name, str):
            raise GeometryError(f"name: expected a str, got {type(name).__name__} {name!r:.40}")
        object.__setattr__(self, "_A", _readonly(A))
        object.__setattr__(self, "_b", _readonly(b))
        object.__setattr__(self, "_center", _readonly(center))
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_cheb", None if cheb is None else (_readonly(cheb[0]), float(cheb[1])))
        object.__setattr__(self, "_vertices", None)

    @classmethod
    def _trusted(
        cls,
        A: np.ndarray,
        b: np.ndarray,
        center: np.ndarray,
        name: str = "",
        cheb: tuple[np.ndarray, float] | None = None,
    ) -> Polytope:
        """Build without the LP checks (caller guarantees unit rows, bounded, interior)."""
        self = object.__new__(cls)
        self._init_trusted(A, b, center, name, cheb)
        return self

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError(f"Polytope is immutable (cannot set {key!r})")

    def __delattr__(self, key: str) -> None:
        raise AttributeError(f"Polytope is immutable (cannot delete {key!r})")

    def __reduce__(self) -> tuple[Any, ...]:
        return (Polytope, (np.array(self._A), np.array(self._b), np.array(self._center), self._name))

    def __repr__(self) -> str:
        nm = f" {self._name!r}" if self._name else ""
        return f"<Polytope{nm} faces={self.n_faces} center={_fmt(self._center)}>"

    # ---------------------------------------------------------------- properties
    @property
    def A(self) -> np.ndarray:
        """Unit face normals (m, 3), read-only."""
        return self._A

    @property
    def b(self) -> np.ndarray:
        """Offsets (m,), read-only."""
        return self._b

    @property
    def center(self) -> np.ndarray:
        """Scale centre (3,), read-only."""
        return self._center

    @property
    def name(self) -> str:
        return self._name

    @property
    def n_faces(self) -> int:
        return int(self._A.shape[0])

    @property
    def b_rel(self) -> np.ndarray:
        """Offsets relative to the scale centre: ``b - A @ center`` (m,)."""
        return self._b - self._A @ self._center

    # ---------------------------------------------------------------- constructors
    @classmethod
    def box(cls, half_extents: Any, center: Any = (0.0, 0.0, 0.0), rotation: Any = None, name: str = "") -> Polytope:
        """Oriented box ``{c + R u : |u_k| <= h_k}``; scale centre = box centre; faces +x,+y,+z,-x,-y,-z."""
        h = _as_float_array(half_extents, "half_extents", (3,))
        if np.any(h <= 0):
            raise GeometryError(f"half_extents: expected all > 0, got {_fmt(h)}")
        if np.min(h) <= MIN_INRADIUS_M:
            raise GeometryError(f"half_extents: {_fmt(h)} below the minimum {MIN_INRADIUS_M} m")
        c = _as_float_array(center, "center", (3,))
        R = np.eye(3) if rotation is None else as_rotation(rotation)
        # Re-orthonormalise (within ROTATION_TOL) so that rows are exactly unit.
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
        N = R.T  # row k = R[:, k]
        A = np.vstack([N, -N])
        off = N @ c
        b = np.concatenate([off + h, -off + h])
        return cls._trusted(A, b, c, name, (c.copy(), float(np.min(h))))

    @classmethod
    def prism(cls, polygon_xy: Any, z_min: float, z_max: float, center: Any = None, name: str = "") -> Polytope:
        """Vertical prism over a convex polygon (k, 2) between ``z_min < z_max``.

        Accepts clockwise or counter-clockwise vertex order; drops repeated and collinear vertices.
        Scale centre: area centroid of the polygon at mid height (unless given).
        """
        P = _as_float_array(polygon_xy, "polygon_xy", (None, 2))
        zlo = float(_as_float_array(z_min, "z_min", ()))
        zhi = float(_as_float_array(z_max, "z_max", ()))
        if not zhi - zlo > 2 * MIN_INRADIUS_M:
            raise GeometryError(f"z_min/z_max: expected z_min < z_max, got z_min={zlo}, z_max={zhi}")
        P = _clean_polygon(P)
        area2 = _signed_area2(P)
        if area2 < 0:
            P = P[::-1]
        _check_convex(P)
        E = np.roll(P, -1, axis=0) - P
        n = np.stack([E[:, 1], -E[:, 0]], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        A = np.zeros((P.shape[0] + 2, 3))
        A[:-2, :2] = n
        A[-2, 2] = 1.0
        A[-1, 2] = -1.0
        b = np.concatenate([np.einsum("ij,ij->i", n, P), [zhi, -zlo]])
        if center is None:
            cxy = _polygon_centroid(P)
            center = np.array([cxy[0], cxy[1], 0.5 * (zlo + zhi)])
        return cls(A, b, center=center, name=name)

    @classmethod
    def hull(cls, points: Any, center: Any = None, name: str = "") -> Polytope:
        """Convex hull of points (k, 3), k >= 4 not coplanar; coplanar facets merged (box -> 6 faces)."""
        X = _as_float_array(points, "points", (None, 3))
        if X.shape[0] < 4:
            raise GeometryError(f"points: the hull needs at least 4 points, got {X.shape[0]}")
        try:
            hull = ConvexHull(X)
        except QhullError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise GeometryError(f"points: convex hull failed (coplanar/degenerate points?): {first}") from None
        eq = hull.equations  # n . x + off <= 0 inside, unit n
        extent = float(np.max(np.ptp(X, axis=0)))
        scale = max(extent, float(np.max(np.abs(X))), 1e-300)
        A, b = _merge_faces(eq[:, :3], -eq[:, 3], angle_tol=1e-9, offset_tol=1e-9 * scale)
        return cls(A, b, center=center, name=name)

    # ---------------------------------------------------------------- queries
    def chebyshev_center(self) -> tuple[np.ndarray, float]:
        """Centre (3,) and radius of the largest inscribed ball."""
        if self._cheb is None:
            c, r, status = _chebyshev_lp(self._A, self._b)
            if c is None:
                raise GeometryError(f"chebyshev_center: LP failed with status {status}")
            object.__setattr__(self, "_cheb", (_readonly(c), r))
        return self._cheb[0].copy(), self._cheb[1]

    def vertices(self) -> np.ndarray:
        """Vertices (k, 3), deduplicated, sorted lexicographically (read-only array)."""
        if self._vertices is None:
            c, _ = self.chebyshev_center()
            hs = np.hstack([self._A, -self._b[:, None]])
            try:
                V = HalfspaceIntersection(hs, c).intersections
            except QhullError as exc:  # pragma: no cover - validated polytopes have an interior
                raise GeometryError(f"vertices: halfspace intersection failed: {exc}") from None
            scale = max(1.0, float(np.max(np.abs(V))))
            V = _dedupe(V, 1e-9 * scale)
            V = V[np.lexsort(V.T[::-1])]
            object.__setattr__(self, "_vertices", _readonly(V))
        return self._vertices

    def contains(self, pts: Any, tol: float = 1e-9) -> bool | np.ndarray:
        """Membership ``A x <= b + tol``: a bool for one point (3,), a bool array (k,) for points (k, 3)."""
        X = np.asarray(pts, dtype=np.float64)
        if X.shape == (3,):
            return bool(np.all(self._b + tol >= self._A @ X))
        if X.ndim != 2 or X.shape[1] != 3:
            raise GeometryError(f"pts: expected shape (3,) or (k, 3), got {X.shape}")
        return np.all(self._b + tol >= X @ self._A.T, axis=1)

    def transformed(self, R: Any, p: Any) -> Polytope:
        """Image under ``x -> R x + p`` (R a proper rotation (3, 3), p (3,)); the centre moves with it."""
        R = as_rotation(R, "R")
        p = _as_float_array(p, "p", (3,))
        A = self._A @ R.T
        A /= np.linalg.norm(A, axis=1, keepdims=True)
        b = self._b + A @ p
        cheb = None
        if self._cheb is not None:
            cheb = (R @ self._cheb[0] + p, self._cheb[1])
        return Polytope._trusted(A, b, R @ self._center + p, self._name, cheb)

    def translated(self, p: Any) -> Polytope:
        """Image under ``x -> x + p``."""
        return self.transformed(np.eye(3), p)

    def with_center(self, center: Any) -> Polytope:
        """Same set with another scale centre (3,)."""
        c = _as_float_array(center, "center", (3,))
        return Polytope._trusted(np.array(self._A), np.array(self._b), c, self._name, self._cheb)

    def as_robot_part(self, tol: float = 1e-9) -> Polytope:
        """Check that the scale centre is strictly inside (``b_rel > tol``) and return self."""
        br = self.b_rel
        i = int(np.argmin(br))
        if br[i] <= tol:
            where = "outside" if br[i] < -tol else "on the boundary of"
            raise GeometryError(
                f"robot part {self._name!r}: centre {_fmt(self._center)} is {where} the polytope "
                f"(b_rel[{i}] = {br[i]:.3g} <= {tol:g}); a robot part needs its scale centre strictly inside"
            )
        return self

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo (3,), hi (3,))."""
        V = self.vertices()
        return V.min(axis=0), V.max(axis=0)

    def radius_about(self, point: Any = None) -> float:
        """Largest distance from ``point`` (default the scale centre) to the polytope."""
        q = self._center if point is None else _as_float_array(point, "point", (3,))
        return float(np.max(np.linalg.norm(self.vertices() - q, axis=1)))

    def volume(self) -> float:
        return float(ConvexHull(self.vertices()).volume)

    def is_equivalent(self, other: Polytope, tol: float = 1e-8) -> bool:
        """Same point set (up to ``tol``): each polytope's vertices lie in the other."""
        return bool(np.all(other.contains(self.vertices(), tol)) and np.all(self.contains(other.vertices(), tol)))

    # ---------------------------------------------------------------- serialisation
    def to_dict(self) -> dict[str, Any]:
        """``{"A": [[..]], "b": [..], "center": [..], "name": str}`` (JSON-ready)."""
        return {
            "A": self._A.tolist(),
            "b": self._b.tolist(),
            "center": self._center.tolist(),
            "name": self._name,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Polytope:
        """Inverse of :meth:`to_dict` (``center`` and ``name`` optional); fully re-validated."""
        if not isinstance(d, Mapping):
            raise GeometryError(f"from_dict: expected a mapping, got {type(d).__name__}")
        missing = [k for k in ("A", "b") if k not in d]
        if missing:
            raise GeometryError(f"from_dict: missing key(s) {missing}; expected 'A', 'b' (and optional 'center')")
        return cls(d["A"], d["b"], center=d.get("center"), name=str(d.get("name", "")))


# -------------------------------------------------------------------- helpers
def _signed_area2(P: np.ndarray) -> float:
    x, y = P[:, 0], P[:, 1]
    return float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _polygon_centroid(P: np.ndarray) -> np.ndarray:
    x, y = P[:, 0], P[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    a = cr.sum() / 2.0
    return np.array([np.sum((x + xn) * cr), np.sum((y + yn) * cr)]) / (6.0 * a)


def _clean_polygon(P: np.ndarray) -> np.ndarray:
    """Drop repeated and collinear vertices (relative tolerance)."""
    if P.shape[0] < 3:
        raise GeometryError(f"polygon_xy: expected at least 3 vertices, got {P.shape[0]}")
    scale = max(float(np.max(np.ptp(P, axis=0))), 1e-300)
    pts = list(P)
    changed = True
    while changed and len(pts) >= 3:
        changed = False
        k = len(pts)
        for i in range(k):
            a, c, nxt = pts[i - 1], pts[i], pts[(i + 1) % k]
            e1, e2 = c - a, nxt - c
            if np.linalg.norm(e1) <= 1e-12 * scale:
                del pts[i]
                changed = True
                break
            cross = e1[0] * e2[1] - e1[1] * e2[0]
            if abs(cross) <= 1e-12 * scale * scale and np.dot(e1, e2) > 0:
                del pts[i]
                changed = True
                break
    if len(pts) < 3:
        raise GeometryError(f"polygon_xy: degenerate polygon (fewer than 3 distinct non-collinear vertices): {_fmt(P)}")
    Q = np.array(pts)
    if abs(_signed_area2(Q)) <= 1e-12 * scale * scale:
        raise GeometryError(f"polygon_xy: zero area polygon {_fmt(P)}")
    return Q


def _check_convex(P: np.ndarray) -> None:
    """P counter-clockwise; every turn must be a strict left turn and the total turning 2*pi."""
    E = np.roll(P, -1, axis=0) - P
    En = np.roll(E, -1, axis=0)
    cross = E[:, 0] * En[:, 1] - E[:, 1] * En[:, 0]
    if np.any(cross <= 0):
        i = (int(np.argmin(cross)) + 1) % P.shape[0]
        raise GeometryError(
            f"polygon_xy: not convex (turn at vertex {i} = {_fmt(P[i])} goes the wrong way); expected a convex polygon"
        )
    ang = np.arctan2(cross, np.einsum("ij,ij->i", E, En))
    total = float(np.sum(ang))
    if abs(total - 2 * np.pi) > 1e-6:
        raise GeometryError(
            f"polygon_xy: not a simple convex polygon (total turning {total / (2 * np.pi):.3f} turns, "
            "expected 1; self-intersecting?)"
        )


def _merge_faces(N: np.ndarray, off: np.ndarray, angle_tol: float, offset_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge (near-)identical halfspaces ``n . x <= off``."""
    keep_n: list[np.ndarray] = []
    keep_o: list[float] = []
    for n, o in zip(N, off, strict=True):
        n = n / np.linalg.norm(n)
        dup = False
        for kn, ko in zip(keep_n, keep_o, strict=True):
            if 1.0 - float(n @ kn) <= angle_tol * 10 and abs(o - ko) <= offset_tol * 10:
                dup = True
                break
        if not dup:
            keep_n.append(n)
            keep_o.append(float(o))
    return np.array(keep_n), np.array(keep_o)


def _dedupe(V: np.ndarray, tol: float) -> np.ndarray:
    out: list[np.ndarray] = []
    for v in V:
        if not any(np.max(np.abs(v - u)) <= tol for u in out):
            out.append(v)
    return np.array(out)

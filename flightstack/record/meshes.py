"""Triangle meshes of convex polytopes (convex hull of the H-rep vertices) for Rerun."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError


class MeshError(ValueError):
    """The points do not span a 3-D convex hull (fewer than 4, coplanar, non-finite)."""


@dataclass(frozen=True)
class TriangleMesh:
    """Flat-shaded mesh: ``positions (3F, 3)``, ``triangles (F, 3)`` (counter-clockwise seen from
    outside), ``normals (3F, 3)`` (outward face normal repeated per corner)."""

    positions: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])


def hull_mesh(vertices: Any) -> TriangleMesh:
    """Triangulate the convex hull of ``vertices (k, 3)``, triangles oriented outward.

    Each triangle gets its own three corners so that normals are per face (flat shading).
    """
    V = np.asarray(vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] < 4:
        raise MeshError(f"vertices: got shape {V.shape}, expected (k, 3) with k >= 4")
    if not np.all(np.isfinite(V)):
        raise MeshError("vertices: expected finite numbers, got NaN/Inf")
    try:
        hull = ConvexHull(V)
    except QhullError as exc:
        raise MeshError(f"vertices: no 3-D convex hull (coplanar points?): {str(exc).splitlines()[0]}") from None
    tri = hull.simplices.copy()  # (F, 3)
    n_out = hull.equations[:, :3]  # outward unit normals
    a, b, c = V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]]
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), n_out) < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    positions = V[tri].reshape(-1, 3)
    normals = np.repeat(n_out, 3, axis=0)
    triangles = np.arange(positions.shape[0], dtype=np.uint32).reshape(-1, 3)
    return TriangleMesh(positions, triangles, normals)


def polytope_mesh(polytope: Any) -> TriangleMesh:
    """Mesh of a :class:`flightstack.geometry.Polytope` (anything with ``.vertices() -> (k, 3)``)."""
    return hull_mesh(polytope.vertices())

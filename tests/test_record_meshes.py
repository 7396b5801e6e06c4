"""Convex-hull triangle meshes of polytopes: closed, outward oriented, right area and volume."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.geometry import Polytope
from flightstack.record import MeshError, hull_mesh, polytope_mesh


def _check_mesh(poly: Polytope) -> None:
    mesh = polytope_mesh(poly)
    P, T, N = mesh.positions, mesh.triangles, mesh.normals
    assert P.shape == (3 * mesh.n_triangles, 3) and N.shape == P.shape and T.shape == (mesh.n_triangles, 3)
    a, b, c = P[T[:, 0]], P[T[:, 1]], P[T[:, 2]]
    cross = np.cross(b - a, c - a)
    # every corner is a vertex of the polytope (on its boundary)
    assert np.all(poly.contains(P, tol=1e-7))
    # outward: the triangle normal points away from an interior point, and agrees with the given normal
    inner, _ = poly.chebyshev_center()
    assert np.all(np.einsum("ij,ij->i", cross, (a + b + c) / 3 - inner) > 0)
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", cross, N[0::3]) > 0)
    # divergence theorem: volume = sum over triangles of a . (b x c) / 6 equals the hull volume
    vol = float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c)))) / 6.0
    assert vol == pytest.approx(poly.volume(), rel=1e-9)


def test_box_mesh_has_12_triangles_and_box_area() -> None:
    box = Polytope.box([1.0, 0.5, 0.25], center=[3.0, -2.0, 1.0])
    mesh = polytope_mesh(box)
    assert mesh.n_triangles == 12
    a, b, c = (mesh.positions[mesh.triangles[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    assert area == pytest.approx(2 * (2 * 1 + 2 * 0.5 + 1 * 0.5) * 1.0, rel=1e-12)  # 2(wl + wh + lh), full sides
    _check_mesh(box)


def test_rotated_box_and_prism_meshes() -> None:
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    _check_mesh(Polytope.box([0.3, 0.2, 0.1], center=[1, 2, 3], rotation=R))
    ang = np.linspace(0, 2 * np.pi, 7, endpoint=False)
    _check_mesh(Polytope.prism(np.c_[np.cos(ang), np.sin(ang)], -1.0, 2.0))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_random_hull_meshes(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(12, 3)) * rng.uniform(0.1, 3.0, size=3) + rng.uniform(-10, 10, size=3)
    _check_mesh(Polytope.hull(pts))


@pytest.mark.parametrize("pts", [
    np.zeros((3, 3)),
    np.c_[np.random.default_rng(0).normal(size=(8, 2)), np.zeros(8)],  # coplanar
    np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]]),
])
def test_degenerate_vertices_raise_mesh_error(pts) -> None:
    with pytest.raises(MeshError):
        hull_mesh(pts)

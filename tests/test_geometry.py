"""flightstack.geometry: validation errors, constructors, vertices, transforms, serialisation, robot body."""

from __future__ import annotations

import itertools
import json
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flightstack.geometry import GeometryError, Polytope, quadrotor_body, rotor_positions, stack_polytopes

CUBE_A = np.vstack([np.eye(3), -np.eye(3)])


def cube(h: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    return CUBE_A.copy(), np.full(6, h)


# ------------------------------------------------------------------ validation


def test_geometry_error_is_value_error():
    assert issubclass(GeometryError, ValueError)


@pytest.mark.parametrize(
    ("A", "b", "match"),
    [
        (
            np.vstack([np.eye(3), [[np.nan, 0, 0]], -np.eye(3)[1:]]),
            np.ones(6),
            r"A: non-finite entry nan at index \(3, 0\)",
        ),
        (CUBE_A, [1, 1, np.inf, 1, 1, 1], r"b: non-finite entry inf at index \(2,\)"),
        (CUBE_A, [1, 1, -np.inf, 1, 1, 1], r"b: non-finite entry -inf"),
        (np.ones((6, 2)), np.ones(6), r"A: expected shape \(k, 3\), got \(6, 2\)"),
        (np.ones(3), np.ones(3), r"A: expected shape \(k, 3\), got \(3,\)"),
        (CUBE_A, np.ones(5), r"b: expected shape \(6,\) to match A"),
        (CUBE_A, np.ones((6, 1)), r"b: expected shape \(k,\), got \(6, 1\)"),
        (CUBE_A[:3], np.ones(3), "at least 4 faces"),
        ([["a", 0, 0]] * 6, np.ones(6), "A: cannot convert"),
        (np.vstack([CUBE_A, [[0, 0, 0]]]), np.ones(7), r"A: row 6 is \(near\) zero"),
        # Unbounded: missing the -z face (a half-infinite column) and a slab.
        (np.vstack([np.eye(3), -np.eye(3)[:2], [[1, 1, 0]]]), np.ones(6), r"unbounded.*direction"),
        (np.array([[0, 0, 1.0], [0, 0, -1], [0, 0, 1], [0, 0, -1]]), np.ones(4), "unbounded"),
        # Empty: x <= -1 and -x <= -1 (x >= 1).
        (CUBE_A, [-1, 1, 1, -1, 1, 1], "empty: A x <= b has no feasible point"),
        # No interior: x <= 0 and x >= 0 (a flat square).
        (CUBE_A, [0, 1, 1, 0, 1, 1], "empty interior: Chebyshev radius"),
    ],
)
def test_invalid_polytopes_raise_named_errors(A, b, match):
    with pytest.raises(GeometryError, match=match):
        Polytope(A, b)


def test_invalid_center_and_name():
    A, b = cube()
    with pytest.raises(GeometryError, match=r"center: expected shape \(3,\)"):
        Polytope(A, b, center=[0, 0])
    with pytest.raises(GeometryError, match="center: non-finite"):
        Polytope(A, b, center=[0, np.nan, 0])
    with pytest.raises(GeometryError, match="name: expected a str"):
        Polytope(A, b, name=3)


def test_box_validation():
    with pytest.raises(GeometryError, match="half_extents: expected all > 0"):
        Polytope.box([1, 0, 1])
    with pytest.raises(GeometryError, match="half_extents: expected all > 0"):
        Polytope.box([1, -1, 1])
    with pytest.raises(GeometryError, match=r"half_extents: expected shape \(3,\)"):
        Polytope.box([1, 1])
    with pytest.raises(GeometryError, match="half_extents: non-finite"):
        Polytope.box([1, np.nan, 1])
    with pytest.raises(GeometryError, match="rotation: not orthonormal"):
        Polytope.box([1, 1, 1], rotation=2 * np.eye(3))
    with pytest.raises(GeometryError, match="rotation: determinant"):
        Polytope.box([1, 1, 1], rotation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(GeometryError, match="center: non-finite"):
        Polytope.box([1, 1, 1], center=[np.inf, 0, 0])


def test_prism_validation():
    square = [[0, 0], [1, 0], [1, 1], [0, 1]]
    with pytest.raises(GeometryError, match="polygon_xy: not convex"):
        Polytope.prism([[0, 0], [2, 0], [1, 0.5], [2, 2], [0, 2]], 0, 1)
    with pytest.raises(GeometryError, match="polygon_xy: not a simple convex polygon"):
        # A pentagram: every turn is a left turn but it winds twice.
        ang = np.arange(5) * 4 * np.pi / 5
        Polytope.prism(np.stack([np.cos(ang), np.sin(ang)], 1), 0, 1)
    with pytest.raises(GeometryError, match="z_min/z_max: expected z_min < z_max"):
        Polytope.prism(square, 1, 1)
    with pytest.raises(GeometryError, match="z_min/z_max"):
        Polytope.prism(square, 2, 1)
    with pytest.raises(GeometryError, match="polygon_xy: expected at least 3 vertices"):
        Polytope.prism([[0, 0], [1, 0]], 0, 1)
    with pytest.raises(GeometryError, match="polygon_xy: degenerate"):
        Polytope.prism([[0, 0], [1, 0], [2, 0]], 0, 1)
    with pytest.raises(GeometryError, match=r"polygon_xy: expected shape \(k, 2\)"):
        Polytope.prism([[0, 0, 0], [1, 0, 0], [0, 1, 0]], 0, 1)
    with pytest.raises(GeometryError, match="polygon_xy: non-finite"):
        Polytope.prism([[0, 0], [1, np.nan], [0, 1]], 0, 1)
    with pytest.raises(GeometryError, match="z_max: non-finite"):
        Polytope.prism(square, 0, np.inf)


def test_hull_validation():
    with pytest.raises(GeometryError, match="points: the hull needs at least 4 points"):
        Polytope.hull(np.eye(3))
    with pytest.raises(GeometryError, match="points: convex hull failed"):
        Polytope.hull([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0]])
    with pytest.raises(GeometryError, match="points: non-finite"):
        Polytope.hull([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]])


def test_robot_part_centre_must_be_strictly_inside():
    box = Polytope.box([1, 1, 1])
    assert box.as_robot_part() is box
    with pytest.raises(GeometryError, match=r"centre \[2.*is outside the polytope"):
        box.with_center([2, 0, 0]).as_robot_part()
    with pytest.raises(GeometryError, match="is on the boundary of the polytope"):
        box.with_center([1, 0, 0]).as_robot_part()
    with pytest.raises(GeometryError, match="strictly inside"):
        Polytope(*cube(), center=[0, 0, 1.0 - 1e-12]).as_robot_part()


# ------------------------------------------------------------------ construction and queries


def test_rows_are_normalised_and_arrays_read_only():
    A, b = cube()
    q = Polytope(3.0 * A, 3.0 * b)
    np.testing.assert_allclose(np.linalg.norm(q.A, axis=1), 1.0)
    np.testing.assert_allclose(q.b, 1.0)
    for arr in (q.A, q.b, q.center, q.vertices()):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 5.0
    with pytest.raises(AttributeError, match="immutable"):
        q.name = "x"
    # The input arrays are not aliased.
    A[0, 0] = 9.0
    assert q.A[0, 0] == 1.0


def test_default_center_is_chebyshev_and_radius():
    A = np.vstack([np.eye(3), -np.eye(3)])
    b = np.array([4.0, 1.0, 1.0, 0.0, 1.0, 1.0])  # 0 <= x <= 4, |y|, |z| <= 1
    q = Polytope(A, b)
    c, r = q.chebyshev_center()
    assert r == pytest.approx(1.0)
    assert np.all(q.contains(c))
    np.testing.assert_allclose(q.center, c)
    np.testing.assert_allclose(q.b_rel, b - A @ c)


def test_box_vertices_exact():
    h = np.array([0.3, 0.2, 0.1])
    c = np.array([1.0, -2.0, 0.5])
    q = Polytope.box(h, c)
    expected = np.array([c + h * np.array(s) for s in itertools.product([-1, 1], repeat=3)])
    V = q.vertices()
    assert V.shape == (8, 3)
    np.testing.assert_allclose(V, expected[np.lexsort(expected.T[::-1])], atol=1e-14)
    assert q.n_faces == 6
    np.testing.assert_allclose(q.center, c)
    assert q.chebyshev_center()[1] == pytest.approx(0.1)
    np.testing.assert_allclose(q.b_rel, np.concatenate([h, h]))
    lo, hi = q.aabb()
    np.testing.assert_allclose(lo, c - h, atol=1e-14)
    np.testing.assert_allclose(hi, c + h, atol=1e-14)
    assert q.volume() == pytest.approx(8 * np.prod(h))


def test_rotated_box_vertices():
    R = Rotation.from_euler("xyz", [0.3, -0.7, 1.1]).as_matrix()
    h = np.array([0.5, 0.25, 0.125])
    c = np.array([0.1, 0.2, 0.3])
    q = Polytope.box(h, c, R)
    expected = np.array([c + R @ (h * np.array(s)) for s in itertools.product([-1, 1], repeat=3)])
    V = q.vertices()
    assert V.shape == (8, 3)
    d = np.linalg.norm(V[:, None] - expected[None], axis=-1)
    assert np.max(d.min(axis=1)) < 1e-12 and np.max(d.min(axis=0)) < 1e-12


def test_prism_faces_vertices_and_orientation():
    ccw = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]])
    a = Polytope.prism(ccw, -1.0, 1.0)
    b = Polytope.prism(ccw[::-1], -1.0, 1.0)  # clockwise is reordered
    assert a.n_faces == b.n_faces == 6
    assert a.is_equivalent(b)
    np.testing.assert_allclose(a.center, [1.0, 0.5, 0.0])
    assert a.is_equivalent(Polytope.box([1.0, 0.5, 1.0], [1.0, 0.5, 0.0]), tol=1e-12)
    # Repeated and collinear vertices are dropped.
    c = Polytope.prism([[0, 0], [1, 0], [2, 0], [2, 0], [2, 1], [0, 1]], -1.0, 1.0)
    assert c.n_faces == 6 and c.is_equivalent(a)
    # Hexagon: 8 faces, 12 vertices.
    ang = np.arange(6) * np.pi / 3
    hexa = Polytope.prism(np.stack([np.cos(ang), np.sin(ang)], 1), 0.0, 0.5)
    assert hexa.n_faces == 8 and hexa.vertices().shape == (12, 3)


def test_hull_of_box_has_six_faces_and_round_trips():
    R = Rotation.from_euler("zyx", [0.4, 0.2, -0.3]).as_matrix()
    box = Polytope.box([0.4, 0.3, 0.2], [1.0, 2.0, 3.0], R)
    pts = np.vstack([box.vertices(), box.center])  # an interior point is ignored
    hull = Polytope.hull(pts)
    assert hull.n_faces == 6
    assert hull.is_equivalent(box)
    assert hull.vertices().shape == (8, 3)


def test_vertices_to_hull_round_trip_random():
    rng = np.random.default_rng(0)
    for _ in range(30):
        q = Polytope.hull(rng.normal(size=(15, 3)))
        back = Polytope.hull(q.vertices())
        assert back.is_equivalent(q, tol=1e-9)
        assert back.n_faces == q.n_faces
        # H-rep round trip too: the same faces up to order.
        again = Polytope(q.A, q.b)
        assert again.is_equivalent(q, tol=1e-12)


def test_pyramid_apex_deduplicated():
    ang = np.arange(8) * np.pi / 4
    base = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(8)])
    q = Polytope.hull(np.vstack([base, [0, 0, 1.0]]))
    assert q.n_faces == 9
    assert q.vertices().shape == (9, 3)


def test_contains():
    q = Polytope.box([1, 1, 1])
    assert q.contains([0, 0, 0]) is True
    assert q.contains([1, 1, 1]) is True  # boundary counts
    assert q.contains([1.01, 0, 0]) is False
    got = q.contains(np.array([[0, 0, 0], [2, 0, 0], [0.5, -0.5, 0.99]]))
    np.testing.assert_array_equal(got, [True, False, True])
    assert q.contains([1 + 1e-6, 0, 0], tol=1e-5) is True
    with pytest.raises(GeometryError, match=r"pts: expected shape \(3,\) or \(k, 3\)"):
        q.contains([1, 2])


def test_transformed():
    rng = np.random.default_rng(1)
    q = Polytope.hull(rng.normal(size=(12, 3)))
    R = Rotation.random(random_state=2).as_matrix()
    p = np.array([1.0, -2.0, 3.0])
    t = q.transformed(R, p)
    V = q.vertices() @ R.T + p
    assert t.is_equivalent(Polytope.hull(V), tol=1e-9)
    np.testing.assert_allclose(t.center, R @ q.center + p)
    np.testing.assert_allclose(t.chebyshev_center()[0], R @ q.chebyshev_center()[0] + p, atol=1e-9)
    assert np.all(t.contains(V, tol=1e-9))
    # Points outside stay outside.
    out = q.center + 10.0 * np.array([1.0, 0, 0])
    assert not q.contains(out) and not t.contains(R @ out + p)
    np.testing.assert_allclose(q.translated(p).vertices(), q.vertices() + p, atol=1e-12)
    with pytest.raises(GeometryError, match="R: not orthonormal"):
        q.transformed(np.ones((3, 3)), p)
    with pytest.raises(GeometryError, match=r"p: expected shape \(3,\)"):
        q.transformed(R, [1, 2])


def test_to_dict_from_dict_round_trip():
    q = Polytope.box([0.3, 0.2, 0.1], [1, 2, 3], Rotation.from_euler("z", 0.3).as_matrix(), name="crate")
    d = json.loads(json.dumps(q.to_dict()))
    assert set(d) == {"A", "b", "center", "name"}
    r = Polytope.from_dict(d)
    np.testing.assert_array_equal(r.A, q.A)
    np.testing.assert_array_equal(r.b, q.b)
    np.testing.assert_array_equal(r.center, q.center)
    assert r.name == "crate"
    # Minimal form: centre optional -> a Chebyshev centre (not unique for a non-cube box).
    s = Polytope.from_dict({"A": d["A"], "b": d["b"]})
    assert s.is_equivalent(q, tol=1e-12) and s.name == ""
    assert np.min(s.b_rel) == pytest.approx(0.1, abs=1e-9)
    with pytest.raises(GeometryError, match=r"missing key\(s\) \['b'\]"):
        Polytope.from_dict({"A": d["A"]})
    with pytest.raises(GeometryError, match="expected a mapping"):
        Polytope.from_dict([1, 2])
    with pytest.raises(GeometryError, match="b: non-finite"):
        Polytope.from_dict({"A": d["A"], "b": [float("nan")] * 6})
    # Pickle re-validates and round-trips.
    p2 = pickle.loads(pickle.dumps(q))
    assert p2.is_equivalent(q) and p2.name == "crate"


# ------------------------------------------------------------------ robot body and stacking


def test_quadrotor_body_default():
    parts = quadrotor_body()
    assert len(parts) == 5
    assert [p.name for p in parts] == [
        "body",
        "rotor_front_left",
        "rotor_front_right",
        "rotor_rear_left",
        "rotor_rear_right",
    ]
    for q in parts:
        q.as_robot_part()
        assert np.all(q.b_rel > 0)
    V = np.vstack([q.vertices() for q in parts])
    tip_to_tip = 2.0 * np.max(np.linalg.norm(V[:, :2], axis=1))
    assert 0.45 <= tip_to_tip <= 0.55
    # X configuration in FLU: front-left rotor at +x +y, 45 deg.
    np.testing.assert_allclose(parts[1].center[:2], 0.18 * np.array([1, 1]) / np.sqrt(2), atol=1e-12)
    np.testing.assert_allclose(parts[4].center[:2], -0.18 * np.array([1, 1]) / np.sqrt(2), atol=1e-12)
    np.testing.assert_allclose(parts[0].center, 0.0)
    # Each guard is an octagonal prism containing its rotor disc (radius 0.07).
    ang = np.linspace(0, 2 * np.pi, 64)
    disc = parts[1].center + 0.07 * np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    assert parts[1].n_faces == 10 and np.all(parts[1].contains(disc))
    np.testing.assert_allclose(rotor_positions(0.18, 0.02), np.stack([q.center for q in parts[1:]]))


def test_quadrotor_body_configurable_and_validated():
    parts = quadrotor_body(arm_length_m=0.3, guard_shape="box", guard_radius_m=0.1)
    assert all(q.n_faces == 6 for q in parts)
    assert np.linalg.norm(parts[2].center[:2]) == pytest.approx(0.3)
    with pytest.raises(GeometryError, match="arm_length_m: expected a finite number > 0"):
        quadrotor_body(arm_length_m=-1.0)
    with pytest.raises(GeometryError, match="guard_radius_m"):
        quadrotor_body(guard_radius_m=float("nan"))
    with pytest.raises(GeometryError, match="guard_shape: expected 'octagon' or 'box'"):
        quadrotor_body(guard_shape="circle")
    with pytest.raises(GeometryError, match="body_half_extents_m: expected 3 numbers"):
        quadrotor_body(body_half_extents_m=(0.1, 0.1))


def test_stack_polytopes_pads_with_last_face():
    parts = quadrotor_body()
    A, b, c = stack_polytopes(parts)
    assert A.shape == (5, 10, 3) and b.shape == (5, 10) and c.shape == (5, 3)
    np.testing.assert_array_equal(A[0, 6:], np.repeat(parts[0].A[-1:], 4, axis=0))
    np.testing.assert_array_equal(b[0, 6:], parts[0].b[-1])
    # Padding changes no feasible set.
    for i, q in enumerate(parts):
        assert Polytope(A[i], b[i]).is_equivalent(q)
    A2, b2, _ = stack_polytopes(parts, n_faces=12, relative=True)
    assert A2.shape == (5, 12, 3)
    np.testing.assert_allclose(b2[1, :10], parts[1].b_rel)
    assert np.all(b2 > 0)
    with pytest.raises(GeometryError, match="n_faces: 4 is smaller than the largest face count 10"):
        stack_polytopes(parts, n_faces=4)
    with pytest.raises(GeometryError, match="expected at least one Polytope"):
        stack_polytopes([])
    with pytest.raises(GeometryError, match=r"polys\[1\]: expected a Polytope"):
        stack_polytopes([parts[0], "x"])


# ------------------------------------------------------------------ properties


@settings(max_examples=30, deadline=None)
@given(
    h=st.lists(st.floats(0.01, 5.0), min_size=3, max_size=3),
    q=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1),
    c=st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3),
)
def test_box_equals_general_constructor_and_hull(h, q, c):
    R = Rotation.from_quat(np.asarray(q) / np.linalg.norm(q)).as_matrix()
    box = Polytope.box(h, c, R)
    general = Polytope(box.A, box.b)  # full validation path
    assert general.is_equivalent(box, tol=1e-9)
    assert general.chebyshev_center()[1] == pytest.approx(min(h), rel=1e-7)
    assert Polytope.hull(box.vertices()).n_faces == 6

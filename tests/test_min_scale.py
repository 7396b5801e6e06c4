"""alpha* (flightstack.collision.scale) against the dual LP, an independent vertex-based overlap test,
constructed touching / nested / far cases, the batched path and rigid-motion invariance."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from flightstack.collision import (
    Collision,
    first_collision,
    min_scale,
    min_scale_batch,
    min_scale_dual,
    min_scale_lower_bound,
)
from flightstack.geometry import GeometryError, Polytope, quadrotor_body

# ------------------------------------------------------------------ random instance generation


def _random_boxes(rng: np.random.Generator, n: int, lo: float = 0.05, hi: float = 1.0) -> list[Polytope]:
    h = rng.uniform(lo, hi, size=(n, 3))
    c = rng.normal(size=(n, 3)) * 0.3
    Rs = Rotation.random(n, random_state=rng).as_matrix()
    # Some axis-aligned boxes: the degenerate (parallel faces) case is the normal case.
    Rs[: n // 5] = np.eye(3)
    return [Polytope.box(h[k], c[k], Rs[k]) for k in range(n)]


def _random_prisms(rng: np.random.Generator, n: int) -> list[Polytope]:
    out = []
    pts = rng.normal(size=(n, 9, 2)) * rng.uniform(0.1, 0.8, size=(n, 1, 2))
    z0 = rng.uniform(-0.8, -0.05, size=n)
    z1 = rng.uniform(0.05, 0.8, size=n)
    for k in range(n):
        hull = ConvexHull(pts[k])
        out.append(Polytope.prism(pts[k][hull.vertices], z0[k], z1[k]))
    return out


def _random_hulls(rng: np.random.Generator, n: int) -> list[Polytope]:
    pts = rng.normal(size=(n, 12, 3)) * rng.uniform(0.1, 0.8, size=(n, 1, 3))
    return [Polytope.hull(pts[k]) for k in range(n)]


def _random_shapes(rng: np.random.Generator, n: int) -> list[Polytope]:
    n1, n2 = n // 2, n // 4
    shapes = _random_boxes(rng, n1) + _random_prisms(rng, n2) + _random_hulls(rng, n - n1 - n2)
    order = rng.permutation(n)
    return [shapes[k] for k in order]


def _place(obstacles: list[Polytope], rng: np.random.Generator) -> list[Polytope]:
    """Random rigid placement of obstacles in the world, at distances giving alpha* in about [0, 4]."""
    n = len(obstacles)
    Q = Rotation.random(n, random_state=rng).as_matrix()
    q = rng.normal(size=(n, 3))
    q *= rng.uniform(0.0, 3.0, size=(n, 1)) / np.linalg.norm(q, axis=1, keepdims=True)
    return [o.transformed(Q[k], q[k]) for k, o in enumerate(obstacles)]


def _vertex_overlap(part: Polytope, R: np.ndarray, p: np.ndarray, alpha: float, obstacle: Polytope) -> bool:
    """Independent V-representation test: do conv(scaled part vertices) and conv(obstacle vertices) meet?"""
    rho = p + R @ part.center
    V = rho + alpha * (part.vertices() - part.center) @ R.T
    W = obstacle.vertices()
    nv, nw = len(V), len(W)
    # lambda >= 0, sum = 1; nu >= 0, sum = 1; V^T lambda - W^T nu = 0.
    A_eq = np.zeros((5, nv + nw))
    A_eq[0, :nv] = 1.0
    A_eq[1, nv:] = 1.0
    A_eq[2:, :nv] = V.T
    A_eq[2:, nv:] = -W.T
    res = linprog(np.zeros(nv + nw), A_eq=A_eq, b_eq=[1.0, 1.0, 0.0, 0.0, 0.0], bounds=(0, None), method="highs")
    assert res.status in (0, 2), res.message
    return res.status == 0


# ------------------------------------------------------------------ thousands of random instances


@pytest.fixture(scope="module")
def random_instances():
    rng = np.random.default_rng(20261213)
    n = 2400
    parts = [q.as_robot_part() for q in _random_shapes(rng, n)]
    obstacles = _place(_random_shapes(rng, n), rng)
    Rs = Rotation.random(n, random_state=rng).as_matrix()
    ps = rng.normal(size=(n, 3)) * 0.2
    alpha = np.array([min_scale(parts[k], Rs[k], ps[k], obstacles[k]) for k in range(n)])
    return parts, obstacles, Rs, ps, alpha


def test_primal_equals_dual_on_random_instances(random_instances):
    parts, obstacles, Rs, ps, alpha = random_instances
    assert np.all(alpha >= 0)
    # A useful spread: centre-inside cases, colliding cases and clear cases are all present.
    assert np.sum(alpha == 0) > 20 and np.sum((alpha > 0) & (alpha < 1)) > 100 and np.sum(alpha > 1.5) > 100
    for k in range(len(parts)):
        val, lam, mu = min_scale_dual(parts[k], Rs[k], ps[k], obstacles[k])
        assert val == pytest.approx(alpha[k], rel=1e-8, abs=1e-8), k
        # Dual certificate: feasibility of (lam, mu).
        A, br, C = parts[k].A, parts[k].b_rel, obstacles[k].A
        assert np.all(lam >= -1e-12) and np.all(mu >= -1e-12)
        assert br @ lam == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(A.T @ lam + Rs[k].T @ C.T @ mu, 0.0, atol=1e-8)


def test_alpha_consistent_with_vertex_overlap(random_instances):
    """alpha* < 1 iff the unscaled shapes overlap; at alpha*(1 +- eps) the V-rep test flips."""
    parts, obstacles, Rs, ps, alpha = random_instances
    eps = 1e-6
    for k in range(len(parts)):
        a = alpha[k]
        assert _vertex_overlap(parts[k], Rs[k], ps[k], a * (1 + eps) + eps, obstacles[k]), k
        if a > 10 * eps:
            assert not _vertex_overlap(parts[k], Rs[k], ps[k], a * (1 - eps) - eps, obstacles[k]), k


def test_batch_equals_loop_and_lower_bound_is_valid(random_instances):
    parts, obstacles, Rs, ps, alpha = random_instances
    rng = np.random.default_rng(5)
    idx_p = rng.choice(len(parts), 4, replace=False)
    idx_o = rng.choice(len(obstacles), 6, replace=False)
    P = [parts[i] for i in idx_p]
    O = [obstacles[j] for j in idx_o]
    R, p = Rs[:25], ps[:25]
    got = min_scale_batch(P, O, R, p)
    assert got.shape == (4, 6, 25)
    ref = np.array([[[min_scale(P[i], R[t], p[t], O[j]) for t in range(25)] for j in range(6)] for i in range(4)])
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-9)
    lb = min_scale_lower_bound(P, O, R, p)
    assert np.all(lb <= ref * (1 + 1e-9) + 1e-9)
    # Thresholded batch: exact below the threshold, certified (>= threshold) lower bounds above.
    thr = min_scale_batch(P, O, R, p, exact_below=1.0)
    below = ref < 1.0
    np.testing.assert_allclose(thr[below], ref[below], rtol=1e-8, atol=1e-9)
    assert np.all(thr[~below] <= ref[~below] * (1 + 1e-9) + 1e-9)
    assert np.all(thr[~below] >= 1.0 - 1e-9)


# ------------------------------------------------------------------ constructed cases


def _support_point(part: Polytope, R: np.ndarray, p: np.ndarray, u: np.ndarray) -> np.ndarray:
    V = p + part.vertices() @ R.T
    return V[np.argmax(V @ u)]


@pytest.mark.parametrize("kind", ["box", "hull_vertex"])
def test_touching_gives_exactly_one(kind):
    rng = np.random.default_rng(11 if kind == "box" else 12)
    parts = _random_shapes(rng, 150)
    Rs = Rotation.random(150, random_state=rng).as_matrix()
    ps = rng.normal(size=(150, 3))
    us = rng.normal(size=(150, 3))
    us /= np.linalg.norm(us, axis=1, keepdims=True)
    for k, part in enumerate(parts):
        R, p, u = Rs[k], ps[k], us[k]
        y = _support_point(part, R, p, u)
        if kind == "box":
            # A large slab-like box whose -u face contains the part's support point: face contact.
            frame = np.linalg.qr(np.column_stack([u, rng.normal(size=(3, 2))]))[0]
            frame[:, 0] = u
            frame[:, 2] = np.cross(frame[:, 0], frame[:, 1])
            h = np.array([rng.uniform(0.1, 1.0), 5.0, 5.0])
            obstacle = Polytope.box(h, y + h[0] * u + rng.uniform(-0.5, 0.5) * frame[:, 1], frame)
        else:
            # A random hull in the halfspace u.(w - y) >= 0 with y as a vertex: vertex contact.
            q = rng.normal(size=(10, 3))
            q = q - np.minimum(q @ u, 0.0)[:, None] * u * 2 + 0.05 * u
            obstacle = Polytope.hull(np.vstack([y, y + q]))
        a = min_scale(part, R, p, obstacle)
        assert a == pytest.approx(1.0, abs=1e-7), (k, a)
        val, _, _ = min_scale_dual(part, R, p, obstacle)
        assert val == pytest.approx(1.0, abs=1e-7)


def test_nested_centre_inside_obstacle_gives_zero():
    rng = np.random.default_rng(3)
    parts = _random_shapes(rng, 60)
    for k, part in enumerate(parts):
        R = Rotation.random(random_state=k).as_matrix()
        p = rng.normal(size=3)
        rho = p + R @ part.center
        obstacle = Polytope.box(
            rng.uniform(0.01, 3.0, 3),
            rho + rng.uniform(-0.005, 0.005, 3),
            Rotation.random(random_state=100 + k).as_matrix(),
        )
        assert min_scale(part, R, p, obstacle) == pytest.approx(0.0, abs=1e-9)
        assert min_scale_dual(part, R, p, obstacle)[0] == pytest.approx(0.0, abs=1e-9)
        assert min_scale_batch([part], [obstacle], R[None], p[None])[0, 0, 0] == pytest.approx(0.0, abs=1e-9)


def test_far_apart_large_alpha_primal_equals_dual():
    rng = np.random.default_rng(4)
    parts = _random_shapes(rng, 40)
    obstacles = _random_shapes(rng, 40)
    for k in range(40):
        R = Rotation.random(random_state=k).as_matrix()
        d = rng.normal(size=3)
        obstacle = obstacles[k].translated(1000.0 * d / np.linalg.norm(d))
        a = min_scale(parts[k], R, np.zeros(3), obstacle)
        assert a > 500.0
        assert min_scale_dual(parts[k], R, np.zeros(3), obstacle)[0] == pytest.approx(a, rel=1e-9)
        lb = min_scale_lower_bound([parts[k]], [obstacle], R[None], np.zeros((1, 3)))[0, 0, 0]
        assert 0.0 < lb <= a * (1 + 1e-9)


def test_unit_box_example_by_hand():
    part = Polytope.box([0.5, 0.5, 0.5]).as_robot_part()
    obstacle = Polytope.box([1.0, 1.0, 1.0], [3.0, 0.0, 0.0])
    # Gap between x = 0.5 alpha and x = 2: alpha* = 4.
    assert min_scale(part, np.eye(3), np.zeros(3), obstacle) == pytest.approx(4.0, abs=1e-12)
    # Rotated 45 deg about z: the part's extent along x is 0.5 sqrt(2) per unit alpha.
    Rz = Rotation.from_euler("z", 45, degrees=True).as_matrix()
    assert min_scale(part, Rz, np.zeros(3), obstacle) == pytest.approx(2.0 / (0.5 * np.sqrt(2)), abs=1e-9)
    # Shift the body by +1 along x: gap 1 -> alpha* = 2.
    assert min_scale(part, np.eye(3), np.array([1.0, 0, 0]), obstacle) == pytest.approx(2.0, abs=1e-12)


def test_off_centre_part_scales_about_its_own_centre():
    rotor = Polytope.box([0.1, 0.1, 0.02], [0.2, 0.0, 0.0]).as_robot_part()
    obstacle = Polytope.box([1.0, 1.0, 1.0], [2.0, 0.0, 0.0])
    # Rotor centre at x = 0.2; face at x = 1: gap 0.8 over half-width 0.1 -> alpha* = 8.
    assert min_scale(rotor, np.eye(3), np.zeros(3), obstacle) == pytest.approx(8.0, abs=1e-12)
    # Yaw 180 deg puts the rotor at x = -0.2: gap 1.2 -> 12.
    Rz = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    assert min_scale(rotor, Rz, np.zeros(3), obstacle) == pytest.approx(12.0, abs=1e-9)


# ------------------------------------------------------------------ flight checks


def test_first_collision_matches_brute_force():
    rng = np.random.default_rng(8)
    parts = quadrotor_body()
    obstacles = [
        Polytope.box(
            rng.uniform(0.2, 0.8, 3),
            [rng.uniform(-1, 1), y, rng.uniform(0.5, 1.5)],
            Rotation.random(random_state=j).as_matrix(),
        )
        for j, y in enumerate([3, 6, 9])
    ]
    K = 300
    s = np.linspace(0.0, 1.0, K)
    p = np.stack([0.3 * np.sin(6 * s), 10.0 * s, np.ones(K)], axis=1)
    R = Rotation.from_euler("z", 2.0 * s[:, None]).as_matrix()
    alpha = min_scale_batch(parts, obstacles, R, p, exact_below=1.0)
    hits = np.argwhere(alpha < 1.0 - 1e-9)
    hit = first_collision(parts, obstacles, R, p)
    if hits.size == 0:
        assert hit is None
    else:
        k0 = hits[:, 2].min()
        assert isinstance(hit, Collision)
        assert hit.k == k0
        assert hit.alpha == pytest.approx(min_scale(parts[hit.part], R[k0], p[k0], obstacles[hit.obstacle]))
        assert hit.alpha < 1.0
    # A flight well clear of everything.
    p_far = p + np.array([50.0, 0.0, 0.0])
    assert first_collision(parts, obstacles, R, p_far) is None
    assert first_collision(parts, [], R, p) is None


def test_first_collision_finds_a_constructed_hit():
    parts = quadrotor_body()
    wall = Polytope.box([2.0, 0.1, 2.0], [0.0, 5.0, 1.0])
    K = 101
    p = np.stack([np.zeros(K), np.linspace(0.0, 10.0, K), np.ones(K)], axis=1)
    R = np.repeat(np.eye(3)[None], K, axis=0)
    hit = first_collision(parts, [wall], R, p)
    assert hit is not None
    # The front rotor guards reach y = 0.127 + 0.0758 ahead of the body; the wall face is at y = 4.9.
    reach = max(q.vertices()[:, 1].max() for q in parts)
    k_expected = int(np.argmax(p[:, 1] + reach > 4.9 + 1e-12))
    assert hit.k == k_expected
    assert hit.alpha < 1.0


def test_batch_input_errors():
    part = Polytope.box([0.1, 0.1, 0.1])
    obs = Polytope.box([1, 1, 1], [3, 0, 0])
    with pytest.raises(GeometryError, match="R: expected shape"):
        min_scale_batch([part], [obs], np.eye(3), np.zeros(3))
    with pytest.raises(GeometryError, match="p: expected shape"):
        min_scale_batch([part], [obs], np.eye(3)[None], np.zeros((2, 3)))
    with pytest.raises(GeometryError, match=r"R\[0\]: not orthonormal"):
        min_scale_batch([part], [obs], 2 * np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(GeometryError, match=r"p\[0\]: non-finite"):
        min_scale_batch([part], [obs], np.eye(3)[None], np.full((1, 3), np.nan))
    with pytest.raises(GeometryError, match="not strictly inside"):
        min_scale(Polytope.box([0.1, 0.1, 0.1]).with_center([0.1, 0, 0]), np.eye(3), np.zeros(3), obs)
    with pytest.raises(GeometryError, match="obstacle: expected a Polytope"):
        min_scale(part, np.eye(3), np.zeros(3), "wall")
    with pytest.raises(GeometryError, match="R: not orthonormal"):
        min_scale(part, np.ones((3, 3)), np.zeros(3), obs)
    with pytest.raises(GeometryError, match="parts: expected at least one robot part"):
        min_scale_batch([], [obs], np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(GeometryError, match=r"obstacles\[1\]: expected a Polytope"):
        min_scale_batch([part], [obs, None], np.eye(3)[None], np.zeros((1, 3)))


def test_batch_empty_dimensions():
    parts = quadrotor_body()
    obs = Polytope.box([1, 1, 1], [3, 0, 0])
    assert min_scale_batch(parts, [], np.eye(3)[None], np.zeros((1, 3))).shape == (5, 0, 1)
    assert min_scale_batch(parts, [obs], np.zeros((0, 3, 3)), np.zeros((0, 3))).shape == (5, 1, 0)
    # float32 poses are accepted (computed in float64); body box half-length 0.08, gap 2 -> 25.
    a = min_scale_batch(parts, [obs], np.eye(3, dtype=np.float32)[None], np.zeros((1, 3), np.float32))
    assert a.dtype == np.float64 and a[0, 0, 0] == pytest.approx(25.0)


# ------------------------------------------------------------------ properties

_rot = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1)
_vec = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3)


def _quat(v):
    return Rotation.from_quat(np.asarray(v) / np.linalg.norm(v)).as_matrix()


_PART = Polytope.prism([[0.2, 0.0], [0.0, 0.15], [-0.2, 0.0], [0.0, -0.15]], -0.05, 0.05).as_robot_part()
_OBST = Polytope.hull(np.random.default_rng(1).normal(size=(10, 3)) * 0.5 + [1.0, 0.5, 0.0])


@settings(max_examples=40, deadline=None)
@given(r_body=_rot, p_body=_vec, r_world=_rot, p_world=_vec)
def test_alpha_invariant_under_common_rigid_motion(r_body, p_body, r_world, p_world):
    R, p = _quat(r_body), np.asarray(p_body)
    Q, q = _quat(r_world), np.asarray(p_world)
    a = min_scale(_PART, R, p, _OBST)
    b = min_scale(_PART, Q @ R, Q @ p + q, _OBST.transformed(Q, q))
    assert b == pytest.approx(a, rel=1e-7, abs=1e-8)


@settings(max_examples=40, deadline=None)
@given(r_body=_rot, p_body=_vec, r_part=_rot, p_part=_vec)
def test_alpha_invariant_under_change_of_body_coordinates(r_body, p_body, r_part, p_part):
    """Moving the part in body coordinates by (S, s) and the body pose by its inverse changes nothing."""
    R, p = _quat(r_body), np.asarray(p_body)
    S, s = _quat(r_part), np.asarray(p_part) * 0.3
    moved = _PART.transformed(S, s)
    a = min_scale(_PART, R, p, _OBST)
    b = min_scale(moved, R @ S.T, p - R @ S.T @ s, _OBST)
    assert b == pytest.approx(a, rel=1e-7, abs=1e-8)

"""sim.world: the paper's seeded world, the small test scenarios and their reference trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import ConvexHull

from flightstack.collision import min_scale, min_scale_batch
from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from sim.world import (
    GAP_Z_HI_M,
    GAP_Z_LO_M,
    Scenario,
    ScenarioError,
    list_scenarios,
    make_scenario,
    polygon_distance,
    spline_reference,
)

SEEDS = (0, 1, 7)


@pytest.fixture(scope="module")
def paper_worlds() -> dict[int, Scenario]:
    return {s: make_scenario("paper", s) for s in SEEDS}


def _same_world(a: Scenario, b: Scenario) -> bool:
    if len(a.obstacles) != len(b.obstacles):
        return False
    pairs = zip(a.obstacles, b.obstacles, strict=True)
    same_obs = all(np.array_equal(p.A, q.A) and np.array_equal(p.b, q.b) for p, q in pairs)
    return same_obs and np.array_equal(a.reference.pos_enu_m, b.reference.pos_enu_m)


def test_list_and_errors():
    assert list_scenarios() == ["paper", "wall", "gap", "corridor"]
    with pytest.raises(ScenarioError, match="unknown name 'forest'.*paper, wall, gap, corridor"):
        make_scenario("forest", 0)
    with pytest.raises(ScenarioError, match="seed"):
        make_scenario("paper", 1.5)
    with pytest.raises(ScenarioError, match="seed: expected >= 0"):
        make_scenario("paper", -1)


def test_paper_deterministic_by_seed(paper_worlds):
    again = make_scenario("paper", 1)
    assert _same_world(again, paper_worlds[1])
    assert not _same_world(paper_worlds[0], paper_worlds[1])
    assert not _same_world(paper_worlds[1], paper_worlds[7])


@pytest.mark.parametrize("seed", SEEDS)
def test_paper_obstacles(paper_worlds, seed):
    sc = paper_worlds[seed]
    assert sc.name == "paper" and sc.seed == seed
    assert len(sc.obstacles) == 32
    names = [o.name for o in sc.obstacles]
    assert len(set(names)) == 32 and all(names)
    lo, hi = sc.bounds_enu_m
    np.testing.assert_array_equal(sc.bounds_enu_m, [[-10, 0, 0], [10, 70, 6]])
    centers_y = []
    for o in sc.obstacles:
        # a valid bounded polytope with an interior: re-validate from its H-rep
        q = Polytope(o.A, o.b)
        assert q.chebyshev_center()[1] > 0.05
        verts = o.vertices()
        assert np.all(verts >= lo - 1e-9) and np.all(verts <= hi + 1e-9), o.name
        centers_y.append(o.center[1])
    centers_y = np.array(centers_y)
    # obstacle-sparse first half, obstacle-dense second half
    assert np.sum(centers_y < 35) == 8 and np.sum(centers_y > 35) == 24
    # varied kinds: some floor-to-ceiling columns and some floating obstacles
    full = [o for o in sc.obstacles if o.vertices()[:, 2].min() < 1e-6 and o.vertices()[:, 2].max() > 6 - 1e-6]
    assert 5 <= len(full) <= 27
    # start and goal: outside every obstacle with a clear radius of 3 m in xy (footprints)
    for p in (sc.start_enu_m, sc.goal_enu_m):
        for o in sc.obstacles:
            d = polygon_distance(_footprint(o), _disc(p[:2], 1e-6))
            assert d >= 3.0 - 1e-3, (o.name, d)
    np.testing.assert_array_equal(sc.start_enu_m, [0, 0, 1])
    np.testing.assert_array_equal(sc.goal_enu_m, [0, 70, 1])


def _footprint(o: Polytope) -> np.ndarray:
    V = o.vertices()[:, :2]
    return V[ConvexHull(V).vertices]


def _disc(c: np.ndarray, r: float, k: int = 16) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, k, endpoint=False)
    return c + r * np.stack([np.cos(a), np.sin(a)], axis=1)


@pytest.mark.parametrize("seed", SEEDS)
def test_paper_gaps_and_passable(paper_worlds, seed):
    """Footprint gaps >= 1.2 m, and an independent check: a grid search finds a path at any height."""
    sc = paper_worlds[seed]
    fps = [_footprint(o) for o in sc.obstacles]
    for i in range(len(fps)):
        for j in range(i + 1, len(fps)):
            assert polygon_distance(fps[i], fps[j]) >= 1.2 - 1e-9, (sc.obstacles[i].name, sc.obstacles[j].name)
    # occupancy grid of footprints inflated by the vehicle's bounding radius, 5 cm cells
    r_vehicle = max(float(np.max(np.linalg.norm(q.vertices(), axis=1))) for q in quadrotor_body())
    h = 0.05
    xs = np.arange(-10 + h / 2, 10, h)
    ys = np.arange(-2, 72, h)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel()], axis=1)
    blocked = (np.abs(pts[:, 0]) > 10 - r_vehicle).copy()
    for fp in fps:
        near = np.all(pts >= fp.min(axis=0) - r_vehicle - h, axis=1) & np.all(pts <= fp.max(axis=0) + r_vehicle + h,
                                                                              axis=1)
        idx = np.flatnonzero(near)
        d = _points_poly_dist(pts[idx], fp)
        blocked[idx[d <= r_vehicle + h]] = True  # one cell of extra margin: conservative
    free = ~blocked.reshape(X.shape)
    labels, _ = ndimage.label(free)
    s = labels[np.argmin(np.abs(xs - 0)), np.argmin(np.abs(ys - 0))]
    g = labels[np.argmin(np.abs(xs - 0)), np.argmin(np.abs(ys - 70))]
    assert s != 0 and s == g


def _points_poly_dist(X: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Independent points (n, 2) to convex polygon (hull vertices counter-clockwise) distances (n,)."""
    E = np.roll(P, -1, axis=0) - P  # (m, 2)
    rel = X[:, None, :] - P[None]  # (n, m, 2)
    inside = np.all(E[None, :, 0] * rel[..., 1] - E[None, :, 1] * rel[..., 0] >= 0, axis=1)
    t = np.clip(np.sum(rel * E[None], axis=2) / np.sum(E * E, axis=1)[None], 0, 1)
    d = np.min(np.linalg.norm(rel - t[..., None] * E[None], axis=2), axis=1)
    return np.where(inside, 0.0, d)


@pytest.mark.parametrize("seed", SEEDS)
def test_paper_reference(paper_worlds, seed):
    sc = paper_worlds[seed]
    ref = sc.reference
    np.testing.assert_allclose(ref.t_s, 0.1 * np.arange(251), atol=1e-12)
    assert ref.duration_s == pytest.approx(25.0)
    np.testing.assert_allclose(ref.pos_enu_m[0], sc.start_enu_m, atol=1e-12)
    np.testing.assert_allclose(ref.pos_enu_m[-1], sc.goal_enu_m, atol=1e-12)
    np.testing.assert_allclose(ref.vel_enu_mps[[0, -1]], 0.0, atol=1e-12)
    np.testing.assert_array_equal(ref.yaw_rad, 0.0)
    # velocity is the derivative of the position (central differences, smooth spline)
    fd = (ref.pos_enu_m[2:] - ref.pos_enu_m[:-2]) / 0.2
    np.testing.assert_allclose(fd, ref.vel_enu_mps[1:-1], atol=0.05)
    # 5 waypoints inside the world, progressing in y; the reference passes (within a sample) through each
    wp = sc.waypoints_enu_m
    assert wp.shape == (5, 3)
    assert np.all(np.diff(np.r_[0.0, wp[:, 1], 70.0]) > 3.0)
    assert np.all(np.abs(wp[:, 0]) <= 10) and np.all((wp[:, 2] >= 0.5) & (wp[:, 2] <= 5.5))
    for w in wp:
        assert np.min(np.linalg.norm(ref.pos_enu_m - w, axis=1)) < 0.25
    lo, hi = sc.bounds_enu_m
    assert np.all(ref.pos_enu_m >= lo) and np.all(ref.pos_enu_m <= hi)
    speed = np.linalg.norm(ref.vel_enu_mps, axis=1)
    assert 2.5 < np.mean(speed) < 4.5 and np.max(speed) < 7.0


def test_spline_reference_validation():
    with pytest.raises(ScenarioError, match="points_enu_m"):
        spline_reference(np.zeros((1, 3)), 5.0)
    with pytest.raises(ScenarioError, match="coincide"):
        spline_reference(np.zeros((2, 3)), 5.0)
    with pytest.raises(ScenarioError, match="duration_s"):
        spline_reference(np.eye(3), -1.0)


def _level_poses(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(np.eye(3), (len(points), 1, 1)), np.asarray(points, float)


def test_gap_real_shape_passes_bounding_sphere_does_not():
    sc = make_scenario("gap", 0)
    parts = quadrotor_body()
    verts = np.vstack([q.vertices() for q in parts])
    thickness = np.ptp(verts[:, 2])
    span = np.ptp(verts[:, 0])
    slot = GAP_Z_HI_M - GAP_Z_LO_M
    radius = float(np.max(np.linalg.norm(verts, axis=1)))
    assert thickness < slot < span and slot < 2 * radius  # narrower than the arm span, higher than the body
    # the real shape, level, along the straight reference through the slot: alpha* >= 1 (exact LPs)
    line = np.column_stack([np.zeros(81), np.linspace(3.0, 5.0, 81), np.full(81, 1.0)])
    R, p = _level_poses(line)
    alpha = min_scale_batch(parts, sc.obstacles, R, p, exact_below=3.0)
    assert alpha.min() >= 1.2
    # the reference itself goes straight through the slot
    ref = sc.reference.pos_enu_m
    assert np.all(np.abs(ref[:, 2] - 1.0) < 1e-9) and ref[0, 1] < 3.8 and ref[-1, 1] > 4.2
    # the bounding sphere (approximated from inside by the hull of 200 points on it) collides at the slot
    rng = np.random.default_rng(0)
    u = rng.normal(size=(200, 3))
    sphere = Polytope.hull(radius * u / np.linalg.norm(u, axis=1, keepdims=True), center=np.zeros(3)).as_robot_part()
    a_sphere = min(min_scale(sphere, np.eye(3), np.array([0.0, 4.0, 1.0]), o) for o in sc.obstacles)
    assert a_sphere < 0.8
    # and it cannot pass at any height of the slot: at every z in the slot it hits a block
    for z in np.linspace(GAP_Z_LO_M, GAP_Z_HI_M, 7):
        assert min(min_scale(sphere, np.eye(3), np.array([0.0, 4.0, z]), o) for o in sc.obstacles) < 1.0
    # the slot is closed elsewhere: the real shape collides just below and above it and across the width
    for z in (GAP_Z_LO_M - 0.1, GAP_Z_HI_M + 0.1):
        assert min(min_scale(parts[0], np.eye(3), np.array([0.0, 4.0, z]), o) for o in sc.obstacles) < 1.0
    lo, hi = sc.bounds_enu_m
    assert all(np.isclose(o.vertices()[:, 0].min(), lo[0]) and np.isclose(o.vertices()[:, 0].max(), hi[0])
               for o in sc.obstacles)


def test_wall_blocks_straight_reference():
    sc = make_scenario("wall", 0)
    (wall,) = sc.obstacles
    assert np.any(wall.contains(sc.reference.pos_enu_m))
    lo, hi = wall.aabb()
    b_lo, b_hi = sc.bounds_enu_m
    assert hi[2] < b_hi[2] - 1.0 and lo[0] > b_lo[0] + 1.0 and hi[0] < b_hi[0] - 1.0  # room over and around


def test_corridor_reference_clear_and_bent():
    sc = make_scenario("corridor", 0)
    parts = quadrotor_body()
    R, p = _level_poses(sc.reference.pos_enu_m)
    alpha = min_scale_batch(parts, sc.obstacles, R, p, exact_below=1.5)
    assert alpha.min() >= 1.5  # the reference keeps clear of the walls for the level vehicle
    # bent: the straight line from start to goal goes through a wall
    line = np.linspace(sc.start_enu_m, sc.goal_enu_m, 200)
    assert any(np.any(o.contains(line)) for o in sc.obstacles)
    assert sc.reference.duration_s == pytest.approx(12.0)


@pytest.mark.parametrize("name", ["wall", "gap", "corridor"])
def test_small_scenarios_consistent(name):
    sc = make_scenario(name, 0)
    assert sc.name == name
    assert len({o.name for o in sc.obstacles}) == len(sc.obstacles)
    np.testing.assert_allclose(sc.reference.pos_enu_m[0], sc.start_enu_m)
    np.testing.assert_allclose(sc.reference.pos_enu_m[-1], sc.goal_enu_m)
    np.testing.assert_allclose(np.diff(sc.reference.t_s), 0.1, atol=1e-12)
    assert sc.time_limit_s > sc.reference.duration_s
    lo, hi = sc.bounds_enu_m
    for o in sc.obstacles:
        verts = o.vertices()
        assert np.all(verts >= lo - 1e-9) and np.all(verts <= hi + 1e-9)
    s = sc.summary()
    assert s["name"] == name and s["n_obstacles"] == len(sc.obstacles)

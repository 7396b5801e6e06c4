"""Scenarios: obstacle worlds (ENU, metres) with a start, a goal and a sampled reference trajectory.

``make_scenario(name, seed)`` builds one of :func:`list_scenarios`:

- ``paper``: the paper's world (section V): 20 m (x: -10..10) x 70 m (y: 0..70) x 6 m (z: 0..6), 32
  obstacles, an obstacle-sparse first half (8 obstacles, y in 6..34) and an obstacle-dense second half
  (24 obstacles, y in 36..64). Obstacles are columns (yawed boxes and convex prisms, floor to ceiling),
  floating oriented boxes and floating tilted prisms, all of varied size, all inside the bounds, centred
  within 7 m (sparse half) / 4.5 m (dense half) in x of the reference path, so the path meets them.
  Start (0, 0, 1), goal (0, 70, 1). The reference interpolates start, 5 seeded waypoints and the goal in
  25 s. The reference may cut through obstacles; avoiding them is the planner's job.
- ``wall``: one wall (off-centre) across a straight 10 m reference, with room around both sides and above.
- ``gap``: a horizontal slot between two blocks spanning the world's width. The slot is higher than the
  vehicle's thickness (0.08 m) and lower than the arm span (0.50 m tip to tip): the real shape passes it
  level, the vehicle's bounding sphere (diameter ~0.52 m) does not.
- ``corridor``: a corridor (1.8 m wide, floor to ceiling walls) with two bends; the reference follows its
  centre line.

Feasibility of the paper world (by construction, not by luck): every obstacle's footprint (the convex hull
of its vertices projected on the xy plane) keeps at least ``min_gap_m`` (1.2 m dense half, 2.0 m sparse
half) from every other obstacle's footprint and ``clear_radius_m`` (3 m) from the start's and goal's xy.
Floating obstacles are treated as if they were columns. With pairwise separated footprints no chain of
obstacles can block the strip between x = -10 and x = 10, so a vehicle narrower than ``min_gap_m`` always
has a floor-to-ceiling passage (the xy free space around the disjoint, inflated footprints is connected).

Reference trajectories: a C^2 cubic spline (scipy ``CubicSpline``, clamped: zero velocity at both ends)
through the points, with knot times proportional to the cumulative chord length (about uniform speed),
sampled at ``dt = 0.1 s`` from 0 to the duration inclusive (251 samples for 25 s); velocity is the spline's
derivative. Yaw is constant 0 (the body x axis points east) in every scenario: the vehicle is close to
rotationally symmetric and a constant heading keeps the yaw channel out of the tracking cost.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from flightstack.geometry import Polytope
from flightstack.planners.base import Reference

logger = logging.getLogger(__name__)

__all__ = [
    "CORRIDOR_CENTERLINE_XY",
    "CORRIDOR_HALF_WIDTH_M",
    "GAP_Z_HI_M",
    "GAP_Z_LO_M",
    "PAPER_BOUNDS_ENU_M",
    "PAPER_SENSING_BOX_M",
    "Scenario",
    "ScenarioError",
    "corridor_scenario",
    "gap_scenario",
    "list_scenarios",
    "make_scenario",
    "paper_scenario",
    "polygon_distance",
    "spline_reference",
    "wall_scenario",
]

PAPER_BOUNDS_ENU_M = np.array([[-10.0, 0.0, 0.0], [10.0, 70.0, 6.0]])
PAPER_SENSING_BOX_M = (20.0, 20.0, 6.0)
REFERENCE_DT_S = 0.1


class ScenarioError(ValueError):
    """Unknown scenario name or invalid scenario options."""


@dataclass(frozen=True, eq=False)
class Scenario:
    """A world to fly: obstacles (world-frame polytopes, unique names), start, goal, reference, limits.

    Attributes:
        name: scenario name (``paper``, ``wall``, ``gap``, ``corridor``).
        seed: the seed it was built from.
        obstacles: world-frame polytopes; ``obstacles[j].name`` is a unique id (``obs00``, ...).
        start_enu_m: (3,) start position (the vehicle starts at rest there, yaw 0).
        goal_enu_m: (3,) goal position.
        reference: the sampled reference trajectory (ends at the goal).
        bounds_enu_m: (2, 3) world box, row 0 the minimum corner, row 1 the maximum.
        time_limit_s: a flight that has not reached the goal by then is a timeout.
        goal_tolerance_m: the goal counts as reached within this distance (3-D).
        waypoints_enu_m: (k, 3) the intermediate points the reference interpolates.
        sensing_box_m: size (3,) of the box centred on the vehicle inside which obstacles are sensed.
        description: one line for humans.
    """

    name: str
    seed: int
    obstacles: list[Polytope]
    start_enu_m: np.ndarray
    goal_enu_m: np.ndarray
    reference: Reference
    bounds_enu_m: np.ndarray
    time_limit_s: float
    goal_tolerance_m: float = 0.5
    waypoints_enu_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sensing_box_m: tuple[float, float, float] = PAPER_SENSING_BOX_M
    description: str = ""

    def summary(self) -> dict:
        """JSON-ready description (no obstacle geometry)."""
        return {
            "name": self.name,
            "seed": self.seed,
            "n_obstacles": len(self.obstacles),
            "start_enu_m": [float(v) for v in self.start_enu_m],
            "goal_enu_m": [float(v) for v in self.goal_enu_m],
            "bounds_enu_m": np.asarray(self.bounds_enu_m, float).tolist(),
            "time_limit_s": float(self.time_limit_s),
            "goal_tolerance_m": float(self.goal_tolerance_m),
            "reference_duration_s": self.reference.duration_s,
            "waypoints_enu_m": np.asarray(self.waypoints_enu_m, float).tolist(),
            "sensing_box_m": [float(v) for v in self.sensing_box_m],
            "description": self.description,
        }


# ------------------------------------------------------------------------------------------ reference
def spline_reference(points_enu_m: np.ndarray, duration_s: float, dt_s: float = REFERENCE_DT_S,
                     yaw_rad: float = 0.0) -> Reference:
    """Clamped cubic spline through ``points (k, 3)`` (k >= 2) taking ``duration_s``, sampled every ``dt_s``.

    Knot times are proportional to the cumulative chord length; the velocity is the spline derivative
    (zero at both ends); yaw is the constant ``yaw_rad``.
    """
    P = np.asarray(points_enu_m, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 2 or not np.all(np.isfinite(P)):
        raise ScenarioError(f"points_enu_m: expected finite (k>=2, 3) points, got shape {P.shape}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ScenarioError(f"duration_s: expected a positive number, got {duration_s!r}")
    if not (math.isfinite(dt_s) and 0 < dt_s <= duration_s):
        raise ScenarioError(f"dt_s: expected 0 < dt_s <= duration_s ({duration_s}), got {dt_s!r}")
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    if np.any(seg <= 1e-6):
        raise ScenarioError(f"points_enu_m: consecutive points coincide (segment lengths {seg.tolist()})")
    knots = duration_s * np.concatenate([[0.0], np.cumsum(seg)]) / float(np.sum(seg))
    spline = CubicSpline(knots, P, axis=0, bc_type="clamped")
    n = int(round(duration_s / dt_s))
    t = dt_s * np.arange(n + 1)
    t[-1] = min(t[-1], duration_s)
    return Reference(
        t_s=t,
        pos_enu_m=spline(t),
        vel_enu_mps=spline(t, 1),
        yaw_rad=np.full(t.shape, float(yaw_rad)),
    )


# ------------------------------------------------------------------------------------------ 2-D helpers
def _footprint(poly: Polytope) -> np.ndarray:
    """Convex hull (k, 2), counter-clockwise, of the polytope's vertices projected on xy."""
    V = poly.vertices()[:, :2]
    hull = ConvexHull(V)
    return V[hull.vertices]


def _seg_point_dist(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (k,) from points P (k, 2) to the segment a-b."""
    ab = b - a
    t = np.clip(((P - a) @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(P - (a + t[:, None] * ab), axis=1)


def _polygons_overlap(P: np.ndarray, Q: np.ndarray) -> bool:
    """Separating-axis test for two convex polygons (k, 2)."""
    for poly in (P, Q):
        E = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([E[:, 1], -E[:, 0]], axis=1)
        for nrm in normals:
            pa, qa = P @ nrm, Q @ nrm
            if pa.max() < qa.min() or qa.max() < pa.min():
                return False
    return True


def polygon_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """Euclidean distance between two convex polygons (k, 2); 0 when they overlap."""
    if _polygons_overlap(P, Q):
        return 0.0
    best = math.inf
    for A, B in ((P, Q), (Q, P)):
        for i in range(len(B)):
            best = min(best, float(np.min(_seg_point_dist(A, B[i], B[(i + 1) % len(B)]))))
    return best


def _near(c: np.ndarray, r: float, Q: np.ndarray, gap: float) -> bool:
    """False when the bounding circles of a footprint (centre c, radius r) and polygon Q are >= gap apart."""
    cq = Q.mean(axis=0)
    rq = float(np.max(np.linalg.norm(Q - cq, axis=1)))
    return float(np.linalg.norm(c - cq)) - r - rq < gap


def _point_polygon_distance(x: np.ndarray, P: np.ndarray) -> float:
    """Distance from a point (2,) to a convex polygon (0 inside)."""
    E = np.roll(P, -1, axis=0) - P
    cross = E[:, 0] * (x[1] - P[:, 1]) - E[:, 1] * (x[0] - P[:, 0])
    if np.all(cross >= 0):  # counter-clockwise hull: inside
        return 0.0
    return float(min(_seg_point_dist(x[None, :], P[i], P[(i + 1) % len(P)])[0] for i in range(len(P))))


# ------------------------------------------------------------------------------------------ paper world
def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _random_convex_polygon(rng: np.random.Generator, radius: float, k: int) -> np.ndarray:
    """A convex polygon (k, 2) around the origin: k sorted random angles on a circle of the given radius."""
    while True:
        ang = np.sort(rng.uniform(0.0, 2 * np.pi, size=k))
        gaps = np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))
        if np.all(gaps > 0.35) and np.all(gaps < np.pi - 0.2):  # well-shaped, contains the origin
            r = radius * rng.uniform(0.8, 1.0, size=k)
            P = np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)
            hull = ConvexHull(P)
            if len(hull.vertices) == k:
                return P[np.sort(hull.vertices)]


def _column_box(rng: np.random.Generator, xy: np.ndarray, top: float, name: str) -> Polytope:
    h = np.array([rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.2), 0.5 * top])
    return Polytope.box(h, (xy[0], xy[1], 0.5 * top), _rot_z(rng.uniform(0, np.pi)), name=name)


def _column_prism(rng: np.random.Generator, xy: np.ndarray, top: float, name: str) -> Polytope:
    P = _random_convex_polygon(rng, rng.uniform(0.45, 1.3), int(rng.integers(3, 7)))
    return Polytope.prism(P + xy, 0.0, top, name=name)


def _floating_box(rng: np.random.Generator, xy: np.ndarray, top: float, name: str) -> Polytope:
    h = rng.uniform(0.3, 1.0, size=3)
    z = rng.uniform(1.0, top - 1.0)
    R = Rotation.random(random_state=rng).as_matrix()
    return Polytope.box(h, (xy[0], xy[1], z), R, name=name)


def _floating_prism(rng: np.random.Generator, xy: np.ndarray, top: float, name: str) -> Polytope:
    P = _random_convex_polygon(rng, rng.uniform(0.3, 0.8), int(rng.integers(3, 7)))
    half_len = rng.uniform(0.5, 1.5)
    base = Polytope.prism(P, -half_len, half_len, name=name)
    R = Rotation.random(random_state=rng).as_matrix()
    z = rng.uniform(1.0, top - 1.0)
    return base.transformed(R, np.array([xy[0], xy[1], z])).with_center(np.array([xy[0], xy[1], z]))


_KINDS: tuple[tuple[str, Callable[..., Polytope], float], ...] = (
    ("column_box", _column_box, 0.3),
    ("column_prism", _column_prism, 0.3),
    ("floating_box", _floating_box, 0.2),
    ("floating_prism", _floating_prism, 0.2),
)


def _place_obstacles(
    rng: np.random.Generator,
    n: int,
    y_range: tuple[float, float],
    min_gap_m: float,
    placed: list[tuple[Polytope, np.ndarray]],
    keep_clear_xy: Sequence[np.ndarray],
    clear_radius_m: float,
    bounds: np.ndarray,
    first_index: int,
    path_xy: np.ndarray,
    spread_x_m: float,
    max_attempts: int = 20000,
) -> None:
    """Rejection-sample ``n`` obstacles into ``placed`` (polytope, footprint), centred within ``spread_x_m``
    of the reference path's x at their y, keeping the footprint gaps and clearances (module docstring)."""
    names = [k[0] for k in _KINDS]
    probs = np.array([k[2] for k in _KINDS])
    probs = probs / probs.sum()
    builders = {k[0]: k[1] for k in _KINDS}
    top = float(bounds[1, 2])
    lo_bound, hi_bound = bounds[0] - 1e-9, bounds[1] + 1e-9
    count = 0
    for _ in range(max_attempts):
        if count == n:
            return
        kind = names[int(rng.choice(len(names), p=probs))]
        y = rng.uniform(*y_range)
        x = float(np.interp(y, path_xy[:, 1], path_xy[:, 0])) + rng.uniform(-spread_x_m, spread_x_m)
        xy = np.array([float(np.clip(x, bounds[0, 0] + 0.5, bounds[1, 0] - 0.5)), y])
        poly = builders[kind](rng, xy, top, f"obs{first_index + count:02d}")
        verts = poly.vertices()
        if not (np.all(verts >= lo_bound) and np.all(verts <= hi_bound)):
            continue
        if np.any(verts[:, 1] < y_range[0] - 1.5) or np.any(verts[:, 1] > y_range[1] + 1.5):
            continue
        fp = _footprint(poly)
        if any(_point_polygon_distance(c, fp) < clear_radius_m for c in keep_clear_xy):
            continue
        c = fp.mean(axis=0)
        r = float(np.max(np.linalg.norm(fp - c, axis=1)))
        if any(_near(c, r, q, min_gap_m) and polygon_distance(fp, q) < min_gap_m for _, q in placed):
            continue
        placed.append((poly, fp))
        count += 1
    if count < n:
        raise ScenarioError(
            f"could not place {n} obstacles in y {y_range} with gaps >= {min_gap_m} m "
            f"after {max_attempts} attempts (placed {count}); relax min_gap_m or n"
        )


def paper_scenario(
    seed: int = 0,
    *,
    n_sparse: int = 8,
    n_dense: int = 24,
    sparse_gap_m: float = 2.0,
    dense_gap_m: float = 1.2,
    clear_radius_m: float = 3.0,
    n_waypoints: int = 5,
    duration_s: float = 25.0,
    time_limit_s: float = 40.0,
) -> Scenario:
    """The paper's 70 m x 20 m x 6 m world with ``n_sparse + n_dense`` (32) obstacles, seeded."""
    if n_sparse < 0 or n_dense < 0:
        raise ScenarioError(f"n_sparse/n_dense: expected >= 0, got {n_sparse}, {n_dense}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x70A9E5]))
    bounds = PAPER_BOUNDS_ENU_M.copy()
    start = np.array([0.0, 0.0, 1.0])
    goal = np.array([0.0, 70.0, 1.0])
    # Waypoints: roughly evenly spaced in y with jitter, x within +-6 m, z within 1..3 m.
    y_nom = np.linspace(0.0, 70.0, n_waypoints + 2)[1:-1]
    spacing = 70.0 / (n_waypoints + 1)
    wps = np.stack(
        [
            rng.uniform(-6.0, 6.0, n_waypoints),
            y_nom + rng.uniform(-0.25, 0.25, n_waypoints) * spacing,
            rng.uniform(1.0, 3.0, n_waypoints),
        ],
        axis=1,
    )
    reference = spline_reference(np.vstack([start, wps, goal]), duration_s)
    placed: list[tuple[Polytope, np.ndarray]] = []
    keep = [start[:2], goal[:2]]
    path = reference.pos_enu_m[:, :2]
    order = np.argsort(path[:, 1])
    path = path[order]
    _place_obstacles(rng, n_sparse, (6.0, 34.0), sparse_gap_m, placed, keep, clear_radius_m, bounds, 0,
                     path, 7.0)
    # the dense half keeps dense_gap_m also to the sparse obstacles (they sit far apart anyway)
    _place_obstacles(rng, n_dense, (36.0, 64.0), dense_gap_m, placed, keep, clear_radius_m, bounds, n_sparse,
                     path, 4.5)
    obstacles = [p for p, _ in placed]
    return Scenario(
        name="paper",
        seed=int(seed),
        obstacles=obstacles,
        start_enu_m=start,
        goal_enu_m=goal,
        reference=reference,
        bounds_enu_m=bounds,
        time_limit_s=float(time_limit_s),
        goal_tolerance_m=0.5,
        waypoints_enu_m=wps,
        sensing_box_m=PAPER_SENSING_BOX_M,
        description=f"paper world: {len(obstacles)} obstacles ({n_sparse} sparse, {n_dense} dense), "
        f"{n_waypoints} waypoints, {duration_s:g} s reference",
    )


# ------------------------------------------------------------------------------------------ small scenarios
def _straight(start: np.ndarray, goal: np.ndarray, duration_s: float) -> Reference:
    return spline_reference(np.vstack([start, goal]), duration_s)


def wall_scenario(seed: int = 0) -> Scenario:
    """A 3 m wide, 2 m high, 0.3 m thick wall across a straight 10 m reference at y = 5 (seed unused).

    The wall spans x = -2.1..0.9 (off-centre, so that a local planner has a preferred side: the reference at
    x = 0 is 0.9 m from its right edge), y = 4.85..5.15, z = 0..2; the reference is at z = 1.
    """
    start, goal = np.array([0.0, 0.0, 1.0]), np.array([0.0, 10.0, 1.0])
    wall = Polytope.box((1.5, 0.15, 1.0), (-0.6, 5.0, 1.0), name="wall")
    return Scenario(
        name="wall", seed=int(seed), obstacles=[wall], start_enu_m=start, goal_enu_m=goal,
        reference=_straight(start, goal, 8.0), bounds_enu_m=np.array([[-5.0, -1.0, 0.0], [5.0, 11.0, 4.0]]),
        time_limit_s=16.0, description="wall (3 x 0.3 x 2 m, x -2.1..0.9) across a straight 10 m reference at y = 5",
    )


#: Slot of the ``gap`` scenario: z from GAP_Z_LO to GAP_Z_HI (0.30 m; vehicle 0.08 m thick, 0.50 m wide).
GAP_Z_LO_M, GAP_Z_HI_M = 0.85, 1.15


def gap_scenario(seed: int = 0) -> Scenario:
    """A 0.30 m high horizontal slot (z 0.85..1.15) through a 0.4 m thick barrier across the whole world.

    The barrier is two blocks (floor to 0.85 m, 1.15 m to the 4 m ceiling) spanning x = -3..3 (the world's
    width). The reference goes straight through the slot centre at z = 1 (seed unused).
    """
    start, goal = np.array([0.0, 0.0, 1.0]), np.array([0.0, 8.0, 1.0])
    lo = Polytope.box((3.0, 0.2, 0.5 * GAP_Z_LO_M), (0.0, 4.0, 0.5 * GAP_Z_LO_M), name="gap_lower")
    hh = 0.5 * (4.0 - GAP_Z_HI_M)
    hi = Polytope.box((3.0, 0.2, hh), (0.0, 4.0, GAP_Z_HI_M + hh), name="gap_upper")
    return Scenario(
        name="gap", seed=int(seed), obstacles=[lo, hi], start_enu_m=start, goal_enu_m=goal,
        reference=_straight(start, goal, 8.0), bounds_enu_m=np.array([[-3.0, -1.0, 0.0], [3.0, 9.0, 4.0]]),
        time_limit_s=16.0,
        description=f"horizontal slot z {GAP_Z_LO_M}..{GAP_Z_HI_M} m: passable level by the real shape, "
        "not by its bounding sphere",
    )


def _wall_box(a: np.ndarray, b: np.ndarray, side: float, thickness: float, height: float,
              extend_a: float, extend_b: float, name: str) -> Polytope:
    """A floor-to-``height`` wall box on the segment a-b (xy), lying on its ``side`` (+1 left, -1 right)."""
    d = (b - a) / np.linalg.norm(b - a)
    nrm = side * np.array([-d[1], d[0]])
    a2, b2 = a - extend_a * d, b + extend_b * d
    mid = 0.5 * (a2 + b2) + 0.5 * thickness * nrm
    half_len = 0.5 * float(np.linalg.norm(b2 - a2))
    return Polytope.box((half_len, 0.5 * thickness, 0.5 * height), (mid[0], mid[1], 0.5 * height),
                        _rot_z(math.atan2(d[1], d[0])), name=name)


def _offset_polyline(pts: np.ndarray, offset: float) -> np.ndarray:
    """Miter offset (k, 2) of a polyline to its left by ``offset`` (negative: right)."""
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    out = [pts[0] + offset * n[0]]
    for i in range(1, len(pts) - 1):
        m = n[i - 1] + n[i]
        m /= np.linalg.norm(m)
        out.append(pts[i] + offset / float(m @ n[i]) * m)
    out.append(pts[-1] + offset * n[-1])
    return np.array(out)


#: Corridor centre line (xy) and half width of the ``corridor`` scenario.
CORRIDOR_CENTERLINE_XY = np.array([[0.0, 0.0], [0.0, 5.0], [3.0, 8.0], [3.0, 13.0]])
CORRIDOR_HALF_WIDTH_M = 0.9


def corridor_scenario(seed: int = 0) -> Scenario:
    """A 1.8 m wide corridor (floor-to-ceiling walls, 3 m high, 0.2 m thick) with two 45 degree bends.

    Centre line (xy): (0, 0) -> (0, 5) -> (3, 8) -> (3, 13); the reference follows it at z = 1 in 12 s
    (seed unused). The walls are boxes on the miter-offset lines at +-0.9 m; walls on the outer side of a
    bend are extended by their thickness to close the corner.
    """
    z, th, height = 1.0, 0.2, 3.0
    pts = CORRIDOR_CENTERLINE_XY
    start = np.array([pts[0, 0], pts[0, 1], z])
    goal = np.array([pts[-1, 0], pts[-1, 1], z])
    P3 = np.column_stack([pts, np.full(len(pts), z)])
    reference = spline_reference(P3, 12.0)
    d = np.diff(pts, axis=0)
    turn = np.sign(d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0])  # +1 left turn at interior vertex i+1
    obstacles: list[Polytope] = []
    for side in (+1.0, -1.0):
        line = _offset_polyline(pts, side * CORRIDOR_HALF_WIDTH_M)
        for i in range(len(pts) - 1):
            # the wall on side s is on the outside of a bend that turns the other way (-s)
            ext_a = th if i > 0 and turn[i - 1] == -side else 0.0
            ext_b = th if i < len(pts) - 2 and turn[i] == -side else 0.0
            name = f"wall_{'left' if side > 0 else 'right'}{i}"
            obstacles.append(_wall_box(line[i], line[i + 1], side, th, height, ext_a, ext_b, name))
    for ob in obstacles:  # face-distance lower bound of the reference to each wall
        lb = np.max(reference.pos_enu_m @ ob.A.T - ob.b, axis=1)
        if float(np.min(lb)) < 0.4:
            raise ScenarioError(f"corridor: wall {ob.name} within {np.min(lb):.2f} m of the reference "
                                "(internal error)")
    return Scenario(
        name="corridor", seed=int(seed), obstacles=obstacles, start_enu_m=start, goal_enu_m=goal,
        reference=reference, bounds_enu_m=np.array([[-2.0, -1.0, 0.0], [5.0, 14.0, 3.0]]), time_limit_s=20.0,
        waypoints_enu_m=P3[1:-1], description="1.8 m wide corridor with two 45 degree bends, 3 m high",
    )


_BUILDERS: dict[str, Callable[[int], Scenario]] = {
    "paper": paper_scenario,
    "wall": wall_scenario,
    "gap": gap_scenario,
    "corridor": corridor_scenario,
}


def list_scenarios() -> list[str]:
    """Names accepted by :func:`make_scenario`."""
    return list(_BUILDERS)


def make_scenario(name: str, seed: int = 0) -> Scenario:
    """Build the named scenario (deterministic in ``seed``).

    Raises:
        ScenarioError: unknown name (the message lists the valid ones) or a seed that is not an integer.
    """
    if name not in _BUILDERS:
        raise ScenarioError(f"scenario: unknown name {name!r}; expected one of {', '.join(list_scenarios())}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ScenarioError(f"seed: expected an integer, got {seed!r}")
    if seed < 0:
        raise ScenarioError(f"seed: expected >= 0, got {seed}")
    return _BUILDERS[name](int(seed))

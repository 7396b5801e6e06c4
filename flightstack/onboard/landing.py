"""Landing-spot check: is the vertical descent below the vehicle free of obstacles, and where to land if not.

A multicopter's LAND mode descends straight down from where it is. Over an obstacle (a wall top, a floating
box) that lands the vehicle on it: measured in SITL, a stop request while the vehicle crossed over the
``wall`` scenario's wall made it hold above the wall and then descend onto its top. Before commanding LAND the
onboard process asks :func:`find_landing_spot` for a spot whose descent column is clear and which can be reached
in a straight line at the current altitude, and moves there first.

Swept volumes are convex: the descent column is an axis-aligned box around the body's horizontal radius plus a
clearance, from the ground up to the body's top; the transit is the convex hull of the body's bounding box at both
ends (grown by the clearance at the far end). A volume is free of an obstacle when the exact scale-based test
gives ``alpha* >= 1`` (:func:`flightstack.collision.scale.min_scale`): the two convex sets do not intersect.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightstack.collision.scale import min_scale
from flightstack.geometry import Polytope

logger = logging.getLogger(__name__)

__all__ = ["LandingSpot", "LandingSearch", "body_extent", "find_landing_spot", "onboard_landing_spot",
           "volume_blockers"]

_I3 = np.eye(3)


@dataclass(frozen=True)
class LandingSearch:
    """How :func:`find_landing_spot` searches (metres)."""

    clearance_m: float = 0.3  # extra room around the body's radius, sideways and above/below
    ground_z_m: float = 0.0  # the ground's height (ENU, local frame)
    step_m: float = 0.5  # ring spacing of the candidate spots
    max_radius_m: float = 5.0  # farthest candidate
    n_directions: int = 16  # candidates per ring

    def __post_init__(self) -> None:
        for name in ("clearance_m", "step_m", "max_radius_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0 and (v > 0 or name == "clearance_m")):
                raise ValueError(f"LandingSearch.{name}: {v!r}, expected a finite number > 0 (clearance >= 0)")
        if not (isinstance(self.ground_z_m, int | float) and math.isfinite(self.ground_z_m)):
            raise ValueError(f"LandingSearch.ground_z_m: {self.ground_z_m!r}, expected a finite number")
        if not (isinstance(self.n_directions, int) and self.n_directions >= 1):
            raise ValueError(f"LandingSearch.n_directions: {self.n_directions!r}, expected an int >= 1")


@dataclass(frozen=True)
class LandingSpot:
    """Where to land. ``pos_enu_m`` is the spot at the current altitude (fly there, then descend);
    ``relocated``: it differs from the vehicle's position; ``clear``: its descent (and transit) are free;
    ``blocked_by``: the obstacles below the vehicle's own position (empty when that was clear)."""

    pos_enu_m: tuple[float, float, float]
    relocated: bool
    clear: bool
    blocked_by: tuple[str, ...]
    message: str


def body_extent(parts: Sequence[Polytope]) -> tuple[float, float, float]:
    """``(radius_xy_m, z_low_m, z_high_m)`` of the body (union of parts in the body frame), for any yaw and small
    tilts: the largest horizontal vertex distance and the vertical extent of the vertices."""
    if not parts:
        raise ValueError("body_extent: parts is empty, expected at least one robot part")
    V = np.vstack([p.vertices() for p in parts])
    return float(np.linalg.norm(V[:, 0:2], axis=1).max()), float(V[:, 2].min()), float(V[:, 2].max())


def _column(xy: np.ndarray, z_low: float, z_high: float, half_xy: float) -> tuple[Polytope, np.ndarray]:
    """An axis-aligned box (as a robot part about its centre) and its centre."""
    c = np.array([xy[0], xy[1], 0.5 * (z_low + z_high)])
    h = (half_xy, half_xy, max(0.5 * (z_high - z_low), 1e-3))
    return Polytope.box(h, (0.0, 0.0, 0.0), name="landing-column"), c


def volume_blockers(volume: Polytope, center_enu_m: np.ndarray, obstacles: Sequence[Polytope]) -> list[int]:
    """Indices of the ``obstacles`` that intersect ``volume`` (a convex set given about its centre, placed at
    ``center_enu_m``): exact ``alpha* < 1``. Obstacles whose bounding boxes are apart are skipped."""
    lo_v, hi_v = volume.aabb()
    lo_v, hi_v = lo_v + center_enu_m, hi_v + center_enu_m
    out = []
    for j, ob in enumerate(obstacles):
        lo, hi = ob.aabb()
        if np.any(hi < lo_v) or np.any(lo > hi_v):
            continue
        if min_scale(volume, _I3, center_enu_m, ob) < 1.0:
            out.append(j)
    return out


def _descent(parts_ext: tuple[float, float, float], pos: np.ndarray, s: LandingSearch
             ) -> tuple[Polytope, np.ndarray]:
    r, _, z_hi = parts_ext
    return _column(pos[0:2], s.ground_z_m, pos[2] + z_hi + s.clearance_m, r + s.clearance_m)


def _transit(parts_ext: tuple[float, float, float], a: np.ndarray, b: np.ndarray, s: LandingSearch
             ) -> tuple[Polytope, np.ndarray]:
    """The body's bounding box swept from ``a`` to ``b``: the convex hull of the box at ``a`` (no clearance: the
    vehicle is already there) and the box grown by the clearance at ``b``."""
    r, z_lo, z_hi = parts_ext

    def corners(pad: float) -> np.ndarray:
        h = r + pad
        return np.array([[sx * h, sy * h, z] for sx in (-1, 1) for sy in (-1, 1) for z in (z_lo - pad, z_hi + pad)])

    mid = 0.5 * (a + b)
    pts = np.vstack([corners(0.0) + (a - mid), corners(s.clearance_m) + (b - mid)])
    return Polytope.hull(pts), mid


def find_landing_spot(
    parts: Sequence[Polytope],
    obstacles: Sequence[Polytope],
    pos_enu_m: Sequence[float],
    search: LandingSearch | None = None,
) -> LandingSpot:
    """A spot to land from ``pos_enu_m``: the vehicle's own position when the descent below it is clear, else the
    nearest candidate (rings of ``step_m`` up to ``max_radius_m``, ``n_directions`` each) whose descent is clear
    and whose straight transit at the current altitude is clear too. When none is, the vehicle's own position
    with ``clear=False`` (the caller decides; the message says what blocks it)."""
    s = search or LandingSearch()
    pos = np.asarray(pos_enu_m, dtype=float).reshape(-1)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise ValueError(f"find_landing_spot: pos_enu_m {pos_enu_m!r}, expected 3 finite numbers (ENU, m)")
    ext = body_extent(parts)
    obstacles = list(obstacles)
    here = tuple(float(v) for v in pos)
    vol, c = _descent(ext, pos, s)
    blockers = volume_blockers(vol, c, obstacles)
    if not blockers:
        return LandingSpot(here, False, True, (), "descent below the vehicle is clear")
    names = tuple(obstacles[j].name or f"#{j}" for j in blockers)
    n_rings = int(math.floor(s.max_radius_m / s.step_m + 1e-9))
    for k in range(1, n_rings + 1):
        radius = k * s.step_m
        for m in range(s.n_directions):
            ang = math.tau * m / s.n_directions
            cand = pos + radius * np.array([math.cos(ang), math.sin(ang), 0.0])
            vol, c = _descent(ext, cand, s)
            if volume_blockers(vol, c, obstacles):
                continue
            vol, c = _transit(ext, pos, cand, s)
            if volume_blockers(vol, c, obstacles):
                continue
            spot = tuple(float(v) for v in cand)
            return LandingSpot(spot, True, True, names,
                               f"descent blocked by {', '.join(names)}: land {radius:.1f} m away at "
                               f"({spot[0]:.2f}, {spot[1]:.2f}) instead")
    return LandingSpot(here, False, False, names,
                       f"descent blocked by {', '.join(names)} and no clear spot within {s.max_radius_m:g} m")


def onboard_landing_spot(planner: Any, obstacles: Sequence[Any], pos_enu_m: tuple[float, float, float],
                         mission_cfg: Any, ground_z_m: float, sigma_enu_m: Any = None) -> LandingSpot:
    """The onboard process's landing spot: :func:`find_landing_spot` from ``pos_enu_m`` among ``obstacles`` (polytopes,
    moving ones at their last reported pose) with the planner's body (default quadrotor body) and the clearance
    ``land_clearance_m`` plus the planner's clearance budget's estimate part (k sigma_h for the estimate's
    ``sigma_enu_m``: the descent is where the estimate says, the vehicle may be that far off; issue 17: a real PX4
    landing touched an obstacle with the estimate 0.68 m off)."""
    from flightstack.geometry.robot import quadrotor_body

    polys = [p for p in (o if isinstance(o, Polytope) else getattr(o, "polytope", None) for o in obstacles)
             if isinstance(p, Polytope)]
    parts = getattr(planner, "parts", None) or quadrotor_body()
    budget = getattr(planner, "budget", None)
    est = 0.0 if budget is None else budget.of(0.0, sigma_enu_m=sigma_enu_m).estimate_h_m
    search = LandingSearch(clearance_m=mission_cfg.land_clearance_m + est, ground_z_m=ground_z_m,
                           max_radius_m=mission_cfg.land_search_radius_m)
    spot = find_landing_spot(parts, polys, pos_enu_m, search)
    logger.info("landing spot from (%.2f, %.2f, %.2f): %s", *pos_enu_m, spot.message)
    return spot

"""Which obstacles enter the MPC problem: the sensing box around the vehicle and a nearest-first cap.

The paper's vehicle only senses obstacles inside a ``20 x 20 x 6 m`` box centred on it (world axes, ENU).
An obstacle enters when its axis-aligned bounding box overlaps the sensing box. When more than ``max_count``
obstacles are inside, the nearest ones are kept (ties broken by the index in the world list, so the selection is
deterministic).

Distance used for the ordering: ``max(face distance, AABB distance)`` from the vehicle position, both lower bounds
of the Euclidean distance to the polytope (the face distance ``max_k (c_k^T p - d_k)`` is exact when the closest
feature is a face); 0 inside.

Identity: each selected obstacle gets a key, its ``name`` when the names in the list are non-empty and unique,
otherwise ``"#<index in the world list>"``. The planner remaps its warm start (duals, multipliers, Lemke bases)
by these keys when the selection changes between MPC steps.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flightstack.geometry import Polytope

logger = logging.getLogger(__name__)

__all__ = ["ObstacleSelection", "obstacle_keys", "obstacle_distance_lb", "select_obstacles"]

PAPER_SENSING_BOX_M = (20.0, 20.0, 6.0)


@dataclass(frozen=True)
class ObstacleSelection:
    """The obstacles that enter the problem, nearest first.

    Attributes:
        indices: indices into the world list (K,), nearest first.
        keys: identity keys (K,) (names or ``#index``), same order.
        distances_m: lower-bound distance from the vehicle (K,), same order.
        n_in_box: how many obstacles overlapped the sensing box (>= K; > K when the cap dropped some).
    """

    indices: tuple[int, ...]
    keys: tuple[str, ...]
    distances_m: tuple[float, ...]
    n_in_box: int

    @property
    def n_selected(self) -> int:
        return len(self.indices)

    @property
    def n_dropped(self) -> int:
        return self.n_in_box - len(self.indices)


def obstacle_keys(obstacles: Sequence[Polytope]) -> list[str]:
    """Identity keys: names when they are all non-empty and unique, else ``#index``."""
    names = [o.name for o in obstacles]
    if all(names) and len(set(names)) == len(names):
        return list(names)
    return [f"#{j}" for j in range(len(obstacles))]


def obstacle_distance_lb(obstacle: Polytope, point_enu_m: np.ndarray) -> float:
    """Lower bound on the Euclidean distance from a point to the obstacle (0 inside)."""
    p = np.asarray(point_enu_m, dtype=float)
    face = float(np.max(obstacle.A @ p - obstacle.b))
    lo, hi = obstacle.aabb()
    box = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))
    return max(0.0, face, box)


def select_obstacles(
    obstacles: Sequence[Polytope],
    center_enu_m: np.ndarray,
    box_size_m: Sequence[float] = PAPER_SENSING_BOX_M,
    max_count: int | None = 32,
) -> ObstacleSelection:
    """Obstacles whose AABB overlaps the sensing box ``box_size_m`` centred at ``center_enu_m``, nearest first.

    Raises:
        ValueError: non-finite centre, box sizes not positive, or ``max_count < 0``.
        TypeError: an entry that is not a Polytope.
    """
    c = np.asarray(center_enu_m, dtype=float)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ValueError(f"center_enu_m: expected 3 finite numbers, got {c!r}")
    size = np.asarray(box_size_m, dtype=float)
    if size.shape != (3,) or not np.all(size > 0) or not np.all(np.isfinite(size)):
        raise ValueError(f"box_size_m: expected 3 positive sizes in metres, got {box_size_m!r}")
    if max_count is not None and max_count < 0:
        raise ValueError(f"max_count: expected >= 0 or None, got {max_count}")
    half = 0.5 * size
    for j, ob in enumerate(obstacles):
        if not isinstance(ob, Polytope):
            raise TypeError(f"obstacles[{j}]: expected a Polytope, got {type(ob).__name__}")
    keys = obstacle_keys(obstacles)
    cand: list[tuple[float, int]] = []
    for j, ob in enumerate(obstacles):
        lo, hi = ob.aabb()
        if np.all(hi >= c - half) and np.all(lo <= c + half):
            cand.append((obstacle_distance_lb(ob, c), j))
    cand.sort()
    n_in = len(cand)
    if max_count is not None and n_in > max_count:
        logger.debug("obstacle cap: %d in the sensing box, keeping the nearest %d", n_in, max_count)
        cand = cand[:max_count]
    return ObstacleSelection(
        indices=tuple(j for _, j in cand),
        keys=tuple(keys[j] for _, j in cand),
        distances_m=tuple(float(dist) for dist, _ in cand),
        n_in_box=n_in,
    )

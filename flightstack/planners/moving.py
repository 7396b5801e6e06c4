"""Moving obstacles for planners without a time-varying obstacle model: freeze them at the state time.

The proposed planner (:mod:`flightstack.planners.scale_admm`) uses the motion of a
:class:`~flightstack.planners.base.MovingObstacle` at every predicted step. The baselines (OBCA, RDA) plan around
static polytopes only; :func:`snapshot_obstacles` turns each moving obstacle into where it is at the state time
(a snapshot: the motion over the horizon is NOT modelled) and says so once per planner in the log.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from flightstack.geometry import Polytope
from flightstack.planners.base import MovingObstacle, obstacle_snapshot

logger = logging.getLogger(__name__)

__all__ = ["note_snapshots", "snapshot_obstacles"]

_LOGGED: set[str] = set()


def snapshot_obstacles(obstacles: Sequence[Polytope | MovingObstacle], t_s: float, planner: str) -> list[Polytope]:
    """``obstacles`` with every MovingObstacle frozen where it is at ``t_s`` (Polytopes unchanged); logs once per
    ``planner`` name (INFO) that moving obstacles are treated as snapshots."""
    out = [obstacle_snapshot(o, t_s) for o in obstacles]
    if planner not in _LOGGED and any(isinstance(o, MovingObstacle) and not o.is_static for o in obstacles):
        _LOGGED.add(planner)
        logger.info("%s: moving obstacles are planned around as snapshots at the state time (motion not modelled)",
                    planner)
    return out


def note_snapshots(planner: str) -> None:
    """Log once per ``planner`` name (INFO) that it plans around moving obstacles as snapshots."""
    if planner not in _LOGGED:
        _LOGGED.add(planner)
        logger.info("%s: moving obstacles are planned around as snapshots at the state time (motion not modelled)",
                    planner)

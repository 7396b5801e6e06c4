"""Where the onboard planner's obstacles come from: the mission file (static) or Zenoh snapshots (flightstack.bus)."""

from __future__ import annotations

from typing import Any

from flightstack.onboard.config import OnboardConfig


class StaticObstacles:
    """The mission file's obstacles (never stale)."""

    def __init__(self, obstacles: list) -> None:
        self._obstacles = list(obstacles)

    def obstacles(self) -> list:
        return self._obstacles

    def fresh(self) -> bool:
        return True

    def counts(self) -> dict[str, object]:
        return {"source": "mission", "n": len(self._obstacles)}

    def close(self) -> None:
        pass


class ZenohObstacles:
    """Snapshots on ``flightstack/<vehicle>/obstacles`` (flightstack.bus), stale after ``timeout_s``."""

    def __init__(self, cfg: OnboardConfig, session: Any) -> None:
        from flightstack.bus import ObstacleMap, ObstacleSubscriber

        self.timeout_s = cfg.obstacles.timeout_s
        self.session = session
        self.map = ObstacleMap(cfg.vehicle.name)
        self.sub = ObstacleSubscriber(self.session, cfg.vehicle.name, self.map)

    def obstacles(self) -> list:
        return self.map.polytopes()

    def planner_obstacles(self, t_state_s: float, wall_state_s: float) -> list:
        """The latest snapshot for the planner: obstacles without a velocity as Polytopes, moving ones (a velocity
        in the snapshot) as MovingObstacles on the planner's time axis (our state at planner time ``t_state_s``
        was measured at bus time ``wall_state_s``; the snapshot's stamp is on the bus clock)."""
        from flightstack.planners.base import MovingObstacle

        snap = self.map.snapshot
        if snap is None:
            return []
        out: list = []
        for j, o in enumerate(self.map.obstacles(wall_state_s)):
            if o.is_moving:
                out.append(MovingObstacle.from_velocity(o.polytope, t_state_s + (snap.stamp_s - wall_state_s),
                                                        o.velocity_enu_mps, o.id or f"obstacle-{j}"))
            else:
                out.append(o.polytope)
        return out

    def fresh(self) -> bool:
        return not self.map.is_stale(self.timeout_s)

    def counts(self) -> dict[str, object]:
        return {"source": "zenoh", "age_s": self.map.age_s(), **self.map.counts()}

    def close(self) -> None:
        self.sub.close()

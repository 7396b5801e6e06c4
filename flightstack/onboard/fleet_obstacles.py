"""Other vehicles of a fleet as moving obstacles for the planner.

Every vehicle publishes its state and each plan it flies on ``flightstack/<vehicle>/state|plan``
(:class:`flightstack.bus.FleetView` keeps the latest of each). :class:`FleetObstacles` turns the latest plan of
every OTHER vehicle into a :class:`~flightstack.planners.base.MovingObstacle`: an axis-aligned box
(``vehicle_half_width_m``, ``vehicle_half_height_m``) around that vehicle's centre, carried along the planned
positions (constant velocity past the plan's end). Without a fresh plan (none yet, or older than
``max_plan_age_s``) the vehicle's latest fresh state is used instead (the box moving at its velocity); with neither
it is left out. Drops are counted per vehicle and reason.

Time: plans are published with ``stamp_s`` = the bus (wall) time of their first state (``states[0]``), states with
the time they were sent. Our planner's time axis is the mission time of our own state ``t_state_s``, measured at
the wall time ``wall_state_s``; a sample at wall time ``w`` is at planner time ``t_state_s + (w - wall_state_s)``.
Both vehicles' clocks are the same wall clock (one machine in SITL; on a fleet, NTP/PTP-synchronised clocks:
a clock offset shifts the other vehicle along its path by its speed times the offset).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from typing import Any

import numpy as np

from flightstack.geometry import Polytope
from flightstack.planners.base import MovingObstacle

logger = logging.getLogger(__name__)

__all__ = ["FleetObstacles", "vehicle_box", "plan_obstacle", "state_obstacle", "obstacle_id"]


def obstacle_id(vehicle: str) -> str:
    """The obstacle id of another vehicle (the planner's warm start follows it)."""
    return f"vehicle:{vehicle}"


def vehicle_box(half_width_m: float, half_height_m: float) -> Polytope:
    """The box around a vehicle's centre, centred at the origin (translated along its path)."""
    return Polytope.box((half_width_m, half_width_m, half_height_m))


def plan_obstacle(msg: Any, box: Polytope, t_state_s: float, wall_state_s: float) -> MovingObstacle:
    """A :class:`PlanMessage` (its positions at ``stamp_s + k dt_s``, bus time) as a moving box in our planner
    time axis (see the module docstring)."""
    pos = np.asarray(msg.states, float)[:, 0:3]
    t0 = float(t_state_s) + (float(msg.stamp_s) - float(wall_state_s))
    return MovingObstacle.from_path(box, t0, float(msg.dt_s), pos, obstacle_id(msg.vehicle))


def state_obstacle(msg: Any, box: Polytope, t_state_s: float, wall_state_s: float) -> MovingObstacle:
    """A :class:`StateMessage` as a box at its position moving at its velocity, in our planner time axis."""
    t0 = float(t_state_s) + (float(msg.stamp_s) - float(wall_state_s))
    return MovingObstacle.from_velocity(box.translated(np.asarray(msg.pos_enu_m, float)), t0,
                                        np.asarray(msg.vel_enu_mps, float), obstacle_id(msg.vehicle))


class FleetObstacles:
    """The other vehicles seen by a :class:`flightstack.bus.FleetView` as moving obstacles.

    Args:
        view: a FleetView subscribed to ``state`` and ``plan`` (our own vehicle excluded).
        half_width_m, half_height_m: the box around each other vehicle's centre.
        max_age_s: plans / states received longer ago than this (monotonic, at our end) are dropped.
    """

    def __init__(self, view: Any, *, half_width_m: float, half_height_m: float, max_age_s: float) -> None:
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s: {max_age_s!r}, expected a finite number of seconds > 0")
        self.view = view
        self.box = vehicle_box(half_width_m, half_height_m)
        self.max_age_s = float(max_age_s)
        self.n_calls = 0
        self.used: Counter[str] = Counter()  # "<vehicle>/plan" or "<vehicle>/state"
        self.dropped: Counter[str] = Counter()  # "<vehicle>/stale_plan", "<vehicle>/stale_state", "<vehicle>/bad"
        self.last_ids: tuple[str, ...] = ()

    def obstacles(self, t_state_s: float, wall_state_s: float) -> list[MovingObstacle]:
        """One moving box per other vehicle with a fresh plan (else a fresh state); never raises on bad data."""
        self.n_calls += 1
        plans = self.view.plans()
        states = self.view.states()
        out: list[MovingObstacle] = []
        for v in sorted(set(plans) | set(states)):
            ob = None
            try:
                if v in plans:
                    if self.view.age_s(v, "plan") <= self.max_age_s:
                        ob = plan_obstacle(plans[v], self.box, t_state_s, wall_state_s)
                        self.used[f"{v}/plan"] += 1
                    else:
                        self._drop(v, "stale_plan")
                if ob is None and v in states:
                    if self.view.age_s(v, "state") <= self.max_age_s:
                        ob = state_obstacle(states[v], self.box, t_state_s, wall_state_s)
                        self.used[f"{v}/state"] += 1
                    else:
                        self._drop(v, "stale_state")
            except (ValueError, TypeError) as exc:  # validated on the bus already; belt and braces
                self._drop(v, "bad")
                logger.warning("fleet: vehicle %s not usable as an obstacle: %s", v, exc)
                ob = None
            if ob is not None:
                out.append(ob)
        self.last_ids = tuple(o.id for o in out)
        return out

    def _drop(self, vehicle: str, why: str) -> None:
        key = f"{vehicle}/{why}"
        self.dropped[key] += 1
        n = self.dropped[key]
        if n == 1 or n % 100 == 0:
            logger.info("fleet: %s of %s dropped (%d so far; max age %.2f s)", why.replace("_", " "), vehicle, n,
                        self.max_age_s)

    def counts(self) -> dict[str, Any]:
        return {"calls": self.n_calls, "used": dict(self.used), "dropped": dict(self.dropped),
                "n_dropped": int(sum(self.dropped.values())), "vehicles": self.view.vehicles(),
                "rejected_messages": int(getattr(self.view.stats, "n_rejected", 0))}

    def close(self) -> None:
        self.view.close()

"""Other vehicles of a fleet as moving obstacles for the planner.

Every vehicle publishes its state and each plan it flies on ``flightstack/<vehicle>/state|plan``
(:class:`flightstack.bus.FleetView` keeps the latest of each). :class:`FleetObstacles` turns the latest plan of
every OTHER vehicle into a :class:`~flightstack.planners.base.MovingObstacle`: an axis-aligned box
(``vehicle_half_width_m``, ``vehicle_half_height_m``) around that vehicle's centre, carried along the planned
positions (constant velocity past the plan's end), with ``margin_m`` (the separation the fleet keeps between
bodies) as its :attr:`~flightstack.planners.base.MovingObstacle.margin_m`: the planner keeps the margin and the
clearance, and a vehicle already inside them is checked against the box itself, so it can leave (a box as large as
box + margin would be the obstacle itself: two vehicles inside each other's deadlock). Without a fresh plan (none
yet, or older than ``max_plan_age_s``) the vehicle's latest fresh state is used instead (the box moving at its
velocity); with neither it is left out. Drops are counted per vehicle and reason.

Consistency (:meth:`FleetObstacles.recheck`): each vehicle checks its new plan against the other's plan it got when
the call started, and the other may publish a new plan meanwhile, checked against our previous one. Before a plan
is sent it is checked again against the other vehicles' latest plans if any changed; a plan that fails is not sent
(the vehicle goes on with its previous plan, which the other's new plan was checked against). A plan is then
unchecked against another only for the time between that check and the other's receipt of it (milliseconds on
loopback), not for a whole planner call (tens to hundreds of ms on a busy CPU).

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


def plan_obstacle(msg: Any, box: Polytope, t_state_s: float, wall_state_s: float,
                  margin_m: float = 0.0) -> MovingObstacle:
    """A :class:`PlanMessage` (its positions at ``stamp_s + k dt_s``, bus time) as a moving box in our planner
    time axis (see the module docstring)."""
    pos = np.asarray(msg.states, float)[:, 0:3]
    t0 = float(t_state_s) + (float(msg.stamp_s) - float(wall_state_s))
    return MovingObstacle.from_path(box, t0, float(msg.dt_s), pos, obstacle_id(msg.vehicle), margin_m=margin_m)


def state_obstacle(msg: Any, box: Polytope, t_state_s: float, wall_state_s: float,
                   margin_m: float = 0.0) -> MovingObstacle:
    """A :class:`StateMessage` as a box at its position moving at its velocity, in our planner time axis."""
    t0 = float(t_state_s) + (float(msg.stamp_s) - float(wall_state_s))
    return MovingObstacle.from_velocity(box.translated(np.asarray(msg.pos_enu_m, float)), t0,
                                        np.asarray(msg.vel_enu_mps, float), obstacle_id(msg.vehicle), margin_m)


def _same(a: MovingObstacle, b: MovingObstacle) -> bool:
    return (a.id == b.id and a.t0_s == b.t0_s and a.dt_s == b.dt_s
            and np.array_equal(a.translations_enu_m, b.translations_enu_m))


class FleetObstacles:
    """The other vehicles seen by a :class:`flightstack.bus.FleetView` as moving obstacles.

    Args:
        view: a FleetView subscribed to ``state`` and ``plan`` (our own vehicle excluded).
        half_width_m, half_height_m: the box around each other vehicle's centre.
        max_age_s: plans / states received longer ago than this (monotonic, at our end) are dropped.
        margin_m: the keep-out distance around each box (the planner's clearance comes on top).
    """

    def __init__(self, view: Any, *, half_width_m: float, half_height_m: float, max_age_s: float,
                 margin_m: float = 0.0) -> None:
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s: {max_age_s!r}, expected a finite number of seconds > 0")
        if not (math.isfinite(margin_m) and margin_m >= 0):
            raise ValueError(f"margin_m: {margin_m!r}, expected a finite distance >= 0 m")
        self.view = view
        self.box = vehicle_box(half_width_m, half_height_m)
        self.max_age_s = float(max_age_s)
        self.margin_m = float(margin_m)
        self.n_recheck = 0  # plans checked again against a newer plan of another vehicle
        self.n_withdrawn = 0  # ... and not sent: unsafe against it
        self._last: list[MovingObstacle] = []
        self.n_calls = 0
        self.used: Counter[str] = Counter()  # "<vehicle>/plan" or "<vehicle>/state"
        self.dropped: Counter[str] = Counter()  # "<vehicle>/stale_plan", "<vehicle>/stale_state", "<vehicle>/bad"
        self.last_ids: tuple[str, ...] = ()

    def obstacles(self, t_state_s: float, wall_state_s: float) -> list[MovingObstacle]:
        """One moving box per other vehicle with a fresh plan (else a fresh state); never raises on bad data."""
        self.n_calls += 1
        self._last = self._collect(t_state_s, wall_state_s, count=True)
        self.last_ids = tuple(o.id for o in self._last)
        return list(self._last)

    def recheck(self, planner: Any, plan: Any, state: Any, obstacles: list, t_state_s: float,
                wall_state_s: float) -> str | None:
        """Before ``plan`` (made by ``planner`` from ``state`` among ``obstacles``, which held this view's last
        :meth:`obstacles`) is sent: if another vehicle's plan changed since, check it again against the latest ones
        (``planner.recheck``). Returns None (send it) or why not, after ``planner.withdraw()``. Never raises: a
        failing recheck keeps the plan (the check it passed stands)."""
        check = getattr(planner, "recheck", None)
        if not callable(check):
            return None
        try:
            fresh = self._collect(t_state_s, wall_state_s, count=False)
            old = {o.id: o for o in self._last}
            changed = [o.id for o in fresh if o.id not in old or not _same(o, old[o.id])]
            if not changed:
                return None
            self.n_recheck += 1
            mine = {o.id for o in self._last}
            others = [o for o in obstacles if not (isinstance(o, MovingObstacle) and o.id in mine)]
            report = check(plan, state, others + fresh)
        except Exception:  # noqa: BLE001 - the flight loop never dies on the fleet's data
            logger.exception("fleet: recheck failed; the plan is sent as checked")
            return None
        if report.safe:
            return None
        self.n_withdrawn += 1
        withdraw = getattr(planner, "withdraw", None)
        if callable(withdraw):
            withdraw()
        if self.n_withdrawn <= 5 or self.n_withdrawn % 50 == 0:
            logger.warning("fleet: plan withdrawn (%d so far): unsafe against the newer plan of %s: %s",
                           self.n_withdrawn, ", ".join(changed), report.message)
        return f"unsafe against the newer plan of {', '.join(changed)}: {report.message}"

    def _collect(self, t_state_s: float, wall_state_s: float, *, count: bool) -> list[MovingObstacle]:
        plans = self.view.plans()
        states = self.view.states()
        out: list[MovingObstacle] = []
        for v in sorted(set(plans) | set(states)):
            ob = None
            try:
                if v in plans:
                    if self.view.age_s(v, "plan") <= self.max_age_s:
                        ob = plan_obstacle(plans[v], self.box, t_state_s, wall_state_s, self.margin_m)
                        self.used[f"{v}/plan"] += int(count)
                    elif count:
                        self._drop(v, "stale_plan")
                if ob is None and v in states:
                    if self.view.age_s(v, "state") <= self.max_age_s:
                        ob = state_obstacle(states[v], self.box, t_state_s, wall_state_s, self.margin_m)
                        self.used[f"{v}/state"] += int(count)
                    elif count:
                        self._drop(v, "stale_state")
            except (ValueError, TypeError) as exc:  # validated on the bus already; belt and braces
                if count:
                    self._drop(v, "bad")
                    logger.warning("fleet: vehicle %s not usable as an obstacle: %s", v, exc)
                ob = None
            if ob is not None:
                out.append(ob)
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
                "rechecked": self.n_recheck, "withdrawn": self.n_withdrawn,
                "n_dropped": int(sum(self.dropped.values())), "vehicles": self.view.vehicles(),
                "rejected_messages": int(getattr(self.view.stats, "n_rejected", 0))}

    def close(self) -> None:
        self.view.close()

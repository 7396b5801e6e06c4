"""The record of one lockstep flight: :class:`PlanRecord` per planning call and :class:`FlightResult` (outcome,
metrics, the ground-truth trajectory), as ``sim.lockstep.fly`` returns it and ``sim.flight_io`` saves it."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.geometry import Polytope
from sim.judge import CollisionEvent, Verdict

__all__ = ["CollisionEvent", "FlightResult", "PlanRecord"]


@dataclass(frozen=True)
class PlanRecord:
    """One planning call.

    ``t_start_s``: the tick (and the state's time); ``solve_time_s``: measured wall clock of ``plan()``;
    ``latency_s = solve_time_s * compute_scale``; ``t_apply_s``: the plant-step time it took effect (or would
    have, for a rejected plan); ``status``: a ``PlanStatus`` name, ``"REJECTED"`` (malformed) or ``"ERROR"``
    (exception); ``applied``: reached the vehicle; ``overrun``: ``latency_s > planner_period_s``.
    """

    index: int
    t_start_s: float
    solve_time_s: float
    latency_s: float
    t_apply_s: float
    status: str
    applied: bool
    overrun: bool
    iterations: int = 0
    min_alpha: float = math.inf
    n_obstacles: int = 0
    ticks_skipped: int = 0
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, "t_start_s": self.t_start_s, "solve_time_s": self.solve_time_s,
                "latency_s": self.latency_s, "t_apply_s": self.t_apply_s, "status": self.status,
                "applied": self.applied, "overrun": self.overrun, "iterations": self.iterations,
                "min_alpha": _json_float(self.min_alpha), "n_obstacles": self.n_obstacles,
                "ticks_skipped": self.ticks_skipped, "message": self.message}


def _json_float(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass
class FlightResult:
    """Outcome, metrics and the ground-truth trajectory of one lockstep flight.

    Trajectory arrays are per plant sample ``k`` (time ``t_s[k] = k / plant_rate_hz``): ``pos_enu_m (K, 3)``,
    ``quat_wxyz (K, 4)`` (body FLU -> world ENU), ``vel_enu_mps (K, 3)``, ``setpoint_pos_enu_m (K, 3)`` (the
    position setpoint applied during ``[t_k, t_k+1)``) and ``plan_index (K,)`` (index into ``plans`` of the plan
    in force then, -1 before the first one).
    """

    scenario: str
    seed: int
    planner: str
    outcome: str
    reached_goal: bool
    nav_time_s: float | None
    collision: CollisionEvent | None
    flight_time_s: float
    cost: float
    cost_state: float
    cost_input: float
    cost_weights: dict[str, list[float]]
    cost_weights_source: str
    compute_scale: float
    planner_period_s: float
    plant_rate_hz: float
    plans: list[PlanRecord]
    deadline_overruns: int
    skipped_ticks: int
    planner_errors: int
    rejected_plans: int
    final_pos_enu_m: np.ndarray
    final_goal_distance_m: float
    t_s: np.ndarray
    pos_enu_m: np.ndarray
    quat_wxyz: np.ndarray
    vel_enu_mps: np.ndarray
    setpoint_pos_enu_m: np.ndarray
    plan_index: np.ndarray
    obstacles: list[Polytope]
    robot_parts: list[Polytope]
    goal_enu_m: np.ndarray
    goal_tolerance_m: float
    start_enu_m: np.ndarray
    bounds_enu_m: np.ndarray
    reference_t_s: np.ndarray
    reference_pos_enu_m: np.ndarray
    wall_time_s: float = 0.0
    collision_samples: int = 0
    collision_cause: dict[str, Any] | None = None  # sim.collision_cause.attribute_collision of the first contact
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    @property
    def collided(self) -> bool:
        return self.collision is not None

    @property
    def timed_out(self) -> bool:
        return self.outcome == "timeout"

    @property
    def solve_times_s(self) -> np.ndarray:
        """Measured wall-clock compute time of every planning call (n_plans,)."""
        return np.array([r.solve_time_s for r in self.plans])

    @property
    def status_counts(self) -> dict[str, int]:
        return dict(Counter(r.status for r in self.plans))

    @property
    def verdict(self) -> Verdict:
        """The judge's verdict on this flight (:mod:`sim.judge`)."""
        return Verdict(outcome=self.outcome, reached_goal=self.reached_goal, nav_time_s=self.nav_time_s,
                       collision=self.collision, cost=self.cost, cost_state=self.cost_state,
                       cost_input=self.cost_input, final_goal_distance_m=self.final_goal_distance_m)

    def metrics(self) -> dict[str, Any]:
        """Scalar metrics (JSON-ready)."""
        st = self.solve_times_s
        stats: dict[str, Any] = {"n": int(st.size)}
        if st.size:
            stats.update({"median_s": float(np.median(st)), "mean_s": float(np.mean(st)),
                          "p90_s": float(np.percentile(st, 90)), "max_s": float(np.max(st)),
                          "min_s": float(np.min(st))})
        return {
            "success": self.success,
            "collision": self.collided,
            "reached_goal": self.reached_goal,
            "timeout": self.timed_out,
            "nav_time_s": self.nav_time_s,
            "flight_time_s": self.flight_time_s,
            "cost": self.cost,
            "cost_state": self.cost_state,
            "cost_input": self.cost_input,
            "final_goal_distance_m": self.final_goal_distance_m,
            "n_plans": len(self.plans),
            "status_counts": self.status_counts,
            "deadline_overruns": self.deadline_overruns,
            "skipped_ticks": self.skipped_ticks,
            "planner_errors": self.planner_errors,
            "rejected_plans": self.rejected_plans,
            "collision_samples": self.collision_samples,
            "solve_time": stats,
            "wall_time_s": self.wall_time_s,
        }

    def to_dict(self) -> dict[str, Any]:
        """The content of ``flight.json``: outcome, metrics, configuration, per-plan records."""
        return {
            "schema": "flightstack.flight/1",
            "scenario": self.scenario,
            "seed": self.seed,
            "planner": self.planner,
            "outcome": self.outcome,
            "metrics": self.metrics(),
            "collision_event": None if self.collision is None else self.collision.to_dict(),
            "collision_cause": self.collision_cause,
            "config": {
                "compute_scale": self.compute_scale,
                "planner_period_s": self.planner_period_s,
                "plant_rate_hz": self.plant_rate_hz,
                "goal_tolerance_m": self.goal_tolerance_m,
                "cost_weights": self.cost_weights,
                "cost_weights_source": self.cost_weights_source,
                **self.options,
            },
            "final_pos_enu_m": [float(v) for v in self.final_pos_enu_m],
            "solve_times_s": [float(v) for v in self.solve_times_s],
            "plans": [r.to_dict() for r in self.plans],
        }

    def summary_text(self) -> str:
        """A few lines for humans."""
        m = self.metrics()
        lines = [f"{self.scenario} seed {self.seed} planner {self.planner}: {self.outcome.upper()}"]
        if self.reached_goal:
            lines.append(f"  reached the goal at t = {self.nav_time_s:.2f} s")
        if self.collision is not None:
            c = self.collision
            lines.append(f"  collision at t = {c.t_s:.3f} s: part {c.part_name} vs obstacle {c.obstacle_name} "
                         f"(alpha* = {c.alpha:.3f}) at {np.round(c.pos_enu_m, 2).tolist()}")
        lines.append(f"  flown {self.flight_time_s:.2f} s, final distance to goal {self.final_goal_distance_m:.2f} m, "
                     f"cost {self.cost:.1f} (state {self.cost_state:.1f}, input {self.cost_input:.1f})")
        st = m["solve_time"]
        if st["n"]:
            lines.append(f"  {st['n']} plans, solve time median {1e3 * st['median_s']:.1f} ms, max "
                         f"{1e3 * st['max_s']:.1f} ms (x{self.compute_scale:g}); overruns {self.deadline_overruns}, "
                         f"skipped ticks {self.skipped_ticks}")
        lines.append(f"  statuses {m['status_counts']}; errors {self.planner_errors}, rejected {self.rejected_plans}")
        return "\n".join(lines)

    def save(self, directory: str | Path) -> Path:
        """Write ``flight.json``, ``trajectory.npz`` and ``world.json`` into ``directory`` (created)."""
        from sim.flight_io import save_flight

        return save_flight(self, directory)


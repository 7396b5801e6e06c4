"""The judge of a flown trajectory, one for the lockstep loop, SITL and the benchmark.

- Collision: the flown poses of the robot's true shape (its convex parts) against every obstacle of the world,
  by the exact scale test (:func:`flightstack.collision.first_collision`: alpha* < 1 is a collision).
- Goal: reached at the first sample within ``goal_tolerance_m`` (3-D distance); the navigation time is that
  sample's time after tracking started.
- Cost (the paper's navigation cost F): the sum over control steps ``t_k = k * period_s`` of
  ``||s_k - s_ref_k||^2_{Q_s} + ||u_k - u_hover||^2_{Q_u}``, with ``s_k = (p, v, roll, pitch, yaw)`` the true
  state (ZYX Euler angles of the true attitude), ``s_ref_k = reference.window(t_k)`` (zero roll and pitch, yaw error
  wrapped to (-pi, pi]), ``u_k`` the input the plan in force at ``t_k`` scheduled for that instant (hover before
  the first plan) and diagonal weights (the planner's, else :data:`DEFAULT_COST_WEIGHTS`). The input cost is
  measured from hover, as the planners' QP does: with a raw thrust the constant g^2 term would swamp the rest.
- Outcome: ``collision``, else ``success`` (goal reached), else ``timeout``.

The lockstep loop (``sim.lockstep``) checks collisions block by block while it flies (to stop at the first one)
with :func:`collision_event` and costs its own samples at the control steps with :func:`navigation_cost`;
:func:`judge_trajectory` judges a whole recorded trajectory (SITL, a saved flight) the same way.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from flightstack.types import INPUT_DIM, STATE_DIM, YAW

__all__ = [
    "DEFAULT_COST_WEIGHTS",
    "GRAVITY_MPS2",
    "CollisionEvent",
    "Verdict",
    "collision_event",
    "cost_weights_from_config",
    "goal_index",
    "judge_trajectory",
    "navigation_cost",
    "outcome_of",
    "quat_wxyz_to_rotation",
    "resolve_cost_weights",
    "rpy_from_quat_wxyz",
]

GRAVITY_MPS2 = 9.80665
#: Used for the navigation cost when neither the planner nor the caller provide weights.
DEFAULT_COST_WEIGHTS: dict[str, tuple[float, ...]] = {
    "Q_s": (10.0, 10.0, 10.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1),
    "Q_u": (1.0, 1.0, 0.1, 0.1),
    "u_hover": (0.0, 0.0, 0.0, GRAVITY_MPS2),
}


# ------------------------------------------------------------------------------------------ attitude
# scipy's Rotation, not flightstack.rotations: the closed-form formula differs in the last bits (~4e-16 rad),
# and a lockstep flight, closed loop through the planner, then flies a different trajectory.
def quat_wxyz_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) body -> world from quaternions (..., 4) (w, x, y, z); normalised."""
    q = np.asarray(q, dtype=float)
    xyzw = np.concatenate([q[..., 1:], q[..., :1]], axis=-1).reshape(-1, 4)
    return Rotation.from_quat(xyzw).as_matrix().reshape(q.shape[:-1] + (3, 3))


def rpy_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw) (3,) of a body -> world quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    yaw, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler("ZYX")
    return np.array([roll, pitch, yaw])


# ------------------------------------------------------------------------------------------ collision
@dataclass(frozen=True)
class CollisionEvent:
    """First collision of the flown trajectory: sample index, time, part, obstacle and alpha* (< 1)."""

    step: int
    t_s: float
    part: int
    part_name: str
    obstacle: int
    obstacle_name: str
    alpha: float
    pos_enu_m: tuple[float, float, float]

    def to_dict(self) -> dict[str, Any]:
        return {"step": self.step, "t_s": self.t_s, "part": self.part, "part_name": self.part_name,
                "obstacle": self.obstacle, "obstacle_name": self.obstacle_name, "alpha": self.alpha,
                "pos_enu_m": list(self.pos_enu_m)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CollisionEvent:
        return cls(step=int(d["step"]), t_s=float(d["t_s"]), part=int(d["part"]), part_name=str(d["part_name"]),
                   obstacle=int(d["obstacle"]), obstacle_name=str(d["obstacle_name"]), alpha=float(d["alpha"]),
                   pos_enu_m=tuple(float(v) for v in d["pos_enu_m"]))  # type: ignore[arg-type]


def collision_event(parts: Sequence[Any], obstacles: Sequence[Any], R: np.ndarray, pos_enu_m: np.ndarray,
                    t_s: Callable[[int], float], offset: int = 0) -> CollisionEvent | None:
    """The first collision of the poses ``(R[k], pos_enu_m[k])`` (rotation matrices (K, 3, 3), positions (K, 3))
    by the exact scale test, or None. ``offset``: the index of the first pose in the whole trajectory (the
    event's ``step`` counts from there); ``t_s(step)``: the time of a sample."""
    from flightstack.collision import first_collision

    if len(pos_enu_m) == 0:
        return None
    hit = first_collision(list(parts), list(obstacles), R, pos_enu_m)
    if hit is None:
        return None
    k = offset + int(hit.k)
    return CollisionEvent(step=k, t_s=float(t_s(k)), part=int(hit.part),
                          part_name=parts[hit.part].name or f"part{hit.part}", obstacle=int(hit.obstacle),
                          obstacle_name=obstacles[hit.obstacle].name or f"#{hit.obstacle}", alpha=float(hit.alpha),
                          pos_enu_m=tuple(float(v) for v in pos_enu_m[hit.k]))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------ goal, outcome
def goal_index(pos_enu_m: np.ndarray, goal_enu_m: np.ndarray, tolerance_m: float) -> int | None:
    """Index of the first position within ``tolerance_m`` of the goal (None: never)."""
    pos = np.asarray(pos_enu_m, float).reshape(-1, 3)
    idx = np.flatnonzero(np.linalg.norm(pos - np.asarray(goal_enu_m, float)[None, :], axis=1) <= tolerance_m)
    return int(idx[0]) if idx.size else None


def outcome_of(collided: bool, reached_goal: bool) -> str:
    """``collision`` beats ``success`` (goal reached) beats ``timeout``."""
    return "collision" if collided else ("success" if reached_goal else "timeout")


# ------------------------------------------------------------------------------------------ cost
def _as_diag(name: str, w: Any, n: int, error: type[Exception]) -> np.ndarray:
    a = np.asarray(w, dtype=float)
    if a.shape == (n, n):
        a = np.diag(a).copy()
    if a.shape != (n,) or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise error(f"cost_weights[{name!r}]: expected {n} finite weights >= 0 (or an (n, n) diagonal "
                    f"matrix), got {np.asarray(w).tolist()}")
    return a


def _weights_of(obj: Any) -> dict[str, np.ndarray] | None:
    for holder in (obj, getattr(obj, "qp", None), getattr(obj, "config", None), getattr(obj, "cfg", None)):
        if holder is None:
            continue
        qs, qu = getattr(holder, "Q_s", None), getattr(holder, "Q_u", None)
        if qs is not None and qu is not None:
            uh = getattr(holder, "u_hover", None)
            return {"Q_s": np.asarray(qs, float), "Q_u": np.asarray(qu, float),
                    "u_hover": np.asarray(DEFAULT_COST_WEIGHTS["u_hover"] if uh is None else uh, float)}
    return None


def resolve_cost_weights(planner: Any, cost_weights: dict | None,
                         error: type[Exception] = ValueError) -> tuple[dict[str, np.ndarray], str]:
    """The cost weights and where they came from: ``cost_weights`` ("argument"), else the ``Q_s``, ``Q_u``,
    ``u_hover`` attributes of ``planner`` or of its ``qp`` / ``config`` / ``cfg`` ("planner"), else the defaults.
    Bad weights raise ``error`` naming the key."""
    if cost_weights is not None:
        src, raw = "argument", dict(cost_weights)
    else:
        found = _weights_of(planner)
        src, raw = ("planner", found) if found is not None else ("default", dict(DEFAULT_COST_WEIGHTS))
    raw.setdefault("u_hover", DEFAULT_COST_WEIGHTS["u_hover"])
    unknown = set(raw) - {"Q_s", "Q_u", "u_hover"}
    if unknown or "Q_s" not in raw or "Q_u" not in raw:
        raise error(f"cost_weights: expected keys 'Q_s', 'Q_u' (and optional 'u_hover'), got {sorted(raw)}")
    w = {"Q_s": _as_diag("Q_s", raw["Q_s"], STATE_DIM, error), "Q_u": _as_diag("Q_u", raw["Q_u"], INPUT_DIM, error)}
    uh = np.asarray(raw["u_hover"], float)
    if uh.shape != (INPUT_DIM,) or not np.all(np.isfinite(uh)):
        raise error(f"cost_weights['u_hover']: expected {INPUT_DIM} finite numbers, got {uh.tolist()}")
    w["u_hover"] = uh
    return w, src


def cost_weights_from_config(planner_cfg: dict[str, Any] | None) -> dict[str, np.ndarray]:
    """Weights from a planner's config dict (its ``Q_s`` / ``Q_u`` lists where they have the right length), else
    the defaults (the onboard summary's ``planner_config``)."""
    w = {k: np.asarray(v, float) for k, v in DEFAULT_COST_WEIGHTS.items()}
    for k in ("Q_s", "Q_u"):
        if planner_cfg and planner_cfg.get(k) is not None and len(planner_cfg[k]) == len(w[k]):
            w[k] = np.asarray(planner_cfg[k], float)
    return w


def navigation_cost(t_mission_s: Sequence[float], pos_enu_m: Sequence[np.ndarray], vel_enu_mps: Sequence[np.ndarray],
                    quat_wxyz: Sequence[np.ndarray], inputs: Sequence[np.ndarray], reference: Any,
                    weights: dict[str, np.ndarray], period_s: float) -> tuple[float, float]:
    """``(state cost, input cost)`` summed over the control steps given: their mission times, true states and the
    inputs in force (see the module docstring)."""
    cs = cu = 0.0
    for i in range(len(t_mission_s)):
        s = np.concatenate([pos_enu_m[i], vel_enu_mps[i], rpy_from_quat_wxyz(quat_wxyz[i])])
        e = s - reference.window(float(t_mission_s[i]), period_s, 1)[0]
        e[YAW] = math.remainder(float(e[YAW]), math.tau)
        cs += float(np.sum(weights["Q_s"] * e * e))
        du = np.asarray(inputs[i], float) - weights["u_hover"]
        cu += float(np.sum(weights["Q_u"] * du * du))
    return cs, cu


def _interp_rows(t_query: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_query, t, x[:, i]) for i in range(x.shape[1])], axis=1)


# ------------------------------------------------------------------------------------------ a whole flight
@dataclass(frozen=True)
class Verdict:
    """The judgement of one flown trajectory (times in seconds after tracking started)."""

    outcome: str
    reached_goal: bool
    nav_time_s: float | None
    collision: CollisionEvent | None
    cost: float
    cost_state: float
    cost_input: float
    final_goal_distance_m: float | None

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    def record(self) -> dict[str, Any]:
        """The judgement's keys of a benchmark / flight record."""
        return {"success": self.success, "collision": self.collision is not None,
                "reached_goal": bool(self.reached_goal), "timeout": self.outcome == "timeout",
                "outcome": self.outcome, "nav_time_s": self.nav_time_s, "cost": float(self.cost),
                "cost_state": float(self.cost_state), "cost_input": float(self.cost_input),
                "final_goal_distance_m": self.final_goal_distance_m,
                "collision_event": None if self.collision is None else self.collision.to_dict()}


def judge_trajectory(t_s: np.ndarray, pos_enu_m: np.ndarray, quat_wxyz: np.ndarray, vel_enu_mps: np.ndarray, *,
                     parts: Sequence[Any], obstacles: Sequence[Any], goal_enu_m: np.ndarray,
                     goal_tolerance_m: float, reference: Any, weights: dict[str, np.ndarray],
                     track_t0_s: float | None = 0.0, period_s: float = 0.1, cost_until_s: float | None = None,
                     input_at: Callable[[float], np.ndarray] | None = None) -> Verdict:
    """Judge a whole flown trajectory (the module docstring's rules).

    ``t_s`` (K,) is the trajectory's clock; ``track_t0_s`` the time on it at which tracking (mission time 0)
    started (None: unknown, then no navigation time and a NaN cost). The cost runs over the control steps
    ``k * period_s`` of mission time up to the navigation time (else ``cost_until_s``, else the end), within the
    trajectory; the state at a step is the sample at that instant where there is one (within 1e-9 s), else
    linearly interpolated. ``input_at(t_mission_s)`` is the input in force at a step (default hover).
    """
    t = np.asarray(t_s, float)
    pos = np.asarray(pos_enu_m, float).reshape(-1, 3)
    quat = np.asarray(quat_wxyz, float).reshape(-1, 4)
    vel = np.asarray(vel_enu_mps, float).reshape(-1, 3)
    coll = None
    if len(t):
        coll = collision_event(parts, obstacles, quat_wxyz_to_rotation(quat), pos, lambda k: float(t[k]))
    goal = np.asarray(goal_enu_m, float)
    k_goal = goal_index(pos, goal, goal_tolerance_m) if len(t) else None
    nav_time = float(t[k_goal] - track_t0_s) if (k_goal is not None and track_t0_s is not None) else None
    final_d = float(np.linalg.norm(pos[-1] - goal)) if len(t) else None
    cs = cu = math.nan
    if track_t0_s is not None and len(t):
        t_end = nav_time if nav_time is not None else (cost_until_s if cost_until_s is not None
                                                       else float(t[-1] - track_t0_s))
        tk = np.arange(0.0, max(t_end, 0.0) + 1e-9, period_s)
        ta = tk + track_t0_s
        ok = ta <= t[-1]
        tk, ta = tk[ok], ta[ok]
        j = np.clip(np.searchsorted(t, ta), 0, len(t) - 1)
        j_lo = np.clip(j - 1, 0, len(t) - 1)
        j = np.where(np.abs(t[j_lo] - ta) < np.abs(t[j] - ta), j_lo, j)
        exact = np.abs(t[j] - ta) <= 1e-9
        P, V, Q = _interp_rows(ta, t, pos), _interp_rows(ta, t, vel), _interp_rows(ta, t, quat)
        tm = np.where(exact, t[j] - track_t0_s, tk)
        P[exact], V[exact], Q[exact] = pos[j[exact]], vel[j[exact]], quat[j[exact]]
        hover = np.asarray(weights["u_hover"], float)
        U = [hover if input_at is None else np.asarray(input_at(float(x)), float) for x in tm]
        cs, cu = navigation_cost(tm, P, V, Q, U, reference, weights, period_s)  # rpy normalises Q
    return Verdict(outcome=outcome_of(coll is not None, k_goal is not None), reached_goal=k_goal is not None,
                   nav_time_s=nav_time, collision=coll, cost=cs + cu, cost_state=cs, cost_input=cu,
                   final_goal_distance_m=final_d)

"""The clearance budget (issue 18): how far a plan must stay from the obstacles because the vehicle is not where the
plan is.

Per plan, horizontally and vertically (metres):

    clearance = base + tracking + estimate + latency
    tracking  = a + b |v| + c |acc|          (a tracking-error bound, fitted by tools/fit_clearance.py)
    estimate  = k sigma                      (the autopilot's position standard deviation, per axis; configured
                                              where it sends none)
    latency   = min(expected latency * (gain |v0| + mover_gain |v_mover|), latency_max)

``|v|`` is the speed the vehicle flies while the plan is computed and taken over (the larger of the measured speed
and the previous plan's fastest), ``|v0|`` the measured speed (a vehicle blocked in front of an obstacle pays for
the speed it has, not for the reference's), ``|acc|`` the previous plan's largest acceleration, ``|v_mover|`` the
fastest moving obstacle's speed: the vehicle's own part is a fit (gain 0.2: the plant follows the old plan, close
to the new one), a moving obstacle's is its whole displacement during the latency (mover_gain 1: it does not wait
for our plan; another vehicle may change its own plan meanwhile). The latency part
is capped: on a loaded machine a slow call must not grow the clearance without bound (a larger clearance rejects
more plans, which costs more checks and slows the next call). Obstacles are grown by the clearance ellipsoid (horizontal
semi-axis ``h``, vertical ``v``): face ``i`` moves out by its support ``sqrt(h^2 (n_x^2 + n_y^2) + v^2 n_z^2)``,
which contains the Minkowski sum of the obstacle and that ellipsoid. The optimizer plans around the grown
obstacles and the exact check tests them, so an accepted plan keeps the clearance at every checked pose.

Values are rounded UP to ``resolution_m`` so that the grown shapes (their vertices) can be cached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightstack.geometry import Polytope

__all__ = ["Clearance", "ClearanceBudget", "face_growth", "grow_polytope"]


@dataclass(frozen=True)
class Clearance:
    """One plan's clearance: ``horizontal_m`` / ``vertical_m`` (rounded up) and the terms they came from."""

    horizontal_m: float
    vertical_m: float
    tracking_m: float = 0.0
    estimate_h_m: float = 0.0
    estimate_v_m: float = 0.0
    latency_m: float = 0.0
    speed_mps: float = 0.0

    @property
    def zero(self) -> bool:
        return self.horizontal_m <= 0.0 and self.vertical_m <= 0.0

    def info(self) -> dict[str, float]:
        """The plan record's fields."""
        return {"clearance_h_m": self.horizontal_m, "clearance_v_m": self.vertical_m,
                "clearance_tracking_m": round(self.tracking_m, 4),
                "clearance_estimate_h_m": round(self.estimate_h_m, 4),
                "clearance_estimate_v_m": round(self.estimate_v_m, 4),
                "clearance_latency_m": round(self.latency_m, 4), "clearance_speed_mps": round(self.speed_mps, 3)}


NO_CLEARANCE = Clearance(0.0, 0.0)


def _up(x: float, res: float) -> float:
    return 0.0 if x <= 0.0 else round(math.ceil(x / res - 1e-9) * res, 6)


@dataclass(frozen=True)
class ClearanceBudget:
    """The budget's coefficients (module docstring). ``base_m``: a fixed part (the old ``safety_inflation_m``)."""

    base_m: float = 0.0
    tracking_a_m: float = 0.0
    tracking_b_s: float = 0.0
    tracking_c_s2: float = 0.0
    estimate_k: float = 2.0
    estimate_sigma_h_m: float = 0.0
    estimate_sigma_v_m: float = 0.0
    latency_gain: float = 0.0
    latency_max_m: float = math.inf
    latency_mover_gain: float = 0.0
    resolution_m: float = 0.01

    @classmethod
    def from_config(cls, config: Any) -> ClearanceBudget:
        """The budget of a :class:`~flightstack.planners.supervisor.SupervisorConfig` (``safety_inflation_m`` and
        the ``clearance_*`` fields)."""
        return cls(config.safety_inflation_m, config.clearance_tracking_a_m, config.clearance_tracking_b_s,
                   config.clearance_tracking_c_s2, config.clearance_estimate_k, config.clearance_estimate_sigma_h_m,
                   config.clearance_estimate_sigma_v_m, config.clearance_latency_gain,
                   config.clearance_latency_max_m, config.clearance_latency_mover_gain)

    def of(self, speed_mps: float, accel_mps2: float = 0.0, latency_s: float = 0.0,
           sigma_enu_m: np.ndarray | None = None, mover_speed_mps: float = 0.0,
           latency_speed_mps: float | None = None) -> Clearance:
        """The clearance for a plan at ``speed_mps`` with ``accel_mps2``, expected ``latency_s``, the estimate's
        standard deviations ``sigma_enu_m (3,)`` (None or non-finite: the configured ones) and the fastest moving
        obstacle's ``mover_speed_mps`` (it moves during the latency too); ``latency_speed_mps``: the vehicle's speed
        during the latency (None: ``speed_mps``)."""
        v, acc, lat, mv = (max(0.0, float(x)) if math.isfinite(x) else 0.0
                           for x in (speed_mps, accel_mps2, latency_s, mover_speed_mps))
        lv = v if latency_speed_mps is None or not math.isfinite(latency_speed_mps) else max(0.0, latency_speed_mps)
        sh, sv = self.estimate_sigma_h_m, self.estimate_sigma_v_m
        if sigma_enu_m is not None:
            s = np.asarray(sigma_enu_m, dtype=float).reshape(-1)
            if s.shape == (3,) and np.all(np.isfinite(s)) and np.all(s >= 0):
                sh, sv = float(max(s[0], s[1])), float(s[2])
        track = self.tracking_a_m + self.tracking_b_s * v + self.tracking_c_s2 * acc
        lat_m = min(lat * (self.latency_gain * lv + self.latency_mover_gain * mv), self.latency_max_m)
        eh, ev = self.estimate_k * sh, self.estimate_k * sv
        res = self.resolution_m
        return Clearance(_up(self.base_m + track + lat_m + eh, res), _up(self.base_m + track + lat_m + ev, res),
                         track, eh, ev, lat_m, v)

    def for_plan(self, s0: np.ndarray, prev_states: np.ndarray | None, dt_s: float, latency_s: float,
                 sigma_enu_m: np.ndarray | None, mover_speed_mps: float = 0.0) -> Clearance:
        """The clearance of a plan from ``s0 (9,)``: speed the larger of the measured one and the fastest of the
        previous plan's ``prev_states (K, 9)`` (what the vehicle flies until this plan takes over; steps of ``dt_s``;
        None: the measured speed alone), acceleration the largest of the previous plan's (None: 0), latency speed the
        measured one."""
        v0 = float(np.linalg.norm(s0[3:6]))
        speed, acc = v0, 0.0
        if prev_states is not None and prev_states.shape[0] > 1:
            speed = max(v0, float(np.max(np.linalg.norm(prev_states[:, 3:6], axis=1))))
            acc = float(np.max(np.linalg.norm(np.diff(prev_states[:, 3:6], axis=0), axis=1))) / dt_s
        return self.of(speed, acc, latency_s, sigma_enu_m, mover_speed_mps, latency_speed_mps=v0)


def face_growth(normals: np.ndarray, horizontal_m: float, vertical_m: float) -> np.ndarray:
    """How far the clearance ellipsoid (semi-axes h, h, v) pushes out faces of unit ``normals (..., 3)``:
    ``sqrt(h^2 (n_x^2 + n_y^2) + v^2 n_z^2)``, shape ``(...)``."""
    n = np.asarray(normals, dtype=float)
    return np.sqrt(horizontal_m ** 2 * (n[..., 0] ** 2 + n[..., 1] ** 2) + vertical_m ** 2 * n[..., 2] ** 2)


def grow_polytope(obstacle: Polytope, horizontal_m: float, vertical_m: float) -> Polytope:
    """``obstacle`` with each face pushed out by :func:`face_growth`: it contains the Minkowski sum of the obstacle
    and the ellipsoid of semi-axes (h, h, v)."""
    A = np.asarray(obstacle.A)
    grow = face_growth(A, horizontal_m, vertical_m)
    return Polytope._trusted(np.array(A), np.asarray(obstacle.b) + grow, np.asarray(obstacle.center), obstacle.name)

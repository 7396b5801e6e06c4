"""The floor: no planned state puts the vehicle's lowest body point below ``ground_z_m + ground_clearance_m``.

One :class:`Floor` per supervised planner (:class:`~flightstack.planners.supervisor.SupervisorConfig` fields
``ground_z_m``, ``ground_clearance_m``), used twice:

1. **In the optimizers' bounds** (:meth:`Floor.com_lower_bounds`): a lower bound on the planned centre-of-mass
   height per predicted step ``t = 1..T``, ``z_t >= level + drop_max`` with ``level = ground_z_m +
   ground_clearance_m`` and ``drop_max`` the deepest any body vertex can sit below the centre of mass at an attitude
   within the model's roll/pitch bounds (:func:`max_drop_m`; about 0.19 m for the default quadrotor body). A box
   bound on a linear state, so it is exact in every optimizer's QP/NLP. **Below the floor** (takeoff from the
   ground, a landing, a vehicle pushed down), the bound would make the QP infeasible; it is then relaxed per step to
   the height a vertical braking from the measured state reaches by that step (deceleration ``brake_mps2``, the
   vehicle's own climb is never restricted): ``z_t >= min(level + drop_max, z_0 + b_t)``, ``b_t <= 0`` the braking
   drop (0 at rest or climbing). So a vehicle below the floor may stay where it is or climb, never sink further.
2. **In the exact acceptance check** (:meth:`Floor.check`): the exact lowest body point ``min_v (p + R v)_z`` over
   every vertex of every part (the minimum of a linear function over a convex part is at a vertex) at every
   checked pose (samples and the check's interpolated sub-steps), against ``level``. When the checked
   trajectory starts with the lowest point below ``level``, the requirement at step t is relaxed to what the bound
   above guarantees (``min(level, z_0 + b_t - drop_max)`` less ``relax_tol_m`` for the rollout's deviation from the
   linearised QP); otherwise it is ``level``, strictly.

Per plan the clearance is at least the plan's vertical clearance (the budget's, :meth:`Floor.with_clearance_at_least`):
an estimate that may be that far too high must not put the body into the ground, as obstacles are grown by it.

Core module: numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["Floor", "FloorReport", "lowest_points_m", "max_drop_m", "state_lower_bounds"]


def max_drop_m(vertices_body_m: np.ndarray, max_roll_rad: float, max_pitch_rad: float) -> float:
    """How far below the centre of mass (body origin) a body vertex can be at any attitude with ``|roll| <=
    max_roll_rad`` and ``|pitch| <= max_pitch_rad`` (any yaw): ``max_v max_n -(n . v)`` over the up vectors ``n``
    (in the body frame) within the tilt cone of half-angle ``acos(cos(max_roll) cos(max_pitch))`` (which contains
    every such attitude's). Per vertex: ``|v|`` when ``-v`` lies in the cone, else ``|v| cos(beta - cone)`` with
    ``beta`` the angle of ``-v`` from the body's up axis. Conservative (a cone around the box of attitudes), exact
    at zero tilt."""
    V = np.asarray(vertices_body_m, dtype=float).reshape(-1, 3)
    cone = math.acos(min(1.0, max(-1.0, math.cos(max_roll_rad) * math.cos(max_pitch_rad))))
    w = -V
    r = np.linalg.norm(w, axis=1)
    beta = np.arccos(np.clip(w[:, 2] / np.maximum(r, 1e-300), -1.0, 1.0))
    d = np.where(beta <= cone, r, r * np.cos(np.minimum(beta - cone, math.pi)))
    return float(max(d.max(), -float(V[:, 2].min()), 0.0)) if V.size else 0.0


def state_lower_bounds(z_min_m: np.ndarray | None, n_s: int = 9, z_index: int = 2) -> np.ndarray | None:
    """Per-step state lower bounds ``(T, n_s)`` for a QP: ``-inf`` except the height column, ``z_min_m (T,)``
    (None: None)."""
    if z_min_m is None:
        return None
    z = np.asarray(z_min_m, dtype=float)
    out = np.full((z.shape[0], n_s), -math.inf)
    out[:, z_index] = z
    return out


def lowest_points_m(states: np.ndarray, vertices_body_m: np.ndarray) -> np.ndarray:
    """The height of the lowest body vertex at each state ``(n, 9)`` -> ``(n,)``: ``min_v p_z + (R v)_z`` with the
    third row of ``R = Rz(yaw) Ry(pitch) Rx(roll)``, ``(-sin pitch, cos pitch sin roll, cos pitch cos roll)`` (yaw
    does not change heights)."""
    s = np.asarray(states, dtype=float)
    roll, pitch = s[:, 6], s[:, 7]
    r3 = np.stack([-np.sin(pitch), np.cos(pitch) * np.sin(roll), np.cos(pitch) * np.cos(roll)], axis=1)  # (n, 3)
    V = np.asarray(vertices_body_m, dtype=float).reshape(-1, 3)
    return s[:, 2] + (r3 @ V.T).min(axis=1)


@dataclass(frozen=True)
class FloorReport:
    """The floor test of one trajectory: ``safe``, ``margin_m`` (the smallest lowest-point height above the required
    one over steps ``1..T``; negative: below), ``margin_steps (T+1,)`` per step (the minimum over the poses in
    ``(t-1, t]``), ``worst_step``, ``relaxed`` (the trajectory started below the floor) and ``message``."""

    safe: bool
    margin_m: float
    margin_steps: np.ndarray
    worst_step: int
    relaxed: bool
    message: str


@dataclass(frozen=True)
class Floor:
    """The floor of one planner (module docstring). ``vertices_body_m (K, 3)``: every part's vertices in the body
    frame; ``drop_max_m``: :func:`max_drop_m` at the model's roll/pitch bounds."""

    ground_z_m: float
    clearance_m: float
    vertices_body_m: np.ndarray = field(repr=False)
    drop_max_m: float
    brake_mps2: float = 2.0
    qp_margin_m: float = 0.01
    relax_tol_m: float = 0.02

    @staticmethod
    def of(ground_z_m: float, clearance_m: float, vertices_body_m: np.ndarray, max_roll_rad: float,
           max_pitch_rad: float) -> Floor:
        V = np.asarray(vertices_body_m, dtype=float).reshape(-1, 3)
        return Floor(float(ground_z_m), float(clearance_m), V, max_drop_m(V, max_roll_rad, max_pitch_rad))

    def with_clearance_at_least(self, clearance_m: float) -> Floor:
        """This floor with its clearance raised to ``clearance_m`` where that is larger (a plan's vertical clearance:
        the vehicle may be that far below its estimate); itself otherwise."""
        if not clearance_m > self.clearance_m:
            return self
        return replace(self, clearance_m=float(clearance_m))

    @property
    def level_m(self) -> float:
        """The lowest body point stays at or above this height."""
        return self.ground_z_m + self.clearance_m

    @property
    def com_floor_m(self) -> float:
        """The centre-of-mass height that keeps every attitude within the bounds above :attr:`level_m`."""
        return self.level_m + self.drop_max_m

    def braking_drop_m(self, vz0_mps: float, t_s: np.ndarray) -> np.ndarray:
        """The lowest height change by each time ``t_s`` of a vertical braking at ``brake_mps2`` from ``vz0_mps``
        (``<= 0``; 0 at rest or climbing)."""
        t = np.asarray(t_s, dtype=float)
        v = min(0.0, float(vz0_mps))
        t_stop = -v / self.brake_mps2
        tc = np.minimum(t, t_stop)
        return v * tc + 0.5 * self.brake_mps2 * tc * tc

    def com_lower_bounds(self, s0: np.ndarray, horizon: int, dt_s: float) -> np.ndarray:
        """Lower bounds ``(T,)`` on the planned centre-of-mass height at steps ``t = 1..T`` from the state ``s0``:
        ``min(com_floor_m + qp_margin_m, z_0 + braking drop)``."""
        t = dt_s * np.arange(1, horizon + 1)
        relaxed = float(s0[2]) + self.braking_drop_m(float(s0[5]), t)
        return np.minimum(self.com_floor_m + self.qp_margin_m, relaxed)

    def check(self, states: np.ndarray, dt_s: float, substeps: int = 1) -> FloorReport:
        """The exact floor test of ``states (T+1, 9)`` (row 0: where the trajectory starts), every ``substeps``
        poses per step linearly interpolated as the exact alpha* check interpolates them."""
        s = np.asarray(states, dtype=float)
        n_t = s.shape[0]
        if substeps > 1 and n_t > 1:
            w = np.arange(1, substeps + 1, dtype=float) / substeps
            fine = s[:-1, None, :] + w[None, :, None] * (s[1:, None, :] - s[:-1, None, :])
            poses = np.concatenate([s[:1], fine.reshape(-1, 9)], axis=0)
        else:
            substeps = 1
            poses = s
        low = lowest_points_m(poses, self.vertices_body_m)
        # per step: the lowest pose of the interval (t-1, t] (step 0: the start)
        low_steps = np.concatenate([low[:1], low[1:].reshape(n_t - 1, substeps).min(axis=1)])
        relaxed = bool(low[0] < self.level_m)
        need = np.full(n_t, self.level_m)
        if relaxed:
            drop = self.braking_drop_m(float(s[0, 5]), dt_s * np.arange(n_t))
            need = np.minimum(need, float(s[0, 2]) + drop - self.drop_max_m - self.relax_tol_m)
        margin_steps = low_steps - need
        k = int(np.argmin(margin_steps[1:])) + 1 if n_t > 1 else 0
        m = float(margin_steps[k])
        safe = bool(m >= -1e-9)
        what = "above" if m >= 0 else "BELOW"
        msg = (f"floor: lowest body point {abs(m):.3f} m {what} the floor ({self.level_m:.2f} m = ground "
               f"{self.ground_z_m:.2f} + clearance {self.clearance_m:.2f}) at step {k}"
               + (" (started below it: relaxed to no further descent)" if relaxed else ""))
        return FloorReport(safe, m, margin_steps, k, relaxed, msg)

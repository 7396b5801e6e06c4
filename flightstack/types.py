"""Types shared by the core and the adapters: plans, setpoints, references, vehicle states.

State layout used by the prediction model and every plan: ``s = (p_enu (3), v_enu (3), roll, pitch, yaw)``
(9 entries, metres, m/s, radians; attitude as ZYX Euler angles of the FLU body in the ENU world). Inputs
``u = (roll_cmd, pitch_cmd, yaw_rate_cmd, thrust_acc)`` (rad, rad, rad/s, m/s^2 mass-normalised thrust).

This module imports numpy only: ``link/``, ``bus/``, the mock autopilots and the planners all depend on it,
never on each other for these types.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

STATE_DIM = 9
INPUT_DIM = 4
# Indices into the state vector.
POS = slice(0, 3)
VEL = slice(3, 6)
ROLL, PITCH, YAW = 6, 7, 8
NAN3 = (math.nan, math.nan, math.nan)


# how far before its start a plan's first state is carried back (Plan.setpoint_at): a latency-compensated plan
# arriving earlier than expected
MAX_EARLY_S = 0.5


class PlanStatus(enum.IntEnum):
    """Outcome of one planning call."""

    CONVERGED = 0  # ADMM met its primal/dual stopping criteria
    MAX_ITERATIONS = 1  # iteration cap reached; best iterate returned, checked safe
    DEADLINE = 2  # compute budget ran out; best iterate returned, checked safe
    FALLBACK_SHIFTED = 3  # the new plan was unsafe or failed; previous plan shifted by one step
    FALLBACK_BRAKE = 4  # no safe plan: braking trajectory
    FAILED = 5  # nothing usable (should not reach the vehicle)
    TRUNCATED = 6  # the new plan up to its last safe step (at least half the horizon), then a braking tail

    @property
    def is_fallback(self) -> bool:
        return self in (PlanStatus.FALLBACK_SHIFTED, PlanStatus.FALLBACK_BRAKE, PlanStatus.FAILED)


@dataclass(frozen=True)
class TrajectorySetpoint:
    """A setpoint with PX4 ``TrajectorySetpoint`` semantics in ENU; NaN entries are "not set"."""

    pos_enu_m: tuple[float, float, float] = NAN3
    vel_enu_mps: tuple[float, float, float] = NAN3
    acc_enu_mps2: tuple[float, float, float] = NAN3
    yaw_rad: float = math.nan
    yaw_rate_radps: float = math.nan

    @staticmethod
    def hold(pos_enu_m: np.ndarray, yaw_rad: float) -> TrajectorySetpoint:
        """Hold a position at zero velocity."""
        p = np.asarray(pos_enu_m, dtype=float)
        return TrajectorySetpoint(
            pos_enu_m=(float(p[0]), float(p[1]), float(p[2])),
            vel_enu_mps=(0.0, 0.0, 0.0),
            acc_enu_mps2=(0.0, 0.0, 0.0),
            yaw_rad=float(yaw_rad),
        )


@dataclass(frozen=True)
class VehicleState:
    """Estimated vehicle state handed to a planner (ENU world, FLU body)."""

    t_s: float
    pos_enu_m: np.ndarray  # (3,)
    vel_enu_mps: np.ndarray  # (3,)
    rpy_rad: np.ndarray  # (3,) roll, pitch, yaw (ZYX Euler)
    # (3,) the estimate's position standard deviations (m, ENU axes) where the autopilot reports them; None: unknown
    pos_sigma_enu_m: np.ndarray | None = None

    def as_vector(self) -> np.ndarray:
        """The 9-entry model state ``(p, v, roll, pitch, yaw)``."""
        return np.concatenate(
            [np.asarray(self.pos_enu_m, float), np.asarray(self.vel_enu_mps, float), np.asarray(self.rpy_rad, float)]
        )


@dataclass(frozen=True)
class Reference:
    """A sampled reference trajectory: ``t_s (K,)``, ``pos_enu_m (K, 3)``, ``vel_enu_mps (K, 3)``, ``yaw_rad (K,)``.

    Beyond its last sample the reference holds the final position at zero velocity.
    """

    t_s: np.ndarray
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    yaw_rad: np.ndarray

    def __post_init__(self) -> None:
        k = len(self.t_s)
        for name, arr, shape in (
            ("pos_enu_m", self.pos_enu_m, (k, 3)),
            ("vel_enu_mps", self.vel_enu_mps, (k, 3)),
            ("yaw_rad", self.yaw_rad, (k,)),
        ):
            if np.shape(arr) != shape:
                raise ValueError(f"Reference.{name}: shape {np.shape(arr)}, expected {shape}")
        if k < 1 or not np.all(np.diff(self.t_s) > 0):
            raise ValueError("Reference.t_s: expected at least one sample and strictly increasing times")

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def window(self, t0_s: float, dt_s: float, n: int) -> np.ndarray:
        """Reference states ``(n, 9)`` at ``t0 + k dt``: position, velocity, zero roll/pitch, yaw."""
        t = t0_s + dt_s * np.arange(n)
        out = np.zeros((n, STATE_DIM))
        tc = np.clip(t, self.t_s[0], self.t_s[-1])
        for a in range(3):
            out[:, a] = np.interp(tc, self.t_s, self.pos_enu_m[:, a])
            out[:, 3 + a] = np.interp(tc, self.t_s, self.vel_enu_mps[:, a])
        out[t > self.t_s[-1], 3:6] = 0.0
        out[:, YAW] = np.interp(tc, self.t_s, np.unwrap(self.yaw_rad))
        return out


@dataclass
class Plan:
    """A planner's answer: predicted states ``(T+1, 9)`` from ``t0_s`` at ``dt_s`` and inputs ``(T, 4)``."""

    t0_s: float
    dt_s: float
    states: np.ndarray
    inputs: np.ndarray
    status: PlanStatus
    iterations: int = 0
    residuals: dict[str, float] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)  # dual, state, multiplier, total
    n_lcps: int = 0
    min_alpha: float = math.inf
    message: str = ""
    # factors in [0, 1] on the feed-forward that setpoint_at sends (None: 1): (T+1, 2) velocity and acceleration per
    # step, or (T+1,) one for both; set by the onboard link-loss guard (flightstack.onboard.link_loss_guard) where a
    # frozen setpoint would drift unsafely
    feedforward_scale: np.ndarray | None = None
    # diagnostics of the call (obstacle keys, solver counters, tracking cost, ...): what each planner reports
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return int(self.inputs.shape[0])

    def setpoint_at(self, t_s: float) -> TrajectorySetpoint:
        """The plan interpolated at ``t_s`` as a position/velocity/acceleration/yaw setpoint.

        Before ``t0`` (a plan made from a state predicted ahead, arriving early) the first state is carried back
        at its velocity, at most :data:`MAX_EARLY_S` (where the vehicle is, not a jump ahead to the first state);
        after the horizon the last state is held at zero velocity. With :attr:`feedforward_scale`, velocity and
        acceleration are multiplied by the interval's smaller factors.
        """
        k_f = (t_s - self.t0_s) / self.dt_s
        n = self.states.shape[0]
        if k_f >= n - 1:
            s = self.states[-1]
            return TrajectorySetpoint.hold(s[POS], float(s[YAW]))
        early_s = max(0.0, min(self.t0_s - t_s, MAX_EARLY_S))
        k_f = max(k_f, 0.0)
        k = int(math.floor(k_f))
        a = k_f - k
        s0, s1 = self.states[k], self.states[k + 1]
        pos = (1 - a) * s0[POS] + a * s1[POS] - early_s * s0[VEL]
        vel = (1 - a) * s0[VEL] + a * s1[VEL]
        acc = (s1[VEL] - s0[VEL]) / self.dt_s
        if self.feedforward_scale is not None:
            f = np.asarray(self.feedforward_scale, dtype=float)
            c = np.minimum(f[k], f[k + 1]).reshape(-1)  # (1,) or (2,)
            vel, acc = float(c[0]) * vel, float(c[-1]) * acc
        yaw0, yaw1 = float(s0[YAW]), float(s1[YAW])
        dyaw = math.remainder(yaw1 - yaw0, math.tau)
        return TrajectorySetpoint(
            pos_enu_m=tuple(float(x) for x in pos),
            vel_enu_mps=tuple(float(x) for x in vel),
            acc_enu_mps2=tuple(float(x) for x in acc),
            yaw_rad=math.remainder(yaw0 + a * dyaw, math.tau),
            yaw_rate_radps=dyaw / self.dt_s,
        )



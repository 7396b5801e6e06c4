"""Planner protocol and the data every planner takes and returns.

State layout used by the prediction model and every plan: ``s = (p_enu (3), v_enu (3), roll, pitch, yaw)``
(9 entries, metres, m/s, radians; attitude as ZYX Euler angles of the FLU body in the ENU world). Inputs
``u = (roll_cmd, pitch_cmd, yaw_rate_cmd, thrust_acc)`` (rad, rad, rad/s, m/s^2 mass-normalised thrust).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from flightstack.geometry import Polytope

STATE_DIM = 9
INPUT_DIM = 4
# Indices into the state vector.
POS = slice(0, 3)
VEL = slice(3, 6)
ROLL, PITCH, YAW = 6, 7, 8
NAN3 = (math.nan, math.nan, math.nan)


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
    # (T+1,) factors in [0, 1] on the velocity/acceleration feed-forward that setpoint_at sends (None: 1); set by
    # the onboard link-loss guard (flightstack.planners.link_loss_guard) where a frozen setpoint would drift unsafely
    feedforward_scale: np.ndarray | None = None

    @property
    def horizon(self) -> int:
        return int(self.inputs.shape[0])

    def setpoint_at(self, t_s: float) -> TrajectorySetpoint:
        """The plan interpolated at ``t_s`` as a position/velocity/acceleration/yaw setpoint.

        Before ``t0`` the first state is used; after the horizon the last state is held at zero velocity. With
        :attr:`feedforward_scale`, velocity and acceleration are multiplied by the smaller factor of the interval.
        """
        k_f = (t_s - self.t0_s) / self.dt_s
        n = self.states.shape[0]
        if k_f >= n - 1:
            s = self.states[-1]
            return TrajectorySetpoint.hold(s[POS], float(s[YAW]))
        k_f = max(k_f, 0.0)
        k = int(math.floor(k_f))
        a = k_f - k
        s0, s1 = self.states[k], self.states[k + 1]
        pos = (1 - a) * s0[POS] + a * s1[POS]
        vel = (1 - a) * s0[VEL] + a * s1[VEL]
        acc = (s1[VEL] - s0[VEL]) / self.dt_s
        if self.feedforward_scale is not None:
            c = min(float(self.feedforward_scale[k]), float(self.feedforward_scale[k + 1]))
            vel, acc = c * vel, c * acc
        yaw0, yaw1 = float(s0[YAW]), float(s1[YAW])
        dyaw = math.remainder(yaw1 - yaw0, math.tau)
        return TrajectorySetpoint(
            pos_enu_m=tuple(float(x) for x in pos),
            vel_enu_mps=tuple(float(x) for x in vel),
            acc_enu_mps2=tuple(float(x) for x in acc),
            yaw_rad=math.remainder(yaw0 + a * dyaw, math.tau),
            yaw_rate_radps=dyaw / self.dt_s,
        )


class Planner(Protocol):
    """What scale_admm, obca and rda share."""

    name: str
    dt_s: float
    horizon: int

    def plan(self, state: VehicleState, reference: Reference, obstacles: list[Polytope]) -> Plan:
        """Plan from ``state`` along ``reference`` around ``obstacles`` (world-frame polytopes)."""
        ...

    def reset(self) -> None:
        """Forget warm-start data (new flight)."""
        ...


@dataclass(frozen=True, eq=False)  # identity equality (holds an array)
class MovingObstacle:
    """An obstacle that translates over time (another vehicle, a predicted track), in the planner's time axis.

    At time ``t`` it is ``polytope`` translated by ``translation_at(t)``: the translations ``translations_enu_m
    (K, 3)`` sampled at ``t0_s + k dt_s`` (k = 0..K-1), linearly interpolated, and extrapolated at the constant
    velocity of the first / last segment outside the samples; ``K = 1`` is a static obstacle. ``id`` is the
    obstacle's identity (the planner's warm start follows it between MPC steps).

    Raises:
        ValueError: non-finite or wrongly shaped translations, non-finite ``t0_s``, ``dt_s <= 0`` (K > 1),
            empty ``id``. TypeError: ``polytope`` is not a Polytope.
    """

    polytope: Polytope
    t0_s: float
    dt_s: float
    translations_enu_m: np.ndarray
    id: str

    def __post_init__(self) -> None:
        from flightstack.geometry import Polytope as _Polytope

        if not isinstance(self.polytope, _Polytope):
            raise TypeError(f"MovingObstacle.polytope: expected a Polytope, got {type(self.polytope).__name__}")
        if not isinstance(self.id, str) or not self.id:
            raise ValueError(f"MovingObstacle.id: expected a non-empty str, got {self.id!r}")
        tr = np.array(self.translations_enu_m, dtype=float)
        if tr.ndim != 2 or tr.shape[1] != 3 or tr.shape[0] < 1:
            raise ValueError(f"MovingObstacle.translations_enu_m: expected shape (K>=1, 3), got {tr.shape}")
        if not np.all(np.isfinite(tr)):
            raise ValueError(f"MovingObstacle.translations_enu_m: expected finite values, got {tr.tolist()!r:.200}")
        t0 = float(self.t0_s)
        if not math.isfinite(t0):
            raise ValueError(f"MovingObstacle.t0_s: expected a finite time (s), got {self.t0_s!r}")
        dt = float(self.dt_s)
        if tr.shape[0] > 1 and not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"MovingObstacle.dt_s: expected a finite step > 0 s for K = {tr.shape[0]}, got {dt!r}")
        tr.setflags(write=False)
        object.__setattr__(self, "translations_enu_m", tr)
        object.__setattr__(self, "t0_s", t0)
        object.__setattr__(self, "dt_s", dt)

    @property
    def name(self) -> str:
        """The identity key (same role as ``Polytope.name``)."""
        return self.id

    @property
    def is_static(self) -> bool:
        tr = self.translations_enu_m
        return tr.shape[0] == 1 or bool(np.all(tr == tr[0]))

    @staticmethod
    def from_velocity(polytope: Polytope, t0_s: float, vel_enu_mps: np.ndarray, id: str = "") -> MovingObstacle:
        """``polytope`` as it is at ``t0_s``, moving at the constant velocity ``vel_enu_mps (3,)``."""
        v = np.asarray(vel_enu_mps, dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"MovingObstacle.from_velocity: vel_enu_mps expected 3 finite numbers, got {v!r}")
        return MovingObstacle(polytope, t0_s, 1.0, np.stack([np.zeros(3), v]), id or polytope.name)

    @staticmethod
    def from_path(
        polytope: Polytope, t0_s: float, dt_s: float, pos_enu_m: np.ndarray, id: str = "",
        origin_enu_m: np.ndarray | None = None,
    ) -> MovingObstacle:
        """``polytope`` (placed about ``origin_enu_m``, default the world origin) carried along a sampled path
        ``pos_enu_m (K, 3)`` at ``t0_s + k dt_s``, e.g. a box around another vehicle along its published plan."""
        p = np.asarray(pos_enu_m, dtype=float)
        o = np.zeros(3) if origin_enu_m is None else np.asarray(origin_enu_m, dtype=float)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"MovingObstacle.from_path: origin_enu_m expected 3 finite numbers, got {o!r}")
        if p.ndim != 2 or p.shape[1:] != (3,):
            raise ValueError(f"MovingObstacle.from_path: pos_enu_m expected shape (K, 3), got {p.shape}")
        return MovingObstacle(polytope, t0_s, dt_s, p - o[None], id or polytope.name)

    def translation_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Translation (3,) at ``t_s`` (or ``(S, 3)`` for times ``(S,)``); linear between the samples, constant
        velocity outside them."""
        tr = self.translations_enu_m
        t = np.asarray(t_s, dtype=float)
        scalar = t.ndim == 0
        t = np.atleast_1d(t)
        K = tr.shape[0]
        if K == 1:
            out = np.repeat(tr, t.shape[0], axis=0)
        else:
            u = (t - self.t0_s) / self.dt_s
            k = np.clip(np.floor(u), 0, K - 2).astype(np.int64)  # segment index; outside: the end segments
            a = (u - k)[:, None]
            out = tr[k] + a * (tr[k + 1] - tr[k])
        return out[0] if scalar else out

    def at(self, t_s: float) -> Polytope:
        """The obstacle at time ``t_s`` as a Polytope named ``id``."""
        from flightstack.geometry import Polytope as _Polytope

        moved = self.polytope.translated(self.translation_at(float(t_s)))
        if moved.name == self.id:
            return moved
        return _Polytope._trusted(np.array(moved.A), np.array(moved.b), np.array(moved.center), self.id, None)


def obstacle_snapshot(obstacle: Polytope | MovingObstacle, t_s: float) -> Polytope:
    """A Polytope as is; a MovingObstacle frozen at ``t_s``."""
    return obstacle.at(t_s) if isinstance(obstacle, MovingObstacle) else obstacle

"""Planner protocol and moving obstacles; the plan/state/setpoint types live in :mod:`flightstack.types`
(re-exported here for the planners)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from flightstack.types import (  # noqa: F401  (re-exported)
    INPUT_DIM,
    NAN3,
    PITCH,
    POS,
    ROLL,
    STATE_DIM,
    VEL,
    YAW,
    Plan,
    PlanStatus,
    Reference,
    TrajectorySetpoint,
    VehicleState,
)

if TYPE_CHECKING:
    from flightstack.geometry import Polytope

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
    obstacle's identity (the planner's warm start follows it between MPC steps). ``margin_m``: a keep-out distance
    around it on top of the call's clearance (the supervisor grows it by both; a vehicle already inside either is
    checked against the obstacle itself, so it can leave), e.g. the separation a fleet keeps between its bodies.

    Raises:
        ValueError: non-finite or wrongly shaped translations, non-finite ``t0_s``, ``dt_s <= 0`` (K > 1),
            empty ``id``, ``margin_m`` not a finite number >= 0. TypeError: ``polytope`` is not a Polytope.
    """

    polytope: Polytope
    t0_s: float
    dt_s: float
    translations_enu_m: np.ndarray
    id: str
    margin_m: float = 0.0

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
        margin = float(self.margin_m)
        if not (math.isfinite(margin) and margin >= 0.0):
            raise ValueError(f"MovingObstacle.margin_m: expected a finite distance >= 0 m, got {self.margin_m!r}")
        object.__setattr__(self, "margin_m", margin)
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
    def from_velocity(polytope: Polytope, t0_s: float, vel_enu_mps: np.ndarray, id: str = "",
                      margin_m: float = 0.0) -> MovingObstacle:
        """``polytope`` as it is at ``t0_s``, moving at the constant velocity ``vel_enu_mps (3,)``."""
        v = np.asarray(vel_enu_mps, dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"MovingObstacle.from_velocity: vel_enu_mps expected 3 finite numbers, got {v!r}")
        return MovingObstacle(polytope, t0_s, 1.0, np.stack([np.zeros(3), v]), id or polytope.name, margin_m)

    @staticmethod
    def from_path(
        polytope: Polytope, t0_s: float, dt_s: float, pos_enu_m: np.ndarray, id: str = "",
        origin_enu_m: np.ndarray | None = None, margin_m: float = 0.0,
    ) -> MovingObstacle:
        """``polytope`` (placed about ``origin_enu_m``, default the world origin) carried along a sampled path
        ``pos_enu_m (K, 3)`` at ``t0_s + k dt_s``, e.g. a box around another vehicle along its published plan."""
        p = np.asarray(pos_enu_m, dtype=float)
        o = np.zeros(3) if origin_enu_m is None else np.asarray(origin_enu_m, dtype=float)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"MovingObstacle.from_path: origin_enu_m expected 3 finite numbers, got {o!r}")
        if p.ndim != 2 or p.shape[1:] != (3,):
            raise ValueError(f"MovingObstacle.from_path: pos_enu_m expected shape (K, 3), got {p.shape}")
        return MovingObstacle(polytope, t0_s, dt_s, p - o[None], id or polytope.name, margin_m)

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

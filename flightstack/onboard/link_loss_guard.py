"""Link-loss guard: how much velocity/acceleration feed-forward a streamed setpoint may carry.

When the companion link drops, the autopilot keeps flying the last setpoint it received until its offboard-loss
failsafe (PX4 ``COM_OF_LOSS_T``, 1 s by default) and then holds where it is. A held position setpoint with
velocity feed-forward ``v`` and acceleration feed-forward ``a`` does not stay at its position: the velocity loop's
integrator settles the vehicle near ``p + v / K_p`` (PX4: ``MPC_XY_P`` = 0.95 /s, so about 1 m per m/s; ArduPilot
``PSC_POSXY_P`` = 1), and ``a`` pushes it further during the transient. A plan that brakes 0.7 m in front of a
wall at 0.8 m/s is safe while it streams and unsafe as a frozen setpoint.

:func:`feedforward_scales` finds, per plan step, the first pair of factors ``(s_v, s_a)`` (velocity,
acceleration; from a short list, down to ``(0, 0)``) such that the drift ``p_k + f * (s_v vel_s v_k + s_a acc_s2
a_k)``, ``f`` in ``(0, 1]``, is collision-free for the whole body (exact alpha* test,
:func:`~flightstack.planners.safety.check_trajectory`), and so are the listed pairs on the same segment.
``(0, 0)`` (a plain position setpoint on the verified plan) is always allowed. The streamer multiplies the
feed-forward by them (:attr:`Plan.feedforward_scale`), so the tracking loses feed-forward only where the frozen
setpoint would be unsafe, mostly while the plan flies towards an obstacle. The acceleration is cut on its own
first: a plan that starts from rest next to an obstacle (the wall's top, the descent behind it) has zero velocity
and a large first acceleration at step 0; one factor for both cut the velocity too, every new plan streamed only
its step-0 position and the vehicle crawled (the wall SITL's mission time limit, issue 18). Only steps at or below
``DriftModel.max_speed_mps`` are judged: at flight speed a cut makes the vehicle trail the plan by metres, so a
link loss at speed is not covered.

Shapes: ``states (T+1, 9)`` model states ``(p, v, roll, pitch, yaw)``; the result is ``(T+1, 2)`` (velocity,
acceleration factor per step).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from flightstack.geometry import Polytope
from flightstack.models import QuadrotorModel
from flightstack.planners.base import MovingObstacle, Plan
from flightstack.planners.safety import ObstaclePack, PartsPack, check_trajectory

DEFAULT_SCALES: tuple[float, ...] = (1.0, 0.5, 0.25)  # velocity factors, largest first; 0 when none is safe


def candidate_pairs(scales: Sequence[float]) -> np.ndarray:
    """``(C, 2)`` (velocity, acceleration) factors in the order tried: per velocity factor ``s``, ``(s, s)`` then
    ``(s, 0)`` (full velocity feed-forward matters more to the tracking than the acceleration's)."""
    return np.array([p for s in scales for p in ((s, s), (s, 0.0))], dtype=float)


@dataclass(frozen=True)
class DriftModel:
    """How far a frozen setpoint carries the vehicle: ``vel_s * v + acc_s2 * a`` (m), reached over ``duration_s``.

    Defaults are PX4's (1 / MPC_XY_P = 1.05 s, rounded; 1 / (MPC_XY_P * MPC_XY_VEL_P_ACC) = 0.58 s^2 -> 0.5) plus
    the 1 s offboard-loss timeout and about 1 s of braking for ``duration_s`` (moving obstacles move meanwhile).
    """

    vel_s: float = 1.0
    acc_s2: float = 0.5
    duration_s: float = 2.0
    samples: int = 4  # poses checked along each drift segment
    # steps faster than this keep their feed-forward unchecked: cutting it there makes the vehicle trail the plan by
    # ~v / K_p (metres at flight speed), which the MPC does not model (measured in the paper world: with no speed
    # limit the guard cut 350 of 460 plans and over half the plans became fallbacks, against 4 of 278 without it)
    max_speed_mps: float = 1.5

    def __post_init__(self) -> None:
        for name in ("vel_s", "acc_s2", "duration_s", "max_speed_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"DriftModel.{name}: {v!r}, expected a finite value >= 0")
        if not (isinstance(self.samples, int) and self.samples >= 1):
            raise ValueError(f"DriftModel.samples: {self.samples!r}, expected an int >= 1")


def drift_components(states: np.ndarray, dt_s: float, drift: DriftModel) -> tuple[np.ndarray, np.ndarray]:
    """``(T+1, 3)`` twice: the drift of a frozen setpoint at each step from its velocity (``vel_s v_k``) and from its
    acceleration (``acc_s2 a_k``, ``a_k`` the acceleration the streamer sends on interval ``k``:
    ``(v_{k+1} - v_k) / dt``; 0 at the last step)."""
    v = states[:, 3:6]
    a = np.zeros_like(v)
    a[:-1] = (v[1:] - v[:-1]) / dt_s
    return drift.vel_s * v, drift.acc_s2 * a


def drift_vectors(states: np.ndarray, dt_s: float, drift: DriftModel) -> np.ndarray:
    """``(T+1, 3)`` drift of a frozen setpoint with its full feed-forward: ``vel_s v_k + acc_s2 a_k``."""
    d_v, d_a = drift_components(states, dt_s, drift)
    return d_v + d_a


def feedforward_scales(
    parts: PartsPack,
    obs: ObstaclePack,
    model: QuadrotorModel,
    states: np.ndarray,
    dt_s: float,
    drift: DriftModel | None = None,
    *,
    scales: Sequence[float] = DEFAULT_SCALES,
    margin: float = 0.0,
    translations_at: Callable[[np.ndarray], np.ndarray] | None = None,
    t0_s: float = 0.0,
) -> np.ndarray:
    """Per-step feed-forward factors ``(T+1, 2)`` (velocity, acceleration) in ``[0, 1]`` (see the module docstring).

    Args:
        parts, obs: the robot and the obstacles (``obs`` static, untranslated when ``translations_at`` is given).
        model: gives the body rotation of a state.
        states: ``(T+1, 9)`` the plan's states from ``t0_s`` at ``dt_s``.
        drift: the frozen-setpoint drift model (default :class:`DriftModel`).
        scales: candidate velocity factors, largest first; each must be in ``(0, 1]`` (pairs: :func:`candidate_pairs`).
        margin: required ``alpha* >= 1 + margin`` along the drift.
        translations_at: moving obstacles: ``t (P,) -> (P, M, 3)`` translations at mission times ``t``; a drift
            pose at fraction ``f`` of step ``k`` is checked against the obstacles at ``t0 + k dt + f duration``.

    The attitude along a drift blends from the plan's roll/pitch to level (yaw kept), as the vehicle brakes.
    """
    drift = drift or DriftModel()
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] != 9 or states.shape[0] < 1:
        raise ValueError(f"states: expected shape (T+1, 9), got {states.shape}")
    cand = np.asarray(list(scales), dtype=float)
    if cand.ndim != 1 or cand.size == 0 or not np.all((cand > 0) & (cand <= 1)) or np.any(np.diff(cand) >= 0):
        raise ValueError(f"scales: {list(scales)!r}, expected decreasing factors in (0, 1]")
    pairs = candidate_pairs(cand)  # (C, 2)
    n_t = states.shape[0]
    out = np.zeros((n_t, 2))
    if obs.m == 0 or not np.all(np.isfinite(states)):
        out[:] = 1.0 if obs.m == 0 else 0.0
        return out
    slow = np.linalg.norm(states[:, 3:6], axis=1) <= drift.max_speed_mps  # (T+1,) the steps the guard judges
    out[~slow] = 1.0
    if not slow.any():
        return out
    idx = np.flatnonzero(slow)
    d_v, d_a = drift_components(states, dt_s, drift)
    d_v, d_a = d_v[idx], d_a[idx]  # (K, 3) each: the judged steps' velocity / acceleration drifts
    st = states[idx]  # (K, 9)
    n_k = idx.size
    f = np.arange(1, drift.samples + 1, dtype=float) / drift.samples  # (S,)
    n_c, n_s = pairs.shape[0], f.size
    d = pairs[None, :, 0, None] * d_v[:, None, :] + pairs[None, :, 1, None] * d_a[:, None, :]  # (K, C, 3)
    poses = np.repeat(np.repeat(st[:, None, None, :], n_c, 1), n_s, 2).copy()  # (K, C, S, 9)
    poses[..., 0:3] += f[None, None, :, None] * d[:, :, None, :]
    poses[..., 3:6] = 0.0
    poses[..., 6:8] *= (1.0 - f)[None, None, :, None]  # roll/pitch -> level along the drift
    flat = np.concatenate([states[:1], poses.reshape(-1, 9)], 0)  # a leading dummy pose (row 0 is not judged)
    tr = None
    if translations_at is not None:
        t = t0_s + dt_s * idx[:, None, None] + f[None, None, :] * drift.duration_s  # (K, 1, S)
        t = np.broadcast_to(t, (n_k, n_c, n_s)).reshape(-1)
        tr = np.asarray(translations_at(np.concatenate([[t0_s], t])), dtype=float)
    rep = check_trajectory(parts, obs, model, flat, margin=margin, exact_lp=False, refine_below=0.0,
                           translations=tr)
    ok = (rep.alpha_steps[1:] >= 1.0 + margin).reshape(n_k, n_c, n_s).all(axis=2)  # (K, C)
    # a pair counts only if the shorter pairs on its drift line are safe too (they sample the same segment more finely)
    cross = pairs[:, None, 0] * pairs[None, :, 1] - pairs[:, None, 1] * pairs[None, :, 0]  # (C, C)
    below = (np.abs(cross) < 1e-12) & np.all(pairs[None, :, :] <= pairs[:, None, :], axis=2)  # j on c's segment
    ok = ~np.any(below[None, :, :] & ~ok[:, None, :], axis=2)
    first = np.where(ok.any(axis=1), ok.argmax(axis=1), -1)  # the first safe pair per judged step
    out[idx] = np.where(first[:, None] >= 0, pairs[np.maximum(first, 0)], 0.0)
    return out


def plan_feedforward_scales(
    plan: Plan,
    parts: PartsPack,
    model: QuadrotorModel,
    obstacles: Sequence[Polytope | MovingObstacle],
    drift: DriftModel | None = None,
    *,
    margin: float = 0.0,
    max_range_m: float = 10.0,
) -> np.ndarray:
    """:func:`feedforward_scales` for a :class:`Plan` among the obstacles a planner got (static polytopes and
    :class:`MovingObstacle`, the latter where they are along each drift). Obstacles farther than ``max_range_m``
    from every plan position (vertex distance, at the plan's start time) are left out."""
    states = np.asarray(plan.states, dtype=float)
    polys: list[Polytope] = []
    movers: list[MovingObstacle | None] = []
    lo, hi = states[:, 0:3].min(0) - max_range_m, states[:, 0:3].max(0) + max_range_m
    for o in obstacles:
        mov = o if isinstance(o, MovingObstacle) else None
        poly = o.polytope if isinstance(o, MovingObstacle) else o
        v = np.asarray(poly.vertices()) + (mov.translation_at(np.array([plan.t0_s]))[0] if mov is not None else 0.0)
        if np.any(v.max(0) < lo) or np.any(v.min(0) > hi):
            continue
        polys.append(poly)
        movers.append(mov)
    pack = ObstaclePack.from_obstacles(polys, 6)
    translations_at = None
    if any(m is not None for m in movers):
        def translations_at(t: np.ndarray) -> np.ndarray:
            out = np.zeros((t.size, len(polys), 3))
            for j, m in enumerate(movers):
                if m is not None:
                    out[:, j] = m.translation_at(t)
            return out
    return feedforward_scales(parts, pack, model, states, plan.dt_s, drift, margin=margin,
                              translations_at=translations_at, t0_s=plan.t0_s)

"""The fallback chain of :class:`~flightstack.planners.supervisor.SupervisedPlanner`: what is sent when the new
plan is unusable (the optimizer failed, or its plan is unsafe by the exact check).

In order, each candidate checked against the obstacles now (the first safe one is sent; with ``safe_stop``, the
first three also need braking from their stop step to be safe, :meth:`FallbackChain.stop_report`, else braking
now comes first and they follow it):

1. the previous plan's states shifted to now and continued by braking from its end (``fallback_tracks_states``:
   the path the autopilot was tracking), while the vehicle is on it (within ``fallback_track_tol_m`` / ``_mps``)
   and the planner ran a tick before; FALLBACK_SHIFTED;
2. off it but within ``fallback_converge_max_m`` / ``_mps`` (``fallback_converge``): that path plus the tracking
   error decaying as the autopilot's position loop would; FALLBACK_SHIFTED;
3. else the previous plan's inputs shifted and re-rolled from the measured state; FALLBACK_SHIFTED;
4. braking from the measured state (:func:`~flightstack.planners.safety.brake_trajectory`); FALLBACK_BRAKE.

When nothing is safe, the candidate whose first unsafe step comes later (then: the larger min alpha*) is sent and
the message says NOT SAFE: it leaves the most time for the next plans.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg

from flightstack.models import QuadrotorModel
from flightstack.planners.base import Plan, PlanStatus
from flightstack.planners.contingency import CommittedTrajectory
from flightstack.planners.safety import SafetyReport, brake_trajectory, rollout_np, shifted_inputs

__all__ = ["FallbackChain"]

Choice = tuple[np.ndarray, np.ndarray, PlanStatus, SafetyReport, str, tuple[np.ndarray, np.ndarray] | None]


class FallbackChain:
    """The chain of the module docstring for ``model`` at ``horizon`` steps of ``dt_s``; ``config`` has the
    ``fallback_*`` and ``safety_margin`` settings (:class:`~flightstack.planners.supervisor.SupervisorConfig`);
    ``check(states, scene) -> SafetyReport`` is the exact check."""

    def __init__(self, model: QuadrotorModel, horizon: int, dt_s: float, config: Any,
                 check: Callable[..., SafetyReport]) -> None:
        self.model = model
        self.horizon = horizon
        self.dt_s = dt_s
        self.config = config
        self.check = check
        w, z = config.fallback_converge_omega_radps, config.fallback_converge_zeta  # one dt of the error model
        self._converge_step = scipy.linalg.expm(np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]]) * dt_s)
        # (committed, n, committed.extended(model, n)): the braking extension, built once per committed trajectory
        self._extended_cache: tuple[CommittedTrajectory, int, CommittedTrajectory] | None = None
        self.last_stops = False  # the last choice is safe and so is braking after its stop step (or it brakes, safely)
        # the step a stop is checked from: 1 (the next tick) plus the steps the next plan's latency adds (the
        # supervisor sets it per call from its call times)
        self.stop_step = 1

    def reset(self) -> None:
        self._extended_cache = None

    def choose(self, s0: np.ndarray, t_s: float, scene: Any, last_plan: Plan | None,
               committed: CommittedTrajectory | None) -> Choice:
        """What to send from the measured state ``s0 (9,)`` at ``t_s``: ``(states (T+1, 9), inputs (T, 4), status,
        report, message, full)``, ``full`` the trajectory to commit (None: the committed one stays)."""
        cfg = self.config
        T = self.horizon
        thr = 1.0 + cfg.safety_margin
        self.last_stops = False
        hover = self.model.hover_input().numpy()
        shifted = None
        converging = None  # (states, inputs, report, what): the off-path candidate converging onto the remainder
        rem = None
        tracked = False  # the remainder below is the previous plan's states
        shifted_msg = ""
        what = "previous plan's states shifted by"
        if cfg.fallback_tracks_states:
            # the last plan sent, continued by braking from its end, checked below like everything else; not what the
            # autopilot is tracking now (a hold in between): re-roll instead
            c = self._extended(committed, 2 * T + 1) if committed is not None and self._planned_last_tick(
                last_plan, t_s) else None
            rem = c.remainder(t_s, T + 1, hover) if c is not None else None
            if rem is None:
                shifted_msg = "no committed trajectory" if c is None else "committed trajectory ended"
            elif not self._within(s0, rem[0][0], cfg.fallback_track_tol_m, cfg.fallback_track_tol_mps):
                if cfg.fallback_converge and self._within(s0, rem[0][0], cfg.fallback_converge_max_m,
                                                          cfg.fallback_converge_max_mps):
                    st_c = self.converging(s0, rem[0])
                    rep_c = self.check(st_c, scene)
                    dp, dv = self._offset(s0, rem[0][0])
                    off = f"{dp:.2f} m / {dv:.2f} m/s off"
                    if rep_c.safe and self._stops(st_c, scene):
                        msg = (f"fallback: previous plan's states shifted by {rem[2]}, converging from {off} "
                               f"({rep_c.message})")
                        self.last_stops = True
                        return st_c[: T + 1], rem[1][:T], PlanStatus.FALLBACK_SHIFTED, rep_c, msg, None
                    converging = (st_c, rem[1], rep_c, f"previous plan's states converging from {off}")
                rem = None  # the vehicle is off it: re-roll instead
            tracked = rem is not None
        if not tracked:  # the previous plan's inputs shifted, re-rolled from the measured state
            prev = last_plan
            k = -1 if prev is None or prev.horizon != T else int(round((t_s - prev.t0_s) / self.dt_s))
            what = "previous plan shifted by"
            if 0 <= k < T:
                u = shifted_inputs(prev.inputs, k, tail=hover)
                rem = (rollout_np(self.model, s0, u), u, k)
            else:
                shifted_msg = ("no previous plan" if prev is None or prev.horizon != T
                               else f"previous plan too old ({k} steps)")
        if rem is not None:
            st, u, k = rem
            rep = self.check(st, scene)  # obstacles seen since it was sent
            if rep.safe and self._stops(st, scene):
                msg = f"fallback: {what} {k} ({rep.message})"
                self.last_stops = True
                return st[: T + 1], u[:T], PlanStatus.FALLBACK_SHIFTED, rep, msg, None if tracked else (st, u)
            shifted = (st, u, rep, k)
            shifted_msg = f"{what} {k} {'has no safe stop' if rep.safe else 'unsafe'} ({rep.message})"
        st, u = brake_trajectory(self.model, s0, T)
        rep = self.check(st, scene)
        # without a safe stop after them, a safe shifted / converging candidate still beats an unsafe braking
        safe_later = []  # (states, inputs, report, what, commit); only with safe_stop can these be safe here
        if shifted is not None and shifted[2].safe:
            safe_later.append((shifted[0], shifted[1], shifted[2], f"{what} {shifted[3]}", not tracked))
        if converging is not None and converging[2].safe:
            safe_later.append((*converging, False))
        if not rep.safe and safe_later:
            st_l, u_l, rep_l, what_l, commit = safe_later[0]
            msg = (f"{shifted_msg}; braking trajectory NOT SAFE ({rep.message}); fallback: {what_l}, safe over the "
                   f"horizon, no safe stop after it ({rep_l.message})")
            return (st_l[: T + 1], u_l[:T], PlanStatus.FALLBACK_SHIFTED, rep_l, msg,
                    (st_l, u_l) if commit else None)

        def score(r: SafetyReport) -> tuple[int, float]:
            return (r.first_unsafe_step(thr), float(r.min_alpha))

        if not rep.safe and converging is not None and score(converging[2]) > max(
                score(rep), score(shifted[2]) if shifted is not None else (-1, -math.inf)):
            st_c, u_c, rep_c, what_c = converging
            msg = (f"{shifted_msg}; braking trajectory NOT SAFE either ({rep.message}); fallback: {what_c}, NOT SAFE, "
                   "its first unsafe step is later")
            return st_c[: T + 1], u_c[:T], PlanStatus.FALLBACK_SHIFTED, rep_c, msg, None
        if not rep.safe and shifted is not None and score(shifted[2]) > score(rep):
            st_s, u_s, rep_s, k = shifted
            msg = (
                f"{shifted_msg}; braking trajectory NOT SAFE either ({rep.message}); fallback: {what} {k}, NOT "
                "SAFE, its first unsafe step is later"
            )
            return st_s[: T + 1], u_s[:T], PlanStatus.FALLBACK_SHIFTED, rep_s, msg, None if tracked else (st_s, u_s)
        self.last_stops = rep.safe
        verdict = "safe" if rep.safe else "NOT SAFE either"
        msg = f"{shifted_msg}; fallback: braking trajectory ({verdict}: {rep.message})"
        return st[: T + 1], u[:T], PlanStatus.FALLBACK_BRAKE, rep, msg, (st, u)

    def stop_report(self, states: np.ndarray, scene: Any, step: int | None = None) -> SafetyReport:
        """The check of braking from ``states[step]`` (default :attr:`stop_step`: where the vehicle is when the next
        plan can take effect; ``states (K, 9)``, ``K > step``) over the horizon, on the time axis ``step`` steps
        after ``states[0]``, against the static obstacles (a moving one can run into a stopped vehicle; the plan's
        own check covers those): safe means a failed next call can still stop outside the (grown) obstacles."""
        k = min(int(self.stop_step if step is None else step), states.shape[0] - 1)
        st, _ = brake_trajectory(self.model, np.asarray(states[k], dtype=float), self.horizon)
        return self.check(st, scene.static_part(), k)

    def _stops(self, states: np.ndarray, scene: Any) -> bool:
        """``stop_report(states, scene).safe``, or True without ``safe_stop``."""
        return not self.config.safe_stop or self.stop_report(states, scene).safe

    def _extended(self, c: CommittedTrajectory, n: int) -> CommittedTrajectory:
        """``c.extended(model, n)``, computed once per committed trajectory (a fallback streak reuses it)."""
        hit = self._extended_cache
        if hit is None or hit[0] is not c or hit[1] != n:
            hit = (c, n, c.extended(self.model, n))
            self._extended_cache = hit
        return hit[2]

    def _planned_last_tick(self, prev: Plan | None, t_s: float) -> bool:
        """The planner ran a tick before ``t_s`` (no hold or gap in between, during which the autopilot tracked
        something else than the committed trajectory)."""
        return prev is not None and t_s - prev.t0_s <= 2.5 * self.dt_s

    @staticmethod
    def _offset(s0: np.ndarray, first: np.ndarray) -> tuple[float, float]:
        """How far the measured state ``s0`` is from a path's first state: (position m, velocity m/s)."""
        return float(np.linalg.norm(s0[0:3] - first[0:3])), float(np.linalg.norm(s0[3:6] - first[3:6]))

    def _within(self, s0: np.ndarray, first: np.ndarray, tol_m: float, tol_mps: float) -> bool:
        dp, dv = self._offset(s0, first)
        return dp <= tol_m and dv <= tol_mps

    def converging(self, s0: np.ndarray, states: np.ndarray) -> np.ndarray:
        """``states (K, 9)`` plus the tracking error decaying from ``s0 - states[0]`` (position and velocity) as the
        autopilot's position loop would: per axis ``e'' = -2 zeta omega e' - omega^2 e``, exactly discretised at
        ``dt``; the attitude stays the remainder's. Row 0 has ``s0``'s position and velocity."""
        step = self._converge_step
        e = np.stack([s0[0:3] - states[0, 0:3], s0[3:6] - states[0, 3:6]])  # (2, 3): position, velocity error
        out = np.array(states, dtype=float, copy=True)
        for k in range(out.shape[0]):
            out[k, 0:3] += e[0]
            out[k, 3:6] += e[1]
            e = step @ e
        return out

"""Reference governor: re-times a time-indexed reference so that it never runs away from a vehicle that fell behind.

A planner that tracks ``reference(t)`` at wall time ``t`` sprints after a detour, a braking fallback or an
escape manoeuvre: the position error to the reference grows with the time lost, and the tracking cost pulls the
vehicle to well above the reference speed (measured in the paper world: 9-14 m/s against a 4 m/s reference, and
most collisions happened at those speeds, in the dense half, while catching up). The governor keeps a reference
time ``tau`` that advances at most at the real-time rate and is never more than ``lead_s`` ahead of the vehicle's
projection onto the reference path, so the reference the planner sees moves at the reference's own speed, from
at most ``lead_s`` ahead of the vehicle. Time lost stays lost (the navigation time grows by it); nothing sprints.

The reference time is never behind the vehicle's projection either: a vehicle carried on past where the
real-time reference is (a link loss, a telemetry freeze, a restart) resumes from its projection and is never pulled
back over what it has already passed.

Pace: when plans come late (the optimizer stopped at its compute deadline), the reference slows down in
proportion: ``pace = max(min_pace, 1 - pace_gain * late)``, ``late`` a running mean (time constant ``pace_tau_s``) of
the share of late plans; ``tau`` advances at ``pace`` times the real-time rate and the window the planner tracks is
the reference flown at ``pace`` (positions sampled at ``pace * dt``, velocities times ``pace``). Slow compute makes
the vehicle slower, so each plan's latency costs less distance. A plan rejected under the clearance budget
(:mod:`~flightstack.planners.clearance`: the faster the plan, the larger its clearance) slows the reference too
(``note_clearance``): by ``slow_factor`` per rejected plan, not below ``slow_min_pace``, recovering with
``pace_tau_s`` while plans are accepted; the pace is the lower of the two.

``lead_s = None`` switches it off (``tau = t``: the paper's time-indexed tracking; no pace).
"""

from __future__ import annotations

import math

import numpy as np

from flightstack.planners.base import YAW, Reference
from flightstack.planners.baseline_setup import check_optional_nonnegative

__all__ = ["DEFAULT_LEAD_S", "ReferenceGovernor", "reference_window"]

# the planners' default reference_lead_s (s); why: docs/decisions/proposed-defaults.md
DEFAULT_LEAD_S = 0.5



class ReferenceGovernor:
    """Stateful reference time for one flight (``reset()`` between flights).

    Args:
        lead_s: the reference is at most this far (in reference time) ahead of the vehicle's projection onto the
            reference path; None = off.
        search_back_s: the projection searches the path from this much before the last reference time (a vehicle
            pushed back, e.g. by braking, is found) up to this much (at least ``lead_s``) after it (a vehicle carried
            on is found).
        step_s: sampling of the projection search.
    """

    def __init__(self, lead_s: float | None = 0.5, search_back_s: float = 2.0, step_s: float = 0.05,
                 pace_gain: float = 0.0, min_pace: float = 0.5, pace_tau_s: float = 1.0,
                 slow_factor: float = 1.0, slow_min_pace: float = 1.0) -> None:
        check_optional_nonnegative("ReferenceGovernor.lead_s", lead_s)
        for name, v in (("search_back_s", search_back_s), ("step_s", step_s), ("pace_tau_s", pace_tau_s)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"ReferenceGovernor.{name}: {v!r}, expected a finite number > 0")
        if isinstance(pace_gain, bool) or not (isinstance(pace_gain, int | float) and 0.0 <= pace_gain < math.inf):
            raise ValueError(f"ReferenceGovernor.pace_gain: {pace_gain!r}, expected a finite number >= 0")
        for name, v in (("min_pace", min_pace), ("slow_factor", slow_factor), ("slow_min_pace", slow_min_pace)):
            if isinstance(v, bool) or not (isinstance(v, int | float) and 0.0 < v <= 1.0):
                raise ValueError(f"ReferenceGovernor.{name}: {v!r}, expected a number in (0, 1]")
        self.lead_s = None if lead_s is None else float(lead_s)
        self.search_back_s = float(search_back_s)
        self.step_s = float(step_s)
        self.pace_gain, self.min_pace, self.pace_tau_s = float(pace_gain), float(min_pace), float(pace_tau_s)
        self.slow_factor, self.slow_min_pace = float(slow_factor), float(slow_min_pace)
        self.reset()

    def reset(self) -> None:
        """Forget the reference time (a new flight)."""
        self._tau: float | None = None
        self._t: float | None = None
        self._t_end: float = math.inf
        self._ref_id: int | None = None
        self._late = 0.0
        self._late_t: float | None = None
        self._slow = 1.0
        self._slow_t: float | None = None
        self._pace_loss = 0.0

    @property
    def pace(self) -> float:
        """The rate at which the reference is flown now (1 = its own speed; lower while plans come late)."""
        if self.lead_s is None:
            return 1.0
        return min(max(self.min_pace, 1.0 - self.pace_gain * self._late), self._slow)

    def note_clearance(self, t_s: float, rejected: bool) -> None:
        """Record whether the plan computed at ``t_s`` was rejected under the clearance budget: a rejected plan
        slows the reference by ``slow_factor`` (not below ``slow_min_pace``); accepted ones let it recover."""
        t_s = float(t_s)
        if rejected:
            self._slow = max(self.slow_min_pace, self._slow * self.slow_factor)
        else:
            dt = 0.1 if self._slow_t is None or t_s <= self._slow_t else t_s - self._slow_t
            self._slow += (1.0 - self._slow) * (1.0 - math.exp(-dt / self.pace_tau_s))
        self._slow_t = t_s

    def note_plan(self, t_s: float, late: bool) -> None:
        """Record whether the plan computed at time ``t_s`` came late (its optimizer stopped at the deadline)."""
        t_s = float(t_s)
        dt = 0.1 if self._late_t is None or t_s <= self._late_t else t_s - self._late_t
        self._late += (float(bool(late)) - self._late) * (1.0 - math.exp(-dt / self.pace_tau_s))
        self._late_t = t_s

    @property
    def delay_s(self) -> float:
        """Reference time lost so far: at the last call, the real time (capped at the reference's end, where the
        real-time reference stops too) minus the reference time; 0 before any call."""
        if self._tau is None or self._t is None:
            return 0.0
        return max(0.0, min(self._t, self._t_end) - self._tau)

    @property
    def pace_loss_s(self) -> float:
        """Reference time lost to the pace alone so far: the integral of ``1 - pace`` over real time up to the
        reference's end (a stalled vehicle's loss is not in it; at most ``1 - min pace`` of the time flown). The
        onboard mission time limit grows by it: a vehicle slowed by late plans or the clearance is not landed short
        of its goal."""
        return self._pace_loss

    def time_for(self, reference: Reference, t_s: float, pos_enu_m: np.ndarray) -> float:
        """The reference time to track from at real time ``t_s`` with the vehicle at ``pos_enu_m (3,)``."""
        t_s = float(t_s)
        if self.lead_s is None:
            return t_s
        fresh = self._tau is None or self._t is None or t_s < self._t or id(reference) != self._ref_id
        tau_prev = min(t_s, float(reference.t_s[0])) if fresh else self._tau
        # advances at most at the pace times the real-time rate
        nominal = t_s if fresh else min(t_s, tau_prev + self.pace * (t_s - self._t))
        if not fresh:
            t_end = float(reference.t_s[-1])
            self._pace_loss += (1.0 - self.pace) * max(0.0, min(t_s, t_end) - min(self._t, t_end))
        lo = max(float(reference.t_s[0]), tau_prev - self.search_back_s)
        hi = max(lo, min(float(reference.t_s[-1]), max(nominal, tau_prev) + max(self.lead_s, self.search_back_s)))
        grid = np.arange(lo, hi + 0.5 * self.step_s, self.step_s)
        pts = np.stack([np.interp(grid, reference.t_s, reference.pos_enu_m[:, a]) for a in range(3)], axis=1)
        d2 = np.sum((pts - np.asarray(pos_enu_m, float)[None, :3]) ** 2, axis=1)
        tau_proj = float(grid[int(np.argmin(d2))])
        tau = max(min(nominal, tau_proj + self.lead_s), tau_proj)  # never behind the vehicle's projection
        tau = max(tau, tau_prev) if not fresh else tau  # never runs backwards
        self._tau, self._t, self._ref_id = tau, t_s, id(reference)
        self._t_end = float(reference.t_s[-1])
        return tau


def reference_window(
    reference: Reference, t0_s: float, dt_s: float, n: int, yaw_rad: float,
    governor: ReferenceGovernor | None = None, pos_enu_m: np.ndarray | None = None,
) -> np.ndarray:
    """Reference states ``(n, 9)`` for a plan from real time ``t0_s``: from the governed reference time at the
    governor's pace (when a ``governor`` and ``pos_enu_m`` are given), yaw unwrapped to the branch nearest
    ``yaw_rad``."""
    pace = 1.0
    tau = t0_s
    if governor is not None and pos_enu_m is not None:
        tau, pace = governor.time_for(reference, t0_s, pos_enu_m), governor.pace
    s_ref = reference.window(tau, dt_s * pace, n)
    s_ref[:, 3:6] *= pace
    s_ref[:, YAW] += math.tau * round((yaw_rad - s_ref[0, YAW]) / math.tau)
    return s_ref

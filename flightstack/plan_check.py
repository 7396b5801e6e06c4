"""The one plan validator: may a plan reach the vehicle?

Used by the onboard loop before a plan goes to the setpoint streamer (and meant for every other consumer of
plans, such as the lockstep simulation). Below every layer: imports :mod:`flightstack.types` and numpy only.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flightstack.types import INPUT_DIM, STATE_DIM, Plan, PlanStatus

__all__ = ["plan_problem"]


def plan_problem(plan: Any, min_alpha: float = -math.inf, *, check_inputs: bool = False) -> str | None:
    """Why ``plan`` must not reach the vehicle, or ``None`` when it is usable.

    The contract, checked in this order (the first failing rule gives the message):

    1. ``plan`` is a :class:`~flightstack.types.Plan` -> else ``"not a Plan (<type name>)"``.
    2. ``plan.status`` converts to a :class:`~flightstack.types.PlanStatus` -> else ``"unknown status <repr>"``.
    3. The status is not ``FAILED`` -> else ``"planner failed: <plan.message>"``.
    4. ``plan.states`` is a finite array of shape ``(N, 9)`` with ``N >= 2`` -> else
       ``"malformed or non-finite states <shape>"``.
    4b. Only with ``check_inputs`` (a consumer that flies the inputs, as the lockstep simulation does):
       ``plan.inputs`` is a finite array of shape ``(N - 1, 4)`` -> else ``"malformed or non-finite inputs <shape>"``.
    5. ``plan.dt_s`` is finite and > 0 and ``plan.t0_s`` is finite -> else ``"bad timing t0=<t0> dt=<dt>"``.
    6. Safety: for a status that is not a fallback (``PlanStatus.is_fallback``: FALLBACK_SHIFTED,
       FALLBACK_BRAKE), ``plan.min_alpha`` (the smallest exact collision scale alpha* along the plan) must be
       ``>= min_alpha``; NaN means "not evaluated" and passes -> else ``"unsafe: min alpha* <a> < <min_alpha>"``.
       Fallback plans are not held to ``min_alpha`` (they are the planner's best safe-side answer; the caller
       counts them).

    Statuses other than FAILED are all usable (CONVERGED, MAX_ITERATIONS, DEADLINE, TRUNCATED and the two
    fallbacks). Never raises for a :class:`~flightstack.types.Plan` with numeric fields.

    Args:
        plan: anything a planner returned.
        min_alpha: the least acceptable alpha* (1 = touching; onboard ``planner.min_plan_alpha``); the default
            ``-inf`` skips rule 6.
        check_inputs: also check ``plan.inputs`` (rule 4b).
    """
    if not isinstance(plan, Plan):
        return f"not a Plan ({type(plan).__name__})"
    try:
        status = PlanStatus(plan.status)
    except ValueError:
        return f"unknown status {plan.status!r}"
    if status == PlanStatus.FAILED:
        return f"planner failed: {plan.message}"
    s = np.asarray(plan.states)
    if s.ndim != 2 or s.shape[1] != STATE_DIM or s.shape[0] < 2 or not np.all(np.isfinite(s)):
        return f"malformed or non-finite states {s.shape}"
    if check_inputs:
        u = np.asarray(plan.inputs)
        if u.shape != (s.shape[0] - 1, INPUT_DIM) or not np.all(np.isfinite(u)):
            return f"malformed or non-finite inputs {u.shape}"
    if not (math.isfinite(plan.dt_s) and plan.dt_s > 0 and math.isfinite(plan.t0_s)):
        return f"bad timing t0={plan.t0_s} dt={plan.dt_s}"
    ma = float(plan.min_alpha)
    if not status.is_fallback and not math.isnan(ma) and ma < min_alpha:
        return f"unsafe: min alpha* {ma:.3f} < {min_alpha:g}"
    return None

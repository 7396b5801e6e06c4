"""Why a flight touched an obstacle: the first contact attributed to what the vehicle was flying then.

Causes (issue 18: "every collision in a committed run is attributed in its record"):

- ``hold``: no plan in force (before the first plan, or the autopilot held a position setpoint);
- ``accepted plan predicted it``: the plan in force, accepted from the optimizer, itself passes through the contact
  (its pose at the contact time touches the obstacle): the acceptance check missed it (e.g. between its substeps);
- ``fallback predicted it``: the same for a fallback (the shifted previous plan, the braking trajectory, ...);
- ``tracking error on an accepted plan`` / ``tracking error on a fallback``: the plan's pose at that time was clear
  and the vehicle was off it by ``tracking_error_m``;
- ``estimate error``: (SITL with an estimator error) the plan was clear in the estimate's frame and the vehicle was
  where it was told to be by its estimate, not by the truth; the SITL records say so separately.

The lockstep flight computes it from its own records: :func:`attribute_collision`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flightstack.collision.scale import min_scale
from flightstack.rotations import quat_from_euler_zyx, quat_to_rotation_matrix

__all__ = ["attribute_collision"]


def _plan_pose(plan: Any, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The plan's pose (R (3, 3), p (3,)) at ``t_s``, linear between its states (held after its end)."""
    states = np.asarray(plan.states, float)
    k_f = min(max((t_s - float(plan.t0_s)) / float(plan.dt_s), 0.0), states.shape[0] - 1.0)
    k = min(int(math.floor(k_f)), states.shape[0] - 2)
    a = k_f - k
    s = (1.0 - a) * states[k] + a * states[k + 1]
    return quat_to_rotation_matrix(quat_from_euler_zyx(s[6], s[7], s[8])), s[0:3]


def attribute_collision(event: Any, plan: Any | None, record: Any | None, parts: list[Any], obstacles: list[Any],
                        pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray) -> dict[str, Any]:
    """The cause of ``event`` (a :class:`sim.judge.CollisionEvent`): ``plan`` in force at its time (None: none),
    its ``record`` (:class:`sim.flight_result.PlanRecord`), the vehicle's true position and velocity then.

    Returns ``cause`` (module docstring), ``plan_index``, ``plan_status``, ``plan_source`` (optimizer / fallback /
    None), ``plan_alpha_at_contact`` (the plan's own alpha* for the touched part and obstacle at the contact time),
    ``tracking_error_m`` (vehicle - plan position then; the plan's position ``plan_pos_enu_m``), ``speed_mps`` and
    ``plan_message`` (its first 300 characters)."""
    out: dict[str, Any] = {"cause": "hold", "plan_index": None, "plan_status": None, "plan_source": None,
                           "plan_alpha_at_contact": None, "tracking_error_m": None, "plan_pos_enu_m": None,
                           "speed_mps": round(float(np.linalg.norm(vel_enu_mps)), 3), "plan_message": None}
    if plan is None:
        return out
    info = getattr(plan, "info", None) or {}
    message = str(getattr(plan, "message", "") or "")
    source = info.get("plan_source") or ("fallback" if "; fallback: " in message else "optimizer")
    R, p = _plan_pose(plan, float(event.t_s))
    alpha = float(min_scale(parts[event.part], R, p, obstacles[event.obstacle]))
    err = float(np.linalg.norm(np.asarray(pos_enu_m, float) - p))
    what = "an accepted plan" if source == "optimizer" else "a fallback"
    cause = (f"{'accepted plan' if source == 'optimizer' else 'fallback'} predicted it" if alpha < 1.0
             else f"tracking error on {what}")
    out.update(cause=cause, plan_source=source, plan_alpha_at_contact=round(alpha, 4),
               tracking_error_m=round(err, 4), plan_pos_enu_m=[round(float(x), 4) for x in p],
               plan_message=message[:300],
               plan_index=None if record is None else int(record.index),
               plan_status=None if record is None else str(record.status))
    return out

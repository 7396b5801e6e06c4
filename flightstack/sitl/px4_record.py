"""What a real PX4 SITL flight leaves behind (:mod:`flightstack.sitl.px4`): the truth trajectory in the world
frame, and the flight's record (outcome, minimum alpha* by truth, estimate-error statistics, ground contact in
flight, deadline misses, failsafes, the machine)."""

from __future__ import annotations

from typing import Any

import numpy as np

#: truth height above the start [m] that counts as airborne (takeoff begun / not yet landed)
AIRBORNE_M = 0.3
#: truth height [m] under which the vehicle touches the ground (SIH's ground is z = 0 at the true start)
CONTACT_M = 0.05
#: alpha* is solved exactly below this; above, a certified lower bound is reported
ALPHA_EXACT_BELOW = 3.0


def truth_trajectory(arrays: dict[str, np.ndarray] | None, start_w: np.ndarray
                     ) -> tuple[dict[str, np.ndarray], float | None, bool]:
    """SIH's truth as the judge's trajectory (``t`` from the first sample, ``pos_enu`` = ``start_w`` + truth, world
    frame), the monotonic time of its t = 0, and whether it ends landed (height < 0.15 m, speed < 0.3 m/s)."""
    if arrays is None or len(arrays["t"]) == 0:
        z = np.zeros((0, 3))
        return {"t": np.zeros(0), "pos_enu": z, "quat_wxyz": np.zeros((0, 4)), "vel_enu": z}, None, False
    t_mono = np.asarray(arrays["t_mono"], float)
    pos = np.asarray(arrays["pos_enu_m"], float) + np.asarray(start_w, float)[None, :]
    vel = np.asarray(arrays["vel_enu_mps"], float)
    traj = {"t": t_mono - t_mono[0], "pos_enu": pos, "quat_wxyz": np.asarray(arrays["quat_wxyz"], float),
            "vel_enu": vel, "t_wall": np.asarray(arrays["t"], float)}
    landed = bool(pos[-1, 2] - start_w[2] < 0.15 and np.linalg.norm(vel[-1]) < 0.3)
    return traj, float(t_mono[0]), landed


def _stats(x: np.ndarray) -> dict[str, float | None]:
    x = np.asarray(x, float)
    if x.size == 0:
        return {"mean": None, "p95_abs": None, "max_abs": None}
    return {"mean": round(float(np.mean(x)), 3), "p95_abs": round(float(np.percentile(np.abs(x), 95)), 3),
            "max_abs": round(float(np.max(np.abs(x))), 3)}


def min_alpha_truth(scenario: Any, traj: dict[str, np.ndarray]) -> float | None:
    """Minimum alpha* over the truth trajectory (every body part, every obstacle; exact below
    :data:`ALPHA_EXACT_BELOW`, else that certified lower bound)."""
    from flightstack.collision.scale import min_scale_batch
    from flightstack.geometry.robot import quadrotor_body
    from flightstack.rotations import quat_to_rotation_matrix

    pos = traj["pos_enu"]
    if len(pos) == 0 or not scenario.obstacles:
        return None
    R = np.stack([quat_to_rotation_matrix(q) for q in traj["quat_wxyz"]])
    a = min_scale_batch(quadrotor_body(), list(scenario.obstacles), R, pos, exact_below=ALPHA_EXACT_BELOW)
    return round(float(a.min()), 4)


def ground_contact(traj: dict[str, np.ndarray], start_z: float) -> dict[str, Any]:
    """Ground contact in flight by truth: between the first and the last time above :data:`AIRBORNE_M`, the
    lowest height and whether it fell under :data:`CONTACT_M`; plus the truth's maximum height."""
    h = traj["pos_enu"][:, 2] - start_z if len(traj["pos_enu"]) else np.zeros(0)
    up = np.flatnonzero(h > AIRBORNE_M)
    if up.size == 0:
        return {"contact": None, "airborne": False, "max_height_m": round(float(h.max()), 3) if h.size else None}
    seg = h[up[0]:up[-1] + 1]
    t = traj["t"]
    low = int(np.argmin(seg)) + int(up[0])
    return {"contact": bool(seg.min() < CONTACT_M), "airborne": True,
            "min_height_in_flight_m": round(float(seg.min()), 3),
            "t_min_height_s": round(float(t[low]), 2), "t_airborne_s": [round(float(t[up[0]]), 2),
                                                                       round(float(t[up[-1]]), 2)],
            "max_height_m": round(float(h.max()), 3)}


def estimate_error(series: dict[str, np.ndarray], traj: dict[str, np.ndarray], start_z: float) -> dict[str, Any]:
    """The estimate (mapped to the world through the pair at rest) minus the truth at the same time, in flight
    (truth height > :data:`AIRBORNE_M`) and over the whole record."""
    if not series or len(series["t"]) == 0:
        return {"n": 0}
    e = series["estimate_world_enu_m"] - series["truth_world_enu_m"]
    fly = series["truth_world_enu_m"][:, 2] - start_z > AIRBORNE_M
    yaw = np.degrees(np.angle(np.exp(1j * (series["yaw_estimate_rad"] - series["yaw_truth_rad"]))))
    out: dict[str, Any] = {"n": int(len(e)), "n_in_flight": int(fly.sum()),
                           "pair_dt_s_median_abs": round(float(np.median(np.abs(series["pair_dt_s"]))), 4)}
    for label, sel in (("in_flight", fly), ("all", np.ones(len(e), bool))):
        es = e[sel]
        out[label] = {"horizontal_m": _stats(np.linalg.norm(es[:, :2], axis=1)), "up_m": _stats(es[:, 2]),
                      "east_m": _stats(es[:, 0]), "north_m": _stats(es[:, 1]), "yaw_deg": _stats(yaw[sel])}
    return out


def contact_cause(cause: dict[str, Any] | None, event: dict[str, Any] | None, series: dict[str, np.ndarray],
                  traj: dict[str, np.ndarray]) -> dict[str, Any] | None:
    """The SITL cause of the first contact (:func:`flightstack.sitl.result.collision_cause`: the plan in force, in
    the onboard's frame, against the truth) split by PX4's estimate error then: ``estimate_error_enu_m`` (estimate -
    truth at the contact, from the estimate-vs-truth ``series``) and ``onboard_tracking_error_m`` (the estimate's
    distance from the plan: what the onboard could see). Where the plan was clear at that time and the estimate's
    error is the larger part (``|e| >= onboard tracking error``), the cause is ``estimate error``: the vehicle was
    where its estimate said the plan was. None without a contact."""
    if cause is None or event is None:
        return cause
    out = dict(cause)
    tw = traj.get("t_wall")
    if not series or len(series.get("t", ())) == 0 or tw is None or len(tw) == 0:
        out["estimate_error_m"] = None
        return out
    k = int(np.clip(np.searchsorted(traj["t"], float(event["t_s"])), 0, len(tw) - 1))
    t_c = float(tw[k])
    e_all = np.asarray(series["estimate_world_enu_m"], float) - np.asarray(series["truth_world_enu_m"], float)
    st = np.asarray(series["t"], float)
    e = np.array([np.interp(t_c, st, e_all[:, a]) for a in range(3)])
    out["estimate_error_enu_m"] = [round(float(x), 3) for x in e]
    out["estimate_error_m"] = round(float(np.linalg.norm(e)), 3)
    out["estimate_error_dt_s"] = round(float(np.min(np.abs(st - t_c))), 3)  # nearest estimate sample
    plan_p = out.get("plan_pos_enu_m")
    if plan_p is not None:
        on = float(np.linalg.norm(np.asarray(traj["pos_enu"][k], float) + e - np.asarray(plan_p, float)))
        out["onboard_tracking_error_m"] = round(on, 3)
        alpha = out.get("plan_alpha_at_contact")
        if alpha is not None and alpha >= 1.0 and float(np.linalg.norm(e)) >= on:
            out["cause_before_estimate"] = out["cause"]
            out["cause"] = "estimate error"
    return out


def _failsafes(ob_summary: dict[str, Any]) -> list[Any]:
    out = []
    for tr in ob_summary.get("transitions", []):
        text = " ".join(str(v) for v in (tr.values() if isinstance(tr, dict) else [tr]))
        if "FAILSAFE" in text.upper() or "fail" in text.lower():
            out.append(tr)
    return out


def flight_record(scenario: Any, traj: dict[str, np.ndarray], series: dict[str, np.ndarray],
                  ob_summary: dict[str, Any], verdict: Any, *, frame: str, rest: dict[str, Any],
                  machine: dict[str, Any], px4: Any, perception: dict[str, Any], n_stale: int,
                  estimate_counts: dict[str, int] | None = None) -> dict[str, Any]:
    """The JSON record of one real PX4 flight (see the module docstring)."""
    start_z = 0.0
    try:
        alpha = min_alpha_truth(scenario, traj)
    except Exception as exc:  # noqa: BLE001 - a record must come out even if the LP fails on one pose
        alpha = f"error: {exc}"
    return {
        "scenario": scenario.name, "seed": scenario.seed, "perception_frame": frame,
        "perception_frame_text": ("obstacles measured relative to the true pose, expressed in the autopilot's "
                                  "estimate frame (translation p_est - p_true)" if frame == "estimate" else
                                  "prior map in the true world frame, placed in PX4's local frame by the pair at rest"),
        "outcome": {"success": verdict.success, "reached_goal_by_truth": verdict.reached_goal,
                    "collision_by_truth": verdict.collision, "collision_event": verdict.collision_event,
                    "collision_cause": contact_cause(verdict.collision_cause, verdict.collision_event, series, traj),
                    "landed_by_truth": verdict.landed, "onboard_outcome": verdict.onboard_outcome,
                    "onboard_exit_code": verdict.onboard_exit_code,
                    "final_goal_distance_m": verdict.final_goal_distance_m, "nav_time_s": verdict.nav_time_s},
        "min_alpha_truth": alpha, "ground_contact_in_flight": ground_contact(traj, start_z).get("contact"),
        "ground": ground_contact(traj, start_z),
        "estimate_error": estimate_error(series, traj, start_z),
        "origin_at_rest": rest,
        "deadline_misses": verdict.deadline_misses, "deadline_miss_fraction": verdict.deadline_miss_fraction,
        "loop_iterations": verdict.loop_iterations, "solve_time_s": verdict.solve_time_s,
        "failsafes": _failsafes(ob_summary),
        "onboard_commands": ob_summary.get("commands", []),
        "machine": machine,
        "px4": {"ready_after_s": px4.ready_after_s, "returncode": px4.returncode,
                "ulogs": [p.name for p in px4.ulogs], "console_log": str(px4.console_log),
                "truth_samples": len(px4.truth)},
        "perception": {"counts": perception.get("counts"), "n_estimate_stale": n_stale},
        "estimate_source": "PX4 GCS link: LOCAL_POSITION_NED + ATTITUDE_QUATERNION at 50 Hz, stamped at reception",
        "estimate_counts": estimate_counts or {},
    }

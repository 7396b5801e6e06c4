"""Statistics for measuring real PX4 SITL (tools/measure_px4.py): interval and error statistics, message
rates, estimate-vs-truth alignment, ODOMETRY's velocity frame, estimate-error dynamics, event names."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["align_truth", "analyse_odometry", "err_stats", "error_dynamics", "event_names", "hb_intervals", "rates",
           "stats"]


def stats(x: np.ndarray) -> dict[str, float | int | None]:
    x = np.asarray(x, float)
    if x.size == 0:
        return {"n": 0, "median": None, "p95": None, "max": None}
    return {"n": int(x.size), "median": round(float(np.median(x)), 4), "p95": round(float(np.percentile(x, 95)), 4),
            "max": round(float(x.max()), 4), "min": round(float(x.min()), 4)}


def err_stats(e: np.ndarray) -> dict[str, float | None]:
    e = np.asarray(e, float)
    if e.size == 0:
        return {"n": 0}
    a = np.abs(e)
    return {"n": int(e.size), "mean": round(float(e.mean()), 3), "mean_abs": round(float(a.mean()), 3),
            "p95_abs": round(float(np.percentile(a, 95)), 3), "max_abs": round(float(a.max()), 3)}


def rates(times: dict[str, list[float]], t0: float, t1: float) -> dict[str, float]:
    dur = max(t1 - t0, 1e-6)
    out = {k: round(sum(1 for t in v if t0 <= t < t1) / dur, 2) for k, v in times.items()}
    out = {k: v for k, v in sorted(out.items(), key=lambda kv: -kv[1]) if v > 0}
    out["_total"] = round(sum(out.values()), 1)
    return out


def hb_intervals(hb: list[tuple[float, int, int, int]], t0: float, t1: float) -> dict[str, Any]:
    t = np.array([h[0] for h in hb if t0 <= h[0] < t1])
    return stats(np.diff(t)) if t.size > 1 else stats(np.zeros(0))


def align_truth(truth: dict[str, np.ndarray], lp: np.ndarray) -> tuple[np.ndarray, str, float]:
    """Truth NED interpolated at the LOCAL_POSITION_NED samples: by PX4 time when both streams share it."""
    tt_px4, tt_rx = truth["t_usec"] * 1e-6, truth["t_mono"]
    lp_px4, lp_rx = lp[:, 1] * 1e-3, lp[:, 0]
    off_truth = float(np.median(tt_rx - tt_px4))
    off_lp = float(np.median(lp_rx - lp_px4))
    same_clock = abs(off_truth - off_lp) < 0.05
    t_est = lp_px4 if same_clock else lp_rx
    t_tru = tt_px4 if same_clock else tt_rx
    ned = np.column_stack([np.interp(t_est, t_tru, truth["pos_ned_m"][:, i]) for i in range(3)])
    return ned, ("px4_time" if same_clock else "receive_time"), round(off_lp - off_truth, 4)


def analyse_odometry(odometry: list[tuple[float, ...]], local_position: list[tuple[float, ...]], t0: float,
                     t1: float) -> dict[str, Any]:
    """ODOMETRY's frames, and whether its velocity matches LOCAL_POSITION_NED's (NED) or that rotated into
    the body (FRD) by ODOMETRY's own attitude, over samples moving > 0.2 m/s horizontally."""
    od = np.array([o for o in odometry if t0 <= o[0] < t1], float)
    lp = np.array([p for p in local_position if t0 <= p[0] < t1], float)
    if len(od) < 10 or len(lp) < 10:
        return {"n": len(od)}
    v_od = od[:, 11:14]
    v_lp = np.column_stack([np.interp(od[:, 0], lp[:, 0], lp[:, 5 + i]) for i in range(3)])
    w, x, y, z = od[:, 7:11].T  # body FRD -> NED
    rot = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                    np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                    np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)
    v_lp_body = np.einsum("nji,nj->ni", rot, v_lp)  # R^T v
    moving = np.linalg.norm(v_lp[:, :2], axis=1) > 0.2
    yaw = np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    sel = moving if moving.sum() >= 5 else np.ones(len(od), bool)
    rms_ned = float(np.sqrt(np.mean(np.sum((v_od - v_lp) ** 2, axis=1)[sel])))
    rms_body = float(np.sqrt(np.mean(np.sum((v_od - v_lp_body) ** 2, axis=1)[sel])))
    return {"n": len(od), "frame_id": sorted({int(v) for v in od[:, 2]}),
            "child_frame_id": sorted({int(v) for v in od[:, 3]}),
            "samples_compared": int(sel.sum()), "yaw_ned_deg_range": [round(float(yaw[sel].min()), 1),
                                                                      round(float(yaw[sel].max()), 1)],
            "vel_rms_diff_vs_local_position_ned_mps": round(rms_ned, 4),
            "vel_rms_diff_vs_body_frd_mps": round(rms_body, 4),
            "velocity_frame": "NED" if rms_ned < rms_body else "body FRD"}


def event_names(sitl: Path) -> dict[int, str]:
    """Event id -> "namespace/name: message" from the PX4 build's events/all_events.json (if there)."""
    path = sitl / "PX4/build/px4_sitl_default/events/all_events.json"
    try:
        comps = json.loads(path.read_text())["components"]
    except (OSError, ValueError, KeyError):
        return {}
    return {(int(cid) << 24) | int(eid): f"{ns}/{e.get('name')}: {e.get('message', '')}"
            for cid, c in comps.items() for ns, g in c.get("event_groups", {}).items()
            for eid, e in g.get("events", {}).items()}


def error_dynamics(t: np.ndarray, e: np.ndarray) -> dict[str, Any]:
    """For an estimate-error series (per axis): the std of its 1 s increments (a random walk's rate) and the
    lag where its autocorrelation (mean removed) first drops below 1/e."""
    if len(t) < 20 or t[-1] - t[0] < 4.0:
        return {}
    tg = np.arange(t[0], t[-1], 0.1)
    out: dict[str, Any] = {}
    for i, ax in enumerate(("north", "east", "down")):
        x = np.interp(tg, t, e[:, i])
        inc = x[10:] - x[:-10]
        xc = x - x.mean()
        ac = np.correlate(xc, xc, "full")[len(xc) - 1:]
        ac = ac / ac[0] if ac[0] > 0 else ac
        below = np.nonzero(ac < math.exp(-1.0))[0]
        out[ax] = {"increment_std_1s_m": round(float(inc.std()), 4),
                   "autocorr_1e_s": round(float(below[0] * 0.1), 1) if below.size else None}
    return out

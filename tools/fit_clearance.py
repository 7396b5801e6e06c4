#!/usr/bin/env python3
"""Fit the clearance budget's terms (issue 18) from flights: the tracking-error bound and the estimate uncertainty.

Two sources, each an outside reference for one term:

- ``--lockstep N``: N paper-world flights of the proposed planner on the rotorpy plant at compute_scale 0 (pure
  tracking: the plant's position loop on the plan's setpoints) and at compute_scale 1 (plans applied after their
  measured compute time). Error = true position - the setpoint in force.
- ``--ulog FILE ...``: real PX4 SITL flights (the .ulg files the px4-sitl harness keeps). PX4's own log holds
  our offboard setpoints (``trajectory_setpoint``), its estimate (``vehicle_local_position``, with ``eph`` / ``epv``)
  and SIH's truth (``vehicle_local_position_groundtruth``): tracking error = estimate - setpoint (what PX4's
  position loop leaves), estimate error = truth - estimate, compared with PX4's reported ``eph`` / ``epv``.

The tracking bound is a linear quantile regression ``err <= a + b |v| + c |acc|`` (a, b, c >= 0; quantile
``--quantile``, default 0.99), solved as a linear program with HiGHS (scipy.optimize.linprog).

    .venv/bin/python tools/fit_clearance.py --lockstep 6 --ulog RUN/*/sitl/px4/*.ulg \
        --out tools/results/clearance_fit.json
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linprog

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.bench_metadata import bench_metadata  # noqa: E402

logger = logging.getLogger("fit_clearance")


def quantile_fit(err: np.ndarray, speed: np.ndarray, accel: np.ndarray, q: float, max_rows: int = 20000,
                 seed: int = 0) -> dict[str, float]:
    """``err <= a + b speed + c accel`` at quantile ``q`` (pinball loss, a, b, c >= 0), subsampled to ``max_rows``."""
    n = err.shape[0]
    if n > max_rows:
        idx = np.random.default_rng(seed).choice(n, max_rows, replace=False)
        err, speed, accel = err[idx], speed[idx], accel[idx]
        n = max_rows
    X = np.stack([np.ones(n), speed, accel], axis=1)
    # variables: beta (3, >= 0), u+ (n), u- (n); err - X beta = u+ - u-; min q sum u+ + (1 - q) sum u-
    c = np.concatenate([np.zeros(3), np.full(n, q), np.full(n, 1.0 - q)])
    A_eq = np.hstack([X, np.eye(n), -np.eye(n)]) if n <= 4000 else None
    if A_eq is None:
        import scipy.sparse as sp

        A_eq = sp.hstack([sp.csr_matrix(X), sp.eye(n), -sp.eye(n)]).tocsr()
    res = linprog(c, A_eq=A_eq, b_eq=err, bounds=[(0, None)] * (3 + 2 * n), method="highs")
    if not res.success:
        raise RuntimeError(f"quantile regression failed: {res.message}")
    a, b, cc = (float(v) for v in res.x[:3])
    bound = a + b * speed + cc * accel
    return {"a_m": a, "b_s": b, "c_s2": cc, "coverage": float(np.mean(err <= bound + 1e-9)), "n": int(n),
            "err_p50_m": float(np.median(err)), "err_p99_m": float(np.quantile(err, 0.99)),
            "err_max_m": float(err.max())}


# ------------------------------------------------------------------------------------------ lockstep plant
def lockstep_samples(seeds: list[int], compute_scale: float) -> dict[str, np.ndarray]:
    """Per plant sample while a plan is in force: error (m), speed (m/s), acceleration (m/s^2), latency (s)."""
    from flightstack.planners.registry import make_planner
    from sim.lockstep import fly
    from sim.world import make_scenario

    planner = make_planner("scale_admm")
    out: dict[str, list[np.ndarray]] = {"err": [], "speed": [], "accel": [], "latency": []}
    for seed in seeds:
        res = fly(make_scenario("paper", seed), planner, compute_scale=compute_scale)
        ok = res.plan_index >= 0
        dt = 1.0 / res.plant_rate_hz
        acc = np.gradient(res.vel_enu_mps, dt, axis=0)
        lat = np.array([p.latency_s for p in res.plans])
        n = min(len(res.t_s), len(res.setpoint_pos_enu_m))
        ok = ok[:n]
        err = np.linalg.norm(res.pos_enu_m[:n] - res.setpoint_pos_enu_m[:n], axis=1)
        out["err"].append(err[ok])
        out["speed"].append(np.linalg.norm(res.vel_enu_mps[:n], axis=1)[ok])
        out["accel"].append(np.linalg.norm(acc[:n], axis=1)[ok])
        out["latency"].append(lat[res.plan_index[:n][ok]])
        logger.info("seed %d cs %.0f: %s, %d samples", seed, compute_scale, res.outcome, int(ok.sum()))
    return {k: np.concatenate(v) for k, v in out.items()}


# ------------------------------------------------------------------------------------------ PX4 logs
def _zoh(t_src: np.ndarray, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``x`` sampled at ``t_src`` held to times ``t`` (last sample at or before; NaN before the first)."""
    i = np.searchsorted(t_src, t, side="right") - 1
    out = np.full((t.shape[0],) + x.shape[1:], np.nan)
    ok = i >= 0
    out[ok] = x[i[ok]]
    return out


def ulog_samples(path: str) -> dict[str, np.ndarray]:
    """Per estimate sample in offboard flight (above 0.5 m): tracking error (estimate - setpoint), speed, accel,
    the estimate error against SIH's truth (horizontal, vertical) and PX4's eph / epv."""
    from pyulog import ULog

    u = ULog(path, ["trajectory_setpoint", "vehicle_local_position", "vehicle_local_position_groundtruth",
                    "vehicle_control_mode"])
    d = {x.name: x.data for x in u.data_list}
    sp, lp, gt, cm = (d[k] for k in ("trajectory_setpoint", "vehicle_local_position",
                                      "vehicle_local_position_groundtruth", "vehicle_control_mode"))
    t = lp["timestamp"] * 1e-6
    est = np.stack([lp["x"], lp["y"], lp["z"]], axis=1)
    sp_t = sp["timestamp"] * 1e-6
    sp_p = np.stack([sp[f"position[{i}]"] for i in range(3)], axis=1)
    sp_v = np.nan_to_num(np.stack([sp[f"velocity[{i}]"] for i in range(3)], axis=1))
    age = t - _zoh(sp_t, sp_t, t)
    # the logger keeps trajectory_setpoint at about 5 Hz while we stream 50 Hz: carry the logged sample on with its
    # own velocity (else the log's sampling, v x up to 0.2 s, reads as tracking error)
    sp_at = _zoh(sp_t, sp_p, t) + _zoh(sp_t, sp_v, t) * age[:, None]
    offb = _zoh(cm["timestamp"] * 1e-6, cm["flag_control_offboard_enabled"].astype(float), t)
    gt_p = _zoh(gt["timestamp"] * 1e-6, np.stack([gt["x"], gt["y"], gt["z"]], axis=1), t)
    ok = (offb > 0.5) & np.isfinite(sp_at).all(axis=1) & (age < 0.25) & (-est[:, 2] > 0.5)
    e_est = gt_p - est  # NED; PX4's local origins of the estimate and the truth agree up to the estimator's start
    return {
        "err": np.linalg.norm(est - sp_at, axis=1)[ok],
        "speed": np.linalg.norm(np.stack([lp["vx"], lp["vy"], lp["vz"]], axis=1), axis=1)[ok],
        "accel": np.linalg.norm(np.stack([lp["ax"], lp["ay"], lp["az"]], axis=1), axis=1)[ok],
        "est_err_h": np.linalg.norm(e_est[:, :2], axis=1)[ok], "est_err_v": np.abs(e_est[:, 2])[ok],
        "eph": lp["eph"][ok], "epv": lp["epv"][ok],
    }


def estimate_report(s: dict[str, np.ndarray]) -> dict[str, Any]:
    """How PX4's eph / epv cover the estimate error (SIH truth)."""
    ok = np.isfinite(s["est_err_h"]) & np.isfinite(s["est_err_v"])
    out: dict[str, Any] = {"n": int(ok.sum())}
    for k in ("est_err_h", "est_err_v", "eph", "epv"):
        x = s[k][ok]
        out[k] = {"p50": float(np.median(x)), "p95": float(np.quantile(x, 0.95)), "max": float(x.max())}
    for kk in (1.0, 2.0, 3.0):
        out[f"within_{kk:.0f}_sigma_h"] = float(np.mean(s["est_err_h"][ok] <= kk * s["eph"][ok]))
        out[f"within_{kk:.0f}_sigma_v"] = float(np.mean(s["est_err_v"][ok] <= kk * s["epv"][ok]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lockstep", type=int, default=0, help="paper seeds 0..N-1 on the rotorpy plant")
    ap.add_argument("--ulog", nargs="*", default=[], help="PX4 SITL .ulg files")
    ap.add_argument("--quantile", type=float, default=0.99)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    result: dict[str, Any] = {"meta": bench_metadata(), "quantile": a.quantile}
    if a.lockstep:
        seeds = list(range(a.lockstep))
        for cs in (0.0, 1.0):
            s = lockstep_samples(seeds, cs)
            fit = quantile_fit(s["err"], s["speed"], s["accel"], a.quantile)
            lv = s["latency"] * s["speed"]
            fit["latency_s_p50"] = float(np.median(s["latency"]))
            if cs > 0:  # what latency adds on top of the zero-latency bound, per m of latency x speed
                f0 = result["lockstep_cs0"]
                excess = s["err"] - (f0["a_m"] + f0["b_s"] * s["speed"] + f0["c_s2"] * s["accel"])
                big = lv > 0.02
                fit["excess_over_cs0_per_latency_speed_p99"] = (
                    float(np.quantile(excess[big] / lv[big], a.quantile)) if big.any() else None)
            result[f"lockstep_cs{cs:.0f}"] = {"seeds": seeds, **fit}
    if a.ulog:
        parts = [ulog_samples(p) for p in a.ulog]
        s = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        result["px4_sitl"] = {"files": [str(Path(p).name) for p in a.ulog],
                              "tracking": quantile_fit(s["err"], s["speed"], s["accel"], a.quantile),
                              "estimate": estimate_report(s)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2, default=lambda x: None if isinstance(x, float) and
                                not math.isfinite(x) else str(x)) + "\n")
    logger.info("%s", json.dumps({k: v for k, v in result.items() if k != "meta"}, indent=1)[:4000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

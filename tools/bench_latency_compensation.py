#!/usr/bin/env python3
"""Latency compensation A/B (issue 18): how far the vehicle is from the plan in force, with and without planning
from the predicted state (``latency_compensation``), under a CPU hog on one core.

Paired and interleaved: per paper seed, the two arms fly one after the other (order alternating by seed) in the
lockstep simulation at compute_scale 1 (each plan takes effect after its measured compute time) while a
:class:`sim.cpu_hog.CpuHog` spins on one of the machine's cores for the whole run. Per flight: the outcome, the
tracking error (true position - the position setpoint in force, per plant sample) at every sample and at the
plan takeovers (the first sample after a new plan takes effect: what the latency moves), with median and spread
over the flights; the side-by-side ratio on / off of the per-seed medians. One warm-up flight (not counted).

    .venv/bin/python tools/bench_latency_compensation.py --seeds 0-9 --out tools/results/bench_latency_compensation.json
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.bench_metadata import bench_metadata  # noqa: E402

logger = logging.getLogger("bench_latency_compensation")


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def one_flight(seed: int, on: bool) -> dict:
    """One paper-world lockstep flight at compute_scale 1 with ``latency_compensation`` = ``on``."""
    from flightstack.planners.registry import make_planner
    from sim.lockstep import fly
    from sim.world import make_scenario

    planner = make_planner("proposed", latency_compensation=on)
    res = fly(make_scenario("paper", seed), planner, compute_scale=1.0)
    n = min(len(res.t_s), len(res.setpoint_pos_enu_m))
    idx = np.asarray(res.plan_index[:n])
    err = np.linalg.norm(res.pos_enu_m[:n] - res.setpoint_pos_enu_m[:n], axis=1)
    ok = idx >= 0
    takeover = np.flatnonzero(ok[1:] & (idx[1:] != idx[:-1])) + 1
    def q(x: np.ndarray, p: float) -> float | None:
        return float(np.quantile(x, p)) if x.size else None

    e_all, e_take = err[ok], err[takeover]
    return {"seed": seed, "latency_compensation": on, "outcome": res.outcome,
            "collision": res.collision is not None, "nav_time_s": res.nav_time_s,
            "solve_median_ms": 1e3 * float(np.median(res.solve_times_s)),
            "err_p50_m": q(e_all, 0.5), "err_p99_m": q(e_all, 0.99), "err_max_m": q(e_all, 1.0),
            "takeover_err_p50_m": q(e_take, 0.5), "takeover_err_p95_m": q(e_take, 0.95),
            "takeover_err_max_m": q(e_take, 1.0), "n_takeovers": int(takeover.size)}


def _spread(rows: list[dict], key: str) -> dict:
    v = np.array([r[key] for r in rows if r[key] is not None], float)
    if not v.size:
        return {"median": None}
    return {"median": float(np.median(v)), "p25": float(np.quantile(v, 0.25)), "p75": float(np.quantile(v, 0.75)),
            "min": float(v.min()), "max": float(v.max()), "n": int(v.size)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9", help="paper seeds, e.g. 0-9 or 0,3,5-7")
    ap.add_argument("--hog", type=int, default=1, help="cores to spin on (0: none)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    import torch

    from sim.cpu_hog import CpuHog

    torch.set_num_threads(1)
    seeds = _seeds(args.seeds)
    hog = CpuHog(args.hog) if args.hog else None
    rows: list[dict] = []
    if hog:
        hog.start()
    try:
        one_flight(seeds[0], True)  # warm-up (imports, kernels, caches)
        for i, seed in enumerate(seeds):
            for on in ((True, False) if i % 2 == 0 else (False, True)):
                rows.append(one_flight(seed, on))
                r = rows[-1]
                print(f"seed {seed} compensation {'on ' if on else 'off'}: {r['outcome']}, takeover error "
                      f"p50/p95/max {r['takeover_err_p50_m']:.3f}/{r['takeover_err_p95_m']:.3f}/"
                      f"{r['takeover_err_max_m']:.3f} m, all p99 {r['err_p99_m']:.3f} m", flush=True)
    finally:
        if hog:
            hog.stop()
    arms = {name: [r for r in rows if r["latency_compensation"] == on] for name, on in (("on", True), ("off", False))}
    keys = ("takeover_err_p50_m", "takeover_err_p95_m", "takeover_err_max_m", "err_p50_m", "err_p99_m",
            "err_max_m", "solve_median_ms")
    summary = {name: {"success": sum(r["outcome"] == "success" for r in rs),
                      "collisions": sum(r["collision"] for r in rs), "flights": len(rs)}
               | {k: _spread(rs, k) for k in keys} for name, rs in arms.items()}
    ratios = {}
    for k in keys:  # per seed on / off, then the median and spread of those ratios
        on = {r["seed"]: r[k] for r in arms["on"]}
        off = {r["seed"]: r[k] for r in arms["off"]}
        rs = [on[s] / off[s] for s in seeds if on.get(s) and off.get(s)]
        ratios[k] = _spread([{"x": x} for x in rs], "x") if rs else {"median": None}
    meta = bench_metadata() | {"hog_cores": args.hog, "hog_cpu_s": hog.cpu_time_s() if hog else None,
                               "compute_scale": 1.0, "seeds": seeds}
    out = {"meta": meta, "summary": summary, "ratio_on_over_off": ratios, "flights": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(json.dumps({"summary": summary, "ratio_on_over_off": {k: v["median"] for k, v in ratios.items()}},
                     indent=1))


if __name__ == "__main__":
    main()

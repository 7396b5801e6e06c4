"""MPC step time of the scale-ADMM planner: warm-started consecutive steps along a trajectory.

For M obstacles (boxes along a 2 m/s corridor, all inside the sensing box) and horizon T, N = 5 robot parts, the
vehicle follows each plan's first step exactly (so the next call is a realistic warm-started MPC step) and every
``plan()`` call is timed: median / p95 / p99 / max of the total, ADMM iterations, the share of each phase (dual /
state / multiplier / safety / other) and the plan statuses. Variants: ``paper`` (``ScaleADMMConfig.paper_exact()``:
all N*M*T dual QPs every iteration, true obstacles, no input-rate term, no escape), ``default`` (the planner's
defaults: exact-alpha* active set ``active_alpha=0.05``, 0.1 m planning clearance, input-rate weights, safety check
with 2 poses per step, local-minimum escape) and ``active`` (paper_exact with only ``active_alpha=0.05``).

Usage: ``python tools/bench_mpc.py [--quick] [--steps K] [--device cpu|cuda|all] [--out tools/results]``.
Writes ``bench_mpc.json`` (metadata via tools/_benchmeta.py, per-step records) and ``bench_mpc.md``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path


def _threads_from_argv(argv: list[str]) -> int:
    for k, a in enumerate(argv):
        if a == "--threads" and k + 1 < len(argv):
            return int(argv[k + 1])
        if a.startswith("--threads="):
            return int(a.split("=", 1)[1])
    return 1


# BLAS/OpenMP pools must be sized before numpy/torch load: on this shared 2-core machine two threads per pool
# oversubscribe the cores and small matrix products get 10x slower (measured), so the default is 1
_THREADS = _threads_from_argv(sys.argv[1:])
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, str(_THREADS))

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightstack.geometry import Polytope  # noqa: E402
from flightstack.planners.base import Reference, VehicleState  # noqa: E402
from flightstack.planners.scale_admm import ScaleADMMConfig, ScaleADMMPlanner  # noqa: E402

try:
    from tools._benchmeta import bench_metadata  # noqa: E402
except ImportError:  # pragma: no cover - run from another working directory
    bench_metadata = None

PHASES = ("dual", "state", "multiplier", "safety", "other")
VARIANTS = {
    "paper": lambda **kw: ScaleADMMConfig.paper_exact(**kw),
    "default": lambda **kw: ScaleADMMConfig(**kw),
    "active": lambda **kw: ScaleADMMConfig.paper_exact(active_alpha=0.05, **kw),
}


def corridor(m: int, seed: int = 0) -> tuple[list[Polytope], Reference]:
    """M boxes along a straight 2 m/s reference along +y, all inside the sensing box: every 8th one sits on the
    path (the plan must go around it), the others 0.6-2.5 m to the side (alternating), y in [1.5, 9.5]."""
    rng = np.random.default_rng(seed)
    obs = []
    for k in range(m):
        side = 1.0 if k % 2 == 0 else -1.0
        y = 1.5 + 8.0 * k / max(m, 1) + rng.uniform(-0.2, 0.2)
        if k % 8 == 0:  # on the path
            x, z = rng.uniform(-0.15, 0.15), 1.0 + rng.uniform(-0.1, 0.1)
            h = np.array([rng.uniform(0.2, 0.35), rng.uniform(0.1, 0.2), rng.uniform(0.2, 0.35)])
        else:
            x, z = side * rng.uniform(0.9, 2.5), rng.uniform(0.6, 1.4)
            h = rng.uniform(0.15, 0.3, 3)
        obs.append(Polytope.box(h, (x, y, z), name=f"box{k}"))
    t = np.linspace(0.0, 10.0, 101)
    pos = np.stack([np.zeros_like(t), 2.0 * t, np.ones_like(t)], 1)
    vel = np.tile([0.0, 2.0, 0.0], (len(t), 1))
    return obs, Reference(t, pos, vel, np.zeros(len(t)))


def run_case(m: int, T: int, variant: str, steps: int, warmup: int, device: str) -> dict:
    obs, ref = corridor(m)
    cfg = VARIANTS[variant](horizon=T, device=device)
    pl = ScaleADMMPlanner(cfg)
    st = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 2.0, 0.0]), np.zeros(3))
    recs = []
    for k in range(warmup + steps):
        t0 = time.perf_counter()
        plan = pl.plan(st, ref, obs)
        wall = time.perf_counter() - t0
        if k >= warmup:
            recs.append(
                {
                    "t_s": round(st.t_s, 3),
                    "wall_s": wall,
                    "status": plan.status.name,
                    "iterations": plan.iterations,
                    "n_lcps": plan.n_lcps,
                    "n_obstacles": plan.info["n_obstacles"],
                    "n_active": plan.info["n_active_triples"],
                    "lemke_pivots": plan.info["lemke_pivots"],
                    "min_alpha": plan.min_alpha,
                    "timings_s": dict(plan.timings_s),
                }
            )
        s = plan.states[1]
        st = VehicleState(round(st.t_s + cfg.dt_s, 6), s[0:3], s[3:6], s[6:9])
    tot = np.array([r["wall_s"] for r in recs]) * 1e3
    its = np.array([r["iterations"] for r in recs])
    phase_sum = {p: float(sum(r["timings_s"].get(p, 0.0) for r in recs)) for p in PHASES}
    phase_sum["other"] += float(sum(r["timings_s"].get("setup", 0.0) for r in recs))
    denom = sum(phase_sum.values()) or 1.0
    statuses: dict[str, int] = {}
    for r in recs:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {
        "M": m,
        "T": T,
        "N": 5,
        "variant": variant,
        "device": device,
        "steps": steps,
        "warmup": warmup,
        "total_ms": {
            "median": float(np.median(tot)),
            "p95": float(np.percentile(tot, 95)),
            "p99": float(np.percentile(tot, 99)),
            "max": float(tot.max()),
            "min": float(tot.min()),
        },
        "iterations": {"median": float(np.median(its)), "mean": float(its.mean()), "max": int(its.max())},
        "phase_share": {p: phase_sum[p] / denom for p in PHASES},
        "statuses": statuses,
        "min_alpha": float(min(r["min_alpha"] for r in recs)),
        "records": recs,
    }


def markdown(results: list[dict], meta: dict) -> str:
    lines = [
        "# bench_mpc: scale-ADMM MPC step time (warm-started consecutive steps)",
        "",
        f"- device: {meta.get('device')}, torch threads {meta.get('torch_threads')}, BLAS/OMP threads "
        f"{meta.get('blas_omp_threads')}, cpu {meta.get('cpu_model')}",
        f"- loadavg start {meta.get('loadavg')} end {meta.get('loadavg_end')}: {meta.get('note')}",
        f"- commit {meta.get('git_commit')} (dirty: {meta.get('git_dirty')}), {meta.get('timestamp_utc')}",
        "- corridor of M boxes along a 2 m/s reference (every 8th on the path), N = 5 parts, budget 80 ms, 25 "
        "iterations max; `paper` = ScaleADMMConfig.paper_exact() (all N*M*T dual QPs per iteration), `default` = "
        "the planner's defaults (active set, 0.1 m clearance, input-rate cost, 2 poses per step checked, escape), "
        "`active` = paper_exact + active_alpha 0.05; the vehicle follows each plan's first step (warm-started steps)",
        "",
        "| variant | device | M | T | median ms | p95 | p99 | max | iters med/max | dual | state | mult | safety "
        "| other | statuses | min alpha* |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        t, sh = r["total_ms"], r["phase_share"]
        st = ", ".join(f"{k}:{v}" for k, v in sorted(r["statuses"].items()))
        lines.append(
            f"| {r['variant']} | {r['device']} | {r['M']} | {r['T']} | {t['median']:.1f} | {t['p95']:.1f} | "
            f"{t['p99']:.1f} | {t['max']:.1f} | {r['iterations']['median']:.0f}/{r['iterations']['max']} | "
            f"{100 * sh['dual']:.0f}% | {100 * sh['state']:.0f}% | {100 * sh['multiplier']:.0f}% | "
            f"{100 * sh['safety']:.0f}% | {100 * sh['other']:.0f}% | {st} | {r['min_alpha']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="M in {4, 32}, T = 16, 12 steps")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per case (default 30, quick 12)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="auto", help="cpu, cuda, all or auto (cpu + cuda when present)")
    ap.add_argument("--variants", default="paper,default,active")
    ap.add_argument("--threads", type=int, default=1, help="torch and BLAS/OpenMP threads (default 1)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(args.threads)
    Ms, Ts = ((4, 32), (16,)) if args.quick else ((4, 8, 16, 32), (8, 16, 24))
    steps = args.steps or (12 if args.quick else 30)
    devices = ["cpu"]
    if args.device in ("cuda", "all", "auto") and torch.cuda.is_available():
        devices = ["cuda"] if args.device == "cuda" else ["cpu", "cuda"]
    variants = [v for v in args.variants.split(",") if v]
    meta = bench_metadata() if bench_metadata else {"device": "cpu", "torch_threads": torch.get_num_threads()}
    pools = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    meta["blas_omp_threads"] = {v: os.environ.get(v) for v in pools}
    meta["note"] = "shared 2-core machine: other engineers ran tests/benchmarks at the same time (see loadavg)"
    results = []
    t_all = time.perf_counter()
    for dev in devices:
        for variant in variants:
            for T in Ts:
                for m in Ms:
                    r = run_case(m, T, variant, steps, args.warmup, dev)
                    results.append(r)
                    t = r["total_ms"]
                    print(
                        f"{variant:7s} {dev:4s} M={m:2d} T={T:2d}: median {t['median']:7.1f} ms  p99 {t['p99']:7.1f}"
                        f"  max {t['max']:7.1f}  iters {r['iterations']['median']:.0f}  {r['statuses']}",
                        flush=True,
                    )
    meta["bench_wall_s"] = time.perf_counter() - t_all
    meta["loadavg_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "bench_mpc_quick" if args.quick else "bench_mpc"
    (out / f"{name}.json").write_text(json.dumps({"metadata": meta, "results": results}, indent=1))
    (out / f"{name}.md").write_text(markdown(results, meta))
    print(f"wrote {out / (name + '.json')} and {out / (name + '.md')} in {meta['bench_wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

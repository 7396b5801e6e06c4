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

Tree comparison: ``python tools/bench_mpc.py --ref fdb4fce [--repeats 5]`` times the same MPC steps with this
working tree and with ``--ref`` (checked out by ``git worktree`` into a temporary folder), each in fresh worker
processes that alternate between repeats (machine drift spreads over both): the ``default`` corridor case at
M = 32, T = 16 and the replay of tests/data/replay/paper3.npz (every planner call of a paper-world flight, in
order). The compute budget is large there (``budget_s = 10``), so both trees run the same iterations (checked) and
the wall time of ``plan()`` is comparable. Writes ``bench_mpc_trees.{json,md}``: per tree and case the median
and IQR of the step time, the spread of the per-repeat medians, and the ratio this tree / ref.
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

_ROOT = Path(__file__).resolve().parents[1]
_WORKER_TREE = sys.argv[sys.argv.index("--worker") + 1] if "--worker" in sys.argv else str(_ROOT)
sys.path.insert(0, _WORKER_TREE)  # a worker of the tree comparison imports the planner of its tree

from flightstack.geometry import Polytope  # noqa: E402
from flightstack.planners.base import Reference, VehicleState  # noqa: E402
from flightstack.planners.scale_admm import ScaleADMMConfig, ScaleADMMPlanner  # noqa: E402

sys.path.insert(0, str(_ROOT / "tools"))
try:
    from _benchmeta import bench_metadata  # noqa: E402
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


def run_case(m: int, T: int, variant: str, steps: int, warmup: int, device: str, **changes) -> dict:
    obs, ref = corridor(m)
    cfg = VARIANTS[variant](horizon=T, device=device, **changes)
    pl = ScaleADMMPlanner(cfg)
    st = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 2.0, 0.0]), np.zeros(3))
    recs = []
    for k in range(warmup + steps):
        t0, c0 = time.perf_counter(), time.process_time()
        plan = pl.plan(st, ref, obs)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if k >= warmup:
            recs.append(
                {
                    "t_s": round(st.t_s, 3),
                    "wall_s": wall,
                    "cpu_s": cpu,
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


# ------------------------------------------------------------------------------------------ tree comparison
REPLAY = _ROOT / "tests" / "data" / "replay" / "paper3.npz"


def replay_case(path: Path) -> dict:
    """Every planner event of a recorded flight (tests/data/replay) in order; the wall time of each plan() call."""
    d = np.load(path)
    names = json.loads(path.with_suffix(".json").read_text())["obs_names"]
    ref = Reference(d["ref_t_s"], d["ref_pos_enu_m"], d["ref_vel_enu_mps"], d["ref_yaw_rad"])
    obs, k = [], 0
    for j, nf in enumerate(d["obs_nf"]):
        cheb = (d["obs_cheb_center"][j].copy(), float(d["obs_cheb_radius"][j]))
        obs.append(Polytope._trusted(d["obs_A"][k:k + nf].copy(), d["obs_b"][k:k + nf].copy(),
                                     d["obs_center"][j].copy(), names[j], cheb))
        k += int(nf)
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=1000.0, escape_budget_s=1000.0))
    wall, cpu, iters, n = [], [], [], 0
    for kind in d["event_kind"]:
        if kind == 1:
            pl.reset()
            continue
        s = d["state"][n]
        lo, hi = d["obs_off"][n], d["obs_off"][n + 1]
        vs = VehicleState(float(s[0]), s[1:4].copy(), s[4:7].copy(), s[7:10].copy())
        t0, c0 = time.perf_counter(), time.process_time()
        plan = pl.plan(vs, ref, [obs[j] for j in d["obs_idx"][lo:hi]])
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        iters.append(plan.iterations)
        n += 1
    return {"wall_s": wall[1:], "cpu_s": cpu[1:], "iterations": iters[1:]}  # the first call (setup) left out


def _worker() -> None:
    """One repeat of the tree comparison with the planner of ``--worker TREE``: one JSON line."""
    torch.set_num_threads(1)
    logging.disable(logging.WARNING)
    corridor_rec = run_case(32, 16, "default", 40, 3, "cpu", budget_s=10.0)["records"]
    out = {"corridor M=32 T=16": {"wall_s": [r["wall_s"] for r in corridor_rec],
                                  "cpu_s": [r["cpu_s"] for r in corridor_rec],
                                  "iterations": [r["iterations"] for r in corridor_rec]},
           "paper3 replay": replay_case(REPLAY)}
    import flightstack

    print(json.dumps({"cases": out, "flightstack": str(Path(flightstack.__file__).resolve())}))


def compare_trees(ref: str, repeats: int, out: Path) -> int:
    """This working tree against ``ref`` (module docstring); writes bench_mpc_trees.{json,md}."""
    import subprocess
    import tempfile

    ref_sha = subprocess.run(["git", "rev-parse", ref], cwd=_ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
    t0 = time.perf_counter()
    load_start = list(os.getloadavg())
    samples: dict[str, dict[str, list]] = {}
    runs: dict[str, dict[str, list[np.ndarray]]] = {}  # per tree and case: the step times of each repeat
    cpu_runs: dict[str, dict[str, list[np.ndarray]]] = {}  # the same, process CPU time
    with tempfile.TemporaryDirectory(prefix="bench_mpc_") as tmp:
        wt = Path(tmp) / "ref"
        subprocess.run(["git", "worktree", "add", "--detach", str(wt), ref_sha], cwd=_ROOT, check=True,
                       capture_output=True)
        try:
            trees = {"this tree": str(_ROOT), f"ref {ref_sha[:7]}": str(wt)}
            for r in range(repeats):
                for name in (list(trees) if r % 2 == 0 else list(reversed(trees))):
                    res = subprocess.run([sys.executable, __file__, "--worker", trees[name]], capture_output=True,
                                         text=True, check=True, timeout=1800)
                    doc = json.loads(res.stdout.strip().splitlines()[-1])
                    if not doc["flightstack"].startswith(str(Path(trees[name]).resolve())):
                        raise RuntimeError(f"{name}: the worker imported {doc['flightstack']}, not its tree")
                    rec = doc["cases"]
                    for case, v in rec.items():
                        s = samples.setdefault(name, {}).setdefault(case, {"wall_s": [], "repeat_medians_ms": [],
                                                                           "iterations": None})
                        s["wall_s"] += v["wall_s"]
                        s.setdefault("cpu_s", []).extend(v["cpu_s"])
                        runs.setdefault(name, {}).setdefault(case, []).append(np.asarray(v["wall_s"]))
                        cpu_runs.setdefault(name, {}).setdefault(case, []).append(np.asarray(v["cpu_s"]))
                        s["repeat_medians_ms"].append(1e3 * float(np.median(v["wall_s"])))
                        if s["iterations"] is None:
                            s["iterations"] = v["iterations"]
                        elif s["iterations"] != v["iterations"]:
                            raise RuntimeError(f"{name}, {case}: iterations differ between repeats")
                    print(f"repeat {r + 1}/{repeats} {name}: " + ", ".join(
                        f"{c} {1e3 * np.median(v['wall_s']):.2f} ms" for c, v in rec.items()), flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(wt)], cwd=_ROOT, capture_output=True)
    names = list(samples)
    rows: dict[str, dict] = {}
    for case in samples[names[0]]:
        same = samples[names[0]][case]["iterations"] == samples[names[1]][case]["iterations"]
        rows[case] = {"same_iterations": bool(same)}
        for name in names:
            a = 1e3 * np.asarray(samples[name][case]["wall_s"])
            rm = samples[name][case]["repeat_medians_ms"]
            rows[case][name] = {"n": int(a.size), "median_ms": float(np.median(a)),
                                "cpu_median_ms": float(1e3 * np.median(samples[name][case]["cpu_s"])),
                                "p25_ms": float(np.percentile(a, 25)), "p75_ms": float(np.percentile(a, 75)),
                                "p95_ms": float(np.percentile(a, 95)), "repeat_medians_ms": rm}
        rows[case]["ratio_this_over_ref"] = rows[case][names[0]]["median_ms"] / rows[case][names[1]]["median_ms"]
        # paired: the same call in the same repeat pair (both trees replay the same calls in the same order)
        pair = np.concatenate([a / b for a, b in zip(runs[names[0]][case], runs[names[1]][case], strict=True)])
        rows[case]["paired_ratio_median"] = float(np.median(pair))
        rows[case]["paired_ratio_iqr"] = [float(np.percentile(pair, 25)), float(np.percentile(pair, 75))]
        cp = np.concatenate([a / np.maximum(b, 1e-9) for a, b in zip(cpu_runs[names[0]][case],
                                                                     cpu_runs[names[1]][case], strict=True)])
        rows[case]["paired_cpu_ratio_median"] = float(np.median(cp))
        rows[case]["paired_cpu_ratio_iqr"] = [float(np.percentile(cp, 25)), float(np.percentile(cp, 75))]
    meta = bench_metadata() if bench_metadata else {}
    meta.update({"bench_wall_s": time.perf_counter() - t0, "ref_commit": ref_sha, "repeats": repeats,
                 "loadavg_start": load_start,
                 "torch_threads_in_workers": 1, "loadavg_end": list(os.getloadavg()),
                 "note": "shared 2-core machine: other engineers ran tests at the same time (see loadavg)"})
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_mpc_trees.json").write_text(json.dumps({"metadata": meta, "results": rows}, indent=1))
    lines = [
        "# bench_mpc trees: MPC step time of the proposed planner, this tree vs the base commit",
        "",
        f"- this tree {meta.get('git_commit')} (dirty: {meta.get('git_dirty')}) vs ref {ref_sha}; {repeats} repeats"
        " per tree in fresh processes, alternating; 1 torch / BLAS thread; budget_s 10 (no deadline decides)",
        f"- cpu {meta.get('cpu_model')}, {meta.get('cpu_count')} cores, loadavg start {load_start} end"
        f" {meta['loadavg_end']}: {meta['note']}",
        "- corridor: 40 warm-started steps of the `default` variant at M = 32, T = 16 (after 3 warm-up steps);"
        " paper3 replay: every plan() call of tests/data/replay/paper3.npz in order (the first left out)",
        "- this / ref: ratio of the medians; paired: median (IQR) over the per-call ratios of the same call in the"
        " same repeat pair (robust to the load drifting between repeats); CPU: the same for the process CPU time"
        " of each call (time.process_time: excludes the time the process waited for a core)",
        "",
        "| case | tree | steps | median ms | IQR | p95 | per-repeat medians (min - max) | CPU median ms "
        "| this / ref | paired this / ref | paired CPU this / ref | same iterations |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for case, r in rows.items():
        for name in names:
            x = r[name]
            lines.append(f"| {case} | {name} | {x['n']} | {x['median_ms']:.2f} | {x['p25_ms']:.2f} - "
                         f"{x['p75_ms']:.2f} | {x['p95_ms']:.2f} | {min(x['repeat_medians_ms']):.2f} - "
                         f"{max(x['repeat_medians_ms']):.2f} | {x['cpu_median_ms']:.2f} | "
                         f"{r['ratio_this_over_ref']:.3f} | {r['paired_ratio_median']:.3f} "
                         f"({r['paired_ratio_iqr'][0]:.2f} - {r['paired_ratio_iqr'][1]:.2f}) | "
                         f"{r['paired_cpu_ratio_median']:.3f} "
                         f"({r['paired_cpu_ratio_iqr'][0]:.2f} - {r['paired_cpu_ratio_iqr'][1]:.2f}) | "
                         f"{r['same_iterations']} |")
    lines.append("")
    (out / "bench_mpc_trees.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="M in {4, 32}, T = 16, 12 steps")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per case (default 30, quick 12)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="auto", help="cpu, cuda, all or auto (cpu + cuda when present)")
    ap.add_argument("--variants", default="paper,default,active")
    ap.add_argument("--threads", type=int, default=1, help="torch and BLAS/OpenMP threads (default 1)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    ap.add_argument("--ref", default=None, help="compare this tree with that commit (e.g. fdb4fce)")
    ap.add_argument("--repeats", type=int, default=5, help="tree comparison: worker runs per tree")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        _worker()
        return 0
    if args.ref:
        return compare_trees(args.ref, args.repeats, Path(args.out))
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

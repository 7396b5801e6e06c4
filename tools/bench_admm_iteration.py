"""Cost of one ADMM iteration of the proposed planner, this tree against an older commit, side by side in one run.

The planner inputs (state, reference, obstacles in range) of every MPC tick of one paper-world flight are recorded
once (lockstep, ``compute_scale=0``, so the flight is deterministic), then replayed in order by a fresh worker
process per tree and repeat: this working tree and ``--ref COMMIT`` (checked out with ``git worktree`` into a
temporary folder). Every replayed plan runs exactly ``--iterations`` ADMM iterations (``min_iterations =
max_iterations``, no deadline, no escape), so the per-iteration time (``timings_s["loop"] / iterations``) is
comparable between the trees; the warm starts follow the replayed sequence as in flight. Trees alternate between
repeats to spread machine drift over both. Reports median and IQR per tree and the ratio; JSON with metadata
(tools/_benchmeta.py) and a markdown table in ``--out``.

    python tools/bench_admm_iteration.py                       # ref = 8432634 (before the session-4 speedups)
    python tools/bench_admm_iteration.py --ref HEAD~3 --repeats 5 --out /tmp/x
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _record(seed: int, path: Path, min_obstacles: int) -> int:
    """Fly paper seed ``seed`` (compute_scale 0) and save every tick's planner inputs with at least
    ``min_obstacles`` obstacles in range to ``path`` (npz of plain arrays). Returns the number of ticks."""
    sys.path.insert(0, str(_ROOT))
    import logging

    logging.disable(logging.WARNING)
    from flightstack.planners.registry import make_planner
    from sim.lockstep import fly
    from sim.world import make_scenario

    sc = make_scenario("paper", seed)
    pl = make_planner("scale_admm")
    ticks: list[tuple] = []
    orig = pl.plan

    def plan(state, reference, obstacles):
        ticks.append((state, reference, list(obstacles)))
        return orig(state, reference, obstacles)

    pl.plan = plan
    fly(sc, pl, compute_scale=0.0, warmup=False)
    ref = ticks[0][1]
    rows = []
    for state, _, obs in ticks:
        near = [o for o in obs if np.linalg.norm(np.asarray(o.vertices()).mean(0) - state.pos_enu_m) < 12.0]
        if len(near) >= min_obstacles:
            rows.append((state, obs))
    data: dict[str, np.ndarray] = {
        "ref_t": ref.t_s, "ref_pos": ref.pos_enu_m, "ref_vel": ref.vel_enu_mps, "ref_yaw": ref.yaw_rad,
        "state": np.array([[s.t_s, *s.pos_enu_m, *s.vel_enu_mps, *s.rpy_rad] for s, _ in rows]),
        "n_obs": np.array([len(o) for _, o in rows]),
    }
    flat = [o for _, obs in rows for o in obs]
    data["obs_nf"] = np.array([o.A.shape[0] for o in flat])
    data["obs_A"] = np.concatenate([np.asarray(o.A) for o in flat])
    data["obs_b"] = np.concatenate([np.asarray(o.b) for o in flat])
    data["obs_name"] = np.array([o.name for o in flat])
    np.savez(path, **data)
    return len(rows)


def _worker(tree: str, inputs: str, iterations: int) -> None:
    """Replay the recorded ticks with the planner of ``tree``; print one JSON line of per-iteration times (s)."""
    sys.path.insert(0, tree)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import logging

    import torch

    torch.set_num_threads(1)
    logging.disable(logging.WARNING)
    from flightstack.geometry import Polytope
    from flightstack.planners.base import Reference, VehicleState
    from flightstack.planners.registry import make_planner

    d = np.load(inputs)
    ref = Reference(d["ref_t"], d["ref_pos"], d["ref_vel"], d["ref_yaw"])
    polys, k = [], 0
    for nf, name in zip(d["obs_nf"], d["obs_name"], strict=True):
        polys.append(Polytope(d["obs_A"][k : k + nf], d["obs_b"][k : k + nf], name=str(name)))
        k += int(nf)
    pl = make_planner("scale_admm", budget_s=10.0, max_iterations=iterations, min_iterations=iterations,
                      escape=False)
    per_it, n_it, j = [], [], 0
    for row, n in zip(d["state"], d["n_obs"], strict=True):
        st = VehicleState(float(row[0]), row[1:4], row[4:7], row[7:10])
        plan = pl.plan(st, ref, polys[j : j + int(n)])
        j += int(n)
        if plan.iterations > 0:
            per_it.append(plan.timings_s["loop"] / plan.iterations)
            n_it.append(plan.iterations)
    print(json.dumps({"per_iteration_s": per_it, "iterations": n_it, "torch": torch.__version__}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="8432634", help="commit to compare against (default 8432634)")
    ap.add_argument("--seed", type=int, default=5, help="paper-world seed of the recorded flight")
    ap.add_argument("--min-obstacles", type=int, default=4, help="replay ticks with at least this many near")
    ap.add_argument("--iterations", type=int, default=10, help="ADMM iterations per plan (fixed)")
    ap.add_argument("--repeats", type=int, default=3, help="replays per tree (alternating)")
    ap.add_argument("--out", default=str(_ROOT / "tools" / "results"), help="output folder")
    ap.add_argument("--worker", nargs=2, metavar=("TREE", "INPUTS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        _worker(args.worker[0], args.worker[1], args.iterations)
        return 0
    from _benchmeta import bench_metadata

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ref_sha = subprocess.run(["git", "rev-parse", args.ref], cwd=_ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_admm_it_") as tmp:
        inputs = Path(tmp) / "ticks.npz"
        n_ticks = _record(args.seed, inputs, args.min_obstacles)
        wt = Path(tmp) / "ref"
        subprocess.run(["git", "worktree", "add", "--detach", str(wt), ref_sha], cwd=_ROOT, check=True,
                       capture_output=True)
        try:
            trees = {"this tree": str(_ROOT), f"ref {ref_sha[:7]}": str(wt)}
            samples: dict[str, list[float]] = {k: [] for k in trees}
            iters: dict[str, list[int]] = {k: [] for k in trees}
            for r in range(args.repeats):
                order = list(trees) if r % 2 == 0 else list(reversed(trees))
                for name in order:
                    res = subprocess.run(
                        [sys.executable, __file__, "--iterations", str(args.iterations), "--worker", trees[name],
                         str(inputs)], capture_output=True, text=True, check=True, timeout=1800)
                    rec = json.loads(res.stdout.strip().splitlines()[-1])
                    samples[name] += rec["per_iteration_s"]
                    iters[name] += rec["iterations"]
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(wt)], cwd=_ROOT, capture_output=True)
    rows = {}
    for name, xs in samples.items():
        a = np.asarray(xs) * 1e3
        rows[name] = {"n": int(a.size), "median_ms": float(np.median(a)), "p25_ms": float(np.percentile(a, 25)),
                      "p75_ms": float(np.percentile(a, 75)), "p95_ms": float(np.percentile(a, 95)),
                      "iterations_median": float(np.median(iters[name]))}
    names = list(rows)
    ratio = rows[names[1]]["median_ms"] / rows[names[0]]["median_ms"]
    meta = bench_metadata()
    meta.update({"bench_wall_s": time.perf_counter() - t0, "ref_commit": ref_sha, "seed": args.seed,
                 "ticks": n_ticks, "repeats": args.repeats, "iterations_per_plan": args.iterations,
                 "torch_threads_in_workers": 1})
    doc = {"metadata": meta, "results": rows, "ratio_ref_over_this": ratio}
    (out / "bench_admm_iteration.json").write_text(json.dumps(doc, indent=2))
    lines = [
        "# bench_admm_iteration: one ADMM iteration of the proposed planner, this tree vs an older commit",
        "",
        f"- paper world seed {args.seed}, {n_ticks} recorded ticks with >= {args.min_obstacles} obstacles within"
        f" 12 m, replayed {args.repeats}x per tree (alternating), {args.iterations} iterations per plan, 1 torch"
        " thread per worker",
        f"- commit {meta['git_commit']} (dirty: {meta['git_dirty']}) vs ref {ref_sha}; cpu {meta['cpu_model']},"
        f" {meta['cpu_count']} cores, loadavg {meta['loadavg']}",
        "",
        "| tree | samples | median ms / iteration | IQR | p95 |",
        "|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['n']} | {r['median_ms']:.2f} | {r['p25_ms']:.2f} - {r['p75_ms']:.2f} |"
                     f" {r['p95_ms']:.2f} |")
    lines += ["", f"ratio (ref / this tree, medians): {ratio:.2f}x", ""]
    (out / "bench_admm_iteration.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

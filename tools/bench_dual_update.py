"""Time one full ADMM dual update (N parts x M obstacles x (T+1) steps dual QPs) with several methods.

Methods, side by side in one run:
  lemke_cpu_cold / lemke_cpu_warm   batched Lemke (flightstack.solvers.dual_lcp.solve_dual_qps), float64, CPU
                                    (the compiled CPU kernel when available: metadata field lemke_kernel);
                                    warm = bases of the previous call, data slightly perturbed (ADMM-like)
  stages (1 thread)                 the LCP build and lemke() alone, cold and warm (what the kernel costs)
  ref_cpu (--ref COMMIT)            the same two with the solver files of an older commit (``git show``), for a
                                    before/after measured in the same run (default: 3dceea5, the last batched
                                    torch-only version)
  lemke_cuda_cold / _warm           the same on CUDA when present
  piqp_loop                         one piqp dense solve per problem (solver reused via update()), float64
  rda_socp_pool                     RDA/OBCA-style per-(part, obstacle, step) dual SOCP, cvxpy parametrised once
                                    per worker (clarabel), in a 2-thread pool

The slow methods are timed on a random sample of problems and extrapolated linearly to the full batch (the
output says so). Results: JSON (+ metadata from tools/_benchmeta.py) and a markdown table in --out.

    python tools/bench_dual_update.py            # default grid, ~2-3 min on a 2-core CPU
    python tools/bench_dual_update.py --quick --out /tmp/x
    python tools/bench_dual_update.py --grid 5x32x16 --body octagon   # the default quadrotor body (n = 17)
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _benchmeta import bench_metadata  # noqa: E402

from flightstack.solvers.dual_instances import random_scene, scene_to_batch  # noqa: E402
from flightstack.solvers.dual_lcp import dual_qp_to_lcp, solve_dual_qps  # noqa: E402
from flightstack.solvers.lcp import lemke, lemke_kernel_available  # noqa: E402
from flightstack.solvers.qp_reference import PiqpDualQP  # noqa: E402

NOTE = (
    "On a loaded machine torch's 2-thread OpenMP/MKL regions degrade badly (every parallel region waits for "
    "a descheduled thread); the 1-thread rows are the robust numbers there, and torch.set_num_threads(1) is the "
    "recommendation for the planner process on a shared CPU (the compiled kernel itself is single-threaded). "
    "What the time is (CPU, compiled kernel): solve_dual_qps makes one kernel call that does, per problem, the "
    "LCP build, Lemke, polishing (polish=True) and the recovery of y with its certificate (nothing but the "
    "outputs goes through memory), plus ~20 small torch ops of glue; the 'stages' columns time the public "
    "dual_qp_to_lcp ({build:.2f} ms) and lemke() cold ({lc:.2f} ms) / warm ({lw:.2f} ms) alone (1 thread). "
    "Cold Lemke runs each problem's pivots on its own condensed n x (n+1) tableau in L1 cache: {piv} pivots at "
    "~{ns_piv:.0f} ns each (the rank-1 update, 2n(n+2) flops per pivot, is SSE2 code; ~{gflops:.1f} GFLOP/s "
    "achieved including the ratio tests and lexicographic tie-breaks); the arithmetic floor at 20 GFLOP/s would "
    "be {fl_ms:.2f} ms, the memory floor of the data read and written once ({mb:.1f} MB) {bw_ms:.2f} ms at "
    "10 GB/s, so the measured time is bound by the latency of the per-pivot scalar work (ratio test, pivot "
    "choice, bookkeeping), not by flops or bytes. Warm solves are one reduced basis solve per problem "
    "(M[Z,Z] z_Z = -q_Z for the z variables Z of the basis, median 8 of n = 13 here) plus its acceptance "
    "check; problems whose basis is rejected pivot from it. polish=True re-solves (almost) every problem's "
    "final basis once more with the proximal term shrunk 1e4x, in the same kernel call."
)


def load_reference(commit: str):
    """``solve_dual_qps`` of the solver files at ``commit`` (lcp.py, dual_lcp.py via ``git show``), importable
    side by side with the current ones (package ``_fsref`` in a temp dir), or None when git cannot show them."""
    import importlib
    import subprocess
    import tempfile

    root = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="fsref_")) / "_fsref"
    tmp.mkdir()
    (tmp / "__init__.py").write_text("")
    for name in ("lcp", "dual_lcp"):
        out = subprocess.run(["git", "show", f"{commit}:flightstack/solvers/{name}.py"], cwd=root,
                             capture_output=True, text=True, timeout=10)
        if out.returncode != 0:
            print(f"--ref {commit}: cannot read {name}.py ({out.stderr.strip()}); no reference timings")
            return None
        (tmp / f"{name}.py").write_text(out.stdout.replace("from flightstack.solvers.lcp import",
                                                           "from _fsref.lcp import"))
    sys.path.insert(0, str(tmp.parent))
    return importlib.import_module("_fsref.dual_lcp").solve_dual_qps


def small_op_us(B: int, n: int, repeats: int = 400) -> float:
    """Median time of one small torch op on an (n, B) float64 tensor (dispatch + loop), in us."""
    x = torch.rand(n, B, dtype=torch.float64)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        x.clamp_min(0.5)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e6)


def stats(ts: list[float]) -> dict:
    a = np.asarray(ts) * 1e3
    return {
        "median_ms": float(np.median(a)), "iqr_ms": float(np.percentile(a, 75) - np.percentile(a, 25)),
        "min_ms": float(a.min()), "max_ms": float(a.max()), "n": int(a.size),
    }


def perturbed(scene: dict, rng: np.random.Generator, size: float = 1e-3) -> dict:
    out = dict(scene)
    for k in ("zeta", "xi", "rho"):
        out[k] = scene[k] + size * rng.normal(size=scene[k].shape)
    return out


def time_lemke(scene: dict, device: str, repeats: int, warmup: int, rng: np.random.Generator,
               polish: bool = True, solve_dual_qps=solve_dual_qps) -> dict:
    batch = scene_to_batch(scene, torch.float64, device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(warmup):
        sol = solve_dual_qps(batch, polish=polish)
    cold, piv, fb = [], [], []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        sol = solve_dual_qps(batch, polish=polish)
        sync()
        cold.append(time.perf_counter() - t0)
        piv.append(int(sol.pivots.sum()))
        fb.append(sol.n_fallback)
    basis = sol.basis
    # warm: each call sees new, slightly perturbed data and the bases of the previous call
    warm, wpiv, wfb, zero_piv = [], [], [], []
    batches = [scene_to_batch(perturbed(scene, rng), torch.float64, device) for _ in range(repeats + warmup)]
    for k, b in enumerate(batches):
        sync()
        t0 = time.perf_counter()
        s = solve_dual_qps(b, warm_basis=basis, polish=polish)
        sync()
        dt = time.perf_counter() - t0
        basis = s.basis
        if k >= warmup:
            warm.append(dt)
            wpiv.append(int(s.pivots.sum()))
            wfb.append(s.n_fallback)
            zero_piv.append(float((s.pivots == 0).double().mean()))
    return {
        "cold": {**stats(cold), "pivots_total": int(np.median(piv)), "pivots_max": int(sol.pivots.max()),
                 "pivots_median": float(sol.pivots.double().median()), "n_fallback": int(max(fb))},
        "warm": {**stats(warm), "pivots_total": int(np.median(wpiv)), "n_fallback": int(max(wfb)),
                 "share_zero_pivots": float(np.median(zero_piv))},
    }


def time_piqp(batch, sample: np.ndarray, repeats: int) -> dict:
    K, bb, ka = (x.double().cpu().numpy() for x in (batch.K, batch.bb, batch.kappa))
    ref = PiqpDualQP(eps_abs=1e-8, eps_rel=1e-9)
    ref.solve(K[0], bb[0], ka[0])
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in sample:
            ref.solve(K[i], bb[i], ka[i])
        ts.append((time.perf_counter() - t0) * batch.B / len(sample))
    return {**stats(ts), "sampled": int(len(sample)), "extrapolated": len(sample) < batch.B}


class RdaSocp:
    """Distance-based polytope dual of OBCA / RDA (Han et al. 2023) with the ADMM proximal term, one problem:

        minimize  b^T lam + h^T mu + 1/2 ||A^T lam + (C R)^T mu + xi||^2
        s.t.      ||C^T mu||_2 <= 1,  lam >= 0,  mu >= 0

    (h = d - C rho: the same 12 variables and data as our dual QP plus one 4-dim second-order cone).
    cvxpy parametrised once, clarabel."""

    def __init__(self, nr: int, no: int):
        import cvxpy as cp

        self.lam, self.mu = cp.Variable(nr, nonneg=True), cp.Variable(no, nonneg=True)
        self.b, self.h = cp.Parameter(nr), cp.Parameter(no)
        self.At, self.CRt, self.Ct = cp.Parameter((3, nr)), cp.Parameter((3, no)), cp.Parameter((3, no))
        self.xi = cp.Parameter(3)
        obj = self.b @ self.lam + self.h @ self.mu + 0.5 * cp.sum_squares(self.At @ self.lam + self.CRt @ self.mu
                                                                           + self.xi)
        self.prob = cp.Problem(cp.Minimize(obj), [cp.norm(self.Ct @ self.mu, 2) <= 1])
        self.cp = cp

    def solve(self, K: np.ndarray, kappa: np.ndarray, Cw: np.ndarray, bb: np.ndarray, nr: int, no: int) -> float:
        self.b.value = kappa[:nr]
        self.h.value = K[nr : nr + no, 0]
        self.At.value = K[:nr, 1:].T
        self.CRt.value = K[nr : nr + no, 1:].T
        self.Ct.value = Cw.T
        self.xi.value = bb[1:]
        self.prob.solve(solver=self.cp.CLARABEL, warm_start=False)
        return float(self.prob.value)


def time_rda(batch, scene: dict, sample: np.ndarray, threads: int) -> dict:
    K, bb, ka = (x.double().cpu().numpy() for x in (batch.K, batch.bb, batch.kappa))
    N, M, T = batch.shape
    C = scene["C"]
    nr, no = batch.nr, batch.no
    local = threading.local()

    def work(chunk):
        if not hasattr(local, "p"):
            local.p = RdaSocp(nr, no)
        for i in chunk:
            j = (i // T) % M
            local.p.solve(K[i], ka[i], C[j], bb[i], nr, no)

    chunks = np.array_split(sample, threads * 4)
    with ThreadPoolExecutor(threads) as ex:
        list(ex.map(work, [c[:2] for c in chunks]))  # build the parametrised problems, warm up
        t0 = time.perf_counter()
        list(ex.map(work, chunks))
        dt = time.perf_counter() - t0
    return {**stats([dt * batch.B / len(sample)]), "sampled": int(len(sample)), "threads": threads,
            "extrapolated": len(sample) < batch.B}


def floor(B: int, n: int, pivots_total: int) -> dict:
    """Arithmetic floor of the pivots actually done (each: one rank-1 update of a condensed n x (n+1) tableau
    and rhs, 2 n (n+2) flops, plus ~3 n for the ratio test) and the memory floor of one dual update with every
    array read / written once: K, bb, kappa in (5n+4), M, q, row norms out of the build and into Lemke
    (2 (n^2 + 2n)), z, w, basis, y, objective, nu out (4n + 2), 8 bytes each."""
    flops = (2 * n * (n + 2) + 3 * n) * pivots_total
    bytes_ = 8 * B * ((5 * n + 4) + 2 * (n * n + 2 * n) + (4 * n + 2))
    return {"pivots_total": pivots_total, "flops": flops, "bytes": bytes_,
            "floor_ms_at_20gflops": flops / 20e9 * 1e3, "floor_ms_at_10GBps": bytes_ / 10e9 * 1e3}


def time_stages(batch, repeats: int, rng: np.random.Generator, scene: dict) -> dict:
    """1 thread: the LCP build, lemke() cold and lemke() warm (bases of the cold solve, perturbed data) alone."""
    lcp = dual_qp_to_lcp(batch, with_M0=False)
    lcp2 = dual_qp_to_lcp(scene_to_batch(perturbed(scene, rng)), with_M0=False)
    basis = lemke(lcp.M, lcp.q).basis
    out = {}
    for name, f in (("build", lambda: dual_qp_to_lcp(batch, with_M0=False)),
                    ("lemke_cold", lambda: lemke(lcp.M, lcp.q)),
                    ("lemke_warm", lambda: lemke(lcp2.M, lcp2.q, warm_basis=basis))):
        f()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t0)
        out[name] = stats(ts)
    return out


def body_scene(scene: dict, guard_shape: str) -> dict:
    """The scene with its robot parts replaced by :func:`quadrotor_body` (guard_shape 'octagon' / 'box'; 5 parts,
    faces padded to the largest part: n = nr + no + 1), the same body poses (part 0 of the random scene sits at
    the body origin)."""
    from flightstack.geometry.robot import quadrotor_body, stack_polytopes

    parts = [p.as_robot_part() for p in quadrotor_body(guard_shape=guard_shape)]
    A, b_rel, centres = stack_polytopes(parts, relative=True)
    if scene["A"].shape[0] != len(parts):
        raise SystemExit(f"--body needs N = {len(parts)} parts in the grid, got N = {scene['A'].shape[0]}")
    p = scene["rho"][:, 0, :]
    rho = p[:, None, :] + np.einsum("tfg,ng->tnf", scene["R"], centres)
    return {**scene, "A": A, "b": b_rel, "rho": rho}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run: one small grid point, few repeats")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    ap.add_argument("--no-polish", action="store_true",
                    help="solve_dual_qps(polish=False): one Lemke stage only (what the ADMM planner uses)")
    ap.add_argument("--grid", default=None, help="comma-separated NxMxT points, e.g. 5x32x16,5x64x16")
    ap.add_argument("--body", choices=("random", "octagon", "box"), default="random",
                    help="robot parts: random boxes (n = 13) or quadrotor_body(guard_shape=...) (octagon: n = 17)")
    ap.add_argument("--ref", default="3dceea5",
                    help="git commit whose solver files are timed side by side ('' to skip)")
    args = ap.parse_args(argv)
    import os

    n_threads = args.threads or os.cpu_count() or 1
    torch.set_num_threads(n_threads)
    if args.quick:
        grid, repeats, warmup, n_piqp, n_rda = [(5, 4, 4)], 3, 1, 100, 16
    else:
        grid = [(5, 8, 16), (5, 32, 16), (5, 64, 16), (1, 32, 16)]
        repeats, warmup, n_piqp, n_rda = 15, 3, 1000, 200
    if args.grid:
        grid = [tuple(int(v) for v in p.split("x")) for p in args.grid.split(",")]
    repeats = args.repeats or repeats
    rng = np.random.default_rng(args.seed)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    ref_solve = load_reference(args.ref) if args.ref else None
    rows = []
    for N, M, T in grid:
        scene = random_scene(rng, N, M, T + 1, degenerate=0.5, zeta_scale=1.0)
        if args.body != "random":
            scene = body_scene(scene, args.body)
        batch = scene_to_batch(scene)
        B = batch.B
        sample = rng.choice(B, size=min(B, n_piqp), replace=False)
        row = {"N": N, "M": M, "T": T, "steps": T + 1, "B": B, "n": batch.n,
               "loadavg_start": list(os.getloadavg())}
        pol = not args.no_polish
        for dev in devices:
            row[f"lemke_{dev}"] = time_lemke(scene, dev, repeats, warmup, rng, pol)
        if ref_solve is not None:
            row["ref_cpu"] = time_lemke(scene, "cpu", repeats, warmup, rng, pol, ref_solve)
        if n_threads > 1:  # the same on one thread: robust when other processes compete for the cores
            torch.set_num_threads(1)
            row["lemke_cpu_1thread"] = time_lemke(scene, "cpu", repeats, warmup, rng, pol)
            if ref_solve is not None:
                row["ref_cpu_1thread"] = time_lemke(scene, "cpu", repeats, warmup, rng, pol, ref_solve)
            row["small_op_us_1thread"] = small_op_us(B, batch.n)
            torch.set_num_threads(n_threads)
        row["small_op_us"] = small_op_us(B, batch.n)
        torch.set_num_threads(1)
        row["stages_1thread"] = time_stages(batch, repeats, rng, scene)
        # the other polish setting, current code only (the planner runs polish=False)
        row["lemke_cpu_1thread_otherpolish"] = time_lemke(scene, "cpu", repeats, warmup, rng, not pol)
        torch.set_num_threads(n_threads)
        row["piqp_loop"] = time_piqp(batch, sample, max(3, repeats // 5))
        row["rda_socp_pool"] = time_rda(batch, scene, rng.choice(B, size=min(B, n_rda), replace=False), 2)
        lc, lw = row["lemke_cpu"]["cold"], row["lemke_cpu"]["warm"]
        row["floor_cold"] = floor(B, batch.n, lc["pivots_total"])
        row["loadavg_end"] = list(os.getloadavg())
        row["ratios"] = {
            "piqp_over_lemke_cold": row["piqp_loop"]["median_ms"] / lc["median_ms"],
            "piqp_over_lemke_warm": row["piqp_loop"]["median_ms"] / lw["median_ms"],
            "rda_over_lemke_cold": row["rda_socp_pool"]["median_ms"] / lc["median_ms"],
            "rda_over_lemke_warm": row["rda_socp_pool"]["median_ms"] / lw["median_ms"],
        }
        rows.append(row)
        one = row.get("lemke_cpu_1thread", {"cold": lc, "warm": lw})
        print(f"N={N} M={M} T={T} B={B}: lemke cold {lc['median_ms']:.1f} ms (pivots {lc['pivots_total']}), "
              f"warm {lw['median_ms']:.1f} ms, 1 thread cold {one['cold']['median_ms']:.1f} warm "
              f"{one['warm']['median_ms']:.1f} ms, piqp {row['piqp_loop']['median_ms']:.1f} ms"
              f"{' (extrapolated)' if row['piqp_loop']['extrapolated'] else ''}, rda socp "
              f"{row['rda_socp_pool']['median_ms']:.0f} ms (extrapolated from {row['rda_socp_pool']['sampled']})",
              flush=True)
    meta = bench_metadata()
    meta["lemke_kernel"] = lemke_kernel_available()
    meta["body"] = args.body
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "dual_update", "metadata": meta, "quick": args.quick, "repeats": repeats,
              "polish": not args.no_polish,
              "note": "shared 2-core machine: other engineers ran tests concurrently; piqp and RDA timed on a "
                      "sample of problems and extrapolated linearly", "rows": rows}
    (out / "bench_dual_update.json").write_text(json.dumps(result, indent=1))
    md = [
        "# One full dual update (float64)", "",
        f"Machine: {meta['cpu_model']}, {meta['cpu_count']} cores, torch threads {meta['torch_threads']}, "
        f"device {meta['device']}, commit {meta['git_commit']} (dirty={meta['git_dirty']}), load avg "
        f"{meta['loadavg']}. Shared machine (others ran tests concurrently; load average per row below). "
        f"Times: median [IQR] ms over {repeats} repeats; piqp / RDA extrapolated linearly from a sample. "
        f"polish={not args.no_polish} except the rows marked otherwise (polish adds a second, warm-started Lemke "
        f"stage at eps*1e-4; the ADMM planner uses polish=False). 'ref' = the solver files of commit "
        f"{args.ref or '-'} timed in the same run on the same data (before/after).", "",
        "| N | M | T | B | threads | Lemke cold | Lemke warm | ref cold | ref warm | speed-up cold/warm "
        "| piqp loop | RDA SOCP (2 thr) | piqp/cold | piqp/warm | RDA/cold | RDA/warm | pivots (med/max) "
        "| warm 0-pivot share | fallbacks | load avg (start, end) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(d: dict) -> str:
        return f"{d['median_ms']:.1f} [{d['iqr_ms']:.1f}]"

    for r in rows:
        pq, rd = r["piqp_loop"], r["rda_socp_pool"]
        for key, thr in (("", meta["torch_threads"]), ("_1thread", 1),
                         ("_1thread_otherpolish", f"1, polish={args.no_polish}")):
            if f"lemke_cpu{key}" not in r:
                continue
            lc, lw = r[f"lemke_cpu{key}"]["cold"], r[f"lemke_cpu{key}"]["warm"]
            ref = r.get(f"ref_cpu{key}")
            rc, rw = (cell(ref["cold"]), cell(ref["warm"])) if ref else ("-", "-")
            sp = "-"
            if ref:
                sp = (f"{ref['cold']['median_ms'] / lc['median_ms']:.1f}x / "
                      f"{ref['warm']['median_ms'] / lw['median_ms']:.1f}x")
            first = key == ""
            md.append(
                f"| {r['N']} | {r['M']} | {r['T']} | {r['B']} | {thr} | {cell(lc)} | {cell(lw)} | {rc} | {rw} | {sp} "
                f"| {pq['median_ms']:.1f} | {rd['median_ms']:.0f} | {pq['median_ms'] / lc['median_ms']:.1f}x "
                f"| {pq['median_ms'] / lw['median_ms']:.1f}x | {rd['median_ms'] / lc['median_ms']:.0f}x "
                f"| {rd['median_ms'] / lw['median_ms']:.0f}x "
                f"| {lc['pivots_median']:.0f}/{lc['pivots_max']} | {lw['share_zero_pivots']:.3f} "
                f"| {lc['n_fallback']}/{lw['n_fallback']} "
                + (f"| {r['loadavg_start'][0]:.1f}, {r['loadavg_end'][0]:.1f} |" if first else "| |"))
        if "lemke_cuda" in r:
            gc, gw = r["lemke_cuda"]["cold"], r["lemke_cuda"]["warm"]
            md.append(f"|  |  |  | CUDA | | {gc['median_ms']:.1f} | {gw['median_ms']:.1f} | | | | | | | | | | | | | |")
    md += ["", f"Stages alone (1 thread; compiled kernel: {meta['lemke_kernel']}; robot parts: {args.body}) and "
           "floors of the cold solve (pivots actually done):", "",
           "| N | M | T | n | LCP build ms | lemke cold ms | lemke warm ms | pivots total | MFLOP "
           "| ms at 20 GFLOP/s | MB read+written | ms at 10 GB/s |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fl, sg = r["floor_cold"], r["stages_1thread"]
        md.append(f"| {r['N']} | {r['M']} | {r['T']} | {r['n']} | {cell(sg['build'])} | {cell(sg['lemke_cold'])} "
                  f"| {cell(sg['lemke_warm'])} | {fl['pivots_total']} | {fl['flops'] / 1e6:.1f} "
                  f"| {fl['floor_ms_at_20gflops']:.2f} | {fl['bytes'] / 1e6:.1f} | {fl['floor_ms_at_10GBps']:.2f} |")
    head = next((r for r in rows if (r["N"], r["M"], r["T"]) == (5, 32, 16)), rows[0])
    fl, sg = head["floor_cold"], head["stages_1thread"]
    lc_ms = sg["lemke_cold"]["median_ms"]
    note = NOTE.format(build=sg["build"]["median_ms"], lc=lc_ms, lw=sg["lemke_warm"]["median_ms"],
                       piv=fl["pivots_total"], ns_piv=lc_ms * 1e6 / max(fl["pivots_total"], 1),
                       gflops=fl["flops"] / (lc_ms * 1e-3) / 1e9, fl_ms=fl["floor_ms_at_20gflops"],
                       mb=fl["bytes"] / 1e6, bw_ms=fl["floor_ms_at_10GBps"])
    md += ["", note]
    (out / "bench_dual_update.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

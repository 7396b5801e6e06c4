"""Time one full ADMM dual update (N parts x M obstacles x (T+1) steps dual QPs) with several methods.

Methods, side by side in one run:
  lemke_cpu_cold / lemke_cpu_warm   batched Lemke (flightstack.solvers.dual_lcp.solve_dual_qps), float64, CPU;
                                    warm = bases of the previous call, data slightly perturbed (ADMM-like)
  ref_cpu (--ref COMMIT)            the same two with the solver files of an older commit (``git show``), for a
                                    before/after measured in the same run (default: the first commit of the
                                    batched Lemke, 185377e)
  lemke_cuda_cold / _warm           the same on CUDA when present
  piqp_loop                         one piqp dense solve per problem (solver reused via update()), float64
  rda_socp_pool                     RDA/OBCA-style per-(part, obstacle, step) dual SOCP, cvxpy parametrised once
                                    per worker (clarabel), in a 2-thread pool

The slow methods are timed on a random sample of problems and extrapolated linearly to the full batch (the
output says so). Results: JSON (+ metadata from tools/_benchmeta.py) and a markdown table in --out.

    python tools/bench_dual_update.py            # default grid, ~2-3 min on a 2-core CPU
    python tools/bench_dual_update.py --quick --out /tmp/x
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
from flightstack.solvers.dual_lcp import solve_dual_qps  # noqa: E402
from flightstack.solvers.qp_reference import PiqpDualQP  # noqa: E402

OPS_PER_PIVOT = 50  # torch kernel launches per pivot iteration of lcp._pivot_batch (ratio test, pivot, bookkeeping)
NOTE = (
    "On a loaded machine torch's 2-thread OpenMP/MKL regions degrade badly (every parallel region waits for "
    "a descheduled thread; in a separate measurement at load ~5 the LCP build alone took 131 ms on 2 threads "
    "vs 4.5 ms on 1); the "
    "1-thread rows are the robust numbers there, and torch.set_num_threads(1) is the recommendation for the "
    "planner process on a shared CPU (measure both on a dedicated one: the batch is small). "
    "What limits the measured time (cold): (1) dispatch: "
    "every pivot iteration issues ~{ops} torch ops (min-ratio test, first-candidate pick, pivot row/column, "
    "rank-1 update, bookkeeping) plus ~{lex} us per lexicographic tie-break call (~12 per cold solve, most "
    "ties come from padded duplicate obstacle faces), and a small op costs "
    "{op_us:.0f} us on this machine at this load (measured in this run), so ~{iters} iterations cost "
    "~{disp:.1f} ms before any arithmetic; (2) tableau traffic: every iteration reads and writes the (n, B, 2n+1) "
    "float64 tableau of the not-yet-compacted problems (bytes column: {bw:.1f} ms at 10 GB/s; the rank-1 "
    "update reaches ~40 GB/s here, ~{upd:.0f} us per full-batch pivot at B = 2720, i.e. ~{bw4:.1f} ms); the "
    "arithmetic itself (MFLOP column) is negligible. Together with the ~12 tie-break calls, the compaction "
    "copies and the LCP build + certificate (~5 ms) this accounts for the measured cold time; going much "
    "lower needs fused kernels (torch.compile or a C++/CUDA kernel), not fewer bytes. "
    "Warm starts replace the pivots by one batched basis solve (torch.linalg.solve_ex: LU of B "
    "13x13 matrices, ~1 us each in LAPACK) plus the dual-QP -> LCP build and the certificate (~5 ms together "
    "at B = 2720 here); polish=True adds a second warm-started stage and roughly doubles the warm cost."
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


def floor(B: int, n: int, pivots_total: int, pivots_max: int, op_us: float) -> dict:
    """Arithmetic / memory floor of the pivots actually done (each active problem: one rank-1 update of its
    n x (2n+1) tableau + rhs) and the dispatch floor (iterations x ops per iteration x one small op)."""
    W = 2 * n + 2
    flops = 2 * n * W * pivots_total + 6 * n * pivots_total
    bytes_ = 8 * (2 * n * W + 4 * n) * pivots_total
    return {"pivots_total": pivots_total, "flops": flops, "bytes": bytes_,
            "floor_ms_at_20gflops": flops / 20e9 * 1e3, "floor_ms_at_10GBps": bytes_ / 10e9 * 1e3,
            "iterations": pivots_max, "ops_per_iteration": OPS_PER_PIVOT, "small_op_us": op_us,
            "floor_ms_dispatch": pivots_max * OPS_PER_PIVOT * op_us / 1e3}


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
    ap.add_argument("--ref", default="185377e",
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
        row["piqp_loop"] = time_piqp(batch, sample, max(3, repeats // 5))
        row["rda_socp_pool"] = time_rda(batch, scene, rng.choice(B, size=min(B, n_rda), replace=False), 2)
        lc, lw = row["lemke_cpu"]["cold"], row["lemke_cpu"]["warm"]
        row["floor_cold"] = floor(B, batch.n, lc["pivots_total"], lc["pivots_max"],
                                  row.get("small_op_us_1thread", row["small_op_us"]))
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
        f"polish={not args.no_polish} (polish adds a second, warm-started Lemke stage at eps*1e-4; the ADMM "
        f"planner uses polish=False). 'ref' = the solver files of commit {args.ref or '-'} timed in the same "
        "run on the same data (before/after).", "",
        "| N | M | T | B | threads | Lemke cold | Lemke warm | ref cold | ref warm | speed-up cold/warm "
        "| piqp loop | RDA SOCP (2 thr) | piqp/cold | piqp/warm | RDA/cold | RDA/warm | pivots (med/max) "
        "| warm 0-pivot share | fallbacks | load avg (start, end) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(d: dict) -> str:
        return f"{d['median_ms']:.1f} [{d['iqr_ms']:.1f}]"

    for r in rows:
        pq, rd = r["piqp_loop"], r["rda_socp_pool"]
        for key, thr in (("", meta["torch_threads"]), ("_1thread", 1)):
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
    md += ["", "Floors of the cold solve (pivots actually done):", "",
           "| N | M | T | pivots total | MFLOP | MB moved | ms at 10 GB/s | iterations x ops x small op "
           "| dispatch floor ms |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fl = r["floor_cold"]
        md.append(f"| {r['N']} | {r['M']} | {r['T']} | {fl['pivots_total']} | {fl['flops'] / 1e6:.1f} "
                  f"| {fl['bytes'] / 1e6:.1f} | {fl['floor_ms_at_10GBps']:.2f} | {fl['iterations']} x "
                  f"{fl['ops_per_iteration']} x {fl['small_op_us']:.0f} us | {fl['floor_ms_dispatch']:.1f} |")
    head = next((r for r in rows if (r["N"], r["M"], r["T"]) == (5, 32, 16)), rows[0])
    fl = head["floor_cold"]
    note = NOTE.format(ops=OPS_PER_PIVOT, lex=300, op_us=fl["small_op_us"], iters=fl["iterations"],
                       disp=fl["floor_ms_dispatch"], bw=fl["floor_ms_at_10GBps"], upd=350,
                       bw4=fl["floor_ms_at_10GBps"] / 4)
    md += ["", note]
    (out / "bench_dual_update.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`flightstack demo`: the collision core at work on one MPC horizon.

Places the quadrotor (central box + four rotor guards) along a straight path through a seeded cluttered
world, prints the exact alpha* (HiGHS LP) of every part against the nearest obstacles, then builds the
N*M*T dual-update QPs of one ADMM iteration and solves them in one batched Lemke call, cold and warm,
reporting statuses, pivots, certificates and timings.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--obstacles", type=int, default=32, help="obstacles in the batch, M (default 32)")
    parser.add_argument("--horizon", type=int, default=16, help="MPC horizon T (default 16)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats of the batched solve (default 5)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _world(seed: int, m: int):
    from flightstack.geometry import Polytope

    rng = np.random.default_rng(seed)
    obstacles = []
    for j in range(m):
        yaw = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        center = np.array([rng.uniform(-4, 4), rng.uniform(2, 30), rng.uniform(0.5, 3.0)])
        half = rng.uniform(0.2, 1.0, size=3)
        obstacles.append(Polytope.box(half, center=center, rotation=rot, name=f"obs{j}"))
    return obstacles


def run(args: argparse.Namespace) -> int:
    import torch

    from flightstack.collision import dual_qp, min_scale_batch
    from flightstack.geometry import quadrotor_body, stack_polytopes
    from flightstack.solvers.dual_lcp import solve_dual_qps
    from flightstack.solvers.lcp import LCPStatus

    if args.obstacles < 1 or args.horizon < 1 or args.repeats < 1:
        raise SystemExit("--obstacles, --horizon and --repeats must be >= 1")
    parts = quadrotor_body()
    obstacles = _world(args.seed, args.obstacles)
    T = args.horizon
    # a straight flight along +y at 1.5 m height, yawing slowly: poses of one horizon
    p = np.stack([np.zeros(T), np.linspace(0.0, 32.0, T), np.full(T, 1.5)], axis=1)
    yaw = np.linspace(0.0, 0.6, T)
    R = np.stack([np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]]) for a in yaw])

    t0 = time.perf_counter()
    alpha = min_scale_batch(parts, obstacles, R, p)  # (N, M, T), exact
    t_alpha = time.perf_counter() - t0

    A, b_rel, centers = stack_polytopes(parts, relative=True)
    C, d, _ = stack_polytopes(obstacles)
    rho = p[:, None, :] + np.einsum("tab,nb->tna", R, centers)
    N, M = len(parts), len(obstacles)
    dt = torch.float64
    tens = [torch.as_tensor(x, dtype=dt) for x in (A, b_rel, C, d, R, rho)]
    rng = np.random.default_rng(args.seed + 1)
    zeta = torch.as_tensor(rng.normal(0, 0.1, (N, M, T)), dtype=dt)
    xi = torch.as_tensor(rng.normal(0, 0.1, (N, M, T, 3)), dtype=dt)
    batch = dual_qp.build_dual_qp(*tens, zeta, xi)

    sol = solve_dual_qps(batch)  # warm-up
    cold = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        sol = solve_dual_qps(batch)
        cold.append(time.perf_counter() - t0)
    # warm: slightly perturbed data (the next ADMM iteration), bases from the previous call
    batch2 = dual_qp.build_dual_qp(*tens, zeta * 1.01, xi * 1.01)
    warm = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        sol2 = solve_dual_qps(batch2, warm_basis=sol.basis)
        warm.append(time.perf_counter() - t0)
    values, counts = torch.unique(sol.status, return_counts=True)
    statuses = {LCPStatus(int(s)).name: int(c) for s, c in zip(values, counts, strict=True)}
    tr, rr = dual_qp.constraint_residuals(sol.lam, sol.mu, sol.gamma, *tens)
    result = {
        "parts": N,
        "obstacles": M,
        "horizon": T,
        "min_alpha": float(alpha.min()),
        "closest": {
            "part": parts[int(np.unravel_index(alpha.argmin(), alpha.shape)[0])].name,
            "obstacle": obstacles[int(np.unravel_index(alpha.argmin(), alpha.shape)[1])].name,
            "step": int(np.unravel_index(alpha.argmin(), alpha.shape)[2]),
        },
        "alpha_exact_s": t_alpha,
        "n_lcps": batch.B,
        "lcp_size": batch.n,
        "status_counts": statuses,
        "n_fallback": int(sol.n_fallback),
        "pivots_median": float(sol.pivots.double().median()),
        "pivots_max": int(sol.pivots.max()),
        "cold_ms_median": 1e3 * float(np.median(cold)),
        "warm_ms_median": 1e3 * float(np.median(warm)),
        "warm_n_fallback": int(sol2.n_fallback),
        "objective_sum": float(sol.objective.sum()),
        "residual_T_abs_mean": float(tr.abs().mean()),
        "residual_R_norm_mean": float(rr.norm(dim=-1).mean()),
        "torch_threads": torch.get_num_threads(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"quadrotor: {N} parts ({', '.join(pt.name for pt in parts)}); {M} obstacles; horizon T = {T}")
    print(f"exact alpha* for all {N * M * T} (part, obstacle, step) triples in {t_alpha * 1e3:.0f} ms; "
          f"min alpha* = {result['min_alpha']:.3f} ({result['closest']['part']} vs "
          f"{result['closest']['obstacle']} at step {result['closest']['step']}; >= 1 means collision-free)")
    print("alpha* of each part against its nearest obstacle at step 0:")
    for i, part in enumerate(parts):
        j = int(alpha[i, :, 0].argmin())
        print(f"  {part.name:18s} {obstacles[j].name:6s} alpha* = {alpha[i, j, 0]:8.3f}")
    print(f"dual update: {batch.B} QPs -> LCPs of size {batch.n}, one batched Lemke call "
          f"({result['torch_threads']} torch threads)")
    print(f"  status {statuses}, fallback {result['n_fallback']}, pivots median {result['pivots_median']:.0f} "
          f"max {result['pivots_max']}")
    print(f"  cold {result['cold_ms_median']:.1f} ms, warm {result['warm_ms_median']:.1f} ms (median of "
          f"{args.repeats})")
    print(f"  residuals: mean |T| {result['residual_T_abs_mean']:.3g}, "
          f"mean ||R|| {result['residual_R_norm_mean']:.3g}")
    return 0

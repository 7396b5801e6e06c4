"""Figures of a `flightstack bench paper` run folder (matplotlib, Agg), and the dual-update timing grid.

    python tools/plot_bench.py RUN_DIR                   # fig2_trajectories.png, fig4a_compute_vs_obstacles.png
    python tools/plot_bench.py RUN_DIR --dual-grid       # also time the dual update over (M, T): fig4bc_*.png

- Fig. 2: top view (x over y) of one case (the first seed flown by every method, with saved trajectories):
  obstacle footprints, reference, flown path, collision point.
- Fig. 4a: compute time per control loop vs the number of obstacles in range (median and p95 per count).
- Fig. 4b/c: one full dual update, RDA (N*M dual SOCPs over T steps, clarabel on cached data in a thread pool, as
  :class:`flightstack.planners.rda.RDAPlanner`) vs ours (N*M*T dual QPs -> one batched Lemke call,
  :func:`flightstack.solvers.dual_lcp.solve_dual_qps`, cold and warm-started), for M obstacles nearest to a point
  of the paper world's dense half and horizon T; median of ``repeats`` timed calls after a warm-up, written to
  ``dual_update_grid.json`` with machine metadata.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NAMES = {"obca": "OBCA", "rda": "RDA", "proposed": "Proposed"}
COLORS = {"obca": "tab:orange", "rda": "tab:green", "proposed": "tab:blue"}


def _records(run: Path) -> list[dict]:
    from sim.bench import load_results

    return [r for r in load_results(run) if r.get("outcome") != "error"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(run: Path, recs: list[dict], seed: int | None = None) -> Path | None:
    """Paper Fig. 2: one case flown by each method (top view)."""
    from scipy.spatial import ConvexHull

    from sim.flight_io import load_trajectory
    from sim.world import make_scenario

    methods = [m for m in ("obca", "rda", "proposed") if any(r["method"] == m for r in recs)]
    by = {(r["method"], int(r["seed"])): r for r in recs}
    seeds = sorted({int(r["seed"]) for r in recs})
    cand = [s for s in seeds if all((m, s) in by and by[(m, s)].get("saved") for m in methods)]
    if seed is None:
        if not cand:
            return None
        seed = cand[0]
    scen = by[(methods[0], seed)].get("scenario", "paper")
    sc = make_scenario(scen, seed)
    plt = _plt()
    fig, axes = plt.subplots(len(methods), 1, figsize=(11, 2.6 * len(methods)), sharex=True, squeeze=False)
    for ax, m in zip(axes[:, 0], methods, strict=True):
        for ob in sc.obstacles:
            V = ob.vertices()[:, :2]
            h = V[ConvexHull(V).vertices]
            ax.fill(h[:, 1], h[:, 0], color="0.6" if ob.vertices()[:, 2].min() < 0.05 else "0.8", ec="0.3", lw=0.5)
        ax.plot(sc.reference.pos_enu_m[:, 1], sc.reference.pos_enu_m[:, 0], "k--", lw=1, label="reference")
        r = by[(m, seed)]
        try:
            d = Path(r["saved"])
            if not d.exists():  # a run folder moved or read from elsewhere: the standard layout under it
                d = run / "trials" / m / f"seed_{seed}"
            tr = load_trajectory(d)
            P = tr["pos_enu"]
            ax.plot(P[:, 1], P[:, 0], color=COLORS.get(m), lw=1.6, label=f"{NAMES.get(m, m)} flown")
        except (OSError, KeyError, ValueError) as exc:
            ax.text(0.5, 0.5, f"trajectory unavailable: {exc}", transform=ax.transAxes)
        ev = r.get("collision_event")
        if ev:
            ax.plot(ev["pos_enu_m"][1], ev["pos_enu_m"][0], "rx", ms=10, mew=2, label="collision")
        ax.plot(sc.goal_enu_m[1], sc.goal_enu_m[0], "k*", ms=10)
        ax.set_ylabel("x east [m]")
        ax.set_title(f"{NAMES.get(m, m)}: {r['outcome']}" + (f" in {r['nav_time_s']:.1f} s" if r.get("nav_time_s")
                                                            else ""), fontsize=10)
        ax.set_aspect("equal")
        ax.set_ylim(sc.bounds_enu_m[0, 0], sc.bounds_enu_m[1, 0])
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("y north [m]")
    fig.suptitle(f"{scen} world, seed {seed} (dark: floor-to-ceiling columns, light: floating obstacles)")
    fig.tight_layout()
    out = run / "fig2_trajectories.png"
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def plot_compute_vs_obstacles(run: Path, recs: list[dict]) -> Path | None:
    """Paper Fig. 4a: compute time per control loop vs obstacles in range."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    any_data = False
    for m in ("obca", "rda", "proposed"):
        st = [t for r in recs if r["method"] == m for t in r.get("solve_times_s", [])]
        no = [k for r in recs if r["method"] == m for k in r.get("plan_n_obstacles", [])]
        if not st or len(st) != len(no):
            continue
        st_a, no_a = np.asarray(st), np.asarray(no)
        ks = np.unique(no_a)
        med = [np.median(st_a[no_a == k]) for k in ks]
        p95 = [np.percentile(st_a[no_a == k], 95) for k in ks]
        ax.plot(ks, med, "o-", color=COLORS[m], label=f"{NAMES[m]} median")
        ax.plot(ks, p95, "v:", color=COLORS[m], alpha=0.7, label=f"{NAMES[m]} p95")
        any_data = True
    if not any_data:
        plt.close(fig)
        return None
    ax.axhline(0.1, color="r", lw=0.8, ls="--", label="control period 0.1 s")
    ax.set_yscale("log")
    ax.set_xlabel("obstacles in the sensing box")
    ax.set_ylabel("compute time per control loop [s]")
    ax.set_title("compute time per control loop (T = 16, measured wall clock)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    out = run / "fig4a_compute_vs_obstacles.png"
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


# ---------------------------------------------------------------------------------------------- dual grid
def dual_update_grid(M_list=(1, 2, 4, 8, 16), T_list=(4, 8, 12, 16), repeats: int = 3, threads: int = 0,
                     seed: int = 0, torch_threads: int = 1) -> dict:
    """Time one full dual update for RDA and ours over (M, T); see the module docstring.

    ``threads``: RDA's pool size (0: all cores); ``torch_threads``: torch intra-op threads for ours (1 by default:
    on a loaded 2-core machine 2 OpenMP threads made the batched Lemke 10x slower, measured).
    """
    import torch

    torch.set_num_threads(int(torch_threads))

    from flightstack.collision.dual_qp import build_dual_qp
    from flightstack.planners.obstacle_select import select_obstacles
    from flightstack.planners.rda import RDAPlanner, _Iterate
    from flightstack.planners.safety import ObstaclePack, PartsPack
    from flightstack.solvers.dual_lcp import solve_dual_qps
    from sim.world import make_scenario

    sc = make_scenario("paper", seed)
    k0 = int(np.argmin(np.abs(sc.reference.pos_enu_m[:, 1] - 48.0)))  # a point of the dense half
    t0 = float(sc.reference.t_s[k0])
    out = {"M": list(M_list), "T": list(T_list), "rda_s": [], "proposed_cold_s": [], "proposed_warm_s": [],
           "n_problems_rda": [], "n_problems_proposed": []}
    for M in M_list:
        row_r, row_c, row_w, nr_, np_ = [], [], [], [], []
        for T in T_list:
            win = sc.reference.window(t0, 0.1, T + 1)
            states = win.copy()
            sel = select_obstacles(sc.obstacles, win[0, :3], (1e3, 1e3, 1e3), M)
            obs = [sc.obstacles[j] for j in sel.indices]
            Mi = len(obs)
            # RDA dual update
            pl = RDAPlanner({"horizon": T, "threads": threads})
            F = max([8] + [o.n_faces for o in obs])
            A = np.stack([np.concatenate([o.A, np.repeat(o.A[-1:], F - o.n_faces, 0)]) for o in obs])
            b = np.stack([np.concatenate([o.b, np.repeat(o.b[-1:], F - o.n_faces)]) for o in obs])
            N = len(pl.parts)
            it = _Iterate(states=states, inputs=np.tile(pl.u_hover, (T, 1)), lam=np.zeros((N, Mi, T, F)),
                          mu=np.zeros((N, Mi, T, pl.nr)), zeta=np.zeros((N, Mi, T)), xi=np.zeros((N, Mi, T, 3)),
                          z=np.zeros((N, Mi, T)))
            pl.dual_update(it, A, b)  # compile the SOCPs (per thread), warm up
            ts = []
            for _ in range(repeats):
                a0 = time.perf_counter()
                pl.dual_update(it, A, b)
                ts.append(time.perf_counter() - a0)
            pl.close()
            row_r.append(float(np.median(ts)))
            nr_.append(N * Mi)
            # ours: build_dual_qp + one batched Lemke call
            pp = PartsPack.from_parts(pl.parts)
            op = ObstaclePack.from_obstacles(obs, 6)
            tk = {"dtype": torch.float64}
            st = torch.as_tensor(states[1:], **tk)
            R = pl.model.rotation(st)
            rho = pl.model.part_centers(st, torch.as_tensor(pp.centers, **tk))
            zeta = torch.zeros((N, Mi, T), **tk) + 0.1
            xi = torch.zeros((N, Mi, T, 3), **tk)
            args = (torch.as_tensor(pp.A, **tk), torch.as_tensor(pp.b, **tk), torch.as_tensor(op.C, **tk),
                    torch.as_tensor(op.d, **tk), R, rho, zeta, xi)
            sol = solve_dual_qps(build_dual_qp(*args))  # warm-up
            tc, tw = [], []
            for _ in range(repeats):
                a0 = time.perf_counter()
                sol = solve_dual_qps(build_dual_qp(*args))
                tc.append(time.perf_counter() - a0)
                a0 = time.perf_counter()
                solve_dual_qps(build_dual_qp(*args), warm_basis=sol.basis)
                tw.append(time.perf_counter() - a0)
            row_c.append(float(np.median(tc)))
            row_w.append(float(np.median(tw)))
            np_.append(N * Mi * T)
        out["rda_s"].append(row_r)
        out["proposed_cold_s"].append(row_c)
        out["proposed_warm_s"].append(row_w)
        out["n_problems_rda"].append(nr_)
        out["n_problems_proposed"].append(np_)
    out["repeats"] = repeats
    out["torch_threads"] = torch.get_num_threads()
    out["rda_threads"] = threads or None
    out["note"] = ("one full dual update at the reference states near y = 48 m of the paper world (seed "
                   f"{seed}); RDA: N*M SOCPs over T steps (clarabel on cached data, thread pool); proposed: "
                   "N*M*T dual QPs, one batched float64 Lemke call on the CPU (cold; warm = from the previous "
                   "call's bases)")
    return out


def plot_dual_grid(run: Path, grid: dict) -> Path:
    plt = _plt()
    from matplotlib.colors import LogNorm

    data = [("rda_s", "RDA dual update (SOCPs, CPU threads)"), ("proposed_cold_s", "ours: batched Lemke (cold)"),
            ("proposed_warm_s", "ours: batched Lemke (warm)")]
    allv = np.concatenate([np.ravel(grid[k]) for k, _ in data])
    norm = LogNorm(vmin=max(float(allv.min()), 1e-5), vmax=float(allv.max()))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (k, title) in zip(axes, data, strict=True):
        a = np.asarray(grid[k])
        im = ax.imshow(a, origin="lower", norm=norm, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(grid["T"])), [str(t) for t in grid["T"]])
        ax.set_yticks(range(len(grid["M"])), [str(m) for m in grid["M"]])
        ax.set_xlabel("horizon T")
        if k == data[0][0]:
            ax.set_ylabel("obstacles M")
        ax.set_title(title, fontsize=9)
        for i in range(a.shape[0]):
            for j in range(a.shape[1]):
                ax.text(j, i, f"{1e3 * a[i, j]:.0f}" if a[i, j] >= 1e-3 else f"{1e3 * a[i, j]:.2f}", ha="center",
                        va="center", color="w", fontsize=7)
    fig.colorbar(im, ax=axes, label="time per dual update [s] (cell text: ms)")
    fig.suptitle("dual-update time (Fig. 4b/c), CPU only (this machine has no GPU)", fontsize=10)
    out = run / "fig4bc_dual_update.png"
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def make_plots(run: str | Path, dual_grid: bool = False) -> list[Path]:
    """All figures of a run folder; the dual grid is re-plotted from ``dual_update_grid.json`` when present."""
    run = Path(run)
    recs = _records(run)
    outs = [plot_trajectories(run, recs), plot_compute_vs_obstacles(run, recs)]
    gpath = run / "dual_update_grid.json"
    if dual_grid:
        from sim.bench_metadata import bench_metadata

        grid = dual_update_grid()
        grid["machine"] = bench_metadata(("cvxpy", "clarabel"))
        gpath.write_text(json.dumps(grid, indent=2))
    if gpath.exists():
        outs.append(plot_dual_grid(run, json.loads(gpath.read_text())))
    return [o for o in outs if o is not None]

"""Figures of a ``flightstack bench paper`` run folder (the plotting lives in :mod:`sim.bench_plots`).

    python tools/plot_bench.py RUN_DIR                   # fig2_trajectories.png, fig4a_compute_vs_obstacles.png
    python tools/plot_bench.py RUN_DIR --dual-grid       # also time the dual update over (M, T): fig4bc_*.png
"""

from __future__ import annotations

import argparse
import sys

from sim.bench_plots import make_plots


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run folder of `flightstack bench paper`")
    ap.add_argument("--dual-grid", action="store_true", help="time the dual update over (M, T) first")
    args = ap.parse_args(argv)
    for f in make_plots(args.run, args.dual_grid):
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

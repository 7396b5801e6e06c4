"""`flightstack bench paper`: the paper's benchmark (Table I, Figs. 2 and 4) in the lockstep simulation.

Example::

    flightstack bench paper --trials 100 --methods proposed,obca,rda --compute-scale 1 --out runs/paper \\
        [--workers W] [--resume] [--save-trajectories] [--cpu-hog N] [--planner-option rda.penalties=paper] \\
        [--ray ADDRESS [--threads-per-trial T]]

Seeds ``--first-seed .. --first-seed + trials - 1``, the same for every method. Per-trial JSON lines are appended
to ``OUT/results.jsonl`` as trials finish (``--resume`` skips the (seed, method) pairs already there), then
``summary.json``, ``table.md`` and the plots (:mod:`sim.bench_plots`) are written. Exit code 0 when every trial
ran (whatever its outcome), 1 when some trial errored, 2 on invalid arguments. ``--ray ADDRESS`` runs the trials as
Ray tasks (:mod:`sim.bench_ray`; ``local`` starts a Ray instance on 127.0.0.1 for the run): same records, same
``--resume``; needs ``pip install 'flightstack[ray]'``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_TRIAL_ERRORS, EXIT_USAGE = 0, 1, 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    p = sub.add_parser("paper", help="the paper's 100-trial comparison of proposed, OBCA and RDA",
                       description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=100, help="number of seeds (default 100)")
    p.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--methods", default="proposed,obca,rda", help="comma-separated: proposed, obca, rda")
    p.add_argument("--compute-scale", type=float, default=1.0, metavar="K",
                   help="multiply measured compute times by K (emulate a slower onboard computer; default 1)")
    p.add_argument("--out", required=False, default=None, metavar="DIR", help="run folder")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel trial processes (default: one per CPU core, each with one torch/RDA thread; "
                        "parallel workers share the machine and inflate the measured latency)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the trials as Ray tasks: 'local' (a Ray instance on 127.0.0.1 for this run, dashboard "
                        "off; --workers W sets its CPUs to W x --threads-per-trial), 'auto' or HOST:PORT of a running "
                        "cluster (needs the extra: pip install 'flightstack[ray]')")
    p.add_argument("--threads-per-trial", type=int, default=None, metavar="T",
                   help="with --ray: CPUs per Ray task (num_cpus) and the trial's torch/RDA threads (default 1)")
    p.add_argument("--resume", action="store_true", help="continue a run in DIR (skip finished trials)")
    p.add_argument("--save-trajectories", action="store_true",
                   help="save each flight (flight.json, trajectory.npz, world.json) under DIR/trials/")
    p.add_argument("--scenario", default="paper", help="world (default: paper; e.g. wall for quick checks)")
    p.add_argument("--max-time", type=float, default=None, metavar="S",
                   help="simulated-time limit per trial (default: the scenario's)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--plots-only", action="store_true", help="only (re)write summary, table and figures of DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--cpu-hog", type=int, default=0, metavar="N",
                   help="N real busy processes spin on N cores for the whole run (CPU contention; default 0)")
    p.add_argument("--note", default="", help="free text stored in summary.json and table.md")
    p.add_argument("--planner-option", action="append", default=[], metavar="METHOD.KEY=VALUE",
                   help="a planner option for one method (VALUE parsed as JSON, else a string), e.g. "
                   "rda.penalties=paper or obca.supervision=bare; repeatable; stored in run.json")


def _error(msg: str) -> int:
    sys.stderr.write(f"flightstack bench: error: {msg}\n")
    return EXIT_USAGE


def _method_options(items: list[str], methods: list[str]) -> dict[str, dict[str, Any]]:
    """``METHOD.KEY=VALUE`` items as per-method planner options; each is checked by building the method's planner
    (a bad key or value fails here, naming it, not in a worker)."""
    from flightstack.commands.fly import _parse_options
    from sim.bench import METHODS

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        method, dot, rest = item.partition(".")
        if not dot or method not in METHODS:
            raise ValueError(f"--planner-option: {item!r}, expected METHOD.KEY=VALUE with METHOD one of "
                             f"{sorted(METHODS)}")
        if method not in methods:
            raise ValueError(f"--planner-option: {item!r} is for {method!r}, which is not in --methods {methods}")
        out.setdefault(method, {}).update(_parse_options([rest]))
    from flightstack.planners.registry import make_planner

    for method, opts in out.items():
        try:
            planner = make_planner(METHODS[method], **opts)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"--planner-option for {method!r}: {exc}") from exc
        close = getattr(planner, "close", None)
        if callable(close):
            close()
    return out


def _ray_runner(args: argparse.Namespace) -> Any:
    """The :class:`sim.bench_ray.RayRunner` for ``--ray`` (None without it; BenchError on a bad combination or a
    missing Ray)."""
    from sim.bench import BenchError

    if args.ray is None:
        if args.threads_per_trial is not None:
            raise BenchError(f"--threads-per-trial: {args.threads_per_trial} is for --ray only (the local pool gives "
                             "each of its W workers cores // W threads)")
        return None
    from sim.bench_ray import LOCAL, RayRunner

    if args.workers is not None and args.ray != LOCAL:
        raise BenchError(f"--workers: {args.workers} is not used with --ray {args.ray} (the cluster's CPUs and "
                         "--threads-per-trial decide how many trials run at once)")
    threads = args.threads_per_trial if args.threads_per_trial is not None else 1
    cpus = args.workers * threads if args.workers is not None else None
    return RayRunner(args.ray, threads_per_trial=threads, num_cpus=cpus)


def _plot(out: Path) -> None:
    from sim.bench_plots import make_plots

    for f in make_plots(out):
        print(f"wrote {f}")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "bench", None) != "paper":
        return _error("expected a benchmark name: paper")
    from sim.bench import METHODS, BenchError, run_benchmark, write_outputs

    if args.out is None:
        return _error("--out: a run folder is required")
    out = Path(args.out)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        return _error(f"--methods: unknown {bad or methods!r}; expected some of {sorted(METHODS)}")
    if args.plots_only:
        if not (out / "results.jsonl").exists():
            return _error(f"--plots-only: {out / 'results.jsonl'} does not exist")
        summary = write_outputs(out, methods, args.note)
        if not args.no_plots:
            _plot(out)
        print((out / "table.md").read_text())
        return EXIT_OK
    if args.trials < 1:
        return _error(f"--trials: {args.trials}, expected >= 1")
    if args.first_seed < 0:
        return _error(f"--first-seed: {args.first_seed}, expected >= 0")
    ncpu = os.cpu_count() or 1
    workers = args.workers if args.workers is not None else ncpu
    if workers < 1:
        return _error(f"--workers: {workers}, expected >= 1")
    try:
        runner = _ray_runner(args)
        options = _method_options(args.planner_option, methods)
    except (BenchError, ValueError) as exc:
        return _error(str(exc))
    seeds = range(args.first_seed, args.first_seed + args.trials)
    where = (f"Ray at {args.ray}, {runner.threads_per_trial} CPU(s) per trial" if runner else
             f"{workers} worker(s) on {ncpu} cores (latency is measured: one trial per worker process, one trial "
             "per core by default)")
    sys.stderr.write(f"flightstack bench paper: {len(methods)} methods x {args.trials} seeds, compute_scale "
                     f"{args.compute_scale:g}, {where}\n")
    try:
        recs = run_benchmark(out, methods=methods, seeds=seeds, scenario=args.scenario,
                             compute_scale=args.compute_scale, max_time_s=args.max_time, workers=workers,
                             resume=args.resume, save_trajectories=args.save_trajectories,
                             progress=not args.no_progress, cpu_hog=args.cpu_hog, planner_options=options,
                             runner=runner)
    except BenchError as exc:
        return _error(str(exc))
    summary = write_outputs(out, methods, args.note)
    if not args.no_plots:
        try:
            _plot(out)
        except Exception as exc:  # figures must not lose a finished run
            sys.stderr.write(f"flightstack bench: plotting failed: {type(exc).__name__}: {exc}\n")
    print((out / "table.md").read_text())
    n_err = sum(r.get("outcome") == "error" for r in recs)
    del summary
    return EXIT_TRIAL_ERRORS if n_err else EXIT_OK

"""The paper's benchmark (section V, Table I): many seeded trials per method in the lockstep loop, resumable.

One trial = one method flying ``make_scenario(scenario, seed)`` (the seeded paper world with its own random
reference) through :func:`sim.lockstep.fly` with measured compute latency times ``compute_scale``; the same seeds
for every method. Success = the goal reached within the time limit with no collision (the exact scale test at
plant rate, inside ``fly``; the judge: :mod:`sim.judge`).

Run folder layout (``out_dir``):

- ``results.jsonl``: one JSON line per finished trial (appended and flushed as each finishes, so a crash at trial 70
  keeps 1..69); ``resume=True`` skips the (seed, method) pairs already there (errored trials are retried).
- ``run.json``: the run's configuration (methods, seeds, compute_scale, workers, planner options).
- ``summary.json``: per-method summary (:func:`summarize`) + machine metadata (:mod:`sim.bench_metadata`).
- ``table.md``: the paper's Table I layout.
- ``trials/<method>/seed_<seed>/``: ``FlightResult.save`` per trial with ``save_trajectories``.

Workers: trials run in ``workers`` processes (each keeps its planners between trials, so OBCA's NLPs are built
once per process, before its first flight, untimed). Parallel trials share the CPU: on a small machine they inflate
the measured latency (a warning says so); each worker then uses one torch thread and one RDA thread.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Protocol

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "METHODS",
    "BenchError",
    "TrialRunner",
    "load_results",
    "run_benchmark",
    "run_trial",
    "summarize",
    "table_markdown",
    "write_outputs",
]

#: Method name -> planner registry name.
METHODS: dict[str, str] = {"proposed": "scale_admm", "obca": "obca", "rda": "rda"}
RESULTS_FILE = "results.jsonl"


class BenchError(ValueError):
    """Invalid benchmark arguments (the message names the argument, the value and what was expected)."""


# ------------------------------------------------------------------------------------------ one trial
_PLANNERS: dict[tuple[str, str], Any] = {}  # per process: (method, options json) -> planner


def _planner(method: str, options: dict[str, Any], threads_per_trial: int | None) -> Any:
    key = (method, json.dumps(options, sort_keys=True))
    if key in _PLANNERS:
        return _PLANNERS[key]
    from flightstack.planners.registry import make_planner

    opts = dict(options)
    if method == "rda" and threads_per_trial is not None:
        opts.setdefault("threads", int(threads_per_trial))
    planner = make_planner(METHODS.get(method, method), **opts)
    prep = getattr(planner, "prepare", None)
    if callable(prep):  # OBCA: build the NLPs for 0..K obstacles before the first flight (not charged)
        t0 = time.perf_counter()
        prep()
        logger.info("bench: %s prepared in %.1f s", method, time.perf_counter() - t0)
    _PLANNERS[key] = planner
    return planner


def _stats(x: Sequence[float]) -> dict[str, float | int | None]:
    a = np.asarray(list(x), dtype=float)
    if a.size == 0:
        return {"n": 0, "median_s": None, "p95_s": None, "max_s": None, "mean_s": None}
    return {"n": int(a.size), "median_s": float(np.median(a)), "p95_s": float(np.percentile(a, 95)),
            "max_s": float(a.max()), "mean_s": float(a.mean())}


def run_trial(
    method: str,
    seed: int,
    *,
    scenario: str = "paper",
    compute_scale: float = 1.0,
    max_time_s: float | None = None,
    planner_options: dict[str, Any] | None = None,
    save_dir: str | None = None,
    threads_per_trial: int | None = None,
) -> dict[str, Any]:
    """Fly one trial and return its JSON record (never raises: an exception becomes ``outcome = "error"``)."""
    t0 = time.perf_counter()
    rec: dict[str, Any] = {"schema": "flightstack.bench_trial/1", "seed": int(seed), "method": method,
                           "scenario": scenario, "compute_scale": float(compute_scale)}
    try:
        if threads_per_trial is not None:
            import torch

            torch.set_num_threads(max(1, int(threads_per_trial)))
        from sim.lockstep import fly
        from sim.world import make_scenario

        sc = make_scenario(scenario, int(seed))
        planner = _planner(method, planner_options or {}, threads_per_trial)
        res = fly(sc, planner, compute_scale=compute_scale, max_time_s=max_time_s)
        m = res.metrics()
        plans = res.plans
        rec.update(res.verdict.record())  # the judge's keys (sim.judge): outcome, goal, collision, cost
        rec.update({
            "flight_time_s": float(res.flight_time_s),
            "compute": _stats([p.solve_time_s for p in plans]),
            "latency": _stats([p.latency_s for p in plans]),
            "n_plans": len(plans), "deadline_overruns": int(res.deadline_overruns),
            "skipped_ticks": int(res.skipped_ticks), "status_counts": m["status_counts"],
            "planner_errors": int(res.planner_errors), "rejected_plans": int(res.rejected_plans),
            "solve_times_s": [round(float(p.solve_time_s), 6) for p in plans],
            "plan_n_obstacles": [int(p.n_obstacles) for p in plans],
            "plan_t_s": [round(float(p.t_start_s), 3) for p in plans],
            "time_limit_s": float(max_time_s if max_time_s is not None else sc.time_limit_s),
            "collision_cause": res.collision_cause,  # sim.collision_cause: what was flown at the contact
        })
        if save_dir is not None:
            res.save(Path(save_dir))
            rec["saved"] = str(save_dir)
    except Exception as exc:  # a trial must never take the run down
        logger.exception("bench: trial %s seed %d failed", method, seed)
        rec.update({"success": False, "collision": False, "reached_goal": False, "timeout": False,
                    "outcome": "error", "error": f"{type(exc).__name__}: {exc}",
                    "traceback": traceback.format_exc(limit=8)})
    rec["wall_time_s"] = time.perf_counter() - t0
    return rec


def run_trial_kw(kw: dict[str, Any]) -> dict[str, Any]:
    """:func:`run_trial` with its keyword arguments as one dict (the unit a worker process or Ray task runs)."""
    return run_trial(**kw)


def died_record(kw: dict[str, Any], exc: BaseException) -> dict[str, Any]:
    """The error record of a trial (``kw``: its :func:`run_trial` arguments) whose worker died."""
    return {"seed": kw["seed"], "method": kw["method"], "scenario": kw["scenario"], "outcome": "error",
            "success": False, "collision": False, "reached_goal": False, "timeout": False,
            "error": f"worker died: {type(exc).__name__}: {exc}"}


class TrialRunner(Protocol):
    """Runs trials somewhere other than this machine's process pool (:class:`sim.bench_ray.RayRunner`)."""

    threads_per_trial: int

    def record(self) -> dict[str, Any]: ...

    def run(self, jobs: Sequence[dict[str, Any]], finish: Callable[[dict[str, Any]], None]) -> None: ...


# ------------------------------------------------------------------------------------------ results
def load_results(out_dir: str | Path, filename: str = RESULTS_FILE) -> list[dict[str, Any]]:
    """Records of ``results.jsonl`` (or ``filename``; a torn last line from a crash is skipped with a warning)."""
    path = Path(out_dir) / filename
    if not path.exists():
        return []
    out = []
    for k, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            logger.warning("bench: %s line %d is not valid JSON (interrupted write?); ignored", path, k + 1)
    return out


def append_record(path: Path, rec: dict[str, Any]) -> None:
    """Append ``rec`` as one JSON line to ``path`` and fsync it (a crash loses at most the line being written)."""
    with path.open("a") as f:
        f.write(json.dumps(rec, allow_nan=False, default=_json_default) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def sanitize_record(rec: dict[str, Any]) -> dict[str, Any]:
    """``rec`` with every non-finite float (at any depth of dicts and lists) replaced by None (strict JSON)."""
    def fix(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v

    return fix(rec)


def run_benchmark(
    out_dir: str | Path,
    *,
    methods: Sequence[str] = ("proposed", "obca", "rda"),
    seeds: Iterable[int] = range(100),
    scenario: str = "paper",
    compute_scale: float = 1.0,
    max_time_s: float | None = None,
    workers: int = 1,
    resume: bool = False,
    save_trajectories: bool = False,
    planner_options: dict[str, dict[str, Any]] | None = None,
    progress: bool = True,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    cpu_hog: int = 0,
    runner: TrialRunner | None = None,
) -> list[dict[str, Any]]:
    """Run the trials not yet in ``out_dir/results.jsonl`` and return all records (old + new).

    ``cpu_hog`` N > 0: N real busy processes (:class:`sim.cpu_hog.CpuHog`) spin for the whole run; their pids, held
    time and CPU seconds go into ``run.json`` under ``cpu_hog``. ``runner``: run the trials there instead of in
    ``workers`` local processes (e.g. :class:`sim.bench_ray.RayRunner`; ``workers`` is then not used).

    Raises:
        BenchError: unknown method, bad compute_scale / workers / cpu_hog, or an existing results file without
            ``resume``.
    """
    methods = list(methods)
    for m in methods:
        if m not in METHODS:
            raise BenchError(f"methods: unknown method {m!r}; expected some of {sorted(METHODS)}")
    if not methods:
        raise BenchError("methods: expected at least one method")
    seeds = [int(s) for s in seeds]
    if any(s < 0 for s in seeds):
        raise BenchError(f"seeds: expected integers >= 0, got {seeds}")
    if not (math.isfinite(compute_scale) and compute_scale >= 0):
        raise BenchError(f"compute_scale: expected a finite number >= 0, got {compute_scale!r}")
    if not (isinstance(workers, int) and workers >= 1):
        raise BenchError(f"workers: expected an int >= 1, got {workers!r}")
    from sim.cpu_hog import CpuHog, validate_hog

    if cpu_hog != 0:
        try:
            validate_hog(cpu_hog)
        except ValueError as exc:
            raise BenchError(f"cpu_hog: {exc} (0 = none)") from None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / RESULTS_FILE
    old = load_results(out)
    if old and not resume:
        raise BenchError(f"out_dir: {path} already holds {len(old)} trials; pass resume=True (--resume) to continue "
                         "or choose another folder")
    done = {(int(r["seed"]), r["method"]) for r in old if r.get("outcome") != "error"}
    kept = [r for r in old if r.get("outcome") != "error"]
    if len(kept) != len(old):  # retry errored trials: rewrite the file without them
        path.write_text("".join(json.dumps(r) + "\n" for r in kept))
    todo = [(s, m) for s in seeds for m in methods if (s, m) not in done]
    ncpu = os.cpu_count() or 1
    if runner is None and workers > 1 and compute_scale > 0:
        msg = (f"bench: {workers} parallel workers on {ncpu} CPU cores: trials share the CPU, which inflates the "
               "measured compute latency" + (" (strongly on this small machine)" if ncpu <= 4 else ""))
        logger.warning(msg)
        if progress:
            sys.stderr.write(msg + "\n")
    threads = runner.threads_per_trial if runner else max(1, ncpu // workers) if workers > 1 else None
    opts = planner_options or {}
    prev_run = out / "run.json"
    if resume and prev_run.exists():
        before = json.loads(prev_run.read_text()).get("planner_options") or {}
        if before != opts:
            raise BenchError(f"planner_options: {opts!r}, but the run in {out} used {before!r}; resume with the "
                             "same options or use a new folder")
    cfg = {"schema": "flightstack.bench_run/1", "scenario": scenario, "methods": methods, "seeds": seeds,
           "compute_scale": compute_scale, "max_time_s": max_time_s, "workers": None if runner else workers,
           "threads_per_trial": threads, "planner_options": opts, "save_trajectories": save_trajectories,
           "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "cpu_hog": None,
           "runner": runner.record() if runner else {"kind": "local"}}
    hog = CpuHog(cpu_hog) if cpu_hog else None
    if hog is not None:
        cfg["cpu_hog"] = hog.start().record()
    (out / "run.json").write_text(json.dumps(cfg, indent=2))

    def kwargs(seed: int, method: str) -> dict[str, Any]:
        return {"method": method, "seed": seed, "scenario": scenario, "compute_scale": compute_scale,
                "max_time_s": max_time_s, "planner_options": opts.get(method, {}),
                "save_dir": str(out / "trials" / method / f"seed_{seed}") if save_trajectories else None,
                "threads_per_trial": threads}

    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=f"bench {scenario}", unit="trial", file=sys.stderr, smoothing=0.1)
        except ImportError:  # pragma: no cover
            bar = None
    new: list[dict[str, Any]] = []

    def finish(rec: dict[str, Any]) -> None:
        rec = sanitize_record(rec)
        append_record(path, rec)
        new.append(rec)
        if on_record is not None:
            on_record(rec)
        if bar is not None:
            bar.set_postfix_str(f"{rec['method']} seed {rec['seed']}: {rec.get('outcome')}")
            bar.update(1)

    jobs = [kwargs(s, m) for s, m in todo]
    try:
        if runner is not None:
            runner.run(jobs, finish)
        elif workers == 1:
            for kw in jobs:
                finish(run_trial(**kw))
        else:
            with ProcessPoolExecutor(max_workers=workers) as ex:
                pending = {ex.submit(run_trial_kw, kw): kw for kw in jobs}
                while pending:
                    fin, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for f in fin:
                        kw = pending.pop(f)
                        try:
                            finish(f.result())
                        except Exception as exc:  # a worker died (killed, out of memory)
                            logger.error("bench: worker for %s seed %d died: %s", kw["method"], kw["seed"], exc)
                            finish(died_record(kw, exc))
    finally:
        if bar is not None:
            bar.close()
        if hog is not None:
            hog.stop()
            cfg["cpu_hog"] = hog.record()
            (out / "run.json").write_text(json.dumps(cfg, indent=2))
    return kept + new


# ------------------------------------------------------------------------------------------ summary
def min_max_mean(x: list[float]) -> dict[str, float | None]:
    """``{"min", "max", "mean"}`` of ``x`` (all None when it is empty)."""
    if not x:
        return {"min": None, "max": None, "mean": None}
    return {"min": float(min(x)), "max": float(max(x)), "mean": float(np.mean(x))}


def summarize(records: Sequence[dict[str, Any]], methods: Sequence[str] | None = None,
              common_only: bool = False) -> dict[str, Any]:
    """Per-method summary: trials, success rate, navigation time and cost (min/max/mean over successful trials,
    as the paper's table), collisions, timeouts, errors, compute time per control loop (median/p95/max over all
    planning calls of all trials) and deadline overruns. ``common_seeds``: the seeds every listed method has
    finished; with ``common_only`` only those trials are counted (the same seeds for every method)."""
    methods = list(methods) if methods is not None else sorted({r["method"] for r in records})
    ok_recs = [r for r in records if r.get("outcome") != "error"]
    seed_sets = [{int(r["seed"]) for r in ok_recs if r["method"] == m} for m in methods]
    common = set.intersection(*seed_sets) if seed_sets else set()
    out: dict[str, Any] = {"methods": {}, "common_seeds": sorted(common), "common_only": bool(common_only)}
    for m in methods:
        rs = [r for r in ok_recs if r["method"] == m and (not common_only or int(r["seed"]) in common)]
        errs = [r for r in records if r["method"] == m and r.get("outcome") == "error"]
        ok = [r for r in rs if r.get("success")]
        st = [t for r in rs for t in r.get("solve_times_s", [])]
        n = len(rs)
        out["methods"][m] = {
            "trials": n,
            "successes": len(ok),
            "success_rate": (len(ok) / n) if n else None,
            "collisions": sum(bool(r.get("collision")) for r in rs),
            "timeouts": sum(bool(r.get("timeout")) for r in rs),
            "errors": len(errs),
            "nav_time_s": min_max_mean([float(r["nav_time_s"]) for r in ok if r.get("nav_time_s") is not None]),
            "cost": min_max_mean([float(r["cost"]) for r in ok if r.get("cost") is not None]),
            "compute_per_loop": _stats(st),
            "deadline_overruns": int(sum(r.get("deadline_overruns", 0) for r in rs)),
            "plans": int(sum(r.get("n_plans", 0) for r in rs)),
            "mean_trial_wall_s": float(np.mean([r["wall_time_s"] for r in rs if "wall_time_s" in r]))
            if any("wall_time_s" in r for r in rs) else None,
        }
    return out


def _fmt(x: float | None, unit: str = "", nd: int = 1) -> str:
    return "-" if x is None else f"{x:.{nd}f}{unit}"


def table_markdown(summary: dict[str, Any], title: str = "Benchmark comparison of simulations") -> str:
    """The paper's Table I layout (navigation time and cost over successful trials only)."""
    names = {"obca": "OBCA", "rda": "RDA", "proposed": "Proposed"}
    lines = [
        f"### {title}",
        "",
        "| Method | trials | success rate | nav. time min | max | mean | nav. cost F min | max | mean | collisions "
        "| timeouts | compute/loop median | p95 | max |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = [m for m in ("obca", "rda", "proposed") if m in summary["methods"]]
    order += [m for m in summary["methods"] if m not in order]
    for m in order:
        s = summary["methods"][m]
        sr = "-" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f}%"
        nt, c, ct = s["nav_time_s"], s["cost"], s["compute_per_loop"]
        ms = (lambda v: "-" if v is None else f"{1e3 * v:.1f} ms")  # noqa: E731
        lines.append(
            f"| {names.get(m, m)} | {s['trials']} | {sr} | {_fmt(nt['min'], 's')} | {_fmt(nt['max'], 's')} | "
            f"{_fmt(nt['mean'], 's')} | {_fmt(c['min'])} | {_fmt(c['max'])} | {_fmt(c['mean'])} | "
            f"{s['collisions']} | {s['timeouts']} | {ms(ct['median_s'])} | {ms(ct['p95_s'])} | {ms(ct['max_s'])} |"
        )
    lines += ["", "Navigation time and cost: successful trials only (as in the paper). Compute per control loop: "
              "measured wall clock of every planning call."]
    return "\n".join(lines) + "\n"


def machine_metadata() -> dict[str, Any]:
    """Machine and version metadata (:mod:`sim.bench_metadata`; the platform alone if that fails)."""
    try:
        from sim.bench_metadata import bench_metadata

        return bench_metadata(("casadi", "rotorpy"))
    except Exception as exc:  # metadata must not break a run
        logger.warning("bench: metadata failed: %s", exc)
    import platform

    return {"platform": platform.platform(), "cpu_count": os.cpu_count()}


def recheck_saved(out_dir: str | Path, records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Re-run the exact collision test from the saved files of every trial that has them
    (:func:`sim.flight_io.recheck`) and compare with the recorded outcome."""
    from sim.flight_io import recheck

    out = Path(out_dir)
    checked, agree, disagree = 0, 0, []
    for r in records:
        if not r.get("saved") or r.get("outcome") == "error":
            continue
        d = Path(r["saved"])
        if not d.exists():
            d = out / "trials" / r["method"] / f"seed_{r['seed']}"
        try:
            rc = recheck(d)
        except Exception as exc:  # a missing or damaged folder is reported, not fatal
            disagree.append({"seed": r["seed"], "method": r["method"], "problem": f"{type(exc).__name__}: {exc}"})
            continue
        checked += 1
        ev = r.get("collision_event") or {}
        if bool(rc.collision) != bool(r.get("collision")) or (rc.collision and rc.step != ev.get("step")):
            disagree.append({"seed": r["seed"], "method": r["method"], "recorded": r.get("collision"),
                             "rechecked": bool(rc.collision), "step": rc.step})
        else:
            agree += 1
    return {"checked": checked, "agree": agree, "disagree": disagree}


def _where(run: dict[str, Any]) -> str:
    """Where a run's trials ran, for ``table.md``: the local workers or the Ray cluster."""
    r = run.get("runner") or {}
    if r.get("kind") == "ray":
        return f"Ray at {r.get('address')} ({r.get('num_cpus_per_task')} CPU per trial)"
    return f"workers {run.get('workers', '?')}"


def write_outputs(out_dir: str | Path, methods: Sequence[str] | None = None, note: str = "",
                  recheck: bool = True) -> dict[str, Any]:
    """Write ``summary.json`` and ``table.md`` from ``results.jsonl`` (with ``recheck``, saved trajectories are
    re-checked for collisions from their files); returns the summary."""
    out = Path(out_dir)
    recs = load_results(out)
    run = json.loads((out / "run.json").read_text()) if (out / "run.json").exists() else {}
    summary = summarize(recs, methods or run.get("methods"), common_only=True)
    summary["all_trials"] = summarize(recs, methods or run.get("methods"))["methods"]
    summary["run"] = run
    if recheck and any(r.get("saved") for r in recs):
        summary["collision_recheck"] = recheck_saved(out, recs)
    summary["machine"] = machine_metadata()
    if note:
        summary["note"] = note
    (out / "summary.json").write_text(json.dumps(sanitize_record(summary), indent=2, default=_json_default))
    rc = summary.get("collision_recheck")
    rc_line = (f"Collision truth re-checked from the saved trajectories: {rc['agree']} of {rc['checked']} trials "
               "agree.\n\n") if rc else ""
    head = (f"Scenario `{run.get('scenario', '?')}`, compute_scale {run.get('compute_scale', '?')}, "
            f"{len(summary['common_seeds'])} seeds run by every method (only those are counted), {_where(run)}, "
            f"machine: {summary['machine'].get('cpu_model') or '?'} ({summary['machine'].get('cpu_count')} cores).\n\n")
    (out / "table.md").write_text(head + rc_line + table_markdown(summary) + ("\n" + note + "\n" if note else ""))
    return summary

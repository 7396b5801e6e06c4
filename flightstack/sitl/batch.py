"""A SITL batch (`flightstack sitl --seeds A-B --save DIR`): many full SITL flights in a row, one per seed, with a
summary.

Each seed is one `flightstack sitl` flight (:func:`flightstack.sitl.harness.run_sitl`: the mock autopilot, the
perception and the onboard process as separate processes on 127.0.0.1, in real time), so a batch measures what
the lockstep benchmark cannot: the whole stack's rate over many worlds. The batch folder holds

- ``seed_NNNN/``: the flight's ``flight.json``, ``trajectory.npz``, ``world.json`` (as ``sitl --save``) and its
  ``sitl/`` run folder (the processes' logs, summaries and ``flight.rrd``);
- ``batch.jsonl``: one record per finished flight, appended (fsync'ed) as each finishes;
- ``batch_summary.json`` (the summary, the batch's options and the machine) and ``batch.md`` (a table).

An interrupted batch (Ctrl-C, SIGTERM, a crash) keeps every finished flight; ``--resume`` flies only the seeds
without a record. The exit code is 0 only if every flight of the batch succeeded.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from flightstack.sitl.result import SitlResult

logger = logging.getLogger(__name__)

BATCH_FILE = "batch.jsonl"
SUMMARY_FILE = "batch_summary.json"
TABLE_FILE = "batch.md"
MAX_SEEDS = 10_000


def parse_seeds(text: str) -> list[int]:
    """``"0-49"``, ``"3"``, ``"1,4,9-12"`` -> the seeds in that order, without repeats.

    Raises:
        ValueError: a token that is not ``N`` or ``A-B`` with ``0 <= A <= B``, or more than 10000 seeds.
    """
    seeds: list[int] = []
    seen: set[int] = set()
    for token in str(text).split(","):
        tok = token.strip()
        lo_s, sep, hi_s = tok.partition("-")
        try:
            lo = int(lo_s)
            hi = int(hi_s) if sep else lo
        except ValueError:
            raise ValueError(f"--seeds: {tok!r} in {text!r} is not N or A-B (seeds are integers >= 0)") from None
        if lo < 0 or hi < lo:
            raise ValueError(f"--seeds: {tok!r} in {text!r}: expected 0 <= A <= B")
        if hi - lo + 1 + len(seeds) > MAX_SEEDS:
            raise ValueError(f"--seeds: {text!r} gives more than {MAX_SEEDS} seeds")
        for s in range(lo, hi + 1):
            if s not in seen:
                seen.add(s)
                seeds.append(s)
    return seeds


def flight_record(seed: int, sitl_result: SitlResult | dict[str, Any], flight_dir: Path) -> dict[str, Any]:
    """The batch line of one flight (a :class:`SitlResult` or its ``to_dict()``): outcome, why it failed, and the
    loop's timing figures."""
    result = sitl_result.to_dict() if isinstance(sitl_result, SitlResult) else sitl_result
    st = result.get("solve_time_s") or {}
    reasons = []
    if result.get("collision"):
        c = result["collision_event"]
        reasons.append(f"collision at {c['t_s']:.2f} s ({c['part_name']} vs {c['obstacle_name']})")
    if not result.get("reached_goal"):
        reasons.append("goal not reached")
    if not result.get("landed"):
        reasons.append("not landed")
    if not result.get("success") and not reasons:
        reasons.append(f"onboard outcome {result.get('onboard_outcome')!r}, exit {result.get('onboard_exit_code')}")
    return {
        "seed": int(seed),
        "scenario": result.get("scenario"),
        "px4": result.get("px4"),
        "planner": result.get("planner"),
        "success": bool(result.get("success")),
        "failure": "; ".join(reasons) if not result.get("success") else None,
        "collision": bool(result.get("collision")),
        "collision_event": result.get("collision_event"),
        "collision_cause": result.get("collision_cause"),  # what was flown at the contact (sitl.result)
        "reached_goal": bool(result.get("reached_goal")),
        "landed": bool(result.get("landed")),
        "nav_time_s": result.get("nav_time_s"),
        "cost": result.get("cost"),
        "final_goal_distance_m": result.get("final_goal_distance_m"),
        "onboard_outcome": result.get("onboard_outcome"),
        "onboard_exit_code": result.get("onboard_exit_code"),
        "loop_iterations": result.get("loop_iterations"),
        "deadline_misses": result.get("deadline_misses"),
        "max_setpoint_gap_s": result.get("max_setpoint_gap_s"),
        "solve_median_s": st.get("median"),
        "solve_p95_s": st.get("p95"),
        "solve_max_s": st.get("max"),
        "problems": list(result.get("problems") or []),
        "wall_s": result.get("wall_s"),
        "flight_dir": str(flight_dir),
    }


def summarize_batch(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Totals over the batch's flight records (navigation time and cost over the successful flights only)."""
    from sim.bench import min_max_mean

    ok = [r for r in records if r["success"]]
    n = len(records)
    ticks = sum(int(r.get("loop_iterations") or 0) for r in records)
    misses = sum(int(r.get("deadline_misses") or 0) for r in records)
    gaps = [float(r["max_setpoint_gap_s"]) for r in records if r.get("max_setpoint_gap_s") is not None]
    p95 = [float(r["solve_p95_s"]) for r in records if r.get("solve_p95_s") is not None]
    return {
        "flights": n,
        "successes": len(ok),
        "success_rate": len(ok) / n if n else None,
        "collisions": sum(r["collision"] for r in records),
        "goal_not_reached": sum(not r["reached_goal"] for r in records),
        "not_landed": sum(not r["landed"] for r in records),
        "failed_seeds": [r["seed"] for r in records if not r["success"]],
        "nav_time_s": min_max_mean([float(r["nav_time_s"]) for r in ok if r.get("nav_time_s") is not None]),
        "cost": min_max_mean([float(r["cost"]) for r in ok if r.get("cost") is not None]),
        "loop_ticks": ticks,
        "deadline_misses": misses,
        "deadline_miss_fraction": misses / ticks if ticks else None,
        "max_setpoint_gap_s": max(gaps) if gaps else None,
        "solve_p95_s_worst_flight": max(p95) if p95 else None,
        "wall_s": float(sum(float(r.get("wall_s") or 0.0) for r in records)),
    }


def _f(x: float | None, fmt: str = ".1f", scale: float = 1.0) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{scale * x:{fmt}}"


def batch_markdown(summary: dict[str, Any], records: Sequence[dict[str, Any]], title: str) -> str:
    """Totals, then one row per flight."""
    s = summary
    rate = "-" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f} %"
    nt = s["nav_time_s"]
    lines = [f"### {title}", "",
             f"{s['successes']} of {s['flights']} flights succeeded ({rate}): {s['collisions']} collisions, "
             f"{s['goal_not_reached']} without reaching the goal, {s['not_landed']} not landed. Navigation time "
             f"min / max / mean {_f(nt['min'])} / {_f(nt['max'])} / {_f(nt['mean'])} s; "
             f"{s['deadline_misses']} deadline misses in {s['loop_ticks']} loop ticks; largest setpoint gap at "
             f"the autopilot {_f(s['max_setpoint_gap_s'], '.3f')} s.", "",
             "| seed | outcome | nav. time | cost | deadline misses / ticks | max setpoint gap | solve median / p95 "
             "/ max |", "|---|---|---|---|---|---|---|"]
    for r in records:
        outcome = "success" if r["success"] else f"FAILED: {r['failure']}"
        lines.append(f"| {r['seed']} | {outcome} | {_f(r['nav_time_s'])} s | {_f(r['cost'], '.0f')} | "
                     f"{r.get('deadline_misses') or 0} / {r.get('loop_iterations') or 0} | "
                     f"{_f(r['max_setpoint_gap_s'], '.3f')} s | {_f(r['solve_median_s'], '.0f', 1e3)} / "
                     f"{_f(r['solve_p95_s'], '.0f', 1e3)} / {_f(r['solve_max_s'], '.0f', 1e3)} ms |")
    return "\n".join(lines) + "\n"


def write_batch_outputs(out: Path, options: dict[str, Any], records: Sequence[dict[str, Any]],
                        machine: dict[str, Any]) -> dict[str, Any]:
    """``batch_summary.json`` and ``batch.md`` from ``records`` (ordered by seed); returns the summary."""
    from sim.bench import sanitize_record

    recs = sorted(records, key=lambda r: r["seed"])
    summary = summarize_batch(recs)
    doc = {"schema": "flightstack.sitl_batch/1", "summary": summary, "options": options, "machine": machine}
    (out / SUMMARY_FILE).write_text(json.dumps(sanitize_record(doc), indent=2, default=str))
    title = (f"SITL batch: {options.get('scenario')} world, planner {options.get('planner')}, "
             f"{summary['flights']} seeds")
    (out / TABLE_FILE).write_text(batch_markdown(summary, recs, title))
    return summary


def run_batch(out: Path, seeds: Sequence[int], *, resume: bool, fly: Callable[[int, Path], SitlResult],
              save: Callable[[Path, SitlResult], None], options: dict[str, Any],
              progress: Callable[[str], None] | None = None) -> tuple[dict[str, Any], bool]:
    """Fly ``seeds`` one after another into ``out``; returns ``(summary, interrupted)``.

    ``fly(seed, work_dir) -> result`` flies one seed (``run_sitl``'s result); ``save(flight_dir, result)``
    writes its flight folder; ``progress(line)`` hears one line per finished flight. ``options`` (what the batch
    flies) is stored with the summary and, on ``resume``, must match the stored batch's.

    Raises:
        ValueError: ``out`` already holds records and ``resume`` is False, or it holds a different batch.
    """
    from sim.bench import append_record, load_results, machine_metadata, sanitize_record

    out.mkdir(parents=True, exist_ok=True)
    path = out / BATCH_FILE
    old = load_results(out, BATCH_FILE)
    if old and not resume:
        raise ValueError(f"--save {out}: it already holds {len(old)} flights of a batch; pass --resume to continue "
                         "it, or choose another folder")
    stored = out / SUMMARY_FILE
    if old and stored.exists():
        try:
            prev = json.loads(stored.read_text()).get("options", {})
        except (OSError, json.JSONDecodeError):
            prev = {}
        differ = [k for k in ("scenario", "planner", "planner_options", "overrides", "faults", "autopilot")
                  if k in prev and prev[k] != options.get(k)]
        if differ:
            raise ValueError(f"--resume: the batch in {out} was flown with other {', '.join(differ)} "
                             f"({', '.join(f'{k}={prev[k]!r}' for k in differ)})")
    done = {int(r["seed"]) for r in old}
    wanted = set(seeds)
    records = [r for r in old if int(r["seed"]) in wanted]
    todo = [s for s in seeds if s not in done]
    say = progress or logger.info
    if done:
        say(f"sitl batch: {len(seeds) - len(todo)} of {len(seeds)} seeds already flown in {out}; "
            f"flying {len(todo)}")
    interrupted = False
    machine = machine_metadata()  # once per batch (git and version queries)
    summary = write_batch_outputs(out, options, records, machine)
    try:
        for seed in todo:
            flight_dir = out / f"seed_{seed:04d}"
            t0 = time.monotonic()
            result = fly(seed, flight_dir / "sitl")
            save(flight_dir, result)
            rec = sanitize_record(flight_record(seed, result, flight_dir))
            append_record(path, rec)
            records.append(rec)
            summary = write_batch_outputs(out, options, records, machine)
            ok = sum(r["success"] for r in records)
            outcome = "success" if rec["success"] else f"FAILED: {rec['failure']}"
            say(f"sitl batch: seed {seed} {outcome} ({len(records)}/{len(seeds)} flown, {ok} successes, "
                f"{time.monotonic() - t0:.0f} s)")
    except KeyboardInterrupt:
        interrupted = True
        summary = write_batch_outputs(out, options, records, machine)  # an interrupt can land before the write
        say(f"sitl batch: interrupted; {len(records)} of {len(seeds)} flights are kept in {out} "
            "(--resume continues)")
    return summary, interrupted

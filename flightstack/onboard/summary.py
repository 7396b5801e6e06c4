"""The onboard process's run record: one JSON document (``flightstack.onboard-summary/1``) written at exit."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

SUMMARY_SCHEMA = "flightstack.onboard-summary/1"


def plan_record(plan: Any, problem: str | None, t_state_s: float, solve_s: float, status: str,
                sent: bool = True) -> dict[str, Any]:
    """One planner call's record: ``plan`` (a Plan, or None after a planner exception), ``problem`` (why it is not
    usable; None: applied), the state's mission time, the call's duration, the status name and whether it was
    ``sent`` to the autopilot (an applied plan in a hold is computed, not sent). An applied plan keeps
    its states ``(T+1, 9)`` (mm / mrad, for the collision attribution of a SITL flight), its ``dt_s``, where it came
    from (``plan_source``: optimizer / fallback) and the clearance it was accepted with."""
    applied = problem is None
    inputs = getattr(plan, "inputs", None)
    min_alpha = getattr(plan, "min_alpha", None)
    info = getattr(plan, "info", None) or {}
    rec: dict[str, Any] = {
        "t_mission_s": t_state_s, "wall_s": time.time(), "solve_time_s": solve_s, "status": status,
        "applied": applied, "sent": applied and sent, "message": problem or str(getattr(plan, "message", "") or ""),
        "iterations": int(getattr(plan, "iterations", 0) or 0),
        "u0": np.asarray(inputs[0], float).tolist() if applied and inputs is not None and len(inputs) else None,
        "timings_s": {k: float(v) for k, v in (getattr(plan, "timings_s", None) or {}).items()},
        "min_alpha": float(min_alpha) if min_alpha is not None and math.isfinite(min_alpha) else None,
    }
    if applied and plan is not None:
        rec.update({"t0_s": float(plan.t0_s), "dt_s": float(plan.dt_s),
                    "states": np.round(np.asarray(plan.states, float), 3).tolist(),
                    "plan_source": info.get("plan_source"), "clearance_m": info.get("clearance_m")})
    return rec


def process_summary(p: Any) -> dict[str, Any]:
    """The record of an :class:`~flightstack.onboard.loop.OnboardProcess` ``p`` (outcome, loop and streamer
    statistics, plan records, commands, transitions, events, link/bus counters), JSON-ready but for numpy
    values (:func:`write_summary` converts them)."""
    return {
        "schema": SUMMARY_SCHEMA,
        "exit_code": p.exit_code,
        "outcome": p.sm.outcome,
        "phase": p.sm.phase.value,
        "fault": p.sm.fault.value,
        "mission": p.mission.name,
        "planner": str(getattr(p.planner, "name", p.cfg.planner.name)),
        "track_wall_t0_s": p._track_wall_t0,
        "track_monotonic_t0_s": p._track_mono_t0,
        "planner_config": planner_config(p.planner),
        "planner_warm_up_s": p.warm_up_s,
        "autopilot_boot_monotonic_s": p.boot_offset_s,
        "loop": p.stats.summary(),
        "streamer": p.streamer.summary() if p.streamer else None,
        "tick_errors": p.n_tick_errors,
        "plans": {"n": len(p.plan_records), "rejected": p.n_plan_rejected,
                  "fallback": p.n_plan_fallback, "errors": p.n_planner_errors,
                  "feedforward_cut": p.n_guard_cut,
                  "guard_time_s": {"median": float(np.median(p.stats_guard_s)) if p.stats_guard_s else None,
                                   "max": max(p.stats_guard_s, default=None)}},
        "plan_records": p.plan_records,
        "commands": [{"t": t, "cmd": list(c), "result": r} for t, c, r in (p.worker.results if p.worker else [])],
        "transitions": [{"t": t, "from": a, "to": b, "reason": r} for t, a, b, r in p.sm.transitions],
        "events": [{"t": t, "text": e} for t, e in p.events],
        "obstacles": p.obstacle_source.counts() if p.obstacle_source else None,
        "link": {"sent": getattr(p.conn, "n_sent", 0), "received": getattr(p.conn, "n_received", 0),
                 "rejected": getattr(getattr(p.commander, "decoder", None), "n_rejected", 0)},
        "px4_events": p.commander.events.summary() if getattr(p.commander, "events", None) is not None else None,
        "sd_notify": {"sent": p.notifier.n_sent, "errors": p.notifier.n_errors},
        "bus": {"sent": p.bus.n_sent, "errors": p.bus.n_errors} if p.bus else None,
        "fleet": p.fleet.counts() if p.fleet else None,
    }


def write_summary(s: dict[str, Any], path: str, resolve_path: Callable[[str], Path]) -> None:
    """Log the summary ``s`` in one line and write it as JSON to ``resolve_path(path)`` (atomically: a
    ``.tmp`` file replaced); an empty ``path`` only logs. A write error is logged, never raised."""
    st = s["loop"]
    logger.warning("summary: %s; exit %s; loop %d iterations, %d deadline misses; solve median %.1f ms max %.1f ms;"
                   " max setpoint gap %.3f s", s["outcome"], s["exit_code"], st["iterations"],
                   st["deadline_misses"], 1e3 * st["solve_s"]["median"], 1e3 * st["solve_s"]["max"],
                   (s["streamer"] or {}).get("max_gap_s", math.nan))
    if not path:
        return
    try:
        p = resolve_path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(str(p) + ".tmp")
        tmp.write_text(json.dumps(s, default=_json_default, indent=1), encoding="utf-8")
        tmp.replace(p)
    except OSError as exc:
        logger.warning("cannot write the summary to %s: %s", path, exc)


def planner_config(planner: Any) -> dict[str, Any] | None:
    """The planner's settings (a dataclass ``config``), JSON-ready, for the record."""
    cfg = getattr(planner, "config", None) or getattr(planner, "cfg", None)
    if cfg is not None and dataclasses.is_dataclass(cfg):
        return {k: v for k, v in dataclasses.asdict(cfg).items() if isinstance(v, (int, float, str, bool, tuple, list))
                or v is None}
    return None


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)

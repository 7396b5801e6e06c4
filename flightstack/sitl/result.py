"""What a SITL flight gives: the judgement from the autopilot's ground truth and the processes' summaries
(:class:`SitlVerdict`, :func:`analyse`, by the one judge :mod:`sim.judge`), the whole run's record
(:class:`SitlResult`), its flight folder in the format of ``flightstack fly --save`` and its text summary."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

#: The onboard's 10 Hz loop: the navigation cost's control step.
CONTROL_PERIOD_S = 0.1


@dataclass
class SitlVerdict:
    """The judgement of one SITL flight (:func:`analyse`). Times on the autopilot's clock unless named
    otherwise; ``nav_time_s`` counts from the start of tracking."""

    success: bool
    collision: bool
    collision_event: dict[str, Any] | None
    collision_cause: dict[str, Any] | None
    reached_goal: bool
    nav_time_s: float | None
    final_goal_distance_m: float | None
    cost: float
    cost_state: float
    cost_input: float
    cost_weights: dict[str, list[float]]
    deadline_misses: int | None
    loop_iterations: int | None
    deadline_miss_fraction: float | None
    loop_jitter_s: dict[str, Any] | None
    solve_time_s: dict[str, Any]
    max_setpoint_gap_s: float | None
    max_setpoint_gap_any_s: float | None
    onboard_streamer_max_gap_s: float | None
    onboard_outcome: str | None
    onboard_exit_code: int | None
    autopilot_final: dict[str, Any]
    landed: bool
    track_start_autopilot_t_s: float | None
    clock_alignment: str
    flight_time_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready keys (the in-memory fields of a subclass, ``metadata={"json": False}``, left out)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.metadata.get("json", True)}


def _memory() -> Any:
    return field(default=None, repr=False, compare=False, metadata={"json": False})


@dataclass
class SitlResult(SitlVerdict):
    """A SITL run: the verdict plus what the run saw (``to_dict`` gives the ``--result-json`` keys).

    ``scenario_obj``, ``onboard_summary`` and ``trajectory`` (the autopilot's ground truth: ``t``, ``pos_enu``,
    ``quat_wxyz``, ...) stay in memory for :func:`save_flight_dir`; they are not serialised.
    """

    bus_received: dict[str, Any] | None
    perception: dict[str, Any]
    zenoh_endpoint: str
    scenario: str
    seed: int
    planner: str
    onboard_rc: int | None
    faults: list[dict[str, Any]]
    problems: list[str]
    wall_s: float
    work_dir: str
    relay: dict[str, int] | None
    autopilot_events: list[dict[str, Any]]
    setpoint_t: list[float]
    onboard_transitions: list[dict[str, Any]]
    onboard_commands: list[dict[str, Any]]
    phases: list[str] = field(default_factory=list)
    #: real PX4 SITL runs (``--autopilot px4-sitl``): the PX4 record (flightstack.sitl.px4_record), else None
    px4: dict[str, Any] | None = None
    scenario_obj: Any = _memory()
    onboard_summary: dict[str, Any] | None = _memory()
    trajectory: dict[str, np.ndarray] | None = _memory()


def autopilot_t0_monotonic(ap_summary: dict[str, Any], ob_summary: dict[str, Any]) -> tuple[float | None, str]:
    """Monotonic time of the autopilot's t = 0 (both processes share CLOCK_MONOTONIC)."""
    for key in ("monotonic_start_s", "start_monotonic_s", "wall0_monotonic_s"):
        if isinstance(ap_summary.get(key), (int, float)):
            return float(ap_summary[key]), key
    if isinstance(ob_summary.get("autopilot_boot_monotonic_s"), (int, float)):
        return float(ob_summary["autopilot_boot_monotonic_s"]), "telemetry time_boot_ms"
    # estimate: our accepted arm command (onboard monotonic at the ACK) vs the autopilot's "armed" event
    armed = [e for e in ap_summary.get("events", []) if e.get("event") == "armed"]
    acks = [c for c in ob_summary.get("commands", []) if c["cmd"] == ["arm"] and c["result"] == "ACCEPTED"]
    if armed and acks:
        return float(acks[0]["t"]) - float(armed[0]["t_s"]), "arm-ack"
    return None, "unknown"


def applied_input_at(plan_records: list[dict[str, Any]], u_hover: np.ndarray) -> Any:
    """``input_at(t_mission_s)`` for the judge: the first input ``u0`` of the latest applied plan at that time (from
    the onboard summary's plan records), hover before the first one."""
    applied = [(r["t_mission_s"], r["u0"]) for r in plan_records if r.get("applied") and r.get("u0")]
    ts_plan = np.array([a for a, _ in applied]) if applied else np.zeros(0)

    def input_at(t: float) -> np.ndarray:
        j = int(np.searchsorted(ts_plan, t, side="right")) - 1
        return np.asarray(applied[j][1], float) if j >= 0 else u_hover

    return input_at


def _sent_before(records: list[dict[str, Any]], wall_s: float = math.inf) -> list[dict[str, Any]]:
    """The plan records that were sent to the autopilot (older records: applied), recorded at or before wall time
    ``wall_s`` (the one selection of "the plan in force" for :func:`collision_cause` and :func:`plan_in_force_at`)."""
    return [r for r in records
            if r.get("sent", r.get("applied")) and (wall_s == math.inf or float(r["wall_s"]) <= wall_s)]


def collision_cause(event: Any, records: list[dict[str, Any]], track_t0_ap_s: float | None, parts: list[Any],
                    obstacles: list[Any], traj: dict[str, np.ndarray],
                    ob_summary: dict[str, Any] | None = None) -> dict[str, Any]:
    """The cause of a SITL flight's first contact ``event`` (a :class:`sim.judge.CollisionEvent`, autopilot time)
    by :func:`sim.collision_cause.attribute_collision`: the plan in force is the last applied (sent) one of the
    onboard's plan ``records`` (their states, in the onboard's frame: with an estimator error the tracking error
    includes it) before the contact; the vehicle's true position and velocity from ``traj``.

    With the onboard's summary ``ob_summary`` the plan in force is found as :func:`plan_in_force_at` finds it: by
    wall time (the mission clock pauses in failsafes, so mission time = autopilot time - ``track_t0_ap_s`` would pick
    a later plan), and a FAILSAFE or LAND phase that began after it makes the cause ``hold``; the plan's pose is
    taken at its own mission time then (its record's mission time + the wall time since). Without it: by mission
    time."""
    from sim.collision_cause import attribute_collision

    t, pos = np.asarray(traj["t"], float), np.asarray(traj["pos_enu"], float)
    vel = np.asarray(traj.get("vel_enu", np.zeros_like(pos)), float)
    k = int(np.clip(np.searchsorted(t, event.t_s), 0, len(t) - 1))
    plan = None
    held = None
    if track_t0_ap_s is not None:
        t_m = float(event.t_s) - track_t0_ap_s  # mission time had the clock never paused
        sent = [r for r in _sent_before(records) if r.get("states")]
        mono0 = None if ob_summary is None else ob_summary.get("track_monotonic_t0_s")
        wall0 = None if ob_summary is None else ob_summary.get("track_wall_t0_s")
        if mono0 is not None and wall0 is not None and all("wall_s" in r for r in sent):
            wall_c = float(wall0) + t_m
            applied = _sent_before(sent, wall_c)
            force = plan_in_force_at(ob_summary, float(mono0) + t_m)
            held = force["phase"] if force["cause"] == "hold" and applied else None
            if applied:  # the plan's own mission time at the contact
                t_m = float(applied[-1]["t_mission_s"]) + wall_c - float(applied[-1]["wall_s"])
        else:
            applied = [r for r in sent if r["t_mission_s"] <= t_m]
        if applied and held is None:
            r = applied[-1]
            plan = SimpleNamespace(states=np.asarray(r["states"], float),
                                   t0_s=float(r["t0_s"]) + float(event.t_s) - t_m,
                                   dt_s=float(r["dt_s"]), info={"plan_source": r.get("plan_source")},
                                   message=str(r.get("message", "")))
    out = attribute_collision(event, plan, None, parts, obstacles, pos[k], vel[k])
    if held is not None:
        out["held_in"] = held
    if track_t0_ap_s is None:
        out["cause"] = "unknown (no mission clock to find the plan in force)"
    out["frame"] = "the onboard's estimate (tracking error includes the estimate's error)"
    return out


def plan_in_force_at(ob_summary: dict[str, Any], t_mono_s: float) -> dict[str, Any]:
    """What one onboard process flew at monotonic time ``t_mono_s`` (its summary ``ob_summary``): its phase/fault
    then (from its transitions) and the plan in force (the last plan record sent before it, by wall time:
    ``wall = t_mono - track_monotonic_t0_s + track_wall_t0_s``; its source, status, iterations, clearance, message)
    and ``cause``: ``accepted plan`` / ``fallback`` (what the plan in force was), ``hold`` (FAILSAFE or LAND without a
    plan sent after it began, or no plan yet). For a contact between fleet vehicles, which have no plan of the
    other's true pose."""
    phase = "?"
    t_phase = -math.inf
    for tr in ob_summary.get("transitions", []):
        if float(tr["t"]) <= t_mono_s:
            phase, t_phase = str(tr["to"]), float(tr["t"])
    out: dict[str, Any] = {"phase": phase, "cause": "hold", "plan": None}
    mono0, wall0 = ob_summary.get("track_monotonic_t0_s"), ob_summary.get("track_wall_t0_s")
    if mono0 is None or wall0 is None:
        return out
    wall = t_mono_s - float(mono0) + float(wall0)
    applied = _sent_before(ob_summary.get("plan_records", []), wall)
    if not applied:
        return out
    r = applied[-1]
    r_mono = float(r["wall_s"]) - float(wall0) + float(mono0)
    out["plan"] = {"age_s": round(wall - float(r["wall_s"]), 3), "status": r.get("status"),
                   "plan_source": r.get("plan_source"), "iterations": r.get("iterations"),
                   "clearance_m": r.get("clearance_m"), "solve_time_s": r.get("solve_time_s"),
                   "message": str(r.get("message", ""))[:300]}
    held = phase.split("/")[0] in ("FAILSAFE", "LAND") and r_mono < t_phase
    if not held:  # (records before plan_source: the fallback chain's message says so)
        source = r.get("plan_source") or ("fallback" if "; fallback: " in str(r.get("message", "")) else "optimizer")
        out["cause"] = "fallback" if source == "fallback" else "accepted plan"
    return out


def analyse(scenario: Any, ob_summary: dict[str, Any], ap_summary: dict[str, Any],
            traj: dict[str, np.ndarray]) -> SitlVerdict:
    """Judge the flight from the autopilot's ground truth (:func:`sim.judge.judge_trajectory`) and the onboard's
    and the autopilot's summaries: success = goal reached, no collision, landed, onboard exit 0 at the goal."""
    from flightstack.geometry.robot import quadrotor_body
    from sim.judge import cost_weights_from_config, judge_trajectory

    t, pos, quat = traj["t"], traj["pos_enu"], traj["quat_wxyz"]
    vel = traj.get("vel_enu", np.zeros_like(pos))
    t0_mono, t0_src = autopilot_t0_monotonic(ap_summary, ob_summary)
    track_mono = ob_summary.get("track_monotonic_t0_s")
    track_t0_ap = (track_mono - t0_mono) if (track_mono is not None and t0_mono is not None) else None
    records = ob_summary.get("plan_records", [])
    weights = cost_weights_from_config(ob_summary.get("planner_config"))
    v = judge_trajectory(t, pos, quat, vel, parts=quadrotor_body(), obstacles=list(scenario.obstacles),
                         goal_enu_m=scenario.goal_enu_m, goal_tolerance_m=scenario.goal_tolerance_m,
                         reference=scenario.reference, weights=weights, track_t0_s=track_t0_ap,
                         period_s=CONTROL_PERIOD_S,
                         cost_until_s=max((r["t_mission_s"] for r in records), default=0.0),
                         input_at=applied_input_at(records, weights["u_hover"]))
    collision, cause = None, None
    if v.collision is not None:
        c = v.collision
        cause = collision_cause(c, records, track_t0_ap, quadrotor_body(), list(scenario.obstacles), traj, ob_summary)
        collision = {"t_s": c.t_s, "step": c.step, "part": c.part, "part_name": c.part_name,
                     "obstacle": c.obstacle, "obstacle_name": c.obstacle_name, "alpha": c.alpha,
                     "pos_enu_m": list(c.pos_enu_m)}
    final = ap_summary.get("final", {})
    loop = ob_summary.get("loop", {})
    landed = final.get("landed_state") == "ON_GROUND"
    success = (v.reached_goal and collision is None and ob_summary.get("exit_code") == 0 and landed
               and "goal" in str(ob_summary.get("outcome", "")))
    return SitlVerdict(
        success=bool(success), collision=collision is not None, collision_event=collision, collision_cause=cause,
        reached_goal=bool(v.reached_goal), nav_time_s=v.nav_time_s, final_goal_distance_m=v.final_goal_distance_m,
        cost=v.cost, cost_state=v.cost_state, cost_input=v.cost_input,
        cost_weights={k: np.asarray(w).tolist() for k, w in weights.items()},
        deadline_misses=loop.get("deadline_misses"), loop_iterations=loop.get("iterations"),
        deadline_miss_fraction=loop.get("deadline_miss_fraction"), loop_jitter_s=loop.get("jitter_s"),
        solve_time_s=loop.get("solve_s", {}), max_setpoint_gap_s=ap_summary.get("setpoint_max_gap_offboard_s"),
        max_setpoint_gap_any_s=ap_summary.get("setpoint_max_gap_s"),
        onboard_streamer_max_gap_s=(ob_summary.get("streamer") or {}).get("max_gap_s"),
        onboard_outcome=ob_summary.get("outcome"), onboard_exit_code=ob_summary.get("exit_code"),
        autopilot_final=final, landed=landed, track_start_autopilot_t_s=track_t0_ap, clock_alignment=t0_src,
        flight_time_s=float(t[-1]) if len(t) else 0.0)


def save_flight_dir(out: Path, planner_name: str, result: SitlResult, options: dict[str, Any]) -> None:
    """flight.json / trajectory.npz / world.json in the format of `flightstack fly --save` (sim.flight_io)."""
    from flightstack.geometry.robot import quadrotor_body
    from sim.flight_io import save_flight
    from sim.flight_result import FlightResult, PlanRecord
    from sim.judge import CollisionEvent

    scenario, traj = result.scenario_obj, result.trajectory
    ob_summary = result.onboard_summary or {}
    if scenario is None or traj is None:
        raise ValueError("save_flight_dir: the result holds no scenario or trajectory (loaded from JSON?)")
    records = ob_summary.get("plan_records", [])
    plans = [PlanRecord(index=i, t_start_s=float(r["t_mission_s"]), solve_time_s=float(r["solve_time_s"]),
                        latency_s=float(r["solve_time_s"]), t_apply_s=float(r["t_mission_s"] + r["solve_time_s"]),
                        status=str(r["status"]), applied=bool(r["applied"]),
                        overrun=bool(r["solve_time_s"] > 0.1), iterations=int(r.get("iterations", 0)),
                        min_alpha=float(r["min_alpha"]) if r.get("min_alpha") is not None else math.inf,
                        message=str(r.get("message", ""))) for i, r in enumerate(records)]
    ce = result.collision_event
    collision = None if ce is None else CollisionEvent.from_dict(ce)
    t, pos = traj["t"], traj["pos_enu"]
    K = len(t)
    outcome = "success" if result.success else ("collision" if collision else "timeout")
    loop = ob_summary.get("loop", {})
    fr = FlightResult(
        scenario=scenario.name, seed=scenario.seed, planner=planner_name, outcome=outcome,
        reached_goal=bool(result.reached_goal), nav_time_s=result.nav_time_s, collision=collision,
        collision_cause=result.collision_cause, flight_time_s=float(t[-1]) if K else 0.0, cost=float(result.cost),
        cost_state=float(result.cost_state), cost_input=float(result.cost_input), cost_weights=result.cost_weights,
        cost_weights_source="planner config" if ob_summary.get("planner_config") else "default",
        compute_scale=1.0, planner_period_s=float(loop.get("period_s", 0.1)), plant_rate_hz=200.0, plans=plans,
        deadline_overruns=int(loop.get("deadline_misses") or 0), skipped_ticks=int(loop.get("skipped_slots") or 0),
        planner_errors=int((ob_summary.get("plans") or {}).get("errors", 0)),
        rejected_plans=int((ob_summary.get("plans") or {}).get("rejected", 0)),
        final_pos_enu_m=pos[-1].copy() if K else np.zeros(3),
        final_goal_distance_m=float(result.final_goal_distance_m or 0.0), t_s=t, pos_enu_m=pos,
        quat_wxyz=traj["quat_wxyz"], vel_enu_mps=traj.get("vel_enu", np.zeros_like(pos)),
        setpoint_pos_enu_m=np.full((K, 3), np.nan), plan_index=np.full(K, -1, dtype=np.int64),
        obstacles=list(scenario.obstacles), robot_parts=quadrotor_body(), goal_enu_m=np.asarray(scenario.goal_enu_m),
        goal_tolerance_m=float(scenario.goal_tolerance_m), start_enu_m=np.asarray(scenario.start_enu_m),
        bounds_enu_m=np.asarray(scenario.bounds_enu_m), reference_t_s=np.asarray(scenario.reference.t_s),
        reference_pos_enu_m=np.asarray(scenario.reference.pos_enu_m), wall_time_s=float(options.get("wall_s", 0.0)),
        options={"sitl": True, "trajectory_time": "seconds since the mock autopilot started",
                 "track_start_autopilot_t_s": result.track_start_autopilot_t_s,
                 "max_setpoint_gap_s": result.max_setpoint_gap_s,
                 "deadline_miss_fraction": result.deadline_miss_fraction, **options},
    )
    save_flight(fr, out)


def summary_text(scenario: Any, planner: str, r: SitlResult) -> str:
    """The verdict for humans (a few lines)."""
    st = r.solve_time_s or {}
    lines = [f"sitl {scenario.name} seed {scenario.seed} planner {planner}: {'SUCCESS' if r.success else 'FAILED'}"
             f" ({r.onboard_outcome}, onboard exit {r.onboard_exit_code})"]
    if r.collision_event:
        c = r.collision_event
        lines.append(f"  COLLISION at t = {c['t_s']:.2f} s: {c['part_name']} vs {c['obstacle_name']} "
                     f"(alpha* = {c['alpha']:.3f})")
    else:
        lines.append("  collision: none (exact scale test on the autopilot's ground truth)")
    nav = r.nav_time_s
    lines.append(f"  goal reached: {r.reached_goal}" + (f" after {nav:.2f} s of tracking" if nav is not None else "")
                 + (f"; final distance {r.final_goal_distance_m:.2f} m" if r.final_goal_distance_m is not None
                    else "") + f"; landed: {r.landed}")
    lines.append(f"  flight time {r.flight_time_s:.1f} s (autopilot clock; the whole run took {r.wall_s:.1f} s)")
    lines.append(f"  cost {r.cost:.1f} (state {r.cost_state:.1f}, input {r.cost_input:.1f})")
    it, miss = r.loop_iterations or 0, r.deadline_misses or 0
    lines.append(f"  10 Hz loop: {miss}/{it} deadline misses ({100.0 * miss / max(it, 1):.2f} %)")
    gap = r.max_setpoint_gap_s
    lines.append("  max setpoint gap at the autopilot (OFFBOARD): " + (f"{gap:.3f} s" if gap is not None else "n/a"))
    if st.get("n"):
        lines.append(f"  solve time: n {st['n']}, median {1e3 * st['median']:.1f} ms, p95 {1e3 * st['p95']:.1f} ms, "
                     f"max {1e3 * st['max']:.1f} ms")
    return "\n".join(lines)

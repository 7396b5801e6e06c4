"""In-process closed loop: planner + plant in lockstep simulated time, with honest compute latency.

Timing model (all in simulated time; the plant steps at its own rate, 200 Hz by default, ``dt = 1/rate``):

- Planner ticks are at multiples of ``planner_period_s`` (0.1 s). At a tick where the planner is idle it is
  handed the ground-truth vehicle state at that instant (``VehicleState``: position, velocity, ZYX roll/pitch/yaw
  from the plant quaternion), the scenario reference and the obstacles inside the sensing box around the
  vehicle (``flightstack.planners.obstacle_select``; the paper's 20 x 20 x 6 m box).
- Its wall-clock compute time ``w`` (``time.perf_counter`` around ``plan()`` only) times ``compute_scale``
  (to emulate a slower onboard computer; 0 = an infinitely fast one) is the latency ``L``. The plan takes
  effect at the first plant step at or after ``t_tick + L``. Until then the previous plan stays in force.
- A plan with ``L > planner_period_s`` is a deadline overrun: the planner is busy, ticks that fall before the
  plan takes effect are skipped, and the next plan starts at the first tick at or after that time.
- At every plant step the plant's setpoint is the plan in force interpolated at the current time,
  ``plan.setpoint_at(t)`` (position, velocity, acceleration, yaw, yaw rate; after the plan's horizon it holds the
  last planned position). Before the first plan takes effect the vehicle holds the start position.
- A plan with status ``FAILED``, a malformed plan (shapes, non-finite numbers) or a planner exception never
  reaches the vehicle: the previous plan stays in force; each is counted (``status_counts``,
  ``rejected_plans``, ``planner_errors``) and logged, and the flight goes on.

Collision truth: the flown poses, at plant rate, of the robot's true shape (its convex parts) are checked against
all obstacles of the world with the exact scale test (``flightstack.collision.first_collision``: alpha* < 1
means collision). The poses flown since the last tick are checked at every planner tick (before the planner runs)
and at the end; on a collision the flight stops at that sample (unless ``stop_on_collision=False``) and records
time, part, obstacle and alpha*: no plan is computed after a collision.

Goal: reached when the 3-D distance to the goal is at most ``scenario.goal_tolerance_m`` (0.5 m by default); the
navigation time is the first such time; the flight stops there (unless ``stop_at_goal=False``).
Outcome: ``success`` (goal reached, no collision), ``collision``, or ``timeout`` (neither by ``max_time_s``,
default ``scenario.time_limit_s``).

Cost (the paper's navigation cost F; :mod:`sim.judge`, which SITL and the benchmark use too): the sum over
control steps ``t_k = k * planner_period_s`` up to the end of the flight of
``||s_k - s_ref_k||^2_{Q_s} + ||u_k - u_hover||^2_{Q_u}``, with
``s_k = (p, v, roll, pitch, yaw)`` the true plant state, ``s_ref_k = reference.window(t_k)`` (zero roll and pitch,
yaw error wrapped to (-pi, pi]), ``u_k`` the input the plan in force at ``t_k`` schedules for that instant
(hover before the first plan) and diagonal weights taken from the planner (``Q_s``, ``Q_u``, ``u_hover``
attributes of the planner or of its ``config``/``qp``), else ``cost_weights=`` given to :func:`fly`, else
:data:`DEFAULT_COST_WEIGHTS`. The result records the weights and where they came from. The input cost is measured
from hover, as the planners' QP does (``flightstack.solvers.state_qp``): with a raw thrust the constant g^2 term
would swamp the rest.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from flightstack.geometry import Polytope
from flightstack.plan_check import plan_problem
from flightstack.planners.obstacle_select import select_obstacles
from flightstack.types import Plan, PlanStatus, TrajectorySetpoint, VehicleState
from sim.collision_cause import attribute_collision
from sim.flight_result import FlightResult, PlanRecord
from sim.judge import (
    DEFAULT_COST_WEIGHTS,
    GRAVITY_MPS2,
    CollisionEvent,
    collision_event,
    navigation_cost,
    outcome_of,
    quat_wxyz_to_rotation,
    resolve_cost_weights,
    rpy_from_quat_wxyz,
)
from sim.world import Scenario

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_COST_WEIGHTS",
    "GRAVITY_MPS2",
    "CollisionEvent",
    "FlightResult",
    "LockstepError",
    "PlanRecord",
    "fly",
    "quat_wxyz_to_rotation",
    "rpy_from_quat_wxyz",
]

class LockstepError(ValueError):
    """Invalid arguments to :func:`fly` (the message names the argument, the value and what was expected)."""



def _scheduled_input(plan: Plan | None, t_s: float, u_hover: np.ndarray) -> np.ndarray:
    if plan is None:
        return u_hover
    k = int(math.floor((t_s - plan.t0_s) / plan.dt_s + 1e-9))
    if k >= plan.inputs.shape[0]:
        return u_hover  # beyond the horizon the setpoint holds position
    return np.asarray(plan.inputs[max(k, 0)], float)


def _positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise LockstepError(f"{name}: expected a number, got {value!r}") from None
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise LockstepError(f"{name}: expected a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def _default_plant(scenario: Scenario) -> Any:
    from sim.plant import RotorpyPlant

    return RotorpyPlant(seed=scenario.seed, rate_hz=200.0)


def _default_parts() -> list[Polytope]:
    from flightstack.geometry.robot import quadrotor_body

    return quadrotor_body()


# ------------------------------------------------------------------------------------------ the loop
def fly(
    scenario: Scenario,
    planner: Any,
    *,
    plant: Any = None,
    compute_scale: float = 1.0,
    planner_period_s: float = 0.1,
    max_time_s: float | None = None,
    record: Any = None,
    robot_parts: Sequence[Polytope] | None = None,
    stop_on_collision: bool = True,
    stop_at_goal: bool = True,
    sensing: bool = True,
    cost_weights: dict | None = None,
    warmup: bool = True,
) -> FlightResult:
    """Fly ``scenario`` with ``planner`` in lockstep simulated time (timing model: module docstring).

    Args:
        scenario: the world, start, goal and reference (:func:`sim.world.make_scenario`).
        planner: implements ``flightstack.planners.base.Planner`` (``plan(state, reference, obstacles)``,
            ``reset()``, ``name``).
        plant: a ``sim.plant.Plant`` (default ``RotorpyPlant(seed=scenario.seed, rate_hz=200)``); its rate is
            ``plant.rate_hz`` (or 1 / ``plant.dt_s``); ``reset`` is called with the start.
        compute_scale: multiplies the measured compute time (>= 0; 0 = zero latency).
        planner_period_s: planner tick period; a multiple of the plant step.
        max_time_s: simulated-time limit (default ``scenario.time_limit_s``).
        record: optional ``flightstack.record.recorder.FlightRecorder`` (duck-typed): obstacles, robot parts and
            reference once, the vehicle pose at about 50 Hz, each plan and its metrics at the time it takes
            effect, events (unused plans, collision, end of flight). Recorder failures are logged, never raised.
        robot_parts: the true robot shape for the collision truth (default ``quadrotor_body()``).
        stop_on_collision / stop_at_goal: end the flight at the first collision / when the goal is reached.
        sensing: hand the planner only obstacles inside ``scenario.sensing_box_m`` (else all of them).
        cost_weights: ``{"Q_s": (9,), "Q_u": (4,), "u_hover": (4,)}`` overriding the planner's weights.
        warmup: call ``planner.plan`` once on the initial state before the flight (untimed, its plan discarded,
            then ``planner.reset()``), as an onboard process is started before the mission: first-call costs
            (allocation, lazy imports, JIT) are not flown.

    Returns:
        FlightResult (``.save(dir)`` writes flight.json, trajectory.npz and world.json).

    Raises:
        LockstepError: invalid arguments (bad numbers, period not a multiple of the plant step, no planner).
    """
    wall0 = time.perf_counter()
    if not isinstance(scenario, Scenario):
        raise LockstepError(f"scenario: expected a sim.world.Scenario, got {type(scenario).__name__}")
    if not callable(getattr(planner, "plan", None)):
        raise LockstepError(f"planner: expected an object with plan(state, reference, obstacles), got "
                            f"{type(planner).__name__}")
    compute_scale = _positive("compute_scale", compute_scale, allow_zero=True)
    planner_period_s = _positive("planner_period_s", planner_period_s)
    max_time_s = scenario.time_limit_s if max_time_s is None else _positive("max_time_s", max_time_s)
    set_latency = getattr(planner, "set_latency_scale", None)
    if callable(set_latency):  # the clearance budget's latency part: the plan's latency is the scaled compute time
        set_latency(compute_scale)
    if plant is None:
        plant = _default_plant(scenario)
    rate_hz = float(getattr(plant, "rate_hz", 0.0) or 1.0 / float(plant.dt_s))
    dt = 1.0 / rate_hz
    spp_f = planner_period_s / dt
    spp = int(round(spp_f))
    if spp < 1 or abs(spp_f - spp) > 1e-6:
        raise LockstepError(f"planner_period_s: {planner_period_s} s is not a whole multiple of the plant step "
                            f"{dt} s ({rate_hz} Hz)")
    parts = list(_default_parts() if robot_parts is None else robot_parts)
    if not parts or not all(isinstance(q, Polytope) for q in parts):
        raise LockstepError("robot_parts: expected a non-empty list of Polytope")
    weights, weights_src = resolve_cost_weights(planner, cost_weights, LockstepError)

    obstacles = list(scenario.obstacles)
    goal = np.asarray(scenario.goal_enu_m, float)
    start = np.asarray(scenario.start_enu_m, float)
    yaw0 = float(scenario.reference.yaw_rad[0])
    ref = scenario.reference
    n_max = int(math.ceil(max_time_s / dt - 1e-9))
    planner_name = str(getattr(planner, "name", type(planner).__name__))

    st = plant.reset(start, yaw0)
    warmup_wall_s = None
    if warmup:
        # like an onboard process that is started (and has run its first solve) before the mission begins
        w0 = time.perf_counter()
        try:
            vs0 = VehicleState(t_s=0.0, pos_enu_m=np.asarray(st.pos_enu_m, float).copy(),
                               vel_enu_mps=np.asarray(st.vel_enu_mps, float).copy(),
                               rpy_rad=rpy_from_quat_wxyz(np.asarray(st.quat_wxyz, float)))
            vis0 = ([obstacles[j] for j in select_obstacles(obstacles, vs0.pos_enu_m, scenario.sensing_box_m,
                                                             max_count=None).indices] if sensing else obstacles)
            planner.plan(vs0, ref, vis0)
        except Exception as exc:
            logger.warning("planner warm-up call failed: %s: %s", type(exc).__name__, exc)
        warmup_wall_s = time.perf_counter() - w0
    if callable(getattr(planner, "reset", None)):
        planner.reset()

    ts: list[float] = []
    pos: list[np.ndarray] = []
    quat: list[np.ndarray] = []
    vel: list[np.ndarray] = []
    sp_pos: list[np.ndarray] = []
    plan_idx: list[int] = []
    plans: list[PlanRecord] = []
    plan_objs: list[Plan] = []
    current: Plan | None = None
    current_i = -1
    pending: tuple[int, Plan, int] | None = None  # (apply step, plan, record index)
    next_tick = 0
    reached = False
    nav_time: float | None = None
    collision: CollisionEvent | None = None
    collision_samples = 0
    checked = 0  # samples [0, checked) are collision-checked
    hold = TrajectorySetpoint.hold(start, yaw0)
    end_step = n_max

    def sample_time(k: int) -> float:
        return k / rate_hz

    def check_block(upto: int) -> CollisionEvent | None:
        """Collision-check samples [checked, upto]; returns the first collision (or None)."""
        nonlocal checked, collision_samples
        lo, hi = checked, upto + 1
        if hi <= lo:
            return None
        R = quat_wxyz_to_rotation(np.array(quat[lo:hi]))
        P = np.array(pos[lo:hi])
        ev = collision_event(parts, obstacles, R, P, sample_time, offset=lo)
        checked = hi
        if ev is None:
            return None
        if not stop_on_collision:
            # count colliding samples of this block (the test again on the rest, bounded by the block)
            collision_samples += 1
            rest = ev.step + 1
            while rest < hi:
                ev2 = collision_event(parts, obstacles, R[rest - lo:], P[rest - lo:], sample_time, offset=rest)
                if ev2 is None:
                    break
                collision_samples += 1
                rest = ev2.step + 1
        return ev

    def call_record(method: str, *args: Any, **kwargs: Any) -> None:
        fn = getattr(record, method, None) if record is not None else None
        if fn is None:
            return
        try:
            fn(*args, **kwargs)
        except Exception:  # a recorder must never end a flight
            logger.exception("record.%s failed", method)

    record_every = max(1, int(round(rate_hz / 50.0)))  # vehicle pose to the recorder at about 50 Hz
    n_overruns = 0
    call_record("log_obstacles", obstacles)
    call_record("log_robot_parts", parts)
    call_record("log_reference", np.asarray(ref.pos_enu_m, float))

    n = 0
    while True:
        t = n / rate_hz
        # ground-truth sample n (state at t)
        ts.append(t)
        pos.append(np.asarray(st.pos_enu_m, float).copy())
        q = np.asarray(st.quat_wxyz, float)
        quat.append(q / np.linalg.norm(q))
        vel.append(np.asarray(st.vel_enu_mps, float).copy())
        if n % record_every == 0:
            call_record("log_vehicle", t, pos[-1], quat[-1])

        # a pending plan takes effect
        if pending is not None and n >= pending[0]:
            _, current, current_i = pending
            pending = None
        # collision truth up to now, before the planner may run on this sample
        if n % spp == 0 and n > 0:
            ev = check_block(n)
            if ev is not None and collision is None:
                collision = ev
                if stop_on_collision:
                    end_step = ev.step
                    sp = current.setpoint_at(t) if current is not None else hold  # sample n's row, not flown
                    sp_pos.append(np.array(sp.pos_enu_m, float))
                    plan_idx.append(current_i)
                    break
        # planner tick
        if n == next_tick and pending is None:
            vs = VehicleState(t_s=t, pos_enu_m=pos[-1].copy(), vel_enu_mps=vel[-1].copy(),
                              rpy_rad=rpy_from_quat_wxyz(quat[-1]))
            if sensing:
                sel = select_obstacles(obstacles, pos[-1], scenario.sensing_box_m, max_count=None)
                visible = [obstacles[j] for j in sel.indices]
            else:
                visible = list(obstacles)
            err_msg = ""
            plan = None
            w0 = time.perf_counter()
            try:
                plan = planner.plan(vs, ref, visible)
            except Exception as exc:  # never crash the flight loop on a planner failure
                err_msg = f"{type(exc).__name__}: {exc}"
            wall = time.perf_counter() - w0
            latency = wall * compute_scale
            apply_step = n + int(math.ceil(latency / dt - 1e-9))
            nxt = int(math.ceil(apply_step / spp)) * spp
            if nxt <= n:
                nxt = n + spp
            n_skip = nxt // spp - n // spp - 1
            next_tick = nxt
            overrun = latency > planner_period_s
            if err_msg:
                status, problem = "ERROR", err_msg
                logger.warning("planner error at t=%.2f s: %s", t, err_msg)
            else:
                problem = plan_problem(plan, check_inputs=True)
                valid_status = isinstance(plan, Plan) and plan.status in {int(s) for s in PlanStatus}
                status = PlanStatus(plan.status).name if valid_status else "REJECTED"
                if problem is not None and status != PlanStatus.FAILED.name:
                    status = "REJECTED"
                    logger.warning("plan rejected at t=%.2f s: %s", t, problem)
            applied = problem is None
            idx = len(plans)
            plans.append(PlanRecord(
                index=idx, t_start_s=t, solve_time_s=wall, latency_s=latency, t_apply_s=apply_step / rate_hz,
                status=status, applied=applied, overrun=overrun,
                iterations=int(getattr(plan, "iterations", 0) or 0) if plan is not None else 0,
                min_alpha=float(getattr(plan, "min_alpha", math.inf)) if isinstance(plan, Plan) else math.inf,
                n_obstacles=len(visible), ticks_skipped=n_skip,
                message=problem or (plan.message if isinstance(plan, Plan) else ""),
            ))
            if applied:
                plan_objs.append(plan)
                call_record("log_plan", apply_step / rate_hz, plan)
            n_overruns += int(overrun)
            call_record("log_metrics", apply_step / rate_hz, plan if applied else None,
                        deadline_misses=n_overruns, extra={"lockstep/latency_s": latency,
                                                           "lockstep/solve_time_s": wall})
            if not applied:
                call_record("log_event", t, f"plan {idx} not used: {status}: {problem}", "WARN")
            if applied:
                if apply_step <= n:
                    current, current_i = plan, idx
                else:
                    pending = (apply_step, plan, idx)
        # setpoint in force during [t, t + dt)
        sp = current.setpoint_at(t) if current is not None else hold
        plant.set_setpoint(sp)
        sp_pos.append(np.array(sp.pos_enu_m, float))
        plan_idx.append(current_i)
        # goal
        if not reached and float(np.linalg.norm(pos[-1] - goal)) <= scenario.goal_tolerance_m:
            reached, nav_time = True, t
        stop = (reached and stop_at_goal) or n >= n_max
        if stop:
            ev = check_block(n)
            if ev is not None and collision is None:
                collision = ev
                if stop_on_collision:
                    end_step = ev.step
                    break
        if stop:
            end_step = n
            break
        st = plant.step(dt)
        n += 1

    K = end_step + 1
    if collision is not None and nav_time is not None and nav_time > collision.t_s and stop_on_collision:
        reached, nav_time = False, None  # the flight ended at the collision
    t_end = ts[K - 1]
    kept = [r for r in plans if r.t_start_s <= t_end]
    errors = sum(r.status == "ERROR" for r in kept)
    rejected = sum(r.status == "REJECTED" for r in kept)
    cost_s, cost_u = _navigation_cost(ts[:K], pos[:K], vel[:K], quat[:K], plan_idx[:K], plans, plan_objs, ref,
                                      weights, spp, planner_period_s)
    outcome = outcome_of(collision is not None, reached)
    cause = None
    if collision is not None:
        by_record = _plans_by_record(plans, plan_objs)
        k = min(collision.step, K - 1)
        ci = int(plan_idx[k])
        cause = attribute_collision(collision, by_record.get(ci), plans[ci] if 0 <= ci < len(plans) else None,
                                    parts, obstacles, pos[k], vel[k])
    final = pos[K - 1]
    if collision is not None:
        call_record("log_event", collision.t_s, f"collision: {collision.part_name} vs {collision.obstacle_name} "
                    f"(alpha* {collision.alpha:.3f})", "ERROR")
    call_record("log_event", t_end, f"flight ended: {outcome}", "INFO")
    result = FlightResult(
        scenario=scenario.name, seed=scenario.seed, planner=planner_name, outcome=outcome, reached_goal=reached,
        nav_time_s=nav_time, collision=collision, flight_time_s=t_end, cost=cost_s + cost_u, cost_state=cost_s,
        cost_input=cost_u, cost_weights={k: [float(x) for x in v] for k, v in weights.items()},
        cost_weights_source=weights_src, compute_scale=compute_scale, planner_period_s=planner_period_s,
        plant_rate_hz=rate_hz, plans=kept, deadline_overruns=sum(r.overrun for r in kept),
        skipped_ticks=sum(r.ticks_skipped for r in kept), planner_errors=errors, rejected_plans=rejected,
        final_pos_enu_m=final.copy(),
        final_goal_distance_m=float(np.linalg.norm(final - goal)), t_s=np.array(ts[:K]),
        pos_enu_m=np.array(pos[:K]), quat_wxyz=np.array(quat[:K]), vel_enu_mps=np.array(vel[:K]),
        setpoint_pos_enu_m=np.array(sp_pos[:K]), plan_index=np.array(plan_idx[:K], dtype=np.int64),
        obstacles=obstacles, robot_parts=parts, goal_enu_m=goal.copy(), goal_tolerance_m=scenario.goal_tolerance_m,
        start_enu_m=start.copy(), bounds_enu_m=np.asarray(scenario.bounds_enu_m, float).copy(),
        reference_t_s=np.asarray(ref.t_s, float).copy(), reference_pos_enu_m=np.asarray(ref.pos_enu_m, float).copy(),
        wall_time_s=time.perf_counter() - wall0, collision_samples=collision_samples, collision_cause=cause,
        options={"stop_on_collision": stop_on_collision, "stop_at_goal": stop_at_goal, "sensing": sensing,
                 "sensing_box_m": list(scenario.sensing_box_m), "max_time_s": max_time_s, "warmup": warmup,
                 "warmup_wall_s": warmup_wall_s},
    )
    logger.info("flight %s/%d with %s: %s in %.2f s simulated (%.1f s wall)", scenario.name, scenario.seed,
                planner_name, outcome, result.flight_time_s, result.wall_time_s)
    return result




def _plans_by_record(plans: list[PlanRecord], plan_objs: list[Plan]) -> dict[int, Plan]:
    """The applied plans by their record index."""
    applied = [r.index for r in plans if r.applied]
    return dict(zip(applied, plan_objs, strict=True))


def _navigation_cost(ts: list[float], pos: list[np.ndarray], vel: list[np.ndarray], quat: list[np.ndarray],
                     plan_idx: list[int], plans: list[PlanRecord], plan_objs: list[Plan], ref: Any,
                     weights: dict[str, np.ndarray], spp: int, period: float) -> tuple[float, float]:
    """The judge's navigation cost (:func:`sim.judge.navigation_cost`) over the control steps of the flown samples,
    with the input each step's plan in force scheduled for it."""
    by_record = _plans_by_record(plans, plan_objs)
    steps = range(0, len(ts), spp)
    inputs = [_scheduled_input(by_record.get(int(plan_idx[n])), ts[n], weights["u_hover"]) for n in steps]
    return navigation_cost([ts[n] for n in steps], [pos[n] for n in steps], [vel[n] for n in steps],
                           [quat[n] for n in steps], inputs, ref, weights, period)

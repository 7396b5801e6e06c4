"""The onboard process: MAVLink link, 10 Hz MPC loop, setpoint streamer, state machine, failsafes.

Threads: the commander's reader/ticker (telemetry, heartbeats), the setpoint streamer (>= 20 Hz, sends the
latest plan interpolated in time), a command worker (arm / mode / land commands wait for their ACK there,
never in the loop), the recorder's worker, and the main loop here:

    every 1/loop_hz (absolute schedule; an overrun skips slots and counts a deadline miss):
        observe (telemetry snapshot, link/telemetry ages, obstacle freshness, last plan verdict)
        decision = state_machine.step(observation)
        apply it (streamer source, mission clock, commands to the worker, events to log/recorder/sd_notify)
        if decision.run_planner: plan from the latest state, check it, hand it to the streamer
        sd_notify WATCHDOG=1

Mission time (the reference's time axis) runs only while tracking (:class:`MissionClock`); plans are
computed and interpolated in it. ``VehicleState.t_s`` is the mission time at which the state was measured.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from typing import Any

import numpy as np

from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorModel
from flightstack.onboard.braking import hold_reference, propagated_state
from flightstack.onboard.command_worker import CommandWorker
from flightstack.onboard.config import OnboardConfig
from flightstack.onboard.landing import LandingSpot, onboard_landing_spot
from flightstack.onboard.link_loss_guard import DriftModel, plan_feedforward_scales
from flightstack.onboard.mission import Mission, load_mission
from flightstack.onboard.obstacle_sources import StaticObstacles, ZenohObstacles
from flightstack.onboard.publishers import BusPublishers, open_bus_session
from flightstack.onboard.sdnotify import SdNotifier
from flightstack.onboard.state_machine import Decision, MissionStateMachine, Observation, Phase
from flightstack.onboard.streamer import SetpointStreamer
from flightstack.onboard.summary import SUMMARY_SCHEMA, plan_record, process_summary, write_summary
from flightstack.onboard.timing import LoopStats, MissionClock, PeriodicSchedule
from flightstack.plan_check import plan_problem
from flightstack.planners.base import obstacle_snapshot
from flightstack.planners.registry import make_planner
from flightstack.planners.safety import PartsPack
from flightstack.rotations import euler_zyx_from_quat
from flightstack.types import Plan, PlanStatus, TrajectorySetpoint, VehicleState

logger = logging.getLogger(__name__)

# Re-exported for the commands and tests that import them from here.
__all__ = ["SUMMARY_SCHEMA", "BusPublishers", "CommandWorker", "OnboardProcess", "StaticObstacles", "ZenohObstacles",
           "hold_reference", "make_planner_from_config", "open_bus_session", "plan_problem", "rpy_from_quat_wxyz"]


def make_planner_from_config(name: str, options: dict[str, Any]) -> Any:
    """``registry.make_planner(name, **options)``; the clearance budget's latency = the measured compute time."""
    planner = make_planner(name, **options)
    getattr(planner, "set_latency_scale", lambda _s: None)(1.0)
    return planner


rpy_from_quat_wxyz = euler_zyx_from_quat  # ZYX (roll, pitch, yaw) of a body FLU -> world ENU quaternion (w, x, y, z)


class OnboardProcess:
    """Everything the onboard process runs; :meth:`run` blocks until the mission ends or a stop request.

    Args:
        cfg: the validated configuration.
        mission: the mission (default: ``cfg.mission.file``).
        planner: a planner instance (default: ``make_planner(cfg.planner.name, **cfg.planner.options)``).
        environ: environment for sd_notify (default ``os.environ``).
    """

    def __init__(self, cfg: OnboardConfig, *, mission: Mission | None = None, planner: Any = None,
                 environ: dict[str, str] | None = None) -> None:
        self.cfg = cfg
        self.mission = mission if mission is not None else load_mission(cfg.resolve_path(cfg.mission.file))
        self.planner = planner if planner is not None else make_planner_from_config(cfg.planner.name,
                                                                                   dict(cfg.planner.options))
        self.notifier = SdNotifier(environ, enabled=cfg.systemd.notify)
        self.sm = MissionStateMachine(cfg, landing_spot=self.landing_spot)
        self.clock = MissionClock()
        self.stats = LoopStats(period_s=1.0 / cfg.timing.loop_hz)
        self.stop_requests = 0
        self._stop_signals: list[str] = []  # appended by the signal handler, logged by the loop
        self._stop_logged = 0
        self._stop_event = threading.Event()
        self.conn: Any = None
        self.commander: Any = None
        self.streamer: SetpointStreamer | None = None
        self.worker: CommandWorker | None = None
        self.obstacle_source: Any = None
        self.fleet: Any = None  # FleetObstacles (fleet.enabled): the other vehicles' plans as moving obstacles
        self.bus_session: Any = None
        self.bus: BusPublishers | None = None
        self.recorder: Any = None
        self.plan: Plan | None = None
        self._plan_obstacles: list = []  # the obstacles self.plan was planned among
        self.plan_ok: bool | None = None
        self.plan_records: list[dict[str, Any]] = []
        self.events: list[tuple[float, str]] = []
        self.n_plan_rejected = 0
        self.n_plan_fallback = 0
        self.n_planner_errors = 0
        self.n_guard_cut = 0  # plans whose feed-forward the link-loss guard cut somewhere
        self.stats_guard_s: list[float] = []  # link-loss guard compute time per plan
        self._guard_ctx: tuple[PartsPack, QuadrotorModel, DriftModel] | None = None
        self._ground_z: float | None = None
        self._first_tel_s: float | None = None
        self._last_t_boot = math.nan
        self._t_boot_changed = time.monotonic()
        self._track_wall_t0: float | None = None  # time.time() at mission time 0
        self._track_mono_t0: float | None = None  # time.monotonic() at mission time 0
        self._t_start = time.monotonic()
        self.exit_code: int | None = None
        self.warm_up_s = math.nan
        self.n_tick_errors = 0
        self._consecutive_tick_errors = 0
        self.boot_offset_s: float | None = None  # monotonic time of the autopilot's boot (time_boot_ms = 0)

    # -- lifecycle -------------------------------------------------------------------------------------
    def request_stop(self, signum: int | None = None, frame: Any = None) -> None:
        """SIGTERM/SIGINT handler: the state machine finishes cleanly (hold, then land or hand back).

        Only counts (an int increment and a list append, no locks): logging here could deadlock when the signal
        interrupts the main thread inside a logging call. :meth:`_log_stop_requests` logs from the loop."""
        self._stop_signals.append(signal.Signals(signum).name if signum else "call")
        self.stop_requests += 1

    def _log_stop_requests(self) -> None:
        while self._stop_logged < len(self._stop_signals):
            self._stop_logged += 1
            logger.warning("stop requested (%s, #%d)", self._stop_signals[self._stop_logged - 1], self._stop_logged)

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self.request_stop)
            signal.signal(signal.SIGINT, self.request_stop)

    def warm_up(self) -> float:
        """One throw-away solve at the reference start (allocations, JIT, CUDA context) before flight."""
        ref = self.mission.reference
        state = VehicleState(t_s=0.0, pos_enu_m=np.array(ref.pos_enu_m[0], float), vel_enu_mps=np.zeros(3),
                             rpy_rad=np.array([0.0, 0.0, float(ref.yaw_rad[0])]))
        w0 = time.perf_counter()
        try:
            self.planner.plan(state, ref, list(self.mission.obstacles))
        except Exception as exc:  # noqa: BLE001 - reported; the flight loop handles planner errors itself
            logger.warning("planner warm-up failed: %s: %s", type(exc).__name__, exc)
        if callable(getattr(self.planner, "reset", None)):
            self.planner.reset()
        return time.perf_counter() - w0

    def open(self) -> None:
        """Open the link, start the threads (streamer, commander, worker, recorder, obstacles)."""
        from flightstack.link.commander import Commander
        from flightstack.link.connection import MavlinkConnection
        from flightstack.link.profiles import profile_for

        lc = self.cfg.link
        self.conn = MavlinkConnection(lc.url, source_system=lc.source_system, source_component=lc.source_component,
                                      allow_non_loopback=lc.allow_non_loopback)
        self.commander = Commander(self.conn, profile=profile_for(lc.autopilot), target_system=lc.target_system,
                                   target_component=lc.target_component, heartbeat_hz=lc.heartbeat_hz)
        self.commander.start()
        self.streamer = SetpointStreamer(self.commander.send_trajectory_setpoint, self.cfg.timing.setpoint_hz)
        self.streamer.start()
        self.worker = CommandWorker(self._execute)
        self.worker.start()
        fleet = self.cfg.fleet
        if self.cfg.obstacles.source == "zenoh" or self.cfg.obstacles.publish or fleet.enabled:
            self.bus_session = open_bus_session(self.cfg)
        if self.cfg.obstacles.publish or fleet.enabled:
            self.bus = BusPublishers(self.bus_session, self.cfg.vehicle.name)
        if fleet.enabled:
            from flightstack.bus import FleetView
            from flightstack.onboard.fleet_obstacles import FleetObstacles

            self.fleet = FleetObstacles(FleetView(self.bus_session, topics=("state", "plan"),
                                                  exclude=self.cfg.vehicle.name),
                                        half_width_m=fleet.vehicle_half_width_m,
                                        half_height_m=fleet.vehicle_half_height_m, max_age_s=fleet.max_plan_age_s,
                                        margin_m=fleet.vehicle_margin_m)
        if self.cfg.obstacles.source == "zenoh":
            self.obstacle_source = ZenohObstacles(self.cfg, self.bus_session)
        else:
            self.obstacle_source = StaticObstacles(self.mission.obstacles)
        if self.cfg.record.rrd_path:
            try:
                from flightstack.record import FlightRecorder

                self.recorder = FlightRecorder(self.cfg.resolve_path(self.cfg.record.rrd_path))
                from flightstack.geometry.robot import quadrotor_body

                self.recorder.log_robot_parts(getattr(self.planner, "parts", None) or quadrotor_body())
                if self._obstacles_static():  # else: what the planner gets, logged per plan (run_planner)
                    self.recorder.log_obstacles(self.mission.obstacles)
                self.recorder.log_reference(self.mission.reference.pos_enu_m)
            except Exception as exc:  # noqa: BLE001 - recording is never worth a flight
                logger.warning("recording disabled: %s", exc)
                self.recorder = None

    def close(self) -> None:
        for name, fn in (("streamer", lambda: self.streamer and self.streamer.stop()),
                         ("worker", lambda: self.worker and self.worker.stop()),
                         ("commander", lambda: self.commander and self.commander.close()),
                         ("obstacles", lambda: self.obstacle_source and self.obstacle_source.close()),
                         ("fleet", lambda: self.fleet and self.fleet.close()),
                         ("bus", lambda: self.bus and self.bus.close()),
                         ("bus session", lambda: self.bus_session and self.bus_session.close()),
                         ("recorder", lambda: self.recorder and self.recorder.close())):
            try:
                fn()
            except Exception as exc:  # noqa: BLE001
                logger.warning("closing %s failed: %s", name, exc)
        self.notifier.close()

    # -- commands --------------------------------------------------------------------------------------
    def _execute(self, cmd: tuple) -> str:
        from flightstack.link.profiles import FlightMode

        c = self.commander
        kind = cmd[0]
        if kind == "set_mode":
            mode = {"offboard": FlightMode.OFFBOARD, "hold": FlightMode.HOLD, "land": FlightMode.LAND}[cmd[1]]
            r = c.set_mode(mode, timeout_s=0.5)
        elif kind == "arm":
            if c.telemetry().in_air:
                return "refused: vehicle in the air"  # belt and braces: never arm in flight
            r = c.arm(timeout_s=0.5)
        elif kind == "land":
            r = c.land(timeout_s=0.5)
        elif kind == "takeoff":
            if self.cfg.link.autopilot != "ardupilot":
                return "offboard climb (no takeoff command for PX4)"
            r = c.takeoff(float(cmd[1]), timeout_s=0.5)
        else:
            return f"unknown command {cmd}"
        if not r.accepted:
            self._event(f"command {cmd} {r.result_name}", "WARN")
        return r.result_name

    # -- observation -----------------------------------------------------------------------------------
    def observe(self, now: float) -> tuple[Observation, Any]:
        from flightstack.link.profiles import FlightMode, LandedState

        tel = self.commander.telemetry()
        if math.isfinite(tel.stamp_s) and math.isfinite(tel.t_boot_s) and tel.t_boot_s > 0:
            off = tel.stamp_s - tel.t_boot_s  # >= the true offset (arrival after sending)
            if self.boot_offset_s is None or off < self.boot_offset_s:
                self.boot_offset_s = off
        lc = self.cfg.link
        link_ok = tel.heartbeat_age_s < lc.link_timeout_s
        finite = bool(np.all(np.isfinite(tel.pos_enu_m)) and np.all(np.isfinite(tel.quat_wxyz)))
        # Fresh means: arriving, and the autopilot's own sample time moving on (a stuck estimator or a link
        # replaying old packets keeps arriving with the same time_boot_ms).
        if tel.t_boot_s != self._last_t_boot:
            self._last_t_boot, self._t_boot_changed = tel.t_boot_s, now
        sample_age = now - self._t_boot_changed if math.isfinite(tel.t_boot_s) else 0.0
        telemetry_ok = finite and max(tel.position_age_s, tel.attitude_age_s, sample_age) < lc.telemetry_timeout_s
        pos = tuple(float(v) for v in tel.pos_enu_m) if finite else None
        if pos is not None and not tel.armed and telemetry_ok:
            self._ground_z = pos[2]
        if telemetry_ok and self._first_tel_s is None:
            self._first_tel_s = now
        landed_known = tel.landed_state != LandedState.UNDEFINED or (
            self._first_tel_s is not None and now - self._first_tel_s > 2.0)
        if tel.landed_state != LandedState.UNDEFINED:
            in_air = tel.in_air
        else:
            in_air = bool(tel.armed and pos is not None and pos[2] > (self._ground_z or 0.0) + 0.3)
        yaw = tel.yaw_rad if finite else 0.0
        vel = np.asarray(tel.vel_enu_mps, float)
        speed = float(np.linalg.norm(vel)) if finite and np.all(np.isfinite(vel)) else None
        goal_reached = mission_over = False
        if pos is not None and self.sm.phase == Phase.TRACK:
            goal_reached = float(np.linalg.norm(np.asarray(pos) - self.mission.goal_enu_m)) <= \
                self.cfg.mission.goal_tolerance_m
            mission_over = self.clock.now() > self.mission_limit_s()
        self._log_stop_requests()
        # without fresh telemetry, the plan in force propagated to now stands for the vehicle (holds, braking)
        prop = propagated_state(self.plan, self.clock.at(now)) if not telemetry_ok and self.streamer.mode == "plan" \
            else None
        obs = Observation(
            now_s=now, link_ok=link_ok, telemetry_ok=telemetry_ok, armed=tel.armed, in_air=in_air,
            offboard=tel.mode == FlightMode.OFFBOARD, autopilot_hold=tel.mode in (FlightMode.HOLD, FlightMode.BRAKE),
            landing=tel.mode in (FlightMode.LAND, FlightMode.RTL) or tel.landed_state == LandedState.LANDING,
            mode=tel.mode.name, landed_known=landed_known, pos_enu_m=pos, speed_mps=speed,
            autopilot_in_air=(None if tel.landed_state == LandedState.UNDEFINED
                              else tel.landed_state == LandedState.IN_AIR),
            yaw_rad=float(yaw) if math.isfinite(yaw) else 0.0,
            plan_pos_enu_m=None if prop is None else tuple(float(v) for v in prop.pos_enu_m),
            plan_speed_mps=None if prop is None else float(np.linalg.norm(prop.vel_enu_mps)),
            obstacles_ok=self.obstacle_source.fresh(), plan_ok=self.plan_ok, goal_reached=goal_reached,
            mission_over=mission_over, stop_requests=self.stop_requests, takeoff_result=self._takeoff_result(),
            needs_prestream=getattr(self.commander.profile, "needs_setpoint_stream_before_offboard", True))
        self.plan_ok = None
        return obs, tel

    def mission_limit_s(self) -> float:
        """The mission time limit now: the configured one (0: the mission file's) plus the reference time the
        planner's pace lost since the clock (re)started (late plans, the clearance: a slowed vehicle is not landed
        short; the latest plan's ``reference_pace_loss_s``, the planner is reset with the clock)."""
        v = self.plan.info.get("reference_pace_loss_s") if self.plan is not None and self.plan.info else None
        loss = float(v) if isinstance(v, int | float) and math.isfinite(v) and v > 0 else 0.0
        return (self.cfg.mission.time_limit_s or self.mission.time_limit_s) + loss

    def _takeoff_result(self) -> str:
        """The result of the last takeoff command carried out ("" before any)."""
        return self.worker.last_result.get("takeoff", "") if self.worker is not None else ""

    # -- decision --------------------------------------------------------------------------------------
    def apply(self, d: Decision, obs: Observation) -> None:
        if d.mission_start == "zero":
            self.clock.start(0.0)
            self._track_wall_t0 = time.time()
            self._track_mono_t0 = time.monotonic()
            self.plan = None
            if callable(getattr(self.planner, "reset", None)):
                self.planner.reset()
        elif d.mission_start == "nearest" and obs.pos_enu_m is not None:
            t = self.mission.nearest_time_s(np.asarray(obs.pos_enu_m))
            self.clock.start(t)
            self._track_wall_t0 = time.time() - t
            self._track_mono_t0 = time.monotonic() - t
            self._event(f"resuming the mission at t = {t:.1f} s (nearest reference point)")
            # the vehicle was held by a failsafe: the old plan and the planner's warm start describe a past state
            self.plan = None
            if callable(getattr(self.planner, "reset", None)):
                self.planner.reset()
        if d.clock_running:
            self.clock.start()
        else:
            self.clock.pause()
        st = self.streamer
        if d.stream == "none":
            st.stop_sending()
        elif d.stream == "hold" and d.setpoint is not None:
            st.set_hold(d.setpoint)
        elif d.stream == "plan" and st.mode != "plan":
            fresh = self.plan is not None and abs(self.clock.now() - self.plan.t0_s) < 1.0
            if fresh:
                if self.plan.feedforward_scale is None:  # computed during a hold: not guarded yet
                    self._guard_feedforward(self.plan, self._plan_obstacles)
                st.set_plan(self.plan, self.clock.at)
            elif obs.pos_enu_m is not None:
                st.set_hold(TrajectorySetpoint.hold(np.asarray(obs.pos_enu_m), obs.yaw_rad))
        for cmd in d.commands:
            if cmd[0] == "arm" and obs.in_air:
                self._event("refusing to arm: the vehicle is in the air", "ERROR")
                continue
            if cmd[0] == "takeoff":
                self._set_planner_floor()
            self.worker.submit(cmd)
        for e in d.events:
            self._event(e, "WARN" if self.sm.phase == Phase.FAILSAFE else "INFO")

    def _set_planner_floor(self) -> None:
        """Put the planner's floor on the ground the vehicle takes off from (the estimate while it stood
        disarmed), so no plan goes below ``ground_clearance_m`` over it; planners without a floor are left."""
        setter, below = getattr(self.planner, "set_ground_z", None), getattr(self.planner, "ground_z_below", None)
        if self._ground_z is None or not (callable(setter) and callable(below)):
            return
        ground = below(self._ground_z)
        setter(ground)
        self._event(f"planner floor: ground at z = {ground:.2f} m (estimate before takeoff)")

    def _event(self, text: str, level: str = "INFO") -> None:
        t = time.monotonic() - self._t_start
        self.events.append((t, text))
        logger.log(logging.WARNING if level in ("WARN", "ERROR") else logging.INFO, "%s", text)
        if self.recorder is not None:
            self.recorder.log_event(t, text, level)

    # -- landing ---------------------------------------------------------------------------------------
    def landing_spot(self, pos_enu_m: tuple[float, float, float], sigma_enu_m: Any = None) -> LandingSpot:
        """:func:`~flightstack.onboard.landing.onboard_landing_spot` from ``pos_enu_m`` among the mission's and the
        latest received obstacles; ``sigma_enu_m (3,)``: the estimate's standard deviations (None: the telemetry's)."""
        if sigma_enu_m is None and self.commander is not None:
            sigma_enu_m = getattr(self.commander.telemetry(), "pos_sigma_enu_m", None)
        received = self.obstacle_source.obstacles() if self.obstacle_source is not None else []
        mission = [o for o in self.mission.obstacles if isinstance(o, Polytope)]
        return onboard_landing_spot(self.planner, [*mission, *received], pos_enu_m, self.cfg.mission,
                                    self._ground_z or 0.0, sigma_enu_m)

    # -- planning --------------------------------------------------------------------------------------
    def run_planner(self, tel: Any, *, send: bool = True, hold_at: TrajectorySetpoint | None = None,
                    freeze_obstacles: bool = False, propagate: bool = False) -> None:
        """Plan from the latest state; hand a usable plan to the streamer when ``send``.

        ``hold_at``: plan towards holding there (its position and yaw, zero velocity) instead of following the
        mission's reference (braking after a stop request or stale obstacle data). ``freeze_obstacles``: plan among
        the obstacles of the last applied plan (stale data: the source may have dropped expired ones) instead of
        the source's current ones. ``propagate``: plan from the plan in force propagated to now instead of the
        telemetry (a telemetry timeout)."""
        sig = getattr(tel, "pos_sigma_enu_m", None)  # ODOMETRY's (non-finite: the planner's configured ones)
        if propagate:  # the last fix's sigma stays; the tracking part of the clearance covers the rest
            state = propagated_state(self.plan, self.clock.at(time.monotonic()), sig)
            if state is None:
                return
            t_state, wall_state = state.t_s, time.time()
        else:
            if not (np.all(np.isfinite(tel.pos_enu_m)) and np.all(np.isfinite(tel.quat_wxyz))):
                return
            t_state = self.clock.at(tel.stamp_s if math.isfinite(tel.stamp_s) else time.monotonic())
            state = VehicleState(t_s=t_state, pos_enu_m=np.array(tel.pos_enu_m, float),
                                 vel_enu_mps=np.nan_to_num(np.array(tel.vel_enu_mps, float)),
                                 rpy_rad=rpy_from_quat_wxyz(tel.quat_wxyz), pos_sigma_enu_m=sig)
            # bus (wall) time of the state: other vehicles' plans are placed on our planner time axis by it
            wall_state = time.time() - (time.monotonic() - tel.stamp_s) if math.isfinite(tel.stamp_s) else time.time()
        frozen = freeze_obstacles and self.plan is not None
        obstacles = list(self._plan_obstacles) if frozen else self.planner_obstacles(t_state, wall_state)
        w0 = time.perf_counter()
        plan, err = None, ""
        try:
            reference = self.mission.reference if hold_at is None else hold_reference(hold_at, t_state)
            plan = self.planner.plan(state, reference, obstacles)
        except Exception as exc:  # noqa: BLE001 - the loop never dies on a planner exception
            err = f"{type(exc).__name__}: {exc}"
            self.n_planner_errors += 1
            logger.exception("planner raised")
        solve_s = time.perf_counter() - w0
        self.stats.solve_s.append(solve_s)
        problem = err or plan_problem(plan, self.cfg.planner.min_plan_alpha)
        if problem is None and send and self.fleet is not None and self.cfg.fleet.avoid_vehicles and not frozen:
            problem = self.fleet.recheck(self.planner, plan, state, obstacles, t_state, wall_state)  # others' news
        if err:
            status = "ERROR"
        elif isinstance(plan, Plan) and plan.status in {int(x) for x in PlanStatus}:
            status = PlanStatus(plan.status).name
            if problem is not None and plan.status != PlanStatus.FAILED:
                status = "REJECTED"
        else:
            status = "REJECTED"
        if problem is None:
            self.plan = plan
            self._plan_obstacles = obstacles
            if send:  # the guard is for streamed plans only (in a hold the plans are computed, not sent)
                self._guard_feedforward(plan, obstacles)
                self.streamer.set_plan(plan, self.clock.at)
                if self.bus is not None:
                    self.bus.publish_plan(plan, wall_state)
            fallback = PlanStatus(plan.status).is_fallback
            self.n_plan_fallback += int(fallback)
            self.plan_ok = not fallback
        else:
            self.n_plan_rejected += 1
            self.plan_ok = False
            if self.n_plan_rejected <= 5 or self.n_plan_rejected % 50 == 0:
                logger.warning("plan not sent (%d so far): %s", self.n_plan_rejected, problem)
        self.plan_records.append(plan_record(plan, problem, t_state, solve_s, status, send))
        if self.recorder is not None:
            t_rec = time.monotonic() - self._t_start
            if not self._obstacles_static():  # the obstacles the planner got (moving ones where they were then)
                self.recorder.log_obstacles([obstacle_snapshot(o, t_state) for o in obstacles], t_rec)
            if problem is None:
                self.recorder.log_plan(t_rec, plan)
            self.recorder.log_metrics(t_rec, plan if isinstance(plan, Plan) else None,
                                      deadline_misses=self.stats.n_deadline_misses,
                                      setpoint_gap_s=self.streamer.max_gap_s,
                                      extra={"solve_time_s/loop": solve_s, "mission_time_s": t_state})

    def _guard_feedforward(self, plan: Plan, obstacles: list) -> None:
        """Link-loss guard (failsafe.link_loss_guard): sets ``plan.feedforward_scale`` so that the autopilot, flying
        any one streamed setpoint frozen after a link loss, does not drift into an obstacle. Never raises."""
        fc = self.cfg.failsafe
        if not fc.link_loss_guard or not obstacles:
            return
        try:
            if self._guard_ctx is None:
                parts = getattr(self.planner, "parts", None) or quadrotor_body()
                model = getattr(self.planner, "model", None)
                if not isinstance(model, QuadrotorModel):
                    model = QuadrotorModel(dt_s=plan.dt_s)
                drift = DriftModel(vel_s=fc.link_loss_drift_vel_s, acc_s2=fc.link_loss_drift_acc_s2,
                                   duration_s=fc.link_loss_drift_duration_s,
                                   max_speed_mps=fc.link_loss_guard_max_speed_mps)
                self._guard_ctx = (PartsPack.from_parts(parts), model, drift)
            pack, model, drift = self._guard_ctx
            w0 = time.perf_counter()
            scale = plan_feedforward_scales(plan, pack, model, obstacles, drift)
            self.stats_guard_s.append(time.perf_counter() - w0)
        except Exception:  # noqa: BLE001 - the loop never dies on the guard; no feed-forward is the safe side
            logger.exception("link-loss guard failed: streaming this plan without feed-forward")
            scale = np.zeros((np.asarray(plan.states).shape[0], 2))
        plan.feedforward_scale = scale
        self.n_guard_cut += int(bool(np.any(scale < 1.0)))

    def _obstacles_static(self) -> bool:
        """The planner gets exactly the mission file's obstacles (recorded once, static)."""
        return self.cfg.obstacles.source == "mission" and self.fleet is None

    def planner_obstacles(self, t_state_s: float, wall_state_s: float) -> list:
        """What the planner gets: the obstacle source's obstacles (Zenoh: those with a velocity as MovingObstacles),
        plus (fleet.avoid_vehicles) every other vehicle as a box moving along its latest plan, on our planner time
        axis (``t_state_s`` at bus time ``wall_state_s``)."""
        src = self.obstacle_source
        if callable(getattr(src, "planner_obstacles", None)):  # Zenoh: moving obstacles keep their velocity
            obstacles = list(src.planner_obstacles(t_state_s, wall_state_s))
        else:
            obstacles = list(src.obstacles())
        if self.fleet is not None and self.cfg.fleet.avoid_vehicles:
            try:
                obstacles += self.fleet.obstacles(t_state_s, wall_state_s)
            except Exception as exc:  # noqa: BLE001 - fleet data never ends the flight loop
                logger.warning("fleet obstacles unavailable: %s: %s", type(exc).__name__, exc)
        return obstacles

    # -- main loop -------------------------------------------------------------------------------------
    def run(self) -> int:
        """Open, loop until the state machine ends, close; returns the process exit code."""
        self.open()
        self.warm_up_s = self.warm_up()
        self.notifier.ready(f"phase {self.sm.phase.value}; link {self.cfg.link.url}")
        self._event(f"onboard process up: link {self.cfg.link.url} ({self.cfg.link.autopilot}), planner "
                    f"{getattr(self.planner, 'name', self.cfg.planner.name)}, mission {self.mission.name!r}")
        try:
            return self._loop()
        finally:
            self.notifier.stopping(f"exit {self.exit_code}: {self.sm.outcome}")
            self.write_summary()
            self.close()

    def _loop(self) -> int:
        sched = PeriodicSchedule(self.stats.period_s)
        self._last_phase: tuple | None = None
        self._last_status = -math.inf
        while True:
            scheduled, skipped = sched.wait(self._stop_event)
            self.stats.n_skipped_slots += skipped
            started = time.monotonic()
            try:
                code = self._tick(scheduled, started)
            except Exception:  # noqa: BLE001 - a bug or bad data must not end the flight loop
                self.n_tick_errors += 1
                self._consecutive_tick_errors += 1
                if self._consecutive_tick_errors <= 3 or self.n_tick_errors % 50 == 0:
                    logger.exception("loop tick failed (%d so far); the streamer keeps the last command",
                                     self.n_tick_errors)
                # no watchdog ping: if this persists, systemd's watchdog restarts the process
                continue
            self._consecutive_tick_errors = 0
            self.notifier.watchdog()
            if code is not None:
                return code

    def _tick(self, scheduled: float, started: float) -> int | None:
        obs, tel = self.observe(started)
        d = self.sm.step(obs)
        self.apply(d, obs)
        if d.run_planner and d.exit_code is None:
            self.run_planner(tel, send=d.stream == "plan", hold_at=d.hold_reference,
                             freeze_obstacles=d.freeze_obstacles, propagate=d.propagate_state)
        ended = time.monotonic()
        if self.sm.phase in (Phase.TRACK, Phase.FAILSAFE, Phase.TAKEOFF, Phase.LAND):
            self.stats.record(scheduled, started, ended)
        changed = (self.sm.phase, self.sm.fault) != self._last_phase
        if changed:
            self._last_phase = (self.sm.phase, self.sm.fault)
            self.notifier.status(self.status_line())
        if self.recorder is not None and obs.pos_enu_m is not None and obs.telemetry_ok:
            self.recorder.log_vehicle(started - self._t_start, tel.pos_enu_m, tel.quat_wxyz)
        if self.bus is not None:
            self.bus.publish_state(tel)
            if changed or started - self._last_status >= 1.0:
                self._last_status = started
                self.bus.publish_status(self.sm.phase.value, bool(tel.armed), self.sm.fault.value,
                                        self.status_line())
        if d.exit_code is not None:
            self.exit_code = d.exit_code
            self._event(f"mission ended: {self.sm.outcome} (exit {d.exit_code})")
            self._drain_commands()
            return d.exit_code
        return None

    def _drain_commands(self, timeout_s: float = 3.0) -> None:
        """Let a final command (hand back / land) go out before closing the link."""
        deadline = time.monotonic() + timeout_s
        while self.worker is not None and not self.worker.idle() and time.monotonic() < deadline:
            time.sleep(0.05)

    def status_line(self) -> str:
        s = self.stats
        return (f"phase {self.sm.phase.value}" + (f" ({self.sm.fault.value})" if self.sm.fault.value != "none" else "")
                + f"; loop misses {s.n_deadline_misses}/{s.n_iterations}; max setpoint gap "
                f"{(self.streamer.max_gap_s if self.streamer else 0.0):.3f} s")

    # -- summary ---------------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """The run's record (:func:`flightstack.onboard.summary.process_summary`)."""
        return process_summary(self)

    def write_summary(self) -> None:
        """Log the summary and write it to ``record.summary_path`` (when set)."""
        write_summary(self.summary(), self.cfg.record.summary_path, self.cfg.resolve_path)

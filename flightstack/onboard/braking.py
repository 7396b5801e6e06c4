"""Braking on the planner (a part of :class:`~flightstack.onboard.state_machine.MissionStateMachine`).

After a stop request (``failsafe.brake_on_stop``), stale obstacle data (``failsafe.brake_on_stale_obstacles``),
the planner failsafe (``failsafe.brake_on_planner``), a landing started (``failsafe.brake_on_land``) or a position
telemetry timeout (``failsafe.brake_on_telemetry_timeout``) at speed, the state machine keeps the planner running
with a reference that holds the vehicle where it is (re-anchored every tick) until the vehicle is slow; then the
fault's usual position hold (or the landing's) starts there. Without telemetry, "where it is" is the last state
propagated along the plan in force (:func:`propagated_state`: what the autopilot tracks), and braking plans are
planned from it.
"""

from __future__ import annotations

import math

import numpy as np

from flightstack.onboard.config import OnboardConfig
from flightstack.onboard.decision import EXIT_OK, Decision, Fault, Observation, Phase
from flightstack.planners.prediction import plan_state_at
from flightstack.types import Plan, Reference, TrajectorySetpoint, VehicleState


def hold_reference(at: TrajectorySetpoint, t_s: float) -> Reference:
    """A reference that holds ``at``'s position and yaw at zero velocity from mission time ``t_s`` on."""
    pos = np.asarray(at.pos_enu_m, dtype=float).reshape(1, 3)
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"hold_reference: position {at.pos_enu_m!r}, expected three finite numbers")
    yaw = float(at.yaw_rad) if math.isfinite(at.yaw_rad) else 0.0
    return Reference(t_s=np.array([float(t_s)]), pos_enu_m=pos, vel_enu_mps=np.zeros((1, 3)), yaw_rad=np.array([yaw]))


def propagated_state(plan: Plan | None, t_s: float, pos_sigma_enu_m: np.ndarray | None = None) -> VehicleState | None:
    """The state the plan in force gives at mission time ``t_s`` (its states interpolated; after its end the last
    one at rest, as :meth:`~flightstack.types.Plan.setpoint_at` holds it): the last measured state propagated by what
    the autopilot was tracking since, with the position sigma ``pos_sigma_enu_m (3,)`` (None: unknown). None without
    a plan or with a non-finite one."""
    s = plan_state_at(plan, t_s)
    if s is None:
        return None
    return VehicleState(float(t_s), s[0:3].copy(), s[3:6].copy(), s[6:9].copy(), pos_sigma_enu_m=pos_sigma_enu_m)


def pos_text(pos_enu_m: tuple[float, float, float] | None) -> str:
    return "(?)" if pos_enu_m is None else f"({', '.join(f'{v:.2f}' for v in pos_enu_m)})"


def brake_text(obs: Observation, blind: bool = False) -> str:
    if blind:
        return (f"brake on the planner from the last state propagated along the plan in force "
                f"({obs.plan_speed_mps or 0.0:.1f} m/s at {pos_text(obs.plan_pos_enu_m)})")
    return f"brake on the planner from {obs.speed_mps or 0.0:.1f} m/s at {pos_text(obs.pos_enu_m)}"


class PlannerBraking:
    """The braking steps of the mission state machine; a mixin: the state (``cfg``, ``phase``, ``fault``, the
    braking fields) and the helpers it calls (``_finish``, ``_pilot_check``, ``_hold_here``, ``_enter_failsafe``)
    are the state machine's."""

    cfg: OnboardConfig
    phase: Phase
    fault: Fault
    entered_s: float | None
    _own_offboard: bool
    _hold_sp: TrajectorySetpoint | None
    _clear_since: float | None
    _brake_yaw_rad: float | None  # braking on the planner (not None): the yaw it holds
    _brake_since: float
    _brake_bad_plans: int

    def _can_brake(self, obs: Observation, enabled: bool) -> bool:
        """Braking on the planner applies: switched on, from TRACK (a landing: decided before it leaves TRACK), link
        and telemetry up, at speed."""
        return (enabled and self.phase == Phase.TRACK and obs.telemetry_ok and obs.link_ok
                and obs.pos_enu_m is not None and obs.speed_mps is not None
                and obs.speed_mps >= self.cfg.failsafe.brake_min_speed_mps)

    def _can_brake_blind(self, obs: Observation) -> bool:
        """Braking on the planner after a telemetry timeout applies: switched on, from TRACK or from another braking,
        link up, a plan in force that is (propagated to now) at speed."""
        return (self.cfg.failsafe.brake_on_telemetry_timeout and obs.link_ok and obs.in_air
                and (self.phase == Phase.TRACK or self._brake_yaw_rad is not None)
                and obs.plan_pos_enu_m is not None and obs.plan_speed_mps is not None
                and obs.plan_speed_mps >= self.cfg.failsafe.brake_min_speed_mps)

    def _telemetry_timeout(self, d: Decision, obs: Observation, reason: str) -> None:
        """Enter the telemetry-timeout failsafe; at speed brake on the planner from the last state propagated along
        the plan in force (``failsafe.brake_on_telemetry_timeout``), braking set up in ``d``."""
        braking = self._can_brake_blind(obs)
        self._enter_failsafe(d, obs, Fault.TELEMETRY_TIMEOUT, reason + (f": {brake_text(obs, blind=True)}"
                                                                         if braking else ""))
        if braking and self.phase == Phase.FAILSAFE:  # (failsafe.action = 'land' went to LAND instead)
            self._start_braking(obs)
            if self._braking(d, obs):
                return
        self._brake_yaw_rad = None

    def _start_braking(self, obs: Observation) -> None:
        """Start braking on the planner, holding the yaw the vehicle has now."""
        self._brake_yaw_rad, self._brake_since, self._brake_bad_plans = obs.yaw_rad, obs.now_s, 0

    def _braking(self, d: Decision, obs: Observation) -> bool:
        """After a stop request, stale obstacle data or the planner failsafe at speed: plan towards holding where the
        vehicle is (the MPC brakes around the obstacles; while the data is stale among the last plan's obstacles)
        until the vehicle is slow, the braking times out, or the link, telemetry or plans fail; then the fault's usual
        hold starts where the vehicle is (its timers, and a recovery's ``recover_after_s``, count from there). True
        while braking (``d`` is set up for it) or when the pilot took over meanwhile (a stop request then ends the
        process, as asked)."""
        fs = self.cfg.failsafe
        stop = self.fault == Fault.STOP_REQUESTED
        if obs.link_ok and self._own_offboard and not obs.offboard:  # the pilot took over
            self._brake_yaw_rad = None
            if stop:
                self._own_offboard = False
                self._finish(d, obs, EXIT_OK, f"stopped on request (mode changed to {obs.mode or '?'} while "
                             "braking: pilot has control)")
            else:
                self._pilot_check(d, obs)
            return True
        if obs.plan_ok is True:
            self._brake_bad_plans = 0
        elif obs.plan_ok is False:
            self._brake_bad_plans += 1
        elapsed = obs.now_s - self._brake_since
        # without telemetry (a telemetry timeout): the plan in force propagated to now stands for the vehicle
        blind = self.fault == Fault.TELEMETRY_TIMEOUT and not obs.telemetry_ok
        pos, speed = (obs.plan_pos_enu_m, obs.plan_speed_mps) if blind else (obs.pos_enu_m, obs.speed_mps)
        why = ""
        if not (obs.link_ok and (blind or obs.telemetry_ok) and obs.in_air and pos is not None):
            why = "no plan to propagate" if blind and obs.link_ok else "link or telemetry lost"
        elif speed is not None and speed < fs.brake_settle_speed_mps:
            why = f"{speed:.2f} m/s" + (" by the plan in force" if blind else "")
        elif elapsed >= fs.brake_timeout_s:
            why = f"still {speed:.2f} m/s after {fs.brake_timeout_s:g} s" if speed is not None \
                else f"{fs.brake_timeout_s:g} s"
        elif self._brake_bad_plans >= self.cfg.planner.max_fallback_plans:
            why = f"{self._brake_bad_plans} consecutive fallback or unsafe plans"
        if not why:
            d.stream, d.run_planner, d.clock_running = "plan", True, True
            # stop where it is now, at the request's yaw: re-anchored every tick, so the plan never flies back to
            # where braking began (with a fixed anchor it flew back over the wall it had just crossed)
            d.hold_reference = TrajectorySetpoint.hold(pos, self._brake_yaw_rad)
            d.freeze_obstacles = not obs.obstacles_ok  # stale data: the source may have dropped expired ones
            d.propagate_state = blind
            return True
        yaw, self._brake_yaw_rad = self._brake_yaw_rad, None
        self._hold_sp = TrajectorySetpoint.hold(pos, obs.yaw_rad if yaw is None else yaw) \
            if blind and pos is not None else self._hold_here(obs)
        self.entered_s = obs.now_s  # the hold (sigterm_hold_s, hold_timeout_s) counts from here
        self._clear_since = None
        where = "" if pos is None else f" at {pos_text(pos)}" + (" (propagated)" if blind else "")
        what = "stop request" if stop else "landing" if self.phase == Phase.LAND else self.fault.value
        d.events.append(f"{what}: braking ended after {elapsed:.1f} s "
                        f"({why}); holding{where}")
        return False

"""Braking on the planner (a part of :class:`~flightstack.onboard.state_machine.MissionStateMachine`).

After a stop request (``failsafe.brake_on_stop``), stale obstacle data (``failsafe.brake_on_stale_obstacles``),
the planner failsafe (``failsafe.brake_on_planner``) or a landing started (``failsafe.brake_on_land``) at speed,
the state machine keeps the planner running with a reference that holds the vehicle where it is (re-anchored every
tick) until the vehicle is slow; then the fault's usual position hold (or the landing's) starts there.
"""

from __future__ import annotations

from flightstack.onboard.config import OnboardConfig
from flightstack.onboard.decision import EXIT_OK, Decision, Fault, Observation, Phase
from flightstack.types import TrajectorySetpoint


def pos_text(pos_enu_m: tuple[float, float, float] | None) -> str:
    return "(?)" if pos_enu_m is None else f"({', '.join(f'{v:.2f}' for v in pos_enu_m)})"


def brake_text(obs: Observation) -> str:
    return f"brake on the planner from {obs.speed_mps or 0.0:.1f} m/s at {pos_text(obs.pos_enu_m)}"


class PlannerBraking:
    """The braking steps of the mission state machine; a mixin: the state (``cfg``, ``phase``, ``fault``, the
    braking fields) and the helpers it calls (``_finish``, ``_pilot_check``, ``_hold_here``) are the state
    machine's."""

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
        why = ""
        if not (obs.link_ok and obs.telemetry_ok and obs.in_air and obs.pos_enu_m is not None):
            why = "link or telemetry lost"
        elif obs.speed_mps is not None and obs.speed_mps < fs.brake_settle_speed_mps:
            why = f"{obs.speed_mps:.2f} m/s"
        elif elapsed >= fs.brake_timeout_s:
            why = f"still {obs.speed_mps:.2f} m/s after {fs.brake_timeout_s:g} s" if obs.speed_mps is not None \
                else f"{fs.brake_timeout_s:g} s"
        elif self._brake_bad_plans >= self.cfg.planner.max_fallback_plans:
            why = f"{self._brake_bad_plans} consecutive fallback or unsafe plans"
        if not why:
            d.stream, d.run_planner, d.clock_running = "plan", True, True
            # stop where it is now, at the request's yaw: re-anchored every tick, so the plan never flies back to
            # where braking began (with a fixed anchor it flew back over the wall it had just crossed)
            d.hold_reference = TrajectorySetpoint.hold(obs.pos_enu_m, self._brake_yaw_rad)
            d.freeze_obstacles = not obs.obstacles_ok  # stale data: the source may have dropped expired ones
            return True
        self._brake_yaw_rad = None
        self._hold_sp = self._hold_here(obs)
        self.entered_s = obs.now_s  # the hold (sigterm_hold_s, hold_timeout_s) counts from here
        self._clear_since = None
        where = "" if obs.pos_enu_m is None else f" at {pos_text(obs.pos_enu_m)}"
        what = "stop request" if stop else "landing" if self.phase == Phase.LAND else self.fault.value
        d.events.append(f"{what}: braking ended after {elapsed:.1f} s "
                        f"({why}); holding{where}")
        return False

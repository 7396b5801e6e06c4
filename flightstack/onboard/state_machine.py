"""The onboard mission state machine, as a pure class: observations in, decisions out, no I/O.

Phases: ``WAIT_LINK -> WAIT_STATE -> STREAM_SETPOINTS (pre-offboard) -> ARM -> TAKEOFF -> TRACK -> LAND ->
DONE``, plus ``FAILSAFE`` (with a :class:`Fault` reason). The loop calls :meth:`MissionStateMachine.step`
once per tick with an :class:`Observation` and carries out the returned :class:`Decision` (what to stream,
which commands to send, whether to run the planner, whether the mission clock runs).

Rules it enforces:
- Respect the pilot: once the vehicle is in OFFBOARD under our control, a mode change we did not ask for
  (while the link is up) means someone else has control: stop commanding, report, never take it back.
- Never arm a vehicle that is in the air, never take off again: a process (re)started while the vehicle
  flies resumes tracking (if configured and the vehicle is in OFFBOARD or the autopilot's hold) or holds.
- Transient faults (telemetry timeout, planner fallbacks, stale obstacles, link loss) hold position and,
  if configured, resume tracking once the fault has been clear for ``recover_after_s``.
- A stop request (SIGTERM) in the air holds for ``sigterm_hold_s``, then lands or hands back. At speed
  (``brake_on_stop``) it first keeps the planner running with a reference that holds the vehicle's current
  position (``Decision.hold_reference``, re-anchored every tick): the MPC brakes around the obstacles, and the
  hold starts where the vehicle is once it is slow. A bare position hold at speed overshoots by metres and can
  meet what the plan avoided. Stale obstacle data at speed (``brake_on_stale_obstacles``) brakes the same way,
  among the last plan's obstacles (``Decision.freeze_obstacles``), before its hold; so do the planner failsafe
  (``brake_on_planner``: a bare hold from 2.7 m/s overshot ~1 m into the wall on real PX4) and a telemetry
  timeout, from the last state propagated along the plan in force (:mod:`~flightstack.onboard.braking`).
- Takeoff is complete when the autopilot reports IN_AIR (``Observation.autopilot_in_air``; without a landed state,
  the estimate-based ``in_air``) and the estimate is within 0.15 m of the target; a link or telemetry failsafe
  during the takeoff resumes into TAKEOFF (the mission clock starts when the takeoff completes).
- Landing descends straight down: when a ``landing_spot`` function is given (the loop passes
  :func:`flightstack.onboard.landing.find_landing_spot` over the current obstacles) and the column below is
  blocked, the vehicle first moves at its altitude to the clear spot it returns, then lands there.
- Autopilot differences come in the observation: ``needs_prestream`` (PX4 refuses OFFBOARD without about 1 s of
  setpoints; ArduCopter's GUIDED needs none, so its mode is asked for at once) and ``takeoff_result`` (a takeoff
  the autopilot refuses is aborted on the ground at once: land command, exit code 1, instead of waiting
  ``takeoff_timeout_s``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from flightstack.onboard.braking import PlannerBraking, brake_text
from flightstack.onboard.config import OnboardConfig
from flightstack.onboard.decision import (
    EXIT_HANDED_BACK,
    EXIT_MISSION_FAILED,
    EXIT_OK,
    TAKEOFF_REFUSALS,
    TRANSIENT,
    Decision,
    Fault,
    Observation,
    Phase,
)
from flightstack.onboard.landing import LandingSpot
from flightstack.onboard.landing_steps import LandingSpotSteps
from flightstack.types import TrajectorySetpoint

__all__ = ["EXIT_HANDED_BACK", "EXIT_MISSION_FAILED", "EXIT_OK", "TAKEOFF_REFUSALS", "TRANSIENT", "Decision", "Fault",
           "MissionStateMachine", "Observation", "Phase"]


class MissionStateMachine(PlannerBraking, LandingSpotSteps):
    """Pure mission logic; see the module docstring."""

    def __init__(self, config: OnboardConfig,
                 landing_spot: Callable[[tuple[float, float, float]], LandingSpot] | None = None) -> None:
        self.cfg = config
        self._landing_spot = landing_spot
        self._relocate_sp: TrajectorySetpoint | None = None  # moving to a clear landing spot first
        self.phase = Phase.WAIT_LINK
        self.fault = Fault.NONE
        self.entered_s: float | None = None
        self.outcome = ""  # human-readable end result
        self.exit_code: int | None = None
        self.transitions: list[tuple[float, str, str, str]] = []  # (t, from, to, reason)
        self._hold_sp: TrajectorySetpoint | None = None
        self._brake_yaw_rad: float | None = None  # braking on the planner (not None): the yaw it holds
        self._brake_since = 0.0
        self._brake_bad_plans = 0
        self._last_cmd_s: dict[str, float] = {}
        self._own_offboard = False  # we put (or found and kept) the vehicle in OFFBOARD
        self._bad_plans = 0
        self._clear_since: float | None = None
        self._takeoff_from: tuple[float, float, float] | None = None
        self._takeoff_ramp_z: float | None = None  # a resumed takeoff's climb ramp starts here (None: the start)
        self._resume = False
        self._reported: set[str] = set()
        self._stop_stage = ""  # "", "hold", "land", "handback"
        self._land_cmd_s: float | None = None
        self._landed_since: float | None = None
        self._tracked = False
        self._goal_reached = False
        self._saw_landing = False

    # -- helpers --------------------------------------------------------------------------------------
    def _go(self, d: Decision, obs: Observation, phase: Phase, reason: str, fault: Fault = Fault.NONE) -> None:
        if phase != self.phase or fault != self.fault:
            self.transitions.append((obs.now_s, f"{self.phase.value}/{self.fault.value}",
                                     f"{phase.value}/{fault.value}", reason))
            d.events.append(f"{self.phase.value} -> {phase.value}"
                            + (f" ({fault.value})" if fault != Fault.NONE else "") + f": {reason}")
        self.phase, self.fault, self.entered_s = phase, fault, obs.now_s
        self._clear_since = None
        d.phase, d.fault = phase, fault

    def _retry(self, d: Decision, obs: Observation, cmd: tuple) -> None:
        """Send ``cmd`` now and every ``command_retry_s`` while it is still wanted."""
        key = cmd[0] + (str(cmd[1]) if len(cmd) > 1 else "")
        last = self._last_cmd_s.get(key)
        if last is None or obs.now_s - last >= self.cfg.link.command_retry_s:
            self._last_cmd_s[key] = obs.now_s
            d.commands.append(cmd)

    def _report_once(self, d: Decision, key: str, text: str) -> None:
        if key not in self._reported:
            self._reported.add(key)
            d.events.append(text)

    def _hold_here(self, obs: Observation) -> TrajectorySetpoint | None:
        """Hold where the vehicle is (without telemetry: where the plan in force says; the last fix lags behind)."""
        pos = obs.plan_pos_enu_m if not obs.telemetry_ok and obs.plan_pos_enu_m is not None else obs.pos_enu_m
        if pos is None:
            return self._hold_sp
        return TrajectorySetpoint.hold(pos, obs.yaw_rad)

    def _elapsed(self, obs: Observation) -> float:
        return obs.now_s - (self.entered_s if self.entered_s is not None else obs.now_s)

    def _finish(self, d: Decision, obs: Observation, code: int, outcome: str) -> None:
        self.outcome = outcome
        self.exit_code = code
        self._go(d, obs, Phase.DONE, outcome, self.fault if self.fault == Fault.PILOT_OVERRIDE else Fault.NONE)
        d.stream = "none"
        d.exit_code = code

    def _enter_failsafe(self, d: Decision, obs: Observation, fault: Fault, reason: str) -> None:
        self._brake_yaw_rad = None  # a new fault ends any braking (the caller may start it again)
        keep_hold = fault in (Fault.LINK_LOST, Fault.TELEMETRY_TIMEOUT) and self.phase == Phase.FAILSAFE
        sp = self._hold_sp if (keep_hold and self._hold_sp is not None) else None
        self._hold_sp = sp or self._hold_here(obs)
        self._go(d, obs, Phase.FAILSAFE, reason, fault)
        if fault in TRANSIENT and self.cfg.failsafe.action == "land" and obs.in_air:
            self.outcome = self.outcome or f"failsafe action 'land' ({fault.value})"
            self._start_land(d, obs, f"failsafe action 'land' ({fault.value})")

    def _start_land(self, d: Decision, obs: Observation, reason: str) -> None:
        braking = self._can_brake(obs, self.cfg.failsafe.brake_on_land)  # from TRACK at speed: brake first
        self._brake_yaw_rad = None
        self._hold_sp = self._hold_here(obs)
        self._land_cmd_s = None
        self._landed_since = None
        self._saw_landing = False
        self._relocate_sp = None
        self._go(d, obs, Phase.LAND, reason + (f": {brake_text(obs)} first" if braking else ""))
        if braking:  # _phase_land brakes on the planner until slow; the landing spot is found where it stopped
            self._start_braking(obs)
            return
        self._find_landing_spot(d, obs)

    # -- the step -------------------------------------------------------------------------------------
    def step(self, obs: Observation) -> Decision:
        """Advance on one observation; returns what to do this tick."""
        if self.entered_s is None:
            self.entered_s = obs.now_s
        d = Decision(phase=self.phase, fault=self.fault)
        if self.phase == Phase.DONE:
            d.exit_code = self.exit_code
            return d
        if obs.stop_requests and not self._stop_stage:
            self._on_stop(d, obs)
        elif obs.stop_requests >= 2 and self._stop_stage in ("hold", "land"):
            d.events.append("second stop request: handing back to the autopilot now")
            self._stop_stage = "handback"
            self.entered_s = obs.now_s
        if d.exit_code is not None:
            return d
        handler = getattr(self, f"_phase_{self.phase.value.lower()}")
        handler(d, obs)
        d.phase, d.fault = self.phase, self.fault
        if self.phase == Phase.DONE:
            d.exit_code = self.exit_code
        return d

    def _on_stop(self, d: Decision, obs: Observation) -> None:
        flying = obs.in_air and self.phase in (Phase.TAKEOFF, Phase.TRACK, Phase.FAILSAFE, Phase.LAND,
                                               Phase.STREAM_SETPOINTS)
        if not flying or self.fault == Fault.PILOT_OVERRIDE:
            self._finish(d, obs, EXIT_OK, "stopped on request" + (" (pilot has control)" if obs.in_air else ""))
            return
        if self.fault == Fault.RESTART_IN_AIR and not self._own_offboard:
            self._finish(d, obs, EXIT_OK, "stopped on request (autopilot/pilot has control)")
            return
        self._stop_stage = "hold"
        if self.phase == Phase.LAND:
            self._stop_stage = "land"
            d.events.append("stop requested while landing: finishing the landing")
            return
        fs = self.cfg.failsafe
        self._hold_sp = self._hold_here(obs)
        braking = self._can_brake(obs, fs.brake_on_stop)
        first = f"{brake_text(obs)}, then " if braking else ""
        self._go(d, obs, Phase.FAILSAFE, f"stop requested: {first}hold {fs.sigterm_hold_s:.1f} s, then "
                 f"{fs.on_sigterm}", Fault.STOP_REQUESTED)
        if braking:  # the FAILSAFE handler, run next in this step, sets up the braking
            self._start_braking(obs)

    # -- phases ---------------------------------------------------------------------------------------
    def _phase_wait_link(self, d: Decision, obs: Observation) -> None:
        if obs.link_ok:
            self._go(d, obs, Phase.WAIT_STATE, "heartbeat received")
            self._phase_wait_state(d, obs)
        elif self._elapsed(obs) > self.cfg.link.connect_timeout_s:
            self._report_once(d, "no_link", "no heartbeat from the autopilot for "
                              f"{self.cfg.link.connect_timeout_s:g} s on {self.cfg.link.url}; still waiting")

    def _phase_wait_state(self, d: Decision, obs: Observation) -> None:
        if not obs.link_ok:
            self._go(d, obs, Phase.WAIT_LINK, "link lost before the state arrived")
            return
        if not obs.telemetry_ok or obs.pos_enu_m is None or not obs.landed_known:
            if self._elapsed(obs) > self.cfg.link.connect_timeout_s:
                self._report_once(d, "no_state", "heartbeat but no position telemetry yet; still waiting")
            return
        if obs.in_air:
            d.events.append(f"vehicle already in the air (mode {obs.mode or '?'}, armed={obs.armed}): "
                            "will not arm or take off")
            resumable = obs.offboard or obs.autopilot_hold
            if self.cfg.failsafe.on_restart_in_air == "resume" and resumable:
                self._resume = True
                self._own_offboard = obs.offboard
                self._hold_sp = self._hold_here(obs)
                self._go(d, obs, Phase.STREAM_SETPOINTS, "restart in the air: resume tracking")
                self._stream_hold(d)
                return
            self._hold_sp = self._hold_here(obs)
            self._own_offboard = obs.offboard
            self._go(d, obs, Phase.FAILSAFE, "restart in the air: hold" + ("" if obs.offboard else
                     " (the autopilot/pilot keeps control)"), Fault.RESTART_IN_AIR)
            self._phase_failsafe(d, obs)
            return
        self._hold_sp = self._hold_here(obs)
        self._go(d, obs, Phase.STREAM_SETPOINTS, "state received; streaming setpoints before OFFBOARD")
        self._stream_hold(d)

    def _stream_hold(self, d: Decision) -> None:
        d.stream = "hold"
        d.setpoint = self._hold_sp

    def _phase_stream_setpoints(self, d: Decision, obs: Observation) -> None:
        self._stream_hold(d)
        if not obs.link_ok:
            if self._resume:
                self._enter_failsafe(d, obs, Fault.LINK_LOST, "link lost while resuming")
            else:
                d.stream = "none"
                self._go(d, obs, Phase.WAIT_LINK, "link lost before takeoff")
            return
        if obs.needs_prestream and self._elapsed(obs) < self.cfg.timing.preoffboard_s:
            return
        if self._resume:
            if obs.offboard:
                self._own_offboard = True
                self._go(d, obs, Phase.TRACK, "resumed tracking after restart")
                d.mission_start = "nearest"
                self._phase_track(d, obs)
            elif obs.autopilot_hold:
                self._retry(d, obs, ("set_mode", "offboard"))
            else:
                self._own_offboard = False
                self._go(d, obs, Phase.FAILSAFE, f"mode {obs.mode!r} chosen by the pilot: not resuming",
                         Fault.PILOT_OVERRIDE)
                d.stream = "none"
            return
        if self.cfg.mission.start == "auto":
            if obs.offboard:
                self._own_offboard = True
                self._go(d, obs, Phase.ARM, "OFFBOARD active")
                self._phase_arm(d, obs)
            else:
                self._retry(d, obs, ("set_mode", "offboard"))
        else:
            if obs.offboard:
                self._own_offboard = True
                self._go(d, obs, Phase.ARM, "pilot selected OFFBOARD")
                self._phase_arm(d, obs)
            else:
                self._report_once(d, "wait_pilot", "streaming setpoints; waiting for the pilot to select OFFBOARD "
                                  "and arm")

    def _phase_arm(self, d: Decision, obs: Observation) -> None:
        self._stream_hold(d)
        if not obs.link_ok:
            d.stream = "none"
            self._go(d, obs, Phase.WAIT_LINK, "link lost before takeoff")
            return
        if not obs.offboard:
            d.stream = "none"
            self._finish(d, obs, EXIT_MISSION_FAILED, f"mode changed to {obs.mode!r} before takeoff: aborted")
            return
        if obs.armed:
            p = obs.pos_enu_m or (self._hold_sp.pos_enu_m if self._hold_sp else (0.0, 0.0, 0.0))
            self._takeoff_from = (float(p[0]), float(p[1]), float(p[2]))
            self._go(d, obs, Phase.TAKEOFF, f"armed; taking off to {self.cfg.mission.takeoff_alt_m:g} m")
            d.commands.append(("takeoff", self.cfg.mission.takeoff_alt_m))
            self._phase_takeoff(d, obs)
            return
        if obs.in_air or not obs.telemetry_ok:
            # never arm on stale telemetry or while the vehicle reports being airborne (it must be on the ground)
            self._report_once(d, "arm_blocked", "not arming: telemetry stale or vehicle reported in the air")
            return
        if self.cfg.mission.start == "auto":
            self._retry(d, obs, ("arm",))
        if self.cfg.mission.start == "auto" and self._elapsed(obs) > self.cfg.mission.arm_timeout_s:
            d.stream = "none"
            self._finish(d, obs, EXIT_MISSION_FAILED, f"not armed after {self.cfg.mission.arm_timeout_s:g} s")

    def _pilot_check(self, d: Decision, obs: Observation) -> bool:
        """True (and FAILSAFE/PILOT_OVERRIDE entered) when someone else changed the mode."""
        if obs.link_ok and self._own_offboard and not obs.offboard:
            self._own_offboard = False
            self._go(d, obs, Phase.FAILSAFE, f"mode changed to {obs.mode or '?'} by the pilot or the autopilot: "
                     "stopped commanding", Fault.PILOT_OVERRIDE)
            d.stream = "none"
            return True
        return False

    def _common_faults(self, d: Decision, obs: Observation) -> bool:
        """Link/telemetry faults shared by TAKEOFF and TRACK; True when a failsafe was entered."""
        if not obs.link_ok:
            self._enter_failsafe(d, obs, Fault.LINK_LOST, "no heartbeat")
        elif self._pilot_check(d, obs):
            pass
        elif not obs.telemetry_ok:
            self._telemetry_timeout(d, obs, "position telemetry timed out or stale")
            if self._brake_yaw_rad is not None:
                return True
        else:
            return False
        if self.phase == Phase.FAILSAFE and self.fault != Fault.PILOT_OVERRIDE:
            self._stream_hold(d)
        return True

    def _phase_takeoff(self, d: Decision, obs: Observation) -> None:
        if self._common_faults(d, obs):
            return
        x0, y0, z0 = self._takeoff_from or (0.0, 0.0, 0.0)
        z_target = z0 + self.cfg.mission.takeoff_alt_m
        t = self._elapsed(obs)
        z_ramp = z0 if self._takeoff_ramp_z is None else self._takeoff_ramp_z
        z_sp = min(z_ramp + 0.3 + self.cfg.mission.takeoff_climb_mps * t, z_target)
        vz = self.cfg.mission.takeoff_climb_mps if z_sp < z_target else 0.0
        d.stream = "hold"
        d.setpoint = TrajectorySetpoint(pos_enu_m=(x0, y0, z_sp), vel_enu_mps=(0.0, 0.0, vz),
                                        acc_enu_mps2=(math.nan,) * 3, yaw_rad=float(obs.yaw_rad))
        self._hold_sp = TrajectorySetpoint.hold((x0, y0, z_sp), obs.yaw_rad)
        airborne = obs.autopilot_in_air if obs.autopilot_in_air is not None else obs.in_air
        if airborne and obs.pos_enu_m is not None and obs.pos_enu_m[2] >= z_target - 0.15:
            self._tracked = True
            by = "autopilot reports IN_AIR" if obs.autopilot_in_air is not None else "no landed state: by estimate"
            self._go(d, obs, Phase.TRACK, f"takeoff complete at {obs.pos_enu_m[2]:.2f} m ({by})")
            d.mission_start = "zero"
            self._phase_track(d, obs)
        elif obs.takeoff_result in TAKEOFF_REFUSALS and not obs.in_air:
            # refused (ArduCopter: not armed, not GUIDED, a pre-arm/EKF check): no point waiting for the timeout;
            # the land command disarms a vehicle on the ground
            self.outcome = f"takeoff refused by the autopilot ({obs.takeoff_result})"
            self._start_land(d, obs, f"{self.outcome}: aborted on the ground")
            d.commands.append(("land",))
            self._land_cmd_s = obs.now_s
            self._stream_hold(d)
        elif t > self.cfg.mission.takeoff_timeout_s:
            self._enter_failsafe(d, obs, Fault.TAKEOFF_TIMEOUT, f"takeoff not complete after "
                                 f"{self.cfg.mission.takeoff_timeout_s:g} s")
            self._stream_hold(d)

    def _phase_track(self, d: Decision, obs: Observation) -> None:
        if self._common_faults(d, obs):
            return
        if not obs.obstacles_ok:
            braking = self._can_brake(obs, self.cfg.failsafe.brake_on_stale_obstacles)
            self._enter_failsafe(d, obs, Fault.STALE_OBSTACLES, "obstacle data is stale"
                                 + (f": {brake_text(obs)} among the last plan's obstacles" if braking else ""))
            if braking and self.phase == Phase.FAILSAFE:  # (failsafe.action = 'land' went to LAND instead)
                self._start_braking(obs)
                if self._braking(d, obs):
                    return
            self._stream_hold(d)
            return
        if obs.plan_ok is True:
            self._bad_plans = 0
        elif obs.plan_ok is False:
            self._bad_plans += 1
            if self._bad_plans >= self.cfg.planner.max_fallback_plans:
                self._bad_plans = 0
                braking = self._can_brake(obs, self.cfg.failsafe.brake_on_planner)
                self._enter_failsafe(d, obs, Fault.PLANNER, f"{self.cfg.planner.max_fallback_plans} consecutive "
                                     "fallback or unsafe plans" + (f": {brake_text(obs)}" if braking else ""))
                d.run_planner = True  # keep planning to recover
                if braking and self.phase == Phase.FAILSAFE:  # (failsafe.action = 'land' went to LAND instead)
                    self._start_braking(obs)
                    if self._braking(d, obs):
                        return
                self._stream_hold(d)
                return
        if obs.goal_reached and self.cfg.mission.at_goal == "land":
            self._goal_reached = True
            self._start_land(d, obs, "goal reached")
            self._phase_land(d, obs)
            return
        if obs.goal_reached and not self._goal_reached:
            self._goal_reached = True
            self.outcome = "holding at the goal"
            d.events.append("goal reached: holding there (mission.at_goal = 'hold') until stopped")
        if obs.mission_over and not self._goal_reached:
            self.outcome = "mission time limit exceeded"
            self._start_land(d, obs, "mission time limit exceeded")
            self._phase_land(d, obs)
            return
        d.stream = "plan"
        d.run_planner = True
        d.clock_running = True

    def _phase_land(self, d: Decision, obs: Observation) -> None:
        if self._stop_stage == "handback":
            self._phase_failsafe(d, obs)
            return
        if self._land_cmd_s is None:
            if self._pilot_check(d, obs):
                return
            if self._brake_yaw_rad is not None:
                if self._braking(d, obs):
                    return
                self._find_landing_spot(d, obs)  # stopped: the landing's hold (land_hold_s) counts from here
            if self._relocating(d, obs):
                return
            if self._elapsed(obs) < self.cfg.mission.land_hold_s and obs.link_ok and obs.in_air:
                self._stream_hold(d)
                return
            self._land_cmd_s = obs.now_s
        if obs.landing:
            self._saw_landing = True
        elif obs.in_air and obs.link_ok and self._saw_landing and not obs.offboard:
            self._go(d, obs, Phase.FAILSAFE, f"mode changed to {obs.mode or '?'} while landing: stopped commanding",
                     Fault.PILOT_OVERRIDE)
            d.stream = "none"
            return
        if not (obs.landing or not obs.in_air):
            self._retry(d, obs, ("land",))
            self._stream_hold(d)  # until the autopilot takes over the descent
        if not obs.in_air:
            self._landed_since = self._landed_since if self._landed_since is not None else obs.now_s
            if not obs.armed or obs.now_s - self._landed_since > 3.0:
                ok = self._goal_reached or self._stop_stage == "land"
                outcome = ("landed at the goal" if self._goal_reached else
                           "landed after a stop request" if self._stop_stage == "land" else
                           f"landed ({self.outcome or 'failsafe'})")
                self._finish(d, obs, EXIT_OK if ok else EXIT_MISSION_FAILED, outcome)
                return
        else:
            self._landed_since = None
        if obs.now_s - self._land_cmd_s > self.cfg.mission.land_timeout_s:
            self._finish(d, obs, EXIT_MISSION_FAILED, f"not landed {self.cfg.mission.land_timeout_s:g} s after the "
                         "land command; the autopilot keeps landing")

    def _phase_done(self, d: Decision, obs: Observation) -> None:  # pragma: no cover - handled in step
        d.exit_code = self.exit_code

    def _phase_failsafe(self, d: Decision, obs: Observation) -> None:
        fs = self.cfg.failsafe
        if self.fault == Fault.PILOT_OVERRIDE or (self.fault == Fault.RESTART_IN_AIR and not self._own_offboard):
            d.stream = "none"
            self._report_once(d, "handback", f"{'pilot/autopilot' if obs.mode else 'autopilot'} in control "
                              f"(mode {obs.mode or '?'}); not commanding")
            if obs.link_ok and obs.telemetry_ok and not obs.in_air and not obs.armed:
                self._finish(d, obs, EXIT_HANDED_BACK, "vehicle landed and disarmed under pilot/autopilot control")
            return
        if self.fault == Fault.STOP_REQUESTED or self._stop_stage == "handback":
            if self._stop_stage == "hold" and self._brake_yaw_rad is not None and self._braking(d, obs):
                return
            self._brake_yaw_rad = None
            self._stream_hold(d)
            if self._stop_stage == "handback" or (self._elapsed(obs) >= fs.sigterm_hold_s and fs.on_sigterm ==
                                                  "handback"):
                self._stop_stage = "handback"
                if obs.autopilot_hold or not obs.link_ok or self._elapsed(obs) > fs.sigterm_hold_s + 3.0:
                    d.stream = "none"
                    self._finish(d, obs, EXIT_OK, "handed back to the autopilot (hold) on stop request")
                else:
                    self._retry(d, obs, ("set_mode", "hold"))
            elif self._elapsed(obs) >= fs.sigterm_hold_s:
                self._stop_stage = "land"
                self._start_land(d, obs, "stop request: landing")
                if self._relocate_sp is None:  # it has held for sigterm_hold_s already: land now
                    self._land_cmd_s = obs.now_s
                # else: the descent here is blocked; move to the clear spot first (this skipped it before and
                # landed on the wall's top in the SITL restart test)
                self._phase_land(d, obs)
            return
        # Hold faults: keep holding at the failsafe position; a worse fault takes over the reason.
        if self.fault in (Fault.TELEMETRY_TIMEOUT, Fault.PLANNER, Fault.STALE_OBSTACLES) and not obs.link_ok:
            self._enter_failsafe(d, obs, Fault.LINK_LOST, f"no heartbeat (during {self.fault.value})")
        elif self.fault in (Fault.PLANNER, Fault.STALE_OBSTACLES) and not obs.telemetry_ok:
            self._telemetry_timeout(d, obs, f"position telemetry timed out (during {self.fault.value})")
            if self._brake_yaw_rad is not None:
                return
        elif self.fault == Fault.PLANNER and not obs.obstacles_ok and self._brake_yaw_rad is None:
            # plans made on stale data cannot clear the planner fault: the stale data is the reason now (its
            # recovery needs fresh obstacles); while braking, the braking goes on among the last plan's obstacles
            self._enter_failsafe(d, obs, Fault.STALE_OBSTACLES, "obstacle data is stale (during planner)")
        if self.phase != Phase.FAILSAFE:
            return
        if (self._brake_yaw_rad is not None
                and self.fault in (Fault.STALE_OBSTACLES, Fault.PLANNER, Fault.TELEMETRY_TIMEOUT)
                and self._braking(d, obs)):
            return
        self._stream_hold(d)
        if self.fault != Fault.LINK_LOST and self._pilot_check(d, obs):
            return
        if self._elapsed(obs) > fs.hold_timeout_s:
            self.outcome = self.outcome or f"held {fs.hold_timeout_s:g} s in FAILSAFE ({self.fault.value})"
            self._start_land(d, obs, f"held {fs.hold_timeout_s:g} s in FAILSAFE ({self.fault.value}): landing")
            self._phase_land(d, obs)
            return
        if self.fault == Fault.RESTART_IN_AIR or self.fault == Fault.TAKEOFF_TIMEOUT:
            return
        if self.fault == Fault.PLANNER:
            d.run_planner = True
        cleared = {
            Fault.LINK_LOST: obs.link_ok,
            Fault.TELEMETRY_TIMEOUT: obs.link_ok and obs.telemetry_ok,
            Fault.PLANNER: obs.link_ok and obs.telemetry_ok and obs.plan_ok is not False
            and (obs.plan_ok is True or self._clear_since is not None),
            Fault.STALE_OBSTACLES: obs.link_ok and obs.telemetry_ok and obs.obstacles_ok,
        }.get(self.fault, False)
        if self.fault == Fault.LINK_LOST and obs.link_ok:
            if obs.offboard:
                self._own_offboard = True
            elif obs.autopilot_hold and fs.on_link_return == "resume":
                self._report_once(d, f"linkret{self.entered_s}", "link back; the autopilot is holding: "
                                  "re-entering OFFBOARD (failsafe.on_link_return = 'resume')")
                self._own_offboard = False
                self._retry(d, obs, ("set_mode", "offboard"))
                cleared = False
            else:
                self._own_offboard = False
                why = ("failsafe.on_link_return = 'hold'" if obs.autopilot_hold else f"mode {obs.mode!r}")
                self._go(d, obs, Phase.FAILSAFE, f"link back, vehicle not in OFFBOARD ({why}): not commanding",
                         Fault.PILOT_OVERRIDE)
                d.stream = "none"
                return
        if not cleared:
            self._clear_since = None
            return
        if not fs.recover:
            self._report_once(d, f"norecover{self.entered_s}", f"fault {self.fault.value} cleared; holding "
                              "(failsafe.recover = false)")
            return
        if self._clear_since is None:
            self._clear_since = obs.now_s
        if obs.now_s - self._clear_since >= fs.recover_after_s:
            if not self._tracked and self._takeoff_from is not None:
                # a fault during the takeoff: finish the takeoff (it starts the mission clock), never jump to
                # tracking with the clock unset; the climb ramp goes on from where the vehicle is
                z_now = obs.pos_enu_m[2] if obs.pos_enu_m is not None else self._takeoff_from[2]
                self._takeoff_ramp_z = max(self._takeoff_from[2], float(z_now) - 0.3)
                self._go(d, obs, Phase.TAKEOFF, f"{self.fault.value} cleared for {fs.recover_after_s:g} s: "
                         "resuming the takeoff")
                self._phase_takeoff(d, obs)
                return
            self._go(d, obs, Phase.TRACK, f"{self.fault.value} cleared for {fs.recover_after_s:g} s: resuming")
            self._phase_track(d, obs)

"""The onboard state machine as a pure class: every transition, failsafe and the pilot-respect rules."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.onboard.config import ConfigError, OnboardConfig, config_from_dict
from flightstack.onboard.state_machine import (
    EXIT_HANDED_BACK,
    EXIT_MISSION_FAILED,
    EXIT_OK,
    Fault,
    MissionStateMachine,
    Observation,
    Phase,
)

DT = 0.1


def cfg(**sections) -> OnboardConfig:
    base = {"mission": {"start": "auto"}}
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return config_from_dict(base)


class Sim:
    """Drives a state machine with observations; a minimal vehicle responds to its commands."""

    def __init__(self, config: OnboardConfig) -> None:
        self.sm = MissionStateMachine(config)
        self.t = 0.0
        self.obs = Observation(now_s=0.0, link_ok=True, telemetry_ok=True, pos_enu_m=(0.0, 0.0, 0.0), mode="posctl")
        self.decisions = []
        self.commands = []

    def set(self, **kw) -> None:
        self.obs = dataclasses.replace(self.obs, **kw)

    def step(self, n: int = 1, **kw):
        self.set(**kw)
        d = None
        for _ in range(n):
            self.t += DT
            self.obs = dataclasses.replace(self.obs, now_s=self.t)
            d = self.sm.step(self.obs)
            self.decisions.append(d)
            self.commands.extend(d.commands)
            if d.exit_code is not None:
                break
        return d

    def respond(self, d) -> None:
        """The vehicle obeys commands instantly."""
        for c in d.commands:
            if c == ("set_mode", "offboard"):
                self.set(offboard=True, autopilot_hold=False, landing=False, mode="offboard")
            elif c == ("set_mode", "hold"):
                self.set(offboard=False, autopilot_hold=True, landing=False, mode="hold")
            elif c == ("arm",):
                self.set(armed=True)
            elif c == ("land",):
                self.set(offboard=False, landing=True, mode="land")

    def run_until(self, phase: Phase, limit_s: float = 30.0, **kw):
        self.set(**kw)
        d = None
        while self.t < limit_s:
            d = self.step()
            self.respond(d)
            if self.sm.phase == phase or d.exit_code is not None:
                return d
        raise AssertionError(f"did not reach {phase}; at {self.sm.phase} {self.sm.fault}")

    def fly_to_track(self):
        self.run_until(Phase.TAKEOFF)
        d = self.step()
        assert d.stream == "hold" and d.setpoint.pos_enu_m[2] > 0.0
        self.set(in_air=True, pos_enu_m=(0.0, 0.0, 1.0))
        d = self.step()
        assert self.sm.phase == Phase.TRACK and d.mission_start == "zero"
        return d


def test_nominal_auto_mission_sequence():
    s = Sim(cfg())
    d = s.step(link_ok=False)
    assert d.phase == Phase.WAIT_LINK and d.stream == "none" and d.commands == []
    d = s.step(link_ok=True)
    assert d.phase == Phase.STREAM_SETPOINTS and d.stream == "hold"
    assert d.setpoint.pos_enu_m == (0.0, 0.0, 0.0)
    # pre-offboard streaming: no mode command before preoffboard_s (1 s)
    d = s.step(8)
    assert all(c == [] for c in (x.commands for x in s.decisions))
    s.run_until(Phase.ARM)
    assert ("set_mode", "offboard") in s.commands
    first_mode_t = next(t for t, _f, to, _r in s.sm.transitions if to.startswith("ARM"))
    assert first_mode_t >= 1.0
    s.run_until(Phase.TAKEOFF)
    assert ("arm",) in s.commands and ("takeoff", 1.0) in s.commands
    # climb ramp: the setpoint rises at takeoff_climb_mps
    zs = [s.step().setpoint.pos_enu_m[2] for _ in range(5)]
    assert all(b > a for a, b in zip(zs, zs[1:], strict=False)) and zs[-1] <= 1.0
    s.set(in_air=True, pos_enu_m=(0.0, 0.0, 0.9))
    d = s.step()
    assert d.phase == Phase.TRACK and d.stream == "plan" and d.run_planner and d.clock_running
    assert d.mission_start == "zero"
    d = s.step(5)
    assert d.phase == Phase.TRACK and d.mission_start is None
    s.set(goal_reached=True, pos_enu_m=(0.0, 5.0, 1.0))
    d = s.step()
    assert d.phase == Phase.LAND and d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 5.0, 1.0)
    assert not d.clock_running and not d.run_planner
    # land command after land_hold_s
    n_before = len(s.commands)
    d = s.step(9)
    assert ("land",) not in s.commands[n_before:]
    d = s.step(2)
    assert ("land",) in s.commands[n_before:]
    s.set(landing=True, offboard=False, mode="land")
    d = s.step()
    assert d.stream == "none" and d.phase == Phase.LAND
    d = s.step(in_air=False, armed=False, pos_enu_m=(0.0, 5.0, 0.0))
    assert d.phase == Phase.DONE and d.exit_code == EXIT_OK and s.sm.outcome == "landed at the goal"
    # DONE is final
    assert s.step().exit_code == EXIT_OK


def test_wait_state_waits_for_the_landed_state():
    s = Sim(cfg())
    d = s.step(5, landed_known=False)
    assert d.phase == Phase.WAIT_STATE and d.stream == "none"
    d = s.step(landed_known=True)
    assert d.phase == Phase.STREAM_SETPOINTS


def test_pilot_start_never_arms_or_sets_mode():
    s = Sim(cfg(mission={"start": "pilot"}))
    d = s.step(40)
    assert s.sm.phase == Phase.STREAM_SETPOINTS and d.stream == "hold"
    assert s.commands == []
    assert any("waiting for the pilot" in e for x in s.decisions for e in x.events)
    s.set(offboard=True, mode="offboard")
    s.step()
    assert s.sm.phase == Phase.ARM
    d = s.step(200)  # no arm timeout when the pilot arms
    assert s.sm.phase == Phase.ARM and ("arm",) not in s.commands
    s.set(armed=True)
    d = s.step()
    assert s.sm.phase == Phase.TAKEOFF and d.stream == "hold"


def test_arm_timeout_ends_mission_on_ground():
    s = Sim(cfg(mission={"start": "auto", "arm_timeout_s": 2.0}))
    s.run_until(Phase.ARM)
    d = s.step(40, armed=False)  # vehicle never arms (we do not respond)
    assert d.phase == Phase.DONE and d.exit_code == EXIT_MISSION_FAILED
    assert s.commands.count(("arm",)) >= 2  # retried
    assert "not armed" in s.sm.outcome


def test_ardupilot_guided_is_asked_for_without_a_prestream():
    """ArduCopter's GUIDED needs no setpoint stream first (PX4's OFFBOARD does): the mode is asked for on the first
    streaming tick, not after preoffboard_s."""
    s = Sim(cfg())
    s.set(needs_prestream=False)
    s.step()  # WAIT_LINK -> ... -> STREAM_SETPOINTS
    d = s.step()
    assert s.sm.phase == Phase.STREAM_SETPOINTS and ("set_mode", "offboard") in d.commands
    px4 = Sim(cfg())
    px4.step(2)
    assert all(("set_mode", "offboard") not in x.commands for x in px4.decisions)


@pytest.mark.parametrize("result", ["DENIED", "FAILED", "TEMPORARILY_REJECTED"])
def test_refused_takeoff_is_aborted_on_the_ground_at_once(result):
    s = Sim(cfg(mission={"start": "auto", "takeoff_timeout_s": 30.0}))
    s.run_until(Phase.TAKEOFF)
    d = s.step(3)
    assert s.sm.phase == Phase.TAKEOFF  # no answer yet: climbing
    t_refused = s.t
    d = s.step(takeoff_result=result)
    assert s.sm.phase == Phase.LAND and ("land",) in d.commands
    assert s.sm.outcome == f"takeoff refused by the autopilot ({result})"
    d = s.step(40)  # still on the ground and armed: done after 3 s, not after takeoff_timeout_s
    assert d.phase == Phase.DONE and d.exit_code == EXIT_MISSION_FAILED
    assert s.t - t_refused < 5.0 and "takeoff refused" in s.sm.outcome
    assert ("arm",) not in s.commands[s.commands.index(("land",)):]  # never re-armed


def test_accepted_or_unanswered_takeoff_keeps_climbing():
    for result in ("ACCEPTED", "IN_PROGRESS", ""):
        s = Sim(cfg())
        s.run_until(Phase.TAKEOFF)
        s.step(5, takeoff_result=result)
        assert s.sm.phase == Phase.TAKEOFF, result


def test_pilot_override_in_track_stops_commanding_forever():
    s = Sim(cfg())
    s.fly_to_track()
    s.step(3)
    d = s.step(offboard=False, mode="posctl")
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.PILOT_OVERRIDE and d.stream == "none"
    assert any("stopped commanding" in e for e in d.events)
    n = len(s.commands)
    # even when OFFBOARD comes back (pilot flips the switch), we do not take control again
    d = s.step(50, offboard=True, mode="offboard")
    assert s.sm.fault == Fault.PILOT_OVERRIDE and d.stream == "none" and not d.run_planner
    assert len(s.commands) == n
    d = s.step(5, in_air=False, armed=False, offboard=False, mode="posctl")
    assert d.phase == Phase.DONE and d.exit_code == EXIT_HANDED_BACK


@pytest.mark.parametrize("mode_ok", ["offboard", "hold"])
def test_restart_in_air_resume_never_arms_or_takes_off(mode_ok):
    s = Sim(cfg(failsafe={"on_restart_in_air": "resume"}))
    s.set(armed=True, in_air=True, pos_enu_m=(1.0, 2.0, 1.5), offboard=mode_ok == "offboard",
          autopilot_hold=mode_ok == "hold", mode=mode_ok)
    d = s.step()
    assert d.phase == Phase.STREAM_SETPOINTS and d.stream == "hold" and d.setpoint.pos_enu_m == (1.0, 2.0, 1.5)
    d = s.run_until(Phase.TRACK)
    assert d.mission_start == "nearest" and d.stream == "plan"
    assert ("arm",) not in s.commands and not any(c[0] == "takeoff" for c in s.commands)
    assert (("set_mode", "offboard") in s.commands) == (mode_ok == "hold")


def test_restart_in_air_hold_and_pilot_mode():
    s = Sim(cfg(failsafe={"on_restart_in_air": "hold"}))
    s.set(armed=True, in_air=True, pos_enu_m=(1.0, 2.0, 1.5), offboard=True, mode="offboard")
    d = s.step(20)
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.RESTART_IN_AIR and d.stream == "hold"
    assert d.setpoint.pos_enu_m == (1.0, 2.0, 1.5) and s.commands == []
    # restarted while the pilot flies in POSCTL: even "resume" must not grab control
    s2 = Sim(cfg(failsafe={"on_restart_in_air": "resume"}))
    s2.set(armed=True, in_air=True, pos_enu_m=(1.0, 2.0, 1.5), offboard=False, mode="posctl")
    d = s2.step(30)
    assert d.stream == "none" and s2.commands == [] and s2.sm.fault == Fault.RESTART_IN_AIR
    assert any("keeps control" in e for x in s2.decisions for e in x.events)


def test_telemetry_timeout_holds_last_position_and_recovers():
    s = Sim(cfg())
    s.fly_to_track()
    s.set(pos_enu_m=(0.0, 3.0, 1.0))
    s.step(2)
    d = s.step(telemetry_ok=False)
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.TELEMETRY_TIMEOUT
    assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 3.0, 1.0)
    assert not d.clock_running and not d.run_planner
    d = s.step(20)
    assert d.fault == Fault.TELEMETRY_TIMEOUT and d.setpoint.pos_enu_m == (0.0, 3.0, 1.0)
    d = s.step(5, telemetry_ok=True, pos_enu_m=(0.0, 3.1, 1.0))
    assert d.phase == Phase.FAILSAFE  # needs recover_after_s of clean data
    d = s.step(8)
    assert d.phase == Phase.TRACK and d.stream == "plan" and d.clock_running
    assert s.commands.count(("arm",)) == 1


def test_telemetry_timeout_without_recover_then_hold_timeout_lands():
    s = Sim(cfg(failsafe={"recover": False, "hold_timeout_s": 3.0}))
    s.fly_to_track()
    s.step(telemetry_ok=False)
    d = s.step(10, telemetry_ok=True)
    assert d.phase == Phase.FAILSAFE
    s.run_until(Phase.LAND)
    d = s.step(12)
    assert ("land",) in s.commands


def test_planner_fallbacks_enter_failsafe_and_recover():
    s = Sim(cfg(planner={"max_fallback_plans": 3}))
    s.fly_to_track()
    d = s.step(2, plan_ok=False)
    assert d.phase == Phase.TRACK and d.stream == "plan"
    d = s.step(plan_ok=False)
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.PLANNER and d.stream == "hold" and d.run_planner
    d = s.step(3, plan_ok=False)
    assert d.fault == Fault.PLANNER
    d = s.step(12, plan_ok=True)
    assert d.phase == Phase.TRACK
    # a good plan in between resets the count
    s.step(2, plan_ok=False)
    s.step(plan_ok=True)
    d = s.step(2, plan_ok=False)
    assert d.phase == Phase.TRACK


def test_stale_obstacles_failsafe():
    s = Sim(cfg())
    s.fly_to_track()
    d = s.step(obstacles_ok=False)
    assert d.fault == Fault.STALE_OBSTACLES and d.stream == "hold" and not d.run_planner
    d = s.step(15, obstacles_ok=True)
    assert d.phase == Phase.TRACK


def test_link_loss_and_return_resumes_from_autopilot_hold():
    s = Sim(cfg())
    s.fly_to_track()
    s.set(pos_enu_m=(0.0, 2.0, 1.0))
    d = s.step(link_ok=False, telemetry_ok=False)
    assert d.fault == Fault.LINK_LOST and d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 2.0, 1.0)
    # the autopilot's own failsafe switched to HOLD meanwhile: not a pilot override
    d = s.step(10, offboard=False, autopilot_hold=True, mode="hold")
    assert d.fault == Fault.LINK_LOST
    n = len(s.commands)
    d = s.step(link_ok=True, telemetry_ok=True)
    assert ("set_mode", "offboard") in s.commands[n:] and d.stream == "hold"
    s.respond(d)
    d = s.run_until(Phase.TRACK)
    assert d.stream == "plan"


def test_telemetry_timeout_escalates_to_link_loss_and_resumes():
    """Link loss shows first as a telemetry timeout (0.5 s < 1.5 s); the autopilot's HOLD after it is no override."""
    s = Sim(cfg())
    s.fly_to_track()
    s.set(pos_enu_m=(0.0, 2.0, 1.0))
    d = s.step(telemetry_ok=False)
    assert d.fault == Fault.TELEMETRY_TIMEOUT
    d = s.step(10, link_ok=False)
    assert d.fault == Fault.LINK_LOST and d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 2.0, 1.0)
    s.set(offboard=False, autopilot_hold=True, mode="hold")
    d = s.step(link_ok=True, telemetry_ok=True)
    assert d.fault == Fault.LINK_LOST and ("set_mode", "offboard") in d.commands
    s.respond(d)
    d = s.run_until(Phase.TRACK)
    assert d.stream == "plan" and s.commands.count(("arm",)) == 1


def test_link_return_hold_option_hands_back():
    s = Sim(cfg(failsafe={"on_link_return": "hold"}))
    s.fly_to_track()
    s.step(3, link_ok=False)
    n = len(s.commands)
    d = s.step(link_ok=True, offboard=False, autopilot_hold=True, mode="hold")
    assert d.fault == Fault.PILOT_OVERRIDE and d.stream == "none"
    d = s.step(20)
    assert d.stream == "none" and s.commands[n:] == []


def test_link_return_still_offboard_recovers():
    s = Sim(cfg())
    s.fly_to_track()
    s.step(5, link_ok=False)
    d = s.step(15, link_ok=True)
    assert d.phase == Phase.TRACK


def test_sigterm_in_track_holds_then_lands():
    s = Sim(cfg(failsafe={"sigterm_hold_s": 1.0}))
    s.fly_to_track()
    s.set(pos_enu_m=(0.0, 4.0, 1.0))
    d = s.step(stop_requests=1)
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.STOP_REQUESTED and d.stream == "hold"
    assert d.setpoint.pos_enu_m == (0.0, 4.0, 1.0) and d.exit_code is None
    d = s.step(8)
    assert ("land",) not in s.commands
    d = s.run_until(Phase.LAND)
    d = s.step()
    s.respond(d)
    assert ("land",) in s.commands
    d = s.step(in_air=False, armed=False)
    assert d.exit_code == EXIT_OK and "stop request" in s.sm.outcome


def test_sigterm_at_speed_brakes_on_the_planner_then_holds_where_it_stopped_then_lands():
    """At speed a bare hold overshoots (SITL: 1.3 m from 2.9 m/s, into the wall): the planner keeps running with a
    reference that holds the vehicle's current position (re-anchored every tick, at the request's yaw) until the
    vehicle is slow; the hold then starts where it is."""
    s = Sim(cfg(failsafe={"sigterm_hold_s": 1.0}))
    s.fly_to_track()
    s.set(pos_enu_m=(0.0, 3.5, 1.6), speed_mps=2.9, plan_ok=True, yaw_rad=0.3)
    d = s.step(stop_requests=1)
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.STOP_REQUESTED
    assert d.stream == "plan" and d.run_planner and d.clock_running and d.setpoint is None
    assert d.hold_reference.pos_enu_m == (0.0, 3.5, 1.6) and d.hold_reference.vel_enu_mps == (0.0, 0.0, 0.0)
    assert d.hold_reference.yaw_rad == 0.3
    assert "brake on the planner from 2.9 m/s at (0.00, 3.50, 1.60)" in s.sm.transitions[-1][3]
    for k, v in enumerate((2.0, 1.2, 0.6, 0.3)):  # braking: the reference follows the vehicle, the yaw stays
        d = s.step(pos_enu_m=(0.0, 3.9 + 0.1 * k, 1.8), speed_mps=v, yaw_rad=0.5)
        assert d.stream == "plan" and d.hold_reference.pos_enu_m == (0.0, 3.9 + 0.1 * k, 1.8), (k, d)
        assert d.hold_reference.yaw_rad == 0.3
    assert ("land",) not in s.commands
    d = s.step(pos_enu_m=(0.0, 4.1, 1.8), speed_mps=0.1)
    assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 4.1, 1.8) and not d.run_planner
    assert d.hold_reference is None and any("braking ended after 0.5 s (0.10 m/s); holding at (0.00, 4.10, 1.80)"
                                            in e for e in d.events), d.events
    d = s.step(9)  # the 1 s hold counts from the stop, not from the request
    assert d.phase == Phase.FAILSAFE and d.stream == "hold" and ("land",) not in s.commands
    d = s.run_until(Phase.LAND)
    s.respond(s.step())
    assert ("land",) in s.commands
    d = s.step(in_air=False, armed=False)
    assert d.exit_code == EXIT_OK and "stop request" in s.sm.outcome


@pytest.mark.parametrize("case", ["slow", "off", "timeout", "telemetry", "bad_plans", "second_stop", "pilot"])
def test_sigterm_braking_ends_or_is_skipped(case):
    fs = {"sigterm_hold_s": 1.0, "brake_timeout_s": 1.0 if case == "timeout" else 4.0}
    if case == "off":
        fs["brake_on_stop"] = False
    s = Sim(cfg(failsafe=fs))
    s.fly_to_track()
    s.set(pos_enu_m=(0.0, 3.5, 1.6), speed_mps=0.4 if case == "slow" else 2.0, plan_ok=True)
    d = s.step(stop_requests=1)
    if case in ("slow", "off"):  # below brake_min_speed_mps (0.5), or switched off: the bare hold at once
        assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 3.5, 1.6) and d.hold_reference is None
        return
    assert d.stream == "plan" and d.hold_reference is not None and not d.freeze_obstacles  # the data is fresh
    if case == "timeout":
        d = s.step(10, pos_enu_m=(0.0, 3.7, 1.6), speed_mps=1.0)
        assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 3.7, 1.6)
        assert any("still 1.00 m/s after 1 s" in e for x in s.decisions for e in x.events)
    elif case == "telemetry":
        d = s.step(pos_enu_m=(0.0, 3.7, 1.6), telemetry_ok=False)
        assert d.stream == "hold" and any("link or telemetry lost" in e for e in d.events)
    elif case == "bad_plans":
        n = s.sm.cfg.planner.max_fallback_plans
        for _ in range(n - 1):
            assert s.step(plan_ok=False).stream == "plan"
        d = s.step(plan_ok=False)
        assert d.stream == "hold" and any(f"{n} consecutive fallback or unsafe plans" in e for e in d.events)
    elif case == "pilot":  # the pilot takes over while we brake: stop commanding and end, as asked
        d = s.step(offboard=False, mode="posctl")
        assert d.exit_code == EXIT_OK and d.stream == "none" and "pilot has control" in s.sm.outcome
        assert "mode changed to posctl while braking" in s.sm.outcome
        return
    else:  # a second request hands back at once, braking or not
        d = s.step(stop_requests=2)
        s.respond(d)
        assert d.stream == "hold" and ("set_mode", "hold") in s.commands
        d = s.run_until(Phase.DONE)
        assert d.exit_code == EXIT_OK and ("land",) not in s.commands
        return
    assert not s.step().run_planner  # holding from here on
    d = s.run_until(Phase.LAND)
    assert d.phase == Phase.LAND


@pytest.mark.parametrize("case", ["back", "settle", "off", "pilot", "link", "land"])
def test_stale_obstacles_at_speed_brake_among_the_last_obstacles_then_hold_and_recover(case):
    fs = {"recover_after_s": 1.0, "brake_on_stale_obstacles": case != "off"}  # opt-in
    if case == "land":
        fs["action"] = "land"
    s = Sim(cfg(failsafe=fs))
    s.fly_to_track()
    s.set(pos_enu_m=(0.0, 4.6, 2.3), speed_mps=2.6, plan_ok=True)
    d = s.step(obstacles_ok=False)
    if case == "land":  # failsafe.action = 'land' lands at once (checked spot, held first), no braking
        assert d.phase == Phase.LAND and d.stream == "hold" and d.hold_reference is None
        return
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.STALE_OBSTACLES
    if case == "off":
        assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 4.6, 2.3) and not d.freeze_obstacles
        return
    assert d.stream == "plan" and d.run_planner and d.freeze_obstacles and d.clock_running
    assert d.hold_reference.pos_enu_m == (0.0, 4.6, 2.3)
    assert "stale: brake on the planner from 2.6 m/s at (0.00, 4.60, 2.30) among the last plan's obstacles" \
        in s.sm.transitions[-1][3]
    d = s.step(2, pos_enu_m=(0.0, 4.9, 2.4), speed_mps=1.0)
    assert d.stream == "plan" and d.freeze_obstacles
    if case == "pilot":  # the pilot takes over: we stop commanding, but a stale feed does not end the process
        d = s.step(offboard=False, mode="posctl")
        assert d.fault == Fault.PILOT_OVERRIDE and d.stream == "none" and d.exit_code is None
        return
    if case == "link":  # (a stop request meanwhile keeps braking, among the last obstacles)
        d = s.step(stop_requests=1)
        assert d.fault == Fault.STOP_REQUESTED and d.stream == "plan" and d.freeze_obstacles
        assert d.hold_reference.pos_enu_m == (0.0, 4.9, 2.4)
        d = s.step(link_ok=False)
        assert d.stream == "hold" and not d.run_planner and d.hold_reference is None
        assert any("braking ended" in e and "link or telemetry lost" in e for e in d.events), d.events
        return
    if case == "back":  # the data is back: braking goes on until slow, among the source's obstacles again
        d = s.step(obstacles_ok=True, pos_enu_m=(0.0, 5.0, 2.4), speed_mps=0.6)
        assert d.stream == "plan" and d.hold_reference is not None and not d.freeze_obstacles
        d = s.step(speed_mps=0.1)
        assert any("stale_obstacles: braking ended after 0.4 s (0.10 m/s); holding at (0.00, 5.00, 2.40)"
                   in e for e in d.events), d.events
    else:
        d = s.step(pos_enu_m=(0.0, 5.0, 2.4), speed_mps=0.1)
        assert any("(0.10 m/s); holding at" in e for e in d.events), d.events
        d = s.step(5)
        assert d.phase == Phase.FAILSAFE and d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 5.0, 2.4)
        d = s.step(obstacles_ok=True)
    assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 5.0, 2.4) and d.hold_reference is None
    d = s.step(12)  # cleared for recover_after_s: tracking again
    assert d.phase == Phase.TRACK and d.stream == "plan" and d.hold_reference is None and not d.freeze_obstacles


def test_brake_config_needs_settle_below_min_speed():
    with pytest.raises(ConfigError, match=r"failsafe.brake_settle_speed_mps: 0.5 must be below "
                                          r"failsafe.brake_min_speed_mps \(0.5\)"):
        cfg(failsafe={"brake_settle_speed_mps": 0.5})
    with pytest.raises(ConfigError, match="brake_settle_speed_mps"):  # either braking needs it
        cfg(failsafe={"brake_on_stop": False, "brake_on_stale_obstacles": True, "brake_settle_speed_mps": 0.5})
    with pytest.raises(ConfigError, match="brake_settle_speed_mps"):
        cfg(failsafe={"brake_on_stop": False, "brake_on_planner": True, "brake_settle_speed_mps": 0.5})
    with pytest.raises(ConfigError, match="brake_settle_speed_mps"):
        cfg(failsafe={"brake_on_stop": False, "brake_on_planner": False, "brake_on_land": True,
                      "brake_settle_speed_mps": 0.5})
    with pytest.raises(ConfigError, match="brake_settle_speed_mps"):
        cfg(failsafe={"brake_on_stop": False, "brake_on_planner": False, "brake_on_land": False,
                      "brake_on_telemetry_timeout": True, "brake_settle_speed_mps": 0.5})
    off = cfg(failsafe={"brake_on_stop": False, "brake_on_stale_obstacles": False, "brake_on_planner": False,
                        "brake_on_land": False, "brake_on_telemetry_timeout": False, "brake_settle_speed_mps": 0.5})
    assert off.failsafe.brake_on_stop is False and off.failsafe.brake_on_stale_obstacles is False


def test_sigterm_handback_sets_hold_mode_and_exits():
    s = Sim(cfg(failsafe={"on_sigterm": "handback", "sigterm_hold_s": 0.5}))
    s.fly_to_track()
    s.step(stop_requests=1)
    d = s.run_until(Phase.DONE)
    assert d.exit_code == EXIT_OK and ("set_mode", "hold") in s.commands and ("land",) not in s.commands
    assert d.stream == "none"


def test_sigterm_on_ground_and_second_signal():
    s = Sim(cfg())
    s.step(3)
    d = s.step(stop_requests=1)
    assert d.phase == Phase.DONE and d.exit_code == EXIT_OK and s.commands == []
    s = Sim(cfg(failsafe={"sigterm_hold_s": 5.0}))
    s.fly_to_track()
    s.step(stop_requests=1)
    d = s.step(stop_requests=2)
    s.respond(d)
    d = s.run_until(Phase.DONE)
    assert ("set_mode", "hold") in s.commands and d.exit_code == EXIT_OK and s.t < 10


def test_mission_time_limit_lands_with_failure_code():
    s = Sim(cfg())
    s.fly_to_track()
    d = s.step(mission_over=True)
    assert d.phase == Phase.LAND
    for _ in range(15):
        s.respond(s.step())
    assert ("land",) in s.commands
    d = s.step(in_air=False, armed=False)
    assert d.exit_code == EXIT_MISSION_FAILED and "time limit" in s.sm.outcome


@pytest.mark.parametrize("case", ["at_speed", "slow", "off"])
def test_mission_time_limit_at_speed_brakes_on_the_planner_before_the_landing(case):
    """The mission time limit (or the goal) while flying at speed: no bare position hold at speed before the
    descent; the landing brakes on the planner first, then holds land_hold_s where the vehicle stopped, then
    lands there."""
    s = Sim(cfg(failsafe={"brake_on_land": case != "off"}))
    s.fly_to_track()
    s.set(pos_enu_m=(0.0, 3.5, 1.6), speed_mps=0.3 if case == "slow" else 2.7)
    d = s.step(mission_over=True)
    assert d.phase == Phase.LAND
    if case != "at_speed":
        assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 3.5, 1.6) and d.hold_reference is None
        return
    assert "brake on the planner from 2.7 m/s at (0.00, 3.50, 1.60) first" in s.sm.transitions[-1][3]
    assert d.stream == "plan" and d.run_planner and d.hold_reference.pos_enu_m == (0.0, 3.5, 1.6)
    d = s.step(3, pos_enu_m=(0.0, 4.1, 1.6), speed_mps=1.0, plan_ok=True)
    assert d.stream == "plan" and d.hold_reference.pos_enu_m == (0.0, 4.1, 1.6) and ("land",) not in s.commands
    d = s.step(pos_enu_m=(0.0, 4.2, 1.6), speed_mps=0.1, plan_ok=True)
    assert any("landing: braking ended" in e and "holding at (0.00, 4.20, 1.60)" in e for e in d.events), d.events
    assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 4.2, 1.6) and d.hold_reference is None
    for _ in range(15):
        s.respond(s.step())
    assert ("land",) in s.commands
    d = s.step(in_air=False, armed=False)
    assert d.exit_code == EXIT_MISSION_FAILED and "time limit" in s.sm.outcome


def test_at_goal_hold_keeps_tracking_past_the_time_limit_until_stopped():
    s = Sim(cfg(mission={"at_goal": "hold"}))
    s.fly_to_track()
    d = s.step(goal_reached=True)
    assert d.phase == Phase.TRACK and any("holding there" in e for e in d.events)
    d = s.step(20, mission_over=True)
    assert d.phase == Phase.TRACK and d.stream == "plan"
    s.step(stop_requests=1)
    s.run_until(Phase.LAND)
    for _ in range(15):
        s.respond(s.step())
    d = s.step(in_air=False, armed=False)
    assert d.exit_code == EXIT_OK


def test_failsafe_action_land():
    s = Sim(cfg(failsafe={"action": "land"}))
    s.fly_to_track()
    d = s.step(telemetry_ok=False)
    assert d.phase == Phase.LAND


obs_strategy = st.fixed_dictionaries({
    "link_ok": st.booleans(), "telemetry_ok": st.booleans(), "armed": st.booleans(), "in_air": st.booleans(),
    "offboard": st.booleans(), "autopilot_hold": st.booleans(), "landing": st.booleans(),
    "obstacles_ok": st.booleans(), "plan_ok": st.sampled_from([None, True, False]),
    "goal_reached": st.booleans(), "stop_requests": st.sampled_from([0, 0, 0, 0, 1, 2]),
    "z": st.floats(0.0, 3.0), "speed_mps": st.sampled_from([None, 0.0, 0.1, 1.0, 3.0]),
})


@settings(max_examples=60, deadline=None)
@given(seq=st.lists(st.tuples(obs_strategy, st.integers(1, 15)), min_size=1, max_size=25),
       start=st.sampled_from(["auto", "pilot"]), restart=st.sampled_from(["resume", "hold"]),
       stale_brake=st.booleans())
def test_invariants_under_random_observations(seq, start, restart, stale_brake):
    """Never arm or take off in the air; after a pilot override never command again; stop requests end."""
    sm = MissionStateMachine(cfg(mission={"start": start}, failsafe={"on_restart_in_air": restart,
                                                                     "brake_on_stale_obstacles": stale_brake}))
    t = 0.0
    overridden = False
    stop_seen = None
    for o, n in seq:
        z = o.pop("z")
        stops = o.pop("stop_requests")
        if stop_seen is not None:
            stops = max(stops, 1)
        for _ in range(n):
            t += DT
            obs = Observation(now_s=t, pos_enu_m=(0.0, 0.0, z), mode="x", stop_requests=stops, **o)
            d = sm.step(obs)
            if stops and stop_seen is None:
                stop_seen = t
            if obs.in_air:
                assert ("arm",) not in d.commands
            if overridden:
                assert d.commands == [] and d.stream == "none"
            if d.fault == Fault.PILOT_OVERRIDE:
                overridden = True
            assert d.stream in ("none", "hold", "plan")
            if d.stream == "hold":
                assert d.setpoint is not None
            if d.hold_reference is not None:  # braking: planning, streaming the plans, towards a finite hold
                assert d.stream == "plan" and d.run_planner and d.phase == Phase.FAILSAFE
                assert d.fault in (Fault.STOP_REQUESTED, Fault.STALE_OBSTACLES, Fault.PLANNER), d.fault
                assert all(math.isfinite(v) for v in d.hold_reference.pos_enu_m)
            assert not d.freeze_obstacles or d.hold_reference is not None
            if d.exit_code is not None:
                assert sm.phase == Phase.DONE
                return
    if stop_seen is not None:
        # a stop request finishes within hold + handback/land budget (when it keeps being observed)
        # (plus braking on the planner first, at most brake_timeout_s)
        assert t - stop_seen <= 4.0 + 1.0 + 3.0 + 30.0 + 3.5 + 1.0 or sm.phase == Phase.DONE


def test_never_arms_when_telemetry_is_stale_or_the_vehicle_reports_airborne():
    """Regression (found by the invariant property test): OFFBOARD accepted, then telemetry goes stale while the
    vehicle reports in_air. The machine must not send an arm command until telemetry is current and on ground."""
    s = Sim(cfg())
    for _ in range(40):  # stream setpoints until the machine asks for OFFBOARD
        d = s.step()
        if ("set_mode", "offboard") in d.commands:
            break
    else:
        pytest.fail(f"never asked for OFFBOARD: {[x.phase for x in s.decisions[-3:]]}")
    n_before = len(s.commands)
    d = s.step(5, offboard=True, in_air=True, telemetry_ok=False)
    assert ("arm",) not in s.commands[n_before:]
    d = s.step(5, offboard=True, in_air=True, telemetry_ok=True)
    assert ("arm",) not in s.commands[n_before:]
    d = s.step(3, offboard=True, in_air=False, telemetry_ok=True)
    assert ("arm",) in s.commands[n_before:], d


@pytest.mark.parametrize("case", ["settle", "slow", "off", "bad_brake_plans"])
def test_planner_failsafe_at_speed_brakes_on_the_planner_then_holds(case):
    """Too many fallback/unsafe plans at 2.7 m/s: a bare hold there overshot ~1 m into the wall on real PX4; the
    planner failsafe brakes on the planner first (as a stop request does), then holds where the vehicle stopped."""
    fs = {"recover_after_s": 1.0, "brake_on_planner": case != "off"}
    s = Sim(cfg(planner={"max_fallback_plans": 3}, failsafe=fs))
    s.fly_to_track()
    speed = 0.3 if case == "slow" else 2.7  # below brake_min_speed_mps (0.5): the bare hold at once
    s.set(pos_enu_m=(0.0, 3.5, 1.6), speed_mps=speed)
    s.step(2, plan_ok=False)
    d = s.step(plan_ok=False)
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.PLANNER and d.run_planner
    if case in ("slow", "off"):
        assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 3.5, 1.6) and d.hold_reference is None
        return
    assert d.stream == "plan" and d.hold_reference.pos_enu_m == (0.0, 3.5, 1.6) and not d.freeze_obstacles
    assert "brake on the planner from 2.7 m/s at (0.00, 3.50, 1.60)" in s.sm.transitions[-1][3]
    d = s.step(2, pos_enu_m=(0.0, 4.0, 1.6), speed_mps=1.2, plan_ok=True)  # the braking plans are good
    assert d.stream == "plan" and d.hold_reference.pos_enu_m == (0.0, 4.0, 1.6)  # re-anchored where it is
    assert d.phase == Phase.FAILSAFE  # braking is no recovery: no TRACK while braking
    if case == "bad_brake_plans":  # the braking plans fail too: hold where it is at once
        d = s.step(3, pos_enu_m=(0.0, 4.2, 1.6), plan_ok=False)
        assert any("planner: braking ended" in e and "3 consecutive fallback or unsafe plans" in e
                   for e in d.events), d.events
        assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 4.2, 1.6) and d.hold_reference is None
        return
    d = s.step(pos_enu_m=(0.0, 4.3, 1.6), speed_mps=0.1, plan_ok=True)
    assert any("planner: braking ended" in e and "(0.10 m/s); holding at (0.00, 4.30, 1.60)" in e
               for e in d.events), d.events
    assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 4.3, 1.6) and d.hold_reference is None
    d = s.step(12, plan_ok=True)  # good plans for recover_after_s after the hold began: tracking again
    assert d.phase == Phase.TRACK and d.stream == "plan" and d.hold_reference is None


def test_takeoff_completes_only_when_the_autopilot_reports_in_air():
    """PX4 SITL: "takeoff complete at 1.13 m" by the estimate while the vehicle was truly at 0.42 m; with the
    autopilot's landed state (EXTENDED_SYS_STATE) the takeoff waits for IN_AIR as well as the estimate."""
    s = Sim(cfg())
    s.run_until(Phase.TAKEOFF)
    d = s.step(5, in_air=True, autopilot_in_air=False, pos_enu_m=(0.0, 0.0, 1.0))  # estimate there, PX4: not
    assert d.phase == Phase.TAKEOFF and d.stream == "hold" and d.mission_start is None
    d = s.step(autopilot_in_air=True, pos_enu_m=(0.0, 0.0, 0.5))  # in the air, far below the target
    assert d.phase == Phase.TAKEOFF
    d = s.step(pos_enu_m=(0.0, 0.0, 0.9))
    assert d.phase == Phase.TRACK and d.mission_start == "zero"
    assert "autopilot reports IN_AIR" in s.sm.transitions[-1][3]
    # without a landed state from the autopilot: the estimate-based in_air rule and the altitude
    s = Sim(cfg())
    s.run_until(Phase.TAKEOFF)
    d = s.step(3, in_air=False, autopilot_in_air=None, pos_enu_m=(0.0, 0.0, 1.0))
    assert d.phase == Phase.TAKEOFF
    d = s.step(in_air=True)
    assert d.phase == Phase.TRACK and "no landed state: by estimate" in s.sm.transitions[-1][3]


@pytest.mark.parametrize("fault", ["link", "telemetry"])
def test_failsafe_during_takeoff_resumes_the_takeoff_and_starts_the_clock_there(fault):
    """A fault during the takeoff used to resume straight into TRACK: the takeoff never completed and the mission
    clock was never set (real PX4: a vehicle sank back to the ground). It resumes into TAKEOFF now; the climb
    ramp goes on from the current height; the takeoff completes, and the mission clock starts, then."""
    s = Sim(cfg(failsafe={"recover_after_s": 1.0}))
    s.run_until(Phase.TAKEOFF)
    d = s.step(10, in_air=True, autopilot_in_air=True, pos_enu_m=(0.0, 0.0, 0.5))
    assert d.phase == Phase.TAKEOFF
    d = s.step(**({"link_ok": False} if fault == "link" else {"telemetry_ok": False}))
    assert d.phase == Phase.FAILSAFE and d.fault == (Fault.LINK_LOST if fault == "link" else Fault.TELEMETRY_TIMEOUT)
    d = s.step(3)
    d = s.step(link_ok=True, telemetry_ok=True)
    ds = [s.step() for _ in range(12)]
    assert s.sm.phase == Phase.TAKEOFF, s.sm.transitions
    assert any("resuming the takeoff" in r for *_x, r in s.sm.transitions), s.sm.transitions
    assert all(not x.clock_running and x.mission_start is None for x in ds)
    climb = [x.setpoint.pos_enu_m[2] for x in ds if x.phase == Phase.TAKEOFF]
    assert climb and climb[0] >= 0.5 - 1e-9 and climb == sorted(climb)  # on from 0.5 m, not back down to 0.3 m
    d = s.step(pos_enu_m=(0.0, 0.0, 0.95))
    assert d.phase == Phase.TRACK and d.mission_start == "zero" and d.clock_running


def test_stale_obstacles_during_a_planner_hold_take_over_the_reason():
    """In FAILSAFE (planner), obstacle data going stale becomes the fault (plans on stale data cannot clear it);
    it recovers only once the data is fresh again."""
    s = Sim(cfg(planner={"max_fallback_plans": 3}, failsafe={"recover_after_s": 1.0}))
    s.fly_to_track()
    s.set(speed_mps=0.1)
    s.step(3, plan_ok=False)
    assert s.sm.fault == Fault.PLANNER
    d = s.step(obstacles_ok=False)
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.STALE_OBSTACLES, s.sm.transitions[-1]
    assert "during planner" in s.sm.transitions[-1][3]
    d = s.step(15, plan_ok=True)  # good plans on stale data: still holding
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.STALE_OBSTACLES
    d = s.step(12, obstacles_ok=True)
    assert d.phase == Phase.TRACK


@pytest.mark.parametrize("case", ["settle", "telemetry_back", "slow", "off", "no_plan"])
def test_telemetry_timeout_at_speed_brakes_from_the_propagated_state_then_holds_there(case):
    """Position telemetry stops at 2.7 m/s: the last fix is behind the vehicle and a hold there flies it back after
    overshooting by its braking distance. It brakes on the planner from the last state propagated along the plan
    in force (Observation.plan_pos_enu_m / plan_speed_mps: what the autopilot tracks), re-anchored on the
    propagation every tick, then holds where the propagation says it stopped; with telemetry back mid-braking it
    brakes on the measured state, then the usual recovery."""
    fs = {"recover_after_s": 1.0, "brake_on_telemetry_timeout": case != "off"}
    s = Sim(cfg(failsafe=fs))
    s.fly_to_track()
    speed = 0.3 if case == "slow" else 2.7
    plan = {} if case == "no_plan" else {"plan_pos_enu_m": (0.0, 3.8, 1.6), "plan_speed_mps": speed}
    s.set(pos_enu_m=(0.0, 3.5, 1.6), speed_mps=speed, plan_ok=True)
    d = s.step(telemetry_ok=False, **plan)
    assert d.phase == Phase.FAILSAFE and d.fault == Fault.TELEMETRY_TIMEOUT
    if case in ("slow", "off", "no_plan"):  # a hold: where the plan in force says (no plan: the last fix)
        assert d.stream == "hold" and not d.run_planner and d.hold_reference is None
        assert d.setpoint.pos_enu_m == ((0.0, 3.5, 1.6) if case == "no_plan" else (0.0, 3.8, 1.6))
        return
    assert d.stream == "plan" and d.run_planner and d.propagate_state and d.clock_running
    assert d.hold_reference.pos_enu_m == (0.0, 3.8, 1.6)
    assert "from the last state propagated along the plan in force (2.7 m/s at (0.00, 3.80, 1.60))" in \
        s.sm.transitions[-1][3]
    d = s.step(2, plan_pos_enu_m=(0.0, 4.1, 1.6), plan_speed_mps=1.1, plan_ok=True)  # the braking plans
    assert d.stream == "plan" and d.propagate_state and d.hold_reference.pos_enu_m == (0.0, 4.1, 1.6)
    assert d.phase == Phase.FAILSAFE
    if case == "telemetry_back":  # measured again: brake on the measured state until slow
        d = s.step(telemetry_ok=True, pos_enu_m=(0.0, 4.15, 1.6), speed_mps=0.9)
        assert d.stream == "plan" and not d.propagate_state and d.hold_reference.pos_enu_m == (0.0, 4.15, 1.6)
        d = s.step(pos_enu_m=(0.0, 4.2, 1.6), speed_mps=0.1)
        assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 4.2, 1.6)
        d = s.step(12, plan_ok=True)
        assert d.phase == Phase.TRACK
        return
    d = s.step(plan_pos_enu_m=(0.0, 4.3, 1.6), plan_speed_mps=0.1)
    assert any("telemetry_timeout: braking ended" in e and "(0.10 m/s by the plan in force); holding at "
               "(0.00, 4.30, 1.60) (propagated)" in e for e in d.events), d.events
    assert d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 4.3, 1.6) and not d.run_planner
    d = s.step(3, plan_pos_enu_m=(0.0, 4.3, 1.6), plan_speed_mps=0.0)  # still no telemetry: the hold stays
    assert d.phase == Phase.FAILSAFE and d.stream == "hold" and d.setpoint.pos_enu_m == (0.0, 4.3, 1.6)
    d = s.step(12, telemetry_ok=True, pos_enu_m=(0.0, 4.35, 1.6), speed_mps=0.0)
    assert d.phase == Phase.TRACK

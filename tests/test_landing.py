"""Landing-spot check (flightstack.onboard.landing) against the exact collision test, and its use by the
onboard state machine before LAND."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flightstack.collision.scale import min_scale
from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.onboard.config import config_from_dict
from flightstack.onboard.landing import LandingSearch, find_landing_spot
from flightstack.onboard.state_machine import MissionStateMachine, Observation, Phase

WALL = Polytope.box((1.5, 0.15, 1.0), (-0.6, 5.0, 1.0), name="wall")  # sim.world's wall: top at z = 2
SLAB = Polytope.box((8.0, 8.0, 0.1), (0.0, 0.0, 1.0), name="slab")  # a 16 m wide roof at z = 1
BODY = quadrotor_body()
I3 = np.eye(3)


def _body_alpha(pos: np.ndarray, obstacles: list[Polytope]) -> float:
    """Smallest exact alpha* of any body part (yaw 0) against any obstacle at ``pos`` (HiGHS LP)."""
    return min(min_scale(part, I3, pos, ob) for part in BODY for ob in obstacles)


def _path_alpha(a: np.ndarray, b: np.ndarray, obstacles: list[Polytope], n: int = 60) -> float:
    return min(_body_alpha(a + (b - a) * k / (n - 1), obstacles) for k in range(n))


def test_clear_descent_lands_in_place():
    spot = find_landing_spot(BODY, [WALL], (0.0, 3.0, 1.5))
    assert spot.clear and not spot.relocated and spot.pos_enu_m == (0.0, 3.0, 1.5) and spot.blocked_by == ()


@pytest.mark.parametrize("pos", [(0.06, 5.2, 3.0), (-0.6, 5.0, 2.6), (0.8, 4.9, 2.3)])
def test_descent_onto_the_wall_top_moves_to_a_clear_spot(pos):
    """Measured in SITL: a stop request above the wall landed the vehicle on the wall's top. The spot found
    instead is clear for the whole descent and the straight move there, by the exact per-part test."""
    p = np.asarray(pos)
    assert _path_alpha(p, np.array([p[0], p[1], 0.1]), [WALL]) < 1.0  # straight down hits the wall
    spot = find_landing_spot(BODY, [WALL], pos)
    assert spot.relocated and spot.clear and spot.blocked_by == ("wall",) and "wall" in spot.message
    q = np.asarray(spot.pos_enu_m)
    assert q[2] == pytest.approx(p[2]) and np.linalg.norm(q - p) <= 5.0 + 1e-9
    clearance = LandingSearch().clearance_m
    assert _path_alpha(p, q, [WALL]) >= 1.0
    assert _path_alpha(q, np.array([q[0], q[1], 0.1]), [WALL]) >= 1.0
    # and with the clearance: the wall grown by it still misses the descent
    grown = Polytope(WALL.A, WALL.b + clearance, name="grown")
    assert _path_alpha(q, np.array([q[0], q[1], 0.1]), [grown]) >= 1.0


def test_no_clear_spot_within_the_radius_is_reported():
    spot = find_landing_spot(BODY, [SLAB], (0.0, 0.0, 2.0), LandingSearch(max_radius_m=3.0))
    assert not spot.clear and not spot.relocated and spot.pos_enu_m == (0.0, 0.0, 2.0)
    assert "no clear spot within 3 m" in spot.message and spot.blocked_by == ("slab",)
    # a larger radius finds the edge of the roof (8 m + body + clearance away)
    far = find_landing_spot(BODY, [SLAB], (0.0, 0.0, 2.0), LandingSearch(max_radius_m=10.0, n_directions=4))
    assert far.clear and far.relocated and max(abs(far.pos_enu_m[0]), abs(far.pos_enu_m[1])) > 8.0


def test_transit_through_an_obstacle_is_not_taken():
    """A spot whose descent is clear but behind a post at flight altitude is rejected for the move."""
    post = Polytope.box((0.2, 0.2, 3.0), (0.0, 5.8, 3.0), name="post")  # right next to the wall, on the +y side
    spot = find_landing_spot(BODY, [WALL, post], (0.0, 5.0, 2.6), LandingSearch(n_directions=4))
    q = np.asarray(spot.pos_enu_m)
    assert spot.clear and spot.relocated
    assert _path_alpha(np.array([0.0, 5.0, 2.6]), q, [WALL, post]) >= 1.0


def test_bad_inputs_name_the_field():
    with pytest.raises(ValueError, match="pos_enu_m"):
        find_landing_spot(BODY, [WALL], (0.0, float("nan"), 1.0))
    with pytest.raises(ValueError, match="max_radius_m"):
        LandingSearch(max_radius_m=0.0)
    with pytest.raises(ValueError, match="parts is empty"):
        find_landing_spot([], [WALL], (0.0, 0.0, 1.0))


# ----------------------------------------------------------------------------------------- state machine
def _sm_at_goal(spot_fn, **mission):
    cfg = config_from_dict({"mission": {"start": "auto", **mission}})
    sm = MissionStateMachine(cfg, landing_spot=spot_fn)
    sm.phase = Phase.TRACK
    sm.entered_s = 0.0
    obs = Observation(now_s=1.0, link_ok=True, telemetry_ok=True, armed=True, in_air=True, offboard=True,
                      mode="offboard", pos_enu_m=(0.06, 5.2, 3.0), speed_mps=0.0, goal_reached=True)
    return sm, obs


def test_state_machine_moves_to_the_clear_spot_before_landing():
    sm, obs = _sm_at_goal(lambda pos: find_landing_spot(BODY, [WALL], pos))
    d = sm.step(obs)
    assert sm.phase == Phase.LAND and any("descent blocked by wall" in e for e in d.events), d.events
    spot = d.setpoint.pos_enu_m
    assert d.stream == "hold" and spot != obs.pos_enu_m and spot[2] == pytest.approx(3.0)
    t = obs.now_s
    for _ in range(30):  # not there yet: keep holding the spot, no land command
        t += 0.1
        d = sm.step(dataclasses.replace(obs, now_s=t))
        assert d.stream == "hold" and d.setpoint.pos_enu_m == spot and ("land",) not in d.commands
    at = dataclasses.replace(obs, pos_enu_m=spot, speed_mps=0.1)
    events, cmds = [], []
    for _ in range(20):  # there: land_hold_s (1 s) at the spot, then LAND
        t += 0.1
        d = sm.step(dataclasses.replace(at, now_s=t))
        events += d.events
        cmds += d.commands
    assert "landing: at the clear landing spot" in events and ("land",) in cmds
    assert d.setpoint is None or d.setpoint.pos_enu_m == spot


def test_stop_request_over_the_wall_moves_to_the_clear_spot_before_landing():
    """SIGTERM (stop request) while over the wall: hold for failsafe.sigterm_hold_s, then the landing-spot check;
    the land command waits until the vehicle is at the clear spot (the stop path skipped the relocation before and
    landed on the wall's top in the SITL restart test)."""
    sm, obs = _sm_at_goal(lambda pos: find_landing_spot(BODY, [WALL], pos))
    obs = dataclasses.replace(obs, goal_reached=False)
    t = obs.now_s
    events, cmds = [], []
    for _ in range(80):  # 1 s of stop hold, then relocation: never a land command while away from the spot
        t += 0.1
        d = sm.step(dataclasses.replace(obs, now_s=t, stop_requests=1))
        events += d.events
        cmds += d.commands
    assert any("descent blocked by wall" in e for e in events), events
    assert sm.phase == Phase.LAND and ("land",) not in cmds
    spot = d.setpoint.pos_enu_m
    assert d.stream == "hold" and spot != obs.pos_enu_m
    at = dataclasses.replace(obs, pos_enu_m=spot, speed_mps=0.1, stop_requests=1)
    for _ in range(20):
        t += 0.1
        d = sm.step(dataclasses.replace(at, now_s=t))
        cmds += d.commands
    assert ("land",) in cmds


def test_state_machine_lands_anyway_after_the_relocate_timeout_and_says_so():
    sm, obs = _sm_at_goal(lambda pos: find_landing_spot(BODY, [WALL], pos), land_relocate_timeout_s=2.0)
    sm.step(obs)
    events, cmds = [], []
    t = obs.now_s
    for _ in range(50):
        t += 0.1
        d = sm.step(dataclasses.replace(obs, now_s=t))
        events += d.events
        cmds += d.commands
    assert any("clear spot not reached in 2 s" in e for e in events) and ("land",) in cmds


def test_state_machine_without_check_or_with_check_off_lands_in_place():
    for sm, obs in (_sm_at_goal(None), _sm_at_goal(lambda pos: find_landing_spot(BODY, [WALL], pos),
                                                   land_check_clear=False)):
        d = sm.step(obs)
        assert sm.phase == Phase.LAND and d.setpoint.pos_enu_m == obs.pos_enu_m


def test_state_machine_survives_a_failing_spot_check():
    def broken(pos):
        raise ValueError("no geometry")

    sm, obs = _sm_at_goal(broken)
    d = sm.step(obs)
    assert sm.phase == Phase.LAND and d.setpoint.pos_enu_m == obs.pos_enu_m
    assert any("landing-spot check failed (ValueError: no geometry)" in e for e in d.events)


def test_onboard_process_checks_the_landing_spot_against_mission_and_received_obstacles(tmp_path):
    """The onboard process's landing_spot: the mission's wall (no link or bus needed) and an obstacle received
    as a second obstacle source (a StaticObstacles, the source class the loop uses for the mission file) both count."""
    from flightstack.onboard.loop import OnboardProcess, StaticObstacles
    from flightstack.onboard.mission import mission_from_scenario
    from sim.world import make_scenario

    cfg = config_from_dict({"mission": {"start": "auto"}})
    proc = OnboardProcess(cfg, mission=mission_from_scenario(make_scenario("wall", 0)))
    spot = proc.landing_spot((0.06, 5.2, 3.0))
    assert spot.relocated and spot.blocked_by == ("wall",)
    assert not proc.landing_spot((0.0, 3.0, 1.0)).relocated
    proc.obstacle_source = StaticObstacles([Polytope.box((0.5, 0.5, 0.5), (0.0, 3.0, 0.5), name="crate")])
    spot = proc.landing_spot((0.0, 3.0, 1.8))
    assert spot.relocated and spot.blocked_by == ("crate",)


def test_the_onboard_landing_keeps_the_estimates_clearance_too():
    """OnboardProcess.landing_spot adds the clearance budget's estimate part (k sigma_h, k = 2) to land_clearance_m:
    a descent 0.45 m from the wall is clear with the exact estimate and moved away from the wall with PX4's
    sigma_h 0.3 m (issue 17: a real PX4 landing touched an obstacle with the estimate 0.68 m off)."""
    from flightstack.onboard.config import config_from_dict
    from flightstack.onboard.loop import OnboardProcess
    from flightstack.onboard.mission import mission_from_scenario
    from flightstack.planners.registry import make_planner
    from sim.world import make_scenario

    proc = OnboardProcess(config_from_dict({}), mission=mission_from_scenario(make_scenario("wall", 0)),
                          planner=make_planner("scale_admm"))
    pos = (0.0, 4.85 - 0.2 - 0.45, 1.5)  # the body's front edge (0.2 m) 0.45 m before the wall's face
    exact = proc.landing_spot(pos)
    assert exact.clear and not exact.relocated, exact.message
    px4 = proc.landing_spot(pos, sigma_enu_m=np.array([0.3, 0.3, 0.3]))
    assert px4.clear and px4.relocated and px4.blocked_by == ("wall",), px4.message
    q = np.asarray(px4.pos_enu_m)
    grown = Polytope(WALL.A, WALL.b + 0.3 + 0.6, name="grown")  # land_clearance_m + 2 sigma_h
    assert _path_alpha(q, np.array([q[0], q[1], 0.1]), [grown]) >= 1.0

"""Fleet: other vehicles' published plans as moving obstacles (real loopback Zenoh sessions), the exact
vehicle-vehicle separation judge, and two vehicles on crossing routes in SITL (mock autopilots, perception and
onboard processes per vehicle, one Zenoh session), judged on both autopilots' ground truth."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import numpy as np
import pytest

from flightstack.bus import FleetView, PlanPublisher, StatePublisher, open_session, zenoh_config
from flightstack.geometry.robot import quadrotor_body
from flightstack.onboard.config import ConfigError, config_from_dict
from flightstack.onboard.fleet_obstacles import FleetObstacles, obstacle_id
from flightstack.planners.base import Plan, PlanStatus
from flightstack.sitl.fleet import (
    crossing_scenarios,
    reference_crossing_time_s,
    run_sitl_fleet,
    vehicle_separation,
)


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _until(pred: Callable[[], bool], action: Callable[[], None], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        action()
        for _ in range(10):
            if pred():
                return True
            time.sleep(0.02)
    return pred()


@pytest.mark.timeout(60)
def test_other_vehicles_plan_becomes_a_moving_box_on_our_time_axis() -> None:
    """uav2's plan (stamp = bus time of its first state) seen by uav1 over real Zenoh: a box along the planned
    positions at our planner times; stale plans are dropped (counted) for the state, then for nothing."""
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    s1 = open_session(zenoh_config("peer", listen=[ep]))
    s2 = open_session(zenoh_config("peer", connect=[ep]))
    try:
        view = FleetView(s1, topics=("state", "plan"), exclude="uav1")
        fleet = FleetObstacles(view, half_width_m=0.4, half_height_m=0.2, max_age_s=0.5)
        pl, st = PlanPublisher(s2, "uav2"), StatePublisher(s2, "uav2")
        own_pl = PlanPublisher(s1, "uav1")  # our own plan: excluded
        states = np.zeros((17, 9))
        states[:, 0] = np.linspace(0.0, 1.6, 17)  # 1 m/s east
        states[:, 2] = 1.5
        plan = Plan(t0_s=42.0, dt_s=0.1, states=states, inputs=np.zeros((16, 4)), status=PlanStatus.CONVERGED)
        w_plan = time.time()

        def send() -> None:
            pl.publish(plan, w_plan)
            st.publish([5.0, 5.0, 1.0], [0.0, -1.0, 0.0], [1, 0, 0, 0], time.time())
            own_pl.publish(plan, w_plan)

        assert _until(lambda: "uav2" in view.plans() and "uav2" in view.states(), send)
        # our state: planner time 10.0 measured at bus time w_plan - 0.3 -> uav2's states[k] at 10.3 + 0.1 k
        obs = fleet.obstacles(10.0, w_plan - 0.3)
        assert [o.id for o in obs] == [obstacle_id("uav2")]
        m = obs[0]
        for k in (0, 5, 16):
            np.testing.assert_allclose(m.at(10.3 + 0.1 * k).aabb()[0], states[k, 0:3] - [0.4, 0.4, 0.2], atol=1e-6)
        np.testing.assert_allclose(m.translation_at(10.3 + 2.6)[0], 2.6, atol=1e-6)  # 1 m/s past the plan's end
        assert fleet.counts()["used"] == {"uav2/plan": 1}
        # the plan goes stale (nothing sent): the fresh state stands in, then it goes stale too
        time.sleep(0.6)
        st.publish([5.0, 5.0, 1.0], [0.0, -1.0, 0.0], [1, 0, 0, 0], time.time())
        assert _until(lambda: view.age_s("uav2", "state") < 0.3, lambda: None, 5.0)
        w = time.time()
        obs = fleet.obstacles(20.0, w)
        assert len(obs) == 1 and fleet.counts()["dropped"] == {"uav2/stale_plan": 1}
        stamp = view.states()["uav2"].stamp_s  # the state at bus time `stamp` is at our planner time 20 + stamp - w
        lo = obs[0].at(21.0).aabb()[0]  # moving south at 1 m/s
        assert lo[1] == pytest.approx(5.0 - 0.4 - (21.0 - (20.0 + stamp - w)), abs=1e-6)
        time.sleep(0.6)
        assert fleet.obstacles(30.0, time.time()) == []
        c = fleet.counts()
        assert c["dropped"] == {"uav2/stale_plan": 2, "uav2/stale_state": 1} and c["n_dropped"] == 3
        fleet.close()
    finally:
        s1.close()
        s2.close()


@pytest.mark.timeout(60)
def test_zenoh_obstacles_with_a_velocity_reach_the_planner_as_moving_obstacles() -> None:
    """A perception snapshot (real Zenoh) with one moving and one static obstacle: the onboard's obstacle source
    hands the planner a MovingObstacle (bus stamp -> planner time) and the Polytope."""
    from flightstack.bus import ObstaclePublisher
    from flightstack.geometry import Polytope
    from flightstack.onboard.loop import ZenohObstacles
    from flightstack.planners.base import MovingObstacle

    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    s1 = open_session(zenoh_config("peer", listen=[ep]))
    s2 = open_session(zenoh_config("peer", connect=[ep]))
    try:
        cfg = config_from_dict({"vehicle": {"name": "uav1"}, "obstacles": {"source": "zenoh", "connect": [ep]}})
        src = ZenohObstacles(cfg, s1)
        pub = ObstaclePublisher(s2, "uav1")
        box = Polytope.box((0.3, 0.3, 0.3), (4.0, 0.0, 1.5))
        wall = Polytope.box((0.1, 2.0, 1.0), (6.0, 0.0, 1.0))
        stamp = time.time()
        assert _until(lambda: src.map.snapshot is not None,
                      lambda: pub.publish([box, wall], stamp, ids=["walker", "wall"],
                                          velocities_enu_mps=[[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]))
        obs = src.planner_obstacles(5.0, stamp + 0.5)  # our state: planner time 5.0 at bus time stamp + 0.5
        assert isinstance(obs[0], MovingObstacle) and obs[0].id == "walker" and isinstance(obs[1], Polytope)
        np.testing.assert_allclose(obs[0].at(5.0).aabb()[0], [3.7, 0.5 - 0.3, 1.2], atol=1e-6)  # 0.5 s after stamp
        np.testing.assert_allclose(obs[0].at(6.0).aabb()[0], [3.7, 1.5 - 0.3, 1.2], atol=1e-6)
        assert obs[1].name == "wall" and obs[1] is src.map.snapshot.obstacles[1].polytope
        src.close()
    finally:
        s1.close()
        s2.close()


def test_fleet_config_table_is_validated() -> None:
    cfg = config_from_dict({"fleet": {"enabled": True, "vehicle_half_width_m": 0.5},
                            "obstacles": {"connect": ["tcp/127.0.0.1:7447"]}})
    assert cfg.fleet.enabled and cfg.fleet.avoid_vehicles and cfg.fleet.vehicle_half_width_m == 0.5
    with pytest.raises(ConfigError, match="fleet.max_plan_age_s"):
        config_from_dict({"fleet": {"max_plan_age_s": 0.0}})
    with pytest.raises(ConfigError, match="fleet.avoid_vehicles"):
        config_from_dict({"fleet": {"avoid_vehicles": "yes"}})
    with pytest.raises(ConfigError, match="obstacles.connect"):
        config_from_dict({"fleet": {"enabled": True}, "obstacles": {"connect": []}})


def test_vehicle_separation_exact_judge() -> None:
    """Two straight crossings sampled like the autopilot's truth: simultaneous = bodies overlap; 3 s apart = the
    clearance holds; the clocks are aligned by each autopilot's monotonic t = 0."""
    t = np.arange(0.0, 8.0, 0.02)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1))
    a = {"t": t, "pos_enu": np.stack([t - 4.0, 0 * t, 0 * t + 1.5], 1), "quat_wxyz": q}
    b = {"t": t, "pos_enu": np.stack([0 * t, t - 4.0, 0 * t + 1.5], 1), "quat_wxyz": q}
    parts = quadrotor_body()
    hit = vehicle_separation([a, b], [100.0, 100.0], parts, clearance_m=0.2)
    assert not hit["ok"] and hit["bodies_touched"] and hit["min_center_distance_m"] < 0.05
    # b's autopilot started 3 s later on the monotonic clock: b crosses the origin 3 s after a
    miss = vehicle_separation([a, b], [100.0, 103.0], parts, clearance_m=0.2)
    assert miss["ok"] and not miss["bodies_touched"] and miss["min_center_distance_m"] > 1.0
    # 0.5 m apart side by side (the bodies, about 0.39 m wide, 0.11 m apart): clearance violated, not touching
    c = {"t": t, "pos_enu": np.stack([t - 4.0, 0 * t + 0.5, 0 * t + 1.5], 1), "quat_wxyz": q}
    d = {"t": t, "pos_enu": np.stack([t - 4.0, 0 * t, 0 * t + 1.5], 1), "quat_wxyz": q}
    near = vehicle_separation([c, d], [0.0, 0.0], parts, clearance_m=0.2)
    assert not near["ok"] and not near["bodies_touched"] and near["min_alpha_grown"] < 1.0
    assert near["min_alpha_true"] >= 1.0  # the true parts: apart
    ok = vehicle_separation([c, d], [0.0, 0.0], parts, clearance_m=0.05)
    assert ok["ok"] and ok["min_alpha_grown"] >= 1.0


def test_crossing_scenarios_cross_at_the_same_time() -> None:
    scenarios, obstacles = crossing_scenarios()
    t = reference_crossing_time_s(scenarios)
    assert t == pytest.approx(scenarios[0].reference.duration_s / 2, abs=0.05)
    for sc in scenarios:
        assert sc.obstacles == obstacles and np.linalg.norm(sc.goal_enu_m - sc.start_enu_m) > 7


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(150)
def test_sitl_two_vehicles_crossing_avoid_each_other(tmp_path) -> None:
    """Both reach their goals and land, neither hits the world's obstacle, and the bodies keep 0.2 m (exact check
    on both autopilots' ground truth); each onboard planned around the other vehicle's published plan."""
    r = run_sitl_fleet("crossing", work=tmp_path / "fleet", planner_options={"budget_s": 0.05}, timeout_s=85.0)
    sep = r["separation"]
    info = {v: {k: x[k] for k in ("reached_goal", "landed", "collision", "onboard_outcome", "deadline_misses",
                                  "fleet", "plans")} for v, x in r["vehicles"].items()}
    assert r["problems"] == [], r["problems"]
    for v, x in r["vehicles"].items():
        assert x["fleet"]["used"].get(f"{'uav2' if v == 'uav1' else 'uav1'}/plan", 0) > 20, info
        assert x["collision"] is False, (v, x["collision_event"])
        assert x["reached_goal"] and x["landed"], info
    assert sep["ok"], (sep, info)
    assert r["success"], (sep, info)
    # the recording holds what uav1's planner got: the perceived pillar and uav2 (a box along its plan)
    chunk = pytest.importorskip("rerun.chunk")
    entities = {c.entity_path for c in chunk.RrdReader(str(tmp_path / "fleet" / "uav1" / "flight.rrd")).stream()}
    assert {"/world/obstacles/pillar", "/world/obstacles/vehicle_uav2", "/world/plan"} <= entities, sorted(entities)


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_sitl_crossing_blind_to_each_other_conflicts(tmp_path) -> None:
    """The same crossing with ``fleet.avoid_vehicles = false`` (state and plans still exchanged, not used): the
    vehicles come closer than the clearance (measured: centres 0.24 m apart, bodies overlapping), so the test above
    can fail."""
    r = run_sitl_fleet("crossing", work=tmp_path / "blind", planner_options={"budget_s": 0.05}, avoid_vehicles=False,
                       timeout_s=80.0)
    sep = r["separation"]
    assert r["problems"] == [], r["problems"]
    assert any(e["event"] == "both tracking" and e["track_start_offset_s"] < 0.5 for e in r["events"]), r["events"]
    for x in r["vehicles"].values():
        assert x["fleet"]["used"] == {} and x["collision"] is False, x["fleet"]  # nothing from the fleet planned
        assert x["reached_goal"], x["onboard_outcome"]
    assert sep["min_center_distance_m"] is not None and not sep["ok"], sep
    assert sep["min_center_distance_m"] < 0.6, sep

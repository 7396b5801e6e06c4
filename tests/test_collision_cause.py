"""sim.collision_cause: the first contact attributed to what was flown (issue 18: every collision attributed)."""

from __future__ import annotations

import numpy as np

from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.planners.registry import make_planner
from flightstack.types import Plan, PlanStatus
from sim.collision_cause import attribute_collision
from sim.judge import CollisionEvent
from sim.lockstep import fly
from sim.world import make_scenario

WALL = Polytope.box((1.5, 0.15, 1.0), (-0.6, 5.0, 1.0), name="wall")  # y 4.85..5.15


def _plan(y0: float, y1: float, message: str = "", source: str | None = None) -> Plan:
    states = np.zeros((17, 9))
    states[:, 1] = np.linspace(y0, y1, 17)
    states[:, 2] = 1.0
    info = {} if source is None else {"plan_source": source}
    return Plan(0.0, 0.1, states, np.zeros((16, 4)), PlanStatus.CONVERGED, message=message, info=info)


def _event(parts, y: float) -> CollisionEvent:
    return CollisionEvent(step=10, t_s=1.0, part=0, part_name=parts[0].name, obstacle=0, obstacle_name="wall",
                          alpha=0.9, pos_enu_m=(0.0, y, 1.0))


def test_each_cause_from_the_plan_in_force():
    parts = quadrotor_body()
    ev = _event(parts, 4.75)
    v = np.array([0.0, 2.0, 0.0])
    into = _plan(4.0, 5.6, source="optimizer")  # at t = 1 s its own pose is inside the wall (y 5.0)
    clear = _plan(4.0, 4.3, source="optimizer")  # at t = 1 s at y 4.19, 0.66 m short of the wall: clear
    fb = _plan(4.0, 4.3, message="ADMM plan unsafe ...; fallback: previous plan's states shifted by 2 (...)")
    assert attribute_collision(ev, None, None, parts, [WALL], np.array(ev.pos_enu_m), v)["cause"] == "hold"
    a = attribute_collision(ev, into, None, parts, [WALL], np.array(ev.pos_enu_m), v)
    assert a["cause"] == "accepted plan predicted it" and a["plan_alpha_at_contact"] < 1.0, a
    c = attribute_collision(ev, clear, None, parts, [WALL], np.array(ev.pos_enu_m), v)
    assert c["cause"] == "tracking error on an accepted plan" and c["plan_alpha_at_contact"] >= 1.0, c
    assert abs(c["tracking_error_m"] - 0.5625) < 0.01 and c["speed_mps"] == 2.0
    f = attribute_collision(ev, fb, None, parts, [WALL], np.array(ev.pos_enu_m), v)
    assert f["cause"] == "tracking error on a fallback" and f["plan_source"] == "fallback", f


def test_a_lockstep_collision_is_attributed_in_the_flight_record():
    """A planner that sees no obstacle (max_obstacles 0: nothing to check either) flies into the wall: the record
    says the accepted plan predicted the contact; a clean flight has no cause."""
    blind = make_planner("scale_admm", max_obstacles=0, budget_s=1.0)
    res = fly(make_scenario("wall", 0), blind, compute_scale=0.0)
    assert res.collision is not None
    cause = res.to_dict()["collision_cause"]
    assert cause["cause"] == "accepted plan predicted it", cause
    assert cause["plan_source"] == "optimizer" and cause["plan_alpha_at_contact"] < 1.0
    assert cause["plan_index"] is not None and cause["tracking_error_m"] < 0.3
    ok = fly(make_scenario("gap", 0), make_planner("scale_admm", budget_s=1.0), compute_scale=0.0)
    assert ok.collision is None and ok.to_dict()["collision_cause"] is None


def test_sitl_records_attribute_the_contact_to_the_plan_in_force():
    """A SITL flight's contact is attributed from the onboard's plan records (:func:`plan_record`: applied plans keep
    their states) on the autopilot's clock (mission time + the track start): the plan in force is the last applied
    one started before the contact; a rejected one after it does not count."""
    from flightstack.onboard.summary import plan_record
    from flightstack.sitl.result import collision_cause

    parts = quadrotor_body()
    track_t0_ap = 5.0
    ev = CollisionEvent(step=60, t_s=track_t0_ap + 1.0, part=0, part_name=parts[0].name, obstacle=0,
                        obstacle_name="wall", alpha=0.9, pos_enu_m=(0.0, 4.75, 1.0))
    traj = {"t": np.array([track_t0_ap + 0.9, track_t0_ap + 1.0, track_t0_ap + 1.1]),
            "pos_enu": np.array([[0.0, 4.6, 1.0], [0.0, 4.75, 1.0], [0.0, 4.9, 1.0]]),
            "vel_enu": np.tile([0.0, 1.5, 0.0], (3, 1))}
    into, clear = _plan(4.0, 5.6, source="optimizer"), _plan(4.0, 4.3, source="optimizer")
    for plan, cause in ((into, "accepted plan predicted it"), (clear, "tracking error on an accepted plan")):
        records = [plan_record(plan, None, 0.0, 0.02, "CONVERGED"),
                   plan_record(_plan(4.0, 5.6), "unsafe", 0.5, 0.02, "REJECTED"),  # not sent: not in force
                   plan_record(_plan(4.0, 5.6), None, 1.5, 0.02, "CONVERGED")]  # after the contact
        assert records[0]["states"] and "states" not in records[1]
        out = collision_cause(ev, records, track_t0_ap, parts, [WALL], traj)
        assert out["cause"] == cause, out
    assert out["tracking_error_m"] > 0.5  # the clear plan was at y 4.19 at the contact, the vehicle at 4.75
    assert collision_cause(ev, records, None, parts, [WALL], traj)["cause"].startswith("unknown")  # no mission clock


def test_the_plan_in_force_is_found_by_wall_time_across_a_paused_mission_clock():
    """The mission clock pauses in a failsafe (3 s here), so the autopilot time - track start overstates the
    mission time: with the onboard's summary the plan in force is the last sent before the contact by wall time,
    its pose taken at its own mission time then (clear: the tracking error), not at the overstated one (which would
    put it inside the wall); a contact during the failsafe hold, with no plan sent since it began, is a hold."""
    from flightstack.onboard.summary import plan_record
    from flightstack.sitl.result import collision_cause

    parts = quadrotor_body()
    track_t0_ap, mono0, wall0 = 5.0, 50.0, 1000.0
    a = plan_record(_plan(4.0, 4.3, source="optimizer"), None, 0.0, 0.02, "CONVERGED")
    b_plan = _plan(4.0, 5.0, source="optimizer")  # ends inside the wall (y 4.85..5.15)
    b_plan.t0_s = 0.6
    b = plan_record(b_plan, None, 0.6, 0.02, "CONVERGED")
    a["wall_s"], b["wall_s"] = wall0 + 0.0, wall0 + 3.6  # b: after the 3 s pause (mission time 0.5 -> 0.6)
    summary = {"track_monotonic_t0_s": mono0, "track_wall_t0_s": wall0, "plan_records": [a, b],
               "transitions": [{"t": mono0, "to": "TRACK"}, {"t": mono0 + 0.5, "to": "FAILSAFE"},
                               {"t": mono0 + 3.5, "to": "TRACK"}]}
    traj = {"t": np.array([0.0, 20.0]), "pos_enu": np.array([[0.0, 4.75, 1.0], [0.0, 4.75, 1.0]]),
            "vel_enu": np.zeros((2, 3))}
    ev = CollisionEvent(step=60, t_s=track_t0_ap + 4.0, part=0, part_name=parts[0].name, obstacle=0,
                        obstacle_name="wall", alpha=0.9, pos_enu_m=(0.0, 4.75, 1.0))
    by_mission = collision_cause(ev, [a, b], track_t0_ap, parts, [WALL], traj)  # b at mission 4.0: its end, y 5.0
    assert by_mission["cause"] == "accepted plan predicted it", by_mission
    by_wall = collision_cause(ev, [a, b], track_t0_ap, parts, [WALL], traj, summary)  # b at mission 1.0: y 4.25
    assert by_wall["cause"] == "tracking error on an accepted plan", by_wall
    assert abs(by_wall["plan_pos_enu_m"][1] - 4.25) < 1e-3
    in_hold = CollisionEvent(step=30, t_s=track_t0_ap + 1.5, part=0, part_name=parts[0].name, obstacle=0,
                             obstacle_name="wall", alpha=0.9, pos_enu_m=(0.0, 4.75, 1.0))
    held = collision_cause(in_hold, [a, b], track_t0_ap, parts, [WALL], traj, summary)
    assert held["cause"] == "hold" and held["held_in"] == "FAILSAFE", held


def test_a_real_px4_contact_is_split_by_the_estimate_error_then():
    """Real PX4 (flightstack.sitl.px4_record.contact_cause): the truth touched the wall while the plan in force was
    clear; with PX4's estimate 0.55 m behind the truth (the estimate on the plan) the cause is the estimate's error,
    with the same plan and no estimate error it stays the tracking error."""
    from flightstack.onboard.summary import plan_record
    from flightstack.sitl.px4_record import contact_cause
    from flightstack.sitl.result import collision_cause

    parts = quadrotor_body()
    track_t0_ap = 5.0
    ev = CollisionEvent(step=60, t_s=track_t0_ap + 1.0, part=0, part_name=parts[0].name, obstacle=0,
                        obstacle_name="wall", alpha=0.9, pos_enu_m=(0.0, 4.75, 1.0))
    t = np.array([track_t0_ap + 0.9, track_t0_ap + 1.0, track_t0_ap + 1.1])
    traj = {"t": t, "t_wall": 1000.0 + t, "pos_enu": np.array([[0.0, 4.6, 1.0], [0.0, 4.75, 1.0], [0.0, 4.9, 1.0]]),
            "vel_enu": np.tile([0.0, 1.5, 0.0], (3, 1))}
    records = [plan_record(_plan(4.0, 4.3, source="optimizer"), None, 0.0, 0.02, "CONVERGED")]  # y 4.19 at 1 s
    base = collision_cause(ev, records, track_t0_ap, parts, [WALL], traj)
    assert base["cause"] == "tracking error on an accepted plan" and abs(base["plan_pos_enu_m"][1] - 4.1875) < 1e-3
    event = {"t_s": ev.t_s}
    for lag_m, want in ((0.55, "estimate error"), (0.0, "tracking error on an accepted plan")):
        truth = traj["pos_enu"]
        series = {"t": 1000.0 + np.linspace(t[0] - 1, t[-1] + 1, 50)}
        y = np.interp(series["t"], traj["t_wall"], truth[:, 1])
        series["truth_world_enu_m"] = np.stack([np.zeros_like(y), y, np.ones_like(y)], axis=1)
        series["estimate_world_enu_m"] = series["truth_world_enu_m"] - [0.0, lag_m, 0.0]
        out = contact_cause(base, event, series, traj)
        assert out["cause"] == want, out
        assert abs(out["estimate_error_m"] - lag_m) < 1e-6
        assert abs(out["onboard_tracking_error_m"] - abs(4.75 - lag_m - 4.1875)) < 1e-3
    assert contact_cause(None, None, {}, traj) is None
    assert contact_cause(base, event, {}, traj)["estimate_error_m"] is None  # no estimate series: not split


def test_fleet_contact_is_attributed_to_what_each_vehicle_flew():
    """plan_in_force_at: the last applied plan record sent before the contact (by wall time, from the monotonic
    contact time through the track start), its source; a FAILSAFE entered after it was sent means a hold."""
    from flightstack.sitl.result import plan_in_force_at

    ob = {"track_monotonic_t0_s": 100.0, "track_wall_t0_s": 5000.0,
          "transitions": [{"t": 90.0, "to": "TAKEOFF/none"}, {"t": 100.0, "to": "TRACK/none"},
                          {"t": 103.05, "to": "FAILSAFE/planner"}],
          "plan_records": [{"applied": True, "wall_s": 5002.0, "plan_source": "optimizer", "status": "CONVERGED"},
                           {"applied": True, "wall_s": 5002.9, "plan_source": "fallback", "status": "FALLBACK_BRAKE"},
                           {"applied": False, "wall_s": 5002.95, "status": "REJECTED"},
                           {"applied": True, "sent": False, "wall_s": 5003.2, "status": "CONVERGED"}]}  # in the hold
    a = plan_in_force_at(ob, 102.5)
    assert a["cause"] == "accepted plan" and a["phase"] == "TRACK/none" and a["plan"]["age_s"] == 0.5
    b = plan_in_force_at(ob, 103.0)
    assert b["cause"] == "fallback" and b["plan"]["status"] == "FALLBACK_BRAKE"  # the rejected one was not sent
    assert plan_in_force_at(ob, 103.5)["cause"] == "hold"  # FAILSAFE since 103.05, no plan sent after it
    assert plan_in_force_at(ob, 101.0)["cause"] == "hold" and plan_in_force_at(ob, 101.0)["plan"] is None
    assert plan_in_force_at({}, 101.0)["cause"] == "hold"
    old = dict(ob, plan_records=[{"applied": True, "wall_s": 5002.0, "message": "ADMM plan unsafe ...; fallback: "
                                  "braking trajectory (safe ...)"}])  # a record from before plan_source
    assert plan_in_force_at(old, 102.5)["cause"] == "fallback"

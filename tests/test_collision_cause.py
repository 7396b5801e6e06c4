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

"""sim.judge, the one judge of a flown trajectory: on the committed paper-benchmark flights (fig. 2 case, seed 7)
it gives the values the lockstep loop recorded in their flight.json, bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flightstack.geometry import Polytope
from sim.flight_io import load_trajectory
from sim.judge import DEFAULT_COST_WEIGHTS, goal_index, judge_trajectory, outcome_of, resolve_cost_weights
from sim.world import make_scenario

TRIALS = Path(__file__).resolve().parents[1] / "tools" / "results" / "bench_paper" / "fig2_case" / "trials"


def _polytopes(items: list[dict]) -> list[Polytope]:
    return [Polytope(np.asarray(o["A"], float), np.asarray(o["b"], float), center=np.asarray(o["center"], float),
                     name=o["name"]) for o in items]


@pytest.mark.parametrize("method", ["proposed", "obca", "rda"])
def test_judge_on_a_committed_flight_gives_its_recorded_values(method):
    """Success, the collision (sample, part, obstacle, alpha*), navigation time, state cost and final distance of
    the recorded flight. The input cost needs the plans' inputs, which a flight folder does not keep."""
    d = TRIALS / method / "seed_7"
    flight = json.loads((d / "flight.json").read_text())
    world = json.loads((d / "world.json").read_text())
    traj = load_trajectory(d)
    scenario = make_scenario(flight["scenario"], flight["seed"])
    assert np.array_equal(scenario.reference.pos_enu_m, traj["ref_pos_enu"])  # the same reference as then
    weights = {k: np.asarray(v, float) for k, v in flight["config"]["cost_weights"].items()}
    v = judge_trajectory(traj["t"], traj["pos_enu"], traj["quat_wxyz"], traj["vel_enu"],
                         parts=_polytopes(world["robot_parts"]), obstacles=_polytopes(world["obstacles"]),
                         goal_enu_m=world["goal"], goal_tolerance_m=world["goal_tolerance_m"],
                         reference=scenario.reference, weights=weights, track_t0_s=0.0,
                         period_s=flight["config"]["planner_period_s"])
    m = flight["metrics"]
    assert v.outcome == flight["outcome"] and v.success == m["success"] and v.reached_goal == m["reached_goal"]
    assert v.nav_time_s == m["nav_time_s"]
    assert v.cost_state == m["cost_state"]
    assert v.final_goal_distance_m == m["final_goal_distance_m"]
    assert (None if v.collision is None else v.collision.to_dict()) == flight["collision_event"]
    assert (v.collision is None) == (method == "proposed")  # the fig. 2 case: OBCA and RDA collide


def test_outcome_goal_and_weights():
    assert outcome_of(True, True) == "collision" and outcome_of(False, True) == "success"
    assert outcome_of(False, False) == "timeout"
    pos = np.array([[0.0, 0, 0], [0, 0.4, 0], [0, 0.6, 0]])
    assert goal_index(pos, [0, 1.0, 0], 0.5) == 2 and goal_index(pos, [9, 9, 9], 0.5) is None
    w, src = resolve_cost_weights(object(), None)
    assert src == "default" and w["Q_s"].tolist() == list(DEFAULT_COST_WEIGHTS["Q_s"])
    with pytest.raises(ValueError, match=r"cost_weights\['Q_u'\]: expected 4 finite weights"):
        resolve_cost_weights(None, {"Q_s": np.ones(9), "Q_u": [1.0, -1.0, 0, 0]})

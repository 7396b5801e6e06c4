"""Replay: the proposed planner's plans and a lockstep flight match the recordings of tests/data/replay/.

The fixtures were recorded with tests/data/replay/record.py before the planner was restructured (base commit
fdb4fce), with a compute budget so large that only the iteration cap and the convergence criteria stop the ADMM
(deterministic: two recordings agree exactly). Every recorded planner event is replayed in order (warm-up call,
``reset()``, each ``plan()``), so the warm starts are those of the recording. The recordings predate the clearance
budget's speed-dependent parts and the safe-stop rule (issue 18), so they replay with those off
(``BEFORE_BUDGET``): with them off the planner must give the recorded plans bit for bit; what they change is tested
in test_clearance.py and test_supervisor.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from flightstack.geometry import Polytope
from flightstack.planners.registry import make_planner
from flightstack.types import Reference, VehicleState

DATA = Path(__file__).parent / "data" / "replay"
TOL = 1e-9
# the clearance budget's tracking and latency parts and the safe stop, off as when the fixtures were recorded
BEFORE_BUDGET = {"clearance_tracking_b_s": 0.0, "clearance_tracking_c_s2": 0.0, "clearance_latency_gain": 0.0,
                 "clearance_latency_mover_gain": 0.0, "safe_stop": False}


def _load(case: str):
    return np.load(DATA / f"{case}.npz"), json.loads((DATA / f"{case}.json").read_text())


def _obstacles(d, meta) -> list[Polytope]:
    out, k = [], 0
    for j, nf in enumerate(d["obs_nf"]):
        # as recorded, bit for bit: the stored (unit) rows and the Chebyshev centre the vertices are computed from
        cheb = (d["obs_cheb_center"][j].copy(), float(d["obs_cheb_radius"][j]))
        out.append(Polytope._trusted(d["obs_A"][k:k + nf].copy(), d["obs_b"][k:k + nf].copy(),
                                     d["obs_center"][j].copy(), meta["obs_names"][j], cheb))
        k += int(nf)
    return out


def replay(case: str):
    """Feed the recorded events to a fresh planner; returns the plans and the recording."""
    torch.set_num_threads(1)
    d, meta = _load(case)
    ref = Reference(t_s=d["ref_t_s"], pos_enu_m=d["ref_pos_enu_m"], vel_enu_mps=d["ref_vel_enu_mps"],
                    yaw_rad=d["ref_yaw_rad"])
    obs = _obstacles(d, meta)
    planner = make_planner(meta["planner"], **{**meta["config"], **BEFORE_BUDGET})
    plans, n = [], 0
    for kind in d["event_kind"]:
        if kind == 1:
            planner.reset()
            continue
        s = d["state"][n]
        lo, hi = d["obs_off"][n], d["obs_off"][n + 1]
        vs = VehicleState(t_s=float(s[0]), pos_enu_m=s[1:4].copy(), vel_enu_mps=s[4:7].copy(),
                          rpy_rad=s[7:10].copy())
        plans.append(planner.plan(vs, ref, [obs[j] for j in d["obs_idx"][lo:hi]]))
        n += 1
    return plans, d, meta


def _assert_plans(plans, d) -> None:
    assert len(plans) == d["status"].shape[0]
    np.testing.assert_array_equal([int(p.status) for p in plans], d["status"])
    np.testing.assert_array_equal([p.iterations for p in plans], d["iterations"])
    np.testing.assert_allclose([p.min_alpha for p in plans], d["min_alpha"], rtol=0, atol=TOL)
    np.testing.assert_allclose(np.array([p.inputs[0] for p in plans]), d["u0"], rtol=0, atol=TOL)
    for k, c in enumerate(d["full_call"]):
        np.testing.assert_allclose(plans[c].states, d["full_states"][k], rtol=0, atol=TOL)
        np.testing.assert_allclose(plans[c].inputs, d["full_inputs"][k], rtol=0, atol=TOL)


def test_replay_wall_scenario_gives_the_recorded_plans():
    plans, d, _ = replay("wall")
    _assert_plans(plans, d)
    # the recording holds the local-minimum escape (a detour flown) and converged plans
    assert any("took" in p.message for p in plans)
    assert (d["status"] == 0).any()


@pytest.mark.slow
def test_replay_paper_seed3_gives_the_recorded_plans():
    plans, d, _ = replay("paper3")
    _assert_plans(plans, d)
    assert (d["status"] == 4).any()  # the recording holds braking fallbacks


@pytest.mark.slow
def test_lockstep_paper_seed3_flies_the_recorded_trajectory():
    from sim.lockstep import fly
    from sim.world import make_scenario

    torch.set_num_threads(1)
    d, meta = _load("paper3")
    planner = make_planner(meta["planner"], **{**meta["config"], **BEFORE_BUDGET})
    res = fly(make_scenario(meta["scenario"], meta["seed"]), planner,
              compute_scale=meta["compute_scale"])
    assert res.outcome == meta["outcome"] and res.nav_time_s == meta["nav_time_s"]
    assert res.t_s.shape[0] == meta["n_samples"]
    ev = meta["traj_every"]
    np.testing.assert_allclose(res.t_s[::ev], d["traj_t_s"], rtol=0, atol=TOL)
    np.testing.assert_allclose(res.pos_enu_m[::ev], d["traj_pos_enu_m"], rtol=0, atol=TOL)
    np.testing.assert_allclose(res.vel_enu_mps[::ev], d["traj_vel_enu_mps"], rtol=0, atol=TOL)
    np.testing.assert_allclose(res.quat_wxyz[::ev], d["traj_quat_wxyz"], rtol=0, atol=TOL)
    np.testing.assert_allclose(res.pos_enu_m[-1], d["traj_final_pos_enu_m"], rtol=0, atol=TOL)

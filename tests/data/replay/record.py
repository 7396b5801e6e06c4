"""Record the replay fixtures of tests/test_replay.py (run with the code whose behaviour is to be kept).

    python tests/data/replay/record.py [--check]

Flies paper seed 3 and the wall scenario in lockstep (``compute_scale=0``) with the proposed planner made
deterministic (``budget_s`` and ``escape_budget_s`` so large that only the iteration cap and the convergence
criteria stop the ADMM), and records every planner event in order (the warm-up call, ``reset()``, each
``plan()``: its state and the obstacles handed over, by index into the unique obstacles), the resulting plans
(status, iterations, min alpha*, first input; the full states and inputs of every ``FULL_EVERY``-th call) and the
flown trajectory (every ``TRAJ_EVERY``-th plant sample). ``--check`` records again and compares with the stored
files instead of writing them (two recordings agree to 1e-12).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
# deterministic: no wall-clock deadline decides anything
DETERMINISTIC = {"budget_s": 1000.0, "escape_budget_s": 1000.0}
FULL_EVERY = 5
TRAJ_EVERY = 10
CASES = {"paper3": ("paper", 3, None), "wall": ("wall", 0, None)}


class Recorder:
    """Forwards to ``planner``, records the calls."""

    def __init__(self, planner: Any) -> None:
        self._p = planner
        self.events: list[tuple] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._p, name)

    def reset(self) -> None:
        self.events.append(("reset",))
        self._p.reset()

    def plan(self, state, reference, obstacles):
        plan = self._p.plan(state, reference, obstacles)
        self.events.append(("plan", state, reference, list(obstacles), plan))
        return plan


def record(case: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    from flightstack.planners.registry import make_planner
    from sim.lockstep import fly
    from sim.world import make_scenario

    scen_name, seed, max_time = CASES[case]
    scenario = make_scenario(scen_name, seed)
    rec = Recorder(make_planner("proposed", **DETERMINISTIC))
    res = fly(scenario, rec, compute_scale=0.0, max_time_s=max_time)
    uniq: list[Any] = []
    ids: dict[int, int] = {}
    refs: list[Any] = []
    kinds, states, obs_idx, obs_off, ref_idx = [], [], [], [0], []
    status, iters, min_alpha, u0, full_states, full_inputs, full_call = [], [], [], [], [], [], []
    n_plan = 0
    for ev in rec.events:
        if ev[0] == "reset":
            kinds.append(1)
            continue
        _, st, ref, obs, plan = ev
        kinds.append(0)
        states.append(np.concatenate([[st.t_s], st.as_vector()]))
        if not any(ref is r for r in refs):
            refs.append(ref)
        ref_idx.append(next(i for i, r in enumerate(refs) if r is ref))
        for o in obs:
            if id(o) not in ids:
                ids[id(o)] = len(uniq)
                uniq.append(o)
            obs_idx.append(ids[id(o)])
        obs_off.append(len(obs_idx))
        status.append(int(plan.status))
        iters.append(int(plan.iterations))
        min_alpha.append(float(plan.min_alpha))
        u0.append(plan.inputs[0])
        if n_plan % FULL_EVERY == 0:
            full_states.append(plan.states)
            full_inputs.append(plan.inputs)
            full_call.append(n_plan)
        n_plan += 1
    if len(refs) != 1:
        raise RuntimeError(f"expected one reference object, got {len(refs)}")
    ref = refs[0]
    from flightstack.geometry import Polytope

    if not all(isinstance(o, Polytope) for o in uniq):
        raise RuntimeError("only static polytopes are recorded")
    data = {
        "ref_t_s": ref.t_s, "ref_pos_enu_m": ref.pos_enu_m, "ref_vel_enu_mps": ref.vel_enu_mps,
        "ref_yaw_rad": ref.yaw_rad,
        "obs_nf": np.array([o.A.shape[0] for o in uniq]), "obs_A": np.concatenate([o.A for o in uniq]),
        "obs_b": np.concatenate([o.b for o in uniq]), "obs_center": np.stack([o.center for o in uniq]),
        "obs_cheb_center": np.stack([o.chebyshev_center()[0] for o in uniq]),
        "obs_cheb_radius": np.array([o.chebyshev_center()[1] for o in uniq]),
        "event_kind": np.array(kinds, np.int8), "state": np.array(states), "obs_idx": np.array(obs_idx, np.int32),
        "obs_off": np.array(obs_off, np.int32),
        "status": np.array(status, np.int8), "iterations": np.array(iters, np.int16),
        "min_alpha": np.array(min_alpha), "u0": np.array(u0),
        "full_call": np.array(full_call, np.int32), "full_states": np.array(full_states),
        "full_inputs": np.array(full_inputs),
        "traj_t_s": res.t_s[::TRAJ_EVERY], "traj_pos_enu_m": res.pos_enu_m[::TRAJ_EVERY],
        "traj_vel_enu_mps": res.vel_enu_mps[::TRAJ_EVERY], "traj_quat_wxyz": res.quat_wxyz[::TRAJ_EVERY],
        "traj_final_pos_enu_m": res.pos_enu_m[-1],
    }
    meta = {"case": case, "scenario": scen_name, "seed": seed, "compute_scale": 0.0, "planner": "proposed",
            "config": DETERMINISTIC, "obs_names": [o.name for o in uniq], "full_every": FULL_EVERY,
            "traj_every": TRAJ_EVERY, "n_samples": int(res.t_s.shape[0]), "outcome": res.outcome,
            "reached_goal": bool(res.reached_goal), "nav_time_s": res.nav_time_s, "n_plans": n_plan}
    return data, meta


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true")
    ap.add_argument("cases", nargs="*", default=list(CASES))
    args = ap.parse_args()
    torch.set_num_threads(1)
    worst = 0.0
    for case in args.cases:
        data, meta = record(case)
        npz, js = HERE / f"{case}.npz", HERE / f"{case}.json"
        if args.check:
            old = np.load(npz)
            for k, v in data.items():
                if old[k].shape != np.shape(v):
                    print(f"{case}: {k} shape {old[k].shape} != {np.shape(v)}")
                    return 1
                d = float(np.max(np.abs(old[k] - v))) if np.size(v) else 0.0
                worst = max(worst, d)
                if d > 1e-12:
                    print(f"{case}: {k} differs by {d:g}")
            print(case, "max difference", worst, json.loads(js.read_text()) == json.loads(json.dumps(meta)))
        else:
            np.savez_compressed(npz, **data)
            js.write_text(json.dumps(meta, indent=1) + "\n")
            print(case, meta, npz.stat().st_size)
    return 0 if worst <= 1e-12 else 1


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parents[2]))
    sys.exit(main())

"""The one supervisor: every planner is an optimizer under SupervisedPlanner; bare mode; the fallback chain order."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from flightstack.collision import scale as scale_mod
from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorModel
from flightstack.params import ParamError
from flightstack.planners import obca, rda
from flightstack.planners.base import PlanStatus, Reference, VehicleState
from flightstack.planners.registry import make_planner
from flightstack.planners.safety import rollout_np
from flightstack.planners.supervisor import SupervisedPlanner, SupervisorConfig

MODEL = QuadrotorModel()
PARTS = quadrotor_body()


def _straight(p0, p1, duration_s: float) -> Reference:
    t = np.arange(0.0, duration_s + 1e-9, 0.1)
    a = np.clip(t / duration_s, 0, 1)[:, None]
    pos = (1 - a) * np.asarray(p0, float) + a * np.asarray(p1, float)
    vel = np.tile((np.asarray(p1, float) - np.asarray(p0, float)) / duration_s, (len(t), 1))
    return Reference(t, pos, vel, np.full(len(t), np.pi / 2))


def _exact_min_alpha(obstacles: list[Polytope], states: np.ndarray) -> float:
    R = MODEL.rotation(torch.as_tensor(states)).numpy()
    return min(scale_mod.min_scale(p, R[t], states[t, 0:3], ob)
               for p in PARTS for ob in obstacles for t in range(1, states.shape[0]))


def test_every_planner_is_an_optimizer_under_the_one_supervisor_class() -> None:
    planners = {name: make_planner(name) for name in ("proposed", "obca", "rda")}
    for name, p in planners.items():
        assert type(p).__mro__[1] is SupervisedPlanner, name  # the planner classes add nothing but construction
        assert isinstance(p, SupervisedPlanner) and callable(p.optimizer.solve), name
        assert p.supervisor_config.supervision == "full"
    assert planners["proposed"].name == "scale_admm" and planners["obca"].name == "obca"
    assert planners["rda"].horizon == planners["proposed"].horizon == 16
    planners["rda"].close()
    assert make_planner("rda", supervision="bare").bare
    with pytest.raises(ParamError, match=r"supervision: 'none', expected one of 'full', 'bare'"):
        make_planner("obca", supervision="none")
    with pytest.raises(ValueError, match=r"SupervisorConfig\.safety_substeps: 0, expected an int >= 1"):
        SupervisorConfig(safety_substeps=0)


@pytest.mark.parametrize("path", [obca.__file__, rda.__file__])
def test_baselines_hold_no_fallback_logic_of_their_own(path) -> None:
    src = Path(path).read_text()
    for word in ("brake_trajectory", "_fallback", "FALLBACK_", "check_trajectory", "select_obstacles",
                 "ReferenceGovernor"):
        assert re.search(word, src) is None, f"{Path(path).name} contains {word}"


def _first_plan(planner: SupervisedPlanner):
    """A plan at 2 m/s north along a 2 m/s reference with nothing in the way (it ends 3.2 m ahead)."""
    s = np.array([0.0, 0.0, 1.0, 0.0, 2.0, 0.0, 0.0, 0.0, np.pi / 2])
    first = planner.plan(VehicleState(0.0, s[0:3], s[3:6], s[6:9]), _straight((0, 0, 1), (0, 40, 1), 20.0), [])
    assert first.status == PlanStatus.CONVERGED, first.message
    return first


def _weak(planner: SupervisedPlanner, **changes) -> SupervisedPlanner:
    """The same planner with an optimizer too weak to avoid anything (one iteration, no penalty), continuing its
    flight (previous plan and committed trajectory)."""
    weak = planner.with_config(sigma=1e-4, max_iterations=1, **changes)
    weak._last_plan, weak._committed = planner._last_plan, planner._committed
    return weak


_FAST = _straight((0, 0, 1), (0, 40, 1), 4.0)  # 10 m/s: tracking it runs through any wall ahead


@pytest.mark.parametrize("name", ["proposed", "rda"])
def test_fallback_chain_order_unsafe_candidate_then_shifted_plan_then_braking(name) -> None:
    """The same chain for the proposed planner and a baseline: an unsafe candidate is replaced by the previous plan's
    states shifted when those are safe; when they are not either, by braking from the measured state."""
    opts = {"escape": False} if name == "proposed" else {"threads": 1}
    pl = make_planner(name, **({"budget_s": 10.0} if name == "proposed" else {}), **opts)
    first = _first_plan(pl)
    s1 = first.states[1]
    vs1 = VehicleState(0.1, s1[0:3], s1[3:6], s1[6:9])
    far = [Polytope.box((3.0, 0.15, 3.0), (0.0, 6.0, 1.0), name="wall")]  # beyond the previous plan and its stop
    shifted = _weak(pl, **opts).plan(vs1, _FAST, far)
    assert shifted.status == PlanStatus.FALLBACK_SHIFTED, shifted.message
    assert "plan unsafe" in shifted.message and "states shifted by 1" in shifted.message, shifted.message
    np.testing.assert_allclose(shifted.states[:16], first.states[1:])  # the verified path, one step on
    assert _exact_min_alpha(far, shifted.states) >= 1.0
    near = [Polytope.box((3.0, 0.15, 3.0), (0.0, 3.0, 1.0), name="wall")]  # across the previous plan, 2.6 m ahead
    braked = _weak(pl, **opts).plan(vs1, _FAST, near)
    assert braked.status == PlanStatus.FALLBACK_BRAKE, braked.message
    assert re.search(r"plan unsafe .*states shifted by 1 unsafe .*fallback: braking trajectory \(safe", braked.message)
    assert _exact_min_alpha(near, braked.states) >= 1.0
    assert np.linalg.norm(braked.states[-1, 3:6]) < 0.5
    if name == "rda":
        pl.close()


def test_bare_mode_sends_the_optimizers_candidate_unchanged() -> None:
    """supervision="bare" (the paper's plain MPC): the candidate as the optimizer returned it, unsafe or not, with its
    exact alpha* reported; the supervised planner replaces the same candidate."""
    wall = [Polytope.box((3.0, 0.15, 3.0), (0.0, 5.0, 1.0), name="wall")]
    s = np.array([0.0, 0.0, 1.0, 0.0, 4.0, 0.0, 0.0, 0.0, np.pi / 2])
    vs = VehicleState(0.0, s[0:3], s[3:6], s[6:9])
    plans = {}
    for mode in ("bare", "full"):
        pl = make_planner("proposed", budget_s=10.0, escape=False, sigma=1e-4, max_iterations=1, supervision=mode)
        plans[mode] = (pl, pl.plan(vs, _FAST, wall))
    pl, bare = plans["bare"]
    cand_inputs = pl.last_iterate.inputs.numpy()  # the optimizer's last iterate
    np.testing.assert_array_equal(bare.inputs, cand_inputs)
    np.testing.assert_array_equal(bare.states, rollout_np(pl.model, s, cand_inputs))
    assert bare.status == PlanStatus.MAX_ITERATIONS and bare.info["supervision"] == "bare"
    assert bare.min_alpha < 1.0 and _exact_min_alpha(wall, bare.states) < 1.0  # sent although unsafe
    _, full = plans["full"]
    assert full.status.is_fallback and full.min_alpha >= 1.0, full.message
    assert "plan unsafe" in full.message


def test_planner_configs_are_declarative_with_a_doc_line_per_field() -> None:
    """One config style: every field of the planners' configs is a flightstack.params.param with its doc line and
    is validated from that metadata (errors name the field, the value and the expectation)."""
    from flightstack.params import param_table
    from flightstack.planners.obca import OBCAConfig
    from flightstack.planners.rda import RDAConfig
    from flightstack.planners.scale_admm import ScaleADMMConfig

    for cls in (ScaleADMMConfig, OBCAConfig, RDAConfig, SupervisorConfig):
        rows = param_table(cls)
        assert rows and all(r["doc"] for r in rows), [r["name"] for r in rows if not r["doc"]]
        assert {r["name"] for r in param_table(SupervisorConfig)} <= {r["name"] for r in rows}
        with pytest.raises(ParamError, match=rf"{cls.__name__}\.safety_margin: -1\.0, expected a finite number >= 0"):
            cls(safety_margin=-1.0)
    with pytest.raises(ParamError, match=r"RDAConfig\.socp_grouping: 'rows', expected one of 'horizon', 'step'"):
        RDAConfig(socp_grouping="rows")
    with pytest.raises(ParamError, match=r"ScaleADMMConfig\.Q_u: \(0\.5, -1\.0, 0\.2, 0\.05\), expected .* >= 0"):
        ScaleADMMConfig(Q_u=(0.5, -1.0, 0.2, 0.05))


def test_safe_stop_rejects_a_plan_that_cannot_brake_before_a_wall() -> None:
    """safe_stop (off by default): braking from a plan's step 1 must clear the obstacles too. At 4 m/s north a wall
    1.2 m ahead is inside the straight stopping distance: stop_report is unsafe there (and the check is an honest
    one: the exact alpha* of the braking rollout is < 1), safe with the wall 6 m ahead; the planner does not send
    its plan as is and slows the reference."""
    from flightstack.planners.safety import brake_trajectory

    pl = make_planner("proposed", budget_s=10.0, escape=False, safe_stop=True)
    s0 = np.array([0.0, 0.0, 1.0, 0.0, 4.0, 0.0, 0.0, 0.0, np.pi / 2])
    vs = VehicleState(0.0, s0[0:3], s0[3:6], s0[6:9])
    plan_states = rollout_np(pl.model, s0, np.repeat(pl.model.hover_input().numpy()[None], 16, 0))
    for y_wall, safe in ((1.6, False), (7.0, True)):
        wall = [Polytope.box((3.0, 0.15, 3.0), (0.0, y_wall, 1.0), name="wall")]
        scene = pl.scene(wall, s0, 0.0, pl.clearance_for(s0, vs, wall))
        rep = pl.fallback.stop_report(plan_states, scene)
        assert rep.safe is safe, (y_wall, rep.message)
        stop, _ = brake_trajectory(pl.model, plan_states[1], 16)
        assert (_exact_min_alpha(wall, stop) >= 1.0) is safe
    # the planner itself: from 4 m/s with the wall at 1.6 m, whatever it sends brakes (no plan without a stop)
    wall = [Polytope.box((3.0, 0.15, 3.0), (0.0, 1.6, 1.0), name="wall")]
    out = pl.plan(vs, _straight((0, 0, 1), (0, 40, 1), 10.0), wall)
    assert "no safe stop" in out.message or "unsafe" in out.message, out.message  # the new plan was not sent as is
    assert pl.governor.pace <= 0.8 + 1e-9  # and the reference slows (clearance_slow_factor), as for any rejection


def test_stop_step_counts_the_next_plans_latency() -> None:
    """The stop is checked from where the vehicle is when the next plan can take effect: step 1 when latency is not
    charged (latency_scale 0), 1 + ceil(p90 call time / dt) when it is, at most half the horizon; and braking from
    that step is what stop_report checks (a wall that braking from step 1 clears, braking from step 4 does not)."""
    from flightstack.planners.safety import brake_trajectory

    pl = make_planner("proposed", budget_s=10.0, escape=False, safe_stop=True)
    pl._call_times_s.extend([0.05] * 8 + [0.25, 0.25])
    assert pl.stop_step() == 1  # latency_scale 0
    pl.set_latency_scale(1.0)
    assert pl.stop_step() == 1 + 3  # p90 of the calls: 0.25 s -> 3 more steps
    pl._call_times_s.extend([10.0] * 10)
    assert pl.stop_step() == pl.horizon // 2
    s0 = np.array([0.0, 0.0, 1.0, 0.0, 3.0, 0.0, 0.0, 0.0, np.pi / 2])
    vs = VehicleState(0.0, s0[0:3], s0[3:6], s0[6:9])
    plan_states = rollout_np(pl.model, s0, np.repeat(pl.model.hover_input().numpy()[None], 16, 0))
    y_stop_1 = brake_trajectory(pl.model, plan_states[1], 16)[0][:, 1].max()
    wall = [Polytope.box((3.0, 0.15, 3.0), (0.0, y_stop_1 + 0.15 + 0.3 + 0.45, 1.0), name="wall")]
    scene = pl.scene(wall, s0, 0.0, pl.clearance_for(s0, vs, wall))
    assert pl.fallback.stop_report(plan_states, scene, 1).safe
    assert not pl.fallback.stop_report(plan_states, scene, 4).safe  # 0.9 m further on at 3 m/s

"""Plan safety check (exact alpha*), obstacle selection and the fallback paths of the scale-ADMM planner."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from flightstack.collision import scale as scale_mod
from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorModel
from flightstack.planners.base import PlanStatus, Reference, VehicleState
from flightstack.planners.obstacle_select import obstacle_keys, select_obstacles
from flightstack.planners.safety import (
    ObstaclePack,
    PartsPack,
    brake_inputs,
    brake_trajectory,
    check_trajectory,
    exact_min_scale_triples,
    rollout_np,
    sat_min_scale_triples,
    scale_lower_bound,
    shifted_inputs,
    sphere_lower_bound,
)
from flightstack.planners.scale_admm import ScaleADMMConfig, ScaleADMMPlanner

MODEL = QuadrotorModel()
PARTS = quadrotor_body()
PACK = PartsPack.from_parts(PARTS)


def _random_obstacles(rng: np.random.Generator, n: int) -> list[Polytope]:
    out = []
    for k in range(n):
        c = rng.uniform(-0.8, 0.8, 3)
        if k % 3 == 2:  # a prism (non-box face set)
            ang = np.sort(rng.uniform(0, 2 * np.pi, 5))
            r = rng.uniform(0.3, 0.7)
            poly = np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)], 1)
            out.append(Polytope.prism(poly, c[2] - 0.2, c[2] + 0.3))
        else:
            rot = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix() if k % 3 == 1 else None
            out.append(Polytope.box(rng.uniform(0.2, 0.7, 3), c, rotation=rot))
    return out


def _random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    s = np.zeros((n, 9))
    s[:, 0:3] = rng.uniform(-0.7, 0.7, (n, 3))
    s[:, 6:9] = rng.uniform(-0.6, 0.6, (n, 3))
    return s


def _exact_grid(obstacles: list[Polytope], states: np.ndarray) -> np.ndarray:
    """alpha* (N, M, K) by engineer 1's HiGHS reference ``min_scale``."""
    R = MODEL.rotation(torch.as_tensor(states)).numpy()
    out = np.empty((len(PARTS), len(obstacles), states.shape[0]))
    for i, part in enumerate(PARTS):
        for j, ob in enumerate(obstacles):
            for t in range(states.shape[0]):
                out[i, j, t] = scale_mod.min_scale(part, R[t], states[t, 0:3], ob)
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_sat_lp_and_lower_bound_match_reference_min_scale(seed: int) -> None:
    rng = np.random.default_rng(seed)
    obstacles = _random_obstacles(rng, 6)
    states = _random_states(rng, 5)
    ref = _exact_grid(obstacles, states)
    obs = ObstaclePack.from_obstacles(obstacles)
    R = MODEL.rotation(torch.as_tensor(states)).numpy()
    p = states[:, 0:3]
    trip = np.argwhere(np.ones(ref.shape, bool))
    sat = sat_min_scale_triples(PACK, obs, R, p, trip).reshape(ref.shape)
    lp = exact_min_scale_triples(PACK, obs, R, p, trip).reshape(ref.shape)
    lb = scale_lower_bound(PACK, obs, R, p)
    assert (ref < 1).any() and (ref > 1).any()  # both colliding and free poses are covered
    np.testing.assert_allclose(lp, ref, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(sat, ref, rtol=1e-7, atol=1e-9)
    assert np.all(lb <= ref + 1e-9)


def test_check_trajectory_min_alpha_is_exact() -> None:
    rng = np.random.default_rng(3)
    obstacles = _random_obstacles(rng, 4)
    states = _random_states(rng, 6)
    ref = _exact_grid(obstacles, states)
    rep = check_trajectory(PACK, ObstaclePack.from_obstacles(obstacles), MODEL, states, margin=0.0)
    assert rep.min_alpha == pytest.approx(float(ref[:, :, 1:].min()), rel=1e-9, abs=1e-12)
    assert rep.safe == bool(ref[:, :, 1:].min() >= 1.0)
    np.testing.assert_array_less(rep.alpha_steps - 1e-9, ref.min(axis=(0, 1)) + 1e-12)  # <= exact (bounds above)
    # a wall far away: everything cleared by the pre-filter, no LP
    far = [Polytope.box((1, 1, 1), (50.0, 0, 0))]
    rep_far = check_trajectory(PACK, ObstaclePack.from_obstacles(far), MODEL, states)
    assert rep_far.safe and rep_far.n_exact == 0 and rep_far.min_alpha > 10


def test_substeps_catch_a_corner_clipped_between_samples() -> None:
    """Two samples 0.8 m apart on either side of a thin post: both samples clear, the midpoint is inside it."""
    post = [Polytope.box((0.05, 0.05, 1.0), (0.0, 0.0, 1.0), name="post")]
    states = np.zeros((3, 9))
    states[:, 2] = 1.0
    states[0, 0:2] = (-1.0, -1.0)
    states[1, 0:2] = (-0.4, 0.4)  # sample 1 left of the post, sample 2 right of it: the segment crosses the post
    states[2, 0:2] = (0.4, -0.4)
    obs = ObstaclePack.from_obstacles(post)
    samples = check_trajectory(PACK, obs, MODEL, states)
    assert samples.safe  # the samples alone miss the post
    for sub in (2, 4):
        rep = check_trajectory(PACK, obs, MODEL, states, substeps=sub)
        assert not rep.safe and rep.worst is not None and rep.worst[2] == 2, rep.message
        assert rep.alpha_steps.shape == (3,) and rep.alpha_steps[2] < 1.0 <= rep.alpha_steps[1]
        # the midpoint's alpha* by the reference LP (independent of the interpolation code)
        mid = 0.5 * (states[1] + states[2])
        ref = min(scale_mod.min_scale(part, np.eye(3), mid[0:3], post[0]) for part in PARTS)
        assert rep.min_alpha <= ref + 1e-9
    with pytest.raises(ValueError, match="substeps"):
        check_trajectory(PACK, obs, MODEL, states, substeps=0)


def test_check_trajectory_rejects_bad_input_and_flags_nan() -> None:
    with pytest.raises(ValueError, match="states"):
        check_trajectory(PACK, ObstaclePack.from_obstacles([]), MODEL, np.zeros((4, 8)))
    bad = np.zeros((3, 9))
    bad[1, 0] = np.nan
    rep = check_trajectory(PACK, ObstaclePack.from_obstacles([Polytope.box((1, 1, 1))]), MODEL, bad)
    assert not rep.safe and "non-finite" in rep.message


def test_rollout_np_equals_model_rollout() -> None:
    rng = np.random.default_rng(4)
    s0 = rng.normal(size=9) * 0.3
    U = np.tile(MODEL.hover_input().numpy(), (16, 1)) + rng.normal(size=(16, 4)) * 0.2
    ref = MODEL.rollout(torch.as_tensor(s0), torch.as_tensor(U)).numpy()
    np.testing.assert_allclose(rollout_np(MODEL, s0, U), ref, rtol=0, atol=1e-12)


def test_brake_trajectory_stops_within_bounds() -> None:
    s0 = np.zeros(9)
    s0[2] = 1.0
    s0[3:6] = (2.5, -1.0, 0.5)
    s0[8] = 0.7
    states, inputs = brake_trajectory(MODEL, s0, 30)
    assert np.linalg.norm(states[-1, 3:6]) < 0.05
    assert np.all(inputs >= MODEL.u_min - 1e-12) and np.all(inputs <= MODEL.u_max + 1e-12)
    np.testing.assert_allclose(rollout_np(MODEL, s0, inputs), states, atol=1e-12)
    hover = brake_inputs(MODEL, np.zeros(9))
    np.testing.assert_allclose(hover, [0, 0, 0, MODEL.gravity_mps2], atol=1e-12)
    sh = shifted_inputs(inputs[:4], 1, tail=hover)
    np.testing.assert_array_equal(sh[:3], inputs[1:4])
    np.testing.assert_array_equal(sh[3], hover)


# ------------------------------------------------------------------------------------------------ selection
def test_select_obstacles_box_cap_and_keys() -> None:
    obs = [
        Polytope.box((0.5, 0.5, 0.5), (3.0, 0.0, 1.0), name="near"),
        Polytope.box((0.5, 0.5, 0.5), (0.0, 9.0, 1.0), name="edge"),  # AABB reaches into the 20 m box
        Polytope.box((0.5, 0.5, 0.5), (0.0, 11.0, 1.0), name="out_y"),
        Polytope.box((0.5, 0.5, 0.5), (0.0, 0.0, 5.0), name="out_z"),  # z box is 6 m tall: [-2, 4]
        Polytope.box((0.5, 0.5, 0.5), (-1.5, 0.0, 1.0), name="nearest"),
    ]
    sel = select_obstacles(obs, np.array([0.0, 0.0, 1.0]))
    assert sel.keys == ("nearest", "near", "edge") and sel.indices == (4, 0, 1)
    assert sel.n_in_box == 3 and sel.n_dropped == 0
    np.testing.assert_allclose(sel.distances_m, [1.0, 2.5, 8.5])
    capped = select_obstacles(obs, np.array([0.0, 0.0, 1.0]), max_count=2)
    assert capped.keys == ("nearest", "near") and capped.n_dropped == 1
    assert obstacle_keys([Polytope.box((1, 1, 1)), Polytope.box((1, 1, 1))]) == ["#0", "#1"]
    with pytest.raises(ValueError, match="center_enu_m"):
        select_obstacles(obs, np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="box_size_m"):
        select_obstacles(obs, np.zeros(3), box_size_m=(20, -1, 6))
    with pytest.raises(TypeError, match=r"obstacles\[1\]"):
        select_obstacles([obs[0], "box"], np.zeros(3))  # type: ignore[list-item]


# ------------------------------------------------------------------------------------------------ fallbacks
def _straight(p0, p1, duration_s: float) -> Reference:
    t = np.linspace(0.0, duration_s, int(duration_s * 10) + 1)
    a = t / duration_s
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    pos = p0[None] + (p1 - p0)[None] * a[:, None]
    return Reference(t, pos, np.tile((p1 - p0) / duration_s, (len(t), 1)), np.zeros(len(t)))


REF = _straight((0, 0, 1), (0, 10, 1), 5.0)


def _exact_min_alpha(obstacles, states) -> float:
    return float(_exact_grid(obstacles, states)[:, :, 1:].min())


def test_unsafe_plan_falls_back_to_safe_brake_then_shifted() -> None:
    wall = [Polytope.box((1.0, 0.1, 1.0), (0.0, 1.6, 1.0), name="wall")]
    # a penalty so weak and a single iteration: the ADMM iterate tracks the reference straight into the wall
    planner = ScaleADMMPlanner(ScaleADMMConfig(sigma=1e-4, max_iterations=1, budget_s=10.0))
    st = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]), np.zeros(3))
    plan = planner.plan(st, REF, wall)
    assert plan.status == PlanStatus.FALLBACK_BRAKE
    assert "unsafe" in plan.message and "braking" in plan.message
    assert plan.min_alpha >= 1.0
    assert _exact_min_alpha(wall, plan.states) >= 1.0
    # with a safe previous plan, the next failure uses it shifted by one step
    planner.reset()
    first = planner.plan(st, REF, [])  # no obstacle sensed yet: one QP, the reference is tracked
    assert first.status == PlanStatus.CONVERGED
    far_wall = [Polytope.box((1.0, 0.1, 1.0), (0.0, 6.0, 1.0), name="wall")]
    s1 = first.states[1]
    st1 = VehicleState(0.1, s1[0:3], s1[3:6], s1[6:9])
    fast_ref = _straight((0, 0, 1), (0, 40, 1), 5.0)  # tracking it runs into the wall within the horizon
    nxt = planner.plan(st1, fast_ref, far_wall)
    assert nxt.status == PlanStatus.FALLBACK_SHIFTED, nxt.message
    assert "shifted by 1" in nxt.message
    np.testing.assert_allclose(nxt.inputs[:-1], first.inputs[1:])
    assert _exact_min_alpha(far_wall, nxt.states) >= 1.0


def test_solver_failure_is_reported_and_replaced() -> None:
    # faster than the model's speed bound: the state QP (hard bounds on s_1) is infeasible
    planner = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0))
    st = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 9.0, 0.0]), np.zeros(3))
    box = [Polytope.box((0.3, 0.3, 0.3), (3.0, 4.0, 1.0), name="box")]
    plan = planner.plan(st, REF, box)
    assert plan.status == PlanStatus.FALLBACK_BRAKE
    assert "solver failure" in plan.message and "state QP status" in plan.message
    assert np.all(np.isfinite(plan.states)) and plan.min_alpha >= 1.0
    assert math.isfinite(plan.timings_s["total"])


def test_scale_lower_bound_with_need_below_matches_the_full_grid_below_it_and_stays_a_bound():
    """The sphere prefilter (need_below) leaves every entry a valid lower bound (<= the exact SAT alpha*) and gives
    the full face bound wherever that is below need_below; static and moving obstacles."""
    rng = np.random.default_rng(3)
    obstacles = [Polytope.box(rng.uniform(0.1, 0.6, 3), rng.uniform(-2, 2, 3), name=f"o{k}") for k in range(12)]
    obs = ObstaclePack.from_obstacles(obstacles, 6)
    T = 9
    yaw = rng.uniform(-np.pi, np.pi, T)
    R = np.stack([[[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]] for a in yaw])
    p = rng.uniform(-2, 2, (T, 3))
    for pack in (obs, obs.with_translations(rng.uniform(-0.5, 0.5, (T, obs.m, 3)))):
        full = scale_lower_bound(PACK, pack, R, p)
        for need in (1.2, 3.0):
            fast = scale_lower_bound(PACK, pack, R, p, need_below=need)
            below = full < need
            assert below.any() and (~below).any()
            np.testing.assert_allclose(fast[below], full[below], atol=1e-12)
            trip = np.argwhere(np.ones_like(full, bool))
            sat = sat_min_scale_triples(PACK, pack, R, p, trip).reshape(full.shape)
            assert np.all(fast <= sat + 1e-9)  # a lower bound everywhere
            assert np.all((fast < need) == below)  # the same triples are flagged below need_below


def test_sphere_lower_bound_is_a_bound_and_its_box_term_is_tight_for_walls():
    """The cheap prefilter (ball about the part vs the obstacle's ball and AABB) stays <= the exact SAT alpha* for
    rotated, elongated and moving obstacles; next to a long thin wall its AABB term is far tighter than the ball
    alone (the ball of a 10 m wall reaches 5 m out)."""
    rng = np.random.default_rng(11)
    obstacles = [
        Polytope.box(rng.uniform(0.05, 3.0, 3), rng.uniform(-3, 3, 3),
                     rotation=Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), name=f"o{k}")
        for k in range(10)
    ]
    obs = ObstaclePack.from_obstacles(obstacles, 6)
    T = 12
    yaw = rng.uniform(-np.pi, np.pi, T)
    R = np.stack([[[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]] for a in yaw])
    p = rng.uniform(-3, 3, (T, 3))
    trip = np.argwhere(np.ones((PACK.n, obs.m, T), bool))
    for pack in (obs, obs.with_translations(rng.uniform(-0.5, 0.5, (T, obs.m, 3)))):
        lb = sphere_lower_bound(PACK, pack, R, p)
        sat = sat_min_scale_triples(PACK, pack, R, p, trip).reshape(lb.shape)
        assert lb.shape == (PACK.n, obs.m, T) and np.all(lb >= 0.0)
        assert np.all(lb <= sat + 1e-9)
    wall = ObstaclePack.from_obstacles([Polytope.box((5.0, 0.1, 2.0), (0.0, 2.0, 1.0), name="wall")], 6)
    R1, p1 = np.eye(3)[None], np.array([[0.0, 0.0, 1.0]])  # 1.9 m in front of the wall's face
    lb = sphere_lower_bound(PACK, wall, R1, p1)
    r_part = np.linalg.norm(PACK.verts, axis=-1).max(-1)
    ball_only = max(0.0, 2.0 - float(np.linalg.norm([5.0, 0.1, 2.0]))) / r_part  # 0: the ball reaches the vehicle
    assert np.all(ball_only == 0.0)
    sat = sat_min_scale_triples(PACK, wall, R1, p1, np.argwhere(np.ones(lb.shape, bool))).reshape(lb.shape)
    assert np.all(lb > 0.5 * sat) and np.all(lb <= sat + 1e-9)

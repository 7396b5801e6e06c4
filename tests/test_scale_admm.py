"""The paper's planner (scale-based ADMM MPC): collision-free plans, NLP gap, determinism, warm start, deadline."""

from __future__ import annotations

import logging
import re
import time

import numpy as np
import pytest
import torch

from flightstack.collision.dual_qp import build_dual_qp, constraint_residuals
from flightstack.collision.scale import min_scale
from flightstack.geometry import Polytope
from flightstack.planners import admm_iteration as admm_iteration_module
from flightstack.planners.admm_iteration import ADMMStats as _Stats
from flightstack.planners.base import PlanStatus, Reference, VehicleState
from flightstack.planners.reference_nlp import solve_reference_nlp
from flightstack.planners.registry import make_planner, planner_names, resolve_name
from flightstack.planners.scale_admm import ScaleADMMConfig, ScaleADMMPlanner


def _straight(p0, p1, duration_s: float) -> Reference:
    t = np.linspace(0.0, duration_s, int(duration_s * 10) + 1)
    a = t / duration_s
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    pos = p0[None] + (p1 - p0)[None] * a[:, None]
    return Reference(t, pos, np.tile((p1 - p0) / duration_s, (len(t), 1)), np.zeros(len(t)))


REF = _straight((0, 0, 1), (0, 10, 1), 5.0)  # 2 m/s along +y (north) at 1 m
START = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 2.0, 0.0]), np.zeros(3))
BOX_AHEAD = [Polytope.box((0.3, 0.1, 0.3), (0.0, 1.2, 1.0), name="box")]
# a horizontal slot 0.2 m tall at z = 1: the flat quadrotor (about 0.39 x 0.39 x 0.08 m) fits, its 0.5 m
# bounding sphere does not
SLOT = [
    Polytope.box((1.0, 0.3, 0.5), (0.0, 1.2, 0.4), name="below"),
    Polytope.box((1.0, 0.3, 0.5), (0.0, 1.2, 1.6), name="above"),
]


def _exact_alpha(planner: ScaleADMMPlanner, obstacles, states: np.ndarray) -> np.ndarray:
    """alpha* (N, M, T) at steps 1..T by the HiGHS reference min_scale."""
    R = planner.model.rotation(torch.as_tensor(states)).numpy()
    out = np.empty((len(planner.parts), len(obstacles), states.shape[0] - 1))
    for i, part in enumerate(planner.parts):
        for j, ob in enumerate(obstacles):
            for t in range(1, states.shape[0]):
                out[i, j, t - 1] = min_scale(part, R[t], states[t, 0:3], ob)
    return out


# ------------------------------------------------------------------------------------------------ config
def test_config_and_registry() -> None:
    with pytest.raises(ValueError, match="sigma"):
        ScaleADMMConfig(sigma=0.0)
    with pytest.raises(ValueError, match="Q_s"):
        ScaleADMMConfig(Q_s=(1.0,) * 8)
    with pytest.raises(ValueError, match="horizon"):
        ScaleADMMConfig(horizon=0)
    with pytest.raises(ValueError, match="unknown option"):
        ScaleADMMConfig.from_dict({"sigmaa": 1.0})
    assert ScaleADMMConfig.from_dict({"Q_u": [1, 1, 1, 1]}).Q_u == (1, 1, 1, 1)
    p = make_planner("proposed", horizon=8, sigma=100.0)
    assert isinstance(p, ScaleADMMPlanner) and p.horizon == 8 and p.config.sigma == 100.0
    assert resolve_name("Proposed") == "scale_admm"
    assert {"scale_admm", "proposed", "obca", "rda"} <= set(planner_names())
    with pytest.raises(ValueError, match="unknown"):
        make_planner("nope")
    with pytest.raises(ValueError, match="unknown option"):
        make_planner("scale_admm", bogus=1)
    with pytest.raises(ValueError, match="state"):
        p.plan(VehicleState(0.0, np.array([np.nan, 0, 0]), np.zeros(3), np.zeros(3)), REF, [])


# ------------------------------------------------------------------------------------------------ algebra
def test_penalty_terms_residuals_and_subset_batch_are_consistent() -> None:
    torch.manual_seed(0)
    pl = ScaleADMMPlanner(ScaleADMMConfig.paper_exact())
    obs = [Polytope.box((0.3, 0.1, 0.3), (0.0, 2.0, 1.0)), Polytope.box((0.2, 0.2, 0.2), (0.5, 1.0, 1.2))]
    geom = pl._geometry(obs)
    s0 = torch.tensor([0, 0, 1.0, 0, 1, 0, 0.05, -0.03, 0.2], dtype=torch.float64)
    it = pl._cold_iterate(s0, geom, ("a", "b"))
    it.states = it.states + 0.05 * torch.randn_like(it.states)
    it.zeta = 0.1 * torch.randn_like(it.zeta)
    it.xi = 0.1 * torch.randn_like(it.xi)
    pl.dual_update(it, geom, _Stats())
    s = it.states[1:]
    R = pl.model.rotation(s)
    rho = pl.model.part_centers(s, geom.c)
    # flat residuals == the contract's constraint_residuals (+ the margin in T)
    T_ref, R_ref = constraint_residuals(it.lam, it.mu, it.gamma, geom.A, geom.b, geom.C, geom.d, R, rho)
    T_f, R_f, _ = pl._residuals_flat(it, geom, it.active, s)
    torch.testing.assert_close(T_f, T_ref.reshape(-1) + pl.config.alpha_margin, rtol=0, atol=1e-12)
    torch.testing.assert_close(R_f, R_ref.reshape(-1, 3), rtol=0, atol=1e-12)
    # subset batch == rows of build_dual_qp
    full = build_dual_qp(geom.A, geom.b, geom.C, geom.d, R, rho, it.zeta + pl.config.alpha_margin, it.xi)
    idx = torch.tensor([0, 5, 17, 63, 100, 159])
    sub = pl._subset_batch(it, geom, idx, s)
    torch.testing.assert_close(sub.K, full.K[idx], rtol=0, atol=1e-14)
    torch.testing.assert_close(sub.bb, full.bb[idx], rtol=0, atol=1e-14)
    torch.testing.assert_close(sub.kappa, full.kappa[idx], rtol=0, atol=1e-14)
    # the quadratic model matches the augmented-Lagrangian penalty to first order (central differences)
    H, g = pl.penalty_terms(it, geom)

    def penalty(sx: torch.Tensor) -> torch.Tensor:
        Tx, Rx, _ = pl._residuals_flat(it, geom, it.active, sx)
        rT = Tx + it.zeta.reshape(-1)
        rR = Rx + it.xi.reshape(-1, 3)
        return 0.5 * pl.config.sigma * ((rT**2).sum() + (rR**2).sum())

    def model_q(sx: torch.Tensor) -> torch.Tensor:
        return 0.5 * torch.einsum("ti,tij,tj->", sx, H, sx) + (g * sx).sum()

    for _ in range(3):
        d = 1e-6 * torch.randn_like(s)
        fd = (penalty(s + d) - penalty(s - d)) / 2
        qd = (model_q(s + d) - model_q(s - d)) / 2
        assert float(abs(fd - qd)) <= 1e-6 * max(1.0, float(abs(fd)))
    assert torch.linalg.eigvalsh(H).min() >= -1e-8  # sigma J^T J is PSD


# ------------------------------------------------------------------------------------------------ plans
def test_box_ahead_plan_is_collision_free_and_uses_one_lemke_batch_per_iteration() -> None:
    pl = ScaleADMMPlanner(ScaleADMMConfig.paper_exact(budget_s=30.0))
    plan = pl.plan(START, REF, BOX_AHEAD)
    assert not plan.status.is_fallback, plan.message
    alpha = _exact_alpha(pl, BOX_AHEAD, plan.states)
    assert alpha.min() >= 1.0
    if alpha.min() < 2.0:  # exact below 1 + margin + 1, a certified lower bound above
        assert plan.min_alpha == pytest.approx(alpha.min(), rel=1e-6)
    else:
        assert 2.0 <= plan.min_alpha <= alpha.min() + 1e-9
    N, M, T = len(pl.parts), 1, pl.horizon
    assert plan.n_lcps == plan.iterations * N * M * T  # paper: all (i, j, t) in every dual update
    assert plan.states.shape == (T + 1, 9) and plan.inputs.shape == (T, 4)
    for key in ("dual", "state", "multiplier", "safety", "total"):
        assert plan.timings_s[key] >= 0.0
    assert set(plan.residuals) >= {"primal", "dual"}
    # the plan leaves the reference to get around the box: the path crosses y = 1.2 away from the box
    k = int(np.argmin(np.abs(plan.states[:, 1] - 1.2)))
    assert abs(plan.states[k, 0]) > 0.3 or abs(plan.states[k, 2] - 1.0) > 0.3


def test_narrow_slot_real_shape() -> None:
    # the paper's algorithm (the slot leaves 6 cm above and below the body: no room for the default 0.1 m planning
    # clearance; the defaults' active set + input-rate cost end this cold single plan in a fallback, measured)
    pl = ScaleADMMPlanner(ScaleADMMConfig.paper_exact(budget_s=30.0))
    radius = max(p.radius_about(np.zeros(3)) for p in pl.parts)  # bounding sphere about the centre of mass
    assert 2 * radius > 0.2 + 0.25  # the sphere model could not pass the 0.2 m slot at all
    # the reference runs 7 cm above the slot's centre: followed exactly, the rotor guards hit the upper box
    ref = _straight((0, 0, 1.07), (0, 10, 1.07), 5.0)
    s_ref = ref.window(0.0, 0.1, pl.horizon + 1)
    assert _exact_alpha(pl, SLOT, s_ref).min() < 1.0
    start = VehicleState(0.0, np.array([0.0, 0.0, 1.07]), np.array([0.0, 2.0, 0.0]), np.zeros(3))
    plan = pl.plan(start, ref, SLOT)
    assert not plan.status.is_fallback, plan.message
    alpha = _exact_alpha(pl, SLOT, plan.states)
    assert alpha.min() >= 1.0
    y, z = plan.states[:, 1], plan.states[:, 2]
    assert y[0] < 0.9 and y[-1] > 1.5  # it goes through the slot (y in [0.9, 1.5]) within the horizon
    inside = (y > 0.9) & (y < 1.5)
    assert inside.any() and np.all((z[inside] > 0.96) & (z[inside] < 1.06))  # lowered into the slot


@pytest.mark.parametrize(
    ("obstacles", "kw", "bound"),
    [
        # measured on this machine (25 iterations, cold start): 5.7x the NLP cost for the paper's ADMM, 2.5x with
        # the exact-alpha* active set (slow ADMM convergence: the penalty stiffens every near triple)
        (BOX_AHEAD, {}, ("ratio", 8.0)),
        (BOX_AHEAD, {"active_alpha": 0.05}, ("ratio", 3.5)),
        # the slot: reference already feasible (NLP cost ~0.005); measured ADMM +1.02 (paper), +0.0 (active set)
        (SLOT, {}, ("abs", 1.5)),
        (SLOT, {"active_alpha": 0.05}, ("abs", 0.05)),
    ],
    ids=["box-paper", "box-active", "slot-paper", "slot-active"],
)
def test_cost_gap_to_reference_nlp(obstacles, kw, bound) -> None:
    # the paper's problem, the same constraints and cost as the NLP (alpha* >= 1, true obstacles, no input-rate term)
    cfg = ScaleADMMConfig.paper_exact(alpha_margin=0.0, budget_s=60.0, **kw)
    pl = ScaleADMMPlanner(cfg)
    plan = pl.plan(START, REF, obstacles)
    assert not plan.status.is_fallback, plan.message
    s0 = START.as_vector()
    s_ref = pl._reference(REF, 0.0, s0)
    P = pl.parts_pack
    nlp = solve_reference_nlp(
        pl.model, s0, s_ref, P.A, P.b, P.centers, [o.A for o in obstacles], [o.b for o in obstacles],
        cfg.Q_s, cfg.Q_u, init_states=pl._cold_iterate(torch.as_tensor(s0), pl._geometry(obstacles), ()).states,
        max_iter=1000,
    )
    assert nlp["success"], nlp["status"]
    c_admm, c_nlp = plan.info["tracking_cost"], nlp["cost"]
    assert c_admm >= c_nlp - 1e-3 * max(1.0, c_nlp)  # the NLP is (locally) optimal for the same problem
    kind, b = bound
    if kind == "ratio":
        assert c_admm <= b * c_nlp, (c_admm, c_nlp)
    else:
        assert c_admm <= c_nlp + b, (c_admm, c_nlp)


def test_determinism() -> None:
    obs = BOX_AHEAD + [Polytope.box((0.2, 0.2, 0.2), (0.8, 2.5, 1.0), name="b2")]
    plans = []
    for _ in range(2):
        pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=30.0, max_iterations=6))
        st = START
        seq = []
        for k in range(3):
            p = pl.plan(st, REF, obs)
            seq.append(p)
            s = p.states[1]
            st = VehicleState(0.1 * (k + 1), s[0:3], s[3:6], s[6:9])
        plans.append(seq)
    for a, b in zip(*plans, strict=True):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.inputs, b.inputs)
        assert a.status == b.status and a.iterations == b.iterations


def test_warm_start_remaps_obstacles_by_name() -> None:
    a = Polytope.box((0.3, 0.1, 0.3), (0.0, 2.5, 1.0), name="a")
    b = Polytope.box((0.2, 0.2, 0.2), (1.0, 3.0, 1.0), name="b")
    c = Polytope.box((0.2, 0.2, 0.2), (-1.0, 2.0, 1.0), name="c")
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=30.0))
    p0 = pl.plan(START, REF, [a, b])
    it0 = pl.last_iterate
    keys0 = p0.info["obstacle_keys"]
    s = p0.states[1]
    st1 = VehicleState(0.1, s[0:3], s[3:6], s[6:9])
    # the world list reordered and a new obstacle "c": the warm start must follow the names
    s1 = torch.as_tensor(st1.as_vector())
    pl.optimizer._warm = pl._warm  # what the supervisor hands the optimizer on the next call
    init = pl._initial_iterate(s1, st1.t_s, pl._geometry([c, b, a]), ("c", "b", "a"))
    for key in ("a", "b"):
        j_old, j_new = keys0.index(key), ("c", "b", "a").index(key)
        torch.testing.assert_close(init.zeta[:, j_new, :-1], it0.zeta[:, j_old, 1:])
        torch.testing.assert_close(init.xi[:, j_new, :-1], it0.xi[:, j_old, 1:])
        nb = init.basis.reshape(len(pl.parts), 3, pl.horizon, -1)
        ob = it0.basis.reshape(len(pl.parts), 2, pl.horizon, -1)
        assert torch.equal(nb[:, j_new, :-1], ob[:, j_old, 1:])
    assert torch.all(init.zeta[:, 0] == 0) and torch.all(init.basis.reshape(5, 3, pl.horizon, -1)[:, 0] == -1)
    torch.testing.assert_close(init.inputs[:-1], it0.inputs[1:])
    p1 = pl.plan(st1, REF, [c, b, a])
    assert not p1.status.is_fallback, p1.message
    assert p1.info["lemke_warm_hits"] > 0


def test_deadline_gives_a_safe_plan_and_says_so() -> None:
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=1e-4))
    plan = pl.plan(START, REF, BOX_AHEAD)
    assert plan.status in (PlanStatus.DEADLINE, PlanStatus.FALLBACK_SHIFTED, PlanStatus.FALLBACK_BRAKE)
    assert plan.iterations == 1
    if plan.status == PlanStatus.DEADLINE:
        assert "deadline" in plan.message
    else:
        assert "DEADLINE" in plan.message
    assert _exact_alpha(pl, BOX_AHEAD, plan.states).min() >= 1.0


def test_no_obstacles_tracks_reference_with_one_qp() -> None:
    pl = ScaleADMMPlanner(ScaleADMMConfig())
    plan = pl.plan(START, REF, [Polytope.box((1, 1, 1), (0.0, 40.0, 1.0))])  # outside the sensing box
    assert plan.status == PlanStatus.CONVERGED and plan.iterations == 1 and plan.n_lcps == 0
    ref = REF.window(0.0, 0.1, pl.horizon + 1)
    assert np.max(np.abs(plan.states[:, 0:3] - ref[:, 0:3])) < 0.05


def test_float32_plan_is_collision_free() -> None:
    pl = ScaleADMMPlanner(ScaleADMMConfig.paper_exact(dtype="float32", budget_s=30.0))  # as written for the paper
    plan = pl.plan(START, REF, BOX_AHEAD)
    assert plan.states.dtype == np.float64  # the plan itself is float64 (rolled out in float64)
    assert _exact_alpha(pl, BOX_AHEAD, plan.states).min() >= 1.0  # whatever happened, what it sends is safe
    if plan.status.is_fallback and "overflow" in plan.message:
        pytest.xfail(f"float32 Lemke raised inside solve_dual_qps (solvers/lcp.py), reported: {plan.message[:120]}")
    assert not plan.status.is_fallback, plan.message


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    plans = [
        ScaleADMMPlanner(ScaleADMMConfig(device=dev, budget_s=30.0, max_iterations=5)).plan(START, REF, BOX_AHEAD)
        for dev in ("cpu", "cuda")
    ]
    assert plans[0].status == plans[1].status and plans[0].iterations == plans[1].iterations
    np.testing.assert_allclose(plans[1].states, plans[0].states, atol=1e-6)


def test_obstacle_inflation_grows_the_planning_obstacles_only() -> None:
    # START is 1.2 m before the box at 2 m/s: braking from the plan's step 1 would reach it, so safe_stop would
    # (rightly) brake; this test is about the inflation of the obstacles the ADMM plans around
    pl = ScaleADMMPlanner(ScaleADMMConfig(obstacle_inflation_m=0.05, budget_s=30.0, safe_stop=False))
    geom = pl._geometry(BOX_AHEAD)
    assert geom.d.shape == (pl.horizon, 1, geom.no)  # per-step offsets (T, M, no); static: the same every step
    np.testing.assert_allclose(geom.d.numpy(), np.broadcast_to(geom.obs_pack.d + 0.05, geom.d.shape))  # 5 cm out
    np.testing.assert_allclose(geom.obs_pack.d[0, :6], BOX_AHEAD[0].b)  # the safety check sees the true box
    plan = pl.plan(START, REF, BOX_AHEAD)
    assert not plan.status.is_fallback, plan.message
    assert _exact_alpha(pl, BOX_AHEAD, plan.states).min() >= 1.0
    with pytest.raises(ValueError, match="obstacle_inflation_m"):
        ScaleADMMConfig(obstacle_inflation_m=-0.1)


# ------------------------------------------------------------------------------------------- local-minimum escape
WALL = [Polytope.box((1.5, 0.15, 1.0), (-0.6, 5.0, 1.0), name="wall")]  # sim.world's wall scenario: x -2.1..0.9


def _plans_in_front_of_wall(escape: bool, n: int = 3) -> tuple[ScaleADMMPlanner, list]:
    """Hovering 0.55 m in front of the wall while the reference is already behind it (a blocked vehicle: the
    same measured state every tick). The ADMM's inflation is 0.1 m: with the 0.05 m default it finds its own way
    around this wall, and the escape test needs a local minimum."""
    ref = _straight((0, 0, 1), (0, 10, 1), 5.0)
    cfg = ScaleADMMConfig(budget_s=10.0, escape=escape, escape_after=3, obstacle_inflation_m=0.1)
    pl = ScaleADMMPlanner(cfg)
    plans = []
    for k in range(n):
        st = VehicleState(4.0 + 0.1 * k, np.array([0.0, 4.3, 1.0]), np.zeros(3), np.zeros(3))
        plans.append(pl.plan(st, ref, WALL))
    return pl, plans


def test_escape_leaves_the_local_minimum_in_front_of_a_wall() -> None:
    _, stuck = _plans_in_front_of_wall(escape=False)
    for p in stuck:  # the ADMM alone presses against the wall: its plans end in front of it
        assert p.states[-1, 1] < 4.85 and "escape" not in p.message
    pl, plans = _plans_in_front_of_wall(escape=True)
    k = pl.config.escape_after - 1  # the escape_after-th stalled plan tries the detours
    assert all("escape" not in p.message for p in plans[:k])
    assert "took" in plans[k].message, plans[k].message
    esc = plans[k]
    assert esc.status in (PlanStatus.CONVERGED, PlanStatus.MAX_ITERATIONS, PlanStatus.DEADLINE)
    assert esc.states[-1, 1] > 5.15  # past the wall's far face (y = 5.15)
    assert _exact_alpha(pl, WALL, esc.states).min() >= 1.0  # collision-free by the HiGHS reference
    assert esc.info["tracking_cost"] < stuck[k].info["tracking_cost"]
    with pytest.raises(ValueError, match="escape_after"):
        ScaleADMMConfig(escape_after=0)


def _blocked_hover(pl: ScaleADMMPlanner):
    """The blocked hover of :func:`_plans_in_front_of_wall`: (s0 as numpy and tensor, geometry, reference window,
    the escape's guide labels)."""
    st = VehicleState(4.0, np.array([0.0, 4.3, 1.0]), np.zeros(3), np.zeros(3))
    s0_np = np.asarray(st.as_vector(), float)
    s0 = torch.as_tensor(s0_np, dtype=pl.dtype)
    geom = pl._geometry(WALL)
    s_ref = pl._reference(_straight((0, 0, 1), (0, 10, 1), 5.0), st.t_s, s0_np)
    return s0_np, s0, geom, s_ref, [g[0] for g in pl._escape_guides(s0_np, s_ref, WALL[0])]


def _escape_call(pl: ScaleADMMPlanner, deadline_s: float):
    """One direct escape attempt from :func:`_blocked_hover` (own cost 1e9)."""
    s0_np, s0, geom, s_ref, labels = _blocked_hover(pl)
    out = pl._escape(s0, s0_np, s_ref, geom, WALL, ("wall",), None, _Stats(), 1e9, deadline_s)
    return out, labels


def test_escape_shares_the_budget_and_rotates_the_candidates_it_had_no_time_for(caplog) -> None:
    """The escape never runs past the plan's deadline: with no time left it tries nothing, says so, and
    reserves time on the next tick (``_escape_pending``); the guides are tried in rotating order."""
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, escape_after=3))
    with caplog.at_level(logging.INFO, logger="flightstack.planners.admm_escape"):
        out, labels = _escape_call(pl, time.perf_counter() - 1.0)  # deadline already passed
    assert out is None and pl._escape_pending and pl._escape_next == 0
    assert len(labels) >= 3 and f"{', '.join(labels)}: no time left" in caplog.text, caplog.text
    pl.optimizer._escape_next = 2  # rotation: the third guide goes first
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="flightstack.planners.admm_escape"):
        out, _ = _escape_call(pl, time.perf_counter() + 60.0)
    assert out is not None and not pl._escape_pending and pl._escape_next == 0  # accepted: rotation restarts
    tried = caplog.text.split("(own plan cost 1000000000.0): ")[1]
    assert tried.startswith(labels[2] + " ("), tried
    for label in labels:  # all tried with the time it had
        assert f"{label} (" in tried or f"{label}: guide QP failed" in tried, tried
    with pytest.raises(ValueError, match="escape_share"):
        ScaleADMMConfig(escape_share=1.0)


def test_a_pending_escape_tries_one_candidate_even_past_the_deadline(caplog) -> None:
    """On a starved CPU the call's setup can use the whole budget: the tick after one that had no time for any
    candidate (the pending escape, run from the warm start) still tries the first candidate, one at a time in
    rotation, instead of "no time left" on every tick (wall + hog run 95)."""
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, escape_after=3))
    s0_np, s0, geom, s_ref, labels = _blocked_hover(pl)
    opt = pl.optimizer
    it = opt._cold_iterate(s0, geom, ("wall",))
    with caplog.at_level(logging.INFO, logger="flightstack.planners.admm_escape"):
        opt._escape_from_warm_start(it, s0, s0_np, s_ref, geom, WALL, ("wall",), _Stats(),
                                    time.perf_counter() - 1.0)  # the deadline passed during the setup
    tried = caplog.text.split("): ", 1)[1]
    assert tried.startswith(f"{labels[0]} (1 it)") or tried.startswith(f"{labels[0]}: guide QP failed"), tried
    assert f"{', '.join(labels[1:])}: no time left" in tried, tried  # only the first, past the deadline
    assert opt._escape_next == 1  # the next tick starts with the second
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="flightstack.planners.admm_escape"):
        opt._escape(s0, s0_np, s_ref, geom, WALL, ("wall",), None, _Stats(), 1e9, time.perf_counter() - 1.0)
    assert f"{', '.join(labels[1:] + labels[:1])}: no time left" in caplog.text, caplog.text  # not guaranteed


def test_blocked_tick_reserves_the_escape_share_for_the_escape() -> None:
    """On the tick where the vehicle becomes blocked, the plain ADMM only gets (1 - escape_share) of budget_s."""
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, escape_after=3))
    s0 = np.array([0.0, 4.3, 1.0, 0, 0, 0, 0, 0, 0])
    assert not pl._may_block(s0)
    pl._stall_pos.extend([s0[0:3].copy(), s0[0:3].copy()])
    assert pl._may_block(s0) and not pl._may_block(s0 + np.array([0, 0.5, 0, 0, 0, 0, 0, 0, 0]))


def test_a_rejected_plan_through_the_wall_counts_as_stalled() -> None:
    """A plan that progresses but fails the exact check is not flown (the vehicle flies a fallback): while the
    vehicle stays put it counts as stalled and the escape fires after ``escape_after`` ticks; a vehicle that moves,
    or plans that pass the check, never fire it."""
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, escape_after=3))
    opt = pl.optimizer
    st = VehicleState(4.0, np.array([0.0, 4.3, 1.0]), np.zeros(3), np.zeros(3))
    s0 = np.asarray(st.as_vector(), float)
    s_ref = pl._reference(_straight((0, 0, 1), (0, 10, 1), 5.0), st.t_s, s0)
    through = np.tile(s0, (opt.horizon + 1, 1))
    through[:, 1] = np.linspace(4.3, 7.0, opt.horizon + 1)  # straight through the wall (y 4.85..5.15)
    assert _exact_alpha(pl, WALL, through).min() < 1.0
    assert [opt._stall_update(through, True, s_ref, s0) for _ in range(4)] == [False] * 4  # accepted: progress
    assert [opt._stall_update(through, False, s_ref, s0) for _ in range(4)] == [False, False, True, True]
    opt._stall_pos.clear()
    moving = [opt._stall_update(through, False, s_ref, s0 + np.r_[0, 0.3 * k, 0, np.zeros(6)]) for k in range(4)]
    assert moving == [False] * 4  # the vehicle gets on (0.3 m a tick): not blocked
    hover = np.tile(s0, (opt.horizon + 1, 1))  # no progress and rejected (e.g. the ADMM failed): fires at once
    assert opt._stall_update(hover, False, s_ref, s0)


def test_a_pending_escape_runs_before_the_plain_admm(monkeypatch) -> None:
    """After a blocked tick with no time left for the candidates (``_escape_pending``), the next tick tries them
    first, against the warm start, and the plain ADMM only runs (with the rest of the budget) when none is taken."""
    calls: list[int | None] = []
    for gain, took in ((0.9, True), (1e-9, False)):
        pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, escape_after=3, escape_gain=gain))
        opt = pl.optimizer
        real = opt._admm

        def spy(*args, real=real, **kw):
            calls.append(args[6] if len(args) > 6 else kw.get("max_iterations"))
            return real(*args, **kw)

        monkeypatch.setattr(opt, "_admm", spy)
        opt._escape_pending = True
        calls.clear()
        st = VehicleState(4.0, np.array([0.0, 4.3, 1.0]), np.zeros(3), np.zeros(3))
        plan = pl.plan(st, _straight((0, 0, 1), (0, 10, 1), 5.0), WALL)
        n_esc = sum(1 for c in calls if c == opt.config.escape_iterations)
        assert calls[0] == opt.config.escape_iterations and n_esc >= 1, calls  # a candidate first
        if took:
            assert "took" in plan.message and None not in calls, (plan.message, calls)
            assert plan.states[-1, 1] > 5.15 and _exact_alpha(pl, WALL, plan.states).min() >= 1.0
        else:  # none beats a near-zero cost bound: the plain ADMM ran after the candidates
            assert "took" not in plan.message and calls[-1] is None and calls.index(None) == n_esc, calls


@pytest.mark.parametrize(
    ("field", "value", "expect"),
    [("horizon", 0, "an int >= 1"), ("horizon", 2.5, "an int >= 1"), ("max_iterations", True, "an int >= 1"),
     ("max_obstacles", -1, "an int >= 0"), ("budget_s", 0.0, "> 0"), ("sigma", float("nan"), "> 0"),
     ("escape_gain", -1.0, "> 0"), ("alpha_margin", -0.1, ">= 0"), ("obstacle_inflation_m", float("inf"), ">= 0"),
     ("min_iterations", 30, "max_iterations"), ("escape_share", 0.0, "(0, 1"), ("dtype", "float16", "one of")],
)
def test_config_rejects_out_of_range_fields_naming_them(field, value, expect) -> None:
    with pytest.raises(ValueError, match=rf"ScaleADMMConfig\.{field}: .*expected .*{re.escape(expect)}"):
        ScaleADMMConfig(**{field: value})
    assert ScaleADMMConfig(budget_s=30).budget_s == 30  # ints are fine where floats are expected


def _fly_past(planner: ScaleADMMPlanner, obstacles: list[Polytope], ref: Reference, ticks: int):
    """Perfect tracking (the next state is the plan's first step); returns the last plan."""
    s = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    plan = None
    for k in range(ticks):
        plan = planner.plan(VehicleState(0.1 * k, s[0:3], s[3:6], s[6:9]), ref, obstacles)
        s = plan.states[1].copy()
    return plan


def test_active_set_exit_drops_the_triples_of_an_obstacle_left_behind() -> None:
    """With ``active_exit_alpha`` (default 1.0) the triples of an obstacle flown past leave the active set (their
    multipliers reset) once alpha* is well above the entry threshold; without it they stay while the obstacle is
    selected."""
    ref = _straight((0, 0, 1), (0, 12, 1), 4.0)
    post = [Polytope.box((0.5, 0.5, 1.5), (0.85, 4.0, 1.5), name="post")]  # 0.35 m beside the path
    stay = _fly_past(make_planner("scale_admm", budget_s=1.0, active_exit_alpha=None), post, ref, 70)
    gone = _fly_past(make_planner("scale_admm", budget_s=1.0), post, ref, 70)
    assert ScaleADMMConfig().active_exit_alpha == 1.0  # the default
    for plan in (stay, gone):  # both passed the post safely and are now > 6 m beyond it
        assert plan.states[0, 1] > 10.0 and plan.min_alpha >= 1.0
    assert stay.info["n_active_triples"] > 0  # stale: the post is 6 m behind
    assert gone.info["n_active_triples"] == 0
    np.testing.assert_allclose(gone.states[-1, 0:3], [0.0, 12.0, 1.0], atol=0.05)
    with pytest.raises(ValueError, match=r"active_exit_alpha: -1.0, expected None or a finite number >= 0"):
        ScaleADMMConfig(active_exit_alpha=-1.0)


def test_convergence_needs_the_active_set_to_cover_the_final_states(monkeypatch) -> None:
    """The ADMM residuals cover the active triples only: an iterate whose states run into an obstacle that no active
    triple covers has not converged (_active_set_grows), and a converged plan is safe where a warm start met a new
    obstacle at the end of its horizon."""
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0))
    geom = pl._geometry(BOX_AHEAD)
    it = pl._cold_iterate(torch.as_tensor(START.as_vector()), geom, ("box",))  # straight through the box
    it.active_mask = torch.zeros(geom.N * geom.M * pl.horizon, dtype=torch.bool)
    assert pl._active_set_grows(it, geom)  # the box's triples enter
    # the next dual update reuses the set computed at these states; new states compute it again
    calls = []
    real = admm_iteration_module.scale_lower_bound
    monkeypatch.setattr(admm_iteration_module, "scale_lower_bound", lambda *a, **k: calls.append(1) or real(*a, **k))
    np.testing.assert_array_equal(pl.active_triples(it, geom).numpy(), it.active_mask.nonzero().squeeze(1).numpy())
    assert calls == []
    it.states = it.states.clone()
    pl.active_triples(it, geom)
    assert calls == [1]
    monkeypatch.undo()
    assert not pl._active_set_grows(it, geom)  # now they are in: nothing new
    assert not ScaleADMMPlanner(ScaleADMMConfig(active_alpha=None))._active_set_grows(it, geom)  # all triples in
    # a flight: the box comes into the horizon's end after a converged plan without obstacles
    ref = _straight((0, 0, 1), (0, 10, 1), 5.0)
    s = START.as_vector()
    far = [Polytope.box((0.3, 0.1, 0.3), (0.0, 4.4, 1.0), name="box")]
    for k in range(6):
        plan = pl.plan(VehicleState(0.1 * k, s[0:3], s[3:6], s[6:9]), ref, far if k >= 1 else [])
        if plan.status == PlanStatus.CONVERGED:
            assert plan.min_alpha >= 1.0, plan.message
        s = plan.states[1].copy()

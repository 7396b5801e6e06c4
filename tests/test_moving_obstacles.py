"""Time-varying (moving) obstacles: MovingObstacle, per-step dual-QP offsets, the per-step safety check and the
scale-based ADMM planner avoiding an obstacle that crosses its reference (checked with the HiGHS min_scale)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from flightstack.collision.dual_qp import build_dual_qp, constraint_residuals
from flightstack.collision.scale import min_scale
from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorModel
from flightstack.planners.base import MovingObstacle, Reference, VehicleState
from flightstack.planners.moving import snapshot_obstacles
from flightstack.planners.safety import ObstaclePack, PartsPack, check_trajectory
from flightstack.planners.scale_admm import ScaleADMMConfig, ScaleADMMPlanner
from flightstack.solvers.dual_instances import random_scene


def _straight(p0, p1, duration_s: float) -> Reference:
    t = np.linspace(0.0, duration_s, int(duration_s * 10) + 1)
    a = t / duration_s
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    return Reference(t, p0[None] + (p1 - p0)[None] * a[:, None], np.tile((p1 - p0) / duration_s, (len(t), 1)),
                     np.zeros(len(t)))


# 1 m/s along +x (east) at 1.5 m; a 0.8 m cube crosses the reference at x = 1 from the left (north) at 2 m/s, at
# the reference position's time t = 1 s. At t = 0 it is 2 m to the side (clear of the straight plan).
REF = _straight((0, 0, 1.5), (6, 0, 1.5), 6.0)
START = VehicleState(0.0, np.array([0.0, 0.0, 1.5]), np.array([1.0, 0.0, 0.0]), np.zeros(3))
CROSSER = MovingObstacle.from_velocity(Polytope.box((0.4, 0.4, 0.4), (1.0, 2.0, 1.5)), 0.0, (0.0, -2.0, 0.0),
                                       "crosser")


def _true_alpha(planner: ScaleADMMPlanner, mover: MovingObstacle, states: np.ndarray, t0_s: float,
                substeps: int = 2) -> np.ndarray:
    """min over parts of alpha* (HiGHS min_scale) at every sample t = 1..T and the poses between samples (linear
    interpolation), each against the obstacle where it is at that time: ``(T * substeps,)``."""
    dt = planner.dt_s
    out = []
    for t in range(1, states.shape[0]):
        for k in range(1, substeps + 1):
            w = k / substeps
            s = states[t - 1] + w * (states[t] - states[t - 1])
            R = planner.model.rotation(torch.as_tensor(s)).numpy()
            ob = mover.at(t0_s + (t - 1 + w) * dt)
            out.append(min(min_scale(part, R, s[0:3], ob) for part in planner.parts))
    return np.array(out)


# ------------------------------------------------------------------------------------------------ MovingObstacle
def test_moving_obstacle_interpolates_and_extrapolates() -> None:
    box = Polytope.box((0.5, 0.5, 0.5), name="b")
    tr = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 0.0]])
    m = MovingObstacle(box, 10.0, 0.5, tr, "m1")
    np.testing.assert_allclose(m.translation_at(10.0), [0, 0, 0])
    np.testing.assert_allclose(m.translation_at(10.25), [0.5, 0, 0])
    np.testing.assert_allclose(m.translation_at(10.75), [1.0, 1.0, 0])
    np.testing.assert_allclose(m.translation_at(9.5), [-1.0, 0, 0])  # first segment's velocity before the samples
    np.testing.assert_allclose(m.translation_at(11.5), [1.0, 4.0, 0])  # last segment's velocity after them
    np.testing.assert_allclose(m.translation_at(np.array([10.25, 11.5])), [[0.5, 0, 0], [1.0, 4.0, 0]])
    snap = m.at(10.75)
    assert snap.name == "m1" and m.name == "m1" and not m.is_static
    np.testing.assert_allclose(snap.aabb()[0], [0.5, 0.5, -0.5])
    static = MovingObstacle(box, 0.0, 0.0, np.array([[1.0, 2.0, 3.0]]), "s")  # K = 1: static, any dt
    assert static.is_static
    np.testing.assert_allclose(static.translation_at(np.array([-5.0, 100.0])), [[1, 2, 3], [1, 2, 3]])
    v = MovingObstacle.from_velocity(box, 2.0, (0.0, -2.0, 1.0), "v")
    np.testing.assert_allclose(v.translation_at(3.5), [0.0, -3.0, 1.5])
    path = MovingObstacle.from_path(box, 0.0, 0.1, np.array([[5.0, 5.0, 1.0], [5.0, 5.1, 1.0]]), "uav2")
    np.testing.assert_allclose(path.at(0.05).aabb()[0], [4.5, 4.55, 0.5])


def test_moving_obstacle_rejects_bad_data() -> None:
    box = Polytope.box((0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="translations_enu_m.*shape"):
        MovingObstacle(box, 0.0, 0.1, np.zeros((3, 2)), "x")
    with pytest.raises(ValueError, match="translations_enu_m.*finite"):
        MovingObstacle(box, 0.0, 0.1, np.array([[0.0, np.nan, 0.0]]), "x")
    with pytest.raises(ValueError, match="dt_s"):
        MovingObstacle(box, 0.0, 0.0, np.zeros((2, 3)), "x")
    with pytest.raises(ValueError, match="t0_s"):
        MovingObstacle(box, float("inf"), 0.1, np.zeros((2, 3)), "x")
    with pytest.raises(ValueError, match="id"):
        MovingObstacle(box, 0.0, 0.1, np.zeros((2, 3)), "")
    with pytest.raises(TypeError, match="polytope"):
        MovingObstacle("box", 0.0, 0.1, np.zeros((2, 3)), "x")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="vel_enu_mps"):
        MovingObstacle.from_velocity(box, 0.0, (1.0, 2.0), "x")


# ------------------------------------------------------------------------------------------------ dual QPs
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_build_dual_qp_per_step_offsets_equal_the_step_loop(dtype: torch.dtype) -> None:
    """d (T, M, no) builds the same QPs as the (M, no) builder called step by step with d_t; (M, no) broadcast to
    (T, M, no) gives the (M, no) batch exactly."""
    N, M, T = 2, 3, 5
    sc = random_scene(np.random.default_rng(3), N, M, T)
    tt = {k: torch.as_tensor(v, dtype=dtype) for k, v in sc.items()}
    tau = torch.as_tensor(np.random.default_rng(4).normal(size=(T, M, 3)), dtype=dtype)
    d_t = tt["d"][None] + torch.einsum("mfa,tma->tmf", tt["C"], tau)  # (T, M, no): boxes translated per step
    batch = build_dual_qp(tt["A"], tt["b"], tt["C"], d_t, tt["R"], tt["rho"], tt["zeta"], tt["xi"])
    n = batch.n
    K = batch.K.reshape(N, M, T, n, 4)
    bb = batch.bb.reshape(N, M, T, 4)
    ka = batch.kappa.reshape(N, M, T, n)
    g = torch.Generator().manual_seed(0)
    y = torch.rand(N, M, T, n, generator=g, dtype=torch.float64).to(dtype)
    nr, no = batch.nr, batch.no
    T_all, R_all = constraint_residuals(y[..., :nr], y[..., nr : nr + no], y[..., -1], tt["A"], tt["b"], tt["C"],
                                        d_t, tt["R"], tt["rho"])
    for t in range(T):
        one = build_dual_qp(tt["A"], tt["b"], tt["C"], d_t[t], tt["R"][t : t + 1], tt["rho"][t : t + 1],
                            tt["zeta"][:, :, t : t + 1], tt["xi"][:, :, t : t + 1])
        tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-5}
        torch.testing.assert_close(K[:, :, t], one.K.reshape(N, M, n, 4), **tol)  # einsum order: rounding only
        assert torch.equal(bb[:, :, t], one.bb.reshape(N, M, 4))
        assert torch.equal(ka[:, :, t], one.kappa.reshape(N, M, n))
        T1, R1 = constraint_residuals(y[:, :, t : t + 1, :nr], y[:, :, t : t + 1, nr : nr + no], y[:, :, t : t + 1, -1],
                                      tt["A"], tt["b"], tt["C"], d_t[t], tt["R"][t : t + 1], tt["rho"][t : t + 1])
        torch.testing.assert_close(T_all[:, :, t : t + 1], T1, **tol)
        torch.testing.assert_close(R_all[:, :, t : t + 1], R1, **tol)
    static = build_dual_qp(tt["A"], tt["b"], tt["C"], tt["d"], tt["R"], tt["rho"], tt["zeta"], tt["xi"])
    bcast = build_dual_qp(tt["A"], tt["b"], tt["C"], tt["d"][None].expand(T, -1, -1), tt["R"], tt["rho"], tt["zeta"],
                          tt["xi"])
    assert torch.equal(static.K, bcast.K) and torch.equal(static.bb, bcast.bb)
    assert static.K.dtype == dtype
    with pytest.raises(ValueError, match=r"d: expected shape \(5, 3, 6\)"):
        build_dual_qp(tt["A"], tt["b"], tt["C"], d_t[:2], tt["R"], tt["rho"], tt["zeta"], tt["xi"])


# ------------------------------------------------------------------------------------------------ safety check
def test_check_trajectory_per_step_matches_min_scale() -> None:
    """Each pose is checked against the obstacle where it is then (exact alpha* where it decides, lower bounds
    elsewhere); samples-only translations interpolated for the sub-steps equal the translations given per pose."""
    model = QuadrotorModel()
    parts = quadrotor_body()
    pp = PartsPack.from_parts(parts)
    T = 12
    states = np.zeros((T + 1, 9))
    states[:, 0] = np.linspace(0.0, 1.2, T + 1)
    states[:, 2] = 1.5
    t_s = 0.1 * np.arange(T + 1)
    pack = ObstaclePack.from_obstacles([CROSSER.at(0.0)], 6)
    tr = (CROSSER.translation_at(t_s) - CROSSER.translation_at(0.0))[:, None, :]  # (T+1, 1, 3)
    rep = check_trajectory(pp, pack, model, states, translations=tr)
    R = model.rotation(torch.as_tensor(states)).numpy()
    ref = np.array([min(min_scale(p, R[t], states[t, 0:3], CROSSER.at(t_s[t])) for p in parts) for t in range(T + 1)])
    assert not rep.safe and ref[1:].min() < 1.0
    decided = ref < 2.0
    np.testing.assert_allclose(rep.alpha_steps[decided], ref[decided], atol=1e-6)
    assert np.all(rep.alpha_steps <= ref + 1e-6)  # elsewhere certified lower bounds
    assert rep.min_alpha == pytest.approx(ref[1:].min(), abs=1e-6)
    # the static check of the t = 0 snapshot sees nothing
    assert check_trajectory(pp, pack, model, states).safe
    # sub-steps: interpolated sample translations == translations given at every pose (constant velocity)
    fine_t = 0.05 * np.arange(2 * T + 1)
    tr_fine = (CROSSER.translation_at(fine_t) - CROSSER.translation_at(0.0))[:, None, :]
    a = check_trajectory(pp, pack, model, states, substeps=2, translations=tr)
    b = check_trajectory(pp, pack, model, states, substeps=2, translations=tr_fine)
    np.testing.assert_allclose(a.alpha_steps, b.alpha_steps, atol=1e-12)
    assert a.min_alpha <= rep.min_alpha + 1e-9
    # zero translations == the static path, exactly
    zero = check_trajectory(pp, pack, model, states, substeps=2, translations=np.zeros((T + 1, 1, 3)))
    stat = check_trajectory(pp, pack, model, states, substeps=2)
    assert np.array_equal(zero.alpha_steps, stat.alpha_steps) and zero.safe == stat.safe
    with pytest.raises(ValueError, match="translations: expected shape"):
        check_trajectory(pp, pack, model, states, translations=np.zeros((T, 1, 3)))


# ------------------------------------------------------------------------------------------------ planner
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_planner_avoids_an_obstacle_crossing_the_reference(dtype: str) -> None:
    """The plan is collision-free at every step (and half step) against the moving obstacle (HiGHS min_scale),
    while the plan around its frozen t = 0 snapshot flies into the true motion."""
    cfg = ScaleADMMConfig(budget_s=10.0, dtype=dtype)
    pl = ScaleADMMPlanner(cfg)
    plan = pl.plan(START, REF, [CROSSER])
    assert not plan.status.is_fallback, plan.message
    a = _true_alpha(pl, CROSSER, plan.states, START.t_s)
    assert a.min() >= 1.0, f"min alpha* {a.min():.3f} against the moving obstacle"
    assert plan.min_alpha >= 1.0 and plan.min_alpha <= a.min() + 1e-6
    assert plan.info["obstacle_keys"] == ("crosser",)
    snap = ScaleADMMPlanner(cfg).plan(START, REF, [CROSSER.at(START.t_s)])
    assert not snap.status.is_fallback and snap.min_alpha > 5.0  # the snapshot is far from the straight plan
    a_snap = _true_alpha(pl, CROSSER, snap.states, START.t_s)
    assert a_snap.min() < 1.0, f"the snapshot plan should collide with the true motion (min alpha* {a_snap.min()})"


def test_closed_loop_with_a_crossing_obstacle_and_warm_start_by_id() -> None:
    """A few MPC steps on the planner's own model (time advancing, warm start keyed by the mover's id): every
    flown step is clear of the moving obstacle."""
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0))
    s = START
    hits = 0
    for k in range(12):
        plan = pl.plan(s, REF, [CROSSER, Polytope.box((0.3, 0.3, 0.3), (4.0, -2.0, 1.5), name="static")])
        assert not plan.status.is_fallback, f"step {k}: {plan.message}"
        hits += plan.info["lemke_warm_hits"] if k else 0
        nxt = plan.states[1]
        a = _true_alpha(pl, CROSSER, plan.states[:2], s.t_s)
        assert a.min() >= 1.0, f"step {k}: alpha* {a.min():.3f}"
        s = VehicleState(s.t_s + pl.dt_s, nxt[0:3], nxt[3:6], nxt[6:9])
        assert set(pl.last_iterate.keys) == {"crosser", "static"}
    assert hits > 0  # after the first plan, the mover's duals and bases followed it by id


def test_static_obstacles_plan_exactly_as_polytopes() -> None:
    """Static MovingObstacles (K = 1, or zero motion) give the same plan, bit for bit, as the plain Polytopes;
    the zero-motion per-step geometry equals the static broadcast."""
    box = Polytope.box((0.3, 0.1, 0.3), (0.0, 1.2, 1.0), name="box")
    ref = _straight((0, 0, 1), (0, 10, 1), 5.0)
    s0 = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 2.0, 0.0]), np.zeros(3))
    cfg = ScaleADMMConfig(budget_s=10.0)
    p_poly = ScaleADMMPlanner(cfg).plan(s0, ref, [box])
    p_k1 = ScaleADMMPlanner(cfg).plan(s0, ref, [MovingObstacle(box, 0.0, 0.1, np.zeros((1, 3)), "box")])
    p_v0 = ScaleADMMPlanner(cfg).plan(s0, ref, [MovingObstacle.from_velocity(box, 0.0, (0.0, 0.0, 0.0), "box")])
    for p in (p_k1, p_v0):
        assert np.array_equal(p.states, p_poly.states) and np.array_equal(p.inputs, p_poly.inputs)
        assert p.iterations == p_poly.iterations and p.min_alpha == p_poly.min_alpha
    pl = ScaleADMMPlanner(cfg)
    g_static = pl._geometry([box])
    g_zero = pl._geometry([box], [MovingObstacle(box, 0.0, 0.1, np.zeros((2, 3)), "box")], 0.0)
    assert g_static.d.shape == (cfg.horizon, 1, 6) and torch.equal(g_static.d, g_zero.d)
    assert g_static.obs_pack.trans is None and np.array_equal(g_zero.obs_pack.trans, np.zeros((cfg.horizon, 1, 3)))


def test_baselines_snapshot_moving_obstacles_and_say_so(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="flightstack.planners.moving"):
        out = snapshot_obstacles([CROSSER, Polytope.box((1, 1, 1), name="p")], 0.5, "test_planner")
        snapshot_obstacles([CROSSER], 0.7, "test_planner")
    np.testing.assert_allclose(out[0].aabb()[0], [0.6, 0.6, 1.1])
    assert out[1].name == "p"
    msgs = [r.getMessage() for r in caplog.records if "snapshots" in r.getMessage()]
    assert len(msgs) == 1 and "test_planner" in msgs[0]


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_moving_obstacle_plan_on_cuda_matches_cpu() -> None:
    """The per-step offsets (T, M, no) on the GPU: the planner's moving-obstacle plan is collision-free there too,
    and the per-step dual-QP data equals the CPU build."""
    N, M, T = 2, 3, 5
    sc = random_scene(np.random.default_rng(5), N, M, T)
    cpu = {k: torch.as_tensor(v) for k, v in sc.items()}
    tau = torch.as_tensor(np.random.default_rng(6).normal(size=(T, M, 3)))
    d_t = cpu["d"][None] + torch.einsum("mfa,tma->tmf", cpu["C"], tau)
    args = [cpu["A"], cpu["b"], cpu["C"], d_t, cpu["R"], cpu["rho"], cpu["zeta"], cpu["xi"]]
    ref = build_dual_qp(*args)
    gpu = build_dual_qp(*[a.cuda() for a in args])
    torch.testing.assert_close(gpu.K.cpu(), ref.K, rtol=1e-12, atol=1e-12)
    pl = ScaleADMMPlanner(ScaleADMMConfig(budget_s=10.0, device="cuda"))
    plan = pl.plan(START, REF, [CROSSER])
    assert not plan.status.is_fallback, plan.message
    assert _true_alpha(pl, CROSSER, plan.states, START.t_s).min() >= 1.0

"""Dual-update QPs: data layout, Lemke solutions vs piqp / clarabel, KKT, float32, warm starts, CUDA."""

from __future__ import annotations

import collections

import numpy as np
import pytest
import torch

from flightstack.collision.dual_qp import DualQPBatch, build_dual_qp, constraint_residuals
from flightstack.solvers import dual_lcp
from flightstack.solvers import lcp as lcp_mod
from flightstack.solvers.dual_instances import random_dual_batch, random_scene, scene_to_batch
from flightstack.solvers.dual_lcp import dual_qp_to_lcp, solve_dual_qps
from flightstack.solvers.lcp import LCPStatus, lemke_kernel_available
from flightstack.solvers.qp_reference import PiqpDualQP, solve_clarabel

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
KERNEL = pytest.mark.skipif(not lemke_kernel_available(),
                            reason="compiled CPU kernel unavailable (no C compiler, or FLIGHTSTACK_LEMKE_KERNEL=0)")


# every test runs on both CPU paths (the compiled kernel and the batched torch path): tests/conftest.py
pytestmark = pytest.mark.usefixtures("cpu_path")
F64_REL = 1e-6  # |f - f_ref| <= F64_REL * max(f_ref, 1)   (objective floor 1: bb has the unit entry 1 + zeta)
F32_REL = 1e-3  # float32, same metric (documented in dual_lcp.py)


def summary(sol) -> str:
    c = collections.Counter(LCPStatus(int(s)).name for s in sol.status.tolist())
    return f"lemke status {dict(c)}, n_fallback {sol.n_fallback}, pivots max {int(sol.pivots.max())}"


def piqp_objectives(batch: DualQPBatch) -> np.ndarray:
    ref = PiqpDualQP()
    K, bb, ka = (x.detach().double().cpu().numpy() for x in (batch.K, batch.bb, batch.kappa))
    out = np.empty(batch.B)
    for i in range(batch.B):
        _, out[i], ok = ref.solve(K[i], bb[i], ka[i])
        assert ok, f"piqp failed on problem {i}"
    return out


def kkt_check(batch: DualQPBatch, sol, tol: float) -> None:
    """Original QP: y >= 0, kappa^T y = 1, s = K(K^T y + bb) - nu kappa >= 0, s_k y_k = 0."""
    K, bb, ka = batch.K.double(), batch.bb.double(), batch.kappa.double()
    y, nu = sol.y.double(), sol.nu.double()
    r = torch.einsum("bnk,bn->bk", K, y) + bb
    s = torch.einsum("bnk,bk->bn", K, r) - nu[:, None] * ka
    sc = (K.abs().amax((1, 2)) ** 2 * (1 + y.abs().amax(1)) + K.abs().amax((1, 2)) * bb.abs().amax(1))
    ymax = y.abs().amax(1).clamp_min(1.0)
    checks = {
        "y>=0": (-y).amax(1) / ymax,
        "equality": ((ka * y).sum(1) - 1).abs(),
        "s>=0": (-s).amax(1) / sc,
        "s*y": (s * y).abs().amax(1) / (sc * ymax),
    }
    for name, v in checks.items():
        bad = v > tol
        assert not bool(bad.any()), f"KKT {name}: {int(bad.sum())}/{batch.B} violate, max {float(v.max()):.3g}; " \
                                    f"{summary(sol)}"


def test_build_layout_and_residuals():
    batch, sc = random_dual_batch(0, 2, 3, 4)
    N, M, T = 2, 3, 4
    assert batch.shape == (N, M, T) and batch.K.shape == (N * M * T, 13, 4) and batch.n == 13
    i, j, t = 1, 2, 3
    b = (i * M + j) * T + t
    K = batch.K[b].numpy()
    np.testing.assert_allclose(K[:6, 0], 0)
    np.testing.assert_allclose(K[:6, 1:], sc["A"][i])
    np.testing.assert_allclose(K[6:12, 0], sc["d"][j] - sc["C"][j] @ sc["rho"][t, i])
    np.testing.assert_allclose(K[6:12, 1:], sc["C"][j] @ sc["R"][t])
    np.testing.assert_allclose(K[12], [1, 0, 0, 0])
    np.testing.assert_allclose(batch.bb[b].numpy(), np.r_[1 + sc["zeta"][i, j, t], sc["xi"][i, j, t]])
    np.testing.assert_allclose(batch.kappa[b].numpy(), np.r_[sc["b"][i], np.zeros(7)])
    # K^T y + bb = (T + zeta, R + xi)
    g = torch.Generator().manual_seed(0)
    y = torch.rand(N, M, T, 13, generator=g, dtype=torch.float64)
    tt = {k: torch.as_tensor(v) for k, v in sc.items()}
    T_res, R_res = constraint_residuals(y[..., :6], y[..., 6:12], y[..., 12], tt["A"], tt["b"], tt["C"], tt["d"],
                                        tt["R"], tt["rho"])
    r = torch.einsum("bnk,bn->bk", batch.K, y.reshape(-1, 13)) + batch.bb
    torch.testing.assert_close(r[:, 0], (T_res + tt["zeta"]).reshape(-1))
    torch.testing.assert_close(r[:, 1:], (R_res + tt["xi"]).reshape(-1, 3))


def test_bad_inputs_raise_clear_errors():
    batch, sc = random_dual_batch(0, 2, 3, 4)
    tt = {k: torch.as_tensor(v) for k, v in sc.items()}
    with pytest.raises(ValueError, match="rho"):
        build_dual_qp(tt["A"], tt["b"], tt["C"], tt["d"], tt["R"], tt["rho"][:, :1], tt["zeta"], tt["xi"])
    with pytest.raises(ValueError, match="b"):
        build_dual_qp(tt["A"], -tt["b"], tt["C"], tt["d"], tt["R"], tt["rho"], tt["zeta"], tt["xi"])
    broken = DualQPBatch(batch.K[:, :12], batch.bb, batch.kappa, batch.nr, batch.no, batch.shape)
    with pytest.raises(ValueError, match="batch.K"):
        solve_dual_qps(broken)
    with pytest.raises(ValueError, match="warm_basis"):
        solve_dual_qps(batch, warm_basis=torch.zeros(3, 13, dtype=torch.int64))


def test_matches_piqp_on_10k_instances_with_kkt():
    """>= 10,000 instances (4 scenes of 5 x 32 x 17, half of the choices degenerate) vs piqp, float64."""
    worst, n_tot, n_fb, fails = 0.0, 0, 0, []
    for seed in range(4):
        batch, _ = random_dual_batch(100 + seed, 5, 32, 17, degenerate=0.5)
        sol = solve_dual_qps(batch)
        print(f"seed {100 + seed}: {summary(sol)}")
        assert bool((sol.status == 0).all()), summary(sol)
        f_ref = piqp_objectives(batch)
        rel = np.abs(sol.objective.numpy() - f_ref) / np.maximum(f_ref, 1.0)
        worst = max(worst, float(rel.max()))
        fails.append(int((rel > F64_REL).sum()))
        n_tot += batch.B
        n_fb += sol.n_fallback
        kkt_check(batch, sol, 1e-6)
    print(f"{n_tot} instances, worst rel objective error {worst:.2e}, fallbacks {n_fb}")
    assert n_tot >= 10_000
    assert sum(fails) == 0, f"{fails} problems off by more than {F64_REL}"
    assert n_fb <= 0.002 * n_tot


def test_matches_clarabel_on_degenerate_cases():
    """Fully degenerate scenes (axis-aligned, zero multipliers, touching/deep/far) vs clarabel."""
    for seed, zs in ((7, 0.0), (8, 1.0)):
        batch, _ = random_dual_batch(seed, 3, 8, 6, degenerate=1.0, zeta_scale=zs)
        sol = solve_dual_qps(batch)
        K, bb, ka = (x.numpy() for x in (batch.K, batch.bb, batch.kappa))
        for b in range(batch.B):
            _, fc, ok = solve_clarabel(K[b], bb[b], ka[b])
            assert ok
            f = float(sol.objective[b])
            assert abs(f - fc) <= F64_REL * max(fc, 1.0), (seed, b, f, fc, summary(sol))
        kkt_check(batch, sol, 1e-6)


def test_batched_equals_per_problem():
    batch, _ = random_dual_batch(11, 2, 4, 5)
    sol = solve_dual_qps(batch)
    for b in range(0, batch.B, 4):
        one = DualQPBatch(batch.K[b : b + 1], batch.bb[b : b + 1], batch.kappa[b : b + 1], batch.nr, batch.no,
                          (1, 1, 1))
        s1 = solve_dual_qps(one)
        torch.testing.assert_close(s1.objective[0], sol.objective[b], rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(s1.y[0], sol.y[b], rtol=1e-9, atol=1e-11)


def test_float32_within_documented_tolerance():
    b64, _ = random_dual_batch(12, 5, 32, 9)
    b32, _ = random_dual_batch(12, 5, 32, 9, dtype=torch.float32)
    s32 = solve_dual_qps(b32)
    print(f"float32: {summary(s32)}")
    assert s32.y.dtype == torch.float32
    f_ref = piqp_objectives(b64)
    f32 = b64.objective(s32.y.double()).numpy()
    rel = np.abs(f32 - f_ref) / np.maximum(f_ref, 1.0)
    assert float(rel.max()) <= F32_REL, (float(rel.max()), summary(s32))
    assert float((-s32.y).max()) <= 1e-3 * max(1.0, float(s32.y.abs().max()))
    assert s32.n_fallback <= 0.05 * b32.B, summary(s32)


def test_warm_start_same_solution_fewer_pivots():
    rng = np.random.default_rng(5)
    sc = random_scene(rng, 5, 16, 9, degenerate=0.5, zeta_scale=1.0)
    s0 = solve_dual_qps(scene_to_batch(sc))
    sc2 = dict(sc)
    for k in ("zeta", "xi", "rho"):
        sc2[k] = sc[k] + 1e-3 * rng.normal(size=sc[k].shape)
    b2 = scene_to_batch(sc2)
    cold = solve_dual_qps(b2)
    warm = solve_dual_qps(b2, warm_basis=s0.basis)
    print(f"cold {summary(cold)} pivots {int(cold.pivots.sum())}; warm {summary(warm)} pivots "
          f"{int(warm.pivots.sum())}")
    torch.testing.assert_close(warm.objective, cold.objective, rtol=1e-7, atol=1e-9)
    assert int(warm.pivots.sum()) < int(cold.pivots.sum()) // 10
    kkt_check(b2, warm, 1e-6)


def test_fallback_is_counted_and_logged(caplog):
    """Force every problem through the piqp path (pivot cap 1): counted, logged, still correct."""
    batch, _ = random_dual_batch(13, 1, 4, 3)
    with caplog.at_level("DEBUG", logger="flightstack.solvers.dual_lcp"):
        sol = solve_dual_qps(batch, max_pivots=1)
    n_unsolved = int((sol.status != 0).sum())
    assert n_unsolved > 0 and sol.n_fallback >= n_unsolved
    assert "re-solved by piqp" in caplog.text
    f_ref = piqp_objectives(batch)
    np.testing.assert_allclose(sol.objective.numpy(), f_ref, rtol=1e-6, atol=1e-8)
    nofb = solve_dual_qps(batch, max_pivots=1, fallback=False)
    assert nofb.n_fallback == 0 and not bool(nofb.fallback.any())


def test_nonfinite_problems_invalid_not_raised(caplog):
    batch, _ = random_dual_batch(15, 1, 2, 3)
    K = batch.K.clone()
    K[2, 7, 0] = float("nan")
    bad = DualQPBatch(K, batch.bb, batch.kappa, batch.nr, batch.no, batch.shape)
    with caplog.at_level("DEBUG", logger="flightstack.solvers.dual_lcp"):
        sol = solve_dual_qps(bad)
    assert int(sol.status[2]) == int(LCPStatus.INVALID) and bool(torch.isnan(sol.y[2]).all())
    assert "non-finite" in caplog.text
    ok = torch.arange(batch.B) != 2
    assert bool((sol.status[ok] == 0).all()) and bool(torch.isfinite(sol.y[ok]).all())
    ref = solve_dual_qps(batch)
    torch.testing.assert_close(sol.objective[ok], ref.objective[ok])


@CUDA
@pytest.mark.gpu
def test_cuda_matches_cpu():
    batch, _ = random_dual_batch(14, 5, 32, 17)
    cpu = solve_dual_qps(batch)
    gb = DualQPBatch(batch.K.cuda(), batch.bb.cuda(), batch.kappa.cuda(), batch.nr, batch.no, batch.shape)
    gpu = solve_dual_qps(gb)
    assert gpu.y.is_cuda
    torch.testing.assert_close(gpu.objective.cpu(), cpu.objective, rtol=1e-6, atol=1e-8)
    warm = solve_dual_qps(gb, warm_basis=gpu.basis)
    assert int(warm.pivots.sum()) <= int(gpu.pivots.sum()) // 10


def test_fallback_warnings_are_rate_limited(caplog):
    """A 10 Hz loop hitting the fallback every call logs one WARNING per period, the rest at DEBUG."""
    from flightstack.solvers import dual_lcp

    dual_lcp._last_warn.clear()
    dual_lcp._suppressed.clear()
    batch, _ = random_dual_batch(13, 1, 2, 2)
    with caplog.at_level("DEBUG", logger="flightstack.solvers.dual_lcp"):
        for _ in range(4):
            sol = solve_dual_qps(batch, max_pivots=1)
            assert sol.n_fallback > 0
    warnings = [r for r in caplog.records if r.levelname == "WARNING" and "re-solved by piqp" in r.message]
    debugs = [r for r in caplog.records if r.levelname == "DEBUG" and "re-solved by piqp" in r.getMessage()]
    assert len(warnings) == 1 and len(debugs) == 3


@KERNEL
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kernel_lcp_build_matches_torch(dtype):
    """The kernel's QP -> LCP conversion equals the torch one up to rounding (same eliminated index)."""
    batch, _ = random_dual_batch(21, 5, 8, 9, degenerate=0.5, dtype=dtype)
    a = dual_qp_to_lcp(batch, backend="torch")
    b = dual_qp_to_lcp(batch, backend="kernel")
    assert torch.equal(a.e, b.e) and torch.equal(a.u_idx, b.u_idx)
    rtol = 1e-13 if dtype == torch.float64 else 2e-6
    for name in ("M", "M0", "q", "eps", "row_scale"):
        x, y = getattr(a, name), getattr(b, name)
        assert y.dtype == dtype
        err = float((x - y).abs().max() / x.abs().max())
        assert err <= rtol, (name, err)
    assert bool(b.finite.all())
    K = batch.K.clone()
    K[3, 2, 1] = float("inf")
    bad = DualQPBatch(K, batch.bb, batch.kappa, batch.nr, batch.no, batch.shape)
    fin = dual_qp_to_lcp(bad, backend="kernel").finite
    assert fin.tolist() == [i != 3 for i in range(batch.B)]


@KERNEL
@pytest.mark.parametrize("no", [6, 10])
def test_kernel_solutions_match_torch_path(no):
    """solve_dual_qps on the kernel and on the torch path: the same statuses, objectives to 1e-12 (float64),
    cold, polished and warm from perturbed data, and the same fallback counts (n = 13 and 17)."""
    batch, scene = random_dual_batch(22, 5, 16, 9, degenerate=0.5, no=no)
    rng = np.random.default_rng(5)
    sc2 = dict(scene)
    for k in ("zeta", "xi", "rho"):
        sc2[k] = scene[k] + 1e-2 * rng.normal(size=scene[k].shape)
    b2 = scene_to_batch(sc2)
    for polish in (False, True):
        a = solve_dual_qps(batch, polish=polish, backend="torch")
        k = solve_dual_qps(batch, polish=polish, backend="kernel")
        assert torch.equal(a.status, k.status) and a.n_fallback == k.n_fallback, (summary(a), summary(k))
        rel = (a.objective - k.objective).abs() / a.objective.abs().clamp_min(1.0)
        assert float(rel.max()) <= 1e-12, float(rel.max())
        torch.testing.assert_close(k.nu, a.nu, rtol=1e-6, atol=1e-8)
        kkt_check(batch, k, 1e-6)
        aw = solve_dual_qps(b2, polish=polish, warm_basis=a.basis, backend="torch")
        kw = solve_dual_qps(b2, polish=polish, warm_basis=k.basis, backend="kernel")
        rel = (aw.objective - kw.objective).abs() / aw.objective.abs().clamp_min(1.0)
        assert float(rel.max()) <= 1e-12, float(rel.max())
        assert int(kw.pivots.sum()) < int(k.pivots.sum()) // 5
        kkt_check(b2, kw, 1e-6)
    with pytest.raises(ValueError, match="backend"):
        solve_dual_qps(batch, backend="gpu")


@KERNEL
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kernel_certificate_matches_torch(dtype):
    """The kernel's certificate (float64 arithmetic) accepts and rejects exactly what the torch one does, on
    solutions and on damaged ones (negative entries, wrong scale, wrong support)."""
    batch, _ = random_dual_batch(23, 3, 8, 9, degenerate=0.5, dtype=dtype)
    sol = solve_dual_qps(batch, backend="kernel", polish=False)
    lcp = dual_qp_to_lcp(batch, backend="kernel")
    B, n = sol.y.shape
    g = torch.Generator().manual_seed(0)
    tol = 1e-6 if dtype == torch.float64 else 1e-3
    ymax = sol.y.abs().amax(1, keepdim=True).clamp_min(1.0)
    ys = [sol.y, sol.y * 1.01, sol.y - 10 * tol * ymax * (torch.rand(B, n, generator=g, dtype=dtype) < 0.2),
          sol.y + 100 * tol * ymax * torch.rand(B, n, generator=g, dtype=dtype)]
    lib = lcp_mod._load_kernel()
    n_ok = []
    for y in ys:
        ys_ = y * lcp.row_scale
        z = torch.zeros(B, n, dtype=dtype)
        w = torch.zeros(B, n, dtype=dtype)
        z[:, : n - 1] = ys_.gather(1, lcp.u_idx)
        w[:, n - 1] = ys_.gather(1, lcp.e[:, None])[:, 0]
        status = torch.zeros(B, dtype=torch.int64)
        yk, ok, (obj, nu) = dual_lcp._kernel_post(lib, batch, lcp, z, w, status, tol)
        yr = dual_lcp._recover_y(lcp, z, w)
        torch.testing.assert_close(yk, yr, rtol=0, atol=0)
        b64 = DualQPBatch(batch.K.double(), batch.bb.double(), batch.kappa.double(), batch.nr, batch.no,
                          batch.shape, batch.eta)
        ref, (r, _, nu_ref) = dual_lcp._certificate_ok(b64, yr.double(), tol, return_parts=True)
        assert torch.equal(ok, ref), (int(ok.sum()), int(ref.sum()))
        torch.testing.assert_close(obj.double(), 0.5 * (r * r).sum(1), rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(nu.double(), nu_ref, rtol=1e-5, atol=1e-7)
        n_ok.append(int(ok.sum()))
    print("certified per case", n_ok, "of", B)
    assert n_ok[0] >= 0.99 * B and n_ok[1] == 0 and n_ok[2] < 0.5 * B and n_ok[3] < 0.5 * B, n_ok


@KERNEL
def test_kernel_partial_fallback_and_nonfinite_rows():
    """Some problems fall back to piqp (pivot cap), one has NaN data: the kernel path recomputes objective and nu on
    exactly those rows and agrees with the torch path everywhere (NaN where the data is NaN)."""
    batch, _ = random_dual_batch(24, 2, 4, 5)
    K = batch.K.clone()
    K[5, 3, 2] = float("nan")
    bad = DualQPBatch(K, batch.bb, batch.kappa, batch.nr, batch.no, batch.shape)
    a = solve_dual_qps(bad, max_pivots=8, backend="torch")
    k = solve_dual_qps(bad, max_pivots=8, backend="kernel")
    assert 0 < k.n_fallback < batch.B - 1 and k.n_fallback == a.n_fallback, (summary(a), summary(k))
    assert torch.equal(a.fallback, k.fallback) and torch.equal(a.status, k.status)
    ok = torch.arange(batch.B) != 5
    torch.testing.assert_close(k.objective[ok], a.objective[ok], rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(k.nu[ok], a.nu[ok], rtol=1e-6, atol=1e-8)
    assert bool(torch.isnan(k.objective[5])) and bool(torch.isnan(k.y[5]).all())
    f_ref = piqp_objectives(DualQPBatch(batch.K[ok], batch.bb[ok], batch.kappa[ok], batch.nr, batch.no,
                                        (1, 1, int(ok.sum()))))
    np.testing.assert_allclose(k.objective[ok].numpy(), f_ref, rtol=1e-6, atol=1e-8)

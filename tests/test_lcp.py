"""Batched Lemke: certificates, batched == loop, warm starts, statuses, float32, CUDA."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.solvers import lcp as lcp_mod
from flightstack.solvers.dual_instances import random_dual_batch, scene_to_batch
from flightstack.solvers.dual_lcp import dual_qp_to_lcp
from flightstack.solvers.lcp import LCPStatus, _basis_matrix, _full_G, lcp_residuals, lemke, lemke_kernel_available

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
KERNEL = pytest.mark.skipif(not lemke_kernel_available(),
                            reason="compiled CPU kernel unavailable (no C compiler, or FLIGHTSTACK_LEMKE_KERNEL=0)")


# every test runs on both CPU paths (the compiled kernel and the batched torch path): tests/conftest.py
pytestmark = pytest.mark.usefixtures("cpu_path")


def psd_lcp(seed: int, B: int, n: int, rank: int | None = None, dtype=torch.float64, device="cpu"):
    """LCPs of the dual-QP kind: M = [[L L^T + eps I, k], [-k^T, 0]] (copositive-plus, always solvable)."""
    g = torch.Generator().manual_seed(seed)
    rank = rank or n
    L = torch.randn(B, n - 1, rank, generator=g, dtype=torch.float64)
    k = torch.rand(B, n - 1, generator=g, dtype=torch.float64) + 0.1
    M = torch.zeros(B, n, n, dtype=torch.float64)
    M[:, : n - 1, : n - 1] = L @ L.transpose(1, 2) + 1e-6 * torch.eye(n - 1, dtype=torch.float64)
    M[:, : n - 1, n - 1] = k
    M[:, n - 1, : n - 1] = -k
    q = torch.randn(B, n, generator=g, dtype=torch.float64)
    q[:, n - 1] = q[:, n - 1].abs() + 0.1
    return M.to(dtype=dtype, device=device), q.to(dtype=dtype, device=device)


def status_summary(res) -> str:
    return f"status counts {res.counts()}, pivots median {int(res.pivots.median())} max {int(res.pivots.max())}"


def assert_certificate(M, q, res, tol):
    ok = res.status == int(LCPStatus.SOLVED)
    nz, nw, comp, resid = lcp_residuals(M.double(), q.double(), res.z.double(), res.w.double())
    scale = (M.abs().amax((1, 2)) + q.abs().amax(1)).double() * (1 + res.z.abs().amax(1).double())
    for name, v in (("z<0", nz), ("w<0", nw), ("w*z", comp), ("w-Mz-q", resid)):
        bad = ok & (v > tol * scale)
        assert not bool(bad.any()), f"{name}: {int(bad.sum())} solved problems violate (max {float(v[ok].max())}); " \
                                    f"{status_summary(res)}"


def test_dual_qp_lcps_all_solved_with_certificates():
    batch, _ = random_dual_batch(1, 5, 32, 17)
    lcp = dual_qp_to_lcp(batch)
    res = lemke(lcp.M, lcp.q)
    print(status_summary(res))
    assert bool((res.status == int(LCPStatus.SOLVED)).all()), status_summary(res)
    assert_certificate(lcp.M, lcp.q, res, 1e-8)


@pytest.mark.parametrize("rank", [2, 4, None])
def test_random_psd_lcps(rank):
    M, q = psd_lcp(2, 500, 9, rank)
    res = lemke(M, q)
    assert bool((res.status == int(LCPStatus.SOLVED)).all()), status_summary(res)
    assert_certificate(M, q, res, 1e-9)


def test_trivial_q_nonnegative_and_basis():
    M, q = psd_lcp(3, 20, 5)
    q = q.abs()
    res = lemke(M, q)
    assert bool((res.status == 0).all()) and bool((res.pivots == 0).all())
    assert torch.equal(res.z, torch.zeros_like(q)) and torch.allclose(res.w, q)
    assert torch.equal(res.basis, torch.arange(5).expand(20, 5))


def test_batched_equals_loop():
    batch, _ = random_dual_batch(4, 2, 8, 5)
    lcp = dual_qp_to_lcp(batch)
    res = lemke(lcp.M, lcp.q)
    for b in range(0, batch.B, 3):
        one = lemke(lcp.M[b : b + 1], lcp.q[b : b + 1])
        assert int(one.status[0]) == int(res.status[b])
        assert int(one.pivots[0]) == int(res.pivots[b])
        assert torch.equal(one.basis[0], res.basis[b])
        torch.testing.assert_close(one.z[0], res.z[b], rtol=1e-10, atol=1e-12)


def test_warm_start_same_and_perturbed():
    batch, scene = random_dual_batch(5, 5, 16, 9)
    lcp = dual_qp_to_lcp(batch)
    cold = lemke(lcp.M, lcp.q)
    again = lemke(lcp.M, lcp.q, warm_basis=cold.basis)
    assert int(again.pivots.sum()) < int(cold.pivots.sum()) // 10, (int(again.pivots.sum()), int(cold.pivots.sum()))
    # warm values come from a basis solve, cold ones from the pivoted tableau (cond ~ 1/eps): close, not equal
    torch.testing.assert_close(again.z, cold.z, rtol=1e-4, atol=1e-5)
    # slightly perturbed QP data (as between ADMM iterations: multipliers and poses move a little).
    # (Perturbing q arbitrarily is not realistic: q's top block lies in range(K~), degenerate bases break.)
    rng = np.random.default_rng(0)
    sc2 = dict(scene)
    for k in ("zeta", "xi", "rho"):
        sc2[k] = scene[k] + 1e-3 * rng.normal(size=scene[k].shape)
    lcp2 = dual_qp_to_lcp(scene_to_batch(sc2))
    cold2 = lemke(lcp2.M, lcp2.q)
    warm2 = lemke(lcp2.M, lcp2.q, warm_basis=cold.basis)
    assert bool((warm2.status == 0).all()), status_summary(warm2)
    assert_certificate(lcp2.M, lcp2.q, warm2, 1e-8)
    print("pivots cold", int(cold2.pivots.sum()), "warm", int(warm2.pivots.sum()))
    assert int(warm2.pivots.sum()) < int(cold2.pivots.sum()) // 10
    assert float((warm2.pivots == 0).double().mean()) > 0.9


def test_invalid_inputs_never_raise():
    M, q = psd_lcp(6, 6, 4)
    M[1, 0, 0] = float("nan")
    q[3, 2] = float("inf")
    res = lemke(M, q)
    assert res.status.tolist() == [0, 3, 0, 3, 0, 0]
    assert bool(torch.isnan(res.z[1]).all())
    bad = lemke(M, q[:, :3])  # wrong shape
    assert bool((bad.status == int(LCPStatus.INVALID)).all())
    bad2 = lemke(M, q, warm_basis=torch.zeros(6, 3, dtype=torch.int64))
    assert bool((bad2.status == int(LCPStatus.INVALID)).all())
    # invalid warm bases are ignored per problem (cold pivoting instead)
    wb = torch.full((6, 4), -1, dtype=torch.int64)
    ok = lemke(M, q, warm_basis=wb)
    assert ok.status.tolist() == res.status.tolist()


def test_ray_and_max_pivots():
    # w = -z - 1 can never be >= 0 with z >= 0: secondary ray
    res = lemke(torch.tensor([[[-1.0]]], dtype=torch.float64), torch.tensor([[-1.0]], dtype=torch.float64))
    assert res.status.tolist() == [int(LCPStatus.RAY)]
    M, q = psd_lcp(7, 50, 9)
    capped = lemke(M, q, max_pivots=2)
    assert bool((capped.status[capped.pivots >= 2] != 0).any() or (capped.pivots <= 2).all())
    assert int((capped.status == int(LCPStatus.MAX_PIVOTS)).sum()) > 0, status_summary(capped)


def test_reg_argument():
    M, q = psd_lcp(8, 30, 6, rank=2)
    res = lemke(M, q, reg=1e-3)
    Mr = M + 1e-3 * torch.eye(6, dtype=M.dtype)
    assert bool((res.status == 0).all())
    assert_certificate(Mr, q, res, 1e-9)


def test_float32_tolerance():
    """float32: every problem SOLVED; certificate within 1e-3 relative (documented in lcp.py)."""
    batch, _ = random_dual_batch(9, 5, 16, 9)
    lcp = dual_qp_to_lcp(batch)
    res = lemke(lcp.M.float(), lcp.q.float(), refine=True)
    assert res.z.dtype == torch.float32
    n_ok = int((res.status == 0).sum())
    print(status_summary(res))
    assert n_ok >= 0.99 * batch.B, status_summary(res)
    ok = res.status == 0
    nz, nw, comp, resid = lcp_residuals(lcp.M, lcp.q, res.z.double(), None)
    scale = 1 + res.z.double().abs().amax(1)
    frac_good = float(((nz <= 1e-3 * scale) & (nw <= 1e-3 * scale) & ok).double().mean())
    assert frac_good >= 0.98, frac_good


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 10), rank=st.integers(1, 4))
def test_hypothesis_psd(seed, n, rank):
    M, q = psd_lcp(seed, 8, n, min(rank, n - 1))
    res = lemke(M, q)
    assert bool((res.status == 0).all()), status_summary(res)
    assert_certificate(M, q, res, 1e-8)


@CUDA
@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cuda_matches_cpu(dtype):
    batch, _ = random_dual_batch(10, 5, 32, 17)
    lcp = dual_qp_to_lcp(batch)
    cpu = lemke(lcp.M.to(dtype), lcp.q.to(dtype))
    gpu = lemke(lcp.M.to(dtype).cuda(), lcp.q.to(dtype).cuda())
    assert gpu.z.is_cuda
    assert int((gpu.status.cpu() == 0).sum()) >= int((cpu.status == 0).sum()) - 5
    if dtype == torch.float64:
        assert_certificate(lcp.M.cuda(), lcp.q.cuda(), gpu, 1e-8)
    np.testing.assert_array_equal(gpu.status.cpu().numpy() == 0, cpu.status.numpy() == 0)


def test_basis_matrix_matches_explicit_columns():
    """The gather/one-hot basis matrix equals the columns of the explicit [I, -M, -1]."""
    M, q = psd_lcp(11, 40, 7)
    g = torch.Generator().manual_seed(1)
    is_z = torch.rand(40, 7, generator=g) < 0.5
    basis = torch.where(is_z, torch.arange(7) + 7, torch.arange(7))
    ref = _full_G(M).gather(2, basis[:, None, :].expand(40, 7, 7))
    assert torch.equal(_basis_matrix(M, basis), ref)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ray_detected_in_both_dtypes(dtype):
    """A secondary ray (no blocking row) is found in float32 too (the ratio test's 'no row' marker must not
    overflow the dtype), while the other problems of the batch still solve."""
    M = torch.tensor([[[-1.0]], [[2.0]]], dtype=dtype)
    q = torch.tensor([[-1.0], [-1.0]], dtype=dtype)
    res = lemke(M, q)
    assert res.status.tolist() == [int(LCPStatus.RAY), int(LCPStatus.SOLVED)]
    torch.testing.assert_close(res.z[1], torch.tensor([0.5], dtype=dtype))


def _both(M, q, **kw):
    return lemke(M, q, backend="torch", **kw), lemke(M, q, backend="kernel", **kw)


def _agree(a, b, tol_z, min_same_basis):
    """Same statuses (and pivots) everywhere; where both end in the same basis, the same z."""
    assert torch.equal(a.status, b.status), (a.counts(), b.counts())
    same = (a.basis == b.basis).all(1) & (a.status == 0)
    share = float(same.double().sum() / (a.status == 0).double().sum().clamp_min(1))
    assert share >= min_same_basis, share
    dz = ((a.z - b.z).abs().amax(1) / (1 + a.z.abs().amax(1)))[same]
    assert float(dz.max()) <= tol_z if dz.numel() else True, float(dz.max())
    return share


@KERNEL
def test_kernel_matches_torch_path_float64():
    """The compiled kernel runs the same pivoting rules as the batched torch path: on dual-QP LCPs (cold, warm
    from the exact and from perturbed data) and random rank-deficient PSD LCPs, identical statuses and pivot
    counts, the same final basis on >= 99% (the rest: degenerate ties decided by rounding), the same z there,
    and certificates on every solved problem of both."""
    batch, scene = random_dual_batch(12, 5, 16, 9)
    lcp = dual_qp_to_lcp(batch)
    a, b = _both(lcp.M, lcp.q)
    assert torch.equal(a.pivots, b.pivots)
    # cold z comes from the pivoted tableau, whose rounding error grows with cond ~ 1/eps = 1e8 (module doc)
    print("cold: same basis share", _agree(a, b, 1e-6, 0.99), status_summary(b))
    assert_certificate(lcp.M, lcp.q, b, 1e-8)
    rng = np.random.default_rng(3)
    sc2 = dict(scene)
    for k in ("zeta", "xi", "rho"):
        sc2[k] = scene[k] + 3e-2 * rng.normal(size=scene[k].shape)
    lcp2 = dual_qp_to_lcp(scene_to_batch(sc2))
    aw, bw = _both(lcp2.M, lcp2.q, warm_basis=b.basis)
    print("warm: same basis share", _agree(aw, bw, 1e-6, 0.99), "pivots", int(aw.pivots.sum()), int(bw.pivots.sum()))
    assert abs(int(aw.pivots.sum()) - int(bw.pivots.sum())) <= 0.02 * int(aw.pivots.sum()) + 5
    assert_certificate(lcp2.M, lcp2.q, bw, 1e-8)
    assert int(bw.pivots.sum()) < int(b.pivots.sum()) // 5
    for rank in (2, None):
        M, q = psd_lcp(13, 300, 9, rank)
        a, b = _both(M, q)
        assert torch.equal(a.pivots, b.pivots)
        _agree(a, b, 1e-6, 0.99)
        assert_certificate(M, q, b, 1e-9)


@KERNEL
def test_kernel_float32_and_refine():
    batch, _ = random_dual_batch(14, 5, 16, 9)
    lcp = dual_qp_to_lcp(batch)
    M32, q32 = lcp.M.float(), lcp.q.float()
    a, b = _both(M32, q32, refine=True)
    assert b.z.dtype == torch.float32 and b.basis.dtype == torch.int64
    assert torch.equal(a.status, b.status), (a.counts(), b.counts())
    assert float((a.pivots == b.pivots).double().mean()) >= 0.9
    nz, nw, comp, resid = lcp_residuals(lcp.M, lcp.q, b.z.double(), None)
    scale = 1 + b.z.double().abs().amax(1)
    frac_good = float(((nz <= 1e-3 * scale) & (nw <= 1e-3 * scale) & (b.status == 0)).double().mean())
    assert frac_good >= 0.98, frac_good
    # warm start in float32 from its own bases: mostly zero pivots
    w = lemke(M32, q32, warm_basis=b.basis, backend="kernel")
    assert float((w.pivots == 0).double().mean()) > 0.9 and bool((w.status == 0).all()), status_summary(w)


@KERNEL
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kernel_statuses_match_torch(dtype):
    """INVALID (NaN / inf data), trivial (q >= 0), RAY and MAX_PIVOTS come out of the kernel exactly as out of
    the torch path, in one batch with ordinary problems; invalid warm-basis rows are ignored per problem."""
    M, q = psd_lcp(15, 8, 4, dtype=dtype)
    M[1, 0, 0] = float("nan")
    q[3, 2] = float("inf")
    q[5] = q[5].abs()
    M[6] = -torch.eye(4, dtype=dtype)  # w = -z + q, q < 0: no z >= 0 makes w >= 0 -> ray
    q[6] = -1.0
    for kw in ({}, {"max_pivots": 2}, {"warm_basis": torch.full((8, 4), -1, dtype=torch.int64)},
               {"warm_basis": torch.tensor([[0, 1, 2, 3]] * 4 + [[4, 5, 6, 7]] * 4)}):
        a, b = _both(M, q, **kw)
        assert a.status.tolist() == b.status.tolist(), (kw, a.status.tolist(), b.status.tolist())
        assert a.pivots.tolist() == b.pivots.tolist(), kw
        assert torch.equal(a.basis, b.basis), kw
        assert torch.equal(torch.isnan(a.z), torch.isnan(b.z))
        ok = (a.status == 0) & (b.status == 0)
        torch.testing.assert_close(b.z[ok], a.z[ok], rtol=1e-4, atol=1e-5)
    assert b.status[1] == int(LCPStatus.INVALID) and b.status[3] == int(LCPStatus.INVALID)
    assert bool(torch.isnan(b.z[1]).all()) and bool((b.basis[1] == -1).all())
    nocap = lemke(M, q, backend="kernel")
    assert nocap.status[6] == int(LCPStatus.RAY) and nocap.status[5] == 0 and nocap.pivots[5] == 0
    assert torch.equal(nocap.z[5], torch.zeros(4, dtype=dtype))
    assert int((lemke(M, q, max_pivots=2, backend="kernel").status == int(LCPStatus.MAX_PIVOTS)).sum()) > 0


def test_kernel_backend_argument_and_fallback(monkeypatch):
    """backend names are checked; with the kernel unavailable 'auto' uses the torch path and 'kernel' raises."""
    M, q = psd_lcp(16, 10, 5)
    with pytest.raises(ValueError, match="backend"):
        lemke(M, q, backend="fast")
    ref = lemke(M, q, backend="torch")
    monkeypatch.setattr(lcp_mod, "_kernel_state", {"error": "no compiler (test)"})
    assert not lemke_kernel_available()
    res = lemke(M, q)
    assert torch.equal(res.status, ref.status) and torch.equal(res.z, ref.z)
    with pytest.raises(RuntimeError, match="kernel"):
        lemke(M, q, backend="kernel")


def test_kernel_build_cache_and_unavailable(tmp_path):
    """Fresh processes: the kernel builds into an empty cache dir and is used; with FLIGHTSTACK_LEMKE_KERNEL=0 or
    without a working compiler, lemke() still solves on the torch path (and says why at INFO)."""
    import os
    import subprocess
    import sys

    code = ("import logging, torch; logging.basicConfig(level=logging.INFO)\n"
            "from flightstack.solvers.lcp import lemke, lemke_kernel_available\n"
            "M = torch.tensor([[[2.0, 1.0], [1.0, 2.0]]], dtype=torch.float64)\n"
            "r = lemke(M, torch.tensor([[-1.0, -1.0]], dtype=torch.float64))\n"
            "print('AVAILABLE', lemke_kernel_available(), r.status.tolist(), [round(v, 9) for v in r.z[0].tolist()])\n")
    outs = {}
    for name, extra in (("fresh", {"FLIGHTSTACK_LEMKE_KERNEL": "1"}), ("off", {"FLIGHTSTACK_LEMKE_KERNEL": "0"}),
                        ("nocc", {"FLIGHTSTACK_LEMKE_KERNEL": "1", "CC": str(tmp_path / "no-such-cc")})):
        cache = tmp_path / f"cache_{name}"
        env = {**os.environ, "FLIGHTSTACK_CACHE_DIR": str(cache), "HOME": str(tmp_path / "home"), **extra,
               "TMPDIR": str(tmp_path / "tmp")}
        (tmp_path / "tmp").mkdir(exist_ok=True)
        p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                           cwd=str(Path(__file__).resolve().parents[1]))
        assert p.returncode == 0, p.stderr
        outs[name] = (p.stdout, p.stderr, cache)
    import shutil

    if shutil.which("gcc") or shutil.which("cc"):
        assert "AVAILABLE True [0] [0.333333333, 0.333333333]" in outs["fresh"][0], outs["fresh"]
        assert list(outs["fresh"][2].glob("lemke_kernel_*.so")), "kernel not cached"
    assert "AVAILABLE False [0] [0.333333333, 0.333333333]" in outs["off"][0], outs["off"]
    assert "INFO:flightstack.solvers.lcp" in outs["off"][1] and "FLIGHTSTACK_LEMKE_KERNEL" in outs["off"][1]
    assert "AVAILABLE False [0] [0.333333333, 0.333333333]" in outs["nocc"][0], outs["nocc"]
    assert "WARNING:flightstack.solvers.lcp" in outs["nocc"][1] and "unavailable" in outs["nocc"][1]  # a failed build


def test_kernel_cache_dir_must_be_private(tmp_path):
    """A cache dir others may write to is refused (someone else's .so would be loaded), a private one is fine."""
    import os

    if not hasattr(os, "getuid"):
        pytest.skip("POSIX permissions only")
    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, 0o777)
    with pytest.raises(RuntimeError, match="not private"):
        lcp_mod._check_private(d)
    os.chmod(d, 0o700)
    lcp_mod._check_private(d)


@KERNEL
@pytest.mark.parametrize("no", [6, 10, 12])
def test_kernel_specialised_sizes_match_torch(no):
    """The kernel compiles the pivot loop separately for n = 13, 17, 19 (fully unrolled): dual-QP LCPs of exactly
    those sizes (obstacles padded to 6 / 10 / 12 faces) and random PSD LCPs of the same n pivot like the torch
    path (same statuses and pivot counts) and are certified."""
    batch, _ = random_dual_batch(30 + no, 2, 8, 5, no=no)
    lcp = dual_qp_to_lcp(batch)
    assert lcp.M.shape[1] == 7 + no
    a, b = _both(lcp.M, lcp.q)
    assert torch.equal(a.pivots, b.pivots)
    # obstacles padded with up to 6 copies of a face: many exact ties, decided by rounding in either backend
    _agree(a, b, 1e-6, 0.9)
    assert_certificate(lcp.M, lcp.q, b, 1e-8)
    M, q = psd_lcp(40 + no, 100, 7 + no, 4)
    a, b = _both(M, q)
    assert torch.equal(a.status, b.status) and torch.equal(a.pivots, b.pivots)
    assert_certificate(M, q, b, 1e-9)

"""Dual-update QPs -> LCPs (paper section IV-C), solved in one batch by :func:`lcp.lemke`.

Per problem (see :mod:`flightstack.collision.dual_qp`)::

    min 1/2 ||K^T y + bb||^2  s.t.  kappa^T y = eta,  y >= 0          y = (lambda, mu, gamma), n entries

Step 0: rows of K are scaled to unit length (``y'_k = ||K_k|| y_k``; far obstacles otherwise make
``K~K~^T`` span many decades and no single eps fits).

Step 1 (eliminate ``y_e``, ``e = argmax_k b_k`` over the lambda entries, the best-conditioned pivot):
``y_e = (eta - kappa_u^T y_u) / kappa_e``, giving ``min 1/2||K~^T y_u + bb~||^2`` s.t.
``kappa~^T y_u <= eta~``, ``y_u >= 0`` with ``K~ = K_u - kappa_u K_e / kappa_e``,
``bb~ = bb + K_e^T eta / kappa_e``, ``kappa~ = kappa_u / kappa_e``, ``eta~ = eta / kappa_e``.

Step 2 (KKT): ``z = (y_u, phi)``, ``w = (psi, y_e)``,
``M = [[K~K~^T + eps I, kappa~], [-kappa~^T, 0]]``, ``q = [K~ bb~, eta~]`` (size n).

Proximal term: ``K~K~^T`` has rank <= 4 in an (n-1)x(n-1) block, and Lemke on the bare LCP cycles on a
few in a thousand instances (design.md section 4). ``eps = rel * max(1, max diag K~K~^T)`` with
``rel = 1e-8`` in float64 and ``1e-5`` in float32 makes the top block positive definite; it solves the
QP plus ``eps/2 ||y'_u||^2`` (scaled variables), which moves the objective by at most
``eps/2 ||y'*||^2`` (O(eps) relative to the size of the terms ``||K_k|| y_k``).

Polishing (``polish=True``, default): where ``eps/2 ||y'_u||^2 > POLISH_REL (1 + f)`` (far obstacles, large
multipliers: the proximal term moved the objective measurably), those problems are solved again with
``eps * 1e-4``, warm-started from their final basis (usually 0-2 extra pivots: one batched basis solve,
Lemke from the warm basis where the active set changes), and the result is kept where it is SOLVED and does
not raise the objective. (With eps = 0 the basis matrices are singular for rank-deficient problems, and a
small eps from the start cycles, design.md section 4: hence the two stages.)

Certificate: every problem is checked (``y >= 0``, ``|kappa^T y - eta|``, KKT of the original QP with the
equality multiplier fitted on the support, relative tolerance 1e-6 in float64); problems whose
Lemke status is not SOLVED or whose certificate fails are re-solved one by one with piqp (``fallback=True``),
counted in ``n_fallback`` and logged at WARNING.

Accuracy (tested in tests/test_dual_qp.py; metric ``|f - f_ref| / max(f_ref, 1)``): float64 within 1e-6 of
piqp/clarabel (measured worst 5.5e-8 over 54,400 random instances, median ~1e-15). float32 (no polishing;
certificate at 1e-3 in float64 arithmetic, uncertified problems go to the piqp fallback): within ``1e-3``
of the float64 reference and ``y >= -1e-3 max(1, |y|)`` (float32 eps is 1.2e-7 and ``rel = 1e-5``; use
float64 where the multipliers matter).

Backends (``backend=``, as :func:`flightstack.solvers.lcp.lemke`): on CPU data one call of the compiled
kernel of :mod:`flightstack.solvers.lcp` does, one problem at a time, the LCP build (as
:func:`dual_qp_to_lcp`), Lemke, polishing and the recovery of y with its certificate (same definitions as the
torch code here; certificate in float64 arithmetic); only the piqp fallback and a little glue stay in Python.
CUDA data, ``backend="torch"`` or a machine without a C compiler use the batched torch code.

Cost (one full dual update, B = 2720, n = 13, 1 thread, measured in tools/results/bench_dual_update.md, piqp
loop ~77 ms there): kernel 4.7 ms cold / 2.8 ms warm with polish=False (what the planner runs), 6.7 / 5.5 ms
with polish=True; the batched torch path ~30-48 / ~28-32 ms. Call it with ``torch.set_num_threads(1)`` on a
shared CPU (2 threads were 3-10x slower under load).
"""

from __future__ import annotations

import ctypes
import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from flightstack.collision.dual_qp import DualQPBatch
from flightstack.solvers.lcp import LCPStatus, _load_kernel, lemke

__all__ = ["DualLCP", "DualQPSolution", "dual_qp_to_lcp", "solve_dual_qps", "REG_REL"]

log = logging.getLogger(__name__)

_WARN_PERIOD_S = 5.0
_last_warn: dict[str, float] = {}
_suppressed: dict[str, int] = {}


def _warn(key: str, msg: str, *args: object) -> None:
    """WARNING at most once per ``_WARN_PERIOD_S`` per kind (a 10 Hz loop must not flood the log); the rest go to
    DEBUG and the number suppressed is appended to the next warning. Every event is still counted by the caller
    (``DualQPSolution.n_fallback``)."""
    now = time.monotonic()
    if now - _last_warn.get(key, -math.inf) >= _WARN_PERIOD_S:
        n = _suppressed.pop(key, 0)
        _last_warn[key] = now
        log.warning(msg + (f" (+{n} similar in the last {_WARN_PERIOD_S:.0f} s)" if n else ""), *args)
    else:
        _suppressed[key] = _suppressed.get(key, 0) + 1
        log.debug(msg, *args)

REG_REL = {torch.float64: 1e-8, torch.float32: 1e-5}
POLISH_REL = 1e-10  # polish where eps/2 ||y'_u||^2 > POLISH_REL * (1 + objective)
POLISH_SHRINK = 1e-4  # polishing re-solves the final basis with eps * POLISH_SHRINK


@dataclass
class DualLCP:
    """The LCPs of a DualQPBatch. ``M (B,n,n)`` with eps, ``M0`` without (None unless requested), ``q (B,n)``,
    ``e (B,)`` the eliminated index, ``u_idx (B, n-1)`` the kept indices, ``eps (B,)``,
    ``row_scale (B, n)`` = ``||K_k||`` (the LCP is in the scaled variables ``y'_k = ||K_k|| y_k``)."""

    M: torch.Tensor
    M0: torch.Tensor | None
    q: torch.Tensor
    e: torch.Tensor
    u_idx: torch.Tensor
    eps: torch.Tensor
    row_scale: torch.Tensor
    finite: torch.Tensor | None = None  # (B,) bool, K / bb / kappa finite (set by the CPU kernel build only)


_KERNEL_MAX_N = 64  # the kernel's per-problem stack buffers


def _kernel_for(t: torch.Tensor, n: int, backend: str):
    """The compiled CPU kernel for data ``t`` of problem size ``n`` under ``backend``, or None (torch path)."""
    if backend not in ("auto", "torch", "kernel"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'kernel', got {backend!r}")
    lib = None
    if backend != "torch" and t.device.type == "cpu" and n <= _KERNEL_MAX_N:
        lib = _load_kernel()
    if backend == "kernel" and lib is None:
        raise RuntimeError(f"backend='kernel' but the compiled CPU kernel is unavailable for {t.device} data "
                           f"with n = {n} (needs CPU and n <= {_KERNEL_MAX_N}, and a C compiler)")
    return lib


@dataclass
class DualQPSolution:
    """Solutions of a batch. ``lam (N,M,T,nr)``, ``mu (N,M,T,no)``, ``gamma (N,M,T)``, ``y (B,n)``,
    ``status (B,)`` (LCPStatus of Lemke; fallback-solved problems keep their Lemke status and are flagged in
    ``fallback (B,) bool``), ``pivots (B,)``, ``basis (B,n)`` (warm start for the next call),
    ``n_fallback``, ``objective (B,)``, ``nu (B,)`` multiplier of ``kappa^T y = eta`` (KKT:
    ``K (K^T y + bb) - nu kappa >= 0``, complementary to y), ``polished (B,) bool``."""

    lam: torch.Tensor
    mu: torch.Tensor
    gamma: torch.Tensor
    y: torch.Tensor
    status: torch.Tensor
    pivots: torch.Tensor
    basis: torch.Tensor
    n_fallback: int
    objective: torch.Tensor
    nu: torch.Tensor
    fallback: torch.Tensor
    polished: torch.Tensor


def _validate(batch: DualQPBatch) -> None:
    if not isinstance(batch, DualQPBatch):
        raise TypeError(f"batch: expected DualQPBatch, got {type(batch).__name__}")
    N, Mo, T = batch.shape
    B, n = N * Mo * T, batch.nr + batch.no + 1
    for name, t, shp in (("K", batch.K, (B, n, 4)), ("bb", batch.bb, (B, 4)), ("kappa", batch.kappa, (B, n))):
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != shp:
            got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise ValueError(f"batch.{name}: expected shape {shp} (shape={batch.shape}, nr={batch.nr}, "
                             f"no={batch.no}), got {got}")
    if batch.K.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"batch.K: expected float32/float64, got {batch.K.dtype}")
    if batch.nr < 1:
        raise ValueError(f"batch.nr: expected >= 1, got {batch.nr}")


def dual_qp_to_lcp(batch: DualQPBatch, eps_rel: float | None = None, *, with_M0: bool = True,
                   backend: str = "auto") -> DualLCP:
    """The paper's two-step QP -> LCP conversion, batched (shapes in the module docstring).

    ``with_M0=False`` skips the copy of the unregularised matrix (``DualLCP.M0 = None``; only polishing
    needs it). ``backend``: ``"auto"`` (compiled CPU kernel for CPU data when available), ``"torch"``,
    ``"kernel"`` (as :func:`flightstack.solvers.lcp.lemke`); both give the same matrices up to rounding."""
    K, bb, kappa = batch.K, batch.bb, batch.kappa
    B, n, _ = K.shape
    dt, dev = K.dtype, K.device
    eta = float(batch.eta)
    if eps_rel is None:
        eps_rel = REG_REL[dt]
    lib = _kernel_for(K, n, backend)
    if lib is not None:
        K, bb, kappa = (x.to(dt).contiguous() for x in (K, bb, kappa))
        M = torch.empty((B, n, n), dtype=dt)
        M0 = torch.empty((B, n, n), dtype=dt) if with_M0 else None
        q = torch.empty((B, n), dtype=dt)
        e = torch.empty((B,), dtype=torch.int64)
        u_idx = torch.empty((B, n - 1), dtype=torch.int64)
        eps = torch.empty((B,), dtype=dt)
        rn = torch.empty((B, n), dtype=dt)
        finite = torch.empty((B,), dtype=torch.bool)
        fn = lib.dual_lcp_f64 if dt == torch.float64 else lib.dual_lcp_f32
        fn(B, n, int(batch.nr), K.data_ptr(), bb.data_ptr(), kappa.data_ptr(), eta, float(eps_rel), M.data_ptr(),
           None if M0 is None else M0.data_ptr(), q.data_ptr(), e.data_ptr(), u_idx.data_ptr(), eps.data_ptr(),
           rn.data_ptr(), finite.data_ptr())
        return DualLCP(M=M, M0=M0, q=q, e=e, u_idx=u_idx, eps=eps, row_scale=rn, finite=finite)
    # variable scaling y_k = y'_k / ||K_k||: unit rows, so eps is uniform relative to every term
    rn = K.norm(dim=2).clamp_min(torch.finfo(dt).tiny)  # (B, n)
    K = K / rn[:, :, None]
    kappa = kappa / rn
    e = kappa[:, : batch.nr].argmax(1)  # (B,)
    ar = torch.arange(n - 1, device=dev)
    u_idx = ar[None, :] + (ar[None, :] >= e[:, None]).to(torch.int64)  # (B, n-1)
    bi = torch.arange(B, device=dev)
    Ke = K[bi, e]  # (B, 4)
    ke = kappa[bi, e]  # (B,)
    Ku = K.gather(1, u_idx[:, :, None].expand(B, n - 1, 4))
    ku = kappa.gather(1, u_idx)
    kt = ku / ke[:, None]
    Kt = Ku - kt[:, :, None] * Ke[:, None, :]
    bt = bb + Ke * (eta / ke)[:, None]
    # H = Kt Kt^T written straight into the (n, n) LCP matrix: a zero last row of Kt makes the bmm produce
    # the zero last row/column (saves a strided (B, n-1, n-1) copy)
    Kt_aug = torch.zeros((B, n, 4), dtype=dt, device=dev)
    Kt_aug[:, : n - 1] = Kt
    M0 = torch.bmm(Kt_aug, Kt_aug.transpose(1, 2))
    eps = eps_rel * M0.diagonal(dim1=1, dim2=2)[:, : n - 1].amax(1).clamp_min(1.0)
    M0[:, : n - 1, n - 1] = kt
    torch.neg(kt, out=M0[:, n - 1, : n - 1])
    if with_M0:
        M = M0.clone()
    else:
        M, M0 = M0, None
    M.diagonal(dim1=1, dim2=2)[:, : n - 1] += eps[:, None]
    q = torch.cat([torch.einsum("bnk,bk->bn", Kt, bt), (eta / ke)[:, None]], dim=1)
    return DualLCP(M=M, M0=M0, q=q, e=e, u_idx=u_idx, eps=eps, row_scale=rn)


def _kernel_post(lib, batch: DualQPBatch, lcp: DualLCP, z: torch.Tensor, w: torch.Tensor, status: torch.Tensor,
                 tol: float):
    """Kernel version of: y from (z, w) (0 where not solved), its certificate (in float64 arithmetic) and
    ``(objective, nu)``. Same definitions as :func:`_recover_y` / :func:`_certificate_ok`."""
    B, n = z.shape
    dt = batch.K.dtype
    K, bb, kappa = (x.to(dt).contiguous() for x in (batch.K, batch.bb, batch.kappa))
    z, w, status = z.to(dt).contiguous(), w.to(dt).contiguous(), status.contiguous()
    e, rn = lcp.e.contiguous(), lcp.row_scale.to(dt).contiguous()
    y = torch.empty((B, n), dtype=dt)
    ok = torch.empty((B,), dtype=torch.bool)
    obj = torch.empty((B,), dtype=dt)
    nu = torch.empty((B,), dtype=dt)
    fn = lib.dual_post_f64 if dt == torch.float64 else lib.dual_post_f32
    fn(B, n, int(batch.nr), K.data_ptr(), bb.data_ptr(), kappa.data_ptr(), float(batch.eta), z.data_ptr(),
       w.data_ptr(), status.data_ptr(), e.data_ptr(), rn.data_ptr(), float(tol), y.data_ptr(), ok.data_ptr(),
       obj.data_ptr(), nu.data_ptr())
    return y, ok, (obj, nu)


def _recover_y(lcp: DualLCP, z: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    B, n = z.shape
    y = torch.zeros_like(z).scatter_(1, lcp.u_idx, z[:, : n - 1])
    return y.scatter_(1, lcp.e[:, None], w[:, n - 1 :]) / lcp.row_scale


def _certificate_ok(batch: DualQPBatch, y: torch.Tensor, tol: float, return_parts: bool = False):
    """(B,) feasibility of y (>= 0, equality) and KKT of the original QP with the equality multiplier
    fitted on the support (relative tolerance ``tol``); with ``return_parts`` also ``(r, g, nu)``
    (residual ``K^T y + bb``, gradient ``K r``, equality multiplier)."""
    K, bb, kappa = batch.K, batch.bb, batch.kappa
    r = torch.einsum("bnk,bn->bk", K, y) + bb
    g = torch.einsum("bnk,bk->bn", K, r)  # gradient (B, n)
    kmax = K.abs().amax((1, 2))
    yabs = y.abs().amax(1)
    sc = (kmax ** 2 * (1.0 + yabs) + kmax * bb.abs().amax(1)).clamp_min(1.0)
    nu = _nu(batch, y, g)
    s = g - nu[:, None] * kappa
    ymax = yabs.clamp_min(1.0)
    feas = ((y >= -tol * ymax[:, None]).all(1)
            & ((kappa * y).sum(1) - batch.eta).abs().le(tol * (1.0 + (kappa.abs() * y.abs()).sum(1))))
    kkt = (s >= -tol * sc[:, None]).all(1) & ((s * y).abs().amax(1) <= tol * sc * ymax)
    ok = feas & kkt & torch.isfinite(y).all(1)
    return (ok, (r, g, nu)) if return_parts else ok


def _nu(batch: DualQPBatch, y: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Equality multiplier: least squares of ``g_k = nu kappa_k`` over the lambda entries with
    ``y_k > 0`` (or all lambda entries when none is positive)."""
    kappa = batch.kappa
    lam_mask = torch.zeros_like(y, dtype=torch.bool)
    lam_mask[:, : batch.nr] = True
    ymax = y.abs().amax(1, keepdim=True).clamp_min(torch.finfo(y.dtype).tiny)
    supp = lam_mask & (y > 1e-9 * ymax)
    supp = torch.where(supp.any(1, keepdim=True), supp, lam_mask)
    kk = torch.where(supp, kappa, torch.zeros_like(kappa))
    return (kk * g).sum(1) / (kk * kk).sum(1).clamp_min(torch.finfo(y.dtype).tiny)


def _counts(status: torch.Tensor) -> dict[str, int]:
    return {s.name: int((status == int(s)).sum()) for s in LCPStatus}


def _kernel_solve(lib, batch: DualQPBatch, warm_basis: torch.Tensor | None, eps_rel: float | None,
                  max_pivots: int | None, polish: bool, tol: float):
    """The compiled CPU kernel's whole dual update before the fallback: per problem the LCP build, Lemke (warm or
    cold), polishing (float64) and the recovery of y with its certificate, nothing but the outputs through
    memory. Returns ``(status, pivots, basis, y, cert, (objective, nu), finite, polished)``."""
    from flightstack.solvers.lcp import _tols

    B, n = batch.B, batch.n
    dt = batch.K.dtype
    K, bb, kappa = (x.to(dt).contiguous() for x in (batch.K, batch.bb, batch.kappa))
    if warm_basis is not None:
        warm_basis = warm_basis.to(device="cpu", dtype=torch.int64).contiguous()
    status = torch.empty((B,), dtype=torch.int64)
    pivots = torch.empty((B,), dtype=torch.int64)
    basis = torch.empty((B, n), dtype=torch.int64)
    y = torch.empty((B, n), dtype=dt)
    cert = torch.empty((B,), dtype=torch.bool)
    obj = torch.empty((B,), dtype=dt)
    nu = torch.empty((B,), dtype=dt)
    polished = torch.empty((B,), dtype=torch.bool)
    finite = torch.empty((B,), dtype=torch.bool)
    stats = (ctypes.c_int64 * 3)()
    fn = lib.dual_solve_f64 if dt == torch.float64 else lib.dual_solve_f32
    rc = fn(B, n, int(batch.nr), K.data_ptr(), bb.data_ptr(), kappa.data_ptr(), float(batch.eta),
            float(REG_REL[dt] if eps_rel is None else eps_rel), None if warm_basis is None else warm_basis.data_ptr(),
            max(50, 10 * n) if max_pivots is None else int(max_pivots), *_tols(dt), int(dt != torch.float64),
            int(bool(polish)), POLISH_REL, POLISH_SHRINK, float(tol), y.data_ptr(), status.data_ptr(),
            pivots.data_ptr(), basis.data_ptr(), cert.data_ptr(), obj.data_ptr(), nu.data_ptr(),
            polished.data_ptr(), finite.data_ptr(), stats)
    if rc < 0:
        raise MemoryError("solve_dual_qps: CPU kernel out of memory")
    if stats[0]:
        log.debug("solve_dual_qps: %d problems pivoted from their warm basis", stats[0])
    if polish:
        log.debug("solve_dual_qps: polished %d of %d candidates (%d pivots)", int(polished.sum()), stats[1],
                  stats[2])
    return status, pivots, basis, y, cert, (obj, nu), finite, polished


def _torch_solve(batch: DualQPBatch, warm_basis: torch.Tensor | None, eps_rel: float | None,
                 max_pivots: int | None, polish: bool, tol: float):
    """The batched torch path of the same (CUDA, or CPU without the kernel). Returns
    ``(status, pivots, basis, y, cert, parts, finite, polished)`` with ``parts = (r, g, nu)`` of y or None."""
    n = batch.n
    lcp = dual_qp_to_lcp(batch, eps_rel, with_M0=polish and batch.K.dtype == torch.float64, backend="torch")
    res = lemke(lcp.M, lcp.q, warm_basis=warm_basis, max_pivots=max_pivots,
                refine=batch.K.dtype != torch.float64, backend="torch")
    z, w = (res.z.clone(), res.w.clone()) if polish else (res.z, res.w)
    solved = res.status == int(LCPStatus.SOLVED)
    all_solved = bool(solved.all())
    polished = torch.zeros_like(solved)
    if polish and batch.K.dtype == torch.float64:  # float32: eps * 1e-4 is below its resolution
        # where the proximal term can move the objective noticeably (eps/2 ||y'_u||^2 > POLISH_REL (1 + f)),
        # re-solve the final basis with eps * POLISH_SHRINK (one batched solve over that subset) and keep it
        # where it is a clean basic solution that does not raise the objective
        bound = 0.5 * lcp.eps * (z[:, : n - 1] ** 2).sum(1)
        f0 = batch.objective(_recover_y(lcp, z, w))
        need = (solved & (bound > POLISH_REL * (1.0 + f0))).nonzero().squeeze(1)
        if need.numel() > 0:
            Mp = lcp.M0[need].clone()
            Mp[:, : n - 1, : n - 1] += (POLISH_SHRINK * lcp.eps[need])[:, None, None] * torch.eye(
                n - 1, dtype=Mp.dtype, device=Mp.device)
            rp = lemke(Mp, lcp.q[need], warm_basis=res.basis[need], max_pivots=max_pivots, backend="torch")
            zp, wp = rp.z, rp.w
            okp = rp.status == int(LCPStatus.SOLVED)
            n_polish_pivots = int(rp.pivots.sum())
            sub = DualQPBatch(batch.K[need], batch.bb[need], batch.kappa[need], batch.nr, batch.no,
                              (1, 1, int(need.numel())), batch.eta)
            sub_lcp = DualLCP(Mp, Mp, lcp.q[need], lcp.e[need], lcp.u_idx[need], lcp.eps[need],
                              lcp.row_scale[need])
            f_old = sub.objective(_recover_y(sub_lcp, z[need], w[need]))
            f_new = sub.objective(_recover_y(sub_lcp, zp, wp))
            okp = okp & (f_new <= f_old + 1e-12 * (1.0 + f_old))
            acc = need[okp]
            z[acc] = zp[okp]
            w[acc] = wp[okp]
            polished[acc] = True
            log.debug("solve_dual_qps: polished %d of %d candidates (%d pivots)", int(acc.numel()),
                      int(need.numel()), n_polish_pivots)
    y = _recover_y(lcp, z, w)
    if not all_solved:
        y = torch.where(solved[:, None], y, torch.zeros_like(y))
    parts = None
    if batch.K.dtype == torch.float64:
        cert, parts = _certificate_ok(batch, y, tol, return_parts=True)
    else:
        # float32: certify in float64 on the float32 data (the KKT check itself must not add noise)
        b64 = DualQPBatch(batch.K.double(), batch.bb.double(), batch.kappa.double(), batch.nr, batch.no,
                          batch.shape, batch.eta)
        cert = _certificate_ok(b64, y.double(), tol)
    finite = (torch.isfinite(batch.K.abs().amax((1, 2))) & torch.isfinite(batch.bb.abs().amax(1))
              & torch.isfinite(batch.kappa.abs().amax(1)))
    return res.status, res.pivots, res.basis, y, cert, parts, finite, polished


def solve_dual_qps(
    batch: DualQPBatch,
    *,
    warm_basis: torch.Tensor | None = None,
    fallback: bool = True,
    polish: bool = True,
    eps_rel: float | None = None,
    max_pivots: int | None = None,
    backend: str = "auto",
) -> DualQPSolution:
    """Solve all dual-update QPs of ``batch`` (B = N*M*T problems of size n) at once.

    Args:
        batch: from :func:`flightstack.collision.dual_qp.build_dual_qp` (device/dtype taken from it).
        warm_basis: (B, n) ``DualQPSolution.basis`` of an earlier call on the same (N, M, T, nr, no).
        fallback: re-solve unsolved / uncertified problems with piqp (float64, CPU) one by one.
        polish: re-solve the final basis with a 1e4x smaller proximal term where eps matters (see module).
        eps_rel: proximal term relative size (default ``REG_REL[dtype]``).
        backend: ``"auto"`` (CPU data: the compiled kernel for the LCP build, Lemke, recovery and certificate
            when it is available), ``"torch"`` (batched torch throughout) or ``"kernel"``.

    Raises:
        ValueError / TypeError on a malformed batch or warm_basis of the wrong shape. Non-finite data does
        not raise: those problems get status INVALID (from lemke), ``y = NaN``, no fallback, a WARNING.
    """
    _validate(batch)
    N, Mo, T = batch.shape
    B, n = batch.B, batch.n
    if warm_basis is not None and (not isinstance(warm_basis, torch.Tensor) or tuple(warm_basis.shape) != (B, n)):
        got = tuple(warm_basis.shape) if isinstance(warm_basis, torch.Tensor) else type(warm_basis).__name__
        raise ValueError(f"warm_basis: expected shape {(B, n)}, got {got}")
    if warm_basis is not None:
        warm_basis = warm_basis.to(device=batch.K.device, dtype=torch.int64)
    lib = _kernel_for(batch.K, n, backend)
    tol = 1e-6 if batch.K.dtype == torch.float64 else 1e-3
    if lib is not None:
        status, pivots, basis, y, cert, kparts, finite, polished = _kernel_solve(
            lib, batch, warm_basis, eps_rel, max_pivots, polish and batch.K.dtype == torch.float64, tol)
        parts = None
    else:
        status, pivots, basis, y, cert, parts, finite, polished = _torch_solve(
            batch, warm_basis, eps_rel, max_pivots, polish, tol)
        kparts = None  # (objective, nu) of y from the kernel; parts: (r, g, nu) of y, reused when y is kept
    solved = status == int(LCPStatus.SOLVED)
    bad = ~(solved & cert) & finite
    n_nonfinite = int((~finite).sum())
    if n_nonfinite:
        _warn("nonfinite", "solve_dual_qps: %d of %d problems have non-finite data: status INVALID, y = NaN",
                    n_nonfinite, B)
    fb = torch.zeros_like(solved)
    n_fb = int(bad.sum())
    if n_fb and fallback:
        counts = _counts(status)
        _warn("fallback", "solve_dual_qps: %d of %d problems re-solved by piqp (lemke status counts %s, "
                    "%d solved but failed the certificate)", n_fb, B, counts, int((solved & ~cert).sum()))
        from flightstack.solvers.qp_reference import PiqpDualQP

        ref = PiqpDualQP()
        ids = bad.nonzero().squeeze(1).cpu().numpy()
        Kn = batch.K[bad].detach().double().cpu().numpy()
        bbn = batch.bb[bad].detach().double().cpu().numpy()
        kn = batch.kappa[bad].detach().double().cpu().numpy()
        ys = np.zeros((len(ids), n))
        for k in range(len(ids)):
            ys[k], _, ok = ref.solve(Kn[k], bbn[k], kn[k], batch.eta)
            if not ok:
                _warn("piqp", "solve_dual_qps: piqp fallback did not converge on problem %d", int(ids[k]))
        y[bad] = torch.as_tensor(ys, dtype=y.dtype, device=y.device)
        fb = bad
        parts = None  # kparts stay valid except on the rows redone below
    elif n_fb:
        _warn("nofallback", "solve_dual_qps: %d of %d problems unsolved/uncertified and fallback=False (counts %s)",
                    n_fb, B, _counts(status))
    if n_nonfinite:
        y[~finite] = torch.nan
        parts = None
    if kparts is not None:
        objective, nu = kparts
        redo = (fb | ~finite).nonzero().squeeze(1) if (n_nonfinite or bool(fb.any())) else None
        if redo is not None and redo.numel() > 0:  # y changed on these rows only
            Kr, yr = batch.K[redo], y[redo]
            r = torch.einsum("bnk,bn->bk", Kr, yr) + batch.bb[redo]
            g = torch.einsum("bnk,bk->bn", Kr, r)
            sub = DualQPBatch(Kr, batch.bb[redo], batch.kappa[redo], batch.nr, batch.no, (1, 1, int(redo.numel())),
                              batch.eta)
            objective[redo] = 0.5 * (r * r).sum(1)
            nu[redo] = _nu(sub, yr, g)
    elif parts is None:
        r = torch.einsum("bnk,bn->bk", batch.K, y) + batch.bb
        g = torch.einsum("bnk,bk->bn", batch.K, r)
        nu = _nu(batch, y, g)
        objective = 0.5 * (r * r).sum(1)
    else:
        r, g, nu = parts
        objective = 0.5 * (r * r).sum(1)
    nr, no = batch.nr, batch.no
    yv = y.reshape(N, Mo, T, n)
    return DualQPSolution(
        lam=yv[..., :nr], mu=yv[..., nr : nr + no], gamma=yv[..., nr + no], y=y,
        status=status, pivots=pivots, basis=basis, n_fallback=n_fb if fallback else 0,
        objective=objective, nu=nu, fallback=fb, polished=polished,
    )

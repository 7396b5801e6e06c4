"""Batched Lemke's algorithm (complementary pivoting) for many small LCPs, in torch.

LCP(M, q): find ``z >= 0`` with ``w = M z + q >= 0`` and ``w^T z = 0``.

Two implementations of the same algorithm (same pivoting rules, tolerances and acceptance tests), chosen by
``lemke(..., backend=)``:

* **compiled CPU kernel** (``backend="auto"`` on CPU tensors, the default there): C source in
  ``lemke_kernel.c.in`` (package data), built once with the system C compiler (``gcc``/``cc``/``$CC``, ~2 s,
  cached by source hash under ``$FLIGHTSTACK_CACHE_DIR``,
  ``~/.cache/flightstack`` or a private temp dir; directories others can write to are refused) and called
  through ctypes (which releases the GIL). It solves one problem at a time on a
  condensed ``n x (n+1)`` tableau (only the nonbasic columns; the basic ones are unit vectors), which stays in
  L1 cache; warm bases are checked by the reduced basis system ``M[Z,Z] z_Z = -q_Z`` (Z: the z variables of
  the basis). The pivot loop is compiled separately for n = 13, 17, 19 (fully unrolled; box parts, and the
  default quadrotor body with 6- / 8-face obstacles) and generically for other n. Measured
  (tools/results/bench_dual_update.md, 1 thread, B = 2720, n = 13): cold 3.3 ms, warm 1.6 ms for lemke()
  alone, vs ~23 / ~10 ms for the batched torch path on the same machine. Without a
  compiler (or with ``FLIGHTSTACK_LEMKE_KERNEL=0``) ``"auto"`` uses the torch path and logs why once at INFO.
  The same C source also holds the dual-QP side of :mod:`flightstack.solvers.dual_lcp` (LCP build, polishing,
  recovery of y and its certificate), so a whole dual update is one call per batch.
* **batched torch** (CUDA, ``backend="torch"``, or no compiler), described next.

All problems of a batch pivot in lockstep on one contiguous tableau with columns ``[w (n) | z (n) | z0]``
plus a separate rhs, each problem with its own alive mask; finished problems are frozen (their rank-1
update is multiplied by 0) and the tableau is compacted when fewer than 60% of its problems are still
pivoting. Covering vector ``d = 1``.

Speed (CPU; the loop is bound by per-op dispatch and by tableau traffic, not by flops): the tableau is
stored ``(n, B, 2n+1)`` so the pivot rows of all problems are one ``index_select`` of contiguous rows, the
entering columns one flat ``index_select``, the rank-1 update one ``addcmul_`` and compaction a copy of
contiguous rows; the ratio test and the candidate pick use float arithmetic masks and float min
reductions (``torch.where`` / ``masked_fill`` / integer ``argmax`` are 5-20x slower on CPU); the
lexicographic tie-break only runs on the sub-batch that has a tie. The pivot sequence (and hence every
result) is identical to the first, batch-first implementation (commit 185377e). On a shared CPU run
torch with one thread (``torch.set_num_threads(1)``): two OpenMP threads made the same solve 3-10x
slower under load (tools/results/bench_dual_update.md).

Ties in the ratio test: the artificial variable ``z0`` leaves whenever it is among the minimisers
(Drake's UnrevisedLemkeSolver rule: the solve ends there), otherwise the lexicographic rule on the rows
``[rhs, B^-1] / column`` (Siconos lcp_lexicolemke) breaks the tie, which prevents cycling on degenerate
problems. The first pivot (z0 enters) takes the *last* most-negative ``q_i`` so the tableau starts
lexico-positive.

Each problem is scaled by ``s = max(|M|, |q|)`` (the solution z is scale invariant); tolerances are
relative to that scale and to the dtype: pivot ``eps^0.85``, ties ``eps^0.75`` (float64: 4.6e-14 /
1.8e-12; float32: 1.3e-6 / 6.5e-6; chosen by a sweep on 21,760 dual-QP LCPs: larger pivot tolerances
*raise* the failure rate because the proximal term makes small pivots legitimate). The lexicographic
tie-break compares ``B^-1`` rows with the absolute tie tolerance.

With ``refine=True`` the ``z, w`` of every solved problem are recomputed from its final basis by one
batched ``n x n`` solve (more accurate than the accumulated tableau, whose error grows with the
conditioning ~1/eps of the regularised LCP; costs a few ms for 2720 problems) where that solve is clean.

Warm start: given a complementary basis (``basis (B, n)`` variable ids, ``0..n-1`` = w_i,
``n..2n-1`` = z_i) from an earlier solve, all problems solve their basis system at once; where the
result is ``>= -tol`` the problem is SOLVED with 0 pivots; the others run Lemke started from the warm
basis (tableau ``B^-1 [I, -M, q]`` with the covering vector ``B 1``, Drake's warm start) and, where that
does not end SOLVED, from scratch. ``pivots`` counts the pivots of the last run.

The two backends agree on statuses and pivot counts (float64, tested; float32: statuses, >= 90% of the pivot
counts); final bases differ only where a degenerate tie is decided by rounding (<1% of the benchmark's dual-QP
LCPs, ~6% with obstacles padded by many copies of a face), and z agrees to the tableau's accuracy.

Returned ``z, w`` are in the dtype/device of the inputs; ``status`` / ``pivots`` / ``basis`` are int64.
Nothing raises inside the batch: non-finite data or inconsistent shapes give status INVALID (NaN
z, w). Only inputs whose batch size cannot be determined raise ``ValueError``.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from dataclasses import dataclass
from enum import IntEnum

import torch

from flightstack.solvers.lemke_kernel import KernelOffError, build_kernel
from flightstack.solvers.lemke_kernel import check_private as _check_private  # noqa: F401  (tests)

__all__ = ["LCPStatus", "LemkeResult", "lemke", "basis_solve", "lcp_residuals", "lemke_kernel_available"]

log = logging.getLogger(__name__)


class LCPStatus(IntEnum):
    SOLVED = 0
    RAY = 1
    MAX_PIVOTS = 2
    INVALID = 3


@dataclass
class LemkeResult:
    """``z (B, n)``, ``w (B, n)``, ``status (B,)``, ``pivots (B,)``, ``basis (B, n)`` (complementary
    basis of solved problems, reusable as ``warm_basis``; ``-1`` rows where not solved)."""

    z: torch.Tensor
    w: torch.Tensor
    status: torch.Tensor
    pivots: torch.Tensor
    basis: torch.Tensor

    def counts(self) -> dict[str, int]:
        """Number of problems per status name."""
        return {s.name: int((self.status == int(s)).sum()) for s in LCPStatus}


def _tols(dtype: torch.dtype) -> tuple[float, float, float]:
    eps = torch.finfo(dtype).eps
    return eps ** 0.85, eps ** 0.75, eps ** 0.5  # pivot, tie, acceptance


def lcp_residuals(M: torch.Tensor, q: torch.Tensor, z: torch.Tensor, w: torch.Tensor | None = None):
    """Certificate of an LCP solution, per problem: ``(max(-z), max(-w), max|w_i z_i|, max|w - Mz - q|)``
    with ``w = M z + q`` when not given. All (B,)."""
    wz = torch.einsum("bij,bj->bi", M, z) + q
    if w is None:
        w = wz
    return (
        (-z).amax(-1).clamp_min(0),
        (-w).amax(-1).clamp_min(0),
        (w * z).abs().amax(-1),
        (w - wz).abs().amax(-1),
    )


def _full_G(M: torch.Tensor) -> torch.Tensor:
    """``[I, -M, -1]`` (B, n, 2n+1)."""
    B, n, _ = M.shape
    eye = torch.eye(n, dtype=M.dtype, device=M.device).expand(B, n, n)
    ones = torch.ones((B, n, 1), dtype=M.dtype, device=M.device)
    return torch.cat([eye, -M, -ones], dim=2)


def _valid_basis(basis: torch.Tensor, n: int) -> torch.Tensor:
    """(B,) True where ``basis`` is a complementary basis (one of w_i / z_i per i)."""
    ok = ((basis >= 0) & (basis < 2 * n)).all(1)
    idx = torch.where(basis >= 0, basis, torch.zeros_like(basis)) % n
    cnt = torch.zeros(basis.shape, dtype=torch.int64, device=basis.device).scatter_add_(
        1, idx, torch.ones_like(idx)
    )
    return ok & (cnt == 1).all(1)


def _basis_matrix(M: torch.Tensor, bas: torch.Tensor) -> torch.Tensor:
    """Columns ``bas`` (B, n) of ``[I, -M]`` (B, n, n) without forming ``[I, -M, -1]``: a gather of M's columns
    and a one-hot add (arithmetic masks; ``torch.where`` is slower on CPU)."""
    n = M.shape[1]
    isz = bas >= n
    GB = M.gather(2, (bas - n).clamp_min(0)[:, None, :].expand_as(M))
    GB.mul_(isz.to(M.dtype).neg_()[:, None, :])
    ar = torch.arange(n, device=M.device)
    return GB.add_(ar[None, :, None] == bas[:, None, :])


def basis_solve(M: torch.Tensor, q: torch.Tensor, basis: torch.Tensor, tol: float | None = None,
                scale: torch.Tensor | None = None):
    """Solve the basis system of complementary bases at once.

    Args: M (B, n, n), q (B, n), basis (B, n) int64 (entries ``-1`` or invalid rows -> not ok);
    scale (B,) ``max(|M|, |q|)`` per problem when known (computed otherwise).
    Returns: ``(z (B, n), w (B, n), ok (B,))`` where ok means the basis system was solved cleanly and
    the basic values are ``>= -tol * scale`` (a certified LCP solution, up to rounding).
    """
    B, n, _ = M.shape
    if tol is None:
        tol = _tols(M.dtype)[2]
    valid = _valid_basis(basis, n)
    bas = torch.where(valid[:, None], basis, torch.arange(n, device=M.device).expand(B, n))
    GB = _basis_matrix(M, bas)
    x, info = torch.linalg.solve_ex(GB, q)
    if scale is None:
        scale = torch.maximum(M.abs().amax((1, 2)), q.abs().amax(1))
    scale = scale.clamp_min(torch.finfo(M.dtype).tiny)
    vals = torch.zeros((B, 2 * n), dtype=M.dtype, device=M.device).scatter_(1, bas, x)
    z, w = vals[:, n:], vals[:, :n]
    res = torch.baddbmm(q.unsqueeze(2), M, z.unsqueeze(2)).squeeze(2).sub_(w).abs_().amax(1)
    ok = (
        valid
        & (info == 0)
        & torch.isfinite(x).all(1)
        & ((x >= -tol * scale[:, None]).all(1))
        & (res <= tol * scale * (1.0 + z.abs().amax(1)))
    )
    return z, w, ok


def lemke(
    M: torch.Tensor,
    q: torch.Tensor,
    *,
    max_pivots: int | None = None,
    reg: float | torch.Tensor | None = None,
    warm_basis: torch.Tensor | None = None,
    refine: bool = False,
    backend: str = "auto",
) -> LemkeResult:
    """Solve ``B`` LCPs ``w = M z + q`` by Lemke's method, batched.

    Args:
        M: (B, n, n), q: (B, n), any device, float32/float64.
        max_pivots: per-problem pivot cap (default ``max(50, 10 n)``), counting the z0 pivot.
        reg: optional ``reg * I`` added to every M (float or (B,) tensor).
        warm_basis: (B, n) int64 complementary bases from an earlier :func:`lemke` (rows of -1 ignored).
        refine: recompute z, w of pivoted problems from their final basis by a batched solve (slower;
            worth it in float32).
        backend: ``"auto"`` (the compiled CPU kernel for CPU tensors when it is available, else batched torch),
            ``"torch"`` (always the batched torch path) or ``"kernel"`` (RuntimeError when unavailable).

    Returns:
        LemkeResult; status SOLVED / RAY (secondary ray: no blocking row) / MAX_PIVOTS / INVALID.
    """
    if not isinstance(M, torch.Tensor) or not isinstance(q, torch.Tensor) or M.dim() < 1:
        raise ValueError(f"lemke: M and q must be torch tensors with a batch dim, got {type(M)}, {type(q)}")
    if backend not in ("auto", "torch", "kernel"):
        raise ValueError(f"lemke: backend must be 'auto', 'torch' or 'kernel', got {backend!r}")
    B = int(M.shape[0])
    dev = M.device
    lib = None
    if backend != "torch" and dev.type == "cpu":
        lib = _load_kernel()
    if backend == "kernel" and lib is None:
        raise RuntimeError(f"lemke: backend='kernel' but the compiled CPU kernel is unavailable on {dev} "
                           f"({_kernel_state.get('error', 'not a CPU tensor')})")
    dt = M.dtype if M.dtype in (torch.float32, torch.float64) else torch.float64
    ok_shape = (
        M.dim() == 3
        and M.shape[1] == M.shape[2]
        and M.shape[1] >= 1
        and q.dim() == 2
        and tuple(q.shape) == (B, M.shape[1])
        and q.device == dev
    )
    n = int(M.shape[1]) if M.dim() == 3 else (int(q.shape[-1]) if q.dim() == 2 else 1)
    if warm_basis is not None and (
        not isinstance(warm_basis, torch.Tensor) or tuple(warm_basis.shape) != (B, n)
    ):
        ok_shape = False
    if max_pivots is None:
        max_pivots = max(50, 10 * n)
    if lib is not None and ok_shape and B > 0:
        Mk, qk = M.to(dt), q.to(dt)
        if reg is not None:
            r = torch.as_tensor(reg, dtype=dt, device=dev)
            Mk = Mk + r.reshape(-1, 1, 1) * torch.eye(n, dtype=dt, device=dev)
        out = _kernel_lemke(lib, Mk, qk, warm_basis, max_pivots, refine)
        if out is not None:
            return out
        log.warning("lemke: CPU kernel out of memory; using the batched torch path")
    z_out = torch.full((B, n), torch.nan, dtype=dt, device=dev)
    w_out = torch.full((B, n), torch.nan, dtype=dt, device=dev)
    status = torch.full((B,), int(LCPStatus.INVALID), dtype=torch.int64, device=dev)
    pivots = torch.zeros((B,), dtype=torch.int64, device=dev)
    basis_out = torch.full((B, n), -1, dtype=torch.int64, device=dev)
    if not ok_shape:
        log.warning("lemke: inconsistent shapes M %s, q %s, warm_basis %s -> all INVALID",
                    tuple(M.shape), tuple(q.shape), None if warm_basis is None else tuple(warm_basis.shape))
        return LemkeResult(z_out, w_out, status, pivots, basis_out)
    if B == 0:
        return LemkeResult(z_out, w_out, status, pivots, basis_out)

    M = M.to(dt)
    q = q.to(dt)
    if reg is not None:
        r = torch.as_tensor(reg, dtype=dt, device=dev)
        M = M + r.reshape(-1, 1, 1) * torch.eye(n, dtype=dt, device=dev)
    piv_tol, tie_tol, acc_tol = _tols(dt)

    # one pass over M: non-finite entries propagate into the per-problem max (NaN / inf)
    sM = M.abs().amax((1, 2))
    sq = q.abs().amax(1)
    finite = torch.isfinite(sM) & torch.isfinite(sq)
    scale = torch.maximum(sM, sq)
    scale = torch.where(finite & (scale > 0), scale, torch.ones_like(scale))
    Mn = M / scale[:, None, None]  # rows of non-finite problems are never used
    qn = q / scale[:, None]
    ar_n = torch.arange(n, device=dev)

    # trivial: q >= 0 -> z = 0
    triv = finite & (q >= 0).all(1)
    todo = finite & ~triv
    if bool(triv.any()):
        z_out[triv] = 0.0
        w_out[triv] = q[triv]
        status[triv] = int(LCPStatus.SOLVED)
        basis_out[triv] = ar_n

    n_warm_pivoted = 0
    if warm_basis is not None and bool(todo.any()):
        idx = todo.nonzero().squeeze(1)
        full = idx.numel() == B
        wb = warm_basis.to(torch.int64) if full else warm_basis[idx].to(torch.int64)
        Ms, qs = (Mn, qn) if full else (Mn[idx], qn[idx])
        zw, ww, okw = basis_solve(Ms, qs, wb, acc_tol, scale=torch.ones(idx.shape, dtype=dt, device=dev))
        if bool(okw.all()):
            acc = idx
            z_out[acc] = zw
            w_out[acc] = ww * scale[acc, None]
            basis_out[acc] = wb
        else:
            acc = idx[okw]
            z_out[acc] = zw[okw]
            w_out[acc] = ww[okw] * scale[acc, None]
            basis_out[acc] = wb[okw]
        status[acc] = int(LCPStatus.SOLVED)
        todo[acc] = False
        # the rest: Lemke started from the warm basis (tableau B^-1 [I, -M, q], covering vector B 1)
        rej, wbr = idx[~okw], wb[~okw]
        valid = _valid_basis(wbr, n)
        rej, wbr = rej[valid], wbr[valid]
        if rej.numel() > 0:
            G = _full_G(Mn[rej])
            GB = G.gather(2, wbr[:, None, :].expand(-1, n, n))
            X, info = torch.linalg.solve_ex(GB, torch.cat([G[:, :, : 2 * n], qn[rej, :, None]], 2))
            good = (info == 0) & torch.isfinite(X).all(2).all(1)
            if bool(good.any()):
                T0 = torch.empty((int(good.sum()), n, 2 * n + 2), dtype=dt, device=dev)
                T0[:, :, : 2 * n] = X[good, :, : 2 * n]
                T0[:, :, 2 * n] = -1.0
                T0[:, :, 2 * n + 1] = X[good, :, 2 * n]
                g = rej[good]
                _pivot_batch(None, None, g, n, max_pivots, piv_tol, tie_tol, z_out, w_out, status,
                             pivots, basis_out, scale, T0=T0, basis0=wbr[good])
                # accept only where the final basis re-solves cleanly (B^-1 of the warm basis may be
                # ill-conditioned); the others pivot again from scratch below
                solved_w = g[status[g] == int(LCPStatus.SOLVED)]
                n_warm_pivoted = int(g.numel())
                if solved_w.numel() > 0:
                    zs, ws, oks = basis_solve(Mn[solved_w], qn[solved_w], basis_out[solved_w], acc_tol)
                    acc = solved_w[oks]
                    z_out[acc] = zs[oks]
                    w_out[acc] = ws[oks] * scale[acc, None]
                    todo[acc] = False
    if n_warm_pivoted:
        log.debug("lemke: %d problems pivoted from their warm basis", n_warm_pivoted)

    idx = todo.nonzero().squeeze(1)
    if idx.numel() > 0:
        full = idx.numel() == B
        _pivot_batch(Mn if full else Mn[idx], qn if full else qn[idx], idx, n, max_pivots, piv_tol, tie_tol,
                     z_out, w_out, status, pivots, basis_out, scale)
        # re-solve solved problems from their final basis (accuracy), where that is clean
        sol = idx[status[idx] == int(LCPStatus.SOLVED)]
        if refine and sol.numel() > 0:
            zs, ws, oks = basis_solve(Mn[sol], qn[sol], basis_out[sol], acc_tol)
            good = sol[oks]
            z_out[good] = zs[oks]
            w_out[good] = ws[oks] * scale[good, None]
    return LemkeResult(z_out, w_out, status, pivots, basis_out)


_IBIG = 1024.0  # row-index offset for "first candidate" by a float min (exact in float32/64 for n < 1024)


def _lexico_pick(L: torch.Tensor, cand: torch.Tensor, tie: float) -> torch.Tensor:
    """Lexicographic min over the candidate rows of ``B^-1[i, :] / col_i`` (sub-batch): column by column,
    keep the candidates within ``tie`` of the column's minimum over the remaining ones.

    Args: L (k, n, n) rows ``B^-1[i, :] / col_i``, cand (k, n) bool. Returns the row (k,)."""
    n = L.shape[1]
    for c in range(n):
        v = L[:, :, c].masked_fill(~cand, torch.inf)
        cand = cand & (v <= v.amin(1, keepdim=True) + tie)
        if c % 2 == 1 and bool((cand.sum(1) <= 1).all()):
            break
    return cand.to(torch.int8).argmax(1)


def _pivot_batch(Mn, qn, idx, n, max_pivots, piv_tol, tie_tol, z_out, w_out, status, pivots, basis_out, scale,
                 T0=None, basis0=None):
    """Lemke on the sub-batch ``idx`` (all with some rhs < 0), cold from ``[I, -M, -1, q]`` or from a given
    tableau ``T0 (Ba, n, 2n+2)`` with basis ``basis0 (Ba, n)``; writes results in place.

    Layout (measured fastest on CPU): the tableau ``[w | z | z0]`` is ``T (n, Ba, 2n+1)`` (row-major over
    tableau rows, then problems), so the pivot rows of all problems are one ``index_select`` of contiguous
    rows and the rank-1 update is one ``addcmul_``; the rhs is a separate contiguous ``(n, Ba)`` (the ratio
    test then runs on contiguous memory); compaction selects contiguous rows."""
    Ba = int(idx.numel())
    W = 2 * n + 1
    if T0 is None:
        dev, dt = Mn.device, Mn.dtype
        T = torch.empty((n, Ba, W), dtype=dt, device=dev)
        T[:, :, :n] = torch.eye(n, dtype=dt, device=dev)[:, None, :]
        torch.neg(Mn.transpose(0, 1), out=T[:, :, n : 2 * n])
        T[:, :, 2 * n] = -1.0
        rhs = qn.t().contiguous()
        basis = torch.arange(n, device=dev)[:, None].repeat(1, Ba)
    else:
        dev, dt = T0.device, T0.dtype
        T = T0[:, :, :W].transpose(0, 1).contiguous()
        rhs = T0[:, :, W].t().contiguous()
        basis = basis0.t().contiguous()
    z0id = 2 * n
    SOLVED, RAY = int(LCPStatus.SOLVED), int(LCPStatus.RAY)
    ar_n = torch.arange(n, device=dev)[:, None]  # (n, 1)
    ar_nf = ar_n.to(dt)
    big = 0.25 * torch.finfo(dt).max  # ratio of a non-positive entering-column entry (>> any real ratio)

    def bases(m: int) -> tuple[torch.Tensor, torch.Tensor]:
        arb = torch.arange(m, device=dev)
        return arb, ar_n * (m * W) + arb * W  # problem ids, flat offsets of T[i, b, 0]

    def z0weight(z0r: torch.Tensor) -> torch.Tensor:
        return (ar_n == z0r[None]).to(dt).mul_(2.0 * _IBIG).add_(_IBIG)  # (n, m)

    arb, colbase = bases(Ba)

    # first pivot: z0 enters at the last most-negative q_i (lexico-positive start); z0 then stays in
    # that row until it leaves (which ends the solve)
    qmin = rhs.amin(0)
    candq = rhs <= qmin + tie_tol * (1.0 + qmin.abs())
    z0r = (candq.to(dt) * _IBIG + ar_nf).amax(0).sub_(_IBIG).clamp_min_(0).to(torch.int64)  # last candidate
    z0w = z0weight(z0r)
    r = z0r
    enter = torch.full((Ba,), z0id, dtype=torch.int64, device=dev)
    alive = torch.ones((Ba,), dtype=torch.bool, device=dev)
    npiv = torch.zeros((Ba,), dtype=torch.int64, device=dev)
    stat = torch.full((Ba,), int(LCPStatus.MAX_PIVOTS), dtype=torch.int64, device=dev)
    gidx = idx.clone()  # global ids of the problems of T
    done = torch.zeros_like(alive)
    n_alive = Ba

    def flush(sel: torch.Tensor | None) -> None:
        """Write the problems ``sel`` (indices into the current batch; None = all) to the outputs."""
        if sel is None:
            g, bas, st, npv, rh = gidx, basis.t(), stat, npiv, rhs.t()
        else:
            g, bas, st, npv = gidx[sel], basis.index_select(1, sel).t(), stat[sel], npiv[sel]
            rh = rhs.index_select(1, sel).t()
        vals = torch.zeros((g.numel(), 2 * n + 1), dtype=dt, device=dev).scatter_(1, bas, rh)
        z_out[g] = vals[:, n : 2 * n]
        w_out[g] = vals[:, :n] * scale[g, None]
        status[g] = st
        pivots[g] = npv
        basis_out[g] = torch.where((st == SOLVED)[:, None], bas, -1)

    for it in range(max_pivots):
        m = T.shape[1]
        col = T.view(-1).index_select(0, (colbase + enter).view(-1)).view(n, m)  # entering column (n, m)
        if it > 0:
            # min-ratio test with arithmetic masks (torch.where / masked_fill / integer reductions are
            # 5-20x slower than float arithmetic on CPU): rows with col <= piv_tol get ratio >= BIG
            ratio = rhs.clamp_min(0.0).div_(col.clamp_min(0.5 * piv_tol)).add_(col <= piv_tol, alpha=big)
            rmin = ratio.amin(0)
            candf = (ratio <= rmin.mul(1.0 + tie_tol).add_(tie_tol)).to(dt)  # (n, m) 0/1
            ray = (rmin >= 0.5 * big).logical_and_(alive)
            if bool(ray.any()):
                stat.masked_fill_(ray, RAY)
                alive = alive & ~ray
                candf.mul_(alive)
                n_alive = -1  # some problem of this batch is frozen
            # first candidate row, or z0's row when it is a candidate: one float min over
            # key = i - cand * (IBIG + 2 IBIG [i == z0 row])
            kmin = (ar_nf - candf * z0w).amin(0)
            hasz0 = kmin < -2.0 * _IBIG
            r = torch.where(hasz0, z0r, kmin.add_(_IBIG).clamp_(0, n - 1).to(torch.int64))
            ties = candf.sum(0) > 1.5
            if n_alive < m:
                ties &= alive
            ties &= ~hasz0
            if bool(ties.any()):
                sub = ties.nonzero().squeeze(1)
                Bi = (T[:, sub, :n] / col[:, sub, None]).transpose(0, 1)  # (k, n, n) rows B^-1[i, :] / col_i
                r[sub] = _lexico_pick(Bi, candf[:, sub].t() > 0.5, tie_tol)
            done = alive & hasz0
        # pivot on (r, enter): T -= coef (x) prow with coef = col, coef[r] = col[r] - 1
        rr = r[None]
        pr = col.gather(0, rr).squeeze(0)
        pr_safe = torch.where(alive, pr, 1.0)
        prow = T.view(n * m, W).index_select(0, r * m + arb).div_(pr_safe[:, None])  # (m, W)
        rrow = rhs.gather(0, rr).squeeze(0).div_(pr_safe)
        col.scatter_(0, rr, (pr - 1.0)[None])
        if n_alive < m:
            col.mul_(alive)
        T.addcmul_(col[:, :, None], prow[None], value=-1.0)
        rhs.addcmul_(col, rrow[None], value=-1.0)
        leaving = basis.gather(0, rr).squeeze(0)
        basis.scatter_(0, rr, (enter if n_alive == m else torch.where(alive, enter, leaving))[None])
        npiv += alive
        if it > 0:
            stat.masked_fill_(done, SOLVED)
            alive = alive & ~done
        enter = leaving.add_(n).remainder_(2 * n)  # complement of the leaving variable (z0 leaving: done)
        n_alive = int(alive.sum())
        if n_alive == 0:
            break
        if n_alive * 5 < m * 3 and m > 128:  # compact below 60% alive (contiguous row copies)
            flush((~alive).nonzero().squeeze(1))
            keep = alive.nonzero().squeeze(1)
            T = T.index_select(1, keep)
            rhs = rhs.index_select(1, keep)
            basis = basis.index_select(1, keep)
            enter, npiv, stat, gidx, z0r = (x[keep] for x in (enter, npiv, stat, gidx, z0r))
            alive = torch.ones((keep.numel(),), dtype=torch.bool, device=dev)
            arb, colbase = bases(int(keep.numel()))
            z0w = z0weight(z0r)
            n_alive = int(keep.numel())
    flush(None)
    nbad = int((stat != SOLVED).sum())
    if nbad:
        log.info("lemke: %d of %d pivoted problems not solved (RAY/MAX_PIVOTS)", nbad, Ba)


# --------------------------------------------------------------------------------------------------------------
# Compiled CPU kernel (flightstack.solvers.lemke_kernel builds it); lemke() uses the batched torch path without it.
_kernel_lock = threading.Lock()
_kernel_state: dict[str, object] = {}


def _load_kernel() -> ctypes.CDLL | None:
    with _kernel_lock:
        if "lib" not in _kernel_state and "error" not in _kernel_state:
            try:
                _kernel_state["lib"] = build_kernel()
            except RuntimeError as e:
                _kernel_state["error"] = str(e)
                (log.info if isinstance(e, KernelOffError) else log.warning)(
                    "lemke: compiled CPU kernel unavailable (%s); using the batched torch path (several times "
                    "slower on CPU)", e)
        return _kernel_state.get("lib")  # type: ignore[return-value]


def lemke_kernel_available() -> bool:
    """True when the compiled CPU kernel is built (or could be built now) and loaded; ``lemke(backend="auto")``
    then uses it for CPU tensors."""
    return _load_kernel() is not None


def _kernel_lemke(lib: ctypes.CDLL, M: torch.Tensor, q: torch.Tensor, warm: torch.Tensor | None, max_pivots: int,
                  refine: bool) -> LemkeResult | None:
    """The whole of :func:`lemke` for CPU float32/float64 ``M (B, n, n)``, ``q (B, n)`` in the kernel (scaling,
    non-finite and trivial problems included). None when the kernel ran out of memory."""
    B, n = q.shape
    M, q = M.contiguous(), q.contiguous()
    if warm is not None:
        warm = warm.to(device="cpu", dtype=torch.int64).contiguous()
    z = torch.empty((B, n), dtype=M.dtype)
    w = torch.empty((B, n), dtype=M.dtype)
    status = torch.empty((B,), dtype=torch.int64)
    pivots = torch.empty((B,), dtype=torch.int64)
    basis = torch.empty((B, n), dtype=torch.int64)
    fn = lib.lemke_f64 if M.dtype == torch.float64 else lib.lemke_f32
    nwp = int(fn(B, n, M.data_ptr(), q.data_ptr(), None if warm is None else warm.data_ptr(), int(max_pivots),
                 *_tols(M.dtype), int(bool(refine)), z.data_ptr(), w.data_ptr(), status.data_ptr(),
                 pivots.data_ptr(), basis.data_ptr()))
    if nwp < 0:
        return None
    if nwp:
        log.debug("lemke: %d problems pivoted from their warm basis", nwp)
    return LemkeResult(z, w, status, pivots, basis)

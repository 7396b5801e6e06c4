"""Batched Lemke's algorithm (complementary pivoting) for many small LCPs, in torch.

LCP(M, q): find ``z >= 0`` with ``w = M z + q >= 0`` and ``w^T z = 0``.

All problems of a batch pivot in lockstep on one contiguous tableau ``(B, n, 2n+2)`` with columns
``[w (n) | z (n) | z0 | rhs]``, each with its own alive mask; finished problems are frozen (their
rank-1 update is multiplied by 0) and the tableau is compacted only when fewer than half of its
problems are still pivoting. Covering vector ``d = 1``.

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

Returned ``z, w`` are in the dtype/device of the inputs; ``status`` / ``pivots`` / ``basis`` are int64.
Nothing raises inside the batch: non-finite data or inconsistent shapes give status INVALID (NaN
z, w). Only inputs whose batch size cannot be determined raise ``ValueError``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import IntEnum

import torch

__all__ = ["LCPStatus", "LemkeResult", "lemke", "basis_solve", "lcp_residuals"]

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


def basis_solve(M: torch.Tensor, q: torch.Tensor, basis: torch.Tensor, tol: float | None = None):
    """Solve the basis system of complementary bases at once.

    Args: M (B, n, n), q (B, n), basis (B, n) int64 (entries ``-1`` or invalid rows -> not ok).
    Returns: ``(z (B, n), w (B, n), ok (B,))`` where ok means the basis system was solved cleanly and
    the basic values are ``>= -tol * scale`` (a certified LCP solution, up to rounding).
    """
    B, n, _ = M.shape
    if tol is None:
        tol = _tols(M.dtype)[2]
    valid = _valid_basis(basis, n)
    bas = torch.where(valid[:, None], basis, torch.arange(n, device=M.device).expand(B, n))
    G = _full_G(M)
    GB = G.gather(2, bas[:, None, :].expand(B, n, n))
    x, info = torch.linalg.solve_ex(GB, q)
    scale = torch.maximum(M.abs().amax((1, 2)), q.abs().amax(1)).clamp_min(torch.finfo(M.dtype).tiny)
    vals = torch.zeros((B, 2 * n + 1), dtype=M.dtype, device=M.device).scatter_(1, bas, x)
    z, w = vals[:, n : 2 * n], vals[:, :n]
    res = (torch.einsum("bij,bj->bi", M, z) + q - w).abs().amax(1)
    ok = (
        valid
        & (info == 0)
        & torch.isfinite(x).all(1)
        & ((x >= -tol * scale[:, None]).all(1))
        & (res <= tol * scale * (1.0 + z.abs().amax(1)))
    )
    return z, w, ok


def _lexico_pick(T: torch.Tensor, col: torch.Tensor, cand: torch.Tensor, n: int, tie: float,
                 inf: torch.Tensor) -> torch.Tensor:
    """Lexicographic min over candidate rows of ``B^-1[i, :] / col_i`` (sub-batch). Returns row (k,)."""
    L = (T[:, :, :n] / col[:, :, None]).masked_fill_(~cand[:, :, None], inf)  # (k, n, n)
    for c in range(n):
        v = L[:, :, c]
        keep = v <= v.amin(1, keepdim=True) + tie
        L.masked_fill_(~keep[:, :, None], inf)
        cand = cand & keep
        if c % 2 == 1 and bool((cand.sum(1) <= 1).all()):
            break
    return cand.to(torch.int8).argmax(1)


def lemke(
    M: torch.Tensor,
    q: torch.Tensor,
    *,
    max_pivots: int | None = None,
    reg: float | torch.Tensor | None = None,
    warm_basis: torch.Tensor | None = None,
    refine: bool = False,
) -> LemkeResult:
    """Solve ``B`` LCPs ``w = M z + q`` by Lemke's method, batched.

    Args:
        M: (B, n, n), q: (B, n), any device, float32/float64.
        max_pivots: per-problem pivot cap (default ``max(50, 10 n)``), counting the z0 pivot.
        reg: optional ``reg * I`` added to every M (float or (B,) tensor).
        warm_basis: (B, n) int64 complementary bases from an earlier :func:`lemke` (rows of -1 ignored).
        refine: recompute z, w of pivoted problems from their final basis by a batched solve (slower;
            worth it in float32).

    Returns:
        LemkeResult; status SOLVED / RAY (secondary ray: no blocking row) / MAX_PIVOTS / INVALID.
    """
    if not isinstance(M, torch.Tensor) or not isinstance(q, torch.Tensor) or M.dim() < 1:
        raise ValueError(f"lemke: M and q must be torch tensors with a batch dim, got {type(M)}, {type(q)}")
    B = int(M.shape[0])
    dev = M.device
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
    if max_pivots is None:
        max_pivots = max(50, 10 * n)
    piv_tol, tie_tol, acc_tol = _tols(dt)

    finite = torch.isfinite(M).all(2).all(1) & torch.isfinite(q).all(1)
    scale = torch.maximum(M.abs().amax((1, 2)), q.abs().amax(1))
    scale = torch.where(finite & (scale > 0), scale, torch.ones_like(scale))
    Mn = torch.where(finite[:, None, None], M / scale[:, None, None], torch.zeros_like(M))
    qn = torch.where(finite[:, None], q / scale[:, None], torch.ones_like(q))
    ar_n = torch.arange(n, device=dev)

    # trivial: q >= 0 -> z = 0
    triv = finite & (qn >= 0).all(1)
    todo = finite & ~triv
    z_out[triv] = 0.0
    w_out[triv] = q[triv]
    status[triv] = int(LCPStatus.SOLVED)
    basis_out[triv] = ar_n

    n_warm_pivoted = 0
    if warm_basis is not None and bool(todo.any()):
        idx = todo.nonzero().squeeze(1)
        wb = warm_basis[idx].to(torch.int64)
        zw, ww, okw = basis_solve(Mn[idx], qn[idx], wb, acc_tol)
        acc = idx[okw]
        z_out[acc] = zw[okw]
        w_out[acc] = ww[okw] * scale[acc, None]
        status[acc] = int(LCPStatus.SOLVED)
        basis_out[acc] = wb[okw]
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
        _pivot_batch(Mn[idx], qn[idx], idx, n, max_pivots, piv_tol, tie_tol, z_out, w_out, status,
                     pivots, basis_out, scale)
        # re-solve solved problems from their final basis (accuracy), where that is clean
        sol = idx[status[idx] == int(LCPStatus.SOLVED)]
        if refine and sol.numel() > 0:
            zs, ws, oks = basis_solve(Mn[sol], qn[sol], basis_out[sol], acc_tol)
            good = sol[oks]
            z_out[good] = zs[oks]
            w_out[good] = ws[oks] * scale[good, None]
    return LemkeResult(z_out, w_out, status, pivots, basis_out)


def _pivot_batch(Mn, qn, idx, n, max_pivots, piv_tol, tie_tol, z_out, w_out, status, pivots, basis_out, scale,
                 T0=None, basis0=None):
    """Lemke on the sub-batch ``idx`` (all with some rhs < 0), cold from ``[I, -M, -1, q]`` or from a given
    tableau ``T0 (Ba, n, 2n+2)`` with basis ``basis0``; writes results in place."""
    Ba = int(idx.numel())
    W = 2 * n + 2
    if T0 is None:
        dev, dt = Mn.device, Mn.dtype
        T = torch.empty((Ba, n, W), dtype=dt, device=dev)
        T[:, :, :n] = torch.eye(n, dtype=dt, device=dev)
        T[:, :, n : 2 * n] = -Mn
        T[:, :, 2 * n] = -1.0
        T[:, :, 2 * n + 1] = qn
        basis = torch.arange(n, device=dev).repeat(Ba, 1)
    else:
        T, basis = T0, basis0.clone()
        dev, dt = T.device, T.dtype
        qn = T[:, :, W - 1]
    z0id = 2 * n
    inf = torch.tensor(torch.inf, dtype=dt, device=dev)
    SOLVED, RAY = int(LCPStatus.SOLVED), int(LCPStatus.RAY)

    # first pivot: z0 enters at the last most-negative q_i (lexico-positive start); z0 then stays in
    # that row until it leaves (which ends the solve)
    qmin = qn.amin(1, keepdim=True)
    candq = qn <= qmin + tie_tol * (1.0 + qmin.abs())
    z0r = (n - 1) - candq.flip(1).to(torch.int8).argmax(1)
    r = z0r
    enter = torch.full((Ba,), z0id, dtype=torch.int64, device=dev)
    alive = torch.ones((Ba,), dtype=torch.bool, device=dev)
    npiv = torch.zeros((Ba,), dtype=torch.int64, device=dev)
    stat = torch.full((Ba,), int(LCPStatus.MAX_PIVOTS), dtype=torch.int64, device=dev)
    gidx = idx.clone()  # global ids of the rows of T
    ar = torch.arange(Ba, device=dev)
    done = torch.zeros_like(alive)

    def flush(sel: torch.Tensor) -> None:
        g = gidx[sel]
        bas = basis[sel]
        rhs = T[sel, :, W - 1]
        vals = torch.zeros((g.numel(), 2 * n + 1), dtype=dt, device=dev).scatter_(1, bas, rhs)
        z_out[g] = vals[:, n : 2 * n]
        w_out[g] = vals[:, :n] * scale[g, None]
        st = stat[sel]
        status[g] = st
        pivots[g] = npiv[sel]
        basis_out[g] = torch.where((st == SOLVED)[:, None], bas, torch.full_like(bas, -1))

    for it in range(max_pivots):
        col = T[ar, :, enter]  # (Ba, n) entering column
        if it > 0:
            pos = col > piv_tol
            ratio = torch.where(pos, T[:, :, W - 1].clamp_min(0.0).div_(col), inf)
            rmin = ratio.amin(1, keepdim=True)
            cand = ratio <= rmin.mul(1.0 + tie_tol).add_(tie_tol)  # inf rows never pass (rmin finite)
            ray = torch.isinf(rmin.squeeze(1)).logical_and_(alive)
            if bool(ray.any()):
                stat.masked_fill_(ray, RAY)
                alive = alive & ~ray
                cand &= alive[:, None]
            hasz0 = cand.gather(1, z0r[:, None]).squeeze(1)
            r = torch.where(hasz0, z0r, cand.to(torch.int8).argmax(1))
            ties = alive & ~hasz0 & (cand.sum(1) > 1)
            if bool(ties.any()):
                sub = ties.nonzero().squeeze(1)
                r[sub] = _lexico_pick(T[sub], col[sub], cand[sub], n, tie_tol, inf)
            done = alive & hasz0
        # pivot on (r, enter): T -= coef (x) prow with coef = col, coef[r] = col[r] - 1
        pr = col[ar, r]
        prow = T[ar, r].div_(torch.where(alive, pr, torch.ones_like(pr))[:, None])  # (Ba, W)
        col[ar, r] = pr - 1.0
        col.mul_(alive[:, None])
        T.addcmul_(col[:, :, None], prow[:, None, :], value=-1.0)
        leaving = basis[ar, r]
        basis[ar, r] = torch.where(alive, enter, leaving)
        npiv += alive
        if it > 0:
            stat.masked_fill_(done, SOLVED)
            alive = alive & ~done
        enter = torch.where(leaving < n, leaving + n, leaving - n)
        n_alive = int(alive.sum())
        if n_alive == 0:
            break
        if n_alive * 2 < T.shape[0] and T.shape[0] > 32:
            flush(~alive)
            keep = alive.nonzero().squeeze(1)
            T = T[keep]
            basis, enter, npiv, stat, gidx, z0r = (x[keep] for x in (basis, enter, npiv, stat, gidx, z0r))
            alive = torch.ones((keep.numel(),), dtype=torch.bool, device=dev)
            ar = torch.arange(keep.numel(), device=dev)
    flush(torch.ones_like(alive))
    nbad = int((stat != SOLVED).sum())
    if nbad:
        log.info("lemke: %d of %d pivoted problems not solved (RAY/MAX_PIVOTS)", nbad, Ba)

"""Safety check of a plan with the exact scale alpha* and the fallback trajectories.

Check (every plan, before it reaches the vehicle):

1. Pre-filter (vectorised over all (part i, obstacle j, step t)): two lower bounds on alpha*, from the
   separating planes given by the obstacle's faces and by the part's faces (the support function of the part
   along each obstacle normal, and of the obstacle along each part normal). A triple whose bound is at least
   ``1 + margin + prefilter_slack`` is certainly safe and is not looked at again.
2. The remaining triples get the exact alpha* (design.md section 3): ``min alpha s.t. A_i x <= alpha b_i,
   C_j (R_t x + rho_ti) <= d_j``. All of them go into **one** block-diagonal LP solved by HiGHS (the LPs are
   separable, so the minimiser of the sum is the minimiser of every block); that is exact (simplex) and avoids
   one solver call per triple. Tested against :func:`flightstack.collision.min_scale`.

A plan is safe when ``alpha* >= 1 + margin`` for every part, obstacle and predicted step ``t = 1..T`` (step 0 is
the measured state; its alpha* is reported but no plan can change it).

Building blocks of the fallback chain (:mod:`flightstack.planners.fallback`): the previous plan's inputs shifted
(:func:`shifted_inputs`) and rolled out from the current state (:func:`rollout_np`), and a braking trajectory
(:func:`brake_trajectory`: decelerate to hover along the current heading with the model's tilt/thrust limits).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
import torch
from scipy.optimize import linprog

from flightstack.geometry import Polytope
from flightstack.models import QuadrotorModel

logger = logging.getLogger(__name__)

__all__ = [
    "PartsPack",
    "ObstaclePack",
    "SafetyReport",
    "scale_lower_bound",
    "sphere_lower_bound",
    "exact_min_scale_triples",
    "sat_min_scale_triples",
    "edge_directions",
    "check_trajectory",
    "brake_inputs",
    "brake_trajectory",
    "shifted_inputs",
    "rollout_np",
]


_EDGE_CACHE: dict[int, tuple[Polytope, np.ndarray]] = {}
_EDGE_CACHE_MAX = 4096


def edge_directions(poly: Polytope, tol: float = 1e-9) -> np.ndarray:
    """Distinct edge directions (up to sign) of a polytope, unit rows ``(E, 3)`` (in its own frame).

    Cached per Polytope object (they are immutable); the cache holds a reference so ids are not reused.
    """
    hit = _EDGE_CACHE.get(id(poly))
    if hit is not None and hit[0] is poly:
        return hit[1]
    E = _edge_directions(poly, tol)
    if len(_EDGE_CACHE) >= _EDGE_CACHE_MAX:
        _EDGE_CACHE.clear()
    _EDGE_CACHE[id(poly)] = (poly, E)
    return E


def _edge_directions(poly: Polytope, tol: float) -> np.ndarray:
    V = np.asarray(poly.vertices())
    act = np.abs(V @ np.asarray(poly.A).T - np.asarray(poly.b)[None, :]) <= tol * max(1.0, float(np.abs(V).max()))
    shared = act.astype(np.int64) @ act.T.astype(np.int64)  # (nv, nv) faces shared by two vertices
    iu, ju = np.nonzero(np.triu(shared >= 2, 1))
    dirs: list[np.ndarray] = []
    for a, b in zip(iu, ju, strict=True):
        e = V[b] - V[a]
        nrm = np.linalg.norm(e)
        if nrm <= 1e-12:
            continue
        e = e / nrm
        if not any(abs(float(e @ f)) > 1.0 - 1e-9 for f in dirs):
            dirs.append(e)
    return np.array(dirs) if dirs else np.zeros((1, 3))


_LP_CHUNK = 48


def _pad_rows(rows: list[np.ndarray]) -> np.ndarray:
    k = max(r.shape[0] for r in rows)
    out = np.empty((len(rows), k) + rows[0].shape[1:])
    for i, r in enumerate(rows):
        out[i, : r.shape[0]] = r
        out[i, r.shape[0] :] = r[-1]
    return out


@dataclass(frozen=True)
class PartsPack:
    """Robot parts as padded arrays (body frame). ``A (N, nr, 3)``, ``b (N, nr)`` relative to the part centres
    (``b > 0``), ``centers (N, 3)``, ``verts (N, nv, 3)`` vertices relative to the centres."""

    A: np.ndarray
    b: np.ndarray
    centers: np.ndarray
    verts: np.ndarray
    edges: np.ndarray
    names: tuple[str, ...]

    @staticmethod
    def from_parts(parts: Sequence[Polytope], n_faces: int | None = None) -> PartsPack:
        if len(parts) == 0:
            raise ValueError("parts: expected at least one robot part, got none")
        parts = [p.as_robot_part() for p in parts]
        nr = n_faces or max(p.n_faces for p in parts)
        A = _pad_rows([np.asarray(p.A) for p in parts])
        b = _pad_rows([np.asarray(p.b_rel) for p in parts])
        if A.shape[1] < nr:
            A = np.concatenate([A, np.repeat(A[:, -1:], nr - A.shape[1], 1)], 1)
            b = np.concatenate([b, np.repeat(b[:, -1:], nr - b.shape[1], 1)], 1)
        centers = np.stack([np.asarray(p.center) for p in parts])
        verts = _pad_rows([np.asarray(p.vertices()) - np.asarray(p.center) for p in parts])
        edges = _pad_rows([edge_directions(p) for p in parts])
        return PartsPack(A, b, centers, verts, edges, tuple(p.name for p in parts))

    @property
    def n(self) -> int:
        return int(self.A.shape[0])


@dataclass(frozen=True)
class ObstaclePack:
    """Obstacles as padded arrays (world). ``C (M, no, 3)``, ``d (M, no)``, ``verts (M, nw, 3)``,
    ``edges (M, E, 3)`` edge directions."""

    C: np.ndarray
    d: np.ndarray
    verts: np.ndarray
    edges: np.ndarray
    # moving obstacles: obstacle j at time sample s is translated by trans[s, j] (S, M, 3), where the S samples are
    # the leading axis of the poses (R (S, 3, 3), p (S, 3)) given to the functions below; None = static
    trans: np.ndarray | None = None

    def with_translations(self, trans: np.ndarray | None) -> ObstaclePack:
        """The same obstacles translated per time sample by ``trans (S, M, 3)`` (None: static)."""
        if trans is not None:
            trans = np.asarray(trans, dtype=float)
            if trans.ndim != 3 or trans.shape[1:] != (self.m, 3):
                raise ValueError(f"trans: expected shape (S, {self.m}, 3), got {trans.shape}")
            if not np.all(np.isfinite(trans)):
                raise ValueError("trans: expected finite translations (m)")
        return replace(self, trans=trans)

    def _trans_for(self, n_t: int) -> np.ndarray | None:
        if self.trans is None:
            return None
        if self.trans.shape[0] != n_t:
            raise ValueError(f"ObstaclePack.trans: {self.trans.shape[0]} time samples, but {n_t} poses were given")
        return self.trans

    @staticmethod
    def from_obstacles(obstacles: Sequence[Polytope], n_faces: int | None = None) -> ObstaclePack:
        if len(obstacles) == 0:
            nf = n_faces or 6
            return ObstaclePack(np.zeros((0, nf, 3)), np.zeros((0, nf)), np.zeros((0, 8, 3)), np.zeros((0, 3, 3)))
        no = max(n_faces or 0, max(o.n_faces for o in obstacles))
        C = _pad_rows([np.asarray(o.A) for o in obstacles])
        d = _pad_rows([np.asarray(o.b) for o in obstacles])
        if C.shape[1] < no:
            C = np.concatenate([C, np.repeat(C[:, -1:], no - C.shape[1], 1)], 1)
            d = np.concatenate([d, np.repeat(d[:, -1:], no - d.shape[1], 1)], 1)
        verts = _pad_rows([np.asarray(o.vertices()) for o in obstacles])
        edges = _pad_rows([edge_directions(o) for o in obstacles])
        return ObstaclePack(C, d, verts, edges)

    @property
    def m(self) -> int:
        return int(self.C.shape[0])


def sphere_lower_bound(parts: PartsPack, obs: ObstaclePack, R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Cheap lower bound on alpha* for every (part, obstacle, step), ``(N, M, T)``: the part scaled by alpha lies in
    the ball of radius ``alpha r_i`` about its centre (``r_i`` its farthest vertex); the obstacle lies in the ball of
    radius ``r_j`` about its vertex mean ``c_j`` and in its axis-aligned bounding box; a ball disjoint from either
    separates, so ``alpha* >= max(|rho - c_j| - r_j, dist(rho, AABB_j)) / r_i`` (the box term is the tight one for
    long, thin obstacles such as walls and poles).
    """
    T = R.shape[0]
    rho = p[:, None, :] + np.einsum("tab,nb->tna", R, parts.centers)  # (T, N, 3)
    r_part = np.linalg.norm(parts.verts, axis=-1).max(-1)  # (N,)
    c = obs.verts.mean(1)  # (M, 3): padding repeats vertices, the mean stays inside the hull
    r_obs = np.linalg.norm(obs.verts - c[:, None], axis=-1).max(-1)  # (M,)
    lo, hi = obs.verts.min(1), obs.verts.max(1)  # (M, 3)
    tr = obs._trans_for(T)
    cw = c[None] if tr is None else c[None] + tr  # (1 or T, M, 3)
    low = lo[None] if tr is None else lo[None] + tr
    high = hi[None] if tr is None else hi[None] + tr
    rel = rho[:, :, None, :]  # (T, N, 1, 3)
    dist = np.linalg.norm(rel - cw[:, None], axis=-1) - r_obs[None, None]  # (T, N, M)
    out = np.maximum(np.maximum(low[:, None] - rel, rel - high[:, None]), 0.0)
    dist = np.maximum(dist, np.sqrt((out * out).sum(-1)))
    lb = np.maximum(dist, 0.0) / np.maximum(r_part, 1e-12)[None, :, None]
    return lb.transpose(1, 2, 0)


def _face_bound_triples(parts: PartsPack, obs: ObstaclePack, R: np.ndarray, p: np.ndarray, i: np.ndarray,
                        j: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The face-plane bound of :func:`scale_lower_bound` for the triples ``(i, j, t)`` only, ``(k,)``."""
    Rt = R[t]  # (k, 3, 3)
    rho = p[t] + np.einsum("kab,kb->ka", Rt, parts.centers[i])  # (k, 3)
    C, d, W = obs.C[j], obs.d[j], obs.verts[j]  # (k, no, 3), (k, no), (k, nw, 3)
    tr = obs._trans_for(R.shape[0])
    if tr is not None:
        shift = tr[t, j]  # (k, 3)
        d = d + np.einsum("kfa,ka->kf", C, shift)
        W = W + shift[:, None]
    Vw = np.einsum("kab,kvb->kva", Rt, parts.verts[i])  # (k, nv, 3)
    h = -np.einsum("kva,kfa->kfv", Vw, C).min(-1)  # (k, no)
    gap = np.einsum("kfa,ka->kf", C, rho) - d
    lb_obs = (gap / np.maximum(h, 1e-12)).max(-1)
    Aw = np.einsum("kab,kfb->kfa", Rt, parts.A[i])  # (k, nr, 3)
    AW = np.einsum("kwa,kfa->kfw", W, Aw).min(-1)  # (k, nr)
    proj = (AW - np.einsum("kfa,ka->kf", Aw, rho)) / parts.b[i]
    return np.maximum(np.maximum(lb_obs, proj.max(-1)), 0.0)


def scale_lower_bound(parts: PartsPack, obs: ObstaclePack, R: np.ndarray, p: np.ndarray,
                      need_below: float | None = None) -> np.ndarray:
    """Lower bound on alpha* for every (part, obstacle, step): ``(N, M, T)`` for ``R (T,3,3)``, ``p (T,3)``.

    Obstacle face k separates the part scaled by alpha iff ``c_k^T rho - alpha h_k >= d_k`` with
    ``h_k = max_v -c_k^T R v`` (v the part's vertices about its centre); part face a separates iff
    ``min_w a^T R^T (w - rho) >= alpha b_a`` (w the obstacle's vertices). Either gives alpha* >= ratio.
    Two matrix products over all (face, vertex) pairs, no Python loop.

    ``need_below``: the caller only needs to know which triples are below this value. The cheap
    :func:`sphere_lower_bound` settles the others (measured: 98.6 % of the triples at M = 32 in a corridor,
    0.2 ms instead of 4.4 ms for the full grid) and the face bound is computed for the rest only; every entry is
    still a valid lower bound, and the entries below ``need_below`` are the face bound's.
    """
    if need_below is not None:
        lb = sphere_lower_bound(parts, obs, R, p)
        cand = np.argwhere(lb < need_below)
        if cand.shape[0]:
            i, j, t = cand[:, 0], cand[:, 1], cand[:, 2]
            lb[i, j, t] = np.maximum(lb[i, j, t], _face_bound_triples(parts, obs, R, p, i, j, t))
        return lb
    T, N, M = R.shape[0], parts.n, obs.m
    no, nv = obs.C.shape[1], parts.verts.shape[1]
    rho = p[:, None, :] + np.einsum("tab,nb->tna", R, parts.centers)  # (T, N, 3)
    # obstacle faces: c . (R v) for all vertices v (leading axis, so the min is an elementwise reduction)
    Vw = np.einsum("tab,nvb->vtna", R, parts.verts).reshape(-1, 3)  # (nv*T*N, 3)
    CV = (Vw @ obs.C.reshape(-1, 3).T).reshape(nv, T, N, M, no)
    h = -CV.min(0)  # (T, N, M, no)
    gap = (rho.reshape(-1, 3) @ obs.C.reshape(-1, 3).T).reshape(T, N, M, no) - obs.d[None, None]
    tr = obs._trans_for(T)
    if tr is not None:  # moving: d_j(t) = d_j + C_j tau_jt
        gap = gap - np.einsum("mfa,tma->tmf", obs.C, tr)[:, None]
    lb_obs = (gap / np.maximum(h, 1e-12)).max(-1).transpose(1, 2, 0)  # (N, M, T)
    # part faces: a_world . (w - rho) for all obstacle vertices w (leading axis)
    Aw = np.einsum("tab,nkb->tnka", R, parts.A)  # (T, N, nr, 3)
    Wt = obs.verts.transpose(1, 0, 2)  # (nw, M, 3)
    AW = np.einsum("wma,tnka->wtnkm", Wt, Aw, optimize=True).min(0)  # (T, N, nr, M)
    if tr is not None:  # vertices w + tau_jt
        AW = AW + np.einsum("tnka,tma->tnkm", Aw, tr)
    Ar = np.einsum("tnka,tna->tnk", Aw, rho)  # (T, N, nr)
    proj = (AW - Ar[..., None]) / parts.b[None, :, :, None]
    lb_part = proj.max(2).transpose(1, 2, 0)  # (N, M, T)
    return np.maximum(np.maximum(lb_obs, lb_part), 0.0)


def sat_min_scale_triples(
    parts: PartsPack,
    obs: ObstaclePack,
    R: np.ndarray,
    p: np.ndarray,
    triples: np.ndarray,
) -> np.ndarray:
    """alpha* for triples ``(k, 3)`` of (part, obstacle, step) by the separating-axis theorem, vectorised.

    Scaling the part about its centre does not change its face normals or edge directions, so at
    ``alpha < alpha*`` some axis among {obstacle face normals, part face normals, cross products of a part
    edge and an obstacle edge} separates; each axis n gives the largest separating scale
    ``(min_w n^T w - n^T rho) / max_v n^T R v`` (and the same for -n). The maximum over the axes is alpha*
    (exactly, up to rounding); every single axis is a valid lower bound. Returns ``(k,)``, clipped at 0.
    """
    triples = np.asarray(triples, dtype=np.int64).reshape(-1, 3)
    k = triples.shape[0]
    if k == 0:
        return np.zeros(0)
    i, j, t = triples[:, 0], triples[:, 1], triples[:, 2]
    Rt = R[t]  # (k, 3, 3)
    rho = p[t] + np.einsum("kab,kb->ka", Rt, parts.centers[i])  # (k, 3)
    Vw = np.einsum("kab,kvb->kva", Rt, parts.verts[i])  # (k, nv, 3) part vertices about rho, world dirs
    W = obs.verts[j]  # (k, nw, 3)
    tr = obs._trans_for(R.shape[0])
    if tr is not None:
        W = W + tr[t, j][:, None, :]
    ep = np.einsum("kab,keb->kea", Rt, parts.edges[i])  # (k, Ep, 3)
    eo = obs.edges[j]  # (k, Eo, 3)
    cross = np.cross(ep[:, :, None, :], eo[:, None, :, :]).reshape(k, -1, 3)
    nc = np.linalg.norm(cross, axis=-1, keepdims=True)
    ok = nc[..., 0] > 1e-9
    cross = np.where(ok[..., None], cross / np.maximum(nc, 1e-300), 0.0)
    Aw = np.einsum("kab,kfb->kfa", Rt, parts.A[i])  # part face normals in the world
    axes = np.concatenate([obs.C[j], Aw, cross], axis=1)  # (k, n_ax, 3)
    valid = np.concatenate([np.ones((k, obs.C.shape[1] + parts.A.shape[1]), bool), ok], axis=1)
    pw = np.einsum("kna,kwa->knw", axes, W)  # obstacle projections
    pv = np.einsum("kna,kva->knv", axes, Vw)  # part projections (about rho)
    pr = np.einsum("kna,ka->kn", axes, rho)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_pos = (pw.min(-1) - pr) / pv.max(-1)  # part on the low side of n
        r_neg = (pr - pw.max(-1)) / (-pv.min(-1))  # part on the high side
    r = np.maximum(np.where(valid, r_pos, -np.inf), np.where(valid, r_neg, -np.inf))
    r = np.where(np.isfinite(r), r, -np.inf)
    return np.maximum(r.max(-1), 0.0)


def exact_min_scale_triples(
    parts: PartsPack,
    obs: ObstaclePack,
    R: np.ndarray,
    p: np.ndarray,
    triples: np.ndarray,
) -> np.ndarray:
    """Exact alpha* for the triples ``(k, 3)`` of (part i, obstacle j, step t), one block-diagonal HiGHS LP.

    Variables per block ``(x (3) in part coordinates about its centre, alpha)``; rows ``A_i x - alpha b_i <= 0``
    and ``C_j R_t x <= d_j - C_j rho_ti``. Returns ``alpha (k,)``; NaN where the LP failed (logged).
    """
    triples = np.asarray(triples, dtype=np.int64).reshape(-1, 3)
    k = triples.shape[0]
    if k == 0:
        return np.zeros(0)
    if k > _LP_CHUNK:  # HiGHS time grows faster than linearly with the block count
        return np.concatenate(
            [exact_min_scale_triples(parts, obs, R, p, triples[a : a + _LP_CHUNK]) for a in range(0, k, _LP_CHUNK)]
        )
    i, j, t = triples[:, 0], triples[:, 1], triples[:, 2]
    nr, no = parts.A.shape[1], obs.C.shape[1]
    rho = p[t] + np.einsum("kab,kb->ka", R[t], parts.centers[i])  # (k, 3)
    top = np.concatenate([parts.A[i], -parts.b[i][:, :, None]], axis=2)  # (k, nr, 4)
    CR = np.einsum("kfa,kab->kfb", obs.C[j], R[t])  # (k, no, 3)
    bot = np.concatenate([CR, np.zeros((k, no, 1))], axis=2)
    blocks = np.concatenate([top, bot], axis=1)  # (k, nr+no, 4)
    dj = obs.d[j]
    tr = obs._trans_for(R.shape[0])
    if tr is not None:
        dj = dj + np.einsum("kfa,ka->kf", obs.C[j], tr[t, j])
    rhs = np.concatenate([np.zeros((k, nr)), dj - np.einsum("kfa,ka->kf", obs.C[j], rho)], axis=1)
    nrow = nr + no
    rows = (np.arange(k)[:, None, None] * nrow + np.arange(nrow)[None, :, None]).repeat(4, 2)
    cols = (np.arange(k)[:, None, None] * 4 + np.arange(4)[None, None, :]).repeat(nrow, 1)
    A_ub = sp.csc_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(k * nrow, 4 * k))
    c = np.tile([0.0, 0.0, 0.0, 1.0], k)
    bounds = np.tile(np.array([[-np.inf, np.inf]] * 3 + [[0.0, np.inf]]), (k, 1))
    res = linprog(c, A_ub=A_ub, b_ub=rhs.ravel(), bounds=bounds, method="highs")
    if res.status != 0:
        logger.warning("exact_min_scale_triples: block LP status %d (%s) for %d triples", res.status, res.message, k)
        if k == 1:
            return np.full(1, np.nan)
        # bisect so that one bad block does not hide the others
        h = k // 2
        lo = exact_min_scale_triples(parts, obs, R, p, triples[:h])
        return np.concatenate([lo, exact_min_scale_triples(parts, obs, R, p, triples[h:])])
    return np.asarray(res.x[3::4], dtype=float)


@dataclass
class SafetyReport:
    """Result of :func:`check_trajectory`.

    Attributes:
        safe: every predicted step ``t >= 1`` has ``alpha* >= 1 + margin``.
        min_alpha: smallest alpha* over parts, obstacles and steps ``1..T`` (inf without obstacles); exact when
            below ``1 + margin + refine_below``, else a certified lower bound.
        alpha_steps: (T+1,) smallest alpha* per step (lower bounds where pre-filtered).
        n_exact: how many triples went to the exact LP.
        worst: (part, obstacle, step) of ``min_alpha`` or None.
        message: human-readable summary.
        floor_margin_m: the smallest height of the lowest body point above the floor over steps ``1..T``
            (:class:`~flightstack.planners.floor.Floor`; inf: no floor tested; negative: below it).
        floor_steps: (T+1,) that margin per step, or None (no floor tested).
        clearance_waived: the supervisor checked against the true obstacles because the vehicle was already inside
            its clearance (:meth:`~flightstack.planners.supervisor.SupervisedPlanner.check`).
    """

    safe: bool
    min_alpha: float
    alpha_steps: np.ndarray
    n_exact: int
    worst: tuple[int, int, int] | None
    message: str
    floor_margin_m: float = math.inf
    floor_steps: np.ndarray | None = None
    clearance_waived: bool = False

    def first_unsafe_step(self, threshold: float) -> int:
        """The first predicted step (``1..T``) with alpha* below ``threshold`` or below the floor; ``T+1`` when
        none."""
        bad = self.alpha_steps[1:] < threshold
        if self.floor_steps is not None:
            bad = bad | (self.floor_steps[1:] < -1e-9)
        idx = np.flatnonzero(bad)
        return int(idx[0]) + 1 if idx.size else int(self.alpha_steps.shape[0])


def check_trajectory(
    parts: PartsPack,
    obs: ObstaclePack,
    model: QuadrotorModel,
    states: np.ndarray,
    margin: float = 0.0,
    prefilter_slack: float = 0.05,
    lp_band: float = 0.02,
    exact_lp: bool = True,
    refine_below: float = 1.0,
    substeps: int = 1,
    translations: np.ndarray | None = None,
) -> SafetyReport:
    """alpha* along ``states (T+1, 9)`` for all parts and obstacles.

    Moving obstacles: ``translations`` gives obstacle j's translation at each pose, ``(T+1, M, 3)`` at the samples
    (linearly interpolated for the sub-step poses) or ``(T*substeps + 1, M, 3)`` at every checked pose (sample 0,
    then the ``substeps`` poses of each interval, ending at the next sample); each pose is checked against the
    obstacles where they are at that time. None (default): static obstacles (or ``obs.trans`` when set).

    ``substeps > 1`` also checks ``substeps - 1`` poses between consecutive samples, linearly interpolated (position,
    velocity and roll/pitch/yaw, as :meth:`Plan.setpoint_at` interpolates the setpoint the autopilot tracks), so a
    plan cannot clip an obstacle corner between two 0.1 s samples; ``alpha_steps[t]`` is then the minimum over the
    poses in ``(t-1, t]`` and ``worst`` names the step ending that interval.

    Face-plane lower bounds clear most triples (``lb >= 1 + margin + prefilter_slack``); the rest get the
    separating-axis alpha* (exact, vectorised); those with ``alpha* < 1 + margin + lp_band`` (the ones that
    decide the verdict) are re-solved by the exact LP (one block HiGHS call) when ``exact_lp``. The reported
    ``min_alpha`` is exact when it is below ``1 + margin + refine_below``, else a certified lower bound.
    """
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] != 9:
        raise ValueError(f"states: expected shape (T+1, 9), got {states.shape}")
    n_t = states.shape[0]
    if not np.all(np.isfinite(states)):
        return SafetyReport(False, -math.inf, np.full(n_t, -math.inf), 0, None, "plan has non-finite states")
    if obs.m == 0:
        return SafetyReport(True, math.inf, np.full(n_t, math.inf), 0, None, "no obstacles")
    if not (isinstance(substeps, int | np.integer) and substeps >= 1):
        raise ValueError(f"substeps: {substeps!r}, expected an int >= 1")
    n_fine = (n_t - 1) * substeps + 1
    if translations is not None:
        translations = np.asarray(translations, dtype=float)
        if translations.ndim != 3 or translations.shape[1:] != (obs.m, 3) or translations.shape[0] not in (n_t, n_fine):
            raise ValueError(
                f"translations: expected shape ({n_t}, {obs.m}, 3) or ({n_fine}, {obs.m}, 3), got {translations.shape}"
            )
    if substeps > 1 and n_t > 1:
        w = np.arange(1, substeps + 1, dtype=float) / substeps  # (S,) fractions of each interval, ending at 1
        fine = states[:-1, None, :] + w[None, :, None] * (states[1:, None, :] - states[:-1, None, :])
        fine_states = np.concatenate([states[:1], fine.reshape(-1, 9)], axis=0)
        fine_tr = translations
        if translations is not None and translations.shape[0] == n_t and n_t != n_fine:
            tr = translations
            ft = tr[:-1, None] + w[None, :, None, None] * (tr[1:, None] - tr[:-1, None])  # (T, S, M, 3)
            fine_tr = np.concatenate([tr[:1], ft.reshape(-1, obs.m, 3)], axis=0)
        rep = check_trajectory(parts, obs, model, fine_states, margin, prefilter_slack, lp_band, exact_lp,
                               refine_below, 1, translations=fine_tr)
        a = rep.alpha_steps
        steps = np.concatenate([a[:1], a[1:].reshape(n_t - 1, substeps).min(axis=1)])
        worst = None
        if rep.worst is not None:
            wi, wj, wt = rep.worst
            worst = (wi, wj, 0 if wt == 0 else int(math.ceil(wt / substeps)))
        msg = rep.message
        if worst is not None:
            msg = msg.replace(f"step {rep.worst[2]} ", f"step {worst[2]} ")
        msg += f" [{substeps} poses per step]"
        return SafetyReport(rep.safe, rep.min_alpha, steps, rep.n_exact, worst, msg)
    if translations is not None:
        obs = obs.with_translations(translations)
    st = torch.as_tensor(states, dtype=torch.float64)
    R = model.rotation(st).numpy()
    p = states[:, 0:3]
    thr = 1.0 + margin
    # only the triples below thr + refine_below can decide the verdict or the reported minimum
    alpha = scale_lower_bound(parts, obs, R, p, need_below=thr + max(prefilter_slack, refine_below))  # (N,M,T+1)
    trip = np.argwhere(alpha < thr + prefilter_slack)
    n_lp = 0
    if trip.shape[0]:
        a_sat = sat_min_scale_triples(parts, obs, R, p, trip)
        alpha[trip[:, 0], trip[:, 1], trip[:, 2]] = a_sat
        near = a_sat < thr + lp_band
        if exact_lp and bool(near.any()):
            tl = trip[near]
            ex = exact_min_scale_triples(parts, obs, R, p, tl)
            ex = np.where(np.isnan(ex), -math.inf, ex)  # a failed LP counts as unsafe
            alpha[tl[:, 0], tl[:, 1], tl[:, 2]] = ex
            n_lp = int(tl.shape[0])
    # make the reported minimum exact where it matters (below 1 + margin + refine_below): every triple whose lower
    # bound is under the current minimum gets its separating-axis value (one pass suffices: the minimum only drops)
    exact = np.zeros(alpha.shape, bool)
    exact[trip[:, 0], trip[:, 1], trip[:, 2]] = True
    m = float(alpha[:, :, 1:].min()) if n_t > 1 else float(alpha.min())
    if m < thr + refine_below:
        more = np.argwhere(~exact & (alpha < m))
        if more.shape[0]:
            alpha[more[:, 0], more[:, 1], more[:, 2]] = sat_min_scale_triples(parts, obs, R, p, more)
    steps = alpha.min(axis=(0, 1))
    if n_t == 1:
        pred = alpha
        off = 0
    else:
        pred = alpha[:, :, 1:]
        off = 1
    flat = int(np.argmin(pred))
    wi, wj, wt = np.unravel_index(flat, pred.shape)
    min_alpha = float(pred.reshape(-1)[flat])
    safe = bool(min_alpha >= thr)
    worst = (int(wi), int(wj), int(wt) + off)
    msg = (
        f"min alpha* {min_alpha:.4f} at part {worst[0]}, obstacle {worst[1]}, step {worst[2]}"
        f" ({'safe' if safe else 'UNSAFE'}, threshold {thr:.3f}; {trip.shape[0]} near triples, {n_lp} exact LPs)"
    )
    return SafetyReport(safe, min_alpha, steps, n_lp, worst, msg)


# ---------------------------------------------------------------------------------------------- rollouts
def rollout_np(model: QuadrotorModel, s0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """:meth:`QuadrotorModel.rollout_np`: one trajectory in plain numpy, ``s0 (9,)``, ``inputs (T, 4)`` ->
    ``(T+1, 9)``."""
    return model.rollout_np(s0, inputs)


# ---------------------------------------------------------------------------------------------- fallbacks
def brake_inputs(model: QuadrotorModel, s: np.ndarray, decel_mps2: float = 4.0, gain_per_s: float = 2.0) -> np.ndarray:
    """Feedback input (4,) for state ``s (9,)`` that brakes the velocity to zero, holding the heading.

    Desired acceleration ``a = -gain v`` (norm capped at ``decel_mps2``; tilt capped at 90 % of the model's limit),
    thrust vector ``a + g e_z`` mapped to roll/pitch commands of ZYX Euler angles at the current yaw; clipped to
    the model's input bounds.
    """
    s = np.asarray(s, dtype=float)
    a = -gain_per_s * s[3:6]
    nrm = float(np.linalg.norm(a))
    if nrm > decel_mps2:
        a *= decel_mps2 / nrm
    g = model.gravity_mps2
    fz = max(a[2] + g, 0.3 * g)
    fx, fy = a[0], a[1]
    fh = math.hypot(fx, fy)
    max_h = fz * math.tan(0.9 * model.limits.max_tilt_rad)
    if fh > max_h:
        fx, fy = fx * max_h / fh, fy * max_h / fh
    cy, sy = math.cos(s[8]), math.sin(s[8])
    fxb = cy * fx + sy * fy  # thrust vector in the yaw frame
    fyb = -sy * fx + cy * fy
    fn = math.sqrt(fxb**2 + fyb**2 + fz**2)
    u = np.array([math.asin(max(-1.0, min(1.0, -fyb / fn))), math.atan2(fxb, fz), 0.0, fn])
    return np.clip(u, model.u_min, model.u_max)


def brake_trajectory(model: QuadrotorModel, s0: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop braking rollout from ``s0 (9,)``: ``(states (T+1, 9), inputs (T, 4))``."""
    xs = np.empty((horizon + 1, 9))
    us = np.empty((horizon, 4))
    xs[0] = np.asarray(s0, dtype=float)
    for t in range(horizon):
        us[t] = brake_inputs(model, xs[t])
        xs[t + 1] = rollout_np(model, xs[t], us[t : t + 1])[1]
    return xs, us


def shifted_inputs(prev_inputs: np.ndarray, steps: int = 1, tail: np.ndarray | None = None) -> np.ndarray:
    """Previous inputs ``(T, 4)`` shifted by ``steps``; the tail repeats ``tail`` (default the last input)."""
    u = np.asarray(prev_inputs, dtype=float)
    if steps <= 0:
        return u.copy()
    steps = min(steps, u.shape[0])
    last = u[-1] if tail is None else np.asarray(tail, dtype=float)
    return np.concatenate([u[steps:], np.repeat(last[None], steps, 0)], 0)

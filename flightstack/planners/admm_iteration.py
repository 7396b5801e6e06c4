"""The ADMM iteration of the proposed planner (paper section IV): the iterate, its geometry and the three steps.

One ADMM iteration (scaled multipliers ``zeta (N,M,T)``, ``xi (N,M,T,3)``):

1. :meth:`ADMMIteration.dual_update`: the dual QPs ``min 1/2||K^T y + bb||^2`` of the active (i, j, t) at the
   current states, one batched Lemke call (:func:`~flightstack.solvers.dual_lcp.solve_dual_qps`), warm-started from
   the last basis.
2. :meth:`ADMMIteration.state_update`: one SQP step of the state/input NLP: dynamics, ``R(s)`` and ``rho(s)``
   linearised about the current iterate, so ``sigma/2 ||T + zeta||^2 + sigma/2 ||R + xi||^2`` is a quadratic
   ``1/2 s_t^T H_t s_t + g_t^T s_t`` per step (``H_t = sigma sum_ij J^T J``, assembled batched in torch), and one
   sparse piqp QP (set up once, updated in place).
3. :meth:`ADMMIteration.multiplier_update`: ``zeta += T(s, mu, gamma)``, ``xi += R(s, lambda, mu)`` at the new
   states and duals (Gauss-Seidel order as in Boyd et al., which the paper cites).

Stopping (paper): ``sum ||zeta^{k+1} - zeta^k||^2 + ||xi^{k+1} - xi^k||^2 <= eps_pri`` and
``sum ||lambda^{k+1} - lambda^k||^2 + ||mu^{k+1} - mu^k||^2 <= eps_dual`` (over the active triples, and only when
the active set does not grow), an iteration cap and a deadline (``PlanStatus.DEADLINE``).

Active set (``active_alpha``; None = every triple, the paper): only the triples whose exact alpha* at the iterate is
below ``1 + alpha_margin + active_alpha`` enter the dual update and the state QP; the others are strictly feasible
with their multipliers at 0.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from flightstack.collision.dual_qp import DualQPBatch, build_dual_qp
from flightstack.planners.base import STATE_DIM, MovingObstacle, PlanStatus
from flightstack.planners.floor import state_lower_bounds
from flightstack.planners.safety import ObstaclePack, sat_min_scale_triples, scale_lower_bound
from flightstack.planners.supervisor import Scene
from flightstack.solvers.dual_lcp import solve_dual_qps

logger = logging.getLogger(__name__)

__all__ = ["ADMMGeometry", "ADMMIteration", "ADMMState", "ADMMStats", "shift_time"]

@dataclass
class ADMMState:
    """The ADMM iterate (also the warm start kept between MPC steps).

    ``states (T+1, 9)``, ``inputs (T, 4)`` torch; ``lam (N,M,T,nr)``, ``mu (N,M,T,no)``, ``gamma (N,M,T)`` the
    dual-QP solutions (None before the first dual update); ``zeta (N,M,T)``, ``xi (N,M,T,3)`` scaled multipliers;
    ``basis (N*M*T, n)`` Lemke bases (rows -1 = cold); ``keys`` obstacle identities along M.
    """

    states: torch.Tensor
    inputs: torch.Tensor
    zeta: torch.Tensor
    xi: torch.Tensor
    lam: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    gamma: torch.Tensor | None = None
    basis: torch.Tensor | None = None
    keys: tuple[str, ...] = ()
    no: int = 0
    t0_s: float = 0.0
    active: torch.Tensor | None = None  # flat indices of the triples in the ADMM (last dual update)
    active_mask: torch.Tensor | None = None  # (N*M*T,) bool, the hysteresis of the active set
    exit_pending: bool = True  # active_exit_alpha is applied once per plan() call, to the warm start's active set
    # per-iteration caches (the same states and active set serve the dual update and the penalty terms): the states
    # tensor they were computed for and its (R (T, 3, 3), rho (T, N, 3)); the active index tensor and its gathers
    pose_cache: tuple[Any, ...] | None = field(default=None, repr=False)
    flat_cache: tuple[Any, ...] | None = field(default=None, repr=False)
    active_for: torch.Tensor | None = field(default=None, repr=False)  # the states active_mask was computed at



@dataclass
class ADMMGeometry:
    """Tensors of one plan() call: parts (A, b, c) and the selected obstacles (C, d) of ``scene``."""

    A: torch.Tensor  # (N, nr, 3)
    b: torch.Tensor  # (N, nr)
    c: torch.Tensor  # (N, 3)
    C: torch.Tensor  # (M, no, 3)
    d: torch.Tensor  # (T, M, no): offsets at the predicted steps t = 1..T (static obstacles: broadcast view)
    scene: Scene  # the selected obstacles; scene.pack.trans (T, M, 3) their translations at t = 1..T
    inflation_m: float = 0.0  # the largest offset the ADMM adds to the scene's obstacles (on top of the clearance)

    @property
    def obs_pack(self) -> ObstaclePack:
        return self.scene.pack

    @property
    def movers(self) -> tuple[MovingObstacle | None, ...]:
        return self.scene.movers

    @property
    def t0_s(self) -> float:
        return self.scene.t0_s

    def translations(self, t_s: np.ndarray) -> np.ndarray | None:
        """Translations ``(S, M, 3)`` of the obstacles at times ``t_s (S,)`` relative to the state time."""
        return self.scene.translations(t_s)

    @property
    def N(self) -> int:
        return int(self.A.shape[0])

    @property
    def M(self) -> int:
        return int(self.C.shape[0])

    @property
    def nr(self) -> int:
        return int(self.A.shape[1])

    @property
    def no(self) -> int:
        return int(self.C.shape[1])



@dataclass
class ADMMStats:
    dual_s: float = 0.0
    state_s: float = 0.0
    multiplier_s: float = 0.0
    n_lcps: int = 0
    n_lemke_fallback: int = 0
    lemke_pivots: int = 0
    n_warm_hits: int = 0
    n_active_last: int = 0
    history: list[tuple[float, float]] = field(default_factory=list)
    qp_failures: list[str] = field(default_factory=list)


def shift_time(x: torch.Tensor | None, k: int, axis: int) -> torch.Tensor | None:
    """Shift ``x`` by ``k`` steps along ``axis`` (drop the first k, repeat the last)."""
    if x is None or k <= 0:
        return x
    n = x.shape[axis]
    k = min(k, n)
    idx = torch.clamp(torch.arange(n, device=x.device) + k, max=n - 1)
    return x.index_select(axis, idx)



class ADMMIteration:
    """The ADMM steps of :class:`~flightstack.planners.scale_admm.ScaleADMMOptimizer` (a mixin: it holds the
    config, model, state QP and the tensors of the robot parts)."""

    def _admm(
        self,
        it: ADMMState,
        geom: ADMMGeometry,
        s0: torch.Tensor,
        s_ref: np.ndarray,
        stats: ADMMStats,
        deadline_s: float,
        max_iterations: int | None = None,
    ) -> tuple[PlanStatus, int, float, float, str]:
        """The ADMM iterations (dual update -> state update -> multiplier update) on ``it`` in place, until the
        paper's stopping criteria, the iteration cap or the deadline ``deadline_s`` (perf_counter; one more
        iteration is started only when it and the safety check are expected to end before it).
        Returns ``(status, iterations, primal residual, dual residual, failure message or "")``."""
        cfg = self.config
        max_iterations = cfg.max_iterations if max_iterations is None else max_iterations
        status = PlanStatus.MAX_ITERATIONS
        k_done = 0
        r_pri = r_dual = math.nan
        failure = ""
        if geom.M == 0:  # no obstacle in range: one QP is the exact solution of the tracking problem
            ok, msg = self.state_update(it, geom, s0, s_ref, stats, with_collision=False)
            k_done = 1
            r_pri = r_dual = 0.0
            status = PlanStatus.CONVERGED if ok else PlanStatus.FAILED
            failure = "" if ok else msg
        else:
            for k in range(max_iterations):
                t_it = time.perf_counter()
                prev_lam, prev_mu = it.lam, it.mu
                try:
                    self.dual_update(it, geom, stats)
                    ok, msg = self.state_update(it, geom, s0, s_ref, stats, with_collision=True)
                    if ok:
                        r_pri = self.multiplier_update(it, geom, stats)
                except (ValueError, RuntimeError, FloatingPointError) as exc:  # bad numbers: report, never crash
                    ok, msg = False, f"{type(exc).__name__} in ADMM iteration {k + 1}: {exc}"
                    logger.exception("scale_admm: ADMM iteration %d failed", k + 1)
                if not ok:
                    failure = msg
                    break
                if prev_lam is not None and prev_mu is not None:
                    r_dual = float(((it.lam - prev_lam) ** 2).sum() + ((it.mu - prev_mu) ** 2).sum())
                else:
                    r_dual = math.inf
                k_done = k + 1
                stats.history.append((r_pri, r_dual))
                dt_it = time.perf_counter() - t_it
                if self.qp.n_updates > 0:  # not the iteration that set piqp up (one-off cost)
                    self._iter_times.append(dt_it)
                if (k_done >= cfg.min_iterations and r_pri <= cfg.eps_pri and r_dual <= cfg.eps_dual
                        and not self._active_set_grows(it, geom)):
                    status = PlanStatus.CONVERGED
                    break
                # time for one more iteration (this one, or the recent median if that is larger) plus the check
                recent = float(np.median(self._iter_times)) if self._iter_times else dt_it
                reserve = max(recent, dt_it) + self._check_time_s()
                if k_done < max_iterations and time.perf_counter() + reserve > deadline_s:
                    status = PlanStatus.DEADLINE
                    break
        return status, k_done, r_pri, r_dual, failure

    def active_triples(self, it: ADMMState, geom: ADMMGeometry) -> torch.Tensor:
        """Flat indices (B',) into the (N, M, T) grid of the triples that enter the ADMM.

        Paper default (``active_alpha=None``): all N*M*T. Otherwise the triples whose exact alpha* (face bounds,
        then the separating-axis value of :mod:`~flightstack.planners.safety`) at the current states is below
        ``1 + alpha_margin + active_alpha``, plus (``active_hysteresis``) every triple that was active before in this
        plan() call or in the shifted previous one (a growing active set keeps the multipliers accumulating; without
        it the set chatters). The other triples are strictly feasible with their multipliers at 0.
        """
        N, M, T = geom.N, geom.M, self.horizon
        cfg = self.config
        if cfg.active_alpha is not None:
            if it.active_for is it.states and it.active_mask is not None and not it.exit_pending:
                return it.active_mask.nonzero().squeeze(1)  # already computed at these states (_active_set_grows)
            st = it.states.detach().cpu().numpy()
            R = self._pose(it, geom, it.states[1:])[0].detach().cpu().numpy()
            p = st[1:, 0:3]
            # alpha* of the scene's obstacles; inflating by delta lowers a part's alpha* by about delta / its inradius
            thr = 1.0 + cfg.alpha_margin + cfg.active_alpha + geom.inflation_m / self._r_part_min
            alpha = scale_lower_bound(self.parts_pack, geom.obs_pack, R, p, need_below=thr)
            cand = np.argwhere(alpha < thr)
            if cand.shape[0]:
                alpha[cand[:, 0], cand[:, 1], cand[:, 2]] = sat_min_scale_triples(
                    self.parts_pack, geom.obs_pack, R, p, cand
                )
            near = torch.as_tensor((alpha < thr).reshape(-1), device=self.device)
            if cfg.active_hysteresis and it.active_mask is not None and it.active_mask.shape == near.shape:
                kept = it.active_mask
                if cfg.active_exit_alpha is not None and it.exit_pending:  # far from the obstacle again: leaves
                    kept = kept & torch.as_tensor((alpha <= thr + cfg.active_exit_alpha).reshape(-1),
                                                  device=self.device)
                near = near | kept
            it.exit_pending = False
            it.active_mask = near
            it.active_for = it.states
            return near.nonzero().squeeze(1)
        return torch.arange(N * M * T, device=self.device)

    def _active_set_grows(self, it: ADMMState, geom: ADMMGeometry) -> bool:
        """The residuals cover only the active triples: at the states the last iteration produced, do triples that
        were not active come near (they would enter at the next dual update)? Then the iterate has not converged
        (measured in a SITL flight: a warm-started plan "converged" after 1 iteration while its last steps ran into an
        obstacle that no active triple covered, ten ticks in a row, and the vehicle held in FAILSAFE)."""
        if self.config.active_alpha is None or it.active_mask is None:
            return False
        before = it.active_mask.clone()
        self.active_triples(it, geom)  # the set at the current states (what the next dual update would use)
        return bool((it.active_mask & ~before).any())

    def _pose(self, it: ADMMState, geom: ADMMGeometry, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``R (T, 3, 3)`` and the part centres ``rho (T, N, 3)`` of the states ``s (T, 9)``, cached on ``it``."""
        pc = it.pose_cache
        key = (s.data_ptr(), tuple(s.shape), s._version)  # the cache holds s, so its storage cannot be reused
        if pc is None or pc[1] != key:
            pc = (s, key, self.model.rotation(s), self.model.part_centers(s, geom.c))
            it.pose_cache = pc
        return pc[2], pc[3]

    def _flat(self, it: ADMMState, geom: ADMMGeometry, idx: torch.Tensor, s: torch.Tensor):
        """Per-triple data for flat indices ``idx``: ``(i, j, t)``, the gathered ``C_j (B', no, 3)``,
        ``A_i (B', nr, 3)``, ``d_tj (B', no)``, and ``R_t (T, 3, 3)``, ``rho (T, N, 3)`` of the states ``s (T, 9)``.
        Both halves are cached on ``it`` (the states by storage, shape and version, the active set by identity: it is a
        new tensor per dual update), so the dual update and the penalty terms of one iteration share them."""
        R, rho = self._pose(it, geom, s)
        fc = it.flat_cache
        if fc is None or fc[0] is not idx:
            M, T = geom.M, self.horizon
            i = torch.div(idx, M * T, rounding_mode="floor")
            j = torch.div(idx, T, rounding_mode="floor") % M
            t = idx % T
            fc = (idx, i, j, t, geom.C[j], geom.A[i], geom.d[t, j])
            it.flat_cache = fc
        return fc[1:], R, rho

    def dual_update(self, it: ADMMState, geom: ADMMGeometry, stats: ADMMStats) -> None:
        """Step 1: the dual QPs of all active (i, j, t) at the current states, one batched Lemke call."""
        t0 = time.perf_counter()
        N, M, T, nr, no = geom.N, geom.M, self.horizon, geom.nr, geom.no
        n = nr + no + 1
        s = it.states[1:]
        idx = self.active_triples(it, geom)
        it.active = idx
        B = int(idx.numel())
        Bf = N * M * T
        tk = {"dtype": self.dtype, "device": self.device}
        if it.basis is None or tuple(it.basis.shape) != (Bf, n):
            it.basis = torch.full((Bf, n), -1, dtype=torch.int64, device=self.device)
        lam = torch.zeros((Bf, nr), **tk)
        mu = torch.zeros((Bf, no), **tk)
        gamma = torch.zeros((Bf,), **tk)
        zeta_f = it.zeta.reshape(-1)
        xi_f = it.xi.reshape(-1, 3)
        inactive = torch.ones(Bf, dtype=torch.bool, device=self.device)
        inactive[idx] = False
        zeta_f[inactive] = 0.0  # inactive constraints: multipliers reset (their fixed point)
        xi_f[inactive] = 0.0
        if B > 0:
            if Bf == B:  # every triple: the contract builder
                R = self.model.rotation(s)
                rho = self.model.part_centers(s, geom.c)
                batch = build_dual_qp(geom.A, geom.b, geom.C, geom.d, R, rho, it.zeta + self.config.alpha_margin, it.xi)
            else:
                batch = self._subset_batch(it, geom, idx, s)
            sol = solve_dual_qps(
                batch, warm_basis=it.basis[idx], fallback=self.config.lemke_fallback, polish=False
            )
            y = sol.y
            lam[idx] = y[:, :nr]
            mu[idx] = y[:, nr : nr + no]
            gamma[idx] = y[:, nr + no]
            it.basis[idx] = sol.basis
            stats.n_lemke_fallback += int(sol.n_fallback)
            stats.lemke_pivots += int(sol.pivots.sum())
            stats.n_warm_hits += int(((sol.pivots == 0) & (sol.status == 0)).sum())
        it.lam = lam.reshape(N, M, T, nr)
        it.mu = mu.reshape(N, M, T, no)
        it.gamma = gamma.reshape(N, M, T)
        it.no = no
        stats.n_lcps += B
        stats.n_active_last = B
        stats.dual_s += time.perf_counter() - t0

    def _subset_batch(self, it: ADMMState, geom: ADMMGeometry, idx: torch.Tensor, s: torch.Tensor) -> DualQPBatch:
        """The dual QPs (same data as :func:`build_dual_qp`) of the triples ``idx`` only, as a (B', 1, 1) batch."""
        (i, j, t, Cj, Ai, d_tj), R, rho = self._flat(it, geom, idx, s)
        nr, no = geom.nr, geom.no
        n = nr + no + 1
        B = int(idx.numel())
        tk = {"dtype": self.dtype, "device": self.device}
        rho_k = rho[t, i]  # (B, 3)
        K = torch.zeros((B, n, 4), **tk)
        K[:, :nr, 1:] = Ai
        K[:, nr : nr + no, 0] = d_tj - torch.einsum("bof,bf->bo", Cj, rho_k)
        K[:, nr : nr + no, 1:] = torch.einsum("bof,bfg->bog", Cj, R[t])
        K[:, nr + no, 0] = 1.0
        zeta_f = it.zeta.reshape(-1)[idx]
        xi_f = it.xi.reshape(-1, 3)[idx]
        bb = torch.cat([(1.0 + self.config.alpha_margin + zeta_f)[:, None], xi_f], dim=1)
        kappa = torch.zeros((B, n), **tk)
        kappa[:, :nr] = geom.b[i]
        return DualQPBatch(K=K, bb=bb, kappa=kappa, nr=nr, no=no, shape=(B, 1, 1))

    def _residuals_flat(self, it: ADMMState, geom: ADMMGeometry, idx: torch.Tensor, s: torch.Tensor):
        """``T + margin`` (B',) and ``R`` (B', 3) of the active triples at states ``s (T, 9)``, plus the gathered
        data used by the Jacobian."""
        (i, j, t, Cj, Ai, d_tj), R, rho = self._flat(it, geom, idx, s)
        nr, no = geom.nr, geom.no
        lam = it.lam.reshape(-1, nr)[idx]
        mu = it.mu.reshape(-1, no)[idx]
        gamma = it.gamma.reshape(-1)[idx]
        a = torch.einsum("bof,bo->bf", Cj, mu)  # C_j^T mu (world)
        rho_k = rho[t, i]
        T_res = 1.0 + self.config.alpha_margin + (d_tj * mu).sum(-1) - (a * rho_k).sum(-1) + gamma
        R_res = torch.einsum("brf,br->bf", Ai, lam) + torch.einsum("bfg,bf->bg", R[t], a)
        return T_res, R_res, (i, t, a)

    def penalty_terms(self, it: ADMMState, geom: ADMMGeometry) -> tuple[torch.Tensor, torch.Tensor]:
        """The augmented-Lagrangian terms linearised about the current states: ``H (T, 9, 9)``, ``g (T, 9)``.

        Per active (i, j, t), with ``a = C_j^T mu`` (world), the residual ``r = (T + zeta, R + xi)`` (4,) has the
        Jacobian ``J`` (4, 9): ``dT/dp = -a``, ``dT/dtheta_k = -a^T (dR/dtheta_k) c_i``,
        ``dR/dtheta_k = (dR/dtheta_k)^T a``; then ``sigma/2 ||r0 + J (s - s_bar)||^2`` gives
        ``H = sigma J^T J`` and ``g = sigma J^T (r0 - J s_bar)``, summed over (i, j) per step (batched
        ``index_add`` over the steps, no Python loop).
        """
        sig = self.config.sigma
        T = self.horizon
        s = it.states[1:]  # (T, 9)
        idx = it.active
        H = torch.zeros((T, STATE_DIM, STATE_DIM), dtype=s.dtype, device=s.device)
        g = torch.zeros((T, STATE_DIM), dtype=s.dtype, device=s.device)
        if idx is None or idx.numel() == 0:
            return H, g
        T_res, R_res, (i, t, a) = self._residuals_flat(it, geom, idx, s)
        rT = T_res + it.zeta.reshape(-1)[idx]
        rR = R_res + it.xi.reshape(-1, 3)[idx]
        dR = self.model.rotation_jacobian(s)[..., 6:9]  # (T, 3, 3, 3): d R[a, b] / d theta_k
        dRt = dR[t]  # (B, 3, 3, 3)
        drho = torch.einsum("bafk,bf->bak", dRt, geom.c[i])  # d rho / d theta_k (B, 3, 3)
        B = int(idx.numel())
        J = torch.zeros((B, 4, STATE_DIM), dtype=s.dtype, device=s.device)
        J[:, 0, 0:3] = -a
        J[:, 0, 6:9] = -torch.einsum("ba,bak->bk", a, drho)
        J[:, 1:4, 6:9] = torch.einsum("bagk,ba->bgk", dRt, a)
        r0 = torch.cat([rT[:, None], rR], dim=1)  # (B, 4)
        Js = torch.einsum("bai,bi->ba", J, s[t])
        H.index_add_(0, t, sig * torch.einsum("bai,baj->bij", J, J))
        g.index_add_(0, t, sig * torch.einsum("bai,ba->bi", J, r0 - Js))
        return H, g

    def _floor_lower(self) -> np.ndarray | None:
        """The floor's per-step state lower bounds of the call in progress (``Problem.z_min_m``), or None."""
        problem = getattr(self, "_problem", None)
        return state_lower_bounds(getattr(problem, "z_min_m", None))

    def state_update(
        self,
        it: ADMMState,
        geom: ADMMGeometry,
        s0: torch.Tensor,
        s_ref: np.ndarray,
        stats: ADMMStats,
        with_collision: bool = True,
    ) -> tuple[bool, str]:
        """Step 2: one SQP step (linearised dynamics and collision terms) as one piqp QP. Returns (ok, message)."""
        t0 = time.perf_counter()
        # the QP is solved on the CPU in float64: the dynamics are linearised there too (numpy; at T ~ 16 torch's
        # per-operation cost was most of the linearisation's 1.5 ms)
        A, B, c = self.model.linearize_np(it.states[:-1].detach().cpu().double().numpy(),
                                          it.inputs.detach().cpu().double().numpy())
        H = g = None
        if with_collision and it.lam is not None:
            H, g = self.penalty_terms(it, geom)
            H, g = H.detach().cpu().numpy(), g.detach().cpu().numpy()
        u_prev = None
        if self.config.R_du is not None and self._prev_plan is not None:  # the plan the vehicle flies
            u_prev = self._prev_plan.inputs[0]
        res = self.qp.solve(s0.detach().cpu().numpy(), A, B, c, s_ref, H, g, u_prev, s_lower=self._floor_lower())
        ok = res.status == "solved" and bool(np.all(np.isfinite(res.states))) and bool(np.all(np.isfinite(res.inputs)))
        if ok:
            tk = {"dtype": self.dtype, "device": self.device}
            it.states = torch.as_tensor(res.states, **tk)
            it.inputs = torch.as_tensor(res.inputs, **tk)
            msg = ""
        else:
            msg = f"state QP status {res.status} after {res.iterations} piqp iterations"
            stats.qp_failures.append(msg)
        stats.state_s += time.perf_counter() - t0
        return ok, msg

    def multiplier_update(self, it: ADMMState, geom: ADMMGeometry, stats: ADMMStats) -> float:
        """Step 3: ``zeta += T``, ``xi += R`` at the new states; returns the primal residual (paper's sum)."""
        t0 = time.perf_counter()
        idx = it.active
        if idx is None or idx.numel() == 0:
            stats.multiplier_s += time.perf_counter() - t0
            return 0.0
        T_res, R_res, _ = self._residuals_flat(it, geom, idx, it.states[1:])
        zf = it.zeta.reshape(-1)
        xf = it.xi.reshape(-1, 3)
        zf[idx] += T_res
        xf[idx] += R_res
        r = float((T_res * T_res).sum() + (R_res * R_res).sum())
        stats.multiplier_s += time.perf_counter() - t0
        return r


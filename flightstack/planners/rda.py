"""RDA baseline (Han et al. 2023, "RDA: an accelerated collision-free motion planner ..."): ADMM with
distance-based dual SOCPs, one per (robot part, obstacle) over the horizon, solved in a CPU thread pool.

Constraints (signed distance, as OBCA): for part i (body frame ``G_i x <= h_i``) at the pose ``(R_t, p_t)`` and
obstacle j (world ``A_j y <= b_j``), duals ``lam >= 0`` (obstacle faces), ``mu >= 0`` (part faces)::

    I_ijt = (A_j p_t - b_j)^T lam - h_i^T mu - dis >= 0,     H_ijt = G_i^T mu + R_t^T A_j^T lam = 0,
    ||A_j^T lam||_2 <= 1,

with ``dis`` the required distance (``d_min_m``). ADMM with scaled multipliers ``zeta`` (I, one-sided) and
``xi`` (H), penalty ``sigma`` (the paper: 300 for RDA and the proposed method), in RDA's order (primal, dual,
multipliers; the first primal step of an MPC call uses the warm-started duals, none on a cold start):

1. dual step (RDA's "LamMu" problem): for each (i, j) one SOCP over all T steps, parameterised once with cvxpy
   (DPP) and solved by clarabel, in a thread pool (one problem instance per worker thread)::

       min  sigma/2 sum_t neg(I_ijt + zeta_ijt)^2 + sigma/2 sum_t ||H_ijt + xi_ijt||^2
       s.t. ||A_j^T lam_t|| <= 1, lam >= 0, mu >= 0.

   RDA's slack ``z >= 0`` of ``I - dis - z = 0`` does not change that optimum (any ``z`` in ``[0, I + zeta]``);
   it enters only the multiplier update, as ``z = max(0, I + zeta)``: the augmented-Lagrangian method for the
   inequality ``I >= 0`` (scaled multiplier ``zeta <= 0``). The SOCP separates over t, so
   ``socp_grouping="step"`` (one SOCP per (i, j, t)) gives the same solution with more, smaller solves.
2. primal step: one SQP step of the state/input problem with the same tracking cost, linearised model and box
   bounds as the proposed planner (:class:`~flightstack.solvers.state_qp.StateInputQP`), plus
   ``sigma/2 neg(I + zeta)^2`` (exact: I is linear in p; one slack per (i, j, t) with one linear inequality)
   and ``sigma/2 ||H + xi||^2`` (``R(s)`` linearised about the iterate), one sparse piqp QP.
3. multipliers: ``zeta <- zeta + I - z`` (= ``min(0, zeta + I)``), ``xi <- xi + H``.

Stopping as RDA: primal residual ``||(H, I - z)||_2`` and mean dual change ``||d lam||^2 + ||d mu||^2`` over the
(i, j) problems both below ``iter_threshold``, or ``max_iterations``. RDA's adaptive distance variable
(``min_sd <= dis <= max_sd`` with a reward) is fixed at ``d_min_m`` here (the state QP carries no extra
variables). No deadline of its own (as the original). :class:`RDAPlanner` is :class:`RDAOptimizer` under the one
supervisor (:class:`~flightstack.planners.supervisor.SupervisedPlanner`: obstacle selection, reference governor,
exact acceptance check and fallback chain; ``supervision="bare"`` sends the ADMM plan as the original RDA does).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import piqp
import scipy.sparse as sp
import torch

from flightstack.geometry import Polytope
from flightstack.models import QuadrotorModel
from flightstack.params import ParamError, param
from flightstack.planners.base import PlanStatus
from flightstack.planners.baseline_setup import planner_setup
from flightstack.planners.config_fields import config_from_dict
from flightstack.planners.moving import note_snapshots
from flightstack.planners.safety import shifted_inputs
from flightstack.planners.supervisor import Candidate, Problem, SupervisedPlanner, SupervisorConfig
from flightstack.solvers.state_qp import tracking_cost

logger = logging.getLogger(__name__)

__all__ = ["RDAConfig", "RDAOptimizer", "RDAPlanner", "RDADualSOCP", "rda_residuals"]

_DEFAULT_QS = (4.0, 4.0, 4.0, 0.5, 0.5, 0.5, 0.1, 0.1, 0.5)  # = ScaleADMMConfig defaults (same cost)
_DEFAULT_QU = (0.5, 0.5, 0.2, 0.05)


@dataclass(frozen=True)
class RDAConfig(SupervisorConfig):
    """Settings of :class:`RDAPlanner`: the supervisor's (:class:`~flightstack.planners.supervisor.SupervisorConfig`,
    the same defaults as the proposed planner's, so every method flies the same safety net and reference) and the
    optimizer's below."""

    horizon: int = param(16, lo=1, doc="prediction horizon T (steps)")
    dt_s: float = param(0.1, lo=0.0, lo_open=True, unit="s", doc="prediction step")
    sigma: float = param(300.0, lo=0.0, lo_open=True, doc="ADMM penalty on I and H (paper: 300)")
    Q_s: tuple[float, ...] = param(_DEFAULT_QS, lo=0.0, doc="state tracking weights (9)")
    Q_u: tuple[float, ...] = param(_DEFAULT_QU, lo=0.0, doc="input weights from hover (4)")
    Q_terminal: tuple[float, ...] | None = param(None, lo=0.0, doc="terminal state weights (9); None = Q_s")
    d_min_m: float = param(0.05, lo=0.0, unit="m", doc="required signed distance per part and obstacle")
    max_iterations: int = param(5, lo=1, doc="ADMM iteration cap")
    iter_threshold: float = param(0.2, lo=0.0, lo_open=True, doc="RDA's stopping threshold on both residuals")
    threads: int = param(0, lo=0, doc="dual SOCP worker threads; 0 = os.cpu_count()")
    socp_grouping: str = param("horizon", choices=("horizon", "step"),
                               doc="horizon: one SOCP per (part, obstacle); step: per (part, obstacle, step)")
    obstacle_faces: int = param(8, lo=1, doc="obstacles padded to at least this many faces")
    part_faces: int = param(10, lo=1, doc="robot parts padded to at least this many faces")
    state_bounds: bool = param(True, doc="hard speed/tilt bounds of the model")
    warm_start: bool = param(True, doc="warm-start from the previous iterate (shifted, remapped by obstacle)")
    qp_eps_abs: float = param(1e-7, lo=0.0, lo_open=True, doc="piqp absolute tolerance")
    qp_eps_rel: float = param(1e-8, lo=0.0, lo_open=True, doc="piqp relative tolerance")

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, n in (("Q_s", 9), ("Q_u", 4), ("Q_terminal", 9)):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise ParamError(f"RDAConfig.{name}: {v!r}, expected {n} finite weights >= 0")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RDAConfig:
        """Build from a mapping; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _pad(A: np.ndarray, b: np.ndarray, F: int) -> tuple[np.ndarray, np.ndarray]:
    k = A.shape[0]
    if k >= F:
        return A[:F].copy(), b[:F].copy()
    return np.concatenate([A, np.repeat(A[-1:], F - k, 0)]), np.concatenate([b, np.repeat(b[-1:], F - k)])


class RDADualSOCP:
    """RDA's dual problem for one (part, obstacle) over ``K`` steps, cvxpy-parameterised once (DPP), clarabel.

    Variables ``lam (F, K) >= 0``, ``mu (nr, K) >= 0``. Parameters: ``gap (F, K)`` = ``A p_t - b``, ``AR`` list of
    K ``(F, 3)`` = ``A R_t``, ``A (F, 3)``, ``G (nr, 3)``, ``h (nr,)``, ``kz (K,)`` = ``zeta - dis``,
    ``xi (K, 3)``. Objective ``sigma/2 ||neg(I + kz)||^2 + sigma/2 ||H + xi||^2`` (module docstring).
    """

    def __init__(self, F: int, nr: int, K: int, sigma: float) -> None:
        import cvxpy as cp

        self.cp = cp
        self.F, self.nr, self.K = F, nr, K
        self.lam = cp.Variable((F, K), nonneg=True)
        self.mu = cp.Variable((nr, K), nonneg=True)
        self.gap = cp.Parameter((F, K))
        self.AR = [cp.Parameter((F, 3)) for _ in range(K)]
        self.A = cp.Parameter((F, 3))
        self.G = cp.Parameter((nr, 3))
        self.h = cp.Parameter(nr)
        self.kz = cp.Parameter(K)
        self.xi = cp.Parameter((K, 3))
        Im = cp.sum(cp.multiply(self.gap, self.lam), axis=0) - self.h @ self.mu + self.kz
        Hm = cp.vstack([self.G.T @ self.mu[:, t] + self.AR[t].T @ self.lam[:, t] for t in range(K)]) + self.xi
        obj = 0.5 * sigma * cp.sum_squares(cp.neg(Im)) + 0.5 * sigma * cp.sum_squares(Hm)
        self.prob = cp.Problem(cp.Minimize(obj), [cp.norm(self.A.T @ self.lam, 2, axis=0) <= 1])
        self.n_solves = 0

    def solve(self, gap, AR, A, G, h, kz, xi) -> tuple[np.ndarray, np.ndarray, str]:
        """Returns ``lam (F, K)``, ``mu (nr, K)``, cvxpy status."""
        self.gap.value = gap
        for t in range(self.K):
            self.AR[t].value = AR[t]
        self.A.value, self.G.value, self.h.value = A, G, h
        self.kz.value, self.xi.value = kz, xi
        try:
            self.prob.solve(solver=self.cp.CLARABEL)
            status = str(self.prob.status)
        except self.cp.error.SolverError as exc:
            status = f"solver_error: {exc}"
        self.n_solves += 1
        if self.lam.value is None or self.mu.value is None:
            return np.zeros((self.F, self.K)), np.zeros((self.nr, self.K)), status
        return np.maximum(self.lam.value, 0.0), np.maximum(self.mu.value, 0.0), status


@dataclass
class _Iterate:
    states: np.ndarray  # (T+1, 9)
    inputs: np.ndarray  # (T, 4)
    lam: np.ndarray  # (N, M, T, F)
    mu: np.ndarray  # (N, M, T, nr)
    zeta: np.ndarray  # (N, M, T)
    xi: np.ndarray  # (N, M, T, 3)
    z: np.ndarray  # (N, M, T)
    keys: tuple[str, ...] = ()
    t0_s: float = 0.0
    has_duals: bool = False


def rda_residuals(G, h, A, b, R, p, lam, mu, d_min):
    """``I (N, M, T)`` and ``H (N, M, T, 3)`` of the module docstring (numpy).

    ``G (N, nr, 3)``, ``h (N, nr)`` parts (body), ``A (M, F, 3)``, ``b (M, F)`` obstacles, ``R (T, 3, 3)``,
    ``p (T, 3)``, ``lam (N, M, T, F)``, ``mu (N, M, T, nr)``.
    """
    gap = np.einsum("mfa,ta->mtf", A, p) - b[:, None, :]  # (M, T, F)
    Im = np.einsum("mtf,nmtf->nmt", gap, lam) - np.einsum("nr,nmtr->nmt", h, mu) - d_min
    a = np.einsum("mfa,nmtf->nmta", A, lam)  # A^T lam (world)
    Hm = np.einsum("nrc,nmtr->nmtc", G, mu) + np.einsum("tab,nmta->nmtb", R, a)
    return Im, Hm


class RDAOptimizer:
    """RDA MPC (see the module docstring): ``solve(problem, warm) -> Candidate``.

    Args:
        config: :class:`RDAConfig`, a dict of its fields, or None for the defaults.
        parts: robot parts in the body frame (default :func:`~flightstack.geometry.robot.quadrotor_body`).
        model: prediction model (default ``QuadrotorModel(dt_s=config.dt_s)``).
    """

    name = "rda"

    def __init__(
        self,
        config: RDAConfig | dict[str, Any] | None = None,
        parts: list[Polytope] | None = None,
        model: QuadrotorModel | None = None,
    ) -> None:
        setup = planner_setup(RDAConfig, config, parts, model)
        self.config = cfg = setup.config
        self.model = setup.model
        self.dt_s = cfg.dt_s
        self.horizon = cfg.horizon
        self.parts = setup.parts
        self.parts_pack = setup.parts_pack
        self.Q_s, self.Q_u, self.Q_terminal, self.u_hover = setup.Q_s, setup.Q_u, setup.Q_terminal, setup.u_hover
        nr = max(cfg.part_faces, max(p.n_faces for p in self.parts))
        GH = [_pad(np.asarray(p.A), np.asarray(p.b), nr) for p in self.parts]
        self._G = np.stack([g for g, _ in GH])  # (N, nr, 3) body frame
        self._h = np.stack([h for _, h in GH])  # (N, nr)
        self.nr = nr
        self.s_min, self.s_max = self.model.state_bounds()
        if not cfg.state_bounds:
            self.s_min, self.s_max = np.full(9, -np.inf), np.full(9, np.inf)
        self.u_min, self.u_max = self.model.input_bounds()
        self.threads = cfg.threads or (os.cpu_count() or 1)
        self._pool: ThreadPoolExecutor | None = None
        self._local = threading.local()
        self._warm: _Iterate | None = None
        self.last_iterate: _Iterate | None = None

    def reset(self) -> None:
        """Forget the last iterate (compiled SOCPs and the pool are kept)."""
        self._warm = None
        self.last_iterate = None

    def close(self) -> None:
        """Shut the thread pool down."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()

    def solve(self, problem: Problem, warm: _Iterate | None) -> Candidate:
        """The ADMM from the warm start (RDA's order); never raises on solver trouble (``Candidate.failure``).

        Moving obstacles are NOT modelled over the horizon: each is planned around where it is at the state time
        (a snapshot; logged once at INFO)."""
        cfg = self.config
        self._warm = warm
        self._z_min = problem.z_min_m  # the floor (state_update's bounds)
        s0 = problem.s0
        chosen, keys = problem.scene.obstacles, problem.scene.keys
        if any(mv is not None for mv in problem.scene.movers):
            note_snapshots(self.name)
        M = len(chosen)
        F = max([cfg.obstacle_faces] + [o.n_faces for o in chosen])
        AB = [_pad(np.asarray(o.A), np.asarray(o.b), F) for o in chosen]
        A = np.stack([a for a, _ in AB]) if M else np.zeros((0, F, 3))
        b = np.stack([v for _, v in AB]) if M else np.zeros((0, F))
        s_ref = problem.s_ref
        it = self._initial_iterate(s0, problem.t_s, M, F, keys)
        dual_s = state_s = mult_s = 0.0
        n_socps = 0
        socp_fail = 0
        failure = ""
        r_pri = r_dual = 0.0
        k_done = 0
        status = PlanStatus.MAX_ITERATIONS
        for k in range(cfg.max_iterations if M else 1):
            # RDA's order: primal (with the current duals; none on a cold start), duals, multipliers
            t0 = time.perf_counter()
            ok, msg = self.state_update(it, s0, s_ref, A, b)
            state_s += time.perf_counter() - t0
            if not ok:
                failure = msg
                break
            k_done = k + 1
            if not M:
                status = PlanStatus.CONVERGED
                break
            t0 = time.perf_counter()
            lam_prev, mu_prev = it.lam.copy(), it.mu.copy()
            n, nf = self.dual_update(it, A, b)
            n_socps += n
            socp_fail += nf
            dual_s += time.perf_counter() - t0
            r_dual = float((((it.lam - lam_prev) ** 2).sum((2, 3)) + ((it.mu - mu_prev) ** 2).sum((2, 3))).mean())
            t0 = time.perf_counter()
            r_pri = self.multiplier_update(it, A, b)
            mult_s += time.perf_counter() - t0
            if r_pri < cfg.iter_threshold and r_dual < cfg.iter_threshold:
                status = PlanStatus.CONVERGED
                break
        self.last_iterate = it
        inputs = it.inputs.copy()
        with torch.no_grad():
            states = self.model.rollout(torch.tensor(s0), torch.tensor(inputs)).numpy()
        if failure:
            message = f"state QP failed ({failure})"
            status = PlanStatus.FAILED
        else:
            message = f"{status.name.lower()} after {k_done} ADMM iterations (primal {r_pri:.3g}, dual {r_dual:.3g})"
            it.t0_s = problem.t_s
            warm = it if cfg.warm_start else None
        if socp_fail:
            message += f"; {socp_fail} dual SOCPs not solved"
        return Candidate(
            states=states, inputs=inputs, status=status, iterations=k_done, failure=message if failure else "",
            label="RDA plan", summary=f"({message})", message=message,
            residuals={"primal": r_pri, "dual": r_dual},
            timings_s={"dual": dual_s, "state": state_s, "multiplier": mult_s},
            info={"n_socps": n_socps, "socp_failures": socp_fail, "threads": self.threads}, warm=warm,
        )

    # ------------------------------------------------------------------ ADMM steps
    def _socp(self, K: int, F: int) -> RDADualSOCP:
        cache = getattr(self._local, "socps", None)
        if cache is None:
            cache = self._local.socps = {}
        key = (K, F)
        if key not in cache:
            cache[key] = RDADualSOCP(F, self.nr, K, self.config.sigma)
        return cache[key]

    def dual_update(self, it: _Iterate, A: np.ndarray, b: np.ndarray) -> tuple[int, int]:
        """Step 1: the dual SOCPs of all (part, obstacle) pairs at the current states, in the thread pool.

        Returns (number of SOCPs solved, number not solved to optimality)."""
        cfg = self.config
        N, M, T, F = len(self.parts), A.shape[0], self.horizon, A.shape[1]
        S = it.states[1:]
        with torch.no_grad():
            R = self.model.rotation(torch.as_tensor(S)).numpy()  # (T, 3, 3)
        p = S[:, 0:3]
        gap = np.einsum("mfa,ta->mft", A, p) - b[:, :, None]  # (M, F, T)
        AR = np.einsum("mfa,tab->mtfb", A, R)  # (M, T, F, 3)
        kz = it.zeta - cfg.d_min_m  # (N, M, T)
        K = T if cfg.socp_grouping == "horizon" else 1
        jobs = [(i, j, t0) for i in range(N) for j in range(M) for t0 in range(0, T, K)]

        def work(job):
            i, j, t0 = job
            sl = slice(t0, t0 + K)
            prob = self._socp(K, F)
            lam, mu, st = prob.solve(gap[j][:, sl], AR[j, sl], A[j], self._G[i], self._h[i], kz[i, j, sl],
                                     it.xi[i, j, sl])
            return i, j, sl, lam, mu, st

        if self.threads > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="rda-socp")
            results = list(self._pool.map(work, jobs))
        else:
            results = [work(jb) for jb in jobs]
        n_fail = 0
        for i, j, sl, lam, mu, st in results:
            if st not in ("optimal", "optimal_inaccurate"):
                n_fail += 1
                continue  # keep the previous duals of this pair
            it.lam[i, j, sl] = lam.T
            it.mu[i, j, sl] = mu.T
        it.has_duals = True
        Im, _ = self._residuals(it, A, b, it.states)
        it.z = np.maximum(0.0, Im + it.zeta)
        return len(jobs), n_fail

    def _residuals(self, it: _Iterate, A, b, states) -> tuple[np.ndarray, np.ndarray]:
        S = states[1:]
        with torch.no_grad():
            R = self.model.rotation(torch.as_tensor(S)).numpy()
        return rda_residuals(self._G, self._h, A, b, R, S[:, 0:3], it.lam, it.mu, self.config.d_min_m)

    def state_update(self, it: _Iterate, s0, s_ref, A, b) -> tuple[bool, str]:
        """Step 2: one sparse piqp QP over (s_1..s_T, u_0..u_{T-1}, e) (module docstring). Returns (ok, msg)."""
        cfg = self.config
        sig = cfg.sigma
        T, ns, nu = self.horizon, 9, 4
        N, M = it.lam.shape[0], it.lam.shape[1]
        Al, Bl, cl = self.model.linearize_np(it.states[:-1], it.inputs)  # as the proposed planner's state step
        S_bar = it.states[1:]
        Hs = np.zeros((T, ns, ns))
        gs = np.zeros((T, ns))
        use = M > 0 and it.has_duals
        if use:
            with torch.no_grad():
                st = torch.as_tensor(S_bar)
                R = self.model.rotation(st).numpy()
                dR = self.model.rotation_jacobian(st)[..., 6:9].numpy()  # (T, 3, 3, 3) dR[a,b]/dtheta_k
            a = np.einsum("mfa,nmtf->nmta", A, it.lam)  # (N, M, T, 3)
            Hm = np.einsum("nrc,nmtr->nmtc", self._G, it.mu) + np.einsum("tab,nmta->nmtb", R, a)
            r0 = Hm + it.xi  # (N, M, T, 3)
            J = np.einsum("tabk,nmta->nmtbk", dR, a)  # d(R^T a)_b / dtheta_k  (N, M, T, 3, 3)
            th = S_bar[:, 6:9]
            JtJ = np.einsum("nmtbk,nmtbl->tkl", J, J)
            Jr = np.einsum("nmtbk,nmtb->tk", J, r0 - np.einsum("nmtbk,tk->nmtb", J, th))
            Hs[:, 6:9, 6:9] += sig * JtJ
            gs[:, 6:9] += sig * Jr
        # P (upper triangle) and q
        W = np.tile(self.Q_s, (T, 1))
        W[-1] = self.Q_terminal
        nz = T * (ns + nu)
        B = N * M * T if use else 0
        n = nz + B
        blocks = [sp.csc_matrix(np.triu(Hs[t] + np.diag(2.0 * W[t]))) for t in range(T)]
        Pu = sp.block_diag(blocks + [sp.diags(np.tile(2.0 * self.Q_u, T))] + ([sp.identity(B) * sig] if B else []),
                           format="csc")
        q = np.concatenate([(-2.0 * W * s_ref[1:] + gs).ravel(), np.tile(-2.0 * self.Q_u * self.u_hover, T),
                            np.zeros(B)])
        # dynamics: s_{t+1} - A_t s_t - B_t u_t = c_t  (t = 0: A_0 s_0 moved to the right-hand side)
        rows, cols, vals = [], [], []
        for t in range(T):
            r = t * ns + np.arange(ns)
            rows.append(r)
            cols.append(t * ns + np.arange(ns))
            vals.append(np.ones(ns))
            if t > 0:
                ii, jj = np.meshgrid(r, (t - 1) * ns + np.arange(ns), indexing="ij")
                rows.append(ii.ravel())
                cols.append(jj.ravel())
                vals.append(-Al[t].ravel())
            ii, jj = np.meshgrid(r, T * ns + t * nu + np.arange(nu), indexing="ij")
            rows.append(ii.ravel())
            cols.append(jj.ravel())
            vals.append(-Bl[t].ravel())
        Aeq = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(T * ns, n))
        beq = cl.copy()
        beq[0] += Al[0] @ s0
        G = h_l = h_u = None
        if B:
            # e_b >= -(I_b + zeta_b):  a_b^T p_t + e_b >= -k_b,  k_b = I_b - a_b^T p_bar_t + zeta_b
            Im, _ = rda_residuals(self._G, self._h, A, b, R, S_bar[:, 0:3], it.lam, it.mu, cfg.d_min_m)
            kb = Im - np.einsum("nmta,ta->nmt", a, S_bar[:, 0:3]) + it.zeta
            tt = np.broadcast_to(np.arange(T)[None, None, :], (N, M, T)).ravel()
            rb = np.arange(B)
            g_rows = np.concatenate([np.repeat(rb, 3), rb])
            g_cols = np.concatenate([(tt[:, None] * ns + np.arange(3)[None, :]).ravel(), nz + rb])
            g_vals = np.concatenate([a.reshape(-1, 3).ravel(), np.ones(B)])
            G = sp.csc_matrix((g_vals, (g_rows, g_cols)), shape=(B, n))
            h_l = -kb.ravel()
            h_u = np.full(B, np.inf)
        s_lo = np.tile(self.s_min, (T, 1))
        z_min = getattr(self, "_z_min", None)
        if z_min is not None:  # the floor: a lower bound on the height per step
            s_lo[:, 2] = np.maximum(s_lo[:, 2], z_min)
        x_l = np.concatenate([s_lo.ravel(), np.tile(self.u_min, T), np.zeros(B)])
        x_u = np.concatenate([np.tile(self.s_max, T), np.tile(self.u_max, T), np.full(B, np.inf)])
        solver = piqp.SparseSolver()
        solver.settings.verbose = False
        solver.settings.eps_abs = cfg.qp_eps_abs
        solver.settings.eps_rel = cfg.qp_eps_rel
        solver.setup(sp.triu(Pu, format="csc"), q, Aeq, beq.ravel(), G, h_l, h_u, x_l, x_u)
        status = solver.solve()
        if status != piqp.PIQP_SOLVED:
            return False, f"piqp status {status}"
        x = np.asarray(solver.result.x, dtype=float)
        if not np.all(np.isfinite(x)):
            return False, "non-finite QP solution"
        it.states = np.vstack([s0, x[: T * ns].reshape(T, ns)])
        it.inputs = x[T * ns : nz].reshape(T, nu)
        return True, ""

    def multiplier_update(self, it: _Iterate, A, b) -> float:
        """Step 3: ``zeta <- min(0, zeta + I)`` (= ``zeta + I - z``), ``xi <- xi + H`` at the new states; returns the
        primal residual ``||(H, I - z)||``."""
        Im, Hm = self._residuals(it, A, b, it.states)
        it.z = np.maximum(0.0, Im + it.zeta)
        rI = Im - it.z
        it.zeta = it.zeta + rI
        it.xi = it.xi + Hm
        return float(math.sqrt(float((Hm**2).sum() + (rI**2).sum())))

    # ------------------------------------------------------------------ helpers
    def tracking_cost(self, states: np.ndarray, inputs: np.ndarray, s_ref: np.ndarray) -> float:
        return tracking_cost(states, inputs, s_ref, self.Q_s, self.Q_u, self.Q_terminal, self.u_hover)

    def _initial_iterate(self, s0, t_s, M, F, keys) -> _Iterate:
        T, N, nr = self.horizon, len(self.parts), self.nr
        w = self._warm if self.config.warm_start else None
        k = 0 if w is None else int(round((t_s - w.t0_s) / self.dt_s))
        if w is not None and 0 <= k < T:
            U = shifted_inputs(w.inputs, k)
        else:
            U = np.tile(self.u_hover, (T, 1))
            w = None
        with torch.no_grad():
            S = self.model.rollout(torch.as_tensor(s0), torch.as_tensor(U)).numpy()
        it = _Iterate(states=S, inputs=U, lam=np.zeros((N, M, T, F)), mu=np.zeros((N, M, T, nr)),
                      zeta=np.zeros((N, M, T)), xi=np.zeros((N, M, T, 3)), z=np.zeros((N, M, T)), keys=tuple(keys))
        if w is not None and w.lam.shape[3] == F:
            old = {key: jj for jj, key in enumerate(w.keys)}
            idx = np.minimum(np.arange(T) + k, T - 1)
            for j, key in enumerate(keys):
                if key in old:
                    jj = old[key]
                    it.lam[:, j] = w.lam[:, jj][:, idx]
                    it.mu[:, j] = w.mu[:, jj][:, idx]
                    it.zeta[:, j] = w.zeta[:, jj][:, idx]
                    it.xi[:, j] = w.xi[:, jj][:, idx]
            it.has_duals = True
        return it


class RDAPlanner(SupervisedPlanner):
    """The RDA baseline: :class:`RDAOptimizer` under the supervisor (same arguments)."""

    def __init__(
        self,
        config: RDAConfig | dict[str, Any] | None = None,
        parts: list[Polytope] | None = None,
        model: QuadrotorModel | None = None,
    ) -> None:
        opt = RDAOptimizer(config, parts, model)
        super().__init__(opt, rebuild=lambda cfg: RDAPlanner(cfg, opt.parts, opt.model))

    def close(self) -> None:
        """Shut the optimizer's thread pool down."""
        self.optimizer.close()

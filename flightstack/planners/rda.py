"""RDA baseline (Han et al. 2023, "RDA: an accelerated collision-free motion planner ..."), faithful to the
original code (hanruihua/RDA_planner, commit f53b868, ``RDA_planner/rda_solver.py`` and ``mpc.py``; file:line
citations in the config fields and docs/baselines/rda.md): ADMM with distance-based dual SOCPs, one per (robot
part, obstacle) over the horizon, on the nearest ``max_obstacles`` obstacles.

Constraints (signed distance, as OBCA): for part i (body frame ``G_i x <= h_i``) at the pose ``(R_t, p_t)`` and
obstacle j (world ``A_j y <= b_j``), duals ``lam >= 0`` (obstacle faces), ``mu >= 0`` (part faces)::

    I_ijt = (A_j p_t - b_j)^T lam - h_i^T mu - dis_t - z_ijt = 0,  z >= 0,    H_ijt = G_i^T mu + R_t^T A_j^T lam = 0,
    ||A_j^T lam||_2 <= 1,

with RDA's adaptive safety distance ``d_min_m <= dis_t <= d_max_m`` (one per step, shared by every pair), rewarded
by ``-distance_gain * sum_t dis_t`` in the primal cost (``rda_solver.py:1031-1032, 940-947``). ADMM with scaled
multipliers ``zeta`` (I) and ``xi`` (H), penalties ``rho1`` (I, primal step), ``rho1_dual`` (I, dual step: the
original passes 1, ``rda_solver.py:257``), ``rho2`` (H, both steps); ``penalties="paper"`` is one ``sigma = 300``
everywhere. RDA's order per iteration (``rda_solver.py:612-637``):

1. primal step (``rda_solver.py:330-387``): one SQP step of the state/input problem with the same tracking cost,
   linearised model and box bounds as the proposed planner (:class:`~flightstack.solvers.state_qp.StateInputQP`),
   plus ``rho1/2 neg(I + zeta)^2`` (the accelerated form; exact: I is linear in (p, dis), with z and the duals
   fixed; one slack per (i, j, t)), ``rho2/2 ||H + xi||^2`` (``R(s)`` linearised about the iterate) and the
   distance reward over ``dis``: one sparse piqp QP.
2. dual step (RDA's "LamMu" problem, ``rda_solver.py:389-421``): for each (i, j) one SOCP over all T steps,
   ``min rho1_dual/2 sum_t neg(I + zeta)^2 + rho2/2 sum_t ||H + xi||^2`` (:mod:`~flightstack.planners.rda_socp`:
   clarabel on cached problem data, exact face counts), in a thread pool (clarabel releases the GIL). RDA's slack
   ``z >= 0`` is a variable of that problem whose optimum is any value in ``[0, max(0, x)]``, ``x = I + zeta`` at
   ``z = 0``; an interior-point solver (ECOS in the original) returns the centre of that interval (clarabel on the
   original's formulation: ``z / x`` = 0.47-0.52, measured), so we set ``z = max(0, x) / 2``. (The upper end, the
   unique ``z`` of RDA's non-accelerated form, keeps the clearance from ever shrinking: the vehicle stalls in
   front of a far wall.) ``socp_grouping="step"`` (one SOCP per (i, j, t)) gives the same solution with more,
   smaller solves.
3. multipliers (``rda_solver.py:639-690``): ``zeta <- zeta + I - z`` (so ``x / 2`` where ``x > 0``, else ``x``),
   ``xi <- xi + H``.

Stopping as RDA (``rda_solver.py:588-596``): primal residual ``||H||_2`` (``rda_solver.py:687-688``) and the mean
over the (i, j) problems of ``||d lam||^2 + ||d mu||^2 + ||d z||^2`` (``rda_solver.py:783-787, 736-737``) both below
``iter_threshold``, or ``max_iterations``. Fewer obstacles than ``max_obstacles``: the original repeats the last
one (``rda_solver.py:488-490``); ``pad_obstacles`` counts it that many times (a weight; solved once). No deadline
of its own (as the original). :class:`RDAPlanner` is :class:`RDAOptimizer` under the one supervisor
(:class:`~flightstack.planners.supervisor.SupervisedPlanner`: obstacle selection, reference governor, exact
acceptance check and fallback chain; ``supervision="bare"`` sends the ADMM plan as the original RDA does).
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
import torch

from flightstack.geometry import Polytope
from flightstack.models import QuadrotorModel
from flightstack.params import ParamError, param
from flightstack.planners.base import PlanStatus
from flightstack.planners.baseline_setup import planner_setup
from flightstack.planners.config_fields import config_from_dict
from flightstack.planners.moving import note_snapshots
from flightstack.planners.rda_primal import rda_residuals
from flightstack.planners.rda_primal import state_update as primal_state_update
from flightstack.planners.rda_socp import SOLVED, RDADualSOCP
from flightstack.planners.safety import shifted_inputs
from flightstack.planners.supervisor import Candidate, Problem, SupervisedPlanner, SupervisorConfig
from flightstack.solvers.state_qp import tracking_cost

logger = logging.getLogger(__name__)

__all__ = ["PENALTIES", "RDAConfig", "RDAOptimizer", "RDAPlanner", "RDADualSOCP", "rda_residuals"]

_DEFAULT_QS = (4.0, 4.0, 4.0, 0.5, 0.5, 0.5, 0.1, 0.1, 0.5)  # = ScaleADMMConfig defaults (same cost)
_DEFAULT_QU = (0.5, 0.5, 0.2, 0.05)


_ORIG = "RDA_planner f53b868"
# (rho1, rho2, rho1_dual) per named setting
PENALTIES: dict[str, tuple[float, float, float]] = {
    "original": (200.0, 1.0, 1.0),  # rda_solver.py:200-201 (ro1, ro2), rda_solver.py:257 (1 on I in the dual step)
    "paper": (300.0, 300.0, 300.0),  # the paper's sigma = 300 for RDA and the proposed method, every term
}


@dataclass(frozen=True)
class RDAConfig(SupervisorConfig):
    """Settings of :class:`RDAPlanner`: the supervisor's (:class:`~flightstack.planners.supervisor.SupervisorConfig`,
    the same defaults as the proposed planner's, so every method flies the same safety net and reference; except
    ``max_obstacles``, the original's) and the optimizer's below. Citations: hanruihua/RDA_planner, commit f53b868.
    """

    max_obstacles: int = param(
        5, lo=0, doc=f"nearest obstacles per plan ({_ORIG} mpc.py:78 max_obs_num=5; its examples use 3-11)"
    )
    horizon: int = param(16, lo=1, doc="prediction horizon T (steps; the protocol's, the original's is 10, mpc.py:71)")
    dt_s: float = param(0.1, lo=0.0, lo_open=True, unit="s", doc="prediction step (mpc.py:72 sample_time=0.1)")
    penalties: str = param(
        "original",
        choices=tuple(PENALTIES),
        doc="named ADMM penalties: original (rho1=200, rho2=1, 1 on I in the dual step; "
        "rda_solver.py:200-201, 257) or paper (sigma=300 on every term)",
    )
    sigma: float | None = param(
        None, lo=0.0, lo_open=True, doc="one penalty for every term (overrides penalties); None = from penalties"
    )
    rho1: float | None = param(None, lo=0.0, lo_open=True, doc="penalty on I in the primal step; None = penalties")
    rho2: float | None = param(None, lo=0.0, lo_open=True, doc="penalty on H (both steps); None = penalties")
    rho1_dual: float | None = param(None, lo=0.0, lo_open=True, doc="penalty on I in the dual step; None = penalties")
    Q_s: tuple[float, ...] = param(_DEFAULT_QS, lo=0.0, doc="state tracking weights (9)")
    Q_u: tuple[float, ...] = param(_DEFAULT_QU, lo=0.0, doc="input weights from hover (4)")
    Q_terminal: tuple[float, ...] | None = param(None, lo=0.0, doc="terminal state weights (9); None = Q_s")
    d_min_m: float = param(
        0.1, lo=0.0, unit="m", doc="adaptive safety distance's lower bound (rda_solver.py:198 min_sd=0.1)"
    )
    d_max_m: float = param(
        1.0,
        lo=0.0,
        unit="m",
        doc="adaptive safety distance's upper bound (rda_solver.py:197 max_sd=1.0); = d_min_m: a fixed distance",
    )
    distance_gain: float = param(
        8.0, lo=0.0, doc="reward per metre of safety distance and step (rda_solver.py:196 slack_gain=8)"
    )
    pad_obstacles: bool = param(
        True, doc="fewer than max_obstacles: the last obstacle counts for the missing ones (rda_solver.py:488-490)"
    )
    max_iterations: int = param(4, lo=1, doc="ADMM iteration cap (mpc.py:73 iter_num=4)")
    iter_threshold: float = param(
        0.2, lo=0.0, lo_open=True, doc="stopping threshold on both residuals (rda_solver.py:22, mpc.py:61)"
    )
    threads: int = param(
        4, lo=0, doc="dual SOCP worker threads (mpc.py:79 process_num=4 processes); 0 = os.cpu_count()"
    )
    socp_grouping: str = param(
        "horizon",
        choices=("horizon", "step"),
        doc="horizon: one SOCP per (part, obstacle); step: per (part, obstacle, step)",
    )
    socp_tol: float = param(
        1e-8,
        lo=0.0,
        lo_open=True,
        doc="clarabel gap/feasibility tolerance (ECOS's 1e-8; the original solves with ECOS, rda_solver.py:768)",
    )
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
        if self.d_max_m < self.d_min_m:
            raise ParamError(f"RDAConfig.d_max_m: {self.d_max_m!r}, expected >= d_min_m ({self.d_min_m!r})")

    def penalty_weights(self) -> tuple[float, float, float]:
        """``(rho1, rho2, rho1_dual)``: the named ``penalties``, then ``sigma``, then the single overrides."""
        w = PENALTIES[self.penalties]
        if self.sigma is not None:
            w = (self.sigma,) * 3
        return (
            w[0] if self.rho1 is None else self.rho1,
            w[1] if self.rho2 is None else self.rho2,
            w[2] if self.rho1_dual is None else self.rho1_dual,
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RDAConfig:
        """Build from a mapping; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _pad_zero(A: np.ndarray, b: np.ndarray, F: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows appended as zeros (``0 x <= 0``, as the original pads, ``rda_solver.py:509-510``); their multipliers
    are held at 0 (the original leaves them free: any value is optimal)."""
    k = A.shape[0]
    return np.concatenate([A, np.zeros((F - k, 3))]), np.concatenate([b, np.zeros(F - k)])


@dataclass
class _Iterate:
    states: np.ndarray  # (T+1, 9)
    inputs: np.ndarray  # (T, 4)
    lam: np.ndarray  # (N, M, T, F) (padded faces: 0)
    mu: np.ndarray  # (N, M, T, nr) (padded faces: 0)
    zeta: np.ndarray  # (N, M, T)
    xi: np.ndarray  # (N, M, T, 3)
    z: np.ndarray  # (N, M, T)
    keys: tuple[str, ...] = ()
    t0_s: float = 0.0
    has_duals: bool = False
    dis: np.ndarray | None = None  # (T,) the adaptive safety distance of the last primal step; None = d_min_m
    weights: np.ndarray | None = None  # (M,) how often each obstacle counts (pad_obstacles); None = once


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
        self.rho1, self.rho2, self.rho1_dual = cfg.penalty_weights()
        self.part_faces = [p.n_faces for p in self.parts]
        nr = max(self.part_faces)
        GH = [_pad_zero(np.asarray(p.A), np.asarray(p.b), nr) for p in self.parts]
        self._G = np.stack([g for g, _ in GH])  # (N, nr, 3) body frame, zero rows past each part's faces
        self._h = np.stack([h for _, h in GH])  # (N, nr)
        self.nr = nr
        self.s_min, self.s_max = self.model.state_bounds()
        if not cfg.state_bounds:
            self.s_min, self.s_max = np.full(9, -np.inf), np.full(9, np.inf)
        self.u_min, self.u_max = self.model.input_bounds()
        self.threads = cfg.threads or (os.cpu_count() or 1)
        self._pool: ThreadPoolExecutor | None = None
        self._socps: dict[tuple[int, int, int], RDADualSOCP] = {}
        self._lock = threading.Lock()
        self._warm: _Iterate | None = None
        self.last_iterate: _Iterate | None = None

    def reset(self) -> None:
        """Forget the last iterate (the SOCP patterns and the pool are kept)."""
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

    def obstacle_weights(self, M: int) -> np.ndarray:
        """How often each of ``M`` selected obstacles counts: once, the last one ``max_obstacles - M + 1`` times
        with ``pad_obstacles`` (the original repeats it, ``rda_solver.py:488-490``)."""
        w = np.ones(M)
        cfg = self.config
        if cfg.pad_obstacles and 0 < M < cfg.max_obstacles:
            w[-1] += cfg.max_obstacles - M
        return w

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
        n_faces = [o.n_faces for o in chosen]
        F = max([1] + n_faces)
        AB = [_pad_zero(np.asarray(o.A), np.asarray(o.b), F) for o in chosen]
        A = np.stack([a for a, _ in AB]) if M else np.zeros((0, F, 3))
        b = np.stack([v for _, v in AB]) if M else np.zeros((0, F))
        s_ref = problem.s_ref
        it = self._initial_iterate(s0, problem.t_s, M, F, keys)
        it.weights = self.obstacle_weights(M)
        dual_s = state_s = mult_s = 0.0
        n_socps = socp_fail = k_done = 0
        failure = ""
        r_pri = r_dual = 0.0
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
            n, nf, r_dual = self.dual_update(it, A, b, n_faces)
            n_socps += n
            socp_fail += nf
            dual_s += time.perf_counter() - t0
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
        dis = it.dis if it.dis is not None else np.full(self.horizon, cfg.d_min_m)
        return Candidate(
            states=states,
            inputs=inputs,
            status=status,
            iterations=k_done,
            failure=message if failure else "",
            label="RDA plan",
            summary=f"({message})",
            message=message,
            residuals={"primal": r_pri, "dual": r_dual},
            timings_s={"dual": dual_s, "state": state_s, "multiplier": mult_s},
            info={
                "n_socps": n_socps,
                "socp_failures": socp_fail,
                "threads": self.threads,
                "safety_distance_m": (float(dis.min()), float(dis.max())),
            },
            warm=warm,
        )

    # ------------------------------------------------------------------ ADMM steps
    def _socp(self, K: int, F: int, nr: int) -> RDADualSOCP:
        key = (K, F, nr)
        with self._lock:
            if key not in self._socps:
                self._socps[key] = RDADualSOCP(F, nr, K, tol=self.config.socp_tol)
            return self._socps[key]

    def dual_update(
        self, it: _Iterate, A: np.ndarray, b: np.ndarray, n_faces: list[int] | None = None
    ) -> tuple[int, int, float]:
        """Step 2: the dual SOCPs of all (part, obstacle) pairs at the current states, in the thread pool;
        ``n_faces[j]``: obstacle j's face count (rows past it are padding; None = every row is a face).

        Returns (number of SOCPs solved, number not solved, RDA's dual residual: the weighted mean over the pairs of
        ``||d lam||^2 + ||d mu||^2 + ||d z||^2``, inf when a SOCP failed, as ``rda_solver.py:793``)."""
        cfg = self.config
        N, M, T, F = len(self.parts), A.shape[0], self.horizon, A.shape[1]
        nf_obs = list(n_faces) if n_faces is not None else [F] * M
        S = it.states[1:]
        with torch.no_grad():
            R = self.model.rotation(torch.as_tensor(S)).numpy()  # (T, 3, 3)
        p = S[:, 0:3]
        gap = np.einsum("mfa,ta->mft", A, p) - b[:, :, None]  # (M, F, T)
        AR = np.einsum("mfa,tab->mtfb", A, R)  # (M, T, F, 3)
        dis = it.dis if it.dis is not None else np.full(T, cfg.d_min_m)
        kz = it.zeta - dis  # (N, M, T)
        K = T if cfg.socp_grouping == "horizon" else 1
        jobs = [(i, j, t0) for i in range(N) for j in range(M) for t0 in range(0, T, K)]

        def work(job):
            i, j, t0 = job
            sl, fj, ri = slice(t0, t0 + K), nf_obs[j], self.part_faces[i]
            prob = self._socp(K, fj, ri)
            lam, mu, st = prob.solve(
                gap[j, :fj, sl],
                AR[j, sl, :fj],
                A[j, :fj],
                self._G[i, :ri],
                self._h[i, :ri],
                kz[i, j, sl],
                it.xi[i, j, sl],
                self.rho1_dual,
                self.rho2,
            )
            return i, j, sl, lam, mu, st

        if self.threads > 1 and len(jobs) > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="rda-socp")
            results = list(self._pool.map(work, jobs))
        else:
            results = [work(jb) for jb in jobs]
        lam_prev, mu_prev, z_prev = it.lam.copy(), it.mu.copy(), it.z.copy()
        failed = np.zeros((N, M), dtype=bool)
        for i, j, sl, lam, mu, st in results:
            if st not in SOLVED:
                failed[i, j] = True
                continue  # keep the previous duals of this pair (rda_solver.py:791-793)
            it.lam[i, j, sl, : lam.shape[0]] = lam.T
            it.mu[i, j, sl, : mu.shape[0]] = mu.T
        it.has_duals = True
        Im, _ = self._residuals(it, A, b, it.states, dis)
        it.z = 0.5 * np.maximum(0.0, Im + it.zeta)  # the centre of the optimal interval (module docstring)
        it.z[failed] = z_prev[failed]
        per_pair = (
            ((it.lam - lam_prev) ** 2).sum((2, 3))
            + ((it.mu - mu_prev) ** 2).sum((2, 3))
            + ((it.z - z_prev) ** 2).sum(2)
        )
        per_pair[failed] = math.inf
        w = it.weights if it.weights is not None else np.ones(M)
        r_dual = float((per_pair * w[None, :]).sum() / (N * w.sum())) if M else 0.0
        return len(jobs), int(sum(st not in SOLVED for *_, st in results)), r_dual

    def _residuals(self, it: _Iterate, A, b, states, dis) -> tuple[np.ndarray, np.ndarray]:
        S = states[1:]
        with torch.no_grad():
            R = self.model.rotation(torch.as_tensor(S)).numpy()
        return rda_residuals(self._G, self._h, A, b, R, S[:, 0:3], it.lam, it.mu, dis)

    def state_update(self, it: _Iterate, s0, s_ref, A, b) -> tuple[bool, str]:
        """Step 1: one sparse piqp QP over ``(s_1..s_T, u_0..u_{T-1}, e, dis)`` (module docstring,
        :func:`~flightstack.planners.rda_primal.state_update`); sets the states, inputs and ``it.dis``. Returns (ok,
        msg)."""
        return primal_state_update(self, it, s0, s_ref, A, b)

    def multiplier_update(self, it: _Iterate, A, b) -> float:
        """Step 3: ``zeta <- zeta + I - z``, ``xi <- xi + H`` at the states and duals of the dual step; returns
        RDA's primal residual ``||H||`` (each obstacle counted by its weight)."""
        dis = it.dis if it.dis is not None else np.full(self.horizon, self.config.d_min_m)
        Im, Hm = self._residuals(it, A, b, it.states, dis)
        it.zeta = it.zeta + Im - it.z
        it.xi = it.xi + Hm
        M = Hm.shape[1]
        w = np.ones(M) if it.weights is None else np.asarray(it.weights, float)
        return float(math.sqrt(float(np.einsum("m,nmtc->", w, Hm**2))))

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
        it = _Iterate(
            states=S,
            inputs=U,
            lam=np.zeros((N, M, T, F)),
            mu=np.zeros((N, M, T, nr)),
            zeta=np.zeros((N, M, T)),
            xi=np.zeros((N, M, T, 3)),
            z=np.zeros((N, M, T)),
            keys=tuple(keys),
        )
        if w is not None:
            idx = np.minimum(np.arange(T) + k, T - 1)
            if w.dis is not None:
                it.dis = w.dis[idx].copy()
            old = {key: jj for jj, key in enumerate(w.keys)}
            Fc = min(F, w.lam.shape[3])  # the same obstacle has the same faces; the rest is zero padding
            for j, key in enumerate(keys):
                if key in old:
                    jj = old[key]
                    it.lam[:, j, :, :Fc] = w.lam[:, jj][:, idx, :Fc]
                    it.mu[:, j] = w.mu[:, jj][:, idx]
                    it.zeta[:, j] = w.zeta[:, jj][:, idx]
                    it.xi[:, j] = w.xi[:, jj][:, idx]
                    it.z[:, j] = w.z[:, jj][:, idx]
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

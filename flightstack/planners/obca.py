"""OBCA baseline (Zhang, Liniger, Borrelli 2020): signed-distance dual constraints in one NLP, solved by IPOPT.

For every robot part i (body frame ``G_i x <= h_i``, placed at the pose ``(R(s_t), p_t)``), selected obstacle j
(world frame ``A_j y <= b_j``) and predicted step t = 1..T the NLP carries dual variables ``lam_ijt >= 0``
(obstacle faces) and ``mu_ijt >= 0`` (part faces) with::

    (A_j p_t - b_j)^T lam - h_i^T mu >= d_min,     G_i^T mu + R_t^T A_j^T lam = 0,     ||A_j^T lam||_2^2 <= 1,

which certifies ``dist(part_i(s_t), obstacle_j) >= d_min`` (Zhang et al., Prop. 1; our robot keeps its polytope
parts, where OBCA's public quadrotor example uses a ball). States, inputs and all duals are the variables of one
NLP with the same tracking cost, RK4 model and box bounds as the proposed planner
(:class:`~flightstack.solvers.state_qp.StateInputQP`, :mod:`flightstack.models.quadrotor_casadi`).

Structure and speed: the casadi problem (``nlpsol`` with a parameter vector: ``s0``, the reference and the
obstacle data) is built once per obstacle-count bucket (``obstacle_buckets``, obstacles padded with a far-away
dummy box whose constraints are slack) and face count ``obstacle_faces`` (obstacles padded by repeating a face),
then re-solved with new parameters. Warm start: the previous solution shifted by the elapsed steps, duals remapped
by obstacle key; new obstacles get a separating-face guess. IPOPT is capped by ``max_iter`` and ``max_wall_time_s``;
the optimizer returns when IPOPT returns (no deadline of its own, as in the paper: the lockstep loop charges the
compute time). :class:`OBCAPlanner` is :class:`OBCAOptimizer` under the one supervisor
(:class:`~flightstack.planners.supervisor.SupervisedPlanner`: obstacle selection, reference governor, exact
acceptance check and fallback chain; ``supervision="bare"`` sends the IPOPT plan as the original OBCA does).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from scipy.optimize import nnls

from flightstack.geometry import Polytope
from flightstack.models import QuadrotorModel
from flightstack.params import ParamError, param
from flightstack.planners.base import PlanStatus
from flightstack.planners.baseline_setup import planner_setup
from flightstack.planners.config_fields import config_from_dict
from flightstack.planners.moving import note_snapshots
from flightstack.planners.safety import shifted_inputs
from flightstack.planners.supervisor import Candidate, Problem, SupervisedPlanner, SupervisorConfig

logger = logging.getLogger(__name__)

__all__ = ["OBCAConfig", "OBCAOptimizer", "OBCAPlanner", "obca_certificate_residuals"]

_DEFAULT_QS = (4.0, 4.0, 4.0, 0.5, 0.5, 0.5, 0.1, 0.1, 0.5)  # = ScaleADMMConfig defaults (same cost)
_DEFAULT_QU = (0.5, 0.5, 0.2, 0.05)
_OK_STATUSES = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_ITER_STATUSES = {"Maximum_Iterations_Exceeded", "Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded"}


@dataclass(frozen=True)
class OBCAConfig(SupervisorConfig):
    """Settings of :class:`OBCAPlanner`: the supervisor's (:class:`~flightstack.planners.supervisor.SupervisorConfig`,
    the same defaults as the proposed planner's, so every method flies the same safety net and reference) and the
    optimizer's below (same horizon, step and cost as the proposed planner by default)."""

    horizon: int = param(16, lo=1, doc="prediction horizon T (steps)")
    dt_s: float = param(0.1, lo=0.0, lo_open=True, unit="s", doc="prediction step")
    Q_s: tuple[float, ...] = param(_DEFAULT_QS, lo=0.0, doc="state tracking weights (9)")
    Q_u: tuple[float, ...] = param(_DEFAULT_QU, lo=0.0, doc="input weights from hover (4)")
    Q_terminal: tuple[float, ...] | None = param(None, lo=0.0, doc="terminal state weights (9); None = Q_s")
    d_min_m: float = param(0.05, lo=0.0, unit="m", doc="required signed distance per part and obstacle")
    obstacle_buckets: tuple[int, ...] = param((1, 2, 4, 6, 8, 12, 16, 24, 32), lo=1,
                                              doc="obstacle counts an NLP is built for (increasing)")
    obstacle_faces: int = param(8, lo=4, doc="obstacles padded to this many faces (more: next multiple of 4)")
    state_bounds: bool = param(True, doc="hard speed/tilt bounds of the model")
    max_iter: int = param(150, lo=1, doc="IPOPT iteration cap")
    max_wall_time_s: float = param(5.0, lo=0.0, lo_open=True, unit="s", doc="IPOPT wall-time cap")
    tol: float = param(1e-4, lo=0.0, lo_open=True, doc="IPOPT tolerance")
    acceptable_tol: float = param(1e-2, lo=0.0, lo_open=True, doc="IPOPT acceptable tolerance")
    max_constraint_violation: float = param(1e-3, lo=0.0, lo_open=True,
                                            doc="a capped (not converged) iterate is used if it is this feasible")
    warm_start: bool = param(True, doc="warm-start from the previous solution (shifted, duals remapped)")
    linear_solver: str = param("mumps", doc="IPOPT linear solver")

    def __post_init__(self) -> None:
        super().__post_init__()

        def bad(name: str, expect: str) -> None:
            raise ParamError(f"OBCAConfig.{name}: {getattr(self, name)!r}, expected {expect}")

        if not self.obstacle_buckets or list(self.obstacle_buckets) != sorted(set(self.obstacle_buckets)):
            bad("obstacle_buckets", "increasing positive ints")
        if self.obstacle_buckets[-1] < self.max_obstacles:
            bad("obstacle_buckets", f"a last bucket >= max_obstacles ({self.max_obstacles})")
        for name, n in (("Q_s", 9), ("Q_u", 4), ("Q_terminal", 9)):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                bad(name, f"{n} finite weights >= 0")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OBCAConfig:
        """Build from a mapping; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class _Solver:
    """One built NLP (an obstacle-count bucket): the casadi solver, variable layout and bounds."""

    M: int
    F: int
    solver: Any
    n_x: int
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    lam_off: int  # offset of the lam block, layout (N, M, T, F)
    mu_offs: list[int]  # per part, layout (M, T, nr_i)
    build_s: float


@dataclass
class _Warm:
    t0_s: float
    states: np.ndarray  # (T+1, 9)
    inputs: np.ndarray  # (T, 4)
    keys: tuple[str, ...]
    lam: np.ndarray  # (N, M, T, F)
    mu: list[np.ndarray]  # per part (M, T, nr_i)


def _dummy_obstacle(F: int, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 1 m box 100 m above ``center``, padded to F faces (its constraints are slack)."""
    box = Polytope.box((0.5, 0.5, 0.5), center + np.array([0.0, 0.0, 100.0]))
    return _pad_faces(np.asarray(box.A), np.asarray(box.b), F)


def _pad_faces(A: np.ndarray, b: np.ndarray, F: int) -> tuple[np.ndarray, np.ndarray]:
    k = A.shape[0]
    if k >= F:
        return A[:F].copy(), b[:F].copy()
    return np.concatenate([A, np.repeat(A[-1:], F - k, 0)]), np.concatenate([b, np.repeat(b[-1:], F - k)])


def obca_certificate_residuals(
    parts: list[Polytope],
    obstacles: list[Polytope],
    model: QuadrotorModel,
    states: np.ndarray,
    lam: np.ndarray,
    mu: list[np.ndarray],
    d_min_m: float,
) -> dict[str, np.ndarray]:
    """OBCA's constraints evaluated independently (numpy) at ``states (T+1, 9)`` for steps 1..T.

    ``lam (N, M, T, F)`` (obstacle faces padded by repeating the last face), ``mu`` list over parts of
    ``(M, T, nr_i)``. Returns ``dist_lb (N, M, T)`` = ``(A p - b)^T lam - h^T mu`` (a lower bound on the distance
    when the other residuals vanish), ``eq_res (N, M, T)`` = ``||G^T mu + R^T A^T lam||_inf``, ``norm (N, M, T)`` =
    ``||A^T lam||_2``, ``min_dual`` = the most negative dual entry.
    """
    S = np.asarray(states, float)
    with torch.no_grad():
        Rm = model.rotation(torch.as_tensor(S[1:])).numpy()
    N, M, T, F = lam.shape
    out = {k: np.zeros((N, M, T)) for k in ("dist_lb", "eq_res", "norm")}
    min_dual = math.inf
    for j, ob in enumerate(obstacles):
        A, b = _pad_faces(np.asarray(ob.A), np.asarray(ob.b), F)
        for i, part in enumerate(parts):
            G, h = np.asarray(part.A), np.asarray(part.b)
            for t in range(T):
                la, m_ = lam[i, j, t], mu[i][j, t]
                p = S[t + 1, 0:3]
                out["dist_lb"][i, j, t] = (A @ p - b) @ la - h @ m_
                out["eq_res"][i, j, t] = np.max(np.abs(G.T @ m_ + Rm[t].T @ (A.T @ la)))
                out["norm"][i, j, t] = np.linalg.norm(A.T @ la)
                min_dual = min(min_dual, float(la.min()), float(m_.min()))
    out["min_dual"] = np.array(min_dual)
    return out


class OBCAOptimizer:
    """OBCA MPC by casadi + IPOPT (see the module docstring): ``solve(problem, warm) -> Candidate``.

    Args:
        config: :class:`OBCAConfig`, a dict of its fields, or None for the defaults.
        parts: robot parts in the body frame (default :func:`~flightstack.geometry.robot.quadrotor_body`).
        model: prediction model (default ``QuadrotorModel(dt_s=config.dt_s)``).
    """

    name = "obca"

    def __init__(
        self,
        config: OBCAConfig | dict[str, Any] | None = None,
        parts: list[Polytope] | None = None,
        model: QuadrotorModel | None = None,
    ) -> None:
        setup = planner_setup(OBCAConfig, config, parts, model)
        self.config = cfg = setup.config
        self.model = setup.model
        self.dt_s = cfg.dt_s
        self.horizon = cfg.horizon
        self.parts = setup.parts
        self.parts_pack = setup.parts_pack
        self.Q_s, self.Q_u, self.Q_terminal, self.u_hover = setup.Q_s, setup.Q_u, setup.Q_terminal, setup.u_hover
        self._solvers: dict[tuple[int, int], _Solver] = {}
        self._warm: _Warm | None = None
        self.last_solution: dict[str, Any] | None = None

    def reset(self) -> None:
        """Forget the last solution (built NLPs are kept)."""
        self._warm = None
        self.last_solution = None

    def bucket(self, m: int) -> int:
        """The obstacle-count bucket used for ``m`` selected obstacles."""
        for b in self.config.obstacle_buckets:
            if b >= m:
                return b
        return self.config.obstacle_buckets[-1]

    def prepare(self, obstacle_counts: tuple[int, ...] | None = None) -> float:
        """Build the NLPs of the given buckets now (default: all); returns the build time (s)."""
        t0 = time.perf_counter()
        for m in obstacle_counts or self.config.obstacle_buckets:
            self._solver(self.bucket(m), self.config.obstacle_faces)
        return time.perf_counter() - t0

    def solve(self, problem: Problem, warm: _Warm | None) -> Candidate:
        """One NLP solve from the warm start; never raises on solver trouble (``Candidate.failure``).

        Moving obstacles are NOT modelled over the horizon: each is planned around where it is at the state time
        (a snapshot; logged once at INFO)."""
        cfg = self.config
        self._warm = warm
        s0 = problem.s0
        chosen, keys = problem.scene.obstacles, problem.scene.keys
        if any(mv is not None for mv in problem.scene.movers):
            note_snapshots(self.name)
        s_ref = problem.s_ref
        m = len(chosen)
        F = max([cfg.obstacle_faces] + [int(math.ceil(o.n_faces / 4) * 4) for o in chosen])
        info: dict[str, Any] = {}
        Mb = 0 if m == 0 else self.bucket(m)
        is_new = (Mb, F) not in self._solvers
        sol_obj = self._solver(Mb, F)
        build_s = sol_obj.build_s if is_new else 0.0
        info["bucket"] = Mb
        # parameters
        A_all = np.zeros((Mb, F, 3))
        b_all = np.zeros((Mb, F))
        for j in range(Mb):
            if j < m:
                A_all[j], b_all[j] = _pad_faces(np.asarray(chosen[j].A), np.asarray(chosen[j].b), F)
            else:
                A_all[j], b_all[j] = _dummy_obstacle(F, s0[0:3])
        p = np.concatenate([s0, s_ref[1:].T.reshape(-1, order="F"), A_all.reshape(-1), b_all.reshape(-1)])
        x0 = self._initial_guess(s0, problem.t_s, sol_obj, A_all, b_all, keys)
        t_solve0 = time.perf_counter()
        try:
            lbx = sol_obj.lbx
            if problem.z_min_m is not None:  # the floor: a lower bound on the height per step (S is 9 x T)
                lbx = lbx.copy()
                lbx[2 : 9 * self.horizon : 9] = np.maximum(lbx[2 : 9 * self.horizon : 9], problem.z_min_m)
            res = sol_obj.solver(x0=x0, p=p, lbx=lbx, ubx=sol_obj.ubx, lbg=sol_obj.lbg, ubg=sol_obj.ubg)
            stats = sol_obj.solver.stats()
            x = np.asarray(res["x"], dtype=float).reshape(-1)
            g = np.asarray(res["g"], dtype=float).reshape(-1)
            ipopt_status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # casadi raises on evaluation errors (NaN etc.)
            x = x0
            g = np.full(sol_obj.lbg.shape, np.nan)
            ipopt_status = f"error: {exc}"
            iters = -1
        solve_s = time.perf_counter() - t_solve0
        viol = float(np.max(np.concatenate([[0.0], sol_obj.lbg - g, g - sol_obj.ubg]))) if g.size else 0.0
        if not np.isfinite(viol):
            viol = math.inf
        S, U, lam, mu = self._unpack(x, sol_obj, s0)
        finite = bool(np.all(np.isfinite(S)) and np.all(np.isfinite(U)))
        if ipopt_status in _OK_STATUSES and finite:
            status = PlanStatus.CONVERGED
        elif ipopt_status in _ITER_STATUSES and finite and viol <= cfg.max_constraint_violation:
            status = PlanStatus.MAX_ITERATIONS
        else:
            status = PlanStatus.FAILED
        message = f"IPOPT {ipopt_status} after {iters} iterations (max violation {viol:.2e})"
        with torch.no_grad():
            states = self.model.rollout(torch.as_tensor(s0), torch.as_tensor(U)).numpy()
        if status != PlanStatus.FAILED:
            warm = _Warm(problem.t_s, S, U, tuple(keys), lam[:, :m].copy(), [q[:m].copy() for q in mu])
        self.last_solution = {"states": S, "inputs": U, "lam": lam[:, :m], "mu": [q[:m] for q in mu],
                              "obstacles": chosen, "ipopt_status": ipopt_status, "violation": viol}
        info.update({"ipopt_status": ipopt_status, "n_variables": sol_obj.n_x})
        return Candidate(
            states=states, inputs=U, status=status, iterations=iters,
            failure=message if status == PlanStatus.FAILED else "", label="OBCA plan", summary=f"({message})",
            message=message, residuals={"max_constraint_violation": viol},
            timings_s={"build": build_s, "solve": solve_s}, info=info, warm=warm,
        )

    # ------------------------------------------------------------------ NLP
    def _solver(self, M: int, F: int) -> _Solver:
        key = (M, F)
        if key in self._solvers:
            return self._solvers[key]
        import casadi as ca

        from flightstack.models.quadrotor_casadi import casadi_functions

        t0 = time.perf_counter()
        cfg = self.config
        T, N = self.horizon, len(self.parts)
        fns = casadi_functions(self.model)
        step, rot = fns["step"], fns["rotation"]
        nrs = [p.n_faces for p in self.parts]
        S = ca.SX.sym("S", 9, T)
        U = ca.SX.sym("U", 4, T)
        lam = ca.SX.sym("lam", N * M * T * F)
        mu_syms = [ca.SX.sym(f"mu{i}", M * T * nrs[i]) for i in range(N)]
        s0 = ca.SX.sym("s0", 9)
        sref = ca.SX.sym("sref", 9, T)
        Ap = ca.SX.sym("A", M * F * 3)
        bp = ca.SX.sym("b", M * F)
        cost = 0
        g: list[Any] = []
        lbg: list[np.ndarray] = []
        ubg: list[np.ndarray] = []
        prev = s0
        sq = np.sqrt
        for t in range(T):
            g.append(S[:, t] - step(prev, U[:, t]))
            lbg.append(np.zeros(9))
            ubg.append(np.zeros(9))
            W = self.Q_terminal if t == T - 1 else self.Q_s
            cost += ca.sumsqr(ca.DM(sq(W)) * (S[:, t] - sref[:, t]))
            cost += ca.sumsqr(ca.DM(sq(self.Q_u)) * (U[:, t] - ca.DM(self.u_hover)))
            prev = S[:, t]
        # obstacle data as SX matrices (row-major (M, F, 3) in the parameter vector)
        A_j = [ca.reshape(Ap[j * F * 3 : (j + 1) * F * 3], 3, F).T for j in range(M)]
        b_j = [bp[j * F : (j + 1) * F] for j in range(M)]
        for t in range(T):
            s_t = S[:, t]
            R_t = rot(s_t)
            p_t = s_t[0:3]
            for j in range(M):
                gap = A_j[j] @ p_t - b_j[j]  # (F,)
                for i, part in enumerate(self.parts):
                    o = ((i * M + j) * T + t) * F
                    la = lam[o : o + F]
                    om = (j * T + t) * nrs[i]
                    mu = mu_syms[i][om : om + nrs[i]]
                    a = A_j[j].T @ la  # (3,)
                    G_i = ca.DM(np.asarray(part.A))
                    h_i = ca.DM(np.asarray(part.b))
                    g.append(ca.dot(gap, la) - ca.dot(h_i, mu))
                    lbg.append(np.array([cfg.d_min_m]))
                    ubg.append(np.array([np.inf]))
                    g.append(G_i.T @ mu + R_t.T @ a)
                    lbg.append(np.zeros(3))
                    ubg.append(np.zeros(3))
                    g.append(ca.sumsqr(a))
                    lbg.append(np.array([-np.inf]))
                    ubg.append(np.array([1.0]))
        X = ca.vertcat(ca.reshape(S, -1, 1), ca.reshape(U, -1, 1), lam, *mu_syms)
        P = ca.vertcat(s0, ca.reshape(sref, -1, 1), Ap, bp)
        n_mu = [M * T * n for n in nrs]
        n_x = 9 * T + 4 * T + N * M * T * F + sum(n_mu)
        s_min, s_max = self.model.state_bounds()
        u_min, u_max = self.model.input_bounds()
        if not cfg.state_bounds:
            s_min, s_max = np.full(9, -np.inf), np.full(9, np.inf)
        lbx = np.concatenate([np.tile(s_min, T), np.tile(u_min, T), np.zeros(n_x - 13 * T)])
        ubx = np.concatenate([np.tile(s_max, T), np.tile(u_max, T), np.full(n_x - 13 * T, np.inf)])
        opts = {
            "print_time": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": int(cfg.max_iter),
                "max_wall_time": float(cfg.max_wall_time_s),
                "tol": float(cfg.tol),
                "acceptable_tol": float(cfg.acceptable_tol),
                "acceptable_iter": 5,
                "linear_solver": cfg.linear_solver,
                "mu_strategy": "adaptive",
            },
        }
        solver = ca.nlpsol(f"obca_M{M}_F{F}", "ipopt", {"x": X, "p": P, "f": cost, "g": ca.vertcat(*g)}, opts)
        offs = [13 * T + N * M * T * F]
        for n in n_mu[:-1]:
            offs.append(offs[-1] + n)
        built = _Solver(M=M, F=F, solver=solver, n_x=n_x, lbx=lbx, ubx=ubx, lbg=np.concatenate(lbg),
                        ubg=np.concatenate(ubg), lam_off=13 * T, mu_offs=offs, build_s=time.perf_counter() - t0)
        self._solvers[key] = built
        logger.info("obca: built NLP M=%d F=%d (%d variables, %d constraints) in %.2f s", M, F, n_x,
                    built.lbg.size, built.build_s)
        return built

    def _unpack(self, x: np.ndarray, so: _Solver, s0: np.ndarray):
        T, N, M, F = self.horizon, len(self.parts), so.M, so.F
        S = np.empty((T + 1, 9))
        S[0] = s0
        S[1:] = x[: 9 * T].reshape(T, 9)
        U = x[9 * T : 13 * T].reshape(T, 4)
        lam = x[so.lam_off : so.lam_off + N * M * T * F].reshape(N, M, T, F)
        mu = [x[o : o + M * T * p.n_faces].reshape(M, T, p.n_faces)
              for o, p in zip(so.mu_offs, self.parts, strict=True)]
        return S, U, lam, mu

    def _initial_guess(self, s0, t_s, so: _Solver, A_all, b_all, keys) -> np.ndarray:
        T, N, M, F = self.horizon, len(self.parts), so.M, so.F
        w = self._warm if self.config.warm_start else None
        k = 0 if w is None else int(round((t_s - w.t0_s) / self.dt_s))
        if w is not None and 0 <= k < T:
            U = shifted_inputs(w.inputs, k)
        else:
            U = np.tile(self.u_hover, (T, 1))
            w = None
        with torch.no_grad():
            S = self.model.rollout(torch.as_tensor(s0), torch.as_tensor(U)).numpy()
        R = self.model.rotation(torch.as_tensor(S[1:])).numpy()  # (T, 3, 3)
        lam = np.zeros((N, M, T, F))
        mu = [np.zeros((M, T, p.n_faces)) for p in self.parts]
        old = {key: jj for jj, key in enumerate(w.keys)} if w is not None else {}
        idx = np.minimum(np.arange(T) + k, T - 1)
        for j in range(M):
            key = keys[j] if j < len(keys) else None
            if key is not None and key in old and w.lam.shape[3] == F:
                jj = old[key]
                lam[:, j] = w.lam[:, jj][:, idx]
                for i in range(N):
                    mu[i][j] = w.mu[i][jj][idx]
                continue
            for t in range(T):
                for i, part in enumerate(self.parts):
                    rho = S[t + 1, 0:3] + R[t] @ np.asarray(part.center)
                    kk = int(np.argmax(A_all[j] @ rho - b_all[j]))
                    lam[i, j, t, kk] = 1.0
                    v = -R[t].T @ A_all[j, kk]
                    mu[i][j, t], _ = nnls(np.asarray(part.A).T, v)
        return np.concatenate([S[1:].reshape(-1), U.reshape(-1), lam.reshape(-1)] + [q.reshape(-1) for q in mu])


class OBCAPlanner(SupervisedPlanner):
    """The OBCA baseline: :class:`OBCAOptimizer` under the supervisor (same arguments)."""

    def __init__(
        self,
        config: OBCAConfig | dict[str, Any] | None = None,
        parts: list[Polytope] | None = None,
        model: QuadrotorModel | None = None,
    ) -> None:
        opt = OBCAOptimizer(config, parts, model)
        super().__init__(opt, rebuild=lambda cfg: OBCAPlanner(cfg, opt.parts, opt.model))

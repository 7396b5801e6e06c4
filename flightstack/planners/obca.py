"""OBCA baseline (Zhang, Liniger, Borrelli 2020): signed-distance dual constraints in one NLP, solved by IPOPT.

The original is XiaojingGeorgeZhang/OBCA (Julia/JuMP + IPOPT, commit bc9d799, cited as ``file:line``). For every
robot part i (body frame ``G_i x <= h_i``, placed at the pose ``(R(s_t), p_t)``), selected obstacle j (world frame
``A_j y <= b_j``, its exact faces) and predicted step t = 1..T the NLP carries dual variables ``lam_ijt >= 0``
(obstacle faces), ``mu_ijt >= 0`` (part faces) and a slack ``s_ijt >= 0`` with::

    (A_j p_t - b_j)^T lam - h_i^T mu + s >= d_min,     G_i^T mu + R_t^T A_j^T lam = 0,     ||A_j^T lam||_2^2 = 1,

penalised by ``slack_linear * s + slack_quadratic * s^2`` (``formulation="signed_distance"``, the original's
minimum-penetration form, AutonomousParking/ParkingSignedDist.jl:92,198,206); ``formulation="distance"`` is its
hard form (``<= 1``, no slack; ParkingDist.jl:200,208), which certifies ``dist(part_i(s_t), obstacle_j) >=
d_min`` (Zhang et al., Prop. 1). Our robot keeps its polytope parts (the original's quadcopter is a ball).
``margin="swept"`` (our addition and the default, :mod:`~flightstack.planners.obca_nlp`) makes the certificate
hold between the samples; ``margin="samples"`` is the original's. States, inputs, duals and slacks are the
variables of one NLP with the tracking cost, RK4 model and box bounds of the proposed planner
(:class:`~flightstack.solvers.state_qp.StateInputQP`, :mod:`flightstack.models.quadrotor_casadi`).

One NLP per obstacle count (``nlp_faces`` dual slots per obstacle, the unused ones fixed at 0) or per exact
face-count signature (``nlp_faces=None``), built by :meth:`OBCAOptimizer.prepare` or on first use and re-solved
with new parameters. Warm start: the previous solution and IPOPT's multipliers shifted by the elapsed steps and
remapped by obstacle key (``warm_start_init_point``), new obstacles get a separating-face guess. With ``budget_s``
IPOPT stops at the deadline (an iteration callback) and its last iterate is the candidate the supervisor checks.
:class:`OBCAPlanner` is :class:`OBCAOptimizer` under the one supervisor
(:class:`~flightstack.planners.supervisor.SupervisedPlanner`; ``supervision="bare"`` sends the IPOPT plan as the
original OBCA does).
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
from flightstack.planners.obca_nlp import OBCANLP, ORIGINAL_IPOPT, NLPSpec, build_nlp, remap
from flightstack.planners.safety import shifted_inputs
from flightstack.planners.supervisor import Candidate, Problem, SupervisedPlanner, SupervisorConfig

logger = logging.getLogger(__name__)

__all__ = ["OBCAConfig", "OBCAOptimizer", "OBCAPlanner", "obca_certificate_residuals"]

_DEFAULT_QS = (4.0, 4.0, 4.0, 0.5, 0.5, 0.5, 0.1, 0.1, 0.5)  # = ScaleADMMConfig defaults (same cost)
_DEFAULT_QU = (0.5, 0.5, 0.2, 0.05)
_SRC = "XiaojingGeorgeZhang/OBCA@bc9d799 AutonomousParking/ParkingSignedDist.jl"
_OK_STATUSES = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_CAP_STATUSES = {
    "Maximum_Iterations_Exceeded": PlanStatus.MAX_ITERATIONS,
    "Maximum_WallTime_Exceeded": PlanStatus.DEADLINE,
    "Maximum_CpuTime_Exceeded": PlanStatus.DEADLINE,
    "User_Requested_Stop": PlanStatus.DEADLINE,
}


@dataclass(frozen=True)
class OBCAConfig(SupervisorConfig):
    """Settings of :class:`OBCAPlanner`: the supervisor's (:class:`~flightstack.planners.supervisor.SupervisorConfig`,
    the same defaults as the proposed planner's but ``max_obstacles``) and the optimizer's below (same horizon, step
    and cost as the proposed planner; the OBCA-specific defaults cite the original, docs/baselines/obca.md)."""

    max_obstacles: int = param(
        8,
        lo=0,
        doc="nearest K obstacles in the NLP (the original passes all of its 3-5: "
        "AutonomousParking/main.jl:99,151, QuadcopterNavigation/"
        "mainQuadcopter.jl:38-44); 8 covers the horizon's reach here",
    )
    horizon: int = param(16, lo=1, doc="prediction horizon T (steps)")
    dt_s: float = param(0.1, lo=0.0, lo_open=True, unit="s", doc="prediction step")
    Q_s: tuple[float, ...] = param(_DEFAULT_QS, lo=0.0, doc="state tracking weights (9)")
    Q_u: tuple[float, ...] = param(_DEFAULT_QU, lo=0.0, doc="input weights from hover (4)")
    Q_terminal: tuple[float, ...] | None = param(None, lo=0.0, doc="terminal state weights (9); None = Q_s")
    d_min_m: float = param(0.05, lo=0.0, unit="m", doc=f"required (signed) distance per part and obstacle ({_SRC}:33)")
    formulation: str = param(
        "signed_distance",
        choices=("signed_distance", "distance"),
        doc=f"signed_distance: ||A^T lam|| = 1 and a penalised slack ({_SRC}:198,206); distance:"
        " ||A^T lam|| <= 1, hard (ParkingDist.jl:200,208)",
    )
    slack_linear: float = param(1e2, lo=0.0, doc=f"linear slack penalty ({_SRC}:92)")
    slack_quadratic: float = param(1e4, lo=0.0, doc=f"quadratic slack penalty ({_SRC}:92)")
    margin: str = param(
        "swept",
        choices=("samples", "swept"),
        doc="swept (ours, the default: samples mode clips corners, docs/baselines/obca.md): one hyperplane per "
        "step separates both ends, so d_min holds along the step's linear sweep; samples: at the samples only "
        "(the original, ParkingSignedDist.jl:190-208)",
    )
    nlp_faces: int | None = param(
        8,
        lo=4,
        doc="face slots per obstacle in an NLP; an obstacle's unused slots have "
        "their duals fixed at 0 (IPOPT removes fixed variables), so one NLP "
        "per obstacle count; None = one per exact face-count signature",
    )
    state_bounds: bool = param(True, doc="hard speed/tilt bounds of the model")
    max_iter: int = param(200, lo=1, doc=f"IPOPT iteration cap ({_SRC}:42)")
    tol: float = param(1e-5, lo=0.0, lo_open=True, doc=f"IPOPT tolerance ({_SRC}:42)")
    acceptable_tol: float = param(
        1e-2, lo=0.0, lo_open=True, doc="IPOPT acceptable tolerance (ours; the original keeps IPOPT's 1e-6)"
    )
    mu_strategy: str = param(
        "monotone", choices=("monotone", "adaptive"), doc="IPOPT barrier strategy (the original keeps IPOPT's monotone)"
    )
    max_wall_time_s: float = param(5.0, lo=0.0, lo_open=True, unit="s", doc="IPOPT wall-time cap (a safety cap)")
    budget_s: float | None = param(
        None,
        lo=0.0,
        lo_open=True,
        unit="s",
        doc="compute budget per plan() call: IPOPT stops at it and its last iterate is "
        "checked; None = none (the original has none)",
    )
    warm_start: bool = param(True, doc="warm-start from the previous solution (shifted, duals remapped by key)")
    warm_start_multipliers: bool = param(
        True, doc="also IPOPT's multipliers (warm_start_init_point; ours, the original solves once)"
    )
    warm_mu_init: float = param(1e-4, lo=0.0, lo_open=True, doc="IPOPT mu_init of a multiplier warm start")
    warm_bound_push: float = param(
        1e-6, lo=0.0, lo_open=True, doc="IPOPT warm_start_bound_push and warm_start_mult_bound_push"
    )
    jit: bool = param(
        False,
        doc="casadi code generation of the NLP functions (compiled per NLP; measured not to "
        "pay, docs/baselines/obca.md)",
    )
    linear_solver: str = param("mumps", doc="IPOPT linear solver (the original's Ipopt.jl default, MUMPS)")

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, n in (("Q_s", 9), ("Q_u", 4), ("Q_terminal", 9)):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise ParamError(f"OBCAConfig.{name}: {v!r}, expected {n} finite weights >= 0")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OBCAConfig:
        """Build from a mapping; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class _Warm:
    t0_s: float
    inputs: np.ndarray  # (T, 4)
    keys: tuple[str, ...]  # the NLP's obstacle order
    nlp: OBCANLP
    x: np.ndarray
    lam_x: np.ndarray | None
    lam_g: np.ndarray | None


def _padded(ob: Polytope, F: int) -> tuple[np.ndarray, np.ndarray]:
    """``(A (F x 3) row-major, b (F))`` of ``ob`` with its last face repeated up to F slots (their duals are fixed
    at 0, so the repeats never enter a constraint)."""
    A, b = np.asarray(ob.A), np.asarray(ob.b)
    k = F - A.shape[0]
    return np.concatenate([A, np.repeat(A[-1:], k, 0)]).reshape(-1), np.concatenate([b, np.repeat(b[-1:], k)])


def _ends(T: int, swept: bool) -> list[np.ndarray]:
    """The pose indices (0 = the measured state) that constraint slot t = 0..T-1 certifies, per end."""
    return [np.arange(0, T), np.arange(1, T + 1)] if swept else [np.arange(1, T + 1)]


def obca_certificate_residuals(
    parts: list[Polytope],
    obstacles: list[Polytope],
    model: QuadrotorModel,
    states: np.ndarray,
    lam: list[np.ndarray],
    mu: list[list[np.ndarray]],
    d_min_m: float,
    slack: list[np.ndarray] | None = None,
    swept: bool = False,
) -> dict[str, np.ndarray]:
    """OBCA's constraints evaluated independently (numpy) at ``states (T+1, 9)`` (row 0 the measured state).

    Per obstacle j: ``lam[j] (T, N, F_j)``, ``mu[j][i] (T, E, n_i)``, ``slack[j] (T, N)`` or None; slot t certifies
    pose t+1 (E = 1) or, ``swept``, poses t and t+1 (E = 2). Returns ``dist_lb (T, N, M, E)`` = ``(A p - b)^T lam -
    h^T mu`` (a lower bound on the distance when the other residuals vanish and ``norm <= 1``), ``eq_res (T, N, M,
    E)`` = ``||G^T mu + R^T A^T lam||_inf``, ``norm (T, N, M)`` = ``||A^T lam||_2``, ``min_dual`` = the most
    negative dual entry, ``max_slack``.
    """
    S = np.asarray(states, float)
    with torch.no_grad():
        Rm = model.rotation(torch.as_tensor(S)).numpy()
    T, N, M = S.shape[0] - 1, len(parts), len(obstacles)
    ends = _ends(T, swept)
    E = len(ends)
    out = {"dist_lb": np.zeros((T, N, M, E)), "eq_res": np.zeros((T, N, M, E)), "norm": np.zeros((T, N, M))}
    min_dual, max_slack = math.inf, 0.0
    for j, ob in enumerate(obstacles):
        A, b = np.asarray(ob.A), np.asarray(ob.b)
        for i, part in enumerate(parts):
            G, h = np.asarray(part.A), np.asarray(part.b)
            la = lam[j][:, i]  # (T, F)
            a = la @ A  # (T, 3) = A^T lam per slot
            out["norm"][:, i, j] = np.linalg.norm(a, axis=1)
            min_dual = min(min_dual, float(la.min()))
            for e, idx in enumerate(ends):
                m_ = mu[j][i][:, e]  # (T, n_i)
                min_dual = min(min_dual, float(m_.min()))
                gap = S[idx, 0:3] @ A.T - b  # (T, F)
                out["dist_lb"][:, i, j, e] = np.sum(gap * la, 1) - m_ @ h
                rta = np.einsum("tlk,tl->tk", Rm[idx], a)  # R^T a
                out["eq_res"][:, i, j, e] = np.max(np.abs(m_ @ G + rta), 1)
            if slack is not None:
                max_slack = max(max_slack, float(slack[j][:, i].max()))
    out["min_dual"] = np.array(min_dual)
    out["max_slack"] = np.array(max_slack)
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
        self._nlps: dict[NLPSpec, OBCANLP] = {}
        self._stop_at = math.inf  # the IPOPT callback's deadline (time.perf_counter seconds)
        self.last_solution: dict[str, Any] | None = None

    def reset(self) -> None:
        """Forget the last solution (built NLPs are kept)."""
        self.last_solution = None

    def spec(self, faces: tuple[int, ...], warm: bool = False) -> NLPSpec:
        """The NLP structure for obstacles with these face counts and a multiplier warm start or not: per obstacle
        (sorted) ``max(nlp_faces, faces)`` dual slots, or its exact face count when ``nlp_faces`` is None."""
        cfg = self.config
        signed = cfg.formulation == "signed_distance"
        slots = tuple(sorted(f if cfg.nlp_faces is None else max(f, cfg.nlp_faces) for f in faces))
        return NLPSpec(slots, cfg.margin == "swept", signed, signed, bool(warm))

    def prepare(self, signatures: list[tuple[int, ...]] | None = None) -> float:
        """Build the NLPs (cold and, with ``warm_start_multipliers``, warm) of the given face-count signatures now
        (default with ``nlp_faces``: 0..max_obstacles obstacles of at most ``nlp_faces`` faces; else only the
        obstacle-free one); others are built on first use. Returns the build time (s)."""
        t0 = time.perf_counter()
        cfg = self.config
        if signatures is None:
            signatures = [()] if cfg.nlp_faces is None else [(cfg.nlp_faces,) * m for m in range(cfg.max_obstacles + 1)]
        for faces in signatures:
            for warm in {False, bool(self.config.warm_start_multipliers)}:
                self._nlp(self.spec(faces, warm))
        return time.perf_counter() - t0

    def solve(self, problem: Problem, warm: _Warm | None) -> Candidate:
        """One NLP solve from the warm start; never raises on solver trouble (``Candidate.failure``).

        Moving obstacles are NOT modelled over the horizon: each is planned around where it is at the state time
        (a snapshot; logged once at INFO)."""
        cfg, T = self.config, self.horizon
        s0 = problem.s0
        scene = problem.scene
        if any(mv is not None for mv in scene.movers):
            note_snapshots(self.name)
        order = sorted(range(scene.M), key=lambda j: (scene.obstacles[j].n_faces, j))
        chosen = [scene.obstacles[j] for j in order]
        keys = tuple(scene.keys[j] for j in order)
        w = warm if cfg.warm_start else None
        k = 0 if w is None else int(round((problem.t_s - w.t0_s) / self.dt_s))
        if w is not None and not 0 <= k < T:
            w = None
        use_mult = bool(cfg.warm_start_multipliers and w is not None and w.lam_x is not None)
        spec = self.spec(tuple(o.n_faces for o in chosen), use_mult)
        is_new = spec not in self._nlps
        nlp = self._nlp(spec)
        build_s = nlp.build_s if is_new else 0.0
        p = np.concatenate(
            [s0, problem.s_ref[1:].reshape(-1)]
            + [np.concatenate(_padded(o, F)) for o, F in zip(chosen, spec.faces, strict=True)]
        )
        x0, lam_x0, lam_g0 = self._initial_guess(s0, nlp, chosen, keys, w, k, use_mult)
        lbx, ubx = nlp.lbx, nlp.ubx
        if any(o.n_faces < F for o, F in zip(chosen, spec.faces, strict=True)):  # unused face slots: duals = 0
            ubx = ubx.copy()
            for o, ox in zip(chosen, nlp.obs_x, strict=True):
                ubx[ox["lam"][:, :, o.n_faces :]] = 0.0
        if problem.z_min_m is not None:  # the floor: a lower bound on the height per step
            lbx = lbx.copy()
            zi = nlp.x_idx["S"][:, 2]
            lbx[zi] = np.maximum(lbx[zi], problem.z_min_m)
        self._stop_at = (problem.deadline_s - problem.check_time_s() - 0.002) if cfg.budget_s is not None else math.inf
        args: dict[str, Any] = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": nlp.lbg, "ubg": nlp.ubg}
        if use_mult:
            args.update(lam_x0=lam_x0, lam_g0=lam_g0)
        t_solve0 = time.perf_counter()
        lam_x = lam_g = None
        try:
            res = nlp.solver(**args)
            stats = nlp.solver.stats()
            x = np.asarray(res["x"], dtype=float).reshape(-1)
            g = np.asarray(res["g"], dtype=float).reshape(-1)
            lam_x = np.asarray(res["lam_x"], dtype=float).reshape(-1)
            lam_g = np.asarray(res["lam_g"], dtype=float).reshape(-1)
            ipopt_status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # casadi raises on evaluation errors (NaN etc.)
            x, g, ipopt_status, iters = x0, np.full(nlp.n_g, np.nan), f"error: {exc}", -1
        solve_s = time.perf_counter() - t_solve0
        viol = float(np.max(np.concatenate([[0.0], nlp.lbg - g, g - nlp.ubg]))) if g.size else 0.0
        viol = viol if np.isfinite(viol) else math.inf
        U = x[nlp.x_idx["U"]]
        finite = bool(np.all(np.isfinite(x)))
        if ipopt_status in _OK_STATUSES and finite:
            status = PlanStatus.CONVERGED
        elif ipopt_status in _CAP_STATUSES and finite:  # anytime: the last iterate, for the supervisor's check
            status = _CAP_STATUSES[ipopt_status]
        else:
            status = PlanStatus.FAILED
        slacks = [x[ox[f"sl{i}"]] for ox in nlp.obs_x for i in range(len(self.parts))] if spec.soft else []
        max_slack = float(max((float(s.max()) for s in slacks), default=0.0))
        message = f"IPOPT {ipopt_status} after {iters} iterations (max violation {viol:.2e}, max slack {max_slack:.1e})"
        with torch.no_grad():
            states = self.model.rollout(torch.as_tensor(s0), torch.as_tensor(U)).numpy()
        if status != PlanStatus.FAILED:
            ok = lam_x is not None and np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g))
            warm = _Warm(problem.t_s, U.copy(), keys, nlp, x, lam_x if ok else None, lam_g if ok else None)
        S = np.vstack([s0[None], x[nlp.x_idx["S"]]])
        E, N = (2 if spec.swept else 1), len(self.parts)
        self.last_solution = {
            "states": S,
            "inputs": U,
            "obstacles": chosen,
            "keys": keys,
            "swept": spec.swept,
            "lam": [x[ox["lam"][:, :, : o.n_faces]] for o, ox in zip(chosen, nlp.obs_x, strict=True)],
            "mu": [[np.stack([x[ox[f"mu{i}_{e}"]] for e in range(E)], 1) for i in range(N)] for ox in nlp.obs_x],
            "slack": [np.stack([x[ox[f"sl{i}"]] for i in range(N)], 1) for ox in nlp.obs_x] if spec.soft else None,
            "ipopt_status": ipopt_status,
            "violation": viol,
            "multipliers_warm": use_mult,
        }
        info = {
            "ipopt_status": ipopt_status,
            "n_variables": nlp.n_x,
            "faces": spec.faces,
            "multipliers_warm": use_mult,
            "max_slack": max_slack,
        }
        return Candidate(
            states=states,
            inputs=U,
            status=status,
            iterations=iters,
            failure=message if status == PlanStatus.FAILED else "",
            label="OBCA plan",
            summary=f"({message})",
            message=message,
            residuals={"max_constraint_violation": viol, "max_slack": max_slack},
            timings_s={"build": build_s, "solve": solve_s},
            info=info,
            warm=warm,
        )

    # ------------------------------------------------------------------ NLP and warm start
    def _nlp(self, spec: NLPSpec) -> OBCANLP:
        hit = self._nlps.get(spec)
        if hit is not None:
            return hit
        cfg = self.config
        ipopt = {
            **ORIGINAL_IPOPT,
            "max_iter": int(cfg.max_iter),
            "tol": float(cfg.tol),
            "acceptable_tol": float(cfg.acceptable_tol),
            "max_wall_time": float(cfg.max_wall_time_s),
            "mu_strategy": cfg.mu_strategy,
            "linear_solver": cfg.linear_solver,
        }
        if spec.warm:
            ipopt.update(
                {
                    "warm_start_init_point": "yes",
                    "mu_init": float(cfg.warm_mu_init),
                    "warm_start_bound_push": float(cfg.warm_bound_push),
                    "warm_start_mult_bound_push": float(cfg.warm_bound_push),
                }
            )
        stop = (lambda: time.perf_counter() >= self._stop_at) if cfg.budget_s is not None else None
        built = build_nlp(
            spec,
            self.model,
            self.parts,
            (self.Q_s, self.Q_u, self.Q_terminal, self.u_hover),
            self.horizon,
            cfg.d_min_m,
            (cfg.slack_linear, cfg.slack_quadratic),
            cfg.state_bounds,
            ipopt,
            stop,
            cfg.jit,
        )
        self._nlps[spec] = built
        return built

    def _initial_guess(
        self,
        s0: np.ndarray,
        nlp: OBCANLP,
        chosen: list[Polytope],
        keys: tuple[str, ...],
        w: _Warm | None,
        k: int,
        use_mult: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Primal guess (inputs shifted and rolled out, known obstacles' duals shifted, new ones a face guess) and,
        with ``use_mult``, IPOPT's multipliers shifted the same way (zero for new constraints)."""
        T = self.horizon
        U = shifted_inputs(w.inputs, k) if w is not None else np.tile(self.u_hover, (T, 1))
        with torch.no_grad():
            S = self.model.rollout(torch.as_tensor(s0), torch.as_tensor(U)).numpy()
            R = self.model.rotation(torch.as_tensor(S)).numpy()  # (T+1, 3, 3)
        x0 = np.zeros(nlp.n_x)
        x0[nlp.x_idx["S"]] = S[1:]
        x0[nlp.x_idx["U"]] = U
        lam_x0, lam_g0 = np.zeros(nlp.n_x), np.zeros(nlp.n_g)
        if use_mult:
            remap(nlp.x_idx, w.nlp.x_idx, w.lam_x, lam_x0, k)
            remap(nlp.g_idx, w.nlp.g_idx, w.lam_g, lam_g0, k)
        old = {key: jj for jj, key in enumerate(w.keys)} if w is not None else {}
        for j, ob in enumerate(chosen):
            jj = old.get(keys[j])
            if jj is not None and w.nlp.spec.faces[jj] == nlp.spec.faces[j]:
                remap(nlp.obs_x[j], w.nlp.obs_x[jj], w.x, x0, k)
                if use_mult:
                    remap(nlp.obs_x[j], w.nlp.obs_x[jj], w.lam_x, lam_x0, k)
                    remap(nlp.obs_g[j], w.nlp.obs_g[jj], w.lam_g, lam_g0, k)
                continue
            self._face_guess(x0, nlp.obs_x[j], ob, S, R, nlp.spec)
        return x0, lam_x0, lam_g0

    def _face_guess(
        self, x0: np.ndarray, ox: dict[str, np.ndarray], ob: Polytope, S: np.ndarray, R: np.ndarray, spec: NLPSpec
    ) -> None:
        """Duals of a new obstacle: per slot and part the face most separating the part's centre (at every end),
        ``lam = e_k`` (``||A^T lam|| = 1``), ``mu`` by NNLS of ``G^T mu = -R^T a``, the slack that makes the guess
        meet ``d_min``."""
        A, b = np.asarray(ob.A), np.asarray(ob.b)
        ends = _ends(self.horizon, spec.swept)
        for i, part in enumerate(self.parts):
            G, h, c = np.asarray(part.A), np.asarray(part.b), np.asarray(part.center)
            centres = [S[e, 0:3] + R[e] @ c for e in ends]  # (T, 3) per end
            gaps = np.min([ctr @ A.T - b for ctr in centres], 0)  # (T, F)
            kk = np.argmax(gaps, 1)
            x0[ox["lam"][np.arange(self.horizon), i, kk]] = 1.0
            low = np.full(self.horizon, np.inf)
            for e, idx in enumerate(ends):
                for t in range(self.horizon):
                    m_, _ = nnls(G.T, -R[idx[t]].T @ A[kk[t]])
                    x0[ox[f"mu{i}_{e}"][t]] = m_
                    low[t] = min(low[t], float(A[kk[t]] @ S[idx[t], 0:3] - b[kk[t]] - h @ m_))
            if spec.soft:
                x0[ox[f"sl{i}"]] = np.maximum(0.0, self.config.d_min_m - low)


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

"""The paper's planner: scale-based collision-avoidance MPC solved by ADMM (section IV), under the supervisor.

Problem (paper eq. MPC_opt_origin): tracking cost of :class:`~flightstack.solvers.state_qp.StateInputQP`
(``||s_t - s_ref_t||^2_{Q_s} + ||u_t - u_hover||^2_{Q_u}``, hover-referenced input effort, plus input-rate terms
``R_du``) subject to the quadrotor model, box bounds and, for every robot part i, obstacle j and predicted step
t = 1..T, the scale-based constraints ``y_ijt = (lambda, mu, gamma) >= 0``, ``b_i^T lambda = 1``,
``T_ijt(s_t, mu, gamma) = 0``, ``R_ijt(s_t, lambda, mu) = 0`` (``T`` uses ``1 + alpha_margin`` in place of 1, so a
converged plan certifies ``alpha* >= 1 + alpha_margin``).

The pieces, one module each:

- :mod:`~flightstack.planners.admm_config`: the settings (:class:`ScaleADMMConfig`);
- :mod:`~flightstack.planners.admm_iteration`: the iterate and the three ADMM steps (dual, state, multipliers);
- :mod:`~flightstack.planners.admm_warm_start`: the warm start across MPC steps;
- :mod:`~flightstack.planners.admm_escape`: the local-minimum escape (detour candidates);
- this module: :class:`ScaleADMMOptimizer` (one ``solve(problem, warm)``: the ADMM from the warm start, the plan
  = the last iterate's inputs rolled out through the nonlinear model, its exact check, the escape) and
  :class:`ScaleADMMPlanner`, the optimizer under :class:`~flightstack.planners.supervisor.SupervisedPlanner`
  (obstacle selection, reference governor, acceptance check, fallback chain).

``ScaleADMMConfig.paper_exact()`` switches this project's additions off (every triple in the ADMM, the true
obstacles, the paper's cost, no escape, the samples-only check, the time-indexed reference).

Performance note: every tensor here is small; on a small CPU shared with other processes, torch and BLAS thread
pools oversubscribe the cores and make small ops much slower. Run the planner process with
``torch.set_num_threads(1)`` and ``OMP_NUM_THREADS=OPENBLAS_NUM_THREADS=1`` (tools/bench_mpc.py does).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from typing import Any

import numpy as np
import torch

from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorLimits, QuadrotorModel
from flightstack.planners.admm_config import ScaleADMMConfig
from flightstack.planners.admm_escape import LocalMinimumEscape
from flightstack.planners.admm_iteration import ADMMGeometry, ADMMIteration, ADMMState, ADMMStats
from flightstack.planners.admm_warm_start import WarmStart
from flightstack.planners.base import MovingObstacle, Plan, PlanStatus
from flightstack.planners.clearance import face_growth
from flightstack.planners.safety import PartsPack, SafetyReport, rollout_np
from flightstack.planners.supervisor import Candidate, Problem, Scene, SupervisedPlanner, SupervisorConfig, make_scene
from flightstack.solvers.lcp import lemke_kernel_available
from flightstack.solvers.state_qp import StateInputQP, tracking_cost

logger = logging.getLogger(__name__)

__all__ = ["ScaleADMMConfig", "ScaleADMMOptimizer", "ScaleADMMPlanner", "ADMMState"]

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


class ScaleADMMOptimizer(ADMMIteration, WarmStart, LocalMinimumEscape):
    """The proposed optimizer (module docstring): ``solve(problem, warm) -> Candidate``.

    Args:
        config: :class:`ScaleADMMConfig`, a dict of its fields, or None for the defaults.
        parts: robot parts in the body frame (default :func:`~flightstack.geometry.robot.quadrotor_body`).
        model: prediction model (default from the config's ``model_*`` fields at ``dt_s``).
    """

    name = "scale_admm"

    def __init__(
        self,
        config: ScaleADMMConfig | dict[str, Any] | None = None,
        parts: list[Polytope] | None = None,
        model: QuadrotorModel | None = None,
    ) -> None:
        if isinstance(config, dict):
            config = ScaleADMMConfig.from_dict(config)
        self.config = config or ScaleADMMConfig()
        cfg = self.config
        self.model = model or QuadrotorModel(
            dt_s=cfg.dt_s,
            tau_att_s=cfg.model_tau_att_s,
            drag_per_s=cfg.model_drag_per_s,
            limits=QuadrotorLimits(max_tilt_rad=cfg.model_max_tilt_rad, max_speed_xy_mps=cfg.model_max_speed_xy_mps,
                                   max_speed_z_mps=cfg.model_max_speed_z_mps,
                                   thrust_acc_min_mps2=float(cfg.model_thrust_acc_range_mps2[0]),
                                   thrust_acc_max_mps2=float(cfg.model_thrust_acc_range_mps2[1])),
        )
        if abs(self.model.dt_s - cfg.dt_s) > 1e-12:
            raise ValueError(f"model.dt_s {self.model.dt_s} differs from ScaleADMMConfig.dt_s {cfg.dt_s}")
        self.dt_s = cfg.dt_s
        self.horizon = cfg.horizon
        self.parts = list(parts) if parts is not None else quadrotor_body()
        self.parts_pack = PartsPack.from_parts(self.parts)
        self.dtype = _DTYPES[cfg.dtype]
        self.device = torch.device(cfg.device)
        if self.device.type == "cpu":  # build/load the compiled CPU Lemke kernel now (~2 s once), never in plan()
            lemke_kernel_available()
        tk = {"dtype": self.dtype, "device": self.device}
        self._A = torch.as_tensor(self.parts_pack.A, **tk)
        self._b = torch.as_tensor(self.parts_pack.b, **tk)
        self._c = torch.as_tensor(self.parts_pack.centers, **tk)
        self._r_part_min = float(min(p.chebyshev_center()[1] for p in self.parts))
        s_min, s_max = self.model.state_bounds()
        u_min, u_max = self.model.input_bounds()
        self.qp = StateInputQP(
            cfg.horizon,
            Q_s=np.asarray(cfg.Q_s, float),
            Q_u=np.asarray(cfg.Q_u, float),
            Q_terminal=None if cfg.Q_terminal is None else np.asarray(cfg.Q_terminal, float),
            s_min=s_min if cfg.state_bounds else None,
            s_max=s_max if cfg.state_bounds else None,
            u_min=u_min,
            u_max=u_max,
            u_hover=self.model.hover_input().numpy(),
            R_du=None if cfg.R_du is None else np.asarray(cfg.R_du, float),
            eps_abs=cfg.qp_eps_abs,
            eps_rel=cfg.qp_eps_rel,
        )
        self._supervisor_config = SupervisorConfig.from_config(cfg)
        self._warm: ADMMState | None = None
        self._prev_plan: Plan | None = None  # the plan the vehicle flies (its first input: the input-rate reference)
        self._problem: Problem | None = None  # the call in progress (its exact check)
        self._checker: Any = None  # the supervisor's check(states, scene) for calls outside plan() (tests)
        self.last_iterate: ADMMState | None = None
        self._iter_times: deque[float] = deque(maxlen=32)
        self._stall_pos: deque[np.ndarray] = deque(maxlen=64)
        self._escape_pending = False  # the escape wanted to run but had no time left: reserve it next tick
        self._escape_next = 0  # rotation over the detour guides (those not tried for lack of time go first)
        self._r_body = float(max(np.linalg.norm(p.vertices(), axis=1).max() for p in self.parts))

    def reset(self) -> None:
        """Forget the iterate and the stall history (new flight)."""
        self._warm = None
        self._prev_plan = None
        self.last_iterate = None
        self._stall_pos.clear()
        self._escape_pending = False
        self._escape_next = 0

    # ------------------------------------------------------------------ one MPC step
    def solve(self, problem: Problem, warm: ADMMState | None) -> Candidate:
        """The ADMM from ``warm`` (shifted to now) until the stopping criteria, the cap or the deadline; the plan is
        the last iterate's inputs rolled out from the measured state, checked exactly; when the plans stall (or this
        one is unusable while stalled), the escape's detour candidates (module :mod:`admm_escape`)."""
        cfg = self.config
        t_start = problem.t_start_s
        self._problem = problem
        self._warm = warm
        self._prev_plan = problem.prev_plan
        s0_np = problem.s0
        s_ref = problem.s_ref
        geom = self.geometry_of(problem.scene)
        chosen, keys = problem.scene.obstacles, problem.scene.keys
        s0 = torch.as_tensor(s0_np, dtype=self.dtype, device=self.device)
        it = self._initial_iterate(s0, problem.t_s, geom, keys)
        stats = ADMMStats()

        # the whole call stays inside budget_s: on a tick where the escape can fire, the plain ADMM gets
        # (1 - escape_share) of it and the detour candidates share the rest; when the last blocked tick had no time
        # left for the candidates (escape pending), they go first this tick and the plain ADMM gets what is left
        deadline_s = t_start + cfg.budget_s
        escape_armed = cfg.escape and geom.M > 0 and (self._escape_pending or self._may_block(s0_np))
        escape_note = ""
        esc = None
        escaped_first = escape_armed and self._escape_pending
        if escaped_first:
            esc = self._escape_from_warm_start(it, s0, s0_np, s_ref, geom, chosen, keys, stats, deadline_s)
        main_deadline_s = t_start + cfg.budget_s * (1.0 - cfg.escape_share) if escape_armed else deadline_s
        status, k_done, r_pri, r_dual, failure = PlanStatus.MAX_ITERATIONS, 0, math.nan, math.nan, ""
        states = inputs = None
        report: SafetyReport | None = None
        t_loop = 0.0
        if esc is None:
            t_loop0 = time.perf_counter()
            status, k_done, r_pri, r_dual, failure = self._admm(
                it, geom, s0, s_ref, stats, deadline_s if escaped_first else main_deadline_s)
            t_loop = time.perf_counter() - t_loop0
            self.last_iterate = it
            inputs = it.inputs.detach().cpu().numpy()
            states = rollout_np(self.model, s0_np, inputs)
            usable = not failure
            if usable:
                report = self._check(states, geom)
                usable = report.safe
            if cfg.escape and geom.M > 0:
                fire = self._stall_update(states if not failure else None, usable, s_ref, s0_np)
                if fire and not escaped_first:
                    own_cost = self.tracking_cost(states, inputs, s_ref) if usable else math.inf
                    esc = self._escape(s0, s0_np, s_ref, geom, chosen, keys, report, stats, own_cost, deadline_s)
        if esc is not None:
            it, states, inputs, report, status, k_done, escape_note = esc
            failure = ""
            self.last_iterate = it
            self._stall_pos.clear()
        dyn_defect = float(np.max(np.abs(states - it.states.detach().cpu().numpy())))
        it.t0_s = problem.t_s
        return Candidate(
            states=states, inputs=inputs, status=PlanStatus.FAILED if failure else status, iterations=k_done,
            failure=failure, report=report, label="ADMM plan", summary=f"after {k_done} iterations ({status.name})",
            message=f"{status.name.lower()} after {k_done} iterations", note=escape_note,
            residuals={"primal": float(r_pri), "dual": float(r_dual), "dynamics_defect": dyn_defect},
            timings_s={"dual": stats.dual_s, "state": stats.state_s, "multiplier": stats.multiplier_s, "loop": t_loop},
            n_lcps=stats.n_lcps,
            info={"lemke_pivots": stats.lemke_pivots, "lemke_warm_hits": stats.n_warm_hits,
                  "lemke_piqp_fallback": stats.n_lemke_fallback, "n_active_triples": stats.n_active_last,
                  "residual_history": stats.history},
            warm=None if failure else it,
        )

    # ------------------------------------------------------------------ helpers
    def _check(self, states: np.ndarray, geom: ADMMGeometry) -> SafetyReport:
        """The supervisor's exact check of ``states`` against the obstacles of ``geom`` (timed there)."""
        if self._problem is not None and self._problem.scene is geom.scene:
            return self._problem.check(states)
        if self._checker is None:
            raise RuntimeError("scale_admm: no exact check outside a plan() call (not under a supervisor)")
        return self._checker(states, geom.scene)

    def _check_time_s(self) -> float:
        """Expected duration of one exact check (the supervisor's running mean)."""
        return 0.005 if self._problem is None else self._problem.check_time_s()

    def tracking_cost(self, states: np.ndarray, inputs: np.ndarray, s_ref: np.ndarray) -> float:
        """The MPC's tracking cost of a plan against the reference window ``s_ref (T+1, 9)``."""
        q = self.qp
        return tracking_cost(states, inputs, s_ref, q.Q_s, q.Q_u, q.Q_terminal, q.u_hover)

    def geometry_of(self, scene: Scene) -> ADMMGeometry:
        """The ADMM's tensors of ``scene``: per face, its obstacles (grown by the clearance ``c_f``) grown further by
        ``max(obstacle_inflation_m - c_f, obstacle_slack_m)`` (unit normals: offsets in metres), per predicted step
        t = 1..T ``d_j(t) = d_j + C_j tau_j(t)`` for moving obstacles."""
        tk = {"dtype": self.dtype, "device": self.device}
        T = self.horizon
        pack, cfg, cl = scene.pack, self.config, scene.clearance
        C = torch.as_tensor(pack.C, **tk)
        grown = face_growth(pack.C, cl.horizontal_m, cl.vertical_m)  # (M, F): what the clearance grew each face by
        extra = np.maximum(cfg.obstacle_inflation_m - grown, cfg.obstacle_slack_m)
        d = torch.as_tensor(pack.d + extra, **tk)
        if pack.trans is None:
            d_t = d[None].expand(T, -1, -1)
        else:
            d_t = d[None] + torch.einsum("mfa,tma->tmf", C, torch.as_tensor(pack.trans, **tk))
        return ADMMGeometry(self._A, self._b, self._c, C, d_t, scene, float(extra.max()) if extra.size else 0.0)

    def _geometry(self, chosen: list[Polytope], movers: list[MovingObstacle | None] | None = None,
                  t0_s: float = 0.0) -> ADMMGeometry:
        """:meth:`geometry_of` a scene of the obstacles ``chosen`` (as they are at ``t0_s``)."""
        sc = self._supervisor_config
        return self.geometry_of(make_scene(chosen, movers, t0_s, self.dt_s, self.horizon, sc.obstacle_faces))


class ScaleADMMPlanner(SupervisedPlanner):
    """The proposed planner: :class:`ScaleADMMOptimizer` under the supervisor (same arguments)."""

    def __init__(
        self,
        config: ScaleADMMConfig | dict[str, Any] | None = None,
        parts: list[Polytope] | None = None,
        model: QuadrotorModel | None = None,
    ) -> None:
        opt = ScaleADMMOptimizer(config, parts, model)
        super().__init__(opt, rebuild=lambda cfg: ScaleADMMPlanner(cfg, opt.parts, opt.model))
        opt._checker = self._timed_check

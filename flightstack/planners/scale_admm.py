"""The paper's planner: scale-based collision-avoidance MPC solved by ADMM (section IV).

Problem (paper eq. MPC_opt_origin): tracking cost of :class:`~flightstack.solvers.state_qp.StateInputQP`
(``||s_t - s_ref_t||^2_{Q_s} + ||u_t - u_hover||^2_{Q_u}``, hover-referenced input effort) subject to the
quadrotor model, box bounds and, for every robot part i, obstacle j and predicted step t = 1..T, the scale-based
constraints ``y_ijt = (lambda, mu, gamma) >= 0``, ``b_i^T lambda = 1``, ``T_ijt(s_t, mu, gamma) = 0``,
``R_ijt(s_t, lambda, mu) = 0`` (design.md section 3; ``T`` uses ``1 + alpha_margin`` in place of 1, so a
converged plan certifies ``alpha* >= 1 + alpha_margin``).

One ADMM iteration (scaled multipliers ``zeta (N,M,T)``, ``xi (N,M,T,3)``):

1. :meth:`ScaleADMMPlanner.dual_update`: all N*M*T dual QPs ``min 1/2||K^T y + bb||^2`` at the current states,
   one batched Lemke call (:func:`~flightstack.solvers.dual_lcp.solve_dual_qps`), warm-started from the last basis.
2. :meth:`ScaleADMMPlanner.state_update`: one SQP step of the state/input NLP: dynamics, ``R(s)`` and ``rho(s)``
   linearised about the current iterate, so ``sigma/2 ||T + zeta||^2 + sigma/2 ||R + xi||^2`` is a quadratic
   ``1/2 s_t^T H_t s_t + g_t^T s_t`` per step (``H_t = sigma sum_ij J^T J``, assembled batched in torch), and one
   sparse piqp QP (set up once, updated in place).
3. :meth:`ScaleADMMPlanner.multiplier_update`: ``zeta += T(s, mu, gamma)``, ``xi += R(s, lambda, mu)`` at the new
   states and duals (Gauss-Seidel order as in Boyd et al., which the paper cites).

Stopping (paper): ``sum ||zeta^{k+1} - zeta^k||^2 + ||xi^{k+1} - xi^k||^2 <= eps_pri`` and
``sum ||lambda^{k+1} - lambda^k||^2 + ||mu^{k+1} - mu^k||^2 <= eps_dual``, an iteration cap and a compute budget
(``PlanStatus.DEADLINE``). The returned plan is the inputs of the last iterate rolled out through the nonlinear
model from the measured state, checked with the exact alpha* (:mod:`flightstack.planners.safety`); an unsafe plan
or a solver failure is replaced by the previous plan's states shifted to now and continued by braking from its end
(``fallback_tracks_states``: the path the autopilot was tracking, re-checked against the obstacles now), else a braking
trajectory from the measured state.

Warm start across MPC steps: states, inputs, duals, multipliers and Lemke bases shifted by the elapsed steps and
remapped by obstacle identity (:func:`~flightstack.planners.obstacle_select.obstacle_keys`).

Beyond the paper (all on by default; ``ScaleADMMConfig.paper_exact()`` switches them off, the paper's algorithm
stays selectable; measured on closed-loop lockstep flights with the rotorpy plant, ``compute_scale=0``):

- ``active_alpha=0.05`` (``None`` = paper): the ADMM only carries the triples whose exact alpha* at the iterate is
  below ``1 + alpha_margin + active_alpha`` (the others are strictly feasible, their multipliers 0). In the paper's
  splitting every (i, j, t) term pins its part's distance to the obstacle during the state update (the min-norm
  dual solution scales mu so that T = 0 with gamma = 0), so the full ADMM converges slowly on small robot parts
  (see tests/test_scale_admm.py for the measured gaps to the reference NLP); the paper-exact planner timed out in
  every scenario, the active set converges in a few iterations (median 14 ms at M = 32, T = 16).
- ``obstacle_inflation_m=0.1``: the ADMM plans around obstacles grown by 0.1 m (alpha margins are relative to a
  part's size; a metric clearance covers the autopilot's tracking error, measured median 1.3 cm, p95 4 cm, max
  16-20 cm). The safety check uses the true obstacles (``safety_inflation_m`` can grow them too). 0.1 m is the
  largest value that still threads the ``gap`` scenario's 0.30 m slot (0.08 m thick body).
- ``R_du``: input-rate weights (8x the first choice since the paper benchmark showed the latency step, see the
  config). Without them the unconverged iterates chattered between the input bounds (roll and
  pitch at +-35 deg, yaw rate at its limit, thrust at 0.3 g / 2 g in alternate plans) and the autopilot overshot
  to 58 deg of roll before colliding in the paper world (seed 0).
- ``safety_substeps=2``: the exact check also tests the pose halfway between samples (linear interpolation, as
  the setpoint is interpolated), so a plan cannot clip an obstacle corner between two 0.1 s samples.
- local-minimum escape (``escape``): MPC with a time-indexed reference stalls in front of an obstacle straight on
  the reference (``wall`` scenario: 16 s timeout pressed against the wall). When ``escape_after`` consecutive plans
  end more than ``escape_lag_m`` from the reference's end and progress less than ``escape_progress_m`` over the
  horizon while the vehicle moved less than ``escape_motion_m`` (or the plan itself is unsafe while stalled), the
  planner also solves detour guesses around the obstacle that limits the plan (left, right, up, down by the
  smallest offset that clears its vertices, then forward past it; each a dynamically consistent QP rollout, then
  ``escape_iterations`` ADMM iterations with the true reference) and flies the cheapest safe one when its tracking
  cost beats ``escape_gain`` times the plan's own. The next steps warm-start from it, so the detour is kept.
  The escape shares ``budget_s``: on a tick where it can fire the plain ADMM stops at ``1 - escape_share`` of the
  budget and the candidates split the rest (rotating order across ticks when time runs out), so plan() never
  overruns its budget because of it (measured before: up to 211 ms for 4 candidates of 50 ms each).
- opt-in, committed trajectories (``stop_check``, :mod:`flightstack.planners.contingency`): a plan is accepted only when
  it, followed by ``stop_steps`` steps of braking from its last state, is collision-free; that whole trajectory is
  committed, and when a later tick has no usable plan the fallback is the committed trajectory's remainder (its
  states, re-checked against the obstacles seen since) rather than braking from scratch. Measured before: in the
  paper world most collisions happened while braking from scratch, with that braking trajectory itself unsafe.
- reference governor (``reference_lead_s``, default 0.5 s, :mod:`flightstack.planners.reference_governor`): the
  time-indexed reference is tracked from at most ``reference_lead_s`` ahead of the vehicle's projection onto it, so a
  vehicle that fell behind (detour, fallback, escape) does not sprint to catch up (measured with the time-indexed
  reference: 7-10 m/s in the dense half against a 4 m/s reference). Opt-in until the converging fallback, on since
  (see the field's comment for the measurement). ``stop_check`` and ``relax_bounds_to_brake`` stay off: they did not
  raise the paper-world success rate (see ``stop_check``'s comment).
- opt-in, ``relax_bounds_to_brake``: a measured state outside the model's speed/tilt box makes the hard-bounded
  state QP infeasible (every such tick was a fallback replaying old inputs); the bounds are widened per step to
  contain the braking rollout from the measured state.
- the prediction model's attitude time constant / drag are config fields (``model_tau_att_s``,
  ``model_drag_per_s``, defaults = QuadrotorModel's 0.15 s and 0.1 /s). One-step prediction errors against the
  rotorpy plant (paper world seed 2, 250 plans): tau 0.15 s / drag 0.1: velocity median 0.11 m/s (p95 0.18), roll
  and pitch median 1.5 deg (p95 14); tau 0.3 / drag 0.3 fits better (0.05 / 0.12 m/s, 0.8 / 5.6 deg: the
  autopilot tracks the acceleration setpoint, which lags a first-order attitude response), but flew worse: with it
  the ``gap`` slot timed out (0.1 m clearance) and tau 0.2 / drag 0.2 collided in the paper world (seed 0).

Performance note: every tensor here is small; on a 2-core CPU shared with other processes, torch and BLAS thread
pools of 2 oversubscribe the cores and make small ops 10-100x slower (measured). Run the planner process with
``torch.set_num_threads(1)`` and ``OMP_NUM_THREADS=OPENBLAS_NUM_THREADS=1`` (tools/bench_mpc.py does).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import scipy.linalg
import torch

from flightstack.collision.dual_qp import DualQPBatch, build_dual_qp
from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorLimits, QuadrotorModel
from flightstack.planners.base import (
    STATE_DIM,
    YAW,
    MovingObstacle,
    Plan,
    PlanStatus,
    Reference,
    VehicleState,
    obstacle_snapshot,
)
from flightstack.planners.baseline_setup import check_optional_nonnegative, config_from_dict
from flightstack.planners.contingency import CommittedTrajectory, with_stop
from flightstack.planners.obstacle_select import PAPER_SENSING_BOX_M, select_obstacles
from flightstack.planners.reference_governor import DEFAULT_LEAD_S, ReferenceGovernor, reference_window
from flightstack.planners.safety import (
    ObstaclePack,
    PartsPack,
    SafetyReport,
    brake_trajectory,
    check_trajectory,
    rollout_np,
    sat_min_scale_triples,
    scale_lower_bound,
    shifted_inputs,
)
from flightstack.solvers.dual_lcp import solve_dual_qps
from flightstack.solvers.lcp import lemke_kernel_available
from flightstack.solvers.state_qp import StateInputQP, tracking_cost

logger = logging.getLogger(__name__)

__all__ = ["ScaleADMMConfig", "ScaleADMMPlanner", "ADMMState"]

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


# (field names, integer?, lower bound, bound excluded?, what is expected) checked by ScaleADMMConfig.__post_init__
_CONFIG_RANGES: tuple[tuple[tuple[str, ...], bool, float, bool, str], ...] = (
    (("horizon", "escape_after", "escape_iterations", "safety_substeps", "max_iterations", "stop_steps"), True, 1,
     False,
     "an int >= 1"),
    (("max_obstacles",), True, 0, False, "an int >= 0"),
    (("dt_s", "sigma", "budget_s", "model_tau_att_s", "model_max_tilt_rad", "model_max_speed_xy_mps",
      "model_max_speed_z_mps", "escape_lag_m", "escape_progress_m",
      "escape_motion_m", "escape_clearance_m", "escape_max_offset_m", "escape_budget_s", "escape_gain",
      "fallback_converge_omega_radps", "fallback_converge_zeta"),
     False, 0.0, True, "a finite number > 0"),
    (("eps_pri", "eps_dual", "alpha_margin", "safety_margin", "safety_lp_band", "obstacle_inflation_m",
      "model_drag_per_s", "state_prox", "safety_inflation_m", "fallback_track_tol_m", "fallback_track_tol_mps",
      "fallback_converge_max_m", "fallback_converge_max_mps"),
     False, 0.0, False, "a finite number >= 0"),
)


@dataclass(frozen=True)
class ScaleADMMConfig:
    """Settings of :class:`ScaleADMMPlanner` (paper values where the paper gives them).

    Weights are diagonals: ``Q_s`` over ``(p (3), v (3), roll, pitch, yaw)``, ``Q_u`` over
    ``(roll_cmd, pitch_cmd, yaw_rate_cmd, thrust_acc)`` measured from hover.
    """

    horizon: int = 16  # T (paper)
    dt_s: float = 0.1  # paper
    sigma: float = 300.0  # ADMM penalty (paper)
    Q_s: tuple[float, ...] = (4.0, 4.0, 4.0, 0.5, 0.5, 0.5, 0.1, 0.1, 0.5)
    Q_u: tuple[float, ...] = (0.5, 0.5, 0.2, 0.05)
    Q_terminal: tuple[float, ...] | None = None
    # input-rate weights (beyond the paper's cost): without them the unconverged iterates chatter between the input
    # bounds and the autopilot's attitude overshoots (measured 58 deg roll on a 35 deg plan in the paper world). 8x
    # the first choice (1, 1, 0.5, 0.02): a plan takes effect after its compute time, while the vehicle flies the
    # previous one, so the setpoint steps where consecutive plans differ, and the tracking error that step causes
    # (10-30 cm after DEADLINE plans at high acceleration; with zero latency, compute_scale 0, paper seeds 0-39
    # reached the goal 39/40) is what the thin plans could not absorb; smoother consecutive plans step less. Paper
    # seeds 0-79 (compute_scale 1, 2 workers, with active_exit_alpha 1.0): 73/80 reached the goal against 68/80
    R_du: tuple[float, ...] | None = (8.0, 8.0, 4.0, 0.16)
    max_iterations: int = 25
    min_iterations: int = 1
    eps_pri: float = 1e-4  # paper's primal criterion (sum over all i, j, t)
    eps_dual: float = 1e-2  # paper's dual criterion (sum over all i, j, t); chosen empirically (the paper says so)
    budget_s: float = 0.080  # compute deadline per plan() call
    alpha_margin: float = 0.1  # ADMM targets alpha* >= 1 + alpha_margin
    safety_margin: float = 0.0  # a plan is accepted when alpha* >= 1 + safety_margin (exact check)
    safety_exact_lp: bool = True  # re-solve the deciding triples with the exact LP
    safety_lp_band: float = 0.02
    # the safety check tests the obstacles grown by this much (m): a certified clearance for the tracking error
    safety_inflation_m: float = 0.0
    # poses checked per 0.1 s step (linearly interpolated between the samples, as the setpoint is): 1 = samples only
    safety_substeps: int = 2
    sensing_box_m: tuple[float, float, float] = PAPER_SENSING_BOX_M
    max_obstacles: int = 32
    obstacle_faces: int = 6  # pad obstacles to at least this many faces (stable batch shapes)
    # the ADMM plans around obstacles grown by this much (faces pushed out, metres): a clearance in metres for the
    # autopilot's tracking error (alpha margins are relative to each part's size). The safety check uses the
    # true obstacles. 0 = the paper.
    obstacle_inflation_m: float = 0.1
    warm_start: bool = True
    state_bounds: bool = True
    # soft speed/tilt bounds (l1 + l2 penalised slacks) keep the state QP feasible when the measured state is outside
    # the box, but flew worse in the paper world (8 seeds, compute_scale 1: 1/8 successes against 5/8 with hard
    # bounds: the plans then overshoot the speed limit), so hard is the default
    soft_state_bounds: bool = False
    # a measured state outside (or within 10 % of) the model's speed/tilt box: the hard bounds are widened per step
    # to contain the braking rollout from it (a feasible trajectory), so the state QP stays feasible and slows the
    # vehicle back into the box. Without it the QP is infeasible on every such tick and the fallback replays the
    # previous plan's inputs: measured in the wall scenario, a runaway to 11 m/s into the ground
    relax_bounds_to_brake: bool = False
    # fallback: the unsafe new plan cut to its last safe step plus a braking tail, tried before the shifted previous
    # plan (PlanStatus.TRUNCATED). Off: with it the deterministic paper flight seed 2 (budget 30 s, no latency)
    # collided, without it seeds 0-2 reach the goal; its effect with real latency is not measured separately
    truncate_unsafe_plans: bool = False
    # committed trajectories (:mod:`flightstack.planners.contingency`): a plan is accepted only when it followed by
    # ``stop_steps`` steps of braking from its last state is collision-free too; that whole trajectory is the
    # fallback of the next ticks (its remainder, as verified), so a failing tick never has to brake from scratch
    # Opt-in: over 40 paper seeds (compute_scale 1, with the prioritized-mixer plant) the defaults reached the goal in
    # 30/40 flights, stop_check + reference_lead_s 0.5 + relax_bounds_to_brake in 26/39 (2 timeouts); with rotorpy's
    # clipping mixer (before the plant fix) 12/40 against 14/40
    stop_check: bool = False
    stop_steps: int = 20
    # the fallback flies the previous plan's states (shifted to now, continued by braking from its end) as the
    # autopilot was tracking them; False = the previous plan's inputs re-rolled from the measured state (the prediction
    # model's error then bends the path: measured in the paper world, the re-rolled path was often unsafe where the
    # tracked one had been verified a tick before)
    fallback_tracks_states: bool = True
    # ... while the vehicle is on it: the planner ran a tick before and the measured state is this close to the
    # remainder's first state; else (a failsafe hold in between, or the vehicle off it) the inputs are re-rolled
    fallback_track_tol_m: float = 0.3
    fallback_track_tol_mps: float = 0.3
    # off it (but within fallback_converge_max_m / _mps): a candidate that converges onto the remainder as the
    # autopilot's position loop would (error e'' = -2 zeta omega e' - omega^2 e from the measured offset), checked
    # like the others; it comes before the re-roll, and counts for the NOT SAFE choice. Measured on paper seeds 0-79
    # (compute_scale 1, 2 workers): 64/80 reached the goal against 56/80 without it (fewer collisions on a NOT SAFE
    # braking fallback); over 100 trials (tools/results/bench_paper) 77% against 75% before it: within the noise
    fallback_converge: bool = True
    fallback_converge_omega_radps: float = 2.5
    fallback_converge_zeta: float = 0.8
    fallback_converge_max_m: float = 1.0
    fallback_converge_max_mps: float = 1.5
    dtype: str = "float64"
    device: str = "cpu"
    lemke_fallback: bool = True  # piqp re-solve of uncertified dual QPs inside solve_dual_qps
    lemke_polish: bool = False  # polish = exact vertex of the unregularised LCP (can jump between equal duals)
    # None: all N*M*T triples (paper). Else only the triples with alpha* < 1 + alpha_margin + active_alpha at the
    # iterate enter the dual update and the state QP (an active set; hysteresis keeps a triple once it entered)
    active_alpha: float | None = 0.05
    active_hysteresis: bool = True
    # hysteresis exit: at the start of a plan() call, a triple of the warm start's active set whose alpha* (a
    # certified lower bound) at the shifted iterate is above the entry threshold plus this leaves the set, its
    # multipliers reset to 0 (within one call the set only grows: exits between iterations made a cold start with the
    # 8x R_du swing around a box ahead, unsafe after 25 iterations); None = once in, it stays (while the obstacle is
    # selected). Measured: with None, the triples of obstacles passed long ago stay active with frozen multipliers,
    # and those bias the converged plans (a planner that flew the paper world hovered 0.6-0.8 m from an open goal,
    # 80 active triples of obstacles >= 5 m away, where a fresh planner's plan ends at the goal). 1.0 on paper seeds
    # 0-79 (compute_scale 1, 2 workers) with the first R_du gave 68/80 with no timeout against 68/80 with 3 timeouts,
    # with twice the fallback plans (3.1 % against 1.5 % of the ticks); with the 8x R_du, 73/80 and no timeout
    active_exit_alpha: float | None = 1.0
    qp_eps_abs: float = 1e-7
    qp_eps_rel: float = 1e-8
    # local-minimum escape (beyond the paper; see ScaleADMMPlanner._escape): after ``escape_after`` consecutive
    # stalled plans (end > escape_lag_m from the reference's end, progress < escape_progress_m over the horizon)
    # during which the vehicle moved less than escape_motion_m, detour guesses around the limiting obstacle are
    # solved too and the cheapest safe one is flown (also right away when the plan itself is unsafe and stalled)
    escape: bool = True
    escape_after: int = 10
    escape_lag_m: float = 1.0
    escape_progress_m: float = 0.5
    escape_motion_m: float = 0.25
    escape_clearance_m: float = 0.4
    escape_max_offset_m: float = 3.0
    escape_min_z_m: float = 0.5
    escape_iterations: int = 10
    escape_budget_s: float = 0.05  # at most this per candidate, inside budget_s
    # share of budget_s kept for the escape on a tick where it can fire (the plain ADMM gets the rest); the
    # candidates share what is left of budget_s, tried in rotating order across ticks when it runs out
    escape_share: float = 0.5
    escape_gain: float = 0.9  # a candidate must cost less than this times the plan's own tracking cost
    # proximal weight on the state change per ADMM state update (a damped SQP step; 0 = the plain SQP step)
    state_prox: float = 0.0
    # prediction model used when no ``model`` is passed: QuadrotorModel(tau_att_s=..., drag_per_s=...)
    # (QuadrotorModel's defaults; a slower fit to the rotorpy plant flew worse, see the module docstring)
    model_tau_att_s: float = 0.15
    model_drag_per_s: float = 0.1
    model_max_tilt_rad: float = math.radians(35.0)
    model_max_speed_xy_mps: float = 6.0  # per axis (east, north); soft bound, see soft_state_bounds
    model_max_speed_z_mps: float = 3.0
    model_thrust_acc_range_mps2: tuple[float, float] = (0.3 * 9.80665, 2.0 * 9.80665)  # mass-normalised thrust
    # reference governor (beyond the paper, :mod:`flightstack.planners.reference_governor`): the reference is
    # tracked from at most this far (s, reference time) ahead of the vehicle's projection onto it, so a vehicle that
    # fell behind does not sprint to catch up; None = the paper's time-indexed reference. On by default since the
    # converging fallback: paper seeds 0-79 (compute_scale 1, 2 workers) 68/80 reached the goal against 64/80
    # without it, max speed median 5.4 against 6.1 m/s, mean navigation time 26.4 against 25.0 s
    reference_lead_s: float | None = DEFAULT_LEAD_S

    def __post_init__(self) -> None:
        def bad(name: str, expect: str) -> None:
            raise ValueError(f"ScaleADMMConfig.{name}: {getattr(self, name)!r}, expected {expect}")

        for names, integer, lo, lo_open, expect in _CONFIG_RANGES:
            for name in names:
                v = getattr(self, name)
                typed = isinstance(v, int) if integer else isinstance(v, int | float) and math.isfinite(v)
                if isinstance(v, bool) or not typed or v < lo or (lo_open and v == lo):
                    bad(name, expect)
        if not (isinstance(self.escape_share, int | float) and 0.0 < self.escape_share < 1.0):
            bad("escape_share", "a number in (0, 1)")
        if not (isinstance(self.escape_min_z_m, int | float) and math.isfinite(self.escape_min_z_m)):
            bad("escape_min_z_m", "a finite number")
        if not (isinstance(self.min_iterations, int) and 0 <= self.min_iterations <= self.max_iterations):
            bad("min_iterations", "an int in [0, max_iterations]")
        for name, n in (("Q_s", 9), ("Q_u", 4), ("Q_terminal", 9), ("R_du", 4)):
            v = getattr(self, name)
            if v is None and name in ("Q_terminal", "R_du"):
                continue
            if len(v) != n or not all(math.isfinite(float(x)) and float(x) >= 0 for x in v):
                bad(name, f"{n} finite weights >= 0")
        if len(self.sensing_box_m) != 3 or not all(float(x) > 0 for x in self.sensing_box_m):
            bad("sensing_box_m", "3 positive sizes (m)")
        if self.dtype not in _DTYPES:
            bad("dtype", f"one of {sorted(_DTYPES)}")
        thr = self.model_thrust_acc_range_mps2
        if not (len(thr) == 2 and all(isinstance(x, int | float) and math.isfinite(x) for x in thr)
                and 0 <= thr[0] < 9.80665 < thr[1]):
            bad("model_thrust_acc_range_mps2", "(min, max) m/s^2 with 0 <= min < g < max")
        for name in ("reference_lead_s", "active_exit_alpha"):
            check_optional_nonnegative(f"ScaleADMMConfig.{name}", getattr(self, name))

    @classmethod
    def paper_exact(cls, **changes: Any) -> ScaleADMMConfig:
        """The paper's algorithm without this project's additions: every (i, j, t) triple in the ADMM, the true
        obstacles, the paper's cost (no input-rate term), no local-minimum escape, the safety check at the plan's
        samples only, and QuadrotorModel's own default time constant and drag. ``changes`` override fields."""
        m = QuadrotorModel()
        base = {"active_alpha": None, "obstacle_inflation_m": 0.0, "R_du": None, "escape": False,
                "safety_substeps": 1, "reference_lead_s": None, "stop_check": False,
                "model_tau_att_s": m.tau_att_s, "model_drag_per_s": m.drag_per_s}
        base.update(changes)
        return cls(**base)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ScaleADMMConfig:
        """Build from a mapping; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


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
class _Geometry:
    """Tensors of one plan() call: parts (A, b, c) and the selected obstacles (C, d)."""

    A: torch.Tensor  # (N, nr, 3)
    b: torch.Tensor  # (N, nr)
    c: torch.Tensor  # (N, 3)
    C: torch.Tensor  # (M, no, 3)
    d: torch.Tensor  # (T, M, no): offsets at the predicted steps t = 1..T (static obstacles: broadcast view)
    obs_pack: ObstaclePack  # the obstacles at the state time; .trans (T, M, 3) their translations at t = 1..T
    check_pack: ObstaclePack | None = None  # the obstacles the safety check uses (grown by safety_inflation_m)
    movers: tuple[MovingObstacle | None, ...] = ()  # per obstacle: its motion, None = static
    t0_s: float = 0.0  # the state time (the obstacles in obs_pack are where they are then)

    def translations(self, t_s: np.ndarray) -> np.ndarray | None:
        """Translations ``(S, M, 3)`` of the obstacles at times ``t_s (S,)`` relative to the state time; None when
        all are static."""
        if not any(m is not None for m in self.movers):
            return None
        t_s = np.asarray(t_s, dtype=float)
        out = np.zeros((t_s.shape[0], self.M, 3))
        for j, m in enumerate(self.movers):
            if m is not None:
                out[:, j] = m.translation_at(t_s) - m.translation_at(self.t0_s)[None]
        return out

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
class _Stats:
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


def _shift_time(x: torch.Tensor | None, k: int, axis: int) -> torch.Tensor | None:
    """Shift ``x`` by ``k`` steps along ``axis`` (drop the first k, repeat the last)."""
    if x is None or k <= 0:
        return x
    n = x.shape[axis]
    k = min(k, n)
    idx = torch.clamp(torch.arange(n, device=x.device) + k, max=n - 1)
    return x.index_select(axis, idx)


class ScaleADMMPlanner:
    """Scale-based collision-avoidance MPC by ADMM (see the module docstring).

    Args:
        config: :class:`ScaleADMMConfig`, a dict of its fields, or None for the defaults.
        parts: robot parts in the body frame (default :func:`~flightstack.geometry.robot.quadrotor_body`).
        model: prediction model (default ``QuadrotorModel(dt_s=config.dt_s)``).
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
            soft_state_bounds=cfg.soft_state_bounds,
            eps_abs=cfg.qp_eps_abs,
            eps_rel=cfg.qp_eps_rel,
        )
        self._warm: ADMMState | None = None
        self._last_plan: Plan | None = None
        self._committed: CommittedTrajectory | None = None  # the last trajectory sent, through its stop
        # (committed, n, committed.extended(model, n)): the braking extension, built once per committed trajectory
        self._extended_cache: tuple[CommittedTrajectory, int, CommittedTrajectory] | None = None
        w, z = cfg.fallback_converge_omega_radps, cfg.fallback_converge_zeta  # one dt of the converging error model
        self._converge_step = scipy.linalg.expm(np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]]) * cfg.dt_s)
        self._relax_to: np.ndarray | None = None  # this plan's braking envelope for the state QP's bounds
        self._relax_margin = np.array([0.0] * 3 + [0.2] * 3 + [0.05] * 2 + [0.0])  # m/s, rad
        self.governor = ReferenceGovernor(cfg.reference_lead_s)
        self.last_safety: SafetyReport | None = None
        self.last_iterate: ADMMState | None = None
        self._iter_times: deque[float] = deque(maxlen=32)
        self._stall_pos: deque[np.ndarray] = deque(maxlen=64)
        self._escape_pending = False  # the escape wanted to run but had no time left: reserve it next tick
        self._escape_next = 0  # rotation over the detour guides (those not tried for lack of time go first)
        self._grown_cache: dict[int, tuple[Polytope, float, Polytope]] = {}
        self._r_body = float(max(np.linalg.norm(p.vertices(), axis=1).max() for p in self.parts))

    # ------------------------------------------------------------------ public API
    def reset(self) -> None:
        """Forget warm-start data and the previous plan (new flight)."""
        self._warm = None
        self._last_plan = None
        self._committed = None
        self._extended_cache = None
        self.governor.reset()
        self.last_safety = None
        self.last_iterate = None
        self._stall_pos.clear()
        self._escape_pending = False
        self._escape_next = 0

    def plan(self, state: VehicleState, reference: Reference, obstacles: list[Polytope | MovingObstacle]) -> Plan:
        """Plan from ``state`` along ``reference`` around ``obstacles`` (world polytopes); never raises on solver
        trouble (it is reported in the Plan's status and message); raises ``ValueError`` on a malformed state."""
        t_start = time.perf_counter()
        cfg = self.config
        s0_np = np.asarray(state.as_vector(), dtype=float)
        if s0_np.shape != (STATE_DIM,) or not np.all(np.isfinite(s0_np)):
            raise ValueError(f"state: expected 9 finite entries (p, v, rpy), got {s0_np!r}")
        # moving obstacles: selected (and named) by where they are at the state time; the ADMM and the safety check
        # see them where they are at every predicted step (_Geometry.translations)
        snaps = [obstacle_snapshot(o, state.t_s) for o in obstacles]
        sel = select_obstacles(snaps, s0_np[0:3], cfg.sensing_box_m, cfg.max_obstacles)
        chosen = [snaps[j] for j in sel.indices]
        movers = [o if isinstance(o, MovingObstacle) and not o.is_static else None for o in obstacles]
        geom = self._geometry(chosen, [movers[j] for j in sel.indices], state.t_s)
        s_ref = self._reference(reference, state.t_s, s0_np)
        tk = {"dtype": self.dtype, "device": self.device}
        s0 = torch.as_tensor(s0_np, **tk)
        it = self._initial_iterate(s0, state.t_s, geom, sel.keys)
        self._relax_to = self._brake_envelope(s0_np)
        stats = _Stats()
        t_setup = time.perf_counter() - t_start

        # the whole call stays inside budget_s: on a tick where the escape can fire, the plain ADMM gets
        # (1 - escape_share) of it and the detour candidates share the rest
        deadline_s = t_start + cfg.budget_s
        escape_armed = cfg.escape and geom.M > 0 and (self._escape_pending or self._may_block(s0_np))
        main_deadline_s = t_start + cfg.budget_s * (1.0 - cfg.escape_share) if escape_armed else deadline_s
        t_loop0 = time.perf_counter()
        status, k_done, r_pri, r_dual, failure = self._admm(it, geom, s0, s_ref, stats, main_deadline_s)
        t_loop = time.perf_counter() - t_loop0
        self.last_iterate = it

        # the plan: inputs of the last iterate through the nonlinear model, then the exact safety check
        t_safe0 = time.perf_counter()
        inputs = it.inputs.detach().cpu().numpy()
        states = rollout_np(self.model, s0_np, inputs)
        dyn_defect = float(np.max(np.abs(states - it.states.detach().cpu().numpy())))
        plan_status = status
        message = ""
        report: SafetyReport | None = None
        full: tuple[np.ndarray, np.ndarray] | None = None  # the plan through its verified stop (committed if sent)
        if failure:
            message = f"solver failure: {failure}"
        else:
            report = self._timed_check(states, geom)
            if not report.safe:
                message = f"ADMM plan unsafe after {k_done} iterations ({status.name}): {report.message}"
            else:
                full, stop_rep = self._stopped(states, inputs, geom)
                if full is None:
                    message = (f"ADMM plan after {k_done} iterations ({status.name}) has no safe stop after its "
                               f"horizon: {stop_rep.message}")
        t_safety = time.perf_counter() - t_safe0
        escape_note = ""
        if cfg.escape and geom.M > 0:
            stalled = self._stalled(states if not failure else None, s_ref, s0_np)
            if stalled:
                self._stall_pos.append(s0_np[0:3].copy())
            else:
                self._stall_pos.clear()
            # blocked: escape_after stalled plans in a row while the vehicle itself moved < escape_progress_m
            blocked = len(self._stall_pos) >= cfg.escape_after and float(
                np.linalg.norm(self._stall_pos[-1] - self._stall_pos[-cfg.escape_after])
            ) < cfg.escape_motion_m
            if not stalled:
                self._escape_pending = False
            if stalled and (blocked or message):
                own_cost = self._tracking_cost(states, inputs, s_ref) if not message else math.inf
                esc = self._escape(s0, s0_np, s_ref, geom, chosen, sel.keys, report, stats, own_cost, deadline_s)
                if esc is not None:
                    it, states, inputs, report, status, k_done, escape_note, full = esc
                    dyn_defect = float(np.max(np.abs(states - it.states.detach().cpu().numpy())))
                    plan_status, message, failure = status, "", ""
                    self.last_iterate = it
                    self._stall_pos.clear()
        if message:  # fallback: the new plan truncated to its safe part, else previous plan shifted, else brake
            t_fb0 = time.perf_counter()
            new_plan = None if failure else (states, inputs, report)
            states, inputs, plan_status, report, fb_msg, full = self._fallback(s0_np, state.t_s, geom, new_plan)
            message = f"{message}; {fb_msg}"
            t_safety += time.perf_counter() - t_fb0
            logger.warning("scale_admm: %s", message)
            self._warm = None if failure else it  # keep the iterate (multipliers) unless the solver broke
        else:
            message = f"{status.name.lower()} after {k_done} iterations; {report.message}{escape_note}"
            self._warm = it if cfg.warm_start else None
        if self._warm is not None:
            self._warm.t0_s = state.t_s
        if full is not None:  # else (the committed remainder was sent) the committed one stays
            self._committed = CommittedTrajectory(state.t_s, self.dt_s, full[0], full[1])
        self.last_safety = report
        self._safety_time = t_safety
        total = time.perf_counter() - t_start
        other = max(0.0, total - stats.dual_s - stats.state_s - stats.multiplier_s - t_safety)
        plan = Plan(
            t0_s=state.t_s,
            dt_s=self.dt_s,
            states=states,
            inputs=inputs,
            status=plan_status,
            iterations=k_done,
            residuals={
                "primal": float(r_pri),
                "dual": float(r_dual),
                "dynamics_defect": dyn_defect,
            },
            timings_s={
                "dual": stats.dual_s,
                "state": stats.state_s,
                "multiplier": stats.multiplier_s,
                "safety": t_safety,
                "setup": t_setup,
                "loop": t_loop,
                "other": other,
                "total": total,
            },
            n_lcps=stats.n_lcps,
            min_alpha=float(report.min_alpha) if report is not None else -math.inf,
            message=message,
        )
        plan.info = {
            "n_obstacles": geom.M,
            "n_in_box": sel.n_in_box,
            "obstacle_keys": sel.keys,
            "lemke_pivots": stats.lemke_pivots,
            "lemke_warm_hits": stats.n_warm_hits,
            "lemke_piqp_fallback": stats.n_lemke_fallback,
            "safety_exact_lps": 0 if report is None else report.n_exact,
            "n_active_triples": stats.n_active_last,
            "residual_history": stats.history,
            "tracking_cost": self._tracking_cost(states, inputs, s_ref),
            "reference_delay_s": self.governor.delay_s,
        }
        self._last_plan = plan  # what the vehicle flies (its first input is the next plan's input-rate reference)
        return plan

    def _admm(
        self,
        it: ADMMState,
        geom: _Geometry,
        s0: torch.Tensor,
        s_ref: np.ndarray,
        stats: _Stats,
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
                reserve = max(recent, dt_it) + self._safety_time_est() * (2.0 if cfg.stop_check else 1.0)
                if k_done < max_iterations and time.perf_counter() + reserve > deadline_s:
                    status = PlanStatus.DEADLINE
                    break
        return status, k_done, r_pri, r_dual, failure

    # ------------------------------------------------------------------ local-minimum escape (beyond the paper)
    def _stalled(self, states: np.ndarray | None, s_ref: np.ndarray, s0: np.ndarray) -> bool:
        """The plan makes no progress toward the reference: its end is more than ``escape_lag_m`` from the
        reference's end and it moves less than ``escape_progress_m`` toward it over the horizon (no plan: stalled
        when the vehicle itself is that far behind)."""
        cfg = self.config
        goal = s_ref[-1, 0:3]
        to_goal = goal - s0[0:3]
        dist = float(np.linalg.norm(to_goal))
        if dist <= cfg.escape_lag_m:
            return False
        if states is None:
            return True
        end = states[-1, 0:3]
        progress = float(np.dot(end - s0[0:3], to_goal / dist))
        return float(np.linalg.norm(goal - end)) > cfg.escape_lag_m and progress < cfg.escape_progress_m

    def _may_block(self, s0: np.ndarray) -> bool:
        """This tick's plan would make the vehicle count as blocked if it stalls too: ``escape_after - 1`` stalled
        plans in a row before it, with the vehicle within ``escape_motion_m`` of where the first of them began."""
        cfg = self.config
        k = cfg.escape_after - 1
        if k == 0:
            return True
        if len(self._stall_pos) < k:
            return False
        return float(np.linalg.norm(s0[0:3] - self._stall_pos[-k])) < cfg.escape_motion_m

    def _escape_guides(self, s0: np.ndarray, s_ref: np.ndarray, obstacle: Polytope) -> list[tuple[str, np.ndarray]]:
        """Detour guides around the blocking ``obstacle``: for each of left, right, up (and down when there is
        room), the smallest sideways offset that clears the obstacle's vertices by the body radius plus
        ``escape_clearance_m``, reached over the first half of the horizon, then forward past the obstacle over the
        second half. Returns (label, s_guide (T+1, 9)) for the offsets within ``escape_max_offset_m``."""
        cfg = self.config
        T = self.horizon
        p0 = s0[0:3]
        to_goal = s_ref[-1, 0:3] - p0
        fwd = np.array([to_goal[0], to_goal[1], 0.0])
        if np.linalg.norm(fwd) < 1e-6:
            fwd = np.array([s0[3], s0[4], 0.0])
        if np.linalg.norm(fwd) < 1e-6:
            return []
        fwd /= np.linalg.norm(fwd)
        left = np.array([-fwd[1], fwd[0], 0.0])
        up = np.array([0.0, 0.0, 1.0])
        V = obstacle.vertices() - p0  # (k, 3)
        pad = self._r_body + cfg.obstacle_inflation_m + cfg.escape_clearance_m
        depth = max(float((V @ fwd).max()) + pad, 0.5)
        half = max(T // 2, 1)
        w_side = np.minimum(np.arange(T + 1) / half, 1.0)
        w_fwd = np.clip((np.arange(T + 1) - half) / max(T - half, 1), 0.0, 1.0)
        out = []
        for label, d in (("left", left), ("right", -left), ("up", up), ("down", -up)):
            offset = max(float((V @ d).max()) + pad, cfg.escape_clearance_m)
            if offset > cfg.escape_max_offset_m:
                continue
            if label == "down" and p0[2] - offset < cfg.escape_min_z_m:
                continue
            g = s_ref.copy()
            g[:, 0:3] = p0 + np.outer(w_side * offset, d) + np.outer(w_fwd * depth, fwd)
            g[:-1, 3:6] = np.diff(g[:, 0:3], axis=0) / self.dt_s
            g[-1, 3:6] = g[-2, 3:6]
            g[:, 6:8] = 0.0
            out.append((label, g))
        return out

    def _escape(
        self,
        s0: torch.Tensor,
        s0_np: np.ndarray,
        s_ref: np.ndarray,
        geom: _Geometry,
        chosen: list[Polytope],
        keys: tuple[str, ...],
        report: SafetyReport | None,
        stats: _Stats,
        own_cost: float,
        deadline_s: float,
    ):
        """Try the detour guides of :meth:`_escape_guides` around the obstacle that limits the plan as initial
        guesses: one obstacle-free QP toward the guide (a dynamically consistent guess), then up to
        ``escape_iterations`` ADMM iterations with the true reference and cold multipliers. Returns the safe
        candidate with the lowest tracking cost if it beats ``escape_gain * own_cost``, else None.

        All of it ends before ``deadline_s`` (the plan() call's budget, less a reserve for the fallback): each
        candidate gets an equal share of the time left (at most ``escape_budget_s``); the guides are tried in
        rotating order, so those skipped for lack of time come first on the next blocked tick. (Continuing an
        unfinished candidate on the next tick from its shifted iterate was tried: in front of the wall the
        continued candidates turned unsafe while fresh ones with 1-2 iterations were already safe.)"""
        cfg = self.config
        if report is not None and report.worst is not None and report.worst[1] < len(chosen):
            j = report.worst[1]
        else:  # the obstacle nearest to the vehicle
            dists = [float(np.linalg.norm(ob.vertices().mean(0) - s0_np[0:3])) for ob in chosen]
            j = int(np.argmin(dists))
        best = None
        best_cost = cfg.escape_gain * own_cost
        tried = []
        guides = self._escape_guides(s0_np, s_ref, chosen[j])
        n = len(guides)
        start = self._escape_next % n if n else 0
        order = [guides[(start + m) % n] for m in range(n)]
        check_s = self._safety_time_est()
        iter_s = float(np.median(self._iter_times)) if self._iter_times else 0.005
        # room for the fallback (shifted plan, then brake: two checks) when the plan itself is unsafe
        end_s = deadline_s - (2.0 * check_s if not math.isfinite(own_cost) else 0.0)
        n_tried = 0
        for m, (label, guide) in enumerate(order):
            t_c = time.perf_counter()
            left = end_s - t_c
            if left < 2.0 * iter_s + check_s:  # not even two ADMM iterations and the check: next tick
                tried.append(f"{', '.join(g[0] for g in order[m:])}: no time left")
                break
            cand_deadline = t_c + min(cfg.escape_budget_s, left / (n - m))
            n_tried += 1
            it = self._cold_iterate(s0, geom, keys)
            ok, _ = self.state_update(it, geom, s0, guide, stats, with_collision=False)
            if not ok:
                tried.append(f"{label}: guide QP failed")
                continue
            status, k, _, _, failure = self._admm(it, geom, s0, s_ref, stats, cand_deadline, cfg.escape_iterations)
            if failure:
                tried.append(f"{label}: {failure}")
                continue
            inputs = it.inputs.detach().cpu().numpy()
            states = rollout_np(self.model, s0_np, inputs)
            rep = self._timed_check(states, geom)
            cost = self._tracking_cost(states, inputs, s_ref)
            full = self._stopped(states, inputs, geom)[0] if rep.safe and cost < best_cost else None
            verdict = "unsafe" if not rep.safe else "safe" if full is not None or cost >= best_cost else "no safe stop"
            tried.append(f"{label} ({k} it): cost {cost:.1f} {verdict}")
            if full is not None:
                best_cost = cost
                best = (it, states, inputs, rep, status, k, label, full)
        self._escape_next = start + n_tried
        self._escape_pending = n_tried < n and best is None
        own = "unsafe/failed" if not math.isfinite(own_cost) else f"{own_cost:.1f}"
        summary = f"; escape around {chosen[j].name or j} (own plan cost {own}): " + ", ".join(tried)
        if best is None:
            logger.info("scale_admm: no escape candidate accepted%s", summary)
            return None
        it, states, inputs, rep, status, k, label, full = best
        self._escape_next = 0
        logger.info("scale_admm: escape candidate %s accepted%s", label, summary)
        return it, states, inputs, rep, status, k, f"{summary}; took {label}", full

    # ------------------------------------------------------------------ ADMM steps
    def active_triples(self, it: ADMMState, geom: _Geometry) -> torch.Tensor:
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
            # alpha* of the true obstacles; inflating by delta lowers a part's alpha* by about delta / its inradius
            thr = 1.0 + cfg.alpha_margin + cfg.active_alpha + cfg.obstacle_inflation_m / self._r_part_min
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

    def _active_set_grows(self, it: ADMMState, geom: _Geometry) -> bool:
        """The residuals cover only the active triples: at the states the last iteration produced, do triples that
        were not active come near (they would enter at the next dual update)? Then the iterate has not converged
        (measured in a SITL flight: a warm-started plan "converged" after 1 iteration while its last steps ran into an
        obstacle that no active triple covered, ten ticks in a row, and the vehicle held in FAILSAFE)."""
        if self.config.active_alpha is None or it.active_mask is None:
            return False
        before = it.active_mask.clone()
        self.active_triples(it, geom)  # the set at the current states (what the next dual update would use)
        return bool((it.active_mask & ~before).any())

    def _pose(self, it: ADMMState, geom: _Geometry, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``R (T, 3, 3)`` and the part centres ``rho (T, N, 3)`` of the states ``s (T, 9)``, cached on ``it``."""
        pc = it.pose_cache
        key = (s.data_ptr(), tuple(s.shape), s._version)  # the cache holds s, so its storage cannot be reused
        if pc is None or pc[1] != key:
            pc = (s, key, self.model.rotation(s), self.model.part_centers(s, geom.c))
            it.pose_cache = pc
        return pc[2], pc[3]

    def _flat(self, it: ADMMState, geom: _Geometry, idx: torch.Tensor, s: torch.Tensor):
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

    def dual_update(self, it: ADMMState, geom: _Geometry, stats: _Stats) -> None:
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
                batch, warm_basis=it.basis[idx], fallback=self.config.lemke_fallback, polish=self.config.lemke_polish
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

    def _subset_batch(self, it: ADMMState, geom: _Geometry, idx: torch.Tensor, s: torch.Tensor) -> DualQPBatch:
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

    def _residuals_flat(self, it: ADMMState, geom: _Geometry, idx: torch.Tensor, s: torch.Tensor):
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

    def penalty_terms(self, it: ADMMState, geom: _Geometry) -> tuple[torch.Tensor, torch.Tensor]:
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

    def state_update(
        self,
        it: ADMMState,
        geom: _Geometry,
        s0: torch.Tensor,
        s_ref: np.ndarray,
        stats: _Stats,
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
            prox = self.config.state_prox
            if prox > 0:  # proximal term prox/2 ||s_t - s_bar_t||^2 (t = 1..T): damps the SQP step
                H = H + prox * np.eye(STATE_DIM)[None]
                g = g - prox * it.states[1:].detach().cpu().numpy()
        u_prev = None
        if self.config.R_du is not None and self._last_plan is not None:
            u_prev = self._last_plan.inputs[0]
        res = self.qp.solve(
            s0.detach().cpu().numpy(), A, B, c, s_ref, H, g, u_prev, relax_to=self._relax_to,
            relax_margin=self._relax_margin,
        )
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

    def multiplier_update(self, it: ADMMState, geom: _Geometry, stats: _Stats) -> float:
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

    # ------------------------------------------------------------------ helpers
    def _check(self, states: np.ndarray, geom: _Geometry, t_offset_steps: int = 0) -> SafetyReport:
        """The exact safety check of ``states`` (the first one at ``t_offset_steps`` steps after the state time);
        an error inside it counts as unsafe (reported, never raised)."""
        cfg = self.config
        try:
            n_t, sub = states.shape[0], cfg.safety_substeps
            # moving obstacles: where they are at every checked pose (samples and sub-steps, as check_trajectory
            # interpolates the poses)
            tr = geom.translations(geom.t0_s + self.dt_s * (t_offset_steps + np.arange((n_t - 1) * sub + 1) / sub))
            pack = (geom.check_pack or geom.obs_pack).with_translations(None)
            return check_trajectory(
                self.parts_pack, pack, self.model, states, cfg.safety_margin,
                lp_band=cfg.safety_lp_band, exact_lp=cfg.safety_exact_lp, substeps=sub, translations=tr,
            )
        except (ValueError, RuntimeError, FloatingPointError) as exc:
            logger.exception("scale_admm: safety check failed")
            n = states.shape[0]
            return SafetyReport(False, -math.inf, np.full(n, -math.inf), 0, None, f"safety check failed: {exc}")

    def _tracking_cost(self, states: np.ndarray, inputs: np.ndarray, s_ref: np.ndarray) -> float:
        q = self.qp
        return tracking_cost(states, inputs, s_ref, q.Q_s, q.Q_u, q.Q_terminal, q.u_hover)

    def _safety_time_est(self) -> float:
        """Expected duration of one exact safety check (running mean of the measured ones)."""
        return getattr(self, "_check_s", 0.005)

    def _timed_check(self, states: np.ndarray, geom: _Geometry, t_offset_steps: int = 0) -> SafetyReport:
        """:meth:`_check`, timed for :meth:`_safety_time_est`."""
        t0 = time.perf_counter()
        rep = self._check(states, geom, t_offset_steps)
        dt = time.perf_counter() - t0
        self._check_s = dt if not hasattr(self, "_check_s") else 0.7 * self._check_s + 0.3 * dt
        return rep

    def _geometry(
        self, chosen: list[Polytope], movers: list[MovingObstacle | None] | None = None, t0_s: float = 0.0
    ) -> _Geometry:
        """Tensors of the selected obstacles ``chosen`` (as they are at the state time ``t0_s``); ``movers[j]`` is
        obstacle j's motion (None = static): per predicted step t = 1..T, ``d_j(t) = d_j + C_j tau_j(t)``."""
        tk = {"dtype": self.dtype, "device": self.device}
        T = self.horizon
        pack = ObstaclePack.from_obstacles(chosen, self.config.obstacle_faces)
        d = torch.as_tensor(pack.d + self.config.obstacle_inflation_m, **tk)  # unit normals: offset in metres
        check_pack = None
        delta = self.config.safety_inflation_m
        if delta > 0 and chosen:
            grown = [self._grown(o, delta) for o in chosen]
            check_pack = ObstaclePack.from_obstacles(grown, self.config.obstacle_faces)
        geom = _Geometry(self._A, self._b, self._c, torch.as_tensor(pack.C, **tk), d, pack, check_pack,
                         tuple(movers) if movers is not None else (), float(t0_s))
        tr = geom.translations(t0_s + self.dt_s * np.arange(1, T + 1))
        if tr is None:
            geom.d = d[None].expand(T, -1, -1)
        else:
            geom.obs_pack = pack.with_translations(tr)  # the active set tests the moved obstacles
            geom.d = d[None] + torch.einsum("mfa,tma->tmf", geom.C, torch.as_tensor(tr, **tk))
        return geom

    def _grown(self, obstacle: Polytope, delta_m: float) -> Polytope:
        """``obstacle`` with every face pushed out by ``delta_m`` (cached per obstacle object)."""
        key = id(obstacle)
        hit = self._grown_cache.get(key)
        if hit is not None and hit[0] is obstacle and hit[1] == delta_m:
            return hit[2]
        grown = Polytope(obstacle.A, obstacle.b + delta_m, name=obstacle.name)
        if len(self._grown_cache) > 4096:
            self._grown_cache.clear()
        self._grown_cache[key] = (obstacle, delta_m, grown)
        return grown

    def _reference(self, reference: Reference, t0_s: float, s0: np.ndarray) -> np.ndarray:
        """The reference window ``(T+1, 9)`` from the governed reference time, yaw unwrapped near ``s0``'s."""
        return reference_window(reference, t0_s, self.dt_s, self.horizon + 1, float(s0[YAW]), self.governor,
                                s0[0:3])

    def _cold_iterate(self, s0: torch.Tensor, geom: _Geometry, keys: tuple[str, ...]) -> ADMMState:
        """Hover inputs rolled out from the measured state, zero multipliers."""
        T = self.horizon
        tk = {"dtype": self.dtype, "device": self.device}
        u_np = np.tile(self.model.hover_input().numpy(), (T, 1))
        s = torch.as_tensor(rollout_np(self.model, s0.detach().cpu().numpy(), u_np), **tk)
        u = torch.as_tensor(u_np, **tk)
        return ADMMState(
            states=s,
            inputs=u,
            zeta=torch.zeros((geom.N, geom.M, T), **tk),
            xi=torch.zeros((geom.N, geom.M, T, 3), **tk),
            keys=tuple(keys),
            no=geom.no,
        )

    def _initial_iterate(self, s0: torch.Tensor, t_s: float, geom: _Geometry, keys: tuple[str, ...]) -> ADMMState:
        """Warm start: shift the previous iterate by the elapsed steps and remap its obstacles by key."""
        w = self._warm
        T = self.horizon
        k = -1 if w is None else int(round((t_s - w.t0_s) / self.dt_s))
        if w is None or not self.config.warm_start or k < 0 or k >= T or w.states.shape[0] != T + 1:
            return self._cold_iterate(s0, geom, keys)
        tk = {"dtype": self.dtype, "device": self.device}
        # the shifted tail holds the last input; re-rolled from the measured state so that the guess is
        # dynamically consistent (the QP linearises about it)
        inputs = _shift_time(w.inputs, k, 0).clone()
        states = torch.as_tensor(rollout_np(self.model, s0.detach().cpu().numpy(), inputs.detach().cpu().numpy()), **tk)
        zeros = {"zeta": torch.zeros((geom.N, geom.M, T), **tk), "xi": torch.zeros((geom.N, geom.M, T, 3), **tk)}
        it = ADMMState(states=states, inputs=inputs, zeta=zeros["zeta"], xi=zeros["xi"], keys=tuple(keys), no=geom.no)
        old = {key: m for m, key in enumerate(w.keys)}
        new_idx = [m for m, key in enumerate(keys) if key in old]
        if not new_idx:
            return it
        src = torch.tensor([old[keys[m]] for m in new_idx], device=self.device)
        dst = torch.tensor(new_idx, device=self.device)
        zeta = _shift_time(w.zeta, k, 2)
        xi = _shift_time(w.xi, k, 2)
        it.zeta[:, dst] = zeta[:, src]
        it.xi[:, dst] = xi[:, src]
        if w.lam is not None and w.no == geom.no and w.basis is not None:
            N, M, nr, no = geom.N, geom.M, geom.nr, geom.no
            n = nr + no + 1
            lam = torch.zeros((N, M, T, nr), **tk)
            mu = torch.zeros((N, M, T, no), **tk)
            gamma = torch.zeros((N, M, T), **tk)
            lam[:, dst] = _shift_time(w.lam, k, 2)[:, src]
            mu[:, dst] = _shift_time(w.mu, k, 2)[:, src]
            gamma[:, dst] = _shift_time(w.gamma, k, 2)[:, src]
            basis = torch.full((N, M, T, n), -1, dtype=torch.int64, device=self.device)
            wb = _shift_time(w.basis.reshape(N, -1, T, n), k, 2)
            basis[:, dst] = wb[:, src]
            it.lam, it.mu, it.gamma = lam, mu, gamma
            it.basis = basis.reshape(N * M * T, n)  # rows of new obstacles stay -1 (cold Lemke)
        if w.active_mask is not None:
            N, M = geom.N, geom.M
            am = torch.zeros((N, M, T), dtype=torch.bool, device=self.device)
            am[:, dst] = _shift_time(w.active_mask.reshape(N, -1, T), k, 2)[:, src]
            it.active_mask = am.reshape(-1)
        return it

    def _brake_envelope(self, s0: np.ndarray) -> np.ndarray | None:
        """States ``(T, 9)`` at t = 1..T of the braking rollout from ``s0`` when ``relax_bounds_to_brake`` and ``s0``
        is outside or within 10 % of the model's hard speed/tilt box (the state QP widens its bounds to contain
        them), else None."""
        if not self.config.relax_bounds_to_brake:
            return None
        _, hi = self.model.state_bounds()
        fin = np.isfinite(hi)
        if not np.any(np.abs(s0[fin]) > 0.9 * hi[fin]):
            return None
        return brake_trajectory(self.model, s0, self.horizon)[0][1:]

    def _stopped(
        self, states: np.ndarray, inputs: np.ndarray, geom: _Geometry, j: int | None = None
    ) -> tuple[tuple[np.ndarray, np.ndarray] | None, SafetyReport | None]:
        """The plan ``states (T+1, 9)``, ``inputs (T, 4)`` followed up to step ``j`` (default T; states[0..j]
        already checked safe) and then braked (:func:`~flightstack.planners.contingency.with_stop`) for the rest of
        the horizon plus ``stop_steps`` (``stop_check``; without it only up to the horizon). Returns
        ``((states, inputs), report of the braking part)`` when that part is collision-free, else
        ``(None, report)``; ``(plan, None)`` when there is nothing to brake (j = T without ``stop_check``)."""
        cfg = self.config
        T = inputs.shape[0]
        j = T if j is None else j
        n_brake = T - j + (cfg.stop_steps if cfg.stop_check else 0)
        if n_brake == 0:
            return (states, inputs), None
        st, u = with_stop(self.model, states, inputs, j, n_brake)
        rep = self._timed_check(st[j:], geom, j)
        return ((st, u) if rep.safe else None), rep

    def _truncated(
        self, states: np.ndarray, inputs: np.ndarray, report: SafetyReport, geom: _Geometry
    ) -> tuple[tuple[np.ndarray, np.ndarray], SafetyReport, int] | None:
        """The new plan followed up to step ``j`` and then braked (:meth:`_stopped`), for the largest ``j`` among
        its last safe step (one less when the horizon is safe but its stop is not), two thirds and one third of it,
        and 1 that is collision-free through the stop; ``((states, inputs), report, j)`` or None. An ADMM plan that
        has not converged by the deadline is often unsafe only near the end of the horizon (an obstacle that has
        just come into it): its first part is still the best motion there is."""
        T = self.horizon
        if not np.all(np.isfinite(states)):
            return None
        bad = np.flatnonzero(report.alpha_steps[1:] < 1.0 + self.config.safety_margin)
        k_safe = T if bad.size == 0 else int(bad[0])  # states[0..k_safe] and the intervals between them are safe
        first = k_safe if k_safe < T else T - 1
        for j in sorted({x for x in (first, (2 * k_safe) // 3, k_safe // 3, 1) if x >= 1}, reverse=True):
            full, rep = self._stopped(states, inputs, geom, j)
            if full is not None and rep is not None:
                return full, rep, j
        return None

    def _fallback(
        self, s0: np.ndarray, t_s: float, geom: _Geometry,
        new_plan: tuple[np.ndarray, np.ndarray, SafetyReport | None] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, PlanStatus, SafetyReport, str, tuple[np.ndarray, np.ndarray] | None]:
        """What to send when the new plan is unusable: ``(states (T+1, 9), inputs (T, 4), status, report, message,
        full)``, ``full`` the trajectory through its stop to commit (None: the committed one stays).

        In order: the new plan truncated with a braking tail (:meth:`_truncated`, with ``truncate_unsafe_plans``;
        status TRUNCATED when it keeps at least half the horizon), else the committed trajectory's remainder
        (``stop_check``; without it the previous plan's inputs shifted and re-rolled from the measured state;
        FALLBACK_SHIFTED, re-checked against the obstacles now), else the truncation that keeps less, else braking
        from the current state (FALLBACK_BRAKE). When nothing is safe, the one whose first unsafe step comes later
        (then: the larger min alpha*) is sent, and the message says NOT SAFE: it leaves the most time for the next
        plans.
        """
        cfg = self.config
        T = self.horizon
        thr = 1.0 + cfg.safety_margin
        trunc = None
        if cfg.truncate_unsafe_plans and new_plan is not None and new_plan[2] is not None:
            trunc = self._truncated(new_plan[0], new_plan[1], new_plan[2], geom)
            if trunc is not None and trunc[2] >= (T + 1) // 2:
                full, rep, j = trunc
                msg = f"fallback: the new plan for {j} steps, then braking ({rep.message})"
                return full[0][: T + 1], full[1][:T], PlanStatus.TRUNCATED, rep, msg, full
        hover = self.model.hover_input().numpy()
        shifted = None
        converging = None  # (states, inputs, report, what): the off-path candidate converging onto the remainder
        rem = None
        tracked = False  # the remainder below is the committed trajectory's
        c = self._committed
        if cfg.stop_check or cfg.fallback_tracks_states:
            # the committed trajectory's remainder: the states the autopilot was tracking (without stop_check the
            # last plan sent, continued by braking from its end, checked below like everything else)
            what = "the committed trajectory from step" if cfg.stop_check else "previous plan's states shifted by"
            if c is not None and not cfg.stop_check:
                # not what the autopilot is tracking now (a hold in between): re-roll instead, without the extension
                c = self._extended(c, 2 * T + 1) if self._planned_last_tick(t_s) else None
            rem = c.remainder(t_s, T + 1, hover) if c is not None else None
            if rem is None:
                shifted_msg = "no committed trajectory" if c is None else "committed trajectory ended"
            elif not cfg.stop_check and not self._within(s0, rem[0][0], cfg.fallback_track_tol_m,
                                                         cfg.fallback_track_tol_mps):
                if cfg.fallback_converge and self._within(s0, rem[0][0], cfg.fallback_converge_max_m,
                                                          cfg.fallback_converge_max_mps):
                    st_c = self._converging(s0, rem[0])
                    rep_c = self._timed_check(st_c, geom)
                    dp, dv = self._offset(s0, rem[0][0])
                    off = f"{dp:.2f} m / {dv:.2f} m/s off"
                    if rep_c.safe:
                        msg = (f"fallback: previous plan's states shifted by {rem[2]}, converging from {off} "
                               f"({rep_c.message})")
                        return st_c[: T + 1], rem[1][:T], PlanStatus.FALLBACK_SHIFTED, rep_c, msg, None
                    converging = (st_c, rem[1], rep_c, f"previous plan's states converging from {off}")
                rem = None  # the vehicle is off it: re-roll instead
            tracked = rem is not None
        if not tracked and not cfg.stop_check:  # the previous plan's inputs shifted, re-rolled from the measured state
            prev = self._last_plan
            k = -1 if prev is None or prev.horizon != T else int(round((t_s - prev.t0_s) / self.dt_s))
            what = "previous plan shifted by"
            if 0 <= k < T:
                u = shifted_inputs(prev.inputs, k, tail=hover)
                rem = (rollout_np(self.model, s0, u), u, k)
            else:
                shifted_msg = ("no previous plan" if prev is None or prev.horizon != T
                               else f"previous plan too old ({k} steps)")
        if rem is not None:
            st, u, k = rem
            rep = self._timed_check(st, geom)  # obstacles seen since it was sent
            if rep.safe:
                msg = f"fallback: {what} {k} ({rep.message})"
                return st[: T + 1], u[:T], PlanStatus.FALLBACK_SHIFTED, rep, msg, self._shifted_full(st, u, tracked)
            shifted = (st, u, rep, k)
            shifted_msg = f"{what} {k} unsafe ({rep.message})"
        if trunc is not None:  # the new plan's first steps, then braking: safe, and closer to the plan than braking now
            full, rep, j = trunc
            msg = f"{shifted_msg}; fallback: the new plan for {j} steps, then braking ({rep.message})"
            return full[0][: T + 1], full[1][:T], PlanStatus.FALLBACK_BRAKE, rep, msg, full
        st, u = brake_trajectory(self.model, s0, T + (cfg.stop_steps if cfg.stop_check else 0))
        rep = self._timed_check(st, geom)

        def score(r: SafetyReport) -> tuple[int, float]:
            bad = np.flatnonzero(r.alpha_steps[1:] < thr)
            return (int(bad[0]) if bad.size else r.alpha_steps.shape[0], float(r.min_alpha))

        if not rep.safe and converging is not None and score(converging[2]) > max(
                score(rep), score(shifted[2]) if shifted is not None else (-1, -math.inf)):
            st_c, u_c, rep_c, what_c = converging
            msg = (f"{shifted_msg}; braking trajectory NOT SAFE either ({rep.message}); fallback: {what_c}, NOT SAFE, "
                   "its first unsafe step is later")
            return st_c[: T + 1], u_c[:T], PlanStatus.FALLBACK_SHIFTED, rep_c, msg, None
        if not rep.safe and shifted is not None and score(shifted[2]) > score(rep):
            st_s, u_s, rep_s, k = shifted
            msg = (
                f"{shifted_msg}; braking trajectory NOT SAFE either ({rep.message}); fallback: {what} {k}, NOT "
                "SAFE, its first unsafe step is later"
            )
            return (st_s[: T + 1], u_s[:T], PlanStatus.FALLBACK_SHIFTED, rep_s, msg,
                    self._shifted_full(st_s, u_s, tracked))
        verdict = "safe" if rep.safe else "NOT SAFE either"
        msg = f"{shifted_msg}; fallback: braking trajectory ({verdict}: {rep.message})"
        return st[: T + 1], u[:T], PlanStatus.FALLBACK_BRAKE, rep, msg, (st, u)

    def _shifted_full(self, states: np.ndarray, inputs: np.ndarray,
                      tracked: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """What a FALLBACK_SHIFTED plan commits: nothing when it is the committed remainder (that one stays), the
        re-rolled plan itself otherwise."""
        return None if (self.config.stop_check or tracked) else (states, inputs)

    def _extended(self, c: CommittedTrajectory, n: int) -> CommittedTrajectory:
        """``c.extended(model, n)``, computed once per committed trajectory (a fallback streak reuses it)."""
        hit = self._extended_cache
        if hit is None or hit[0] is not c or hit[1] != n:
            hit = (c, n, c.extended(self.model, n))
            self._extended_cache = hit
        return hit[2]

    def _planned_last_tick(self, t_s: float) -> bool:
        """The planner ran a tick before ``t_s`` (no hold or gap in between, during which the autopilot tracked
        something else than the committed trajectory)."""
        prev = self._last_plan
        return prev is not None and t_s - prev.t0_s <= 2.5 * self.dt_s

    @staticmethod
    def _offset(s0: np.ndarray, first: np.ndarray) -> tuple[float, float]:
        """How far the measured state ``s0`` is from a path's first state: (position m, velocity m/s)."""
        return float(np.linalg.norm(s0[0:3] - first[0:3])), float(np.linalg.norm(s0[3:6] - first[3:6]))

    def _within(self, s0: np.ndarray, first: np.ndarray, tol_m: float, tol_mps: float) -> bool:
        """``s0`` is within ``tol_m`` / ``tol_mps`` of ``first`` (fallback_track_tol_*: the vehicle is flying the
        committed remainder; fallback_converge_max_*: close enough to converge onto it)."""
        dp, dv = self._offset(s0, first)
        return dp <= tol_m and dv <= tol_mps

    def _converging(self, s0: np.ndarray, states: np.ndarray) -> np.ndarray:
        """``states (K, 9)`` plus the tracking error decaying from ``s0 - states[0]`` (position and velocity) as the
        autopilot's position loop would: per axis ``e'' = -2 zeta omega e' - omega^2 e``, exactly discretised at ``dt``;
        the attitude stays the remainder's. Row 0 has ``s0``'s position and velocity."""
        step = self._converge_step
        e = np.stack([s0[0:3] - states[0, 0:3], s0[3:6] - states[0, 3:6]])  # (2, 3): position, velocity error
        out = np.array(states, dtype=float, copy=True)
        for k in range(out.shape[0]):
            out[k, 0:3] += e[0]
            out[k, 3:6] += e[1]
            e = step @ e
        return out

    def with_config(self, **changes: Any) -> ScaleADMMPlanner:
        """A new planner with some settings changed (same parts and model)."""
        return ScaleADMMPlanner(replace(self.config, **changes), self.parts, self.model)

"""One supervisor for every planner: a planner is an optimizer plus :class:`SupervisedPlanner`.

Per ``plan(state, reference, obstacles)`` call the supervisor

1. validates the state, freezes moving obstacles at the state time for the selection, selects the obstacles in the
   sensing box (:mod:`~flightstack.planners.obstacle_select`) and packs them (:class:`Scene`);
2. governs the reference (:mod:`~flightstack.planners.reference_governor`) into the tracked window ``s_ref``;
3. calls the optimizer, ``optimizer.solve(problem, warm) -> Candidate`` (:class:`Problem`, :class:`Candidate`);
4. checks the candidate with the exact alpha* (:mod:`~flightstack.planners.safety`; the optimizer may have run
   that check itself through ``problem.check``, then its report is reused);
5. replaces an unusable candidate (solver failure or unsafe) by the one fallback chain
   (:mod:`~flightstack.planners.fallback`: the previous plan's states shifted to now, converging onto them, the
   previous inputs re-rolled, braking; the NOT SAFE choice when nothing is safe);
6. builds the :class:`~flightstack.types.Plan`.

``supervision="bare"`` (the paper's plain MPC, for comparisons): the candidate is sent as the optimizer returned
it (no acceptance check, no fallback); the exact alpha* along it is still reported in ``Plan.min_alpha``.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from flightstack.geometry import Polytope
from flightstack.params import param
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
from flightstack.planners.clearance import NO_CLEARANCE, Clearance, ClearanceBudget, grow_polytope
from flightstack.planners.config_fields import validate_fields
from flightstack.planners.contingency import CommittedTrajectory
from flightstack.planners.fallback import FallbackChain
from flightstack.planners.floor import Floor
from flightstack.planners.obstacle_select import PAPER_SENSING_BOX_M, ObstacleSelection, select_obstacles
from flightstack.planners.prediction import predicted_state
from flightstack.planners.problem import Candidate, Optimizer, Problem, Scene, make_scene
from flightstack.planners.reference_governor import DEFAULT_LEAD_S, ReferenceGovernor, reference_window
from flightstack.planners.safety import ObstaclePack, PartsPack, SafetyReport, check_trajectory

logger = logging.getLogger(__name__)

_CALL_WINDOW = 15  # plan() calls whose median is the expected call time
_GROWN_CACHE_SIZE = 4096

__all__ = ["Candidate", "Optimizer", "Problem", "Scene", "SupervisedPlanner", "SupervisorConfig", "make_scene"]


@dataclass(frozen=True)
class SupervisorConfig:
    """What the supervisor does: the base of every planner's config (ScaleADMMConfig, OBCAConfig, RDAConfig), so
    ``make_planner(name, safety_substeps=1, ...)`` sets them for any planner; :meth:`from_config` reads them from
    any config object with fields of these names."""

    supervision: str = param("full", choices=("full", "bare"),
                             doc="full: exact acceptance check and fallback chain; bare: send the candidate as is")
    sensing_box_m: tuple[float, float, float] = param(PAPER_SENSING_BOX_M, lo=0.0, lo_open=True, unit="m",
                                                      doc="sensing box (x, y, z sizes) centred on the vehicle")
    max_obstacles: int = param(32, lo=0, doc="at most this many obstacles (the nearest) go to the optimizer")
    obstacle_faces: int = param(6, lo=1, doc="obstacles are padded to at least this many faces (stable shapes)")
    reference_lead_s: float | None = param(DEFAULT_LEAD_S, lo=0.0, unit="s",
                                           doc="reference tracked at most this far ahead of the vehicle's "
                                               "projection onto it; None = time-indexed")
    reference_pace_gain: float = param(0.0, lo=0.0, doc="the reference slows to 1 - this x the running share of "
                                       "plans stopped at the compute deadline; 0 = never slows (default: with 0.5 "
                                       "a blocked vehicle's detours no longer beat its own plan, see "
                                       "docs/decisions/reference-pace.md)")
    reference_min_pace: float = param(0.5, lo=0.0, lo_open=True, hi=1.0, doc="... but not below this pace")
    reference_pace_tau_s: float = param(1.0, lo=0.0, lo_open=True, unit="s",
                                        doc="time constant of that running share")
    safety_margin: float = param(0.0, lo=0.0, doc="a plan is accepted when alpha* >= 1 + safety_margin")
    safety_exact_lp: bool = param(True, doc="re-solve the deciding triples of the check with the exact LP")
    safety_lp_band: float = param(0.02, lo=0.0, doc="triples within this of the threshold get the exact LP")
    safety_inflation_m: float = param(0.0, lo=0.0, unit="m",
                                      doc="the clearance budget's fixed part: obstacles grown by at least this")
    clearance_tracking_a_m: float = param(0.0, lo=0.0, unit="m",
                                          doc="tracking-error bound a + b |v| + c |acc| (tools/fit_clearance.py): a "
                                              "(the rotorpy plant's fit: 0; set it from your autopilot's logs)")
    clearance_tracking_b_s: float = param(0.002, lo=0.0, unit="s", doc="... b, per m/s of speed (the rotorpy "
                                          "plant's fit)")
    clearance_tracking_c_s2: float = param(0.005, lo=0.0, unit="s^2", doc="... c, per m/s^2 of planned acceleration "
                                           "(the plant's fit)")
    clearance_estimate_k: float = param(2.0, lo=0.0, doc="the estimate's part: this many position standard "
                                        "deviations (the autopilot's, else the configured ones)")
    clearance_estimate_sigma_h_m: float = param(0.0, lo=0.0, unit="m",
                                                doc="horizontal position standard deviation when the state has none")
    clearance_estimate_sigma_v_m: float = param(0.0, lo=0.0, unit="m",
                                                doc="vertical position standard deviation when the state has none")
    clearance_latency_gain: float = param(0.2, lo=0.0, doc="the latency part: this x expected plan latency (the "
                                          "median of the recent call times) x the vehicle's speed (the plant's fit)")
    clearance_latency_mover_gain: float = param(1.0, lo=0.0, doc="... plus this x expected latency x the fastest "
                                                "moving obstacle's speed (it moves on meanwhile)")
    clearance_latency_max_m: float = param(0.15, lo=0.0, unit="m",
                                           doc="... at most this (a slow call must not grow the clearance without "
                                               "bound: more rejected plans cost more checks and slow the next call)")
    clearance_min_pace: float = param(0.4, lo=0.0, lo_open=True, hi=1.0,
                                      doc="a plan rejected under the clearance slows the reference, not below this")
    clearance_slow_factor: float = param(0.8, lo=0.0, lo_open=True, hi=1.0,
                                         doc="... by this factor per rejected plan (recovering with "
                                             "reference_pace_tau_s while plans are accepted)")
    safety_substeps: int = param(2, lo=1, doc="poses checked per step (interpolated between samples; 1 = samples)")
    ground_z_m: float | None = param(0.0, unit="m",
                                     doc="the ground's height in the planner's frame (onboard: the takeoff "
                                         "position's); None = no floor")
    ground_clearance_m: float = param(0.15, lo=0.0, unit="m",
                                      doc="the lowest body point stays this far above the ground (the floor); a "
                                          "plan's larger vertical clearance (the budget) replaces it")
    latency_compensation: bool = param(True, doc="plan from the state predicted where the expected latency (the "
                                       "median call time x the latency scale) takes the vehicle along the plan in "
                                       "force, so a plan takes over where the vehicle is when it arrives "
                                       "(flightstack.planners.prediction); off: from the measured state")
    safe_stop: bool = param(False, doc="a plan is sent only if braking from the step where the next plan can take "
                                       "effect (1 + its expected latency) is safe too; else the fallback chain (off: "
                                       "more collisions under a CPU hog, docs/decisions/safe-stop.md)")
    fallback_tracks_states: bool = param(True, doc="the fallback flies the previous plan's states shifted to now "
                                                   "(as the autopilot tracks them); False = its inputs re-rolled")
    fallback_track_tol_m: float = param(0.3, lo=0.0, unit="m",
                                        doc="the vehicle is on the previous plan within this position error")
    fallback_track_tol_mps: float = param(0.3, lo=0.0, unit="m/s",
                                          doc="... and this velocity error")
    fallback_converge: bool = param(True, doc="off the previous plan: a candidate converging onto it as the "
                                              "autopilot's position loop would")
    fallback_converge_omega_radps: float = param(2.5, lo=0.0, lo_open=True, unit="rad/s",
                                                 doc="natural frequency of the converging error model")
    fallback_converge_zeta: float = param(0.8, lo=0.0, lo_open=True, doc="damping ratio of the converging model")
    fallback_converge_max_m: float = param(1.0, lo=0.0, unit="m", doc="converge only from within this offset")
    fallback_converge_max_mps: float = param(1.5, lo=0.0, unit="m/s", doc="... and this velocity offset")

    def __post_init__(self) -> None:
        validate_fields(self)
        if len(self.sensing_box_m) != 3:
            raise ValueError(f"{type(self).__name__}.sensing_box_m: {self.sensing_box_m!r}, expected 3 sizes (m)")

    @classmethod
    def from_config(cls, config: Any) -> SupervisorConfig:
        """The fields of ``config`` (an optimizer's config) that carry a supervisor setting, defaults for the
        rest."""
        return cls(**{f.name: getattr(config, f.name) for f in fields(cls) if hasattr(config, f.name)})


class SupervisedPlanner:
    """A planner: ``optimizer`` under the supervisor (module docstring). ``plan()`` / ``reset()`` / ``name`` /
    ``dt_s`` / ``horizon`` / ``config`` / ``model`` / ``parts`` / ``last_safety`` / ``with_config()``; other
    attributes are the optimizer's."""

    def __init__(self, optimizer: Any, config: SupervisorConfig | None = None,
                 rebuild: Callable[[Any], Any] | None = None) -> None:
        self.optimizer = optimizer
        self.supervisor_config = config or SupervisorConfig.from_config(optimizer.config)
        self._rebuild = rebuild
        sc = self.supervisor_config
        self.governor = ReferenceGovernor(sc.reference_lead_s, pace_gain=sc.reference_pace_gain,
                                          min_pace=sc.reference_min_pace, pace_tau_s=sc.reference_pace_tau_s,
                                          slow_factor=sc.clearance_slow_factor, slow_min_pace=sc.clearance_min_pace)
        self.budget = ClearanceBudget.from_config(sc)
        # expected plan latency = this x the measured call time: 0 (deterministic) until set (onboard: 1, lockstep:
        # the compute_scale)
        self.latency_scale = 0.0
        self._call_times_s: deque[float] = deque(maxlen=_CALL_WINDOW)
        self.parts_pack = getattr(optimizer, "parts_pack", None) or PartsPack.from_parts(list(optimizer.parts))
        self.floor = self._make_floor(sc)
        self.fallback = FallbackChain(optimizer.model, optimizer.horizon, optimizer.dt_s, sc, self._timed_check)
        self.last_safety: SafetyReport | None = None
        self._warm: Any = None
        self._last_plan: Plan | None = None
        self._committed: CommittedTrajectory | None = None
        self._before: tuple[Plan | None, CommittedTrajectory | None] = (None, None)
        self._grown_cache: dict[tuple[bytes, bytes, float, float], Polytope] = {}
        self._check_s: float | None = None
        self._check_total_s = 0.0

    # ------------------------------------------------------------------ the planner API
    name = property(lambda self: self.optimizer.name)
    dt_s = property(lambda self: self.optimizer.dt_s)
    horizon = property(lambda self: self.optimizer.horizon)
    config = property(lambda self: self.optimizer.config)
    model = property(lambda self: self.optimizer.model)
    parts = property(lambda self: self.optimizer.parts)

    @property
    def bare(self) -> bool:
        return self.supervisor_config.supervision == "bare"

    def __getattr__(self, name: str) -> Any:
        if name == "optimizer":  # not set yet (during __init__ or unpickling)
            raise AttributeError(name)
        return getattr(self.optimizer, name)

    def reset(self) -> None:
        """Forget warm-start data and the previous plan (new flight)."""
        self._warm = None
        self._last_plan = None
        self._committed = None
        self.fallback.reset()
        self.governor.reset()
        self.last_safety = None
        self._call_times_s.clear()
        self.optimizer.reset()

    def recheck(self, plan: Plan, state: VehicleState, obstacles: list[Polytope | MovingObstacle]) -> SafetyReport:
        """The exact check of ``plan`` (made from ``state``; checked from its own start, which latency compensation
        puts ahead of ``state``) against ``obstacles`` that changed while it was made, e.g. another vehicle's newer
        plan, under the clearance and margins :meth:`plan` would use now."""
        states = np.asarray(plan.states, dtype=float)
        start = VehicleState(t_s=float(plan.t0_s), pos_enu_m=states[0, 0:3], vel_enu_mps=states[0, 3:6],
                             rpy_rad=states[0, 6:9], pos_sigma_enu_m=state.pos_sigma_enu_m)  # the plan's own start
        s0 = np.asarray(start.as_vector(), dtype=float)
        scene = self.scene(obstacles, s0, start.t_s, self.clearance_for(s0, start, obstacles))
        self._decide_waiver(scene, s0)
        return self._timed_check(states, scene)

    def withdraw(self) -> None:
        """The last plan was not flown (e.g. it failed :meth:`recheck`): the vehicle goes on with the one before,
        which becomes the next call's previous plan and fallback base again."""
        self._last_plan, self._committed = self._before

    def with_config(self, **changes: Any) -> SupervisedPlanner:
        """A new planner with some settings changed (same parts and model)."""
        if self._rebuild is None:
            raise TypeError(f"{self.name}: no with_config")
        return self._rebuild(replace(self.config, **changes))

    def plan(self, state: VehicleState, reference: Reference, obstacles: list[Polytope | MovingObstacle]) -> Plan:
        """Plan from ``state`` along ``reference`` around ``obstacles`` (world polytopes or moving obstacles);
        never raises on solver trouble (reported in the Plan's status and message); raises ``ValueError`` on a
        malformed state."""
        t_start = time.perf_counter()
        opt = self.optimizer
        sc = self.supervisor_config
        self._before = (self._last_plan, self._committed)
        s0 = np.asarray(state.as_vector(), dtype=float)
        if s0.shape != (STATE_DIM,) or not np.all(np.isfinite(s0)):
            raise ValueError(f"state: expected 9 finite entries (p, v, rpy), got {s0!r}")
        lead_s = self.latency_scale * self.expected_call_s() if sc.latency_compensation and not self.bare else 0.0
        if self._last_plan is None:  # nothing in force to carry the state along
            lead_s = 0.0
        if lead_s > 0.0:
            state = predicted_state(self._last_plan, state, lead_s)
            s0 = np.asarray(state.as_vector(), dtype=float)
        s_ref = self._reference(reference, state.t_s, s0)
        clearance = self.clearance_for(s0, state, obstacles)
        scene = self.scene(obstacles, s0, state.t_s, clearance)
        self._decide_waiver(scene, s0)
        if sc.safe_stop:  # (off by default: no work on the loop's path)
            self.fallback.stop_step = self.stop_step()
        self._check_total_s = 0.0
        budget = getattr(opt.config, "budget_s", None)
        deadline = t_start + (float(budget) if budget is not None else math.inf)
        floor = self.floor_for(clearance)
        z_min = None if floor is None else floor.com_lower_bounds(s0, opt.horizon, opt.dt_s)
        problem = Problem(state.t_s, s0, s_ref, scene, self._last_plan, t_start, deadline,
                          lambda states, t_offset_steps=0: self._timed_check(states, scene, t_offset_steps),
                          self.check_time_s, z_min)
        t_setup = time.perf_counter() - t_start
        cand = opt.solve(problem, self._warm)
        self.governor.note_plan(state.t_s, cand.status == PlanStatus.DEADLINE)  # late plans slow the reference
        states, inputs, status, report = cand.states, cand.inputs, cand.status, cand.report
        full: tuple[np.ndarray, np.ndarray] | None = None
        rejected = False  # the optimizer's plan was unsafe under the clearance
        message = ""
        no_stop = None  # the optimizer's plan when it is safe but braking from its stop step is not
        if self.bare:
            if report is None and (scene.M or self.floor is not None):
                report = self._timed_check(states, scene)
            message = f"solver failure: {cand.failure}" if cand.failure else cand.message
            self._warm = cand.warm
        else:
            if cand.failure:
                message = f"solver failure: {cand.failure}"
            else:
                if report is None:
                    report = self._timed_check(states, scene)
                under = "" if clearance.zero else (
                    f" under clearance {clearance.horizontal_m:.2f}/{clearance.vertical_m:.2f} m (h/v)")
                if not report.safe:
                    message = f"{cand.label} unsafe {cand.summary}{under}: {report.message}"
                    rejected = True
                elif sc.safe_stop:
                    stop = self.fallback.stop_report(states, scene)
                    if not stop.safe:
                        message = (f"{cand.label} {cand.summary} has no safe stop from step "
                                   f"{self.fallback.stop_step}{under}: {stop.message}")
                        rejected = True
                        no_stop = (states, inputs, status, report)
            if message:
                fb = self.fallback.choose(s0, state.t_s, scene, self._last_plan, self._committed)
                if no_stop is not None and not self.fallback.last_stops:
                    # nothing with a safe stop either: the new plan, safe over its horizon, beats the rest
                    states, inputs, status, report = no_stop
                    message = (f"{message}; {fb[4]}; sent the {cand.label} plan: safe over the horizon, the "
                               "fallbacks are no better")
                    full = (states, inputs)
                else:
                    states, inputs, status, report, fb_msg, full = fb
                    message = f"{message}; {fb_msg}"
                logger.warning("%s: %s", opt.name, message)
            else:
                message = f"{cand.message}; {report.message}{cand.note}"
                full = (states, inputs)
            self._warm = cand.warm
            if clearance.speed_mps > 0 and not clearance.zero:  # the faster, the larger the clearance: slow down
                self.governor.note_clearance(state.t_s, rejected)
            if full is not None:  # else (the previous plan's remainder was sent) the committed one stays
                self._committed = CommittedTrajectory(state.t_s, opt.dt_s, full[0], full[1])
        self.last_safety = report
        t_safety = self._check_total_s  # every exact check of the call (the optimizer's, the fallback's)
        total = time.perf_counter() - t_start
        self._call_times_s.append(total)
        tm = dict(cand.timings_s)
        solver_s = sum(v for k, v in tm.items() if k in ("dual", "state", "multiplier"))
        tm.update({"safety": t_safety, "setup": t_setup,
                   "other": max(0.0, total - solver_s - t_safety), "total": total})
        info: dict[str, Any] = {
            "n_obstacles": scene.M,
            "n_in_box": scene.selection.n_in_box if scene.selection is not None else scene.M,
            "obstacle_keys": scene.keys,
        }
        info.update(cand.info)
        info["safety_exact_lps"] = 0 if report is None else report.n_exact
        cost = getattr(opt, "tracking_cost", None)
        if callable(cost):
            info["tracking_cost"] = cost(states, inputs, s_ref)
        info["reference_delay_s"] = self.governor.delay_s
        info["reference_pace"] = self.governor.pace
        info["reference_pace_loss_s"] = self.governor.pace_loss_s
        info["supervision"] = sc.supervision
        info["latency_lead_s"] = lead_s  # the plan starts this far ahead of the measured state
        info["plan_source"] = "fallback" if PlanStatus(status).is_fallback else "optimizer"  # what the vehicle flies
        info.update(self._clearance_info(report, clearance))
        plan = Plan(
            t0_s=state.t_s, dt_s=opt.dt_s, states=states, inputs=inputs, status=status,
            iterations=cand.iterations, residuals=dict(cand.residuals), timings_s=tm, n_lcps=cand.n_lcps,
            min_alpha=float(report.min_alpha) if report is not None else (math.inf if not scene.M else -math.inf),
            message=message, info=info,
        )
        self._last_plan = plan  # what the vehicle flies (the next plan's input-rate reference, the fallback's base)
        return plan

    # ------------------------------------------------------------------ the floor and the clearances
    def _make_floor(self, sc: SupervisorConfig) -> Floor | None:
        """The floor of ``sc`` (None without ``ground_z_m``): the parts' vertices in the body frame, the drop at the
        model's roll/pitch bounds."""
        if sc.ground_z_m is None:
            return None
        verts = (self.parts_pack.centers[:, None, :] + self.parts_pack.verts).reshape(-1, 3)
        s_min, s_max = self.optimizer.model.state_bounds()
        roll, pitch = (float(min(abs(s_min[k]), abs(s_max[k]))) for k in (6, 7))
        roll, pitch = (min(a, math.pi / 2) for a in (roll, pitch))
        return Floor.of(sc.ground_z_m, sc.ground_clearance_m, verts, roll, pitch)

    def floor_for(self, clearance: Clearance) -> Floor | None:
        """The floor of a plan with ``clearance``: :attr:`floor` with its clearance at least the vertical one (as
        obstacles are grown by it: an estimate up to ``vertical_m`` too high must not put the body into the ground);
        ``ground_clearance_m`` stays the floor's own minimum, so small clearances leave the floor where it is."""
        return None if self.floor is None else self.floor.with_clearance_at_least(clearance.vertical_m)

    def ground_z_below(self, pos_z_m: float) -> float:
        """The ground's height under the vehicle standing level on it with its centre of mass at ``pos_z_m`` (the
        estimate before takeoff): ``pos_z_m`` plus the lowest body vertex's height in the body frame (-0.04 m for the
        default body). Landing gear not among the parts sits lower than that, so this floor is on the safe side."""
        verts = self.parts_pack.centers[:, None, :] + self.parts_pack.verts
        return float(pos_z_m) + float(verts[..., 2].min())

    def set_ground_z(self, ground_z_m: float | None) -> None:
        """Move the floor to the ground height ``ground_z_m`` in the planner's frame (None: no floor) without
        rebuilding the planner (the onboard process calls it with :meth:`ground_z_below` of the position estimate
        before takeoff). Raises ``ValueError`` for a non-finite height."""
        if ground_z_m is not None and not math.isfinite(float(ground_z_m)):
            raise ValueError(f"ground_z_m: {ground_z_m!r}, expected a finite height (m) or None")
        self.supervisor_config = replace(self.supervisor_config,
                                         ground_z_m=None if ground_z_m is None else float(ground_z_m))
        self.floor = self._make_floor(self.supervisor_config)
        self.fallback.config = self.supervisor_config

    def _clearance_info(self, report: SafetyReport | None, clearance: Clearance) -> dict[str, Any]:
        """What the plan was accepted with: ``clearance_m`` (the larger of the horizontal and vertical clearance
        the exact check tested; 0 where the vehicle was already inside it and the plan was checked against the true
        obstacles), the budget's terms (:meth:`~flightstack.planners.clearance.Clearance.info`),
        ``optimizer_clearance_m`` (the optimizer's own obstacle inflation or minimum distance, on top), ``floor_m``
        (the floor's height: ground + clearance; None = no floor), ``ground_z_m`` and ``floor_margin_m`` (the lowest
        body point's smallest height above the floor along the plan; None = no floor)."""
        cfg = self.optimizer.config
        own = getattr(cfg, "obstacle_inflation_m", None)
        if own is None:
            own = getattr(cfg, "d_min_m", 0.0)
        fl = self.floor_for(clearance)
        margin = None
        if fl is not None and report is not None and report.floor_steps is not None:
            margin = float(report.floor_margin_m)
        tested = 0.0 if report is not None and report.clearance_waived else max(clearance.horizontal_m,
                                                                                 clearance.vertical_m)
        out: dict[str, Any] = {"clearance_m": tested, "optimizer_clearance_m": float(own),
                               "floor_m": None if fl is None else fl.level_m,
                               "ground_z_m": None if fl is None else fl.ground_z_m, "floor_margin_m": margin}
        out.update(clearance.info())
        return out

    def set_latency_scale(self, scale: float) -> None:
        """The plan's expected latency is ``scale`` x the measured call time (the lockstep simulation's
        compute_scale; onboard 1). Raises ``ValueError`` for a negative or non-finite scale."""
        if isinstance(scale, bool) or not (isinstance(scale, int | float) and 0.0 <= scale < math.inf):
            raise ValueError(f"latency_scale: {scale!r}, expected a finite number >= 0")
        self.latency_scale = float(scale)

    def clearance_for(self, s0: np.ndarray, state: VehicleState,
                      obstacles: list[Polytope | MovingObstacle] | None = None) -> Clearance:
        """The clearance budget of a plan from ``s0 (9,)``
        (:meth:`~flightstack.planners.clearance.ClearanceBudget.for_plan`: the previous plan, latency
        ``latency_scale`` x :meth:`expected_call_s`, the state's ``pos_sigma_enu_m``, the fastest moving
        obstacle)."""
        mover = 0.0
        for o in obstacles or ():
            if isinstance(o, MovingObstacle) and not o.is_static:
                d = o.translation_at(state.t_s + self.dt_s) - o.translation_at(state.t_s)
                mover = max(mover, float(np.linalg.norm(d)) / self.dt_s)
        prev = self._last_plan
        return self.budget.for_plan(s0, None if prev is None else prev.states, self.dt_s,
                                    self.latency_scale * self.expected_call_s(), state.pos_sigma_enu_m, mover)

    def stop_step(self) -> int:
        """The plan step a safe stop is checked from: 1 (the next tick) + the steps the next plan may take to take
        effect (``latency_scale`` x the 90th percentile of the recent call times, rounded up), at most half the
        horizon. 1 with ``latency_scale`` 0 (deterministic)."""
        late = self.latency_scale * (float(np.quantile(self._call_times_s, 0.9)) if self._call_times_s else 0.0)
        return int(min(1 + math.ceil(late / self.dt_s - 1e-9), max(1, self.optimizer.horizon // 2)))

    def expected_call_s(self) -> float:
        """The expected duration of a plan() call: the median of the last calls' (0 before the first)."""
        return float(np.median(self._call_times_s)) if self._call_times_s else 0.0

    # ------------------------------------------------------------------ obstacles and the exact check
    def scene(self, obstacles: list[Polytope | MovingObstacle], s0: np.ndarray, t_s: float,
              clearance: Clearance = NO_CLEARANCE) -> Scene:
        """Select and pack the obstacles of a call at the state ``s0 (9,)`` and time ``t_s``, grown by
        ``clearance``: moving obstacles are selected (and named) by where they are at ``t_s``; the optimizer and the
        check see them where they are at every predicted step."""
        sc = self.supervisor_config
        snaps = [obstacle_snapshot(o, t_s) for o in obstacles]
        sel = select_obstacles(snaps, s0[0:3], sc.sensing_box_m, sc.max_obstacles)
        chosen = [snaps[j] for j in sel.indices]
        movers = [o if isinstance(o, MovingObstacle) and not o.is_static else None for o in obstacles]
        margins = {o.id: o.margin_m for o in obstacles if isinstance(o, MovingObstacle) and o.margin_m > 0.0}
        return self.scene_of(chosen, [movers[j] for j in sel.indices], t_s, sel.keys, sel, clearance, margins)

    def scene_of(self, chosen: list[Polytope], movers: list[MovingObstacle | None] | None = None, t0_s: float = 0.0,
                 keys: tuple[str, ...] | None = None, selection: ObstacleSelection | None = None,
                 clearance: Clearance = NO_CLEARANCE, margins: dict[str, float] | None = None) -> Scene:
        """A :class:`Scene` of the obstacles ``chosen`` (as they are at ``t0_s``; ``movers[j]`` obstacle j's motion,
        None = static), grown by ``clearance`` and, the obstacle named k, by ``margins[k]`` (m) on top."""
        sc = self.supervisor_config
        h, v = clearance.horizontal_m, clearance.vertical_m
        extra = margins or {}
        grow = None if clearance.zero and not extra else (
            lambda o: self._grown(o, h + extra.get(o.name, 0.0), v + extra.get(o.name, 0.0)))
        return make_scene(chosen, movers, t0_s, self.dt_s, self.horizon, sc.obstacle_faces, keys, selection, grow,
                          clearance)

    def _reference(self, reference: Reference, t0_s: float, s0: np.ndarray) -> np.ndarray:
        """The reference window ``(T+1, 9)`` from the governed reference time, yaw unwrapped near ``s0``'s."""
        return reference_window(reference, t0_s, self.dt_s, self.horizon + 1, float(s0[YAW]), self.governor,
                                s0[0:3])

    def _grown(self, obstacle: Polytope, horizontal_m: float, vertical_m: float) -> Polytope:
        """``obstacle`` grown by the clearance ellipsoid, cached by the obstacle's faces and the clearance (onboard,
        every obstacle update brings new objects of the same shapes; the grown shape's vertices are what costs)."""
        A, b = np.asarray(obstacle.A), np.asarray(obstacle.b)
        key = (A.tobytes(), b.tobytes(), horizontal_m, vertical_m)
        hit = self._grown_cache.get(key)
        if hit is not None and hit.name == obstacle.name and np.array_equal(hit.center, obstacle.center):
            return hit
        grown = grow_polytope(obstacle, horizontal_m, vertical_m)
        if len(self._grown_cache) >= _GROWN_CACHE_SIZE:
            self._grown_cache.pop(next(iter(self._grown_cache)))  # the oldest
        self._grown_cache[key] = grown
        return grown

    def _decide_waiver(self, scene: Scene, s0: np.ndarray) -> None:
        """Once per call: where the vehicle now (``s0 (9,)``) is already inside the clearance, the call's plans are
        checked against the true obstacles (``scene.waived``; the old acceptance rule, so the vehicle can move on and
        never closer than it allowed)."""
        if scene.true_obstacles is None or not scene.M:  # nothing grown (no clearance, no margins)
            return
        sc = self.supervisor_config
        try:
            rep = check_trajectory(self.parts_pack, scene.pack.with_translations(None), self.model, s0[None],
                                   sc.safety_margin, lp_band=sc.safety_lp_band, exact_lp=sc.safety_exact_lp,
                                   substeps=1)
        except (ValueError, RuntimeError, FloatingPointError):
            logger.exception("%s: clearance check of the current pose failed (clearance kept)", self.name)
            return
        scene.waived = not rep.safe

    def check(self, states: np.ndarray, scene: Scene, t_offset_steps: int = 0) -> SafetyReport:
        """The exact safety check of ``states`` (the first one ``t_offset_steps`` steps after the state time) against
        the scene's obstacles grown by its clearance, or against the true obstacles where the vehicle is already
        inside the clearance (``scene.waived``; reported as ``clearance_waived``). An error inside it counts as unsafe
        (reported, never raised)."""
        try:
            if not scene.waived:
                return self._check_against(states, scene, scene.pack, t_offset_steps)
            rep = self._check_against(states, scene, scene.true_pack, t_offset_steps)
            c = scene.clearance
            return replace(rep, clearance_waived=True, message=(
                f"clearance {c.horizontal_m:.2f}/{c.vertical_m:.2f} m (h/v) not met where the vehicle is now: "
                f"checked against the true obstacles; {rep.message}"))
        except (ValueError, RuntimeError, FloatingPointError) as exc:
            logger.exception("%s: safety check failed", self.name)
            n = states.shape[0]
            return SafetyReport(False, -math.inf, np.full(n, -math.inf), 0, None, f"safety check failed: {exc}")

    def _check_against(self, states: np.ndarray, scene: Scene, pack: ObstaclePack, t_offset_steps: int) -> SafetyReport:
        """:func:`check_trajectory` of ``states`` against ``pack`` (moving obstacles where they are at every checked
        pose) and the floor."""
        sc = self.supervisor_config
        n_t, sub = states.shape[0], sc.safety_substeps
        # moving obstacles: where they are at every checked pose (samples and sub-steps, as check_trajectory
        # interpolates the poses)
        tr = scene.translations(scene.t0_s + self.dt_s * (t_offset_steps + np.arange((n_t - 1) * sub + 1) / sub))
        rep = check_trajectory(
            self.parts_pack, pack.with_translations(None), self.model, states, sc.safety_margin,
            lp_band=sc.safety_lp_band, exact_lp=sc.safety_exact_lp, substeps=sub, translations=tr,
        )
        floor = self.floor_for(scene.clearance)
        if floor is None or not np.all(np.isfinite(states)):
            return rep
        fl = floor.check(states, self.dt_s, sub)
        msg = rep.message if fl.safe else f"{fl.message}; {rep.message}"
        return replace(rep, safe=rep.safe and fl.safe, message=msg, floor_margin_m=fl.margin_m,
                       floor_steps=fl.margin_steps)

    def check_time_s(self) -> float:
        """Expected duration of one exact safety check (running mean of the measured ones)."""
        return 0.005 if self._check_s is None else self._check_s

    def _timed_check(self, states: np.ndarray, scene: Scene, t_offset_steps: int = 0) -> SafetyReport:
        """:meth:`check`, timed for :meth:`check_time_s`."""
        t0 = time.perf_counter()
        rep = self.check(states, scene, t_offset_steps)
        dt = time.perf_counter() - t0
        self._check_s = dt if self._check_s is None else 0.7 * self._check_s + 0.3 * dt
        self._check_total_s += dt
        return rep

"""Settings of the proposed planner (:class:`ScaleADMMConfig`): one declarative field per setting with its doc line,
unit and range (:func:`flightstack.params.param`), validated from that metadata. Paper values where the paper gives
them; why the other defaults are what they are: docs/decisions/proposed-defaults.md."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from flightstack.params import ParamError, param
from flightstack.planners.config_fields import config_from_dict
from flightstack.planners.supervisor import SupervisorConfig

__all__ = ["ScaleADMMConfig", "DTYPES"]

DTYPES = ("float64", "float32")
_G = 9.80665

# the prediction model's defaults (QuadrotorModel's), for paper_exact()
_MODEL_TAU_ATT_S = 0.15
_MODEL_DRAG_PER_S = 0.1


@dataclass(frozen=True)
class ScaleADMMConfig(SupervisorConfig):
    """Settings of the proposed planner: the supervisor's (:class:`~flightstack.planners.supervisor.
    SupervisorConfig`: obstacles, reference governor, exact check, fallback chain) and the optimizer's below.
    Weights are diagonals: ``Q_s`` over ``(p (3), v (3), roll, pitch, yaw)``, ``Q_u`` over ``(roll_cmd, pitch_cmd,
    yaw_rate_cmd, thrust_acc)`` measured from hover."""

    # ---- the MPC problem
    horizon: int = param(16, lo=1, doc="prediction horizon T (steps; paper)")
    dt_s: float = param(0.1, lo=0.0, lo_open=True, unit="s", doc="prediction step (paper)")
    Q_s: tuple[float, ...] = param((4.0, 4.0, 4.0, 0.5, 0.5, 0.5, 0.1, 0.1, 0.5), lo=0.0,
                                   doc="state tracking weights (9)")
    Q_u: tuple[float, ...] = param((0.5, 0.5, 0.2, 0.05), lo=0.0, doc="input weights from hover (4)")
    Q_terminal: tuple[float, ...] | None = param(None, lo=0.0, doc="terminal state weights (9); None = Q_s")
    R_du: tuple[float, ...] | None = param((8.0, 8.0, 4.0, 0.16), lo=0.0,
                                           doc="input-rate weights (4) on consecutive inputs, the first against "
                                               "the input the vehicle flies; None = the paper's cost")
    state_bounds: bool = param(True, doc="hard speed/tilt bounds of the model in the state QP")
    # ---- the ADMM
    sigma: float = param(300.0, lo=0.0, lo_open=True, doc="ADMM penalty (paper)")
    max_iterations: int = param(25, lo=1, doc="ADMM iteration cap per plan")
    min_iterations: int = param(1, lo=0, doc="ADMM iterations before the stopping criteria apply")
    eps_pri: float = param(1e-4, lo=0.0, doc="primal stopping criterion (paper; sum over the triples)")
    eps_dual: float = param(1e-2, lo=0.0, doc="dual stopping criterion (paper; sum over the triples)")
    budget_s: float = param(0.080, lo=0.0, lo_open=True, unit="s", doc="compute deadline per plan() call")
    alpha_margin: float = param(0.1, lo=0.0, doc="the ADMM targets alpha* >= 1 + alpha_margin")
    obstacle_inflation_m: float = param(0.1, lo=0.0, unit="m",
                                        doc="the ADMM plans at least this far from the true obstacles ...; 0 = the "
                                            "paper")
    obstacle_slack_m: float = param(0.05, lo=0.0, unit="m",
                                    doc="... and at least this beyond the supervisor's clearance budget (its slack, "
                                        "so that its plans pass the check against the grown obstacles); per face the "
                                        "obstacle grows by max(obstacle_inflation_m, clearance + this)")
    active_alpha: float | None = param(0.05, doc="active set: only triples with alpha* < 1 + alpha_margin + this "
                                                 "enter the ADMM; None = every triple (paper)")
    active_hysteresis: bool = param(True, doc="a triple stays in the active set once it entered")
    active_exit_alpha: float | None = param(1.0, lo=0.0,
                                            doc="a warm-started triple leaves the active set when its alpha* is "
                                                "this above the entry threshold; None = it stays")
    warm_start: bool = param(True, doc="warm-start from the previous iterate (shifted, remapped by obstacle)")
    lemke_fallback: bool = param(True, doc="piqp re-solve of the dual QPs Lemke does not certify")
    qp_eps_abs: float = param(1e-7, lo=0.0, lo_open=True, doc="piqp absolute tolerance of the state QP")
    qp_eps_rel: float = param(1e-8, lo=0.0, lo_open=True, doc="piqp relative tolerance of the state QP")
    dtype: str = param("float64", choices=DTYPES, doc="torch dtype of the ADMM tensors")
    device: str = param("cpu", doc="torch device of the ADMM tensors (cpu, cuda, ...)")
    # ---- the local-minimum escape (flightstack.planners.admm_escape)
    escape: bool = param(True, doc="detour candidates when the plans stall in front of an obstacle")
    escape_after: int = param(10, lo=1, doc="stalled plans in a row before the vehicle counts as blocked")
    escape_lag_m: float = param(1.0, lo=0.0, lo_open=True, unit="m",
                                doc="stalled: the plan ends more than this from the reference's end ...")
    escape_progress_m: float = param(0.5, lo=0.0, lo_open=True, unit="m",
                                     doc="... and progresses less than this toward it over the horizon")
    escape_motion_m: float = param(0.25, lo=0.0, lo_open=True, unit="m",
                                   doc="blocked: the vehicle moved less than this over the stalled plans")
    escape_clearance_m: float = param(0.4, lo=0.0, lo_open=True, unit="m",
                                      doc="a detour guide clears the obstacle's vertices by the body radius + this")
    escape_max_offset_m: float = param(3.0, lo=0.0, lo_open=True, unit="m", doc="largest sideways detour offset")
    escape_min_z_m: float = param(0.5, unit="m", doc="a downward detour stays above this height")
    escape_iterations: int = param(10, lo=1, doc="ADMM iterations per detour candidate")
    escape_budget_s: float = param(0.05, lo=0.0, lo_open=True, unit="s", doc="at most this per candidate")
    escape_share: float = param(0.5, lo=0.0, lo_open=True, hi=1.0,
                                doc="share of budget_s kept for the escape on a tick where it can fire (< 1)")
    escape_gain: float = param(0.9, lo=0.0, lo_open=True,
                               doc="a candidate must cost less than this times the plan's own tracking cost")
    # ---- the prediction model used when no model is passed
    model_tau_att_s: float = param(_MODEL_TAU_ATT_S, lo=0.0, lo_open=True, unit="s",
                                   doc="attitude time constant of the prediction model")
    model_drag_per_s: float = param(_MODEL_DRAG_PER_S, lo=0.0, unit="1/s", doc="linear drag of the model")
    model_max_tilt_rad: float = param(math.radians(35.0), lo=0.0, lo_open=True, unit="rad", doc="tilt bound")
    model_max_speed_xy_mps: float = param(6.0, lo=0.0, lo_open=True, unit="m/s",
                                          doc="speed bound per horizontal axis (east, north)")
    model_max_speed_z_mps: float = param(3.0, lo=0.0, lo_open=True, unit="m/s", doc="vertical speed bound")
    model_thrust_acc_range_mps2: tuple[float, float] = param((0.3 * _G, 2.0 * _G), lo=0.0, unit="m/s^2",
                                                             doc="mass-normalised thrust range (min < g < max)")

    def __post_init__(self) -> None:
        super().__post_init__()

        def bad(name: str, expect: str) -> None:
            raise ParamError(f"ScaleADMMConfig.{name}: {getattr(self, name)!r}, expected {expect}")

        for name, n in (("Q_s", 9), ("Q_u", 4), ("Q_terminal", 9), ("R_du", 4)):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                bad(name, f"{n} finite weights >= 0")
        if self.min_iterations > self.max_iterations:
            bad("min_iterations", "an int in [0, max_iterations]")
        if self.escape_share >= 1.0:
            bad("escape_share", "a number in (0, 1)")
        thr = self.model_thrust_acc_range_mps2
        if not thr[0] < _G < thr[1]:
            bad("model_thrust_acc_range_mps2", "(min, max) m/s^2 with 0 <= min < g < max")

    @classmethod
    def paper_exact(cls, **changes: Any) -> ScaleADMMConfig:
        """The paper's algorithm without this project's additions: every (i, j, t) triple in the ADMM, the true
        obstacles (no clearance budget beyond its fixed part, 0 by default), the paper's cost (no input-rate term),
        no local-minimum escape, the safety check at the plan's samples only, the time-indexed reference, and the
        prediction model's own default time constant and drag. ``changes`` override fields."""
        base: dict[str, Any] = {"active_alpha": None, "obstacle_inflation_m": 0.0, "obstacle_slack_m": 0.0,
                                "R_du": None, "escape": False,
                                "clearance_tracking_b_s": 0.0, "clearance_tracking_c_s2": 0.0,
                                "clearance_latency_gain": 0.0, "clearance_latency_mover_gain": 0.0,
                                "safety_substeps": 1, "reference_lead_s": None,
                                "model_tau_att_s": _MODEL_TAU_ATT_S, "model_drag_per_s": _MODEL_DRAG_PER_S}
        base.update(changes)
        return cls(**base)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ScaleADMMConfig:
        """Build from a mapping; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

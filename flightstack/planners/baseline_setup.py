"""What the baseline planners (OBCA, RDA) share when they are built: config coercion, the model, the parts and the
cost weights, so that both read their settings the same way; ``check_optional_nonnegative`` also validates the
proposed planner's and the reference governor's optional settings."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightstack.geometry import Polytope
from flightstack.geometry.robot import quadrotor_body
from flightstack.models import QuadrotorModel
from flightstack.planners.config_fields import config_from_dict
from flightstack.planners.safety import PartsPack

__all__ = ["PlannerSetup", "check_optional_nonnegative", "planner_setup"]

def check_optional_nonnegative(owner: str, value: object) -> None:
    """Raise ``ValueError`` naming ``owner`` (e.g. ``"RDAConfig.reference_lead_s"``) unless ``value`` is None or a
    finite number >= 0 (bools refused)."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)
                              or not math.isfinite(value) or value < 0):
        raise ValueError(f"{owner}: {value!r}, expected None or a finite number >= 0")


@dataclass(frozen=True)
class PlannerSetup:
    """A baseline planner's resolved settings: ``config``, prediction ``model``, robot ``parts`` (as robot parts,
    body frame) and their ``parts_pack``, diagonal weights ``Q_s (9,)``, ``Q_u (4,)``, ``Q_terminal (9,)`` and the
    model's ``u_hover (4,)``."""

    config: Any
    model: QuadrotorModel
    parts: list[Polytope]
    parts_pack: PartsPack
    Q_s: np.ndarray
    Q_u: np.ndarray
    Q_terminal: np.ndarray
    u_hover: np.ndarray


def planner_setup(
    config_cls: type, config: Any, parts: list[Polytope] | None, model: QuadrotorModel | None
) -> PlannerSetup:
    """Resolve a baseline's constructor arguments: ``config`` an instance of ``config_cls``, a dict of its fields or
    None (defaults); ``model`` default ``QuadrotorModel(dt_s=config.dt_s)`` (a model with another dt raises
    ``ValueError``); ``parts`` default :func:`~flightstack.geometry.robot.quadrotor_body`."""
    if isinstance(config, dict):
        config = config_from_dict(config_cls, config)
    cfg = config or config_cls()
    model = model or QuadrotorModel(dt_s=cfg.dt_s)
    if abs(model.dt_s - cfg.dt_s) > 1e-12:
        raise ValueError(f"model.dt_s {model.dt_s} differs from {config_cls.__name__}.dt_s {cfg.dt_s}")
    robot = [p.as_robot_part() for p in (parts if parts is not None else quadrotor_body())]
    Q_s = np.asarray(cfg.Q_s, float)
    return PlannerSetup(
        config=cfg, model=model, parts=robot, parts_pack=PartsPack.from_parts(robot), Q_s=Q_s,
        Q_u=np.asarray(cfg.Q_u, float), Q_terminal=Q_s if cfg.Q_terminal is None else np.asarray(cfg.Q_terminal, float),
        u_hover=model.hover_input().numpy(),
    )

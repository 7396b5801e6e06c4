"""Planner registry: ``make_planner(name, **config)``.

Names: ``scale_admm`` (alias ``proposed``, the paper's method), ``obca`` and ``rda`` (the baselines); each is an
optimizer under the one supervisor (:class:`~flightstack.planners.supervisor.SupervisedPlanner`; ``supervision=
"bare"`` sends the optimizer's plan unchecked). Every planner
class takes ``(config, parts=None, model=None)`` where ``config`` is its config dataclass; ``make_planner`` builds
that dataclass from the keyword arguments (``parts=`` and ``model=`` are passed through), so unknown options raise a
``ValueError`` naming them. Planners are imported lazily (the baselines pull in casadi). New planners register with
:func:`register_planner`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["make_planner", "planner_names", "register_planner", "resolve_name"]


@dataclass(frozen=True)
class _Entry:
    module: str
    planner_class: str
    config_class: str


_ENTRIES: dict[str, _Entry | Callable[..., Any]] = {
    "scale_admm": _Entry("flightstack.planners.scale_admm", "ScaleADMMPlanner", "ScaleADMMConfig"),
    "obca": _Entry("flightstack.planners.obca", "OBCAPlanner", "OBCAConfig"),
    "rda": _Entry("flightstack.planners.rda", "RDAPlanner", "RDAConfig"),
}
_ALIASES: dict[str, str] = {"proposed": "scale_admm"}


def register_planner(name: str, factory: Callable[..., Any], aliases: tuple[str, ...] = ()) -> None:
    """Register ``factory(**config) -> Planner`` under ``name`` (and ``aliases``); replaces an earlier entry."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"register_planner: name must be a non-empty str, got {name!r}")
    _ENTRIES[name] = factory
    for a in aliases:
        _ALIASES[a] = name


def planner_names() -> list[str]:
    """Registered names and aliases, sorted."""
    return sorted(set(_ENTRIES) | set(_ALIASES))


def resolve_name(name: str) -> str:
    """Canonical name for ``name`` (aliases resolved). Raises ``ValueError`` for an unknown name."""
    if not isinstance(name, str):
        raise ValueError(f"planner name: expected a str, got {type(name).__name__}")
    key = _ALIASES.get(name.strip().lower(), name.strip().lower())
    if key not in _ENTRIES:
        raise ValueError(f"planner name: {name!r} is unknown; expected one of {planner_names()}")
    return key


def make_planner(name: str, **config: Any) -> Any:
    """Build a planner by name with its config fields as keyword arguments (plus optional ``parts``, ``model``).

    Example: ``make_planner("proposed", horizon=16, sigma=300.0, budget_s=0.08)``.
    """
    key = resolve_name(name)
    entry = _ENTRIES[key]
    if not isinstance(entry, _Entry):
        return entry(**config)
    parts = config.pop("parts", None)
    model = config.pop("model", None)
    mod = importlib.import_module(entry.module)
    cfg_cls = getattr(mod, entry.config_class)
    cls = getattr(mod, entry.planner_class)
    cfg = cfg_cls.from_dict(dict(config)) if hasattr(cfg_cls, "from_dict") else cfg_cls(**config)
    return cls(cfg, parts=parts, model=model)

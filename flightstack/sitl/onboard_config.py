"""The onboard configuration a SITL run flies: the deployed file (``deploy/jetson/flightstack.toml``), read with
:func:`flightstack.onboard.config.load_config`, with only what a SITL run must change overridden.

Overridden (:data:`SITL_KEYS`): the vehicle name, the MAVLink link (a loopback UDP port, the autopilot
personality), the mission (its file, ``start = "auto"`` unless the pilot is simulated, the scenario's takeoff
altitude and goal tolerance), the Zenoh endpoints (``obstacles.source = "zenoh"``, ``publish = true``: the harness
watches the onboard's status), the record paths, and the planner when the user picks another one or passes
options (``--planner-option`` keys update the deployed options of the same planner). ``--set SECTION.KEY=VALUE``
overrides come last. Everything else (budgets, timeouts, failsafes, rates) is the deployed value.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from flightstack.params import toml_value

#: The configuration deployed on the vehicle (what SITL flies).
DEPLOYED_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "jetson" / "flightstack.toml"
#: ``section.key`` a SITL run sets itself (besides the user's planner choice and ``--set`` overrides).
SITL_KEYS = ("vehicle.name", "link.url", "link.autopilot", "mission.file", "mission.start", "mission.takeoff_alt_m",
             "mission.goal_tolerance_m", "obstacles.source", "obstacles.connect", "obstacles.listen",
             "obstacles.publish", "record.rrd_path", "record.summary_path")
_PLANNER_ALIASES = {"proposed": "scale_admm"}


def deployed_sections(path: str | Path = DEPLOYED_CONFIG) -> dict[str, dict[str, Any]]:
    """The deployed config as ``{section: {key: value}}`` (validated; every key, defaults included)."""
    from flightstack.onboard.config import ConfigError, load_config

    try:
        return load_config(path).to_dict()
    except ConfigError as exc:
        raise ValueError(f"deployed onboard config: {exc}") from None


def sitl_sections(*, vehicle: str, link_url: str, autopilot: str, start: str, takeoff_alt_m: float,
                  goal_tolerance_m: float, planner: str, planner_options: dict[str, Any], connect: list[str],
                  listen: list[str], extra: dict[str, dict[str, Any]] | None = None,
                  base: dict[str, dict[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """The deployed sections (or ``base``) with a SITL run's keys set (:data:`SITL_KEYS`).

    ``planner_options`` update the deployed ``planner.options`` when ``planner`` is the deployed planner (aliases
    count as the same), else they replace them. ``extra`` sets further ``{section: {key: value}}``.
    """
    s = copy.deepcopy(base if base is not None else deployed_sections())
    s["vehicle"]["name"] = vehicle
    s["link"].update({"url": link_url, "autopilot": autopilot})
    s["mission"].update({"file": "mission.json", "start": start, "takeoff_alt_m": float(takeoff_alt_m),
                         "goal_tolerance_m": float(goal_tolerance_m)})
    same = _PLANNER_ALIASES.get(planner, planner) == _PLANNER_ALIASES.get(s["planner"]["name"], s["planner"]["name"])
    options = {**(s["planner"].get("options") or {}), **planner_options} if same else dict(planner_options)
    s["planner"].update({"name": planner, "options": options})
    s["obstacles"].update({"source": "zenoh", "connect": list(connect), "listen": list(listen), "publish": True})
    s["record"].update({"rrd_path": "flight.rrd", "summary_path": "onboard_summary.json"})
    for sec, table in (extra or {}).items():
        s.setdefault(sec, {}).update(table)
    return s


def write_checked_onboard_config(path: Path, sections: dict[str, dict[str, Any]], overrides: dict[str, Any],
                                 label: str = "") -> None:
    """Apply ``--set SECTION.KEY=VALUE`` overrides to ``sections``, validate them as an onboard config (relative
    paths against ``path``'s folder) and write the TOML file; a bad key or value is a ``ValueError`` naming it."""
    from flightstack.onboard.config import ConfigError, config_from_dict

    for key, val in overrides.items():
        sec, dot, name = key.partition(".")
        if not dot:
            raise ValueError(f"--set {key}: expected SECTION.KEY")
        sections.setdefault(sec, {})[name] = val
    try:
        config_from_dict(sections, base_dir=path.parent)
    except ConfigError as exc:
        raise ValueError(f"onboard config{f' ({label})' if label else ''}: {exc}") from None
    write_onboard_config(path, sections)


def write_onboard_config(path: Path, sections: dict[str, dict[str, Any]]) -> None:
    """``sections`` as a TOML file (``ValueError`` on a None value: TOML has no null)."""
    lines = []
    for name, table in sections.items():
        lines.append(f"[{name}]")
        for k, v in table.items():
            try:
                lines.append(f"{k} = {toml_value(v)}")
            except ValueError as exc:
                raise ValueError(f"onboard config {name}.{k}: {exc}") from None
        lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")

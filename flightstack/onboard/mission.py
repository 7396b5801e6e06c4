"""The mission file the onboard process flies: reference trajectory, goal, static obstacles (JSON).

Schema ``flightstack.mission/1``::

    {"schema": "flightstack.mission/1", "name": "wall",
     "reference": {"t_s": [..K], "pos_enu_m": [[x, y, z], ..], "vel_enu_mps": [[..], ..], "yaw_rad": [..K]},
     "goal_enu_m": [x, y, z], "goal_tolerance_m": 0.5, "time_limit_s": 16.0,
     "start_enu_m": [x, y, z],                      # optional: where the reference starts
     "sensing_box_m": [20, 20, 6],                  # optional: only obstacles inside this box are planned around
     "obstacles": [{"id": 0, "name": "wall", "A": [[..]], "b": [..], "center": [..]}]}

Mission time 0 is the first reference sample; the onboard clock starts it when the takeoff completes.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.geometry import Polytope
from flightstack.planners.base import Reference

MISSION_SCHEMA = "flightstack.mission/1"


class MissionError(ValueError):
    """An invalid mission file (the message names the field, the value and what was expected)."""


@dataclass(frozen=True)
class Mission:
    name: str
    reference: Reference
    goal_enu_m: np.ndarray
    goal_tolerance_m: float = 0.5
    time_limit_s: float = 60.0
    start_enu_m: np.ndarray | None = None
    sensing_box_m: tuple[float, float, float] | None = None
    obstacles: list[Polytope] = field(default_factory=list)

    def nearest_time_s(self, pos_enu_m: np.ndarray) -> float:
        """Reference time of the sample nearest to ``pos_enu_m`` (to resume a mission mid-way)."""
        d = np.linalg.norm(self.reference.pos_enu_m - np.asarray(pos_enu_m, float)[None, :], axis=1)
        return float(self.reference.t_s[int(np.argmin(d))] - self.reference.t_s[0])

    def to_dict(self) -> dict[str, Any]:
        r = self.reference
        d: dict[str, Any] = {
            "schema": MISSION_SCHEMA,
            "name": self.name,
            "reference": {"t_s": np.asarray(r.t_s, float).tolist(),
                          "pos_enu_m": np.asarray(r.pos_enu_m, float).tolist(),
                          "vel_enu_mps": np.asarray(r.vel_enu_mps, float).tolist(),
                          "yaw_rad": np.asarray(r.yaw_rad, float).tolist()},
            "goal_enu_m": [float(v) for v in self.goal_enu_m],
            "goal_tolerance_m": float(self.goal_tolerance_m),
            "time_limit_s": float(self.time_limit_s),
            "obstacles": [{"id": j, **o.to_dict()} for j, o in enumerate(self.obstacles)],
        }
        if self.start_enu_m is not None:
            d["start_enu_m"] = [float(v) for v in self.start_enu_m]
        if self.sensing_box_m is not None:
            d["sensing_box_m"] = [float(v) for v in self.sensing_box_m]
        return d


def _vec(d: dict, key: str, n: int, where: str) -> np.ndarray:
    try:
        a = np.asarray(d[key], dtype=float)
    except KeyError:
        raise MissionError(f"{where}.{key}: missing") from None
    except (TypeError, ValueError):
        raise MissionError(f"{where}.{key}: expected {n} numbers, got {d[key]!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise MissionError(f"{where}.{key}: expected {n} finite numbers, got {d[key]!r}")
    return a


def _pos_number(d: dict, key: str, default: float, where: str) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise MissionError(f"{where}.{key}: expected a positive number, got {v!r}")
    return float(v)


def mission_from_dict(d: Any, where: str = "mission") -> Mission:
    """Validate and build a mission (every error names the field)."""
    if not isinstance(d, dict):
        raise MissionError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if d.get("schema") != MISSION_SCHEMA:
        raise MissionError(f"{where}.schema: {d.get('schema')!r}, expected {MISSION_SCHEMA!r}")
    ref_d = d.get("reference")
    if not isinstance(ref_d, dict):
        raise MissionError(f"{where}.reference: expected an object with t_s, pos_enu_m, vel_enu_mps, yaw_rad")
    arrs = {}
    for key in ("t_s", "pos_enu_m", "vel_enu_mps", "yaw_rad"):
        if key not in ref_d:
            raise MissionError(f"{where}.reference.{key}: missing")
        try:
            arrs[key] = np.asarray(ref_d[key], dtype=float)
        except (TypeError, ValueError):
            raise MissionError(f"{where}.reference.{key}: expected numbers") from None
        if not np.all(np.isfinite(arrs[key])):
            raise MissionError(f"{where}.reference.{key}: non-finite values")
    try:
        ref = Reference(**arrs)
    except ValueError as exc:
        raise MissionError(f"{where}.reference: {exc}") from None
    obstacles = []
    obs_d = d.get("obstacles", [])
    if not isinstance(obs_d, list):
        raise MissionError(f"{where}.obstacles: expected a list, got {type(obs_d).__name__}")
    for j, o in enumerate(obs_d):
        try:
            p = Polytope.from_dict(o)
        except ValueError as exc:
            raise MissionError(f"{where}.obstacles[{j}]: {exc}") from None
        if not p.name:
            p = Polytope(p.A, p.b, center=p.center, name=f"obs{j:02d}")
        obstacles.append(p)
    sensing = d.get("sensing_box_m")
    return Mission(
        name=str(d.get("name", "")),
        reference=ref,
        goal_enu_m=_vec(d, "goal_enu_m", 3, where),
        goal_tolerance_m=_pos_number(d, "goal_tolerance_m", 0.5, where),
        time_limit_s=_pos_number(d, "time_limit_s", 60.0, where),
        start_enu_m=_vec(d, "start_enu_m", 3, where) if "start_enu_m" in d else None,
        sensing_box_m=tuple(float(v) for v in _vec(d, "sensing_box_m", 3, where)) if sensing is not None else None,
        obstacles=obstacles,
    )


def load_mission(path: str | Path) -> Mission:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise MissionError(f"mission file {str(path)!r}: cannot read: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise MissionError(f"mission file {str(path)!r}: not valid JSON: {exc}") from exc
    return mission_from_dict(data, where=path.name)


def save_mission(mission: Mission, path: str | Path) -> Path:
    path = Path(path)
    path.write_text(json.dumps(mission.to_dict(), allow_nan=False), encoding="utf-8")
    return path


def mission_from_scenario(scenario: Any) -> Mission:
    """A mission from a ``sim.world.Scenario`` (duck-typed: no import of ``sim`` here)."""
    return Mission(
        name=str(scenario.name), reference=scenario.reference, goal_enu_m=np.asarray(scenario.goal_enu_m, float),
        goal_tolerance_m=float(scenario.goal_tolerance_m), time_limit_s=float(scenario.time_limit_s),
        start_enu_m=np.asarray(scenario.start_enu_m, float),
        sensing_box_m=tuple(float(v) for v in scenario.sensing_box_m), obstacles=list(scenario.obstacles),
    )

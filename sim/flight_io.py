"""Save, load and independently re-check one flight (design.md section 5).

A flight folder holds three files, readable without flightstack (JSON + NumPy ``.npz``):

- ``flight.json``: outcome, metrics, configuration and one record per planning call (solve times).
- ``trajectory.npz``: the ground truth at plant rate: ``t`` (K,) s, ``pos_enu`` (K, 3) m, ``quat_wxyz`` (K, 4)
  (body FLU -> world ENU, scalar first); also ``vel_enu`` (K, 3), ``setpoint_pos_enu`` (K, 3), ``plan_index``
  (K,), and the reference ``ref_t`` (R,), ``ref_pos_enu`` (R, 3).
- ``world.json``: ``obstacles`` ``[{id, name, A, b, center}]`` (world frame, ``A y <= b``), ``robot_parts``
  ``[{name, A, b, center}]`` in the body frame (``A x <= b`` in body coordinates, ``center`` the part's scale
  centre), ``goal`` (3,), ``goal_tolerance_m``, ``start``, ``bounds_enu_m``, ``scenario``, ``seed``.

:func:`recheck` re-runs the collision test from the files alone with its own code (NumPy + scipy's HiGHS LP,
not ``flightstack.collision``): a part at body pose ``(R, p)`` overlaps an obstacle iff
``alpha* = min alpha s.t. A (x - c) <= alpha (b - A c), C (R x + p) <= d`` is below 1. Pairs are pre-filtered
by the obstacle's axis-aligned box against the part's bounding sphere and by separating faces of either
polytope; only the rest get the LP.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection
from scipy.spatial.transform import Rotation

logger = logging.getLogger(__name__)

__all__ = [
    "FLIGHT_FILE",
    "TRAJECTORY_FILE",
    "WORLD_FILE",
    "FlightFileError",
    "RecheckResult",
    "WorldData",
    "load_flight",
    "load_trajectory",
    "load_world",
    "recheck",
    "save_flight",
]

FLIGHT_FILE = "flight.json"
TRAJECTORY_FILE = "trajectory.npz"
WORLD_FILE = "world.json"


class FlightFileError(ValueError):
    """A flight folder is missing a file or holds malformed data (the message names file and field)."""


def _poly_dict(poly: Any) -> dict[str, Any]:
    return {"A": np.asarray(poly.A).tolist(), "b": np.asarray(poly.b).tolist(),
            "center": np.asarray(poly.center).tolist(), "name": str(getattr(poly, "name", ""))}


def _json_safe(x: Any) -> Any:
    """JSON-ready copy: NaN/inf -> None (strict JSON), numpy scalars/arrays -> Python numbers/lists."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def save_flight(result: Any, directory: str | Path) -> Path:
    """Write ``flight.json``, ``trajectory.npz``, ``world.json`` for a ``sim.lockstep.FlightResult``.

    Non-finite numbers in the JSON files are written as ``null`` (strict JSON).
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / FLIGHT_FILE, "w", encoding="utf-8") as f:
        json.dump(_json_safe(result.to_dict()), f, indent=1, allow_nan=False)
    np.savez_compressed(
        out / TRAJECTORY_FILE,
        t=np.asarray(result.t_s, float),
        pos_enu=np.asarray(result.pos_enu_m, float),
        quat_wxyz=np.asarray(result.quat_wxyz, float),
        vel_enu=np.asarray(result.vel_enu_mps, float),
        setpoint_pos_enu=np.asarray(result.setpoint_pos_enu_m, float),
        plan_index=np.asarray(result.plan_index, np.int64),
        ref_t=np.asarray(result.reference_t_s, float),
        ref_pos_enu=np.asarray(result.reference_pos_enu_m, float),
    )
    world = {
        "schema": "flightstack.world/1",
        "scenario": result.scenario,
        "seed": result.seed,
        "frames": "ENU world, FLU body; obstacles: A y <= b in world coordinates; robot_parts: A x <= b in body "
                  "coordinates (pose: y = R x + p with R from quat_wxyz, p = pos_enu)",
        "obstacles": [{"id": j, **_poly_dict(o)} for j, o in enumerate(result.obstacles)],
        "robot_parts": [_poly_dict(q) for q in result.robot_parts],
        "goal": [float(v) for v in result.goal_enu_m],
        "goal_tolerance_m": float(result.goal_tolerance_m),
        "start": [float(v) for v in result.start_enu_m],
        "bounds_enu_m": np.asarray(result.bounds_enu_m, float).tolist(),
    }
    with open(out / WORLD_FILE, "w", encoding="utf-8") as f:
        json.dump(_json_safe(world), f, indent=1, allow_nan=False)
    logger.info("saved flight to %s", out)
    return out


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise FlightFileError(f"{path}: missing (expected a flight folder with {FLIGHT_FILE}, {TRAJECTORY_FILE}, "
                              f"{WORLD_FILE})")
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as exc:
        raise FlightFileError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise FlightFileError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def load_flight(directory: str | Path) -> dict[str, Any]:
    """``flight.json`` as a dict."""
    return _read_json(Path(directory) / FLIGHT_FILE)


def load_trajectory(directory: str | Path) -> dict[str, np.ndarray]:
    """``trajectory.npz`` as a dict of arrays, shapes validated (``t`` (K,), ``pos_enu`` (K,3), ``quat_wxyz`` (K,4))."""
    path = Path(directory) / TRAJECTORY_FILE
    if not path.is_file():
        raise FlightFileError(f"{path}: missing")
    with np.load(path, allow_pickle=False) as z:
        data = {k: np.array(z[k]) for k in z.files}
    for key in ("t", "pos_enu", "quat_wxyz"):
        if key not in data:
            raise FlightFileError(f"{path}: missing array {key!r}")
    if data["t"].ndim != 1 or data["t"].shape[0] == 0:
        raise FlightFileError(f"{path}: t has shape {data['t'].shape}, expected (K,) with K >= 1 samples")
    K = data["t"].shape[0]
    for key, shape in (("t", (K,)), ("pos_enu", (K, 3)), ("quat_wxyz", (K, 4))):
        if data[key].shape != shape:
            raise FlightFileError(f"{path}: {key} has shape {data[key].shape}, expected {shape}")
        if not np.all(np.isfinite(data[key])):
            raise FlightFileError(f"{path}: {key} has non-finite entries")
    return data


def _arr(d: dict[str, Any], key: str, where: str, shape: tuple[int | None, ...]) -> np.ndarray:
    if key not in d:
        raise FlightFileError(f"{where}: missing {key!r}")
    try:
        a = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError):
        raise FlightFileError(f"{where}.{key}: not numeric") from None
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=False)):
        raise FlightFileError(f"{where}.{key}: shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise FlightFileError(f"{where}.{key}: non-finite entries")
    return a


@dataclass(frozen=True)
class WorldData:
    """``world.json`` as arrays: obstacles ``[(A (m,3), b (m,))]``, parts ``[(A, b, center (3,))]``, goal."""

    obstacles: list[tuple[np.ndarray, np.ndarray]]
    obstacle_names: list[str]
    robot_parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    part_names: list[str]
    goal: np.ndarray
    raw: dict[str, Any]

    def polytopes(self) -> tuple[list[Any], list[Any]]:
        """(obstacles, robot_parts) as ``flightstack.geometry.Polytope`` (re-validated)."""
        from flightstack.geometry import Polytope

        obs = [Polytope(A, b, name=n) for (A, b), n in zip(self.obstacles, self.obstacle_names, strict=True)]
        parts = [Polytope(A, b, center=c, name=n).as_robot_part()
                 for (A, b, c), n in zip(self.robot_parts, self.part_names, strict=True)]
        return obs, parts


def load_world(directory: str | Path) -> WorldData:
    """``world.json`` with every polytope's arrays validated (shapes, finite numbers)."""
    path = Path(directory) / WORLD_FILE
    data = _read_json(path)
    for key in ("obstacles", "robot_parts", "goal"):
        if key not in data:
            raise FlightFileError(f"{path}: missing {key!r}")
    obstacles, onames = [], []
    for j, o in enumerate(data["obstacles"]):
        where = f"{path.name}: obstacles[{j}]"
        A = _arr(o, "A", where, (None, 3))
        obstacles.append((A, _arr(o, "b", where, (A.shape[0],))))
        onames.append(str(o.get("name", f"#{o.get('id', j)}")))
    parts, pnames = [], []
    for i, q in enumerate(data["robot_parts"]):
        where = f"{path.name}: robot_parts[{i}]"
        A = _arr(q, "A", where, (None, 3))
        parts.append((A, _arr(q, "b", where, (A.shape[0],)), _arr(q, "center", where, (3,))))
        pnames.append(str(q.get("name", f"part{i}")))
    if not parts:
        raise FlightFileError(f"{path}: robot_parts is empty")
    goal = _arr(data, "goal", path.name, (3,))
    return WorldData(obstacles, onames, parts, pnames, goal, data)


# ------------------------------------------------------------------------------------------ recheck
@dataclass(frozen=True)
class RecheckResult:
    """Independent collision re-check of a saved flight.

    ``collision``: some sample has alpha* < 1 - tol; ``step``, ``t_s``, ``part``, ``obstacle``, ``alpha`` describe
    the first one (lowest sample index, then part, then obstacle); ``n_samples`` checked, ``n_lp`` LPs solved;
    ``reached_goal`` / ``min_goal_distance_m`` from the trajectory and the goal in world.json.
    """

    collision: bool
    step: int | None
    t_s: float | None
    part: int | None
    part_name: str | None
    obstacle: int | None
    obstacle_name: str | None
    alpha: float | None
    n_samples: int
    n_lp: int
    reached_goal: bool
    min_goal_distance_m: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _vertices(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    m = A.shape[0]
    res = linprog(np.r_[0.0, 0.0, 0.0, -1.0], A_ub=np.hstack([A, np.linalg.norm(A, axis=1)[:, None]]), b_ub=b,
                  bounds=[(None, None)] * 3 + [(0.0, None)], method="highs")
    if res.status != 0 or res.x[3] <= 0:
        raise FlightFileError(f"polytope with {m} faces has no interior (Chebyshev LP status {res.status})")
    return HalfspaceIntersection(np.hstack([A, -b[:, None]]), res.x[:3]).intersections


def _alpha_lp(A: np.ndarray, b_rel: np.ndarray, CR: np.ndarray, rhs: np.ndarray) -> float:
    """min alpha s.t. A y <= alpha b_rel, CR y <= rhs (y = part point relative to its centre, body axes)."""
    nr = A.shape[0]
    A_ub = np.vstack([np.hstack([A, -b_rel[:, None]]), np.hstack([CR, np.zeros((CR.shape[0], 1))])])
    b_ub = np.concatenate([np.zeros(nr), rhs])
    res = linprog(np.r_[0.0, 0.0, 0.0, 1.0], A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * 3 + [(0.0, None)],
                  method="highs")
    if res.status != 0:
        raise RuntimeError(f"recheck alpha LP: status {res.status} ({res.message})")
    return float(res.x[3])


def recheck(directory: str | Path, *, tol: float = 1e-9, chunk: int = 2000) -> RecheckResult:
    """Re-run the exact collision test on a saved flight from its files only (see the module docstring)."""
    world = load_world(directory)
    traj = load_trajectory(directory)
    P = traj["pos_enu"]
    q = traj["quat_wxyz"]
    R_all = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, :1]])).as_matrix()  # normalises
    K = P.shape[0]
    parts = []
    for A, b, c in world.robot_parts:
        nrm = np.linalg.norm(A, axis=1)
        A_n, b_n = A / nrm[:, None], b / nrm
        b_rel = b_n - A_n @ c
        if np.min(b_rel) <= 0:
            raise FlightFileError(f"{WORLD_FILE}: a robot part's centre {c.tolist()} is not strictly inside it")
        V = _vertices(A_n, b_n) - c
        parts.append((A_n, b_rel, c, V, float(np.max(np.linalg.norm(V, axis=1)))))
    obs = []
    for C, d in world.obstacles:
        nrm = np.linalg.norm(C, axis=1)
        C_n, d_n = C / nrm[:, None], d / nrm
        W = _vertices(C_n, d_n)
        obs.append((C_n, d_n, W, W.min(axis=0), W.max(axis=0)))
    n_lp = 0
    first: tuple[int, int, int, float] | None = None
    for k0 in range(0, K, chunk):
        Rk, Pk = R_all[k0:k0 + chunk], P[k0:k0 + chunk]
        hits: list[tuple[int, int, int, float]] = []
        for i, (A, b_rel, c, V, r) in enumerate(parts):
            rho = Pk + Rk @ c  # (k, 3)
            for j, (C, d, W, lo, hi) in enumerate(obs):
                gap = np.linalg.norm(np.maximum(0.0, np.maximum(lo - rho, rho - hi)), axis=1)
                cand = np.flatnonzero(gap <= r * (1 + 1e-9) + 1e-9)
                if cand.size == 0:
                    continue
                Rc, rc = Rk[cand], rho[cand]
                Vw = rc[:, None, :] + np.einsum("kab,vb->kva", Rc, V)  # (n, nv, 3) part vertices in the world
                sep_o = np.max(np.min(np.einsum("fa,kva->kfv", C, Vw), axis=2) - d[None], axis=1) > 1e-9
                AR = np.einsum("fa,kba->kfb", A, Rc)  # world normals of the part's faces
                proj = np.einsum("kfb,wb->kfw", AR, W) - np.einsum("kfb,kb->kf", AR, rc)[:, :, None]
                sep_p = np.max(np.min(proj, axis=2) - b_rel[None], axis=1) > 1e-9
                for m in np.flatnonzero(~(sep_o | sep_p)):
                    k = int(cand[m])
                    if hits and k0 + k > min(hits)[0]:
                        break  # a collision earlier in this chunk is already known
                    n_lp += 1
                    CR = C @ Rc[m]
                    alpha = _alpha_lp(A, b_rel, CR, d - C @ rc[m])
                    if alpha < 1.0 - tol:
                        hits.append((k0 + k, i, j, alpha))
                        break
        if hits:
            first = min(hits)
            break
    dist = np.linalg.norm(P - world.goal[None], axis=1)
    tol_goal = float(world.raw.get("goal_tolerance_m", 0.5))
    t = traj["t"]
    if first is None:
        return RecheckResult(False, None, None, None, None, None, None, None, K, n_lp,
                             bool(np.any(dist <= tol_goal)), float(np.min(dist)))
    k, i, j, a = first
    return RecheckResult(True, k, float(t[k]), i, world.part_names[i], j, world.obstacle_names[j], a, K, n_lp,
                         bool(np.any(dist[: k + 1] <= tol_goal)), float(np.min(dist[: k + 1])))

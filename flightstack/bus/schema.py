"""Versioned JSON messages on the bus: obstacle snapshots, vehicle state, plans and status.

Zenoh keys (design.md section 6): ``flightstack/<vehicle>/obstacles|state|plan|status``. Every payload is
a UTF-8 JSON object (encoding ``application/json``) with ``"schema"`` and ``"version"`` fields, the
``vehicle`` name, ``stamp_s`` (seconds on the sender's clock, normally UNIX time; receivers reject
stamps in the future or far past) and a per-publisher sequence number ``seq``.

Obstacle snapshot (``flightstack.obstacles``, version 1), a full snapshot of the local map::

    {"schema": "flightstack.obstacles", "version": 1, "vehicle": "uav1", "frame": "enu",
     "stamp_s": 1765000000.25, "seq": 17,
     "obstacles": [
       {"id": "wall-3", "type": "hrep", "A": [[1, 0, 0], ...], "b": [2.0, ...], "center": [x, y, z]},
       {"id": "box-1", "type": "box", "half_extents_m": [0.5, 0.5, 1.0], "center_enu_m": [3, 4, 1],
        "quat_wxyz": [1, 0, 0, 0], "velocity_enu_mps": [0.5, 0, 0], "ttl_s": 2.0}]}

``center`` (hrep), ``quat_wxyz`` (box), ``velocity_enu_mps`` (default zero: static) and ``ttl_s``
(default: valid until the next snapshot) are optional. The polytope given is its pose at ``stamp_s``.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flightstack.bus.validate import (
    BusLimits,
    BusMessageError,
    check_header,
    check_stamp,
    get_array,
    get_bool,
    get_field,
    get_float,
    get_int,
    get_name,
    get_text,
    parse_json,
)
from flightstack.geometry import GeometryError, Polytope
from flightstack.rotations import quat_to_rotation_matrix

SCHEMA_OBSTACLES = "flightstack.obstacles"
SCHEMA_STATE = "flightstack.state"
SCHEMA_PLAN = "flightstack.plan"
SCHEMA_STATUS = "flightstack.status"
VERSION = 1
FRAMES = ("enu",)
KEY_PREFIX = "flightstack"
TOPICS = ("obstacles", "state", "plan", "status")


def key_for(vehicle: str, topic: str) -> str:
    """Zenoh key ``flightstack/<vehicle>/<topic>``; ``vehicle="*"`` gives the fleet-wide expression."""
    if topic not in TOPICS:
        raise ValueError(f"topic: got {topic!r}, expected one of {TOPICS}")
    if vehicle != "*":
        get_name({"vehicle": vehicle}, "vehicle")
    return f"{KEY_PREFIX}/{vehicle}/{topic}"


def vehicle_from_key(key: str) -> str | None:
    """The ``<vehicle>`` part of ``flightstack/<vehicle>/<topic>``, or None if the key has another form."""
    parts = str(key).split("/")
    if len(parts) == 3 and parts[0] == KEY_PREFIX and parts[2] in TOPICS:
        return parts[1]
    return None


def _dumps(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")


# ============================================================ obstacles
@dataclass(frozen=True)
class TrackedObstacle:
    """One obstacle of a snapshot: its polytope at the snapshot stamp, velocity and time to live."""

    id: str
    polytope: Polytope
    velocity_enu_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ttl_s: float | None = None

    @property
    def is_moving(self) -> bool:
        return bool(np.any(self.velocity_enu_mps != 0.0))

    def at(self, dt_s: float) -> Polytope:
        """The polytope ``dt_s`` seconds after the snapshot stamp (constant-velocity translation)."""
        if not self.is_moving:
            return self.polytope
        return self.polytope.translated(self.velocity_enu_mps * dt_s)


@dataclass(frozen=True)
class ObstacleSnapshot:
    """A validated full snapshot of a vehicle's local obstacle map."""

    vehicle: str
    stamp_s: float
    seq: int
    obstacles: tuple[TrackedObstacle, ...]
    frame: str = "enu"

    @property
    def ids(self) -> list[str]:
        return [o.id for o in self.obstacles]

    def polytopes(self) -> list[Polytope]:
        return [o.polytope for o in self.obstacles]


def obstacle_to_dict(ob: TrackedObstacle) -> dict[str, Any]:
    """H-rep JSON form of one obstacle."""
    p = ob.polytope
    d: dict[str, Any] = {"id": ob.id, "type": "hrep", "A": p.A.tolist(), "b": p.b.tolist(),
                         "center": p.center.tolist()}
    if ob.is_moving:
        d["velocity_enu_mps"] = [float(v) for v in ob.velocity_enu_mps]
    if ob.ttl_s is not None:
        d["ttl_s"] = float(ob.ttl_s)
    return d


def encode_obstacles(snapshot: ObstacleSnapshot) -> bytes:
    """Serialise a snapshot (every obstacle as H-rep) to UTF-8 JSON bytes."""
    return _dumps({
        "schema": SCHEMA_OBSTACLES,
        "version": VERSION,
        "vehicle": snapshot.vehicle,
        "frame": snapshot.frame,
        "stamp_s": float(snapshot.stamp_s),
        "seq": int(snapshot.seq),
        "obstacles": [obstacle_to_dict(o) for o in snapshot.obstacles],
    })


def _common(obj: dict[str, Any], schema: str, limits: BusLimits, now_s: float | None,
            vehicle: str | None) -> tuple[str, float, int]:
    check_header(obj, schema, VERSION)
    name = get_name(obj, "vehicle")
    if vehicle is not None and name != vehicle:
        raise BusMessageError("vehicle", "vehicle", name, repr(vehicle))
    stamp = get_float(obj, "stamp_s")
    assert stamp is not None
    check_stamp(stamp, now_s, limits)
    seq = get_int(obj, "seq")
    return name, stamp, seq


@functools.lru_cache(maxsize=1024)
def _hrep_polytope(A: bytes, b: bytes, center: bytes | None, name: str) -> Polytope:
    """Validated Polytope from raw float64 bytes, cached: a static map re-sends the same obstacles every
    snapshot and the validation LPs cost milliseconds each. Polytopes are immutable, so sharing is safe.
    GeometryError is not cached (lru_cache does not store exceptions)."""
    c = None if center is None else np.frombuffer(center, dtype=np.float64)
    return Polytope(np.frombuffer(A, dtype=np.float64).reshape(-1, 3), np.frombuffer(b, dtype=np.float64),
                    center=c, name=name)


def _decode_obstacle(item: Any, i: int, limits: BusLimits) -> TrackedObstacle:
    pre = f"obstacles[{i}]."
    if not isinstance(item, dict):
        raise BusMessageError("field", f"obstacles[{i}]", type(item).__name__, "a JSON object")
    oid = get_name(item, "id", pre, id_like=True)
    kind = get_field(item, "type", pre)
    lim = limits.max_abs_coord_m
    if kind == "hrep":
        A_raw = get_field(item, "A", pre)
        if isinstance(A_raw, list) and len(A_raw) > limits.max_faces:
            raise BusMessageError("too_many_faces", pre + "A", f"{len(A_raw)} faces", f"<= {limits.max_faces}")
        A = get_array(item, "A", (None, 3), pre)
        b = get_array(item, "b", (A.shape[0],), pre, max_abs=lim)
        center = get_array(item, "center", (3,), pre, optional=True, max_abs=lim)
        try:
            poly = _hrep_polytope(A.tobytes(), b.tobytes(), None if center is None else center.tobytes(), oid)
        except GeometryError as exc:
            raise BusMessageError("geometry", pre + "A/b", str(exc), "a bounded polytope with an interior") from None
    elif kind == "box":
        h = get_array(item, "half_extents_m", (3,), pre, max_abs=lim)
        if np.any(h <= 0):
            raise BusMessageError("range", pre + "half_extents_m", h.tolist(), "all > 0")
        c = get_array(item, "center_enu_m", (3,), pre, max_abs=lim)
        q = get_array(item, "quat_wxyz", (4,), pre, optional=True)
        R = None
        if q is not None:
            nq = float(np.linalg.norm(q))
            if abs(nq - 1.0) > 1e-3:
                raise BusMessageError("range", pre + "quat_wxyz", q.tolist(), "a unit quaternion (|q| = 1 +- 1e-3)")
            R = quat_to_rotation_matrix(q)  # normalised there
        try:
            poly = Polytope.box(h, center=c, rotation=R, name=oid)
        except GeometryError as exc:
            raise BusMessageError("geometry", pre + "half_extents_m", str(exc), "a valid box") from None
    else:
        raise BusMessageError("field", pre + "type", kind, "'hrep' or 'box'")
    vel = get_array(item, "velocity_enu_mps", (3,), pre, optional=True)
    if vel is None:
        vel = np.zeros(3)
    elif float(np.linalg.norm(vel)) > limits.max_speed_mps:
        raise BusMessageError("range", pre + "velocity_enu_mps", vel.tolist(), f"speed <= {limits.max_speed_mps} m/s")
    ttl = get_float(item, "ttl_s", pre, optional=True, lo=0.0, lo_open=True, hi=3600.0)
    vel.setflags(write=False)
    return TrackedObstacle(id=oid, polytope=poly, velocity_enu_mps=vel, ttl_s=ttl)


def decode_obstacles(payload: bytes | str, *, limits: BusLimits | None = None, now_s: float | None = None,
                     vehicle: str | None = None) -> ObstacleSnapshot:
    """Parse and fully validate an obstacle snapshot.

    Args:
        payload: the raw message.
        limits: bounds to enforce (default :class:`BusLimits`).
        now_s: the receiver's clock (same time base as the stamps); None skips the stamp-age checks.
        vehicle: expected vehicle name; None accepts any.

    Raises:
        BusMessageError: the first problem found (``reason``, ``field``, ``value``, ``expected``).
    """
    limits = limits or BusLimits()
    obj = parse_json(payload, limits)
    name, stamp, seq = _common(obj, SCHEMA_OBSTACLES, limits, now_s, vehicle)
    frame = get_field(obj, "frame")
    if frame not in FRAMES:
        raise BusMessageError("frame", "frame", frame, f"one of {FRAMES}")
    items = get_field(obj, "obstacles")
    if not isinstance(items, list):
        raise BusMessageError("field", "obstacles", type(items).__name__, "a JSON array")
    if len(items) > limits.max_obstacles:
        raise BusMessageError("too_many_obstacles", "obstacles", len(items), f"<= {limits.max_obstacles}")
    obstacles = []
    seen: set[str] = set()
    for i, item in enumerate(items):
        ob = _decode_obstacle(item, i, limits)
        if ob.id in seen:
            raise BusMessageError("duplicate_id", f"obstacles[{i}].id", ob.id, "ids unique within a snapshot")
        seen.add(ob.id)
        obstacles.append(ob)
    return ObstacleSnapshot(vehicle=name, stamp_s=stamp, seq=seq, obstacles=tuple(obstacles), frame=frame)


# ============================================================ state
@dataclass(frozen=True)
class StateMessage:
    """A vehicle's estimated state (ENU world, FLU body, quaternion w, x, y, z)."""

    vehicle: str
    stamp_s: float
    seq: int
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    quat_wxyz: np.ndarray
    omega_flu_radps: np.ndarray | None = None


def encode_state(msg: StateMessage) -> bytes:
    d: dict[str, Any] = {
        "schema": SCHEMA_STATE, "version": VERSION, "vehicle": msg.vehicle, "stamp_s": float(msg.stamp_s),
        "seq": int(msg.seq), "pos_enu_m": np.asarray(msg.pos_enu_m, float).tolist(),
        "vel_enu_mps": np.asarray(msg.vel_enu_mps, float).tolist(),
        "quat_wxyz": np.asarray(msg.quat_wxyz, float).tolist(),
    }
    if msg.omega_flu_radps is not None:
        d["omega_flu_radps"] = np.asarray(msg.omega_flu_radps, float).tolist()
    return _dumps(d)


def decode_state(payload: bytes | str, *, limits: BusLimits | None = None, now_s: float | None = None,
                 vehicle: str | None = None) -> StateMessage:
    """Parse and validate a state message (raises :class:`BusMessageError`)."""
    limits = limits or BusLimits()
    obj = parse_json(payload, limits)
    name, stamp, seq = _common(obj, SCHEMA_STATE, limits, now_s, vehicle)
    pos = get_array(obj, "pos_enu_m", (3,), max_abs=limits.max_abs_coord_m)
    vel = get_array(obj, "vel_enu_mps", (3,), max_abs=limits.max_speed_mps)
    q = get_array(obj, "quat_wxyz", (4,))
    if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
        raise BusMessageError("range", "quat_wxyz", q.tolist(), "a unit quaternion (|q| = 1 +- 1e-3)")
    om = get_array(obj, "omega_flu_radps", (3,), optional=True, max_abs=100.0)
    return StateMessage(name, stamp, seq, pos, vel, q / np.linalg.norm(q), om)


# ============================================================ plan
@dataclass(frozen=True)
class PlanMessage:
    """A vehicle's current plan: states ``(K, 9)`` = (p_enu, v_enu, roll, pitch, yaw) at ``t0_s + k dt_s``."""

    vehicle: str
    stamp_s: float
    seq: int
    t0_s: float
    dt_s: float
    states: np.ndarray
    status: str = ""
    min_alpha: float | None = None

    @property
    def pos_enu_m(self) -> np.ndarray:
        """Planned positions (K, 3)."""
        return self.states[:, 0:3]

    @property
    def t_s(self) -> np.ndarray:
        """Times (K,) of the planned states."""
        return self.t0_s + self.dt_s * np.arange(self.states.shape[0])

    @staticmethod
    def from_plan(vehicle: str, plan: Any, stamp_s: float, seq: int) -> PlanMessage:
        """From a :class:`flightstack.types.Plan` (uses ``t0_s``, ``dt_s``, ``states``, ``status``)."""
        status = getattr(plan.status, "name", str(plan.status))
        ma = float(plan.min_alpha)
        return PlanMessage(vehicle, float(stamp_s), int(seq), float(plan.t0_s), float(plan.dt_s),
                           np.asarray(plan.states, float), status, ma if math.isfinite(ma) else None)


def encode_plan(msg: PlanMessage) -> bytes:
    d: dict[str, Any] = {
        "schema": SCHEMA_PLAN, "version": VERSION, "vehicle": msg.vehicle, "stamp_s": float(msg.stamp_s),
        "seq": int(msg.seq), "t0_s": float(msg.t0_s), "dt_s": float(msg.dt_s),
        "states": np.asarray(msg.states, float).tolist(), "status": msg.status,
    }
    if msg.min_alpha is not None:
        d["min_alpha"] = float(msg.min_alpha)
    return _dumps(d)


def decode_plan(payload: bytes | str, *, limits: BusLimits | None = None, now_s: float | None = None,
                vehicle: str | None = None) -> PlanMessage:
    """Parse and validate a plan message (raises :class:`BusMessageError`)."""
    limits = limits or BusLimits()
    obj = parse_json(payload, limits)
    name, stamp, seq = _common(obj, SCHEMA_PLAN, limits, now_s, vehicle)
    t0 = get_float(obj, "t0_s")
    dt = get_float(obj, "dt_s", lo=0.0, lo_open=True, hi=10.0)
    raw = get_field(obj, "states")
    if isinstance(raw, list) and len(raw) > limits.max_plan_steps:
        raise BusMessageError("range", "states", f"{len(raw)} states", f"<= {limits.max_plan_steps}")
    states = get_array(obj, "states", (None, 9), max_abs=limits.max_abs_coord_m)
    status = get_text(obj, "status", limits, optional=True)
    ma = get_float(obj, "min_alpha", optional=True, lo=0.0)
    return PlanMessage(name, stamp, seq, t0, dt, states, status, ma)


# ============================================================ status
@dataclass(frozen=True)
class StatusMessage:
    """A vehicle's mode and health (free-form ``mode`` name, e.g. the onboard state machine's state)."""

    vehicle: str
    stamp_s: float
    seq: int
    mode: str
    armed: bool = False
    failsafe: str = ""
    text: str = ""


def encode_status(msg: StatusMessage) -> bytes:
    return _dumps({
        "schema": SCHEMA_STATUS, "version": VERSION, "vehicle": msg.vehicle, "stamp_s": float(msg.stamp_s),
        "seq": int(msg.seq), "mode": msg.mode, "armed": bool(msg.armed), "failsafe": msg.failsafe,
        "text": msg.text,
    })


def decode_status(payload: bytes | str, *, limits: BusLimits | None = None, now_s: float | None = None,
                  vehicle: str | None = None) -> StatusMessage:
    """Parse and validate a status message (raises :class:`BusMessageError`)."""
    limits = limits or BusLimits()
    obj = parse_json(payload, limits)
    name, stamp, seq = _common(obj, SCHEMA_STATUS, limits, now_s, vehicle)
    mode = get_text(obj, "mode", limits)
    armed = get_bool(obj, "armed", optional=True)
    failsafe = get_text(obj, "failsafe", limits, optional=True)
    text = get_text(obj, "text", limits, optional=True)
    return StatusMessage(name, stamp, seq, mode, armed, failsafe, text)


DECODERS = {"obstacles": decode_obstacles, "state": decode_state, "plan": decode_plan, "status": decode_status}

"""ENU/FLU (inside the project) <-> NED/FRD (MAVLink) conversions. The only place NED/FRD appear.

- World: ENU ``(x east, y north, z up)`` <-> NED ``(x north, y east, z down)``:
  ``(x_n, y_e, z_d) = (y_enu, x_enu, -z_enu)``; the map is its own inverse.
- Body: FLU ``(forward, left, up)`` <-> FRD ``(forward, right, down)``: a 180 deg turn about x,
  ``(x, -y, -z)``; also its own inverse.
- Attitude quaternions ``(w, x, y, z)`` of body -> world: ``q_ned_frd = q_ned_enu * q_enu_flu * q_flu_frd``.
- Yaw (heading about the vertical): ``yaw_ned = pi/2 - yaw_enu`` (and back), wrapped to ``(-pi, pi]``.

Every function accepts a single vector/quaternion or a batch with leading dims ``(..., 3)`` / ``(..., 4)``
(numpy; float64 out) and returns the same shape.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from flightstack.rotations import (  # noqa: F401  (re-exported: the frame conversions' users)
    euler_zyx_from_quat,
    quat_from_euler_zyx,
    quat_multiply,
    quat_to_rotation_matrix,
    wrap_pi,
    yaw_from_quat,
)

# Rotation taking ENU coordinates to NED coordinates (a 180 deg turn about (1, 1, 0)/sqrt(2)).
R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Rotation taking FRD body coordinates to FLU (and back): 180 deg about x.
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])

_S = math.sqrt(0.5)
Q_NED_ENU = np.array([0.0, _S, _S, 0.0])  # (w, x, y, z)
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def _as3(v: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{name}: expected shape (..., 3), got {a.shape}")
    return a


def _as4(q: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(q, dtype=float)
    if a.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected shape (..., 4) quaternion (w, x, y, z), got {a.shape}")
    return a


def enu_to_ned(v_enu: ArrayLike) -> np.ndarray:
    """World vector (position, velocity, acceleration) ENU -> NED, ``(..., 3)``."""
    v = _as3(v_enu, "v_enu")
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v_ned: ArrayLike) -> np.ndarray:
    """World vector NED -> ENU, ``(..., 3)``."""
    v = _as3(v_ned, "v_ned")
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def flu_to_frd(v_flu: ArrayLike) -> np.ndarray:
    """Body vector (rates, forces) FLU -> FRD, ``(..., 3)``."""
    v = _as3(v_flu, "v_flu")
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def frd_to_flu(v_frd: ArrayLike) -> np.ndarray:
    """Body vector FRD -> FLU, ``(..., 3)``."""
    v = _as3(v_frd, "v_frd")
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def _canonical(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with w >= 0 (q and -q are the same rotation)."""
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / n
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_enu_flu_to_ned_frd(q_enu_flu_wxyz: ArrayLike) -> np.ndarray:
    """Attitude body FLU -> world ENU as (w, x, y, z) -> body FRD -> world NED (MAVLink), w >= 0."""
    q = _as4(q_enu_flu_wxyz, "q_enu_flu_wxyz")
    return _canonical(quat_multiply(quat_multiply(Q_NED_ENU, q), Q_FLU_FRD))


def quat_ned_frd_to_enu_flu(q_ned_frd_wxyz: ArrayLike) -> np.ndarray:
    """Attitude body FRD -> world NED (MAVLink) as (w, x, y, z) -> body FLU -> world ENU, w >= 0."""
    q = _as4(q_ned_frd_wxyz, "q_ned_frd_wxyz")
    # Q_NED_ENU and Q_FLU_FRD are their own inverses up to sign (180 deg turns)
    return _canonical(quat_multiply(quat_multiply(Q_NED_ENU, q), Q_FLU_FRD))


def yaw_enu_to_ned(yaw_enu_rad: ArrayLike) -> np.ndarray | float:
    """Heading: ENU (from east, counter-clockwise) -> NED (from north, clockwise). NaN stays NaN."""
    return wrap_pi(np.pi / 2.0 - np.asarray(yaw_enu_rad, dtype=float))


def yaw_ned_to_enu(yaw_ned_rad: ArrayLike) -> np.ndarray | float:
    """Heading: NED -> ENU. NaN stays NaN."""
    return wrap_pi(np.pi / 2.0 - np.asarray(yaw_ned_rad, dtype=float))


def yaw_rate_enu_to_ned(rate_enu_radps: ArrayLike) -> np.ndarray | float:
    """Yaw rate about the vertical: ENU (about up) -> NED (about down): sign flip."""
    r = -np.asarray(rate_enu_radps, dtype=float)
    return float(r) if r.ndim == 0 else r


yaw_rate_ned_to_enu = yaw_rate_enu_to_ned

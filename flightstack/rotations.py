"""Attitude conversions, one implementation each, vectorised over leading dims (numpy, float64 out).

Quaternions are ``(w, x, y, z)`` of the body -> world rotation (Hamilton convention). Euler angles are ZYX
(yaw, then pitch, then roll) as ``(roll, pitch, yaw)``. Frame-agnostic: ENU/FLU in gives ENU/FLU out; the
ENU <-> NED mapping lives in :mod:`flightstack.link.frames`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "as_quat",
    "quat_multiply",
    "quat_to_rotation_matrix",
    "euler_zyx_from_quat",
    "yaw_from_quat",
    "quat_from_euler_zyx",
    "quat_from_yaw",
    "wrap_pi",
]


def as_quat(q: ArrayLike, name: str = "q_wxyz") -> np.ndarray:
    """``q`` as a float array ``(..., 4)``; ``ValueError`` naming ``name`` otherwise."""
    a = np.asarray(q, dtype=float)
    if a.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected shape (..., 4) quaternion (w, x, y, z), got {a.shape}")
    return a


def quat_multiply(p: ArrayLike, q: ArrayLike) -> np.ndarray:
    """Hamilton product ``p * q``, broadcast over ``(..., 4)``."""
    p = as_quat(p, "p")
    q = as_quat(q, "q")
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_to_rotation_matrix(q_wxyz: ArrayLike) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` (body -> world) of quaternions ``(..., 4)``; normalised first."""
    q = as_quat(q_wxyz)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def euler_zyx_from_quat(q_wxyz: ArrayLike) -> np.ndarray:
    """``(roll, pitch, yaw)`` ZYX Euler angles ``(..., 3)`` of quaternions ``(..., 4)``; normalised first."""
    q = as_quat(q_wxyz)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def yaw_from_quat(q_wxyz: ArrayLike) -> np.ndarray | float:
    """Heading (ZYX yaw about the world vertical) of quaternions ``(..., 4)``: a float for one quaternion.
    Works in either convention: ENU/FLU gives yaw_enu, NED/FRD gives yaw_ned."""
    q = as_quat(q_wxyz)
    w, x, y, z = np.moveaxis(q, -1, 0)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return float(yaw) if np.ndim(yaw) == 0 else yaw


def quat_from_euler_zyx(roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike) -> np.ndarray:
    """Quaternions ``(..., 4)`` from ZYX Euler angles (broadcast; scalars give ``(4,)``)."""
    r, p, y = (np.asarray(a, dtype=float) / 2.0 for a in (roll_rad, pitch_rad, yaw_rad))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def quat_from_yaw(yaw_rad: ArrayLike) -> np.ndarray:
    """Level attitude with heading ``yaw_rad``: quaternions ``(..., 4)``."""
    h = np.asarray(yaw_rad, dtype=float) / 2.0
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, z, np.sin(h)], axis=-1)


def wrap_pi(angle_rad: ArrayLike) -> np.ndarray | float:
    """Wrap to ``(-pi, pi]``; a float for a scalar."""
    a = np.asarray(angle_rad, dtype=float)
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return float(w) if w.ndim == 0 else w

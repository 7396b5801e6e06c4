"""Robot body models (unions of convex parts) and stacking of polytopes into padded arrays."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from flightstack.geometry.polytope import GeometryError, Polytope

log = logging.getLogger(__name__)

__all__ = ["ROTOR_NAMES", "quadrotor_body", "rotor_positions", "stack_polytopes"]

#: Rotor order used by :func:`quadrotor_body` (FLU body frame, X configuration).
ROTOR_NAMES = ("rotor_front_left", "rotor_front_right", "rotor_rear_left", "rotor_rear_right")
_ROTOR_ANGLES_RAD = np.deg2rad([45.0, -45.0, 135.0, -135.0])


def _positive(value: float, field: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise GeometryError(f"{field}: expected a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise GeometryError(f"{field}: expected a finite number > 0, got {v!r}")
    return v


def rotor_positions(arm_length_m: float = 0.18, rotor_z_m: float = 0.0) -> np.ndarray:
    """Rotor centres (4, 3) in FLU body coordinates, order :data:`ROTOR_NAMES` (X at +-45 / +-135 deg)."""
    arm = _positive(arm_length_m, "arm_length_m")
    z = float(rotor_z_m)
    if not np.isfinite(z):
        raise GeometryError(f"rotor_z_m: expected a finite number, got {rotor_z_m!r}")
    return np.stack([arm * np.cos(_ROTOR_ANGLES_RAD), arm * np.sin(_ROTOR_ANGLES_RAD), np.full(4, z)], axis=1)


def quadrotor_body(
    arm_length_m: float = 0.18,
    body_half_extents_m: Sequence[float] = (0.08, 0.06, 0.04),
    guard_radius_m: float = 0.07,
    guard_half_height_m: float = 0.02,
    rotor_z_m: float = 0.02,
    guard_shape: str = "octagon",
) -> list[Polytope]:
    """Quadrotor as 5 convex parts in the FLU body frame (origin = centre of mass).

    Parts: ``body`` (central box) then four rotor guards in :data:`ROTOR_NAMES` order, X configuration
    (rotors at +-45 deg / +-135 deg from the forward axis, ``arm_length_m`` from the origin). A guard
    is an octagonal prism circumscribing a disc of ``guard_radius_m`` (``guard_shape="octagon"``) or
    a square box of half-width ``guard_radius_m`` aligned with its arm (``"box"``), ``2 *
    guard_half_height_m`` thick, centred ``rotor_z_m`` above the origin. Default: about 0.5 m tip to
    tip (2 * (0.18 + 0.07) = 0.50 m across the guard discs). Each part's scale centre is its own
    centre and is validated strictly inside (:meth:`Polytope.as_robot_part`).
    """
    h_body = np.array(body_half_extents_m, dtype=np.float64)
    if h_body.shape != (3,):
        raise GeometryError(f"body_half_extents_m: expected 3 numbers, got shape {h_body.shape}")
    for k, v in enumerate(h_body):
        _positive(v, f"body_half_extents_m[{k}]")
    r = _positive(guard_radius_m, "guard_radius_m")
    hh = _positive(guard_half_height_m, "guard_half_height_m")
    centres = rotor_positions(arm_length_m, rotor_z_m)
    parts = [Polytope.box(h_body, (0.0, 0.0, 0.0), name="body")]
    if guard_shape == "octagon":
        # Octagon with flat sides facing +-x, +-y and the diagonals; apothem r (contains the disc).
        ang = np.pi / 8 + np.arange(8) * np.pi / 4
        R_v = r / np.cos(np.pi / 8)
        octagon = np.stack([R_v * np.cos(ang), R_v * np.sin(ang)], axis=1)
        for name, c in zip(ROTOR_NAMES, centres, strict=True):
            parts.append(Polytope.prism(octagon + c[:2], c[2] - hh, c[2] + hh, center=c, name=name))
    elif guard_shape == "box":
        for name, c, a in zip(ROTOR_NAMES, centres, _ROTOR_ANGLES_RAD, strict=True):
            ca, sa = np.cos(a), np.sin(a)
            Rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
            parts.append(Polytope.box((r, r, hh), c, Rz, name=name))
    else:
        raise GeometryError(f"guard_shape: expected 'octagon' or 'box', got {guard_shape!r}")
    return [p.as_robot_part() for p in parts]


def stack_polytopes(
    polys: Sequence[Polytope], n_faces: int | None = None, relative: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack polytopes into padded float64 arrays.

    Returns ``A (P, F, 3)``, ``b (P, F)``, ``center (P, 3)`` with ``F = n_faces`` or the largest face
    count; shorter polytopes are padded by repeating their last face (the feasible set is unchanged).
    ``b`` is the absolute offset (``A x <= b``), or ``b_rel = b - A @ center`` if ``relative``.
    """
    polys = list(polys)
    if not polys:
        raise GeometryError("polys: expected at least one Polytope, got an empty sequence")
    for i, q in enumerate(polys):
        if not isinstance(q, Polytope):
            raise GeometryError(f"polys[{i}]: expected a Polytope, got {type(q).__name__}")
    f_max = max(q.n_faces for q in polys)
    if n_faces is None:
        F = f_max
    else:
        F = int(n_faces)
        if f_max > F:
            raise GeometryError(f"n_faces: {F} is smaller than the largest face count {f_max}")
    P = len(polys)
    A = np.empty((P, F, 3))
    b = np.empty((P, F))
    center = np.empty((P, 3))
    for i, q in enumerate(polys):
        m = q.n_faces
        bq = q.b_rel if relative else q.b
        A[i, :m] = q.A
        b[i, :m] = bq
        A[i, m:] = q.A[-1]
        b[i, m:] = bq[-1]
        center[i] = q.center
    return A, b, center

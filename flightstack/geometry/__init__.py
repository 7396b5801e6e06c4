"""Convex polytopes (H-rep), shape constructors and the quadrotor body."""

from flightstack.geometry.polytope import GeometryError, Polytope, as_rotation
from flightstack.geometry.robot import ROTOR_NAMES, quadrotor_body, rotor_positions, stack_polytopes

__all__ = [
    "GeometryError",
    "Polytope",
    "ROTOR_NAMES",
    "as_rotation",
    "quadrotor_body",
    "rotor_positions",
    "stack_polytopes",
]

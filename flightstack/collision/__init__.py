"""Scale-based collision test (exact alpha*, batched flight checks) and dual-QP data builders.

``dual_qp`` (torch) is a submodule: ``from flightstack.collision import dual_qp``.
"""

from flightstack.collision.scale import (
    Collision,
    ScaleLPError,
    first_collision,
    min_scale,
    min_scale_batch,
    min_scale_dual,
    min_scale_lower_bound,
)

__all__ = [
    "Collision",
    "ScaleLPError",
    "first_collision",
    "min_scale",
    "min_scale_batch",
    "min_scale_dual",
    "min_scale_lower_bound",
]

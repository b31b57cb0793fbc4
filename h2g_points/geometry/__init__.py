"""h2g_points.geometry: the Lorentz model of hyperbolic space (:mod:`h2g_points.geometry.lorentz`) and
rotations of 3D space from quaternions (:mod:`h2g_points.geometry.rotation`)."""

from h2g_points.geometry import lorentz
from h2g_points.geometry.lorentz import (
    distance,
    distance0,
    einstein_midpoint,
    exp0,
    exterior_angle,
    from_klein,
    inner,
    lca_depth,
    log0,
    origin,
    pairwise_exterior_angle,
    pairwise_lca_depth,
    project,
    segment_einstein_midpoint,
    to_klein,
)
from h2g_points.geometry.rotation import quat_to_rotmat

__all__ = [
    "lorentz",
    "distance",
    "distance0",
    "einstein_midpoint",
    "exp0",
    "exterior_angle",
    "from_klein",
    "inner",
    "lca_depth",
    "log0",
    "origin",
    "pairwise_exterior_angle",
    "pairwise_lca_depth",
    "project",
    "quat_to_rotmat",
    "segment_einstein_midpoint",
    "to_klein",
]

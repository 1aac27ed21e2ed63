"""Particle operations for the learned models: fixed-radius neighbour search and the
continuous convolution. Plain torch: the same code runs on CPU and CUDA."""

from liphys.ops.cconv import (
    ContinuousConv,
    PairGeometry,
    ball_to_cube_radial,
    ball_to_cube_volume_preserving,
    window_poly6,
)
from liphys.ops.neighbors import Neighbors, radius_search, radius_search_brute_force

__all__ = [
    "ContinuousConv",
    "Neighbors",
    "PairGeometry",
    "ball_to_cube_radial",
    "ball_to_cube_volume_preserving",
    "radius_search",
    "radius_search_brute_force",
    "window_poly6",
]

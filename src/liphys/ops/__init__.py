"""Particle operations for the learned models: fixed-radius neighbour search, the
nearest-k ball query of PhysNeRF, and the continuous convolution. Plain torch: the same
code runs on CPU and CUDA (fused C++ kernels on the CPU where built)."""

from liphys.ops.cconv import (
    ContinuousConv,
    FusedGeometry,
    PairGeometry,
    ball_to_cube_radial,
    ball_to_cube_volume_preserving,
    window_poly6,
)
from liphys.ops.neighbors import (
    Neighbors,
    ball_query,
    radius_search,
    radius_search_brute_force,
    refine,
)

__all__ = [
    "ContinuousConv",
    "Neighbors",
    "FusedGeometry",
    "PairGeometry",
    "ball_query",
    "ball_to_cube_radial",
    "ball_to_cube_volume_preserving",
    "radius_search",
    "radius_search_brute_force",
    "refine",
    "window_poly6",
]

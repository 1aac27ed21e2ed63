"""Pinhole cameras in the NeRF convention, and the rays through their pixels.

A camera is a camera-to-world matrix ``c2w [4, 4]`` in OpenGL axes (the camera looks
down its -z axis, +y is up in the image, +x is right) plus intrinsics ``fl_x, fl_y,
cx, cy, w, h`` in pixels. Pixel ``(u, v)`` counts from the image's top-left corner;
its centre is at ``(u + 0.5, v + 0.5)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from liphys.errors import ConfigError

if TYPE_CHECKING:  # torch is imported where rays are made: a render worker needs none
    import torch


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels."""

    fl_x: float
    fl_y: float
    cx: float
    cy: float
    w: int
    h: int

    @classmethod
    def from_fov(cls, fov_x_deg: float, w: int, h: int) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view."""
        if not 0 < fov_x_deg < 180:
            raise ConfigError(f"the field of view must be in (0, 180) degrees, got {fov_x_deg}")
        fl = 0.5 * w / math.tan(0.5 * math.radians(fov_x_deg))
        return cls(fl, fl, 0.5 * w, 0.5 * h, int(w), int(h))

    @property
    def camera_angle_x(self) -> float:
        return 2.0 * math.atan(0.5 * self.w / self.fl_x)

    @property
    def fov_x_deg(self) -> float:
        return math.degrees(self.camera_angle_x)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world ``[4, 4]`` (OpenGL axes) of a camera at ``eye`` facing ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    back = eye - target
    n = np.linalg.norm(back)
    if n == 0:
        raise ConfigError("a camera cannot look at its own position")
    back /= n
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:  # looking straight down or up: pick another up
        right = np.cross(np.array([0.0, 0.0, -1.0]), back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, back, eye
    return m


def hemisphere_rig(
    n_views: int,
    target,
    distance: float,
    seed: int = 0,
    min_elevation_deg: float = 10.0,
    max_elevation_deg: float = 70.0,
) -> list[np.ndarray]:
    """``n_views`` camera-to-world matrices spread evenly, at random, over a band of
    the upper hemisphere (+y up) around ``target``, all looking at it.

    Directions follow a Fibonacci spiral over equal-area slices of the band, with a
    random rotation about the vertical axis and a random jitter inside each slice, so
    the views cover the hemisphere evenly while a seed picks which ones.
    """
    if n_views < 1:
        raise ConfigError(f"need at least one view, got {n_views}")
    rng = np.random.default_rng(seed)
    s_lo = math.sin(math.radians(min_elevation_deg))
    s_hi = math.sin(math.radians(max_elevation_deg))
    golden = math.pi * (3.0 - math.sqrt(5.0))
    phase = rng.uniform(0, 2 * math.pi)
    out = []
    for i in range(n_views):
        # Uniform in sin(elevation) is uniform in area on the sphere.
        s = s_lo + (s_hi - s_lo) * (i + rng.uniform(0.2, 0.8)) / n_views
        az = phase + golden * i + rng.uniform(-0.15, 0.15)
        c = math.sqrt(max(0.0, 1.0 - s * s))
        eye = np.asarray(target, dtype=np.float64) + distance * np.array(
            [c * math.cos(az), s, c * math.sin(az)]
        )
        out.append(look_at(eye, target))
    return out


def check_rigid(c2w: np.ndarray, tol: float = 1e-3) -> str | None:
    """Why ``c2w`` is not a rigid camera-to-world transform, or ``None`` when it is."""
    m = np.asarray(c2w, dtype=np.float64)
    if m.shape not in ((4, 4), (3, 4)):
        return f"has shape {list(m.shape)}, expected 4x4 or 3x4"
    if not np.all(np.isfinite(m)):
        return "has non-finite entries"
    if np.abs(m).max() > 1e9:
        return f"has an entry of {np.abs(m).max():.3g}, far beyond any camera"
    if m.shape == (4, 4) and not np.allclose(m[3], [0, 0, 0, 1], atol=tol):
        return f"has last row {m[3].tolist()}, expected [0, 0, 0, 1]"
    r = m[:3, :3]
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > tol:
        return f"has a rotation part that is not orthonormal (|R^T R - I| = {err:.3g})"
    if np.linalg.det(r) < 0:
        return "has a reflection (determinant -1), not a rotation"
    return None


def camera_rays(
    c2w: torch.Tensor, intr: Intrinsics, pixels: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space ray origins and unit directions ``[R, 3]`` through pixel centres.

    ``pixels [R, 2]`` are integer ``(u, v)``; ``None`` means every pixel, row by row.
    """
    import torch

    c2w = torch.as_tensor(c2w, dtype=torch.float32)
    if pixels is None:
        v, u = torch.meshgrid(
            torch.arange(intr.h, device=c2w.device),
            torch.arange(intr.w, device=c2w.device),
            indexing="ij",
        )
        pixels = torch.stack([u.reshape(-1), v.reshape(-1)], -1)
    uv = pixels.to(c2w.dtype) + 0.5
    d_cam = torch.stack(
        [
            (uv[:, 0] - intr.cx) / intr.fl_x,
            -(uv[:, 1] - intr.cy) / intr.fl_y,
            -torch.ones_like(uv[:, 0]),
        ],
        -1,
    )
    d = d_cam @ c2w[:3, :3].T
    d = d / d.norm(dim=-1, keepdim=True)
    o = c2w[:3, 3].expand_as(d)
    return o.contiguous(), d


def project(points: np.ndarray, c2w: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``[N, 2]`` (continuous, (u, v) from the top-left corner) of world
    points, and a mask of the points in front of the camera."""
    m = np.asarray(c2w, dtype=np.float64)
    p = (np.asarray(points, dtype=np.float64) - m[:3, 3]) @ m[:3, :3]  # world -> camera
    z = -p[:, 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    u = intr.cx + intr.fl_x * p[:, 0] / zs
    v = intr.cy - intr.fl_y * p[:, 1] / zs
    return np.stack([u, v], -1), front


def ray_box(
    o: torch.Tensor, d: torch.Tensor, lo, hi, near: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entry and exit distances of rays through the box ``[lo, hi]`` and a hit mask."""
    import torch

    lo = torch.as_tensor(lo, dtype=o.dtype, device=o.device)
    hi = torch.as_tensor(hi, dtype=o.dtype, device=o.device)
    inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    t_near = torch.minimum(t0, t1).amax(-1).clamp(min=near)
    t_far = torch.maximum(t0, t1).amin(-1)
    hit = t_far > t_near
    return t_near, torch.where(hit, t_far, t_near), hit

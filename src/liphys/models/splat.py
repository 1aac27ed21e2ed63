"""Silhouettes of particles by Gaussian splatting (issue 25): a loss that sees every
pixel of every view, where the photometric loss sees a few rays.

Each particle is an isotropic Gaussian of standard deviation ``scale`` × its radius,
projected with a pinhole camera (the NeRF convention of ``liphys.cameras``: the camera
looks down its -z axis) to a screen Gaussian of ``fl × σ / z`` pixels at its centre's
depth. A particle covers pixel p with opacity a_i(p) = ``opacity`` × exp(-|p - u_i|² /
(2 s_i²)), and the silhouette is their union, 1 - Π_i (1 - a_i(p)): independent of the
particles' order, so no sorting, and differentiable in every position. Inside a body of
fluid the union saturates at 1; at its edge it falls over about a particle radius, as a
rendered image's alpha does.
"""

from __future__ import annotations

import torch

from liphys.cameras import Intrinsics
from liphys.errors import ConfigError

CHUNK = 256
"""Particles splatted at a time (bounds the memory of a ``[chunk, H, W]`` block)."""


def splat_silhouette(
    points: torch.Tensor,
    c2w: torch.Tensor,
    intr: Intrinsics,
    radius: float,
    opacity: float = 0.5,
    scale: float = 1.0,
) -> torch.Tensor:
    """The silhouette ``[H, W]`` in [0, 1] of particles ``points [N, 3]`` seen by the
    camera ``c2w [4, 4]`` (camera to world) with intrinsics ``intr``; pixel (x, y) is
    sampled at its centre (x + 0.5, y + 0.5). Particles behind the camera add nothing."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ConfigError(f"points must have shape [N, 3], got {tuple(points.shape)}")
    if not 0 < opacity < 1:
        raise ConfigError(f"a particle's opacity must be in (0, 1), got {opacity}")
    m = c2w.to(points)
    p = (points - m[:3, 3]) @ m[:3, :3]  # world -> camera
    z = -p[:, 2]
    front = z > 1e-6
    zs = torch.where(front, z, torch.ones_like(z))
    u = intr.cx + intr.fl_x * p[:, 0] / zs
    v = intr.cy - intr.fl_y * p[:, 1] / zs
    inv2s2 = 0.5 * (zs / (intr.fl_x * scale * radius)) ** 2  # 1 / (2 s^2), s in pixels
    amp = opacity * front.to(points.dtype)
    xs = torch.arange(intr.w, dtype=points.dtype, device=points.device) + 0.5
    ys = torch.arange(intr.h, dtype=points.dtype, device=points.device) + 0.5
    log_t = torch.zeros(intr.h, intr.w, dtype=points.dtype, device=points.device)
    for a in range(0, points.shape[0], CHUNK):
        sl = slice(a, a + CHUNK)
        gx = torch.exp(-((xs[None, :] - u[sl, None]) ** 2) * inv2s2[sl, None])  # [n, W]
        gy = torch.exp(-((ys[None, :] - v[sl, None]) ** 2) * inv2s2[sl, None])  # [n, H]
        cover = amp[sl, None, None] * gy[:, :, None] * gx[:, None, :]  # [n, H, W]
        log_t = log_t + torch.log1p(-cover).sum(0)
    return 1.0 - torch.exp(log_t)


def silhouettes(
    points: torch.Tensor, cameras: list, intr: Intrinsics, radius: float, **kw
) -> torch.Tensor:
    """``[V, H, W]``: the silhouette in each camera of ``cameras`` (c2w matrices)."""
    return torch.stack(
        [splat_silhouette(points, torch.as_tensor(c), intr, radius, **kw) for c in cameras]
    )

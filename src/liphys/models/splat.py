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

import math

import torch

from liphys.cameras import Intrinsics
from liphys.errors import ConfigError

CHUNK = 256
"""Particles splatted at a time (bounds the memory of a ``[chunk, H, W]`` block)."""
TRUNCATE = 4.0
"""A particle's Gaussian is cut off this many standard deviations from its centre
(opacity × exp(-8) ≈ 1.7e-4 there), so each covers a small window of pixels."""


def splat_silhouette(
    points: torch.Tensor,
    c2w: torch.Tensor,
    intr: Intrinsics,
    radius: float,
    opacity: float = 0.5,
    scale: float = 1.0,
    truncate: float | None = None,
) -> torch.Tensor:
    """The silhouette ``[H, W]`` in [0, 1] of particles ``points [N, 3]`` seen by the
    camera ``c2w [4, 4]`` (camera to world) with intrinsics ``intr``; pixel (x, y) is
    sampled at its centre (x + 0.5, y + 0.5). Particles behind the camera add nothing.
    ``truncate``: each Gaussian covers only the pixels within that many of its standard
    deviations (a window around it, scattered into the image: memory and time grow with
    the particles, not with particles × pixels); None: every pixel, exactly."""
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
    if truncate is not None:
        return _windowed(u, v, inv2s2, amp, intr, truncate)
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


def _windowed(u, v, inv2s2, amp, intr: Intrinsics, truncate: float) -> torch.Tensor:
    """``splat_silhouette`` with each Gaussian cut off at ``truncate`` standard deviations."""
    sigma = torch.sqrt(0.5 / inv2s2.detach())
    on = (
        (amp.detach() > 0)
        & (u.detach() + truncate * sigma > 0)
        & (v.detach() + truncate * sigma > 0)
    )
    on &= (u.detach() - truncate * sigma < intr.w) & (v.detach() - truncate * sigma < intr.h)
    if not bool(on.any()):
        return torch.zeros(intr.h, intr.w, dtype=u.dtype, device=u.device)
    u, v, inv2s2, amp, sigma = u[on], v[on], inv2s2[on], amp[on], sigma[on]
    k = int(math.ceil(truncate * float(sigma.max()))) + 1
    off = torch.arange(-k, k + 1, device=u.device)
    px = torch.floor(u.detach()).long()[:, None] + off[None, :]  # [n, 2k+1]
    py = torch.floor(v.detach()).long()[:, None] + off[None, :]
    gx = torch.exp(-((px + 0.5 - u[:, None]) ** 2) * inv2s2[:, None])
    gy = torch.exp(-((py + 0.5 - v[:, None]) ** 2) * inv2s2[:, None])
    cover = amp[:, None, None] * gy[:, :, None] * gx[:, None, :]  # [n, 2k+1, 2k+1]
    cut = (truncate * sigma[:, None, None]) ** 2
    d2 = (px + 0.5 - u[:, None].detach())[:, None, :] ** 2 + (py + 0.5 - v[:, None].detach())[
        :, :, None
    ] ** 2
    inside = (d2 <= cut) & (px[:, None, :] >= 0) & (px[:, None, :] < intr.w)
    inside &= (py[:, :, None] >= 0) & (py[:, :, None] < intr.h)
    flat = (py[:, :, None] * intr.w + px[:, None, :])[inside]
    log_t = torch.zeros(intr.h * intr.w, dtype=u.dtype, device=u.device)
    log_t = log_t.index_add(0, flat, torch.log1p(-cover[inside]))
    return 1.0 - torch.exp(log_t).reshape(intr.h, intr.w)


def silhouettes(
    points: torch.Tensor, cameras: list, intr: Intrinsics, radius: float, **kw
) -> torch.Tensor:
    """``[V, H, W]``: the silhouette in each camera of ``cameras`` (c2w matrices)."""
    return torch.stack(
        [splat_silhouette(points, torch.as_tensor(c), intr, radius, **kw) for c in cameras]
    )

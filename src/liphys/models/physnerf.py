"""PhysNeRF: NeuroFluid's particle-driven neural renderer, as modified in the paper.

For every sample point ``x`` on a camera ray, a ball query finds its nearest fluid
particles (at most ``n_neighbours`` within ``r_s = radius_scale * r``). They are
summarised with the weights ``w_i = max(1 - (|p_i - x| / r_s)^3, 0)`` into

* the fictitious particle centre ``p_c`` (the weighted mean of the neighbours; the
  paper writes the weighted sum over K, which we normalise by the weights' sum so that
  ``p_c`` lies among its particles),
* the soft particle density ``sigma_p = sum_i w_i``,
* the radial deformation ``v_D``, the mean absolute deviation of the distances,
* and the view-dependent ``d_c = (p_c - o) / |p_c - o|``.

An MLP maps ``Gamma(e_p)``, ``Gamma(e_d)`` and ``Gamma(d)`` (10, 4 and 4 frequencies)
to density and colour; the sample position itself is **not** an input, so everything
the network sees comes from the particles. A point with no particle in reach has zero
density. Coarse (``n_coarse`` stratified) and fine (``n_fine`` importance) samples are
composited over a known background. Colours and opacities are differentiable with
respect to the particle positions (the choice of neighbours is not).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from liphys.errors import ConfigError
from liphys.ops.neighbors import BALL_QUERY_BACKENDS as QUERY_BACKENDS
from liphys.ops.neighbors import ball_query  # noqa: F401 - part of this module's API


@dataclass(frozen=True)
class PhysNeRFConfig:
    particle_radius: float
    width: int = 256
    depth: int = 8
    n_coarse: int = 64
    n_fine: int = 128
    n_neighbours: int = 20
    radius_scale: float = 3.0
    coarse_scale: float = 1.3
    freq_p: int = 10
    freq_d: int = 4
    centre: tuple[float, float, float] = (0.0, 2.0, 0.0)
    """Centre and half-extent mapping world positions to about [-1, 1] before the
    positional encoding (default: the 2 x 4 x 2 m box)."""
    half_extent: float = 2.0
    query: str = "fused"
    """Ball query: ``fused`` (liphys's cell-list kernel) or ``plain`` (brute-force
    distances and top-k in torch: the baseline); see ``ball_query``."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PhysNeRFConfig:
        """The inverse of ``to_dict`` (JSON turns the centre into a list)."""
        return cls(**{**d, "centre": tuple(d["centre"])})


def positional_encoding(x: torch.Tensor, n_freq: int) -> torch.Tensor:
    """``[x, sin(2^k pi x), cos(2^k pi x)]`` for k < n_freq, along the last axis."""
    freqs = (2.0 ** torch.arange(n_freq, device=x.device, dtype=x.dtype)) * torch.pi
    xf = x[..., None, :] * freqs[:, None]
    return torch.cat([x, xf.sin().flatten(-2), xf.cos().flatten(-2)], -1)


def particle_encoding(
    x: torch.Tensor,
    origins: torch.Tensor,
    particles: torch.Tensor,
    index: torch.Tensor,
    mask: torch.Tensor,
    radius: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``p_c [Q, 3]``, ``sigma_p [Q]``, ``v_D [Q]`` and ``d_c [Q, 3]`` of points ``x``.

    ``origins [Q, 3]`` are the points' ray origins. Differentiable in ``particles``.
    """
    m = mask.to(x.dtype)
    nb = particles[index]  # [Q, k, 3]
    dist = ((nb - x[:, None, :]).square().sum(-1) + 1e-12).sqrt()
    w = torch.clamp(1.0 - (dist / radius) ** 3, min=0.0) * m
    sigma_p = w.sum(1)
    pc = (w[..., None] * nb).sum(1) / sigma_p.clamp(min=1e-8)[:, None]
    pc = torch.where(sigma_p[:, None] > 0, pc, x)
    count = m.sum(1).clamp(min=1.0)
    mean_d = (dist * m).sum(1) / count
    v_d = ((dist - mean_d[:, None]).abs() * m).sum(1) / count
    to_c = pc - origins
    d_c = to_c / (to_c.norm(dim=-1, keepdim=True) + 1e-9)
    return pc, sigma_p, v_d, d_c


class RadianceMLP(nn.Module):
    """NeRF's MLP on particle encodings: density from ``Gamma(e_p)``; colour also from
    ``Gamma(e_d)`` and ``Gamma(d)``."""

    def __init__(self, width: int, depth: int, freq_p: int, freq_d: int):
        super().__init__()
        in_p = 5 * (1 + 2 * freq_p)
        in_d = 3 * (1 + 2 * freq_d)
        self.skip = depth // 2 if depth >= 4 else -1
        self.trunk = nn.ModuleList(
            nn.Linear((in_p if i == 0 else width) + (in_p if i == self.skip else 0), width)
            for i in range(depth)
        )
        self.sigma = nn.Linear(width, 1)
        self.feature = nn.Linear(width, width)
        self.colour = nn.Sequential(
            nn.Linear(width + 2 * in_d, width // 2), nn.ReLU(), nn.Linear(width // 2, 3)
        )

    def forward(self, gp: torch.Tensor, gdc: torch.Tensor, gd: torch.Tensor):
        h = gp
        for i, layer in enumerate(self.trunk):
            if i == self.skip:
                h = torch.cat([h, gp], -1)
            h = F.relu(layer(h))
        sigma = self.sigma(h).squeeze(-1)
        rgb = torch.sigmoid(self.colour(torch.cat([self.feature(h), gdc, gd], -1)))
        return sigma, rgb


def sample_pdf(bins: torch.Tensor, weights: torch.Tensor, n: int, det: bool) -> torch.Tensor:
    """``n`` distances per ray from the piecewise-constant pdf ``weights [R, B]`` on
    ``bins [R, B + 1]``."""
    w = weights + 1e-5
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    if det:
        u = torch.linspace(0.0, 1.0, n, device=bins.device, dtype=bins.dtype).expand(len(bins), n)
    else:
        u = torch.rand(len(bins), n, device=bins.device, dtype=bins.dtype)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(1, idx - 1), cdf.gather(1, idx)
    b0, b1 = bins.gather(1, idx - 1), bins.gather(1, idx)
    frac = (u - c0) / torch.where(c1 - c0 < 1e-5, torch.ones_like(c1), c1 - c0)
    return b0 + frac * (b1 - b0)


def composite(sigma, rgb, t, t_far, background):
    """Volume rendering of samples at sorted distances ``t [R, S]`` over a background.

    Returns the colour ``[R, 3]``, the opacity ``[R]`` and the sample weights ``[R, S]``.
    """
    delta = torch.cat([t[:, 1:] - t[:, :-1], (t_far[:, None] - t[:, -1:]).clamp(min=1e-4)], -1)
    return alpha_composite(1.0 - torch.exp(-sigma * delta), rgb, background)


def alpha_composite(alpha, rgb, background):
    """Front-to-back compositing of per-sample opacities ``alpha [R, S]`` and colours
    ``rgb [R, S, 3]`` over a background: colour ``[R, 3]``, opacity ``[R]``, weights."""
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-10], -1), -1)
    w = alpha * trans[:, :-1]
    acc = w.sum(-1)
    colour = (w[..., None] * rgb).sum(1) + (1.0 - acc)[:, None] * background
    return colour, acc, w


class PhysNeRF(nn.Module):
    """Render rays of a fluid given as particles (see the module docstring)."""

    def __init__(self, config: PhysNeRFConfig):
        super().__init__()
        if config.query not in QUERY_BACKENDS:
            raise ConfigError(f"unknown ball query {config.query!r}; use {QUERY_BACKENDS}")
        self.config = config
        self.coarse = RadianceMLP(config.width, config.depth, config.freq_p, config.freq_d)
        self.fine = (
            RadianceMLP(config.width, config.depth, config.freq_p, config.freq_d)
            if config.n_fine > 0
            else None
        )
        self.register_buffer("centre", torch.tensor(config.centre, dtype=torch.float32))

    def field(self, net, origins, directions, t, particles, scale: float, query: str | None):
        """Density ``[R, S]`` and colour ``[R, S, 3]`` at distances ``t [R, S]`` on the rays."""
        c = self.config
        r, s = t.shape
        x = (origins[:, None] + t[..., None] * directions[:, None]).reshape(-1, 3)
        o = origins[:, None].expand(r, s, 3).reshape(-1, 3)
        d = directions[:, None].expand(r, s, 3).reshape(-1, 3)
        if particles.shape[0] == 0:  # no fluid: empty space everywhere
            return x.new_zeros(r, s), x.new_zeros(r, s, 3)
        rs = c.radius_scale * c.particle_radius * scale
        k = max(1, round(c.n_neighbours * scale))
        index, mask = ball_query(x.detach(), particles, rs, k, query or c.query)
        pc, sigma_p, v_d, d_c = particle_encoding(x, o, particles, index, mask, rs)
        e_p = torch.cat(
            [(pc - self.centre) / c.half_extent, sigma_p[:, None] / k, v_d[:, None] / rs], -1
        )
        # Points with no particle in reach are empty: the MLP runs on the others only.
        occ = torch.nonzero(sigma_p > 0).squeeze(1)
        raw, rgb_occ = net(
            positional_encoding(e_p[occ], c.freq_p),
            positional_encoding(d_c[occ], c.freq_d),
            positional_encoding(d[occ], c.freq_d),
        )
        sigma = x.new_zeros(r * s).index_copy(0, occ, F.softplus(raw) / c.particle_radius)
        rgb = x.new_zeros(r * s, 3).index_copy(0, occ, rgb_occ)
        return sigma.view(r, s), rgb.view(r, s, 3)

    def forward(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        near: torch.Tensor,
        far: torch.Tensor,
        particles: torch.Tensor,
        background: torch.Tensor,
        perturb: bool = False,
        query: str | None = None,
    ) -> dict:
        """Render ``R`` rays between ``near`` and ``far`` ``[R]``: ``rgb [R, 3]`` and ``acc
        [R]`` (opacity) of the fine pass, ``rgb_coarse`` and ``acc_coarse`` of the coarse."""
        c = self.config
        r = origins.shape[0]
        dev, dt = origins.device, origins.dtype
        u = torch.linspace(0.0, 1.0, c.n_coarse + 1, device=dev, dtype=dt)[:-1]
        step = ((far - near) / c.n_coarse)[:, None]
        jitter = torch.rand(r, c.n_coarse, device=dev, dtype=dt) if perturb else 0.5
        t_c = near[:, None] + (far - near)[:, None] * u + step * jitter
        sigma, rgb = self.field(
            self.coarse, origins, directions, t_c, particles, c.coarse_scale, query
        )
        col, acc, w = composite(sigma, rgb, t_c, far, background)
        out = {"rgb_coarse": col, "acc_coarse": acc}
        if self.fine is None:
            out["rgb"], out["acc"] = col, acc
            return out
        mids = 0.5 * (t_c[:, 1:] + t_c[:, :-1])
        bins = torch.cat([near[:, None], mids, far[:, None]], -1)
        t_f = sample_pdf(bins, w.detach(), c.n_fine, det=not perturb)
        t_all, _ = torch.sort(torch.cat([t_c, t_f.detach()], -1), -1)
        sigma, rgb = self.field(self.fine, origins, directions, t_all, particles, 1.0, query)
        out["rgb"], out["acc"], _ = composite(sigma, rgb, t_all, far, background)
        return out

"""Density relaxation after the network's correction (issue 24's physics structure; after
Neural SPH, Toshev et al. 2024, and position-based fluids, Macklin and Müller 2013).

A learned step may leave particles closer together than the fluid allows: clumps that
grow over a rollout and carry the fluid away from the truth. A relaxation iteration
measures each particle's SPH density, normalised by the rest density,

    ρ_i = V (W(0) + Σ_j W(x_ij)),

with SPlisHSPlasH's cubic spline kernel W of support h = 4 r and V = (2r)³, the volume of
a particle in a grid of spacing 2r, so that such a grid reads 1 inside. That is the
datasets' rest state: in the DFSPH truth no fluid particle reads more than 1.009 by this
measure (fluid neighbours only; the response set's ν 0.02 and 0.2 rollouts at five
frames), while `small-sysid-drift`'s rollouts leave 9.9 % of their particles above 1.01,
up to 1.50 (docs/studies/response.md). A relaxation iteration moves the particles above
``REST`` apart along the constraint C_i = max(ρ_i - ``REST``, 0), a position-based step
under-relaxed by ``OMEGA``:

    λ_i = -C_i / (|∇_i C_i|² + Σ_j |∇_j C_i|² + ε),
    Δx_i = ω Σ_j (λ_i + λ_j) V ∇W(x_ij),

then scaled down, all particles of the call alike, so that none moves more than
``MAX_STEP`` particle radii (a strongly compressed body's surface particles would
otherwise jump a radius or more, and the velocity is the finite difference). Each pair's
push is equal, opposite and central, and the scale is common, so Σ Δx_i = 0 and
Σ x_i × Δx_i = 0: a body's centre of mass does not move (nor does it turn, to first
order), and a free body that is nowhere compressed is left exactly as it is (surface
particles read less than 1). Only fluid particles count: walls neither push nor are
pushed, and a particle pushed towards a wall is stopped only by the next step's
network. Differentiable in the positions.
"""

from __future__ import annotations

import math

import torch

from liphys.models.sph_viscosity import SUPPORT, grad_factor, pairs, sorted_rows

REST = 1.01
"""Density (over the grid's) above which a particle is relaxed: the truth's highest, 1.009,
rounded up."""
OMEGA = 0.5
"""Under-relaxation of each iteration (1: the full linearised step)."""
MAX_STEP = 0.2
"""Largest move of an iteration, in particle radii."""
EPSILON = 1e-3
"""Added to the constraint's squared gradient (m⁻²), so an almost isolated pair stays
finite (PBF's relaxation parameter; a compressed particle's is about 10-100 m⁻² at
r = 0.05 m)."""


def kernel(r: torch.Tensor, h: float) -> torch.Tensor:
    """SPlisHSPlasH's cubic spline kernel ``W(r)`` of support ``h`` (``CubicKernel``)."""
    q = r / h
    k = 8.0 / (math.pi * h**3)
    inner = k * (6.0 * q**3 - 6.0 * q**2 + 1.0)
    outer = 2.0 * k * (1.0 - q).clamp_min(0) ** 3
    return torch.where(q <= 0.5, inner, torch.where(q <= 1.0, outer, torch.zeros_like(r)))


def _pairs(positions, particle_radius: float, ij):
    """Support, volume, ``x_ij [M, 3]`` and ``|x_ij| [M]`` of the pairs ``ij``."""
    i, j = ij
    x = positions[i] - positions[j]
    return (
        SUPPORT * particle_radius,
        (2 * particle_radius) ** 3,
        x,
        torch.sqrt((x * x).sum(1) + 1e-24),
    )


def _density(positions, i, h: float, vol: float, r) -> torch.Tensor:
    """``ρ_i / ρ_0`` from the pairs' receivers ``i`` and distances ``r``."""
    w0 = kernel(torch.zeros((), dtype=positions.dtype, device=positions.device), h)
    return vol * (torch.zeros_like(positions[:, 0]).index_add(0, i, kernel(r, h)) + w0)


def density(positions: torch.Tensor, particle_radius: float, ij) -> torch.Tensor:
    """``ρ_i / ρ_0 [N]`` from the fluid pairs ``ij`` (``sph_viscosity.pairs``)."""
    h, vol, _, r = _pairs(positions, particle_radius, ij)
    return _density(positions, ij[0], h, vol, r)


def relax_step(positions: torch.Tensor, particle_radius: float, ij) -> torch.Tensor:
    """``Δx [N, 3]`` of one relaxation iteration (see the module docstring)."""
    i, j = ij
    h, vol, x, r = _pairs(positions, particle_radius, ij)
    # ∇_i W(x_ij) = -φ x_ij; g_ij = V φ_ij x_ij = ∇_j ρ_i, and ∇_i ρ_i = -Σ_j g_ij
    g = (vol * grad_factor(r, h))[:, None] * x
    zeros = torch.zeros_like(positions)
    grad_self = zeros.index_add(0, i, g)
    denom = (grad_self * grad_self).sum(1) + zeros[:, 0].index_add(0, i, (g * g).sum(1))
    rho = _density(positions, i, h, vol, r)
    lam = -(rho - REST).clamp_min(0) / (denom + EPSILON)
    dx = -OMEGA * zeros.index_add(0, i, (lam[i] + lam[j])[:, None] * g)
    largest = dx.norm(dim=1).max() if len(dx) else dx.new_zeros(())
    limit = MAX_STEP * particle_radius
    return dx * torch.clamp(limit / largest.clamp_min(1e-30), max=1.0)


FUSED = True
"""Whether a relaxation without a gradient, on CPU, takes the fused kernel
(``liphys.ops``' ``density_relax``: the same formulas, two passes over the pairs an
iteration) when it is built; False takes ``relax_step`` (tests compare the two)."""


def _fused_relax(positions, particle_radius: float, iterations: int, ij):
    """``relax``'s result from the fused kernel, or None where it does not apply (a
    gradient needed, not on CPU, not built)."""
    if not FUSED or positions.device.type != "cpu":
        return None
    if torch.is_grad_enabled() and positions.requires_grad:
        return None
    from liphys.ops import _fused

    if not _fused.available() or not hasattr(_fused.module(), "density_relax"):
        return None  # not built, or an older build (benchmarks/ab_kernels.py)
    j, splits = sorted_rows(ij, positions.shape[0])
    args = (particle_radius, SUPPORT, iterations, REST, OMEGA, MAX_STEP, EPSILON)
    return _fused.module().density_relax(positions.detach(), j, splits, *args)


def relax(
    positions: torch.Tensor,
    particle_radius: float,
    iterations: int,
    offset: torch.Tensor | None = None,
) -> torch.Tensor:
    """The positions after ``iterations`` relaxation iterations. The pairs are searched
    once, at the given positions (``offset`` keeps a batch's scenes apart, as
    ``SceneBatch.offset`` does); an iteration moves no particle more than ``MAX_STEP``
    radii, and a pair that moves out of the support stops pushing (W is zero there)."""
    if iterations <= 0:
        return positions
    ij = pairs(positions, particle_radius, offset)
    if ij[0].numel() == 0:
        return positions
    fused = _fused_relax(positions, particle_radius, iterations, ij)
    if fused is not None:
        return fused
    for _ in range(iterations):
        positions = positions + relax_step(positions, particle_radius, ij)
    return positions

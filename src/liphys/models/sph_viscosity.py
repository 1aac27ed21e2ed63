"""SPlisHSPlasH's Standard viscosity, the term the datasets were simulated with, as a
differentiable operator on particle velocities (issue 24's physics structure).

SPlisHSPlasH (``Viscosity_Standard``, after Ihmsen et al. 2014) adds to particle i

    a_i = d ν Σ_j (m_j / ρ_j) ((v_i - v_j) · x_ij) / (|x_ij|² + 0.01 h²) ∇W(x_ij),

d = 10 in 3-D, x_ij = x_i - x_j, W its cubic spline kernel of support h = 4 r, and
m_j / ρ_j the particle volume 0.8 (2r)³ at rest density. With ∇W(x) = -φ(|x|) x
(φ ≥ 0) this is a_i = -Σ_j c_ij x_ij (x_ij · (v_i - v_j)), c_ij ≥ 0 symmetric: a graph
Laplacian of the velocities, -L v. It is zero for a rigid translation or rotation and
sums to zero over the particles, so it never moves a centre of mass. At dt = 0.02 s and
ν up to 0.4 an explicit step is unstable (|dt L| reaches about 30), so ``implicit_step``
takes the backward-Euler step (I + dt L) v' = v by conjugate gradients, which is
unconditionally stable; its gradient comes from one more solve (implicit differentiation).

Per-particle viscosities enter each pair as the mean of the two (one fluid: ν).
Walls add nothing (SPlisHSPlasH's boundary viscosity defaults to 0).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch.autograd.function import once_differentiable

from liphys.ops import radius_search
from liphys.ops.neighbors import row_splits

SUPPORT = 4.0
"""SPlisHSPlasH's kernel support in particle radii."""
VOLUME = 0.8
"""SPlisHSPlasH's particle volume as a share of (2r)^3."""
D = 10.0
"""The Standard viscosity's factor in 3-D."""


def grad_factor(r: torch.Tensor, h: float) -> torch.Tensor:
    """φ(r) >= 0 with ∇W(x) = -φ(|x|) x for the cubic spline kernel of support ``h``
    (SPlisHSPlasH's ``CubicKernel``): finite at r = 0, zero from r = h on."""
    q = r / h
    ell = 48.0 / (math.pi * h**3)
    inner = ell * (2.0 - 3.0 * q) / h**2
    outer = ell * (1.0 - q).clamp_min(0) ** 2 / (r.clamp_min(1e-12) * h)
    return torch.where(q <= 0.5, inner, torch.where(q <= 1.0, outer, torch.zeros_like(r)))


def pairs(positions: torch.Tensor, particle_radius: float, offset: torch.Tensor | None = None):
    """The fluid pairs (i, j), i != j, within the kernel support (``offset`` keeps the
    scenes of a batch apart, as ``SceneBatch.offset`` does)."""
    q = positions.detach() if offset is None else positions.detach() + offset
    nb = radius_search(q, q, SUPPORT * particle_radius, exclude_self=True)
    return nb.query_index, nb.point_index


def coefficients(positions, viscosity, particle_radius: float, ij) -> tuple:
    """Per pair ``x_ij [M, 3]`` and ``c_ij [M]`` (see the module docstring)."""
    i, j = ij
    h = SUPPORT * particle_radius
    x = positions[i] - positions[j]
    r2 = (x * x).sum(1)
    r = torch.sqrt(r2 + 1e-24)
    nu = 0.5 * (viscosity[i] + viscosity[j])
    vol = VOLUME * (2 * particle_radius) ** 3
    c = D * nu * vol * grad_factor(r, h) / (r2 + 0.01 * h * h)
    return x, c


def laplacian(vel: torch.Tensor, x: torch.Tensor, c: torch.Tensor, ij) -> torch.Tensor:
    """``L v [N, 3]``: Σ_j c_ij x_ij (x_ij · (v_i - v_j)) (the acceleration is -L v)."""
    i, j = ij
    s = c * ((vel[i] - vel[j]) * x).sum(1)
    return torch.zeros_like(vel).index_add(0, i, s[:, None] * x)


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
"""The (k, b) entries of a symmetric 3x3 block that determine it."""


class BlockOperator:
    """``L`` held as matrices, for many products with it and no gradient: its 3x3
    diagonal blocks (Σ_j A_ij, ``[n, 3, 3]``) and, for each entry (k, b) of the
    symmetric blocks A_ij = c_ij x_ij x_ijᵀ, an ``[n, n]`` CSR matrix of A_ij[k, b] on
    the pairs' pattern, so that (L v)_k = (diag v)_k - Σ_b A[k, b] v_b. ``ij`` as
    ``pairs`` returns it, sorted by (i, j); other orders are sorted here first."""

    def __init__(self, x: torch.Tensor, c: torch.Tensor, ij, n: int):
        j, crow, x, c = sorted_rows(ij, n, x, c)
        i = torch.repeat_interleave(torch.arange(n, device=x.device), crow.diff())
        entries = torch.stack([c * x[:, k] * x[:, b] for k, b in _UPPER], 1)  # [M, 6]
        sums = torch.zeros(n, 6, dtype=x.dtype, device=x.device).index_add_(0, i, entries)
        self.diag = sums[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].view(n, 3, 3)
        with warnings.catch_warnings():  # "CSR support is in beta": products are stable
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support")
            self.off = {
                kb: torch.sparse_csr_tensor(
                    crow, j, entries[:, e].contiguous(), (n, n), check_invariants=False
                )
                for e, kb in enumerate(_UPPER)
            }

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        """``L v [n, 3]``."""
        cols = [v[:, b].contiguous() for b in range(3)]
        a = [[self.off[(min(k, b), max(k, b))] @ cols[b] for b in range(3)] for k in range(3)]
        av = torch.stack([a[k][0] + a[k][1] + a[k][2] for k in range(3)], 1)
        return torch.einsum("nab,nb->na", self.diag, v) - av


def acceleration(positions, velocities, viscosity, particle_radius: float, ij=None):
    """SPlisHSPlasH's Standard viscosity acceleration ``[N, 3]`` (explicit form)."""
    ij = pairs(positions, particle_radius) if ij is None else ij
    x, c = coefficients(positions, viscosity, particle_radius, ij)
    return -laplacian(velocities, x, c, ij)


def conjugate_gradients(op, b: torch.Tensor, iterations: int, tol: float) -> torch.Tensor:
    """``op(v) = b`` for a symmetric positive-definite ``op``, from v = b, by at most
    ``iterations`` conjugate-gradient steps, stopping once the residual falls under
    ``tol`` of ``b``'s norm."""
    v = b
    r = b - op(v)
    p = r
    rs = (r * r).sum()
    stop = (tol * tol) * float((b * b).sum().detach()) + 1e-30
    for _ in range(iterations):
        if float(rs.detach()) <= stop:
            break
        ap = op(p)
        alpha = rs / (p * ap).sum().clamp_min(1e-30)
        v = v + alpha * p
        r = r - alpha * ap
        rs_new = (r * r).sum()
        p = r + (rs_new / rs.clamp_min(1e-30)) * p
        rs = rs_new
    return v


FUSED = True
"""Whether CPU solves take the fused kernel (``liphys.ops``' ``backward_euler_cg``: one
pass over the pairs a product, the whole loop in C++) when it is built; False takes
``BlockOperator`` and ``conjugate_gradients`` (tests and benchmarks compare the two)."""


def sorted_rows(ij, n: int, *per_pair: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The pairs ``ij`` as rows: ``j`` and the rows' splits ``[n + 1]``, then each of
    ``per_pair`` in the same order, all contiguous. Pairs come sorted by (i, j) from
    ``pairs``; other orders are sorted here first."""
    i, j = ij
    key = i * n + j
    if i.numel() > 1 and bool((key[1:] <= key[:-1]).any()):
        order = torch.argsort(key)
        i, j, per_pair = i[order], j[order], tuple(t[order] for t in per_pair)
    return (j.contiguous(), row_splits(i, n), *(t.contiguous() for t in per_pair))


def solve(b, x, c, ij, dt: float, iterations: int, tol: float) -> torch.Tensor:
    """(I + dt L) v = b by conjugate gradients (``conjugate_gradients``' recurrence and
    stopping rule), no gradient: the fused kernel on CPU where it is built, else products
    with ``BlockOperator``."""
    n = b.shape[0]
    if FUSED and b.device.type == "cpu" and b.dtype == x.dtype == c.dtype:
        from liphys.ops import _fused

        # (an older build, as benchmarks/ab_kernels.py loads, lacks the kernel)
        if _fused.available() and hasattr(_fused.module(), "backward_euler_cg"):
            j, splits, x, c = sorted_rows(ij, n, x, c)
            cg = _fused.module().backward_euler_cg
            return cg(b.contiguous(), x, c, j, splits, dt, iterations, tol)[0]
    lap = BlockOperator(x, c, ij, n)
    return conjugate_gradients(lambda u: u + dt * lap(u), b, iterations, tol)


class _BackwardEuler(torch.autograd.Function):
    """v' = (I + dt L(x, c))⁻¹ b, differentiated implicitly: the gradient g of v' gives
    λ = (I + dt L)⁻¹ g (the matrix is symmetric, so one more solve), then b's gradient is
    λ and that of L's coefficients is the one of -dt λ · L v' (v' held). No graph through
    the iterations: the backward pass costs one solve, not one per iteration."""

    @staticmethod
    def forward(ctx, b, x, c, i, j, dt, iterations, tol):
        v = solve(b, x, c, (i, j), dt, iterations, tol)
        ctx.save_for_backward(x, c, v, i, j)
        ctx.dt, ctx.iterations, ctx.tol = dt, iterations, tol
        return v

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        x, c, v, i, j = ctx.saved_tensors
        dt = ctx.dt
        # rebuilt, not kept: saved tensors go through checkpointing's hooks, attributes not
        lam = solve(g.contiguous(), x, c, (i, j), dt, ctx.iterations, ctx.tol)
        gx = gc = None
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            with torch.enable_grad():
                xd, cd = x.detach().requires_grad_(), c.detach().requires_grad_()
                gx, gc = torch.autograd.grad(laplacian(v, xd, cd, (i, j)), (xd, cd), -dt * lam)
        gb = lam if ctx.needs_input_grad[0] else None
        return gb, gx, gc, None, None, None, None, None


def implicit_step(
    positions, velocities, viscosity, particle_radius: float, dt: float, ij=None,
    iterations: int = 24, tol: float = 1e-6, substeps: int = 1,
) -> torch.Tensor:  # fmt: skip
    """The velocities after a backward-Euler viscosity step of ``dt``:
    (I + dt L) v' = v, by at most ``iterations`` conjugate-gradient steps (stopping once
    the residual falls under ``tol`` of the right-hand side's norm), multiplying by L as
    sparse matrices (``BlockOperator``) or, on CPU, in one fused kernel (``solve``);
    ``substeps`` K: K such steps of dt / K on the same positions, so one L serves them all.
    Differentiable in the positions, velocities and viscosities, implicitly
    (``_BackwardEuler``: exact for the converged solve)."""
    ij = pairs(positions, particle_radius) if ij is None else ij
    if ij[0].numel() == 0:
        return velocities
    x, c = coefficients(positions, viscosity, particle_radius, ij)
    for _ in range(substeps):
        velocities = _BackwardEuler.apply(
            velocities, x, c, ij[0], ij[1], dt / substeps, iterations, tol
        )
    return velocities

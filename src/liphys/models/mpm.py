"""PAC-NeRF's simulator: a differentiable MLS-MPM of a weakly compressible Newtonian fluid.

PAC-NeRF (Li et al., ICLR 2023) fits a fluid's viscosity and bulk modulus through a
differentiable material point method. This is that simulator in PyTorch (its autograd is
the adjoint; no kernel of our own), behind liphys's ``Simulator`` interface, so that the
Sys-ID fit, ``simulate`` and ``evaluate transfer`` run it like any other model:

* **Particles.** Each fluid particle of a scene (spacing 2r) becomes 2 x 2 x 2 material
  points at spacing r, of volume r^3 each, on a grid of spacing ``dx = 2r``: 8 points a
  cell, as PAC-NeRF samples its fields. A frame's particle is the mean of its 8 points.
* **Moving least squares MPM** (Hu et al. 2018): quadratic B-spline transfers, APIC
  affine velocities C, the volume ratio J advanced by tr(C).
* **The fluid**: a point of density rho has the mass rho r^3 and the Cauchy stress
  sigma = rho nu (C + C^T) - kappa (1 / J - 1) I, with the bulk modulus
  kappa = 1000 kg/m^3 c^2 (``SimulatorConfig.mpm_sound_speed`` c: the speed of sound in
  a fluid of water's density). A fluid's density then changes its compressibility
  (kappa / rho) and how it meets another fluid, not its viscous motion.
* **Walls** from the scene's boundary particles: each splats its normal onto the grid
  nodes within reach (the same B-spline), and a node with a wall normal n loses the
  velocity component that moves into the wall (separating slip), so any container the
  learned models see (box, pillar, a mesh) works unchanged.

Every substep is differentiable in the positions, velocities and viscosities; a frame's
substeps run under ``torch.utils.checkpoint`` when gradients are on, so a rollout keeps
one frame's graph at a time.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch.utils.checkpoint import checkpoint

from liphys.errors import ConfigError, SolverError
from liphys.models.config import SimulatorConfig
from liphys.models.simulator import RolloutState, Simulator

STENCIL = torch.tensor(list(itertools.product(range(3), repeat=3)))
"""The 27 node offsets of a quadratic B-spline stencil, ``[27, 3]``."""
CHILDREN = torch.tensor(list(itertools.product((-0.5, 0.5), repeat=3)))
"""Material points of a particle, in particle radii from its centre, ``[8, 3]``."""
MPM_VISCOSITY_RANGE = (0.005, 0.8)
"""Where ``learn --method pacnerf`` looks for ν, m^2/s: the DFSPH data's (0.01, 0.4)
widened by a factor of 2 each way, since a solver, unlike a learned model, has no
training range to stay inside (the substeps are stable up to about 1.6 at r = 0.05 m)."""
GRID_PAD = 3
"""Grid nodes beyond the outermost boundary particle, per side."""


def _weights(f: torch.Tensor) -> torch.Tensor:
    """Quadratic B-spline weights ``[P, 27]`` of a point ``f [P, 3]`` cells from its first
    node, in ``STENCIL``'s order (the last axis fastest)."""
    w = torch.stack([0.5 * (1.5 - f) ** 2, 0.75 - (f - 1.0) ** 2, 0.5 * (f - 0.5) ** 2], 1)
    return (w[:, :, None, None, 0] * w[:, None, :, None, 1] * w[:, None, None, :, 2]).reshape(
        -1, 27
    )


@dataclass
class MPMGrid:
    """A scene's wall field: a uniform grid over its container, node (i, j, k) at
    ``origin + dx (i, j, k)``; ``normal [G, 3]`` the unit wall normal (into the fluid) at
    each node a wall reaches, else 0. A substep runs on ``crop_blocks``' blocks of it."""

    origin: torch.Tensor
    shape: tuple[int, int, int]
    dx: float
    normal: torch.Tensor

    @classmethod
    def around(cls, box: torch.Tensor, box_normals: torch.Tensor, dx: float) -> MPMGrid:
        """The grid over boundary particles ``box [M, 3]`` with their normals, padded by
        ``GRID_PAD`` nodes; each boundary particle splats its normal onto its stencil."""
        lo = box.min(0).values - GRID_PAD * dx
        span = box.max(0).values + GRID_PAD * dx - lo
        shape = tuple(int(n) for n in torch.ceil(span / dx).long() + 1)
        X = (box - lo) / dx
        base = torch.floor(X - 0.5)
        weight = _weights(X - base)
        strides = torch.tensor([shape[1] * shape[2], shape[2], 1], device=box.device)
        flat = (base.long() * strides).sum(1, keepdim=True) + (
            STENCIL.to(box.device) * strides
        ).sum(1)
        acc = torch.zeros(shape[0] * shape[1] * shape[2], 3, dtype=box.dtype, device=box.device)
        acc.index_add_(
            0, flat.reshape(-1), (weight[..., None] * box_normals[:, None]).reshape(-1, 3)
        )
        norm = acc.norm(dim=1, keepdim=True)
        normal = torch.where(norm > 1e-6, acc / norm.clamp_min(1e-12), torch.zeros_like(acc))
        return cls(lo, shape, float(dx), normal)


def crop_blocks(fields: list[MPMGrid], x: torch.Tensor, block: torch.Tensor, margin: int):
    """The nodes a substep of points ``x [P, 3]`` needs: per block b (a scene, given per
    point by ``block [P]``), the box of nodes of ``fields[b]`` (that scene's own wall
    field, so a scene sits on the same grid whatever batch it is in) around its points,
    widened by ``margin`` nodes each way; the grid work follows the fluid, not the
    container."""
    n_blocks = len(fields)
    dev = x.device
    origin = torch.stack([f.origin for f in fields]).to(x.dtype)
    shape = torch.tensor([f.shape for f in fields], device=dev)
    cell = torch.floor((x.detach() - origin[block]) / fields[0].dx).long()
    big = torch.iinfo(torch.long).max
    idx = block[:, None].expand(-1, 3)
    lo = torch.full((n_blocks, 3), big, device=dev).scatter_reduce(0, idx, cell, "amin")
    hi = torch.full((n_blocks, 3), -1, device=dev).scatter_reduce(0, idx, cell, "amax")
    lo = torch.clamp(lo - margin, min=0)
    hi = torch.minimum(hi + margin, shape - 1)
    empty = (hi < lo).any(1, keepdim=True)  # a scene with no points gets no nodes
    lo, hi = torch.where(empty, 0, lo), torch.where(empty, -1, hi)
    size = hi - lo + 1
    counts = size.prod(1)
    start = torch.cumsum(counts, 0) - counts
    normals = []
    for b, f in enumerate(fields):  # each block's nodes, read from its scene's wall field
        i, j, k = (torch.arange(int(lo[b, a]), int(hi[b, a]) + 1, device=dev) for a in range(3))
        flat = (i[:, None, None] * f.shape[1] + j[None, :, None]) * f.shape[2] + k
        normals.append(f.normal[flat.reshape(-1)])
    strides = torch.stack([size[:, 1] * size[:, 2], size[:, 2], torch.ones_like(size[:, 0])], 1)
    stencil = start[:, None] + (STENCIL.to(dev)[None] * strides[:, None]).sum(-1)
    return GridBlocks(
        dx=fields[0].dx,
        normal=torch.cat(normals),
        origin=(origin + lo.to(x.dtype) * fields[0].dx)[block],
        limit=(size - 2)[block],
        strides=strides[block],
        nodes=stencil[block],
    )


def scene_fields(batch, dx: float) -> list[MPMGrid]:
    """One wall field per scene of a batch, each from that scene's own boundary particles
    (``SceneBatch`` lays the scenes side by side at offsets that are no multiple of the
    grid's spacing, and an MPM's result depends on where the grid's nodes fall)."""
    lo, hi = batch.lo + batch.shifts, batch.hi + batch.shifts
    fields = []
    for b in range(batch.n_scenes):
        mine = ((batch.box >= lo[b] - 1e-4) & (batch.box <= hi[b] + 1e-4)).all(1)
        fields.append(MPMGrid.around(batch.box[mine], batch.box_normals[mine], dx))
    return fields


@dataclass
class GridBlocks:
    """Blocks of grid nodes laid end to end (``normal [G, 3]``, the wall normals), and per
    point its block's first node's position ``origin [P, 3]``, the largest first-node
    index a point's stencil may have there plus one, ``limit [P, 3]``, the block's index
    ``strides [P, 3]`` and the flat indices of its block's first 27 nodes ``nodes [P, 27]``
    (a stencil whose first node is the block's first)."""

    dx: float
    normal: torch.Tensor
    origin: torch.Tensor
    limit: torch.Tensor
    strides: torch.Tensor
    nodes: torch.Tensor

    @property
    def n_nodes(self) -> int:
        return int(self.normal.shape[0])

    def stencil(self, x: torch.Tensor):
        """Per point ``x [P, 3]``: its 27 nodes' flat indices ``[P, 27]``, their weights
        ``[P, 27]`` and its position in cells from its first node ``f [P, 3]`` (the
        offset of node k from the point is ``(STENCIL[k] - f) dx``)."""
        X = (x - self.origin) / self.dx
        base = torch.floor(X - 0.5)
        f = X - base  # in [0.5, 1.5)
        base = base.long()
        if bool(((base < 0) | (base >= self.limit)).any()):
            raise ConfigError(
                "a material point left the MPM grid's nodes around the fluid: the substeps "
                "are too few for its viscosity or sound speed (it went unstable) or it went "
                "through a wall; build the MPM with models.mpm.pacnerf_config, whose "
                "substeps suit its viscosity range, or raise SimulatorConfig.mpm_substeps"
            )
        flat = (base * self.strides).sum(1, keepdim=True) + self.nodes
        return flat, _weights(f), f


REFERENCE_DENSITY = 1000.0
"""kg/m^3: ``mpm_sound_speed`` is the speed of sound at this density."""


def mpm_substep(
    x, v, C, J, nu, rho, grid: GridBlocks, dt: float, volume: float, kappa: float, gravity
):
    """One MLS-MPM substep of ``dt`` s for material points ``x, v [P, 3]``, affine
    velocities ``C [P, 3, 3]``, volume ratios ``J [P]``, kinematic viscosities ``nu [P]``
    (m^2/s) and densities ``rho [P]`` (kg/m^3), each of rest volume ``volume`` m^3, in a
    fluid of bulk modulus ``kappa`` (Pa). The scatter to the nodes is ``index_add``: on
    the CPU it sums in order (bitwise reproducible), on CUDA by atomic adds in any order,
    so two CUDA rollouts agree to float rounding, not bit for bit."""
    flat, weight, f = grid.stencil(x)
    s = STENCIL.to(x.device, x.dtype)
    n = x.shape[0]
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    pressure = kappa * (1.0 / J - 1.0)
    mu = rho * nu  # dynamic viscosity
    stress = mu[:, None, None] * (C + C.transpose(1, 2)) - pressure[:, None, None] * eye
    mass = rho * volume
    d_inv = 4.0 / grid.dx**2  # MLS-MPM's inverse inertia tensor for quadratic B-splines
    affine = (-dt * d_inv * volume) * J[:, None, None] * stress + mass[:, None, None] * C
    # affine @ (node - point) = dx (affine @ STENCIL[k] - affine @ f), as two GEMMs
    a_s = (affine.reshape(-1, 3) @ s.T).reshape(n, 3, 27).transpose(1, 2)
    a_f = (affine * f[:, None, :]).sum(-1)
    momentum = mass[:, None, None] * v[:, None, :] + grid.dx * (a_s - a_f[:, None, :])
    idx = flat.reshape(-1)
    mv = torch.zeros(grid.n_nodes, 3, dtype=x.dtype, device=x.device)
    mv = mv.index_add(0, idx, (weight[..., None] * momentum).reshape(-1, 3))
    m = torch.zeros(grid.n_nodes, dtype=x.dtype, device=x.device)
    m = m.index_add(0, idx, (weight * mass[:, None]).reshape(-1))
    gv = mv / m.clamp_min(1e-12)[:, None] + dt * gravity
    into_wall = (gv * grid.normal).sum(1, keepdim=True).clamp(max=0.0)
    gv = gv - into_wall * grid.normal
    node_v = gv[flat]  # [P, 27, 3]
    wv = weight[..., None] * node_v
    v1 = wv.sum(1)
    wv_s = (wv.transpose(1, 2).reshape(-1, 27) @ s).reshape(n, 3, 3)
    C1 = (d_inv * grid.dx) * (wv_s - v1[:, :, None] * f[:, None, :])
    J1 = J * (1.0 + dt * torch.diagonal(C1, dim1=1, dim2=2).sum(1))
    return x + dt * v1, v1, C1, J1


class MPMSimulator(Simulator):
    """``Simulator`` over ``mpm_substep``: no weights, nothing to train; a scene's
    viscosity (``SceneBatch.viscosity``, per particle) is the fluid's ν."""

    def loss(self, samples, generator=None):
        raise ConfigError("the MPM has no weights to train; fit its viscosity with learn")

    @property
    def dx(self) -> float:
        return 2.0 * self.config.particle_radius

    def begin(self, batch, pos, vel):
        r = self.config.particle_radius
        grid = scene_fields(batch, self.dx)
        kids = CHILDREN.to(pos.device, pos.dtype) * r
        n = pos.shape[1]
        # scenes of a batch lie side by side: their walls are shifted by their offsets
        shift = batch.offset.to(pos.dtype)
        x = ((pos[-1] + shift)[:, None, :] + kids[None]).reshape(-1, 3)
        v = vel[-1].repeat_interleave(8, 0)
        C = torch.zeros(8 * n, 3, 3, dtype=pos.dtype, device=pos.device)
        J = torch.ones(8 * n, dtype=pos.dtype, device=pos.device)
        nu, rho = batch.viscosity.to(pos.dtype), batch.density.to(pos.dtype)
        if self.config.fixed_properties is not None:  # a fitted fluid
            nu, rho = (torch.full_like(nu, float(p)) for p in self.config.fixed_properties)
        nu, rho = nu.repeat_interleave(8, 0), rho.repeat_interleave(8, 0)
        state = RolloutState(batch)
        block = batch.scene_index.repeat_interleave(8, 0)
        state.memory = {"grid": grid, "points": (x, v, C, J), "nu": nu, "rho": rho, "shift": shift,
                        "block": block}  # fmt: skip
        return state

    def _frame(self, x, v, C, J, nu, rho, grid: GridBlocks):
        cfg = self.config
        dt = cfg.dt / cfg.mpm_substeps
        g = self.gravity.to(x.dtype)
        kappa = REFERENCE_DENSITY * cfg.mpm_sound_speed**2
        for _ in range(cfg.mpm_substeps):
            x, v, C, J = mpm_substep(
                x, v, C, J, nu, rho, grid, dt, cfg.particle_radius**3, kappa, g
            )
        return x, v, C, J

    def advance(self, state: RolloutState, pos, vel, sample=True):
        mem = state.memory
        args = (*mem["points"], mem["nu"], mem["rho"])
        x, v = args[0], args[1]
        # the nodes this frame can reach: the fluid's, widened by its fastest point's
        # travel over the frame (and gravity's) plus the stencil
        reach = (float(v.detach().norm(dim=1).max()) + 1.0) * self.config.dt
        margin = 3 + int(reach / self.dx) + 1
        blocks = crop_blocks(mem["grid"], x, mem["block"], margin)
        if torch.is_grad_enabled() and any(a.requires_grad for a in args):
            out = checkpoint(self._frame, *args, blocks, use_reentrant=False)
        else:
            out = self._frame(*args, blocks)
        cfg = self.config
        if not bool(torch.isfinite(out[0].detach()).all() & (out[3].detach() > 0).all()):
            raise SolverError(
                "the MPM's fluid collapsed (a volume ratio J <= 0 or a non-finite position): "
                f"{cfg.mpm_substeps} substeps a frame of {cfg.dt} s at r = "
                f"{cfg.particle_radius} m are too coarse for this fluid; raise mpm_substeps "
                "(stable_substeps gives the least stable count) or lower the viscosity"
            )
        mem["points"] = out
        x, v = out[0], out[1]
        n = x.shape[0] // 8
        return x.reshape(n, 8, 3).mean(1) - mem["shift"], v.reshape(n, 8, 3).mean(1)


SOUND_CFL = 0.3
"""A substep moves sound at most this many grid cells."""
VISCOUS_LIMIT = 0.1
"""A substep's nu dt / dx^2 at most (explicit viscosity; measured stable to 0.2 at
r = 0.05 m, 16 substeps, nu 1.6)."""


def stable_substeps(particle_radius: float, dt: float, sound_speed: float, nu_max: float) -> int:
    """Substeps a frame of ``dt`` s needs on the grid of spacing 2r: sound crosses at most
    ``SOUND_CFL`` of a cell a substep, and the explicit viscosity of ``nu_max`` stays under
    ``VISCOUS_LIMIT`` (16 at r = 0.05 m, 50 frames a second, c = 20 m/s, nu up to 0.8; 64
    at r = 0.025 m)."""
    dx = 2.0 * particle_radius
    sub_dt = min(SOUND_CFL * dx / sound_speed, VISCOUS_LIMIT * dx**2 / nu_max)
    return max(1, math.ceil(dt / sub_dt - 1e-9))


def pacnerf_config(like: SimulatorConfig) -> SimulatorConfig:
    """The MPM for the scenes a learned simulator ``like`` runs: its particle radius, frame
    time and gravity, the viscosity looked for in ``MPM_VISCOSITY_RANGE``, and enough
    substeps for the top of that range at this radius."""
    sound = SimulatorConfig.mpm_sound_speed
    return SimulatorConfig(
        kind="mpm",
        particle_radius=like.particle_radius,
        dt=like.dt,
        gravity=like.gravity,
        viscosity_range=MPM_VISCOSITY_RANGE,
        density_range=like.density_range,
        mpm_substeps=stable_substeps(like.particle_radius, like.dt, sound, MPM_VISCOSITY_RANGE[1]),
    )

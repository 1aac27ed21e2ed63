"""Momentum of fluid bodies that touch no wall (issue 24's physics structure).

Forces between fluid particles (pressure, viscosity) are internal and central: a body of
fluid that no wall reaches keeps its linear and angular momentum, so over one step its
centre of mass follows gravity alone and it gains no spin. A learned correction has no
such law. ``conserve_free_momentum`` projects a transition's position corrections so
that it holds: the particles are split into the connected components of the fluid
neighbour graph; for each component none of whose particles has a wall particle within
the network's reach, the correction's mean (linear momentum) and its rigid rotation about
the component's centre (angular momentum, the least-squares ω of Δ_i ≈ ω × r_i) are
removed. Components that touch a wall, where momentum is exchanged, are left as they
are. The projection is linear in the corrections, so gradients pass through it.
"""

from __future__ import annotations

import numpy as np
import torch


def components(n: int, qi: torch.Tensor, pj: torch.Tensor) -> tuple[torch.Tensor, int]:
    """The connected component of each of ``n`` particles under the pairs ``(qi, pj)``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    a = coo_matrix(
        (np.ones(qi.numel(), np.int8), (qi.cpu().numpy(), pj.cpu().numpy())), shape=(n, n)
    )
    k, labels = connected_components(a, directed=False)
    return torch.from_numpy(labels.astype(np.int64)).to(qi.device), int(k)


def conserve_free_momentum(
    corr: torch.Tensor, pos: torch.Tensor, fluid_pairs, wall_counts: torch.Tensor
) -> torch.Tensor:
    """``corr [N, 3]`` with the linear and angular momentum change of every wall-free
    component removed (see the module docstring). ``fluid_pairs``: the fluid-fluid
    ``Neighbors`` of the step; ``wall_counts [N]``: wall particles within reach of each."""
    n = corr.shape[0]
    if n == 0:
        return corr
    label, k = components(n, fluid_pairs.query_index, fluid_pairs.point_index)
    touching = torch.zeros(k, dtype=torch.bool, device=corr.device)
    touching.index_fill_(0, label[wall_counts > 0], True)
    free = ~touching[label]  # [N]
    if not bool(free.any()):
        return corr
    dt = corr.dtype
    count = torch.zeros(k, dtype=dt, device=corr.device).index_add_(
        0, label, torch.ones_like(corr[:, 0])
    )
    centre = torch.zeros(k, 3, dtype=dt, device=corr.device).index_add_(0, label, pos.detach())
    centre = centre / count[:, None]
    mean = torch.zeros(k, 3, dtype=dt, device=corr.device).index_add_(0, label, corr)
    mean = mean / count[:, None]
    r = pos.detach() - centre[label]
    d = corr - mean[label]
    ang = torch.zeros(k, 3, dtype=dt, device=corr.device).index_add_(
        0, label, torch.linalg.cross(r, d)
    )
    eye = torch.eye(3, dtype=dt, device=corr.device)
    rr = (r * r).sum(1)[:, None, None] * eye - r[:, :, None] * r[:, None, :]
    inertia = torch.zeros(k, 3, 3, dtype=dt, device=corr.device).index_add_(0, label, rr)
    # ω = I⁺ L: the pseudo-inverse, so a component of one particle or of particles on a
    # line (whose inertia is singular) gets no rotation about the axis it cannot turn on.
    # The inertia depends on the positions only, which carry no gradient here.
    w, vec = torch.linalg.eigh(inertia)
    keep = w > 1e-6 * w[:, -1:].clamp_min(1e-30)
    inv = torch.where(keep, 1.0 / w.clamp_min(1e-30), torch.zeros_like(w))
    omega = (vec @ (inv[:, :, None] * (vec.transpose(1, 2) @ ang[:, :, None]))).squeeze(-1)
    rigid = mean[label] + torch.linalg.cross(omega[label], r)
    return torch.where(free[:, None], corr - rigid, corr)

"""Table 2's particle-network baselines besides CConv (issue 27), written from their
papers, each a drop-in for ``CConvNet`` in the transition: ``forward(features [N, C],
positions [N, 3], batch, nbh)`` gives ``[N, out]`` for the fluid particles, reading the
fluid neighbours and the container's boundary particles (their normals as features)
within the same radius.

``DPINet`` (Li et al. 2019, DPI-Nets, the fluid setting: no hierarchy). A graph of the
fluid and boundary particles; an encoder per particle (its inputs and its type) and per
relation (both types and the offset x_i - x_j over the radius); then ``steps`` rounds of
propagation, each relation's effect an MLP of its encoding and the two particles'
effects, each fluid particle's a residual MLP of its encoding and the sum of its
incoming effects; a predictor reads the last effect. Widths are the paper's structure
at this project's budget (``hidden``), not its 150-300.

``TIENet`` (Shao et al. 2022, TIE): a transformer whose edges are implicit. An explicit
edge MLP would cost one evaluation per pair; TIE keeps each edge linear in its two ends,
e_ij = r_i - s_j, so every pair's message is made of per-particle tokens and attention
aggregates them: Σ_j a_ij e_ij = r_i - Σ_j a_ij s_j. Here the receiver and sender tokens
are linear maps of the particle's state, and the edge adds W (x_i - x_j) / R (summed
as Σ_j a_ij (x_i - x_j) per receiver, so the network stays translation-invariant); the
attention a_ij is a softmax over i's neighbours (fluid and boundary) of q_i · k_j / √d.
Each block: pre-norm attention with implicit edges, then a pre-norm MLP, both residual.
TIE's abstract particles (material tokens) are left out: one material per scene here.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from liphys.models.cconv_net import Neighbourhoods, SceneBatch


def _mlp(cin: int, hidden: int, cout: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    c = cin
    for _ in range(layers - 1):
        mods += [nn.Linear(c, hidden), nn.ReLU()]
        c = hidden
    mods.append(nn.Linear(c, cout))
    return nn.Sequential(*mods)


def _start_at_zero(layer: nn.Linear) -> None:
    """A zero output layer: the network starts as no correction (the ballistic step),
    as CConv's small initial kernels nearly do."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)


def _pairs(nbh: Neighbourhoods, n_fluid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """All relations as (receiver i, sender j) with the boundary particles numbered
    after the fluid ones."""
    i = torch.cat([nbh.fluid.query_index, nbh.boundary.query_index])
    j = torch.cat([nbh.fluid.point_index, nbh.boundary.point_index + n_fluid])
    return i, j


class DPINet(nn.Module):
    """DPI-Net's propagation network (see the module docstring)."""

    def __init__(
        self, in_channels: int, out_channels: int, radius: float, hidden: int = 64,
        steps: int = 2,
    ):  # fmt: skip
        super().__init__()
        self.radius = float(radius)
        self.steps = steps
        # particle inputs: the fluid's features or the boundary's normal, and a type flag
        self.enc_fluid = _mlp(in_channels + 1, hidden, hidden)
        self.enc_box = _mlp(3 + 1, hidden, hidden)
        self.enc_rel = _mlp(2 + 3 + 1, hidden, hidden)  # types, offset / R, distance / R
        self.relation = _mlp(3 * hidden, hidden, hidden)
        self.particle = _mlp(3 * hidden, hidden, hidden)
        self.predict = _mlp(hidden, hidden, out_channels)
        _start_at_zero(self.predict[-1])

    def forward(self, features, positions, batch: SceneBatch, nbh: Neighbourhoods):
        n = positions.shape[0]
        q = positions + batch.offset
        ones_f = features.new_ones(n, 1)
        enc = torch.cat([
            self.enc_fluid(torch.cat([features, ones_f], 1)),
            self.enc_box(torch.cat([batch.box_normals, -ones_f.new_ones(len(batch.box), 1)], 1)),
        ])  # fmt: skip
        i, j = _pairs(nbh, n)
        pts = torch.cat([q, batch.box])
        off = (pts[i] - pts[j]) / self.radius
        kind = torch.stack([torch.ones_like(off[:, 0]), (j < n).to(off.dtype)], 1)
        rel = self.enc_rel(torch.cat([kind, off, off.norm(dim=1, keepdim=True)], 1))
        effect = enc  # boundary particles send their encoding every round
        for _ in range(self.steps):
            e = self.relation(torch.cat([rel, effect[i], effect[j]], 1))
            agg = torch.zeros_like(enc[:n]).index_add(0, i, e)
            fluid = effect[:n] + self.particle(torch.cat([enc[:n], agg, effect[:n]], 1))
            effect = torch.cat([fluid, enc[n:]])
        return self.predict(effect[:n])


class TIENet(nn.Module):
    """TIE's transformer with implicit edges (see the module docstring)."""

    def __init__(
        self, in_channels: int, out_channels: int, radius: float, hidden: int = 64,
        blocks: int = 3, heads: int = 4,
    ):  # fmt: skip
        super().__init__()
        if hidden % heads:
            raise ValueError(f"hidden width {hidden} must be a multiple of heads {heads}")
        self.radius = float(radius)
        self.embed_fluid = _mlp(in_channels, hidden, hidden)
        self.embed_box = _mlp(3, hidden, hidden)
        self.blocks = nn.ModuleList(_TIEBlock(hidden, heads) for _ in range(blocks))
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, out_channels))
        _start_at_zero(self.out[-1])

    def forward(self, features, positions, batch: SceneBatch, nbh: Neighbourhoods):
        n = positions.shape[0]
        q = torch.cat([positions + batch.offset, batch.box]) / self.radius
        h = self.embed_fluid(features)
        hb = self.embed_box(batch.box_normals)
        i, j = _pairs(nbh, n)
        for block in self.blocks:
            h = block(h, hb, q, i, j)
        return self.out(h)


class _TIEBlock(nn.Module):
    def __init__(self, hidden: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(hidden)
        self.qk = nn.Linear(hidden, 2 * hidden)
        self.receiver = nn.Linear(hidden, hidden)
        self.sender = nn.Linear(hidden, hidden)
        self.place = nn.Linear(3, hidden, bias=False)  # W: the edge's offset term
        self.proj = nn.Linear(hidden, hidden)
        self.norm2 = nn.LayerNorm(hidden)
        self.mlp = _mlp(hidden, 2 * hidden, hidden)

    def forward(self, h, hb, q, i, j):
        n, d = h.shape
        hh = self.heads
        x = self.norm(torch.cat([h, hb]))
        qry, key = self.qk(x).chunk(2, 1)
        sender = self.sender(x)  # s_j
        receiver = self.receiver(x[:n])  # r_i
        logits = (qry[i].view(-1, hh, d // hh) * key[j].view(-1, hh, d // hh)).sum(-1)
        logits = logits / math.sqrt(d // hh)  # [M, heads]
        # softmax over each receiver's neighbours (a receiver with none gets nothing)
        top = torch.full((n, hh), -torch.inf, dtype=h.dtype, device=h.device)
        top = top.scatter_reduce(0, i[:, None].expand(-1, hh), logits.detach(), "amax")
        w = torch.exp(logits - top[i])
        total = torch.zeros(n, hh, dtype=h.dtype, device=h.device).index_add(0, i, w)
        a = w / total[i]
        sent = torch.zeros(n, hh, d // hh, dtype=h.dtype, device=h.device).index_add(
            0, i, a[:, :, None] * sender[j].view(-1, hh, d // hh)
        )
        # the edges' offset term W (x_i - x_j) / R, summed per pair from relative offsets
        # (not as W x_i - W x_j: in float32 that would depend on where a scene sits)
        rel = a[:, :, None] * (q[i] - q[j])[:, None, :]  # [M, heads, 3]
        arm = torch.zeros(n, hh, 3, dtype=h.dtype, device=h.device).index_add(0, i, rel)
        place = self.place.weight.view(hh, d // hh, 3)
        offset = torch.einsum("nhc,hkc->nhk", arm, place)
        has = (total > 0).to(h.dtype)[:, :, None]
        msg = (receiver.view(n, hh, d // hh) - sent) * has + offset  # Σ_j a_ij e_ij
        h = h + self.proj(msg.reshape(n, d))
        return h + self.mlp(self.norm2(h))

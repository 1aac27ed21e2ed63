"""The continuous-convolution network of Ummenhofer et al. (2020) and the batch it runs on.

``CConvNet`` is DeepLagrangianFluids' architecture: the first block sees the fluid
particles through a CConv and a dense layer and the container's boundary particles
(their normals as features) through a second CConv; the three results are
concatenated. Every later block adds a CConv and a dense layer of its input, plus the
input itself when the widths match. The simulator uses it twice: as the transition
network (ReLU, three output channels, a position correction) and as the feature
encoder of the prior and posterior (tanh, Appendix A.2).

``SceneBatch`` puts several scenes side by side: scene b is shifted by b times a
spacing wider than any container plus the neighbourhood, so one neighbour search and
one call of every layer cover the whole batch and no neighbourhood spans two scenes.
The shift is used only for neighbourhoods; positions given and returned are the
scenes' own.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from liphys.errors import ConfigError
from liphys.ops import ContinuousConv, Neighbors, radius_search, refine


@dataclass
class SceneBatch:
    """Scenes concatenated along the particle axis.

    ``counts``: fluid particles per scene; ``scene_index [N]`` the scene of each
    particle; ``offset [N, 3]`` its scene's shift; ``box, box_normals [M, 3]`` all
    scenes' boundary particles, already shifted; ``lo, hi [B, 3]`` each container's
    inner bounds (from its boundary particles); ``extra [N, C]`` per-particle inputs a
    model may use (viscosity and density for the Sys-ID baseline). ``body [N]``: each
    particle's fluid body (0, 1, ...; the scene files' ``body_index``), which of a
    probabilistic model's prior learners reads it (None: every particle body 0).
    ``shifts [B, 3]``: each scene's shift, the same as ``offset`` of its particles, and
    there for a scene of none.
    """

    counts: list[int]
    scene_index: torch.Tensor
    offset: torch.Tensor
    box: torch.Tensor
    box_normals: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    viscosity: torch.Tensor
    density: torch.Tensor
    shifts: torch.Tensor
    body: torch.Tensor | None = None

    @property
    def n_scenes(self) -> int:
        return len(self.counts)

    @classmethod
    def from_samples(
        cls, samples: list[dict], radius: float, device="cpu", crop: torch.Tensor | None = None
    ) -> SceneBatch:
        """From dataset items (``box``, ``box_normals``, ``viscosity``, ``density``) and
        their particle counts. ``crop`` (a list of ``[T, N, 3]`` position tensors, one per
        sample) keeps only boundary particles within reach of those positions, which is
        most of the work saved in training windows."""
        if not samples:
            raise ConfigError("a batch needs at least one scene")
        spans = [s["box"].max(0).values - s["box"].min(0).values for s in samples]
        spacing = float(max(float(sp[0]) for sp in spans)) + 4 * radius + 1.0
        counts, sidx, offs, boxes, normals, lo, hi = [], [], [], [], [], [], []
        for b, s in enumerate(samples):
            n = int(s["viscosity"].shape[0])
            box, nrm = s["box"].float(), s["box_normals"].float()
            lo.append(box.min(0).values)
            hi.append(box.max(0).values)
            if crop is not None and crop[b].numel():
                p = crop[b].reshape(-1, 3).float()
                reach = 2 * radius
                keep = ((box >= p.min(0).values - reach) & (box <= p.max(0).values + reach)).all(1)
                box, nrm = box[keep], nrm[keep]
            off = torch.tensor([b * spacing, 0.0, 0.0])
            counts.append(n)
            sidx.append(torch.full((n,), b, dtype=torch.long))
            offs.append(off.expand(n, 3))
            boxes.append(box + off)
            normals.append(nrm)
        return cls(
            counts=counts,
            scene_index=torch.cat(sidx).to(device),
            offset=torch.cat(offs).to(device),
            box=torch.cat(boxes).to(device),
            box_normals=torch.cat(normals).to(device),
            lo=torch.stack(lo).to(device),
            hi=torch.stack(hi).to(device),
            viscosity=torch.cat([s["viscosity"] for s in samples]).float().to(device),
            density=torch.cat([s["density"] for s in samples]).float().to(device),
            body=_bodies(samples, counts, device),
            shifts=torch.stack(
                [torch.tensor([b * spacing, 0.0, 0.0]) for b in range(len(samples))]
            ).to(device),
        )

    def split(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Per-scene pieces of a per-particle tensor ``[N, ...]``."""
        return list(torch.split(x, self.counts))

    def scene_mean(self, x: torch.Tensor) -> torch.Tensor:
        """Mean over each scene's particles of ``x [N, C]``, giving ``[B, C]``."""
        out = x.new_zeros(self.n_scenes, x.shape[1]).index_add(0, self.scene_index, x)
        n = torch.tensor(self.counts, dtype=x.dtype, device=x.device).clamp_min(1)
        return out / n[:, None]


def _bodies(samples: list[dict], counts: list[int], device) -> torch.Tensor | None:
    """The batch's ``body [N]`` from its samples' ``body_index`` (None where every particle
    is body 0, the one-fluid case, so that models that never read it pay nothing). A
    scene whose ``body_index`` does not match its particles (an item whose particles were
    replaced by hand) gets -1 there, which only a model that reads bodies refuses."""
    parts = []
    for s, n in zip(samples, counts, strict=True):
        b = torch.as_tensor(s["body_index"]).long() if "body_index" in s else torch.zeros(n)
        parts.append(b.long() if b.shape == (n,) else torch.full((n,), -1, dtype=torch.long))
    body = torch.cat(parts)
    return body.to(device) if body.numel() and bool((body != 0).any()) else None


@dataclass
class Neighbourhoods:
    """The two searches one network call needs: fluid-fluid (self excluded, as
    DeepLagrangianFluids ignores query points) and fluid-boundary."""

    fluid: Neighbors
    boundary: Neighbors

    @classmethod
    def search(cls, positions: torch.Tensor, batch: SceneBatch, radius: float) -> Neighbourhoods:
        q = positions + batch.offset
        return cls(
            radius_search(q, q, radius, exclude_self=True),
            radius_search(q, batch.box, radius),
        )


class VerletNeighbourhoods:
    """``Neighbourhoods.search`` for a rollout, from Verlet lists: both searches are
    done at ``radius + skin`` and kept while no fluid particle has moved more than half
    the skin since; every call refines them to ``radius`` (one pass over the kept
    pairs). The result equals a fresh search pair for pair, so a rollout is unchanged.

    It pays when the fluid moves less than the skin over several calls: a settling
    fluid, or the two networks of the probabilistic model within one step (the prior's
    search follows the transition's by one small correction). While the fluid moves
    too fast for a list to outlive its call, it searches at ``radius`` alone, and goes
    back to lists once a call's motion would have let one survive. ``searches`` and
    ``calls`` count the work done."""

    def __init__(self, batch: SceneBatch, radius: float, skin: float):
        if not skin > 0:
            raise ConfigError(f"the Verlet skin must be positive, got {skin}")
        self.batch, self.radius, self.skin = batch, float(radius), float(skin)
        self._ref: torch.Tensor | None = None  # positions the lists were searched at
        self._lists: Neighbourhoods | None = None
        self._skinned = False  # whether the lists have the skin
        self._served = 0  # calls the current lists have answered
        self.searches = self.calls = 0

    def _moved(self, q: torch.Tensor) -> float:
        """How far the farthest particle is from where the lists were searched, plus
        the float rounding of distances at these coordinates."""
        if self._ref is None or self._ref.shape != q.shape:
            return float("inf")
        if not q.numel():
            return 0.0
        moved = float(((q - self._ref) ** 2).sum(1).max()) ** 0.5
        return moved + 8 * float(torch.finfo(q.dtype).eps) * (1.0 + float(q.abs().max()))

    def search(self, positions: torch.Tensor) -> Neighbourhoods:
        q = (positions + self.batch.offset).detach()
        self.calls += 1
        moved = self._moved(q)
        if self._skinned and moved <= 0.5 * self.skin:
            self._served += 1
            return self._refined(q)
        # A new search: with the skin unless the last lists answered one call only.
        if self._lists is None:
            skinned = True
        elif self._skinned:
            skinned = self._served >= 2
        else:
            skinned = moved <= 0.5 * self.skin
        reach = self.radius + (self.skin if skinned else 0.0)
        lists = Neighbourhoods(
            radius_search(q, q, reach, exclude_self=True),
            radius_search(q, self.batch.box, reach),
        )
        self._ref, self._lists, self._skinned, self._served = q.clone(), lists, skinned, 1
        self.searches += 1
        return self._refined(q) if skinned else lists

    def _refined(self, q: torch.Tensor) -> Neighbourhoods:
        """The kept lists cut to the radius at positions ``q``."""
        return Neighbourhoods(
            refine(self._lists.fluid, q, q, self.radius),
            refine(self._lists.boundary, q, self.batch.box, self.radius),
        )


def remap_fluid_inputs(state: dict, columns: list[int | None]) -> dict:
    """A ``CConvNet`` state dict whose first layers (``conv0_fluid`` and ``dense0``) read
    ``len(columns)`` fluid input channels: new channel ``i`` takes the weights of old
    channel ``columns[i]``, or zero weights where that is ``None`` (an input the network
    starts by ignoring). Everything else is as given."""
    out = dict(state)
    w = state["conv0_fluid.weight"]  # [z, y, x, c_in, c_out]
    d = state["dense0.weight"]  # [c_out, c_in]
    w_new = w.new_zeros(*w.shape[:3], len(columns), w.shape[4])
    d_new = d.new_zeros(d.shape[0], len(columns))
    for i, j in enumerate(columns):
        if j is not None:
            w_new[..., i, :], d_new[:, i] = w[..., j, :], d[:, j]
    out["conv0_fluid.weight"], out["dense0.weight"] = w_new, d_new
    return out


def to_antisymmetric(state: dict, net: CConvNet) -> dict:
    """A ``CConvNet`` state dict made to fit ``net``: when ``net`` ends in an
    ``AntisymmetricConv`` and ``state`` in a CConv and dense block, the last block's
    kernel becomes its odd part (``anti.weight`` = K / 2, so W = (K - K flipped) / 2), its
    dense layer and bias go (the layer has neither) and the boundary map keeps ``net``'s
    initial weights. Any other state is returned as it is."""
    if getattr(net, "anti", None) is None:
        if any(k.startswith("anti.") for k in state):
            raise ConfigError(
                "the source network ends in an antisymmetric layer and this one does not; "
                "give --antisymmetric"
            )
        return state
    if "anti.weight" in state:
        return state
    last = len(net.convs)
    out = {k: v for k, v in state.items()
           if not k.startswith((f"convs.{last}.", f"denses.{last}."))}  # fmt: skip
    out["anti.weight"] = 0.5 * state[f"convs.{last}.weight"]
    for k, v in net.anti.box.state_dict().items():
        out[f"anti.box.{k}"] = v.detach().clone()
    return out


class CConvNet(nn.Module):
    """Fluid features ``[N, C_in]`` at positions ``[N, 3]`` to ``[N, channels[-1]]``.

    ``channels``: output width of each block (DeepLagrangianFluids: 32, 64, 64, 3).
    ``radius``: the neighbourhood, m (4.5 particle radii). ``activation``: applied to
    the input of every block after the first (``relu`` or ``tanh``).
    """

    def __init__(
        self,
        in_channels: int,
        channels: tuple[int, ...],
        radius: float,
        kernel_size: int = 4,
        activation: str = "relu",
        backend: str = "auto",
        antisymmetric: bool = False,
    ):
        """``antisymmetric``: the last block is ``AntisymmetricConv`` (DMCF's layer,
        momentum-conserving) instead of a CConv plus a dense layer."""
        super().__init__()
        if len(channels) < 2:
            raise ConfigError(f"a CConv network needs at least 2 blocks, got {channels}")
        if activation not in ("relu", "tanh"):
            raise ConfigError(f"activation must be relu or tanh, got {activation!r}")
        self.radius = float(radius)
        self.activation = activation

        def conv(cin, cout):
            return ContinuousConv(cin, cout, radius, kernel_size, backend=backend)

        c0 = channels[0]
        self.conv0_fluid = conv(in_channels, c0)
        self.conv0_box = conv(3, c0)
        self.dense0 = nn.Linear(in_channels, c0)
        self.convs = nn.ModuleList()
        self.denses = nn.ModuleList()
        prev = 3 * c0
        for c in channels[1 : len(channels) - int(antisymmetric)]:
            self.convs.append(conv(prev, c))
            self.denses.append(nn.Linear(prev, c))
            prev = c
        for d in [self.dense0, *self.denses]:
            nn.init.xavier_uniform_(d.weight)
            nn.init.zeros_(d.bias)
        self.anti = (
            AntisymmetricConv(prev, channels[-1], radius, kernel_size, backend)
            if antisymmetric
            else None
        )

    def forward(
        self,
        features: torch.Tensor,
        positions: torch.Tensor,
        batch: SceneBatch,
        nbh: Neighbourhoods,
    ) -> torch.Tensor:
        act = torch.tanh if self.activation == "tanh" else F.relu
        q = positions + batch.offset
        # Every fluid layer has the same kernel on the same pairs: interpolate once.
        fluid = self.conv0_fluid.geometry(q, q, nbh.fluid)
        box = self.conv0_box.geometry(batch.box, q, nbh.boundary)
        x = torch.cat(
            [
                self.conv0_box(batch.box_normals, batch.box, q, nbh.boundary, geometry=box),
                self.conv0_fluid(features, q, q, nbh.fluid, geometry=fluid),
                self.dense0(features),
            ],
            1,
        )
        for conv, dense in zip(self.convs, self.denses, strict=True):
            h = act(x)
            y = conv(h, q, q, nbh.fluid, geometry=fluid) + dense(h)
            x = y + x if y.shape == x.shape else y
        if self.anti is not None:
            x = self.anti(act(x), q, batch, nbh, fluid, box, act)
        return x


class AntisymmetricConv(nn.Module):
    """DMCF's antisymmetric continuous convolution (Prantl et al. 2022) as the last block:

        out_i = Σ_j (h_i + h_j) W(x_j - x_i),   W(-r) = -W(r),

    over the fluid neighbours j and the boundary particles b (whose features h_b are a
    learned map of their normals, ``box``). The kernel is a free grid K made odd,
    W = K - K flipped on every axis (the ball-to-cube mapping is odd, so the flipped
    grid is W(-r)). What j does to i is then minus what i does to j, so a fluid body no
    wall reaches gets corrections that sum to zero: its momentum is conserved by
    construction, and only walls (which do not move) can change it. No bias and no
    dense term, which would each break the symmetry. The sum splits into a CConv of the
    features, Σ_j W h_j, and h_i times the per-particle matrix Σ_j W, a CConv of the
    constant 1 (as DMCF computes it); both reuse the network's shared pair geometry."""

    def __init__(self, in_channels: int, out_channels: int, radius, kernel_size, backend):
        super().__init__()
        k = kernel_size
        self.weight = nn.Parameter(torch.empty(k, k, k, in_channels, out_channels))
        nn.init.uniform_(self.weight, -0.05, 0.05)
        self.box = nn.Linear(3, in_channels)
        # two weightless shells of the CConv op, given the odd kernel on each call
        self._feat = ContinuousConv(in_channels, out_channels, radius, k, bias=False,
                                    backend=backend)  # fmt: skip
        self._ones = ContinuousConv(1, in_channels * out_channels, radius, k, bias=False,
                                    backend=backend)  # fmt: skip
        for shell in (self._feat, self._ones):
            del shell.weight
            shell.weight = None

    def kernel(self) -> torch.Tensor:
        """The odd kernel grid ``[K_z, K_y, K_x, C_in, C_out]``."""
        return self.weight - self.weight.flip(0, 1, 2)

    def forward(self, h, q, batch: SceneBatch, nbh: Neighbourhoods, fluid, box, act):
        w = self.kernel()
        c_in, c_out = w.shape[3], w.shape[4]
        self._feat.weight = w
        self._ones.weight = w.reshape(*w.shape[:3], 1, c_in * c_out)
        hb = act(self.box(batch.box_normals))
        one_f, one_b = h.new_ones(h.shape[0], 1), h.new_ones(hb.shape[0], 1)
        out = self._feat(h, q, q, nbh.fluid, geometry=fluid) + self._feat(
            hb, batch.box, q, nbh.boundary, geometry=box
        )
        mats = self._ones(one_f, q, q, nbh.fluid, geometry=fluid) + self._ones(
            one_b, batch.box, q, nbh.boundary, geometry=box
        )
        self._feat.weight = self._ones.weight = None  # hold no graph between calls
        return out + torch.bmm(h[:, None, :], mats.view(-1, c_in, c_out))[:, 0]

"""Continuous convolution (Ummenhofer et al. 2020): a fused C++ path on the CPU and a
plain torch path (any device, and the readable reference) that compute the same numbers.

Semantics follow Open3D's ``ContinuousConv`` (the implementation used by
DeepLagrangianFluids and NeuroFluid), so weights move between the two:

* neighbours of output point q: input points j with |p_j - q| <= radius (inclusive);
  ``ignore_query_points`` drops j whose position equals q exactly;
* relative position (p_j - q) / radius is mapped from the unit ball to the cube
  [-0.5, 0.5]^3 (``ball_to_cube_volume_preserving``, or ``ball_to_cube_radial``);
* grid coordinate g = (u + 0.5) (K - 1) (``align_corners``), clamped to [0, K - 1],
  trilinear interpolation of the kernel ``weight[z, y, x, c_in, c_out]``;
* each pair is weighted by the window (1 - r^2 / radius^2)^3 (``window=True``) and,
  with ``normalize``, the sum is divided by the sum of the window weights;
* a bias is added.

Unlike Open3D, every step is differentiable: features, weights **and both point sets'
positions** get gradients (the neighbour set is held fixed, as it is almost everywhere).

The fused path (``liphys.ops._fused``) keeps 20 bytes per pair between forward and
backward (packed base cell, trilinear fractions, window) and forms the per-query cell
features one block of queries at a time, so its memory is that of the neighbour lists;
the position gradient comes from the mapping's analytic Jacobian in C++. The plain path
materialises the per-pair geometry and ``G [N, K^3 C_in]`` in torch for autograd.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from liphys.errors import ConfigError
from liphys.ops.neighbors import Neighbors, radius_search, row_splits

_EPS2 = 1e-12


def ball_to_cube_volume_preserving(p: torch.Tensor) -> torch.Tensor:
    """Map points of the unit ball ``[M, 3]`` to the cube [-0.5, 0.5]^3, volume-preserving."""
    x, y, z = p.unbind(-1)
    n2 = (p * p).sum(-1)
    n = torch.sqrt(n2.clamp_min(_EPS2))
    xy2 = x * x + y * y
    cap = 1.25 * z * z > xy2  # near the poles: map onto the z faces
    s_cap = torch.sqrt(3 * n / (n + z.abs()).clamp_min(1e-30))
    s_side = n / torch.sqrt(xy2.clamp_min(_EPS2))
    x1 = torch.where(cap, x * s_cap, x * s_side)
    y1 = torch.where(cap, y * s_cap, y * s_side)
    z1 = torch.where(cap, torch.copysign(n, z), 1.5 * z)
    zero = n2 < _EPS2
    x1, y1, z1 = (torch.where(zero, torch.zeros_like(v), v) for v in (x1, y1, z1))
    nxy2 = x1 * x1 + y1 * y1
    nxy = torch.sqrt(nxy2.clamp_min(_EPS2))
    y_small = y1.abs() <= x1.abs()
    safe_x = torch.where(x1.abs() > 0, x1, torch.ones_like(x1))
    safe_y = torch.where(y1.abs() > 0, y1, torch.ones_like(y1))
    tx = torch.copysign(nxy, x1)
    ty = torch.copysign(nxy, y1)
    four_pi = 4.0 / math.pi
    x2 = torch.where(y_small, tx, ty * four_pi * torch.atan(x1 / safe_y))
    y2 = torch.where(y_small, tx * four_pi * torch.atan(y1 / safe_x), ty)
    flat = nxy2 < _EPS2
    x2 = torch.where(flat, torch.zeros_like(x2), x2)
    y2 = torch.where(flat, torch.zeros_like(y2), y2)
    return 0.5 * torch.stack([x2, y2, z1], -1)


def ball_to_cube_radial(p: torch.Tensor) -> torch.Tensor:
    """Radial stretch of the unit ball onto the cube [-0.5, 0.5]^3."""
    m = p.abs().amax(-1, keepdim=True)
    n = torch.sqrt((p * p).sum(-1, keepdim=True).clamp_min(_EPS2))
    out = 0.5 * p * n / m.clamp_min(1e-8)
    return torch.where(m < 1e-8, torch.zeros_like(out), out)


_MAPPINGS = {
    "ball_to_cube_volume_preserving": ball_to_cube_volume_preserving,
    "ball_to_cube_radial": ball_to_cube_radial,
}


def window_poly6(r2: torch.Tensor) -> torch.Tensor:
    """(1 - r^2)^3 on [0, 1], with r^2 the squared distance over the radius squared."""
    return torch.clamp((1 - r2) ** 3, 0.0, 1.0)


class ContinuousConv(nn.Module):
    """Continuous convolution from ``in_channels`` to ``out_channels`` over a ball.

    ``forward(features [N_in, C_in], inp_positions [N_in, 3], out_positions [N_out, 3])``
    returns ``[N_out, C_out]``. ``radius`` is the ball's radius (Open3D's ``extents`` is
    its diameter). Pass ``neighbors`` (from ``radius_search(out, inp, radius)``) to
    reuse a search across layers. ``backend``: ``"fused"`` (C++ kernels, CPU),
    ``"plain"`` (torch ops, any device; the readable reference), ``"auto"`` (fused on
    the CPU when built, plain elsewhere) or ``"open3d"`` (Open3D's kernel on the same
    neighbours and weights: float32, no position gradient; needs the ``open3d`` extra).
    All compute the same numbers.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        radius: float,
        kernel_size: int | tuple[int, int, int] = 4,
        window: bool = True,
        normalize: bool = False,
        ignore_query_points: bool = False,
        bias: bool = True,
        align_corners: bool = True,
        mapping: str = "ball_to_cube_volume_preserving",
        backend: str = "auto",
    ):
        super().__init__()
        if backend not in ("auto", "fused", "plain", "open3d"):
            raise ConfigError(f"unknown backend {backend!r}; use auto, fused, plain or open3d")
        self.backend = backend
        if not radius > 0:
            raise ConfigError(f"radius must be positive, got {radius}")
        if mapping not in _MAPPINGS:
            raise ConfigError(f"unknown mapping {mapping!r}; use one of {sorted(_MAPPINGS)}")
        if not align_corners:
            raise ConfigError("only align_corners=True is implemented")
        k = (kernel_size,) * 3 if isinstance(kernel_size, int) else tuple(kernel_size)
        self.kernel_size = k  # (K_x, K_y, K_z)
        self.radius = float(radius)
        self.window = window
        self.normalize = normalize
        self.ignore_query_points = ignore_query_points
        self.mapping = mapping
        self.inference_block_pairs = 1 << 17
        """Plain path: pairs per block of queries when no gradient is needed (bounds
        memory). The fused path always works in blocks."""
        self.contraction = "auto"
        """Fused path: ``scatter`` (cell features per query, then one GEMM per block),
        ``gather`` (features times weights per input point, then a gather per pair: less
        work when C_out is much below C_in) or ``auto`` (gather for narrow outputs)."""
        # Stored as Open3D stores it: [K_z, K_y, K_x, C_in, C_out].
        self.weight = nn.Parameter(torch.empty(k[2], k[1], k[0], in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.uniform_(self.weight, -0.05, 0.05)

    def _use_fused(self, x: torch.Tensor) -> bool:
        if self.backend == "plain" or x.device.type != "cpu":
            return False
        from liphys.ops import _fused

        if self.backend == "fused" and not _fused.available():
            raise ConfigError("the fused CConv kernels could not be built; see the warning")
        return _fused.available()

    def _gather(self, c_in: int) -> bool:
        """Whether the fused contraction runs output-first (narrow outputs)."""
        if self.contraction != "auto":
            return self.contraction == "gather"
        c_out = self.weight.shape[4]
        return c_out <= 16 and 4 * c_out <= c_in

    def _forward_open3d(self, features, inp_positions, out_positions, q, j, rel):
        """Open3D's own kernel on liphys's neighbour lists (float32; no position gradient)."""
        try:
            import open3d.ml.torch as ml3d
        except Exception as e:  # noqa: BLE001 - any import failure means "not installed"
            raise ConfigError(
                f"backend 'open3d' needs open3d-cpu==0.20.0 with torch 2.13 ({e}); "
                "install the extra: pip install -e '.[open3d]'"
            ) from e
        if features.dtype != torch.float32:
            raise ConfigError("Open3D's ContinuousConv runs in float32 only")
        n_out = out_positions.shape[0]
        imp = self._importance(rel.detach()) if self.window else torch.zeros(0)
        out = ml3d.ops.continuous_conv(
            self.weight,
            out_positions.detach(),
            extents=torch.tensor([[2 * self.radius]]),
            offset=torch.zeros(3),
            inp_positions=inp_positions.detach(),
            inp_features=features,
            inp_importance=torch.zeros(0),
            neighbors_index=j.to(torch.int32),
            neighbors_importance=imp,
            neighbors_row_splits=row_splits(q, n_out),
            align_corners=True,
            coordinate_mapping=self.mapping,
            normalize=self.normalize,
            interpolation="linear",
        )
        return out + self.bias if self.bias is not None else out

    def _importance(self, rel: torch.Tensor) -> torch.Tensor | None:
        """Per-pair weight: the window (or 1 when only normalising), None if unused."""
        if not (self.window or self.normalize):
            return None
        r2 = (rel * rel).sum(1) / self.radius**2
        return window_poly6(r2) if self.window else torch.ones_like(r2)

    def neighbors(self, inp_positions: torch.Tensor, out_positions: torch.Tensor) -> Neighbors:
        return radius_search(out_positions, inp_positions, self.radius)

    def geometry_key(self) -> tuple:
        """What a shared ``PairGeometry`` must agree on."""
        return (
            self.kernel_size,
            self.radius,
            self.mapping,
            self.window,
            self.normalize,
            self.ignore_query_points,
        )

    def geometry(
        self,
        inp_positions: torch.Tensor,
        out_positions: torch.Tensor,
        neighbors: Neighbors | None = None,
    ) -> PairGeometry:
        """The per-pair cells and weights of a neighbourhood. Layers with the same
        ``geometry_key`` (kernel, radius, mapping, window) on the same points can share
        one: a network computes it once instead of once per layer. Differentiable with
        respect to both point sets."""
        nb = neighbors if neighbors is not None else self.neighbors(inp_positions, out_positions)
        if self._use_fused(out_positions):
            return self._fused_geometry(inp_positions, out_positions, nb)
        q, j, rel = self._relative(inp_positions, out_positions, nb.query_index, nb.point_index)
        return self._pair_geometry(q, j, rel, out_positions.shape[0])

    def _fused_geometry(self, inp_positions, out_positions, nb: Neighbors) -> FusedGeometry:
        from liphys.ops import _fused

        if inp_positions.dtype != out_positions.dtype:
            raise ConfigError("input and output positions must have the same dtype")
        params = (
            list(self.kernel_size),
            self.radius,
            _fused.MAPPINGS[self.mapping],
            self.window,
            self.ignore_query_points,
        )
        cell, frac, imp = _fused.Geometry.apply(
            inp_positions, out_positions, nb.point_index, nb.row_splits, params
        )
        return FusedGeometry(nb, cell, frac, imp, out_positions.shape[0], self.geometry_key())

    def _relative(self, inp_positions, out_positions, q, j):
        """The pairs (q, j) with their relative positions (neighbour minus query,
        ``[M, 3]``), without coordinate-equal pairs when ``ignore_query_points``."""
        rel = inp_positions[j] - out_positions[q]
        if self.ignore_query_points:
            keep = ~(rel.detach() == 0).all(1)
            q, j, rel = q[keep], j[keep], rel[keep]
        return q, j, rel

    def forward(
        self,
        features: torch.Tensor,
        inp_positions: torch.Tensor,
        out_positions: torch.Tensor,
        neighbors: Neighbors | None = None,
        geometry: PairGeometry | None = None,
    ) -> torch.Tensor:
        if features.ndim != 2 or features.shape[0] != inp_positions.shape[0]:
            raise ConfigError(
                f"features {tuple(features.shape)} must be [N_in, C_in] with N_in = "
                f"{inp_positions.shape[0]} input points"
            )
        if features.shape[1] != self.weight.shape[3]:
            raise ConfigError(
                f"features have {features.shape[1]} channels, the layer expects "
                f"{self.weight.shape[3]}"
            )
        n_out = out_positions.shape[0]
        nb = neighbors
        if nb is None and (geometry is None or self.backend == "open3d"):
            nb = self.neighbors(inp_positions, out_positions)
        if self.backend == "open3d":
            q, j, rel = self._relative(inp_positions, out_positions, nb.query_index, nb.point_index)
            return self._forward_open3d(features, inp_positions, out_positions, q, j, rel)
        fused = self._use_fused(features)
        if geometry is not None:
            if geometry.key != self.geometry_key() or geometry.n_out != n_out:
                raise ConfigError(
                    "a shared PairGeometry must come from a layer of the same "
                    "kernel, radius, mapping and window, on the same points"
                )
            if fused != isinstance(geometry, FusedGeometry):
                raise ConfigError(
                    "a shared geometry must come from a layer of the same backend, on "
                    "the same device"
                )
            if fused:
                return self._contract_fused(features, geometry)
            return self._contract_blocks(features, geometry)
        if fused:
            geo = self._fused_geometry(inp_positions, out_positions, nb)
            return self._contract_fused(features, geo)
        tensors = (features, inp_positions, out_positions, self.weight)
        if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
            return self._contract(features, self.geometry(inp_positions, out_positions, nb))
        # Without autograd, blocks of queries keep the per-pair temporaries bounded.
        q, j = nb.query_index, nb.point_index
        out = features.new_empty(n_out, self.weight.shape[4])
        for s, e, a, b in _blocks(row_splits(q, n_out), self.inference_block_pairs):
            qb, jb, rel = self._relative(inp_positions, out_positions, q[a:b], j[a:b])
            out[s:e] = self._contract(features, self._pair_geometry(qb - s, jb, rel, e - s))
        return out

    def _contract_blocks(self, features, geo: PairGeometry) -> torch.Tensor:
        """``_contract`` on a shared geometry, in blocks of queries when no gradient is
        needed (the grid ``[N_out, K^3, C_in]`` is the big temporary)."""
        needs_grad = torch.is_grad_enabled() and (
            features.requires_grad or self.weight.requires_grad or geo.w.requires_grad
        )
        if needs_grad:
            return self._contract(features, geo)
        out = features.new_empty(geo.n_out, self.weight.shape[4])
        for s, e, a, b in _blocks(geo.splits(), self.inference_block_pairs):
            out[s:e] = self._contract(features, geo.block(s, e, a, b))
        return out

    def _pair_geometry(self, q, j, rel, n_out) -> PairGeometry:
        """Cells and trilinear-times-window weights of the pairs (q, j) at ``rel``."""
        kx, ky, kz = self.kernel_size
        u = _MAPPINGS[self.mapping](rel / self.radius)
        size = torch.tensor([kx, ky, kz], dtype=u.dtype, device=u.device)
        g = ((u + 0.5) * (size - 1)).clamp(min=torch.zeros_like(size), max=size - 1)
        i0 = torch.floor(g.detach()).long()
        i0 = torch.minimum(i0, (size - 1).long())
        i1 = torch.minimum(i0 + 1, (size - 1).long())
        a = (g - i0.to(g.dtype)).clamp(0.0, 1.0)
        imp = self._importance(rel)
        # Per pair and corner: the cell index and its weight (trilinear x window).
        corners = []
        for cz in (0, 1):
            iz, wz = (i1[:, 2], a[:, 2]) if cz else (i0[:, 2], 1 - a[:, 2])
            for cy in (0, 1):
                iy, wy = (i1[:, 1], a[:, 1]) if cy else (i0[:, 1], 1 - a[:, 1])
                for cx in (0, 1):
                    ix, wx = (i1[:, 0], a[:, 0]) if cx else (i0[:, 0], 1 - a[:, 0])
                    corners.append(((iz * ky + iy) * kx + ix, wx * wy * wz))
        cells = torch.stack([c for c, _ in corners], 1)  # [M, 8]
        w = torch.stack([wt for _, wt in corners], 1)  # [M, 8]
        if self.window:
            w = w * imp[:, None]
        return PairGeometry(q, j, cells, w, imp, n_out, self.geometry_key())

    def _contract_fused(self, features, geo: FusedGeometry) -> torch.Tensor:
        """The fused contraction (C++, blocks of queries) plus normalisation and bias."""
        from liphys.ops import _fused

        kx, ky, kz = self.kernel_size
        c_in, c_out = features.shape[1], self.weight.shape[4]
        weight = self.weight.reshape(kx * ky * kz * c_in, c_out).to(features.dtype)
        _fused.gemm_bf16(_fused.bf16_wanted(features))
        out = _fused.Contract.apply(
            features,
            weight,
            geo.frac.to(features.dtype),
            geo.imp.to(features.dtype),
            geo.cell,
            geo.j,
            geo.row_splits,
            [kx, ky, kz],
            self._gather(c_in),
        )
        if self.normalize:
            norm = out.new_zeros(geo.n_out).index_add(0, geo.q, geo.imp.to(out.dtype))
            out = out / torch.where(norm > 0, norm, torch.ones_like(norm))[:, None]
        if self.bias is not None:
            out = out + self.bias
        return out

    def _contract(self, features, geo: PairGeometry) -> torch.Tensor:
        """``n_out`` output rows: scatter features into kernel cells, then one GEMM."""
        c_out = self.weight.shape[4]
        kx, ky, kz = self.kernel_size
        k3 = kx * ky * kz
        c_in = features.shape[1]
        q, j, cells, n_out = geo.q, geo.j, geo.cells, geo.n_out
        weight = self.weight.reshape(k3 * c_in, c_out)
        fj = features[j]
        grid = features.new_zeros(n_out * k3, c_in)
        for c in range(8):
            grid = grid.index_add(0, q * k3 + cells[:, c], fj * geo.w[:, c, None])
        out = grid.view(n_out, k3 * c_in) @ weight
        if self.normalize:
            norm = out.new_zeros(n_out).index_add(0, q, geo.imp)
            out = out / torch.where(norm > 0, norm, torch.ones_like(norm))[:, None]
        if self.bias is not None:
            out = out + self.bias
        return out


def _blocks(splits: torch.Tensor, max_pairs: int):
    """Query ranges [s, e) holding about ``max_pairs`` pairs each, with their pair range."""
    n_out = splits.shape[0] - 1
    s = 0
    while s < n_out:
        limit = splits[s] + max_pairs
        e = int(torch.searchsorted(splits, limit, right=True)) - 1
        e = min(max(e, s + 1), n_out)
        yield s, e, int(splits[s]), int(splits[e])
        s = e


class PairGeometry:
    """Pairs ``q, j [M]`` (sorted by query), their kernel ``cells [M, 8]``, corner weights
    ``w [M, 8]`` (trilinear times window) and window ``imp [M]``, for ``n_out`` queries.
    Made by ``ContinuousConv.geometry``; ``key`` names the layers that may share it."""

    def __init__(self, q, j, cells, w, imp, n_out: int, key: tuple):
        self.q, self.j, self.cells, self.w, self.imp = q, j, cells, w, imp
        self.n_out, self.key = n_out, key
        self._splits = None

    def splits(self) -> torch.Tensor:
        if self._splits is None:
            self._splits = row_splits(self.q, self.n_out)
        return self._splits

    def block(self, s: int, e: int, a: int, b: int) -> PairGeometry:
        """Queries [s, e) whose pairs are [a, b), renumbered from 0."""
        imp = None if self.imp is None else self.imp[a:b]
        return PairGeometry(
            self.q[a:b] - s, self.j[a:b], self.cells[a:b], self.w[a:b], imp, e - s, self.key
        )


class FusedGeometry:
    """The fused path's pair geometry: the neighbour lists, each pair's packed base
    ``cell [M] int32``, trilinear fractions ``frac [M, 3]`` and window ``imp [M]`` (0 for
    a pair dropped by ``ignore_query_points``), for ``n_out`` queries; ``key`` names
    the layers that may share it. Differentiable in the positions it came from."""

    def __init__(self, nb: Neighbors, cell, frac, imp, n_out: int, key: tuple):
        self.q, self.j, self.row_splits = nb.query_index, nb.point_index, nb.row_splits
        self.cell, self.frac, self.imp = cell, frac, imp
        self.n_out, self.key = n_out, key

"""Fixed-radius neighbour search on a uniform grid, in torch.

Points are binned into cells of the search radius, so every neighbour of a query lies
in the 27 cells around the query's cell. Cell coordinates are compressed per axis
(rank among the occupied values), which keeps the linear cell key below N^3 however far
apart the points are. Queries are processed in chunks to bound memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from liphys.errors import ConfigError

_OFFSETS = torch.tensor(
    [[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=torch.long
)


@dataclass
class Neighbors:
    """All pairs (query i, point j) with |q_i - p_j| <= radius, sorted by (i, j).

    ``query_index, point_index [M] int64``: ready for ``gather`` / ``index_add_``.
    ``row_splits [Q + 1] int64``: the pairs of query i are ``row_splits[i]:row_splits[i+1]``.
    """

    query_index: torch.Tensor
    point_index: torch.Tensor
    row_splits: torch.Tensor

    def __len__(self) -> int:
        return int(self.query_index.numel())

    def counts(self) -> torch.Tensor:
        """Neighbours per query, ``[Q]``."""
        return self.row_splits[1:] - self.row_splits[:-1]


def _check(queries: torch.Tensor, points: torch.Tensor, radius: float) -> None:
    for name, x in (("queries", queries), ("points", points)):
        if x.ndim != 2 or x.shape[1] != 3:
            raise ConfigError(f"{name} must have shape [N, 3], got {tuple(x.shape)}")
        if x.is_floating_point() and x.numel() and not torch.isfinite(x).all():
            raise ConfigError(f"{name} contain NaN or inf")
    if queries.device != points.device:
        raise ConfigError(f"queries on {queries.device} but points on {points.device}")
    if not (float(radius) > 0):
        raise ConfigError(f"radius must be positive, got {radius}")


def row_splits(sorted_index: torch.Tensor, n: int) -> torch.Tensor:
    """CSR row splits ``[n + 1]`` of an index sorted ascending (values in [0, n))."""
    out = torch.zeros(n + 1, dtype=torch.long, device=sorted_index.device)
    out[1:] = torch.cumsum(torch.bincount(sorted_index, minlength=n), 0)
    return out


def _finish(qi: torch.Tensor, pj: torch.Tensor, n_q: int, n_p: int) -> Neighbors:
    order = torch.argsort(qi * max(n_p, 1) + pj)
    qi, pj = qi[order], pj[order]
    return Neighbors(qi, pj, row_splits(qi, n_q))


def _empty(n_q: int, device) -> Neighbors:
    e = torch.zeros(0, dtype=torch.long, device=device)
    return Neighbors(e, e.clone(), torch.zeros(n_q + 1, dtype=torch.long, device=device))


@torch.no_grad()
def refine(
    candidates: Neighbors, queries: torch.Tensor, points: torch.Tensor, radius: float
) -> Neighbors:
    """The pairs of ``candidates`` (a search at a larger radius) within ``radius`` of
    ``queries`` and ``points`` now, in the same order. When no query or point has moved
    more than half the difference of the radii since the candidates were searched, this
    is exactly ``radius_search(queries, points, radius)``: the Verlet-list shortcut of a
    rollout. Distances are decided in the inputs' dtype, as in the search."""
    _check(queries, points, radius)
    n_q = queries.shape[0]
    if candidates.row_splits.shape[0] != n_q + 1:
        raise ConfigError(
            f"the candidate list has {candidates.row_splits.shape[0] - 1} queries, not {n_q}"
        )
    if queries.device.type == "cpu":
        from liphys.ops import _fused

        if _fused.available():
            qi, pj, splits = _fused.module().refine_pairs(
                queries.detach().contiguous(),
                points.detach().to(queries.dtype).contiguous(),
                candidates.point_index,
                candidates.row_splits,
                float(radius),
            )
            return Neighbors(qi, pj, splits)
    q, j = candidates.query_index, candidates.point_index
    d = queries.detach()[q] - points.detach().to(queries.dtype)[j]
    keep = (d * d).sum(1) <= float(radius) ** 2
    q, j = q[keep], j[keep]
    return Neighbors(q, j, row_splits(q, n_q))


@torch.no_grad()
def radius_search(
    queries: torch.Tensor,
    points: torch.Tensor,
    radius: float,
    exclude_self: bool = False,
    backend: str = "auto",
    chunk: int = 32768,
) -> Neighbors:
    """Every point within ``radius`` of each query (inclusive), with no neighbour cap.

    ``queries [Q, 3]``, ``points [P, 3]`` on one device. ``exclude_self`` drops the pairs
    (i, i): use it when queries and points are the same set. ``backend``: ``"fused"``
    (the C++ cell list of ``liphys.ops._fused``, CPU), ``"grid"`` (torch, any device),
    ``"kdtree"`` (scipy, CPU) or ``"auto"`` (fused on the CPU when built, else kdtree;
    grid elsewhere). Both give exactly the pairs of ``radius_search_brute_force``: distances
    are decided in the inputs' dtype.
    """
    _check(queries, points, radius)
    if backend not in ("auto", "fused", "grid", "kdtree", "open3d"):
        raise ConfigError(f"unknown backend {backend!r}; use auto, fused, grid, kdtree or open3d")
    device = points.device
    n_q, n_p = queries.shape[0], points.shape[0]
    if n_q == 0 or n_p == 0:
        return _empty(n_q, device)
    if backend == "fused" or (backend == "auto" and device.type == "cpu"):
        from liphys.ops import _fused

        if device.type == "cpu" and _fused.available():
            p = points.detach().to(queries.dtype).contiguous()
            qi, pj, splits = _fused.module().radius_search(
                queries.detach().contiguous(), p, float(radius), exclude_self
            )
            return Neighbors(qi, pj, splits)
        if backend == "fused":
            raise ConfigError("the fused kernels run on the CPU and must be built; see warning")
        backend = "kdtree" if device.type == "cpu" else "grid"
    if backend == "kdtree":
        return _kdtree(queries.detach(), points.detach(), float(radius), exclude_self)
    if backend == "open3d":
        return _open3d(queries.detach(), points.detach(), float(radius), exclude_self)
    q = queries.detach()
    p = points.detach().to(q.dtype)
    origin = torch.minimum(p.min(0).values, q.min(0).values)
    cell_p = torch.floor((p - origin) / radius).long()
    cell_q = torch.floor((q - origin) / radius).long()
    axes = [torch.unique(cell_p[:, a]) for a in range(3)]  # sorted occupied coordinates
    dims = [len(u) for u in axes]
    comp = torch.stack(
        [torch.searchsorted(axes[a], cell_p[:, a].contiguous()) for a in range(3)], 1
    )
    key_p = (comp[:, 0] * dims[1] + comp[:, 1]) * dims[2] + comp[:, 2]
    order = torch.argsort(key_p)
    skey = key_p[order]
    r2 = float(radius) ** 2
    offsets = _OFFSETS.to(device)
    out_q, out_p = [], []
    for s in range(0, n_q, chunk):
        cq = cell_q[s : s + chunk]  # [C, 3]
        target = cq[:, None, :] + offsets[None]  # [C, 27, 3]
        valid = torch.ones(target.shape[:2], dtype=torch.bool, device=device)
        idx = []
        for a in range(3):
            i = torch.searchsorted(axes[a], target[..., a].contiguous())
            i_c = i.clamp(max=dims[a] - 1)
            valid &= (i < dims[a]) & (axes[a][i_c] == target[..., a])
            idx.append(i_c)
        key = (idx[0] * dims[1] + idx[1]) * dims[2] + idx[2]
        start = torch.searchsorted(skey, key)
        end = torch.searchsorted(skey, key, right=True)
        n = torch.where(valid, end - start, torch.zeros_like(start)).reshape(-1)
        total = int(n.sum())
        if total == 0:
            continue
        group = torch.repeat_interleave(torch.arange(n.numel(), device=device), n)
        first = torch.cumsum(n, 0) - n
        local = torch.arange(total, device=device) - first[group]
        cand = order[start.reshape(-1)[group] + local]
        qi = group // 27 + s
        d2 = ((q[qi] - p[cand]) ** 2).sum(1)
        keep = d2 <= r2
        if exclude_self:
            keep &= qi != cand
        out_q.append(qi[keep])
        out_p.append(cand[keep])
    if not out_q:
        return _empty(n_q, device)
    return _finish(torch.cat(out_q), torch.cat(out_p), n_q, n_p)


def _kdtree(q: torch.Tensor, p: torch.Tensor, radius: float, exclude_self: bool) -> Neighbors:
    import numpy as np
    from scipy.spatial import cKDTree

    if q.device.type != "cpu":
        raise ConfigError("the kdtree backend runs on the CPU; use backend='grid' on CUDA")
    p = p.to(q.dtype)
    # Search a hair wider in float64, then decide each pair exactly as the reference does.
    wide = radius * (1 + 1e-5) + 1e-12
    tree_p = cKDTree(p.numpy().astype(np.float64))
    if q.data_ptr() == p.data_ptr() and q.shape == p.shape:
        pairs = torch.from_numpy(tree_p.query_pairs(wide, output_type="ndarray").astype(np.int64))
        i = torch.cat([pairs[:, 0], pairs[:, 1], torch.arange(len(p))])
        j = torch.cat([pairs[:, 1], pairs[:, 0], torch.arange(len(p))])
    else:
        tree_q = cKDTree(q.numpy().astype(np.float64))
        m = tree_q.sparse_distance_matrix(tree_p, wide, output_type="ndarray")
        i = torch.from_numpy(m["i"].astype(np.int64))
        j = torch.from_numpy(m["j"].astype(np.int64))
    keep = ((q[i] - p[j]) ** 2).sum(1) <= radius**2
    if exclude_self:
        keep &= i != j
    return _finish(i[keep], j[keep], len(q), len(p))


def _open3d(q: torch.Tensor, p: torch.Tensor, radius: float, exclude_self: bool) -> Neighbors:
    try:
        import open3d.ml.torch as ml3d
    except Exception as e:  # noqa: BLE001 - any import failure means "not installed"
        raise ConfigError(f"backend 'open3d' needs the open3d extra ({e})") from e
    if q.dtype != torch.float32:
        raise ConfigError("Open3D's FixedRadiusSearch runs in float32 only")
    res = ml3d.layers.FixedRadiusSearch(return_distances=False)(
        p.contiguous(), q.contiguous(), radius
    )
    j = res.neighbors_index.long()
    i = torch.repeat_interleave(torch.arange(len(q)), torch.diff(res.neighbors_row_splits))
    keep = i != j if exclude_self else torch.ones_like(i, dtype=torch.bool)
    return _finish(i[keep], j[keep], len(q), len(p))


@torch.no_grad()
def radius_search_brute_force(
    queries: torch.Tensor, points: torch.Tensor, radius: float, exclude_self: bool = False
) -> Neighbors:
    """All-pairs reference of ``radius_search`` (O(Q P) memory: small inputs only)."""
    _check(queries, points, radius)
    n_q, n_p = queries.shape[0], points.shape[0]
    if n_q == 0 or n_p == 0:
        return _empty(n_q, points.device)
    d2 = ((queries[:, None, :] - points[None, :, :].to(queries.dtype)) ** 2).sum(-1)
    mask = d2 <= float(radius) ** 2
    if exclude_self:
        mask &= ~torch.eye(n_q, n_p, dtype=torch.bool, device=points.device)
    qi, pj = torch.nonzero(mask, as_tuple=True)
    return _finish(qi, pj, n_q, n_p)


BALL_QUERY_BACKENDS = ("fused", "sort", "plain")


def ball_query(
    points: torch.Tensor, particles: torch.Tensor, radius: float, k: int, backend: str = "fused"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest particles within ``radius`` of each point.

    Returns ``index [Q, k]`` (0 where padded) and ``mask [Q, k]``, nearest first (ties:
    lower index first). ``fused``: on the CPU, the C++ cell-list kernel of
    ``liphys.ops`` keeps each point's nearest ``k`` as it visits the cells; elsewhere,
    ``sort``: every pair from ``radius_search`` (the torch grid on CUDA) and one sort.
    ``plain`` (the baseline): all distances in chunks, then ``topk``.
    """
    _check(points, particles, radius)
    q = points.shape[0]
    dev = points.device
    index = torch.zeros(q, k, dtype=torch.long, device=dev)
    mask = torch.zeros(q, k, dtype=torch.bool, device=dev)
    if q == 0 or particles.shape[0] == 0:
        return index, mask
    pts, par = points.detach(), particles.detach().to(points.dtype)
    if backend == "plain":
        kk = min(k, par.shape[0])
        step = max(1, 4_000_000 // par.shape[0])
        for s in range(0, q, step):
            d2 = torch.cdist(
                pts[s : s + step], par, compute_mode="donot_use_mm_for_euclid_dist"
            ).square()
            dk, ik = torch.topk(d2, kk, dim=1, largest=False)
            index[s : s + step, :kk] = ik
            mask[s : s + step, :kk] = dk <= radius * radius
        return index, mask
    if backend not in BALL_QUERY_BACKENDS:
        raise ConfigError(f"unknown ball query {backend!r}; use {', '.join(BALL_QUERY_BACKENDS)}")
    if backend == "fused" and dev.type == "cpu":
        from liphys.ops import _fused

        if _fused.available():
            index, count = _fused.module().knn_radius(
                pts.contiguous(), par.contiguous(), float(radius), int(k)
            )
            return index, torch.arange(k) < count[:, None]
    # "sort" (and "fused" off the CPU): every pair from the radius search, then one sort.
    nb = radius_search(pts, par, radius, backend="auto")
    if len(nb) == 0:
        return index, mask
    qi, pj = nb.query_index, nb.point_index
    d2 = (pts[qi] - par[pj]).square().sum(-1)
    # Sort the pairs by (query, distance): within a query, distances are < radius^2 + 1.
    key = qi.to(torch.float64) * (radius * radius + 1.0) + d2.to(torch.float64)
    order = torch.argsort(key, stable=True)  # pairs come sorted by point: ties keep it
    qi, pj = qi[order], pj[order]
    rank = torch.arange(len(qi), device=dev) - nb.row_splits[qi]
    keep = rank < k
    index[qi[keep], rank[keep]] = pj[keep]
    mask[qi[keep], rank[keep]] = True
    return index, mask

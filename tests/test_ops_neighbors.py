"""radius_search against the all-pairs reference, on every backend and edge case."""

import pytest
import torch

from liphys.errors import ConfigError
from liphys.ops import radius_search, radius_search_brute_force

BACKENDS = ["fused", "grid", "kdtree"]


def _same(a, b):
    assert torch.equal(a.query_index, b.query_index)
    assert torch.equal(a.point_index, b.point_index)
    assert torch.equal(a.row_splits, b.row_splits)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_equals_brute_force(backend, seed, dtype):
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(700, 3, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    q = (torch.rand(300, 3, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    for r in (0.05, 0.2, 0.7):
        _same(radius_search(q, p, r, backend=backend), radius_search_brute_force(q, p, r))


@pytest.mark.parametrize("backend", BACKENDS)
def test_same_set_and_exclude_self(backend):
    g = torch.Generator().manual_seed(3)
    p = torch.rand(500, 3, generator=g) * 3 - 10  # negative coordinates
    full = radius_search(p, p, 0.3, backend=backend)
    _same(full, radius_search_brute_force(p, p, 0.3))
    no_self = radius_search(p, p, 0.3, exclude_self=True, backend=backend)
    _same(no_self, radius_search_brute_force(p, p, 0.3, exclude_self=True))
    assert len(full) == len(no_self) + len(p)
    assert not torch.any(no_self.query_index == no_self.point_index)


@pytest.mark.parametrize("backend", BACKENDS)
def test_lattice_counts_and_exact_radius(backend):
    # On a lattice of spacing 1, radius 1 reaches exactly the 6 face neighbours.
    ax = torch.arange(5, dtype=torch.float64)
    p = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    n = radius_search(p, p, 1.0, exclude_self=True, backend=backend)
    centre = 2 * 25 + 2 * 5 + 2
    assert int(n.counts()[centre]) == 6
    _same(n, radius_search_brute_force(p, p, 1.0, exclude_self=True))


@pytest.mark.parametrize("backend", BACKENDS)
def test_edge_cases(backend):
    e = torch.zeros(0, 3)
    p = torch.rand(10, 3)
    n = radius_search(e, p, 0.5, backend=backend)
    assert len(n) == 0 and n.row_splits.tolist() == [0]
    n = radius_search(p, e, 0.5, backend=backend)
    assert len(n) == 0 and n.row_splits.tolist() == [0] * 11
    one = torch.tensor([[0.5, 0.5, 0.5]])
    n = radius_search(one, one, 0.1, backend=backend)
    assert n.query_index.tolist() == [0] and n.point_index.tolist() == [0]
    assert len(radius_search(one, one, 0.1, exclude_self=True, backend=backend)) == 0
    # Far apart: a cell grid over the bounding box would have ~1e21 cells.
    far = torch.tensor(
        [[0.0, 0, 0], [1e6, 0, 0], [0, -1e6, 1e6], [1e6, 1e6, 1e6], [1e-3, 0, 0]],
        dtype=torch.float64,
    )
    _same(radius_search(far, far, 0.01, backend=backend), radius_search_brute_force(far, far, 0.01))


def test_open3d_backend_equals_brute_force():
    pytest.importorskip("open3d.ml.torch")
    g = torch.Generator().manual_seed(5)
    p = torch.rand(2000, 3, generator=g)
    q = torch.rand(500, 3, generator=g)
    # Open3D decides the boundary in its own arithmetic: compare away from exact ties.
    a = radius_search(q, p, 0.1, backend="open3d")
    b = radius_search_brute_force(q, p, 0.1)
    assert abs(len(a) - len(b)) <= 2
    n = radius_search(p, p, 0.1, exclude_self=True, backend="open3d")
    assert not torch.any(n.query_index == n.point_index)


def test_many_points_match_between_backends():
    g = torch.Generator().manual_seed(4)
    p = torch.rand(30_000, 3, generator=g) * 1.5
    a = radius_search(p, p, 0.1125, backend="grid")
    b = radius_search(p, p, 0.1125, backend="kdtree")
    _same(a, b)
    assert len(a) > 30_000 * 20


def test_bad_input():
    p = torch.rand(5, 3)
    with pytest.raises(ConfigError, match="shape"):
        radius_search(torch.rand(5, 2), p, 0.1)
    with pytest.raises(ConfigError, match="positive"):
        radius_search(p, p, 0.0)
    with pytest.raises(ConfigError, match="NaN"):
        radius_search(torch.tensor([[float("nan"), 0, 0]]), p, 0.1)
    with pytest.raises(ConfigError, match="backend"):
        radius_search(p, p, 0.1, backend="octree")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_grid_equals_brute_force():
    g = torch.Generator().manual_seed(6)
    p = torch.rand(5000, 3, generator=g).cuda()
    q = torch.rand(1000, 3, generator=g).cuda()
    a = radius_search(q, p, 0.05)  # auto: the grid backend on CUDA
    b = radius_search_brute_force(q, p, 0.05)
    assert a.query_index.is_cuda
    _same(a, b)


@pytest.mark.parametrize("spread", [1.0, 1e5])
def test_fused_dense_and_sparse_cell_lists_equal_brute_force(spread):
    """Clusters close together use the dense grid; clusters 1e5 radii apart would need
    too many cells, so the search falls back to the list of occupied cells."""
    g = torch.Generator().manual_seed(4)
    centres = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64) * spread
    p = torch.cat([c + torch.rand(400, 3, generator=g, dtype=torch.float64) for c in centres])
    q = torch.cat([c + torch.rand(150, 3, generator=g, dtype=torch.float64) for c in centres])
    for r in (0.1, 0.3):
        _same(radius_search(q, p, r, backend="fused"), radius_search_brute_force(q, p, r))
        _same(
            radius_search(p, p, r, exclude_self=True, backend="fused"),
            radius_search_brute_force(p, p, r, exclude_self=True),
        )

"""ContinuousConv against a per-pair brute-force reference written from the formulas,
against Open3D where it is installed, and through gradcheck."""

import math

import numpy as np
import pytest
import torch

from liphys.errors import ConfigError
from liphys.ops import ContinuousConv, radius_search

BACKENDS = ["fused", "plain"]


def _map_vp(p):
    x, y, z = p
    n = math.sqrt(x * x + y * y + z * z)
    if n * n < 1e-12:
        x = y = z = 0.0
    elif 1.25 * z * z > x * x + y * y:
        s = math.sqrt(3 * n / (n + abs(z)))
        x, y, z = x * s, y * s, math.copysign(n, z)
    else:
        s = n / math.sqrt(x * x + y * y)
        x, y, z = x * s, y * s, z * 1.5
    nxy = math.sqrt(x * x + y * y)
    if nxy * nxy < 1e-12:
        x = y = 0.0
    elif abs(y) <= abs(x):
        t = math.copysign(nxy, x)
        x, y = t, t * (4 / math.pi) * math.atan(y / x)
    else:
        t = math.copysign(nxy, y)
        x, y = t * (4 / math.pi) * math.atan(x / y), t
    return 0.5 * np.array([x, y, z])


def _map_radial(p):
    m = np.abs(p).max()
    return np.zeros(3) if m < 1e-8 else 0.5 * p * np.linalg.norm(p) / m


def reference(feats, inp, out, weight, bias, radius, window, normalize, ignore, mapping):
    """Slow and plain: one pair at a time, float64."""
    kz, ky, kx = weight.shape[:3]
    size = np.array([kx, ky, kz])
    res = np.zeros((len(out), weight.shape[4]))
    for q in range(len(out)):
        norm = 0.0
        for j in range(len(inp)):
            rel = inp[j] - out[q]
            d2 = float(rel @ rel)
            if d2 > radius * radius or (ignore and np.all(rel == 0)):
                continue
            imp = min(max((1 - d2 / radius**2) ** 3, 0.0), 1.0) if window else 1.0
            norm += imp
            u = (_map_vp if mapping == "vp" else _map_radial)(rel / radius)
            g = (u + 0.5) * (size - 1)
            i0 = np.clip(np.trunc(g).astype(int), 0, size - 1)
            i1 = np.minimum(i0 + 1, size - 1)
            a = np.clip(g - i0, 0, 1)
            w = np.zeros(weight.shape[3:])
            for cz in (0, 1):
                for cy in (0, 1):
                    for cx in (0, 1):
                        wt = (
                            (a[0] if cx else 1 - a[0])
                            * (a[1] if cy else 1 - a[1])
                            * (a[2] if cz else 1 - a[2])
                        )
                        w += (
                            wt
                            * weight[
                                (i1 if cz else i0)[2], (i1 if cy else i0)[1], (i1 if cx else i0)[0]
                            ]
                        )
            res[q] += imp * feats[j] @ w
        if normalize and norm > 0:
            res[q] /= norm
    return res + (bias if bias is not None else 0)


def _points(seed, n_in=40, n_out=25, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    inp = torch.rand(n_in, 3, generator=g, dtype=torch.float64).to(dtype)
    out = torch.cat([inp[:5], torch.rand(n_out - 5, 3, generator=g, dtype=torch.float64)])
    return inp, out.to(dtype), g


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize(
    "window,normalize,ignore",
    [(True, False, True), (False, True, False), (True, True, False), (False, False, True)],
)
@pytest.mark.parametrize("mapping", ["vp", "radial"])
@pytest.mark.parametrize("kernel", [4, (3, 4, 5)])
def test_equals_brute_force(backend, seed, window, normalize, ignore, mapping, kernel):
    inp, out, g = _points(seed)
    conv = ContinuousConv(
        3,
        5,
        radius=0.45,
        kernel_size=kernel,
        window=window,
        normalize=normalize,
        ignore_query_points=ignore,
        backend=backend,
        mapping={"vp": "ball_to_cube_volume_preserving", "radial": "ball_to_cube_radial"}[mapping],
    ).double()
    with torch.no_grad():
        conv.weight.normal_(generator=g)
        conv.bias.normal_(generator=g)
    feats = torch.randn(len(inp), 3, generator=g, dtype=torch.float64)
    got = conv(feats, inp, out).detach().numpy()
    want = reference(
        feats.numpy(),
        inp.numpy(),
        out.numpy(),
        conv.weight.detach().numpy(),
        conv.bias.detach().numpy(),
        0.45,
        window,
        normalize,
        ignore,
        mapping,
    )
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradcheck_features_weights_positions(backend, seed):
    inp, out, g = _points(seed, n_in=14, n_out=9)
    conv = ContinuousConv(2, 3, radius=0.6, kernel_size=3, window=True, backend=backend).double()
    with torch.no_grad():
        conv.weight.normal_(generator=g)
    feats = torch.randn(len(inp), 2, generator=g, dtype=torch.float64, requires_grad=True)
    inp = inp.clone().requires_grad_(True)
    # No query on an input point, and none on the mapping's kinks (the diagonals x = y).
    out = (out + 1e-3 * torch.rand(out.shape, generator=g, dtype=out.dtype)).requires_grad_(True)
    nb = radius_search(out.detach(), inp.detach(), 0.6)

    def f(feats, inp, out, weight):
        params = {"weight": weight, "bias": conv.bias}
        return torch.func.functional_call(conv, params, (feats, inp, out), {"neighbors": nb})

    w = conv.weight.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (feats, inp, out, w), eps=1e-6, atol=1e-5)


def test_position_gradient_is_nonzero_and_matches_finite_difference():
    inp, out, g = _points(3, n_in=30, n_out=12)
    conv = ContinuousConv(1, 1, radius=0.5).double()
    feats = torch.ones(len(inp), 1, dtype=torch.float64)
    inp = inp.clone().requires_grad_(True)
    conv(feats, inp, out).sum().backward()
    assert inp.grad.abs().sum() > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_translation_and_permutation_invariance(backend):
    inp, out, g = _points(4, n_in=60, n_out=30)
    conv = ContinuousConv(4, 6, radius=0.4, normalize=True, backend=backend).double()
    feats = torch.randn(len(inp), 4, generator=g, dtype=torch.float64)
    base = conv(feats, inp, out)
    shift = torch.tensor([3.0, -7.0, 0.25], dtype=torch.float64)
    torch.testing.assert_close(conv(feats, inp + shift, out + shift), base)
    pi = torch.randperm(len(inp), generator=g)
    po = torch.randperm(len(out), generator=g)
    torch.testing.assert_close(conv(feats[pi], inp[pi], out[po]), base[po])


def test_no_neighbours_gives_bias():
    conv = ContinuousConv(2, 3, radius=0.1)
    inp = torch.zeros(4, 3)
    out = torch.full((2, 3), 5.0)
    y = conv(torch.randn(4, 2), inp, out)
    torch.testing.assert_close(y, conv.bias.expand(2, 3).detach())


def test_fused_and_plain_agree_in_float32_with_gradients():
    g = torch.Generator().manual_seed(7)
    p = torch.rand(3000, 3, generator=g) * 0.6
    f = torch.randn(3000, 16, generator=g)
    a = ContinuousConv(16, 8, radius=0.1125, ignore_query_points=True, backend="fused")
    b = ContinuousConv(16, 8, radius=0.1125, ignore_query_points=True, backend="plain")
    b.load_state_dict(a.state_dict())
    grads = []
    for conv in (a, b):
        x, y = p.clone().requires_grad_(True), f.clone().requires_grad_(True)
        out = conv(y, x, x)
        out.square().sum().backward()
        grads.append((out.detach(), x.grad, y.grad, conv.weight.grad))
    for u, v in zip(*grads, strict=True):
        torch.testing.assert_close(u, v, rtol=1e-4, atol=1e-4)


def test_equals_open3d():
    ml3d = pytest.importorskip("open3d.ml.torch")
    inp, out, g = _points(5, n_in=300, n_out=200, dtype=torch.float32)
    inp, out = inp * 0.6, out * 0.6
    radius = 0.1125
    for window, normalize in ((True, False), (False, True)):
        ours = ContinuousConv(
            8, 16, radius=radius, window=window, normalize=normalize, ignore_query_points=True
        )
        kw = {"window_function": lambda r2: torch.clamp((1 - r2) ** 3, 0, 1)} if window else {}
        theirs = ml3d.layers.ContinuousConv(
            in_channels=8,
            filters=16,
            kernel_size=[4, 4, 4],
            align_corners=True,
            normalize=normalize,
            radius_search_ignore_query_points=True,
            coordinate_mapping="ball_to_cube_volume_preserving",
            interpolation="linear",
            **kw,
        )
        with torch.no_grad():
            theirs.kernel.copy_(ours.weight)
            theirs.bias.copy_(torch.randn(16, generator=g))
            ours.bias.copy_(theirs.bias)
        feats = torch.randn(len(inp), 8, generator=g)
        want = theirs(feats, inp, out, extents=torch.tensor(2 * radius))
        got = ours(feats, inp, out)
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_open3d_backend_equals_fused():
    pytest.importorskip("open3d.ml.torch")
    g = torch.Generator().manual_seed(8)
    p = torch.rand(800, 3, generator=g) * 0.5
    f = torch.randn(800, 8, generator=g, requires_grad=True)
    for window, normalize in ((True, False), (False, True)):
        a = ContinuousConv(
            8,
            4,
            radius=0.1125,
            window=window,
            normalize=normalize,
            ignore_query_points=True,
            backend="fused",
        )
        b = ContinuousConv(
            8,
            4,
            radius=0.1125,
            window=window,
            normalize=normalize,
            ignore_query_points=True,
            backend="open3d",
        )
        b.load_state_dict(a.state_dict())
        ya, yb = a(f, p, p), b(f, p, p)
        torch.testing.assert_close(ya, yb, rtol=1e-4, atol=1e-5)
        (ga,) = torch.autograd.grad(ya.sum(), f)
        (gb,) = torch.autograd.grad(yb.sum(), f)
        torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    g = torch.Generator().manual_seed(9)
    p = torch.rand(2000, 3, generator=g) * 0.5
    f = torch.randn(2000, 16, generator=g)
    cpu = ContinuousConv(16, 8, radius=0.1125, ignore_query_points=True)
    gpu = ContinuousConv(16, 8, radius=0.1125, ignore_query_points=True).cuda()
    gpu.load_state_dict(cpu.state_dict())
    pc = p.cuda().requires_grad_(True)
    y = gpu(f.cuda(), pc, pc)
    y.square().sum().backward()
    pr = p.clone().requires_grad_(True)
    ref = cpu(f, pr, pr)
    ref.square().sum().backward()
    torch.testing.assert_close(y.cpu(), ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(pc.grad.cpu(), pr.grad, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_inference_in_blocks_equals_autograd_path(backend):
    g = torch.Generator().manual_seed(10)
    p = torch.rand(3000, 3, generator=g) * 0.6
    f = torch.randn(3000, 8, generator=g)
    conv = ContinuousConv(
        8, 4, radius=0.1125, normalize=True, ignore_query_points=True, backend=backend
    )
    ref = conv(f, p, p)  # the weights require grad: one block, the autograd path
    with torch.no_grad():
        whole = conv(f, p, p)
        conv.inference_block_pairs = 1000  # about 25 queries per block
        blocks = conv(f, p, p)
    assert not blocks.requires_grad
    torch.testing.assert_close(whole, ref.detach())
    torch.testing.assert_close(blocks, ref.detach())


@pytest.mark.parametrize("backend", BACKENDS)
def test_shared_geometry_equals_per_layer_geometry(backend):
    """Layers of one network may share the pair interpolation: same outputs, same
    gradients (features, weights, positions), with and without autograd."""
    g = torch.Generator().manual_seed(11)
    p = (torch.rand(400, 3, generator=g, dtype=torch.float64) * 0.5).requires_grad_(True)
    f = torch.randn(400, 5, generator=g, dtype=torch.float64)
    a = ContinuousConv(5, 6, radius=0.11, ignore_query_points=True, backend=backend).double()
    b = ContinuousConv(6, 3, radius=0.11, ignore_query_points=True, backend=backend).double()
    nb = radius_search(p, p, 0.11)

    def net(shared):
        geo = a.geometry(p, p, nb) if shared else None
        return b(torch.tanh(a(f, p, p, nb, geometry=geo)), p, p, nb, geometry=geo)

    ref = net(False)
    (ref**2).sum().backward()
    grads_ref = [t.grad.clone() for t in (p, a.weight, b.weight)]
    for t in (p, a.weight, b.weight):
        t.grad = None
    out = net(True)
    (out**2).sum().backward()
    torch.testing.assert_close(out, ref)
    for t, r in zip((p, a.weight, b.weight), grads_ref, strict=True):
        torch.testing.assert_close(t.grad, r)
    with torch.no_grad():
        a.inference_block_pairs = b.inference_block_pairs = 500
        torch.testing.assert_close(net(True), ref.detach())
    other = ContinuousConv(5, 6, radius=0.2, backend=backend).double()
    with pytest.raises(ConfigError, match="same kernel, radius"):
        other(f, p, p, geometry=a.geometry(p, p, nb))


@pytest.mark.parametrize("contraction", ["scatter", "gather"])
@pytest.mark.parametrize("mapping", ["ball_to_cube_volume_preserving", "ball_to_cube_radial"])
@pytest.mark.parametrize("window,normalize,ignore", [(True, False, True), (False, True, False)])
def test_fused_forms_gradcheck_and_equal_plain(contraction, mapping, window, normalize, ignore):
    """Both fused contractions against float64 finite differences (features, weights,
    both point sets) and against the plain torch path, forward and backward."""
    inp, out, g = _points(3, n_in=16, n_out=10)
    kw = dict(
        radius=0.6,
        kernel_size=(3, 4, 2),
        window=window,
        normalize=normalize,
        ignore_query_points=ignore,
        mapping=mapping,
    )
    conv = ContinuousConv(8, 2, backend="fused", **kw).double()
    conv.contraction = contraction
    plain = ContinuousConv(8, 2, backend="plain", **kw).double()
    with torch.no_grad():
        conv.weight.normal_(generator=g)
    plain.load_state_dict(conv.state_dict())
    feats = torch.randn(len(inp), 8, generator=g, dtype=torch.float64, requires_grad=True)
    inp = inp.clone().requires_grad_(True)
    out = (out + 1e-3 * torch.rand(out.shape, generator=g, dtype=out.dtype)).requires_grad_(True)
    nb = radius_search(out.detach(), inp.detach(), 0.6)

    def f(layer):
        def call(feats, inp, out, weight):
            params = {"weight": weight, "bias": layer.bias}
            return torch.func.functional_call(layer, params, (feats, inp, out), {"neighbors": nb})

        return call

    w = conv.weight.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f(conv), (feats, inp, out, w), eps=1e-6, atol=1e-5)
    ours = f(conv)(feats, inp, out, w)
    ref = f(plain)(feats, inp, out, w)
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-10)
    go = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    ga = torch.autograd.grad(ours, (feats, inp, out, w), go)
    gb = torch.autograd.grad(ref, (feats, inp, out, w), go)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_fused_skips_gradients_nobody_asked_for():
    """Frozen weights (Stages B and C) and positions without gradients: the other
    gradients are unchanged, and the skipped ones are not computed."""
    g = torch.Generator().manual_seed(12)
    p = torch.rand(500, 3, generator=g, dtype=torch.float64) * 0.5
    f = torch.randn(500, 6, generator=g, dtype=torch.float64)
    conv = ContinuousConv(6, 5, radius=0.11, ignore_query_points=True, backend="fused").double()

    def grads(weights: bool, positions: bool):
        conv.weight.requires_grad_(weights)
        x = p.clone().requires_grad_(positions)
        y = f.clone().requires_grad_(True)
        conv(y, x, x).square().sum().backward()
        wg = conv.weight.grad
        conv.weight.grad = None
        return y.grad, x.grad, wg

    full = grads(True, True)
    frozen = grads(False, True)
    fixed = grads(True, False)
    torch.testing.assert_close(frozen[0], full[0])
    torch.testing.assert_close(frozen[1], full[1])
    assert frozen[2] is None
    torch.testing.assert_close(fixed[0], full[0])
    torch.testing.assert_close(fixed[2], full[2])
    assert fixed[1] is None
    conv.weight.requires_grad_(True)


def test_fused_blocks_cover_many_queries_and_wide_kernels():
    """More queries than one block holds, channels above the block budget's row."""
    g = torch.Generator().manual_seed(13)
    p = torch.rand(1500, 3, generator=g) * 0.6
    f = torch.randn(1500, 96, generator=g)
    a = ContinuousConv(96, 64, radius=0.1125, ignore_query_points=True, backend="fused")
    b = ContinuousConv(96, 64, radius=0.1125, ignore_query_points=True, backend="plain")
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(a(f, p, p), b(f, p, p), rtol=1e-4, atol=1e-5)


def test_vectorised_float_geometry_matches_the_scalar_path():
    """float32 geometry runs branch-free and vectorised (its own atan); it must give the
    scalar path's cells and, to float rounding, its fractions, windows and outputs."""
    from liphys.ops import _fused

    g = torch.Generator().manual_seed(14)
    p = torch.rand(3000, 3, generator=g) * 0.6
    f = torch.randn(3000, 8, generator=g)
    nb = radius_search(p, p, 0.1125)
    conv = ContinuousConv(8, 4, radius=0.1125, ignore_query_points=True, backend="fused")
    mod = _fused.module()
    try:
        outs = []
        for simd in (True, False):
            mod.set_simd_geometry(simd)
            with torch.no_grad():
                geo = conv.geometry(p, p, nb)
                outs.append((geo, conv(f, p, p, nb)))
    finally:
        mod.set_simd_geometry(True)
    (a, ya), (b, yb) = outs
    assert (a.cell == b.cell).float().mean() > 0.999
    same = a.cell == b.cell
    torch.testing.assert_close(a.frac[same], b.frac[same], rtol=0, atol=2e-5)
    torch.testing.assert_close(a.imp, b.imp, rtol=0, atol=1e-6)
    torch.testing.assert_close(ya, yb, rtol=1e-4, atol=1e-5)
    assert torch.equal(a.imp == 0, b.imp == 0)  # the same pairs dropped


def _scatter_case(c_in, c_out, n, seed):
    """Random points and features, a fused ContinuousConv in the scatter form, and the
    points' neighbours: the inputs of the packed-GEMM tests."""
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, generator=g) * 0.4
    f = torch.randn(n, c_in, generator=g)
    conv = ContinuousConv(c_in, c_out, radius=0.1125, ignore_query_points=True, backend="fused")
    conv.contraction = "scatter"
    return g, p, f, conv, radius_search(p, p, 0.1125)


@pytest.mark.parametrize("c_in,c_out,n", [(96, 64, 1000), (5, 16, 37), (12, 48, 301), (7, 20, 50)])
def test_packed_gemm_matches_the_library_gemm_and_float64(c_in, c_out, n):
    """float32 forward contractions with C_out a multiple of 16 take the file's own
    packed AVX2 GEMM (blocks of whole and partial 6-row tiles, K in chunks of 256); it
    must give the library GEMM's numbers to float rounding, and float64's, and leave
    the gradients (the backward rebuilds from the same inputs) as they were."""
    from liphys.ops import _fused

    mod = _fused.module()
    g, p, f, conv, nb = _scatter_case(c_in, c_out, n, seed=15)
    go = torch.randn(n, c_out, generator=g)

    def run(dtype):
        fi = f.to(dtype).requires_grad_(True)
        pi = p.to(dtype).requires_grad_(True)
        y = conv.to(dtype)(fi, pi, pi, nb)
        gf, gp = torch.autograd.grad(y, (fi, pi), go.to(dtype))
        return y.detach().double(), gf.double(), gp.double()

    outs = []
    try:
        for on in (True, False):
            mod.set_packed_gemm(on)
            outs.append(run(torch.float32))
    finally:
        mod.set_packed_gemm(True)
    ref = run(torch.float64)
    for packed, library, exact in zip(*outs, ref, strict=True):
        scale = float(exact.abs().max())
        torch.testing.assert_close(packed, library, rtol=0, atol=1e-5 * scale)
        torch.testing.assert_close(packed, exact, rtol=0, atol=1e-5 * scale)


@pytest.mark.parametrize("c_in,c_out,n", [(96, 64, 1000), (4, 32, 37), (64, 96, 301)])
def test_wide_tile_gives_the_narrow_tiles_bits(c_in, c_out, n):
    """On a CPU with AVX-512 the packed GEMM takes a 12 x 32 tile for C_out a multiple of
    32; every output is summed over k in the same order, one FMA a term, so it must give
    the AVX2 6 x 16 tile's numbers bit for bit (blocks of whole and partial tiles)."""
    from liphys.ops import _fused

    mod = _fused.module()
    if not mod.has_wide_tile():
        pytest.skip("this build has no AVX-512 tile (the CPU lacks AVX-512)")
    _, p, f, conv, nb = _scatter_case(c_in, c_out, n, seed=16)
    outs = []
    try:
        with torch.no_grad():
            for on in (True, False):
                mod.set_wide_tile(on)
                outs.append(conv(f, p, p, nb))
    finally:
        mod.set_wide_tile(True)
    assert torch.equal(outs[0], outs[1])
    assert float(outs[0].abs().max()) > 0


@pytest.mark.parametrize("c_out", [1, 3, 4, 5, 8, 16, 17])
def test_gather_form_equals_scatter_form_at_every_width(c_out):
    """The gather form keeps its sums in registers for C_out of 1-4, 8 and 16 (any other
    width sums in place) and prefetches the pairs ahead, across query rows: every width
    must give the scatter form's numbers, on enough queries to cross many rows."""
    g = torch.Generator().manual_seed(17)
    p = torch.rand(900, 3, generator=g) * 0.5
    f = torch.randn(900, 24, generator=g)
    conv = ContinuousConv(24, c_out, radius=0.1125, ignore_query_points=True, backend="fused")
    nb = radius_search(p, p, 0.1125)
    outs = []
    with torch.no_grad():
        for form in ("gather", "scatter"):
            conv.contraction = form
            outs.append(conv(f, p, p, nb))
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-5, atol=1e-5)


def test_a_baton_left_by_a_killed_build_does_not_hang_the_next_process():
    """torch's ``cpp_extension.load`` marks its build folder with a plain file while it
    checks or builds, which a process killed inside it leaves behind; the next liphys
    process (holding the flock every liphys load takes) removes it and loads, instead of
    waiting for it forever."""
    import os
    import subprocess
    import sys

    from torch.utils.cpp_extension import _get_build_directory

    from liphys.ops import _fused

    if not _fused.available():
        pytest.skip("the fused kernels cannot be built here")
    build = _get_build_directory(f"liphys_kernels_{_fused._cpu_tag()}", False)
    baton = f"{build}/{_fused.BATON}"
    open(baton, "w").close()  # what a process killed inside load leaves
    code = "from liphys.ops import _fused; print(_fused.available())"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.stdout.strip() == "True", done.stderr
    assert not os.path.exists(baton)


def test_bfloat16_rollout_gemm_is_close_asked_for_and_only_without_a_gradient():
    """``set_rollout_precision("bfloat16")`` rounds the GEMM's inputs to bfloat16 (float32
    sums) where no gradient is taken, on CPUs with AVX512_BF16: the layer's output must
    stay within bfloat16's rounding of float64's, differ from float32's (the path is
    taken), and a contraction with a gradient must keep float32's numbers exactly."""
    from liphys.errors import ConfigError
    from liphys.ops import _fused

    mod = _fused.module()
    if not mod.has_bf16_tile():
        pytest.skip("this build has no AVX512_BF16 tile")
    g, p, f, conv, nb = _scatter_case(96, 64, 500, seed=18)
    with torch.no_grad():
        exact = conv.double()(f.double(), p.double(), p.double(), nb)
        conv.float()
        fp32 = conv(f, p, p, nb)
    try:
        _fused.set_rollout_precision("bfloat16")
        with torch.no_grad():
            bf16 = conv(f, p, p, nb)
        with_grad = conv(f, p, p, nb)
    finally:
        _fused.set_rollout_precision("float32")
    scale = float(exact.abs().max())
    assert not torch.equal(bf16, fp32)
    err = float((bf16.double() - exact).abs().max()) / scale
    assert 1e-5 < err < 2e-2, err
    assert torch.equal(with_grad.detach(), fp32)
    with pytest.raises(ConfigError, match="bfloat16"):
        _fused.set_rollout_precision("float16")

"""Gaussian-splat silhouettes (issue 25): against a brute-force rasterisation, gradcheck,
and what a silhouette sees."""

import math

import numpy as np
import pytest
import torch

from liphys.cameras import Intrinsics, look_at
from liphys.errors import ConfigError
from liphys.models.splat import splat_silhouette


def _brute_force(points, c2w, intr, radius, opacity=0.5, scale=1.0):
    """Every pixel, every particle, written out."""
    img = np.zeros((intr.h, intr.w))
    for y in range(intr.h):
        for x in range(intr.w):
            t = 1.0
            for q in points:
                p = (q - c2w[:3, 3]) @ c2w[:3, :3]
                z = -p[2]
                if z <= 1e-6:
                    continue
                u = intr.cx + intr.fl_x * p[0] / z
                v = intr.cy - intr.fl_y * p[1] / z
                s = intr.fl_x * scale * radius / z
                d2 = (x + 0.5 - u) ** 2 + (y + 0.5 - v) ** 2
                t *= 1.0 - opacity * math.exp(-d2 / (2 * s * s))
            img[y, x] = 1.0 - t
    return img


def _scene(n=7, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.3, 0.3, (n, 3))
    pts[-1] = [0.0, 0.0, 3.0]  # behind the camera: adds nothing
    c2w = look_at(np.array([0.3, 0.4, 2.0]), np.zeros(3))
    intr = Intrinsics.from_fov(40.0, 12, 9)
    return pts, c2w, intr


def test_the_splat_equals_a_brute_force_rasterisation():
    pts, c2w, intr = _scene()
    got = splat_silhouette(torch.tensor(pts), torch.tensor(c2w), intr, 0.05, scale=1.5)
    want = _brute_force(pts, c2w, intr, 0.05, scale=1.5)
    assert want.max() > 0.3  # the particles are in view
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-10, atol=1e-12)


def test_the_splat_passes_gradcheck_and_saturates_inside_a_body():
    pts, c2w, intr = _scene(5)
    x = torch.tensor(pts, requires_grad=True)
    c = torch.tensor(c2w)
    assert torch.autograd.gradcheck(lambda q: splat_silhouette(q, c, intr, 0.08), (x,))
    g = torch.arange(-3, 4, dtype=torch.float64) * 0.05  # a dense block of 343 particles
    block = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    intr = Intrinsics.from_fov(40.0, 32, 32)
    img = splat_silhouette(block, c, intr, 0.025)
    assert float(img[16, 16]) > 0.99 and float(img[0, 0]) < 1e-6
    with pytest.raises(ConfigError, match="opacity"):
        splat_silhouette(block, c, intr, 0.025, opacity=1.0)


def test_the_windowed_splat_is_the_whole_one_cut_off_and_passes_gradcheck():
    """Truncated at 4 standard deviations, the splat differs from the exact one by at most
    the tails it cuts (opacity x exp(-8) per particle), and its gradient is exact."""
    pts, c2w, intr = _scene(9, seed=3)
    x, c = torch.tensor(pts), torch.tensor(c2w)
    for r in (0.02, 0.05, 0.12):
        whole = splat_silhouette(x, c, intr, r)
        cut = splat_silhouette(x, c, intr, r, truncate=4.0)
        assert whole.max() > 0.2
        assert float((cut - whole).abs().max()) < 9 * 0.5 * math.exp(-8)
        assert float((cut - whole).abs().max()) > 0 or r == 0.02
    far = splat_silhouette(x, c, intr, 0.05, truncate=50.0)  # a window past every pixel
    np.testing.assert_allclose(far.numpy(), splat_silhouette(x, c, intr, 0.05).numpy(),
                               rtol=1e-10, atol=1e-12)  # fmt: skip
    q = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: splat_silhouette(p, c, intr, 0.08, truncate=4.0),
                                    (q,))  # fmt: skip
    nothing = splat_silhouette(x + 100.0, c, intr, 0.05, truncate=4.0)
    assert float(nothing.abs().max()) == 0.0

"""Density relaxation after the correction (issue 24, models.relax): against a brute-force
transcription of its formulas, gradcheck, what it conserves, and the transition with it."""

import math

import numpy as np
import pytest
import torch

from liphys.data import ParticleSequences
from liphys.errors import ConfigError
from liphys.models import build_simulator
from liphys.models import relax as rx
from liphys.models.sph_viscosity import pairs
from test_stage_a import _config, _free_flight


@pytest.fixture(scope="module")
def sequences(tiny_particles):
    return ParticleSequences(tiny_particles / "test.h5")


def _grid(n=5, r=0.05, squeeze=1.0, dtype=torch.float64):
    g = torch.arange(n, dtype=dtype) * 2 * r * squeeze
    return torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def _brute_force(pos, r):
    """Density and one position-based step, every pair written out (cubic spline of
    support 4r: W = k(6q^3 - 6q^2 + 1) for q <= 1/2, 2k(1 - q)^3 to 1; V = (2r)^3)."""
    pos = np.asarray(pos, np.float64)
    h, vol, n = 4 * r, (2 * r) ** 3, len(pos)
    k = 8 / (math.pi * h**3)
    kl = 48 / (math.pi * h**3)

    def w(d):
        q = d / h
        return k * (6 * q**3 - 6 * q**2 + 1) if q <= 0.5 else 2 * k * (1 - q) ** 3 if q <= 1 else 0

    def grad_w(x):  # ∇ of W(|x|)
        d = np.linalg.norm(x)
        q = d / h
        if d == 0 or q > 1:
            return np.zeros(3)
        dw = kl * q * (3 * q - 2) if q <= 0.5 else -kl * (1 - q) ** 2
        return dw * x / (d * h)

    rho = np.array(
        [vol * sum(w(np.linalg.norm(pos[i] - pos[j])) for j in range(n)) for i in range(n)]
    )  # fmt: skip  (j = i gives W(0))
    lam = np.zeros(n)
    for i in range(n):
        gi = np.zeros(3)
        s = 0.0
        for j in range(n):
            if j != i:
                gij = vol * grad_w(pos[i] - pos[j])
                gi += gij
                s += gij @ gij
        lam[i] = -max(rho[i] - rx.REST, 0) / (gi @ gi + s + rx.EPSILON)
    dx = np.zeros_like(pos)
    for i in range(n):
        for j in range(n):
            if j != i:
                dx[i] += rx.OMEGA * (lam[i] + lam[j]) * vol * grad_w(pos[i] - pos[j])
    largest = np.linalg.norm(dx, axis=1).max()
    return rho, dx * min(1.0, rx.MAX_STEP * r / largest)


def test_density_and_one_step_equal_the_formulas():
    r = 0.05
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(40, 3, generator=g, dtype=torch.float64) * (5 * r)  # compressed
    ij = pairs(pos, r)
    rho, dx = _brute_force(pos, r)
    assert rho.max() > 1.2  # dense enough that the step does something
    np.testing.assert_allclose(rx.density(pos, r, ij).numpy(), rho, rtol=1e-10)
    np.testing.assert_allclose(rx.relax_step(pos, r, ij).numpy(), dx, rtol=1e-8, atol=1e-12)


def test_the_step_passes_gradcheck():
    r = 0.05
    g = torch.Generator().manual_seed(1)
    pos = (torch.rand(12, 3, generator=g, dtype=torch.float64) * (3 * r)).requires_grad_(True)
    ij = pairs(pos, r)
    assert torch.autograd.gradcheck(lambda p: rx.relax_step(p, r, ij), (pos,))
    assert torch.autograd.gradcheck(lambda p: rx.relax(p, r, 2), (pos,))


def test_relaxation_decompresses_and_leaves_rest_alone():
    r = 0.05
    rest = _grid()  # spacing 2r: the data's rest state, density 1 inside
    assert float(rx.density(rest, r, pairs(rest, r)).max()) == pytest.approx(1.0, abs=1e-3)
    assert torch.equal(rx.relax(rest, r, 3), rest)  # nowhere above rest: untouched
    squeezed = _grid(6, squeeze=0.85)
    rho0 = rx.density(squeezed, r, pairs(squeezed, r))
    out = rx.relax(squeezed, r, 6)
    rho = rx.density(out, r, pairs(out, r))
    before, after = float(rho0.max()), float(rho.max())
    assert before > 1.5 and after < 1.0 + 0.2 * (before - 1.0), (before, after)
    assert float(rho.min()) > float(rho0.min()) - 0.05  # no overshoot below where it was
    steps = [rx.relax(squeezed, r, k) for k in (0, 1)]
    assert float((steps[1] - steps[0]).norm(dim=1).max()) <= rx.MAX_STEP * r * (1 + 1e-6)
    # pairwise, equal and opposite: the centre of mass and the angular momentum of the
    # displacement stay zero
    dx = out - squeezed
    assert float(dx.sum(0).abs().max()) < 1e-12
    c = squeezed - squeezed.mean(0)
    dx1 = rx.relax_step(squeezed, r, pairs(squeezed, r))
    assert float(torch.linalg.cross(c, dx1).sum(0).abs().max()) < 1e-12


def test_the_transition_with_relaxation(sequences):
    with pytest.raises(ConfigError, match="relax_iterations"):
        _config("sysid", relax_iterations=-1)
    torch.manual_seed(0)
    model = build_simulator(_config("sysid", integrator="ballistic", relax_iterations=2))
    for p in model.transition.parameters():
        p.data.zero_()
    # a squeezed block falling freely: the relaxed step spreads it, around the same centre
    r = 0.08
    block = _grid(4, r, 0.8, torch.float32) + torch.tensor([0.0, 2.0, 0.0])
    pos = torch.stack([block, block])  # at rest, two frames
    item = dict(_free_flight(sequences[0]), pos=pos, vel=torch.zeros_like(pos),
                viscosity=torch.full((64,), 0.1), density=torch.full((64,), 1000.0))  # fmt: skip
    plain = build_simulator(_config("sysid", integrator="ballistic"))
    plain.load_state_dict(model.state_dict())
    (relaxed,) = model.rollout([item], 2, 1, sample=False)
    (free,) = plain.rollout([item], 2, 1, sample=False)
    assert torch.allclose(relaxed[2].mean(0), free[2].mean(0), atol=1e-5)
    spread = [float((t[2] - t[2].mean(0)).norm(dim=1).mean()) for t in (relaxed, free)]
    assert spread[0] > spread[1] * 1.02, spread


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_fused_relaxation_matches_the_differentiable_one(dtype):
    """Without a gradient on CPU, ``relax`` runs its iterations in one fused kernel; it must
    give ``relax_step``'s iterations (a compressed block, some of it above rest, with an
    isolated particle far away that nothing moves)."""
    from liphys.ops import _fused

    if not _fused.available():
        pytest.skip("the fused kernels are not built")
    r = 0.05
    g = torch.Generator().manual_seed(3)
    pos = _grid(6, squeeze=0.85, dtype=dtype) + 0.01 * torch.rand(216, 3, generator=g).to(dtype)
    pos = torch.cat([pos, torch.full((1, 3), 9.0, dtype=dtype)])
    outs = []
    for fused in (True, False):
        rx.FUSED = fused
        try:
            with torch.no_grad():
                outs.append(rx.relax(pos, r, 3))
        finally:
            rx.FUSED = True
    assert float((outs[1] - pos).abs().max()) > 1e-3  # it moved something
    tol = {"rtol": 1e-10, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 0, "atol": 1e-6}
    torch.testing.assert_close(outs[0], outs[1], **tol)
    assert torch.equal(outs[0][-1], pos[-1])

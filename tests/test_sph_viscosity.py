"""SPlisHSPlasH's Standard viscosity term (issue 24): against a brute-force transcription
of its formula, gradcheck, the implicit step and the transition that uses it."""

import math

import numpy as np
import pytest
import torch

from liphys.data import ParticleSequences
from liphys.errors import ConfigError
from liphys.models import SceneBatch, build_simulator
from liphys.models import sph_viscosity as sv
from test_stage_a import _config, _free_flight


@pytest.fixture(scope="module")
def sequences(tiny_particles):
    return ParticleSequences(tiny_particles / "test.h5")


def _cluster(n=40, r=0.05, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(n, 3, generator=g, dtype=dtype) * (6 * r)  # dense: many pairs
    vel = torch.randn(n, 3, generator=g, dtype=dtype)
    nu = 0.01 + 0.39 * torch.rand(n, generator=g, dtype=dtype)
    return pos, vel, nu


def _brute_force(pos, vel, nu, r):
    """SPlisHSPlasH's Viscosity_Standard::step for one fluid model, written out: every
    pair, its CubicKernel gradient (gradq = x / (|x| h)), d = 10, m_j / rho_j = 0.8 (2r)^3."""
    pos, vel, nu = (np.asarray(t, np.float64) for t in (pos, vel, nu))
    h = 4 * r
    k_l = 48.0 / (math.pi * h**3)
    vol = 0.8 * (2 * r) ** 3
    acc = np.zeros_like(vel)
    for i in range(len(pos)):
        for j in range(len(pos)):
            x = pos[i] - pos[j]
            rl = np.linalg.norm(x)
            if i == j or rl > h:
                continue
            q = rl / h
            gradq = x / (rl * h)
            if q <= 0.5:
                grad_w = k_l * q * (3 * q - 2) * gradq
            else:
                grad_w = k_l * (-((1 - q) ** 2)) * gradq
            visc = 0.5 * (nu[i] + nu[j])
            acc[i] += 10 * visc * vol * np.dot(vel[i] - vel[j], x) / (rl**2 + 0.01 * h**2) * grad_w
    return acc


def test_the_viscosity_term_equals_splishsplash_formula():
    pos, vel, nu = _cluster()
    ours = sv.acceleration(pos, vel, nu, 0.05).numpy()
    ref = _brute_force(pos, vel, nu, 0.05)
    assert np.abs(ref).max() > 1.0  # the cluster is dense enough to test anything
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)


def test_the_viscosity_term_and_its_implicit_step_pass_gradcheck():
    pos, vel, nu = _cluster(n=12)
    pos.requires_grad_(True)
    vel.requires_grad_(True)
    nu.requires_grad_(True)
    ij = sv.pairs(pos, 0.05)

    def explicit(p, v, n):
        return sv.acceleration(p, v, n, 0.05, ij)

    def implicit(p, v, n):  # solved to round-off: the gradient is the exact solution's
        return sv.implicit_step(p, v, n, 0.05, 0.02, ij, iterations=200, tol=1e-13)

    assert torch.autograd.gradcheck(explicit, (pos, vel, nu))
    assert torch.autograd.gradcheck(implicit, (pos, vel, nu))


def test_the_implicit_step_solves_backward_euler_and_conserves_momentum():
    pos, vel, nu = _cluster(n=60)
    nu = torch.full_like(nu, 0.4)
    ij = sv.pairs(pos, 0.05)
    v1 = sv.implicit_step(pos, vel, nu, 0.05, 0.02, ij, iterations=200, tol=1e-12)
    residual = v1 - 0.02 * sv.acceleration(pos, v1, nu, 0.05, ij) - vel
    assert float(residual.abs().max()) < 1e-8
    assert torch.allclose(v1.sum(0), vel.sum(0), atol=1e-9)  # pair forces cancel
    assert float((v1**2).sum()) < float((vel**2).sum())  # viscosity dissipates
    # an explicit step at this dt and viscosity is unstable: it amplifies the motion
    explicit = vel + 0.02 * sv.acceleration(pos, vel, nu, 0.05, ij)
    assert float((explicit**2).sum()) > float((vel**2).sum())
    # rigid motion is untouched
    omega = torch.tensor([0.3, -1.0, 0.5], dtype=pos.dtype)
    rigid = torch.tensor([1.0, 2.0, 3.0], dtype=pos.dtype) + torch.linalg.cross(
        omega.expand_as(pos), pos
    )
    assert float(sv.acceleration(pos, rigid, nu, 0.05, ij).abs().max()) < 1e-9


def test_sub_steps_approach_the_exact_viscous_decay():
    """K backward-Euler steps of dt / K damp as (I + dt L / K)^-K, closer to the exact
    exp(-dt L) with every K (one step of dt damps a thick fluid's modes too little); the
    transition takes them with ``viscosity_substeps``, for no other transition."""
    pos, vel, nu = _cluster(n=40)
    nu = torch.full_like(nu, 0.4)
    ij = sv.pairs(pos, 0.05)
    x, c = sv.coefficients(pos, nu, 0.05, ij)
    basis = torch.eye(3 * len(pos), dtype=pos.dtype).reshape(-1, len(pos), 3)
    lap = torch.stack([sv.laplacian(b, x, c, ij).reshape(-1) for b in basis], 1)
    exact = (torch.linalg.matrix_exp(-0.02 * lap) @ vel.reshape(-1)).reshape(vel.shape)
    errors = []
    for k in (1, 2, 4, 16):
        v = sv.implicit_step(pos, vel, nu, 0.05, 0.02, ij, iterations=200, tol=1e-12, substeps=k)
        errors.append(float((v - exact).norm()))
        assert float((v**2).sum()) >= float((exact**2).sum()) - 1e-9  # never over-damps
    assert errors == sorted(errors, reverse=True) and errors[-1] < 0.25 * errors[0], errors
    with pytest.raises(ConfigError, match="viscosity-substeps"):
        _config("sysid", viscosity_substeps=4)
    with pytest.raises(ConfigError, match="count >= 1"):
        _config("sysid", transition="sph_viscosity", viscosity_substeps=0)


def _unrolled_step(pos, vel, nu, ij, iterations=200):
    """The backward-Euler step by conjugate gradients with autograd through every
    iteration: the reference for the implicit gradient."""
    x, c = sv.coefficients(pos, nu, 0.05, ij)
    return sv.conjugate_gradients(
        lambda u: u + 0.02 * sv.laplacian(u, x, c, ij), vel, iterations, 1e-13
    )


def test_the_sparse_products_and_the_implicit_gradient_match_the_unrolled_solve():
    pos, vel, nu = _cluster(n=60)
    pos = torch.cat([pos, torch.full((2, 3), 5.0, dtype=pos.dtype)])  # two with no pair
    vel = torch.cat([vel, torch.randn(2, 3, dtype=vel.dtype)])
    nu = torch.cat([nu, torch.full((2,), 0.3, dtype=nu.dtype)])
    ij = sv.pairs(pos, 0.05)
    x, c = sv.coefficients(pos, nu, 0.05, ij)
    lap = sv.BlockOperator(x, c, ij, len(pos))
    torch.testing.assert_close(lap(vel), sv.laplacian(vel, x, c, ij), rtol=1e-12, atol=1e-12)
    shuffle = torch.randperm(len(ij[0]), generator=torch.Generator().manual_seed(1))
    mixed = sv.BlockOperator(x[shuffle], c[shuffle], (ij[0][shuffle], ij[1][shuffle]), len(pos))
    torch.testing.assert_close(mixed(vel), lap(vel), rtol=1e-12, atol=1e-12)  # any pair order
    g = torch.randn(len(pos), 3, dtype=pos.dtype)
    grads = []
    for step in (
        lambda p, v, n: sv.implicit_step(p, v, n, 0.05, 0.02, ij, iterations=200, tol=1e-13),
        lambda p, v, n: _unrolled_step(p, v, n, ij),
    ):
        leaves = [t.clone().requires_grad_() for t in (pos, vel, nu)]
        out = step(*leaves)
        grads.append([out.detach(), *torch.autograd.grad((out * g).sum(), leaves)])
    for ours, ref in zip(*grads, strict=True):
        assert float(ref.abs().max()) > 0
        torch.testing.assert_close(ours, ref, rtol=1e-8, atol=1e-9)
    assert torch.equal(grads[0][0][-2:], vel[-2:])  # no pair: untouched


def test_the_sph_viscosity_transition(sequences):
    """Not for a model without a viscosity input or latent; with the network at zero a
    free body still flies its parabola, and a higher viscosity slows a stirred flow more;
    a latent model reads ν from latent dimension 0 as a Sys-ID model from its input."""
    with pytest.raises(ConfigError, match="neither"):
        _config("cconv", transition="sph_viscosity")
    torch.manual_seed(0)
    model = build_simulator(_config("sysid", transition="sph_viscosity", integrator="ballistic"))
    for p in model.transition.parameters():
        p.data.zero_()
    seq = _free_flight(sequences[0])
    (traj,) = model.rollout([seq], 2, 20, sample=False)
    assert float((traj - seq["pos"][:22]).abs().max()) < 1e-4
    # a block of fluid in the air, stirred: its velocity spread decays faster at high ν
    r = 0.08
    g = torch.arange(5, dtype=torch.float32) * 2 * r
    block = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    block = block + torch.tensor([0.0, 2.0, 0.0])
    shear = torch.randn(block.shape, generator=torch.Generator().manual_seed(1))
    spread = {}
    for nu in (0.01, 0.4):
        item = dict(seq, pos=block[None], vel=shear[None], viscosity=torch.full((125,), nu),
                    density=torch.full((125,), 1000.0))  # fmt: skip
        (traj,) = model.rollout([item], 1, 1, sample=False)
        v = (traj[1] - traj[0]) / 0.02
        spread[nu] = float((v - v.mean(0)).norm(dim=1).mean())
    assert spread[0.4] < 0.85 * spread[0.01], spread
    # four sub-steps damp the thick block's stirring more than one step of dt
    sub = build_simulator(
        _config("sysid", transition="sph_viscosity", integrator="ballistic", viscosity_substeps=4)
    )
    sub.load_state_dict(model.state_dict())
    (traj,) = sub.rollout([item], 1, 1, sample=False)
    v = (traj[1] - traj[0]) / 0.02
    assert float((v - v.mean(0)).norm(dim=1).mean()) < 0.97 * spread[0.4]  # 1.16 vs 1.23
    prob = build_simulator(
        _config("probabilistic", transition="sph_viscosity", integrator="ballistic")
    )
    z = torch.zeros(125, prob.config.latent_dim)
    z[:, 0] = 0.3
    nu = prob.transition.viscosity(z)
    assert torch.allclose(nu, torch.full((125,), 0.01 + 1.3 * 0.39 / 2))
    batch = SceneBatch.from_samples([item], model.config.radius)  # the ν 0.4 block
    assert torch.allclose(model.transition.viscosity(model.physical_inputs(batch)), nu * 0 + 0.4)


def test_free_bodies_keep_their_momentum_and_walled_ones_are_left_alone():
    from liphys.models.momentum import conserve_free_momentum
    from liphys.ops import radius_search

    g = torch.Generator().manual_seed(3)
    a = torch.rand(30, 3, generator=g, dtype=torch.float64) * 0.3
    b = torch.rand(20, 3, generator=g, dtype=torch.float64) * 0.3 + 2.0  # far from a
    pos = torch.cat([a, b])
    corr = torch.randn(50, 3, generator=g, dtype=torch.float64, requires_grad=True)
    pairs = radius_search(pos, pos, 0.2, exclude_self=True)
    walls = torch.zeros(50, dtype=torch.long)
    walls[45] = 3  # one particle of body b has a wall in reach
    out = conserve_free_momentum(corr, pos, pairs, walls).detach()
    ra = a - a.mean(0)
    assert float(out[:30].sum(0).abs().max()) < 1e-12  # body a: no net push...
    assert float(torch.linalg.cross(ra, out[:30]).sum(0).abs().max()) < 1e-8  # ...nor spin
    assert torch.equal(out[30:], corr[30:].detach())  # body b touches a wall: unchanged
    # the non-rigid part of the correction is kept: projecting twice changes nothing
    again = conserve_free_momentum(out, pos, pairs, walls)
    assert torch.allclose(again, out, atol=1e-12)
    assert torch.autograd.gradcheck(
        lambda c: conserve_free_momentum(c, pos, pairs, walls), (corr.detach().requires_grad_(),)
    )


def test_with_conserved_momentum_a_free_body_flies_its_parabola_whatever_the_network(sequences):
    """An untrained network's correction moves a free body's centre of mass off its
    parabola; with the projection (and the ballistic step) it cannot."""
    seq = _free_flight(sequences[0])
    r = 0.08
    g = torch.arange(3, dtype=torch.float32) * 2 * r
    block = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    t = torch.arange(30, dtype=torch.float32)[:, None, None] * 0.02
    v0 = torch.tensor([0.5, 1.0, -0.3])
    grav = torch.tensor([0.0, -9.81, 0.0])
    pos = block + torch.tensor([0.0, 2.0, 0.0]) + v0 * t + 0.5 * grav * t**2
    item = dict(seq, pos=pos, vel=(v0 + grav * t).expand(30, 27, 3),
                viscosity=torch.full((27,), 0.1), density=torch.full((27,), 1000.0))  # fmt: skip
    com = {}
    for conserve in (False, True):
        torch.manual_seed(0)
        cfg = _config("sysid", integrator="ballistic", conserve_momentum=conserve)
        model = build_simulator(cfg)
        with torch.no_grad():
            model.transition.net.denses[-1].bias.fill_(20.0)  # a network that pushes
        (traj,) = model.rollout([item], 2, 10, sample=False)
        com[conserve] = float((traj.mean(1) - pos[:12].mean(1)).norm(dim=1).max())
    assert com[False] > 0.05 and com[True] < 1e-4, com


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_fused_solve_matches_the_sparse_matrices(dtype):
    """On CPU the solve runs in one fused kernel (one pass over the pairs a product, the
    loop in C++); its product must be ``laplacian``'s and its solve the Python loop's on
    ``BlockOperator`` (pairs in any order; particles with no pair left as they are)."""
    from liphys.ops import _fused

    if not _fused.available():
        pytest.skip("the fused kernels are not built")
    pos, vel, nu = (t.to(dtype) for t in _cluster(n=80))
    pos = torch.cat([pos, torch.full((2, 3), 5.0, dtype=dtype)])
    vel = torch.cat([vel, torch.randn(2, 3, dtype=dtype)])
    nu = torch.cat([nu, torch.full((2,), 0.3, dtype=dtype)])
    ij = sv.pairs(pos, 0.05)
    x, c = sv.coefficients(pos, nu, 0.05, ij)
    js, splits, xs, cs = sv.sorted_rows(ij, len(pos), x, c)
    tight = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {}
    lap = _fused.module().pair_laplacian(vel.contiguous(), xs, cs, js, splits)
    torch.testing.assert_close(lap, sv.laplacian(vel, x, c, ij), **tight)
    shuffle = torch.randperm(len(ij[0]), generator=torch.Generator().manual_seed(2))
    mixed = (x[shuffle], c[shuffle], (ij[0][shuffle], ij[1][shuffle]))
    solves = []
    for fused in (True, False):
        sv.FUSED = fused
        try:
            solves.append(sv.solve(vel, *mixed, 0.02, 24, 1e-6))
        finally:
            sv.FUSED = True
    assert float((solves[1] - vel).abs().max()) > 1e-3  # the step does something
    torch.testing.assert_close(solves[0], solves[1], **tight)
    assert torch.equal(solves[0][-2:], vel[-2:])

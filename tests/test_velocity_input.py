"""The relative velocity input (issue 24): the network of a body no wall reaches reads
velocities relative to each neighbourhood only, so a flying body is corrected alike at
any speed; near walls a warm start from an absolute-velocity network reads what it did."""

import pytest
import torch

from liphys.data import ParticleSequences
from liphys.errors import ConfigError
from liphys.models import SceneBatch, build_simulator
from liphys.models.cconv_net import Neighbourhoods
from liphys.models.simulator import velocity_features
from liphys.stages.stage_a import fine_tune_from, warm_start_from_sysid
from test_stage_a import _config

R = 0.08


@pytest.fixture(scope="module")
def sequences(tiny_particles):
    return ParticleSequences(tiny_particles / "test.h5")


def _block(n=4, at=(0.0, 2.0, 0.0)):
    g = torch.arange(n, dtype=torch.float32) * 2 * R
    block = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return block + torch.tensor(at)


def _item(seq, pos, vel):
    n = pos.shape[0]
    return dict(seq, pos=pos[None], vel=vel[None], viscosity=torch.full((n,), 0.1),
                density=torch.full((n,), 1000.0))  # fmt: skip


def _correction(model, item):
    """The network's correction of one step from the item's first frame."""
    (traj,) = model.rollout([item], 1, 1, sample=False)
    p, v = item["pos"][0], item["vel"][0]
    g = torch.tensor(model.config.gravity)
    dt = model.config.dt
    return traj[1] - (p + dt * v + 0.5 * dt * dt * g)


def _pushing(cfg):
    torch.manual_seed(0)
    model = build_simulator(cfg)
    with torch.no_grad():  # large enough that the velocity weights matter
        for p in model.transition.net.parameters():
            p.mul_(4.0)
    return model


def test_a_free_body_is_corrected_alike_at_any_speed(sequences):
    seq = sequences[0]
    pos = _block()
    stir = 0.3 * torch.randn(pos.shape, generator=torch.Generator().manual_seed(1))
    boost = torch.tensor([2.0, 3.0, -1.5])
    diff = {}
    for mode in ("absolute", "relative"):
        model = _pushing(_config("sysid", integrator="ballistic", velocity_input=mode))
        a = _correction(model, _item(seq, pos, stir))
        b = _correction(model, _item(seq, pos, stir + boost))
        assert float(a.abs().max()) > 1e-3  # the network does correct
        diff[mode] = float((a - b).abs().max())
    assert diff["relative"] < 1e-6 and diff["absolute"] > 1e-3, diff


def test_near_walls_a_warm_start_reads_the_absolute_velocity(sequences):
    """A layer on the floor (every particle within reach of many wall particles, γ = 1):
    the relative network warm-started from an absolute one corrects as it did, for a
    fine-tune and for a latent model warm-started from a Sys-ID one."""
    seq = sequences[0]
    box = seq["box"]
    floor = float(box[:, 1].min())
    centre = box.mean(0)
    g = torch.arange(4, dtype=torch.float32) * 2 * R - 3 * R
    x, z = torch.meshgrid(g + float(centre[0]), g + float(centre[2]), indexing="ij")
    pos = torch.stack([x.flatten(), torch.full((16,), floor + R), z.flatten()], 1)  # one layer
    vel = 0.3 * torch.randn(pos.shape, generator=torch.Generator().manual_seed(2))
    batch = SceneBatch.from_samples([_item(seq, pos, vel)], 4.5 * R)
    nbh = Neighbourhoods.search(pos, batch, 4.5 * R)
    rel, mean = velocity_features(vel, pos + batch.offset, batch.box, nbh, 4.5 * R)
    assert torch.allclose(rel + mean, vel, atol=1e-6)  # γ = 1 everywhere here
    src = _pushing(_config("sysid", integrator="ballistic"))
    dst = build_simulator(_config("sysid", integrator="ballistic", velocity_input="relative"))
    fine_tune_from(dst, src)
    item = _item(seq, pos, vel)
    assert torch.allclose(_correction(dst, item), _correction(src, item), atol=1e-5)
    prob = build_simulator(
        _config("probabilistic", integrator="ballistic", velocity_input="relative")
    )
    warm_start_from_sysid(prob, src)
    w = prob.transition.net.dense0.weight
    ws = src.transition.net.dense0.weight
    assert torch.equal(w[:, 1:4], ws[:, 1:4]) and torch.equal(w[:, 4:7], ws[:, 1:4])
    assert torch.equal(w[:, 7:9], ws[:, 4:6]) and not w[:, 9:].any()  # ν, ρ -> z0, z1
    with pytest.raises(ConfigError, match="velocity-input relative"):
        fine_tune_from(build_simulator(_config("sysid", integrator="ballistic")), dst)
    with pytest.raises(ConfigError, match="velocity input"):
        _config("sysid", velocity_input="galilean")


def test_velocity_features_pass_gradcheck(sequences):
    seq = sequences[0]
    box = seq["box"].double()
    pos = _block(3, (0.0, float(box[:, 1].min()) + 3 * R, 0.0)).double()
    pos = pos + 0.02 * torch.randn(pos.shape, generator=torch.Generator().manual_seed(3),
                                   dtype=torch.float64)  # fmt: skip
    vel = torch.randn(pos.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    batch = SceneBatch.from_samples([_item(seq, pos.float(), vel.float())], 4.5 * R)
    q0 = pos + batch.offset.double()
    nbh = Neighbourhoods.search(pos.float(), batch, 4.5 * R)
    boxq = batch.box.double()
    rel, mean = velocity_features(vel, q0, boxq, nbh, 4.5 * R)
    gate = mean.norm(dim=1) / (vel - rel).norm(dim=1)  # γ: the share of v̄ passed on
    assert float(gate.min()) < 0.99 and float(gate.max()) > 0.01  # partly near the floor

    def f(v, q):
        return torch.cat(velocity_features(v, q, boxq, nbh, 4.5 * R), 1)

    assert torch.autograd.gradcheck(f, (vel.requires_grad_(), q0.clone().requires_grad_()))

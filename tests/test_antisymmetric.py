"""DMCF's antisymmetric last layer (issue 24's lever, issue 27's DMCF): an odd kernel, the
pairwise sum against a brute-force evaluation, momentum by construction, gradcheck, and
warm starts from a network that ends in a CConv and a dense layer."""

import pytest
import torch

from liphys.data import ParticleSequences
from liphys.errors import ConfigError
from liphys.models import SceneBatch, build_simulator
from liphys.models.cconv_net import AntisymmetricConv, Neighbourhoods
from liphys.stages.stage_a import fine_tune_from
from test_stage_a import _config
from test_velocity_input import R, _block, _correction, _item, _pushing


@pytest.fixture(scope="module")
def sequences(tiny_particles):
    return ParticleSequences(tiny_particles / "test.h5")


def _net_inputs(seq, pos):
    batch = SceneBatch.from_samples([_item(seq, pos, torch.zeros_like(pos))], 4.5 * R)
    nbh = Neighbourhoods.search(pos, batch, 4.5 * R)
    return batch, nbh


def test_the_kernel_is_odd_and_the_layer_is_the_pairwise_sum(sequences):
    """W(-r) = -W(r) on the op's own interpolation, and the layer equals
    Σ_j (h_i + h_j) W(x_j - x_i) written pair by pair, over fluid neighbours and the
    wall particles in reach (h_b from their normals)."""
    torch.manual_seed(0)
    model = build_simulator(_config("sysid", antisymmetric=True, backend="plain"))
    anti = model.transition.net.anti
    g = torch.Generator().manual_seed(1)
    floor = float(sequences[0]["box"][:, 1].min())
    pos = 3 * R * torch.rand(12, 3, generator=g) + torch.tensor([0.0, floor + 0.5 * R, 0.0])
    batch, nbh = _net_inputs(sequences[0], pos)
    assert nbh.boundary.point_index.numel() > 10 and nbh.fluid.point_index.numel() > 20
    h = torch.rand(12, anti.weight.shape[3], generator=g)
    hb = torch.relu(anti.box(batch.box_normals)).detach()
    q = pos + batch.offset
    w = anti.kernel().detach()
    conv = anti._feat
    want = torch.zeros(12, w.shape[4])
    pairs = [
        (a, q[b], h[b])
        for a, b in zip(nbh.fluid.query_index.tolist(), nbh.fluid.point_index.tolist(), strict=True)
    ]
    pairs += [(a, batch.box[b], hb[b]) for a, b in zip(nbh.boundary.query_index.tolist(),
                                                      nbh.boundary.point_index.tolist(),
                                                      strict=True)]  # fmt: skip
    for a, at, hj in pairs:
        kern = []
        for rel in (at - q[a], q[a] - at):  # the partner seen from a, and the reverse (-r)
            x = torch.stack([torch.zeros(3), rel])
            f = torch.zeros(2, w.shape[3])
            f[1] = h[a] + hj
            conv.weight = w
            kern.append(conv(f, x, x[:1])[0])
        assert torch.allclose(kern[0], -kern[1], atol=1e-6)  # odd
        want[a] += kern[0]
    with torch.no_grad():
        got = anti(h, q, batch, nbh, None, None, torch.relu)
    assert torch.allclose(got, want, atol=1e-5), float((got - want).abs().max())


def test_a_free_body_keeps_its_momentum_whatever_the_weights(sequences):
    seq = sequences[0]
    pos = _block()
    stir = 0.3 * torch.randn(pos.shape, generator=torch.Generator().manual_seed(1))
    for anti in (False, True):
        model = _pushing(_config("sysid", integrator="ballistic", antisymmetric=anti))
        corr = _correction(model, _item(seq, pos, stir))
        assert float(corr.abs().max()) > 1e-3  # the network does correct
        net = float(corr.sum(0).abs().max())
        assert (net < 1e-5) if anti else (net > 1e-3), (anti, net)


def test_the_layer_passes_gradcheck(sequences):
    torch.manual_seed(0)
    anti = AntisymmetricConv(3, 2, 4.5 * R, 4, "plain").double()  # narrow: a fast check
    seq = sequences[0]
    floor = float(seq["box"][:, 1].min())
    pos = _block(2, (0.0, floor + 2 * R, 0.0))  # walls within reach: both sums count
    # off the grid: no pair on a face of the ball-to-cube mapping, where it has a kink
    pos = pos + 0.1 * R * torch.rand(pos.shape, generator=torch.Generator().manual_seed(5))
    batch, nbh = _net_inputs(seq, pos)
    assert nbh.boundary.point_index.numel() > 0
    batch.box, batch.box_normals = batch.box.double(), batch.box_normals.double()
    q = (pos + batch.offset).double().requires_grad_()
    h = torch.rand(8, 3, dtype=torch.float64).requires_grad_()

    def f(h, q):
        return anti(h, q, batch, nbh, None, None, torch.relu)

    assert torch.autograd.gradcheck(f, (h, q))
    (gw,) = torch.autograd.grad(f(h, q).square().sum(), anti.weight)
    assert float(gw.abs().max()) > 0


def test_warm_starts_into_the_antisymmetric_layer(sequences):
    """A CConv-and-dense last block becomes the odd part of its kernel; the rest of the
    network is copied; going back is refused by name."""
    src = _pushing(_config("sysid", integrator="ballistic"))
    dst = build_simulator(_config("sysid", integrator="ballistic", antisymmetric=True))
    fine_tune_from(dst, src)
    a, b = src.transition.net, dst.transition.net
    last = len(b.convs)
    k = a.convs[last].weight
    assert torch.allclose(b.anti.kernel(), 0.5 * (k - k.flip(0, 1, 2)))
    assert torch.equal(a.convs[0].weight, b.convs[0].weight)
    assert torch.equal(a.dense0.weight, b.dense0.weight)
    with pytest.raises(ConfigError, match="antisymmetric"):
        fine_tune_from(build_simulator(_config("sysid", integrator="ballistic")), dst)

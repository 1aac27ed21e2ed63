"""Table 2's network baselines (issue 27, models.networks): TIE's implicit edges against
explicit per-pair edges, and what every particle network must respect (translation,
the order of the particles)."""

import pytest
import torch

from liphys.data import ParticleSequences
from liphys.errors import ConfigError
from liphys.models import build_simulator
from liphys.models.networks import _TIEBlock
from liphys.stages.stage_a import fine_tune_from
from test_stage_a import _config
from test_velocity_input import _block, _correction, _item


@pytest.fixture(scope="module")
def sequences(tiny_particles):
    return ParticleSequences(tiny_particles / "test.h5")


def test_implicit_edges_equal_explicit_ones():
    """Σ_j a_ij (r_i - s_j) with a softmax over each receiver's senders, written pair by
    pair, is what the block aggregates from per-particle tokens."""
    torch.manual_seed(0)
    block = _TIEBlock(8, 2).double()
    n, nb = 6, 3
    h, hb = torch.randn(n, 8, dtype=torch.float64), torch.randn(nb, 8, dtype=torch.float64)
    q = torch.randn(n + nb, 3, dtype=torch.float64)
    pairs = [(0, 1), (0, 2), (0, 7), (1, 0), (2, 6), (2, 8), (2, 3), (4, 5)]  # 3: none... 5
    i = torch.tensor([a for a, _ in pairs])
    j = torch.tensor([b for _, b in pairs])
    got = block(h, hb, q, i, j)
    x = block.norm(torch.cat([h, hb]))
    qry, key = block.qk(x).chunk(2, 1)
    want = torch.zeros(n, 8, dtype=torch.float64)
    for a in range(n):
        senders = [b for r, b in pairs if r == a]
        if not senders:
            continue
        for head in range(2):
            sl = slice(4 * head, 4 * head + 4)
            logits = torch.stack([(qry[a, sl] * key[b, sl]).sum() / 2.0 for b in senders])
            att = torch.softmax(logits, 0)
            for w, b in zip(att, senders, strict=True):
                edge = (
                    block.receiver(x[a])[sl]
                    + block.place(q[a])[sl]
                    - (block.sender(x[b])[sl] + block.place(q[b])[sl])
                )  # the explicit edge: receiver minus sender, with W (x_a - x_b) / R
                want[a, sl] += w * edge
    h1 = h + block.proj(want)
    want = h1 + block.mlp(block.norm2(h1))
    assert torch.allclose(got, want, atol=1e-10)


@pytest.mark.parametrize("kind", ["dpinet", "tie", "dmcf"])
def test_networks_are_translation_invariant_and_follow_the_particles(sequences, kind):
    torch.manual_seed(0)
    model = build_simulator(_config(kind, integrator="ballistic"))
    with torch.no_grad():  # untrained output layers start at zero: make them push
        for p in model.transition.net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    seq = sequences[0]
    pos = _block()
    vel = 0.3 * torch.randn(pos.shape, generator=torch.Generator().manual_seed(1))
    a = _correction(model, _item(seq, pos, vel))
    assert float(a.abs().max()) > 1e-4
    b = _correction(model, _item(seq, pos + torch.tensor([0.03, 0.05, -0.02]), vel))  # no wall near
    assert torch.allclose(a, b, atol=1e-5), float((a - b).abs().max())
    perm = torch.randperm(pos.shape[0], generator=torch.Generator().manual_seed(2))
    c = _correction(model, _item(seq, pos[perm], vel[perm]))
    assert torch.allclose(a[perm], c, atol=1e-5)


@pytest.mark.parametrize("kind", ["dpinet", "tie", "dmcf"])
def test_a_baseline_fine_tunes_from_its_own_kind(kind):
    """``--init RUN`` of the same kind copies every weight; a changed velocity input is
    remapped for DMCF's CConv and refused by name for the others."""
    torch.manual_seed(0)
    src = build_simulator(_config(kind, integrator="ballistic"))
    dst = build_simulator(_config(kind, integrator="ballistic"))
    fine_tune_from(dst, src)
    for (k, a), b in zip(src.state_dict().items(), dst.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    rel = build_simulator(_config(kind, integrator="ballistic", velocity_input="relative"))
    if kind == "dmcf":
        fine_tune_from(rel, src)
    else:
        with pytest.raises(ConfigError, match="cannot be remapped"):
            fine_tune_from(rel, src)

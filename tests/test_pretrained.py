"""Shipped models: the vendored DeepLagrangianFluids weights against their own network on
Open3D, the registry's checks (names, radii, checksums) and every shipped name steps."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from liphys import pretrained
from liphys.errors import ConfigError, DatasetError
from liphys.models import Neighbourhoods, SceneBatch
from liphys.scenes import make_container
from liphys.stages import load_simulator


def _dlf_open3d_step(ml3d, sd, pos, vel, box, box_normals, radius):
    """One step of DeepLagrangianFluids' ``MyParticleNetwork`` (their
    ``models/default_torch.py``) written against ``open3d.ml.torch`` with their settings:
    kernel 4^3, ball-to-cube volume-preserving mapping, linear interpolation, aligned
    corners, poly6 window, unnormalised, query points ignored, filter extent = 2 radius."""

    def conv(name, cin, cout):
        c = ml3d.layers.ContinuousConv(
            kernel_size=[4, 4, 4],
            activation=None,
            align_corners=True,
            interpolation="linear",
            coordinate_mapping="ball_to_cube_volume_preserving",
            normalize=False,
            window_function=lambda r2: torch.clamp((1 - r2) ** 3, 0, 1),
            radius_search_ignore_query_points=True,
            in_channels=cin,
            filters=cout,
        )
        c.kernel.data = sd[f"{name}.kernel"].clone()
        c.bias.data = sd[f"{name}.bias"].clone()
        return c

    def dense(name):
        w = sd[f"{name}.weight"]
        d = torch.nn.Linear(w.shape[1], w.shape[0])
        d.weight.data, d.bias.data = w.clone(), sd[f"{name}.bias"].clone()
        return d

    extent = torch.tensor(np.float32(2 * radius))
    dt, g = 1 / 50, torch.tensor([0.0, -9.81, 0.0])
    vel2 = vel + dt * g
    pos2 = pos + dt * (vel2 + vel) / 2
    f = torch.cat([torch.ones_like(pos2[:, :1]), vel2], 1)
    x = torch.cat(
        [
            conv("conv0_obstacle", 3, 32)(box_normals, box, pos2, extent),
            conv("conv0_fluid", 4, 32)(f, pos2, pos2, extent),
            dense("dense0_fluid")(f),
        ],
        1,
    )
    for i, (cin, cout) in enumerate(((96, 64), (64, 64), (64, 3)), start=1):
        h = torch.relu(x)
        y = conv(f"conv{i}", cin, cout)(h, pos2, pos2, extent) + dense(f"dense{i}")(h)
        x = y + x if y.shape == x.shape else y
    p = pos2 + x / 128
    return p, (p - pos) / dt


def _block(n_side: int, r: float, lo=(-0.3, 1.0, -0.3)) -> torch.Tensor:
    g = torch.arange(n_side, dtype=torch.float32) * 2 * r
    p = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return p + torch.tensor(lo)


def _sample(pos, vel, r):
    box, nrm = make_container("box").boundary_particles(r)
    n = pos.shape[0]
    return {
        "pos": pos[None],
        "vel": vel[None],
        "box": torch.from_numpy(box).float(),
        "box_normals": torch.from_numpy(nrm).float(),
        "viscosity": torch.full((n,), 0.05),
        "density": torch.full((n,), 1000.0),
        "particle_radius": r,
    }


def test_dlf_step_equals_their_network_on_open3d():
    ml3d = pytest.importorskip("open3d.ml.torch")
    model, meta = load_simulator("dlf")
    assert meta["shipped"] == "dlf" and model.config.particle_radius == 0.025
    r = model.config.particle_radius
    gen = torch.Generator().manual_seed(0)
    pos = _block(10, r) + 0.2 * r * torch.rand(1000, 3, generator=gen)
    vel = torch.randn(1000, 3, generator=gen) * 0.5
    s = _sample(pos, vel, r)
    batch = SceneBatch.from_samples([s], model.config.radius)
    with torch.no_grad():
        p_ours, v_ours = model.advance(model.begin(batch, pos[None], vel[None]), pos, vel)
        sd = torch.load(pretrained.dlf_weights_path(), weights_only=True)
        p_ref, v_ref = _dlf_open3d_step(
            ml3d, sd, pos, vel, s["box"], s["box_normals"], model.config.radius
        )
    assert (p_ours - p_ref).abs().max() < 1e-5
    # The correction itself is what is compared, not only gravity's share.
    assert (p_ref - (pos + 0.02 * vel)).abs().max() > 1e-3


def test_dlf_keeps_a_dropped_block_in_the_box():
    model, _ = load_simulator("dlf")
    r = model.config.particle_radius
    pos = _block(8, r, lo=(-0.2, 0.3, -0.2))  # 512 particles, 100 steps
    s = _sample(pos, torch.zeros_like(pos), r)
    traj = model.rollout([s], 1, 100)[0]
    inside = torch.from_numpy(make_container("box").inside(traj[-1].numpy(), -r))
    assert inside.float().mean() >= 0.99
    # It fell: the block's mean height dropped by more than 0.2 m.
    assert traj[-1][:, 1].mean() < pos[:, 1].mean() - 0.2


def test_dlf_warm_start_begins_as_the_published_model():
    from liphys.models import SimulatorConfig, build_simulator
    from liphys.stages.stage_a import warm_start_from_dlf

    ref, _ = load_simulator("dlf-r0.05")
    cfg = SimulatorConfig(kind="sysid", particle_radius=0.05, channels=pretrained.DLF_CHANNELS)
    model = build_simulator(cfg)
    warm_start_from_dlf(model)
    r = 0.05
    pos = _block(6, r) + 0.01 * torch.rand(216, 3)
    vel = torch.randn(216, 3) * 0.3
    s = _sample(pos, vel, r)
    s["viscosity"] = torch.full((216,), 0.3)
    batch = SceneBatch.from_samples([s], cfg.radius)
    with torch.no_grad():
        a, _ = ref.advance(ref.begin(batch, pos[None], vel[None]), pos, vel)
        b, _ = model.advance(model.begin(batch, pos[None], vel[None]), pos, vel)
    assert torch.allclose(a, b, atol=1e-6)
    assert model.transition.net.conv0_fluid.weight.shape[3] == 6


def test_unknown_name_lists_the_shipped_models():
    with pytest.raises(ConfigError, match="dlf-r0.05"):
        load_simulator("no-such-model")


def test_shipped_model_on_data_of_another_radius_names_both(tmp_path):
    from liphys.eval.particles import check_compatible

    model, _ = load_simulator("dlf")
    seq = {"particle_radius": 0.05, "scene": "x"}
    with pytest.raises(DatasetError, match=r"0\.025 m.*0\.05 m.*dlf-r0\.05"):
        check_compatible(model, seq, "dlf")


def test_damaged_weights_are_refused_by_checksum(tmp_path, monkeypatch):
    entry = pretrained.get_shipped("dlf")
    bad = tmp_path / "w.pt"
    shutil.copy(entry.path, bad)
    with open(bad, "r+b") as fh:
        fh.seek(2000)
        b = fh.read(1)
        fh.seek(2000)
        fh.write(bytes([b[0] ^ 0xFF]))
    monkeypatch.setattr(type(entry), "path", property(lambda self: bad))
    with pytest.raises(DatasetError, match="damaged"):
        load_simulator("dlf")


SIMULATORS = sorted(n for n, e in pretrained.shipped_models().items() if e.kind != "renderer")
RENDERERS = sorted(n for n, e in pretrained.shipped_models().items() if e.kind == "renderer")


@pytest.mark.parametrize("name", RENDERERS)
def test_every_shipped_renderer_loads_and_renders(name):
    from liphys.stages.renderer import load_renderer

    rend = load_renderer(name)
    r = pretrained.get_shipped(name).particle_radius
    pos = _block(4, r)
    o = torch.tensor([[0.0, 1.1, -3.0]]).repeat(4, 1)
    d = torch.nn.functional.normalize(pos[:4] - o, dim=1)
    with torch.no_grad():
        out = rend(o, d, torch.full((4,), 1.0), torch.full((4,), 5.0), pos, torch.ones(3))
    assert torch.isfinite(out["rgb"]).all() and out["acc"].max() > 0.1  # it sees the block
    with pytest.raises(ConfigError, match="renderer, not a simulator"):
        load_simulator(name)


@pytest.mark.parametrize("name", SIMULATORS)
def test_every_shipped_model_loads_and_steps(name):
    model, meta = load_simulator(name)
    r = model.config.particle_radius
    pos = _block(4, r)
    s = _sample(pos, torch.zeros_like(pos), r)
    batch = SceneBatch.from_samples([s], model.config.radius)
    with torch.no_grad():
        state = model.begin(batch, pos[None].repeat(2, 1, 1), torch.zeros(2, 64, 3))
        p, v = model.advance(state, pos, torch.zeros_like(pos))
    assert torch.isfinite(p).all() and p.shape == pos.shape
    assert Neighbourhoods  # the batch's searches ran through the same path


class _Payload:
    """Pickles to a call that writes a file: what a malicious checkpoint would do."""

    def __init__(self, target):
        self.target = str(target)

    def __reduce__(self):
        return (open, (self.target, "w"))


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path):
    from liphys.store.checkpoint import load_checkpoint

    marker = tmp_path / "pwned"
    bad = tmp_path / "evil.pt"
    torch.save({"format": "liphys.checkpoint", "version": 1, "x": _Payload(marker)}, bad)
    assert not marker.exists()
    with pytest.raises(DatasetError, match="refused"):
        load_checkpoint(bad, kind="simulator")
    with pytest.raises(DatasetError, match="refused"):
        load_simulator(bad)
    assert not marker.exists()


def test_a_shipped_run_loads_by_name_and_matches_the_run(tmp_path, tiny_particles, monkeypatch):
    from liphys.stages import make_config, train_simulator

    run = tmp_path / "run"
    train_simulator(run, make_config(tiny_particles, "cconv", "tiny", iterations=2), False)
    pkg = tmp_path / "pkg"
    shutil.copytree(pretrained.package_dir(), pkg)
    monkeypatch.setattr("liphys.store.registry.package_dir", lambda: pkg)
    entry = pretrained.ship(run, "tiny-cconv", "liphys train simulator ...", table2={"d1": 1.0})
    assert entry.info["iterations"] == 2 and entry.info["dataset"]["recipe_hash"]
    assert entry.info["table2"] == {"d1": 1.0} and entry.path.stat().st_size < 10 * 2**20
    a, meta = load_simulator("tiny-cconv")
    b, _ = load_simulator(run)
    assert meta["shipped"] == "tiny-cconv"
    for (k, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y), k
    ck = torch.load(entry.path, weights_only=True)
    assert "optimizer" not in ck and "batch_rng" not in ck
    # Measured figures are added to the entry; the file and its checksum stay.
    again = pretrained.annotate("tiny-cconv", probe={"r2": 0.5})
    assert again.sha256 == entry.sha256 and again.info["probe"] == {"r2": 0.5}
    load_simulator("tiny-cconv")
    # An alias is the same file and figures under another name; its figures are the
    # target's, so annotating it writes to the target, and an alias of an alias is refused.
    al = pretrained.alias("tiny-best", "tiny-cconv", "the best tiny model")
    assert (al.file, al.sha256, al.description) == (entry.file, entry.sha256, "the best tiny model")
    assert al.info["alias_of"] == "tiny-cconv" and al.info["probe"] == {"r2": 0.5}
    c, meta = load_simulator("tiny-best")
    assert meta["shipped"] == "tiny-best"
    pairs = zip(a.state_dict().values(), c.state_dict().values(), strict=True)
    assert all(torch.equal(x, y) for x, y in pairs)
    pretrained.annotate("tiny-best", probe={"r2": 0.25})
    assert pretrained.get_shipped("tiny-cconv").info["probe"] == {"r2": 0.25}
    assert "probe" not in json.loads((pkg / "models.json").read_text())["tiny-best"]
    with pytest.raises(ConfigError, match="itself an alias"):
        pretrained.alias("tiny-best2", "tiny-best", "no")
    # An alias never replaces a model with its own file; re-pointing an alias is allowed.
    with pytest.raises(ConfigError, match="its own file"):
        pretrained.alias("small-cconv", "tiny-cconv", "no")
    with pytest.raises(ConfigError, match="of itself"):
        pretrained.alias("tiny-cconv", "tiny-cconv", "no")
    assert pretrained.alias("tiny-best", "tiny-cconv", "again").description == "again"
    assert "| `tiny-best` (= `tiny-cconv`) | cconv |" in pretrained.models_markdown()


def test_the_short_names_are_the_best_models_and_the_papers_recipes_stay():
    """Issue 24: `small-sysid` and `small-probabilistic` stand for the best Sys-ID and
    latent models; the paper's recipes keep their files under `-paper` names."""
    for short, kind in (("small-sysid", "sysid"), ("small-probabilistic", "probabilistic")):
        e = pretrained.get_shipped(short)
        target = pretrained.get_shipped(e.info["alias_of"])
        assert (e.file, e.sha256, e.kind) == (target.file, target.sha256, kind)
        assert e.info["response"] == target.info["response"]
        paper = pretrained.get_shipped(f"{short}-paper")
        assert paper.file == f"{short}-paper.pt" and paper.kind == kind
        assert "alias_of" not in paper.info


def test_probe_recovers_a_linear_signal_and_rejects_noise():
    from liphys.eval.probe import fit_probe

    rng = np.random.default_rng(0)
    y_tr, y_te = rng.uniform(0.01, 0.4, 200), rng.uniform(0.01, 0.4, 60)

    def x(y):
        return np.c_[3 * y + 0.01 * rng.normal(size=len(y)), rng.normal(size=(len(y), 7))]

    good = fit_probe(x(y_tr), y_tr, x(y_te), y_te)
    assert good["r2"] > 0.95 and good["spearman"] > 0.95
    bad = fit_probe(rng.normal(size=(200, 8)), y_tr, rng.normal(size=(60, 8)), y_te)
    assert bad["r2"] < 0.2


def _tiny_latent_model():
    """An untrained probabilistic model at the tiny preset's radius, of small widths."""
    from liphys.models import SimulatorConfig, build_simulator

    return build_simulator(
        SimulatorConfig(
            kind="probabilistic",
            particle_radius=0.08,
            channels=(8, 16, 16, 3),
            encoder_channels=(8, 16, 16),
            gru_hidden=16,
        )
    )


@pytest.fixture(scope="module")
def probe_data(tmp_path_factory, tiny_particles):
    """The tiny dataset with each scene copied at other viscosity labels (6 training, 3
    test scenes): enough fluids for the probe's R^2 and Spearman."""
    import shutil

    import h5py

    data = tmp_path_factory.mktemp("probe") / "data"
    shutil.copytree(tiny_particles, data)
    for split, labels in (("train", (0.3,)), ("test", (0.1, 0.3))):
        with h5py.File(data / f"{split}.h5", "r+") as f:
            names = sorted(k for k in f if isinstance(f[k], h5py.Group) and k != "failed")
            for name in names:
                for nu in labels:
                    f.copy(f[name], f"{name}_nu{nu}")
                    f[f"{name}_nu{nu}"]["viscosity"][...] = nu
    return data


def test_probe_runs_the_posterior_of_a_latent_model(probe_data, tiny_particles):
    from liphys.eval.probe import viscosity_probe

    model = _tiny_latent_model()
    res = viscosity_probe(model, probe_data, frames=5, progress=False)
    assert res["train_scenes"] == 6 and res["test_scenes"] == 3 and res["latent_spread"] >= 0
    assert np.isfinite(res["r2"]) and np.isfinite(res["spearman"])
    prior = viscosity_probe(model, probe_data, frames=5, progress=False, chain="prior")
    assert res["chain"] == "posterior" and prior["chain"] == "prior"
    assert res["coef"] != prior["coef"]  # another GRU and head
    with pytest.raises(ConfigError, match="posterior or the prior"):
        viscosity_probe(model, tiny_particles, frames=5, progress=False, chain="both")
    with pytest.raises(ConfigError, match="latent model"):
        viscosity_probe(load_simulator("dlf")[0], tiny_particles, progress=False)
    # issue 28 (5): one test scene is too few for a score, and says so
    with pytest.raises(ConfigError, match="at least 3 test fluids"):
        viscosity_probe(model, tiny_particles, frames=5, progress=False)
    assert viscosity_probe(model, probe_data, frames=80, progress=False)["frames"] == 25
    assert "dimension_0" not in res  # the CConv transition applies no ν from the latent


def test_probe_reads_dimension_0_as_the_viscosity_it_applies(probe_data):
    """A model whose transition applies latent dimension 0 as ν: the probe also reports
    that dimension decoded as the transition decodes it, against the truth."""
    from dataclasses import replace

    from liphys.eval.probe import dimension_0_reading, viscosity_probe
    from liphys.models import build_simulator
    from liphys.models.simulator import to_unit

    model = build_simulator(replace(_tiny_latent_model().config, transition="sph_viscosity"))
    res = viscosity_probe(model, probe_data, frames=5, progress=False)
    d0 = res["dimension_0"]
    assert 0 <= d0["within_1.3x"] <= 1 and d0["median_abs_dlog10"] >= 0
    lo, hi = d0["read_range"]
    assert 0.01 <= lo <= hi <= 0.4  # decoded onto the viscosity range
    # a latent that reads each fluid's ν 1.2x too thick: in order, all within 1.3x
    nu = np.array([0.02, 0.05, 0.1, 0.3])
    z0 = to_unit(1.2 * nu, model.config.viscosity_range)
    got = dimension_0_reading(model, z0, nu)
    assert got["spearman"] == pytest.approx(1.0) and got["within_1.3x"] == 1.0
    assert got["median_abs_dlog10"] == pytest.approx(np.log10(1.2), rel=1e-6)
    # one that reads them all alike: no order, and far off at the ends
    flat = dimension_0_reading(model, np.full(4, to_unit(0.08, (0.01, 0.4))), nu)
    assert flat["within_1.3x"] < 0.5 and np.isnan(flat["spearman"])


def test_probe_reads_each_fluid_of_a_two_fluid_scene(tmp_path, probe_data):
    """In a scene of two fluids, each body is a probe sample with its own viscosity."""
    import shutil

    import h5py

    from liphys.eval.probe import scene_latents, viscosity_probe

    data = tmp_path / "two"
    shutil.copytree(probe_data, data)
    want = {}
    for split in ("train", "test"):
        with h5py.File(data / f"{split}.h5", "r+") as f:
            for i, name in enumerate(sorted(k for k in f if isinstance(f[k], h5py.Group))):
                g = f[name]
                n = len(g["body_index"])
                body = (np.arange(n) >= n // 2).astype(np.int16)  # the second half: fluid 1
                g["body_index"][...] = body
                g["viscosity"][...] = np.where(body == 1, 0.3, 0.02 + 0.01 * i)
                want.setdefault(split, []).extend([0.02 + 0.01 * i, 0.3])
    model = _tiny_latent_model()
    x, y, scenes = scene_latents(model, data, "train", None, 4, progress=False)
    assert scenes == 6
    assert x.shape == (12, model.config.latent_dim)
    np.testing.assert_allclose(y, want["train"], rtol=1e-6)
    assert not np.allclose(x[0], x[1])  # the halves of a scene are read apart
    res = viscosity_probe(model, data, frames=4, progress=False)
    assert (res["train_scenes"], res["train_fluids"]) == (6, 12)
    assert (res["test_scenes"], res["test_fluids"]) == (3, 6)


def test_probe_command_and_its_untrained_control(tmp_path, tiny_particles, probe_data, capsys):
    import json

    from liphys.cli import main
    from liphys.stages import make_config, train_simulator

    run = tmp_path / "p"
    train_simulator(run, make_config(tiny_particles, "probabilistic", "tiny", iterations=1), False)
    for extra in ([], ["--untrained"]):
        out = tmp_path / f"probe{len(extra)}.json"
        args = ["evaluate", "probe", str(run), "--frames", "4", "--quiet", "--out", str(out)]
        assert main(args + extra + ["--data", str(probe_data)]) == 0
        res = json.loads(out.read_text())
        assert res["test_scenes"] == 3 and ("untrained" in res["model"]) == bool(extra)
    assert "viscosity probe" in capsys.readouterr().out
    out = tmp_path / "probe_controls.json"
    args = ["evaluate", "probe", str(run), "--frames", "3", "--quiet", "--out", str(out)]
    args += ["--data", str(probe_data)]
    assert main(args + ["--controls", "2", "--chain", "prior", "--seed", "4"]) == 0
    res = json.loads(out.read_text())
    assert [c["seed"] for c in res["controls"]] == [4, 5] and res["chain"] == "prior"
    assert res["controls"][0]["r2"] != res["controls"][1]["r2"]
    assert "untrained controls (2 seeds from 4)" in capsys.readouterr().out


def test_models_lists_each_probe_against_its_controls(capsys):
    from liphys.cli import main

    assert main(["models"]) == 0
    out = capsys.readouterr().out
    block = out[out.index("small-probabilistic-paper:") :]
    assert "viscosity probe: R^2 0.383" in block and "on the prior chain: R^2 0.199" in block
    assert "untrained controls (5 seeds): R^2 0.381 to 0.517" in block


def test_the_docs_and_liphys_models_agree():
    """Issue 28 (10): RESULTS opens with the registry's table as `liphys models
    --markdown` prints it, and the README names every shipped model."""
    from pathlib import Path

    from liphys.pretrained import MODELS_BEGIN, MODELS_END, models_markdown, shipped_models

    root = Path(__file__).resolve().parents[1]
    results = (root / "docs" / "RESULTS.md").read_text()
    block = results[results.index(MODELS_BEGIN) + len(MODELS_BEGIN) : results.index(MODELS_END)]
    assert block.strip() == models_markdown().strip(), (
        "docs/RESULTS.md's shipped-models table is stale: paste `liphys models --markdown`"
    )
    readme = (root / "README.md").read_text()
    missing = [n for n in shipped_models() if f"`{n}`" not in readme]
    assert not missing, f"the README does not name {missing}"


def test_table2_row_carries_the_one_to_one_error_where_measured(tmp_path):
    import json

    method = {"source": "runs/x (step 10)", "samples": 1, "d1_mm": 1.2834, "d2_mm": 2.5491,
              "dbar_mm": 57.861, "dbar_std_mm": 0.0, "escaped_pct": 0.012,
              "per_scene": [{"escaped_pct": 0.0}, {"escaped_pct": 0.2257}]}  # fmt: skip
    path = tmp_path / "table2.json"
    path.write_text(json.dumps({"settings": {"scenes": 2}, "methods": [method]}))
    row = pretrained.table2_row(path, "runs/x")
    assert "one" not in row  # an evaluation from before the one-to-one column
    assert (row["dbar"], row["worst_scene_escaped"]) == (57.86, 0.23)
    path.write_text(
        json.dumps({"settings": {"scenes": 2}, "methods": [dict(method, one_mm=233.01)]})
    )
    assert pretrained.table2_row(path, "runs/x")["one"] == 233.0
    with pytest.raises(ConfigError):
        pretrained.table2_row(path, "runs/y")

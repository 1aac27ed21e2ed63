"""PAC-NeRF's MLS-MPM (issue 27): free fall, conservation, walls, viscosity, gradients."""

import math

import numpy as np
import pytest
import torch

from liphys.errors import ConfigError
from liphys.models import SimulatorConfig, build_simulator
from liphys.models.cconv_net import SceneBatch
from liphys.models.mpm import MPMGrid, crop_blocks, mpm_substep
from liphys.scenes import make_container

R = 0.05


def _scene(centre, n=4, velocity=(0.0, 0.0, 0.0), nu=0.1, container="box", frames=2):
    """A cube of n^3 particles at spacing 2r about ``centre``, its first frames."""
    g = (np.arange(n) - (n - 1) / 2) * 2 * R
    cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + np.asarray(centre)
    box, normals = make_container(container).boundary_particles(R)
    pos = torch.tensor(cube, dtype=torch.float32)[None].repeat(frames, 1, 1)
    vel = torch.tensor(velocity, dtype=torch.float32).expand_as(pos).clone()
    m = pos.shape[1]
    return {
        "pos": pos, "vel": vel, "box": torch.tensor(box, dtype=torch.float32),
        "box_normals": torch.tensor(normals, dtype=torch.float32),
        "viscosity": torch.full((m,), nu), "density": torch.full((m,), 1000.0),
        "particle_radius": R, "body_index": torch.zeros(m, dtype=torch.long), "scene": "cube",
    }  # fmt: skip


def _mpm(**kw):
    return build_simulator(SimulatorConfig(kind="mpm", particle_radius=R, **kw))


def test_a_free_body_falls_on_its_parabola_without_changing_shape():
    """Far from every wall the MPM is symplectic Euler on the grid: after n substeps of dt
    a body's centre is x0 + n dt v0 + g dt^2 n (n + 1) / 2 exactly, and a body moving as
    one keeps its shape (no velocity gradient, no stress)."""
    sim = _mpm()
    s = _scene((0.0, 2.5, 0.0), velocity=(0.7, 1.5, -0.4))
    out = sim.rollout([s], 1, 10)[0]
    n = 10 * sim.config.mpm_substeps
    dt = sim.config.dt / sim.config.mpm_substeps
    v0, g = np.array([0.7, 1.5, -0.4]), np.array([0.0, -9.81, 0.0])
    want = s["pos"][0].numpy().mean(0) + n * dt * v0 + g * dt**2 * n * (n + 1) / 2
    assert np.abs(out[-1].numpy().mean(0) - want).max() < 1e-5
    shape = (out[-1] - out[-1].mean(0)) - (out[0] - out[0].mean(0))
    assert float(shape.abs().max()) < 1e-5


def test_stresses_conserve_momentum_and_viscosity_damps_a_stirred_body():
    """Internal forces (pressure, viscosity) move no centre of mass: a stirred free body's
    mean velocity changes by g t alone; a thick fluid loses its stirring, a thin one keeps
    most of it (a smooth stirring the grid resolves: 8 points a cell)."""
    spread = {}
    for nu in (0.01, 0.4):
        s = _scene((0.0, 2.5, 0.0), n=6, nu=nu)
        p0, k = s["pos"][0], math.pi / 0.3
        sines = [torch.sin(k * (p0[:, 1] - 2.5)), torch.sin(k * p0[:, 2]), torch.sin(k * p0[:, 0])]
        stir = 0.5 * torch.stack(sines, 1)
        s["vel"] = s["vel"] + stir
        sim = _mpm()
        state = sim.begin(SceneBatch.from_samples([s], sim.config.radius), s["pos"], s["vel"])
        p, v = s["pos"][-1], s["vel"][-1]
        for _ in range(5):
            p, v = sim.advance(state, p, v)
        want = stir.mean(0) + torch.tensor([0.0, -9.81, 0.0]) * 5 * sim.config.dt
        assert float((v.mean(0) - want).abs().max()) < 1e-5
        spread[nu] = float((v - v.mean(0)).norm(dim=1).mean())
    assert spread[0.4] < 0.8 * spread[0.01]


def test_a_dropped_block_stays_in_the_box_and_a_thin_fluid_spreads_further():
    """The walls hold the fluid (every particle inside the container's boundary particles
    on every frame, without a clamp), and a thin fluid spreads wider than a thick one."""
    width = {}
    for nu in (0.01, 0.4):
        s = _scene((0.0, 0.6, 0.0), n=4, nu=nu)
        out = _mpm().rollout([s], 1, 25)[0]
        lo, hi = s["box"].min(0).values, s["box"].max(0).values
        assert bool(((out > lo) & (out < hi)).all()), f"nu {nu} left the box"
        assert float(out[-1][:, 1].mean()) < 0.35  # it fell onto the floor
        width[nu] = float(out[-1][:, [0, 2]].std(0).mean())
    assert width[0.01] > 1.5 * width[0.4]


def test_scenes_of_a_batch_run_as_they_run_alone():
    """A batch lays its scenes side by side, each in its own container: two scenes run
    together give what each gives alone."""
    a = _scene((0.0, 0.5, 0.0), n=3, nu=0.02)
    b = _scene((0.2, 0.7, 0.1), n=3, nu=0.3)
    sim = _mpm()
    both = sim.rollout([a, b], 1, 8)
    for s, got in zip((a, b), both, strict=True):
        assert float((got - sim.rollout([s], 1, 8)[0]).abs().max()) < 1e-5


def test_density_is_mass_a_heavy_fluid_ends_lower():
    """Density is the points' mass (the two-fluid scenes' role for it): a block dropped
    onto another ends further below it when it is the heavier of the two (2000 on 500
    kg/m^3) than when it is the lighter (500 on 2000)."""
    top = _scene((0.0, 0.75, 0.0), n=3, nu=0.02)
    bottom = _scene((0.0, 0.3, 0.0), n=3, nu=0.02)
    s = dict(top)
    for k, axis in (("pos", 1), ("vel", 1), ("viscosity", 0), ("body_index", 0)):
        s[k] = torch.cat([top[k], bottom[k]], axis)
    below = []
    for rho_top, rho_bottom in ((2000.0, 500.0), (500.0, 2000.0)):
        s["density"] = torch.cat([torch.full((27,), rho_top), torch.full((27,), rho_bottom)])
        y = _mpm().rollout([s], 1, 40)[0][-1][:, 1]
        below.append(float(y[27:].mean() - y[:27].mean()))  # how far the top block sank
    assert below[0] > below[1] + 0.1


def test_the_pillar_is_a_wall_too():
    """Walls come from the scene's boundary particles: a block dropped beside the pillar
    spreads against it and never enters it."""
    out = _mpm().rollout([_scene((0.3, 0.8, 0.0), n=4, nu=0.05, container="pillar")], 1, 30)[0]
    r_xz = out[:, :, [0, 2]].norm(dim=2)
    assert float(r_xz.min()) > 0.1 - 0.5 * R  # the pillar's radius is 0.1 m


def test_the_substep_passes_gradcheck():
    """Through positions, velocities, affine velocities, volume ratios, viscosities and densities,
    in float64, on a small grid: one particle's 8 points, one of whose nodes is a wall
    the points move into (the separating slip's active side)."""
    dx = 2 * R
    origin = torch.zeros(3, dtype=torch.float64)
    normal = torch.zeros(6**3, 3, dtype=torch.float64)
    normal[(2 * 6 + 1) * 6 + 2] = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    field = MPMGrid(origin, (6, 6, 6), dx, normal)
    grid = crop_blocks(
        [field],
        torch.full((8, 3), 2.5 * dx, dtype=torch.float64),
        torch.zeros(8, dtype=torch.long),
        6,
    )
    assert grid.n_nodes == 6**3  # the whole field: its one wall node stays in
    torch.manual_seed(1)
    kids = torch.tensor([[a, b, c] for a in (-0.5, 0.5) for b in (-0.5, 0.5) for c in (-0.5, 0.5)])
    x = 2.5 * dx + R * kids.double() + 0.003 * torch.randn(8, 3, dtype=torch.float64)
    v = 0.3 * torch.randn_like(x) + torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
    C = 0.5 * torch.randn(8, 3, 3, dtype=torch.float64)
    J = 1.0 + 0.02 * torch.randn(8, dtype=torch.float64)
    nu = torch.full((8,), 0.1, dtype=torch.float64)
    rho = torch.full((8,), 800.0, dtype=torch.float64)
    g = torch.tensor([0.0, -9.81, 0.0], dtype=torch.float64)
    args = [t.clone().requires_grad_(True) for t in (x, v, C, J, nu, rho)]

    def two(x, v, C, J, nu, rho):
        for _ in range(2):
            x, v, C, J = mpm_substep(x, v, C, J, nu, rho, grid, 1e-3, R**3, 4e5, g)
        return x, v, C, J

    assert torch.autograd.gradcheck(two, args, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_a_rollout_with_gradients_reaches_the_viscosity():
    """Under autograd (frames checkpointed) the last frame's positions depend on ν, and the
    gradient matches a central difference of the rollout."""
    sim = _mpm()
    s = _scene((0.0, 0.3, 0.0), n=2, nu=0.1)
    batch = SceneBatch.from_samples([s], sim.config.radius)

    def last(nu):
        b = type(batch)(**{**batch.__dict__, "viscosity": nu.expand(batch.viscosity.shape)})
        state = sim.begin(b, s["pos"].double(), s["vel"].double())
        p, v = s["pos"][-1].double(), s["vel"][-1].double()
        for _ in range(6):
            p, v = sim.advance(state, p, v)
        return p[:, [0, 2]].std()

    nu = torch.tensor(0.1, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(last(nu), nu)
    with torch.no_grad():
        fd = (last(nu + 1e-4) - last(nu - 1e-4)) / 2e-4
    assert float(grad) == pytest.approx(float(fd), rel=1e-3, abs=1e-6)
    assert float(grad) != 0


def test_the_search_recovers_the_viscosity_an_mpm_rollout_was_run_at():
    """PAC-NeRF's fit from particles, on particles the MPM made itself at ν 0.1: the
    search of ``identify_viscosity`` lands within a factor 1.3."""
    from liphys.stages.identify import identify_viscosity

    sim = _mpm()
    s = _scene((0.0, 0.35, 0.0), n=3, nu=0.1, velocity=(1.5, 0.0, 0.0))
    s["pos"] = sim.rollout([s], 1, 14)[0]
    s["vel"] = s["vel"][:1].expand_as(s["pos"])
    (nu,) = identify_viscosity(sim, [s], n_given=1)
    assert abs(np.log10(nu / 0.1)) < np.log10(1.3)


def test_pacnerf_substeps_suit_the_radius():
    """At r = 0.025 m (the paper's radius) the top of PAC-NeRF's range, ν 0.8, needs 4
    times the substeps of r = 0.05 m; with them a rollout there stays stable."""
    from liphys.models.mpm import pacnerf_config

    cfg = pacnerf_config(SimulatorConfig(kind="sysid", particle_radius=0.025))
    assert cfg.mpm_substeps == 64
    assert pacnerf_config(SimulatorConfig(kind="sysid", particle_radius=R)).mpm_substeps == 16
    sim = build_simulator(cfg)
    g = (np.arange(3) - 1) * 0.05
    cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + [0.0, 0.3, 0.0]
    box, normals = make_container("box").boundary_particles(0.025)
    s = {"pos": torch.tensor(cube, dtype=torch.float32)[None], "vel": torch.zeros(1, 27, 3),
         "box": torch.tensor(box, dtype=torch.float32),
         "box_normals": torch.tensor(normals, dtype=torch.float32),
         "viscosity": torch.full((27,), 0.8), "density": torch.full((27,), 1000.0)}  # fmt: skip
    out = sim.rollout([s], 1, 4)[0]
    assert bool(torch.isfinite(out).all()) and float(out[-1, :, 1].min()) > 0
    from dataclasses import replace

    with pytest.raises(ConfigError, match="substeps are too few"):  # r = 0.05 m's 16
        build_simulator(replace(cfg, mpm_substeps=16)).rollout([s], 1, 4)


def test_train_refuses_the_mpm(tiny_particles, tmp_path, capsys):
    from liphys.cli import main

    argv = ["train", "simulator", "--data", str(tiny_particles), "--out", str(tmp_path / "m")]
    assert main([*argv, "--model", "mpm", "--preset", "tiny", "--quiet"]) == 2
    assert "learn --method pacnerf" in capsys.readouterr().err


def test_named_errors():
    sim = _mpm()
    with pytest.raises(ConfigError, match="no weights to train"):
        sim.loss([])
    with pytest.raises(ConfigError, match="mpm_substeps"):
        SimulatorConfig(kind="mpm", mpm_substeps=0)
    with pytest.raises(ConfigError, match="antisymmetric"):
        SimulatorConfig(kind="mpm", antisymmetric=True)
    s = _scene((0.0, 2.0, 0.0), n=2, velocity=(0.0, 0.0, 4000.0))  # 5 m a substep
    with pytest.raises(ConfigError, match="left the MPM grid"):
        sim.rollout([s], 1, 2)


def test_a_collapsed_fluid_and_an_empty_scene():
    """Too few substeps for the sound speed collapse the fluid: a named error that says
    what to raise, not a rollout of NaNs. A scene of a batch with no points in a crop
    gets no nodes, and the others' nodes are those they get alone."""
    from liphys.errors import SolverError
    from liphys.models.mpm import scene_fields

    with pytest.raises(SolverError, match="raise mpm_substeps"):
        _mpm(mpm_substeps=1).rollout([_scene((0.0, 0.6, 0.0), n=4, nu=0.1)], 1, 10)
    a, b = _scene((0.0, 0.5, 0.0), n=3), _scene((0.2, 0.7, 0.1), n=3)
    batch = SceneBatch.from_samples([a, b], 0.1, "cpu")
    fields = scene_fields(batch, 2 * R)
    x = a["pos"][0] + batch.offset[:27]
    alone = crop_blocks(fields[:1], x, torch.zeros(27, dtype=torch.long), 3)
    both = crop_blocks(fields, x, torch.zeros(27, dtype=torch.long), 3)
    assert both.n_nodes == alone.n_nodes
    assert torch.equal(both.nodes, alone.nodes) and torch.equal(both.normal, alone.normal)
    # A scene of no particles, last or between others, keeps its own wall field.
    empty = {**b, "pos": b["pos"][:, :0], "vel": b["vel"][:, :0], "viscosity": b["viscosity"][:0],
             "density": b["density"][:0], "body_index": b["body_index"][:0]}  # fmt: skip
    for order in ([a, empty], [a, empty, b]):
        got = scene_fields(SceneBatch.from_samples(order, 0.1, "cpu"), 2 * R)
        assert torch.equal(got[1].origin, fields[1].origin)  # its own place, not the next's
        assert torch.equal(got[1].normal, fields[1].normal) and got[1].shape == fields[1].shape

"""Stage A: the simulators, their training loop and the particle-space evaluation."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from liphys.cli import main
from liphys.data import ParticleSequences, ParticleWindows
from liphys.errors import ConfigError, DatasetError
from liphys.eval import EvalSettings, evaluate_method, table_markdown
from liphys.models import (
    KINDS,
    CConvNet,
    Neighbourhoods,
    SceneBatch,
    SimulatorConfig,
    build_simulator,
    kl_diag_gaussians,
)
from liphys.presets import get_simulator_preset
from liphys.stages import (
    TrainingError,
    latest_checkpoint,
    load_simulator,
    make_config,
    resume,
    save_checkpoint,
    train_simulator,
)

LEARNED = [k for k in KINDS if k not in ("constant_velocity", "mpm")]  # the MPM: test_mpm.py
TINY = get_simulator_preset("tiny")


def _config(kind, radius=0.08, **kw):
    return SimulatorConfig(
        kind=kind,
        particle_radius=radius,
        channels=TINY.channels,
        encoder_channels=TINY.encoder_channels,
        gru_hidden=TINY.gru_hidden,
        **kw,
    )


@pytest.fixture(scope="module")
def windows(tiny_particles):
    return ParticleWindows(tiny_particles / "train.h5", k=2, m=2)


@pytest.fixture(scope="module")
def sequences(tiny_particles):
    return ParticleSequences(tiny_particles / "test.h5")


@pytest.mark.parametrize("kind", LEARNED)
def test_one_training_step_lowers_the_loss_on_a_fixed_batch(windows, kind):
    torch.manual_seed(0)
    model = build_simulator(_config(kind))
    batch = [windows[0], windows[7], windows[-1]]
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def loss():
        out = model.loss(batch, torch.Generator().manual_seed(3))
        return out, {k: float(v.detach()) for k, v in out.items()}

    terms, before = loss()
    assert set(before) >= {"total", "position"} and math.isfinite(before["total"])
    opt.zero_grad()
    terms["total"].backward()
    opt.step()
    assert loss()[1]["total"] < before["total"]
    if kind in ("probabilistic", "global_latent"):
        assert before["kl"] > 0
        assert before["total"] == pytest.approx(before["position"] + 0.1 * before["kl"], rel=1e-5)


def test_kl_is_zero_for_equal_gaussians_and_matches_torch_otherwise():
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(50, 8, generator=g)
    std = torch.rand(50, 8, generator=g) + 0.1
    assert torch.allclose(kl_diag_gaussians(mu, std, mu, std), torch.zeros(50), atol=1e-6)
    mu2, std2 = mu + torch.randn(50, 8, generator=g), std * 1.5
    ours = kl_diag_gaussians(mu, std, mu2, std2)
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(mu, std), torch.distributions.Normal(mu2, std2)
    ).sum(-1)
    assert (ours > 0).all() and torch.allclose(ours, ref, atol=1e-5)
    # By hand: N(0, 1) against N(1, 1) is 1/2 per dimension.
    one = kl_diag_gaussians(torch.zeros(1, 8), torch.ones(1, 8), torch.ones(1, 8), torch.ones(1, 8))
    assert float(one) == pytest.approx(4.0)


@pytest.mark.parametrize("kind", KINDS)
def test_rollout_keeps_the_particle_count_and_stays_finite(sequences, kind):
    torch.manual_seed(0)
    model = build_simulator(_config(kind))
    seq = sequences[0]
    out = model.rollout([seq, seq], n_given=3, n_steps=12, generator=torch.Generator())
    n = seq["pos"].shape[1]
    assert [tuple(o.shape) for o in out] == [(15, n, 3)] * 2
    assert all(torch.isfinite(o).all() for o in out)
    assert torch.equal(out[0][:3], seq["pos"][:3])  # given frames are copied
    if kind in ("probabilistic", "global_latent"):
        assert not torch.equal(out[0], out[1])  # two latent samples differ
    else:  # equal up to the rounding of the batch's scene offset
        assert torch.allclose(out[0], out[1], atol=1e-4)
    from liphys.eval.particles import escaped_fraction

    clamped = model.rollout([seq], 3, 12, generator=torch.Generator(), clamp=True)[0]
    assert all(escaped_fraction(p, seq) == 0 for p in clamped)


def test_scenes_in_one_batch_do_not_see_each_other(sequences, windows):
    torch.manual_seed(0)
    net = CConvNet(4, (8, 16, 3), 0.36)
    a, b = sequences[0], windows[0]
    items = [{**a, "pos": a["pos"][:1]}, {**b, "pos": b["pos_in"][:1]}]

    def run(its):
        batch = SceneBatch.from_samples(its, 0.36)
        pos = torch.cat([it["pos"][0] for it in its])
        feats = torch.cat([torch.ones_like(pos[:, :1]), pos], 1)
        return net(feats, pos, batch, Neighbourhoods.search(pos, batch, 0.36))

    together = run(items)
    alone = torch.cat([run(items[:1]), run(items[1:])])
    assert torch.allclose(together, alone, atol=1e-6)


def _free_flight(seq, frames=30):
    """``seq`` with two far-apart particles on exact parabolas (no neighbours in reach)."""
    seq = dict(seq)
    t = torch.arange(frames, dtype=torch.float32)[:, None, None] * 0.02
    p0 = torch.tensor([[0.0, 2.5, 0.0], [0.6, 3.0, -0.4]])
    v0 = torch.tensor([[0.5, 0.0, 0.1], [-0.2, 1.0, 0.0]])
    g = torch.tensor([0.0, -9.81, 0.0])
    seq["pos"] = p0 + v0 * t + 0.5 * g * t**2
    seq["vel"] = v0 + g * t
    seq["viscosity"] = seq["density"] = torch.ones(2)
    return seq


def test_constant_velocity_is_exact_on_free_fall(sequences):
    seq = _free_flight(sequences[0])
    model = build_simulator(SimulatorConfig(kind="constant_velocity", particle_radius=0.08))
    res, _ = evaluate_method(
        model, [seq], EvalSettings(1, 1, 10, 19, 5), "cv", "test", progress=False
    )
    assert max(res.d1 + res.d2 + res.dbar) < 1e-3  # mm
    assert res.escaped == [0.0]
    from liphys.eval.particles import escaped_fraction

    leaked = torch.tensor([[0.0, 1.0, 0.0], [0.0, -0.5, 0.0], [5.0, 1.0, 0.0], [0.9, 3.0, 0.9]])
    assert escaped_fraction(leaked, seq) == 0.5
    row = res.summary()
    assert row["samples"] == 1 and "Constant" not in table_markdown([row])


@pytest.mark.parametrize("kind", ["cconv", "sysid", "probabilistic"])
def test_the_ballistic_integrator_is_exact_in_free_fall(sequences, kind):
    """With the network's correction at zero, a ``ballistic`` step follows a free body's
    parabola to float precision, from one given frame or from two; DLF's falls short by
    about g dt^2 / 2 more every step (the half its network must learn)."""
    seq = _free_flight(sequences[0])
    err = {}
    for integrator in ("ballistic", "dlf"):
        torch.manual_seed(0)
        model = build_simulator(_config(kind, integrator=integrator))
        for p in model.transition.parameters():
            p.data.zero_()
        for n_given in (1, 2):
            (traj,) = model.rollout([seq], n_given, 20, sample=False)
            err[integrator, n_given] = float((traj - seq["pos"][: n_given + 20]).abs().max())
    assert err["ballistic", 1] < 1e-4 and err["ballistic", 2] < 1e-4, err  # float32, 20 steps
    # DLF: after k steps from finite differences the body is short by about k^2 g dt^2 / 4
    assert err["dlf", 2] > 0.05, err


def test_given_velocities_follow_the_integrator(sequences):
    seq = _free_flight(sequences[0], frames=4)
    dlf = build_simulator(_config("cconv"))
    bal = build_simulator(_config("cconv", integrator="ballistic"))
    assert torch.equal(dlf.given_velocities(seq["pos"], seq["vel"]), seq["vel"])
    v = bal.given_velocities(seq["pos"], seq["vel"])
    assert torch.equal(v[0], seq["vel"][0])
    assert torch.allclose(v[1:], seq["vel"][1:], atol=1e-4)  # exact on a parabola
    with pytest.raises(ConfigError, match="integrator"):
        _config("cconv", integrator="euler")


def _tiny_run(tmp_path, data, kind="probabilistic", name="run", iterations=4, **kw):
    cfg = make_config(data, kind=kind, preset="tiny", iterations=iterations, checkpoint_every=2)
    return tmp_path / name, cfg


def test_resumed_run_is_bit_identical(tmp_path, tiny_particles):
    run_a, cfg = _tiny_run(tmp_path, tiny_particles, name="a")
    train_simulator(run_a, cfg, progress=False)
    run_b = tmp_path / "b"
    train_simulator(run_b, cfg, progress=False, until=2)  # as if stopped at step 2
    assert latest_checkpoint(run_b).name == "step_0000002.pt"
    resume(run_b, progress=False)
    a, meta_a = load_simulator(run_a)
    b, meta_b = load_simulator(run_b)
    assert meta_a["step"] == meta_b["step"] == 4
    for (k, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y), k
    log_a = (run_a / "log.csv").read_text().splitlines()
    log_b = (run_b / "log.csv").read_text().splitlines()
    assert len(log_b) == 5  # one header, four iterations, nothing repeated
    assert [r.split(",")[:4] for r in log_a] == [r.split(",")[:4] for r in log_b]
    with pytest.raises(ConfigError, match="already holds a run"):
        train_simulator(run_a, cfg, progress=False)


def test_wrong_particle_radius_is_refused(tmp_path, tiny_particles, windows, sequences):
    model = build_simulator(_config("cconv", radius=0.05))
    with pytest.raises(ConfigError, match="particle radius 0.08 m but the model was built for"):
        model.loss([windows[0]])
    with pytest.raises(DatasetError, match="trained for particle radius 0.05"):
        evaluate_method(model, [sequences[0]], EvalSettings(1, 1, 3, 5, 5), "m", "run", False)


def test_checkpoint_of_another_kind_is_refused(tmp_path):
    save_checkpoint(tmp_path / "r.pt", {"kind": "renderer", "model_kind": "physnerf"})
    with pytest.raises(ConfigError, match="holds a 'renderer' checkpoint"):
        load_simulator(tmp_path / "r.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DatasetError, match="not a readable checkpoint"):
        load_simulator(tmp_path / "junk.pt")
    with pytest.raises(DatasetError, match="not a run folder"):
        resume(tmp_path)


def test_non_finite_loss_stops_with_the_last_good_checkpoint(tmp_path, tiny_particles):
    from liphys.stages.stage_a import StageATrainer

    run, cfg = _tiny_run(tmp_path, tiny_particles, kind="cconv", iterations=6)
    calls = {"n": 0}
    real = StageATrainer.train_step

    def poisoned(self):
        calls["n"] += 1
        if calls["n"] == 4:  # the data turn bad at iteration 4
            nan = torch.tensor(math.nan)
            self.net = lambda samples, gen: {"total": nan, "position": nan}
        return real(self)

    StageATrainer.train_step = poisoned
    try:
        with pytest.raises(
            TrainingError, match=r"iteration 4: the loss is not finite.*step_0000002"
        ):
            train_simulator(run, cfg, progress=False)
    finally:
        StageATrainer.train_step = real
    assert latest_checkpoint(run).name == "step_0000002.pt"
    model, meta = load_simulator(run)
    assert meta["step"] == 2
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_cli_trains_and_writes_table2(tmp_path, tiny_particles, capsys):
    for kind in ("probabilistic", "cconv"):
        argv = [
            "train",
            "simulator",
            "--data",
            str(tiny_particles),
            "--out",
            str(tmp_path / kind),
            "--model",
            kind,
            "--preset",
            "tiny",
            "--quiet",
        ]
        assert main(argv) == 0
    out = tmp_path / "eval"
    rc = main(
        [
            "evaluate",
            "particles",
            str(tmp_path / "probabilistic"),
            str(tmp_path / "cconv"),
            "--out",
            str(out),
            "--quiet",
            "--latent-means",
            "--clamped",
            "--rollouts",
            "1",  # one scene's rollouts kept (the default, 2, draws twice as many panels)
        ]
    )
    assert rc == 0
    md = (out / "table2.md").read_text()
    assert "Ours (probabilistic)" in md and "CConv" in md and "Constant velocity" in md
    rows = (out / "table2.csv").read_text().splitlines()
    assert len(rows) == 7 and rows[0].startswith("method,")
    assert sum("with clamping" in r for r in rows) == 2
    means = [r for r in rows if "latent means" in r][0].split(",")
    assert int(means[rows[0].split(",").index("samples")]) == 1
    # The probabilistic row has 2 samples (tiny preset) and a spread.
    prob = [r for r in rows if r.startswith("Ours")][0].split(",")
    assert int(prob[rows[0].split(",").index("samples")]) == 2
    assert (out / "rollouts").is_dir() and main(
        ["show", str(out / "rollouts" / "cconv.h5"), "--truth", str(tiny_particles),
         "--out", str(tmp_path / "r.png")]
    ) == 0  # fmt: skip
    # one picture of the evaluation: the kept scene's truth, then each of the 6 rows'
    # rollouts below it (7 rows of panels), against one method's under its truth (2)
    import imageio.v3 as iio

    ratio = iio.imread(out / "rollouts.png").shape[0] / iio.imread(tmp_path / "r.png").shape[0]
    assert ratio == pytest.approx(7 / 2, rel=0.1)
    assert not list((out / "rollouts").glob("*.png"))
    assert main(["train", "simulator", "--resume", str(tmp_path / "cconv"), "--quiet"]) == 0
    err = capsys.readouterr()
    assert "d̄ (mm)" in err.out
    curves = tmp_path / "curves.png"
    assert (
        main(
            ["plot", str(tmp_path / "probabilistic"), str(tmp_path / "cconv"), "--out", str(curves)]
        )
        == 0
    )
    assert curves.stat().st_size > 10_000
    # A checkpoint of another model type in a run folder is refused by name.
    import shutil

    src = latest_checkpoint(tmp_path / "cconv")
    shutil.copy(src, tmp_path / "probabilistic" / "checkpoints" / "step_9999999.pt")
    assert main(["train", "simulator", "--resume", str(tmp_path / "probabilistic")]) == 2
    assert "holds a cconv model, the run a probabilistic one" in capsys.readouterr().err


def test_cli_rejects_training_the_no_learning_baseline(tmp_path, tiny_particles, capsys):
    argv = [
        "train",
        "simulator",
        "--data",
        str(tiny_particles),
        "--out",
        str(tmp_path / "x"),
        "--model",
        "constant_velocity",
        "--preset",
        "tiny",
        "--quiet",
    ]
    assert main(argv) == 2
    assert "nothing to train" in capsys.readouterr().err


def test_mean_and_std_over_samples_are_reported():
    from liphys.eval.particles import MethodResult

    r = MethodResult(
        "m", "probabilistic", "x", d1=[1.0, 3.0], d2=[2.0, 2.0], dbar=[10.0, 14.0], one=[30, 40]
    )
    s = r.summary()
    assert s["d1_mm"] == 2.0 and s["d1_std_mm"] == 1.0 and s["dbar_mm"] == 12.0
    assert s["one_mm"] == 35.0 and s["one_std_mm"] == 5.0
    assert "12.00 ± 2.00 | 35.00 ± 5.00" in table_markdown([s])
    assert np.isnan(s["rollout_ms_per_frame"])


def test_torchrun_trains_one_model_on_two_processes(tmp_path, tiny_particles):
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    torchrun = Path(sys.executable).with_name("torchrun")
    liphys = Path(sys.executable).with_name("liphys")
    if not torchrun.exists() or not liphys.exists():
        pytest.skip("torchrun or the liphys script is not installed beside python")
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        str(torchrun),
        "--nproc-per-node",
        "2",
        "--master-port",
        "29531",
        str(liphys),
        "train",
        "simulator",
        "--data",
        str(tiny_particles),
        "--out",
        str(run),
        "--preset",
        "tiny",
        "--model",
        "cconv",
        "--iterations",
        "4",
        "--quiet",
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert len((run / "log.csv").read_text().splitlines()) == 5
    model, meta = load_simulator(run)
    assert meta["step"] == 4
    # Resume on two processes: each rank gets its own latent generator back.
    resume_cmd = cmd[:6] + [
        "train",
        "simulator",
        "--resume",
        str(run),
        "--iterations",
        "6",
        "--quiet",
    ]
    res = subprocess.run(resume_cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert load_simulator(run)[1]["step"] == 6
    ck = torch.load(latest_checkpoint(run), weights_only=False)
    a, b = ck["latent_rng_by_rank"]
    assert not torch.equal(a, b)
    assert len((run / "log.csv").read_text().splitlines()) == 7
    shutil.rmtree(run)


def test_five_from_five_windows_train(tmp_path, tiny_particles):
    cfg = make_config(tiny_particles, "probabilistic", "tiny", window=(5, 5), iterations=2)
    assert (cfg.window_in, cfg.window_out) == (5, 5)
    train_simulator(tmp_path / "r", cfg, progress=False)
    rows = (tmp_path / "r" / "log.csv").read_text().splitlines()[1:]
    assert len(rows) == 2 and all(math.isfinite(float(r.split(",")[1])) for r in rows)


def test_bad_windows_and_evaluation_settings_are_refused(tiny_particles, tmp_path):
    from liphys.eval import evaluate_runs

    with pytest.raises(ConfigError, match="at least 1 given and 1 predicted"):
        make_config(tiny_particles, "cconv", "tiny", window=(2, 0))
    with pytest.raises(ConfigError, match="samples must be at least 1"):
        evaluate_runs([], data=tiny_particles, preset="tiny", samples=0, progress=False)
    log = tmp_path / "log.csv"
    log.write_text("step,total\n1,0.5\n2,0.4\n3,0.")  # the last row torn by a kill
    from liphys.stages.stage_a import _truncate_log

    _truncate_log(log, 2)
    assert log.read_text() == "step,total\n1,0.5\n2,0.4\n"


def test_warm_started_run_begins_as_the_published_model(tmp_path, tiny_particles):
    from liphys import pretrained

    cfg = make_config(
        tiny_particles,
        "probabilistic",
        "tiny",
        iterations=1,
        init="dlf",
        channels=pretrained.DLF_CHANNELS,
    )
    from liphys.stages.stage_a import StageATrainer

    tr = StageATrainer(tmp_path / "r", cfg)
    ref = pretrained.dlf_state_dict(pretrained.dlf_weights_path(), extra_channels=8)
    got = tr.model.transition.net.state_dict()
    for k, v in ref.items():
        assert torch.equal(got[k], v), k
    # The latent's input weights start at zero: the model begins as the published one.
    assert got["conv0_fluid.weight"][:, :, :, 4:].abs().max() == 0
    with pytest.raises(ConfigError, match="needs transition widths"):
        StageATrainer(tmp_path / "s", make_config(tiny_particles, "cconv", "tiny", init="dlf"))


def test_noise_and_rotation_change_the_inputs_not_the_physics(tmp_path, tiny_particles):
    from liphys.stages.stage_a import StageATrainer, rotate_window

    plain = StageATrainer(tmp_path / "a", make_config(tiny_particles, "cconv", "tiny"))
    noisy = StageATrainer(
        tmp_path / "b", make_config(tiny_particles, "cconv", "tiny", noise=0.001, rotate=True)
    )
    again = StageATrainer(
        tmp_path / "c", make_config(tiny_particles, "cconv", "tiny", noise=0.001, rotate=True)
    )
    a, b, c = plain.draw(), noisy.draw(), again.draw()
    for x, y in zip(b, c, strict=True):  # the augmentation is seeded: runs repeat
        assert torch.equal(x["pos_in"], y["pos_in"])
    s = a[0]
    r = rotate_window(s, 0.7)
    # A rotation about y keeps heights, distances to the walls' particles and speeds.
    assert torch.allclose(r["pos_in"][..., 1], s["pos_in"][..., 1])
    assert torch.allclose(r["vel_out"].norm(dim=-1), s["vel_out"].norm(dim=-1), atol=1e-5)
    assert torch.allclose(
        torch.cdist(r["pos_in"][0], r["box"]), torch.cdist(s["pos_in"][0], s["box"]), atol=1e-4
    )
    # Noise reaches the given frames only; the targets stay the truth (heights are
    # untouched by the rotation, so they compare directly).
    assert (a[0]["scene"], a[0]["start"]) == (b[0]["scene"], b[0]["start"])
    assert torch.allclose(b[0]["pos_out"][..., 1], a[0]["pos_out"][..., 1])
    dy = b[0]["pos_in"][..., 1] - a[0]["pos_in"][..., 1]
    assert 0.0007 < float(dy.std()) < 0.0013


def test_random_walk_noise_offsets_the_last_frame_and_steps_the_velocities(
    tmp_path, tiny_particles
):
    """``noise_walk``: the given frames' offsets are a random walk (steps of std
    noise / sqrt(k)), so the last frame is off by ``noise`` and each velocity carries its
    step over dt: the velocities' noise is half an independent draw's at 2 given frames."""
    from liphys.stages.stage_a import StageATrainer

    cfg = make_config(tiny_particles, "cconv", "tiny", noise=0.01, noise_walk=True, window=(2, 2))
    trainer = StageATrainer(tmp_path / "w", cfg)
    pos, vel = trainer._noise(2, 4000)
    dt = cfg.model.dt
    assert float(pos[-1].std()) == pytest.approx(0.01, rel=0.05)
    assert float(pos[0].std()) == pytest.approx(0.01 / 2**0.5, rel=0.05)
    torch.testing.assert_close(vel[1] * dt, pos[1] - pos[0])  # the step, as a velocity
    iid = StageATrainer(tmp_path / "i", make_config(tiny_particles, "cconv", "tiny", noise=0.01))
    ip, _ = iid._noise(2, 4000)
    ratio = float(((pos[1] - pos[0]) / dt).std()) / float(((ip[1] - ip[0]) / dt).std())
    assert ratio == pytest.approx(0.5, rel=0.08)


def test_free_flight_windows_fly_the_first_frame_on_its_parabola_away_from_the_walls(
    tmp_path, tiny_particles
):
    """``free_flight``: a drawn window becomes its scene's first frame thrown clear of the
    container, its frames on x0 + v t + g t^2 / 2 with the shape unchanged; a step on a
    batch of them alone (no wall particle within reach) trains, and lowers their loss."""
    from liphys.models.cconv_net import SceneBatch
    from liphys.stages.stage_a import StageATrainer

    cfg = make_config(tiny_particles, "cconv", "tiny", free_flight=1.0, rotate=True,
                      window=(2, 3), integrator="ballistic", lr=3e-4)  # fmt: skip
    trainer = StageATrainer(tmp_path / "f", cfg)
    samples = trainer.draw()
    g = trainer.model.gravity.double()
    dt = cfg.model.dt
    for s in samples:
        pos = torch.cat([s["pos_in"], s["pos_out"]]).double()
        centred = pos - pos.mean(1, keepdim=True)
        torch.testing.assert_close(centred, centred[:1].expand_as(centred), atol=1e-5, rtol=0)
        acc = (pos[2:] - 2 * pos[1:-1] + pos[:-2]).mean(1) / dt**2
        torch.testing.assert_close(acc, g.expand_as(acc), atol=2e-2, rtol=0)
        vel = torch.cat([s["vel_in"], s["vel_out"]]).double()
        torch.testing.assert_close(vel[1:] - vel[:-1], (g * dt).expand_as(vel[1:]), atol=1e-5,
                                   rtol=0)  # fmt: skip
        lo, hi = s["box"].min(0).values, s["box"].max(0).values
        gap = torch.maximum(lo - pos.float(), pos.float() - hi).amax(-1)
        assert float(gap.min()) > 1.0  # every particle a metre clear of the container
    crop = [torch.cat([s["pos_in"], s["pos_out"]]) for s in samples]
    assert SceneBatch.from_samples(samples, cfg.model.radius, crop=crop).box.shape[0] == 0
    with torch.no_grad():
        before = float(trainer.model.loss(samples)["total"])
    for _ in range(6):
        row = trainer.train_step()
        assert math.isfinite(row["total"])
    with torch.no_grad():
        assert float(trainer.model.loss(samples)["total"]) < before
    with pytest.raises(ConfigError, match="--free-flight 1.5"):
        make_config(tiny_particles, "cconv", "tiny", free_flight=1.5)


def _weighted_term_adds_to_the_total(batch, kind, field, key, w, **kw):
    """With ``field`` at 0 the loss has no ``key`` term; at ``w`` its total is the same
    loss plus ``w`` times that (positive) term, its position error unchanged. Returns the
    weighted model."""
    terms = {}
    for weight in (0.0, w):
        torch.manual_seed(0)
        model = build_simulator(_config(kind, **kw, **{field: weight}))
        with torch.no_grad():
            terms[weight] = model.loss(batch, torch.Generator().manual_seed(1))
    assert key not in terms[0.0]
    e = terms[w][key]
    assert float(e) > 0
    torch.testing.assert_close(terms[w]["position"], terms[0.0]["position"])
    torch.testing.assert_close(terms[w]["total"], terms[0.0]["total"] + w * e)
    return model


@pytest.mark.parametrize("kind", ["sysid", "probabilistic", "global_latent"])
def test_the_energy_term_is_each_scenes_speed_error_and_adds_to_the_total(windows, kind):
    """``energy_weight``: the loss gains |s_pred - s_true| (s a scene's rms
    finite-difference speed) times the weight; with weight 0 the loss is Eq. 2's."""
    from liphys.models.cconv_net import SceneBatch
    from liphys.models.simulator import speed_error

    batch = [windows[0], windows[3]]
    _weighted_term_adds_to_the_total(batch, kind, "energy_weight", "energy", 0.5)
    # the helper against a loop over the scenes
    sb = SceneBatch.from_samples(batch, 0.3)
    prev = torch.cat([s["pos_in"][-1] for s in batch])
    true = torch.cat([s["pos_out"][0] for s in batch])
    slow = prev + 0.5 * (true - prev)  # moves half as far as the truth
    want = sum(
        0.5 * float(((s["pos_out"][0] - s["pos_in"][-1]) ** 2).sum(1).mean().sqrt()) / 0.02
        for s in batch
    ) / len(batch)
    got = float(speed_error(sb, prev, slow, prev, true, 0.02))
    assert got == pytest.approx(want, rel=1e-4)
    with pytest.raises(ConfigError, match="energy_weight"):
        _config(kind, energy_weight=-1.0)


def _adam_on_the_term(batch, config, key, steps=12):
    """A model of ``config`` trained ``steps`` Adam steps on its loss: the ``key`` term
    before and after, and the last loss."""
    torch.manual_seed(0)
    model = build_simulator(config)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(steps):
        out = model.loss(batch, torch.Generator().manual_seed(1))
        first = float(out[key].detach()) if first is None else first
        opt.zero_grad()
        out["total"].backward()
        opt.step()
    with torch.no_grad():
        last = float(model.loss(batch, torch.Generator().manual_seed(1))[key])
    return first, last, out


@pytest.mark.parametrize("kind", ["probabilistic", "global_latent"])
def test_latent_supervision_tells_dimension_0_the_true_viscosity(windows, kind):
    """``latent_supervision``: the loss gains the squared log10-ν error of the drawn
    latent's dimension 0 times the weight (Eq. 2's total unchanged at weight 0), the
    helper is that log error, and a few steps on it move the latent towards the truth's
    ν; with ``latent_viscosity_given`` the transition reads the truth in dimension 0."""
    from liphys.models.cconv_net import SceneBatch
    from liphys.models.simulator import to_unit

    batch = [windows[0], windows[3]]
    model = _weighted_term_adds_to_the_total(
        batch, kind, "latent_supervision", "latent_viscosity", 2.0, transition="sph_viscosity"
    )
    # the helper: a latent reading twice the truth's ν is log10(2) off, past the range's
    # top as well; one that cannot tell the fluids is drawn to their geometric mean
    sb = SceneBatch.from_samples(batch, 0.3)
    sb.viscosity = torch.tensor([0.03, 0.3]).repeat_interleave(torch.tensor(sb.counts))
    nu = sb.viscosity.double()
    z = torch.zeros(len(nu), 8, dtype=torch.float64)
    z[:, 0] = to_unit(2 * nu, model.config.viscosity_range)
    got = float(model.latent_viscosity_error(z, sb))
    assert got == pytest.approx(math.log10(2) ** 2, rel=1e-6)
    z[:, 0] = -40.0  # far below the range's floor: finite, and pulled back up
    z.requires_grad_(True)
    far = model.latent_viscosity_error(z, sb)
    far.backward()
    assert math.isfinite(float(far.detach())) and bool((z.grad[:, 0] < 0).all())
    z = z.detach()
    costs = {}
    for c in (0.03, 0.06, 0.095, 0.15, 0.3):
        z[:, 0] = to_unit(c, model.config.viscosity_range)
        costs[c] = float(model.latent_viscosity_error(z, sb))
    w = torch.tensor(sb.counts, dtype=torch.float64)
    geo = float(10 ** ((w * torch.log10(torch.tensor([0.03, 0.3]))).sum() / w.sum()))
    assert min(costs, key=costs.get) == min(costs, key=lambda c: abs(math.log10(c / geo)))
    # a few Adam steps on the weighted loss lower the term
    first, last, _ = _adam_on_the_term(
        batch, _config(kind, transition="sph_viscosity", latent_supervision=10.0),
        "latent_viscosity",
    )  # fmt: skip
    assert last < 0.5 * first
    # given: the transition reads the true ν in dimension 0, the supervision term the draw
    torch.manual_seed(0)
    given = build_simulator(
        _config(
            kind, transition="sph_viscosity", latent_supervision=1.0, latent_viscosity_given=True
        )
    )
    seen, forward = [], given.transition.forward
    given.transition.forward = lambda *a, **k: seen.append(a[2].detach()) or forward(*a, **k)
    with torch.no_grad():
        out = given.loss(batch, torch.Generator().manual_seed(1))
    true_nu = SceneBatch.from_samples(batch, 0.3).viscosity
    want = to_unit(true_nu, (0.01, 0.4))
    assert len(seen) == 2 and all(torch.allclose(x[:, 0], want.to(x.dtype)) for x in seen)
    # the other dimensions as drawn: anew each step, or once a window for a global latent
    assert torch.allclose(seen[0][:, 1], seen[1][:, 1]) == (kind == "global_latent")
    assert float(out["latent_viscosity"]) > 0 and len(true_nu) == len(seen[0])
    with pytest.raises(ConfigError, match="--latent-supervision W"):
        _config(kind, transition="sph_viscosity", latent_viscosity_given=True)
    with pytest.raises(ConfigError, match="latent-supervision"):
        _config(kind, latent_supervision=1.0)  # the CConv transition reads no ν
    with pytest.raises(ConfigError, match="latent-supervision"):
        _config("sysid", transition="sph_viscosity", latent_supervision=1.0)
    with pytest.raises(ConfigError, match="latent_supervision"):
        _config(kind, transition="sph_viscosity", latent_supervision=-1.0)


@pytest.mark.parametrize("kind", ["probabilistic", "global_latent"])
def test_latent_supervision_prior_asks_the_prior_chain_for_the_viscosity(
    windows, kind, tiny_particles, tmp_path
):
    """``latent_supervision_prior``: the same log10-ν error on the prior's means adds to
    the total (Eq. 2's terms unchanged), a few steps on it alone lower it, it may stand
    in for the posterior's term beside ``latent_viscosity_given``, and a run's log.csv
    gains a column for each such term."""
    batch = [windows[0], windows[3]]
    kw = {"transition": "sph_viscosity"}
    _weighted_term_adds_to_the_total(
        batch, kind, "latent_supervision_prior", "latent_viscosity_prior", 3.0, **kw
    )
    cfg = _config(kind, latent_supervision_prior=10.0, **kw)
    first, last, out = _adam_on_the_term(batch, cfg, "latent_viscosity_prior")
    assert last < 0.5 * first and "latent_viscosity" not in out
    _config(kind, latent_supervision_prior=1.0, latent_viscosity_given=True, **kw)
    with pytest.raises(ConfigError, match="latent_supervision_prior"):
        _config(kind, latent_supervision_prior=-1.0, **kw)
    with pytest.raises(ConfigError, match="latent-supervision"):
        _config(kind, latent_supervision_prior=1.0)  # the CConv transition reads no ν
    if kind == "probabilistic":
        from liphys.stages import make_config, train_simulator

        run = tmp_path / "run"
        cfg = make_config(
            tiny_particles, kind, "tiny", iterations=2, transition="sph_viscosity",
            latent_supervision=1.0, latent_supervision_prior=0.5,
        )  # fmt: skip
        train_simulator(run, cfg, False)
        head, *rows = (run / "log.csv").read_text().splitlines()
        assert head.endswith(",latent_viscosity,latent_viscosity_prior") and len(rows) == 2
        assert all(float(r.split(",")[-1]) > 0 for r in rows)
        # a log begun before these columns keeps its header when the run goes on
        from liphys.stages.stage_a import LOG_FIELDS, resume

        n = len(LOG_FIELDS)
        plain = [",".join(LOG_FIELDS)] + [",".join(r.split(",")[:n]) for r in rows]
        (run / "log.csv").write_text("\n".join(plain) + "\n")
        resume(run, iterations=3, progress=False)
        head, *rows = (run / "log.csv").read_text().splitlines()
        assert head == ",".join(LOG_FIELDS) and len(rows) == 3
        assert all(len(r.split(",")) == n for r in rows)


def test_no_position_grad_keeps_the_positions_path_but_not_the_geometry(windows):
    batch = [windows[0], windows[3]]
    grads = {}
    for flag in (True, False):
        torch.manual_seed(0)
        model = build_simulator(_config("cconv", position_grad=flag))
        model.loss(batch)["total"].backward()
        grads[flag] = torch.cat([p.grad.flatten() for p in model.parameters()])
    assert torch.isfinite(grads[False]).all() and grads[False].abs().sum() > 0
    assert not torch.allclose(grads[True], grads[False])


def test_a_run_checkpoints_on_wall_time_too(tmp_path, tiny_particles, monkeypatch):
    from liphys.stages import stage_a

    monkeypatch.setattr(stage_a, "CHECKPOINT_SECONDS", 0.0)  # every iteration is "late"
    cfg = make_config(tiny_particles, "cconv", "tiny", iterations=3, checkpoint_every=100)
    train_simulator(tmp_path / "r", cfg, progress=False)
    names = [p.name for p in (tmp_path / "r" / "checkpoints").glob("*.pt")]
    assert sorted(names) == ["step_0000001.pt", "step_0000002.pt", "step_0000003.pt"]


def test_evaluation_with_two_workers_gives_the_same_numbers(tiny_particles, tmp_path):
    """Scenes spread over two processes: each scene's samples come from a generator
    seeded by its index, so the table is the one a single process makes (to float
    rounding: the workers run one thread, this process may run more)."""
    import shutil

    from liphys.eval import evaluate_runs

    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(tiny_particles / "train.h5", data / "test.h5")  # 3 scenes to share
    run = tmp_path / "run"
    train_simulator(run, make_config(tiny_particles, "probabilistic", "tiny", iterations=2), False)
    # the tables are compared: no rollouts kept, so no pictures drawn
    kw = dict(data=data, constant_velocity=False, progress=False, samples=2, scenes=3,
              keep_rollouts=0)  # fmt: skip
    one, _ = evaluate_runs([run], out=tmp_path / "one", **kw)
    two, _ = evaluate_runs([run], out=tmp_path / "two", workers=2, **kw)
    for a, b in zip(one, two, strict=True):
        a.pop("rollout_ms_per_frame"), b.pop("rollout_ms_per_frame")
        for k in a:
            assert a[k] == (pytest.approx(b[k], rel=1e-5) if isinstance(b[k], float) else b[k])


def test_two_runs_of_one_kind_get_rows_of_their_own(tiny_particles, tmp_path):
    from liphys.eval import evaluate_runs

    runs = [tmp_path / "a", tmp_path / "b"]
    for r in runs:
        train_simulator(r, make_config(tiny_particles, "cconv", "tiny", iterations=1), False)
    rows, md = evaluate_runs(
        runs, constant_velocity=False, progress=False, scenes=1, rollout_steps=3
    )
    names = [row["method"] for row in rows]
    assert len(set(names)) == 2 and all(str(r) in n for r, n in zip(runs, names, strict=True))


@pytest.mark.parametrize("kind", ["cconv", "probabilistic"])
def test_verlet_lists_leave_a_rollout_unchanged_and_save_searches(sequences, kind, monkeypatch):
    """A rollout's searches reuse lists searched at radius + skin; the trajectories are
    bitwise those of a fresh search every time, and fewer searches were done."""
    import liphys.models.simulator as sim_mod
    from liphys.models.cconv_net import VerletNeighbourhoods

    made = []

    class Counted(VerletNeighbourhoods):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)

    monkeypatch.setattr(sim_mod, "VerletNeighbourhoods", Counted)
    torch.manual_seed(0)
    model = build_simulator(_config(kind))
    seq = sequences[0]
    fresh = model.rollout([seq], 3, 15, generator=torch.Generator().manual_seed(1), skin=0)
    assert not made
    # This fluid moves 4-6 cm a step: a skin of 4 radii keeps lists for a few steps;
    # the probabilistic model's second search (the prior's, after the correction) reuses
    # the transition's at the default skin.
    skin = 0.32 if kind == "cconv" else None
    gen = torch.Generator().manual_seed(1)
    reused = model.rollout([seq], 3, 15, generator=gen, skin=skin)
    assert torch.equal(fresh[0], reused[0])
    (v,) = made
    assert v.calls == 15 * (2 if kind == "probabilistic" else 1)
    assert v.searches < 0.6 * v.calls


@pytest.mark.parametrize("fused", [True, False])
def test_refined_candidates_equal_a_fresh_search(fused, monkeypatch):
    """Both refinements (C++, and the torch one that CUDA uses)."""
    from liphys.ops import _fused, radius_search, refine

    if not fused:
        monkeypatch.setattr(_fused, "available", lambda: False)

    g = torch.Generator().manual_seed(3)
    p = torch.rand(2000, 3, generator=g) * 0.8
    box = torch.rand(500, 3, generator=g) * 0.8
    cand = radius_search(p, p, 0.12, exclude_self=True)
    cand_box = radius_search(p, box, 0.12)
    moved = p + (torch.rand(p.shape, generator=g) - 0.5) * 0.01  # under half the skin
    for c, pts in ((cand, moved), (cand_box, box)):
        got = refine(c, moved, pts, 0.1)
        want = radius_search(moved, pts, 0.1, exclude_self=pts is moved)
        for a, b in zip(
            (got.query_index, got.point_index, got.row_splits),
            (want.query_index, want.point_index, want.row_splits),
            strict=True,
        ):
            assert torch.equal(a, b)


def test_sysid_warm_start_gives_the_latent_the_physical_inputs(tmp_path, tiny_particles):
    """A probabilistic model warm-started from a Sys-ID model steps as that model does
    when latent dimensions 0 and 1 hold the scene's unit viscosity and density."""
    from liphys.models import SimulatorConfig, build_simulator
    from liphys.models.cconv_net import SceneBatch
    from liphys.stages.stage_a import StageATrainer, warm_start_from_sysid

    sys_cfg = make_config(tiny_particles, "sysid", "tiny", iterations=1)
    sysid = StageATrainer(tmp_path / "s", sys_cfg)
    for p in sysid.model.transition.parameters():  # every input column matters
        torch.nn.init.normal_(p, std=0.05)
    sysid.save()
    cfg = make_config(
        tiny_particles, "probabilistic", "tiny", iterations=1, init=str(tmp_path / "s")
    )
    model = StageATrainer(tmp_path / "p", cfg).model
    w = model.transition.net.conv0_fluid.weight
    ws = sysid.model.transition.net.conv0_fluid.weight
    assert torch.equal(w[..., :6, :], ws) and w[..., 6:, :].abs().max() == 0

    s = sysid.draw()[0]
    batch = SceneBatch.from_samples([s], cfg.model.radius)
    pos, vel = s["pos_in"][-1].float(), s["vel_in"][-1].float()
    unit = sysid.model.physical_inputs(batch)
    z = torch.cat([unit, torch.zeros(len(pos), cfg.model.latent_dim - 2)], 1)
    with torch.no_grad():
        a = sysid.model.transition(pos, vel, unit, batch, sysid.model.gravity)[0]
        b = model.transition(pos, vel, z, batch, model.gravity)[0]
        c = model.transition(pos, vel, -z, batch, model.gravity)[0]
    assert torch.allclose(a, b, atol=1e-6)
    assert not torch.allclose(a, c, atol=1e-6)  # the latent is read

    cconv = build_simulator(SimulatorConfig(kind="cconv", particle_radius=0.08, channels=(4, 4, 3)))
    with pytest.raises(ConfigError, match="needs a Sys-ID model"):
        warm_start_from_sysid(model, cconv)
    with pytest.raises(ConfigError, match="no inputs for the Sys-ID"):
        warm_start_from_sysid(cconv, sysid.model)
    with pytest.raises(ConfigError, match="choose dlf, none, a Sys-ID model or a model of"):
        StageATrainer(
            tmp_path / "q", make_config(tiny_particles, "probabilistic", "tiny", init="nope")
        )


def test_init_from_a_model_of_the_same_kind_copies_every_weight(tmp_path, tiny_particles):
    """``--init RUN`` with a trained model of the same kind fine-tunes it: the new run
    starts with all of its weights (transition, encoder, both chains); a model of other
    widths is refused by name."""
    from liphys.stages.stage_a import StageATrainer

    src = StageATrainer(
        tmp_path / "a", make_config(tiny_particles, "probabilistic", "tiny", iterations=1)
    )
    for p in src.model.parameters():
        torch.nn.init.normal_(p, std=0.05)
    src.save()
    cfg = make_config(
        tiny_particles, "probabilistic", "tiny", iterations=1, init=str(tmp_path / "a")
    )
    new = StageATrainer(tmp_path / "b", cfg).model
    for (k, x), y in zip(src.model.state_dict().items(), new.state_dict().values(), strict=True):
        assert torch.equal(x, y), k
    other = make_config(
        tiny_particles, "probabilistic", "tiny", iterations=1, init=str(tmp_path / "a")
    )
    wider = dataclasses.replace(other.model, gru_hidden=other.model.gru_hidden + 1)
    other = dataclasses.replace(other, model=wider)
    with pytest.raises(ConfigError, match="weights do not fit"):
        StageATrainer(tmp_path / "c", other)
    # a network that learned DLF's step is refused by a ballistic run, with the fix named
    ballistic = make_config(
        tiny_particles, "probabilistic", "tiny", iterations=1, init=str(tmp_path / "a"),
        integrator="ballistic",
    )  # fmt: skip
    with pytest.raises(ConfigError, match="give --integrator dlf"):
        StageATrainer(tmp_path / "d", ballistic)


def test_a_run_resumes_without_its_warm_start_source(tmp_path, tiny_particles):
    """A checkpoint replaces every weight, so resuming does not read ``--init`` again:
    a run warm-started from a Sys-ID run folder resumes after that folder has moved."""
    from liphys.stages.stage_a import StageATrainer, resume, train_simulator

    sysid = StageATrainer(
        tmp_path / "s", make_config(tiny_particles, "sysid", "tiny", iterations=1)
    )
    sysid.save()
    cfg = make_config(
        tiny_particles, "probabilistic", "tiny", iterations=1, init=str(tmp_path / "s")
    )
    train_simulator(tmp_path / "p", cfg, progress=False)
    (tmp_path / "s").rename(tmp_path / "moved")
    last = resume(tmp_path / "p", iterations=2, progress=False)
    assert last.name.endswith("0000002.pt")


def test_narrow_latents_and_a_frozen_transition(tmp_path, tiny_particles):
    """``latent_std`` starts both chains at the constant N(0, std^2) (so their KL starts at
    zero); ``freeze_transition`` leaves the transition's weights alone for that many
    iterations while the rest trains, then trains it too."""
    from liphys.stages.stage_a import StageATrainer

    cfg = make_config(
        tiny_particles, "probabilistic", "tiny", iterations=4, latent_std=0.1, freeze_transition=2
    )
    tr = StageATrainer(tmp_path / "p", cfg)
    m = tr.model
    s = tr.draw()[0]
    b = SceneBatch.from_samples([s], cfg.model.radius)
    pos, vel = s["pos_in"][-1].float(), s["vel_in"][-1].float()
    zeros = m._zeros(b, cfg.model.latent_dim)
    with torch.no_grad():
        for chain in (m.prior, m.posterior):
            h = torch.randn(len(pos), cfg.model.gru_hidden)
            mu, std, _ = chain(m.encode(pos, vel, zeros, b), h)
            assert mu.abs().max() == 0
            assert torch.allclose(std, torch.full_like(std, 0.1), atol=1e-6)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    tr.train_step()
    tr.train_step()
    moved = {k for k, v in m.state_dict().items() if not torch.equal(v, before[k])}
    assert moved and not any(k.startswith("transition.") for k in moved)
    assert any(k.startswith("posterior.") for k in moved)
    tr.train_step()
    assert not torch.equal(m.transition.net.dense0.weight, before["transition.net.dense0.weight"])

    with pytest.raises(ConfigError, match="latent-std"):
        make_config(tiny_particles, "probabilistic", "tiny", latent_std=-1)
    with pytest.raises(ConfigError, match="freeze-transition"):
        make_config(tiny_particles, "probabilistic", "tiny", freeze_transition=-1)
    with pytest.raises(ConfigError, match="no latents"):
        StageATrainer(tmp_path / "c", make_config(tiny_particles, "cconv", "tiny", latent_std=0.1))


def test_latent_lr_gives_the_chains_their_own_rate(tmp_path, tiny_particles):
    from liphys.stages.stage_a import StageATrainer

    cfg = make_config(
        tiny_particles, "probabilistic", "tiny", iterations=20, lr=1e-3, latent_lr=4e-3
    )
    tr = StageATrainer(tmp_path / "p", cfg)
    tr.train_step()
    chain, rest = tr.optimizer.param_groups
    assert chain["lr"] == pytest.approx(4e-3) and rest["lr"] == pytest.approx(1e-3)
    names = {id(p): k for k, p in tr.model.named_parameters()}
    assert all(names[id(p)].startswith("transition.") for p in rest["params"])
    assert not any(names[id(p)].startswith("transition.") for p in chain["params"])
    assert len(chain["params"]) + len(rest["params"]) == len(names)
    tr.step = 15  # after the first halving both rates halve
    tr.train_step()
    assert chain["lr"] == pytest.approx(4e-3 * tr.lr_at(15) / 1e-3)
    with pytest.raises(ConfigError, match="no latents"):
        StageATrainer(tmp_path / "c", make_config(tiny_particles, "cconv", "tiny", latent_lr=1e-3))


def test_max_start_keeps_the_early_windows(tmp_path, tiny_particles):
    from liphys.stages.stage_a import StageATrainer

    every = ParticleWindows(str(tiny_particles / "train.h5"), k=2, m=2)
    early = ParticleWindows(str(tiny_particles / "train.h5"), k=2, m=2, max_start=3)
    assert {s for _, _, s in early.items} == {0, 1, 2}
    assert set(early.items) < set(every.items)
    tr = StageATrainer(tmp_path / "p", make_config(tiny_particles, "cconv", "tiny", max_start=2))
    assert all(s["start"] < 2 for s in tr.draw())
    with pytest.raises(ConfigError, match="max-start"):
        make_config(tiny_particles, "cconv", "tiny", max_start=-1)


def test_a_late_share_draws_that_share_of_windows_from_anywhere(tmp_path, tiny_particles):
    from liphys.stages.stage_a import StageATrainer, late_share_weights

    every = ParticleWindows(str(tiny_particles / "train.h5"), k=2, m=2)
    late = torch.tensor([s >= 3 for _, _, s in every.items])
    w = late_share_weights(every, 3, 0.25)
    assert float(w.sum()) == pytest.approx(1.0)
    assert float(w[late].sum()) == pytest.approx(0.25 * float(late.double().mean()))
    base = torch.rand(len(every), dtype=torch.float64)  # a scene draw's weights carry through
    wb = late_share_weights(every, 3, 1.0, base)
    torch.testing.assert_close(wb, base / base.sum())
    cfg = make_config(tiny_particles, "cconv", "tiny", max_start=2, late_share=0.5, batch_size=64)
    starts = [s["start"] for s in StageATrainer(tmp_path / "l", cfg).draw()]
    assert min(starts) < 2 and max(starts) >= 2  # early windows and late ones
    with pytest.raises(ConfigError, match="without --max-start"):
        make_config(tiny_particles, "cconv", "tiny", late_share=0.5)
    with pytest.raises(ConfigError, match="from 0 to 1"):
        make_config(tiny_particles, "cconv", "tiny", max_start=2, late_share=1.5)


def test_a_log_viscosity_draw_weights_scenes_by_their_inverse_viscosity(tiny_particles):
    """``scene_draw log_viscosity`` draws a window with weight mean(1/nu) over its scene's
    particles: thin fluids are drawn in that proportion more often, from the batch stream
    (two trainers with one seed draw alike); an unknown draw is refused by name."""
    import h5py

    from liphys.stages.stage_a import StageATrainer

    path = tiny_particles / "train.h5"
    data = ParticleWindows(str(path), k=2, m=2)
    with h5py.File(path) as f:
        inv = {
            s: float((1.0 / f[s]["viscosity"][()]).mean()) for s in {s for _, s, _ in data.items}
        }
    w = data.log_viscosity_weights()
    assert w.tolist() == pytest.approx([inv[s] for _, s, _ in data.items])
    cfg = make_config(tiny_particles, "cconv", "tiny", scene_draw="log_viscosity")
    a = StageATrainer("/nonexistent-run-never-written", cfg)
    b = StageATrainer("/nonexistent-run-never-written", cfg)
    drawn = [s["scene"] for _ in range(150) for s in a.draw()]
    assert drawn[:40] == [s["scene"] for _ in range(20) for s in b.draw()]
    per_window = {s: inv[s] for s in inv}
    windows = {s: sum(1 for _, t, _ in data.items if t == s) for s in inv}
    total = sum(per_window[s] * windows[s] for s in inv)
    for s in inv:  # 300 draws: within 4 binomial standard deviations of the weight's share
        share = per_window[s] * windows[s] / total
        assert abs(drawn.count(s) - 300 * share) < 4 * (300 * share * (1 - share)) ** 0.5 + 1
    thinnest = max(inv, key=inv.get)
    assert drawn.count(thinnest) > 300 * windows[thinnest] / len(data)  # more than uniform
    with pytest.raises(ConfigError, match="scene-draw"):
        make_config(tiny_particles, "cconv", "tiny", scene_draw="by_density")


def test_train_simulator_takes_several_datasets(tmp_path, tiny_particles):
    """``--data A B`` trains on both datasets' training scenes (a second dataset of thin
    fluids beside the paper's, say): the run records both, its windows are both's."""
    import json
    import shutil
    from pathlib import Path

    from liphys.cli import main

    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(tiny_particles / "train.h5", other / "train.h5")
    run = tmp_path / "run"
    argv = ["train", "simulator", "--data", str(tiny_particles), str(other), "--out", str(run)]
    assert (
        main([*argv, "--model", "cconv", "--preset", "tiny", "--iterations", "1", "--quiet"]) == 0
    )
    data = json.loads((run / "config.json").read_text())["config"]["data"]
    assert [Path(d).parent.name for d in data] == [tiny_particles.name, "other"]
    one = ParticleWindows(data[:1], k=2, m=2)
    assert len(ParticleWindows(data, k=2, m=2)) == 2 * len(one)


def test_burn_in_frames_shape_the_chains_but_take_no_gradient(tiny_particles):
    """With a burn-in the loss still depends on the burnt-in frames (through the chains'
    state), but no gradient reaches them and their KL terms are left out."""
    from liphys.stages.stage_a import StageATrainer

    cfg = make_config(tiny_particles, "probabilistic", "tiny", window=(4, 2), burn_in=2)
    tr = StageATrainer("/nonexistent-run-never-written", cfg)
    s = tr.draw()[:1]
    p0 = s[0]["pos_in"].clone().requires_grad_(True)
    s = [dict(s[0], pos_in=p0)]
    out = tr.model.loss(s, torch.Generator().manual_seed(0))
    out["total"].backward()
    assert p0.grad is None or p0.grad[:2].abs().max() == 0
    v = s[0]["vel_in"]
    moved = [dict(s[0], pos_in=p0.detach(), vel_in=torch.cat([v[:1] + 0.5, v[1:]]))]
    again = tr.model.loss(moved, torch.Generator().manual_seed(0))
    assert float(again["kl"].detach()) != float(out["kl"].detach())  # the burnt-in frame is read
    with pytest.raises(ConfigError, match="burn-in"):
        make_config(tiny_particles, "probabilistic", "tiny", window=(2, 2), burn_in=2)
    with pytest.raises(ConfigError, match="no latent chains"):
        make_config(tiny_particles, "cconv", "tiny", window=(4, 2), burn_in=2)
    with pytest.raises(ConfigError, match="burn_in must be"):
        SimulatorConfig(kind="probabilistic", burn_in=-1)


def test_a_failed_init_leaves_nothing_a_corrected_command_is_refused_for(
    tmp_path, tiny_particles, capsys
):
    """Issue 28 (2): the warm start's check fails before anything is written, and a run
    folder without a checkpoint yet is replaced by a corrected command."""
    from liphys.cli import main

    run = tmp_path / "run"
    argv = ["train", "simulator", "--data", str(tiny_particles), "--out", str(run)]
    argv += ["--model", "sysid", "--preset", "tiny", "--iterations", "2", "--quiet"]
    assert main([*argv, "--init", "small-sysid-paper"]) == 2  # a 0.05 m model on 0.08 m data
    assert "particle radius" in capsys.readouterr().err
    assert not (run / "config.json").exists()
    # a folder some earlier liphys left with a config and no checkpoint is no obstacle
    run.mkdir(exist_ok=True)
    (run / "config.json").write_text('{"config": {"model": {"kind": "cconv"}}}')
    (run / "log.csv").write_text("step,total\n1,9.9\n")  # its rows are not this run's
    assert main([*argv, "--init", "none"]) == 0
    assert latest_checkpoint(run).name == "step_0000002.pt"
    assert len((run / "log.csv").read_text().splitlines()) == 3  # a header, 2 iterations


def test_pushforward_trains_on_the_models_own_drifted_state(tiny_particles):
    """With a pushforward of W frames the window holds W more predicted frames; the loss
    compares only those after the W rolled out without gradients, from the model's own
    state there, so it equals a window given the model's drifted frames."""
    from liphys.stages.stage_a import StageATrainer

    cfg = make_config(tiny_particles, "sysid", "tiny", window=(2, 2), pushforward=2)
    tr = StageATrainer("/nonexistent-run-never-written", cfg)
    (s,) = tr.draw()[:1]
    assert s["pos_out"].shape[0] == 4  # 2 rolled out + 2 compared
    p0 = s["pos_in"].clone().requires_grad_(True)
    s = dict(s, pos_in=p0)
    out = tr.model.loss([s], pushforward=2)
    out["total"].backward()
    assert p0.grad is None or p0.grad.abs().max() == 0  # no gradient through the warm-up
    # the same loss by hand: roll out 2 frames, then a plain window from there
    with torch.no_grad():
        batch, pos_in, vel_in, _ = tr.model._window([s])
        p, v = pos_in[-1], vel_in[-1]
        extra = tr.model.physical_inputs(batch)
        for _ in range(2):
            p, v, _ = tr.model.transition(p, v, extra, batch, tr.model.gravity)
        terms = []
        for t in (2, 3):
            p, v, n = tr.model.transition(p, v, extra, batch, tr.model.gravity)
            terms.append(tr.model.position_error(p, s["pos_out"][t], n))
    total = float(out["total"].detach())
    assert total == pytest.approx(float(torch.stack(terms).mean()), rel=1e-5)
    plain = tr.model.loss([dict(s, pos_out=s["pos_out"][2:])])
    assert float(plain["total"].detach()) != pytest.approx(total, rel=1e-3)
    with pytest.raises(ConfigError, match="leaves none"):
        tr.model.loss([s], pushforward=4)
    prob = StageATrainer(
        "/nonexistent-run-never-written",
        make_config(tiny_particles, "probabilistic", "tiny", window=(2, 2), pushforward=1),
    )
    (s,) = prob.draw()[:1]
    g = torch.Generator
    pushed = prob.model.loss([s], g().manual_seed(0), pushforward=1)
    whole = prob.model.loss([s], g().manual_seed(0))
    pushed["total"].backward()  # the compared frames still train every weight
    assert all(p.grad is not None for p in prob.model.transition.parameters())
    assert float(pushed["position"].detach()) != float(whole["position"].detach())
    assert float(pushed["kl"].detach()) == pytest.approx(float(whole["kl"].detach()))
    with pytest.raises(ConfigError, match="pushforward -1"):
        make_config(tiny_particles, "cconv", "tiny", pushforward=-1)


def test_a_drawn_pushforward_compares_the_frames_after_it(tiny_particles, monkeypatch):
    """Under ``pushforward_draw uniform`` each iteration rolls out a drawn 0..W frames and
    compares the window_out frames after them; the draw comes from the batch stream, so
    two trainers with one seed draw alike, and W = 0 windows start from the truth."""
    from liphys.stages.stage_a import StageATrainer

    cfg = make_config(
        tiny_particles, "sysid", "tiny", window=(2, 2), pushforward=3, pushforward_draw="uniform"
    )
    seen = []
    a = StageATrainer("/nonexistent-run-never-written", cfg)
    b = StageATrainer("/nonexistent-run-never-written", cfg)
    orig = a.model.loss

    def spy(samples, generator=None, pushforward=0):
        seen.append((pushforward, samples[0]["pos_out"].shape[0]))
        return orig(samples, generator, pushforward=pushforward)

    monkeypatch.setattr(a.model, "loss", spy)
    rows = [a.train_step() for _ in range(12)]
    drawn = [r["pushforward"] for r in rows]
    assert set(drawn) <= {0, 1, 2, 3} and len(set(drawn)) > 1
    assert [w for w, _ in seen] == drawn
    assert all(m == w + 2 for w, m in seen)  # always the 2 compared frames after w
    for _ in range(12):  # the same stream: the same draws
        b.draw()
        assert b.pushforward_now() == drawn.pop(0)
    with pytest.raises(ConfigError, match="pushforward-draw"):
        make_config(tiny_particles, "sysid", "tiny", pushforward_draw="sometimes")


def test_a_compare_schedule_grows_the_compared_frames(tiny_particles, monkeypatch):
    """``compare_schedule 1 3`` over 6 iterations compares 1 predicted frame in the first
    half and 3 in the second, after a drawn pushforward as before; a part longer than
    the window is refused by name."""
    from liphys.stages.stage_a import StageATrainer

    cfg = make_config(
        tiny_particles, "sysid", "tiny", window=(2, 3), iterations=6, pushforward=1,
        pushforward_draw="uniform", compare_schedule=(1, 3),
    )  # fmt: skip
    tr = StageATrainer("/nonexistent-run-never-written", cfg)
    seen = []
    orig = tr.model.loss

    def spy(samples, generator=None, pushforward=0):
        seen.append(samples[0]["pos_out"].shape[0] - pushforward)
        return orig(samples, generator, pushforward=pushforward)

    monkeypatch.setattr(tr.model, "loss", spy)
    for _ in range(6):
        tr.train_step()
    assert seen == [1, 1, 1, 3, 3, 3]
    with pytest.raises(ConfigError, match="compare-schedule 2 5"):
        make_config(tiny_particles, "sysid", "tiny", window=(2, 3), compare_schedule=(2, 5))


def test_a_run_saved_before_a_new_field_resumes_at_its_default(tmp_path, tiny_particles):
    """A run whose config.json predates a preset or model field is the same run for the
    command that asks for that field's default, and another run for one that asks for
    something else (the shared ``config_differences(defaults=...)``)."""
    import json

    from liphys.cli import main

    run = tmp_path / "run"
    argv = ["train", "simulator", "--data", str(tiny_particles), "--out", str(run)]
    argv += ["--model", "sysid", "--preset", "tiny", "--iterations", "2", "--quiet"]
    assert main(argv) == 0
    info = json.loads((run / "config.json").read_text())
    del info["config"]["sizes"]["pushforward_draw"]
    del info["config"]["model"]["velocity_input"]
    (run / "config.json").write_text(json.dumps(info))
    assert main(argv) == 0  # the same command: the same run, done
    assert main([*argv, "--pushforward-draw", "uniform"]) == 2  # not what that run ran with


def test_one_step_sources_are_evenly_spaced_true_frames():
    from liphys.models.simulator import one_step_sources

    assert one_step_sources(2, 10, 1) == [1]
    assert one_step_sources(2, 10, 4) == [1, 4, 7, 10]  # the last given, ..., the last with a next
    assert one_step_sources(2, 2, 4) == [1, 2]  # no repeats when the window is short
    assert one_step_sources(2, 1, 3) == [1]


@pytest.mark.parametrize(("kind", "integrator"), [("sysid", "ballistic"), ("cconv", "dlf")])
def test_the_one_step_term_is_single_steps_from_the_truth(windows, kind, integrator):
    """``one_step_weight``: the loss gains Eq. 2's position error of one step from each
    source frame of the truth, the same as stepping each scene from each frame on its
    own; a few Adam steps on it lower it; refused for a latent model."""
    from liphys.models.cconv_net import SceneBatch
    from liphys.models.simulator import one_step_sources

    batch = [windows[0], windows[3], windows[5]]
    model = _weighted_term_adds_to_the_total(
        batch, kind, "one_step_weight", "one_step", 0.7, one_step_frames=3,
        integrator=integrator,
    )  # fmt: skip
    with torch.no_grad():
        got = float(model.loss(batch)["one_step"])
        total, count = 0.0, 0
        for t in one_step_sources(2, 2, 3):
            for s in batch:
                pos = torch.cat([s["pos_in"], s["pos_out"]])
                vel = model.given_velocities(pos, torch.cat([s["vel_in"], s["vel_out"]]))
                sb = SceneBatch.from_samples([s], model.config.radius, crop=[pos[[t, t + 1]]])
                p1, _, n = model.transition(
                    pos[t], vel[t], model.physical_inputs(sb), sb, model.gravity
                )
                total += float(model.position_error(p1, pos[t + 1], n)) * len(p1)
                count += len(p1)
    assert got == pytest.approx(total / count, rel=1e-5)
    first, last, _ = _adam_on_the_term(
        batch, _config(kind, one_step_weight=1.0, integrator=integrator), "one_step"
    )
    assert last < first
    with pytest.raises(ConfigError, match="deterministic"):
        _config("probabilistic", one_step_weight=1.0)
    with pytest.raises(ConfigError, match="one_step_frames"):
        _config(kind, one_step_frames=0)

"""Issue 24: the response set, its yardstick, identification and learning from particles."""

import json

import numpy as np
import pytest
import torch

from liphys.cli import main
from liphys.data import ParticleFile, ParticleSequences
from liphys.errors import ConfigError, DatasetError
from liphys.eval.response import first_contact, free_fall_errors, load_response_set
from liphys.generate import RESPONSE_VISCOSITIES, response_split, shifted_split
from liphys.models import build_simulator
from liphys.stages import load_simulator
from liphys.stages.identify import identify_viscosity
from liphys.stages.learn import write_adapted
from test_stage_a import _config


@pytest.fixture(scope="module")
def response_set(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("response") / "set"
    argv = ["generate", "response", "--preset", "tiny", "--out", str(out), "--starts", "2"]
    argv += ["--frames", "30", "--workers", "2", "--cache", str(cache_dir), "--quiet"]
    assert main(argv) == 0
    return out


def _sim(kind, seed=0, radius=0.08):
    """An untrained tiny model; a Sys-ID one made to read its viscosity input strongly."""
    torch.manual_seed(seed)
    model = build_simulator(_config(kind, radius, integrator="ballistic"))
    if kind == "sysid":
        with torch.no_grad():
            model.transition.net.dense0.weight[:, 4] *= 50
            model.transition.net.conv0_fluid.weight[..., 4, :] *= 50
    return model


def test_the_response_set_runs_one_start_at_every_viscosity(response_set):
    sets = load_response_set(response_set)
    splits = [response_split(nu) for nu in RESPONSE_VISCOSITIES]
    moved_splits = [shifted_split(nu) for nu in RESPONSE_VISCOSITIES]
    assert set(sets) == {*splits, *moved_splits}
    lo, hi, shifted = sets[splits[0]][0], sets[splits[-1]][0], sets[moved_splits[-1]][0]
    assert torch.equal(shifted["pos"][0], sets[moved_splits[0]][0]["pos"][0])  # one moved start
    assert torch.allclose(shifted["viscosity"], hi["viscosity"])  # ...at each viscosity
    assert torch.equal(lo["pos"][0], hi["pos"][0])  # the same start...
    assert torch.allclose(lo["viscosity"], torch.tensor(0.01)) and torch.allclose(
        hi["viscosity"], torch.tensor(0.4)
    )
    moved = torch.linalg.vector_norm(shifted["pos"][0] - lo["pos"][0], dim=1)
    assert torch.allclose(moved, torch.full_like(moved, 5e-4), atol=2e-6)  # ...moved 0.5 mm
    spread = [float((a["pos"][-1] - b["pos"][-1]).abs().max())
              for a, b in zip(sets[splits[0]], sets[splits[-1]], strict=True)]  # fmt: skip
    assert max(spread) > 1e-2  # viscosity acts
    assert lo["pos"].shape[0] == 30


def test_a_response_set_with_the_old_single_floor_is_refused_by_name(response_set, tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    for nu in RESPONSE_VISCOSITIES:
        (old / f"{response_split(nu)}.h5").symlink_to(response_set / f"{response_split(nu)}.h5")
    (old / "shifted.h5").symlink_to(response_set / f"{shifted_split(0.1)}.h5")
    with pytest.raises(DatasetError, match="older liphys.*generate it again"):
        load_response_set(old)


def test_free_flight_figures_and_first_contact():
    t = torch.arange(10.0)[:, None, None] * 0.02
    start = torch.tensor([[0.0, 2.0, 0.0], [0.1, 2.0, 0.0]])
    pos = start + t * torch.tensor([0.0, -1.0, 0.0])  # falls 2 cm a frame
    seq = {
        "pos": pos,
        "box": torch.tensor([[-1.0, 1.85, -1.0], [1.0, 4.0, 1.0]]),
        "particle_radius": torch.tensor(0.02),
    }
    assert first_contact(seq) == 4  # within 4 r = 8 cm of the floor at y 1.85
    shifted = pos + torch.tensor([0.0, 0.0, 0.003])
    com, shape = free_fall_errors(shifted, pos, 4)
    assert abs(com - 0.003) < 1e-7 and shape < 1e-7
    squeezed = pos.clone()
    squeezed[:, 1, 0] -= 0.02  # the two move 2 cm closer: CoM moves 1 cm, shape 1 cm each
    com, shape = free_fall_errors(squeezed, pos, 4)
    assert abs(com - 0.01) < 1e-6 and abs(shape - 0.01) < 1e-6


def test_evaluate_response_reports_and_draws(response_set, tmp_path):
    for kind in ("sysid", "cconv"):
        write_adapted(tmp_path / f"{kind}.pt", _sim(kind), "untrained", {})
    out = tmp_path / "report"
    argv = ["evaluate", "response", str(tmp_path / "sysid.pt"), str(tmp_path / "cconv.pt")]
    assert main([*argv, "--data", str(response_set), "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "response.json").read_text(), parse_constant=_no_nan)
    s = report["summary"]
    assert s["truth"]["spread_extreme_mm"] > s["truth"]["floor_mm"] > 0
    assert len(s["truth"]["floor_per_level_mm"]) == len(RESPONSE_VISCOSITIES)
    assert np.mean(s["truth"]["floor_per_level_mm"]) == pytest.approx(s["truth"]["floor_mm"])
    assert "truth: floor (start moved 0.5 mm)" in (out / "response.md").read_text()
    sysid, cconv = (s["models"][str(tmp_path / f"{k}.pt")] for k in ("sysid", "cconv"))
    # CConv never reads the viscosity: only its two given frames differ
    assert cconv["response_ratio"]["max"] < 0.05
    assert sysid["response_ratio"]["max"] > 2 * cconv["response_ratio"]["max"]
    assert "identification" in report["models"][str(tmp_path / "sysid.pt")]
    assert "within 1.3x" in (out / "response.md").read_text()
    assert (out / "response.png").read_bytes()[:4] == b"\x89PNG"
    assert "response ratio" in (out / "response.md").read_text()


def _no_nan(name):
    raise AssertionError(f"response.json holds {name}, which is not JSON")


def test_identification_recovers_the_viscosity_a_model_was_run_at(response_set):
    """Scenes made by the model itself at ν 0.03 and 0.2: the fit must find them."""
    model = _sim("sysid")
    seqs = []
    for nu in (0.03, 0.2):
        s = dict(ParticleSequences(response_set / "nu0.1.h5")[0])
        s["viscosity"] = torch.full_like(s["viscosity"], nu)
        s["density"] = torch.full_like(s["density"], 1000.0)
        (traj,) = model.rollout([s], 1, s["pos"].shape[0] - 1, sample=False)
        s["pos"] = traj
        seqs.append(s)
    fitted = identify_viscosity(model, seqs, n_given=1)
    assert abs(np.log10(fitted[0] / 0.03)) < 0.03 and abs(np.log10(fitted[1] / 0.2)) < 0.03
    # through perfect masks instead of particles (issue 25's silhouettes)
    from liphys.eval.response import silhouette_error

    by_mask = identify_viscosity(model, seqs, n_given=1, error=silhouette_error(seqs, 1))
    assert abs(np.log10(by_mask[0] / 0.03)) < 0.1 and abs(np.log10(by_mask[1] / 0.2)) < 0.1
    with pytest.raises(ConfigError, match="Sys-ID"):
        identify_viscosity(_sim("cconv"), seqs)


def test_multiple_shooting_predicts_each_frame_once_from_the_truth(response_set):
    """``identify_viscosity(horizon=H)``: each frame after the given one predicted by one
    piece of at most H steps from the truth's frames before it; with H the scene's length
    it is the one rollout; it still finds the viscosity a model made the scenes at."""
    from liphys.stages.identify import (
        _shooting_errors,
        per_frame_one_to_one,
        rollout_item,
        shooting_pieces,
    )  # fmt: skip

    model = _sim("sysid")
    s = dict(ParticleSequences(response_set / "nu0.1.h5")[0])
    frames = int(s["pos"].shape[0])
    items = [rollout_item(s)]
    with torch.no_grad():
        (whole,) = model.rollout(items, 1, frames - 1, sample=False)
        one = per_frame_one_to_one(whole[1:], s["pos"][1:]).mean()
        assert _shooting_errors(model, items, 1, frames)[0] == pytest.approx(one, rel=1e-5)
        pieces = shooting_pieces(frames, 1, 7)
        predicted = []
        for a, g in pieces:
            piece = dict(items[0], pos=s["pos"][a:], vel=s["vel"][a:])
            (traj,) = model.rollout([piece], g, 7, sample=False)
            end = min(a + g + 7, frames)
            predicted += list(per_frame_one_to_one(traj[g : end - a], s["pos"][a + g : end]))
        assert len(predicted) == frames - 1  # every frame after the given one, once
        got = _shooting_errors(model, items, 1, 7)[0]
        assert got == pytest.approx(float(np.mean(predicted)), rel=1e-5)
        assert got < one  # pieces from the truth drift less than the whole rollout
    seqs = []
    for nu in (0.03, 0.2):
        t = dict(s, viscosity=torch.full_like(s["viscosity"], nu))
        t["density"] = torch.full_like(s["density"], 1000.0)
        (traj,) = model.rollout([t], 1, frames - 1, sample=False)
        seqs.append(dict(t, pos=traj))
    fitted = identify_viscosity(model, seqs, n_given=1, horizon=7)
    assert abs(np.log10(fitted[0] / 0.03)) < 0.03 and abs(np.log10(fitted[1] / 0.2)) < 0.03
    assert identify_viscosity(model, seqs, n_given=1, horizon=0) == identify_viscosity(
        model, seqs, n_given=1
    )  # 0: one rollout
    with pytest.raises(ConfigError, match="horizon"):
        identify_viscosity(model, seqs, n_given=1, horizon=-1)


def test_learn_from_particles(response_set, tmp_path, monkeypatch, capsys):
    # a preset's Stage C for particle observations is the one learn PARTICLES takes
    from dataclasses import replace

    from liphys.stages import configs

    tiny = configs.LEARN_PRESETS["tiny"]
    monkeypatch.setitem(
        configs.LEARN_PRESETS,
        "tiny",
        replace(tiny, stage_c_particles=replace(tiny.stage_c, lr=0.03)),
    )
    assert (
        configs.LEARN_PRESETS["small"].stage_c_particles.lr
        == 10 * configs.LEARN_PRESETS["small"].stage_c.lr
    )
    write_adapted(tmp_path / "sysid.pt", _sim("sysid"), "untrained", {})
    write_adapted(tmp_path / "prob.pt", _sim("probabilistic"), "untrained", {})
    data = str(response_set / "nu0.2.h5")
    common = ["--preset", "tiny", "--quiet", "--scene-name", "start_01"]
    out = tmp_path / "fluid_sysid"
    argv = ["learn", data, "--simulator", str(tmp_path / "sysid.pt"), "--out", str(out)]
    assert main([*argv, "--method", "sysid", *common]) == 0
    fluid = json.loads((out / "fluid.json").read_text())
    assert fluid["observed"] == "particles" and 0.01 <= fluid["properties"]["viscosity"] <= 0.4
    model, _ = load_simulator(out)
    assert model.config.fixed_properties[0] == pytest.approx(fluid["properties"]["viscosity"])
    out = tmp_path / "fluid_shooting"  # multiple shooting: another fit, said in the request
    argv = ["learn", data, "--simulator", str(tmp_path / "sysid.pt"), "--out", str(out)]
    assert main([*argv, "--method", "sysid", "--sysid-horizon", "5", *common]) == 0
    shot = json.loads((out / "fluid.json").read_text())
    assert fluid["request"]["horizon"] == 10  # the default: pieces of 10 frames
    assert shot["request"]["horizon"] == 5 and 0.01 <= shot["properties"]["viscosity"] <= 0.4
    assert shot["properties"]["viscosity"] != fluid["properties"]["viscosity"]
    # a folder from before multiple shooting (no horizon in its request: one rollout)
    req = tmp_path / "fluid_sysid" / "request.json"
    saved = json.loads(req.read_text())
    req.write_text(json.dumps({k: v for k, v in saved.items() if k != "horizon"}))
    argv = ["learn", data, "--simulator", str(tmp_path / "sysid.pt"), "--out", str(req.parent)]
    assert main([*argv, "--method", "sysid", *common]) == 2  # the new default is another fit
    assert "--sysid-horizon 0" in capsys.readouterr().err
    assert main([*argv, "--method", "sysid", "--sysid-horizon", "0", *common]) == 0  # resumes
    bad = tmp_path / "fluid_bad"  # refused before anything is written
    argv = ["learn", data, "--simulator", str(tmp_path / "sysid.pt"), "--out", str(bad)]
    assert main([*argv, "--method", "sysid", "--sysid-horizon", "-1", *common]) == 2
    assert "give a count of frames" in capsys.readouterr().err and not bad.exists()

    out = tmp_path / "fluid_pacnerf"  # PAC-NeRF's MPM at the Sys-ID model's sizes
    argv = ["learn", data, "--simulator", str(tmp_path / "sysid.pt"), "--out", str(out)]
    assert main([*argv, "--method", "pacnerf", "--frames", "4", *common]) == 0
    fluid = json.loads((out / "fluid.json").read_text())
    assert fluid["request"]["horizon"] == 0  # the MPM's fit stays one rollout
    assert 0.005 <= fluid["pacnerf"]["viscosity"] <= 0.8
    assert fluid["pacnerf"]["viscosity"] != pytest.approx((0.005 * 0.8) ** 0.5)  # it searched
    model, _ = load_simulator(out)
    assert model.config.kind == "mpm" and model.config.particle_radius == 0.08
    assert main(["simulate", str(out), "--body", "sphere", "--frames", "3", "--quiet",
                 "--out", str(tmp_path / "mpm.h5")]) == 0  # fmt: skip

    out = tmp_path / "fluid_ours"
    argv = ["learn", data, "--simulator", str(tmp_path / "prob.pt"), "--out", str(out)]
    assert main([*argv, *common]) == 0
    fluid = json.loads((out / "fluid.json").read_text())
    assert {"particle_before", "particle_after"} <= set(fluid["stage_b"])
    assert json.loads((out / "request.json").read_text())["stage_c"]["lr"] == 0.03
    log = (out / "stage_b" / "log.csv").read_text().splitlines()
    assert log[0].split(",")[1] == "particle"
    err = [float(row.split(",")[1]) for row in log[1:]]
    assert np.mean(err[-3:]) < 0.9 * np.mean(err[:3])  # Stage B fits the particles
    sim = str(out)
    assert main(["simulate", sim, "--body", "sphere", "--frames", "4", "--quiet",
                 "--out", str(tmp_path / "sphere.h5")]) == 0  # fmt: skip
    with ParticleFile(tmp_path / "sphere.h5") as pf:
        assert pf.read(pf.scenes[0]).n_frames == 4


def test_learn_from_particles_refuses_bad_input(response_set, tmp_path, capsys):
    write_adapted(tmp_path / "sysid.pt", _sim("sysid"), "untrained", {})
    write_adapted(tmp_path / "r05.pt", _sim("sysid", radius=0.05), "untrained", {})
    data = str(response_set / "nu0.2.h5")
    base = ["learn", data, "--out", str(tmp_path / "f"), "--method", "sysid", "--quiet"]
    cases = [
        (["--simulator", str(tmp_path / "sysid.pt")], "holds 2 scenes"),
        (["--simulator", str(tmp_path / "sysid.pt"), "--scene-name", "nope"], "no scene 'nope'"),
        (
            [
                "--simulator",
                str(tmp_path / "sysid.pt"),
                "--scene-name",
                "start_00",
                "--frames",
                "99",
            ],
            "fewer than the 99",
        ),  # fmt: skip
        (["--simulator", str(tmp_path / "r05.pt"), "--scene-name", "start_00"], "radius"),
        (
            [
                "--simulator",
                str(tmp_path / "sysid.pt"),
                "--scene-name",
                "start_00",
                "--renderer",
                "x",
            ],
            "--renderer is for learning from a video",
        ),  # fmt: skip
        (
            [
                "--simulator",
                str(tmp_path / "sysid.pt"),
                "--scene-name",
                "start_00",
                "--method",
                "ours",
                "--sysid-horizon",
                "5",
            ],
            "--sysid-horizon is for the viscosity fits",
        ),  # fmt: skip
    ]
    for extra, message in cases:
        assert main([*base, *extra]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "f" / "fluid.json").exists()


def test_models_print_the_response_figures(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    block = out[out.index("small-sysid-visc:") :]
    assert "response set (12 starts): one-to-one error at the true nu" in block
    assert "identified from particles within 1.3x" in block
    model, _ = load_simulator("small-sysid-visc")
    cfg = model.config
    assert (cfg.integrator, cfg.transition, cfg.conserve_momentum) == (
        "ballistic", "sph_viscosity", True,
    )  # fmt: skip


def test_a_latent_that_reads_viscosity_is_pinned_and_learned(response_set, tmp_path):
    """A latent model whose transition reads ν from latent dimension 0: its response is
    the latent pinned at each end (an untrained network still moves with the viscosity
    term), the pinned-to-the-truth rollouts are a row of their own, and --learn learns a
    fluid per viscosity, reads ν back from its latents and fills the transfer table."""
    torch.manual_seed(0)
    cfg = _config("probabilistic", 0.08, integrator="ballistic", transition="sph_viscosity")
    write_adapted(tmp_path / "prob.pt", build_simulator(cfg), "untrained", {})
    out = tmp_path / "report"
    argv = ["evaluate", "response", str(tmp_path / "prob.pt"), "--data", str(response_set)]
    argv += ["--out", str(out), "--learn", "1", "--learn-frames", "6", "--preset", "tiny"]
    assert main([*argv, "--quiet"]) == 0
    report = json.loads((out / "response.json").read_text(), parse_constant=_no_nan)
    name = str(tmp_path / "prob.pt")
    s = report["summary"]["models"]
    assert s[name]["response_ratio"]["min"] > 0.05  # the viscosity term acts
    assert f"{name} (latent ν pinned to the truth)" in s
    learned = report["models"][name]["learned"]
    (row,) = learned["starts"]
    assert row["start"] == "start_00" and row["transfer_to"] == "start_01"
    assert len(row["viscosity_read"]) == 6 and all(0.01 <= x <= 1.2 for x in row["viscosity_read"])
    assert np.asarray(row["transfer_mm"]).shape == (6, 6)
    assert "Transfer table" in (out / "response.md").read_text()
    assert len(list((out / "learned").glob("*/start_00_nu*/fluid.json"))) == 6
    with pytest.raises(ConfigError, match="sph_viscosity"):
        build_simulator(_config("probabilistic", 0.08)).pinned_viscosity(0.1).__enter__()


def test_the_latent_search_reads_each_fluid_before_the_fit(response_set, tmp_path):
    """--b-latent-search sets latent dimension 0 of Stage B's posterior to the viscosity
    whose rollout fits best before Adam starts: on the model's own rollouts at a pinned
    reading it finds that reading again, through learn its figures land in fluid.json,
    and a model whose latent reads no viscosity is refused by name."""
    from liphys.models.simulator import to_unit
    from liphys.stages.identify import bracket_search
    from liphys.stages.stage_b import ParticleError, ParticleObservation, StageB, StageBConfig

    x, tried = bracket_search(lambda u: (u - 0.3) ** 2, -1.0, 1.0)
    assert x == pytest.approx(0.3, abs=1e-9) and tried[-1][0] == x and len(tried) == 21
    torch.manual_seed(0)
    cfg = _config("probabilistic", 0.08, integrator="ballistic", transition="sph_viscosity")
    sim = build_simulator(cfg)
    obs = ParticleObservation(response_set / "nu0.1.h5", "start_00", frames=12)
    read = []
    for nu in (0.03, 0.2):
        fit = StageB(sim, None, obs, None, StageBConfig(iterations=1, latent_search=True))
        with torch.no_grad():
            fit.posterior.mu[:, 0] = float(to_unit(nu, cfg.viscosity_range))
            own = torch.stack([obs.positions[0], *fit.rollout(sample=False)])
            fit.posterior.mu.zero_()
        fit.photometric = ParticleError(own, fit.frames)  # the model's own rollout at nu
        fit.start()
        read.append(fit.searched["viscosity"])
        assert fit.searched["particle"] < 1e-3  # metres: back on its own rollout
    assert read == pytest.approx([0.03, 0.2], rel=0.15)
    write_adapted(tmp_path / "prob.pt", sim, "untrained", {})
    common = ["--preset", "tiny", "--quiet", "--scene-name", "start_00", "--frames", "8"]
    out = tmp_path / "fluid"
    argv = ["learn", str(response_set / "nu0.4.h5"), "--out", str(out), *common]
    assert main([*argv, "--simulator", str(tmp_path / "prob.pt"), "--b-latent-search"]) == 0
    searched = json.loads((out / "fluid.json").read_text())["stage_b"]["latent_search"]
    assert 0.01 <= searched["viscosity"] <= 1.2 and len(searched["tried"]) == 21  # the headroom
    from liphys.cli.options import field_pairs

    pairs = ["latent_search=true", "frames_per_step=8", "lr=0.5", "gradients=batched"]
    got = field_pairs(StageBConfig, pairs, "--learn-b")
    assert got == {"latent_search": True, "frames_per_step": 8, "lr": 0.5, "gradients": "batched"}
    for wrong in (["latent_search=maybe"], ["frames_per_step=eight"], ["speed=3"], ["lr"]):
        with pytest.raises(ConfigError, match="--learn-b"):
            field_pairs(StageBConfig, wrong, "--learn-b")
    write_adapted(tmp_path / "plain.pt", _sim("probabilistic"), "untrained", {})
    bad = ["learn", str(response_set / "nu0.4.h5"), "--out", str(tmp_path / "bad"), *common]
    assert main([*bad, "--simulator", str(tmp_path / "plain.pt"), "--b-latent-search"]) == 2
    assert not (tmp_path / "bad").exists()


def test_viscosity_headroom_lets_the_latent_read_above_the_range(response_set, tmp_path):
    """``viscosity_max`` lifts the clamp of the viscosity the transition reads from latent
    dimension 0 above the range (which otherwise caps it); Stage B's headroom sets it, the
    latent search then covers it and finds a reading above the range's top on the model's
    own rollout there, and learn writes it into the fluid's simulator; bad values are
    named."""
    from liphys.models.simulator import to_unit
    from liphys.stages.stage_b import ParticleError, ParticleObservation, StageB, StageBConfig

    torch.manual_seed(0)
    cfg = _config("probabilistic", 0.08, integrator="ballistic", transition="sph_viscosity")
    sim = build_simulator(cfg)
    u = torch.tensor([[-1.5], [0.0], [1.0], [3.0], [9.0]])
    assert sim.transition.viscosity(u).tolist() == pytest.approx([0.01, 0.205, 0.4, 0.4, 0.4])
    sim.with_viscosity_max(1.2)
    assert sim.config.viscosity_max == sim.transition.config.viscosity_max == 1.2
    assert sim.transition.viscosity(u).tolist() == pytest.approx([0.01, 0.205, 0.4, 0.79, 1.2])
    obs = ParticleObservation(response_set / "nu0.4.h5", "start_00", frames=12)
    fit = StageB(sim, None, obs, None, StageBConfig(iterations=1, latent_search=True))
    with torch.no_grad():
        fit.posterior.mu[:, 0] = float(to_unit(0.8, cfg.viscosity_range))
        own = torch.stack([obs.positions[0], *fit.rollout(sample=False)])
        fit.posterior.mu.zero_()
    fit.photometric = ParticleError(own, fit.frames)  # the model's own rollout at nu 0.8
    fit.start()
    assert fit.searched["viscosity"] == pytest.approx(0.8, rel=0.15)
    assert max(x for x, _ in fit.searched["tried"]) == pytest.approx(1.2)
    write_adapted(tmp_path / "prob.pt", build_simulator(cfg), "untrained", {})
    out = tmp_path / "fluid"
    argv = ["learn", str(response_set / "nu0.4.h5"), "--out", str(out), "--preset", "tiny"]
    argv += ["--quiet", "--scene-name", "start_00", "--frames", "8", "--b-latent-search"]
    argv += ["--simulator", str(tmp_path / "prob.pt"), "--b-viscosity-headroom", "3"]
    assert main(argv) == 0
    learned, _ = load_simulator(out)
    assert learned.config.viscosity_max == pytest.approx(1.2)
    searched = json.loads((out / "fluid.json").read_text())["stage_b"]["latent_search"]
    assert max(x for x, _ in searched["tried"]) == pytest.approx(1.2)
    with pytest.raises(ConfigError, match="factor on the viscosity range"):
        StageBConfig(viscosity_headroom=0.5)
    for bad in ({"viscosity_max": 0.2}, {"viscosity_max": 1.0, "transition": "cconv"}):
        with pytest.raises(ConfigError, match="viscosity_max"):
            _config("probabilistic", 0.08, **{"transition": "sph_viscosity", **bad})


def test_the_latent_search_reads_each_body_of_two(response_set):
    """With ``bodies``, the latent search goes on from the common reading to one reading
    a body (each searched with the other held): on the model's own rollout with the two
    halves of a scene pinned to ν 0.03 and 0.2 it reads each half's own."""
    from liphys.models.simulator import to_unit
    from liphys.stages.stage_b import ParticleError, ParticleObservation, StageB, StageBConfig

    torch.manual_seed(0)
    cfg = _config("probabilistic", 0.08, integrator="ballistic", transition="sph_viscosity")
    sim = build_simulator(cfg)
    obs = ParticleObservation(response_set / "nu0.1.h5", "start_00", frames=12)
    x = obs.positions[0]
    bodies = (x[:, 0] > x[:, 0].median()).long()
    fit = StageB(sim, None, obs, None, StageBConfig(iterations=1, latent_search=True),
                 bodies=bodies)  # fmt: skip
    truth = torch.where(bodies == 0, 0.03, 0.2)
    with torch.no_grad():
        fit.posterior.mu[:, 0] = to_unit(truth, cfg.viscosity_range)
        own = torch.stack([x, *fit.rollout(sample=False)])
        fit.posterior.mu.zero_()
    fit.photometric = ParticleError(own, fit.frames)  # the model's own rollout
    fit.start()
    per = [b["viscosity"] for b in fit.searched["bodies"]]
    assert per[0] < fit.searched["viscosity"] < per[1], fit.searched
    assert per == pytest.approx([0.03, 0.2], rel=0.3)
    with pytest.raises(ConfigError, match="give each particle its body"):
        StageB(sim, None, obs, None, StageBConfig(iterations=1), bodies=bodies[:-1])


def test_stage_b_on_a_few_frames_a_step_fits_and_resumes(response_set, tmp_path, monkeypatch):
    """--b-frames-per-step K --b-refresh-every R: each iteration compares K drawn frames,
    each one batched step from a rollout rerun every R iterations; the fit moves the
    error down, a run killed after a checkpoint resumes to the uninterrupted result, and
    settings that cannot work are refused by name."""
    from liphys.stages.stage_b import ParticleObservation, StageB, StageBConfig

    torch.manual_seed(0)
    sim = build_simulator(_config("probabilistic", 0.08, integrator="ballistic"))
    obs = ParticleObservation(response_set / "nu0.1.h5", "start_00", frames=10)
    cfg = StageBConfig(iterations=8, lr=0.05, gradients="batched", frames_per_step=3,
                       refresh_every=2, checkpoint_every=2)  # fmt: skip
    calls = []
    real = sim.transition.forward
    monkeypatch.setattr(
        sim.transition, "forward", lambda p, *a, **k: calls.append(len(p)) or real(p, *a, **k)
    )
    whole = StageB(sim, None, obs, None, cfg, run=tmp_path / "a").fit()
    n = len(obs.positions[0])
    assert n * 3 in calls  # the compared frames: one batched step of 3 copies
    assert whole["particle_after"] < whole["particle_before"]
    fit = StageB(sim, None, obs, None, cfg, run=tmp_path / "b")
    steps = iter(range(100))
    orig = fit.train_step

    def killed():
        if next(steps) == 5:
            raise KeyboardInterrupt
        return orig()

    monkeypatch.setattr(fit, "train_step", killed)
    with pytest.raises(KeyboardInterrupt):
        fit.fit()
    again = StageB(sim, None, obs, None, cfg, run=tmp_path / "b").fit()
    assert again["particle_after"] == whole["particle_after"]
    from liphys.stages.stage_b import load_posterior

    assert torch.equal(load_posterior(tmp_path / "a")[0], load_posterior(tmp_path / "b")[0])
    with pytest.raises(ConfigError, match="gradients batched"):
        StageBConfig(frames_per_step=3)
    with pytest.raises(ConfigError, match="refresh"):
        StageBConfig(gradients="batched", frames_per_step=3, refresh_every=3, checkpoint_every=10)


def test_the_posterior_can_start_at_the_priors_mean_latents(response_set):
    """--b-latent-init prior: Stage B's posterior means start at each particle's mean of
    the prior's latent means over the model's own rollout (no observation)."""
    from liphys.stages.stage_b import ParticleObservation, StageB, StageBConfig, rollout_with_prior

    torch.manual_seed(0)
    sim = build_simulator(_config("probabilistic", 0.08, transition="sph_viscosity"))
    obs = ParticleObservation(response_set / "nu0.1.h5", "start_00", frames=6)
    fit = StageB(sim, None, obs, None, StageBConfig(iterations=1, latent_init="prior"))
    assert float(fit.posterior.mu.detach().abs().max()) == 0.0
    fit.start()
    with torch.no_grad():
        _, priors = rollout_with_prior(
            sim, fit.batch, fit.x0, fit.v0, max(fit.frames), sample=False
        )
    want = torch.stack([mu for mu, _ in priors]).mean(0)
    assert torch.allclose(fit.posterior.mu, want.reshape(fit.posterior.mu.shape))
    assert float(fit.posterior.mu.detach().abs().max()) > 0
    with pytest.raises(ConfigError, match="latent_init"):
        StageBConfig(latent_init="posterior")

"""Stages B and C, ``liphys learn`` and ``liphys simulate`` (issue 11), on tiny sizes."""

import json

import numpy as np
import pytest
import torch

from liphys.cli import main
from liphys.data import ParticleFile
from liphys.data.video import VideoFolder
from liphys.errors import ConfigError
from liphys.models import build_simulator
from liphys.stages.learn import write_adapted
from test_stage_a import _config
from test_visual import _cuboid_file, _falling_file


def _sim(kind="probabilistic", radius=0.08, seed=0):
    torch.manual_seed(seed)
    return build_simulator(_config(kind, radius))


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Stage B's backward through the renderer is not bitwise reproducible with two
    threads (the fit drifts by 1e-3 in 12 steps), so the resume comparisons run on one
    thread, as benchmarks/kill_rerun.py does."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def visual(tmp_path_factory):
    """A 3-frame tiny Cuboid video, a renderer trained on it and an untrained tiny
    probabilistic simulator saved as a checkpoint."""
    d = tmp_path_factory.mktemp("learn")
    data = _cuboid_file(d / "cuboid.h5")
    common = ["--preset", "tiny", "--quiet"]
    argv = ["generate", "video", "--data", str(data), "--out", str(d / "video"), "--workers", "1"]
    assert main([*argv, *common]) == 0
    assert main(["train", "renderer", str(d / "video"), "--out", str(d / "renderer"), *common]) == 0
    write_adapted(d / "sim.pt", _sim(), "untrained", {})
    write_adapted(d / "cconv.pt", _sim("cconv"), "untrained", {})
    write_adapted(d / "other_radius.pt", _sim(radius=0.05), "untrained", {})
    return d


@pytest.fixture(scope="module")
def learned(visual):
    """One fluid learned from the fixture's video (tiny sizes)."""
    assert _learn(visual, visual / "fluid") == 0
    return visual / "fluid"


def _written(folder):
    from liphys.procs import LOCK_NAME

    return [p for p in folder.rglob("*") if p.name != LOCK_NAME] if folder.exists() else []


def _learn(visual, out, *extra, sim="sim.pt"):
    """``learn`` on the fixture's video through its renderer, the photometric loss and the
    random first-frame fill (unless ``extra`` names others): the paper's pipeline, which
    most tests here check."""
    argv = ["learn", str(visual / "video"), "--simulator", str(visual / sim)]
    argv += ["--renderer", str(visual / "renderer"), "--out", str(out), "--preset", "tiny"]
    if "--loss" not in extra:
        argv += ["--loss", "photometric"]
    if not {"--sampling", "--reuse", "--initial"} & set(extra):
        argv += ["--sampling", "random"]
    return main([*argv, "--quiet", *extra])


def test_video_to_learned_fluid_to_a_new_scene(visual, learned, tmp_path):
    fluid = learned
    info = json.loads((fluid / "fluid.json").read_text())
    b, c = info["stage_b"], info["stage_c"]
    assert b["photometric_after"] < b["photometric_before"], b  # Stage B fits the video
    assert c["kl_after"] < 0.75 * c["kl_before"], c  # Stage C moves the prior to q(ẑ)
    assert info["n_particles"] > 10 and len(b["latent_mean"]) == 8
    for stage in ("initial", "renderer", "stage_b", "stage_c"):
        assert (fluid / stage).is_dir()
    # The same command again finds every stage done and changes nothing.
    before = (fluid / "simulator.pt").read_bytes()
    assert _learn(visual, fluid) == 0
    assert (fluid / "simulator.pt").read_bytes() == before
    # The learned fluid in a scene it never saw: a Sphere in the pillar box.
    out = tmp_path / "sphere.h5"
    argv = ["simulate", str(fluid), "--body", "sphere", "--container", "pillar", "--frames", "8"]
    video = ["--video", str(tmp_path / "sv"), "--preset", "tiny", "--workers", "1"]
    assert main([*argv, "--out", str(out), *video, "--quiet"]) == 0
    assert VideoFolder(tmp_path / "sv").n_frames == 8  # every frame, by the ground-truth renderer
    with ParticleFile(out) as pf:
        rec = pf.read(pf.scenes[0])
    assert rec.positions.shape[0] == 8 and rec.attrs["container"] == "pillar"
    assert np.isfinite(rec.positions).all()
    assert not np.allclose(rec.positions[-1], rec.positions[0])
    assert main(["show", str(out), "--out", str(tmp_path / "s.png")]) == 0
    # Stage C changed the prior learner and nothing else.
    from liphys.stages.stage_a import load_simulator

    adapted, _ = load_simulator(fluid)
    base = _sim()
    for k, v in adapted.state_dict().items():
        same = torch.equal(v, base.state_dict()[k])
        assert same == (not k.startswith(("encoder.", "prior."))), k


def test_interrupted_stages_resume_to_the_uninterrupted_result(visual, learned, tmp_path):
    from liphys.stages import stage_b as sb
    from liphys.stages.stage_c import StageC

    (tmp_path / "a").symlink_to(learned)  # the uninterrupted run
    calls = {"n": 0}
    orig_b, orig_c = sb.StageB.train_step, StageC.train_step

    def flaky(orig):
        def step(self):
            calls["n"] += 1
            if calls["n"] in (7, 16):  # in Stage B after a checkpoint, then in Stage C
                raise KeyboardInterrupt
            return orig(self)

        return step

    sb.StageB.train_step, StageC.train_step = flaky(orig_b), flaky(orig_c)
    try:
        assert _learn(visual, tmp_path / "b") == 130
        assert not (tmp_path / "b" / "stage_c").exists()
        assert _learn(visual, tmp_path / "b") == 130
        assert (tmp_path / "b" / "stage_b" / "metrics.json").is_file()
    finally:
        sb.StageB.train_step, StageC.train_step = orig_b, orig_c
    assert _learn(visual, tmp_path / "b") == 0
    for name in ("stage_b", "stage_c"):
        a = json.loads((tmp_path / "a" / name / "metrics.json").read_text())
        b = json.loads((tmp_path / "b" / name / "metrics.json").read_text())
        assert a == b, name
    assert (tmp_path / "a" / "simulator.pt").read_bytes() != b""
    from liphys.stages.stage_a import load_simulator

    ma, _ = load_simulator(tmp_path / "a")
    mb, _ = load_simulator(tmp_path / "b")
    for (k, va), vb in zip(ma.state_dict().items(), mb.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    logs = (tmp_path / "b" / "stage_b" / "log.csv").read_text().splitlines()
    assert len(logs) == 1 + 12 and logs[0].startswith("step")


def test_learn_refuses_what_it_cannot_use_before_any_work(visual, tmp_path):
    cases = {
        "cconv": (["--simulator", str(visual / "cconv.pt")], "prior learner|latent"),
        "radius": (["--simulator", str(visual / "other_radius.pt")], "particle radius is 0.08"),
        "frames": (["--frames", "9"], "has 3 frames, fewer than the 9"),
        "container": (["--container", "teapot"], "unknown container"),
    }
    for name, (extra, _) in cases.items():
        out = tmp_path / name
        sim = extra[1].split("/")[-1] if extra[0] == "--simulator" else "sim.pt"
        rest = [] if extra[0] == "--simulator" else extra
        assert _learn(visual, out, *rest, sim=sim) == 2, name
        assert _written(out) == [], name  # nothing but the folder's lock
    from liphys.stages.learn import learn

    for extra, pattern in cases.values():
        kw = {"simulator": visual / "sim.pt"}
        if extra[0] == "--simulator":
            kw["simulator"] = extra[1]
        elif extra[0] == "--frames":
            kw["frames"] = 9
        else:
            kw["container"] = extra[1]
        with pytest.raises(ConfigError, match=pattern):
            learn(visual / "video", renderer=visual / "renderer", out=tmp_path / "x",
                  preset="tiny", progress=False, **kw)  # fmt: skip


def test_a_folder_of_another_learning_run_is_refused(visual, learned):
    before = (learned / "simulator.pt").read_bytes()
    assert _learn(visual, learned, "--gradients", "detached") == 2
    assert (learned / "simulator.pt").read_bytes() == before


def test_stage_b_recompute_gives_the_same_gradients(visual):
    from liphys.stages.renderer import load_renderer, read_particles
    from liphys.stages.stage_b import StageB, StageBConfig

    video = VideoFolder(visual / "video")
    x0 = read_particles(visual / "cuboid.h5")[0]
    rend = load_renderer(visual / "renderer")
    grads = {}
    for mode, recompute in (("full", False), ("full", True), ("detached", False)):
        cfg = StageBConfig(iterations=1, lr=0.1, rays_per_frame=32, gradients=mode,
                           recompute=recompute)  # fmt: skip
        b = StageB(_sim(), rend, video, x0, cfg)
        with torch.no_grad():
            b.posterior.mu.normal_(generator=torch.Generator().manual_seed(3))
        loss = b.photometric(b.rollout(), b.photometric.sample(32, torch.Generator()))
        loss.backward()
        grads[mode, recompute] = b.posterior.mu.grad.clone()
    full, again, detached = grads["full", False], grads["full", True], grads["detached", False]
    assert full.abs().max() > 0
    torch.testing.assert_close(again, full, rtol=1e-5, atol=1e-9)
    assert not torch.allclose(detached, full)  # one step detached: another estimator


@pytest.mark.parametrize("sample", [True, False])
def test_batched_stage_b_is_algorithm_1_in_one_step(visual, sample):
    """``gradients="batched"``: the same frames and the same gradients as the detached
    update (Algorithm 1), from one batched transition call, with latents drawn or not."""
    from liphys.stages.renderer import read_particles
    from liphys.stages.stage_b import StageB, StageBConfig

    video = VideoFolder(visual / "video")
    x0 = read_particles(visual / "cuboid.h5")[0]
    got = {}
    for mode in ("detached", "batched"):
        cfg = StageBConfig(iterations=1, lr=0.1, gradients=mode, loss="silhouette")
        b = StageB(_sim(), None, video, x0, cfg)
        with torch.no_grad():
            b.posterior.mu.normal_(generator=torch.Generator().manual_seed(3))
        b.gen.manual_seed(11)
        frames = b.rollout(sample)
        loss = b.photometric(frames, {})
        loss.backward()
        got[mode] = (torch.stack(frames).detach(), b.posterior.mu.grad.clone(),
                     b.posterior.raw_std.grad)  # fmt: skip
    (fd, gd, sd), (fb, gb, sb) = got["detached"], got["batched"]
    torch.testing.assert_close(fb, fd, rtol=1e-5, atol=1e-6)
    assert gd.abs().max() > 0
    torch.testing.assert_close(gb, gd, rtol=1e-4, atol=1e-8)
    if sample:
        torch.testing.assert_close(sb, sd, rtol=1e-4, atol=1e-8)


def test_simulate_from_a_true_scene_and_bad_requests(tiny_particles, tmp_path):
    sim = _sim(radius=0.08)
    write_adapted(tmp_path / "sim.pt", sim, "untrained", {})
    out = tmp_path / "s.h5"
    argv = ["simulate", str(tmp_path / "sim.pt"), "--scene", str(tiny_particles / "test.h5")]
    assert main([*argv, "--given", "2", "--frames", "6", "--out", str(out), "--quiet"]) == 0
    with ParticleFile(tiny_particles / "test.h5") as pf:
        truth = pf.read(pf.scenes[0])
    with ParticleFile(out) as pf:
        rec = pf.read(pf.scenes[0])
    assert rec.positions.shape == (6, *truth.positions.shape[1:])
    np.testing.assert_array_equal(rec.positions[:2], truth.positions[:2])
    assert not np.allclose(rec.positions[2], truth.positions[2], atol=1e-7)
    bad = {
        "no scene or body": [],
        "unknown body": ["--body", "teapot"],
        "not h5": ["--body", "sphere", "--out", str(tmp_path / "x.txt")],
        "too few frames": ["--scene", str(tiny_particles / "test.h5"), "--frames", "1"],
        "no such scene": ["--scene", str(tiny_particles / "test.h5"), "--scene-name", "nope"],
    }
    for name, extra in bad.items():
        if "--out" not in extra:
            extra = [*extra, "--out", str(tmp_path / f"{name}.h5")]
        assert main(["simulate", str(tmp_path / "sim.pt"), *extra, "--quiet"]) == 2, name
        assert not (tmp_path / f"{name}.h5").exists(), name
    write_adapted(tmp_path / "sysid.pt", _sim("sysid"), "untrained", {})
    argv = ["simulate", str(tmp_path / "sysid.pt"), "--body", "sphere", "--frames", "4"]
    assert main([*argv, "--out", str(tmp_path / "y.h5"), "--quiet"]) == 2
    argv += ["--viscosity", "0.1", "--density", "1000"]
    assert main([*argv, "--out", str(tmp_path / "y.h5"), "--quiet"]) == 0


def test_a_particle_file_made_elsewhere_is_shown_and_simulated(tiny_particles, tmp_path):
    """No liphys container name, no body list: its own boundary particles are enough."""
    from liphys.data import write_scene_file

    with ParticleFile(tiny_particles / "test.h5") as pf:
        rec = pf.read(pf.scenes[0])
    rec.attrs = {k: rec.attrs[k] for k in ("particle_radius", "dt")}
    rec.name = "elsewhere"
    write_scene_file(tmp_path / "foreign.h5", "test", rec)
    for out in ("f.png", "f.gif"):
        assert main(["show", str(tmp_path / "foreign.h5"), "--out", str(tmp_path / out)]) == 0
    write_adapted(tmp_path / "sim.pt", _sim(), "untrained", {})
    argv = ["simulate", str(tmp_path / "sim.pt"), "--scene", str(tmp_path / "foreign.h5")]
    assert main([*argv, "--frames", "5", "--out", str(tmp_path / "s.h5"), "--quiet"]) == 0
    assert main(["show", str(tmp_path / "s.h5"), "--out", str(tmp_path / "s.png")]) == 0


def test_a_video_with_only_transforms_json_and_images_is_learned(visual, tmp_path):
    """A NeRF-style folder: the radius comes from the simulator, walls from --container."""
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(visual / "video", bare)
    (bare / "scene.json").unlink()
    argv = ["learn", str(bare), "--simulator", str(visual / "sim.pt"), "--renderer"]
    argv += [str(visual / "renderer"), "--preset", "tiny", "--quiet", "--out"]
    assert main([*argv, str(tmp_path / "f0")]) == 2  # no container known: refused
    assert _written(tmp_path / "f0") == []
    # The walls as a closed mesh of the user's own (here the default box's shape).
    from liphys.scenes.containers import _box_mesh, write_obj

    write_obj(tmp_path / "walls.obj", *_box_mesh((-1, 0, -1), (1, 4, 1)))
    walls = str(tmp_path / "walls.obj")
    assert main([*argv, str(tmp_path / "f1"), "--container", walls]) == 0
    scene = json.loads((tmp_path / "f1" / "video" / "scene.json").read_text())
    assert scene["particle_radius"] == 0.08 and scene["container"] == walls
    info = json.loads((tmp_path / "f1" / "fluid.json").read_text())
    assert info["stage_c"]["kl_after"] < info["stage_c"]["kl_before"]
    assert not (bare / "scene.json").exists()  # the user's folder is left as it was


def test_transfer_tables_for_a_learned_fluid(visual, learned, tmp_path, cache_dir, capsys):
    """Tables 3 and 4 on the tiny evaluation sets: every method, set and metric present."""
    from liphys.generate import eval_set_specs, generate
    from liphys.presets import get_preset

    ev = tmp_path / "eval"
    preset = get_preset("tiny")
    specs = {k: v for k, v in eval_set_specs(preset, 0, False).items() if "rho1000" in k}
    generate(ev, "eval-sets", "tiny", preset, specs, 0, 2, cache_dir=cache_dir, progress=False)
    fluid = learned
    out = tmp_path / "transfer"
    argv = ["evaluate", "transfer", "--fluid", f"rho1000_nu0.08={fluid}", "--eval", str(ev)]
    argv += ["--baseline", str(visual / "sim.pt"), "--samples", "2"]
    argv += ["--also", f"again:rho1000_nu0.08={fluid}"]
    # Table 4's given frames follow the data (12 of the tiny sets' 15); too many is
    # refused, naming the flag, before any table is written
    assert main([*argv, "--out", str(tmp_path / "t50"), "--future-given", "50", "--quiet"]) == 2
    assert "--future-given" in capsys.readouterr().err
    assert not (tmp_path / "t50" / "table3.md").exists()
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    t3 = json.loads((out / "table3.json").read_text())
    t4 = json.loads((out / "table4.json").read_text())
    assert {r["set"] for r in t3} == {"geometry", "boundary"} and {r["set"] for r in t4} == {
        "cuboid"
    }
    assert len({r["method"] for r in t3}) == 4  # baseline, unadapted, the --also row, ours
    assert all(np.isfinite(r["dbar_mm"]) and r["samples"] == 2 for r in t3 + t4)
    md = (out / "table3.md").read_text()
    assert "Ours (prior adapted to the video)" in md and "boundary rho1000_nu0.08" in md
    assert (out / "geometry_rho1000_nu0.08" / "table2.json").is_file()
    bad = ["evaluate", "transfer", "--fluid", "nothing", "--eval", str(ev), "--out"]
    assert main([*bad, str(tmp_path / "x"), "--quiet"]) == 2
    # A baseline's fluid makes that baseline's row, with no Stage A row of its own.
    from liphys.eval.transfer import OURS, fluid_row

    assert fluid_row(fluid) == (OURS, str(visual / "sim.pt"))
    info = json.loads((fluid / "fluid.json").read_text())
    info["request"]["method"] = "pacnerf"
    (tmp_path / "pac").mkdir()
    (tmp_path / "pac" / "fluid.json").write_text(json.dumps(info))
    assert fluid_row(tmp_path / "pac") == ("PAC-NeRF (MPM viscosity fitted to the video)", None)


def test_baselines_fit_through_the_same_renderer(visual, learned, tmp_path):
    """NeuroFluid fine-tunes T_θ; Sys-ID fits ν, ρ, which then travel to a new scene."""
    fluid = learned
    write_adapted(tmp_path / "sysid.pt", _sim("sysid"), "untrained", {})
    write_adapted(tmp_path / "cconv.pt", _sim("cconv"), "untrained", {})
    reuse = ["--reuse", str(fluid)]
    argv = ["learn", str(visual / "video"), "--renderer", str(visual / "renderer")]
    argv += ["--preset", "tiny", "--quiet", "--method"]
    sysid = tmp_path / "sysid"
    run = [*argv, "sysid", "--simulator", str(tmp_path / "sysid.pt"), "--out", str(sysid)]
    assert main([*run, *reuse, "--sysid-fit", "gradient"]) == 0  # Adam on log nu, log rho
    info = json.loads((sysid / "fluid.json").read_text())
    nu, rho = info["properties"]["viscosity"], info["properties"]["density"]
    assert 0.01 <= nu <= 0.4 and 500 <= rho <= 2000
    assert nu != pytest.approx(0.02**0.5, rel=1e-4)  # moved from the start (geometric mean)
    assert not (sysid / "initial").exists()  # the first frame and renderer were reused
    from liphys.stages.stage_a import load_simulator

    sim, _ = load_simulator(sysid)
    assert sim.config.fixed_properties == pytest.approx((nu, rho))
    out = tmp_path / "s.h5"
    cmd = ["simulate", str(sysid), "--body", "sphere", "--frames", "4", "--out", str(out)]
    assert main([*cmd, "--quiet"]) == 0  # no --viscosity needed: the fitted ones are used
    sweep = ["evaluate", "sweep", str(fluid), "--simulator", str(tmp_path / "sysid.pt")]
    sweep += ["--viscosity", "0.02", "0.2", "--rays", "64", "--out", str(tmp_path / "w.json")]
    assert main([*sweep, "--quiet"]) == 0
    curve = json.loads((tmp_path / "w.json").read_text())
    assert [r["viscosity"] for r in curve["rows"]] == [0.02, 0.2]
    assert curve["rows"][0]["photometric"] != curve["rows"][1]["photometric"]
    nf = tmp_path / "nf"
    bare = [a for a in argv if a not in ("--renderer", str(visual / "renderer"))]
    run = [*bare, "neurofluid", "--simulator", str(tmp_path / "cconv.pt"), "--out", str(nf)]
    assert main([*run, *reuse]) == 0  # no --renderer: the reused folder's
    assert json.loads((nf / "request.json").read_text())["renderer"] == str(visual / "renderer")
    tuned, _ = load_simulator(nf)
    base = _sim("cconv")
    changed = [k for k, v in tuned.state_dict().items() if not torch.equal(v, base.state_dict()[k])]
    assert changed and all(k.startswith("transition.") for k in changed)
    # A model of the wrong kind for the method is refused before any work.
    bad = [*argv, "sysid", "--simulator", str(tmp_path / "cconv.pt"), "--out", str(tmp_path / "b")]
    assert main([*bad, *reuse]) == 2
    assert _written(tmp_path / "b") == []


def test_demo_runs_the_pipeline_on_tiny_sizes(tmp_path, cache_dir, capsys):
    """make demo's command at the tiny size, out of the box (issue 28, 1): its own tiny
    models trained on the way, truth, video, learn, simulate, GIF, d̄."""
    out = tmp_path / "demo"
    argv = ["demo", "--preset", "tiny", "--out", str(out), "--workers", "2", "--quiet"]
    assert main([*argv, "--cache", str(cache_dir)]) == 0
    out_text = capsys.readouterr().out
    assert "d-bar against the DFSPH truth" in out_text
    assert {p.name for p in (out / "models").iterdir()} >= {
        "probabilistic_visc",
        "cconv",
        "renderer",
    }
    result = json.loads((out / "demo.json").read_text())
    assert set(result["dbar_mm"]) == {"ours", "cconv"}
    # the tiny simulator's latent reads a viscosity, printed beside the hidden truth
    assert 0.01 <= result["viscosity_read"] <= 1.2  # up to 3 x the range's top (the headroom)
    nu = result["viscosity_read"]
    assert f"read from the learned latents {nu:.3g}, the hidden truth 0.08" in out_text
    assert all(np.isfinite(v) and v > 0 for v in result["dbar_mm"].values())
    import imageio.v3 as iio

    assert iio.imread(out / "demo.gif").shape[0] == 15  # every frame of the novel scene
    assert (out / "fluid" / "fluid.json").is_file()


def test_ablations_without_stage_b_and_with_the_true_first_frame(visual, tmp_path):
    """Table 6's rows: Stage C on the photometric error alone; Ours† (true x_1)."""
    nob = tmp_path / "nob"
    assert _learn(visual, nob, "--method", "no_stage_b") == 0
    info = json.loads((nob / "fluid.json").read_text())
    assert "stage_b" not in info and info["stage_c"]["iterations"] == 6
    assert info["request"]["method"] == "no_stage_b"
    assert not (nob / "stage_b").exists()
    dagger = tmp_path / "dagger"
    assert _learn(visual, dagger, "--initial", str(visual / "cuboid.h5")) == 0
    info = json.loads((dagger / "fluid.json").read_text())
    with ParticleFile(visual / "cuboid.h5") as pf:
        n = pf.read(pf.scenes[0]).n_particles
    assert info["n_particles"] == n and info["initial"]["estimate"]["given"]


def test_the_probe_reads_a_learned_fluids_viscosity(learned):
    from liphys.eval.probe import fluid_viscosities, predict

    coef = [0.1, 0, 0, 0, 0, 0, 0, 0, 0.2]  # ν = 0.1 z_1 + 0.2
    assert predict(coef, [1.0] + [5.0] * 7) == pytest.approx(0.3)
    (row,) = fluid_viscosities(coef, [learned])
    info = json.loads((learned / "fluid.json").read_text())
    assert row["stage_b"] == pytest.approx(0.2 + 0.1 * info["stage_b"]["latent_mean"][0])
    assert row["stage_c"] == pytest.approx(0.2 + 0.1 * info["stage_c"]["prior_latent_mean"][0])


def test_stop_after_prepares_the_first_stages_for_reuse(visual, tmp_path):
    """--stop-after ends after the first frame or the renderer; the same command goes on
    from there, and --reuse takes the prepared stages into another fluid folder."""
    from liphys.errors import DatasetError
    from liphys.stages.learn import fluid_inputs

    pre = tmp_path / "pre"
    assert _learn(visual, pre, "--stop-after", "initial") == 0
    assert (pre / "initial" / "initial.h5").is_file()
    with pytest.raises(DatasetError, match="before the renderer"):
        fluid_inputs(pre)
    assert not (pre / "renderer").exists() and not (pre / "fluid.json").exists()
    assert _learn(visual, pre, "--stop-after", "renderer") == 0
    assert (pre / "renderer" / "metrics.json").is_file() and not (pre / "stage_b").exists()
    prepared = json.loads((pre / "prepared.json").read_text())
    assert prepared["stopped_after"] == "renderer" and len(prepared["observed_frames"]) == 2
    # The Sys-ID sweep reads a prepared folder: it needs only the first frame and renderer.
    write_adapted(tmp_path / "sysid.pt", _sim("sysid"), "untrained", {})
    sweep = ["evaluate", "sweep", str(pre), "--simulator", str(tmp_path / "sysid.pt")]
    sweep += ["--viscosity", "0.02", "0.2", "--rays", "32", "--out", str(tmp_path / "w.json")]
    assert main([*sweep, "--quiet"]) == 0
    first = (pre / "initial" / "initial.h5").read_bytes()
    ours = tmp_path / "ours"
    assert _learn(visual, ours, "--reuse", str(pre)) == 0
    info = json.loads((ours / "fluid.json").read_text())
    assert info["stage_c"]["kl_after"] < info["stage_c"]["kl_before"]
    assert not (ours / "initial").exists()
    assert _learn(visual, pre) == 0  # the same command, without --stop-after, goes on
    assert (pre / "initial" / "initial.h5").read_bytes() == first  # not estimated again
    assert (pre / "fluid.json").is_file() and not (pre / "prepared.json").exists()
    # Nothing to stop after when the stages come from elsewhere; an unknown stage.
    assert _learn(visual, tmp_path / "x", "--reuse", str(pre), "--stop-after", "initial") == 2
    assert _written(tmp_path / "x") == []


def test_sampling_chooses_how_the_estimated_first_frame_is_filled(visual, tmp_path, capsys):
    """--sampling relaxed fills the estimated occupancy as estimate-initial --sampling does
    (the same particles), is part of the request (a folder of another sampling is
    refused), and cannot shape a first frame that --initial or --reuse gives."""
    from liphys.presets import get_visual_preset
    from liphys.stages.initial_state import estimate_initial
    from liphys.stages.renderer import read_particles

    out = tmp_path / "relaxed"
    assert _learn(visual, out, "--sampling", "relaxed", "--stop-after", "initial") == 0
    report = json.loads((out / "initial" / "estimate.json").read_text())["estimate"]
    assert report["sampling"] == "relaxed"
    x = read_particles(out / "initial" / "initial.h5")[0]
    same = estimate_initial(visual / "video", get_visual_preset("tiny"), sampling="relaxed",
                            progress=False)  # fmt: skip
    assert np.allclose(x, same.positions)
    assert _learn(visual, out, "--stop-after", "initial") == 2  # the default sampling: refused
    capsys.readouterr()
    given = ["--initial", str(out / "initial" / "initial.h5")]
    for other in (given, ["--reuse", str(out)]):
        assert _learn(visual, tmp_path / "x", "--sampling", "lattice", *other) == 2
        assert "--sampling shapes the estimated first frame" in capsys.readouterr().err
    particles = ["learn", str(visual / "cuboid.h5"), "--simulator", str(visual / "sim.pt")]
    assert main([*particles, "--out", str(tmp_path / "x"), "--sampling", "relaxed"]) == 2
    assert "--sampling is for learning from a video" in capsys.readouterr().err
    assert _written(tmp_path / "x") == []


def test_simulate_warns_when_the_fluid_leaves_its_container(tmp_path, capsys):
    """Issue 28 (7): a network that pushes every particle down through the floor; the
    command says what share ends outside, and its picture's titles are not cut off."""
    import imageio.v3 as iio

    sim = _sim("cconv")
    with torch.no_grad():
        sim.transition.net.denses[-1].bias.copy_(torch.tensor([0.0, -60.0, 0.0]))  # m/128
    write_adapted(tmp_path / "sink.pt", sim, "untrained", {})
    out = tmp_path / "sink.h5"
    argv = ["simulate", str(tmp_path / "sink.pt"), "--body", "sphere", "--frames", "12"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "liphys: warning:" in err and "100.0 % of the particles end outside" in err
    write_adapted(tmp_path / "still.pt", _sim("cconv"), "untrained", {})
    argv[1] = str(tmp_path / "still.pt")
    assert main([*argv[:-1], "2", "--out", str(tmp_path / "still.h5"), "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert main(["show", str(out), "--out", str(tmp_path / "sink.png")]) == 0
    im = iio.imread(tmp_path / "sink.png")[..., :3]
    assert im[:2].min() == 255  # white above the titles: none runs off the top


def test_loss_weights_are_parsed_and_bad_ones_named():
    from liphys.stages.stage_b import StageBConfig, parse_loss

    assert parse_loss(None) == {"photometric": 1.0}
    assert parse_loss("silhouette") == {"silhouette": 1.0}
    assert parse_loss("photometric=0.5, silhouette=2") == {"photometric": 0.5, "silhouette": 2.0}
    assert parse_loss("photometric=0,silhouette=1") == {"silhouette": 1.0}
    for bad, what in (("rgb=1", "no loss 'rgb'"), ("silhouette=x", "not a number"),
                      ("silhouette=-1", ">= 0"), ("photometric=0", "above 0")):  # fmt: skip
        with pytest.raises(ConfigError, match=what):
            parse_loss(bad)
    with pytest.raises(ConfigError, match="no loss"):
        StageBConfig(loss="depth=1")


def test_the_silhouette_loss_sees_where_the_particles_are(visual):
    """The video's alpha against splats of its own particles is lower than against the
    same particles moved by a few radii, every frame, and its gradient reaches a Stage B
    posterior's means through the rollout."""
    from liphys.stages.renderer import read_particles
    from liphys.stages.stage_b import Mixed, Silhouette, StageB, StageBConfig

    video = VideoFolder(visual / "video")
    truth = torch.from_numpy(read_particles(visual / "cuboid.h5"))
    sil = Silhouette(video, [1, 2], video.radius, size=24)
    assert sil.targets[1].shape[0] == len(video.frames[1])
    assert 0.2 < float(sil.targets[1].max()) <= 1.0
    right = float(sil([truth[1], truth[2]], {}))
    moved = float(sil([truth[1] + 0.15, truth[2] + 0.15], {}))
    assert right < 0.5 * moved
    cfg = StageBConfig(iterations=1, lr=0.1, rays_per_frame=16, loss="photometric=1,silhouette=1")
    b = StageB(_sim(), None, video, truth[0].numpy(), cfg, frames=[1, 2])
    assert isinstance(b.photometric, Mixed) and b.loss_name == "loss"
    only = StageB(_sim(), None, video, truth[0].numpy(), StageBConfig(loss="silhouette"), [1, 2])
    assert isinstance(only.photometric, Silhouette)
    loss = only.photometric(only.rollout(), {})
    loss.backward()
    assert only.posterior.mu.grad.abs().max() > 0


def test_chamfer_matches_brute_force_and_its_gradient_checks():
    """``chamfer`` (nearest pairs found by a k-d tree, without a gradient) equals the
    symmetric Chamfer distance of a full distance matrix, with or without a tree built
    before, and its gradient in either set passes gradcheck."""
    from scipy.spatial import cKDTree

    from liphys.stages.stage_b import chamfer, nearest

    g = torch.Generator().manual_seed(3)
    x = torch.rand(37, 3, generator=g, dtype=torch.float64)
    y = torch.rand(53, 3, generator=g, dtype=torch.float64)
    d = torch.cdist(x, y)
    brute = d.min(1).values.mean() + d.min(0).values.mean()
    assert float(chamfer(x, y)) == pytest.approx(float(brute), rel=1e-9)
    assert torch.equal(nearest(x, y), d.argmin(1))
    assert float(chamfer(x, y, cKDTree(y.numpy()))) == pytest.approx(float(brute), rel=1e-9)
    x.requires_grad_(True)
    y.requires_grad_(True)
    assert torch.autograd.gradcheck(chamfer, (x, y), eps=1e-7, atol=1e-6)


def test_the_geometry_loss_sees_where_the_particles_are(visual):
    """Each frame's visual hull holds the fluid: the Chamfer distance to it is lower for
    the frame's own particles than for them moved by a few radii, and its gradient
    reaches a Stage B posterior's means through the rollout (no renderer needed)."""
    from liphys.stages.renderer import read_particles
    from liphys.stages.stage_b import Geometry, StageB, StageBConfig

    video = VideoFolder(visual / "video")
    truth = torch.from_numpy(read_particles(visual / "cuboid.h5"))
    geo = Geometry(video, [1, 2], video.radius)
    assert set(geo.clouds) == {1, 2} and len(geo.clouds[1]) > 0
    right = float(geo([truth[1], truth[2]], {}))
    moved = float(geo([truth[1] + 0.15, truth[2] + 0.15], {}))
    assert right < 0.75 * moved
    only = StageB(_sim(), None, video, truth[0].numpy(), StageBConfig(loss="geometry"), [1, 2])
    assert isinstance(only.photometric, Geometry) and only.loss_name == "geometry"
    only.photometric(only.rollout(), {}).backward()
    assert only.posterior.mu.grad.abs().max() > 0


def test_learn_through_the_geometry_loss_needs_no_renderer(visual, tmp_path, capsys):
    """``learn VIDEO --loss geometry`` without --renderer: the first frame is estimated,
    no renderer is warmed up, Sys-ID fits through the hulls; the photometric loss without
    a renderer, and reusing that folder for it, are refused by name."""
    write_adapted(tmp_path / "sysid.pt", _sim("sysid"), "untrained", {})
    head = ["learn", str(visual / "video"), "--simulator", str(tmp_path / "sysid.pt"),
            "--preset", "tiny", "--quiet", "--method", "sysid"]  # fmt: skip
    out = tmp_path / "geo"
    assert main([*head, "--loss", "geometry", "--out", str(out)]) == 0
    info = json.loads((out / "fluid.json").read_text())
    assert info["sysid"]["geometry_before"] > 0 and "photometric_before" not in info["sysid"]
    assert info["request"]["renderer"] is None and "renderer" not in info
    assert not (out / "renderer").exists()
    sim = ["simulate", str(out), "--body", "sphere", "--frames", "4", "--quiet"]
    assert main([*sim, "--out", str(tmp_path / "s.h5")]) == 0  # the fluid simulates as any
    capsys.readouterr()
    photometric = [*head, "--loss", "photometric"]
    assert main([*photometric, "--out", str(tmp_path / "p")]) == 2
    assert "needs --renderer" in capsys.readouterr().err
    assert main([*photometric, "--out", str(tmp_path / "q"), "--reuse", str(out)]) == 2
    assert "not warmed up" in capsys.readouterr().err
    assert not (tmp_path / "q").exists() and not (tmp_path / "p").exists()


def test_learn_by_default_needs_no_renderer_and_names_the_old_defaults(visual, tmp_path, capsys):
    """``learn VIDEO`` with neither --loss nor --renderer: the default losses (each
    frame's visual hull and the silhouettes) on a lattice first frame, no renderer warmed
    up. A folder made with the paper's choices (random fill, photometric loss), as every
    folder before these defaults was, is refused by the new defaults with the flags that
    resume it, and resumes with them."""
    from liphys.stages.configs import DEFAULT_LOSS

    head = ["learn", str(visual / "video"), "--simulator", str(visual / "sim.pt"),
            "--preset", "tiny", "--quiet"]  # fmt: skip
    out = tmp_path / "default"
    assert main([*head, "--out", str(out)]) == 0
    info = json.loads((out / "fluid.json").read_text())
    req = info["request"]
    assert req["stage_b"]["loss"] == req["stage_c"]["loss"] == DEFAULT_LOSS
    assert req["sampling"] == "lattice" and req["renderer"] is None
    assert not (out / "renderer").exists()
    est = json.loads((out / "initial" / "estimate.json").read_text())["estimate"]
    assert est["sampling"] == "lattice"
    assert info["stage_b"]["loss_after"] < info["stage_b"]["loss_before"]
    old = tmp_path / "old"
    assert _learn(visual, old, "--stop-after", "initial") == 0  # random fill, photometric
    saved = json.loads((old / "request.json").read_text())
    assert "sampling" not in saved and saved["stage_b"]["loss"] == ""  # as before --loss
    capsys.readouterr()
    renderer = ["--renderer", str(visual / "renderer")]
    assert main([*head, *renderer, "--out", str(old), "--stop-after", "initial"]) == 2
    assert "resumes with --sampling random --loss photometric" in capsys.readouterr().err
    again = ["--sampling", "random", "--loss", "photometric", "--stop-after", "initial"]
    assert main([*head, *renderer, "--out", str(old), *again]) == 0
    # a folder from before the viscosity headroom (2026-12-24) is refused by its default
    mid = tmp_path / "before_headroom"
    assert main([*head, "--out", str(mid), "--stop-after", "initial"]) == 0
    saved = json.loads((mid / "request.json").read_text())
    assert saved["stage_b"].pop("viscosity_headroom") == 3.0
    (mid / "request.json").write_text(json.dumps(saved))
    capsys.readouterr()
    assert main([*head, "--out", str(mid), "--stop-after", "initial"]) == 2
    err = capsys.readouterr().err
    assert "resumes with --b-viscosity-headroom 1)" in err and "--sampling" not in err
    one = ["--b-viscosity-headroom", "1", "--stop-after", "initial"]
    assert main([*head, "--out", str(mid), *one]) == 0


def test_learn_with_the_silhouette_loss(visual, learned, tmp_path, capsys):
    """``learn --loss``: Sys-ID fits through the masks alone, ours through both losses;
    the logs and fluid.json name the loss they fit."""
    write_adapted(tmp_path / "sysid.pt", _sim("sysid"), "untrained", {})
    reuse = ["--reuse", str(learned)]
    sysid = tmp_path / "sysid"
    argv = ["--method", "sysid", "--simulator", str(tmp_path / "sysid.pt"), "--loss", "silhouette"]
    head = ["learn", str(visual / "video"), "--renderer", str(visual / "renderer")]
    assert main([*head, "--out", str(sysid), "--preset", "tiny", "--quiet", *argv, *reuse]) == 0
    info = json.loads((sysid / "fluid.json").read_text())
    m = info["sysid"]
    assert m["silhouette_before"] > 0 and "photometric_before" not in m
    assert info["properties"]["viscosity"] != pytest.approx(0.02**0.5, rel=1e-4)
    assert "silhouette" in capsys.readouterr().out
    ours = tmp_path / "ours"
    assert _learn(visual, ours, "--loss", "photometric=1,silhouette=2", *reuse) == 0
    b = json.loads((ours / "fluid.json").read_text())["stage_b"]
    assert b["loss_after"] != b["loss_before"]
    assert (ours / "stage_b" / "log.csv").read_text().splitlines()[0].startswith("step,loss")
    # the stages' sizes from the command line, over the preset's
    few = tmp_path / "few"
    assert _learn(visual, few, "--b-iterations", "2", "--c-iterations", "1", "--b-lr", "0.5",
                  "--gradients", "batched", *reuse) == 0  # fmt: skip
    req = json.loads((few / "fluid.json").read_text())["request"]
    assert (req["stage_b"]["iterations"], req["stage_b"]["lr"]) == (2, 0.5)
    assert (req["stage_c"]["iterations"], req["stage_b"]["gradients"]) == (1, "batched")
    assert len((few / "stage_b" / "log.csv").read_text().splitlines()) == 3
    # a particle file is fit particle by particle: --loss is refused there
    assert main(["learn", str(visual / "cuboid.h5"), "--simulator", str(tmp_path / "sysid.pt"),
                 "--out", str(tmp_path / "p"), "--loss", "silhouette"]) == 2  # fmt: skip


def test_stage_b_fits_the_first_frames_velocity(visual, learned, tmp_path):
    """``--fit-velocity``: the fixture's Cuboid falls 4 cm a frame from its first frame on
    (2 m/s down, not from rest); fitting the body's velocity through the masks moves it
    down from rest, and Stage C starts from it."""
    from liphys.stages.renderer import read_particles
    from liphys.stages.stage_b import StageB, StageBConfig

    video = VideoFolder(visual / "video")
    x0 = read_particles(visual / "cuboid.h5")[0]
    cfg = StageBConfig(iterations=8, lr=0.3, loss="silhouette", fit_velocity=True)
    b = StageB(_sim(), None, video, x0, cfg, run=tmp_path / "b")
    m = b.fit()
    assert m["body_velocity"][1] < -0.3 and m["silhouette_after"] < m["silhouette_before"]
    again = StageB(_sim(), None, video, x0, cfg, run=tmp_path / "b")  # resumes: the same
    assert again.fit()["body_velocity"] == m["body_velocity"]
    out = tmp_path / "fluid"
    flags = ["--fit-velocity", "--loss", "silhouette", "--reuse", str(learned)]
    assert _learn(visual, out, *flags) == 0
    info = json.loads((out / "fluid.json").read_text())
    assert info["stage_b"]["body_velocity"][1] < 0 and info["request"]["stage_b"]["fit_velocity"]


def _rgb_copy(src, dst, background, noise=0.0):
    """The video's images flattened onto ``background`` as RGB (no alpha), with noise."""
    import shutil

    import imageio.v3 as iio

    from liphys.data.video import over_background

    shutil.copytree(src, dst)
    rng = np.random.default_rng(0)
    for png in (dst / "images").glob("*.png"):
        rgba = iio.imread(png).astype(np.float32) / 255.0
        rgb = over_background(rgba, np.asarray(background, np.float32))
        rgb = np.clip(rgb + noise * rng.standard_normal(rgb.shape), 0, 1)
        iio.imwrite(png, (rgb * 255 + 0.5).astype(np.uint8))
    return dst


def test_a_video_without_alpha_is_keyed_on_its_background_or_refused(visual, tmp_path):
    """Masks from a video with no alpha: keyed on its plain background (a bare folder's
    colour found from its image borders); images with neither alpha nor a plain
    background are refused by name before any work."""
    from liphys.errors import DatasetError

    video = VideoFolder(visual / "video")
    alpha = video.masks(1)
    assert alpha.shape == video.images(1).shape[:3]
    green = [0.1, 0.7, 0.2]
    keyed_dir = _rgb_copy(visual / "video", tmp_path / "rgb", green)
    scene = json.loads((keyed_dir / "scene.json").read_text())
    (keyed_dir / "scene.json").write_text(json.dumps({**scene, "background": green}))
    keyed = VideoFolder(keyed_dir).masks(1)
    fluid = alpha > 0.5
    assert keyed[fluid].mean() > 0.8 and keyed[alpha < 0.01].mean() < 0.05
    noisy = _rgb_copy(visual / "video", tmp_path / "noisy", green, noise=0.2)
    with pytest.raises(DatasetError, match="no alpha"):
        VideoFolder(noisy).masks(1)
    # a bare RGB folder: learn finds the background from the borders and keys on it
    (keyed_dir / "scene.json").unlink()
    argv = ["learn", str(keyed_dir), "--simulator", str(visual / "sim.pt"), "--renderer",
            str(visual / "renderer"), "--preset", "tiny", "--quiet", "--container", "box",
            "--loss", "silhouette", "--stop-after", "initial"]  # fmt: skip
    assert main([*argv, "--out", str(tmp_path / "f")]) == 0
    derived = json.loads((tmp_path / "f" / "video" / "scene.json").read_text())
    assert derived["background"] == pytest.approx(green, abs=0.01)


def test_reuse_takes_the_first_frame_of_another_video_that_starts_alike(visual, learned, tmp_path):
    """--reuse across videos: allowed where the other video's first frame is the same
    (cameras and pixels: another fluid from the same start), refused by name otherwise."""
    import shutil

    import imageio.v3 as iio

    same = tmp_path / "same"
    shutil.copytree(visual / "video", same)
    argv = ["learn", str(same), "--simulator", str(visual / "sim.pt"), "--renderer",
            str(visual / "renderer"), "--preset", "tiny", "--quiet"]  # fmt: skip
    argv += ["--reuse", str(learned)]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    other = tmp_path / "other"
    shutil.copytree(visual / "video", other)
    png = sorted((other / "images").glob("f000_*.png"))[0]
    im = iio.imread(png)
    im[0, 0] = 255 - im[0, 0]
    iio.imwrite(png, im)
    argv[1] = str(other)
    assert main([*argv, "--out", str(tmp_path / "b")]) == 2
    assert _written(tmp_path / "b") == []


def test_sysid_by_search_through_the_masks(visual, learned, tmp_path):
    """``--sysid-fit search`` (the default): ν from a bracketing search on the observation
    loss, the loss at the fit no worse than at the range's middle, resumable (metrics kept)."""
    write_adapted(tmp_path / "sysid.pt", _sim("sysid"), "untrained", {})
    out = tmp_path / "s"
    argv = ["learn", str(visual / "video"), "--renderer", str(visual / "renderer"), "--method",
            "sysid", "--loss", "silhouette", "--simulator", str(tmp_path / "sysid.pt"),
            "--preset", "tiny", "--quiet", "--reuse", str(learned)]  # fmt: skip
    assert main([*argv, "--out", str(out)]) == 0
    argv += ["--sysid-fit", "search"]  # the same run, named
    info = json.loads((out / "fluid.json").read_text())
    m = info["sysid"]
    assert m["fit"] == "search" and m["silhouette_after"] <= m["silhouette_before"] + 1e-12
    assert 0.01 <= info["properties"]["viscosity"] <= 0.4
    assert info["request"]["sysid_fit"] == "search"
    assert main([*argv, "--out", str(out)]) == 0  # the same command again: done, kept
    with pytest.raises(SystemExit):  # argparse refuses a fit it does not know
        main([*argv[:-1], "bogus", "--out", str(tmp_path / "b")])
    # PAC-NeRF through the same masks: the MPM at the Sys-ID model's sizes, its ν searched
    from liphys.stages.stage_a import load_simulator

    pac = [*argv[:5], "pacnerf", *argv[6:-2]]
    assert main([*pac, "--out", str(tmp_path / "p")]) == 0
    info = json.loads((tmp_path / "p" / "fluid.json").read_text())
    assert (
        info["request"]["method"] == "pacnerf" and 0.005 <= info["properties"]["viscosity"] <= 0.8
    )
    assert info["pacnerf"]["silhouette_after"] <= info["pacnerf"]["silhouette_before"] + 1e-12
    mpm = load_simulator(tmp_path / "p")[0]
    assert mpm.config.kind == "mpm"
    c = mpm.config.mpm_sound_speed * (1000.0 / info["properties"]["density"]) ** 0.5
    assert info["properties"]["bulk_modulus"] == pytest.approx(1000.0 * c * c)  # κ at ρ 1000


def test_a_run_from_before_a_new_stage_setting_still_resumes(tmp_path):
    """A fluid folder whose request predates a Stage B/C setting is the same run when the
    command asks for that setting's default, and another run when it asks for more."""
    from dataclasses import asdict

    from liphys.stages.learn import _claim
    from liphys.stages.stage_b import StageBConfig
    from liphys.stages.stage_c import StageCConfig

    request = {"video": "v", "stage_b": asdict(StageBConfig()), "stage_c": asdict(StageCConfig())}
    old = json.loads(json.dumps(request))
    del old["stage_b"]["latent_search"]
    tmp_path.joinpath("request.json").write_text(json.dumps(old))
    _claim(tmp_path, request)  # resumes
    asked = json.loads(json.dumps(request))
    asked["stage_b"]["latent_search"] = True
    with pytest.raises(ConfigError, match="latent_search"):
        _claim(tmp_path, asked)


# -- two fluids in one video (Section 5.3, issue 27) --------------------------------------
def _two_cuboid_file(path, n_frames=3, radius=0.08):
    """Two small Cuboids one above the other, falling straight down; body 0 the upper."""
    from liphys.scenes.bodies import Cuboid

    x = Cuboid(size=(0.6, 0.5, 0.6)).sample(radius)
    bodies = [(x + [0.0, 1.6, 0.0], 0.065, 2000.0), (x + [0.0, 0.6, 0.0], 0.2, 500.0)]
    return _falling_file(path, bodies, n_frames, radius, name="two", split="twofluid")


def test_split_bodies_numbers_pieces_from_the_top_and_joins_strays():
    from liphys.stages.initial_state import split_bodies

    g = np.stack(np.meshgrid(*[np.arange(4) * 0.1] * 3), -1).reshape(-1, 3)
    x = np.concatenate([g, g + [0.0, 1.0, 0.0], [[0.15, 1.6, 0.15]]])  # a stray above the top
    lab = split_bodies(x, 2, 0.05)
    assert lab[:64].tolist() == [1] * 64 and lab[64:].tolist() == [0] * 65
    assert split_bodies(x, 1, 0.05).tolist() == [0] * len(x)
    with pytest.raises(ConfigError, match="1 connected body .* not the 2 asked for"):
        split_bodies(g, 2, 0.05)
    with pytest.raises(ConfigError, match="1 connected body"):  # a stray is not a body
        split_bodies(np.concatenate([g, [[2.0, 2.0, 2.0]]]), 2, 0.05)
    with pytest.raises(ConfigError, match="more than 2 bodies"):  # nor is a third body joined
        split_bodies(np.concatenate([g, g + [0.0, 1.0, 0.0], g + [0.0, 2.0, 0.0]]), 2, 0.05)


def test_each_body_draws_its_latents_from_its_own_prior_learner(tmp_path):
    from liphys.data.dataset import ParticleSequences
    from liphys.models.cconv_net import SceneBatch
    from liphys.stages.stage_a import load_simulator

    item = ParticleSequences([_two_cuboid_file(tmp_path / "two.h5")])[0]
    n = len(item["body_index"])
    sim = _sim()
    batch = SceneBatch.from_samples([item], sim.config.radius)
    assert batch.body.tolist() == item["body_index"].tolist()
    with torch.no_grad():
        one = sim.begin(batch, item["pos"][:1], item["vel"][:1]).memory["next"][0].clone()
        sim.add_prior_learners(2)  # the paper's "same initialization": a copy of body 0's
        assert torch.equal(
            sim.begin(batch, item["pos"][:1], item["vel"][:1]).memory["next"][0], one
        )
        for p in sim.body_learners[0].prior.parameters():
            p.add_(0.1)
        two = sim.begin(batch, item["pos"][:1], item["vel"][:1]).memory["next"][0]
    upper = item["body_index"] == 0
    assert torch.equal(two[upper], one[upper])  # body 0 reads learner 0 alone
    assert (two[~upper] - one[~upper]).abs().max() > 1e-3  # body 1 its own learner
    # Saved and loaded with both learners; a third body has none and is refused by name.
    write_adapted(tmp_path / "two.pt", sim, "test", {})
    back, _ = load_simulator(tmp_path / "two.pt")
    assert back.config.prior_learners == 2
    for k, v in sim.state_dict().items():
        assert torch.equal(v, back.state_dict()[k]), k
    item["body_index"] = torch.where(torch.arange(n) < 3, 2, item["body_index"])
    with pytest.raises(ConfigError, match="3 fluid bodies, the model 2 prior"):
        back.rollout([item], 1, 2)
    with pytest.raises(ConfigError, match="body_index does not match"):
        back.rollout([{**item, "body_index": item["body_index"][:5]}], 1, 2)
    with pytest.raises(ConfigError, match="per-particle latents"):
        from dataclasses import replace

        replace(_sim("cconv").config, prior_learners=2)


def test_two_fluids_learned_from_one_video(visual, learned, tmp_path, cache_dir, capsys):
    """``learn --bodies 2``: the first frame split into its two bodies, one prior learner
    adapted to each, the fluid simulated in a two-body scene and measured on Section 5.3's
    sets; a video of one body is refused by name after its first frame, which is kept."""
    from liphys.generate import eval_set_specs, generate
    from liphys.presets import get_preset
    from liphys.stages.stage_a import load_simulator

    data = _two_cuboid_file(tmp_path / "two.h5")
    argv = ["generate", "video", "--data", str(data), "--out", str(tmp_path / "video")]
    assert main([*argv, "--workers", "1", "--preset", "tiny", "--quiet"]) == 0
    out = tmp_path / "fluid"
    two = ["learn", str(tmp_path / "video"), "--simulator", str(visual / "sim.pt"), "--bodies"]
    two += ["2", "--renderer", str(visual / "renderer"), "--preset", "tiny", "--quiet", "--out"]
    # The true first frame (Ours†): the tiny video's 16-pixel estimate breaks into pieces.
    assert main([*two, str(out), "--initial", str(data)]) == 0
    info = json.loads((out / "fluid.json").read_text())
    bodies = info["bodies"]["per_body"]
    assert [b["body"] for b in bodies] == [0, 1] and info["request"]["bodies"] == 2
    assert sum(b["particles"] for b in bodies) == info["n_particles"]
    assert min(b["particles"] for b in bodies) > 0.3 * info["n_particles"]
    adapted, _ = load_simulator(out)
    base = _sim()
    assert adapted.config.prior_learners == 2
    moved = {  # Stage C moved both learners and nothing else
        k for k, v in adapted.state_dict().items()
        if not torch.equal(v, base.state_dict()[k.removeprefix("body_learners.0.")])
    }  # fmt: skip
    assert all(k.startswith(("encoder.", "prior.", "body_learners.0.")) for k in moved), moved
    assert "prior.head.weight" in moved and "body_learners.0.prior.head.weight" in moved
    a, b = (adapted.state_dict()[f"{k}prior.head.weight"] for k in ("", "body_learners.0."))
    assert not torch.equal(a, b)  # each adapted to its own body
    sim_out = tmp_path / "s.h5"
    argv = ["simulate", str(out), "--scene", str(data), "--frames", "3", "--out", str(sim_out)]
    assert main([*argv, "--quiet"]) == 0
    # Section 5.3's table: the new bodies and the observed scene's future.
    ev, preset = tmp_path / "eval", get_preset("tiny")
    specs = {k: v for k, v in eval_set_specs(preset, 0, True).items() if "twofluid" in k}
    generate(ev, "eval-sets", "tiny", preset, specs, 0, 2, cache_dir=cache_dir, progress=False)
    argv = ["evaluate", "transfer", "--fluid", f"twofluid={out}", "--eval", str(ev)]
    argv += ["--baseline", str(visual / "cconv.pt"), "--samples", "1", "--out"]
    assert main([*argv, str(tmp_path / "t"), "--quiet"]) == 0
    rows = json.loads((tmp_path / "t" / "twofluid.json").read_text())
    assert {r["set"] for r in rows} == {"geometry"} and len({r["method"] for r in rows}) == 3
    assert all(np.isfinite(r["dbar_mm"]) for r in rows)
    assert (tmp_path / "t" / "twofluid_future.md").is_file()
    # One connected body asked to be two: refused, the first frame kept for the next try.
    one = tmp_path / "one"
    assert _learn(visual, one, "--bodies", "2", "--reuse", str(learned)) == 2
    with pytest.raises(ConfigError, match="connected bod.*not the 2 asked for"):
        from liphys.stages.learn import learn

        learn(visual / "video", visual / "sim.pt", visual / "renderer", tmp_path / "one2",
              preset="tiny", progress=False, bodies=2)  # fmt: skip
    assert (tmp_path / "one2" / "initial" / "initial.h5").is_file()
    assert _learn(visual, tmp_path / "s", "--bodies", "2", "--method", "sysid") == 2
    bad = json.loads((tmp_path / "video" / "scene.json").read_text())
    (tmp_path / "video" / "scene.json").write_text(json.dumps({**bad, "bodies": 2.0}))
    capsys.readouterr()
    assert main([*two, str(tmp_path / "f2")]) == 2 and "scene.json" in capsys.readouterr().err
    p = ["learn", str(data), "--simulator", str(visual / "sim.pt"), "--bodies", "2", "--out"]
    assert main([*p, str(tmp_path / "p"), "--quiet"]) == 2  # a particle file: its own bodies

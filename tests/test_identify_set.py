"""The identification benchmark from video (issue 25): its recipe and its command's
checks. (Its scenes are made by the same pipeline as every other set's.)"""

from dataclasses import asdict

import numpy as np
import pytest

from liphys.cli import main
from liphys.errors import ConfigError
from liphys.generate.recipes import (
    EVAL_PROPERTY_SETS,
    IDENTIFY_THROWN_VELOCITY,
    IDENTIFY_VISCOSITIES,
    identify_specs,
)
from liphys.presets import get_preset


def _starts(split):
    return [[(b.body, b.translation, b.rotation, b.scale, b.velocity) for b in s.bodies]
            for s in split]  # fmt: skip


def test_every_fluid_of_the_benchmark_starts_alike():
    specs = identify_specs(get_preset("small"), 0, per_set=3)
    tags = [f"nu{nu:g}" for nu in IDENTIFY_VISCOSITIES]
    for kind in ("cuboid", "thrown", "geometry", "boundary"):
        first = _starts(specs[f"{kind}_{tags[0]}"])
        for tag, nu in zip(tags, IDENTIFY_VISCOSITIES, strict=True):
            split = specs[f"{kind}_{tag}"]
            assert len(split) == (3 if kind in ("geometry", "boundary") else 1)
            assert _starts(split) == first  # only the fluid differs
            assert {b.viscosity for s in split for b in s.bodies} == {nu}
            assert all(s.tags["split"] == f"{kind}_{tag}" for s in split)
            assert len({s.name for s in split}) == len(split)
    thrown = specs["thrown_nu0.08"][0].bodies[0]
    assert thrown.velocity == list(IDENTIFY_THROWN_VELOCITY) and np.any(thrown.velocity)
    assert specs["cuboid_nu0.08"][0].bodies[0].velocity == [0.0, 0.0, 0.0]
    for density, nu in EVAL_PROPERTY_SETS:  # the paper's three fluids, as generate eval-sets
        (s,) = specs[f"cuboid_rho{density:g}_nu{nu:g}"]
        assert (s.bodies[0].density, s.bodies[0].viscosity) == (density, nu)
    again = identify_specs(get_preset("small"), 0, per_set=3)
    assert [asdict(s) for v in again.values() for s in v] == [
        asdict(s) for v in specs.values() for s in v
    ]
    with pytest.raises(ConfigError, match="per-set"):
        identify_specs(get_preset("small"), 0, per_set=0)


def test_generate_identify_names_an_unknown_video_before_any_work(tmp_path, capsys):
    out = tmp_path / "ident"
    argv = ["generate", "identify", "--preset", "tiny", "--out", str(out)]
    assert main([*argv, "--videos", "cuboid_nu0.5"]) == 2
    err = capsys.readouterr().err
    assert "cuboid_nu0.5" in err and "thrown_nu0.01" in err
    assert not (out / "particles").exists()


def _fluid(folder, video, method, model, nu_true, tiny_particles, properties=None):
    """A fluid folder as ``learn`` leaves it, learned from ``video`` (its true particles
    beside it at ``nu_true``)."""
    import json
    from dataclasses import replace

    from liphys.data import ParticleFile
    from liphys.data.h5 import write_scene_file
    from liphys.render.video import truth_path
    from liphys.stages.learn import write_adapted

    with ParticleFile(tiny_particles / "test.h5") as pf:
        rec = pf.read(pf.scenes[0])
    video.mkdir(parents=True)
    rec = replace(rec, viscosity=np.full_like(rec.viscosity, nu_true))
    write_scene_file(truth_path(video), "test", rec)
    folder.mkdir(parents=True)
    write_adapted(folder / "simulator.pt", model, "untrained", {})
    info = {"request": {"video": str(video), "method": method}}
    if properties is not None:
        info["properties"] = {"viscosity": properties, "density": 1000.0}
    (folder / "fluid.json").write_text(json.dumps(info))
    return folder


def test_evaluate_identify_reports_fits_ranks_and_the_transfer_table(tiny_particles, tmp_path):
    import json
    import shutil
    from dataclasses import replace

    import torch

    from liphys.models import build_simulator
    from test_stage_a import _config

    data = tmp_path / "ident"
    (data / "particles").mkdir(parents=True)
    for nu in (0.02, 0.2):
        for kind in ("geometry", "boundary"):
            shutil.copy(tiny_particles / "test.h5", data / "particles" / f"{kind}_nu{nu:g}.h5")
    fluids = []
    for nu_true, nu_fit in ((0.02, 0.025), (0.2, 0.15)):
        torch.manual_seed(0)
        cfg = replace(_config("sysid"), fixed_properties=(nu_fit, 1000.0))
        f = _fluid(tmp_path / f"sysid_{nu_true:g}", tmp_path / "videos" / f"c{nu_true:g}",
                      "sysid", build_simulator(cfg), nu_true, tiny_particles, nu_fit)  # fmt: skip
        fluids.append(f)
    torch.manual_seed(0)
    f = _fluid(tmp_path / "ours", tmp_path / "videos" / "o", "ours",
                  build_simulator(_config("probabilistic")), 0.2, tiny_particles)  # fmt: skip
    fluids.append(f)
    out = tmp_path / "out"
    argv = ["evaluate", "identify", *map(str, fluids), "--data", str(data), "--out", str(out)]
    assert main([*argv, "--quiet", "--scenes", "1"]) == 0
    rep = json.loads((out / "identify.json").read_text())
    assert rep["viscosities"] == [0.02, 0.2]
    s = rep["methods"]["sysid"]
    assert s["fluids"] == 2 and s["spearman"] == pytest.approx(1.0)
    assert s["mean_abs_dlog10"] == pytest.approx(
        (abs(np.log10(0.025 / 0.02)) + abs(np.log10(0.15 / 0.2))) / 2
    )
    assert s["within_1.3x"] == pytest.approx(0.5)
    assert rep["methods"]["ours"]["mean_abs_dlog10"] is None  # its transition reads no ν
    for r in rep["fluids"]:
        assert len(r["transfer"]["one_mm"]) == 2 and all(x > 0 for x in r["transfer"]["one_mm"])
    sysid_rows = [r["transfer"]["one_mm"] for r in rep["fluids"][:2]]
    assert sysid_rows[0] != sysid_rows[1]  # the fitted ν is what each fluid runs with
    assert (out / "identify.png").stat().st_size > 0
    assert "| sysid | 2 |" in (out / "identify.md").read_text()
    assert s["columns"] == 2 and 0 <= s["own_best_column_one"] <= 2
    assert "columns" not in rep["methods"]["ours"] or rep["methods"]["ours"]["columns"] == 1
    from liphys.eval.identify import _own_columns

    def row(own, one):
        return {"own_column": own, "transfer": {"one_mm": one, "dbar_mm": one[::-1]}}

    # columns at 0.02 and 0.2, plus one (0.05) that no fluid was learned at
    cols = _own_columns([row(0, [1.0, 5.0, 9.0]), row(2, [2.0, 6.0, 3.0])], [0.02, 0.05, 0.2])
    assert cols == {"columns": 2, "own_best_column_one": 2, "own_best_column_dbar": 0}
    fast = tmp_path / "fast"  # the fitted viscosities alone
    assert main([*argv[:-1], str(fast), "--quiet", "--no-transfer"]) == 0
    quick = json.loads((fast / "identify.json").read_text())
    assert quick["methods"]["sysid"]["spearman"] == s["spearman"]
    assert all(r["transfer"] is None for r in quick["fluids"])
    assert "Transfer" not in (fast / "identify.md").read_text()
    # a folder that is no fluid, and a benchmark folder without scenes, are named
    assert main(["evaluate", "identify", str(tmp_path), "--data", str(data), "--out",
                 str(tmp_path / "o2")]) == 2  # fmt: skip
    assert main(["evaluate", "identify", str(fluids[0]), "--data", str(tmp_path / "videos"),
                 "--out", str(tmp_path / "o3")]) == 2  # fmt: skip


def test_generate_learn_and_evaluate_identify_end_to_end(tmp_path, cache_dir):
    """The benchmark at tiny sizes: two fluids' videos, a renderer trained on one, each
    video learned by Sys-ID through its masks, then the report."""
    import json

    import torch

    from liphys.models import build_simulator
    from liphys.stages.learn import write_adapted
    from test_stage_a import _config

    data = tmp_path / "ident"
    gen = ["generate", "identify", "--preset", "tiny", "--out", str(data), "--per-set", "1",
           "--frames", "4", "--workers", "2", "--cache", str(cache_dir), "--quiet",
           "--videos", "cuboid_nu0.01", "cuboid_nu0.4"]  # fmt: skip
    assert main(gen) == 0
    videos = data / "videos"
    assert (videos / "cuboid_nu0.4.particles.h5").is_file()
    rend = ["train", "renderer", str(videos / "cuboid_nu0.01"), "--out", str(tmp_path / "r")]
    assert main([*rend, "--preset", "tiny", "--quiet"]) == 0
    torch.manual_seed(0)
    write_adapted(tmp_path / "sysid.pt", build_simulator(_config("sysid")), "untrained", {})
    fluids = []
    for nu in ("0.01", "0.4"):
        out = tmp_path / f"f{nu}"
        argv = ["learn", str(videos / f"cuboid_nu{nu}"), "--method", "sysid", "--loss",
                "silhouette", "--simulator", str(tmp_path / "sysid.pt"), "--renderer",
                str(tmp_path / "r"), "--preset", "tiny", "--quiet", "--out", str(out)]  # fmt: skip
        assert main(argv) == 0
        fluids.append(str(out))
    ev = ["evaluate", "identify", *fluids, "--data", str(data), "--out", str(tmp_path / "e")]
    assert main([*ev, "--quiet"]) == 0
    rep = json.loads((tmp_path / "e" / "identify.json").read_text())
    assert [r["true_viscosity"] for r in rep["fluids"]] == [0.01, 0.4]
    assert all(r["fitted_viscosity"] is not None for r in rep["fluids"])
    assert len(rep["fluids"][0]["transfer"]["one_mm"]) == 5  # every ν of the benchmark

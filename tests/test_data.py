"""The HDF5 format, the torch datasets and the generator's guarantees."""

import json

import h5py
import numpy as np
import pytest
import torch

from liphys.data import ParticleFile, ParticleSequences, ParticleWindows, collate_scenes
from liphys.errors import ConfigError, DatasetError
from liphys.generate import eval_set_specs, generate, particle_dataset_specs
from liphys.generate.pipeline import scene_record
from liphys.presets import get_preset
from liphys.scenes import make_container
from liphys.sph import SceneFailure, SolverRunner, SolverSettings

TINY = get_preset("tiny")


def _gen(out, cache_dir, seed=0, **over):
    preset = get_preset("tiny", **over)
    specs = particle_dataset_specs(preset, seed)
    return generate(
        out,
        "particles",
        "tiny",
        preset,
        specs,
        seed,
        workers=2,
        cache_dir=cache_dir,
        progress=False,
    )


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("ds") / "tiny"
    summary = _gen(out, cache_dir)
    return out, summary


def test_generator_writes_splits_and_manifest(tiny_dataset):
    out, summary = tiny_dataset
    assert summary.scenes_ok == TINY.n_train + TINY.n_test and summary.scenes_failed == 0
    man = json.loads((out / "dataset.json").read_text())
    assert man["status"] == "complete" and man["splits"]["train"]["scenes"] == TINY.n_train
    assert not (out / ".scenes").exists()
    with ParticleFile(out / "train.h5") as pf:
        assert len(pf.scenes) == TINY.n_train
        a = pf.attrs(pf.scenes[0])
        assert a["particle_radius"] == TINY.particle_radius and a["dt"] == pytest.approx(0.02)
        assert a["solver"]["version"] == "2.19.0"
        assert a["solver"]["settings"]["viscosity_method"] == 1
        assert a["spec"]["bodies"][0]["body"] in ("blob", "superellipsoid")
        g = pf.group(pf.scenes[0])
        assert g["positions"].attrs["units"] == "m" and g["velocities"].attrs["units"] == "m/s"


def test_two_fluid_share_of_the_particle_dataset():
    """--two-fluids F: that share of scenes holds two bodies with their own properties;
    the one-fluid scenes stay those of the paper's recipe."""
    preset = get_preset("small", n_train=40, n_test=10)
    one = particle_dataset_specs(preset, 3)
    assert particle_dataset_specs(preset, 3, two_fluids=0.0) == one
    half = particle_dataset_specs(preset, 3, two_fluids=0.5)
    for split in ("train", "test"):
        two = [s for s in half[split] if len(s.bodies) == 2]
        assert all(s.tags.get("two_fluids") for s in two)
        assert 0 < len(two) < len(half[split])
        for a, b in zip(half[split], one[split], strict=True):
            if len(a.bodies) == 1:
                assert a == b
    all_two = particle_dataset_specs(preset, 3, two_fluids=1.0)["train"]
    assert all(len(s.bodies) == 2 for s in all_two)
    props = np.array([[(b.viscosity, b.density) for b in s.bodies] for s in all_two])
    assert np.all(props[:, 0] != props[:, 1])  # each fluid draws its own
    lo, hi = preset.viscosity_range
    assert props[..., 0].min() >= lo and props[..., 0].max() <= hi
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match="between 0 and 1"):
            particle_dataset_specs(preset, 3, two_fluids=bad)


def test_round_trip_solver_to_dataset(tmp_path, cache_dir):
    """What the solver produced is exactly what the Dataset yields."""
    preset = get_preset("tiny")
    spec = particle_dataset_specs(preset, 7)["train"][0]
    runner = SolverRunner(
        SolverSettings(map_cells_per_metre=preset.map_cells_per_metre), cache_dir=cache_dir
    )
    runner.prepare([spec])
    res = runner.run(spec)
    rec = scene_record(res, runner.settings)
    from liphys.data import assemble_split, write_scene_file

    write_scene_file(tmp_path / "one.h5", "train", rec)
    assemble_split([tmp_path / "one.h5"], tmp_path / "train.h5", "train")
    ds = ParticleWindows(tmp_path / "train.h5", k=2, m=2)
    assert len(ds) == spec.n_frames - 3
    item = ds[5]
    np.testing.assert_array_equal(item["pos_in"].numpy(), res.positions[5:7])
    np.testing.assert_array_equal(item["pos_out"].numpy(), res.positions[7:9])
    np.testing.assert_array_equal(item["vel_in"].numpy(), res.velocities[5:7])
    np.testing.assert_array_equal(item["vel_out"].numpy(), res.velocities[7:9])
    assert item["pos_in"].dtype == torch.float32 and item["start"] == 5
    bp, bn = make_container("box").boundary_particles(preset.particle_radius)
    np.testing.assert_array_equal(item["box"].numpy(), bp.astype(np.float32))
    np.testing.assert_array_equal(item["box_normals"].numpy(), bn.astype(np.float32))
    assert torch.all(item["viscosity"] == np.float32(spec.bodies[0].viscosity))
    assert torch.all(item["density"] == np.float32(spec.bodies[0].density))
    assert item["dt"] == pytest.approx(0.02) and item["particle_radius"] == spec.particle_radius
    seq = ParticleSequences(tmp_path / "train.h5")[0]
    np.testing.assert_array_equal(seq["pos"].numpy(), res.positions)
    np.testing.assert_array_equal(seq["frame_times"].numpy(), res.frame_times)
    assert seq["attrs"]["spec"]["bodies"][0]["scale"] == spec.bodies[0].scale


def test_windows_cover_every_scene_and_batch(tiny_dataset):
    out, _ = tiny_dataset
    ds = ParticleWindows([out / "train.h5", out / "test.h5"], k=2, m=2)
    assert len(ds) == (TINY.n_train + TINY.n_test) * (TINY.n_frames - 3)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=4,
        collate_fn=collate_scenes,
        shuffle=True,
        generator=torch.Generator().manual_seed(0),
    )
    batch = next(iter(loader))
    assert len(batch) == 4 and all(b["pos_in"].shape[0] == 2 for b in batch)
    five = ParticleWindows(out / "train.h5", k=5, m=5)
    assert len(five) == TINY.n_train * (TINY.n_frames - 9)


def test_same_seed_same_file(tiny_dataset, tmp_path, cache_dir):
    out, _ = tiny_dataset
    _gen(tmp_path / "again", cache_dir)
    for split in ("train.h5", "test.h5", "dataset.json"):  # byte for byte
        assert (out / split).read_bytes() == (tmp_path / "again" / split).read_bytes()
    with ParticleFile(out / "train.h5") as a, ParticleFile(tmp_path / "again/train.h5") as b:
        assert a.scenes == b.scenes
        for s in a.scenes:
            np.testing.assert_array_equal(a.read(s).positions, b.read(s).positions)
            np.testing.assert_array_equal(a.read(s).velocities, b.read(s).velocities)


def test_interrupted_generation_resumes(tmp_path, cache_dir, monkeypatch, tiny_dataset):
    out = tmp_path / "resume"
    real = SolverRunner.run_many

    def two_then_die(self, specs):
        for i, r in enumerate(real(self, specs)):
            if i == 2:
                raise KeyboardInterrupt
            yield r

    monkeypatch.setattr(SolverRunner, "run_many", two_then_die)
    with pytest.raises(KeyboardInterrupt):
        _gen(out, cache_dir)
    done = list((out / ".scenes").rglob("*.h5"))
    assert len(done) == 2 and not (out / "train.h5").exists()
    (out / ".scenes" / "train" / "junk.h5.partial").write_bytes(b"half")  # a killed write
    monkeypatch.setattr(SolverRunner, "run_many", real)
    summary = _gen(out, cache_dir)
    assert summary.scenes_skipped == 2 and summary.scenes_ok == TINY.n_train + TINY.n_test - 2
    ref, _ = tiny_dataset
    with ParticleFile(out / "train.h5") as a, ParticleFile(ref / "train.h5") as b:
        for s in b.scenes:
            np.testing.assert_array_equal(a.read(s).positions, b.read(s).positions)
    again = _gen(out, cache_dir)  # complete: nothing left to do
    assert again.scenes_ok == 0 and again.scenes_skipped == TINY.n_train + TINY.n_test


def test_failed_scene_is_recorded_and_others_go_on(tmp_path, cache_dir, monkeypatch):
    real = SolverRunner.run

    def fail_one(self, spec, **kw):
        if spec.name == "train_0001":
            return SceneFailure(spec, "solver exploded (test)", "log tail", 0.0)
        return real(self, spec, **kw)

    monkeypatch.setattr(SolverRunner, "run", fail_one)
    summary = _gen(tmp_path / "f", cache_dir)
    assert summary.scenes_failed == 1 and summary.scenes_ok == TINY.n_train + TINY.n_test - 1
    with ParticleFile(tmp_path / "f" / "train.h5") as pf:
        assert pf.failed == ["train_0001"] and "train_0001" not in pf.scenes
        assert pf.failure("train_0001")["error"] == "solver exploded (test)"
        with pytest.raises(DatasetError, match="failed"):
            pf.group("train_0001")


def test_folder_with_another_dataset_is_refused(tiny_dataset, tmp_path, cache_dir):
    out, _ = tiny_dataset
    with pytest.raises(DatasetError, match="another dataset"):
        _gen(out, cache_dir, seed=1)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty"):
        _gen(junk, cache_dir)
    assert (junk / "notes.txt").read_text() == "mine"


def test_truncated_foreign_and_missing_files(tiny_dataset, tmp_path):
    out, _ = tiny_dataset
    data = (out / "train.h5").read_bytes()
    (tmp_path / "cut.h5").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated"):
        ParticleFile(tmp_path / "cut.h5")
    with h5py.File(tmp_path / "foreign.h5", "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(DatasetError, match="not a liphys particle dataset"):
        ParticleFile(tmp_path / "foreign.h5")
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(DatasetError, match="HDF5"):
        ParticleWindows(tmp_path / "text.h5")
    with pytest.raises(DatasetError, match="no such file"):
        ParticleSequences(tmp_path / "none.h5")


def test_recipes_follow_the_paper(tmp_path):
    p = get_preset("paper")
    specs = particle_dataset_specs(get_preset("paper", n_train=40, n_test=5), 0)
    assert specs == particle_dataset_specs(get_preset("paper", n_train=40, n_test=5), 0)
    bodies = [b for s in specs["train"] + specs["test"] for b in s.bodies]
    assert {b.body for b in bodies} <= {"blob", "superellipsoid"}  # never the Cuboid
    assert all(0.01 <= b.viscosity <= 0.4 and 500 <= b.density <= 2000 for b in bodies)
    assert all(
        0.8 <= b.scale <= 1.2 and b.velocity[1] == 0 and abs(b.velocity[0]) <= 2 for b in bodies
    )
    counts = [len(s.sample()[0]) for s in specs["train"][:20]]
    assert 150 < min(counts) and max(counts) < 25_000
    ev = eval_set_specs(get_preset("paper", eval_per_set=6), 0)
    assert len(ev) == 3 * 3 + 2
    for (rho, nu), tag in (((2000, 0.065), "rho2000_nu0.065"), ((500, 0.2), "rho500_nu0.2")):
        assert {s.bodies[0].body for s in ev[f"geometry_{tag}"]} <= {"bunny", "sphere", "dambreak"}
        assert all(
            s.container == "pillar" and s.bodies[0].body == "dambreak"
            for s in ev[f"boundary_{tag}"]
        )
        cub = ev[f"cuboid_{tag}"][0]
        assert cub.bodies[0].body == "cuboid" and cub.bodies[0].velocity == [0, 0, 0]
        assert len(cub.sample()[0]) == 6144 and cub.n_frames == p.eval_frames
        assert all(
            b.density == rho and b.viscosity == nu for s in ev[f"geometry_{tag}"] for b in s.bodies
        )
    two = ev["twofluid_observed"][0]
    assert [b.density for b in two.bodies] == [2000.0, 500.0]


def test_json_that_liphys_writes_is_strict(tmp_path):
    """Issue 28 (5): NaN and infinities become null, never a bare NaN a strict reader
    refuses."""
    import json
    import math

    from liphys.data.files import write_json_atomic

    write_json_atomic(tmp_path / "a.json", {"r2": math.nan, "x": [1.0, math.inf, -math.inf]})

    def refuse(name):
        raise AssertionError(f"not JSON: {name}")

    got = json.loads((tmp_path / "a.json").read_text(), parse_constant=refuse)
    assert got == {"r2": None, "x": [1.0, None, None]}

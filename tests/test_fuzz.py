"""Property-based fuzzing of every input a user hands liphys: a video's
``transforms.json`` and ``scene.json``, split files and checkpoints. Each damaged input
must load or get a named ``LiphysError``: never another exception, a hang (hypothesis'
deadline) or a file written anywhere."""

import json
import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from liphys.errors import LiphysError

FUZZ = settings(
    deadline=10_000,  # ms: a hang fails; a loaded 2-core machine is slow, not hung
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,  # the same cases on every run, so CI is reproducible
    database=None,
)


def fuzz(n: int) -> settings:
    """The fuzz settings with ``n`` cases."""
    return settings(FUZZ, max_examples=n)


ESCAPES = ["../outside.png", "/etc/hostname", "images/../../outside", "..", "", " ", "a\x00b"]
odd_values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.sampled_from([0, -1, 10**18, -(10**18)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0, 1e-300]),
    st.text(max_size=8),
    st.sampled_from(ESCAPES),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
    st.lists(st.lists(st.integers(-3, 3), max_size=4), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def _paths(doc, prefix=()):
    """Every path (tuple of keys and indices) into a JSON document."""
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):  # the first few items of long lists
            yield from _paths(v, (*prefix, i))


@st.composite
def json_mutation(draw, doc):
    """``doc`` with one node deleted or replaced, or its text truncated (as a str)."""
    doc = json.loads(json.dumps(doc))
    kind = draw(st.sampled_from(["replace", "replace", "delete", "truncate"]))
    if kind == "truncate":
        text = json.dumps(doc)
        return text[: draw(st.integers(0, len(text) - 1))]
    paths = list(_paths(doc))
    path = draw(st.sampled_from(paths[1:] if kind == "delete" else paths))
    value = draw(odd_values)
    if not path:
        return json.dumps(value)
    node = doc
    for k in path[:-1]:
        node = node[k]
    if kind == "delete":
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return json.dumps(doc, allow_nan=True)


def _attempt(outcomes: dict, load) -> None:
    """Run ``load``: a ``LiphysError`` counts as refused; any other exception fails."""
    try:
        load()
    except LiphysError:
        outcomes["refused"] += 1
    else:
        outcomes["loaded"] += 1


def _report(what: str, outcomes: dict) -> None:
    print(f"fuzz {what}: {outcomes}")  # shown with -s; the closing note's figures
    assert outcomes["refused"] > 50 and outcomes["loaded"] > 0, outcomes


def _tree(root: Path) -> set[str]:
    return {str(p) for p in root.rglob("*")}


# -- videos -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A small synthetic video folder (2 frames x 3 views, 16x16) that loads."""
    import imageio.v3 as iio

    from liphys.cameras import Intrinsics, hemisphere_rig
    from liphys.data.video import VideoFolder, write_video_metadata

    root = tmp_path_factory.mktemp("fuzzvideo")
    folder = root / "video"
    (folder / "images").mkdir(parents=True)
    intr = Intrinsics.from_fov(40.0, 16, 16)
    cams = hemisphere_rig(3, np.array([0.0, 0.5, 0.0]), 3.0, seed=0)
    img = np.zeros((16, 16, 4), np.uint8)
    img[5:11, 5:11] = 200
    views = []
    for t in range(2):
        for k, c2w in enumerate(cams):
            name = f"images/f{t:03d}_v{k:02d}.png"
            iio.imwrite(folder / name, img)
            views.append((name, c2w, float(t)))
    scene = {"particle_radius": 0.05, "bounds": [[-1, 0, -1], [1, 1, 1]], "fps": 50.0}
    write_video_metadata(folder, intr, views, scene)
    VideoFolder(folder)  # the unmutated folder loads
    (root / "outside.png").write_bytes((folder / "images" / "f000_v00.png").read_bytes())
    return folder


@pytest.mark.parametrize("name", ["transforms.json", "scene.json"])
def test_video_metadata_fuzzed_gets_named_errors(video, name, tmp_path):
    from liphys.data.video import VideoFolder

    folder = tmp_path / "video"
    shutil.copytree(video, folder)
    shutil.copy(video.parent / "outside.png", tmp_path / "outside.png")
    original = json.loads((folder / name).read_text())
    before = _tree(tmp_path)
    outcomes = {"loaded": 0, "refused": 0}

    @fuzz(250 if name == "transforms.json" else 150)
    @given(text=json_mutation(original))
    def check(text):
        (folder / name).write_text(text)

        def load():
            v = VideoFolder(folder)
            for views in v.frames:  # whatever loaded stays inside the folder
                assert all(x.path.resolve().is_relative_to(folder.resolve()) for x in views)
            v.images(0)

        _attempt(outcomes, load)
        assert _tree(tmp_path) == before  # reading wrote nothing anywhere

    check()
    _report(name, outcomes)


def test_video_paths_that_leave_the_folder_are_refused(video, tmp_path):
    from liphys.data.video import VideoFolder

    folder = tmp_path / "video"
    shutil.copytree(video, folder)
    shutil.copy(video.parent / "outside.png", tmp_path / "outside.png")
    tf = json.loads((folder / "transforms.json").read_text())
    for bad in ["../outside.png", "../outside", str(tmp_path / "outside.png"), "images/../../x"]:
        doc = json.loads(json.dumps(tf))
        doc["frames"][0]["file_path"] = bad
        (folder / "transforms.json").write_text(json.dumps(doc))
        with pytest.raises(LiphysError, match="leaves the video folder"):
            VideoFolder(folder)


def test_truncated_image_gets_a_named_error(video, tmp_path):
    from liphys.data.video import VideoFolder

    folder = tmp_path / "video"
    shutil.copytree(video, folder)
    img = folder / "images" / "f000_v01.png"
    img.write_bytes(img.read_bytes()[:40])
    with pytest.raises(LiphysError, match="not a readable image"):
        VideoFolder(folder).images(0)


# -- split files --------------------------------------------------------------------------
ARRAYS = [
    "positions",
    "velocities",
    "frame_times",
    "body_index",
    "viscosity",
    "density",
    "boundary/positions",
    "boundary/normals",
]


@st.composite
def h5_mutation(draw):
    kind = draw(
        st.sampled_from(["delete", "reshape", "attr", "nonfinite", "truncate", "flip", "root"])
    )
    return kind, draw(st.sampled_from(ARRAYS)), draw(odd_values), draw(st.integers(0, 2**31))


def _mutate_h5(path: Path, mutation) -> None:
    kind, name, value, n = mutation
    if kind in ("truncate", "flip"):
        data = bytearray(path.read_bytes())
        if kind == "truncate":
            data = data[: n % len(data)]
        else:
            for i in range(1 + n % 8):
                data[(n * (i + 7919)) % len(data)] ^= 0xFF
        path.write_bytes(bytes(data))
        return
    with h5py.File(path, "r+") as f:
        if kind == "root":
            f.attrs["format"] = str(value).replace("\x00", "")
            return
        g = f[next(k for k in f if k != "failed")]
        if kind == "delete":
            del g[name]
        elif kind == "reshape":
            shape = [(n >> (4 * i)) % 5 for i in range(1 + n % 3)]
            data = np.zeros(shape, np.float32) if n % 2 else np.array([b"text"] * 2)
            del g[name]
            g[name] = data
        elif kind == "attr":
            key = ["particle_radius", "dt", "n_frames", "spec"][n % 4]
            try:
                g.attrs[key] = value
            except (TypeError, ValueError):
                g.attrs[key] = str(value).replace("\x00", "")
        elif kind == "nonfinite":
            d = g[name]
            if d.dtype.kind == "f" and d.size:
                a = d[()]
                a.flat[n % a.size] = [np.nan, np.inf, -np.inf][n % 3]
                d[...] = a


def test_split_files_fuzzed_get_named_errors(tiny_particles, tmp_path):
    from liphys.data import ParticleFile, ParticleSequences, ParticleWindows

    src = tiny_particles / "test.h5"
    path = tmp_path / "test.h5"
    before = None
    outcomes = {"loaded": 0, "refused": 0}

    @fuzz(150)
    @given(mutation=h5_mutation())
    def check(mutation):
        nonlocal before
        shutil.copy(src, path)
        if before is None:
            before = _tree(tmp_path)
        _mutate_h5(path, mutation)

        def load():
            with ParticleFile(path) as pf:
                for s in pf.scenes:
                    pf.read(s)
            ParticleWindows(path, 2, 2)[0]
            ParticleSequences(path)[0]

        _attempt(outcomes, load)
        assert _tree(tmp_path) == before

    check()
    _report("split files", outcomes)


# -- checkpoints --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_particles):
    from liphys.stages import make_config, train_simulator

    run = tmp_path_factory.mktemp("fuzzck") / "run"
    cfg = make_config(tiny_particles, kind="probabilistic", preset="tiny", iterations=1)
    return train_simulator(run, cfg, progress=False)


odd_tensors = st.sampled_from(
    [
        torch.full((3,), float("nan")),
        torch.zeros(0),
        torch.zeros(2, 2, 2),
        torch.tensor([float("inf")]),
        torch.zeros(3, dtype=torch.int64),
    ]
)


@st.composite
def checkpoint_mutation(draw, ck):
    kind = draw(st.sampled_from(["config", "config", "weights", "top", "truncate", "flip"]))
    if kind in ("truncate", "flip"):
        return kind, draw(st.integers(0, 2**31))
    if kind == "config":
        key = draw(st.sampled_from(sorted(ck["model_config"])))
        return kind, key, draw(st.one_of(odd_values, st.just("delete")))
    if kind == "weights":
        key = draw(st.sampled_from(sorted(ck["model"])))
        return kind, key, draw(st.one_of(odd_tensors, st.just("delete"), odd_values))
    key = draw(st.sampled_from(sorted(ck)))
    return kind, key, draw(st.one_of(odd_values, st.just("delete")))


def test_checkpoints_fuzzed_get_named_errors(checkpoint, tmp_path):
    from liphys.stages import load_simulator

    ck = torch.load(checkpoint, weights_only=True)
    path = tmp_path / "step_0000001.pt"
    raw = checkpoint.read_bytes()
    outcomes = {"loaded": 0, "refused": 0}

    @fuzz(150)
    @given(mutation=checkpoint_mutation(ck))
    def check(mutation):
        kind = mutation[0]
        if kind in ("truncate", "flip"):
            n = mutation[1]
            data = bytearray(raw)
            if kind == "truncate":
                data = data[: n % len(data)]
            else:
                for i in range(1 + n % 8):
                    data[(n * (i + 104729)) % len(data)] ^= 0xFF
            path.write_bytes(bytes(data))
        else:
            _, key, value = mutation
            c = {**ck, "model_config": dict(ck["model_config"]), "model": dict(ck["model"])}
            target = {"config": c["model_config"], "weights": c["model"], "top": c}[kind]
            if isinstance(value, str) and value == "delete":
                del target[key]
            else:
                target[key] = value
            torch.save(c, path)
        before = _tree(tmp_path)
        _attempt(outcomes, lambda: load_simulator(path))
        assert _tree(tmp_path) == before

    check()
    _report("checkpoints", outcomes)

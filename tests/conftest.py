import json
import os

import numpy as np
import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # make test runs one pytest worker per core: one thread each for torch and for the
    # processes the tests start (torch's default, a thread per core in every worker,
    # oversubscribes the cores and makes the suite several times slower).
    import torch

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


FILE_COST_S = {
    "test_learn.py": 125, "test_stage_a.py": 76, "test_response.py": 61,
    "test_kill_forked.py": 54, "test_robustness.py": 33, "test_visual.py": 32,
    "test_identify_set.py": 30, "test_mpm.py": 18, "test_ops_cconv.py": 17,
    "test_fuzz.py": 13, "test_cli.py": 11,
}  # fmt: skip
"""Each long test file's seconds (summed over its tests, one worker beside another job,
2026-12-20, `pytest --junitxml`; the order is what matters, not the figures)."""


def pytest_collection_modifyitems(items):
    """The longest files first: `make test` hands whole files to its two workers in
    collection order (`--dist loadfile --no-loadscope-reorder`), so the longest go out
    first and the short ones fill the gaps at the end (longest-first scheduling). Within
    a file the order is kept."""
    order = {}
    for i, item in enumerate(items):
        order.setdefault(item.path.name, i)
    items.sort(key=lambda it: (-FILE_COST_S.get(it.path.name, 0), order[it.path.name]))


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """One solver cache (volume maps) for the whole test run: under `make test`'s two
    workers, one folder beside both workers' temporary folders, so a map one builds the
    other reads (the runner builds each map under a file lock and writes atomically)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = tmp_path_factory.getbasetemp().parent / "liphys-cache"
        shared.mkdir(exist_ok=True)
        return shared
    return tmp_path_factory.mktemp("liphys-cache")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def tiny_particles(tmp_path_factory, cache_dir):
    """A tiny particle dataset (3 train, 1 test scenes of 25 frames), made once: under
    `make test`'s two workers, by the first to ask, in a folder beside both workers'
    temporary folders, while the other waits on a file lock (no test writes into it)."""
    import fcntl

    from liphys.generate import generate, particle_dataset_specs
    from liphys.presets import get_preset

    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = tmp_path_factory.getbasetemp().parent / "particles-shared"
    else:
        root = tmp_path_factory.mktemp("particles")
    root.mkdir(exist_ok=True)
    out = root / "tiny"
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        manifest = out / "dataset.json"
        if not manifest.is_file() or json.loads(manifest.read_text()).get("status") != "complete":
            preset = get_preset("tiny")
            specs = particle_dataset_specs(preset, 0)
            generate(out, "particles", "tiny", preset, specs, 0, 2, cache_dir=cache_dir,
                     progress=False)  # fmt: skip
    return out

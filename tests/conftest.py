import numpy as np
import pytest


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """One solver cache (volume maps) for the whole test session."""
    return tmp_path_factory.mktemp("liphys-cache")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def tiny_particles(tmp_path_factory, cache_dir):
    """A tiny particle dataset (3 train, 1 test scenes of 25 frames), made once."""
    from liphys.generate import generate, particle_dataset_specs
    from liphys.presets import get_preset

    out = tmp_path_factory.mktemp("particles") / "tiny"
    preset = get_preset("tiny")
    specs = particle_dataset_specs(preset, 0)
    generate(out, "particles", "tiny", preset, specs, 0, 2, cache_dir=cache_dir, progress=False)
    return out

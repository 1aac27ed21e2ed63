"""``build_simulator``: the model a config describes, of any kind (the learned ones of
``models.simulator`` and PAC-NeRF's MPM of ``models.mpm``, which builds on it)."""

from __future__ import annotations

from liphys.models.config import SimulatorConfig
from liphys.models.mpm import MPMSimulator
from liphys.models.simulator import Simulator, build_learned


def build_simulator(config: SimulatorConfig) -> Simulator:
    """The model a config describes, freshly initialised."""
    if config.kind == "mpm":
        return MPMSimulator(config)
    return build_learned(config)

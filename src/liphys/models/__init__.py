"""Networks: the Stage A particle simulators (and, later, the renderer)."""

from liphys.models.cconv_net import CConvNet, Neighbourhoods, SceneBatch
from liphys.models.simulator import (
    KINDS,
    CConvSimulator,
    ConstantVelocity,
    GlobalLatentSimulator,
    ProbabilisticSimulator,
    Simulator,
    SimulatorConfig,
    build_simulator,
    kl_diag_gaussians,
)

__all__ = [
    "KINDS",
    "CConvNet",
    "CConvSimulator",
    "ConstantVelocity",
    "GlobalLatentSimulator",
    "Neighbourhoods",
    "ProbabilisticSimulator",
    "SceneBatch",
    "Simulator",
    "SimulatorConfig",
    "build_simulator",
    "kl_diag_gaussians",
]

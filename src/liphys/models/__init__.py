"""Networks: the Stage A particle simulators (and, later, the renderer).

The names below load on first use (PEP 562), so that ``liphys.models.config``, which
the command line reads to build its flags, comes without torch."""

from liphys.lazy import lazy_names

_WHERE = {
    "CConvNet": "liphys.models.cconv_net",
    "Neighbourhoods": "liphys.models.cconv_net",
    "SceneBatch": "liphys.models.cconv_net",
    "KINDS": "liphys.models.config",
    "SimulatorConfig": "liphys.models.config",
    "CConvSimulator": "liphys.models.simulator",
    "ConstantVelocity": "liphys.models.simulator",
    "GlobalLatentSimulator": "liphys.models.simulator",
    "ProbabilisticSimulator": "liphys.models.simulator",
    "Simulator": "liphys.models.simulator",
    "build_simulator": "liphys.models.build",
    "kl_diag_gaussians": "liphys.models.simulator",
}

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_names(__name__, _WHERE, globals())

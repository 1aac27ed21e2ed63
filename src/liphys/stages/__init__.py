"""Training stages. Stage A trains the particle simulators (``stage_a``).

The names below load on first use (PEP 562), so that ``liphys.stages.configs``, which
the command line reads to build its flags, comes without torch."""

from liphys.lazy import lazy_names

_WHERE = {
    "StageATrainer": "liphys.stages.stage_a",
    "TrainConfig": "liphys.stages.stage_a",
    "TrainingError": "liphys.stages.stage_a",
    "load_simulator": "liphys.stages.stage_a",
    "make_config": "liphys.stages.stage_a",
    "resume": "liphys.stages.stage_a",
    "start_or_resume": "liphys.stages.stage_a",
    "train_simulator": "liphys.stages.stage_a",
    "latest_checkpoint": "liphys.store.checkpoint",
    "load_checkpoint": "liphys.store.checkpoint",
    "save_checkpoint": "liphys.store.checkpoint",
}

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_names(__name__, _WHERE, globals())

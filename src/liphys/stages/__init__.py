"""Training stages. Stage A trains the particle simulators (``stage_a``)."""

from liphys.stages.stage_a import (
    StageATrainer,
    TrainConfig,
    TrainingError,
    load_simulator,
    make_config,
    resume,
    start_or_resume,
    train_simulator,
)
from liphys.store.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint

__all__ = [
    "StageATrainer",
    "TrainConfig",
    "TrainingError",
    "latest_checkpoint",
    "load_checkpoint",
    "load_simulator",
    "make_config",
    "resume",
    "start_or_resume",
    "save_checkpoint",
    "train_simulator",
]

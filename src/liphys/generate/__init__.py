"""Dataset recipes and the generator that runs them (scenes -> sph -> data)."""

from liphys.generate.pipeline import GenerationSummary, generate
from liphys.generate.recipes import (
    EVAL_PROPERTY_SETS,
    RESPONSE_VISCOSITIES,
    TWO_FLUID_PROPERTIES,
    eval_set_specs,
    particle_dataset_specs,
    response_specs,
    response_split,
    shifted_split,
)
from liphys.generate.sensitivity import sensitivity_report

__all__ = [
    "EVAL_PROPERTY_SETS",
    "RESPONSE_VISCOSITIES",
    "TWO_FLUID_PROPERTIES",
    "GenerationSummary",
    "eval_set_specs",
    "generate",
    "particle_dataset_specs",
    "response_specs",
    "response_split",
    "sensitivity_report",
    "shifted_split",
]

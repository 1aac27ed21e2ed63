"""Metrics of the paper (Appendix D.1) and its particle-space table (Table 2)."""

from liphys.eval.metrics import mean_nearest_distance, nearest_distance, one_to_one_distance
from liphys.eval.particles import (
    METHOD_NAMES,
    EvalSettings,
    evaluate_method,
    evaluate_particles,
    evaluate_runs,
    table_markdown,
)

__all__ = [
    "METHOD_NAMES",
    "EvalSettings",
    "evaluate_method",
    "evaluate_particles",
    "evaluate_runs",
    "mean_nearest_distance",
    "nearest_distance",
    "one_to_one_distance",
    "table_markdown",
]

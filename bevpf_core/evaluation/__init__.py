"""Evaluation: trajectories and their files, ATE / heading error, error CDFs and plots.

`plots` is not imported here (it needs matplotlib when called); import
`bevpf_core.evaluation.plots` where figures are wanted.
"""

from bevpf_core.evaluation.metrics import AteResult, ate, cumulative_error_distribution, error_statistics
from bevpf_core.evaluation.trajectory import (
    DEFAULT_MAX_DT_S,
    Association,
    Trajectory,
    associate,
    detect_format,
    interpolate,
    read_csv,
    read_trajectory,
    read_tum,
    write_csv,
    write_tum,
)

__all__ = [
    "DEFAULT_MAX_DT_S",
    "AteResult",
    "Association",
    "Trajectory",
    "associate",
    "ate",
    "cumulative_error_distribution",
    "detect_format",
    "error_statistics",
    "interpolate",
    "read_csv",
    "read_trajectory",
    "read_tum",
    "write_csv",
    "write_tum",
]

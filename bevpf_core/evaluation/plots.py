"""PNG figures for evaluation reports: error CDFs and top-down trajectories.

matplotlib is imported inside each function and drawn through its Agg canvas on a private
`Figure` (no pyplot, no global backend switch), so importing this module costs nothing and the
functions are safe to call from worker threads.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from bevpf_core.evaluation.metrics import cumulative_error_distribution
from bevpf_core.evaluation.trajectory import Trajectory


def _new_figure(size_in: tuple[float, float], dpi: int):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def plot_error_cdf(
    errors: Mapping[str, np.ndarray],
    path: str | Path,
    *,
    xlabel: str = "position error [m]",
    max_error: float | None = None,
    title: str | None = None,
    size_in: tuple[float, float] = (6.0, 4.0),
    dpi: int = 120,
) -> Path:
    """Plot the cumulative distribution of one or more error sets and write it as a PNG.

    Args:
        errors: label -> (n,) errors (e.g. ``{"BEV-Patch-PF": result.position_errors_m}``).
        path: the PNG to write (its folder must exist).
        xlabel: the x-axis label, with the unit.
        max_error: right end of the x axis; defaults to the largest error.
        title: optional figure title.
        size_in: figure size in inches; dpi: pixels per inch.

    Returns:
        `path` as a Path.
    """
    if not errors:
        raise ValueError("plot_error_cdf needs at least one error set")
    arrays = {label: np.asarray(e, dtype=np.float64).ravel() for label, e in errors.items()}
    empty = [label for label, e in arrays.items() if e.size == 0]
    if empty:
        raise ValueError(f"plot_error_cdf: error set(s) {', '.join(map(repr, empty))} are empty")
    top = float(max_error) if max_error is not None else max(float(e.max()) for e in arrays.values())
    thresholds = np.linspace(0.0, top if top > 0.0 else 1.0, 512)
    fig = _new_figure(size_in, dpi)
    ax = fig.add_subplot()
    for label, e in arrays.items():
        ax.plot(thresholds, cumulative_error_distribution(e, thresholds), label=f"{label} (n = {e.size})")
    ax.set_xlim(0.0, thresholds[-1])
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of poses ≤ error")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(Path(path), format="png")
    return Path(path)


def plot_trajectories_xy(
    trajectories: Mapping[str, Trajectory],
    path: str | Path,
    *,
    origin_utm: tuple[float, float] | None = None,
    title: str | None = None,
    size_in: tuple[float, float] = (6.0, 6.0),
    dpi: int = 120,
) -> Path:
    """Draw trajectories top-down (east right, north up, equal scale) and write a PNG.

    Convention:
        Axes are metres relative to `origin_utm` (default: the first trajectory's first position)
        so the tick labels stay readable; the origin is printed in the axis labels. A dot marks
        each trajectory's start.

    Args:
        trajectories: label -> trajectory (e.g. ``{"ground truth": gt, "estimate": est}``).
        path: the PNG to write (its folder must exist).
        origin_utm: (easting, northing) in metres subtracted from every position.
        title: optional figure title.
        size_in: figure size in inches; dpi: pixels per inch.

    Returns:
        `path` as a Path.
    """
    if not trajectories:
        raise ValueError("plot_trajectories_xy needs at least one trajectory")
    empty = [label for label, traj in trajectories.items() if len(traj) == 0]
    if empty:
        raise ValueError(f"plot_trajectories_xy: trajectory(ies) {', '.join(map(repr, empty))} are empty")
    origin = np.asarray(origin_utm if origin_utm is not None else next(iter(trajectories.values())).xy[0],
                        dtype=np.float64)
    fig = _new_figure(size_in, dpi)
    ax = fig.add_subplot()
    for label, traj in trajectories.items():
        local = traj.xy - origin  # float64 subtraction first: plotting absolute UTM loses the ticks
        (line,) = ax.plot(local[:, 0], local[:, 1], label=label, linewidth=1.2)
        ax.plot(local[0, 0], local[0, 1], "o", color=line.get_color(), markersize=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"easting − {origin[0]:.1f} [m]")
    ax.set_ylabel(f"northing − {origin[1]:.1f} [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(Path(path), format="png")
    return Path(path)

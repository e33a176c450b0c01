"""The files of an evaluation (`evaluate.EvalResult`): tables in Markdown and CSV, a JSON summary, figures.

`write_report(result)` writes into the evaluation folder:

* ``results.csv`` — one row per (route, method, seed) run with every metric (`RunRecord.metrics`);
* ``table_routes.md`` / ``.csv`` — per route and method, mean ± std over the seeds (the Markdown opens
  with an ATE matrix of methods × routes, as the paper's Table I);
* ``table_splits.md`` / ``.csv`` — per split and method, with the ratios to dead reckoning and
  retrieval; the Markdown ends with the targets, each PASS / MISS with its margin;
* ``summary.json`` — the spec, the resolved config, every aggregate and target, timings;
* ``cdf.png`` — the cumulative distribution of the position error per method, one panel per split
  (as the paper's Fig. 5);
* ``trajectories_<split>.png`` — every route of a split on the orthophoto: ground truth, BEV-Patch-PF,
  retrieval and dead reckoning at the first seed (as the paper's Fig. 4).

matplotlib is imported inside the plotting functions and drawn on private Agg figures (no pyplot).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bevpf_core.evaluation.metrics import cumulative_error_distribution
from bevpf_core.evaluation.trajectory import Trajectory, read_csv
from bevpf_core.localization.eval_statistics import (
    ROUTE_METRICS,
    SPLIT_METRICS,
    MeanStd,
    RouteStats,
    RunRecord,
    SplitStats,
    TargetCheck,
)
from bevpf_core.localization.evaluate import EvalResult

__all__ = [
    "METHOD_LABELS",
    "format_mean_std",
    "format_routes_markdown",
    "format_splits_markdown",
    "format_targets_markdown",
    "plot_error_cdfs",
    "plot_split_trajectories",
    "results_rows",
    "route_rows",
    "split_rows",
    "write_report",
]

METHOD_LABELS = {
    "bevpf": "BEV-Patch-PF",
    "retrieval": "retrieval PF",
    "dead_reckoning": "dead reckoning",
    "gps": "GPS",
}
METHOD_STYLES: dict[str, dict[str, Any]] = {
    "bevpf": dict(color="#ff3b30", linewidth=1.6),
    "retrieval": dict(color="#ffcc00", linewidth=1.3),
    "dead_reckoning": dict(color="#0a84ff", linewidth=1.3),
    "gps": dict(color="#34c759", linewidth=0.9),
}
GROUND_TRUTH_STYLE = dict(color="white", linestyle="--", linewidth=1.3, zorder=5)
"""Dashed on top of the methods, so that an estimate that follows it closely does not hide it."""
TRAJECTORY_METHODS = ("bevpf", "retrieval", "dead_reckoning")
_SHORT_LABELS = {"bevpf": "PF", "retrieval": "retrieval", "dead_reckoning": "DR", "gps": "GPS"}
"""Drawn on the trajectory figures (GPS is left out: its scatter hides the rest)."""
_METRIC_HEADERS = {
    "ate_rmse_m": "ATE RMSE [m]",
    "ate_median_m": "median [m]",
    "ate_max_m": "max [m]",
    "heading_rmse_deg": "heading RMSE [°]",
    "pooled_rmse_m": "pooled RMSE [m]",
    "worst_max_m": "worst max [m]",
}


# ---------------------------------------------------------------------------------------------- rows


def results_rows(records: Sequence[RunRecord]) -> list[dict[str, Any]]:
    """One row per run: route, split, method, seed, frames, poses, every metric, timings, the run folder."""
    rows = []
    for r in records:
        rows.append({
            "route": r.route,
            "split": r.split,
            "method": r.method,
            "seed": r.seed,
            "frames": r.frames,
            "poses": r.ate.n,
            **r.metrics(),
            "ms_per_frame": r.ms_per_frame,
            "wall_s": r.wall_s,
            "run_dir": str(r.run_dir),
        })
    return rows


def _mean_std_columns(metrics: Mapping[str, MeanStd], names: Sequence[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for name in names:
        out[f"{name}_mean"] = metrics[name].mean
        out[f"{name}_std"] = metrics[name].std
    return out


def route_rows(stats: Sequence[RouteStats]) -> list[dict[str, Any]]:
    """One row per (route, method): seeds, poses and `<metric>_mean`, `<metric>_std` of `ROUTE_METRICS`."""
    return [
        {"route": s.route, "split": s.split, "method": s.method, "seeds": len(s.seeds), "poses": s.poses,
         **_mean_std_columns(s.metrics, ROUTE_METRICS)}
        for s in stats
    ]


def split_rows(stats: Sequence[SplitStats]) -> list[dict[str, Any]]:
    """One row per (split, method): routes, seeds, poses, `SPLIT_METRICS` mean / std, the worst route, ratios."""
    return [
        {"split": s.split, "method": s.method, "routes": len(s.routes), "seeds": len(s.seeds), "poses": s.poses,
         **_mean_std_columns(s.metrics, SPLIT_METRICS), "worst_route": s.worst_route,
         "ratio_vs_dead_reckoning": _none_to_nan(s.ratio_vs_dead_reckoning),
         "ratio_vs_retrieval": _none_to_nan(s.ratio_vs_retrieval)}
        for s in stats
    ]


def _none_to_nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    with path.open("w", newline="", encoding="utf-8") as f:
        if rows:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return path


# ------------------------------------------------------------------------------------------ Markdown


def format_mean_std(value: MeanStd, digits: int = 2) -> str:
    """``"1.23 ± 0.04"``; the mean alone when the std is undefined (one seed)."""
    if math.isnan(value.std):
        return f"{value.mean:.{digits}f}"
    return f"{value.mean:.{digits}f} ± {value.std:.{digits}f}"


def _ratio(value: float | None, is_reference: bool = False) -> str:
    """``"12.3×"``, ``"0.42×"``; "—" without a reference or for the reference itself."""
    if value is None or is_reference:
        return "—"
    return f"{value:.1f}×" if value >= 10 else f"{value:.2f}×"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], right: Sequence[int] = ()) -> list[str]:
    """A Markdown table; the columns at the indices `right` are right-aligned (numbers)."""
    align = ["---:" if i in right else "---" for i in range(len(header))]
    return [
        "| " + " | ".join(header) + " |",
        "| " + " | ".join(align) + " |",
        *("| " + " | ".join(row) + " |" for row in rows),
    ]


def _sorted_routes(stats: Sequence[RouteStats], methods: Sequence[str], splits: Sequence[str]) -> list[RouteStats]:
    return sorted(stats, key=lambda s: (list(splits).index(s.split), s.route, methods.index(s.method)))


def _header_lines(result: EvalResult, title: str, command: str | None) -> list[str]:
    spec = result.spec
    seeds = f"{spec.seeds} seed(s) for the particle filters; dead reckoning and GPS are deterministic (run once)"
    if (spec.start, spec.stop) == (0, None):
        frames = "all frames"
    else:
        frames = f"frames [{spec.start}:{'' if spec.stop is None else spec.stop}]"
    world = f"Dataset **{result.dataset.name}** (`{spec.manifest_path}`), {len(result.routes)} route(s)"
    lines = [f"# {title}", "", f"{world}, {frames}; {seeds}."]
    if spec.model_path is not None:
        sha = f", SHA-256 {result.model_sha256[:12]}…" if result.model_sha256 else ""
        lines.append(f"Model `{spec.model_path}`{sha}; filter τ_s = {result.config.filter.tau_s:g}, "
                     f"N = {result.config.filter.num_particles}; device {spec.device}.")
    if spec.method_overrides:
        own = "; ".join(f"{METHOD_LABELS.get(method, method)}: " + ", ".join(f"`{item}`" for item in items)
                        for method, items in spec.method_overrides.items())
        lines.append(f"Per-method settings (over the config above, for that method's runs only): {own}.")
    if command:
        lines.append(f"Command: `{command}`")
    lines.append("")
    return lines


def format_routes_markdown(result: EvalResult, command: str | None = None) -> str:
    """``table_routes.md``: the ATE matrix (methods × routes, as Table I), then every metric per route and method."""
    methods = list(result.spec.methods)
    stats = _sorted_routes(result.route_stats, methods, result.dataset.splits())
    routes = list(dict.fromkeys(s.route for s in stats))
    split_of = {s.route: s.split for s in stats}
    cell = {(s.route, s.method): s for s in stats}
    lines = _header_lines(result, "Per-route results", command)
    lines += ["## ATE RMSE [m] per route (mean ± std over seeds; the best of each route in bold)", ""]
    best = {r: min((m for m in methods if (r, m) in cell), key=lambda m: cell[(r, m)].metrics["ate_rmse_m"].mean)
            for r in routes}

    def entry(route: str, method: str) -> str:
        if (route, method) not in cell:
            return "—"
        text = format_mean_std(cell[(route, method)].metrics["ate_rmse_m"])
        return f"**{text}**" if best[route] == method else text

    matrix = [[METHOD_LABELS[m], *(entry(r, m) for r in routes)] for m in methods]
    lines += _table(["method", *(f"{r} ({split_of[r]})" for r in routes)], matrix, right=range(1, len(routes) + 1))
    lines += ["", "## All metrics per route and method (mean ± std over seeds)", ""]
    rows = [[s.route, s.split, METHOD_LABELS[s.method], str(len(s.seeds)), str(s.poses),
             *(format_mean_std(s.metrics[m]) for m in ROUTE_METRICS)] for s in stats]
    header = ["route", "split", "method", "seeds", "poses", *(_METRIC_HEADERS[m] for m in ROUTE_METRICS)]
    lines += _table(header, rows, right=range(3, len(header)))
    return "\n".join(lines) + "\n"


def format_targets_markdown(checks: Sequence[TargetCheck]) -> list[str]:
    """The targets as Markdown lines: a table of verdict, requirement, value, margin and detail."""
    rows = []
    for c in checks:
        if c.value is None or c.margin is None:
            value = margin = "—"
        elif c.unit == "×":
            value, margin = _ratio(c.value), f"{c.margin:+.2f}×"
        else:
            value, margin = f"{c.value:.2f} m", f"{c.margin:+.2f} m"
        rows.append([f"**{c.verdict}**", c.name, c.requirement, value, margin, c.detail])
    passed = sum(c.passed is True for c in checks)
    missed = sum(c.passed is False for c in checks)
    lines = ["## Targets", "", f"{passed} PASS, {missed} MISS, {len(checks) - passed - missed} not evaluated. "
             "Margin: how far inside (+) or outside (−) the bound the value is.", ""]
    return lines + _table(["verdict", "target", "requirement", "value", "margin", "detail"], rows, right=(3, 4))


def format_splits_markdown(result: EvalResult, command: str | None = None) -> str:
    """``table_splits.md``: per split and method, the ratios to dead reckoning and retrieval, the targets."""
    methods = list(result.spec.methods)
    stats = sorted(result.split_stats, key=lambda s: (result.dataset.splits().index(s.split), methods.index(s.method)))
    lines = _header_lines(result, "Per-split results", command)
    lines += [
        "## Per split (mean ± std over seeds)",
        "",
        "ATE RMSE, median, max and heading RMSE: the mean over the split's routes of each route's value; "
        "pooled RMSE: over every pose of the split; worst max: the largest error of any route. "
        "DR ÷ method, retrieval ÷ method: the dead-reckoning (retrieval) ATE over the method's (> 1: the "
        "method is that many times more accurate).",
        "",
    ]
    metric_names = ("ate_rmse_m", "pooled_rmse_m", "ate_median_m", "ate_max_m", "worst_max_m", "heading_rmse_deg")
    rows = [[s.split, METHOD_LABELS[s.method], str(len(s.routes)), str(len(s.seeds)),
             *(format_mean_std(s.metrics[m]) for m in metric_names),
             _ratio(s.ratio_vs_dead_reckoning, s.method == "dead_reckoning"),
             _ratio(s.ratio_vs_retrieval, s.method == "retrieval")] for s in stats]
    header = ["split", "method", "routes", "seeds", *(_METRIC_HEADERS[m] for m in metric_names),
              "DR ÷ method", "retrieval ÷ method"]
    lines += _table(header, rows, right=range(2, len(header)))
    lines += ["", *format_targets_markdown(result.targets)]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------- figures


def _new_figure(size_in: tuple[float, float], dpi: int):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def plot_error_cdfs(
    errors: Mapping[str, Mapping[str, np.ndarray]],
    path: str | Path,
    *,
    min_error_m: float = 0.05,
    dpi: int = 120,
) -> Path:
    """The cumulative distribution of the position error, one panel per split, one line per method.

    Convention:
        Logarithmic error axis from `min_error_m` to the largest error (errors below it count at its
        left edge), so metre-level and decametre-level methods share one panel.

    Args:
        errors: split → method → (n,) position errors in metres (every pose of every route and seed).
        path: the PNG to write (its folder must exist).
        min_error_m: left end of the error axis, metres.
        dpi: pixels per inch.

    Returns:
        `path` as a Path.
    """
    panels = {split: {m: np.asarray(e, dtype=np.float64) for m, e in by_method.items() if len(e)}
              for split, by_method in errors.items()}
    panels = {split: by_method for split, by_method in panels.items() if by_method}
    if not panels:
        raise ValueError("plot_error_cdfs: no errors to plot")
    top = max(float(e.max()) for by_method in panels.values() for e in by_method.values())
    thresholds = np.geomspace(min_error_m, max(top, 2 * min_error_m), 400)
    fig = _new_figure((4.2 * len(panels), 3.8), dpi)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (split, by_method) in zip(axes, panels.items()):
        for method, e in by_method.items():
            style = dict(METHOD_STYLES.get(method, {}))
            if method == "retrieval":
                style["color"] = "#c9a200"  # the map's yellow is too light on white
            ax.plot(thresholds, cumulative_error_distribution(e, thresholds),
                    label=f"{METHOD_LABELS.get(method, method)}", **style)
        ax.set_xscale("log")
        ax.set_xlim(thresholds[0], thresholds[-1])
        ax.set_ylim(0.0, 1.0)
        ax.set_xlabel("position error [m]")
        ax.set_title(split)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("fraction of poses ≤ error")
    axes[-1].legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(Path(path), format="png")
    return Path(path)


def _draw_on_map(ax, geomap, layers: Mapping[str, tuple[Trajectory, dict[str, Any]]], margin_m: float,
                 max_image_px: int) -> None:
    """Draw trajectories (label → (trajectory, line style)) over the orthophoto window they cover.

    Axes are metres from the window's south-west corner (printed in the x label), as in
    `bevpf_core.localization.plots.plot_run_on_map`.
    """
    xy = np.concatenate([t.xy for t, _ in layers.values() if len(t)], axis=0)
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    (c0, r1), (c1, r0) = geomap.utm_to_pixel(lo), geomap.utm_to_pixel(hi)
    height, width = geomap.shape
    c0, c1 = int(np.clip(np.floor(c0), 0, width)), int(np.clip(np.ceil(c1), 0, width))
    r0, r1 = int(np.clip(np.floor(r0), 0, height)), int(np.clip(np.ceil(r1), 0, height))
    if c1 > c0 and r1 > r0:
        image, _, (c0, r0, c1, r1) = geomap.read_fitting(c0, r0, c1, r1, max_image_px)
        west, north = geomap.pixel_to_utm(np.array([c0, r0], dtype=np.float64))
        east, south = geomap.pixel_to_utm(np.array([c1, r1], dtype=np.float64))
        ax.imshow(image, origin="upper", interpolation="bilinear",
                  extent=(west - lo[0], east - lo[0], south - lo[1], north - lo[1]))
    for label, (traj, style) in layers.items():
        if len(traj) == 0:
            continue
        local = traj.xy - lo  # float64 subtraction first: absolute UTM would lose the ticks
        (line,) = ax.plot(local[:, 0], local[:, 1], label=label, **style)
        ax.plot(local[0, 0], local[0, 1], "o", color=line.get_color(), markersize=4)
    ax.set_xlim(0.0, hi[0] - lo[0])
    ax.set_ylim(0.0, hi[1] - lo[1])
    ax.set_aspect("equal")
    ax.set_xlabel(f"easting − {lo[0]:.0f} [m]", fontsize=8)
    ax.set_ylabel(f"northing − {lo[1]:.0f} [m]", fontsize=8)
    ax.tick_params(labelsize=7)


def plot_split_trajectories(
    geomap,
    routes: Mapping[str, Mapping[str, Trajectory]],
    path: str | Path,
    *,
    title: str | None = None,
    captions: Mapping[str, str] | None = None,
    margin_m: float = 20.0,
    max_image_px: int = 900,
    panel_in: float = 4.5,
    dpi: int = 120,
) -> Path:
    """Every route of a split on the orthophoto, one panel per route (north up, equal scale).

    Args:
        geomap: the orthophoto (`GeoMap`).
        routes: route name → layer → trajectory; the layer "ground truth" is drawn dashed white, the
            others are method names (`METHOD_LABELS`) in their colours.
        path: the PNG to write (its folder must exist).
        title: the figure's title.
        captions: route name → a panel title (default: the route name).
        margin_m: map shown around each route's trajectories, metres.
        max_image_px: each panel's map is downsampled to at most this many pixels per side.
        panel_in: panel size in inches; dpi: pixels per inch.

    Returns:
        `path` as a Path.
    """
    if not routes:
        raise ValueError("plot_split_trajectories needs at least one route")
    ncols = min(len(routes), 3)
    nrows = math.ceil(len(routes) / ncols)
    # Each row as tall as its tallest route window (north extent / east extent), within reason.
    spans = [np.ptp(np.concatenate([t.xy for t in layers.values() if len(t)]), axis=0) + 2 * margin_m
             for layers in routes.values()]
    aspects = [float(np.clip(span[1] / span[0], 0.5, 1.6)) for span in spans]
    rows_in = [panel_in * max(aspects[r * ncols:(r + 1) * ncols]) + 0.6 for r in range(nrows)]  # map + caption
    legend_in, title_in = 0.5, (0.4 if title else 0.0)
    height_in = sum(rows_in) + legend_in + title_in
    fig = _new_figure((panel_in * ncols, height_in), dpi)
    axes = fig.subplots(nrows, ncols, squeeze=False, gridspec_kw={"height_ratios": rows_in}).ravel()
    for ax, (route, layers) in zip(axes, routes.items()):
        styled = {}
        for name, traj in layers.items():
            if name == "ground truth":
                styled[name] = (traj, GROUND_TRUTH_STYLE)
            else:
                styled[METHOD_LABELS.get(name, name)] = (traj, METHOD_STYLES.get(name, {}))
        _draw_on_map(ax, geomap, styled, margin_m, max_image_px)
        ax.set_title((captions or {}).get(route, route), fontsize=9)
    for ax in axes[len(routes):]:
        ax.set_axis_off()
    handles, labels = axes[0].get_legend_handles_labels()
    # A dark legend box: the ground truth is drawn white.
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 2 * ncols), fontsize=8,
               facecolor="#5a5a5a", edgecolor="none", labelcolor="white", framealpha=1.0)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0.0, legend_in / height_in, 1.0, 1.0))
    fig.savefig(Path(path), format="png")
    return Path(path)


# ---------------------------------------------------------------------------------------------- write


def _json_ready(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    return value


def _summary(result: EvalResult, command: str | None) -> dict[str, Any]:
    def mean_std(metrics: Mapping[str, MeanStd]) -> dict[str, Any]:
        return {k: {"mean": v.mean, "std": v.std, "n": v.n} for k, v in metrics.items()}

    return _json_ready({
        "dataset": result.dataset.name,
        "spec": result.spec.to_dict(),
        "command": command,
        "model_sha256": result.model_sha256,
        "config": result.config.model_dump(mode="json"),
        "runs": result.run_count,
        "wall_s": result.wall_s,
        "run_wall_s_total": sum(r.wall_s for r in result.records),
        "load_average": list(os.getloadavg()),
        "routes": [
            {"route": s.route, "split": s.split, "method": s.method, "seeds": list(s.seeds), "poses": s.poses,
             "metrics": mean_std(s.metrics)}
            for s in result.route_stats
        ],
        "splits": [
            {"split": s.split, "method": s.method, "routes": list(s.routes), "seeds": list(s.seeds),
             "poses": s.poses, "metrics": mean_std(s.metrics), "worst_route": s.worst_route,
             "ratio_vs_dead_reckoning": s.ratio_vs_dead_reckoning, "ratio_vs_retrieval": s.ratio_vs_retrieval}
            for s in result.split_stats
        ],
        "targets": [
            {"name": c.name, "requirement": c.requirement, "verdict": c.verdict, "value": c.value,
             "threshold": c.threshold, "unit": c.unit, "margin": c.margin, "detail": c.detail}
            for c in result.targets
        ],
    })


def write_report(result: EvalResult, *, command: str | None = None, plots: bool = True) -> dict[str, Path]:
    """Write the evaluation's tables, summary and figures into `result.out_dir` (see the module docstring).

    Args:
        result: the evaluation.
        command: the command line that made it, quoted in the Markdown and the summary.
        plots: draw ``cdf.png`` and the ``trajectories_<split>.png`` figures.

    Returns:
        Name → path of every file written (``"results.csv"``, ``"trajectories_unseen_test.png"``, …).
    """
    out = Path(result.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    methods = list(result.spec.methods)
    written = {
        "results.csv": _write_csv(out / "results.csv", results_rows(result.records)),
        "table_routes.csv": _write_csv(out / "table_routes.csv",
                                       route_rows(_sorted_routes(result.route_stats, methods, result.dataset.splits()))),
        "table_splits.csv": _write_csv(out / "table_splits.csv", split_rows(sorted(
            result.split_stats, key=lambda s: (result.dataset.splits().index(s.split), methods.index(s.method))))),
    }
    for name, text in (("table_routes.md", format_routes_markdown(result, command)),
                       ("table_splits.md", format_splits_markdown(result, command))):
        (out / name).write_text(text, encoding="utf-8")
        written[name] = out / name
    (out / "summary.json").write_text(json.dumps(_summary(result, command), indent=2, allow_nan=False))
    written["summary.json"] = out / "summary.json"
    if plots:
        written.update(_write_figures(result, out))
    return written


def _write_figures(result: EvalResult, out: Path) -> dict[str, Path]:
    from bevpf_core.geo.geomap import GeoMap

    written: dict[str, Path] = {}
    splits = [s for s in result.dataset.splits() if any(r.split == s for r in result.records)]
    errors = {split: {m: np.concatenate([r.ate.position_errors_m for r in result.records
                                         if r.split == split and r.method == m] or [np.empty(0)])
                      for m in result.spec.methods}
              for split in splits}
    written["cdf.png"] = plot_error_cdfs(errors, out / "cdf.png")

    map_keys = list(dict.fromkeys(r.map for r in result.routes))
    first_seed = {(r.route, r.method): r for r in sorted(result.records, key=lambda r: -r.seed)}
    for split, key in ((s, k) for s in splits for k in map_keys):
        in_split = [r for r in result.routes if r.split == split and r.map == key]
        if not in_split:
            continue
        geomap = GeoMap.open(result.dataset.map_path(key))
        routes: dict[str, dict[str, Trajectory]] = {}
        captions = {}
        for route in in_split:
            layers: dict[str, Trajectory] = {}
            ates = []
            for method in TRAJECTORY_METHODS:
                record = first_seed.get((route.name, method))
                if record is None:
                    continue
                layers[method] = read_csv(record.run_dir / "trajectory.csv")
                ates.append(f"{_SHORT_LABELS[method]} {record.ate.rmse_m:.1f}")
            gt = result.ground_truth[route.name]
            if layers:  # the ground truth over the frames the methods ran on (--frames)
                t0 = min(float(t.t_s[0]) for t in layers.values())
                t1 = max(float(t.t_s[-1]) for t in layers.values())
                keep = (gt.t_s >= t0) & (gt.t_s <= t1)
                gt = Trajectory(gt.t_s[keep], gt.xy[keep], gt.theta[keep]) if keep.sum() >= 2 else gt
            routes[route.name] = {"ground truth": gt, **layers}
            captions[route.name] = route.name + (f"\nATE [m]: {', '.join(ates)}" if ates else "")
        name = f"trajectories_{split}.png" if len(map_keys) == 1 else f"trajectories_{split}_{key}.png"
        on_map = "" if len(map_keys) == 1 else f" on map {key}"
        written[name] = plot_split_trajectories(
            geomap, routes, out / name, captions=captions,
            title=f"{result.dataset.name}: {split} routes{on_map} (seed 0)",
        )
    return written

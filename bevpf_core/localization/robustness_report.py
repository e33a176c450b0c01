"""The robustness experiments' files: JSON, a Markdown table and a plot per experiment.

`write_global_init_report` and `write_kidnap_report` (`bevpf_core.localization.robustness`'s reports)
write ``global_init.json/.md/.png`` and ``kidnap.json/.md/.png``: the spec, the configs, every trial
and the summary per split; the table the CLI prints; the position error against the frame.
`write_json` writes the JSON of these and of the search-time benchmark (`search_bench`), NumPy values
and paths included. Figures import matplotlib inside the function that draws.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from bevpf_core.localization.robustness import GlobalInitReport, KidnapReport

__all__ = ["write_global_init_report", "write_json", "write_kidnap_report"]


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _pct(value: float) -> str:
    return f"{100 * value:.0f} %"


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write `data` to `path` as indented JSON (NumPy arrays and scalars, paths as strings; NaN kept).
    Returns the path."""

    def default(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, (np.floating, np.integer)):
            return obj.item()
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")

    path.write_text(json.dumps(data, indent=2, default=default, allow_nan=True) + "\n")
    return path


def write_global_init_report(report: GlobalInitReport, out_dir: Path | str, *, command: str = "",
                             plot: bool = True) -> dict[str, Path]:
    """Write ``global_init.json`` (spec, configs, trials, summary), ``global_init.md`` (the table) and
    ``global_init.png`` (error vs frame after the search, per K). Returns the paths by file name."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = report.spec
    data = {
        "command": command,
        "spec": asdict(spec),
        "search": report.search.model_dump(mode="json"),
        "map_encode_s": report.map_encode_s,
        "threads": report.threads,
        "summary": report.summary,
        "trials": [asdict(t) for t in report.trials],
    }
    written = {"global_init.json": write_json(out / "global_init.json", data)}
    if spec.region_radius_m is None:
        where = (f"the whole map; map features encoded in {report.map_encode_s:.1f} s")
    else:
        tiles = sum(t.tiles_encoded for t in report.trials)
        where = (f"a {spec.region_radius_m:g} m disc: the 3σ disc of a GPS-like fix drawn around the truth with "
                 f"σ = {spec.region_radius_m / 3:.0f} m per start (not centred on the truth: it held the truth in "
                 f"{sum(t.truth_in_region for t in report.trials)} of {len(report.trials)} trials); {tiles} map tiles "
                 f"encoded ({report.map_encode_s:.1f} s) as the searches needed them, kept for later trials (search s "
                 "includes them)")
    lines = [
        f"# Global initialisation (no start pose): localised = error < {spec.success_m:g} m",
        "",
        f"{len(report.trials)} trials; searched: {where}; "
        f"{report.search.yaw_bins} heading bins, search stride {report.search.search_stride}, "
        f"top {report.search.top_k} modes; torch threads {report.threads}.",
        "",
        "At frame K the filter's estimate is the weighted mean of a cloud still spread over the modes; the "
        "search's best mode is the estimate to read there. 'Settle' counts the frames after frame K until "
        "the mean stays within the radius.",
        "",
        f"| split | K frames | trials | search: best mode < {spec.success_m:g} m | truth among the modes "
        f"| filter mean < {spec.success_m:g} m at frame K | at frame {spec.horizon_frames} | settle (frames, median) "
        f"| median error at frame {spec.horizon_frames} (m) | search s (median) | km² searched (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report.summary:
        lines.append(
            f"| {r['split']} | {r['frames']} | {r['trials']} | {_pct(r['top_mode_within'])} | {_pct(r['any_mode_within'])} "
            f"| {_pct(r['within_after_k'])} | {_pct(r['within_horizon'])} | {_fmt(r['median_settle_frames'], 0)} "
            f"| {_fmt(r['median_error_horizon_m'])} | {_fmt(r['median_search_s'], 1)} "
            f"| {_fmt(r['median_searched_km2'], 2)} |"
        )
    if command:
        lines += ["", f"Command: `{command}`"]
    md = out / "global_init.md"
    md.write_text("\n".join(lines) + "\n")
    written["global_init.md"] = md
    if plot and report.trials:
        written["global_init.png"] = _plot_global_init(report, out / "global_init.png")
    return written


def write_kidnap_report(report: KidnapReport, out_dir: Path | str, *, command: str = "",
                        plot: bool = True) -> dict[str, Path]:
    """Write ``kidnap.json`` (spec, configs, trials, summary), ``kidnap.md`` (the table) and
    ``kidnap.png`` (error vs frame around the kidnap, recovery on and off). Returns the paths by name."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = report.spec
    data = {
        "command": command,
        "spec": asdict(spec),
        "recovery": report.recovery.model_dump(mode="json"),
        "search": report.search.model_dump(mode="json"),
        "map_encode_s": report.map_encode_s,
        "threads": report.threads,
        "summary": report.summary,
        "trials": [asdict(t) for t in report.trials],
    }
    written = {"kidnap.json": write_json(out / "kidnap.json", data)}
    lines = [
        f"# Kidnap: the particles jump {spec.jump_m:g} m after {spec.track_frames} tracked frames; "
        f"recovered = error < {spec.success_m:g} m for {spec.hold_frames} frames within {spec.recover_within} frames",
        "",
        f"{len(report.trials)} trials; recovery action '{report.recovery.action}'"
        + (f" within {report.recovery.search_radius_m:g} m" if report.recovery.search_radius_m else "")
        + f", {report.recovery.reinject_frac:.0%} of the particles re-injected; torch threads {report.threads}.",
        "",
        "| split | recovery | trials | recovered | frames to recover (median) | log s | wall s "
        "| lost detected | detection delay (frames) | false alarms | search s (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report.summary:
        lines.append(
            f"| {r['split']} | {r['recovery']} | {r['trials']} | {_pct(r['recovered'])} "
            f"| {_fmt(r['median_recover_frames'], 0)} "
            f"| {_fmt(r['median_recover_log_s'], 1)} | {_fmt(r['median_recover_wall_s'], 1)} | {_pct(r['detected'])} "
            f"| {_fmt(r['median_detect_frames'], 0)} | {r['false_alarms']} | {_fmt(r['median_search_s'], 1)} |"
        )
    if command:
        lines += ["", f"Command: `{command}`"]
    md = out / "kidnap.md"
    md.write_text("\n".join(lines) + "\n")
    written["kidnap.md"] = md
    if plot and report.trials:
        written["kidnap.png"] = _plot_kidnap(report, out / "kidnap.png")
    return written


def _plot_global_init(report: GlobalInitReport, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = report.spec
    fig, ax = plt.subplots(figsize=(8, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, k in enumerate(spec.frame_counts):
        colour = colours[j % len(colours)]
        for n, t in enumerate(t for t in report.trials if t.frames == k):
            x = np.arange(t.ref_frame - t.start, t.ref_frame - t.start + len(t.errors_m))
            ax.plot(x, np.maximum(t.errors_m, 1e-2), color=colour, lw=0.8, alpha=0.6, label=f"K = {k}" if n == 0 else None)
    ax.axhline(spec.success_m, color="k", ls="--", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("frames since the first frame of the search")
    ax.set_ylabel("position error (m)")
    ax.set_title(f"Global initialisation: error after the search from K frames ({len(report.trials)} trials)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _plot_kidnap(report: KidnapReport, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = report.spec
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for on, colour in ((True, "tab:blue"), (False, "tab:red")):
        group = [t for t in report.trials if t.recovery == on]
        for n, t in enumerate(group):
            x = np.arange(len(t.errors_m)) - (t.kidnap_frame - t.first_frame)
            label = (f"recovery on ({sum(g.recovered for g in group)}/{len(group)} recovered)" if on
                     else f"recovery off ({sum(g.recovered for g in group)}/{len(group)})") if n == 0 else None
            ax.plot(x, np.maximum(t.errors_m, 1e-2), color=colour, lw=0.8, alpha=0.6, label=label)
            for e in t.events:
                if e["action"] != "none" and e["frame_index"] >= t.kidnap_frame:
                    ax.plot(e["frame_index"] - t.kidnap_frame, t.errors_m[e["frame_index"] - t.first_frame], "v",
                            color=colour, ms=4)
    ax.axhline(spec.success_m, color="k", ls="--", lw=0.8)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("frames since the kidnap (▼ recovery)")
    ax.set_ylabel("position error (m)")
    ax.set_title(f"Kidnap: {spec.jump_m:g} m jump of the particles")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path

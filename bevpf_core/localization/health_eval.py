"""How far the localisation health (`health.update_health`) can be trusted: does it say *lost* when the
filter is lost, and how often does it cry wolf?

`run_health_eval` runs three things on a dataset's routes, all through the runner's `RunStepper` (the
same trials as `robustness`):

* **tracking** — every route from its ground truth at frame 0 to its end, the filter alone: the frames
  within `lost_m` of the truth are the tracked log; an entry into "lost" there is a **false alarm**
  (reported per hour of tracked log);
* **kidnap** — `robustness.run_kidnap`'s trials with recovery off (detection only, the cloud stays where
  it was put): *lost* must be shown within `detect_within` frames of every kidnap;
* **global-init** — `robustness.run_global_init`'s trials: the cloud starts spread over the modes.

Over all frames of the three whose error exceeds `lost_m`, the report gives the share shown *lost*
(and *uncertain*, *tracking*); over all tracked frames of all three, the false alarms per hour.

Convention: errors in metres against the recording's ground truth (UTM, no alignment); hours of log
from the frames' stamps.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bevpf_core.config.localization import GlobalInitConfig, RecoveryConfig
from bevpf_core.config.schema import BevpfConfig
from bevpf_core.localization.health import HEALTH_STATES, HealthJudge
from bevpf_core.localization.robustness import (
    GlobalInitSpec,
    KidnapSpec,
    RobustnessWorld,
    run_global_init,
    run_kidnap,
)

__all__ = ["HealthEvalReport", "HealthEvalSpec", "TrackingRun", "run_health_eval", "summarize_health",
           "write_health_report"]


@dataclass(frozen=True)
class HealthEvalSpec:
    """What `run_health_eval` runs and how it judges.

    Attributes:
        kidnap: the kidnap trials (the detection-only arm is used).
        global_init: the global-initialisation trials.
        lost_m: an error above this is "lost" for the evaluation (and at most this is "tracked").
        detect_within: frames after a kidnap by which "lost" must be shown.
        seed: the filter's seed of the tracking runs.
    """

    kidnap: KidnapSpec = field(default_factory=KidnapSpec)
    global_init: GlobalInitSpec = field(default_factory=lambda: GlobalInitSpec(frame_counts=(1,)))
    lost_m: float = 5.0
    detect_within: int = 5
    seed: int = 0


@dataclass(frozen=True)
class TrackingRun:
    """One route tracked from its ground truth: the error, health and stamp of every frame."""

    route: str
    split: str
    errors_m: list[float]
    health: list[str]
    times_s: list[float]


@dataclass(frozen=True)
class HealthEvalReport:
    """The runs and trials behind the health figures (JSON-ready with `asdict`)."""

    spec: dict[str, Any]
    tracking: list[TrackingRun]
    kidnap: list[dict[str, Any]]
    global_init: list[dict[str, Any]]


def run_tracking(world: RobustnessWorld, config: BevpfConfig, seed: int, *, progress: bool = False) -> list[TrackingRun]:
    """Every selected route from its ground truth at its first frame to its last (its frame range in the dataset),
    with the health judged per frame."""
    from tqdm import tqdm

    runs = []
    for route in tqdm(world.routes, desc="tracking", unit="route", disable=not progress):
        log, first, stop = world.open_log(route)
        try:
            stepper = world.stepper(route, log, config, seed, recovery=False)
            judge = HealthJudge(config.health, config.recovery)
            errors = []
            result = stepper.start(first, np.asarray(log[first].gt_pose_utm, dtype=np.float64))
            while True:
                errors.append(_error(result))
                judge(result)
                if stepper.index >= stop - 1:
                    break
                result = stepper.step()
        finally:
            if hasattr(log, "close"):
                log.close()
        runs.append(TrackingRun(route.name, route.split, errors, judge.states, judge.times_s))
    return runs


def _error(result: Any) -> float:
    if result is None or result.gt_pose_utm is None:
        return math.nan
    return float(np.hypot(*(result.pose_utm[:2] - result.gt_pose_utm[:2])))


def run_health_eval(world: RobustnessWorld, spec: HealthEvalSpec, config: BevpfConfig, recovery: RecoveryConfig,
                    search: GlobalInitConfig, *, progress: bool = False) -> HealthEvalReport:
    """The tracking runs, the kidnap trials (detection only) and the global-init trials, with health."""
    tracking = run_tracking(world, config, spec.seed, progress=progress)
    kidnap = run_kidnap(world, spec.kidnap, config, recovery, search, progress=progress)
    trials = [asdict(t) for t in kidnap.trials if not t.recovery]
    global_init = run_global_init(world, spec.global_init, config, search, progress=progress)
    return HealthEvalReport(
        spec={"lost_m": spec.lost_m, "detect_within": spec.detect_within, "seed": spec.seed,
              "kidnap": asdict(spec.kidnap), "global_init": asdict(spec.global_init),
              "health": config.health.model_dump(mode="json"), "recovery": recovery.model_dump(mode="json")},
        tracking=tracking, kidnap=trials, global_init=[asdict(t) for t in global_init.trials],
    )


def _false_alarms(errors: Sequence[float], health: Sequence[str], times: Sequence[float], lost_m: float
                  ) -> tuple[int, float]:
    """Entries into "lost" at tracked frames (error ≤ lost_m), and the tracked log's length in seconds."""
    alarms, tracked_s = 0, 0.0
    for i, (error, state) in enumerate(zip(errors, health, strict=True)):
        tracked = math.isfinite(error) and error <= lost_m
        if tracked and state == "lost" and (i == 0 or health[i - 1] != "lost"):
            alarms += 1
        if tracked and i > 0 and math.isfinite(times[i]) and math.isfinite(times[i - 1]):
            tracked_s += max(times[i] - times[i - 1], 0.0)
    return alarms, tracked_s


def summarize_health(report: HealthEvalReport) -> dict[str, Any]:
    """The figures: detection after kidnaps, what is shown while lost, false alarms per hour of tracked log."""
    lost_m, within = report.spec["lost_m"], report.spec["detect_within"]
    delays: list[int | None] = []
    for trial in report.kidnap:
        at = trial["kidnap_frame"] - trial["first_frame"]
        after = trial["health"][at + 1:]
        delays.append(next((j + 1 for j, state in enumerate(after) if state == "lost"), None))
    series = ([(t.errors_m, t.health, t.times_s) for t in report.tracking]
              + [(t["errors_m"], t["health"], t["times_s"]) for t in report.kidnap]
              + [(t["errors_m"], t["health"], t["times_s"]) for t in report.global_init])
    shown_while_lost = dict.fromkeys(HEALTH_STATES, 0)
    alarms, tracked_s = 0, 0.0
    for errors, health, times in series:
        for error, state in zip(errors, health, strict=True):
            if math.isfinite(error) and error > lost_m:
                shown_while_lost[state] += 1
        a, s = _false_alarms(errors, health, times, lost_m)
        alarms += a
        tracked_s += s
    lost_frames = sum(shown_while_lost.values())
    detected = [d for d in delays if d is not None and d <= within]
    hours = tracked_s / 3600.0
    return {
        "kidnaps": len(delays),
        "kidnaps_lost_within": len(detected),
        "detect_within_frames": within,
        "detection_delay_frames_median": statistics.median([d for d in delays if d is not None]) if any(
            d is not None for d in delays) else None,
        "detection_delay_frames_max": max((d for d in delays if d is not None), default=None),
        "frames_beyond_lost_m": lost_frames,
        "shown_while_beyond_lost_m": {k: (v / lost_frames if lost_frames else None) for k, v in shown_while_lost.items()},
        "false_alarms": alarms,
        "tracked_hours": hours,
        "false_alarms_per_hour": alarms / hours if hours > 0 else None,
        "tracking_routes": len(report.tracking),
        "global_init_trials": len(report.global_init),
    }


def write_health_report(report: HealthEvalReport, out_dir: Path | str, *, command: str = "") -> dict[str, Path]:
    """health.json (runs, trials, summary) and health.md (the figures)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize_health(report)
    data = {"summary": summary, **asdict(report)}
    json_path = out / "health.json"
    json_path.write_text(json.dumps(data, indent=1, allow_nan=True) + "\n")

    def pct(x: float | None) -> str:
        return "–" if x is None else f"{100 * x:.0f} %"

    lost_m = report.spec["lost_m"]
    shown = summary["shown_while_beyond_lost_m"]
    per_hour = summary["false_alarms_per_hour"]
    lines = [
        f"# Localisation health: is *lost* shown when the filter is lost (error > {lost_m:g} m)?",
        "",
        f"Tracking runs on {summary['tracking_routes']} routes from the ground truth, {summary['kidnaps']} kidnaps "
        f"(detection only), {summary['global_init_trials']} global initialisations; thresholds: "
        f"`health` {json.dumps(report.spec['health'])}, the lost-track monitor's `recovery` section.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| kidnaps with *lost* shown within {summary['detect_within_frames']} frames | "
        f"{summary['kidnaps_lost_within']} / {summary['kidnaps']} |",
        f"| frames from the kidnap to *lost* (median, max) | {summary['detection_delay_frames_median']}, "
        f"{summary['detection_delay_frames_max']} |",
        f"| frames with error > {lost_m:g} m | {summary['frames_beyond_lost_m']} |",
        f"| … shown *lost* / *uncertain* / *tracking* | {pct(shown['lost'])} / {pct(shown['uncertain'])} / "
        f"{pct(shown['tracking'])} |",
        f"| tracked log (error ≤ {lost_m:g} m) | {60 * summary['tracked_hours']:.1f} min |",
        f"| false *lost* (entries at tracked frames) | {summary['false_alarms']} "
        f"({'–' if per_hour is None else f'{per_hour:.1f}'} per hour) |",
        "",
    ]
    if command:
        lines += [f"Command: `{command}`", ""]
    md_path = out / "health.md"
    md_path.write_text("\n".join(lines))
    return {"health.json": json_path, "health.md": md_path}

"""The statistics of an evaluation: each run's errors (`RunRecord`), their aggregates per route and per
split (mean ± std over the seeds), and the accuracy targets checked against them.

Plain functions over `RunRecord`s (`bevpf_core.localization.evaluate` makes the records from the run
folders; `eval_report` writes the tables):

* per route and method (`aggregate_routes`): ATE RMSE, median and max position error and the heading
  RMSE, each as mean ± sample std over the seeds;
* per split and method (`aggregate_splits`): for each seed the mean over the split's routes of those
  per-route values, the pooled RMSE over every pose of the split and the worst route's max error; then
  mean ± std over the seeds; with the ratios of the dead-reckoning and retrieval ATEs to the method's;
* the targets (`evaluate_targets`): unseen-test ATE, the ratios vs dead reckoning and retrieval on
  every split, and the largest error of any route, each PASS or MISS with its margin.

Convention:
    Errors are in the map frame (UTM metres, headings in radians, reported in degrees where the name
    says `_deg`). "Seed k" is the seed of the particle filter's generator (`RunSpec.seed`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from bevpf_core.evaluation.metrics import AteResult

__all__ = [
    "ROUTE_METRICS",
    "SPLIT_METRICS",
    "MeanStd",
    "RouteStats",
    "RunRecord",
    "SplitStats",
    "TargetCheck",
    "Targets",
    "aggregate_routes",
    "aggregate_splits",
    "evaluate_targets",
]

ROUTE_METRICS: tuple[str, ...] = ("ate_rmse_m", "ate_median_m", "ate_max_m", "heading_rmse_deg")
"""Per-run values aggregated per route and per split (position RMSE = ATE, median, max; heading RMSE)."""
SPLIT_METRICS: tuple[str, ...] = (*ROUTE_METRICS, "pooled_rmse_m", "worst_max_m")
"""Per split: the route metrics averaged over routes, the RMSE over every pose, the worst route's max."""


# --------------------------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class RunRecord:
    """The errors of one finished run.

    Attributes:
        route, split, method, seed: which run.
        run_dir: its folder (trajectory.csv, summary.json, trajectory.png, …).
        ate: errors of its trajectory against the route's ground truth.
        frames: frames processed; rows: poses estimated (GPS skips frames without a fix).
        wall_s: seconds the run took when it ran (also for a skipped, earlier run).
        ms_per_frame: median milliseconds per frame (`summary.json` "timings_median_ms.total").
        skipped: this evaluation found it finished and did not run it again.
    """

    route: str
    split: str
    method: str
    seed: int
    run_dir: Path
    ate: AteResult
    frames: int
    rows: int
    wall_s: float
    ms_per_frame: float
    skipped: bool

    def metrics(self) -> dict[str, float]:
        """ATE RMSE, mean, median, max, std and final position error (m); heading RMSE, median, max (°)."""
        a = self.ate
        return {
            "ate_rmse_m": a.rmse_m,
            "ate_mean_m": a.mean_m,
            "ate_median_m": a.median_m,
            "ate_max_m": a.max_m,
            "ate_std_m": a.std_m,
            "final_error_m": float(a.position_errors_m[-1]),
            "heading_rmse_deg": a.heading_rmse_deg,
            "heading_median_deg": a.heading_median_deg,
            "heading_max_deg": a.heading_max_deg,
        }

# ------------------------------------------------------------------------------------------ aggregation


@dataclass(frozen=True)
class MeanStd:
    """Mean and sample standard deviation (ddof = 1; NaN for one value) of `n` values."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> MeanStd:
        v = np.asarray(list(values), dtype=np.float64)
        if v.size == 0:
            raise ValueError("MeanStd.of needs at least one value")
        return cls(float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else math.nan, int(v.size))


@dataclass(frozen=True)
class RouteStats:
    """One method on one route, over its seeds.

    Attributes:
        route, split, method: which.
        seeds: the seeds aggregated.
        poses: poses evaluated per run (of the first seed).
        metrics: `ROUTE_METRICS` name → mean ± std over the seeds.
    """

    route: str
    split: str
    method: str
    seeds: tuple[int, ...]
    poses: int
    metrics: Mapping[str, MeanStd]


@dataclass(frozen=True)
class SplitStats:
    """One method on one split, over its seeds.

    Attributes:
        split, method: which.
        routes: the split's routes aggregated.
        seeds: the seeds aggregated (those every route of the split has).
        poses: poses evaluated per seed, over the split's routes.
        metrics: `SPLIT_METRICS` name → mean ± std over the seeds of the per-seed value (route metrics:
            mean over the routes; ``pooled_rmse_m``: RMSE over every pose of the split;
            ``worst_max_m``: the largest route max).
        worst_route: the route (and seed) with the largest error of all, e.g. "route_06 seed 2".
        ratio_vs_dead_reckoning: dead reckoning's ATE over this method's (mean ATE over routes, mean
            over seeds), None when dead reckoning was not evaluated; > 1 means more accurate.
        ratio_vs_retrieval: the same against retrieval.
    """

    split: str
    method: str
    routes: tuple[str, ...]
    seeds: tuple[int, ...]
    poses: int
    metrics: Mapping[str, MeanStd]
    worst_route: str
    ratio_vs_dead_reckoning: float | None = None
    ratio_vs_retrieval: float | None = None


def _by_key(records: Iterable[RunRecord], key: Callable[[RunRecord], Any]) -> dict[Any, list[RunRecord]]:
    groups: dict[Any, list[RunRecord]] = {}
    for r in records:
        groups.setdefault(key(r), []).append(r)
    return groups


def aggregate_routes(records: Sequence[RunRecord]) -> list[RouteStats]:
    """Per (route, method): `ROUTE_METRICS` as mean ± std over the seeds, in the records' order."""
    stats = []
    for (route, method), group in _by_key(records, lambda r: (r.route, r.method)).items():
        group = sorted(group, key=lambda r: r.seed)
        values = [r.metrics() for r in group]
        stats.append(
            RouteStats(
                route=route,
                split=group[0].split,
                method=method,
                seeds=tuple(r.seed for r in group),
                poses=group[0].ate.n,
                metrics={m: MeanStd.of(v[m] for v in values) for m in ROUTE_METRICS},
            )
        )
    return stats


def aggregate_splits(records: Sequence[RunRecord]) -> list[SplitStats]:
    """Per (split, method): `SPLIT_METRICS` over the split's routes, mean ± std over the seeds, and
    the ratios to dead reckoning and retrieval; in the order splits and methods first appear.

    A seed enters a split's value only when every route of the split has it (a partial evaluation
    does not mix routes into one seed's average); its routes are those of the records.
    """
    stats = []
    for (split, method), group in _by_key(records, lambda r: (r.split, r.method)).items():
        routes = tuple(dict.fromkeys(r.route for r in group))
        by_seed = _by_key(group, lambda r: r.seed)
        seeds = tuple(sorted(s for s, rs in by_seed.items() if {r.route for r in rs} == set(routes)))
        if not seeds:
            continue
        per_seed: dict[str, list[float]] = {m: [] for m in SPLIT_METRICS}
        worst = (-math.inf, "")
        for seed in seeds:
            runs = by_seed[seed]
            for m in ROUTE_METRICS:
                per_seed[m].append(float(np.mean([r.metrics()[m] for r in runs])))
            errors = np.concatenate([r.ate.position_errors_m for r in runs])
            per_seed["pooled_rmse_m"].append(math.sqrt(float(np.mean(errors * errors))))
            per_seed["worst_max_m"].append(max(r.ate.max_m for r in runs))
            top = max(runs, key=lambda r: r.ate.max_m)
            if top.ate.max_m > worst[0]:
                worst = (top.ate.max_m, f"{top.route} seed {top.seed}")
        stats.append(
            SplitStats(
                split=split,
                method=method,
                routes=routes,
                seeds=seeds,
                poses=sum(r.ate.n for r in by_seed[seeds[0]]),
                metrics={m: MeanStd.of(per_seed[m]) for m in SPLIT_METRICS},
                worst_route=worst[1],
            )
        )
    ates = {(s.split, s.method): s.metrics["ate_rmse_m"].mean for s in stats}

    def ratio(split: str, reference: str, value: float) -> float | None:
        if (split, reference) not in ates:
            return None
        return ates[(split, reference)] / value if value > 0 else math.inf

    return [
        replace(
            s,
            ratio_vs_dead_reckoning=ratio(s.split, "dead_reckoning", s.metrics["ate_rmse_m"].mean),
            ratio_vs_retrieval=ratio(s.split, "retrieval", s.metrics["ate_rmse_m"].mean),
        )
        for s in stats
    ]


# --------------------------------------------------------------------------------------------- targets


@dataclass(frozen=True)
class Targets:
    """The accuracy targets of BEV-Patch-PF's evaluation (issue 5).

    Attributes:
        unseen_ate_m: largest ATE (mean over the unseen-test routes and the seeds), metres.
        ratio_vs_dead_reckoning: least factor by which the ATE is below dead reckoning's, every split.
        ratio_vs_retrieval: the same against the retrieval particle filter.
        max_error_m: largest position error of any route, any seed, metres.
        method: the method the targets are for.
    """

    unseen_ate_m: float = 2.0
    ratio_vs_dead_reckoning: float = 5.0
    ratio_vs_retrieval: float = 3.0
    max_error_m: float = 10.0
    method: str = "bevpf"


@dataclass(frozen=True)
class TargetCheck:
    """One target, computed.

    Attributes:
        name: short name, e.g. "unseen_test ATE".
        requirement: the target in words, e.g. "bevpf ATE ≤ 2.00 m".
        value: the measured value (None when it could not be computed).
        threshold: the target's bound.
        unit: "m" or "×".
        passed: True (PASS), False (MISS) or None (not evaluated: see `detail`).
        margin: headroom in `unit` (positive: met by that much; negative: missed by that much).
        detail: where the value comes from, or why it was not evaluated.
    """

    name: str
    requirement: str
    value: float | None
    threshold: float
    unit: str
    passed: bool | None
    margin: float | None
    detail: str

    @property
    def verdict(self) -> str:
        return "n/a" if self.passed is None else ("PASS" if self.passed else "MISS")


def _at_most(name: str, requirement: str, value: float, threshold: float, detail: str) -> TargetCheck:
    return TargetCheck(name, requirement, value, threshold, "m", value <= threshold, threshold - value, detail)


def _at_least(name: str, requirement: str, value: float, threshold: float, detail: str) -> TargetCheck:
    return TargetCheck(name, requirement, value, threshold, "×", value >= threshold, value - threshold, detail)


def evaluate_targets(
    split_stats: Sequence[SplitStats], records: Sequence[RunRecord], targets: Targets = Targets()
) -> list[TargetCheck]:
    """The `Targets` checked against an evaluation's split statistics and runs.

    Checks, in order: the unseen-test ATE; per split (in `split_stats` order) the ratio to dead
    reckoning, then per split the ratio to retrieval; the largest error of any route. A check whose
    inputs were not evaluated (no unseen-test route, no dead-reckoning run, …) is listed as "n/a".
    """
    method = targets.method
    mine = {s.split: s for s in split_stats if s.method == method}
    checks = []
    name = "unseen_test ATE"
    requirement = f"{method} ATE ≤ {targets.unseen_ate_m:.2f} m"
    if "unseen_test" in mine:
        s = mine["unseen_test"]
        ms = s.metrics["ate_rmse_m"]
        checks.append(_at_most(name, requirement, ms.mean, targets.unseen_ate_m,
                               f"mean over {len(s.routes)} route(s) and {len(s.seeds)} seed(s)"))
    else:
        checks.append(TargetCheck(name, requirement, None, targets.unseen_ate_m, "m", None, None,
                                  f"no unseen_test routes evaluated with {method}"))
    for reference, bound, attr in (
        ("dead_reckoning", targets.ratio_vs_dead_reckoning, "ratio_vs_dead_reckoning"),
        ("retrieval", targets.ratio_vs_retrieval, "ratio_vs_retrieval"),
    ):
        for split in dict.fromkeys(s.split for s in split_stats):
            name = f"{split} vs {reference}"
            requirement = f"{method} ATE ≥ {bound:g}× lower than {reference}"
            s = mine.get(split)
            ratio = None if s is None else getattr(s, attr)
            if ratio is None:
                missing = method if s is None else reference
                checks.append(TargetCheck(name, requirement, None, bound, "×", None, None,
                                          f"{missing} not evaluated on {split}"))
                continue
            reference_ate = next(r.metrics["ate_rmse_m"].mean for r in split_stats
                                 if r.split == split and r.method == reference)
            detail = f"{reference} {reference_ate:.2f} m / {method} {s.metrics['ate_rmse_m'].mean:.2f} m"
            checks.append(_at_least(name, requirement, ratio, bound, detail))
    name = "max error"
    requirement = f"no {method} route with an error over {targets.max_error_m:g} m"
    runs = [r for r in records if r.method == method]
    if runs:
        top = max(runs, key=lambda r: r.ate.max_m)
        over = sorted({r.route for r in runs if r.ate.max_m > targets.max_error_m})
        detail = f"largest on {top.route} seed {top.seed}"
        if over:
            detail += f"; over the bound: {', '.join(over)}"
        checks.append(_at_most(name, requirement, top.ate.max_m, targets.max_error_m, detail))
    else:
        checks.append(TargetCheck(name, requirement, None, targets.max_error_m, "m", None, None,
                                  f"{method} not evaluated"))
    return checks

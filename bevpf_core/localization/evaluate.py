"""Evaluation over a dataset: every method on every recording of a manifest, with seeds, aggregated per route and split.

The dataset (`bevpf_core.data.dataset`, `dataset.yaml`) gives each recording ("route") its map, its
source config, its split and its frame range; each run is localised on its own map with its own source
config. `run_evaluation(spec, config, out_dir)` plans one run per (route, method, seed) — the deterministic
methods (dead reckoning, GPS) once, as seed 0 — and runs each through `runner.localize` into
``out_dir/runs/<route>/<method>/seed<k>/``. A finished run leaves ``eval_run.json`` beside its
``summary.json``, holding the fingerprint of what made it (the `RunSpec`, the config, the checkpoint's
SHA-256); a later evaluation with the same fingerprint skips it, so an interrupted evaluation resumes.

Every run's errors are computed from its ``trajectory.csv`` against the bag's ground truth
(`evaluation.ate`, no alignment). The aggregation is plain functions over `RunRecord`s:

* per route and method (`aggregate_routes`): ATE RMSE, median and max position error and the heading
  RMSE, each as mean ± sample std over the seeds;
* per split and method (`aggregate_splits`): for each seed the mean over the split's routes of those
  per-route values, the pooled RMSE over every pose of the split and the worst route's max error; then
  mean ± std over the seeds; with the ratios of the dead-reckoning and retrieval ATEs to the method's;
* the targets (`evaluate_targets`): unseen-test ATE, the ratios vs dead reckoning and retrieval on
  every split, and the largest error of any route, each PASS or MISS with its margin.

`bevpf_core.localization.eval_report` writes the tables and figures.

Across processes and machines (docs/evaluation.md):

* ``run_evaluation(..., workers=K)`` runs the plan on K spawned processes of one torch thread each;
  every run is seeded from its own `RunSpec`, so the results are those of a one-process run on one
  thread, whatever the order the runs finish in;
* ``run_evaluation(..., shard=Shard(i, n))`` runs only the shard's part of the plan (`shard_numbers`)
  and leaves a marker ``shards/shard-<i>-of-<n>.json`` with what the merge needs (a shard's own
  aggregates are partial: it writes no tables); `merge_evaluation` gathers every shard's runs (from
  one shared folder or several), checks that each planned run is there exactly once with its
  fingerprint and aggregates them as a one-process run would.

Convention:
    Errors are in the map frame (UTM metres, headings in radians, reported in degrees where the name
    says `_deg`). "Seed k" is the seed of the particle filter's generator (`RunSpec.seed`).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from bevpf_core.config.schema import BevpfConfig
from bevpf_core.data.dataset import Dataset, DatasetError, RecordingSpec, load_dataset
from bevpf_core.evaluation.metrics import AteResult, ate
from bevpf_core.evaluation.trajectory import Trajectory, read_csv
from bevpf_core.localization.runner import METHODS, RunSpec

__all__ = [
    "DETERMINISTIC_METHODS",
    "NETWORK_METHODS",
    "ROUTE_METRICS",
    "SPLIT_METRICS",
    "EvalResult",
    "EvalRunError",
    "EvalSpec",
    "MeanStd",
    "MergeError",
    "PlannedRun",
    "RouteStats",
    "RunRecord",
    "Shard",
    "SplitStats",
    "TargetCheck",
    "Targets",
    "aggregate_routes",
    "aggregate_splits",
    "evaluate_targets",
    "file_sha256",
    "ground_truth_trajectory",
    "merge_evaluation",
    "plan_runs",
    "run_evaluation",
    "select_routes",
    "shard_numbers",
]

DETERMINISTIC_METHODS: tuple[str, ...] = ("dead_reckoning", "gps")
"""Methods without randomness: run once (as seed 0), whatever the number of seeds."""
NETWORK_METHODS: tuple[str, ...] = ("bevpf", "retrieval")
"""Methods that need the network checkpoint."""
ROUTE_METRICS: tuple[str, ...] = ("ate_rmse_m", "ate_median_m", "ate_max_m", "heading_rmse_deg")
"""Per-run values aggregated per route and per split (position RMSE = ATE, median, max; heading RMSE)."""
SPLIT_METRICS: tuple[str, ...] = (*ROUTE_METRICS, "pooled_rmse_m", "worst_max_m")
"""Per split: the route metrics averaged over routes, the RMSE over every pose, the worst route's max."""
EVAL_RUN_NAME = "eval_run.json"
SHARDS_DIR_NAME = "shards"


# ------------------------------------------------------------------------------------------------ spec


@dataclass(frozen=True)
class EvalSpec:
    """What an evaluation runs, besides the `BevpfConfig` (whose `map` and `source` sections are set
    per recording from the dataset).

    Attributes:
        manifest_path: the dataset's ``dataset.yaml`` (or its folder).
        model_path: the network checkpoint; required when `methods` holds "bevpf" or "retrieval".
        methods: methods to run, in report order (`runner.METHODS`).
        splits: splits whose recordings are evaluated (None: every split of the dataset).
        routes: recording names to keep (None: every recording of `splits`).
        seeds: number of seeds per stochastic method (seeds 0 … seeds − 1).
        device: where the network and the particles live.
        aerial_cache: the runs' aerial cache policy ("reuse" or "per_frame").
        start, stop: frame range of every route (slice semantics), counted from the first frame of the
            recording's own range in the dataset (`frames` / `time_range_s`) and kept inside it.
        recovery: run bevpf with lost-track detection and recovery (`RunSpec.recovery`).
        sources_dir: the folder of named source configs the dataset refers to (`configs/sources/`).
    """

    manifest_path: Path
    model_path: Path | None = None
    methods: tuple[str, ...] = ("bevpf", "retrieval", "dead_reckoning", "gps")
    splits: tuple[str, ...] | None = None
    routes: tuple[str, ...] | None = None
    seeds: int = 1
    device: str = "cpu"
    aerial_cache: str = "reuse"
    start: int = 0
    stop: int | None = None
    recovery: bool = False
    sources_dir: Path | None = None

    def __post_init__(self) -> None:
        unknown = [name for name in self.methods if name not in METHODS]
        if unknown or not self.methods:
            what = "unknown " + ", ".join(map(repr, unknown)) if unknown else "none given"
            raise ValueError(f"--methods {','.join(self.methods) or '(empty)'}: {what}; known: {', '.join(METHODS)}")
        for arg, given in (("--methods", self.methods), ("--splits", self.splits or ())):
            if len(set(given)) != len(given):
                raise ValueError(f"{arg} {','.join(given)}: a name is repeated")
        if self.splits is not None and not self.splits:
            raise ValueError("--splits: none given")
        if self.seeds < 1:
            raise ValueError(f"--seeds must be ≥ 1, got {self.seeds}")
        needs_model = [m for m in self.methods if m in NETWORK_METHODS]
        if self.model_path is None and needs_model:
            raise ValueError(f"--model is required for the methods {', '.join(needs_model)}")

    def seeds_of(self, method: str) -> range:
        """The seeds a method runs with: 0 … seeds − 1, or only 0 for the deterministic methods."""
        return range(1) if method in DETERMINISTIC_METHODS else range(self.seeds)

    def to_dict(self) -> dict[str, Any]:
        return {
            "manifest_path": str(self.manifest_path),
            "model_path": None if self.model_path is None else str(self.model_path),
            "methods": list(self.methods),
            "splits": None if self.splits is None else list(self.splits),
            "routes": None if self.routes is None else list(self.routes),
            "seeds": self.seeds,
            "device": self.device,
            "aerial_cache": self.aerial_cache,
            "start": self.start,
            "stop": self.stop,
            "recovery": self.recovery,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, sources_dir: Path | None = None) -> EvalSpec:
        """The spec `to_dict` wrote; `sources_dir`, a property of the installation, is not in it."""

        def names(key: str) -> tuple[str, ...] | None:
            return None if data[key] is None else tuple(data[key])

        return cls(
            manifest_path=Path(data["manifest_path"]),
            model_path=None if data["model_path"] is None else Path(data["model_path"]),
            methods=tuple(data["methods"]),
            splits=names("splits"),
            routes=names("routes"),
            seeds=int(data["seeds"]),
            device=data["device"],
            aerial_cache=data["aerial_cache"],
            start=int(data["start"]),
            stop=None if data["stop"] is None else int(data["stop"]),
            recovery=bool(data["recovery"]),
            sources_dir=sources_dir,
        )


def select_routes(dataset: Dataset, splits: Sequence[str] | None, routes: Sequence[str] | None) -> list[RecordingSpec]:
    """The dataset's recordings in `splits` (manifest order), narrowed to the names in `routes` when given.

    Raises:
        DatasetError: a split without recordings, a recording name the dataset does not have or whose
            split is not selected (the known names are listed), or an empty selection.
    """
    return dataset.select(splits, routes)


@dataclass(frozen=True)
class PlannedRun:
    """One (route, method, seed) run of an evaluation.

    Attributes:
        route: the dataset's recording.
        method: the method.
        seed: the filter's seed (0 for the deterministic methods).
        run_spec: what `localize` is given.
        config: the run's config (the evaluation's, with the recording's map and source config).
        out_dir: the run folder, ``<eval>/runs/<route>/<method>/seed<k>``.
    """

    route: RecordingSpec
    method: str
    seed: int
    run_spec: RunSpec
    config: BevpfConfig
    out_dir: Path


def recording_config(dataset: Dataset, rec: RecordingSpec, config: BevpfConfig, sources_dir: Path | None) -> BevpfConfig:
    """`config` with the recording's map (`map.path`) and source config (`source`) from the dataset."""
    return config.model_copy(update={
        "map": config.map.model_copy(update={"path": dataset.map_path(rec.map)}),
        "source": dataset.source_config(rec, sources_dir),
    })


def plan_runs(
    spec: EvalSpec,
    dataset: Dataset,
    routes: Sequence[RecordingSpec],
    config: BevpfConfig,
    out_dir: Path,
    ranges: Mapping[str, tuple[int, int]] | None = None,
) -> list[PlannedRun]:
    """Every run of an evaluation, seed-major (all routes at seed 0 first, so a cut-short evaluation
    has every route once), then route (manifest order), then method (`spec.methods` order).

    Args:
        spec: the evaluation.
        dataset: the dataset.
        routes: the selected recordings (`select_routes`).
        config: the evaluation's config (each run gets its recording's map and source config).
        out_dir: the evaluation folder.
        ranges: recording name → its [start, stop) frames in the dataset (`Dataset.frame_range`);
            None: every frame. `spec.start` / `spec.stop` narrow it further.
    """
    plan = []
    configs = {r.name: recording_config(dataset, r, config, spec.sources_dir) for r in routes}
    for seed in range(spec.seeds):
        for route in routes:
            first, last = (ranges or {}).get(route.name, (0, None))
            start = first + spec.start
            stop = last if spec.stop is None else (first + spec.stop if last is None else min(last, first + spec.stop))
            for method in spec.methods:
                if seed not in spec.seeds_of(method):
                    continue
                run_spec = RunSpec(
                    log_path=dataset.recording_path(route),
                    model_path=spec.model_path if method in NETWORK_METHODS else None,
                    method=method,  # type: ignore[arg-type]
                    device=spec.device,
                    seed=seed,
                    aerial_cache=spec.aerial_cache,  # type: ignore[arg-type]
                    start=start,
                    stop=stop,
                    recovery=spec.recovery and method == "bevpf",  # the runner's recovery is bevpf's only
                )
                run_dir = out_dir / "runs" / route.name / method / f"seed{seed}"
                plan.append(PlannedRun(route, method, seed, run_spec, configs[route.name], run_dir))
    return plan


def shard_numbers(plan: Sequence[PlannedRun], count: int) -> list[int]:
    """The shard (1 … `count`) of each run of `plan`, dealt out in turn method by method.

    The runs are taken method by method (in the order the methods first appear in the plan, i.e.
    `EvalSpec.methods`), each method's in plan order, and dealt to shards 1, 2, …, count, 1, 2, …; so
    every shard gets its share of each method (the particle filters cost far more than dead
    reckoning or GPS), and the assignment depends only on the plan.
    """
    methods = list(dict.fromkeys(run.method for run in plan))
    order = sorted(range(len(plan)), key=lambda i: methods.index(plan[i].method))  # stable: plan order within
    numbers = [0] * len(plan)
    for position, i in enumerate(order):
        numbers[i] = position % count + 1
    return numbers


@dataclass(frozen=True)
class Shard:
    """Shard `index` of `count`: one part of an evaluation's plan (`shard_numbers`), for one process
    or machine of a cluster job; `merge_evaluation` puts the parts together.

    Attributes:
        index: which part, 1 … count (1-based, as Slurm's ``--array=1-N``; a Kubernetes Indexed
            Job's ``JOB_COMPLETION_INDEX`` counts from 0: give it + 1).
        count: number of parts, ≥ 1.
    """

    index: int
    count: int

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"--shard {self}: N must be ≥ 1")
        if not 1 <= self.index <= self.count:
            raise ValueError(f"--shard {self}: I must be in 1..N (shards are numbered from 1)")

    @classmethod
    def parse(cls, text: str) -> Shard:
        """``"I/N"`` (e.g. ``"3/8"``) as a `Shard`.

        Raises:
            ValueError: not two whole numbers with a slash, N < 1, or I outside 1 … N.
        """
        match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
        if match is None:
            raise ValueError(f"--shard {text!r}: expected I/N, e.g. 3/8 (shard I of N, I from 1)")
        return cls(int(match[1]), int(match[2]))

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"

    @property
    def marker_name(self) -> str:
        """The file a finished shard leaves in ``<out>/shards/``, e.g. ``shard-3-of-8.json``."""
        return f"shard-{self.index}-of-{self.count}.json"

    def select(self, plan: Sequence[PlannedRun]) -> list[PlannedRun]:
        """This shard's runs of `plan`, in plan order."""
        return [run for run, number in zip(plan, shard_numbers(plan, self.count)) if number == self.index]


def file_sha256(path: Path | str) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


FINGERPRINT_SECTIONS = ("filter", "map", "source", "model", "global_init", "recovery")
"""The config sections a run's output depends on (of `model` only the inference settings)."""
INFERENCE_MODEL_KEYS = ("score_normalization", "score_memory_budget_mib")


def _fingerprint_of(run_spec: RunSpec, config: BevpfConfig, model_sha256: str | None) -> dict[str, Any]:
    data = config.model_dump(mode="json")
    data["model"] = {k: data["model"][k] for k in INFERENCE_MODEL_KEYS}
    return json.loads(json.dumps({  # through JSON: tuples become lists, as in the stored record
        "run": run_spec.to_dict(),
        "config": {k: data[k] for k in FINGERPRINT_SECTIONS},
        "model_sha256": model_sha256,
    }))


def _fingerprint(run: PlannedRun, model_sha256: str | None) -> dict[str, Any]:
    """What determines a run's output: its spec, the config sections it reads (of the model section
    only the inference settings: the architecture is the checkpoint's) and the checkpoint's content."""
    return _fingerprint_of(run.run_spec, run.config, model_sha256 if run.method in NETWORK_METHODS else None)


def _same(stored: Any, current: Any, default: Any) -> bool:
    """`stored` (an earlier run's fingerprint) describes the same run as `current`.

    A key that `current` has and `stored` lacks (a field added to `RunSpec` or the config since) is
    the same when its current value is that field's default, which is what the earlier code did;
    keys the current one lacks (a field removed since) make it another run.
    """
    if not (isinstance(stored, dict) and isinstance(current, dict)):
        return stored == current
    if not set(stored) <= set(current):
        return False
    default = default if isinstance(default, dict) else {}
    for key, value in current.items():
        if key in stored:
            if not _same(stored[key], value, default.get(key)):
                return False
        elif key not in default or value != default[key]:
            return False
    return True


def _finished(run: PlannedRun, fingerprint: Mapping[str, Any]) -> dict[str, Any] | None:
    """The run's ``eval_run.json`` when it finished with the same fingerprint (`_same`), else None.

    Of the stored record's config only the fingerprint's sections are compared (records may hold more).
    """
    record_path = run.out_dir / EVAL_RUN_NAME
    if not (run.out_dir / "summary.json").is_file() or not record_path.is_file():
        return None
    try:
        record = json.loads(record_path.read_text())
        stored = record["fingerprint"]
        stored = {"run": stored["run"],
                  "config": {k: v for k, v in stored["config"].items() if k in FINGERPRINT_SECTIONS},
                  "model_sha256": stored["model_sha256"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None
    defaults = _fingerprint_of(RunSpec(log_path=run.run_spec.log_path), BevpfConfig(), None)
    return record if _same(stored, fingerprint, defaults) else None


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


def ground_truth_trajectory(log: Any) -> Trajectory:
    """The ground truth of a `Log` (NaN rows dropped) as a `Trajectory`.

    Raises:
        ValueError: the log has no ground truth.
    """
    from bevpf_core.data.frame import ground_truth_poses

    gt = ground_truth_poses(log)
    where = log.metadata.get("path", "the log")
    if gt is None:
        raise ValueError(f"{where}: no ground truth (source config topics.ground_truth): the evaluation needs it on every route")
    keep = np.isfinite(gt).all(axis=1)
    if keep.sum() < 2:
        raise ValueError(f"{where}: fewer than two ground-truth poses")
    return Trajectory(np.asarray(log.timestamps_s, dtype=np.float64)[keep], gt[keep, :2], gt[keep, 2])


def _record(run: PlannedRun, gt: Trajectory, wall_s: float, skipped: bool) -> RunRecord:
    summary = json.loads((run.out_dir / "summary.json").read_text())
    estimate = read_csv(run.out_dir / "trajectory.csv")
    return RunRecord(
        route=run.route.name,
        split=run.route.split,
        method=run.method,
        seed=run.seed,
        run_dir=run.out_dir,
        ate=ate(estimate, gt),
        frames=int(summary["frames"]),
        rows=int(summary["rows"]),
        wall_s=float(wall_s),
        ms_per_frame=float(summary["timings_median_ms"]["total"]),
        skipped=skipped,
    )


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


# ------------------------------------------------------------------------------------------------- run


@dataclass(frozen=True, eq=False)
class EvalResult:
    """The outcome of `run_evaluation` or `merge_evaluation`.

    Attributes:
        spec: the evaluation.
        config: the resolved config of the runs (the model section: the config's, not the checkpoint's;
            `map` and `source` are set per recording, see `PlannedRun.config`).
        dataset: the dataset.
        out_dir: the evaluation folder.
        routes: the evaluated recordings (manifest order).
        records: one per run, in plan order (of a shard: its own runs only).
        ground_truth: route name → its ground truth.
        route_stats, split_stats, targets: the aggregates (see the module docstring).
        wall_s: seconds this evaluation took (runs skipped as finished cost almost nothing; of a
            merge: the merge's own).
        model_sha256: the checkpoint's SHA-256, or None without one.
        run_count: runs "planned", "ran" and "skipped" as finished (of a shard: its own; of a merge:
            the shards' counts summed).
    """

    spec: EvalSpec
    config: BevpfConfig
    dataset: Dataset
    out_dir: Path
    routes: list[RecordingSpec]
    records: list[RunRecord]
    ground_truth: dict[str, Trajectory]
    route_stats: list[RouteStats]
    split_stats: list[SplitStats]
    targets: list[TargetCheck]
    wall_s: float
    model_sha256: str | None = None
    run_count: dict[str, int] = field(default_factory=dict)


class EvalRunError(ValueError):
    """Runs of an evaluation raised. The message names each run ("route_01/bevpf seed 1") with its
    error; every other run went on and left its results, so the same evaluation run again runs only
    the failed ones.

    Attributes:
        failures: (run, its exception) of each failed run, in plan order.
    """

    def __init__(self, failures: Sequence[tuple[PlannedRun, BaseException]]) -> None:
        self.failures = tuple(failures)
        lines = [f"  {_run_name(run)}: {type(exc).__name__}: {exc}" for run, exc in self.failures]
        super().__init__(f"{len(lines)} run(s) failed (the other runs' results are kept: the same evaluation "
                         "run again runs only these):\n" + "\n".join(lines))


class MergeError(ValueError):
    """A sharded evaluation that cannot be merged: no shard markers, markers of different evaluations,
    shards that did not finish, planned runs that no shard or more than one made (each named with the
    shard that should have made it)."""


def _run_name(run: PlannedRun) -> str:
    return f"{run.route.name}/{run.method} seed {run.seed}"


@dataclass(frozen=True, eq=False)
class _Plan:
    """An evaluation's checked inputs: the dataset, its selected routes and their ground truth, every
    planned run, the checkpoint's SHA-256 (None without a network method)."""

    dataset: Dataset
    routes: list[RecordingSpec]
    ground_truth: dict[str, Trajectory]
    runs: list[PlannedRun]
    model_sha256: str | None


def _prepare(spec: EvalSpec, config: BevpfConfig, out_dir: Path) -> _Plan:
    """Open the dataset, check every selected recording (all problems named at once) and plan the runs."""
    dataset = load_dataset(spec.manifest_path)
    if spec.model_path is not None and any(m in NETWORK_METHODS for m in spec.methods):
        if not Path(spec.model_path).is_file():
            raise FileNotFoundError(f"--model {spec.model_path}: no such checkpoint")
        model_sha256 = file_sha256(spec.model_path)
    else:
        model_sha256 = None
    routes = select_routes(dataset, spec.splits, spec.routes)
    # One UTM zone; each map reprojected at the runs' resolution once (cached for the runs).
    geomaps = dataset.open_maps(list(dict.fromkeys(r.map for r in routes)), config.map)

    ground_truth: dict[str, Trajectory] = {}
    ranges: dict[str, tuple[int, int]] = {}
    problems = []
    for route in routes:
        try:
            log = dataset.open_recording(route, spec.sources_dir, require_depth=False)
        except DatasetError as exc:
            problems.append(str(exc))
            continue
        try:
            ranges[route.name] = dataset.frame_range(route, log)
            dataset.usable_frames(route, log, geomaps[route.map])  # ground truth, on its map
            ground_truth[route.name] = ground_truth_trajectory(log)
        except (DatasetError, ValueError) as exc:
            problems.append(exc.args[0] if isinstance(exc, DatasetError) else f"{dataset.where(route)}: {exc}")
        finally:
            if hasattr(log, "close"):
                log.close()
    if problems:
        raise DatasetError("\n".join(problems))
    runs = plan_runs(spec, dataset, routes, config, out_dir, ranges)
    return _Plan(dataset, routes, ground_truth, runs, model_sha256)


def _start_worker() -> None:
    """A worker process's setup: one torch thread, so that K workers share K cores without waiting
    on each other's OpenMP threads (and compute as a one-thread run does)."""
    import torch

    torch.set_num_threads(1)


_NETWORKS: dict[tuple[str, int, str], Any] = {}
"""This process's loaded checkpoints, by (path, mtime, device): a process (the parent or a worker) loads
each checkpoint once for all its runs."""


def _network(run_spec: RunSpec) -> Any:
    """The run's network from this process's `_NETWORKS` (loaded on first use); None for methods without."""
    if run_spec.method not in ("bevpf", "retrieval") or run_spec.model_path is None or not Path(run_spec.model_path).is_file():
        return None  # localize says what is wrong
    from bevpf_core.training.checkpoint import load_checkpoint

    path = Path(run_spec.model_path).resolve()
    key = (str(path), path.stat().st_mtime_ns, str(run_spec.device))
    if key not in _NETWORKS:
        _NETWORKS.clear()  # one checkpoint per evaluation: keep only the latest
        _NETWORKS[key] = load_checkpoint(path, run_spec.device)[0]
    return _NETWORKS[key]


def _execute(run: PlannedRun, fingerprint: Mapping[str, Any], plot: bool) -> float:
    """Run one planned run into its folder and leave its ``eval_run.json``; returns its wall seconds.

    The same here and in a worker process: the run's randomness is its `RunSpec.seed`'s alone.
    """
    from bevpf_core.localization.runner import localize

    # No record until the run has finished: an interrupted run is never taken as finished.
    (run.out_dir / EVAL_RUN_NAME).unlink(missing_ok=True)
    start = time.perf_counter()
    localize(run.run_spec, run.config, run.out_dir, progress=False, plot=plot, net=_network(run.run_spec))
    wall_s = time.perf_counter() - start
    (run.out_dir / EVAL_RUN_NAME).write_text(json.dumps({"fingerprint": fingerprint, "wall_s": wall_s}, indent=2))
    return wall_s


def _run_plan(
    runs: Sequence[PlannedRun],
    model_sha256: str | None,
    ground_truth: Mapping[str, Trajectory],
    *,
    workers: int,
    progress: bool,
    plot_runs: bool,
    desc: str,
) -> tuple[list[RunRecord], dict[str, int]]:
    """Skip the finished runs, run the others (here, or on `workers` spawned processes), record each.

    Returns:
        The records in `runs` order and the counts ("planned", "ran", "skipped").

    Raises:
        EvalRunError: after every other run finished, the runs that raised.
    """
    from tqdm import tqdm

    fingerprints = [_fingerprint(run, model_sha256) for run in runs]
    records: list[RunRecord | None] = [None] * len(runs)
    failures: dict[int, BaseException] = {}
    count = {"planned": len(runs), "ran": 0, "skipped": 0}
    bar = tqdm(total=len(runs), desc=desc, unit="run", disable=not progress)

    def finished(i: int, wall_s: float, skipped: bool) -> None:
        run = runs[i]
        records[i] = record = _record(run, ground_truth[run.route.name], wall_s, skipped=skipped)
        count["skipped" if skipped else "ran"] += 1
        bar.update(1)
        bar.set_postfix_str(f"{_run_name(run)}: ATE {record.ate.rmse_m:.2f} m", refresh=False)

    try:
        pending = []
        for i, (run, fingerprint) in enumerate(zip(runs, fingerprints)):
            done = _finished(run, fingerprint)
            if done is None:
                pending.append(i)
            else:
                finished(i, done["wall_s"], skipped=True)
        if workers == 1:
            for i in pending:
                bar.set_postfix_str(_run_name(runs[i]), refresh=True)
                try:
                    wall_s = _execute(runs[i], fingerprints[i], plot_runs)
                except Exception as exc:  # kept, and named in the EvalRunError at the end
                    failures[i] = exc
                else:
                    finished(i, wall_s, skipped=False)
        elif pending:
            # Spawned, not forked: a forked child inherits torch's OpenMP and allocator state mid-use.
            pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=get_context("spawn"),
                                       initializer=_start_worker)
            try:
                futures = {pool.submit(_execute, runs[i], fingerprints[i], plot_runs): i for i in pending}
                for future in as_completed(futures):
                    i = futures[future]
                    try:
                        wall_s = future.result()
                    except Exception as exc:  # kept, and named in the EvalRunError at the end
                        failures[i] = exc
                    else:
                        finished(i, wall_s, skipped=False)
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()
    if failures:
        first = min(failures)
        raise EvalRunError([(runs[i], failures[i]) for i in sorted(failures)]) from failures[first]
    return [r for r in records if r is not None], count


def _result(spec: EvalSpec, config: BevpfConfig, plan: _Plan, out_dir: Path, records: list[RunRecord],
            targets: Targets, t0: float, count: dict[str, int]) -> EvalResult:
    split_stats = aggregate_splits(records)
    return EvalResult(
        spec=spec,
        config=config,
        dataset=plan.dataset,
        out_dir=out_dir,
        routes=plan.routes,
        records=records,
        ground_truth=plan.ground_truth,
        route_stats=aggregate_routes(records),
        split_stats=split_stats,
        targets=evaluate_targets(split_stats, records, targets),
        wall_s=time.perf_counter() - t0,
        model_sha256=plan.model_sha256,
        run_count=count,
    )


def run_evaluation(
    spec: EvalSpec,
    config: BevpfConfig,
    out_dir: Path | str,
    *,
    targets: Targets = Targets(),
    progress: bool = True,
    plot_runs: bool = True,
    workers: int = 1,
    shard: Shard | None = None,
) -> EvalResult:
    """Run (or resume) every planned run of an evaluation, or of one shard of it, and aggregate the results.

    Args:
        spec: the evaluation.
        config: the resolved config of every run (`map.path` and `source` are replaced per recording
            by the dataset's).
        out_dir: the evaluation folder (``runs/`` is created in it).
        targets: the targets to check.
        progress: a tqdm bar over the runs (postfix: the current or last finished route / method /
            seed, the last ATE).
        plot_runs: each run draws its ``trajectory.png``.
        workers: 1 runs the runs in this process, on its torch threads; K > 1 on K spawned processes
            of one torch thread each, whose numbers are those of a one-process run on one thread.
        shard: run only this shard's runs (`Shard.select`) and leave the marker
            ``shards/shard-<i>-of-<n>.json`` that `merge_evaluation` reads; None: every run.

    Returns:
        The `EvalResult` (the tables and figures are `eval_report.write_report`'s; a shard's holds
        only its own runs: merge the shards for the evaluation's).

    Raises:
        FileNotFoundError: no checkpoint.
        DatasetError: a bad manifest (missing files, …), unknown recording or split names, a recording
            without ground truth or that does not open (every such recording named at once).
        ValueError: `workers` < 1.
        EvalRunError: runs that raised, each named (every other run finished and left its results).
    """
    if workers < 1:
        raise ValueError(f"--workers must be ≥ 1, got {workers}")
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    plan = _prepare(spec, config, out_dir)
    runs = plan.runs if shard is None else shard.select(plan.runs)
    desc = f"eval {plan.dataset.name}" + ("" if shard is None else f" shard {shard}")
    records, count = _run_plan(runs, plan.model_sha256, plan.ground_truth, workers=workers, progress=progress,
                               plot_runs=plot_runs, desc=desc)
    if shard is not None:
        marker = {"shard": {"index": shard.index, "count": shard.count},
                  **_identity(spec, config, targets, plan.model_sha256), "runs": count}
        (out_dir / SHARDS_DIR_NAME).mkdir(parents=True, exist_ok=True)
        (out_dir / SHARDS_DIR_NAME / shard.marker_name).write_text(json.dumps(marker, indent=2))
    return _result(spec, config, plan, out_dir, records, targets, t0, count)


# ----------------------------------------------------------------------------------------------- merge

IDENTITY_KEYS = ("spec", "config", "targets", "model_sha256")
"""What a shard marker records of its evaluation; the markers of one evaluation agree on all of it."""


def _identity(spec: EvalSpec, config: BevpfConfig, targets: Targets, model_sha256: str | None) -> dict[str, Any]:
    return json.loads(json.dumps({  # through JSON, as read back from a marker
        "spec": spec.to_dict(),
        "config": config.model_dump(mode="json"),
        "targets": asdict(targets),
        "model_sha256": model_sha256,
    }))


def _read_marker(path: Path) -> tuple[Shard, dict[str, Any]]:
    what = "not a shard marker of `bevpf eval --shard`"
    try:
        marker = json.loads(path.read_text())
        shard = Shard(int(marker["shard"]["index"]), int(marker["shard"]["count"]))
        absent = [key for key in (*IDENTITY_KEYS, "runs") if key not in marker]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MergeError(f"{path}: {what} ({type(exc).__name__}: {exc})") from None
    if absent:
        raise MergeError(f"{path}: {what} (no {', '.join(absent)})")
    return shard, marker


def merge_evaluation(
    out_dir: Path | str,
    sources: Sequence[Path | str] = (),
    *,
    sources_dir: Path | None = None,
) -> EvalResult:
    """Put a sharded evaluation together: every shard's runs in `out_dir`, aggregated as one run.

    The evaluation (spec, config, targets, checkpoint) is the one the shards' markers record; they
    must all record the same, and every shard 1 … N must have left its marker. Each planned run must
    be found finished, with its fingerprint, in exactly one of `sources`; run folders found elsewhere
    than `out_dir` are copied into ``out_dir/runs/`` (and the markers into ``out_dir/shards/``), so
    `out_dir` ends as a one-process evaluation leaves it, with the same records, aggregates and
    targets, number for number.

    Args:
        out_dir: the evaluation folder to write.
        sources: the shards' evaluation folders (each with its ``runs/`` and ``shards/``); none:
            `out_dir` alone (the shards shared it).
        sources_dir: the folder of named source configs (`EvalSpec.sources_dir`; not in the markers).

    Returns:
        The `EvalResult` of the whole evaluation, for `eval_report.write_report` (`run_count`: the
        shards' counts summed; `wall_s`: the merge's own seconds).

    Raises:
        MergeError: no marker in `sources`; markers of different evaluations or shard counts; shards
            without a marker; planned runs that are missing (each named with the shard that should
            have made it) or found in more than one source; a checkpoint that changed since.
        DatasetError, FileNotFoundError: as `run_evaluation` (the merge reads the ground truth).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    folders = list({Path(s).resolve(): Path(s) for s in sources}.values()) or [out_dir]
    where = ", ".join(map(str, folders))
    markers = {path: _read_marker(path) for folder in folders
               for path in sorted((folder / SHARDS_DIR_NAME).glob("shard-*-of-*.json"))}
    if not markers:
        raise MergeError(f"no shard markers ({SHARDS_DIR_NAME}/shard-I-of-N.json) in {where}: run "
                         "`bevpf eval --shard I/N` first, or name the shards' folders with --from")
    (first_path, (first_shard, first)), *others = markers.items()
    count = first_shard.count
    seen = {first_shard.index: first_path}
    for path, (shard, marker) in others:
        if shard.count != count:
            raise MergeError(f"{path} is shard {shard}, {first_path} shard {first_shard}: the shards of one "
                             "evaluation have one N")
        if shard.index in seen:
            raise MergeError(f"shard {shard} left a marker in both {seen[shard.index]} and {path}: name each "
                             "shard's folder once")
        seen[shard.index] = path
        differing = [key for key in IDENTITY_KEYS if marker[key] != first[key]]
        if differing:
            raise MergeError(f"{path} and {first_path} are shards of different evaluations "
                             f"(they differ in {', '.join(differing)})")
    spec = EvalSpec.from_dict(first["spec"], sources_dir=sources_dir)
    config = BevpfConfig.model_validate(first["config"])
    plan = _prepare(spec, config, out_dir)
    if plan.model_sha256 != first["model_sha256"]:
        raise MergeError(f"--model {spec.model_path}: the checkpoint changed since the shards ran "
                         f"(SHA-256 {plan.model_sha256}, the shards': {first['model_sha256']})")

    found: list[tuple[PlannedRun, Path, dict[str, Any]]] = []  # (run, the folder holding it, its eval_run.json)
    missing, repeated = [], []
    for run, number in zip(plan.runs, shard_numbers(plan.runs, count)):
        fingerprint = _fingerprint(run, plan.model_sha256)
        relative = run.out_dir.relative_to(out_dir)
        hits = []
        for folder in folders:
            done = _finished(replace(run, out_dir=folder / relative), fingerprint)
            if done is not None:
                hits.append((folder, done))
        name = f"{_run_name(run)} (shard {number}/{count})"
        if len(hits) == 1:
            found.append((run, *hits[0]))
        elif hits:
            repeated.append(f"  {name}: in {', '.join(str(folder) for folder, _ in hits)}")
        else:
            elsewhere = [str(folder) for folder in folders if (folder / relative / EVAL_RUN_NAME).is_file()]
            missing.append(f"  {name}" + (f": in {', '.join(elsewhere)} made by another spec, config or checkpoint"
                                          if elsewhere else ""))
    problems = []
    unfinished = sorted(set(range(1, count + 1)) - set(seen))
    if unfinished:
        problems.append(f"shard(s) {', '.join(f'{i}/{count}' for i in unfinished)} left no marker in {where} "
                        "(not finished, or its folder not named with --from)")
    if missing:
        problems.append(f"{len(missing)} of the {len(plan.runs)} planned runs are missing:\n" + "\n".join(missing))
    if repeated:
        problems.append(f"{len(repeated)} run(s) found more than once (name each shard's folder once):\n"
                        + "\n".join(repeated))
    if problems:
        raise MergeError(f"cannot merge into {out_dir}: " + "\n".join(problems))

    for run, folder, _ in found:
        source = folder / run.out_dir.relative_to(out_dir)
        if source.resolve() != run.out_dir.resolve():
            shutil.rmtree(run.out_dir, ignore_errors=True)
            shutil.copytree(source, run.out_dir)
    (out_dir / SHARDS_DIR_NAME).mkdir(parents=True, exist_ok=True)
    for path in markers:
        if path.parent.resolve() != (out_dir / SHARDS_DIR_NAME).resolve():
            shutil.copyfile(path, out_dir / SHARDS_DIR_NAME / path.name)
    records = [_record(run, plan.ground_truth[run.route.name], done["wall_s"], skipped=True) for run, _, done in found]
    run_count = {"planned": len(plan.runs),
                 "ran": sum(marker["runs"]["ran"] for _, marker in markers.values()),
                 "skipped": sum(marker["runs"]["skipped"] for _, marker in markers.values())}
    return _result(spec, config, plan, out_dir, records, Targets(**first["targets"]), t0, run_count)

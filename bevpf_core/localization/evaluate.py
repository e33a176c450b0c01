"""Evaluation over a dataset: every method on every recording of a manifest, with seeds, aggregated per route and split.

The dataset (`bevpf_core.data.dataset`, `dataset.yaml`) gives each recording ("route") its map, its
source config, its split and its frame range; each run is localised on its own map with its own source
config. `run_evaluation(spec, config, out_dir)` plans one run per (route, method, seed) — the deterministic
methods (dead reckoning, GPS) once, as seed 0 — and runs each through `runner.localize` into
``out_dir/runs/<route>/<method>/seed<k>/``. A finished run leaves ``eval_run.json`` beside its
``summary.json``, holding the fingerprint of what made it (the `RunSpec`, the config, the checkpoint's
SHA-256); a later evaluation with the same fingerprint skips it, so an interrupted evaluation resumes.

Each method's runs take the evaluation's config with that method's own settings over it
(`EvalSpec.method_overrides`, e.g. the retrieval filter's own τ_s: ``configs/methods/default.yaml``
and ``bevpf eval --method-set``); a run's fingerprint holds the config it ran with, so a changed
per-method setting reruns that method's runs only.

Every run's errors are computed from its ``trajectory.csv`` against the bag's ground truth
(`evaluation.ate`, no alignment) into a `RunRecord`; `bevpf_core.localization.eval_statistics`
aggregates them per route and split and checks the targets, and `eval_report` writes the tables and
figures.

Across processes and machines (docs/evaluation.md):

* ``run_evaluation(..., workers=K)`` runs the plan on K spawned processes of one torch thread each;
  every run is seeded from its own `RunSpec`, so the results are those of a one-process run on one
  thread, whatever the order the runs finish in;
* ``run_evaluation(..., shard=Shard(i, n))`` runs only the shard's part of the plan
  (`eval_shards.shard_numbers`) and leaves a marker ``shards/shard-<i>-of-<n>.json`` with what the
  merge needs (a shard's own aggregates are partial: it writes no tables); `merge_evaluation` gathers
  every shard's runs (from one shared folder or several), checks that each planned run is there
  exactly once with its fingerprint and aggregates them as a one-process run would. The
  fingerprints, shards and markers are `bevpf_core.localization.eval_shards`'.

Convention:
    Errors are in the map frame (UTM metres, headings in radians, reported in degrees where the name
    says `_deg`). "Seed k" is the seed of the particle filter's generator (`RunSpec.seed`).
"""

from __future__ import annotations

import json
import re
import shutil
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field, model_validator

from bevpf_core.config.base import Schema
from bevpf_core.config.loader import ConfigError, apply_overrides
from bevpf_core.config.schema import BevpfConfig
from bevpf_core.data.dataset import Dataset, DatasetError, RecordingSpec, load_dataset
from bevpf_core.evaluation.metrics import ate
from bevpf_core.evaluation.trajectory import Trajectory, read_csv
from bevpf_core.localization.eval_shards import (
    EVAL_RUN_NAME,
    SHARDS_DIR_NAME,
    MergeError,
    Shard,
    check_markers,
    file_sha256,
    fingerprint_of,
    finished_record,
    read_marker,
    shard_numbers,
)
from bevpf_core.localization.eval_statistics import (
    RouteStats,
    RunRecord,
    SplitStats,
    TargetCheck,
    Targets,
    aggregate_routes,
    aggregate_splits,
    evaluate_targets,
)
from bevpf_core.localization.runner import INFERENCE_MODEL_KEYS, METHODS, RunSpec

__all__ = [
    "DETERMINISTIC_METHODS",
    "METHOD_SECTIONS",
    "NETWORK_METHODS",
    "EvalResult",
    "EvalRunError",
    "EvalSpec",
    "MethodSettings",
    "PlannedRun",
    "check_method_overrides",
    "ground_truth_trajectory",
    "merge_evaluation",
    "plan_runs",
    "run_evaluation",
    "select_routes",
]

DETERMINISTIC_METHODS: tuple[str, ...] = ("dead_reckoning", "gps")
"""Methods without randomness: run once (as seed 0), whatever the number of seeds."""
NETWORK_METHODS: tuple[str, ...] = ("bevpf", "retrieval")
"""Methods that need the network checkpoint."""
METHOD_SECTIONS: tuple[str, ...] = ("filter", "global_init", "recovery")
"""The config sections a per-method setting may set (and of `model` the inference settings): the map
and the source config are the dataset's, the architecture the checkpoint's."""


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
        method_overrides: method (of `methods`) → its own ``KEY=VALUE`` config overrides (as `--set`,
            `check_method_overrides`), applied over the evaluation's config to that method's runs only.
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
    method_overrides: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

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
        for method, items in self.method_overrides.items():
            if method not in self.methods:
                raise ValueError(f"--method-set {method}:…: {method!r} is not one of the methods evaluated "
                                 f"({', '.join(self.methods)})")
            check_method_overrides(method, items)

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
            "method_overrides": {method: list(items) for method, items in self.method_overrides.items()},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, sources_dir: Path | None = None) -> EvalSpec:
        """The spec `to_dict` wrote; `sources_dir`, a property of the installation, is not in it (nor
        `method_overrides` in a spec written before it existed: none)."""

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
            method_overrides={method: tuple(items) for method, items in data.get("method_overrides", {}).items()},
        )


def check_method_overrides(method: str, items: Sequence[str]) -> None:
    """Check one method's own config overrides: ``KEY=VALUE`` items of `METHOD_SECTIONS` (or the model's
    inference settings) whose keys and values the config accepts.

    Raises:
        ConfigError: an item not KEY=VALUE, a key outside those sections, an unknown key or a bad value
            (the method and the item named).
    """
    allowed = [f"{section}.*" for section in METHOD_SECTIONS] + [f"model.{key}" for key in INFERENCE_MODEL_KEYS]
    for item in items:
        key = item.partition("=")[0].strip()
        if key.partition(".")[0] not in METHOD_SECTIONS and key.removeprefix("model.") not in INFERENCE_MODEL_KEYS:
            raise ConfigError(f"{method}: {item!r}: a method's own setting is one of {', '.join(allowed)}")
        try:
            apply_overrides(BevpfConfig(), [item])
        except ConfigError as exc:  # its message starts with "--set …: ", which this item was not
            raise ConfigError(f"{method}: {item!r}: {re.sub(r'^--set( .*?)?: ', '', str(exc), count=1)}") from None


class MethodSettings(Schema):
    """A file of per-method settings (``configs/methods/*.yaml``): for each method, config keys (dotted,
    as `--set`) and their values, applied over the evaluation's config to that method's runs only.

    E.g. ``retrieval: {filter.tau_s: 3.0}`` (the shipped default): the retrieval filter's cosine scores need
    their own τ_s.
    """

    bevpf: dict[str, Any] = Field(default_factory=dict)
    retrieval: dict[str, Any] = Field(default_factory=dict)
    dead_reckoning: dict[str, Any] = Field(default_factory=dict)
    gps: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self) -> MethodSettings:
        for method, items in self.overrides().items():
            check_method_overrides(method, items)
        return self

    def overrides(self) -> dict[str, tuple[str, ...]]:
        """Method → its ``KEY=VALUE`` items (values as JSON, which `--set` reads as YAML), in `runner.METHODS`
        order; methods without settings left out."""
        return {method: tuple(f"{key}={json.dumps(value)}" for key, value in getattr(self, method).items())
                for method in METHODS if getattr(self, method)}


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
        config: the run's config (the evaluation's with the method's own settings, and the recording's
            map and source config).
        out_dir: the run folder, ``<eval>/runs/<route>/<method>/seed<k>``.
    """

    route: RecordingSpec
    method: str
    seed: int
    run_spec: RunSpec
    config: BevpfConfig
    out_dir: Path


def recording_config(dataset: Dataset, rec: RecordingSpec, config: BevpfConfig,
                     sources_dir: Path | None) -> BevpfConfig:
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
        config: the evaluation's config (each run gets its method's own settings,
            `EvalSpec.method_overrides`, and its recording's map and source config).
        out_dir: the evaluation folder.
        ranges: recording name → its [start, stop) frames in the dataset (`Dataset.frame_range`);
            None: every frame. `spec.start` / `spec.stop` narrow it further.
    """
    plan = []
    method_configs = {m: apply_overrides(config, list(spec.method_overrides.get(m, ()))) for m in spec.methods}
    configs = {(r.name, m): recording_config(dataset, r, method_configs[m], spec.sources_dir)
               for r in routes for m in spec.methods}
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
                plan.append(PlannedRun(route, method, seed, run_spec, configs[(route.name, method)], run_dir))
    return plan


def _fingerprint(run: PlannedRun, model_sha256: str | None) -> dict[str, Any]:
    """The run's fingerprint (`eval_shards.fingerprint_of`: its spec, its own config, per-method settings
    included, and the checkpoint's SHA-256 for the network methods)."""
    return fingerprint_of(run.run_spec, run.config, model_sha256 if run.method in NETWORK_METHODS else None)


# --------------------------------------------------------------------------------------------- records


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
            done = finished_record(run.out_dir, run.run_spec.log_path, fingerprint)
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


def _identity(spec: EvalSpec, config: BevpfConfig, targets: Targets, model_sha256: str | None) -> dict[str, Any]:
    """What a shard marker records of its evaluation (`eval_shards.IDENTITY_KEYS`)."""
    return json.loads(json.dumps({  # through JSON, as read back from a marker
        "spec": spec.to_dict(),
        "config": config.model_dump(mode="json"),
        "targets": asdict(targets),
        "model_sha256": model_sha256,
    }))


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
    markers = {path: read_marker(path) for folder in folders
               for path in sorted((folder / SHARDS_DIR_NAME).glob("shard-*-of-*.json"))}
    if not markers:
        raise MergeError(f"no shard markers ({SHARDS_DIR_NAME}/shard-I-of-N.json) in {where}: run "
                         "`bevpf eval --shard I/N` first, or name the shards' folders with --from")
    count, first = check_markers(markers, where)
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
            done = finished_record(folder / relative, run.run_spec.log_path, fingerprint)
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
    unfinished = sorted(set(range(1, count + 1)) - {shard.index for shard, _ in markers.values()})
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

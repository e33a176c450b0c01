"""Localization: the particle filter with the learned observation model, run over logs; baselines; benchmark.

Modules: `observation` (the learned `ObservationModel`: BEV vs aerial patches), `feature_cache`
(aerial features reused while the particle cloud stays inside the crop), `runner` (one loop over a
`Log` for the CLI, the evaluation and the console; the trajectory CSV), `baselines` (dead reckoning,
GPS, retrieval PF), `plots` (a run on the orthophoto), `bench` (per-module latency, Table III).

Usage::

    from bevpf_core.localization import RunSpec, localize
    summary = localize(RunSpec(log_path="bags/route_02", model_path="runs/lite/weights.pt"), config, "out/")
    print(summary.ate.rmse_m)

    # or frame by frame:
    for result in run_localization(log, geomap, localizer, init_pose_utm, csv_path="traj.csv"):
        print(result.timestamp_s, result.pose_utm, result.ess)

    # or stepping back and forth (the console):
    stepper = RunStepper(log, geomap, localizer)
    stepper.start(0, init_pose_utm)
    mark = stepper.checkpoint()
    stepper.step(); stepper.restore(mark)
"""

from bevpf_core.localization.baselines import (  # noqa: E402  (imports the runner's Estimate)
    DeadReckoningLocalizer,
    GpsLocalizer,
    RetrievalConfig,
    RetrievalObservationModel,
)
from bevpf_core.localization.feature_cache import (
    AerialFeatureCache,
    AerialFeatures,
    CacheStats,
)
from bevpf_core.localization.localizer import (
    Estimate,
    Localizer,
    ParticleFilterLocalizer,
    ParticleFilterState,
)
from bevpf_core.localization.observation import (
    BevObservation,
    LearnedObservationModel,
    ScoreRecord,
    prepare_ground_input,
    representative_pose,
)
from bevpf_core.localization.runner import (
    CSV_COLUMNS,
    METHODS,
    FrameResult,
    RunSpec,
    RunStepper,
    RunSummary,
    StepperCheckpoint,
    TrajectoryCsvWriter,
    build_localizer,
    localize,
    parse_init,
    resolve_init_pose,
    run_localization,
)

__all__ = [
    "CSV_COLUMNS",
    "METHODS",
    "AerialFeatureCache",
    "AerialFeatures",
    "BevObservation",
    "CacheStats",
    "DeadReckoningLocalizer",
    "Estimate",
    "FrameResult",
    "GpsLocalizer",
    "LearnedObservationModel",
    "Localizer",
    "ParticleFilterLocalizer",
    "ParticleFilterState",
    "RetrievalConfig",
    "RetrievalObservationModel",
    "RunSpec",
    "RunStepper",
    "RunSummary",
    "ScoreRecord",
    "StepperCheckpoint",
    "TrajectoryCsvWriter",
    "build_localizer",
    "localize",
    "parse_init",
    "prepare_ground_input",
    "representative_pose",
    "resolve_init_pose",
    "run_localization",
]

"""The localization runner: one loop over a `Log` that serves the CLI, the evaluation and the console.

`run_localization(log, geomap, localizer, init_pose_utm)` is a generator: per frame it reads the frame,
forms the odometry increment `u_t = T_odom_{t-1}⁻¹ ⊕ T_odom_t`, steps the localizer (a particle filter
with the learned or the retrieval observation model, or a baseline) and yields a `FrameResult`
(estimate in UTM, covariance, ESS, α, σ², crop centre, timings, the particle set). With `csv_path` it
also appends each result to the trajectory CSV and flushes it, so a run that stops early leaves a
readable file. `localize(...)` wraps it for a whole run: it builds the parts from a config, writes the
resolved config, the CSV, a plot on the map and a JSON summary (with the ATE when the log has
ground truth).

Convention:
    Everything the localizers hold is in the map-local frame (UTM − `GeoMap.origin_utm`); results and
    files carry absolute UTM float64 (easting, northing, θ counter-clockwise from east).

CSV columns (`CSV_COLUMNS`): ``t`` (the log's stamps, s), ``x``, ``y`` (UTM m), ``theta`` (rad), the
covariance entries ``cov_xx, cov_xy, cov_xtheta, cov_yy, cov_ytheta, cov_thetatheta`` (m², m·rad,
rad²), ``ess``, ``alpha``, ``sigma2``, ``crop_x``, ``crop_y`` (UTM m of the aerial crop's centre);
``nan`` where a method has no such value.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from bevpf_core.config.loader import ConfigError
from bevpf_core.config.schema import BevpfConfig
from bevpf_core.data.frame import Frame, Log
from bevpf_core.filter.particle_filter import ParticleFilter, StepInfo
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geometry import se2, se2_np
from bevpf_core.localization.feature_cache import AerialFeatureCache, CachePolicy, CacheStats
from bevpf_core.localization.localizer import (
    TIMING_KEYS,
    Estimate,
    Localizer,
    ParticleFilterLocalizer,
    odometry_increment,
)

__all__ = [
    "CSV_COLUMNS",
    "METHODS",
    "FrameResult",
    "INFERENCE_MODEL_KEYS",
    "RunSpec",
    "RunStepper",
    "RunSummary",
    "StepperCheckpoint",
    "TrajectoryCsvWriter",
    "build_localizer",
    "check_model_overrides",
    "load_network",
    "localize",
    "parse_init",
    "resolve_init_pose",
    "run_localization",
    "with_inference_settings",
]

Method = Literal["bevpf", "dead_reckoning", "retrieval", "gps"]
METHODS: tuple[str, ...] = ("bevpf", "dead_reckoning", "retrieval", "gps")
InitSpec = Literal["gt", "global"] | tuple[float, float, float]

CSV_COLUMNS = (
    "t",
    "x",
    "y",
    "theta",
    "cov_xx",
    "cov_xy",
    "cov_xtheta",
    "cov_yy",
    "cov_ytheta",
    "cov_thetatheta",
    "ess",
    "alpha",
    "sigma2",
    "crop_x",
    "crop_y",
)
_COV_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # upper triangle, in CSV order


# ---------------------------------------------------------------------------------------- per frame


@dataclass(frozen=True, eq=False)
class FrameResult:
    """One frame of a run (absolute UTM, host float64).

    Attributes:
        index: frame index in the log.
        timestamp_s: the frame's stamp (the log's clock).
        pose_utm: (3,) estimate (easting, northing, θ).
        covariance: (3, 3) covariance of the estimate (NaN where unknown).
        ess, alpha, sigma2: as in `Estimate`.
        crop_center_utm: (2,) UTM centre of the aerial crop, or None.
        aerial_computed: a new aerial crop was encoded this frame (None without an aerial model).
        gt_pose_utm: (3,) ground truth at the frame, or None.
        odom_pose: (3,) the frame's odometry pose (odometry frame).
        timings_s: seconds per stage (`TIMING_KEYS`; "total" is the whole frame, reading included).
        step_info: the filter's `StepInfo`, or None.
        particles: the particle set after the step (map-local), or None.
        observation: the frame's observation (see `Estimate.observation`), or None.
    """

    index: int
    timestamp_s: float
    pose_utm: np.ndarray
    covariance: np.ndarray
    ess: float
    alpha: float | None
    sigma2: float | None
    crop_center_utm: np.ndarray | None
    aerial_computed: bool | None
    gt_pose_utm: np.ndarray | None
    odom_pose: np.ndarray
    timings_s: Mapping[str, float]
    step_info: StepInfo | None = None
    particles: ParticleSet | None = None
    observation: Any = None

    def csv_row(self) -> list[float]:
        """The row of this result in `CSV_COLUMNS` order (NaN for missing values)."""
        crop = self.crop_center_utm if self.crop_center_utm is not None else (math.nan, math.nan)
        return [
            float(self.timestamp_s),
            *(float(v) for v in self.pose_utm),
            *(float(self.covariance[i, j]) for i, j in _COV_INDEX),
            float(self.ess),
            math.nan if self.alpha is None else float(self.alpha),
            math.nan if self.sigma2 is None else float(self.sigma2),
            float(crop[0]),
            float(crop[1]),
        ]



def _check_pose_in_map(pose_utm: np.ndarray, geomap: GeoMap, what: str) -> None:
    west, south, east, north = geomap.bounds_utm
    x, y = float(pose_utm[0]), float(pose_utm[1])
    if not (west <= x <= east and south <= y <= north):
        raise ValueError(
            f"{what} ({x:.2f}, {y:.2f}) is outside the map's bounds (west {west:.1f}, south {south:.1f}, "
            f"east {east:.1f}, north {north:.1f}, UTM {geomap.zone})"
        )


@dataclass(frozen=True, eq=False)
class StepperCheckpoint:
    """A `RunStepper` between two frames: restoring it makes the next `step` exactly as it was then.

    Attributes:
        index: the last frame processed.
        previous_odom: (3,) odometry pose of that frame.
        localizer_state: the localizer's `save_state()` (immutable).
        result: the `FrameResult` of that frame (None when the method had no estimate for it).
    """

    index: int
    previous_odom: np.ndarray
    localizer_state: Any
    result: FrameResult | None


class RunStepper:
    """Steps a localizer through a log one frame at a time; restartable at any checkpoint.

    The engine of `run_localization` (the CLI and the evaluation) and of the console, which steps,
    steps back (`checkpoint` / `restore`), re-initialises and seeks.

    Args:
        log: the recording (random access).
        geomap: the orthophoto (its `origin_utm` defines the map-local frame).
        localizer: the method (fresh, or one this stepper started before).

    Attributes:
        index: the last frame processed (None before `start`).
        last: the result of that frame (None before `start`, or when the method had no estimate).

    Usage::

        stepper = RunStepper(log, geomap, localizer)
        first = stepper.start(0, init_pose_utm)
        mark = stepper.checkpoint()
        while not stepper.at_end:
            result = stepper.step()
        stepper.restore(mark)  # back to frame 0, exactly
    """

    def __init__(self, log: Log, geomap: GeoMap, localizer: Localizer) -> None:
        self.log = log
        self.geomap = geomap
        self.localizer = localizer
        self.index: int | None = None
        self.last: FrameResult | None = None
        self._previous_odom: np.ndarray | None = None

    @property
    def at_end(self) -> bool:
        """The last frame of the log has been processed."""
        return self.index is not None and self.index >= len(self.log) - 1

    def start(
        self,
        index: int,
        init_pose_utm: np.ndarray,
        *,
        sigma_xy_m: float | None = None,
        sigma_yaw_rad: float | None = None,
    ) -> FrameResult | None:
        """(Re)initialise the localizer at frame `index` at a pose and process that frame.

        Args:
            index: the frame.
            init_pose_utm: (3,) float64 (easting, northing, θ).
            sigma_xy_m, sigma_yaw_rad: the initial spread of a particle filter (default: its config's).

        Raises:
            IndexError: no such frame. ValueError: the pose is not finite or outside the map.
        """
        t0 = time.perf_counter()
        frame = self._frame(index)
        load_s = time.perf_counter() - t0
        init = np.asarray(init_pose_utm, dtype=np.float64)
        if init.shape != (3,) or not np.isfinite(init).all():
            raise ValueError(f"the initial pose must be a finite (x, y, theta), got {init.tolist()}")
        _check_pose_in_map(init, self.geomap, "the initial pose")
        pose_local = np.array([*self.geomap.utm_to_local(init[:2]), float(se2_np.wrap_angle(init[2]))])
        if sigma_xy_m is None and sigma_yaw_rad is None:
            estimate = self.localizer.start(frame, pose_local)
        else:
            if not isinstance(self.localizer, ParticleFilterLocalizer):
                raise ValueError("an initial spread applies to the particle-filter methods only")
            estimate = self.localizer.start(frame, pose_local, sigma_xy_m=sigma_xy_m, sigma_yaw_rad=sigma_yaw_rad)
        return self._record(index, frame, estimate, t0, load_s)

    def start_from_particles(self, index: int, particles: ParticleSet) -> FrameResult | None:
        """(Re)initialise a particle-filter localizer with given particles (map-local) at frame `index`."""
        if not isinstance(self.localizer, ParticleFilterLocalizer):
            raise ValueError("start_from_particles needs a particle-filter method")
        t0 = time.perf_counter()
        frame = self._frame(index)
        load_s = time.perf_counter() - t0
        return self._record(index, frame, self.localizer.start_from_particles(frame, particles), t0, load_s)

    def step(self) -> FrameResult | None:
        """Process the next frame (predict with its odometry increment, then update).

        Raises:
            RuntimeError: before `start`, or after the last frame.
        """
        if self.index is None or self._previous_odom is None:
            raise RuntimeError("RunStepper.step before start")
        if self.at_end:
            raise RuntimeError(f"RunStepper.step: frame {self.index} is the last of {len(self.log)}")
        t0 = time.perf_counter()
        frame = self.log[self.index + 1]
        load_s = time.perf_counter() - t0
        estimate = self.localizer.step(frame, odometry_increment(self._previous_odom, frame.odom_pose))
        return self._record(self.index + 1, frame, estimate, t0, load_s)

    def checkpoint(self) -> StepperCheckpoint:
        """The stepper's state now (cheap: references to immutable state)."""
        if self.index is None or self._previous_odom is None:
            raise RuntimeError("RunStepper.checkpoint before start")
        return StepperCheckpoint(self.index, self._previous_odom, self.localizer.save_state(), self.last)

    def restore(self, checkpoint: StepperCheckpoint) -> None:
        """Return to a checkpoint of this stepper (its localizer's state, frame and result)."""
        self.localizer.restore_state(checkpoint.localizer_state)
        self.index = checkpoint.index
        self._previous_odom = checkpoint.previous_odom
        self.last = checkpoint.result

    def skip_next(self) -> None:
        """Go past the next frame without processing it.

        The localizer's state and `last` stay those of the current frame and so does the odometry
        reference: the next `step` predicts with the increment that spans the skipped frame.

        Raises:
            RuntimeError: before `start`, or after the last frame.
        """
        if self.index is None:
            raise RuntimeError("RunStepper.skip_next before start")
        if self.at_end:
            raise RuntimeError(f"RunStepper.skip_next: frame {self.index} is the last of {len(self.log)}")
        self.index += 1

    def reset(self) -> None:
        """Back to before `start`: the localizer is uninitialised, no frame processed."""
        self.index = None
        self.last = None
        self._previous_odom = None
        if isinstance(self.localizer, ParticleFilterLocalizer):
            self.localizer.state = None

    def carried_pose(self, pose_utm: np.ndarray, index: int) -> np.ndarray:
        """`pose_utm` (an estimate at the current frame) carried by the odometry to frame `index`.

        Returns the pose unchanged when frame `index` or its odometry cannot be used.
        """
        pose = np.asarray(pose_utm, dtype=np.float64)
        if self._previous_odom is None:
            return pose.copy()
        try:
            increment = odometry_increment(self._previous_odom, self._frame(index).odom_pose)
            carried = se2.compose(torch.as_tensor(pose), torch.as_tensor(increment)).numpy()
        except Exception:  # noqa: BLE001 - the frame itself is unusable: stay where the estimate is
            return pose.copy()
        return carried if np.isfinite(carried).all() else pose.copy()

    def _frame(self, index: int) -> Frame:
        if not 0 <= int(index) < len(self.log):
            raise IndexError(f"frame {index} is outside the log's {len(self.log)} frames")
        return self.log[int(index)]

    def _record(
        self, index: int, frame: Frame, estimate: Estimate | None, t0: float, load_s: float = 0.0
    ) -> FrameResult | None:
        self.index = int(index)
        self._previous_odom = np.asarray(frame.odom_pose, dtype=np.float64)
        if estimate is None:
            self.last = None
            return None
        timings = {key: 0.0 for key in TIMING_KEYS}
        timings.update(estimate.timings_s)
        timings["load"] = load_s
        timings["total"] = time.perf_counter() - t0
        crop = estimate.crop_center_local_xy
        self.last = FrameResult(
            index=self.index,
            timestamp_s=float(frame.timestamp_s),
            pose_utm=np.array([*self.geomap.local_to_utm(estimate.pose_local[:2]), estimate.pose_local[2]]),
            covariance=np.asarray(estimate.covariance, dtype=np.float64),
            ess=float(estimate.ess),
            alpha=estimate.alpha,
            sigma2=estimate.sigma2,
            crop_center_utm=None if crop is None else self.geomap.local_to_utm(crop),
            aerial_computed=estimate.aerial_computed,
            gt_pose_utm=None if frame.gt_pose_utm is None else np.asarray(frame.gt_pose_utm, dtype=np.float64),
            odom_pose=self._previous_odom,
            timings_s=timings,
            step_info=estimate.step_info,
            particles=estimate.particles,
            observation=estimate.observation,
        )
        return self.last


def run_localization(
    log: Log,
    geomap: GeoMap,
    localizer: Localizer,
    init_pose_utm: np.ndarray | Callable[[RunStepper], FrameResult | None],
    *,
    csv_path: Path | str | None = None,
    start: int = 0,
    stop: int | None = None,
) -> Iterator[FrameResult]:
    """Run a localizer over a log, one `FrameResult` per frame it has an estimate for.

    Args:
        log: the recording (random access; frames are read once each, in order).
        geomap: the orthophoto (its `origin_utm` defines the map-local frame).
        localizer: the method, fresh (its `start` is called on the first frame).
        init_pose_utm: (3,) float64 pose (easting, northing, θ) at frame `start`; or a function that
            starts the given `RunStepper` itself at frame `start` or later (global initialisation:
            `global_init.start_global`) and returns that frame's result.
        csv_path: when given, the trajectory CSV to write (created or overwritten; one flushed row
            per yielded result).
        start, stop: the frame range (Python slice semantics, `stop=None`: to the end).

    Yields:
        `FrameResult`s in frame order.

    Raises:
        ValueError: the range is empty or the initial pose is outside the map.
    """
    indices = range(len(log))[start:stop]
    if len(indices) == 0:
        raise ValueError(f"frame range [{start}:{stop}] of a log of {len(log)} frames is empty")
    stepper = RunStepper(log, geomap, localizer)
    writer = TrajectoryCsvWriter(csv_path) if csv_path is not None else None
    try:
        if callable(init_pose_utm):
            result = init_pose_utm(stepper)
        else:
            result = stepper.start(indices[0], init_pose_utm)
        while True:
            if result is not None:
                if writer is not None:
                    writer.write(result)
                yield result
            if stepper.index is None or stepper.index >= indices[-1]:
                break
            result = stepper.step()
    finally:
        if writer is not None:
            writer.close()


class TrajectoryCsvWriter:
    """Writes `FrameResult`s to the trajectory CSV (`CSV_COLUMNS`) as they come, flushing every row.

    Floats are written with `repr`, which reads back exactly (`bevpf_core.evaluation.read_csv`).
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w", encoding="utf-8")
        self._file.write(",".join(CSV_COLUMNS) + "\n")
        self._file.flush()
        self.rows = 0

    def write(self, result: FrameResult) -> None:
        self._file.write(",".join(repr(v) for v in result.csv_row()) + "\n")
        self._file.flush()
        self.rows += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> TrajectoryCsvWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------- init


def parse_init(text: str) -> InitSpec:
    """`--init` text → "gt", "global" or an (x, y, θ) tuple (UTM metres, radians).

    Raises:
        ValueError: anything else, naming the argument.
    """
    value = text.strip()
    if value in ("gt", "global"):
        return value  # type: ignore[return-value]
    parts = value.split(",")
    try:
        numbers = tuple(float(p) for p in parts)
    except ValueError:
        numbers = ()
    if len(numbers) != 3 or not all(math.isfinite(v) for v in numbers):
        raise ValueError(
            f"--init {text!r}: expected 'gt', 'global' or 'x,y,theta' (UTM easting and northing in metres, "
            "heading in radians counter-clockwise from east), e.g. --init 603061.1,4478917.6,-2.12"
        )
    return numbers  # type: ignore[return-value]


def resolve_init_pose(init: InitSpec, first_frame: Frame) -> np.ndarray:
    """The initial pose (3,) float64 in UTM for an `InitSpec`.

    Raises:
        ValueError: "gt" without ground truth at the first frame; "global" (no pose: see `localize`).
    """
    if init == "global":
        raise ValueError("--init global has no initial pose: the filter is started by a global search")
    if init == "gt":
        if first_frame.gt_pose_utm is None:
            raise ValueError(
                f"--init gt: the log has no ground truth at its first frame (t = {first_frame.timestamp_s:.3f} s); "
                "give the start pose as --init x,y,theta"
            )
        return np.asarray(first_frame.gt_pose_utm, dtype=np.float64).copy()
    return np.asarray(init, dtype=np.float64)


# ---------------------------------------------------------------------------------------- a whole run


@dataclass(frozen=True)
class RunSpec:
    """What a run needs besides the `BevpfConfig` (saved as `run.yaml` beside the resolved config).

    Attributes:
        log_path: the recording.
        model_path: the network checkpoint (`bevpf_core.training.checkpoint` format); required for the
            "bevpf" and "retrieval" methods.
        method: "bevpf", "dead_reckoning", "retrieval" or "gps".
        init: "gt" (the first frame's ground truth), "global" (a search over the whole map from the
            first `global_init.frames` frames, no pose known) or (x, y, θ) in UTM metres / radians.
        device: where the network and the particles live ("cpu", "cuda", "cuda:1", …).
        seed: seed of the filter's generator.
        aerial_cache: "reuse" (features reused while the cloud stays inside the crop) or "per_frame".
        start, stop: frame range (slice semantics).
        recovery: lost-track detection and recovery (`config.recovery`; BEV-Patch-PF only).
    """

    log_path: Path
    model_path: Path | None = None
    method: Method = "bevpf"
    init: InitSpec = "gt"
    device: str = "cpu"
    seed: int = 0
    aerial_cache: CachePolicy = "reuse"
    start: int = 0
    stop: int | None = None
    recovery: bool = False

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["log_path"] = str(self.log_path)
        data["model_path"] = None if self.model_path is None else str(self.model_path)
        data["init"] = self.init if isinstance(self.init, str) else [float(v) for v in self.init]
        return data


@dataclass(frozen=True, eq=False)
class RunSummary:
    """The outcome of `localize`.

    Attributes:
        out_dir: the run folder.
        csv_path, plot_path, config_path, summary_path: the files written (plot None without matplotlib output).
        frames: frames processed; rows: CSV rows written.
        ate: ATE of the estimate against the log's ground truth (`AteResult`), or None without it.
        ate_dead_reckoning: the same for dead reckoning from the same start pose, or None.
        timings_median_ms: median milliseconds per stage over the frames.
        cache: the aerial feature cache's counters, or None without an aerial model.
    """

    out_dir: Path
    csv_path: Path
    plot_path: Path | None
    config_path: Path
    summary_path: Path
    frames: int
    rows: int
    ate: Any
    ate_dead_reckoning: Any
    timings_median_ms: dict[str, float]
    cache: CacheStats | None


def _open_map(config: BevpfConfig, log: Log) -> GeoMap:
    geomap = GeoMap.from_config(config.map)
    epsg = log.metadata.get("utm_epsg")
    if epsg is not None and int(epsg) != geomap.epsg:
        raise ValueError(
            f"the log is in EPSG:{epsg} (its sidecar / GPS) but the map {config.map.path} is in EPSG:{geomap.epsg}"
        )
    return geomap


INFERENCE_MODEL_KEYS = ("score_normalization", "score_memory_budget_mib")
"""The keys of the config's model section that apply to a loaded network: the rest is its checkpoint's."""


def check_model_overrides(overrides: Sequence[str]) -> None:
    """Refuse `--set` overrides of the network's architecture before they are silently lost.

    A loaded network keeps its checkpoint's architecture (`with_inference_settings`): of the config's
    model section only `INFERENCE_MODEL_KEYS` take effect, so any other ``model.*`` key is an error.

    Args:
        overrides: ``KEY=VALUE`` items, as given to `--set`.

    Raises:
        ConfigError: an item of a ``model.*`` key outside `INFERENCE_MODEL_KEYS` (the item named).
    """
    for item in overrides:
        key = item.partition("=")[0].strip()
        if key.startswith("model.") and key.removeprefix("model.") not in INFERENCE_MODEL_KEYS:
            raise ConfigError(f"--set {item!r}: the architecture comes from the checkpoint; only "
                              + ", ".join(f"model.{k}" for k in INFERENCE_MODEL_KEYS) + " may be set")


def with_inference_settings(net: Any, config: BevpfConfig) -> BevpfConfig:
    """Give a loaded network the config's inference-only model settings (`INFERENCE_MODEL_KEYS`).

    The architecture is the checkpoint's: every other key of `config.model` is ignored.

    Args:
        net: the network (`BevPatchNet`); its `config` is replaced.
        config: the run's config.

    Returns:
        `config` with the network's model section.
    """
    net.config = net.config.model_copy(update={key: getattr(config.model, key) for key in INFERENCE_MODEL_KEYS})
    return config.model_copy(update={"model": net.config})


def load_network(model_path: Path | str, config: BevpfConfig, device: str = "cpu") -> tuple[Any, BevpfConfig]:
    """Load a checkpoint (training state or weights export) to run with `config`: the architecture is
    the checkpoint's, the config's inference-only settings apply (`with_inference_settings`).

    Args:
        model_path: the checkpoint.
        config: the run's config.
        device: where the network runs.

    Returns:
        The network (`BevPatchNet`, eval mode) and `config` with its model section.

    Raises:
        FileNotFoundError: no such checkpoint. CheckpointError: not a bevpf checkpoint.
    """
    from bevpf_core.training.checkpoint import load_checkpoint

    path = Path(model_path)
    if not path.is_file():
        raise FileNotFoundError(f"--model {path}: no such checkpoint")
    net, _ = load_checkpoint(path, device)
    return net.eval(), with_inference_settings(net, config)


def build_localizer(
    spec: RunSpec,
    config: BevpfConfig,
    geomap: GeoMap,
    net: Any | None,
    *,
    map_features: Any | None = None,
    map_tiles: Any | None = None,
) -> tuple[Localizer, Any]:
    """The localizer of a run and its observation model (None for the non-filter methods).

    Args:
        spec: the run (method, device, seed, cache policy, recovery).
        config: the filter, recovery and global_init sections are used.
        geomap: the map.
        net: the network for "bevpf" / "retrieval" (ignored otherwise).
        map_features: the whole map's aerial features (`global_init.encode_map_features`); when given,
            BEV-Patch-PF scores every particle on them instead of on a crop around the cloud (needed
            while the cloud spans far-apart modes: global initialisation, recovery).
        map_tiles: the map's `global_init.MapFeatureTiles` (not with `map_features`); when given,
            BEV-Patch-PF scores on crops as usual and a cloud too spread for one crop on wide windows
            of these tiles (`AerialFeatureCache(wide=map_tiles)`): global initialisation in a region.

    Raises:
        ValueError: an unknown method, no network for a network method, global initialisation or
            recovery asked of the retrieval PF, or both `map_features` and `map_tiles`.
    """
    from bevpf_core.localization.baselines import (
        DeadReckoningLocalizer,
        GpsLocalizer,
        RetrievalObservationModel,
    )
    from bevpf_core.localization.observation import LearnedObservationModel

    if spec.method == "dead_reckoning":
        return DeadReckoningLocalizer(), None
    if spec.method == "gps":
        return GpsLocalizer(geomap), None
    if spec.method not in ("bevpf", "retrieval"):
        raise ValueError(f"--method {spec.method!r}: expected one of {', '.join(METHODS)}")
    if net is None:
        raise ValueError(f"--method {spec.method} needs a trained network: give --model CKPT")
    generator = torch.Generator().manual_seed(int(spec.seed))
    if spec.method == "retrieval":
        if spec.recovery or spec.init == "global":
            raise ValueError("global initialisation and recovery are implemented for --method bevpf only")
        model = RetrievalObservationModel(net, geomap, device=spec.device, cache_policy=spec.aerial_cache)
        pf = ParticleFilter(config.filter, spec.device, observation_model=model)
        return ParticleFilterLocalizer(pf, model, generator), model
    cache: Any = None
    if map_features is not None and map_tiles is not None:
        raise ValueError("build_localizer: give the whole map's features or its tiles, not both")
    if map_features is not None:
        from bevpf_core.localization.global_init import MapFeatureCache

        cache = MapFeatureCache(map_features, geomap)
    elif map_tiles is not None:
        cache = AerialFeatureCache(net, geomap, device=spec.device, policy=spec.aerial_cache, wide=map_tiles)
    model = LearnedObservationModel(net, geomap, device=spec.device, cache=cache, cache_policy=spec.aerial_cache)
    if not spec.recovery:
        pf = ParticleFilter(config.filter, spec.device, observation_model=model)
        return ParticleFilterLocalizer(pf, model, generator), model
    from bevpf_core.localization.recovery import RecoveringLocalizer, ScoreTap

    tap = ScoreTap(model)
    pf = ParticleFilter(config.filter, spec.device, observation_model=tap)
    localizer = RecoveringLocalizer(
        pf, tap, generator, config.recovery, net=net, map_features=map_features, search=config.global_init
    )
    return localizer, model


def localize(
    spec: RunSpec,
    config: BevpfConfig,
    out_dir: Path | str,
    *,
    progress: bool = True,
    plot: bool = True,
    net: Any = None,
) -> RunSummary:
    """Run one method on one log and write the run folder.

    Writes to `out_dir`: ``trajectory.csv`` (incrementally, `CSV_COLUMNS`), ``config.yaml`` (the
    resolved `BevpfConfig`, with the checkpoint's model section), ``run.yaml`` (the `RunSpec`),
    ``trajectory.png`` (estimate, ground truth and dead reckoning on the orthophoto) and
    ``summary.json`` (frames, ATE, median timings, cache counters).

    Args:
        spec: the run.
        config: the resolved config (`map.path` must be set; `source` says how to read the log).
        out_dir: the run folder (created).
        progress: show a tqdm progress bar.
        plot: write the PNG.
        net: the network already loaded from `spec.model_path` on `spec.device` (`load_checkpoint`),
            for a caller that runs many runs with one checkpoint; None: loaded here.

    Returns:
        The `RunSummary`.

    Raises:
        FileNotFoundError: missing log, map or checkpoint.
        ValueError: a bad init, method or config (the message names the argument).
    """
    import yaml
    from tqdm import tqdm

    from bevpf_core.config.loader import save_config
    from bevpf_core.data.loginfo import open_log
    from bevpf_core.evaluation.metrics import ate
    from bevpf_core.evaluation.trajectory import Trajectory
    from bevpf_core.filter.dead_reckoning import dead_reckoning_utm

    log_path = Path(spec.log_path)
    if not log_path.exists():
        raise FileNotFoundError(f"--log {log_path}: no such recording")
    if spec.init == "global" and spec.method != "bevpf":
        raise ValueError(f"--init global needs --method bevpf (got {spec.method})")
    if spec.method not in ("bevpf", "retrieval"):
        net = None
    else:
        if spec.model_path is None:
            raise ValueError(f"--method {spec.method} needs a trained network: give --model CKPT")
        if not Path(spec.model_path).is_file():
            raise FileNotFoundError(f"--model {spec.model_path}: no such checkpoint")
        if net is None:
            net, config = load_network(spec.model_path, config, spec.device)
        else:
            config = with_inference_settings(net, config)

    # Odometry- and GPS-only methods read no images: logs without a depth stream are fine for them.
    log = open_log(log_path, config.source, require_depth=spec.method in ("bevpf", "retrieval"))
    geomap = _open_map(config, log)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config_path = save_config(config, out_dir / "config.yaml")
    (out_dir / "run.yaml").write_text(yaml.safe_dump(spec.to_dict(), sort_keys=False))

    first = range(len(log))[spec.start : spec.stop]
    if len(first) == 0:
        raise ValueError(f"frame range [{spec.start}:{spec.stop}] of {log_path} ({len(log)} frames) is empty")
    first_frame = log[first[0]]
    map_features = None
    if spec.init == "global" or (spec.recovery and config.recovery.action == "global"):
        from bevpf_core.localization.global_init import encode_map_features
        from bevpf_core.localization.search_region import check_whole_map

        west, south, east, north = geomap.bounds_utm
        try:  # a run searches the whole map; a region search is the console's (docs/console.md)
            check_whole_map((east - west) * (north - south) / 1e6)
        except ValueError as exc:
            what = "--init global" if spec.init == "global" else "recovery by global search"
            raise ValueError(f"{what} on {config.map.path}: {exc}; `bevpf run` searches whole maps only — start "
                             "from a pose (--init X,Y,THETA) or search a region in the console") from None

        map_features = encode_map_features(
            net, geomap, device=spec.device, tile_px=config.global_init.tile_px,
            overlap_px=config.global_init.overlap_px, progress=progress,
        )
    localizer, model = build_localizer(spec, config, geomap, net, map_features=map_features)
    global_search: list[Any] = []
    if spec.init == "global":
        from bevpf_core.localization.global_init import start_global

        def init(stepper: RunStepper) -> FrameResult | None:
            result, search = start_global(stepper, net, map_features, config.global_init, start=first[0])
            global_search.append(search)
            return result

        init_pose = None
    else:
        init_pose = resolve_init_pose(spec.init, first_frame)
        init_text = spec.init if isinstance(spec.init, str) else ",".join(f"{v:g}" for v in spec.init)
        _check_pose_in_map(init_pose, geomap, f"--init {init_text}: the initial pose")
        init = init_pose
    csv_path = out_dir / "trajectory.csv"
    results: list[FrameResult] = []
    bar = tqdm(total=len(first), desc=f"{spec.method} {log_path.name}", unit="frame", disable=not progress)
    try:
        for result in run_localization(log, geomap, localizer, init, csv_path=csv_path, start=spec.start, stop=spec.stop):
            results.append(result)
            bar.update(result.index - first[0] + 1 - bar.n)
            if result.step_info is not None:
                bar.set_postfix_str(f"ESS {result.ess:.0f}, {1e3 * result.timings_s['total']:.0f} ms")
    finally:
        bar.close()
        if hasattr(log, "close"):
            log.close()
    if not results:
        raise ValueError(f"--method {spec.method}: no estimate for any frame of {log_path} (no GPS fix?)")

    def trajectory(rows: list[FrameResult], poses: np.ndarray) -> Trajectory:
        return Trajectory(np.array([r.timestamp_s for r in rows]), poses[:, :2], poses[:, 2])

    estimate = trajectory(results, np.stack([r.pose_utm for r in results]))
    frames_gt = [r for r in results if r.gt_pose_utm is not None]
    ground_truth = trajectory(frames_gt, np.stack([r.gt_pose_utm for r in frames_gt])) if frames_gt else None
    # Dead reckoning from the start pose at the first frame, at the frames that have an estimate
    # (a method may skip frames: GPS without a fix).
    # A global start has no start pose: dead reckoning then starts from the ground truth where there is one.
    dr_start = init_pose if init_pose is not None else first_frame.gt_pose_utm
    dead = None
    if dr_start is not None:
        dr_utm = dead_reckoning_utm(dr_start, first_frame.odom_pose, np.stack([r.odom_pose for r in results]))
        dead = trajectory(results, dr_utm)
    ate_est = ate(estimate, ground_truth) if ground_truth is not None and len(ground_truth) >= 2 else None
    ate_dr = ate(dead, ground_truth) if ate_est is not None and dead is not None else None

    plot_path = None
    if plot:
        from bevpf_core.localization.plots import plot_run_on_map

        layers = {f"estimate ({spec.method})": estimate}
        if ground_truth is not None:
            layers["ground truth"] = ground_truth
        if spec.method != "dead_reckoning" and dead is not None:
            layers["dead reckoning"] = dead
        plot_path = plot_run_on_map(geomap, layers, out_dir / "trajectory.png", title=f"{log_path.name}: {spec.method}")

    timings = {
        key: 1e3 * statistics.median(r.timings_s[key] for r in results) for key in TIMING_KEYS
    }
    cache = getattr(getattr(model, "cache", None), "stats", None)
    summary = {
        "log": str(log_path),
        "method": spec.method,
        "frames": len(first),
        "rows": len(results),
        "init_pose_utm": None if init_pose is None else init_pose.tolist(),
        "global_init": None
        if not global_search
        else {"frames": config.global_init.frames, "start_frame": results[0].index,
              "modes": [{"pose_utm": [*geomap.local_to_utm(m.pose_local[:2]).tolist(), float(m.pose_local[2])],
                         "score": m.score, "z": m.z} for m in global_search[0].modes],
              "timings_s": global_search[0].timings_s},
        "recovery_events": [e.to_dict() for e in getattr(localizer, "events", [])],
        "ate": None if ate_est is None else ate_est.to_dict(),
        "ate_dead_reckoning": None if ate_dr is None else ate_dr.to_dict(),
        "timings_median_ms": timings,
        "aerial_cache": None
        if cache is None
        else {"policy": spec.aerial_cache, "requests": cache.requests, "computed": cache.computed,
              "reuse_rate": cache.reuse_rate},
        "threads": torch.get_num_threads(),
        "device": spec.device,
    }
    summary_path = out_dir / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2))
    return RunSummary(
        out_dir=out_dir,
        csv_path=csv_path,
        plot_path=plot_path,
        config_path=config_path,
        summary_path=summary_path,
        frames=len(first),
        rows=len(results),
        ate=ate_est,
        ate_dead_reckoning=ate_dr,
        timings_median_ms=timings,
        cache=cache,
    )

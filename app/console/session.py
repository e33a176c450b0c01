"""The console's session runtime: one worker thread owns the filter; everyone else sends commands.

`ConsoleSession` holds a `RunStepper` (the same engine as `bevpf run`), the particle-filter localizer,
its observation model and every tensor they carry. Only its worker thread touches them. GUI
callbacks and REST handlers `submit(command)` — a frozen dataclass below — and get a
`concurrent.futures.Future` that resolves to the `SessionSnapshot` after the command (or to the
command's exception); they read the latest state with `snapshot()`, an immutable `SessionSnapshot`
that the worker replaces atomically after every change, or `subscribe(callback)` to be called (on the
worker thread: keep callbacks quick, hand work off) with each new one.

Stepping back restores the exact earlier filter state: after every processed frame the worker keeps
the stepper's `StepperCheckpoint` (particles, generator state, aerial crop, result: references to
immutable objects, no copies). The last `history_limit` (2000) are kept. What that costs, measured
with `history_nbytes()` on the demo's route_06 (lite network, N = 128, "reuse" crops): 35 MiB for 301
frames = ~8 KiB per frame (generator state 5 KiB, particles 2 KiB, the result) + 1.1 MiB per distinct
aerial crop the frames reference (features, image, mask; 13 crops in 300 frames) + 1.1 MiB per BEV
observation, kept for the last `observation_keep` (16) frames only (older ones are recomputed from
their frame, deterministically, when stepping back to them) — about 130 MiB for 2000 frames. With the
"per_frame" aerial policy the crops of older frames are dropped too (that policy never reuses a crop,
so the next step is unchanged).

Playback runs at the log's own rate × `speed` (or as fast as the filter allows, with the achieved rate
in the snapshot). A parameter change applies from the next step and drops the kept states ahead of the
current frame (they were computed with the old parameters); `Rerun` restores the state before the
current frame and processes it again with the current parameters. A command that fails (a pose off
the map, an unknown parameter, stepping before initialising) raises through its Future and shows in
the next snapshot's `message` with `status == "error"`; the worker keeps running.

Convention:
    Poses in commands, snapshots and files are absolute UTM (easting, northing in metres, θ in radians
    counter-clockwise from east, wrapped to [-π, π)); the filter's tensors are map-local
    (UTM − `geomap.origin_utm`). Times are the log's stamps in seconds; `Seek.time_s` counts from the
    log's first frame.
"""

from __future__ import annotations

import dataclasses
import datetime
import io
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import numpy as np
import torch
import yaml
from pydantic import ValidationError

from bevpf_core.config.schema import BevpfConfig, FilterConfig
from bevpf_core.data.frame import Frame, Log
from bevpf_core.filter.dead_reckoning import dead_reckoning
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.runner import (
    CSV_COLUMNS,
    FrameResult,
    ParticleFilterLocalizer,
    RunSpec,
    RunStepper,
    StepperCheckpoint,
    build_localizer,
)

__all__ = [
    "COMMANDS",
    "CommandError",
    "ConsoleSession",
    "GlobalInit",
    "GlobalLocalise",
    "Initialise",
    "Interrupted",
    "InvalidCommand",
    "LoadLog",
    "NotAvailable",
    "NotReady",
    "Pause",
    "Play",
    "Rerun",
    "Reset",
    "ResetParams",
    "Seek",
    "SessionSnapshot",
    "SetParams",
    "SetSpeed",
    "StepBack",
    "StepForward",
    "TrackHistory",
    "load_network",
]

logger = logging.getLogger("bevpf.console")

MAX_SPEED = 100.0
"""Largest playback speed factor."""
MAX_EVENTS = 50
"""Recent events kept in the snapshot."""
GLOBAL_INIT_UNAVAILABLE = (
    "global localisation is not available yet: initialise with a pose (click and drag on the map, "
    "or POST /api/init with x, y, theta)"
)

# ------------------------------------------------------------------------------------------ commands


@dataclass(frozen=True)
class Initialise:
    """(Re)initialise the filter around a pose at the current frame (before the first step: the cursor frame).

    Attributes:
        pose_utm: (x, y, θ): UTM easting and northing in metres (the map's zone), heading in radians.
        sigma_xy_m: std of the particles' position spread; None: the parameters' `init_sigma_xy_m`.
        sigma_yaw_rad: std of their heading spread; None: `init_sigma_yaw_rad`.
    """

    pose_utm: tuple[float, float, float]
    sigma_xy_m: float | None = None
    sigma_yaw_rad: float | None = None


@dataclass(frozen=True)
class GlobalLocalise:
    """(Re)initialise the filter without a pose, from the global initialisation's particles."""


@dataclass(frozen=True)
class Reset:
    """Forget the filter state (uninitialised, at the current frame); the generator is reseeded."""


@dataclass(frozen=True)
class Play:
    """Step through the log at its own rate × the speed, until the end or `Pause`."""


@dataclass(frozen=True)
class Pause:
    """Stop playing (and stop a running seek)."""


@dataclass(frozen=True)
class StepForward:
    """Process the next frame."""


@dataclass(frozen=True)
class StepBack:
    """Return to the exact filter state at the previous frame."""


@dataclass(frozen=True)
class Seek:
    """Go to a frame, given by index or by time since the log's first frame (exactly one of the two).

    Backward: restores the kept state of that frame. Forward: restores the nearest kept state at or
    below the target that is ahead of the current frame, then steps (the snapshot's `progress` shows
    how far); the Future resolves when the target is reached. Before the filter is initialised, a seek
    only moves the cursor (the frame an `Initialise` will start at).

    Attributes:
        frame: the frame index, 0 … num_frames − 1.
        time_s: seconds since the log's first frame (the nearest frame is taken).
    """

    frame: int | None = None
    time_s: float | None = None


@dataclass(frozen=True)
class SetSpeed:
    """Set the playback speed factor (1 = the log's own rate; 0 < factor ≤ `MAX_SPEED`)."""

    factor: float


@dataclass(frozen=True)
class SetParams:
    """Change filter parameters (keys of `FilterConfig`), from the next step on.

    Attributes:
        values: key → value, validated against `FilterConfig` together with the current values
            (a read-only copy of the mapping given).
    """

    values: Mapping[str, Any]

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", MappingProxyType(dict(self.values)))


@dataclass(frozen=True)
class ResetParams:
    """Return to the filter parameters of the config files (from the next step on)."""


@dataclass(frozen=True)
class Rerun:
    """Process the current frame again, from the state before it, with the current parameters."""


@dataclass(frozen=True)
class LoadLog:
    """Open another log of the same map (a path under the data root, or relative to it); uninitialised."""

    path: str | Path


Command = (
    Initialise | GlobalLocalise | Reset | Play | Pause | StepForward | StepBack | Seek | SetSpeed | SetParams
    | ResetParams | Rerun | LoadLog
)
COMMANDS: tuple[type, ...] = (
    Initialise, GlobalLocalise, Reset, Play, Pause, StepForward, StepBack, Seek, SetSpeed, SetParams,
    ResetParams, Rerun, LoadLog,
)

GlobalInit = Callable[[Frame, FilterConfig, torch.Generator], ParticleSet]
"""A global initialisation: (frame, live filter parameters, the filter's generator) → map-local particles."""


class CommandError(Exception):
    """A command could not be carried out; the message says why (the worker keeps running)."""


class InvalidCommand(CommandError, ValueError):
    """The command's arguments are wrong (a value out of range, an unknown key, a path outside the data root)."""


class NotReady(CommandError, RuntimeError):
    """The command is not possible in the session's current state (e.g. stepping before initialising)."""


class NotAvailable(CommandError):
    """The command needs something this session does not have (e.g. global localisation)."""


class Interrupted(CommandError):
    """A seek was stopped by another command before it reached its target."""


# ----------------------------------------------------------------------------------------- snapshots


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class TrackHistory:
    """The processed frames up to the current one (the contiguous run that ends there), host numpy.

    Arrays are read-only; M rows, one per frame, in frame order.

    Attributes:
        frame: (M,) int64 frame indices.
        t: (M,) float64 stamps, seconds (the log's clock).
        est_utm: (M, 3) estimate (x, y, θ) in UTM.
        gt_utm: (M, 3) ground truth, NaN rows where the log has none.
        odom_utm: (M, 3) dead reckoning: the odometry anchored at the current initialisation
            (its pose, or the estimate at that frame after a global initialisation).
        gps_utm: (M, 2) GPS fixes, NaN rows where none.
        ess: (M,) effective sample size after the update.
        alpha: (M,) likelihood attenuation α (NaN where no observation was applied).
        sigma2: (M,) frame uncertainty σ² (NaN where none).
        error_m: (M,) ‖estimate − ground truth‖ in the plane, NaN without ground truth.
        csv: (M, len(CSV_COLUMNS)) the trajectory rows in `runner.CSV_COLUMNS` order.
    """

    frame: np.ndarray
    t: np.ndarray
    est_utm: np.ndarray
    gt_utm: np.ndarray
    odom_utm: np.ndarray
    gps_utm: np.ndarray
    ess: np.ndarray
    alpha: np.ndarray
    sigma2: np.ndarray
    error_m: np.ndarray
    csv: np.ndarray

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @classmethod
    def empty(cls) -> TrackHistory:
        def z(*shape: int) -> np.ndarray:
            return _frozen(np.zeros((0, *shape), dtype=np.float64))

        return cls(
            frame=_frozen(np.zeros(0, dtype=np.int64)), t=z(), est_utm=z(3), gt_utm=z(3), odom_utm=z(3),
            gps_utm=z(2), ess=z(), alpha=z(), sigma2=z(), error_m=z(), csv=z(len(CSV_COLUMNS)),
        )


Status = Literal["idle", "ready", "playing", "at_end", "error"]


@dataclass(frozen=True, eq=False)
class SessionSnapshot:
    """The session's state after one change (immutable; replaced, never modified).

    Attributes:
        version: increases by one with every snapshot.
        log_name, log_path: the open log.
        num_frames: frames in the log.
        frame_index: the last processed frame, None before initialisation.
        timestamp_s: the stamp of `frame` (seconds, the log's clock).
        playing: playback is running.
        speed: the playback speed factor.
        params: the live filter parameters (a copy owned by this and later snapshots: do not modify).
        config_params: the filter parameters of the config files.
        result: the current frame's `FrameResult` (estimate, particles, observation), or None.
        frame: the current frame (before initialisation: the cursor frame, `frame.index`), or None.
        aerial: the aerial features the current frame was scored on, or None.
        history: the processed frames up to the current one.
        status: "idle" (not initialised), "ready", "playing", "at_end", or "error" right after a
            command or a playback step failed (the message says what; the next change clears it).
        message: the last event or error, or None.
        events: recent operator and recovery events, oldest first.
        progress: (done, total) frames of a running forward seek, or None.
        achieved_rate_hz: frames per second over the last steps of playback, or None.
        log_rate_hz: the log's own frame rate (median over its stamps), or None with one frame.
        init_frame: the frame the current initialisation started at, or None.
        earliest_frame: the earliest frame whose state is still kept (step back reaches it), or None.
        cursor_frame: the frame an `Initialise` starts at (the current frame once initialised).
        log_start_s: the stamp of the log's first frame (`Seek.time_s` counts from it).
    """

    version: int
    log_name: str
    log_path: str
    num_frames: int
    frame_index: int | None
    timestamp_s: float | None
    playing: bool
    speed: float
    params: FilterConfig
    config_params: FilterConfig
    result: FrameResult | None
    frame: Frame | None
    aerial: Any
    history: TrackHistory
    status: Status
    message: str | None
    events: tuple[str, ...]
    progress: tuple[int, int] | None = None
    achieved_rate_hz: float | None = None
    log_rate_hz: float | None = None
    init_frame: int | None = None
    earliest_frame: int | None = None
    cursor_frame: int = 0
    log_start_s: float = 0.0


# ------------------------------------------------------------------------------------------ internals


@dataclass(frozen=True)
class _Init:
    """How the current chain of frames was started."""

    frame: int
    kind: Literal["pose", "global"]
    anchor_utm: np.ndarray  # (3,) dead reckoning's anchor: the pose, or the first estimate (global)
    sigma_xy_m: float | None = None
    sigma_yaw_rad: float | None = None


@dataclass(frozen=True)
class _Kept:
    """A kept state: the stepper's checkpoint after a frame, and the initialisation it descends from."""

    checkpoint: StepperCheckpoint
    init: _Init


@dataclass
class _SeekJob:
    target: int
    start: int
    future: Future


class _Rows:
    """Per-frame rows of everything the history and the CSV need (index = frame)."""

    def __init__(self, n: int) -> None:
        self.valid = np.zeros(n, dtype=bool)
        self.csv = np.full((n, len(CSV_COLUMNS)), np.nan)
        self.gt = np.full((n, 3), np.nan)
        self.odom = np.full((n, 3), np.nan)
        self.gps = np.full((n, 2), np.nan)

    def write(self, result: FrameResult, frame: Frame) -> None:
        k = result.index
        self.csv[k] = result.csv_row()
        self.gt[k] = np.nan if result.gt_pose_utm is None else result.gt_pose_utm
        self.odom[k] = result.odom_pose
        self.gps[k] = np.nan if frame.gps is None else frame.gps.xy_utm
        self.valid[k] = True

    def run_start(self, k: int) -> int:
        """First index of the run of valid rows that ends at k."""
        invalid = np.flatnonzero(~self.valid[: k + 1])
        return 0 if invalid.size == 0 else int(invalid[-1]) + 1


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def _format_validation(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        if e["type"] == "extra_forbidden":
            parts.append(f"unknown parameter '{key}' (known: {', '.join(FilterConfig.model_fields)})")
        else:
            parts.append(f"parameter '{key}': {e['msg']} (got {e.get('input')!r})")
    return "; ".join(parts)


def _nbytes(roots: list[Any]) -> int:
    """Bytes of the distinct tensors and arrays reachable from `roots` through dataclass fields and containers."""
    seen: set[int] = set()
    total = 0
    stack = [(root, 0) for root in roots]
    while stack:
        obj, depth = stack.pop()
        if obj is None or depth > 8:
            continue
        if isinstance(obj, torch.Tensor):
            key = obj.untyped_storage().data_ptr()
            if key not in seen:
                seen.add(key)
                total += obj.untyped_storage().nbytes()
        elif isinstance(obj, np.ndarray):
            base = obj if obj.base is None else obj.base
            if id(base) not in seen and isinstance(base, np.ndarray):
                seen.add(id(base))
                total += base.nbytes
        elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            stack.extend((getattr(obj, f.name), depth + 1) for f in dataclasses.fields(obj))
        elif isinstance(obj, (list, tuple)):
            stack.extend((item, depth + 1) for item in obj)
        elif isinstance(obj, Mapping):
            stack.extend((item, depth + 1) for item in obj.values())
    return total


def load_network(model_path: Path | str, config: BevpfConfig, device: str = "cpu") -> tuple[Any, BevpfConfig]:
    """Load a checkpoint as `localize` does: the architecture is the checkpoint's, the config's
    inference-only settings (`score_normalization`, `score_memory_budget_mib`) apply.

    Returns:
        The network (`BevPatchNet`, eval mode) and the config with the checkpoint's model section.

    Raises:
        FileNotFoundError: no such checkpoint. ValueError: not a bevpf checkpoint.
    """
    from bevpf_core.training.checkpoint import load_checkpoint

    path = Path(model_path)
    if not path.is_file():
        raise FileNotFoundError(f"--model {path}: no such checkpoint")
    net, _ = load_checkpoint(path, device)
    net.config = net.config.model_copy(
        update={
            "score_normalization": config.model.score_normalization,
            "score_memory_budget_mib": config.model.score_memory_budget_mib,
        }
    )
    return net.eval(), config.model_copy(update={"model": net.config})


_STOP = object()
_DEFERRED = object()

# Commands that leave a running seek / playback alone; every other command stops them first.
_KEEPS_SEEK = (SetParams, ResetParams, SetSpeed)
_KEEPS_PLAYING = (Initialise, GlobalLocalise, Rerun, SetParams, ResetParams, SetSpeed, Play)


# ------------------------------------------------------------------------------------------- session


class ConsoleSession:
    """The runtime behind the console: a log, the map, the filter, on one worker thread.

    Args:
        config: the resolved config (`map.path` set; `filter` is where the parameters start and what
            `ResetParams` returns to; `source` says how to read logs).
        log_path: the log to open first.
        net: the trained network (`BevPatchNet`) for "bevpf" / "retrieval" (see `load_network`).
        method: "bevpf" (the learned BEV-patch observation model) or "retrieval".
        device: where the network and the particles live.
        seed: seed of the filter's generator (reseeded by `Reset` and `LoadLog`).
        aerial_cache: "reuse" or "per_frame" (`bevpf_core.localization.feature_cache`).
        data_root: the folder `LoadLog` and `list_logs` may use (None: no other log can be opened).
        history_limit: kept states for stepping back (the oldest are dropped first).
        observation_keep: kept frames that also keep their BEV observation (older ones recompute it).
        global_init: the global initialisation `GlobalLocalise` uses, or None (then it is refused).

    Attributes:
        config, geomap, net, model: static for the session's life (`model`: the observation model,
            e.g. `LearnedObservationModel`; read its tensors only through snapshots).

    Raises:
        FileNotFoundError: no such log or map. ValueError: a bad method, a log not on the map.
    """

    def __init__(
        self,
        config: BevpfConfig,
        log_path: Path | str,
        *,
        net: Any = None,
        method: Literal["bevpf", "retrieval"] = "bevpf",
        device: str = "cpu",
        seed: int = 0,
        aerial_cache: Literal["reuse", "per_frame"] = "reuse",
        data_root: Path | str | None = None,
        history_limit: int = 2000,
        observation_keep: int = 16,
        global_init: GlobalInit | None = None,
    ) -> None:
        if method not in ("bevpf", "retrieval"):
            raise ValueError(f"the console runs the particle filter: method must be 'bevpf' or 'retrieval', got {method!r}")
        if history_limit < 2 or observation_keep < 1:
            raise ValueError(f"history_limit must be ≥ 2 and observation_keep ≥ 1, got {history_limit}, {observation_keep}")
        if config.map.path is None:
            raise ValueError("the config has no map: set map.path (--map)")
        self.config = config
        self.net = net
        self.method = method
        self.device = str(device)
        self.seed = int(seed)
        self.aerial_cache = aerial_cache
        self.data_root = None if data_root is None else Path(data_root).resolve()
        self.history_limit = int(history_limit)
        self.observation_keep = int(observation_keep)
        self.geomap = GeoMap.from_config(config.map)
        spec = RunSpec(log_path=Path(log_path), method=method, device=self.device, seed=self.seed,
                       aerial_cache=aerial_cache)
        localizer, self.model = build_localizer(spec, config, self.geomap, net)
        assert isinstance(localizer, ParticleFilterLocalizer)
        self._localizer = localizer
        self._global_init = global_init
        self._params = config.filter.model_copy(deep=True)
        self._params_view = self._params.model_copy(deep=True)
        self._config_params = config.filter.model_copy(deep=True)
        self._log: Log = self._open_log(Path(log_path))
        self._log_path = Path(log_path)

        self._queue: queue.Queue = queue.Queue()
        self._subscribers: list[Callable[[SessionSnapshot], None]] = []
        self._subscribers_lock = threading.Lock()
        self._closed = False
        self._version = 0
        self._events: deque[str] = deque(maxlen=MAX_EVENTS)
        self._speed = 1.0
        self._playing = False
        self._play_anchor: tuple[float, float] = (0.0, 0.0)  # (wall clock, log stamp)
        self._play_times: deque[float] = deque(maxlen=20)
        self._seek: _SeekJob | None = None
        self._frame_cache: tuple[int, Frame] | None = None
        self._observed: tuple[int, FrameResult] | None = None
        self._fresh_log_state()
        self._snapshot = self._build_snapshot(message=f"opened {self._log_path.name} ({len(self._log)} frames)")
        self._thread = threading.Thread(target=self._run, name="bevpf-console-session", daemon=True)
        self._thread.start()

    @classmethod
    def open(
        cls,
        config: BevpfConfig,
        log_path: Path | str,
        model_path: Path | str,
        **kwargs: Any,
    ) -> ConsoleSession:
        """Load the checkpoint (`load_network`) and start a session on it (keyword arguments as `__init__`)."""
        net, config = load_network(model_path, config, kwargs.get("device", "cpu"))
        return cls(config, log_path, net=net, **kwargs)

    # -- the public, thread-safe interface ---------------------------------------------------------

    def submit(self, command: Command) -> Future:
        """Queue a command for the worker.

        Returns:
            A Future resolving to the `SessionSnapshot` after the command, or raising its error
            (`CommandError` subclasses, or the library's `ValueError` naming what was wrong).

        Raises:
            TypeError: not a command. RuntimeError: the session is closed.
        """
        if not isinstance(command, COMMANDS):
            raise TypeError(f"not a console command: {command!r}")
        if self._closed:
            raise RuntimeError("the console session is closed")
        future: Future = Future()
        future.set_running_or_notify_cancel()  # only the worker completes it: callers cannot cancel it
        self._queue.put((command, future))
        return future

    @property
    def worker_alive(self) -> bool:
        """The worker thread is running (False after `close`, or if it died)."""
        return self._thread.is_alive()

    @property
    def global_localise_available(self) -> bool:
        """`GlobalLocalise` has a global initialisation to call."""
        return self._global_init is not None

    def snapshot(self) -> SessionSnapshot:
        """The latest snapshot (immutable; a new object after every change)."""
        return self._snapshot

    def subscribe(self, callback: Callable[[SessionSnapshot], None]) -> Callable[[], None]:
        """Call `callback(snapshot)` on the worker thread after every new snapshot; returns the unsubscriber."""
        with self._subscribers_lock:
            self._subscribers.append(callback)

        def unsubscribe() -> None:
            with self._subscribers_lock:
                if callback in self._subscribers:
                    self._subscribers.remove(callback)

        return unsubscribe

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the worker (after the command it is running), fail queued commands, close the log."""
        if self._closed:
            return
        self._closed = True
        self._queue.put((_STOP, None))
        self._thread.join(timeout_s)
        while True:
            try:
                command, future = self._queue.get_nowait()
            except queue.Empty:
                break
            if future is not None and not future.done():
                future.set_exception(RuntimeError("the console session closed before the command ran"))
        if hasattr(self._log, "close"):
            self._log.close()

    def __enter__(self) -> ConsoleSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def list_logs(self, max_entries: int = 500) -> list[dict[str, Any]]:
        """The recordings below the data root (empty without one), for `LoadLog`.

        A recording is a ROS 2 bag folder (with `metadata.yaml`), a `.bag` / `.mcap` file, or for the
        TartanDrive source kinds a folder of that layout. Each entry: `path` (relative to the data
        root), `name`, `kind`, `size_bytes`, and the sidecar's `split` / `route` where present.
        """
        if self.data_root is None or not self.data_root.is_dir():
            return []
        from bevpf_core.data.rosbag_reader import BagError, read_sidecar

        kind = self.config.source.kind
        entries: list[dict[str, Any]] = []

        def add(path: Path, what: str) -> None:
            size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size
            entry: dict[str, Any] = {"path": str(path.relative_to(self.data_root)), "name": path.name, "kind": what,
                                     "size_bytes": int(size)}
            try:
                sidecar = read_sidecar(path) or {}
            except BagError:
                sidecar = {}
            for key in ("split", "route"):
                if key in sidecar:
                    entry[key] = sidecar[key]
            entries.append(entry)

        def walk(folder: Path, depth: int) -> None:
            if depth > 4 or len(entries) >= max_entries:
                return
            for child in sorted(folder.iterdir()):
                if len(entries) >= max_entries or child.name.startswith("."):
                    continue
                if child.is_dir():
                    if kind == "rosbag" and (child / "metadata.yaml").is_file():
                        add(child, "ros2 bag")
                    elif kind == "tartandrive_scene" and (child / "odom.csv").is_file():
                        add(child, "tartandrive scene")
                    elif kind == "tartandrive_kitti" and (child / "image_left_color").is_dir():
                        add(child, "tartandrive kitti")
                    else:
                        walk(child, depth + 1)
                elif kind == "rosbag" and child.suffix in (".bag", ".mcap"):
                    add(child, "ros1 bag" if child.suffix == ".bag" else "mcap")

        walk(self.data_root, 0)
        return entries

    def trajectory_csv(self, snapshot: SessionSnapshot | None = None) -> str:
        """The trajectory up to the snapshot's frame as CSV in `runner.CSV_COLUMNS` (as `bevpf run` writes it)."""
        snap = snapshot or self.snapshot()
        out = io.StringIO()
        out.write(",".join(CSV_COLUMNS) + "\n")
        for row in snap.history.csv:
            out.write(",".join(repr(float(v)) for v in row) + "\n")
        return out.getvalue()

    def params_yaml(self, snapshot: SessionSnapshot | None = None) -> str:
        """The live parameters as a complete `configs/filter/` YAML file (load it with `--set` or as the filter config)."""
        snap = snapshot or self.snapshot()
        changed = [k for k in FilterConfig.model_fields if getattr(snap.params, k) != getattr(snap.config_params, k)]
        header = (
            "# Filter parameters exported from the bevpf console "
            f"({datetime.datetime.now(datetime.UTC).strftime('%Y-%m-%d %H:%M:%S UTC')}).\n"
            f"# Log: {snap.log_path}\n"
            f"# Changed from the config: {', '.join(changed) if changed else 'none'}\n"
        )
        return header + yaml.safe_dump(snap.params.model_dump(mode="json"), sort_keys=False)

    def history_nbytes(self) -> int:
        """Bytes held by the kept states (distinct tensors and arrays; shared crops counted once).

        Read from another thread this is an estimate of a moving target; it never modifies anything.
        """
        kept = list(self._kept.values())
        return _nbytes([k.checkpoint for k in kept])

    def report_markdown(self, snapshot: SessionSnapshot | None = None) -> str:
        """The session report: log, frames, ATE so far against ground truth and dead reckoning, parameters, events."""
        snap = snapshot or self.snapshot()
        h = snap.history
        now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
        lines = [
            "# bevpf console session report",
            "",
            f"- Generated: {now}",
            f"- Log: `{snap.log_path}` ({snap.num_frames} frames"
            + (f", {snap.log_rate_hz:.2f} Hz" if snap.log_rate_hz else "") + ")",
            f"- Map: `{self.config.map.path}` ({self.geomap.zone}, {self.geomap.res_m_per_px:.2f} m/px)",
            f"- Method: {self.method}; device {self.device}; seed {self.seed}; aerial crops: {self.aerial_cache}",
        ]
        if snap.frame_index is None:
            lines.append("- State: not initialised")
        else:
            lines.append(
                f"- Frames in the trajectory: {len(h)} (frames {int(h.frame[0])}–{int(h.frame[-1])}); "
                f"current frame {snap.frame_index}, initialised at frame {snap.init_frame}"
            )
        lines += ["", "## Accuracy so far", ""]
        has_gt = np.isfinite(h.gt_utm[:, 0]) if len(h) else np.zeros(0, dtype=bool)
        if not has_gt.any():
            lines.append("No ground truth at the processed frames: no ATE.")
        else:
            from bevpf_core.evaluation.metrics import AteResult

            lines += [
                "ATE without alignment over the frames with ground truth (position RMSE; heading RMSE).",
                "",
                "| trajectory | poses | ATE (m) | mean (m) | max (m) | heading RMSE (deg) |",
                "|---|---|---|---|---|---|",
            ]
            for name, poses in (("estimate", h.est_utm), ("dead reckoning", h.odom_utm)):
                err = np.hypot(*(poses[has_gt, :2] - h.gt_utm[has_gt, :2]).T)
                heading = _wrap(poses[has_gt, 2] - h.gt_utm[has_gt, 2])
                a = AteResult.from_errors(h.t[has_gt], err, heading)
                lines.append(
                    f"| {name} | {a.n} | {a.rmse_m:.3f} | {a.mean_m:.3f} | {a.max_m:.3f} | {a.heading_rmse_deg:.2f} |"
                )
        lines += ["", "## Filter parameters", "", "| parameter | live | config |", "|---|---|---|"]
        for key in FilterConfig.model_fields:
            live, conf = getattr(snap.params, key), getattr(snap.config_params, key)
            mark = " **(changed)**" if live != conf else ""
            lines.append(f"| {key} | {live}{mark} | {conf} |")
        lines += ["", "## Events", ""]
        lines += [f"- {e}" for e in snap.events] or ["- none"]
        if snap.earliest_frame is not None:
            lines += [
                "",
                "## Step-back history",
                "",
                f"States kept from frame {snap.earliest_frame} (at most {self.history_limit}); "
                f"{self.history_nbytes() / 2**20:.1f} MiB.",
            ]
        return "\n".join(lines) + "\n"

    # -- the worker --------------------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            timeout = self._wait_s()
            try:
                item = self._queue.get(timeout=timeout) if timeout is None or timeout > 0 else self._queue.get_nowait()
            except queue.Empty:
                item = None
            if item is not None:
                command, future = item
                if command is _STOP:
                    self._cancel_background("the session closed")
                    return
                self._execute(command, future)
                continue
            try:
                if self._seek is not None:
                    self._advance_seek()
                elif self._playing:
                    self._advance_play()
            except Exception as exc:  # a broken frame, a failing network: stop, report, keep serving
                logger.exception("console: a %s step failed", "seek" if self._seek else "playback")
                if self._playing:
                    self._stop_playing("failed")
                job, self._seek = self._seek, None
                text = f"frame {self._next_index()}: {type(exc).__name__}: {exc}"
                self._add_event(f"stopped: {text}")
                self._publish(message=text, error=True)
                if job is not None and not job.future.done():
                    job.future.set_exception(exc)

    def _wait_s(self) -> float | None:
        """How long the worker may wait for a command: None (no background work), 0, or until the next frame is due."""
        if self._seek is not None:
            return 0.0
        if not self._playing:
            return None
        return max(0.0, self._due_wall() - time.monotonic())

    def _execute(self, command: Any, future: Future) -> None:
        name = type(command).__name__
        if not isinstance(command, _KEEPS_SEEK):
            self._cancel_background(name, playing=not isinstance(command, _KEEPS_PLAYING))
        try:
            outcome = self._handlers()[type(command)](command, future)
        except Exception as exc:
            if not isinstance(exc, CommandError | ValueError | IndexError | RuntimeError | FileNotFoundError):
                logger.exception("console: %s failed", name)
            text = f"{name}: {exc}"
            self._add_event(text)
            self._publish(message=text, error=True)
            future.set_exception(exc)
            return
        if outcome is _DEFERRED:
            self._publish(message=self._snapshot.message)
            return
        self._publish(message=outcome)
        future.set_result(self._snapshot)

    def _cancel_background(self, by: str, *, playing: bool = True) -> None:
        job, self._seek = self._seek, None
        if job is not None and not job.future.done():
            k = self._stepper.index
            job.future.set_exception(Interrupted(f"seek to frame {job.target} stopped at frame {k} by {by}"))
            self._add_event(f"seek to frame {job.target} stopped at frame {k} by {by}")
        if playing and self._playing:
            self._stop_playing(f"stopped by {by}")

    def _handlers(self) -> dict[type, Callable[[Any, Future], Any]]:
        return {
            Initialise: self._on_initialise,
            GlobalLocalise: self._on_global_localise,
            Reset: self._on_reset,
            Play: self._on_play,
            Pause: self._on_pause,
            StepForward: self._on_step_forward,
            StepBack: self._on_step_back,
            Seek: self._on_seek,
            SetSpeed: self._on_set_speed,
            SetParams: self._on_set_params,
            ResetParams: self._on_reset_params,
            Rerun: self._on_rerun,
            LoadLog: self._on_load_log,
        }

    # -- command handlers (worker thread) -------------------------------------------------------------

    def _on_initialise(self, command: Initialise, future: Future) -> str:
        try:
            pose = np.asarray(command.pose_utm, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidCommand(f"pose_utm must be three numbers (x, y, theta), got {command.pose_utm!r}") from None
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise InvalidCommand(f"pose_utm must be a finite (x, y, theta), got {pose.tolist()}")
        for name in ("sigma_xy_m", "sigma_yaw_rad"):
            value = getattr(command, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise InvalidCommand(f"{name} must be a finite number ≥ 0, got {value!r}")
        index = self._cursor if self._stepper.index is None else self._stepper.index
        init = _Init(index, "pose", pose.copy(), command.sigma_xy_m, command.sigma_yaw_rad)
        self._start(init)
        sx = self._params.init_sigma_xy_m if command.sigma_xy_m is None else command.sigma_xy_m
        sy = self._params.init_sigma_yaw_rad if command.sigma_yaw_rad is None else command.sigma_yaw_rad
        text = (f"initialised at frame {index}: ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.3f} rad), "
                f"spread {sx:g} m / {math.degrees(sy):.1f} deg")
        self._add_event(text)
        return text

    def _on_global_localise(self, command: GlobalLocalise, future: Future) -> str:
        if self._global_init is None:
            raise NotAvailable(GLOBAL_INIT_UNAVAILABLE)
        index = self._cursor if self._stepper.index is None else self._stepper.index
        self._start(_Init(index, "global", np.full(3, np.nan)))
        text = f"global localisation at frame {index}: {self._params.num_particles} particles"
        self._add_event(text)
        return text

    def _on_reset(self, command: Reset, future: Future) -> str:
        cursor = self._cursor if self._stepper.index is None else self._stepper.index
        self._fresh_log_state(cursor)
        text = f"reset: not initialised; the next initialisation starts at frame {cursor}"
        self._add_event(text)
        return text

    def _on_play(self, command: Play, future: Future) -> str | None:
        self._require_started()
        if self._stepper.at_end:
            raise NotReady(f"frame {self._stepper.index} is the last of the log: seek or step back first")
        if not self._playing:
            self._playing = True
            self._play_times.clear()
            self._rebase_play()
        return f"playing from frame {self._stepper.index} at {self._speed:g}x"

    def _on_pause(self, command: Pause, future: Future) -> str:
        # The seek or the playback was stopped in `_execute`.
        where = self._stepper.index if self._stepper.index is not None else self._cursor
        return f"paused at frame {where}"

    def _on_step_forward(self, command: StepForward, future: Future) -> None:
        self._require_started()
        if self._stepper.at_end:
            raise NotReady(f"frame {self._stepper.index} is the last of the log")
        self._process(self._stepper.step)

    def _on_step_back(self, command: StepBack, future: Future) -> str:
        self._require_started()
        target = self._stepper.index - 1
        self._restore(target, "step back")
        return f"stepped back to frame {target}"

    def _on_seek(self, command: Seek, future: Future) -> Any:
        target = self._seek_target(command)
        if self._stepper.index is None:
            self._cursor = target
            self._frame_cache = None
            return f"at frame {target} (not initialised: an initialisation starts here)"
        current = self._stepper.index
        if target == current:
            return f"at frame {target}"
        if target < current:
            self._restore(target, "seek")
            return f"restored frame {target}"
        ahead = [i for i in self._kept if current < i <= target]
        if ahead:
            self._restore(max(ahead), "seek")
        if self._stepper.index == target:
            return f"restored frame {target}"
        self._seek = _SeekJob(target=target, start=self._stepper.index, future=future)
        return _DEFERRED

    def _on_set_speed(self, command: SetSpeed, future: Future) -> str:
        factor = command.factor
        if not (isinstance(factor, int | float) and math.isfinite(factor) and 0 < factor <= MAX_SPEED):
            raise InvalidCommand(f"speed factor must be in (0, {MAX_SPEED:g}], got {factor!r}")
        self._speed = float(factor)
        if self._playing:
            self._rebase_play()
        return f"speed {self._speed:g}x"

    def _on_set_params(self, command: SetParams, future: Future) -> str:
        try:
            params = FilterConfig.model_validate({**self._params.model_dump(), **dict(command.values)})
        except ValidationError as err:
            raise InvalidCommand(_format_validation(err)) from None
        return self._apply_params(params, "params")

    def _on_reset_params(self, command: ResetParams, future: Future) -> str:
        return self._apply_params(self._config_params.model_copy(deep=True), "params reset to the config")

    def _on_rerun(self, command: Rerun, future: Future) -> str:
        self._require_started()
        k = self._stepper.index
        entry = self._kept.get(k)
        if entry is None:
            raise NotReady(f"frame {k}'s state is no longer kept")
        if entry.init.frame == k:
            self._start(entry.init)
        else:
            self._restore(k - 1, "re-run")
            self._process(self._stepper.step)
        text = f"re-ran frame {k} with the current parameters"
        self._add_event(text)
        return text

    def _on_load_log(self, command: LoadLog, future: Future) -> str:
        if self.data_root is None:
            raise InvalidCommand("no data root: start the console with --data-root DIR to open other logs")
        path = Path(command.path)
        path = (path if path.is_absolute() else self.data_root / path).resolve()
        if not path.is_relative_to(self.data_root):
            raise InvalidCommand(f"{command.path}: outside the data root {self.data_root}")
        if not path.exists():
            raise FileNotFoundError(f"{command.path}: no such log under the data root {self.data_root}")
        log = self._open_log(path)
        if hasattr(self._log, "close"):
            self._log.close()
        self._log, self._log_path = log, path
        self._fresh_log_state()
        text = f"opened {path.name} ({len(log)} frames)"
        self._add_event(text)
        return text

    # -- helpers (worker thread) -------------------------------------------------------------------

    def _open_log(self, path: Path) -> Log:
        from bevpf_core.data.loginfo import open_log
        from bevpf_core.data.rosbag_reader import read_sidecar, sidecar_path

        if not path.exists():
            raise FileNotFoundError(f"{path}: no such log")
        if self.config.source.kind == "rosbag":
            sidecar = read_sidecar(path) or {}
            if sidecar.get("map_path"):
                map_path = Path(sidecar["map_path"])
                map_path = map_path if map_path.is_absolute() else sidecar_path(path).parent / map_path
                shown = Path(self.config.map.path)
                if map_path.resolve() != shown.resolve():
                    raise InvalidCommand(
                        f"{path} was recorded on the map {map_path.resolve()}, but this console shows {shown}: "
                        "start a console with that map"
                    )
        log = open_log(path, self.config.source, require_depth=True)
        epsg = log.metadata.get("utm_epsg")
        if epsg is not None and int(epsg) != self.geomap.epsg:
            if hasattr(log, "close"):
                log.close()
            raise InvalidCommand(f"{path} is in EPSG:{epsg} but the map {self.config.map.path} in EPSG:{self.geomap.epsg}")
        if len(log) == 0:
            raise InvalidCommand(f"{path}: the log has no frames")
        return log

    def _fresh_log_state(self, cursor: int = 0) -> None:
        """A new stepper on the current log, nothing kept, the generator reseeded."""
        self._localizer.generator.manual_seed(self.seed)
        self._stepper = RunStepper(self._log, self.geomap, self._localizer)
        self._kept: dict[int, _Kept] = {}
        self._rows = _Rows(len(self._log))
        self._init: _Init | None = None
        self._cursor = int(cursor)
        self._frame_cache = None
        self._observed = None
        stamps = np.asarray(self._log.timestamps_s, dtype=np.float64)
        self._stamps = stamps
        self._log_rate_hz = float(1.0 / np.median(np.diff(stamps))) if len(stamps) > 1 else None

    def _require_started(self) -> None:
        if self._stepper.index is None:
            raise NotReady("the filter is not initialised: initialise the pose first (click and drag on the map, "
                           "or POST /api/init)")

    def _next_index(self) -> int:
        return self._cursor if self._stepper.index is None else self._stepper.index + 1

    def _seek_target(self, command: Seek) -> int:
        n = len(self._log)
        if (command.frame is None) == (command.time_s is None):
            raise InvalidCommand("seek: give exactly one of frame and time_s")
        if command.frame is not None:
            if isinstance(command.frame, bool) or not isinstance(command.frame, int | np.integer):
                raise InvalidCommand(f"seek: frame must be an integer, got {command.frame!r}")
            if not 0 <= command.frame < n:
                raise InvalidCommand(f"seek: frame {command.frame} is outside the log's frames 0 … {n - 1}")
            return int(command.frame)
        t = command.time_s
        duration = float(self._stamps[-1] - self._stamps[0])
        if not (isinstance(t, int | float) and math.isfinite(t)) or not -1e-6 <= t <= duration + 1e-6:
            raise InvalidCommand(f"seek: time_s {t!r} is outside the log's 0 … {duration:.3f} s")
        return int(np.argmin(np.abs(self._stamps - (self._stamps[0] + float(t)))))

    def _start(self, init: _Init) -> None:
        """Initialise the stepper at `init.frame` (a pose or the global initialisation) and keep the state."""
        if init.kind == "pose":
            self._process(
                lambda: self._stepper.start(init.frame, init.anchor_utm, sigma_xy_m=init.sigma_xy_m,
                                            sigma_yaw_rad=init.sigma_yaw_rad),
                init,
            )
            return
        assert self._global_init is not None
        particles = self._global_init(self._frame(init.frame), self._params, self._localizer.generator)
        # Dead reckoning is anchored at the first estimate: the record is completed once it exists.
        self._process(lambda: self._stepper.start_from_particles(init.frame, particles), init, anchor_from_result=True)

    def _process(self, run: Callable[[], FrameResult | None], init: _Init | None = None, *,
                 anchor_from_result: bool = False) -> None:
        """Process one frame with the stepper, then drop the states ahead of it and keep its state."""
        result = run()
        k = self._stepper.index
        if init is not None:
            if anchor_from_result:
                anchor = result.pose_utm.copy() if result is not None else np.full(3, np.nan)
                init = dataclasses.replace(init, anchor_utm=anchor)
            self._init = init
        assert self._init is not None
        self._drop_after(k)
        frame = self._frame(k)
        if result is not None:
            self._rows.write(result, frame)
            info = result.step_info
            if info is not None and info.degenerate:
                self._add_event(f"frame {k}: {info.reason}")
        self._keep(k)
        if self._seek is None and self._playing:
            self._play_times.append(time.monotonic())

    def _keep(self, k: int) -> None:
        self._kept[k] = _Kept(self._stepper.checkpoint(), self._init)
        old = self._kept.get(k - self.observation_keep)
        if old is not None:
            self._kept[k - self.observation_keep] = _Kept(self._lighten(old.checkpoint), old.init)
        while len(self._kept) > self.history_limit:
            del self._kept[min(self._kept)]

    def _lighten(self, checkpoint: StepperCheckpoint) -> StepperCheckpoint:
        """The checkpoint without what can be recomputed (its observation; its crop under "per_frame")."""
        result = checkpoint.result
        if result is not None and result.observation is not None:
            checkpoint = dataclasses.replace(checkpoint, result=dataclasses.replace(result, observation=None))
        state = checkpoint.localizer_state
        if self.aerial_cache == "per_frame" and dataclasses.is_dataclass(state) and getattr(state, "aerial", None):
            checkpoint = dataclasses.replace(checkpoint, localizer_state=dataclasses.replace(state, aerial=None))
        return checkpoint

    def _drop_after(self, k: int) -> None:
        for i in [i for i in self._kept if i > k]:
            del self._kept[i]
        self._rows.valid[k + 1 :] = False

    def _restore(self, target: int, what: str) -> None:
        entry = self._kept.get(target)
        if entry is None:
            earliest = min(self._kept) if self._kept else None
            if earliest is not None and target < earliest and self._kept[earliest].init.frame == earliest:
                raise NotReady(f"{what}: frame {target} comes before frame {earliest}, where the filter was "
                               "initialised: reset, seek there and initialise")
            if earliest is not None and target < earliest:
                raise NotReady(f"{what}: only the last {self.history_limit} states are kept (from frame {earliest})")
            raise NotReady(f"{what}: the state of frame {target} is not kept")
        self._stepper.restore(entry.checkpoint)
        self._init = entry.init
        state = self._localizer.state
        if state is not None and state.particles.num_particles != self._params.num_particles:
            self._localizer.set_filter_config(self._params)  # the live particle count applies from here

    def _apply_params(self, params: FilterConfig, what: str) -> str:
        old = self._params
        changes = [f"{k} {getattr(old, k)} → {getattr(params, k)}" for k in FilterConfig.model_fields
                   if getattr(old, k) != getattr(params, k)]
        self._params = params
        self._params_view = params.model_copy(deep=True)
        self._localizer.set_filter_config(params)
        k = self._stepper.index
        if k is not None:
            # States ahead were computed with the old parameters; the current one may have been
            # resampled to a new particle count: keep what the next step starts from.
            self._drop_after(k)
            self._kept[k] = _Kept(self._stepper.checkpoint(), self._init)
        text = f"{what}: {', '.join(changes) if changes else 'no change'}"
        if changes:
            self._add_event(text + (f" (from frame {k + 1})" if k is not None else ""))
        return text

    def _rebase_play(self) -> None:
        k = self._stepper.index
        self._play_anchor = (time.monotonic(), float(self._stamps[k]))

    def _due_wall(self) -> float:
        wall0, stamp0 = self._play_anchor
        k = self._stepper.index
        return wall0 + (float(self._stamps[k + 1]) - stamp0) / self._speed

    def _play_rate_hz(self) -> float | None:
        times = self._play_times
        if len(times) < 3 or times[-1] <= times[0]:
            return None
        return (len(times) - 1) / (times[-1] - times[0])

    def _stop_playing(self, why: str) -> None:
        """Stop playback; the event records the achieved rate against the log's."""
        rate = self._play_rate_hz()
        self._playing = False
        self._play_times.clear()
        text = f"playback {why} at frame {self._stepper.index}"
        if rate is not None and self._log_rate_hz:
            text += (f": {rate:.2f} frames/s achieved for {self._log_rate_hz * self._speed:.2f} wanted "
                     f"({self._log_rate_hz:.2f} Hz × {self._speed:g})")
        self._add_event(text)

    def _advance_play(self) -> None:
        if time.monotonic() - self._due_wall() > 0.25:  # slower than the log: run as fast as the filter allows
            self._play_anchor = (time.monotonic(), float(self._stamps[self._stepper.index + 1]))
        self._process(self._stepper.step)
        if self._stepper.at_end:
            self._stop_playing("reached the end of the log")
            self._publish(message=f"reached the end of the log (frame {self._stepper.index})")
            return
        self._publish(message=None)

    def _advance_seek(self) -> None:
        job = self._seek
        assert job is not None
        self._process(self._stepper.step)
        if self._stepper.index >= job.target or self._stepper.at_end:
            self._seek = None
            self._publish(message=f"reached frame {self._stepper.index}")
            job.future.set_result(self._snapshot)
        else:
            self._publish(message=f"seeking to frame {job.target}")

    def _frame(self, k: int) -> Frame:
        if self._frame_cache is None or self._frame_cache[0] != k:
            self._frame_cache = (k, self._log[k])
        return self._frame_cache[1]

    def _result_with_observation(self) -> FrameResult | None:
        """The current result; a kept one that lost its observation gets it recomputed (deterministic)."""
        result = self._stepper.last
        if result is None or result.observation is not None or not hasattr(self.model, "observe"):
            return result
        if self._observed is not None and self._observed[0] == id(result):
            return self._observed[1]
        observation = self.model.observe(self._frame(result.index))
        full = dataclasses.replace(result, observation=observation)
        self._observed = (id(result), full)
        return full

    def _add_event(self, text: str) -> None:
        stamp = datetime.datetime.now().strftime("%H:%M:%S")
        self._events.append(f"{stamp} {text}")

    def _history(self) -> TrackHistory:
        k = self._stepper.index
        if k is None or not self._rows.valid[k]:
            return TrackHistory.empty()
        rows = self._rows
        lo = rows.run_start(k)
        sl = slice(lo, k + 1)
        csv = rows.csv[sl].copy()
        est = csv[:, 1:4].copy()
        gt = rows.gt[sl].copy()
        odom = np.full_like(est, np.nan)
        init = self._init
        if init is not None and np.isfinite(init.anchor_utm).all() and rows.valid[init.frame]:
            anchor = init.anchor_utm
            seq = torch.as_tensor(np.vstack([rows.odom[init.frame], rows.odom[sl]]))
            odom = dead_reckoning(seq, torch.tensor([0.0, 0.0, float(anchor[2])], dtype=torch.float64)).numpy()[1:]
            odom[:, :2] += anchor[:2]
            odom[:, 2] = _wrap(odom[:, 2])
        error = np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1])
        col = CSV_COLUMNS.index
        return TrackHistory(
            frame=_frozen(np.arange(lo, k + 1, dtype=np.int64)),
            t=_frozen(csv[:, col("t")].copy()),
            est_utm=_frozen(est),
            gt_utm=_frozen(gt),
            odom_utm=_frozen(odom),
            gps_utm=_frozen(rows.gps[sl].copy()),
            ess=_frozen(csv[:, col("ess")].copy()),
            alpha=_frozen(csv[:, col("alpha")].copy()),
            sigma2=_frozen(csv[:, col("sigma2")].copy()),
            error_m=_frozen(error),
            csv=_frozen(csv),
        )

    def _build_snapshot(self, message: str | None, error: bool = False) -> SessionSnapshot:
        stepper = self._stepper
        k = stepper.index
        shown = self._cursor if k is None else k
        frame = self._frame(shown)
        if error:
            status: Status = "error"
        elif k is None:
            status = "idle"
        elif self._playing:
            status = "playing"
        elif stepper.at_end:
            status = "at_end"
        else:
            status = "ready"
        rate = self._play_rate_hz() if self._playing else None
        job = self._seek
        cache = getattr(self.model, "cache", None)
        return SessionSnapshot(
            version=self._version,
            log_name=self._log_path.name,
            log_path=str(self._log_path),
            num_frames=len(self._log),
            frame_index=k,
            timestamp_s=float(frame.timestamp_s),
            playing=self._playing,
            speed=self._speed,
            params=self._params_view,
            config_params=self._config_params,
            result=self._result_with_observation() if k is not None else None,
            frame=frame,
            aerial=None if cache is None or k is None else cache.current,
            history=self._history(),
            status=status,
            message=message,
            events=tuple(self._events),
            progress=None if job is None else (k - job.start, job.target - job.start),
            achieved_rate_hz=rate,
            log_rate_hz=self._log_rate_hz,
            init_frame=None if self._init is None or k is None else self._init.frame,
            earliest_frame=min(self._kept) if self._kept else None,
            cursor_frame=shown,
            log_start_s=float(self._stamps[0]),
        )

    def _publish(self, message: str | None, error: bool = False) -> None:
        self._version += 1
        self._snapshot = self._build_snapshot(message, error)
        with self._subscribers_lock:
            callbacks = list(self._subscribers)
        for callback in callbacks:
            try:
                callback(self._snapshot)
            except Exception:
                logger.exception("console: a snapshot subscriber failed")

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

Bad frames never stop the session. Every frame is checked before the filter sees it (`BadFrame`:
an image of the wrong shape or type, a non-finite stamp, odometry, K or extrinsic); NaN, ±inf and
negative depth become 0 (invalid, the `Frame` convention). A frame that cannot be read or processed
is skipped: the filter state is exactly what it was before it (the stepper is restored), the next
frame's odometry increment spans the skipped one, the snapshot's `faults` counts it and its `events`
and `message` say why. Degenerate observations (NaN / +inf scores, no valid likelihood: the filter
ignores them, `StepInfo.degenerate`) are events too. An estimate that is not finite re-initialises
the filter around the last finite estimate (carried to the frame by its odometry increment, with
the parameters' initial spread) and is an event.

**Global localisation** (`GlobalLocalise`, the BEV-Patch-PF method): a search for the pose without one,
in a region (`bevpf_core.localization.search_region.SearchRegion`: a disc around a position, a box, the
k-sigma disc of the GPS fix) or on the whole map when it is small (`whole_map_max_km2`), from the last
`global_init.frames` frames up to the current one joined by their odometry; the particles are seeded at
the modes. Only the map tiles the region needs are encoded (`MapFeatureTiles`, kept under a byte budget
for the next search in the same area). The search runs on the worker like any command (seconds: other
commands wait); meanwhile snapshots show `progress` (tiles encoded / needed) and say what it does. The
filter scores the spread cloud on wide windows of the same tiles until one crop holds it
(`AerialFeatureCache(wide=...)`).

**Live mode** (`live=True`, no log): the session owns a `FrameAssembler` (`session.assembler`, fed by
the ingest websocket `/api/ingest`, see docs/live.md) and steps over a `LiveLog` on its frame slot.
Before the first initialisation the cursor follows the newest frame (that is where an `Initialise`
starts); after it the worker follows the stream ("playing"): it waits for the next frame, processes
it, and frames that arrive meanwhile are dropped in the slot (latest wins, counted). `Pause` stops
following (frames are dropped in the slot), `Play` resumes at the newest frame; step back and seek
work over the frames processed so far (`LiveLog`'s memory budget releases the oldest images: their
states stay restorable, their panels are gone). `ResetLiveSource` forgets the robot's streams and
the live frames (after the robot restarted its clock or odometry). The snapshot's `ingest` holds
the assembler's counters (frames assembled, dropped, refusals by reason).

**Journal** (`journal_dir`): `app.console.journal.SessionJournal` writes the trajectory CSV and a
JSON-lines journal (commands, events, and every change of the filter state as an operation:
``load``, ``fresh``, ``cursor``, ``params``, ``speed``, ``start``, ``step``, ``skip``, ``restore``,
``live_reset``), each line flushed. A session started on a folder that holds a journal **resumes**:
it replays the operations since the last fresh state (the last ``load`` / ``fresh`` / ``live_reset``)
with the parameters in effect there, on the worker thread before any command. With the same seed,
network and log the replay is deterministic, so the session continues from the journal's last frame
with identical estimates (every replayed estimate is compared with the journal's; a difference is
reported as an event). Replaying costs one filter step per journaled frame. A live session cannot
replay frames: it restores the parameters and re-initialises around the journal's last estimate
(with its covariance's spread, at least the parameters' initial spread) at the first live frame.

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

from app.console.journal import (
    JOURNAL_NAME,
    JOURNAL_VERSION,
    SessionJournal,
    read_journal,
)
from bevpf_core.config.schema import BevpfConfig, FilterConfig, SourceConfig
from bevpf_core.data.dataset import Dataset
from bevpf_core.data.frame import Frame, Log
from bevpf_core.filter.dead_reckoning import dead_reckoning
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.live.assembler import AssemblerConfig, FrameAssembler
from bevpf_core.live.live_log import LiveLog
from bevpf_core.localization.feature_cache import (
    DEFAULT_TILE_CACHE_MB,
    AerialFeatureCache,
    MapFeatureTiles,
)
from bevpf_core.localization.global_init import (
    GlobalInitResult,
    global_localize,
    particles_from_modes,
    relative_poses,
)
from bevpf_core.localization.localizer import ParticleFilterLocalizer
from bevpf_core.localization.runner import (
    CSV_COLUMNS,
    FrameResult,
    RunSpec,
    RunStepper,
    StepperCheckpoint,
    build_localizer,
)
from bevpf_core.localization.search_region import (
    GPS_K_SIGMA,
    GPS_MIN_RADIUS_M,
    WHOLE_MAP_MAX_KM2,
    SearchRegion,
    check_whole_map,
)

__all__ = [
    "COMMANDS",
    "MAX_PARTICLES",
    "BadFrame",
    "CommandError",
    "ConsoleSession",
    "GlobalLocalise",
    "Initialise",
    "InitialiseFromGps",
    "Interrupted",
    "InvalidCommand",
    "LoadLog",
    "NotAvailable",
    "NotReady",
    "Pause",
    "Play",
    "Rerun",
    "Reset",
    "ResetLiveSource",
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
MIN_SPEED = 0.01
"""Smallest playback speed factor."""
_MAX_WAIT_S = 1.0  # the worker looks at its state at least this often
MAX_EVENTS = 50
"""Recent events kept in the snapshot."""
MAX_PARTICLES = 65_536
"""Largest particle count `SetParams` accepts (the filter and its scoring scale linearly with it)."""
LIVE_WAIT_S = 0.05
"""How long the live worker waits for a frame before it looks at the command queue again."""
LIVE_IDLE_S = 0.5
"""How often a paused live session refreshes its ingest counters."""
LIVE_STEP_WAIT_S = 1.0
"""How long `StepForward` at the live edge waits for a new frame."""
GLOBAL_INIT_UNAVAILABLE = (
    "global localisation needs the BEV-Patch-PF method (this console runs {method}): initialise with a pose "
    "(click and drag on the map, or POST /api/init with x, y, theta)"
)
GIVE_A_REGION = "give a region: a radius around a position, a box, or a GPS fix with its covariance"
_SEARCH_PUBLISH_S = 0.25  # snapshots of a running global search at most this often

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
class InitialiseFromGps:
    """(Re)initialise around the GPS fix of the frame the initialisation starts at (GPS gives no heading).

    Attributes:
        theta: heading in radians counter-clockwise from east.
        sigma_xy_m: std of the position spread; None: the larger of the parameters' `init_sigma_xy_m`
            and the fix's own std (the square root of its covariance's larger eigenvalue).
        sigma_yaw_rad: std of the heading spread; None: `init_sigma_yaw_rad`.
    """

    theta: float
    sigma_xy_m: float | None = None
    sigma_yaw_rad: float | None = None


@dataclass(frozen=True)
class GlobalLocalise:
    """(Re)initialise the filter without a pose: a global search in a region, particles at its modes.

    Attributes:
        region: where to search: a `SearchRegion` in UTM (a disc, a box, or `SearchRegion.whole_map()`);
            "gps": the k-sigma disc (`SearchRegion.from_gps`) of the newest GPS fix among the search's
            frames; "auto": that when there is a fix with a covariance, else the whole map when it is
            small (≤ the session's `whole_map_max_km2`), else the command fails asking for a region.
        k_sigma, min_radius_m: the GPS disc's k and smallest radius ("gps", "auto").
    """

    region: SearchRegion | Literal["auto", "gps"] = "auto"
    k_sigma: float = GPS_K_SIGMA
    min_radius_m: float = GPS_MIN_RADIUS_M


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


@dataclass(frozen=True)
class ResetLiveSource:
    """Live mode: forget the robot's streams and the live frames (after the robot restarted its clock or
    odometry); the filter is uninitialised, the ingest counters are kept."""


Command = (
    Initialise | InitialiseFromGps | GlobalLocalise | Reset | Play | Pause | StepForward | StepBack | Seek
    | SetSpeed | SetParams | ResetParams | Rerun | LoadLog | ResetLiveSource
)
COMMANDS: tuple[type, ...] = (
    Initialise, InitialiseFromGps, GlobalLocalise, Reset, Play, Pause, StepForward, StepBack, Seek, SetSpeed,
    SetParams, ResetParams, Rerun, LoadLog, ResetLiveSource,
)

class CommandError(Exception):
    """A command could not be carried out; the message says why (the worker keeps running)."""


class InvalidCommand(CommandError, ValueError):
    """The command's arguments are wrong (a value out of range, an unknown key, a path outside the data root)."""


class NotReady(CommandError, RuntimeError):
    """The command is not possible in the session's current state (e.g. stepping before initialising)."""


class NotAvailable(CommandError):
    """The command needs something this session does not have (e.g. global localisation without BEV-Patch-PF)."""


class Interrupted(CommandError):
    """A seek was stopped by another command before it reached its target."""


class BadFrame(ValueError):
    """A frame the filter cannot use (the message names the frame and the field)."""


class _NonFiniteEstimate(ArithmeticError):
    """A processed frame gave an estimate that is not finite (the session re-initialises)."""


# ----------------------------------------------------------------------------------------- snapshots


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class TrackHistory:
    """The processed frames up to the current one (the contiguous run that ends there), host numpy.

    Arrays are read-only; M rows, one per processed frame, in frame order (a skipped frame has no row).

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
        timestamp_s: the stamp of the frame shown (seconds, the log's clock), None before any frame.
        playing: playback is running.
        speed: the playback speed factor.
        params: the live filter parameters (a copy owned by this and later snapshots: do not modify).
        config_params: the filter parameters of the config files.
        result: the current frame's `FrameResult` (estimate, particles, observation), or None. After
            a skipped frame it is the last processed frame's (`result.index` says which).
        frame: the current frame (before initialisation: the cursor frame, `frame.index`), or None
            (no frame yet, live; a frame that cannot be read; a live frame whose images were released).
        aerial: the aerial features the current frame was scored on, or None.
        history: the processed frames up to the current one.
        status: "idle" (not initialised), "ready", "playing", "at_end", or "error" right after a
            command or a playback step failed (the message says what; the next change clears it).
        message: the last event or error, or None.
        events: recent operator and recovery events, oldest first.
        progress: (done, total) of a running forward seek (frames), a resume (journal operations) or a
            global search (map tiles encoded), or None.
        achieved_rate_hz: frames per second over the last steps of playback, or None.
        log_rate_hz: the log's own frame rate (median over its stamps), or None with one frame.
        init_frame: the frame the current initialisation started at, or None.
        earliest_frame: the earliest frame whose state is still kept (step back reaches it), or None.
        cursor_frame: the frame an `Initialise` starts at (the current frame once initialised).
        log_start_s: the stamp of the log's first frame (`Seek.time_s` counts from it).
        live: the session runs on a live source (`num_frames` grows; `log_rate_hz` is the rate
            frames arrive at).
        ingest: live mode: the assembler's counters (`AssemblerStats.to_dict()`: messages received,
            accepted and refused by reason, frames emitted, dropped (latest wins) and taken,
            odometry re-anchors, recent refusals); None otherwise.
        faults: counters since the session started: "frames_skipped" (frames that could not be read
            or processed), "estimate_recoveries" (re-initialisations after a non-finite estimate),
            "degenerate_updates" (observations the filter ignored in part or whole), "depth_cleaned"
            (processed frames whose depth had NaN / inf / negative values, set to 0 = invalid).
        resumed: a short account of the resume from the journal, or None.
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
    live: bool = False
    ingest: Mapping[str, Any] | None = None
    faults: Mapping[str, int] = dataclasses.field(default_factory=lambda: MappingProxyType({}))
    resumed: str | None = None


FAULT_KEYS = ("frames_skipped", "estimate_recoveries", "degenerate_updates", "depth_cleaned")


# ------------------------------------------------------------------------------------------ internals


@dataclass(frozen=True)
class _Init:
    """How the current chain of frames was started."""

    frame: int
    kind: Literal["pose", "global"]
    anchor_utm: np.ndarray  # (3,) dead reckoning's anchor: the pose, or the first estimate (global)
    sigma_xy_m: float | None = None
    sigma_yaw_rad: float | None = None
    anchor_odom: np.ndarray | None = None  # (3,) the odometry pose at `frame` (set once processed)
    region: SearchRegion | None = None  # global: the region searched (UTM)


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
    """Per-frame rows of everything the history and the CSV need, by frame index; grows with a live log.

    A row is valid (the frame was processed), skipped (the frame could not be processed: the chain of
    states goes on across it), or neither. With `keep`, only the newest `keep` frames' rows are held
    (a live session runs for hours): older indices read as neither.
    """

    def __init__(self, n: int, keep: int | None = None) -> None:
        self.keep = keep
        self.offset = 0  # the frame index of row 0
        self.valid = np.zeros(0, dtype=bool)
        self.skipped = np.zeros(0, dtype=bool)
        self.csv = np.full((0, len(CSV_COLUMNS)), np.nan)
        self.gt = np.full((0, 3), np.nan)
        self.odom = np.full((0, 3), np.nan)
        self.gps = np.full((0, 2), np.nan)
        self.ensure(n)

    def _arrays(self) -> tuple[str, ...]:
        return ("valid", "skipped", "csv", "gt", "odom", "gps")

    def ensure(self, n: int) -> None:
        """Room for frames up to n − 1 (capacity doubles; with `keep`, the oldest rows are let go)."""
        size = self.valid.shape[0]
        if n - self.offset <= size:
            return
        if self.keep is not None and n - self.offset > 2 * self.keep:
            shift = n - self.offset - self.keep
            m = max(size - shift, 0)  # rows that stay
            for name in self._arrays():
                a = getattr(self, name)
                a[:m] = a[size - m : size].copy()
                a[m:] = False if a.dtype == bool else np.nan
            self.offset += shift
            if n - self.offset <= size:
                return
        grow = max(n - self.offset, 2 * size, 64) - size
        for name in self._arrays():
            a = getattr(self, name)
            fill = False if a.dtype == bool else np.nan
            setattr(self, name, np.concatenate([a, np.full((grow, *a.shape[1:]), fill, dtype=a.dtype)]))

    def write(self, result: FrameResult, frame: Frame) -> None:
        self.ensure(result.index + 1)
        k = result.index - self.offset
        self.csv[k] = result.csv_row()
        self.gt[k] = np.nan if result.gt_pose_utm is None else result.gt_pose_utm
        self.odom[k] = result.odom_pose
        self.gps[k] = np.nan if frame.gps is None else frame.gps.xy_utm
        self.valid[k] = True
        self.skipped[k] = False

    def skip(self, k: int) -> None:
        self.ensure(k + 1)
        self.valid[k - self.offset] = False
        self.skipped[k - self.offset] = True

    def clear_after(self, k: int) -> None:
        i = max(k + 1 - self.offset, 0)
        self.valid[i:] = False
        self.skipped[i:] = False

    def in_chain(self, k: int) -> bool:
        i = k - self.offset
        return 0 <= i < self.valid.shape[0] and bool(self.valid[i] or self.skipped[i])

    def run_start(self, k: int) -> int:
        """First frame of the run of valid or skipped rows held that ends at k."""
        i = k - self.offset
        invalid = np.flatnonzero(~(self.valid[: i + 1] | self.skipped[: i + 1]))
        return self.offset + (0 if invalid.size == 0 else int(invalid[-1]) + 1)

    def processed(self, lo: int, k: int) -> np.ndarray:
        """(M,) int64 the processed (valid) frames in lo … k."""
        a, b = lo - self.offset, k - self.offset
        return self.offset + a + np.flatnonzero(self.valid[a : b + 1])

    def take(self, name: str, frames: np.ndarray) -> np.ndarray:
        """Rows of one array (`csv`, `gt`, `odom`, `gps`) at held frames (a copy)."""
        return getattr(self, name)[frames - self.offset].copy()


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} array of shape {value.shape}"
    return type(value).__name__


def _checked_frame(frame: Frame, index: int) -> tuple[Frame, bool]:
    """The frame as the filter may use it, and whether its depth needed cleaning.

    NaN, ±inf and negative depth become 0 (invalid); a ground truth or GPS fix that is not finite is
    dropped (the frame is still usable).

    Raises:
        BadFrame: the stamp, an image, K, the extrinsic or the odometry cannot be used (the message
            names the frame and the field).
    """

    def bad(what: str) -> BadFrame:
        return BadFrame(f"frame {index}: {what}")

    stamp = frame.timestamp_s
    if isinstance(stamp, bool) or not isinstance(stamp, int | float | np.number) or not math.isfinite(float(stamp)):
        raise bad(f"timestamp_s is not a finite number ({stamp!r})")
    rgb = frame.rgb
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.size == 0:
        raise bad(f"rgb must be a non-empty (H, W, 3) uint8 image, got {_describe(rgb)}")
    depth = frame.depth_m
    if not isinstance(depth, np.ndarray) or depth.shape != rgb.shape[:2] or depth.dtype.kind != "f":
        raise bad(f"depth_m must be a float (H, W) = {rgb.shape[:2]} image in metres, got {_describe(depth)}")
    for name, shape in (("K", (3, 3)), ("T_robot_camera", (4, 4)), ("odom_pose", (3,))):
        raw = getattr(frame, name)
        try:
            value = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            value = None
        if value is None or value.shape != shape or not np.isfinite(value).all():
            raise bad(f"{name} must be a finite {shape} array, got {_describe(raw)}")
        if name == "K" and not (value[0, 0] > 0 and value[1, 1] > 0):
            raise bad(f"K has focal lengths fx = {value[0, 0]}, fy = {value[1, 1]}: both must be positive")
    changes: dict[str, Any] = {}
    depth32 = depth.astype(np.float32, copy=False)
    invalid = ~np.isfinite(depth32) | (depth32 < 0)
    cleaned = bool(invalid.any())
    if cleaned:
        depth32 = np.where(invalid, np.float32(0.0), depth32)
    if depth32 is not depth:
        changes["depth_m"] = depth32
    gt = frame.gt_pose_utm
    if gt is not None and (np.shape(gt) != (3,) or not np.isfinite(np.asarray(gt, dtype=np.float64)).all()):
        changes["gt_pose_utm"] = None
    if frame.gps is not None and not np.isfinite(np.asarray(frame.gps.xy_utm, dtype=np.float64)).all():
        changes["gps"] = None
    return (dataclasses.replace(frame, **changes) if changes else frame), cleaned


class _CheckedLog:
    """The session's view of its log: every frame is checked (`_checked_frame`) as it is read."""

    def __init__(self, log: Log) -> None:
        self.log = log
        self.metadata = log.metadata
        self.last: tuple[int, Frame, bool] | None = None  # the frame read last, and whether its depth was cleaned

    @property
    def timestamps_s(self) -> np.ndarray:
        return self.log.timestamps_s

    def __len__(self) -> int:
        return len(self.log)

    def __getitem__(self, index: int) -> Frame:
        last = self.last
        if last is not None and last[0] == index:
            return last[1]
        frame, cleaned = _checked_frame(self.log[index], int(index))
        self.last = (int(index), frame, cleaned)
        return frame

    def cleaned(self, index: int) -> bool:
        """Frame `index` was the last read and its depth needed cleaning."""
        return self.last is not None and self.last[0] == index and self.last[2]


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


def _check_attenuation(params: FilterConfig) -> None:
    """Refuse τ_α and γ for which α = 1 / (1 + (σ²/τ_α)^γ) overflows at plausible σ² (1e-6 … 1e6)."""
    from bevpf_core.filter.observation import attenuation

    for sigma2 in (1e-6, 1.0, params.sigma_ema_init, 1e6):
        try:
            attenuation(sigma2, params.tau_alpha, params.gamma)
        except ArithmeticError:
            raise InvalidCommand(
                f"parameters 'tau_alpha' = {params.tau_alpha!r} and 'gamma' = {params.gamma!r}: the attenuation "
                f"1 / (1 + (sigma2/tau_alpha)^gamma) overflows at sigma2 = {sigma2:g}"
            ) from None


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
_KEEPS_PLAYING = (Initialise, InitialiseFromGps, GlobalLocalise, Rerun, SetParams, ResetParams, SetSpeed, Play)
# Settings of the console a journal must have been written with to be replayed exactly.
_JOURNAL_MUST_MATCH = ("mode", "map", "method", "seed", "aerial_cache", "history_limit", "model")


# ------------------------------------------------------------------------------------------- session


class ConsoleSession:
    """The runtime behind the console: a log (or a live source), the map, the filter, on one worker thread.

    Args:
        config: the resolved config (`map.path` set; `filter` is where the parameters start and what
            `ResetParams` returns to; `source` says how to read logs and, live, the stream's tolerances).
        log_path: the log to open first: a path, or an open `Log` (e.g. a `FrameList`; its
            `metadata["name"]` names it); None with `live=True`.
        net: the trained network (`BevPatchNet`) for "bevpf" / "retrieval" (see `load_network`).
        method: "bevpf" (the learned BEV-patch observation model) or "retrieval".
        device: where the network and the particles live.
        seed: seed of the filter's generator (reseeded by `Reset` and `LoadLog`).
        aerial_cache: "reuse" or "per_frame" (`bevpf_core.localization.feature_cache`).
        data_root: the folder `LoadLog` and `list_logs` may use (None: no other log can be opened).
        dataset: the dataset the log belongs to (`bevpf_core.data.dataset`): then `list_logs` lists its
            recordings on this console's map and `LoadLog` opens each with its own source config.
        sources_dir: the folder of named source configs the dataset refers to.
        history_limit: kept states for stepping back (the oldest are dropped first).
        observation_keep: kept frames that also keep their BEV observation (older ones recompute it).
        tile_cache_mb: byte budget of the map tiles global localisation keeps between searches.
        whole_map_max_km2: the largest map global localisation searches whole (beyond: a region is needed).
        live: run on a live source (see the module docstring) instead of a log.
        assembler_config: live mode: the assembler's plausibility limits and buffers.
        live_memory_budget_bytes: live mode: the images the `LiveLog` keeps for stepping back.
        journal_dir: write the journal and the trajectory CSV there, and resume from a journal found
            there (see the module docstring); None: no journal.
        model_path: the checkpoint `net` came from (recorded in the journal; a journal written with
            another checkpoint is refused).

    Attributes:
        config, geomap, net, model: static for the session's life (`model`: the observation model,
            e.g. `LearnedObservationModel`; read its tensors only through snapshots).
        live: the session runs on a live source.
        assembler: live mode: the `FrameAssembler` the ingest endpoint feeds (thread-safe); else None.
        journal_dir: the journal folder, or None.

    Raises:
        FileNotFoundError: no such log or map. ValueError: a bad method, a log not on the map, a
        journal written by a differently configured console (the message names the difference).
    """

    def __init__(
        self,
        config: BevpfConfig,
        log_path: Path | str | Log | None = None,
        *,
        net: Any = None,
        method: Literal["bevpf", "retrieval"] = "bevpf",
        device: str = "cpu",
        seed: int = 0,
        aerial_cache: Literal["reuse", "per_frame"] = "reuse",
        data_root: Path | str | None = None,
        history_limit: int = 2000,
        observation_keep: int = 16,
        tile_cache_mb: float = DEFAULT_TILE_CACHE_MB,
        whole_map_max_km2: float = WHOLE_MAP_MAX_KM2,
        live: bool = False,
        assembler_config: AssemblerConfig | None = None,
        live_memory_budget_bytes: int = 1 << 30,
        journal_dir: Path | str | None = None,
        model_path: Path | str | None = None,
        dataset: Dataset | None = None,
        sources_dir: Path | None = None,
    ) -> None:
        if method not in ("bevpf", "retrieval"):
            raise ValueError(f"the console runs the particle filter: method must be 'bevpf' or 'retrieval', got {method!r}")
        if history_limit < 2 or observation_keep < 1:
            raise ValueError(f"history_limit must be ≥ 2 and observation_keep ≥ 1, got {history_limit}, {observation_keep}")
        if config.map.path is None:
            raise ValueError("the config has no map: set map.path (--map)")
        if live and log_path is not None:
            raise ValueError("a live session has no log: give log_path=None with live=True")
        if not live and log_path is None:
            raise ValueError("give the log to open (log_path), or live=True for a live source")
        self.config = config
        self.net = net
        self.method = method
        self.device = str(device)
        self.seed = int(seed)
        self.aerial_cache = aerial_cache
        self.data_root = None if data_root is None else Path(data_root).resolve()
        self.dataset = dataset
        # With a dataset, exactly its recordings on this console's map may be listed and opened (each
        # with its own source config), wherever they lie: the operator chose the dataset at launch.
        self._dataset_logs_allowed: dict[Path, tuple[Any, SourceConfig, int]] = {}
        if dataset is not None:
            shown = Path(config.map.path).resolve()
            for rec in dataset.recordings:
                path = dataset.recording_path(rec).resolve()
                if dataset.map_path(rec.map).resolve() == shown and path.exists():
                    size = (sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir()
                            else path.stat().st_size)
                    self._dataset_logs_allowed[path] = (rec, dataset.source_config(rec, sources_dir), int(size))
        self.history_limit = int(history_limit)
        self.observation_keep = int(observation_keep)
        self.live = bool(live)
        self.model_path = None if model_path is None else Path(model_path)
        self.geomap = GeoMap.from_config(config.map)
        name = "live" if live else (log_path if isinstance(log_path, str | Path) else "log")
        spec = RunSpec(log_path=Path(name), method=method, device=self.device, seed=self.seed,
                       aerial_cache=aerial_cache)
        localizer, self.model = build_localizer(spec, config, self.geomap, net)
        assert isinstance(localizer, ParticleFilterLocalizer)
        self._localizer = localizer
        self._map_tiles: MapFeatureTiles | None = None
        self.whole_map_max_km2 = float(whole_map_max_km2)
        if method == "bevpf":
            # Global localisation's tiles; the filter scores a spread cloud on wide windows of them.
            self._map_tiles = MapFeatureTiles(net, self.geomap, device=self.device, tile_px=config.global_init.tile_px,
                                              overlap_px=config.global_init.overlap_px, cache_mb=tile_cache_mb)
            self.model.cache = AerialFeatureCache(net, self.geomap, device=self.device, policy=aerial_cache,
                                                  wide=self._map_tiles)
        self._params = config.filter.model_copy(deep=True)
        self._params_view = self._params.model_copy(deep=True)
        self._config_params = config.filter.model_copy(deep=True)
        self.assembler: FrameAssembler | None = None
        if live:
            self.assembler = FrameAssembler(config.source, config=assembler_config, utm_epsg=self.geomap.epsg,
                                            bounds_utm=self.geomap.bounds_utm)
            if live_memory_budget_bytes <= 0:
                raise ValueError(f"live_memory_budget_bytes must be positive, got {live_memory_budget_bytes}")
            self._live_budget = int(live_memory_budget_bytes)
            self._log: Log = self._new_live_log()
            self._log_path = Path("live")
        elif isinstance(log_path, str | Path):
            self._log = self._open_log(Path(log_path))
            self._log_path = Path(log_path)
        else:
            if not isinstance(log_path, Log):
                raise TypeError(f"log_path must be a path or a Log, got {type(log_path).__name__}")
            if len(log_path) == 0:
                raise ValueError("the log has no frames")
            self._log = log_path
            self._log_path = Path(str(log_path.metadata.get("name", "log")))

        self._queue: queue.Queue = queue.Queue()
        self._subscribers: list[Callable[[SessionSnapshot], None]] = []
        self._subscribers_lock = threading.Lock()
        self._closed = False
        self._version = 0
        self._events: deque[str] = deque(maxlen=MAX_EVENTS)
        self._faults = dict.fromkeys(FAULT_KEYS, 0)
        self._speed = 1.0
        self._playing = False
        self._play_anchor: tuple[float, float] = (0.0, 0.0)  # (wall clock, log stamp)
        self._play_times: deque[float] = deque(maxlen=20)
        self._seek: _SeekJob | None = None
        self._observed: tuple[int, FrameResult] | None = None
        self._auto_init: _Init | None = None  # live resume: initialise at the first frame
        self._ingest_seen: tuple[int, ...] | None = None
        self._ingest_rates: deque[tuple[float, int]] = deque(maxlen=50)
        self._last_publish = 0.0
        self._replaying = False
        self._resumed: str | None = None
        self._work_progress: tuple[int, int] | None = None  # a resume's or a global search's (done, total)
        self._search_published = 0.0
        self._last_search: GlobalInitResult | None = None
        self._fresh_log_state()

        self.journal_dir = None if journal_dir is None else Path(journal_dir)
        self._journal: SessionJournal | None = None
        self._pending_resume: list[dict[str, Any]] = []
        if self.journal_dir is not None:
            records = read_journal(self.journal_dir)
            self._check_journal(records)
            self._journal = SessionJournal(self.journal_dir)
            self._pending_resume = [r for r in records if r.get("type") == "op"]
            self._journal_write("session", **self._session_record(resumed=bool(self._pending_resume)))
            if not self._pending_resume:
                self._journal_op("load", log=self._journal_log_name())
                self._journal_op("params", values=self._params.model_dump(mode="json"))
        first = "waiting for the live stream" if live else f"opened {self._log_path.name} ({len(self._log)} frames)"
        if self._pending_resume:
            first = f"resuming from the journal {self.journal_dir} …"
        self._snapshot = self._build_snapshot(message=first)
        self._thread = threading.Thread(target=self._run, name="bevpf-console-session", daemon=True)
        self._thread.start()

    @classmethod
    def open(
        cls,
        config: BevpfConfig,
        log_path: Path | str | Log | None,
        model_path: Path | str,
        **kwargs: Any,
    ) -> ConsoleSession:
        """Load the checkpoint (`load_network`) and start a session on it (keyword arguments as `__init__`)."""
        net, config = load_network(model_path, config, kwargs.get("device", "cpu"))
        return cls(config, log_path, net=net, model_path=model_path, **kwargs)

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
        """`GlobalLocalise` can run: the session runs BEV-Patch-PF."""
        return self._map_tiles is not None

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
        if self._journal is not None and not self._thread.is_alive():
            self._journal.close()

    def __enter__(self) -> ConsoleSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def list_logs(self, max_entries: int = 500) -> list[dict[str, Any]]:
        """The recordings below the data root (empty without one), for `LoadLog`.

        A recording is a ROS 2 bag folder (with `metadata.yaml`), a `.bag` / `.mcap` file, or for the
        TartanDrive source kinds a folder of that layout. Each entry: `path` (relative to the data
        root), `name`, `kind`, `size_bytes`, and the sidecar's `split` / `route` where present.
        Symbolic links that lead outside the data root are not followed (nor listed).
        """
        if self.dataset is not None:
            return self._dataset_logs(max_entries)
        if self.data_root is None or not self.data_root.is_dir():
            return []
        from bevpf_core.data.rosbag_reader import BagError, read_sidecar

        kind = self.config.source.kind
        entries: list[dict[str, Any]] = []
        root = self.data_root

        def inside(path: Path) -> bool:
            try:
                return path.resolve().is_relative_to(root)
            except (OSError, RuntimeError):  # a symlink loop, an unreadable folder
                return False

        def add(path: Path, what: str) -> None:
            size = (sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and inside(p))
                    if path.is_dir() else path.stat().st_size)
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
            try:
                children = sorted(folder.iterdir())
            except OSError:
                return
            for child in children:
                if len(entries) >= max_entries or child.name.startswith(".") or not inside(child):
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

    def _dataset_logs(self, max_entries: int) -> list[dict[str, Any]]:
        """The dataset's recordings on this console's map (`list_logs`); `path` is the recording's name."""
        return [
            {"path": rec.name, "name": rec.name, "kind": "recording", "size_bytes": size, "split": rec.split,
             "map": rec.map}
            for rec, _, size in list(self._dataset_logs_allowed.values())[:max_entries]
        ]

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
        lines += ["", "## Faults", ""]
        lines += [f"- {key.replace('_', ' ')}: {snap.faults.get(key, 0)}" for key in FAULT_KEYS]
        if snap.ingest is not None:
            ingest = snap.ingest
            refused = ", ".join(f"{k} {v}" for k, v in sorted(ingest["rejected"].items())) or "none"
            lines += [f"- live: {ingest['frames_emitted']} frames assembled, {ingest['frames_taken']} taken, "
                      f"{ingest['frames_dropped']} dropped (latest wins); refused: {refused}"]
        if self.journal_dir is not None:
            lines.append(f"- journal: `{self.journal_dir}`" + (f" ({snap.resumed})" if snap.resumed else ""))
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
        if self._pending_resume:
            self._resume()
        while True:
            try:
                timeout = self._wait_s()
                item = self._queue.get(timeout=timeout) if timeout is None or timeout > 0 else self._queue.get_nowait()
            except queue.Empty:
                item = None
            except Exception:  # noqa: BLE001 - the worker must not die: wait a little and look again
                logger.exception("console: the worker's wait failed")
                item, self._playing = None, False
            if item is not None:
                command, future = item
                if command is _STOP:
                    self._cancel_background("the session closed")
                    if self._journal is not None:
                        self._journal.close()
                    return
                try:
                    self._execute(command, future)
                except Exception as exc:  # noqa: BLE001 - a failure outside the handler (publishing, the journal)
                    logger.exception("console: %s failed outside its handler", type(command).__name__)
                    if not future.done():
                        future.set_exception(exc)
                continue
            try:
                if self._seek is not None:
                    self._advance_seek()
                elif self.live:
                    self._advance_live()
                elif self._playing:
                    self._advance_play()
            except Exception as exc:  # a failure outside a frame (frames are skipped in `_advance`): report it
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
        """How long the worker may wait for a command: None (no background work), 0, or until the next frame is due.

        Live, while following the stream or before the first initialisation, it does not wait here:
        it waits up to `LIVE_WAIT_S` for a frame on the slot instead.
        """
        if self._seek is not None:
            return 0.0
        if self.live:
            return 0.0 if self._playing or self._stepper.index is None else LIVE_IDLE_S
        if not self._playing:
            return None
        return min(_MAX_WAIT_S, max(0.0, self._due_wall() - time.monotonic()))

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
            self._journal_command(command, exc)
            self._add_event(text)
            self._publish(message=text, error=True)
            future.set_exception(exc)
            return
        self._journal_command(command, None)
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
            InitialiseFromGps: self._on_initialise_from_gps,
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
            ResetLiveSource: self._on_reset_live_source,
        }

    # -- command handlers (worker thread) -------------------------------------------------------------

    def _on_initialise(self, command: Initialise, future: Future) -> str:
        try:
            pose = np.asarray(command.pose_utm, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidCommand(f"pose_utm must be three numbers (x, y, theta), got {command.pose_utm!r}") from None
        return self._initialise(pose, command.sigma_xy_m, command.sigma_yaw_rad, "initialised")

    def _on_initialise_from_gps(self, command: InitialiseFromGps, future: Future) -> str:
        index = self._init_index()
        frame = self._frame(index)
        if frame.gps is None:
            raise NotReady(f"frame {index} has no GPS fix: initialise with a pose (click and drag on the map)")
        sigma_xy = command.sigma_xy_m
        if sigma_xy is None:
            cov = np.asarray(frame.gps.cov_xy_m2, dtype=np.float64)
            std = math.sqrt(max(float(np.linalg.eigvalsh(cov).max()), 0.0)) if np.isfinite(cov).all() else 0.0
            sigma_xy = max(self._params.init_sigma_xy_m, std)
        try:
            theta = float(command.theta)
        except (TypeError, ValueError):
            raise InvalidCommand(f"theta must be a number, got {command.theta!r}") from None
        pose = np.array([*np.asarray(frame.gps.xy_utm, dtype=np.float64), theta])
        return self._initialise(pose, sigma_xy, command.sigma_yaw_rad, "initialised at the GPS fix")

    def _initialise(self, pose: np.ndarray, sigma_xy_m: float | None, sigma_yaw_rad: float | None, what: str) -> str:
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise InvalidCommand(f"pose_utm must be a finite (x, y, theta), got {pose.tolist()}")
        for name, value in (("sigma_xy_m", sigma_xy_m), ("sigma_yaw_rad", sigma_yaw_rad)):
            if value is not None and not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise InvalidCommand(f"{name} must be a finite number ≥ 0, got {value!r}")
        index = self._init_index()
        init = _Init(index, "pose", pose.copy(), sigma_xy_m, sigma_yaw_rad)
        self._transaction(lambda: self._start(init))
        sx = self._params.init_sigma_xy_m if sigma_xy_m is None else sigma_xy_m
        sy = self._params.init_sigma_yaw_rad if sigma_yaw_rad is None else sigma_yaw_rad
        text = (f"{what} at frame {index}: ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.3f} rad), "
                f"spread {sx:g} m / {math.degrees(sy):.1f} deg")
        if self.live:
            self._start_following()
            text += "; following the live stream"
        self._add_event(text)
        return text

    def _on_global_localise(self, command: GlobalLocalise, future: Future) -> str:
        if self._map_tiles is None:
            raise NotAvailable(GLOBAL_INIT_UNAVAILABLE.format(method=self.method))
        index = self._init_index()
        init = _Init(index, "global", np.full(3, np.nan), region=self._search_region(command, index))
        self._transaction(lambda: self._start(init))
        result = self._last_search
        assert result is not None
        best = result.modes[0]
        xy = self.geomap.local_to_utm(best.pose_local[:2])
        text = (f"global localisation at frame {index} in the {init.region.describe()}: {len(result.modes)} "
                f"modes, the best ({xy[0]:.1f}, {xy[1]:.1f}, {best.pose_local[2]:.3f} rad) scores {best.score:.3f} "
                f"(z {best.z:.1f}); {result.searched_km2:.3f} km² searched in {result.timings_s['total']:.1f} s "
                f"({result.tiles_encoded} map tiles encoded); {self._params.num_particles} particles")
        if self.live:
            self._start_following()
        self._add_event(text)
        return text

    def _search_region(self, command: GlobalLocalise, index: int) -> SearchRegion:
        """The UTM region a `GlobalLocalise` searches (its "auto" / "gps" resolved at frame `index`).

        Raises:
            InvalidCommand: not a region; a GPS fix without a usable covariance ("gps"); a whole-map
                search of a large map; a region off the map. NotReady: "gps" and no fix.
        """
        def number(value: Any) -> bool:
            return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)

        if not (number(command.k_sigma) and command.k_sigma > 0):
            raise InvalidCommand(f"k_sigma must be a finite number > 0, got {command.k_sigma!r}")
        if not (number(command.min_radius_m) and command.min_radius_m >= 0):
            raise InvalidCommand(f"min_radius_m must be a finite number ≥ 0, got {command.min_radius_m!r}")
        why = ""  # why "auto" fell back to the whole map
        wanted = command.region
        if isinstance(wanted, SearchRegion):
            region = wanted
        elif wanted in ("auto", "gps"):
            fix = self._newest_gps(index)
            if fix is None:
                if wanted == "gps":
                    raise NotReady(f"no GPS fix at frame {index} or the frames before it the search uses: "
                                   f"{GIVE_A_REGION}")
                region, why = SearchRegion.whole_map(), f"no GPS fix at frame {index}, and "
            else:
                try:
                    region = SearchRegion.from_gps(fix[1].xy_utm, fix[1].cov_xy_m2, k_sigma=command.k_sigma,
                                                   min_radius_m=command.min_radius_m)
                except ValueError as exc:
                    if wanted == "gps":
                        raise InvalidCommand(f"the GPS fix of frame {fix[0]}: {exc}") from None
                    region, why = SearchRegion.whole_map(), f"the GPS fix of frame {fix[0]} is unusable ({exc}), and "
        else:
            raise InvalidCommand(f"region must be a SearchRegion, 'auto' or 'gps', got {wanted!r}")
        if region.kind == "map":
            height, width = self.geomap.shape
            try:
                check_whole_map(height * width * self.geomap.res_m_per_px**2 / 1e6, self.whole_map_max_km2)
            except ValueError as exc:
                raise InvalidCommand(f"{why}{exc}") from None
        west, south, east, north = self.geomap.bounds_utm
        if not region.intersects_box((west, south), (east, north)):
            raise InvalidCommand(f"the search region ({region.describe()}, UTM) lies outside the map (UTM x "
                                 f"{west:.1f} … {east:.1f}, y {south:.1f} … {north:.1f})")
        return region

    def _search_frames(self, index: int) -> list[Frame]:
        """The frames a global search at frame `index` uses: up to `global_init.frames` ending there
        (the readable run of them: a live log may have released older frames)."""
        frames = [self._frame(index)]
        for k in range(index - 1, max(index - self.config.global_init.frames, -1), -1):
            try:
                frames.insert(0, self._frame(k))
            except Exception:  # noqa: BLE001 - released or unreadable: search with the newer frames
                break
        return frames

    def _newest_gps(self, index: int) -> tuple[int, Any] | None:
        """(frame index, fix) of the newest GPS fix among the search's frames at `index`, or None."""
        frames = self._search_frames(index)
        for offset, frame in enumerate(reversed(frames)):
            if frame.gps is not None:
                return index - offset, frame.gps
        return None

    def _global_particles(self, init: _Init) -> ParticleSet:
        """Search `init.region` from the frames up to `init.frame`; particles at the modes (map-local)."""
        assert self._map_tiles is not None and init.region is not None
        frames = self._search_frames(init.frame)
        bevs = [self.model.observe(frame).bev for frame in frames]
        odom = np.stack([np.asarray(frame.odom_pose, dtype=np.float64) for frame in frames])
        search = self.config.global_init
        self._search_published = 0.0
        try:
            result = global_localize(self.net, self._map_tiles, bevs, relative_poses(odom), search,
                                     region=init.region.translated(-self.geomap.origin_utm),
                                     max_whole_map_km2=self.whole_map_max_km2, progress=self._search_progress)
        finally:
            self._work_progress = None
        self._last_search = result
        pf = self._localizer.pf
        return particles_from_modes(
            result.modes, self._params.num_particles, search.sigma_xy_m, search.sigma_yaw_rad,
            self._localizer.generator, temperature=search.mode_temperature,
            timestamp_s=float(frames[-1].timestamp_s), device=pf.device, dtype=pf.dtype,
        )

    def _search_progress(self, done: int, total: int) -> None:
        """A running global search: show its tiles in a snapshot (at most every `_SEARCH_PUBLISH_S`)."""
        self._work_progress = (done, total)
        now = time.monotonic()
        if done == total or now - self._search_published >= _SEARCH_PUBLISH_S:
            self._search_published = now
            self._publish(message=f"global localisation: encoding the region's map features, tile {done} of {total}")

    def _on_reset(self, command: Reset, future: Future) -> str:
        cursor = self._cursor if self._stepper.index is None else self._stepper.index
        self._fresh_log_state(cursor)
        self._journal_op("fresh", cursor=cursor)
        text = f"reset: not initialised; the next initialisation starts at frame {cursor}"
        if self.live:
            text = "reset: not initialised; the next initialisation starts at the newest live frame"
        self._add_event(text)
        return text

    def _on_play(self, command: Play, future: Future) -> str | None:
        self._require_started()
        if self.live:
            if not self._playing:
                self._start_following()
            return f"following the live stream from frame {self._stepper.index}"
        if self._stepper.at_end:
            raise NotReady(f"frame {self._stepper.index} is the last of the log: seek or step back first")
        if not self._playing:
            self._start_following()
            self._rebase_play()
        return f"playing from frame {self._stepper.index} at {self._speed:g}x"

    def _on_pause(self, command: Pause, future: Future) -> str:
        # The seek or the playback was stopped in `_execute`.
        where = self._stepper.index if self._stepper.index is not None else self._cursor
        if self.live and self._stepper.index is not None:
            return f"paused at frame {where}: live frames are dropped until Play"
        return f"paused at frame {where}"

    def _on_step_forward(self, command: StepForward, future: Future) -> str | None:
        self._require_started()
        if self._stepper.at_end:
            if not self.live:
                raise NotReady(f"frame {self._stepper.index} is the last of the log")
            if not self._take_live(self._stepper.index + 1, LIVE_STEP_WAIT_S):
                raise NotReady(f"no new live frame within {LIVE_STEP_WAIT_S:g} s (frame {self._stepper.index} is the newest)")
        return self._advance()

    def _on_step_back(self, command: StepBack, future: Future) -> str:
        self._require_started()
        target = self._stepper.index - 1
        self._restore(target, "step back")
        return f"stepped back to frame {target}"

    def _on_seek(self, command: Seek, future: Future) -> Any:
        target = self._seek_target(command)
        if self._stepper.index is None:
            if self.live:
                raise NotReady("live: before the first initialisation the cursor follows the newest frame")
            self._cursor = target
            self._journal_op("cursor", frame=target)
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
        if isinstance(factor, bool) or not (isinstance(factor, int | float) and math.isfinite(factor)
                                            and MIN_SPEED <= factor <= MAX_SPEED):
            raise InvalidCommand(f"speed factor must be in [{MIN_SPEED:g}, {MAX_SPEED:g}], got {factor!r}")
        self._speed = float(factor)
        self._journal_op("speed", factor=self._speed)
        if self._playing and not self.live:
            self._rebase_play()
        return f"speed {self._speed:g}x"

    def _on_set_params(self, command: SetParams, future: Future) -> str:
        try:
            params = FilterConfig.model_validate({**self._params.model_dump(), **dict(command.values)})
        except ValidationError as err:
            raise InvalidCommand(_format_validation(err)) from None
        except TypeError as err:  # keys that are not strings
            raise InvalidCommand(f"parameters must map names to values: {err}") from None
        if params.num_particles > MAX_PARTICLES:
            raise InvalidCommand(f"parameter 'num_particles': at most {MAX_PARTICLES} in the console, "
                                 f"got {params.num_particles}")
        for key, value in params.model_dump().items():
            numbers = value if isinstance(value, tuple | list) else (value,)
            if any(isinstance(v, float) and not math.isfinite(v) for v in numbers):
                raise InvalidCommand(f"parameter '{key}' must be finite, got {value!r}")
        _check_attenuation(params)
        return self._apply_params(params, "params")

    def _on_reset_params(self, command: ResetParams, future: Future) -> str:
        return self._apply_params(self._config_params.model_copy(deep=True), "params reset to the config")

    def _on_rerun(self, command: Rerun, future: Future) -> str:
        self._require_started()
        k = self._stepper.index
        entry = self._kept.get(k)
        if entry is None:
            raise NotReady(f"frame {k}'s state is no longer kept")
        message = None
        if entry.init.frame == k:
            self._transaction(lambda: self._start(entry.init))
        else:
            self._restore(k - 1, "re-run")
            message = self._advance()
        text = f"re-ran frame {k} with the current parameters" + (f" ({message})" if message else "")
        self._add_event(text)
        return text

    def _on_load_log(self, command: LoadLog, future: Future) -> str:
        if self.live:
            raise InvalidCommand("this console runs on a live source: it opens no logs")
        if self.dataset is not None:
            raw = command.path
            if not isinstance(raw, str | Path) or not str(raw) or len(str(raw)) > 4096 or "\x00" in str(raw):
                raise InvalidCommand(f"log must be a recording's name (at most 4096 characters), got {str(raw)[:80]!r}")
            return self._load_dataset_log(str(raw))
        if self.data_root is None:
            raise InvalidCommand("no data root: start the console with --data-root DIR to open other logs")
        raw = command.path
        if not isinstance(raw, str | Path) or not str(raw) or len(str(raw)) > 4096 or "\x00" in str(raw):
            raise InvalidCommand(f"log path must be a non-empty path of at most 4096 characters, got {str(raw)[:80]!r}")

        try:
            path = Path(raw)
            path = (path if path.is_absolute() else self.data_root / path).resolve()
            inside = path.is_relative_to(self.data_root)
            exists = inside and path.exists()
        except (OSError, RuntimeError, ValueError) as exc:  # too long, a symlink loop
            raise InvalidCommand(f"{str(raw)[:200]}: not a usable path ({exc})") from None
        if not inside:
            raise InvalidCommand(f"{raw}: outside the data root {self.data_root}")
        if not exists:
            raise FileNotFoundError(f"{raw}: no such log under the data root {self.data_root}")
        self._switch_log(path)
        self._journal_op("load", log=str(path))
        text = f"opened {path.name} ({len(self._log)} frames)"
        self._add_event(text)
        return text

    def _load_dataset_log(self, name: str) -> str:
        """`LoadLog` on a dataset: a recording of it on this map, by name (or by its path)."""
        by_name = {rec.name: path for path, (rec, _, _) in self._dataset_logs_allowed.items()}
        path = by_name.get(name)
        if path is None:
            try:
                candidate = Path(name).resolve()
            except (OSError, RuntimeError, ValueError):
                candidate = None
            path = candidate if candidate in self._dataset_logs_allowed else None
        if path is None:
            known = ", ".join(by_name) or "none"
            raise InvalidCommand(f"{name[:200]}: not a recording of dataset {self.dataset.name!r} on this map "
                                 f"(its recordings here: {known})")
        self._switch_log(path)
        self._journal_op("load", log=str(path))
        text = f"opened {self._dataset_logs_allowed[path][0].name} ({len(self._log)} frames)"
        self._add_event(text)
        return text

    def _on_reset_live_source(self, command: ResetLiveSource, future: Future) -> str:
        if not self.live or self.assembler is None:
            raise NotAvailable("this console has no live source")
        self.assembler.reset()
        self._log = self._new_live_log()
        self.assembler.slot.take(timeout=0)  # a frame of the old stream
        self._fresh_log_state(0)
        self._journal_op("live_reset")
        text = "live source reset: the robot's streams and the live frames are forgotten; initialise again"
        self._add_event(text)
        return text

    # -- helpers (worker thread) -------------------------------------------------------------------

    def _open_log(self, path: Path) -> Log:
        from bevpf_core.data.loginfo import open_log
        from bevpf_core.data.rosbag_reader import read_sidecar, sidecar_path

        if not path.exists():
            raise FileNotFoundError(f"{path}: no such log")
        allowed = self._dataset_logs_allowed.get(path.resolve())
        if allowed is not None:  # a dataset's recording: its own source config, the dataset's map
            log = open_log(path, allowed[1], require_depth=True)
            if len(log) == 0:
                raise InvalidCommand(f"{path}: the log has no frames")
            return log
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

    def _switch_log(self, path: Path) -> None:
        """Open another log and start fresh on it (the current one stays open if it cannot be opened)."""
        try:
            log = self._open_log(path)
        except (FileNotFoundError, CommandError):
            raise
        except Exception as exc:  # not a recording the source config can read
            raise InvalidCommand(f"{path}: cannot be opened as a log ({type(exc).__name__}: {exc})") from None
        if hasattr(self._log, "close"):
            self._log.close()
        self._log, self._log_path = log, path
        self._fresh_log_state()

    def _new_live_log(self) -> LiveLog:
        assert self.assembler is not None
        return LiveLog(self.assembler.slot, metadata={"name": "live", "utm_epsg": self.geomap.epsg},
                       memory_budget_bytes=self._live_budget)

    def _fresh_log_state(self, cursor: int = 0) -> None:
        """A new stepper on the current log, nothing kept, the generator reseeded."""
        self._localizer.generator.manual_seed(self.seed)
        self._view = _CheckedLog(self._log)
        self._stepper = RunStepper(self._view, self.geomap, self._localizer)
        self._kept: dict[int, _Kept] = {}
        self._rows = _Rows(len(self._log), keep=2 * self.history_limit if self.live else None)
        self._init: _Init | None = None
        self._cursor = int(cursor)
        self._observed = None
        stamps = np.asarray(self._log.timestamps_s, dtype=np.float64)
        self._stamps = stamps
        self._stamp_buffer, self._num_stamps = stamps.copy(), stamps.shape[0]  # live: grows in `_sync_log`
        period = float(np.median(np.diff(stamps))) if len(stamps) > 1 and not self.live else math.nan
        self._log_rate_hz = 1.0 / period if math.isfinite(period) and period > 0 else None

    def _sync_log(self) -> None:
        """After a live log grew by the frames the worker took: their stamps (appended, amortised)."""
        n, have = len(self._log), self._num_stamps
        if n == have:
            return
        if n > self._stamp_buffer.shape[0]:
            self._stamp_buffer = np.concatenate([self._stamp_buffer, np.zeros(max(n, self._stamp_buffer.shape[0]))])
        for i in range(have, n):
            self._stamp_buffer[i] = self._log[i].timestamp_s  # in memory (a live frame): no decoding
        self._num_stamps = n
        self._stamps = self._stamp_buffer[:n]

    def _take_live(self, index: int, timeout: float = LIVE_WAIT_S) -> bool:
        """Live: make frame `index` available, waiting up to `timeout` for the slot."""
        try:
            got = self._log.wait_for(index, timeout=timeout)
        except ValueError as exc:  # a frame not after the last (the robot's clock went back): reset the source
            self._faults["frames_skipped"] += 1
            self._add_event(f"live frame refused: {exc} (if the robot restarted, reset the live source)")
            return False
        self._sync_log()
        return got

    def _require_started(self) -> None:
        if self._stepper.index is None:
            raise NotReady("the filter is not initialised: initialise the pose first (click and drag on the map, "
                           "or POST /api/init)")

    def _init_index(self) -> int:
        """The frame an initialisation starts at (the cursor before the first, else the current frame)."""
        if len(self._log) == 0:
            raise NotReady("no live frame has arrived yet: start the robot's stream (the ROS 2 bridge, or "
                           "bevpf replay) and initialise then")
        return self._cursor if self._stepper.index is None else self._stepper.index

    def _next_index(self) -> int:
        return self._cursor if self._stepper.index is None else self._stepper.index + 1

    def _seek_target(self, command: Seek) -> int:
        n = len(self._log)
        if (command.frame is None) == (command.time_s is None):
            raise InvalidCommand("seek: give exactly one of frame and time_s")
        if n == 0:
            raise NotReady("seek: no frame yet")
        if command.frame is not None:
            if isinstance(command.frame, bool) or not isinstance(command.frame, int | np.integer):
                raise InvalidCommand(f"seek: frame must be an integer, got {command.frame!r}")
            if not 0 <= command.frame < n:
                raise InvalidCommand(f"seek: frame {command.frame} is outside the log's frames 0 … {n - 1}")
            return int(command.frame)
        t = command.time_s
        duration = float(self._stamps[-1] - self._stamps[0])
        if (isinstance(t, bool) or not (isinstance(t, int | float) and math.isfinite(t))
                or not -1e-6 <= t <= duration + 1e-6):
            raise InvalidCommand(f"seek: time_s {t!r} is outside the log's 0 … {duration:.3f} s")
        return int(np.argmin(np.abs(self._stamps - (self._stamps[0] + float(t)))))

    def _transaction(self, run: Callable[[], Any]) -> Any:
        """Run a change of the filter state; if it raises, the stepper is exactly where it was."""
        before = self._stepper.checkpoint() if self._stepper.index is not None else None
        generator = self._localizer.generator.get_state()
        init = self._init
        try:
            return run()
        except BaseException:
            if before is not None:
                self._stepper.restore(before)
            else:
                self._stepper.reset()
                self._localizer.generator.set_state(generator)
            self._init = init
            raise

    def _start(self, init: _Init, *, recovery: bool = False) -> None:
        """Initialise the stepper at `init.frame` (a pose or the global initialisation) and keep the state."""
        if init.kind == "pose":
            self._process(
                lambda: self._stepper.start(init.frame, init.anchor_utm, sigma_xy_m=init.sigma_xy_m,
                                            sigma_yaw_rad=init.sigma_yaw_rad),
                init,
            )
        else:
            particles = self._global_particles(init)
            # Dead reckoning is anchored at the first estimate: the record is completed once it exists.
            self._process(lambda: self._stepper.start_from_particles(init.frame, particles), init,
                          anchor_from_result=True)
        region = None if init.region is None else init.region.to_dict()
        self._journal_op("start", frame=init.frame, kind=init.kind,
                         pose=None if init.kind == "global" else init.anchor_utm.tolist(),
                         sigma_xy_m=init.sigma_xy_m, sigma_yaw_rad=init.sigma_yaw_rad, recovery=recovery,
                         region=region, **self._estimate_fields())

    def _process(self, run: Callable[[], FrameResult | None], init: _Init | None = None, *,
                 anchor_from_result: bool = False) -> FrameResult | None:
        """Process one frame with the stepper, then drop the states ahead of it and keep its state.

        Raises:
            _NonFiniteEstimate: the estimate is not finite (nothing was recorded; the caller restores).
        """
        result = run()
        if result is not None and not np.isfinite(result.pose_utm).all():
            raise _NonFiniteEstimate(f"the estimate {np.round(result.pose_utm, 3).tolist()} is not finite")
        k = self._stepper.index
        if init is not None:
            if anchor_from_result:
                anchor = result.pose_utm.copy() if result is not None else np.full(3, np.nan)
                init = dataclasses.replace(init, anchor_utm=anchor)
            odom = None if result is None else np.asarray(result.odom_pose, dtype=np.float64).copy()
            self._init = init = dataclasses.replace(init, anchor_odom=odom)
        assert self._init is not None
        self._drop_after(k)
        if result is not None:
            self._rows.write(result, self._frame(k))
            info = result.step_info
            if info is not None and info.degenerate:
                self._faults["degenerate_updates"] += 1
                self._add_event(f"frame {k}: {info.reason}")
            if self._view.cleaned(k):
                self._faults["depth_cleaned"] += 1
            self._journal_row(result)
        self._keep(k)
        if self._seek is None and self._playing:
            self._play_times.append(time.monotonic())
        return result

    def _advance(self) -> str | None:
        """Process the next frame; returns a message when it had to be skipped or recovered.

        A frame that cannot be read or processed is skipped (the filter state is what it was, the
        next increment spans it); an estimate that is not finite re-initialises around the last one.
        """
        k = self._stepper.index
        before = self._stepper.checkpoint()
        try:
            self._transaction(lambda: self._process(self._stepper.step))
        except _NonFiniteEstimate as exc:
            return self._recover(before, k + 1, str(exc))
        except Exception as exc:  # a frame that cannot be read (corrupt), checked (BadFrame) or processed
            if isinstance(exc, ValueError | IndexError):  # the data's fault: the message says what was wrong
                logger.warning("console: frame %d skipped: %s", k + 1, exc)
            else:
                logger.exception("console: frame %d could not be processed", k + 1)
            return self._skip(before, k + 1, f"{type(exc).__name__}: {exc}")
        self._journal_op("step", frame=k + 1, **self._estimate_fields())
        return None

    def _skip(self, before: StepperCheckpoint, j: int, why: str) -> str:
        """Go past frame j without processing it: the state of frame j − 1, with frame j as the last one."""
        self._stepper.restore(before)
        self._stepper.skip_next()
        self._drop_after(j - 1)
        self._rows.skip(j)
        self._kept[j] = _Kept(self._stepper.checkpoint(), self._init)
        self._faults["frames_skipped"] += 1
        text = f"frame {j} skipped: {why}"
        self._add_event(text)
        self._journal_op("skip", frame=j, error=why)
        if self._seek is None and self._playing:
            self._play_times.append(time.monotonic())
        return text

    def _recover(self, before: StepperCheckpoint, j: int, why: str) -> str:
        """Re-initialise at frame j around the last finite estimate, carried there by the odometry."""
        last = before.result
        anchor = last.pose_utm if last is not None else (None if self._init is None else self._init.anchor_utm)
        if anchor is None or not np.isfinite(anchor).all():
            return self._skip(before, j, f"{why}; no finite estimate to re-initialise around")
        self._stepper.restore(before)
        pose = self._stepper.carried_pose(anchor, j)
        init = _Init(j, "pose", pose.copy())
        try:
            self._transaction(lambda: self._start(init, recovery=True))
        except Exception as exc:
            return self._skip(before, j, f"{why}; re-initialising around the last finite estimate failed: {exc}")
        self._faults["estimate_recoveries"] += 1
        origin = f" (frame {last.index})" if last is not None else ""
        text = (f"frame {j}: {why}: re-initialised around the last finite estimate{origin}, carried by the "
                f"odometry to ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.3f} rad)")
        self._add_event(text)
        return text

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
        self._rows.clear_after(k)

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
        self._journal_op("restore", frame=target)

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
        self._journal_op("params", values=params.model_dump(mode="json"))
        text = f"{what}: {', '.join(changes) if changes else 'no change'}"
        if changes:
            self._add_event(text + (f" (from frame {k + 1})" if k is not None else ""))
        return text

    def _start_following(self) -> None:
        self._playing = True
        self._play_times.clear()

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

    def _live_rate_hz(self, frames_emitted: int) -> float | None:
        """Live: frames assembled per second over the last ~5 s."""
        now = time.monotonic()
        rates = self._ingest_rates
        rates.append((now, frames_emitted))
        while len(rates) > 2 and now - rates[0][0] > 5.0:
            rates.popleft()
        span = rates[-1][0] - rates[0][0]
        return (rates[-1][1] - rates[0][1]) / span if span >= 0.5 else None

    def _stop_playing(self, why: str) -> None:
        """Stop playback; the event records the achieved rate against the log's."""
        rate = self._play_rate_hz()
        self._playing = False
        self._play_times.clear()
        text = f"{'following the live stream' if self.live else 'playback'} {why} at frame {self._stepper.index}"
        if rate is not None and self._log_rate_hz:
            text += (f": {rate:.2f} frames/s achieved for {self._log_rate_hz * self._speed:.2f} wanted "
                     f"({self._log_rate_hz:.2f} Hz × {self._speed:g})")
        elif rate is not None:
            text += f": {rate:.2f} frames/s"
        self._add_event(text)

    def _advance_play(self) -> None:
        if time.monotonic() - self._due_wall() > 0.25:  # slower than the log: run as fast as the filter allows
            self._play_anchor = (time.monotonic(), float(self._stamps[self._stepper.index + 1]))
        message = self._advance()
        if self._stepper.at_end:
            self._stop_playing("reached the end of the log")
            self._publish(message=message or f"reached the end of the log (frame {self._stepper.index})")
            return
        self._publish(message=message)

    def _advance_seek(self) -> None:
        job = self._seek
        assert job is not None
        message = self._advance()
        if self._stepper.index >= job.target or self._stepper.at_end:
            self._seek = None
            self._publish(message=message or f"reached frame {self._stepper.index}")
            job.future.set_result(self._snapshot)
        else:
            self._publish(message=message or f"seeking to frame {job.target}")

    def _advance_live(self) -> None:
        """Live: before the first initialisation, move the cursor to the newest frame; while following,
        process the next frame when it is there; otherwise refresh the ingest counters."""
        k = self._stepper.index
        if k is None:
            if not self._take_live(len(self._log)):
                self._refresh_ingest()
                return
            self._cursor = len(self._log) - 1
            if self._auto_init is None:
                self._publish(message=None)
                return
            init, self._auto_init = dataclasses.replace(self._auto_init, frame=self._cursor), None
            try:
                self._transaction(lambda: self._start(init))
            except Exception as exc:  # noqa: BLE001 - the operator initialises by hand then
                text = f"resume: re-initialising around the journal's last estimate failed: {exc}"
                self._add_event(text)
                self._publish(message=text, error=True)
                return
            self._start_following()
            text = (f"resumed: initialised at frame {self._cursor} around the journal's last estimate "
                    f"({init.anchor_utm[0]:.2f}, {init.anchor_utm[1]:.2f}, {init.anchor_utm[2]:.3f} rad); "
                    "following the live stream")
            self._add_event(text)
            self._publish(message=text)
            return
        if not self._playing:
            self._refresh_ingest()
            return
        if k + 1 >= len(self._log) and not self._take_live(k + 1):
            self._refresh_ingest()
            return
        self._publish(message=self._advance())

    def _refresh_ingest(self) -> None:
        """Live: publish when the ingest counters changed (at most twice a second)."""
        assert self.assembler is not None
        stats = self.assembler.stats()
        seen = (sum(stats.received.values()), stats.frames_dropped, stats.frames_emitted)
        if seen != self._ingest_seen and time.monotonic() - self._last_publish >= 0.5:
            self._ingest_seen = seen
            self._publish(message=self._snapshot.message)

    def _frame(self, k: int) -> Frame:
        return self._view[k]

    def _frame_or_none(self, k: int) -> Frame | None:
        if not 0 <= k < len(self._log):
            return None
        try:
            return self._frame(k)
        except Exception:  # noqa: BLE001 - a corrupt or released frame: the snapshot shows none
            return None

    def _result_with_observation(self) -> FrameResult | None:
        """The current result; a kept one that lost its observation gets it recomputed (deterministic)."""
        result = self._stepper.last
        if result is None or result.observation is not None or not hasattr(self.model, "observe"):
            return result
        if self._observed is not None and self._observed[0] == id(result):
            return self._observed[1]
        try:
            observation = self.model.observe(self._frame(result.index))
        except Exception:  # noqa: BLE001 - a released live frame: no observation to show
            return result
        full = dataclasses.replace(result, observation=observation)
        self._observed = (id(result), full)
        return full

    def _add_event(self, text: str) -> None:
        stamp = datetime.datetime.now().strftime("%H:%M:%S")
        self._events.append(f"{stamp} {text}")
        self._journal_write("event", text=text)

    def _history(self) -> TrackHistory:
        k = self._stepper.index
        rows = self._rows
        if k is None or not rows.in_chain(k):
            return TrackHistory.empty()
        lo = rows.run_start(k)
        sel = rows.processed(lo, k)  # the processed frames (skipped ones have no row)
        if sel.size == 0:
            return TrackHistory.empty()
        csv = rows.take("csv", sel)
        est = csv[:, 1:4].copy()
        gt = rows.take("gt", sel)
        odom = np.full_like(est, np.nan)
        init = self._init
        if init is not None and np.isfinite(init.anchor_utm).all() and init.anchor_odom is not None:
            anchor = init.anchor_utm
            seq = torch.as_tensor(np.vstack([init.anchor_odom, rows.take("odom", sel)]))
            odom = dead_reckoning(seq, torch.tensor([0.0, 0.0, float(anchor[2])], dtype=torch.float64)).numpy()[1:]
            odom[:, :2] += anchor[:2]
            odom[:, 2] = _wrap(odom[:, 2])
        error = np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1])
        col = CSV_COLUMNS.index
        return TrackHistory(
            frame=_frozen(sel.astype(np.int64)),
            t=_frozen(csv[:, col("t")].copy()),
            est_utm=_frozen(est),
            gt_utm=_frozen(gt),
            odom_utm=_frozen(odom),
            gps_utm=_frozen(rows.take("gps", sel)),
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
        frame = self._frame_or_none(shown)
        if error:
            status: Status = "error"
        elif k is None:
            status = "idle"
        elif self._playing:
            status = "playing"
        elif stepper.at_end and not self.live:
            status = "at_end"
        else:
            status = "ready"
        rate = self._play_rate_hz() if self._playing else None
        job = self._seek
        cache = getattr(self.model, "cache", None)
        stamp = None
        if frame is not None:
            stamp = float(frame.timestamp_s)
        elif 0 <= shown < self._stamps.shape[0]:
            stamp = float(self._stamps[shown])
        ingest = log_rate = None
        if self.assembler is not None:
            stats = self.assembler.stats()
            ingest = MappingProxyType({**stats.to_dict(), "frames_in_log": len(self._log),
                                       "frames_released": getattr(self._log, "released", 0)})
            log_rate = self._live_rate_hz(stats.frames_emitted)
        else:
            log_rate = self._log_rate_hz
        progress = None if job is None else (k - job.start, job.target - job.start)
        return SessionSnapshot(
            version=self._version,
            log_name=self._log_path.name,
            log_path=str(self._log_path),
            num_frames=len(self._log),
            frame_index=k,
            timestamp_s=stamp,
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
            progress=self._work_progress if progress is None else progress,
            achieved_rate_hz=rate,
            log_rate_hz=log_rate,
            init_frame=None if self._init is None or k is None else self._init.frame,
            earliest_frame=min(self._kept) if self._kept else None,
            cursor_frame=shown,
            log_start_s=float(self._stamps[0]) if self._stamps.shape[0] else 0.0,
            live=self.live,
            ingest=ingest,
            faults=MappingProxyType(dict(self._faults)),
            resumed=self._resumed,
        )

    def _publish(self, message: str | None, error: bool = False) -> None:
        self._version += 1
        self._last_publish = time.monotonic()
        self._snapshot = self._build_snapshot(message, error)
        with self._subscribers_lock:
            callbacks = list(self._subscribers)
        for callback in callbacks:
            try:
                callback(self._snapshot)
            except Exception:
                logger.exception("console: a snapshot subscriber failed")

    # -- the journal (worker thread) -----------------------------------------------------------------

    def _journal_log_name(self) -> str:
        """The current log as the journal names it: "live", or the log's absolute path."""
        return "live" if self.live else str(self._log_path.resolve())

    def _session_record(self, resumed: bool) -> dict[str, Any]:
        return {
            "v": JOURNAL_VERSION,
            "mode": "live" if self.live else "log",
            "log": self._journal_log_name(),
            "map": str(Path(self.config.map.path).resolve()),
            "method": self.method,
            "seed": self.seed,
            "aerial_cache": self.aerial_cache,
            "history_limit": self.history_limit,
            "model": None if self.model_path is None else str(self.model_path.resolve()),
            "device": self.device,
            "config_params": self._config_params.model_dump(mode="json"),
            "resumed": resumed,
        }

    def _check_journal(self, records: list[dict[str, Any]]) -> None:
        """Refuse a journal written by a console that would not replay it the same way."""
        sessions = [r for r in records if r.get("type") == "session"]
        if not sessions:
            if records:
                raise ValueError(f"--journal {self.journal_dir}: {JOURNAL_NAME} has no session record")
            return
        written, mine = sessions[-1], self._session_record(False)
        if written.get("v") != JOURNAL_VERSION:
            raise ValueError(f"--journal {self.journal_dir}: journal version {written.get('v')!r}, "
                             f"this console writes version {JOURNAL_VERSION}")
        for key in _JOURNAL_MUST_MATCH:
            if written.get(key) != mine[key]:
                raise ValueError(
                    f"--journal {self.journal_dir}: written by a console with {key} = {written.get(key)!r}, this "
                    f"one has {mine[key]!r}: a resume would not reproduce its state (use another journal folder, "
                    "or remove this one)"
                )

    def _journal_write(self, type: str, **fields: Any) -> None:
        if self._journal is None or self._replaying:
            return
        try:
            self._journal.write(type, **fields)
        except (OSError, ValueError) as exc:
            self._journal_failed(exc)

    def _journal_op(self, op: str, **fields: Any) -> None:
        self._journal_write("op", op=op, **fields)
        if op in ("load", "fresh", "live_reset") and self._journal is not None and not self._replaying:
            try:
                self._journal.new_trajectory()
            except OSError as exc:
                self._journal_failed(exc)

    def _journal_row(self, result: FrameResult) -> None:
        if self._journal is None or self._replaying:
            return
        try:
            self._journal.write_row(result)
        except OSError as exc:
            self._journal_failed(exc)

    def _journal_failed(self, exc: Exception) -> None:
        logger.error("console: the journal %s cannot be written (%s): journaling stopped", self.journal_dir, exc)
        journal, self._journal = self._journal, None
        if journal is not None:
            journal.close()
        self._add_event(f"journal {self.journal_dir}: cannot be written ({exc}): journaling stopped")

    def _journal_command(self, command: Any, error: BaseException | None) -> None:
        if self._journal is None:
            return
        args = {f.name: getattr(command, f.name) for f in dataclasses.fields(command)}
        self._journal_write("command", command=type(command).__name__, args=args, ok=error is None,
                            error=None if error is None else f"{type(error).__name__}: {error}")

    def _estimate_fields(self) -> dict[str, Any]:
        """The journal's record of the current estimate: its stamp, pose (UTM) and std per axis."""
        last = self._stepper.last
        if last is None:
            return {"t": None, "estimate": None, "sigma": None}
        sigma = np.sqrt(np.clip(np.diag(last.covariance), 0.0, None))
        return {"t": float(last.timestamp_s), "estimate": last.pose_utm.tolist(), "sigma": sigma.tolist()}

    def _resume(self) -> None:
        """Reach the journal's state (worker thread, before any command); see the module docstring."""
        ops, self._pending_resume = self._pending_resume, []
        self._replaying = True
        try:
            text = self._resume_live(ops) if self.live else self._replay(ops)
        except Exception as exc:  # noqa: BLE001 - start fresh, and say so
            logger.exception("console: resuming from the journal %s failed", self.journal_dir)
            self._replaying = False
            self._work_progress = None
            if not self.live:
                self._fresh_log_state()
            self._journal_op("load", log=self._journal_log_name())
            self._journal_op("params", values=self._params.model_dump(mode="json"))
            text = (f"resuming from the journal {self.journal_dir} failed ({type(exc).__name__}: {exc}): "
                    f"started fresh on {self._log_path.name}")
            self._resumed = text
            self._add_event(text)
            self._publish(message=text, error=True)
            return
        finally:
            self._replaying = False
            self._work_progress = None
        self._resumed = text
        self._add_event(text)
        self._publish(message=text)

    def _replay(self, ops: list[dict[str, Any]]) -> str:
        kinds = [op.get("op") for op in ops]
        cuts = [i for i, kind in enumerate(kinds) if kind in ("load", "fresh")]
        if not cuts:
            raise ValueError("the journal has no 'load' operation to start from")
        cut = cuts[-1]
        log = next(op["log"] for op in reversed(ops[: cut + 1]) if op.get("op") == "load")
        params = next((op for op in reversed(ops[:cut]) if op.get("op") == "params"), None)
        speed = next((op for op in reversed(ops[:cut]) if op.get("op") == "speed"), None)
        if log != self._journal_log_name():
            self._switch_log(Path(log))
        if params is not None:
            self._apply_params(FilterConfig.model_validate(params["values"]), "resume")
        if speed is not None:
            self._speed = float(speed["factor"])
        self._fresh_log_state(int(ops[cut].get("cursor", 0)) if kinds[cut] == "fresh" else 0)
        todo = ops[cut + 1 :]
        frames = 0
        differ: list[tuple[int, float]] = []
        shown = time.monotonic()
        for i, op in enumerate(todo):
            if self._closed:
                return f"resume stopped after {i} of {len(todo)} operations: the session closed"
            diff = self._replay_op(op)
            if op.get("op") in ("start", "step"):
                frames += 1
                if diff is not None:
                    differ.append((self._stepper.index, diff))
            if time.monotonic() - shown > 0.5:
                shown = time.monotonic()
                self._work_progress = (i + 1, len(todo))
                self._publish(message=f"resuming from the journal: operation {i + 1} of {len(todo)}")
        where = "not initialised" if self._stepper.index is None else f"at frame {self._stepper.index}"
        text = (f"resumed from the journal {self.journal_dir}: {len(todo)} operations replayed on "
                f"{self._log_path.name} ({frames} frames processed), {where}")
        if differ:
            k, d = differ[0]
            text += f"; {len(differ)} estimates differ from the journal's, first at frame {k} by {d:.3g} m"
        else:
            text += "; every estimate identical to the journal's"
        return text

    def _replay_op(self, op: dict[str, Any]) -> float | None:
        """Apply one journaled operation; for start / step, the distance of the estimate from the journal's
        (None when identical)."""
        kind = op.get("op")
        if kind == "params":
            self._apply_params(FilterConfig.model_validate(op["values"]), "resume")
        elif kind == "speed":
            self._speed = float(op["factor"])
        elif kind == "cursor":
            self._cursor = int(op["frame"])
        elif kind == "restore":
            self._restore(int(op["frame"]), "resume")
        elif kind == "skip":
            self._skip(self._stepper.checkpoint(), int(op["frame"]), str(op.get("error", "skipped")))
        elif kind in ("start", "step"):
            if kind == "start":
                pose = np.full(3, np.nan) if op["kind"] == "global" else np.asarray(op["pose"], dtype=np.float64)
                region = None if op.get("region") is None else SearchRegion.from_dict(op["region"])
                init = _Init(int(op["frame"]), op["kind"], pose, op.get("sigma_xy_m"), op.get("sigma_yaw_rad"),
                             region=region)
                self._transaction(lambda: self._start(init))
                if op.get("recovery"):
                    self._faults["estimate_recoveries"] += 1
            else:
                if self._stepper.index is None or self._stepper.index + 1 != int(op["frame"]):
                    raise ValueError(f"the journal steps to frame {op['frame']} from frame {self._stepper.index}")
                self._advance()
            want, last = op.get("estimate"), self._stepper.last
            got = None if last is None else last.pose_utm.tolist()
            if want == got:
                return None
            if want is None or got is None:
                return math.inf
            return float(math.hypot(want[0] - got[0], want[1] - got[1])) or 0.0
        else:
            raise ValueError(f"unknown journal operation {kind!r}")
        return None

    def _resume_live(self, ops: list[dict[str, Any]]) -> str:
        cuts = [i for i, op in enumerate(ops) if op.get("op") in ("load", "live_reset")]
        cut = cuts[-1] if cuts else 0
        params = next((op for op in reversed(ops) if op.get("op") == "params"), None)
        speed = next((op for op in reversed(ops) if op.get("op") == "speed"), None)
        if params is not None:
            self._apply_params(FilterConfig.model_validate(params["values"]), "resume")
        if speed is not None:
            self._speed = float(speed["factor"])
        last = next((op for op in reversed(ops[cut:]) if op.get("op") in ("start", "step")
                     and op.get("estimate") is not None and all(v is not None for v in op["estimate"])), None)
        if last is None:
            return f"resumed the live session from the journal {self.journal_dir}: parameters restored"
        pose = np.asarray(last["estimate"], dtype=np.float64)
        sigma = [s if s is not None and math.isfinite(s) else 0.0 for s in (last.get("sigma") or (0.0, 0.0, 0.0))]
        sx = max(self._params.init_sigma_xy_m, sigma[0], sigma[1])
        sy = max(self._params.init_sigma_yaw_rad, sigma[2])
        self._auto_init = _Init(0, "pose", pose, sx, sy)
        return (f"resumed the live session from the journal {self.journal_dir}: parameters restored; the filter "
                f"re-initialises around the last estimate ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.3f} rad, "
                f"spread {sx:.2g} m / {math.degrees(sy):.1f} deg) at the first live frame")

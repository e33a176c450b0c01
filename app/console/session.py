"""The console's session runtime: one worker thread owns the filter; everyone else sends commands.

The class is assembled from one part per job, each in its own module; they share the worker's state
(only the worker thread touches it): `session_chain.FrameChain` (start, step, skip, recover, restore:
the filter along the log), `snapshot.SnapshotBuilding` (the snapshots it publishes),
`session_journal.JournalReplay` (the journal and resume), `session_search.GlobalSearchCommands` (global
localisation), `session_live.LiveFollowing` (a live source), `session_logs.LogSwitching` (listing and
opening logs), `session_reports.SessionReports` (trajectory, parameters, report). The commands are in
`app.console.commands`, the per-frame records in `app.console.history`, the parameter checks in
`app.console.params`, frame validation beside `Frame` in `bevpf_core.data.frame_check`.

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

Bad frames never stop the session (`session_chain`); global localisation, live mode and the journal
are described in `session_search`, `session_live` and `session_journal`.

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
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from app.console.commands import (
    COMMANDS,
    MAX_SPEED,
    MIN_SPEED,
    AddMark,
    ClearWhatIf,
    Command,
    CommandError,
    GlobalLocalise,
    Initialise,
    InitialiseFromGps,
    Interrupted,
    InvalidCommand,
    LoadLog,
    NotReady,
    Pause,
    Play,
    RemoveMarks,
    Rerun,
    Reset,
    ResetLiveSource,
    ResetParams,
    Seek,
    SetParams,
    SetSpeed,
    StepBack,
    StepForward,
    WhatIf,
)
from app.console.history import ChainStart, FrameRows, KeptState
from app.console.journal import (
    SessionJournal,
    read_journal,
)
from app.console.marks import MAX_MARKS, Mark, checked_text, marks_from_journal
from app.console.params import validate_params
from app.console.playback import PlaybackPacer
from app.console.session_chain import FrameChain
from app.console.session_journal import JournalReplay
from app.console.session_live import LIVE_IDLE_S, LIVE_STEP_WAIT_S, LiveFollowing
from app.console.session_logs import LogSwitching
from app.console.session_reports import SessionReports
from app.console.session_search import GlobalSearchCommands
from app.console.session_whatif import WhatIfRun, WhatIfRuns
from app.console.snapshot import FAULT_KEYS, SessionSnapshot, SnapshotBuilding
from app.console.user_text import printable
from bevpf_core.config.schema import BevpfConfig, FilterConfig, SourceConfig
from bevpf_core.data.dataset import Dataset
from bevpf_core.data.frame import Frame, Log
from bevpf_core.data.frame_check import CheckedLog
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.live.assembler import AssemblerConfig, FrameAssembler
from bevpf_core.localization.feature_cache import (
    DEFAULT_TILE_CACHE_MB,
    MapFeatureTiles,
)
from bevpf_core.localization.global_init import (
    GlobalInitResult,
)
from bevpf_core.localization.localizer import ParticleFilterLocalizer
from bevpf_core.localization.runner import (
    FrameResult,
    RunSpec,
    RunStepper,
    build_localizer,
    load_network,
)
from bevpf_core.localization.search_region import (
    WHOLE_MAP_MAX_KM2,
)

__all__ = ["ConsoleSession"]

logger = logging.getLogger("bevpf.console")

_MAX_WAIT_S = 1.0  # the worker looks at its state at least this often
MAX_EVENTS = 50
"""Recent events kept in the snapshot."""

# ------------------------------------------------------------------------------------------ commands


# ----------------------------------------------------------------------------------------- snapshots


# ------------------------------------------------------------------------------------------ internals


@dataclass
class _SeekJob:
    target: int
    start: int
    future: Future


_STOP = object()
_DEFERRED = object()

# Commands that leave a running seek / playback alone; every other command stops them first.
_KEEPS_SEEK = (SetParams, ResetParams, SetSpeed, AddMark, RemoveMarks)
_KEEPS_PLAYING = (Initialise, InitialiseFromGps, GlobalLocalise, Rerun, SetParams, ResetParams, SetSpeed, Play,
                  AddMark, RemoveMarks)


# ------------------------------------------------------------------------------------------- session


class ConsoleSession(FrameChain, SnapshotBuilding, JournalReplay, GlobalSearchCommands, LiveFollowing, LogSwitching,
                     SessionReports, WhatIfRuns):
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
        clock: the monotonic clock playback is paced by (`playback.PlaybackPacer`; tests pass their own).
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
        clock: Callable[[], float] = time.monotonic,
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
        self.whole_map_max_km2 = float(whole_map_max_km2)
        # Global localisation's tiles (BEV-Patch-PF); the filter scores a spread cloud on wide windows of them.
        self._map_tiles: MapFeatureTiles | None = None
        if method == "bevpf":
            self._map_tiles = MapFeatureTiles(net, self.geomap, device=self.device, tile_px=config.global_init.tile_px,
                                              overlap_px=config.global_init.overlap_px, cache_mb=tile_cache_mb)
        localizer, self.model = build_localizer(spec, config, self.geomap, net, map_tiles=self._map_tiles)
        assert isinstance(localizer, ParticleFilterLocalizer)
        self._localizer = localizer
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
        self._pacer = PlaybackPacer(clock)
        self._seek: _SeekJob | None = None
        self._observed: tuple[int, FrameResult] | None = None
        self._auto_init: ChainStart | None = None  # live resume: initialise at the first frame
        self._ingest_seen: tuple[int, ...] | None = None
        self._ingest_rates: deque[tuple[float, int]] = deque(maxlen=50)
        self._last_publish = 0.0
        self._replaying = False
        self._resumed: str | None = None
        self._work_progress: tuple[int, int] | None = None  # a resume's or a global search's (done, total)
        self._search_published = 0.0
        self._last_search: GlobalInitResult | None = None
        self._marks: list[Mark] = []
        self._whatif: WhatIfRun | None = None
        self._fresh_log_state()

        self.journal_dir = None if journal_dir is None else Path(journal_dir)
        self._journal: SessionJournal | None = None
        self._pending_resume: list[dict[str, Any]] = []
        if self.journal_dir is not None:
            records = read_journal(self.journal_dir)
            self._check_journal(records)
            self._marks = marks_from_journal(records)
            server = self.config.server
            self._journal = SessionJournal(self.journal_dir, max_bytes=int(server.journal_max_mb * 2**20),
                                           keep_rotated=server.journal_keep)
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
                elif self._playing and self._wait_s() == 0:  # the wait may end early (`_MAX_WAIT_S`): only when due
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
        k = self._stepper.index
        return min(_MAX_WAIT_S, self._pacer.wait_s(self._stamps[k + 1], self._speed))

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
            AddMark: self._on_add_mark,
            RemoveMarks: self._on_remove_marks,
            WhatIf: self._on_what_if,
            ClearWhatIf: self._on_clear_what_if,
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
        # The spread is checked as the parameters are (the same schema as PUT /api/params).
        spread = {key: value for key, value in (("init_sigma_xy_m", sigma_xy_m), ("init_sigma_yaw_rad", sigma_yaw_rad))
                  if value is not None}
        validate_params(self._params, spread)
        index = self._init_index()
        init = ChainStart(index, "pose", pose.copy(), sigma_xy_m, sigma_yaw_rad)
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
        params = validate_params(self._params, command.values)
        return self._apply_params(params, "params")

    def _on_add_mark(self, command: AddMark, future: Future) -> str:
        text = checked_text(command.text)
        frame = command.frame
        if frame is None:
            frame = self._cursor if self._stepper.index is None else self._stepper.index
        if isinstance(frame, bool) or not isinstance(frame, int) or not 0 <= frame < len(self._log):
            raise InvalidCommand(f"mark: frame {frame!r} is not a frame of the log (0 … {len(self._log) - 1})")
        t_s = float(self._stamps[frame] - self._stamps[0]) if frame < self._stamps.shape[0] else None
        self._marks = sorted([*self._marks, Mark(frame, text, t_s)], key=lambda m: m.frame)[-MAX_MARKS:]
        self._journal_marks()
        self._add_event(f"mark at frame {frame}: {text}")
        return f"marked frame {frame}"

    def _on_remove_marks(self, command: RemoveMarks, future: Future) -> str:
        kept = [m for m in self._marks if m.frame != command.frame]
        if len(kept) == len(self._marks):
            raise InvalidCommand(f"no mark at frame {command.frame!r}")
        self._marks = kept
        self._journal_marks()
        return f"marks at frame {command.frame} removed"

    def _clear_marks(self) -> None:
        """Another log (or live stream): the marks' frames are gone."""
        if self._marks:
            self._marks = []
            self._journal_marks()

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


    # -- helpers (worker thread) -------------------------------------------------------------------


    def _fresh_log_state(self, cursor: int = 0) -> None:
        """A new stepper on the current log, nothing kept, the generator reseeded."""
        self._localizer.generator.manual_seed(self.seed)
        self._view = CheckedLog(self._log)
        self._stepper = RunStepper(self._view, self.geomap, self._localizer)
        self._kept: dict[int, KeptState] = {}
        self._rows = FrameRows(len(self._log), keep=2 * self.history_limit if self.live else None)
        self._init: ChainStart | None = None
        self._whatif = None  # its frames were this log's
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
            self._kept[k] = dataclasses.replace(self._kept[k], checkpoint=self._stepper.checkpoint(), init=self._init) \
                if k in self._kept else KeptState(self._stepper.checkpoint(), self._init)
        self._journal_op("params", values=params.model_dump(mode="json"))
        text = f"{what}: {', '.join(changes) if changes else 'no change'}"
        if changes:
            self._add_event(text + (f" (from frame {k + 1})" if k is not None else ""))
        return text

    def _start_following(self) -> None:
        self._playing = True
        self._pacer.clear()

    def _rebase_play(self) -> None:
        self._pacer.rebase(self._stamps[self._stepper.index])

    def _stop_playing(self, why: str) -> None:
        """Stop playback; the event records the achieved rate against the log's."""
        rate = self._pacer.rate_hz()
        self._playing = False
        self._pacer.clear()
        text = f"{'following the live stream' if self.live else 'playback'} {why} at frame {self._stepper.index}"
        if rate is not None and self._log_rate_hz:
            text += (f": {rate:.2f} frames/s achieved for {self._log_rate_hz * self._speed:.2f} wanted "
                     f"({self._log_rate_hz:.2f} Hz × {self._speed:g})")
        elif rate is not None:
            text += f": {rate:.2f} frames/s"
        self._add_event(text)

    def _advance_play(self) -> None:
        self._pacer.catch_up(self._stamps[self._stepper.index + 1], self._speed)  # slower than the log: as fast as it can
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
        text = printable(text)  # an event may quote user text: keep the shared state valid Unicode, bounded
        stamp = datetime.datetime.now().strftime("%H:%M:%S")
        self._events.append(f"{stamp} {text}")
        self._journal_write("event", text=text)


    # -- the journal (worker thread) -----------------------------------------------------------------



"""What the console's session publishes: the immutable `SessionSnapshot` and its `TrackHistory`.

The worker replaces the snapshot atomically after every change (`SnapshotBuilding`, a part of
`ConsoleSession`); readers on any thread get the newest with `ConsoleSession.snapshot()`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from app.console.history import reachable_nbytes
from app.console.marks import Mark
from app.console.session_whatif import WhatIfRun
from app.console.user_text import printable
from bevpf_core.config.schema import FilterConfig
from bevpf_core.data.frame import Frame
from bevpf_core.filter.dead_reckoning import dead_reckoning_utm
from bevpf_core.localization.health import IDLE, Health
from bevpf_core.localization.runner import (
    CSV_COLUMNS,
    FrameResult,
)

logger = logging.getLogger("bevpf.console")


def frozen_array(array: np.ndarray) -> np.ndarray:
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
            return frozen_array(np.zeros((0, *shape), dtype=np.float64))

        return cls(
            frame=frozen_array(np.zeros(0, dtype=np.int64)), t=z(), est_utm=z(3), gt_utm=z(3), odom_utm=z(3),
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
        health: the localisation health at the current frame (`bevpf_core.localization.health`; "idle"
            before initialisation).
        marks: the operator's timeline marks, by frame.
        whatif: the last what-if run (`session_whatif.WhatIfRun`), or None.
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
    health: Health = IDLE
    marks: tuple[Mark, ...] = ()
    whatif: WhatIfRun | None = None


FAULT_KEYS = ("frames_skipped", "estimate_recoveries", "degenerate_updates", "depth_cleaned")


class SnapshotBuilding:
    """The part of `ConsoleSession` that builds and publishes snapshots (worker thread only)."""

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
            odom = dead_reckoning_utm(init.anchor_utm, init.anchor_odom, rows.take("odom", sel))
        error = np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1])
        col = CSV_COLUMNS.index
        return TrackHistory(
            frame=frozen_array(sel.astype(np.int64)),
            t=frozen_array(csv[:, col("t")].copy()),
            est_utm=frozen_array(est),
            gt_utm=frozen_array(gt),
            odom_utm=frozen_array(odom),
            gps_utm=frozen_array(rows.take("gps", sel)),
            ess=frozen_array(csv[:, col("ess")].copy()),
            alpha=frozen_array(csv[:, col("alpha")].copy()),
            sigma2=frozen_array(csv[:, col("sigma2")].copy()),
            error_m=frozen_array(error),
            csv=frozen_array(csv),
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
        rate = self._pacer.rate_hz() if self._playing else None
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
            message=None if message is None else printable(message),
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
            health=self._current_health(),
            marks=tuple(self._marks),
            whatif=self._whatif,
        )


    def _current_health(self) -> Health:
        k = self._stepper.index
        entry = None if k is None else self._kept.get(k)
        return IDLE if entry is None or entry.health is None else entry.health[1]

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


    def history_nbytes(self) -> int:
        """Bytes held by the kept states (distinct tensors and arrays; shared crops counted once).

        Read from another thread this is an estimate of a moving target; it never modifies anything.
        """
        kept = list(self._kept.values())
        return reachable_nbytes([k.checkpoint for k in kept])

"""The console's commands: frozen dataclasses `ConsoleSession.submit` takes, and the errors they raise.

Every command is carried out by the session's worker thread (`app.console.session`); its Future
resolves to the `SessionSnapshot` after it, or raises one of the `CommandError`s below (the message says
what was wrong; the worker keeps running).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from bevpf_core.localization.search_region import (
    GPS_K_SIGMA,
    GPS_MIN_RADIUS_M,
    SearchRegion,
)

MAX_SPEED = 100.0
"""Largest playback speed factor."""


MIN_SPEED = 0.01
"""Smallest playback speed factor."""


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


@dataclass(frozen=True)
class AddMark:
    """Mark a frame on the timeline (`app.console.marks`).

    Attributes:
        text: what the operator noticed ("lost here"), at most `marks.MAX_MARK_CHARS` characters.
        frame: the frame (None: the current frame, before initialisation the cursor frame).
    """

    text: str
    frame: int | None = None


@dataclass(frozen=True)
class RemoveMarks:
    """Remove the marks at a frame."""

    frame: int


@dataclass(frozen=True)
class WhatIf:
    """Run a second parameter set over the current chain's frames, from the same start (`session_whatif`).

    Attributes:
        values: parameter key → value, as `SetParams` (a read-only copy of the mapping given).
    """

    values: Mapping[str, Any]

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", MappingProxyType(dict(self.values)))


@dataclass(frozen=True)
class ClearWhatIf:
    """Drop the what-if run."""


Command = (
    Initialise | InitialiseFromGps | GlobalLocalise | Reset | Play | Pause | StepForward | StepBack | Seek
    | SetSpeed | SetParams | ResetParams | Rerun | LoadLog | ResetLiveSource | AddMark | RemoveMarks
    | WhatIf | ClearWhatIf
)


COMMANDS: tuple[type, ...] = (
    Initialise, InitialiseFromGps, GlobalLocalise, Reset, Play, Pause, StepForward, StepBack, Seek, SetSpeed,
    SetParams, ResetParams, Rerun, LoadLog, ResetLiveSource, AddMark, RemoveMarks, WhatIf,
    ClearWhatIf,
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

"""The console API's JSON: request and response models (the OpenAPI document) and the state JSON.

`state_dict(snapshot, session)` is the small state JSON of ``GET /api/state`` and the stream; NaN and
±inf become null (`clean_json`). `search_region` turns a `GlobalLocaliseRequest` into a UTM region.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, model_validator

from app.console.session import ConsoleSession
from app.console.snapshot import SessionSnapshot
from bevpf_core.config.schema import MAX_INIT_SIGMA_XY_M, MAX_INIT_SIGMA_YAW_RAD, FilterConfig
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.search_region import GPS_K_SIGMA, GPS_MIN_RADIUS_M, SearchRegion


class LocalisationHealthModel(BaseModel):
    """Trust at a glance (`bevpf_core.localization.health`): the state and why."""

    state: Literal["idle", "tracking", "uncertain", "lost"]
    reason: str = Field(description='Why, in a few words ("spread 14.2 m", "score dropped 3.4σ").')
    frame: int | None = Field(None, description="The frame it was judged at.")
    spread_m: float | None = Field(None, description="The cloud's position std √(σx² + σy²), m.")
    score_drop_z: float | None = Field(None, description="The best score's drop below its running mean, in stds.")
    ess_frac: float | None = Field(None, description="ESS / N after the update.")
    alpha: float | None = Field(None, description="The likelihood attenuation α (null: no observation applied).")


class MarkModel(BaseModel):
    """A timeline mark."""

    frame: int
    text: str
    t_s: float | None = Field(None, description="Seconds since the log's first frame.")


class MarkRequest(BaseModel):
    """Mark a frame (default: the current one)."""

    text: str = Field(description="What the operator noticed, e.g. 'lost here' (at most 200 characters).",
                      max_length=2000)
    frame: int | None = Field(None, description="The frame; null: the current frame.")


class PoseModel(BaseModel):
    """A pose in UTM: easting x and northing y in metres, heading theta in radians counter-clockwise from east."""

    x: float
    y: float
    theta: float


class EstimateModel(PoseModel):
    """The filter's estimate at the current frame."""

    cov: list[list[float | None]] = Field(description="3×3 covariance of (x, y, theta): m², m·rad, rad².")
    lat: float | None = Field(description="WGS 84 latitude of (x, y), degrees (null far outside the UTM zone).")
    lon: float | None = Field(description="WGS 84 longitude of (x, y), degrees (null far outside the UTM zone).")


class MapInfoModel(BaseModel):
    """The orthophoto's extent (UTM metres) and its map-local frame (local = UTM − origin)."""

    west: float
    south: float
    east: float
    north: float
    epsg: int
    origin: list[float]
    res_m_per_px: float


class ProgressModel(BaseModel):
    """(done, total) of a long command: a forward seek (frames), a resume (journal operations) or a global
    search (map tiles encoded)."""

    done: int
    total: int


class WhatIfSummaryModel(BaseModel):
    """The last what-if (`app.console.session_whatif`): what changed, over which frames, who won."""

    changed: dict[str, Any] = Field(description="The parameters the what-if changed, with its values.")
    first_frame: int
    last_frame: int
    ate_m: float | None = Field(description="The what-if's position RMSE over the frames with ground truth.")
    current_ate_m: float | None = Field(description="The current run's over the same frames.")
    winner: Literal["whatif", "current"] | None = Field(description="The lower ATE (ties: current); null without "
                                                         "ground truth.")


class WhatIfModel(WhatIfSummaryModel):
    """The what-if run per frame."""

    params: FilterConfig
    frames: list[int]
    est: list[list[float | None]] = Field(description="(M, 3) UTM estimate (x, y, theta).")
    error_m: list[float | None]
    ess: list[float | None]
    current_error_m: list[float | None] = Field(description="The current run's error at the same frames.")


class WhatIfRequest(BaseModel):
    """The parameters to try (keys of the filter config), e.g. {"values": {"tau_s": 0.1}}."""

    values: dict[str, Any] = Field(examples=[{"tau_s": 0.1, "num_particles": 256}])


class StateModel(BaseModel):
    """The session's state (also what ``/api/stream`` pushes). Missing values are null."""

    version: int = Field(description="Increases with every change.")
    log_name: str
    log_path: str
    num_frames: int
    frame_index: int | None = Field(description="The last processed frame; null before initialisation.")
    cursor_frame: int = Field(description="The frame shown (where an initialisation starts before the first step).")
    timestamp_s: float | None = Field(description="Stamp of the frame shown (the log's clock), s.")
    time_from_start_s: float | None = Field(description="Seconds since the log's first frame.")
    playing: bool
    speed: float
    status: Literal["idle", "ready", "playing", "at_end", "error"]
    message: str | None
    events: list[str]
    progress: ProgressModel | None = Field(
        description="Done / total of a running forward seek (frames), resume (operations) or global search (tiles)."
    )
    achieved_rate_hz: float | None = Field(description="Frames per second during playback.")
    log_rate_hz: float | None
    init_frame: int | None
    earliest_frame: int | None = Field(description="The earliest frame step back / seek back can reach.")
    estimate: EstimateModel | None
    gt: PoseModel | None = Field(description="Ground truth at the frame shown, if the log has it.")
    error_m: float | None = Field(description="Planar distance of the estimate from the ground truth, m.")
    ess: float | None
    alpha: float | None
    sigma2: float | None
    num_particles: int
    params: FilterConfig
    crop_center: list[float] | None = Field(description="UTM centre of the aerial crop scored on.")
    map: MapInfoModel
    global_localise_available: bool
    gps: GpsModel | None = Field(None, description="The GPS fix of the frame shown, if it has one.")
    live: bool = Field(False, description="The console runs on a live source (/api/ingest).")
    ingest: dict[str, Any] | None = Field(
        None, description="Live: the assembler's counters (received / accepted / rejected by reason, "
        "frames_emitted, frames_dropped (latest wins), frames_taken, odometry_reanchors, recent_rejections, "
        "frames_in_log, frames_released)."
    )
    faults: dict[str, int] = Field(
        default_factory=dict, description="frames_skipped, estimate_recoveries, degenerate_updates, depth_cleaned."
    )
    resumed: str | None = Field(None, description="How the session resumed from its journal, if it did.")
    health: LocalisationHealthModel | None = Field(
        None, description="The localisation health at the current frame: tracking, uncertain, lost (or idle)."
    )
    marks: list[MarkModel] = Field(default_factory=list, description="The operator's timeline marks, by frame.")
    whatif: WhatIfSummaryModel | None = Field(None, description="The last what-if run (GET /api/whatif for its frames).")


class GpsModel(BaseModel):
    """The GPS fix of the frame shown (UTM metres; covariance in m², null entries where unknown)."""

    x: float
    y: float
    cov: list[list[float | None]]


class HealthModel(BaseModel):
    status: Literal["ok"]
    version: int
    log_name: str
    worker_alive: bool
    uptime_s: float


class EstimateResponse(BaseModel):
    frame_index: int | None
    timestamp_s: float | None
    estimate: EstimateModel | None
    gt: PoseModel | None
    error_m: float | None


class TrajectoryModel(BaseModel):
    """The trajectory up to the current frame; rows in the order of `columns` (`runner.CSV_COLUMNS`)."""

    columns: list[str]
    frames: list[int]
    rows: list[list[float | None]]
    marks: list[MarkModel] = Field(default_factory=list, description="The operator's timeline marks.")


class HistoryModel(BaseModel):
    """Per-frame series for the time plots (UTM poses as [x, y, theta]); null where unknown."""

    frame: list[int]
    t: list[float]
    est_utm: list[list[float | None]]
    gt_utm: list[list[float | None]]
    odom_utm: list[list[float | None]]
    gps_utm: list[list[float | None]]
    ess: list[float | None]
    alpha: list[float | None]
    sigma2: list[float | None]
    error_m: list[float | None]


class ParamsModel(BaseModel):
    params: FilterConfig = Field(description="The live filter parameters.")
    config: FilterConfig = Field(description="The parameters of the config files (what reset returns to).")
    changed: list[str] = Field(description="Keys whose live value differs from the config.")


class InitRequest(BaseModel):
    """Initialise the filter at the current frame around a pose (frame=gps: at the frame's GPS fix)."""

    x: float | None = Field(None, description="UTM easting (m) for frame=utm; longitude (deg) for frame=latlon.")
    y: float | None = Field(None, description="UTM northing (m) for frame=utm; latitude (deg) for frame=latlon.")
    theta: float = Field(description="Heading, radians counter-clockwise from (grid) east.")
    frame: Literal["utm", "latlon", "gps"] = Field(
        "utm", description="utm / latlon: x, y as above; gps: the position of the frame's GPS fix (x, y unused)."
    )
    # The same bounds as the parameters init_sigma_xy_m / init_sigma_yaw_rad (`FilterConfig`), which the session
    # checks the spread against too.
    sigma_xy_m: float | None = Field(None, ge=0, le=MAX_INIT_SIGMA_XY_M, description="Position spread (std, m); "
                                     "default the parameters' (gps: at least the fix's std).")
    sigma_yaw_rad: float | None = Field(None, ge=0, le=MAX_INIT_SIGMA_YAW_RAD,
                                        description="Heading spread (std, rad); default the parameters'.")

    @model_validator(mode="after")
    def _position_given(self) -> InitRequest:
        if self.frame != "gps" and (self.x is None or self.y is None):
            raise ValueError(f"x and y are required with frame={self.frame}")
        return self


class GlobalLocaliseRequest(BaseModel):
    """Where a global localisation searches (no body: region=auto)."""

    region: Literal["auto", "gps", "disc", "box", "map"] = Field(
        "auto", description="auto: the GPS fix's k-sigma disc when the current frame (or one of the frames the "
        "search uses) has a fix with a covariance, else the whole map when it is small (≤ 4 km²), else 400; gps: "
        "that disc (409 without a fix); disc: x, y, radius_m; box: x, y and x2, y2 (opposite corners); map: "
        "the whole map (small maps only).",
    )
    frame: Literal["utm", "latlon"] = Field(
        "utm", description="utm: x, y (x2, y2) are UTM easting / northing in m; latlon: x longitude, y latitude (deg)."
    )
    x: float | None = Field(None, description="disc: centre; box: a corner (see frame).")
    y: float | None = Field(None, description="disc: centre; box: a corner (see frame).")
    radius_m: float | None = Field(None, description="disc: its radius, m (> 0).")
    x2: float | None = Field(None, description="box: the opposite corner (see frame).")
    y2: float | None = Field(None, description="box: the opposite corner (see frame).")
    k_sigma: float = Field(GPS_K_SIGMA, description="gps / auto: k of the fix's k-sigma disc.")
    min_radius_m: float = Field(GPS_MIN_RADIUS_M, description="gps / auto: the disc's smallest radius, m.")

    @model_validator(mode="after")
    def _fields_given(self) -> GlobalLocaliseRequest:
        needed = {"disc": ("x", "y", "radius_m"), "box": ("x", "y", "x2", "y2")}.get(self.region, ())
        missing = [name for name in needed if getattr(self, name) is None]
        if missing:
            raise ValueError(f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} required with "
                             f"region={self.region}")
        return self


def _utm_point(geomap: GeoMap, frame: str, x: float, y: float, field: str) -> tuple[float, float]:
    """A request's point as UTM (x, y); lat/lon (x longitude, y latitude) converted in the map's zone."""
    if frame == "utm":
        return x, y
    if not (-90 <= y <= 90 and -180 <= x <= 180):
        raise ValueError(f"{field}: lat/lon out of range: latitude {y}, longitude {x}")
    utm = geomap.local_to_utm(geomap.latlon_to_local(y, x))
    return float(utm[0]), float(utm[1])


def search_region(body: GlobalLocaliseRequest, geomap: GeoMap) -> SearchRegion | str:
    """The `GlobalLocalise.region` of a request: a UTM `SearchRegion`, or "auto" / "gps".

    Raises:
        ValueError: a bad region (a radius ≤ 0 or not finite, a box of zero area, lat/lon out of range;
            the message names the field).
    """
    if body.region == "disc":
        center = _utm_point(geomap, body.frame, body.x, body.y, "x, y")
        return SearchRegion.disc(center, body.radius_m)
    if body.region == "box":
        a = _utm_point(geomap, body.frame, body.x, body.y, "x, y")
        b = _utm_point(geomap, body.frame, body.x2, body.y2, "x2, y2")
        return SearchRegion.box(a, b)
    if body.region == "map":
        return SearchRegion.whole_map()
    return body.region


class AccessModel(BaseModel):
    """What the caller may do (the page greys out the controls of a watcher)."""

    operator: bool = Field(description="The caller may control the console.")
    token_required: bool = Field(description="Control needs the operator token.")
    private: bool = Field(description="Watching needs the token too.")
    live: bool


class RegionToolRequest(BaseModel):
    armed: bool = Field(True, description="Arm (true) or disarm the map view's \"Search box\" tool.")


class RegionToolModel(BaseModel):
    """The map view's "Search box" tool, and the operator's last click on the map (UTM m, lat/lon deg)."""

    armed: bool
    last_click: dict[str, float] | None = Field(description="x, y (UTM), lat, lon; null before a click.")


class SeekRequest(BaseModel):
    """Exactly one of `frame` and `time_s`."""

    frame: int | None = Field(None, description="Frame index.")
    time_s: float | None = Field(None, description="Seconds since the log's first frame.")


class SpeedRequest(BaseModel):
    factor: float = Field(description="Playback speed, 1 = the log's own rate (0.01 ≤ factor ≤ 100).")


class LogRequest(BaseModel):
    path: str = Field(description="A log under the data root (relative to it, or absolute).")


class LogEntryModel(BaseModel):
    path: str
    name: str
    kind: str
    size_bytes: int
    split: str | None = None
    route: str | None = None


class LogsModel(BaseModel):
    data_root: str | None
    current: str
    logs: list[LogEntryModel]


def clean_json(value: Any) -> Any:
    """JSON-safe: NaN / ±inf → None, numpy → Python, recursively."""
    if isinstance(value, dict):
        return {k: clean_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean_json(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _pose(pose: np.ndarray | None) -> dict[str, float] | None:
    if pose is None or not np.isfinite(pose).all():
        return None
    return {"x": float(pose[0]), "y": float(pose[1]), "theta": float(pose[2])}


def _estimate(snapshot: SessionSnapshot, session: ConsoleSession) -> dict[str, Any] | None:
    result = snapshot.result
    if result is None:
        return None
    geomap = session.geomap
    lat, lon = geomap.local_to_latlon(geomap.utm_to_local(result.pose_utm[:2]))
    return {**_pose(result.pose_utm), "cov": result.covariance.tolist(), "lat": float(lat), "lon": float(lon)}


def state_dict(snapshot: SessionSnapshot, session: ConsoleSession) -> dict[str, Any]:
    """The small state JSON of a snapshot (`StateModel`; NaN → null)."""
    result, frame = snapshot.result, snapshot.frame
    geomap = session.geomap
    west, south, east, north = geomap.bounds_utm
    gt = result.gt_pose_utm if result is not None else (frame.gt_pose_utm if frame is not None else None)
    error = None
    if result is not None and gt is not None:
        error = float(np.hypot(*(result.pose_utm[:2] - gt[:2])))
    particles = None if result is None else result.particles
    data = {
        "version": snapshot.version,
        "log_name": snapshot.log_name,
        "log_path": snapshot.log_path,
        "num_frames": snapshot.num_frames,
        "frame_index": snapshot.frame_index,
        "cursor_frame": snapshot.cursor_frame,
        "timestamp_s": snapshot.timestamp_s,
        "time_from_start_s": None if snapshot.timestamp_s is None else snapshot.timestamp_s - snapshot.log_start_s,
        "playing": snapshot.playing,
        "speed": snapshot.speed,
        "status": snapshot.status,
        "message": snapshot.message,
        "events": list(snapshot.events),
        "progress": None if snapshot.progress is None
        else {"done": snapshot.progress[0], "total": snapshot.progress[1]},
        "achieved_rate_hz": snapshot.achieved_rate_hz,
        "log_rate_hz": snapshot.log_rate_hz,
        "init_frame": snapshot.init_frame,
        "earliest_frame": snapshot.earliest_frame,
        "estimate": _estimate(snapshot, session),
        "gt": _pose(gt),
        "error_m": error,
        "ess": None if result is None else result.ess,
        "alpha": None if result is None else result.alpha,
        "sigma2": None if result is None else result.sigma2,
        "num_particles": particles.num_particles if particles is not None else snapshot.params.num_particles,
        "params": snapshot.params.model_dump(mode="json"),
        "crop_center": None if result is None or result.crop_center_utm is None else result.crop_center_utm.tolist(),
        "map": {"west": west, "south": south, "east": east, "north": north, "epsg": geomap.epsg,
                "origin": geomap.origin_utm.tolist(), "res_m_per_px": geomap.res_m_per_px},
        "global_localise_available": session.global_localise_available,
        "gps": None if frame is None or frame.gps is None
        else {"x": float(frame.gps.xy_utm[0]), "y": float(frame.gps.xy_utm[1]), "cov": frame.gps.cov_xy_m2.tolist()},
        "live": snapshot.live,
        "ingest": None if snapshot.ingest is None else dict(snapshot.ingest),
        "faults": dict(snapshot.faults),
        "resumed": snapshot.resumed,
        "health": snapshot.health.to_dict(),
        "marks": [m.to_dict() for m in snapshot.marks],
        "whatif": None if snapshot.whatif is None else snapshot.whatif.summary(),
    }
    return clean_json(data)


def validation_errors(errors: Any) -> list[dict[str, Any]]:
    """Pydantic's errors as JSON: type, loc, msg, and the input where it is plain JSON data (else its repr)."""
    out = []
    for error in errors:
        item = {"type": str(error.get("type")), "loc": [str(p) for p in error.get("loc", ())],
                "msg": str(error.get("msg"))}
        if "input" in error:
            value = clean_json(error["input"]) if isinstance(error["input"], int | float | str | bool | None) else None
            item["input"] = value if value is not None else repr(error["input"])[:200]
        out.append(item)
    return out

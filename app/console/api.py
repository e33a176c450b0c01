"""The console's web app: REST API, state websocket, the operator page, and a proxy to viser.

`create_app(session, viser_url=..., web_assets_dir=...)` returns a FastAPI app that serves, on one
origin:

- ``/`` — the operator page (`web_assets/index.html`) and ``/assets/*`` (the rest of `web_assets/`);
- ``/api/...`` — the REST API (OpenAPI at ``/docs``); every command route sends one command to the
  `ConsoleSession` and answers with the state after it (the small JSON of ``GET /api/state``);
- ``/api/stream`` — a websocket pushing that state JSON whenever the snapshot version changes (any
  number of browsers can watch one session; with ``?ack=1`` flow-controlled by acknowledgements, the
  newest state first: `app.console.bandwidth.LatestWinsSender`);
- ``/viser/`` — the viser client and its websocket, proxied to a viser server that listens on
  loopback only.

Why a proxy and how it works under the prefix: viser (1.1.1) cannot be mounted into FastAPI (it runs
its own `websockets` server, which also serves its single-file client, `client/build/index.html`).
The client connects its websocket to its own page URL with ``http`` → ``ws`` and the trailing slash
stripped (`getDefaultServerFromUrl` in viser's `client/src/App.tsx`), so a page loaded from
``/viser/`` connects to ``ws://<host>/viser``: that route (and ``/viser/``) is proxied to the viser
server with the ``viser-v1.1.1`` subprotocol passed through; HTTP requests under ``/viser/`` are
forwarded with httpx. One origin means one port to open and one place for authentication, and viser
itself is never reachable from outside.

Errors of a command come back as 4xx with ``{"detail": "<what was wrong>"}``: 400 bad arguments
(a pose off the map, an unknown parameter, a search region off the map or a whole-map search of a large
map), 404 no such log / panel, 409 not possible now (stepping before initialising, a seek interrupted,
a GPS region without a GPS fix, or not available in this session: global localisation without
BEV-Patch-PF, a live-source reset on a log). The server never answers 5xx to a request it understood:
those are bugs (logged with their traceback).

Access (`app.console.auth`): the `ConsoleGuard` middleware checks every request against the
`AccessPolicy` — control (every method but GET / HEAD / OPTIONS, and the ingest websocket) needs the
operator token when there is one, watchers get the GET routes, the stream and a view-only map (the
viser proxy drops a watcher's messages other than camera moves), a private console shows nothing
without the token; ``/login?token=`` sets the cookie the page uses; bodies over `MAX_BODY_BYTES`
get 413; no CORS. A live session (`ConsoleSession(live=True)`) also gets the ingest websocket
``/api/ingest`` and ``GET /api/ingest/status`` (`app.console.ingest`).
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import json
import logging
import math
import time
from collections import OrderedDict
from collections.abc import AsyncIterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Literal

import numpy as np
from fastapi import Body, FastAPI, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field, model_validator

from app.console.auth import COOKIE_NAME, MAX_BODY_BYTES, AccessPolicy, ConsoleGuard
from app.console.bandwidth import LatestWinsSender, parse_ack
from app.console.commands import CommandError, GlobalLocalise, Initialise, InitialiseFromGps, Interrupted, LoadLog, NotAvailable, NotReady, Pause, Play, Rerun, Reset, ResetLiveSource, ResetParams, Seek, SetParams, SetSpeed, StepBack, StepForward
from app.console.session import ConsoleSession
from app.console.snapshot import SessionSnapshot
from bevpf_core.config.schema import FilterConfig
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.runner import CSV_COLUMNS
from bevpf_core.localization.search_region import GPS_K_SIGMA, GPS_MIN_RADIUS_M, SearchRegion

__all__ = ["INGEST_MAX_MESSAGE_BYTES", "PANEL_NAMES", "create_app", "state_dict", "viser_message_for_watcher"]

logger = logging.getLogger("bevpf.console")

PANEL_NAMES = ("rgb", "depth", "bev_c", "bev_g", "aerial_f", "likelihood")
COMMAND_WAIT_S = 30.0
"""How long a command route waits for the session before answering 202 with the state so far."""
_PANEL_CACHE_ENTRIES = 24
_STREAM_MIN_INTERVAL_S = 0.03  # at most ~30 state messages per second per client
_VISER_WS_MAX_BYTES = 64 * 2**20  # viser's own limit is 50 MB (get_render)
INGEST_MAX_MESSAGE_BYTES = 16 << 20
"""Largest live-ingest websocket message (an RGB-D frame's image); uvicorn's ws_max_size must exceed it."""
STREAM_ACK_WINDOW = 1
"""States a ``?ack=1`` stream client may have unacknowledged (one in flight: it reads the newest)."""
STREAM_MAX_CLIENT_MESSAGE_BYTES = 4096
"""A state-stream client sends nothing the server needs; a bigger message closes its connection (1009)."""
VISER_WATCHER_MESSAGES = frozenset({"ViewerCameraMessage", "LocalStorageGetItemResponseMessage"})
"""The viser messages a watcher's map view may send (moving its own camera, answering the map view's lag
probe — a localStorage read that acts on nothing); the rest (clicks, drags, GUI input) would act on the
shared scene and the filter, and are dropped."""
_VISER_WATCHER_MAX_BYTES = 64 * 1024
_LOGIN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>bevpf console: log in</title>
<style>body{font:15px system-ui,sans-serif;background:#0f172a;color:#e2e8f0;display:grid;place-items:center;
height:100vh;margin:0}form{display:flex;gap:8px}input,button{font:inherit;padding:6px 10px;border-radius:6px;
border:1px solid #334155;background:#1e293b;color:inherit}button{background:#0369a1}</style></head>
<body><form method="get" action="/login"><label for="token">Operator token</label>
<input id="token" name="token" type="password" autocomplete="current-password" autofocus required>
<button type="submit">Log in</button></form></body></html>
"""


# ------------------------------------------------------------------------------------------- models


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
    sigma_xy_m: float | None = Field(None, ge=0, description="Position spread (std, m); default the parameters' "
                                     "(gps: at least the fix's std).")
    sigma_yaw_rad: float | None = Field(None, ge=0, description="Heading spread (std, rad); default the parameters'.")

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


# ------------------------------------------------------------------------------------------ helpers


def _clean(value: Any) -> Any:
    """JSON-safe: NaN / ±inf → None, numpy → Python, recursively."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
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
    }
    return _clean(data)


def viser_message_for_watcher(data: bytes | str) -> bool:
    """A watcher's map view may send this viser message (`VISER_WATCHER_MESSAGES`, small, well formed)."""
    if not isinstance(data, bytes) or len(data) > _VISER_WATCHER_MAX_BYTES:
        return False
    import msgspec

    try:
        decoded = msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, ValueError, TypeError):
        return False
    return isinstance(decoded, dict) and decoded.get("type") in VISER_WATCHER_MESSAGES


def _validation_errors(errors: Any) -> list[dict[str, Any]]:
    """Pydantic's errors as JSON: type, loc, msg, and the input where it is plain JSON data (else its repr)."""
    out = []
    for error in errors:
        item = {"type": str(error.get("type")), "loc": [str(p) for p in error.get("loc", ())],
                "msg": str(error.get("msg"))}
        if "input" in error:
            value = _clean(error["input"]) if isinstance(error["input"], int | float | str | bool | None) else None
            item["input"] = value if value is not None else repr(error["input"])[:200]
        out.append(item)
    return out


def _status_code(exc: BaseException) -> int:
    if isinstance(exc, NotAvailable):
        return 409
    if isinstance(exc, NotReady | Interrupted):
        return 409
    if isinstance(exc, FileNotFoundError):
        return 404
    if isinstance(exc, ValueError | IndexError | TypeError | ArithmeticError | CommandError):
        return 400  # ArithmeticError: e.g. an overflow the parameters cause inside the filter
    return 500


class _StateHub:
    """Offers each new snapshot to every `/api/stream` client's sender (worker thread → event loop)."""

    def __init__(self) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None
        self.senders: set[LatestWinsSender] = set()

    def notify_threadsafe(self, snapshot: SessionSnapshot) -> None:
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(self._offer, snapshot)

    def _offer(self, snapshot: SessionSnapshot) -> None:
        for sender in self.senders:
            sender.offer(snapshot)


class _PanelCache:
    """PNG bytes per (panel, snapshot version): each panel is rendered once per state."""

    def __init__(self, entries: int = _PANEL_CACHE_ENTRIES) -> None:
        self.entries = entries
        self._items: OrderedDict[tuple[str, int], bytes] = OrderedDict()

    def get(self, key: tuple[str, int]) -> bytes | None:
        return self._items.get(key)

    def put(self, key: tuple[str, int], value: bytes) -> None:
        self._items[key] = value
        while len(self._items) > self.entries:
            self._items.popitem(last=False)


# ---------------------------------------------------------------------------------------------- app


def create_app(
    session: ConsoleSession,
    *,
    viser_url: str | None,
    web_assets_dir: Path | str,
    command_wait_s: float = COMMAND_WAIT_S,
    policy: AccessPolicy | None = None,
    max_body_bytes: int = MAX_BODY_BYTES,
    ingest_max_message_bytes: int = INGEST_MAX_MESSAGE_BYTES,
) -> FastAPI:
    """The console's FastAPI app (see the module docstring for the routes).

    Args:
        session: the session it drives (owned by the caller: the app does not close it).
        viser_url: ``http://127.0.0.1:<port>`` of the viser server to proxy under ``/viser/``, or None
            (then ``/viser/`` answers 503).
        web_assets_dir: the folder of the operator page (`index.html`, scripts, styles).
        command_wait_s: how long a command route waits for the session before answering 202 with the
            state so far (a long forward seek).
        policy: who may watch and control (`app.console.auth.AccessPolicy`); default: no token (only
            right for a console on loopback).
        max_body_bytes: the largest HTTP request body (413 beyond).
        ingest_max_message_bytes: live: the largest ingest message (bigger ones are refused and counted).
    """
    web_assets_dir = Path(web_assets_dir)
    policy = policy or AccessPolicy()
    hub = _StateHub()
    panels = _PanelCache()
    started = time.monotonic()
    http: dict[str, Any] = {}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        import httpx

        hub.loop = asyncio.get_running_loop()
        unsubscribe = session.subscribe(hub.notify_threadsafe)
        http["client"] = httpx.AsyncClient(timeout=httpx.Timeout(30.0, connect=5.0))
        try:
            yield
        finally:
            unsubscribe()
            hub.loop = None
            await http["client"].aclose()

    app = FastAPI(
        title="bevpf console",
        version="1",
        description="The operator console of BEV-Patch-PF: drive the particle filter through a log, "
        "tune it live, download the trajectory and a report. Poses are UTM (easting, northing in metres; "
        "heading in radians counter-clockwise from east).",
        lifespan=lifespan,
    )
    app.add_middleware(ConsoleGuard, policy=policy, max_body_bytes=max_body_bytes)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes the input, which fails for NaN / inf or bytes that are not UTF-8.
        return JSONResponse(status_code=422, content={"detail": _validation_errors(exc.errors())})

    async def command(cmd: Any) -> JSONResponse | dict[str, Any]:
        future: Future = session.submit(cmd)
        try:
            snapshot = await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(future)), command_wait_s)
        except TimeoutError:
            return JSONResponse(status_code=202, content=state_dict(session.snapshot(), session))
        except Exception as exc:  # the command's own error: its message says what was wrong
            code = _status_code(exc)
            if code == 500:
                logger.exception("console: %s failed", type(cmd).__name__)
            raise HTTPException(status_code=code, detail=str(exc)) from None
        return state_dict(snapshot, session)

    # -- access --------------------------------------------------------------------------------------

    @app.get("/login", include_in_schema=False)
    def login(request: Request, token: str = Query("", max_length=512)) -> Response:
        """Check the operator token and keep it in an HttpOnly, SameSite=Strict cookie; then the page.
        Without a token: a small form asking for it."""
        if policy.token is None:
            return RedirectResponse("/", status_code=303)
        if not token:
            return HTMLResponse(_LOGIN_PAGE, headers={"Cache-Control": "no-store"})
        if not policy.token_matches(token):
            raise HTTPException(403, detail="wrong operator token")
        response = RedirectResponse("/", status_code=303)
        response.set_cookie(COOKIE_NAME, token, httponly=True, samesite="strict", path="/",
                            secure=request.url.scheme == "https")
        return response

    @app.get("/logout", include_in_schema=False)
    def logout() -> Response:
        response = RedirectResponse("/", status_code=303)
        response.delete_cookie(COOKIE_NAME, path="/")
        return response

    @app.get("/api/whoami", response_model=AccessModel, tags=["state"])
    def whoami(request: Request) -> dict[str, Any]:
        """Whether the caller may control the console (with its token or cookie) or only watch."""
        return {"operator": request.scope.get("bevpf.role") == "operator", "token_required": policy.token is not None,
                "private": policy.private, "live": session.live}

    # -- reading -----------------------------------------------------------------------------------

    @app.get("/api/health", response_model=HealthModel, tags=["state"])
    def health() -> dict[str, Any]:
        """Liveness: answers as soon as the server runs."""
        snap = session.snapshot()
        return {"status": "ok", "version": snap.version, "log_name": snap.log_name,
                "worker_alive": session.worker_alive, "uptime_s": time.monotonic() - started}

    @app.get("/api/state", response_model=StateModel, tags=["state"])
    def state() -> dict[str, Any]:
        """The session's state (the same JSON `/api/stream` pushes)."""
        return state_dict(session.snapshot(), session)

    @app.get("/api/estimate", response_model=EstimateResponse, tags=["state"])
    def estimate() -> dict[str, Any]:
        """The current estimate (UTM and lat/lon) with its covariance, and the ground truth if known."""
        snap = session.snapshot()
        data = state_dict(snap, session)
        return {k: data[k] for k in ("frame_index", "timestamp_s", "estimate", "gt", "error_m")}

    @app.get(
        "/api/trajectory",
        response_model=TrajectoryModel,
        tags=["state"],
        responses={200: {"content": {"text/csv": {}}, "description": "JSON, or CSV with ?format=csv"}},
    )
    def trajectory(format: Literal["json", "csv"] = Query("json", description="json or csv")) -> Any:
        """The trajectory up to the current frame: JSON, or the CSV `bevpf run` writes (`runner.CSV_COLUMNS`)."""
        snap = session.snapshot()
        if format == "csv":
            name = Path(snap.log_name).stem or "log"
            return PlainTextResponse(
                session.trajectory_csv(snap),
                media_type="text/csv",
                headers={"Content-Disposition": f'attachment; filename="{name}_trajectory.csv"'},
            )
        h = snap.history
        return _clean({"columns": list(CSV_COLUMNS), "frames": h.frame.tolist(), "rows": h.csv.tolist()})

    @app.get("/api/history", response_model=HistoryModel, tags=["state"])
    def history() -> dict[str, Any]:
        """Per-frame series up to the current frame (estimate, ground truth, dead reckoning, GPS, ESS, α, σ², error)."""
        h = session.snapshot().history
        return _clean({name: getattr(h, name).tolist() for name in HistoryModel.model_fields})

    @app.get("/api/report", response_class=PlainTextResponse, tags=["state"],
             responses={200: {"content": {"text/markdown": {}}}})
    def report() -> PlainTextResponse:
        """The session report (Markdown): log, frames, ATE so far vs ground truth and dead reckoning, parameters, events."""
        snap = session.snapshot()
        name = Path(snap.log_name).stem or "log"
        return PlainTextResponse(
            session.report_markdown(snap),
            media_type="text/markdown",
            headers={"Content-Disposition": f'attachment; filename="{name}_report.md"'},
        )

    @app.get("/api/panels/{name}.png", tags=["state"], responses={200: {"content": {"image/png": {}}}})
    def panel(name: str) -> Response:
        """A panel of the current frame as PNG: rgb, depth, bev_c, bev_g, aerial_f or likelihood."""
        if name not in PANEL_NAMES:
            raise HTTPException(404, detail=f"no panel {name!r}; panels: {', '.join(PANEL_NAMES)}")
        if importlib.util.find_spec("app.console.panels") is None:
            raise HTTPException(503, detail="panels are not available: app/console/panels.py is not installed")
        from app.console.panels import render_panel

        snap = session.snapshot()
        key = (name, snap.version)
        png = panels.get(key)
        if png is None:
            try:
                png = render_panel(name, snap, session)
            except (LookupError, ValueError) as exc:
                raise HTTPException(404, detail=f"panel {name}: {exc}") from None
            except Exception as exc:  # a state the panel cannot draw: say so, keep serving
                logger.exception("console: panel %s failed at version %d", name, snap.version)
                raise HTTPException(404, detail=f"panel {name} cannot be drawn now ({type(exc).__name__}: {exc})") from None
            panels.put(key, png)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    # -- parameters ----------------------------------------------------------------------------------

    def params_dict(snap: SessionSnapshot) -> dict[str, Any]:
        changed = [k for k in FilterConfig.model_fields if getattr(snap.params, k) != getattr(snap.config_params, k)]
        return {"params": snap.params.model_dump(mode="json"), "config": snap.config_params.model_dump(mode="json"),
                "changed": changed}

    @app.get("/api/params", response_model=ParamsModel, tags=["parameters"])
    def get_params() -> dict[str, Any]:
        """The live filter parameters and those of the config files."""
        return params_dict(session.snapshot())

    @app.put("/api/params", response_model=ParamsModel, tags=["parameters"])
    async def put_params(
        values: dict[str, Any] = Body(..., examples=[{"tau_s": 0.05, "num_particles": 256}]),
    ) -> dict[str, Any]:
        """Change parameters (any keys of the filter config); applied from the next step. 400 names a bad key."""
        await command(SetParams(values))
        return params_dict(session.snapshot())

    @app.post("/api/params/reset", response_model=ParamsModel, tags=["parameters"])
    async def reset_params() -> dict[str, Any]:
        """Return to the parameters of the config files (from the next step)."""
        await command(ResetParams())
        return params_dict(session.snapshot())

    @app.get("/api/params/export", response_class=PlainTextResponse, tags=["parameters"],
             responses={200: {"content": {"application/x-yaml": {}}}})
    def export_params() -> PlainTextResponse:
        """The live parameters as a filter config YAML (usable as configs/filter/<name>.yaml)."""
        return PlainTextResponse(
            session.params_yaml(), media_type="application/x-yaml",
            headers={"Content-Disposition": 'attachment; filename="filter.yaml"'},
        )

    # -- commands ------------------------------------------------------------------------------------

    @app.post("/api/init", response_model=StateModel, tags=["commands"])
    async def init(body: InitRequest) -> Any:
        """Initialise the filter around a pose (UTM, or lon/lat) at the current frame."""
        if body.frame == "gps":
            return await command(InitialiseFromGps(body.theta, body.sigma_xy_m, body.sigma_yaw_rad))
        if body.frame == "latlon":
            if not (-90 <= body.y <= 90 and -180 <= body.x <= 180):
                raise HTTPException(400, detail=f"lat/lon out of range: latitude y={body.y}, longitude x={body.x}")
            xy = session.geomap.local_to_utm(session.geomap.latlon_to_local(body.y, body.x))
            pose = (float(xy[0]), float(xy[1]), body.theta)
        else:
            pose = (body.x, body.y, body.theta)
        return await command(Initialise(pose, body.sigma_xy_m, body.sigma_yaw_rad))

    @app.post("/api/global_localise", response_model=StateModel, tags=["commands"],
              responses={202: {"description": "still searching; the state so far (see progress)"}})
    async def global_localise(body: GlobalLocaliseRequest | None = None) -> Any:
        """Initialise without a pose: search a region of the map (a disc, a box, the GPS fix's k-sigma disc,
        or the whole map when it is small) and seed the particles at the modes found. 400 for a bad or
        off-map region, 409 when the session cannot (not BEV-Patch-PF, region=gps without a fix)."""
        body = GlobalLocaliseRequest() if body is None else body
        try:
            region = search_region(body, session.geomap)
        except ValueError as exc:
            raise HTTPException(400, detail=str(exc)) from None
        return await command(GlobalLocalise(region, k_sigma=body.k_sigma, min_radius_m=body.min_radius_m))

    def region_tool_state() -> dict[str, Any]:
        from app.console.scene import scene_of

        scene = scene_of(session)
        if scene is None:
            raise HTTPException(503, detail="this console has no map view")
        click = scene.last_click
        return {"armed": scene.box_tool_armed, "last_click": None if click is None else {
            "x": float(click.xy_utm[0]), "y": float(click.xy_utm[1]), "lat": click.lat_deg, "lon": click.lon_deg}}

    @app.get("/api/region_tool", response_model=RegionToolModel, tags=["commands"])
    async def get_region_tool() -> Any:
        """The map view's "Search box" tool (armed or not) and the last click on the map."""
        return region_tool_state()

    @app.post("/api/region_tool", response_model=RegionToolModel, tags=["commands"])
    async def set_region_tool(body: RegionToolRequest | None = None) -> Any:
        """Arm the map view's "Search box" tool: the operator's next drag on the map is a box, and global
        localisation searches it (503 without a map view)."""
        from app.console.scene import scene_of

        scene = scene_of(session)
        if scene is None:
            raise HTTPException(503, detail="this console has no map view")
        await asyncio.to_thread(scene.arm_box_tool, True if body is None else body.armed)
        return region_tool_state()

    @app.post("/api/reset", response_model=StateModel, tags=["commands"])
    async def reset() -> Any:
        """Forget the filter state (uninitialised at the current frame)."""
        return await command(Reset())

    @app.post("/api/step", response_model=StateModel, tags=["commands"])
    async def step() -> Any:
        """Process the next frame."""
        return await command(StepForward())

    @app.post("/api/step_back", response_model=StateModel, tags=["commands"])
    async def step_back() -> Any:
        """Return to the exact filter state at the previous frame."""
        return await command(StepBack())

    @app.post("/api/seek", response_model=StateModel, tags=["commands"],
              responses={202: {"description": "still seeking; the state so far (see progress)"}})
    async def seek(body: SeekRequest) -> Any:
        """Go to a frame (index or seconds since the first frame); 202 while a long forward seek runs."""
        return await command(Seek(frame=body.frame, time_s=body.time_s))

    @app.post("/api/play", response_model=StateModel, tags=["commands"])
    async def play() -> Any:
        """Play from the current frame at the log's rate × speed."""
        return await command(Play())

    @app.post("/api/pause", response_model=StateModel, tags=["commands"])
    async def pause() -> Any:
        """Stop playing (or seeking)."""
        return await command(Pause())

    @app.post("/api/speed", response_model=StateModel, tags=["commands"])
    async def speed(body: SpeedRequest) -> Any:
        """Set the playback speed factor."""
        return await command(SetSpeed(body.factor))

    @app.post("/api/rerun", response_model=StateModel, tags=["commands"])
    async def rerun() -> Any:
        """Process the current frame again from the state before it, with the current parameters."""
        return await command(Rerun())

    @app.get("/api/logs", response_model=LogsModel, tags=["logs"])
    def logs() -> dict[str, Any]:
        """The recordings under the data root."""
        root = session.data_root
        return {"data_root": None if root is None else str(root), "current": session.snapshot().log_path,
                "logs": session.list_logs()}

    @app.post("/api/log", response_model=StateModel, tags=["logs"])
    async def load_log(body: LogRequest) -> Any:
        """Open another log of the same map (under the data root); the filter starts uninitialised."""
        return await command(LoadLog(body.path))

    # -- live ----------------------------------------------------------------------------------------

    @app.post("/api/live/reset", response_model=StateModel, tags=["live"],
              responses={409: {"description": "not a live console"}})
    async def reset_live_source() -> Any:
        """Forget the robot's streams and the live frames (after it restarted its clock or odometry)."""
        return await command(ResetLiveSource())

    if session.live:
        from app.console.ingest import ingest_router

        assert session.assembler is not None
        app.include_router(
            ingest_router(session.assembler, max_message_bytes=ingest_max_message_bytes,
                          authorize=lambda conn: conn.scope.get("bevpf.role") == "operator"
                          or conn.scope["type"] == "http"),
            tags=["live"],
        )

    # -- the state stream ------------------------------------------------------------------------------

    @app.websocket("/api/stream")
    async def stream(websocket: WebSocket) -> None:
        """The state JSON whenever it changes (at most every 30 ms). ``?ack=1``: the client acknowledges
        each state with ``{"ack": <version>}`` and gets the next one only then (one in flight: a slow
        client reads the newest state, never a backlog); ``?max_rate_hz=R``: at most R states a second."""
        query = websocket.query_params
        try:
            max_rate_hz = float(query.get("max_rate_hz", "inf"))
        except ValueError:
            max_rate_hz = math.inf
        interval_s = min(max(_STREAM_MIN_INTERVAL_S, 1.0 / max_rate_hz), 10.0) if max_rate_hz > 0 \
            else _STREAM_MIN_INTERVAL_S
        acknowledged = query.get("ack", "").lower() in ("1", "true", "yes")
        await websocket.accept()

        async def send(snapshot: SessionSnapshot) -> None:
            await websocket.send_text(json.dumps(state_dict(snapshot, session)))

        sender: LatestWinsSender = LatestWinsSender(
            send, min_interval_s=interval_s, window=STREAM_ACK_WINDOW if acknowledged else None,
            key=lambda snapshot: snapshot.version,
        )
        hub.senders.add(sender)
        sender.offer(session.snapshot())

        async def drain() -> None:  # acknowledgements; notice the client leaving even when nothing changes
            with contextlib.suppress(WebSocketDisconnect):
                while True:
                    message = await websocket.receive()
                    if message["type"] == "websocket.disconnect":
                        return
                    data = message.get("text") or message.get("bytes") or ""
                    if len(data) > STREAM_MAX_CLIENT_MESSAGE_BYTES:
                        await websocket.close(code=1009, reason="the state stream takes no messages this large")
                        return
                    version = parse_ack(data if isinstance(data, str) else data.decode("utf-8", "replace"))
                    if version is not None:
                        sender.ack(version)

        tasks = [asyncio.create_task(drain()), asyncio.create_task(sender.run())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            hub.senders.discard(sender)
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                    await task

    # -- viser, proxied ------------------------------------------------------------------------------

    @app.get("/viser", include_in_schema=False)
    def viser_redirect() -> RedirectResponse:
        return RedirectResponse("/viser/")

    @app.get("/viser/{path:path}", include_in_schema=False)
    async def viser_http(path: str, request: Request) -> Response:
        if viser_url is None:
            raise HTTPException(503, detail="the map view (viser) is not running")
        import httpx

        headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
        try:
            async with http["client"].stream(
                "GET", f"{viser_url}/{path}", params=request.query_params, headers=headers
            ) as upstream:
                body = b"".join([chunk async for chunk in upstream.aiter_raw()])
        except httpx.HTTPError as exc:
            raise HTTPException(502, detail=f"the map view (viser at {viser_url}) did not answer: {exc}") from None
        keep = ("content-type", "content-encoding", "cache-control")
        return Response(body, status_code=upstream.status_code,
                        headers={k: upstream.headers[k] for k in keep if k in upstream.headers})

    async def viser_ws(websocket: WebSocket) -> None:
        if viser_url is None:
            await websocket.close(code=1011, reason="the map view (viser) is not running")
            return
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed
        from websockets.typing import Subprotocol

        offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
        target = "ws" + viser_url.removeprefix("http")
        try:
            upstream = await connect(target, subprotocols=offered or None, max_size=_VISER_WS_MAX_BYTES,
                                     compression=None, open_timeout=10)
        except (OSError, TimeoutError) as exc:
            logger.warning("console: viser at %s refused the websocket: %s", target, exc)
            await websocket.close(code=1011, reason="the map view (viser) is not reachable")
            return
        await websocket.accept(subprotocol=upstream.subprotocol)
        operator = websocket.scope.get("bevpf.role", "operator") == "operator"

        async def to_viser() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                data = data if data is not None else message.get("text", "")
                if operator or viser_message_for_watcher(data):
                    await upstream.send(data)

        async def to_browser() -> None:
            with contextlib.suppress(ConnectionClosed):
                async for data in upstream:
                    if isinstance(data, bytes):
                        await websocket.send_bytes(data)
                    else:
                        await websocket.send_text(data)

        tasks = [asyncio.create_task(to_viser()), asyncio.create_task(to_browser())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, ConnectionClosed, RuntimeError):
                    await task
            code, reason = upstream.close_code, upstream.close_reason
            await upstream.close()
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):  # the browser may be gone already
                await websocket.close(code=code if code and code != 1006 else 1000, reason=reason or "")

    # The client connects to its page URL without the trailing slash (`/viser`); accept both.
    app.add_api_websocket_route("/viser", viser_ws)
    app.add_api_websocket_route("/viser/", viser_ws)

    # -- the page ------------------------------------------------------------------------------------

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        page = web_assets_dir / "index.html"
        if not page.is_file():
            raise HTTPException(404, detail=f"the operator page {page} is missing")
        return FileResponse(page, headers={"Cache-Control": "no-cache"})

    app.mount("/assets", StaticFiles(directory=web_assets_dir, check_dir=False), name="assets")
    return app

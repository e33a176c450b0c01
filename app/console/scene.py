"""The console's map view in viser: orthophoto, particles, estimate, tracks, aerial crop; operator init.

`MapScene(server, session)` draws, in the map-local frame (UTM − `GeoMap.origin_utm`; x east, y north,
z up, metres):

- the orthophoto north-up on the ground (z = 0), at any map size (`app.console.map_tiles`): the whole
  map once, small (a base layer of the shared scene, sent to each browser when it connects), and per
  browser the tiles its view needs at the level that matches its zoom, read on demand from the map's
  pyramid;
- per browser (viser's client-scoped scene, so each browser gets only what it shows, at its own
  rate): the particles as ONE point cloud coloured by weight (`panels.weight_colors`) and heading
  ticks for the heaviest ones (one line-segments node); the estimate with its heading and its 2σ
  position-covariance ellipse; the ground-truth pose; the tracks of the estimate, the ground truth,
  dead reckoning (odometry from the init pose) and the GPS fixes; the outline of the aerial crop the
  particles were scored on; a scale bar at the bottom-left of its view;
- a map panel (viser GUI) with the "2D Pose Estimate" tool, fit-map view, the UTM and latitude /
  longitude of the last click, a legend, and per browser a "View" folder: the link readout, the
  most map updates a second it wants, follow-robot, and the layer switches.

Bandwidth (the robot's Wi-Fi, see `app.console.bandwidth`): a browser gets an update only when its
previous one has arrived: after each update the scene sends a lag probe (a localStorage read the
browser answers once it has handled everything before it) and waits for the answer (or
`probe_timeout_s`) before the next. Updates are at most the browser's chosen rate, and at most one
per twice the smoothed round trip (`LinkMonitor.period_s`): a slow link gets fewer, newer updates
instead of a growing backlog. A smoothed round trip over `LinkMonitor.degraded_rtt_s` shows "link
degraded" in the browser's View folder and in the operator page (a `postMessage` from the map's
iframe to the page). Layers switched off are not sent at all; tracks are sent in chunks of
`track_chunk_frames` frames, of which only the chunks that changed (normally the last, growing one)
go out again; unchanged properties are never re-sent (viser compares them).

One render thread draws: snapshots from `session.subscribe` replace each other (only the newest is
drawn), each browser's view when it is due; one probe thread per browser waits for its answers, and
one loader thread per browser sends its orthophoto tiles (`OrthophotoLayer`).

Operator initialisation works as RViz's "2D Pose Estimate": arm the tool, press on the map where the
robot is (the position) and drag towards where it faces (the heading); a preview arrow with the 2σ
spread circle follows the pointer; on release the scene submits `Initialise` to the session with the
spread of the live filter parameters (`init_sigma_xy_m`, `init_sigma_yaw_rad`, which the page sets).
The gesture uses viser's scene-node drag on the orthophoto (base layer and tiles): its start is the
ray hit on the orthophoto, its end the pointer on the camera-parallel plane through that hit, both
brought down to the ground along the camera ray (`ray_to_ground`; coarser levels lie a hair below the
ground), so a tilted view places the pose correctly too.

The "Search box" tool (its button in the Map folder, or `arm_box_tool` from the page through
``POST /api/region_tool``) works the same way: press at one corner, drag to the opposite one (a preview
rectangle follows the pointer); on release the scene submits `GlobalLocalise` with
`SearchRegion.box` of the two corners (UTM). One tool is armed at a time.

Convention:
    Cameras as viser reports them: `wxyz` rotates OpenCV camera coordinates (x right, y down, z forward)
    into the world, `fov` is vertical (radians), screen positions are (u, v) in [0, 1] from the
    top-left corner. "Top-down" views look straight down with north up on the screen, the camera a hair
    south of the vertical through its target (a camera exactly above it has no defined "up").
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
import weakref
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
from viser import _messages as _viser_messages  # RunJavascriptMessage (see `_report_to_page`)

from app.console.bandwidth import LINK_PROBE_KEY, LinkMonitor
from app.console.map_tiles import OrthophotoLayer
from app.console.panels import weight_colors, weight_ramp
from app.console.commands import GlobalLocalise, Initialise
from bevpf_core.localization.search_region import SearchRegion

__all__ = [
    "COLORS",
    "LAYERS",
    "ClickInfo",
    "ClientView",
    "MapScene",
    "chunk_slices",
    "ground_to_screen",
    "meters_per_pixel",
    "nice_length_m",
    "ray_to_ground",
    "screen_to_ground",
    "top_down_camera",
]

_log = logging.getLogger(__name__)

# Heights above the ground (m) that order the overlays above the orthophoto and each other. They are
# centimetres so that perspective does not shift them visibly off their ground position (an overlay at
# height z seen from height h appears displaced by z / h of its distance from the view's centre); the
# cameras' near plane follows the viewing distance (`_NEAR_FRACTION`) to keep the depth buffer fine
# enough to separate them at any zoom.
_Z_CROP, _Z_GPS, _Z_TRACKS, _Z_GT, _Z_PARTICLES, _Z_POSES, _Z_TOOL, _Z_SCALE_BAR = (
    0.010, 0.015, 0.020, 0.025, 0.030, 0.035, 0.040, 0.045
)
_NEAR_FRACTION = 0.05  # near plane = this × the distance to the look-at point
# Colours (RGB) of the layers; the legend in the map panel lists them.
COLORS: dict[str, tuple[int, int, int]] = {
    "estimate": (255, 79, 216),
    "ground_truth": (60, 220, 90),
    "dead_reckoning": (255, 159, 28),
    "gps": (255, 225, 77),
    "crop": (56, 189, 248),
    "tool": (196, 181, 253),
    "click": (56, 189, 248),
}
LAYERS: dict[str, str] = {
    "particles": "Particles",
    "headings": "Particle headings",
    "estimate": "Estimate + 2σ",
    "ground_truth": "Ground truth",
    "dead_reckoning": "Dead reckoning",
    "gps": "GPS fixes",
    "estimate_track": "Estimate track",
    "crop": "Aerial crop",
}
"""The layer switches of a browser's view (key → label); all on by default."""
_TRACK_LAYER = {"estimate": "estimate_track", "ground_truth": "ground_truth", "dead_reckoning": "dead_reckoning"}
_ESTIMATE_ARROW_COLOR = (255, 255, 255)
_TOP_VIEW_SOUTH_OFFSET = 1e-4  # fraction of the height the camera sits south of its target
_DEFAULT_M_PER_PX = 0.5  # marker sizes for a browser whose camera has not reported yet
_IDLE_PROBE_S = 5.0  # an idle browser's link is probed this often (the badge recovers while paused)
_PAGE_REPORT_S = 2.0  # the operator page hears about the link at most this often (and on a change)
_RATE_WINDOW_S = 5.0  # updates per second are counted over this window
_POSE_TOOL_HINT = "Then press on the map at the robot's position and drag towards its heading."
_BOX_TOOL_HINT = "Then drag a box on the map: global localisation searches it."
_BOX_LABEL, _BOX_ARMED_LABEL = "Search box", "Drag a box on the map…"

# The scene of each session, for the API (`scene_of`): the page arms the box tool through it.
_SCENES: weakref.WeakKeyDictionary[Any, MapScene] = weakref.WeakKeyDictionary()


def scene_of(session: Any) -> MapScene | None:
    """The open `MapScene` of a session, or None."""
    return _SCENES.get(session)


# ------------------------------------------------------------------------------------------ camera math


def _camera_rotation(wxyz: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) → (3, 3) rotation `R_world_camera`."""
    w, x, y, z = (float(v) for v in np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def ray_to_ground(origin: np.ndarray, through: np.ndarray) -> np.ndarray | None:
    """Where the ray from `origin` through `through` meets the ground plane z = 0.

    Args:
        origin: (3,) ray origin (the camera), world metres.
        through: (3,) a second point on the ray.

    Returns:
        (2,) float64 ground point (x, y), or None when the ray is parallel to the ground or points up.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(through, dtype=np.float64) - o
    if abs(d[2]) < 1e-12:
        return None
    t = -o[2] / d[2]
    if t <= 0:
        return None
    return (o + t * d)[:2]


def screen_to_ground(
    position: np.ndarray, wxyz: np.ndarray, fov_rad: float, aspect: float, screen_uv: np.ndarray
) -> np.ndarray | None:
    """The ground point (z = 0) under a screen position of a pinhole camera.

    Args:
        position: (3,) camera position, world metres.
        wxyz: (4,) camera orientation `R_world_camera` (OpenCV axes, see the module Convention).
        fov_rad: vertical field of view.
        aspect: width / height of the view.
        screen_uv: (2,) screen position, (0, 0) top-left, (1, 1) bottom-right.

    Returns:
        (2,) float64 (x, y), or None when that pixel sees no ground.
    """
    u, v = (float(s) for s in screen_uv)
    tan_half = math.tan(fov_rad / 2.0)
    ray_camera = np.array([(2.0 * u - 1.0) * tan_half * aspect, (2.0 * v - 1.0) * tan_half, 1.0])
    p = np.asarray(position, dtype=np.float64)
    return ray_to_ground(p, p + _camera_rotation(wxyz) @ ray_camera)


def ground_to_screen(
    position: np.ndarray, wxyz: np.ndarray, fov_rad: float, aspect: float, xy: np.ndarray
) -> np.ndarray | None:
    """The screen position (u, v) of a ground point (x, y, 0); the inverse of `screen_to_ground`.

    Returns:
        (2,) float64 (u, v), or None when the point is behind the camera.
    """
    R = _camera_rotation(wxyz)
    point = np.array([float(xy[0]), float(xy[1]), 0.0]) - np.asarray(position, dtype=np.float64)
    c = R.T @ point
    if c[2] <= 0:
        return None
    tan_half = math.tan(fov_rad / 2.0)
    return np.array([(c[0] / c[2] / (tan_half * aspect) + 1.0) / 2.0, (c[1] / c[2] / tan_half + 1.0) / 2.0])


def meters_per_pixel(distance_m: float, fov_rad: float, image_height_px: int) -> float:
    """Ground metres per screen pixel at a viewing distance (exact for a plane facing the camera)."""
    return 2.0 * distance_m * math.tan(fov_rad / 2.0) / max(int(image_height_px), 1)


def top_down_camera(center_xy: np.ndarray, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and look-at of a top-down, north-up camera `height_m` above a ground point.

    Returns:
        (position (3,), look_at (3,)), float64.
    """
    x, y = float(center_xy[0]), float(center_xy[1])
    south = max(_TOP_VIEW_SOUTH_OFFSET * height_m, 1e-3)
    return np.array([x, y - south, height_m]), np.array([x, y, 0.0])


def nice_length_m(max_m: float) -> float:
    """The largest 1, 2 or 5 × 10^k metres not above `max_m` (scale-bar lengths)."""
    if not (max_m > 0 and math.isfinite(max_m)):
        return 1.0
    exponent = math.floor(math.log10(max_m))
    for mantissa in (5.0, 2.0, 1.0):
        if mantissa * 10**exponent <= max_m:
            return mantissa * 10**exponent
    return 10 ** (exponent - 1) * 5.0

# ------------------------------------------------------------------------------------------ geometry helpers


def _polyline_segments(xy: np.ndarray, z: float) -> np.ndarray:
    """(M, 2) points (NaN rows break the line) → (K, 2, 3) float32 segments between consecutive finite points."""
    xy = np.asarray(xy, dtype=np.float64)
    finite = np.isfinite(xy).all(axis=1)
    pair = finite[:-1] & finite[1:]
    a, b = xy[:-1][pair], xy[1:][pair]
    out = np.empty((len(a), 2, 3), dtype=np.float32)
    out[:, 0, :2], out[:, 1, :2] = a, b
    out[:, :, 2] = z
    return out


def chunk_slices(num_points: int, chunk: int, *, overlap: int = 1) -> list[slice]:
    """The chunks a track of `num_points` points is drawn in: point ranges of `chunk` steps each.

    Chunk i covers points ``[i·chunk, (i+1)·chunk + overlap)`` (clipped to the track), so with
    ``overlap=1`` consecutive chunks share their end point and the line has no gaps; a track that
    grows changes only its last chunk (or adds one).

    Args:
        num_points: points in the track (M ≥ 0).
        chunk: steps per chunk (≥ 1).
        overlap: points a chunk repeats from the next (1 for lines, 0 for point sets).

    Returns:
        The slices, in order.
    """
    if chunk < 1 or overlap < 0:
        raise ValueError(f"chunk must be ≥ 1 and overlap ≥ 0, got {chunk}, {overlap}")
    count = math.ceil((num_points - overlap) / chunk) if num_points > overlap else 0
    return [slice(i * chunk, min((i + 1) * chunk + overlap, num_points)) for i in range(count)]


def _arrow_segments(xy: np.ndarray, yaw_rad: float, length_m: float, z: float) -> np.ndarray:
    """(3, 2, 3) segments of an arrow (shaft and two head strokes) from `xy` along `yaw_rad`."""
    start = np.asarray(xy, dtype=np.float64)[:2]
    direction = np.array([math.cos(yaw_rad), math.sin(yaw_rad)])
    tip = start + length_m * direction
    segments = [(start, tip)]
    for side in (+1.0, -1.0):
        angle = yaw_rad + math.pi + side * math.radians(28.0)
        segments.append((tip, tip + 0.35 * length_m * np.array([math.cos(angle), math.sin(angle)])))
    out = np.array([[[*a, z], [*b, z]] for a, b in segments], dtype=np.float32)
    return out


def _ring_segments(center: np.ndarray, cov_xy: np.ndarray, scale: float, z: float, n: int = 64) -> np.ndarray:
    """(n, 2, 3) segments of the `scale`-σ ellipse of a 2×2 covariance around `center`."""
    cov = np.asarray(cov_xy, dtype=np.float64)
    cov = 0.5 * (cov + cov.T)
    values, vectors = np.linalg.eigh(cov)
    radii = scale * np.sqrt(np.clip(values, 0.0, None))
    t = np.linspace(0.0, 2.0 * math.pi, n + 1)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1) * radii
    points = circle @ vectors.T + np.asarray(center, dtype=np.float64)[:2]
    return _polyline_segments(points, z)


def _square_segments(corners_xy: np.ndarray, z: float) -> np.ndarray:
    """(4, 2, 3) segments of a closed quadrilateral given its 4 corners in order."""
    closed = np.concatenate([corners_xy, corners_xy[:1]], axis=0)
    return _polyline_segments(closed, z)


@dataclass(frozen=True)
class _Geometry:
    """What a snapshot draws, in map-local metres, computed once per snapshot for every browser.

    Attributes:
        version, frame_index: the snapshot's.
        particles: (N, 3) float32 ground points, or None; colors: (N, 3) uint8.
        top_xy, top_yaw, top_colors: the heaviest particles (heaviest last): (K, 2), (K,), (K, 3).
        estimate: (x, y, θ) or None; cov_xy: (2, 2) or None (not finite). gt: (x, y, θ) or None.
        tracks: track key → (M, 2) float64 points (NaN where unknown), or None before initialisation.
        gps: (M, 2) float64 fixes (NaN rows: none that frame), or None.
        crop: (4, 2) corners of the aerial crop, or None.
    """

    version: int | None
    frame_index: int | None
    particles: np.ndarray | None
    colors: np.ndarray | None
    top_xy: np.ndarray | None
    top_yaw: np.ndarray | None
    top_colors: np.ndarray | None
    estimate: np.ndarray | None
    cov_xy: np.ndarray | None
    gt: np.ndarray | None
    tracks: dict[str, np.ndarray | None]
    gps: np.ndarray | None
    crop: np.ndarray | None


def _geometry(snapshot: Any, origin_utm: np.ndarray, top_particles: int) -> _Geometry:
    result = None if snapshot is None else snapshot.result
    particles = colors = top_xy = top_yaw = top_colors = None
    if result is not None and result.particles is not None:
        poses = result.particles.poses.detach().cpu().double().numpy()  # (N, 3) map-local
        log_w = result.particles.log_weights.detach().cpu().double().numpy()
        particles = np.concatenate([poses[:, :2], np.full((len(poses), 1), _Z_PARTICLES)], axis=1).astype(np.float32)
        colors = weight_colors(log_w)
        top = np.argsort(log_w)[-top_particles:]
        top_xy, top_yaw, top_colors = poses[top, :2], poses[top, 2], colors[top]
    estimate = cov_xy = None
    if result is not None:
        pose = np.asarray(result.pose_utm, dtype=np.float64)
        estimate = np.array([*(pose[:2] - origin_utm), pose[2]])
        cov = np.asarray(result.covariance, dtype=np.float64)[:2, :2]
        cov_xy = cov if np.isfinite(cov).all() else None
    frame = None if snapshot is None else snapshot.frame
    gt_utm = result.gt_pose_utm if result is not None else getattr(frame, "gt_pose_utm", None)
    gt = None
    if gt_utm is not None:
        g = np.asarray(gt_utm, dtype=np.float64)
        gt = np.array([*(g[:2] - origin_utm), g[2]])
    history = None if snapshot is None else snapshot.history
    tracks: dict[str, np.ndarray | None] = dict.fromkeys(_TRACK_LAYER)
    gps = None
    if history is not None and len(history.t):
        tracks = {
            "estimate": np.asarray(history.est_utm)[:, :2] - origin_utm,
            "ground_truth": np.asarray(history.gt_utm)[:, :2] - origin_utm,
            "dead_reckoning": np.asarray(history.odom_utm)[:, :2] - origin_utm,
        }
        gps = np.asarray(history.gps_utm)[:, :2] - origin_utm
    crop = None
    aerial = None if snapshot is None else snapshot.aerial
    if aerial is not None:
        s = float(aerial.crop.size_px)
        crop = aerial.crop.crop_to_local(np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]]))
    return _Geometry(
        version=None if snapshot is None else snapshot.version,
        frame_index=None if snapshot is None else snapshot.frame_index,
        particles=particles, colors=colors, top_xy=top_xy, top_yaw=top_yaw, top_colors=top_colors,
        estimate=estimate, cov_xy=cov_xy, gt=gt, tracks=tracks, gps=gps, crop=crop,
    )


# ------------------------------------------------------------------------------------------ the scene


@dataclass(frozen=True)
class ClickInfo:
    """Where the operator last clicked on the map.

    Attributes:
        xy_local: (2,) float64 map-local metres.
        xy_utm: (2,) float64 UTM easting, northing (m).
        lat_deg, lon_deg: WGS 84 latitude / longitude.
        zone: the UTM zone, e.g. "17N".
    """

    xy_local: np.ndarray
    xy_utm: np.ndarray
    lat_deg: float
    lon_deg: float
    zone: str

    def markdown(self) -> str:
        """The click as the map panel shows it."""
        lat = f"{abs(self.lat_deg):.6f}° {'N' if self.lat_deg >= 0 else 'S'}"
        lon = f"{abs(self.lon_deg):.6f}° {'E' if self.lon_deg >= 0 else 'W'}"
        return (
            f"**Last click** (UTM {self.zone})  \n"
            f"E {self.xy_utm[0]:.2f} m · N {self.xy_utm[1]:.2f} m  \n{lat}, {lon}"
        )


class ClientView:
    """One browser's map view: what it asked for, the scene nodes it has, and its link.

    Created by `MapScene` when a browser connects (read it with `MapScene.view`; change its settings
    with `MapScene.set_view`). Its mutable state belongs to the scene's render thread and the
    browser's probe thread, under the scene's lock.

    Attributes:
        client: viser's handle of the browser.
        link: the `LinkMonitor` of its lag probes.
        layers: layer key (`LAYERS`) → shown. Hidden layers are not sent.
        max_rate_hz: the most map updates a second it asked for.
        follow: its camera follows the estimate.
        drawn_version: version of the snapshot it was last sent (None: none yet).
        draws: updates sent to it.
        m_per_px: ground metres per screen pixel of its view (NaN until its camera reports).
        nodes: its client-scoped scene nodes by role (particles, headings, estimate, ellipse, gt,
            crop, and the track groups track_<key>, gps).
        chunks: track key (and "gps") → the chunk nodes drawn so far, in order.
    """

    def __init__(self, client: viser.ClientHandle, link: LinkMonitor, *, max_rate_hz: float) -> None:
        self.client = client
        self.link = link
        self.layers: dict[str, bool] = dict.fromkeys(LAYERS, True)
        self.max_rate_hz = float(max_rate_hz)
        self.follow = False
        self.drawn_version: int | None = None
        self.draws = 0
        self.m_per_px = math.nan
        self.nodes: dict[str, Any] = {}
        self.chunks: dict[str, list[Any]] = {key: [] for key in (*_TRACK_LAYER, "gps")}
        self.closed = False
        self.dirty = True  # draw even if the snapshot did not change (settings, zoom, link state)
        self.in_flight = False  # an update (or idle probe) is waiting for its probe's answer
        self.next_due = 0.0
        self.probe_sent_at = 0.0
        self.last_probe = -math.inf
        self.probe_wanted = threading.Event()
        self.draw_times: deque[float] = deque(maxlen=256)
        self.drawn_m_per_px = math.nan
        self.bar_key: tuple[float, float, float, float] | None = None
        self.page_report: tuple[float, bool] = (-math.inf, False)  # (when, degraded) last told the page
        self.gui: dict[str, Any] = {}

    @property
    def updates_per_s(self) -> float:
        """Updates sent over the last few seconds, per second."""
        now = time.monotonic()
        return sum(now - t <= _RATE_WINDOW_S for t in self.draw_times) / _RATE_WINDOW_S


class MapScene:
    """The map view of one `ConsoleSession` in a viser server (see the module docstring).

    Args:
        server: the console's viser server.
        session: the `ConsoleSession`: `geomap`, `snapshot()`, `subscribe(callback)`, `submit(command)`.
        max_rate_hz: the most map updates a second a browser can ask for.
        default_rate_hz: what a browser gets until it asks otherwise.
        tile_px: side of the orthophoto's tiles, in the pixels of their level.
        base_px: the orthophoto's base layer (the whole map, sent to every browser) fits this on its
            longer side (≤ 4096, the texture limit of common GPUs).
        top_particles: particles that get a heading tick (the heaviest).
        track_chunk_frames: frames per track chunk (see `chunk_slices`).
        probe_timeout_s: how long an update waits for its lag probe's answer before the next may go.
        degraded_rtt_s, recovered_rtt_s: the `LinkMonitor` thresholds of "link degraded".

    Attributes:
        last_click: the last click on the map (`ClickInfo`), or None.
        pose_tool_armed: the "2D Pose Estimate" tool waits for a drag.
        box_tool_armed: the "Search box" tool waits for a drag.
        orthophoto: the `OrthophotoLayer` of the session's map.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        session: Any,
        *,
        max_rate_hz: float = 10.0,
        default_rate_hz: float = 5.0,
        tile_px: int = 512,
        base_px: int = 1024,
        top_particles: int = 20,
        track_chunk_frames: int = 32,
        probe_timeout_s: float = 3.0,
        degraded_rtt_s: float = 0.5,
        recovered_rtt_s: float = 0.25,
    ) -> None:
        if not 0 < default_rate_hz <= max_rate_hz:
            raise ValueError(f"need 0 < default_rate_hz ≤ max_rate_hz, got {default_rate_hz}, {max_rate_hz}")
        if track_chunk_frames < 1 or not probe_timeout_s > 0:
            raise ValueError(f"track_chunk_frames must be ≥ 1 and probe_timeout_s > 0, got {track_chunk_frames}, "
                             f"{probe_timeout_s}")
        LinkMonitor(degraded_rtt_s=degraded_rtt_s, recovered_rtt_s=recovered_rtt_s)  # check the thresholds now
        self.server = server
        self.session = session
        self.max_rate_hz = float(max_rate_hz)
        self.default_rate_hz = float(default_rate_hz)
        self.tile_px = int(tile_px)
        self.base_px = int(base_px)
        self.top_particles = int(top_particles)
        self.track_chunk_frames = int(track_chunk_frames)
        self.probe_timeout_s = float(probe_timeout_s)
        self._link_thresholds = (float(degraded_rtt_s), float(recovered_rtt_s))
        self.last_click: ClickInfo | None = None
        self.pose_tool_armed = False
        self.box_tool_armed = False

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._latest: Any = None
        self._stopped = False
        self._views: dict[int, ClientView] = {}
        self._probe_threads: list[threading.Thread] = []
        self._geometry_cache: _Geometry | None = None
        self._drag_start: np.ndarray | None = None
        self._geomap: Any = None
        self.orthophoto: OrthophotoLayer | None = None

        server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False, brand_color=(56, 189, 248))
        server.scene.set_up_direction("+z")
        server.scene.world_axes.visible = False
        self._make_tool_nodes()
        self._make_gui()
        self._load_map(session.geomap)

        self._unsubscribe = session.subscribe(self._on_snapshot)
        self._on_snapshot(session.snapshot())  # after subscribing: no snapshot can slip between the two
        self._thread = threading.Thread(target=self._run, name="map-scene", daemon=True)
        self._thread.start()
        server.on_client_connect(self._on_client_connect)  # also runs for browsers connected already
        server.on_client_disconnect(self._on_client_disconnect)
        with contextlib.suppress(TypeError):  # a session that cannot be weakly referenced: no page arming
            _SCENES[session] = self

    # ------------------------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Stop following the session (unsubscribe, stop the render and probe threads)."""
        self._unsubscribe()
        with contextlib.suppress(TypeError):
            if _SCENES.get(self.session) is self:
                del _SCENES[self.session]
        with self._wake:
            self._stopped = True
            for view in self._views.values():
                view.probe_wanted.set()
            self._wake.notify_all()
        self._thread.join(timeout=5.0)
        for thread in self._probe_threads:
            thread.join(timeout=1.0)
        self.orthophoto.close()

    def view(self, client_id: int) -> ClientView | None:
        """The view of a connected browser (by viser client id), or None."""
        with self._lock:
            return self._views.get(client_id)

    @property
    def views(self) -> dict[int, ClientView]:
        """The views of the connected browsers by viser client id (a copy of the mapping)."""
        with self._lock:
            return dict(self._views)

    @property
    def applied_version(self) -> int | None:
        """The newest snapshot version drawn to any browser (None before the first)."""
        versions = [v.drawn_version for v in self.views.values() if v.drawn_version is not None]
        return max(versions) if versions else None

    def set_view(
        self,
        client_id: int,
        *,
        layers: dict[str, bool] | None = None,
        max_rate_hz: float | None = None,
        follow: bool | None = None,
    ) -> None:
        """Change what one browser's view shows (as its View folder does).

        Args:
            client_id: the browser (viser client id).
            layers: layer key (`LAYERS`) → shown, for the layers to change.
            max_rate_hz: its most map updates a second (0 < rate ≤ `max_rate_hz`).
            follow: its camera follows the estimate.

        Raises:
            KeyError: no such browser, or an unknown layer. ValueError: a rate out of range.
        """
        if max_rate_hz is not None and not 0 < max_rate_hz <= self.max_rate_hz:
            raise ValueError(f"max_rate_hz must be in (0, {self.max_rate_hz:g}], got {max_rate_hz}")
        unknown = set(layers or ()) - set(LAYERS)
        if unknown:
            raise KeyError(f"unknown layers {sorted(unknown)}; layers: {', '.join(LAYERS)}")
        with self._wake:
            view = self._views.get(client_id)
            if view is None:
                raise KeyError(f"no browser with client id {client_id}")
            view.layers.update({k: bool(v) for k, v in (layers or {}).items()})
            if max_rate_hz is not None:
                view.max_rate_hz = float(max_rate_hz)
                view.next_due = min(view.next_due, time.monotonic() + 1.0 / view.max_rate_hz)
            if follow is not None:
                view.follow = bool(follow)
            view.dirty = True
            self._wake.notify_all()
        gui = view.gui  # keep its widgets in step (no-ops when the change came from them)
        for key, on in (layers or {}).items():
            gui[f"layer_{key}"].value = bool(on)
        if max_rate_hz is not None:
            gui["rate"].value = float(max_rate_hz)
        if follow is not None:
            gui["follow"].value = bool(follow)

    def _on_snapshot(self, snapshot: Any) -> None:
        """Subscriber (the session's worker thread): keep only the newest snapshot and wake the renderer."""
        with self._wake:
            if self._latest is None or snapshot.version >= self._latest.version:
                self._latest = snapshot
            self._wake.notify_all()

    def _mark_dirty(self, view: ClientView) -> None:
        with self._wake:
            view.dirty = True
            self._wake.notify_all()

    # ------------------------------------------------------------------------------------ scheduling

    def _run(self) -> None:
        while True:
            with self._wake:
                if self._stopped:
                    return
                draws, probes, wait_s = self._schedule(time.monotonic())
                if not draws and not probes:
                    self._wake.wait(wait_s)
                    continue
                snapshot = self._latest
            for view in probes:
                view.probe_sent_at = time.monotonic()
                view.probe_wanted.set()
            if not draws:
                continue
            try:
                if self.session.geomap is not self._geomap:
                    self._load_map(self.session.geomap)
                geometry = self._geometry_of(snapshot)
            except Exception:  # the view must survive a bad snapshot; the session reports its own errors
                _log.exception("map scene: snapshot %s could not be drawn", getattr(snapshot, "version", None))
                geometry = None
            for view in draws:
                try:
                    if geometry is not None:
                        self._draw(view, geometry)
                except Exception:  # a browser that left mid-draw, or a bad snapshot
                    if not view.closed:
                        _log.exception("map scene: drawing version %s failed", geometry.version)
                finally:
                    view.probe_sent_at = time.monotonic()
                    view.probe_wanted.set()  # the probe thread clears `in_flight` on its answer

    def _schedule(self, now: float) -> tuple[list[ClientView], list[ClientView], float | None]:
        """(views to draw now, idle views to probe now, seconds until the next is due or None); under the lock.

        Views returned are marked in flight: nothing more is sent to them until their probe answers.
        """
        latest = None if self._latest is None else self._latest.version
        draws, probes, wait_s = [], [], None
        for view in self._views.values():
            if view.in_flight or view.closed:
                continue
            if view.dirty or view.drawn_version != latest:
                at, target = view.next_due, draws
            else:
                at, target = view.last_probe + _IDLE_PROBE_S, probes
            if at <= now:
                view.in_flight = True
                if target is draws:
                    view.dirty = False
                    view.next_due = now + view.link.period_s(view.max_rate_hz)
                target.append(view)
            else:
                wait_s = at - now if wait_s is None else min(wait_s, at - now)
        return draws, probes, wait_s

    def _probe_loop(self, view: ClientView) -> None:
        """One browser's probe thread: answer each update's probe, feed its `LinkMonitor`."""
        client = view.client
        while True:
            view.probe_wanted.wait()
            view.probe_wanted.clear()
            if self._stopped or view.closed or client.client_id not in self.server.get_clients():
                return
            timed_out = False
            try:
                client.local_storage.get_item(LINK_PROBE_KEY, timeout=self.probe_timeout_s)
            except TimeoutError:
                timed_out = True
            except RuntimeError:  # left (or its browser refuses localStorage: it still answered)
                if client.client_id not in self.server.get_clients():
                    return
            now = time.monotonic()
            with self._wake:
                if view.link.record(now - view.probe_sent_at, timed_out=timed_out):
                    view.dirty = True  # show the new link state
                view.last_probe = now
                view.in_flight = False
                self._wake.notify_all()

    # ------------------------------------------------------------------------------------ browsers

    def _on_client_connect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            if client.client_id in self._views or self._stopped:
                return
        degraded, recovered = self._link_thresholds
        view = ClientView(client, LinkMonitor(degraded_rtt_s=degraded, recovered_rtt_s=recovered),
                          max_rate_hz=self.default_rate_hz)
        self._make_view_nodes(view)
        self._make_view_gui(view)
        client.camera.on_update(self._on_camera_update)
        thread = threading.Thread(target=self._probe_loop, args=(view,), name=f"map-probe-{client.client_id}",
                                  daemon=True)
        with self._wake:
            self._views[client.client_id] = view
            self._probe_threads = [t for t in self._probe_threads if t.is_alive()] + [thread]
            self._wake.notify_all()
        thread.start()
        self.orthophoto.add_client(client)  # after the view is listed: see `_load_map`

    def _on_client_disconnect(self, client: viser.ClientHandle) -> None:
        with self._wake:
            view = self._views.pop(client.client_id, None)
            if view is not None:
                view.closed = True
                view.probe_wanted.set()
        self.orthophoto.remove_client(client.client_id)

    def _make_view_nodes(self, view: ClientView) -> None:
        """The browser's own (client-scoped) nodes, hidden until the first update."""
        scene = view.client.scene
        empty_segments = np.zeros((1, 2, 3), dtype=np.float32)
        empty_points = np.zeros((1, 3), dtype=np.float32)

        def lines(name: str, color, thickness: float) -> viser.LineSegmentsHandle:
            return scene.add_line_segments(
                name, empty_segments, color, thickness=thickness, thickness_units="screen", visible=False
            )

        nodes = view.nodes
        nodes["crop"] = lines("/overlay/crop", COLORS["crop"], 1.5)
        for key in ("dead_reckoning", "ground_truth", "estimate"):
            nodes[f"track_{key}"] = scene.add_frame(f"/overlay/tracks/{key}", show_axes=False, visible=False)
        nodes["gps"] = scene.add_frame("/overlay/tracks/gps", show_axes=False, visible=False)
        nodes["particles"] = scene.add_point_cloud(
            "/overlay/particles", empty_points, (255, 255, 255), point_size=0.4, point_shape="circle",
            precision="float32", point_shading="flat", visible=False,
        )
        nodes["headings"] = lines("/overlay/particle_headings", (255, 255, 255), 1.2)
        nodes["gt"] = lines("/overlay/gt_pose", COLORS["ground_truth"], 3.0)
        nodes["ellipse"] = lines("/overlay/estimate_2sigma", _ESTIMATE_ARROW_COLOR, 2.0)
        nodes["estimate"] = lines("/overlay/estimate_pose", _ESTIMATE_ARROW_COLOR, 3.5)

    def _make_view_gui(self, view: ClientView) -> None:
        """The browser's own widgets in the View folder: link readout, rate, follow, layers."""
        gui = view.client.gui
        cid = view.client.client_id
        with self._view_folder:
            view.gui["status"] = gui.add_html(_status_html(view, None, None))
            rate = gui.add_slider("Map updates /s", min=0.5, max=self.max_rate_hz, step=0.5,
                                  initial_value=self.default_rate_hz,
                                  hint="The most map updates a second this browser gets (fewer on a slow link).")
            rate.on_update(lambda _: self._from_widget(cid, max_rate_hz=float(rate.value)))
            view.gui["rate"] = rate
            follow = gui.add_checkbox("Follow robot", False, hint="Keep the estimate in the centre of the view.")
            follow.on_update(lambda _: self._from_widget(cid, follow=bool(follow.value)))
            view.gui["follow"] = follow
            with gui.add_folder("Layers", expand_by_default=False):
                for key, label in LAYERS.items():
                    box = gui.add_checkbox(label, True, hint="Hidden layers are not sent to this browser.")
                    box.on_update(lambda _, key=key, box=box: self._from_widget(cid, layers={key: bool(box.value)}))
                    view.gui[f"layer_{key}"] = box

    def _from_widget(self, client_id: int, **change: Any) -> None:
        with contextlib.suppress(KeyError):  # the browser left meanwhile
            self.set_view(client_id, **change)

    # ------------------------------------------------------------------------------------ static layers

    def _make_tool_nodes(self) -> None:
        """The shared nodes of the pose tool and the click mark (seen by every browser)."""
        scene = self.server.scene
        empty = np.zeros((1, 2, 3), dtype=np.float32)

        def lines(name: str, color, thickness: float) -> viser.LineSegmentsHandle:
            return scene.add_line_segments(name, empty, color, thickness=thickness, thickness_units="screen",
                                           visible=False)

        self._preview = lines("/tool/preview", COLORS["tool"], 3.0)
        self._preview_ring = lines("/tool/preview_spread", COLORS["tool"], 1.5)
        self._click_mark = lines("/tool/click", COLORS["click"], 2.0)

    def _load_map(self, geomap: Any) -> None:
        """Show a map: its orthophoto layer (replacing the previous map's) and the initial camera."""
        self._geomap = geomap
        self._geometry_cache = None
        layer = OrthophotoLayer(self.server, geomap, on_click=self._on_map_click, tile_px=self.tile_px,
                                base_px=self.base_px, probe_timeout_s=self.probe_timeout_s)
        previous, self.orthophoto = self.orthophoto, layer
        if previous is not None:
            previous.close()
        # A browser connecting meanwhile is added by `_on_client_connect` (it lists its view first, then
        # reads `orthophoto`) or here; adding one twice is harmless.
        for view in self.views.values():
            layer.add_client(view.client)
            if math.isfinite(view.m_per_px):  # its camera has reported: load its view now
                layer.camera_changed(view.client.client_id)
        if self.pose_tool_armed:
            layer.set_drag(self._on_pose_drag)
        elif self.box_tool_armed:
            layer.set_drag(self._on_box_drag)
        west, south, east, north = geomap.bounds_utm
        extent = max(east - west, north - south)
        initial = self.server.initial_camera
        position, look_at = top_down_camera(np.zeros(2), self._fit_height(geomap, 16 / 9, initial.fov))
        initial.up = (0.0, 0.0, 1.0)
        initial.look_at = look_at
        initial.position = position
        initial.near = _NEAR_FRACTION * float(position[2])
        initial.far = extent * 20.0

    @staticmethod
    def _fit_height(geomap: Any, aspect: float, fov_rad: float) -> float:
        """Camera height at which a top-down view shows the whole map (5 % margin)."""
        west, south, east, north = geomap.bounds_utm
        tan_half = math.tan(fov_rad / 2.0)
        return 1.05 * max((north - south) / 2.0 / tan_half, (east - west) / 2.0 / (tan_half * max(aspect, 1e-3)))

    # ------------------------------------------------------------------------------------ shared GUI

    def _make_gui(self) -> None:
        gui = self.server.gui
        panel = gui.main_panel
        panel.float(x=12, y=12, width=270)
        with gui.add_folder("Map", expand_by_default=True):
            self._pose_button = gui.add_button("2D Pose Estimate", icon=viser.Icon.NAVIGATION, hint=_POSE_TOOL_HINT)
            self._pose_button.on_click(lambda _: self.arm_pose_tool(not self.pose_tool_armed))
            self._box_button = gui.add_button(_BOX_LABEL, icon=viser.Icon.SQUARE, hint=_BOX_TOOL_HINT)
            self._box_button.on_click(lambda _: self.arm_box_tool(not self.box_tool_armed))
            fit = gui.add_button("Fit map", icon=viser.Icon.ARROWS_MAXIMIZE, hint="Top-down view of the whole map.")
            fit.on_click(lambda event: self.fit_map(event.client))
            self._click_text = gui.add_markdown("**Last click** — click on the map")
        self._view_folder = gui.add_folder("View", expand_by_default=True)  # filled per browser
        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_html(_legend_html())

    def arm_pose_tool(self, armed: bool = True) -> None:
        """Arm (or disarm) the "2D Pose Estimate" tool: the next drag on the map sets the pose."""
        if armed:
            self.arm_box_tool(False)
        with self._lock:
            if armed == self.pose_tool_armed:
                return
            self.pose_tool_armed = armed
            self._drag_start = None
        self.orthophoto.set_drag(self._on_pose_drag if armed else None)
        self._pose_button.label = "Drag on the map…" if armed else "2D Pose Estimate"
        self._pose_button.hint = "Click again to cancel." if armed else _POSE_TOOL_HINT
        self._pose_button.color = "yellow" if armed else None
        if not armed:
            self._preview.visible = False
            self._preview_ring.visible = False

    def arm_box_tool(self, armed: bool = True, *, keep_preview: bool = False) -> None:
        """Arm (or disarm) the "Search box" tool: the next drag on the map is a global search's box
        (keep_preview: disarming leaves the drawn box shown, while its search runs)."""
        if armed:
            self.arm_pose_tool(False)
        with self._lock:
            if armed == self.box_tool_armed:
                return
            self.box_tool_armed = armed
            self._drag_start = None
        self.orthophoto.set_drag(self._on_box_drag if armed else None)
        self._box_button.label = _BOX_ARMED_LABEL if armed else _BOX_LABEL
        self._box_button.hint = "Click again to cancel." if armed else _BOX_TOOL_HINT
        self._box_button.color = "yellow" if armed else None
        if not armed and not keep_preview:
            self._preview.visible = False

    def fit_map(self, client: viser.ClientHandle | None = None) -> None:
        """Top-down, north-up view of the whole map, for one browser or (None) all of them."""
        for c in [client] if client is not None else self._ready_clients():
            camera = c.camera
            position, look_at = top_down_camera(np.zeros(2), self._fit_height(self._geomap, camera.aspect, camera.fov))
            self._point_camera(c, position, look_at)

    def _point_camera(self, client: viser.ClientHandle, position: np.ndarray, look_at: np.ndarray) -> None:
        """Move a browser's camera, and its tiles with it (a browser reports the move too, a raw client not)."""
        _set_camera(client.camera, position, look_at)
        self.orthophoto.camera_changed(client.client_id)

    def _ready_clients(self) -> list[viser.ClientHandle]:
        """The browsers whose camera state has arrived (a new one reports it shortly after connecting)."""
        return [v.client for v in self.views.values() if math.isfinite(v.m_per_px)]

    # ------------------------------------------------------------------------------------ pointer

    def _on_map_click(self, event: Any) -> None:
        ground = ray_to_ground(np.asarray(event.ray_origin), np.add(event.ray_origin, event.ray_direction))
        if ground is None:
            return
        geomap = self._geomap
        lat, lon = geomap.local_to_latlon(ground)
        info = ClickInfo(ground, geomap.local_to_utm(ground), float(lat), float(lon), geomap.zone)
        self.last_click = info
        self._click_text.content = info.markdown()
        view = self.view(event.client.client_id) if event.client is not None else None
        m_px = view.m_per_px if view is not None and math.isfinite(view.m_per_px) else _DEFAULT_M_PER_PX
        r = 6.0 * m_px
        cross = np.array(
            [[[ground[0] - r, ground[1], _Z_TOOL], [ground[0] + r, ground[1], _Z_TOOL]],
             [[ground[0], ground[1] - r, _Z_TOOL], [ground[0], ground[1] + r, _Z_TOOL]]],
            dtype=np.float32,
        )
        self._click_mark.points = cross
        self._click_mark.visible = True

    def _drag_on_ground(self, event: Any) -> tuple[np.ndarray, np.ndarray] | None:
        """A drag event's (start, end) on the ground, map-local; None when either misses it. The start
        is the gesture's first point, kept from its "start" phase."""
        camera_position = np.asarray(event.client.camera.position, dtype=np.float64)
        if event.phase == "start":
            self._drag_start = ray_to_ground(camera_position, np.asarray(event.start_position, dtype=np.float64))
        start = self._drag_start
        if start is None:
            return None
        end = ray_to_ground(camera_position, np.asarray(event.end_position, dtype=np.float64))
        return None if end is None else (start, end)

    async def _on_pose_drag(self, event: Any) -> None:
        # async (run on viser's event loop, in order, never interleaved): the phases of one gesture
        # arrive start → update… → end, and this holds no awaits.
        ground = self._drag_on_ground(event)
        if ground is None:
            return
        start, end = ground
        vector = end - start
        if event.phase != "end":
            self._show_preview(start, vector)
            return
        self._drag_start = None
        self.arm_pose_tool(False)
        if float(np.hypot(*vector)) < 1e-6:
            return
        yaw = math.atan2(float(vector[1]), float(vector[0]))
        self.submit_initialise(start, yaw, client=event.client)

    def submit_initialise(self, xy_local: np.ndarray, yaw_rad: float, *, client: viser.ClientHandle | None = None):
        """Send `Initialise` at a map-local position and heading with the live parameters' spread.

        Returns:
            The session's future (errors are also shown to `client` as a notification).
        """
        params = self.session.snapshot().params
        xy_utm = self._geomap.local_to_utm(np.asarray(xy_local, dtype=np.float64))
        command = Initialise(
            pose_utm=(float(xy_utm[0]), float(xy_utm[1]), float(yaw_rad)),
            sigma_xy_m=float(params.init_sigma_xy_m),
            sigma_yaw_rad=float(params.init_sigma_yaw_rad),
        )
        future = self.session.submit(command)

        def done(f) -> None:
            self._preview.visible = False
            self._preview_ring.visible = False
            error = f.exception()
            if error is not None and client is not None:
                client.add_notification("Initialisation failed", str(error), color="red", auto_close_seconds=10.0)

        future.add_done_callback(done)
        return future

    async def _on_box_drag(self, event: Any) -> None:
        # As `_on_pose_drag`: start → update… → end on viser's event loop; the two corners of the box.
        ground = self._drag_on_ground(event)
        if ground is None:
            return
        start, end = ground
        if event.phase != "end":
            self._show_box_preview(start, end)
            return
        self._drag_start = None
        self.arm_box_tool(False, keep_preview=True)
        self.submit_box_search(start, end, client=event.client)

    def submit_box_search(self, corner_a_local: np.ndarray, corner_b_local: np.ndarray, *,
                          client: viser.ClientHandle | None = None):
        """Send `GlobalLocalise` on the box of two opposite map-local corners (`SearchRegion.box`, UTM).

        Returns:
            The session's future, or None for a box of zero area (errors are also shown to `client`
            as a notification).
        """
        a = self._geomap.local_to_utm(np.asarray(corner_a_local, dtype=np.float64))
        b = self._geomap.local_to_utm(np.asarray(corner_b_local, dtype=np.float64))

        def failed(error: BaseException) -> None:
            self._preview.visible = False
            if client is not None:
                client.add_notification("Global localisation failed", str(error), color="red",
                                        auto_close_seconds=10.0)

        try:
            region = SearchRegion.box((float(a[0]), float(a[1])), (float(b[0]), float(b[1])))
        except ValueError as exc:
            failed(exc)
            return None
        future = self.session.submit(GlobalLocalise(region))

        def done(f) -> None:
            if f.exception() is not None:
                failed(f.exception())
            else:
                self._preview.visible = False

        future.add_done_callback(done)
        return future

    def _show_box_preview(self, a: np.ndarray, b: np.ndarray) -> None:
        corners = np.array([[a[0], a[1]], [b[0], a[1]], [b[0], b[1]], [a[0], b[1]]], dtype=np.float64)
        self._preview.points = _square_segments(corners, _Z_TOOL)
        self._preview.visible = True

    def _show_preview(self, start: np.ndarray, vector: np.ndarray) -> None:
        length = float(np.hypot(*vector))
        yaw = math.atan2(float(vector[1]), float(vector[0])) if length > 0 else 0.0
        self._preview.points = _arrow_segments(start, yaw, max(length, 1e-3), _Z_TOOL)
        self._preview.visible = True
        sigma = float(self.session.snapshot().params.init_sigma_xy_m)
        if sigma > 0:
            self._preview_ring.points = _ring_segments(start, np.eye(2) * sigma**2, 2.0, _Z_TOOL)
            self._preview_ring.visible = True

    # ------------------------------------------------------------------------------------ camera

    def _on_camera_update(self, camera: viser.CameraHandle) -> None:
        view = self.view(camera.client.client_id)
        if view is None or not camera.image_height:
            return
        if not math.isfinite(view.m_per_px):  # the first report of a new browser: show it the whole map
            view.m_per_px = 1.0
            self.fit_map(camera.client)
            return
        self.orthophoto.camera_changed(view.client.client_id)
        distance = float(np.linalg.norm(np.asarray(camera.look_at) - np.asarray(camera.position)))
        near = _NEAR_FRACTION * distance
        if not 0.5 < camera.near / near < 2.0:
            camera.near = near
        view.m_per_px = meters_per_pixel(distance, camera.fov, camera.image_height)
        self._update_scale_bar(camera, view)
        drawn = view.drawn_m_per_px
        if not math.isfinite(drawn) or abs(math.log(view.m_per_px / drawn)) > math.log(1.3):
            self._mark_dirty(view)  # marker sizes follow the zoom

    def _update_scale_bar(self, camera: viser.CameraHandle, view: ClientView) -> None:
        """A bar of a round length at the bottom-left of this browser's view (its own scene nodes)."""
        position, wxyz, fov, aspect = np.asarray(camera.position), np.asarray(camera.wxyz), camera.fov, camera.aspect
        left = screen_to_ground(position, wxyz, fov, aspect, np.array([0.04, 0.95]))
        right = screen_to_ground(position, wxyz, fov, aspect, np.array([0.96, 0.95]))
        if left is None or right is None:
            return
        across = right - left
        width_m = float(np.hypot(*across))
        length = nice_length_m(0.22 * width_m)
        key = (round(float(left[0]), 2), round(float(left[1]), 2), round(length, 3), round(float(across[0]), 2))
        if key == view.bar_key:
            return
        view.bar_key = key
        direction = across / max(width_m, 1e-9)
        normal = np.array([-direction[1], direction[0]]) * 0.012 * width_m
        end = left + direction * length
        z = _Z_SCALE_BAR
        bar = np.array(
            [[[*left, z], [*end, z]], [[*left, z], [*(left + normal), z]], [[*end, z], [*(end + normal), z]]],
            dtype=np.float32,
        )
        client = camera.client
        with client.atomic():
            client.scene.add_line_segments("/scale_bar/bar", bar, (245, 245, 245), thickness=3.0, thickness_units="screen")
            label = f"{length:g} m" if length < 1000 else f"{length / 1000:g} km"
            mid = left + direction * length / 2 + normal * 1.6
            client.scene.add_label("/scale_bar/label", label, position=(*mid, z), anchor="bottom-center", font_screen_scale=0.9)

    # ------------------------------------------------------------------------------------ drawing

    def _geometry_of(self, snapshot: Any) -> _Geometry:
        cached = self._geometry_cache
        version = None if snapshot is None else snapshot.version
        if cached is None or cached.version != version:
            cached = _geometry(snapshot, np.asarray(self._geomap.origin_utm, dtype=np.float64), self.top_particles)
            self._geometry_cache = cached
        return cached

    def _draw(self, view: ClientView, g: _Geometry) -> None:
        """Send one browser the snapshot's geometry, as one atomic update (the render thread)."""
        with self._lock:
            layers = dict(view.layers)
            follow = view.follow
        m_px = view.m_per_px if math.isfinite(view.m_per_px) else _DEFAULT_M_PER_PX
        client = view.client
        with client.atomic():
            self._draw_particles(view, g, layers, m_px)
            self._draw_poses(view, g, layers, m_px)
            self._draw_tracks(view, g, layers, m_px)
            self._draw_crop(view, g, layers)
            if follow and g.estimate is not None and math.isfinite(view.m_per_px):
                camera = client.camera
                target = np.array([g.estimate[0], g.estimate[1], 0.0])
                offset = np.asarray(camera.position) - np.asarray(camera.look_at)
                self._point_camera(client, target + offset, target)
            view.draw_times.append(time.monotonic())
            view.gui["status"].content = _status_html(view, g.version, g.frame_index)
            self._report_to_page(view)
        view.drawn_version = g.version
        view.drawn_m_per_px = m_px
        view.draws += 1

    def _draw_particles(self, view: ClientView, g: _Geometry, on: dict[str, bool], m_px: float) -> None:
        cloud, ticks = view.nodes["particles"], view.nodes["headings"]
        shown = on["particles"] and g.particles is not None
        if shown:
            cloud.points = g.particles
            cloud.colors = g.colors
            cloud.point_size = max(0.25, 4.0 * m_px)
        cloud.visible = shown
        shown = shown and on["headings"]
        if shown:
            length = max(1.0, 14.0 * m_px)
            ends = g.top_xy + length * np.stack([np.cos(g.top_yaw), np.sin(g.top_yaw)], axis=1)
            segments = np.zeros((len(g.top_xy), 2, 3), dtype=np.float32)
            segments[:, 0, :2], segments[:, 1, :2], segments[:, :, 2] = g.top_xy, ends, _Z_PARTICLES
            ticks.points = segments
            ticks.colors = np.repeat(g.top_colors[:, None, :], 2, axis=1)
        ticks.visible = shown

    def _draw_poses(self, view: ClientView, g: _Geometry, on: dict[str, bool], m_px: float) -> None:
        """The estimate (arrow, 2σ ellipse) and the ground truth of the frame shown (also before initialisation)."""
        estimate, ellipse, gt = view.nodes["estimate"], view.nodes["ellipse"], view.nodes["gt"]
        shown = on["estimate"] and g.estimate is not None
        if shown:
            estimate.points = _arrow_segments(g.estimate[:2], float(g.estimate[2]), max(3.0, 36.0 * m_px), _Z_POSES)
        estimate.visible = shown
        shown = shown and g.cov_xy is not None
        if shown:
            ellipse.points = _ring_segments(g.estimate[:2], g.cov_xy, 2.0, _Z_POSES)
        ellipse.visible = shown
        shown = on["ground_truth"] and g.gt is not None
        if shown:
            size = max(2.0, 22.0 * m_px)
            ring = _ring_segments(g.gt[:2], np.eye(2) * (0.3 * size) ** 2, 1.0, _Z_GT, n=24)
            gt.points = np.concatenate([ring, _arrow_segments(g.gt[:2], float(g.gt[2]), size, _Z_GT)])
        gt.visible = shown

    def _draw_tracks(self, view: ClientView, g: _Geometry, on: dict[str, bool], m_px: float) -> None:
        """The tracks in chunks: only chunks whose points changed go out (viser skips equal arrays)."""
        scene = view.client.scene
        k = self.track_chunk_frames
        for key, layer in _TRACK_LAYER.items():
            group, chunks, xy = view.nodes[f"track_{key}"], view.chunks[key], g.tracks[key]
            shown = on[layer] and xy is not None
            group.visible = shown
            if not shown:
                continue  # not sent while hidden: the next update with the layer on catches up
            slices = chunk_slices(len(xy), k, overlap=1)
            for i, part in enumerate(slices):
                segments = _polyline_segments(xy[part], _Z_TRACKS)
                if i == len(chunks):
                    placeholder = segments if len(segments) else np.zeros((1, 2, 3), np.float32)
                    chunks.append(scene.add_line_segments(
                        f"/overlay/tracks/{key}/c{i:05d}", placeholder, COLORS[key], thickness=2.0,
                        thickness_units="screen", visible=bool(len(segments))))
                    continue
                if len(segments):
                    chunks[i].points = segments
                chunks[i].visible = bool(len(segments))
            for handle in chunks[len(slices):]:
                handle.remove()
            del chunks[len(slices):]
        group, chunks, gps = view.nodes["gps"], view.chunks["gps"], g.gps
        shown = on["gps"] and gps is not None
        group.visible = shown
        if not shown:
            return
        size = max(0.25, 2.5 * m_px)
        slices = chunk_slices(len(gps), k, overlap=0)
        for i, part in enumerate(slices):
            fixes = gps[part][np.isfinite(gps[part]).all(axis=1)]
            points = np.concatenate([fixes, np.full((len(fixes), 1), _Z_GPS)], axis=1).astype(np.float32)
            if i == len(chunks):
                chunks.append(scene.add_point_cloud(
                    f"/overlay/tracks/gps/c{i:05d}", points if len(points) else np.zeros((1, 3), np.float32),
                    COLORS["gps"], point_size=size, point_shape="circle", precision="float32", point_shading="flat",
                    visible=bool(len(points))))
                continue
            if len(points):
                chunks[i].points = points
                chunks[i].colors = np.asarray(COLORS["gps"], dtype=np.uint8)
                chunks[i].point_size = size
            chunks[i].visible = bool(len(points))
        for handle in chunks[len(slices):]:
            handle.remove()
        del chunks[len(slices):]

    def _draw_crop(self, view: ClientView, g: _Geometry, on: dict[str, bool]) -> None:
        crop = view.nodes["crop"]
        shown = on["crop"] and g.crop is not None
        if shown:
            crop.points = _square_segments(g.crop, _Z_CROP)
        crop.visible = shown

    def _report_to_page(self, view: ClientView) -> None:
        """Tell the operator page (the map's parent window) about this browser's link: on a change, and
        every few seconds (for its readout)."""
        link = view.link
        now = time.monotonic()
        last_time, last_degraded = view.page_report
        if link.degraded == last_degraded and now - last_time < _PAGE_REPORT_S:
            return
        view.page_report = (now, link.degraded)
        payload = {
            "source": "bevpf-map",
            "degraded": link.degraded,
            "rtt_ms": None if link.rtt_s is None else round(1000.0 * link.rtt_s, 1),
            "updates_per_s": round(view.updates_per_s, 2),
            "max_rate_hz": view.max_rate_hz,
        }
        # viser 1.1.1 has no public call to run JavaScript in one browser; its RunJavascriptMessage is
        # what viser itself sends for Plotly. The script only posts this JSON to the parent page.
        script = ("if (window.parent !== window) window.parent.postMessage("
                  f"{json.dumps(payload)}, window.location.origin);")
        view.client._websock_connection.queue_message(_viser_messages.RunJavascriptMessage(source=script))


def _status_html(view: ClientView, version: int | None, frame_index: int | None) -> str:
    """The link readout of a browser's View folder; its data attributes name the state it shows
    (`app.console.bandwidth.VERSION_MARKER`)."""
    link = view.link
    lag = "–" if link.rtt_s is None else (f"{1000 * link.rtt_s:.0f} ms" if link.rtt_s < 1 else f"{link.rtt_s:.1f} s")
    rate = f"{view.updates_per_s:.1f}/s of ≤ {view.max_rate_hz:g}/s"
    if link.degraded:
        badge = ('<span style="background:#451414;color:#fca5a5;border-radius:3px;padding:1px 6px;'
                 'font-weight:600">link degraded</span>')
    else:
        badge = '<span style="color:#22c55e">●</span> link ok'
    shown = ("" if version is None else version, "" if frame_index is None else frame_index)
    marker = f'data-bevpf-version="{shown[0]}" data-bevpf-frame="{shown[1]}"'
    return (f'<div {marker} style="font-size:12px;line-height:18px">{badge} · lag {lag}<br>'
            f'<span style="color:#8791a0">map updates {rate}</span></div>')


def _set_camera(camera: viser.CameraHandle, position: np.ndarray, look_at: np.ndarray) -> None:
    """Point a browser's camera: z up, from `position` at `look_at`."""
    camera.up_direction = (0.0, 0.0, 1.0)
    camera.position = tuple(float(v) for v in position)  # moves look_at along; set it next
    camera.look_at = tuple(float(v) for v in look_at)


def _legend_html() -> str:
    def swatch(color: tuple[int, int, int], label: str, shape: str = "line") -> str:
        r, g, b = color
        style = (
            f"display:inline-block;width:14px;height:3px;background:rgb({r},{g},{b});vertical-align:middle;margin-right:6px"
            if shape == "line"
            else f"display:inline-block;width:7px;height:7px;border-radius:50%;background:rgb({r},{g},{b});"
            "vertical-align:middle;margin:0 10px 0 4px"
        )
        return f'<div style="font-size:12px;line-height:18px"><span style="{style}"></span>{label}</div>'

    stops = ",".join("#%02x%02x%02x" % tuple(int(c) for c in weight_ramp(np.array(t))) for t in np.linspace(0, 1, 6))
    turbo = f"linear-gradient(90deg,{stops})"
    particles = (
        '<div style="font-size:12px;line-height:18px"><span style="display:inline-block;width:40px;height:7px;'
        f'background:{turbo};vertical-align:middle;margin-right:6px"></span>particles: weight 10⁻³…1 × max</div>'
    )
    return "".join(
        [
            swatch(_ESTIMATE_ARROW_COLOR, "estimate, heading, 2σ ellipse"),
            swatch(COLORS["estimate"], "estimate track"),
            swatch(COLORS["ground_truth"], "ground truth"),
            swatch(COLORS["dead_reckoning"], "dead reckoning (odometry)"),
            swatch(COLORS["gps"], "GPS fixes", shape="dot"),
            swatch(COLORS["crop"], "aerial crop scored on"),
            particles,
        ]
    )


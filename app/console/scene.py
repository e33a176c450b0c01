"""The console's map view in viser: orthophoto, particles, estimate, tracks, aerial crop; operator init.

`MapScene(server, session)` draws, in the map-local frame (UTM − `GeoMap.origin_utm`; x east, y north,
z up, metres):

- the orthophoto north-up on the ground (z = 0), as JPEG tiles of at most 4096 px (sent once);
- the particles as ONE point cloud coloured by weight (`panels.weight_colors`), updated in place, and
  heading ticks for the heaviest ones (one line-segments node);
- the estimate with its heading and its 2σ position-covariance ellipse; the ground-truth pose;
- the tracks of the estimate, the ground truth, dead reckoning (odometry from the init pose) and the
  GPS fixes, in distinct colours; the outline of the aerial crop the particles were scored on;
- per browser: a scale bar at the bottom-left of its view; a map panel (viser GUI) with the
  "2D Pose Estimate" tool, fit-map / follow-robot views, layer switches, a legend and the UTM and
  latitude / longitude of the last click.

Updates come from `session.subscribe` snapshots, applied by one render thread at most `max_rate_hz`
times a second; when several snapshots arrive in between only the newest is drawn.

Operator initialisation works as RViz's "2D Pose Estimate": arm the tool, press on the map where the
robot is (the position) and drag towards where it faces (the heading); a preview arrow with the 2σ
spread circle follows the pointer; on release the scene submits `Initialise` to the session with the
spread of the live filter parameters (`init_sigma_xy_m`, `init_sigma_yaw_rad`, which the page sets).
The gesture uses viser's scene-node drag on the orthophoto tiles: its start is the ray hit on the
tile (on the ground), its end the pointer on the camera-parallel plane through that hit, brought down
to the ground along the camera ray (`ray_to_ground`), so a tilted view places the pose correctly too.

Convention:
    Cameras as viser reports them: `wxyz` rotates OpenCV camera coordinates (x right, y down, z forward)
    into the world, `fov` is vertical (radians), screen positions are (u, v) in [0, 1] from the
    top-left corner. "Top-down" views look straight down with north up on the screen, the camera a hair
    south of the vertical through its target (a camera exactly above it has no defined "up").
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from app.console.panels import weight_colors, weight_ramp
from app.console.session import Initialise

__all__ = [
    "COLORS",
    "ClickInfo",
    "MapScene",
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
_ESTIMATE_ARROW_COLOR = (255, 255, 255)
_TOP_VIEW_SOUTH_OFFSET = 1e-4  # fraction of the height the camera sits south of its target
_MAX_TRACK_POINTS = 4000
_POSE_TOOL_HINT = "Then press on the map at the robot's position and drag towards its heading."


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
    if len(xy) > _MAX_TRACK_POINTS:  # long tracks: draw every k-th point (the last one always)
        keep = np.unique(np.r_[np.arange(0, len(xy), math.ceil(len(xy) / _MAX_TRACK_POINTS)), len(xy) - 1])
        xy = xy[keep]
    finite = np.isfinite(xy).all(axis=1)
    pair = finite[:-1] & finite[1:]
    a, b = xy[:-1][pair], xy[1:][pair]
    out = np.empty((len(a), 2, 3), dtype=np.float32)
    out[:, 0, :2], out[:, 1, :2] = a, b
    out[:, :, 2] = z
    return out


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


@dataclass
class _ClientView:
    """What the scene keeps per browser: its metres per pixel and its scale bar."""

    m_per_px: float = math.nan
    bar_key: tuple[float, float, float, float] | None = None


class MapScene:
    """The map view of one `ConsoleSession` in a viser server (see the module docstring).

    Args:
        server: the console's viser server.
        session: the `ConsoleSession`: `geomap`, `snapshot()`, `subscribe(callback)`, `submit(command)`.
        max_rate_hz: most scene updates per second.
        tile_px: side of the orthophoto tiles (≤ 4096, the texture limit of common GPUs).
        max_display_px: the orthophoto is downsampled for display when its longer side exceeds this.
        top_particles: particles that get a heading tick (the heaviest).

    Attributes:
        last_click: the last click on the map (`ClickInfo`), or None.
        pose_tool_armed: the "2D Pose Estimate" tool waits for a drag.
        layers: the map panel's layer switches (viser checkboxes) by name: particles, headings,
            estimate, ground_truth, dead_reckoning, gps, estimate_track, crop.
        applied_version: the version of the snapshot drawn last (None before the first).
        draws: how many times the scene was drawn (at most `max_rate_hz` per second).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        session: Any,
        *,
        max_rate_hz: float = 10.0,
        tile_px: int = 2048,
        max_display_px: int = 8192,
        top_particles: int = 20,
    ) -> None:
        if not 0 < tile_px <= 4096:
            raise ValueError(f"tile_px must be in (0, 4096], got {tile_px}")
        if not max_rate_hz > 0:
            raise ValueError(f"max_rate_hz must be positive, got {max_rate_hz}")
        self.server = server
        self.session = session
        self.period_s = 1.0 / float(max_rate_hz)
        self.tile_px = int(tile_px)
        self.max_display_px = int(max_display_px)
        self.top_particles = int(top_particles)
        self.last_click: ClickInfo | None = None
        self.pose_tool_armed = False
        self.applied_version: int | None = None
        self.draws = 0

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: Any = None
        self._redraw = False
        self._stopped = False
        self._views: dict[int, _ClientView] = {}
        self._m_per_px = 0.5
        self._drawn_m_per_px = math.nan
        self._drag_start: np.ndarray | None = None
        self._geomap: Any = None
        self._tiles: list[viser.ImageHandle] = []

        server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False, brand_color=(56, 189, 248))
        server.scene.set_up_direction("+z")
        server.scene.world_axes.visible = False
        self._make_nodes()
        self._make_gui()
        self._load_map(session.geomap)
        server.on_client_connect(self._on_client_connect)
        server.on_client_disconnect(lambda client: self._views.pop(client.client_id, None))
        for client in server.get_clients().values():
            self._on_client_connect(client)

        self._unsubscribe = session.subscribe(self._on_snapshot)
        self._on_snapshot(session.snapshot())  # after subscribing: no snapshot can slip between the two
        self._thread = threading.Thread(target=self._run, name="map-scene", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Stop following the session (unsubscribe, stop the render thread)."""
        self._unsubscribe()
        with self._wake:
            self._stopped = True
            self._wake.notify_all()
        self._thread.join(timeout=5.0)

    def _on_snapshot(self, snapshot: Any) -> None:
        """Subscriber (the session's worker thread): keep only the newest snapshot and wake the renderer."""
        with self._wake:
            if self._pending is None or snapshot.version >= self._pending.version:
                self._pending = snapshot
            self._wake.notify_all()

    def _request_redraw(self) -> None:
        with self._wake:
            self._redraw = True
            self._wake.notify_all()

    def _run(self) -> None:
        last = -math.inf
        current = None
        while True:
            with self._wake:
                while not self._stopped and self._pending is None and not self._redraw:
                    self._wake.wait()
                if self._stopped:
                    return
            delay = last + self.period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # throttle; snapshots arriving meanwhile replace the pending one
            with self._wake:
                if self._pending is not None:
                    current, self._pending = self._pending, None
                self._redraw = False
            last = time.monotonic()
            try:
                self._apply(current)
            except Exception:  # the view must survive a bad snapshot; the session reports its own errors
                _log.exception("map scene: drawing snapshot %s failed", getattr(current, "version", None))

    # ------------------------------------------------------------------------------------ static layers

    def _make_nodes(self) -> None:
        scene = self.server.scene
        empty_segments = np.zeros((1, 2, 3), dtype=np.float32)
        empty_points = np.zeros((1, 3), dtype=np.float32)

        def lines(name: str, color, thickness: float) -> viser.LineSegmentsHandle:
            return scene.add_line_segments(
                name, empty_segments, color, thickness=thickness, thickness_units="screen", visible=False
            )

        self._crop = lines("/overlay/crop", COLORS["crop"], 1.5)
        self._tracks = {
            key: lines(f"/overlay/tracks/{key}", COLORS[key], 2.0)
            for key in ("dead_reckoning", "ground_truth", "estimate")
        }
        self._gps = scene.add_point_cloud(
            "/overlay/tracks/gps", empty_points, COLORS["gps"], point_size=0.6, point_shape="circle",
            precision="float32", point_shading="flat", visible=False,
        )
        self._particles = scene.add_point_cloud(
            "/overlay/particles", empty_points, (255, 255, 255), point_size=0.4, point_shape="circle",
            precision="float32", point_shading="flat", visible=False,
        )
        self._headings = lines("/overlay/particle_headings", (255, 255, 255), 1.2)
        self._gt_pose = lines("/overlay/gt_pose", COLORS["ground_truth"], 3.0)
        self._ellipse = lines("/overlay/estimate_2sigma", _ESTIMATE_ARROW_COLOR, 2.0)
        self._estimate = lines("/overlay/estimate_pose", _ESTIMATE_ARROW_COLOR, 3.5)
        self._preview = lines("/tool/preview", COLORS["tool"], 3.0)
        self._preview_ring = lines("/tool/preview_spread", COLORS["tool"], 1.5)
        self._click_mark = lines("/tool/click", COLORS["click"], 2.0)

    def _load_map(self, geomap: Any) -> None:
        """(Re)send the orthophoto tiles (once per map)."""
        for tile in self._tiles:
            tile.remove()
        self._tiles = []
        self._geomap = geomap
        image = np.asarray(geomap.image)
        height, width = image.shape[:2]
        step = max(1, math.ceil(max(height, width) / self.max_display_px))  # display decimation
        res = geomap.res_m_per_px
        for r0 in range(0, height, self.tile_px * step):
            for c0 in range(0, width, self.tile_px * step):
                r1, c1 = min(r0 + self.tile_px * step, height), min(c0 + self.tile_px * step, width)
                tile = np.ascontiguousarray(image[r0:r1:step, c0:c1:step])
                center = geomap.pixel_to_local(np.array([(c0 + c1) / 2.0, (r0 + r1) / 2.0]))
                handle = self.server.scene.add_image(
                    f"/map/tile_{r0}_{c0}",
                    tile,
                    (c1 - c0) * res,
                    (r1 - r0) * res,
                    format="jpeg",
                    jpeg_quality=90,
                    cast_shadow=False,
                    receive_shadow=False,
                    wxyz=(0.0, 1.0, 0.0, 0.0),  # π about x: image rows run south, columns east
                    position=(float(center[0]), float(center[1]), 0.0),
                )
                handle.on_click(self._on_map_click)
                self._tiles.append(handle)
        if self.pose_tool_armed:
            for tile in self._tiles:
                tile.on_drag("left")(self._on_pose_drag)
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

    # ------------------------------------------------------------------------------------ GUI

    def _make_gui(self) -> None:
        gui = self.server.gui
        panel = gui.main_panel
        panel.float(x=12, y=12, width=270)
        with gui.add_folder("Map", expand_by_default=True):
            self._pose_button = gui.add_button("2D Pose Estimate", icon=viser.Icon.NAVIGATION, hint=_POSE_TOOL_HINT)
            self._pose_button.on_click(lambda _: self.arm_pose_tool(not self.pose_tool_armed))
            fit = gui.add_button("Fit map", icon=viser.Icon.ARROWS_MAXIMIZE, hint="Top-down view of the whole map.")
            fit.on_click(lambda event: self.fit_map(event.client))
            self._follow = gui.add_checkbox("Follow robot", False, hint="Keep the estimate in the centre of the view.")
            self._follow.on_update(lambda _: self._request_redraw())
            self._click_text = gui.add_markdown("**Last click** — click on the map")
        with gui.add_folder("Layers", expand_by_default=False):
            self.layers = {
                key: gui.add_checkbox(label, True)
                for key, label in (
                    ("particles", "Particles"),
                    ("headings", "Particle headings"),
                    ("estimate", "Estimate + 2σ"),
                    ("ground_truth", "Ground truth"),
                    ("dead_reckoning", "Dead reckoning"),
                    ("gps", "GPS fixes"),
                    ("estimate_track", "Estimate track"),
                    ("crop", "Aerial crop"),
                )
            }
            for checkbox in self.layers.values():
                checkbox.on_update(lambda _: self._request_redraw())
        with gui.add_folder("Legend", expand_by_default=True):
            gui.add_html(_legend_html())

    def arm_pose_tool(self, armed: bool = True) -> None:
        """Arm (or disarm) the "2D Pose Estimate" tool: the next drag on the map sets the pose."""
        with self._lock:
            if armed == self.pose_tool_armed:
                return
            self.pose_tool_armed = armed
            self._drag_start = None
        for tile in self._tiles:
            if armed:
                tile.on_drag("left")(self._on_pose_drag)
            else:
                tile.remove_drag_callback(self._on_pose_drag)
        self._pose_button.label = "Drag on the map…" if armed else "2D Pose Estimate"
        self._pose_button.hint = "Click again to cancel." if armed else _POSE_TOOL_HINT
        self._pose_button.color = "yellow" if armed else None
        if not armed:
            self._preview.visible = False
            self._preview_ring.visible = False

    def fit_map(self, client: viser.ClientHandle | None = None) -> None:
        """Top-down, north-up view of the whole map, for one browser or (None) all of them."""
        for c in [client] if client is not None else self._ready_clients():
            camera = c.camera
            position, look_at = top_down_camera(np.zeros(2), self._fit_height(self._geomap, camera.aspect, camera.fov))
            _set_camera(camera, position, look_at)

    def _ready_clients(self) -> list[viser.ClientHandle]:
        """The browsers whose camera state has arrived (a new one reports it shortly after connecting)."""
        return [
            c for c in self.server.get_clients().values()
            if math.isfinite(self._views.get(c.client_id, _ClientView()).m_per_px)
        ]

    @property
    def following(self) -> bool:
        """The views follow the estimate."""
        return bool(self._follow.value)

    @following.setter
    def following(self, value: bool) -> None:
        self._follow.value = bool(value)
        self._request_redraw()

    def _on_client_connect(self, client: viser.ClientHandle) -> None:
        self._views[client.client_id] = _ClientView()
        client.camera.on_update(self._on_camera_update)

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
        r = 6.0 * self._m_per_px
        cross = np.array(
            [[[ground[0] - r, ground[1], _Z_TOOL], [ground[0] + r, ground[1], _Z_TOOL]],
             [[ground[0], ground[1] - r, _Z_TOOL], [ground[0], ground[1] + r, _Z_TOOL]]],
            dtype=np.float32,
        )
        self._click_mark.points = cross
        self._click_mark.visible = True

    async def _on_pose_drag(self, event: Any) -> None:
        # async (run on viser's event loop, in order, never interleaved): the phases of one gesture
        # arrive start → update… → end, and this holds no awaits.
        camera_position = np.asarray(event.client.camera.position, dtype=np.float64)
        if event.phase == "start":
            self._drag_start = np.asarray(event.start_position, dtype=np.float64)[:2]
        start = self._drag_start
        if start is None:
            return
        end = ray_to_ground(camera_position, np.asarray(event.end_position, dtype=np.float64))
        if end is None:
            return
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
        view = self._views.get(camera.client.client_id)
        if view is None or not camera.image_height:
            return
        if not math.isfinite(view.m_per_px):  # the first report of a new browser: show it the whole map
            view.m_per_px = 1.0
            self.fit_map(camera.client)
            return
        distance = float(np.linalg.norm(np.asarray(camera.look_at) - np.asarray(camera.position)))
        near = _NEAR_FRACTION * distance
        if not 0.5 < camera.near / near < 2.0:
            camera.near = near
        view.m_per_px = meters_per_pixel(distance, camera.fov, camera.image_height)
        self._m_per_px = view.m_per_px
        self._update_scale_bar(camera, view)
        drawn = self._drawn_m_per_px
        if not math.isfinite(drawn) or abs(math.log(view.m_per_px / drawn)) > math.log(1.3):
            self._request_redraw()  # marker sizes follow the zoom

    def _update_scale_bar(self, camera: viser.CameraHandle, view: _ClientView) -> None:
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

    def _apply(self, snapshot: Any) -> None:
        """Draw one snapshot (the render thread), as one atomic update of the browsers' scenes."""
        if self.session.geomap is not self._geomap:
            self._load_map(self.session.geomap)
        origin = np.asarray(self._geomap.origin_utm, dtype=np.float64)
        m_px = self._m_per_px
        self._drawn_m_per_px = m_px
        on = {key: bool(box.value) for key, box in self.layers.items()}
        result = None if snapshot is None else snapshot.result
        with self.server.atomic():
            self._draw_particles(result, on, m_px)
            self._draw_poses(result, None if snapshot is None else snapshot.frame, origin, on, m_px)
            self._draw_tracks(None if snapshot is None else snapshot.history, origin, on, m_px)
            self._draw_crop(None if snapshot is None else snapshot.aerial, on)
        if result is not None and self.following:
            estimate = np.asarray(result.pose_utm[:2], dtype=np.float64) - origin
            for client in self._ready_clients():
                camera = client.camera
                offset = np.asarray(camera.position) - np.asarray(camera.look_at)
                _set_camera(camera, np.array([*estimate, 0.0]) + offset, np.array([*estimate, 0.0]))
        self.applied_version = None if snapshot is None else snapshot.version
        self.draws += 1

    def _draw_particles(self, result: Any, on: dict[str, bool], m_px: float) -> None:
        particles = None if result is None else result.particles
        if particles is None:
            self._particles.visible = self._headings.visible = False
            return
        poses = particles.poses.detach().cpu().double().numpy()  # (N, 3) map-local
        log_w = particles.log_weights.detach().cpu().double().numpy()
        points = np.concatenate([poses[:, :2], np.full((len(poses), 1), _Z_PARTICLES)], axis=1).astype(np.float32)
        self._particles.points = points
        self._particles.colors = weight_colors(log_w)
        self._particles.point_size = max(0.25, 4.0 * m_px)
        self._particles.visible = on["particles"]
        top = np.argsort(log_w)[-self.top_particles :]
        length = max(1.0, 14.0 * m_px)
        starts = poses[top, :2]
        ends = starts + length * np.stack([np.cos(poses[top, 2]), np.sin(poses[top, 2])], axis=1)
        segments = np.zeros((len(top), 2, 3), dtype=np.float32)
        segments[:, 0, :2], segments[:, 1, :2], segments[:, :, 2] = starts, ends, _Z_PARTICLES
        colors = np.repeat(weight_colors(log_w)[top][:, None, :], 2, axis=1)
        self._headings.points = segments
        self._headings.colors = colors
        self._headings.visible = on["headings"] and on["particles"]

    def _draw_poses(self, result: Any, frame: Any, origin: np.ndarray, on: dict[str, bool], m_px: float) -> None:
        """The estimate (arrow, 2σ ellipse) and the ground truth of the frame shown (also before initialisation)."""
        if result is None:
            self._estimate.visible = self._ellipse.visible = False
        else:
            estimate = np.asarray(result.pose_utm, dtype=np.float64)
            xy = estimate[:2] - origin
            self._estimate.points = _arrow_segments(xy, float(estimate[2]), max(3.0, 36.0 * m_px), _Z_POSES)
            self._estimate.visible = on["estimate"]
            cov = np.asarray(result.covariance, dtype=np.float64)[:2, :2]
            if np.isfinite(cov).all():
                self._ellipse.points = _ring_segments(xy, cov, 2.0, _Z_POSES)
                self._ellipse.visible = on["estimate"]
            else:
                self._ellipse.visible = False
        gt_utm = result.gt_pose_utm if result is not None else getattr(frame, "gt_pose_utm", None)
        if gt_utm is None:
            self._gt_pose.visible = False
            return
        gt = np.asarray(gt_utm, dtype=np.float64)
        gt_xy = gt[:2] - origin
        size = max(2.0, 22.0 * m_px)
        ring = _ring_segments(gt_xy, np.eye(2) * (0.3 * size) ** 2, 1.0, _Z_GT, n=24)
        self._gt_pose.points = np.concatenate([ring, _arrow_segments(gt_xy, float(gt[2]), size, _Z_GT)])
        self._gt_pose.visible = on["ground_truth"]

    def _draw_tracks(self, history: Any, origin: np.ndarray, on: dict[str, bool], m_px: float) -> None:
        tracks = {"estimate": None, "ground_truth": None, "dead_reckoning": None}
        gps = None
        if history is not None and len(history.t):
            tracks = {
                "estimate": np.asarray(history.est_utm)[:, :2] - origin,
                "ground_truth": np.asarray(history.gt_utm)[:, :2] - origin,
                "dead_reckoning": np.asarray(history.odom_utm)[:, :2] - origin,
            }
            gps = np.asarray(history.gps_utm)[:, :2] - origin
        layer = {"estimate": "estimate_track", "ground_truth": "ground_truth", "dead_reckoning": "dead_reckoning"}
        for key, xy in tracks.items():
            handle = self._tracks[key]
            segments = None if xy is None else _polyline_segments(xy, _Z_TRACKS)
            if segments is None or len(segments) == 0:
                handle.visible = False
                continue
            handle.points = segments
            handle.visible = on[layer[key]]
        if gps is None or not np.isfinite(gps).all(axis=1).any():
            self._gps.visible = False
            return
        fixes = gps[np.isfinite(gps).all(axis=1)]
        points = np.concatenate([fixes, np.full((len(fixes), 1), _Z_GPS)], axis=1).astype(np.float32)
        self._gps.points = points
        self._gps.colors = np.asarray(COLORS["gps"], dtype=np.uint8)
        self._gps.point_size = max(0.25, 2.5 * m_px)
        self._gps.visible = on["gps"]

    def _draw_crop(self, aerial: Any, on: dict[str, bool]) -> None:
        if aerial is None:
            self._crop.visible = False
            return
        crop = aerial.crop
        s = float(crop.size_px)
        corners = crop.crop_to_local(np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]]))
        self._crop.points = _square_segments(corners, _Z_CROP)
        self._crop.visible = on["crop"]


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


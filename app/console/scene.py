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

The pointer tools ("2D Pose Estimate", "Search box", the click readout) are `app.console.scene_tools`;
the overlay layers `app.console.scene_layers`; a browser's view, camera and View folder
`app.console.scene_views`; the camera and ground geometry `app.console.scene_geometry`.

Browsers connect on viser's thread pool, several at once: each gets its own view (nodes, widgets,
probe thread), built under `_connect_lock` (viser's GUI containers take one `with` block at a time,
and every browser's View folder widgets go into the one shared "View" folder). What a browser sends
(its camera, pointer events, widget values) is client data: anything the scene cannot use is a client
fault, counted and logged within bounds (`MapScene.faults`, `app.console.client_faults`), never an
exception.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import threading
import time
import weakref
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
from viser import (
    _messages as _viser_messages,  # RunJavascriptMessage (see `_report_to_page`)
)

from app.console.bandwidth import LINK_PROBE_KEY, LinkMonitor
from app.console.client_faults import ClientFaults
from app.console.map_tiles import OrthophotoLayer
from app.console.scene_geometry import (
    chunk_slices,
    ground_to_screen,
    meters_per_pixel,
    nice_length_m,
    ray_to_ground,
    screen_to_ground,
    top_down_camera,
)
from app.console.scene_layers import (
    COLORS,
    LAYERS,
    OverlayGeometry,
    OverlayNodes,
    legend_html,
    snapshot_geometry,
)
from app.console.scene_tools import ClickInfo, MapTools
from app.console.scene_views import (
    NEAR_FRACTION,
    CameraFault,
    CameraReading,
    ClientView,
    add_view_widgets,
    fit_height,
    read_camera,
    schedule,
    set_camera,
    status_html,
    update_scale_bar,
)
from bevpf_core.geo.geomap import GeoMap

if TYPE_CHECKING:
    from app.console.session import ConsoleSession, SessionSnapshot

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
    "scene_of",
    "screen_to_ground",
    "top_down_camera",
]

_log = logging.getLogger(__name__)

_DEFAULT_M_PER_PX = 0.5  # marker sizes for a browser whose camera has not reported yet
_PAGE_REPORT_S = 2.0  # the operator page hears about the link at most this often (and on a change)

# The scene of each session, for the API (`scene_of`): the page arms the box tool through it.
_SCENES: weakref.WeakKeyDictionary[ConsoleSession, MapScene] = weakref.WeakKeyDictionary()


def scene_of(session: ConsoleSession) -> MapScene | None:
    """The open `MapScene` of a session, or None."""
    return _SCENES.get(session)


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
        faults: where client faults go (None: a `ClientFaults` on this module's logger).

    Raises:
        ValueError: a rate, chunk size, timeout or threshold out of range.

    Attributes:
        orthophoto: the `OrthophotoLayer` of the session's map.
        tools: the pointer tools (`MapTools`).
        faults: the bounded log of client faults (`ClientFaults`).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        session: ConsoleSession,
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
        faults: ClientFaults | None = None,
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
        self.faults = faults if faults is not None else ClientFaults(_log)
        self._link_thresholds = (float(degraded_rtt_s), float(recovered_rtt_s))

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._connect_lock = threading.Lock()  # one connecting browser at a time fills the shared View folder
        self._latest: SessionSnapshot | None = None
        self._stopped = False
        self._views: dict[int, ClientView] = {}
        self._probe_threads: list[threading.Thread] = []
        self._geometry_cache: OverlayGeometry | None = None
        self._geomap: GeoMap | None = None
        self.orthophoto: OrthophotoLayer | None = None

        server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False, brand_color=(56, 189, 248))
        server.scene.set_up_direction("+z")
        server.scene.world_axes.visible = False
        self.tools = MapTools(server, session, geomap=lambda: self._geomap, orthophoto=lambda: self.orthophoto,
                              marker_m_per_px=self._marker_m_per_px, faults=self.faults)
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
        self.faults.flush()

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

    def _on_snapshot(self, snapshot: SessionSnapshot) -> None:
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
                latest = None if self._latest is None else self._latest.version
                draws, probes, wait_s = schedule(self._views.values(), latest, time.monotonic())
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
        """viser's connect handler (its thread pool: browsers that connect together run it at once)."""
        client_id = client.client_id
        with self._lock:
            if client_id in self._views or self._stopped:
                return
        degraded, recovered = self._link_thresholds
        view = ClientView(client, LinkMonitor(degraded_rtt_s=degraded, recovered_rtt_s=recovered),
                          OverlayNodes(client.scene, track_chunk_frames=self.track_chunk_frames),
                          max_rate_hz=self.default_rate_hz)
        # The View folder is one (shared) container, and a viser container takes one `with` block at a
        # time: concurrent connects fill it one after the other.
        with self._connect_lock, self._view_folder:
            add_view_widgets(view, max_rate_hz=self.max_rate_hz,
                             on_change=functools.partial(self._from_widget, client_id))
        client.camera.on_update(self._on_camera_update)
        thread = threading.Thread(target=self._probe_loop, args=(view,), name=f"map-probe-{client_id}", daemon=True)
        with self._wake:
            self._views[client_id] = view
            self._probe_threads = [t for t in self._probe_threads if t.is_alive()] + [thread]
            self._wake.notify_all()
        thread.start()
        self.orthophoto.add_client(client)  # after the view is listed: see `_load_map`
        if client_id not in self.server.get_clients():  # it left meanwhile, maybe before its view was listed
            self._on_client_disconnect(client)

    def _on_client_disconnect(self, client: viser.ClientHandle) -> None:
        with self._wake:
            view = self._views.pop(client.client_id, None)
            if view is not None:
                view.closed = True
                view.probe_wanted.set()
        self.orthophoto.remove_client(client.client_id)

    def _from_widget(self, client_id: int, **change: Any) -> None:
        """A View folder widget changed (viser's thread pool): apply it; a bad value is a client fault."""
        try:
            self.set_view(client_id, **change)
        except KeyError:  # the browser left meanwhile
            return
        except ValueError as exc:
            self.faults.report("widget", "browser %d: %s", client_id, exc)

    def _marker_m_per_px(self, client_id: int | None) -> float:
        """Ground metres per pixel of a browser's view (a default until its camera reports)."""
        view = self.view(client_id) if client_id is not None else None
        return view.m_per_px if view is not None and math.isfinite(view.m_per_px) else _DEFAULT_M_PER_PX

    # ------------------------------------------------------------------------------------ map and GUI

    def _load_map(self, geomap: GeoMap) -> None:
        """Show a map: its orthophoto layer (replacing the previous map's) and the initial camera."""
        self._geomap = geomap
        self._geometry_cache = None
        layer = OrthophotoLayer(self.server, geomap, on_click=self.tools.on_map_click, tile_px=self.tile_px,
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
        layer.set_drag(self.tools.drag_handler)
        west, south, east, north = geomap.bounds_utm
        extent = max(east - west, north - south)
        initial = self.server.initial_camera
        position, look_at = top_down_camera(np.zeros(2), fit_height(geomap.bounds_utm, 16 / 9, initial.fov))
        initial.up = (0.0, 0.0, 1.0)
        initial.look_at = look_at
        initial.position = position
        initial.near = NEAR_FRACTION * float(position[2])
        initial.far = extent * 20.0

    def _make_gui(self) -> None:
        gui = self.server.gui
        panel = gui.main_panel
        panel.float(x=12, y=12, width=270)
        with gui.add_folder("Map", expand_by_default=True):
            self.tools.add_buttons(gui)
            fit = gui.add_button("Fit map", icon=viser.Icon.ARROWS_MAXIMIZE, hint="Top-down view of the whole map.")
            fit.on_click(lambda event: self.fit_map(event.client))
            self.tools.add_click_readout(gui)
        self._view_folder = gui.add_folder("View", expand_by_default=True)  # filled per browser
        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_html(legend_html())

    # ------------------------------------------------------------------------------------ the tools

    @property
    def last_click(self) -> ClickInfo | None:
        """The last click on the map, or None."""
        return self.tools.last_click

    @property
    def pose_tool_armed(self) -> bool:
        """The "2D Pose Estimate" tool waits for a drag."""
        return self.tools.pose_tool_armed

    @property
    def box_tool_armed(self) -> bool:
        """The "Search box" tool waits for a drag."""
        return self.tools.box_tool_armed

    @property
    def _preview(self) -> viser.LineSegmentsHandle:
        """The tools' preview node (tests/console/test_browser.py watches it)."""
        return self.tools.preview

    def arm_pose_tool(self, armed: bool = True) -> None:
        """Arm (or disarm) the "2D Pose Estimate" tool (`MapTools.arm_pose_tool`)."""
        self.tools.arm_pose_tool(armed)

    def arm_box_tool(self, armed: bool = True, *, keep_preview: bool = False) -> None:
        """Arm (or disarm) the "Search box" tool (`MapTools.arm_box_tool`)."""
        self.tools.arm_box_tool(armed, keep_preview=keep_preview)

    def submit_initialise(self, xy_local: np.ndarray, yaw_rad: float, *,
                          client: viser.ClientHandle | None = None) -> Future[SessionSnapshot]:
        """Send `Initialise` at a map-local pose with the live spread (`MapTools.submit_initialise`)."""
        return self.tools.submit_initialise(xy_local, yaw_rad, client=client)

    def submit_box_search(self, corner_a_local: np.ndarray, corner_b_local: np.ndarray, *,
                          client: viser.ClientHandle | None = None) -> Future[SessionSnapshot] | None:
        """Send `GlobalLocalise` on a map-local box (`MapTools.submit_box_search`)."""
        return self.tools.submit_box_search(corner_a_local, corner_b_local, client=client)

    # ------------------------------------------------------------------------------------ camera

    def fit_map(self, client: viser.ClientHandle | None = None) -> None:
        """Top-down, north-up view of the whole map, for one browser or (None) all of them (those whose
        camera is unusable are left alone: a client fault)."""
        for c in [client] if client is not None else self._ready_clients():
            try:
                reading = read_camera(c.camera)
            except CameraFault as fault:
                self.faults.report("camera", "browser %d: %s", c.client_id, fault)
                continue
            self._fit(c, reading)

    def _fit(self, client: viser.ClientHandle, reading: CameraReading) -> None:
        height = fit_height(self._geomap.bounds_utm, reading.aspect, reading.fov_rad)
        self._point_camera(client, *top_down_camera(np.zeros(2), height))

    def _point_camera(self, client: viser.ClientHandle, position: np.ndarray, look_at: np.ndarray) -> None:
        """Move a browser's camera, and its tiles with it (a browser reports the move too, a raw client not)."""
        set_camera(client.camera, position, look_at)
        self.orthophoto.camera_changed(client.client_id)

    def _ready_clients(self) -> list[viser.ClientHandle]:
        """The browsers whose camera state has arrived (a new one reports it shortly after connecting)."""
        return [v.client for v in self.views.values() if math.isfinite(v.m_per_px)]

    def _on_camera_update(self, camera: viser.CameraHandle) -> None:
        """viser's camera handler (its thread pool, several at once): a message with numbers the scene
        cannot use is a client fault, ignored."""
        view = self.view(camera.client.client_id)
        if view is None or not camera.image_height:
            return
        with view.camera_lock:  # one browser's camera messages one at a time, in order
            try:
                reading = read_camera(camera)
            except CameraFault as fault:
                self.faults.report("camera", "browser %d: %s", camera.client.client_id, fault)
                return
            if not math.isfinite(view.m_per_px):  # the first report of a new browser: show it the whole map
                view.m_per_px = 1.0
                self._fit(camera.client, reading)
                return
            self.orthophoto.camera_changed(view.client.client_id)
            near = NEAR_FRACTION * reading.distance_m
            if not 0.5 < reading.near / near < 2.0:
                camera.near = near
            view.m_per_px = meters_per_pixel(reading.distance_m, reading.fov_rad, reading.image_height_px)
            update_scale_bar(camera.client, reading, view)
            drawn = view.drawn_m_per_px
            if not math.isfinite(drawn) or abs(math.log(view.m_per_px / drawn)) > math.log(1.3):
                self._mark_dirty(view)  # marker sizes follow the zoom

    # ------------------------------------------------------------------------------------ drawing

    def _geometry_of(self, snapshot: SessionSnapshot | None) -> OverlayGeometry:
        cached = self._geometry_cache
        version = None if snapshot is None else snapshot.version
        if cached is None or cached.version != version:
            origin = np.asarray(self._geomap.origin_utm, dtype=np.float64)
            cached = snapshot_geometry(snapshot, origin, self.top_particles)
            self._geometry_cache = cached
        return cached

    def _draw(self, view: ClientView, g: OverlayGeometry) -> None:
        """Send one browser the snapshot's geometry, as one atomic update (the render thread)."""
        with self._lock:
            layers = dict(view.layers)
            follow = view.follow
        m_px = view.m_per_px if math.isfinite(view.m_per_px) else _DEFAULT_M_PER_PX
        client = view.client
        with client.atomic():
            view.overlay.draw(g, layers, m_px)
            if follow and g.estimate is not None and math.isfinite(view.m_per_px):
                self._follow(client, g.estimate)
            view.draw_times.append(time.monotonic())
            view.gui["status"].content = status_html(view, g.version, g.frame_index)
            self._report_to_page(view)
        view.drawn_version = g.version
        view.drawn_m_per_px = m_px
        view.draws += 1

    def _follow(self, client: viser.ClientHandle, estimate: np.ndarray) -> None:
        """Keep the camera's offset from its look-at point, over the estimate (not with an unusable camera)."""
        with contextlib.suppress(CameraFault):  # reported by the camera handler
            reading = read_camera(client.camera)
            target = np.array([estimate[0], estimate[1], 0.0])
            self._point_camera(client, target + (reading.position - reading.look_at), target)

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

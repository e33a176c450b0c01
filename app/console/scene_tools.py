"""The map view's pointer tools: the click readout, "2D Pose Estimate" and "Search box".

Operator initialisation works as RViz's "2D Pose Estimate": arm the tool, press on the map where the
robot is (the position) and drag towards where it faces (the heading); a preview arrow with the 2σ
spread circle follows the pointer; on release the tools submit `Initialise` to the session with the
spread of the live filter parameters (`init_sigma_xy_m`, `init_sigma_yaw_rad`, which the page sets).
The gesture uses viser's scene-node drag on the orthophoto (base layer and tiles): its start is the
ray hit on the orthophoto, its end the pointer on the camera-parallel plane through that hit, both
brought down to the ground along the camera ray (`ray_to_ground`; coarser levels lie a hair below the
ground), so a tilted view places the pose correctly too.

The "Search box" tool (its button in the Map folder, or `MapScene.arm_box_tool` from the page through
``POST /api/region_tool``) works the same way: press at one corner, drag to the opposite one (a preview
rectangle follows the pointer); on release the tools submit `GlobalLocalise` with `SearchRegion.box` of
the two corners (UTM). One tool is armed at a time.

Pointer events are client data: a click or drag whose points are not finite is a client fault
(reported to the scene's `ClientFaults`, otherwise ignored).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from app.console.client_faults import ClientFaults
from app.console.commands import GlobalLocalise, Initialise
from app.console.map_tiles import OrthophotoLayer
from app.console.scene_geometry import (
    Z_TOOL,
    arrow_segments,
    ray_to_ground,
    ring_segments,
    square_segments,
)
from app.console.scene_layers import COLORS
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.search_region import SearchRegion

if TYPE_CHECKING:
    from app.console.session import ConsoleSession, SessionSnapshot

__all__ = ["ClickInfo", "MapTools"]

_POSE_TOOL_HINT = "Then press on the map at the robot's position and drag towards its heading."
_BOX_TOOL_HINT = "Then drag a box on the map: global localisation searches it."
_POSE_LABEL, _POSE_ARMED_LABEL = "2D Pose Estimate", "Drag on the map…"
_BOX_LABEL, _BOX_ARMED_LABEL = "Search box", "Drag a box on the map…"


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


def _ground(origin: Any, through: Any) -> np.ndarray | None:
    """`ray_to_ground` of two event points; None when the ray misses the ground."""
    return ray_to_ground(np.asarray(origin, dtype=np.float64), np.asarray(through, dtype=np.float64))


def _finite(*points: Any) -> bool:
    return all(np.isfinite(np.asarray(p, dtype=np.float64)).all() for p in points)


class MapTools:
    """The click readout and the two drag tools of one `MapScene` (shared scene nodes: every browser sees them).

    Args:
        server: the console's viser server.
        session: the session the tools submit to.
        geomap: returns the map shown now.
        orthophoto: returns the orthophoto layer shown now (its drag handler is the armed tool's).
        marker_m_per_px: a browser's (client id, or None) ground metres per pixel, for the click mark's size.
        faults: where client faults go.

    Attributes:
        last_click: the last click on the map (`ClickInfo`), or None.
        pose_tool_armed: the "2D Pose Estimate" tool waits for a drag.
        box_tool_armed: the "Search box" tool waits for a drag.
        preview, preview_ring: the preview nodes (arrow or box; the 2σ spread circle).
    """

    def __init__(self, server: viser.ViserServer, session: ConsoleSession, *, geomap: Callable[[], GeoMap],
                 orthophoto: Callable[[], OrthophotoLayer], marker_m_per_px: Callable[[int | None], float],
                 faults: ClientFaults) -> None:
        self.session = session
        self.last_click: ClickInfo | None = None
        self.pose_tool_armed = False
        self.box_tool_armed = False
        self._geomap = geomap
        self._orthophoto = orthophoto
        self._marker_m_per_px = marker_m_per_px
        self._faults = faults
        self._lock = threading.Lock()
        self._drag_start: np.ndarray | None = None
        empty = np.zeros((1, 2, 3), dtype=np.float32)

        def lines(name: str, color: tuple[int, int, int], thickness: float) -> viser.LineSegmentsHandle:
            return server.scene.add_line_segments(name, empty, color, thickness=thickness, thickness_units="screen",
                                                  visible=False)

        self.preview = lines("/tool/preview", COLORS["tool"], 3.0)
        self.preview_ring = lines("/tool/preview_spread", COLORS["tool"], 1.5)
        self._click_mark = lines("/tool/click", COLORS["click"], 2.0)

    def add_buttons(self, gui: viser.GuiApi) -> None:
        """The two tools' buttons (call inside the Map folder)."""
        self._pose_button = gui.add_button(_POSE_LABEL, icon=viser.Icon.NAVIGATION, hint=_POSE_TOOL_HINT)
        self._pose_button.on_click(lambda _: self.arm_pose_tool(not self.pose_tool_armed))
        self._box_button = gui.add_button(_BOX_LABEL, icon=viser.Icon.SQUARE, hint=_BOX_TOOL_HINT)
        self._box_button.on_click(lambda _: self.arm_box_tool(not self.box_tool_armed))

    def add_click_readout(self, gui: viser.GuiApi) -> None:
        """The last click's readout (call inside the Map folder)."""
        self._click_text = gui.add_markdown("**Last click** — click on the map")

    @property
    def drag_handler(self) -> Callable[[Any], Any] | None:
        """The armed tool's drag handler for the orthophoto layer (None: no tool armed)."""
        return self.on_pose_drag if self.pose_tool_armed else self.on_box_drag if self.box_tool_armed else None

    # ------------------------------------------------------------------------------------ arming

    def arm_pose_tool(self, armed: bool = True) -> None:
        """Arm (or disarm) the "2D Pose Estimate" tool: the next drag on the map sets the pose."""
        if armed:
            self.arm_box_tool(False)
        with self._lock:
            if armed == self.pose_tool_armed:
                return
            self.pose_tool_armed = armed
            self._drag_start = None
        self._orthophoto().set_drag(self.on_pose_drag if armed else None)
        self._pose_button.label = _POSE_ARMED_LABEL if armed else _POSE_LABEL
        self._pose_button.hint = "Click again to cancel." if armed else _POSE_TOOL_HINT
        self._pose_button.color = "yellow" if armed else None
        if not armed:
            self.preview.visible = False
            self.preview_ring.visible = False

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
        self._orthophoto().set_drag(self.on_box_drag if armed else None)
        self._box_button.label = _BOX_ARMED_LABEL if armed else _BOX_LABEL
        self._box_button.hint = "Click again to cancel." if armed else _BOX_TOOL_HINT
        self._box_button.color = "yellow" if armed else None
        if not armed and not keep_preview:
            self.preview.visible = False

    # ------------------------------------------------------------------------------------ pointer

    def on_map_click(self, event: Any) -> None:
        """The orthophoto's click handler: show where it was (UTM, lat/lon) and mark it."""
        if not _finite(event.ray_origin, event.ray_direction):
            self._faults.report("pointer", "map click with a non-finite ray %s + t·%s", event.ray_origin,
                                event.ray_direction)
            return
        ground = _ground(event.ray_origin, np.add(event.ray_origin, event.ray_direction))
        if ground is None:
            return
        geomap = self._geomap()
        lat, lon = geomap.local_to_latlon(ground)
        info = ClickInfo(ground, geomap.local_to_utm(ground), float(lat), float(lon), geomap.zone)
        self.last_click = info
        self._click_text.content = info.markdown()
        r = 6.0 * self._marker_m_per_px(event.client.client_id if event.client is not None else None)
        cross = np.array(
            [[[ground[0] - r, ground[1], Z_TOOL], [ground[0] + r, ground[1], Z_TOOL]],
             [[ground[0], ground[1] - r, Z_TOOL], [ground[0], ground[1] + r, Z_TOOL]]],
            dtype=np.float32,
        )
        self._click_mark.points = cross
        self._click_mark.visible = True

    def _drag_on_ground(self, event: Any) -> tuple[np.ndarray, np.ndarray] | None:
        """A drag event's (start, end) on the ground, map-local; None when either misses it (or is not
        finite: a client fault). The start is the gesture's first point, kept from its "start" phase."""
        camera_position = event.client.camera.position
        if not _finite(camera_position, event.start_position, event.end_position):
            self._faults.report("pointer", "drag with non-finite points (camera %s, %s → %s)", camera_position,
                                event.start_position, event.end_position)
            return None
        if event.phase == "start":
            self._drag_start = _ground(camera_position, event.start_position)
        start = self._drag_start
        if start is None:
            return None
        end = _ground(camera_position, event.end_position)
        return None if end is None else (start, end)

    async def on_pose_drag(self, event: Any) -> None:
        """The pose tool's drag handler."""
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

    async def on_box_drag(self, event: Any) -> None:
        """The box tool's drag handler."""
        # As `on_pose_drag`: start → update… → end on viser's event loop; the two corners of the box.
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

    # ------------------------------------------------------------------------------------ commands

    def submit_initialise(self, xy_local: np.ndarray, yaw_rad: float, *,
                          client: viser.ClientHandle | None = None) -> Future[SessionSnapshot]:
        """Send `Initialise` at a map-local position and heading with the live parameters' spread.

        Returns:
            The session's future (errors are also shown to `client` as a notification).
        """
        params = self.session.snapshot().params
        xy_utm = self._geomap().local_to_utm(np.asarray(xy_local, dtype=np.float64))
        command = Initialise(
            pose_utm=(float(xy_utm[0]), float(xy_utm[1]), float(yaw_rad)),
            sigma_xy_m=float(params.init_sigma_xy_m),
            sigma_yaw_rad=float(params.init_sigma_yaw_rad),
        )
        future = self.session.submit(command)

        def done(f: Future[SessionSnapshot]) -> None:
            self.preview.visible = False
            self.preview_ring.visible = False
            error = f.exception()
            if error is not None and client is not None:
                client.add_notification("Initialisation failed", str(error), color="red", auto_close_seconds=10.0)

        future.add_done_callback(done)
        return future

    def submit_box_search(self, corner_a_local: np.ndarray, corner_b_local: np.ndarray, *,
                          client: viser.ClientHandle | None = None) -> Future[SessionSnapshot] | None:
        """Send `GlobalLocalise` on the box of two opposite map-local corners (`SearchRegion.box`, UTM).

        Returns:
            The session's future, or None for a box of zero area (errors are also shown to `client`
            as a notification).
        """
        geomap = self._geomap()
        a = geomap.local_to_utm(np.asarray(corner_a_local, dtype=np.float64))
        b = geomap.local_to_utm(np.asarray(corner_b_local, dtype=np.float64))

        def failed(error: BaseException) -> None:
            self.preview.visible = False
            if client is not None:
                client.add_notification("Global localisation failed", str(error), color="red",
                                        auto_close_seconds=10.0)

        try:
            region = SearchRegion.box((float(a[0]), float(a[1])), (float(b[0]), float(b[1])))
        except ValueError as exc:
            failed(exc)
            return None
        future = self.session.submit(GlobalLocalise(region))

        def done(f: Future[SessionSnapshot]) -> None:
            if f.exception() is not None:
                failed(f.exception())
            else:
                self.preview.visible = False

        future.add_done_callback(done)
        return future

    # ------------------------------------------------------------------------------------ previews

    def _show_box_preview(self, a: np.ndarray, b: np.ndarray) -> None:
        corners = np.array([[a[0], a[1]], [b[0], a[1]], [b[0], b[1]], [a[0], b[1]]], dtype=np.float64)
        self.preview.points = square_segments(corners, Z_TOOL)
        self.preview.visible = True

    def _show_preview(self, start: np.ndarray, vector: np.ndarray) -> None:
        length = float(np.hypot(*vector))
        yaw = math.atan2(float(vector[1]), float(vector[0])) if length > 0 else 0.0
        self.preview.points = arrow_segments(start, yaw, max(length, 1e-3), Z_TOOL)
        self.preview.visible = True
        sigma = float(self.session.snapshot().params.init_sigma_xy_m)
        if sigma > 0:
            self.preview_ring.points = ring_segments(start, np.eye(2) * sigma**2, 2.0, Z_TOOL)
            self.preview_ring.visible = True

"""The orthophoto in the console's map view at any map size: a tile pyramid, each browser sent only what it sees.

A browser gets the whole map once, small — the *base layer*, one JPEG of the map at the level that fits
`base_px` (`GeoMap.level_for`), a node of viser's shared scene — and, in its own client-scoped scene,
the *tiles* its view needs at a finer level: tile `(level, tx, ty)` is the `tile_px`-square window
`[tx·T, (tx+1)·T) × [ty·T, (ty+1)·T)` of the map at `level` (one pixel per `2^level × 2^level` map
pixels, `bevpf_core.geo.raster`), read through the map's block cache (decimated levels from the
file's overviews). Nothing reads the map whole, so what the console holds and what a browser is sent
at load do not grow with the map's area.

Which tiles a view needs (`select_tiles`, pure functions of the camera): the ground the camera sees
(`ground_footprint`: the screen's border cast onto z = 0, within the distance beyond which the base
layer is already as sharp as the screen), refined as a quadtree from the base level down: a tile is
split into its four children while one of its pixels would cover more than `max_texel_px` screen
pixels at its nearest point — so a top-down view gets one level, about one tile pixel per screen
pixel, and a tilted view finer tiles near the camera and coarser ones towards the horizon. Tiles
within `margin_tiles` of the view count too (loaded ahead of a pan); the most `max_tiles` are kept,
those in view first, nearest first.

`OrthophotoLayer` keeps each browser's tiles in step with its camera: one loader thread per browser,
woken by camera changes and running at most `update_hz` times a second, sends at most `batch_tiles`
tiles a pass and then waits for the browser to have them (a lag probe, as `app.console.scene` does
for updates) before the next batch, so a slow link never holds a backlog of tiles. A browser holds at
most `max_tiles` tile nodes: tiles out of view stay (a zoom back needs no resend) until room is
needed, least recently wanted first out. Finer levels lie above coarser ones (`Pyramid.z_m`), so the
base layer shows wherever finer tiles have not arrived yet.

Convention:
    Map-local metres (x east, y north; the map's centre at 0), as `GeoMap.pixel_to_local`. Tile
    windows are in the pixels of their level, row 0 north; a tile covers the map pixels
    `[col0·2^level, min((col0 + width)·2^level, W))` (likewise rows). Cameras as viser reports them
    (see `app.console.scene`): `wxyz` rotates OpenCV camera axes (x right, y down, z forward) into the
    world, `fov` vertical.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import viser
import viser.transforms as vtf

from app.console.bandwidth import LINK_PROBE_KEY
from bevpf_core.geo import GeoMap
from bevpf_core.geo.raster import level_shape

__all__ = [
    "CameraView",
    "OrthophotoLayer",
    "Pyramid",
    "TileKey",
    "ground_footprint",
    "select_tiles",
]

_log = logging.getLogger(__name__)

_Z_STEP_TEXELS = 0.01
"""Each level lies this many pixels of the next finer level below that level (`Pyramid.z_m`): a
hundredth of a pixel, invisible, yet more than the depth buffer resolves at the distances a level is
shown at."""
_FOOTPRINT_SAMPLES = 8  # points per screen edge cast onto the ground


class TileKey(NamedTuple):
    """One tile of the pyramid: its level and its column / row in that level's tile grid."""

    level: int
    tx: int
    ty: int


@dataclass(frozen=True)
class Pyramid:
    """The tile pyramid of a map: the tile grid of each level and where each tile lies.

    Attributes:
        shape: (H, W) of the map at level 0 (pixels).
        res_m_per_px: side of a level-0 pixel (m).
        tile_px: side of a tile in the pixels of its level.
        base_level: the base layer's level; tiles are only ever needed at finer levels (< base_level).
    """

    shape: tuple[int, int]
    res_m_per_px: float
    tile_px: int
    base_level: int

    @classmethod
    def of(cls, geomap: GeoMap, *, tile_px: int = 512, base_px: int = 1024) -> Pyramid:
        """The pyramid of a `GeoMap` whose base layer fits `base_px` on its longer side."""
        if tile_px < 1 or base_px < 1:
            raise ValueError(f"tile_px and base_px must be ≥ 1, got {tile_px}, {base_px}")
        return cls(tuple(geomap.shape), float(geomap.res_m_per_px), int(tile_px), geomap.level_for(base_px))

    def texel_m(self, level: int) -> float:
        """Side of one pixel of `level` on the ground (m)."""
        return self.res_m_per_px * (1 << level)

    def z_m(self, level: int) -> float:
        """Height of `level`'s nodes: 0 for level 0, lower for coarser levels (finer ones draw on top)."""
        return -_Z_STEP_TEXELS * self.res_m_per_px * ((1 << level) - 1)

    def grid(self, level: int) -> tuple[int, int]:
        """(rows, cols) of `level`'s tile grid."""
        height, width = level_shape(self.shape, level)
        return -(-height // self.tile_px), -(-width // self.tile_px)

    def tiles(self, level: int) -> Iterator[TileKey]:
        """Every tile of `level`."""
        rows, cols = self.grid(level)
        return (TileKey(level, tx, ty) for ty in range(rows) for tx in range(cols))

    def children(self, key: TileKey) -> list[TileKey]:
        """The (up to four) tiles of the next finer level that cover `key` (key.level ≥ 1)."""
        rows, cols = self.grid(key.level - 1)
        return [TileKey(key.level - 1, tx, ty) for ty in (2 * key.ty, 2 * key.ty + 1)
                for tx in (2 * key.tx, 2 * key.tx + 1) if tx < cols and ty < rows]

    def window(self, key: TileKey) -> tuple[int, int, int, int]:
        """(col0, row0, width, height) of the tile in the pixels of its level (clipped to the map)."""
        height, width = level_shape(self.shape, key.level)
        col0, row0 = key.tx * self.tile_px, key.ty * self.tile_px
        return col0, row0, min(self.tile_px, width - col0), min(self.tile_px, height - row0)

    def bounds_m(self, key: TileKey) -> tuple[float, float, float, float]:
        """(west, south, east, north) map-local metres of the ground the tile covers."""
        col0, row0, width, height = self.window(key)
        step = 1 << key.level
        rows, cols = self.shape
        c0, c1 = col0 * step, min((col0 + width) * step, cols)
        r0, r1 = row0 * step, min((row0 + height) * step, rows)
        res = self.res_m_per_px
        return ((c0 - cols / 2) * res, (rows / 2 - r1) * res, (c1 - cols / 2) * res, (rows / 2 - r0) * res)

    def max_distance_m(self, focal_px: float, max_texel_px: float) -> float:
        """Distance from a camera of focal length `focal_px` beyond which the base layer's pixels cover
        at most `max_texel_px` screen pixels: no tile is needed there."""
        return self.texel_m(self.base_level) * focal_px / max_texel_px


@dataclass(frozen=True)
class CameraView:
    """A browser's camera, as far as the tiles are concerned.

    Attributes:
        position: (3,) float64 camera position, map-local metres.
        R_world_camera: (3, 3) float64 rotation of OpenCV camera axes into the world.
        fov_rad: vertical field of view. aspect: width / height. height_px: view height (screen px).
    """

    position: np.ndarray
    R_world_camera: np.ndarray
    fov_rad: float
    aspect: float
    height_px: int

    @classmethod
    def of(cls, camera: viser.CameraHandle) -> CameraView | None:
        """The current state of a viser camera; None until the browser has reported its view."""
        try:
            height = int(camera.image_height)
        except AssertionError:  # viser has not received this browser's camera yet
            return None
        if height <= 0:
            return None
        wxyz = np.asarray(camera.wxyz, dtype=np.float64)
        return cls(np.array(camera.position, dtype=np.float64), vtf.SO3(wxyz / np.linalg.norm(wxyz)).as_matrix(),
                   float(camera.fov), float(camera.aspect), height)

    @property
    def focal_px(self) -> float:
        """Focal length in screen pixels: a length L at distance d covers `L · focal_px / d` pixels."""
        return self.height_px / (2.0 * math.tan(self.fov_rad / 2.0))


def ground_footprint(camera: CameraView, max_distance_m: float) -> np.ndarray:
    """The ground (z = 0) a camera sees, within a horizontal distance of it: a convex polygon.

    The screen's border is cast onto the ground; a ray that meets it farther than `max_distance_m`
    away, or not at all (above the horizon), ends at that distance in its own direction.

    Args:
        camera: the view.
        max_distance_m: the most horizontal distance from the camera that counts (m, > 0).

    Returns:
        (K, 2) float64 vertices counter-clockwise, map-local metres; (0, 2) when the camera sees no
        ground (it is below the ground, or looks up).
    """
    origin = camera.position
    if not origin[2] > 0:
        return np.zeros((0, 2))
    s = np.arange(_FOOTPRINT_SAMPLES) / _FOOTPRINT_SAMPLES
    one, zero = np.ones_like(s), np.zeros_like(s)
    uv = np.concatenate([np.stack(edge, axis=1) for edge in
                         ((s, zero), (one, s), (1 - s, one), (zero, 1 - s))])  # (4S, 2) around the screen
    tan_half = math.tan(camera.fov_rad / 2.0)
    rays = np.stack([(2 * uv[:, 0] - 1) * tan_half * camera.aspect, (2 * uv[:, 1] - 1) * tan_half,
                     np.ones(len(uv))], axis=1) @ camera.R_world_camera.T  # (4S, 3) world directions
    down = rays[:, 2] < -1e-12
    if not down.any():
        return np.zeros((0, 2))
    with np.errstate(divide="ignore"):
        t_ground = np.where(down, -origin[2] / np.minimum(rays[:, 2], -1e-12), np.inf)
        t_far = max_distance_m / np.linalg.norm(rays[:, :2], axis=1)
    t = np.minimum(t_ground, t_far)  # (4S,) where each ray ends (in units of its direction)
    ends = np.isfinite(t)  # a ray straight up ends nowhere
    points = origin[:2] + rays[ends, :2] * t[ends, None]
    return _convex_hull(points)


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """(M, 2) points → (K, 2) their convex hull counter-clockwise (Andrew's monotone chain); (0, 2)
    when they span no area."""
    unique = np.unique(np.round(points, 9), axis=0)  # sorted by x, then y
    if len(unique) < 3:
        return np.zeros((0, 2))

    def chain(ordered: np.ndarray) -> list[np.ndarray]:
        hull: list[np.ndarray] = []
        for p in ordered:
            while len(hull) >= 2 and _turn(hull[-2], hull[-1], p) <= 0:
                hull.pop()
            hull.append(p)
        return hull[:-1]

    hull = np.array(chain(unique) + chain(unique[::-1]))
    return hull if len(hull) >= 3 else np.zeros((0, 2))


def _turn(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """z of (b − a) × (c − a): > 0 when a → b → c turns counter-clockwise."""
    return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))


def _overlaps(polygon: np.ndarray, rect: tuple[float, float, float, float]) -> bool:
    """Whether a convex polygon (K, 2) and an axis-aligned rectangle (west, south, east, north) overlap
    (separating-axis test: the rectangle's axes and the polygon's edge normals)."""
    west, south, east, north = rect
    if polygon[:, 0].max() < west or polygon[:, 0].min() > east or polygon[:, 1].max() < south \
            or polygon[:, 1].min() > north:
        return False
    corner_x, corner_y = np.array([west, east, east, west]), np.array([south, south, north, north])
    edges = np.roll(polygon, -1, axis=0) - polygon  # (K, 2); outward normal (e_y, −e_x) when counter-clockwise
    offsets = (edges[:, 1:] * (corner_x - polygon[:, :1])
               - edges[:, :1] * (corner_y - polygon[:, 1:]))  # (K, 4): each corner beyond each edge when > 0
    return not (offsets > 0).all(axis=1).any()  # no edge with the whole rectangle beyond it


def select_tiles(
    pyramid: Pyramid,
    camera: CameraView,
    *,
    max_texel_px: float = 1.5,
    margin_tiles: float = 0.5,
    max_tiles: int = 48,
) -> list[TileKey]:
    """The tiles finer than the base layer that a view needs, most needed first.

    Args:
        pyramid: the map's pyramid.
        camera: the view.
        max_texel_px: a tile is split into its children while one of its pixels, at the tile's point
            nearest the camera, would cover more than this many screen pixels.
        margin_tiles: tiles this many of their own sides beyond the view count too (loaded ahead).
        max_tiles: the most tiles returned.

    Returns:
        Tiles of levels below `pyramid.base_level`, not overlapping each other: those in view before
        those in the margin, each nearest the camera first; empty where the base layer is sharp enough.
    """
    if pyramid.base_level == 0:
        return []
    focal = camera.focal_px
    footprint = ground_footprint(camera, pyramid.max_distance_m(focal, max_texel_px))
    if not len(footprint):
        return []
    cx, cy, cz = camera.position
    chosen: list[tuple[bool, float, TileKey]] = []
    stack = list(pyramid.tiles(pyramid.base_level))
    while stack:
        key = stack.pop()
        west, south, east, north = pyramid.bounds_m(key)
        pad = margin_tiles * pyramid.tile_px * pyramid.texel_m(key.level)
        if not _overlaps(footprint, (west - pad, south - pad, east + pad, north + pad)):
            continue
        dx, dy = max(west - cx, 0.0, cx - east), max(south - cy, 0.0, cy - north)
        distance = math.sqrt(dx * dx + dy * dy + cz * cz)  # to the tile's nearest ground point
        if key.level > 0 and pyramid.texel_m(key.level) * focal / distance > max_texel_px:
            stack.extend(pyramid.children(key))
        elif key.level < pyramid.base_level:
            in_view = _overlaps(footprint, (west, south, east, north))
            chosen.append((not in_view, distance, key))
    chosen.sort()
    return [key for *_, key in chosen[:max_tiles]]


# ------------------------------------------------------------------------------------------ in viser


class _ClientTiles:
    """One browser's tiles: its nodes (least recently wanted first) and its loader thread."""

    def __init__(self, client: viser.ClientHandle) -> None:
        self.client = client
        self.handles: OrderedDict[TileKey, viser.ImageHandle] = OrderedDict()
        self.wake = threading.Event()
        self.closed = False
        self.thread: threading.Thread | None = None


class OrthophotoLayer:
    """A map's orthophoto in a viser server: the shared base layer and each browser's tiles.

    Args:
        server: the viser server (the base layer goes into its shared scene).
        geomap: the map (read by windows).
        on_click: called with viser's click event on any part of the orthophoto.
        tile_px: side of a tile in the pixels of its level.
        base_px: the base layer fits this on its longer side (≤ 4096, the texture limit of common GPUs).
        max_texel_px, margin_tiles: as in `select_tiles`.
        max_tiles: the most tile nodes a browser holds (also the most `select_tiles` returns).
        update_hz: the most tile updates a second per browser (camera changes in between are merged).
        batch_tiles: the most tiles sent in one update; the next waits until the browser has them.
        jpeg_quality: of the base layer and the tiles.
        probe_timeout_s: how long a batch waits for the browser to confirm it before the next may go.

    Attributes:
        pyramid: the map's `Pyramid`. base: the base layer's node.

    Thread-safe: `add_client`, `remove_client`, `camera_changed`, `set_drag` and `close` may be called
    from any thread; each browser's tiles are sent from its own loader thread.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        geomap: GeoMap,
        *,
        on_click: Callable[[Any], None],
        tile_px: int = 512,
        base_px: int = 1024,
        max_texel_px: float = 1.5,
        margin_tiles: float = 0.5,
        max_tiles: int = 64,
        update_hz: float = 4.0,
        batch_tiles: int = 8,
        jpeg_quality: int = 85,
        probe_timeout_s: float = 3.0,
    ) -> None:
        if not 0 < base_px <= 4096:
            raise ValueError(f"base_px must be in (0, 4096], got {base_px}")
        if max_tiles < 1 or batch_tiles < 1 or not update_hz > 0 or not max_texel_px > 0:
            raise ValueError(f"need max_tiles, batch_tiles ≥ 1 and update_hz, max_texel_px > 0, got {max_tiles}, "
                             f"{batch_tiles}, {update_hz}, {max_texel_px}")
        self.pyramid = Pyramid.of(geomap, tile_px=tile_px, base_px=base_px)
        self._geomap = geomap
        self._on_click = on_click
        self._select = {"max_texel_px": float(max_texel_px), "margin_tiles": float(margin_tiles),
                        "max_tiles": int(max_tiles)}
        self._max_tiles = int(max_tiles)
        self._period_s = 1.0 / float(update_hz)
        self._batch = int(batch_tiles)
        self._jpeg_quality = int(jpeg_quality)
        self._probe_timeout_s = float(probe_timeout_s)
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._clients: dict[int, _ClientTiles] = {}
        self._drag: Callable[[Any], Any] | None = None

        image, _, level = geomap.overview(base_px)
        assert level == self.pyramid.base_level
        height, width = geomap.shape
        res = self.pyramid.res_m_per_px
        self.base = server.scene.add_image(
            "/map/base", image, width * res, height * res, format="jpeg", jpeg_quality=self._jpeg_quality,
            cast_shadow=False, receive_shadow=False,
            wxyz=(0.0, 1.0, 0.0, 0.0),  # π about x: image rows run south, columns east
            position=(0.0, 0.0, self.pyramid.z_m(level)),  # the map's centre is the local origin
        )
        self.base.on_click(on_click)

    def wanted(self, camera: CameraView) -> list[TileKey]:
        """The tiles a view needs, most needed first (`select_tiles` with this layer's settings)."""
        return select_tiles(self.pyramid, camera, **self._select)

    def tiles(self, client_id: int) -> dict[TileKey, viser.ImageHandle]:
        """The tile nodes a browser holds now (a copy; empty for an unknown browser)."""
        with self._lock:
            tiles = self._clients.get(client_id)
            return {} if tiles is None else dict(tiles.handles)

    def add_client(self, client: viser.ClientHandle) -> None:
        """Take on a browser (again for one taken on already: nothing); its tiles follow its camera from
        the next `camera_changed`."""
        with self._lock:
            if self._stopped.is_set() or client.client_id in self._clients:
                return
            tiles = self._clients[client.client_id] = _ClientTiles(client)
            tiles.thread = threading.Thread(target=self._run, args=(tiles,), name=f"map-tiles-{client.client_id}",
                                            daemon=True)
        tiles.thread.start()

    def remove_client(self, client_id: int) -> None:
        """Stop following a browser that left (its nodes went with it)."""
        with self._lock:
            tiles = self._clients.pop(client_id, None)
        if tiles is not None:
            tiles.closed = True
            tiles.wake.set()

    def camera_changed(self, client_id: int) -> None:
        """A browser's camera moved: update its tiles (soon; cheap to call on every camera message)."""
        with self._lock:
            tiles = self._clients.get(client_id)
        if tiles is not None:
            tiles.wake.set()

    def set_drag(self, callback: Callable[[Any], Any] | None) -> None:
        """Give every part of the orthophoto (base layer, every browser's tiles, tiles to come) a
        left-button drag callback, replacing the previous one; None: no drag callback."""
        with self._lock:
            previous, self._drag = self._drag, callback
            if previous == callback:
                return
            for handle in [self.base, *(h for t in self._clients.values() for h in t.handles.values())]:
                if previous is not None:
                    handle.remove_drag_callback(previous)
                if callback is not None:
                    handle.on_drag("left")(callback)

    def close(self) -> None:
        """Remove the base layer and every browser's tiles; stop the loader threads."""
        self._stopped.set()
        with self._lock:
            clients, self._clients = list(self._clients.values()), {}
        for tiles in clients:
            tiles.closed = True
            tiles.wake.set()
        for tiles in clients:
            if tiles.thread is not None and tiles.thread is not threading.current_thread():
                tiles.thread.join(timeout=5.0)
            for handle in tiles.handles.values():
                handle.remove()
            tiles.handles.clear()
        self.base.remove()

    # ------------------------------------------------------------------------------------ loading

    def _run(self, tiles: _ClientTiles) -> None:
        """One browser's loader: on each wake (at most every `_period_s`), bring its tiles to its view."""
        last = -math.inf
        while True:
            tiles.wake.wait()
            self._stopped.wait(max(0.0, last + self._period_s - time.monotonic()))  # the rate cap
            if tiles.closed or self._stopped.is_set():
                return
            tiles.wake.clear()  # camera changes from here on wake the next pass
            last = time.monotonic()
            try:
                more = self._update(tiles)
            except Exception:  # a browser that left mid-update, or a read error: the next camera change retries
                if not tiles.closed:
                    _log.exception("map tiles: updating the tiles of client %s failed", tiles.client.client_id)
                continue
            if more:
                self._wait_received(tiles)
                tiles.wake.set()

    def _update(self, tiles: _ClientTiles) -> bool:
        """Send the next batch of the tiles the browser's view needs, evicting what must make room.

        Returns:
            Whether needed tiles remain unsent.
        """
        camera = CameraView.of(tiles.client.camera)
        if camera is None:
            return False
        wanted = self.wanted(camera)
        wanted_set = set(wanted)
        with self._lock:
            handles = tiles.handles
            for key in wanted:
                if key in handles:
                    handles.move_to_end(key)
            missing = [key for key in wanted if key not in handles]
            batch = missing[: self._batch]
            evicted = []
            for key in list(handles):  # least recently wanted first
                if len(handles) + len(batch) <= self._max_tiles:
                    break
                if key not in wanted_set:
                    evicted.append(handles.pop(key))
        for handle in evicted:
            handle.remove()
        for key in batch:
            handle = self._add_tile(tiles.client, key)
            with self._lock:
                if tiles.closed:  # left, or the layer closed, meanwhile
                    handle.remove()
                    return False
                tiles.handles[key] = handle
                if self._drag is not None:
                    handle.on_drag("left")(self._drag)
        return len(missing) > len(batch)

    def _add_tile(self, client: viser.ClientHandle, key: TileKey) -> viser.ImageHandle:
        """Read one tile and send it to one browser as a node of its own scene."""
        col0, row0, width, height = self.pyramid.window(key)
        image, _ = self._geomap.read(col0, row0, width, height, key.level)
        west, south, east, north = self.pyramid.bounds_m(key)
        handle = client.scene.add_image(
            f"/map/tiles/{key.level}_{key.tx}_{key.ty}", image, east - west, north - south, format="jpeg",
            jpeg_quality=self._jpeg_quality, cast_shadow=False, receive_shadow=False, wxyz=(0.0, 1.0, 0.0, 0.0),
            position=((west + east) / 2, (south + north) / 2, self.pyramid.z_m(key.level)),
        )
        handle.on_click(self._on_click)
        return handle

    def _wait_received(self, tiles: _ClientTiles) -> None:
        """Wait until the browser has handled everything sent so far (a localStorage read it answers
        after them), or `probe_timeout_s`."""
        try:
            tiles.client.local_storage.get_item(LINK_PROBE_KEY, timeout=self._probe_timeout_s)
        except (TimeoutError, RuntimeError):  # slow (the next batch goes anyway), or the browser left
            pass

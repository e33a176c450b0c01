"""The orthophoto at any map size: the pyramid's geometry, which tiles a view needs (pure functions of
the camera), and a real viser server sending a raw client (`bandwidth.ViserReader`) its base layer and
the tiles that follow its camera, from a procedural COG (`write_bench_map`)."""

from __future__ import annotations

import contextlib
import io
import math
import time

import cv2
import numpy as np
import pytest
import viser

from app.console.map_tiles import CameraView, OrthophotoLayer, Pyramid, TileKey, ground_footprint, select_tiles
from app.console.scene import MapScene, top_down_camera
from app.console_probe import ViserReader
from bevpf_core.geo import GeoMap
from bevpf_core.geo.bench_map import write_bench_map

from .conftest import wait_until

TIMEOUT_S = 60.0
FOV, ASPECT, HEIGHT_PX = 1.0, 1.6, 1000


def _rotation_looking_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """R_world_camera of an OpenCV camera (z forward, y down) at `position` looking at `target`, z up."""
    z = target - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _camera(position, target) -> CameraView:
    position, target = np.asarray(position, dtype=np.float64), np.asarray(target, dtype=np.float64)
    return CameraView(position, _rotation_looking_at(position, target), FOV, ASPECT, HEIGHT_PX)


def _top_down(center_xy, height_m: float) -> CameraView:
    return _camera(*top_down_camera(np.asarray(center_xy, dtype=np.float64), height_m))


def _covers(bounds: tuple[float, float, float, float], xy: np.ndarray) -> bool:
    west, south, east, north = bounds
    return west <= xy[0] <= east and south <= xy[1] <= north


# 2357 × 1500 px at 0.3 m (707 m × 450 m): base level 2 (590 × 375 px), tiles at levels 0 and 1.
PYRAMID = Pyramid((1500, 2357), 0.3, 512, 2)
MAP_BOUNDS = (-2357 * 0.15, -1500 * 0.15, 2357 * 0.15, 1500 * 0.15)


# ------------------------------------------------------------------------------------------ the pyramid


def test_each_level_is_tiled_exactly_and_children_tile_their_parent():
    west, south, east, north = MAP_BOUNDS
    for level in range(PYRAMID.base_level + 1):
        bounds = np.array([PYRAMID.bounds_m(key) for key in PYRAMID.tiles(level)])
        np.testing.assert_allclose([*bounds[:, :2].min(axis=0), *bounds[:, 2:].max(axis=0)], MAP_BOUNDS)
        area = ((bounds[:, 2] - bounds[:, 0]) * (bounds[:, 3] - bounds[:, 1])).sum()
        assert area == pytest.approx((east - west) * (north - south))  # no gaps, no overlaps
        for key in PYRAMID.tiles(level):
            *_, width, height = PYRAMID.window(key)
            assert 0 < width <= 512 and 0 < height <= 512
            if level == 0:
                continue
            children = np.array([PYRAMID.bounds_m(child) for child in PYRAMID.children(key)])
            np.testing.assert_allclose([*children[:, :2].min(axis=0), *children[:, 2:].max(axis=0)],
                                       PYRAMID.bounds_m(key))
    assert PYRAMID.grid(0) == (3, 5) and PYRAMID.grid(2) == (1, 2)
    assert PYRAMID.children(TileKey(1, 2, 1)) == [TileKey(0, 4, 2)]  # the south-east corner
    assert PYRAMID.z_m(0) == 0.0 > PYRAMID.z_m(1) > PYRAMID.z_m(2) > -0.3 * 0.05  # finer on top, sub-pixel


def test_a_top_down_footprint_is_the_screen_rectangle_on_the_ground():
    camera = _top_down((20.0, -10.0), 100.0)
    footprint = ground_footprint(camera, 1e4)
    half_h = 100.0 * math.tan(FOV / 2)
    np.testing.assert_allclose(footprint.min(axis=0), [20.0 - ASPECT * half_h, -10.0 - half_h], atol=0.05)
    np.testing.assert_allclose(footprint.max(axis=0), [20.0 + ASPECT * half_h, -10.0 + half_h], atol=0.05)
    edges = np.roll(footprint, -1, axis=0) - footprint
    assert (edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
            > 0).all()  # convex, counter-clockwise
    # Capped: a view towards the horizon ends at the distance given; one looking up sees no ground.
    tilted = ground_footprint(_camera([0.0, 0.0, 2.0], [0.0, 100.0, 1.9]), 500.0)
    assert np.linalg.norm(tilted, axis=1).max() <= 500.0 + 1e-6
    assert len(ground_footprint(_camera([0.0, 0.0, 2.0], [0.0, 100.0, 150.0]), 500.0)) == 0


def test_a_view_of_the_whole_map_needs_only_the_base_layer():
    # The whole map from 800 m in a 1000 px high view: the base layer's 1.2 m pixels cover 1.4 screen pixels.
    assert select_tiles(PYRAMID, _top_down((0.0, 0.0), 800.0)) == []
    assert select_tiles(PYRAMID, _top_down((0.0, 0.0), 800.0), max_texel_px=1.2)  # sharper asks for more
    assert select_tiles(Pyramid((600, 600), 0.3, 512, 0), _top_down((0.0, 0.0), 10.0)) == []  # base at full res


@pytest.mark.parametrize("height_m, level", [(500.0, 1), (120.0, 0), (20.0, 0)])
def test_a_zoomed_in_top_down_view_gets_one_level_and_exactly_the_tiles_it_sees(height_m, level):
    center = np.array([-150.0, 60.0])
    camera = _top_down(center, height_m)
    keys = select_tiles(PYRAMID, camera, margin_tiles=0.0)
    assert {key.level for key in keys} == {level}
    texel_px = PYRAMID.texel_m(level) * camera.focal_px / height_m
    assert 2 * texel_px > 1.5 and (level == 0 or texel_px <= 1.5)  # about one tile pixel per screen pixel
    half = height_m * math.tan(FOV / 2) * np.array([ASPECT, 1.0])
    view = (*(center - half), *(center + half))
    seen = {key for key in PYRAMID.tiles(level) if _overlap(PYRAMID.bounds_m(key), view)}
    assert set(keys) == seen
    assert _covers(PYRAMID.bounds_m(keys[0]), center)  # the tile under the camera first
    with_margin = select_tiles(PYRAMID, camera, margin_tiles=0.5)
    assert set(with_margin) >= seen and with_margin[: len(seen)] == keys  # in view first, then the margin


def _overlap(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _distance(camera: CameraView, key: TileKey) -> float:
    """From the camera to the tile's nearest ground point."""
    west, south, east, north = PYRAMID.bounds_m(key)
    x, y, z = camera.position
    return math.hypot(max(west - x, 0.0, x - east), max(south - y, 0.0, y - north), z)


def test_a_tilted_view_is_finer_near_the_camera_and_bounded():
    camera = _camera([-420.0, 0.0, 10.0], [-380.0, 0.0, 0.0])  # low, west of the map, looking east along it
    keys = select_tiles(PYRAMID, camera, margin_tiles=0.0, max_tiles=64)
    assert {key.level for key in keys} == {0, 1}
    for a in keys:  # no two overlap (a finer tile replaces its parent)
        assert not any(_overlap(PYRAMID.bounds_m(a), PYRAMID.bounds_m(b)) for b in keys if b != a)
    by_distance = sorted(keys, key=lambda k: _distance(camera, k))
    assert by_distance[0].level == 0 and by_distance[-1].level == 1  # fine near, coarse far
    assert max(PYRAMID.bounds_m(k)[2] for k in keys if k.level == 0) < max(PYRAMID.bounds_m(k)[2] for k in keys)
    assert len(select_tiles(PYRAMID, camera, max_tiles=5)) == 5
    assert select_tiles(PYRAMID, camera, max_tiles=5) == select_tiles(PYRAMID, camera, margin_tiles=0.5)[:5]


# ------------------------------------------------------------------------------------------ in viser


@pytest.fixture(scope="module")
def bench_geomap(tmp_path_factory):
    """A 0.5 km² procedural COG at 0.3 m (2357² px, overviews 2, 4, 8): base level 2, tiles at 0 and 1."""
    path = write_bench_map(tmp_path_factory.mktemp("bench_map") / "map.tif", 0.5, progress=False)
    with GeoMap.open(path) as geomap:
        yield geomap


@pytest.fixture
def viser_server():
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


class _MapOnly:
    """What `MapScene` needs of a session to show a map: no log, no filter yet."""

    def __init__(self, geomap: GeoMap) -> None:
        self.geomap = geomap

    def snapshot(self) -> None:
        return None

    def subscribe(self, callback):
        return lambda: None


def _wait(probe, what: str, timeout_s: float = TIMEOUT_S):
    return wait_until(probe, timeout_s, what)


def _tile_nodes(reader: ViserReader) -> set[str]:
    return {name for name in reader.node_names() if name.startswith("/map/tiles/")}


def _node_name(key: TileKey) -> str:
    return f"/map/tiles/{key.level}_{key.tx}_{key.ty}"


def _decoded(props: dict) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(props["_data"], dtype=np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def test_a_browser_gets_the_base_layer_at_load_and_tiles_that_follow_its_camera(bench_geomap, viser_server):
    scene = MapScene(viser_server, _MapOnly(bench_geomap))
    reader = ViserReader(f"http://127.0.0.1:{viser_server.get_port()}", direct=True).start()
    try:
        (client_id, view), = _wait(lambda: scene.views, "the scene to see the client").items()
        _wait(lambda: view.draws >= 1 and view.link.probes >= 1, "the first update to arrive")
        time.sleep(1.0)  # anything the loader would send for the fitted view
        base = reader.node("/map/base")
        np.testing.assert_allclose([base["render_width"], base["render_height"]], [2357 * 0.3] * 2)
        assert max(_decoded(base).shape) == 590  # level 2 of 2357 px
        assert not _tile_nodes(reader)  # the whole map in view: the base layer is as sharp as the screen
        load_bytes = sum(r.nbytes for r in reader.received)
        assert load_bytes < 500_000, load_bytes

        layer = scene.orthophoto
        client = view.client
        for center, height in (((-250.0, 250.0), 60.0), ((200.0, -150.0), 500.0)):  # zoom in, then elsewhere
            scene._point_camera(client, *top_down_camera(np.array(center), height))
            wanted = layer.wanted(CameraView.of(client.camera))
            assert wanted and len(wanted) <= 64
            _wait(lambda wanted=wanted: {_node_name(k) for k in wanted} <= _tile_nodes(reader),
                  f"the tiles of the view at {center}")
            for key in wanted[:3]:
                props = reader.node(_node_name(key))
                west, south, east, north = layer.pyramid.bounds_m(key)
                np.testing.assert_allclose([props["render_width"], props["render_height"]],
                                           [east - west, north - south])
                col0, row0, width, height_px = layer.pyramid.window(key)
                pixels, _ = bench_geomap.read(col0, row0, width, height_px, key.level)
                assert np.abs(_decoded(props).astype(float) - pixels).mean() < 6.0  # JPEG of the right pixels
            assert set(layer.tiles(client_id)) >= set(wanted)

        # The 2D pose tool: every tile (and the base layer) takes the drag while it is armed.
        scene.arm_pose_tool(True)
        handles = [layer.base, *layer.tiles(client_id).values()]
        assert all(h._has_any_drag_callbacks() for h in handles)
        scene.arm_pose_tool(False)
        assert not any(h._has_any_drag_callbacks() for h in handles)
    finally:
        reader.stop()
        scene.close()


def test_a_browser_holds_at_most_max_tiles_the_least_recently_wanted_going_first(bench_geomap, viser_server):
    layer = OrthophotoLayer(viser_server, bench_geomap, on_click=lambda event: None, max_tiles=4, margin_tiles=0.0)
    reader = ViserReader(f"http://127.0.0.1:{viser_server.get_port()}", direct=True).start()
    try:
        client, = _wait(lambda: viser_server.get_clients(), "the client").values()
        # viser lists a client before its connect callbacks run (in its thread pool): a camera change
        # told to the layer before an `on_client_connect(layer.add_client)` callback ran would be lost.
        layer.add_client(client)
        views = []
        for center in ((-280.0, 280.0), (280.0, -300.0), (280.0, 280.0)):  # three corners, 40 m up
            client.camera.position, client.camera.look_at = top_down_camera(np.array(center), 40.0)
            layer.camera_changed(client.client_id)
            wanted = set(layer.wanted(CameraView.of(client.camera)))
            _wait(lambda wanted=wanted: wanted <= set(layer.tiles(client.client_id)), f"the tiles at {center}")
            assert len(layer.tiles(client.client_id)) <= 4
            views.append(wanted)
        first, second, last = views
        assert len(first) + len(second) + len(last) > 4 >= len(second) + len(last)  # room for the last two only
        held = set(layer.tiles(client.client_id))
        assert held == second | last and not first & held
        _wait(lambda: _tile_nodes(reader) == {_node_name(k) for k in held}, "the client to hold the same tiles")
    finally:
        reader.stop()
        layer.close()

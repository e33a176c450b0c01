"""The map scene: camera math, and `MapScene` drawing a real session into a real viser server."""

from __future__ import annotations

import contextlib
import io
import math
import time

import numpy as np
import pytest
import viser

from app.console.panels import weight_colors
from app.console.scene import (
    MapScene,
    ground_to_screen,
    meters_per_pixel,
    nice_length_m,
    ray_to_ground,
    screen_to_ground,
    top_down_camera,
)
from app.console.session import Initialise, SetParams, StepForward

TIMEOUT_S = 60.0


def _wxyz_looking_at(position: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Orientation of an OpenCV camera (z forward, y down) at `position` looking at `target`."""
    z = target - position
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    w = math.sqrt(max(1.0 + np.trace(R), 1e-12)) / 2.0
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


# ------------------------------------------------------------------------------------------ camera math


def test_screen_and_ground_are_inverse_for_tilted_and_top_down_cameras():
    rng = np.random.default_rng(0)
    cameras = [
        (np.array([10.0, -40.0, 30.0]), np.array([5.0, 10.0, 0.0])),  # tilted
        top_down_camera(np.array([3.0, -2.0]), 120.0),
    ]
    for position, target in cameras:
        wxyz = _wxyz_looking_at(position, target)
        for uv in rng.uniform(0.1, 0.9, (20, 2)):
            xy = screen_to_ground(position, wxyz, 1.0, 1.6, uv)
            np.testing.assert_allclose(ground_to_screen(position, wxyz, 1.0, 1.6, xy), uv, atol=1e-9)
        np.testing.assert_allclose(screen_to_ground(position, wxyz, 1.0, 1.6, np.array([0.5, 0.5])), target[:2],
                                   atol=1e-9)


def test_top_down_camera_is_north_up_with_the_metric_scale_of_its_height():
    position, look_at = top_down_camera(np.array([100.0, 50.0]), 200.0)
    assert position[2] == 200.0 and position[1] < look_at[1] and look_at[1] - position[1] < 0.05
    wxyz = _wxyz_looking_at(position, look_at)
    fov, aspect = math.radians(60.0), 1.5
    centre = ground_to_screen(position, wxyz, fov, aspect, np.array([100.0, 50.0]))
    north = ground_to_screen(position, wxyz, fov, aspect, np.array([100.0, 60.0]))
    east = ground_to_screen(position, wxyz, fov, aspect, np.array([110.0, 50.0]))
    assert north[1] < centre[1] and abs(north[0] - centre[0]) < 1e-4  # north is up on the screen
    assert east[0] > centre[0] and abs(east[1] - centre[1]) < 1e-4  # east is right
    height_px = 800
    m_px = meters_per_pixel(200.0, fov, height_px)
    assert (centre[1] - north[1]) * height_px * m_px == pytest.approx(10.0, rel=1e-3)


def test_ray_to_ground_and_nice_lengths():
    np.testing.assert_allclose(ray_to_ground(np.array([0.0, 0.0, 10.0]), np.array([1.0, 2.0, 5.0])), [2.0, 4.0])
    assert ray_to_ground(np.array([0.0, 0.0, 10.0]), np.array([1.0, 0.0, 11.0])) is None  # upwards
    assert ray_to_ground(np.array([0.0, 0.0, 10.0]), np.array([1.0, 0.0, 10.0])) is None  # parallel
    assert [nice_length_m(v) for v in (0.7, 1.0, 3.3, 19.0, 230.0, 999.0)] == [0.5, 1.0, 2.0, 10.0, 200.0, 500.0]


# ------------------------------------------------------------------------------------------ the scene


@pytest.fixture
def viser_server():
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def _wait_drawn(scene: MapScene, version: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while scene.applied_version is None or scene.applied_version < version:
        assert time.monotonic() < deadline, f"the scene did not draw version {version} (at {scene.applied_version})"
        time.sleep(0.02)


def _points(handle) -> np.ndarray:
    return np.asarray(handle.points, dtype=np.float64)


def test_tiles_cover_the_map_north_up(make_session, viser_server):
    session = make_session()
    scene = MapScene(viser_server, session, tile_px=256)
    try:
        geomap = session.geomap
        height, width = geomap.shape
        assert len(scene._tiles) == math.ceil(height / 256) * math.ceil(width / 256)
        west, south, east, north = geomap.bounds_utm - np.r_[geomap.origin_utm, geomap.origin_utm]
        lo = np.min([t.position[:2] - np.array([t.render_width, t.render_height]) / 2 for t in scene._tiles], axis=0)
        hi = np.max([t.position[:2] + np.array([t.render_width, t.render_height]) / 2 for t in scene._tiles], axis=0)
        np.testing.assert_allclose([*lo, *hi], [west, south, east, north], atol=1e-6)
        area = sum(t.render_width * t.render_height for t in scene._tiles)
        assert area == pytest.approx((east - west) * (north - south))
        for tile in scene._tiles:
            np.testing.assert_allclose(tile.wxyz, [0.0, 1.0, 0.0, 0.0])  # rows run south
            assert max(tile.image.shape[:2]) <= 256
        top_left = next(t for t in scene._tiles if t.name.endswith("tile_0_0"))
        np.testing.assert_array_equal(top_left.image, geomap.image[:256, :256])
        assert top_left.position[0] < 0 < top_left.position[1]  # north-west of the origin
    finally:
        scene.close()


def test_the_scene_draws_particles_estimate_tracks_and_crop(make_session, viser_server):
    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        gt = session.snapshot().frame.gt_pose_utm
        session.submit(Initialise(tuple(float(v) for v in gt))).result(TIMEOUT_S)
        for _ in range(3):
            snapshot = session.submit(StepForward()).result(TIMEOUT_S)
        _wait_drawn(scene, snapshot.version)
        origin = session.geomap.origin_utm
        result = snapshot.result
        poses = result.particles.poses.double().numpy()
        log_w = result.particles.log_weights.double().numpy()

        np.testing.assert_allclose(_points(scene._particles)[:, :2], poses[:, :2], atol=1e-4)
        np.testing.assert_array_equal(scene._particles.colors, weight_colors(log_w))
        assert scene._particles.visible
        headings = _points(scene._headings)
        assert len(headings) == min(scene.top_particles, len(poses))
        heaviest = poses[np.argmax(log_w)]
        start, end = headings[-1]  # the heaviest is last
        np.testing.assert_allclose(start[:2], heaviest[:2], atol=1e-4)
        assert math.atan2(*(end - start)[1::-1]) == pytest.approx(heaviest[2], abs=1e-4)

        estimate = result.pose_utm[:2] - origin
        np.testing.assert_allclose(_points(scene._estimate)[0, 0, :2], estimate, atol=1e-3)
        shaft = _points(scene._estimate)[0]
        assert math.atan2(*(shaft[1] - shaft[0])[1::-1]) == pytest.approx(result.pose_utm[2], abs=1e-4)
        ring = _points(scene._ellipse)[:, 0, :2] - estimate
        mahalanobis = np.einsum("ni,ij,nj->n", ring, np.linalg.inv(result.covariance[:2, :2]), ring)
        np.testing.assert_allclose(mahalanobis, 4.0, rtol=1e-3)  # the 2σ ellipse

        history = snapshot.history
        assert len(_points(scene._tracks["estimate"])) == len(history) - 1
        np.testing.assert_allclose(_points(scene._tracks["ground_truth"])[-1, 1, :2], history.gt_utm[-1, :2] - origin,
                                   atol=1e-3)
        fixes = np.isfinite(history.gps_utm).all(axis=1).sum()
        assert fixes > 0 and len(_points(scene._gps)) == fixes

        crop = snapshot.aerial.crop
        corners = _points(scene._crop)[:, 0, :2]
        side = crop.size_px * crop.res_m_per_px
        np.testing.assert_allclose(corners.max(axis=0) - corners.min(axis=0), [side, side], atol=1e-3)
        np.testing.assert_allclose(corners.mean(axis=0), crop.center_local_xy, atol=1e-3)

        scene.layers["particles"].value = False
        scene.layers["crop"].value = False
        deadline = time.monotonic() + 5.0
        while scene._particles.visible or scene._crop.visible:
            assert time.monotonic() < deadline, "the layer switches did not hide their layers"
            time.sleep(0.02)
        assert scene._estimate.visible
    finally:
        scene.close()


def test_submit_initialise_starts_the_filter_at_the_pose_with_the_live_spread(make_session, viser_server):
    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        session.submit(SetParams({"init_sigma_xy_m": 0.0, "init_sigma_yaw_rad": 0.0})).result(TIMEOUT_S)
        gt = session.snapshot().frame.gt_pose_utm
        target = session.geomap.utm_to_local(gt[:2]) + np.array([4.0, -3.0])
        snapshot = scene.submit_initialise(target, 1.25).result(TIMEOUT_S)
        # Zero spread: every particle sits on the pose, so the estimate is the pose itself.
        np.testing.assert_allclose(snapshot.result.pose_utm[:2], session.geomap.local_to_utm(target), atol=1e-3)
        assert snapshot.result.pose_utm[2] == pytest.approx(1.25, abs=1e-5)
        with pytest.raises(ValueError, match="outside the map"):
            scene.submit_initialise(np.array([1e4, 0.0]), 0.0).result(TIMEOUT_S)
    finally:
        scene.close()


def test_updates_are_throttled_to_the_newest_snapshot(make_session, viser_server):
    session = make_session()
    gt = session.snapshot().frame.gt_pose_utm
    session.submit(Initialise(tuple(float(v) for v in gt))).result(TIMEOUT_S)
    scene = MapScene(viser_server, session, max_rate_hz=2.0)
    try:
        _wait_drawn(scene, session.snapshot().version)
        before = scene.draws
        start = time.monotonic()
        futures = [session.submit(StepForward()) for _ in range(6)]
        last = futures[-1].result(TIMEOUT_S)
        elapsed = time.monotonic() - start
        _wait_drawn(scene, last.version)
        drawn = scene.draws - before
        assert drawn <= 2 + 2.0 * (time.monotonic() - start), (drawn, elapsed)
        assert drawn < 6 or elapsed > 2.5  # six snapshots, fewer draws (unless the steps were slower than 2 Hz)
        assert scene.applied_version == last.version
    finally:
        scene.close()

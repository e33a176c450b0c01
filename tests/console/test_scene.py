"""The map scene: camera math, and `MapScene` drawing a real session into a real viser server, checked on
what raw websocket clients (`bandwidth.ViserReader`, which answer the lag probes like a browser) receive."""

from __future__ import annotations

import contextlib
import io
import math
import time

import numpy as np
import pytest
import viser

from app.console.bandwidth import ViserReader
from app.console.panels import weight_colors
from app.console.scene import (
    MapScene,
    chunk_slices,
    ground_to_screen,
    meters_per_pixel,
    nice_length_m,
    ray_to_ground,
    screen_to_ground,
    top_down_camera,
)
from app.console.commands import Initialise, SetParams, StepForward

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


def test_chunk_slices_cover_a_track_once_and_a_growing_track_changes_only_its_last_chunk():
    for m in range(0, 30):
        lines = chunk_slices(m, 4)
        segments = [(i, i + 1) for part in lines for i in range(part.start, part.stop - 1)]
        assert segments == [(i, i + 1) for i in range(m - 1)]  # every segment once, in order
        points = chunk_slices(m, 4, overlap=0)
        assert [i for part in points for i in range(part.start, part.stop)] == list(range(m))
        grown = chunk_slices(m + 1, 4)
        assert all(a == b for a, b in zip(lines[:-1], grown))  # only the last chunk (or a new one) differs
    with pytest.raises(ValueError):
        chunk_slices(5, 0)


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


@pytest.fixture
def connect():
    """A factory: connect a raw client to a scene's viser server; returns (reader, its `ClientView`)."""
    readers = []

    def make(scene: MapScene, **kwargs):
        before = set(scene.views)
        reader = ViserReader(f"http://127.0.0.1:{scene.server.get_port()}", direct=True, **kwargs).start()
        readers.append(reader)
        client_id = _wait(lambda: next(iter(set(scene.views) - before), None), "the scene to see the client")
        return reader, scene.view(client_id)

    yield make
    for reader in readers:
        reader.stop()


def _wait(probe, what: str, timeout_s: float = TIMEOUT_S, interval_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if value is not None and value is not False:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(interval_s)


def _newest(reader: ViserReader) -> int:
    versions = [r.version for r in reader.received if r.version is not None]
    return max(versions) if versions else -1


def _wait_received(reader: ViserReader, version: int, timeout_s: float = 20.0) -> None:
    _wait(lambda: _newest(reader) >= version, f"the client to receive version {version} (at {_newest(reader)})",
          timeout_s)


def _array(props: dict, key: str, shape: tuple[int, ...]) -> np.ndarray:
    return np.asarray(props[key], dtype=np.float64).reshape(shape)


def _track(reader: ViserReader, key: str) -> np.ndarray:
    """The (K, 2, 3) segments of a track as the client has them: its chunks in order."""
    names = [n for n in reader.node_names() if n.startswith(f"/overlay/tracks/{key}/c")]
    parts = [_array(reader.node(n), "points", (-1, 2, 3)) for n in names if reader.node(n)["visible"]]
    return np.concatenate(parts) if parts else np.zeros((0, 2, 3))


def _start(session, steps: int):
    gt = session.snapshot().frame.gt_pose_utm
    snapshot = session.submit(Initialise(tuple(float(v) for v in gt))).result(TIMEOUT_S)
    for _ in range(steps):
        snapshot = session.submit(StepForward()).result(TIMEOUT_S)
    return snapshot


def test_the_base_layer_covers_the_map_north_up(make_session, viser_server):
    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        geomap = session.geomap
        base = scene.orthophoto.base
        assert scene.orthophoto.pyramid.base_level == 0  # a map this small is its own base layer, no tiles
        np.testing.assert_array_equal(base.image, geomap.full_raster()[0])
        np.testing.assert_allclose([base.render_width, base.render_height],
                                   np.array(geomap.shape[::-1]) * geomap.res_m_per_px)
        west, south, east, north = geomap.bounds_utm - np.r_[geomap.origin_utm, geomap.origin_utm]
        np.testing.assert_allclose(base.position, [(west + east) / 2, (south + north) / 2, 0.0], atol=1e-9)
        np.testing.assert_allclose(base.wxyz, [0.0, 1.0, 0.0, 0.0])  # rows run south
    finally:
        scene.close()


def test_a_browser_receives_particles_estimate_tracks_and_crop(make_session, viser_server, connect):
    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        reader, view = connect(scene)
        snapshot = _start(session, 3)
        _wait_received(reader, snapshot.version)
        origin = session.geomap.origin_utm
        result = snapshot.result
        poses = result.particles.poses.double().numpy()
        log_w = result.particles.log_weights.double().numpy()

        particles = reader.node("/overlay/particles")
        assert particles["visible"]
        np.testing.assert_allclose(_array(particles, "points", (-1, 3))[:, :2], poses[:, :2], atol=1e-4)
        np.testing.assert_array_equal(np.asarray(particles["colors"]).reshape(-1, 3), weight_colors(log_w))
        headings = _array(reader.node("/overlay/particle_headings"), "points", (-1, 2, 3))
        assert len(headings) == min(scene.top_particles, len(poses))
        heaviest = poses[np.argmax(log_w)]
        start, end = headings[-1]  # the heaviest is last
        np.testing.assert_allclose(start[:2], heaviest[:2], atol=1e-4)
        assert math.atan2(*(end - start)[1::-1]) == pytest.approx(heaviest[2], abs=1e-4)

        estimate = result.pose_utm[:2] - origin
        shaft = _array(reader.node("/overlay/estimate_pose"), "points", (-1, 2, 3))[0]
        np.testing.assert_allclose(shaft[0, :2], estimate, atol=1e-3)
        assert math.atan2(*(shaft[1] - shaft[0])[1::-1]) == pytest.approx(result.pose_utm[2], abs=1e-4)
        ring = _array(reader.node("/overlay/estimate_2sigma"), "points", (-1, 2, 3))[:, 0, :2] - estimate
        mahalanobis = np.einsum("ni,ij,nj->n", ring, np.linalg.inv(result.covariance[:2, :2]), ring)
        np.testing.assert_allclose(mahalanobis, 4.0, rtol=1e-3)  # the 2σ ellipse

        history = snapshot.history
        for key, utm in (("estimate", history.est_utm), ("ground_truth", history.gt_utm)):
            segments = _track(reader, key)
            assert len(segments) == len(history) - 1
            np.testing.assert_allclose(segments[:, 0, :2], utm[:-1, :2] - origin, atol=1e-3)
            np.testing.assert_allclose(segments[-1, 1, :2], utm[-1, :2] - origin, atol=1e-3)
        fixes = np.isfinite(history.gps_utm).all(axis=1).sum()
        gps = [n for n in reader.node_names() if n.startswith("/overlay/tracks/gps/c")]
        assert fixes > 0 and sum(len(reader.node(n)["points"]) // 3 for n in gps) == fixes

        crop = snapshot.aerial.crop
        corners = _array(reader.node("/overlay/crop"), "points", (-1, 2, 3))[:, 0, :2]
        side = crop.size_px * crop.res_m_per_px
        np.testing.assert_allclose(corners.max(axis=0) - corners.min(axis=0), [side, side], atol=1e-3)
        np.testing.assert_allclose(corners.mean(axis=0), crop.center_local_xy, atol=1e-3)
        assert view.drawn_version == snapshot.version and view.link.probes >= 1 and not view.link.degraded
    finally:
        scene.close()


def test_a_growing_track_resends_only_its_last_chunk(make_session, viser_server, connect):
    session = make_session()
    scene = MapScene(viser_server, session, track_chunk_frames=4)
    try:
        reader, _ = connect(scene)
        snapshot = _start(session, 0)
        _wait_received(reader, snapshot.version)
        sizes = []
        for _ in range(10):
            snapshot = session.submit(StepForward()).result(TIMEOUT_S)
            _wait_received(reader, snapshot.version)
            frame = next(r for r in reversed(reader.received) if r.version == snapshot.version)
            chunks = {n for n in frame.nodes if n.startswith("/overlay/tracks/estimate/c")}
            last = (len(snapshot.history) - 2) // 4  # the chunk of the newest segment
            assert chunks == {f"/overlay/tracks/estimate/c{last:05d}"}, (len(snapshot.history), chunks)
            sizes.append(frame.nbytes)
        assert max(sizes[5:]) < 1.5 * min(sizes[:5])  # an update does not grow with the track
        assert len(_track(reader, "estimate")) == len(snapshot.history) - 1
    finally:
        scene.close()


def test_layers_and_rates_are_per_browser_and_hidden_layers_are_not_sent(make_session, viser_server, connect):
    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        a, view_a = connect(scene)
        b, view_b = connect(scene)
        first = _start(session, 1)
        _wait_received(a, first.version)
        _wait_received(b, first.version)
        scene.set_view(view_b.client.client_id, layers={"particles": False, "estimate_track": False})
        snapshot = session.submit(StepForward()).result(TIMEOUT_S)
        _wait_received(a, snapshot.version)
        _wait_received(b, snapshot.version)
        new_points = snapshot.result.particles.poses.double().numpy()[:, :2]
        shown = _array(a.node("/overlay/particles"), "points", (-1, 3))[:, :2]
        np.testing.assert_allclose(shown, new_points, atol=1e-4)
        hidden = b.node("/overlay/particles")
        assert a.node("/overlay/particles")["visible"] and not hidden["visible"]
        assert not np.allclose(_array(hidden, "points", (-1, 3))[:, :2], new_points, atol=1e-4)  # never sent
        assert not b.node("/overlay/tracks/estimate")["visible"] and b.node("/overlay/tracks/ground_truth")["visible"]
        assert view_a.layers["particles"] and not view_b.layers["particles"]
        assert view_b.gui["layer_particles"].value is False  # its View folder shows the change

        with pytest.raises(KeyError, match="unknown layers"):
            scene.set_view(view_a.client.client_id, layers={"trees": True})
        with pytest.raises(ValueError, match="max_rate_hz"):
            scene.set_view(view_a.client.client_id, max_rate_hz=0.0)
        with pytest.raises(KeyError, match="no browser"):
            scene.set_view(12345, follow=True)
    finally:
        scene.close()


def test_updates_are_throttled_to_the_newest_snapshot(make_session, viser_server, connect):
    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        reader, view = connect(scene)
        snapshot = _start(session, 0)
        _wait_received(reader, snapshot.version)
        scene.set_view(view.client.client_id, max_rate_hz=2.0)
        time.sleep(0.6)  # let the change itself go out
        before = view.draws
        start = time.monotonic()
        futures = [session.submit(StepForward()) for _ in range(6)]
        last = futures[-1].result(TIMEOUT_S)
        elapsed = time.monotonic() - start
        _wait_received(reader, last.version)
        drawn = view.draws - before
        assert drawn <= 2 + 2.0 * (time.monotonic() - start), (drawn, elapsed)
        assert drawn < 6 or elapsed > 2.5  # six snapshots, fewer updates (unless the steps were slower than 2 Hz)
        assert view.drawn_version == last.version
    finally:
        scene.close()


def test_a_slow_browser_gets_fewer_newer_updates_and_does_not_hold_up_a_fast_one(make_session, viser_server, connect):
    session = make_session()
    scene = MapScene(viser_server, session, default_rate_hz=10.0)
    try:
        fast, fast_view = connect(scene)
        slow, slow_view = connect(scene, read_interval_s=1.0)  # takes one message a second
        snapshot = _start(session, 0)
        start = time.monotonic()
        for _ in range(12):
            snapshot = session.submit(StepForward()).result(TIMEOUT_S)
            time.sleep(0.15)
        elapsed = time.monotonic() - start
        _wait_received(fast, snapshot.version, timeout_s=5.0)
        assert time.monotonic() - start < elapsed + 2.0  # the fast one is not held up by the slow one
        # The slow one reads the newest state within a few of its reads: no backlog builds up.
        _wait_received(slow, snapshot.version, timeout_s=6.0)
        fast_updates = len({r.version for r in fast.received if r.version is not None})
        slow_updates = len({r.version for r in slow.received if r.version is not None})
        assert slow_updates < fast_updates / 2, (slow_updates, fast_updates)
        assert slow_view.link.degraded and not fast_view.link.degraded
        assert slow_view.link.rtt_s > 0.5 > fast_view.link.rtt_s
        status = next(v for k, v in slow.gui.items() if "data-bevpf-version" in str(v.get("content", "")))
        assert "link degraded" in status["content"]
    finally:
        scene.close()


def test_a_browser_that_never_answers_gets_one_update_per_probe_timeout(make_session, viser_server, connect):
    session = make_session()
    scene = MapScene(viser_server, session, probe_timeout_s=0.5)
    try:
        reader, view = connect(scene, answer_probes=False)
        snapshot = _start(session, 4)
        _wait_received(reader, snapshot.version, timeout_s=5.0)  # it still gets the newest state …
        _wait(lambda: view.link.timeouts >= 1 and view.link.degraded, "the timeouts to mark the link degraded", 5.0)
        assert view.draws <= 2 + (time.monotonic() - view.draw_times[0]) / 0.5  # … once per timeout at most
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


def test_a_box_dragged_on_the_map_runs_a_global_search_on_its_utm_corners(make_session, viser_server):
    import asyncio
    from types import SimpleNamespace

    from app.console.scene import scene_of
    from app.console.commands import GlobalLocalise

    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        assert scene_of(session) is scene
        sent, submit = [], session.submit
        session.submit = lambda command: (sent.append(command), submit(command))[1]  # a spy on the commands
        scene.arm_pose_tool(True)
        scene.arm_box_tool(True)  # one tool at a time
        assert scene.box_tool_armed and not scene.pose_tool_armed
        assert scene.orthophoto._drag == scene._on_box_drag

        gt = session.geomap.utm_to_local(session.snapshot().frame.gt_pose_utm[:2])
        a, b = gt + np.array([-15.0, 12.0]), gt + np.array([18.0, -10.0])
        camera = SimpleNamespace(position=np.array([gt[0], gt[1] - 0.01, 150.0]))
        client = SimpleNamespace(camera=camera, add_notification=lambda *args, **kwargs: None)

        def drag(phase: str, end: np.ndarray):
            return SimpleNamespace(phase=phase, client=client, start_position=np.r_[a, 0.0], end_position=np.r_[end, 0.0])

        asyncio.run(scene._on_box_drag(drag("start", a)))
        asyncio.run(scene._on_box_drag(drag("update", (a + b) / 2)))
        assert scene._preview.visible and not sent  # a preview rectangle, nothing submitted yet
        asyncio.run(scene._on_box_drag(drag("end", b)))
        assert not scene.box_tool_armed and scene.orthophoto._drag is None
        (command,) = sent
        assert isinstance(command, GlobalLocalise) and command.region.kind == "box"
        utm_a, utm_b = session.geomap.local_to_utm(a), session.geomap.local_to_utm(b)
        np.testing.assert_allclose(command.region.lo_xy, np.minimum(utm_a, utm_b), atol=1e-6)
        np.testing.assert_allclose(command.region.hi_xy, np.maximum(utm_a, utm_b), atol=1e-6)
        _wait(lambda: session.snapshot().result is not None, "the box search", TIMEOUT_S)
        pose = session.snapshot().result.pose_utm
        assert command.region.lo_xy[0] - 5 <= pose[0] <= command.region.hi_xy[0] + 5
        _wait(lambda: not scene._preview.visible, "the preview to go")
        assert scene.submit_box_search(a, a) is None  # zero area: refused before the session
    finally:
        scene.close()
    assert scene_of(session) is None

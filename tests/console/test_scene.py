"""The map scene: camera math, the update schedule and the client-fault log on injected clocks, and
`MapScene` drawing a real session into a real viser server, checked on what raw websocket clients
(`app.console_probe.ViserReader`, which answer the lag probes like a browser) receive (real time, generous
timeouts, no speed assertions)."""

from __future__ import annotations

import contextlib
import io
import logging
import math
import time

import numpy as np
import pytest
import viser

from app.console.bandwidth import LinkMonitor
from app.console.client_faults import ClientFaults
from app.console.commands import Initialise, SetParams, StepForward
from app.console.panels import weight_colors
from app.console.scene import MapScene
from app.console.scene_geometry import (
    chunk_slices,
    ground_to_screen,
    meters_per_pixel,
    nice_length_m,
    ray_to_ground,
    screen_to_ground,
    top_down_camera,
)
from app.console.scene_views import IDLE_PROBE_S, ClientView, schedule
from app.console_probe import ViserReader, encode_viser_message

from .conftest import poll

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


def _wait(probe, what: str, timeout_s: float = TIMEOUT_S):
    return poll(probe, what, timeout_s, interval_s=0.02)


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


def _views(count: int, rate_hz: float) -> list[ClientView]:
    """Views for the schedule alone (it reads their state, never their client or nodes)."""
    return [ClientView(None, LinkMonitor(), None, max_rate_hz=rate_hz) for _ in range(count)]


def test_the_schedule_sends_the_newest_snapshot_at_most_at_each_browsers_rate_and_waits_for_its_probe():
    fast, slow, silent = _views(3, 2.0)
    answer_after = {id(fast): 0.02, id(slow): 1.0, id(silent): math.inf}  # its probe's round trip
    sent: dict[int, list[tuple[float, int]]] = {id(v): [] for v in (fast, slow, silent)}
    answers: dict[int, float] = {}
    version = 0
    for step in range(600):  # 6 s on a fake clock; a new snapshot every 50 ms for the first 3 s
        now = step * 0.01
        if step % 5 == 0 and now < 3.0:
            version += 1
        for view in (fast, slow, silent):
            if id(view) in answers and answers[id(view)] <= now:  # what the probe thread does on an answer
                view.link.record(answer_after[id(view)])
                view.in_flight = False
                view.last_probe = answers.pop(id(view))
        draws, probes, _ = schedule([fast, slow, silent], version, now)
        assert not probes  # none is idle: each has a newer snapshot until the end
        for view in draws:
            sent[id(view)].append((now, version))
            view.drawn_version = version
            answers[id(view)] = now + answer_after[id(view)]
    times = np.array([t for t, _ in sent[id(fast)]])
    assert np.diff(times).min() >= 0.5 - 1e-9  # at most its 2 updates a second …
    assert len(times) >= 7 and sent[id(fast)][-1][1] == version  # … the newest each time, the last one too
    assert len(sent[id(slow)]) < len(times) and sent[id(slow)][-1][1] == version  # fewer, newer
    slow_times = np.array([t for t, _ in sent[id(slow)]])
    assert np.diff(slow_times).min() >= 1.0 - 1e-9  # each after the previous one's answer …
    assert slow_times[-1] - slow_times[-2] >= 2.0 - 1e-9  # … and, once its round trip is known, twice that apart
    assert len(sent[id(silent)]) == 1  # nothing more until its probe answers (or times out)


def test_an_idle_browser_is_probed_every_few_seconds():
    (view,) = _views(1, 5.0)
    view.dirty, view.drawn_version, view.last_probe = False, 7, 100.0
    assert schedule([view], 7, 100.0 + IDLE_PROBE_S - 0.01) == ([], [], pytest.approx(0.01))
    assert schedule([view], 7, 100.0 + IDLE_PROBE_S) == ([], [view], None) and view.in_flight


def test_updates_follow_the_newest_snapshot_one_per_answered_probe(make_session, viser_server, connect):
    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        reader, view = connect(scene)
        snapshot = _start(session, 0)
        _wait_received(reader, snapshot.version)
        scene.set_view(view.client.client_id, max_rate_hz=2.0)
        _wait(lambda: not view.in_flight and not view.dirty, "the change itself to go out")
        before = view.draws, view.link.probes
        futures = [session.submit(StepForward()) for _ in range(6)]
        last = futures[-1].result(TIMEOUT_S)
        _wait_received(reader, last.version)
        drawn, probes = view.draws - before[0], view.link.probes - before[1]
        assert drawn <= probes + 1, (drawn, probes)  # each update waited for the previous one's probe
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
        for _ in range(12):
            snapshot = session.submit(StepForward()).result(TIMEOUT_S)
            time.sleep(0.15)  # pacing the steps (a player), not a measurement
        _wait_received(fast, snapshot.version)
        # The slow one reads the newest state too: no backlog it would have to work through first.
        _wait_received(slow, snapshot.version)
        fast_updates = len({r.version for r in fast.received if r.version is not None})
        slow_updates = len({r.version for r in slow.received if r.version is not None})
        assert slow_updates < fast_updates / 2, (slow_updates, fast_updates)
        assert slow_view.link.degraded and not fast_view.link.degraded
        assert slow_view.link.rtt_s > fast_view.link.rtt_s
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
        _wait_received(reader, snapshot.version)  # it still gets the newest state …
        _wait(lambda: view.link.timeouts >= 1 and view.link.degraded, "the timeouts to mark the link degraded")
        draws = view.draws
        assert draws <= view.link.probes + 1  # … one update per timed-out probe at most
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

    from app.console.commands import GlobalLocalise
    from app.console.scene import scene_of

    session = make_session()
    scene = MapScene(viser_server, session)
    try:
        assert scene_of(session) is scene
        sent, submit = [], session.submit
        session.submit = lambda command: (sent.append(command), submit(command))[1]  # a spy on the commands
        scene.arm_pose_tool(True)
        scene.arm_box_tool(True)  # one tool at a time
        assert scene.box_tool_armed and not scene.pose_tool_armed
        assert scene.orthophoto._drag == scene.tools.on_box_drag

        gt = session.geomap.utm_to_local(session.snapshot().frame.gt_pose_utm[:2])
        a, b = gt + np.array([-15.0, 12.0]), gt + np.array([18.0, -10.0])
        camera = SimpleNamespace(position=np.array([gt[0], gt[1] - 0.01, 150.0]))
        client = SimpleNamespace(camera=camera, add_notification=lambda *args, **kwargs: None)

        def drag(phase: str, end: np.ndarray):
            return SimpleNamespace(phase=phase, client=client, start_position=np.r_[a, 0.0], end_position=np.r_[end, 0.0])

        asyncio.run(scene.tools.on_box_drag(drag("start", a)))
        asyncio.run(scene.tools.on_box_drag(drag("update", (a + b) / 2)))
        assert scene.tools.preview.visible and not sent  # a preview rectangle, nothing submitted yet
        asyncio.run(scene.tools.on_box_drag(drag("end", b)))
        assert not scene.box_tool_armed and scene.orthophoto._drag is None
        (command,) = sent
        assert isinstance(command, GlobalLocalise) and command.region.kind == "box"
        utm_a, utm_b = session.geomap.local_to_utm(a), session.geomap.local_to_utm(b)
        np.testing.assert_allclose(command.region.lo_xy, np.minimum(utm_a, utm_b), atol=1e-6)
        np.testing.assert_allclose(command.region.hi_xy, np.maximum(utm_a, utm_b), atol=1e-6)
        _wait(lambda: session.snapshot().result is not None, "the box search", TIMEOUT_S)
        pose = session.snapshot().result.pose_utm
        assert command.region.lo_xy[0] - 5 <= pose[0] <= command.region.hi_xy[0] + 5
        _wait(lambda: not scene.tools.preview.visible, "the preview to go")
        assert scene.submit_box_search(a, a) is None  # zero area: refused before the session
    finally:
        scene.close()
    assert scene_of(session) is None


# ------------------------------------------------------------------------------------------ client faults


class _FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_client_faults_log_a_bounded_number_of_lines_per_kind_and_interval(caplog):
    clock = _FakeClock()
    faults = ClientFaults(logging.getLogger("test.client_faults"), lines_per_interval=3, interval_s=10.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="test.client_faults"):
        written = [faults.report("camera", "browser %d: fov = %r", 7, math.nan) for _ in range(500)]
        faults.report("widget", "x" * 10_000)
        assert sum(written) == 3 and len(caplog.records) == 4  # 3 camera lines, 1 widget line
        assert caplog.records[0].getMessage() == "client fault (camera): browser 7: fov = nan"
        assert len(caplog.records[-1].getMessage()) < 400  # a client's long text is cut
        clock.now += 10.0  # the next interval: a summary of the suppressed, then lines again
        assert faults.report("camera", "again")
        assert "497 more not logged in the last 10 s (501 in all)" in caplog.records[-2].getMessage()
        assert faults.counts == {"camera": 501, "widget": 1}
        faults.report("camera", "later")
        faults.report("camera", "later")
        faults.report("camera", "suppressed")
        faults.flush()
        assert caplog.records[-1].getMessage().startswith("client fault (camera): 1 more not logged")
    with pytest.raises(ValueError, match="lines_per_interval"):
        ClientFaults(logging.getLogger("test.client_faults"), lines_per_interval=0)


_GOOD_CAMERA = {
    "type": "ViewerCameraMessage", "wxyz": (0.0, 1.0, 0.0, 0.0), "position": (0.0, 0.0, 300.0), "fov": 1.0,
    "near": 1.0, "far": 1e4, "image_height": 720, "image_width": 1280, "look_at": (0.0, 0.0, 0.0),
    "up_direction": (0.0, 0.0, 1.0),
}


class _CameraSender(ViserReader):
    """A raw map-view client that can also send camera messages of its own making."""

    def _on_open(self, ws) -> None:
        super()._on_open(ws)
        self.ws = ws

    def send_camera(self, **fields) -> None:
        self.ws.send(encode_viser_message({**_GOOD_CAMERA, **fields}))


def test_camera_messages_with_bad_numbers_are_counted_client_faults_and_the_view_keeps_working(
        make_session, viser_server, connect, caplog, capfd):
    session = make_session()
    clock = _FakeClock()  # one interval for the whole test: no summaries in between
    faults = ClientFaults(logging.getLogger("app.console.scene"), lines_per_interval=5, interval_s=60.0, clock=clock)
    scene = MapScene(viser_server, session, faults=faults)
    readers = []
    try:
        reader = _CameraSender(f"http://127.0.0.1:{scene.server.get_port()}", direct=True).start()
        readers.append(reader)
        view = _wait(lambda: next(iter(scene.views.values()), None), "the scene to see the client")
        reader.send_camera()  # its first report counted by the view (the one on connecting came before it)
        _wait(lambda: math.isfinite(view.m_per_px), "the first camera report")
        bad = [{"fov": math.nan}, {"fov": math.inf}, {"fov": -math.inf}, {"position": (math.nan, 0.0, 300.0)},
               {"look_at": (0.0, 0.0, 300.0)}, {"image_width": 0}, {"wxyz": (0.0, 0.0, 0.0, 0.0)}]
        with caplog.at_level(logging.DEBUG):
            for i in range(1000):
                reader.send_camera(**bad[0 if i % 2 else i // 2 % len(bad)])
            # Then a good camera: the view judges one browser's messages in order, so once it has its scale
            # every bad one before it has been judged. (Viser may hand a burst of camera states over as fewer
            # updates, and the camera it announces on connecting may be judged among them: count a range.)
            reader.send_camera(position=(0.0, -0.03, 150.0))
            expected = meters_per_pixel(150.0, 1.0, 720)
            _wait(lambda: view.m_per_px == pytest.approx(expected, rel=1e-3), "the good camera to count")
            lines = [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert set(faults.counts) == {"camera"} and 100 <= faults.counts["camera"] <= 1001, faults.counts
        assert len(lines) <= 5, [r.getMessage() for r in lines]  # bounded: 5 lines, the rest counted
        assert "Traceback" not in capfd.readouterr().err  # no exception escaped to viser's thread pool

        # The view keeps working: updates still arrive.
        snapshot = _start(session, 1)
        _wait_received(reader, snapshot.version)
        assert view.drawn_version == snapshot.version
    finally:
        for reader in readers:
            reader.stop()
        scene.close()

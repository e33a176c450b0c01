"""The ingest end to end: a real uvicorn server on loopback with the router, the real client, a real
bag from a generated world; refusals named without losing the connection; latest-wins drops; auth;
the robot-side outbox; replay pacing."""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from bevpf_core.data import FrameList, open_log
from bevpf_core.live import FrameAssembler, IngestClient, IngestConnectionError, LiveLog, replay_log
from bevpf_core.live.client import OdometryStream, Outbox, ReplayStreams, read_bag_streams
from bevpf_core.live.schema import IngestMessage, OdometryHeader, RgbHeader, encode_message

from .conftest import make_frame


def test_replaying_a_bag_delivers_its_frames_through_the_server(live_bag, ingest_server):
    log = open_log(live_bag)
    assembler = FrameAssembler(utm_epsg=32617)
    live = LiveLog(assembler.slot)
    taken = []

    def pipeline():
        while live.wait_for(len(live), timeout=3.0):
            taken.append(live[len(live) - 1])

    consumer = threading.Thread(target=pipeline)
    consumer.start()
    with ingest_server(assembler) as url, IngestClient(url) as client:
        assert client.welcome.max_message_bytes == 4 << 20
        report = replay_log(log, client, rate=10.0, progress=False, streams=read_bag_streams(live_bag))
    while assembler.slot.pending:  # let the pipeline take the last frame, then stop it
        time.sleep(0.01)
    live.close()
    consumer.join(timeout=10.0)

    n = len(log)
    assert report.frames == n == 22 and report.gps_messages == n and report.odometry_messages == n
    assert report.messages == 4 * n + 1  # + one camera info
    assert 0.5 * 10.0 < report.rate_achieved <= 10.0 * 1.02
    status = report.status
    assert status.received == report.messages + 1 and status.rejected == {}
    a = status.assembler
    assert a["frames_emitted"] == n and a["pending"] == 0 and a["rejected"] == {}
    # The status was read when the last message had been received: the assembler may still have been putting
    # the last frame in the slot then. Once the pipeline stopped, every frame was taken or dropped.
    slot = assembler.slot
    assert slot.taken + slot.dropped == n and len(taken) == slot.taken >= n // 2

    stamps = log.timestamps_s
    for frame in taken:
        i = int(np.argmin(np.abs(stamps - frame.timestamp_s)))
        want = log[i]
        assert abs(frame.timestamp_s - want.timestamp_s) < 1e-6
        np.testing.assert_allclose(frame.odom_pose, want.odom_pose, atol=1e-9)
        np.testing.assert_allclose(frame.depth_m, want.depth_m, atol=0.0006)  # mm PNG
        assert np.abs(frame.rgb.astype(int) - want.rgb).mean() < 6.0  # JPEG of a JPEG
        np.testing.assert_array_equal(frame.K, want.K)
        np.testing.assert_allclose(frame.T_robot_camera, want.T_robot_camera, atol=1e-12)
        np.testing.assert_allclose(frame.gps.xy_utm, want.gps.xy_utm, atol=1e-3)
    log.close()


def test_bad_messages_are_refused_by_name_and_the_connection_goes_on(ingest_server):
    assembler = FrameAssembler()
    t = 1_692_090_000 * 10**9
    frame = make_frame(0.0)
    with ingest_server(assembler) as url, IngestClient(url) as client:
        client.send_camera_info(t, frame.K, 96, 72, T_robot_camera=frame.T_robot_camera)
        client.send_raw(b"\x00\x01")  # framing
        client.send_raw(encode_message(RgbHeader(stamp_ns=t, encoding="jpeg"), b"\xff\xd8\xff\xe0" + bytes(100)))
        client.send_raw(json.dumps({"v": 1, "type": "odometry", "stamp_ns": t, "x": float("nan"), "y": 0, "yaw": 0}))
        client.send_raw(json.dumps({"v": 2, "type": "odometry"}))
        client.send_raw(json.dumps({"v": 1, "type": "lidar"}))
        client.send_depth(t, np.full((72, 96), np.nan, np.float32), encoding="float32")
        client.send_odometry(t, 0.0, 0.0, 0.0)
        client.send_odometry(t - 10**9, 0.0, 0.0, 0.0)  # backwards
        # ... and good frames still assemble on the same connection.
        client.send_odometry(t + 10**8, 0.1, 0.0, 0.0)
        client.send_rgb(t + 5 * 10**7, frame.rgb)
        client.send_depth(t + 5 * 10**7, frame.depth_m)
        status = client.status()
    assert status.rejected == {
        "message.truncated": 1, "rgb.corrupt": 1, "odometry.invalid": 1, "message.unsupported_version": 1,
        "message.unknown_type": 1, "depth.empty": 1, "odometry.stamp_not_increasing": 1,
    }
    assert status.last_rejection["reason"] == "odometry.stamp_not_increasing"
    assert status.assembler["frames_emitted"] == 1 and status.received == 13
    assert assembler.slot.take(timeout=0).odom_pose[0] == pytest.approx(0.05)


def test_the_server_reports_refusals_unasked_at_most_once_per_interval(ingest_server):
    with ingest_server(FrameAssembler(), status_interval_s=0.0) as url, IngestClient(url) as client:
        client.send_raw(b"\x00")
        client.status()  # the unsolicited status of the refusal came first
        client.send_odometry(1, 0, 0, 0)
        assert client.last_status.rejected == {"message.truncated": 1}


def test_frames_the_pipeline_does_not_take_are_dropped_latest_wins(ingest_server):
    assembler = FrameAssembler()
    frames = [make_frame(100.0 + 0.1 * k, (0.1 * k, 0, 0), seed=k) for k in range(6)]
    with ingest_server(assembler) as url, IngestClient(url) as client:
        replay_log(FrameList(frames), client, rate=math.inf, progress=False)
        status = client.status()
    assert status.assembler["frames_emitted"] == 6 and status.assembler["frames_dropped"] == 5
    last = assembler.slot.take(timeout=0)
    assert last.timestamp_s == pytest.approx(frames[-1].timestamp_s) and last.odom_pose[0] == pytest.approx(0.5)


def test_the_message_size_limit_refuses_without_closing(ingest_server):
    with ingest_server(FrameAssembler(), max_message_bytes=1000) as url:
        with connect(url, max_size=2**20) as ws:
            welcome = json.loads(ws.recv(timeout=5))
            assert welcome["type"] == "welcome" and welcome["max_message_bytes"] == 1000
            ws.send(bytes(5000))
            ws.send(json.dumps({"v": 1, "type": "status_request", "seq": 9}))
            status = json.loads(ws.recv(timeout=5))
            while status.get("seq") != 9:
                status = json.loads(ws.recv(timeout=5))
            assert status["rejected"] == {"message.too_large": 1}
        with IngestClient(url) as client, pytest.raises(ValueError, match="max_message_bytes = 1000"):
            client.send_rgb(0, np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8), encoding="png")


def test_authorisation_refuses_before_accepting(ingest_server):
    def by_token(websocket):
        return websocket.headers.get("authorization") == "Bearer secret"

    async def async_by_token(websocket):
        await asyncio.sleep(0)
        return by_token(websocket)

    for check in (by_token, async_by_token):
        with ingest_server(FrameAssembler(), authorize=check) as url:
            with pytest.raises(IngestConnectionError, match="HTTP 403.*token"):
                IngestClient(url)
            with pytest.raises(IngestConnectionError, match="HTTP 403"):
                IngestClient(url, token="wrong")
            with IngestClient(url, token="secret") as client:
                assert client.status().received == 1


def test_connection_errors_name_the_url():
    with pytest.raises(IngestConnectionError, match="ws://127.0.0.1:9/api/ingest: cannot connect"):
        IngestClient("ws://127.0.0.1:9/api/ingest", open_timeout=2.0)
    with pytest.raises(IngestConnectionError, match="not a websocket URL"):
        IngestClient("http://localhost/api/ingest")


def test_a_callable_sink_gets_parsed_messages_and_may_fail(ingest_server):
    got: list[IngestMessage] = []

    def sink(message):
        if message.type == "gps":
            raise RuntimeError("no GPS wanted")
        got.append(message)

    with ingest_server(sink) as url, IngestClient(url) as client:
        client.send_odometry(5, 1.0, 2.0, 0.5)
        client.send_gps(6, 40.0, -79.0)
        client.send_raw(b"\x00")
        client.send_rgb(7, np.zeros((8, 8, 3), np.uint8))
        status = client.status()
    assert [m.type for m in got] == ["odometry", "rgb"] and got[0].header.x == 1.0
    assert got[1].payload.startswith(b"\xff\xd8")
    assert status.rejected == {"sink.error": 1, "message.truncated": 1} and status.assembler is None
    assert status.last_rejection["reason"] == "message.truncated"


def test_the_outbox_keeps_stream_order_and_the_latest_images():
    box = Outbox(max_images=2)

    def img(kind, t):
        return IngestMessage(RgbHeader(stamp_ns=t, encoding="jpeg"), b"x") if kind == "rgb" else \
            IngestMessage(OdometryHeader(stamp_ns=t, x=0, y=0, yaw=0))

    for t in range(5):
        box.put(img("rgb", t))
        box.put(img("odometry", t))
    assert len(box) == 7 and box.dropped == {"rgb": 3}
    out = [box.get(timeout=0) for _ in range(7)]
    assert [(m.type, m.header.stamp_ns) for m in out] == [("odometry", t) for t in range(5)] + [("rgb", 3), ("rgb", 4)]
    assert box.get(timeout=0.01) is None
    box.put(img("rgb", 9))
    box.clear_images()
    assert len(box) == 0 and box.dropped == {"rgb": 4}


class _Timed(IngestClient):
    """The real client, recording the (fake) clock at each message sent."""

    def __init__(self, url, clock):
        super().__init__(url)
        self.clock, self.sent_at = clock, []

    def send_raw(self, data):
        self.sent_at.append((self.clock.now, data))
        super().send_raw(data)


class _FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.now += seconds


def test_replay_paces_messages_at_the_rate_and_sends_denser_odometry(ingest_server):
    frames = [make_frame(50.0 + 0.5 * k, (0.5 * k, 0.0, 0.0), seed=k) for k in range(4)]  # 2 Hz
    stamps = 50.0 + 0.05 * np.arange(32)  # 20 Hz odometry over 50.0–51.55 s
    dense = OdometryStream((stamps * 1e9).round().astype(np.int64), np.stack([stamps - 50.0, 0 * stamps,
                                                                              0 * stamps], axis=1))
    clock = _FakeClock()
    assembler = FrameAssembler()
    with ingest_server(assembler) as url:
        client = _Timed(url, clock)
        report = replay_log(FrameList(frames), client, rate=2.0, progress=False, streams=ReplayStreams(dense),
                            clock=clock, sleep=clock.sleep)
        client.close()
    assert report.odometry_messages == 32 and report.frames == 4 and report.max_lag_s == 0.0
    assert report.log_duration_s == pytest.approx(1.55)
    assert report.wall_s == pytest.approx(1.55 / 2.0) and report.rate_achieved == pytest.approx(2.0)
    for at, data in client.sent_at:
        if isinstance(data, str) and '"odometry"' in data:
            t_s = json.loads(data)["stamp_ns"] / 1e9
            assert at - 1000.0 == pytest.approx((t_s - 50.0) / 2.0, abs=1e-6)
    s = report.status.assembler
    assert s["accepted"]["odometry"] == 32 and s["frames_emitted"] == 4 and s["rejected"] == {}
    np.testing.assert_allclose(assembler.slot.take(timeout=0).odom_pose, [1.5, 0.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="rate must be > 0"):
        replay_log(FrameList(frames), client, rate=0.0)


def test_the_status_endpoint_serves_the_assembler_counters_behind_the_same_check(ingest_server):
    import httpx

    assembler = FrameAssembler()

    def by_token(connection):
        return connection.headers.get("authorization") == "Bearer secret"

    with ingest_server(assembler, authorize=by_token) as url:
        http = url.replace("ws://", "http://") + "/status"
        assert httpx.get(http).status_code == 403
        with IngestClient(url, token="secret") as client:
            client.send_raw(b"\x00")
            client.send_odometry(1, 0.0, 0.0, 0.0)
            client.status()
        body = httpx.get(http, headers={"Authorization": "Bearer secret"}).json()
    assert body["received"] == {"unknown": 1, "odometry": 1} and body["rejected"] == {"message.truncated": 1}
    assert body["frames_dropped"] == 0 and body["recent_rejections"][0]["reason"] == "message.truncated"

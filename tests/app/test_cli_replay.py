"""`bevpf replay`: a bag streamed to a live console's ingest endpoint (a real uvicorn server on
loopback); one-line argument and connection errors."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from app import cli
from bevpf_core.data import FrameList, GpsFix, write_bag
from bevpf_core.data.frame import Frame
from bevpf_core.live import FrameAssembler

K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
T_ROBOT_CAMERA = np.array([[0.0, 0.0, 1.0, 0.3], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.2], [0, 0, 0, 1.0]])


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """A 6-frame ROS 2 mcap bag at 4 Hz (RGB, depth in mm, odometry, GPS, tf_static, camera info)."""
    rng = np.random.default_rng(0)
    frames = []
    for k in range(6):
        frames.append(Frame(
            timestamp_s=1_700_000_000.0 + 0.25 * k,
            rgb=rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
            depth_m=np.full((48, 64), 4.0 + 0.1 * k, np.float32),
            K=K, T_robot_camera=T_ROBOT_CAMERA,
            odom_pose=np.array([0.5 * k, 0.0, 0.0]),
            gt_pose_utm=np.array([603100.0 + 0.5 * k, 4478900.0, 0.0]),
            gps=GpsFix(np.array([603100.0 + 0.5 * k, 4478900.0]), np.eye(2) * 4.0, 32617),
        ))
    path = tmp_path_factory.mktemp("replay") / "run1"
    return write_bag(FrameList(frames, {"utm_epsg": 32617}), path, progress=False)


@pytest.fixture
def console():
    """A loopback server with the ingest router over a fresh assembler: yields (url, assembler)."""
    import uvicorn
    from fastapi import FastAPI

    from app.console.ingest import ingest_router

    assembler = FrameAssembler(utm_epsg=32617)
    app = FastAPI()
    app.include_router(ingest_router(assembler, max_message_bytes=1 << 20))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, ws="websockets-sansio",
                                           log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        assert thread.is_alive(), "uvicorn did not start"
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    yield f"ws://127.0.0.1:{port}/api/ingest", assembler
    server.should_exit = True
    thread.join(timeout=10.0)


def test_replay_streams_the_bag_and_prints_the_consoles_counters(bag, console, capsys):
    url, assembler = console
    start = time.monotonic()
    assert cli.main(["replay", "--log", str(bag), "--url", url, "--rate", "2", "--quiet"]) == 0
    wall = time.monotonic() - start
    out = capsys.readouterr().out
    assert "sent 6 frames, 6 odometry, 6 GPS (25 messages" in out
    assert "console: 26 messages received, refused: none" in out
    assert "console: 6 frames assembled, 5 dropped (latest wins), 0 messages pending" in out
    assert wall >= 1.25 / 2  # 1.25 s of log at twice real time
    frame = assembler.slot.take(timeout=0)
    np.testing.assert_allclose(frame.odom_pose, [2.5, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(frame.depth_m, 4.5, atol=0.0006)
    np.testing.assert_allclose(frame.gps.xy_utm, [603102.5, 4478900.0], atol=1e-3)
    np.testing.assert_array_equal(frame.K, K)


def test_a_frame_range_and_as_fast_as_possible(bag, console, capsys):
    url, assembler = console
    assert cli.main(["replay", "--log", str(bag), "--url", url, "--rate", "inf", "--frames", "2:4", "--quiet"]) == 0
    assert "sent 2 frames" in capsys.readouterr().out
    assert assembler.stats().frames_emitted == 2


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--rate", "0"], "--rate 0.0: must be > 0"),
        (["--rate", "nan"], "--rate nan: must be > 0"),
        (["--jpeg-quality", "0"], "--jpeg-quality 0"),
        (["--frames", "x"], "--frames 'x'"),
        (["--source", "nope"], "--source 'nope': not found"),
    ],
)
def test_argument_errors_are_one_line_and_name_the_argument(bag, extra, message, capsys):
    assert cli.main(["replay", "--log", str(bag), "--url", "ws://127.0.0.1:9/api/ingest", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bevpf replay: error: ") and message in err and err.count("\n") == 1


def test_missing_log_and_unreachable_console(bag, tmp_path, capsys):
    assert cli.main(["replay", "--log", str(tmp_path / "none"), "--url", "ws://127.0.0.1:9/api/ingest"]) == 2
    assert "no such recording" in capsys.readouterr().err
    assert cli.main(["replay", "--log", str(bag), "--url", "ws://127.0.0.1:9/api/ingest", "--quiet"]) == 2
    assert "ws://127.0.0.1:9/api/ingest: cannot connect" in capsys.readouterr().err

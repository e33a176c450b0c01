"""Live mode end to end: a bag of the test world replayed as live through the real ingest client into a
real console on loopback; the filter follows it, counts drops, serves the estimate over REST and the
stream; step back over the live history; resetting the live source."""

from __future__ import annotations

import asyncio
import json
import math
import threading

import httpx
import numpy as np
import pytest
import websockets

from app.console.commands import Initialise, NotReady, Pause, Play, ResetLiveSource, StepBack, StepForward
from bevpf_core.data import open_log
from bevpf_core.live import IngestClient, replay_log

from .conftest import serve_console, wait_until

TIMEOUT_S = 60.0


def ws_url(running, path: str) -> str:
    return running.url.replace("http://", "ws://") + path


def gt_at(log, stamps_s: np.ndarray) -> np.ndarray:
    """The bag's ground truth (M, 3) at the given frame stamps (they are the bag's own frame stamps)."""
    t = log.timestamps_s
    return np.stack([log[int(np.argmin(np.abs(t - s)))].gt_pose_utm for s in stamps_s])


@pytest.mark.slow
def test_a_bag_replayed_as_live_is_followed_and_served(make_live_session, console_world):
    """The estimate follows the bag's ground truth; every frame is either processed or counted as dropped."""
    log = open_log(console_world / "bags" / "route_00")
    session = make_live_session()
    with serve_console(session) as running, httpx.Client(base_url=running.url, timeout=TIMEOUT_S) as http:
        assert http.get("/api/state").json()["live"] is True
        assert http.post("/api/init", json={"x": 0, "y": 0, "theta": 0}).status_code == 409  # no frame yet
        states: list[dict] = []
        stop = threading.Event()

        async def watch() -> None:
            async with websockets.connect(ws_url(running, "/api/stream")) as ws:
                while not stop.is_set():
                    try:
                        states.append(json.loads(await asyncio.wait_for(ws.recv(), 0.5)))
                    except TimeoutError:
                        continue

        watcher = threading.Thread(target=asyncio.run, args=(watch(),))
        watcher.start()
        try:
            with IngestClient(ws_url(running, "/api/ingest")) as client:
                replay_log(log, client, rate=math.inf, stop=1, progress=False)
                wait_until(lambda: session.snapshot().num_frames == 1, what="the first live frame")
                gt0 = log[0].gt_pose_utm
                state = http.post("/api/init", json={"x": gt0[0], "y": gt0[1], "theta": gt0[2]}).json()
                assert state["frame_index"] == 0 and state["status"] == "playing" and state["live"]
                report = replay_log(log, client, rate=4.0, start=1, progress=False)
            ingest = wait_until(lambda: (lambda s: s if s["frames_taken"] + s["frames_dropped"] == len(log) else None)(
                http.get("/api/ingest/status").json()), what="every frame taken or dropped")
            wait_until(lambda: session.snapshot().frame_index == session.snapshot().num_frames - 1,
                       what="the last live frame processed")
        finally:
            stop.set()
            watcher.join(30)
        snap = session.snapshot()
        n = len(log)
        assert report.frames == n - 1 and ingest["frames_emitted"] == n and ingest["rejected"] == {}
        assert snap.num_frames == ingest["frames_taken"] and len(snap.history) == snap.num_frames
        assert snap.ingest["frames_dropped"] == ingest["frames_dropped"]
        # The estimate follows the route: the tiny random network adds little to the odometry (on this bag,
        # seed 0: 2.2 m at most, dead reckoning 2.7 m), but the live path loses nothing on the way.
        h = snap.history
        err = np.hypot(*(h.est_utm[:, :2] - gt_at(log, h.t)[:, :2]).T)
        dead_reckoning = np.hypot(*(h.odom_utm[:, :2] - gt_at(log, h.t)[:, :2]).T)
        assert err.max() < 3.5 and err.mean() < 2.5, (err, dead_reckoning)
        estimate = http.get("/api/estimate").json()
        assert estimate["frame_index"] == snap.frame_index and estimate["estimate"]["x"] == h.est_utm[-1, 0]
        assert estimate["gt"] is None  # a live frame has no ground truth
        frames_seen = [s["frame_index"] for s in states if s["frame_index"] is not None]
        assert frames_seen == sorted(frames_seen) and frames_seen[-1] == snap.frame_index
        assert states[-1]["ingest"]["frames_emitted"] == n and "frames_skipped" in states[-1]["faults"]


def send_frames(client, log, indices, t_offset_s: float = 0.0) -> None:
    for i in indices:
        frame = log[i]
        t = round((frame.timestamp_s + t_offset_s) * 1e9)
        h, w = frame.rgb.shape[:2]
        client.send_camera_info(t, frame.K, w, h, T_robot_camera=frame.T_robot_camera)
        client.send_odometry(t, *frame.odom_pose)
        client.send_rgb(t, frame.rgb)
        client.send_depth(t, frame.depth_m)
    client.status()


def run(session, command):
    return session.submit(command).result(TIMEOUT_S)


def test_live_step_back_pause_and_reset_source(make_live_session, console_world):
    log = open_log(console_world / "bags" / "route_00")
    session = make_live_session()
    with serve_console(session) as running, IngestClient(ws_url(running, "/api/ingest")) as client:
        send_frames(client, log, range(3))
        wait_until(lambda: session.snapshot().num_frames == 3, what="three live frames")
        snap = session.snapshot()
        assert snap.status == "idle" and snap.cursor_frame == 2  # the cursor follows the newest frame
        snap = run(session, Initialise(tuple(log[2].gt_pose_utm)))
        assert snap.frame_index == 2 and snap.playing
        run(session, Pause())
        send_frames(client, log, range(3, 6))  # paused: the slot keeps the newest only
        snap = run(session, Play())
        wait_until(lambda: session.snapshot().frame_index == 3, what="the newest frame after Play")
        snap = session.snapshot()
        assert snap.num_frames == 4 and snap.ingest["frames_dropped"] >= 2
        # The newest frame is frame 5 of the bag: its odometry increment spans frames 3 and 4.
        assert abs(snap.timestamp_s - log[5].timestamp_s) < 1e-6
        back = run(session, StepBack())
        assert back.frame_index == 2 and back.history.frame.tolist() == [2]
        again = run(session, StepForward())  # over the live history, exactly as before
        np.testing.assert_array_equal(again.result.pose_utm, snap.result.pose_utm)
        with pytest.raises(NotReady, match="no new live frame"):
            run(session, StepForward())
        # The robot restarts with its clock set back: stamps go backwards, refused until the source is reset.
        send_frames(client, log, range(2), t_offset_s=-100.0)
        assert session.assembler.stats().rejected.get("rgb.stamp_not_increasing", 0) >= 1
        snap = run(session, ResetLiveSource())
        assert snap.status == "idle" and snap.num_frames == 0 and snap.frame_index is None
        send_frames(client, log, range(2), t_offset_s=-100.0)
        wait_until(lambda: session.snapshot().num_frames == 2, what="frames of the restarted robot")
        assert "live source reset" in " ".join(session.snapshot().events)


def test_a_long_live_run_keeps_a_bounded_window(make_live_session, console_world):
    """Hours of live frames: the kept states, the rows behind the history and the stamps stay bounded;
    the history is the newest window, dead reckoning still anchored at the initialisation."""
    from .conftest import feed_frame

    log = open_log(console_world / "bags" / "route_00")
    session = make_live_session(history_limit=3)
    feed_frame(session.assembler, log[0])
    wait_until(lambda: session.snapshot().num_frames == 1, TIMEOUT_S, "a live frame")
    run(session, Initialise(tuple(float(v) for v in log[0].gt_pose_utm)))
    n = len(log)
    for k in range(1, 72):  # forth and back along the route, stamps going on (the rows let go after 64)
        i = k % (2 * n - 2)
        i = i if i < n else 2 * n - 2 - i
        feed_frame(session.assembler, log[i], t_offset_s=k * 0.5 - (log[i].timestamp_s - log[0].timestamp_s))
        wait_until(lambda k=k: session.snapshot().frame_index == k, TIMEOUT_S, f"live frame {k}")
    snap = session.snapshot()
    assert snap.num_frames == 72 and snap.earliest_frame == 69 and session.worker_alive
    assert 6 <= len(snap.history) < 64 and snap.history.frame[-1] == 71  # not the 72 since init
    assert np.isfinite(snap.history.odom_utm).all() and np.isfinite(snap.history.est_utm).all()

"""The ROS 2 bridge over DDS end to end, on loopback and without ROS: a recorded ROS 2 bag of the test world
published on the `rt/…` topics with its CDR types as ROS 2 nodes would (`ros2 bag play`'s QoS), the bridge
(`python -m app.dds_bridge`, its own process), a real live console; the estimate comes back on `rt/bevpf/pose`
and the health on `rt/diagnostics`.

Each run has its own DDS domain (from the pid) and a loopback-only, unicast Cyclone configuration, so tests
on one machine do not see each other.
"""

from __future__ import annotations

import ast
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

pytest.importorskip("cyclonedds")
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402

from app import dds_bridge  # noqa: E402
from app.ros2_bridge import LOCALISATION_STATUS_NAME, health_status  # noqa: E402
from bevpf_core.data import open_log  # noqa: E402
from bevpf_core.data.messages import pose_msg_to_se2  # noqa: E402

from .conftest import serve_console, wait_until  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 60.0
#: The bag is played at its own rate (2 Hz frames, ~17 s).
RATE = 1.0
LOOPBACK_CYCLONEDDS = (
    "<CycloneDDS><Domain><General><Interfaces><NetworkInterface name=\"lo\"/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>20</MaxAutoParticipantIndex><Peers><Peer address=\"127.0.0.1\"/></Peers>"
    "</Discovery></Domain></CycloneDDS>"
)


class BagPlayer:
    """Publishes a ROS 2 bag on DDS as `ros2 bag play` does: every topic on `rt/<topic>` with the DDS type of
    its ROS type, reliable, keep last 10 (`/tf_static` transient local), the bag's CDR bytes, at the bag's
    receive times / `rate`."""

    def __init__(self, participant, bag: Path, rate: float) -> None:
        with AnyReader([bag]) as reader:
            self.messages = [(c.topic, dds_bridge.ROS_TYPES[c.msgtype].deserialize(raw), t)
                             for c, t, raw in reader.messages()]
            topics = {c.topic: c.msgtype for c in reader.connections}
        self.writers = {
            topic: DataWriter(participant, Topic(participant, dds_bridge.dds_topic(topic), dds_bridge.ROS_TYPES[t]),
                              dds_bridge.reliable_qos(10, transient_local=topic == "/tf_static"))
            for topic, t in topics.items()
        }
        self.rate = rate
        self.counts: dict[str, int] = {}

    def matched(self, topics) -> bool:
        return all(self.writers[t].get_publication_matched_status().current_count > 0 for t in topics)

    def play(self) -> None:
        start_wall, start_bag = time.monotonic(), self.messages[0][2]
        for topic, msg, t_ns in self.messages:
            delay = start_wall + (t_ns - start_bag) / 1e9 / self.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.writers[topic].write(msg)
            self.counts[topic] = self.counts.get(topic, 0) + 1


def every_frame_taken(ingest: dict, frames: int) -> dict | None:
    """The ingest counters once every frame was taken by the filter or dropped, else None."""
    return ingest if ingest["frames_taken"] + ingest["frames_dropped"] == frames else None


def take_all(reader, into: list) -> list:
    into.extend(s for s in reader.take(N=10_000) if isinstance(s, dds_bridge.IdlStruct))
    return into


@pytest.mark.slow
def test_a_bag_streamed_over_dds_through_the_bridge_reaches_the_console_and_the_pose_comes_back(
        make_live_session, console_world, monkeypatch):
    bag = console_world / "bags" / "route_00"
    log = open_log(bag)
    domain = 1 + os.getpid() % 200
    monkeypatch.setenv("CYCLONEDDS_URI", LOOPBACK_CYCLONEDDS)  # this process's participant, and the bridge's
    participant = DomainParticipant(domain)
    player = BagPlayer(participant, bag, RATE)
    poses_reader = DataReader(participant, Topic(participant, "rt/bevpf/pose", dds_bridge.PoseWithCovarianceStamped),
                              dds_bridge.reliable_qos(1000))
    diagnostics_reader = DataReader(participant, Topic(participant, "rt/diagnostics", dds_bridge.DiagnosticArray),
                                    dds_bridge.reliable_qos(1000))
    session = make_live_session()
    with serve_console(session) as running, httpx.Client(base_url=running.url, timeout=TIMEOUT_S) as http:
        url = running.url.replace("http://", "ws://") + "/api/ingest"
        bridge = subprocess.Popen(
            [sys.executable, "-m", "app.dds_bridge", "--source", "default", "--url", url, "--domain-id", str(domain)],
            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True,
        )
        output = ""
        try:
            subscribed = ["/tf_static", "/camera/color/image_raw", "/camera/depth/image_raw",
                          "/camera/color/camera_info", "/odom", "/gps/fix"]
            wait_until(lambda: player.matched(subscribed) or bridge.poll() is not None, TIMEOUT_S,
                       "the bridge subscribing to the bag's topics")
            assert bridge.poll() is None, "the bridge exited"
            wait_until(lambda: poses_reader.get_subscription_matched_status().current_count
                       and diagnostics_reader.get_subscription_matched_status().current_count, TIMEOUT_S,
                       "the bridge's pose and diagnostics writers")
            playing = threading.Thread(target=player.play)
            t0 = time.monotonic()
            playing.start()
            wait_until(lambda: session.snapshot().num_frames >= 1, TIMEOUT_S, "the first frame through the bridge")
            stamp = session.snapshot().timestamp_s  # the newest frame: initialise at its ground truth
            gt = log[int(np.argmin(np.abs(log.timestamps_s - stamp)))].gt_pose_utm
            assert http.post("/api/init", json={"x": gt[0], "y": gt[1], "theta": gt[2]}).status_code == 200
            playing.join(TIMEOUT_S + len(log) / 2.0 / RATE)
            play_s = time.monotonic() - t0
            ingest = wait_until(lambda: every_frame_taken(http.get("/api/ingest/status").json(), len(log)),
                                TIMEOUT_S, "every frame taken or dropped")
            wait_until(lambda: session.snapshot().frame_index == session.snapshot().num_frames - 1, TIMEOUT_S,
                       "the last frame processed")
            snap = session.snapshot()
            poses: list = []
            wait_until(lambda: len(take_all(poses_reader, poses)) >= len(snap.history), 10.0, "a pose per estimate")
            time.sleep(1.0)  # none more should come
            take_all(poses_reader, poses)
            state = http.get("/api/state").json()
            diagnostics: list = []
            wait_until(lambda: take_all(diagnostics_reader, diagnostics) and (
                diagnostics[-1].status[0].level, diagnostics[-1].status[0].message) == (
                getattr(dds_bridge.DiagnosticStatus, health_status(state)[0]), health_status(state)[1]),
                5.0, "the console's health on rt/diagnostics")
        finally:
            bridge.send_signal(signal.SIGINT)
            try:
                output = bridge.communicate(timeout=30)[0]
            except subprocess.TimeoutExpired:
                bridge.kill()
                output = bridge.communicate()[0]
        print(output)
        assert bridge.returncode == 0, output

        # Every message of the bag reached the console and none was refused; every frame was assembled.
        n = len(log)
        assert ingest["rejected"] == {} and ingest["frames_emitted"] == n, ingest
        counts = ast.literal_eval(re.search(r"bridge stopped: (\{.*?\});", output).group(1))
        assert counts["forwarded.rgb"] == counts["forwarded.depth"] == n, counts
        assert counts["forwarded.odometry"] == player.counts["/odom"] and counts["forwarded.gps"] == \
            player.counts["/gps/fix"], counts
        assert "skipped.rgb" not in counts and "dropped.waiting_for_camera" not in counts, counts
        # The pose topic publishes at the filter's rate: one pose per processed frame, the console's estimate.
        assert len(poses) == len(snap.history) == counts["poses"] > n // 4, (len(poses), len(snap.history))
        estimate = http.get("/api/estimate").json()["estimate"]
        origin = state["map"]["origin"]
        last = poses[-1]
        x, y, theta = pose_msg_to_se2(last)
        assert last.header.frame_id == "map"
        np.testing.assert_allclose((x + origin[0], y + origin[1]), (estimate["x"], estimate["y"]), atol=1e-6)
        assert abs(np.angle(np.exp(1j * (theta - estimate["theta"])))) < 1e-6
        assert (last.header.stamp.sec + last.header.stamp.nanosec * 1e-9) == pytest.approx(snap.timestamp_s, abs=1e-6)
        np.testing.assert_allclose(np.asarray(last.pose.covariance).reshape(6, 6)[:2, :2],
                                   np.asarray(estimate["cov"])[:2, :2], atol=1e-9)
        stamps = np.array([p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in poses])
        assert (np.diff(stamps) > 0).all()
        # The health: "bevpf: localisation" with its state, reason and frame, at least once a second.
        status = diagnostics[-1].status[0]
        assert status.name == LOCALISATION_STATUS_NAME
        assert {"state", "reason", "frame"} <= {kv.key for kv in status.values}
        if state.get("health") is not None:  # the console judges the localisation
            assert {kv.key: kv.value for kv in status.values}["state"] == state["health"]["state"] != "idle"
        assert len(diagnostics) >= int(play_s) - 2, (len(diagnostics), play_s)
        print(f"played {n} frames in {play_s:.1f} s (bag rate × {RATE:g}); poses {len(poses)}, processed "
              f"{len(snap.history)}, dropped {ingest['frames_dropped']}; diagnostics {counts['diagnostics']}")

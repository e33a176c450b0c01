"""The transport-independent ROS 2 bridge (`app.ros2_bridge.Bridge`) on a generated world's bag read with
rosbags: what it forwards to the console and in which order (images wait for the camera, camera info for tf),
and the localisation health as a `diagnostic_msgs/DiagnosticArray`. No ROS, no console: the bridge's
outbox is read directly."""

from __future__ import annotations

import time

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from app import ros2_bridge
from app.paths import config_file
from app.ros2_bridge import LOCALISATION_STATUS_NAME, Bridge, diagnostics_msg, health_status
from bevpf_core.config.loader import load_section
from bevpf_core.config.schema import SourceConfig, TopicsConfig
from bevpf_core.data import open_log

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types


def bag_frames(bag, count: int) -> list[list[tuple[str, object]]]:
    """The first `count` frames of a bag: per frame, its (topic, rosbags message) in bag order."""
    frames: list[list] = []
    with AnyReader([bag]) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic == "/camera/color/image_raw":
                if len(frames) == count:
                    break
                frames.append([])
            if frames:
                frames[-1].append((conn.topic, reader.deserialize(raw, conn.msgtype)))
    return frames


def make_bridge(source: SourceConfig, extrinsic: dict) -> Bridge:
    return Bridge(source, url="ws://127.0.0.1:9/api/ingest", token=None, types=T, publish_pose=print,
                  publish_diagnostics=print, lookup_extrinsic=lambda robot, camera: extrinsic.get((robot, camera)))


def feed(bridge: Bridge, frame) -> None:
    roles = {topic: role for role, topic in bridge.topics.items()}
    for topic, msg in frame:
        if topic in roles:
            bridge.handle(roles[topic], msg)


def drain(bridge: Bridge) -> list:
    out = []
    while (message := bridge.outbox.get(timeout=0)) is not None:
        out.append(message)
    return out


def test_images_wait_for_the_camera_info_and_it_for_tf(live_bag):
    source = load_section(config_file("sources", "default"), SourceConfig)
    log = open_log(live_bag)
    frames = bag_frames(live_bag, 3)
    stamps = [round(log[i].timestamp_s * 1e9) for i in range(3)]
    extrinsic: dict = {}
    bridge = make_bridge(source, extrinsic)
    assert bridge.topics == {"rgb": "/camera/color/image_raw", "depth": "/camera/depth/image_raw",
                             "camera_info": "/camera/color/camera_info", "odometry": "/odom", "gps": "/gps/fix"}
    feed(bridge, frames[0])  # no tf yet: the camera info is held, and the images with it
    assert [(m.type, m.header.stamp_ns) for m in drain(bridge)] == [("odometry", stamps[0]), ("gps", stamps[0])]
    camera = dict(frames[0])["/camera/color/image_raw"].header.frame_id
    extrinsic[("base_link", camera)] = log[0].T_robot_camera
    feed(bridge, frames[1])
    sent = drain(bridge)
    assert [(m.type, m.header.stamp_ns) for m in sent] == [
        ("camera_info", stamps[1]), ("odometry", stamps[1]), ("gps", stamps[1]),
        ("rgb", stamps[0]), ("depth", stamps[0]), ("rgb", stamps[1]), ("depth", stamps[1])]
    np.testing.assert_allclose(sent[0].header.T_robot_camera, log[0].T_robot_camera)
    assert sent[3].header.encoding == "jpeg" and sent[4].header.encoding == "png16"
    feed(bridge, frames[2])  # unchanged camera info is not sent again within CAMERA_INFO_REPEAT_S
    assert [m.type for m in drain(bridge)] == ["odometry", "gps", "rgb", "depth"]
    assert bridge.counts == {"forwarded.camera_info": 1, "forwarded.odometry": 3, "forwarded.gps": 3,
                             "forwarded.rgb": 3, "forwarded.depth": 3}


def test_without_tf_the_camera_info_goes_after_the_wait_and_a_configured_extrinsic_at_once(live_bag, monkeypatch):
    frames = bag_frames(live_bag, 2)
    source = load_section(config_file("sources", "default"), SourceConfig)
    monkeypatch.setattr(ros2_bridge, "TF_WAIT_S", 0.2)
    bridge = make_bridge(source, {})
    feed(bridge, frames[0])
    assert "camera_info" not in [m.type for m in drain(bridge)]
    time.sleep(0.3)
    feed(bridge, frames[1])
    sent = drain(bridge)
    assert sent[0].type == "camera_info" and sent[0].header.T_robot_camera is None
    assert [m.type for m in sent].count("rgb") == 2  # the waiting images went with it
    T = open_log(live_bag)[0].T_robot_camera
    configured = make_bridge(source.model_copy(update={"T_robot_camera": T.tolist()}), {})
    feed(configured, frames[0])
    assert [m.type for m in drain(configured)] == ["camera_info", "odometry", "gps", "rgb", "depth"]


def test_a_message_that_does_not_convert_is_skipped_and_counted(live_bag):
    source = SourceConfig(topics=TopicsConfig(camera_info=None, depth=None, gps=None))
    bridge = make_bridge(source, {})
    stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=0)
    bad = T["sensor_msgs/msg/Image"](header=T["std_msgs/msg/Header"](stamp=stamp, frame_id="cam"), height=2, width=2,
                                     encoding="yuv422_yuy2", is_bigendian=0, step=4, data=np.zeros(8, np.uint8))
    bridge.handle("rgb", bad)
    assert bridge.counts == {"skipped.rgb": 1} and drain(bridge) == []
    bridge.handle("rgb", dict(bag_frames(live_bag, 1)[0])["/camera/color/image_raw"])  # no camera-info topic
    assert [m.type for m in drain(bridge)] == ["rgb"]


def test_the_health_is_a_ros2_diagnostic_array():
    state = {"frame_index": 8, "health": {"state": "uncertain", "reason": "ESS 3 of 32 particles", "frame": 7,
                                          "spread_m": 14.25, "score_drop_z": None, "ess_frac": 0.09375}}
    msg = diagnostics_msg(state, types=T, stamp_ns=1_692_090_000_250_000_001, hardware_id="bevpf console")
    back = TS.deserialize_cdr(TS.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)
    (status,) = back.status
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1_692_090_000, 250_000_001)
    assert (status.level, status.name, status.message, status.hardware_id) == (
        1, LOCALISATION_STATUS_NAME, "ESS 3 of 32 particles", "bevpf console")
    assert {kv.key: kv.value for kv in status.values} == {"state": "uncertain", "reason": "ESS 3 of 32 particles",
                                                          "frame": "7", "spread_m": "14.25", "ess_frac": "0.09375"}


def test_the_health_levels():
    def level(state):
        return health_status(state)[:2]

    assert level({"health": {"state": "tracking", "reason": ""}}) == ("OK", "tracking")
    assert level({"health": {"state": "lost", "reason": "no measurement for 10 s"}}) == (
        "ERROR", "no measurement for 10 s")
    assert level({"health": {"state": "idle", "reason": "not initialised"}}) == ("STALE", "not initialised")
    assert level({"health": None}) == level({}) == ("STALE", "the console's state has no localisation health")
    assert level({"health": {"state": "confused"}})[0] == "STALE"
    assert level(None) == ("STALE", "no state from the console (not connected)")
    assert health_status({"frame_index": None, "health": None})[2]["frame"] == ""
    assert health_status({"frame_index": 4, "health": {"state": "tracking", "reason": ""}})[2] == {
        "state": "tracking", "reason": "", "frame": "4"}


@pytest.mark.parametrize("level", ["OK", "WARN", "ERROR", "STALE"])
def test_the_levels_are_the_classes_own_constants(level):
    assert getattr(T["diagnostic_msgs/msg/DiagnosticStatus"], level) == ["OK", "WARN", "ERROR", "STALE"].index(level)

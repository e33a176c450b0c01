"""ROS 2 bridge: stream a robot's topics to the bevpf console, publish its estimate back into ROS.

Run on the robot (ROS 2 Humble or later, sourced; bevpf installed in the same Python, e.g.
``pip install -e .`` of this repository)::

    source /opt/ros/humble/setup.bash
    export BEVPF_TOKEN=...                      # the console's operator token, if it has one
    python3 app/ros2_bridge.py --source default --url ws://CONSOLE:8080/api/ingest

What it does:

* subscribes to the topics of a source config (`configs/sources/<name>.yaml` or a YAML file; roles
  rgb, depth, camera_info, odometry, gps) and forwards every message to the console's
  `/api/ingest` websocket (`bevpf_core.live.ros2` converts them: JPEG / 16-bit PNG pass through,
  raw images are encoded). Odometry, GPS and camera info are sent in order; images latest-wins
  (`Outbox`), so a slow link sends recent frames. The camera extrinsic comes from the source
  config's `T_robot_camera`, else from tf (`robot_frame` → the image's frame);
* publishes the console's estimate (its `/api/stream` state websocket) as
  `geometry_msgs/PoseWithCovarianceStamped` on `--pose-topic` (default `/bevpf/pose`) in the
  frame `--frame-id` (default "map" = UTM − the map's origin, x east, y north; "utm" publishes
  absolute UTM);
* takes RViz's "2D Pose Estimate" (`/initialpose`, in "map" or "utm") and posts it to the
  console's `POST /api/init`.

Sensor topics use the sensor-data QoS (best effort); odometry is subscribed reliably (depth 100), so
a best-effort odometry publisher needs `--odometry-best-effort`. rclpy and tf2_ros are imported in
`main()` only: importing this module (tests) needs neither.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

_log = logging.getLogger("bevpf.ros2_bridge")


def console_urls(ingest_url: str) -> tuple[str, str]:
    """The console's state websocket and REST base URLs for its ingest URL.

    `ws://h:8080/api/ingest` → (`ws://h:8080/api/stream`, `http://h:8080`); wss → https.
    """
    parts = urllib.parse.urlsplit(ingest_url)
    if parts.scheme not in ("ws", "wss") or not parts.netloc:
        raise ValueError(f"--url {ingest_url!r}: expected ws://HOST:PORT/api/ingest (or wss://)")
    prefix = parts.path.rsplit("/api/", 1)[0] if "/api/" in parts.path else ""
    stream = urllib.parse.urlunsplit((parts.scheme, parts.netloc, f"{prefix}/api/stream", "", ""))
    rest = urllib.parse.urlunsplit(("https" if parts.scheme == "wss" else "http", parts.netloc, prefix, "", ""))
    return stream, rest


def pose_msg_from_state(state: dict, *, types, frame_id: str = "map"):
    """The `PoseWithCovarianceStamped` of the console's state JSON (`/api/stream`), and the map origin.

    Args:
        state: the state JSON: `estimate` {x, y, theta, cov} or null, `timestamp_s`, `map.origin`.
        types: message classes by name (`bevpf_core.live.ros2.POSE_MSG_TYPES`).
        frame_id: "map" (positions relative to `map.origin`) or "utm".

    Returns:
        `(message or None when there is no estimate, the map's origin_utm)`.
    """
    import numpy as np

    from bevpf_core.live.ros2 import estimate_to_pose_msg

    origin = (float(state["map"]["origin"][0]), float(state["map"]["origin"][1]))
    estimate, stamp_s = state.get("estimate"), state.get("timestamp_s")
    if estimate is None or stamp_s is None:
        return None, origin
    cov = np.array([[np.nan if v is None else v for v in row] for row in estimate["cov"]], dtype=np.float64)
    msg = estimate_to_pose_msg(
        (estimate["x"], estimate["y"], estimate["theta"]), cov, stamp_ns=round(stamp_s * 1e9), types=types,
        frame_id=frame_id, origin_utm=(0.0, 0.0) if frame_id == "utm" else origin,
    )
    return msg, origin


def post_initial_pose(rest_base: str, body: dict, token: str | None, *, timeout_s: float = 5.0) -> None:
    """POST an initial pose to the console's `/api/init` (raises `OSError` / `urllib.error.HTTPError`)."""
    request = urllib.request.Request(
        f"{rest_base}/api/init", data=json.dumps(body).encode(), method="POST",
        headers={"Content-Type": "application/json", **({"Authorization": f"Bearer {token}"} if token else {})},
    )
    with urllib.request.urlopen(request, timeout=timeout_s) as response:
        response.read()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="ros2_bridge", description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", default="default", help="source config name in configs/sources/ or a YAML file")
    parser.add_argument("--url", required=True, help="the console's ingest websocket, ws://HOST:PORT/api/ingest")
    parser.add_argument("--token-env", default="BEVPF_TOKEN", help="environment variable holding the token")
    parser.add_argument("--pose-topic", default="/bevpf/pose", help="where the estimate is published")
    parser.add_argument("--initialpose-topic", default="/initialpose", help="RViz's initial pose topic")
    parser.add_argument("--frame-id", default="map", help="'map' (UTM − map origin) or 'utm'")
    parser.add_argument("--jpeg-quality", type=int, default=90, help="of raw colour images re-encoded")
    parser.add_argument("--odometry-best-effort", action="store_true", help="subscribe to odometry best effort")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - needs a ROS 2 installation
    import numpy as np
    import rclpy
    import tf2_ros
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point, Pose, PoseWithCovariance, PoseWithCovarianceStamped, Quaternion
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from rclpy.time import Time as RosTime
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image, NavSatFix
    from std_msgs.msg import Header

    from app.paths import config_file
    from bevpf_core.config.loader import load_section
    from bevpf_core.config.schema import SourceConfig
    from bevpf_core.data.messages import matrix_from_transform
    from bevpf_core.live import ros2 as conv
    from bevpf_core.live.client import IngestClient, IngestConnectionError, Outbox

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    args = parse_args(argv)
    source = load_section(config_file("sources", args.source), SourceConfig)
    token = os.environ.get(args.token_env) or None
    stream_url, rest_base = console_urls(args.url)
    pose_types = dict(zip(conv.POSE_MSG_TYPES, (Time, Header, Point, Quaternion, Pose, PoseWithCovariance,
                                                PoseWithCovarianceStamped), strict=True))
    outbox = Outbox()
    state = {"origin": None, "running": True}

    rclpy.init()
    node = Node("bevpf_bridge")
    tf_buffer = tf2_ros.Buffer()
    tf2_ros.TransformListener(tf_buffer, node)
    extrinsic = {"T": None if source.T_robot_camera is None else np.asarray(source.T_robot_camera, float)}

    def forward(convert, where):
        def callback(msg):
            try:
                outbox.put(convert(msg))
            except ValueError as exc:  # a bad message is logged and skipped; the bridge goes on
                node.get_logger().warning(f"{where}: {exc}", throttle_duration_sec=5.0)
        return callback

    last_info = {"key": None, "sent_s": 0.0}

    def camera_info(msg):
        if extrinsic["T"] is None:
            frame = source.camera_frame or msg.header.frame_id
            try:
                tf = tf_buffer.lookup_transform(source.robot_frame, frame, RosTime())
                extrinsic["T"] = matrix_from_transform(tf.transform)
            except tf2_ros.TransformException as exc:
                node.get_logger().warning(f"no tf {source.robot_frame} -> {frame} yet: {exc}",
                                          throttle_duration_sec=5.0)
        # Camera info rarely changes: forward it when it does, and every 5 s.
        key = (tuple(msg.k), msg.width, msg.height, extrinsic["T"] is None)
        if key == last_info["key"] and time.monotonic() - last_info["sent_s"] < 5.0:
            return
        last_info.update(key=key, sent_s=time.monotonic())
        forward(lambda m: conv.camera_info_to_message(m, T_robot_camera=extrinsic["T"], where=topics.camera_info),
                topics.camera_info)(msg)

    def topic_type(topic: str) -> str:
        for _ in range(100):
            types = dict(node.get_topic_names_and_types()).get(topic)
            if types:
                return types[0]
            time.sleep(0.1)
        raise SystemExit(f"ros2_bridge: topic {topic} is not advertised (source config {args.source})")

    topics = source.topics
    image_types = {"sensor_msgs/msg/Image": Image, "sensor_msgs/msg/CompressedImage": CompressedImage}
    odom_qos = QoSProfile(depth=100)
    if args.odometry_best_effort:
        odom_qos.reliability = ReliabilityPolicy.BEST_EFFORT
    if topics.rgb:
        node.create_subscription(image_types[topic_type(topics.rgb)], topics.rgb, forward(
            lambda m: conv.rgb_to_message(m, jpeg_quality=args.jpeg_quality, where=topics.rgb), topics.rgb),
            qos_profile_sensor_data)
    if topics.depth:
        node.create_subscription(image_types[topic_type(topics.depth)], topics.depth, forward(
            lambda m: conv.depth_to_message(m, scale_m_per_unit=source.depth_scale_m_per_unit,
                                            max_depth_m=source.max_depth_m, where=topics.depth), topics.depth),
            qos_profile_sensor_data)
    if topics.camera_info:
        node.create_subscription(CameraInfo, topics.camera_info, camera_info, qos_profile_sensor_data)
    if topics.odometry:
        node.create_subscription(Odometry, topics.odometry, forward(conv.odometry_to_message, topics.odometry),
                                 odom_qos)
    if topics.gps:
        node.create_subscription(NavSatFix, topics.gps, forward(conv.navsatfix_to_message, topics.gps),
                                 qos_profile_sensor_data)
    publisher = node.create_publisher(PoseWithCovarianceStamped, args.pose_topic, 10)

    def initial_pose(msg):
        if state["origin"] is None:
            node.get_logger().warning("initial pose ignored: no console state received yet (map origin unknown)")
            return
        try:
            pose = conv.initial_pose_from_msg(msg, origin_utm=state["origin"], local_frame="map")
            post_initial_pose(rest_base, pose.to_request(), token)
            node.get_logger().info(f"initial pose sent: {pose}")
        except (ValueError, OSError) as exc:
            node.get_logger().error(f"initial pose not sent: {exc}")

    node.create_subscription(PoseWithCovarianceStamped, args.initialpose_topic, initial_pose, 10)

    def sender():
        client = None
        while state["running"]:
            try:
                client = client or IngestClient(args.url, token)
                message = outbox.get(timeout=0.5)
                if message is not None:
                    client.send(message)
            except IngestConnectionError as exc:
                node.get_logger().warning(f"ingest: {exc}; reconnecting in 2 s", throttle_duration_sec=10.0)
                client = None
                outbox.clear_images()
                time.sleep(2.0)

    def estimates():
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {token}"} if token else None
        last_version = None
        while state["running"]:
            try:
                with connect(stream_url, additional_headers=headers, open_timeout=5) as ws:
                    for text in ws:
                        s = json.loads(text)
                        msg, state["origin"] = pose_msg_from_state(s, types=pose_types, frame_id=args.frame_id)
                        if msg is not None and s.get("version") != last_version:
                            last_version = s.get("version")
                            publisher.publish(msg)
            except Exception as exc:  # noqa: BLE001 - any failure: log, wait, reconnect
                node.get_logger().warning(f"state stream {stream_url}: {exc}; retrying in 2 s",
                                          throttle_duration_sec=10.0)
                time.sleep(2.0)

    for target in (sender, estimates):
        threading.Thread(target=target, daemon=True, name=target.__name__).start()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        state["running"] = False
        node.destroy_node()
        rclpy.shutdown()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())

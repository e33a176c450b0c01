"""ROS 2 bridge: stream a robot's topics to the bevpf console, publish its estimate and health back into ROS.

Two transports share the logic of this module (`Bridge`):

* rclpy (this module's `main`; ROS 2 Humble or later sourced, bevpf installed in the same Python, e.g.
  ``pip install -e .`` of this repository)::

    source /opt/ros/humble/setup.bash
    export BEVPF_TOKEN=...                      # the console's operator token, if it has one
    python3 app/ros2_bridge.py --source default --url ws://CONSOLE:8080/api/ingest

* Cyclone DDS (`app/dds_bridge.py`): no ROS install, it speaks the ROS 2 topics, types and QoS on
  DDS itself (``pip install cyclonedds``; ``python -m app.dds_bridge --source default --url ...
  [--domain-id N]``), the same options otherwise.

What it does:

* subscribes to the topics of a source config (`configs/sources/<name>.yaml` or a YAML file; roles
  rgb, depth, camera_info, odometry, gps) and forwards every message to the console's
  `/api/ingest` websocket (`bevpf_core.live.ros2` converts them: JPEG / 16-bit PNG pass through,
  raw images are encoded). Odometry, GPS and camera info are sent in order; images latest-wins
  (`Outbox`), so a slow link sends recent frames. The camera extrinsic comes from the source
  config's `T_robot_camera`, else from tf (`robot_frame` → the image's frame); camera info waits
  for it up to `TF_WAIT_S`, and images wait for the first camera info (when the source has a
  camera-info topic), so the console does not refuse the first frames for want of a camera;
* publishes the console's estimate (its `/api/stream` state websocket) as
  `geometry_msgs/PoseWithCovarianceStamped` on `--pose-topic` (default `/bevpf/pose`) in the
  frame `--frame-id` (default "map" = UTM − the map's origin, x east, y north; "utm" publishes
  absolute UTM), once per new estimate (the filter's rate);
* publishes the localisation health as a `diagnostic_msgs/DiagnosticArray` on `--diagnostics-topic`
  (default `/diagnostics`): one `DiagnosticStatus` named "bevpf: localisation", level OK / WARN /
  ERROR for tracking / uncertain / lost, STALE when idle or without a state, its reason as the
  message and its state, reason, frame (and numbers such as spread_m) as values (`health_status`);
  when the health changes and every `DIAGNOSTICS_PERIOD_S`;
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
import math
import os
import sys
import threading
import time
import urllib.parse
import urllib.request
from collections import Counter, deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

_log = logging.getLogger("bevpf.ros2_bridge")

#: The source-config roles the bridge subscribes to.
SENSOR_ROLES = ("rgb", "depth", "camera_info", "odometry", "gps")
#: The name of the health's `DiagnosticStatus`.
LOCALISATION_STATUS_NAME = "bevpf: localisation"
#: The message classes `diagnostics_msg` needs, by ROS 2 type name.
DIAGNOSTIC_MSG_TYPES = (
    "builtin_interfaces/msg/Time",
    "std_msgs/msg/Header",
    "diagnostic_msgs/msg/KeyValue",
    "diagnostic_msgs/msg/DiagnosticStatus",
    "diagnostic_msgs/msg/DiagnosticArray",
)
#: Seconds camera info waits for tf to give the extrinsic before it is forwarded without one.
TF_WAIT_S = 5.0
#: Unchanged camera info is forwarded again after this many seconds.
CAMERA_INFO_REPEAT_S = 5.0
#: The health is published at least this often (s), as ROS's diagnostic_updater does.
DIAGNOSTICS_PERIOD_S = 1.0
#: Images kept while they wait for the first camera info (the oldest are dropped).
MAX_WAITING_IMAGES = 8
_HEALTH_LEVELS = {"tracking": "OK", "uncertain": "WARN", "lost": "ERROR", "idle": "STALE"}
_NS = 1_000_000_000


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


def health_status(state: Mapping[str, Any] | None) -> tuple[str, str, dict[str, str]]:
    """The diagnostic level, message and values of the localisation health in the console's state JSON.

    Args:
        state: the state JSON (its `health` {state: idle | tracking | uncertain | lost, reason,
            frame?, and numbers such as spread_m} or null; `frame_index`), or None when the bridge
            has no state (not connected).

    Returns:
        `(level name, message, values)`: level "OK" / "WARN" / "ERROR" for tracking / uncertain /
        lost, "STALE" when idle, without a state or without a health in it; the message is the
        reason (the state's name when there is none); values {state, reason, frame (the frame the
        health was judged at, else the state's frame index; "" without one)} and the health's other
        numbers that are not null (spread_m, …, formatted with `g`).
    """
    if state is None:
        reason = "no state from the console (not connected)"
        return "STALE", reason, {"state": "unknown", "reason": reason, "frame": ""}
    frame = "" if state.get("frame_index") is None else str(state["frame_index"])
    health = state.get("health")
    if not isinstance(health, Mapping) or health.get("state") not in _HEALTH_LEVELS:
        reason = "the console's state has no localisation health"
        return "STALE", reason, {"state": "unknown", "reason": reason, "frame": frame}
    name, reason = str(health["state"]), str(health.get("reason") or "")
    if isinstance(health.get("frame"), int):
        frame = str(health["frame"])
    values = {"state": name, "reason": reason, "frame": frame}
    values.update((key, f"{value:g}") for key, value in health.items()
                  if key not in values and isinstance(value, int | float) and not isinstance(value, bool))
    return _HEALTH_LEVELS[name], reason or name, values


def diagnostics_msg(state: Mapping[str, Any] | None, *, types: Mapping[str, type], stamp_ns: int,
                    hardware_id: str = "bevpf") -> Any:
    """The `diagnostic_msgs/DiagnosticArray` of the localisation health (`health_status`).

    Args:
        state: the console's state JSON, or None without one.
        types: the classes of `DIAGNOSTIC_MSG_TYPES` by name (rclpy's, rosbags', `app.dds_bridge`'s).
            The level is the status class's own constant (`DiagnosticStatus.OK`: bytes in rclpy, int
            elsewhere).
        stamp_ns: the header stamp (the bridge's clock).
        hardware_id: names the console.

    Returns:
        The message, built with keyword arguments only.
    """
    level, message, values = health_status(state)
    T = types
    status_type = T["diagnostic_msgs/msg/DiagnosticStatus"]
    sec, nanosec = divmod(int(stamp_ns), _NS)
    return T["diagnostic_msgs/msg/DiagnosticArray"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=""),
        status=[status_type(
            level=getattr(status_type, level), name=LOCALISATION_STATUS_NAME, message=message, hardware_id=hardware_id,
            values=[T["diagnostic_msgs/msg/KeyValue"](key=k, value=v) for k, v in values.items()],
        )],
    )


def post_initial_pose(rest_base: str, body: dict, token: str | None, *, timeout_s: float = 5.0) -> None:
    """POST an initial pose to the console's `/api/init` (raises `OSError` / `urllib.error.HTTPError`)."""
    request = urllib.request.Request(
        f"{rest_base}/api/init", data=json.dumps(body).encode(), method="POST",
        headers={"Content-Type": "application/json", **({"Authorization": f"Bearer {token}"} if token else {})},
    )
    with urllib.request.urlopen(request, timeout=timeout_s) as response:
        response.read()


class Bridge:
    """The transport-independent bridge: forwarding to the console, the pose and health published back.

    A transport (the rclpy node of `main`, the Cyclone DDS participant of `app.dds_bridge`) subscribes
    to `topics` (role → ROS topic), hands each message to `handle(role, msg)` and RViz's initial pose
    to `on_initial_pose`, calls `start()` once subscribed and `stop()` on shutdown. The bridge calls
    `publish_pose(msg)` and `publish_diagnostics(msg)` from its own threads (a sender to `/api/ingest`,
    a follower of `/api/stream`, a 1 Hz health timer). Messages are read by attribute only: rclpy's,
    rosbags' and `app.dds_bridge`'s classes alike.

    Args:
        source: the source config (topics, frames, extrinsic, depth units).
        url: the console's ingest websocket.
        token: its operator token, or None.
        types: message classes by ROS 2 type name: `bevpf_core.live.ros2.POSE_MSG_TYPES` and
            `DIAGNOSTIC_MSG_TYPES`.
        publish_pose, publish_diagnostics: publish one message on the pose / diagnostics topic.
        lookup_extrinsic: `(robot_frame, camera_frame) → T_robot_camera` (4×4) from tf, None while unknown.
        frame_id: "map" or "utm" (of the published pose and the accepted initial pose).
        jpeg_quality: of raw colour images re-encoded.

    Attributes:
        counts: "forwarded.<role>", "skipped.<role>" (not convertible), "dropped.waiting_for_camera",
            "poses", "diagnostics", "initial_poses".
    """

    def __init__(
        self,
        source: Any,
        *,
        url: str,
        token: str | None,
        types: Mapping[str, type],
        publish_pose: Callable[[Any], None],
        publish_diagnostics: Callable[[Any], None],
        lookup_extrinsic: Callable[[str, str], Any],
        frame_id: str = "map",
        jpeg_quality: int = 90,
    ) -> None:
        import numpy as np

        from bevpf_core.live import ros2 as conv
        from bevpf_core.live.client import Outbox

        self.source, self.url, self.token, self.frame_id = source, url, token, frame_id
        self.stream_url, self.rest_base = console_urls(url)
        self.types = types
        self.topics = {role: getattr(source.topics, role) for role in SENSOR_ROLES if getattr(source.topics, role)}
        self.counts: Counter[str] = Counter()
        self.outbox = Outbox()
        self._publish_pose, self._publish_diagnostics = publish_pose, publish_diagnostics
        self._lookup_extrinsic = lookup_extrinsic
        self._extrinsic = None if source.T_robot_camera is None else np.asarray(source.T_robot_camera, float)
        topics = source.topics
        self._convert: dict[str, Callable[[Any], Any]] = {
            "rgb": lambda m: conv.rgb_to_message(m, jpeg_quality=jpeg_quality, where=topics.rgb),
            "depth": lambda m: conv.depth_to_message(m, scale_m_per_unit=source.depth_scale_m_per_unit,
                                                     max_depth_m=source.max_depth_m, where=topics.depth),
            "odometry": conv.odometry_to_message,
            "gps": conv.navsatfix_to_message,
        }
        self._lock = threading.Lock()
        self._camera_sent = "camera_info" not in self.topics  # images wait for the first camera info
        self._waiting_images: deque = deque()
        self._first_info_s: float | None = None
        self._last_info: tuple[Any, float] | None = None
        self._state: dict | None = None
        self._origin: tuple[float, float] | None = None
        self._last_estimate: tuple | None = None
        self._last_health: tuple[str, str] | None = None
        self._warned: dict[str, float] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------------------ from the robot

    def handle(self, role: str, msg: Any) -> None:
        """Forward one message of a role of `topics` (a bad message is logged and skipped)."""
        if role == "camera_info":
            self._camera_info(msg)
            return
        try:
            message = self._convert[role](msg)
        except ValueError as exc:
            self.counts[f"skipped.{role}"] += 1
            self._warn(f"skip.{role}", f"{self.topics[role]}: {exc}")
            return
        with self._lock:
            if role in ("rgb", "depth") and not self._camera_sent:
                self._waiting_images.append(message)
                while len(self._waiting_images) > MAX_WAITING_IMAGES:
                    self._waiting_images.popleft()
                    self.counts["dropped.waiting_for_camera"] += 1
                self._warn("camera", f"images wait for the first camera info on {self.topics['camera_info']}",
                           level=logging.INFO)
                return
            self.outbox.put(message)
            self.counts[f"forwarded.{role}"] += 1

    def _camera_info(self, msg: Any) -> None:
        from bevpf_core.live import ros2 as conv

        topic = self.topics["camera_info"]
        if self._extrinsic is None:
            frame = self.source.camera_frame or str(msg.header.frame_id)
            self._extrinsic = self._lookup_extrinsic(self.source.robot_frame, frame)
            if self._extrinsic is None:
                now = time.monotonic()
                self._first_info_s = now if self._first_info_s is None else self._first_info_s
                if now - self._first_info_s < TF_WAIT_S:
                    self._warn("tf", f"waiting for tf {self.source.robot_frame} -> {frame} (camera info held)")
                    return
                self._warn("tf", f"no tf {self.source.robot_frame} -> {frame}: camera info sent without extrinsic")
        try:
            message = conv.camera_info_to_message(msg, T_robot_camera=self._extrinsic, where=topic)
        except ValueError as exc:
            self.counts["skipped.camera_info"] += 1
            self._warn("skip.camera_info", f"{topic}: {exc}")
            return
        # Camera info rarely changes: forward it when it does, and every CAMERA_INFO_REPEAT_S.
        key, now = message.header.model_dump(exclude={"stamp_ns"}), time.monotonic()
        with self._lock:
            if self._last_info is not None and key == self._last_info[0] and now - self._last_info[1] < \
                    CAMERA_INFO_REPEAT_S:
                return
            self._last_info = (key, now)
            self.outbox.put(message)
            self.counts["forwarded.camera_info"] += 1
            if not self._camera_sent:
                self._camera_sent = True
                for image in self._waiting_images:
                    self.outbox.put(image)
                    self.counts[f"forwarded.{image.type}"] += 1
                self._waiting_images.clear()

    def on_initial_pose(self, msg: Any) -> None:
        """Post RViz's initial pose (`PoseWithCovarianceStamped` in "map" or "utm") to `POST /api/init`."""
        from bevpf_core.live import ros2 as conv

        if self._origin is None:
            _log.warning("initial pose ignored: no console state received yet (map origin unknown)")
            return
        try:
            pose = conv.initial_pose_from_msg(msg, origin_utm=self._origin, local_frame="map")
            post_initial_pose(self.rest_base, pose.to_request(), self.token)
            self.counts["initial_poses"] += 1
            _log.info("initial pose sent: %s", pose)
        except (ValueError, OSError) as exc:
            _log.error("initial pose not sent: %s", exc)

    # ------------------------------------------------------------------------------ to the robot

    def _on_state(self, state: dict | None) -> None:
        """A state of the console (None: the stream was lost): publish a new estimate, a changed health."""
        self._state = state
        if state is not None:
            msg, self._origin = pose_msg_from_state(state, types=self.types, frame_id=self.frame_id)
            estimate = state.get("estimate")
            key = None if msg is None else (state.get("timestamp_s"), estimate["x"], estimate["y"], estimate["theta"])
            if msg is not None and key != self._last_estimate:
                self._last_estimate = key
                self._publish_pose(msg)
                self.counts["poses"] += 1
        if health_status(state)[:2] != self._last_health:
            self._publish_health()

    def _publish_health(self) -> None:
        state = self._state
        with self._lock:
            self._last_health = health_status(state)[:2]
            self._publish_diagnostics(diagnostics_msg(state, types=self.types, stamp_ns=time.time_ns(),
                                                      hardware_id=f"bevpf console {self.rest_base}"))
            self.counts["diagnostics"] += 1

    # ------------------------------------------------------------------------------ threads

    def start(self) -> None:
        """Start the sender, the state follower and the health timer (daemon threads)."""
        for target in (self._send, self._follow_state, self._health_timer):
            thread = threading.Thread(target=target, daemon=True, name=f"bridge{target.__name__}")
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the threads (and log what was forwarded and published)."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout_s)
        _log.info("bridge stopped: %s; outbox dropped %s", dict(sorted(self.counts.items())), self.outbox.dropped)

    def _send(self) -> None:
        from bevpf_core.live.client import IngestClient, IngestConnectionError

        client = None
        while not self._stop.is_set():
            try:
                client = client or IngestClient(self.url, self.token)
                message = self.outbox.get(timeout=0.5)
                if message is not None:
                    client.send(message)
            except IngestConnectionError as exc:
                self._warn("ingest", f"ingest: {exc}; reconnecting in 2 s", every_s=10.0)
                client = None
                self.outbox.clear_images()
                self._stop.wait(2.0)
        if client is not None:
            client.close()

    def _follow_state(self) -> None:
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        while not self._stop.is_set():
            try:
                with connect(self.stream_url, additional_headers=headers, open_timeout=5) as ws:
                    while not self._stop.is_set():
                        try:
                            text = ws.recv(timeout=0.5)
                        except TimeoutError:
                            continue
                        self._on_state(json.loads(text))
            except Exception as exc:  # noqa: BLE001 - any failure: log, wait, reconnect
                self._on_state(None)
                self._warn("stream", f"state stream {self.stream_url}: {exc}; retrying in 2 s", every_s=10.0)
                self._stop.wait(2.0)

    def _health_timer(self) -> None:
        while not self._stop.wait(DIAGNOSTICS_PERIOD_S):
            self._publish_health()

    def _warn(self, key: str, text: str, every_s: float = 5.0, level: int = logging.WARNING) -> None:
        """Log a warning (or `level`), at most once per `every_s` for one key."""
        now = time.monotonic()
        if now - self._warned.get(key, -math.inf) >= every_s:
            self._warned[key] = now
            _log.log(level, text)


def argument_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """The options both transports take."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--source", default="default", help="source config name in configs/sources/ or a YAML file")
    parser.add_argument("--url", required=True, help="the console's ingest websocket, ws://HOST:PORT/api/ingest")
    parser.add_argument("--token-env", default="BEVPF_TOKEN", help="environment variable holding the token")
    parser.add_argument("--pose-topic", default="/bevpf/pose", help="where the estimate is published")
    parser.add_argument("--diagnostics-topic", default="/diagnostics", help="where the health is published")
    parser.add_argument("--initialpose-topic", default="/initialpose", help="RViz's initial pose topic")
    parser.add_argument("--frame-id", default="map", choices=("map", "utm"),
                        help="'map' (UTM − map origin) or 'utm'")
    parser.add_argument("--jpeg-quality", type=int, default=90, help="of raw colour images re-encoded")
    parser.add_argument("--odometry-best-effort", action="store_true", help="subscribe to odometry best effort")
    return parser


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    return argument_parser("ros2_bridge", __doc__.split("\n\n")[0]).parse_args(argv)


def load_source(args: argparse.Namespace) -> tuple[Any, str | None]:
    """The source config named by `--source`, and the token from `--token-env` (None when unset)."""
    from app.paths import config_file
    from bevpf_core.config.loader import load_section
    from bevpf_core.config.schema import SourceConfig

    return load_section(config_file("sources", args.source), SourceConfig), os.environ.get(args.token_env) or None


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - needs a ROS 2 installation
    import rclpy
    import tf2_ros
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Point, Pose, PoseWithCovariance, PoseWithCovarianceStamped, Quaternion
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from rclpy.time import Time as RosTime
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image, NavSatFix
    from std_msgs.msg import Header

    from bevpf_core.data.messages import matrix_from_transform
    from bevpf_core.live import ros2 as conv

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    args = parse_args(argv)
    source, token = load_source(args)
    classes = (Time, Header, Point, Quaternion, Pose, PoseWithCovariance, PoseWithCovarianceStamped)
    types = dict(zip(conv.POSE_MSG_TYPES, classes, strict=True))
    types.update(zip(DIAGNOSTIC_MSG_TYPES, (Time, Header, KeyValue, DiagnosticStatus, DiagnosticArray), strict=True))

    rclpy.init()
    node = Node("bevpf_bridge")
    tf_buffer = tf2_ros.Buffer()
    tf2_ros.TransformListener(tf_buffer, node)

    def lookup_extrinsic(robot_frame: str, camera_frame: str):
        try:
            return matrix_from_transform(tf_buffer.lookup_transform(robot_frame, camera_frame, RosTime()).transform)
        except tf2_ros.TransformException:
            return None

    pose_publisher = node.create_publisher(PoseWithCovarianceStamped, args.pose_topic, 10)
    diagnostics_publisher = node.create_publisher(DiagnosticArray, args.diagnostics_topic, 10)
    bridge = Bridge(source, url=args.url, token=token, types=types, publish_pose=pose_publisher.publish,
                    publish_diagnostics=diagnostics_publisher.publish, lookup_extrinsic=lookup_extrinsic,
                    frame_id=args.frame_id, jpeg_quality=args.jpeg_quality)

    def topic_type(topic: str) -> str:
        for _ in range(100):
            advertised = dict(node.get_topic_names_and_types()).get(topic)
            if advertised:
                return advertised[0]
            time.sleep(0.1)
        raise SystemExit(f"ros2_bridge: topic {topic} is not advertised (source config {args.source})")

    image_types = {"sensor_msgs/msg/Image": Image, "sensor_msgs/msg/CompressedImage": CompressedImage}
    odom_qos = QoSProfile(depth=100)
    if args.odometry_best_effort:
        odom_qos.reliability = ReliabilityPolicy.BEST_EFFORT
    for role, topic in bridge.topics.items():
        msg_type = {"camera_info": CameraInfo, "odometry": Odometry, "gps": NavSatFix}.get(role)
        if msg_type is None:
            advertised = topic_type(topic)
            if advertised not in image_types:
                raise SystemExit(f"ros2_bridge: {topic} ({role}) carries {advertised}; expected {' or '.join(image_types)}")
            msg_type = image_types[advertised]
        node.create_subscription(msg_type, topic, lambda msg, role=role: bridge.handle(role, msg),
                                 odom_qos if role == "odometry" else qos_profile_sensor_data)
    node.create_subscription(PoseWithCovarianceStamped, args.initialpose_topic, bridge.on_initial_pose, 10)
    bridge.start()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        bridge.stop()
        node.destroy_node()
        rclpy.shutdown()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())

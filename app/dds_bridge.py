"""The ROS 2 bridge over Cyclone DDS: no ROS install, the ROS 2 topics and types spoken on DDS directly.

ROS 2 nodes talk DDS on the wire: ROS topic `/a/b` is the DDS topic `rt/a/b`, ROS type
`sensor_msgs/msg/Image` the DDS type `sensor_msgs::msg::dds_::Image_`, serialised as plain CDR
(XCDR1, little-endian). This module defines those types with `cyclonedds.idl` (the fields, their
order and their IDL types as ROS 2 Humble's `.msg` files; `tests/live/test_dds_types.py` checks
each against rosbags' type definitions and its CDR serialiser) and runs `app.ros2_bridge.Bridge` on
a Cyclone DDS participant::

    pip install cyclonedds                     # 11.0.1: a manylinux wheel for CPython 3.11
    export BEVPF_TOKEN=...                     # the console's operator token, if it has one
    python -m app.dds_bridge --source default --url ws://CONSOLE:8080/api/ingest [--domain-id 0]

Any ROS 2 node on the same DDS domain (`--domain-id`, default `$ROS_DOMAIN_ID` else 0; rmw_cyclonedds
or any other DDS RMW over RTPS) sees it as the rclpy bridge: the same topics, types and QoS. Cyclone
reads its configuration from `CYCLONEDDS_URI` as usual (e.g. ``<General><Interfaces><NetworkInterface
name="lo"/></Interfaces></General>`` to stay on loopback).

QoS, as ROS 2's profiles: the sensor topics (rgb, depth, camera_info, gps) best effort, keep last 5,
volatile (`qos_profile_sensor_data`); odometry reliable, keep last 100 (`--odometry-best-effort`:
best effort); `/tf_static` reliable, transient local, keep last 100 (tf2's static listener);
`/initialpose` reliable, keep last 10; the pose and diagnostics writers reliable, keep last 10, volatile
(ROS's default). A reader whose QoS cannot match a writer's logs a warning.

The image topics' types (`Image` or `CompressedImage`) are read from DDS discovery (the writers'
type names), as the rclpy bridge reads them from the ROS graph; the camera extrinsic comes from the
source config, else from the transforms on the `tf_static` topic of the source config.
"""

# No `from __future__ import annotations` here: cyclonedds.idl reads the field annotations of the message
# classes at run time and resolves string annotations in this module's namespace, where `str` and
# `bool` are not.

import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, byte, float64, int8, int32, sequence, uint8, uint16, uint32

from app.ros2_bridge import Bridge, argument_parser, load_source

_log = logging.getLogger("bevpf.dds_bridge")

#: Seconds to wait for the image topics' writers to be discovered (their type names).
DISCOVERY_TIMEOUT_S = 10.0


# ------------------------------------------------------------------------------ the ROS 2 message types

@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header
    format: str
    data: sequence[uint8]


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest


@dataclass
class NavSatStatus(IdlStruct, typename="sensor_msgs::msg::dds_::NavSatStatus_"):
    status: int8
    service: uint16


@dataclass
class NavSatFix(IdlStruct, typename="sensor_msgs::msg::dds_::NavSatFix_"):
    header: Header
    status: NavSatStatus
    latitude: float64
    longitude: float64
    altitude: float64
    position_covariance: array[float64, 9]
    position_covariance_type: uint8


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class PoseWithCovarianceStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"):
    header: Header
    pose: PoseWithCovariance


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    OK = 0  # the level constants of diagnostic_msgs/DiagnosticStatus (not fields)
    WARN = 1
    ERROR = 2
    STALE = 3

    level: byte
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue]


@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header
    status: sequence[DiagnosticStatus]


def ros_type_name(dds_type_name: str) -> str:
    """The ROS 2 name of a DDS type name: `sensor_msgs::msg::dds_::Image_` → `sensor_msgs/msg/Image`."""
    parts = dds_type_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not all(parts) or len(parts[3]) < 2 or not parts[3].endswith("_"):
        raise ValueError(f"{dds_type_name!r} is not a ROS 2 DDS type name (package::msg::dds_::Name_)")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


#: The message classes by ROS 2 type name (`app.ros2_bridge.Bridge`'s `types`, and the bag player of the tests).
ROS_TYPES: dict[str, type[IdlStruct]] = {
    ros_type_name(cls.__idl_typename__): cls
    for cls in (Time, Header, Image, CompressedImage, RegionOfInterest, CameraInfo, NavSatStatus, NavSatFix,
                Point, Vector3, Quaternion, Pose, PoseWithCovariance, PoseWithCovarianceStamped, Twist,
                TwistWithCovariance, Odometry, Transform, TransformStamped, TFMessage, KeyValue, DiagnosticStatus,
                DiagnosticArray)
}
#: The types a role's topic may carry.
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "rgb": ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"),
    "depth": ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "odometry": ("nav_msgs/msg/Odometry",),
    "gps": ("sensor_msgs/msg/NavSatFix",),
}


def dds_topic(ros_topic: str) -> str:
    """The DDS topic of a ROS 2 topic (`/a/b` → `rt/a/b`; names relative to the root namespace alike).

    Raises:
        ValueError: an empty name, or one that needs a node to expand (`~`, `{node}`).
    """
    name = ros_topic.strip("/")
    if not name or "~" in name or "{" in name:
        raise ValueError(f"topic {ros_topic!r}: expected an absolute ROS 2 topic name such as /camera/image_raw")
    return f"rt/{name}"


def as_received(sample: Any) -> Any:
    """A sample as the converters read it: an image's `data` (a list off the wire) as a uint8 array."""
    if isinstance(sample, Image | CompressedImage):
        sample.data = np.frombuffer(bytes(sample.data), dtype=np.uint8)
    return sample


# ------------------------------------------------------------------------------ QoS

def sensor_qos():
    """ROS 2's `qos_profile_sensor_data`: best effort, keep last 5, volatile."""
    from cyclonedds.qos import Policy, Qos

    return Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5), Policy.Durability.Volatile)


def reliable_qos(depth: int = 10, *, transient_local: bool = False):
    """Reliable, keep last `depth`, volatile (ROS 2's default) or transient local (latched, as /tf_static)."""
    from cyclonedds.qos import Policy, Qos
    from cyclonedds.util import duration

    durability = Policy.Durability.TransientLocal if transient_local else Policy.Durability.Volatile
    return Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(depth), durability)


def reader_qos(role: str, *, odometry_best_effort: bool = False):
    """The QoS a role's topic is subscribed with (the rclpy bridge's)."""
    if role == "odometry":
        return sensor_qos() if odometry_best_effort else reliable_qos(100)
    return sensor_qos()


# ------------------------------------------------------------------------------ tf and discovery

class StaticTransforms:
    """The static transforms of `tf2_msgs/TFMessage`s (`/tf_static`), looked up through the tree.

    A `bevpf_core.geometry.tf_tree.TransformTree` (thread-safe) holds them; frame ids lose their leading slashes.
    """

    def __init__(self) -> None:
        from bevpf_core.geometry.tf_tree import TransformTree

        self._tree = TransformTree()

    def add(self, msg: Any) -> None:
        """Keep every transform of a `TFMessage` (a bad one is logged and skipped)."""
        from bevpf_core.data.messages import matrix_from_transform

        for tf in msg.transforms:
            parent, child = str(tf.header.frame_id).lstrip("/"), str(tf.child_frame_id).lstrip("/")
            try:
                T = matrix_from_transform(tf.transform)
            except ValueError as exc:
                _log.warning("tf %s -> %s skipped: %s", parent, child, exc)
                continue
            self._tree.add(parent, child, T)

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """`T_target_source` (4×4: coordinates in `source` → `target`) through the tree, None when unconnected."""
        return self._tree.lookup(target.lstrip("/"), source.lstrip("/"))


def advertised_types(participant: Any, topics: Iterable[str], *, timeout_s: float = DISCOVERY_TIMEOUT_S) -> dict[str, str]:
    """The ROS 2 type names of the writers discovered on DDS topics (as `rt/a/b`), waiting up to `timeout_s`.

    Returns:
        DDS topic → ROS 2 type name, for the topics whose writers were seen (the first writer's type).
    """
    from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication
    from cyclonedds.builtin_types import DcpsEndpoint

    wanted, found = set(topics), {}
    reader = BuiltinDataReader(participant, BuiltinTopicDcpsPublication)
    deadline = time.monotonic() + timeout_s
    while wanted - found.keys() and time.monotonic() < deadline:
        for sample in reader.take(N=256):
            if isinstance(sample, DcpsEndpoint) and sample.topic_name in wanted and sample.topic_name not in found:
                try:
                    found[sample.topic_name] = ros_type_name(sample.type_name)
                except ValueError:
                    _log.warning("%s: a writer of type %r (not a ROS 2 type) ignored", sample.topic_name,
                                 sample.type_name)
        time.sleep(0.05)
    return found


# ------------------------------------------------------------------------------ the bridge

def parse_args(argv: list[str] | None = None):
    parser = argument_parser("dds_bridge", __doc__.split("\n\n")[0])
    parser.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID") or 0),
                        help="the DDS domain (ROS_DOMAIN_ID; default $ROS_DOMAIN_ID, else 0)")
    return parser.parse_args(argv)


def _incompatible_qos(topic: str) -> Callable[..., None]:
    def warn(_reader: Any, status: Any) -> None:
        _log.warning("%s: a writer's QoS does not match this reader's (policy id %s); for a best-effort odometry "
                     "publisher pass --odometry-best-effort", topic, status.last_policy_id)
    return warn


def main(argv: list[str] | None = None) -> int:
    """Run the bridge until SIGINT / SIGTERM (exit status 0; 2 when an image topic has no writer)."""
    from cyclonedds.core import InstanceState, Listener, ReadCondition, SampleState, ViewState, WaitSet
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    args = parse_args(argv)
    source, token = load_source(args)
    participant = DomainParticipant(args.domain_id)
    pose_writer = DataWriter(participant, Topic(participant, dds_topic(args.pose_topic), PoseWithCovarianceStamped),
                             reliable_qos())
    diagnostics_writer = DataWriter(participant, Topic(participant, dds_topic(args.diagnostics_topic),
                                                       DiagnosticArray), reliable_qos())
    transforms = StaticTransforms()
    bridge = Bridge(source, url=args.url, token=token, types=ROS_TYPES, publish_pose=pose_writer.write,
                    publish_diagnostics=diagnostics_writer.write, lookup_extrinsic=transforms.lookup,
                    frame_id=args.frame_id, jpeg_quality=args.jpeg_quality)

    image_topics = {dds_topic(t) for role, t in bridge.topics.items() if len(ROLE_TYPES[role]) > 1}
    types = advertised_types(participant, image_topics)
    readers: list[tuple[Any, Callable[[Any], None]]] = []

    def subscribe(topic: str, msg_type: type, qos: Any, handle: Callable[[Any], None]) -> None:
        reader = DataReader(participant, Topic(participant, dds_topic(topic), msg_type), qos,
                            listener=Listener(on_requested_incompatible_qos=_incompatible_qos(topic)))
        readers.append((reader, handle))

    if source.topics.tf_static:  # first: the extrinsic is there before the camera info
        subscribe(source.topics.tf_static, TFMessage, reliable_qos(100, transient_local=True), transforms.add)
    for role, topic in bridge.topics.items():
        if dds_topic(topic) in image_topics and dds_topic(topic) not in types:
            _log.error("%s (%s): no writer discovered in %g s on DDS domain %d (check ROS_DOMAIN_ID / "
                       "CYCLONEDDS_URI)", topic, role, DISCOVERY_TIMEOUT_S, args.domain_id)
            return 2
        type_name = types.get(dds_topic(topic), ROLE_TYPES[role][0])
        if type_name not in ROLE_TYPES[role]:
            _log.error("%s (%s): its writer publishes %s; expected %s", topic, role, type_name,
                       " or ".join(ROLE_TYPES[role]))
            return 2
        subscribe(topic, ROS_TYPES[type_name], reader_qos(role, odometry_best_effort=args.odometry_best_effort),
                  lambda msg, role=role: bridge.handle(role, msg))
    subscribe(args.initialpose_topic, PoseWithCovarianceStamped, reliable_qos(), bridge.on_initial_pose)

    waitset = WaitSet(participant)
    conditions = [ReadCondition(reader, SampleState.NotRead | ViewState.Any | InstanceState.Any) for reader, _ in readers]
    for condition in conditions:  # (kept referenced: a condition garbage-collected is deleted)
        waitset.attach(condition)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    _log.info("bridging DDS domain %d (%s) to %s", args.domain_id,
              ", ".join(f"{role} {t}" for role, t in bridge.topics.items()), args.url)
    bridge.start()
    try:
        while not stop.is_set():
            waitset.wait(duration(milliseconds=200))
            for reader, handle in readers:
                for sample in reader.take(N=64):
                    if isinstance(sample, IdlStruct):  # not an InvalidSample (a writer gone)
                        handle(as_received(sample))
    except KeyboardInterrupt:
        pass
    finally:
        bridge.stop()
    return 0


if __name__ == "__main__":  # python -m app.dds_bridge
    sys.exit(main())

"""The ROS 2 message types of the DDS bridge (`app.dds_bridge`) against rosbags' ROS 2 Humble type
definitions and CDR serialiser: the same fields in the same order with the same IDL types, and the
same bytes on the wire both ways (so a real ROS 2 node interoperates); tf and topic names. No mocks: real messages of a generated world's bag and seeded random ones."""

from __future__ import annotations

import dataclasses
import typing

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

cyclonedds = pytest.importorskip("cyclonedds")
from cyclonedds.idl.types import array, byte, float32, float64, int8, int16, int32, int64, sequence  # noqa: E402
from cyclonedds.idl.types import uint8, uint16, uint32, uint64  # noqa: E402

from app import dds_bridge  # noqa: E402
from app.ros2_bridge import diagnostics_msg  # noqa: E402
from bevpf_core.data import open_log  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
_BASE = {"bool": bool, "byte": byte, "char": uint8, "int8": int8, "uint8": uint8, "int16": int16, "uint16": uint16,
         "int32": int32, "uint32": uint32, "int64": int64, "uint64": uint64, "float32": float32, "float64": float64,
         "string": str}
_DTYPES = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
           "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
           "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def expected_annotation(fielddef):
    """The cyclonedds annotation of a rosbags field definition (Nodetype BASE 1, NAME 2, ARRAY 3, SEQUENCE 4)."""
    kind, detail = fielddef
    if kind == 1:
        return _BASE[detail[0]]
    if kind == 2:
        return dds_bridge.ROS_TYPES[detail]
    sub = expected_annotation(detail[0])
    return array[sub, detail[1]] if kind == 3 else sequence[sub]


@pytest.mark.parametrize("name", sorted(dds_bridge.ROS_TYPES))
def test_each_dds_type_has_the_ros2_fields_in_order(name):
    cls = dds_bridge.ROS_TYPES[name]
    assert cls.__idl_typename__ == "::".join(name.split("/")[:2] + ["dds_", name.split("/")[2] + "_"])
    hints = typing.get_type_hints(cls, include_extras=True)
    ours = [(f.name, hints[f.name]) for f in dataclasses.fields(cls)]
    theirs = [(field, expected_annotation(fielddef)) for field, fielddef in TS.fielddefs[name][1]]
    assert ours == theirs
    for constant, _, value in TS.fielddefs[name][0]:  # DiagnosticStatus.OK …: Bridge reads levels off the class
        if name.startswith("diagnostic_msgs"):
            assert getattr(cls, constant) == value


def random_value(fielddef, rng):
    kind, detail = fielddef
    if kind == 1:
        base = detail[0]
        if base == "string":
            return "".join(rng.choice(list("abcxyz/_ éü→"), size=int(rng.integers(0, 12))))
        if base == "bool":
            return bool(rng.integers(0, 2))
        if base.startswith("float"):
            return float(np.asarray(rng.normal() * 1e3, dtype=_DTYPES[base]))
        info = np.iinfo(_DTYPES[base])
        if base == "byte":  # an octet, 0–255 (rclpy: bytes); rosbags packs it signed, so both agree on 0–127
            return int(rng.integers(0, 128))
        return int(rng.integers(info.min, info.max, endpoint=True, dtype=np.int64 if info.min < 0 else np.uint64))
    if kind == 2:
        return random_message(detail, rng)
    length = detail[1] if kind == 3 else int(rng.integers(0, 4 if detail[0][0] == 2 else 40))
    if detail[0][0] == 1 and detail[0][1][0] != "string":
        return np.array([random_value(detail[0], rng) for _ in range(length)], dtype=_DTYPES[detail[0][1][0]])
    return [random_value(detail[0], rng) for _ in range(length)]


def random_message(name, rng):
    """A rosbags message of type `name` with seeded random values in every field."""
    return TS.types[name](**{field: random_value(fielddef, rng) for field, fielddef in TS.fielddefs[name][1]})


def plain(value):
    """A message (either library's) as nested dicts and lists: its fields (ROS 2 field names are lower case;
    rosbags' constants, upper case, may show up as dataclass fields)."""
    if dataclasses.is_dataclass(value):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.name != "__msgtype__" and not f.name.isupper()}
    if isinstance(value, list | tuple | np.ndarray | bytes):
        return [plain(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    return value


@pytest.mark.parametrize("name", sorted(dds_bridge.ROS_TYPES))
def test_the_cdr_bytes_are_rosbags_bytes_both_ways(name):
    cls = dds_bridge.ROS_TYPES[name]
    rng = np.random.default_rng(sum(map(ord, name)))
    for _ in range(5):
        msg = random_message(name, rng)
        raw = bytes(TS.serialize_cdr(msg, name))
        ours = cls.deserialize(raw)
        assert plain(ours) == plain(msg)
        assert ours.serialize() == raw
        assert plain(TS.deserialize_cdr(ours.serialize(), name)) == plain(msg)


def test_a_bags_messages_decode_as_the_dds_types(live_bag):
    """Every message of a generated world's bag (as ROS 2 nodes wrote it, rosbags' CDR) is read by the
    DDS types and written back to the same bytes."""
    seen = set()
    with AnyReader([live_bag]) as reader:
        for conn, _, raw in reader.messages():
            msg = dds_bridge.ROS_TYPES[conn.msgtype].deserialize(raw)
            assert msg.serialize() == bytes(raw), conn.topic
            seen.add(conn.msgtype)
    assert {"sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo", "nav_msgs/msg/Odometry",
            "sensor_msgs/msg/NavSatFix", "tf2_msgs/msg/TFMessage"} <= seen


def test_the_static_transforms_give_the_bags_extrinsic(live_bag):
    log = open_log(live_bag)
    transforms = dds_bridge.StaticTransforms()
    with AnyReader([live_bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/tf_static"]
        for conn, _, raw in reader.messages(connections=conns):
            transforms.add(dds_bridge.TFMessage.deserialize(raw))
        rgb = [c for c in reader.connections if c.topic == "/camera/color/image_raw"]
        _, _, raw = next(reader.messages(connections=rgb))
    camera = dds_bridge.CompressedImage.deserialize(raw).header.frame_id  # as the bridge looks it up
    T = transforms.lookup("base_link", camera)
    assert T is not None
    np.testing.assert_allclose(T, log[0].T_robot_camera, atol=1e-9)
    np.testing.assert_allclose(transforms.lookup(camera, "base_link"), np.linalg.inv(T), atol=1e-9)
    assert transforms.lookup("base_link", "no_such_frame") is None


def test_ros_names_become_dds_names():
    assert dds_bridge.dds_topic("/camera/color/image_raw") == "rt/camera/color/image_raw"
    assert dds_bridge.dds_topic("diagnostics") == "rt/diagnostics"
    for bad in ("", "/", "~/pose"):
        with pytest.raises(ValueError, match="absolute ROS 2 topic"):
            dds_bridge.dds_topic(bad)
    assert dds_bridge.ros_type_name("nav_msgs::msg::dds_::Odometry_") == "nav_msgs/msg/Odometry"
    for bad in ("Odometry", "nav_msgs::msg::Odometry_", "nav_msgs::msg::dds_::Odometry", "a::b::dds_::_"):
        with pytest.raises(ValueError, match="not a ROS 2 DDS type name"):
            dds_bridge.ros_type_name(bad)


def test_the_health_goes_out_in_the_dds_types_as_rosbags_reads_it():
    state = {"frame_index": 3, "health": {"state": "lost", "reason": "score dropped 3.4σ", "frame": 3}}
    msg = diagnostics_msg(state, types=dds_bridge.ROS_TYPES, stamp_ns=5_000_000_007, hardware_id="bevpf")
    back = TS.deserialize_cdr(msg.serialize(), "diagnostic_msgs/msg/DiagnosticArray")
    assert plain(back) == plain(diagnostics_msg(state, types=TS.types, stamp_ns=5_000_000_007, hardware_id="bevpf"))
    assert back.status[0].level == 2 and back.status[0].message == "score dropped 3.4σ"


def test_the_dds_bridge_takes_the_bridge_options_and_a_domain(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    args = dds_bridge.parse_args(["--url", "ws://h:1/api/ingest"])
    assert (args.domain_id, args.pose_topic, args.diagnostics_topic, args.source) == (
        42, "/bevpf/pose", "/diagnostics", "default")
    assert dds_bridge.parse_args(["--url", "ws://h:1/api/ingest", "--domain-id", "7"]).domain_id == 7

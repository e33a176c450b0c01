"""The wire format: round trips, every framing refusal by name, random bytes never escape as other errors."""

from __future__ import annotations

import json
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bevpf_core.live.schema import (
    SCHEMA_VERSION,
    CameraInfoHeader,
    DepthHeader,
    GpsHeader,
    IngestLimits,
    MessageRejected,
    OdometryHeader,
    RgbHeader,
    StatusReply,
    StatusRequest,
    Welcome,
    decode_message,
    decode_server_message,
    encode_message,
)

HEADERS = [
    (RgbHeader(stamp_ns=1_692_090_000_123_456_789, encoding="jpeg", frame_id="cam", seq=7), b"\xff\xd8jpegdata"),
    (DepthHeader(stamp_ns=5, encoding="float32", width=2, height=1), b"\x00" * 8),
    (DepthHeader(stamp_ns=5, encoding="png16", scale_m_per_unit=0.0002), b"\x89PNG"),
    (OdometryHeader(stamp_ns=10, x=1.5, y=-2.25, yaw=3.0), b""),
    (CameraInfoHeader(stamp_ns=1, width=96, height=72, K=[[48, 0, 47.5], [0, 48, 35.5], [0, 0, 1]],
                      T_robot_camera=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), b""),
    (GpsHeader(stamp_ns=3, latitude_deg=40.45, longitude_deg=-79.78, cov_en_m2=[[4, 0], [0, 4]]), b""),
    (StatusRequest(seq=3), b""),
]


def frame(obj, payload: bytes = b"") -> bytes:
    body = json.dumps(obj).encode()
    return struct.pack(">I", len(body)) + body + payload


def reason_of(data, limits=None) -> str:
    with pytest.raises(MessageRejected) as info:
        decode_message(data, limits)
    return info.value.reason


@pytest.mark.parametrize("header,payload", HEADERS, ids=lambda v: getattr(v, "type", ""))
def test_every_type_round_trips_binary_and_payload_free_types_as_text(header, payload):
    message = decode_message(encode_message(header, payload))
    assert message.header == header and message.payload == payload and message.type == header.type
    if not payload:
        assert decode_message(header.model_dump_json()).header == header


def test_stamps_are_exact_integers_on_the_wire():
    stamp = 1_692_090_000_123_456_789  # float64 seconds would lose the last ~100 ns
    message = decode_message(encode_message(OdometryHeader(stamp_ns=stamp, x=0, y=0, yaw=0)))
    assert message.header.stamp_ns == stamp


def test_framing_refusals_are_named():
    limits = IngestLimits(max_message_bytes=1000, max_header_bytes=100)
    odom = {"v": 1, "type": "odometry", "stamp_ns": 1, "x": 0, "y": 0, "yaw": 0}
    assert reason_of(b"\x00" * 1001, limits) == "message.too_large"
    assert reason_of(b"\x00\x00", limits) == "message.truncated"
    assert reason_of(struct.pack(">I", 50) + b"{}", limits) == "message.truncated"
    assert reason_of(struct.pack(">I", 101) + b" " * 101, limits) == "message.header_too_large"
    assert reason_of("x" * 101, limits) == "message.header_too_large"
    assert reason_of(frame(odom)[:4] + b"\xff\xfe" + frame(odom)[6:]) == "message.header_not_json"
    assert reason_of("[1, 2]") == "message.header_not_json"
    assert reason_of(json.dumps({**odom, "v": 2})) == "message.unsupported_version"
    assert reason_of(json.dumps({k: v for k, v in odom.items() if k != "v"})) == "message.unsupported_version"
    assert reason_of(json.dumps({**odom, "type": "lidar"})) == "message.unknown_type"
    assert reason_of(frame({"v": 1, "type": "rgb", "stamp_ns": 1, "encoding": "jpeg"})) == "rgb.missing_payload"
    assert reason_of(frame(odom, b"extra")) == "odometry.unexpected_payload"


@pytest.mark.parametrize(
    "change,field",
    [
        ({"x": float("nan")}, "x"),
        ({"yaw": float("inf")}, "yaw"),
        ({"stamp_ns": -1}, "stamp_ns"),
        ({"stamp_ns": 1.5}, "stamp_ns"),
        ({"x": "1.0"}, "x"),
        ({"speed": 3.0}, "speed"),
    ],
)
def test_invalid_fields_are_refused_naming_the_field(change, field):
    odom = {"v": 1, "type": "odometry", "stamp_ns": 1, "x": 0.0, "y": 0.0, "yaw": 0.0, **change}
    with pytest.raises(MessageRejected) as info:
        decode_message(json.dumps(odom))  # json writes NaN / Infinity literals
    assert info.value.reason == "odometry.invalid"
    assert f"'{field}'" in info.value.detail


def test_type_specific_rules():
    with pytest.raises(MessageRejected, match="float32 depth needs width and height"):
        decode_message(frame({"v": 1, "type": "depth", "stamp_ns": 1, "encoding": "float32"}, b"1234"))
    with pytest.raises(MessageRejected, match="'latitude_deg'") as info:
        decode_message(json.dumps({"v": 1, "type": "gps", "stamp_ns": 1, "latitude_deg": 91, "longitude_deg": 0}))
    assert info.value.reason == "gps.invalid"
    bad_k = {"v": 1, "type": "camera_info", "stamp_ns": 1, "width": 4, "height": 4, "K": [[1, 0], [0, 1]]}
    assert reason_of(json.dumps(bad_k)) == "camera_info.invalid"


def test_server_messages_parse():
    welcome = Welcome(max_message_bytes=10, max_header_bytes=5)
    assert decode_server_message(welcome.model_dump_json()) == welcome
    status = StatusReply(seq=4, received=3, rejected={"rgb.corrupt": 1}, last_rejection={"reason": "rgb.corrupt"})
    assert decode_server_message(status.model_dump_json()) == status
    assert welcome.schema_version == SCHEMA_VERSION
    with pytest.raises(ValueError):
        decode_server_message('{"v": 1, "type": "odometry"}')


@settings(max_examples=1500, deadline=None, derandomize=True)
@given(st.one_of(st.binary(max_size=300), st.text(max_size=200)))
def test_random_messages_parse_or_are_refused_by_name(data):
    try:
        decode_message(data, IngestLimits(max_message_bytes=256, max_header_bytes=128))
    except MessageRejected as exc:
        assert exc.reason.count(".") == 1 and exc.detail


@settings(max_examples=800, deadline=None, derandomize=True)
@given(st.dictionaries(
    st.sampled_from(["v", "type", "stamp_ns", "x", "y", "yaw", "encoding", "width", "height", "K", "seq", "has_fix",
                     "latitude_deg", "longitude_deg", "cov_en_m2", "scale_m_per_unit"]),
    st.one_of(st.none(), st.booleans(), st.integers(-2, 2**64), st.floats(), st.text(max_size=5),
              st.sampled_from(["rgb", "depth", "odometry", "gps", "camera_info", "status_request", "jpeg", "png16"]),
              st.just(1), st.lists(st.lists(st.floats(), max_size=4), max_size=4)),
    max_size=10,
), st.binary(max_size=20))
def test_random_headers_parse_or_are_refused_by_name(obj, payload):
    try:
        message = decode_message(frame(obj, payload))
    except MessageRejected as exc:
        assert exc.reason.split(".")[0] in ("message", "rgb", "depth", "odometry", "gps", "camera_info",
                                            "status_request")
    else:
        assert message.header.v == SCHEMA_VERSION

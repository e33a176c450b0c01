"""`decode_message` refuses every bad message by name: nothing but `MessageRejected` leaves it, whatever the bytes.

Hostile headers that used to escape as other exceptions (and close the ingest link): a 30 000-deep JSON
header (`RecursionError` in the parser), a 5 000-digit integer (`ValueError`, the interpreter's digit
limit), a text message holding a lone surrogate (`UnicodeEncodeError`); and ones that reached later code:
a key holding a lone surrogate (quoted in the refusal's detail, which then could not be encoded), a
UTF-16 header (accepted). Then non-finite numbers in every float field, truncated frames, and a fuzz.
"""

from __future__ import annotations

import json
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bevpf_core.live.schema import (
    MAX_HEADER_DEPTH,
    MAX_INTEGER_DIGITS,
    MESSAGE_TYPES,
    CameraInfoHeader,
    DepthHeader,
    GpsHeader,
    MessageRejected,
    OdometryHeader,
    StatusReply,
    decode_message,
    encode_message,
)

ODOMETRY = '{"v": 1, "type": "odometry", "stamp_ns": 5, "x": 1.0, "y": 2.0, "yaw": 0.5'
"""An odometry header without its closing brace: a test appends a field and the brace."""


def framed(header: str | bytes, payload: bytes = b"") -> bytes:
    raw = header.encode("utf-8") if isinstance(header, str) else header
    return struct.pack(">I", len(raw)) + raw + payload


def refusal(data: bytes | str) -> MessageRejected:
    with pytest.raises(MessageRejected) as info:
        decode_message(data)
    return info.value


def deep_header(depth: int) -> str:
    return '{"v": 1, "type": "status_request", "x": ' + "[" * depth + "]" * depth + "}"


HOSTILE = {
    "30 000-deep header (binary)": (framed(deep_header(30_000)), "message.header_too_deep"),
    "30 000-deep header (text)": (deep_header(30_000), "message.header_too_deep"),
    "10 000-deep objects": ('{"v": 1, "a": ' + '{"":' * 10_000 + "1" + "}" * 10_001, "message.header_too_deep"),
    "5 000-digit stamp": (ODOMETRY.replace('"stamp_ns": 5', '"stamp_ns": ' + "9" * 5000) + "}",
                          "message.integer_too_long"),
    "5 000-digit negative integer in an unknown field": (ODOMETRY + ', "n": -' + "1" * 5000 + "}",
                                                         "message.integer_too_long"),
    "lone surrogate in a value": (ODOMETRY + r', "frame_id": "base\ud800"}', "message.invalid_unicode"),
    "lone low surrogate in a value (binary)": (framed(ODOMETRY + r', "frame_id": "\udc00x"}'),
                                               "message.invalid_unicode"),
    "lone surrogate in a key": (ODOMETRY + r', "\udfff": 1}', "message.invalid_unicode"),
    "lone surrogate in a nested string": ('{"v": 1, "type": "camera_info", "distortion": ["\\ud800"]}',
                                          "message.invalid_unicode"),
    "text message holding a lone surrogate": (ODOMETRY + "}\ud800", "message.invalid_unicode"),
    "UTF-16 header": (framed('{"v": 1, "type": "status_request"}'.encode("utf-16")), "message.header_not_json"),
    "UTF-8-encoded surrogate bytes": (framed(b'{"v": 1, "type": "status_request", "frame_id": "\xed\xa0\x80"}'),
                                      "message.header_not_json"),
    "NaN literal": (ODOMETRY.replace('"x": 1.0', '"x": NaN') + "}", "odometry.invalid"),
    "number overflowing to inf": (ODOMETRY.replace('"yaw": 0.5', '"yaw": -1e400') + "}", "odometry.invalid"),
    "header length beyond the message": (struct.pack(">I", 40) + b'{"v": 1}', "message.truncated"),
    "three bytes": (b"\x00\x00\x00", "message.truncated"),
}


@pytest.mark.parametrize("name", HOSTILE)
def test_a_hostile_header_is_refused_by_name_with_a_short_ascii_detail(name):
    data, expected = HOSTILE[name]
    exc = refusal(data)
    assert exc.reason == expected, (exc.reason, exc.detail)
    # The detail goes back to the robot in `status` and into the console's counters: it must encode.
    assert exc.detail.isascii() and len(exc.detail) < 400, exc.detail
    StatusReply(received=1, rejected={exc.reason: 1},
                last_rejection={"reason": exc.reason, "detail": exc.detail}).model_dump_json()


def test_the_limits_leave_every_valid_header_alone():
    deepest = CameraInfoHeader(stamp_ns=2**63 - 1, width=4, height=4, K=[[2.0, 0, 2], [0, 2.0, 2], [0, 0, 1]],
                               T_robot_camera=[[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                               seq=2**63 - 1, frame_id="caméra [{\"} ✓ 😀")
    assert decode_message(encode_message(deepest)).header == deepest
    # Brackets and escaped quotes inside strings do not count as nesting; a surrogate pair is one character.
    header = ODOMETRY + r', "frame_id": "' + "[" * 50 + r'\"{{ \ud83d\ude00"}'
    assert decode_message(header).header.frame_id == "[" * 50 + '"{{ 😀'
    # Nesting up to MAX_HEADER_DEPTH is parsed (and then refused by the schema), one more is not.
    inner = MAX_HEADER_DEPTH - 1  # the header object itself is one level
    at_limit = '{"v": 1, "type": "status_request", "x": ' + "[" * inner + "]" * inner + "}"
    assert refusal(at_limit).reason == "status_request.invalid"
    assert refusal(deep_header(MAX_HEADER_DEPTH)).reason == "message.header_too_deep"
    longest = "9" * MAX_INTEGER_DIGITS
    assert refusal(ODOMETRY.replace('"stamp_ns": 5', f'"stamp_ns": {longest}') + "}").reason == "odometry.invalid"


FLOAT_FIELDS = [
    ("odometry", {"stamp_ns": 1, "x": 0.0, "y": 0.0, "yaw": 0.0}, ["x", "y", "yaw"]),
    ("gps", {"stamp_ns": 1, "latitude_deg": 1.0, "longitude_deg": 1.0, "altitude_m": 1.0,
             "cov_en_m2": [[1.0, 0.0], [0.0, 1.0]]}, ["latitude_deg", "longitude_deg", "altitude_m", "cov_en_m2.1.0"]),
    ("camera_info", {"stamp_ns": 1, "width": 4, "height": 4, "K": [[2.0, 0.0, 2.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]],
                     "distortion": [0.0, 0.0], "T_robot_camera": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],
                                                                  [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]},
     ["K.0.0", "distortion.1", "T_robot_camera.2.3"]),
    ("depth", {"stamp_ns": 1, "encoding": "png16", "scale_m_per_unit": 0.001}, ["scale_m_per_unit"]),
]


@pytest.mark.parametrize("kind,fields,paths", FLOAT_FIELDS, ids=[k for k, _, _ in FLOAT_FIELDS])
@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_a_non_finite_number_in_any_float_field_is_refused_naming_it(kind, fields, paths, literal):
    assert {kind} <= set(MESSAGE_TYPES)
    payload = b"\x89PNG" if kind == "depth" else b""
    decode_message(framed(json.dumps({"v": 1, "type": kind, **fields}), payload))  # valid as it stands
    for path in paths:
        obj = json.loads(json.dumps(fields))
        *parents, last = path.split(".")
        node = obj
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node[part]
        node[int(last) if isinstance(node, list) else last] = "@"
        text = json.dumps({"v": 1, "type": kind, **obj}).replace('"@"', literal)
        exc = refusal(framed(text, payload))
        assert exc.reason == f"{kind}.invalid" and f"field '{path}'" in exc.detail, (path, exc.detail)


def test_every_truncation_of_a_framed_message_is_refused_or_decodes():
    message = encode_message(DepthHeader(stamp_ns=7, encoding="png16", frame_id="d"), b"\x89PNG-payload")
    header_end = 4 + struct.unpack(">I", message[:4])[0]
    for cut in range(len(message)):
        if cut <= header_end:
            assert refusal(message[:cut]).reason in ("message.truncated", "depth.missing_payload"), cut
        else:
            assert decode_message(message[:cut]).payload == message[header_end:cut]
    for header in (OdometryHeader(stamp_ns=1, x=0.0, y=0.0, yaw=0.0), GpsHeader(stamp_ns=1, latitude_deg=1.0,
                                                                               longitude_deg=2.0)):
        data = encode_message(header)
        assert decode_message(data).header == header
        assert {refusal(data[:cut]).reason for cut in range(len(data))} == {"message.truncated"}


_TOKENS = ['{', '}', '[', ']', ',', ':', '"', '\\', r'\ud800', r'\udc00', r'\ud83d\ude00', "NaN", "-Infinity",
           "1e400", "9" * 5000, "-0", "1.5", "true", "null", '"v"', "1", '"type"', '"odometry"', '"stamp_ns"',
           "[" * 2000, "]" * 2000, "\ud800", "é", "\x00"]


@settings(max_examples=600, deadline=None, derandomize=True)
@given(st.lists(st.sampled_from(_TOKENS), max_size=40), st.booleans(), st.integers(0, 8))
def test_spliced_json_is_only_ever_refused_by_name(tokens, binary, cut):
    text = ODOMETRY + ", " + "".join(tokens) + "}"
    data: bytes | str = text
    if binary:
        raw = text.encode("utf-8", "surrogatepass")
        data = framed(raw)[: len(raw) + 4 - cut]
    try:
        decode_message(data)
    except MessageRejected as exc:
        assert exc.reason != "message.undecodable", exc.detail  # every failure here is one the module names
        assert exc.detail.isascii()


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=300))
def test_random_bytes_are_only_ever_refused_by_name(data):
    for message in (framed(data), data):
        try:
            decode_message(message)
        except MessageRejected as exc:
            assert exc.reason.startswith("message.") or exc.reason.split(".")[0] in MESSAGE_TYPES, exc.reason
            assert exc.reason != "message.undecodable", exc.detail

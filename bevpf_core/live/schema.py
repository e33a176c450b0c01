"""The live-ingest wire format: versioned message headers (pydantic) and the binary framing.

A robot (or `bevpf replay`, or the ROS 2 bridge) streams its sensors to the console over one
websocket. Every websocket message carries one sensor message:

* **binary**: a 4-byte big-endian unsigned header length `n`, then `n` bytes of UTF-8 JSON (the
  header), then the payload (the rest of the message: an encoded image, or nothing);
* **text**: the JSON header alone (for the payload-free types: odometry, camera info, GPS, status).

The header is a JSON object with `"v"` (the schema version, `SCHEMA_VERSION`), `"type"` and the
fields of that type below. Unknown fields are errors, numbers must be finite, and stamps are integer
nanoseconds of the robot's clock (the one its odometry uses).

Types and fields (`?`: optional); only `rgb` and `depth` have a payload:

* `rgb`: `stamp_ns`, `encoding` ("jpeg" | "png"), `frame_id`?. Payload: the JPEG / PNG file (8-bit
  colour or grey).
* `depth`: `stamp_ns`, `encoding` ("png16" | "float32"), `width`?, `height`? (required for float32),
  `scale_m_per_unit`? (png16; default: the source config's, 0.001 = mm), `frame_id`?. Payload: a
  single-channel 16-bit PNG, or `width · height` little-endian float32 metres, row-major.
* `odometry`: `stamp_ns`, `x`, `y` (m), `yaw` (rad, CCW), `frame_id`?.
* `camera_info`: `stamp_ns`, `width`, `height`, `K` (3×3, rows), `distortion`?, `T_robot_camera`?
  (4×4, rows, camera optical → robot), `frame_id`?.
* `gps`: `stamp_ns`, `latitude_deg`, `longitude_deg`, `altitude_m`?, `cov_en_m2`? (2×2 east/north m²;
  absent: unknown), `has_fix` (default true), `frame_id`?.
* `status_request`: the server answers with a `status` message.

Every client message may carry `seq` (an integer the server echoes in its answers). The server sends
JSON text messages back: `welcome` on connect (its schema version and limits) and `status` (the
connection's counters and the last rejection), on `status_request` and at most once per status
interval after a rejection.

Convention:
    Stamps: int nanoseconds (no float rounding). Odometry poses are planar `(x, y, yaw)` in the
    odometry frame (x forward, y left, yaw counter-clockwise, radians). `T_robot_camera` maps
    camera-optical coordinates (z forward, x right, y down) into the robot frame. Depth is metres
    after scaling; 0, NaN, ±inf (float32) and 65535 (png16) are invalid pixels.

`decode_message` turns every way a message can fail to decode into a `MessageRejected` (the
endpoint counts it and the connection stays open); nothing else escapes it. Rejection reasons
(`MessageRejected.reason`) are "<where>.<what>" strings:

* "message.too_large": over `IngestLimits.max_message_bytes`;
* "message.truncated": a binary message shorter than its 4-byte header length, or than the header
  that length announces;
* "message.header_too_large": a header (or text message) over `IngestLimits.max_header_bytes`;
* "message.header_too_deep": arrays and objects nested deeper than `MAX_HEADER_DEPTH` (checked on the
  raw bytes, before parsing: a 30 000-deep header would exhaust the parser's recursion);
* "message.header_not_json": not UTF-8, not JSON, or not a JSON object;
* "message.integer_too_long": an integer of more than `MAX_INTEGER_DIGITS` digits (refused while
  parsing: the interpreter refuses to convert one over 4 300 digits, and no field holds one over 19);
* "message.invalid_unicode": a string or key holding a lone UTF-16 surrogate (a ``\\ud800`` escape
  without its pair), which UTF-8 cannot encode, or a text message that holds one;
* "message.unsupported_version", "message.unknown_type": field `v` or `type`;
* "<type>.invalid": a field is missing, of the wrong type, out of range or not finite (NaN, ±inf, a
  number that overflows to inf): the detail names it;
* "<type>.missing_payload", "<type>.unexpected_payload": rgb / depth without an image, others with one;
* "message.undecodable": any other failure while decoding (a bug of these checks: the detail names the
  exception).

Details quote what the sender sent only through `repr`, shortened: they are ASCII-safe and short.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

__all__ = [
    "AnyHeader",
    "CameraInfoHeader",
    "DepthHeader",
    "GpsHeader",
    "IngestLimits",
    "IngestMessage",
    "MAX_HEADER_DEPTH",
    "MAX_INTEGER_DIGITS",
    "MESSAGE_TYPES",
    "MessageRejected",
    "OdometryHeader",
    "RgbHeader",
    "SCHEMA_VERSION",
    "StatusReply",
    "StatusRequest",
    "Welcome",
    "decode_message",
    "decode_server_message",
    "encode_message",
]

#: The version of this wire format; a message with another `"v"` is rejected.
SCHEMA_VERSION = 1
#: Deepest nesting of arrays and objects in a header; the deepest valid one (camera_info's `K`: the
#: object, the matrix, its rows) has 3.
MAX_HEADER_DEPTH = 8
#: Most digits of an integer in a header; the largest valid one (a stamp, 2⁶³ − 1) has 19.
MAX_INTEGER_DIGITS = 24
_HEADER_LENGTH = struct.Struct(">I")
_MAX_STAMP_NS = 2**63 - 1
_JSON_STRING = re.compile(rb'"(?:[^"\\]++|\\.)*+"', re.DOTALL)
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")
_SHOWN_CHARS = 80


class MessageRejected(ValueError):
    """A message (or its payload) was refused; `reason` is a stable "<where>.<what>" name.

    Attributes:
        reason: e.g. "message.truncated", "rgb.corrupt", "odometry.jump".
        detail: what was wrong, in words, naming the field.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class IngestLimits(BaseModel):
    """Size limits of the ingest endpoint and its decoders (every one is checked before allocating)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_message_bytes: int = Field(16 * 2**20, gt=0, description="Largest websocket message accepted.")
    max_header_bytes: int = Field(64 * 2**10, gt=0, description="Largest JSON header.")
    max_width_px: int = Field(4096, gt=0, description="Widest image decoded.")
    max_height_px: int = Field(4096, gt=0, description="Tallest image decoded.")
    max_pixels: int = Field(4096 * 3072, gt=0, description="Most pixels of an image decoded.")


# ------------------------------------------------------------------------------------- headers

_Stamp = Annotated[int, Field(ge=0, le=_MAX_STAMP_NS, description="Robot-clock stamp, integer nanoseconds.")]
_FrameId = Annotated[str | None, Field(None, max_length=256, description="The sender's frame name.")]
_Matrix3 = Annotated[list[Annotated[list[float], Field(min_length=3, max_length=3)]], Field(min_length=3, max_length=3)]
_Matrix4 = Annotated[list[Annotated[list[float], Field(min_length=4, max_length=4)]], Field(min_length=4, max_length=4)]
_Matrix2 = Annotated[list[Annotated[list[float], Field(min_length=2, max_length=2)]], Field(min_length=2, max_length=2)]


class _Header(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)

    v: Literal[1] = SCHEMA_VERSION
    seq: int | None = Field(None, ge=0, le=_MAX_STAMP_NS, description="Client sequence number, echoed back.")


class RgbHeader(_Header):
    """A colour image; the payload is the encoded file."""

    type: Literal["rgb"] = "rgb"
    stamp_ns: _Stamp
    encoding: Literal["jpeg", "png"]
    frame_id: _FrameId = None


class DepthHeader(_Header):
    """A depth image registered to the colour camera; the payload is a 16-bit PNG or raw float32."""

    type: Literal["depth"] = "depth"
    stamp_ns: _Stamp
    encoding: Literal["png16", "float32"]
    width: int | None = Field(None, gt=0, le=65535, description="Pixels per row (required for float32).")
    height: int | None = Field(None, gt=0, le=65535, description="Rows (required for float32).")
    scale_m_per_unit: float | None = Field(
        None, gt=0, le=1.0, description="Metres per png16 unit; None: the source config's (0.001 = mm by default)."
    )
    frame_id: _FrameId = None

    @model_validator(mode="after")
    def _size_for_float(self) -> DepthHeader:
        if self.encoding == "float32" and (self.width is None or self.height is None):
            raise ValueError("float32 depth needs width and height")
        return self


class OdometryHeader(_Header):
    """A planar odometry pose of the robot in the odometry frame."""

    type: Literal["odometry"] = "odometry"
    stamp_ns: _Stamp
    x: float = Field(description="Metres, odometry frame.")
    y: float = Field(description="Metres, odometry frame.")
    yaw: float = Field(description="Radians, counter-clockwise.")
    frame_id: _FrameId = None


class CameraInfoHeader(_Header):
    """Intrinsics (and optionally the extrinsic) of the colour camera."""

    type: Literal["camera_info"] = "camera_info"
    stamp_ns: _Stamp
    width: int = Field(gt=0, le=65535)
    height: int = Field(gt=0, le=65535)
    K: _Matrix3 = Field(description="3×3 pinhole intrinsics, rows.")
    distortion: list[float] | None = Field(None, max_length=16, description="Distortion coefficients (unused).")
    T_robot_camera: _Matrix4 | None = Field(None, description="4×4 rigid camera-optical → robot transform, rows.")
    frame_id: _FrameId = None


class GpsHeader(_Header):
    """A GNSS fix (WGS 84)."""

    type: Literal["gps"] = "gps"
    stamp_ns: _Stamp
    latitude_deg: float = Field(ge=-90, le=90)
    longitude_deg: float = Field(ge=-180, le=180)
    altitude_m: float | None = None
    cov_en_m2: _Matrix2 | None = Field(None, description="2×2 east/north covariance (m²); None: unknown.")
    has_fix: bool = True
    frame_id: _FrameId = None


class StatusRequest(_Header):
    """Ask the server for a `status` answer (it comes after every earlier message was handled)."""

    type: Literal["status_request"] = "status_request"


class Welcome(_Header):
    """Server → client on connect."""

    type: Literal["welcome"] = "welcome"
    schema_version: int = SCHEMA_VERSION
    max_message_bytes: int
    max_header_bytes: int


class StatusReply(_Header):
    """Server → client: the connection's counters (and the assembler's, where it feeds one).

    Attributes:
        received: messages received on this connection.
        rejected: reason → messages refused on this connection (parsing, decoding and assembling).
        last_rejection: {"reason", "detail", "seq"} of the last refusal, or None.
        assembler: `AssemblerStats.to_dict()` of the sink, or None when the sink is not an assembler.
    """

    type: Literal["status"] = "status"
    received: int
    rejected: dict[str, int]
    last_rejection: dict[str, Any] | None = None
    assembler: dict[str, Any] | None = None


#: Any client → server header.
AnyHeader = RgbHeader | DepthHeader | OdometryHeader | CameraInfoHeader | GpsHeader | StatusRequest
#: The client → server message types.
MESSAGE_TYPES: dict[str, type[_Header]] = {
    "rgb": RgbHeader,
    "depth": DepthHeader,
    "odometry": OdometryHeader,
    "camera_info": CameraInfoHeader,
    "gps": GpsHeader,
    "status_request": StatusRequest,
}
_WITH_PAYLOAD = ("rgb", "depth")
_SERVER_TYPES: TypeAdapter[Welcome | StatusReply] = TypeAdapter(
    Annotated[Welcome | StatusReply, Field(discriminator="type")]
)


@dataclass(frozen=True, eq=False)
class IngestMessage:
    """One parsed client message.

    Attributes:
        header: the validated header (`RgbHeader`, `DepthHeader`, `OdometryHeader`,
            `CameraInfoHeader`, `GpsHeader` or `StatusRequest`).
        payload: the bytes after the header (empty for the payload-free types).
    """

    header: AnyHeader
    payload: bytes = b""

    @property
    def type(self) -> str:
        return self.header.type

    def encode(self) -> bytes:
        """The binary websocket message (`encode_message`)."""
        return encode_message(self.header, self.payload)


# ------------------------------------------------------------------------------------- framing


def encode_message(header: BaseModel, payload: bytes = b"") -> bytes:
    """Frame a header and its payload as one binary websocket message.

    Args:
        header: any header model of this module.
        payload: the encoded image (rgb, depth), else empty.

    Returns:
        `uint32 big-endian len(json) · json · payload`.
    """
    body = header.model_dump_json(exclude_none=True).encode("utf-8")
    return _HEADER_LENGTH.pack(len(body)) + body + bytes(payload)


def _split(data: bytes | str, limits: IngestLimits) -> tuple[bytes, bytes]:
    if isinstance(data, str):
        try:
            raw = data.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise MessageRejected(
                "message.invalid_unicode", f"the text message holds a lone surrogate at character {exc.start}"
            ) from None
        if len(raw) > limits.max_header_bytes:
            raise MessageRejected(
                "message.header_too_large", f"text message of {len(raw)} B exceeds {limits.max_header_bytes} B"
            )
        return raw, b""
    if len(data) > limits.max_message_bytes:
        raise MessageRejected(
            "message.too_large", f"message of {len(data)} B exceeds max_message_bytes = {limits.max_message_bytes}"
        )
    if len(data) < _HEADER_LENGTH.size:
        raise MessageRejected("message.truncated", f"binary message of {len(data)} B has no 4-byte header length")
    (n,) = _HEADER_LENGTH.unpack_from(data)
    if n > limits.max_header_bytes:
        raise MessageRejected(
            "message.header_too_large", f"header length {n} B exceeds max_header_bytes = {limits.max_header_bytes}"
        )
    if _HEADER_LENGTH.size + n > len(data):
        raise MessageRejected(
            "message.truncated", f"header length {n} B but only {len(data) - _HEADER_LENGTH.size} B follow"
        )
    end = _HEADER_LENGTH.size + n
    return bytes(data[_HEADER_LENGTH.size : end]), bytes(data[end:])


def _show(value: Any) -> str:
    """`repr(value)` (ASCII-safe: surrogates and control characters escaped), cut to `_SHOWN_CHARS`."""
    text = ascii(value)
    return text if len(text) <= _SHOWN_CHARS else text[: _SHOWN_CHARS - 1] + "…"


def _field_errors(err: ValidationError) -> str:
    parts = []
    for e in err.errors(include_url=False)[:5]:
        names = (str(p) for p in e["loc"] if not (isinstance(p, str) and p in MESSAGE_TYPES))
        loc = ".".join(n if len(n) <= _SHOWN_CHARS and n.isascii() else _show(n) for n in names) or "(header)"
        parts.append(f"field '{loc}': {e['msg']}")
    return "; ".join(parts)


def _check_nesting(raw: bytes) -> None:
    """Refuse a header nested deeper than `MAX_HEADER_DEPTH`, from its raw bytes (brackets outside strings).

    A string the pattern does not close (not JSON) leaves its brackets counted: such a header is refused
    either here or by the parser.
    """
    depth = 0
    for byte in _JSON_STRING.sub(b"", raw).translate(None, _NOT_BRACKETS):
        depth += 1 if byte in b"[{" else -1
        if depth > MAX_HEADER_DEPTH:
            raise MessageRejected(
                "message.header_too_deep",
                f"arrays and objects nested deeper than MAX_HEADER_DEPTH = {MAX_HEADER_DEPTH}",
            )


def _parse_int(digits: str) -> int:
    """The JSON parser's integer hook: refuses an integer of more than `MAX_INTEGER_DIGITS` digits."""
    if len(digits.lstrip("-")) > MAX_INTEGER_DIGITS:
        raise MessageRejected(
            "message.integer_too_long",
            f"an integer of {len(digits.lstrip('-'))} digits; at most MAX_INTEGER_DIGITS = {MAX_INTEGER_DIGITS}",
        )
    return int(digits)


def _lone_surrogate(obj: Any) -> str | None:
    """Where the parsed header holds a key or string UTF-8 cannot encode (a lone surrogate), or None."""
    stack: list[tuple[str, Any]] = [("", obj)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, str) and not _encodable(value):
            return f"field '{path or '(header)'}' holds {_show(value)}"
        children = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
        for key, child in children:
            if isinstance(key, str) and not _encodable(key):
                return f"a key of '{path or '(header)'}', {_show(key)}"
            stack.append((f"{path}.{key}" if path else str(key), child))
    return None


def _encodable(text: str) -> bool:
    if text.isascii():
        return True
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _parse_header(raw: bytes) -> dict[str, Any]:
    """The header's JSON object; refusals for the nesting, the encoding, the syntax, integers and strings."""
    _check_nesting(raw)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MessageRejected(
            "message.header_not_json", f"the header is not UTF-8 ({exc.reason} at byte {exc.start})"
        ) from None
    try:
        obj = json.loads(text, parse_int=_parse_int)
    except json.JSONDecodeError as exc:
        raise MessageRejected("message.header_not_json", f"the header is not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise MessageRejected("message.header_not_json", f"the header is a JSON {type(obj).__name__}, not an object")
    if "\\u" in text and (where := _lone_surrogate(obj)) is not None:  # only a \u escape makes one
        raise MessageRejected("message.invalid_unicode", f"{where}: a lone surrogate, which UTF-8 cannot encode")
    return obj


def decode_message(data: bytes | str, limits: IngestLimits | None = None) -> IngestMessage:
    """Parse one websocket message (binary framed, or a text JSON header).

    Every failure, whatever the bytes, is a `MessageRejected`: the ones this module foresees under
    their own reasons, any other under "message.undecodable".

    Args:
        data: the message as received.
        limits: size limits (defaults: `IngestLimits()`).

    Returns:
        The `IngestMessage`.

    Raises:
        MessageRejected: with one of the reasons in the module docstring; the detail names the field.
    """
    try:
        return _decode(data, limits or IngestLimits())
    except MessageRejected:
        raise
    except Exception as exc:  # a bad message is refused, never an error that ends the link
        raise MessageRejected("message.undecodable", f"{type(exc).__name__}: {_show(str(exc))}") from exc


def _decode(data: bytes | str, limits: IngestLimits) -> IngestMessage:
    raw_header, payload = _split(data, limits)
    obj = _parse_header(raw_header)
    version = obj.get("v")
    if version != SCHEMA_VERSION:
        raise MessageRejected(
            "message.unsupported_version", f"field 'v' is {_show(version)}; this server speaks schema {SCHEMA_VERSION}"
        )
    kind = obj.get("type")
    schema = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if schema is None:
        raise MessageRejected(
            "message.unknown_type", f"field 'type' is {_show(kind)}; expected one of {', '.join(MESSAGE_TYPES)}"
        )
    try:
        header = schema.model_validate(obj)
    except ValidationError as err:
        raise MessageRejected(f"{kind}.invalid", _field_errors(err)) from None
    if kind in _WITH_PAYLOAD and not payload:
        raise MessageRejected(f"{kind}.missing_payload", f"a {kind} message needs the encoded image after the header")
    if kind not in _WITH_PAYLOAD and payload:
        raise MessageRejected(f"{kind}.unexpected_payload", f"a {kind} message has no payload, got {len(payload)} B")
    return IngestMessage(header, payload)


def decode_server_message(data: bytes | str) -> Welcome | StatusReply:
    """Parse a server → client message (`welcome` or `status`).

    Raises:
        ValueError: not one of them (the pydantic error names the field).
    """
    return _SERVER_TYPES.validate_json(data)

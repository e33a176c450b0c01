"""Image payloads of the live ingest: RGB as JPEG / PNG, depth as 16-bit PNG or raw float32.

Decoders read the image size from the file's own header (PNG IHDR, JPEG SOF) and check it against
`IngestLimits` *before* decoding, so a small file that declares a huge image (a decompression bomb)
is refused without allocating it. Every failure raises `MessageRejected` with a stable reason
("rgb.corrupt", "depth.empty", …) and a detail that names the field.

Convention:
    RGB arrays are `(H, W, 3) uint8` in RGB order. Depth arrays are `(H, W) float32` metres with
    0 = invalid; on decoding, 0, NaN, ±inf, negative values, the png16 value 65535 and anything
    beyond `max_depth_m` become 0. A png16 pixel holds `round(depth_m / scale_m_per_unit)`.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from bevpf_core.data.messages import DepthUnitError, check_depth_units
from bevpf_core.live.schema import DepthHeader, IngestLimits, MessageRejected

__all__ = [
    "decode_depth",
    "decode_rgb",
    "encode_depth",
    "encode_rgb",
    "image_size",
]

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
# Start-of-frame markers (baseline, extended, progressive, lossless, arithmetic); not DHT/JPG/DAC.
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
_JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
_PNG16_MAX_UNITS = 65534  # 65535 is the "no return" value of many depth cameras
_IMREAD_COLOR = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


def image_size(data: bytes, *, kind: str = "image") -> tuple[str, int, int, int, int]:
    """The format and size a PNG or JPEG file declares, read from its header alone.

    Args:
        data: the file's bytes.
        kind: "rgb" or "depth", the prefix of the rejection reason.

    Returns:
        `(format, width, height, bit_depth, channels)`: format "png" or "jpeg"; bit depth and
        channels as declared (PNG colour type 0 → 1 channel, 2 → 3, 3 → 3 (palette), 4 → 2, 6 → 4).

    Raises:
        MessageRejected: "<kind>.corrupt" when neither magic matches or the header is cut short.
    """
    if data.startswith(_PNG_MAGIC):
        if len(data) < 33 or data[12:16] != b"IHDR":
            raise MessageRejected(f"{kind}.corrupt", f"PNG of {len(data)} B has no IHDR chunk")
        width, height, bit_depth, colour = struct.unpack(">IIBB", data[16:26])
        channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(colour)
        if channels is None:
            raise MessageRejected(f"{kind}.corrupt", f"PNG colour type {colour} is not defined")
        return "png", int(width), int(height), int(bit_depth), channels
    if data.startswith(_JPEG_MAGIC):
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                raise MessageRejected(f"{kind}.corrupt", f"JPEG marker expected at byte {i}")
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in _JPEG_STANDALONE:
                i += 2
                continue
            (length,) = struct.unpack(">H", data[i + 2 : i + 4])
            if marker in _JPEG_SOF:
                if i + 10 > len(data):
                    break
                bits, height, width, channels = struct.unpack(">BHHB", data[i + 4 : i + 10])
                return "jpeg", int(width), int(height), int(bits), int(channels)
            if marker in (0xDA, 0xD9) or length < 2:  # scan data or end before any frame header
                break
            i += 2 + length
        raise MessageRejected(f"{kind}.corrupt", f"JPEG of {len(data)} B has no frame header (SOF)")
    raise MessageRejected(f"{kind}.corrupt", f"neither PNG nor JPEG (first bytes {data[:8].hex()})")


def _imdecode(payload: bytes, flags: int) -> np.ndarray | None:
    """`cv2.imdecode`, None where OpenCV fails (it returns None for most bad data, raises for some)."""
    try:
        return cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), flags)
    except cv2.error:
        return None


def _check_size(kind: str, width: int, height: int, limits: IngestLimits) -> None:
    if width == 0 or height == 0:
        raise MessageRejected(f"{kind}.empty", f"the image is {width}×{height}")
    if width > limits.max_width_px or height > limits.max_height_px or width * height > limits.max_pixels:
        raise MessageRejected(
            f"{kind}.too_large",
            f"{width}×{height} exceeds the limits ({limits.max_width_px}×{limits.max_height_px}, "
            f"{limits.max_pixels} pixels)",
        )


def decode_rgb(payload: bytes, encoding: str, limits: IngestLimits | None = None) -> np.ndarray:
    """Decode an RGB payload.

    Args:
        payload: a JPEG or PNG file (8-bit colour or grey; alpha is dropped, grey replicated, 16-bit
            PNG scaled to 8 bits).
        encoding: the header's `encoding`, "jpeg" or "png"; it must match the file's magic bytes.
        limits: size limits (default `IngestLimits()`).

    Returns:
        (H, W, 3) uint8 RGB, C-contiguous.

    Raises:
        MessageRejected: "rgb.corrupt" (bad magic, header, truncated JPEG without its end marker,
        undecodable data), "rgb.encoding_mismatch", "rgb.empty", "rgb.too_large".
    """
    limits = limits or IngestLimits()
    fmt, width, height, _, _ = image_size(payload, kind="rgb")
    if fmt != encoding:
        raise MessageRejected("rgb.encoding_mismatch", f"field 'encoding' says {encoding!r} but the payload is {fmt}")
    _check_size("rgb", width, height, limits)
    if fmt == "jpeg" and _JPEG_EOI not in payload[-64:]:
        raise MessageRejected("rgb.corrupt", f"JPEG of {len(payload)} B has no end-of-image marker (truncated)")
    bgr = _imdecode(payload, _IMREAD_COLOR)
    if bgr is None or bgr.shape[:2] != (height, width):
        raise MessageRejected("rgb.corrupt", f"{fmt} payload of {len(payload)} B does not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def encode_rgb(rgb: np.ndarray, encoding: str = "jpeg", *, jpeg_quality: int = 90) -> bytes:
    """Encode an (H, W, 3) uint8 RGB image as a JPEG (default) or PNG file.

    Raises:
        ValueError: wrong shape or dtype, or an unknown encoding.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if encoding not in ("jpeg", "png"):
        raise ValueError(f"encoding {encoding!r}: expected 'jpeg' or 'png'")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if encoding == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if encoding == "jpeg" else ".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {rgb.shape} image as {encoding}")
    return buf.tobytes()


def decode_depth(
    payload: bytes,
    header: DepthHeader,
    limits: IngestLimits | None = None,
    *,
    max_depth_m: float = 100.0,
    default_scale_m_per_unit: float = 0.001,
    check_units: bool = True,
) -> np.ndarray:
    """Decode a depth payload to metres.

    Args:
        payload: a single-channel 16-bit PNG (`encoding` "png16", units of `header.scale_m_per_unit`)
            or `width · height` little-endian float32 metres, row-major (`encoding` "float32").
        header: the message header (encoding, size, scale).
        limits: size limits (default `IngestLimits()`).
        max_depth_m: depth beyond this is invalid.
        default_scale_m_per_unit: the png16 scale when the header gives none.
        check_units: refuse images whose median valid depth is implausible for metres
            (`bevpf_core.data.messages.check_depth_units`; e.g. millimetres sent as float32).

    Returns:
        (H, W) float32 metres, 0 = invalid.

    Raises:
        MessageRejected: "depth.corrupt", "depth.not_16bit", "depth.too_large", "depth.size_mismatch",
        "depth.empty" (no valid pixel), "depth.implausible_units".
    """
    limits = limits or IngestLimits()
    scale = header.scale_m_per_unit if header.scale_m_per_unit is not None else default_scale_m_per_unit
    if header.encoding == "png16":
        fmt, width, height, bits, channels = image_size(payload, kind="depth")
        if fmt != "png" or bits != 16 or channels != 1:
            raise MessageRejected(
                "depth.not_16bit",
                f"png16 depth must be a single-channel 16-bit PNG, got {fmt} with {channels} channel(s) of {bits} bit",
            )
        _check_size("depth", width, height, limits)
        if header.width is not None and header.height is not None and (header.width, header.height) != (width, height):
            raise MessageRejected(
                "depth.size_mismatch",
                f"fields width × height = {header.width}×{header.height}, PNG is {width}×{height}",
            )
        raw = _imdecode(payload, cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.shape != (height, width):
            raise MessageRejected("depth.corrupt", f"png16 payload of {len(payload)} B does not decode")
        invalid = (raw == 0) | (raw == np.iinfo(np.uint16).max)
        depth = raw.astype(np.float32) * np.float32(scale)
        encoding = "16UC1"
    else:
        width, height = int(header.width), int(header.height)
        _check_size("depth", width, height, limits)
        if len(payload) != width * height * 4:
            raise MessageRejected(
                "depth.size_mismatch",
                f"float32 depth of width × height = {width}×{height} needs {width * height * 4} B, "
                f"got {len(payload)} B",
            )
        depth = np.frombuffer(payload, dtype="<f4").astype(np.float32).reshape(height, width)
        with np.errstate(invalid="ignore"):
            invalid = ~np.isfinite(depth) | (depth <= 0)
        encoding = "32FC1"
    if check_units:
        # The median of every 4th pixel per axis above 64k pixels (the full median costs ~10 ms at 640 × 480).
        step = 4 if width * height > 65536 else 1
        sample = np.where(invalid, np.float32(0), depth)[::step, ::step]
        try:
            check_depth_units(sample, encoding=encoding, where="depth payload", scale_m_per_unit=scale)
        except DepthUnitError as exc:
            raise MessageRejected("depth.implausible_units", str(exc)) from None
    with np.errstate(invalid="ignore"):
        bad = invalid | (depth > max_depth_m)
    if bad.all():
        raise MessageRejected("depth.empty", f"no valid pixel in the {width}×{height} depth image")
    depth[bad] = 0.0
    return depth


def encode_depth(depth_m: np.ndarray, encoding: str = "png16", *, scale_m_per_unit: float = 0.001) -> bytes:
    """Encode (H, W) depth in metres as a 16-bit PNG (default) or raw little-endian float32.

    Args:
        depth_m: (H, W) float depth in metres; 0, NaN and ±inf are invalid.
        encoding: "png16" (units of `scale_m_per_unit`; depth beyond 65534 units is written as 0,
            invalid) or "float32".
        scale_m_per_unit: metres per png16 unit.

    Raises:
        ValueError: wrong shape, unknown encoding.
    """
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be (H, W), got shape {depth.shape}")
    if encoding == "float32":
        return np.ascontiguousarray(depth, dtype="<f4").tobytes()
    if encoding != "png16":
        raise ValueError(f"encoding {encoding!r}: expected 'png16' or 'float32'")
    with np.errstate(invalid="ignore"):
        units = np.round(np.where(np.isfinite(depth), depth, 0.0) / scale_m_per_unit)
        units = np.where((units > 0) & (units <= _PNG16_MAX_UNITS), units, 0).astype(np.uint16)
    ok, buf = cv2.imencode(".png", units)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {depth.shape} depth image as PNG")
    return buf.tobytes()

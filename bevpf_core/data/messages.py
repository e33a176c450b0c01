"""ROS message ↔ numpy conversions: images, depth, camera info, poses, GPS fixes and transforms.

Pure functions over deserialized `rosbags` messages (ROS 1 and ROS 2 alike; they differ only in a few
field names, e.g. `CameraInfo.K` vs `CameraInfo.k`, which is handled here), plus the inverse
direction used by the bag writer, and `read_depth_png` for depth images stored as files.

Convention:
    RGB images are `(H, W, 3) uint8` in RGB order. Depth images are `(H, W) float32` metres with
    0 = invalid (no return, NaN/inf, ≤ 0, beyond `max_depth_m`, or the saturated value 65535 of an
    integer image). Quaternions are (x, y, z, w). Transforms `T_a_b` are 4×4 float64 and map
    coordinates in frame b into frame a. A message's time is its header stamp in integer nanoseconds.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from bevpf_core.geometry.se2_np import yaw_from_quaternion

__all__ = [
    "DEPTH_FLOAT_ENCODINGS",
    "DEPTH_INTEGER_ENCODINGS",
    "DepthUnitError",
    "NavSatFixArrays",
    "PLAUSIBLE_MEDIAN_DEPTH_M",
    "RGB_ENCODINGS",
    "UnsupportedEncodingError",
    "camera_info_K",
    "camera_info_distortion",
    "check_depth_units",
    "check_rgb_encoding",
    "decode_depth",
    "decode_rgb",
    "depth_encoding",
    "encode_compressed_depth",
    "matrix_from_transform",
    "navsatfix_to_arrays",
    "pose_msg_to_se2",
    "quaternion_from_matrix",
    "quaternion_from_yaw",
    "read_depth_png",
    "rgb_encoding",
    "stamp_to_ns",
]

#: Colour encodings of `sensor_msgs/Image` accepted on an RGB topic.
RGB_ENCODINGS = ("rgb8", "bgr8", "mono8", "rgba8", "bgra8")
#: Encodings of `sensor_msgs/Image` accepted on a depth topic: integer units (scaled by
#: `depth_scale_m_per_unit`, millimetres by default) or float metres.
DEPTH_INTEGER_ENCODINGS = ("16UC1", "mono16")
DEPTH_FLOAT_ENCODINGS = ("32FC1",)

#: The median of a depth image's valid pixels, in metres, must fall in this range; outside it the
#: unit is almost certainly wrong (16UC1 holding metres gives medians of a few mm; 32FC1 holding
#: millimetres gives medians of hundreds to thousands of "metres").
PLAUSIBLE_MEDIAN_DEPTH_M = (0.05, 200.0)
# Pixels needed before the unit check judges an image (a nearly empty image says nothing).
_MIN_VALID_PIXELS_FOR_UNIT_CHECK = 50

_COMPRESSED_DEPTH_HEADER_BYTES = 12  # compressed_depth_image_transport ConfigHeader: int32 + 2 × float32
_PNG_MAGIC = b"\x89PNG"
_JPEG_MAGIC = b"\xff\xd8"


class UnsupportedEncodingError(ValueError):
    """An image message uses an encoding or compression this reader does not decode."""


class DepthUnitError(ValueError):
    """A depth image's values are implausible for its declared unit (e.g. metres stored in 16UC1)."""


# ----------------------------------------------------------------------------------------- time


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a `builtin_interfaces/Time` (`sec`, `nanosec`; ROS 1 times are read the same way)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# ---------------------------------------------------------------------------------------- images


def _is_compressed(msg: Any) -> bool:
    return hasattr(msg, "format")


def _raw_image_array(msg: Any, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    """View a `sensor_msgs/Image` buffer as `(H, W[, C])`, honouring `step` (row padding) and endianness."""
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    row_bytes = width * channels * itemsize
    if height == 0 or width == 0:
        raise ValueError(f"{where}: empty image ({width}×{height})")
    if step < row_bytes:
        raise ValueError(f"{where}: image step {step} B is smaller than a row of {width} × {channels} × {itemsize} B")
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size < height * step:
        raise ValueError(f"{where}: image data has {data.size} B, expected {height} rows × {step} B (truncated)")
    rows = data[: height * step].reshape(height, step)[:, :row_bytes]
    byteorder = ">" if msg.is_bigendian else "<"
    arr = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(byteorder))
    arr = arr.reshape((height, width, channels) if channels > 1 else (height, width))
    return arr.astype(np.dtype(dtype).newbyteorder("="), copy=False)


def decode_rgb(msg: Any, *, where: str = "image") -> np.ndarray:
    """Decode a colour image message to RGB.

    Args:
        msg: a deserialized `sensor_msgs/Image` (rgb8, bgr8, mono8, rgba8, bgra8; alpha dropped, mono
            replicated to three channels) or `sensor_msgs/CompressedImage` (JPEG or PNG, recognised by
            their magic bytes; the `format` string only decides the channel order, see below).
        where: names the message in errors (e.g. "bag.mcap topic /camera/color/image_raw at 12.3 s").

    Returns:
        (H, W, 3) uint8 RGB, C-contiguous.

    Raises:
        UnsupportedEncodingError: another encoding (Bayer, YUV, 16-bit colour, depth, QOI, …).
        ValueError: the data are truncated or do not decode.

    Convention:
        `compressed_image_transport` converts colour images to bgr8 before OpenCV encodes them
        (format "rgb8; jpeg compressed bgr8"), so a decoded file is BGR and is swapped to RGB; a
        format saying "compressed rgb8" means an RGB array was handed to OpenCV as is, and no swap
        is made.
    """
    if _is_compressed(msg):
        fmt = str(msg.format)
        if "compresseddepth" in fmt.lower():
            raise UnsupportedEncodingError(f"{where}: CompressedImage format {fmt!r} is a depth image, not colour")
        buf = np.asarray(msg.data, dtype=np.uint8)
        head = buf[:4].tobytes()
        if not (head.startswith(_JPEG_MAGIC) or head.startswith(_PNG_MAGIC)):
            raise UnsupportedEncodingError(
                f"{where}: CompressedImage format {fmt!r} is neither JPEG nor PNG (first bytes {head.hex()}); "
                "supported: jpeg, png"
            )
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{where}: CompressedImage ({fmt!r}, {buf.size} B) does not decode (corrupt data)")
        if "compressed rgb8" in fmt.lower():
            return np.ascontiguousarray(img)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    encoding = str(msg.encoding)
    if encoding not in RGB_ENCODINGS:
        raise UnsupportedEncodingError(
            f"{where}: Image encoding {encoding!r} is not supported for colour; supported: {', '.join(RGB_ENCODINGS)}"
        )
    channels = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}[encoding]
    arr = _raw_image_array(msg, np.uint8, channels, where)
    if encoding == "rgb8":
        return np.ascontiguousarray(arr)
    conversion = {
        "bgr8": cv2.COLOR_BGR2RGB,
        "mono8": cv2.COLOR_GRAY2RGB,
        "rgba8": cv2.COLOR_RGBA2RGB,
        "bgra8": cv2.COLOR_BGRA2RGB,
    }[encoding]
    return cv2.cvtColor(arr, conversion)


def rgb_encoding(msg: Any) -> str:
    """The encoding of a colour image message as the index records it (`format` for compressed images)."""
    return f"compressed:{msg.format}" if _is_compressed(msg) else str(msg.encoding)


def check_rgb_encoding(msg: Any, *, where: str) -> None:
    """Raise `UnsupportedEncodingError` unless `decode_rgb` can decode this message's encoding.

    Cheap: looks at the encoding / format string and the first bytes only, without decoding.
    """
    if _is_compressed(msg):
        fmt = str(msg.format)
        head = np.asarray(msg.data[:4], dtype=np.uint8).tobytes()
        if "compresseddepth" in fmt.lower() or not (head.startswith(_JPEG_MAGIC) or head.startswith(_PNG_MAGIC)):
            raise UnsupportedEncodingError(
                f"{where}: CompressedImage format {fmt!r} is not a JPEG or PNG colour image; supported: jpeg, png"
            )
    elif str(msg.encoding) not in RGB_ENCODINGS:
        raise UnsupportedEncodingError(
            f"{where}: Image encoding {msg.encoding!r} is not supported for colour; "
            f"supported: {', '.join(RGB_ENCODINGS)}"
        )


# ----------------------------------------------------------------------------------------- depth


def depth_encoding(msg: Any, *, where: str = "depth image") -> str:
    """The pixel type of a depth message: "16UC1" (integer units) or "32FC1" (float metres).

    `mono16` counts as 16UC1. For a `CompressedImage` the type is the part of `format` before ';'
    ("16UC1; compressedDepth png") or, for plain 16-bit PNGs ("16UC1; png compressed"), 16UC1.

    Raises:
        UnsupportedEncodingError: any other encoding, RVL-compressed depth, or a colour image.
    """
    if _is_compressed(msg):
        fmt = str(msg.format)
        head, _, rest = fmt.partition(";")
        head, rest = head.strip(), rest.lower()
        if "compresseddepth" in rest or "compresseddepth" in head.lower():
            if "rvl" in rest:
                raise UnsupportedEncodingError(f"{where}: compressedDepth RVL ({fmt!r}) is not supported; use png")
            if head in DEPTH_INTEGER_ENCODINGS:
                return "16UC1"
            if head in DEPTH_FLOAT_ENCODINGS:
                return "32FC1"
            raise UnsupportedEncodingError(f"{where}: compressedDepth of {head!r} ({fmt!r}) is not supported")
        if head in DEPTH_INTEGER_ENCODINGS and "png" in rest:
            return "16UC1"
        raise UnsupportedEncodingError(
            f"{where}: CompressedImage format {fmt!r} is not a depth image; "
            "supported: '16UC1; compressedDepth png', '32FC1; compressedDepth png', '16UC1; png'"
        )
    encoding = str(msg.encoding)
    if encoding in DEPTH_INTEGER_ENCODINGS:
        return "16UC1"
    if encoding in DEPTH_FLOAT_ENCODINGS:
        return "32FC1"
    raise UnsupportedEncodingError(
        f"{where}: Image encoding {encoding!r} is not supported for depth; "
        f"supported: {', '.join(DEPTH_INTEGER_ENCODINGS + DEPTH_FLOAT_ENCODINGS)}"
    )


def _decode_png_uint16(buf: np.ndarray, where: str) -> np.ndarray:
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{where}: depth PNG ({buf.size} B) does not decode (corrupt data)")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise UnsupportedEncodingError(
            f"{where}: depth PNG is {img.dtype} with shape {img.shape}; expected single-channel uint16"
        )
    return img


def _depth_metres_unclipped(
    msg: Any, encoding: str, scale_m_per_unit: float, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """Depth in metres before validity masking, and the mask of pixels that are invalid by encoding."""
    if _is_compressed(msg):
        buf = np.asarray(msg.data, dtype=np.uint8)
        if "compresseddepth" in str(msg.format).lower():
            if buf.size <= _COMPRESSED_DEPTH_HEADER_BYTES:
                raise ValueError(f"{where}: compressedDepth message has only {buf.size} B")
            header = buf[:_COMPRESSED_DEPTH_HEADER_BYTES].tobytes()
            _, quant_a, quant_b = struct.unpack("<iff", header)
            raw = _decode_png_uint16(buf[_COMPRESSED_DEPTH_HEADER_BYTES:], where)
            if encoding == "32FC1":
                # Inverse-depth quantisation of compressed_depth_image_transport: v = a / d + b, v = 0 invalid.
                values = raw.astype(np.float32)
                invalid = raw == 0
                with np.errstate(divide="ignore", invalid="ignore"):
                    depth = np.float32(quant_a) / (values - np.float32(quant_b))
                return depth.astype(np.float32), invalid
        else:
            raw = _decode_png_uint16(buf, where)
        return raw.astype(np.float32) * np.float32(scale_m_per_unit), raw == np.iinfo(np.uint16).max

    if encoding == "16UC1":
        raw = _raw_image_array(msg, np.uint16, 1, where)
        return raw.astype(np.float32) * np.float32(scale_m_per_unit), raw == np.iinfo(np.uint16).max
    depth = _raw_image_array(msg, np.float32, 1, where).astype(np.float32)
    return depth, np.zeros(depth.shape, dtype=bool)


def check_depth_units(depth_m: np.ndarray, *, encoding: str, where: str, scale_m_per_unit: float = 0.001) -> None:
    """Raise `DepthUnitError` when a depth image's median valid depth is outside `PLAUSIBLE_MEDIAN_DEPTH_M`.

    Args:
        depth_m: (H, W) depth in metres as decoded (before dropping far values), 0/NaN = invalid.
        encoding: "16UC1" or "32FC1", to word the message.
        where: names the image in the message.
        scale_m_per_unit: the scale applied to integer depth, to word the message.

    An image with fewer than 50 valid pixels is not judged.
    """
    valid = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    if valid.size < _MIN_VALID_PIXELS_FOR_UNIT_CHECK:
        return
    median = float(np.median(valid))
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    if lo <= median <= hi:
        return
    p5, p95 = (float(v) for v in np.percentile(valid, [5, 95]))
    stats = f"median {median:.4g} m, 5–95 % range {p5:.4g}–{p95:.4g} m over {valid.size} valid pixels"
    if encoding == "16UC1":
        hint = f"16UC1 is read as {scale_m_per_unit:g} m per unit (depth_scale_m_per_unit); " + (
            "the values look like metres, not millimetres" if median < lo else "the scale looks too large"
        )
    else:
        hint = "32FC1 must hold metres; " + (
            "the values look like millimetres" if median > hi else "the values are implausibly small"
        )
    raise DepthUnitError(f"{where}: depth unit looks wrong: {stats}, plausible median {lo}–{hi} m. {hint}")


def decode_depth(
    msg: Any,
    *,
    scale_m_per_unit: float = 0.001,
    max_depth_m: float = 100.0,
    check_units: bool = False,
    where: str = "depth image",
) -> np.ndarray:
    """Decode a depth image message to metres.

    Args:
        msg: a deserialized `sensor_msgs/Image` (16UC1 / mono16 in integer units, 32FC1 in metres) or
            `sensor_msgs/CompressedImage` ("16UC1; compressedDepth png" — the 12-byte
            `compressed_depth_image_transport` header is stripped before PNG decoding —,
            "32FC1; compressedDepth png" with its inverse-depth quantisation, or a plain 16-bit PNG).
        scale_m_per_unit: metres per unit of integer depth (0.001: millimetres).
        max_depth_m: depth beyond this is marked invalid.
        check_units: run `check_depth_units` on the decoded values (before `max_depth_m` is applied).
        where: names the message in errors.

    Returns:
        (H, W) float32 metres, 0 = invalid.

    Raises:
        UnsupportedEncodingError, DepthUnitError, ValueError (truncated or corrupt data).
    """
    encoding = depth_encoding(msg, where=where)
    depth, invalid = _depth_metres_unclipped(msg, encoding, scale_m_per_unit, where)
    if check_units:
        check_depth_units(
            np.where(invalid, 0, depth), encoding=encoding, where=where, scale_m_per_unit=scale_m_per_unit
        )
    bad = invalid | ~np.isfinite(depth) | (depth <= 0) | (depth > max_depth_m)
    return np.where(bad, np.float32(0), depth).astype(np.float32)


def encode_compressed_depth(depth_mm: np.ndarray) -> bytes:
    """The payload of a "16UC1; compressedDepth png" `CompressedImage`: the 12-byte header + a 16-bit PNG.

    Args:
        depth_mm: (H, W) uint16 depth in millimetres, 0 = invalid.
    """
    if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise ValueError(f"depth_mm must be (H, W) uint16, got {depth_mm.dtype} {depth_mm.shape}")
    ok, png = cv2.imencode(".png", depth_mm)
    if not ok:
        raise ValueError("OpenCV could not encode the depth image as PNG")
    return struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()


def read_depth_png(path: Path | str, scale_m_per_unit: float, *, max_depth_m: float = 100.0) -> np.ndarray:
    """Read a single-channel 16-bit depth PNG as metres.

    Args:
        path: the PNG file (e.g. a RealSense / Open3D frame in millimetres, or TUM RGB-D at 5000 units
            per metre).
        scale_m_per_unit: metres per stored unit: 0.001 for millimetres, 1 / 5000 = 0.0002 for TUM.
        max_depth_m: depth beyond this is marked invalid.

    Returns:
        (H, W) float32 metres; 0 (no return), the saturated value 65535 and anything beyond
        `max_depth_m` are 0 (invalid).

    Raises:
        FileNotFoundError: no such file. ValueError: the file is not a single-channel 16-bit PNG.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: depth image not found")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path}: not a readable image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel uint16 depth PNG, got {raw.dtype} with shape {raw.shape}")
    depth = raw.astype(np.float32) * np.float32(scale_m_per_unit)
    bad = (raw == 0) | (raw == np.iinfo(np.uint16).max) | (depth > max_depth_m)
    return np.where(bad, np.float32(0), depth).astype(np.float32)


# ------------------------------------------------------------------------------- camera info, poses


def camera_info_K(msg: Any, *, where: str = "camera_info") -> np.ndarray:
    """The 3×3 intrinsics of a `sensor_msgs/CameraInfo` (ROS 1 field `K`, ROS 2 field `k`).

    Raises:
        ValueError: K is all zeros (an uncalibrated camera) or has a non-positive focal length.
    """
    k = getattr(msg, "k", None)
    if k is None:
        k = msg.K
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0:
        raise ValueError(f"{where}: CameraInfo K = {K.ravel().tolist()} is not a calibrated pinhole matrix")
    return K


def camera_info_distortion(msg: Any) -> np.ndarray:
    """The distortion coefficients of a `CameraInfo` (ROS 1 `D`, ROS 2 `d`) as float64."""
    d = getattr(msg, "d", None)
    if d is None:
        d = msg.D
    return np.asarray(d, dtype=np.float64).ravel()


def _pose_of(msg: Any) -> Any:
    """The `geometry_msgs/Pose` inside Odometry, PoseStamped or PoseWithCovarianceStamped."""
    pose = msg.pose
    return pose.pose if hasattr(pose, "pose") else pose


def pose_msg_to_se2(msg: Any) -> tuple[float, float, float]:
    """Planar pose `(x, y, yaw)` of a `nav_msgs/Odometry`, `geometry_msgs/PoseStamped` or
    `geometry_msgs/PoseWithCovarianceStamped` (z, roll and pitch dropped; yaw as in
    `bevpf_core.geometry.se2_np.yaw_from_quaternion`), in the message's `header.frame_id`."""
    pose = _pose_of(msg)
    q = pose.orientation
    yaw = yaw_from_quaternion(q.x, q.y, q.z, q.w)
    return float(pose.position.x), float(pose.position.y), float(yaw)


@dataclass(frozen=True)
class NavSatFixArrays:
    """One `sensor_msgs/NavSatFix` as numbers.

    Attributes:
        lat_deg, lon_deg: WGS 84 degrees.
        cov_en_m2: (2, 2) float64 horizontal covariance in the local east/north frame (m²), NaN when
            the message says the covariance is unknown.
        has_fix: False for STATUS_NO_FIX or non-finite coordinates.
    """

    lat_deg: float
    lon_deg: float
    cov_en_m2: np.ndarray
    has_fix: bool


def navsatfix_to_arrays(msg: Any) -> NavSatFixArrays:
    """Read a `NavSatFix`: position, the east/north block of its ENU `position_covariance`, fix status."""
    cov = np.asarray(msg.position_covariance, dtype=np.float64).reshape(3, 3)[:2, :2].copy()
    if int(msg.position_covariance_type) == 0:  # COVARIANCE_TYPE_UNKNOWN
        cov[:] = np.nan
    lat, lon = float(msg.latitude), float(msg.longitude)
    has_fix = int(msg.status.status) >= 0 and np.isfinite(lat) and np.isfinite(lon)
    return NavSatFixArrays(lat, lon, cov, bool(has_fix))


def matrix_from_transform(transform: Any) -> np.ndarray:
    """4×4 float64 matrix of a `geometry_msgs/Transform` (translation + quaternion (x, y, z, w))."""
    q = transform.rotation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    norm = np.linalg.norm(quat)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"transform has an invalid quaternion {quat.tolist()}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat / norm).as_matrix()
    t = transform.translation
    T[:3, 3] = (t.x, t.y, t.z)
    return T


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a 3×3 rotation matrix (w ≥ 0)."""
    quat = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return -quat if quat[3] < 0 else quat


def quaternion_from_yaw(yaw_rad: float) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation by `yaw_rad` about z."""
    return np.array([0.0, 0.0, np.sin(0.5 * yaw_rad), np.cos(0.5 * yaw_rad)])

"""Conversions between ROS 2 messages and the live-ingest messages (for `app/ros2_bridge.py`).

Pure functions written against attribute access only, so they take rclpy messages on a robot and
the message dataclasses of `rosbags` (tests, bag tools) alike; nothing here imports rclpy. ROS 1
field spellings (`CameraInfo.K`) are read too, through `bevpf_core.data.messages`.

* Sensors → `IngestMessage`: `sensor_msgs/Image` and `CompressedImage` (colour: JPEG / PNG passed
  through, anything else re-encoded as JPEG; depth: 16-bit PNG passed through, anything else
  converted to millimetres in a 16-bit PNG), `CameraInfo`, `nav_msgs/Odometry` (or PoseStamped,
  PoseWithCovarianceStamped), `NavSatFix`.
* The console's estimate → `geometry_msgs/PoseWithCovarianceStamped` (`estimate_to_pose_msg`,
  built from the message classes you pass, so it works with rclpy and rosbags types).
* RViz's `/initialpose` (`PoseWithCovarianceStamped`) → an `InitialPose` in UTM.

Convention:
    Stamps are the header stamps in int nanoseconds. The estimate is published in a map-local frame
    (`frame_id`, default "map": UTM − `origin_utm`, x east, y north) so RViz keeps float precision,
    or in "utm" with `origin_utm = (0, 0)`. Its 6×6 covariance has the (x, y, θ) block at rows /
    columns 0, 1, 5 (as AMCL publishes); z, roll and pitch entries are 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from bevpf_core.data import messages as rosmsg
from bevpf_core.live import codec
from bevpf_core.live.schema import (
    CameraInfoHeader,
    DepthHeader,
    GpsHeader,
    IngestMessage,
    OdometryHeader,
    RgbHeader,
)

__all__ = [
    "POSE_MSG_TYPES",
    "InitialPose",
    "camera_info_to_message",
    "depth_to_message",
    "estimate_to_pose_msg",
    "initial_pose_from_msg",
    "navsatfix_to_message",
    "odometry_to_message",
    "rgb_to_message",
]

#: The message classes `estimate_to_pose_msg` needs, by ROS 2 type name.
POSE_MSG_TYPES = (
    "builtin_interfaces/msg/Time",
    "std_msgs/msg/Header",
    "geometry_msgs/msg/Point",
    "geometry_msgs/msg/Quaternion",
    "geometry_msgs/msg/Pose",
    "geometry_msgs/msg/PoseWithCovariance",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
_NS = 1_000_000_000
_COV_INDEX = (0, 1, 5)  # x, y, yaw rows/columns of a 6×6 pose covariance


def _stamp(msg: Any) -> int:
    return rosmsg.stamp_to_ns(msg.header.stamp)


def _frame_id(msg: Any) -> str | None:
    return str(msg.header.frame_id)[:256] or None


def _data(msg: Any) -> bytes:
    return np.asarray(msg.data, dtype=np.uint8).tobytes()


def rgb_to_message(msg: Any, *, jpeg_quality: int = 90, where: str = "rgb") -> IngestMessage:
    """A colour `sensor_msgs/Image` or `CompressedImage` as an "rgb" message.

    A JPEG or PNG `CompressedImage` is passed through unchanged (except a "compressed rgb8" one,
    whose channels OpenCV stored swapped: decoded and re-encoded); raw images (rgb8, bgr8, mono8,
    rgba8, bgra8) are encoded as JPEG.

    Raises:
        UnsupportedEncodingError, ValueError: as `bevpf_core.data.messages.decode_rgb`, naming `where`.
    """
    stamp, frame_id = _stamp(msg), _frame_id(msg)
    if hasattr(msg, "format"):
        rosmsg.check_rgb_encoding(msg, where=where)
        data = _data(msg)
        if "compressed rgb8" not in str(msg.format).lower():
            encoding = "jpeg" if data.startswith(b"\xff\xd8") else "png"
            return IngestMessage(RgbHeader(stamp_ns=stamp, encoding=encoding, frame_id=frame_id), data)
    rgb = rosmsg.decode_rgb(msg, where=where)
    payload = codec.encode_rgb(rgb, "jpeg", jpeg_quality=jpeg_quality)
    return IngestMessage(RgbHeader(stamp_ns=stamp, encoding="jpeg", frame_id=frame_id), payload)


def depth_to_message(
    msg: Any, *, scale_m_per_unit: float = 0.001, max_depth_m: float = 100.0, where: str = "depth"
) -> IngestMessage:
    """A depth `sensor_msgs/Image` or `CompressedImage` as a "depth" message (16-bit PNG).

    A 16-bit PNG ("16UC1; compressedDepth png" without its 12-byte header, or "16UC1; png") is
    passed through with `scale_m_per_unit`; anything else (16UC1 / mono16 / 32FC1 images,
    32FC1 compressedDepth) is converted to metres and written as a PNG in millimetres.

    Args:
        msg: the message.
        scale_m_per_unit: metres per unit of integer depth (0.001: millimetres).
        max_depth_m: depth beyond this is invalid (0) in converted images.
        where: names the topic in errors.

    Raises:
        UnsupportedEncodingError, ValueError: as `bevpf_core.data.messages.decode_depth`.
    """
    stamp, frame_id = _stamp(msg), _frame_id(msg)
    encoding = rosmsg.depth_encoding(msg, where=where)
    if hasattr(msg, "format") and encoding == "16UC1":
        data = _data(msg)
        if "compresseddepth" in str(msg.format).lower():
            data = data[12:]  # compressed_depth_image_transport's ConfigHeader
        return IngestMessage(
            DepthHeader(stamp_ns=stamp, encoding="png16", scale_m_per_unit=scale_m_per_unit, frame_id=frame_id), data
        )
    depth_m = rosmsg.decode_depth(msg, scale_m_per_unit=scale_m_per_unit, max_depth_m=max_depth_m, where=where)
    h, w = depth_m.shape
    header = DepthHeader(stamp_ns=stamp, encoding="png16", width=w, height=h, scale_m_per_unit=0.001, frame_id=frame_id)
    return IngestMessage(header, codec.encode_depth(depth_m, "png16", scale_m_per_unit=0.001))


def camera_info_to_message(
    msg: Any, *, T_robot_camera: np.ndarray | None = None, where: str = "camera_info"
) -> IngestMessage:
    """A `sensor_msgs/CameraInfo` as a "camera_info" message, with the extrinsic when known.

    Args:
        msg: the message (ROS 2 `k` / `d`, or ROS 1 `K` / `D`).
        T_robot_camera: (4, 4) camera-optical → robot transform (from tf or the source config).
        where: names the topic in errors.

    Raises:
        ValueError: an uncalibrated K (all zeros), naming `where`.
    """
    K = rosmsg.camera_info_K(msg, where=where)
    distortion = rosmsg.camera_info_distortion(msg)
    header = CameraInfoHeader(
        stamp_ns=_stamp(msg),
        width=int(msg.width),
        height=int(msg.height),
        K=K.tolist(),
        distortion=[float(v) for v in distortion[:16]] or None,
        T_robot_camera=None if T_robot_camera is None else np.asarray(T_robot_camera, float).reshape(4, 4).tolist(),
        frame_id=_frame_id(msg),
    )
    return IngestMessage(header)


def odometry_to_message(msg: Any) -> IngestMessage:
    """A `nav_msgs/Odometry` (or `PoseStamped`, `PoseWithCovarianceStamped`) as an "odometry" message.

    Raises:
        ValueError: a non-finite pose (pydantic names the field).
    """
    x, y, yaw = rosmsg.pose_msg_to_se2(msg)
    return IngestMessage(OdometryHeader(stamp_ns=_stamp(msg), x=x, y=y, yaw=yaw, frame_id=_frame_id(msg)))


def navsatfix_to_message(msg: Any) -> IngestMessage:
    """A `sensor_msgs/NavSatFix` as a "gps" message (no fix, or non-finite coordinates: `has_fix` false).

    The east/north block of the ENU position covariance is sent unless the message says it is
    unknown.
    """
    fix = rosmsg.navsatfix_to_arrays(msg)
    cov = fix.cov_en_m2.tolist() if np.isfinite(fix.cov_en_m2).all() else None
    ok = fix.has_fix and -90 <= fix.lat_deg <= 90 and -180 <= fix.lon_deg <= 180
    altitude = float(msg.altitude)
    header = GpsHeader(
        stamp_ns=_stamp(msg),
        latitude_deg=fix.lat_deg if ok else 0.0,
        longitude_deg=fix.lon_deg if ok else 0.0,
        altitude_m=altitude if math.isfinite(altitude) else None,
        cov_en_m2=cov if ok else None,
        has_fix=ok,
        frame_id=_frame_id(msg),
    )
    return IngestMessage(header)


def estimate_to_pose_msg(
    pose_utm: tuple[float, float, float] | np.ndarray,
    covariance: np.ndarray,
    *,
    stamp_ns: int,
    types: Mapping[str, type],
    frame_id: str = "map",
    origin_utm: tuple[float, float] | np.ndarray = (0.0, 0.0),
) -> Any:
    """Build a `geometry_msgs/PoseWithCovarianceStamped` of an estimate.

    Args:
        pose_utm: (3,) easting, northing (m), θ (rad, CCW from east).
        covariance: (3, 3) covariance of (x, y, θ); NaN entries are published as 0.
        stamp_ns: the estimate's stamp (the robot's clock: the frame's stamp).
        types: the classes of `POSE_MSG_TYPES` by name (rclpy's, or `typestore.types` of rosbags).
        frame_id: the frame published in.
        origin_utm: subtracted from the position ((0, 0) to publish absolute UTM).

    Returns:
        The message, built with keyword arguments only.
    """
    x, y, theta = (float(v) for v in pose_utm)
    cov6 = np.zeros((6, 6))
    cov3 = np.nan_to_num(np.asarray(covariance, dtype=np.float64).reshape(3, 3), nan=0.0)
    cov6[np.ix_(_COV_INDEX, _COV_INDEX)] = cov3
    q = rosmsg.quaternion_from_yaw(theta)
    T = types
    sec, nanosec = divmod(int(stamp_ns), _NS)
    return T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                        frame_id=frame_id),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x - float(origin_utm[0]), y=y - float(origin_utm[1]), z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                              w=float(q[3])),
            ),
            covariance=cov6.ravel(),
        ),
    )


@dataclass(frozen=True)
class InitialPose:
    """An operator's initial pose (from RViz's "2D Pose Estimate").

    Attributes:
        x, y: UTM easting, northing (m); theta: heading (rad, CCW from east).
        sigma_xy_m, sigma_yaw_rad: the spread from the message's covariance, None where it is 0
            (then the filter's configured spread applies).
    """

    x: float
    y: float
    theta: float
    sigma_xy_m: float | None
    sigma_yaw_rad: float | None

    def to_request(self) -> dict[str, Any]:
        """The body of the console's `POST /api/init` (UTM frame)."""
        body: dict[str, Any] = {"x": self.x, "y": self.y, "theta": self.theta, "frame": "utm"}
        if self.sigma_xy_m is not None:
            body["sigma_xy_m"] = self.sigma_xy_m
        if self.sigma_yaw_rad is not None:
            body["sigma_yaw_rad"] = self.sigma_yaw_rad
        return body


def initial_pose_from_msg(
    msg: Any, *, origin_utm: tuple[float, float] | np.ndarray, local_frame: str = "map", utm_frame: str = "utm"
) -> InitialPose:
    """Read a `PoseWithCovarianceStamped` (RViz `/initialpose`) as an `InitialPose` in UTM.

    Args:
        msg: the message; its `header.frame_id` must be `local_frame` (positions relative to
            `origin_utm`) or `utm_frame` (absolute UTM).
        origin_utm: the map-local origin (`GeoMap.origin_utm`, the console's state `map.origin`).
        local_frame, utm_frame: the accepted frame names.

    Raises:
        ValueError: another frame, or a non-finite pose or covariance (naming the field).
    """
    frame = str(msg.header.frame_id).lstrip("/")
    if frame not in (local_frame, utm_frame):
        raise ValueError(
            f"/initialpose header.frame_id is {frame!r}; expected {local_frame!r} (map-local) or {utm_frame!r} "
            "(set RViz's fixed frame to one of them)"
        )
    x, y, theta = rosmsg.pose_msg_to_se2(msg)
    if not all(math.isfinite(v) for v in (x, y, theta)):
        raise ValueError(f"/initialpose pose.pose is not finite: ({x}, {y}, {theta})")
    if frame == local_frame:
        x, y = x + float(origin_utm[0]), y + float(origin_utm[1])
    cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
    var_xy, var_yaw = 0.5 * (cov[0, 0] + cov[1, 1]), cov[5, 5]
    if not (math.isfinite(var_xy) and math.isfinite(var_yaw)) or var_xy < 0 or var_yaw < 0:
        raise ValueError(f"/initialpose pose.covariance has invalid variances (xy {var_xy}, yaw {var_yaw})")
    return InitialPose(
        x=x, y=y, theta=theta,
        sigma_xy_m=math.sqrt(var_xy) if var_xy > 0 else None,
        sigma_yaw_rad=math.sqrt(var_yaw) if var_yaw > 0 else None,
    )

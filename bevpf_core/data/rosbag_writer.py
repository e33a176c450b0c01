"""Write a `Log` as a ROS bag (ROS 2 mcap by default) plus a YAML sidecar, so `BagLog` reads it back.

A real robot's recording and a generated world take the same path through the code: both are bags
with the standard messages (docs/data_contract.md §3.1) and a `<bag>.yaml` sidecar holding what a bag cannot say
(the orthophoto, the UTM zone, the split, …).

Messages, per frame at its stamp (topic names from `TopicsConfig`; a role set to None is not written):
    rgb:          `sensor_msgs/CompressedImage` ("rgb8; jpeg compressed bgr8" / "rgb8; png compressed
                  bgr8") or `sensor_msgs/Image` rgb8 (`rgb_format="raw"`), frame `camera_frame`.
    depth:        `sensor_msgs/Image` 16UC1 in millimetres (0 = invalid; depth ≥ 65.5345 m cannot be
                  stored and is written as 0, with a warning), or the same as
                  "16UC1; compressedDepth png" `CompressedImage` (`depth_format="compressedDepth"`).
    camera_info:  `sensor_msgs/CameraInfo` with K, P = [K | 0], no distortion.
    odometry:     `nav_msgs/Odometry`, frame "odom" → `robot_frame`.
    ground_truth: `nav_msgs/Odometry`, frame "utm" → `robot_frame`, absolute UTM easting/northing in
                  the float64 position fields (exact: float64 resolves ~1 nm at 10⁷ m), only for
                  frames that have one.
    gps:          `sensor_msgs/NavSatFix` from the frame's `GpsFix` (UTM → WGS 84 in the fix's zone);
                  altitude is unknown (NaN, as the message definition prescribes), the horizontal
                  covariance goes in the east/north block, the altitude variance is NaN.
    tf_static:    one `tf2_msgs/TFMessage` with `robot_frame` → `camera_frame` = `T_robot_camera`.
"""

from __future__ import annotations

import shutil
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from tqdm import tqdm

from bevpf_core.config.schema import TopicsConfig
from bevpf_core.data import messages as rosmsg
from bevpf_core.data.bag_files import SIDECAR_VERSION, BagWarning, sidecar_path
from bevpf_core.data.frame import Frame, Log
from bevpf_core.geo.utm import utm_to_latlon

__all__ = ["READER_METADATA_KEYS", "RosMessageFactory", "write_bag"]

#: Keys `BagLog` adds to `metadata` about the bag it read; they describe that bag, not the recording,
#: and are not copied into a new sidecar.
READER_METADATA_KEYS = frozenset(
    {
        "path",
        "format",
        "topics",
        "topic_types",
        "counts",
        "out_of_order",
        "duplicate_stamps",
        "missing_topics",
        "has_depth",
        "has_ground_truth",
        "T_robot_camera_from",
        "ground_truth_frame_id",
        "distortion",
        "start_time_s",
        "duration_s",
    }
)
_NS = 1_000_000_000
_MAX_DEPTH_MM = 65534  # 65535 reads back as "saturated = invalid"
_TF_MESSAGE_ROS1 = "geometry_msgs/TransformStamped[] transforms\n"


class RosMessageFactory:
    """Builds and serialises the messages of one bag flavour (ROS 1 or ROS 2) with `rosbags` types.

    Args:
        ros1: ROS 1 types (Noetic; `Header.seq`, `CameraInfo.K`) and serialisation instead of ROS 2
            (Humble, CDR).
    """

    def __init__(self, *, ros1: bool = False) -> None:
        self.ros1 = ros1
        self.typestore = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if ros1 and "tf2_msgs/msg/TFMessage" not in self.typestore.types:
            self.typestore.register(get_types_from_msg(_TF_MESSAGE_ROS1, "tf2_msgs/msg/TFMessage"))
        self._t = self.typestore.types

    def serialize(self, msg: Any) -> bytes:
        """Bytes of a message as stored in this flavour's bags."""
        if self.ros1:
            return bytes(self.typestore.serialize_ros1(msg, msg.__msgtype__))
        return bytes(self.typestore.serialize_cdr(msg, msg.__msgtype__))

    # --- building blocks
    def header(self, stamp_ns: int, frame_id: str) -> Any:
        stamp = self._t["builtin_interfaces/msg/Time"](sec=int(stamp_ns // _NS), nanosec=int(stamp_ns % _NS))
        if self.ros1:
            return self._t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
        return self._t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _vector3(self, xyz: Any) -> Any:
        return self._t["geometry_msgs/msg/Vector3"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))

    def _quaternion(self, xyzw: Any) -> Any:
        x, y, z, w = (float(v) for v in xyzw)
        return self._t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)

    def _pose(self, x: float, y: float, yaw_rad: float) -> Any:
        point = self._t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
        return self._t["geometry_msgs/msg/Pose"](
            position=point, orientation=self._quaternion(rosmsg.quaternion_from_yaw(yaw_rad))
        )

    # --- messages
    def image(self, stamp_ns: int, frame_id: str, array: np.ndarray, encoding: str) -> Any:
        """`sensor_msgs/Image` of a C-contiguous array (rgb8/bgr8/mono8/… or 16UC1/32FC1, little-endian)."""
        array = np.ascontiguousarray(array)
        height, width = array.shape[:2]
        return self._t["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns, frame_id),
            height=int(height),
            width=int(width),
            encoding=encoding,
            is_bigendian=0,
            step=int(array.strides[0]),
            data=np.frombuffer(array.tobytes(), dtype=np.uint8),
        )

    def compressed_image(self, stamp_ns: int, frame_id: str, data: bytes, fmt: str) -> Any:
        """`sensor_msgs/CompressedImage` with a given payload and `format` string."""
        return self._t["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, frame_id), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
        )

    def camera_info(self, stamp_ns: int, frame_id: str, K: np.ndarray, width: int, height: int) -> Any:
        """`sensor_msgs/CameraInfo` of a rectified pinhole camera (no distortion)."""
        K = np.asarray(K, dtype=np.float64)
        P = np.hstack([K, np.zeros((3, 1))])
        roi = self._t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        matrices = {"d": np.zeros(5), "k": K.ravel(), "r": np.eye(3).ravel(), "p": P.ravel()}
        if self.ros1:
            matrices = {name.upper(): value for name, value in matrices.items()}
        return self._t["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp_ns, frame_id),
            height=int(height),
            width=int(width),
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **matrices,
        )

    def odometry(self, stamp_ns: int, frame_id: str, child_frame_id: str, pose: np.ndarray) -> Any:
        """`nav_msgs/Odometry` of a planar pose `(x, y, θ)` (z = 0, zero twist and covariances)."""
        pwc = self._t["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(*pose), covariance=np.zeros(36))
        twist = self._t["geometry_msgs/msg/Twist"](linear=self._vector3((0, 0, 0)), angular=self._vector3((0, 0, 0)))
        twc = self._t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36))
        return self._t["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, frame_id), child_frame_id=child_frame_id, pose=pwc, twist=twc
        )

    def pose_stamped(self, stamp_ns: int, frame_id: str, pose: np.ndarray) -> Any:
        """`geometry_msgs/PoseStamped` of a planar pose."""
        return self._t["geometry_msgs/msg/PoseStamped"](header=self.header(stamp_ns, frame_id), pose=self._pose(*pose))

    def pose_with_covariance_stamped(self, stamp_ns: int, frame_id: str, pose: np.ndarray) -> Any:
        """`geometry_msgs/PoseWithCovarianceStamped` of a planar pose (zero covariance)."""
        pwc = self._t["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(*pose), covariance=np.zeros(36))
        return self._t["geometry_msgs/msg/PoseWithCovarianceStamped"](header=self.header(stamp_ns, frame_id), pose=pwc)

    def navsatfix(
        self, stamp_ns: int, frame_id: str, lat_deg: float, lon_deg: float, cov_en_m2: np.ndarray, *, status: int = 0
    ) -> Any:
        """`sensor_msgs/NavSatFix` (altitude unknown = NaN); `status` -1 is STATUS_NO_FIX."""
        cov = np.full((3, 3), np.nan)
        cov[:2, :2] = cov_en_m2
        cov[2, :2] = cov[:2, 2] = 0.0
        diagonal = bool(np.all(np.asarray(cov_en_m2)[[0, 1], [1, 0]] == 0))
        status_msg = self._t["sensor_msgs/msg/NavSatStatus"](status=int(status), service=1)
        return self._t["sensor_msgs/msg/NavSatFix"](
            header=self.header(stamp_ns, frame_id),
            status=status_msg,
            latitude=float(lat_deg),
            longitude=float(lon_deg),
            altitude=float("nan"),
            position_covariance=cov.ravel(),
            position_covariance_type=2 if diagonal else 3,  # DIAGONAL_KNOWN / KNOWN
        )

    def tf_message(self, stamp_ns: int, transforms: Iterable[tuple[str, str, np.ndarray]]) -> Any:
        """`tf2_msgs/TFMessage` of `(parent, child, T_parent_child)` transforms."""
        stamped = []
        for parent, child, T in transforms:
            T = np.asarray(T, dtype=np.float64)
            transform = self._t["geometry_msgs/msg/Transform"](
                translation=self._vector3(T[:3, 3]), rotation=self._quaternion(rosmsg.quaternion_from_matrix(T[:3, :3]))
            )
            stamped.append(
                self._t["geometry_msgs/msg/TransformStamped"](
                    header=self.header(stamp_ns, parent), child_frame_id=child, transform=transform
                )
            )
        return self._t["tf2_msgs/msg/TFMessage"](transforms=stamped)


def _yaml_safe(value: Any, key: str) -> Any:
    """`value` as plain YAML data (numpy → lists/scalars, paths → strings); TypeError names the key."""
    if isinstance(value, Mapping):
        return {str(k): _yaml_safe(v, f"{key}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_yaml_safe(v, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _yaml_safe(value.tolist(), key)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"metadata key {key!r}: a {type(value).__name__} cannot be stored in the YAML sidecar")


def _check_frame(frame: Frame, i: int) -> None:
    rgb, depth = frame.rgb, frame.depth_m
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"frame {i}: rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"frame {i}: depth_m {depth.shape} does not match rgb {rgb.shape[:2]}")
    if np.asarray(frame.K).shape != (3, 3) or np.asarray(frame.T_robot_camera).shape != (4, 4):
        raise ValueError(f"frame {i}: K must be 3×3 and T_robot_camera 4×4")
    if np.asarray(frame.odom_pose).shape != (3,):
        raise ValueError(f"frame {i}: odom_pose must be (3,), got {np.asarray(frame.odom_pose).shape}")


def _frames_of(log: Log | Iterable[Frame]) -> tuple[Iterable[Frame], int | None]:
    if hasattr(log, "__len__") and hasattr(log, "__getitem__"):
        n = len(log)  # type: ignore[arg-type]
        return (log[i] for i in range(n)), n  # type: ignore[index]
    return iter(log), None


def write_bag(
    log: Log | Iterable[Frame],
    path: Path | str,
    *,
    rgb_format: Literal["jpeg", "png", "raw"] = "jpeg",
    depth_format: Literal["raw", "compressedDepth"] = "raw",
    topics: TopicsConfig | None = None,
    utm_epsg: int | None = None,
    robot_frame: str = "base_link",
    camera_frame: str = "camera_color_optical_frame",
    metadata: Mapping[str, Any] | None = None,
    storage: Literal["mcap", "sqlite3", "ros1"] = "mcap",
    jpeg_quality: int = 95,
    progress: bool = True,
) -> Path:
    """Write frames as a ROS bag and its `<bag>.yaml` sidecar, one frame at a time.

    Args:
        log: a `Log` (read with `log[i]`, one frame in memory at a time) or any iterable of frames
            (e.g. a generator, so a generated world is never held whole); stamps must increase.
        path: the bag to create: a directory for ROS 2 (`storage` "mcap" or "sqlite3"), a `.bag`
            file for ROS 1. Must not exist.
        rgb_format: "jpeg" (lossy), "png" or "raw" (both exact).
        depth_format: "raw" (16UC1 Image) or "compressedDepth" (16UC1 PNG CompressedImage).
        topics: topic per role; the schema defaults (which `configs/sources/default.yaml` reads)
            when None. Roles set to None are not written; rgb and odometry are required.
        utm_epsg: UTM zone of the ground truth and GPS, stored in the sidecar; default
            `metadata["utm_epsg"]`, then `log.metadata["utm_epsg"]`, then the first GPS fix's zone.
        robot_frame, camera_frame: TF frame names (the camera frame is an optical frame).
        metadata: stored in the sidecar (map path, split, …), over `log.metadata` (whose keys
            describing a bag that was read, `READER_METADATA_KEYS`, are left out). Values must be
            YAML data (numpy arrays and paths are converted).
        storage: "mcap" (ROS 2, the default), "sqlite3" (ROS 2) or "ros1".
        jpeg_quality: 0–100 for `rgb_format="jpeg"`.
        progress: show a progress bar.

    Returns:
        The bag's path. The sidecar is `sidecar_path(path)`, holding `{"bevpf_sidecar_version": 1,
        "metadata": {...}}` with `utm_epsg`, `robot_frame`, `camera_frame`, `rgb_format`,
        `frames` added.

    Raises:
        FileExistsError: `path` or its sidecar exists.
        ValueError: a frame is malformed, stamps do not increase, `T_robot_camera` changes between
            frames, rgb/odometry topics are None, or metadata are not YAML data. Nothing is left
            behind on failure.
    """
    path = Path(path)
    topics = topics or TopicsConfig()
    if rgb_format not in ("jpeg", "png", "raw"):
        raise ValueError(f"rgb_format must be 'jpeg', 'png' or 'raw', got {rgb_format!r}")
    if depth_format not in ("raw", "compressedDepth"):
        raise ValueError(f"depth_format must be 'raw' or 'compressedDepth', got {depth_format!r}")
    if storage not in ("mcap", "sqlite3", "ros1"):
        raise ValueError(f"storage must be 'mcap', 'sqlite3' or 'ros1', got {storage!r}")
    if storage == "ros1" and path.suffix != ".bag":
        raise ValueError(f"{path}: a ROS 1 bag's name must end in .bag")
    if topics.rgb is None or topics.odometry is None:
        raise ValueError("topics.rgb and topics.odometry must be set to write a readable bag")
    sidecar = sidecar_path(path)
    for p in (path, sidecar):
        if p.exists():
            raise FileExistsError(f"{p} exists already; not overwriting")

    log_meta = dict(getattr(log, "metadata", {}) or {})
    sidecar_meta = {k: v for k, v in log_meta.items() if k not in READER_METADATA_KEYS}
    sidecar_meta.update(metadata or {})
    epsg = utm_epsg if utm_epsg is not None else sidecar_meta.get("utm_epsg")
    sidecar_meta = _yaml_safe(sidecar_meta, "metadata")  # fail before writing anything

    factory = RosMessageFactory(ros1=storage == "ros1")
    if storage == "ros1":
        writer: Any = Ros1Writer(path)
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Ros2Writer(path, version=9, storage_plugin=plugin)
    frames, total = _frames_of(log)
    connections: dict[str, Any] = {}

    def write(role: str, stamp_ns: int, msg: Any) -> None:
        topic = getattr(topics, role)
        if role not in connections:
            connections[role] = writer.add_connection(topic, msg.__msgtype__, typestore=factory.typestore)
        writer.write(connections[role], stamp_ns, factory.serialize(msg))

    n_frames = 0
    n_depth_clipped = 0
    T_first: np.ndarray | None = None
    last_ns = -1
    writer.open()
    try:
        for i, frame in enumerate(
            tqdm(frames, total=total, desc=f"writing {path.name}", unit="frame", disable=not progress)
        ):
            _check_frame(frame, i)
            stamp_ns = round(float(frame.timestamp_s) * _NS)
            if stamp_ns <= last_ns:
                raise ValueError(f"frame {i}: timestamp {frame.timestamp_s!r} s does not increase")
            last_ns = stamp_ns
            T = np.asarray(frame.T_robot_camera, dtype=np.float64)
            if T_first is None:
                T_first = T
                if topics.tf_static is not None:
                    write("tf_static", stamp_ns, factory.tf_message(stamp_ns, [(robot_frame, camera_frame, T)]))
            elif not np.allclose(T, T_first, atol=1e-9):
                raise ValueError(f"frame {i}: T_robot_camera differs from frame 0; /tf_static holds one extrinsic")

            h, w = frame.rgb.shape[:2]
            if rgb_format == "raw":
                rgb_msg = factory.image(stamp_ns, camera_frame, frame.rgb, "rgb8")
            else:
                ext, params = (
                    (".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]) if rgb_format == "jpeg" else (".png", [])
                )
                ok, buf = cv2.imencode(ext, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), params)
                if not ok:
                    raise ValueError(f"frame {i}: OpenCV could not encode the RGB image as {rgb_format}")
                rgb_msg = factory.compressed_image(
                    stamp_ns, camera_frame, buf.tobytes(), f"rgb8; {rgb_format} compressed bgr8"
                )
            write("rgb", stamp_ns, rgb_msg)

            if topics.depth is not None:
                depth = np.asarray(frame.depth_m, dtype=np.float64)
                valid = np.isfinite(depth) & (depth > 0)
                depth_mm = np.where(valid, np.round(np.where(valid, depth, 0) * 1000.0), 0)
                too_far = depth_mm > _MAX_DEPTH_MM
                n_depth_clipped += int(np.count_nonzero(too_far))
                depth_mm = np.where(too_far, 0, depth_mm).astype(np.uint16)
                if depth_format == "raw":
                    depth_msg = factory.image(stamp_ns, camera_frame, depth_mm, "16UC1")
                else:
                    depth_msg = factory.compressed_image(
                        stamp_ns, camera_frame, rosmsg.encode_compressed_depth(depth_mm), "16UC1; compressedDepth png"
                    )
                write("depth", stamp_ns, depth_msg)
            if topics.camera_info is not None:
                write("camera_info", stamp_ns, factory.camera_info(stamp_ns, camera_frame, frame.K, w, h))
            write("odometry", stamp_ns, factory.odometry(stamp_ns, "odom", robot_frame, frame.odom_pose))
            if frame.gt_pose_utm is not None and topics.ground_truth is not None:
                write("ground_truth", stamp_ns, factory.odometry(stamp_ns, "utm", robot_frame, frame.gt_pose_utm))
            if frame.gps is not None and topics.gps is not None:
                lat, lon = utm_to_latlon(frame.gps.xy_utm[0], frame.gps.xy_utm[1], frame.gps.epsg)
                write("gps", stamp_ns, factory.navsatfix(stamp_ns, "gps", float(lat), float(lon), frame.gps.cov_xy_m2))
                if epsg is None:
                    epsg = int(frame.gps.epsg)
            n_frames += 1
        writer.close()
    except BaseException:
        try:
            writer.abort()
        finally:
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
        raise

    if n_depth_clipped:
        warnings.warn(
            f"{path}: {n_depth_clipped} depth pixels ≥ 65.5345 m cannot be stored in 16UC1 mm "
            "and were written as 0 (invalid)",
            BagWarning,
            stacklevel=2,
        )
    sidecar_meta.update(
        utm_epsg=epsg, robot_frame=robot_frame, camera_frame=camera_frame, rgb_format=rgb_format, frames=n_frames
    )
    tmp = sidecar.with_name(sidecar.name + ".tmp")
    tmp.write_text(
        yaml.safe_dump({"bevpf_sidecar_version": SIDECAR_VERSION, "metadata": sidecar_meta}, sort_keys=False)
    )
    tmp.replace(sidecar)
    return path

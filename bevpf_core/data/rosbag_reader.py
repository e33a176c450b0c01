"""ROS bags as a random-access `Log`: ROS 1 `.bag`, ROS 2 directories (sqlite3 or mcap) and bare `.mcap`.

`BagLog.open(path, source)` makes one pass over the topics named in the source config: it keeps every
odometry, ground-truth, GPS, camera-info and `/tf_static` message (they are small) and, for images,
only where to find each one again (its connection, receive time and rank). `log[i]` then seeks to
frame i's RGB and depth messages and decodes those two alone, so memory grows with the index, never
with the images.

Convention:
    A message's time is its header stamp (falling back to the bag receive time when the stamp is
    zero). Frames are the RGB images, at their stamps; a depth image is paired when its stamp is
    within `depth_pair_tolerance_s`; odometry and ground truth are interpolated along the SE(2)
    geodesic between the two samples around the stamp when their gap is at most
    `interp_tolerance_s`, and so is the GPS position (linearly). Frames without depth (unless depth is
    waived) or without odometry are dropped and counted in `metadata["counts"]`. Samples whose stamps
    go backwards are sorted, with a `BagWarning`, and counted in `metadata["out_of_order"]`; repeated
    stamps keep the first sample. Ground truth is read as UTM `(easting, northing, θ)` whatever its
    `frame_id` (recorded in `metadata["ground_truth_frame_id"]`); NavSatFix positions are projected
    to UTM (zone: the sidecar's `utm_epsg`, else the first fix's) and their ENU covariance is used as
    the UTM one (the grid convergence, < 3° inside a zone, is neglected). `T_robot_camera` maps the
    camera's *optical* frame (z forward, x right, y down, REP 103) into `robot_frame`.
"""

from __future__ import annotations

import os
import threading
import warnings
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from bevpf_core.config.schema import SourceConfig
from bevpf_core.data import messages as rosmsg
from bevpf_core.data.frame import Frame, GpsFix
from bevpf_core.data.interpolation import interpolate_linear, interpolate_se2, match_nearest, sort_stamps
from bevpf_core.geo.utm import latlon_to_utm
from bevpf_core.data.tartandrive import tartandrive_to_utm

__all__ = [
    "BagError",
    "BagIndex",
    "BagLog",
    "BagWarning",
    "FrameTable",
    "GPS_TYPES",
    "IMAGE_TYPES",
    "POSE_TYPES",
    "ROLE_TYPES",
    "SIDECAR_VERSION",
    "bag_format",
    "index_bag",
    "open_bag_reader",
    "pair_frames",
    "project_gps",
    "read_sidecar",
    "sidecar_path",
]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
GPS_TYPES = ("sensor_msgs/msg/NavSatFix",)
#: The message types accepted per role of `TopicsConfig`.
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "rgb": IMAGE_TYPES,
    "depth": IMAGE_TYPES,
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "odometry": POSE_TYPES,
    "ground_truth": POSE_TYPES,
    "gps": GPS_TYPES,
    "tf_static": ("tf2_msgs/msg/TFMessage",),
}
SIDECAR_VERSION = 1  # of the <bag>.yaml sidecar written by write_bag
_NS = 1_000_000_000


class BagError(ValueError):
    """A bag cannot be used as configured; the message names the file, topic or field at fault."""


class BagWarning(UserWarning):
    """Something in a bag was repaired or ignored (out-of-order stamps, missing optional topics, …)."""


# ------------------------------------------------------------------------------- files and readers


def sidecar_path(bag_path: Path | str) -> Path:
    """The YAML sidecar of a bag: `<bag name>.yaml` beside it (`run1/` → `run1.yaml`, `x.mcap` → `x.mcap.yaml`)."""
    bag_path = Path(bag_path)
    return bag_path.parent / f"{bag_path.name}.yaml"


def read_sidecar(bag_path: Path | str) -> dict[str, Any] | None:
    """The `metadata` mapping stored in a bag's sidecar by `write_bag`, or None without a sidecar.

    Raises:
        BagError: the sidecar exists but is not a bevpf sidecar.
    """
    path = sidecar_path(bag_path)
    if not path.is_file():
        return None
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise BagError(f"{path}: sidecar is not valid YAML: {exc}") from None
    if not isinstance(data, dict) or "bevpf_sidecar_version" not in data or not isinstance(data.get("metadata"), dict):
        raise BagError(f"{path}: not a bevpf bag sidecar (expected keys 'bevpf_sidecar_version' and 'metadata')")
    if data["bevpf_sidecar_version"] > SIDECAR_VERSION:
        raise BagError(
            f"{path}: sidecar version {data['bevpf_sidecar_version']} is newer than this reader ({SIDECAR_VERSION})"
        )
    return dict(data["metadata"])


def bag_format(path: Path | str) -> str:
    """ "ros1", "ros2-mcap" or "ros2-sqlite3" from a bag path (a ROS 2 directory's metadata.yaml decides).

    Raises:
        FileNotFoundError: the path does not exist. BagError: not a bag path.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: bag not found")
    if path.is_dir():
        meta = path / "metadata.yaml"
        if not meta.is_file():
            raise BagError(f"{path}: a directory without metadata.yaml is not a ROS 2 bag")
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            storage = str(info["storage_identifier"])
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise BagError(f"{meta}: not a rosbag2 metadata file ({type(exc).__name__}: {exc})") from None
        return f"ros2-{storage}"
    suffix = path.suffix.lower()
    formats = {".bag": "ros1", ".mcap": "ros2-mcap", ".db3": "ros2-sqlite3"}
    if suffix not in formats:
        raise BagError(f"{path}: unknown bag type {suffix!r}; expected a .bag, .mcap, .db3 file or a ROS 2 directory")
    return formats[suffix]


_READER_ERRORS = (AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError, EOFError, OSError)


def _corrupt(path: Path, exc: BaseException) -> BagError:
    return BagError(f"{path}: cannot read bag, it may be truncated or corrupt ({type(exc).__name__}: {exc})")


def open_bag_reader(path: Path | str) -> AnyReader:
    """An opened `rosbags` `AnyReader` over one bag (close it, or use it as a context manager).

    Bags without embedded message definitions are read with the ROS 1 Noetic / ROS 2 Humble types.

    Raises:
        FileNotFoundError: no such path. BagError: not a bag, or unreadable (truncated, corrupt).
    """
    path = Path(path)
    fmt = bag_format(path)
    store = Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE
    try:
        reader = AnyReader([path], default_typestore=get_typestore(store))
        reader.open()
    except FileNotFoundError:
        raise
    except (*_READER_ERRORS, ValueError, KeyError, IndexError, AssertionError) as exc:
        raise _corrupt(path, exc) from exc
    return reader


def _iter_messages(reader: AnyReader, connections: list, path: Path) -> Iterator[tuple[Any, int, bytes]]:
    """`reader.messages(connections)`, with the library's errors on damaged data turned into `BagError`."""
    if not connections:
        return
    gen = reader.messages(connections=connections)
    while True:
        try:
            item = next(gen)
        except StopIteration:
            return
        except (*_READER_ERRORS, ValueError, KeyError, IndexError, AssertionError) as exc:
            raise _corrupt(path, exc) from exc
        yield item


def _deserialize(reader: AnyReader, raw: bytes, conn: Any, bag_ns: int, path: Path) -> Any:
    try:
        return reader.deserialize(raw, conn.msgtype)
    except (*_READER_ERRORS, ValueError, KeyError, IndexError, AssertionError) as exc:
        raise BagError(
            f"{path}: message on topic {conn.topic} ({conn.msgtype}) at bag time {bag_ns / _NS:.9f} s "
            f"does not deserialize: {type(exc).__name__}: {exc}"
        ) from exc


def _topic_listing(topics: Mapping[str, Any]) -> str:
    if not topics:
        return "(the bag has no topics)"
    return "\n".join(f"  {name}  [{info.msgtype}, {info.msgcount} msgs]" for name, info in sorted(topics.items()))


def _strip_frame(frame_id: str) -> str:
    return frame_id.lstrip("/")


# -------------------------------------------------------------------------------------- the index


@dataclass
class _ImageStream:
    """Where each image of one topic is; the arrays are sorted by stamp after indexing."""

    topic: str
    connections: list[tuple[str, int]] = field(default_factory=list)  # (topic, connection id)
    stamps_ns: Any = field(default_factory=list)
    bag_ns: Any = field(default_factory=list)
    conn_index: Any = field(default_factory=list)
    rank: Any = field(default_factory=list)  # among messages of this connection with the same bag time
    encodings: set[str] = field(default_factory=set)
    frame_id: str | None = None


@dataclass
class _PoseStream:
    topic: str
    stamps_ns: Any = field(default_factory=list)
    poses: Any = field(default_factory=list)  # (N, 3) x, y, yaw
    frame_id: str | None = None


@dataclass
class _GpsStream:
    topic: str
    stamps_ns: Any = field(default_factory=list)
    latlon: Any = field(default_factory=list)  # (N, 2) degrees
    cov_en_m2: Any = field(default_factory=list)  # (N, 2, 2)
    n_no_fix: int = 0
    xy_utm: Any = None  # (N, 2), filled by _project_gps
    epsg: int | None = None


@dataclass
class _CameraInfoStream:
    topic: str
    stamps_ns: Any = field(default_factory=list)
    K: Any = field(default_factory=list)  # (N, 3, 3)
    sizes: Any = field(default_factory=list)  # (N, 2) width, height
    distortion: np.ndarray | None = None


@dataclass
class BagIndex:
    """What one pass over a bag learned; the input of `BagLog` and of `bevpf log info`.

    Attributes:
        path: the bag.
        format: "ros1", "ros2-mcap" or "ros2-sqlite3".
        topics: topic → (message type, message count) as stored in the bag.
        roles: role → topic for the roles configured and present in the bag.
        missing_roles: role → configured topic that is not in the bag (optional roles only).
        images, poses, gps, camera_info: streams per topic (sorted by stamp, unique stamps).
        tf_static: (parent, child) → 4×4 `T_parent_child` from every TFMessage on the tf_static topic.
        topic_times: topic → (count, first, last bag receive time in ns) for every topic read.
        out_of_order, duplicates: topic → number of samples sorted / dropped.
        start_ns, end_ns: the first and last receive time of the topics read.
    """

    path: Path
    format: str
    topics: dict[str, tuple[str, int]]
    roles: dict[str, str]
    missing_roles: dict[str, str]
    images: dict[str, _ImageStream]
    poses: dict[str, _PoseStream]
    gps: dict[str, _GpsStream]
    camera_info: dict[str, _CameraInfoStream]
    tf_static: dict[tuple[str, str], np.ndarray]
    topic_times: dict[str, tuple[int, int, int]]
    out_of_order: dict[str, int]
    duplicates: dict[str, int]
    start_ns: int
    end_ns: int


def _resolve_roles(
    reader: AnyReader, source: SourceConfig, path: Path, required: set[str], strict: bool
) -> tuple[dict[str, str], dict[str, str]]:
    """Map each configured role to its topic; check presence and message types.

    Required roles missing (or any role of the wrong type) raise `BagError` listing the bag's topics;
    optional roles missing are returned in the second mapping.
    """
    topics = reader.topics
    roles: dict[str, str] = {}
    missing: dict[str, str] = {}
    hints = {"depth": "; open with require_depth=False to read RGB-only frames", "camera_info": "; or give K"}
    for role, accepted in ROLE_TYPES.items():
        topic = getattr(source.topics, role)
        if topic is None:
            if role in required and strict:
                raise BagError(
                    f"{path}: the source config sets no topic for the {role!r} role (topics.{role}), which is "
                    f"required{hints.get(role, '')}"
                )
            continue
        info = topics.get(topic)
        if info is None:
            if role in required and strict:
                raise BagError(
                    f"{path}: topic {topic!r} (role {role!r}, source config topics.{role}) is not in the bag"
                    f"{hints.get(role, '')}. Available topics:\n{_topic_listing(topics)}"
                )
            missing[role] = topic
            continue
        if info.msgtype not in accepted:
            raise BagError(
                f"{path}: topic {topic!r} (role {role!r}) has type {info.msgtype}; "
                f"expected one of {', '.join(accepted)}"
            )
        roles[role] = topic
    return roles, missing


def _finish_stream(
    stream: Any, arrays: dict[str, Any], out_of_order: dict[str, int], duplicates: dict[str, int]
) -> None:
    """Sort a stream's lists by stamp, drop repeated stamps, and store numpy arrays on it."""
    stamps = np.asarray(stream.stamps_ns, dtype=np.int64)
    result = sort_stamps(stamps)
    if result.n_out_of_order:
        out_of_order[stream.topic] = result.n_out_of_order
    if result.n_duplicates:
        duplicates[stream.topic] = result.n_duplicates
    stream.stamps_ns = stamps[result.order]
    for name, (dtype, shape) in arrays.items():
        values = np.asarray(getattr(stream, name), dtype=dtype).reshape(-1, *shape)
        setattr(stream, name, values[result.order])


def index_bag(
    reader: AnyReader,
    path: Path,
    source: SourceConfig,
    *,
    required: set[str],
    strict: bool = True,
    all_topics: bool = False,
) -> BagIndex:
    """One pass over a bag's messages.

    Args:
        reader: an opened reader of the bag.
        path: the bag (for messages).
        source: topic names per role.
        required: roles that must be present (with `strict`).
        strict: raise on missing required roles; otherwise record them as missing.
        all_topics: read every topic: count all of them and decode every pose and NavSatFix topic,
            not just the configured ones (for `bevpf log info`).

    Raises:
        BagError: a required topic is missing, a topic has the wrong type, an image uses an
            unsupported encoding, or the bag is damaged.
    """
    roles, missing = _resolve_roles(reader, source, path, required, strict)
    topics = {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}

    images = {roles[r]: _ImageStream(roles[r]) for r in ("rgb", "depth") if r in roles}
    poses = {roles[r]: _PoseStream(roles[r]) for r in ("odometry", "ground_truth") if r in roles}
    gps = {roles["gps"]: _GpsStream(roles["gps"])} if "gps" in roles else {}
    cinfo = {roles["camera_info"]: _CameraInfoStream(roles["camera_info"])} if "camera_info" in roles else {}
    tf_topic = roles.get("tf_static")
    if all_topics:
        for name, (msgtype, _) in topics.items():
            if msgtype in POSE_TYPES:
                poses.setdefault(name, _PoseStream(name))
            elif msgtype in GPS_TYPES:
                gps.setdefault(name, _GpsStream(name))
    wanted = set(images) | set(poses) | set(gps) | set(cinfo) | ({tf_topic} if tf_topic else set())
    connections = [c for c in reader.connections if all_topics or c.topic in wanted]

    tf_static: dict[tuple[str, str], np.ndarray] = {}
    topic_times: dict[str, list[int]] = {}
    conn_keys: dict[str, dict[tuple[str, int], int]] = {t: {} for t in images}
    # Per image connection, the last receive time and how many messages had it (a connection's
    # messages come in receive-time order, so equal times are consecutive).
    last_rank: dict[tuple[str, int], tuple[int, int]] = {}

    for conn, bag_ns, raw in _iter_messages(reader, connections, path):
        topic = conn.topic
        times = topic_times.setdefault(topic, [0, bag_ns, bag_ns])
        times[0] += 1
        times[1] = min(times[1], bag_ns)
        times[2] = max(times[2], bag_ns)
        if topic not in wanted:
            continue
        msg = _deserialize(reader, raw, conn, bag_ns, path)
        header = getattr(msg, "header", None)
        stamp_ns = rosmsg.stamp_to_ns(header.stamp) if header is not None else 0
        stamp_ns = stamp_ns or bag_ns
        if topic in images:
            stream = images[topic]
            key = (conn.topic, conn.id)
            if key not in conn_keys[topic]:
                conn_keys[topic][key] = len(stream.connections)
                stream.connections.append(key)
            ci = conn_keys[topic][key]
            prev_ns, prev_rank = last_rank.get(key, (None, -1))
            rank = prev_rank + 1 if prev_ns == bag_ns else 0
            last_rank[key] = (bag_ns, rank)
            encoding = rosmsg.rgb_encoding(msg)
            if encoding not in stream.encodings:
                where = f"{path} topic {topic} at {stamp_ns / _NS:.6f} s"
                if topic == roles.get("rgb"):
                    rosmsg.check_rgb_encoding(msg, where=where)
                else:
                    rosmsg.depth_encoding(msg, where=where)
                stream.encodings.add(encoding)
            if stream.frame_id is None:
                stream.frame_id = _strip_frame(header.frame_id)
            stream.stamps_ns.append(stamp_ns)
            stream.bag_ns.append(bag_ns)
            stream.conn_index.append(ci)
            stream.rank.append(rank)
        elif topic in poses:
            stream = poses[topic]
            stream.frame_id = stream.frame_id or _strip_frame(header.frame_id)
            stream.stamps_ns.append(stamp_ns)
            stream.poses.append(rosmsg.pose_msg_to_se2(msg))
        elif topic in gps:
            fix = rosmsg.navsatfix_to_arrays(msg)
            if not fix.has_fix:
                gps[topic].n_no_fix += 1
                continue
            gps[topic].stamps_ns.append(stamp_ns)
            gps[topic].latlon.append((fix.lat_deg, fix.lon_deg))
            gps[topic].cov_en_m2.append(fix.cov_en_m2)
        elif topic in cinfo:
            stream = cinfo[topic]
            K = rosmsg.camera_info_K(msg, where=f"{path} topic {topic} at {stamp_ns / _NS:.6f} s")
            stream.stamps_ns.append(stamp_ns)
            stream.K.append(K)
            stream.sizes.append((int(msg.width), int(msg.height)))
            if stream.distortion is None:
                stream.distortion = rosmsg.camera_info_distortion(msg)
        elif topic == tf_topic:
            for tf in msg.transforms:
                parent, child = _strip_frame(tf.header.frame_id), _strip_frame(tf.child_frame_id)
                tf_static[(parent, child)] = rosmsg.matrix_from_transform(tf.transform)

    out_of_order: dict[str, int] = {}
    duplicates: dict[str, int] = {}
    for s in images.values():
        _finish_stream(
            s,
            {"bag_ns": (np.int64, ()), "conn_index": (np.int64, ()), "rank": (np.int64, ())},
            out_of_order,
            duplicates,
        )
    for s in poses.values():
        _finish_stream(s, {"poses": (np.float64, (3,))}, out_of_order, duplicates)
    for s in gps.values():
        _finish_stream(s, {"latlon": (np.float64, (2,)), "cov_en_m2": (np.float64, (2, 2))}, out_of_order, duplicates)
    for s in cinfo.values():
        _finish_stream(s, {"K": (np.float64, (3, 3)), "sizes": (np.int64, (2,))}, out_of_order, duplicates)

    for topic, n in out_of_order.items():
        warnings.warn(
            f"{path}: {n} message(s) on topic {topic} have header stamps earlier than the previous one; "
            "the topic was sorted by stamp",
            BagWarning,
            stacklevel=3,
        )
    times_all = [t for _, first, last in topic_times.values() for t in (first, last)]
    return BagIndex(
        path=path,
        format=bag_format(path),
        topics=topics,
        roles=roles,
        missing_roles=missing,
        images=images,
        poses=poses,
        gps=gps,
        camera_info=cinfo,
        tf_static=tf_static,
        topic_times={t: (v[0], v[1], v[2]) for t, v in topic_times.items()},
        out_of_order=out_of_order,
        duplicates=duplicates,
        start_ns=min(times_all) if times_all else 0,
        end_ns=max(times_all) if times_all else 0,
    )


def project_gps(stream: _GpsStream, epsg: int | None) -> None:
    """Fill `stream.xy_utm` and `stream.epsg` (zone: `epsg`, else that of the first fix)."""
    if len(stream.stamps_ns) == 0:
        stream.xy_utm = np.zeros((0, 2))
        stream.epsg = epsg
        return
    e, n, stream.epsg = latlon_to_utm(stream.latlon[:, 0], stream.latlon[:, 1], epsg)
    stream.xy_utm = np.stack([e, n], axis=-1)


# ------------------------------------------------------------------------------------ the frames


@dataclass(frozen=True)
class FrameTable:
    """The frames of a bag after pairing and interpolation (M frames).

    Attributes:
        rgb_index: (M,) index of each frame's image in the RGB stream.
        depth_index: (M,) index in the depth stream, -1 without depth.
        stamps_ns: (M,) int64 frame stamps (the RGB stamps).
        odom: (M, 3) odometry poses.
        gt: (M, 3) ground-truth UTM poses, NaN where not covered.
        gps_xy: (M, 2) GPS positions in UTM, NaN where not covered; gps_cov: (M, 2, 2).
        counts: how many images, and why frames were dropped.
    """

    rgb_index: np.ndarray
    depth_index: np.ndarray
    stamps_ns: np.ndarray
    odom: np.ndarray
    gt: np.ndarray
    gps_xy: np.ndarray
    gps_cov: np.ndarray
    counts: dict[str, int]


def pair_frames(index: BagIndex, source: SourceConfig, *, use_depth: bool) -> FrameTable:
    """Pair RGB with depth, interpolate odometry, ground truth and GPS to the RGB stamps.

    Args:
        index: the bag index; must hold an RGB stream. GPS streams must be projected (`project_gps`).
        source: tolerances.
        use_depth: pair depth and drop frames without it (the depth stream must exist).
    """
    rgb = index.images[index.roles["rgb"]]
    stamps = rgb.stamps_ns
    n_rgb = int(stamps.size)
    keep = np.ones(n_rgb, dtype=bool)
    counts = {"rgb_images": n_rgb}
    depth_index = np.full(n_rgb, -1, dtype=np.int64)
    if use_depth:
        depth = index.images[index.roles["depth"]]
        depth_index, matched = match_nearest(stamps, depth.stamps_ns, round(source.depth_pair_tolerance_s * _NS))
        counts["depth_images"] = int(depth.stamps_ns.size)
        counts["dropped_no_depth"] = int(np.count_nonzero(~matched))
        keep &= matched
    gap_ns = round(source.interp_tolerance_s * _NS)
    odom_topic = index.roles.get("odometry")
    if odom_topic is None:
        odom = np.full((n_rgb, 3), np.nan)
        covered = np.zeros(n_rgb, dtype=bool)
    else:
        s = index.poses[odom_topic]
        odom, covered = interpolate_se2(stamps, s.stamps_ns, s.poses, gap_ns)
    counts["dropped_no_odometry"] = int(np.count_nonzero(keep & ~covered))
    keep &= covered

    gt = np.full((n_rgb, 3), np.nan)
    if "ground_truth" in index.roles:
        s = index.poses[index.roles["ground_truth"]]
        gt, _ = interpolate_se2(stamps, s.stamps_ns, s.poses, gap_ns)
        if source.ground_truth_axes == "tartandrive":
            gt = tartandrive_to_utm(gt)
    gps_xy = np.full((n_rgb, 2), np.nan)
    gps_cov = np.full((n_rgb, 2, 2), np.nan)
    if "gps" in index.roles:
        s = index.gps[index.roles["gps"]]
        gps_gap_ns = round(source.gps_interp_tolerance_s * _NS)
        gps_xy, _ = interpolate_linear(stamps, s.stamps_ns, s.xy_utm, gps_gap_ns)
        gps_cov, _ = interpolate_linear(stamps, s.stamps_ns, s.cov_en_m2, gps_gap_ns)
    counts["frames"] = int(np.count_nonzero(keep))
    counts["frames_without_ground_truth"] = int(np.count_nonzero(keep & np.isnan(gt[:, 0])))
    counts["frames_without_gps"] = int(np.count_nonzero(keep & np.isnan(gps_xy[:, 0])))
    idx = np.flatnonzero(keep)
    return FrameTable(
        rgb_index=idx,
        depth_index=depth_index[idx],
        stamps_ns=stamps[idx],
        odom=odom[idx],
        gt=gt[idx],
        gps_xy=gps_xy[idx],
        gps_cov=gps_cov[idx],
        counts=counts,
    )


def _chain_transform(edges: Mapping[tuple[str, str], np.ndarray], from_frame: str, to_frame: str) -> np.ndarray | None:
    """`T_from_to` through a tree of static transforms (edges may be walked either way), or None."""
    adjacency: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (parent, child), T in edges.items():
        adjacency.setdefault(parent, []).append((child, T))
        adjacency.setdefault(child, []).append((parent, np.linalg.inv(T)))
    found = {from_frame: np.eye(4)}
    queue = deque([from_frame])
    while queue:
        frame = queue.popleft()
        if frame == to_frame:
            return found[frame]
        for neighbour, T in adjacency.get(frame, []):
            if neighbour not in found:
                found[neighbour] = found[frame] @ T
                queue.append(neighbour)
    return None


def _as_rigid(T: Any, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise BagError(f"{what} must be a 4×4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not (
        np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
        and np.allclose(T[3], (0, 0, 0, 1))
    ):
        raise BagError(f"{what} is not a rigid transform: {T.tolist()}")
    return T


class BagLog:
    """Random access to the frames of a ROS bag (a `bevpf_core.data.Log`).

    Create with `BagLog.open`. Holds the bag open (file handles) until `close()`; usable as a context
    manager. Reading frames is thread-safe (reads are serialised), and a copy in another process
    (fork, pickle — e.g. a DataLoader worker) reopens the bag by itself.

    Attributes:
        timestamps_s: (N,) float64 frame stamps in seconds (increasing).
        odom_poses: (N, 3) float64 odometry poses `(x, y, θ)` of the frames.
        gt_poses_utm: (N, 3) float64 ground-truth UTM poses, NaN rows where unknown; None without a
            ground-truth topic.
        K: (N, 3, 3) float64 intrinsics per frame.
        T_robot_camera: (4, 4) float64 camera extrinsic (optical frame → robot frame).
        metadata: path, format, topics, counts, … plus the sidecar's metadata (see `open`).
    """

    def __init__(
        self,
        path: Path,
        index: BagIndex,
        table: FrameTable,
        source: SourceConfig,
        K: np.ndarray,
        T_robot_camera: np.ndarray,
        metadata: dict[str, Any],
    ) -> None:
        self._path = path
        self._rgb = index.images[index.roles["rgb"]]
        self._depth = index.images[index.roles["depth"]] if "depth" in index.roles and metadata["has_depth"] else None
        self._table = table
        self._source = source
        self._gps_epsg = index.gps[index.roles["gps"]].epsg if "gps" in index.roles else None
        self.timestamps_s = table.stamps_ns.astype(np.float64) / _NS
        self.odom_poses = table.odom
        self.gt_poses_utm = table.gt if "ground_truth" in index.roles else None
        self.K = K
        self.T_robot_camera = T_robot_camera
        self.metadata = metadata
        self._lock = threading.Lock()
        self._reader: AnyReader | None = None
        self._pid = os.getpid()

    # ------------------------------------------------------------------------------ construction

    @classmethod
    def open(
        cls,
        path: Path | str,
        source: SourceConfig | None = None,
        *,
        require_depth: bool = True,
        K: np.ndarray | None = None,
    ) -> BagLog:
        """Index a bag and return its frames.

        Args:
            path: a ROS 1 `.bag`, a ROS 2 bag directory (sqlite3 or mcap) or a bare `.mcap` file.
            source: topic names, frames and tolerances; the schema defaults when None.
            require_depth: without a depth topic (unset in the config, or absent from the bag), raise
                unless this is False; then every frame's `depth_m` is all zeros (invalid) and
                `metadata["has_depth"]` is False — for inspecting RGB-only logs.
            K: (3, 3) intrinsics to use instead of the camera_info topic (required when the bag has
                none).

        Returns:
            The log. `metadata` holds `path`, `format`, `topics` (role → topic), `topic_types`,
            `counts` (images, frames, frames dropped without depth / odometry, frames without ground
            truth / GPS, GPS messages without a fix), `out_of_order` and `duplicate_stamps` (topic →
            count), `missing_topics` (optional role → configured topic absent from the bag),
            `has_depth`, `has_ground_truth`, `utm_epsg`, `robot_frame`, `camera_frame`,
            `T_robot_camera_from` ("config" or "tf_static"), `ground_truth_frame_id`, `distortion`,
            `start_time_s`, `duration_s`, and every key of the sidecar `<bag>.yaml` written by
            `write_bag` (map path, split, …; the reader's own keys win on a clash).

        Raises:
            FileNotFoundError: no such bag.
            BagError: damaged bag, missing required topic (listing the bag's topics), wrong message
                type, unsupported image encoding, implausible depth unit, no intrinsics, no camera
                extrinsic, mismatched image sizes, or no frame left after pairing (with the counts).
        """
        path = Path(path)
        source = source or SourceConfig()
        if K is None and source.K is not None:
            K = np.asarray(source.K, dtype=np.float64)
            if K.shape != (3, 3):
                raise BagError(f"{path}: source config K must be 3×3, got shape {K.shape}")
        if source.kind != "rosbag":
            raise BagError(f"{path}: source config kind is {source.kind!r}; BagLog reads kind 'rosbag'")
        sidecar = read_sidecar(path) or {}
        reader = open_bag_reader(path)
        try:
            required = {"rgb", "odometry"}
            if K is None:
                required.add("camera_info")
            if require_depth:
                required.add("depth")
            index = index_bag(reader, path, source, required=required)
        except BaseException:
            reader.close()
            raise
        try:
            return cls._build(path, source, reader, index, sidecar, K)
        except BaseException:
            reader.close()
            raise

    @classmethod
    def _build(
        cls,
        path: Path,
        source: SourceConfig,
        reader: AnyReader,
        index: BagIndex,
        sidecar: dict[str, Any],
        K: np.ndarray | None,
    ) -> BagLog:
        for role in ("ground_truth", "gps"):  # a missing tf_static is the extrinsic's business
            if role in index.missing_roles:
                warnings.warn(
                    f"{path}: topic {index.missing_roles[role]!r} (role {role!r}) is not in the bag; "
                    "frames will have no " + role.replace("_", " "),
                    BagWarning,
                    stacklevel=3,
                )
        has_depth = "depth" in index.roles
        epsg = sidecar.get("utm_epsg")
        for stream in index.gps.values():
            project_gps(stream, epsg)
        if epsg is None and "gps" in index.roles:
            epsg = index.gps[index.roles["gps"]].epsg

        table = pair_frames(index, source, use_depth=has_depth)
        gps_stream = index.gps.get(index.roles.get("gps", ""))
        table.counts["gps_without_fix"] = gps_stream.n_no_fix if gps_stream else 0
        if table.counts["frames"] == 0:
            raise BagError(f"{path}: no frame left after pairing: {table.counts}")

        # Intrinsics per frame.
        if K is not None:
            K = np.asarray(K, dtype=np.float64)
            if K.shape != (3, 3):
                raise BagError(f"K must be 3×3, got shape {K.shape}")
            K_frames = np.broadcast_to(K, (len(table.stamps_ns), 3, 3)).copy()
            info_sizes = None
            distortion = None
        else:
            ci = index.camera_info[index.roles["camera_info"]]
            if ci.stamps_ns.size == 0:
                raise BagError(f"{path}: topic {ci.topic} (camera_info) has no messages; give K explicitly")
            nearest, _ = match_nearest(table.stamps_ns, ci.stamps_ns, np.iinfo(np.int64).max // 4)
            K_frames = ci.K[nearest]
            info_sizes = ci.sizes[nearest]
            distortion = ci.distortion

        camera_frame = _strip_frame(source.camera_frame or index.images[index.roles["rgb"]].frame_id or "")
        T_robot_camera, T_from = cls._extrinsic(path, index, source, camera_frame)

        rgb_topic = index.roles["rgb"]
        metadata: dict[str, Any] = dict(sidecar)
        metadata.update(
            path=str(path),
            format=index.format,
            topics=dict(index.roles),
            topic_types={t: index.topics[t][0] for t in index.roles.values()},
            counts=table.counts,
            out_of_order=dict(index.out_of_order),
            duplicate_stamps=dict(index.duplicates),
            missing_topics=dict(index.missing_roles),
            has_depth=has_depth,
            has_ground_truth="ground_truth" in index.roles,
            utm_epsg=epsg,
            robot_frame=source.robot_frame,
            camera_frame=camera_frame,
            T_robot_camera_from=T_from,
            ground_truth_frame_id=index.poses[index.roles["ground_truth"]].frame_id
            if "ground_truth" in index.roles
            else None,
            distortion=None if distortion is None else distortion.tolist(),
            start_time_s=index.start_ns / _NS,
            duration_s=(index.end_ns - index.start_ns) / _NS,
        )
        if distortion is not None and np.any(np.abs(distortion) > 1e-9):
            warnings.warn(
                f"{path}: topic {index.roles['camera_info']} has non-zero distortion {distortion.tolist()}; "
                "images are used as if rectified",
                BagWarning,
                stacklevel=3,
            )
        log = cls(path, index, table, source, K_frames, T_robot_camera, metadata)
        log._reader = reader
        log._validate(info_sizes, rgb_topic)
        return log

    @staticmethod
    def _extrinsic(path: Path, index: BagIndex, source: SourceConfig, camera_frame: str) -> tuple[np.ndarray, str]:
        if source.T_robot_camera is not None:
            return _as_rigid(source.T_robot_camera, "source config T_robot_camera"), "config"
        tf_topic = source.topics.tf_static
        if not index.tf_static:
            where = (
                f"topic {tf_topic!r} is not in the bag"
                if "tf_static" not in index.roles
                else f"topic {tf_topic!r} is empty"
            )
            raise BagError(f"{path}: no camera extrinsic: {where} and the source config sets no T_robot_camera")
        T = _chain_transform(index.tf_static, source.robot_frame, camera_frame)
        if T is None:
            frames = sorted({f for edge in index.tf_static for f in edge})
            raise BagError(
                f"{path}: no chain of static transforms from robot_frame {source.robot_frame!r} to the camera "
                f"frame {camera_frame!r} on topic {tf_topic}; frames there: {', '.join(frames)}. "
                "Set robot_frame / camera_frame or T_robot_camera in the source config"
            )
        if "optical" not in camera_frame:
            warnings.warn(
                f"{path}: camera frame {camera_frame!r} is taken to be an optical frame (z forward, x right, "
                "y down); if it is a body frame (x forward), set camera_frame to the optical frame",
                BagWarning,
                stacklevel=4,
            )
        return T, "tf_static"

    def _validate(self, info_sizes: np.ndarray | None, rgb_topic: str) -> None:
        """Decode the first, middle and last frames: image sizes agree and depth units are plausible."""
        n = len(self)
        for i in sorted({0, n // 2, n - 1}):
            rgb, depth = self._decode(i, check_units=True)
            h, w = rgb.shape[:2]
            if info_sizes is not None:
                info_w, info_h = (int(v) for v in info_sizes[i])
                if (info_w, info_h) != (0, 0) and (info_w, info_h) != (w, h):
                    raise BagError(
                        f"{self._path}: camera_info {self.metadata['topics'].get('camera_info')} is for "
                        f"{info_w}×{info_h} "
                        f"images but {rgb_topic} has {w}×{h}"
                    )
            if depth is not None and depth.shape != (h, w):
                raise BagError(
                    f"{self._path}: depth images on {self.metadata['topics']['depth']} are "
                    f"{depth.shape[1]}×{depth.shape[0]} "
                    f"but RGB images on {rgb_topic} are {w}×{h}; depth must be registered to the colour camera"
                )

    # ---------------------------------------------------------------------------------- access

    def __len__(self) -> int:
        return int(self._table.stamps_ns.size)

    def __getitem__(self, index: int) -> Frame:
        i = self._check_index(index)
        rgb, depth = self._decode(i, check_units=False)
        if depth is None:
            depth = np.zeros(rgb.shape[:2], dtype=np.float32)
        elif depth.shape != rgb.shape[:2]:
            raise BagError(f"{self._path}: frame {i}: depth {depth.shape} and RGB {rgb.shape[:2]} sizes differ")
        t = self._table
        gt = None if np.isnan(t.gt[i, 0]) else t.gt[i].copy()
        gps = None
        if not np.isnan(t.gps_xy[i, 0]):
            gps = GpsFix(xy_utm=t.gps_xy[i].copy(), cov_xy_m2=t.gps_cov[i].copy(), epsg=int(self._gps_epsg))
        return Frame(
            timestamp_s=float(self.timestamps_s[i]),
            rgb=rgb,
            depth_m=depth,
            K=self.K[i].copy(),
            T_robot_camera=self.T_robot_camera.copy(),
            odom_pose=t.odom[i].copy(),
            gt_pose_utm=gt,
            gps=gps,
            index=i,
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def _check_index(self, index: int) -> int:
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame index {index} out of range for a log of {n} frames")
        return i

    def _decode(self, i: int, *, check_units: bool) -> tuple[np.ndarray, np.ndarray | None]:
        t = self._table
        stamp = self.timestamps_s[i]
        rgb_msg = self._fetch(self._rgb, int(t.rgb_index[i]))
        rgb = rosmsg.decode_rgb(rgb_msg, where=f"{self._path} topic {self._rgb.topic} at {stamp:.6f} s")
        depth = None
        if self._depth is not None:
            k = int(t.depth_index[i])
            depth_msg = self._fetch(self._depth, k)
            depth = rosmsg.decode_depth(
                depth_msg,
                scale_m_per_unit=self._source.depth_scale_m_per_unit,
                max_depth_m=self._source.max_depth_m,
                check_units=check_units,
                where=f"{self._path} topic {self._depth.topic} at {self._depth.stamps_ns[k] / _NS:.6f} s",
            )
        return rgb, depth

    def _open_reader(self) -> AnyReader:
        if self._reader is None or self._pid != os.getpid():
            self._reader = open_bag_reader(self._path)  # a forked child gets its own handles
            self._pid = os.getpid()
        return self._reader

    def _fetch(self, stream: _ImageStream, k: int) -> Any:
        topic, conn_id = stream.connections[int(stream.conn_index[k])]
        bag_ns, rank = int(stream.bag_ns[k]), int(stream.rank[k])
        with self._lock:
            reader = self._open_reader()
            # Connections belong to the reader that listed them: look this one up in the current reader.
            conn = next((c for c in reader.connections if c.topic == topic and c.id == conn_id), None)
            if conn is None:
                raise BagError(f"{self._path}: connection {conn_id} of topic {topic} is gone (was the bag replaced?)")
            messages = reader.messages(connections=[conn], start=bag_ns, stop=bag_ns + 1)
            try:
                for j, (c, _, raw) in enumerate(messages):
                    if j == rank:
                        return _deserialize(reader, raw, c, bag_ns, self._path)
            except (*_READER_ERRORS, ValueError, KeyError, IndexError, AssertionError) as exc:
                raise _corrupt(self._path, exc) from exc
            finally:
                messages.close()
        raise BagError(
            f"{self._path}: message {rank} on topic {stream.topic} at bag time {bag_ns / _NS:.9f} s vanished"
        )

    # --------------------------------------------------------------------------------- lifetime

    def close(self) -> None:
        """Close the bag's file handles (a later `log[i]` reopens them)."""
        with self._lock:
            if self._reader is not None and self._pid == os.getpid():
                self._reader.close()
            self._reader = None

    def __enter__(self) -> BagLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_reader"] = None
        state["_lock"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
        self._pid = os.getpid()

    def __repr__(self) -> str:
        return f"BagLog({str(self._path)!r}, {len(self)} frames)"

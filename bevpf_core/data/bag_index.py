"""Scanning a ROS bag and pairing its frames: one pass over the configured topics, then RGB ↔ everything.

`index_bag` reads a bag once (through `bag_files`): it resolves each role of the source config to
its topic (checking presence and message types), keeps every odometry, ground-truth, GPS,
camera-info and `/tf_static` message (they are small) and, for images, only where to find each one
again (its connection, receive time and rank), in a `BagIndex`. `project_gps` puts a GPS stream in
UTM; `pair_frames` turns the index into a `FrameTable`: the RGB images that pair, with their depth
image, odometry, ground truth and GPS. `rosbag_reader.BagLog` is built on both; `bevpf log info`
(`loginfo`) and the live replay (`live.client`) use the index alone.

Convention:
    A message's time is its header stamp (falling back to the bag receive time when the stamp is
    zero). Frames are the RGB images, at their stamps; a depth image is paired when its stamp is
    within `depth_pair_tolerance_s`; odometry and ground truth are interpolated along the SE(2)
    geodesic between the two samples around the stamp when their gap is at most
    `interp_tolerance_s`, and so is the GPS position (linearly). Frames without depth (unless depth is
    not used) or without odometry are dropped and counted in `FrameTable.counts`. Samples whose stamps
    go backwards are sorted, with a `BagWarning`, and counted in `BagIndex.out_of_order`; repeated
    stamps keep the first sample. Ground truth is read as UTM `(easting, northing, θ)` whatever its
    `frame_id`; NavSatFix positions are projected to UTM (zone: the one given, else the first fix's)
    and their ENU covariance is used as the UTM one (the grid convergence, < 3° inside a zone, is
    neglected). Frame ids lose their leading slashes (`strip_frame`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from bevpf_core.config.schema import SourceConfig
from bevpf_core.data import messages as rosmsg
from bevpf_core.data.bag_files import BagError, BagWarning, bag_format, deserialize_message, iter_messages
from bevpf_core.data.interpolation import interpolate_linear, interpolate_se2, match_nearest, sort_stamps
from bevpf_core.data.tartandrive import tartandrive_to_utm
from bevpf_core.geo.utm import latlon_to_utm

__all__ = [
    "GPS_TYPES",
    "IMAGE_TYPES",
    "POSE_TYPES",
    "ROLE_TYPES",
    "BagIndex",
    "CameraInfoStream",
    "FrameTable",
    "GpsStream",
    "ImageStream",
    "PoseStream",
    "index_bag",
    "pair_frames",
    "project_gps",
    "strip_frame",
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
_NS = 1_000_000_000


def _topic_listing(topics: Mapping[str, Any]) -> str:
    if not topics:
        return "(the bag has no topics)"
    return "\n".join(f"  {name}  [{info.msgtype}, {info.msgcount} msgs]" for name, info in sorted(topics.items()))


def strip_frame(frame_id: str) -> str:
    """A tf frame id without its leading slashes (ROS 1's "/base_link" is ROS 2's "base_link")."""
    return frame_id.lstrip("/")


# -------------------------------------------------------------------------------------- the index


@dataclass
class ImageStream:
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
class PoseStream:
    """The poses `(x, y, θ)` of one odometry or ground-truth topic, sorted by stamp after indexing."""

    topic: str
    stamps_ns: Any = field(default_factory=list)
    poses: Any = field(default_factory=list)  # (N, 3) x, y, yaw
    frame_id: str | None = None


@dataclass
class GpsStream:
    """The fixes of one NavSatFix topic (messages without a fix only counted), sorted by stamp after indexing."""

    topic: str
    stamps_ns: Any = field(default_factory=list)
    latlon: Any = field(default_factory=list)  # (N, 2) degrees
    cov_en_m2: Any = field(default_factory=list)  # (N, 2, 2)
    n_no_fix: int = 0
    xy_utm: Any = None  # (N, 2), filled by project_gps
    epsg: int | None = None


@dataclass
class CameraInfoStream:
    """The intrinsics and image sizes of one camera-info topic (and its first distortion), sorted by stamp."""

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
    images: dict[str, ImageStream]
    poses: dict[str, PoseStream]
    gps: dict[str, GpsStream]
    camera_info: dict[str, CameraInfoStream]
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

    images = {roles[r]: ImageStream(roles[r]) for r in ("rgb", "depth") if r in roles}
    poses = {roles[r]: PoseStream(roles[r]) for r in ("odometry", "ground_truth") if r in roles}
    gps = {roles["gps"]: GpsStream(roles["gps"])} if "gps" in roles else {}
    cinfo = {roles["camera_info"]: CameraInfoStream(roles["camera_info"])} if "camera_info" in roles else {}
    tf_topic = roles.get("tf_static")
    if all_topics:
        for name, (msgtype, _) in topics.items():
            if msgtype in POSE_TYPES:
                poses.setdefault(name, PoseStream(name))
            elif msgtype in GPS_TYPES:
                gps.setdefault(name, GpsStream(name))
    wanted = set(images) | set(poses) | set(gps) | set(cinfo) | ({tf_topic} if tf_topic else set())
    connections = [c for c in reader.connections if all_topics or c.topic in wanted]

    tf_static: dict[tuple[str, str], np.ndarray] = {}
    topic_times: dict[str, list[int]] = {}
    conn_keys: dict[str, dict[tuple[str, int], int]] = {t: {} for t in images}
    # Per image connection, the last receive time and how many messages had it (a connection's
    # messages come in receive-time order, so equal times are consecutive).
    last_rank: dict[tuple[str, int], tuple[int, int]] = {}

    for conn, bag_ns, raw in iter_messages(reader, connections, path):
        topic = conn.topic
        times = topic_times.setdefault(topic, [0, bag_ns, bag_ns])
        times[0] += 1
        times[1] = min(times[1], bag_ns)
        times[2] = max(times[2], bag_ns)
        if topic not in wanted:
            continue
        msg = deserialize_message(reader, raw, conn, bag_ns, path)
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
                stream.frame_id = strip_frame(header.frame_id)
            stream.stamps_ns.append(stamp_ns)
            stream.bag_ns.append(bag_ns)
            stream.conn_index.append(ci)
            stream.rank.append(rank)
        elif topic in poses:
            stream = poses[topic]
            stream.frame_id = stream.frame_id or strip_frame(header.frame_id)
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
                parent, child = strip_frame(tf.header.frame_id), strip_frame(tf.child_frame_id)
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


def project_gps(stream: GpsStream, epsg: int | None) -> None:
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

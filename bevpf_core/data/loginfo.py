"""Open any recording by its source kind, and summarise one: streams, rates, duration, path lengths, frames.

`log_info` is what `bevpf log info` prints. For a ROS bag it reads every topic once (counting all of
them, decoding every pose and NavSatFix topic for its path length, and pairing the configured camera
topics as `BagLog` would), so it also works on bags without any camera, such as a robot's odometry
and GPS log.

Convention:
    Path lengths are the sum of the planar distances between consecutive samples in stamp order
    (metres); GPS fixes are projected to UTM first (the sidecar's zone, else the first fix's). Rates
    are `(count − 1) / (last − first)` over the bag receive times (Hz).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bevpf_core.config.schema import SourceConfig
from bevpf_core.data.bag_files import open_bag_reader, read_sidecar
from bevpf_core.data.bag_index import index_bag, pair_frames, project_gps
from bevpf_core.data.frame import Log
from bevpf_core.data.rosbag_reader import BagLog
from bevpf_core.data.tartandrive import TartanDriveKittiLog, TartanDriveSceneLog
from bevpf_core.geo.utm import utm_zone_name

__all__ = ["LogInfo", "PathSummary", "StreamSummary", "format_log_info", "log_info", "open_log", "path_length_m"]

_NS = 1_000_000_000


def open_log(path: Path | str, source: SourceConfig | None = None, **kwargs: Any) -> Log:
    """Open a recording as a `Log`, by `source.kind`.

    Args:
        path: the bag (kind "rosbag"), scene folder ("tartandrive_scene") or trajectory folder
            ("tartandrive_kitti").
        source: the source config; the schema defaults (a ROS bag) when None.
        **kwargs: passed to the reader's `open` (e.g. `require_depth=False`, `K=...`).
    """
    source = source or SourceConfig()
    openers = {
        "rosbag": BagLog.open,
        "tartandrive_scene": TartanDriveSceneLog.open,
        "tartandrive_kitti": TartanDriveKittiLog.open,
    }
    return openers[source.kind](path, source, **kwargs)


def path_length_m(xy: np.ndarray) -> float:
    """Sum of the distances between consecutive rows of (N, 2) positions, in metres (NaN rows skipped)."""
    xy = np.asarray(xy, dtype=np.float64)
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) < 2:
        return 0.0
    return float(np.hypot(*np.diff(xy, axis=0).T).sum())


@dataclass(frozen=True)
class StreamSummary:
    """One topic (or, for folder datasets, one stream of files).

    Attributes:
        name: topic or stream name.
        msgtype: message type (or a description of the files).
        count: messages.
        rate_hz: mean rate over the receive times, None with fewer than two messages.
        role: the source-config role this stream plays ("rgb", "odometry", …), or None.
    """

    name: str
    msgtype: str
    count: int
    rate_hz: float | None
    role: str | None = None


@dataclass(frozen=True)
class PathSummary:
    """The length of one trajectory stream.

    Attributes:
        name: topic or stream.
        role: its role, or None.
        kind: "pose" (odometry, ground truth, any pose topic) or "gps" (NavSatFix projected to UTM).
        samples: poses or fixes used.
        length_m: path length in metres.
        utm_epsg: the UTM zone GPS fixes were projected to (GPS only).
    """

    name: str
    role: str | None
    kind: str
    samples: int
    length_m: float
    utm_epsg: int | None = None


@dataclass(frozen=True)
class LogInfo:
    """A summary of one recording (see `log_info`).

    Attributes:
        path: the recording.
        kind: "ros1", "ros2-mcap", "ros2-sqlite3", "tartandrive_scene" or "tartandrive_kitti".
        start_time_s, duration_s: first stamp and span, seconds.
        streams: every topic / stream.
        paths: every trajectory's length.
        frames: frames that pair (RGB with depth when configured, with odometry); 0 without a camera.
        frame_counts: the pairing counts (images, dropped without depth / odometry, …).
        notes: what was missing or repaired, in words.
    """

    path: str
    kind: str
    start_time_s: float
    duration_s: float
    streams: list[StreamSummary]
    paths: list[PathSummary]
    frames: int
    frame_counts: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data."""
        return dataclasses.asdict(self)


def _rate(count: int, first_s: float, last_s: float) -> float | None:
    return (count - 1) / (last_s - first_s) if count > 1 and last_s > first_s else None


def _bag_info(path: Path, source: SourceConfig) -> LogInfo:
    sidecar = read_sidecar(path) or {}
    reader = open_bag_reader(path)
    try:
        index = index_bag(reader, path, source, required=set(), strict=False, all_topics=True)
    finally:
        reader.close()
    role_of = {topic: role for role, topic in index.roles.items()}
    streams = []
    for name, (msgtype, count) in sorted(index.topics.items()):
        n, first, last = index.topic_times.get(name, (0, 0, 0))
        streams.append(StreamSummary(name, msgtype, count, _rate(n, first / _NS, last / _NS), role_of.get(name)))
    paths = []
    for name, stream in sorted(index.poses.items()):
        paths.append(
            PathSummary(name, role_of.get(name), "pose", len(stream.stamps_ns), path_length_m(stream.poses[:, :2]))
        )
    epsg = sidecar.get("utm_epsg")
    for name, stream in sorted(index.gps.items()):
        project_gps(stream, epsg)
        paths.append(
            PathSummary(
                name, role_of.get(name), "gps", len(stream.stamps_ns), path_length_m(stream.xy_utm), stream.epsg
            )
        )

    notes = [f"topic {topic!r} for role {role!r} is not in the bag" for role, topic in index.missing_roles.items()]
    notes += [
        f"{n} message(s) on {topic} were out of order (sorted by stamp)" for topic, n in index.out_of_order.items()
    ]
    notes += [
        f"{stream.n_no_fix} NavSatFix message(s) on {name} had no fix"
        for name, stream in index.gps.items()
        if stream.n_no_fix
    ]
    frames, counts = 0, {}
    if "rgb" not in index.roles:
        if source.topics.rgb is None:
            notes.append("no camera: topics.rgb is not set")
    elif "odometry" not in index.roles:
        notes.append("no odometry topic: no frame can be paired")
    else:
        table = pair_frames(index, source, use_depth="depth" in index.roles)
        frames, counts = table.counts["frames"], table.counts
        if "depth" not in index.roles:
            notes.append("no depth topic: frames counted without depth (BagLog needs require_depth=False)")
    return LogInfo(
        path=str(path),
        kind=index.format,
        start_time_s=index.start_ns / _NS,
        duration_s=(index.end_ns - index.start_ns) / _NS,
        streams=streams,
        paths=paths,
        frames=frames,
        frame_counts=counts,
        notes=notes,
    )


def _dataset_info(path: Path, source: SourceConfig) -> LogInfo:
    opener = TartanDriveSceneLog if source.kind == "tartandrive_scene" else TartanDriveKittiLog
    log = opener.open(path, source)
    streams = []
    for name, (description, stamps_s) in log.streams.items():
        stamps_s = np.asarray(stamps_s, dtype=np.float64)
        first, last = (float(stamps_s.min()), float(stamps_s.max())) if stamps_s.size else (0.0, 0.0)
        streams.append(
            StreamSummary(name, description, int(stamps_s.size), _rate(stamps_s.size, first, last), log.roles.get(name))
        )
    paths = [PathSummary("odometry", "odometry", "pose", len(log), path_length_m(log.odom_poses[:, :2]))]
    if log.gt_poses_utm is not None:
        gt = log.gt_poses_utm
        paths.append(
            PathSummary(
                "ground_truth", "ground_truth", "pose", int(np.isfinite(gt[:, 0]).sum()), path_length_m(gt[:, :2])
            )
        )
    t = log.timestamps_s
    return LogInfo(
        path=str(path),
        kind=source.kind,
        start_time_s=float(t[0]),
        duration_s=float(t[-1] - t[0]),
        streams=streams,
        paths=paths,
        frames=len(log),
        frame_counts=dict(log.metadata.get("counts", {})),
        notes=list(log.metadata.get("notes", [])),
    )


def log_info(path: Path | str, source: SourceConfig | None = None) -> LogInfo:
    """Summarise a recording.

    Args:
        path: a ROS bag (any kind `BagLog` reads) or a TartanDrive scene / trajectory folder.
        source: says which topics play which role, and the kind; schema defaults when None.

    Raises:
        FileNotFoundError, BagError, TartanDriveError: as the readers do, except that missing roles
        are notes here, not errors.
    """
    path = Path(path)
    source = source or SourceConfig()
    if source.kind == "rosbag":
        return _bag_info(path, source)
    return _dataset_info(path, source)


def format_log_info(info: LogInfo) -> str:
    """A human-readable report of `log_info`'s result."""
    lines = [
        f"log:       {info.path}  ({info.kind})",
        f"duration:  {info.duration_s:.1f} s  (start {info.start_time_s:.3f} s)",
        "streams:",
    ]
    width = max((len(s.name) for s in info.streams), default=10)
    for s in info.streams:
        rate = f"{s.rate_hz:8.2f} Hz" if s.rate_hz is not None else "       – Hz"
        role = f"  [{s.role}]" if s.role else ""
        lines.append(f"  {s.name:<{width}}  {s.msgtype:<45} {s.count:>7} msgs {rate}{role}")
    lines.append("path lengths:")
    for p in info.paths:
        what = f"GPS → UTM {utm_zone_name(p.utm_epsg)}" if p.kind == "gps" and p.utm_epsg else (p.role or "pose")
        lines.append(f"  {p.name:<{width}}  {what:<22} {p.samples:>7} samples  {p.length_m:10.1f} m")
    if not info.paths:
        lines.append("  (no pose or GPS stream)")
    counts = info.frame_counts
    detail = ""
    if counts:
        parts = [f"{counts.get('rgb_images', info.frames)} RGB images"]
        for key, label in (("dropped_no_depth", "without depth"), ("dropped_no_odometry", "without odometry")):
            if key in counts:
                parts.append(f"{counts[key]} dropped {label}")
        detail = " (" + ", ".join(parts) + ")"
    lines.append(f"frames:    {info.frames} paired{detail}")
    for note in info.notes:
        lines.append(f"note:      {note}")
    return "\n".join(lines)

"""ROS bags as a random-access `Log`: ROS 1 `.bag`, ROS 2 directories (sqlite3 or mcap) and bare `.mcap`.

`BagLog.open(path, source)` makes one pass over the topics named in the source config
(`bag_index.index_bag`): it keeps every odometry, ground-truth, GPS, camera-info and `/tf_static`
message (they are small) and, for images, only where to find each one again (its connection,
receive time and rank). `log[i]` then seeks to frame i's RGB and depth messages and decodes those
two alone, so memory grows with the index, never with the images. The bag files themselves (format,
sidecar, reader, `BagError`) are `bag_files`.

Convention:
    Frames are paired and interpolated as `bag_index` describes (`pair_frames`); frames dropped there
    are counted in `metadata["counts"]`, sorted stamps in `metadata["out_of_order"]`. Ground truth is
    read as UTM whatever its `frame_id` (recorded in `metadata["ground_truth_frame_id"]`); GPS fixes
    are projected to the sidecar's `utm_epsg`, else to the first fix's zone. `T_robot_camera` maps
    the camera's *optical* frame (z forward, x right, y down, REP 103) into `robot_frame`: the source
    config's `T_robot_camera`, else the chain of `/tf_static` transforms between the two
    (`geometry.tf_tree.chain_transform`).
"""

from __future__ import annotations

import os
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from bevpf_core.config.schema import SourceConfig
from bevpf_core.data import messages as rosmsg
from bevpf_core.data.bag_files import (
    BagError,
    BagWarning,
    deserialize_message,
    iter_messages,
    open_bag_reader,
    read_sidecar,
)
from bevpf_core.data.bag_index import (
    BagIndex,
    FrameTable,
    ImageStream,
    index_bag,
    pair_frames,
    project_gps,
    strip_frame,
)
from bevpf_core.data.frame import Frame, GpsFix
from bevpf_core.data.interpolation import match_nearest
from bevpf_core.geometry.tf_tree import chain_transform

__all__ = ["BagLog"]

_NS = 1_000_000_000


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

        camera_frame = strip_frame(source.camera_frame or index.images[index.roles["rgb"]].frame_id or "")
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
        T = chain_transform(index.tf_static, source.robot_frame, camera_frame)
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

    def _fetch(self, stream: ImageStream, k: int) -> Any:
        topic, conn_id = stream.connections[int(stream.conn_index[k])]
        bag_ns, rank = int(stream.bag_ns[k]), int(stream.rank[k])
        with self._lock:
            reader = self._open_reader()
            # Connections belong to the reader that listed them: look this one up in the current reader.
            conn = next((c for c in reader.connections if c.topic == topic and c.id == conn_id), None)
            if conn is None:
                raise BagError(f"{self._path}: connection {conn_id} of topic {topic} is gone (was the bag replaced?)")
            messages = iter_messages(reader, [conn], self._path, start=bag_ns, stop=bag_ns + 1)
            try:
                for j, (c, _, raw) in enumerate(messages):
                    if j == rank:
                        return deserialize_message(reader, raw, c, bag_ns, self._path)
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

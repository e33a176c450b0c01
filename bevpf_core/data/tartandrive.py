"""TartanDrive 2.0 on disk: the BEV-Patch-PF authors' scene layout and the dataset's "KITTI" folders.

Both are read as a `Log`. The file formats follow the authors' released code (MIT,
github.com/ut-amrl/bev-patch-pf: `preprocessing/preprocess_tartandrive.py`,
`src/dataset/tartandrive.py`, `src/dataset/utils.py`) and the dataset's `rosbag_to_dataset`
converter (castacks); assumptions beyond what those show are stated per reader.

Convention:
    TartanDrive's absolute odometry (GPS/INS) has x = northing and y = −easting, so
    `E = −y, N = x, θ_UTM = yaw + π/2` (`tartandrive_to_utm`); zone UTM 17N (EPSG:32617, the
    authors' GeoTIFF `gascola_EPSG32617_*.tiff`). The rectified left camera is 1024 × 544 with
    fx = fy = 477.60495, cx = 499.5, cy = 252.0 (`TARTANDRIVE_K`; scaled per axis for resized
    images), mounted as `TARTANDRIVE_T_ROBOT_CAMERA` (the authors' `CAM2ENU`: optical frame →
    base_link, x forward, y left, z up, 1.8 m high, pitched ~13° down).
    `source.topics` names the streams *inside* the folder (files or sub-folders), not ROS topics;
    `scene_source()` / `kitti_source()` (and `configs/sources/tartandrive_*.yaml`) give the defaults.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from bevpf_core.config.schema import SourceConfig, TopicsConfig
from bevpf_core.data import messages as rosmsg
from bevpf_core.data.frame import Frame
from bevpf_core.data.interpolation import interpolate_se2, match_nearest
from bevpf_core.geometry.se2_np import wrap_angle, yaw_from_quaternion

__all__ = [
    "TARTANDRIVE_IMAGE_HW",
    "TARTANDRIVE_K",
    "TARTANDRIVE_T_ROBOT_CAMERA",
    "TARTANDRIVE_UTM_EPSG",
    "TartanDriveError",
    "TartanDriveKittiLog",
    "TartanDriveSceneLog",
    "kitti_source",
    "scene_source",
    "tartandrive_to_utm",
    "utm_to_tartandrive",
]

TARTANDRIVE_K = np.array([[477.60495, 0.0, 499.5], [0.0, 477.60495, 252.0], [0.0, 0.0, 1.0]])
TARTANDRIVE_IMAGE_HW = (544, 1024)
TARTANDRIVE_T_ROBOT_CAMERA = np.array(
    [
        [0.00328796, -0.22472805, 0.97441597, 0.0],
        [-0.99971659, -0.02371374, -0.00209573, 0.0],
        [0.02357802, -0.97413293, -0.22474233, 1.8],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
TARTANDRIVE_UTM_EPSG = 32617
_NS = 1_000_000_000


class TartanDriveError(ValueError):
    """A TartanDrive folder does not match the expected layout; the message names the file."""


def scene_source() -> SourceConfig:
    """The source config of the authors' scene layout (`configs/sources/tartandrive_scene.yaml`)."""
    topics = TopicsConfig(
        rgb="color",
        depth="depth",
        camera_info=None,
        odometry="pycuvslam.csv",
        ground_truth="odom.csv",
        gps=None,
        tf_static=None,
    )
    return SourceConfig(kind="tartandrive_scene", topics=topics, max_depth_m=65.5, interp_tolerance_s=0.8)


def kitti_source() -> SourceConfig:
    """The source config of the dataset's KITTI folders (`configs/sources/tartandrive_kitti.yaml`)."""
    topics = TopicsConfig(
        rgb="image_left_color",
        depth="depth_left",
        camera_info=None,
        odometry="super_odom",
        ground_truth="gps_odom",
        gps=None,
        tf_static=None,
    )
    return SourceConfig(
        kind="tartandrive_kitti", topics=topics, depth_pair_tolerance_s=0.05, interp_tolerance_s=0.8, max_depth_m=65.5
    )


def tartandrive_to_utm(poses_td: np.ndarray) -> np.ndarray:
    """TartanDrive absolute poses `(x = N, y = −E, yaw)` → UTM `(E, N, θ)` with `θ = yaw + π/2`.

    Args:
        poses_td: (..., 3) float64 poses in TartanDrive's frame.

    Returns:
        (..., 3) float64 UTM poses, θ wrapped to `[-π, π)`.
    """
    p = np.asarray(poses_td, dtype=np.float64)
    return np.stack([-p[..., 1], p[..., 0], wrap_angle(p[..., 2] + np.pi / 2)], axis=-1)


def utm_to_tartandrive(poses_utm: np.ndarray) -> np.ndarray:
    """The inverse of `tartandrive_to_utm`: UTM `(E, N, θ)` → `(x = N, y = −E, θ − π/2)`."""
    p = np.asarray(poses_utm, dtype=np.float64)
    return np.stack([p[..., 1], -p[..., 0], wrap_angle(p[..., 2] - np.pi / 2)], axis=-1)


# ------------------------------------------------------------------------------------ file helpers


def _to_ns(stamps_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(stamps_s, dtype=np.float64) * _NS).astype(np.int64)


def _read_timestamps(path: Path) -> np.ndarray:
    """One float (seconds) per line."""
    if not path.is_file():
        raise TartanDriveError(f"{path}: timestamps file not found")
    try:
        stamps = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise TartanDriveError(f"{path}: expected one timestamp (seconds) per line: {exc}") from None
    if stamps.ndim != 1:
        raise TartanDriveError(f"{path}: expected one timestamp per line, got {stamps.shape[1]} columns")
    if np.any(np.diff(stamps) <= 0):
        raise TartanDriveError(
            f"{path}: timestamps do not strictly increase (first at line {int(np.argmax(np.diff(stamps) <= 0)) + 2})"
        )
    return stamps


def _read_csv(path: Path) -> tuple[list[str] | None, np.ndarray]:
    """A comma-separated numeric table; returns (header names or None, (N, C) float64)."""
    if not path.is_file():
        raise TartanDriveError(f"{path}: file not found")
    first = path.read_text().split("\n", 1)[0]
    has_header = bool(re.search(r"[A-Za-z_]", first.replace("e+", "").replace("e-", "").replace("nan", "")))
    names = [n.strip().lstrip("#").strip() for n in first.split(",")] if has_header else None
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1 if has_header else 0, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise TartanDriveError(f"{path}: not a numeric CSV table: {exc}") from None
    if data.size == 0:
        raise TartanDriveError(f"{path}: no rows")
    if names is not None and len(names) != data.shape[1]:
        raise TartanDriveError(f"{path}: header has {len(names)} names but rows have {data.shape[1]} columns")
    return names, data


def _columns(names: list[str] | None, data: np.ndarray, wanted: tuple[str, ...]) -> np.ndarray | None:
    if names is None or not set(wanted) <= set(names):
        return None
    return data[:, [names.index(w) for w in wanted]]


def _se3_rows_to_matrices(rows: np.ndarray, where: Path) -> np.ndarray:
    """(N, 7) `x y z qx qy qz qw` → (N, 4, 4)."""
    q = rows[:, 3:7]
    norms = np.linalg.norm(q, axis=1)
    if np.any(~np.isfinite(norms) | (norms < 1e-9)):
        raise TartanDriveError(
            f"{where}: row {int(np.argmax(~np.isfinite(norms) | (norms < 1e-9)))} has an invalid quaternion"
        )
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q / norms[:, None]).as_matrix()
    T[:, :3, 3] = rows[:, :3]
    return T


def _se2_of_matrices(T: np.ndarray) -> np.ndarray:
    return np.stack([T[:, 0, 3], T[:, 1, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])], axis=-1)


def _sorted_files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    if not folder.is_dir():
        raise TartanDriveError(f"{folder}: folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in suffixes)
    if not files:
        raise TartanDriveError(f"{folder}: no {'/'.join(suffixes)} files")
    return files


def _find_geotiff(*folders: Path) -> Path | None:
    for folder in folders:
        tifs = sorted(p for p in folder.glob("*") if p.suffix.lower() in (".tif", ".tiff"))
        if len(tifs) == 1:
            return tifs[0]
    return None


def _epsg_from_name(path: Path | None) -> int:
    match = re.search(r"EPSG[_:]?(\d{4,5})", path.name, re.IGNORECASE) if path else None
    return int(match.group(1)) if match else TARTANDRIVE_UTM_EPSG


# ------------------------------------------------------------------------------------ the log base


class _FileLog:
    """Frames from image files with per-frame poses held in memory (a `Log`).

    Attributes:
        timestamps_s: (N,) float64 seconds.
        odom_poses: (N, 3) float64 odometry poses.
        gt_poses_utm: (N, 3) float64 UTM poses (NaN rows where unknown), or None.
        K: (3, 3) intrinsics; T_robot_camera: (4, 4).
        streams: stream name → (description, stamps in seconds) for `bevpf log info`.
        roles: stream name → role.
        metadata: path, kind, topics, counts, utm_epsg, map_path, has_depth, notes.
    """

    def __init__(
        self,
        *,
        rgb_paths: list[Path],
        depth_paths: list[Path] | None,
        timestamps_s: np.ndarray,
        odom_poses: np.ndarray,
        gt_poses_utm: np.ndarray | None,
        K: np.ndarray,
        T_robot_camera: np.ndarray,
        source: SourceConfig,
        streams: dict[str, tuple[str, np.ndarray]],
        roles: dict[str, str],
        metadata: dict[str, Any],
    ) -> None:
        self._rgb_paths = rgb_paths
        self._depth_paths = depth_paths
        self._source = source
        self.timestamps_s = np.asarray(timestamps_s, dtype=np.float64)
        self.odom_poses = odom_poses
        self.gt_poses_utm = gt_poses_utm
        self.K = K
        self.T_robot_camera = T_robot_camera
        self.streams = streams
        self.roles = roles
        self.metadata = metadata

    def __len__(self) -> int:
        return len(self._rgb_paths)

    def _read_rgb(self, i: int) -> np.ndarray:
        path = self._rgb_paths[i]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise TartanDriveError(f"{path}: not a readable image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _read_depth(self, i: int, *, check_units: bool = False) -> np.ndarray:
        path = self._depth_paths[i]  # type: ignore[index]
        if path.suffix.lower() == ".npy":
            depth = np.load(path).astype(np.float32)
            if depth.ndim == 3 and depth.shape[2] == 1:
                depth = depth[..., 0]
            if depth.ndim != 2:
                raise TartanDriveError(f"{path}: expected an (H, W) depth array, got shape {depth.shape}")
            if check_units:
                rosmsg.check_depth_units(depth, encoding="32FC1", where=str(path))
            bad = ~np.isfinite(depth) | (depth <= 0) | (depth > self._source.max_depth_m)
            return np.where(bad, np.float32(0), depth).astype(np.float32)
        scale = self._source.depth_scale_m_per_unit
        depth = rosmsg.read_depth_png(path, scale, max_depth_m=np.inf)
        if check_units:
            rosmsg.check_depth_units(depth, encoding="16UC1", where=str(path), scale_m_per_unit=scale)
        return np.where(depth > self._source.max_depth_m, np.float32(0), depth).astype(np.float32)

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        i = int(index) + (n if int(index) < 0 else 0)
        if not 0 <= i < n:
            raise IndexError(f"frame index {index} out of range for a log of {n} frames")
        rgb = self._read_rgb(i)
        depth = self._read_depth(i) if self._depth_paths is not None else np.zeros(rgb.shape[:2], np.float32)
        if depth.shape != rgb.shape[:2]:
            depth_path = self._depth_paths[i]  # type: ignore[index]
            raise TartanDriveError(
                f"{depth_path}: depth {depth.shape} does not match the RGB image "
                f"{self._rgb_paths[i].name} {rgb.shape[:2]}"
            )
        gt = None
        if self.gt_poses_utm is not None and np.isfinite(self.gt_poses_utm[i, 0]):
            gt = self.gt_poses_utm[i].copy()
        return Frame(
            timestamp_s=float(self.timestamps_s[i]),
            rgb=rgb,
            depth_m=depth,
            K=self.K.copy(),
            T_robot_camera=self.T_robot_camera.copy(),
            odom_pose=self.odom_poses[i].copy(),
            gt_pose_utm=gt,
            gps=None,
            index=i,
        )

    def _validate_first(self) -> None:
        """Decode frame 0: RGB and depth sizes agree, depth units are plausible."""
        rgb = self._read_rgb(0)
        if self._depth_paths is not None:
            depth = self._read_depth(0, check_units=True)
            if depth.shape != rgb.shape[:2]:
                raise TartanDriveError(
                    f"{self._depth_paths[0]}: depth {depth.shape} does not match the RGB image {rgb.shape[:2]}"
                )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.metadata.get('path')!r}, {len(self)} frames)"


def _intrinsics(K: np.ndarray | None, first_rgb: Path, notes: list[str]) -> np.ndarray:
    """`K` if given, else `TARTANDRIVE_K` scaled per axis to the actual image size."""
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise TartanDriveError(f"K must be 3×3, got shape {K.shape}")
        return K
    img = cv2.imread(str(first_rgb), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise TartanDriveError(f"{first_rgb}: not a readable image")
    h, w = img.shape[:2]
    K = TARTANDRIVE_K.copy()
    if (h, w) != TARTANDRIVE_IMAGE_HW:
        K[0] *= w / TARTANDRIVE_IMAGE_HW[1]
        K[1] *= h / TARTANDRIVE_IMAGE_HW[0]
        notes.append(f"images are {w}×{h}; the 1024×544 rectified intrinsics were scaled to that size")
    return K


def _extrinsic(source: SourceConfig) -> np.ndarray:
    if source.T_robot_camera is None:
        return TARTANDRIVE_T_ROBOT_CAMERA.copy()
    T = np.asarray(source.T_robot_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise TartanDriveError(f"source config T_robot_camera must be 4×4, got shape {T.shape}")
    return T


def _topic(source: SourceConfig, role: str, required: bool) -> str | None:
    name = getattr(source.topics, role)
    if name is None and required:
        raise TartanDriveError(f"the source config sets no stream for the {role!r} role (topics.{role})")
    return name


# --------------------------------------------------------------------------------- the scene layout


class TartanDriveSceneLog(_FileLog):
    """A scene in the BEV-Patch-PF authors' TartanDrive 2.0 layout (their `preprocess_tartandrive.py`).

    Layout (stream names from `source.topics`, defaults `scene_source()`)::

        <scene>/color/000000.png …      RGB (8-bit colour PNG), one per frame, sorted by name
        <scene>/depth/000000.png …      depth, uint16 PNG in units of depth_scale_m_per_unit (mm)
        <scene>/timestamps.txt          one stamp (s) per frame (else odom.csv's timestamp column)
        <scene>/odom.csv                ground truth: header "timestamp,x,y,angle" (already UTM,
                                        x = E, y = N, angle = θ from east, as the authors write it),
                                        or raw TartanDrive "timestamp,x,y,z,qx,qy,qz,qw" (x = N,
                                        y = −E; converted with `tartandrive_to_utm`)
        <scene>/pycuvslam.csv           odometry: header + rows "timestamp, x, y, z, qx, qy, qz, qw"
                                        of the left camera's visual odometry in its optical frame
                                        (columns 1–7 by position, as the authors read them)
        <scene>/*.tif or <scene>/../*.tif   the orthophoto, if exactly one (→ metadata["map_path"])

    Assumptions: a table with one row per frame is matched row by row (the authors' contract);
    otherwise its first column is a timestamp and it is interpolated to the frame stamps (SE(2),
    gaps ≤ interp_tolerance_s, frames outside dropped). The camera-frame odometry `T_c0_ct` is
    moved to the robot frame as `T_robot_camera · T_c0_ct · T_robot_camera⁻¹` (the authors'
    `cam2enu * pose * enu2cam`) and projected to SE(2); an odometry file not named `pycuvslam*`
    is read as robot-frame poses ("timestamp,x,y,angle" or 7 pose columns after the timestamp).
    """

    @classmethod
    def open(
        cls,
        scene_dir: Path | str,
        source: SourceConfig | None = None,
        *,
        K: np.ndarray | None = None,
        require_depth: bool = True,
    ) -> TartanDriveSceneLog:
        """Read a scene's file lists and tables.

        Args:
            scene_dir: the scene folder.
            source: stream names, tolerances, depth scale, optional T_robot_camera; `scene_source()`
                when None.
            K: intrinsics overriding `source.K`, which overrides `TARTANDRIVE_K`.
            require_depth: without a depth stream, raise unless False (then depth is all zeros).

        Raises:
            TartanDriveError: missing or malformed files (named), mismatched counts.
        """
        scene = Path(scene_dir)
        source = source or scene_source()
        if not scene.is_dir():
            raise FileNotFoundError(f"{scene}: scene folder not found")
        notes: list[str] = []
        rgb_name = _topic(source, "rgb", True)
        rgb_paths = _sorted_files(scene / rgb_name, (".png", ".jpg"))
        n = len(rgb_paths)
        depth_paths = None
        depth_name = _topic(source, "depth", require_depth)
        if depth_name is not None and (scene / depth_name).is_dir():
            depth_paths = _sorted_files(scene / depth_name, (".png", ".npy"))
            if len(depth_paths) != n:
                raise TartanDriveError(
                    f"{scene / depth_name}: {len(depth_paths)} depth images for {n} RGB images in {scene / rgb_name}"
                )
        elif require_depth:
            raise TartanDriveError(
                f"{scene / str(depth_name)}: depth folder not found (open with require_depth=False for RGB only)"
            )

        gt_name = _topic(source, "ground_truth", False)
        gt_names, gt_data = _read_csv(scene / gt_name) if gt_name and (scene / gt_name).is_file() else (None, None)
        if (scene / "timestamps.txt").is_file():
            stamps = _read_timestamps(scene / "timestamps.txt")
        elif gt_data is not None and gt_data.shape[0] == n:
            stamps = gt_data[:, 0].copy()
        else:
            raise TartanDriveError(f"{scene}: no timestamps.txt and no per-frame {gt_name} to take the stamps from")
        if len(stamps) != n:
            raise TartanDriveError(
                f"{scene / 'timestamps.txt'}: {len(stamps)} stamps for {n} images in {scene / rgb_name}"
            )
        stamps_ns = _to_ns(stamps)
        gap_ns = round(source.interp_tolerance_s * _NS)
        T_rc = _extrinsic(source)

        # Ground truth.
        gt = None
        if gt_data is not None:
            path = scene / gt_name  # type: ignore[operator]
            se2_cols = _columns(gt_names, gt_data, ("x", "y", "angle"))
            se3_cols = _columns(gt_names, gt_data, ("x", "y", "qx", "qy", "qz", "qw"))
            if se2_cols is not None:
                poses = se2_cols.copy()
            elif se3_cols is not None:
                poses = tartandrive_to_utm(
                    np.stack([se3_cols[:, 0], se3_cols[:, 1], yaw_from_quaternion(*se3_cols[:, 2:6].T)], axis=-1)
                )
            else:
                raise TartanDriveError(
                    f"{path}: header {gt_names} has neither 'x,y,angle' (UTM) nor 'x,y,qx,qy,qz,qw' (TartanDrive frame)"
                )
            gt = cls._align(poses, gt_data, stamps_ns, gap_ns, path, gt_names)
        elif gt_name:
            notes.append(f"no ground truth: {scene / gt_name} not found")

        # Odometry.
        odom_name = _topic(source, "odometry", True)
        odom_path = scene / odom_name  # type: ignore[operator]
        names, data = _read_csv(odom_path)
        if odom_path.name.startswith("pycuvslam"):
            if data.shape[1] < 8:
                raise TartanDriveError(
                    f"{odom_path}: expected ≥ 8 columns (timestamp, x, y, z, qx, qy, qz, qw), got {data.shape[1]}"
                )
            T_c0_ct = _se3_rows_to_matrices(data[:, 1:8], odom_path)
            T_r0_rt = T_rc @ T_c0_ct @ np.linalg.inv(T_rc)
            poses = _se2_of_matrices(T_r0_rt)
        else:
            se2_cols = _columns(names, data, ("x", "y", "angle"))
            if se2_cols is not None:
                poses = se2_cols.copy()
            elif data.shape[1] >= 8:
                poses = _se2_of_matrices(_se3_rows_to_matrices(data[:, 1:8], odom_path))
            else:
                raise TartanDriveError(f"{odom_path}: expected 'timestamp,x,y,angle' or timestamp + 7 pose columns")
        odom = cls._align(poses, data, stamps_ns, gap_ns, odom_path, names)
        keep = np.isfinite(odom[:, 0])
        counts = {
            "rgb_images": n,
            "dropped_no_odometry": int(np.count_nonzero(~keep)),
            "frames": int(np.count_nonzero(keep)),
        }
        if counts["frames"] == 0:
            raise TartanDriveError(f"{odom_path}: covers none of the {n} frames of {scene}")
        idx = np.flatnonzero(keep)
        if gt is not None:
            counts["frames_without_ground_truth"] = int(np.count_nonzero(~np.isfinite(gt[idx, 0])))

        map_path = _find_geotiff(scene, scene.parent)
        streams = {rgb_name: ("RGB PNG files", stamps)}
        if depth_paths is not None:
            streams[depth_name] = ("depth image files", stamps)  # type: ignore[index]
        streams[odom_name] = ("visual odometry CSV", data[:, 0] if data.shape[0] != n else stamps)  # type: ignore[index]
        if gt_data is not None:
            streams[gt_name] = ("ground-truth pose CSV", gt_data[:, 0])  # type: ignore[index]
        roles = {rgb_name: "rgb", odom_name: "odometry"}
        if depth_paths is not None:
            roles[depth_name] = "depth"  # type: ignore[index]
        if gt_name:
            roles[gt_name] = "ground_truth"
        log = cls(
            rgb_paths=[rgb_paths[i] for i in idx],
            depth_paths=None if depth_paths is None else [depth_paths[i] for i in idx],
            timestamps_s=stamps[idx],
            odom_poses=odom[idx],
            gt_poses_utm=None if gt is None else gt[idx],
            K=_intrinsics(K if K is not None else source.K, rgb_paths[0], notes),
            T_robot_camera=T_rc,
            source=source,
            streams=streams,
            roles=roles,
            metadata={
                "path": str(scene),
                "kind": "tartandrive_scene",
                "topics": dict(_roles_inverse(roles)),
                "counts": counts,
                "utm_epsg": _epsg_from_name(map_path),
                "map_path": None if map_path is None else str(map_path),
                "has_depth": depth_paths is not None,
                "has_ground_truth": gt is not None,
                "notes": notes,
            },
        )
        log._validate_first()
        return log

    @staticmethod
    def _align(
        poses: np.ndarray, data: np.ndarray, stamps_ns: np.ndarray, gap_ns: int, path: Path, names: list[str] | None
    ) -> np.ndarray:
        """Per-row poses when the table has one row per frame, else interpolated by its timestamp column."""
        if len(poses) == len(stamps_ns):
            return poses
        t_col = names.index("timestamp") if names and "timestamp" in names else 0
        t_ns = _to_ns(data[:, t_col])
        order = np.argsort(t_ns, kind="stable")
        out, _ = interpolate_se2(stamps_ns, t_ns[order], poses[order], gap_ns)
        if not np.isfinite(out[:, 0]).any():
            raise TartanDriveError(f"{path}: its {len(poses)} rows cover none of the {len(stamps_ns)} frame stamps")
        return out


def _roles_inverse(roles: dict[str, str]) -> dict[str, str]:
    """stream → role  ⇒  role → stream."""
    return {role: name for name, role in roles.items()}


# ---------------------------------------------------------------------------------- KITTI folders


def _read_odometry_folder(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """`odometry.npy` (else `poses.npy`): (N, ≥ 7) rows `x y z qx qy qz qw [vx vy vz wx wy wz]`
    (rosbag_to_dataset's `OdometryConvert`), with `timestamps.txt`; returns (stamps s, (N, 3) x, y, yaw)."""
    for name in ("odometry.npy", "poses.npy"):
        if (folder / name).is_file():
            path = folder / name
            break
    else:
        raise TartanDriveError(f"{folder}: neither odometry.npy nor poses.npy found")
    rows = np.load(path).astype(np.float64)
    if rows.ndim != 2 or rows.shape[1] < 7:
        raise TartanDriveError(f"{path}: expected (N, ≥ 7) rows x y z qx qy qz qw …, got shape {rows.shape}")
    stamps = _read_timestamps(folder / "timestamps.txt")
    if len(stamps) != len(rows):
        raise TartanDriveError(f"{folder}: {len(rows)} rows in {path.name} but {len(stamps)} stamps in timestamps.txt")
    return stamps, np.stack([rows[:, 0], rows[:, 1], yaw_from_quaternion(*rows[:, 3:7].T)], axis=-1)


class TartanDriveKittiLog(_FileLog):
    """A TartanDrive 2.0 trajectory in the dataset's "KITTI" folder layout (`rosbag_to_dataset`).

    Layout (folder names from `source.topics`, defaults `kitti_source()`), each folder with a
    `timestamps.txt` of one stamp (s) per file / row::

        <traj>/image_left_color/000000.png …  rectified left colour images (frames)
        <traj>/depth_left/000000.npy …        depth, (H, W) float32 metres (.npy) or uint16 PNG in
                                              units of depth_scale_m_per_unit
        <traj>/super_odom/odometry.npy        odometry (N, 13) x y z qx qy qz qw vx vy vz wx wy wz
        <traj>/tartanvo_odom/odometry.npy     (or poses.npy) alternative odometry, same layout
        <traj>/gps_odom/odometry.npy          GPS/INS ground truth, TartanDrive frame (x = N, y = −E)

    Assumptions: odometry frames have z up (their SE(2) projection keeps x, y and the yaw); the
    ground truth is absolute (not zeroed at the start); `depth_left` holds metric depth — other
    tools have read that folder as stereo disparity, which the depth-unit check cannot tell from
    depth when the values are a few metres. Depth is paired by nearest stamp within
    `depth_pair_tolerance_s`; odometry and ground truth are interpolated (SE(2), gaps ≤
    `interp_tolerance_s`); frames without depth or odometry are dropped and counted.
    """

    @classmethod
    def open(
        cls,
        traj_dir: Path | str,
        source: SourceConfig | None = None,
        *,
        K: np.ndarray | None = None,
        require_depth: bool = True,
    ) -> TartanDriveKittiLog:
        """Read a trajectory folder's file lists and tables (arguments as `TartanDriveSceneLog.open`)."""
        traj = Path(traj_dir)
        source = source or kitti_source()
        if not traj.is_dir():
            raise FileNotFoundError(f"{traj}: trajectory folder not found")
        notes: list[str] = []
        rgb_name = _topic(source, "rgb", True)
        rgb_dir = traj / rgb_name  # type: ignore[operator]
        rgb_paths = _sorted_files(rgb_dir, (".png", ".jpg"))
        stamps = _read_timestamps(rgb_dir / "timestamps.txt")
        if len(stamps) != len(rgb_paths):
            raise TartanDriveError(f"{rgb_dir}: {len(rgb_paths)} images but {len(stamps)} stamps in timestamps.txt")
        n = len(rgb_paths)
        stamps_ns = _to_ns(stamps)
        keep = np.ones(n, dtype=bool)
        counts = {"rgb_images": n}
        streams = {rgb_name: ("RGB image files", stamps)}
        roles = {rgb_name: "rgb"}

        depth_name = _topic(source, "depth", require_depth)
        depth_paths = None
        if depth_name is not None and (traj / depth_name).is_dir():
            depth_dir = traj / depth_name
            files = _sorted_files(depth_dir, (".npy", ".png"))
            d_stamps = _read_timestamps(depth_dir / "timestamps.txt")
            if len(d_stamps) != len(files):
                raise TartanDriveError(
                    f"{depth_dir}: {len(files)} depth files but {len(d_stamps)} stamps in timestamps.txt"
                )
            index, matched = match_nearest(stamps_ns, _to_ns(d_stamps), round(source.depth_pair_tolerance_s * _NS))
            depth_paths = [files[k] if k >= 0 else files[0] for k in index]
            counts["depth_images"] = len(files)
            counts["dropped_no_depth"] = int(np.count_nonzero(~matched))
            keep &= matched
            streams[depth_name] = ("depth files", d_stamps)
            roles[depth_name] = "depth"
        elif require_depth:
            raise TartanDriveError(
                f"{traj / str(depth_name)}: depth folder not found (open with require_depth=False for RGB only)"
            )

        gap_ns = round(source.interp_tolerance_s * _NS)
        odom_name = _topic(source, "odometry", True)
        o_stamps, o_poses = _read_odometry_folder(traj / odom_name)  # type: ignore[operator]
        odom, covered = interpolate_se2(stamps_ns, _to_ns(o_stamps), o_poses, gap_ns)
        counts["dropped_no_odometry"] = int(np.count_nonzero(keep & ~covered))
        keep &= covered
        streams[odom_name] = ("odometry.npy", o_stamps)  # type: ignore[index]
        roles[odom_name] = "odometry"  # type: ignore[index]

        gt = None
        gt_name = _topic(source, "ground_truth", False)
        if gt_name is not None and (traj / gt_name).is_dir():
            g_stamps, g_poses = _read_odometry_folder(traj / gt_name)
            gt, _ = interpolate_se2(stamps_ns, _to_ns(g_stamps), tartandrive_to_utm(g_poses), gap_ns)
            streams[gt_name] = ("GPS/INS odometry.npy (x = N, y = −E)", g_stamps)
            roles[gt_name] = "ground_truth"
        elif gt_name is not None:
            notes.append(f"no ground truth: {traj / gt_name} not found")

        idx = np.flatnonzero(keep)
        counts["frames"] = int(idx.size)
        if idx.size == 0:
            raise TartanDriveError(f"{traj}: no frame left after pairing: {counts}")
        if gt is not None:
            counts["frames_without_ground_truth"] = int(np.count_nonzero(~np.isfinite(gt[idx, 0])))
        map_path = _find_geotiff(traj, traj.parent)
        log = cls(
            rgb_paths=[rgb_paths[i] for i in idx],
            depth_paths=None if depth_paths is None else [depth_paths[i] for i in idx],
            timestamps_s=stamps[idx],
            odom_poses=odom[idx],
            gt_poses_utm=None if gt is None else gt[idx],
            K=_intrinsics(K if K is not None else source.K, rgb_paths[0], notes),
            T_robot_camera=_extrinsic(source),
            source=source,
            streams=streams,
            roles=roles,
            metadata={
                "path": str(traj),
                "kind": "tartandrive_kitti",
                "topics": _roles_inverse(roles),
                "counts": counts,
                "utm_epsg": _epsg_from_name(map_path),
                "map_path": None if map_path is None else str(map_path),
                "has_depth": depth_paths is not None,
                "has_ground_truth": gt is not None,
                "notes": notes,
            },
        )
        log._validate_first()
        return log

"""Small real-data datasets the tests build on (import as `from tests.datasets import …`): real mcap /
ROS 1 bags written by `write_bag`, real GeoTIFFs from `../shared/data/real` (rio-tiler's Pix4D
orthophoto, UTM 50S, BSD-3-Clause; DeepForest's savanna tile, EPSG:3395, MIT), manifests from plain data."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
import yaml
from rasterio.windows import Window

from bevpf_core.data import Frame, FrameList, write_bag
from bevpf_core.data.dataset import DATASET_NAME

PIX4D = "rio-tiler/pix4d_alpha_nodata_utm50s_0.35m.tif"  # 686 × 758 px, 0.353 m, alpha = no-data
PIX4D_EPSG = 32750
PIX4D_CENTRE = (297_584.0, 9_050_543.0)  # the middle of its valid area
SAVANNA = "deepforest/savanna_trail_epsg3395_0.1m.tif"  # World Mercator → UTM 22S (EPSG:32722)
SAVANNA_EPSG = 32722
SAVANNA_CENTRE = (436_372.0, 8_271_825.0)
H, W = 24, 32
K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
T_RC = np.array([[0.0, 0.0, 1.0, 0.2], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]])
DT_S = 0.2


def copy_map(real_data_dir: Path, name: str, folder: Path) -> Path:
    """A real GeoTIFF copied into `folder` (so its reprojection cache is written there, not in shared/)."""
    folder.mkdir(parents=True, exist_ok=True)
    return Path(shutil.copy(real_data_dir / name, folder / Path(name).name))


def circle_frames(n: int, centre: tuple[float, float], *, radius_m: float = 30.0, gt: bool = True) -> FrameList:
    """`n` RGB-D frames at 5 Hz driving a circle of `radius_m` around a UTM `centre`; the top 4 of the
    24 depth rows are invalid (20/24 valid)."""
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        a = 2 * np.pi * i / n
        pose = np.array([centre[0] + radius_m * np.cos(a), centre[1] + radius_m * np.sin(a), a + np.pi / 2])
        depth = np.full((H, W), 3.0 + 0.1 * i, np.float32)
        depth[:4] = 0.0
        frames.append(
            Frame(
                timestamp_s=1_650_000_000.0 + DT_S * i,
                rgb=rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
                depth_m=depth,
                K=K,
                T_robot_camera=T_RC,
                odom_pose=np.array([0.5 * i, 0.0, 0.0]),
                gt_pose_utm=pose if gt else None,
                index=i,
            )
        )
    return FrameList(frames)


def write_recording(
    path: Path,
    *,
    n: int = 12,
    centre: tuple[float, float] = PIX4D_CENTRE,
    epsg: int = PIX4D_EPSG,
    gt: bool = True,
    split: str | None = None,
    storage: str = "mcap",
    radius_m: float = 30.0,
) -> Path:
    """A real bag (mcap folder, or ROS 1 `.bag` with `storage="ros1"`) with its sidecar."""
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {"split": split} if split else {}
    log = circle_frames(n, centre, radius_m=radius_m, gt=gt)
    return write_bag(log, path, progress=False, metadata=metadata, utm_epsg=epsg, storage=storage)


def write_manifest(
    root: Path, maps: dict[str, str], recordings: list[dict[str, Any]], *, name: str = "test", **extra: Any
) -> Path:
    """`root/dataset.yaml` from plain data (map key → path; recordings as mappings)."""
    root.mkdir(parents=True, exist_ok=True)
    data = {"name": name, "maps": {k: {"path": str(v)} for k, v in maps.items()}, "recordings": recordings, **extra}
    path = root / DATASET_NAME
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def rec(name: str, path: str, split: str = "train", map: str = "farm", **extra: Any) -> dict[str, Any]:
    return {"name": name, "path": path, "map": map, "split": split, **extra}


def write_tartandrive_scene(log: Any, scene: Path, frames: range | None = None) -> dict[str, Any]:
    """Write frames of a `Log` as a TartanDrive 2.0 scene in the BEV-Patch-PF authors' layout
    (`color/*.png`, `depth/*.png` uint16 mm, `timestamps.txt`, `odom.csv` = UTM ground truth,
    `pycuvslam.csv` = camera-frame visual odometry from the log's odometry).

    Returns:
        The inline source config a dataset needs for it (`tartandrive_scene` with the log's K and
        `T_robot_camera`, which differ from TartanDrive's own camera).
    """
    import cv2
    from scipy.spatial.transform import Rotation

    frames = frames if frames is not None else range(len(log))
    (scene / "color").mkdir(parents=True)
    (scene / "depth").mkdir()
    stamps, gt, odom = [], [], []
    for k, i in enumerate(frames):
        f = log[i]
        cv2.imwrite(str(scene / "color" / f"{k:06d}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(scene / "depth" / f"{k:06d}.png"), np.round(f.depth_m * 1000).clip(0, 65535).astype(np.uint16))
        stamps.append(f.timestamp_s)
        gt.append(f.gt_pose_utm)
        odom.append(f.odom_pose)
    stamps_a = np.asarray(stamps)
    np.savetxt(scene / "timestamps.txt", stamps_a, fmt="%.6f")
    with open(scene / "odom.csv", "w") as fh:
        fh.write("timestamp,x,y,angle\n")
        for t, (x, y, a) in zip(stamps_a, gt, strict=True):
            fh.write(f"{t:.6f},{x:.6f},{y:.6f},{a:.6f}\n")
    T_rc = np.asarray(log[frames[0]].T_robot_camera, dtype=np.float64)
    odom_a = np.asarray(odom)
    T_r = np.tile(np.eye(4), (len(odom_a), 1, 1))  # robot-frame odometry, relative to the first pose
    T_r[:, :3, :3] = Rotation.from_euler("z", odom_a[:, 2:3]).as_matrix()
    T_r[:, :2, 3] = odom_a[:, :2]
    T_r0_rt = np.linalg.inv(T_r[0]) @ T_r
    T_c0_ct = np.linalg.inv(T_rc) @ T_r0_rt @ T_rc  # the camera's own motion, as pycuvslam reports it
    rows = np.hstack([stamps_a[:, None], T_c0_ct[:, :3, 3], Rotation.from_matrix(T_c0_ct[:, :3, :3]).as_quat()])
    np.savetxt(scene / "pycuvslam.csv", rows, delimiter=",", header="timestamp,x,y,z,qx,qy,qz,qw", comments="",
               fmt="%.9f")
    return {
        "kind": "tartandrive_scene",
        "topics": {"rgb": "color", "depth": "depth", "camera_info": None, "odometry": "pycuvslam.csv",
                   "ground_truth": "odom.csv", "gps": None, "tf_static": None},
        "K": np.asarray(log[frames[0]].K).tolist(),
        "T_robot_camera": T_rc.tolist(),
        "depth_scale_m_per_unit": 0.001,
        "interp_tolerance_s": 0.8,
    }


def crop_geotiff(src: Path, dst: Path, col: int, row: int, size: int) -> Path:
    """A size × size window of a GeoTIFF, same CRS, written as a GeoTIFF."""
    with rasterio.open(src) as ds, warnings.catch_warnings():
        warnings.simplefilter("ignore", PendingDeprecationWarning)  # rasterio's own use of affine's `*`
        window = Window(col, row, size, size)
        data = ds.read(window=window)
        profile = ds.profile | {
            "width": size,
            "height": size,
            "transform": ds.window_transform(window),
            "driver": "GTiff",
        }
    with rasterio.open(dst, "w", **profile) as out:
        out.write(data)
    return dst

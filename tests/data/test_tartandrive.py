"""TartanDrive 2.0 readers on small fixtures written in the authors' layouts (bevpf_core.data.tartandrive).

Layouts follow the BEV-Patch-PF authors' released code (github.com/ut-amrl/bev-patch-pf, MIT):
`preprocessing/preprocess_tartandrive.py` writes `timestamps.txt`, `odom.csv` ("timestamp,x,y,angle")
and `color/%06d.png`; `src/dataset/tartandrive.py` reads `depth/*.png` (uint16 mm) and
`pycuvslam.csv` (header, columns 1–7 = camera-frame x y z qx qy qz qw). The KITTI folders follow
castacks' rosbag_to_dataset (`odometry.npy` rows x y z qx qy qz qw vx vy vz wx wy wz, `timestamps.txt`).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bevpf_core.config.loader import load_section
from bevpf_core.config.schema import SourceConfig
from bevpf_core.data import (
    DepthUnitError,
    Log,
    TartanDriveError,
    TartanDriveKittiLog,
    TartanDriveSceneLog,
    log_info,
    open_log,
)
from bevpf_core.data.tartandrive import (
    TARTANDRIVE_K,
    TARTANDRIVE_T_ROBOT_CAMERA,
    kitti_source,
    scene_source,
    tartandrive_to_utm,
    utm_to_tartandrive,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "sources"
E0, N0 = 589_000.0, 4_477_000.0  # Gascola, UTM 17N
T0 = 1_694_532_000.0
H, W = 68, 128  # 1024 × 544 / 8


def arc(t_s, v=2.0, w=0.25, start=(0.0, 0.0, 0.0)):
    """Exact poses on a constant-curvature arc (SE(2) interpolation reproduces them exactly)."""
    x0, y0, th0 = start
    th = th0 + w * np.asarray(t_s, dtype=np.float64)
    return np.stack(
        [x0 + v / w * (np.sin(th) - np.sin(th0)), y0 - v / w * (np.cos(th) - np.cos(th0)), np.angle(np.exp(1j * th))],
        -1,
    )


def se3_rows(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) → (N, 7) x y z qx qy qz qw."""
    return np.hstack([T[:, :3, 3], Rotation.from_matrix(T[:, :3, :3]).as_quat()])


def planar_T(poses: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("z", poses[:, 2:3]).as_matrix()
    T[:, :2, 3] = poses[:, :2]
    return T


def write_images(folder: Path, n: int) -> None:
    folder.mkdir(parents=True)
    for i in range(n):
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10 * i, 100, 200  # R encodes the frame
        cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_depth(folder: Path, n: int, kind: str) -> None:
    folder.mkdir(parents=True)
    for i in range(n):
        depth_m = np.full((H, W), 2.0 + 0.5 * i, np.float32)
        depth_m[0, :] = 0.0
        if kind == "png":
            cv2.imwrite(str(folder / f"{i:06d}.png"), np.round(depth_m * 1000).astype(np.uint16))
        else:
            np.save(folder / f"{i:06d}.npy", depth_m)


@pytest.fixture
def scene(tmp_path) -> Path:
    """A 6-frame scene in the authors' layout, driving an arc; GeoTIFF name beside the scenes."""
    root = tmp_path / "TartanDrive2"
    scene = root / "figure_8_2023-09-14-12-48-02"
    n = 6
    stamps = T0 + 0.1 * np.arange(n)
    write_images(scene / "color", n)
    write_depth(scene / "depth", n, "png")
    np.savetxt(scene / "timestamps.txt", stamps, fmt="%.6f")
    gt = arc(stamps - T0, start=(E0, N0, 0.7))
    with open(scene / "odom.csv", "w") as fh:
        fh.write("timestamp,x,y,angle\n")
        for t, (x, y, a) in zip(stamps, gt, strict=True):
            fh.write(f"{t:.6f},{x:.6f},{y:.6f},{a:.6f}\n")
    # Camera-frame VO: T_c0_ct = T_rc⁻¹ · T_r0_rt · T_rc for robot-frame motion T_r0_rt.
    T_rc = TARTANDRIVE_T_ROBOT_CAMERA
    T_r0_rt = planar_T(arc(stamps - T0, v=1.8, w=-0.3))
    T_c0_ct = np.linalg.inv(T_rc) @ T_r0_rt @ T_rc
    rows = np.hstack([stamps[:, None], se3_rows(T_c0_ct)])
    np.savetxt(
        scene / "pycuvslam.csv", rows, delimiter=",", header="timestamp,x,y,z,qx,qy,qz,qw", comments="", fmt="%.9f"
    )
    (root / "gascola_EPSG32617_scale03_082725.tiff").write_bytes(b"")  # only its name is used
    return scene


def test_axis_convention_driving_north():
    """Driving north in TartanDrive's frame is +x there and +N in UTM; facing north is θ_UTM = π/2."""
    td = np.array([[N0, -E0, 0.0], [N0 + 10.0, -E0, 0.0]])
    utm = tartandrive_to_utm(td)
    np.testing.assert_allclose(utm[:, :2], [[E0, N0], [E0, N0 + 10.0]])
    np.testing.assert_allclose(utm[:, 2], np.pi / 2)
    # Driving east (+E) is −y in TartanDrive; heading east is yaw = −π/2 there.
    east = tartandrive_to_utm(np.array([[N0, -(E0 + 5.0), -np.pi / 2]]))
    np.testing.assert_allclose(east[0], [E0 + 5.0, N0, 0.0], atol=1e-12)
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(5e5, 6e5, 50), rng.uniform(4e6, 5e6, 50), rng.uniform(-np.pi, np.pi, 50)])
    back = tartandrive_to_utm(utm_to_tartandrive(poses))
    np.testing.assert_allclose(back[:, :2], poses[:, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (back[:, 2] - poses[:, 2]))), 0, atol=1e-12)


def test_scene_layout(scene):
    log = TartanDriveSceneLog.open(scene)
    assert isinstance(log, Log) and len(log) == 6
    stamps = T0 + 0.1 * np.arange(6)
    np.testing.assert_allclose(log.timestamps_s, stamps, atol=1e-6)
    np.testing.assert_allclose(log.gt_poses_utm, arc(stamps - T0, start=(E0, N0, 0.7)), atol=2e-6)  # %.6f in the CSV
    # The camera-frame VO comes back as the robot-frame motion it was made from.
    np.testing.assert_allclose(log.odom_poses, arc(stamps - T0, v=1.8, w=-0.3), atol=1e-6)
    frame = log[3]
    assert frame.rgb.shape == (H, W, 3) and tuple(frame.rgb[5, 5]) == (30, 100, 200)
    assert frame.depth_m[0, 0] == 0 and frame.depth_m[5, 5] == pytest.approx(3.5)
    np.testing.assert_allclose(frame.K, TARTANDRIVE_K * np.array([[1 / 8], [1 / 8], [1]]))
    np.testing.assert_array_equal(frame.T_robot_camera, TARTANDRIVE_T_ROBOT_CAMERA)
    assert frame.gps is None
    md = log.metadata
    assert md["utm_epsg"] == 32617 and md["map_path"].endswith("gascola_EPSG32617_scale03_082725.tiff")
    assert md["counts"] == {"rgb_images": 6, "dropped_no_odometry": 0, "frames": 6, "frames_without_ground_truth": 0}
    assert any("scaled" in note for note in md["notes"])


def test_scene_with_raw_tartandrive_odometry_driving_north(scene):
    """odom.csv in the dataset's own frame (x = N, y = −E, quaternion) is converted to UTM."""
    stamps = T0 + 0.1 * np.arange(6)
    with open(scene / "odom.csv", "w") as fh:
        fh.write("timestamp,x,y,z,qx,qy,qz,qw\n")
        for k, t in enumerate(stamps):
            fh.write(f"{t:.6f},{N0 + k:.6f},{-E0:.6f},300.0,0,0,0,1\n")  # +x: north, heading yaw 0
    log = TartanDriveSceneLog.open(scene)
    np.testing.assert_allclose(log.gt_poses_utm[:, 0], E0)
    np.testing.assert_allclose(log.gt_poses_utm[:, 1], N0 + np.arange(6))
    np.testing.assert_allclose(log.gt_poses_utm[:, 2], np.pi / 2)


def test_scene_rows_not_per_frame_are_interpolated(scene):
    stamps = T0 + 0.1 * np.arange(6)
    fine = T0 - 0.2 + 0.02 * np.arange(60)
    gt = arc(fine - T0, start=(E0, N0, 0.7))
    with open(scene / "odom.csv", "w") as fh:
        fh.write("timestamp,x,y,angle\n")
        for t, (x, y, a) in zip(fine, gt, strict=True):
            fh.write(f"{t:.6f},{x:.9f},{y:.9f},{a:.12f}\n")
    log = TartanDriveSceneLog.open(scene)
    np.testing.assert_allclose(log.gt_poses_utm, arc(stamps - T0, start=(E0, N0, 0.7)), atol=1e-5)


def test_scene_errors_name_the_file(scene):
    (scene / "depth" / "000005.png").unlink()
    with pytest.raises(TartanDriveError, match=r"depth: 5 depth images for 6 RGB images"):
        TartanDriveSceneLog.open(scene)
    rgb_only = scene_source()
    rgb_only.topics.depth = None
    log = TartanDriveSceneLog.open(scene, rgb_only, require_depth=False)
    assert len(log) == 6 and not log[0].depth_m.any() and not log.metadata["has_depth"]


def test_scene_missing_or_malformed_tables(scene):
    (scene / "pycuvslam.csv").rename(scene / "vo.csv")
    with pytest.raises(TartanDriveError, match=r"pycuvslam\.csv: file not found"):
        TartanDriveSceneLog.open(scene)
    (scene / "vo.csv").rename(scene / "pycuvslam.csv")
    (scene / "odom.csv").write_text("t,east,north\n1,2,3\n")
    with pytest.raises(TartanDriveError, match=r"odom\.csv: header \['t', 'east', 'north'\] has neither"):
        TartanDriveSceneLog.open(scene)
    np.savetxt(scene / "timestamps.txt", T0 + np.array([0, 0.1, 0.1, 0.3, 0.4, 0.5]), fmt="%.6f")
    with pytest.raises(
        TartanDriveError, match=r"timestamps\.txt: timestamps do not strictly increase \(first at line 3\)"
    ):
        TartanDriveSceneLog.open(scene)


@pytest.fixture
def kitti(tmp_path) -> Path:
    """A 10-frame trajectory in the KITTI layout: depth offset by 5 ms (one frame by 80 ms)."""
    traj = tmp_path / "20210903_298"
    n = 10
    stamps = T0 + 0.1 * np.arange(n)
    write_images(traj / "image_left_color", n)
    np.savetxt(traj / "image_left_color" / "timestamps.txt", stamps, fmt="%.6f")
    write_depth(traj / "depth_left", n, "npy")
    d_stamps = stamps + 0.005
    d_stamps[4] += 0.075
    np.savetxt(traj / "depth_left" / "timestamps.txt", d_stamps, fmt="%.6f")
    for name, rate, poses_of in (
        ("super_odom", 50, lambda t: arc(t - T0, v=1.8, w=-0.3)),
        ("gps_odom", 20, lambda t: utm_to_tartandrive(arc(t - T0, start=(E0, N0, 0.7)))),
    ):
        t = T0 - 0.3 + np.arange(int(1.6 * rate)) / rate
        poses = poses_of(t)
        T = planar_T(poses)
        T[:, 2, 3] = 300.0
        rows = np.hstack([se3_rows(T), np.zeros((len(t), 6))])  # + twist
        (traj / name).mkdir()
        np.save(traj / name / "odometry.npy", rows)
        np.savetxt(traj / name / "timestamps.txt", t, fmt="%.6f")
    return traj


def test_kitti_layout(kitti):
    log = TartanDriveKittiLog.open(kitti)
    kept = np.array([0, 1, 2, 3, 5, 6, 7, 8, 9])
    stamps = T0 + 0.1 * kept
    assert len(log) == 9 and log.metadata["counts"]["dropped_no_depth"] == 1
    np.testing.assert_allclose(log.timestamps_s, stamps, atol=1e-6)
    np.testing.assert_allclose(log.odom_poses, arc(stamps - T0, v=1.8, w=-0.3), atol=1e-6)
    np.testing.assert_allclose(log.gt_poses_utm, arc(stamps - T0, start=(E0, N0, 0.7)), atol=1e-6)
    frame = log[4]
    assert tuple(frame.rgb[1, 1]) == (50, 100, 200) and frame.depth_m[1, 1] == pytest.approx(4.5)
    assert frame.depth_m[0, 0] == 0
    assert log.metadata["utm_epsg"] == 32617 and log.metadata["map_path"] is None


def test_kitti_alternative_odometry_and_errors(kitti):
    (kitti / "super_odom").rename(kitti / "tartanvo_odom")
    with pytest.raises(TartanDriveError, match=r"super_odom: neither odometry\.npy nor poses\.npy found"):
        TartanDriveKittiLog.open(kitti)
    source = kitti_source()
    source.topics.odometry = "tartanvo_odom"
    assert len(TartanDriveKittiLog.open(kitti, source)) == 9
    np.save(kitti / "tartanvo_odom" / "odometry.npy", np.zeros((5, 6)))
    with pytest.raises(TartanDriveError, match=r"odometry\.npy: expected \(N, ≥ 7\) rows"):
        TartanDriveKittiLog.open(kitti, source)


def test_kitti_depth_in_millimetres_as_npy_is_detected(kitti):
    for p in (kitti / "depth_left").glob("*.npy"):
        np.save(p, np.load(p) * 1000.0)
    with pytest.raises(DepthUnitError, match=r"000000\.npy: depth unit looks wrong: median 2\d\d\d m"):
        TartanDriveKittiLog.open(kitti)


def test_shipped_source_configs_match_the_library_defaults():
    assert load_section(CONFIGS / "tartandrive_scene.yaml", SourceConfig) == scene_source()
    assert load_section(CONFIGS / "tartandrive_kitti.yaml", SourceConfig) == kitti_source()


def test_log_info_and_open_log_on_a_scene(scene):
    info = log_info(scene, scene_source())
    assert info.kind == "tartandrive_scene" and info.frames == 6
    lengths = {p.name: p.length_m for p in info.paths}
    assert lengths["odometry"] == pytest.approx(1.8 * 0.5, rel=1e-3)  # chords of a gentle arc ≈ its length
    assert lengths["ground_truth"] == pytest.approx(2.0 * 0.5, rel=1e-3)
    assert {s.name for s in info.streams} == {"color", "depth", "pycuvslam.csv", "odom.csv"}
    assert isinstance(open_log(scene, scene_source()), TartanDriveSceneLog)

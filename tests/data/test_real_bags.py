"""The readers on real third-party recordings (`../shared/data/real`, see its README for licences).

Sources:
- `robot_localization/test1.bag`, `test2.bag`: cra-ros-pkg/robot_localization, `test/test*.bag`
  (BSD-3-Clause) — a real outdoor Clearpath Husky (wheel odometry + GPS) and a Clearpath Jackal.
  Path lengths 358.8 m / 395.2 m / 84.2 m are the figures measured and stated in the data README.
- `qoi_image_transport/raw.bag`: ctu-vras/qoi_image_transport, `test/data/raw.bag` (CC0-1.0) — one
  rgb8 image from a Boston Dynamics Spot hand camera.
- `open3d_rgbd/depth/*.png`: isl-org/Open3D `examples/test_data/RGBD/` (MIT) — real indoor depth
  frames, uint16 millimetres.
- `open3d_rgbd/other_formats/TUM_depth.png`: the TUM RGB-D benchmark (CC BY 4.0), via Open3D — uint16
  at 5000 units per metre.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bevpf_core.config.loader import load_section
from bevpf_core.config.schema import SourceConfig
from bevpf_core.data import BagError, BagLog, log_info, read_depth_png
from bevpf_core.data import messages as rosmsg
from bevpf_core.data.bag_files import open_bag_reader
from bevpf_core.data.messages import DepthUnitError

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "sources"


def test_husky_bag_path_lengths_without_a_camera(real_data_dir):
    source = load_section(CONFIGS / "husky_robot_localization.yaml", SourceConfig)
    info = log_info(real_data_dir / "robot_localization" / "test1.bag", source)
    paths = {p.name: p for p in info.paths}
    odom = paths["/husky_velocity_controller/odom"]
    gps = paths["/fix"]
    assert odom.role == "odometry" and odom.samples == 3952
    assert odom.length_m == pytest.approx(358.8, abs=0.5)
    assert gps.role == "gps" and gps.kind == "gps" and gps.samples == 989
    assert gps.length_m == pytest.approx(395.2, abs=0.5)
    assert gps.utm_epsg == 32619  # 42.3758 N, -71.1474 E: UTM 19N
    assert info.frames == 0 and info.kind == "ros1"
    assert info.duration_s == pytest.approx(395.3, abs=0.1)
    rates = {s.name: s.rate_hz for s in info.streams}
    assert rates["/husky_velocity_controller/odom"] == pytest.approx(10.0, rel=0.01)
    assert rates["/fix"] == pytest.approx(2.5, rel=0.02)
    assert rates["/imu/data"] == pytest.approx(30.0, rel=0.01)


def test_husky_bag_is_not_a_camera_log(real_data_dir):
    source = load_section(CONFIGS / "husky_robot_localization.yaml", SourceConfig)
    with pytest.raises(BagError, match="no topic for the 'rgb' role"):
        BagLog.open(real_data_dir / "robot_localization" / "test1.bag", source)


def test_jackal_bag_odometry_path_length(real_data_dir):
    info = log_info(real_data_dir / "robot_localization" / "test2.bag")  # default config: found by type
    (odom,) = [p for p in info.paths if p.name == "/jackal_velocity_controller/odom"]
    assert odom.length_m == pytest.approx(84.2, abs=0.5)
    assert odom.role is None  # the default config expects /odom
    assert any("'/odom' for role 'odometry' is not in the bag" in note for note in info.notes)


def test_spot_camera_image_decodes(real_data_dir):
    reader = open_bag_reader(real_data_dir / "qoi_image_transport" / "raw.bag")
    try:
        ((conn, _, raw),) = list(reader.messages())
        msg = reader.deserialize(raw, conn.msgtype)
    finally:
        reader.close()
    assert conn.topic == "/spot/camera/hand_color/image" and msg.encoding == "rgb8"
    assert msg.is_bigendian == 1  # irrelevant for 8-bit data: must not byte-swap anything
    rgb = rosmsg.decode_rgb(msg, where="raw.bag")
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 20 and len(np.unique(rgb.reshape(-1, 3), axis=0)) > 1000  # a real picture, not blank
    np.testing.assert_array_equal(rgb.reshape(-1), np.asarray(msg.data)[: 480 * 640 * 3])


@pytest.mark.parametrize("index", range(5))
def test_open3d_depth_frames_in_millimetres(real_data_dir, index):
    path = real_data_dir / "open3d_rgbd" / "depth" / f"0000{index}.png"
    depth = read_depth_png(path, 0.001)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(depth == 0, raw == 0)  # invalid stays invalid
    valid = depth[depth > 0]
    assert valid.size > 0.5 * depth.size
    assert 0.3 < np.median(valid) < 5.0 and valid.max() < 10.0  # a room
    rosmsg.check_depth_units(depth, encoding="16UC1", where=str(path))
    with pytest.raises(DepthUnitError, match="scale looks too large"):
        rosmsg.check_depth_units(
            read_depth_png(path, 1.0, max_depth_m=np.inf), encoding="16UC1", where=str(path), scale_m_per_unit=1.0
        )


def test_tum_depth_at_5000_units_per_metre(real_data_dir):
    path = real_data_dir / "open3d_rgbd" / "other_formats" / "TUM_depth.png"
    depth = read_depth_png(path, 1.0 / 5000.0)
    valid = depth[depth > 0]
    assert depth.shape == (480, 640)
    assert 0.5 < np.median(valid) < 5.0 and valid.max() < 10.0
    # Read as millimetres, the same frame would be 5× too far — plausible still, which is why the
    # scale is an explicit argument rather than guessed.
    assert np.median(read_depth_png(path, 0.001)[depth > 0]) == pytest.approx(5 * np.median(valid), rel=1e-5)

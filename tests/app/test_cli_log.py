"""`bevpf log info` on the real Husky bag (no camera), on one of our own recordings, and on bad input.

The Husky bag is cra-ros-pkg/robot_localization `test/test1.bag` (BSD-3-Clause); its path lengths
(odometry 358.8 m, GPS → UTM 395.2 m) are the figures stated in `../shared/data/real/README.md`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from bevpf_core.data import Frame, FrameList, write_bag


def test_husky_bag_text_report(real_data_dir, capsys):
    bag = real_data_dir / "robot_localization" / "test1.bag"
    assert main(["log", "info", str(bag), "--source", "husky_robot_localization"]) == 0
    out = capsys.readouterr().out
    assert "(ros1)" in out and "duration:  395.3 s" in out
    odom_line = next(
        line
        for line in out.splitlines()
        if line.strip().startswith("/husky_velocity_controller/odom") and " m" in line[-3:]
    )
    gps_line = next(line for line in out.splitlines() if "GPS → UTM 19N" in line)
    assert float(odom_line.split()[-2]) == pytest.approx(358.8, abs=0.5)
    assert float(gps_line.split()[-2]) == pytest.approx(395.2, abs=0.5)
    assert "frames:    0 paired" in out and "no camera: topics.rgb is not set" in out
    assert "[odometry]" in out and "[gps]" in out


def test_husky_bag_json(real_data_dir, capsys):
    bag = real_data_dir / "robot_localization" / "test1.bag"
    assert main(["log", "info", str(bag), "--source", "husky_robot_localization", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    paths = {p["name"]: p for p in info["paths"]}
    assert paths["/husky_velocity_controller/odom"]["length_m"] == pytest.approx(358.8, abs=0.5)
    assert paths["/fix"]["length_m"] == pytest.approx(395.2, abs=0.5) and paths["/fix"]["utm_epsg"] == 32619
    assert info["frames"] == 0
    streams = {s["name"]: s for s in info["streams"]}
    assert streams["/imu/data"]["count"] == 11865 and streams["/imu/data"]["role"] is None


def test_own_recording_counts_paired_frames(tmp_path, capsys):
    K = np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]])
    T = np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1], [0, 0, 0, 1]])
    frames = [
        Frame(
            100.0 + 0.1 * i,
            np.full((24, 32, 3), 90, np.uint8),
            np.full((24, 32), 2.0, np.float32),
            K,
            T,
            np.array([0.5 * i, 0.0, 0.0]),
            gt_pose_utm=np.array([6e5 + i, 5e6, 0.0]),
            index=i,
        )
        for i in range(7)
    ]
    bag = write_bag(FrameList(frames, {"utm_epsg": 32633}), tmp_path / "run1", rgb_format="png", progress=False)
    assert main(["log", "info", str(bag), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "ros2-mcap" and info["frames"] == 7
    assert info["frame_counts"]["dropped_no_depth"] == 0
    paths = {p["name"]: p for p in info["paths"]}
    assert paths["/odom"]["length_m"] == pytest.approx(3.0) and paths["/odom"]["role"] == "odometry"
    assert paths["/ground_truth/odom"]["length_m"] == pytest.approx(6.0)
    assert main(["log", "info", str(bag)]) == 0
    assert (
        "frames:    7 paired (7 RGB images, 0 dropped without depth, 0 dropped without odometry)"
        in capsys.readouterr().out
    )


def test_errors_are_one_line_without_traceback(tmp_path, capsys):
    assert main(["log", "info", str(tmp_path / "missing.bag")]) == 2
    err = capsys.readouterr().err
    assert "bevpf log: error:" in err and "missing.bag: bag not found" in err and "Traceback" not in err
    assert main(["log", "info", str(tmp_path), "--source", "no_such_source"]) == 2
    err = capsys.readouterr().err
    assert "source config 'no_such_source' not found" in err and "husky_robot_localization" in err
    (tmp_path / "broken.bag").write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    assert main(["log", "info", str(tmp_path / "broken.bag")]) == 2
    assert "truncated or corrupt" in capsys.readouterr().err


def test_help_names_the_shipped_source_configs(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["log", "info", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "--source CFG" in out and "husky_robot_localization" in out

"""`check_dataset` (bevpf_core.data.dataset_check): every recording is opened and reported, every bad
one is named with its manifest, recording and field or topic, and the drawings are written.

Bags are real mcap / ROS 1 bags written by `write_bag`; maps are real GeoTIFFs and the camera-less
Husky bag of cra-ros-pkg/robot_localization (`test1.bag`, BSD-3-Clause) from `../shared/data/real`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from bevpf_core.data.dataset import DatasetError, load_dataset
from bevpf_core.data.dataset_check import check_dataset, load_dataset_for_check
from bevpf_core.data.dataset_plots import draw_contact_sheet, draw_tracks
from bevpf_core.data.dataset_report import format_report, report_to_dict
from tests.datasets import (
    DT_S,
    PIX4D,
    PIX4D_CENTRE,
    SAVANNA,
    SAVANNA_CENTRE,
    SAVANNA_EPSG,
    copy_map,
    rec,
    write_manifest,
    write_recording,
)

SOURCES = Path(__file__).resolve().parents[2] / "configs" / "sources"
MAP = Path(PIX4D).name


@pytest.fixture
def farm(tmp_path, real_data_dir) -> Path:
    copy_map(real_data_dir, PIX4D, tmp_path)
    return tmp_path


def _check(manifest: Path, **kwargs):
    dataset, static = load_dataset_for_check(manifest)
    return check_dataset(dataset, SOURCES, static_problems=static, **kwargs)


def test_a_good_dataset_reports_every_measure(farm, tmp_path):
    write_recording(farm / "bags" / "run1", n=12)
    write_recording(farm / "bags" / "run2.bag", n=12, storage="ros1")
    manifest = write_manifest(
        farm, {"farm": MAP}, [rec("run1", "bags/run1"), rec("run2", "bags/run2.bag", "unseen_test", frames="2:8")]
    )
    report = check_dataset(load_dataset(manifest), SOURCES)
    assert report.usable and not report.problems
    run1, run2 = report.recordings
    assert (run1.frames, run1.frames_used, run1.frame_range) == (12, 12, (0, 12))
    assert run1.kind == "ros2-mcap" and run2.kind == "ros1"
    assert run1.gt_coverage == 1.0 and run1.inside_map == 1.0
    cam = run1.camera
    assert (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.varies, cam.image_hw) == (30.0, 30.0, 15.5, 11.5, False, (24, 32))
    assert run1.depth_valid == pytest.approx(20 / 24)
    assert run1.duration_s == pytest.approx(11 * DT_S)
    chord = 2 * 30.0 * np.sin(np.pi / 12)  # 12 chords of a 30 m circle, the last one open
    assert run1.path_length_m == pytest.approx(11 * chord, rel=1e-6) and run1.path_from == "ground_truth"
    assert (run2.frames_used, run2.frame_range) == (6, (2, 8))
    assert [s.index for s in run2.samples] == [2, 4, 7]
    assert any("'/gps/fix'" in w for w in run1.warnings)  # optional topics missing are warnings

    text = format_report(report)
    assert "run1" in text and "unseen_test" in text and "2 of 2 recordings usable" in text
    data = json.loads(json.dumps(report_to_dict(report)))
    assert data["usable"] is True and data["recordings"][1]["frame_range"] == [2, 8]
    assert data["maps"][0]["epsg"] == 32750 and data["maps"][0]["zone"] == "50S"

    tracks = draw_tracks(report, tmp_path / "out" / "tracks.png")
    sheet = draw_contact_sheet(report, tmp_path / "out" / "sheet.png")
    for png in (tracks, sheet):
        image = cv2.imread(str(png))
        assert image is not None and image.shape[0] > 300 and image.std() > 10


def test_every_bad_recording_is_reported_with_manifest_recording_and_field(farm):
    write_recording(farm / "bags" / "good", n=8)
    write_recording(farm / "bags" / "no_gt_train", n=8, gt=False)
    write_recording(farm / "bags" / "no_gt_test", n=8, gt=False)
    write_recording(farm / "bags" / "far", n=8, centre=(PIX4D_CENTRE[0] + 5000.0, PIX4D_CENTRE[1]))
    write_recording(farm / "bags" / "edge", n=8, centre=(297_463.0, PIX4D_CENTRE[1]), radius_m=10.0)
    (farm / "rgb_elsewhere.yaml").write_text(yaml.safe_dump({"topics": {"rgb": "/camera/rgb"}}))
    manifest = write_manifest(
        farm,
        {"farm": MAP},
        [
            rec("good", "bags/good"),
            rec("no_gt_train", "bags/no_gt_train"),
            rec("no_gt_test", "bags/no_gt_test", "unseen_test"),
            rec("far", "bags/far", "seen_test"),
            rec("edge", "bags/edge", "seen_test"),
            rec("wrong_topic", "bags/good", source="rgb_elsewhere.yaml"),
            rec("missing", "bags/missing"),
            rec("empty_range", "bags/good", frames="50:"),
        ],
    )
    report = _check(manifest)
    where = {r.name: r for r in report.recordings}
    assert not report.usable
    assert [r.name for r in report.unusable()] == [
        "no_gt_train", "no_gt_test", "far", "wrong_topic", "missing", "empty_range"
    ]
    assert where["good"].usable and where["edge"].usable
    prefix = f"{manifest.resolve()}: recording "

    (msg,) = where["no_gt_train"].problems
    assert msg.startswith(prefix + "'no_gt_train', field 'split'") and "no ground truth" in msg
    assert "'/ground_truth/odom'" in msg and "split 'train' needs ground truth" in msg
    (msg,) = where["no_gt_test"].problems
    assert "unusable for evaluation in split 'unseen_test'" in msg
    (msg,) = where["far"].problems
    assert msg.startswith(prefix + "'far', field 'map'") and "off its map" in msg and "map 'farm'" in msg
    assert where["far"].inside_map == 0.0
    (msg,) = where["wrong_topic"].problems
    assert msg.startswith(prefix + "'wrong_topic'") and "topic '/camera/rgb'" in msg and "is not in the bag" in msg
    (msg,) = where["missing"].problems
    assert msg.startswith(prefix + "'missing', field 'path'") and "not found" in msg
    (msg,) = where["empty_range"].problems
    assert msg.startswith(prefix + "'empty_range', field 'frames'") and "selects no frame of its 8 frames" in msg

    edge = where["edge"]
    assert 0.0 < edge.inside_map < 0.5
    assert any("only" in w and "of map 'farm'" in w for w in edge.warnings)
    text = format_report(report)
    for name in ("no_gt_train", "no_gt_test", "far", "wrong_topic", "missing", "empty_range"):
        assert f"recording '{name}'" in text
    assert "2 of 8 recordings usable" in text and "NOT usable" in text


def test_maps_in_different_utm_zones_are_a_dataset_problem(farm, real_data_dir, tmp_path):
    savanna = copy_map(real_data_dir, SAVANNA, farm)
    write_recording(farm / "bags" / "a", n=6)
    write_recording(farm / "bags" / "b", n=6, centre=SAVANNA_CENTRE, epsg=SAVANNA_EPSG, radius_m=20.0)
    manifest = write_manifest(
        farm, {"farm": MAP, "savanna": savanna.name},
        [rec("a", "bags/a"), rec("b", "bags/b", "unseen_test", map="savanna")],
    )
    report = _check(manifest)
    assert all(r.usable for r in report.recordings) and not report.usable
    (msg,) = report.problems
    assert msg.startswith(f"{manifest.resolve()}: field 'maps': the maps lie in different UTM zones")
    assert "farm → EPSG:32750" in msg and "savanna → EPSG:32722" in msg
    png = draw_tracks(report, tmp_path / "two_maps.png")  # one subplot per map
    assert cv2.imread(str(png)).shape[1] >= 1400


def test_a_recording_in_another_zone_than_its_map(farm):
    write_recording(farm / "bags" / "a", n=6, epsg=32751)  # its sidecar says 51S
    manifest = write_manifest(farm, {"farm": MAP}, [rec("a", "bags/a")])
    (msg,) = [p for p in _check(manifest).recordings[0].problems if "EPSG:32751" in p]
    assert "field 'map'" in msg and "map 'farm' is in EPSG:32750" in msg


def test_a_real_bag_without_camera_is_unusable_but_summarised(farm, real_data_dir):
    bag = real_data_dir / "robot_localization" / "test1.bag"
    manifest = write_manifest(farm, {"farm": MAP}, [rec("husky", str(bag), "unseen_test", source="husky_robot_localization")])
    (husky,) = _check(manifest).recordings
    (msg,) = husky.problems
    assert msg.startswith(f"{manifest.resolve()}: recording 'husky'") and "topics.rgb" in msg
    assert husky.kind == "ros1" and husky.duration_s == pytest.approx(395.3, abs=0.1)
    assert husky.path_from == "odometry" and husky.path_length_m == pytest.approx(358.8, abs=0.1)


def test_time_ranges_and_selection(farm):
    write_recording(farm / "bags" / "a", n=12)
    manifest = write_manifest(
        farm, {"farm": MAP}, [rec("a", "bags/a", time_range_s=[0.3, 1.1]), rec("b", "bags/a", "unseen_test")]
    )
    dataset = load_dataset(manifest)
    report = check_dataset(dataset, SOURCES, splits=["train"], sample_frames=1)
    (a,) = report.recordings
    assert a.frame_range == (2, 6) and len(a.samples) == 1
    with pytest.raises(DatasetError, match=r"split\(s\) 'seen_test' have no recordings"):
        check_dataset(dataset, SOURCES, splits=["seen_test"])
    with pytest.raises(ValueError, match="sample_frames must be at least 1"):
        check_dataset(dataset, SOURCES, sample_frames=0)


def test_schema_errors_still_stop_the_check(farm):
    manifest = write_manifest(farm, {"farm": MAP}, [rec("a", "bags/a", speed=2)])
    with pytest.raises(DatasetError, match="unknown field 'speed'"):
        load_dataset_for_check(manifest)

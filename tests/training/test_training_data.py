"""Training reads datasets: several datasets and maps at once, and every unusable recording of a
training or validation split is named with the manifest, the recording and the field or topic
(real bags written by `write_bag`, real GeoTIFFs; builders in `tests/datasets.py`)."""

from __future__ import annotations

import pytest

from bevpf_core.data.dataset import DatasetError
from bevpf_core.training.samples import TrainingData
from tests.datasets import (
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


@pytest.fixture
def farm(tmp_path, real_data_dir):
    copy_map(real_data_dir, PIX4D, tmp_path / "farm")
    write_recording(tmp_path / "farm" / "bags" / "good", n=8)
    write_recording(tmp_path / "farm" / "bags" / "test", n=8)
    return tmp_path / "farm"


def test_several_datasets_and_maps_train_together(farm, tmp_path, real_data_dir):
    a = write_manifest(farm, {"farm": PIX4D.split("/")[-1]},
                       [rec("good", "bags/good", frames="2:"), rec("test", "bags/test", "unseen_test")], name="farm")
    savanna = tmp_path / "savanna"
    copy_map(real_data_dir, SAVANNA, savanna)
    write_recording(savanna / "bags" / "loop", n=6, centre=SAVANNA_CENTRE, epsg=SAVANNA_EPSG, radius_m=20.0)
    b = write_manifest(savanna, {"sav": SAVANNA.split("/")[-1]}, [rec("loop", "bags/loop", map="sav")], name="savanna")
    data = TrainingData.open([a, b], splits=["train", "unseen_test"])
    try:
        assert [r.name for r in data.routes] == ["farm/good", "farm/test", "savanna/loop"]
        assert len(data.maps) == 2 and {m.epsg for m in data.maps} == {32750, SAVANNA_EPSG}
        assert [r.map_index for r in data.routes] == [0, 0, 1]
        assert data.routes[0].frames.tolist() == list(range(2, 8))  # the recording's frame range
        assert len(data.frames("train")) == 6 + 6 and data.splits() == ["train", "unseen_test"]
    finally:
        data.close()


def test_every_unusable_recording_is_named(farm):
    write_recording(farm / "bags" / "nogt", n=6, gt=False)
    write_recording(farm / "bags" / "away", n=6, centre=(PIX4D_CENTRE[0] + 5000.0, PIX4D_CENTRE[1]))
    other_topics = {"kind": "rosbag", "topics": {"rgb": "/front/image", "odometry": "/odom",
                                                 "depth": "/camera/depth/image_raw"}}
    path = write_manifest(farm, {"farm": PIX4D.split("/")[-1]}, [
        rec("good", "bags/good"),
        rec("nogt", "bags/nogt"),
        rec("away", "bags/away"),
        rec("topic", "bags/test", source=other_topics),
        rec("test", "bags/test", "seen_test"),
    ])
    with pytest.raises(DatasetError) as err:
        TrainingData.open(path, splits=["train", "seen_test"])
    lines = str(err.value).splitlines()
    where = f"{path.resolve()}: recording"
    assert any(f"{where} 'nogt', field 'split'" in line and "no ground truth" in line and "topics.ground_truth" in line
               for line in lines), lines
    assert any(f"{where} 'away'" in line and "off its map" in line for line in lines), lines
    assert any(f"{where} 'topic'" in line and "/front/image" in line for line in lines), lines
    assert not any("'good'" in line or "'test'" in line for line in lines)  # the usable ones are not named

    with pytest.raises(DatasetError, match=r"split 'unseen_test' has no recordings \(splits present: seen_test, train\)"):
        TrainingData.open(path, splits=["train", "unseen_test"])


def test_maps_in_different_zones_are_refused(farm, real_data_dir):
    copy_map(real_data_dir, SAVANNA, farm)
    path = write_manifest(farm, {"farm": PIX4D.split("/")[-1], "sav": SAVANNA.split("/")[-1]},
                          [rec("good", "bags/good"), rec("test", "bags/test", map="sav")])
    with pytest.raises(DatasetError, match=r"maps lie in different UTM zones \(farm → EPSG:32750, sav → EPSG:32722\)"):
        TrainingData.open(path)

"""`init_dataset` (bevpf_core.data.dataset_init): manifests from a map, a source config and recordings
per split or found in a folder; relative paths, unique names, no silent overwrite, clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from bevpf_core.data.bag_files import sidecar_path
from bevpf_core.data.dataset import load_dataset
from bevpf_core.data.dataset_init import find_recordings, init_dataset, recording_name
from tests.datasets import PIX4D, copy_map, write_recording

SOURCES = Path(__file__).resolve().parents[2] / "configs" / "sources"


@pytest.fixture
def farm(tmp_path, real_data_dir) -> Path:
    """The Pix4D map, two runs of the same name in two folders, a ROS 1 bag with a sidecar split."""
    copy_map(real_data_dir, PIX4D, tmp_path / "maps")
    write_recording(tmp_path / "bags" / "day1" / "run", n=3, split="train")
    write_recording(tmp_path / "bags" / "day2" / "run", n=3, split="unseen_test")
    write_recording(tmp_path / "bags" / "day2" / "loop.bag", n=3, storage="ros1", split="seen_test")
    return tmp_path


def test_recordings_per_split_with_relative_paths_and_unique_names(farm):
    out = farm / "datasets" / "farm" / "dataset.yaml"
    spec = init_dataset(
        out,
        map_path=farm / "maps" / Path(PIX4D).name,
        source="default",
        sources_dir=SOURCES,
        splits={"train": [farm / "bags/day1/run"], "unseen_test": [farm / "bags/day2/run", farm / "bags/day2/loop.bag"]},
    )
    assert [(r.name, r.split, r.path) for r in spec.recordings] == [
        ("run", "train", "../../bags/day1/run"),
        ("run_2", "unseen_test", "../../bags/day2/run"),
        ("loop", "unseen_test", "../../bags/day2/loop.bag"),
    ]
    assert spec.name == "farm" and list(spec.maps) == ["pix4d_alpha_nodata_utm50s_0.35m"]
    assert spec.maps["pix4d_alpha_nodata_utm50s_0.35m"].path == "../../maps/pix4d_alpha_nodata_utm50s_0.35m.tif"
    dataset = load_dataset(out)  # the file written is a valid manifest
    assert dataset.spec == spec


def test_a_folder_takes_splits_from_the_sidecars_else_the_default(farm, real_data_dir):
    sidecar_path(farm / "bags" / "day2" / "run").unlink()
    (farm / "bags" / "real").mkdir()
    (farm / "bags" / "real" / "test1.bag").symlink_to(real_data_dir / "robot_localization" / "test1.bag")
    (farm / "bags" / ".bevpf-cache").mkdir()
    out = farm / "dataset.yaml"
    spec = init_dataset(
        out, map_path=farm / "maps" / Path(PIX4D).name, source="husky_robot_localization", sources_dir=SOURCES,
        folder=farm / "bags", default_split="holdout", name="mixed",
    )
    assert [(r.name, r.split, r.path, r.source) for r in spec.recordings] == [
        ("run", "train", "bags/day1/run", "husky_robot_localization"),
        ("loop", "seen_test", "bags/day2/loop.bag", "husky_robot_localization"),
        ("run_2", "holdout", "bags/day2/run", "husky_robot_localization"),
        ("test1", "holdout", "bags/real/test1.bag", "husky_robot_localization"),
    ]


def test_tartandrive_scenes_are_found_by_their_rgb_folder(tmp_path, real_data_dir):
    for scene in ("figure_8", "gravel_loop"):
        (tmp_path / "td" / scene / "color").mkdir(parents=True)
    (tmp_path / "td" / "notes").mkdir()
    config = yaml.safe_load((SOURCES / "tartandrive_scene.yaml").read_text())
    assert config["topics"]["rgb"] == "color"
    from bevpf_core.data.tartandrive import scene_source

    assert [p.name for p in find_recordings(tmp_path / "td", scene_source())] == ["figure_8", "gravel_loop"]
    ortho = copy_map(real_data_dir, PIX4D, tmp_path)
    spec = init_dataset(tmp_path / "td", map_path=ortho, source="tartandrive_scene", sources_dir=SOURCES,
                        folder=tmp_path / "td", default_split="unseen_test")
    assert [(r.name, r.path, r.split) for r in spec.recordings] == [
        ("figure_8", "figure_8", "unseen_test"), ("gravel_loop", "gravel_loop", "unseen_test")
    ]
    assert (tmp_path / "td" / "dataset.yaml").is_file()  # a folder means FOLDER/dataset.yaml


def test_a_yaml_source_is_written_relative_to_the_manifest(farm):
    (farm / "configs").mkdir()
    (farm / "configs" / "robot.yaml").write_text("kind: rosbag\n")
    spec = init_dataset(farm / "ds" / "dataset.yaml", map_path=farm / "maps" / Path(PIX4D).name,
                        source=str(farm / "configs" / "robot.yaml"), splits={"train": [farm / "bags/day1/run"]})
    assert spec.recordings[0].source == "../configs/robot.yaml"
    dataset = load_dataset(farm / "ds")
    assert dataset.source_config(dataset.recordings[0], None).kind == "rosbag"


def test_an_existing_manifest_is_kept_unless_forced(farm):
    kwargs = dict(map_path=farm / "maps" / Path(PIX4D).name, splits={"train": [farm / "bags/day1/run"]})
    out = farm / "dataset.yaml"
    init_dataset(out, **kwargs)
    before = out.read_text()
    with pytest.raises(FileExistsError, match=rf"{out}: a dataset manifest is already there.*--force"):
        init_dataset(out, **kwargs, name="other")
    assert out.read_text() == before
    assert init_dataset(out, **kwargs, name="other", force=True).name == "other"


def test_bad_input_is_a_clear_error(farm):
    ortho = farm / "maps" / Path(PIX4D).name
    run = farm / "bags" / "day1" / "run"
    out = farm / "x" / "dataset.yaml"
    with pytest.raises(ValueError, match="no recordings: give recordings per split"):
        init_dataset(out, map_path=ortho)
    with pytest.raises(ValueError, match="split 'holdout': no recordings given"):
        init_dataset(out, map_path=ortho, splits={"train": [run], "holdout": []})
    with pytest.raises(FileNotFoundError, match=r"bags/nope: recording of split 'train' not found"):
        init_dataset(out, map_path=ortho, splits={"train": [farm / "bags" / "nope"]})
    with pytest.raises(FileNotFoundError, match=r"nowhere.tif: map not found"):
        init_dataset(out, map_path=farm / "nowhere.tif", splits={"train": [run]})
    with pytest.raises(ValueError, match=r"day1/run is given twice \(splits 'train' and 'unseen_test'\)"):
        init_dataset(out, map_path=ortho, splits={"train": [run], "unseen_test": [run]})
    with pytest.raises(FileNotFoundError, match=r"no source config 'husky' in .*known: default"):
        init_dataset(out, map_path=ortho, source="husky", sources_dir=SOURCES, splits={"train": [run]})
    (farm / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty: no recordings found in this folder \(looked for ROS bags"):
        init_dataset(out, map_path=ortho, folder=farm / "empty")
    assert not out.exists()


def test_recording_names():
    assert recording_name("bags/test1.bag") == "test1"
    assert recording_name("bags/run 1/") == "run_1"
    assert recording_name("x.mcap") == "x"
    assert recording_name("scene.2023-09-14") == "scene.2023-09-14"

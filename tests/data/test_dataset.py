"""The dataset manifest loader (bevpf_core.data.dataset): schema and file errors name the manifest,
the recording and the field (builders in `tests/datasets.py`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bevpf_core.data.dataset import DATASET_NAME, DatasetError, load_dataset, manifest_file
from tests.datasets import PIX4D, copy_map, rec, write_manifest, write_recording

# ---------------------------------------------------------------------------------------------- tests


@pytest.fixture
def farm(tmp_path, real_data_dir) -> Path:
    """A folder with the Pix4D map and two bags (no manifest yet)."""
    copy_map(real_data_dir, PIX4D, tmp_path)
    write_recording(tmp_path / "bags" / "run1", n=6)
    write_recording(tmp_path / "bags" / "run2", n=6)
    return tmp_path


def test_a_valid_manifest_loads_with_paths_relative_to_it(farm):
    path = write_manifest(
        farm,
        {"farm": Path(PIX4D).name},
        [rec("run1", "bags/run1", frames="0:4"), rec("run2", "bags/run2", "unseen_test", time_range_s=[0.0, 0.5])],
    )
    dataset = load_dataset(farm)  # a folder means its dataset.yaml
    assert dataset.path == path.resolve()
    assert dataset.recording_path(dataset.recording("run2")) == farm.resolve() / "bags" / "run2"
    assert dataset.splits() == ["train", "unseen_test"]
    log = dataset.open_recording(dataset.recording("run2"), None)
    assert dataset.frame_range(dataset.recording("run2"), log) == (0, 3)  # 0, 0.2, 0.4 s


def test_a_dataset_path_is_the_manifest_or_the_folder_holding_it(tmp_path):
    assert manifest_file(tmp_path / "farm" / "dataset.yaml") == tmp_path / "farm" / DATASET_NAME
    assert manifest_file(str(tmp_path / "farm" / "other.yml")) == tmp_path / "farm" / "other.yml"
    assert manifest_file(tmp_path) == tmp_path / DATASET_NAME  # an existing folder
    assert manifest_file(tmp_path / "new") == tmp_path / "new" / DATASET_NAME  # a folder not written yet
    (tmp_path / "odd.yaml").mkdir()
    assert manifest_file(tmp_path / "odd.yaml") == tmp_path / "odd.yaml" / DATASET_NAME  # a folder, by what it is


def test_no_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match=rf"{tmp_path / DATASET_NAME}: no dataset manifest there"):
        load_dataset(tmp_path)
    (tmp_path / "ortho.tif").write_bytes(b"II*\x00")  # a file that is not a manifest by its name
    with pytest.raises(DatasetError, match=r"ortho.tif: a dataset is a manifest named \*.yaml or \*.yml"):
        load_dataset(tmp_path / "ortho.tif")


def test_a_missing_recording_and_map_name_the_manifest_recording_and_field(farm):
    path = write_manifest(farm, {"farm": "nowhere.tif"}, [rec("run1", "bags/run1"), rec("lost", "bags/lost")])
    with pytest.raises(DatasetError) as err:
        load_dataset(path)
    text = str(err.value)
    assert f"{path.resolve()}: recording 'lost', field 'path': " in text and "bags/lost not found" in text
    assert f"{path.resolve()}: map 'farm', field 'path': " in text and "nowhere.tif not found" in text
    assert "'run1'" not in text


def test_an_unknown_map_key_lists_the_known_ones(farm):
    path = write_manifest(farm, {"farm": Path(PIX4D).name}, [rec("run1", "bags/run1", map="ranch")])
    with pytest.raises(DatasetError, match=r"recording 'run1', field 'map': no map 'ranch' in 'maps' \(known: farm\)"):
        load_dataset(path)


def test_duplicate_names_are_an_error(farm):
    path = write_manifest(farm, {"farm": Path(PIX4D).name}, [rec("run", "bags/run1"), rec("run", "bags/run2")])
    with pytest.raises(DatasetError, match=r"recording 'run', field 'name': the name is used twice"):
        load_dataset(path)


def test_unknown_and_missing_fields_name_the_recording(farm):
    path = write_manifest(farm, {"farm": Path(PIX4D).name}, [rec("run1", "bags/run1", speed=3)])
    with pytest.raises(DatasetError, match=rf"{path.resolve()}: recording 'run1': unknown field 'speed'"):
        load_dataset(path)
    path = write_manifest(farm, {"farm": Path(PIX4D).name}, [{"name": "run1", "path": "bags/run1", "map": "farm"}])
    with pytest.raises(DatasetError, match=r"recording 'run1': missing field 'split'"):
        load_dataset(path)
    path = write_manifest(farm, {"farm": Path(PIX4D).name}, [rec("run1", "bags/run1", frames="9:3")])
    with pytest.raises(DatasetError, match=r"recording 'run1': field 'frames'.*expected 0 ≤ A < B"):
        load_dataset(path)


def test_a_split_with_no_recordings_names_the_manifest(farm):
    dataset = load_dataset(write_manifest(farm, {"farm": Path(PIX4D).name}, [rec("run1", "bags/run1")]))
    with pytest.raises(DatasetError, match=r"dataset.yaml: split\(s\) 'unseen_test' have no recordings \(its splits: train\)"):
        dataset.select(["unseen_test"])


def test_an_unknown_named_source_config_lists_the_known_ones(farm):
    dataset = load_dataset(write_manifest(farm, {"farm": Path(PIX4D).name}, [rec("run1", "bags/run1", source="husky")]))
    sources = Path(__file__).resolve().parents[2] / "configs" / "sources"
    with pytest.raises(DatasetError, match=r"recording 'run1', field 'source': no source config 'husky' in .*known: default"):
        dataset.source_config(dataset.recording("run1"), sources)

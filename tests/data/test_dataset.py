"""The dataset manifest loader (bevpf_core.data.dataset): schema and file errors name the manifest,
the recording and the field. Also the small builders the dataset tests share (`write_recording`,
`write_manifest`, `copy_map`): real mcap / ROS 1 bags written by `write_bag`, real GeoTIFFs from
`../shared/data/real` (rio-tiler's Pix4D orthophoto, UTM 50S; DeepForest's savanna tile, EPSG:3395)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from bevpf_core.data import Frame, FrameList, write_bag
from bevpf_core.data.dataset import DATASET_NAME, DatasetError, load_dataset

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


def test_no_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match=rf"{tmp_path / DATASET_NAME}: no dataset manifest there"):
        load_dataset(tmp_path)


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

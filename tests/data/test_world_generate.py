"""End to end: `generate_world` / `bevpf world generate` write a deterministic, readable world."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from app import cli
from bevpf_core.data.bag_files import read_sidecar
from bevpf_core.data.frame import Log
from bevpf_core.data.rosbag_reader import BagLog
from bevpf_core.data.world.assets import build_assets
from bevpf_core.data.world.generate import (
    WORLD_RECORD_NAME,
    RouteLog,
    generate_world,
    load_world_record,
    route_sensors,
)
from bevpf_core.data.world.presets import preset
from bevpf_core.data.world.routes import plan_routes
from bevpf_core.geo import GeoMap

SEED = 7


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """The `small` world generated twice: in-process (library, 1 worker) and by the CLI (2 workers)."""
    a = tmp_path_factory.mktemp("world_a")
    b = tmp_path_factory.mktemp("world_b")
    manifest = generate_world("small", SEED, a, workers=1, progress=False)
    rc = cli.main(["world", "generate", "--preset", "small", "--seed", str(SEED), "--out", str(b), "--quiet"])
    assert rc == 0
    return manifest, a, b


@pytest.mark.slow
def test_two_generations_are_identical(worlds):
    manifest, a, b = worlds
    text_a = (a / WORLD_RECORD_NAME).read_text()
    assert text_a == (b / WORLD_RECORD_NAME).read_text()
    assert load_world_record(b) == manifest
    hashes = [r.frames_sha256 for r in manifest.routes]
    assert len(set(hashes)) == len(hashes) and all(len(h) == 64 for h in hashes)
    # The orthophotos are the same pixels too.
    img_a = GeoMap.open(a / manifest.map.path).full_raster()[0]
    np.testing.assert_array_equal(img_a, GeoMap.open(b / manifest.map.path).full_raster()[0])


@pytest.mark.slow
def test_manifest_describes_the_world(worlds):
    manifest, a, _ = worlds
    config = preset("small")
    assert manifest.name == "small" and manifest.seed == SEED and manifest.config == config
    assert manifest.epsg == 32617 == manifest.map.epsg
    splits = [r.split for r in manifest.routes]
    assert splits.count("train") == config.drive.num_train
    assert splits.count("seen_test") == config.drive.num_seen_test
    assert splits.count("unseen_test") == config.drive.num_unseen_test
    for r in manifest.routes:
        assert (a / r.bag).is_dir()
        assert r.frames == pytest.approx(r.duration_s * config.camera.rate_hz, abs=1.0)
        assert 0.05 <= r.dead_reckoning_drift_frac <= config.odometry.drift_frac[1]
        assert 0.0 <= r.canopy_frac <= 1.0
        sidecar = read_sidecar(a / r.bag)
        assert sidecar["split"] == r.split and sidecar["route"] == r.name and sidecar["utm_epsg"] == 32617
        assert ((a / r.bag).parent / sidecar["map_path"]).resolve() == (a / manifest.map.path).resolve()
    assert 0.0 < manifest.canopy_trail_frac < 1.0
    assert sum(manifest.trails_by_region.values()) == manifest.trail_count
    assert manifest.camera.width_px == config.camera.width_px
    raw = yaml.safe_load((a / WORLD_RECORD_NAME).read_text())
    assert raw["routes"][0]["bag"] == "bags/route_00"  # paths relative to the manifest


@pytest.mark.slow
def test_orthophoto_is_a_utm_geotiff(worlds):
    manifest, a, _ = worlds
    raster = GeoMap.open(a / manifest.map.path)
    assert raster.epsg == 32617
    assert raster.res_m_per_px == pytest.approx(0.3)
    west, _, _, north = raster.bounds_utm
    assert (west, north) == (603000.0, 4479000.0)
    image, valid = raster.full_raster()
    assert image.shape == (1000, 1000, 3) and valid.all()


@pytest.mark.slow
def test_bags_read_back_as_the_rendered_frames(worlds):
    manifest, a, _ = worlds
    entry = manifest.routes_in("unseen_test")[0]
    config = preset("small")
    assets = build_assets(config, SEED)
    route = next(
        r for r in plan_routes(assets.world.trails, config.drive, config.camera.rate_hz, SEED) if r.name == entry.name
    )
    log = RouteLog(assets, route, route_sensors(assets.world, route), entry.start_time_s)
    with BagLog.open(a / entry.bag) as bag:
        assert len(bag) == entry.frames == len(log)
        np.testing.assert_allclose(bag.timestamps_s, log.timestamps_s, atol=1e-6)
        for i in (0, len(bag) // 2, len(bag) - 1):
            got, want = bag[i], log[i]
            np.testing.assert_allclose(got.gt_pose_utm, want.gt_pose_utm, atol=1e-6)
            np.testing.assert_allclose(got.odom_pose, want.odom_pose, atol=1e-6)
            np.testing.assert_allclose(got.gps.xy_utm, want.gps.xy_utm, atol=1e-3)
            np.testing.assert_allclose(got.K, want.K)
            np.testing.assert_allclose(got.T_robot_camera, want.T_robot_camera, atol=1e-9)
            np.testing.assert_allclose(got.depth_m, want.depth_m, atol=6e-4)  # millimetres in the bag
            assert np.abs(got.rgb.astype(int) - want.rgb.astype(int)).mean() < 4.0  # JPEG
    # The GPS is a few metres off the truth.
    sensors = route_sensors(assets.world, route)
    gps_err = np.linalg.norm(sensors.gps_xy_utm - assets.world.to_utm(route.pose_local)[:, :2], axis=1)
    assert 0.5 < gps_err.mean() < 3.0 * np.sqrt(np.trace(sensors.gps_cov_xy_m2))


@pytest.mark.slow
def test_contact_sheet_is_written(worlds):
    manifest, a, _ = worlds
    image = cv2.imread(str(a / manifest.contact_sheet))
    assert image is not None and image.shape == (1100, 2200, 3)
    assert image.std() > 20  # not blank


def test_refuses_to_overwrite_a_world_without_being_asked(tmp_path):
    (tmp_path / WORLD_RECORD_NAME).write_text("x")
    with pytest.raises(FileExistsError, match="already holds a world"):
        generate_world("small", 0, tmp_path, workers=1, progress=False)
    assert cli.main(["world", "generate", "--preset", "small", "--out", str(tmp_path), "--quiet"]) == 2


def test_load_world_record_names_the_file_on_bad_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="no world record"):
        load_world_record(tmp_path)
    (tmp_path / WORLD_RECORD_NAME).write_text("format_version: 1\nname: x\n")
    with pytest.raises(ValueError, match=f"{WORLD_RECORD_NAME}: not a valid world record"):
        load_world_record(tmp_path)


def test_a_world_is_a_dataset(worlds):
    record, a, b = worlds
    from bevpf_core.data.dataset import DATASET_NAME, load_dataset

    assert (a / DATASET_NAME).read_text() == (b / DATASET_NAME).read_text()
    dataset = load_dataset(a)
    assert dataset.spec.provenance == WORLD_RECORD_NAME
    assert dataset.names() == [r.name for r in record.routes]
    assert [r.split for r in dataset.recordings] == [r.split for r in record.routes]
    assert dataset.map_path("aerial") == (a / record.map.path).resolve()
    raw = yaml.safe_load((a / DATASET_NAME).read_text())
    assert raw["recordings"][0]["path"] == "bags/route_00" and raw["recordings"][0]["source"] == "default"
    (a / WORLD_RECORD_NAME).rename(a / "elsewhere.yaml")  # readers never need the provenance
    try:
        assert load_dataset(a).names() == dataset.names()
    finally:
        (a / "elsewhere.yaml").rename(a / WORLD_RECORD_NAME)


def test_route_log_is_random_access_and_checks_its_range():
    config = preset("small")
    assets = build_assets(config, 1)
    route = plan_routes(assets.world.trails, config.drive, config.camera.rate_hz, 1)[0]
    from bevpf_core.data.world.render import Camera

    renderer = assets.renderer(Camera.of(config.camera, 24, 18))
    log = RouteLog(assets, route, route_sensors(assets.world, route), 100.0, {"split": "train"}, renderer)
    later = log[5]
    first = log[0]
    np.testing.assert_array_equal(log[5].rgb, later.rgb)  # same frame whatever came before
    assert first.timestamp_s == 100.0 and log.metadata == {"split": "train"}
    assert isinstance(log, Log)
    assert log[-1].index == len(log) - 1
    with pytest.raises(IndexError, match="out of range"):
        log[len(log)]

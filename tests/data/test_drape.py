"""`bevpf world drape`: ground RGB-D drives rendered from real aerial photos, written as a dataset.

The photos are small windows of the real orthophotos in ../shared/data/real/orthophotos (NAIP imagery
via cwru-greener-pastures/greener_pastures_worlds and gtri/scrimmage; see that folder's README),
cut with rasterio and written to tmp_path so every test stays fast.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
import yaml
from rasterio.transform import Affine
from rasterio.windows import Window

from app import cli
from bevpf_core.config.schema import SourceConfig
from bevpf_core.data.dataset import load_dataset
from bevpf_core.data.drape import (
    Appearance,
    DrapeRenderer,
    HeightModel,
    drape_world,
    estimate_heights,
    load_photo,
    split_counts,
)
from bevpf_core.data.loginfo import open_log
from bevpf_core.data.world.presets import CameraConfig, OdometryConfig
from bevpf_core.data.world.render import Camera
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geo.utm import latlon_to_utm
from tests.datasets import crop_geotiff

REAL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real" / "orthophotos"
BLACKSBURG = REAL / "blacksburg_farm_utm17n_0.85m.tif"
HEIGHTMAP = REAL / "blacksburg_farm_heightmap_utm17n.tif"
SHENANDOAH = REAL / "shenandoah_farm_wgs84.png"
MCMILLAN = REAL / "mcmillan_airfield_naip2016.jpg"
SMALL_CAMERA = CameraConfig(width_px=64, height_px=48)
SHORT_ROUTE_ODOMETRY = OdometryConfig(drift_frac=(0.0, 0.5))  # 45 m routes cannot drift the default 5 %


pytestmark = pytest.mark.skipif(not BLACKSBURG.is_file(), reason="real orthophotos not present")


@pytest.fixture(scope="module")
def farm_crop(tmp_path_factory) -> Path:
    """300 × 300 px (254 m) of the Blacksburg farm: pasture, a tree line and farm buildings (EPSG:26917)."""
    return crop_geotiff(BLACKSBURG, tmp_path_factory.mktemp("photo") / "farm.tif", 560, 380, 300)


def _drape(photo: Path, out: Path, seed: int = 3, **kwargs):
    args = {
        "routes": 3,
        "route_length_m": 45.0,
        "seed": seed,
        "workers": 1,
        "camera": SMALL_CAMERA,
        "odometry": SHORT_ROUTE_ODOMETRY,
        "progress": False,
    }
    args.update(kwargs)
    return drape_world(photo, out, **args)


@pytest.fixture(scope="module")
def farm_dataset(farm_crop, tmp_path_factory):
    out = tmp_path_factory.mktemp("drape") / "farm"
    return _drape(farm_crop, out), out


# ---------------------------------------------------------------------------------------- dataset


def test_dataset_loads_and_bags_read_back(farm_dataset):
    result, out = farm_dataset
    dataset = load_dataset(out)
    assert dataset.spec.provenance == "world.yaml"
    assert set(dataset.spec.maps) == {"map"} and dataset.map_path("map") == out / "map.tif"
    assert dataset.splits() == ["train", "seen_test", "unseen_test"]
    geomap = GeoMap.open(out / "map.tif")
    assert geomap.epsg == 32617  # NAD83 / UTM 17N in, WGS 84 UTM 17N out
    cam = Camera.of(SMALL_CAMERA)
    for rec, stats in zip(dataset.recordings, result.stats, strict=True):
        log = open_log(dataset.recording_path(rec), SourceConfig())
        assert len(log) == stats.frames > 10
        assert log.metadata["split"] == rec.split and log.metadata["map_path"] == "../map.tif"
        assert log.metadata["utm_epsg"] == 32617
        frames = [log[i] for i in (0, len(log) // 2, len(log) - 1)]
        for f in frames:
            assert f.rgb.shape == (48, 64, 3) and f.depth_m.shape == (48, 64)
            np.testing.assert_allclose(f.K, cam.K, atol=1e-9)
            np.testing.assert_allclose(f.T_robot_camera, cam.T_robot_camera, atol=1e-6)
            valid = f.depth_m > 0
            assert 0.3 < valid.mean() < 0.95  # ground below, sky above
            assert f.depth_m.max() <= 60.0 + 1e-3
            col, row = geomap.utm_to_pixel(f.gt_pose_utm[:2])
            margin_px = result.margin_m / geomap.res_m_per_px
            assert margin_px - 3 <= col <= geomap.shape[1] - margin_px + 3
            assert margin_px - 3 <= row <= geomap.shape[0] - margin_px + 3
            assert np.linalg.norm(f.gps.xy_utm - f.gt_pose_utm[:2]) < 20.0
        np.testing.assert_allclose(frames[0].odom_pose, 0.0, atol=1e-9)
    world = yaml.safe_load((out / "world.yaml").read_text())
    assert world["input"]["map_sha256"] and len(world["routes"]) == 3
    assert (out / "contact_sheet.png").stat().st_size > 10_000


def test_routes_keep_to_their_regions_and_open_ground(farm_dataset):
    result, _ = farm_dataset
    geomap = result.geomap
    for route in result.routes:
        speed = np.linalg.norm(np.diff(route.pose_local[:, :2], axis=0), axis=1) * 3.0
        assert speed.max() < 2.5 * 1.15 + 0.1
        col, row = geomap.local_to_pixel(route.pose_local[:, :2]).T.astype(int)
        assert result.heights.object_m[row, col].max() < 0.4  # never drives into a raised object
    normal = np.array(yaml.safe_load((result.out_dir / "world.yaml").read_text())["regions"]["split_normal"])
    offset = yaml.safe_load((result.out_dir / "world.yaml").read_text())["regions"]["split_offset_m"]
    side = {r.split: r.pose_local[:, :2] @ normal - offset for r in result.routes}
    assert side["train"].max() < 0 and side["seen_test"].max() < 0  # train region
    assert side["unseen_test"].min() > 0  # the unseen region, which no train route enters


def test_same_seed_same_frames_other_seed_other_frames(farm_crop, farm_dataset, tmp_path):
    first, _ = farm_dataset
    again = _drape(farm_crop, tmp_path / "again")
    assert [s.frames_sha256 for s in again.stats] == [s.frames_sha256 for s in first.stats]
    other = _drape(farm_crop, tmp_path / "other", seed=4, routes=1)
    assert other.stats[0].frames_sha256 != first.stats[0].frames_sha256


def test_existing_dataset_needs_overwrite(farm_crop, farm_dataset):
    _, out = farm_dataset
    with pytest.raises(FileExistsError, match="overwrite"):
        _drape(farm_crop, out, routes=1)


def test_map_too_small_for_the_routes(farm_crop, tmp_path):
    with pytest.raises(ValueError, match="route-length-m"):
        _drape(farm_crop, tmp_path / "x", routes=2, route_length_m=5000.0)
    assert not (tmp_path / "x" / "dataset.yaml").exists()


def test_split_counts():
    assert split_counts(6) == {"train": 4, "seen_test": 1, "unseen_test": 1}
    assert split_counts(12) == {"train": 8, "seen_test": 2, "unseen_test": 2}
    assert split_counts(2) == {"train": 1, "seen_test": 0, "unseen_test": 1}
    with pytest.raises(ValueError):
        split_counts(0)


# ------------------------------------------------------------------------------------------ input


def test_world_file_without_crs_needs_crs(tmp_path):
    with rasterio.open(SHENANDOAH) as ds:
        rgb = np.moveaxis(ds.read([1, 2, 3], window=Window(0, 0, 200, 160)), 0, -1)
        t = ds.transform
    png = tmp_path / "farm.png"
    cv2.imwrite(str(png), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (tmp_path / "farm.pgw").write_text(f"{t.a!r}\n0\n0\n{t.e!r}\n{t.c + t.a / 2!r}\n{t.f + t.e / 2!r}\n")
    with pytest.raises(ValueError, match="--crs EPSG:4326"):
        load_photo(png)
    geomap, info = load_photo(png, crs="EPSG:4326")
    assert geomap.epsg == 32617 and info["kind"] == "world file"
    # 5.79e-6° is 0.51 m east-west and 0.64 m north-south there: 200 × 160 px ≈ 102 × 103 m.
    west, south, east, north = geomap.bounds_utm
    assert east - west == pytest.approx(200 * 0.508, rel=0.03)
    assert north - south == pytest.approx(160 * 0.643, rel=0.03)
    lat, lon = geomap.local_to_latlon(np.zeros(2))
    assert lat == pytest.approx(t.f + t.e * 80, abs=2e-5) and lon == pytest.approx(t.c + t.a * 100, abs=2e-5)


def test_plain_image_needs_res_and_anchor(tmp_path):
    img = cv2.imread(str(MCMILLAN))[1500:1700, 1200:1450]  # 250 × 200 px of oak savanna
    jpg = tmp_path / "savanna.png"  # a plain image (lossless, so the pixels can be compared)
    cv2.imwrite(str(jpg), img)
    with pytest.raises(ValueError, match="--res M .* --anchor"):
        load_photo(jpg)
    geomap, info = load_photo(jpg, res_m=0.6, anchor="35.718364,-120.768526")
    assert geomap.epsg == 32610 and info["kind"] == "anchored"
    assert geomap.shape == (200, 250) and geomap.res_m_per_px == pytest.approx(0.6)
    e, n, _ = latlon_to_utm(35.718364, -120.768526, epsg=32610)
    np.testing.assert_allclose(geomap.origin_utm, [e, n], atol=0.01)  # the anchor is the image centre
    geomap, _ = load_photo(jpg, res_m=0.6, anchor="35.718364,-120.768526@0,0")
    west, _, _, north = geomap.bounds_utm
    assert (west, north) == pytest.approx((float(e), float(n)), abs=0.01)  # or the given pixel
    assert np.array_equal(geomap.full_raster()[0], cv2.imread(str(jpg))[..., ::-1])  # the pixels as they are
    rc = cli.main(["world", "drape", "--map", str(jpg), "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 2 and not (tmp_path / "o").exists()


def test_fine_photo_is_downsampled_to_map_res(farm_crop):
    geomap, info = load_photo(farm_crop, map_res_m=2.0)
    assert info["native_res_m_per_px"] == pytest.approx(0.847, abs=0.01)
    assert geomap.res_m_per_px == pytest.approx(2.0, rel=0.02)
    native, _ = load_photo(farm_crop)
    assert native.res_m_per_px == pytest.approx(0.847, abs=0.01)  # coarser than 0.3: kept
    assert native.bounds_utm == pytest.approx(geomap.bounds_utm, abs=2.5)


def test_missing_photo_and_height(tmp_path, farm_crop):
    with pytest.raises(FileNotFoundError, match="nope.tif"):
        load_photo(tmp_path / "nope.tif")
    with pytest.raises(FileNotFoundError, match="chm.tif"):
        drape_world(farm_crop, tmp_path / "o", height_path=tmp_path / "chm.tif", progress=False)


# ---------------------------------------------------------------------------------------- heights


def test_photo_heights_raise_woods_not_pasture():
    geomap, _ = load_photo(BLACKSBURG)  # the whole photo: the cues are robust z-scores over it
    heights = estimate_heights(geomap, rng=np.random.default_rng(0))
    woods = heights.object_m[820:940, 800:920]  # the wooded creek, south-east
    pasture = heights.object_m[400:520, 380:500]  # the open pasture in the middle
    assert (woods > 2.0).mean() > 0.05
    assert (pasture > 2.0).mean() < 0.005
    assert 4.0 < woods.max() < 17.0  # tree heights within PhotoHeightConfig.tree_height_m (± crown detail)


def test_terrain_heightmap_and_chm(farm_crop, tmp_path):
    geomap, _ = load_photo(farm_crop)
    rng = np.random.default_rng(0)
    terrain = estimate_heights(geomap, height_path=HEIGHTMAP, height_kind="terrain", height_scale=0.25, rng=rng)
    with rasterio.open(HEIGHTMAP) as ds:
        grey = ds.read(1).astype(float)
    assert 0.5 < terrain.terrain_m.max() <= (grey.max() - grey.min()) * 0.25
    assert terrain.source == "photo+terrain" and terrain.object_m.max() > 2.0  # vegetation still from the photo
    # A CHM in another CRS (WGS 84 UTM 17N, 2 m): one 6 m block, the rest ground.
    west, _, _, north = geomap.bounds_utm
    chm = np.zeros((60, 60), np.float32)
    chm[20:30, 20:30] = 6.0
    path = tmp_path / "chm.tif"
    with rasterio.open(
        path, "w", driver="GTiff", width=60, height=60, count=1, dtype="float32", crs="EPSG:32617",
        transform=Affine(2.0, 0, west + 60, 0, -2.0, north - 60),
    ) as ds:
        ds.write(chm, 1)
    heights = estimate_heights(geomap, height_path=path, height_kind="chm", rng=rng)
    assert heights.source == "chm" and heights.terrain_m.max() == 0.0
    block = geomap.utm_to_pixel(np.array([west + 60 + 50, north - 60 - 50])).astype(int)
    assert heights.object_m[block[1], block[0]] == pytest.approx(6.0, abs=0.01)
    assert heights.object_m[5, 5] == 0.0
    area = (heights.object_m > 3.0).sum() * geomap.res_m_per_px**2
    assert area == pytest.approx(400.0, rel=0.15)
    with pytest.raises(ValueError, match="height_kind"):
        estimate_heights(geomap, height_path=path, height_kind="lidar", rng=rng)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------- render


def _flat_world(objects: np.ndarray | None = None, size: int = 400, res: float = 0.5) -> tuple[GeoMap, HeightModel]:
    rng = np.random.default_rng(1)
    image = rng.integers(60, 200, (size, size, 3), dtype=np.uint8)
    geomap = GeoMap(image, None, epsg=32617, west_utm=500_000.0, north_utm=4_400_000.0, res_m_per_px=res)
    zeros = np.zeros((size, size), np.float32)
    return geomap, HeightModel(zeros, zeros if objects is None else objects, zeros, "photo")


def test_flat_ground_depth_is_exact():
    geomap, heights = _flat_world()
    cam = Camera.of(CameraConfig())
    renderer = DrapeRenderer(geomap, heights, cam, Appearance())
    rgb, depth = renderer.render(np.array([3.0, -2.0, 0.7]))
    # z-depth of the ground plane: the optical-frame ray (x_n, y_n, 1) reaches z = 0 at t = −z_cam / d_z.
    T = renderer.camera_pose(np.array([3.0, -2.0, 0.7]))
    v, u = np.mgrid[0 : cam.height_px, 0 : cam.width_px]
    rays = np.stack([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], np.ones(u.shape)], -1)
    d_z = rays @ T[2, :3]
    with np.errstate(divide="ignore"):
        expected = np.where(d_z < 0, -T[2, 3] / d_z, np.inf)
    expected = np.where(expected <= cam.max_depth_m, expected, 0.0)
    inside = (expected > 0) & (expected < 55)
    np.testing.assert_allclose(depth[inside], expected[inside], rtol=0.01)
    assert np.all(depth[expected == 0] == 0) or np.mean(depth[expected == 0] > 0) < 0.01
    assert rgb[0].mean(axis=0)[2] > rgb[0].mean(axis=0)[0]  # sky at the top: blue
    assert T[2, 3] == pytest.approx(1.5 * np.cos(np.radians(0)), abs=1e-9)


def test_raised_object_stands_in_front_and_shows_lit_and_shaded_sides():
    objects = np.zeros((400, 400), np.float32)
    objects[150:170, 220:240] = 8.0  # a 10 m × 10 m block, 8 m high, 15–25 m east of the centre
    geomap, heights = _flat_world(objects)
    cam = Camera.of(CameraConfig())
    sun_east = Appearance(sun_azimuth_rad=np.pi, sun_elevation_rad=0.5, noise_std=0.0)  # sun in the west
    renderer = DrapeRenderer(geomap, heights, cam, sun_east)
    rgb, depth = renderer.render(np.array([0.0, 15.0, 0.0]))  # heading east, towards the block's west face
    centre = depth[cam.height_px // 2 - 10, cam.width_px // 2]
    assert centre == pytest.approx(10.0 - 0.4, abs=0.6)  # the west face at x = 10 m; camera 0.4 m ahead
    lit = rgb[cam.height_px // 2 - 10, cam.width_px // 2 - 5 : cam.width_px // 2 + 5].mean()
    shaded = DrapeRenderer(geomap, heights, cam, Appearance(sun_azimuth_rad=0.0, sun_elevation_rad=0.5, noise_std=0.0))
    rgb2, _ = shaded.render(np.array([0.0, 15.0, 0.0]))
    dark = rgb2[cam.height_px // 2 - 10, cam.width_px // 2 - 5 : cam.width_px // 2 + 5].mean()
    assert lit > 1.2 * dark  # the face towards the sun is brighter than the same face away from it


def test_appearance_changes_colour_not_geometry():
    geomap, heights = _flat_world()
    cam = Camera.of(SMALL_CAMERA)
    a = DrapeRenderer(geomap, heights, cam, Appearance())
    b = a.with_appearance(Appearance.draw(np.random.default_rng(5)))
    rgb_a, depth_a = a.render(np.array([1.0, 1.0, 2.0]))
    rgb_b, depth_b = b.render(np.array([1.0, 1.0, 2.0]))
    np.testing.assert_array_equal(depth_a, depth_b)
    assert np.abs(rgb_a.astype(int) - rgb_b.astype(int)).mean() > 5

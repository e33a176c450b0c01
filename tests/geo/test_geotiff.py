"""GeoTIFF reading, writing, reprojection and the reprojection cache (synthetic files written here,
plus a copy of DeepForest's real Mercator tile for the cache; see ../shared/data/real/README.md)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.enums import ColorInterp
from rasterio.transform import Affine

from bevpf_core.geo import GeoMap, save_geotiff

EPSG_19N = 32619
WEST, NORTH = 326_000.0, 4_694_000.0  # UTM 19N, near Boston


def from_origin(west: float, north: float, xres: float, yres: float) -> Affine:
    """North-up geotransform (rasterio's own `from_origin` warns about affine's `*` deprecation)."""
    return Affine(xres, 0.0, west, 0.0, -yres, north)


def _write_raw(path: Path, bands: np.ndarray, *, crs, transform, **profile) -> Path:
    """Write (C, H, W) bands with rasterio directly (for inputs save_geotiff would refuse to make)."""
    count, height, width = bands.shape
    with rasterio.open(
        path, "w", driver="GTiff", width=width, height=height, count=count, dtype=bands.dtype,
        crs=crs, transform=transform, **profile,
    ) as dst:
        dst.write(bands)
    return path


def _pattern(height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 whose pixels encode their own (col, row): R, G low bytes, B the high nibbles."""
    rows, cols = np.mgrid[0:height, 0:width]
    return np.stack([cols & 255, rows & 255, (cols >> 8) | ((rows >> 8) << 4)], axis=-1).astype(np.uint8)


# ---------------------------------------------------------------------------------------- save_geotiff


def test_save_geotiff_writes_tiled_deflate_rgba_that_reads_back_exactly(tmp_path):
    image = _pattern(300, 400)
    valid = np.ones((300, 400), dtype=bool)
    valid[:20, :] = False
    valid[100:110, 200:260] = False
    path = save_geotiff(tmp_path / "ortho.tif", image, valid, EPSG_19N, WEST, NORTH, 0.3)

    with rasterio.open(path) as ds:
        assert ds.crs.to_epsg() == EPSG_19N
        assert ds.count == 4
        assert ds.colorinterp == (ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha)
        assert ds.profile["tiled"] and ds.profile["compress"].lower() == "deflate"
        assert ds.transform.almost_equals(from_origin(WEST, NORTH, 0.3, 0.3))
        np.testing.assert_array_equal(ds.dataset_mask() > 0, valid)

    geomap = GeoMap.open(path)
    assert not geomap.source.reprojected and geomap.source.cache_path is None
    np.testing.assert_array_equal(geomap.full_raster()[1], valid)
    np.testing.assert_array_equal(geomap.full_raster()[0][valid], image[valid])
    assert not geomap.full_raster()[0][~valid].any()  # invalid pixels are zeroed
    assert geomap.bounds_utm == (WEST, NORTH - 300 * 0.3, WEST + 400 * 0.3, NORTH)


def test_save_geotiff_without_mask_writes_rgb_all_valid(tmp_path):
    image = _pattern(64, 48)
    path = save_geotiff(tmp_path / "rgb.tif", image, None, 32750, 297_000.0, 9_050_000.0, 0.5)
    with rasterio.open(path) as ds:
        assert ds.count == 3
    geomap = GeoMap.open(path)
    assert geomap.full_raster()[1].all() and geomap.zone == "50S"
    np.testing.assert_array_equal(geomap.full_raster()[0], image)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"epsg": 3857}, "not a WGS 84 UTM zone"),
        ({"image": np.zeros((8, 8, 3), dtype=np.float32)}, r"\(H, W, 3\) uint8"),
        ({"image": np.zeros((8, 8), dtype=np.uint8)}, r"\(H, W, 3\) uint8"),
        ({"valid": np.ones((8, 9), dtype=bool)}, "valid must be"),
        ({"res_m_per_px": 0.0}, "res_m_per_px must be positive"),
    ],
)
def test_save_geotiff_rejects_bad_input(tmp_path, kwargs, match):
    args = {"image": np.zeros((8, 8, 3), np.uint8), "valid": None, "epsg": EPSG_19N,
            "west_utm": WEST, "north_utm": NORTH, "res_m_per_px": 0.3} | kwargs
    with pytest.raises(ValueError, match=match):
        save_geotiff(tmp_path / "bad.tif", **args)


# --------------------------------------------------------------------------------------- bad inputs


def test_geotiff_without_crs_gives_a_clear_error(tmp_path):
    path = _write_raw(tmp_path / "no_crs.tif", np.zeros((3, 16, 16), np.uint8), crs=None,
                      transform=from_origin(WEST, NORTH, 0.3, 0.3))
    with pytest.raises(ValueError, match="has no CRS") as info:
        GeoMap.open(path)
    assert str(path) in str(info.value)
    assert "gdal_edit" in str(info.value) and "EPSG" in str(info.value)


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.tif"):
        GeoMap.open(tmp_path / "nowhere.tif")


def test_non_raster_file_names_the_file(tmp_path):
    path = tmp_path / "notes.tif"
    path.write_text("not an image\n")
    with pytest.raises(ValueError, match=r"notes\.tif is not a readable raster"):
        GeoMap.open(path)


def test_directory_is_refused(tmp_path):
    with pytest.raises(ValueError, match="is not a file"):
        GeoMap.open(tmp_path)


def test_two_band_image_that_is_not_grey_alpha_is_refused(tmp_path):
    path = _write_raw(tmp_path / "two.tif", np.zeros((2, 16, 16), np.uint8), crs=f"EPSG:{EPSG_19N}",
                      transform=from_origin(WEST, NORTH, 0.3, 0.3))
    with rasterio.open(path, "r+") as ds:
        ds.colorinterp = [ColorInterp.red, ColorInterp.green]
    with pytest.raises(ValueError, match=r"two\.tif has 2 band\(s\)"):
        GeoMap.open(path)


def test_paletted_image_is_refused_with_the_fix(tmp_path):
    path = _write_raw(tmp_path / "pal.tif", np.zeros((1, 16, 16), np.uint8), crs=f"EPSG:{EPSG_19N}",
                      transform=from_origin(WEST, NORTH, 0.3, 0.3), photometric="palette")
    with rasterio.open(path, "r+") as ds:
        ds.write_colormap(1, {0: (10, 20, 30, 255), 1: (200, 0, 0, 255)})
    with pytest.raises(ValueError, match=r"pal\.tif is a paletted image.*-expand rgb"):
        GeoMap.open(path)


def test_16_bit_image_is_refused(tmp_path):
    path = _write_raw(tmp_path / "u16.tif", np.zeros((3, 16, 16), np.uint16), crs=f"EPSG:{EPSG_19N}",
                      transform=from_origin(WEST, NORTH, 0.3, 0.3))
    with pytest.raises(ValueError, match=r"u16\.tif has bands of type \['uint16'\]"):
        GeoMap.open(path)


def test_bad_resolution_argument_is_refused(tmp_path):
    path = save_geotiff(tmp_path / "m.tif", _pattern(8, 8), None, EPSG_19N, WEST, NORTH, 0.3)
    with pytest.raises(ValueError, match="res_m_per_px must be positive"):
        GeoMap.open(path, res_m_per_px=-1.0)


# ---------------------------------------------------------------------------------- band layouts


def test_grey_with_nodata_is_replicated_to_rgb_and_nodata_is_invalid(tmp_path):
    grey = np.arange(20 * 30, dtype=np.uint32).reshape(1, 20, 30) % 250 + 1
    grey = grey.astype(np.uint8)
    grey[0, :5, :7] = 0
    path = _write_raw(tmp_path / "grey.tif", grey, crs=f"EPSG:{EPSG_19N}",
                      transform=from_origin(WEST, NORTH, 0.5, 0.5), nodata=0)
    geomap = GeoMap.open(path)
    assert geomap.full_raster()[0].shape == (20, 30, 3)
    np.testing.assert_array_equal(geomap.full_raster()[0][..., 0], geomap.full_raster()[0][..., 2])
    np.testing.assert_array_equal(geomap.full_raster()[0][..., 1], grey[0])
    expected_valid = grey[0] != 0
    np.testing.assert_array_equal(geomap.full_raster()[1], expected_valid)
    assert geomap.full_raster()[1].sum() == 20 * 30 - 5 * 7


def test_grey_plus_alpha_is_read_as_grey_with_alpha_mask(tmp_path):
    bands = np.zeros((2, 10, 12), np.uint8)
    bands[0] = 77
    bands[1, 3:, :] = 255
    path = _write_raw(tmp_path / "ga.tif", bands, crs=f"EPSG:{EPSG_19N}",
                      transform=from_origin(WEST, NORTH, 0.5, 0.5))
    with rasterio.open(path, "r+") as ds:
        ds.colorinterp = [ColorInterp.gray, ColorInterp.alpha]
    geomap = GeoMap.open(path)
    assert geomap.full_raster()[1].sum() == 7 * 12 and not geomap.full_raster()[1][:3].any()
    assert (geomap.full_raster()[0][3:] == 77).all() and not geomap.full_raster()[0][:3].any()


def test_rgb_nodata_marks_only_pixels_where_every_band_is_nodata(tmp_path):
    bands = np.full((3, 8, 8), 100, np.uint8)
    bands[:, 0, 0] = 0  # all bands no-data: invalid
    bands[1, 1, 1] = 0  # one band 0: still a valid (dark green-less) pixel
    path = _write_raw(tmp_path / "nd.tif", bands, crs=f"EPSG:{EPSG_19N}",
                      transform=from_origin(WEST, NORTH, 0.5, 0.5), nodata=0)
    geomap = GeoMap.open(path)
    assert not geomap.full_raster()[1][0, 0] and geomap.full_raster()[1][1, 1] and geomap.full_raster()[1].sum() == 63


# ----------------------------------------------------------------------------- reprojected grids


def _blob_centroid_utm(geomap: GeoMap) -> np.ndarray:
    """UTM of the intensity-weighted centroid of the bright blob in `geomap` (blob on black)."""
    weight = geomap.full_raster()[0][..., 0].astype(np.float64)
    rows, cols = np.nonzero(weight > 0)
    w = weight[rows, cols]
    centre_cr = np.array([np.sum((cols + 0.5) * w), np.sum((rows + 0.5) * w)]) / w.sum()
    return geomap.pixel_to_utm(centre_cr)


@pytest.mark.parametrize(
    "transform",
    [
        Affine(0.2, 0.0, WEST, 0.0, -0.4, NORTH),  # non-square pixels
        Affine.translation(WEST, NORTH) @ Affine.rotation(20.0) @ Affine.scale(0.3, -0.3),  # rotated grid
        Affine(0.3, 0.0, WEST, 0.0, 0.3, NORTH - 60.0),  # south-up (row 0 south)
    ],
    ids=["non-square", "rotated", "south-up"],
)
def test_utm_grids_that_are_not_north_up_square_are_reprojected_in_place(tmp_path, transform):
    bands = np.zeros((3, 200, 200), np.uint8)
    bands[:, 120:126, 60:66] = 255  # a 6 × 6 px white blob centred at source pixel coords (63, 123)
    path = _write_raw(tmp_path / "grid.tif", bands, crs=f"EPSG:{EPSG_19N}", transform=transform)
    geomap = GeoMap.open(path, res_m_per_px=0.1, cache_dir=tmp_path / "cache")
    assert geomap.source.reprojected and geomap.epsg == EPSG_19N and geomap.res_m_per_px == 0.1
    expected = np.array(transform @ (63.0, 123.0))
    np.testing.assert_allclose(_blob_centroid_utm(geomap), expected, atol=0.1)  # within 1 px
    footprint_m2 = 200 * 200 * abs(transform.determinant)
    assert geomap.full_raster()[1].sum() * 0.1**2 == pytest.approx(footprint_m2, rel=0.02)


def test_utm_map_keeps_its_resolution_unless_one_is_asked_for(tmp_path):
    path = save_geotiff(tmp_path / "m.tif", _pattern(100, 80), None, EPSG_19N, WEST, NORTH, 0.5)
    for res in ("auto", None, 0.5):
        geomap = GeoMap.open(path, res_m_per_px=res, cache_dir=tmp_path / "cache")
        assert not geomap.source.reprojected and geomap.res_m_per_px == 0.5 and geomap.shape == (100, 80)
    resampled = GeoMap.open(path, res_m_per_px=0.25, cache_dir=tmp_path / "cache")
    assert resampled.source.reprojected and resampled.res_m_per_px == 0.25 and resampled.shape == (200, 160)
    assert resampled.bounds_utm == pytest.approx((WEST, NORTH - 50.0, WEST + 40.0, NORTH), abs=1e-6)
    assert resampled.full_raster()[1].all()


def test_non_utm_map_defaults_to_0_3_m_per_px_in_the_zone_of_its_centre(tmp_path):
    # A 100 m square in WGS 84 lat/lon near Boston: zone 19N.
    deg_per_px = 1e-5
    path = _write_raw(tmp_path / "ll.tif", np.full((3, 100, 100), 90, np.uint8), crs="EPSG:4326",
                      transform=from_origin(-71.15, 42.38, deg_per_px, deg_per_px))
    geomap = GeoMap.open(path, cache_dir=tmp_path / "cache")
    assert geomap.zone == "19N" and geomap.res_m_per_px == 0.3 and geomap.source.crs == "EPSG:4326"
    west, south, east, north = geomap.bounds_utm
    assert west % 0.3 == pytest.approx(0.0, abs=1e-6) or west % 0.3 == pytest.approx(0.3, abs=1e-6)
    # 0.001° of longitude at 42.37° N is 82.3 m, 0.001° of latitude 111.1 m.
    assert geomap.full_raster()[1].sum() * 0.09 == pytest.approx(82.3 * 111.1, rel=0.02)


# ------------------------------------------------------------------------------------------- cache


@pytest.fixture()
def mercator_copy(tmp_path, real_data_dir) -> Path:
    """A private copy of DeepForest's real EPSG:3395 tile (so the cache lands beside it, in tmp_path)."""
    source = real_data_dir / "deepforest" / "savanna_trail_epsg3395_0.1m.tif"
    return Path(shutil.copy2(source, tmp_path / "savanna.tif"))


def test_reprojection_is_cached_beside_the_input_and_reused(mercator_copy):
    first = GeoMap.open(mercator_copy, res_m_per_px=0.3)
    assert first.source.reprojected and not first.source.from_cache
    assert first.source.cache_path.parent == mercator_copy.parent / ".bevpf-cache"
    assert first.source.cache_path.is_file() and first.source.path == mercator_copy

    second = GeoMap.open(mercator_copy, res_m_per_px=0.3)
    assert second.source.from_cache and second.source.cache_path == first.source.cache_path
    np.testing.assert_array_equal(second.full_raster()[0], first.full_raster()[0])
    np.testing.assert_array_equal(second.full_raster()[1], first.full_raster()[1])
    assert second.bounds_utm == first.bounds_utm and second.epsg == first.epsg

    # Prove the second open reads the cache file: rewrite it with other pixels on the same grid.
    marked = np.full_like(first.full_raster()[0], 7)
    west, _, _, north = first.bounds_utm
    save_geotiff(first.source.cache_path, marked, first.full_raster()[1], first.epsg, west, north, 0.3)
    third = GeoMap.open(mercator_copy, res_m_per_px=0.3)
    assert third.source.from_cache and (third.full_raster()[0][third.full_raster()[1]] == 7).all()

    # Another resolution is another cache entry.
    other = GeoMap.open(mercator_copy, res_m_per_px=0.6)
    assert not other.source.from_cache and other.source.cache_path != first.source.cache_path

    # A changed source (new mtime) misses the cache and is reprojected again.
    stat = mercator_copy.stat()
    os.utime(mercator_copy, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    fresh = GeoMap.open(mercator_copy, res_m_per_px=0.3)
    assert not fresh.source.from_cache and fresh.source.cache_path != first.source.cache_path
    np.testing.assert_array_equal(fresh.full_raster()[0], first.full_raster()[0])


def test_corrupt_cache_file_is_ignored_and_rewritten(mercator_copy):
    first = GeoMap.open(mercator_copy, res_m_per_px=0.6)
    expected = first.full_raster()[0]
    first.close()
    first.source.cache_path.write_bytes(b"truncated")
    again = GeoMap.open(mercator_copy, res_m_per_px=0.6)
    assert not again.source.from_cache
    np.testing.assert_array_equal(again.full_raster()[0], expected)
    assert GeoMap.open(mercator_copy, res_m_per_px=0.6).source.from_cache


def test_unwritable_input_folder_falls_back_to_the_user_cache(tmp_path, mercator_copy, monkeypatch):
    # A plain file where the cache folder would go blocks it even for root (unlike a read-only mode).
    (mercator_copy.parent / ".bevpf-cache").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    geomap = GeoMap.open(mercator_copy, res_m_per_px=0.6)
    assert geomap.source.cache_path.parent == tmp_path / "xdg" / "bevpf" / "maps"
    assert geomap.source.cache_path.is_file()
    assert GeoMap.open(mercator_copy, res_m_per_px=0.6).source.from_cache


def test_explicit_unwritable_cache_dir_is_an_error(tmp_path, mercator_copy):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="cannot be created or written"):
        GeoMap.open(mercator_copy, res_m_per_px=0.6, cache_dir=blocker / "cache")

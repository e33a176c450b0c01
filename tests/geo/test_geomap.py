"""`GeoMap` on real orthophotos in three coordinate systems, its frames, and its crops.

Real data (../shared/data/real, see its README): DeepForest's `savanna_trail_epsg3395_0.1m.tif` (World
Mercator) and `river_epsg28992_0.25m.tif` (Dutch RD New), MIT; rio-tiler's
`pix4d_alpha_nodata_utm50s_0.35m.tif` (RGBA, UTM 50S), BSD-3-Clause.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from pyproj import Geod, Transformer

from bevpf_core.config.schema import MapConfig
from bevpf_core.geo import GeoMap, save_geotiff, utm_epsg_for

MERCATOR = ("deepforest", "savanna_trail_epsg3395_0.1m.tif")
RD_NEW = ("deepforest", "river_epsg28992_0.25m.tif")
PIX4D = ("rio-tiler", "pix4d_alpha_nodata_utm50s_0.35m.tif")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    """One reprojection cache for this module, so each real map is warped once (never beside the data)."""
    return tmp_path_factory.mktemp("map-cache")


def _open(real_data_dir: Path, name: tuple[str, str], cache_dir: Path, **kwargs) -> GeoMap:
    return GeoMap.open(real_data_dir.joinpath(*name), cache_dir=cache_dir, **kwargs)


def _source_centre_latlon(path: Path) -> tuple[float, float]:
    with rasterio.open(path) as ds:
        x, y = ds.transform @ (ds.width / 2, ds.height / 2)
        lon, lat = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True).transform(x, y)
    return lat, lon


def _source_corners_utm(path: Path, epsg: int) -> np.ndarray:
    """(4, 2) UTM of the source raster's four outer corners, by pyproj from the source CRS."""
    with rasterio.open(path) as ds:
        w, h = ds.width, ds.height
        corners = [ds.transform @ (c, r) for c, r in ((0, 0), (w, 0), (0, h), (w, h))]
        to_utm = Transformer.from_crs(ds.crs, f"EPSG:{epsg}", always_xy=True)
    return np.array([to_utm.transform(x, y) for x, y in corners])


def _geodesic_pixel_size_m(path: Path) -> tuple[float, float]:
    """Ground length (m) of one source pixel step in col and in row at the raster centre (WGS 84 geodesic)."""
    with rasterio.open(path) as ds:
        to_ll = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True)
        c, r = ds.width / 2, ds.height / 2
        (lon0, lat0), (lon1, lat1), (lon2, lat2) = (
            to_ll.transform(*(ds.transform @ p)) for p in ((c, r), (c + 1, r), (c, r + 1))
        )
    geod = Geod(ellps="WGS84")
    return geod.inv(lon0, lat0, lon1, lat1)[2], geod.inv(lon0, lat0, lon2, lat2)[2]


def _match_source_patches(path: Path, geomap: GeoMap, half_px: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Locate source patches in `geomap` by normalised cross-correlation (sub-pixel parabolic peak).

    Returns:
        (errors_px (4, 2): GeoMap UTM of the matched patch centre minus pyproj's UTM of the source pixel,
        in map pixels; scores (4,): the correlation peaks).
    """
    with rasterio.open(path) as ds:
        source = np.ascontiguousarray(np.moveaxis(ds.read([1, 2, 3]), 0, -1))
        to_utm = Transformer.from_crs(ds.crs, f"EPSG:{geomap.epsg}", always_xy=True)
        src_transform = ds.transform
    grey_src = cv2.cvtColor(source, cv2.COLOR_RGB2GRAY)
    grey_map = cv2.cvtColor(np.ascontiguousarray(geomap.full_raster()[0]), cv2.COLOR_RGB2GRAY)
    height, width = grey_src.shape
    errors, scores = [], []
    for c, r in ((width // 2, height // 2), (width // 4, height // 4), (3 * width // 4, height // 5),
                 (width // 5, 4 * height // 5)):
        template = grey_src[r - half_px : r + half_px + 1, c - half_px : c + half_px + 1]
        ncc = cv2.matchTemplate(grey_map, template, cv2.TM_CCOEFF_NORMED)
        _, score, _, (mx, my) = cv2.minMaxLoc(ncc)

        def vertex(a: float, b: float, d: float) -> float:  # offset of a parabola's peak through 3 samples
            return 0.5 * (a - d) / (a - 2 * b + d)

        col = mx + vertex(ncc[my, mx - 1], ncc[my, mx], ncc[my, mx + 1])
        row = my + vertex(ncc[my - 1, mx], ncc[my, mx], ncc[my + 1, mx])
        got_utm = geomap.pixel_to_utm([col + half_px + 0.5, row + half_px + 0.5])
        want_utm = np.array(to_utm.transform(*(src_transform @ (c + 0.5, r + 0.5))))
        errors.append((got_utm - want_utm) / geomap.res_m_per_px)
        scores.append(score)
    return np.array(errors), np.array(scores)


# -------------------------------------------------------------------------------- real orthophotos


def test_mercator_map_goes_to_zone_22s_at_0_3_m(real_data_dir, cache_dir):
    path = real_data_dir.joinpath(*MERCATOR)
    geomap = _open(real_data_dir, MERCATOR, cache_dir)  # "auto": non-UTM → 0.3 m/px
    assert geomap.epsg == 32722 and geomap.zone == "22S" and geomap.source.reprojected
    assert geomap.res_m_per_px == 0.3 and geomap.source.crs == "EPSG:3395"
    west, south, east, north = geomap.bounds_utm
    corners = _source_corners_utm(path, 32722)
    # The aligned output grid holds the whole source footprint, with at most ~1 px of margin.
    assert west <= corners[:, 0].min() < west + 0.3 and east - 0.3 < corners[:, 0].max() <= east
    assert south <= corners[:, 1].min() < south + 0.3 and north - 0.3 < corners[:, 1].max() <= north
    assert geomap.shape == (round((north - south) / 0.3), round((east - west) / 0.3))
    assert 0.97 < geomap.full_raster()[1].mean() < 1.0  # a sliver of padding: Mercator's grid is slightly rotated


def test_mercator_native_metric_resolution_is_0_096_not_0_1(real_data_dir, cache_dir):
    path = real_data_dir.joinpath(*MERCATOR)
    geomap = _open(real_data_dir, MERCATOR, cache_dir, res_m_per_px=None)
    assert geomap.res_m_per_px == pytest.approx(0.096, abs=0.002)
    # Independent check: the geodesic ground size of a source pixel at the centre.
    dx_m, dy_m = _geodesic_pixel_size_m(path)
    assert geomap.res_m_per_px == pytest.approx(np.sqrt(dx_m * dy_m), rel=0.005)


def test_rd_new_map_goes_to_the_zone_of_its_centre(real_data_dir, cache_dir):
    path = real_data_dir.joinpath(*RD_NEW)
    lat, lon = _source_centre_latlon(path)
    assert utm_epsg_for(lat, lon) == 32631  # 4.99° E: zone 31 (0°–6° E)
    geomap = _open(real_data_dir, RD_NEW, cache_dir, res_m_per_px=None)
    assert geomap.epsg == 32631 and geomap.zone == "31N" and geomap.source.crs == "EPSG:28992"
    assert geomap.res_m_per_px == pytest.approx(0.25, abs=0.001)  # RD New's scale error is < 1e-4 here
    res = geomap.res_m_per_px
    west, south, east, north = geomap.bounds_utm
    corners = _source_corners_utm(path, 32631)
    assert west <= corners[:, 0].min() < west + res and east - res < corners[:, 0].max() <= east
    assert south <= corners[:, 1].min() < south + res and north - res < corners[:, 1].max() <= north
    # The source's 250 m × 250 m square sits rotated (~1.9°) in the UTM grid: padding is invalid.
    assert geomap.full_raster()[1].sum() * res**2 == pytest.approx(250.0 * 250.0, rel=0.01)
    assert not geomap.full_raster()[1][0, 0] and not geomap.full_raster()[1][-1, -1]
    assert geomap.full_raster()[1][geomap.shape[0] // 2, geomap.shape[1] // 2]
    assert not geomap.full_raster()[0][~geomap.full_raster()[1]].any()


@pytest.mark.parametrize("name", [MERCATOR, RD_NEW], ids=["mercator", "rd-new"])
def test_reprojected_content_lands_where_pyproj_puts_the_source_pixels(real_data_dir, cache_dir, name):
    geomap = _open(real_data_dir, name, cache_dir, res_m_per_px=None)
    errors_px, scores = _match_source_patches(real_data_dir.joinpath(*name), geomap)
    assert (scores > 0.75).all(), scores  # each patch really was found
    assert np.abs(errors_px).max() < 1.0, errors_px


def test_utm_50s_rgba_map_is_used_as_is_with_alpha_as_mask(real_data_dir, cache_dir):
    path = real_data_dir.joinpath(*PIX4D)
    geomap = _open(real_data_dir, PIX4D, cache_dir)
    assert not geomap.source.reprojected and geomap.source.cache_path is None
    assert geomap.epsg == 32750 and geomap.zone == "50S"
    with rasterio.open(path) as ds:
        assert geomap.res_m_per_px == ds.transform.a == pytest.approx(0.35272)
        assert geomap.bounds_utm == tuple(ds.bounds)
        alpha = ds.read(4)
        rgb = np.moveaxis(ds.read([1, 2, 3]), 0, -1)
    assert geomap.shape == (758, 686)
    np.testing.assert_array_equal(geomap.full_raster()[1], alpha > 0)
    np.testing.assert_array_equal(geomap.full_raster()[0][geomap.full_raster()[1]], rgb[alpha > 0])
    assert not geomap.full_raster()[1][0, 0] and not geomap.full_raster()[1][-1, -1] and geomap.full_raster()[1][379, 343]
    assert geomap.full_raster()[1].mean() == pytest.approx(0.8756, abs=0.0005)
    # Southern hemisphere: false northing 10 000 km; the centre is at about 8.585° S, 115.161° E.
    lat, lon = geomap.local_to_latlon([0.0, 0.0])
    assert lat == pytest.approx(-8.5850, abs=2e-4) and lon == pytest.approx(115.1608, abs=2e-4)


def test_from_config_uses_path_resolution_and_cache(real_data_dir, cache_dir):
    config = MapConfig(path=real_data_dir.joinpath(*PIX4D), res_m_per_px=0.5, cache_dir=cache_dir)
    geomap = GeoMap.from_config(config)
    assert geomap.res_m_per_px == 0.5 and geomap.source.reprojected
    assert geomap.source.cache_path.parent == cache_dir
    with pytest.raises(ValueError, match="map.path is not set"):
        GeoMap.from_config(MapConfig())


# ------------------------------------------------------------------------------------------ frames


@pytest.fixture()
def synthetic_map() -> GeoMap:
    """A 500 × 600 px map in UTM 19N at 0.25 m/px whose pixels encode their own (col, row)."""
    rows, cols = np.mgrid[0:500, 0:600]
    image = np.stack([cols & 255, rows & 255, (cols >> 8) | ((rows >> 8) << 4)], axis=-1).astype(np.uint8)
    return GeoMap(image, None, epsg=32619, west_utm=326_000.0, north_utm=4_694_000.0, res_m_per_px=0.25)


def _decode_col_row(image: np.ndarray) -> np.ndarray:
    """(..., 3) pattern pixels → (..., 2) integer map (col, row)."""
    img = image.astype(np.int64)
    col = img[..., 0] | ((img[..., 2] & 15) << 8)
    row = img[..., 1] | ((img[..., 2] >> 4) << 8)
    return np.stack([col, row], axis=-1)


def test_pixel_corners_origin_and_bounds(synthetic_map):
    m = synthetic_map
    assert m.shape == (500, 600) and m.bounds_utm == (326_000.0, 4_693_875.0, 326_150.0, 4_694_000.0)
    np.testing.assert_array_equal(m.origin_utm, [326_075.0, 4_693_937.5])  # the centre of the bounds
    assert m.origin_utm.dtype == np.float64
    np.testing.assert_array_equal(m.pixel_to_utm([0.0, 0.0]), [326_000.0, 4_694_000.0])  # NW corner
    np.testing.assert_array_equal(m.pixel_to_utm([600.0, 500.0]), [326_150.0, 4_693_875.0])  # SE corner
    np.testing.assert_array_equal(m.pixel_to_utm([0.5, 0.5]), [326_000.125, 4_693_999.875])  # (0, 0)'s centre
    np.testing.assert_array_equal(m.pixel_to_local([300.0, 250.0]), [0.0, 0.0])
    np.testing.assert_array_equal(m.pixel_to_local([301.0, 250.0]), [0.25, 0.0])  # +col → east
    np.testing.assert_array_equal(m.pixel_to_local([300.0, 251.0]), [0.0, -0.25])  # +row → south
    np.testing.assert_allclose(m.T_local_pixel @ [1.0, 2.0, 1.0], [*m.pixel_to_local([1.0, 2.0]), 1.0])


def test_transforms_round_trip_and_broadcast(synthetic_map):
    m = synthetic_map
    rng = np.random.default_rng(0)
    cr = rng.uniform(-100, 700, size=(7, 5, 2))
    utm = m.pixel_to_utm(cr)
    assert utm.shape == (7, 5, 2) and utm.dtype == np.float64
    np.testing.assert_allclose(m.utm_to_pixel(utm), cr, atol=1e-8)
    np.testing.assert_allclose(m.local_to_pixel(m.pixel_to_local(cr)), cr, atol=1e-8)
    np.testing.assert_allclose(m.pixel_to_local(cr), m.utm_to_local(utm), atol=1e-9)
    np.testing.assert_allclose(m.local_to_utm(m.utm_to_local(utm)), utm, atol=1e-9)
    lat, lon = m.local_to_latlon(m.pixel_to_local(cr))
    assert lat.shape == (7, 5)
    np.testing.assert_allclose(m.latlon_to_local(lat, lon), m.pixel_to_local(cr), atol=1e-6)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        m.pixel_to_utm(np.zeros((4, 3)))


def test_pixel_round_trip_through_a_real_reprojected_map(real_data_dir, cache_dir):
    geomap = _open(real_data_dir, RD_NEW, cache_dir)
    rng = np.random.default_rng(1)
    cr = rng.uniform(0, geomap.shape[1], size=(1000, 2))
    np.testing.assert_allclose(geomap.utm_to_pixel(geomap.pixel_to_utm(cr)), cr, atol=1e-6)
    lat, lon = geomap.local_to_latlon(geomap.pixel_to_local(cr))
    np.testing.assert_allclose(geomap.local_to_pixel(geomap.latlon_to_local(lat, lon)), cr, atol=1e-4)


def test_map_arrays_are_read_only_and_invalid_pixels_zeroed():
    image = np.full((4, 5, 3), 200, np.uint8)
    valid = np.ones((4, 5), bool)
    valid[0, 0] = False
    m = GeoMap(image, valid, epsg=32750, west_utm=297_000.0, north_utm=9_050_000.0, res_m_per_px=1.0)
    assert not m.full_raster()[0][0, 0].any() and image[0, 0, 0] == 200  # the caller's array is untouched
    with pytest.raises(ValueError, match="read-only"):
        m.full_raster()[0][1, 1] = 0
    with pytest.raises(ValueError, match="read-only"):
        m.full_raster()[1][1, 1] = False
    with pytest.raises(ValueError, match="UTM zone"):
        GeoMap(image, valid, epsg=3857, west_utm=0.0, north_utm=0.0, res_m_per_px=1.0)


# -------------------------------------------------------------------------------------------- crops


def test_crop_centre_snaps_to_the_pixel_grid(synthetic_map):
    m = synthetic_map
    request = np.array([3.37, -10.06])
    even = m.crop(request, 64)
    assert np.all(np.abs(even.center_local_xy - request) <= m.res_m_per_px / 2)
    assert np.all(m.local_to_pixel(even.center_local_xy) % 1.0 == 0.0)  # even size: a pixel corner
    odd = m.crop(request, 65)
    assert np.all(np.abs(odd.center_local_xy - request) <= m.res_m_per_px / 2)
    assert np.all(m.local_to_pixel(odd.center_local_xy) % 1.0 == 0.5)  # odd size: a pixel centre
    np.testing.assert_array_equal(odd.crop_to_local([32.5, 32.5]), odd.center_local_xy)


def test_crop_pixels_and_transform_agree_with_the_map(synthetic_map):
    m = synthetic_map
    crop = m.crop([-12.3, 7.9], 101)
    assert crop.image.shape == (101, 101, 3) and crop.valid.all() and crop.size_px == 101
    # Every crop pixel's centre, through T_local_crop, lands in the map pixel the crop copied.
    rows, cols = np.mgrid[0:101, 0:101]
    centres_local = crop.crop_to_local(np.stack([cols + 0.5, rows + 0.5], axis=-1))
    expected_cr = np.floor(m.local_to_pixel(centres_local)).astype(np.int64)
    np.testing.assert_array_equal(_decode_col_row(crop.image), expected_cr)
    # Corners and the inverse.
    x0, y0 = crop.crop_to_local([0.0, 0.0])
    np.testing.assert_allclose(crop.crop_to_local([101.0, 101.0]), [x0 + 101 * 0.25, y0 - 101 * 0.25])
    np.testing.assert_allclose(crop.T_crop_local @ crop.T_local_crop, np.eye(3), atol=1e-12)
    centres_crop = np.stack([cols + 0.5, rows + 0.5], axis=-1)
    np.testing.assert_allclose(crop.local_to_crop(centres_local), centres_crop, atol=1e-9)
    col0, row0 = crop.offset_px
    np.testing.assert_array_equal(_decode_col_row(crop.image[0, 0]), [col0, row0])


def test_crop_beyond_the_map_is_padded_invalid(synthetic_map):
    m = synthetic_map
    nw_corner_local = m.pixel_to_local([0.0, 0.0])
    crop = m.crop(nw_corner_local, 100)
    assert crop.offset_px == (-50, -50)
    assert crop.valid[50:, 50:].all() and crop.valid.sum() == 50 * 50
    assert not crop.image[:50].any() and not crop.image[:, :50].any()
    np.testing.assert_array_equal(_decode_col_row(crop.image[50, 50]), [0, 0])
    outside = m.crop([10_000.0, 0.0], 64)
    assert not outside.valid.any() and not outside.image.any()
    with pytest.raises(ValueError, match="positive integer"):
        m.crop([0.0, 0.0], 0)
    with pytest.raises(ValueError, match="finite"):
        m.crop([np.nan, 0.0], 8)


def test_crop_keeps_the_map_invalid_pixels_invalid(real_data_dir, cache_dir):
    geomap = _open(real_data_dir, PIX4D, cache_dir)
    crop = geomap.crop([0.0, 0.0], 768)  # bigger than the 686 × 758 map: padding on every side
    col0, row0 = crop.offset_px
    inside = crop.valid[-row0 : -row0 + 758, -col0 : -col0 + 686]
    np.testing.assert_array_equal(inside, geomap.full_raster()[1])
    assert crop.valid.sum() == geomap.full_raster()[1].sum()


def test_crop_of_a_saved_gradient_geotiff(tmp_path):
    # A known east-west / north-south gradient written with save_geotiff, then opened and cropped.
    rows, cols = np.mgrid[0:400, 0:300]
    image = np.stack([cols % 256, rows % 256, np.full_like(cols, 9)], axis=-1).astype(np.uint8)
    path = save_geotiff(tmp_path / "gradient.tif", image, None, 32617, 589_000.0, 4_477_000.0, 0.5)
    geomap = GeoMap.open(path)
    # Ask for the crop centred at the UTM point 50 m east, 80 m south of the NW corner.
    centre_local = geomap.utm_to_local([589_050.0, 4_476_920.0])
    crop = geomap.crop(centre_local, 20)
    assert crop.offset_px == (100 - 10, 160 - 10)  # (50 m, 80 m) / 0.5 m/px, minus half the crop
    np.testing.assert_array_equal(crop.image[0, :, 0], np.arange(90, 110))  # R = map column
    np.testing.assert_array_equal(crop.image[:, 0, 1], np.arange(150, 170))  # G = map row
    np.testing.assert_allclose(crop.center_local_xy, centre_local)


def test_crop_768_takes_a_few_milliseconds():
    rng = np.random.default_rng(2)
    image = rng.integers(0, 256, size=(3000, 3000, 3), dtype=np.uint8)
    m = GeoMap(image, None, epsg=32617, west_utm=589_000.0, north_utm=4_477_000.0, res_m_per_px=0.3)
    timings = []
    for i in range(5):
        start = time.perf_counter()
        m.crop([i * 3.0, -i * 2.0], 768)
        timings.append(time.perf_counter() - start)
    assert min(timings) < 0.01, timings

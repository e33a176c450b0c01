"""Maps read by windows: `prepare_map` COGs, block cache, decimated levels, bounded memory."""

from __future__ import annotations

import pickle
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
import rasterio

from bevpf_core.geo import GeoMap, prepare_map, save_geotiff
from bevpf_core.geo.raster import BLOCK_PX

EPSG_19N = 32619
WEST, NORTH = 320_000.0, 4_700_000.0


def _texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """An RGB pattern where every pixel differs from its neighbours (so misplaced reads show)."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)


@pytest.fixture()
def array_and_file(tmp_path) -> tuple[GeoMap, GeoMap]:
    """The same 1300 × 1100 px map with a hole, in memory and as a prepared COG."""
    image = _texture(1300, 1100)
    valid = np.ones((1300, 1100), bool)
    valid[200:400, 700:1000] = False
    source = save_geotiff(tmp_path / "src.tif", image, valid, EPSG_19N, WEST, NORTH, 0.5)
    prepared = prepare_map(source, tmp_path / "map.tif", progress=False)
    assert not prepared.reprojected and prepared.shape == (1300, 1100) and prepared.overviews[:2] == (2, 4)
    in_memory = GeoMap(image, valid, epsg=EPSG_19N, west_utm=WEST, north_utm=NORTH, res_m_per_px=0.5)
    return in_memory, GeoMap.open(prepared.path)


def test_prepared_cog_is_tiled_with_overviews_and_reads_back_exactly(array_and_file, tmp_path):
    in_memory, from_file = array_and_file
    with rasterio.open(tmp_path / "map.tif") as ds:
        assert ds.profile["tiled"] and ds.block_shapes[0] == (BLOCK_PX, BLOCK_PX)
        assert ds.overviews(1) and ds.crs.to_epsg() == EPSG_19N
    assert from_file.bounds_utm == in_memory.bounds_utm and from_file.overviews
    image, valid = from_file.full_raster()
    np.testing.assert_array_equal(valid, in_memory.full_raster()[1])
    np.testing.assert_array_equal(image, in_memory.full_raster()[0])


@pytest.mark.parametrize("window", [(0, 0, 64, 64), (500, 500, 300, 40), (-30, -20, 100, 90), (1050, 1250, 200, 200),
                                    (5000, 5000, 10, 10), (BLOCK_PX - 1, BLOCK_PX - 1, 2, 2)])
def test_windows_match_the_whole_raster_with_zeros_beyond_the_edges(array_and_file, window):
    in_memory, from_file = array_and_file
    col0, row0, width, height = window
    full_image, full_valid = in_memory.full_raster()
    padded_image = np.zeros((1300 + 6000, 1100 + 6000, 3), np.uint8)
    padded_valid = np.zeros(padded_image.shape[:2], bool)
    padded_image[100:1400, 100:1200], padded_valid[100:1400, 100:1200] = full_image, full_valid
    expected_image = padded_image[row0 + 100 : row0 + 100 + height, col0 + 100 : col0 + 100 + width]
    expected_valid = padded_valid[row0 + 100 : row0 + 100 + height, col0 + 100 : col0 + 100 + width]
    for geomap in (in_memory, from_file):
        image, valid = geomap.read(col0, row0, width, height)
        np.testing.assert_array_equal(valid, expected_valid)
        np.testing.assert_array_equal(image, expected_image)


def test_decimated_levels_agree_between_memory_and_file(array_and_file):
    in_memory, from_file = array_and_file
    for level in (1, 2, 3):
        assert in_memory.level_shape(level) == from_file.level_shape(level) == (-(-1300 // 2**level), -(-1100 // 2**level))
        a_image, a_valid = in_memory.read(0, 0, *in_memory.level_shape(level)[::-1], level)
        b_image, b_valid = from_file.read(0, 0, *from_file.level_shape(level)[::-1], level)
        # The edge of the hole may round either way; colours are area averages of a random texture.
        assert np.mean(a_valid != b_valid) < 0.01
        both = a_valid & b_valid
        assert np.abs(a_image[both].astype(int) - b_image[both].astype(int)).mean() < 6
        assert a_valid.mean() == pytest.approx(1 - 200 * 300 / (1300 * 1100), abs=0.01)


def test_overview_fits_the_asked_size_and_read_fitting_covers_the_window(array_and_file):
    _, geomap = array_and_file
    image, valid, level = geomap.overview(400)
    assert level == 2 and max(image.shape[:2]) <= 400 and image.shape[:2] == valid.shape
    image, valid, (c0, r0, c1, r1) = geomap.read_fitting(10, 20, 1000, 900, 256)
    assert max(image.shape[:2]) <= 256
    assert c0 <= 10 and r0 <= 20 and c1 >= 1000 and r1 >= 900 and (c1 - c0) // image.shape[1] == 4


def test_valid_at_matches_the_mask(array_and_file):
    in_memory, from_file = array_and_file
    rng = np.random.default_rng(1)
    cr = rng.integers(-50, 1400, size=(5000, 2))
    full_valid = in_memory.full_raster()[1]
    inside = (cr[:, 0] >= 0) & (cr[:, 0] < 1100) & (cr[:, 1] >= 0) & (cr[:, 1] < 1300)
    expected = np.zeros(len(cr), bool)
    expected[inside] = full_valid[cr[inside, 1], cr[inside, 0]]
    np.testing.assert_array_equal(from_file.valid_at(cr), expected)
    np.testing.assert_array_equal(in_memory.valid_at(cr.reshape(50, 100, 2)), expected.reshape(50, 100))


def test_block_cache_keeps_to_its_budget_and_evicts_least_recently_used(tmp_path):
    image = _texture(2048, 2048)
    path = save_geotiff(tmp_path / "m.tif", image, None, EPSG_19N, WEST, NORTH, 0.3)
    block_bytes = BLOCK_PX * BLOCK_PX * 4  # RGB + mask
    geomap = GeoMap.open(path, cache_mb=3 * block_bytes / 2**20)
    for k in range(16):  # every block of the map once
        geomap.read((k % 4) * BLOCK_PX, (k // 4) * BLOCK_PX, 8, 8)
    stats = geomap.cache_stats
    assert stats["misses"] == 16 and stats["bytes"] <= stats["budget"]
    geomap.read(3 * BLOCK_PX, 3 * BLOCK_PX, 8, 8)  # the most recent block: still cached
    assert geomap.cache_stats["hits"] == 1
    geomap.read(0, 0, 8, 8)  # the first one: evicted long ago
    assert geomap.cache_stats["misses"] == 17


def test_concurrent_readers_see_the_same_pixels(array_and_file):
    in_memory, from_file = array_and_file
    rng = np.random.default_rng(2)
    centres = rng.uniform(-100, 100, size=(64, 2))
    errors: list[str] = []

    def work(part: np.ndarray) -> None:
        for xy in part:
            a, b = from_file.crop(xy, 96), in_memory.crop(xy, 96)
            if not (np.array_equal(a.image, b.image) and np.array_equal(a.valid, b.valid)):
                errors.append(f"crop at {xy} differs")

    threads = [threading.Thread(target=work, args=(centres[k::4],)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_maps_pickle_as_their_source(array_and_file):
    in_memory, from_file = array_and_file
    for geomap in (in_memory, from_file):
        copy = pickle.loads(pickle.dumps(geomap))
        assert copy.bounds_utm == geomap.bounds_utm and copy.epsg == geomap.epsg
        np.testing.assert_array_equal(copy.read(100, 100, 50, 50)[0], geomap.read(100, 100, 50, 50)[0])
    assert len(pickle.dumps(from_file)) < 2000  # a file map travels as its path, not its pixels


def test_a_forked_child_reads_through_its_own_handle(array_and_file):
    """Children inherit the map (as DataLoader workers do) and read it concurrently with the parent."""
    import multiprocessing

    in_memory, from_file = array_and_file
    from_file.read(0, 0, 10, 10)  # the parent's handle is open and used
    _INHERITED[0] = from_file
    centres = [(0.0, 0.0), (100.0, -50.0), (-200.0, 120.0)] * 4
    with multiprocessing.get_context("fork").Pool(2) as pool:
        pending = pool.map_async(_crop_sum, centres)
        parent = [int(from_file.crop(xy, 128).image.sum()) for xy in centres]
        children = pending.get(timeout=120)
    expected = [int(in_memory.crop(xy, 128).image.sum()) for xy in centres]
    assert children == expected and parent == expected


_INHERITED: list[GeoMap] = [None]  # type: ignore[list-item]


def _crop_sum(xy) -> int:
    return int(_INHERITED[0].crop(xy, 128).image.sum())


def test_full_raster_refuses_maps_too_large_to_read_whole(array_and_file):
    _, geomap = array_and_file
    with pytest.raises(ValueError, match="Mpx"):
        geomap.full_raster(max_pixels=1000)


def test_prepare_reprojects_a_real_non_utm_map_like_open_does(tmp_path, real_data_dir):
    source = real_data_dir / "deepforest" / "savanna_trail_epsg3395_0.1m.tif"
    prepared = prepare_map(source, tmp_path / "savanna.tif", res_m_per_px=0.3, progress=False)
    assert prepared.reprojected and prepared.epsg == 32722 and prepared.res_m_per_px == 0.3
    opened = GeoMap.open(source, res_m_per_px=0.3, cache_dir=tmp_path / "cache")
    from_cog = GeoMap.open(prepared.path)
    assert not from_cog.source.reprojected and from_cog.bounds_utm == opened.bounds_utm
    np.testing.assert_array_equal(from_cog.full_raster()[0], opened.full_raster()[0])
    with pytest.raises(ValueError, match="is the source itself"):
        prepare_map(prepared.path, prepared.path, progress=False)


@pytest.mark.slow
def test_prepare_and_reads_stay_in_bounded_memory_on_a_large_map(tmp_path):
    """An 8000² px map (192 MB of RGB): preparing it and reading crops and an overview stay far below."""
    script = textwrap.dedent(f"""
        import resource, numpy as np, rasterio
        from rasterio.windows import Window
        from bevpf_core.geo import GeoMap, prepare_map
        side = 8000
        profile = dict(driver="GTiff", width=side, height=side, count=3, dtype="uint8", crs="EPSG:{EPSG_19N}",
                       transform=rasterio.Affine(0.3, 0, {WEST}, 0, -0.3, {NORTH}), tiled=False)
        rng = np.random.default_rng(0)
        with rasterio.open("{tmp_path}/big.tif", "w", **profile) as ds:  # stripped, no overviews
            for r in range(0, side, 500):
                ds.write(rng.integers(0, 256, (3, 500, side), dtype=np.uint8), window=Window(0, r, side, 500))
        def rss_mb():
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        base = rss_mb()
        prepare_map("{tmp_path}/big.tif", "{tmp_path}/big_cog.tif", progress=False)
        prepared = rss_mb()
        geomap = GeoMap.open("{tmp_path}/big_cog.tif", cache_mb=64)
        for xy in rng.uniform(-1100, 1100, size=(40, 2)):
            geomap.crop(xy, 512)
        geomap.overview(1024)
        print(base, prepared, rss_mb())
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=Path.cwd())
    base, prepared, read = (float(v) for v in out.stdout.split())
    assert prepared - base < 400, f"prepare grew the process by {prepared - base:.0f} MB"
    assert read - base < 400, f"reads grew the process by {read - base:.0f} MB"

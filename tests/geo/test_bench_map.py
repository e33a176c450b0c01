"""The procedural bench maps: a seeded UTM COG with overviews, windows joined without seams."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from bevpf_core.geo import GeoMap
from bevpf_core.geo.bench_map import bench_map_side_px, write_bench_map


def test_bench_map_is_a_seeded_cog_centred_where_asked(tmp_path):
    a = write_bench_map(tmp_path / "a.tif", 5.0, res_m_per_px=1.0, centre_utm=(603_500.0, 4_478_500.0),
                        epsg=32617, seed=3, progress=False)
    b = write_bench_map(tmp_path / "b.tif", 5.0, res_m_per_px=1.0, centre_utm=(603_500.0, 4_478_500.0),
                        epsg=32617, seed=3, progress=False)
    map_a, map_b = GeoMap.open(a), GeoMap.open(b)
    side = bench_map_side_px(5.0, 1.0)
    assert map_a.shape == (side, side) == (2236, 2236) and map_a.overviews and map_a.zone == "17N"
    np.testing.assert_allclose(map_a.origin_utm, (603_500.0, 4_478_500.0), atol=1.0)
    image_a, valid = map_a.full_raster()
    assert valid.all() and np.array_equal(image_a, map_b.full_raster()[0])
    # The land-cover field is continuous across the 2048 px writing windows: the smoothed step across
    # the window edge is like the steps next to it.
    smooth = cv2.GaussianBlur(image_a.astype(np.float32), (0, 0), 8)
    steps = np.abs(np.diff(smooth, axis=1)).mean(axis=(0, 2))
    assert steps[2047] < 3 * np.median(steps[2000:2100])


@pytest.mark.parametrize("area", [0.0, -1.0, float("nan")])
def test_bench_map_area_must_be_positive(area):
    with pytest.raises(ValueError, match="positive number of km²"):
        bench_map_side_px(area, 0.3)

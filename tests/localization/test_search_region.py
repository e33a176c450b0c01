"""Search regions: construction and its errors (each naming the field), geometry, the GPS prior's disc,
frames, and the whole-map limit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.localization.search_region import (
    GPS_MIN_RADIUS_M,
    SearchRegion,
    check_whole_map,
)


def test_disc_and_box_contain_their_points_and_bound_them():
    disc = SearchRegion.disc([10.0, -5.0], 20.0)
    points = torch.tensor([[10.0, -5.0], [30.0, -5.0], [30.1, -5.0], [24.0, 9.0]], dtype=torch.float64)
    assert disc.contains(points).tolist() == [True, True, False, True]  # the boundary is inside
    assert disc.bounds == (-10.0, -25.0, 30.0, 15.0) and disc.area_m2 == pytest.approx(math.pi * 400.0)
    box = SearchRegion.box((5.0, 8.0), (-1.0, 2.0))  # any two opposite corners
    assert (box.lo_xy, box.hi_xy) == ((-1.0, 2.0), (5.0, 8.0)) and box.area_m2 == 36.0
    assert box.contains(torch.tensor([[0.0, 2.0], [5.0, 8.0], [5.1, 3.0]], dtype=torch.float64)).tolist() == [
        True, True, False]
    whole = SearchRegion.whole_map()
    assert whole.bounds is None and whole.area_m2 is None and bool(whole.contains(points).all())
    assert whole.contains(torch.zeros(3, 4, 2, dtype=torch.float64)).shape == (3, 4)


def test_regions_meet_boxes_with_a_margin():
    disc = SearchRegion.disc([0.0, 0.0], 10.0)
    assert disc.intersects_box((5.0, 5.0), (20.0, 20.0))
    assert not disc.intersects_box((8.0, 8.0), (20.0, 20.0))  # the corner is √128 ≈ 11.3 m away
    assert disc.intersects_box((8.0, 8.0), (20.0, 20.0), margin_m=1.4)
    box = SearchRegion.box((0.0, 0.0), (10.0, 10.0))
    assert box.intersects_box((10.0, 10.0), (11.0, 11.0)) and not box.intersects_box((10.5, 0.0), (11.0, 1.0))
    assert box.intersects_box((10.5, 0.0), (11.0, 1.0), margin_m=0.5)
    assert SearchRegion.whole_map().intersects_box((1e6, 1e6), (1e6 + 1, 1e6 + 1))


def test_a_gps_prior_is_the_disc_bounding_its_k_sigma_ellipse():
    cov = np.array([[400.0, 0.0], [0.0, 100.0]])  # σ 20 m east, 10 m north
    region = SearchRegion.from_gps([603500.0, 4478500.0], cov)
    assert region.kind == "disc" and region.radius_m == pytest.approx(60.0) and "3σ = 60.0 m" in region.source
    rotated = np.array([[250.0, 150.0], [150.0, 250.0]])  # eigenvalues 400 and 100
    assert SearchRegion.from_gps([0.0, 0.0], rotated, k_sigma=2.0).radius_m == pytest.approx(40.0)
    tight = SearchRegion.from_gps([0.0, 0.0], np.eye(2) * 0.01)  # 0.3 m at 3σ: the minimum radius
    assert tight.radius_m == GPS_MIN_RADIUS_M
    assert SearchRegion.from_gps([0.0, 0.0], np.eye(2), min_radius_m=0.0).radius_m == pytest.approx(3.0)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: SearchRegion.disc([0.0, 0.0], 0.0), "radius_m must be a finite number > 0"),
        (lambda: SearchRegion.disc([0.0, 0.0], -5.0), "radius_m must be a finite number > 0, got -5.0"),
        (lambda: SearchRegion.disc([0.0, 0.0], math.inf), "radius_m"),
        (lambda: SearchRegion.disc([0.0, 0.0], math.nan), "radius_m"),
        (lambda: SearchRegion.disc([0.0, 0.0], True), "radius_m"),
        (lambda: SearchRegion.disc([0.0, math.nan], 5.0), "center must be two finite numbers"),
        (lambda: SearchRegion.disc([1.0, 2.0, 3.0], 5.0), "center must be two finite numbers"),
        (lambda: SearchRegion.box([0.0, 0.0], [10.0, 0.0]), "has zero area"),
        (lambda: SearchRegion.box([0.0, 0.0], [0.0, 0.0]), "has zero area"),
        (lambda: SearchRegion.box([0.0, 0.0], ["a", 1.0]), "corner_b must be two finite numbers"),
        (lambda: SearchRegion.from_gps([0.0, 0.0], None), "has no covariance"),
        (lambda: SearchRegion.from_gps([0.0, 0.0], np.full((2, 2), np.nan)), "cov_xy_m2 must be a finite"),
        (lambda: SearchRegion.from_gps([0.0, 0.0], np.eye(3)), "cov_xy_m2 must be a finite (2, 2)"),
        (lambda: SearchRegion.from_gps([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]]), "positive semi-definite"),
        (lambda: SearchRegion.from_gps([0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]]), "symmetric"),
        (lambda: SearchRegion.from_gps([0.0, 0.0], np.eye(2), k_sigma=0.0), "k_sigma"),
        (lambda: SearchRegion.from_gps([0.0, 0.0], np.eye(2), min_radius_m=-1.0), "min_radius_m"),
        (lambda: SearchRegion.from_gps([0.0, 0.0], np.zeros((2, 2)), min_radius_m=0.0), "give a radius"),
        (lambda: SearchRegion.from_dict({"kind": "ring"}), "kind must be disc, box or map"),
    ],
)
def test_bad_regions_are_refused_naming_the_field(make, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make()


def test_regions_move_between_frames_and_round_trip_through_json():
    origin = np.array([603500.0, 4478500.0])
    for region in (SearchRegion.disc(origin + [10.0, -20.0], 50.0, source="typed"),
                   SearchRegion.box(origin + [-30.0, -40.0], origin + [30.0, 40.0]), SearchRegion.whole_map()):
        local = region.translated(-origin)
        assert SearchRegion.from_dict(local.to_dict()) == local
        back = local.translated(origin)
        assert back.kind == region.kind and back.source == region.source
        if region.bounds is not None:
            np.testing.assert_allclose(back.bounds, region.bounds)
            np.testing.assert_allclose(np.array(local.bounds) + np.tile(origin, 2), region.bounds)
    disc = SearchRegion.disc(origin, 500.0).translated(-origin)
    assert disc.center_xy == (0.0, 0.0) and disc.describe() == "disc of 500 m around (0.0, 0.0)"
    assert SearchRegion.box((0.0, 0.0), (100.0, 50.0)).describe(0) == "box x 0 … 100, y 0 … 50 (100 × 50 m)"


def test_whole_map_search_is_limited_to_small_maps():
    check_whole_map(1.0)
    with pytest.raises(ValueError, match=r"the map is 100 km²: give a region \(a GPS fix, a radius around a "
                                         r"position, or a box\) — whole-map search is limited to 4 km²"):
        check_whole_map(100.0)
    check_whole_map(100.0, max_km2=math.inf)

"""Negative poses: the distance / heading band, inside the crop, the radial law, cross-batch masks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.config.training import NegativesConfig
from bevpf_core.geometry.se2_np import wrap_angle
from bevpf_core.training.negatives import (
    NegativeSamplingError,
    cross_batch_negative_mask,
    sample_negative_poses,
    sample_pose_offsets,
)


def _crop_frame(center_xy, size_px: int, res: float) -> np.ndarray:
    """`T_crop_local` of a north-up crop of `size_px` at `res` centred on `center_xy` (map-local)."""
    x0, y0 = center_xy[0] - size_px * res / 2, center_xy[1] + size_px * res / 2
    T_local_crop = np.array([[res, 0.0, x0], [0.0, -res, y0], [0.0, 0.0, 1.0]])
    return np.linalg.inv(T_local_crop)


@pytest.mark.parametrize("res", [0.15, 0.3, 0.45])
def test_negatives_lie_in_the_band_and_inside_the_crop(res):
    rng = np.random.default_rng(0)
    config = NegativesConfig(crop_margin_px=24)
    size = 384
    for trial in range(20):
        positive = np.array([rng.uniform(-200, 200), rng.uniform(-200, 200), rng.uniform(-math.pi, math.pi)])
        center = positive[:2] + rng.uniform(-40, 40, 2) * res
        T_crop_local = _crop_frame(center, size, res)
        neg = sample_negative_poses(positive, 63, T_crop_local=T_crop_local, crop_size_px=size, config=config, rng=rng)
        assert neg.shape == (63, 3)
        dist = np.hypot(*(neg[:, :2] - positive[:2]).T)
        assert dist.min() >= 5.0 - 1e-9 and dist.max() <= 100.0 + 1e-9
        dyaw = wrap_angle(neg[:, 2] - positive[2])
        assert np.abs(dyaw).max() <= math.pi / 2 + 1e-9
        assert np.all((neg[:, 2] >= -math.pi) & (neg[:, 2] < math.pi))
        cr = neg[:, :2] @ T_crop_local[:2, :2].T + T_crop_local[:2, 2]
        assert cr.min() >= 24 and cr.max() <= size - 24


def test_negatives_avoid_invalid_crop_pixels():
    rng = np.random.default_rng(1)
    size, res = 256, 0.3
    T_crop_local = _crop_frame((0.0, 0.0), size, res)
    valid = np.ones((size, size), dtype=bool)
    valid[:, : size // 2] = False  # the western half is off the map
    config = NegativesConfig(crop_margin_px=0)
    neg = sample_negative_poses(
        np.array([0.0, 0.0, 0.0]), 63, T_crop_local=T_crop_local, crop_size_px=size, config=config, rng=rng, crop_valid=valid
    )
    cols = neg[:, :2] @ T_crop_local[0, :2] + T_crop_local[0, 2]
    assert cols.min() >= size // 2


def test_area_uniform_radial_law_has_the_expected_median():
    # radial_power = 2: uniform over the annulus, median distance sqrt((a² + b²) / 2).
    a, b, n = 5.0, 100.0, 20000
    off = sample_pose_offsets(n, min_dist_m=a, max_dist_m=b, max_yaw_rad=0.5, radial_power=2.0,
                              rng=np.random.default_rng(2))
    dist = np.hypot(off[:, 0], off[:, 1])
    expected = math.sqrt((a * a + b * b) / 2)
    density = 2 * expected / (b * b - a * a)
    sd_median = 1 / (2 * density * math.sqrt(n))  # ≈ 0.25 m
    assert abs(np.median(dist) - expected) < 6 * sd_median
    assert np.abs(off[:, 2]).max() <= 0.5
    # Directions are isotropic: the mean unit vector is ~0 (sd 1/sqrt(2n) per axis).
    unit = off[:, :2] / dist[:, None]
    assert np.abs(unit.mean(axis=0)).max() < 6 / math.sqrt(2 * n)


def test_smaller_radial_power_draws_more_near_misses():
    kwargs = dict(min_dist_m=5.0, max_dist_m=100.0, max_yaw_rad=1.0)
    near = [np.hypot(*sample_pose_offsets(4000, radial_power=p, rng=np.random.default_rng(3), **kwargs)[:, :2].T)
            for p in (0.3, 2.0)]
    assert np.median(near[0]) < np.median(near[1]) - 20.0


def test_crop_too_small_for_the_band_is_a_clear_error():
    T_crop_local = _crop_frame((0.0, 0.0), 16, 0.3)  # 4.8 m crop: nothing is 5 m away inside it
    with pytest.raises(NegativeSamplingError, match="16-px crop"):
        sample_negative_poses(np.zeros(3), 8, T_crop_local=T_crop_local, crop_size_px=16,
                              config=NegativesConfig(crop_margin_px=0), rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="positive_local"):
        sample_negative_poses(np.zeros(2), 8, T_crop_local=T_crop_local, crop_size_px=16,
                              config=NegativesConfig(), rng=np.random.default_rng(0))


def test_same_seed_same_negatives():
    T_crop_local = _crop_frame((0.0, 0.0), 384, 0.3)
    draw = [sample_negative_poses(np.zeros(3), 63, T_crop_local=T_crop_local, crop_size_px=384,
                                  config=NegativesConfig(), rng=np.random.default_rng(7)) for _ in range(2)]
    np.testing.assert_array_equal(draw[0], draw[1])


def test_cross_batch_mask_keeps_far_positives_on_the_same_map_and_all_on_other_maps():
    positives = torch.tensor([[0.0, 0.0, 0.0], [3.0, 0.0, 1.0], [10.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    map_index = torch.tensor([0, 0, 0, 1])
    mask = cross_batch_negative_mask(positives, map_index, 5.0)
    expected = torch.tensor(
        [
            [False, False, True, True],  # 1 is 3 m away: not a negative; 3 is on another map
            [False, False, True, True],  # 2 is 7 m from 1
            [True, True, False, True],
            [True, True, True, False],
        ]
    )
    assert torch.equal(mask, expected)

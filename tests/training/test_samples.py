"""Training samples: input preparation, crops at jittered resolutions, augmentations, determinism, and an
end-to-end check of the frame conventions (ground colours lifted into the BEV match the aerial crop at the
positive pose better than at the negatives)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geometry.se2_np import wrap_angle
from bevpf_core.networks.bev_grid import robot_to_bev_index
from bevpf_core.networks.bev_mapper import lift_feature_pixels, splat_softmax
from bevpf_core.networks.patch_sampler import feature_transform, sample_patches
from bevpf_core.training.augment import color_jitter, depth_dropout, resampled_crop
from bevpf_core.training.losses import cell_cosine
from bevpf_core.training.samples import (
    PoseSampleDataset,
    TrainingData,
    collate_samples,
    positive_inside_crop,
    prepare_ground,
)


@pytest.fixture(scope="module")
def world(small_world):
    data = TrainingData.open(small_world)
    yield data
    data.close()


def test_training_data_reads_the_dataset_splits(world):
    assert world.splits() == ["train", "seen_test", "unseen_test"]
    items = world.frames("train")
    assert len(items) == sum(len(r.frames) for r in world.routes if r.split == "train") > 50
    assert len(world.frames("train", stride=3)) == sum(len(r.frames[::3]) for r in world.routes if r.split == "train")
    picked = world.evenly_spaced("unseen_test", 5)
    assert len(picked) == 5 and picked[0] == world.frames("unseen_test")[0]
    assert picked[-1] == world.frames("unseen_test")[-1]


def test_prepare_ground_rescales_the_intrinsics_with_the_image():
    rgb = np.zeros((72, 96, 3), dtype=np.uint8)
    depth = np.full((72, 96), 5.0, dtype=np.float32)
    K = np.array([[48.0, 0.0, 47.5], [0.0, 48.0, 35.5], [0.0, 0.0, 1.0]])
    rgb2, depth2, K2 = prepare_ground(rgb, depth, K, 64)
    assert rgb2.shape == (64, 64, 3) and depth2.shape == (64, 64) and depth2.dtype == np.float32
    # The principal point at the image centre stays at the centre; focal lengths scale per axis.
    np.testing.assert_allclose(K2, [[32.0, 0.0, 31.5], [0.0, 48 * 64 / 72, 31.5], [0.0, 0.0, 1.0]])
    # A pixel edge maps to the matching edge: u = -0.5 (left edge) stays -0.5.
    sx = 64 / 96
    assert (0 - K[0, 2] - 0.5) * sx + K2[0, 2] + 0.5 == pytest.approx(0.0)
    with pytest.raises(ValueError, match="sizes differ"):
        prepare_ground(rgb, depth[:, :10], K, 64)


def test_resampled_crop_has_the_resolution_and_frame_it_reports():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (200, 200, 3), dtype=np.uint8)
    geomap = GeoMap(image, None, epsg=32617, west_utm=500000.0, north_utm=4000000.0, res_m_per_px=0.3)
    center = np.array([3.0, -2.0])
    for res in (0.15, 0.3, 0.45, 0.6):
        crop = resampled_crop(geomap, center, 64, res)
        assert crop.image.shape == (64, 64, 3) and crop.valid.all()
        assert abs(crop.res_m_per_px - res) <= 0.3 / 64 + 1e-12
        np.testing.assert_allclose(crop.T_local_crop[0, 0], crop.res_m_per_px)
        np.testing.assert_allclose(crop.T_local_crop[1, 1], -crop.res_m_per_px)
        centre_local = crop.T_local_crop[:2, :2] @ [32.0, 32.0] + crop.T_local_crop[:2, 2]
        assert np.abs(centre_local - center).max() <= 0.15 + 1e-9  # snapped to the map grid
        np.testing.assert_allclose(crop.T_crop_local @ crop.T_local_crop, np.eye(3), atol=1e-12)
    # At 0.6 m/px each crop pixel is the mean of a 2 × 2 block of map pixels.
    crop = resampled_crop(geomap, center, 64, 0.6)
    col0, row0 = geomap.local_to_pixel(crop.T_local_crop[:2, 2])
    c, r = int(round(col0)) + 2 * 10, int(round(row0)) + 2 * 7
    block = image[r : r + 2, c : c + 2].reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(crop.image[7, 10], block, atol=1.0)


def test_color_jitter_keeps_greys_grey_and_is_off_at_zero_strength():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    assert color_jitter(image, 0.0, rng) is image
    grey = np.repeat(rng.integers(30, 220, (16, 16, 1), dtype=np.uint8), 3, axis=2)
    out = color_jitter(grey, 1.0, np.random.default_rng(3))
    assert out.dtype == np.uint8 and out.shape == grey.shape
    assert np.abs(out.astype(int) - out[..., :1].astype(int)).max() <= 1  # saturation and hue leave greys alone
    assert not np.array_equal(out, grey)  # brightness / contrast changed it


def test_depth_dropout_rate():
    depth = np.ones((200, 200), dtype=np.float32)
    dropped = depth_dropout(depth, 0.2, np.random.default_rng(0))
    share = (dropped == 0).mean()
    assert abs(share - 0.2) < 6 * math.sqrt(0.2 * 0.8 / depth.size)
    assert depth_dropout(depth, 0.0, np.random.default_rng(0)) is depth


def test_samples_hold_the_positive_first_and_negatives_in_the_band(world, tiny_model, training_config):
    config = training_config()
    items = world.evenly_spaced("train", 6)
    for augment in (False, True):
        dataset = PoseSampleDataset(world, items, model=tiny_model, config=config, augment=augment, seed=0)
        for i in range(len(dataset)):
            s = dataset[i]
            route_index, frame_index = items[i]
            gt = world.routes[route_index].log.gt_poses_utm[frame_index]
            expected = np.array([*world.maps[0].utm_to_local(gt[:2]), wrap_angle(gt[2])])
            np.testing.assert_allclose(s.poses_local[0], expected, atol=1e-9)
            assert s.poses_local.shape == (1 + config.negatives.count, 3)
            dist = np.hypot(*(s.poses_local[1:, :2] - s.poses_local[0, :2]).T)
            assert dist.min() >= config.negatives.min_dist_m and dist.max() <= config.negatives.max_dist_m
            assert positive_inside_crop(s, tiny_model.aerial_crop_px)
            assert s.rgb.shape == (64, 64, 3) and s.crop_rgb.shape == (128, 128, 3)
            low, high = config.augment.map_res_range_m_per_px
            if augment:
                assert low - 0.01 <= s.res_m_per_px <= high + 0.01
            else:
                assert s.res_m_per_px == world.maps[0].res_m_per_px


def test_samples_are_reproducible_per_epoch(world, tiny_model, training_config):
    items = world.frames("train")[:3]
    dataset = PoseSampleDataset(world, items, model=tiny_model, config=training_config(), augment=True, seed=5)
    a, b = dataset[1], dataset[1]
    np.testing.assert_array_equal(a.poses_local, b.poses_local)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    dataset.set_epoch(1)
    c = dataset[1]
    assert not np.array_equal(a.poses_local[1:], c.poses_local[1:])
    batch = collate_samples([a, c])
    assert batch.rgb.shape == (2, 3, 64, 64) and batch.rgb.dtype == torch.uint8
    assert batch.poses_local.shape == (2, 16, 3) and batch.T_local_crop.dtype == torch.float64
    assert batch.ground_image().max() <= 1.0


def test_lifted_ground_colours_match_the_aerial_crop_at_the_positive(world, tiny_model, training_config):
    """The whole chain of frames (intrinsics after resizing, extrinsic, BEV grid, crop transform, patch
    sampler, pose convention) agrees: with raw colours as features, the positive pose's aerial patch
    correlates with the lifted ground colours far better than the negatives'."""
    model = tiny_model.model_copy(update={"ground_image_px": 96, "bev_cells": 64, "aerial_crop_px": 256})
    config = training_config(negatives=dict(count=31, crop_margin_px=16, max_dist_m=30.0),
                             augment=dict(crop_center_jitter_px=32.0))
    items = world.evenly_spaced("train", 24)
    dataset = PoseSampleDataset(world, items, model=model, config=config, augment=False, seed=0)
    b = collate_samples([dataset[i] for i in range(len(dataset))])
    S, H = model.ground_image_px, model.bev_cells
    points, _, valid = lift_feature_pixels(b.depth_m, b.K, b.T_robot_camera, (S, S), (S, S))
    row, col, inside = robot_to_bev_index(points[..., :2], H, H, b.res_m_per_px[:, None])
    cell = torch.where(valid & inside, row * H + col, -1)
    colours = b.ground_image().flatten(2).transpose(1, 2)  # (B, S·S, 3)
    bev, occupied = splat_softmax(colours, torch.zeros(colours.shape[:2]), cell, H * H)
    bev = bev.transpose(1, 2).reshape(len(b), 3, H, H)
    occupied = occupied.reshape(len(b), 1, H, H).float()
    bev_mean = (bev * occupied).sum((2, 3), keepdim=True) / occupied.sum((2, 3), keepdim=True).clamp_min(1)
    G = (bev - bev_mean) * occupied
    crop = b.aerial_image()
    F_aerial = crop - crop.mean((2, 3), keepdim=True)
    patches = sample_patches(F_aerial, b.poses_local, feature_transform(b.T_local_crop, 1), (H, H), b.res_m_per_px)
    phi = cell_cosine(G, patches)
    scores = (phi * occupied).sum((2, 3)) / occupied.sum((2, 3)).clamp_min(1)
    ranks = 1 + (scores[:, 1:] >= scores[:, :1]).sum(dim=1)
    assert (scores[:, 0] - scores[:, 1:].mean(dim=1)).mean() > 0.1
    assert (ranks <= 3).float().mean() >= 0.5  # chance: 3 / 32

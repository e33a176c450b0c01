"""The aerial feature cache: footprint geometry, phase-grid crops, reuse, score parity with per-frame crops,
and wide windows of the map's tiles for a cloud no crop holds.

Parity (measured on this world with the seeded `tiny` network, 64 particles, σ = 2 m / 0.1 rad, first
20 frames): the largest |s_reuse − s_per_frame| was 1.6e-3 and, after removing each frame's mean
difference (a constant shift, which the filter's normalisation cancels), 1.0e-3, against a typical
spread of the scores within a frame of 3.7e-2. The seeded `lite` network on the whole route: 2.8e-3
and 3.7e-4 against a spread of 2.4e-2, with 32 of 34 frames reusing the crop. The tolerances below
are about three times the tiny network's figures.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevpf_core.localization.feature_cache import (
    AerialFeatureCache,
    MapFeatureTiles,
    footprint_corners,
    footprint_inside_fraction,
)
from bevpf_core.localization.global_init import encode_map_features
from bevpf_core.localization.observation import LearnedObservationModel

PARITY_MAX_ABS = 5e-3
PARITY_MAX_CENTRED = 3e-3


def _gt_local(frame, geomap) -> np.ndarray:
    return np.array([*geomap.utm_to_local(frame.gt_pose_utm[:2]), frame.gt_pose_utm[2]])


def test_footprint_corners_follow_the_bev_grid_convention():
    corners = footprint_corners(torch.tensor([[10.0, -5.0, 0.0], [0.0, 0.0, np.pi / 2]]), (32, 32), 0.3)
    assert corners.shape == (2, 4, 2) and corners.dtype == torch.float64
    # Heading east: 32 rows ahead (x from −0.15 to 9.45 m), columns to the right (y from +4.95 to −4.65 m).
    xs, ys = corners[0, :, 0] - 10.0, corners[0, :, 1] + 5.0
    assert sorted({round(v, 6) for v in xs.tolist()}) == [-0.15, 9.45]
    assert sorted({round(v, 6) for v in ys.tolist()}) == [-4.65, 4.95]
    # Heading north: the footprint extends north of the pose.
    assert float(corners[1, :, 1].max()) == pytest.approx(9.45, abs=1e-5)
    assert float(corners[1, :, 1].min()) == pytest.approx(-0.15, abs=1e-5)


def test_inside_fraction_is_weighted_and_respects_the_margin():
    poses = torch.tensor([[0.0, 0.0, 0.0], [30.0, 0.0, 0.0]])
    corners = footprint_corners(poses, (32, 32), 0.3)  # footprints ≤ 9.45 m ahead, ≤ 4.95 m aside
    assert footprint_inside_fraction(corners, np.zeros(2), 40.0, 0.0) == 0.5
    assert footprint_inside_fraction(corners, np.zeros(2), 40.0, 0.0, torch.tensor([0.9, 0.1])) == pytest.approx(0.9)
    assert footprint_inside_fraction(corners, np.zeros(2), 40.0, 11.0) == 0.0  # 20 − 11 < 9.45
    assert footprint_inside_fraction(corners, np.zeros(2), 100.0, 0.0) == 1.0


def test_new_crops_start_on_the_phase_grid(tiny_net, world_map):
    cache = AerialFeatureCache(tiny_net, world_map)
    assert cache.phase_px == max(tiny_net.aerial_encoder.backbone.reductions) == 16
    for xy in ([0.0, 0.0], [3.1, -7.7], [-12.34, 5.55]):
        features = cache.compute(cache.snap_center(np.array(xy)))
        col0, row0 = features.crop.offset_px
        assert col0 % 16 == 0 and row0 % 16 == 0
        assert np.all(np.abs(features.center_local_xy - np.array(xy)) <= 8 * world_map.res_m_per_px + 1e-9)


def test_phase_aligned_crops_agree_far_better_than_misaligned_ones(tiny_net, world_map, world_log):
    model = LearnedObservationModel(tiny_net, world_map, cache_policy="per_frame")
    frame = world_log[5]
    gt = _gt_local(frame, world_map)
    g = torch.Generator().manual_seed(0)
    poses = torch.tensor(gt, dtype=torch.float32) + torch.randn(64, 3, generator=g) * torch.tensor([1.0, 1.0, 0.1])
    observation = model.observe(frame)
    center = model.cache.snap_center(gt[:2] + 2.0 * np.array([np.cos(gt[2]), np.sin(gt[2])]))
    reference = model.cache.compute(center)
    s_ref = tiny_net.score(observation.bev, reference.F, poses, reference.T_local_feat)

    def centred_difference(shift_px: int, axis: int) -> float:
        offset = np.zeros(2)
        offset[axis] = shift_px * world_map.res_m_per_px
        shifted = model.cache.compute(center + offset)
        d = tiny_net.score(observation.bev, shifted.F, poses, shifted.T_local_feat) - s_ref
        return float((d - d.mean()).abs().max())

    aligned = max(centred_difference(s, a) for s in (16, 32) for a in (0, 1))
    misaligned = max(centred_difference(s, a) for s in (4, 8, 12) for a in (0, 1))
    assert aligned < 0.3 * misaligned


def test_reuse_matches_per_frame_crops_and_actually_reuses(tiny_net, world_map, world_log):
    reuse = LearnedObservationModel(tiny_net, world_map, cache_policy="reuse")
    per_frame = LearnedObservationModel(tiny_net, world_map, cache_policy="per_frame")
    g = torch.Generator().manual_seed(0)
    worst_abs = worst_centred = 0.0
    spreads = []
    frames = range(20)
    for i in frames:
        frame = world_log[i]
        gt = _gt_local(frame, world_map)
        poses = torch.tensor(gt, dtype=torch.float32) + torch.randn(64, 3, generator=g) * torch.tensor([2.0, 2.0, 0.1])
        observation = reuse.observe(frame)
        s_reuse = reuse.log_likelihood(poses, observation)
        s_fresh = per_frame.log_likelihood(poses, observation)
        d = s_reuse - s_fresh
        worst_abs = max(worst_abs, float(d.abs().max()))
        worst_centred = max(worst_centred, float((d - d.mean()).abs().max()))
        spreads.append(float(s_fresh.max() - s_fresh.min()))
    assert worst_abs <= PARITY_MAX_ABS
    assert worst_centred <= PARITY_MAX_CENTRED
    assert worst_centred <= 0.1 * float(np.median(spreads))
    stats = reuse.cache.stats
    assert stats.requests == len(frames)
    assert 1 <= stats.computed <= len(frames) // 2, f"the cache encoded {stats.computed} crops for {len(frames)} frames"
    assert per_frame.cache.stats.computed == per_frame.cache.stats.requests == len(frames)


def test_a_cloud_leaving_the_crop_triggers_a_new_one_and_invalidate_forgets(tiny_net, world_map):
    cache = AerialFeatureCache(tiny_net, world_map, policy="reuse")
    poses = torch.zeros(8, 3)
    first = cache.get(np.zeros(3), poses)
    assert cache.get(np.zeros(3), poses) is first  # unchanged cloud: reused
    moved = poses + torch.tensor([25.0, 0.0, 0.0])  # footprints now past the 38 m crop's east edge
    second = cache.get(np.array([25.0, 0.0, 0.0]), moved)
    assert second is not first and second.version == first.version + 1
    cache.invalidate()
    third = cache.get(np.array([25.0, 0.0, 0.0]), moved)
    assert third is not second and third.version == second.version + 1  # recomputed; versions never repeat
    assert cache.stats.computed == 3 and cache.stats.requests == 4
    cache.restore(first)  # stepping back: the earlier crop is current again and reused as then
    assert cache.current is first and cache.get(np.zeros(3), poses) is first


def test_a_spread_cloud_is_scored_on_a_wide_window_until_a_crop_holds_it(tiny_net, world_map, world_log):
    tiles = MapFeatureTiles(tiny_net, world_map)
    model = LearnedObservationModel(tiny_net, world_map, cache=AerialFeatureCache(tiny_net, world_map, wide=tiles))
    frame = world_log[5]
    observation = model.observe(frame)
    gt = _gt_local(frame, world_map)
    g = torch.Generator().manual_seed(1)
    # Two modes 60 m apart (the tiny network's crop is 38 m): the modes of a global search.
    modes = torch.tensor(np.stack([gt, [gt[0] - 60.0, gt[1] + 10.0, 0.3]]), dtype=torch.float32)
    poses = modes.repeat_interleave(32, dim=0) + torch.randn(64, 3, generator=g) * torch.tensor([1.0, 1.0, 0.1])
    scores = model.log_likelihood(poses, observation)
    wide = model.cache.current
    assert wide.wide and wide.crop.size_px > model.cache.crop_px and model.last.num_outside == 0
    assert wide.crop.size_px * world_map.res_m_per_px < 60.0 + 3 * 9.6 + 8 * model.cache.margin_m  # the cloud's span
    whole = encode_map_features(tiny_net, world_map)  # the window is a slice of the whole-map encoding
    with torch.inference_mode():
        expected = tiny_net.score(observation.bev, whole.F, poses, whole.T_local_feat)
    torch.testing.assert_close(scores, expected, atol=1e-5, rtol=0)
    assert model.cache.get(gt, poses) is wide  # the same cloud: reused
    # Only the tiles the footprints reach were encoded, not the window's corners.
    assert tiles.stats.computed < (wide.F.shape[-1] // tiles.keep_px + 1) ** 2
    # The cloud collapses onto one mode: a crop takes over.
    tight = torch.tensor(gt, dtype=torch.float32) + torch.randn(64, 3, generator=g) * torch.tensor([1.0, 1.0, 0.1])
    model.log_likelihood(tight, observation)
    crop = model.cache.current
    assert not crop.wide and crop.crop.size_px == model.cache.crop_px and crop.version == wide.version + 1
    # Without wide tiles the spread cloud gets a crop, and particles outside it read nothing.
    plain = LearnedObservationModel(tiny_net, world_map)
    plain.log_likelihood(poses, observation)
    assert not plain.cache.current.wide and plain.last.num_outside > 0


def test_a_wide_window_is_capped(tiny_net, world_map):
    tiles = MapFeatureTiles(tiny_net, world_map)
    cache = AerialFeatureCache(tiny_net, world_map, wide=tiles, wide_max_m=50.0)
    poses = torch.tensor([[-80.0, 0.0, 0.0], [80.0, 0.0, 0.0]])
    features = cache.get(np.array([80.0, 0.0, 0.0]), poses, torch.tensor([0.1, 0.9]))
    side = features.crop.size_px * world_map.res_m_per_px
    assert features.wide and 50.0 <= side <= 50.0 + 2 * tiles.res_m_per_px
    # Centred on the representative pose's footprint (the heavier particle's), which it holds.
    assert abs(features.center_local_xy[0] - cache.crop_center_for(np.array([80.0, 0.0, 0.0]))[0]) < tiles.res_m_per_px
    with pytest.raises(RuntimeError, match="without wide tiles"):
        AerialFeatureCache(tiny_net, world_map).compute_wide(np.zeros(3), footprint_corners(poses, (32, 32), 0.3))


@pytest.mark.parametrize("kwargs, match", [
    (dict(policy="sometimes"), "policy must be one of"),
    (dict(min_inside_frac=1.5), "min_inside_frac"),
    (dict(margin_m=-1.0), "margin_m"),
    (dict(phase_px=0), "phase_px"),
    (dict(wide_max_m=0.0), "wide_max_m"),
])
def test_bad_cache_settings_are_errors(tiny_net, world_map, kwargs, match):
    with pytest.raises(ValueError, match=match):
        AerialFeatureCache(tiny_net, world_map, **kwargs)

"""Global initialisation: the FFT correlation against `BevPatchNet.score`, a planted pose found on a
synthetic map, map features in tiles (encoded whole, or lazily with a byte budget), searches in regions
against the whole-map search, and the particles seeded at the modes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geometry import se2
from bevpf_core.localization.feature_cache import crop_tensor
from bevpf_core.localization.global_init import (
    GlobalInitConfig,
    MapFeatureCache,
    MapFeatures,
    MapFeatureTiles,
    PoseMode,
    SearchRegion,
    correlation_scores,
    encode_map_features,
    global_localize,
    multi_frame_score,
    particles_from_modes,
    relative_poses,
    yaw_bin_centres,
)
from bevpf_core.localization.observation import LearnedObservationModel
from bevpf_core.networks.model import BevOutput
from bevpf_core.networks.patch_sampler import sample_patches

D = 8  # the tiny network's feature channels


def map_features(F_map: torch.Tensor, res_m: float) -> MapFeatures:
    """Features of a map centred on the local origin, feature pixels of `res_m` metres, all searchable."""
    height, width = F_map.shape[-2:]
    T = torch.tensor([[res_m, 0.0, -width * res_m / 2], [0.0, -res_m, height * res_m / 2], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    return MapFeatures(F_map, T, torch.ones(height, width, dtype=torch.bool), tile_px=0, overlap_px=0, compute_s=0.0)


def random_bev(g: torch.Generator, cells: int, res_m: float, valid_frac: float = 0.4) -> BevOutput:
    return BevOutput(
        G=torch.randn(1, D, cells, cells, generator=g),
        C_logits=torch.randn(1, 1, cells, cells, generator=g),
        valid=torch.rand(1, 1, cells, cells, generator=g) < valid_frac,
        log_sigma2=torch.zeros(1),
        res_m_per_px=torch.tensor([res_m]),
    )


def smooth_field(g: torch.Generator, size: int, factor: int = 4) -> torch.Tensor:
    coarse = torch.randn(1, D, size // factor, size // factor, generator=g)
    return F.interpolate(coarse, size=(size, size), mode="bilinear", align_corners=False)


def poses_at(features: MapFeatures, rows, cols, yaw: float) -> torch.Tensor:
    xy = features.positions_local()[torch.as_tensor(rows), torch.as_tensor(cols)]
    return torch.cat([xy, torch.full((xy.shape[0], 1), yaw, dtype=torch.float64)], dim=1)


def planted_world(g: torch.Generator, poses_true: torch.Tensor) -> tuple[MapFeatures, list[BevOutput]]:
    """A smooth random feature map (144 m at 1.2 m per pixel) and the BEVs (48 cells of 0.6 m) of frames at
    `poses_true` (K, 3): each BEV is the map under its pose plus noise, on 40 % of its cells."""
    features = map_features(smooth_field(g, 120), res_m=1.2)
    bevs = []
    for pose in poses_true:
        res = torch.tensor([0.6])
        patch = sample_patches(features.F, pose[None, None].float(), features.T_local_feat[None].float(), (48, 48), res)
        G = patch[:, 0] + 0.5 * torch.randn(patch[:, 0].shape, generator=g)
        bevs.append(BevOutput(G, torch.randn(1, 1, 48, 48, generator=g),
                              torch.rand(1, 1, 48, 48, generator=g) < 0.4, torch.zeros(1), res))
    return features, bevs


# ---------------------------------------------------------------------------------------- correlation


@pytest.mark.parametrize("normalization", ["valid_cells", "grid_cells"])
def test_correlation_equals_net_score_where_cells_fall_on_feature_pixel_centres(tiny_net, normalization):
    """Feature pixels of the BEV's cell size, poses on pixel centres, headings at multiples of 90°:
    every cell reads one feature pixel, so splatting and bilinear sampling agree exactly."""
    g = torch.Generator().manual_seed(0)
    features = map_features(torch.randn(1, D, 64, 64, generator=g), res_m=0.3)
    bevs = [random_bev(g, 16, 0.3), random_bev(g, 16, 0.3)]
    # The second frame 6 cells ahead and 2 to the left of the reference, turned by 90°.
    T_ref_robot = torch.tensor([[0.0, 0.0, 0.0], [1.8, 0.6, math.pi / 2]], dtype=torch.float64)
    net = tiny_net
    net.config = net.config.model_copy(update={"score_normalization": normalization})
    rows, cols = torch.tensor([24, 30, 37, 40, 26]), torch.tensor([25, 39, 30, 24, 33])  # footprints inside
    try:
        for yaw in (0.0, math.pi / 2, -math.pi / 2, math.pi):
            for frames in (bevs[:1], bevs):
                T = T_ref_robot[: len(frames)]
                best, _ = correlation_scores(features, frames, T, torch.tensor([yaw], dtype=torch.float64),
                                             normalization=normalization)
                exact = multi_frame_score(net, features, frames, T, poses_at(features, rows, cols, yaw))
                torch.testing.assert_close(best[rows, cols], exact, atol=2e-6, rtol=0)
    finally:
        net.config = net.config.model_copy(update={"score_normalization": "valid_cells"})


def test_correlation_approximates_net_score_at_any_heading_on_smooth_features(tiny_net):
    """The deployed geometry: feature pixels 4× the BEV cell (1.2 m vs 0.6 m here), arbitrary headings.
    The two differ only where the exact score normalises an interpolated feature; on smooth features
    (an aerial encoder's are) that is a few hundredths of the score's range."""
    g = torch.Generator().manual_seed(1)
    truth = torch.tensor([[6.0, -4.0, 0.8]], dtype=torch.float64)
    features, bevs = planted_world(g, truth)
    T = torch.zeros(1, 3, dtype=torch.float64)
    rows = torch.randint(45, 75, (60,), generator=g)
    cols = torch.randint(45, 75, (60,), generator=g)
    diffs, exacts = [], []
    for yaw in (0.8 - 0.1, 0.8, 0.8 + 0.07, -1.9, 2.6):
        best, _ = correlation_scores(features, bevs, T, torch.tensor([yaw], dtype=torch.float64))
        exact = multi_frame_score(tiny_net, features, bevs, T, poses_at(features, rows, cols, yaw))
        diffs.append(best[rows, cols] - exact)
        exacts.append(exact)
    diff, exact = torch.cat(diffs), torch.cat(exacts)
    assert float(exact.max() - exact.min()) > 0.25  # poses near and far from the planted one
    assert float(diff.abs().max()) < 0.05 * float(exact.max() - exact.min())  # measured: 0.02
    assert float(torch.corrcoef(torch.stack([exact, exact + diff]))[0, 1]) > 0.995


def test_correlation_reports_the_heading_of_the_best_bin(tiny_net):
    g = torch.Generator().manual_seed(2)
    features = map_features(smooth_field(g, 64), res_m=1.2)
    bev = random_bev(g, 32, 0.3)
    T = torch.zeros(1, 3, dtype=torch.float64)
    yaws = yaw_bin_centres(8)
    best, index = correlation_scores(features, [bev], T, yaws)
    per_yaw = torch.stack([correlation_scores(features, [bev], T, yaws[r : r + 1])[0] for r in range(8)])
    torch.testing.assert_close(best, per_yaw.max(dim=0).values)
    assert torch.equal(index, per_yaw.argmax(dim=0))


# ---------------------------------------------------------------------------------------- the search


@pytest.mark.parametrize("stride", [1, 2])
def test_global_localize_finds_a_planted_pose(tiny_net, stride):
    g = torch.Generator().manual_seed(3)
    truth = torch.tensor([[13.7, -21.2, 2.1]], dtype=torch.float64)  # not on a pixel centre nor a bin centre
    features, bevs = planted_world(g, truth)
    config = GlobalInitConfig(yaw_bins=36, top_k=4, search_stride=stride)
    result = global_localize(tiny_net, features, bevs, torch.zeros(1, 3, dtype=torch.float64), config)
    best = result.modes[0]
    assert np.hypot(*(best.pose_local[:2] - truth[0, :2].numpy())) < 1.0
    assert abs(math.remainder(best.pose_local[2] - 2.1, 2 * math.pi)) < math.radians(5)
    assert len(result.modes) == 4 and best.score > result.modes[1].score + 0.1
    assert best.z > 4  # the planted pose stands far out of the background
    scores = [m.score for m in result.modes]
    assert scores == sorted(scores, reverse=True)
    for m in result.modes[1:]:  # non-maximum suppression
        assert np.hypot(*(m.pose_local[:2] - best.pose_local[:2])) > config.nms_radius_m - 1.2 * stride
    # The refined score is the exact score of the refined pose.
    exact = multi_frame_score(tiny_net, features, bevs, torch.zeros(1, 3, dtype=torch.float64),
                              torch.as_tensor(best.pose_local)[None])
    assert float(exact[0]) == pytest.approx(best.score, abs=1e-6)


def test_global_localize_joins_frames_through_their_odometry(tiny_net):
    g = torch.Generator().manual_seed(4)
    T_map_odom = torch.tensor([5.0, -3.0, 0.7], dtype=torch.float64)  # odometry's origin is anywhere
    first = torch.tensor([-20.0, 10.0, -0.4], dtype=torch.float64)
    motion = torch.tensor([6.0, 0.5, 0.25], dtype=torch.float64)
    truth = torch.stack([first, se2.compose(first, motion), se2.compose(se2.compose(first, motion), motion)])
    features, bevs = planted_world(g, truth)
    odom = se2.compose(se2.inverse(T_map_odom).expand(3, 3), truth)
    T_ref_robot = relative_poses(odom.numpy())
    torch.testing.assert_close(T_ref_robot[-1], torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(se2.compose(truth[-1].expand(3, 3), T_ref_robot), truth)
    result = global_localize(tiny_net, features, bevs, T_ref_robot, GlobalInitConfig(yaw_bins=36, top_k=3))
    best = result.modes[0].pose_local
    assert np.hypot(*(best[:2] - truth[-1, :2].numpy())) < 1.0  # the modes are poses of the last frame
    assert abs(math.remainder(best[2] - float(truth[-1, 2]), 2 * math.pi)) < math.radians(5)


def test_a_window_search_scores_like_the_whole_map_near_its_centre(tiny_net):
    g = torch.Generator().manual_seed(5)
    truth = torch.tensor([[-30.0, 25.0, 0.9]], dtype=torch.float64)
    features, bevs = planted_world(g, truth)
    T = torch.zeros(1, 3, dtype=torch.float64)
    config = GlobalInitConfig(yaw_bins=12, top_k=2, search_stride=1, refine_xy_m=0.0, refine_steps=1)
    whole = global_localize(tiny_net, features, bevs, T, config)
    near = global_localize(tiny_net, features, bevs, T, config, near_local_xy=np.array([-25.0, 20.0]), radius_m=15.0)
    assert near.best_scores.numel() < whole.best_scores.numel()  # the radius plus a footprint's reach
    assert int(torch.isfinite(near.best_scores).sum()) < int(torch.isfinite(whole.best_scores).sum()) / 10
    # Map the window's searched cells back to the whole grid: the same correlation values.
    window_xy = torch.cat([near.T_local_feat[:2, :2] @ torch.tensor([c + 0.5, r + 0.5], dtype=torch.float64)
                           + near.T_local_feat[:2, 2] for r, c in torch.nonzero(torch.isfinite(near.best_scores)).tolist()
                           ]).reshape(-1, 2)
    inv = torch.linalg.inv(whole.T_local_feat)
    cr = (window_xy @ inv[:2, :2].T + inv[:2, 2] - 0.5).round().long()
    assert bool(((window_xy - torch.tensor([-25.0, 20.0], dtype=torch.float64)).norm(dim=1) <= 15.0).all())
    torch.testing.assert_close(near.best_scores[torch.isfinite(near.best_scores)], whole.best_scores[cr[:, 1], cr[:, 0]],
                               atol=1e-5, rtol=0)
    assert np.hypot(*(near.modes[0].pose_local[:2] - truth[0, :2].numpy())) < 2.5  # unrefined, 30° bins


def test_global_localize_rejects_bad_input(tiny_net):
    g = torch.Generator().manual_seed(6)
    features = map_features(torch.randn(1, D, 32, 32, generator=g), res_m=1.2)
    bev = random_bev(g, 16, 0.3)
    with pytest.raises(ValueError, match="at least one frame"):
        global_localize(tiny_net, features, [], torch.zeros(0, 3))
    with pytest.raises(ValueError, match=r"T_ref_robot must have shape \(1, 3\)"):
        global_localize(tiny_net, features, [bev], torch.zeros(2, 3))
    with pytest.raises(ValueError, match="both near_local_xy and radius_m"):
        global_localize(tiny_net, features, [bev], torch.zeros(1, 3), radius_m=10.0)
    with pytest.raises(ValueError, match="lies outside the map"):
        global_localize(tiny_net, features, [bev], torch.zeros(1, 3), near_local_xy=np.array([1e4, 0.0]), radius_m=5.0)
    empty = MapFeatures(features.F, features.T_local_feat, torch.zeros(32, 32, dtype=torch.bool), 0, 0, 0.0)
    with pytest.raises(ValueError, match="no searchable position"):
        global_localize(tiny_net, empty, [bev], torch.zeros(1, 3))
    with pytest.raises(ValueError, match=r"odom_poses must have shape \(K, 3\)"):
        relative_poses(np.zeros((0, 3)))


# ---------------------------------------------------------------------------------------- map features


def test_map_features_are_the_tile_centres_of_the_crops_features(tiny_net):
    rng = np.random.default_rng(0)
    valid = np.ones((300, 260), dtype=bool)
    valid[:, :40] = False  # a no-data strip on the west
    geomap = GeoMap(rng.integers(0, 255, (300, 260, 3), dtype=np.uint8), valid, epsg=32617,
                    west_utm=600000.0, north_utm=4480000.0, res_m_per_px=0.3)
    features = encode_map_features(tiny_net, geomap, tile_px=128, overlap_px=64)
    assert features.F.shape == (1, D, 75, 65)  # ⌈300/4⌉ × ⌈260/4⌉
    # Feature pixel (c, r) covers map pixels [4c, 4c + 4): its centre is map pixel coordinate 4c + 2.
    centres = features.positions_local()[[0, 10, 74], [0, 20, 64]].numpy()
    np.testing.assert_allclose(centres, geomap.pixel_to_local(np.array([[2.0, 2.0], [82.0, 42.0], [258.0, 298.0]])))
    # Tile (i, j) starts at map pixel (64 j − 32, 64 i − 32) and keeps its feature pixels 8 … 23.
    for i, j in ((0, 0), (2, 3)):
        col0, row0 = 64 * j - 32, 64 * i - 32
        crop = geomap.crop(geomap.pixel_to_local(np.array([col0 + 64.0, row0 + 64.0])), 128)
        assert crop.offset_px == (col0, row0)
        with torch.inference_mode():
            expected = tiny_net.encode_aerial(crop_tensor(crop, "cpu"))[..., 8:24, 8:24]
        torch.testing.assert_close(features.F[..., 16 * i : 16 * i + 16, 16 * j : 16 * j + 16], expected)
    assert not bool(features.search_mask[:, :10].any()) and bool(features.search_mask[:, 10:].all())
    with pytest.raises(ValueError, match="multiples of the aerial backbone's stride 16"):
        encode_map_features(tiny_net, geomap, tile_px=128, overlap_px=40)
    with pytest.raises(ValueError, match="step > 0"):
        encode_map_features(tiny_net, geomap, tile_px=128, overlap_px=128)


def test_map_feature_cache_scores_particles_anywhere_on_the_map(tiny_net, world_map, world_log):
    features = encode_map_features(tiny_net, world_map)
    model = LearnedObservationModel(tiny_net, world_map, cache=MapFeatureCache(features, world_map))
    observation = model.observe(world_log[0])
    g = torch.Generator().manual_seed(8)
    poses = torch.cat([torch.rand(50, 2, generator=g) * 180 - 90, torch.rand(50, 1, generator=g) * 6 - 3], dim=1)
    scores = model.log_likelihood(poses, observation)  # particles 180 m apart: no crop holds them all
    with torch.inference_mode():
        expected = tiny_net.score(observation.bev, features.F, poses, features.T_local_feat)
    torch.testing.assert_close(scores, expected)
    record = model.last
    assert record.aerial_version == 1 and not record.aerial_computed and record.num_outside == 0
    assert model.cache.stats.requests == 1 and model.cache.stats.computed == 0
    model.cache.invalidate()
    assert model.cache.current.F is features.F
    with pytest.raises(ValueError, match="whole map's features"):
        MapFeatureCache(features.in_region(SearchRegion.disc(np.zeros(2), 20.0), 0.0), world_map)


def noisy_map(seed: int = 0) -> GeoMap:
    """A 300 × 260 px random map (90 × 78 m) with a 40 px no-data strip on the west."""
    rng = np.random.default_rng(seed)
    valid = np.ones((300, 260), dtype=bool)
    valid[:, :40] = False
    return GeoMap(rng.integers(0, 255, (300, 260, 3), dtype=np.uint8), valid, epsg=32617,
                  west_utm=600000.0, north_utm=4480000.0, res_m_per_px=0.3)


def test_lazy_tiles_are_the_whole_map_encoding(tiny_net):
    geomap = noisy_map()
    whole = encode_map_features(tiny_net, geomap, tile_px=128, overlap_px=64)
    tiles = MapFeatureTiles(tiny_net, geomap, tile_px=128, overlap_px=64)
    assert tiles.shape == whole.shape == (75, 65) and tiles.tile_grid == (5, 5) and tiles.feature_dim == D
    torch.testing.assert_close(tiles.T_local_feat, whole.T_local_feat, rtol=0, atol=0)
    F_all, valid = tiles.read(0, 0, 65, 75)
    assert torch.equal(F_all, whole.F) and torch.equal(valid, whole.search_mask)
    assert tiles.stats.computed == 25 and tiles.stats.requests == 25
    # A window reaching past the map's edge: zeros beyond it, every tile from the cache.
    F_edge, valid_edge = tiles.read(-3, 70, 10, 80)
    assert torch.equal(F_edge[..., :5, 3:], whole.F[..., 70:75, :10]) and not F_edge[..., 5:, :].any()
    assert not F_edge[..., :3].any() and not valid_edge[:, :3].any() and tiles.stats.computed == 25
    # Tiles not needed read as zeros and are not encoded.
    fresh = MapFeatureTiles(tiny_net, geomap, tile_px=128, overlap_px=64)
    F_some, _ = fresh.read(0, 0, 65, 75, need=lambda i, j: (i, j) == (2, 3))
    assert fresh.stats.computed == 1 and torch.equal(F_some[..., 32:48, 48:64], whole.F[..., 32:48, 48:64])
    assert int(torch.count_nonzero(F_some.abs().sum(1))) == 16 * 16
    (x0, y0), (x1, y1) = fresh.tile_bounds_local(2, 3)
    np.testing.assert_allclose([x0, y1], geomap.pixel_to_local(np.array([192.0, 128.0])))  # its NW corner
    assert (x1 - x0, y1 - y0) == pytest.approx((64 * 0.3, 64 * 0.3))


def test_the_tile_cache_keeps_to_its_byte_budget(tiny_net):
    geomap = noisy_map()
    tile_bytes = D * 16 * 16 * 4 + 16 * 16  # features + mask of a full tile
    tiles = MapFeatureTiles(tiny_net, geomap, tile_px=128, overlap_px=64, cache_mb=3.5 * tile_bytes / 2**20)
    first, _ = tiles.read(0, 0, 65, 75)
    assert tiles.nbytes <= tiles.budget_bytes and tiles.stats.evicted >= 19 and tiles.stats.computed == 25
    tiles.read(48, 64, 65, 75)  # the last tile: still kept
    assert tiles.stats.computed == 25
    again, _ = tiles.read(0, 0, 16, 16)  # the first: evicted, encoded again, to the same features
    assert tiles.stats.computed == 26 and torch.equal(again, first[..., :16, :16])
    tiles.clear()
    assert tiles.nbytes == 0
    with pytest.raises(ValueError, match="cache_mb must be a finite number ≥ 0"):
        MapFeatureTiles(tiny_net, geomap, cache_mb=-1.0)
    with pytest.raises(ValueError, match="empty window"):
        tiles.read(5, 5, 5, 9)


def two_frames(tiny_net, world_map, world_log):
    model = LearnedObservationModel(tiny_net, world_map)
    bevs = [model.observe(world_log[i]).bev for i in (3, 4)]
    return bevs, relative_poses(np.stack([world_log[i].odom_pose for i in (3, 4)]))


def test_a_region_covering_a_small_map_gives_the_whole_map_search_exactly(tiny_net, world_map, world_log):
    bevs, T = two_frames(tiny_net, world_map, world_log)
    config = GlobalInitConfig(yaw_bins=12, top_k=3)
    whole = global_localize(tiny_net, encode_map_features(tiny_net, world_map), bevs, T, config)
    tiles = MapFeatureTiles(tiny_net, world_map)
    west, south, east, north = world_map.bounds_utm
    box = SearchRegion.box(world_map.utm_to_local(np.array([west, south])),
                           world_map.utm_to_local(np.array([east, north])))
    for region in (None, SearchRegion.whole_map(), box):
        result = global_localize(tiny_net, tiles, bevs, T, config, region=region)
        assert torch.equal(result.best_scores, whole.best_scores)
        assert [(m.pose_local.tolist(), m.score) for m in result.modes] == [(m.pose_local.tolist(), m.score)
                                                                            for m in whole.modes]
    assert tiles.stats.computed == tiles.tile_grid[0] * tiles.tile_grid[1]  # encoded once, reused twice
    assert result.tiles_encoded == 0 and result.searched_km2 == pytest.approx(0.04, rel=0.02)  # 200 m square
    assert set(result.timings_s) == {"features", "correlation", "refine", "total"}


def test_a_disc_search_on_tiles_encodes_only_its_tiles_and_scores_as_the_whole_map(tiny_net, world_map, world_log):
    bevs, T = two_frames(tiny_net, world_map, world_log)
    config = GlobalInitConfig(yaw_bins=12, top_k=3)
    truth = world_map.utm_to_local(np.asarray(world_log[4].gt_pose_utm[:2]))
    disc = SearchRegion.disc(truth + np.array([12.0, -9.0]), 30.0)
    reference = global_localize(tiny_net, encode_map_features(tiny_net, world_map), bevs, T, config, region=disc)
    tiles = MapFeatureTiles(tiny_net, world_map)
    result = global_localize(tiny_net, tiles, bevs, T, config, region=disc)
    all_tiles = tiles.tile_grid[0] * tiles.tile_grid[1]
    assert 0 < result.tiles_encoded == tiles.stats.computed < all_tiles / 3
    searched = torch.isfinite(result.best_scores)
    assert torch.equal(searched, torch.isfinite(reference.best_scores))
    # Skipped tiles lie beyond every searched position's reach: only the FFT's round-off differs.
    torch.testing.assert_close(result.best_scores[searched], reference.best_scores[searched], atol=1e-5, rtol=0)
    np.testing.assert_allclose(result.modes[0].pose_local, reference.modes[0].pose_local, atol=1e-9)
    assert result.modes[0].score == pytest.approx(reference.modes[0].score, abs=1e-6)
    # Searched: the coarse (stride 2) pixels holding a position of the disc; their centres lie within
    # half a coarse diagonal (1.7 m) of it.
    cr = torch.nonzero(searched).flip(1).double() + 0.5  # (M, 2) (col, row) centres on the search grid
    xy = cr @ result.T_local_feat[:2, :2].T + result.T_local_feat[:2, 2]
    distance = (xy - torch.tensor(disc.center_xy, dtype=torch.float64)).norm(dim=1)
    assert float(distance.max()) <= 30.0 + 2.4 / math.sqrt(2) and float(distance.max()) > 29.0
    assert result.searched_km2 == pytest.approx(math.pi * 30.0**2 / 1e6, rel=0.05)
    again = global_localize(tiny_net, tiles, bevs, T, config, region=disc)  # the console's repeated search
    assert again.tiles_encoded == 0 and torch.equal(again.best_scores, result.best_scores)


def test_region_searches_refuse_what_they_cannot_search(tiny_net, world_map):
    bev = random_bev(torch.Generator().manual_seed(9), 16, 0.3)
    T = torch.zeros(1, 3, dtype=torch.float64)
    tiles = MapFeatureTiles(tiny_net, world_map)
    with pytest.raises(ValueError, match=r"the map is 0.04 km²: give a region .* limited to 0.01 km²"):
        global_localize(tiny_net, tiles, [bev], T, max_whole_map_km2=0.01)
    with pytest.raises(ValueError, match=r"the search region \(disc of 50 m around \(5000.0, 0.0\), map-local\) lies "
                                         r"outside the map \(map-local x -100.1 … 100.3, y -100.4 … 100.0 m\)"):
        global_localize(tiny_net, tiles, [bev], T, region=SearchRegion.disc([5000.0, 0.0], 50.0))
    with pytest.raises(ValueError, match="region or near_local_xy and radius_m, not both"):
        global_localize(tiny_net, tiles, [bev], T, region=SearchRegion.whole_map(), near_local_xy=np.zeros(2),
                        radius_m=5.0)
    assert tiles.stats.computed == 0  # nothing encoded for a refused search
    geomap = noisy_map()
    strip = SearchRegion.disc(geomap.pixel_to_local(np.array([20.0, 150.0])), 4.0)  # inside the no-data strip
    with pytest.raises(ValueError, match="no searchable position in the region"):
        global_localize(tiny_net, MapFeatureTiles(tiny_net, geomap, tile_px=128), [bev], T, region=strip)


def test_coarsened_features_pool_unit_features():
    g = torch.Generator().manual_seed(7)
    features = map_features(torch.randn(1, D, 9, 8, generator=g), res_m=1.2)
    coarse = features.coarsened(2)
    assert coarse.F.shape == (1, D, 5, 4) and coarse.search_mask.shape == (5, 4)
    unit = F.normalize(features.F, dim=1)
    torch.testing.assert_close(coarse.F[..., 1, 2], unit[..., 2:4, 4:6].mean(dim=(-1, -2)))
    # The coarse pixel (0, 0) covers fine pixels (0, 0) … (1, 1): its centre is their common corner.
    corner = features.positions_local()[:2, :2].reshape(-1, 2).mean(0)
    np.testing.assert_allclose(coarse.positions_local()[0, 0].numpy(), corner.numpy())
    assert features.coarsened(1) is features


# ---------------------------------------------------------------------------------------- particles


def modes_fixture() -> list[PoseMode]:
    return [
        PoseMode(np.array([10.0, -5.0, 3.1]), 0.45, 6.0),
        PoseMode(np.array([-40.0, 22.0, 0.5]), 0.40, 5.0),
        PoseMode(np.array([3.0, 60.0, -1.0]), 0.20, 2.0),
    ]


def test_particles_from_modes_split_equally_and_spread_as_asked():
    n, sigma_xy, sigma_yaw = 3000, 1.5, 0.1
    particles = particles_from_modes(modes_fixture(), n, sigma_xy, sigma_yaw, torch.Generator().manual_seed(0),
                                     timestamp_s=12.5)
    poses = particles.poses.double()
    assert particles.num_particles == n and particles.timestamp_s == 12.5
    torch.testing.assert_close(particles.log_weights, torch.full((n,), -math.log(n)))
    assert bool((poses[:, 2] >= -math.pi).all() and (poses[:, 2] < math.pi).all())
    for k, mode in enumerate(modes_fixture()):
        block = poses[1000 * k : 1000 * (k + 1)]  # particles of mode k, in mode order
        assert bool(((block[:, :2] - torch.as_tensor(mode.pose_local[:2])).norm(dim=1) < 10 * sigma_xy).all())
        dyaw = se2.wrap_angle(block[:, 2] - mode.pose_local[2])  # mode 0 straddles ±π
        # Sample means within 4 standard errors, stds within 10 % (n = 1000 per mode).
        mean_error = (block[:, :2].mean(0) - torch.as_tensor(mode.pose_local[:2])).abs().max()
        assert float(mean_error) < 4 * sigma_xy / math.sqrt(1000)
        assert abs(float(dyaw.mean())) < 4 * sigma_yaw / math.sqrt(1000)
        assert float(block[:, :2].std(0).sub(sigma_xy).abs().max()) < 0.1 * sigma_xy
        assert abs(float(dyaw.std()) - sigma_yaw) < 0.1 * sigma_yaw


def test_particles_from_modes_by_softmax_of_the_scores():
    modes = modes_fixture()
    particles = particles_from_modes(modes, 100, 0.0, 0.0, torch.Generator().manual_seed(0), temperature=0.05)
    share = torch.softmax(torch.tensor([0.45, 0.40, 0.20]) / 0.05, 0)  # 0.730, 0.268, 0.002
    counts = [int((particles.poses[:, 0] == float(m.pose_local[0])).sum()) for m in modes]
    assert sum(counts) == 100 and counts == [73, 27, 0]
    assert all(abs(c - 100 * float(s)) < 1 for c, s in zip(counts, share))
    equal = particles_from_modes(modes, 100, 0.0, 0.0, torch.Generator().manual_seed(0))
    assert [int((equal.poses[:, 0] == float(m.pose_local[0])).sum()) for m in modes] == [34, 33, 33]


def test_particles_from_modes_rejects_bad_arguments():
    g = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="no modes"):
        particles_from_modes([], 10, 1.0, 0.1, g)
    with pytest.raises(ValueError, match="num_particles must be ≥ 1"):
        particles_from_modes(modes_fixture(), 0, 1.0, 0.1, g)
    with pytest.raises(ValueError, match="non-negative"):
        particles_from_modes(modes_fixture(), 10, -1.0, 0.1, g)
    with pytest.raises(ValueError, match="temperature must be positive"):
        particles_from_modes(modes_fixture(), 10, 1.0, 0.1, g, temperature=0.0)

"""Global initialisation: find the robot in a region of the map (or on a whole small map) from one or a
few frames, with no pose.

The filter's score of a pose (paper Eq. 3, `bevpf_core.networks.scoring`) is a weighted sum over BEV
cells of cos(G_cell, F(cell under the pose)). With the aerial features normalised per pixel, that sum
is linear in F, so for one heading θ the score at *every* position of a window of the map is one
cross-correlation of F with the BEV rotated by θ — computed here with FFTs over the window's
features, one correlation per heading bin:

    s_θ(p) ≈ Σ_cells w_c · ⟨Ĝ_c, F̂(p + A·R(θ)·P_c)⟩ / Z

(`Ĝ`, `F̂`: unit features; `w_c = sigmoid(C_c)`, zero off the valid cells under "valid_cells"; `P_c` the
cell centre in the robot frame; `A` map-local metres → feature pixels; `Z` the score's normaliser). The
BEV is splatted bilinearly onto the feature grid, which is exactly the bilinear sampling of the exact
score except that the exact score normalises the *interpolated* feature, not the four it interpolates:
the two agree exactly where the cells fall on feature-pixel centres and closely elsewhere
(`tests/localization/test_global_init.py` measures both).

Where: a `SearchRegion` (`bevpf_core.localization.search_region`) — a disc around a position, a box,
the k-sigma disc of a GPS fix — or the whole map when it is small (`WHOLE_MAP_MAX_KM2`). The aerial
features come from the map's `MapFeatureTiles` (`bevpf_core.localization.feature_cache`): only the
tiles that reach the region (grown by a BEV footprint's reach) are encoded, and they are kept under a
byte budget for the next search, so a console repeating searches in one area encodes them once. The
window searched is a slice of the whole-map encoding: on a small map, a region that covers it gives
the whole-map search's result exactly.

Steps: `global_localize` (the region's features → correlation over `yaw_bins` headings × the positions
of a grid `search_stride` feature pixels apart, max over headings, non-maximum suppression, then each
mode refined on the full grid with the exact score) → `particles_from_modes` (a mixture of Gaussians
as a `ParticleSet`). Several frames are combined through their odometry: each frame's BEV is placed
at its pose relative to a reference frame, so one correlation scores the mean of their scores for
every pose of the reference frame. A filter holding such a mixture must score each particle where it
is: `AerialFeatureCache(wide=tiles)` serves the spread cloud windows of the same tiles (any map), and
`MapFeatureCache` the whole map's features (small maps).

Cost (the demo map, 1 km² at 0.3 m/px, `lite`, one CPU thread, load average 2.7): encoding 6.6 s and
+85 MiB; one search with the defaults (72 headings, stride 2, 8 modes refined) 0.9 s from one frame,
1.3 s from five; stride 1 takes 7–9 s and +200 MiB for the same modes. In a region only its tiles
are encoded: a 500 m-radius disc of a 100 km² map (0.785 km², ~125 tiles) took 8.2–9.4 s from three
frames on one thread of a shared two-core machine (11 s per km² of region), 1.9 s when repeated
(`docs/results/robustness/search_time.md`).

Usage::

    tiles = MapFeatureTiles(net, geomap, device="cpu")                          # once per map
    bevs = [model.observe(frame).bev for frame in frames]                      # LearnedObservationModel
    region = SearchRegion.disc(geomap.utm_to_local(xy_utm), 500.0)
    result = global_localize(net, tiles, bevs, relative_poses(odom_poses), GlobalInitConfig(), region=region)
    particles = particles_from_modes(result.modes, 512, 1.5, 0.09, generator)  # poses of the last frame

Convention:
    Map-local metres (UTM − `GeoMap.origin_utm`), x east, y north, θ counter-clockwise from east;
    features on the map's pixel grid at 1/4 (`MapFeatures.T_local_feat`); candidate positions are the
    pixel centres of the search grid (`search_stride` = 2: 2.4 m apart at 0.3 m/px), headings the bin
    centres `−π + 2π·r/R`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from bevpf_core.config.localization import GlobalInitConfig
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.geo.geomap import GeoMap, MapCrop
from bevpf_core.geometry import se2
from bevpf_core.localization.feature_cache import AerialFeatures, CacheStats, MapFeatureTiles
from bevpf_core.localization.search_region import WHOLE_MAP_MAX_KM2, SearchRegion, check_whole_map
from bevpf_core.networks.aerial_encoder import AERIAL_FEATURE_STRIDE
from bevpf_core.networks.bev_grid import bev_cell_centres
from bevpf_core.networks.model import BevOutput, BevPatchNet

__all__ = [
    "GlobalInitConfig",
    "GlobalInitResult",
    "MapFeatureCache",
    "MapFeatureTiles",
    "MapFeatures",
    "PoseMode",
    "SearchRegion",
    "correlation_scores",
    "encode_map_features",
    "global_localize",
    "multi_frame_score",
    "particles_from_modes",
    "region_features",
    "relative_poses",
    "start_global",
    "yaw_bin_centres",
]

_EPS = 1e-6  # the scoring's norm floor (`bevpf_core.networks.scoring`)


# ------------------------------------------------------------------------------------- map features


@dataclass(frozen=True, eq=False)
class MapFeatures:
    """The aerial feature map of a whole `GeoMap` (or a window of it).

    Attributes:
        F: (1, D, H_f, W_f) aerial features on the network's device; feature pixel (c, r) covers map
            pixels [4c, 4c + 4) × [4r, 4r + 4) of the window's origin.
        T_local_feat: (3, 3) float64 feature pixel (col, row) → map-local metres (pixel centres at +0.5),
            on `F`'s device.
        search_mask: (H_f, W_f) bool, positions worth searching: at least half of the pixel's map pixels
            are valid (and, for a window of a region, inside the region).
        tile_px, overlap_px: the tiling it was encoded with.
        compute_s: wall time of the encoding (of the tiles it had to encode), seconds.
    """

    F: Tensor
    T_local_feat: Tensor
    search_mask: Tensor
    tile_px: int
    overlap_px: int
    compute_s: float

    @property
    def shape(self) -> tuple[int, int]:
        """(H_f, W_f)."""
        return int(self.F.shape[-2]), int(self.F.shape[-1])

    @property
    def res_m_per_px(self) -> float:
        """Side of a feature pixel, metres."""
        return float(self.T_local_feat[0, 0].abs())

    def positions_local(self) -> Tensor:
        """(H_f, W_f, 2) float64 map-local (x, y) of every feature-pixel centre (the candidate positions)."""
        height, width = self.shape
        f64 = dict(dtype=torch.float64, device=self.F.device)
        rows, cols = torch.meshgrid(torch.arange(height, **f64), torch.arange(width, **f64), indexing="ij")
        cr1 = torch.stack([cols + 0.5, rows + 0.5, torch.ones_like(cols)], dim=-1)  # (H_f, W_f, 3)
        return (cr1 @ self.T_local_feat.T)[..., :2]

    def coarsened(self, stride: int) -> MapFeatures:
        """The features on a grid `stride` times coarser (for a cheaper first search).

        Each coarse pixel holds the mean of the unit features of its `stride × stride` block (partial
        blocks at the far edges: of the pixels they have); a coarse position is searchable when any of
        its block is. Scores on it are those of a slightly blurred map: rank candidates with them, then
        refine on the full grid.
        """
        if stride < 1:
            raise ValueError(f"stride must be ≥ 1, got {stride}")
        if stride == 1:
            return self
        unit = F.normalize(self.F.float(), dim=1, eps=_EPS)
        pooled = F.avg_pool2d(unit, stride, ceil_mode=True)  # (1, D, ⌈H_f/s⌉, ⌈W_f/s⌉)
        mask = F.max_pool2d(self.search_mask[None, None].float(), stride, ceil_mode=True)[0, 0] > 0
        scale = torch.diag(torch.tensor([float(stride), float(stride), 1.0], dtype=torch.float64, device=self.F.device))
        return replace(self, F=pooled, T_local_feat=self.T_local_feat @ scale, search_mask=mask)

    def in_region(self, region: SearchRegion, margin_m: float, *, align: int = 1) -> MapFeatures:
        """The features a search of a region needs: its positions searchable, features `margin_m` beyond.

        Args:
            region: where to search (map-local); the whole map keeps every position.
            margin_m: features are kept this much farther out (the reach of a BEV footprint), so that
                scores at the region's positions are those of the whole map.
            align: the window starts on a multiple of this many feature pixels (the search stride:
                the coarse grid is then the whole map's).

        Returns:
            A `MapFeatures` over the sub-grid (a view of `F`; same tiling), `search_mask` limited to the region.

        Raises:
            ValueError: the region does not overlap the map's features.
        """
        c0, r0, c1, r1 = _region_window(self.T_local_feat, self.shape, region, margin_m, align)
        sub = replace(self, F=self.F[..., r0:r1, c0:c1], T_local_feat=self.T_local_feat @ _shift(c0, r0, self.F.device),
                      search_mask=self.search_mask[r0:r1, c0:c1])
        return replace(sub, search_mask=sub.search_mask & region.contains(sub.positions_local()))


def _shift(col0: int, row0: int, device: torch.device) -> Tensor:
    shift = torch.eye(3, dtype=torch.float64, device=device)
    shift[0, 2], shift[1, 2] = float(col0), float(row0)
    return shift


def _region_window(
    T_local_feat: Tensor, shape: tuple[int, int], region: SearchRegion, margin_m: float, align: int
) -> tuple[int, int, int, int]:
    """The grid pixels `(col0, row0, col1, row1)` (half-open, inside `shape`) holding `region` grown by
    `margin_m`, `col0` and `row0` rounded down to multiples of `align`.

    Raises:
        ValueError: a negative margin, or the region does not overlap the grid.
    """
    if not margin_m >= 0:
        raise ValueError(f"margin_m must be non-negative, got {margin_m}")
    height, width = shape
    bounds = region.bounds
    if bounds is None:
        return 0, 0, width, height
    x0, y0, x1, y1 = bounds
    corners = torch.tensor([[x0 - margin_m, y0 - margin_m], [x1 + margin_m, y1 + margin_m]], dtype=torch.float64)
    T_feat_local = torch.linalg.inv(T_local_feat.cpu())
    cr = corners @ T_feat_local[:2, :2].T + T_feat_local[:2, 2]  # (2, 2) continuous (col, row)
    # Clamped just beyond the grid first: a region far off the map (or huge) must not overflow an int.
    cols = cr[:, 0].nan_to_num(nan=-1.0).clamp(-1.0, width + 1.0)
    rows = cr[:, 1].nan_to_num(nan=-1.0).clamp(-1.0, height + 1.0)
    c0 = max(int(math.floor(float(cols.min()))), 0) // align * align
    r0 = max(int(math.floor(float(rows.min()))), 0) // align * align
    c1, r1 = min(int(math.ceil(float(cols.max()))), width), min(int(math.ceil(float(rows.max()))), height)
    if c0 >= c1 or r0 >= r1:
        extent = torch.tensor([[0.0, 0.0], [float(width), float(height)]], dtype=torch.float64)
        xy = extent @ T_local_feat.cpu()[:2, :2].T + T_local_feat.cpu()[:2, 2]
        raise ValueError(
            f"the search region ({region.describe()}, map-local) lies outside the map (map-local x "
            f"{float(xy[:, 0].min()):.1f} … {float(xy[:, 0].max()):.1f}, y {float(xy[:, 1].min()):.1f} … "
            f"{float(xy[:, 1].max()):.1f} m)"
        )
    return c0, r0, c1, r1


def region_features(
    tiles: MapFeatureTiles,
    region: SearchRegion,
    margin_m: float,
    *,
    align: int = 1,
    max_whole_map_km2: float = WHOLE_MAP_MAX_KM2,
    progress: Callable[[int, int], None] | None = None,
) -> MapFeatures:
    """The features a search of a region needs, encoding only the tiles that reach the region.

    The same as `encode_map_features(...).in_region(region, margin_m, align=align)` — to the bit: the
    tiles are the whole-map encoding's — without encoding the rest of the map; tiles that do not reach
    the region grown by `margin_m` read as zeros (no searched position's score reads them).

    Args:
        tiles: the map's tiles (kept between calls: a repeated search in the same area encodes nothing).
        region: where to search (map-local).
        margin_m, align: see `MapFeatures.in_region`.
        max_whole_map_km2: a whole-map region is refused on a larger map (`check_whole_map`).
        progress: called with (tiles done, tiles needed) after each tile.

    Raises:
        ValueError: a whole-map region on a large map, or a region that does not overlap the map.
    """
    start = time.perf_counter()
    if region.kind == "map":
        height, width = tiles.geomap.shape
        check_whole_map(height * width * tiles.geomap.res_m_per_px**2 / 1e6, max_whole_map_km2)
    c0, r0, c1, r1 = _region_window(tiles.T_local_feat, tiles.shape, region, margin_m, align)

    def reaches(i: int, j: int) -> bool:
        return region.intersects_box(*tiles.tile_bounds_local(i, j), margin_m)

    F_window, valid = tiles.read(c0, r0, c1, r1, need=reaches, progress=progress)
    features = MapFeatures(F_window, tiles.window_transform(c0, r0), valid, tiles.tile_px, tiles.overlap_px,
                           time.perf_counter() - start)
    return replace(features, search_mask=valid & region.contains(features.positions_local()))


class MapFeatureCache:
    """An aerial-feature source for `LearnedObservationModel` that serves the whole map's features.

    The runner's `AerialFeatureCache` scores the particles on one crop around their weighted mean, which
    is right for one tight cloud but not for the particles of a global initialisation or a recovery,
    spread over modes hundreds of metres apart: the crop around their mean holds few of them, and the
    others would read zero features. With the whole map's features every particle is scored where it
    is (`grid_sample` reads the map's F in place; the cost per particle is the crop's). It has the
    cache's interface (`get`, `current`, `invalidate`, `restore`, `stats`); nothing is ever recomputed.
    For maps too large to hold whole, `AerialFeatureCache(wide=MapFeatureTiles(...))` serves a spread
    cloud windows of the map's tiles instead.

    Args:
        features: `encode_map_features` of `geomap` (the whole map, not a window).
        geomap: the map (its pixels stand for the "crop" of the served `AerialFeatures`: `full_raster`,
            so a small map).
    """

    def __init__(self, features: MapFeatures, geomap: GeoMap) -> None:
        height, width = features.shape
        if (height, width) != (-(-geomap.shape[0] // AERIAL_FEATURE_STRIDE), -(-geomap.shape[1] // AERIAL_FEATURE_STRIDE)):
            raise ValueError(
                f"MapFeatureCache needs the whole map's features: {height}×{width} feature pixels do not cover "
                f"the {geomap.shape[0]}×{geomap.shape[1]} px map"
            )
        T_local_crop = geomap.T_local_pixel
        image, valid = geomap.full_raster()
        crop = MapCrop(
            image=image, valid=valid, T_local_crop=T_local_crop,
            T_crop_local=np.linalg.inv(T_local_crop), offset_px=(0, 0), res_m_per_px=geomap.res_m_per_px,
        )
        self.stats = CacheStats()
        self._features = AerialFeatures(features.F, features.T_local_feat, crop, 1, features.compute_s)

    @property
    def current(self) -> AerialFeatures:
        """The map's features (always the same)."""
        return self._features

    def invalidate(self) -> None:
        """Nothing to forget: the features cover the whole map."""

    def restore(self, features: AerialFeatures | None) -> None:
        """Nothing to restore: the features never change."""

    def get(self, pose_local: np.ndarray, poses_local: Tensor, weights: Tensor | None = None) -> AerialFeatures:
        """The map's features, whatever the particles (the arguments are the cache's, unused)."""
        self.stats.requests += 1
        return self._features


def encode_map_features(
    net: BevPatchNet,
    geomap: GeoMap,
    *,
    device: torch.device | str = "cpu",
    tile_px: int | None = None,
    overlap_px: int = 64,
    progress: bool = False,
) -> MapFeatures:
    """Encode a whole map's aerial features in overlapping tiles (`MapFeatureTiles`, nothing kept).

    Each tile is a `GeoMap.crop` of `tile_px` pixels of which the centre is kept (see `MapFeatureTiles`);
    for large maps search regions instead (`global_localize` on `MapFeatureTiles` with a `SearchRegion`).

    Args:
        net: the network (its aerial encoder and `config.aerial_crop_px`).
        geomap: the orthophoto.
        device: where the network runs and the features are kept.
        tile_px: tile side in map pixels; default the network's aerial crop.
        overlap_px: overlap of neighbouring tiles in map pixels.
        progress: show a tqdm bar.

    Returns:
        The `MapFeatures` of the map: (1, D, ⌈H/4⌉, ⌈W/4⌉), feature pixel (0, 0) on map pixel (0, 0).

    Raises:
        ValueError: a tiling that breaks the phase (the kept step and half the overlap must be
            multiples of the backbone's largest stride) or leaves nothing to keep.
    """
    from tqdm import tqdm

    tiles = MapFeatureTiles(net, geomap, device=device, tile_px=tile_px, overlap_px=overlap_px, cache_mb=0.0)
    with tqdm(total=tiles.tile_grid[0] * tiles.tile_grid[1], desc="map features", unit="tile",
              disable=not progress) as bar:
        return region_features(tiles, SearchRegion.whole_map(), 0.0, max_whole_map_km2=math.inf,
                               progress=lambda done, total: bar.update(1))


# ------------------------------------------------------------------------------------- frames


def relative_poses(odom_poses: np.ndarray | Tensor, ref_index: int = -1) -> Tensor:
    """Poses of several frames' robot in the robot frame of one of them, from their odometry.

    Args:
        odom_poses: (K, 3) odometry poses (x, y, θ) of the frames (odometry frame).
        ref_index: the reference frame (default the last: the modes are then the current pose).

    Returns:
        (K, 3) float64 `T_ref_robot_k = T_odom_ref⁻¹ ⊕ T_odom_k` (the reference's own row is identity).
    """
    poses = torch.as_tensor(np.asarray(odom_poses, dtype=np.float64))
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] == 0:
        raise ValueError(f"odom_poses must have shape (K, 3) with K ≥ 1, got {tuple(poses.shape)}")
    return se2.relative(poses[ref_index].expand_as(poses), poses)


def _check_frames(bevs: Sequence[BevOutput], T_ref_robot: Tensor) -> Tensor:
    if len(bevs) == 0:
        raise ValueError("global_localize needs at least one frame's BEV")
    T = torch.as_tensor(T_ref_robot, dtype=torch.float64)
    if T.shape != (len(bevs), 3):
        raise ValueError(f"T_ref_robot must have shape ({len(bevs)}, 3), one pose per BEV, got {tuple(T.shape)}")
    for k, bev in enumerate(bevs):
        if bev.G.shape[0] != 1:
            raise ValueError(f"bevs[{k}] must hold one frame (B = 1), got B = {bev.G.shape[0]}")
    return T


@dataclass(frozen=True, eq=False)
class _Template:
    """All scored BEV cells of K frames in the reference robot frame, with their weighted unit features.

    Attributes:
        xy_m: (V, 2) float64 cell centres (x forward, y left) in the reference robot frame.
        values: (V, D) `w_c · Ĝ_c / (Z_k · K)`: the correlation of these with unit aerial features at a pose
            is the mean over the frames of their (approximate) scores.
    """

    xy_m: Tensor
    values: Tensor


def _template(bevs: Sequence[BevOutput], T_ref_robot: Tensor, normalization: str, device: torch.device) -> _Template:
    xy, values = [], []
    for bev, T in zip(bevs, T_ref_robot):
        _, channels, bev_h, bev_w = bev.G.shape
        G_unit = F.normalize(bev.G[0].float(), dim=0, eps=_EPS).reshape(channels, -1)  # (D, H_b·W_b)
        weight = torch.sigmoid(bev.C_logits[0, 0].float()).reshape(-1)  # (H_b·W_b,)
        if normalization == "valid_cells":
            keep = bev.valid[0, 0].reshape(-1)
            denom = max(int(keep.sum()), 1)
        else:
            keep = torch.ones_like(weight, dtype=torch.bool)
            denom = bev_h * bev_w
        res = float(bev.res_m_per_px[0])
        cells = bev_cell_centres(bev_h, bev_w, res, device=keep.device, dtype=torch.float64).reshape(-1, 2)
        xy.append(se2.transform_points(T.to(cells), cells[keep]))  # (V_k, 2) in the reference frame
        values.append((G_unit[:, keep] * weight[keep]).T / (denom * len(bevs)))  # (V_k, D)
    return _Template(torch.cat(xy).to(device), torch.cat(values).to(device))


def _reach_m(bevs: Sequence[BevOutput], T_ref_robot: Tensor) -> float:
    """The farthest any BEV cell of the frames lies from the reference pose, metres."""
    reach = 0.0
    for bev, T in zip(bevs, T_ref_robot):
        bev_h, bev_w = bev.G.shape[-2:]
        extent = math.hypot(bev_h, bev_w / 2 + 1) * float(bev.res_m_per_px[0])
        reach = max(reach, extent + float(T[:2].norm()))
    return reach


def yaw_bin_centres(yaw_bins: int) -> Tensor:
    """(R,) float64 heading bin centres `−π + 2π·r/R`, radians."""
    return -math.pi + 2.0 * math.pi * torch.arange(yaw_bins, dtype=torch.float64) / yaw_bins


# ------------------------------------------------------------------------------------- correlation


def _splat_kernel(template: _Template, yaw_rad: float, A_feat_local: Tensor) -> tuple[Tensor, int, int]:
    """The template rotated by `yaw_rad`, splatted bilinearly onto integer feature-pixel offsets.

    Returns:
        kernel (D, k_h, k_w) and the (row, col) offset of its element (0, 0) from the pose's pixel.
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64, device=A_feat_local.device)
    delta = template.xy_m @ (A_feat_local @ R).T  # (V, 2) feature-pixel offsets (col, row) of the cells
    base = torch.floor(delta)
    frac = (delta - base).to(template.values.dtype)
    base = base.long()
    col0, row0 = int(base[:, 0].min()), int(base[:, 1].min())
    k_w = int(base[:, 0].max()) - col0 + 2
    k_h = int(base[:, 1].max()) - row0 + 2
    kernel = template.values.new_zeros(template.values.shape[1], k_h * k_w)  # (D, k_h·k_w)
    index = (base[:, 1] - row0) * k_w + (base[:, 0] - col0)  # (V,) flat index of the top-left neighbour
    fc, fr = frac[:, 0:1], frac[:, 1:2]
    for offset, w in ((0, (1 - fc) * (1 - fr)), (1, fc * (1 - fr)), (k_w, (1 - fc) * fr), (k_w + 1, fc * fr)):
        kernel.index_add_(1, index + offset, (template.values * w).T)
    return kernel.reshape(-1, k_h, k_w), row0, col0


def _fast_len(n: int) -> int:
    """The smallest 2^a·3^b·5^c ≥ n (sizes the FFT handles fastest)."""
    size = max(int(n), 1)
    while True:
        m = size
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return size
        size += 1


def _spectrum(x: Tensor, size: tuple[int, int]) -> Tensor:
    """2-D FFT of (D, h, w) real `x` zero-padded to `size` = (L_h, L_w), as (D, L_w/2 + 1, L_h) complex."""
    rows = torch.fft.rfft(x, n=size[1], dim=-1)  # (D, h, L_w/2 + 1): only the h rows of x
    return torch.fft.fft(rows.transpose(-1, -2).contiguous(), n=size[0], dim=-1)


def correlation_scores(
    features: MapFeatures,
    bevs: Sequence[BevOutput],
    T_ref_robot: Tensor,
    yaws_rad: Tensor,
    *,
    normalization: str = "valid_cells",
) -> tuple[Tensor, Tensor]:
    """The (approximate) score of every feature-pixel position for each heading, reduced over headings.

    Args:
        features: the map's (or a window's) aerial features.
        bevs: K frames' BEVs (B = 1 each).
        T_ref_robot: (K, 3) each frame's robot pose in the reference frame (`relative_poses`).
        yaws_rad: (R,) headings of the reference frame to try.
        normalization: the network's `config.score_normalization`.

    Returns:
        best: (H_f, W_f) float32 maximum over the headings of the mean score of the K frames at the
            reference pose (feature-pixel centre, heading); equals `multi_frame_score` up to interpolation.
        best_index: (H_f, W_f) int64 index into `yaws_rad` of that maximum.
    """
    T_ref_robot = _check_frames(bevs, T_ref_robot)
    device = features.F.device
    template = _template(bevs, T_ref_robot, normalization, device)
    A = torch.linalg.inv(features.T_local_feat)[:2, :2]  # map-local metres → feature pixels
    reach = int(math.ceil(float(torch.linalg.matrix_norm(A, ord=2)) * float(template.xy_m.norm(dim=1).max()))) + 2
    height, width = features.shape
    size = (_fast_len(height + reach + 1), _fast_len(width + reach + 1))  # no circular wrap-around into the map
    F_unit = F.normalize(features.F[0].float(), dim=0, eps=_EPS)
    # Spectra are kept column-major, (D, L_w/2 + 1, L_h), so that both FFT passes and the channel sum run
    # over contiguous memory (a strided or lazily conjugated operand made the sum ~20× slower on CPU);
    # the map's spectrum is stored conjugated: Σ_d conj(F̂_d)·K̂_d = conj(Σ_d F̂_d·conj(K̂_d)).
    spectrum_conj = _spectrum(F_unit, size).conj().resolve_conj()
    best = torch.full((height, width), -math.inf, device=device)
    best_index = torch.zeros((height, width), dtype=torch.long, device=device)
    for r, yaw in enumerate(yaws_rad.tolist()):
        kernel, row0, col0 = _splat_kernel(template, yaw, A)
        product = torch.einsum("dwh,dwh->wh", spectrum_conj, _spectrum(kernel, size)).conj()  # (L_w/2 + 1, L_h)
        corr = torch.fft.irfft(torch.fft.ifft(product, dim=-1).T, n=size[1], dim=-1)  # (L_h, L_w)
        # corr[s] = Σ_q kernel[q] · F[q + s]; the pose at pixel p reads kernel element q at p + q + (row0, col0).
        scores = torch.roll(corr, shifts=(-row0, -col0), dims=(0, 1))[:height, :width]
        better = scores > best
        best = torch.where(better, scores, best)
        best_index = torch.where(better, torch.full_like(best_index, r), best_index)
    return best, best_index


def multi_frame_score(
    net: BevPatchNet, features: MapFeatures, bevs: Sequence[BevOutput], T_ref_robot: Tensor, poses_local: Tensor
) -> Tensor:
    """The exact score (`BevPatchNet.score`) of reference poses, averaged over K frames.

    Args:
        net: the network (its scoring and normalisation).
        features: the aerial features scored on.
        bevs: K frames' BEVs (B = 1 each).
        T_ref_robot: (K, 3) each frame's robot pose in the reference frame.
        poses_local: (N, 3) reference poses (map-local).

    Returns:
        (N,) float32 mean over the frames of the score of `pose ⊕ T_ref_robot_k`.
    """
    T_ref_robot = _check_frames(bevs, T_ref_robot)
    poses = poses_local.to(torch.float64)
    with torch.inference_mode():
        scores = [
            net.score(bev, features.F, se2.compose(poses, T.to(poses).expand_as(poses)).float(), features.T_local_feat)
            for bev, T in zip(bevs, T_ref_robot)
        ]
        return torch.stack(scores).float().mean(dim=0)


# ------------------------------------------------------------------------------------- modes


@dataclass(frozen=True)
class PoseMode:
    """One candidate pose of the global search.

    Attributes:
        pose_local: (3,) float64 (x, y, θ) map-local pose of the reference frame.
        score: its mean score over the frames (exact, after refinement), in [−1, 1].
        z: (score − mean) / std of the best-over-headings scores of all searched positions: how far
            the mode stands out of the map's background.
    """

    pose_local: np.ndarray
    score: float
    z: float


@dataclass(frozen=True, eq=False)
class GlobalInitResult:
    """The outcome of `global_localize`.

    Attributes:
        modes: the modes, best first (at most `top_k`; fewer when the region has fewer separate peaks).
        best_scores: (H_f, W_f) max over headings of the correlation score at each position (−inf where
            not searched), on the search grid (`search_stride` × the features' pixels) of the window searched.
        best_yaw_rad: (H_f, W_f) float64 heading of that maximum.
        T_local_feat: (3, 3) float64 the grid's pixel → map-local transform.
        background_mean, background_std: mean and std of `best_scores` over the searched positions.
        region: the region searched (map-local).
        searched_km2: the area of the positions searched (valid map inside the region), km².
        tiles_encoded: map tiles encoded for this search (0: all came from the cache, or features given whole).
        timings_s: seconds per stage ("features": encoding the region's tiles, "correlation", "refine", "total").
    """

    modes: tuple[PoseMode, ...]
    best_scores: Tensor
    best_yaw_rad: Tensor
    T_local_feat: Tensor
    background_mean: float
    background_std: float
    region: SearchRegion
    searched_km2: float
    tiles_encoded: int
    timings_s: dict[str, float]


def _peaks(scores: Tensor, radius_px: float, top_k: int) -> list[tuple[int, int]]:
    """(row, col) of up to `top_k` maxima of a score map, each farther than `radius_px` from every better one."""
    r = max(int(math.ceil(radius_px)), 1)
    pooled = F.max_pool2d(scores[None, None], 2 * r + 1, stride=1, padding=r)[0, 0]
    is_peak = (scores >= pooled) & torch.isfinite(scores)
    flat = torch.nonzero(is_peak.reshape(-1)).squeeze(1)
    order = flat[torch.argsort(scores.reshape(-1)[flat], descending=True)]
    width = scores.shape[1]
    picked: list[tuple[int, int]] = []
    for index in order.tolist():
        row, col = divmod(index, width)
        if all((row - pr) ** 2 + (col - pc) ** 2 > radius_px**2 for pr, pc in picked):
            picked.append((row, col))
            if len(picked) == top_k:
                break
    return picked


def _refine(
    net: BevPatchNet,
    features: MapFeatures,
    bevs: Sequence[BevOutput],
    T_ref_robot: Tensor,
    pose: Tensor,
    half_xy_m: float,
    half_yaw_rad: float,
    steps: int,
) -> tuple[Tensor, float]:
    """The best pose (exact score) on a `steps`³ grid around `pose` (3,) float64, and its score."""
    if half_xy_m > 0 and steps > 1:
        offsets = torch.linspace(-1.0, 1.0, steps, dtype=torch.float64)
    else:
        offsets = torch.zeros(1, dtype=torch.float64)
    dx, dy, dt = torch.meshgrid(offsets * half_xy_m, offsets * half_xy_m, offsets * half_yaw_rad, indexing="ij")
    candidates = pose + torch.stack([dx, dy, dt], dim=-1).reshape(-1, 3)
    candidates[:, 2] = se2.wrap_angle(candidates[:, 2])
    scores = multi_frame_score(net, features, bevs, T_ref_robot, candidates).cpu()
    best = int(torch.argmax(scores))
    return candidates[best], float(scores[best])


def global_localize(
    net: BevPatchNet,
    features: MapFeatures | MapFeatureTiles,
    bevs: Sequence[BevOutput],
    T_ref_robot: Tensor | np.ndarray,
    config: GlobalInitConfig | None = None,
    *,
    region: SearchRegion | None = None,
    near_local_xy: np.ndarray | None = None,
    radius_m: float | None = None,
    max_whole_map_km2: float = WHOLE_MAP_MAX_KM2,
    progress: Callable[[int, int], None] | None = None,
) -> GlobalInitResult:
    """Search a region of the map (or the whole map) for the reference frame's pose.

    Args:
        net: the network whose BEVs these are (its score normalisation is used).
        features: the map's aerial features: `MapFeatureTiles` (encoded lazily, only the tiles the
            region needs, kept for the next search), or `encode_map_features` of the whole map (or a
            `MapFeatures` window of it).
        bevs: K ≥ 1 frames' BEVs (`LearnedObservationModel.observe(frame).bev`), B = 1 each.
        T_ref_robot: (K, 3) each frame's robot pose in the reference frame (`relative_poses(odom)`;
            a single frame: `[[0, 0, 0]]`).
        config: search parameters (`yaw_bins`, `top_k`, `nms_radius_m`, refinement); default `GlobalInitConfig()`.
        region: where to search (map-local); None: all of `features` — the whole map, which on
            `MapFeatureTiles` is refused beyond `max_whole_map_km2`.
        near_local_xy, radius_m: the same as `region=SearchRegion.disc(near_local_xy, radius_m)`; both or
            neither, and not with `region`.
        max_whole_map_km2: the largest map searched whole from `MapFeatureTiles`.
        progress: called with (tiles done, tiles needed) while the region's tiles are encoded.

    Returns:
        The `GlobalInitResult`; `modes` are poses of the reference frame, best first; its score maps
        cover the searched window.

    Raises:
        ValueError: no frame, mismatched shapes, `near_local_xy` / `radius_m` given alone or with
            `region`, a whole-map search of a large map, a region off the map, or no searchable position.
    """
    config = GlobalInitConfig() if config is None else config
    start = time.perf_counter()
    T_ref_robot = _check_frames(bevs, torch.as_tensor(np.asarray(T_ref_robot, dtype=np.float64)))
    if (near_local_xy is None) != (radius_m is None):
        raise ValueError("global_localize: give both near_local_xy and radius_m, or neither")
    if radius_m is not None:
        if region is not None:
            raise ValueError("global_localize: give region or near_local_xy and radius_m, not both")
        region = SearchRegion.disc(np.asarray(near_local_xy, dtype=np.float64), radius_m)
    region = SearchRegion.whole_map() if region is None else region
    # The refinement's half-width spans at least one coarse pixel; the features are kept as far beyond
    # the searched positions as their scores and the refinement's read (a footprint, plus slack).
    feature_res = features.res_m_per_px
    half_xy_m = config.refine_xy_m
    if config.search_stride > 1:
        half_xy_m = max(config.refine_xy_m, config.search_stride * feature_res / 2)
    margin_m = _reach_m(bevs, T_ref_robot) + half_xy_m + 2 * feature_res
    tiles_encoded = 0
    if isinstance(features, MapFeatureTiles):
        tiles, encoded_before = features, features.stats.computed
        features = region_features(tiles, region, margin_m, align=config.search_stride,
                                   max_whole_map_km2=max_whole_map_km2, progress=progress)
        tiles_encoded = tiles.stats.computed - encoded_before
    elif region.kind != "map":
        features = features.in_region(region, margin_m, align=config.search_stride)
    features_s = time.perf_counter() - start
    if not bool(features.search_mask.any()):
        raise ValueError(f"global_localize: no searchable position in the region ({region.describe()}, map-local): "
                         "it holds no valid map pixels")
    yaws = yaw_bin_centres(config.yaw_bins)
    grid = features.coarsened(config.search_stride)
    best, best_index = correlation_scores(grid, bevs, T_ref_robot, yaws, normalization=net.config.score_normalization)
    best = torch.where(grid.search_mask, best, torch.full_like(best, -math.inf))
    correlation_s = time.perf_counter() - start - features_s
    searched = best[grid.search_mask]
    mean, std = float(searched.mean()), float(searched.std()) if searched.numel() > 1 else 0.0
    positions = grid.positions_local()
    yaw_map = yaws.to(best.device)[best_index]
    modes = []
    for row, col in _peaks(best, config.nms_radius_m / grid.res_m_per_px, config.top_k):
        pose = torch.cat([positions[row, col].cpu(), yaw_map[row, col].cpu().reshape(1)])
        pose, score = _refine(
            net, features, bevs, T_ref_robot, pose, half_xy_m, math.pi / config.yaw_bins, config.refine_steps
        )
        modes.append(PoseMode(pose.numpy(), score, (score - mean) / std if std > 0 else 0.0))
    modes.sort(key=lambda m: -m.score)
    total_s = time.perf_counter() - start
    return GlobalInitResult(
        modes=tuple(modes),
        best_scores=best,
        best_yaw_rad=yaw_map,
        T_local_feat=grid.T_local_feat,
        background_mean=mean,
        background_std=std,
        region=region,
        searched_km2=int(features.search_mask.sum()) * features.res_m_per_px**2 / 1e6,
        tiles_encoded=tiles_encoded,
        timings_s={"features": features_s, "correlation": correlation_s, "refine": total_s - features_s - correlation_s,
                   "total": total_s},
    )


# ------------------------------------------------------------------------------------- particles


def particles_from_modes(
    modes: Sequence[PoseMode],
    num_particles: int,
    sigma_xy_m: float,
    sigma_yaw_rad: float,
    generator: torch.Generator,
    *,
    temperature: float | None = None,
    timestamp_s: float = 0.0,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> ParticleSet:
    """Equally weighted particles drawn from a mixture of Gaussians at the modes.

    Args:
        modes: the modes (`GlobalInitResult.modes`).
        num_particles: N.
        sigma_xy_m: std of each component in x and y (m).
        sigma_yaw_rad: std of its heading (rad).
        generator: source of the samples (drawn on its device, then moved to `device`).
        temperature: particles per mode ∝ softmax(score / temperature); None: as equal as N allows.
            Counts are rounded by largest remainder (they sum to N; the better mode wins ties).
        timestamp_s: the set's timestamp.
        device, dtype: of the set.

    Returns:
        A `ParticleSet` of N particles, uniform log-weights, headings wrapped.

    Raises:
        ValueError: no modes, N < 1, a negative std or a non-positive temperature.
    """
    if len(modes) == 0:
        raise ValueError("particles_from_modes: no modes to seed particles at")
    if num_particles < 1:
        raise ValueError(f"num_particles must be ≥ 1, got {num_particles}")
    if sigma_xy_m < 0 or sigma_yaw_rad < 0:
        raise ValueError(f"sigma_xy_m and sigma_yaw_rad must be non-negative, got {sigma_xy_m}, {sigma_yaw_rad}")
    if temperature is not None and not temperature > 0:
        raise ValueError(f"temperature must be positive or None, got {temperature}")
    scores = torch.tensor([m.score for m in modes], dtype=torch.float64)
    share = torch.full_like(scores, 1.0 / len(modes)) if temperature is None else torch.softmax(scores / temperature, 0)
    exact = share * num_particles
    counts = torch.floor(exact).long()
    remainder = exact - counts
    extra = num_particles - int(counts.sum())
    # Largest remainder first; among equal remainders the better-scoring (earlier) mode.
    order = sorted(range(len(modes)), key=lambda i: (-float(remainder[i]), i))
    for i in order[:extra]:
        counts[i] += 1
    centres = torch.as_tensor(np.stack([m.pose_local for m in modes]), dtype=torch.float64)
    centres = centres.repeat_interleave(counts, dim=0)  # (N, 3)
    sigma = torch.tensor([sigma_xy_m, sigma_xy_m, sigma_yaw_rad], dtype=torch.float64)
    eps = torch.randn(num_particles, 3, generator=generator, device=generator.device, dtype=torch.float64).cpu()
    poses = centres + sigma * eps
    poses[:, 2] = se2.wrap_angle(poses[:, 2])
    poses = poses.to(device, dtype)
    log_weights = torch.full((num_particles,), -math.log(num_particles), dtype=dtype, device=poses.device)
    return ParticleSet(poses=poses, log_weights=log_weights, timestamp_s=float(timestamp_s))


def start_global(
    stepper: Any,
    net: BevPatchNet,
    features: MapFeatures | MapFeatureTiles,
    config: GlobalInitConfig,
    *,
    start: int = 0,
    num_particles: int | None = None,
    region: SearchRegion | None = None,
) -> tuple[Any, GlobalInitResult]:
    """Globally initialise a `RunStepper`'s particle filter: search frames `start … start + config.frames − 1`
    of its log, seed particles at the modes and start the filter at the last of those frames.

    Args:
        stepper: a `bevpf_core.localization.runner.RunStepper` whose localizer is a `ParticleFilterLocalizer`
            on a `LearnedObservationModel` (or a `ScoreTap` around one) that scores every mode's particles
            where they are: on `MapFeatureCache(features)`, or on `AerialFeatureCache(wide=features)` for tiles.
        net: the network; config: the search.
        features: the stepper's map's features: `encode_map_features` (whole), or its `MapFeatureTiles`.
        start: the first frame searched.
        num_particles: N; default `config.num_particles`, else the filter's `num_particles`.
        region: where to search (map-local, `global_localize`); None: the whole map.

    Returns:
        The `FrameResult` of the frame the filter started at, and the search's `GlobalInitResult`.

    Raises:
        ValueError: the localizer is not a particle filter, the log has no frame at `start`, or the
            search refuses the region (`global_localize`).
    """
    localizer = stepper.localizer
    model = getattr(localizer, "model", None)
    if model is None or not hasattr(model, "observe"):
        raise ValueError("global initialisation needs the BEV-Patch-PF method (a particle filter on the learned model)")
    if not 0 <= start < len(stepper.log):
        raise ValueError(f"global initialisation: frame {start} is outside the log's {len(stepper.log)} frames")
    indices = range(start, min(start + config.frames, len(stepper.log)))
    frames = [stepper.log[i] for i in indices]
    bevs = [model.observe(frame).bev for frame in frames]
    odom = np.stack([np.asarray(f.odom_pose, dtype=np.float64) for f in frames])
    result = global_localize(net, features, bevs, relative_poses(odom), config, region=region)
    count = num_particles or config.num_particles or localizer.pf.config.num_particles
    particles = particles_from_modes(
        result.modes, count, config.sigma_xy_m, config.sigma_yaw_rad, localizer.generator,
        temperature=config.mode_temperature, timestamp_s=float(frames[-1].timestamp_s), device=localizer.pf.device,
    )
    return stepper.start_from_particles(indices[-1], particles), result

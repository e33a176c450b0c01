"""Aerial features for the observation model: one aerial forward per crop, reused while it still serves.

The paper computes one aerial crop per frame, centred on a representative predicted pose, and samples
every particle's patch from its feature map F (Sec. III-B). Consecutive frames move the robot by a
metre or two, far less than the crop (115 m for `lite`, 230 m for `paper`), so most frames can score
their particles on the previous frame's F: `AerialFeatureCache` with ``policy="reuse"`` runs the aerial
encoder only when the particle cloud's BEV footprints leave the crop's interior. ``policy="per_frame"``
is the paper's behaviour (a new crop every frame), kept for parity measurements.

Features of one ground point differ between two crops that contain it, for three reasons: a strided
encoder is only shift-equivariant for shifts that are multiples of its largest stride (16 px for the
aerial backbone's 1/16 level), its convolutions are zero-padded at the crop's edge, and its GroupNorm
layers normalise over the whole crop. Crops are therefore placed on a grid of `phase_px` map pixels
(the encoder's largest stride; this removes the first cause, which is the largest), and the interior
margin keeps footprints off the edge. GroupNorm's share shifts all scores of a frame by nearly the
same amount, which the filter's normalisation cancels. `tests/localization/test_feature_cache.py`
measures the remaining difference against per-frame crops.

A cloud spread wider than one crop (after a global initialisation, or an initialisation with a
large spread) cannot be scored on one crop: particles outside it read zero features. Given the map's
`MapFeatureTiles` (``wide``), the cache then serves a **wide window** instead: a square of the tiles'
features covering every footprint, assembled from tiles computed once and kept under a byte budget
(the tiles a global search just computed are reused), until the cloud fits a crop again.

`MapFeatureTiles` is the map's aerial feature grid computed lazily: tile by tile, on the tiles a
window needs, with an LRU cache under a byte budget. It is the one source of whole-map and regional
aerial features (`global_init.encode_map_features`, `global_init.global_localize` in a region), so
the two agree exactly where they overlap.

Convention:
    Map-local metres (`GeoMap.origin_utm` subtracted), x east, y north; crops north-up on the map's
    pixel grid (`GeoMap.crop`); F is at 1/4 of the crop with `T_local_feat = feature_transform(T_local_crop)`.
    BEV footprints follow `bevpf_core.networks.bev_grid` (the pose at the bottom-centre cell,
    H_b × W_b cells of the crop's resolution ahead of it). The tiles' feature grid: feature pixel
    (c, r) covers map pixels [4c, 4c + 4) × [4r, 4r + 4) (`MapFeatureTiles.T_local_feat`).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from bevpf_core.geo.geomap import GeoMap, MapCrop
from bevpf_core.networks.aerial_encoder import AERIAL_FEATURE_STRIDE
from bevpf_core.networks.bev_grid import bev_index_to_robot
from bevpf_core.networks.model import BevPatchNet
from bevpf_core.networks.patch_sampler import feature_transform

__all__ = [
    "CACHE_POLICIES",
    "DEFAULT_TILE_CACHE_MB",
    "WIDE_MAX_M",
    "AerialFeatureCache",
    "AerialFeatures",
    "CachePolicy",
    "CacheStats",
    "MapFeatureTiles",
    "TileStats",
    "crop_tensor",
    "footprint_corners",
    "footprint_inside_fraction",
]

CachePolicy = Literal["reuse", "per_frame"]
CACHE_POLICIES: tuple[str, ...] = ("reuse", "per_frame")
DEFAULT_TILE_CACHE_MB = 256.0
"""Default byte budget (MiB) of `MapFeatureTiles`: about 5.8 km² of `lite` features (16 channels at
1.2 m), so a 500 m-radius region (1.2 km² with a footprint's margin) and its repeats stay cached."""
WIDE_MAX_M = 1600.0
"""Largest side of a wide window (m); a cloud spread wider is scored on the window around its
representative pose (particles beyond it read zero features, as outside a crop)."""


@dataclass(frozen=True, eq=False)
class AerialFeatures:
    """The aerial feature map of one crop.

    Attributes:
        F: (1, D, H_a, W_a) features on the model's device (H_a = crop side / 4).
        T_local_feat: (3, 3) float64 tensor on the same device, feature pixel (col, row) → map-local metres.
        crop: the crop it was computed from (image, valid mask, `T_local_crop`).
        version: 1 for the first crop of the cache, +1 for every aerial forward or wide window since.
        compute_s: wall time of cropping + the aerial forward (synchronised on CUDA), seconds; for a
            wide window, of assembling it (and encoding the tiles it needed).
        wide: a wide window: the features were assembled from `MapFeatureTiles` (tiles of the
            network's crop, each encoded on its own), not computed on `crop` in one forward.
    """

    F: Tensor
    T_local_feat: Tensor
    crop: MapCrop
    version: int
    compute_s: float
    wide: bool = False

    @property
    def center_local_xy(self) -> np.ndarray:
        """(2,) float64 map-local centre of the crop (snapped to the map's pixel grid)."""
        return self.crop.center_local_xy


@dataclass
class CacheStats:
    """Counters of an `AerialFeatureCache`.

    Attributes:
        requests: calls of `AerialFeatureCache.get`.
        computed: aerial forwards run (the rest reused the current crop).
        compute_s: total time spent computing crops and features, seconds.
    """

    requests: int = 0
    computed: int = 0
    compute_s: float = 0.0

    @property
    def reused(self) -> int:
        return self.requests - self.computed

    @property
    def reuse_rate(self) -> float:
        """Fraction of requests served without an aerial forward (0 before any request)."""
        return self.reused / self.requests if self.requests else 0.0


def crop_tensor(crop: MapCrop, device: torch.device | str) -> Tensor:
    """A crop's image as the aerial encoder's input: (1, 3, S, S) float32 RGB in [0, 1] on `device`."""
    image = torch.from_numpy(np.ascontiguousarray(crop.image)).to(device)
    return image.permute(2, 0, 1)[None].float().div_(255.0)


def footprint_corners(poses_local: Tensor, bev_hw: tuple[int, int], res_m_per_px: float) -> Tensor:
    """The four corners of each pose's BEV footprint on the ground.

    Args:
        poses_local: (N, 3) poses (x, y, θ) in map-local metres / radians.
        bev_hw: (H_b, W_b) cells.
        res_m_per_px: cell size, metres.

    Returns:
        (N, 4, 2) float64 map-local corners (outer cell edges, i.e. cell indices −½ … H_b − ½).
    """
    bev_h, bev_w = bev_hw
    f64 = dict(dtype=torch.float64, device=poses_local.device)
    T_robot_bev = bev_index_to_robot(bev_h, bev_w, torch.tensor(float(res_m_per_px), **f64))  # (3, 3)
    cells = torch.tensor(
        [[-0.5, -0.5, 1.0], [bev_w - 0.5, -0.5, 1.0], [-0.5, bev_h - 0.5, 1.0], [bev_w - 0.5, bev_h - 0.5, 1.0]], **f64
    )  # (4, 3) homogeneous (col, row)
    xy_robot = (cells @ T_robot_bev.T)[:, :2]  # (4, 2) robot-frame corners
    poses = poses_local.to(**f64)
    cos, sin = torch.cos(poses[:, 2:3]), torch.sin(poses[:, 2:3])  # (N, 1)
    x = poses[:, 0:1] + cos * xy_robot[:, 0] - sin * xy_robot[:, 1]  # (N, 4)
    y = poses[:, 1:2] + sin * xy_robot[:, 0] + cos * xy_robot[:, 1]
    return torch.stack([x, y], dim=-1)


def footprint_inside_fraction(
    corners_local: Tensor,
    crop_center_local_xy: np.ndarray,
    crop_side_m: float,
    margin_m: float,
    weights: Tensor | None = None,
) -> float:
    """The (weighted) fraction of footprints lying inside a crop's interior.

    Args:
        corners_local: (N, 4, 2) footprint corners (`footprint_corners`).
        crop_center_local_xy: (2,) map-local centre of a north-up square crop.
        crop_side_m: its side, metres.
        margin_m: the interior is the crop shrunk by this much on every side.
        weights: (N,) non-negative weights summing to one; None: uniform.

    Returns:
        Σ w over the poses whose four corners are inside the interior, in [0, 1].
    """
    half = crop_side_m / 2.0 - margin_m
    if half <= 0:
        return 0.0
    center = torch.as_tensor(np.asarray(crop_center_local_xy, dtype=np.float64), device=corners_local.device)
    inside = ((corners_local - center).abs() <= half).all(dim=-1).all(dim=-1)  # (N,)
    if weights is None:
        return float(inside.double().mean())
    return float((weights.to(torch.float64) * inside).sum())


@dataclass
class TileStats:
    """Counters of a `MapFeatureTiles`.

    Attributes:
        requests: tiles asked for.
        computed: tiles encoded (the rest came from the cache).
        compute_s: total time spent encoding tiles, seconds.
        evicted: tiles dropped to keep within the byte budget.
    """

    requests: int = 0
    computed: int = 0
    compute_s: float = 0.0
    evicted: int = 0


TileNeed = Callable[[int, int], bool]
"""Which tiles (i, j) a read needs; the others read as zeros (and not searchable)."""


class MapFeatureTiles:
    """A map's aerial features on one grid, encoded tile by tile when a window needs them, kept in an LRU
    cache with a byte budget.

    Tile (i, j) is the `tile_px` crop (`GeoMap.crop`; beyond the map: zeros, as the runner's crops) at
    map pixel `(j · step − overlap_px / 2, i · step − overlap_px / 2)`, `step = tile_px − overlap_px`;
    only its centre (the tile minus `overlap_px / 2` per side) is kept, so features near a tile's edge
    (zero-padded convolutions) are not used: tile (i, j) holds feature pixels `[i·k, (i+1)·k) ×
    [j·k, (j+1)·k)`, `k = step / 4`, clipped to the grid. Tiles start on multiples of the aerial
    backbone's largest stride, like the runner's crops (`AerialFeatureCache`), so the features are in
    phase with the ones the filter scores on. Each tile's GroupNorm statistics are its own; tiles of the
    network's own crop size keep them as in tracking. A tile is encoded the same way whenever it is
    (re)computed, so a window's features do not depend on which window computed its tiles.

    Safe to share between threads (a tile two threads miss at the same time is encoded twice).

    Args:
        net: the network (its aerial encoder and `config.aerial_crop_px`).
        geomap: the orthophoto, read by windows.
        device: where the network runs and the features are kept.
        tile_px: tile side in map pixels; default the network's aerial crop.
        overlap_px: overlap of neighbouring tiles in map pixels.
        cache_mb: byte budget (MiB) of the kept tiles (features and masks); 0 keeps none (a one-off read).

    Raises:
        ValueError: a tiling that breaks the phase (the tile, its step and half the overlap must be
            multiples of the backbone's largest stride) or keeps nothing, or a negative budget.
    """

    def __init__(
        self,
        net: BevPatchNet,
        geomap: GeoMap,
        *,
        device: torch.device | str = "cpu",
        tile_px: int | None = None,
        overlap_px: int = 64,
        cache_mb: float = DEFAULT_TILE_CACHE_MB,
    ) -> None:
        stride = AERIAL_FEATURE_STRIDE
        phase = max(getattr(net.aerial_encoder.backbone, "reductions", (stride,)))
        tile = int(net.config.aerial_crop_px if tile_px is None else tile_px)
        step = tile - int(overlap_px)
        half = int(overlap_px) // 2
        if overlap_px < 0 or step <= 0 or overlap_px % 2 or step % phase or half % phase or tile % phase:
            raise ValueError(
                f"map tiling tile_px={tile}, overlap_px={overlap_px}: the tile, its step (tile − overlap) and half "
                f"the overlap must be non-negative multiples of the aerial backbone's stride {phase} px, with step > 0"
            )
        if not (math.isfinite(cache_mb) and cache_mb >= 0):
            raise ValueError(f"cache_mb must be a finite number ≥ 0, got {cache_mb!r}")
        self.net = net
        self.geomap = geomap
        self.device = torch.device(device)
        self.tile_px, self.overlap_px = tile, int(overlap_px)
        self._step, self._half = step, half
        self.keep_px = step // stride  # feature pixels kept per tile (per side)
        self._skip = half // stride  # feature pixels skipped at a tile's edge
        height, width = geomap.shape
        self.shape = (-(-height // stride), -(-width // stride))
        self.tile_grid = (-(-height // step), -(-width // step))
        scale = torch.diag(torch.tensor([float(stride), float(stride), 1.0], dtype=torch.float64))
        self.T_local_feat = (torch.from_numpy(geomap.T_local_pixel) @ scale).to(self.device)
        self._T_feat_local = np.linalg.inv(self.T_local_feat.cpu().numpy())
        self.budget_bytes = int(cache_mb * 2**20)
        self.stats = TileStats()
        self._tiles: OrderedDict[tuple[int, int], tuple[Tensor, Tensor]] = OrderedDict()
        self._nbytes = 0
        self._lock = threading.Lock()

    # ---------------------------------------------------------------------------------- geometry

    @property
    def res_m_per_px(self) -> float:
        """Side of a feature pixel, metres."""
        return AERIAL_FEATURE_STRIDE * float(self.geomap.res_m_per_px)

    @property
    def feature_dim(self) -> int:
        """D, the features' channels."""
        return int(self.net.config.feature_dim)

    @property
    def nbytes(self) -> int:
        """Bytes of the tiles kept now."""
        return self._nbytes

    def local_to_grid(self, xy_local: np.ndarray) -> np.ndarray:
        """Map-local metres (..., 2) → continuous feature-grid coordinates (col, row) (..., 2), float64."""
        xy = np.asarray(xy_local, dtype=np.float64)
        return xy @ self._T_feat_local[:2, :2].T + self._T_feat_local[:2, 2]

    def window_transform(self, col0: int, row0: int) -> Tensor:
        """(3, 3) float64 `T_local_feat` of a window whose pixel (0, 0) is grid pixel (col0, row0)."""
        shift = torch.eye(3, dtype=torch.float64, device=self.device)
        shift[0, 2], shift[1, 2] = float(col0), float(row0)
        return self.T_local_feat @ shift

    def tile_window(self, i: int, j: int) -> tuple[int, int, int, int]:
        """The grid pixels `(col0, row0, col1, row1)` (half-open) tile (i, j) holds."""
        k = self.keep_px
        return j * k, i * k, min((j + 1) * k, self.shape[1]), min((i + 1) * k, self.shape[0])

    def tile_bounds_local(self, i: int, j: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """((x0, y0), (x1, y1)): the map-local box tile (i, j)'s feature pixels cover (their outer edges)."""
        c0, r0, c1, r1 = self.tile_window(i, j)
        T = self.T_local_feat.cpu().numpy()
        xs = T[0, 0] * np.array([c0, c1]) + T[0, 2]
        ys = T[1, 1] * np.array([r0, r1]) + T[1, 2]
        return (float(xs.min()), float(ys.min())), (float(xs.max()), float(ys.max()))

    def tiles_for(self, col0: int, row0: int, col1: int, row1: int) -> list[tuple[int, int]]:
        """The tiles (i, j) holding any grid pixel of the window `[col0, col1) × [row0, row1)`, row by row."""
        k = self.keep_px
        rows = range(max(row0, 0) // k, min(-(-min(row1, self.shape[0]) // k), self.tile_grid[0]))
        cols = range(max(col0, 0) // k, min(-(-min(col1, self.shape[1]) // k), self.tile_grid[1]))
        return [(i, j) for i in rows for j in cols]

    # ---------------------------------------------------------------------------------- reading

    def read(
        self,
        col0: int,
        row0: int,
        col1: int,
        row1: int,
        *,
        need: TileNeed | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """The features and validity of the grid window `[col0, col1) × [row0, row1)` (may reach past the map).

        Args:
            col0, row0, col1, row1: the window, in grid pixels (half-open).
            need: only the tiles for which `need(i, j)` is true are read (the rest: zeros); None: all.
            progress: called with (tiles done, tiles needed) after each tile.

        Returns:
            F: (1, D, row1 − row0, col1 − col0) float32 features on `device`, zeros beyond the map and on
                tiles not needed.
            valid: (row1 − row0, col1 − col0) bool, a grid pixel whose map pixels are at least half valid.
        """
        height, width = row1 - row0, col1 - col0
        if height <= 0 or width <= 0:
            raise ValueError(f"MapFeatureTiles.read: empty window [{col0}, {col1}) × [{row0}, {row1})")
        tiles = [t for t in self.tiles_for(col0, row0, col1, row1) if need is None or need(*t)]
        F_out = torch.zeros(1, self.feature_dim, height, width, device=self.device)
        valid_out = torch.zeros(height, width, dtype=torch.bool, device=self.device)
        for n, (i, j) in enumerate(tiles):
            F_tile, valid_tile = self._tile(i, j)
            c0, r0, c1, r1 = self.tile_window(i, j)
            a0, b0 = max(c0, col0), max(r0, row0)  # the overlap of the tile and the window, grid pixels
            a1, b1 = min(c1, col1), min(r1, row1)
            F_out[0, :, b0 - row0 : b1 - row0, a0 - col0 : a1 - col0] = F_tile[:, b0 - r0 : b1 - r0, a0 - c0 : a1 - c0]
            valid_out[b0 - row0 : b1 - row0, a0 - col0 : a1 - col0] = valid_tile[b0 - r0 : b1 - r0, a0 - c0 : a1 - c0]
            if progress is not None:
                progress(n + 1, len(tiles))
        return F_out, valid_out

    def clear(self) -> None:
        """Drop every kept tile."""
        with self._lock:
            self._tiles.clear()
            self._nbytes = 0

    def _tile(self, i: int, j: int) -> tuple[Tensor, Tensor]:
        """Tile (i, j): features (D, k_h, k_w) and validity (k_h, k_w), from the cache or encoded now."""
        key = (i, j)
        with self._lock:
            self.stats.requests += 1
            kept = self._tiles.get(key)
            if kept is not None:
                self._tiles.move_to_end(key)
                return kept
        start = time.perf_counter()
        step, half, tile = self._step, self._half, self.tile_px
        col0, row0 = j * step - half, i * step - half
        crop = self.geomap.crop(self.geomap.pixel_to_local(np.array([col0 + tile / 2, row0 + tile / 2])), tile)
        with torch.inference_mode():
            F_tile = self.net.encode_aerial(crop_tensor(crop, self.device))  # (1, D, tile/4, tile/4)
        c0, r0, c1, r1 = self.tile_window(i, j)
        k_h, k_w = r1 - r0, c1 - c0
        skip, stride = self._skip, AERIAL_FEATURE_STRIDE
        F_keep = F_tile[0, :, skip : skip + k_h, skip : skip + k_w].clone()
        # The kept feature pixels cover crop pixels [half, half + 4k): searchable where ≥ half of them are valid.
        cover = crop.valid[half : half + stride * k_h, half : half + stride * k_w]
        valid = torch.from_numpy(cover.reshape(k_h, stride, k_w, stride).mean(axis=(1, 3)) >= 0.5).to(self.device)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        value = (F_keep, valid)
        size = F_keep.numel() * F_keep.element_size() + valid.numel()
        with self._lock:
            self.stats.computed += 1
            self.stats.compute_s += time.perf_counter() - start
            if key not in self._tiles:
                self._tiles[key] = value
                self._nbytes += size
                while self._nbytes > self.budget_bytes and self._tiles:
                    _, (F_old, valid_old) = self._tiles.popitem(last=False)
                    self._nbytes -= F_old.numel() * F_old.element_size() + valid_old.numel()
                    self.stats.evicted += 1
        return value


class AerialFeatureCache:
    """Aerial crops and their features for a particle filter on one map.

    Args:
        net: the network (its `encode_aerial`, `config.aerial_crop_px` and BEV size are used).
        geomap: the orthophoto; crops are taken at its resolution.
        device: where F lives (the network's device).
        policy: ``"reuse"``: keep the current crop while the footprints stay inside its interior;
            ``"per_frame"``: a new crop for every request (the paper).
        margin_m: width of the crop border footprints must stay out of under ``"reuse"``; default
            4 feature pixels (16 crop pixels, 4.8 m at 0.3 m/px).
        min_inside_frac: under ``"reuse"``, keep the crop while at least this weighted fraction of the
            footprints is inside its interior — or while a new crop would not hold more of them.
        phase_px: crops start at map pixel offsets that are multiples of this (default: the aerial
            backbone's largest stride), so that the features of two crops sample the map in phase.
        wide: the map's `MapFeatureTiles`: when a new crop would hold less than `min_inside_frac` of
            the footprints, serve a wide window of its tiles holding them all (`compute_wide`); None:
            always a crop (particles outside it read zero features).
        wide_max_m: the largest side of a wide window, metres.

    Convention: under ``"per_frame"`` a new crop is centred on the representative pose (paper); under
    ``"reuse"`` on the centre of the representative pose's footprint, which leaves the most room for
    the cloud to move before the next aerial forward. Either centre is then moved to the nearest
    point of the `phase_px` grid (at most `phase_px · res / 2` per axis away). A wide window is kept
    (under ``"reuse"``) while the footprints stay in its interior and do not fit one crop; once they
    do, a crop takes over, so tracking runs on crops as it would have without the wide window.
    """

    def __init__(
        self,
        net: BevPatchNet,
        geomap: GeoMap,
        *,
        device: torch.device | str = "cpu",
        policy: CachePolicy = "reuse",
        margin_m: float | None = None,
        min_inside_frac: float = 0.99,
        phase_px: int | None = None,
        wide: MapFeatureTiles | None = None,
        wide_max_m: float = WIDE_MAX_M,
    ) -> None:
        if policy not in CACHE_POLICIES:
            raise ValueError(f"aerial cache policy must be one of {', '.join(CACHE_POLICIES)}, got {policy!r}")
        if not 0.0 <= min_inside_frac <= 1.0:
            raise ValueError(f"min_inside_frac must be in [0, 1], got {min_inside_frac}")
        self.net = net
        self.geomap = geomap
        self.device = torch.device(device)
        self.policy = policy
        self.crop_px = int(net.config.aerial_crop_px)
        self.res_m_per_px = float(geomap.res_m_per_px)
        self.margin_m = float(4 * AERIAL_FEATURE_STRIDE * self.res_m_per_px if margin_m is None else margin_m)
        if self.margin_m < 0:
            raise ValueError(f"margin_m must be non-negative, got {self.margin_m}")
        self.min_inside_frac = float(min_inside_frac)
        if phase_px is None:
            phase_px = max(getattr(net.aerial_encoder.backbone, "reductions", (AERIAL_FEATURE_STRIDE,)))
        if int(phase_px) < 1:
            raise ValueError(f"phase_px must be a positive number of pixels, got {phase_px}")
        self.phase_px = int(phase_px)
        if wide is not None and wide.geomap is not geomap:
            raise ValueError("AerialFeatureCache: the wide tiles must be those of the cache's own map")
        if not (math.isfinite(wide_max_m) and wide_max_m > 0):
            raise ValueError(f"wide_max_m must be a finite number > 0, got {wide_max_m!r}")
        self.wide = wide
        self.wide_max_m = float(wide_max_m)
        self.stats = CacheStats()
        self._current: AerialFeatures | None = None
        self._versions = 0  # crops and wide windows computed so far: each gets a new version

    @property
    def crop_side_m(self) -> float:
        """Side of a crop, metres."""
        return self.crop_px * self.res_m_per_px

    @property
    def current(self) -> AerialFeatures | None:
        """The features served last, or None before the first request."""
        return self._current

    def invalidate(self) -> None:
        """Forget the current crop (e.g. after a relocalisation); the next request computes a new one."""
        self._current = None

    def restore(self, features: AerialFeatures | None) -> None:
        """Make earlier features the current crop again (stepping back: the next request decides as then)."""
        self._current = features

    def snap_center(self, center_local_xy: np.ndarray) -> np.ndarray:
        """The crop centre nearest to a point whose crop starts on the `phase_px` pixel grid.

        Returns:
            (2,) float64 map-local centre; `GeoMap.crop` at it starts at map pixel offsets
            `(col0, row0)` that are multiples of `phase_px`.
        """
        col_c, row_c = self.geomap.local_to_pixel(np.asarray(center_local_xy, dtype=np.float64))
        half, phase = self.crop_px / 2.0, self.phase_px
        col0 = phase * np.round((col_c - half) / phase)
        row0 = phase * np.round((row_c - half) / phase)
        return self.geomap.pixel_to_local(np.array([col0 + half, row0 + half]))

    def crop_center_for(self, pose_local: np.ndarray) -> np.ndarray:
        """Where a new crop for a representative pose (3,) would be centred (see the class Convention)."""
        pose = np.asarray(pose_local, dtype=np.float64)
        center = pose[:2].copy()
        if self.policy == "reuse":
            bev_h = self.net.bev_hw[0]
            ahead_m = (bev_h - 1) * self.res_m_per_px / 2.0  # the footprint's centre, ahead of the pose
            center += ahead_m * np.array([np.cos(pose[2]), np.sin(pose[2])])
        return self.snap_center(center)

    def compute(self, center_local_xy: np.ndarray) -> AerialFeatures:
        """Crop the map around a point and run the aerial encoder (always; no reuse).

        Args:
            center_local_xy: (2,) map-local metres, used as given (`crop_center_for` snaps to the
                phase grid; `GeoMap.crop` snaps to the map's pixels).

        Returns:
            The crop's features; also made the cache's current crop.
        """
        start = time.perf_counter()
        crop = self.geomap.crop(np.asarray(center_local_xy, dtype=np.float64), self.crop_px)
        with torch.inference_mode():
            F_aerial = self.net.encode_aerial(crop_tensor(crop, self.device))
        T_local_feat = feature_transform(torch.from_numpy(crop.T_local_crop), AERIAL_FEATURE_STRIDE).to(self.device)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        seconds = time.perf_counter() - start
        self._versions += 1
        self._current = AerialFeatures(F_aerial, T_local_feat, crop, self._versions, seconds)
        self.stats.computed += 1
        self.stats.compute_s += seconds
        return self._current

    def compute_wide(
        self, pose_local: np.ndarray, corners_local: Tensor, weights: Tensor | None = None
    ) -> AerialFeatures:
        """A wide window of the map's tiles (`wide`) holding every footprint (always; no reuse).

        The window is the square of grid pixels around the footprints' bounding box grown by twice
        the interior margin (room to move before the next window), at most `wide_max_m` a side (then
        centred on the representative pose's footprint). Only the tiles some footprint reaches are
        read (the others are zeros: no footprint reads them).

        Args:
            pose_local: (3,) representative pose (centres a window capped at `wide_max_m`).
            corners_local: (N, 4, 2) the footprints' corners (`footprint_corners`).
            weights: (N,) their weights; footprints of weight 0 are left out (unless all are).

        Returns:
            The window's features (`AerialFeatures.wide`; its `crop` the map pixels it covers); also
            made the cache's current features.

        Raises:
            RuntimeError: the cache has no wide tiles.
        """
        if self.wide is None:
            raise RuntimeError("AerialFeatureCache.compute_wide: the cache was made without wide tiles")
        start = time.perf_counter()
        tiles = self.wide
        corners = corners_local
        if weights is not None and bool((weights > 0).any()):
            corners = corners_local[weights.to(corners_local.device) > 0]
        corners = corners.detach().cpu().double().numpy()
        lo, hi = corners.reshape(-1, 2).min(axis=0), corners.reshape(-1, 2).max(axis=0)
        grow = 2.0 * self.margin_m
        side_m = float((hi - lo).max()) + 2.0 * grow
        if side_m <= self.wide_max_m:
            center = (lo + hi) / 2.0
        else:
            side_m, center = self.wide_max_m, self.crop_center_for(pose_local)
        n = int(math.ceil(side_m / tiles.res_m_per_px)) + 1  # window side, grid pixels
        col_c, row_c = tiles.local_to_grid(center)
        col0, row0 = int(round(col_c - n / 2)), int(round(row_c - n / 2))
        boxes_lo, boxes_hi = corners.min(axis=1) - grow, corners.max(axis=1) + grow  # (N, 2) each

        def reached(i: int, j: int) -> bool:
            (x0, y0), (x1, y1) = tiles.tile_bounds_local(i, j)
            return bool(np.any((boxes_lo[:, 0] <= x1) & (boxes_hi[:, 0] >= x0)
                               & (boxes_lo[:, 1] <= y1) & (boxes_hi[:, 1] >= y0)))

        F_wide, _ = tiles.read(col0, row0, col0 + n, row0 + n, need=reached)
        stride = AERIAL_FEATURE_STRIDE
        crop = self.geomap.crop(
            self.geomap.pixel_to_local(np.array([stride * col0 + stride * n / 2, stride * row0 + stride * n / 2])),
            stride * n,
        )
        T_local_feat = feature_transform(torch.from_numpy(crop.T_local_crop), stride).to(self.device)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        seconds = time.perf_counter() - start
        self._versions += 1
        self._current = AerialFeatures(F_wide, T_local_feat, crop, self._versions, seconds, wide=True)
        self.stats.computed += 1
        self.stats.compute_s += seconds
        return self._current

    def get(self, pose_local: np.ndarray, poses_local: Tensor, weights: Tensor | None = None) -> AerialFeatures:
        """The features to score `poses_local` with.

        Args:
            pose_local: (3,) float64 representative predicted pose (x, y, θ), map-local.
            poses_local: (N, 3) the predicted particles, map-local.
            weights: (N,) their normalised weights, or None for uniform.

        Returns:
            The current features if the policy allows reusing them, else a new crop's — or, with wide
            tiles, a wide window's when no crop holds the cloud (`AerialFeatures.version` and `.wide` tell).
        """
        self.stats.requests += 1
        current = self._current
        corners = footprint_corners(poses_local, self.net.bev_hw, self.res_m_per_px)
        # A non-finite cloud (diverged particles) has no window: it is served as without wide tiles, and the
        # filter's own checks see the non-finite estimate.
        wide = self.wide is not None and bool(np.isfinite(pose_local).all()) and bool(torch.isfinite(corners).all())
        if not wide and (self.policy == "per_frame" or current is None):
            return self.compute(self.crop_center_for(pose_local))
        candidate = self.crop_center_for(pose_local)
        inside_new = footprint_inside_fraction(corners, candidate, self.crop_side_m, self.margin_m, weights)
        if self.policy == "reuse" and current is not None:
            side = current.crop.size_px * self.res_m_per_px
            inside_now = footprint_inside_fraction(corners, current.center_local_xy, side, self.margin_m, weights)
            fits_crop = inside_new >= self.min_inside_frac
            if inside_now >= self.min_inside_frac and not (current.wide and fits_crop):
                return current
            if not wide and inside_new <= inside_now:  # a new crop would hold no more of the cloud
                return current
        if not wide or inside_new >= self.min_inside_frac:
            return self.compute(candidate)
        return self.compute_wide(pose_local, corners, weights)

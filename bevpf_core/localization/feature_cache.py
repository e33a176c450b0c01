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

Convention:
    Map-local metres (`GeoMap.origin_utm` subtracted), x east, y north; crops north-up on the map's
    pixel grid (`GeoMap.crop`); F is at 1/4 of the crop with `T_local_feat = feature_transform(T_local_crop)`.
    BEV footprints follow `bevpf_core.networks.bev_grid` (the pose at the bottom-centre cell,
    H_b × W_b cells of the crop's resolution ahead of it).
"""

from __future__ import annotations

import time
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
    "AerialFeatureCache",
    "AerialFeatures",
    "CachePolicy",
    "CacheStats",
    "crop_tensor",
    "footprint_corners",
    "footprint_inside_fraction",
]

CachePolicy = Literal["reuse", "per_frame"]
CACHE_POLICIES: tuple[str, ...] = ("reuse", "per_frame")


@dataclass(frozen=True, eq=False)
class AerialFeatures:
    """The aerial feature map of one crop.

    Attributes:
        F: (1, D, H_a, W_a) features on the model's device (H_a = crop side / 4).
        T_local_feat: (3, 3) float64 tensor on the same device, feature pixel (col, row) → map-local metres.
        crop: the crop it was computed from (image, valid mask, `T_local_crop`).
        version: 1 for the first crop of the cache, +1 for every aerial forward since.
        compute_s: wall time of cropping + the aerial forward (synchronised on CUDA), seconds.
    """

    F: Tensor
    T_local_feat: Tensor
    crop: MapCrop
    version: int
    compute_s: float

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

    Convention: under ``"per_frame"`` a new crop is centred on the representative pose (paper); under
    ``"reuse"`` on the centre of the representative pose's footprint, which leaves the most room for
    the cloud to move before the next aerial forward. Either centre is then moved to the nearest
    point of the `phase_px` grid (at most `phase_px · res / 2` per axis away).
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
        self.stats = CacheStats()
        self._current: AerialFeatures | None = None
        self._versions = 0  # crops computed so far: every new crop gets a new version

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

    def get(self, pose_local: np.ndarray, poses_local: Tensor, weights: Tensor | None = None) -> AerialFeatures:
        """The features to score `poses_local` with.

        Args:
            pose_local: (3,) float64 representative predicted pose (x, y, θ), map-local.
            poses_local: (N, 3) the predicted particles, map-local.
            weights: (N,) their normalised weights, or None for uniform.

        Returns:
            The current crop's features if the policy allows reusing them, else a new crop's
            (`AerialFeatures.version` tells which).
        """
        self.stats.requests += 1
        current = self._current
        if self.policy == "per_frame" or current is None:
            return self.compute(self.crop_center_for(pose_local))
        corners = footprint_corners(poses_local, self.net.bev_hw, self.res_m_per_px)
        side = self.crop_side_m
        inside_now = footprint_inside_fraction(corners, current.center_local_xy, side, self.margin_m, weights)
        if inside_now >= self.min_inside_frac:
            return current
        candidate = self.crop_center_for(pose_local)
        inside_new = footprint_inside_fraction(corners, candidate, side, self.margin_m, weights)
        if inside_new <= inside_now:  # a new crop would hold no more of the cloud: keep the features we have
            return current
        return self.compute(candidate)

"""Baselines the paper compares against, run through the same runner (`bevpf_core.localization.runner`).

- `DeadReckoningLocalizer`: odometry alone, anchored at the start pose (`filter.dead_reckoning`).
- `GpsLocalizer`: the GPS fixes where the log has them (heading from dead reckoning: a fix has none).
- `RetrievalObservationModel`: a retrieval-based particle filter in the style of the methods the paper
  contrasts itself with (Sec. II): each particle queries the global descriptor of the aerial grid cell
  and yaw bin it falls in and is scored by its cosine with the frame's global BEV descriptor. Built on
  the same trained features as BEV-Patch-PF, so the comparison isolates dense patch matching against
  pooled-descriptor retrieval.

Convention: map-local frame (UTM − `GeoMap.origin_utm`), metres and radians, as the runner's `Localizer`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from bevpf_core.data.frame import Frame
from bevpf_core.filter.dead_reckoning import dead_reckoning
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geometry import se2
from bevpf_core.localization.feature_cache import AerialFeatureCache, CachePolicy
from bevpf_core.localization.localizer import Estimate
from bevpf_core.localization.observation import (
    BevObservation,
    LearnedObservationModel,
    ScoreRecord,
)
from bevpf_core.networks.model import BevPatchNet
from bevpf_core.networks.patch_sampler import cell_sampling_grid

__all__ = [
    "DeadReckoningLocalizer",
    "GpsLocalizer",
    "RetrievalConfig",
    "RetrievalObservation",
    "RetrievalObservationModel",
    "bev_global_descriptor",
    "quantize_poses",
]

_EPS = 1e-6


def _nan_covariance() -> np.ndarray:
    return np.full((3, 3), math.nan)


class DeadReckoningLocalizer:
    """Odometry only: `T_map_robot_t = T_map_robot_0 ⊕ T_odom_0⁻¹ ⊕ T_odom_t` (exact, float64).

    Each estimate is computed from the first and the current odometry pose (`filter.dead_reckoning`),
    so it accumulates no rounding over a long log.
    """

    def __init__(self) -> None:
        self._T_map_robot_0: Tensor | None = None
        self._odom_0: np.ndarray | None = None

    def start(self, frame: Frame, pose_local: np.ndarray) -> Estimate:
        self._T_map_robot_0 = torch.as_tensor(np.asarray(pose_local, dtype=np.float64))
        self._odom_0 = np.asarray(frame.odom_pose, dtype=np.float64)
        return self._estimate(frame)

    def step(self, frame: Frame, increment: np.ndarray) -> Estimate:
        return self._estimate(frame)

    def save_state(self) -> tuple[Tensor | None, np.ndarray | None]:
        """The start pose and odometry (all this method carries)."""
        return self._T_map_robot_0, self._odom_0

    def restore_state(self, state: tuple[Tensor | None, np.ndarray | None]) -> None:
        self._T_map_robot_0, self._odom_0 = state

    def pose_local(self, frame: Frame) -> np.ndarray:
        """(3,) float64 dead-reckoning pose of a frame (after `start`)."""
        if self._T_map_robot_0 is None or self._odom_0 is None:
            raise RuntimeError("DeadReckoningLocalizer used before start")
        odom = torch.as_tensor(np.stack([self._odom_0, np.asarray(frame.odom_pose, dtype=np.float64)]))
        return dead_reckoning(odom, self._T_map_robot_0)[1].numpy()

    def _estimate(self, frame: Frame) -> Estimate:
        return Estimate(pose_local=self.pose_local(frame), covariance=_nan_covariance())


class GpsLocalizer:
    """GPS fixes as the estimate, where the log has them.

    Frames without a fix give no estimate (the runner writes no row for them). A fix carries no
    heading, so θ is the dead-reckoning heading from the start pose; the covariance holds the fix's
    position covariance and NaN for the heading terms.

    Args:
        geomap: the map (fixes must be in its UTM zone).
    """

    def __init__(self, geomap: GeoMap) -> None:
        self.geomap = geomap
        self._dead_reckoning = DeadReckoningLocalizer()

    def start(self, frame: Frame, pose_local: np.ndarray) -> Estimate | None:
        self._dead_reckoning.start(frame, pose_local)
        return self._estimate(frame)

    def step(self, frame: Frame, increment: np.ndarray) -> Estimate | None:
        return self._estimate(frame)

    def save_state(self) -> tuple[Tensor | None, np.ndarray | None]:
        """The heading's dead-reckoning state (fixes need no state)."""
        return self._dead_reckoning.save_state()

    def restore_state(self, state: tuple[Tensor | None, np.ndarray | None]) -> None:
        self._dead_reckoning.restore_state(state)

    def _estimate(self, frame: Frame) -> Estimate | None:
        fix = frame.gps
        if fix is None:
            return None
        if int(fix.epsg) != self.geomap.epsg:
            raise ValueError(
                f"frame {frame.index}: GPS fix in EPSG:{fix.epsg} but the map is in EPSG:{self.geomap.epsg}"
            )
        xy_local = self.geomap.utm_to_local(np.asarray(fix.xy_utm, dtype=np.float64))
        heading = self._dead_reckoning.pose_local(frame)[2]
        covariance = _nan_covariance()
        covariance[:2, :2] = np.asarray(fix.cov_xy_m2, dtype=np.float64)
        return Estimate(pose_local=np.array([xy_local[0], xy_local[1], heading]), covariance=covariance)


# ------------------------------------------------------------------------------------------ retrieval


@dataclass(frozen=True)
class RetrievalConfig:
    """The aerial descriptor grid of the retrieval baseline.

    Attributes:
        cell_m: spacing of the grid of aerial cells (map-local, aligned with the origin), metres.
        yaw_bins: heading bins over [−π, π); bin k is centred on k · 2π / yaw_bins.
        max_pool_cells: at most this many valid BEV cells (evenly spread) are pooled per descriptor.
    """

    cell_m: float = 2.0
    yaw_bins: int = 16
    max_pool_cells: int = 256

    def __post_init__(self) -> None:
        if not self.cell_m > 0:
            raise ValueError(f"RetrievalConfig.cell_m must be positive, got {self.cell_m}")
        if self.yaw_bins < 1:
            raise ValueError(f"RetrievalConfig.yaw_bins must be at least 1, got {self.yaw_bins}")
        if self.max_pool_cells < 1:
            raise ValueError(f"RetrievalConfig.max_pool_cells must be at least 1, got {self.max_pool_cells}")


@dataclass(frozen=True, eq=False)
class RetrievalObservation:
    """One frame's observation for `RetrievalObservationModel`.

    Attributes:
        bev: the frame's `BevObservation` (BEV, σ², prior weights).
        descriptor: (D,) unit global descriptor of the BEV (`bev_global_descriptor`).
        cells: (V, 2) float32 BEV cells (col, row) the aerial descriptors are pooled over.
    """

    bev: BevObservation
    descriptor: Tensor
    cells: Tensor


def bev_global_descriptor(G: Tensor, C_logits: Tensor, valid: Tensor, max_cells: int) -> tuple[Tensor, Tensor]:
    """The pooled descriptor of one BEV and the cells its aerial counterpart is pooled over.

    Args:
        G: (1, D, H_b, W_b) BEV features; C_logits: (1, 1, H_b, W_b); valid: (1, 1, H_b, W_b) bool.
        max_cells: keep at most this many valid cells (every k-th in row-major order) for the aerial side.

    Returns:
        descriptor: (D,) `normalise(Σ_valid sigmoid(C) · Ĝ)` (zeros for a frame without valid cells).
        cells: (V, 2) float32 (col, row) of the kept valid cells, V ≤ max_cells.
    """
    width = G.shape[-1]
    G_unit = F.normalize(G[0].flatten(1), dim=0, eps=_EPS)  # (D, H_b·W_b)
    w = torch.sigmoid(C_logits[0].flatten()) * valid[0].flatten()  # (H_b·W_b,)
    descriptor = F.normalize(G_unit @ w, dim=0, eps=_EPS)
    index = torch.nonzero(valid[0].flatten(), as_tuple=False)[:, 0]  # row-major valid cells
    step = max(1, math.ceil(index.numel() / max_cells))
    index = index[::step]
    cells = torch.stack([index % width, index // width], dim=-1).to(torch.float32)
    return descriptor, cells


def quantize_poses(poses_local: Tensor, cell_m: float, yaw_bins: int) -> Tensor:
    """The grid cell and yaw bin of each pose.

    Args:
        poses_local: (N, 3) map-local poses.
        cell_m, yaw_bins: the grid (see `RetrievalConfig`).

    Returns:
        (N, 3) int64 keys (i_x, i_y, k): cell centre (i_x · cell_m, i_y · cell_m), heading k · 2π / yaw_bins.
    """
    ix = torch.round(poses_local[:, 0].double() / cell_m).long()
    iy = torch.round(poses_local[:, 1].double() / cell_m).long()
    k = torch.round(se2.wrap_angle(poses_local[:, 2].double()) / (2 * math.pi / yaw_bins)).long() % yaw_bins
    return torch.stack([ix, iy, k], dim=-1)


class RetrievalObservationModel:
    """Retrieval-based particle-filter observation: global descriptors on a grid of aerial cells × yaw bins.

    The aerial descriptor of a key (cell, yaw bin) is the mean of the unit aerial features F̂ under the
    BEV footprint of the pose at the cell centre and bin heading, read at the frame's pooled BEV cells,
    then normalised; the particle's score is its cosine with the frame's pooled BEV descriptor, in
    [−1, 1] (0 for a key whose footprint lies outside the crop). The descriptors are those of a
    database over the current crop's grid; only the keys the particles occupy are evaluated.

    Args:
        net: the trained network; geomap: the map; device: where it runs.
        config: the grid.
        cache: the aerial feature cache; default a new one with `cache_policy`.
        cache_policy: "reuse" or "per_frame".

    Attributes:
        last: the `ScoreRecord` of the last `log_likelihood` call.
    """

    def __init__(
        self,
        net: BevPatchNet,
        geomap: GeoMap,
        *,
        device: torch.device | str = "cpu",
        config: RetrievalConfig | None = None,
        cache: AerialFeatureCache | None = None,
        cache_policy: CachePolicy = "reuse",
    ) -> None:
        self.config = config or RetrievalConfig()
        self.ground = LearnedObservationModel(net, geomap, device=device, cache=cache, cache_policy=cache_policy)
        self.net = self.ground.net
        self.device = self.ground.device
        self.cache = self.ground.cache
        self.last: ScoreRecord | None = None

    def observe(self, frame: Frame, prior_log_weights: Tensor | None = None) -> RetrievalObservation:
        """Run the ground branch and pool its descriptor (see `LearnedObservationModel.observe`)."""
        bev_obs = self.ground.observe(frame, prior_log_weights)
        bev = bev_obs.bev
        descriptor, cells = bev_global_descriptor(bev.G, bev.C_logits, bev.valid, self.config.max_pool_cells)
        return RetrievalObservation(bev=bev_obs, descriptor=descriptor, cells=cells)

    def uncertainty(self, observation: RetrievalObservation) -> float:
        return observation.bev.sigma2

    def log_likelihood(self, poses: Tensor, observation: RetrievalObservation) -> Tensor:
        """The cosine between each particle's (cell, yaw bin) aerial descriptor and the BEV descriptor.

        Args:
            poses: (N, 3) predicted particles, map-local.
            observation: the frame's `observe` result.

        Returns:
            (N,) float32 scores in [−1, 1] on `poses`' device.
        """
        features, pose, computed = self.ground.aerial_features(poses, observation.bev)
        start = time.perf_counter()
        cfg = self.config
        keys = quantize_poses(poses.to(self.device), cfg.cell_m, cfg.yaw_bins)  # (N, 3)
        unique, inverse = torch.unique(keys, dim=0, return_inverse=True)  # (M, 3), (N,)
        if observation.cells.shape[0] == 0:
            scores_unique = torch.zeros(unique.shape[0], device=self.device)
        else:
            key_poses = torch.stack(
                [unique[:, 0] * cfg.cell_m, unique[:, 1] * cfg.cell_m, unique[:, 2] * (2 * math.pi / cfg.yaw_bins)],
                dim=-1,
            ).to(torch.float32)  # (M, 3) cell centres and bin headings
            with torch.inference_mode():
                grid = cell_sampling_grid(
                    key_poses[None],
                    features.T_local_feat[None],
                    features.F.shape[-2:],
                    self.net.bev_hw,
                    observation.bev.bev.res_m_per_px,
                    observation.cells,
                )  # (1, M, V, 2)
                samples = F.grid_sample(
                    features.F, grid.to(features.F.dtype), mode="bilinear", padding_mode="zeros", align_corners=False
                )[0]  # (D, M, V)
                pooled = F.normalize(samples, dim=0, eps=_EPS).mean(dim=2)  # (D, M); zero outside the crop
                scores_unique = F.normalize(pooled, dim=0, eps=_EPS).T @ observation.descriptor.to(pooled)
        scores = scores_unique[inverse]
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        crop_xy = features.crop.local_to_crop(poses[:, :2].detach().cpu().double().numpy())
        outside = ((crop_xy < 0) | (crop_xy > features.crop.size_px)).any(axis=1)
        self.last = ScoreRecord(
            pose_local=pose,
            crop_center_local_xy=features.center_local_xy,
            aerial_version=features.version,
            aerial_computed=computed,
            aerial_s=features.compute_s if computed else 0.0,
            score_s=time.perf_counter() - start,
            num_outside=int(outside.sum()),
        )
        return scores.to(poses.device, torch.float32)

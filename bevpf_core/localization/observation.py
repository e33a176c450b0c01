"""The learned observation model: BEV of the onboard RGB-D frame scored against aerial patches (paper Sec. III-B).

Per frame, `LearnedObservationModel.observe` turns a `Frame` into a `BevObservation` (the ground branch
runs once: G, C, valid cells and σ²). The filter then calls `uncertainty` (σ² for α) and
`log_likelihood(poses, observation)`, which

1. takes the representative predicted pose: the weighted mean of the predicted particles (weights of
   the predicted set, carried by the observation: see `BevObservation.prior_log_weights`),
2. gets an aerial feature map F around it from the `AerialFeatureCache` (a new crop, or the current
   one while the cloud stays inside it),
3. samples every particle's patch of F and returns the distinctiveness-weighted cosine score s ∈ [−1, 1]
   (`BevPatchNet.score`); cells outside the crop read zero features (zero padding), so a particle whose
   footprint lies wholly outside the crop scores exactly 0.

Convention:
    Poses in the map-local frame (UTM − `GeoMap.origin_utm`), metres and radians. The ground image is
    stretched to the network's `ground_image_px` square with K rescaled (`prepare_ground`, shared with
    training); depth stays registered to it. The BEV is built at the map's resolution, which is also the
    crop's, so BEV cells and aerial pixels are the same ground size.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from bevpf_core.data.frame import Frame
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.feature_cache import AerialFeatureCache, AerialFeatures, CachePolicy
from bevpf_core.networks.model import BevOutput, BevPatchNet
from bevpf_core.training.samples import prepare_ground

__all__ = [
    "BevObservation",
    "GroundInput",
    "LearnedObservationModel",
    "ScoreRecord",
    "prepare_ground_input",
    "representative_pose",
]


@dataclass(frozen=True, eq=False)
class GroundInput:
    """One onboard frame as the ground branch's input (B = 1), on the model's device.

    Attributes:
        rgb: (1, 3, S, S) float32 RGB in [0, 1], S = `ModelConfig.ground_image_px`.
        depth_m: (1, S, S) float32 metres registered to `rgb`, 0 = invalid.
        K: (1, 3, 3) float32 intrinsics of `rgb`.
        T_robot_camera: (1, 4, 4) float32 camera optical → robot.
    """

    rgb: Tensor
    depth_m: Tensor
    K: Tensor
    T_robot_camera: Tensor


def prepare_ground_input(frame: Frame, image_px: int, device: torch.device | str) -> GroundInput:
    """Resize a frame to the network's square input (K rescaled per axis) and move it to `device`.

    Raises:
        ValueError: the frame's depth is not registered to its RGB (different sizes).
    """
    rgb, depth_m, K = prepare_ground(frame.rgb, frame.depth_m, frame.K, image_px)
    return GroundInput(
        rgb=torch.from_numpy(rgb).to(device).permute(2, 0, 1)[None].float().div_(255.0),
        depth_m=torch.from_numpy(depth_m).to(device)[None],
        K=torch.from_numpy(K).to(device, torch.float32)[None],
        T_robot_camera=torch.from_numpy(np.asarray(frame.T_robot_camera, dtype=np.float64)).to(device, torch.float32)[
            None
        ],
    )


@dataclass(frozen=True, eq=False)
class BevObservation:
    """One frame's observation for `LearnedObservationModel`.

    Attributes:
        bev: the ground branch's output for the frame (B = 1, on the model's device).
        sigma2: the frame-level uncertainty σ² = exp(log σ²) (host float).
        prior_log_weights: (N,) normalised log-weights of the particle set this observation will be
            applied to (the filter's prediction keeps particle order and weights), used to centre the
            crop on the weighted mean; None: the unweighted mean of the predicted poses.
        timestamp_s: the frame's stamp.
        encode_s: wall time of preprocessing + the ground branch, seconds.
    """

    bev: BevOutput
    sigma2: float
    prior_log_weights: Tensor | None
    timestamp_s: float
    encode_s: float


@dataclass(frozen=True)
class ScoreRecord:
    """What the last `log_likelihood` call did (for logs, the console and the CSV).

    Attributes:
        pose_local: (3,) float64 representative predicted pose the crop decision used.
        crop_center_local_xy: (2,) float64 map-local centre of the crop the particles were scored on.
        aerial_version: `AerialFeatures.version` of that crop.
        aerial_computed: a new crop was encoded for this call.
        aerial_s: time of that aerial forward (0 when reused), seconds.
        score_s: time of patch sampling + scoring, seconds.
        num_outside: particles whose pose lies outside the crop (their score is 0 or close to it).
    """

    pose_local: np.ndarray
    crop_center_local_xy: np.ndarray
    aerial_version: int
    aerial_computed: bool
    aerial_s: float
    score_s: float
    num_outside: int


def representative_pose(poses_local: Tensor, log_weights: Tensor | None = None) -> np.ndarray:
    """The weighted mean pose of a particle set: mean x, y and the circular mean of θ.

    Args:
        poses_local: (N, 3) poses.
        log_weights: (N,) normalised log-weights, or None for equal weights.

    Returns:
        (3,) float64 on the host.

    Raises:
        ValueError: `log_weights` does not have shape (N,).
    """
    poses = poses_local.detach().to(torch.float64)
    if log_weights is None:
        w = torch.full((poses.shape[0],), 1.0 / poses.shape[0], dtype=torch.float64, device=poses.device)
    else:
        if log_weights.shape != poses.shape[:1]:
            raise ValueError(
                f"prior_log_weights has shape {tuple(log_weights.shape)} but there are {poses.shape[0]} particles"
            )
        w = torch.softmax(log_weights.detach().to(poses), dim=0)  # normalised even if the input drifted
    xy = w @ poses[:, :2]
    theta = torch.atan2(w @ torch.sin(poses[:, 2]), w @ torch.cos(poses[:, 2]))
    return torch.cat([xy, theta[None]]).cpu().numpy()


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class LearnedObservationModel:
    """BEV-Patch-PF's observation model: an `ObservationModel[BevObservation]` for `ParticleFilter`.

    Args:
        net: the trained network (put in eval mode here).
        geomap: the orthophoto; BEV and crops are at its `res_m_per_px`.
        device: where the network runs (the filter's device).
        cache: the aerial feature cache; default: a new ``"reuse"`` cache on `net` and `geomap`.
        cache_policy: the policy of the default cache (ignored when `cache` is given).

    Attributes:
        last: the `ScoreRecord` of the last `log_likelihood` call, or None.

    Usage::

        model = LearnedObservationModel(net, geomap, device="cuda")
        pf = ParticleFilter(config.filter, "cuda", observation_model=model)
        obs = model.observe(frame, prior_log_weights=state.particles.log_weights)
        state, info = pf.step(state, u, obs, generator)
    """

    def __init__(
        self,
        net: BevPatchNet,
        geomap: GeoMap,
        *,
        device: torch.device | str = "cpu",
        cache: AerialFeatureCache | None = None,
        cache_policy: CachePolicy = "reuse",
    ) -> None:
        self.net = net.eval()
        self.geomap = geomap
        self.device = torch.device(device)
        if cache is None:
            cache = AerialFeatureCache(net, geomap, device=self.device, policy=cache_policy)
        self.cache = cache
        self.last: ScoreRecord | None = None

    @property
    def res_m_per_px(self) -> float:
        return float(self.geomap.res_m_per_px)

    def observe(self, frame: Frame, prior_log_weights: Tensor | None = None) -> BevObservation:
        """Run the ground branch on a frame.

        Args:
            frame: the onboard RGB-D frame.
            prior_log_weights: (N,) log-weights of the particle set the observation will update
                (`state.particles.log_weights` before `ParticleFilter.step`), or None.

        Returns:
            The frame's `BevObservation`.
        """
        start = time.perf_counter()
        ground = prepare_ground_input(frame, self.net.config.ground_image_px, self.device)
        with torch.inference_mode():
            bev = self.net.encode_ground(
                ground.rgb, ground.depth_m, ground.K, ground.T_robot_camera, res_m_per_px=self.res_m_per_px
            )
        sigma2 = math.exp(float(bev.log_sigma2[0]))
        _synchronize(self.device)
        return BevObservation(
            bev=bev,
            sigma2=sigma2,
            prior_log_weights=None if prior_log_weights is None else prior_log_weights.detach(),
            timestamp_s=float(frame.timestamp_s),
            encode_s=time.perf_counter() - start,
        )

    def uncertainty(self, observation: BevObservation) -> float:
        """σ² of the frame (the filter smooths it and attenuates the likelihood with α(σ̄²))."""
        return observation.sigma2

    def aerial_features(
        self, poses_local: Tensor, observation: BevObservation
    ) -> tuple[AerialFeatures, np.ndarray, bool]:
        """The aerial features to score `poses_local` on.

        Returns:
            The features, the representative pose (3,) float64 the cache decided with, and whether
            a new crop was encoded for this call.
        """
        log_w = observation.prior_log_weights
        weights = None if log_w is None else torch.softmax(log_w.to(poses_local.device, torch.float64), dim=0)
        pose = representative_pose(poses_local, log_w)
        computed_before = self.cache.stats.computed
        features = self.cache.get(pose, poses_local, weights)
        return features, pose, self.cache.stats.computed > computed_before

    def log_likelihood(self, poses: Tensor, observation: BevObservation) -> Tensor:
        """The raw score s of each predicted particle (before the filter's α and τ_s).

        Args:
            poses: (N, 3) predicted particles, map-local.
            observation: the frame's `observe` result.

        Returns:
            (N,) float32 scores in [−1, 1] on `poses`' device; 0 for a particle whose footprint lies
            wholly outside the crop.
        """
        features, pose, computed = self.aerial_features(poses, observation)
        start = time.perf_counter()
        with torch.inference_mode():
            scores = self.net.score(observation.bev, features.F, poses.to(self.device), features.T_local_feat)
        _synchronize(self.device)
        score_s = time.perf_counter() - start
        crop_xy = features.crop.local_to_crop(poses[:, :2].detach().cpu().double().numpy())  # (N, 2)
        outside = ((crop_xy < 0) | (crop_xy > features.crop.size_px)).any(axis=1)
        self.last = ScoreRecord(
            pose_local=pose,
            crop_center_local_xy=features.center_local_xy,
            aerial_version=features.version,
            aerial_computed=computed,
            aerial_s=features.compute_s if computed else 0.0,
            score_s=score_s,
            num_outside=int(outside.sum()),
        )
        return scores.to(poses.device, torch.float32)

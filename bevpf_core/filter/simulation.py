"""A simulated 2-D world with a known likelihood, to exercise the filter end to end.

A robot drives a smooth, curvy ~1 km path through a field of point landmarks and measures the range
and bearing of those within sensor range (known data association, Gaussian noise). Its odometry
drifts like a real one: a scale error, a heading bias that random-walks with distance, and white
noise. `RangeBearingModel` returns the exact Gaussian log-likelihood of the measurements and no frame
uncertainty, so with `tau_s = 1` the filter's update is the exact Bayes rule.

Everything random comes from the seed: a `numpy.random.Generator` builds the world and a CPU
`torch.Generator` drives the filter, so a run is reproducible on any device.

Convention:
    The world is in the map-local frame (metres, θ counter-clockwise from the x axis). Bearings are
    measured in the robot frame (x forward, y left), counter-clockwise, in `[-π, π)`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from bevpf_core.config.schema import FilterConfig
from bevpf_core.filter.dead_reckoning import dead_reckoning, integrate_increments, odometry_increments
from bevpf_core.filter.particle_filter import ParticleFilter
from bevpf_core.geometry import se2

__all__ = [
    "RangeBearingModel",
    "RangeBearingObservation",
    "SimulatedWorld",
    "SimulationConfig",
    "SimulationResult",
    "make_world",
    "position_rmse",
    "run_simulation",
]


@dataclass(frozen=True)
class SimulationConfig:
    """Parameters of the simulated world, robot and sensors."""

    distance_m: float = 1000.0
    """Length of the driven path."""
    dt_s: float = 0.5
    """Time between frames (one odometry increment and one observation per frame)."""
    speed_range_m_per_s: tuple[float, float] = (1.5, 2.5)
    """The speed varies smoothly within this range."""
    max_curvature_per_m: float = 0.05
    """Bound of the path curvature (1 / the tightest turning radius)."""
    curvature_wavelengths_m: tuple[float, float] = (60.0, 400.0)
    """Range of the wavelengths of the curvature's three sinusoids (arc length)."""
    landmark_spacing_m: float = 5.0
    """One landmark per this much path length."""
    landmark_corridor_m: float = 30.0
    """Landmarks lie within this lateral distance of the path."""
    sensor_range_m: float = 20.0
    """Landmarks closer than this are observed."""
    range_noise_m: float = 0.5
    """Std of the range measurements."""
    bearing_noise_rad: float = 0.05
    """Std of the bearing measurements."""
    odom_scale_error: tuple[float, float] = (0.03, 0.05)
    """Range of |scale error| of the odometry's travelled distance (random sign)."""
    odom_heading_bias_rad_per_m: tuple[float, float] = (3e-4, 5e-4)
    """Range of |initial heading bias| of the odometry per metre travelled (random sign)."""
    odom_heading_bias_walk_rad_per_m: float = 2e-5
    """Random-walk std of the heading bias, per square root of metre travelled."""
    odom_noise_frac: tuple[float, float, float] = (0.02, 0.02, 0.02)
    """White odometry noise std as a fraction of the true increment's tangent, per axis."""
    odom_noise_floor: tuple[float, float, float] = (0.002, 0.002, 0.0005)
    """Lower bound of that noise std (m, m, rad)."""


@dataclass(frozen=True)
class RangeBearingObservation:
    """Range–bearing measurements of the landmarks visible in one frame.

    Attributes:
        landmark_ids: (K,) int64 indices into the model's landmarks (known data association).
        ranges_m: (K,) measured distances.
        bearings_rad: (K,) measured bearings in the robot frame, counter-clockwise from x forward.
    """

    landmark_ids: Tensor
    ranges_m: Tensor
    bearings_rad: Tensor


class RangeBearingModel:
    """The exact Gaussian log-likelihood of range–bearing measurements (an `ObservationModel`).

    Args:
        landmarks_xy: (L, 2) landmark positions in the map-local frame.
        range_noise_m: std of the range noise.
        bearing_noise_rad: std of the bearing noise.
    """

    def __init__(self, landmarks_xy: Tensor, range_noise_m: float, bearing_noise_rad: float) -> None:
        if landmarks_xy.ndim != 2 or landmarks_xy.shape[1] != 2:
            raise ValueError(f"landmarks_xy must have shape (L, 2), got {tuple(landmarks_xy.shape)}")
        if range_noise_m <= 0 or bearing_noise_rad <= 0:
            raise ValueError(f"noise stds must be positive, got {range_noise_m=} and {bearing_noise_rad=}")
        self.landmarks_xy = landmarks_xy
        self.range_noise_m = float(range_noise_m)
        self.bearing_noise_rad = float(bearing_noise_rad)
        # Normalising constant of one range and one bearing measurement.
        self._log_norm = -math.log(2.0 * math.pi * self.range_noise_m * self.bearing_noise_rad)

    def log_likelihood(self, poses: Tensor, observation: RangeBearingObservation) -> Tensor:
        """`log p(z | pose)` for every pose: the sum over the K measurements of two Gaussian terms.

        Args:
            poses: (N, 3) poses in the map-local frame.
            observation: the frame's measurements.

        Returns:
            (N,) log-likelihoods (zeros when nothing is visible).
        """
        ids = observation.landmark_ids.to(self.landmarks_xy.device)
        landmarks = self.landmarks_xy[ids].to(poses)  # (K, 2)
        offset = landmarks[None] - poses[:, None, :2]  # (N, K, 2): landmark relative to each particle
        expected_range = torch.linalg.vector_norm(offset, dim=-1)  # (N, K)
        expected_bearing = torch.atan2(offset[..., 1], offset[..., 0]) - poses[:, None, 2]
        range_residual = (observation.ranges_m.to(poses) - expected_range) / self.range_noise_m
        bearing_error = se2.wrap_angle(observation.bearings_rad.to(poses) - expected_bearing)
        bearing_residual = bearing_error / self.bearing_noise_rad
        per_measurement = self._log_norm - 0.5 * (range_residual**2 + bearing_residual**2)  # (N, K)
        return per_measurement.sum(dim=1)

    def uncertainty(self, observation: RangeBearingObservation) -> float | None:
        """No frame uncertainty: the likelihood is exact, so it is not attenuated."""
        return None


@dataclass(frozen=True)
class SimulatedWorld:
    """A generated world: ground truth, odometry, landmarks and per-frame observations.

    Attributes:
        gt_poses: (T, 3) float64 true map-local poses.
        odom_poses: (T, 3) float64 odometry poses (odometry frame, starting at the origin).
        landmarks_xy: (L, 2) float64 landmark positions.
        observations: T per-frame observations (CPU tensors).
        distance_m: length of the true path.
        config: the generating parameters.
        seed: the generating seed.
    """

    gt_poses: np.ndarray
    odom_poses: np.ndarray
    landmarks_xy: np.ndarray
    observations: list[RangeBearingObservation]
    distance_m: float
    config: SimulationConfig
    seed: int


@dataclass(frozen=True)
class SimulationResult:
    """Trajectories and figures of one simulated run.

    Attributes:
        world: the simulated world.
        filter_poses: (T, 3) float64 filter estimates (posterior weighted means).
        dead_reckoning_poses: (T, 3) float64 odometry-only poses anchored at the true start.
        filter_ate_m: RMSE of the filter's position error (no alignment).
        dead_reckoning_ate_m: RMSE of dead reckoning's position error.
        dead_reckoning_final_error_m: dead reckoning's position error at the last frame.
        num_resamples: steps that resampled.
        num_degenerate: steps that reported a degenerate observation.
        filter_time_s: wall-clock time of the filter loop (all T steps).
        device: the filter's device.
    """

    world: SimulatedWorld
    filter_poses: np.ndarray
    dead_reckoning_poses: np.ndarray
    filter_ate_m: float
    dead_reckoning_ate_m: float
    dead_reckoning_final_error_m: float
    num_resamples: int
    num_degenerate: int
    filter_time_s: float
    device: str

    @property
    def distance_m(self) -> float:
        return self.world.distance_m

    @property
    def num_steps(self) -> int:
        return len(self.world.observations)

    @property
    def ms_per_step(self) -> float:
        return 1e3 * self.filter_time_s / max(self.num_steps, 1)


def position_rmse(estimate: np.ndarray, truth: np.ndarray) -> float:
    """ATE: root-mean-square position error, no alignment.

    Args:
        estimate: (T, ≥2) poses or positions.
        truth: (T, ≥2) poses or positions.

    Returns:
        `sqrt(mean_t ‖p_t − p̂_t‖²)` in metres.
    """
    if estimate.shape[0] != truth.shape[0]:
        raise ValueError(f"trajectories differ in length: {estimate.shape[0]} vs {truth.shape[0]}")
    err = np.asarray(estimate, dtype=np.float64)[:, :2] - np.asarray(truth, dtype=np.float64)[:, :2]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def _smooth_profile(rng: np.random.Generator, s: np.ndarray, wavelengths: tuple[float, float]) -> np.ndarray:
    """A sum of three sinusoids in s with random wavelengths and phases, scaled to [-1, 1]."""
    lam = rng.uniform(*wavelengths, size=3)
    phase = rng.uniform(0.0, 2.0 * math.pi, size=3)
    amp = rng.uniform(0.3, 1.0, size=3)
    amp = amp / amp.sum()
    return np.sum(amp[:, None] * np.sin(2.0 * math.pi * s[None] / lam[:, None] + phase[:, None]), axis=0)


def make_world(seed: int, config: SimulationConfig | None = None) -> SimulatedWorld:
    """Generates a world from a seed.

    Args:
        seed: seeds a `numpy.random.Generator` for everything in the world.
        config: the world's parameters; default `SimulationConfig()`.

    Returns:
        The world: the true path (arcs of smoothly varying curvature at a smoothly varying speed),
        drifting odometry, landmarks along the path and their noisy range–bearing measurements.
    """
    cfg = SimulationConfig() if config is None else config
    rng = np.random.default_rng(seed)
    v_min, v_max = cfg.speed_range_m_per_s

    # Speed over time, then arc length per frame, until the distance is driven.
    max_steps = int(math.ceil(cfg.distance_m / (v_min * cfg.dt_s))) + 1
    t = np.arange(max_steps) * cfg.dt_s
    speed = 0.5 * (v_min + v_max) + 0.5 * (v_max - v_min) * _smooth_profile(rng, t, (30.0, 120.0))
    ds_all = speed * cfg.dt_s
    num_steps = int(np.searchsorted(np.cumsum(ds_all), cfg.distance_m)) + 1
    ds = ds_all[:num_steps]  # (T-1,) arc length of each increment
    s_mid = np.cumsum(ds) - 0.5 * ds
    curvature = cfg.max_curvature_per_m * _smooth_profile(rng, s_mid, cfg.curvature_wavelengths_m)

    # True increments: constant-curvature arcs, i.e. exp((ds, 0, κ ds)).
    xi_true = np.stack([ds, np.zeros_like(ds), curvature * ds], axis=1)  # (T-1, 3)
    x0 = np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
    gt = integrate_increments(torch.from_numpy(x0), se2.exp(torch.from_numpy(xi_true))).numpy()  # (T, 3)

    # Odometry: scale error, random-walk heading bias per metre, white noise (in the tangent space).
    scale = 1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.odom_scale_error)
    bias0 = rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.odom_heading_bias_rad_per_m)
    bias = bias0 + np.cumsum(rng.normal(0.0, cfg.odom_heading_bias_walk_rad_per_m * np.sqrt(ds)))
    noise_std = np.maximum(np.asarray(cfg.odom_noise_frac) * np.abs(xi_true), np.asarray(cfg.odom_noise_floor))
    xi_odom = xi_true * np.array([scale, 1.0, 1.0]) + noise_std * rng.standard_normal(xi_true.shape)
    xi_odom[:, 2] += bias * ds
    odom = integrate_increments(torch.zeros(3, dtype=torch.float64), se2.exp(torch.from_numpy(xi_odom))).numpy()

    # Landmarks at random arc lengths, offset sideways from the path.
    num_landmarks = max(1, int(cfg.distance_m / cfg.landmark_spacing_m))
    anchor = rng.integers(0, len(gt), size=num_landmarks)
    lateral = rng.uniform(-cfg.landmark_corridor_m, cfg.landmark_corridor_m, size=num_landmarks)
    along = rng.uniform(-cfg.landmark_spacing_m, cfg.landmark_spacing_m, size=num_landmarks)
    landmarks = se2.transform_points(
        torch.from_numpy(gt[anchor]), torch.from_numpy(np.stack([along, lateral], axis=1))[:, None]
    )[:, 0].numpy()  # (L, 2)

    # Range-bearing measurements of the landmarks in sensor range.
    observations = []
    for pose in gt:
        offset = landmarks - pose[:2]
        true_range = np.hypot(offset[:, 0], offset[:, 1])
        ids = np.flatnonzero(true_range < cfg.sensor_range_m)
        ranges = true_range[ids] + cfg.range_noise_m * rng.standard_normal(ids.size)
        bearings = np.arctan2(offset[ids, 1], offset[ids, 0]) - pose[2]
        bearings = bearings + cfg.bearing_noise_rad * rng.standard_normal(ids.size)
        observations.append(
            RangeBearingObservation(
                landmark_ids=torch.from_numpy(ids.astype(np.int64)),
                ranges_m=torch.from_numpy(ranges),
                bearings_rad=se2.wrap_angle(torch.from_numpy(bearings)),
            )
        )
    return SimulatedWorld(
        gt_poses=gt,
        odom_poses=odom,
        landmarks_xy=landmarks,
        observations=observations,
        distance_m=float(ds.sum()),
        config=cfg,
        seed=seed,
    )


def run_simulation(
    seed: int,
    *,
    sim_config: SimulationConfig | None = None,
    filter_config: FilterConfig | None = None,
    device: torch.device | str = "cpu",
    world: SimulatedWorld | None = None,
) -> SimulationResult:
    """Runs the particle filter and dead reckoning on a simulated world and scores both.

    The filter starts from `FilterConfig`'s Gaussian around the true start pose, applies the first
    frame's observation, then one odometry increment and one observation per frame. Dead reckoning
    integrates the same odometry from the exact true start pose.

    Args:
        seed: seeds the world (unless `world` is given) and the filter's CPU `torch.Generator`.
        sim_config: the world's parameters (ignored when `world` is given).
        filter_config: default `FilterConfig()` (τ_s = 1 is right: the scores are log-likelihoods).
        device: where the particles live.
        world: a world made by `make_world`, to reuse one across runs.

    Returns:
        The trajectories, ATEs and timing.
    """
    world = make_world(seed, sim_config) if world is None else world
    fcfg = FilterConfig() if filter_config is None else filter_config
    device = torch.device(device)
    model = RangeBearingModel(
        torch.from_numpy(world.landmarks_xy).to(device, torch.float32),
        world.config.range_noise_m,
        world.config.bearing_noise_rad,
    )
    pf = ParticleFilter(fcfg, device, observation_model=model)
    odom = torch.from_numpy(world.odom_poses)
    increments = odometry_increments(odom).to(torch.float32)  # (T-1, 3)
    observations = [  # moved before timing: the loop measures the filter only
        RangeBearingObservation(o.landmark_ids.to(device), o.ranges_m.to(device), o.bearings_rad.to(device))
        for o in world.observations
    ]
    dt = world.config.dt_s

    generator = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    state = pf.init(torch.from_numpy(world.gt_poses[0]), generator, timestamp_s=0.0)
    estimates = np.empty_like(world.gt_poses)
    num_resamples = num_degenerate = 0
    for t, observation in enumerate(observations):
        u = None if t == 0 else increments[t - 1]
        state, info = pf.step(state, u, observation, generator, timestamp_s=t * dt)
        estimates[t] = info.estimate.numpy()
        num_resamples += info.resampled
        num_degenerate += info.degenerate
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    filter_time_s = time.perf_counter() - start

    dr = dead_reckoning(odom, torch.from_numpy(world.gt_poses[0])).numpy()
    final_error = float(np.hypot(*(dr[-1, :2] - world.gt_poses[-1, :2])))
    return SimulationResult(
        world=world,
        filter_poses=estimates,
        dead_reckoning_poses=dr,
        filter_ate_m=position_rmse(estimates, world.gt_poses),
        dead_reckoning_ate_m=position_rmse(dr, world.gt_poses),
        dead_reckoning_final_error_m=final_error,
        num_resamples=num_resamples,
        num_degenerate=num_degenerate,
        filter_time_s=filter_time_s,
        device=str(device),
    )

"""Simulated wheel odometry and GPS from ground-truth poses.

Odometry: each increment u_t = T_{t-1}^{-1} · T_t of the true SE(2) poses is corrupted as
    x' = (1 + s) · x + n_x,  y' = (1 + s) · y + n_y,  θ' = (1 + s_ω) · θ + b · |u| + w_t + n_θ,
with a distance scale error s, a yaw-rate scale error s_ω, a heading drift b per metre driven, a
heading random walk w_t ~ N(0, σ_w² · |u|), and white noise n ~ N(0, (noise_frac · |u|)²) per axis;
the odometry poses are the composition of the corrupted increments from (0, 0, 0). Per route the
error parameters are drawn (random signs, magnitudes in the configured ranges) until the final
dead-reckoning error lies within `OdometryConfig.drift_frac` of the distance driven.

GPS: the true position plus a first-order Gauss–Markov bias (stationary std `bias_sigma_m`,
correlation time `correlation_time_s`) plus white noise; each fix carries the marginal covariance
(bias² + white²) · I.

SE(2) here is a few private float64 numpy helpers (host-side data generation, no torch needed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevpf_core.data.world.presets import GpsConfig, OdometryConfig

__all__ = ["OdometryErrors", "dead_reckoning_drift", "simulate_gps", "simulate_odometry"]

_MAX_DRAWS = 200


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊕ b for (3,) poses."""
    c, s = np.cos(a[2]), np.sin(a[2])
    theta = (a[2] + b[2] + np.pi) % (2 * np.pi) - np.pi
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], theta])


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a⁻¹ ⊕ b for (N, 3) pose arrays: increments from a to b in a's frame."""
    d = b[:, :2] - a[:, :2]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dtheta = (b[:, 2] - a[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dtheta], axis=1)


def _integrate(increments: np.ndarray, start: np.ndarray) -> np.ndarray:
    poses = np.empty((len(increments) + 1, 3))
    poses[0] = start
    for i, u in enumerate(increments):
        poses[i + 1] = _compose(poses[i], u)
    return poses


@dataclass(frozen=True)
class OdometryErrors:
    """The error parameters drawn for one route.

    Attributes:
        scale: distance scale error s (odometry reports (1 + s) times the true distance).
        yaw_scale: yaw-rate scale error s_ω.
        drift_rad_per_m: heading drift b per metre driven (counter-clockwise positive).
    """

    scale: float
    yaw_scale: float
    drift_rad_per_m: float


def dead_reckoning_drift(gt_pose: np.ndarray, odom_pose: np.ndarray) -> float:
    """Final position error of dead reckoning over the distance driven (a fraction, e.g. 0.08).

    Dead reckoning starts at the true first pose and applies the odometry's motion:
    T_dr,t = T_gt,0 ⊕ (T_odom,0⁻¹ ⊕ T_odom,t).

    Args:
        gt_pose: (F, 3) true poses (any planar frame). odom_pose: (F, 3) odometry poses.
    """
    if gt_pose.shape != odom_pose.shape or gt_pose.ndim != 2 or gt_pose.shape[1] != 3 or len(gt_pose) < 2:
        raise ValueError(f"poses must be matching (F ≥ 2, 3) arrays, got {gt_pose.shape} and {odom_pose.shape}")
    last = _relative(odom_pose[:1], odom_pose[-1:])[0]
    final = _compose(gt_pose[0], last)
    distance = float(np.linalg.norm(np.diff(gt_pose[:, :2], axis=0), axis=1).sum())
    return float(np.linalg.norm(final[:2] - gt_pose[-1, :2]) / max(distance, 1e-9))


def _signed(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.choice([-1.0, 1.0]) * rng.uniform(*bounds))


def simulate_odometry(
    gt_pose: np.ndarray, config: OdometryConfig, rng: np.random.Generator
) -> tuple[np.ndarray, OdometryErrors, float]:
    """Wheel odometry for a route.

    Args:
        gt_pose: (F, 3) float64 true poses (x, y, θ) at the frames, any planar frame.
        config: the error model.
        rng: the route's odometry stream.

    Returns:
        odom_pose: (F, 3) float64 odometry poses, starting at (0, 0, 0).
        errors: the drawn error parameters.
        drift: the dead-reckoning drift (final error / distance), within `config.drift_frac`.

    Raises:
        ValueError: when no draw gives a drift within `config.drift_frac` (the ranges do not fit the
            route; e.g. a very short route cannot drift 5 % with a small heading drift).
    """
    u = _relative(gt_pose[:-1], gt_pose[1:])
    dist = np.hypot(u[:, 0], u[:, 1])
    lo, hi = config.drift_frac
    for _ in range(_MAX_DRAWS):
        errors = OdometryErrors(
            scale=_signed(rng, config.scale_error_frac),
            yaw_scale=_signed(rng, config.yaw_scale_error_frac),
            drift_rad_per_m=_signed(rng, config.heading_drift_rad_per_m),
        )
        noise = rng.standard_normal(u.shape) * config.noise_frac
        walk = rng.standard_normal(len(u)) * config.heading_walk_rad_per_sqrt_m * np.sqrt(dist)
        measured = np.empty_like(u)
        measured[:, :2] = u[:, :2] * (1.0 + errors.scale) + noise[:, :2] * dist[:, None]
        measured[:, 2] = (
            u[:, 2] * (1.0 + errors.yaw_scale)
            + errors.drift_rad_per_m * dist
            + walk
            + noise[:, 2] * (np.abs(u[:, 2]) + 0.01 * dist)
        )
        odom = _integrate(measured, np.zeros(3))
        drift = dead_reckoning_drift(gt_pose, odom)
        if lo <= drift <= hi:
            return odom, errors, drift
    raise ValueError(
        f"odometry: no error draw out of {_MAX_DRAWS} gives a dead-reckoning drift within {config.drift_frac} "
        f"for a route of {dist.sum():.0f} m; widen odometry.drift_frac or adjust heading_drift_rad_per_m"
    )


def simulate_gps(
    gt_xy: np.ndarray, t_s: np.ndarray, config: GpsConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """GPS fixes at the frame times.

    Args:
        gt_xy: (F, 2) float64 true positions (UTM or local; the noise does not depend on it).
        t_s: (F,) float64 increasing times.
        config: the noise model.
        rng: the route's GPS stream.

    Returns:
        fixes: (F, 2) float64 noisy positions.
        cov_xy_m2: (2, 2) float64 covariance of every fix.
    """
    n = len(gt_xy)
    bias = np.empty((n, 2))
    bias[0] = rng.standard_normal(2) * config.bias_sigma_m
    dt = np.diff(t_s)
    phi = np.exp(-dt / config.correlation_time_s)
    kick = rng.standard_normal((n - 1, 2)) * config.bias_sigma_m
    for i in range(1, n):
        bias[i] = phi[i - 1] * bias[i - 1] + np.sqrt(1.0 - phi[i - 1] ** 2) * kick[i - 1]
    fixes = gt_xy + bias + rng.standard_normal((n, 2)) * config.white_sigma_m
    cov = np.eye(2) * (config.bias_sigma_m**2 + config.white_sigma_m**2)
    return fixes, cov

"""Negative poses for the contrastive matching loss (paper Sec. IV-B; docs/design.md §3.3).

Each training sample is scored at 1 positive pose (the ground truth) and `count` negatives drawn around
it: a distance in [min, max] metres in a uniformly random direction, and a heading offset uniform in
[−max_yaw, +max_yaw]. A negative must lie inside the aerial crop (at least `crop_margin_px` from its
edge) and on valid map pixels, so that its patch is real imagery. Cross-batch negatives are the other
samples' positives, kept where they are far enough from this sample's positive.

Convention: poses are `(x, y, θ)` in map-local metres (x east, y north) and radians, θ counter-clockwise
from east; `T_crop_local` maps map-local metres to continuous crop pixels `(col, row)`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from bevpf_core.config.training import NegativesConfig
from bevpf_core.geometry.se2_np import wrap_angle

__all__ = [
    "NegativeSamplingError",
    "cross_batch_negative_mask",
    "sample_negative_poses",
    "sample_pose_offsets",
]

_MAX_ROUNDS = 64


class NegativeSamplingError(ValueError):
    """Too few candidate poses fit in the crop: the crop is too small for the distance band."""


def sample_pose_offsets(
    num: int,
    *,
    min_dist_m: float,
    max_dist_m: float,
    max_yaw_rad: float,
    radial_power: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Random pose offsets in the distance / heading band.

    Args:
        num: how many.
        min_dist_m, max_dist_m: the distance band; distances d have the CDF
            `(d^p − min^p) / (max^p − min^p)` with `p = radial_power` (2: uniform over the annulus' area).
        max_yaw_rad: heading offsets are uniform in [−max_yaw_rad, +max_yaw_rad].
        rng: the random generator.

    Returns:
        (num, 3) float64 offsets `(dx, dy, dθ)`: `(dx, dy)` in a uniformly random direction of the map
        frame, `dθ` to add to the heading.
    """
    p = float(radial_power)
    u = rng.random(num)
    lo, hi = min_dist_m**p, max_dist_m**p
    dist = (lo + u * (hi - lo)) ** (1.0 / p)
    direction = rng.random(num) * 2.0 * math.pi
    dyaw = (2.0 * rng.random(num) - 1.0) * max_yaw_rad
    return np.stack([dist * np.cos(direction), dist * np.sin(direction), dyaw], axis=-1)


def sample_negative_poses(
    positive_local: np.ndarray,
    num: int,
    *,
    T_crop_local: np.ndarray,
    crop_size_px: int,
    config: NegativesConfig,
    rng: np.random.Generator,
    crop_valid: np.ndarray | None = None,
) -> np.ndarray:
    """Negative poses around a positive, inside an aerial crop.

    Candidates are drawn with `sample_pose_offsets` and kept when their position falls at least
    `config.crop_margin_px` inside the crop and (with `crop_valid`) on a valid crop pixel.

    Args:
        positive_local: (3,) the positive pose `(x, y, θ)`, map-local metres / radians.
        num: how many negatives.
        T_crop_local: (3, 3) map-local metres → continuous crop pixel `(col, row)` (`MapCrop.T_crop_local`).
        crop_size_px: side S of the square crop.
        config: the distance / heading band and the margin.
        rng: the random generator.
        crop_valid: (S, S) bool, crop pixels holding map imagery; None: all.

    Returns:
        (num, 3) float64 poses, headings wrapped to [−π, π).

    Raises:
        NegativeSamplingError: fewer than `num` candidates fit after many draws (the crop is too small
            for `min_dist_m`, or mostly off the map).
    """
    positive = np.asarray(positive_local, dtype=np.float64)
    if positive.shape != (3,) or not np.all(np.isfinite(positive)):
        raise ValueError(f"positive_local must be a finite (3,) pose, got {positive!r}")
    low, high = float(config.crop_margin_px), float(crop_size_px - config.crop_margin_px)
    if high <= low:
        raise NegativeSamplingError(f"crop_margin_px={config.crop_margin_px} leaves nothing of a {crop_size_px}-px crop")
    kept: list[np.ndarray] = []
    need = num
    drawn = 0
    for _ in range(_MAX_ROUNDS):
        if need <= 0:
            break
        batch = max(32, 4 * need)
        drawn += batch
        offsets = sample_pose_offsets(
            batch,
            min_dist_m=config.min_dist_m,
            max_dist_m=config.max_dist_m,
            max_yaw_rad=config.max_yaw_rad,
            radial_power=config.radial_power,
            rng=rng,
        )
        cand = positive[None] + offsets
        cr = cand[:, :2] @ T_crop_local[:2, :2].T + T_crop_local[:2, 2]
        inside = np.all((cr >= low) & (cr <= high), axis=1)
        if crop_valid is not None:
            col = np.clip(cr[:, 0].astype(np.int64), 0, crop_size_px - 1)
            row = np.clip(cr[:, 1].astype(np.int64), 0, crop_size_px - 1)
            inside &= crop_valid[row, col]
        take = cand[inside][:need]
        kept.append(take)
        need -= len(take)
    if need > 0:
        raise NegativeSamplingError(
            f"only {num - need} of {num} negatives fit inside the {crop_size_px}-px crop (margin "
            f"{config.crop_margin_px} px) after {drawn} draws at {config.min_dist_m}–{config.max_dist_m} m: "
            "the crop is too small for the distance band or mostly off the map"
        )
    poses = np.concatenate(kept, axis=0)
    poses[:, 2] = wrap_angle(poses[:, 2])
    return poses


def cross_batch_negative_mask(positives_local: Tensor, map_index: Tensor, min_dist_m: float) -> Tensor:
    """Which other samples' positives are negatives for each sample.

    Args:
        positives_local: (B, 3) positive poses, map-local metres.
        map_index: (B,) int, which map each sample's poses refer to; poses on different maps are never
            compared (they are always negatives).
        min_dist_m: another positive on the same map counts only when at least this far away.

    Returns:
        (B, B) bool; entry (b, k) is True when sample k's positive is a negative for sample b. The
        diagonal is False.
    """
    xy = positives_local[:, :2].double()
    dist = torch.cdist(xy, xy)
    other_map = map_index[:, None] != map_index[None, :]
    mask = other_map | (dist >= min_dist_m)
    mask.fill_diagonal_(False)
    return mask

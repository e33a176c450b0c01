"""Absolute trajectory error (ATE) and absolute heading error, as the paper reports them.

ATE is the RMSE of the 2-D position error in the UTM frame with **no alignment**: every method starts
at the ground-truth pose, so a rigid or similarity fit would hide exactly the drift we measure.
Ground truth is interpolated at the estimate's timestamps (see `trajectory.associate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevpf_core.evaluation.trajectory import DEFAULT_MAX_DT_S, Trajectory, associate
from bevpf_core.geometry.se2_np import wrap_angle

STATISTICS = ("rmse", "mean", "median", "max", "std")


def error_statistics(errors: np.ndarray) -> dict[str, float]:
    """RMSE, mean, median, max and (population) standard deviation of non-negative errors.

    Args:
        errors: (n,) float64, n >= 1.

    Returns:
        ``{"rmse", "mean", "median", "max", "std"}`` as Python floats, in the errors' unit.
    """
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 1 or e.size == 0:
        raise ValueError(f"errors must be a non-empty 1-D array, got shape {e.shape}")
    return {
        "rmse": math.sqrt(float(np.mean(e * e))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "max": float(np.max(e)),
        "std": float(np.std(e)),
    }


@dataclass(frozen=True, eq=False)
class AteResult:
    """Position and heading errors of an estimate against ground truth, and their statistics.

    Position statistics are over ‖xy_est − xy_gt‖ (metres); heading statistics over
    |wrap(θ_est − θ_gt)| (radians, in [0, π]); `std` is the population standard deviation.

    Attributes:
        n: number of associated poses.
        rmse_m, mean_m, median_m, max_m, std_m: position error statistics, metres (rmse is the ATE).
        heading_rmse_rad, heading_mean_rad, heading_median_rad, heading_max_rad, heading_std_rad:
            absolute heading error statistics, radians (the `_deg` properties give degrees).
        t_s: (n,) float64 stamps of the associated poses.
        position_errors_m: (n,) float64 per-pose position error, metres.
        heading_errors_rad: (n,) float64 per-pose signed heading error θ_est − θ_gt in [-π, π).
        n_dropped_outside: estimate poses outside the ground truth's time span.
        n_dropped_gap: estimate poses inside ground-truth gaps longer than `max_dt_s`.
        max_dt_s: the association's gap limit, seconds.
    """

    n: int
    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    std_m: float
    heading_rmse_rad: float
    heading_mean_rad: float
    heading_median_rad: float
    heading_max_rad: float
    heading_std_rad: float
    t_s: np.ndarray
    position_errors_m: np.ndarray
    heading_errors_rad: np.ndarray
    n_dropped_outside: int
    n_dropped_gap: int
    max_dt_s: float

    @classmethod
    def from_errors(
        cls,
        t_s: np.ndarray,
        position_errors_m: np.ndarray,
        heading_errors_rad: np.ndarray,
        *,
        n_dropped_outside: int = 0,
        n_dropped_gap: int = 0,
        max_dt_s: float = DEFAULT_MAX_DT_S,
    ) -> AteResult:
        """Build the result (statistics included) from per-pose errors, each (n,), n >= 1."""
        arrays = []
        for name, value in (("t_s", t_s), ("position_errors_m", position_errors_m),
                            ("heading_errors_rad", heading_errors_rad)):
            array = np.array(value, dtype=np.float64)
            if array.ndim != 1 or array.shape != np.shape(t_s):
                raise ValueError(f"AteResult.{name} must have shape (n,) = {np.shape(t_s)}, got {array.shape}")
            array.setflags(write=False)
            arrays.append(array)
        t, position, heading = arrays
        pos = error_statistics(position)
        head = error_statistics(np.abs(heading))
        return cls(
            n=int(t.size),
            **{f"{k}_m": v for k, v in pos.items()},
            **{f"heading_{k}_rad": v for k, v in head.items()},
            t_s=t,
            position_errors_m=position,
            heading_errors_rad=heading,
            n_dropped_outside=int(n_dropped_outside),
            n_dropped_gap=int(n_dropped_gap),
            max_dt_s=float(max_dt_s),
        )

    @property
    def n_dropped(self) -> int:
        return self.n_dropped_outside + self.n_dropped_gap

    @property
    def heading_rmse_deg(self) -> float:
        return math.degrees(self.heading_rmse_rad)

    @property
    def heading_mean_deg(self) -> float:
        return math.degrees(self.heading_mean_rad)

    @property
    def heading_median_deg(self) -> float:
        return math.degrees(self.heading_median_rad)

    @property
    def heading_max_deg(self) -> float:
        return math.degrees(self.heading_max_rad)

    @property
    def heading_std_deg(self) -> float:
        return math.degrees(self.heading_std_rad)

    def to_dict(self) -> dict:
        """The counts and statistics (no per-pose arrays) as plain JSON-ready values."""
        return {
            "n": self.n,
            "n_dropped_outside": self.n_dropped_outside,
            "n_dropped_gap": self.n_dropped_gap,
            "max_dt_s": self.max_dt_s,
            "position_m": {k: getattr(self, f"{k}_m") for k in STATISTICS},
            "heading_rad": {k: getattr(self, f"heading_{k}_rad") for k in STATISTICS},
            "heading_deg": {k: getattr(self, f"heading_{k}_deg") for k in STATISTICS},
        }


def ate(est: Trajectory, gt: Trajectory, *, max_dt_s: float = DEFAULT_MAX_DT_S) -> AteResult:
    """Absolute trajectory error of `est` against `gt`, without alignment (the paper's ATE).

    Convention:
        Both trajectories are in the same UTM zone and on the same clock; ground truth is
        interpolated at the estimate's stamps (`associate`), so the error is evaluated at every
        estimate pose that can be associated.

    Args:
        est: the estimated trajectory.
        gt: the ground-truth trajectory.
        max_dt_s: the longest ground-truth interval to interpolate across, seconds.

    Returns:
        The `AteResult`.

    Raises:
        ValueError: no estimate pose can be associated with the ground truth.
    """
    pairs = associate(est, gt, max_dt_s=max_dt_s)
    if len(pairs.est) == 0:
        span = f"[{float(gt.t_s[0])!r}, {float(gt.t_s[-1])!r}] s" if len(gt) else "(empty)"
        raise ValueError(
            f"no estimate pose could be associated with the ground truth: of {len(est)} poses, "
            f"{pairs.n_outside} lie outside its time span {span} and {pairs.n_in_gaps} in ground-truth "
            f"gaps longer than max_dt_s = {max_dt_s} s"
        )
    position = np.linalg.norm(pairs.est.xy - pairs.gt.xy, axis=1)
    heading = wrap_angle(pairs.est.theta - pairs.gt.theta)
    return AteResult.from_errors(
        pairs.est.t_s, position, heading,
        n_dropped_outside=pairs.n_outside, n_dropped_gap=pairs.n_in_gaps, max_dt_s=pairs.max_dt_s,
    )


def cumulative_error_distribution(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Fraction of errors at or below each threshold (the empirical CDF).

    Args:
        errors: (n,) finite errors, n >= 1 (e.g. `AteResult.position_errors_m`).
        thresholds: (K,) thresholds in the errors' unit.

    Returns:
        (K,) float64 fractions in [0, 1], non-decreasing where the thresholds are.
    """
    e = np.asarray(errors, dtype=np.float64)
    thr = np.asarray(thresholds, dtype=np.float64)
    if e.ndim != 1 or e.size == 0:
        raise ValueError(f"errors must be a non-empty 1-D array, got shape {e.shape}")
    if not np.isfinite(e).all():
        raise ValueError("errors must be finite")
    if thr.ndim != 1:
        raise ValueError(f"thresholds must be a 1-D array, got shape {thr.shape}")
    return np.searchsorted(np.sort(e), thr, side="right") / e.size

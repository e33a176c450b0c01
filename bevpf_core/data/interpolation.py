"""Time alignment of streams: sorting stamps, nearest-neighbour pairing, pose and position interpolation.

Timestamps are integer nanoseconds (`int64`), so equal stamps compare equal and no float rounding
enters the search; poses and positions are float64 numpy arrays (absolute UTM stays exact).

Convention:
    A query stamp is *covered* by a stream when it equals one of the stream's stamps, or when it lies
    strictly between two consecutive stamps whose gap is at most `max_gap_ns`. Stamps before the
    first or after the last sample are never covered (no extrapolation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bevpf_core.geometry import se2

__all__ = [
    "SortedStamps",
    "interpolate_linear",
    "interpolate_se2",
    "match_nearest",
    "sort_stamps",
]


@dataclass(frozen=True)
class SortedStamps:
    """The result of `sort_stamps`.

    Attributes:
        order: (K,) int64 indices into the input that give increasing, unique stamps.
        n_out_of_order: how many input stamps were smaller than their predecessor.
        n_duplicates: how many input samples were dropped because an earlier one had the same stamp.
    """

    order: np.ndarray
    n_out_of_order: int
    n_duplicates: int


def sort_stamps(stamps_ns: np.ndarray) -> SortedStamps:
    """Order samples by stamp (stable) and drop repeated stamps, keeping the first sample of each.

    Args:
        stamps_ns: (N,) int64 stamps in the order the samples were recorded.
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    n_out_of_order = int(np.count_nonzero(np.diff(stamps_ns) < 0)) if stamps_ns.size > 1 else 0
    order = np.argsort(stamps_ns, kind="stable")
    sorted_ns = stamps_ns[order]
    keep = np.ones(order.size, dtype=bool)
    keep[1:] = sorted_ns[1:] != sorted_ns[:-1]
    return SortedStamps(order[keep], n_out_of_order, int(order.size - np.count_nonzero(keep)))


def _brackets(
    query_ns: np.ndarray, stamps_ns: np.ndarray, max_gap_ns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Indices a ≤ b of the samples around each query, the weight of b, and the covered mask."""
    query_ns = np.asarray(query_ns, dtype=np.int64)
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    n = stamps_ns.size
    if n == 0:
        zeros = np.zeros(query_ns.shape, dtype=np.int64)
        return zeros, zeros, np.zeros(query_ns.shape), np.zeros(query_ns.shape, dtype=bool)
    a = np.searchsorted(stamps_ns, query_ns, side="right") - 1  # last sample at or before the query
    a_clip = np.clip(a, 0, n - 1)
    b = np.clip(a + 1, 0, n - 1)
    exact = (a >= 0) & (stamps_ns[a_clip] == query_ns)
    inside = (a >= 0) & (a + 1 < n)
    gap = stamps_ns[b] - stamps_ns[a_clip]
    covered = exact | (inside & (gap <= max_gap_ns))
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(exact | ~inside, 0.0, (query_ns - stamps_ns[a_clip]) / np.maximum(gap, 1))
    return a_clip, np.where(exact, a_clip, b), w.astype(np.float64), covered


def interpolate_se2(
    query_ns: np.ndarray, stamps_ns: np.ndarray, poses: np.ndarray, max_gap_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate planar poses to query stamps along the SE(2) geodesic (a constant-curvature arc).

    Args:
        query_ns: (M,) int64 query stamps.
        stamps_ns: (N,) int64 strictly increasing sample stamps.
        poses: (N, 3) float64 `(x, y, θ)` samples.
        max_gap_ns: the largest gap between two samples that is bridged.

    Returns:
        `(poses_q, covered)`: (M, 3) float64 poses (NaN where not covered) and the (M,) bool mask.
    """
    poses = np.asarray(poses, dtype=np.float64)
    a, b, w, covered = _brackets(query_ns, stamps_ns, max_gap_ns)
    out = np.full((len(a), 3), np.nan)
    if covered.any() and poses.size:
        pa = torch.from_numpy(poses[a[covered]])
        pb = torch.from_numpy(poses[b[covered]])
        out[covered] = se2.interpolate(pa, pb, torch.from_numpy(w[covered])).numpy()
    return out, covered


def interpolate_linear(
    query_ns: np.ndarray, stamps_ns: np.ndarray, values: np.ndarray, max_gap_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Linearly interpolate samples of any trailing shape (positions, covariances) to query stamps.

    Args:
        query_ns: (M,) int64 query stamps.
        stamps_ns: (N,) int64 strictly increasing sample stamps.
        values: (N, ...) float64 samples.
        max_gap_ns: the largest gap between two samples that is bridged.

    Returns:
        `(values_q, covered)`: (M, ...) float64 (NaN where not covered) and the (M,) bool mask.
    """
    values = np.asarray(values, dtype=np.float64)
    a, b, w, covered = _brackets(query_ns, stamps_ns, max_gap_ns)
    out = np.full((len(a), *values.shape[1:]), np.nan)
    if covered.any() and values.size:
        wb = w[covered].reshape(-1, *([1] * (values.ndim - 1)))
        va, vb = values[a[covered]], values[b[covered]]
        out[covered] = va + wb * (vb - va)
    return out, covered


def match_nearest(query_ns: np.ndarray, stamps_ns: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """The index of the nearest sample to each query, when within `tolerance_ns`.

    Args:
        query_ns: (M,) int64 query stamps.
        stamps_ns: (N,) int64 increasing sample stamps.
        tolerance_ns: the largest |Δt| accepted.

    Returns:
        `(index, matched)`: (M,) int64 indices (-1 where unmatched) and the (M,) bool mask. Ties go to
        the earlier sample. A sample may be the match of several queries.
    """
    query_ns = np.asarray(query_ns, dtype=np.int64)
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if stamps_ns.size == 0:
        return np.full(query_ns.shape, -1, dtype=np.int64), np.zeros(query_ns.shape, dtype=bool)
    right = np.clip(np.searchsorted(stamps_ns, query_ns, side="left"), 0, stamps_ns.size - 1)
    left = np.clip(right - 1, 0, stamps_ns.size - 1)
    d_left = np.abs(query_ns - stamps_ns[left])
    d_right = np.abs(stamps_ns[right] - query_ns)
    index = np.where(d_left <= d_right, left, right)
    matched = np.minimum(d_left, d_right) <= tolerance_ns
    return np.where(matched, index, -1).astype(np.int64), matched

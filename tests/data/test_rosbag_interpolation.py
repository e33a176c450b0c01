"""Time alignment used by the bag reader (bevpf_core.data.interpolation)."""

from __future__ import annotations

import numpy as np
import pytest

from bevpf_core.data.interpolation import interpolate_linear, interpolate_se2, match_nearest, sort_stamps

NS = 1_000_000_000


def _arc_pose(
    t_s: np.ndarray, speed_mps: float = 2.0, yaw_rate_rps: float = 0.3, start=(5.0e5, 4.6e6, 0.4)
) -> np.ndarray:
    """Exact pose on a constant-curvature arc at times t (the SE(2) geodesic between any two of its poses)."""
    x0, y0, th0 = start
    th = th0 + yaw_rate_rps * t_s
    r = speed_mps / yaw_rate_rps
    x = x0 + r * (np.sin(th) - np.sin(th0))
    y = y0 - r * (np.cos(th) - np.cos(th0))
    return np.stack([x, y, np.angle(np.exp(1j * th))], axis=-1)


def test_sort_stamps_counts_out_of_order_and_duplicates():
    stamps = np.array([10, 20, 15, 30, 30, 25, 40], dtype=np.int64)
    result = sort_stamps(stamps)
    assert result.n_out_of_order == 2  # 20 → 15 and 30 → 25
    assert result.n_duplicates == 1
    np.testing.assert_array_equal(stamps[result.order], [10, 15, 20, 25, 30, 40])
    assert result.order[4] == 3  # the first of the two 30s is kept


def test_se2_interpolation_is_exact_on_constant_curvature_arcs_in_absolute_utm():
    t_samples = np.arange(0.0, 5.0, 0.02)  # 50 Hz odometry
    poses = _arc_pose(t_samples)
    t_query = np.array([0.0, 0.013, 1.2345, 3.333, 4.98])
    out, covered = interpolate_se2(
        np.round(t_query * NS).astype(np.int64), np.round(t_samples * NS).astype(np.int64), poses, NS // 10
    )
    assert covered.all()
    expected = _arc_pose(t_query)
    np.testing.assert_allclose(out[:, :2], expected[:, :2], rtol=0, atol=1e-6)  # metres at 10⁶–10⁷ m
    np.testing.assert_allclose(np.angle(np.exp(1j * (out[:, 2] - expected[:, 2]))), 0, atol=1e-9)


def test_se2_interpolation_turns_the_short_way_across_pi():
    stamps = np.array([0, NS], dtype=np.int64)
    poses = np.array([[0.0, 0.0, np.pi - 0.1], [0.0, 0.0, -np.pi + 0.1]])
    out, _ = interpolate_se2(np.array([NS // 2]), stamps, poses, NS)
    assert abs(abs(out[0, 2]) - np.pi) < 1e-9


def test_gaps_and_span_limit_coverage():
    stamps = np.array([0, 100, 200, 900, 1000], dtype=np.int64)
    poses = np.zeros((5, 3))
    poses[:, 0] = stamps
    query = np.array([-1, 0, 150, 500, 900, 950, 1000, 1001], dtype=np.int64)
    out, covered = interpolate_se2(query, stamps, poses, max_gap_ns=150)
    np.testing.assert_array_equal(covered, [False, True, True, False, True, True, True, False])
    np.testing.assert_allclose(out[covered, 0], [0, 150, 900, 950, 1000])
    assert np.isnan(out[~covered]).all()
    # An exact match is covered even when both neighbours are far away.
    _, covered = interpolate_se2(np.array([900]), stamps, poses, max_gap_ns=1)
    assert covered.all()


def test_linear_interpolation_of_positions_and_covariances():
    stamps = np.array([0, 10], dtype=np.int64)
    cov = np.array([np.eye(2), 3 * np.eye(2)])
    out, covered = interpolate_linear(np.array([5, 11]), stamps, cov, 20)
    np.testing.assert_allclose(out[0], 2 * np.eye(2))
    assert covered.tolist() == [True, False]


def test_match_nearest_with_tolerance():
    stamps = np.array([0, 100, 200], dtype=np.int64)
    index, matched = match_nearest(np.array([-5, 49, 50, 51, 230, 260]), stamps, tolerance_ns=40)
    np.testing.assert_array_equal(index, [0, -1, -1, -1, 2, -1])
    np.testing.assert_array_equal(matched, [True, False, False, False, True, False])
    index, _ = match_nearest(np.array([50, 51]), stamps, tolerance_ns=60)
    np.testing.assert_array_equal(index, [0, 1])  # a tie goes to the earlier sample
    index, matched = match_nearest(np.array([1, 2]), np.zeros(0, np.int64), 10)
    assert (index == -1).all() and not matched.any()


@pytest.mark.parametrize("n", [0, 1])
def test_interpolating_from_tiny_streams(n):
    stamps = np.arange(n, dtype=np.int64) * 10
    out, covered = interpolate_se2(np.array([0, 5]), stamps, np.zeros((n, 3)), 100)
    assert covered.tolist() == ([True, False] if n == 1 else [False, False])

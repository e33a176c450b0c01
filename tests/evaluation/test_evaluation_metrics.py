"""ATE, heading error and error CDFs (bevpf_core.evaluation.metrics)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bevpf_core.evaluation.metrics import AteResult, ate, cumulative_error_distribution, error_statistics
from bevpf_core.evaluation.trajectory import Trajectory, read_tum
from bevpf_core.geometry.se2_np import wrap_angle

E0, N0 = 458_074.0, 5_429_380.0


def _line(n: int, dt: float = 0.1) -> Trajectory:
    t = 1.7e9 + dt * np.arange(n)
    return Trajectory(t, np.stack([E0 + 2.0 * np.arange(n) * dt, np.full(n, N0)], axis=1), np.zeros(n))


def test_constant_offset_gives_constant_error():
    gt = _line(50)
    est = Trajectory(gt.t_s, gt.xy + [3.0, -4.0], wrap_angle(gt.theta + 0.1))
    r = ate(est, gt)
    assert r.n == 50 and r.n_dropped == 0
    for value in (r.rmse_m, r.mean_m, r.median_m, r.max_m):
        assert value == pytest.approx(5.0, abs=1e-9)
    assert r.std_m == pytest.approx(0.0, abs=1e-9)
    assert r.heading_rmse_rad == pytest.approx(0.1, abs=1e-12)
    assert r.heading_max_deg == pytest.approx(math.degrees(0.1), abs=1e-10)
    np.testing.assert_allclose(r.heading_errors_rad, 0.1, atol=1e-12)


def test_heading_error_is_signed_and_wraps_at_pi():
    gt = _line(4)
    gt = Trajectory(gt.t_s, gt.xy, np.full(4, -math.pi + 0.01))
    est = Trajectory(gt.t_s, gt.xy, np.full(4, math.pi - 0.01))  # 0.02 rad clockwise of gt, not 2π - 0.02
    r = ate(est, gt)
    np.testing.assert_allclose(r.heading_errors_rad, -0.02, atol=1e-12)
    assert r.heading_rmse_rad == pytest.approx(0.02, abs=1e-12)
    assert r.rmse_m == 0.0


def test_statistics_match_numpy_on_random_errors():
    rng = np.random.default_rng(7)
    gt = _line(101)
    offsets = rng.normal(0.0, 2.0, (101, 2))
    dtheta = rng.uniform(-3.0, 3.0, 101)
    est = Trajectory(gt.t_s, gt.xy + offsets, wrap_angle(gt.theta + dtheta))
    r = ate(est, gt)
    e = np.linalg.norm(offsets, axis=1)
    np.testing.assert_allclose(r.position_errors_m, e, atol=1e-8)
    assert r.rmse_m == pytest.approx(np.sqrt(np.mean(e**2)), abs=1e-8)
    assert r.mean_m == pytest.approx(e.mean(), abs=1e-8)
    assert r.median_m == pytest.approx(np.median(e), abs=1e-8)
    assert r.max_m == pytest.approx(e.max(), abs=1e-8)
    assert r.std_m == pytest.approx(e.std(), abs=1e-8)
    assert r.heading_mean_rad == pytest.approx(np.abs(dtheta).mean(), abs=1e-12)
    assert r.heading_median_deg == pytest.approx(math.degrees(np.median(np.abs(dtheta))), abs=1e-9)


def test_ate_interpolates_ground_truth_at_estimate_stamps():
    # Ground truth at 10 Hz moving east at 2 m/s; the estimate sits on the true path at 25 Hz, offset
    # 1 m north, so every interpolated error is exactly 1 m (and would not be with nearest-stamp matching).
    gt = _line(101, dt=0.1)
    t = gt.t_s[0] + 0.04 * np.arange(1, 250)
    est = Trajectory(t, np.stack([E0 + 2.0 * (t - gt.t_s[0]), np.full(t.size, N0 + 1.0)], axis=1), np.zeros(t.size))
    r = ate(est, gt, max_dt_s=0.2)
    assert r.n == 249
    np.testing.assert_allclose(r.position_errors_m, 1.0, atol=1e-6)


def test_ate_counts_dropped_poses_and_fails_when_none_are_left():
    gt = _line(10)  # spans 0.9 s
    est = Trajectory(gt.t_s - 0.45, gt.xy, gt.theta)
    r = ate(est, gt)
    assert (r.n, r.n_dropped_outside, r.n_dropped_gap) == (5, 5, 0)
    late = Trajectory(gt.t_s + 10.0, gt.xy, gt.theta)
    with pytest.raises(ValueError, match=r"no estimate pose could be associated.*of 10 poses, 10 lie outside"):
        ate(late, gt)
    sparse_gt = gt.select(np.array([0, 9]))  # one 0.9 s interval
    inner = gt.select(np.arange(1, 9))
    with pytest.raises(ValueError, match=r"0 lie outside .* and 8 in ground-truth gaps longer than max_dt_s = 0.5 s"):
        ate(inner, sparse_gt, max_dt_s=0.5)
    assert ate(inner, sparse_gt, max_dt_s=1.0).n == 8


def test_ate_without_alignment_sees_a_rotation_about_the_start(real_data_dir):
    # A rigid rotation of the whole real trajectory about its first pose: the paper's ATE (no
    # alignment) grows with the distance from the start; an aligned metric would report zero.
    gt = read_tum(real_data_dir / "evo" / "georeferenced.tum")
    angle = math.radians(2.0)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    rel = gt.xy - gt.xy[0]
    est = Trajectory(gt.t_s, gt.xy[0] + rel @ rot.T, wrap_angle(gt.theta + angle))
    r = ate(est, gt)
    expected = 2.0 * math.sin(angle / 2.0) * np.linalg.norm(rel, axis=1)  # chord of the rotation
    np.testing.assert_allclose(r.position_errors_m, expected, atol=1e-6)
    assert r.max_m > 1.0
    np.testing.assert_allclose(r.heading_errors_rad, angle, atol=1e-9)


def test_to_dict_is_json_ready_and_consistent():
    gt = _line(20)
    est = Trajectory(gt.t_s, gt.xy + [0.0, 1.0], gt.theta)
    d = ate(est, gt).to_dict()
    json.dumps(d)
    assert set(d["position_m"]) == {"rmse", "mean", "median", "max", "std"}
    assert d["n"] == 20 and d["position_m"]["rmse"] == pytest.approx(1.0)
    assert d["heading_deg"]["max"] == pytest.approx(math.degrees(d["heading_rad"]["max"]))


def test_from_errors_checks_shapes():
    with pytest.raises(ValueError, match=r"position_errors_m must have shape \(n,\)"):
        AteResult.from_errors(np.arange(3.0), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="non-empty"):
        AteResult.from_errors(np.zeros(0), np.zeros(0), np.zeros(0))


def test_error_statistics_even_count_median():
    s = error_statistics(np.array([1.0, 2.0, 3.0, 10.0]))
    assert s == {"rmse": pytest.approx(math.sqrt(114.0 / 4.0)), "mean": 4.0, "median": 2.5, "max": 10.0,
                 "std": pytest.approx(math.sqrt(((9 + 4 + 1 + 36) / 4.0)))}


def test_cumulative_error_distribution():
    errors = np.array([0.5, 1.0, 1.0, 2.0, 4.0])
    cdf = cumulative_error_distribution(errors, np.array([0.0, 0.5, 0.99, 1.0, 3.0, 4.0, 100.0]))
    np.testing.assert_allclose(cdf, [0.0, 0.2, 0.2, 0.6, 0.8, 1.0, 1.0])
    with pytest.raises(ValueError, match="non-empty"):
        cumulative_error_distribution(np.zeros(0), np.array([1.0]))
    with pytest.raises(ValueError, match="finite"):
        cumulative_error_distribution(np.array([1.0, np.nan]), np.array([1.0]))
    with pytest.raises(ValueError, match="thresholds must be a 1-D"):
        cumulative_error_distribution(errors, np.zeros((2, 2)))

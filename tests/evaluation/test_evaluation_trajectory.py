"""Trajectory container, CSV/TUM files, interpolation and association (bevpf_core.evaluation.trajectory)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bevpf_core.evaluation.trajectory import (
    Trajectory,
    associate,
    detect_format,
    interpolate,
    read_csv,
    read_trajectory,
    read_tum,
    write_csv,
    write_tum,
)
from bevpf_core.geometry.se2_np import wrap_angle

E0, N0 = 458_074.0, 5_429_380.0  # UTM 32N, where the evo example trajectory lies


def _traj(t, x, y, theta, **extras) -> Trajectory:
    return Trajectory(np.asarray(t, float), np.stack([x, y], axis=1), np.asarray(theta, float), extras)


def _random_walk(rng: np.random.Generator, n: int) -> Trajectory:
    t = 1.7e9 + np.cumsum(rng.uniform(0.05, 0.2, n))
    xy = np.array([E0, N0]) + np.cumsum(rng.normal(0.0, 0.5, (n, 2)), axis=0)
    return Trajectory(t, xy, rng.uniform(-math.pi, math.pi, n),
                      {"ess": rng.uniform(1, 128, n), "cov_xx": rng.uniform(0, 4, n)})


# ---------------------------------------------------------------------------------------- container


def test_trajectory_copies_to_read_only_float64_and_wraps_theta():
    t = np.array([0.0, 1.0, 2.0])
    xy = np.array([[E0, N0], [E0 + 1, N0], [E0 + 2, N0]], dtype=np.float64)
    theta = np.array([math.pi, 3 * math.pi / 2, -7.0])
    traj = Trajectory(t, xy, theta, {"ess": [1, 2, 3]})
    np.testing.assert_allclose(traj.theta, [-math.pi, -math.pi / 2, -7.0 + 2 * math.pi], atol=1e-15)
    assert traj.theta.min() >= -math.pi and traj.theta.max() < math.pi
    assert traj.xy.dtype == np.float64 and traj.extras["ess"].dtype == np.float64
    assert len(traj) == 3 and traj.poses.shape == (3, 3)
    xy[0, 0] = 0.0  # the trajectory holds its own copy
    assert traj.xy[0, 0] == E0
    with pytest.raises(ValueError):
        traj.xy[0, 0] = 1.0
    with pytest.raises(TypeError):
        traj.extras["new"] = np.zeros(3)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"t_s": [0.0, 1.0], "xy": [[0, 0]] * 3, "theta": [0.0] * 3}, "differ in length"),
        ({"t_s": [0.0, 1.0, 2.0], "xy": [0, 0, 0], "theta": [0.0] * 3}, r"xy must have shape \(T, 2\)"),
        ({"t_s": [0.0, 2.0, 2.0], "xy": [[0, 0]] * 3, "theta": [0.0] * 3}, r"t_s\[2\] = 2.0 s does not follow"),
        ({"t_s": [0.0, 2.0, 1.0], "xy": [[0, 0]] * 3, "theta": [0.0] * 3}, r"strictly increasing: t_s\[2\]"),
        ({"t_s": [0.0, 1.0, 2.0], "xy": [[0, 0], [0, np.nan], [0, 0]], "theta": [0.0] * 3}, "xy is not finite at index 1"),
        ({"t_s": [0.0, 1.0, 2.0], "xy": [[0, 0]] * 3, "theta": [0.0, np.inf, 0.0]}, "theta is not finite at index 1"),
        ({"t_s": [0.0, 1.0, 2.0], "xy": [[0, 0]] * 3, "theta": [0.0] * 3, "extras": {"ess": [1.0]}}, "1 values for 3 poses"),
        ({"t_s": [0.0, 1.0, 2.0], "xy": [[0, 0]] * 3, "theta": [0.0] * 3, "extras": {"x": [1.0] * 3}}, "reserved"),
    ],
)
def test_trajectory_rejects_bad_fields(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Trajectory(**kwargs)


def test_extras_may_hold_nan_and_select_keeps_them():
    traj = _traj([0.0, 1.0, 2.0], [E0] * 3, [N0] * 3, [0.0] * 3, alpha=[np.nan, 0.5, 0.7])
    sub = traj.select(np.array([False, True, True]))
    np.testing.assert_array_equal(sub.t_s, [1.0, 2.0])
    np.testing.assert_array_equal(sub.extras["alpha"], [0.5, 0.7])


# ---------------------------------------------------------------------------------------- files


def test_csv_round_trip_is_exact_with_extras_in_order(tmp_path):
    traj = _random_walk(np.random.default_rng(1), 200)
    path = tmp_path / "run.csv"
    write_csv(path, traj)
    assert path.read_text().splitlines()[0] == "t,x,y,theta,ess,cov_xx"
    back = read_csv(path)
    np.testing.assert_array_equal(back.t_s, traj.t_s)
    np.testing.assert_array_equal(back.xy, traj.xy)
    np.testing.assert_array_equal(back.theta, traj.theta)
    assert list(back.extras) == ["ess", "cov_xx"]
    for name in traj.extras:
        np.testing.assert_array_equal(back.extras[name], traj.extras[name])


def test_csv_columns_in_any_order_with_comments_blank_lines_and_spaces(tmp_path):
    path = tmp_path / "run.csv"
    path.write_text("# written by hand\nx, theta, t, y, ess\n\n458074.5, 0.1, 10.0, 5429380.25, 7\n# gap\n"
                    "458075.5, -0.2, 10.5, 5429381.25, nan\n")
    traj = read_csv(path)
    np.testing.assert_array_equal(traj.t_s, [10.0, 10.5])
    np.testing.assert_array_equal(traj.xy, [[458074.5, 5429380.25], [458075.5, 5429381.25]])
    np.testing.assert_array_equal(traj.theta, [0.1, -0.2])
    assert traj.extras["ess"][0] == 7.0 and np.isnan(traj.extras["ess"][1])


def test_tum_round_trip(tmp_path):
    traj = _random_walk(np.random.default_rng(2), 300)
    traj = Trajectory(traj.t_s, traj.xy, traj.theta, {"z": np.linspace(100.0, 110.0, len(traj))})
    path = tmp_path / "est.tum"
    write_tum(path, traj)
    back = read_tum(path)
    np.testing.assert_array_equal(back.t_s, traj.t_s)
    np.testing.assert_array_equal(back.xy, traj.xy)
    np.testing.assert_array_equal(back.extras["z"], traj.extras["z"])
    np.testing.assert_allclose(wrap_angle(back.theta - traj.theta), 0.0, atol=1e-12)


def test_write_tum_without_z_writes_zero_and_yaw_quaternion(tmp_path):
    path = tmp_path / "est.tum"
    write_tum(path, _traj([1.0], [E0], [N0], [math.pi / 2]))
    fields = [float(v) for v in path.read_text().splitlines()[1].split()]
    np.testing.assert_allclose(fields, [1.0, E0, N0, 0.0, 0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-15)


def test_read_real_tum_file(real_data_dir):
    # evo's example data (MichaelGrupp/evo, test/data/georeferenced.tum, GPL-3.0): 1000 poses in UTM 32N.
    path = real_data_dir / "evo" / "georeferenced.tum"
    traj = read_tum(path)
    raw = np.loadtxt(path)
    assert len(traj) == 1000
    np.testing.assert_array_equal(traj.t_s, raw[:, 0])
    np.testing.assert_array_equal(traj.xy, raw[:, 1:3])
    # Yaw against scipy's intrinsic z-y'-x'' Euler angles (an independent implementation).
    yaw_scipy = Rotation.from_quat(raw[:, 4:8]).as_euler("ZYX")[:, 0]
    np.testing.assert_allclose(wrap_angle(traj.theta - yaw_scipy), 0.0, atol=1e-9)
    assert traj.path_length_m() == pytest.approx(1165.685, abs=1e-3)  # the README's "1.17 km"
    assert traj.t_s[-1] - traj.t_s[0] == pytest.approx(1348.8, abs=1e-3)


CSV_HEADER = "t,x,y,theta\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", r"empty file"),
        ("t,x,y\n0,1,2\n", r":1: missing required column\(s\) theta"),
        ("t,x,y,theta,x\n", r":1: duplicate column\(s\) x"),
        ("t,x,,theta\n", r":1: empty column name"),
        (CSV_HEADER, r"contains no poses"),
        (CSV_HEADER + "0,1,2,0\n1,1,2\n", r":3: expected 4 fields \(t x y theta\), found 3"),
        (CSV_HEADER + "0,1,2,0\n1,1,abc,0\n", r":3: field 'y' is not a number: 'abc'"),
        (CSV_HEADER + "0,1,2,0\n1,1,inf,0\n", r":3: field 'y' is not finite"),
        (CSV_HEADER + "# c\n0,1,2,0\n2,1,2,0\n\n1,1,2,0\n", r":6: timestamp t = 1.0 s does not follow t = 2.0 s \(line 4\)"),
        (CSV_HEADER + "0,1,2,0\n0,1,2,0\n", r":3: timestamp t = 0.0 s does not follow .* strictly increasing"),
    ],
)
def test_read_csv_errors_name_file_line_and_field(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        read_csv(path)
    assert str(path) in str(info.value)


TUM_LINE = "1.0 458074.0 5429380.0 163.0 0 0 0 1\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("# only comments\n", r"contains no poses"),
        (TUM_LINE + "2.0 458074.0 5429380.0 163.0 0 0 1\n", r":2: expected 8 fields \(t x y z qx qy qz qw\), found 7"),
        (TUM_LINE + "2.0 458074.0 5429380.0 163.0 0 0 zero 1\n", r":2: field 'qz' is not a number: 'zero'"),
        (TUM_LINE + "2.0 458074.0 5429380.0 nan 0 0 0 1\n", r":2: field 'z' is not finite"),
        (TUM_LINE + "2.0 458074.0 5429380.0 163.0 0 0 0 0\n", r":2: quaternion .* is zero"),
        ("# header\n" + TUM_LINE + TUM_LINE, r":3: timestamp t = 1.0 s does not follow t = 1.0 s \(line 2\)"),
    ],
)
def test_read_tum_errors_name_file_line_and_field(tmp_path, text, message):
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        read_tum(path)
    assert str(path) in str(info.value)


def test_missing_file_is_a_file_not_found_error_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.tum: no such trajectory file"):
        read_trajectory(tmp_path / "nope.tum")


def test_format_detection(tmp_path):
    traj = _random_walk(np.random.default_rng(3), 5)
    write_csv(tmp_path / "a.txt", traj)
    write_tum(tmp_path / "b.txt", traj)
    write_tum(tmp_path / "c.tum", traj)
    (tmp_path / "d.txt").write_text("1 2 3\n")
    assert detect_format(tmp_path / "a.txt") == "csv"
    assert detect_format(tmp_path / "b.txt") == "tum"
    assert detect_format(tmp_path / "c.tum") == "tum"
    np.testing.assert_array_equal(read_trajectory(tmp_path / "a.txt").xy, read_trajectory(tmp_path / "b.txt").xy)
    with pytest.raises(ValueError, match=r"d.txt: cannot tell the trajectory format"):
        read_trajectory(tmp_path / "d.txt")
    with pytest.raises(ValueError, match="unknown trajectory format 'kitti'"):
        read_trajectory(tmp_path / "a.txt", fmt="kitti")
    with pytest.raises(ValueError, match=r"expected 8 fields"):  # a CSV forced through the TUM reader
        read_trajectory(tmp_path / "a.txt", fmt="tum")


# ---------------------------------------------------------------------------------------- interpolation


def test_interpolate_linear_xy_and_shortest_arc_theta_across_pi():
    gt = _traj([10.0, 12.0, 14.0], [E0, E0 + 2.0, E0 + 2.0], [N0, N0, N0 - 4.0],
               [math.pi - 0.1, -math.pi + 0.1, -math.pi + 0.3], z=[100.0, 102.0, 110.0])
    out = interpolate(gt, np.array([10.5, 11.0, 11.5, 13.0]))
    np.testing.assert_allclose(out.xy - [E0, N0], [[0.5, 0.0], [1.0, 0.0], [1.5, 0.0], [2.0, -2.0]], atol=1e-9)
    # From π - 0.1 to -π + 0.1 the short way passes through ±π, not through 0.
    expected = wrap_angle(np.array([math.pi - 0.05, math.pi, math.pi + 0.05, -math.pi + 0.2]))
    np.testing.assert_allclose(wrap_angle(out.theta - expected), 0.0, atol=1e-12)
    assert np.all(np.abs(out.theta[:3]) > math.pi - 0.11)  # never near 0 on the wrapping segment
    np.testing.assert_allclose(out.extras["z"], [100.5, 101.0, 101.5, 106.0], atol=1e-12)


def test_interpolate_returns_knots_exactly_including_the_last():
    gt = _random_walk(np.random.default_rng(4), 50)
    out = interpolate(gt, gt.t_s)
    np.testing.assert_array_equal(out.xy, gt.xy)
    np.testing.assert_array_equal(out.theta, gt.theta)
    np.testing.assert_array_equal(out.extras["ess"], gt.extras["ess"])


def test_interpolate_reproduces_constant_velocity_motion():
    rng = np.random.default_rng(5)
    t = np.sort(rng.uniform(0.0, 100.0, 40))
    v = np.array([1.5, -0.75])
    gt = Trajectory(t, np.array([E0, N0]) + t[:, None] * v, wrap_angle(0.3 * t))
    query = np.sort(rng.uniform(t[0], t[-1], 200))
    out = interpolate(gt, query)
    np.testing.assert_allclose(out.xy - [E0, N0], query[:, None] * v, atol=1e-8)
    # 0.3 rad/s over gaps < π/0.3 s: the shortest arc is the true rotation.
    assert np.diff(t).max() * 0.3 < math.pi
    np.testing.assert_allclose(wrap_angle(out.theta - 0.3 * query), 0.0, atol=1e-9)


def test_interpolate_outside_span_raises():
    gt = _traj([0.0, 1.0], [E0, E0], [N0, N0], [0.0, 0.0])
    with pytest.raises(ValueError, match=r"t = 1.5 s, outside the trajectory's span \[0.0, 1.0\] s"):
        interpolate(gt, np.array([0.5, 1.5]))


# ---------------------------------------------------------------------------------------- association


def test_associate_drops_outside_span_and_inside_long_gaps():
    # Ground truth at 1 Hz with one 5 s hole between t = 3 and t = 8.
    t_gt = np.array([0.0, 1.0, 2.0, 3.0, 8.0, 9.0, 10.0])
    gt = _traj(t_gt, E0 + t_gt, np.full(7, N0), np.zeros(7))
    t_est = np.array([-0.5, 0.0, 0.5, 2.9, 3.0, 4.0, 7.5, 8.0, 8.25, 10.0, 10.5])
    est = _traj(t_est, E0 + t_est + 1.0, np.full(11, N0), np.zeros(11))
    pairs = associate(est, gt, max_dt_s=1.5)
    assert pairs.n_outside == 2  # -0.5 and 10.5
    assert pairs.n_in_gaps == 2  # 4.0 and 7.5; 3.0 and 8.0 sit on ground-truth stamps
    assert pairs.n_dropped == 4
    np.testing.assert_array_equal(pairs.est_indices, [1, 2, 3, 4, 7, 8, 9])
    np.testing.assert_array_equal(pairs.est.t_s, [0.0, 0.5, 2.9, 3.0, 8.0, 8.25, 10.0])
    np.testing.assert_array_equal(pairs.gt.t_s, pairs.est.t_s)
    np.testing.assert_allclose(pairs.gt.xy[:, 0] - E0, pairs.est.t_s, atol=1e-9)
    # With a limit above the hole everything inside the span is kept.
    wide = associate(est, gt, max_dt_s=5.0)
    assert (wide.n_outside, wide.n_in_gaps, len(wide.est)) == (2, 0, 9)
    unlimited = associate(est, gt, max_dt_s=math.inf)
    assert len(unlimited.est) == 9


def test_associate_rejects_non_positive_max_dt():
    gt = _traj([0.0, 1.0], [E0, E0], [N0, N0], [0.0, 0.0])
    with pytest.raises(ValueError, match="max_dt_s must be > 0"):
        associate(gt, gt, max_dt_s=0.0)


def test_empty_trajectory_is_valid_and_associates_nothing():
    empty = Trajectory(np.zeros(0), np.zeros((0, 2)), np.zeros(0))
    gt = _traj([0.0, 1.0], [E0, E0], [N0, N0], [0.0, 0.0])
    assert len(empty) == 0 and empty.path_length_m() == 0.0
    assert len(interpolate(gt, np.zeros(0))) == 0
    pairs = associate(gt, empty)
    assert (len(pairs.est), pairs.n_outside) == (0, 2)

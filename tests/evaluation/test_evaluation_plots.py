"""PNG figures (bevpf_core.evaluation.plots)."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from bevpf_core.evaluation.metrics import ate
from bevpf_core.evaluation.plots import plot_error_cdf, plot_trajectories_xy
from bevpf_core.evaluation.trajectory import Trajectory, read_tum

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _read_png(path):
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    return imread(path)  # (H, W, 4) float in [0, 1]


def _drawn_fraction(rgba: np.ndarray) -> float:
    """Fraction of pixels that are not (near) white."""
    return float(np.mean(rgba[..., :3].min(axis=-1) < 0.9))


@pytest.fixture(scope="module")
def real_pair(real_data_dir):
    gt = read_tum(real_data_dir / "evo" / "georeferenced.tum")
    rng = np.random.default_rng(11)
    est = Trajectory(gt.t_s, gt.xy + rng.normal(0.0, 1.5, gt.xy.shape), gt.theta)
    return gt, est


def test_plot_error_cdf_writes_a_png_of_the_requested_size(tmp_path, real_pair):
    gt, est = real_pair
    result = ate(est, gt)
    path = plot_error_cdf({"noisy": result.position_errors_m, "half": 0.5 * result.position_errors_m},
                          tmp_path / "cdf.png", title="ATE CDF", size_in=(5.0, 4.0), dpi=100)
    assert path == tmp_path / "cdf.png"
    image = _read_png(path)
    assert image.shape[:2] == (400, 500)
    assert 0.01 < _drawn_fraction(image) < 0.5  # axes, two curves, legend: not blank, not filled


def test_plot_trajectories_xy_writes_a_png(tmp_path, real_pair):
    gt, est = real_pair
    path = plot_trajectories_xy({"ground truth": gt, "estimate": est}, tmp_path / "xy.png", dpi=80)
    image = _read_png(path)
    assert image.shape[:2] == (480, 480)
    assert 0.01 < _drawn_fraction(image) < 0.5


def _pixels_near(rgba: np.ndarray, hex_colour: str) -> int:
    rgb = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)]) / 255.0
    return int(np.sum(np.abs(rgba[..., :3] - rgb).max(axis=-1) < 0.05))


def test_each_trajectory_gets_its_own_line(tmp_path, real_pair):
    # matplotlib's default cycle draws the first line in C0 (#1f77b4), the second in C1 (#ff7f0e).
    gt, est = real_pair
    one = _read_png(plot_trajectories_xy({"gt": gt}, tmp_path / "one.png", dpi=80))
    shifted = Trajectory(gt.t_s, gt.xy + [300.0, 0.0], gt.theta)
    two = _read_png(plot_trajectories_xy({"gt": gt, "shifted": shifted}, tmp_path / "two.png", dpi=80))
    assert _pixels_near(one, "#1f77b4") > 100 and _pixels_near(one, "#ff7f0e") == 0
    assert _pixels_near(two, "#1f77b4") > 100 and _pixels_near(two, "#ff7f0e") > 100


def test_plots_reject_empty_input(tmp_path):
    with pytest.raises(ValueError, match="at least one error set"):
        plot_error_cdf({}, tmp_path / "a.png")
    with pytest.raises(ValueError, match="'run' are empty"):
        plot_error_cdf({"run": np.zeros(0)}, tmp_path / "a.png")
    with pytest.raises(ValueError, match="at least one trajectory"):
        plot_trajectories_xy({}, tmp_path / "b.png")
    assert not (tmp_path / "a.png").exists() and not (tmp_path / "b.png").exists()

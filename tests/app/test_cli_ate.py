"""`bevpf ate` against evo's APE on real data, plus its help, text output and error handling."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from bevpf_core.evaluation.trajectory import Trajectory, interpolate, read_tum, write_csv, write_tum

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo.core import sync  # noqa: E402
from evo.core.sync_method import SyncMethod  # noqa: E402
from evo.tools import file_interface  # noqa: E402

STATS = ("rmse", "mean", "median", "max", "std")


def _gt_path(real_data_dir: Path) -> Path:
    # evo's example data (MichaelGrupp/evo, test/data/georeferenced.tum, GPL-3.0): 1000 real poses in UTM 32N.
    return real_data_dir / "evo" / "georeferenced.tum"


def _perturbed(gt: Trajectory, t_s: np.ndarray, seed: int) -> Trajectory:
    """Ground truth at `t_s` plus seeded noise (0.4 m, 1°) and a drift growing to ~5.5 m at the end."""
    rng = np.random.default_rng(seed)
    base = interpolate(gt, t_s)
    elapsed = t_s - t_s[0]
    drift = np.stack([0.004 * elapsed, -0.003 * elapsed + 1.5e-6 * elapsed**2], axis=1)
    xy = base.xy + rng.normal(0.0, 0.4, base.xy.shape) + drift
    theta = base.theta + rng.normal(0.0, np.radians(1.0), len(base))
    return Trajectory(t_s, xy, theta, {"z": base.extras["z"]})  # same z: evo's 3-D error is then our 2-D one


def _evo_ape(est_path: Path, gt_path: Path, **association) -> dict[str, float]:
    ref = file_interface.read_tum_trajectory_file(str(gt_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est, **association)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    stats = {name: ape.get_statistic(getattr(evo_metrics.StatisticsType, name)) for name in STATS}
    return {**stats, "n": len(ape.error)}


def _run_json(capsys, *argv: str) -> dict:
    assert main(["ate", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_ate_equals_evo_ape_on_real_trajectory_same_stamps(real_data_dir, tmp_path, capsys):
    gt_path = _gt_path(real_data_dir)
    gt = read_tum(gt_path)
    est_path = tmp_path / "est.tum"
    write_tum(est_path, _perturbed(gt, gt.t_s, seed=0))

    ours = _run_json(capsys, str(est_path), str(gt_path))
    evo = _evo_ape(est_path, gt_path)
    assert ours["n"] == evo["n"] == 1000
    assert ours["n_dropped_outside"] == ours["n_dropped_gap"] == 0
    for name in STATS:
        assert ours["position_m"][name] == pytest.approx(evo[name], abs=1e-6), name
    assert 3.0 < ours["position_m"]["rmse"] < 10.0  # the drift dominates the 0.4 m noise
    assert ours["heading_deg"]["rmse"] == pytest.approx(1.0, rel=0.1)  # the injected 1° noise


def test_ate_equals_evo_ape_with_interpolated_ground_truth(real_data_dir, tmp_path, capsys):
    # Estimate stamps fall between the ground truth's (spaced 1.3-1.4 s): evo's interpolating
    # association and ours must give the same errors. The first 20 ground-truth poses have no
    # estimate, so the estimate is the shorter trajectory and evo interpolates the ground truth.
    gt_path = _gt_path(real_data_dir)
    gt = read_tum(gt_path)
    offsets = np.random.default_rng(1).uniform(0.05, 0.6, len(gt) - 21)
    t_est = gt.t_s[20:-1] + offsets
    est_path = tmp_path / "est.tum"
    write_tum(est_path, _perturbed(gt, t_est, seed=2))

    ours = _run_json(capsys, str(est_path), str(gt_path), "--max-dt", "1.5")
    evo = _evo_ape(est_path, gt_path, sync_method=SyncMethod.interpolation, max_diff=0.7)
    assert ours["n"] == evo["n"] == len(t_est)
    for name in STATS:
        assert ours["position_m"][name] == pytest.approx(evo[name], abs=1e-6), name
    # With the default limit (1 s) every estimate stamp sits in a longer ground-truth interval.
    assert main(["ate", str(est_path), str(gt_path)]) == 2
    assert f"{len(t_est)} in ground-truth gaps longer than max_dt_s = 1.0 s" in capsys.readouterr().err


def test_console_script_entry_point(real_data_dir, tmp_path, capsys):
    script = Path(sys.executable).with_name("bevpf")
    assert script.is_file(), f"console script not installed next to {sys.executable}"
    gt_path = _gt_path(real_data_dir)
    gt = read_tum(gt_path)
    est_path = tmp_path / "est.csv"  # our CSV against TUM ground truth
    write_csv(est_path, _perturbed(gt, gt.t_s, seed=3))
    proc = subprocess.run([str(script), "ate", str(est_path), str(gt_path), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == _run_json(capsys, str(est_path), str(gt_path))


def test_text_table(real_data_dir, tmp_path, capsys):
    gt_path = _gt_path(real_data_dir)
    gt = read_tum(gt_path)
    est = Trajectory(gt.t_s, gt.xy + [3.0, 4.0], gt.theta, {"z": gt.extras["z"]})
    est_path = tmp_path / "est.tum"
    write_tum(est_path, est)
    assert main(["ate", str(est_path), str(gt_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "1000 associated, 0 dropped" in out[2]
    header = next(line for line in out if "position [m]" in line)
    assert "heading [deg]" in header
    rows = {line.split()[0]: line.split()[1:] for line in out[out.index(header) + 1:]}
    assert list(rows) == list(STATS)
    assert rows["rmse"][0] == "5.000" and rows["std"][0] == "0.000"
    assert float(rows["max"][1]) < 1e-6  # heading written as a yaw quaternion reads back unchanged
    column = header.index("position [m]") + len("position [m]")
    assert all(line[column - 1] != " " for line in out[out.index(header) + 1:])  # right-aligned


def test_help_reads_well(capsys):
    with pytest.raises(SystemExit) as info:
        main(["ate", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for expected in ("usage: bevpf ate", "EST", "GT", "--est-format {auto,csv,tum}", "--max-dt S",
                     "--json", "Formats:", "no alignment"):
        assert expected in text


def test_missing_file_is_a_one_line_error(tmp_path, capsys):
    missing = tmp_path / "missing.tum"
    assert main(["ate", str(missing), str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"bevpf ate: error: {missing}: no such trajectory file"


def test_bad_file_is_a_one_line_error_naming_line_and_field(real_data_dir, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,theta\n1706282470.1,458074.6,5429380.2,0.0\n1706282471.4,458074.6,north,0.0\n")
    assert main(["ate", str(bad), str(_gt_path(real_data_dir))]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    assert err == f"bevpf ate: error: {bad}:3: field 'y' is not a number: 'north'"


def test_forced_wrong_format_and_bad_options(real_data_dir, capsys):
    gt_path = str(_gt_path(real_data_dir))
    assert main(["ate", gt_path, gt_path, "--est-format", "csv"]) == 2
    assert "missing required column(s) t, x, y, theta" in capsys.readouterr().err
    for argv in (["--max-dt", "0"], ["--max-dt", "soon"], ["--gt-format", "kitti"]):
        with pytest.raises(SystemExit) as info:
            main(["ate", gt_path, gt_path, *argv])
        assert info.value.code == 2
    capsys.readouterr()

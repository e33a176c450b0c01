"""The runner: one loop over a log, the incremental trajectory CSV, init handling, the bevpf method end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import yaml

from bevpf_core.config.schema import BevpfConfig, FilterConfig
from bevpf_core.evaluation.trajectory import read_csv
from bevpf_core.filter import ParticleFilter
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.baselines import DeadReckoningLocalizer
from bevpf_core.localization.localizer import ParticleFilterLocalizer
from bevpf_core.localization.observation import LearnedObservationModel
from bevpf_core.localization.runner import (
    CSV_COLUMNS,
    RunSpec,
    localize,
    parse_init,
    resolve_init_pose,
    run_localization,
)


def _bevpf_localizer(net, geomap, n=48, seed=0):
    model = LearnedObservationModel(net, geomap)
    pf = ParticleFilter(FilterConfig(num_particles=n), observation_model=model)
    return ParticleFilterLocalizer(pf, model, torch.Generator().manual_seed(seed)), model


def test_bevpf_run_yields_results_and_writes_the_csv_incrementally(tiny_net, world_map, world_log, tmp_path):
    localizer, model = _bevpf_localizer(tiny_net, world_map)
    csv_path = tmp_path / "traj.csv"
    gt0 = world_log[0].gt_pose_utm
    results = run_localization(world_log, world_map, localizer, gt0, csv_path=csv_path, stop=8)
    first, second = next(results), next(results)
    lines = csv_path.read_text().splitlines()
    assert lines[0] == ",".join(CSV_COLUMNS) and len(lines) == 3  # header + the two rows yielded so far
    rest = list(results)
    assert [r.index for r in (first, second, *rest)] == list(range(8))

    traj = read_csv(csv_path)
    stamps = world_log.timestamps_s[:8]
    np.testing.assert_array_equal(traj.t_s, stamps)
    assert tuple(traj.extras) == CSV_COLUMNS[4:]
    for r in (first, second, *rest):
        assert np.isfinite(r.pose_utm).all() and np.isfinite(r.covariance).all()
        assert np.all(np.linalg.eigvalsh(r.covariance) >= -1e-9)
        assert 1.0 <= r.ess <= 48.0 + 1e-6
        assert r.alpha is not None and 0.0 < r.alpha <= 1.0 and r.sigma2 > 0
        assert np.linalg.norm(r.crop_center_utm - r.pose_utm[:2]) < 30.0
        assert r.particles.num_particles == 48 and r.step_info.step == r.index + 1
        assert r.timings_s["total"] >= r.timings_s["ground"] > 0
    # Absolute UTM in the file, close to the ground truth (the filter starts on it).
    assert np.all(traj.xy > 1e5)
    gt = np.stack([world_log[i].gt_pose_utm for i in range(8)])
    assert np.max(np.linalg.norm(traj.xy - gt[:, :2], axis=1)) < 5.0
    for name in ("ess", "alpha", "sigma2", "crop_x", "crop_y", "cov_xx", "cov_thetatheta"):
        assert np.isfinite(traj.extras[name]).all()
    assert model.cache.stats.requests == 8 and model.cache.stats.computed < 8


def test_the_first_frame_is_updated_without_prediction(tiny_net, world_map, world_log):
    localizer, _ = _bevpf_localizer(tiny_net, world_map)
    result = next(run_localization(world_log, world_map, localizer, world_log[0].gt_pose_utm))
    assert not result.step_info.predicted and result.step_info.updated


def test_init_parsing_and_resolution(world_log):
    assert parse_init("gt") == "gt" and parse_init(" global ") == "global"
    assert parse_init("603061.5,4478917.25,-2.5") == (603061.5, 4478917.25, -2.5)
    for bad in ("603061.5,4478917.25", "a,b,c", "1,2,nan", ""):
        with pytest.raises(ValueError, match="--init"):
            parse_init(bad)
    frame = world_log[0]
    np.testing.assert_array_equal(resolve_init_pose("gt", frame), frame.gt_pose_utm)
    np.testing.assert_array_equal(resolve_init_pose((1.0, 2.0, 0.5), frame), [1.0, 2.0, 0.5])
    with pytest.raises(ValueError, match="no initial pose"):
        resolve_init_pose("global", frame)


def test_bad_ranges_and_poses_outside_the_map_are_errors(world_map, world_log):
    with pytest.raises(ValueError, match="is empty"):
        next(run_localization(world_log, world_map, DeadReckoningLocalizer(), world_log[0].gt_pose_utm, start=500))
    west, south, _, _ = world_map.bounds_utm
    with pytest.raises(ValueError, match="initial pose .* outside the map"):
        next(run_localization(world_log, world_map, DeadReckoningLocalizer(), np.array([west - 10, south, 0.0])))


def test_localize_writes_the_run_folder(world, world_log, tmp_path):
    config = BevpfConfig()
    config = config.model_copy(update={"map": config.map.model_copy(update={"path": world / "aerial.tif"})})
    spec = RunSpec(log_path=world / "bags" / "route_00", method="dead_reckoning")
    summary = localize(spec, config, tmp_path / "run", progress=False)
    for name in ("trajectory.csv", "config.yaml", "run.yaml", "trajectory.png", "summary.json"):
        assert (tmp_path / "run" / name).is_file(), name
    assert summary.rows == summary.frames == len(world_log)
    assert summary.ate is not None and summary.ate.n == len(world_log)
    # Dead reckoning is its own reference: the two ATEs agree.
    assert summary.ate.rmse_m == pytest.approx(summary.ate_dead_reckoning.rmse_m, abs=1e-6)
    assert math.isfinite(summary.timings_median_ms["total"])


def test_localize_refuses_global_init_without_bevpf_and_a_missing_model(world, tmp_path):
    config = BevpfConfig()
    with pytest.raises(ValueError, match="--init global needs --method bevpf"):
        localize(RunSpec(log_path=world / "bags" / "route_00", method="dead_reckoning", init="global"), config, tmp_path)
    with pytest.raises(ValueError, match="--model"):
        localize(RunSpec(log_path=world / "bags" / "route_00", method="bevpf"), config, tmp_path)
    with pytest.raises(FileNotFoundError, match="--log"):
        localize(RunSpec(log_path=tmp_path / "nope", method="dead_reckoning"), config, tmp_path)


def test_localize_with_global_init_and_recovery_starts_from_the_search(world, tiny_net, tmp_path):
    """`--init global`: no pose given; the filter starts at frame frames−1 from the search's modes, scoring
    on the whole map's features; recovery monitors every frame. (A random tiny network: the plumbing, not
    the accuracy — `bevpf robustness` measures that with the trained one.)"""
    from tests.worlds import save_weights_checkpoint

    checkpoint = save_weights_checkpoint(tiny_net, tmp_path / "tiny.pt")
    config = BevpfConfig()
    config = config.model_copy(update={
        "map": config.map.model_copy(update={"path": world / "aerial.tif"}),
        "filter": config.filter.model_copy(update={"num_particles": 64}),
        "global_init": config.global_init.model_copy(update={"frames": 2, "yaw_bins": 8, "top_k": 3}),
    })
    spec = RunSpec(log_path=world / "bags" / "route_00", model_path=checkpoint, init="global", recovery=True, stop=6)
    summary = localize(spec, config, tmp_path / "run", progress=False, plot=False)
    data = json.loads(summary.summary_path.read_text())
    assert data["init_pose_utm"] is None
    assert data["global_init"]["start_frame"] == 1 and 1 <= len(data["global_init"]["modes"]) <= 3
    west, south, east, north = GeoMap.open(world / "aerial.tif").bounds_utm
    for mode in data["global_init"]["modes"]:
        assert west <= mode["pose_utm"][0] <= east and south <= mode["pose_utm"][1] <= north
    assert summary.rows == 5  # frames 1..5: the search used frames 0 and 1
    assert summary.ate is not None and summary.ate_dead_reckoning is not None  # DR from the ground truth
    assert isinstance(data["recovery_events"], list)
    assert yaml.safe_load((tmp_path / "run" / "run.yaml").read_text())["recovery"] is True

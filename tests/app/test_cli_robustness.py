"""`bevpf robustness`: both experiments end to end on a generated world with a tiny random network, and
one-line argument errors."""

from __future__ import annotations

import json

import pytest
import torch
import yaml

from app import cli
from bevpf_core.config import BevpfConfig
from bevpf_core.data.dataset import DatasetError, load_dataset
from bevpf_core.localization.evaluate import select_routes
from bevpf_core.localization.robustness import RobustnessWorld
from bevpf_core.localization.runner import load_network
from bevpf_core.training.checkpoint import load_checkpoint
from tests.worlds import save_weights_checkpoint, small_world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A 200 m world with one 45 m route (34 frames with ground truth), split 'train'."""
    return small_world(tmp_path_factory.mktemp("cli_robustness") / "world", "cli_robustness_test")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_model_config):
    """The tiny network with seeded random weights, as a weights export of the training checkpoint format."""
    from bevpf_core.networks.model import seeded_model

    return save_weights_checkpoint(seeded_model(tiny_model_config()), tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture(autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def base_args(world, checkpoint, out) -> list[str]:
    return ["--manifest", str(world / "dataset.yaml"), "--model", str(checkpoint), "--out", str(out),
            "--splits", "train", "--routes", "route_00", "--set", "filter.num_particles=32", "--set", "global_init.yaw_bins=12",
            "--threads", "1", "--quiet"]


@pytest.mark.slow
def test_global_init_end_to_end(world, checkpoint, tmp_path, capsys):
    out = tmp_path / "gi"
    rc = cli.main(["robustness", "global-init", *base_args(world, checkpoint, out),
                   "--starts", "2", "--frames", "1,2", "--horizon", "4"])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "| split | K frames |" in stdout and "| train | 2 | 2 |" in stdout
    data = json.loads((out / "global_init.json").read_text())
    assert data["search"]["yaw_bins"] == 12 and data["spec"]["frame_counts"] == [1, 2]
    trials = data["trials"]
    assert [(t["start"], t["frames"]) for t in trials] == [(0, 1), (0, 2), (30, 1), (30, 2)]  # 34 frames − 4
    for t in trials:
        assert t["ref_frame"] == t["start"] + t["frames"] - 1
        assert len(t["errors_m"]) == 4 - t["frames"] + 1  # from the reference frame to the horizon
        assert t["error_after_k_m"] == t["errors_m"][0] and t["error_horizon_m"] == t["errors_m"][-1]
        assert t["num_modes"] >= 1 and t["search_s"] > 0
    assert "robustness global-init" in data["command"]
    assert (out / "global_init.png").stat().st_size > 0


@pytest.mark.slow
def test_kidnap_end_to_end(world, checkpoint, tmp_path, capsys):
    out = tmp_path / "kidnap"
    rc = cli.main(["robustness", "kidnap", *base_args(world, checkpoint, out), "--kidnaps", "1", "--within", "4",
                   "--jump-m", "30", "--frames", "2", "--set", "recovery.max_spread_m=0.000001",
                   "--set", "recovery.warmup_frames=2", "--no-plot"])
    assert rc == 0
    assert "| train | on | 1 |" in capsys.readouterr().out
    data = json.loads((out / "kidnap.json").read_text())
    assert data["recovery"]["search_frames"] == 2 and data["recovery"]["max_spread_m"] == 1e-6
    on, off = data["trials"]
    assert (on["recovery"], off["recovery"]) == (True, False)
    assert on["kidnap_frame"] == off["kidnap_frame"] and on["jump_xy_m"] == off["jump_xy_m"]
    assert abs(sum(v * v for v in on["jump_xy_m"]) ** 0.5 - 30.0) < 1e-9
    assert len(on["errors_m"]) == 20 + 4 + 5 and on["first_frame"] == on["kidnap_frame"] - 20
    # A 1 µm spread limit makes every frame suspicious: "lost" after the warm-up, before the kidnap too.
    assert on["false_alarms"] >= 1 and {e["action"] for e in on["events"]} == {"global"}
    assert {e["action"] for e in off["events"]} == {"none"}
    assert not (out / "kidnap.png").exists()


@pytest.mark.slow
def test_health_end_to_end(world, checkpoint, tmp_path, capsys):
    out = tmp_path / "health"
    rc = cli.main(["robustness", "health", *base_args(world, checkpoint, out), "--kidnaps", "1", "--within", "4",
                   "--jump-m", "30", "--starts", "1", "--horizon", "4", "--set", "recovery.warmup_frames=2"])
    assert rc == 0
    assert "kidnaps with *lost* shown within 5 frames" in capsys.readouterr().out
    data = json.loads((out / "health.json").read_text())
    (run,) = data["tracking"]
    assert len(run["health"]) == len(run["errors_m"]) == len(run["times_s"]) == 34  # the whole route
    assert set(run["health"]) <= {"tracking", "uncertain", "lost"}
    (kidnap,) = data["kidnap"]
    assert kidnap["recovery"] is False and len(kidnap["health"]) == len(kidnap["errors_m"])
    summary = data["summary"]
    assert summary["kidnaps"] == 1 and summary["tracking_routes"] == 1 and summary["tracked_hours"] >= 0


def test_health_figures_count_entries_into_lost_at_tracked_frames():
    from bevpf_core.localization.health_eval import HealthEvalReport, TrackingRun, summarize_health

    times = [0.1 * i for i in range(10)]
    tracking = TrackingRun("r", "train", [1.0] * 10, ["tracking", "lost", "lost", "tracking"] + ["tracking"] * 6, times)
    kidnap = {"kidnap_frame": 5, "first_frame": 0, "errors_m": [1.0] * 6 + [40.0] * 4,
              "health": ["tracking"] * 6 + ["uncertain", "uncertain", "lost", "lost"], "times_s": times}
    report = HealthEvalReport(spec={"lost_m": 5.0, "detect_within": 5}, tracking=[tracking], kidnap=[kidnap],
                              global_init=[])
    summary = summarize_health(report)
    assert summary["false_alarms"] == 1  # one entry into "lost" (two frames) while within 5 m
    assert summary["kidnaps_lost_within"] == 1 and summary["detection_delay_frames_max"] == 3
    assert summary["shown_while_beyond_lost_m"]["lost"] == 0.5 and summary["frames_beyond_lost_m"] == 4
    assert abs(summary["tracked_hours"] * 3600 - (0.9 + 0.5)) < 1e-9


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--set", "recovery.nope=1"], "unknown key 'recovery.nope'"),
        (["--set", "recovery.reinject_frac=2"], "reinject_frac"),
        (["--set", "global_init.yaw_bins=two"], "yaw_bins"),
        (["--set", "recovery=1"], "key 'recovery'"),
        (["--frames", "1,3"], "one value"),
        (["--threads", "0"], "--threads must be ≥ 1"),
        (["--within", "0"], "--within must be ≥ 1"),
        (["--set", "filter.nope=1"], "unknown key 'filter.nope'"),
    ],
)
def test_kidnap_argument_errors_are_one_line(world, checkpoint, tmp_path, capsys, extra, message):
    args = ["robustness", "kidnap", "--manifest", str(world / "dataset.yaml"), "--model", str(checkpoint),
            "--out", str(tmp_path / "x"), *extra]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("bevpf robustness: error:") and message in err


def test_missing_inputs_and_unknown_routes(world, checkpoint, tmp_path, capsys):
    manifest = str(world / "dataset.yaml")
    assert cli.main(["robustness", "global-init", "--manifest", str(tmp_path / "none.yaml"), "--model",
                     str(checkpoint), "--out", str(tmp_path / "x")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["robustness", "global-init", "--manifest", manifest, "--model", str(tmp_path / "none.pt"),
                     "--out", str(tmp_path / "x")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert cli.main(["robustness", "global-init", "--manifest", manifest, "--model", str(checkpoint),
                     "--out", str(tmp_path / "x"), "--splits", "train", "--routes", "route_99"]) == 2
    assert "unknown recording(s) 'route_99'" in capsys.readouterr().err
    assert cli.main(["robustness", "kidnap", "--manifest", manifest, "--model", str(checkpoint),
                     "--splits", "seen_test,unseen_test", "--out", str(tmp_path / "x")]) == 2  # only a train route
    assert "split(s) 'seen_test', 'unseen_test' have no recordings (its splits: train)" in capsys.readouterr().err
    assert cli.main(["robustness", "kidnap", "--manifest", manifest, "--model", str(checkpoint),
                     "--set", "source.max_depth_m=20", "--out", str(tmp_path / "x")]) == 2
    assert "each recording is read with its own source config" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["robustness", "teleport", "--manifest", manifest, "--model", str(checkpoint), "--out", "x"])


def test_routes_lie_in_the_splits_as_in_bevpf_eval(world, checkpoint, tmp_path, capsys):
    """--routes narrows --splits and must lie in them: `evaluate.select_routes`, the selection of `bevpf eval`."""
    manifest = world / "two_splits.yaml"
    manifest.write_text(yaml.safe_dump({
        "format_version": 1, "name": "two_splits", "maps": {"aerial": {"path": "aerial.tif"}},
        "recordings": [{"name": name, "path": "bags/route_00", "map": "aerial", "split": split}
                       for name, split in (("route_00", "train"), ("again", "seen_test"))],
    }))
    dataset = load_dataset(manifest)
    with pytest.raises(DatasetError, match="not in the selected splits") as refused:
        select_routes(dataset, ["seen_test"], ["route_00"])
    args = ["robustness", "kidnap", "--manifest", str(manifest), "--model", str(checkpoint), "--out", str(tmp_path)]
    assert cli.main([*args, "--splits", "seen_test", "--routes", "route_00"]) == 2
    assert str(refused.value) in capsys.readouterr().err
    # Without --splits: the test splits the dataset has (seen_test here), and a train route lies outside them.
    assert cli.main([*args, "--routes", "route_00"]) == 2
    assert str(refused.value) in capsys.readouterr().err
    net, _ = load_network(checkpoint, BevpfConfig())
    both = ["train", "seen_test"]
    for splits, routes, names in ((both, ["again"], ["again"]), (both, None, ["route_00", "again"]), (None, None, ["again"])):
        expected = select_routes(dataset, ["seen_test"] if splits is None else splits, routes)
        opened = RobustnessWorld.open(manifest, net, splits=splits, routes=routes, whole_maps=False)
        assert [r.name for r in opened.routes] == [r.name for r in expected] == names


def test_the_network_runs_with_the_configs_inference_settings(checkpoint):
    """`runner.load_network` (`bevpf run`, `bevpf robustness`): the architecture is the checkpoint's, the
    config's inference-only model settings apply."""
    stored = load_checkpoint(checkpoint)[0].config
    other = "grid_cells" if stored.score_normalization == "valid_cells" else "valid_cells"
    config = BevpfConfig.model_validate({"model": {"score_normalization": other, "score_memory_budget_mib": 64.0,
                                                   "bev_cells": 2 * stored.bev_cells}})
    net, resolved = load_network(checkpoint, config)
    assert net.config.score_normalization == other and net.config.score_memory_budget_mib == 64.0
    assert net.config.bev_cells == stored.bev_cells and resolved.model == net.config and not net.training
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        load_network(checkpoint.with_name("none.pt"), config)


class _Stop(ValueError):
    """Raised in place of loading the network: the config the experiments would run with is known."""


def test_the_experiments_run_with_bevpfs_own_settings(world, checkpoint, tmp_path, capsys, monkeypatch):
    """`--method-config` (configs/methods/default.yaml unless given): the bevpf method's own settings go
    over the config, as `bevpf eval` gives them to its bevpf runs, and under this command's --set."""
    from bevpf_core.localization import runner

    configs = []

    def stop(model_path, config, device="cpu"):
        configs.append(config)
        raise _Stop("stopped before the network")

    monkeypatch.setattr(runner, "load_network", stop)
    own = tmp_path / "own.yaml"
    own.write_text("bevpf: {filter.tau_s: 0.7, global_init.yaw_bins: 8}\nretrieval: {filter.tau_s: 9.0}\n")
    args = ["robustness", "kidnap", "--manifest", str(world / "dataset.yaml"), "--model", str(checkpoint),
            "--splits", "train", "--set", "filter.num_particles=32", "--out", str(tmp_path / "x")]
    assert cli.main(args) == 2
    captured = capsys.readouterr()
    assert "stopped before the network" in captured.err and "own settings" not in captured.out  # none for bevpf
    assert cli.main([*args, "--method-config", str(own)]) == 2
    assert f"bevpf's own settings ({own}): filter.tau_s=0.7, global_init.yaw_bins=8" in capsys.readouterr().out
    shipped, custom = configs
    assert (custom.filter.tau_s, custom.global_init.yaw_bins, custom.filter.num_particles) == (0.7, 8, 32)
    assert custom.filter.tau_s != shipped.filter.tau_s and shipped.global_init.yaw_bins != 8
    # A --set of the same key is what the operator asked of this run, and wins.
    assert cli.main([*args, "--method-config", str(own), "--set", "filter.tau_s=0.3"]) == 2
    assert f"bevpf's own settings ({own}): global_init.yaw_bins=8" in capsys.readouterr().out
    assert (configs[-1].filter.tau_s, configs[-1].global_init.yaw_bins) == (0.3, 8)


def test_a_bad_method_config_is_named(world, checkpoint, tmp_path, capsys):
    args = ["robustness", "kidnap", "--manifest", str(world / "dataset.yaml"), "--model", str(checkpoint),
            "--out", str(tmp_path / "x")]
    bad = tmp_path / "bad.yaml"
    bad.write_text("bevpf: {map.path: other.tif}\n")
    assert cli.main([*args, "--method-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"bevpf robustness: error: --method-config {bad}: ") and "a method's own setting" in err

"""`bevpf run`: end to end on a generated world with a random-weight lite model; one-line argument errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from app import cli
from app.commands import run as run_command
from bevpf_core.config.schema import BevpfConfig
from bevpf_core.data.rosbag_reader import BagLog
from bevpf_core.evaluation.trajectory import Trajectory, read_csv, write_csv
from bevpf_core.localization.feature_cache import CACHE_POLICIES
from bevpf_core.localization.runner import CSV_COLUMNS, METHODS
from tests.worlds import small_world

FRAMES = 6


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A 200 m world with one 45 m route (34 frames with ground truth and GPS)."""
    return small_world(tmp_path_factory.mktemp("cli_run") / "world", "cli_run_test")


@pytest.fixture(scope="module")
def lite_checkpoint(tmp_path_factory):
    """A `lite` network with seeded random weights, saved as a weights export of the training checkpoint format."""
    from bevpf_core.networks.model import build_model
    from bevpf_core.training.checkpoint import CHECKPOINT_FORMAT

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = build_model("lite")
    path = tmp_path_factory.mktemp("ckpt") / "lite_random.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "kind": "weights", "model_config": net.config.model_dump(mode="json"),
                "model": net.state_dict()}, path)
    return path


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread (restored after): two OpenMP threads crawl when other work holds a core."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_run_lite_end_to_end_writes_a_csv_that_bevpf_ate_reads(world, lite_checkpoint, tmp_path, capsys):
    bag = world / "bags" / "route_00"
    out = tmp_path / "run"
    rc = cli.main(["run", "--log", str(bag), "--model", str(lite_checkpoint), "--frames", f"0:{FRAMES}",
                   "--set", "filter.num_particles=64", "--seed", "3", "--out", str(out), "--quiet"])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "ATE" in stdout and "aerial crops encoded" in stdout

    header = (out / "trajectory.csv").read_text().splitlines()[0]
    assert header == ",".join(CSV_COLUMNS)
    traj = read_csv(out / "trajectory.csv")
    log = BagLog.open(bag)
    try:
        np.testing.assert_array_equal(traj.t_s, log.timestamps_s[:FRAMES])  # the log's stamps, exactly
        gt = log.gt_poses_utm[:FRAMES]
    finally:
        log.close()
    assert np.all(np.diff(traj.t_s) > 0)
    assert np.all(np.abs(traj.xy) > 1e5)  # absolute UTM, not map-local
    assert np.max(np.linalg.norm(traj.xy - gt[:, :2], axis=1)) < 10.0
    for name, column in traj.extras.items():
        assert np.isfinite(column).all(), name
    assert np.all((traj.extras["ess"] >= 1) & (traj.extras["ess"] <= 64 + 1e-6))

    config = BevpfConfig.model_validate(yaml.safe_load((out / "config.yaml").read_text()))
    assert config.model.name == "lite" and config.filter.num_particles == 64
    run_yaml = yaml.safe_load((out / "run.yaml").read_text())
    assert run_yaml["method"] == "bevpf" and run_yaml["seed"] == 3 and run_yaml["stop"] == FRAMES
    assert (out / "trajectory.png").stat().st_size > 10_000

    gt_path = tmp_path / "gt.csv"
    write_csv(gt_path, Trajectory(traj.t_s, gt[:, :2], gt[:, 2]))
    assert cli.main(["ate", str(out / "trajectory.csv"), str(gt_path), "--json"]) == 0
    assert '"rmse"' in capsys.readouterr().out


def test_run_dead_reckoning_needs_no_model_and_finds_the_map_in_the_sidecar(world, tmp_path, capsys):
    out = tmp_path / "dr"
    rc = cli.main(["run", "--log", str(world / "bags" / "route_00"), "--method", "dead_reckoning",
                   "--no-plot", "--out", str(out), "--quiet"])
    assert rc == 0
    assert len(read_csv(out / "trajectory.csv")) == 34
    assert not (out / "trajectory.png").exists()
    assert "dead reckoning" not in capsys.readouterr().out.split("ATE", 1)[1]


def _one_line_error(capsys, argv) -> str:
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


def test_argument_errors_are_one_line_and_name_the_argument(world, lite_checkpoint, tmp_path, capsys):
    bag = str(world / "bags" / "route_00")
    model = ["--model", str(lite_checkpoint)]
    dead = ["--method", "dead_reckoning"]

    def error(*args: str) -> str:
        return _one_line_error(capsys, ["run", *args, "--out", str(tmp_path / "out")])

    line = error("--log", str(tmp_path / "missing"), *model)
    assert line.startswith("bevpf run: error:") and "--log" in line and "missing" in line
    for bad in ("1,2", "east,north,up", "603000,4479000,inf"):
        line = error("--log", bag, *model, "--init", bad)
        assert "--init" in line and bad in line
    assert "--init global needs --method bevpf" in error("--log", bag, *dead, "--init", "global")
    assert "--filter 'nope'" in error("--log", bag, *dead, "--filter", "nope")
    assert "--model" in error("--log", bag, "--model", str(tmp_path / "nope.pt"))
    line = error("--log", bag, "--model", str(tmp_path / "none.pt"))
    assert "--model" in line and "none.pt" in line
    assert "filter.tau" in error("--log", bag, *dead, "--set", "filter.tau=1")
    assert "model.bev_cells" in error("--log", bag, *model, "--set", "model.bev_cells=64")
    assert "--frames" in error("--log", bag, *dead, "--frames", "x")
    assert "--map" in error("--log", bag, *dead, "--map", str(tmp_path / "no.tif"))
    line = error("--log", bag, *dead, "--init", "0,0,0")
    assert "--init 0,0,0" in line and "outside the map" in line


def test_the_command_spells_the_library_choices():
    assert run_command.METHODS == METHODS
    assert run_command.CACHE_POLICIES == CACHE_POLICIES


def test_run_gives_the_method_its_own_settings_as_bevpf_eval_does(world, lite_checkpoint, tmp_path, capsys):
    """`--method-config` (configs/methods/default.yaml unless given) goes over the config, as in `bevpf
    eval`: `bevpf run --method retrieval` runs with the retrieval filter's own τ_s, unless --set says."""
    from app.paths import config_file

    shipped = yaml.safe_load(config_file("methods").read_text())["retrieval"]["filter.tau_s"]
    base = ["run", "--log", str(world / "bags" / "route_00"), "--model", str(lite_checkpoint), "--method", "retrieval",
            "--frames", "0:2", "--set", "filter.num_particles=16", "--no-plot", "--quiet"]

    def tau_s(out) -> float:
        return yaml.safe_load((out / "config.yaml").read_text())["filter"]["tau_s"]

    assert cli.main([*base, "--out", str(tmp_path / "shipped")]) == 0
    assert tau_s(tmp_path / "shipped") == shipped
    assert f"retrieval's own settings ({config_file('methods')}): filter.tau_s={shipped}" in capsys.readouterr().out
    own = tmp_path / "own.yaml"
    own.write_text("retrieval: {filter.tau_s: 0.7}\nbevpf: {filter.tau_s: 9.0}\n")
    assert cli.main([*base, "--method-config", str(own), "--out", str(tmp_path / "own")]) == 0
    assert tau_s(tmp_path / "own") == 0.7  # the retrieval entry only
    assert f"retrieval's own settings ({own}): filter.tau_s=0.7" in capsys.readouterr().out
    # One method runs: a --set of the same key is what the operator asked of it, and wins.
    assert cli.main([*base, "--set", "filter.tau_s=0.3", "--out", str(tmp_path / "told")]) == 0
    assert tau_s(tmp_path / "told") == 0.3 and "own settings" not in capsys.readouterr().out


def test_method_config_errors_name_the_file_or_the_key(world, lite_checkpoint, tmp_path, capsys):
    bag = str(world / "bags" / "route_00")

    def error(*args: str) -> str:
        return _one_line_error(capsys, ["run", "--log", bag, "--model", str(lite_checkpoint), *args,
                                        "--out", str(tmp_path / "out")])

    bad = tmp_path / "bad.yaml"
    bad.write_text("retrieval: {filter.tau_ss: 1.0}\n")
    line = error("--method", "retrieval", "--method-config", str(bad))
    assert line.startswith(f"bevpf run: error: --method-config {bad}: ") and "unknown key 'filter.tau_ss'" in line
    line = error("--method-config", "fast")
    assert "--method-config 'fast': not found" in line and "known: default" in line
    assert not (tmp_path / "out").exists()

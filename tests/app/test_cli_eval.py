"""`bevpf eval`: end to end on a generated world (dead reckoning and GPS; the tiny network with a
--filter file and --set; shards merged), and its one-line argument errors with exit code 2."""

from __future__ import annotations

import csv
import json
import shutil

import pytest
import torch
import yaml

from app import cli
from tests.worlds import save_weights_checkpoint, small_world
from app.commands import eval as eval_command
from bevpf_core.localization.evaluate import EvalSpec


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A 200 m world with a 25–30 m train route and an unseen-test route."""
    return small_world(tmp_path_factory.mktemp("cli_eval") / "world", "cli_eval_test", num_unseen_test=1,
                       length_m=(25.0, 30.0))


@pytest.fixture(scope="module")
def tiny_checkpoint(tiny_model_config, tmp_path_factory):
    from bevpf_core.networks.model import seeded_model

    return save_weights_checkpoint(seeded_model(tiny_model_config()), tmp_path_factory.mktemp("cli_eval_ckpt") / "tiny.pt")


@pytest.fixture(autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_baselines_without_a_model_write_the_tables(world, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = cli.main(["eval", "--manifest", str(world / "dataset.yaml"), "--methods", "dead_reckoning,gps",
                   "--out", str(out), "--quiet", "--no-plot"])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert stdout.startswith("# Per-split results") and "## Targets" in stdout
    assert "4 runs (4 run, 0 already finished)" in stdout
    for name in ("results.csv", "table_routes.md", "table_routes.csv", "table_splits.md", "table_splits.csv",
                 "summary.json"):
        assert (out / name).is_file(), name
    assert not (out / "cdf.png").exists()
    assert (out / "runs" / "route_01" / "gps" / "seed0" / "trajectory.csv").is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert [s["split"] for s in summary["splits"]] == ["train", "train", "unseen_test", "unseen_test"]
    assert summary["command"].startswith("bevpf eval --manifest")
    # Again: every run is found finished.
    assert cli.main(["eval", "--manifest", str(world), "--methods", "dead_reckoning,gps", "--out", str(out),
                     "--quiet", "--no-plot"]) == 0
    assert "4 runs (0 run, 4 already finished)" in capsys.readouterr().out


@pytest.mark.slow
def test_the_network_methods_with_a_filter_file_and_overrides(world, tiny_checkpoint, tmp_path, capsys):
    filter_yaml = tmp_path / "filter.yaml"
    filter_yaml.write_text(yaml.safe_dump({"num_particles": 16, "tau_alpha": 0.5}))
    out = tmp_path / "eval"
    rc = cli.main(["eval", "--manifest", str(world / "dataset.yaml"), "--model", str(tiny_checkpoint),
                   "--filter", str(filter_yaml), "--set", "filter.tau_s=0.05", "--methods", "bevpf,dead_reckoning",
                   "--routes", "route_01", "--seeds", "2", "--frames", "0:4", "--threads", "1", "--out", str(out),
                   "--quiet"])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "3 runs (3 run, 0 already finished)" in stdout
    assert "| unseen_test | BEV-Patch-PF | 1 | 2 |" in stdout
    run_config = yaml.safe_load((out / "runs" / "route_01" / "bevpf" / "seed1" / "config.yaml").read_text())
    assert run_config["filter"]["num_particles"] == 16      # --filter
    assert run_config["filter"]["tau_alpha"] == 0.5         # --filter
    assert run_config["filter"]["tau_s"] == 0.05            # --set, over the --filter file
    assert run_config["map"]["path"] == str((world / "aerial.tif").resolve())
    assert yaml.safe_load((out / "runs" / "route_01" / "bevpf" / "seed1" / "run.yaml").read_text())["stop"] == 4
    for name in ("cdf.png", "trajectories_unseen_test.png", "runs/route_01/bevpf/seed0/trajectory.png"):
        assert (out / name).is_file(), name
    assert torch.get_num_threads() == 1


@pytest.mark.slow
def test_each_method_gets_its_own_settings_from_the_methods_file_and_method_set(world, tiny_checkpoint, tmp_path,
                                                                               capsys):
    from app.paths import config_file
    from bevpf_core.config.loader import load_section
    from bevpf_core.localization.evaluate import MethodSettings

    shipped = load_section(config_file("methods"), MethodSettings)
    assert shipped.overrides().keys() == {"retrieval"}  # the retrieval PF's own τ_s (docs/results/README.md)
    out = tmp_path / "eval"
    base = ["eval", "--manifest", str(world / "dataset.yaml"), "--model", str(tiny_checkpoint), "--set",
            "filter.tau_s=0.05", "--methods", "bevpf,retrieval", "--routes", "route_01", "--frames", "0:3",
            "--threads", "1", "--out", str(out), "--quiet", "--no-plot"]
    assert cli.main(base) == 0

    def tau_s(method):
        run_dir = out / "runs" / "route_01" / method / "seed0"
        return yaml.safe_load((run_dir / "config.yaml").read_text())["filter"]["tau_s"]

    assert (tau_s("bevpf"), tau_s("retrieval")) == (0.05, shipped.retrieval["filter.tau_s"])
    stdout = capsys.readouterr().out
    assert f"Per-method settings (over the config above, for that method's runs only): retrieval PF: " \
           f"`filter.tau_s={shipped.retrieval['filter.tau_s']}`." in stdout
    # --method-set replaces the file's value: only the retrieval run runs again.
    assert cli.main([*base, "--method-set", "retrieval:filter.tau_s=0.3"]) == 0
    stdout = capsys.readouterr().out
    assert "2 runs (1 run, 1 already finished)" in stdout and tau_s("retrieval") == 0.3
    summary = json.loads((out / "summary.json").read_text())
    assert "--method-set retrieval:filter.tau_s=0.3" in summary["command"]
    assert summary["spec"]["method_overrides"] == {"retrieval": ["filter.tau_s=0.3"]}
    # Another methods file: none of the shipped settings.
    empty = tmp_path / "none.yaml"
    empty.write_text("{}\n")
    assert cli.main([*base, "--method-config", str(empty)]) == 0
    assert "2 runs (1 run, 1 already finished)" in capsys.readouterr().out and tau_s("retrieval") == 0.05


def _error(capsys, argv) -> str:
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("bevpf eval: error: ")
    return lines[0]


def test_argument_errors_are_one_line_and_name_the_argument(world, tiny_checkpoint, tmp_path, capsys):
    manifest = str(world / "dataset.yaml")
    base = ["eval", "--out", str(tmp_path / "out")]
    assert "--manifest" in _error(capsys, [*base, "--manifest", str(tmp_path / "nope.yaml")])
    assert "no such checkpoint" in _error(capsys, [*base, "--manifest", manifest, "--model", str(tmp_path / "x.pt")])
    line = _error(capsys, [*base, "--manifest", manifest, "--methods", "bevpf,ekf", "--model", str(tiny_checkpoint)])
    assert "'ekf'" in line and "known: bevpf, dead_reckoning, retrieval, gps" in line
    line = _error(capsys, [*base, "--manifest", manifest, "--methods", "gps", "--splits", "val"])
    assert "'val'" in line and "have no recordings (its splits: train, unseen_test)" in line
    line = _error(capsys, [*base, "--manifest", manifest, "--methods", "gps", "--routes", "route_07"])
    assert "route_07" in line and "known: route_00 (train), route_01 (unseen_test)" in line
    line = _error(capsys, [*base, "--manifest", manifest, "--methods", "gps", "--splits", "seen_test"])
    assert "'seen_test' have no recordings" in line and "its splits: train, unseen_test" in line
    line = _error(capsys, [*base, "--manifest", manifest, "--methods", "gps", "--filter", "fast"])
    assert "--filter 'fast'" in line and "known: " in line and "default" in line
    assert "--frames" in _error(capsys, [*base, "--manifest", manifest, "--methods", "gps", "--frames", "7"])
    assert "--set" in _error(capsys, [*base, "--manifest", manifest, "--methods", "gps", "--set", "filter.nope=1"])
    assert "--seeds" in _error(capsys, [*base, "--manifest", manifest, "--methods", "gps", "--seeds", "0"])
    gps = [*base, "--manifest", manifest, "--methods", "gps"]
    line = _error(capsys, [*gps, "--method-set", "retrieval:filter.tau_s=1"])
    assert "--method-set 'retrieval:filter.tau_s=1': 'retrieval' is not one of the methods evaluated " \
           "(--methods gps)" in line
    assert "expected METHOD:KEY=VALUE" in _error(capsys, [*gps, "--method-set", "gps=filter.tau_s"])
    assert "gps: 'filter.tau=1': unknown key 'filter.tau'" in _error(capsys, [*gps, "--method-set",
                                                                                    "gps:filter.tau=1"])
    line = _error(capsys, [*gps, "--method-config", "fast"])
    assert "--method-config 'fast': not found" in line and "known: default" in line


def test_a_missing_bag_names_the_route_and_its_path(world, tmp_path, capsys):
    broken = tmp_path / "world"
    shutil.copytree(world, broken, ignore=shutil.ignore_patterns("route_01*"))
    line = _error(capsys, ["eval", "--manifest", str(broken / "dataset.yaml"), "--methods", "gps",
                           "--out", str(tmp_path / "out")])
    assert f"recording 'route_01', field 'path': {broken.resolve() / 'bags' / 'route_01'} not found" in line


def test_the_command_spells_the_library_choices():
    assert eval_command.DEFAULT_METHODS == EvalSpec.__dataclass_fields__["methods"].default


def test_shard_worker_and_merge_argument_errors_are_one_line(world, tmp_path, capsys):
    base = ["eval", "--manifest", str(world / "dataset.yaml"), "--methods", "gps", "--out", str(tmp_path / "out")]
    assert "--shard 3/2: I must be in 1..N" in _error(capsys, [*base, "--shard", "3/2"])
    assert "--shard 0/2: I must be in 1..N" in _error(capsys, [*base, "--shard", "0/2"])
    assert "--shard '1-2': expected I/N, e.g. 3/8" in _error(capsys, [*base, "--shard", "1-2"])
    assert "--workers must be ≥ 1, got 0" in _error(capsys, [*base, "--workers", "0"])
    assert "each worker runs on one torch thread" in _error(capsys, [*base, "--workers", "2", "--threads", "2"])
    assert "--from names the shards' folders of --merge OUT" in _error(capsys, [*base, "--from", str(tmp_path)])
    assert "--manifest required" in _error(capsys, ["eval", "--out", str(tmp_path / "out")])
    line = _error(capsys, ["eval", "--merge", str(tmp_path / "out"), *base[1:3], "--seeds", "2"])
    assert "--manifest, --seeds do not apply: a merge takes the evaluation from its shards' markers" in line
    assert "no shard markers (shards/shard-I-of-N.json) in " in _error(capsys, ["eval", "--merge", str(tmp_path)])


@pytest.mark.slow
def test_shards_in_one_folder_merge_into_the_one_process_tables(world, tmp_path, capsys):
    args = ["eval", "--manifest", str(world / "dataset.yaml"), "--methods", "dead_reckoning,gps", "--quiet",
            "--no-plot"]
    assert cli.main([*args, "--out", str(tmp_path / "one")]) == 0
    shared = tmp_path / "shared"
    capsys.readouterr()
    for index in (1, 2):
        assert cli.main([*args, "--out", str(shared), "--shard", f"{index}/2"]) == 0
        assert capsys.readouterr().out.startswith(f"shard {index}/2: 2 runs (2 run, 0 already finished)")
    assert not (shared / "summary.json").exists()
    assert cli.main(["eval", "--merge", str(shared), "--quiet", "--no-plot"]) == 0
    assert "4 runs merged (4 run, 0 already finished by the shards)" in capsys.readouterr().out

    def numbers(out):
        summary = json.loads((out / "summary.json").read_text())
        with (out / "results.csv").open() as f:
            rows = [{k: v for k, v in row.items() if k not in ("wall_s", "ms_per_frame", "run_dir")}
                    for row in csv.DictReader(f)]
        return rows, (out / "table_splits.csv").read_text(), {
            k: v for k, v in summary.items() if k not in ("wall_s", "run_wall_s_total", "load_average", "command")}

    assert numbers(shared) == numbers(tmp_path / "one")
    assert json.loads((shared / "summary.json").read_text())["command"] == f"bevpf eval --merge {shared}"

"""`bevpf train`: config resolution, the shipped training YAMLs, and one short run through the CLI."""

from __future__ import annotations

import pytest
import yaml

from app.cli import main
from app.commands.train import resolve_configs
from app.paths import config_file
from bevpf_core.config import ConfigError, TrainingConfig, load_section
from bevpf_core.networks.model import lite_config


def test_default_yaml_holds_the_schema_defaults():
    loaded = load_section(config_file("training", "default"), TrainingConfig)
    assert loaded == TrainingConfig()


def test_lite_yaml_validates_and_fits_the_lite_crop():
    lite = load_section(config_file("training", "lite"), TrainingConfig)
    model = lite_config()
    # Along either axis, the positive's BEV footprint (128 cells ahead, 64 to each side: ≤ 143 cells from
    # the robot) stays inside the 384-px crop, whatever the heading and the per-axis offset.
    reach_px = (model.bev_cells**2 + (model.bev_cells / 2) ** 2) ** 0.5
    assert lite.augment.crop_center_jitter_px + reach_px <= model.aerial_crop_px / 2
    assert lite.negatives.crop_margin_px < model.aerial_crop_px / 4


def test_resolve_configs_picks_the_models_training_yaml_and_applies_overrides(tmp_path):
    model, training, path = resolve_configs("lite", None, ["training.epochs=3", "training.negatives.count=31"])
    assert path == config_file("training", "lite")
    assert model == lite_config() and training.epochs == 3 and training.negatives.count == 31
    model, training, path = resolve_configs("paper", None, ["model.feature_dim=16"])
    assert path == config_file("training", "default") and model.feature_dim == 16
    yaml_model = tmp_path / "m.yaml"
    yaml_model.write_text(yaml.safe_dump(lite_config().model_dump(mode="json") | {"name": "custom"}))
    model, _, _ = resolve_configs(str(yaml_model), "default", [])
    assert model.name == "custom"
    with pytest.raises(ConfigError, match="only the model and training"):
        resolve_configs("lite", None, ["filter.tau_s=2"])
    with pytest.raises(ConfigError, match="training.epoch"):
        resolve_configs("lite", None, ["training.epoch=3"])
    with pytest.raises(ConfigError, match="not a registered model"):
        resolve_configs("huge", None, [])


@pytest.mark.slow
def test_cli_trains_one_step_and_writes_the_run(small_world, tiny_model, training_config, tmp_path, capsys):
    model_yaml = tmp_path / "tiny.yaml"
    model_yaml.write_text(yaml.safe_dump(tiny_model.model_dump(mode="json")))
    train_yaml = tmp_path / "train.yaml"
    train_yaml.write_text(yaml.safe_dump(training_config().model_dump(mode="json")))
    out = tmp_path / "run"
    rc = main([
        "train", "--model", str(model_yaml), "--data", str(small_world / "dataset.yaml"), "--out", str(out),
        "--config", str(train_yaml), "--set", "training.max_steps_per_epoch=1",
        "--set", "training.validation.max_frames_per_split=2", "--quiet",
    ])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "trained 1 steps" in printed and "unseen_test/recall@1" in printed
    resolved = yaml.safe_load((out / "config.yaml").read_text())
    assert resolved["training"]["max_steps_per_epoch"] == 1 and resolved["model"]["name"] == "tiny"
    assert (out / "weights.pt").is_file()
    # A bad --data is a one-line error, not a traceback.
    assert main(["train", "--model", str(model_yaml), "--data", str(tmp_path / "none"), "--out", str(out),
                 "--config", str(train_yaml), "--quiet"]) == 2
    assert "no dataset manifest" in capsys.readouterr().err

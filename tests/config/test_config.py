"""Config schemas, YAML loading, overrides and saving."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml

from app.paths import config_dir, config_file
from bevpf_core.config import (
    BevpfConfig,
    ConfigError,
    FilterConfig,
    MapConfig,
    ModelConfig,
    ServerConfig,
    SourceConfig,
    TrainingConfig,
    apply_overrides,
    load_config,
    load_section,
    save_config,
)
from bevpf_core.config.base import Schema
from bevpf_core.localization.evaluate import MethodSettings


def test_filter_default_yaml_holds_the_published_defaults():
    cfg = load_section(config_file("filter"), FilterConfig)
    assert cfg.num_particles == 128
    assert cfg.init_sigma_xy_m == 3.0
    assert cfg.init_sigma_yaw_rad == pytest.approx(math.radians(10.0), abs=1e-8)
    assert cfg.motion_noise_frac == (0.1, 0.1, 0.1)
    assert (cfg.tau_s, cfg.tau_alpha, cfg.gamma) == (1.0, 0.3, 2.0)
    assert (cfg.sigma_ema_rate, cfg.sigma_ema_init) == (0.2, 1.0)
    assert cfg.ess_threshold_frac == 0.3
    assert cfg.resample_jitter == (0.1, 0.1, 0.1)


@pytest.mark.parametrize(
    ("section", "schema"), [("filter", FilterConfig), ("map", MapConfig), ("server", ServerConfig)]
)
def test_shipped_yaml_agrees_with_schema_defaults(section, schema):
    """The YAML files document the defaults; they must not drift from the schema's."""
    loaded = load_section(config_file(section), schema).model_dump()
    defaults = schema().model_dump()
    assert loaded.keys() == defaults.keys()
    for key, value in defaults.items():
        if isinstance(value, float):
            assert loaded[key] == pytest.approx(value, rel=1e-7), key
        else:
            assert loaded[key] == value, key


#: Each folder of `configs/` and the schema its YAML files hold. Named explicitly: folder and section
#: names differ (`sources/` holds `source` sections), and a new folder must be added here to be checked.
CONFIG_FOLDERS = {
    "filter": FilterConfig,
    "map": MapConfig,
    "methods": MethodSettings,
    "model": ModelConfig,
    "server": ServerConfig,
    "sources": SourceConfig,
    "training": TrainingConfig,
}


def _schemas_of(root: Path) -> dict[Path, type[Schema]]:
    """Every YAML file under `root` → the schema of its folder; fails naming the files in no folder of
    `CONFIG_FOLDERS` (at the top of `root`, in a new folder, or nested deeper)."""
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.suffix in (".yaml", ".yml"))
    unmapped = [f.as_posix() for f in files if f.parent.as_posix() not in CONFIG_FOLDERS]
    assert not unmapped, f"YAML files under {root} in no folder of CONFIG_FOLDERS (give it a schema): {unmapped}"
    return {root / f: CONFIG_FOLDERS[f.parent.as_posix()] for f in files}


def test_every_shipped_yaml_validates():
    schemas = _schemas_of(config_dir())
    assert {p.parent.name for p in schemas} == CONFIG_FOLDERS.keys(), "a folder of CONFIG_FOLDERS holds no YAML file"
    for path, schema in schemas.items():
        load_section(path, schema)


def test_yaml_outside_the_mapped_folders_fails_the_check(tmp_path):
    for name in ("sources/a.yaml", "robots/jackal.yaml", "sources/old/b.yaml", "top.yml"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("{}\n")
    with pytest.raises(AssertionError, match=r"\['robots/jackal.yaml', 'sources/old/b.yaml', 'top.yml'\]"):
        _schemas_of(tmp_path)


def test_unknown_key_names_key_and_file(tmp_path):
    path = tmp_path / "filter.yaml"
    path.write_text("num_particles: 64\ntau_ss: 0.5\n")
    with pytest.raises(ConfigError) as err:
        load_section(path, FilterConfig)
    assert "tau_ss" in str(err.value) and str(path) in str(err.value)


def test_mistyped_value_names_key_and_file(tmp_path):
    path = tmp_path / "filter.yaml"
    path.write_text("num_particles: many\n")
    with pytest.raises(ConfigError) as err:
        load_section(path, FilterConfig)
    assert "num_particles" in str(err.value) and str(path) in str(err.value)


def test_nested_unknown_key_in_full_config(tmp_path):
    path = tmp_path / "source.yaml"
    path.write_text("topics:\n  rgbb: /cam\n")
    with pytest.raises(ConfigError, match=r"topics\.rgbb"):
        load_config({"source": path})


def test_not_a_mapping_and_bad_yaml(tmp_path):
    bad = tmp_path / "a.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_section(bad, FilterConfig)
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_section(bad, FilterConfig)
    with pytest.raises(ConfigError, match="not found"):
        load_section(tmp_path / "missing.yaml", FilterConfig)


def test_overrides_apply_and_validate():
    cfg = apply_overrides(BevpfConfig(), ["filter.tau_s=0.5", "filter.resample_jitter=[0, 0, 0]"])
    assert cfg.filter.tau_s == 0.5
    assert cfg.filter.resample_jitter == (0.0, 0.0, 0.0)
    assert BevpfConfig().filter.tau_s == 1.0  # the input is not mutated
    with pytest.raises(ConfigError, match="unknown key 'filter.tau'"):
        apply_overrides(BevpfConfig(), ["filter.tau=0.5"])
    with pytest.raises(ConfigError, match="filter.tau_s"):
        apply_overrides(BevpfConfig(), ["filter.tau_s=-1"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides(BevpfConfig(), ["filter.tau_s"])


def test_load_config_sections_then_overrides(tmp_path):
    path = tmp_path / "f.yaml"
    path.write_text("num_particles: 256\n")
    cfg = load_config({"filter": path}, ["filter.num_particles=512", "server.port=9000"])
    assert cfg.filter.num_particles == 512 and cfg.server.port == 9000
    with pytest.raises(ConfigError, match="unknown config section"):
        load_config({"filtre": path})


def test_saved_config_round_trips(tmp_path):
    cfg = apply_overrides(BevpfConfig(), ["filter.tau_s=0.25", f"map.path={tmp_path / 'm.tif'}"])
    out = save_config(cfg, tmp_path / "run" / "config.yaml")
    data = yaml.safe_load(out.read_text())
    assert data["filter"]["tau_s"] == 0.25
    assert BevpfConfig.model_validate(data) == cfg

"""Typed configuration: schemas per component, YAML loading, overrides, saving."""

from bevpf_core.config.loader import (
    ConfigError,
    apply_overrides,
    load_config,
    load_section,
    read_yaml,
    save_config,
)
from bevpf_core.config.schema import (
    BevpfConfig,
    FilterConfig,
    GlobalInitConfig,
    MapConfig,
    ModelConfig,
    RecoveryConfig,
    ServerConfig,
    SourceConfig,
    TopicsConfig,
    TrainingConfig,
)

__all__ = [
    "BevpfConfig",
    "ConfigError",
    "FilterConfig",
    "GlobalInitConfig",
    "MapConfig",
    "ModelConfig",
    "RecoveryConfig",
    "ServerConfig",
    "SourceConfig",
    "TopicsConfig",
    "TrainingConfig",
    "apply_overrides",
    "load_config",
    "load_section",
    "read_yaml",
    "save_config",
]

"""Loading, overriding and saving configs.

Errors name the file (or the `--set` override) and the dotted key that is wrong.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from bevpf_core.config.schema import BevpfConfig

T = TypeVar("T", bound=BaseModel)


class ConfigError(ValueError):
    """A config file or override is malformed; the message names the source and the key."""


def _format_errors(source: str, err: ValidationError, prefix: str = "") -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in (prefix, *e["loc"]) if p != "")
        if e["type"] == "extra_forbidden":
            lines.append(f"{source}: unknown key '{key}'")
        else:
            lines.append(f"{source}: key '{key}': {e['msg']} (got {e.get('input')!r})")
    return "\n".join(lines)


def read_yaml(path: Path) -> dict[str, Any]:
    """Read a YAML mapping; an empty file is an empty mapping."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of keys to values, got {type(data).__name__}")
    return data


def load_section(path: Path, schema: type[T]) -> T:
    """Validate one YAML file against one component schema (e.g. `FilterConfig`)."""
    data = read_yaml(path)
    try:
        return schema.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(str(path), err)) from None


def load_config(
    sections: dict[str, Path] | None = None,
    overrides: list[str] | None = None,
    base: BevpfConfig | None = None,
) -> BevpfConfig:
    """Build a full config from per-section YAML files and `section.key=value` overrides.

    Args:
        sections: section name (`filter`, `map`, …) → YAML file holding that section's keys.
        overrides: strings like `filter.tau_s=0.5`; values are parsed as YAML.
        base: the config to start from; the schema defaults when None.
    """
    data = (base or BevpfConfig()).model_dump()
    for name, path in (sections or {}).items():
        if name not in BevpfConfig.model_fields:
            raise ConfigError(f"{path}: unknown config section '{name}'")
        section_schema = BevpfConfig.model_fields[name].annotation
        data[name] = load_section(path, section_schema).model_dump()
    config = BevpfConfig.model_validate(data)
    return apply_overrides(config, overrides or [])


def apply_overrides(config: BevpfConfig, overrides: list[str]) -> BevpfConfig:
    """Return a copy of `config` with `dotted.key=value` overrides applied and re-validated."""
    data = config.model_dump()
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. filter.tau_s=0.5")
        parts = key.strip().split(".")
        node: Any = data
        for i, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"--set {item!r}: unknown key '{'.'.join(parts[: i + 1])}'")
            if i == len(parts) - 1:
                node[part] = yaml.safe_load(raw)
            else:
                node = node[part]
    try:
        return BevpfConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors("--set", err)) from None


def save_config(config: BaseModel, path: Path) -> Path:
    """Write the resolved config as YAML (paths as strings, tuples as lists)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    return path

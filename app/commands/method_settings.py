"""`--method-config`: each method's own settings (``configs/methods/*.yaml``, `evaluate.MethodSettings`),
shared by `bevpf eval`, `bevpf run` and `bevpf robustness` so that a method runs with the same settings
whichever command runs it (docs/evaluation.md).

`bevpf eval` puts the settings over its config (the filter config, the map and source configs, then
`--set`: that is for every method). `bevpf run` and `bevpf robustness` run one method: there a `--set`
item wins over the same key of the method's settings (`apply_method_settings`).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bevpf_core.config.schema import BevpfConfig

METHOD_CONFIG = "default"
"""The per-method settings file read without --method-config: configs/methods/default.yaml."""


def add_method_config_argument(parser: argparse.ArgumentParser) -> argparse.Action:
    """Add `--method-config CFG` (default `METHOD_CONFIG`) to a command's parser.

    Args:
        parser: the command's parser.

    Returns:
        The argument's action (`bevpf eval` lists its evaluation options by their actions).
    """
    return parser.add_argument(
        "--method-config", default=METHOD_CONFIG, metavar="CFG",
        help="per-method settings: a name in configs/methods/ or a YAML file (default: %(default)s)",
    )


def load_method_settings(name: str) -> tuple[Path, dict[str, tuple[str, ...]]]:
    """Read the per-method settings file of `--method-config NAME|FILE`.

    Args:
        name: a name in ``configs/methods/`` or a YAML file.

    Returns:
        The file, and method → its ``KEY=VALUE`` items (`MethodSettings.overrides`; methods without
        settings left out).

    Raises:
        ConfigError: no such file (the known names listed), or a file that is not YAML or does not
            validate (`MethodSettings`); the message names the argument and the file.
    """
    from app.paths import config_dir, config_file
    from bevpf_core.config import ConfigError
    from bevpf_core.config.loader import load_section
    from bevpf_core.localization.evaluate import MethodSettings

    path = config_file("methods", name)
    if not path.is_file():
        known = sorted(p.stem for p in (config_dir() / "methods").glob("*.yaml"))
        raise ConfigError(f"--method-config {name!r}: not found ({path}); known: {', '.join(known) or 'none'}")
    try:
        settings = load_section(path, MethodSettings)
    except ConfigError as exc:  # its message starts with the file: named once when NAME is the file
        named = str(exc) if str(path) == name else f"{name!r}: {exc}"
        raise ConfigError(f"--method-config {named}") from None
    return path, settings.overrides()


def apply_method_settings(
    config: BevpfConfig, method: str, method_config: str, overrides: Sequence[str]
) -> tuple[BevpfConfig, str | None]:
    """One method's own settings over a one-method command's resolved config, under its `--set`.

    `bevpf eval` puts each method's settings over `--set` (there `--set` is for every method). A command
    that runs one method was told its `--set` for that method: an item there wins over the same key of
    the method's settings.

    Args:
        config: the command's config (the filter, map and source configs, then `overrides`).
        method: the method that runs (`runner.METHODS`).
        method_config: `--method-config`, a name in ``configs/methods/`` or a YAML file.
        overrides: the command's `--set` items, already in `config`.

    Returns:
        The config with the settings, and a line saying which were applied from which file (the file's
        ``KEY=VALUE`` items for `method` less those `--set` replaced; None when none were).

    Raises:
        ConfigError: a bad file (`load_method_settings`).
    """
    from bevpf_core.config import apply_overrides

    path, settings = load_method_settings(method_config)
    told = {item.partition("=")[0].strip() for item in overrides}
    items = [item for item in settings.get(method, ()) if item.partition("=")[0].strip() not in told]
    applied = f"{method}'s own settings ({path}): {', '.join(items)}" if items else None
    return apply_overrides(config, items), applied

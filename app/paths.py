"""Where the application finds its shipped data (configs, web assets).

Library code never looks up paths relative to the repository; only the app layer does, here.
`BEVPF_CONFIG_DIR` overrides the config folder.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def config_dir() -> Path:
    return Path(os.environ.get("BEVPF_CONFIG_DIR", REPO_ROOT / "configs"))


def config_file(section: str, name: str = "default") -> Path:
    """`configs/<section>/<name>.yaml`, or `name` itself when it is a path to a file."""
    candidate = Path(name)
    if candidate.suffix in (".yaml", ".yml") and candidate.exists():
        return candidate
    return config_dir() / section / f"{name}.yaml"

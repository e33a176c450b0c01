"""The console's built-in demo: the demo world (preset `demo`, seed 0) and the shipped checkpoint.

The world is generated on first use into a cache folder, `$BEVPF_CACHE/worlds/demo` (default
`~/.cache/bevpf/worlds/demo`), with progress bars. Only what the console needs is rendered: the
orthophoto and one unseen-test route (`DEMO_ROUTES`) — about 1.5 minutes on a quiet two-core machine
instead of the 4–7 minutes of the whole world; the route is the same as in the whole world (see
`generate_world(routes=...)`). The generation writes into a temporary sibling folder that is renamed
into place at the end, so an interrupted first start leaves no half-written cache.

The checkpoint is `models/lite_demo.pt` (see its model card `models/lite_demo.md`); it carries its
filter settings (τ_s = 0.05, its learned temperature), so the demo needs no overrides. Any other map
runs `models/lite_real.pt` (trained on real orthophotos; `app.models.default_model`).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path


__all__ = [
    "DEMO_LOG",
    "DEMO_PRESET",
    "DEMO_ROUTES",
    "DEMO_SEED",
    "demo_cache_dir",
    "demo_journal_dir",
    "demo_model_path",
    "ensure_demo_world",
]

DEMO_PRESET = "demo"
DEMO_SEED = 0
DEMO_ROUTES = ("route_06",)
"""The demo world's routes the console needs: an unseen-test route (trails the network never saw in training).

Rendering dominates the first start (670 frames: ~1 minute on one quiet core, several under load), so
the demo renders one route; its twin `route_07` would double the work on a loaded machine."""
DEMO_LOG = "route_06"
"""The route the console opens first (670 frames at 3 Hz, 778 m)."""


def _cache_root() -> Path:
    root = os.environ.get("BEVPF_CACHE")
    return Path(root).expanduser() if root else Path.home() / ".cache" / "bevpf"


def demo_cache_dir() -> Path:
    """Where the demo world is cached: `$BEVPF_CACHE/worlds/demo`, default `~/.cache/bevpf/worlds/demo`."""
    return _cache_root() / "worlds" / DEMO_PRESET


def demo_journal_dir(live: bool = False) -> Path:
    """The demo console's journal folder: `$BEVPF_CACHE/journal/demo` (`demo-live` for the live demo)."""
    return _cache_root() / "journal" / (f"{DEMO_PRESET}-live" if live else DEMO_PRESET)


def demo_model_path() -> Path:
    """The shipped checkpoint, `models/lite_demo.pt`."""
    from app.models import DEMO_MODEL

    return DEMO_MODEL


def _is_complete(folder: Path) -> bool:
    """The folder holds a demo world (seed 0) with the demo routes' bags (its dataset.yaml is written last)."""
    from bevpf_core.data.dataset import DatasetError, load_dataset
    from bevpf_core.data.world.generate import load_world_record

    try:
        record = load_world_record(folder)
        dataset = load_dataset(folder)  # checks that the map and every bag exist
    except (FileNotFoundError, ValueError, DatasetError):
        return False
    return (
        record.name == DEMO_PRESET
        and record.seed == DEMO_SEED
        and all(name in dataset.names() for name in DEMO_ROUTES)
    )


def ensure_demo_world(cache_dir: Path | None = None, *, workers: int = 2, progress: bool = True) -> Path:
    """The demo world's folder, generated first if the cache does not hold it.

    Args:
        cache_dir: the world's folder; default `demo_cache_dir()`.
        workers: processes rendering the routes (at most one per route).
        progress: show progress bars (on stderr).

    Returns:
        The folder (dataset.yaml, world.yaml, aerial.tif, bags/route_06, contact_sheet.png). A
        folder there that is not a complete demo world (an interrupted older version) is replaced.

    Raises:
        OSError: the cache folder cannot be written.
    """
    from bevpf_core.data.world.generate import generate_world

    folder = Path(cache_dir) if cache_dir is not None else demo_cache_dir()
    if _is_complete(folder):
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    partial = folder.parent / f".{folder.name}.partial-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    if progress:
        print(f"bevpf console: generating the demo world into {folder} (first start only: a few minutes)", flush=True)
    try:
        generate_world(DEMO_PRESET, DEMO_SEED, partial, workers=min(workers, len(DEMO_ROUTES)), progress=progress,
                       routes=list(DEMO_ROUTES))
        if folder.exists() and not _is_complete(folder):
            shutil.rmtree(folder)  # an incomplete or foreign world in the cache folder
        if not folder.exists():
            partial.rename(folder)
    finally:
        shutil.rmtree(partial, ignore_errors=True)  # left only when another process finished first
    return folder

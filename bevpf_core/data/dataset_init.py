"""Write a dataset manifest (`dataset.yaml`) from a map, a source config and recordings.

`init_dataset` is what `bevpf dataset init` runs. Recordings come per split (lists of paths) or from
a folder: every ROS bag in it (a `.bag`, `.mcap` or `.db3` file, or a ROS 2 bag folder) or, for a
TartanDrive source config, every scene / trajectory folder (a folder holding the source's RGB
stream) becomes a recording, in the split its bag's sidecar names (`<bag>.yaml`, written by
`write_bag`) or else the default split. The manifest is then checked with `bevpf dataset check`.

Usage::

    spec = init_dataset("my_farm/dataset.yaml", map_path="my_farm/ortho.tif", source="default",
                        sources_dir=config_dir() / "sources", splits={"train": ["bags/run1"]},
                        folder="bags/test")

Convention: paths in the manifest are written relative to its folder (`..` where needed; absolute
when the two share nothing but the root), with `/`.
Names come from the file names (extension dropped), unsafe characters replaced by `_`, made unique
with `_2`, `_3`, … in the order the recordings are listed (the splits first, then the folder).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

from bevpf_core.config.schema import SourceConfig
from bevpf_core.data.bag_files import read_sidecar
from bevpf_core.data.dataset import (
    Dataset,
    DatasetError,
    DatasetSpec,
    MapSpec,
    RecordingSpec,
    manifest_file,
    problems,
)

__all__ = ["BAG_SUFFIXES", "find_recordings", "init_dataset", "recording_name"]

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
"""Files that are ROS bags by themselves (a ROS 2 bag folder holds a `metadata.yaml`)."""


def find_recordings(folder: Path | str, source: SourceConfig | None = None) -> list[Path]:
    """The recordings in a folder, sorted by path, for the kind of `source`.

    Kind "rosbag": `.bag` / `.mcap` / `.db3` files and ROS 2 bag folders (a `metadata.yaml` inside);
    TartanDrive kinds: folders holding the source's RGB stream (`topics.rgb`, e.g. `color/`).
    A recording's own contents and hidden entries (`.bevpf-cache`, …) are not searched.

    Raises:
        FileNotFoundError: `folder` is not a folder.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: recordings folder not found")
    source = source or SourceConfig()
    found: list[Path] = []
    _walk(folder, source, found)
    return sorted(found)


def _is_recording_dir(path: Path, source: SourceConfig) -> bool:
    if source.kind == "rosbag":
        return (path / "metadata.yaml").is_file()
    rgb = source.topics.rgb
    return rgb is not None and (path / rgb).is_dir()


def _walk(folder: Path, source: SourceConfig, found: list[Path]) -> None:
    if _is_recording_dir(folder, source):
        found.append(folder)
        return
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            _walk(entry, source, found)
        elif source.kind == "rosbag" and entry.suffix.lower() in BAG_SUFFIXES:
            found.append(entry)


def recording_name(path: Path | str) -> str:
    """A recording's name from its path: the file or folder name without a bag extension, with
    characters other than letters, digits, `.`, `-` and `_` replaced by `_`."""
    path = Path(path)
    stem = path.stem if path.suffix.lower() in BAG_SUFFIXES else path.name
    return re.sub(r"[^\w.\-]+", "_", stem).strip("_") or "recording"


def _unique(name: str, taken: set[str]) -> str:
    candidate, k = name, 2
    while candidate in taken:
        candidate, k = f"{name}_{k}", k + 1
    taken.add(candidate)
    return candidate


def _relative(path: Path, root: Path) -> str:
    """`path` relative to `root` (with `..` where needed), or absolute when they share only `/`."""
    path, root = Path(os.path.abspath(path)), Path(os.path.abspath(root))  # symlinks kept as the user laid them out
    if os.path.commonpath([path, root]) == path.anchor:
        return path.as_posix()
    return Path(os.path.relpath(path, root)).as_posix()


def _resolve_source(source: str, sources_dir: Path | None) -> SourceConfig:
    """Load the source config named `source` (a name in `sources_dir` or a YAML file) to learn its kind.

    Raises:
        FileNotFoundError: no such config. ValueError: it does not validate.
    """
    from bevpf_core.config.loader import ConfigError, load_section

    if source.endswith((".yaml", ".yml")):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: source config not found")
    elif sources_dir is None:
        return SourceConfig()  # a name we cannot look up: the manifest's readers will
    else:
        path = Path(sources_dir) / f"{source}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in Path(sources_dir).glob("*.yaml"))
            raise FileNotFoundError(
                f"no source config {source!r} in {sources_dir} (known: {', '.join(known) or 'none'}; or give a YAML file)"
            )
    try:
        return load_section(path, SourceConfig)
    except ConfigError as exc:
        raise ValueError(f"source config {path}: {exc}") from None


def _sidecar_split(path: Path, source: SourceConfig) -> str | None:
    """The split a bag's sidecar names (`write_bag`'s metadata), or None."""
    if source.kind != "rosbag":
        return None
    split = (read_sidecar(path) or {}).get("split")
    return split if isinstance(split, str) and split else None


def _collect(
    splits: Mapping[str, Sequence[Path | str]],
    folder: Path | None,
    default_split: str,
    source: SourceConfig,
) -> list[tuple[Path, str]]:
    """(path, split) of every recording: the given ones per split, then the folder's."""
    chosen: list[tuple[Path, str]] = []
    for split, paths in splits.items():
        if not split:
            raise ValueError("a split needs a name (e.g. --split holdout=PATH)")
        if not paths:
            raise ValueError(f"split {split!r}: no recordings given")
        for p in paths:
            path = Path(p)
            if not path.exists():
                raise FileNotFoundError(f"{path}: recording of split {split!r} not found")
            chosen.append((path, split))
    if folder is not None:
        found = find_recordings(folder, source)
        if not found:
            what = (
                "ROS bags (*.bag, *.mcap, *.db3 files and ROS 2 bag folders)"
                if source.kind == "rosbag"
                else f"{source.kind} folders (holding a {source.topics.rgb!r} folder)"
            )
            raise ValueError(f"{folder}: no recordings found in this folder (looked for {what})")
        chosen += [(path, _sidecar_split(path, source) or default_split) for path in found]
    if not chosen:
        raise ValueError("no recordings: give recordings per split (train, seen_test, unseen_test, …) or a folder")
    seen: dict[Path, str] = {}
    for path, split in chosen:
        key = path.resolve()
        if key in seen:
            raise ValueError(f"{path} is given twice (splits {seen[key]!r} and {split!r})")
        seen[key] = split
    return chosen


def init_dataset(
    out: Path | str,
    *,
    map_path: Path | str,
    source: str = "default",
    sources_dir: Path | None = None,
    splits: Mapping[str, Sequence[Path | str]] | None = None,
    folder: Path | str | None = None,
    default_split: str = "train",
    map_key: str | None = None,
    name: str | None = None,
    description: str = "",
    force: bool = False,
) -> DatasetSpec:
    """Build a dataset manifest and write it to `out`.

    Args:
        out: the manifest to write (a folder means `<folder>/dataset.yaml`, as in `manifest_file`);
            recording and map paths are written relative to its folder.
        map_path: the orthophoto (GeoTIFF in any CRS) every recording drives on.
        source: the source config of every recording: a name in `sources_dir` or a YAML file
            (written relative to the manifest).
        sources_dir: the folder of named source configs (the app's `configs/sources/`), to check
            the name and learn the recordings' kind; None: the name is written unchecked and a
            folder is searched for ROS bags.
        splits: split name → recordings (bag files or folders, TartanDrive folders).
        folder: a folder searched for recordings (`find_recordings`); each goes to the split its
            bag sidecar names, else `default_split`.
        default_split: see `folder`.
        map_key: the map's key in `maps`; default: from the map's file name.
        name: the dataset's name; default: the manifest folder's name.
        description: free text.
        force: overwrite an existing manifest.

    Returns:
        The manifest written.

    Raises:
        FileExistsError: `out` exists and `force` is False.
        FileNotFoundError: the map, a recording, the folder or the source config does not exist.
        ValueError: no recordings, a split without recordings, a recording given twice, a folder
            without recordings, a source config that does not validate.
        DatasetError: the manifest would not validate (the message names the field).
    """
    out = manifest_file(out)
    if out.exists() and not force:
        raise FileExistsError(f"{out}: a dataset manifest is already there; overwrite it with force (--force)")
    map_path = Path(map_path)
    if not map_path.is_file():
        raise FileNotFoundError(f"{map_path}: map not found")
    config = _resolve_source(source, sources_dir)
    chosen = _collect(dict(splits or {}), Path(folder) if folder is not None else None, default_split, config)

    root = out.parent
    key = map_key or recording_name(map_path.with_suffix(""))
    source_field = _relative(Path(source), root) if source.endswith((".yaml", ".yml")) else source
    taken: set[str] = set()
    records = [
        {"name": _unique(recording_name(path), taken), "path": _relative(path, root), "map": key, "split": split,
         "source": source_field}
        for path, split in chosen
    ]
    data = {
        "name": name or (root.resolve().name or "dataset"),
        "description": description,
        "maps": {key: {"path": _relative(map_path, root)}},
        "recordings": records,
    }
    root.mkdir(parents=True, exist_ok=True)  # the relative paths are checked from it
    spec = _validated(data, out)
    spec.save(out)
    return spec


def _validated(data: dict, out: Path) -> DatasetSpec:
    """`DatasetSpec` of `data`, with the manifest's `problems` as one error."""
    from pydantic import ValidationError

    try:
        spec = DatasetSpec(
            name=data["name"],
            description=data["description"],
            maps={k: MapSpec(**v) for k, v in data["maps"].items()},
            recordings=[RecordingSpec(**r) for r in data["recordings"]],
        )
    except ValidationError as exc:
        raise DatasetError(f"{out}: the manifest would not validate: {exc}") from None
    found = problems(Dataset(spec, out.resolve()))
    if found:
        raise DatasetError("\n".join(found))
    return spec

"""Datasets: maps and recordings in one manifest, `dataset.yaml` — the one input of train, eval and robustness.

A dataset names one or more orthophotos (GeoTIFFs in any CRS, all in one UTM zone once reprojected)
and the recordings that drive on them. Every recording has a path (a ROS 1 bag, a ROS 2 sqlite3 or
mcap bag, a TartanDrive 2.0 scene or "KITTI" folder), the source config that reads it, the map it
drives on, a split (free names; `train`, `seen_test`, `unseen_test` by convention) and optionally a
frame range or a time range. Paths are relative to the manifest's folder. The format is documented
with a complete example in `docs/datasets.md`.

Usage::

    dataset = load_dataset("my_farm/dataset.yaml")          # validated, every file checked
    for rec in dataset.select(["unseen_test"]):
        log = dataset.open_recording(rec, sources_dir)        # a `Log`, errors name manifest + recording
        start, stop = dataset.frame_range(rec, log)

`bevpf world generate` and `bevpf world drape` write datasets in this format; the generator's own
record of how it made them (`world.yaml`) lies beside the manifest and no reader needs it.

Convention: ground truth of a recording is in the UTM zone of its map (`docs/conventions.md`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from bevpf_core.config.schema import MapConfig, SourceConfig
from bevpf_core.data.frame import ground_truth_poses

__all__ = [
    "CONVENTIONAL_SPLITS",
    "DATASET_NAME",
    "FORMAT_VERSION",
    "Dataset",
    "DatasetError",
    "DatasetSpec",
    "MapSpec",
    "RecordingSpec",
    "frames_on_map",
    "ground_truth_reason",
    "load_dataset",
    "manifest_file",
    "parse_frame_range",
    "problems",
]

DATASET_NAME = "dataset.yaml"
"""The manifest's file name; a folder given for a dataset means `<folder>/dataset.yaml` (`manifest_file`)."""
FORMAT_VERSION = 1
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$"
"""Recording names, map keys and dataset names: they name folders (`runs/<recording>/…`), so no `/`."""
CONVENTIONAL_SPLITS: tuple[str, ...] = ("train", "seen_test", "unseen_test")
"""Split names the tools order first and the evaluation's targets refer to; any other name is allowed."""


class DatasetError(ValueError):
    """A dataset manifest or one of its recordings is unusable; the message names the manifest, the
    recording and the field (or topic) at fault."""


# ---------------------------------------------------------------------------------------------- schema


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


class MapSpec(_Record):
    """One orthophoto."""

    path: str
    """GeoTIFF in any CRS (or an image with a world file), relative to the manifest's folder."""
    description: str = ""


class RecordingSpec(_Record):
    """One recording."""

    name: str = Field(pattern=NAME_PATTERN)
    """Unique in the dataset; names run folders and table rows (letters, digits, `_`, `-`, `.`)."""
    path: str
    """The bag, bag folder, TartanDrive scene or KITTI folder, relative to the manifest's folder."""
    map: str
    """The key of the map it drives on (in `maps`)."""
    split: str = Field(min_length=1)
    """Free name; `train`, `seen_test`, `unseen_test` by convention."""
    source: str | SourceConfig = "default"
    """How to read it: a name in `configs/sources/`, a YAML file (relative to the manifest) or the
    source config inline."""
    frames: str | None = None
    """Frame range as a Python slice of frame indices, "A:B" (either end may be empty)."""
    time_range_s: tuple[float, float] | None = None
    """Time range in seconds from the recording's first frame, [start, end)."""

    @field_validator("frames")
    @classmethod
    def _frames(cls, value: str | None) -> str | None:
        if value is not None:
            parse_frame_range(value)
        return value

    @field_validator("time_range_s")
    @classmethod
    def _time_range(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None and not (math.isfinite(value[0]) and math.isfinite(value[1]) and value[0] < value[1]):
            raise ValueError(f"expected [start, end] seconds with start < end, got {list(value)}")
        return value


class DatasetSpec(_Record):
    """The contents of `dataset.yaml`."""

    format_version: int = FORMAT_VERSION
    name: str = Field(pattern=NAME_PATTERN)
    description: str = ""
    maps: dict[str, MapSpec]
    """Map key → orthophoto."""
    recordings: list[RecordingSpec]
    provenance: str | None = None
    """A file beside the manifest saying how the data was made (e.g. `world.yaml`); never read by tools."""

    @field_validator("maps")
    @classmethod
    def _map_keys(cls, value: dict[str, MapSpec]) -> dict[str, MapSpec]:
        import re

        bad = [k for k in value if not re.match(NAME_PATTERN, k)]
        if bad:
            raise ValueError(f"map keys {bad} must be letters, digits, '_', '-' or '.' (they name files)")
        return value

    def save(self, path: Path | str) -> Path:
        """Write the manifest as YAML (deterministic; inline source configs written in full)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = self.model_dump(mode="json", exclude_defaults=False)
        for rec in data["recordings"]:
            for key in ("frames", "time_range_s"):
                if rec.get(key) is None:
                    rec.pop(key, None)
        path.write_text(yaml.safe_dump(data, sort_keys=False, allow_unicode=True))
        return path


def parse_frame_range(text: str) -> tuple[int, int | None]:
    """`"A:B"` → (A, B) with slice semantics (A defaults to 0, B to None = the end)."""
    start, sep, stop = str(text).partition(":")
    try:
        if not sep:
            raise ValueError
        a = int(start) if start.strip() else 0
        b = int(stop) if stop.strip() else None
    except ValueError:
        raise ValueError(f"frames {text!r}: expected A:B, a slice of frame indices (e.g. 0:100 or 50:)") from None
    if a < 0 or (b is not None and b <= a):
        raise ValueError(f"frames {text!r}: expected 0 ≤ A < B")
    return a, b


# --------------------------------------------------------------------------------------------- dataset


@dataclass(frozen=True)
class Dataset:
    """A loaded, validated dataset manifest.

    Attributes:
        spec: the manifest's contents.
        path: the manifest file.
    """

    spec: DatasetSpec
    path: Path

    @property
    def root(self) -> Path:
        """The folder paths in the manifest are relative to."""
        return self.path.parent

    @property
    def name(self) -> str:
        """The dataset's name."""
        return self.spec.name

    @property
    def recordings(self) -> list[RecordingSpec]:
        """Every recording, in manifest order."""
        return list(self.spec.recordings)

    def where(self, rec: RecordingSpec | None = None, field: str | None = None) -> str:
        """A message prefix naming the manifest, the recording and the field."""
        text = str(self.path)
        if rec is not None:
            text += f": recording {rec.name!r}"
        if field is not None:
            text += f", field '{field}'"
        return text

    def map_path(self, key: str) -> Path:
        """The orthophoto of map `key`."""
        return _resolve(self.root, self.spec.maps[key].path)

    def recording_path(self, rec: RecordingSpec) -> Path:
        """The recording's file or folder (its `path`, relative to the manifest's folder)."""
        return _resolve(self.root, rec.path)

    def recording(self, name: str) -> RecordingSpec:
        for rec in self.spec.recordings:
            if rec.name == name:
                return rec
        raise DatasetError(f"{self.path}: no recording named {name!r} (known: {', '.join(self.names())})")

    def names(self) -> list[str]:
        """The recordings' names, in manifest order."""
        return [r.name for r in self.spec.recordings]

    def splits(self) -> list[str]:
        """The splits present: the conventional ones first (in their order), then the others in manifest order."""
        present = list(dict.fromkeys(r.split for r in self.spec.recordings))
        return [s for s in CONVENTIONAL_SPLITS if s in present] + [s for s in present if s not in CONVENTIONAL_SPLITS]

    def in_split(self, split: str) -> list[RecordingSpec]:
        """The recordings of one split, in manifest order."""
        return [r for r in self.spec.recordings if r.split == split]

    def select(self, splits: Sequence[str] | None = None, names: Sequence[str] | None = None) -> list[RecordingSpec]:
        """The recordings in `splits` (all splits when None), narrowed to `names` when given; manifest order.

        This is the one selection every tool uses (eval, robustness, the console's log list).

        Raises:
            DatasetError: a split without recordings, an unknown name, a name outside the selected
                splits, or an empty selection (each names the manifest and lists what it has).
        """
        present = self.splits()
        if splits is not None:
            missing = [s for s in splits if s not in present]
            if missing:
                raise DatasetError(
                    f"{self.path}: split(s) {', '.join(map(repr, missing))} have no recordings "
                    f"(its splits: {', '.join(present) or 'none'})"
                )
        chosen_splits = list(splits) if splits is not None else present
        known = {r.name: r for r in self.spec.recordings}
        if names is not None:
            unknown = [n for n in names if n not in known]
            if unknown:
                raise DatasetError(
                    f"{self.path}: unknown recording(s) {', '.join(map(repr, unknown))}; known: "
                    + ", ".join(f"{r.name} ({r.split})" for r in self.spec.recordings)
                )
            outside = [n for n in names if known[n].split not in chosen_splits]
            if outside:
                raise DatasetError(
                    f"{self.path}: recording(s) {', '.join(f'{n} ({known[n].split})' for n in outside)} "
                    f"not in the selected splits {', '.join(chosen_splits)}"
                )
        chosen = [
            r for r in self.spec.recordings if r.split in chosen_splits and (names is None or r.name in names)
        ]
        if not chosen:
            raise DatasetError(f"{self.path}: no recordings in splits {', '.join(chosen_splits)}")
        return chosen

    def source_config(self, rec: RecordingSpec, sources_dir: Path | None) -> SourceConfig:
        """The source config of a recording.

        Args:
            rec: the recording.
            sources_dir: the folder of named source configs (the app's `configs/sources/`); needed
                when the recording names one, except "default", which without a folder is the
                schema's defaults (what `configs/sources/default.yaml` holds).

        Raises:
            DatasetError: the named config or file does not exist or does not validate.
        """
        from bevpf_core.config.loader import ConfigError, load_section

        if isinstance(rec.source, SourceConfig):
            return rec.source
        text = rec.source
        if text.endswith((".yaml", ".yml")):
            path = _resolve(self.root, text)
        elif "/" in text or "\\" in text:
            raise DatasetError(f"{self.where(rec, 'source')}: {text!r} is neither a name in configs/sources/ nor a .yaml file")
        elif sources_dir is None and text == "default":
            return SourceConfig()
        else:
            if sources_dir is None:
                raise DatasetError(f"{self.where(rec, 'source')}: {text!r} names a source config, but no configs folder was given")
            path = Path(sources_dir) / f"{text}.yaml"
            if not path.is_file():
                known = sorted(p.stem for p in Path(sources_dir).glob("*.yaml"))
                raise DatasetError(
                    f"{self.where(rec, 'source')}: no source config {text!r} in {sources_dir} (known: {', '.join(known)}; "
                    "or give a YAML file)"
                )
        if not path.is_file():
            raise DatasetError(f"{self.where(rec, 'source')}: source config {path} not found")
        try:
            return load_section(path, SourceConfig)
        except ConfigError as exc:
            raise DatasetError(f"{self.where(rec, 'source')}: {exc}") from None

    def open_recording(self, rec: RecordingSpec, sources_dir: Path | None, **kwargs: Any):
        """Open a recording with its source config as a `Log` (errors name the manifest and the recording).

        Args:
            rec: the recording.
            sources_dir: see `source_config`.
            **kwargs: passed to the reader (e.g. `require_depth=False`).
        """
        from bevpf_core.data.loginfo import open_log

        source = self.source_config(rec, sources_dir)
        path = self.recording_path(rec)
        try:
            return open_log(path, source, **kwargs)
        except (ValueError, OSError, KeyError) as exc:
            raise DatasetError(f"{self.where(rec)} ({path}): {exc}") from exc

    def frame_range(self, rec: RecordingSpec, log: Any) -> tuple[int, int]:
        """The recording's frames to use, [start, stop), from its `frames` and `time_range_s`.

        Raises:
            DatasetError: the range selects no frame of the opened log.
        """
        n = len(log)
        start, stop = 0, n
        if rec.frames is not None:
            a, b = parse_frame_range(rec.frames)
            start, stop = min(a, n), n if b is None else min(b, n)
        if rec.time_range_s is not None and n:
            t = np.asarray(log.timestamps_s, dtype=np.float64)
            rel = t - t[0]
            t0, t1 = rec.time_range_s
            inside = np.flatnonzero((rel >= t0) & (rel < t1))
            if len(inside):
                start, stop = max(start, int(inside[0])), min(stop, int(inside[-1]) + 1)
            else:
                start = stop
        if stop <= start:
            what = []
            if rec.frames is not None:
                what.append(f"frames {rec.frames}")
            if rec.time_range_s is not None:
                what.append(f"time_range_s {list(rec.time_range_s)}")
            raise DatasetError(
                f"{self.where(rec, 'frames' if rec.frames is not None else 'time_range_s')}: "
                f"{' and '.join(what) or 'the range'} selects no frame of its {n} frames"
            )
        return start, stop

    def open_maps(self, keys: Sequence[str] | None = None, map_config: MapConfig | None = None) -> dict[str, Any]:
        """Open the maps (`GeoMap`, reprojected to UTM once and cached), checking they share one UTM zone.

        Args:
            keys: the maps to open (default: those some recording uses).
            map_config: resolution and cache folder (its `path` is ignored); None: `GeoMap.open`'s
                defaults (UTM maps at their native resolution).

        Raises:
            DatasetError: a map does not open, or the maps lie in different UTM zones.
        """
        from bevpf_core.geo.geomap import GeoMap

        keys = list(keys) if keys is not None else list(dict.fromkeys(r.map for r in self.spec.recordings))
        options: dict[str, Any] = {}
        if map_config is not None:
            options = {"res_m_per_px": map_config.res_m_per_px, "cache_dir": map_config.cache_dir}
        maps: dict[str, Any] = {}
        for key in keys:
            path = self.map_path(key)
            try:
                maps[key] = GeoMap.open(path, **options)
            except (ValueError, OSError) as exc:
                raise DatasetError(f"{self.path}: map {key!r}, field 'path' ({path}): {exc}") from exc
        zones = {key: int(m.epsg) for key, m in maps.items()}
        if len(set(zones.values())) > 1:
            listing = ", ".join(f"{k} → EPSG:{z}" for k, z in zones.items())
            raise DatasetError(
                f"{self.path}: field 'maps': maps lie in different UTM zones ({listing}); a dataset is one "
                "area in one zone: make one dataset per zone (bevpf train takes --data several times)"
            )
        return maps

    def usable_frames(self, rec: RecordingSpec, log: Any, geomap: Any) -> np.ndarray:
        """The frames of the recording's range whose ground-truth position lies on valid map pixels.

        Raises:
            DatasetError: no ground truth (field 'split': the reason names the topic), no frame in
                the range (field 'frames' / 'time_range_s'), or no pose of the range on its map (field 'map').
        """
        start, stop = self.frame_range(rec, log)
        gt = ground_truth_poses(log)
        if gt is None or not np.isfinite(gt).all(axis=1).any():
            use = "training needs it" if rec.split == "train" else "the trajectory error needs it"
            raise DatasetError(
                f"{self.where(rec, 'split')}: no ground truth ({ground_truth_reason(log)}); split {rec.split!r}: {use}"
            )
        on_map = frames_on_map(gt, geomap)
        on_map = on_map[(on_map >= start) & (on_map < stop)]
        if not len(on_map):
            west, south, east, north = geomap.bounds_utm
            xy = gt[start:stop, :2][np.isfinite(gt[start:stop]).all(axis=1)]
            track = (f"; track E {xy[:, 0].min():.0f}–{xy[:, 0].max():.0f}, N {xy[:, 1].min():.0f}–{xy[:, 1].max():.0f}"
                     if len(xy) else "")
            raise DatasetError(
                f"{self.where(rec, 'map')}: off its map: none of its ground-truth poses in frames {start}:{stop} lies "
                f"on valid pixels of map {rec.map!r} (map E {west:.0f}–{east:.0f}, N {south:.0f}–{north:.0f} in "
                f"EPSG:{geomap.epsg}{track})"
            )
        return on_map


def ground_truth_reason(log: Any) -> str:
    """Why a log has no ground truth, naming the topic or the source-config field (from its metadata)."""
    meta = getattr(log, "metadata", {}) or {}
    missing = dict(meta.get("missing_topics", {}))
    if "ground_truth" in missing:
        return f"topic {missing['ground_truth']!r} (source config topics.ground_truth) is not in the bag"
    topic = dict(meta.get("topics", {})).get("ground_truth")
    if topic:
        return f"no pose on topic {topic!r} (source config topics.ground_truth) lies within interp_tolerance_s of a frame"
    if "topics" in meta or "format" in meta:
        return "the source config sets no topics.ground_truth"
    return "the recording has no ground-truth stream"


def frames_on_map(gt_poses_utm: np.ndarray, geomap: Any) -> np.ndarray:
    """Indices of the rows of (N, 3) UTM ground-truth poses (NaN rows: unknown) on valid pixels of `geomap`."""
    gt = np.asarray(gt_poses_utm, dtype=np.float64)
    known = np.isfinite(gt).all(axis=1)
    cr = np.floor(geomap.utm_to_pixel(np.where(known[:, None], gt[:, :2], 0.0))).astype(np.int64)
    return np.flatnonzero(known & geomap.valid_at(cr))


def _resolve(root: Path, text: str) -> Path:
    path = Path(os.path.expanduser(text))
    return path if path.is_absolute() else root / path


def _format_validation(path: Path, err: ValidationError, data: Any) -> str:
    lines = []
    for e in err.errors():
        loc = list(e["loc"])
        where = str(path)
        if len(loc) >= 2 and loc[0] == "recordings" and isinstance(loc[1], int):
            try:
                name = data["recordings"][loc[1]].get("name")
            except (KeyError, IndexError, TypeError, AttributeError):
                name = None
            where += f": recording {name!r}" if name else f": recordings[{loc[1]}]"
            loc = loc[2:]
        key = ".".join(str(p) for p in loc)
        if e["type"] == "extra_forbidden":
            lines.append(f"{where}: unknown field '{key}'")
        elif e["type"] == "missing":
            lines.append(f"{where}: missing field '{key}'")
        else:
            lines.append(f"{where}: field '{key}': {e['msg']}")
    return "\n".join(lines)


def problems(dataset: Dataset) -> list[str]:
    """What is wrong with a parsed manifest without opening any file's contents: duplicate names,
    unknown map keys, missing files (each message names the manifest, the recording and the field)."""
    out = []
    seen: set[str] = set()
    for rec in dataset.spec.recordings:
        if rec.name in seen:
            out.append(f"{dataset.where(rec, 'name')}: the name is used twice")
        seen.add(rec.name)
        if rec.map not in dataset.spec.maps:
            out.append(
                f"{dataset.where(rec, 'map')}: no map {rec.map!r} in 'maps' (known: {', '.join(dataset.spec.maps) or 'none'})"
            )
        path = dataset.recording_path(rec)
        if not path.exists():
            out.append(f"{dataset.where(rec, 'path')}: {path} not found")
        if isinstance(rec.source, str) and rec.source.endswith((".yaml", ".yml")):
            source = _resolve(dataset.root, rec.source)
            if not source.is_file():
                out.append(f"{dataset.where(rec, 'source')}: {source} not found")
    for key, spec in dataset.spec.maps.items():
        path = _resolve(dataset.root, spec.path)
        if not path.is_file():
            out.append(f"{dataset.path}: map {key!r}, field 'path': {path} not found")
    if not dataset.spec.recordings:
        out.append(f"{dataset.path}: 'recordings' is empty")
    return out


def manifest_file(path: Path | str) -> Path:
    """The manifest file a dataset path names: the `dataset.yaml` itself, or the one in a folder.

    One rule for reading a dataset (`load_dataset`) and for writing one (`init_dataset`): a name ending
    in `.yaml` or `.yml` is the manifest; anything else, or an existing folder, is the folder holding
    `dataset.yaml`. The rule goes by the name, so a folder that does not exist yet can be written to.

    Args:
        path: a manifest file or the folder holding it.

    Returns:
        `path` for a `.yaml`/`.yml` name that is not an existing folder, else `path / DATASET_NAME`.
    """
    path = Path(path)
    if path.is_dir() or path.suffix not in (".yaml", ".yml"):
        return path / DATASET_NAME
    return path


def load_dataset(path: Path | str, *, check_files: bool = True) -> Dataset:
    """Read and validate a `dataset.yaml` (or the one in a folder): schema, names, map keys, files.

    Args:
        path: the manifest or its folder (`manifest_file`).
        check_files: raise on any of `problems` (missing files, unknown map keys, duplicate names);
            False: return the parsed manifest anyway (a checker reports them one by one).

    Raises:
        DatasetError: no manifest there, invalid YAML or schema, or (with `check_files`) any of
            `problems` (all of them in one message, one per line).
    """
    given, path = Path(path), manifest_file(path)
    if given.is_file() and path != given:
        raise DatasetError(f"{given}: a dataset is a manifest named *.yaml or *.yml, or the folder holding "
                           f"{DATASET_NAME}")
    if not path.is_file():
        hint = ""
        if (path.parent / "manifest.yaml").is_file():
            hint = " (this folder has an older world's manifest.yaml: regenerate it with `bevpf world generate`)"
        raise DatasetError(f"{path}: no dataset manifest there{hint}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DatasetError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a mapping with 'name', 'maps' and 'recordings'")
    if data.get("format_version", FORMAT_VERSION) != FORMAT_VERSION:
        raise DatasetError(f"{path}: format_version {data.get('format_version')!r}, this code reads {FORMAT_VERSION}")
    try:
        spec = DatasetSpec.model_validate(data)
    except ValidationError as err:
        raise DatasetError(_format_validation(path, err, data)) from None
    dataset = Dataset(spec, path.resolve())
    found = problems(dataset) if check_files else []
    if found:
        raise DatasetError("\n".join(found))
    return dataset

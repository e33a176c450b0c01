"""Check a dataset manifest: open every recording with its source config and say what it holds.

`check_dataset` is what `bevpf dataset check` prints. Per recording it reports the frames that pair
(and, of those, the ones its frame / time range selects), the share of frames with ground truth, the
share of ground-truth poses on valid pixels of its map, the camera intrinsics and image size, the
share of valid depth on a few sampled frames, the time span and the path length. Every recording is
checked, whatever happened to the others: a recording that does not open, lacks ground truth or lies
off its map is *unusable* and its problems name the manifest, the recording and the field or topic
at fault; what is merely odd is a warning. `draw_tracks` and `draw_contact_sheet` draw the report
(matplotlib is imported inside them, through its Agg canvas, never at module level).

Usage::

    dataset, static = load_dataset_for_check("my_farm/dataset.yaml")   # or load_dataset(...)
    report = check_dataset(dataset, sources_dir, static_problems=static)
    print(format_report(report))
    draw_tracks(report, "check/tracks.png")
    draw_contact_sheet(report, "check/contact_sheet.png")
    sys.exit(0 if report.usable else 1)

Convention:
    Shares are fractions in [0, 1] of the frames in the recording's range. A pose is on its map when
    its pixel `(col, row) = map.utm_to_pixel(xy)` lies inside the raster and `map.valid` is True
    there. Path lengths are planar (`loginfo.path_length_m`) over the ground truth where the
    recording has some, else over the odometry. Depth is valid where finite and > 0.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bevpf_core.data.dataset import (
    Dataset,
    DatasetError,
    RecordingSpec,
    ground_truth_reason,
    load_dataset,
    problems,
)
from bevpf_core.data.frame import Log
from bevpf_core.data.loginfo import log_info, path_length_m
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geo.utm import is_utm_epsg, utm_zone_name

__all__ = [
    "CameraSummary",
    "DatasetReport",
    "GT_COVERAGE_WARN",
    "INSIDE_MAP_WARN",
    "MapReport",
    "RecordingReport",
    "SAMPLE_FRAMES",
    "SampleFrame",
    "check_dataset",
    "draw_contact_sheet",
    "draw_tracks",
    "format_report",
    "load_dataset_for_check",
    "report_to_dict",
]

SAMPLE_FRAMES = 3
"""Frames decoded per recording by default (evenly spread over its range)."""
GT_COVERAGE_WARN = 0.95
"""Below this share of frames with ground truth, a recording gets a warning."""
INSIDE_MAP_WARN = 0.5
"""Below this share of ground-truth poses on the map, a recording gets a warning (none at all: unusable)."""
DEPTH_VALID_WARN = 0.1
"""Below this mean share of valid depth pixels on the sampled frames, a recording gets a warning."""
_TRACK_MAX_POINTS = 2000
_THUMB_MAX_PX = 240
_MAP_MAX_PX = 1600
_READ_ERRORS = (ValueError, OSError, KeyError, IndexError)


# ---------------------------------------------------------------------------------------- reports


@dataclass(frozen=True)
class CameraSummary:
    """The intrinsics of a recording's first frame in range.

    Attributes:
        fx_px, fy_px, cx_px, cy_px: focal lengths and principal point, pixels.
        varies: K differs between frames of the range (e.g. several camera_info messages).
        image_hw: (height, width) of the RGB images in pixels, from the sampled frames; None when no
            frame was decoded.
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    varies: bool
    image_hw: tuple[int, int] | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "fx_px": self.fx_px,
            "fy_px": self.fy_px,
            "cx_px": self.cx_px,
            "cy_px": self.cy_px,
            "varies": self.varies,
            "image_hw": list(self.image_hw) if self.image_hw else None,
        }


@dataclass(frozen=True)
class SampleFrame:
    """A decoded sample frame, shrunk for the contact sheet (not written to JSON).

    Attributes:
        index: the frame's index in its log.
        rgb: (h, w, 3) uint8 thumbnail, longest side ≤ 240 px.
        depth_m: (h, w) float32 thumbnail in metres, 0 = invalid (nearest-neighbour shrunk).
        depth_valid: share of valid pixels in the full-size depth image.
        image_hw: (height, width) of the full-size RGB image, pixels.
        K: (3, 3) float64 intrinsics of the frame.
    """

    index: int
    rgb: np.ndarray
    depth_m: np.ndarray
    depth_valid: float
    image_hw: tuple[int, int]
    K: np.ndarray


@dataclass
class RecordingReport:
    """What checking one recording found. Fields that could not be measured are None.

    Attributes:
        name, split, map, path: from the manifest (`path` resolved).
        source: the source config as the manifest names it ("inline" for an inline config).
        kind: the recording's format ("ros2-mcap", "ros1", "tartandrive_scene", …).
        problems: what makes it unusable (each message names the manifest, the recording and the
            field or topic); empty when usable.
        warnings: what is odd but does not stop training or evaluation.
        frames: frames of the opened log (RGB paired with depth and odometry).
        frame_range: [start, stop) selected by `frames` / `time_range_s`.
        frames_used: `stop − start`.
        counts: the reader's pairing counts (RGB images, frames dropped without depth / odometry, …).
        gt_coverage: share of the frames in range with a ground-truth pose.
        inside_map: share of those ground-truth poses on valid pixels of the map.
        camera: intrinsics and image size.
        depth_valid: mean share of valid depth pixels on the sampled frames.
        start_time_s, duration_s: the first frame's stamp in range and the span to the last, seconds
            (for a recording that did not open: the bag's, from `log_info`).
        path_length_m: planar path length, metres, of `path_from` ("ground_truth" or "odometry").
        samples: the decoded sample frames (for `draw_contact_sheet`; not in JSON).
        track_utm: (M, 2) float64 ground-truth positions in range, thinned to ≤ 2000 (for
            `draw_tracks`; not in JSON); None without ground truth.
    """

    name: str
    split: str
    map: str
    path: str
    source: str
    kind: str | None = None
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    frames: int | None = None
    frame_range: tuple[int, int] | None = None
    frames_used: int | None = None
    counts: dict[str, int] = field(default_factory=dict)
    gt_coverage: float | None = None
    inside_map: float | None = None
    camera: CameraSummary | None = None
    depth_valid: float | None = None
    start_time_s: float | None = None
    duration_s: float | None = None
    path_length_m: float | None = None
    path_from: str | None = None
    samples: list[SampleFrame] = field(default_factory=list, repr=False)
    track_utm: np.ndarray | None = field(default=None, repr=False)

    @property
    def usable(self) -> bool:
        """No problem was found."""
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data (without the sample images and the track)."""
        return {
            "name": self.name,
            "split": self.split,
            "map": self.map,
            "path": self.path,
            "source": self.source,
            "kind": self.kind,
            "usable": self.usable,
            "problems": list(self.problems),
            "warnings": list(self.warnings),
            "frames": self.frames,
            "frame_range": list(self.frame_range) if self.frame_range else None,
            "frames_used": self.frames_used,
            "counts": {k: int(v) for k, v in self.counts.items()},
            "gt_coverage": self.gt_coverage,
            "inside_map": self.inside_map,
            "camera": self.camera.to_dict() if self.camera else None,
            "depth_valid": self.depth_valid,
            "start_time_s": self.start_time_s,
            "duration_s": self.duration_s,
            "path_length_m": self.path_length_m,
            "path_from": self.path_from,
            "sample_frames": [s.index for s in self.samples],
        }


@dataclass
class MapReport:
    """One map of the manifest.

    Attributes:
        key, path: from the manifest (`path` resolved).
        epsg: the UTM zone it was reprojected to; None when it did not open.
        shape_hw: (height, width) pixels of the UTM raster.
        res_m_per_px: pixel side, metres.
        bounds_utm: (west, south, east, north) metres.
        valid_share: share of valid pixels.
        error: why it did not open, or None.
    """

    key: str
    path: str
    epsg: int | None = None
    shape_hw: tuple[int, int] | None = None
    res_m_per_px: float | None = None
    bounds_utm: tuple[float, float, float, float] | None = None
    valid_share: float | None = None
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "path": self.path,
            "epsg": self.epsg,
            "zone": utm_zone_name(self.epsg) if is_utm_epsg(self.epsg) else None,
            "shape_hw": list(self.shape_hw) if self.shape_hw else None,
            "res_m_per_px": self.res_m_per_px,
            "bounds_utm": list(self.bounds_utm) if self.bounds_utm else None,
            "valid_share": self.valid_share,
            "error": self.error,
        }


@dataclass
class DatasetReport:
    """What checking a dataset found.

    Attributes:
        manifest: the manifest file.
        name: the dataset's name.
        maps: every map of the manifest.
        recordings: every checked recording, in manifest order.
        problems: dataset-level problems (maps that do not open, maps in different UTM zones,
            manifest problems that concern no single recording).
        warnings: dataset-level warnings (e.g. a conventional split without recordings).
    """

    manifest: str
    name: str
    maps: list[MapReport] = field(default_factory=list)
    recordings: list[RecordingReport] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def usable(self) -> bool:
        """No dataset-level problem and every recording usable."""
        return not self.problems and all(r.usable for r in self.recordings)

    def unusable(self) -> list[RecordingReport]:
        """The recordings with problems."""
        return [r for r in self.recordings if not r.usable]

    def splits(self) -> list[str]:
        """The splits of the checked recordings, in first-appearance order."""
        return list(dict.fromkeys(r.split for r in self.recordings))


def report_to_dict(report: DatasetReport) -> dict[str, Any]:
    """The report as plain JSON-ready data (what `check.json` holds)."""
    return {
        "manifest": report.manifest,
        "name": report.name,
        "usable": report.usable,
        "problems": list(report.problems),
        "warnings": list(report.warnings),
        "maps": [m.to_dict() for m in report.maps],
        "recordings": [r.to_dict() for r in report.recordings],
        "summary": {
            "recordings": len(report.recordings),
            "usable": sum(r.usable for r in report.recordings),
            "unusable": [r.name for r in report.unusable()],
        },
    }


# ----------------------------------------------------------------------------------------- loading


def load_dataset_for_check(path: Path | str) -> tuple[Dataset, list[str]]:
    """Read a manifest like `load_dataset`, but keep going past missing files and unknown map keys.

    `load_dataset` stops at the manifest's `problems` (all in one error); a check should still open
    the recordings that are fine and report each bad one where it belongs, so here those problems
    are returned instead (pass them to `check_dataset` as `static_problems`).

    Returns:
        The dataset and `problems(dataset)` (empty for a manifest `load_dataset` accepts).

    Raises:
        DatasetError: no manifest there, not YAML, wrong format version or schema (as `load_dataset`).
    """
    dataset = load_dataset(path, check_files=False)
    return dataset, problems(dataset)


# ----------------------------------------------------------------------------------------- checking


def check_dataset(
    dataset: Dataset,
    sources_dir: Path | None,
    *,
    sample_frames: int = SAMPLE_FRAMES,
    splits: Sequence[str] | None = None,
    names: Sequence[str] | None = None,
    static_problems: Sequence[str] | None = None,
    progress: Callable[[Iterable[RecordingSpec]], Iterable[RecordingSpec]] | None = None,
) -> DatasetReport:
    """Open every selected recording with its source config and report what it holds.

    Never stops at a bad recording: each one's errors become its `problems`, and the next is checked.

    Args:
        dataset: the loaded manifest (`load_dataset` or `load_dataset_for_check`).
        sources_dir: the folder of named source configs (the app's `configs/sources/`).
        sample_frames: frames decoded per recording (depth validity, image size, contact sheet); ≥ 1.
        splits, names: narrow the recordings as `Dataset.select` does (default: all).
        static_problems: the manifest's `problems` (default: computed here, `problems(dataset)`);
            each is filed under its recording (which is then not opened when its path or source is
            at fault) or, naming no recording, under the dataset.
        progress: wraps the iteration over recordings (e.g. `tqdm`); None: no progress display.

    Returns:
        The report; `report.usable` is False when any recording or the dataset has a problem.

    Raises:
        DatasetError: `splits` / `names` select nothing or name what the manifest lacks.
        ValueError: `sample_frames` < 1.
    """
    if sample_frames < 1:
        raise ValueError(f"sample_frames must be at least 1, got {sample_frames}")
    selected = dataset.select(splits, names) if (splits or names) else dataset.recordings
    static = list(static_problems) if static_problems is not None else problems(dataset)
    report = DatasetReport(manifest=str(dataset.path), name=dataset.name)
    maps = _check_maps(dataset, report)
    claimed: set[str] = set()
    iterate = progress(selected) if progress is not None else selected
    for rec in iterate:
        own = [p for p in static if p.startswith(dataset.where(rec) + ",")]
        claimed.update(own)
        report.recordings.append(_check_recording(dataset, rec, sources_dir, maps, sample_frames, own))
    about_a_recording = f"{dataset.path}: recording "
    report.problems.extend(p for p in static if p not in claimed and not p.startswith(about_a_recording))
    report.warnings.extend(_split_warnings(dataset, selected, splits))
    return report


def _check_maps(dataset: Dataset, report: DatasetReport) -> dict[str, GeoMap]:
    """Open every map the manifest names; record each in `report.maps`, and in its problems the maps
    that do not open and a clash of UTM zones between the maps some recording uses."""
    opened: dict[str, GeoMap] = {}
    for key in dataset.spec.maps:
        path = dataset.map_path(key)
        entry = MapReport(key=key, path=os.path.normpath(path))
        report.maps.append(entry)
        if not path.is_file():
            entry.error = f"{path} not found"
            continue  # `problems` (static) says so, naming the manifest and the field
        try:
            geomap = GeoMap.open(path)
        except (ValueError, OSError) as exc:
            entry.error = str(exc)
            report.problems.append(f"{dataset.path}: map {key!r}, field 'path' ({path}): {exc}")
            continue
        opened[key] = geomap
        entry.epsg = int(geomap.epsg)
        entry.shape_hw = (int(geomap.shape[0]), int(geomap.shape[1]))
        entry.res_m_per_px = float(geomap.res_m_per_px)
        entry.bounds_utm = tuple(float(v) for v in geomap.bounds_utm)
        entry.valid_share = float(geomap.overview(_MAP_MAX_PX)[1].mean())
    used = {r.map for r in dataset.spec.recordings}
    zones = {key: int(m.epsg) for key, m in opened.items() if key in used}
    if len(set(zones.values())) > 1:
        listing = ", ".join(f"{k} → EPSG:{z} (UTM {utm_zone_name(z)})" for k, z in zones.items())
        report.problems.append(
            f"{dataset.path}: field 'maps': the maps lie in different UTM zones ({listing}); a dataset is one area "
            "in one zone: make one dataset per zone (bevpf train takes --data several times)"
        )
    return opened


def _split_warnings(dataset: Dataset, selected: list[RecordingSpec], splits: Sequence[str] | None) -> list[str]:
    if splits:
        return []
    present = {r.split for r in selected}
    out = []
    if "train" not in present:
        out.append(f"{dataset.path}: no recording in split 'train': the dataset cannot train a network alone")
    if not present & {"seen_test", "unseen_test"}:
        out.append(f"{dataset.path}: no recording in split 'seen_test' or 'unseen_test': nothing to evaluate on")
    return out


def _source_label(rec: RecordingSpec) -> str:
    return rec.source if isinstance(rec.source, str) else f"inline ({rec.source.kind})"


def _check_recording(
    dataset: Dataset,
    rec: RecordingSpec,
    sources_dir: Path | None,
    maps: dict[str, GeoMap],
    sample_frames: int,
    static: list[str],
) -> RecordingReport:
    """Check one recording; every error it raises becomes one of its problems."""
    report = RecordingReport(
        name=rec.name,
        split=rec.split,
        map=rec.map,
        path=os.path.normpath(dataset.recording_path(rec)),
        source=_source_label(rec),
        problems=list(static),
    )
    blocking = (dataset.where(rec, "path"), dataset.where(rec, "source"))
    if any(p.startswith(blocking) for p in static):
        return report
    if rec.map in dataset.spec.maps and rec.map not in maps:
        report.problems.append(f"{dataset.where(rec, 'map')}: its map {rec.map!r} did not open (see the maps)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            log = dataset.open_recording(rec, sources_dir)
        except DatasetError as exc:
            report.problems.append(str(exc))
            _summarise_unopened(report, dataset, rec, sources_dir)
        else:
            try:
                _inspect(report, dataset, rec, log, maps.get(rec.map), sample_frames)
            except DatasetError as exc:
                report.problems.append(str(exc))
            except _READ_ERRORS as exc:
                report.problems.append(f"{dataset.where(rec)} ({report.path}): {exc}")
            finally:
                close = getattr(log, "close", None)
                if callable(close):
                    close()
    seen = set(report.warnings)
    for w in caught:
        text = f"{dataset.where(rec)}: {w.message}"
        if issubclass(w.category, UserWarning) and text not in seen:
            seen.add(text)
            report.warnings.append(text)
    return report


def _summarise_unopened(report: RecordingReport, dataset: Dataset, rec: RecordingSpec, sources_dir: Path | None) -> None:
    """For a bag that does not open as frames (no camera, missing topic): its span and path lengths,
    from `log_info`, so the report still says what the recording is."""
    try:
        source = dataset.source_config(rec, sources_dir)
        info = log_info(dataset.recording_path(rec), source)
    except (DatasetError, *_READ_ERRORS):
        return
    report.kind = info.kind
    report.start_time_s = info.start_time_s
    report.duration_s = info.duration_s
    report.counts = dict(info.frame_counts)
    report.frames = info.frames
    lengths = {p.role: p.length_m for p in info.paths if p.role in ("ground_truth", "odometry")}
    for role in ("ground_truth", "odometry"):
        if role in lengths:
            report.path_length_m, report.path_from = lengths[role], role
            break


def _inspect(
    report: RecordingReport,
    dataset: Dataset,
    rec: RecordingSpec,
    log: Log,
    geomap: GeoMap | None,
    sample_frames: int,
) -> None:
    """Fill the report from an opened log."""
    meta = log.metadata
    report.kind = str(meta.get("format") or meta.get("kind") or "") or None
    report.frames = len(log)
    report.counts = {k: int(v) for k, v in dict(meta.get("counts", {})).items()}
    start, stop = dataset.frame_range(rec, log)
    report.frame_range, report.frames_used = (start, stop), stop - start
    stamps = np.asarray(log.timestamps_s, dtype=np.float64)[start:stop]
    report.start_time_s, report.duration_s = float(stamps[0]), float(stamps[-1] - stamps[0])

    gt = _ground_truth(log, start, stop)
    covered = np.isfinite(gt).all(axis=1)
    report.gt_coverage = float(covered.mean())
    _judge_ground_truth(report, dataset, rec, log, covered)
    if covered.any():
        xy = gt[covered, :2]
        report.track_utm = xy[:: max(1, math.ceil(len(xy) / _TRACK_MAX_POINTS))].copy()
        report.path_length_m, report.path_from = path_length_m(xy), "ground_truth"
        if geomap is not None:
            _judge_zone(report, dataset, rec, meta, geomap)
            report.inside_map = _inside_share(geomap, xy)
            _judge_inside(report, dataset, rec, geomap, xy)
    else:
        odom = _odometry(log, start, stop)
        if odom is not None:
            report.path_length_m, report.path_from = path_length_m(odom[:, :2]), "odometry"

    indices = _sample_indices(start, stop, sample_frames)
    report.samples = [_sample(log, i) for i in indices]
    report.depth_valid = float(np.mean([s.depth_valid for s in report.samples]))
    report.camera = _camera(log, start, stop, report.samples[0])
    _judge_depth(report, dataset, rec, meta)


def _ground_truth(log: Log, start: int, stop: int) -> np.ndarray:
    """(stop − start, 3) ground-truth UTM poses, NaN rows where unknown; read from the log's arrays
    when it has them (`BagLog`, TartanDrive logs), else decoded frame by frame."""
    if hasattr(log, "gt_poses_utm"):
        gt = log.gt_poses_utm
        if gt is None:
            return np.full((stop - start, 3), np.nan)
        return np.asarray(gt, dtype=np.float64)[start:stop]
    rows = []
    for i in range(start, stop):
        pose = log[i].gt_pose_utm
        rows.append(np.full(3, np.nan) if pose is None else np.asarray(pose, dtype=np.float64))
    return np.stack(rows) if rows else np.zeros((0, 3))


def _odometry(log: Log, start: int, stop: int) -> np.ndarray | None:
    poses = getattr(log, "odom_poses", None)
    if poses is not None:
        return np.asarray(poses, dtype=np.float64)[start:stop]
    return np.stack([np.asarray(log[i].odom_pose, dtype=np.float64) for i in range(start, stop)])


def _judge_ground_truth(
    report: RecordingReport, dataset: Dataset, rec: RecordingSpec, log: Log, covered: np.ndarray
) -> None:
    n, k = int(covered.size), int(covered.sum())
    if k == 0:
        reason = ground_truth_reason(log)
        if rec.split == "train":
            use = "split 'train' needs ground truth to train on"
        else:
            use = f"unusable for evaluation in split {rec.split!r} (the trajectory error needs ground truth)"
        report.problems.append(f"{dataset.where(rec, 'split')}: no ground truth in its {n} frames: {reason}; {use}")
    elif k / n < GT_COVERAGE_WARN:
        report.warnings.append(
            f"{dataset.where(rec)}: only {k} of {n} frames ({100 * k / n:.0f} %) have ground truth"
        )


def _judge_zone(report: RecordingReport, dataset: Dataset, rec: RecordingSpec, meta: dict, geomap: GeoMap) -> None:
    epsg = meta.get("utm_epsg")
    if epsg is not None and int(epsg) != int(geomap.epsg):
        report.problems.append(
            f"{dataset.where(rec, 'map')}: the recording is in EPSG:{int(epsg)} (its sidecar's utm_epsg) but map "
            f"{rec.map!r} is in EPSG:{int(geomap.epsg)}; ground truth must be in the zone of its map"
        )


def _inside_share(geomap: GeoMap, xy_utm: np.ndarray) -> float:
    """Share of (N, 2) UTM positions on valid pixels of the map."""
    cr = np.floor(geomap.utm_to_pixel(xy_utm)).astype(np.int64)
    return float(geomap.valid_at(cr).mean()) if len(cr) else 0.0


def _judge_inside(report: RecordingReport, dataset: Dataset, rec: RecordingSpec, geomap: GeoMap, xy: np.ndarray) -> None:
    share = report.inside_map or 0.0
    if share == 0.0:
        west, south, east, north = geomap.bounds_utm
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        report.problems.append(
            f"{dataset.where(rec, 'map')}: off its map: none of its {len(xy)} ground-truth poses lies on valid pixels "
            f"of map {rec.map!r} (map E {west:.0f}–{east:.0f}, N {south:.0f}–{north:.0f} in EPSG:{geomap.epsg}; "
            f"track E {lo[0]:.0f}–{hi[0]:.0f}, N {lo[1]:.0f}–{hi[1]:.0f})"
        )
    elif share < INSIDE_MAP_WARN:
        report.warnings.append(
            f"{dataset.where(rec, 'map')}: only {100 * share:.0f} % of its ground-truth poses lie on valid pixels "
            f"of map {rec.map!r}"
        )


def _sample_indices(start: int, stop: int, count: int) -> list[int]:
    """Up to `count` distinct frame indices spread evenly over [start, stop)."""
    return sorted({int(round(v)) for v in np.linspace(start, stop - 1, min(count, stop - start))})


def _shrink(image: np.ndarray, interpolation: int) -> np.ndarray:
    h, w = image.shape[:2]
    scale = min(1.0, _THUMB_MAX_PX / max(h, w))
    if scale >= 1.0:
        return image.copy()
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=interpolation)


def _sample(log: Log, index: int) -> SampleFrame:
    frame = log[index]
    depth = np.asarray(frame.depth_m, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    clean = np.where(valid, depth, 0.0).astype(np.float32)
    return SampleFrame(
        index=index,
        rgb=_shrink(np.asarray(frame.rgb, dtype=np.uint8), cv2.INTER_AREA),
        depth_m=_shrink(clean, cv2.INTER_NEAREST),
        depth_valid=float(valid.mean()) if valid.size else 0.0,
        image_hw=(int(frame.rgb.shape[0]), int(frame.rgb.shape[1])),
        K=np.asarray(frame.K, dtype=np.float64).copy(),
    )


def _camera(log: Log, start: int, stop: int, first: SampleFrame) -> CameraSummary:
    """The intrinsics of the range's first frame (`first`, its sample), and whether they vary over it."""
    K_all = getattr(log, "K", None)
    K_range = np.asarray(K_all, dtype=np.float64)[start:stop] if np.ndim(K_all) == 3 else first.K[None]
    K = first.K
    varies = bool(np.abs(K_range - K).max() > 1e-9)
    return CameraSummary(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), varies, first.image_hw)


def _judge_depth(report: RecordingReport, dataset: Dataset, rec: RecordingSpec, meta: dict) -> None:
    cam = report.camera
    if cam is not None:
        if not (cam.fx_px > 0 and cam.fy_px > 0):
            report.problems.append(f"{dataset.where(rec)}: camera intrinsics K have fx={cam.fx_px}, fy={cam.fy_px}")
        elif cam.image_hw and not (0 <= cam.cx_px <= cam.image_hw[1] and 0 <= cam.cy_px <= cam.image_hw[0]):
            report.warnings.append(
                f"{dataset.where(rec)}: principal point ({cam.cx_px:.1f}, {cam.cy_px:.1f}) lies outside the "
                f"{cam.image_hw[1]}×{cam.image_hw[0]} image"
            )
    topic = dict(meta.get("topics", {})).get("depth", "depth")
    share = report.depth_valid
    if share is None:
        return
    if meta.get("has_depth") is False:
        report.problems.append(f"{dataset.where(rec)}: no depth (topic {topic!r}): the BEV lift needs it")
    elif share == 0.0:
        report.problems.append(
            f"{dataset.where(rec)}: no valid depth pixel in its {len(report.samples)} sampled frames (topic {topic!r})"
        )
    elif share < DEPTH_VALID_WARN:
        report.warnings.append(
            f"{dataset.where(rec)}: only {100 * share:.0f} % of depth pixels are valid on the sampled frames "
            f"(topic {topic!r})"
        )


# ------------------------------------------------------------------------------------------ the text


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.0f}%"


def _num(value: float | int | None, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def _recording_row(r: RecordingReport) -> list[str]:
    cam = r.camera
    k = f"{cam.fx_px:.1f} {cam.fy_px:.1f} {cam.cx_px:.1f} {cam.cy_px:.1f}{'*' if cam.varies else ''}" if cam else "–"
    size = f"{cam.image_hw[1]}×{cam.image_hw[0]}" if cam and cam.image_hw else "–"
    status = "ok" if r.usable else "UNUSABLE"
    if r.usable and r.warnings:
        status = "ok (warn)"
    return [
        r.name,
        r.split,
        r.map,
        status,
        _num(r.frames, "d"),
        _num(r.frames_used, "d"),
        _pct(r.gt_coverage),
        _pct(r.inside_map),
        k,
        size,
        _pct(r.depth_valid),
        _num(r.duration_s, ".1f") + (" s" if r.duration_s is not None else ""),
        _num(r.path_length_m, ".1f") + (" m" if r.path_length_m is not None else ""),
    ]


_HEADER = ["recording", "split", "map", "status", "frames", "used", "GT", "on map", "K (fx fy cx cy)", "image",
           "depth", "span", "length"]
_RIGHT = {4, 5, 6, 7, 10, 11, 12}


def _table(rows: list[list[str]]) -> list[str]:
    widths = [max(len(row[c]) for row in rows) for c in range(len(rows[0]))]
    lines = []
    for row in rows:
        cells = [cell.rjust(w) if c in _RIGHT else cell.ljust(w) for c, (cell, w) in enumerate(zip(row, widths))]
        lines.append("  " + "  ".join(cells).rstrip())
    return lines


def _map_line(m: MapReport) -> str:
    if m.epsg is None:
        return f"  {m.key}: DID NOT OPEN ({m.error})  {m.path}"
    h, w = m.shape_hw or (0, 0)
    return (
        f"  {m.key}: EPSG:{m.epsg} (UTM {utm_zone_name(m.epsg)}), {w}×{h} px at {m.res_m_per_px:.2f} m/px, "
        f"{_pct(m.valid_share)} valid  {m.path}"
    )


def _indent(message: str) -> str:
    return message.replace("\n", "\n      ")


def format_report(report: DatasetReport) -> str:
    """The report as text: the maps, one table row per recording, then every problem and warning.

    GT is the share of frames with ground truth, "on map" the share of those on valid map pixels,
    depth the mean valid share on the sampled frames; a `*` after K marks intrinsics that vary.
    """
    lines = [f"dataset '{report.name}'  ({report.manifest})", "maps:"]
    lines += [_map_line(m) for m in report.maps] or ["  (none)"]
    lines.append("recordings:")
    if report.recordings:
        lines += _table([_HEADER] + [_recording_row(r) for r in report.recordings])
    else:
        lines.append("  (none)")
    problems = report.problems + [p for r in report.recordings for p in r.problems]
    warns = report.warnings + [w for r in report.recordings for w in r.warnings]
    if problems:
        lines.append("problems:")
        lines += [f"  ✗ {_indent(p)}" for p in problems]
    if warns:
        lines.append("warnings:")
        lines += [f"  ! {_indent(w)}" for w in warns]
    bad = report.unusable()
    n = len(report.recordings)
    summary = f"summary: {n - len(bad)} of {n} recordings usable"
    if bad:
        summary += f"; unusable: {', '.join(r.name for r in bad)}"
    if report.problems:
        summary += f"; {len(report.problems)} dataset problem(s)"
    lines.append(summary + (" — the dataset is usable" if report.usable else " — the dataset is NOT usable"))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ drawing


def _split_colours(splits: Sequence[str]) -> dict[str, str]:
    """The world contact sheet's colours for the conventional splits, tab10 for the others."""
    from matplotlib import colormaps

    conventional = {"train": "#1f77b4", "seen_test": "#ff7f0e", "unseen_test": "#d62728"}
    others = [c for c in colormaps["tab10"].colors[3:]]
    colours: dict[str, str] = {}
    k = 0
    for split in splits:
        if split in conventional:
            colours[split] = conventional[split]
        else:
            r, g, b = others[k % len(others)]
            colours[split] = f"#{int(255 * r):02x}{int(255 * g):02x}{int(255 * b):02x}"
            k += 1
    return colours


def _map_backdrop(geomap: GeoMap) -> np.ndarray:
    """The map's image, shrunk to ≤ 1600 px (read from its overviews), invalid pixels light grey."""
    image, valid, _ = geomap.overview(2 * _MAP_MAX_PX)
    image[~valid] = (220, 220, 220)
    scale = min(1.0, _MAP_MAX_PX / max(image.shape[:2]))
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else image


def draw_tracks(report: DatasetReport, out_png: Path | str, *, maps: dict[str, GeoMap] | None = None) -> Path:
    """Draw every ground-truth track on its map, coloured by split (one subplot per map), as one PNG.

    Tracks are drawn in metres from each map's south-west corner; unusable recordings are dashed,
    a circle marks each start. Maps are reopened from `report.maps` (reprojections are cached)
    unless given.

    Args:
        report: a `check_dataset` report.
        out_png: the PNG to write (its folder is created).
        maps: already opened maps by key.

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    keys = [m.key for m in report.maps if any(r.map == m.key for r in report.recordings)] or [
        m.key for m in report.maps
    ]
    entries = {m.key: m for m in report.maps}
    colours = _split_colours(report.splits())
    cols = min(len(keys), 3) or 1
    rows = max(1, math.ceil(len(keys) / cols))
    fig = Figure(figsize=(7.5 * cols, 7.0 * rows), dpi=100)
    FigureCanvasAgg(fig)
    for k, key in enumerate(keys or [None]):
        ax = fig.add_subplot(rows, cols, k + 1)
        if key is None:
            ax.text(0.5, 0.5, "the manifest names no map", ha="center", va="center", transform=ax.transAxes)
            continue
        geomap = (maps or {}).get(key) or _reopen(entries[key])
        _draw_map_tracks(ax, key, geomap, entries[key], [r for r in report.recordings if r.map == key], colours)
    fig.suptitle(f"dataset '{report.name}': ground-truth tracks by split", fontsize=12)
    fig.tight_layout()
    path = Path(out_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def _reopen(entry: MapReport) -> GeoMap | None:
    if entry.epsg is None:
        return None
    try:
        return GeoMap.open(entry.path)
    except (ValueError, OSError):
        return None


def _draw_map_tracks(
    ax: Any, key: str, geomap: GeoMap | None, entry: MapReport, recs: list[RecordingReport], colours: dict[str, str]
) -> None:
    if geomap is None:
        ax.text(0.5, 0.5, f"map {key!r} did not open:\n{entry.error}", ha="center", va="center", wrap=True,
                transform=ax.transAxes, fontsize=9)
        ax.set_title(f"map '{key}'")
        return
    west, south, east, north = geomap.bounds_utm
    ax.imshow(_map_backdrop(geomap), extent=(0, east - west, 0, north - south), origin="upper",
              interpolation="bilinear")
    off = []
    for r in recs:
        if r.track_utm is None or len(r.track_utm) == 0:
            off.append(f"{r.name} (no ground truth)")
            continue
        xy = r.track_utm - (west, south)
        style = "-" if r.usable else "--"
        ax.plot(xy[:, 0], xy[:, 1], style, color=colours[r.split], lw=2.0, alpha=0.95)
        ax.plot(*xy[0], "o", color=colours[r.split], ms=6, mec="white")
        ax.annotate(r.name, xy[0], color="white", fontsize=8, xytext=(4, 4), textcoords="offset points")
        if not r.inside_map:
            off.append(f"{r.name} (off the map)")
    for split, colour in colours.items():
        n = sum(r.split == split for r in recs)
        if n:
            ax.plot([], [], color=colour, lw=3, label=f"{split} ({n})")
    if any(not r.usable and r.track_utm is not None for r in recs):
        ax.plot([], [], "--", color="grey", lw=2, label="unusable")
    if recs:
        ax.legend(loc="lower left", fontsize=9, framealpha=0.85)
    ax.set_xlim(0, east - west)
    ax.set_ylim(0, north - south)
    ax.set_xlabel(f"east of {west:.0f} E [m]")
    ax.set_ylabel(f"north of {south:.0f} N [m]")
    title = f"map '{key}' — EPSG:{geomap.epsg} (UTM {utm_zone_name(geomap.epsg)}), {geomap.res_m_per_px:.2f} m/px"
    if off:
        title += "\nnot drawn on it: " + ", ".join(off)
    ax.set_title(title, fontsize=10)


def draw_contact_sheet(report: DatasetReport, out_png: Path | str) -> Path:
    """Draw the sample frames of every recording, RGB above depth, one row per recording, as one PNG.

    Recordings without frames to show (they did not open) are listed under the rows with the start
    of their first problem.

    Args:
        report: a `check_dataset` report (its recordings' `samples`).
        out_png: the PNG to write (its folder is created).

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    shown = [r for r in report.recordings if r.samples]
    missing = [r for r in report.recordings if not r.samples]
    cols = max([len(r.samples) for r in shown] + [1])
    aspect = max([s.rgb.shape[0] / s.rgb.shape[1] for r in shown for s in r.samples] + [0.75])
    panel_w = 2.6
    row_h = 2 * panel_w * aspect + 0.7
    lines = [f"{r.name} ({r.split}): no frames — {_first_problem(r)}" for r in missing]
    if not report.recordings:
        lines = ["the dataset has no recordings"]
    footer_h = 0.2 * len(lines) + (0.3 if lines else 0.0)
    width = panel_w * cols + 1.2
    height = 0.6 + (row_h * len(shown) if shown else 0.8) + footer_h
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    depth_max = max([float(s.depth_m.max()) for r in shown for s in r.samples] + [1.0])
    if shown:
        grid = fig.add_gridspec(2 * len(shown), cols)
        depth_axes, image = [], None
        for row, r in enumerate(shown):
            for c, s in enumerate(r.samples):
                a_rgb = fig.add_subplot(grid[2 * row, c])
                a_rgb.imshow(s.rgb)
                a_rgb.set_title(f"{r.name} ({r.split}) frame {s.index}", fontsize=8)
                a_dep = fig.add_subplot(grid[2 * row + 1, c])
                image = a_dep.imshow(np.where(s.depth_m > 0, s.depth_m, np.nan), cmap="turbo", vmin=0.0,
                                     vmax=depth_max)
                a_dep.set_title(f"depth, {100 * s.depth_valid:.0f}% valid", fontsize=8)
                depth_axes.append(a_dep)
                for a in (a_rgb, a_dep):
                    a.set_xticks([])
                    a.set_yticks([])
        fig.colorbar(image, ax=depth_axes, shrink=0.6, label="depth [m] (white: invalid)")
    if lines:
        fig.get_layout_engine().set(rect=(0, footer_h / height, 1, 1 - footer_h / height))
        fig.text(0.01, 0.01, _shorten_lines(lines, int(14 * width)), fontsize=8, va="bottom", ha="left")
    fig.suptitle(f"dataset '{report.name}': sample frames", fontsize=11)
    path = Path(out_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def _first_problem(r: RecordingReport) -> str:
    """The first line of the first problem, without its manifest / recording prefix."""
    if not r.problems:
        return "no frames"
    text = r.problems[0].split("\n", 1)[0]
    marker = f"recording {r.name!r}"
    text = text.split(marker, 1)[-1] if marker in text else text
    for noise in (f" ({r.path})", f"{r.path}: "):
        text = text.replace(noise, "")
    return text.lstrip(" ,:")


def _shorten_lines(lines: list[str], width: int) -> str:
    import textwrap

    return "\n".join(textwrap.shorten(line, width, placeholder=" …") for line in lines)

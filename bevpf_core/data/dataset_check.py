"""Check a dataset manifest: open every recording with its source config and say what it holds.

`check_dataset` is what `bevpf dataset check` prints. Per recording it reports the frames that pair
(and, of those, the ones its frame / time range selects), the share of frames with ground truth, the
share of ground-truth poses on valid pixels of its map, the camera intrinsics and image size, the
share of valid depth on a few sampled frames, the time span and the path length. Every recording is
checked, whatever happened to the others: a recording that does not open, lacks ground truth or lies
off its map is *unusable* and its problems name the manifest, the recording and the field or topic
at fault; what is merely odd is a warning. The report's types and its text are `dataset_report`
(`format_report`); `dataset_plots` draws it (`draw_tracks`, `draw_contact_sheet`).

Usage::

    dataset, static = load_dataset_for_check("my_farm/dataset.yaml")   # or load_dataset(...)
    report = check_dataset(dataset, sources_dir, static_problems=static)
    print(format_report(report))                                        # dataset_report
    draw_tracks(report, "check/tracks.png")                             # dataset_plots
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
from pathlib import Path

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
from bevpf_core.data.dataset_report import CameraSummary, DatasetReport, MapReport, RecordingReport, SampleFrame
from bevpf_core.data.frame import Log
from bevpf_core.data.loginfo import log_info, path_length_m
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.geo.utm import utm_zone_name

__all__ = [
    "DEPTH_VALID_WARN",
    "GT_COVERAGE_WARN",
    "INSIDE_MAP_WARN",
    "SAMPLE_FRAMES",
    "check_dataset",
    "load_dataset_for_check",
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
_VALID_SHARE_MAX_PX = 1600  # a map's valid share is measured on its overview of this size
_READ_ERRORS = (ValueError, OSError, KeyError, IndexError)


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
        entry.valid_share = float(geomap.overview(_VALID_SHARE_MAX_PX)[1].mean())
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

"""What `bevpf dataset check` found, as data: the report of a dataset, its maps and its recordings.

`dataset_check.check_dataset` fills a `DatasetReport`; `report_to_dict` is its JSON form (what
`check.json` holds), `format_report` its text (what `bevpf dataset check` prints), and
`dataset_plots` draws it.

Usage::

    report = check_dataset(dataset, sources_dir, static_problems=static)
    print(format_report(report))
    Path("check.json").write_text(json.dumps(report_to_dict(report), indent=2))

Convention:
    Shares are fractions in [0, 1] of the frames in the recording's range; fields that could not be
    measured are None (printed as "–"). A report is usable when it has no problem.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bevpf_core.geo.utm import is_utm_epsg, utm_zone_name

__all__ = [
    "CameraSummary",
    "DatasetReport",
    "MapReport",
    "RecordingReport",
    "SampleFrame",
    "format_report",
    "report_to_dict",
]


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

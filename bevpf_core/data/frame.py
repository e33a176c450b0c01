"""The data contract between sources, the filter, training and the console.

A `Frame` is one synchronised onboard observation; a `Log` is a random-access sequence of frames.
Absolute coordinates and timestamps are float64 on the host (docs/conventions.md); the sources and
what each gives are in docs/data_contract.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class GpsFix:
    """A GPS fix converted to UTM.

    Attributes:
        xy_utm: (2,) float64 easting, northing in metres.
        cov_xy_m2: (2, 2) float64 position covariance in m².
        epsg: the UTM zone as an EPSG code (e.g. 32619 for 19N).
    """

    xy_utm: np.ndarray
    cov_xy_m2: np.ndarray
    epsg: int


@dataclass(frozen=True)
class Frame:
    """One onboard observation, with odometry and (where known) ground truth at its timestamp.

    Attributes:
        timestamp_s: float64 seconds (the log's clock).
        rgb: (H, W, 3) uint8, RGB order.
        depth_m: (H, W) float32 metres, 0 = invalid.
        K: (3, 3) float64 camera intrinsics.
        T_robot_camera: (4, 4) float64, maps camera-optical coordinates (z forward, x right,
            y down) into the robot frame (x forward, y left, z up).
        odom_pose: (3,) float64 (x, y, θ) in the odometry frame.
        gt_pose_utm: (3,) float64 (easting, northing, θ) in UTM, or None.
        gps: a GPS fix at (or interpolated to) this timestamp, or None.
        index: position of the frame in its log.
    """

    timestamp_s: float
    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_robot_camera: np.ndarray
    odom_pose: np.ndarray
    gt_pose_utm: np.ndarray | None = None
    gps: GpsFix | None = None
    index: int = 0


@runtime_checkable
class Log(Protocol):
    """Random access to the frames of one recording.

    `log[i]` decodes frame i only; `timestamps_s` holds every frame's stamp (float64, increasing)
    without decoding any image; `metadata` holds what the source knows about the recording
    (map path, UTM zone, split, …).
    """

    timestamps_s: np.ndarray
    metadata: dict[str, Any]

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Frame: ...


@dataclass
class FrameList:
    """A `Log` held in memory (for generated data and tests)."""

    frames: list[Frame]
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def timestamps_s(self) -> np.ndarray:
        return np.array([f.timestamp_s for f in self.frames], dtype=np.float64)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Frame:
        return self.frames[index]


def ground_truth_poses(log: Log) -> np.ndarray | None:
    """(N, 3) float64 ground-truth UTM poses of every frame (NaN rows where unknown), or None without any.

    Uses the reader's index (`gt_poses_utm`) where it has one, so no image is decoded.
    """
    gt = getattr(log, "gt_poses_utm", None)
    if gt is None and not hasattr(log, "gt_poses_utm"):
        rows = [log[i].gt_pose_utm for i in range(len(log))]
        if all(r is None for r in rows):
            return None
        gt = np.array([r if r is not None else np.full(3, np.nan) for r in rows], dtype=np.float64)
    return None if gt is None else np.asarray(gt, dtype=np.float64)

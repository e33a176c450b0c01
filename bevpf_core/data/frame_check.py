"""Checking a `Frame` before the filter sees it.

`check_frame` returns the frame as the filter may use it: NaN, ±inf and negative depth become 0
(invalid, the `Frame` convention); a ground truth or GPS fix that is not finite is dropped. A frame
whose stamp, images, K, extrinsic or odometry cannot be used raises `BadFrame`, naming the frame and
the field. `CheckedLog` checks every frame of a log as it is read.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from bevpf_core.data.frame import Frame, Log


class BadFrame(ValueError):
    """A frame the filter cannot use (the message names the frame and the field)."""


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} array of shape {value.shape}"
    return type(value).__name__


def check_frame(frame: Frame, index: int) -> tuple[Frame, bool]:
    """The frame as the filter may use it, and whether its depth needed cleaning.

    NaN, ±inf and negative depth become 0 (invalid); a ground truth or GPS fix that is not finite is
    dropped (the frame is still usable).

    Raises:
        BadFrame: the stamp, an image, K, the extrinsic or the odometry cannot be used (the message
            names the frame and the field).
    """

    def bad(what: str) -> BadFrame:
        return BadFrame(f"frame {index}: {what}")

    stamp = frame.timestamp_s
    if isinstance(stamp, bool) or not isinstance(stamp, int | float | np.number) or not math.isfinite(float(stamp)):
        raise bad(f"timestamp_s is not a finite number ({stamp!r})")
    rgb = frame.rgb
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.size == 0:
        raise bad(f"rgb must be a non-empty (H, W, 3) uint8 image, got {_describe(rgb)}")
    depth = frame.depth_m
    if not isinstance(depth, np.ndarray) or depth.shape != rgb.shape[:2] or depth.dtype.kind != "f":
        raise bad(f"depth_m must be a float (H, W) = {rgb.shape[:2]} image in metres, got {_describe(depth)}")
    for name, shape in (("K", (3, 3)), ("T_robot_camera", (4, 4)), ("odom_pose", (3,))):
        raw = getattr(frame, name)
        try:
            value = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            value = None
        if value is None or value.shape != shape or not np.isfinite(value).all():
            raise bad(f"{name} must be a finite {shape} array, got {_describe(raw)}")
        if name == "K" and not (value[0, 0] > 0 and value[1, 1] > 0):
            raise bad(f"K has focal lengths fx = {value[0, 0]}, fy = {value[1, 1]}: both must be positive")
    changes: dict[str, Any] = {}
    depth32 = depth.astype(np.float32, copy=False)
    invalid = ~np.isfinite(depth32) | (depth32 < 0)
    cleaned = bool(invalid.any())
    if cleaned:
        depth32 = np.where(invalid, np.float32(0.0), depth32)
    if depth32 is not depth:
        changes["depth_m"] = depth32
    gt = frame.gt_pose_utm
    if gt is not None and (np.shape(gt) != (3,) or not np.isfinite(np.asarray(gt, dtype=np.float64)).all()):
        changes["gt_pose_utm"] = None
    if frame.gps is not None and not np.isfinite(np.asarray(frame.gps.xy_utm, dtype=np.float64)).all():
        changes["gps"] = None
    return (dataclasses.replace(frame, **changes) if changes else frame), cleaned


class CheckedLog:
    """The session's view of its log: every frame is checked (`check_frame`) as it is read."""

    def __init__(self, log: Log) -> None:
        self.log = log
        self.metadata = log.metadata
        self.last: tuple[int, Frame, bool] | None = None  # the frame read last, and whether its depth was cleaned

    @property
    def timestamps_s(self) -> np.ndarray:
        return self.log.timestamps_s

    def __len__(self) -> int:
        return len(self.log)

    def __getitem__(self, index: int) -> Frame:
        last = self.last
        if last is not None and last[0] == index:
            return last[1]
        frame, cleaned = check_frame(self.log[index], int(index))
        self.last = (int(index), frame, cleaned)
        return frame

    def cleaned(self, index: int) -> bool:
        """Frame `index` was the last read and its depth needed cleaning."""
        return self.last is not None and self.last[0] == index and self.last[2]

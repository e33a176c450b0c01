"""What the console's session keeps per frame: the chain's start, the kept states, and the rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from bevpf_core.data.frame import Frame
from bevpf_core.localization.health import Health, HealthState
from bevpf_core.localization.runner import (
    CSV_COLUMNS,
    FrameResult,
    StepperCheckpoint,
)
from bevpf_core.localization.search_region import (
    SearchRegion,
)


@dataclass(frozen=True)
class ChainStart:
    """How the current chain of frames was started."""

    frame: int
    kind: Literal["pose", "global"]
    anchor_utm: np.ndarray  # (3,) dead reckoning's anchor: the pose, or the first estimate (global)
    sigma_xy_m: float | None = None
    sigma_yaw_rad: float | None = None
    anchor_odom: np.ndarray | None = None  # (3,) the odometry pose at `frame` (set once processed)
    region: SearchRegion | None = None  # global: the region searched (UTM)


@dataclass(frozen=True)
class KeptState:
    """A kept state: the stepper's checkpoint after a frame, the initialisation it descends from, and the
    localisation health shown there (`bevpf_core.localization.health`)."""

    checkpoint: StepperCheckpoint
    init: ChainStart
    health: tuple[HealthState, Health] | None = None  # the health judged at this frame (None: not judged)


class FrameRows:
    """Per-frame rows of everything the history and the CSV need, by frame index; grows with a live log.

    A row is valid (the frame was processed), skipped (the frame could not be processed: the chain of
    states goes on across it), or neither. With `keep`, only the newest `keep` frames' rows are held
    (a live session runs for hours): older indices read as neither.
    """

    def __init__(self, n: int, keep: int | None = None) -> None:
        self.keep = keep
        self.offset = 0  # the frame index of row 0
        self.valid = np.zeros(0, dtype=bool)
        self.skipped = np.zeros(0, dtype=bool)
        self.csv = np.full((0, len(CSV_COLUMNS)), np.nan)
        self.gt = np.full((0, 3), np.nan)
        self.odom = np.full((0, 3), np.nan)
        self.gps = np.full((0, 2), np.nan)
        self.ensure(n)

    def _arrays(self) -> tuple[str, ...]:
        return ("valid", "skipped", "csv", "gt", "odom", "gps")

    def ensure(self, n: int) -> None:
        """Room for frames up to n − 1 (capacity doubles; with `keep`, the oldest rows are let go)."""
        size = self.valid.shape[0]
        if n - self.offset <= size:
            return
        if self.keep is not None and n - self.offset > 2 * self.keep:
            shift = n - self.offset - self.keep
            m = max(size - shift, 0)  # rows that stay
            for name in self._arrays():
                a = getattr(self, name)
                a[:m] = a[size - m : size].copy()
                a[m:] = False if a.dtype == bool else np.nan
            self.offset += shift
            if n - self.offset <= size:
                return
        grow = max(n - self.offset, 2 * size, 64) - size
        for name in self._arrays():
            a = getattr(self, name)
            fill = False if a.dtype == bool else np.nan
            setattr(self, name, np.concatenate([a, np.full((grow, *a.shape[1:]), fill, dtype=a.dtype)]))

    def write(self, result: FrameResult, frame: Frame) -> None:
        self.ensure(result.index + 1)
        k = result.index - self.offset
        self.csv[k] = result.csv_row()
        self.gt[k] = np.nan if result.gt_pose_utm is None else result.gt_pose_utm
        self.odom[k] = result.odom_pose
        self.gps[k] = np.nan if frame.gps is None else frame.gps.xy_utm
        self.valid[k] = True
        self.skipped[k] = False

    def skip(self, k: int) -> None:
        self.ensure(k + 1)
        self.valid[k - self.offset] = False
        self.skipped[k - self.offset] = True

    def clear_after(self, k: int) -> None:
        i = max(k + 1 - self.offset, 0)
        self.valid[i:] = False
        self.skipped[i:] = False

    def in_chain(self, k: int) -> bool:
        i = k - self.offset
        return 0 <= i < self.valid.shape[0] and bool(self.valid[i] or self.skipped[i])

    def run_start(self, k: int) -> int:
        """First frame of the run of valid or skipped rows held that ends at k."""
        i = k - self.offset
        invalid = np.flatnonzero(~(self.valid[: i + 1] | self.skipped[: i + 1]))
        return self.offset + (0 if invalid.size == 0 else int(invalid[-1]) + 1)

    def processed(self, lo: int, k: int) -> np.ndarray:
        """(M,) int64 the processed (valid) frames in lo … k."""
        a, b = lo - self.offset, k - self.offset
        return self.offset + a + np.flatnonzero(self.valid[a : b + 1])

    def take(self, name: str, frames: np.ndarray) -> np.ndarray:
        """Rows of one array (`csv`, `gt`, `odom`, `gps`) at held frames (a copy)."""
        return getattr(self, name)[frames - self.offset].copy()


def reachable_nbytes(roots: list[Any]) -> int:
    """Bytes of the distinct tensors and arrays reachable from `roots` through dataclass fields and containers."""
    seen: set[int] = set()
    total = 0
    stack = [(root, 0) for root in roots]
    while stack:
        obj, depth = stack.pop()
        if obj is None or depth > 8:
            continue
        if isinstance(obj, torch.Tensor):
            key = obj.untyped_storage().data_ptr()
            if key not in seen:
                seen.add(key)
                total += obj.untyped_storage().nbytes()
        elif isinstance(obj, np.ndarray):
            base = obj if obj.base is None else obj.base
            if id(base) not in seen and isinstance(base, np.ndarray):
                seen.add(id(base))
                total += base.nbytes
        elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            stack.extend((getattr(obj, f.name), depth + 1) for f in dataclasses.fields(obj))
        elif isinstance(obj, (list, tuple)):
            stack.extend((item, depth + 1) for item in obj)
        elif isinstance(obj, Mapping):
            stack.extend((item, depth + 1) for item in obj.values())
    return total

"""A growing `Log` of live frames that a `RunStepper` steps through.

The network pipeline (the console's worker) asks for the next frame with `wait_for(index, timeout)`:
it takes the latest frame from the assembler's `FrameSlot` and appends it, so frames that arrive
while the pipeline is busy are dropped there (latest wins) and the log holds exactly the frames
that were processed, in order. Appended frames are random-access like any `Log` (stepping back,
seeking) until the memory budget releases the oldest images.

Usage (on the one thread that owns the filter)::

    live = LiveLog(assembler.slot, metadata={"name": "robot", "utm_epsg": geomap.epsg})
    stepper = RunStepper(live, geomap, localizer)
    if live.wait_for(0, timeout=5.0):
        stepper.start(0, init_pose_utm)
    while running:
        if live.wait_for(stepper.index + 1, timeout=0.1):
            stepper.step()   # frame index + 1 is there now; `RunStepper.at_end` was True before
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

import numpy as np

from bevpf_core.data.frame import Frame
from bevpf_core.live.assembler import FrameSlot

__all__ = ["FrameReleasedError", "LiveLog"]


class FrameReleasedError(IndexError):
    """`log[i]` of a live frame whose images the memory budget has released."""


def _frame_bytes(frame: Frame) -> int:
    return int(frame.rgb.nbytes + frame.depth_m.nbytes)


class LiveLog:
    """A `bevpf_core.data.Log` that grows as the pipeline takes live frames. Thread-safe.

    Args:
        slot: the `FrameSlot` frames arrive in (`FrameAssembler.slot`).
        metadata: what the console knows about the source (name, `utm_epsg`, …); `"live": True`
            is added.
        memory_budget_bytes: the images (RGB + depth) kept; beyond it the oldest frames are
            released (their stamps stay; `log[i]` raises `FrameReleasedError`). The last two
            frames are always kept.

    Attributes:
        timestamps_s: (N,) float64 stamps of the appended frames (increasing).
        metadata: as given, plus `"live": True`.
        released: how many of the oldest frames were released.
    """

    def __init__(
        self,
        slot: FrameSlot,
        metadata: dict[str, Any] | None = None,
        *,
        memory_budget_bytes: int = 1 << 30,
    ) -> None:
        if memory_budget_bytes <= 0:
            raise ValueError(f"memory_budget_bytes must be positive, got {memory_budget_bytes}")
        self.slot = slot
        self.metadata = {**(metadata or {}), "live": True}
        self.memory_budget_bytes = int(memory_budget_bytes)
        self._lock = threading.Lock()
        self._frames: list[Frame | None] = []
        self._stamps = np.zeros(64, dtype=np.float64)
        self._bytes = 0
        self.released = 0

    # ------------------------------------------------------------------------------- Log protocol

    @property
    def timestamps_s(self) -> np.ndarray:
        with self._lock:
            return self._stamps[: len(self._frames)].copy()

    def __len__(self) -> int:
        with self._lock:
            return len(self._frames)

    def __getitem__(self, index: int) -> Frame:
        with self._lock:
            n = len(self._frames)
            i = int(index) + (n if int(index) < 0 else 0)
            if not 0 <= i < n:
                raise IndexError(f"frame index {index} out of range for a live log of {n} frames so far")
            frame = self._frames[i]
            if frame is None:
                raise FrameReleasedError(
                    f"live frame {i} was released: the log keeps the images of its last frames within "
                    f"memory_budget_bytes = {self.memory_budget_bytes} (frames 0–{self.released - 1} are gone)"
                )
            return frame

    # ------------------------------------------------------------------------------------ growing

    def wait_for(self, index: int, timeout: float | None = None) -> bool:
        """Make frame `index` available, taking the latest frames from the slot as needed.

        Args:
            index: the frame wanted (usually `len(log)`, the next one).
            timeout: seconds to wait for the slot (None: until a frame comes or the slot closes).

        Returns:
            True when `log[index]` exists now (it may have been released if it is old), False on
            timeout or when the slot is closed.
        """
        while True:
            with self._lock:
                if index < len(self._frames):
                    return True
            frame = self.slot.take(timeout)
            if frame is None:
                with self._lock:
                    return index < len(self._frames)
            self.append(frame)

    def append(self, frame: Frame) -> int:
        """Append a frame (its `index` is set to its position); returns that index.

        Raises:
            ValueError: its stamp is not after the last frame's.
        """
        with self._lock:
            n = len(self._frames)
            if n and frame.timestamp_s <= self._stamps[n - 1]:
                raise ValueError(
                    f"live frame at {frame.timestamp_s:.6f} s is not after the last one ({self._stamps[n - 1]:.6f} s)"
                )
            if n == self._stamps.size:
                self._stamps = np.concatenate([self._stamps, np.zeros_like(self._stamps)])
            self._stamps[n] = frame.timestamp_s
            self._frames.append(dataclasses.replace(frame, index=n))
            self._bytes += _frame_bytes(frame)
            while self._bytes > self.memory_budget_bytes and len(self._frames) - self.released > 2:
                old = self._frames[self.released]
                self._bytes -= _frame_bytes(old)
                self._frames[self.released] = None
                self.released += 1
            return n

    def close(self) -> None:
        """Close the slot: a waiting `wait_for` returns False and no more frames arrive."""
        self.slot.close()

    def __repr__(self) -> str:
        return f"LiveLog({len(self)} frames, {self.released} released, {self.slot.dropped} dropped)"

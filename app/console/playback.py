"""Pacing a played log: when its next frame is due, and the rate playback achieves.

A log plays at its own rate × `speed`: frame k + 1 is due `(t_{k+1} − t_anchor) / speed` seconds after
the anchor (the wall time playback started or last changed speed, at stamp t_anchor). When the filter
is slower than that by more than `LATE_S`, the anchor moves to the frame (playback runs as fast as the
filter allows instead of trying to catch up). The clock is injectable (tests step a fake one).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

LATE_S = 0.25
"""How late a frame may be before playback stops trying to catch up."""


class PlaybackPacer:
    """The anchor, the due time of the next frame, and the achieved rate over the last `window` frames.

    Args:
        clock: seconds, monotonic (`time.monotonic`).
        window: frames the achieved rate is measured over.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic, window: int = 20) -> None:
        self.clock = clock
        self._anchor = (0.0, 0.0)  # (wall clock, log stamp)
        self._times: deque[float] = deque(maxlen=window)

    def rebase(self, stamp_s: float) -> None:
        """Playback (re)starts now at the frame stamped `stamp_s`."""
        self._anchor = (self.clock(), float(stamp_s))

    def due(self, next_stamp_s: float, speed: float) -> float:
        """The wall time the frame stamped `next_stamp_s` is due at."""
        wall0, stamp0 = self._anchor
        return wall0 + (float(next_stamp_s) - stamp0) / speed

    def wait_s(self, next_stamp_s: float, speed: float) -> float:
        """Seconds until that frame is due (0: now or late)."""
        return max(0.0, self.due(next_stamp_s, speed) - self.clock())

    def catch_up(self, next_stamp_s: float, speed: float) -> None:
        """Before processing the frame: if it is more than `LATE_S` late, it becomes the anchor."""
        if self.clock() - self.due(next_stamp_s, speed) > LATE_S:
            self._anchor = (self.clock(), float(next_stamp_s))

    def processed(self) -> None:
        """A frame was processed now (for the achieved rate)."""
        self._times.append(self.clock())

    def clear(self) -> None:
        """Forget the achieved rate (playback stopped or restarted)."""
        self._times.clear()

    def rate_hz(self) -> float | None:
        """Frames per second over the last frames processed, or None before three."""
        times = self._times
        if len(times) < 3 or times[-1] <= times[0]:
            return None
        return (len(times) - 1) / (times[-1] - times[0])

"""The part of `ConsoleSession` that follows a live source.

**Live mode** (`live=True`, no log): the session owns a `FrameAssembler` (`session.assembler`, fed by
the ingest websocket `/api/ingest`, see docs/live.md) and steps over a `LiveLog` on its frame slot.
Before the first initialisation the cursor follows the newest frame (that is where an `Initialise`
starts); after it the worker follows the stream ("playing"): it waits for the next frame, processes
it, and frames that arrive meanwhile are dropped in the slot (latest wins, counted). `Pause` stops
following (frames are dropped in the slot), `Play` resumes at the newest frame; step back and seek
work over the frames processed so far (`LiveLog`'s memory budget releases the oldest images: their
states stay restorable, their panels are gone). `ResetLiveSource` forgets the robot's streams and
the live frames (after the robot restarted its clock or odometry). The snapshot's `ingest` holds
the assembler's counters (frames assembled, dropped, refusals by reason).
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import Future

from app.console.commands import (
    NotAvailable,
    ResetLiveSource,
)
from bevpf_core.live.live_log import LiveLog

LIVE_WAIT_S = 0.05
"""How long the live worker waits for a frame before it looks at the command queue again."""
LIVE_IDLE_S = 0.5
"""How often a paused live session refreshes its ingest counters."""
LIVE_STEP_WAIT_S = 1.0
"""How long `StepForward` at the live edge waits for a new frame."""


class LiveFollowing:
    """Following the live stream's frame slot (worker thread only); a part of `ConsoleSession`."""

    def _new_live_log(self) -> LiveLog:
        assert self.assembler is not None
        return LiveLog(self.assembler.slot, metadata={"name": "live", "utm_epsg": self.geomap.epsg},
                       memory_budget_bytes=self._live_budget)


    def _take_live(self, index: int, timeout: float = LIVE_WAIT_S) -> bool:
        """Live: make frame `index` available, waiting up to `timeout` for the slot."""
        try:
            got = self._log.wait_for(index, timeout=timeout)
        except ValueError as exc:  # a frame not after the last (the robot's clock went back): reset the source
            self._faults["frames_skipped"] += 1
            self._add_event(f"live frame refused: {exc} (if the robot restarted, reset the live source)")
            return False
        self._sync_log()
        return got


    def _live_rate_hz(self, frames_emitted: int) -> float | None:
        """Live: frames assembled per second over the last ~5 s."""
        now = time.monotonic()
        rates = self._ingest_rates
        rates.append((now, frames_emitted))
        while len(rates) > 2 and now - rates[0][0] > 5.0:
            rates.popleft()
        span = rates[-1][0] - rates[0][0]
        return (rates[-1][1] - rates[0][1]) / span if span >= 0.5 else None


    def _advance_live(self) -> None:
        """Live: before the first initialisation, move the cursor to the newest frame; while following,
        process the next frame when it is there; otherwise refresh the ingest counters."""
        k = self._stepper.index
        if k is None:
            if not self._take_live(len(self._log)):
                self._refresh_ingest()
                return
            self._cursor = len(self._log) - 1
            if self._auto_init is None:
                self._publish(message=None)
                return
            init, self._auto_init = dataclasses.replace(self._auto_init, frame=self._cursor), None
            try:
                self._transaction(lambda: self._start(init))
            except Exception as exc:  # noqa: BLE001 - the operator initialises by hand then
                text = f"resume: re-initialising around the journal's last estimate failed: {exc}"
                self._add_event(text)
                self._publish(message=text, error=True)
                return
            self._start_following()
            text = (f"resumed: initialised at frame {self._cursor} around the journal's last estimate "
                    f"({init.anchor_utm[0]:.2f}, {init.anchor_utm[1]:.2f}, {init.anchor_utm[2]:.3f} rad); "
                    "following the live stream")
            self._add_event(text)
            self._publish(message=text)
            return
        if not self._playing:
            self._refresh_ingest()
            return
        if k + 1 >= len(self._log) and not self._take_live(k + 1):
            self._refresh_ingest()
            return
        self._publish(message=self._advance())


    def _refresh_ingest(self) -> None:
        """Live: publish when the ingest counters changed (at most twice a second)."""
        assert self.assembler is not None
        stats = self.assembler.stats()
        seen = (sum(stats.received.values()), stats.frames_dropped, stats.frames_emitted)
        if seen != self._ingest_seen and time.monotonic() - self._last_publish >= 0.5:
            self._ingest_seen = seen
            self._publish(message=self._snapshot.message)


    def _on_reset_live_source(self, command: ResetLiveSource, future: Future) -> str:
        if not self.live or self.assembler is None:
            raise NotAvailable("this console has no live source")
        self.assembler.reset()
        self._log = self._new_live_log()
        self.assembler.slot.take(timeout=0)  # a frame of the old stream
        self._fresh_log_state(0)
        self._journal_op("live_reset")
        self._clear_marks()
        text = "live source reset: the robot's streams and the live frames are forgotten; initialise again"
        self._add_event(text)
        return text

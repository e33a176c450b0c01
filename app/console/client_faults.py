"""A bounded, rate-limited log of client faults: what a browser (or any peer) sent that the console refuses.

A fault a client causes (a camera message with a non-finite field of view, a widget value out of range,
a malformed request) must never become an exception with a traceback per message: any watcher can
send thousands of them, and the console's log (and disk) would grow without bound. `ClientFaults`
counts every fault by its kind and writes at most `lines_per_interval` lines per kind per
`interval_s`; the rest are counted and summarised in one line when the kind's next interval begins
(or on `flush`). So a kind writes at most ``lines_per_interval + 1`` lines per interval, whatever the
client sends.

Kinds are short fixed strings chosen by the code that reports (``"camera"``, ``"widget"``), never text
from the client: the number of kinds, and so of lines, stays bounded too. Messages are cut to
`max_message_chars`, since they may quote what the client sent.

The console's parts each hold one (`app.console.scene.MapScene.faults`; the web app can hold its own
with ``ClientFaults(logger)`` and call ``faults.report("viser_message", "watcher %s: …", peer)``).
The clock is injectable, for tests.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["ClientFaults"]


@dataclass
class _Kind:
    """One kind's counters: all faults, and those of its current interval."""

    total: int = 0
    interval_start: float = 0.0
    logged: int = 0  # lines written in the current interval
    suppressed: int = 0  # faults counted but not written in the current interval


class ClientFaults:
    """Count client faults by kind and log a bounded number of lines per kind and interval.

    Args:
        logger: where the lines go (at `level`).
        lines_per_interval: lines per kind per interval (≥ 1); further faults are only counted.
        interval_s: the interval (s, > 0).
        max_message_chars: a line's message (after %-formatting) is cut to this (≥ 16).
        level: the logging level of the lines.
        clock: seconds, monotonic (`time.monotonic`; a test passes its own).

    Raises:
        ValueError: a limit out of range.
    """

    def __init__(
        self,
        logger: logging.Logger,
        *,
        lines_per_interval: int = 5,
        interval_s: float = 60.0,
        max_message_chars: int = 300,
        level: int = logging.WARNING,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if lines_per_interval < 1 or not interval_s > 0 or max_message_chars < 16:
            raise ValueError(f"need lines_per_interval ≥ 1, interval_s > 0 and max_message_chars ≥ 16, got "
                             f"{lines_per_interval}, {interval_s}, {max_message_chars}")
        self.logger = logger
        self.lines_per_interval = int(lines_per_interval)
        self.interval_s = float(interval_s)
        self.max_message_chars = int(max_message_chars)
        self.level = level
        self._clock = clock
        self._lock = threading.Lock()
        self._kinds: dict[str, _Kind] = {}

    def report(self, kind: str, message: str, *args: object) -> bool:
        """Count one fault of `kind`; log it (``"client fault (<kind>): <message % args>"``) if its
        kind has lines left in this interval.

        Args:
            kind: a fixed name of the fault's kind (not client text).
            message, args: %-style, as `logging.Logger.warning`.

        Returns:
            Whether a line was written for it.
        """
        now = self._clock()
        with self._lock:
            state = self._kinds.setdefault(kind, _Kind(interval_start=now))
            state.total += 1
            summary = self._roll(kind, state, now)
            write = state.logged < self.lines_per_interval
            if write:
                state.logged += 1
            else:
                state.suppressed += 1
        if summary is not None:
            self.logger.log(self.level, "%s", summary)
        if write:
            self.logger.log(self.level, "client fault (%s): %s", kind, self._text(message, args))
        return write

    def flush(self) -> None:
        """Write the summaries of faults counted but not logged so far (on closing)."""
        with self._lock:
            now = self._clock()
            lines = [self._summary(kind, state, now) for kind, state in self._kinds.items() if state.suppressed]
            for state in self._kinds.values():
                state.suppressed = 0
        for line in lines:
            self.logger.log(self.level, "%s", line)

    @property
    def counts(self) -> dict[str, int]:
        """Faults reported so far, by kind (logged or not)."""
        with self._lock:
            return {kind: state.total for kind, state in self._kinds.items()}

    def _roll(self, kind: str, state: _Kind, now: float) -> str | None:
        """Start the kind's next interval if its current one is over; the summary of the one ending (under the lock)."""
        if now - state.interval_start < self.interval_s:
            return None
        summary = self._summary(kind, state, now) if state.suppressed else None
        state.interval_start, state.logged, state.suppressed = now, 0, 0
        return summary

    def _summary(self, kind: str, state: _Kind, now: float) -> str:
        return (f"client fault ({kind}): {state.suppressed} more not logged in the last "
                f"{now - state.interval_start:.0f} s ({state.total} in all)")

    def _text(self, message: str, args: tuple[object, ...]) -> str:
        try:
            text = message % args if args else message
        except (TypeError, ValueError):  # a malformed format must not lose the report
            text = f"{message} {args!r}"
        limit = self.max_message_chars
        return text if len(text) <= limit else text[: limit - 1] + "…"

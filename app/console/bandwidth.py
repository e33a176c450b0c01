"""Flow control of the console over a thin link (the robot's Wi-Fi): latest-wins senders and lag probes.

The console pushes three kinds of traffic to each browser: the map view (viser's websocket, proxied
under ``/viser``), the small state JSON (``/api/stream``) and the panel images (``/api/panels/*``).
Over a slow link, a sender that writes whatever is new fills the socket buffers of the link (the
kernel's, the proxy's, the browser's), and a reader slower than the stream then reads a backlog:
seconds-old states, ever older. The remedy here is the same for the two websockets: **send the
newest state, and only when the client has taken the previous one** (one update in flight):

- `LatestWinsSender` — for ``/api/stream``: one asyncio task per client, a one-slot mailbox (a value
  replaced before it was sent counts as dropped), a rate cap, and with acknowledgements (the client
  sends ``{"ack": <version>}`` after each state, `parse_ack`) at most `window` states unacknowledged.
- `LinkMonitor` — for the map view (`app.console.scene.MapScene`): the round trip of a lag probe sent
  after each update (a viser localStorage read of `LINK_PROBE_KEY`, answered by the browser once it
  has handled every message before it), smoothed; the update period it allows (adaptive decimation:
  at most half of the link's time goes to map updates); and the "link degraded" flag, with hysteresis.

The page does the same for the panels (each panel at most at its chosen rate, and never more often
than twice its own download time) and for the time plots (appended from the state stream instead of
re-fetching the whole history).

The measurement of all this on a running console (a headless Chromium's traffic per channel, slow raw
readers) is `app.console_probe`.

Convention:
    Times are seconds of the sender's `clock` (`time.monotonic` unless a test passes a fake one);
    rates per second.
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import time
from collections import deque
from collections.abc import Awaitable, Callable, Hashable
from typing import Generic, TypeVar

__all__ = [
    "LINK_PROBE_KEY",
    "VERSION_MARKER",
    "LatestWinsSender",
    "LinkMonitor",
    "parse_ack",
]

T = TypeVar("T")

LINK_PROBE_KEY = "bevpf.lag_probe"
"""The localStorage key the map view's lag probe reads (its value is never used)."""
VERSION_MARKER = re.compile(r'data-bevpf-version="(\d+)" data-bevpf-frame="(-?\d*)"')
"""How the map view's per-browser link readout names the state it shows (`app.console.scene`; read by
the raw clients of `app.console_probe`)."""


# ------------------------------------------------------------------------------------------ flow control


class LatestWinsSender(Generic[T]):
    """Send the newest of a stream of values to one client, never a backlog of stale ones.

    `offer(value)` puts a value in a one-slot mailbox (replacing, and counting as dropped, one not sent
    yet); `run()` is the client's task: it sends the mailbox's value when there is one, no more often
    than every `min_interval_s`, and — with a `window` — only while fewer than `window` sent values
    wait for the client's acknowledgement (`ack`). A blocked `send` (a slow link) blocks only this
    task; values offered meanwhile replace each other, so the next send is the newest.

    Args:
        send: coroutine function sending one value (e.g. a websocket's ``send_text`` of its JSON).
        min_interval_s: least time between two sends (a rate cap), s.
        window: most values sent and not acknowledged; None: the client does not acknowledge.
        key: a value's key: values with the key of the last one sent are not sent again, and `ack`
            names values by it (e.g. the snapshot's version). Required with a `window`.
        ack_timeout_s: a value not acknowledged within this time no longer holds the window (a
            client that stopped acknowledging gets one value per `ack_timeout_s`).
        clock: the time (seconds, monotonic) the rate cap and the ack timeout are measured on.
        sleep: coroutine function waiting that many seconds of `clock` (tests pass a fake clock's).

    Attributes:
        sent: values sent. dropped: values replaced in the mailbox before they were sent.
        acked: values acknowledged. ack_timeouts: values whose acknowledgement did not come in time.

    All methods run on the event loop of `run` (offer from other threads with
    ``loop.call_soon_threadsafe(sender.offer, value)``).
    """

    def __init__(
        self,
        send: Callable[[T], Awaitable[None]],
        *,
        min_interval_s: float = 0.0,
        window: int | None = None,
        key: Callable[[T], Hashable] | None = None,
        ack_timeout_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        if not min_interval_s >= 0:
            raise ValueError(f"min_interval_s must be ≥ 0, got {min_interval_s}")
        if window is not None and (window < 1 or key is None):
            raise ValueError(f"a window needs window ≥ 1 and a key, got window={window}, key={key}")
        if not ack_timeout_s > 0:
            raise ValueError(f"ack_timeout_s must be positive, got {ack_timeout_s}")
        self._send = send
        self.min_interval_s = float(min_interval_s)
        self.window = window
        self._key = key
        self.ack_timeout_s = float(ack_timeout_s)
        self._clock = clock
        self._sleep = sleep
        self._value: T | None = None
        self._has_value = False
        self._last_key: Hashable = object()
        self._unacked: deque[tuple[Hashable, float]] = deque()  # (key, clock time sent), oldest first
        self._wake = asyncio.Event()
        self.sent = 0
        self.dropped = 0
        self.acked = 0
        self.ack_timeouts = 0

    @property
    def in_flight(self) -> int:
        """Values sent and not yet acknowledged (0 without a window)."""
        return len(self._unacked)

    def offer(self, value: T) -> None:
        """Make `value` the next one to send (replacing one not sent yet)."""
        if self._key is not None and self._key(value) == self._last_key and not self._has_value:
            return  # already sent
        if self._has_value:
            self.dropped += 1
        self._value, self._has_value = value, True
        self._wake.set()

    def ack(self, key: Hashable) -> bool:
        """Acknowledge the value with `key` (and all sent before it).

        Returns:
            False when no value waiting for an acknowledgement has that key (a late or unknown ack).
        """
        for i, (sent_key, _) in enumerate(self._unacked):
            if sent_key == key:
                for _ in range(i + 1):
                    self._unacked.popleft()
                self.acked += i + 1
                self._wake.set()
                return True
        return False

    def _expire(self, now: float) -> None:
        while self._unacked and now - self._unacked[0][1] > self.ack_timeout_s:
            self._unacked.popleft()
            self.ack_timeouts += 1

    def _blocked(self, now: float) -> bool:
        if not self._has_value:
            return True
        if self.window is None:
            return False
        self._expire(now)
        return len(self._unacked) >= self.window

    async def _wait_for_wake(self, timeout_s: float | None) -> None:
        """Wait until `offer` or `ack` wakes the task, or (with a timeout) `timeout_s` of the clock passed."""
        if timeout_s is None:
            await self._wake.wait()
            return
        woken = asyncio.ensure_future(self._wake.wait())
        slept = asyncio.ensure_future(self._sleep(timeout_s))
        try:
            await asyncio.wait((woken, slept), return_when=asyncio.FIRST_COMPLETED)
        finally:
            woken.cancel()
            slept.cancel()

    async def run(self) -> None:
        """Send until cancelled (or until `send` raises, e.g. the client left)."""
        last_sent = -math.inf
        while True:
            while self._blocked(self._clock()):
                self._wake.clear()
                timeout = None
                if self._has_value and self._unacked:  # waiting for an ack: wake when the oldest expires
                    timeout = max(self._unacked[0][1] + self.ack_timeout_s - self._clock(), 0.0) + 1e-3
                await self._wait_for_wake(timeout)
            delay = last_sent + self.min_interval_s - self._clock()
            if delay > 0:
                await self._sleep(delay)  # values offered meanwhile replace the mailbox's
            value, self._value, self._has_value = self._value, None, False
            last_sent = self._clock()
            if self._key is not None:
                self._last_key = self._key(value)  # type: ignore[arg-type]
                if self.window is not None:
                    self._unacked.append((self._last_key, last_sent))
            await self._send(value)  # type: ignore[arg-type]
            self.sent += 1


def parse_ack(text: str | None) -> int | None:
    """The version of a ``{"ack": <version>}`` message from a state-stream client, or None if it is not one
    (anything else — not JSON, JSON nested too deep for the parser, a huge integer — is not one either)."""
    if not text:
        return None
    try:
        data = json.loads(text)
    except (ValueError, RecursionError):
        return None
    version = data.get("ack") if isinstance(data, dict) else None
    return version if isinstance(version, int) and not isinstance(version, bool) else None


class LinkMonitor:
    """The round trip of one client's link, the update period it allows, and whether it is degraded.

    Fed with the round trip of each lag probe (`record`); the smoothed round trip `rtt_s` is an
    exponential moving average. The link is *degraded* once `rtt_s` exceeds `degraded_rtt_s` (or a
    probe times out) and recovers when it falls below `recovered_rtt_s` (hysteresis, so the badge
    does not flicker). The first `warmup_probes` probes only set `last_rtt_s`: a browser that has
    just connected is still loading (the map's tiles), which says nothing about the link.

    Args:
        degraded_rtt_s: smoothed round trip above which the link is degraded.
        recovered_rtt_s: smoothed round trip below which a degraded link recovers (< degraded_rtt_s).
        duty: most fraction of the link's time updates may take: the period is at least
            ``rtt_s / duty`` (0.5: an update, then as long again for everything else).
        smoothing: weight of a new probe in the average (0 < smoothing ≤ 1).
        warmup_probes: probes left out of the average at the start.

    Attributes:
        rtt_s: smoothed round trip (None before the first probe). last_rtt_s: the last probe's.
        degraded: the link is degraded. probes, timeouts: probes recorded, of which timed out.
    """

    def __init__(
        self,
        *,
        degraded_rtt_s: float = 0.5,
        recovered_rtt_s: float = 0.25,
        duty: float = 0.5,
        smoothing: float = 0.3,
        warmup_probes: int = 1,
    ) -> None:
        if not 0 < recovered_rtt_s < degraded_rtt_s:
            raise ValueError(f"need 0 < recovered_rtt_s < degraded_rtt_s, got {recovered_rtt_s}, {degraded_rtt_s}")
        if not 0 < duty <= 1 or not 0 < smoothing <= 1:
            raise ValueError(f"duty and smoothing must be in (0, 1], got {duty}, {smoothing}")
        self.degraded_rtt_s = float(degraded_rtt_s)
        self.recovered_rtt_s = float(recovered_rtt_s)
        self.duty = float(duty)
        self.smoothing = float(smoothing)
        self.warmup_probes = int(warmup_probes)
        self.rtt_s: float | None = None
        self.last_rtt_s: float | None = None
        self.degraded = False
        self.probes = 0
        self.timeouts = 0

    def record(self, rtt_s: float, *, timed_out: bool = False) -> bool:
        """Add one probe's round trip (a timed-out probe: the time waited).

        Returns:
            True when `degraded` changed.
        """
        rtt_s = max(float(rtt_s), 0.0)
        self.probes += 1
        self.last_rtt_s = rtt_s
        if self.probes <= self.warmup_probes:
            return False
        self.rtt_s = rtt_s if self.rtt_s is None else (1 - self.smoothing) * self.rtt_s + self.smoothing * rtt_s
        before = self.degraded
        if timed_out:
            self.timeouts += 1
            self.degraded = True
        elif self.rtt_s > self.degraded_rtt_s:
            self.degraded = True
        elif self.rtt_s < self.recovered_rtt_s:
            self.degraded = False
        return self.degraded != before

    def period_s(self, max_rate_hz: float) -> float:
        """Least time between two updates: the client's rate cap, decimated further on a slow link."""
        if not max_rate_hz > 0:
            raise ValueError(f"max_rate_hz must be positive, got {max_rate_hz}")
        return max(1.0 / max_rate_hz, (self.rtt_s or 0.0) / self.duty)

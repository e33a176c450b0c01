"""Bandwidth over a thin link: the latest-wins sender, the link monitor, and a real browser's traffic.

The flow-control tests run on a fake clock the test steps (`_FakeClock`): no sleeping, no wall time.
The last test measures a real console (`console_server`) with Debian's Chromium (headless, Playwright,
`app.console_probe`): the bytes per second the page receives at the default settings while playing,
and what two slow raw readers (one message a second, on the map view's websocket and on the state
stream) read while the normal page and the filter keep their rates. It runs in real time, and its
bounds on time are generous (it catches a backlog or a stall, not scheduling noise).
"""

from __future__ import annotations

import asyncio
import math

import httpx
import pytest

from app.console.bandwidth import LatestWinsSender, LinkMonitor, parse_ack
from app.console_probe import (
    CHROMIUM,
    Received,
    decode_viser_frame,
    encode_viser_message,
    run_experiment,
    staleness_s,
)

BUDGET_KB_S = 300.0
"""The issue's target: bytes per second per browser at the default settings."""


# ------------------------------------------------------------------------------------------ LatestWinsSender


async def _settle() -> None:
    """Let every task that can run, run (event-loop turns only; the fake clock does not move)."""
    for _ in range(50):
        await asyncio.sleep(0)


class _FakeClock:
    """A monotonic clock the test steps: `sleep` returns once `advance` has moved the clock past its end.

    Times are multiples of 1/32 s from 1000 s, exact in binary floating point.
    """

    def __init__(self) -> None:
        self.now = 1000.0
        self._sleepers: list[tuple[float, asyncio.Future[None]]] = []

    def __call__(self) -> float:
        return self.now

    async def sleep(self, seconds: float) -> None:
        if seconds <= 0:
            await asyncio.sleep(0)
            return
        future = asyncio.get_running_loop().create_future()
        self._sleepers.append((self.now + seconds, future))
        await future

    async def advance(self, seconds: float) -> None:
        """Move the clock on by `seconds`, stopping at each sleeper's end to wake it and let the tasks run."""
        target = self.now + seconds
        while True:
            due = [(t, f) for t, f in self._sleepers if t <= target and not f.done()]
            if not due:
                break
            t, future = min(due, key=lambda item: item[0])
            self._sleepers.remove((t, future))
            self.now = max(self.now, t)
            future.set_result(None)
            await _settle()
        self._sleepers = [(t, f) for t, f in self._sleepers if not f.done()]  # cancelled sleepers
        self.now = target
        await _settle()


class _Link:
    """A client link for the sender: records (clock time, value) sent; `send` waits while `open` is clear."""

    def __init__(self, clock: _FakeClock) -> None:
        self.clock = clock
        self.sent: list[tuple[float, object]] = []
        self.open = asyncio.Event()
        self.open.set()

    async def send(self, value: object) -> None:
        await self.open.wait()
        self.sent.append((self.clock(), value))

    @property
    def values(self) -> list[object]:
        return [v for _, v in self.sent]


def _sender(link: _Link, **kwargs) -> LatestWinsSender:
    return LatestWinsSender(link.send, clock=link.clock, sleep=link.clock.sleep, **kwargs)


def _run(coroutine) -> None:
    asyncio.run(asyncio.wait_for(coroutine, 10.0))  # a guard against a hang, not a measurement


def test_a_blocked_send_makes_the_sender_drop_all_but_the_newest_value():
    async def scenario() -> None:
        link = _Link(_FakeClock())
        sender = _sender(link)
        task = asyncio.create_task(sender.run())
        link.open.clear()  # a slow link: the next send blocks
        sender.offer(1)
        await _settle()
        for value in (2, 3, 4):  # offered while 1 is stuck on the link
            sender.offer(value)
        await _settle()
        assert link.values == []
        link.open.set()
        await _settle()
        assert link.values == [1, 4] and sender.sent == 2 and sender.dropped == 2
        task.cancel()

    _run(scenario())


def test_the_rate_cap_spaces_sends_and_still_ends_on_the_newest_value():
    async def scenario() -> None:
        clock = _FakeClock()
        link = _Link(clock)
        sender = _sender(link, min_interval_s=0.125)
        task = asyncio.create_task(sender.run())
        for value in range(50):  # one every 1/32 s for 1.5625 s
            sender.offer(value)
            await _settle()
            await clock.advance(1 / 32)
        await clock.advance(0.25)
        times = [t - 1000.0 for t, _ in link.sent]
        # The first at once, then one per 0.125 s, each the newest offered by then; the last one is 49.
        assert times == [k * 0.125 for k in range(14)], times
        assert link.values == [0, *range(3, 48, 4), 49]
        assert sender.sent == 14 and sender.dropped == 50 - 14
        task.cancel()

    _run(scenario())


def test_with_a_window_the_next_value_waits_for_the_ack_of_the_last():
    async def scenario() -> None:
        clock = _FakeClock()
        link = _Link(clock)
        sender = _sender(link, window=1, key=lambda v: v, ack_timeout_s=0.25)
        task = asyncio.create_task(sender.run())
        sender.offer(1)
        await _settle()
        sender.offer(2)
        sender.offer(3)
        await clock.advance(0.125)
        assert link.values == [1] and sender.in_flight == 1
        assert not sender.ack(7)  # not a value in flight
        assert sender.ack(1)
        await _settle()
        assert link.values == [1, 3] and sender.dropped == 1 and sender.acked == 1
        sent_3 = clock()
        sender.offer(3)  # the value sent last: not again
        sender.offer(4)
        await clock.advance(0.25)  # no ack for 3, but its timeout (0.25 s after it was sent) has not passed
        assert link.values == [1, 3] and sender.ack_timeouts == 0
        await clock.advance(1 / 32)  # now it has: the window no longer holds
        assert link.values == [1, 3, 4] and sender.ack_timeouts == 1
        assert link.sent[-1][0] - sent_3 == pytest.approx(0.25, abs=2e-3)
        task.cancel()

    _run(scenario())


def test_sender_arguments_are_checked():
    with pytest.raises(ValueError, match="window"):
        _sender(_Link(_FakeClock()), window=1)  # acks need a key
    with pytest.raises(ValueError, match="min_interval_s"):
        _sender(_Link(_FakeClock()), min_interval_s=-1.0)


def test_parse_ack_takes_only_an_integer_version():
    assert parse_ack('{"ack": 12}') == 12
    for text in (None, "", "ack", '{"ack": "12"}', '{"ack": true}', "[12]", '{"version": 12}'):
        assert parse_ack(text) is None, text


# ------------------------------------------------------------------------------------------ LinkMonitor


def test_link_monitor_smooths_the_round_trip_with_hysteresis_and_decimates():
    link = LinkMonitor(degraded_rtt_s=0.5, recovered_rtt_s=0.25, duty=0.5, smoothing=0.5, warmup_probes=1)
    assert link.period_s(5.0) == pytest.approx(0.2)  # no probe yet: the client's cap
    assert not link.record(3.0)  # the first probe (the browser still loading) is left out
    assert link.rtt_s is None and link.last_rtt_s == 3.0 and not link.degraded
    assert not link.record(0.05)
    assert link.rtt_s == pytest.approx(0.05)
    assert link.record(1.0)  # one slow probe lifts the average to 0.525 > 0.5: degraded from now
    assert link.rtt_s == pytest.approx(0.525) and link.degraded
    assert link.period_s(5.0) == pytest.approx(2 * 0.525)  # at most half the link's time for updates
    link.record(0.3)  # 0.4125: between the thresholds, still degraded (hysteresis)
    assert link.degraded
    assert link.record(0.0)  # 0.206 < 0.25: recovered
    assert not link.degraded and link.period_s(5.0) == pytest.approx(max(0.2, 2 * link.rtt_s))
    assert link.record(0.1, timed_out=True) and link.degraded and link.timeouts == 1
    with pytest.raises(ValueError):
        LinkMonitor(degraded_rtt_s=0.2, recovered_rtt_s=0.3)
    with pytest.raises(ValueError):
        link.period_s(0.0)


# ------------------------------------------------------------------------------------------ raw clients


def test_viser_wire_errors_name_the_problem():
    with pytest.raises(ValueError, match="16-byte header"):
        decode_viser_frame(b"\x00" * 8)
    with pytest.raises(ValueError, match="compressed bytes"):
        decode_viser_frame((10).to_bytes(8, "little") + (99).to_bytes(8, "little") + b"\x00" * 4)
    with pytest.raises(ValueError, match="'type'"):
        encode_viser_message({"value": 1})


def test_staleness_is_the_time_since_a_newer_state_appeared():
    reference = [Received(t, 100, version=v) for t, v in ((0.0, 1), (1.0, 2), (2.0, 3), (3.0, 4))]
    read = [Received(0.5, 100, version=1), Received(2.5, 100, version=2), Received(3.2, 100, version=4),
            Received(3.3, 10)]  # the last carries no state
    assert staleness_s(read, reference) == pytest.approx([0.0, 0.5, 0.0])


# ------------------------------------------------------------------------------------------ a real browser


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason=f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium)")
def test_a_browser_gets_at_most_300_kb_s_and_slow_readers_get_the_newest_state(console_server):
    url = console_server.url
    interval_s = 1.0
    with httpx.Client(base_url=url, timeout=60.0) as http:
        for path, body in (("/api/pause", None), ("/api/reset", None), ("/api/seek", {"frame": 0})):
            http.post(path, json=body).raise_for_status()
        http.put("/api/params", json={"num_particles": 128}).raise_for_status()  # the shipped default
        try:
            report = run_experiment(url, seconds=20.0, speed=1.0, slow_seconds=7.0, slow_speed=100.0, warmup_s=4.0,
                                    slow_interval_s=interval_s)
        finally:
            http.post("/api/pause")
            http.post("/api/params/reset")
    print(report.format())

    # The budget, per browser, at the default settings while playing at the log's rate.
    baseline = report.baseline
    for channel in ("map", "state", "panels"):
        assert baseline.rate(channel)[1] > 0.3, f"{channel}: nothing received — the console was not playing"
    assert baseline.total_kb_s <= BUDGET_KB_S, report.format()

    # Slow readers read the newest state: a state is out of date by at most the reader's own pause
    # (it waited in the reader's buffer), and one more for the map view, whose update and lag probe
    # may come in two frames; a backlog would grow by a second per read.
    states = {name: [r for r in read if r.version is not None]
              for name, read in (("map", report.slow_map), ("state", report.slow_state))}
    assert len(states["map"]) >= 3 and len(states["state"]) >= 5, states
    # The slack is generous (a loaded two-core machine schedules late): a backlog grows by about a second
    # per read, so after the reads here it is past these bounds whatever the machine's load.
    slack_s = 1.5
    assert max(report.state_staleness_s) <= interval_s + slack_s, report.state_staleness_s
    # The map view's first read may still carry the scene sent at connect (seen: 3.9 s, then 1.9, 1.0 s):
    # a backlog grows read by read, so the bound holds from the second read on.
    assert max(report.map_staleness_s[1:]) <= 2 * interval_s + slack_s, report.map_staleness_s

    # … while the normal page and the filter keep their rates. Identical phases differ by ±25 % on a
    # shared two-core machine (the browser's software WebGL and the filter share it), so the bound is
    # half: it catches a stall, not noise.
    for channel in ("map", "state"):
        before, after = report.before_slow.rate(channel)[1], report.with_slow.rate(channel)[1]
        assert after >= 0.5 * before, (channel, before, after)
    before, after = report.filter_rate_hz
    assert math.isfinite(before) and after >= 0.5 * before, report.filter_rate_hz

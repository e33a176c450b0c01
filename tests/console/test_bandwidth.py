"""Bandwidth over a thin link: the latest-wins sender, the link monitor, and a real browser's traffic.

The last test measures a real console (`console_server`) with Debian's Chromium (headless, Playwright):
the bytes per second the page receives at the default settings while playing, and what two slow raw
readers (one message a second, on the map view's websocket and on the state stream) read while the
normal page and the filter keep their rates.
"""

from __future__ import annotations

import asyncio
import math
import time

import httpx
import pytest

from app.console.bandwidth import (
    CHROMIUM,
    LatestWinsSender,
    LinkMonitor,
    Received,
    decode_viser_frame,
    encode_viser_message,
    parse_ack,
    run_experiment,
    staleness_s,
)

BUDGET_KB_S = 300.0
"""The issue's target: bytes per second per browser at the default settings."""


# ------------------------------------------------------------------------------------------ LatestWinsSender


class _Link:
    """A client link for the sender: records what was sent; `send` waits while the link is `blocked`."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, object]] = []
        self.open = asyncio.Event()
        self.open.set()

    async def send(self, value: object) -> None:
        await self.open.wait()
        self.sent.append((time.monotonic(), value))

    @property
    def values(self) -> list[object]:
        return [v for _, v in self.sent]


async def _settle(seconds: float = 0.05) -> None:
    await asyncio.sleep(seconds)


def _run(coroutine) -> None:
    asyncio.run(asyncio.wait_for(coroutine, 10.0))


def test_a_blocked_send_makes_the_sender_drop_all_but_the_newest_value():
    async def scenario() -> None:
        link = _Link()
        sender = LatestWinsSender(link.send)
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
        link = _Link()
        sender = LatestWinsSender(link.send, min_interval_s=0.1)
        task = asyncio.create_task(sender.run())
        for value in range(50):  # one every 10 ms for 0.5 s
            sender.offer(value)
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        times = [t for t, _ in link.sent]
        assert 4 <= len(times) <= 7, link.values
        assert min(b - a for a, b in zip(times, times[1:])) >= 0.1 - 0.005
        assert link.values[-1] == 49 and sender.dropped == 50 - len(times)
        task.cancel()

    _run(scenario())


def test_with_a_window_the_next_value_waits_for_the_ack_of_the_last():
    async def scenario() -> None:
        link = _Link()
        sender = LatestWinsSender(link.send, window=1, key=lambda v: v, ack_timeout_s=0.3)
        task = asyncio.create_task(sender.run())
        sender.offer(1)
        await _settle()
        sender.offer(2)
        sender.offer(3)
        await _settle()
        assert link.values == [1] and sender.in_flight == 1
        assert not sender.ack(7)  # not a value in flight
        assert sender.ack(1)
        await _settle()
        assert link.values == [1, 3] and sender.dropped == 1
        sender.offer(3)  # the value sent last: not again
        sender.offer(4)
        await _settle()
        assert link.values == [1, 3]
        await asyncio.sleep(0.35)  # no ack: after the timeout the window no longer holds
        assert link.values == [1, 3, 4] and sender.ack_timeouts == 1
        task.cancel()

    _run(scenario())


def test_sender_arguments_are_checked():
    with pytest.raises(ValueError, match="window"):
        LatestWinsSender(_Link().send, window=1)  # acks need a key
    with pytest.raises(ValueError, match="min_interval_s"):
        LatestWinsSender(_Link().send, min_interval_s=-1.0)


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
    slack_s = 0.6  # scheduling on a loaded two-core machine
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

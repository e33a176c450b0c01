"""Playback pacing on a fake clock: frames due at the log's rate × speed, catching up when late, the achieved rate."""

from __future__ import annotations

import pytest

from app.console.playback import LATE_S, PlaybackPacer


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_frames_are_due_at_the_logs_rate_times_the_speed():
    clock = FakeClock()
    pacer = PlaybackPacer(clock)
    pacer.rebase(10.0)  # frame at stamp 10 s, now
    assert pacer.due(10.5, speed=1.0) == pytest.approx(100.5)
    assert pacer.due(10.5, speed=2.0) == pytest.approx(100.25)
    assert pacer.wait_s(10.5, speed=1.0) == pytest.approx(0.5)
    clock.now = 100.4
    assert pacer.wait_s(10.5, speed=1.0) == pytest.approx(0.1)
    clock.now = 101.0
    assert pacer.wait_s(10.5, speed=1.0) == 0.0  # late: due now


def test_a_late_frame_becomes_the_anchor_instead_of_a_catch_up_burst():
    clock = FakeClock()
    pacer = PlaybackPacer(clock)
    pacer.rebase(0.0)
    clock.now += 0.1 + LATE_S / 2  # a little late: keep the anchor (the next frames catch up)
    pacer.catch_up(0.1, speed=1.0)
    assert pacer.due(0.2, speed=1.0) == pytest.approx(100.2)
    clock.now = 100.1 + 2 * LATE_S  # too late: the frame is the new anchor
    pacer.catch_up(0.1, speed=1.0)
    assert pacer.due(0.2, speed=1.0) == pytest.approx(clock.now + 0.1)


def test_the_achieved_rate_is_measured_over_the_last_frames():
    clock = FakeClock()
    pacer = PlaybackPacer(clock, window=5)
    assert pacer.rate_hz() is None
    for _ in range(10):
        pacer.processed()
        clock.now += 0.125
    assert pacer.rate_hz() == pytest.approx(8.0)
    pacer.clear()
    assert pacer.rate_hz() is None

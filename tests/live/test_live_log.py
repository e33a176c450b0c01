"""LiveLog: a growing Log filled from the latest-wins slot, stepped by the RunStepper."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from bevpf_core.data.frame import Log
from bevpf_core.data.rosbag_reader import BagLog
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.live import FrameAssembler, FrameReleasedError, FrameSlot, IngestMessage, LiveLog, codec
from bevpf_core.live.schema import CameraInfoHeader, DepthHeader, OdometryHeader, RgbHeader
from bevpf_core.localization.baselines import DeadReckoningLocalizer
from bevpf_core.localization.runner import RunStepper

from .conftest import make_frame


def test_wait_for_takes_the_latest_frame_and_counts_the_dropped_ones():
    slot = FrameSlot()
    live = LiveLog(slot, metadata={"name": "robot"})
    assert isinstance(live, Log) and len(live) == 0 and live.metadata == {"name": "robot", "live": True}
    assert not live.wait_for(0, timeout=0.01)
    for k in range(3):
        slot.put(make_frame(10.0 + k, (k, 0, 0), seed=k))
    assert live.wait_for(0, timeout=0) and len(live) == 1
    assert live[0].timestamp_s == 12.0 and live[0].index == 0 and slot.dropped == 2
    slot.put(make_frame(13.0))
    assert live.wait_for(1, timeout=0) and live[-1].index == 1
    np.testing.assert_array_equal(live.timestamps_s, [12.0, 13.0])
    assert live.wait_for(0) and not live.wait_for(2, timeout=0.01)
    with pytest.raises(IndexError, match="2 frames so far"):
        live[2]
    with pytest.raises(ValueError, match="not after"):
        live.append(make_frame(13.0))


def test_a_waiting_pipeline_wakes_on_a_frame_and_on_close():
    slot = FrameSlot()
    live = LiveLog(slot)
    results = []
    waiter = threading.Thread(target=lambda: results.append(live.wait_for(0, timeout=10.0)))
    waiter.start()
    time.sleep(0.05)
    slot.put(make_frame(1.0))
    waiter.join(timeout=5.0)
    assert results == [True]
    waiter = threading.Thread(target=lambda: results.append(live.wait_for(1, timeout=10.0)))
    waiter.start()
    time.sleep(0.05)
    start = time.monotonic()
    live.close()
    waiter.join(timeout=5.0)
    assert results == [True, False] and time.monotonic() - start < 1.0
    assert not slot.put(make_frame(2.0)) and len(live) == 1  # closed: nothing more comes in


def test_the_memory_budget_releases_the_oldest_images():
    frame_bytes = make_frame(0.0).rgb.nbytes + make_frame(0.0).depth_m.nbytes
    slot = FrameSlot()
    live = LiveLog(slot, memory_budget_bytes=int(3.5 * frame_bytes))
    for k in range(6):
        live.append(make_frame(float(k)))
    assert live.released == 3 and len(live) == 6 and live.timestamps_s[0] == 0.0
    with pytest.raises(FrameReleasedError, match="frame 2 was released"):
        live[2]
    assert live[3].timestamp_s == 3.0
    tiny = LiveLog(FrameSlot(), memory_budget_bytes=1)
    for k in range(4):
        tiny.append(make_frame(float(k)))
    assert tiny.released == 2 and tiny[2].index == 2 and tiny[3].index == 3  # the last two always stay


def _feed_bag_frames(assembler: FrameAssembler, log: BagLog, indices) -> None:
    """Stream frames of a bag into an assembler the way a robot would (camera info, odometry, images)."""
    first = log[indices[0]]
    h, w = first.rgb.shape[:2]
    assembler.submit(IngestMessage(CameraInfoHeader(
        stamp_ns=0, width=w, height=h, K=first.K.tolist(), T_robot_camera=first.T_robot_camera.tolist())))
    for i in indices:
        f = log[i]
        t = round(f.timestamp_s * 1e9)
        assembler.submit(IngestMessage(OdometryHeader(stamp_ns=t, x=f.odom_pose[0], y=f.odom_pose[1],
                                                      yaw=f.odom_pose[2])))
        assembler.submit(IngestMessage(RgbHeader(stamp_ns=t, encoding="png"), codec.encode_rgb(f.rgb, "png")))
        assembler.submit(IngestMessage(DepthHeader(stamp_ns=t, encoding="png16"), codec.encode_depth(f.depth_m)))


def test_a_run_stepper_steps_through_live_frames_as_they_come(live_world, live_bag):
    geomap = GeoMap.open(live_world / "aerial.tif")
    recorded = BagLog.open(live_bag)
    assembler = FrameAssembler(utm_epsg=geomap.epsg, bounds_utm=geomap.bounds_utm)
    live = LiveLog(assembler.slot, metadata={"utm_epsg": geomap.epsg})
    stepper = RunStepper(live, geomap, DeadReckoningLocalizer())

    _feed_bag_frames(assembler, recorded, [0])
    assert live.wait_for(0, timeout=1.0)
    stepper.start(0, recorded[0].gt_pose_utm)
    assert stepper.at_end  # nothing newer yet
    _feed_bag_frames(assembler, recorded, [1, 2, 3])  # the pipeline was busy: 1 and 2 are dropped
    assert live.wait_for(stepper.index + 1, timeout=1.0)
    result = stepper.step()
    assert result.index == 1 and live[1].timestamp_s == pytest.approx(recorded[3].timestamp_s, abs=1e-6)
    assert assembler.stats().frames_dropped == 2
    # Dead reckoning over the skipped frames is the recorded log's: the increment spans all of them.
    direct = RunStepper(recorded, geomap, DeadReckoningLocalizer())
    direct.start(0, recorded[0].gt_pose_utm)
    for _ in range(3):
        expected = direct.step()
    np.testing.assert_allclose(result.pose_utm, expected.pose_utm, atol=1e-6)
    np.testing.assert_array_equal(live[1].rgb, recorded[3].rgb)
    recorded.close()

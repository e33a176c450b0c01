"""Bad frames never stop the session: corrupt images, NaN / inf / empty depth, stamps going backwards,
odometry jumps and frames off the map, NaN weights, a non-finite estimate."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from app.console.commands import Initialise, LoadLog, Play, SetParams, SetSpeed, StepForward
from app.console.session import ConsoleSession, load_network
from bevpf_core.config import SourceConfig
from bevpf_core.data import FrameList, open_log

from .conftest import wait_until

TIMEOUT_S = 60.0


def run(session, command):
    return session.submit(command).result(TIMEOUT_S)


def start_at_gt(session):
    return run(session, Initialise(tuple(float(v) for v in session.snapshot().frame.gt_pose_utm)))


def corrupt_copy(src: Path, dst: Path, frames: set[int]) -> Path:
    """A copy of a ROS 2 bag whose RGB images (JPEG) of the given frames are cut to half their bytes."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    rgb_topic = SourceConfig().topics.rgb
    with AnyReader([src], default_typestore=typestore) as reader:
        writer = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        connections: dict[str, object] = {}
        k = -1
        for conn, stamp, raw in reader.messages():
            if conn.topic not in connections:
                connections[conn.topic] = writer.add_connection(conn.topic, conn.msgtype, typestore=typestore)
            if conn.topic == rgb_topic:
                k += 1
                if k in frames:
                    msg = typestore.deserialize_cdr(raw, conn.msgtype)
                    msg.data = msg.data[: len(msg.data) // 2]
                    raw = typestore.serialize_cdr(msg, conn.msgtype)
            writer.write(connections[conn.topic], stamp, raw)
        writer.close()
    sidecar = yaml.safe_load(Path(f"{src}.yaml").read_text())
    sidecar["metadata"]["map_path"] = str((src.parent / sidecar["metadata"]["map_path"]).resolve())
    Path(f"{dst}.yaml").write_text(yaml.safe_dump(sidecar))
    return dst


def test_a_corrupt_jpeg_in_a_bag_is_skipped_and_playback_goes_on(make_session, console_world, tmp_path):
    corrupt_copy(console_world / "bags" / "route_00", tmp_path / "corrupt", {4})
    session = make_session(data_root=tmp_path)
    run(session, SetSpeed(100))
    run(session, LoadLog("corrupt"))
    start_at_gt(session)
    for _ in range(3):
        before = run(session, StepForward())
    skipped = run(session, StepForward())
    assert skipped.frame_index == 4 and "frame 4 skipped" in skipped.message and "does not decode" in skipped.message
    assert skipped.status == "ready" and skipped.faults["frames_skipped"] == 1
    assert skipped.result is before.result  # the filter state is untouched: still frame 3's
    assert skipped.history.frame.tolist() == [0, 1, 2, 3] and skipped.frame is None
    run(session, Play())
    wait_until(lambda: session.snapshot().status == "at_end", TIMEOUT_S, "the end of the log")
    end = session.snapshot()
    assert end.history.frame.tolist() == [i for i in range(end.num_frames) if i != 4]
    assert np.isfinite(end.history.est_utm).all() and session.worker_alive


def bad_frames_log(log) -> FrameList:
    """The bag's frames with faults: NaN / inf / negative depth (3), empty depth (5), a stamp going back (7),
    a 500 m odometry glitch that sends the particles off the map and back (9), NaN odometry (11), a grey
    image (13), an odometry pose so large its increment overflows (15)."""
    frames = [log[i] for i in range(len(log))]

    def change(i: int, **fields) -> None:
        frames[i] = dataclasses.replace(frames[i], **fields)

    depth = frames[3].depth_m.copy()
    depth[:10], depth[10:20], depth[20:22] = np.nan, np.inf, -1.0
    change(3, depth_m=depth)
    change(5, depth_m=np.zeros_like(frames[5].depth_m))
    change(7, timestamp_s=frames[6].timestamp_s - 0.3)
    change(9, odom_pose=frames[9].odom_pose + np.array([500.0, 0.0, 0.0]))
    change(11, odom_pose=np.array([frames[11].odom_pose[0], np.nan, frames[11].odom_pose[2]]))
    change(13, rgb=np.ascontiguousarray(frames[13].rgb[..., 0]))
    change(15, odom_pose=np.array([1e300, frames[15].odom_pose[1], frames[15].odom_pose[2]]))
    return FrameList(frames, metadata={"name": "bad_frames"})


def test_bad_frames_are_cleaned_or_skipped_and_the_filter_goes_on(console_config, console_world, console_checkpoint):
    log = bad_frames_log(open_log(console_world / "bags" / "route_00"))
    with ConsoleSession.open(console_config, log, console_checkpoint) as session:
        start_at_gt(session)
        snaps = {0: session.snapshot()}
        for k in range(1, 20):
            snaps[k] = run(session, StepForward())
            assert snaps[k].frame_index == k and snaps[k].status == "ready", snaps[k].message
        end = snaps[19]
        assert dict(end.faults) == {"frames_skipped": 3, "estimate_recoveries": 0, "degenerate_updates": 0,
                                    "depth_cleaned": 1}
        for k, what in ((11, "odom_pose must be a finite"), (13, "rgb must be a non-empty (H, W, 3) uint8"),
                        (15, "odometry increment must be finite")):
            assert f"frame {k} skipped" in snaps[k].message and what in snaps[k].message
            assert snaps[k].result is snaps[k - 1].result  # nothing of the bad frame reached the filter
        assert end.history.frame.tolist() == [k for k in range(20) if k not in (11, 13, 15)]
        west, south, east, north = session.geomap.bounds_utm
        x9 = snaps[9].result.pose_utm[0]
        assert not west <= x9 <= east  # the glitch sent the estimate off the map; it came back
        err = np.hypot(*(end.history.est_utm[-1, :2] - end.history.gt_utm[-1, :2]))
        assert err < 10.0 and np.isfinite(end.history.est_utm).all()
        assert snaps[7].timestamp_s < snaps[6].timestamp_s  # the stamp going back was processed
        depth = session.snapshot().frame.depth_m
        assert np.isfinite(depth).all()
        assert session.worker_alive


def test_nan_weights_are_ignored_and_shown(console_config, console_world, console_checkpoint):
    """A network that scores NaN (here: a NaN weight) leaves the weights as they were; each frame is an event."""
    net, config = load_network(console_checkpoint, console_config)
    with torch.no_grad():
        next(net.parameters()).fill_(float("nan"))
    with ConsoleSession(config, console_world / "bags" / "route_00", net=net) as session:
        first = start_at_gt(session)
        snap = run(session, StepForward())
        assert snap.faults["degenerate_updates"] == 2 and "observation ignored" in snap.events[-1]
        weights = snap.result.particles.log_weights
        assert torch.isfinite(weights).all() and torch.allclose(weights, first.result.particles.log_weights)
        assert np.isfinite(snap.result.pose_utm).all()


def test_a_non_finite_estimate_reinitialises_around_the_last_finite_one(make_session):
    """A resampling jitter of 1e200 m (finite, so accepted) sends the particles to infinity: every next
    estimate would be NaN; the session re-initialises around the last finite estimate instead."""
    session = make_session()
    start_at_gt(session)
    run(session, SetParams({"resample_jitter": [1e200, 1e200, 0.1], "ess_threshold_frac": 1.0}))
    good = run(session, StepForward())
    snap = run(session, StepForward())
    assert snap.faults["estimate_recoveries"] == 1
    assert "is not finite: re-initialised around the last finite estimate (frame 1)" in snap.message
    moved = np.hypot(*(snap.result.pose_utm[:2] - good.result.pose_utm[:2]))
    assert moved < 5.0 and np.isfinite(snap.history.est_utm).all() and snap.init_frame == 2


@pytest.mark.parametrize("values, what", [
    ({"num_particles": 10**9}, "at most 65536"),
    ({"tau_alpha": float("inf")}, "'tau_alpha': Input should be a finite number"),
    ({"motion_noise_frac": [0.1, float("nan"), 0.1]}, r"'motion_noise_frac\.1': Input should be a finite number"),
    ({"init_sigma_xy_m": 1e308}, "'init_sigma_xy_m': Input should be less than or equal to 10000"),
])
def test_parameters_that_would_break_the_filter_are_refused(make_session, values, what):
    from app.console.commands import InvalidCommand

    session = make_session()
    with pytest.raises(InvalidCommand, match=what):
        run(session, SetParams(values))
    assert session.worker_alive

"""FrameAssembler: pairing, odometry integration and interpolation, every refusal by name, latest-wins
drops, re-anchoring after an odometry reset, and fuzzed message streams whose counters add up."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
import torch
from hypothesis import event, given, settings
from hypothesis import strategies as st

from bevpf_core.config.schema import SourceConfig
from bevpf_core.geo.utm import latlon_to_utm, utm_to_latlon
from bevpf_core.geometry import se2
from bevpf_core.live import codec
from bevpf_core.live.assembler import AssemblerConfig, FrameAssembler
from bevpf_core.live.schema import (
    CameraInfoHeader,
    DepthHeader,
    GpsHeader,
    IngestMessage,
    OdometryHeader,
    RgbHeader,
    encode_message,
)

from .conftest import K_SMALL, T_ROBOT_CAMERA

MS = 1_000_000
S = 1_000_000_000
T0 = 1_692_090_000 * S  # a realistic epoch: float64 seconds would not hold these stamps exactly
RGB = np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
RGB_PNG = codec.encode_rgb(RGB, "png")
DEPTH = np.full((24, 32), 5.0, np.float32)
DEPTH_PNG = codec.encode_depth(DEPTH, "png16")
UTM17 = 32617
SPARSE = SourceConfig(interp_tolerance_s=5.0)  # for tests whose odometry comes seconds apart


def rgb(t, payload=RGB_PNG, encoding="png"):
    return IngestMessage(RgbHeader(stamp_ns=t, encoding=encoding), payload)


def depth(t, payload=DEPTH_PNG):
    return IngestMessage(DepthHeader(stamp_ns=t, encoding="png16"), payload)


def odom(t, x, y=0.0, yaw=0.0):
    return IngestMessage(OdometryHeader(stamp_ns=t, x=x, y=y, yaw=yaw))


def info(t=T0, width=32, height=24, T=T_ROBOT_CAMERA, K=None):
    K = K_SMALL if K is None else K
    return IngestMessage(CameraInfoHeader(stamp_ns=t, width=width, height=height, K=np.asarray(K).tolist(),
                                          T_robot_camera=None if T is None else np.asarray(T).tolist()))


def gps(t, lat, lon, has_fix=True):
    return IngestMessage(GpsHeader(stamp_ns=t, latitude_deg=lat, longitude_deg=lon, has_fix=has_fix,
                                   cov_en_m2=[[4.0, 0.0], [0.0, 4.0]]))


def feed(assembler, *messages):
    return [assembler.submit(m) for m in messages]


def assert_counts_add_up(a: FrameAssembler):
    s = a.stats()
    assert sum(s.received.values()) == sum(s.accepted.values()) + sum(s.rejected.values()) + s.pending, s
    assert s.frames_emitted == s.accepted.get("rgb", 0) == s.accepted.get("depth", 0)
    assert s.frames_emitted == s.frames_taken + s.frames_dropped + int(a.slot.pending)


def test_a_frame_takes_the_odometry_interpolated_at_its_stamp():
    a = FrameAssembler(utm_epsg=UTM17)
    feed(a, info(), odom(T0, 0.0), odom(T0 + 100 * MS, 1.0, 0.0, 0.2))
    outcomes = feed(a, rgb(T0 + 50 * MS), depth(T0 + 50 * MS))
    assert [o.status for o in outcomes] == ["pending", "accepted"] and outcomes[1].frames_emitted == 1
    frame = a.slot.take(timeout=0)
    expected = se2.interpolate(torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64),
                               torch.tensor([1.0, 0.0, 0.2], dtype=torch.float64), 0.5).numpy()
    np.testing.assert_allclose(frame.odom_pose, expected, atol=1e-12)
    assert frame.timestamp_s == pytest.approx((T0 + 50 * MS) / S, abs=1e-6)
    np.testing.assert_array_equal(frame.rgb, RGB)
    np.testing.assert_allclose(frame.depth_m, DEPTH, atol=1e-6)
    np.testing.assert_array_equal(frame.K, K_SMALL)
    np.testing.assert_array_equal(frame.T_robot_camera, T_ROBOT_CAMERA)
    assert frame.gt_pose_utm is None and frame.gps is None
    assert_counts_add_up(a)


def test_every_odometry_message_is_integrated_frames_sit_on_the_true_arc():
    """100 Hz odometry on a circle of radius 10 m and 10 Hz frames: the geodesic interpolation between
    neighbouring odometry samples is exact for constant-curvature motion, so each frame lands on the circle."""
    a = FrameAssembler()
    feed(a, info())
    speed, radius = 2.0, 10.0

    def pose(t_s):
        phi = speed * t_s / radius
        return radius * math.sin(phi), radius * (1 - math.cos(phi)), phi

    frame_times = []
    for k in range(301):
        t = T0 + k * 10 * MS
        feed(a, odom(t, *pose(k * 0.01)))
        if k % 10 == 3 and k < 290:  # frames between odometry samples
            tf = t + 4 * MS
            frame_times.append(tf)
            feed(a, rgb(tf), depth(tf))
    s = a.stats()
    assert s.accepted["odometry"] == 301 and s.frames_emitted == len(frame_times) == 29
    assert s.frames_dropped == 28  # nobody took them: latest wins
    last = a.slot.take(timeout=0)
    np.testing.assert_allclose(last.odom_pose, pose((frame_times[-1] - T0) / S), atol=1e-9)
    assert_counts_add_up(a)


def test_frames_wait_for_odometry_then_go_out_in_order():
    a = FrameAssembler()
    feed(a, info(), odom(T0, 0.0))
    for k in (1, 2):
        feed(a, rgb(T0 + k * 100 * MS), depth(T0 + k * 100 * MS))
    assert a.stats().pending == 4 and not a.slot.pending
    out = feed(a, odom(T0 + 150 * MS, 1.5))
    assert out[0].frames_emitted == 1
    out = feed(a, odom(T0 + 250 * MS, 2.5))
    assert out[0].frames_emitted == 1
    assert a.slot.take(timeout=0).odom_pose[0] == pytest.approx(2.0)
    assert a.stats().frames_dropped == 1


def test_pairing_tolerance_and_unpaired_images():
    a = FrameAssembler(SourceConfig(depth_pair_tolerance_s=0.02, interp_tolerance_s=5.0))
    feed(a, info(), odom(T0, 0.0), odom(T0 + S, 1.0))
    feed(a, rgb(T0 + 100 * MS))
    out = feed(a, depth(T0 + 130 * MS))  # 30 ms after: no pair, and later depth can only be later
    assert out[0].status == "pending" and [r.reason for r in out[0].rejections] == ["rgb.no_depth"]
    feed(a, rgb(T0 + 200 * MS))  # the depth at 130 ms can no longer pair either
    feed(a, depth(T0 + 215 * MS))  # pairs with the RGB at 200 ms (15 ms)
    s = a.stats()
    assert s.rejected == {"depth.unpaired": 1, "rgb.no_depth": 1} and s.frames_emitted == 1
    assert_counts_add_up(a)


def test_pending_buffers_are_bounded():
    a = FrameAssembler(config=AssemblerConfig(max_pending_images=3))
    feed(a, info(), *(rgb(T0 + k * 100 * MS) for k in range(5)))  # no depth ever: the 2 oldest go
    assert a.stats().rejected == {"rgb.no_depth": 2} and a.stats().pending == 3
    b = FrameAssembler(config=AssemblerConfig(max_pending_images=3))
    feed(b, info())
    for k in range(5):  # pairs, but no odometry: the 2 oldest pairs go
        feed(b, rgb(T0 + k * 100 * MS), depth(T0 + k * 100 * MS))
    assert b.stats().rejected == {"rgb.no_odometry": 2, "depth.no_odometry": 2} and b.stats().pending == 6
    assert_counts_add_up(a)
    assert_counts_add_up(b)


def test_frame_level_refusals_are_named():
    def run(source=SPARSE, *messages):
        a = FrameAssembler(source)
        feed(a, odom(T0, 0.0), odom(T0 + 300 * MS, 3.0), *messages, rgb(T0 + 100 * MS), depth(T0 + 100 * MS))
        assert_counts_add_up(a)
        return a.stats()

    assert run().rejected == {"rgb.no_intrinsics": 1, "depth.no_intrinsics": 1}
    assert run(SPARSE, info(T=None)).rejected == {"rgb.no_extrinsic": 1, "depth.no_extrinsic": 1}
    assert run(SPARSE, info(width=64, height=48)).rejected == {
        "rgb.intrinsics_size_mismatch": 1, "depth.intrinsics_size_mismatch": 1}
    # The source config's K and T need no camera_info.
    configured = SourceConfig(K=K_SMALL.tolist(), T_robot_camera=T_ROBOT_CAMERA.tolist(), interp_tolerance_s=5.0)
    assert run(configured).frames_emitted == 1
    # Odometry 300 ms apart is beyond interp_tolerance_s = 0.2 s.
    assert run(SourceConfig(interp_tolerance_s=0.2), info()).rejected == {
        "rgb.odometry_gap": 1, "depth.odometry_gap": 1}
    a = FrameAssembler(SPARSE)
    feed(a, info(), odom(T0, 0.0), odom(T0 + S, 1.0), rgb(T0 + 100 * MS),
         depth(T0 + 100 * MS, codec.encode_depth(np.ones((12, 16)), "png16")))
    assert a.stats().rejected == {"rgb.pair_size_mismatch": 1, "depth.pair_size_mismatch": 1}
    assert_counts_add_up(a)


def test_stamps_going_backwards_are_refused_per_stream():
    a = FrameAssembler(utm_epsg=UTM17)
    feed(a, info(), odom(T0 + 800 * MS, 0.8), odom(T0 + S, 1.0), odom(T0 + S, 1.0), odom(T0 + 500 * MS, 0.5))
    feed(a, rgb(T0 + 900 * MS), rgb(T0 + 800 * MS), depth(T0 + 900 * MS), depth(T0 + 900 * MS))
    feed(a, gps(T0 + S, 40.45, -79.78), gps(T0 + S - 1, 40.45, -79.78))
    s = a.stats()
    assert s.rejected == {"odometry.stamp_not_increasing": 2, "rgb.stamp_not_increasing": 1,
                          "depth.stamp_not_increasing": 1, "gps.stamp_not_increasing": 1}
    assert s.frames_emitted == 1
    assert_counts_add_up(a)


def test_an_image_far_ahead_of_the_odometry_is_refused():
    a = FrameAssembler(config=AssemblerConfig(max_stamp_leap_s=10.0))
    feed(a, info(), odom(T0, 0.0))
    out = feed(a, rgb(T0 + 11 * S))
    assert out[0].rejections[0].reason == "rgb.stamp_ahead_of_odometry"
    feed(a, rgb(T0 + S))  # a later sane stamp still works: the bad one did not advance the stream
    assert a.stats().pending == 1


def test_an_odometry_glitch_is_refused_and_the_track_goes_on():
    a = FrameAssembler()
    feed(a, info(), odom(T0, 0.0), odom(T0 + 100 * MS, 0.2))
    out = feed(a, odom(T0 + 200 * MS, 500.0))  # 5 km/s
    assert out[0].status == "pending"
    feed(a, odom(T0 + 300 * MS, 0.6), rgb(T0 + 250 * MS), depth(T0 + 250 * MS))
    s = a.stats()
    assert s.rejected == {"odometry.jump": 1} and s.odometry_reanchors == 0
    assert a.slot.take(timeout=0).odom_pose[0] == pytest.approx(0.5)  # 3/4 of the way from 0.2 to 0.6
    # A stamp far in the future (a clock glitch) is held back the same way and does not block the stream.
    out = feed(a, odom(T0 + 10**6 * S, 0.7), odom(T0 + 400 * MS, 0.8))
    assert out[1].status == "accepted" and a.stats().rejected["odometry.jump"] == 2
    assert_counts_add_up(a)


def test_an_odometry_reset_is_joined_on_with_zero_motion():
    a = FrameAssembler(config=AssemblerConfig(reanchor_after=3))
    feed(a, info())
    for k in range(5):  # driving along x at 1 m/s, 10 Hz
        feed(a, odom(T0 + k * 100 * MS, 0.1 * k, 0.0, 0.0))
    # The robot's odometry restarts somewhere else, facing 2.5 rad, and goes on at 1 m/s along its heading.
    heading = 2.5
    restart = [odom(T0 + (5 + k) * 100 * MS, 100 + 0.1 * k * math.cos(heading), 50 + 0.1 * k * math.sin(heading),
                    heading) for k in range(4)]
    outcomes = feed(a, *restart)
    assert [o.status for o in outcomes] == ["pending", "pending", "accepted", "accepted"]
    assert a.stats().odometry_reanchors == 1 and a.stats().rejected == {}
    feed(a, rgb(T0 + 750 * MS), depth(T0 + 750 * MS))
    frame = a.slot.take(timeout=0)
    # Integrated: at the restart (500 ms) the pose is the last one before it, (0.4, 0, 0) — zero motion
    # across the jump — and the 0.25 m driven since then are along the integrated heading 0.
    np.testing.assert_allclose(frame.odom_pose, [0.4 + 0.25, 0.0, 0.0], atol=1e-9)
    assert_counts_add_up(a)


def test_gps_fixes_are_projected_held_or_interpolated_and_checked():
    e0, n0 = 603100.0, 4478900.0
    lat, lon = (float(v) for v in utm_to_latlon(e0, n0, UTM17))
    lat2, lon2 = (float(v) for v in utm_to_latlon(e0 + 10.0, n0, UTM17))
    bounds = (603000.0, 4478800.0, 603200.0, 4479000.0)
    a = FrameAssembler(SourceConfig(gps_interp_tolerance_s=1.0, interp_tolerance_s=5.0), utm_epsg=UTM17,
                       bounds_utm=bounds,
                       config=AssemblerConfig(map_margin_m=50.0))
    feed(a, info(), odom(T0, 0.0), odom(T0 + 5 * S, 5.0))
    feed(a, gps(T0, lat, lon), rgb(T0 + 500 * MS), depth(T0 + 500 * MS))
    held = a.slot.take(timeout=0).gps
    np.testing.assert_allclose(held.xy_utm, [e0, n0], atol=1e-6)
    assert held.epsg == UTM17 and held.cov_xy_m2[0, 0] == 4.0
    feed(a, gps(T0 + S, lat2, lon2), rgb(T0 + 1500 * MS), depth(T0 + 1500 * MS))
    assert a.slot.take(timeout=0).gps.xy_utm[0] == pytest.approx(e0 + 10.0, abs=1e-6)  # held 0.5 s
    feed(a, rgb(T0 + 2100 * MS), depth(T0 + 2100 * MS))
    assert a.slot.take(timeout=0).gps is None  # 1.1 s after the last fix
    # A frame between two fixes (sent before the frame's images) is interpolated.
    feed(a, gps(T0 + 3 * S, lat, lon), gps(T0 + 3500 * MS, lat2, lon2), rgb(T0 + 3250 * MS), depth(T0 + 3250 * MS))
    assert a.slot.take(timeout=0).gps.xy_utm[0] == pytest.approx(e0 + 5.0, abs=1e-3)
    far_lat, far_lon = (float(v) for v in utm_to_latlon(e0 + 1000.0, n0, UTM17))
    out = feed(a, gps(T0 + 4 * S, far_lat, far_lon), gps(T0 + 4100 * MS, lat, lon, has_fix=False))
    assert [o.rejections[0].reason for o in out] == ["gps.outside_map", "gps.no_fix"]
    assert_counts_add_up(a)


def test_gps_takes_the_first_fix_zone_and_refuses_the_poles():
    a = FrameAssembler(SPARSE)
    feed(a, info(), odom(T0, 0.0), odom(T0 + S, 1.0))
    feed(a, gps(T0, 42.375812, -71.147395), rgb(T0 + 100 * MS), depth(T0 + 100 * MS))  # the Husky bag's first fix
    fix = a.slot.take(timeout=0).gps
    e, n, _ = latlon_to_utm(42.375812, -71.147395, 32619)
    assert fix.epsg == 32619 and np.allclose(fix.xy_utm, [float(e), float(n)])
    b = FrameAssembler()
    assert feed(b, gps(T0, 85.0, 0.0))[0].rejections[0].reason == "gps.outside_utm"  # no zone beyond 84° N


def test_camera_info_is_validated():
    a = FrameAssembler()
    bad_T = np.eye(4)
    bad_T[0, 0] = 2.0
    out = feed(a, info(K=np.zeros((3, 3))), info(T=bad_T))
    assert [o.rejections[0].reason for o in out] == ["camera_info.invalid_K", "camera_info.invalid_extrinsic"]
    with pytest.raises(ValueError, match="T_robot_camera"):
        FrameAssembler(SourceConfig(T_robot_camera=bad_T.tolist()))


def test_latest_wins_and_reset():
    a = FrameAssembler(SPARSE)
    feed(a, info(), odom(T0, 0.0), odom(T0 + S, 1.0))
    for k in range(1, 4):
        feed(a, rgb(T0 + k * 100 * MS), depth(T0 + k * 100 * MS))
    assert a.stats().frames_dropped == 2
    assert a.slot.take(timeout=0).odom_pose[0] == pytest.approx(0.3)
    feed(a, rgb(T0 + 500 * MS), odom(T0 + 1100 * MS, 900.0))  # one image and one held odometry pending
    a.reset()
    s = a.stats()
    assert s.pending == 0 and s.rejected == {"rgb.reset": 1, "odometry.reset": 1}
    feed(a, rgb(T0), depth(T0))  # streams start afresh: earlier stamps are fine; the pair waits for odometry
    assert a.stats().pending == 2 and a.stats().rejected == {"rgb.reset": 1, "odometry.reset": 1}
    assert_counts_add_up(a)


def test_submitting_from_many_threads_keeps_the_counters_consistent():
    a = FrameAssembler()
    a.submit(info())

    def worker(offset):
        for k in range(50):
            t = T0 + (k * 4 + offset) * 10 * MS
            a.submit_raw(encode_message(OdometryHeader(stamp_ns=t, x=k * 0.01, y=0.0, yaw=0.0)))
            a.submit_raw(encode_message(RgbHeader(stamp_ns=t, encoding="png"), RGB_PNG))
            a.submit_raw(b"garbage")

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    s = a.stats()
    assert sum(s.received.values()) == 1 + 4 * 150
    assert s.received["unknown"] == s.rejected["message.header_too_large"] == 200
    assert s.received["odometry"] == s.received["rgb"] == 200
    assert_counts_add_up(a)


# ------------------------------------------------------------------------------------------- fuzz

_CORRUPT_JPEG = codec.encode_rgb(RGB, "jpeg")[:-300]
_PAYLOADS = [RGB_PNG, DEPTH_PNG, _CORRUPT_JPEG, b"\x89PNG\r\n\x1a\n" + b"\x00" * 30, b"",
             codec.encode_depth(np.zeros((24, 32)), "png16"), np.full((24, 32), np.nan, "<f4").tobytes()]

_message = st.one_of(
    st.builds(lambda dt, x, y, yaw: encode_message(OdometryHeader(stamp_ns=T0 + dt, x=x, y=y, yaw=yaw)),
              st.integers(-10**9, 10**10), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-10, 10)),
    st.builds(lambda dt, p, e: encode_message(RgbHeader(stamp_ns=T0 + dt, encoding=e), p),
              st.integers(-10**9, 10**10), st.sampled_from(_PAYLOADS), st.sampled_from(["png", "jpeg"])),
    st.builds(lambda dt, p: encode_message(DepthHeader(stamp_ns=T0 + dt, encoding="png16"), p),
              st.integers(-10**9, 10**10), st.sampled_from(_PAYLOADS)),
    st.builds(lambda dt, p, w, h: encode_message(DepthHeader(stamp_ns=T0 + dt, encoding="float32", width=w,
                                                             height=h), p),
              st.integers(-10**9, 10**10), st.sampled_from(_PAYLOADS), st.integers(1, 64), st.integers(1, 64)),
    st.builds(lambda dt, lat, lon, fix: encode_message(GpsHeader(stamp_ns=T0 + dt, latitude_deg=lat,
                                                                 longitude_deg=lon, has_fix=fix)),
              st.integers(-10**9, 10**10), st.floats(-90, 90), st.floats(-180, 180), st.booleans()),
    st.sampled_from([info().encode(), info(width=64, height=48).encode(), info(T=None).encode()]),
    st.binary(max_size=64),
    st.text(max_size=40),
)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.lists(_message, min_size=1, max_size=40))
def test_random_message_streams_never_raise_and_the_counters_add_up(stream):
    a = FrameAssembler(utm_epsg=UTM17, bounds_utm=(603000.0, 4478800.0, 603200.0, 4479000.0))
    for data in stream:
        outcome = a.submit_raw(data)
        assert outcome.status in ("accepted", "pending", "rejected")
        assert outcome.status != "rejected" or outcome.rejections
    assert_counts_add_up(a)
    for r in a.stats().recent_rejections:
        assert r.reason.count(".") == 1 and r.detail


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.sampled_from(["odom"] * 4 + ["pair"] * 3 + ["rgb", "depth", "gps", "jump", "noise"]),
                          st.integers(-40, 150)), min_size=5, max_size=80))
def test_mostly_valid_streams_with_faults_emit_increasing_frames_and_the_counters_add_up(steps):
    a = FrameAssembler(SourceConfig(interp_tolerance_s=1.0), utm_epsg=UTM17)
    a.submit(info())
    lat, lon = (float(v) for v in utm_to_latlon(603100.0, 4478900.0, UTM17))
    t, x, stamps = T0, 0.0, []
    for kind, dt_ms in steps:
        t += dt_ms * MS
        x += 0.01 * dt_ms
        if kind == "odom":
            a.submit(odom(t, x))
        elif kind == "jump":
            a.submit(odom(t, x + 1000.0))
        elif kind == "pair":
            a.submit(rgb(t))
            a.submit(depth(t + 3 * MS))
        elif kind == "rgb":
            a.submit(rgb(t, _CORRUPT_JPEG, "jpeg"))
        elif kind == "depth":
            a.submit(depth(t, _PAYLOADS[5]))  # all zero: empty
        elif kind == "gps":
            a.submit(gps(t, lat, lon))
        else:
            a.submit_raw(bytes(abs(dt_ms)))
        frame = a.slot.take(timeout=0)
        if frame is not None:
            assert np.isfinite(frame.odom_pose).all()
            stamps.append(frame.timestamp_s)
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    event(f"frames emitted: {'none' if not stamps else 'some'}")
    assert_counts_add_up(a)

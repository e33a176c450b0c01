"""write_bag → BagLog round trips over every storage, image format and depth format."""

from __future__ import annotations

import gc
import pickle
import tracemalloc
import weakref
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bevpf_core.config.schema import SourceConfig, TopicsConfig
from bevpf_core.data import BagLog, BagWarning, Frame, FrameList, GpsFix, Log, read_sidecar, sidecar_path, write_bag

T0_S = 1_700_000_000.0  # absolute epoch stamps: the float64 seconds ↔ int ns conversion must stay exact
E0, N0 = 589_123.25, 4_477_456.75  # absolute UTM 17N
K = np.array([[52.0, 0.0, 31.5], [0.0, 51.0, 23.5], [0.0, 0.0, 1.0]])
# Optical frame (z forward, x right, y down) → robot frame (x forward, y left, z up), pitched 15° down.
T_ROBOT_CAMERA = np.eye(4)
T_ROBOT_CAMERA[:3, :3] = Rotation.from_euler("y", 15, degrees=True).as_matrix() @ np.array(
    [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
)
T_ROBOT_CAMERA[:3, 3] = (0.30, 0.05, 1.20)


def make_frame(i: int, rng: np.random.Generator, h: int = 48, w: int = 64) -> Frame:
    """A 64×48 frame with a smooth RGB image (JPEG-friendly), depth with invalid pixels, poses, GPS."""
    yy, xx = np.mgrid[0:h, 0:w]
    phase = 0.4 * i
    rgb = np.stack(
        [128 + 100 * np.sin(xx / 9.0 + phase), 128 + 100 * np.cos(yy / 7.0 - phase), 64 + (xx + yy) * 1.5], -1
    ).astype(np.uint8)
    depth = rng.uniform(0.4, 60.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.1] = 0.0
    yaw = 0.1 * i - 0.2
    gt = np.array([E0 + 1.5 * i, N0 - 0.75 * i, yaw + 0.3])
    gps = GpsFix(xy_utm=gt[:2] + rng.normal(0, 0.5, 2), cov_xy_m2=np.diag([0.64, 0.81]), epsg=32617)
    return Frame(
        timestamp_s=T0_S + 0.1 * i + 1e-4 * rng.random(),
        rgb=rgb,
        depth_m=depth,
        K=K,
        T_robot_camera=T_ROBOT_CAMERA,
        odom_pose=np.array([0.8 * i, 0.05 * i * i, yaw]),
        gt_pose_utm=gt,
        gps=gps,
        index=i,
    )


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    rng = np.random.default_rng(42)
    return [make_frame(i, rng) for i in range(5)]


def _assert_same_frames(log, frames, rgb_exact: bool):
    assert len(log) == len(frames)
    np.testing.assert_allclose(log.timestamps_s, [f.timestamp_s for f in frames], rtol=0, atol=1e-6)
    assert np.all(np.diff(log.timestamps_s) > 0)
    for i, ref in enumerate(frames):
        got = log[i]
        assert got.index == i
        assert got.rgb.shape == (48, 64, 3) and got.rgb.dtype == np.uint8
        err = np.abs(got.rgb.astype(int) - ref.rgb.astype(int))
        if rgb_exact:
            assert err.max() == 0
        else:
            assert err.mean() < 2.0 and err.max() < 16  # JPEG q95 on a smooth image
        assert got.depth_m.dtype == np.float32
        np.testing.assert_array_equal(got.depth_m == 0, ref.depth_m == 0)
        # 16UC1 mm rounding (≤ 0.5 mm) plus float32 resolution at ≤ 60 m (< 8 µm).
        assert np.abs(got.depth_m - ref.depth_m).max() <= 0.0005 + 1e-5
        np.testing.assert_allclose(got.odom_pose, ref.odom_pose, rtol=0, atol=1e-6)
        np.testing.assert_allclose(got.gt_pose_utm, ref.gt_pose_utm, rtol=0, atol=1e-6)
        assert got.gt_pose_utm.dtype == np.float64
        np.testing.assert_allclose(got.gps.xy_utm, ref.gps.xy_utm, rtol=0, atol=1e-6)
        np.testing.assert_allclose(got.gps.cov_xy_m2, ref.gps.cov_xy_m2)
        assert got.gps.epsg == 32617
        np.testing.assert_array_equal(got.K, K)
        np.testing.assert_allclose(got.T_robot_camera, T_ROBOT_CAMERA, atol=1e-12)


@pytest.mark.parametrize(
    ("storage", "rgb_format", "depth_format"),
    [
        ("mcap", "png", "raw"),
        ("mcap", "raw", "compressedDepth"),
        ("mcap", "jpeg", "raw"),
        ("sqlite3", "raw", "raw"),
        ("ros1", "png", "compressedDepth"),
    ],
)
def test_round_trip(tmp_path, frames, storage, rgb_format, depth_format):
    path = tmp_path / ("rec.bag" if storage == "ros1" else "rec")
    meta = {
        "map_path": "/maps/site_EPSG32617.tif",
        "split": "test",
        "seed": np.int64(7),
        "origin_utm": np.array([E0, N0]),
    }
    out = write_bag(
        FrameList(frames, {"utm_epsg": 32617}),
        path,
        rgb_format=rgb_format,
        depth_format=depth_format,
        storage=storage,
        metadata=meta,
        progress=False,
    )
    assert out == path and sidecar_path(path).is_file()
    with BagLog.open(path) as log:
        assert isinstance(log, Log)
        _assert_same_frames(log, frames, rgb_exact=rgb_format != "jpeg")
        md = log.metadata
        assert md["format"] == {"mcap": "ros2-mcap", "sqlite3": "ros2-sqlite3", "ros1": "ros1"}[storage]
        assert md["map_path"] == "/maps/site_EPSG32617.tif" and md["split"] == "test" and md["seed"] == 7
        assert md["origin_utm"] == [E0, N0] and md["utm_epsg"] == 32617
        assert md["counts"]["frames"] == 5 and md["counts"]["dropped_no_depth"] == 0
        assert md["T_robot_camera_from"] == "tf_static" and md["camera_frame"] == "camera_color_optical_frame"
        assert md["ground_truth_frame_id"] == "utm" and md["has_depth"] and md["has_ground_truth"]
        assert md["topics"]["rgb"] == TopicsConfig().rgb
        np.testing.assert_allclose(log.gt_poses_utm, [f.gt_pose_utm for f in frames], atol=1e-6)


def test_bare_mcap_file_and_random_access(tmp_path, frames):
    bag = write_bag(FrameList(frames), tmp_path / "rec", rgb_format="png", progress=False)
    mcap = next(bag.glob("*.mcap"))
    log = BagLog.open(mcap)
    assert log.metadata["format"] == "ros2-mcap"
    assert "split" not in log.metadata  # the sidecar belongs to the directory, not the inner file
    for i in (3, 0, 4, 1, -1, 2):
        np.testing.assert_array_equal(log[i].rgb, frames[i].rgb)
    with pytest.raises(IndexError, match="out of range for a log of 5 frames"):
        log[5]
    assert [f.index for f in log] == [0, 1, 2, 3, 4]


def test_sidecar_contents_and_reader_keys_are_not_copied(tmp_path, frames):
    first = write_bag(FrameList(frames, {"split": "val"}), tmp_path / "a", progress=False, rgb_format="png")
    log = BagLog.open(first)
    second = write_bag(log, tmp_path / "b", progress=False, rgb_format="png", camera_frame="cam_optical")
    side = read_sidecar(second)
    assert side["split"] == "val" and side["frames"] == 5 and side["camera_frame"] == "cam_optical"
    assert "counts" not in side and "path" not in side  # described bag a, not b
    log_b = BagLog.open(second)
    assert log_b.metadata["camera_frame"] == "cam_optical"
    _assert_same_frames(log_b, frames, rgb_exact=True)


def test_writer_streams_frames_from_a_generator(tmp_path):
    """A generator is consumed one frame at a time: no frame outlives the next one by much."""
    rng = np.random.default_rng(5)
    alive: set[int] = set()
    peak = 0

    def generate():
        nonlocal peak
        for i in range(6):
            frame = make_frame(i, rng)
            alive.add(i)
            weakref.finalize(frame, alive.discard, i)
            gc.collect()
            peak = max(peak, len(alive))
            yield frame
            del frame

    write_bag(generate(), tmp_path / "gen", rgb_format="raw", progress=False)
    assert peak <= 2, f"{peak} frames alive at once: the writer holds frames"
    assert len(BagLog.open(tmp_path / "gen")) == 6


def _retained_bytes(bag) -> tuple[int, BagLog]:
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        log = BagLog.open(bag)
        gc.collect()
        return tracemalloc.get_traced_memory()[0] - before, log
    finally:
        tracemalloc.stop()


def test_reader_memory_grows_with_the_index_not_the_pixels(tmp_path):
    """An open BagLog holds a fixed cost (reader, message types) plus a small index entry per frame."""
    rng = np.random.default_rng(6)
    sizes = {}
    for n in (8, 32):
        frames = (make_frame(i, rng, h=120, w=160) for i in range(n))
        sizes[n] = write_bag(frames, tmp_path / f"bag{n}", rgb_format="raw", progress=False)
    BagLog.open(sizes[8])  # warm one-time caches (imports, generated deserialisers)
    small, log_small = _retained_bytes(sizes[8])
    large, log_large = _retained_bytes(sizes[32])
    assert (len(log_small), len(log_large)) == (8, 32)
    per_frame = (large - small) / 24
    pixels_per_frame = 120 * 160 * (3 + 2)  # rgb8 + 16UC1 bytes in the bag
    assert per_frame < 4096, f"{per_frame:.0f} B retained per frame of {pixels_per_frame} B of images"


def test_pickled_and_threaded_access_reads_the_same_frames(tmp_path, frames):
    bag = write_bag(FrameList(frames), tmp_path / "rec", rgb_format="png", progress=False)
    log = BagLog.open(bag)
    clone = pickle.loads(pickle.dumps(log))
    np.testing.assert_array_equal(clone[2].rgb, frames[2].rgb)
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda i: log[i % 5].rgb, range(20)))
    for i, rgb in enumerate(results):
        np.testing.assert_array_equal(rgb, frames[i % 5].rgb)
    log.close()
    np.testing.assert_array_equal(log[1].rgb, frames[1].rgb)  # reopens after close


def test_depth_beyond_16uc1_range_is_written_invalid_with_a_warning(tmp_path, frames):
    far = [Frame(**{**f.__dict__, "depth_m": np.full((48, 64), 70.0, np.float32)}) for f in frames]
    with pytest.warns(UserWarning, match="65.5345 m"):
        bag = write_bag(FrameList(far), tmp_path / "far", progress=False)
    # All depth invalid: the unit check has nothing to judge, and every frame reads as invalid.
    assert not BagLog.open(bag, SourceConfig(max_depth_m=100.0))[0].depth_m.any()


def test_roles_set_to_none_are_not_written(tmp_path, frames):
    topics = TopicsConfig(gps=None, ground_truth=None)
    bag = write_bag(FrameList(frames), tmp_path / "rec", topics=topics, progress=False)
    with pytest.warns(BagWarning) as caught:
        log = BagLog.open(bag)
    messages = " ".join(str(w.message) for w in caught)
    assert "'/ground_truth/odom' (role 'ground_truth')" in messages and "'/gps/fix' (role 'gps')" in messages
    assert log.gt_poses_utm is None and log[0].gt_pose_utm is None and log[0].gps is None
    assert "gps" not in log.metadata["topics"]

"""Bad input to the bag reader and writer: each case is a clear error naming what is wrong, or a
documented recovery (sorted stamps, skipped GPS fixes) that is counted in the log's metadata."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from bevpf_core.config.schema import SourceConfig, TopicsConfig
from bevpf_core.data import (
    BagError,
    BagLog,
    BagWarning,
    DepthUnitError,
    Frame,
    FrameList,
    UnsupportedEncodingError,
    sidecar_path,
    write_bag,
)
from bevpf_core.data.rosbag_writer import RosMessageFactory

NS = 1_000_000_000
T0 = 1_650_000_000 * NS
DT = NS // 10
H, W = 24, 32
K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
T_RC = np.array([[0.0, 0.0, 1.0, 0.2], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]])
TOPICS = TopicsConfig()
SOURCE = SourceConfig(topics=TopicsConfig(ground_truth=None, gps=None))
F = RosMessageFactory()


def _write(path, items):
    writer = Ros2Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    connections = {}
    with writer:
        for topic, stamp_ns, msg in sorted(items, key=lambda x: x[1]):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=F.typestore)
            writer.write(connections[topic], stamp_ns, F.serialize(msg))
    return path


def _bag(
    path,
    n=4,
    *,
    rgb=lambda i: F.image(0, "", np.full((H, W, 3), 100, np.uint8), "rgb8"),
    depth=lambda i: F.image(0, "", np.full((H, W), 1500 + i, np.uint16), "16UC1"),
    info_size=(W, H),
    odom_stamps=None,
    tf=True,
    extra=(),
):
    """A small valid bag; each knob replaces one ingredient with a bad one."""
    items = list(extra)
    if tf:
        items.append((TOPICS.tf_static, T0 - NS, F.tf_message(T0 - NS, [("base_link", "cam_optical", T_RC)])))
    for i in range(n):
        t = T0 + i * DT
        for topic, make in ((TOPICS.rgb, rgb), (TOPICS.depth, depth)):
            if make is not None:
                msg = make(i)
                msg.header = F.header(t, "cam_optical")
                items.append((topic, t, msg))
        items.append((TOPICS.camera_info, t, F.camera_info(t, "cam_optical", K, *info_size)))
    stamps = range(T0 - NS, T0 + n * DT + NS, NS // 20) if odom_stamps is None else odom_stamps
    for t in stamps:
        items.append((TOPICS.odometry, t, F.odometry(t, "odom", "base_link", np.array([(t - T0) / NS, 0.0, 0.0]))))
    return _write(path, items)


# ------------------------------------------------------------------------------ damaged files


def test_truncated_mcap_is_a_clear_error(tmp_path):
    bag = _bag(tmp_path / "b")
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=rf"{bag}: cannot read bag, it may be truncated or corrupt"):
        BagLog.open(bag, SOURCE)


def test_corrupt_ros1_bag_is_a_clear_error(tmp_path):
    bad = tmp_path / "junk.bag"
    bad.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(BagError, match=r"junk\.bag: cannot read bag.*truncated or corrupt"):
        BagLog.open(bad, SOURCE)


def test_paths_that_are_not_bags(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.mcap: bag not found"):
        BagLog.open(tmp_path / "nothing.mcap")
    (tmp_path / "folder").mkdir()
    with pytest.raises(BagError, match="without metadata.yaml is not a ROS 2 bag"):
        BagLog.open(tmp_path / "folder")
    (tmp_path / "log.txt").write_text("hello")
    with pytest.raises(BagError, match="unknown bag type '.txt'"):
        BagLog.open(tmp_path / "log.txt")


def test_foreign_sidecar_is_rejected(tmp_path):
    bag = _bag(tmp_path / "b")
    sidecar_path(bag).write_text("just: a mapping\n")
    with pytest.raises(BagError, match=r"b\.yaml: not a bevpf bag sidecar"):
        BagLog.open(bag, SOURCE)


# --------------------------------------------------------------------------------- topics, types


def test_unknown_topic_lists_the_available_topics_with_types(tmp_path):
    bag = _bag(tmp_path / "b")
    source = SOURCE.model_copy(update={"topics": SOURCE.topics.model_copy(update={"rgb": "/camera/rgb"})})
    with pytest.raises(BagError) as err:
        BagLog.open(bag, source)
    message = str(err.value)
    assert "topic '/camera/rgb' (role 'rgb', source config topics.rgb) is not in the bag" in message
    assert "/camera/color/image_raw  [sensor_msgs/msg/Image, 4 msgs]" in message
    assert "/odom  [nav_msgs/msg/Odometry," in message


def test_topic_of_the_wrong_type(tmp_path):
    bag = _bag(tmp_path / "b")
    source = SOURCE.model_copy(update={"topics": SOURCE.topics.model_copy(update={"odometry": TOPICS.camera_info})})
    with pytest.raises(
        BagError, match=r"'/camera/color/camera_info' \(role 'odometry'\) has type sensor_msgs/msg/CameraInfo"
    ):
        BagLog.open(bag, source)


def test_no_camera_info_needs_K(tmp_path):
    bag = _bag(tmp_path / "b")
    no_info = SOURCE.model_copy(update={"topics": SOURCE.topics.model_copy(update={"camera_info": None})})
    with pytest.raises(BagError, match="no topic for the 'camera_info' role"):
        BagLog.open(bag, no_info)
    assert len(BagLog.open(bag, no_info, K=K)) == 4


def test_uncalibrated_camera_info_is_an_error(tmp_path):
    zero_k = (TOPICS.camera_info, T0 - 1, F.camera_info(T0 - 1, "cam_optical", np.zeros((3, 3)), W, H))
    bag = _bag(tmp_path / "b", extra=[zero_k])
    with pytest.raises(ValueError, match=r"topic /camera/color/camera_info.*not a calibrated pinhole matrix"):
        BagLog.open(bag, SOURCE)


# ---------------------------------------------------------------------------------- images, depth


def test_unsupported_rgb_encoding_names_topic_and_encoding(tmp_path):
    def bayer(i):
        msg = F.image(0, "", np.zeros((H, W), np.uint8), "mono8")
        msg.encoding = "bayer_rggb8"
        return msg

    bag = _bag(tmp_path / "b", rgb=bayer)
    with pytest.raises(
        UnsupportedEncodingError, match=r"topic /camera/color/image_raw.*'bayer_rggb8' is not supported"
    ):
        BagLog.open(bag, SOURCE)


def test_unsupported_depth_encoding(tmp_path):
    bag = _bag(tmp_path / "b", depth=lambda i: F.image(0, "", np.zeros((H, W), np.uint8), "8UC1"))
    with pytest.raises(UnsupportedEncodingError, match=r"/camera/depth/image_raw.*'8UC1' is not supported for depth"):
        BagLog.open(bag, SOURCE)


def test_depth_in_metres_stored_as_16uc1_is_detected(tmp_path):
    rng = np.random.default_rng(1)
    bag = _bag(tmp_path / "b", depth=lambda i: F.image(0, "", rng.integers(1, 15, (H, W)).astype(np.uint16), "16UC1"))
    with pytest.raises(DepthUnitError, match=r"/camera/depth/image_raw.*median 0\.00\d+ m.*look like metres"):
        BagLog.open(bag, SOURCE)
    # Telling the reader the true scale fixes it.
    assert len(BagLog.open(bag, SOURCE.model_copy(update={"depth_scale_m_per_unit": 1.0}))) == 4


def test_depth_in_millimetres_stored_as_32fc1_is_detected(tmp_path):
    rng = np.random.default_rng(2)
    bag = _bag(
        tmp_path / "b", depth=lambda i: F.image(0, "", rng.uniform(800, 4000, (H, W)).astype(np.float32), "32FC1")
    )
    with pytest.raises(DepthUnitError, match=r"median \d+ m.*32FC1 must hold metres; the values look like millimetres"):
        BagLog.open(bag, SOURCE)


def test_camera_info_for_another_resolution(tmp_path):
    bag = _bag(tmp_path / "b", info_size=(640, 480))
    with pytest.raises(
        BagError,
        match=r"camera_info /camera/color/camera_info is for 640×480 images but /camera/color/image_raw has 32×24",
    ):
        BagLog.open(bag, SOURCE)


def test_depth_not_registered_to_rgb(tmp_path):
    bag = _bag(tmp_path / "b", depth=lambda i: F.image(0, "", np.full((2 * H, 2 * W), 1500, np.uint16), "16UC1"))
    with pytest.raises(
        BagError, match=r"depth images .* are 64×48 but RGB images .* are 32×24; depth must be registered"
    ):
        BagLog.open(bag, SOURCE)


# --------------------------------------------------------------------------- time and geometry


def test_out_of_order_stamps_are_sorted_with_a_warning_and_counted(tmp_path):
    # Odometry whose header stamps disagree with the receive order (two swapped pairs), and a repeat.
    f = F
    stamps = list(range(T0 - NS, T0 + NS, NS // 20))
    stamps[3], stamps[4] = stamps[4], stamps[3]
    stamps[10], stamps[11] = stamps[11], stamps[10]
    extra = []
    for k, t in enumerate(stamps):  # bag time k-th slot, header stamp t
        msg = f.odometry(t, "odom", "base_link", np.array([(t - T0) / NS, 0.0, 0.0]))
        extra.append((TOPICS.odometry, T0 - NS + k * (NS // 20), msg))
    dup = f.odometry(stamps[6], "odom", "base_link", np.array([99.0, 0.0, 0.0]))
    extra.append((TOPICS.odometry, T0 - NS + 6 * (NS // 20) + 1, dup))
    bag = _bag(tmp_path / "b", odom_stamps=[], extra=extra)
    with pytest.warns(
        BagWarning, match=r"2 message\(s\) on topic /odom have header stamps earlier than the previous one"
    ):
        log = BagLog.open(bag, SOURCE)
    assert log.metadata["out_of_order"] == {"/odom": 2}
    assert log.metadata["duplicate_stamps"] == {"/odom": 1}  # the first sample of a repeated stamp is kept
    np.testing.assert_allclose(log.odom_poses[:, 0], np.arange(4) * 0.1, atol=1e-9)


def test_no_extrinsic_anywhere(tmp_path):
    bag = _bag(tmp_path / "b", tf=False)
    with pytest.raises(
        BagError,
        match="no camera extrinsic: topic '/tf_static' is not in the bag and the source config sets no T_robot_camera",
    ):
        BagLog.open(bag, SOURCE)
    assert len(BagLog.open(bag, SOURCE.model_copy(update={"T_robot_camera": T_RC.tolist()}))) == 4


def test_tf_tree_without_the_camera_frame_lists_its_frames(tmp_path):
    bag = _bag(tmp_path / "b")
    with pytest.raises(
        BagError, match=r"robot_frame 'body' to the camera frame 'cam_optical'.*frames there: base_link, cam_optical"
    ):
        BagLog.open(bag, SOURCE.model_copy(update={"robot_frame": "body"}))


def test_no_frame_left_after_pairing_reports_the_counts(tmp_path):
    late_odom = range(T0 + 10 * NS, T0 + 11 * NS, NS // 20)  # odometry starts after the last image
    bag = _bag(tmp_path / "b", odom_stamps=late_odom)
    with pytest.raises(BagError, match=r"no frame left after pairing: .*'dropped_no_odometry': 4"):
        BagLog.open(bag, SOURCE)


def test_gps_messages_without_a_fix_are_skipped_and_counted(tmp_path):
    cov = np.eye(2)
    extra = []
    for k in range(-10, 10):
        t = T0 + k * DT // 2
        extra.append(
            (TOPICS.gps, t, F.navsatfix(t, "gps", 42.0 + k * 1e-6, -71.0, cov, status=-1 if k % 3 == 0 else 0))
        )
    bag = _bag(tmp_path / "b", extra=extra)
    log = BagLog.open(bag, SourceConfig(topics=TopicsConfig(ground_truth=None)))
    assert log.metadata["counts"]["gps_without_fix"] == 7
    assert log.metadata["utm_epsg"] == 32619
    assert all(f.gps is not None for f in log)  # the remaining fixes still bracket every frame within 0.2 s


def test_reader_refuses_other_source_kinds(tmp_path):
    bag = _bag(tmp_path / "b")
    with pytest.raises(BagError, match="kind is 'tartandrive_scene'; BagLog reads kind 'rosbag'"):
        BagLog.open(bag, SourceConfig(kind="tartandrive_scene"))


# -------------------------------------------------------------------------------------- writer


def _frames(n=3):
    return [
        Frame(1.0 + 0.1 * i, np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32), K, T_RC, np.zeros(3), index=i)
        for i in range(n)
    ]


def test_writer_refuses_existing_paths(tmp_path):
    (tmp_path / "b").mkdir()
    with pytest.raises(FileExistsError, match="exists already"):
        write_bag(FrameList(_frames()), tmp_path / "b", progress=False)
    sidecar_path(tmp_path / "c").write_text("x")
    with pytest.raises(FileExistsError, match=r"c\.yaml exists already"):
        write_bag(FrameList(_frames()), tmp_path / "c", progress=False)


@pytest.mark.parametrize("storage", ["mcap", "ros1"])
def test_writer_failure_leaves_nothing_behind(tmp_path, storage):
    frames = _frames()
    frames[2] = Frame(**{**frames[2].__dict__, "timestamp_s": frames[1].timestamp_s})
    path = tmp_path / ("b.bag" if storage == "ros1" else "b")
    with pytest.raises(ValueError, match="frame 2: timestamp .* does not increase"):
        write_bag(FrameList(frames), path, storage=storage, progress=False)
    assert not path.exists() and not sidecar_path(path).exists()


def test_writer_rejects_malformed_frames_and_metadata(tmp_path):
    moved = _frames()
    T = T_RC.copy()
    T[2, 3] = 2.0
    moved[1] = Frame(**{**moved[1].__dict__, "T_robot_camera": T})
    with pytest.raises(ValueError, match="frame 1: T_robot_camera differs from frame 0"):
        write_bag(FrameList(moved), tmp_path / "a", progress=False)
    grey = _frames()
    grey[0] = Frame(**{**grey[0].__dict__, "rgb": np.zeros((H, W), np.uint8)})
    with pytest.raises(ValueError, match=r"frame 0: rgb must be \(H, W, 3\) uint8"):
        write_bag(FrameList(grey), tmp_path / "b", progress=False)
    with pytest.raises(TypeError, match="metadata key 'metadata.handle'"):
        write_bag(FrameList(_frames()), tmp_path / "c", metadata={"handle": object()}, progress=False)
    assert not any(p.name in ("a", "b", "c") for p in tmp_path.iterdir())
    with pytest.raises(ValueError, match="must end in .bag"):
        write_bag(FrameList(_frames()), tmp_path / "d.mcap", storage="ros1", progress=False)


def test_truncated_bag_written_by_us_stays_an_error_after_copy(tmp_path):
    """A bag cut while being copied (not while being written) is caught at open, not at frame i."""
    bag = write_bag(FrameList(_frames(6)), tmp_path / "ok", progress=False, rgb_format="raw")
    copy = tmp_path / "copy"
    shutil.copytree(bag, copy)
    mcap = next(copy.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:-100])
    with pytest.raises(BagError, match="truncated or corrupt"):
        BagLog.open(copy, SOURCE)

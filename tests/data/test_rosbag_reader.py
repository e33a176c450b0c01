"""BagLog on hand-built bags: pairing, interpolation, extrinsics from /tf_static, roles and options."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from scipy.spatial.transform import Rotation

from bevpf_core.config.schema import SourceConfig, TopicsConfig
from bevpf_core.data import BagError, BagLog, BagWarning
from bevpf_core.data.rosbag_writer import RosMessageFactory

NS = 1_000_000_000
T0 = 1_650_000_000 * NS
DT = NS // 10  # 10 Hz camera
H, W = 24, 32
K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
R_OPTICAL_TO_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
TOPICS = TopicsConfig()


def src(**kwargs) -> SourceConfig:
    """The default source config without the ground-truth and GPS roles these bags do not have."""
    topics = kwargs.pop("topics", TopicsConfig(ground_truth=None, gps=None))
    return SourceConfig(topics=topics, **kwargs)


def arc_pose(t_s, v=1.5, w=0.4):
    """Exact pose on a constant-curvature arc (SE(2) interpolation reproduces it exactly)."""
    t_s = np.asarray(t_s, dtype=np.float64)
    th = w * t_s
    return np.stack([v / w * np.sin(th), v / w * (1 - np.cos(th)), np.angle(np.exp(1j * th))], axis=-1)


def write_messages(path, items, *, ros1=False):
    """Write (topic, bag time ns, message) items to a ROS 2 mcap (or ROS 1) bag, in the given order."""
    factory = RosMessageFactory(ros1=ros1)
    writer = Ros1Writer(path) if ros1 else Ros2Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    connections = {}
    with writer:
        for topic, stamp_ns, msg in items:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=factory.typestore)
            writer.write(connections[topic], stamp_ns, factory.serialize(msg))
    return path


def camera_items(f, n, *, rgb_stamps=None, depth_offsets_ns=0, frame_id="cam_optical", camera_info=True, depth=True):
    """RGB (rgb8, the frame index in every pixel), 16UC1 depth (1000 + index mm), CameraInfo."""
    rgb_stamps = [T0 + i * DT for i in range(n)] if rgb_stamps is None else rgb_stamps
    offsets = np.broadcast_to(np.asarray(depth_offsets_ns), (n,))
    items = []
    for i, t in enumerate(rgb_stamps):
        items.append((TOPICS.rgb, t, f.image(t, frame_id, np.full((H, W, 3), i, np.uint8), "rgb8")))
        if depth:
            td = int(t + offsets[i])
            items.append((TOPICS.depth, td, f.image(td, frame_id, np.full((H, W), 1000 + i, np.uint16), "16UC1")))
        if camera_info:
            items.append((TOPICS.camera_info, t, f.camera_info(t, frame_id, K, W, H)))
    return items


def odom_items(f, t_start_ns, t_end_ns, rate_hz=50, topic=TOPICS.odometry, kind="odometry"):
    items = []
    for t in range(t_start_ns, t_end_ns + 1, NS // rate_hz):
        pose = arc_pose((t - T0) / NS)
        if kind == "odometry":
            msg = f.odometry(t, "odom", "base_link", pose)
        else:
            msg = getattr(f, kind)(t, "map", pose)
        items.append((topic, t, msg))
    return items


def tf_items(f, transforms):
    return [(TOPICS.tf_static, T0 - NS, f.tf_message(T0 - NS, transforms))]


def mount(height=1.1, pitch_deg=10.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", pitch_deg, degrees=True).as_matrix() @ R_OPTICAL_TO_BODY
    T[:3, 3] = (0.2, 0.0, height)
    return T


def simple_bag(path, n=6, **camera_kwargs):
    f = RosMessageFactory()
    items = tf_items(f, [("base_link", "cam_optical", mount())])
    items += camera_items(f, n, **camera_kwargs)
    items += odom_items(f, T0 - NS // 2, T0 + n * DT + NS // 2)
    return write_messages(path, sorted(items, key=lambda x: x[1]))


def test_odometry_is_interpolated_to_image_stamps(tmp_path):
    # Images between odometry samples (odometry at 50 Hz, images offset by 7 ms).
    rgb_stamps = [T0 + i * DT + 7_000_000 for i in range(6)]
    bag = simple_bag(tmp_path / "b", rgb_stamps=rgb_stamps)
    log = BagLog.open(bag, src())
    expected = arc_pose((np.array(rgb_stamps) - T0) / NS)
    np.testing.assert_allclose(log.odom_poses, expected, atol=1e-9)
    for i in range(6):
        frame = log[i]
        assert frame.rgb[0, 0, 0] == i and frame.depth_m[0, 0] == pytest.approx((1000 + i) / 1000)
        np.testing.assert_allclose(frame.odom_pose, expected[i], atol=1e-9)
    assert log.metadata["ground_truth_frame_id"] is None


def test_depth_pairing_tolerance_drops_and_counts(tmp_path):
    offsets = [0, 5_000_000, -19_000_000, 21_000_000, 30_000_000, 0]  # tolerance 20 ms
    bag = simple_bag(tmp_path / "b", depth_offsets_ns=offsets)
    log = BagLog.open(bag, src())
    assert log.metadata["counts"]["dropped_no_depth"] == 2
    assert [f.rgb[0, 0, 0] for f in log] == [0, 1, 2, 5]
    assert [round(f.depth_m[0, 0] * 1000) for f in log] == [1000, 1001, 1002, 1005]
    wide = BagLog.open(bag, src(depth_pair_tolerance_s=0.035))
    assert len(wide) == 6


def test_frames_outside_odometry_or_across_gaps_are_dropped(tmp_path):
    f = RosMessageFactory()
    items = tf_items(f, [("base_link", "cam_optical", mount())]) + camera_items(f, 10)
    # Odometry from frame 1 to frame 4, a 0.5 s gap, then frame 7 to 9.5.
    items += odom_items(f, T0 + DT, T0 + 4 * DT) + odom_items(f, T0 + 7 * DT + DT // 2 + 7 * DT // 10, T0 + 9 * DT)
    log = BagLog.open(write_messages(tmp_path / "b", sorted(items, key=lambda x: x[1])), src())
    kept = [int(f.rgb[0, 0, 0]) for f in log]
    assert kept == [1, 2, 3, 4, 9]
    assert log.metadata["counts"]["dropped_no_odometry"] == 5
    relaxed = BagLog.open(tmp_path / "b", src(interp_tolerance_s=0.6))
    assert [int(f.rgb[0, 0, 0]) for f in relaxed] == [1, 2, 3, 4, 5, 6, 7, 8, 9]


def test_extrinsic_is_composed_through_the_tf_tree(tmp_path):
    f = RosMessageFactory()
    T_base_link = np.eye(4)
    T_base_link[:3, 3] = (0.3, -0.1, 0.9)
    T_base_link[:3, :3] = Rotation.from_euler("zy", [5, 12], degrees=True).as_matrix()
    T_link_optical = np.eye(4)
    T_link_optical[:3, :3] = R_OPTICAL_TO_BODY
    T_link_optical[:3, 3] = (0.0, 0.02, 0.0)
    T_base_imu = np.eye(4)
    T_base_imu[:3, 3] = (1.0, 2.0, 3.0)
    # The child → parent direction of one edge does not matter: walk it backwards.
    items = tf_items(
        f,
        [
            ("base_link", "camera_link", T_base_link),
            ("base_link", "imu", T_base_imu),
            ("camera_link", "cam_optical", T_link_optical),
        ],
    )
    items += camera_items(f, 3) + odom_items(f, T0 - NS // 2, T0 + NS)
    log = BagLog.open(write_messages(tmp_path / "b", sorted(items, key=lambda x: x[1])), src())
    np.testing.assert_allclose(log.T_robot_camera, T_base_link @ T_link_optical, atol=1e-12)
    np.testing.assert_allclose(log[1].T_robot_camera, T_base_link @ T_link_optical, atol=1e-12)
    assert log.metadata["camera_frame"] == "cam_optical" and log.metadata["T_robot_camera_from"] == "tf_static"

    # Asking for the body frame warns that it is taken as an optical frame.
    with pytest.warns(BagWarning, match="'camera_link' is taken to be an optical frame"):
        body = BagLog.open(tmp_path / "b", src(camera_frame="camera_link"))
    np.testing.assert_allclose(body.T_robot_camera, T_base_link, atol=1e-12)

    # The config's T_robot_camera overrides /tf_static.
    override = mount(height=2.0)
    log = BagLog.open(tmp_path / "b", src(T_robot_camera=override.tolist()))
    np.testing.assert_allclose(log.T_robot_camera, override)
    assert log.metadata["T_robot_camera_from"] == "config"


@pytest.mark.parametrize("kind", ["pose_stamped", "pose_with_covariance_stamped", "odometry"])
def test_ground_truth_and_odometry_from_any_pose_type(tmp_path, kind):
    f = RosMessageFactory()
    items = tf_items(f, [("base_link", "cam_optical", mount())]) + camera_items(f, 4)
    items += odom_items(f, T0 - NS, T0 + NS, topic=TOPICS.odometry, kind=kind)
    items += odom_items(f, T0 - NS, T0 + NS, rate_hz=20, topic=TOPICS.ground_truth, kind=kind)
    log = BagLog.open(
        write_messages(tmp_path / "b", sorted(items, key=lambda x: x[1])), src(topics=TopicsConfig(gps=None))
    )
    expected = arc_pose(np.arange(4) * 0.1)
    np.testing.assert_allclose(log.gt_poses_utm, expected, atol=1e-9)
    np.testing.assert_allclose(log[3].gt_pose_utm, expected[3], atol=1e-9)
    assert log.metadata["topic_types"][TOPICS.ground_truth].endswith(
        {
            "pose_stamped": "PoseStamped",
            "pose_with_covariance_stamped": "PoseWithCovarianceStamped",
            "odometry": "Odometry",
        }[kind]
    )


def test_rgb_only_logs_need_require_depth_false(tmp_path):
    bag = simple_bag(tmp_path / "b", depth=False)
    with pytest.raises(BagError, match="'/camera/depth/image_raw'.*not in the bag"):
        BagLog.open(bag, src())
    log = BagLog.open(bag, src(), require_depth=False)
    assert not log.metadata["has_depth"] and len(log) == 6
    frame = log[2]
    assert frame.depth_m.shape == (H, W) and not frame.depth_m.any()
    no_depth_role = src(topics=TopicsConfig(depth=None, ground_truth=None, gps=None))
    with pytest.raises(BagError, match="require_depth=False"):
        BagLog.open(bag, no_depth_role)
    assert len(BagLog.open(bag, no_depth_role, require_depth=False)) == 6


def test_intrinsics_without_camera_info_come_from_K(tmp_path):
    bag = simple_bag(tmp_path / "b", camera_info=False)
    with pytest.raises(BagError, match="'/camera/color/camera_info' \\(role 'camera_info'.*Available topics"):
        BagLog.open(bag, src())
    K_given = np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]])
    log = BagLog.open(bag, src(), K=K_given)
    np.testing.assert_array_equal(log[0].K, K_given)


def test_ros1_bag_with_uppercase_camera_info(tmp_path):
    f = RosMessageFactory(ros1=True)
    items = tf_items(f, [("base_link", "cam_optical", mount())]) + camera_items(f, 5) + odom_items(f, T0 - NS, T0 + NS)
    bag = write_messages(tmp_path / "r.bag", sorted(items, key=lambda x: x[1]), ros1=True)
    log = BagLog.open(bag, src())
    assert log.metadata["format"] == "ros1"
    np.testing.assert_array_equal(log[4].K, K)
    assert log[4].rgb[0, 0, 0] == 4


def test_compressed_rgb_on_ros1(tmp_path):
    import cv2

    f = RosMessageFactory(ros1=True)
    items = tf_items(f, [("base_link", "cam_optical", mount())]) + odom_items(f, T0 - NS, T0 + NS)
    for i in range(3):
        t = T0 + i * DT
        bgr = np.full((H, W, 3), (10 * i, 100, 200), np.uint8)
        payload = cv2.imencode(".png", bgr)[1].tobytes()
        items.append((TOPICS.rgb, t, f.compressed_image(t, "cam_optical", payload, "bgr8; png compressed bgr8")))
        items.append((TOPICS.depth, t, f.image(t, "cam_optical", np.full((H, W), 2000, np.uint16), "16UC1")))
        items.append((TOPICS.camera_info, t, f.camera_info(t, "cam_optical", K, W, H)))
    log = BagLog.open(write_messages(tmp_path / "c.bag", sorted(items, key=lambda x: x[1]), ros1=True), src())
    np.testing.assert_array_equal(log[2].rgb[0, 0], (200, 100, 20))


def test_images_sharing_a_receive_time_are_fetched_by_rank(tmp_path):
    """A recorder can stamp several messages with one receive time; each frame still gets its own image."""
    f = RosMessageFactory()
    items = tf_items(f, [("base_link", "cam_optical", mount())]) + odom_items(f, T0 - NS, T0 + NS)
    bag_time = T0 + 5 * DT  # all images received "at once", header stamps 0.1 s apart
    for i in range(4):
        t = T0 + i * DT
        items.append((TOPICS.rgb, bag_time, f.image(t, "cam_optical", np.full((H, W, 3), 10 * i, np.uint8), "rgb8")))
        items.append((TOPICS.depth, bag_time, f.image(t, "cam_optical", np.full((H, W), 1000 + i, np.uint16), "16UC1")))
        items.append((TOPICS.camera_info, t, f.camera_info(t, "cam_optical", K, W, H)))
    items = [item for item in items if item[1] != bag_time] + [item for item in items if item[1] == bag_time]
    log = BagLog.open(write_messages(tmp_path / "b", sorted(items, key=lambda x: x[1])), src())
    assert [int(fr.rgb[0, 0, 0]) for fr in log] == [0, 10, 20, 30]
    assert [round(fr.depth_m[0, 0] * 1000) for fr in log] == [1000, 1001, 1002, 1003]
    np.testing.assert_allclose(log.timestamps_s, (T0 + np.arange(4) * DT) / NS)


def test_intrinsics_from_the_source_config(tmp_path):
    bag = simple_bag(tmp_path / "b", camera_info=False)
    K_cfg = [[40.0, 0.0, 16.0], [0.0, 40.0, 12.0], [0.0, 0.0, 1.0]]
    log = BagLog.open(bag, src(K=K_cfg))
    np.testing.assert_array_equal(log[0].K, np.array(K_cfg))
    with pytest.raises(BagError, match="K must be 3×3"):
        BagLog.open(bag, src(K=[[1.0, 0.0], [0.0, 1.0]]))


def test_tartandrive_ground_truth_axes_are_converted_to_utm(tmp_path):
    """TartanDrive's /odom has x = north, y = −east: E = −y, N = x, θ = yaw + π/2 (docs/data_contract.md §4)."""
    f = RosMessageFactory()
    items = tf_items(f, [("base_link", "cam_optical", mount())]) + camera_items(f, 4)
    items += odom_items(f, T0 - NS, T0 + NS, topic=TOPICS.odometry)
    items += odom_items(f, T0 - NS, T0 + NS, rate_hz=20, topic=TOPICS.ground_truth)
    bag = write_messages(tmp_path / "b", sorted(items, key=lambda x: x[1]))
    log = BagLog.open(bag, src(topics=TopicsConfig(gps=None), ground_truth_axes="tartandrive"))
    td = arc_pose(np.arange(4) * 0.1)
    expected = np.stack([-td[:, 1], td[:, 0], np.angle(np.exp(1j * (td[:, 2] + np.pi / 2)))], axis=-1)
    np.testing.assert_allclose(log.gt_poses_utm, expected, atol=1e-9)


def test_gps_has_its_own_interpolation_tolerance(tmp_path):
    """A 1 Hz receiver leaves 1 s gaps: bridged by gps_interp_tolerance_s, not the 0.2 s pose tolerance."""
    f = RosMessageFactory()
    items = tf_items(f, [("base_link", "cam_optical", mount())]) + camera_items(f, 6)
    items += odom_items(f, T0 - NS, T0 + 2 * NS)
    cov = np.diag([4.0, 4.0])
    items += [(TOPICS.gps, T0 - NS + k * NS, f.navsatfix(T0 - NS + k * NS, "gps", 40.44, -79.94 + 1e-5 * k, cov))
              for k in range(4)]
    bag = write_messages(tmp_path / "b", sorted(items, key=lambda x: x[1]))
    topics = TopicsConfig(ground_truth=None)
    with BagLog.open(bag, src(topics=topics)) as log:
        assert all(log[i].gps is not None for i in range(6))
    with BagLog.open(bag, src(topics=topics, gps_interp_tolerance_s=0.5)) as narrow:
        # only frame 0, on a fix's own stamp, keeps a fix
        assert narrow.metadata["counts"]["frames_without_gps"] == 5
        assert narrow[0].gps is not None

"""ROS 2 ↔ live-ingest conversions on real message types (rosbags' ROS 2 Humble typestore and messages
read from real bags), no rclpy and no mocks.

Real data: `qoi_image_transport/raw.bag` (ctu-vras, CC0: one rgb8 image from a Spot hand camera),
`robot_localization/test1.bag` (cra-ros-pkg, BSD-3: a Clearpath Husky's wheel odometry and GPS), Open3D's
RGB-D frames (MIT), and a generated world's mcap bag (CompressedImage JPEG and compressedDepth PNG).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from app.ros2_bridge import console_urls, parse_args
from bevpf_core.data import messages as rosmsg
from bevpf_core.data.loginfo import path_length_m
from bevpf_core.geo.utm import latlon_to_utm
from bevpf_core.live import FrameAssembler, codec, ros2
from bevpf_core.live.schema import decode_message

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types


def header(stamp_ns=1_692_090_000_250_000_000, frame_id="camera_color_optical_frame"):
    sec, nanosec = divmod(stamp_ns, 10**9)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                     frame_id=frame_id)


def image(array, encoding, **kw):
    array = np.ascontiguousarray(array)
    h, w = array.shape[:2]
    return T["sensor_msgs/msg/Image"](header=header(**kw), height=h, width=w, encoding=encoding,
                                      is_bigendian=0, step=array.strides[0],
                                      data=np.frombuffer(array.tobytes(), np.uint8))


def cdr_round_trip(msg):
    """Serialise and deserialise, as a message off the wire."""
    return TS.deserialize_cdr(TS.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)


def read_bag(path: Path, topic: str, limit: int | None = None):
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        out = []
        for conn, _, raw in reader.messages(connections=conns):
            out.append(reader.deserialize(raw, conn.msgtype))
            if limit and len(out) >= limit:
                break
        return out


def round_trip(message):
    """Through the wire format, as the server would parse it."""
    return decode_message(message.encode())


def test_a_real_rgb8_image_is_encoded_as_jpeg(real_data_dir):
    msg = read_bag(real_data_dir / "qoi_image_transport" / "raw.bag", "/spot/camera/hand_color/image")[0]
    assert (msg.encoding, msg.width, msg.height) == ("rgb8", 640, 480)
    out = round_trip(ros2.rgb_to_message(msg, jpeg_quality=95))
    assert out.header.encoding == "jpeg" and out.header.stamp_ns == rosmsg.stamp_to_ns(msg.header.stamp)
    want = rosmsg.decode_rgb(msg)
    got = codec.decode_rgb(out.payload, "jpeg")
    assert got.shape == (480, 640, 3) and np.abs(got.astype(int) - want).mean() < 3.0


@pytest.mark.parametrize("encoding", ["bgr8", "mono8", "rgba8"])
def test_raw_colour_encodings_keep_their_colours(encoding):
    rgb = np.zeros((64, 96, 3), np.uint8)
    rgb[:, :32] = (255, 0, 0)
    rgb[:, 32:64] = (0, 255, 0)
    array = {"bgr8": rgb[..., ::-1], "mono8": rgb[..., 1], "rgba8": np.dstack([rgb, np.full((64, 96), 7, np.uint8)])}
    msg = cdr_round_trip(image(array[encoding], encoding))
    got = codec.decode_rgb(round_trip(ros2.rgb_to_message(msg, jpeg_quality=95)).payload, "jpeg")
    want = rosmsg.decode_rgb(msg)
    assert np.abs(got.astype(int) - want).mean() < 4.0
    if encoding != "mono8":
        assert got[32, 10, 0] > 240 and got[32, 10, 1] < 20  # red stays red


def test_compressed_jpeg_passes_through_and_compressed_rgb8_is_reencoded(live_bag):
    msg = read_bag(live_bag, "/camera/color/image_raw", limit=1)[0]
    out = round_trip(ros2.rgb_to_message(msg))
    assert out.header.encoding == "jpeg" and out.payload == np.asarray(msg.data).tobytes()
    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[..., 0] = 255
    swapped = T["sensor_msgs/msg/CompressedImage"](
        header=header(), format="rgb8; jpeg compressed rgb8",
        data=np.frombuffer(cv2.imencode(".jpg", rgb)[1].tobytes(), np.uint8))  # RGB handed to OpenCV as is
    got = codec.decode_rgb(round_trip(ros2.rgb_to_message(swapped)).payload, "jpeg")
    assert got[..., 0].min() > 240 and got[..., 2].max() < 20
    bad = T["sensor_msgs/msg/CompressedImage"](header=header(), format="qoi", data=np.zeros(10, np.uint8))
    with pytest.raises(rosmsg.UnsupportedEncodingError, match="/cam"):
        ros2.rgb_to_message(bad, where="/cam")


def test_depth_compressed_passes_through_and_raw_depth_becomes_millimetres(live_bag, real_data_dir):
    msg = read_bag(live_bag, "/camera/depth/image_raw", limit=1)[0]
    assert "compressedDepth" in msg.format
    out = round_trip(ros2.depth_to_message(msg))
    np.testing.assert_array_equal(np.asarray(msg.data)[12:].tobytes(), out.payload)
    np.testing.assert_allclose(codec.decode_depth(out.payload, out.header, check_units=False),
                               rosmsg.decode_depth(msg), atol=1e-6)
    png = real_data_dir / "open3d_rgbd" / "depth" / "00000.png"
    mm = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    want = rosmsg.read_depth_png(png, 0.001)
    for msg in (image(mm, "16UC1"), image(mm, "mono16"), image(want, "32FC1")):
        out = round_trip(ros2.depth_to_message(cdr_round_trip(msg)))
        assert (out.header.width, out.header.height) == (640, 480)
        np.testing.assert_allclose(codec.decode_depth(out.payload, out.header), want, atol=0.0005 + 1e-6)
    with pytest.raises(rosmsg.UnsupportedEncodingError, match="/depth"):
        ros2.depth_to_message(image(mm.astype(np.uint8), "mono8"), where="/depth")


def test_camera_info_carries_k_and_the_extrinsic():
    K = [48.0, 0.0, 47.5, 0.0, 48.0, 35.5, 0.0, 0.0, 1.0]
    msg = T["sensor_msgs/msg/CameraInfo"](
        header=header(), height=72, width=96, distortion_model="plumb_bob", d=np.zeros(5), k=np.array(K),
        r=np.eye(3).ravel(), p=np.zeros(12), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    T_rc = np.eye(4)
    T_rc[:3, 3] = (0.4, 0.0, 1.5)
    out = round_trip(ros2.camera_info_to_message(cdr_round_trip(msg), T_robot_camera=T_rc))
    assert np.asarray(out.header.K).ravel().tolist() == K and (out.header.width, out.header.height) == (96, 72)
    assert np.asarray(out.header.T_robot_camera).tolist() == T_rc.tolist() and out.header.distortion == [0.0] * 5
    uncalibrated = dataclasses.replace(msg, k=np.zeros(9))
    with pytest.raises(ValueError, match="/camera_info"):
        ros2.camera_info_to_message(uncalibrated, where="/camera_info")


def test_a_real_husky_log_streams_into_the_assembler(real_data_dir):
    """Every wheel-odometry message and GPS fix of the Husky bag (ROS 1 types), converted and assembled."""
    bag = real_data_dir / "robot_localization" / "test1.bag"
    odometry = [round_trip(ros2.odometry_to_message(m)) for m in read_bag(bag, "/husky_velocity_controller/odom")]
    fixes = [round_trip(ros2.navsatfix_to_message(m)) for m in read_bag(bag, "/fix")]
    assert len(odometry) == 3952 and len(fixes) == 989
    raw = read_bag(bag, "/husky_velocity_controller/odom", limit=3)[2]
    assert (odometry[2].header.x, odometry[2].header.y, odometry[2].header.yaw) == rosmsg.pose_msg_to_se2(raw)
    # The GPS path converted to UTM is 395.2 m long (data README).
    lat = np.array([f.header.latitude_deg for f in fixes])
    lon = np.array([f.header.longitude_deg for f in fixes])
    e, n, epsg = latlon_to_utm(lat, lon)
    assert epsg == 32619 and path_length_m(np.stack([e, n], 1)) == pytest.approx(395.2, abs=0.1)
    assert fixes[0].header.cov_en_m2 == [[0.81, 0.0], [0.0, 0.81]]  # the east/north block of the ENU covariance
    assembler = FrameAssembler()
    messages = sorted(odometry + fixes, key=lambda m: m.header.stamp_ns)
    for m in messages:
        assembler.submit(m)
    s = assembler.stats()
    assert sum(s.received.values()) == len(messages) == sum(s.accepted.values()) + sum(s.rejected.values()) + s.pending
    assert s.accepted == {"odometry": 3952, "gps": 989} and s.rejected == {} and s.pending == 0


def test_navsatfix_without_a_fix_is_sent_as_such():
    status = T["sensor_msgs/msg/NavSatStatus"](status=-1, service=1)
    msg = T["sensor_msgs/msg/NavSatFix"](header=header(), status=status, latitude=float("nan"), longitude=0.0,
                                         altitude=float("nan"), position_covariance=np.zeros(9),
                                         position_covariance_type=0)
    out = round_trip(ros2.navsatfix_to_message(msg))
    assert out.header.has_fix is False and out.header.altitude_m is None and out.header.cov_en_m2 is None
    assert FrameAssembler().submit(out).rejections[0].reason == "gps.no_fix"


def test_the_estimate_becomes_a_pose_with_covariance_stamped():
    origin = np.array([603100.0, 4478900.0])
    cov = np.array([[0.5, 0.1, 0.01], [0.1, 0.4, 0.02], [0.01, 0.02, 0.03]])
    msg = ros2.estimate_to_pose_msg((603112.5, 4478890.25, 2.0), cov, stamp_ns=1_692_090_000_250_000_000,
                                    types=T, frame_id="map", origin_utm=origin)
    msg = cdr_round_trip(msg)  # a valid geometry_msgs/PoseWithCovarianceStamped on the wire
    assert msg.header.frame_id == "map" and (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_692_090_000,
                                                                                                   250_000_000)
    x, y, yaw = rosmsg.pose_msg_to_se2(msg)
    assert (x, y) == (12.5, -9.75) and yaw == pytest.approx(2.0)
    cov6 = msg.pose.covariance.reshape(6, 6)
    np.testing.assert_array_equal(cov6[np.ix_([0, 1, 5], [0, 1, 5])], cov)
    assert np.count_nonzero(cov6) == 9
    nan_cov = ros2.estimate_to_pose_msg((1.0, 2.0, 0.0), np.full((3, 3), np.nan), stamp_ns=0, types=T,
                                        frame_id="utm")
    assert not np.isnan(nan_cov.pose.covariance).any() and nan_cov.pose.pose.position.x == 1.0


def test_rviz_initial_pose_is_read_in_utm():
    origin = (603100.0, 4478900.0)
    q = rosmsg.quaternion_from_yaw(-1.2)
    cov = np.zeros(36)
    cov[0], cov[7], cov[35] = 0.25, 0.25, 0.06853891945200942  # RViz's "2D Pose Estimate" defaults
    msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=header(frame_id="map"),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=5.0, y=-3.0, z=0.0),
                                             orientation=T["geometry_msgs/msg/Quaternion"](
                                                 x=q[0], y=q[1], z=q[2], w=q[3])),
            covariance=cov))
    pose = ros2.initial_pose_from_msg(cdr_round_trip(msg), origin_utm=origin)
    assert (pose.x, pose.y) == (603105.0, 4478897.0) and pose.theta == pytest.approx(-1.2)
    assert pose.sigma_xy_m == pytest.approx(0.5) and pose.sigma_yaw_rad == pytest.approx(math.radians(15), rel=1e-3)
    assert pose.to_request() == {"x": 603105.0, "y": 4478897.0, "theta": pose.theta, "frame": "utm",
                                 "sigma_xy_m": pose.sigma_xy_m, "sigma_yaw_rad": pose.sigma_yaw_rad}
    msg = dataclasses.replace(msg, header=header(frame_id="utm"),
                              pose=dataclasses.replace(msg.pose, covariance=np.zeros(36)))
    absolute = ros2.initial_pose_from_msg(msg, origin_utm=origin)
    assert (absolute.x, absolute.sigma_xy_m, absolute.sigma_yaw_rad) == (5.0, None, None)
    assert "sigma_xy_m" not in absolute.to_request()
    msg = dataclasses.replace(msg, header=header(frame_id="odom"))
    with pytest.raises(ValueError, match="frame_id is 'odom'"):
        ros2.initial_pose_from_msg(msg, origin_utm=origin)


def test_the_bridge_derives_the_console_urls_and_parses_its_arguments():
    assert console_urls("ws://robot:8080/api/ingest") == ("ws://robot:8080/api/stream", "http://robot:8080")
    assert console_urls("wss://h/bevpf/api/ingest") == ("wss://h/bevpf/api/stream", "https://h/bevpf")
    with pytest.raises(ValueError, match="--url"):
        console_urls("http://robot:8080/api/ingest")
    args = parse_args(["--url", "ws://h:1/api/ingest", "--source", "husky_robot_localization"])
    assert args.frame_id == "map" and args.pose_topic == "/bevpf/pose" and args.token_env == "BEVPF_TOKEN"


def test_the_bridge_publishes_the_state_streams_estimate():
    from app.ros2_bridge import pose_msg_from_state

    state = {  # the console's state JSON (/api/stream), as the console contract writes it
        "version": 12, "timestamp_s": 1_692_090_000.25, "frame_index": 3,
        "estimate": {"x": 603112.5, "y": 4478890.25, "theta": 2.0, "lat": 40.4, "lon": -79.7,
                     "cov": [[0.5, 0.0, None], [0.0, 0.5, 0.0], [None, 0.0, 0.01]]},
        "map": {"origin": [603100.0, 4478900.0], "epsg": 32617},
    }
    msg, origin = pose_msg_from_state(state, types=T)
    msg = cdr_round_trip(msg)
    assert origin == (603100.0, 4478900.0) and rosmsg.pose_msg_to_se2(msg)[:2] == (12.5, -9.75)
    assert abs(msg.header.stamp.nanosec - 250_000_000) < 1000  # float seconds in the JSON: ~0.2 µs at this epoch
    assert msg.pose.covariance[35] == 0.01
    utm, _ = pose_msg_from_state(state, types=T, frame_id="utm")
    assert utm.header.frame_id == "utm" and utm.pose.pose.position.x == 603112.5
    assert pose_msg_from_state({**state, "estimate": None}, types=T) == (None, origin)

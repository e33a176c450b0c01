"""Message ↔ numpy conversions (bevpf_core.data.messages) on messages built with rosbags' types."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from bevpf_core.data import messages as rosmsg
from bevpf_core.data.messages import DepthUnitError, UnsupportedEncodingError
from bevpf_core.data.rosbag_writer import RosMessageFactory

ROS2 = RosMessageFactory()
ROS1 = RosMessageFactory(ros1=True)


def _smooth_rgb(h: int = 48, w: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 255 // (w - 1), yy * 255 // (h - 1), (xx + yy) * 255 // (h + w - 2)], -1).astype(np.uint8)


def _padded_image(array: np.ndarray, encoding: str, pad_bytes: int = 8, bigendian: bool = False):
    """An Image message whose rows carry `pad_bytes` of padding (step > width · channels · itemsize)."""
    arr = np.ascontiguousarray(array.astype(array.dtype.newbyteorder(">" if bigendian else "<")))
    rows = arr.reshape(arr.shape[0], -1).view(np.uint8)
    padded = np.concatenate([rows, np.full((rows.shape[0], pad_bytes), 0xAB, np.uint8)], axis=1)
    msg = ROS2.image(0, "cam", padded, "mono8")
    msg.encoding, msg.width, msg.is_bigendian = encoding, array.shape[1], int(bigendian)
    return msg


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_decode_rgb_raw_encodings_with_row_padding(encoding):
    rgb = _smooth_rgb()
    src = {
        "rgb8": rgb,
        "bgr8": rgb[..., ::-1],
        "rgba8": np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)]),
        "bgra8": np.dstack([rgb[..., ::-1], np.full(rgb.shape[:2], 7, np.uint8)]),
        "mono8": rgb[..., 0],
    }[encoding]
    out = rosmsg.decode_rgb(_padded_image(src, encoding))
    expected = np.repeat(rgb[..., :1], 3, axis=2) if encoding == "mono8" else rgb
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, expected)


def test_decode_rgb_compressed_png_exact_and_jpeg_close():
    rgb = _smooth_rgb()
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    png = ROS2.compressed_image(0, "cam", cv2.imencode(".png", bgr)[1].tobytes(), "rgb8; png compressed bgr8")
    np.testing.assert_array_equal(rosmsg.decode_rgb(png), rgb)
    jpg = ROS2.compressed_image(
        0, "cam", cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(), "jpeg"
    )
    err = np.abs(rosmsg.decode_rgb(jpg).astype(int) - rgb)
    assert err.mean() < 2.0 and err.max() < 30
    # An RGB array handed to OpenCV as is ("compressed rgb8") is not channel-swapped on decoding.
    raw_rgb = ROS2.compressed_image(0, "cam", cv2.imencode(".png", rgb)[1].tobytes(), "rgb8; png compressed rgb8")
    np.testing.assert_array_equal(rosmsg.decode_rgb(raw_rgb), rgb)


@pytest.mark.parametrize("encoding", ["bayer_rggb8", "yuv422", "16UC1", "rgb16"])
def test_unsupported_raw_colour_encoding_names_it_and_lists_supported(encoding):
    msg = ROS2.image(0, "cam", np.zeros((4, 8), np.uint16), "16UC1")
    msg.encoding = encoding
    with pytest.raises(UnsupportedEncodingError, match=rf"topic /cam.*'{encoding}'.*rgb8, bgr8, mono8"):
        rosmsg.decode_rgb(msg, where="topic /cam")
    with pytest.raises(UnsupportedEncodingError):
        rosmsg.check_rgb_encoding(msg, where="topic /cam")


def test_unsupported_compressed_colour_formats():
    qoi = ROS2.compressed_image(0, "cam", b"qoif" + bytes(32), "rgb8; qoi")
    with pytest.raises(UnsupportedEncodingError, match="'rgb8; qoi'.*neither JPEG nor PNG"):
        rosmsg.decode_rgb(qoi)
    depth = ROS2.compressed_image(0, "cam", bytes(20), "16UC1; compressedDepth png")
    with pytest.raises(UnsupportedEncodingError, match="depth image, not colour"):
        rosmsg.decode_rgb(depth)


def test_corrupt_compressed_image_is_an_error():
    msg = ROS2.compressed_image(0, "cam", b"\xff\xd8" + bytes(50), "jpeg")
    with pytest.raises(ValueError, match="does not decode"):
        rosmsg.decode_rgb(msg, where="frame 3")


def test_truncated_raw_image_is_an_error():
    msg = ROS2.image(0, "cam", _smooth_rgb(), "rgb8")
    msg.data = msg.data[:-10]
    with pytest.raises(ValueError, match="truncated"):
        rosmsg.decode_rgb(msg)


def test_decode_depth_16uc1_millimetres_little_and_big_endian():
    mm = np.array([[0, 1, 999, 1000], [12345, 65534, 65535, 500]], dtype=np.uint16)
    for bigendian in (False, True):
        out = rosmsg.decode_depth(_padded_image(mm, "16UC1", bigendian=bigendian), max_depth_m=100.0)
        expected = np.where((mm == 0) | (mm == 65535), 0, mm * np.float32(0.001)).astype(np.float32)
        np.testing.assert_array_equal(out, expected)
    # Beyond max_depth_m is invalid.
    out = rosmsg.decode_depth(ROS2.image(0, "d", mm, "16UC1"), max_depth_m=10.0)
    assert out[1, 0] == 0 and out[1, 1] == 0 and out[0, 3] == pytest.approx(1.0)


def test_decode_depth_32fc1_metres_with_invalid_values():
    depth = np.array([[1.5, np.nan, np.inf, -1.0], [0.0, 99.0, 101.0, 3.25]], dtype=np.float32)
    out = rosmsg.decode_depth(ROS2.image(0, "d", depth, "32FC1"), max_depth_m=100.0)
    np.testing.assert_array_equal(out, [[1.5, 0, 0, 0], [0, 99.0, 0, 3.25]])


def test_compressed_depth_16uc1_strips_the_12_byte_header():
    rng = np.random.default_rng(3)
    mm = rng.integers(300, 9000, (48, 64)).astype(np.uint16)
    mm[:3] = 0
    payload = rosmsg.encode_compressed_depth(mm)
    assert payload[12:16] == b"\x89PNG"  # the header comes first, then the PNG
    msg = ROS2.compressed_image(0, "d", payload, "16UC1; compressedDepth png")
    out = rosmsg.decode_depth(msg)
    np.testing.assert_allclose(out, np.where(mm == 0, 0, mm * 0.001), rtol=0, atol=1e-6)
    # Without stripping the header, the bytes would not be a PNG at all.
    assert cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_UNCHANGED) is None


def test_compressed_depth_32fc1_inverse_depth_quantisation():
    # compressed_depth_image_transport stores v = a / d + b (uint16), v = 0 invalid.
    depth = np.array([[0.5, 1.0, 2.0, 10.0], [0.0, 4.0, 8.0, 50.0]], dtype=np.float32)
    a, b = 1000.0, -10.0
    v = np.where(depth > 0, np.round(a / np.where(depth > 0, depth, 1) + b), 0).astype(np.uint16)
    payload = struct.pack("<iff", 0, a, b) + cv2.imencode(".png", v)[1].tobytes()
    out = rosmsg.decode_depth(ROS2.compressed_image(0, "d", payload, "32FC1; compressedDepth png"))
    expected = np.where(v == 0, 0, a / (v.astype(np.float64) - b))
    np.testing.assert_allclose(out, expected, rtol=1e-6)
    assert out[1, 0] == 0
    assert np.abs(out - depth).max() < 0.8  # quantisation error grows with depth (50 m → ~2.5 m step)


def test_plain_16bit_png_depth_and_rvl_rejected():
    mm = np.full((8, 8), 1234, np.uint16)
    png = ROS2.compressed_image(0, "d", cv2.imencode(".png", mm)[1].tobytes(), "16UC1; png compressed")
    np.testing.assert_allclose(rosmsg.decode_depth(png), 1.234, rtol=1e-6)
    rvl = ROS2.compressed_image(0, "d", bytes(40), "16UC1; compressedDepth rvl")
    with pytest.raises(UnsupportedEncodingError, match="RVL"):
        rosmsg.decode_depth(rvl)
    colour = ROS2.image(0, "d", _smooth_rgb(), "rgb8")
    with pytest.raises(UnsupportedEncodingError, match="'rgb8' is not supported for depth"):
        rosmsg.decode_depth(colour)


def test_depth_unit_check_catches_metres_in_16uc1_and_millimetres_in_32fc1():
    rng = np.random.default_rng(0)
    metres_as_int = rng.integers(1, 20, (48, 64)).astype(np.uint16)  # a driver that wrote metres
    with pytest.raises(DepthUnitError, match=r"median 0\.0\d+ m.*look like metres"):
        rosmsg.decode_depth(ROS2.image(0, "d", metres_as_int, "16UC1"), check_units=True, where="topic /d")
    mm_as_float = rng.uniform(500, 5000, (48, 64)).astype(np.float32)
    with pytest.raises(DepthUnitError, match=r"median \d+ m.*look like millimetres"):
        rosmsg.decode_depth(ROS2.image(0, "d", mm_as_float, "32FC1"), check_units=True)
    plausible = rng.integers(500, 8000, (48, 64)).astype(np.uint16)
    rosmsg.decode_depth(ROS2.image(0, "d", plausible, "16UC1"), check_units=True)
    # Too few valid pixels: not judged.
    sparse = np.zeros((48, 64), np.uint16)
    sparse[0, :10] = 3
    rosmsg.decode_depth(ROS2.image(0, "d", sparse, "16UC1"), check_units=True)


def test_camera_info_K_ros1_uppercase_and_ros2_lowercase():
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    for factory in (ROS1, ROS2):
        msg = factory.camera_info(0, "cam", K, 640, 480)
        np.testing.assert_array_equal(rosmsg.camera_info_K(msg), K)
    assert hasattr(ROS1.camera_info(0, "c", K, 1, 1), "K") and hasattr(ROS2.camera_info(0, "c", K, 1, 1), "k")
    with pytest.raises(ValueError, match="not a calibrated pinhole"):
        rosmsg.camera_info_K(ROS2.camera_info(0, "cam", np.zeros((3, 3)), 640, 480), where="/cam/info")


@pytest.mark.parametrize("kind", ["odometry", "pose_stamped", "pose_with_covariance_stamped"])
def test_pose_messages_to_se2(kind):
    rng = np.random.default_rng(1)
    for _ in range(20):
        pose = np.array([rng.uniform(-1e6, 1e6), rng.uniform(0, 1e7), rng.uniform(-np.pi, np.pi)])
        if kind == "odometry":
            msg = ROS2.odometry(0, "odom", "base_link", pose)
        else:
            msg = getattr(ROS2, kind)(0, "map", pose)
        x, y, yaw = rosmsg.pose_msg_to_se2(msg)
        assert (x, y) == (pose[0], pose[1])  # float64 positions are carried exactly
        assert abs(np.angle(np.exp(1j * (yaw - pose[2])))) < 1e-12


def test_navsatfix_covariance_and_fix_status():
    cov = np.array([[0.64, 0.1], [0.1, 0.81]])
    fix = rosmsg.navsatfix_to_arrays(ROS2.navsatfix(0, "gps", 42.37, -71.14, cov))
    np.testing.assert_array_equal(fix.cov_en_m2, cov)
    assert fix.has_fix and (fix.lat_deg, fix.lon_deg) == (42.37, -71.14)
    no_fix = ROS2.navsatfix(0, "gps", 0.0, 0.0, cov, status=-1)
    assert not rosmsg.navsatfix_to_arrays(no_fix).has_fix
    unknown = ROS2.navsatfix(0, "gps", 42.37, -71.14, cov)
    unknown.position_covariance_type = 0
    assert np.isnan(rosmsg.navsatfix_to_arrays(unknown).cov_en_m2).all()


def test_transform_round_trip_through_tf_message():
    rng = np.random.default_rng(2)
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    msg = ROS2.tf_message(0, [("base_link", "cam", T)])
    np.testing.assert_allclose(rosmsg.matrix_from_transform(msg.transforms[0].transform), T, atol=1e-12)


def test_read_depth_png_scales_and_marks_invalid(tmp_path):
    raw = np.array([[0, 1000, 2500], [65535, 5000, 12]], dtype=np.uint16)
    path = tmp_path / "d.png"
    cv2.imwrite(str(path), raw)
    np.testing.assert_allclose(rosmsg.read_depth_png(path, 0.001), [[0, 1.0, 2.5], [0, 5.0, 0.012]], rtol=1e-6)
    np.testing.assert_allclose(rosmsg.read_depth_png(path, 1 / 5000), [[0, 0.2, 0.5], [0, 1.0, 0.0024]], rtol=1e-6)
    assert rosmsg.read_depth_png(path, 0.001, max_depth_m=3.0)[1, 1] == 0
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="single-channel uint16"):
        rosmsg.read_depth_png(tmp_path / "c.png", 0.001)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        rosmsg.read_depth_png(tmp_path / "missing.png", 0.001)

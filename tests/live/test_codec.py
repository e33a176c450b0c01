"""RGB and depth payloads: real camera files, round trips, every refusal by name, fuzzed corruptions.

Nothing here reads the wall clock: that a decompression bomb is refused before decoding is shown by the
memory the refusal allocates (`tracemalloc`), not by how long it takes.

Real data: Open3D's RGB-D test frames (isl-org/Open3D, MIT): 640 × 480 JPEG colour and 16-bit PNG depth
in millimetres.
"""

from __future__ import annotations

import contextlib
import struct
import tracemalloc
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bevpf_core.data.messages import read_depth_png
from bevpf_core.live import codec
from bevpf_core.live.schema import DepthHeader, IngestLimits, MessageRejected


def reason(fn, *args, **kwargs) -> str:
    with pytest.raises(MessageRejected) as info:
        fn(*args, **kwargs)
    return info.value.reason


def png_header_only(width: int, height: int, bit_depth: int = 8, colour: int = 2) -> bytes:
    """A PNG signature + a valid IHDR chunk declaring a size, and nothing else."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk))


def test_real_jpeg_and_depth_png_decode_as_opencv_and_the_bag_reader_do(real_data_dir):
    color = real_data_dir / "open3d_rgbd" / "color" / "00000.jpg"
    depth = real_data_dir / "open3d_rgbd" / "depth" / "00000.png"
    jpeg, png = color.read_bytes(), depth.read_bytes()
    assert codec.image_size(jpeg)[:3] == ("jpeg", 640, 480)
    assert codec.image_size(png) == ("png", 640, 480, 16, 1)
    rgb = codec.decode_rgb(jpeg, "jpeg")
    np.testing.assert_array_equal(rgb, cv2.cvtColor(cv2.imread(str(color)), cv2.COLOR_BGR2RGB))
    depth_m = codec.decode_depth(png, DepthHeader(stamp_ns=0, encoding="png16"))
    np.testing.assert_array_equal(depth_m, read_depth_png(depth, 0.001))
    assert 0.3 < np.median(depth_m[depth_m > 0]) < 5.0  # an indoor scene, metres


def test_rgb_round_trips():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(codec.decode_rgb(codec.encode_rgb(rgb, "png"), "png"), rgb)
    smooth = cv2.GaussianBlur(rgb, (0, 0), 4)
    back = codec.decode_rgb(codec.encode_rgb(smooth, "jpeg", jpeg_quality=95), "jpeg")
    assert back.shape == smooth.shape and np.abs(back.astype(int) - smooth).mean() < 3.0
    # Channel order survives: a pure red image stays red.
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 255
    assert codec.decode_rgb(codec.encode_rgb(red, "jpeg"), "jpeg")[..., 0].min() > 240


def test_depth_round_trips_and_invalid_pixels():
    depth = np.linspace(0.5, 60.0, 48 * 64, dtype=np.float32).reshape(48, 64)
    depth[0, :4] = [0.0, np.nan, np.inf, -1.0]
    png16 = codec.decode_depth(codec.encode_depth(depth, "png16"), DepthHeader(stamp_ns=0, encoding="png16"))
    valid = np.isfinite(depth) & (depth > 0)
    np.testing.assert_allclose(png16[valid], depth[valid], atol=0.0005 + 1e-6)
    assert (png16[0, :4] == 0).all()
    raw = codec.encode_depth(depth, "float32")
    header = DepthHeader(stamp_ns=0, encoding="float32", width=64, height=48)
    f32 = codec.decode_depth(raw, header)
    np.testing.assert_array_equal(f32[valid], depth[valid])
    assert (f32[0, :4] == 0).all()
    # Beyond max_depth_m, and beyond the 65.534 m a millimetre PNG holds: invalid.
    assert (codec.decode_depth(raw, header, max_depth_m=30.0)[depth > 30.0] == 0).all()
    far = np.full((8, 8), 70.0, np.float32)
    far[0, 0] = 1.0
    far_png = codec.decode_depth(codec.encode_depth(far, "png16"), DepthHeader(stamp_ns=0, encoding="png16"),
                                 check_units=False)
    assert far_png[0, 0] == pytest.approx(1.0) and (far_png.ravel()[1:] == 0).all()
    # The header's scale (TUM: 5000 units per metre) and the source default apply to png16.
    tum = codec.encode_depth(depth, "png16", scale_m_per_unit=0.0002)
    out = codec.decode_depth(tum, DepthHeader(stamp_ns=0, encoding="png16", scale_m_per_unit=0.0002),
                             max_depth_m=100)
    np.testing.assert_allclose(out[valid & (depth < 13.0)], depth[valid & (depth < 13.0)], atol=1.1e-4)
    out = codec.decode_depth(tum, DepthHeader(stamp_ns=0, encoding="png16"), default_scale_m_per_unit=0.0002)
    np.testing.assert_allclose(out[valid & (depth < 13.0)], depth[valid & (depth < 13.0)], atol=1.1e-4)


def test_rgb_refusals(real_data_dir):
    jpeg = (real_data_dir / "open3d_rgbd" / "color" / "00000.jpg").read_bytes()
    png = codec.encode_rgb(np.zeros((8, 8, 3), np.uint8), "png")
    assert reason(codec.decode_rgb, jpeg[: len(jpeg) // 2], "jpeg") == "rgb.corrupt"  # no end marker
    assert reason(codec.decode_rgb, png[:-20], "png") == "rgb.corrupt"
    assert reason(codec.decode_rgb, b"GIF89a" + bytes(50), "png") == "rgb.corrupt"
    assert reason(codec.decode_rgb, b"\xff\xd8\xff\xd9", "jpeg") == "rgb.corrupt"  # no frame header
    assert reason(codec.decode_rgb, png, "jpeg") == "rgb.encoding_mismatch"
    assert reason(codec.decode_rgb, jpeg, "jpeg", IngestLimits(max_width_px=320)) == "rgb.too_large"
    garbled = bytearray(jpeg)
    garbled[len(jpeg) // 2 : len(jpeg) // 2 + 4000] = bytes(4000)  # data zeroed: decodes (grey) or refused
    try:
        assert codec.decode_rgb(bytes(garbled), "jpeg").shape == (480, 640, 3)
    except MessageRejected as exc:
        assert exc.reason == "rgb.corrupt"


def _peak_allocated_bytes(fn, *args, **kwargs) -> int:
    """The most memory Python and numpy (OpenCV's output arrays included) held at once during `fn(...)`;
    whether it returned or raised."""
    tracemalloc.start()
    try:
        with contextlib.suppress(MessageRejected):
            fn(*args, **kwargs)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_decompression_bomb_is_refused_before_decoding():
    # A real 2000 × 2000 PNG of ~15 KB that decodes to 12 MB: refused under limits below its size
    # without the decode's allocation (measured, not timed: decoding it allocates the image and more).
    flat = codec.encode_rgb(np.zeros((2000, 2000, 3), np.uint8), "png")
    assert len(flat) < 50_000
    assert _peak_allocated_bytes(codec.decode_rgb, flat, "png") > 12_000_000
    tight = IngestLimits(max_pixels=1000 * 1000)
    assert reason(codec.decode_rgb, flat, "png", tight) == "rgb.too_large"
    assert _peak_allocated_bytes(codec.decode_rgb, flat, "png", tight) < 1_000_000
    # Headers alone declaring huge images (120 GB as RGB; 20 GB of depth): refused by their declared size.
    bomb = png_header_only(200_000, 200_000)
    assert reason(codec.decode_rgb, bomb, "png") == "rgb.too_large"
    assert _peak_allocated_bytes(codec.decode_rgb, bomb, "png") < 1_000_000
    assert reason(codec.decode_depth, png_header_only(100_000, 100_000, 16, 0),
                  DepthHeader(stamp_ns=0, encoding="png16")) == "depth.too_large"
    assert reason(codec.decode_rgb, png_header_only(0, 10), "png") == "rgb.empty"
    # A real JPEG with its SOF patched to 60000 × 60000.
    jpeg = bytearray(codec.encode_rgb(np.zeros((8, 8, 3), np.uint8)))
    sof = next(i for i in range(2, len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] == 0xC0)
    jpeg[sof + 5 : sof + 9] = struct.pack(">HH", 60000, 60000)
    assert codec.image_size(bytes(jpeg))[1:3] == (60000, 60000)
    assert reason(codec.decode_rgb, bytes(jpeg), "jpeg") == "rgb.too_large"


def test_depth_refusals():
    header = DepthHeader(stamp_ns=0, encoding="png16")
    eight_bit = codec.encode_rgb(np.zeros((8, 8, 3), np.uint8), "png")
    assert reason(codec.decode_depth, eight_bit, header) == "depth.not_16bit"
    ok16, colour16 = cv2.imencode(".png", np.ones((8, 8, 3), np.uint16))
    assert reason(codec.decode_depth, colour16.tobytes(), header) == "depth.not_16bit"
    assert reason(codec.decode_depth, codec.encode_rgb(np.zeros((8, 8, 3), np.uint8)), header) == "depth.not_16bit"
    assert reason(codec.decode_depth, codec.encode_depth(np.zeros((8, 8)), "png16"), header) == "depth.empty"
    sized = DepthHeader(stamp_ns=0, encoding="png16", width=9, height=8)
    assert reason(codec.decode_depth, codec.encode_depth(np.ones((8, 8)), "png16"), sized) == "depth.size_mismatch"
    f32 = DepthHeader(stamp_ns=0, encoding="float32", width=8, height=8)
    assert reason(codec.decode_depth, np.full((8, 8), np.nan, "<f4").tobytes(), f32) == "depth.empty"
    assert reason(codec.decode_depth, np.full((8, 8), np.inf, "<f4").tobytes(), f32) == "depth.empty"
    assert reason(codec.decode_depth, b"\x00" * 10, f32) == "depth.size_mismatch"
    millimetres = np.random.default_rng(0).uniform(500, 5000, (16, 16)).astype("<f4")  # mm sent as metres
    assert reason(codec.decode_depth, millimetres.tobytes(), DepthHeader(
        stamp_ns=0, encoding="float32", width=16, height=16)) == "depth.implausible_units"
    big = DepthHeader(stamp_ns=0, encoding="float32", width=5000, height=5000)
    assert reason(codec.decode_depth, b"\x00" * 16, big) == "depth.too_large"


def test_encoders_check_their_input():
    with pytest.raises(ValueError, match="uint8"):
        codec.encode_rgb(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="encoding"):
        codec.encode_rgb(np.zeros((4, 4, 3), np.uint8), "bmp")
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        codec.encode_depth(np.zeros((4, 4, 1)))
    with pytest.raises(ValueError, match="encoding"):
        codec.encode_depth(np.zeros((4, 4)), "exr")


_JPEG = codec.encode_rgb(np.random.default_rng(1).integers(0, 256, (24, 32, 3), dtype=np.uint8), "jpeg")
_PNG = codec.encode_rgb(np.random.default_rng(2).integers(0, 256, (24, 32, 3), dtype=np.uint8), "png")
_DEPTH = codec.encode_depth(np.random.default_rng(3).uniform(1, 30, (24, 32)), "png16")


def _mutate(data: bytes, flips: list[tuple[int, int]], cut: int | None) -> bytes:
    out = bytearray(data)
    for pos, value in flips:
        out[pos % len(out)] = value
    return bytes(out[:cut] if cut is not None else out)


_FUZZ_LIMITS = IngestLimits(max_width_px=256, max_height_px=256, max_pixels=128 * 128)


@settings(max_examples=1000, deadline=None, derandomize=True)
@given(
    st.sampled_from(["jpeg", "png", "depth"]),
    st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=6),
    st.one_of(st.none(), st.integers(0, 2000)),
)
def test_corrupted_payloads_decode_or_are_refused_by_name(kind, flips, cut):
    """(Tight size limits: a flipped size field within the real limits makes OpenCV allocate the
    declared image, which is allowed but slow to fuzz.)"""
    source = {"jpeg": _JPEG, "png": _PNG, "depth": _DEPTH}[kind]
    data = _mutate(source, flips, cut)
    try:
        if kind == "depth":
            out = codec.decode_depth(data, DepthHeader(stamp_ns=0, encoding="png16"), _FUZZ_LIMITS,
                                     check_units=False)
            assert out.dtype == np.float32 and out.ndim == 2
        else:
            out = codec.decode_rgb(data, kind, _FUZZ_LIMITS)
            assert out.dtype == np.uint8 and out.shape[2] == 3
    except MessageRejected as exc:
        assert exc.reason.split(".")[0] in ("rgb", "depth")

"""msg_adapters/image.py (named test_image_msg to stay distinct from tests/g2sr_core/test_image.py)."""
import struct
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from msg_adapters.errors import MessageDecodeError
from msg_adapters.image import (
    color_to_compressed_msg, color_to_image_msg, compressed_image_size, decode_color, decode_depth, decode_if_size, depth_to_image_msg,
)

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, (6, 7, 3), dtype=np.uint8)


def raw(encoding, arr, step=None, bigendian=False):
    h, w = arr.shape[:2]
    rows = arr.reshape(h, -1).view(np.uint8).reshape(h, -1)
    step = rows.shape[1] if step is None else step
    padded = np.zeros((h, step), np.uint8)
    padded[:, : rows.shape[1]] = rows
    return SimpleNamespace(height=h, width=w, encoding=encoding, is_bigendian=int(bigendian), step=step, data=padded.tobytes())


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "8UC3"])
def test_colour_encodings(encoding):
    order = RGB if encoding == "rgb8" or encoding == "rgba8" else RGB[:, :, ::-1]
    if encoding.endswith("a8"):
        order = np.concatenate([order, np.full((6, 7, 1), 77, np.uint8)], axis=2)
    assert np.array_equal(decode_color(raw(encoding, np.ascontiguousarray(order))), RGB)


@pytest.mark.parametrize("encoding", ["rgb16", "bgr16", "rgba16", "bgra16"])
@pytest.mark.parametrize("bigendian", [False, True])
def test_16_bit_colour_encodings_keep_the_high_byte(encoding, bigendian):
    order = RGB if encoding.startswith("rgb") else RGB[:, :, ::-1]
    if encoding.endswith("a16"):
        order = np.concatenate([order, np.full((6, 7, 1), 77, np.uint8)], axis=2)
    wide = order.astype(np.uint16) * 256 + 255  # the low byte must not leak into the result
    msg = raw(encoding, np.ascontiguousarray(wide.astype(">u2" if bigendian else "<u2")), step=7 * wide.shape[2] * 2 + 6,
              bigendian=bigendian)
    assert np.array_equal(decode_color(msg), RGB)


def test_mono_encodings():
    g = RGB[:, :, 0].copy()
    assert np.array_equal(decode_color(raw("mono8", g)), np.repeat(g[:, :, None], 3, 2))
    g16 = g.astype(np.uint16) * 257
    assert np.array_equal(decode_color(raw("mono16", g16)), np.repeat(g[:, :, None], 3, 2))
    be = raw("mono16", g16.astype(">u2"), bigendian=True)
    assert np.array_equal(decode_color(be), np.repeat(g[:, :, None], 3, 2))


def test_step_padding_is_dropped():
    msg = raw("rgb8", RGB, step=7 * 3 + 11)
    assert np.array_equal(decode_color(msg), RGB)


def test_bad_messages_raise_decode_error():
    with pytest.raises(MessageDecodeError, match="yuv422"):
        decode_color(raw("yuv422", RGB[:, :, :2].copy()))
    short = raw("rgb8", RGB)
    short.data = short.data[:-1]
    with pytest.raises(MessageDecodeError, match="expected step\\*height"):
        decode_color(short)
    bad_step = raw("rgb8", RGB)
    bad_step.step = 5
    with pytest.raises(MessageDecodeError, match="step"):
        decode_color(bad_step)
    with pytest.raises(MessageDecodeError, match="not supported"):
        decode_depth(raw("rgb8", RGB))
    with pytest.raises(MessageDecodeError, match="could not decode"):
        decode_color(SimpleNamespace(format="jpeg", data=b"not a jpeg at all"))


def test_rclpy_image_builders_round_trip():
    for enc in ("rgb8", "bgr8"):
        msg = color_to_image_msg(RGB, 1_500_000_000, "cam", enc)
        assert (msg.encoding, msg.width, msg.height, msg.step, msg.header.frame_id) == (enc, 7, 6, 21, "cam")
        assert np.array_equal(decode_color(msg), RGB)
    mono = decode_color(color_to_image_msg(RGB, 0, "cam", "mono8"))
    assert np.array_equal(mono[:, :, 0], mono[:, :, 2])
    with pytest.raises(ValueError, match="uint8"):
        color_to_image_msg(RGB.astype(np.float32), 0, "cam")


def test_compressed_round_trip():
    png = color_to_compressed_msg(RGB, 0, "cam", "png")
    assert "png" in png.format
    assert np.array_equal(decode_color(png), RGB)  # lossless
    smooth = np.dstack(list(np.meshgrid(np.linspace(0, 255, 64), np.linspace(0, 255, 48))) + [np.full((48, 64), 128.0)]).astype(np.uint8)
    jpg = decode_color(color_to_compressed_msg(smooth, 0, "cam", "jpeg", 95))
    assert np.abs(jpg.astype(int) - smooth).mean() < 2.0  # channel order preserved (RGB, not BGR)


def test_depth_round_trip_and_invalid_values():
    d = RNG.uniform(0.3, 8.0, (5, 4)).astype(np.float32)
    d[0, 0], d[1, 1] = np.nan, 0.0
    d32 = decode_depth(depth_to_image_msg(d, 0, "cam"))
    assert np.isnan(d32[0, 0]) and np.isnan(d32[1, 1])
    ok = np.isfinite(d) & (d > 0)
    assert np.array_equal(d32[ok], d[ok])
    m16 = depth_to_image_msg(np.where(ok, d, np.float32(70.0)), 0, "cam", "16UC1")  # > 65.535 m -> invalid
    d16 = decode_depth(m16)
    assert np.isnan(d16[~ok]).all()
    assert np.abs(d16[ok] - d[ok]).max() <= 0.0005 + 1e-6
    inf = raw("32FC1", np.array([[np.inf, -1.0, 2.0]], np.float32))
    assert np.isnan(decode_depth(inf)[0, :2]).all() and decode_depth(inf)[0, 2] == 2.0
    be = raw("32FC1", np.array([[1.25, 3.5]], ">f4"), bigendian=True)
    assert np.array_equal(decode_depth(be), np.array([[1.25, 3.5]], np.float32))


def claiming(msg, width, height):
    """The compressed message with its header's size patched (the pixel data unchanged)."""
    data = bytearray(msg.data)
    if data[:4] == b"\x89PNG":
        data[16:24] = struct.pack(">II", width, height)
    else:
        i = 2
        while data[i + 1] not in (0xC0, 0xC1, 0xC2):  # to the frame header, over the other segments
            i += 2 + struct.unpack(">H", bytes(data[i + 2:i + 4]))[0]
        data[i + 5:i + 9] = struct.pack(">HH", height, width)
    return SimpleNamespace(format=msg.format, data=bytes(data))


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_the_size_a_compressed_header_claims_is_read_without_decoding(fmt):
    msg = color_to_compressed_msg(RGB, 0, "cam", fmt)
    assert compressed_image_size(msg) == (7, 6)
    # a 17 KB JPEG claiming 32767x32767 took 12 s and 6 GB to decode: the node compares this size first
    assert compressed_image_size(claiming(msg, 32767, 32000)) == (32767, 32000)
    assert compressed_image_size(SimpleNamespace(format=fmt, data=bytes(msg.data)[:3])) is None
    assert compressed_image_size(SimpleNamespace(format="bmp", data=cv2.imencode(".bmp", RGB)[1].tobytes())) is None
    assert compressed_image_size(color_to_image_msg(RGB, 0, "cam")) is None  # a raw Image has no header to read
    # decoded anyway: OpenCV refuses it (by raising cv2.error or by returning None, which is MessageDecodeError either way)
    with pytest.raises(MessageDecodeError, match="OpenCV (refused the data|could not decode)"):
        decode_color(claiming(msg, 65535, 65535))


def test_compressed_depth_formats():
    mm = np.array([[0, 1000, 2500], [65535, 12, 400]], np.uint16)
    ok, png = cv2.imencode(".png", mm)
    hdr = struct.pack("<iff", 0, 0.0, 0.0)
    d = decode_depth(SimpleNamespace(format="16UC1; compressedDepth png", data=hdr + png.tobytes()))
    expect = mm.astype(np.float32) * np.float32(1e-3)
    expect[mm == 0] = np.nan
    np.testing.assert_array_equal(d, expect)
    # 32FC1 compressedDepth stores quantised inverse depth q = A / d + B
    A, B = 100.0, -10.0
    depth = np.array([[1.0, 2.0, 0.0]], np.float32)
    q = np.where(depth > 0, A / np.where(depth > 0, depth, 1) + B, 0).astype(np.uint16)
    ok, png = cv2.imencode(".png", q)
    d = decode_depth(SimpleNamespace(format="32FC1; compressedDepth png", data=struct.pack("<iff", 0, A, B) + png.tobytes()))
    np.testing.assert_allclose(d[0, :2], [1.0, 2.0], rtol=1e-6)
    assert np.isnan(d[0, 2])
    with pytest.raises(MessageDecodeError, match="depth image, not colour"):
        decode_color(SimpleNamespace(format="16UC1; compressedDepth png", data=hdr + png.tobytes()))
    ok, png16 = cv2.imencode(".png", mm)
    plain = decode_depth(SimpleNamespace(format="png", data=png16.tobytes()))
    np.testing.assert_array_equal(plain, expect)


def test_one_row_views_get_the_step_of_their_own_row():
    """numpy calls a one-row slice contiguous whatever its row stride, so strides[0] was the parent's row."""
    rgb = RNG.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    depth = RNG.uniform(0.5, 4.0, (64, 64)).astype(np.float32)  # 32FC1 then takes the view as it is
    for view in (rgb[:1, :10], rgb[:1, :1]):
        msg = color_to_image_msg(view, 0, "cam")
        assert msg.step == view.shape[1] * 3 and np.array_equal(decode_color(msg), view)
    for encoding in ("32FC1", "16UC1"):
        msg = depth_to_image_msg(depth[:1, :5], 0, "cam", encoding)
        assert msg.step == 5 * (4 if encoding == "32FC1" else 2)
        np.testing.assert_allclose(decode_depth(msg), depth[:1, :5], atol=1e-3)


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_decode_if_size_decodes_only_an_image_of_the_expected_size(fmt):
    msg, calls = color_to_compressed_msg(RGB, 0, "cam", fmt), []

    def decode(m):
        calls.append(m)
        return decode_color(m)

    image, size = decode_if_size(decode, msg, 7, 6)
    assert size == (7, 6) and image.shape == (6, 7, 3)
    assert decode_if_size(decode, claiming(msg, 32767, 32000), 7, 6) == (None, (32767, 32000)) and len(calls) == 1
    raw = color_to_image_msg(RGB, 0, "cam")  # no header to read: decoded, and its size is the decoded one
    assert decode_if_size(decode, raw, 70, 60)[1] == (7, 6) and len(calls) == 2

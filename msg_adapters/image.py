"""sensor_msgs/Image and CompressedImage <-> numpy (REP 117/118 depth, OpenCV for compression).

Duck-typed: works on rclpy messages and on rosbags-deserialized messages alike. A message is treated
as a CompressedImage when it has a ``format`` attribute.
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np
from sensor_msgs.msg import CompressedImage, Image

from msg_adapters._buffer import as_bytes
from msg_adapters.errors import MessageDecodeError
from msg_adapters.time import make_header as _header

# encoding -> (channels, numpy dtype, channel order of the colour data or None for grey)
_RAW_LAYOUTS: dict[str, tuple[int, str, str | None]] = {
    "rgb8": (3, "u1", "rgb"),
    "bgr8": (3, "u1", "bgr"),
    "rgba8": (4, "u1", "rgb"),
    "bgra8": (4, "u1", "bgr"),
    "mono8": (1, "u1", None),
    "8UC1": (1, "u1", None),
    "mono16": (1, "u2", None),
    "rgb16": (3, "u2", "rgb"),
    "bgr16": (3, "u2", "bgr"),
    "rgba16": (4, "u2", "rgb"),
    "bgra16": (4, "u2", "bgr"),
    "16UC1": (1, "u2", None),
    "8UC3": (3, "u1", "bgr"),  # OpenCV's (and cv_bridge's) default order for untyped 3-channel images
    "8UC4": (4, "u1", "bgr"),
    "32FC1": (1, "f4", None),
}
# 16-bit colour keeps its high byte, as mono16 (and as compressed 16-bit PNGs) do
_COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "mono16", "8UC3", "8UC4", "rgb16", "bgr16", "rgba16", "bgra16")
_DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_MM = 1e-3


def _is_compressed(msg) -> bool:
    return hasattr(msg, "format")


def _raw_array(msg, allowed: tuple[str, ...]) -> tuple[np.ndarray, str]:
    """Raw Image -> ([H, W, C] array in native byte order, encoding); honours step and is_bigendian."""
    encoding = str(msg.encoding)
    if encoding not in allowed:
        raise MessageDecodeError(f"Image.encoding {encoding!r} not supported here (expected one of {', '.join(allowed)})")
    channels, kind, _ = _RAW_LAYOUTS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise MessageDecodeError(f"Image size {width}x{height} is empty")
    itemsize = np.dtype(kind).itemsize
    row_bytes = width * channels * itemsize
    if step < row_bytes:
        raise MessageDecodeError(f"Image.step {step} < width*channels*bytes = {row_bytes} for {encoding} {width}x{height}")
    buf = as_bytes(msg.data, "Image.data")
    if buf.size != step * height:
        raise MessageDecodeError(
            f"Image.data has {buf.size} bytes, expected step*height = {step}*{height} = {step * height} ({encoding} {width}x{height})"
        )
    rows = buf.reshape(height, step)[:, :row_bytes]  # drop the per-row padding
    order = ">" if (bool(msg.is_bigendian) and itemsize > 1) else "<"
    arr = np.ascontiguousarray(rows).view(np.dtype(order + kind)).reshape(height, width, channels)
    return arr.astype(np.dtype(kind).newbyteorder("="), copy=False), encoding


_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (not DHT, JPG, DAC)


def compressed_image_size(msg) -> tuple[int, int] | None:
    """(width, height) that a PNG or JPEG CompressedImage's header claims, read without decoding; None for
    a raw Image, other formats or a header that does not parse. Lets a caller that knows the camera's size
    refuse a mismatch before decoding: a 17 KB JPEG claiming 32767x32767 took 12 s and 6 GB to decode."""
    if not _is_compressed(msg):
        return None
    buf = as_bytes(msg.data, "CompressedImage.data").tobytes()
    if buf[:8] == b"\x89PNG\r\n\x1a\n" and buf[12:16] == b"IHDR" and len(buf) >= 24:
        return int.from_bytes(buf[16:20], "big"), int.from_bytes(buf[20:24], "big")
    if buf[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(buf) and buf[i] == 0xFF:  # marker segments up to the frame header
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
        elif marker in _JPEG_SOF:
            if i + 9 > len(buf):
                return None
            return int.from_bytes(buf[i + 7:i + 9], "big"), int.from_bytes(buf[i + 5:i + 7], "big")
        elif marker == 0xDA:  # scan data before any frame header: not a JPEG OpenCV decodes either
            return None
        elif marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
        else:
            i += 2 + int.from_bytes(buf[i + 2:i + 4], "big")
    return None


def decode_if_size(decode: Callable[[object], np.ndarray], msg, width: int, height: int) -> tuple[np.ndarray | None, tuple[int, int]]:
    """(decode(msg), its (width, height)), or (None, the size its header claims) when a compressed image's
    header claims another size than width x height: such an image is not decoded. The caller compares
    the size. MessageDecodeError as decode raises it."""
    claimed = compressed_image_size(msg)
    if claimed not in (None, (width, height)):
        return None, claimed
    image = decode(msg)
    return image, (image.shape[1], image.shape[0])


def _imdecode(msg) -> np.ndarray:
    buf = as_bytes(msg.data, "CompressedImage.data")
    if buf.size == 0:
        raise MessageDecodeError(f"CompressedImage.data is empty (format {msg.format!r})")
    img = _cv_decode(buf, f"CompressedImage with format {msg.format!r}")
    if img is None:
        raise MessageDecodeError(f"CompressedImage with format {msg.format!r}: OpenCV could not decode {buf.size} bytes")
    return img


def _cv_decode(buf: np.ndarray, what: str) -> np.ndarray | None:
    """cv2.imdecode, whose refusals (a header claiming more than OpenCV's pixel limit, e.g. from one
    flipped bit) are cv2.error rather than None: both are a message that does not decode."""
    try:
        return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise MessageDecodeError(f"{what}: OpenCV refused the data: {str(err).strip().splitlines()[-1]}") from None


def decode_color(msg) -> np.ndarray:
    """Image or CompressedImage -> [H, W, 3] uint8 RGB."""
    if _is_compressed(msg):
        if "compresseddepth" in str(msg.format).lower():
            raise MessageDecodeError(f"CompressedImage format {msg.format!r} is a depth image, not colour")
        img = _imdecode(msg)
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        elif img.dtype != np.uint8:
            raise MessageDecodeError(f"CompressedImage {msg.format!r} decoded to unsupported dtype {img.dtype}")
        if img.ndim == 2:
            return np.repeat(img[:, :, None], 3, axis=2)
        code = cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB  # imdecode returns BGR(A)
        return cv2.cvtColor(img, code)
    arr, encoding = _raw_array(msg, _COLOR_ENCODINGS)
    if arr.dtype == np.uint16:
        arr = (arr >> 8).astype(np.uint8)
    order = _RAW_LAYOUTS[encoding][2]
    if order is None:
        return np.repeat(arr, 3, axis=2)
    rgb = arr[:, :, :3]
    if order == "bgr":
        rgb = rgb[:, :, ::-1]
    return np.ascontiguousarray(rgb)


def _mm_to_m(mm: np.ndarray) -> np.ndarray:
    depth = mm.astype(np.float32) * np.float32(_MM)
    depth[mm == 0] = np.nan
    return depth


def _clean_metres(depth: np.ndarray) -> np.ndarray:
    depth = depth.astype(np.float32, copy=True)
    depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    return depth


def _decode_compressed_depth(msg) -> np.ndarray:
    """image_transport "compressedDepth": a 12-byte header (int32 format, float quantA, quantB) + PNG."""
    fmt = str(msg.format)
    buf = as_bytes(msg.data, "CompressedImage.data")
    if buf.size <= 12:
        raise MessageDecodeError(f"compressedDepth payload of {buf.size} bytes is too short for its 12-byte header")
    quant_a, quant_b = np.frombuffer(buf[4:12].tobytes(), dtype="<f4")
    img = _cv_decode(buf[12:], f"compressedDepth ({fmt!r})")
    if img is None:
        raise MessageDecodeError(f"compressedDepth ({fmt!r}): OpenCV could not decode the PNG payload")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise MessageDecodeError(f"compressedDepth ({fmt!r}) decoded to {img.dtype} {img.shape}, expected a uint16 image")
    if fmt.lstrip().startswith("32FC1"):
        # inverse-depth quantisation of the image_transport plugin: depth = A / (q - B), q = 0 invalid
        q = img.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(quant_a) / (q - np.float32(quant_b))
        depth[img == 0] = np.nan
        return _clean_metres(depth)
    return _mm_to_m(img)


def decode_depth(msg) -> np.ndarray:
    """Depth Image (16UC1/mono16 mm, 0 invalid; 32FC1 m, 0/NaN/inf invalid) or compressed depth -> [H, W] float32 m, NaN invalid."""
    if _is_compressed(msg):
        if "compresseddepth" in str(msg.format).lower():
            return _decode_compressed_depth(msg)
        img = _imdecode(msg)  # plain 16-bit PNG of millimetres
        if img.ndim != 2 or img.dtype != np.uint16:
            raise MessageDecodeError(f"CompressedImage {msg.format!r} decoded to {img.dtype} {img.shape}: not a 16-bit depth image")
        return _mm_to_m(img)
    arr, encoding = _raw_array(msg, _DEPTH_ENCODINGS)
    if encoding == "32FC1":
        return _clean_metres(arr[:, :, 0])
    return _mm_to_m(arr[:, :, 0])


def _check_image(arr: np.ndarray, name: str, ndim: int, dtype) -> None:
    if not isinstance(arr, np.ndarray) or arr.ndim != ndim or (ndim == 3 and arr.shape[2] != 3) or arr.dtype != dtype:
        shape = "[H, W, 3]" if ndim == 3 else "[H, W]"
        got = f"{arr.dtype} {arr.shape}" if isinstance(arr, np.ndarray) else type(arr).__name__
        raise ValueError(f"{name}: expected a {shape} {np.dtype(dtype)} array, got {got}")


def color_to_image_msg(rgb: np.ndarray, stamp_ns: int, frame_id: str, encoding: str = "rgb8") -> Image:
    """[H, W, 3] uint8 RGB -> raw Image in ``rgb8``, ``bgr8`` or ``mono8`` (no row padding)."""
    _check_image(rgb, "rgb", 3, np.uint8)
    if encoding == "rgb8":
        out = rgb
    elif encoding == "bgr8":
        out = rgb[:, :, ::-1]
    elif encoding == "mono8":
        out = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    else:
        raise ValueError(f"color_to_image_msg: encoding {encoding!r} not supported (rgb8, bgr8, mono8)")
    out = np.ascontiguousarray(out)
    h, w = rgb.shape[:2]
    # the step from the width, not strides[0]: numpy calls a one-row view "contiguous" at any row stride
    return Image(
        header=_header(stamp_ns, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
        step=w * out.itemsize * (out.shape[2] if out.ndim == 3 else 1), data=out.tobytes(),
    )


def color_to_compressed_msg(rgb: np.ndarray, stamp_ns: int, frame_id: str, fmt: str = "jpeg", quality: int = 90) -> CompressedImage:
    """[H, W, 3] uint8 RGB -> CompressedImage; ``format`` follows image_transport ("rgb8; jpeg compressed bgr8")."""
    _check_image(rgb, "rgb", 3, np.uint8)
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    if fmt == "jpeg":
        if not 1 <= int(quality) <= 100:
            raise ValueError(f"color_to_compressed_msg: JPEG quality {quality} outside 1..100")
        ok, enc = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, enc = cv2.imencode(".png", bgr)
    else:
        raise ValueError(f"color_to_compressed_msg: format {fmt!r} not supported (jpeg, png)")
    if not ok:
        raise ValueError(f"color_to_compressed_msg: OpenCV failed to encode {fmt}")
    return CompressedImage(header=_header(stamp_ns, frame_id), format=f"rgb8; {fmt} compressed bgr8", data=enc.tobytes())


def depth_to_image_msg(depth_m: np.ndarray, stamp_ns: int, frame_id: str, encoding: str = "32FC1") -> Image:
    """[H, W] float metres (NaN invalid) -> Image: ``32FC1`` metres, or ``16UC1`` millimetres with 0 invalid.

    For 16UC1, non-finite, non-positive and out-of-range (> 65.535 m) depths become 0 (invalid).
    """
    if not isinstance(depth_m, np.ndarray) or depth_m.ndim != 2 or not np.issubdtype(depth_m.dtype, np.floating):
        got = f"{depth_m.dtype} {depth_m.shape}" if isinstance(depth_m, np.ndarray) else type(depth_m).__name__
        raise ValueError(f"depth_m: expected a [H, W] float array in metres, got {got}")
    if encoding == "32FC1":
        out = np.ascontiguousarray(depth_m, dtype="<f4")
    elif encoding == "16UC1":
        mm = np.round(depth_m.astype(np.float64) / _MM)
        ok = np.isfinite(mm) & (mm > 0) & (mm <= 65535)
        out = np.where(ok, mm, 0).astype("<u2")
    else:
        raise ValueError(f"depth_to_image_msg: encoding {encoding!r} not supported (32FC1, 16UC1)")
    h, w = depth_m.shape
    return Image(
        header=_header(stamp_ns, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
        step=w * out.itemsize, data=out.tobytes(),
    )

"""Surfels <-> sensor_msgs/PointCloud2, and a generic PointCloud2 -> numpy reader.

A splat cloud has one point per surfel with the 3DGS PLY fields (``g2sr_core.ply``: logit opacity,
log scales, SH DC colour, wxyz quaternion) plus ``rgb``: a float32 whose bits are 0x00RRGGBB, the PCL
packing that RViz and Foxglove colour points by.
"""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from g2sr_core.ply import GS_FIELDS, SH_C0, gs_records_to_surfels, surfels_to_gs_records
from g2sr_core.types import Surfels
from msg_adapters._buffer import as_bytes
from msg_adapters.errors import MessageDecodeError
from msg_adapters.time import make_header

SPLAT_FIELDS: list[str] = [*GS_FIELDS, "rgb"]
# row_step is a uint32: a splat cloud holds at most this many 72-byte points
MAX_SPLAT_POINTS = (2**32 - 1) // (4 * len(SPLAT_FIELDS))

_DATATYPES = {  # sensor_msgs/PointField datatype -> numpy kind
    PointField.INT8: "i1", PointField.UINT8: "u1", PointField.INT16: "i2", PointField.UINT16: "u2",
    PointField.INT32: "i4", PointField.UINT32: "u4", PointField.FLOAT32: "f4", PointField.FLOAT64: "f8",
}


def pack_rgb(colors: np.ndarray) -> np.ndarray:
    """[N, 3] rgb in [0, 1] -> [N] float32 carrying 0x00RRGGBB."""
    c = np.clip(np.round(np.asarray(colors, dtype=np.float64) * 255.0), 0, 255).astype(np.uint32)
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4").view("<f4")


def unpack_rgb(rgb: np.ndarray) -> np.ndarray:
    """[N] packed float32 -> [N, 3] uint8."""
    bits = np.ascontiguousarray(rgb, dtype="<f4").view("<u4")
    return np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=-1).astype(np.uint8)


def surfels_to_pointcloud2(surfels: Surfels, stamp_ns: int, frame_id: str) -> PointCloud2:
    """Valid surfels -> unordered (height 1), dense PointCloud2 of float32 SPLAT_FIELDS."""
    gs = surfels_to_gs_records(surfels)  # [N] in PLY field order
    dtype = np.dtype([(name, "<f4") for name in SPLAT_FIELDS])
    points = np.empty(gs.shape[0], dtype=dtype)
    for name in GS_FIELDS:
        points[name] = gs[name]
    dc = np.stack([gs[f"f_dc_{i}"] for i in range(3)], axis=-1).astype(np.float64)  # [N, 3]
    points["rgb"] = pack_rgb(dc * SH_C0 + 0.5)
    fields = [PointField(name=name, offset=dtype.fields[name][1], datatype=PointField.FLOAT32, count=1) for name in SPLAT_FIELDS]
    n = points.shape[0]
    if n > MAX_SPLAT_POINTS:
        raise ValueError(f"{n} splats do not fit one PointCloud2 (row_step is 32-bit: at most {MAX_SPLAT_POINTS})")
    # is_dense promises no invalid (non-finite) point; the rgb field is a bit pattern, not a number
    dense = all(bool(np.isfinite(points[name]).all()) for name in SPLAT_FIELDS if name != "rgb")
    return PointCloud2(
        header=make_header(stamp_ns, frame_id), height=1, width=n, fields=fields, is_bigendian=False,
        point_step=dtype.itemsize, row_step=dtype.itemsize * n, data=points.tobytes(), is_dense=dense,
    )


def pointcloud2_to_array(msg) -> np.ndarray:
    """Any PointCloud2 -> structured array [height * width] by field name (offsets, point_step, row_step, byte order honoured)."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if min(height, width, point_step, row_step) < 0:
        raise MessageDecodeError(f"PointCloud2 with negative sizes: height {height}, width {width}, point_step {point_step}, row_step {row_step}")
    if height * width > 0 and point_step == 0:
        raise MessageDecodeError(f"PointCloud2 of {height}x{width} points has point_step 0")
    order = ">" if bool(msg.is_bigendian) else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        datatype, count, offset = int(f.datatype), int(f.count), int(f.offset)
        if datatype not in _DATATYPES:
            raise MessageDecodeError(f"PointCloud2 field {f.name!r}: unknown datatype {datatype}")
        kind = np.dtype(order + _DATATYPES[datatype])
        fmt = kind if count == 1 else np.dtype((kind, (count,)))
        if offset < 0 or offset + fmt.itemsize > point_step:
            raise MessageDecodeError(f"PointCloud2 field {f.name!r} (offset {offset}, {fmt.itemsize} bytes) overflows point_step {point_step}")
        names.append(str(f.name))
        formats.append(fmt)
        offsets.append(offset)
    if len(set(names)) != len(names):
        raise MessageDecodeError(f"PointCloud2 has duplicate field names {names}")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    if row_step < width * point_step:
        raise MessageDecodeError(f"PointCloud2 row_step {row_step} < width*point_step = {width * point_step}")
    buf = as_bytes(msg.data, "PointCloud2.data")
    if buf.size != row_step * height:
        raise MessageDecodeError(f"PointCloud2.data has {buf.size} bytes, expected row_step*height = {row_step}*{height}")
    rows = buf.reshape(height, row_step)[:, : width * point_step]  # drop row padding
    points = np.ascontiguousarray(rows).view(dtype).reshape(height * width)
    native = np.dtype({"names": names, "formats": [fm.newbyteorder("=") for fm in formats]})
    return points.astype(native)


def pointcloud2_to_surfels(msg) -> Surfels:
    """Splat cloud (surfels_to_pointcloud2) -> Surfels; needs the 3DGS fields, ``rgb`` is ignored (f_dc is exact)."""
    points = pointcloud2_to_array(msg)
    try:
        return gs_records_to_surfels(points)
    except ValueError as err:
        raise MessageDecodeError(f"PointCloud2 is not a splat cloud: {err}") from err

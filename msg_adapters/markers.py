"""TSDF mesh blocks -> visualization_msgs/MarkerArray (one TRIANGLE_LIST per block)."""
from __future__ import annotations

import struct
from typing import Iterable

import numpy as np
from visualization_msgs.msg import Marker, MarkerArray

# Marker ids pack the block key (x: 11 bits, y: 11 bits, z: 10 bits, two's complement) into int32,
# so an id is stable across updates and unique within this range; beyond it the namespace names the
# tile of that size the block lies in (RViz keys markers by namespace and id), so a map of any extent
# keeps stable, unique markers.
_ID_BITS = (11, 11, 10)


def block_marker_id(key: tuple[int, int, int]) -> int:
    """Block key -> int32 marker id; keys outside x,y in [-1024, 1023], z in [-512, 511] -> ValueError."""
    packed = 0
    for value, bits in zip(key, _ID_BITS):
        value = int(value)
        lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        if not lo <= value <= hi:
            raise ValueError(f"mesh block key {tuple(key)} outside the marker-id range (x, y in [-1024, 1023], z in [-512, 511])")
        packed = (packed << bits) | (value & ((1 << bits) - 1))
    return packed - (1 << 32) if packed >= (1 << 31) else packed


def block_marker_key(key: tuple[int, int, int], ns: str) -> tuple[str, int]:
    """Block key -> (namespace, int32 id): ``block_marker_id`` inside its range (namespace ``ns``), else the
    key within its tile and ``ns`` suffixed with the tile, e.g. ``g2sr_mesh/1_0_0``."""
    tile, local = [], []
    for value, bits in zip(key, _ID_BITS):
        span, half = 1 << bits, 1 << (bits - 1)
        t = (int(value) + half) // span  # floor: tile 0 is the id range itself
        tile.append(t)
        local.append(int(value) - t * span)
    if tile == [0, 0, 0]:
        return ns, block_marker_id(key)
    return f"{ns}/{tile[0]}_{tile[1]}_{tile[2]}", block_marker_id(tuple(local))


class _CdrWriter:
    """Little-endian CDR (XCDR1, what rmw serializes) of a message, built field by field: alignment is
    relative to the payload start, so the writer tracks the absolute offset."""

    def __init__(self) -> None:
        self.parts: list[bytes] = [b"\x00\x01\x00\x00"]  # encapsulation: CDR_LE
        self.pos = 0

    def _put(self, data: bytes, align: int) -> None:
        pad = -self.pos % align
        if pad:
            self.parts.append(bytes(pad))
        self.parts.append(data)
        self.pos += pad + len(data)

    def pack(self, fmt: str, *values, align: int) -> None:
        self._put(struct.pack("<" + fmt, *values), align)

    def string(self, text: str) -> None:
        data = text.encode() + b"\x00"
        self.pack("I", len(data), align=4)
        self._put(data, 1)

    def array_seq(self, values: np.ndarray, align: int) -> None:
        """A sequence of fixed-size structs given as a C-contiguous array of their fields: [n, fields]."""
        self.pack("I", len(values), align=4)
        if len(values):
            self._put(np.ascontiguousarray(values).tobytes(), align)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        self.pack("iI", stamp_ns // 10**9, stamp_ns % 10**9, align=4)
        self.string(frame_id)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _check_block(key, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray) -> tuple[np.ndarray, ...]:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
    if colors.shape[0] != vertices.shape[0]:
        raise ValueError(f"mesh block {key}: {colors.shape[0]} colours for {vertices.shape[0]} vertices")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= vertices.shape[0]):
        raise ValueError(f"mesh block {key}: triangle index outside 0..{vertices.shape[0] - 1}")
    return vertices, triangles, colors


def _write_marker(w: _CdrWriter, stamp_ns: int, frame_id: str, ns: str, marker_id: int, action: int,
                  points: np.ndarray, colors: np.ndarray) -> None:
    """One Marker (Jazzy field order); points [P, 3] float64, colors [P, 4] float32, TRIANGLE_LIST."""
    w.header(stamp_ns, frame_id)
    w.string(ns)
    w.pack("iii", marker_id, Marker.TRIANGLE_LIST, action, align=4)
    w.pack("7d", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, align=8)  # pose: identity
    w.pack("3d", 1.0, 1.0, 1.0, align=8)  # scale
    w.pack("4f", 1.0, 1.0, 1.0, 1.0, align=4)  # color
    w.pack("iI", 0, 0, align=4)  # lifetime: forever
    w.pack("?", False, align=1)  # frame_locked
    w.array_seq(points, 8)
    w.array_seq(colors, 4)
    w.string("")  # texture_resource
    w.header(0, "")  # texture: an empty CompressedImage
    w.string("")
    w.array_seq(np.zeros((0,), np.uint8), 1)
    w.array_seq(np.zeros((0, 2), np.float32), 4)  # uv_coordinates
    w.string("")  # text
    w.string("")  # mesh_resource
    w.string("")  # mesh_file.filename
    w.array_seq(np.zeros((0,), np.uint8), 1)
    w.pack("?", False, align=1)  # mesh_use_embedded_materials


def serialize_mesh_blocks(
    blocks: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]],
    removed: Iterable[tuple[int, int, int]],
    stamp_ns: int,
    frame_id: str,
    ns: str = "g2sr_mesh",
) -> bytes:
    """Changed blocks (key -> (vertices [V, 3], triangles [F, 3], vertex colours [V, 3] in 0..1)) -> ADD
    TRIANGLE_LIST markers, removed keys -> DELETE, as a serialized MarkerArray (``Publisher.publish``
    takes it as is). Written from numpy arrays: building one Point / ColorRGBA object per triangle
    corner is what made a 100k-triangle mesh cost ~1.3 s per publish."""
    removed = list(removed)
    checked = [(key, *_check_block(key, *mesh)) for key, mesh in blocks.items()]
    w = _CdrWriter()
    w.pack("I", len(checked) + len(removed), align=4)
    for key, vertices, triangles, colors in checked:
        corners = triangles.reshape(-1)  # TRIANGLE_LIST wants the corners unrolled
        rgba = np.concatenate([np.clip(colors, 0.0, 1.0), np.ones((len(colors), 1))], 1).astype(np.float32)
        _write_marker(w, stamp_ns, frame_id, *block_marker_key(key, ns), Marker.ADD, vertices[corners], rgba[corners])
    for key in removed:
        _write_marker(w, stamp_ns, frame_id, *block_marker_key(key, ns), Marker.DELETE,
                      np.zeros((0, 3)), np.zeros((0, 4), np.float32))
    return w.bytes()


def mesh_blocks_to_marker_array(
    blocks: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]],
    removed: Iterable[tuple[int, int, int]],
    stamp_ns: int,
    frame_id: str,
    ns: str = "g2sr_mesh",
) -> MarkerArray:
    """``serialize_mesh_blocks`` as a MarkerArray object (slow for big meshes: publish the bytes instead)."""
    from rclpy.serialization import deserialize_message

    return deserialize_message(serialize_mesh_blocks(blocks, removed, stamp_ns, frame_id, ns), MarkerArray)


def block_digest(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray) -> tuple[int, ...]:
    """Order-invariant fingerprint of a mesh block (counts and 0.1-mm / 1e-3 quantised sums):
    marching cubes re-emits unchanged blocks with their vertices in another order."""
    q = np.round(np.asarray(vertices, dtype=np.float64) * 1e4).astype(np.int64)
    c = np.round(np.asarray(colors, dtype=np.float64) * 1e3).astype(np.int64)
    return (len(triangles), len(q), *q.sum(0).tolist(), *(q * q).sum(0).tolist(), *c.sum(0).tolist())


class MeshBlockDiff:
    """Which mesh blocks to send: the ones whose content changed since the last send, DELETEs for the
    ones that vanished, or everything when ``full`` (a new subscriber: a latched topic keeps only the
    last message, which after the first update holds only a few blocks)."""

    def __init__(self) -> None:
        self.sent: dict[tuple[int, int, int], tuple[int, ...]] = {}

    def changes(self, blocks: dict, full: bool = False) -> tuple[dict, list[tuple[int, int, int]], dict]:
        """(changed blocks, removed keys, digests to ``commit`` once they were sent); ``sent`` unchanged."""
        digests = {key: block_digest(*mesh) for key, mesh in blocks.items()}
        changed = {key: mesh for key, mesh in blocks.items() if full or self.sent.get(key) != digests[key]}
        removed = [key for key in self.sent if key not in blocks]
        return changed, removed, digests

    def commit(self, digests: dict) -> None:
        self.sent = digests


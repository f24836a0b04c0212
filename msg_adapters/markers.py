"""TSDF mesh blocks -> visualization_msgs/MarkerArray (one TRIANGLE_LIST per block)."""
from __future__ import annotations

from typing import Iterable

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.time import make_header

# Marker ids pack the block key (x: 11 bits, y: 11 bits, z: 10 bits, two's complement) into int32,
# so an id is stable across updates and unique within this range.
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


def _block_marker(key, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, header, ns: str) -> Marker:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
    if colors.shape[0] != vertices.shape[0]:
        raise ValueError(f"mesh block {key}: {colors.shape[0]} colours for {vertices.shape[0]} vertices")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= vertices.shape[0]):
        raise ValueError(f"mesh block {key}: triangle index outside 0..{vertices.shape[0] - 1}")
    # One message object per vertex, shared by every triangle corner that uses it: TRIANGLE_LIST wants
    # the corners unrolled, but building 3F Python objects instead of V is the slow part.
    pts = [Point(x=x, y=y, z=z) for x, y, z in vertices.tolist()]
    cols = [ColorRGBA(r=r, g=g, b=b, a=1.0) for r, g, b in np.clip(colors, 0.0, 1.0).tolist()]
    corners = triangles.reshape(-1).tolist()  # [3F]
    m = Marker(header=header, ns=ns, id=block_marker_id(key), type=Marker.TRIANGLE_LIST, action=Marker.ADD,
               lifetime=Duration(sec=0, nanosec=0), frame_locked=False)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 1.0
    m.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    m.points = [pts[i] for i in corners]
    m.colors = [cols[i] for i in corners]
    return m


def mesh_blocks_to_marker_array(
    blocks: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]],
    removed: Iterable[tuple[int, int, int]],
    stamp_ns: int,
    frame_id: str,
    ns: str = "g2sr_mesh",
) -> MarkerArray:
    """Changed blocks (key -> (vertices [V, 3], triangles [F, 3], vertex colours [V, 3] in 0..1)) -> ADD markers; removed keys -> DELETE."""
    header = make_header(stamp_ns, frame_id)
    markers = [_block_marker(key, *mesh, header, ns) for key, mesh in blocks.items()]
    for key in removed:
        markers.append(Marker(header=header, ns=ns, id=block_marker_id(key), action=Marker.DELETE))
    return MarkerArray(markers=markers)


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

    def update(self, blocks: dict, full: bool = False) -> tuple[dict, list[tuple[int, int, int]]]:
        digests = {key: block_digest(*mesh) for key, mesh in blocks.items()}
        changed = {key: mesh for key, mesh in blocks.items() if full or self.sent.get(key) != digests[key]}
        removed = [key for key in self.sent if key not in blocks]
        self.sent = digests
        return changed, removed


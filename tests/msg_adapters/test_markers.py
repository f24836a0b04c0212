import numpy as np
import pytest
from visualization_msgs.msg import Marker

from msg_adapters.markers import MeshBlockDiff, block_marker_id, block_marker_key, mesh_blocks_to_marker_array, serialize_mesh_blocks


def test_ids_are_unique_and_stable():
    keys = [(x, y, z) for x in (-1024, -3, 0, 5, 1023) for y in (-1024, -1, 0, 7, 1023) for z in (-512, -1, 0, 2, 511)]
    ids = [block_marker_id(k) for k in keys]
    assert len(set(ids)) == len(keys)
    assert all(-(2**31) <= i < 2**31 for i in ids)
    assert block_marker_id((1, 2, 3)) == block_marker_id((1, 2, 3))
    with pytest.raises(ValueError, match="marker-id range"):
        block_marker_id((0, 0, 512))


def test_blocks_beyond_the_id_range_get_a_tile_namespace_and_stay_unique():
    keys = [(x, y, z) for x in (-3000, -1025, -1024, 0, 1023, 1024, 5000) for y in (-1024, 2047, 2048) for z in (-513, 0, 511, 512)]
    markers = [block_marker_key(k, "g2sr_mesh") for k in keys]
    assert len(set(markers)) == len(keys)
    assert block_marker_key((5, -7, 3), "g2sr_mesh") == ("g2sr_mesh", block_marker_id((5, -7, 3)))  # the old ids inside the range
    assert block_marker_key((1100, 0, 0), "g2sr_mesh") == ("g2sr_mesh/1_0_0", block_marker_id((1100 - 2048, 0, 0)))
    assert block_marker_key((-1025, 0, -513), "m") == ("m/-1_0_-1", block_marker_id((1023, 0, 511)))
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    arr = mesh_blocks_to_marker_array({(1100, 0, 0): (V, np.array([[0, 1, 2]]), np.zeros((3, 3)))}, [(1100, 0, 1)], 0, "map")
    assert [(m.ns, m.id, m.action) for m in arr.markers] == [
        ("g2sr_mesh/1_0_0", block_marker_id((-948, 0, 0)), Marker.ADD), ("g2sr_mesh/1_0_0", block_marker_id((-948, 0, 1)), Marker.DELETE)]


def test_marker_array_add_and_delete():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    F = np.array([[0, 1, 2], [1, 3, 2]])
    C = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1.5]])
    arr = mesh_blocks_to_marker_array({(1, -2, 0): (V, F, C)}, [(4, 4, 4)], 9, "map")
    add, delete = arr.markers
    assert add.type == Marker.TRIANGLE_LIST and add.action == Marker.ADD and add.ns == "g2sr_mesh"
    assert add.id == block_marker_id((1, -2, 0)) and add.header.frame_id == "map"
    assert len(add.points) == 6 and len(add.colors) == 6 and add.pose.orientation.w == 1.0
    corners = np.array([[p.x, p.y, p.z] for p in add.points])
    np.testing.assert_array_equal(corners, V[F.reshape(-1)])
    assert add.colors[4].r == 1.0 and add.colors[4].b == 1.0  # clipped to 1
    assert delete.action == Marker.DELETE and delete.id == block_marker_id((4, 4, 4))


def test_serialized_bytes_are_what_rclpy_writes_for_the_same_markers():
    """The numpy CDR writer against rclpy's own serializer (odd string lengths, several blocks and
    deletes exercise the alignment): same size, and it decodes to the same markers. Not byte for byte:
    rmw leaves its padding bytes uninitialised."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import ColorRGBA, Header
    from visualization_msgs.msg import MarkerArray

    blocks = {(0, 0, 0): _block(0, 7), (-3, 2, 1): _block(1, 40), (5, 5, 5): (np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 3)))}
    removed = [(9, 9, 9), (-1, 0, 0)]
    stamp, frame, ns = 1_700_000_123_456_789_012, "odd_frame", "mesh_ns_x"
    header = Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame)
    expected = []
    def marker(key, action):
        m = Marker(header=header, ns=ns, id=block_marker_id(key), type=Marker.TRIANGLE_LIST, action=action)
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = 1.0
        m.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
        return m

    for key, (V, F, C) in blocks.items():
        m = marker(key, Marker.ADD)
        corners = F.reshape(-1)
        m.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in V[corners].tolist()]
        m.colors = [ColorRGBA(r=float(r), g=float(g), b=float(b), a=1.0) for r, g, b in np.clip(C[corners], 0, 1).tolist()]
        expected.append(m)
    expected += [marker(key, Marker.DELETE) for key in removed]
    ours = serialize_mesh_blocks(blocks, removed, stamp, frame, ns)
    assert len(ours) == len(serialize_message(MarkerArray(markers=expected)))
    assert deserialize_message(ours, MarkerArray) == MarkerArray(markers=expected)


def test_bad_block_meshes():
    V = np.zeros((3, 3))
    with pytest.raises(ValueError, match="triangle index"):
        mesh_blocks_to_marker_array({(0, 0, 0): (V, np.array([[0, 1, 3]]), np.zeros((3, 3)))}, [], 0, "map")
    with pytest.raises(ValueError, match="colours"):
        mesh_blocks_to_marker_array({(0, 0, 0): (V, np.array([[0, 1, 2]]), np.zeros((2, 3)))}, [], 0, "map")


def _block(seed: int, n: int = 30):
    g = np.random.default_rng(seed)
    verts = g.uniform(0, 1, (n, 3)).astype(np.float32)
    tris = g.integers(0, n, (n, 3)).astype(np.int32)
    return verts, tris, g.uniform(0, 1, (n, 3)).astype(np.float32)


def _publish(diff, blocks, full=False):
    """What the node does per publish: the changes, then commit once they went out."""
    changed, removed, digests = diff.changes(blocks, full)
    diff.commit(digests)
    return changed, removed


def test_mesh_diff_sends_only_changed_blocks_and_deletes_vanished_ones():
    diff = MeshBlockDiff()
    a, b, c = _block(0), _block(1), _block(2)
    changed, removed = _publish(diff, {(0, 0, 0): a, (1, 0, 0): b})
    assert set(changed) == {(0, 0, 0), (1, 0, 0)} and removed == []
    # marching cubes re-emits an unchanged block with its vertices in another order: not a change
    perm = np.random.default_rng(3).permutation(len(a[0]))
    inv = np.argsort(perm)
    a_shuffled = (a[0][perm], inv[a[1]].astype(np.int32), a[2][perm])
    moved = (b[0] + np.float32(0.01), b[1], b[2])
    changed, removed = _publish(diff, {(0, 0, 0): a_shuffled, (1, 0, 0): moved, (2, 0, 0): c})
    assert set(changed) == {(1, 0, 0), (2, 0, 0)} and removed == []
    changed, removed = _publish(diff, {(2, 0, 0): c})
    assert changed == {} and sorted(removed) == [(0, 0, 0), (1, 0, 0)]
    changed, removed = _publish(diff, {(2, 0, 0): c}, full=True)  # a subscriber joined: everything again
    assert set(changed) == {(2, 0, 0)} and removed == []

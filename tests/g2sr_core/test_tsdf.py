import math

import numpy as np
import pytest

from g2sr_core.tsdf import TsdfConfig, TsdfMap

H, W = 96, 128
K = np.array([[110.0, 0, 63.5], [0, 110.0, 47.5], [0, 0, 1]])
N = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])  # slanted plane n·X = d0


def cam_at(x, y=0.0, z=0.0):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def plane_depth(T, d0):
    """Exact depth [H, W] of the plane n·X = d0 seen from camera T (optical frame, no rotation)."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)  # z = 1
    world = rays @ T[:3, :3].T
    t = (d0 - N @ T[:3, 3]) / (world @ N)
    return np.where(t > 0, t, np.nan).astype(np.float32)


def plane_distance(pts, d0):
    return np.abs(pts @ N - d0)


def test_mesh_lies_on_the_fused_surface():
    d0 = -2.0  # plane about 2 m ahead
    m = TsdfMap(TsdfConfig(voxel_size=0.02, sdf_trunc=0.08))
    rgb = np.full((H, W, 3), 200, np.uint8)
    for x in (-0.1, 0.0, 0.1):
        T = cam_at(x)
        depth = plane_depth(T, d0)
        depth[:10] = np.nan  # holes are simply not integrated
        m.integrate(depth, rgb, K, T)
    mesh = m.extract_mesh()
    v = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 1000
    assert plane_distance(v, d0).max() < 0.02  # within one voxel
    np.testing.assert_allclose(np.asarray(mesh.vertex_colors), 200 / 255, atol=1e-3)


def test_mesh_blocks_partition_the_mesh_and_respect_the_cap():
    m = TsdfMap(TsdfConfig())
    T = cam_at(0.0)
    m.integrate(plane_depth(T, -2.0), np.full((H, W, 3), 50, np.uint8), K, T)
    full = len(m.extract_mesh().triangles)
    blocks = m.mesh_blocks(block_size_m=0.5)
    assert len(blocks) > 4
    assert sum(len(t) for _, t, _ in blocks.values()) == full
    for key, (verts, tris, cols) in blocks.items():
        assert verts.shape == cols.shape and tris.dtype == np.int32 and tris.max() < len(verts)
        centroids = verts[tris].mean(axis=1)
        assert (np.floor(centroids / 0.5).astype(int) == np.array(key)).all()
    capped = m.mesh_blocks(block_size_m=0.5, max_triangles=full // 5)
    n_capped = sum(len(t) for _, t, _ in capped.values())
    assert 0 < n_capped <= full // 5
    v = np.concatenate([b[0] for b in capped.values()])
    assert plane_distance(v, -2.0).max() < 0.1  # coarser, still the same surface


def test_clearing_drops_geometry_far_from_the_camera():
    m = TsdfMap(TsdfConfig(clear_radius_m=3.0))
    rgb = np.full((H, W, 3), 128, np.uint8)
    T0 = cam_at(0.0)
    m.integrate(plane_depth(T0, -2.0), rgb, K, T0)
    near0 = np.asarray(m.extract_mesh().vertices)
    assert len(near0) > 0
    T1 = cam_at(0.0, y=10.0)  # 10 m away: the first patch is outside the radius
    m.integrate(plane_depth(T1, -2.0), rgb, K, T1)
    v = np.asarray(m.extract_mesh().vertices)
    assert len(v) > 0
    assert np.linalg.norm(v - T1[:3, 3], axis=1).max() < 3.0 + 0.16 * np.sqrt(3)  # radius + one block diagonal
    # freed blocks are re-used clean: integrating the first view again reproduces its surface only
    m.integrate(plane_depth(T0, -2.0), rgb, K, T0)
    v = np.asarray(m.extract_mesh().vertices)
    assert plane_distance(v, -2.0).max() < 0.02 and np.linalg.norm(v - T0[:3, 3], axis=1).max() < 3.3


def test_reset_and_bad_input():
    m = TsdfMap(TsdfConfig())
    T = cam_at(0.0)
    m.integrate(plane_depth(T, -2.0), np.zeros((H, W, 3), np.uint8), K, T)
    assert m.num_blocks > 0
    m.reset()
    assert m.num_blocks == 0 and len(m.extract_mesh().triangles) == 0 and m.mesh_blocks() == {}
    with pytest.raises(ValueError, match="rgb must be"):
        m.integrate(np.ones((H, W), np.float32), np.zeros((H, W + 1, 3), np.uint8), K, T)
    with pytest.raises(ValueError, match="finite"):
        m.integrate(np.ones((H, W), np.float32), np.zeros((H, W, 3), np.uint8), K, np.full((4, 4), np.nan))
    m.integrate(np.full((H, W), np.nan, np.float32), np.zeros((H, W, 3), np.uint8), K, T)  # all holes: nothing fused
    assert m.num_blocks == 0
    # a render's float colour in [0, 1] made a black mesh; 16UC1 millimetres fused nothing (all "beyond" max depth)
    with pytest.raises(ValueError, match="rgb must be uint8, got float32"):
        m.integrate(plane_depth(T, -2.0), np.full((H, W, 3), 0.5, np.float32), K, T)
    with pytest.raises(ValueError, match="depth must be float metres, got uint16 .*millimetres"):
        m.integrate(np.full((H, W), 2000, np.uint16), np.zeros((H, W, 3), np.uint8), K, T)
    with pytest.raises(ValueError, match="sdf_trunc"):
        TsdfMap(TsdfConfig(voxel_size=0.05, sdf_trunc=0.01))
    for bad in (dict(voxel_size=math.inf, sdf_trunc=math.inf), dict(max_depth_m=math.nan), dict(max_depth_m=math.inf)):
        with pytest.raises(ValueError, match="TsdfConfig needs finite"):
            TsdfMap(TsdfConfig(**bad))
    for radius in (math.inf, math.nan, 0.0):
        with pytest.raises(ValueError, match="clear_radius_m must be finite and > 0"):
            TsdfMap(TsdfConfig(clear_radius_m=radius))


def _fused_mesh():
    m = TsdfMap(TsdfConfig(voxel_size=0.04, sdf_trunc=0.16))
    for x in (-0.1, 0.1):
        m.integrate(plane_depth(cam_at(x), -2.0), np.full((H, W, 3), 200, np.uint8), K, cam_at(x))
    return m.extract_mesh()


def test_a_mesh_cut_short_never_replaces_the_saved_one(tmp_path, monkeypatch):
    import open3d as o3d

    from g2sr_core.tsdf import write_mesh_ply

    mesh, path = _fused_mesh(), tmp_path / "mesh.ply"
    assert write_mesh_ply(path, mesh) == path and len(o3d.io.read_triangle_mesh(str(path)).triangles) == len(mesh.triangles)
    good = path.read_bytes()
    real_read = o3d.io.read_triangle_mesh

    def cut_short(name):  # what a full disk leaves: Open3D's write says True, the file holds a fraction
        back = real_read(name)
        back.triangles = o3d.utility.Vector3iVector(np.asarray(back.triangles)[:10])
        return back

    monkeypatch.setattr(o3d.io, "read_triangle_mesh", cut_short)
    with pytest.raises(OSError, match="reads back with 10 of"):
        write_mesh_ply(path, mesh)
    assert path.read_bytes() == good and [p.name for p in tmp_path.iterdir()] == ["mesh.ply"]  # no temp file left
    assert write_mesh_ply(tmp_path / "empty.ply", o3d.geometry.TriangleMesh()) is None and not (tmp_path / "empty.ply").exists()


def test_depth_all_beyond_the_range_integrates_nothing_and_raises_nothing():
    m = TsdfMap(TsdfConfig(voxel_size=0.04, sdf_trunc=0.16, max_depth_m=5.0))
    far = np.full((H, W), 6.0, np.float32)  # all beyond max_depth_m: Open3D raised "No block is touched"
    m.integrate(far, np.full((H, W, 3), 200, np.uint8), K, cam_at(0.0))
    assert m.num_blocks == 0 and len(m.extract_mesh().triangles) == 0
    radius = TsdfMap(TsdfConfig(voxel_size=0.04, sdf_trunc=0.16, clear_radius_m=1.0))
    radius.integrate(np.full((H, W), 3.0, np.float32), np.full((H, W, 3), 200, np.uint8), K, cam_at(0.0))
    assert radius.num_blocks == 0


def test_mesh_blocks_beyond_the_key_range_are_refused():
    """Keys pack 21 bits per axis: 2,000 km out in 1-m blocks they carried into each other's bits."""
    m = TsdfMap(TsdfConfig(voxel_size=0.05, sdf_trunc=0.2))
    T = cam_at(2.0e6)
    m.integrate(plane_depth(T, -2.0 + N @ T[:3, 3]), np.full((H, W, 3), 200, np.uint8), K, T)
    assert len(m.extract_mesh().triangles) > 0
    with pytest.raises(ValueError, match="blocks of 1.0 m from the origin"):
        m.mesh_blocks(1.0)
    assert len(m.mesh_blocks(10.0)) > 0  # larger blocks fit


def test_sparse_depth_is_fused_where_open3d_samples_no_pixel_of_it():
    """Open3D finds the blocks to touch from a subsample of the pixels and raised "No block is touched"
    for depth whose valid pixels it skips (a render of a few surfels, every other row): a lost window."""
    T = cam_at(0.0)
    dense = plane_depth(T, -2.0)
    one = np.full((H, W), np.nan, np.float32)
    one[11, 13] = dense[11, 13]
    rows = dense.copy()
    rows[::2] = np.nan
    for depth in (one, rows):
        m = TsdfMap(TsdfConfig(voxel_size=0.04, sdf_trunc=0.16))
        m.integrate(depth, np.full((H, W, 3), 200, np.uint8), K, T)
        assert m.num_blocks > 0
    pts = np.asarray(m.extract_mesh().vertices)
    assert len(pts) > 0 and np.median(plane_distance(pts, -2.0)) < 0.02  # the odd rows still give the plane
    at_max = TsdfMap(TsdfConfig(voxel_size=0.04, sdf_trunc=0.16, max_depth_m=5.0))
    at_max.integrate(np.full((H, W), 5.0, np.float32), np.full((H, W, 3), 200, np.uint8), K, T)  # Open3D keeps < max
    assert at_max.num_blocks == 0


def test_a_camera_that_is_not_rigid_or_a_nan_block_size_is_refused():
    m = TsdfMap(TsdfConfig())
    depth, rgb = plane_depth(cam_at(0.0), -2.0), np.zeros((H, W, 3), np.uint8)
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])
    singular = np.diag([1.0, 1.0, 0.0, 1.0])
    sheared = np.diag([2.0, 0.5, 1.0, 1.0])  # det 1, no rotation
    for T in (scaled, singular, sheared):
        with pytest.raises(ValueError, match="rigid transform"):
            m.integrate(depth, rgb, K, T)
    with pytest.raises(ValueError, match="fx, fy > 0"):
        m.integrate(depth, rgb, np.diag([0.0, 110.0, 1.0]), cam_at(0.0))
    assert m.num_blocks == 0
    m.integrate(depth, rgb, K, cam_at(0.0))
    for size in (math.nan, math.inf, 0.0):
        with pytest.raises(ValueError, match="block_size_m must be finite and > 0"):
            m.mesh_blocks(size)  # NaN gave the key (-2097152, 0, 0)
    for count in (0, -5, 2.5):
        with pytest.raises(ValueError, match="initial_block_count must be an integer >= 1"):
            TsdfMap(TsdfConfig(initial_block_count=count))
    assert TsdfMap(TsdfConfig(initial_block_count=np.int64(100))).num_blocks == 0  # numpy integers are integers
    float32_pose = cam_at(0.3).astype(np.float32).astype(np.float64)
    float32_pose[:3, :3] = np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]], np.float32)
    m.integrate(depth, rgb, K, float32_pose)  # a rotation rounded to float32 is rigid

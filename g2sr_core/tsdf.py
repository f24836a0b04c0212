"""TSDF fusion of rendered depth into a mesh (Open3D tensor ``VoxelBlockGrid``).

Memory is bounded by clearing: with ``clear_radius_m`` set, only depth within that radius of the
camera is integrated and, after each frame, voxel blocks whose centres lie farther than the radius
from the latest camera are erased from the grid's hash map (their voxels are zeroed first, because
Open3D re-uses freed block buffers without clearing them).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c

from g2sr_core.files import replace_atomically
from g2sr_core.types import rigid_pose_problem

BLOCK_RESOLUTION = 8  # voxels per block edge (Open3D's default)
MESH_BLOCK_KEY_LIMIT = 1 << 20  # mesh_blocks packs keys in 21 bits per axis: |key| < 2^20 blocks
_KEY_OFFSET, _KEY_MASK = MESH_BLOCK_KEY_LIMIT, (1 << 21) - 1


@dataclass
class TsdfConfig:
    voxel_size: float = 0.02  # m
    sdf_trunc: float = 0.08  # m
    max_depth_m: float = 5.0
    clear_radius_m: float | None = None  # integrate only / keep only blocks within this radius of the latest camera
    initial_block_count: int = 2_000  # hash map capacity to start with (~20 MB; it grows on demand)

    def validate(self) -> None:
        # finite too: an infinite voxel integrated nothing and the mesh was silently left out
        finite = all(math.isfinite(v) for v in (self.voxel_size, self.sdf_trunc, self.max_depth_m))
        if not (finite and self.voxel_size > 0 and self.sdf_trunc >= self.voxel_size and self.max_depth_m > 0):
            raise ValueError(
                f"TsdfConfig needs finite voxel_size > 0, sdf_trunc >= voxel_size, max_depth_m > 0; "
                f"got {self.voxel_size}, {self.sdf_trunc}, {self.max_depth_m}"
            )
        if self.clear_radius_m is not None and not (math.isfinite(self.clear_radius_m) and self.clear_radius_m > 0):
            raise ValueError(f"clear_radius_m must be finite and > 0, or None; got {self.clear_radius_m}")
        count = self.initial_block_count
        if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count < 1:
            raise ValueError(f"initial_block_count must be an integer >= 1, got {self.initial_block_count!r}")


class TsdfMap:
    def __init__(self, config: TsdfConfig | None = None) -> None:
        self.config = config or TsdfConfig()
        self.config.validate()
        self._device = o3c.Device("CPU:0")
        self.frames_integrated = 0
        self.reset()

    def reset(self) -> None:
        self._vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=self.config.voxel_size,
            block_resolution=BLOCK_RESOLUTION,
            block_count=self.config.initial_block_count,
            device=self._device,
        )
        self.frames_integrated = 0

    @property
    def num_blocks(self) -> int:
        return int(self._vbg.hashmap().size())

    def integrate(self, depth_m: np.ndarray, rgb: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> None:
        """depth_m [H, W] float metres (NaN/<=0 = none), rgb [H, W, 3] uint8, K [3, 3], T_world_cam [4, 4]."""
        if not np.issubdtype(np.asarray(depth_m).dtype, np.floating):  # 16UC1 millimetres read as metres fused nothing
            raise ValueError(f"depth must be float metres, got {np.asarray(depth_m).dtype} (16UC1 millimetres? divide by 1000)")
        depth = np.asarray(depth_m, dtype=np.float32)
        rgb = np.asarray(rgb)
        if depth.ndim != 2:
            raise ValueError(f"depth must be [H, W], got shape {depth.shape}")
        if rgb.shape != depth.shape + (3,):
            raise ValueError(f"rgb must be {depth.shape + (3,)} to match the depth, got {rgb.shape}")
        if rgb.dtype != np.uint8:  # a float [0, 1] image (a render's colour) made a black mesh
            raise ValueError(f"rgb must be uint8, got {rgb.dtype} (a float image in [0, 1]: (rgb * 255).round().astype(np.uint8))")
        K = np.asarray(K, dtype=np.float64)
        T = np.asarray(T_world_cam, dtype=np.float64)
        if K.shape != (3, 3) or T.shape != (4, 4) or not (np.isfinite(K).all() and np.isfinite(T).all()):
            raise ValueError(f"K must be finite [3, 3] and T_world_cam finite [4, 4], got {K.shape}, {T.shape}")
        depth_max = self.config.max_depth_m
        if self.config.clear_radius_m is not None:
            depth_max = min(depth_max, self.config.clear_radius_m)
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"K needs fx, fy > 0, got fx {K[0, 0]:g}, fy {K[1, 1]:g}")
        problem = rigid_pose_problem(T)
        if problem is not None:
            raise ValueError(problem)
        # what Open3D would integrate (it keeps depth < depth_max); with none of it it raises "No block is touched"
        depth = np.where(np.isfinite(depth) & (depth > 0) & (depth < depth_max), depth, 0.0).astype(np.float32)
        if (depth > 0).any():
            d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth)))
            c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0))
            intr = o3c.Tensor(K)
            extr = o3c.Tensor(np.linalg.inv(T))  # Open3D's extrinsic is world -> camera
            trunc_voxels = self.config.sdf_trunc / self.config.voxel_size  # Open3D takes the truncation in voxels
            try:
                blocks = self._vbg.compute_unique_block_coordinates(d, intr, extr, 1.0, depth_max, trunc_voxels)
            except RuntimeError as err:
                # Open3D finds the blocks from a subsample of the pixels: sparse depth (a render of a few
                # surfels, every other row) can miss them all. Then the blocks of every valid pixel's point.
                if "No block is touched" not in str(err):
                    raise
                points = o3d.t.geometry.PointCloud.create_from_depth_image(d, intr, extr, 1.0, depth_max, stride=1)
                blocks = self._vbg.compute_unique_block_coordinates(points, trunc_voxels)
            self._vbg.integrate(blocks, d, c, intr, intr, extr, 1.0, depth_max, trunc_voxels)
        self.frames_integrated += 1
        if self.config.clear_radius_m is not None:
            self._clear_far(T[:3, 3], self.config.clear_radius_m)

    def _clear_far(self, center: np.ndarray, radius: float) -> None:
        hm = self._vbg.hashmap()
        if hm.size() == 0:
            return
        keys = hm.key_tensor()[hm.active_buf_indices().to(o3c.int64)].numpy()  # [B, 3] block coordinates
        block_m = self.config.voxel_size * BLOCK_RESOLUTION
        centres = (keys.astype(np.float64) + 0.5) * block_m  # [B, 3]
        far = np.linalg.norm(centres - center, axis=1) > radius
        if not far.any():
            return
        far_keys = o3c.Tensor(np.ascontiguousarray(keys[far]))
        buf, _ = hm.find(far_keys)
        buf = buf.to(o3c.int64)
        for name in ("tsdf", "weight", "color"):
            self._vbg.attribute(name)[buf] = 0.0
        hm.erase(far_keys)

    def extract_mesh(self) -> o3d.geometry.TriangleMesh:
        """Legacy triangle mesh (world frame, vertex colours in [0, 1]); empty when nothing was fused."""
        if self.num_blocks == 0:
            return o3d.geometry.TriangleMesh()
        mesh = self._vbg.extract_triangle_mesh(weight_threshold=0.5)
        return mesh.to_legacy()

    def _cap_triangles(self, mesh: o3d.geometry.TriangleMesh, max_triangles: int) -> o3d.geometry.TriangleMesh:
        if max_triangles < 1:
            raise ValueError(f"max_triangles must be >= 1, got {max_triangles}")
        cell = self.config.voxel_size
        while len(mesh.triangles) > max_triangles:
            # a surface mesh's triangle count falls with the square of the cell size
            cell *= max(1.2, 1.05 * np.sqrt(len(mesh.triangles) / max_triangles))
            mesh = mesh.simplify_vertex_clustering(voxel_size=cell, contraction=o3d.geometry.SimplificationContraction.Average)
        return mesh

    def mesh_blocks(
        self, block_size_m: float = 1.0, max_triangles: int | None = None
    ) -> dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Mesh split by triangle centroid into cubes of ``block_size_m``:
        key (i, j, k) -> (vertices [V, 3] float32, triangles [F, 3] int32 into those vertices, colours [V, 3] float32).
        ``max_triangles`` caps the total: the mesh is re-sampled by vertex clustering on a coarser grid
        (fast, unlike quadric decimation) until it fits."""
        if not (math.isfinite(block_size_m) and block_size_m > 0):  # NaN keys came out as INT64_MIN
            raise ValueError(f"block_size_m must be finite and > 0, got {block_size_m}")
        mesh = self.extract_mesh()
        if max_triangles is not None:
            mesh = self._cap_triangles(mesh, max_triangles)
        verts = np.asarray(mesh.vertices, dtype=np.float32)  # [V, 3]
        tris = np.asarray(mesh.triangles, dtype=np.int64)  # [F, 3]
        cols = np.asarray(mesh.vertex_colors, dtype=np.float32) if mesh.has_vertex_colors() else np.ones_like(verts)
        if len(tris) == 0:
            return {}
        keys = np.floor(verts[tris].mean(axis=1) / block_size_m).astype(np.int64)  # [F, 3]
        if np.abs(keys).max() >= _KEY_OFFSET:  # would carry into the next axis's bits
            raise ValueError(f"the mesh reaches {np.abs(keys).max()} blocks of {block_size_m} m from the origin: more than "
                             f"{_KEY_OFFSET - 1}; use larger blocks or a map frame near the robot")
        # one int64 per key (21 bits per axis, offset to non-negative): a 1-D unique is ~10x faster than axis=0
        packed = ((keys[:, 0] + _KEY_OFFSET) << 42) | ((keys[:, 1] + _KEY_OFFSET) << 21) | (keys[:, 2] + _KEY_OFFSET)
        uniq, block_of_tri = np.unique(packed, return_inverse=True)
        order = np.argsort(block_of_tri, kind="stable")
        splits = np.cumsum(np.bincount(block_of_tri, minlength=len(uniq)))[:-1]
        out = {}
        for key, tri_idx in zip(uniq.tolist(), np.split(order, splits)):  # loop over blocks (tens), not triangles
            used, local = np.unique(tris[tri_idx], return_inverse=True)
            ijk = ((key >> 42) - _KEY_OFFSET, ((key >> 21) & _KEY_MASK) - _KEY_OFFSET, (key & _KEY_MASK) - _KEY_OFFSET)
            out[ijk] = (verts[used], local.reshape(-1, 3).astype(np.int32), cols[used])
        return out


def write_mesh_ply(path, mesh: o3d.geometry.TriangleMesh) -> Path | None:
    """Write a mesh as PLY atomically, checked: it is read back before it replaces ``path``, because
    Open3D reports success for a file a full disk cut short. -> the path, or None for an empty mesh
    (nothing to write; Open3D refuses one). OSError when the write or the check fails (``path`` kept)."""
    if len(mesh.vertices) == 0:
        return None

    def write(tmp: Path) -> None:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh):
            raise OSError(f"Open3D could not write {path}")
        back = o3d.io.read_triangle_mesh(str(tmp))
        if (len(back.vertices), len(back.triangles)) != (len(mesh.vertices), len(mesh.triangles)):
            raise OSError(f"{path}: the written mesh reads back with {len(back.triangles)} of {len(mesh.triangles)} "
                          "triangles (disk full?)")

    return replace_atomically(path, write, suffix=".tmp.ply")
